"""``bayesense softrobot ...``: train the models (on the rig or your log), export a simulated log, filter a log
or a pressure sequence, run the Table I benchmark.

Thin: parses options, calls :mod:`bayesense.experiments.softrobot`, prints with rich. Every error
raised on purpose is a :class:`~bayesense.errors.BayesenseError`, which ``bayesense.cli.main`` turns
into one line on stderr and exit code 2.
"""

from __future__ import annotations

from pathlib import Path

import typer
from rich.markup import escape
from rich.table import Table

from .cli import _write_json, console, err_console, seed_option, softrobot_app
from .errors import ConfigError

METHODS_HELP = ("Estimator(s) to run; repeat the option or separate by commas. One or more of: polyfit, "
                "ss-ekf, rnn, gpr-dbn, gpr-ekf, vai-pf. Default: all six.")
MODEL_HELP = ("Model folder written by `bayesense softrobot train --out DIR`. Default: your own trained "
              "models in the user cache ($BAYESENSE_CACHE/softrobot, default ~/.cache/bayesense/softrobot) "
              "if present, else the models shipped with the package, else trained once into the cache.")


def _methods(values: list[str] | None) -> list[str]:
    from .experiments.softrobot import METHODS

    if not values:
        return list(METHODS)
    out: list[str] = []
    for v in values:
        for name in (p.strip().lower() for p in v.split(",")):
            if not name:
                continue
            if name not in METHODS:
                raise ConfigError(f"unknown method {name!r}; choose from {', '.join(METHODS)}")
            if name not in out:
                out.append(name)
    if not out:
        raise ConfigError(f"no method given; choose from {', '.join(METHODS)}")
    return out


def _load(model: Path | None):
    from .experiments import softrobot as S
    from .progress import progress_bar

    if model is not None:
        return S.load_models(model), str(model)
    d = S.default_model_dir()
    if (d / S.MANIFEST).exists():
        return S.load_models(), str(d)
    err_console.print(f"no soft-robot models yet: training them once into {d} (first use only, a few minutes)", markup=False, highlight=False)
    with progress_bar("training default soft-robot models", len(S.TRAIN_STAGES), True) as adv:
        models = S.train_models(0, progress=lambda s: adv(1))
    S.save_models(models, d)
    return models, str(d)


DATA_HELP_TRAIN = ("Train from your own log (CSV or Parquet), one row per sample at --rate: nominal pressure \\[kPa], "
                   "angle label \\[deg] and sensor voltage \\[V] (columns --pressure-col, --angle-col, --sensor-col; an "
                   "optional --time-col is checked against the rate). The first rows train, the last "
                   "--valid-fraction validate. Default: the simulated rig's 28,000-sample record.")
RATE_HELP = "Sample rate of the log in Hz (with --data). Default: 25, the rig's rate."
COL_HELPS = {"pressure": "Column of the nominal pressure in kPa (with --data). Default: pressure_kpa.",
             "angle": "Column of the angle label in deg (with --data). Default: angle_deg.",
             "sensor": "Column of the sensor voltage in V (with --data). Default: sensor_v.",
             "time": "Optional column of sample times in s, checked against --rate (with --data). Default: time_s."}


def _log_columns(data: Path | None, rate: float | None, pressure_col, angle_col, sensor_col, time_col):
    """The --data options resolved to (rate, LogColumns); refuses them without --data (never ignored)."""
    from .experiments.softrobot_data import SAMPLE_RATE_HZ, LogColumns

    given = {"--rate": rate, "--pressure-col": pressure_col, "--angle-col": angle_col, "--sensor-col": sensor_col,
             "--time-col": time_col}
    if data is None:
        used = [k for k, v in given.items() if v is not None]
        if used:
            raise ConfigError(f"{', '.join(used)} only {'applies' if len(used) == 1 else 'apply'} to a log given "
                              "with --data")
        return None, None
    d = LogColumns()
    cols = LogColumns(pressure=pressure_col or d.pressure, angle=angle_col or d.angle, sensor=sensor_col or d.sensor,
                      time=time_col or d.time)
    return (SAMPLE_RATE_HZ if rate is None else float(rate)), cols


@softrobot_app.command("train")
def softrobot_train(
    out: Path = typer.Option(None, "--out", help="Folder to write the models into (GPs, CVAEs, PolyFit, RNN and "
                             "models.json; earlier bayesense models there are replaced, other files kept). Default: "
                             "the user cache, which `filter` and `benchmark` then use."),
    seed: int = seed_option(),
    quick: bool = typer.Option(False, "--quick", metavar="", help="Tiny models on a short record (seconds; for smoke tests, "
                               "not for estimation)."),
    data: Path = typer.Option(None, "--data", help=DATA_HELP_TRAIN),
    rate: float = typer.Option(None, "--rate", help=RATE_HELP),
    pressure_col: str = typer.Option(None, "--pressure-col", help=COL_HELPS["pressure"]),
    angle_col: str = typer.Option(None, "--angle-col", help=COL_HELPS["angle"]),
    sensor_col: str = typer.Option(None, "--sensor-col", help=COL_HELPS["sensor"]),
    time_col: str = typer.Option(None, "--time-col", help=COL_HELPS["time"]),
    valid_fraction: float = typer.Option(None, "--valid-fraction", help="Share of the log's last rows held out for "
                                         "validation (with --data; the simulator's protocol: 0.2, its fifth epoch)."),
):
    """Fit every model on the simulated rig's training record (the paper's 28,000 samples) or on your log (--data)."""
    from .experiments import softrobot as S
    from .experiments import softrobot_data as D
    from .progress import progress_bar

    r, cols = _log_columns(data, rate, pressure_col, angle_col, sensor_col, time_col)
    if data is None and valid_fraction is not None:
        raise ConfigError("--valid-fraction only applies to a log given with --data")
    cfg = S.TrainConfig.quick() if quick else S.TrainConfig()
    target = S.check_models_output(out if out is not None else S.user_model_dir(), inputs=[data])
    # read and check the whole file before any training; the models are written only once all succeeded
    records = None if data is None else D.read_training_log(
        data, rate_hz=r, columns=cols, valid_fraction=D.VALID_FRACTION if valid_fraction is None else valid_fraction)
    with progress_bar("softrobot train", len(S.TRAIN_STAGES), True) as adv:
        models = S.train_models(seed, cfg, progress=lambda s: adv(1), data=records)
    path = S.save_models(models, target)
    info = models.info
    where = "the rig's validation epoch" if records is None else f"the last {len(records.valid)} rows of {data}"
    table = Table(title=escape(f"held-out accuracy on {where} (angle labels)"))
    for c in ("model", "kind", "RMSE", "NLL", "fit s"):
        table.add_column(c)
    for name, v in info["gp_validation"].items():
        sp = v["sparse"]
        table.add_row(f"{name} GP", f"VFE U={sp['num_inducing']} N={sp['num_train']}", f"{sp['rmse']:.4g}",
                      f"{sp['nll']:.3f}", f"{sp['fit_seconds']:.1f}")
        if "exact_subset" in v:
            ex = v["exact_subset"]
            table.add_row(f"{name} GP", f"exact N={ex['num_train']}", f"{ex['rmse']:.4g}", f"{ex['nll']:.3f}",
                          f"{ex['fit_seconds']:.1f}")
    for name, v in info["cvae_validation"].items():
        table.add_row(f"{name} CVAE", f"ELBO/datum, {v['epochs']} epochs ({v['stop']})", "",
                      f"{-v['best_val_elbo']:.3f}", f"{v['seconds']:.1f}")
    bv = info["baseline_validation"]
    table.add_row("PolyFit", f"degree {bv['polyfit']['degree']}", f"{bv['polyfit']['rmse']:.3f}", "", "")
    table.add_row("RNN", f"GRU, window k={bv['rnn']['window']}", f"{bv['rnn']['rmse']:.3f}", "",
                  f"{info['seconds']['rnn']:.1f}")
    console.print(table)
    if "skipped" in (info.get("calibration") or {}):
        console.print("DBN filter settings: not calibrated (calibration runs the simulated rig); the defaults are kept")
    sec = info["seconds"]
    console.print(f"training time: GPs {sec['gps']:.0f} s, CVAEs {sec['cvaes']:.0f} s, total {sec['total']:.0f} s")
    console.print(f"models written to {path}", markup=False, highlight=False)


@softrobot_app.command("export-data")
def softrobot_export_data(
    out: Path = typer.Option(..., "--out", help="File to write (.csv, or .parquet with the 'data' extra): columns "
                             "time_s, pressure_kpa, sensor_v, angle_deg, one row per 25 Hz sample."),
    signal: str = typer.Option("training", "--signal", help="training (the 28,000-sample record `softrobot train "
                               "--seed` fits on: four training epochs, then the validation epoch) | test1 | test2 | "
                               "test3 (run with its hidden offset and the rig seed `softrobot filter --seed` uses)."),
    angle: str = typer.Option("camera", "--angle", help="Angle column: camera (the noisy labels a lab records) | "
                              "truth (the simulator's true angle, the benchmark's reference)."),
    seed: int = seed_option(),
):
    """Write a simulated rig record as a log file that `train --data` and `filter --data` read."""
    from .experiments import softrobot_data as D

    target = D.check_log_output(out)
    rec, off = D.simulated_log(signal, seed, angle)
    D.write_log(target, rec, source=f"softrobot export-data --signal {signal} --angle {angle} --seed {seed}")
    hidden = f"; hidden offset {off:+g} kPa (not in the file)" if off else ""
    console.print(f"wrote {out}: {len(rec)} rows at {rec.rate_hz:g} Hz, angle = {angle}{hidden}", markup=False, highlight=False)


@softrobot_app.command("filter")
def softrobot_filter(
    pressure_csv: Path = typer.Option(None, "--pressure-csv", help="Run the simulated rig on your nominal pressure "
                                      "sequence: a CSV with a column 'pressure_kpa' (one row per 25 Hz sample, 0-75 "
                                      "kPa; optional 'time_s'). Default: the paper's three test signals."),
    offset_kpa: float = typer.Option(None, "--offset-kpa", help="Hidden regulator offset: the rig applies nominal + "
                                     "offset while the estimators are told the nominal pressure. Default: 0 for a "
                                     "CSV; each test signal's own offset (test3: +5 kPa) otherwise."),
    data: Path = typer.Option(None, "--data", help="Estimate the angle on your own log (CSV or Parquet) from its "
                              "pressure \\[kPa] and sensor \\[V] columns alone, no simulator; an angle column, if "
                              "present, is used only to score the estimates. Not with --pressure-csv."),
    rate: float = typer.Option(None, "--rate", help=RATE_HELP + " Must equal the models' training rate."),
    pressure_col: str = typer.Option(None, "--pressure-col", help=COL_HELPS["pressure"]),
    angle_col: str = typer.Option(None, "--angle-col", help="Column of the reference angle in deg (with --data; "
                                  "optional). Default: angle_deg if the file has it."),
    sensor_col: str = typer.Option(None, "--sensor-col", help=COL_HELPS["sensor"]),
    time_col: str = typer.Option(None, "--time-col", help=COL_HELPS["time"]),
    method: list[str] = typer.Option(None, "--method", help=METHODS_HELP),
    model: Path = typer.Option(None, "--model", help=MODEL_HELP),
    json_out: Path = typer.Option(None, "--json", help="Write methods.<name>.{nrmse_pct, step_ms_median, "
                                  "coverage_95} (per-signal values; with --data also the per-step mean_deg and "
                                  "var_deg2) to this JSON file."),
    csv_out: Path = typer.Option(None, "--csv", help="With --data: write the per-step estimates (time_s, inputs, "
                                 "<method>_mean_deg, <method>_var_deg2) to this CSV file."),
    report: Path = typer.Option(None, "--report", help="Write an HTML report (index.html + figures) to this folder."),
    seed: int = seed_option(),
):
    """Estimate the bending angle with the chosen methods: on your log (--data) or on the simulated rig."""
    from .experiments import softrobot as S
    from .outputs import (
        SOFTROBOT_FILTER,
        check_distinct,
        check_json_output,
        check_report_output,
        check_table_output,
        check_table_suffix,
        report_uses,
    )
    from .progress import progress_bar
    from .sim.pneunet_data import TEST_OFFSETS, test_signals

    methods = _methods(method)
    inputs = [data, pressure_csv, model if model is not None else S.default_model_dir()]
    json_out = check_json_output(json_out, inputs, kind=SOFTROBOT_FILTER)
    report = check_report_output(report, inputs)
    if csv_out is not None and data is not None:
        csv_out = check_table_output(check_table_suffix(csv_out, "--csv"), "--csv",
                                     lambda n: n[:1] == ["time_s"] and any(c.endswith("_mean_deg") for c in n),
                                     "a per-step estimates table", inputs)
    check_distinct({"--json": json_out, "--csv": csv_out}, {"--report": (report, report_uses)})
    if data is not None:
        if pressure_csv is not None:
            raise ConfigError("give either --data (your log) or --pressure-csv (a sequence for the simulated rig), not both")
        if offset_kpa is not None:
            raise ConfigError("--offset-kpa sets the simulated rig's hidden offset; it does not apply to a log (--data)")
        return _filter_log(data, _log_columns(data, rate, pressure_col, angle_col, sensor_col, time_col), angle_col,
                           methods, model, json_out, csv_out, report, seed)
    _log_columns(None, rate, pressure_col, angle_col, sensor_col, time_col)
    if csv_out is not None:
        raise ConfigError("--csv writes per-step estimates of a log; it needs --data")
    if pressure_csv is not None:
        u = S.read_pressure_csv(pressure_csv)
        signals = {pressure_csv.stem: (u, 0.0 if offset_kpa is None else float(offset_kpa))}
    else:
        signals = {k: (v, TEST_OFFSETS[k] if offset_kpa is None else float(offset_kpa)) for k, v in test_signals().items()}
    models, where = _load(model)
    for name, (u, off) in signals.items():  # refuse bad input before any work
        S.validate_nominal_pressure(u, off, models.pressure_range_kpa, name=name)
    with progress_bar("softrobot filter", len(signals) * len(methods), True) as adv:
        ev = S.evaluate(models, signals, methods, [seed], progress=adv, keep=report is not None)
    payload = S.filter_payload(ev, signals, seed, where)
    table = Table(title=escape(f"angle estimates (models: {where})"))
    for c in ("method", *[f"{s} nRMSE %" for s in signals], "coverage 95%", "step ms (median)"):
        table.add_column(c, justify="right")
    for m, r in payload["methods"].items():
        cov = r["coverage_95"]
        table.add_row(m, *[f"{r['per_signal'][s]['nrmse_pct']:.2f}" for s in signals],
                      "-" if cov is None else f"{cov:.3f}", f"{r['step_ms_median']:.3f}")
    console.print(table)
    _write_json(json_out, payload)
    if report is not None:
        from .report import softrobot_filter_report

        config = {"mode": "simulated rig", "pressure_csv": None if pressure_csv is None else str(pressure_csv),
                  "signals": payload["signals"], "methods": methods, "seed": seed, "model": where,
                  "dbn_config": models.dbn_config.to_json()}
        console.print(f"report: {softrobot_filter_report(report, ev, signals, payload, config)}", markup=False, highlight=False)


def _filter_log(data: Path, rate_cols, angle_col, methods, model, json_out, csv_out, report, seed) -> None:
    """``filter --data``: every check of the file first, then the models, the estimates, the outputs."""
    from .experiments import softrobot as S
    from .experiments import softrobot_data as D
    from .progress import progress_bar

    rate, cols = rate_cols
    rec = D.read_log(data, rate_hz=rate, columns=cols, angle="optional" if angle_col is None else "required",
                     min_rows=S.MIN_SAMPLES)
    models, where = _load(model)
    with progress_bar("softrobot filter", len(methods), True) as adv:
        res = S.filter_log(models, rec, methods, seed, progress=adv)
    payload = S.log_filter_payload(res, where, cols.to_json())
    scored = rec.camera_deg is not None
    table = Table(title=escape(f"angle estimates on {data} ({len(rec)} rows, {rec.rate_hz:g} Hz; models: {where})")
                  + ("" if scored else " — no angle column: estimates only"))
    for c in ("method", "nRMSE %", "coverage 95%", "step ms (median)", "final estimate [deg]"):
        table.add_column(escape(c), justify="right")  # a header is markup: "[deg]" would vanish
    for m, r in payload["methods"].items():
        e = res.estimates[m]
        final = f"{e.mean[-1]:.2f}" + ("" if e.var is None else f" ± {max(float(e.var[-1]), 0.0) ** 0.5:.2f}")
        table.add_row(m, "-" if r["nrmse_pct"] is None else f"{r['nrmse_pct']:.2f}",
                      "-" if r["coverage_95"] is None else f"{r['coverage_95']:.3f}", f"{r['step_ms_median']:.3f}", final)
    console.print(table)
    _write_json(json_out, payload)
    if csv_out is not None:
        D.write_columns(csv_out, S.log_filter_columns(res), source="softrobot filter --csv")
        console.print(f"wrote {csv_out}", markup=False, highlight=False)
    if report is not None:
        from .report import softrobot_log_report

        config = {"mode": "log", "data": str(data), "rate_hz": rate, "columns": cols.to_json(), "methods": methods,
                  "seed": seed, "model": where, "dbn_config": models.dbn_config.to_json()}
        console.print(f"report: {softrobot_log_report(report, res, payload, config)}", markup=False, highlight=False)


@softrobot_app.command("benchmark")
def softrobot_benchmark(
    seeds: int = typer.Option(5, "--seeds", min=1, help="Rig runs (and PF random streams) per test signal; Table I "
                              "reports the mean and std over them."),
    out: Path = typer.Option(Path("out/softrobot"), "--out", help="Folder for softrobot.json and the figures "
                             "(fig8_data.png, fig10_estimates.png, fig12_particles.png)."),
    quick: bool = typer.Option(False, "--quick", metavar="", help="CI smoke size: one seed, 16 s of each test signal."),
    model: Path = typer.Option(None, "--model", help=MODEL_HELP),
    seed: int = seed_option(extra=" Seeds used: SEED, SEED+1, ..."),
    report: Path = typer.Option(None, "--report", help="Also write an HTML report (index.html + figures) to this folder."),
):
    """The soft-robot paper's Table I: nRMSE of the six estimators on the three tests, latency, coverage, figures."""
    from .experiments import softrobot as S
    from .outputs import SOFTROBOT_BENCHMARK, check_report_output, check_results_output
    from .progress import progress_bar

    inputs = [model if model is not None else S.default_model_dir()]
    out = check_results_output(out, "softrobot.json", ["fig8_data.png", "fig10_estimates.png", "fig12_particles.png"],
                               inputs, kind=SOFTROBOT_BENCHMARK)
    report = check_report_output(report, inputs)
    cfg = S.BenchmarkConfig.quick() if quick else S.BenchmarkConfig(seeds=seeds)
    models, where = _load(model)
    with progress_bar("softrobot benchmark", (cfg.seeds * 3 + cfg.robustness_runs) * len(S.METHODS), True) as adv:
        result = S.run_benchmark(models, cfg, seed=seed, out_dir=out, progress=adv)
    console.print(S.format_table(result), highlight=False)
    console.print(f"models: {where}", markup=False, highlight=False)
    console.print(f"wrote {Path(out) / 'softrobot.json'} and figures in {out} ({result['seconds']:.0f} s)", markup=False, highlight=False)
    if report is not None:
        from .report import softrobot_benchmark_report

        console.print(f"report: {softrobot_benchmark_report(report, result, out, {'model': where, 'seed': seed})}", markup=False, highlight=False)
