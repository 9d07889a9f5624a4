"""``bayesense demo``: both problems on built-in defaults in a few minutes, with a report folder."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import typer
from rich.table import Table

from .cli import app, console, err_console, seed_option


def _show(obj) -> None:
    """The demo's default printer: a line of text stays one line (piped too), tables fit the width."""
    console.print(obj, soft_wrap=isinstance(obj, str))


def run_demo(seed: int = 0, viscosity_cst: float = 300.0, signal: str = "test3", report_dir: Path | None = None,
             steps: int = 20, show=_show) -> dict:
    """The demo's work, callable from Python: returns the summary and writes the report if asked."""
    from .experiments import softrobot as S
    from .experiments import viscosity as V
    from .sim import pneunet_data as pnd

    t_start = time.perf_counter()
    show(f"[bold]1. Active viscosity estimation[/] on a simulated bottle of {viscosity_cst:g} cSt "
         f"(log10 = {math.log10(viscosity_cst):.2f}; the model was trained on 1, 120 and 1200 cSt only)")
    gp = V.load_sensor_model(None, progress_console=err_console)

    def on_step(r):
        show(f"  step {r.step:2d}  shake f={r.frequency_hz:.2f} Hz φ={r.angle_deg:+5.1f}°  →  belief "
             f"{r.mean:5.2f} ± {r.variance ** 0.5:.2f} log10 cSt (≈{10 ** r.mean:6.3g} cSt)   "
             f"chosen in {r.select_ms:5.1f} ms")

    active = V.run_estimation(gp, viscosity_cst, "active", steps, seed, on_step=on_step, keep_signals=True)
    random = V.run_estimation(gp, viscosity_cst, "random", steps, seed)
    truth = math.log10(viscosity_cst)
    vis = {
        "true_log10_cst": truth,
        "active": {"mean": active.final.mean, "sd": active.final.variance ** 0.5,
                   "abs_error": abs(active.final.mean - truth),
                   "select_ms_median": float(np.median([s.select_ms for s in active.steps[1:]])),
                   "update_ms_median": float(np.median([s.update_ms for s in active.steps]))},
        "random": {"mean": random.final.mean, "sd": random.final.variance ** 0.5,
                   "abs_error": abs(random.final.mean - truth)},
    }

    show(f"\n[bold]2. Soft-robot state estimation[/] on {signal} "
         f"(hidden pressure offset {pnd.TEST_OFFSETS[signal]:+g} kPa): GPR+EKF and VaI+PF against PolyFit and GPR-DBN")
    models = S.load_models(None, progress=lambda msg: err_console.print(msg))
    signals = {signal: (pnd.test_signals()[signal], pnd.TEST_OFFSETS[signal])}
    methods = ["polyfit", "gpr-dbn", "gpr-ekf", "vai-pf"]
    ev = S.evaluate(models, signals, methods, seeds=(seed,), keep=True)
    soft = {m: {"nrmse_pct": ev["results"][m][signal][0].nrmse_pct,
                "coverage_95": ev["results"][m][signal][0].coverage_95,
                "step_ms_median": ev["results"][m][signal][0].step_ms_median} for m in methods}
    t = Table(title=f"soft robot, {signal}: bending-angle error")
    for c in ("method", "nRMSE %", "95% coverage", "step ms (median)"):
        t.add_column(c, justify="right")
    for m in methods:
        r = soft[m]
        t.add_row(m, f"{r['nrmse_pct']:.2f}", "—" if r["coverage_95"] is None else f"{r['coverage_95']:.2f}",
                  f"{r['step_ms_median']:.3f}")
    show(t)

    summary = {"viscosity": vis, "softrobot": {"signal": signal, "methods": soft}, "seed": seed,
               "seconds": time.perf_counter() - t_start}
    s = Table(title="summary")
    s.add_column("what")
    s.add_column("result", justify="right")
    s.add_row(f"viscosity {viscosity_cst:g} cSt, active, {steps} steps",
              f"{vis['active']['mean']:.2f} ± {vis['active']['sd']:.2f} (true {truth:.2f}) log10 cSt")
    s.add_row("viscosity, random actions (same bottle)",
              f"{vis['random']['mean']:.2f} ± {vis['random']['sd']:.2f} log10 cSt")
    s.add_row("active action selection / belief update after the observation (median)",
              f"{vis['active']['select_ms_median']:.1f} ms / {vis['active']['update_ms_median']:.2f} ms")
    for m in ("gpr-ekf", "vai-pf", "gpr-dbn", "polyfit"):
        s.add_row(f"soft robot {m}: nRMSE, step", f"{soft[m]['nrmse_pct']:.2f} %, {soft[m]['step_ms_median']:.3f} ms")
    show(s)
    if report_dir is not None:
        summary["report"] = str(_demo_report(report_dir, active, random, ev, signal, methods, summary, models))
    return summary


def _demo_report(out: Path, active, random, ev, signal, methods, summary, models) -> Path:
    import tempfile

    from .plots import viscosity_run
    from .plots_softrobot import fig10_estimates
    from .report import Section, _belief_trace, write_report

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        _belief_trace(active, tmp / "viscosity_belief.png")
        viscosity_run(active, tmp / "viscosity_run.png")
        fig10_estimates(ev, [signal], tmp / "softrobot_estimates.png")
        vis = summary["viscosity"]
        soft = summary["softrobot"]["methods"]
        sections = [
            Section("Active viscosity estimation (paper 000)",
                    "A simulated robot shakes a bottle and reads its fingertip tactile arrays; each step it chooses the "
                    "shaking frequency and tilt that maximize the mutual information between the liquid's viscosity "
                    "and the next tactile spectrum, then updates a Gaussian belief over log10 viscosity with exact "
                    "sparse-GP moments.",
                    table=(["step", "f [Hz]", "φ [deg]", "mean [log10 cSt]", "sd", "select ms"],
                           [[s.step, s.frequency_hz, s.angle_deg, s.mean, s.variance ** 0.5, s.select_ms] for s in active.steps]),
                    images=[("Belief (mean and 95% interval) per step; dashed: true value", tmp / "viscosity_belief.png"),
                            ("Commanded joint angle, tactile signal and belief at every other step", tmp / "viscosity_run.png")]),
            Section("Result", table=(["strategy", "final mean [log10 cSt]", "sd", "|error|"],
                                     [["active", vis["active"]["mean"], vis["active"]["sd"], vis["active"]["abs_error"]],
                                      ["random", vis["random"]["mean"], vis["random"]["sd"], vis["random"]["abs_error"]]])),
            Section("Soft-robot state estimation (paper 001)",
                    f"Bending angle of a simulated PneuNet actuator on {signal}, estimated from the nominal pressure and "
                    "a hysteretic eGaIn strain sensor.",
                    table=(["method", "nRMSE %", "95% coverage", "step ms"],
                           [[m, soft[m]["nrmse_pct"], "—" if soft[m]["coverage_95"] is None else soft[m]["coverage_95"],
                             soft[m]["step_ms_median"]] for m in methods]),
                    images=[("Estimated bending angle [deg] against the truth", tmp / "softrobot_estimates.png")]),
        ]
        return write_report(out, "bayesense demo", sections, {"seed": summary["seed"],
                                                              "viscosity_cst": 10 ** vis["true_log10_cst"],
                                                              "signal": signal, "steps": len(active.steps)})


@app.command("demo")
def demo(
    seed: int = seed_option(),
    viscosity: float = typer.Option(300.0, "--viscosity", help="Viscosity of the demo bottle in cSt, 0.1 … 10000. "
                                   "The default, 300, is none of the training liquids (1, 120, 1200 cSt): the model "
                                   "estimates a liquid it never saw; a training liquid's viscosity works too."),
    signal: str = typer.Option("test3", "--signal", help="Soft-robot test signal: test1 | test2 | test3 (test3 hides a +5 kPa offset)."),
    report: Path = typer.Option(Path("out/demo"), "--report", help="Folder for the HTML report (index.html + figures)."),
):
    """Run both problems on built-in defaults and write a report.

    Active viscosity estimation on a bottle the model never saw (by default), then
    soft-robot angle estimation with GPR+EKF and VaI+PF against the baselines."""
    from .errors import ConfigError
    from .experiments.viscosity import _check_viscosity

    if signal not in ("test1", "test2", "test3"):
        raise ConfigError(f"--signal must be test1, test2 or test3; got {signal!r}")
    _check_viscosity(viscosity)  # before any default model is loaded (or trained)
    from .outputs import check_report_output

    report = check_report_output(report)
    summary = run_demo(seed=seed, viscosity_cst=viscosity, signal=signal, report_dir=report)
    from rich.markup import escape

    console.print(f"\nreport: [bold]{escape(str(summary['report']))}[/]  (finished in {summary['seconds']:.0f} s)")
