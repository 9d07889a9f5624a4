"""Self-contained HTML reports: figures embedded (base64 PNG) and copied beside, results tables,
the configuration and seed, and the versions of the software used.

Writes go to a temporary folder first, so a failure never leaves a half-written report behind,
and never over files bayesense did not write (:func:`write_report`).
"""

from __future__ import annotations

import base64
import datetime as _dt
import html
import json
import math
import os
import platform
import re
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from . import __version__
from .outputs import REPORT_CONFIG, REPORT_DESCRIBE, REPORT_MARK


def atomic_write_text(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically (temporary file in the same folder, then rename)."""
    from .io import atomic_file

    path = Path(path)
    with atomic_file(path) as tmp, open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
    return path


def versions() -> dict:
    out = {"bayesense": __version__, "python": platform.python_version(), "platform": platform.platform()}
    for mod in ("torch", "numpy", "scipy", "matplotlib"):
        try:
            out[mod] = __import__(mod).__version__
        except Exception:  # pragma: no cover
            out[mod] = "n/a"
    return out


@dataclass
class Section:
    title: str
    text: str = ""
    table: tuple[list[str], list[list]] | None = None
    images: list[tuple[str, Path]] = field(default_factory=list)  # (caption, png path)


def _table_html(header, rows) -> str:
    h = "".join(f"<th>{html.escape(str(c))}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(_fmt(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
h1{border-bottom:2px solid #c33}h2{margin-top:1.6em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:0.6em 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:right}
th{background:#f3f3f3}figure{margin:1em 0}img{max-width:100%;border:1px solid #eee}
figcaption{font-size:0.9em;color:#555}pre{background:#f7f7f7;padding:0.6em;overflow-x:auto;font-size:0.85em}
"""


def report_files_ok() -> dict:
    """The files a report writes under fixed names, each with the test that an existing one is
    bayesense's (:func:`bayesense.outputs.check_output_dir`); figures are named per report and
    never replace another program's file (:func:`write_report`)."""
    from .outputs import is_bayesense_report, json_result_kind

    def config_ok(f: Path) -> bool:  # a report's config (or an empty file); beside a report's index, any
        kind = json_result_kind(f)  # JSON but a result of another kind (a config of before bayesense_version)
        if kind in ("", REPORT_CONFIG):
            return True
        return kind is None and is_bayesense_report(f.parent / "index.html")

    return {"index.html": is_bayesense_report, "config.json": config_ok}


_FIGURE = re.compile(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"><figcaption>.*? \(file: ([^()<>]+)\)</figcaption>')


def _previous_figures(out_dir: Path) -> dict[str, bytes]:
    """The figure files of the bayesense report already in ``out_dir``: plain names whose file holds
    exactly the image the report embeds (so a file the user put there under such a name is not one)."""
    from .outputs import is_bayesense_report

    idx = out_dir / "index.html"
    if not (idx.is_file() and is_bayesense_report(idx)):
        return {}
    out = {}
    for b64, name in _FIGURE.findall(idx.read_text(encoding="utf-8", errors="replace")):
        name = html.unescape(name)
        f = out_dir / name
        if "/" in name or "\\" in name or name in (".", "..") or f.is_symlink() or not f.is_file():
            continue
        data = base64.b64decode(b64)
        if f.stat().st_size == len(data) and f.read_bytes() == data:
            out[name] = data
    return out


def _strict_json(v):
    """``v`` with every non-finite float (NaN, ±inf: not JSON) as None, recursively."""
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, dict):
        return {k: _strict_json(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_strict_json(x) for x in v]
    return v


def write_report(out_dir, title: str, sections: list[Section], config: dict, summary: str = "") -> Path:
    """Write ``out_dir/index.html`` plus the figures beside it; returns the index path.

    Into a new folder, or one holding an earlier bayesense report: the new files replace the old
    ones of the same names, and the old report's figures that the new one lacks are removed (only
    files holding exactly an image the old report embeds); nothing else in the folder is touched
    (a figure whose name another program's file holds is written under another name). Everything
    is first written into a temporary folder on the same file system, so a failure there leaves
    ``out_dir`` as it was; the index goes in last.
    """
    from .errors import ConfigError
    from .io import is_write_failure, make_folders, remove_folders, write_failure
    from .outputs import check_output_dir, install

    if not isinstance(title, str) or not isinstance(summary, str):
        raise ConfigError(f"a report's title and summary must be strings, got {title!r} and {summary!r}")
    if not isinstance(sections, list | tuple) or not all(isinstance(x, Section) for x in sections):
        raise ConfigError(f"a report's sections must be a list of report.Section, got {sections!r}")
    if not isinstance(config, dict):
        raise ConfigError(f"a report's config must be a dict (written as config.json), got {type(config).__name__}")
    config = _strict_json(config)  # NaN/inf are not JSON: null, as a JSON reader expects
    out_dir = check_output_dir(out_dir, "report folder", report_files_ok(), probe=False, describe=REPORT_DESCRIBE)
    old_figs = _previous_figures(out_dir)
    exists = out_dir.is_dir()
    parent = out_dir.parent if str(out_dir.parent) else Path(".")
    created = [] if exists else make_folders(parent)
    stage = None
    ok = False
    try:
        stage = Path(tempfile.mkdtemp(dir=out_dir if exists else parent, prefix=f".tmp-{out_dir.name}-"))
        os.chmod(stage, 0o755)  # mkdtemp creates 0700; a report is meant to be opened by others
        parts = [f"<h1>{html.escape(title)}</h1>",
                 f"<p>Generated {_dt.datetime.now().isoformat(timespec='seconds')} by bayesense {__version__}.</p>"]
        if summary:
            parts.append(f"<p>{html.escape(summary)}</p>")
        copied: set[str] = set()
        for s in sections:
            parts.append(f"<h2>{html.escape(s.title)}</h2>")
            if s.text:
                parts.append("".join(f"<p>{html.escape(p)}</p>" for p in s.text.split("\n\n")))
            if s.table is not None:
                parts.append(_table_html(*s.table))
            for cap, img in s.images:
                img = Path(img)
                if not img.exists():
                    continue
                data = img.read_bytes()
                name, k = img.name, 2

                def taken(n, data=data):  # by another figure of this report, or a file not ours to replace
                    f = out_dir / n
                    if n in copied or n in ("index.html", "config.json"):
                        return True
                    if not (f.exists() or f.is_symlink()) or n in old_figs:
                        return False
                    return not (f.is_file() and f.stat().st_size == len(data) and f.read_bytes() == data)

                while taken(name):
                    name, k = f"{img.stem}-{k}{img.suffix}", k + 1
                copied.add(name)
                shutil.copy2(img, stage / name)
                b64 = base64.b64encode(data).decode("ascii")
                parts.append(f'<figure><img alt="{html.escape(cap)}" src="data:image/png;base64,{b64}">'
                             f"<figcaption>{html.escape(cap)} (file: {html.escape(name)})</figcaption></figure>")
        parts.append("<h2>Configuration</h2><pre>" + html.escape(json.dumps(config, indent=2, default=str)) + "</pre>")
        parts.append("<h2>Versions</h2>" + _table_html(["package", "version"], [[k, v] for k, v in versions().items()]))
        doc = ("<!doctype html><html lang='en'><head><meta charset='utf-8'>"
               f"{REPORT_MARK}<title>{html.escape(title)}</title><style>{CSS}</style></head><body>"
               + "\n".join(parts) + "</body></html>")
        (stage / "index.html").write_text(doc, encoding="utf-8")
        (stage / "config.json").write_text(json.dumps({**config, "result": REPORT_CONFIG, "bayesense_version": __version__},
                                                      indent=2, default=str), encoding="utf-8")
        for f in stage.iterdir():
            os.chmod(f, 0o644)
        if not exists:
            stage.rename(out_dir)
        else:  # figures and config first, the index last: a folder is a report with its index
            for name in sorted(copied) + ["config.json", "index.html"]:
                install(stage / name, out_dir / name)
            for name in set(old_figs) - copied:
                (out_dir / name).unlink(missing_ok=True)
        ok = True
    except OSError as exc:  # a full disk, say: one line naming the report (the folder is as it was)
        if not is_write_failure(exc):
            raise
        raise write_failure(out_dir, exc) from exc
    finally:
        if stage is not None and stage.exists():
            shutil.rmtree(stage, ignore_errors=True)
        if not ok:
            remove_folders(created)
    return out_dir / "index.html"


# ------------------------------------------------------------------------------------------------
# experiment-specific reports
# ------------------------------------------------------------------------------------------------
def viscosity_run_report(out_dir, run, config: dict) -> Path:
    from .plots import viscosity_run

    with tempfile.TemporaryDirectory() as tmp:
        fig = Path(tmp) / "run_belief.png"
        _belief_trace(run, fig)
        sections = [
            Section("Run", "Belief over θ = log10 viscosity [cSt] after each step; the action is the shaking "
                    "frequency f [Hz] and rotation angle φ [deg].",
                    table=(["step", "f [Hz]", "φ [deg]", "mean log10 cSt", "sd", "select ms", "update ms"],
                           [[s.step, s.frequency_hz, s.angle_deg, s.mean, s.variance ** 0.5, s.select_ms, s.update_ms]
                            for s in run.steps]),
                    images=[("Belief mean ± 95% interval per step", fig)]),
        ]
        if run.steps and run.steps[0].commanded_angle is not None:
            f3 = Path(tmp) / "fig3_run.png"
            viscosity_run(run, f3)
            sections[0].images.append(("Fig. 3: commanded angle, tactile signal and belief per step", f3))
        truth = run.true_log10_cst
        summary = (f"Final estimate {run.final.mean:.3f} ± {run.final.variance ** 0.5:.3f} log10 cSt "
                   f"(≈ {10 ** run.final.mean:.3g} cSt)" + (f"; true {truth:.3f} ({10 ** truth:.3g} cSt)." if truth is not None else "."))
        return write_report(out_dir, "bayesense — viscosity estimation run", sections, config, summary)


def _belief_trace(run, path: Path) -> None:
    import numpy as np

    from .plots import _plt, _save

    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.5))
    st = np.array([s.step for s in run.steps])
    m = np.array([s.mean for s in run.steps])
    sd = np.sqrt([s.variance for s in run.steps])
    ax.fill_between(st, m - 1.96 * sd, m + 1.96 * sd, alpha=0.3, color="tab:red", label="95% interval")
    ax.plot(st, m, "o-", color="tab:red", label="posterior mean")
    if run.true_log10_cst is not None:
        ax.axhline(run.true_log10_cst, color="k", ls="--", label="true")
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # steps are whole numbers
    ax.set_xlabel("step")
    ax.set_ylabel("log10 viscosity [log10 cSt]")
    ax.legend()
    ax.grid(alpha=0.3)
    _save(fig, path)


def viscosity_benchmark_report(out_dir, result: dict, fig_dir) -> Path:
    from .experiments.viscosity import format_span, sweep_segments

    fig_dir = Path(fig_dir)
    paper = result["paper"]["mse_final"]
    rows = [[s, r["trials"], r["mse_final"], paper.get(s, ""), r["variance_per_step"][-1], r["coverage_95"],
             r["select_ms_median"]] for s, r in result["strategies"].items()]
    sp = result["speed"]
    speed_rows = [["active selection, median ms", sp["active_select_ms_median"], "≤ 50"],
                  ["belief update after the observation (prepared before the recording), median ms",
                   sp["belief_update_ms_median"], "≤ 1"],
                  *([["its action-only part, done before the recording, median ms", sp["belief_prepare_ms_median"], ""]]
                    if sp.get("belief_prepare_ms_median") is not None else []),
                  *([["belief update in one go, replayed alone, median ms", sp["belief_update_ms_replay_median"], ""]]
                    if sp.get("belief_update_ms_replay_median") is not None else []),
                  ["optimizer / 201×201 grid max (min over beliefs)", sp["ours_ratio_min"], "≥ 0.99"],
                  ["optimizer ms (median)", sp["ours_ms_median"], ""]]
    if sp.get("after_idle"):
        idle = sp["after_idle"]
        speed_rows.insert(2, [f"belief update after a {idle['idle_ms']:g} ms idle wait: in one go / prepared "
                              "before the wait, median ms",
                              f"{idle['update_ms_median']:.3f} / {idle['correct_ms_median']:.3f}", ""])
    if "botorch_ms_median" in sp:
        speed_rows += [["BoTorch optimize_acqf ms (median)", sp["botorch_ms_median"], "peer"],
                       ["BoTorch / grid max (median)", sp["botorch_ratio_median"], "peer"]]
    figs = result.get("figures", {})
    captions = {"fig2_gp_slices": "Fig. 2: GP mean at the 1.5 and 1.8 Hz bins, water vs glycerine",
                "fig3_run": "Fig. 3: an active run step by step",
                "fig4_variance": "Fig. 4: posterior variance vs step per strategy",
                "fig4b_mse": "MSE of the posterior mean vs step per strategy",
                "fig5_landscapes": "Fig. 5: information landscapes, broad (μ=1.5, Σ=0.7) and narrow (μ=0.3, Σ=0.2)",
                "fig5c_argmax_sweep": "the landscape's argmax over beliefs N(mean, variance), GP and estimator"}
    sections = [
        Section("Strategy comparison (paper 000, §IV-B)",
                f"steps_to_match = {result['steps_to_match']} (paper: 7-10).",
                table=(["strategy", "trials", "MSE final", "paper MSE", "variance final", "coverage 95%", "select ms"], rows)),
        Section("Speed", table=(["quantity", "measured", "target"], speed_rows)),
        Section("Information landscapes",
                table=(["belief", "max MI", "median MI", "max/median", "argmax (f Hz, φ deg)"],
                       [[f"{k} (GP, Fig. 5)", v["max_mi"], v["median_mi"], v["max_over_median"], v["argmax"]]
                        for k, v in result["landscape"].items()]
                       + [[f"{k} (estimator's first step, noise model)", v["max_mi"], v["median_mi"], v["max_over_median"],
                           v["argmax"]] for k, v in result.get("landscape_model", {}).items()])),
        *([Section("Landscape argmax over beliefs (GP, as Fig. 5)",
                   table=(["variance", "belief means", "argmax f Hz", "argmax φ deg"],
                          [[v, format_span(g["means"], "g", " … "), format_span(g["f"], ".3f", " … "),
                            format_span(g["phi"], "+.1f", " … ")]
                           for v in sw["variances"] for g in sweep_segments(sw["gp"], v)]))]
          if (sw := result.get("landscape_sweep")) else []),
        Section("Figures", images=[(captions.get(k, k), fig_dir / v) for k, v in figs.items()]),
    ]
    return write_report(out_dir, "bayesense — viscosity benchmark", sections, result["config"])


# ------------------------------------------------------------------------------------------------
# soft robot (paper 001)
# ------------------------------------------------------------------------------------------------
_SOFTROBOT_INTRO = ("Bending angle x [deg] of a PneuNet soft actuator estimated from the nominal pressure u [kPa] "
                    "and a hysteretic eGaIn strain sensor y [V] (paper 001). nRMSE (paper Eq. 32) is the RMS error "
                    "as a share of the reference's range; coverage is the fraction of steps whose 95 % interval "
                    "holds the reference; step ms is the median time of one streaming step on one thread.")


def _cov(v):
    return "—" if v is None else v


def softrobot_filter_report(out_dir, ev: dict, signals: dict, payload: dict, config: dict) -> Path:
    """Report of ``softrobot filter`` on the simulated rig: scores per signal, Fig. 8 and Fig. 10.

    ``ev``: :func:`~bayesense.experiments.softrobot.evaluate` with ``keep=True``; ``payload``:
    :func:`~bayesense.experiments.softrobot.filter_payload`.
    """
    from .plots_softrobot import fig8_data, fig10_estimates

    names = list(signals)
    rows = [[m, *[r["per_signal"][s]["nrmse_pct"] for s in names], _cov(r["coverage_95"]), r["step_ms_median"]]
            for m, r in payload["methods"].items()]
    sig_rows = [[k, v["samples"], v["samples"] / 25.0, v["offset_kpa"]] for k, v in payload["signals"].items()]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        fig8_data(signals, ev["runs"], tmp / "fig8_data.png", seed=int(payload["seed"]))
        fig10_estimates(ev, names, tmp / "fig10_estimates.png")
        sections = [
            Section("Signals", "The simulated rig runs each nominal pressure sequence with its hidden regulator "
                    "offset; the estimators are told the nominal pressure only.",
                    table=(["signal", "samples", "duration [s]", "hidden offset [kPa]"], sig_rows),
                    images=[("Fig. 8: training input (one epoch), test inputs nominal vs actual [kPa], angle [deg] "
                             "and sensor [mV] over time [s]", tmp / "fig8_data.png")]),
            Section("Results", _SOFTROBOT_INTRO,
                    table=(["method", *[f"{s} nRMSE %" for s in names], "coverage 95%", "step ms"], rows),
                    images=[("Fig. 10: estimated angle [deg] (95 % interval shaded) against the true angle over "
                             "time [s], and against the nominal pressure [kPa]", tmp / "fig10_estimates.png")]),
        ]
        return write_report(out_dir, "bayesense — soft-robot angle estimation (simulated rig)", sections, config)


def softrobot_log_report(out_dir, res, payload: dict, config: dict) -> Path:
    """Report of ``softrobot filter --data``: the log, the scores against its angle column (if any), the
    per-method estimates. ``res``: :class:`~bayesense.experiments.softrobot.LogFilterResult`."""
    from .plots_softrobot import log_estimates, log_inputs

    rec = res.record
    scored = rec.camera_deg is not None
    rows = []
    for m, r in payload["methods"].items():
        e = res.estimates[m]
        final_sd = "—" if e.var is None else float(e.var[-1]) ** 0.5
        rows.append([m, "—" if r["nrmse_pct"] is None else r["nrmse_pct"], _cov(r["coverage_95"]),
                     r["step_ms_median"], float(e.mean[-1]), final_sd])
    text = (f"{payload['data']['path']}: {len(rec)} rows at {rec.rate_hz:g} Hz ({len(rec) / rec.rate_hz:g} s). "
            + ("The angle column is the reference of the scores; the estimators never see it."
               if scored else "No angle column: estimates only, no scores."))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        log_inputs(rec, tmp / "log_inputs.png")
        log_estimates(res, tmp / "log_estimates.png")
        sections = [
            Section("Log", text, images=[("The log's columns over time [s]: nominal pressure [kPa], sensor [mV]"
                                          + (", angle [deg]" if scored else ""), tmp / "log_inputs.png")]),
            Section("Results", _SOFTROBOT_INTRO,
                    table=(["method", "nRMSE %", "coverage 95%", "step ms", "final mean [deg]", "final sd [deg]"], rows),
                    images=[("Estimated angle [deg] (95 % interval shaded)" + (" against the logged angle" if scored else "")
                             + " over time [s], and against the nominal pressure [kPa]", tmp / "log_estimates.png")]),
        ]
        return write_report(out_dir, "bayesense — soft-robot angle estimation (your log)", sections, config)


def softrobot_benchmark_report(out_dir, result: dict, fig_dir, config: dict | None = None) -> Path:
    """Report of ``softrobot benchmark``: Table I beside the paper's values, robustness runs, checks, figures.

    ``fig_dir``: where :func:`~bayesense.experiments.softrobot.run_benchmark` wrote the figures;
    ``config``: added to the benchmark's own configuration (e.g. the model folder).
    """
    from .experiments.softrobot import PAPER_STEP_MS, PAPER_TABLE

    fig_dir = Path(fig_dir)
    tests = ["test1", "test2", "test3", "overall"]
    rows = []
    for m, r in result["methods"].items():
        row = [m]
        for t in tests:
            v = r["nrmse_pct"][t]
            p = PAPER_TABLE.get(m, {}).get(t)
            row += [f"{v['mean']:.2f} ({v['std']:.2f})", "—" if p is None else f"{p[0]:.2f} ({p[1]:.2f})"]
        c = r.get("coverage_95")
        row += [r["step_ms_median"], PAPER_STEP_MS.get(m, "—"), "—" if not c else c["overall"]]
        rows.append(row)
    header = ["method", *[h for t in tests for h in (f"{t} nRMSE %", "paper")], "step ms", "paper ms", "coverage 95%"]
    n_seeds = len(result.get("config", {}).get("seeds", []))
    sections = [Section("Table I (paper 001)", _SOFTROBOT_INTRO + f"\n\nMean (std) over {n_seeds} seed(s); each "
                        "seed re-runs the rig (ADC noise, drift) and the particle filter's random stream.",
                        table=(header, rows))]
    rob = result.get("robustness")
    if rob:
        sections.append(Section(
            "Random sequences", f"{len(rob['signals'])} chirps, staircases, random steps and smooth random sequences "
            "with random hidden offsets (never the calibration runs), one rig run each.",
            table=(["method", "nRMSE % mean", "nRMSE % max", "coverage mean", "coverage min"],
                   [[m, r["nrmse_pct_mean"], r["nrmse_pct_max"], _cov(r["coverage_95_mean"]), _cov(r["coverage_95_min"])]
                    for m, r in rob["methods"].items()])))
    if result.get("checks"):
        sections.append(Section("Checks", table=(["check", "passed"],
                                                 [[k, "yes" if v else "NO"] for k, v in result["checks"].items()])))
    captions = {"fig8_data": "Fig. 8: training input (one epoch), test inputs nominal vs actual [kPa], angle [deg] and "
                             "sensor [mV] over time [s]",
                "fig10_estimates": "Fig. 10: estimated angle [deg] (95 % interval shaded) against the true angle over "
                                   "time [s], and against the nominal pressure [kPa]",
                "fig12_particles": "Fig. 12: VaI+PF's particles at one step, predicted, weighted and resampled, over "
                                   "the bending angle [deg]"}
    figs = result.get("figures", {})
    sections.append(Section("Figures", images=[(captions.get(k, k), fig_dir / v) for k, v in figs.items()]))
    config = dict(result.get("config", {}), seconds=result.get("seconds"), **(config or {}))
    return write_report(out_dir, "bayesense — soft-robot benchmark (Table I)", sections, config)
