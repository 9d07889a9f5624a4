"""The ``bayesense`` command line: thin — parses options, calls library functions, prints with rich.

Every error bayesense raises on purpose (:class:`bayesense.errors.BayesenseError`) becomes one line
on stderr and exit code 2; nothing prints a traceback.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from .errors import BayesenseError, ConfigError, ExtrapolationWarning, LayoutWarning, NumericalWarning

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="bayesense: estimate what a robot cannot measure directly, with learned probabilistic "
    "models, Bayesian filters and information-seeking actions.",
)
viscosity_app = typer.Typer(no_args_is_help=True, help=(
    "Active viscosity estimation (after \"Active Estimation of Object Dynamics Parameters with Tactile "
    "Sensors\"): shaking a bottle, tactile sensing."))
softrobot_app = typer.Typer(no_args_is_help=True, help=(
    "Soft-robot state estimation (after \"Probabilistic Modeling and Bayesian Filtering for Improved State "
    "Estimation for Soft Robots\"): PneuNet actuator with a hysteretic eGaIn sensor."))


def _print_version(value: bool) -> None:
    if value:
        import platform

        import torch

        from . import __version__

        typer.echo(f"bayesense {__version__} (torch {torch.__version__}, Python {platform.python_version()})")
        raise typer.Exit(0)


@app.callback()
def _root(version: bool = typer.Option(False, "--version", is_eager=True, callback=_print_version, metavar="",
                                       help="Print the bayesense, torch and Python versions and exit.")) -> None:
    pass


app.add_typer(viscosity_app, name="viscosity")
app.add_typer(softrobot_app, name="softrobot")

console = Console()
err_console = Console(stderr=True)

SEED_HELP = ("Random seed (an integer 0 … 2^63 − 1): the simulated rig, data splits and random strategies all "
             "derive from it.")
SEED_MAX = 2**63 - 1
MAX_STEPS_HELP = 200  # bayesense.experiments.viscosity.MAX_STEPS (not imported here: the CLI starts fast)


def seed_option(default: int = 0, extra: str = ""):
    """The --seed option of every command (range checked: numpy and torch take 0 … 2^63 − 1)."""
    return typer.Option(default, "--seed", min=0, max=SEED_MAX, help=SEED_HELP + extra)


def _write_json(path: Path | None, payload: dict) -> None:
    """Write a JSON result (the path was checked by :func:`bayesense.outputs.check_json_output`
    before the work, for the payload's kind); it records the bayesense version, which with the
    payload's ``"result"`` (its kind) marks the file as bayesense's result of that kind."""
    if path is None:
        return
    from . import __version__
    from .report import atomic_write_text

    atomic_write_text(Path(path), json.dumps({**payload, "bayesense_version": payload.get("bayesense_version", __version__)},
                                             indent=2))
    console.print(f"wrote {path}", markup=False, highlight=False)


# ------------------------------------------------------------------------------------------------
# viscosity
# ------------------------------------------------------------------------------------------------
@viscosity_app.command("train")
def viscosity_train(
    out: Path = typer.Option(None, "--out", help="Where to write the sensor model: a folder (model.safetensors "
                             "inside it) or a file ending in .safetensors; an existing model there is replaced, any "
                             "other file is refused. Default: the user model cache (BAYESENSE_CACHE, else "
                             "~/.cache/bayesense), which `estimate` and `benchmark` use only when the package ships "
                             "no model; pass --model to use it."),
    seed: int = seed_option(),
    kind: str = typer.Option("auto", "--kind", help="Sparse GP approximation: 'fitc' (the paper's SPGP), "
                             "'vfe' (Titsias), or 'auto' = fit both and keep the one with the lower "
                             "validation NLL."),
    points: int = typer.Option(5070, "--points", help="Training recordings to collect on the simulated rig: "
                               "30 … 99999, a multiple of 3 (the three training liquids get equal shares; paper: "
                               "5070). Not with --data."),
    data: Path = typer.Option(None, "--data", help="Train from your own table (CSV/Parquet) instead of the "
                              "simulated rig; see README 'Your own data'."),
    theta_col: str = typer.Option("log10_cst", "--theta-col", help="Column of the hidden parameter (with --data)."),
    action_cols: str = typer.Option("frequency_hz,angle_deg", "--action-cols", help="Comma-separated action columns (with --data)."),
    feature_prefix: str = typer.Option("y", "--feature-prefix", help="Feature columns are PREFIX0..PREFIX10 (with --data)."),
    form: str = typer.Option("auto", "--form", help="Form of --data: 'features' (one row per sample, PREFIX0..PREFIX10), "
                             "'raw' (one row per frame: sample id + texel columns, run through the simulator's "
                             "preprocessing), or 'auto' = by the columns present."),
    texel_prefix: str = typer.Option("texel", "--texel-prefix", help="Raw form: texel columns are PREFIX<k> "
                                     "(any number of them)."),
    sample_col: str = typer.Option("sample", "--sample-col", help="Raw form: the column naming each frame's sample "
                                   "(a sample's frames are consecutive rows)."),
    group_col: str = typer.Option("grasp_id", "--group-col", help="Optional column of grasp ids: samples of one grasp "
                                  "are held out together in the validation split (else rows one by one)."),
    time_col: str = typer.Option("time_s", "--time-col", help="Raw form: optional frame-time column (s), checked "
                                 "against --rate within each sample."),
    rate: float = typer.Option(None, "--rate", help="Raw form: frame rate in Hz (default: the simulated sensor's, 30)."),
    ctx: typer.Context = None,
):
    """Collect training data on the simulated rig (or read --data) and fit the sparse-GP sensor model."""
    from .experiments import viscosity as V
    from .progress import progress_bar

    _refuse_inapplicable(ctx, data is not None)

    columns = {"theta_col": theta_col, "action_cols": action_cols, "feature_prefix": feature_prefix, "form": form,
               "texel_prefix": texel_prefix, "sample_col": sample_col, "group_col": group_col or None,
               "time_col": time_col or None, "rate_hz": rate}
    V.check_kind(kind)
    if data is None:
        V.check_points(points)
    target = V.check_model_output(out, inputs=[data])  # before the work: a bad path fails now, not after it
    with progress_bar("training", None, True) as adv:
        res = V.train_sensor_model(seed=seed, n_points=points, kind=kind, data=data, data_columns=columns,
                                   progress=adv)
    path = V.save_sensor_model(res.model, target)
    table = Table(title="validation split (held out)")
    for c in ("kind", "NLL / output", "RMSE", "fit s", "chosen"):
        table.add_column(c)
    for k, m in res.validation.items():
        table.add_row(k, f"{m['nll']:.4f}", f"{m['rmse']:.5f}", f"{m['seconds']:.1f}", "yes" if k == res.model.kind else "")
    console.print(table)
    console.print(f"sensor model ({res.model.kind}, U={res.model.params.num_support}) written to {path}", markup=False, highlight=False)
    if out is None and V.default_model_path() != path:
        console.print(f"(the commands' default model is the shipped one; use this one with --model {path})", markup=False, highlight=False)


_DATA_ONLY = ("theta_col", "action_cols", "feature_prefix", "form", "texel_prefix", "sample_col", "group_col",
              "time_col", "rate")


def _refuse_inapplicable(ctx, with_data: bool) -> None:
    """`train`: --points applies to the simulated rig only, the column and form options to --data only;
    one given where it does not apply is refused (not ignored). Options left at their defaults are fine."""
    if ctx is None:  # called as a plain function: nothing tells a given option from a default
        return
    given = [p for p in ctx.command.params  # typer vendors click: its ParameterSource enum, by name
             if p.name and getattr(ctx.get_parameter_source(p.name), "name", "DEFAULT") != "DEFAULT"]
    names = {p.name: p.opts[0] for p in given}
    if with_data and "points" in names:
        raise ConfigError("--points is the number of recordings to collect on the simulated rig; it does not apply "
                          "to --data (the file's rows are the training set)")
    extra = [names[n] for n in _DATA_ONLY if n in names]
    if not with_data and extra:
        raise ConfigError(f"{', '.join(extra)} {'describes' if len(extra) == 1 else 'describe'} a --data file; "
                          f"{'it does' if len(extra) == 1 else 'they do'} not apply to training on the simulated "
                          "rig (give --data FILE, or leave "
                          f"{'it' if len(extra) == 1 else 'them'} out)")


@viscosity_app.command("export-data")
def viscosity_export_data(
    out: Path = typer.Option(..., "--out", help="File to write (.csv, or .parquet with the 'data' extra)."),
    raw: bool = typer.Option(False, "--raw", metavar="", help="Write the raw form (one row per frame, texel0..texel53) instead "
                             "of the feature form (one row per recording, y0..y10)."),
    points: int = typer.Option(5070, "--points", help="Training recordings to collect on the rig: 30 … 99999, a "
                               "multiple of 3 (the three training liquids get equal shares; paper: 5070)."),
    seed: int = seed_option(),
):
    """Write the simulated training set that `train --seed S --points N` uses, as a file for `train --data`."""
    from .progress import progress_bar
    from .tables import check_viscosity_export, export_viscosity_training_data

    check_viscosity_export(out, points, raw)
    with progress_bar("collect", points, True) as adv:
        path = export_viscosity_training_data(out, n_points=points, seed=seed, raw=raw, progress=adv)
    console.print(f"wrote {'raw' if raw else 'feature'} training data ({points} recordings) to {path}", markup=False, highlight=False)


@viscosity_app.command("estimate")
def viscosity_estimate(
    viscosity: float = typer.Option(None, "--viscosity", help="Kinematic viscosity of the simulated bottle's "
                                    "liquid, in cSt: 0.1 … 10000 (θ = log10 cSt in [-1, 4]); trained on 1, 120, "
                                    "1200."),
    density: float = typer.Option(None, "--density", help="Density of the simulated bottle's liquid, in kg/m³: "
                                  "209.6 … 2794 (the 160 g must fit in the bottle and fill it at least 0.2 × its "
                                  "radius deep, the shallowest fill its slosh model is meant for). It sets the fill "
                                  "height, hence the slosh mode, which the model does not see. Default: the paper's "
                                  "liquid of that viscosity, else a glycerol-water mix. Simulated runs only."),
    strategy: str = typer.Option(None, "--strategy", help="How each next action is chosen: active (maximize the "
                                 "mutual information, default), random (uniform over the box), grid (a grid "
                                 "visited over the run) or frequency (a frequency sweep at 0°). Simulated runs only."),
    steps: int = typer.Option(None, "--steps", help=f"Shake-and-record steps, 1 … {MAX_STEPS_HELP} (default 20, as "
                              "the paper). Simulated runs only."),
    model: Path = typer.Option(None, "--model", help="Sensor model: a folder holding model.safetensors or the file "
                               "itself. Default: the model shipped with the package."),
    json_out: Path = typer.Option(None, "--json", help="Write the per-step results as JSON to this file (an earlier "
                                  "estimate's JSON there is replaced; any other file, another kind of bayesense "
                                  "result too, is refused)."),
    seed: int = typer.Option(None, "--seed", min=0, max=SEED_MAX, help=SEED_HELP + " Simulated runs only (default 0)."),
    time_cap_ms: float = typer.Option(None, "--time-cap-ms", help="Wall-clock cap of the active strategy's action "
                                      "search per step, in ms (> 0; default 500, as the paper). Active strategy only."),
    prior_mean: float = typer.Option(1.5, "--prior-mean", help="Prior mean of log10 viscosity (cSt), in [-1, 4]."),
    prior_var: float = typer.Option(1.0, "--prior-var", help="Prior variance of log10 viscosity, in (0, 100]."),
    observations: Path = typer.Option(None, "--observations", help="Run the estimator over logged steps from a "
                                      "CSV/Parquet file instead of the simulated rig: feature form (one row per "
                                      "step: frequency_hz, angle_deg, y0 … y10, the normalized band powers) or raw "
                                      "form (one row per frame: sample, frequency_hz, angle_deg, texel columns)."),
    report: Path = typer.Option(None, "--report", help="Write an HTML report (index.html + figures) into this "
                                "folder; an earlier bayesense report there is replaced, other files are kept."),
    rate: float = typer.Option(None, "--rate", help="Frame rate (Hz) of raw --observations (one row per frame with "
                               "a 'sample' column per step and texel columns); default 30. With --observations only."),
):
    """One sequential estimation run: prints a live table (step, action, belief mean ± sd)."""
    from .active.optimize import check_time_cap
    from .experiments import viscosity as V
    from .outputs import (
        VISCOSITY_ESTIMATE,
        check_distinct,
        check_json_output,
        check_report_output,
        report_uses,
    )

    if observations is not None and viscosity is not None:
        raise ConfigError("give either --viscosity (a simulated bottle) or --observations (logged data), not both")
    if observations is None and viscosity is None:
        raise ConfigError("give --viscosity CST (a simulated bottle) or --observations FILE (logged data)")
    # validate every option before the model is loaded: without --model that may train one first
    if observations is None:
        if rate is not None:
            raise ConfigError("--rate is the frame rate of raw --observations; it does not apply to a simulated bottle")
        strategy = "active" if strategy is None else strategy
        steps = 20 if steps is None else steps
        seed = 0 if seed is None else seed
        V.check_run_options(viscosity, strategy, steps, (prior_mean, prior_var))
        liquid = V.check_liquid(viscosity, density)
        if time_cap_ms is not None and strategy != "active":
            raise ConfigError(f"--time-cap-ms caps the active strategy's search; the {strategy} strategy has none")
        time_cap_s = check_time_cap(500.0 if time_cap_ms is None else time_cap_ms, "--time-cap-ms", "ms",
                                    positive=True) / 1e3
    else:
        given = [n for n, v in (("--strategy", strategy), ("--steps", steps), ("--seed", seed),
                                ("--time-cap-ms", time_cap_ms), ("--density", density)) if v is not None]
        if given:
            raise ConfigError(f"{', '.join(given)} {'does' if len(given) == 1 else 'do'} not apply to --observations "
                              "(the logged steps are the run)")
        V._check_prior((prior_mean, prior_var))
        if rate is not None:
            from .tables import check_frame_rate

            check_frame_rate(rate)
    inputs = [observations, V._resolve(model) if model is not None else V.default_model_path()]
    json_out = check_json_output(json_out, inputs, kind=VISCOSITY_ESTIMATE)
    report = check_report_output(report, inputs)
    check_distinct({"--json": json_out}, {"--report": (report, report_uses)})
    gp = V.load_sensor_model(model, progress_console=err_console)
    title = "logged estimation" if observations is not None else f"{strategy} estimation"
    table = Table(title=title + (f", true viscosity {viscosity:g} cSt" if viscosity else ""))
    for c in ("step", "f [Hz]", "φ [deg]", "log10 cSt", "± sd", "cSt", "select ms"):
        table.add_column(escape(c), justify="right")  # a header is markup: "[deg]" would vanish

    done = []

    def on_step(rec):
        done.append(rec)
        console.print(f"step {rec.step:2d}  f={rec.frequency_hz:.3f} Hz  φ={rec.angle_deg:+6.2f}°  "
                      f"belief {rec.mean:.3f} ± {rec.variance ** 0.5:.3f} log10 cSt "
                      f"(≈{_cst(rec.mean)} cSt)  select {rec.select_ms:.1f} ms", soft_wrap=True)  # one line per step, piped too

    try:
        if observations is not None:
            res = V.estimate_from_file(gp, observations, prior=(prior_mean, prior_var), on_step=on_step,
                                       columns={"rate_hz": rate} if rate is not None else None)
        else:
            res = V.run_estimation(gp, viscosity, strategy=strategy, steps=steps, seed=seed,
                                   prior=(prior_mean, prior_var), time_cap_s=time_cap_s, on_step=on_step,
                                   density_kg_m3=density)
    except KeyboardInterrupt:  # keep the steps already made (Ctrl-C on a long run)
        if json_out is not None and done:
            part = V.RunResult("logged" if observations is not None else strategy,
                               None if viscosity is None else math.log10(viscosity), (prior_mean, prior_var),
                               done, seed, None if observations is not None else liquid.density_kg_m3)
            _write_json(json_out, {**part.to_json(), "interrupted_after_step": done[-1].step})
        raise
    for r in res.steps:
        table.add_row(str(r.step), f"{r.frequency_hz:.3f}", f"{r.angle_deg:+.2f}", f"{r.mean:.3f}",
                      f"{r.variance ** 0.5:.3f}", _cst(r.mean), f"{r.select_ms:.1f}")
    console.print(table)
    payload = res.to_json()
    _write_json(json_out, payload)
    if report is not None:
        from .report import viscosity_run_report

        p = viscosity_run_report(report, res, config={"viscosity_cst": viscosity, "density_kg_m3": res.density_kg_m3,
                                                      "strategy": strategy,
                                                      "steps": steps, "seed": seed, "model": str(model or "default"),
                                                      "observations": None if observations is None else str(observations)})
        console.print(f"report: {p}", markup=False, highlight=False)


def _cst(theta: float) -> str:
    """10^θ cSt for display (a belief far outside the axis prints as a power of ten, never overflows)."""
    return f"{10 ** theta:.3g}" if abs(theta) < 300 else f"1e{theta:+.0f}"


@viscosity_app.command("benchmark")
def viscosity_benchmark(
    out: Path = typer.Option(Path("out/viscosity"), "--out", help="Folder for viscosity.json and the figures (an "
                             "earlier benchmark's files there are replaced; other files are kept)."),
    quick: bool = typer.Option(False, "--quick", metavar="", help="Small size (CI smoke run): fewer trials and steps."),
    seed: int = seed_option(),
    model: Path = typer.Option(None, "--model", help="Sensor model: a folder holding model.safetensors or the file "
                               "itself. Default: the model shipped with the package."),
    report: Path = typer.Option(None, "--report", help="Also write an HTML report into this folder (an earlier "
                                "bayesense report there is replaced; other files are kept)."),
):
    """The paper's strategy comparison over the four liquids, the information landscapes and the speed figures."""
    from .experiments import viscosity as V
    from .outputs import VISCOSITY_BENCHMARK, check_report_output, check_results_output
    from .plots import VISCOSITY_FIGURES
    from .progress import progress_bar

    inputs = [V._resolve(model) if model is not None else V.default_model_path()]
    out = check_results_output(out, "viscosity.json", [f"{n}.png" for n in VISCOSITY_FIGURES], inputs,
                               kind=VISCOSITY_BENCHMARK)
    report = check_report_output(report, inputs)
    gp = V.load_sensor_model(model, progress_console=err_console)
    cfg = V.BenchmarkConfig.quick() if quick else V.BenchmarkConfig()
    with progress_bar("viscosity benchmark", cfg.total_work(), True) as adv:
        result = V.run_benchmark(gp, cfg, seed=seed, out_dir=out, progress=adv)
    console.print(V.format_benchmark(result))
    console.print(f"wrote {Path(out) / 'viscosity.json'} and figures in {out}", markup=False, highlight=False)
    if report is not None:
        from .report import viscosity_benchmark_report

        console.print(f"report: {viscosity_benchmark_report(report, result, out)}", markup=False, highlight=False)


# ------------------------------------------------------------------------------------------------
# entry point
# ------------------------------------------------------------------------------------------------
def _register_optional():
    """Commands defined in other modules (soft robot, demo) register themselves on import."""
    import importlib
    import importlib.util

    for name in ("cli_softrobot", "cli_demo"):
        if importlib.util.find_spec(f"{__package__}.{name}") is not None:
            importlib.import_module(f"{__package__}.{name}")


_OWN_WARNINGS = (ExtrapolationWarning, LayoutWarning, NumericalWarning)  # shown without their class name


def _one_line(exc: BaseException) -> str:
    """The message as one line of literal text (rich markup such as ``[x]`` in a path is escaped)."""
    return escape(" ".join(str(exc).split()))


def main(argv: list[str] | None = None) -> int:
    """Console-script entry: run the app, turning our errors into one line and exit code 2."""
    import os

    _register_optional()
    # The filter and action-selection loops are many small tensor ops: one thread is fastest and
    # avoids oversubscription on shared machines. BAYESENSE_THREADS overrides.
    import torch

    torch.set_num_threads(int(os.environ.get("BAYESENSE_THREADS", "1")))
    import warnings

    def one_line_warning(message, category, filename, lineno, file=None, line=None):
        # a warning is one line on stderr, like an error, not Python's two (path:line, then the source)
        what = "" if issubclass(category, _OWN_WARNINGS) else f"{category.__name__}: "
        err_console.print(f"[bold yellow]warning:[/] {what}{_one_line(message)}", highlight=False, soft_wrap=True,
                          markup=True)

    try:
        with warnings.catch_warnings():
            warnings.showwarning = one_line_warning
            rv = app(args=argv, standalone_mode=False)
    except BayesenseError as exc:
        err_console.print(f"[bold red]error:[/] {_one_line(exc)}", highlight=False, soft_wrap=True)
        return 2
    except (typer.Abort, KeyboardInterrupt):
        err_console.print("aborted")
        return 130
    except Exception as exc:
        # click/typer usage errors (bad option, missing value): one line, like ours; a command
        # called with no arguments shows its help
        if hasattr(exc, "exit_code") and hasattr(exc, "show"):
            if type(exc).__name__ == "NoArgsIsHelpError" or not hasattr(exc, "format_message"):
                exc.show()
                return int(exc.exit_code)
            ctx = getattr(exc, "ctx", None)
            where = f" (see `{ctx.command_path} --help`)" if ctx is not None else ""
            err_console.print(f"[bold red]error:[/] {_one_line(exc.format_message())}{where}", highlight=False,
                              soft_wrap=True)
            return int(exc.exit_code)
        if hasattr(exc, "exit_code"):  # click's Exit (e.g. after --help)
            return int(exc.exit_code)
        if os.environ.get("BAYESENSE_DEBUG"):
            raise
        err_console.print(f"[bold red]internal error:[/] {type(exc).__name__}: {_one_line(exc)} "
                          "(set BAYESENSE_DEBUG=1 for the traceback)", highlight=False, soft_wrap=True)
        return 1
    if rv == 130:  # typer turns Ctrl-C into exit code 130
        err_console.print("aborted")
    return int(rv) if isinstance(rv, int) else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
