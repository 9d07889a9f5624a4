"""Tests of the command line: the viscosity commands, ``main()``'s error handling, demo options.

The CLI is thin (STYLE.md, habit 9), so its reference answers are the library calls it wraps:
the JSON a command writes equals the library's result for the same options. Bad input must end
in exit code 2 and exactly one line ``error: ...`` on stderr, never a traceback; options are
validated before any default model is loaded (which could mean training one first).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import typer

from bayesense import cli
from bayesense.experiments import viscosity as V
from test_experiments_viscosity import KEYS, foreign_gp, viscosity_gp

REAL_TRAIN = V.train_sensor_model


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("visc_model")
    V.save_sensor_model(viscosity_gp(), d)
    return d


@pytest.fixture(scope="module")
def bad_models(tmp_path_factory):
    d = tmp_path_factory.mktemp("bad_models")
    soft = V.save_sensor_model(foreign_gp("softrobot"), d / "soft")
    junk = d / "junk.safetensors"
    junk.write_bytes(np.random.default_rng(0).bytes(4096))
    return {"soft": soft, "junk": junk, "missing": d / "nonexistent"}


@pytest.fixture(autouse=True)
def isolated_cache(tmp_path, monkeypatch):
    """No test may see (or train into) the user's model cache; training the default model is an error."""
    monkeypatch.setenv("BAYESENSE_CACHE", str(tmp_path / "cache"))

    def no_training(*a, **k):
        raise AssertionError("a default model must not be trained here")

    monkeypatch.setattr(V, "train_sensor_model", no_training)


def run(capsys, *argv):
    rc = cli.main(list(argv))
    out = capsys.readouterr()
    return rc, out.out, out.err


def assert_one_error_line(rc, err, *needles):
    assert rc == 2, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], (n, lines[0])


# ------------------------------------------------------------------------------------------------
# bad input -> exit 2, one line
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("args", "needle"), [
    (["--viscosity", "0"], "viscosity"),
    (["--viscosity", "-5"], "viscosity"),
    (["--viscosity", "nan"], "viscosity"),
    (["--viscosity", "inf"], "viscosity"),
    (["--viscosity", "30", "--steps", "0"], "steps"),
    (["--viscosity", "30", "--strategy", "bogus"], "bogus"),
    (["--viscosity", "30", "--prior-var", "0"], "prior"),
    ([], "--viscosity"),
    (["--viscosity", "1e-3"], "[0.1, 10000] cSt"),
    (["--viscosity", "30", "--steps", "99999999999999999999"], "1 … 200"),
    (["--viscosity", "30", "--steps", "201"], "1 … 200"),
    (["--viscosity", "30", "--seed", "-1"], "--seed"),
    (["--viscosity", "30", "--seed", "99999999999999999999"], "--seed"),
    (["--viscosity", "30", "--prior-mean", "400"], "prior mean must lie in [-1, 4]"),
    (["--viscosity", "30", "--prior-var", "1e300"], "prior variance must be at most 100"),
    (["--viscosity", "30", "--time-cap-ms", "0"], "--time-cap-ms must be a number of ms > 0"),
    (["--viscosity", "30", "--time-cap-ms", "-1"], "--time-cap-ms must be a number of ms > 0"),
    (["--viscosity", "30", "--time-cap-ms", "nan"], "--time-cap-ms must be a number of ms > 0"),
    (["--viscosity", "30", "--strategy", "grid", "--time-cap-ms", "100"], "grid strategy has none"),
    (["--viscosity", "30", "--rate", "25"], "--rate"),
    (["--observations", "x.csv", "--steps", "2", "--strategy", "grid"], "--strategy, --steps do not apply"),
    (["--observations", "x.csv", "--seed", "3"], "--seed does not apply"),
    (["--observations", "x.csv", "--density", "900"], "--density does not apply"),
    (["--viscosity", "30", "--density", "nan"], "density must be a finite number > 0"),
    (["--viscosity", "30", "--density", "-1"], "density must be a finite number > 0"),
    (["--viscosity", "30", "--density", "50"], "the contents must fit"),
    (["--viscosity", "30", "--json", "/dev/null"], "not a regular file"),
    (["--viscosity", "30", "--json", "/proc/x/y.json"], "cannot write into /proc"),
    (["--viscosity", "30", "--report", "/proc/x/r"], "cannot write into /proc"),
])
def test_estimate_bad_options(capsys, model_dir, args, needle):
    rc, _, err = run(capsys, "viscosity", "estimate", *args, "--model", str(model_dir))
    assert_one_error_line(rc, err, needle)


@pytest.mark.parametrize("args", [["--viscosity", "0"], ["--viscosity", "nan"], ["--viscosity", "30", "--steps", "0"],
                                  ["--viscosity", "30", "--strategy", "bogus"], ["--viscosity", "30", "--density", "0"]])
def test_estimate_validates_before_loading_the_default_model(capsys, args):
    """Without --model the default model may not exist yet (it would be trained): check first."""
    rc, _, err = run(capsys, "viscosity", "estimate", *args)
    assert_one_error_line(rc, err)


@pytest.mark.parametrize("which", ["missing", "soft", "junk"])
def test_estimate_bad_model_files(capsys, bad_models, which):
    rc, _, err = run(capsys, "viscosity", "estimate", "--viscosity", "30", "--steps", "1",
                     "--model", str(bad_models[which]))
    assert_one_error_line(rc, err, {"missing": "no model", "soft": "softrobot", "junk": "junk"}[which])


def test_error_messages_are_literal_text(capsys, tmp_path):
    """Paths (or messages) with rich-markup look-alikes are printed as they are, on one line."""
    weird = tmp_path / "[bold]x" / "[/y]" / "m"
    rc, _, err = run(capsys, "viscosity", "estimate", "--viscosity", "30", "--model", str(weird))
    assert_one_error_line(rc, err, str(weird))


def test_console_script_exits_2_without_traceback(model_dir, tmp_path):
    exe = Path(sys.executable).with_name("bayesense")
    env = {**os.environ, "BAYESENSE_CACHE": str(tmp_path / "cache")}
    p = subprocess.run([str(exe), "viscosity", "estimate", "--viscosity", "0", "--model", str(model_dir)],
                       capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    lines = p.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "viscosity" in lines[0]


def test_usage_errors_exit_2_without_traceback(capsys, model_dir):
    for argv in (["viscosity", "estimate", "--bogus"], ["viscosity", "estimate", "--steps", "abc"],
                 ["viscosity", "nosuchcommand"]):
        rc, _, err = run(capsys, *argv)
        assert rc == 2 and "Traceback" not in err, (argv, err)
        lines = err.strip().splitlines()  # one line, like bayesense's own errors
        assert len(lines) == 1 and lines[0].startswith("error: ") and "--help" in lines[0], (argv, err)


def test_train_bad_options_leave_one_line(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(V, "train_sensor_model", REAL_TRAIN)  # it refuses these before collecting data
    for args, needle in ((["--kind", "bogus"], "bogus"), (["--points", "10"], "points")):
        rc, _, err = run(capsys, "viscosity", "train", *args, "--out", str(tmp_path / "m"))
        assert_one_error_line(rc, err, needle)
    assert not (tmp_path / "m").exists()


def test_internal_errors_are_one_line_exit_1(capsys, model_dir, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("boom [/x]\nsecond line")

    monkeypatch.setattr(V, "run_estimation", boom)
    rc, _, err = run(capsys, "viscosity", "estimate", "--viscosity", "30", "--model", str(model_dir))
    assert rc == 1
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("internal error: RuntimeError: boom [/x] second line")
    monkeypatch.setenv("BAYESENSE_DEBUG", "1")
    with pytest.raises(RuntimeError, match="boom"):
        cli.main(["viscosity", "estimate", "--viscosity", "30", "--model", str(model_dir)])


# ------------------------------------------------------------------------------------------------
# help
# ------------------------------------------------------------------------------------------------
def _commands():
    cli._register_optional()
    root = typer.main.get_command(cli.app)
    out = []

    def walk(cmd, path):
        if hasattr(cmd, "commands"):  # a group (typer vendors its own click)
            for name, sub in cmd.commands.items():
                walk(sub, [*path, name])
        else:
            out.append((path, cmd))

    walk(root, [])
    return out


def test_every_command_has_help_naming_each_option(capsys):
    cmds = _commands()
    names = {" ".join(p) for p, _ in cmds}
    assert {"viscosity train", "viscosity estimate", "viscosity benchmark", "demo"} <= names
    for path, cmd in cmds:
        rc, out, err = run(capsys, *path, "--help")
        assert rc == 0, (path, err)
        assert "Traceback" not in out + err
        for param in cmd.params:
            for opt in param.opts:
                if opt.startswith("--"):
                    assert opt in out, (path, opt)


def test_root_help(capsys):
    rc, out, _ = run(capsys, "--help")
    assert rc == 0 and "viscosity" in out and "softrobot" in out


# ------------------------------------------------------------------------------------------------
# demo: options only (the demo itself needs shipped models)
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("args", "needle"), [(["--signal", "bogus"], "bogus"), (["--viscosity", "0"], "viscosity"),
                                              (["--viscosity", "nan"], "viscosity")])
def test_demo_bad_options(capsys, monkeypatch, tmp_path, args, needle):
    def no_models(*a, **k):
        raise AssertionError("options must be checked before any model is loaded")

    monkeypatch.setattr(V, "load_sensor_model", no_models)
    rc, _, err = run(capsys, "demo", *args, "--report", str(tmp_path / "demo"))
    assert_one_error_line(rc, err, needle)
    assert not (tmp_path / "demo").exists()


# ------------------------------------------------------------------------------------------------
# working runs
# ------------------------------------------------------------------------------------------------
def test_estimate_writes_json(capsys, model_dir, tmp_path):
    out = tmp_path / "out.json"
    rc, stdout, err = run(capsys, "viscosity", "estimate", "--viscosity", "30", "--steps", "3",
                          "--model", str(model_dir), "--json", str(out))
    assert rc == 0, err
    js = json.loads(out.read_text())
    assert js["true_log10_cst"] == pytest.approx(np.log10(30.0), rel=1e-15)
    assert js["strategy"] == "active" and len(js["steps"]) == 3
    for row in js["steps"]:
        assert set(KEYS) <= set(row)
    assert (js["steps"][0]["frequency_hz"], js["steps"][0]["angle_deg"]) == V.FIRST_ACTION
    v = [r["variance"] for r in js["steps"]]
    assert v == sorted(v, reverse=True)
    assert "step  3" in stdout


def test_estimate_json_equals_the_library_run(capsys, model_dir, tmp_path):
    out = tmp_path / "grid.json"
    rc, _, err = run(capsys, "viscosity", "estimate", "--viscosity", "120", "--steps", "3", "--strategy", "grid",
                     "--seed", "4", "--prior-mean", "1.0", "--prior-var", "0.5", "--model", str(model_dir),
                     "--json", str(out), "--report", str(tmp_path / "rep"))
    assert rc == 0, err
    ref = V.run_estimation(V.load_sensor_model(model_dir), 120.0, "grid", 3, 4, prior=(1.0, 0.5)).to_json()
    got = json.loads(out.read_text())
    for a, b in zip(got["steps"], ref["steps"], strict=True):
        for k in ("step", "frequency_hz", "angle_deg", "mean", "variance"):
            assert a[k] == b[k]
    assert got["prior"] == {"mean": 1.0, "variance": 0.5}
    assert (tmp_path / "rep" / "index.html").exists()


def test_estimate_density_sets_the_bottle_and_is_recorded(capsys, model_dir, tmp_path):
    """--density gives the library's run with that density; the JSON records the bottle's density
    (the built-in liquid's without the option)."""
    gp = V.load_sensor_model(model_dir)
    for extra, rho in (([], 1195.0), (["--density", "911"], 911.0)):
        out = tmp_path / f"d{len(extra)}.json"
        rc, _, err = run(capsys, "viscosity", "estimate", "--viscosity", "30", "--steps", "3", "--strategy", "random",
                         "--seed", "2", "--model", str(model_dir), "--json", str(out), *extra)
        assert rc == 0, err
        got = json.loads(out.read_text())
        assert got["density_kg_m3"] == rho
        ref = V.run_estimation(gp, 30.0, "random", 3, 2, density_kg_m3=float(extra[1]) if extra else None).to_json()
        assert [r["mean"] for r in got["steps"]] == [r["mean"] for r in ref["steps"]]


def test_outputs_never_replace_what_bayesense_did_not_write(capsys, model_dir, tmp_path):
    """Checked before the run: another program's file, a folder, the command's own input; an earlier
    result is replaced; a report keeps the folder's other files."""
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes")
    base = ["viscosity", "estimate", "--viscosity", "30", "--steps", "2", "--model", str(model_dir)]
    rc, out, err = run(capsys, *base, "--json", str(notes))
    assert_one_error_line(rc, err, "is not a viscosity estimate result written by bayesense")
    assert "step" not in out and notes.read_text() == "my notes"  # refused before the first step
    model_file = model_dir / "model.safetensors"
    before = model_file.read_bytes()
    rc, _, err = run(capsys, *base, "--json", str(model_file))
    assert_one_error_line(rc, err, "is an input of this command")
    assert model_file.read_bytes() == before
    res = tmp_path / "res.json"
    for _ in range(2):  # a second run replaces the first run's result
        rc, _, err = run(capsys, *base, "--json", str(res))
        assert rc == 0, err
    assert "bayesense_version" in json.loads(res.read_text())
    assert json.loads(res.read_text())["result"] == "viscosity estimate"
    soft = tmp_path / "soft.json"  # a result of another kind: refused, naming what it is and what would be written
    soft.write_text(json.dumps({"result": "softrobot filter", "experiment": "softrobot", "methods": {},
                                "bayesense_version": "0.1.0"}))
    before = soft.read_bytes()
    rc, out, err = run(capsys, *base, "--json", str(soft))
    assert_one_error_line(rc, err, "exists and is a bayesense softrobot filter result, not a viscosity estimate "
                          "result; refusing to replace it")
    assert "step" not in out and soft.read_bytes() == before
    proj = tmp_path / "proj"
    (proj / "src").mkdir(parents=True)
    (proj / "src" / "main.py").write_text("code")
    rc, _, err = run(capsys, *base, "--report", str(proj))
    assert rc == 0, err
    assert (proj / "src" / "main.py").read_text() == "code" and (proj / "index.html").exists()
    rc, _, err = run(capsys, *base, "--report", str(notes))
    assert_one_error_line(rc, err, "is a file, not a folder")
    assert notes.read_text() == "my notes"
    rc, _, err = run(capsys, "viscosity", "train", "--out", str(notes), "--points", "30", "--kind", "fitc")
    assert_one_error_line(rc, err, "is not a model file written by bayesense")
    assert notes.read_text() == "my notes"


def test_model_file_without_extension_loads(capsys, model_dir, tmp_path):
    f = tmp_path / "mymodel"
    f.write_bytes((model_dir / "model.safetensors").read_bytes())
    rc, _, err = run(capsys, "viscosity", "estimate", "--viscosity", "30", "--steps", "1", "--model", str(f))
    assert rc == 0, err


def test_estimate_from_observations(capsys, model_dir, tmp_path):
    from bayesense.tables import write_csv

    rng = np.random.default_rng(0)
    cols = {"frequency_hz": np.array([0.5, 0.9, 0.4]), "angle_deg": np.array([0.0, 10.0, -20.0])}
    y = np.column_stack([rng.uniform(0.0, 0.2, 3) for _ in range(11)])
    cols.update({f"y{k}": y[:, k] / y.sum(1) for k in range(11)})  # band powers: each row sums to 1
    path = write_csv(tmp_path / "obs.csv", cols)
    out = tmp_path / "obs.json"
    rc, _, err = run(capsys, "viscosity", "estimate", "--observations", str(path), "--model", str(model_dir),
                     "--json", str(out))
    assert rc == 0, err
    ref = V.estimate_from_file(V.load_sensor_model(model_dir), path).to_json()
    got = json.loads(out.read_text())
    assert [(r["mean"], r["variance"]) for r in got["steps"]] == [(r["mean"], r["variance"]) for r in ref["steps"]]
    bad = tmp_path / "bad.csv"
    bad.write_text("frequency_hz,angle_deg," + ",".join(f"y{k}" for k in range(11)) + "\n0.5,0,x" + ",0" * 10 + "\n")
    rc, _, err = run(capsys, "viscosity", "estimate", "--observations", str(bad), "--model", str(model_dir))
    assert_one_error_line(rc, err, "row 1", "y0")
    # band powers are in [0, 1]: a negative or huge value names the file, row and column
    for v in ("-0.1", "1e300"):
        bad.write_text("frequency_hz,angle_deg," + ",".join(f"y{k}" for k in range(11)) + "\n0.5,0,0.1,"
                       + v + ",0.1" * 9 + "\n")
        rc, _, err = run(capsys, "viscosity", "estimate", "--observations", str(bad), "--model", str(model_dir))
        assert_one_error_line(rc, err, str(bad), "row 1", "y1", "band powers")
    # a logged action outside the box: the value as given (not rounded to the edge) and its row
    bad.write_text("frequency_hz,angle_deg," + ",".join(f"y{k}" for k in range(11)) + "\n0.5,0" + ",0.0909" * 11
                   + "\n0.5,-25.0001" + ",0.0909" * 11 + "\n")
    rc, _, err = run(capsys, "viscosity", "estimate", "--observations", str(bad), "--model", str(model_dir))
    assert_one_error_line(rc, err, str(bad), "(row 2)", "-25.0001", "outside the trained box")


def test_benchmark_command_writes_json_figures_and_report(capsys, model_dir, tmp_path, monkeypatch):
    tiny = V.BenchmarkConfig(steps=2, trials={"active": 1, "random": 1, "frequency": 1, "grid": 1},
                             liquids={"water": 1.0}, landscape_grid=11, optimality_beliefs=1, botorch=False,
                             is_quick=True)
    monkeypatch.setattr(V.BenchmarkConfig, "quick", classmethod(lambda cls: tiny))
    out, rep = tmp_path / "bench", tmp_path / "rep"
    rc, stdout, err = run(capsys, "viscosity", "benchmark", "--quick", "--model", str(model_dir), "--out", str(out),
                          "--report", str(rep))
    assert rc == 0, err
    js = json.loads((out / "viscosity.json").read_text())
    assert js["config"]["steps"] == 2 and js["config"]["is_quick"] is True
    assert set(js["strategies"]) == {"active", "random", "frequency", "grid"}
    html = (rep / "index.html").read_text()
    assert html.count("data:image/png;base64,") == len(js["figures"]) >= 4
    assert "steps_to_match" in stdout
    assert js["result"] == "viscosity benchmark"
    # an estimate --json never replaces the benchmark's result (another kind), before any step
    before = (out / "viscosity.json").read_bytes()
    rc, stdout, err = run(capsys, "viscosity", "estimate", "--viscosity", "300", "--steps", "1", "--model",
                          str(model_dir), "--json", str(out / "viscosity.json"))
    assert_one_error_line(rc, err, "is a bayesense viscosity benchmark result, not a viscosity estimate result")
    assert "step" not in stdout and (out / "viscosity.json").read_bytes() == before
    # nor does a benchmark replace an estimate's result saved as its viscosity.json
    est = tmp_path / "bench2"
    est.mkdir()
    rc, _, err = run(capsys, "viscosity", "estimate", "--viscosity", "300", "--steps", "1", "--model",
                     str(model_dir), "--json", str(est / "viscosity.json"))
    assert rc == 0, err
    before = (est / "viscosity.json").read_bytes()
    rc, _, err = run(capsys, "viscosity", "benchmark", "--quick", "--model", str(model_dir), "--out", str(est))
    assert_one_error_line(rc, err, "holds a viscosity.json that is a bayesense viscosity estimate result")
    assert (est / "viscosity.json").read_bytes() == before


# ------------------------------------------------------------------------------------------------
# progress bars (stderr)
# ------------------------------------------------------------------------------------------------
def test_progress_bar(capsys):
    from bayesense.progress import progress_bar

    with progress_bar("quiet", 3, enabled=False) as adv:
        adv(1)
    assert capsys.readouterr().err == ""
    with progress_bar("counting", 3) as adv:
        adv(1)
        adv(2)
    err = capsys.readouterr().err
    assert "counting" in err and "3/3" in err
    with pytest.raises(ValueError, match="boom"), progress_bar("failing", 3) as adv:
        adv(1)
        raise ValueError("boom")
    assert capsys.readouterr().err == ""  # no stale bar above the error line


def test_progress_bar_stages(capsys):
    """One line per stage, the job's placeholder line replaced by the first; a stage that ends before
    its total (early stopping) is shown complete. A plain callback ignores stages."""
    from bayesense.progress import progress_bar, stage

    with progress_bar("placeholder", None) as adv:
        stage(adv, "first stage", 4)
        adv(4)
        stage(adv, "second stage", 10)
        adv(3)
    err = capsys.readouterr().err
    assert "placeholder" not in err
    lines = [ln for ln in err.splitlines() if "stage" in ln]
    assert len(lines) == 2 and "4/4" in lines[0] and "10/10" in lines[1]
    calls = []
    stage(calls.append, "ignored", 3)
    stage(None, "ignored", 3)
    assert calls == []


# ------------------------------------------------------------------------------------------------
# your own data: export the simulator's training set, train from the file, malformed files
# ------------------------------------------------------------------------------------------------
ROUND_TRIP = {"points": 300, "seed": 3}  # 100 recordings per liquid; train_sensor_model then uses U = N_train


@pytest.fixture(scope="module")
def simulator_models():
    """The reference: training directly from the simulated rig (as `viscosity train --seed 3 --points 300`)."""
    kw = {"seed": ROUND_TRIP["seed"], "n_points": ROUND_TRIP["points"]}
    rec = _StageRecorder()
    return {"auto": REAL_TRAIN(**kw, progress=rec).model, "vfe": REAL_TRAIN(**kw, kind="vfe").model,
            "stages": rec.stages}


class _StageRecorder:
    """A progress callback that shows stages: records each stage's (description, total, units done)."""

    def __init__(self):
        self.stages = []

    def __call__(self, n=1):
        self.stages[-1][2] += n

    def stage(self, description, total):
        self.stages.append([description, total, 0])


def test_training_reports_its_stages(simulator_models):
    """Training announces its four stages with their totals; each is advanced, never past its total
    (the fits may stop early: fewer rounds than the total; the bar then shows the stage complete)."""
    st = simulator_models["stages"]
    assert [(d.split(" (")[0], t) for d, t, _ in st] == [
        ("collecting recordings", ROUND_TRIP["points"]), ("fitting FITC", V.FIT_PHASES * V.FIT_MAX_ROUNDS),
        ("fitting VFE", V.FIT_PHASES * V.FIT_MAX_ROUNDS), ("fitting the noise model", 3)]
    assert st[0][2] == ROUND_TRIP["points"] and st[3][2] == 3
    assert all(0 < done <= total for _, total, done in st[1:3])


def _probe_inputs():
    th, f, a = np.meshgrid(np.linspace(-0.5, 3.5, 5), np.linspace(0.3, 1.1, 7), np.linspace(-25, 25, 3), indexing="ij")
    import torch

    return torch.as_tensor(np.column_stack([th.ravel(), f.ravel(), a.ravel()]), dtype=torch.float64)


def _export_and_train(capsys, tmp_path, *extra_export, kind="auto"):
    f = tmp_path / ("train_raw.csv" if "--raw" in extra_export else "train.csv")
    rc, _, err = run(capsys, "viscosity", "export-data", "--out", str(f), "--points", str(ROUND_TRIP["points"]),
                     "--seed", str(ROUND_TRIP["seed"]), *extra_export)
    assert rc == 0, err
    rc, _, err = run(capsys, "viscosity", "train", "--data", str(f), "--seed", str(ROUND_TRIP["seed"]),
                     "--kind", kind, "--out", str(tmp_path / "m"))
    assert rc == 0, err
    return f, V.load_sensor_model(tmp_path / "m")


def test_feature_file_round_trip_gives_the_simulator_model(capsys, tmp_path, monkeypatch, simulator_models):
    """The feature form holds the simulator's numbers exactly (repr of float64), with grasp ids: the
    same inputs, split and fit, so the model is the same bit for bit."""
    monkeypatch.setattr(V, "train_sensor_model", REAL_TRAIN)
    _, gp = _export_and_train(capsys, tmp_path)
    ref = simulator_models["auto"]
    assert gp.kind == ref.kind and gp.meta["num_valid"] == ref.meta["num_valid"] > 0
    for k, m in ref.meta["validation"].items():
        assert (gp.meta["validation"][k]["nll"], gp.meta["validation"][k]["rmse"]) == (m["nll"], m["rmse"])
    X = _probe_inputs()
    (m1, v1), (m2, v2) = gp.predict(X), ref.predict(X)
    assert (m1 == m2).all() and (v1 == v2).all()


def test_raw_file_round_trip_gives_the_simulator_model(capsys, tmp_path, monkeypatch, simulator_models):
    """The raw form holds the simulator's counts exactly; the reader runs each recording through
    features_from_texels on its own, while the simulator featurizes a liquid's recordings in one
    batch, padded to the batch's widest set of varying texels. The padding changes the size of the
    eigenproblem and so the rounding: features agree to ≲ 1e-14 (bound 1e-13 ≈ 450 ulp of 1), and
    the log-floor targets ln(y + 0.02) then move by ≤ 1e-13 / 0.02 = 5e-12. VFE's objective is
    smooth in the targets, so its fit moves by a small multiple of that: rel 1e-9 leaves a factor
    200. (FITC's fit amplifies such differences far more — its L-BFGS path branches — so the exact
    comparison is made with VFE; the feature-form round trip above is exact for both.)"""
    from bayesense.features.tactile import features_from_texels
    from bayesense.sim.bottle_data import collect_training_data
    from bayesense.tables import read_viscosity_training

    monkeypatch.setattr(V, "train_sensor_model", REAL_TRAIN)
    f, gp = _export_and_train(capsys, tmp_path, "--raw", kind="vfe")
    d = collect_training_data(n_points=ROUND_TRIP["points"], seed=ROUND_TRIP["seed"], keep_texels=True)
    s = read_viscosity_training(f)
    assert s.form == "raw" and s.rate_hz == 30.0
    np.testing.assert_array_equal(s.theta, d.theta)
    np.testing.assert_array_equal(s.actions, d.actions)
    np.testing.assert_array_equal(s.groups, d.grasp_id)
    # the reader's features are features_from_texels of each recording, bit for bit
    np.testing.assert_array_equal(s.features, np.stack([features_from_texels(x, 30.0) for x in d.texels]))
    np.testing.assert_allclose(s.features, d.features, rtol=0, atol=1e-13)
    ref = simulator_models["vfe"]
    assert gp.meta["num_valid"] == ref.meta["num_valid"]
    for key in ("nll", "rmse"):
        assert gp.meta["validation"]["vfe"][key] == pytest.approx(ref.meta["validation"]["vfe"][key], rel=1e-9, abs=0)
    X = _probe_inputs()
    (m1, v1), (m2, v2) = gp.predict(X), ref.predict(X)
    np.testing.assert_allclose(m1.numpy(), m2.numpy(), rtol=1e-9, atol=1e-9 * float(m2.abs().max()))
    np.testing.assert_allclose(v1.numpy(), v2.numpy(), rtol=1e-9, atol=0)


def test_export_data_parquet_and_bad_options(capsys, tmp_path):
    pytest.importorskip("pyarrow")
    from bayesense.tables import read_viscosity_training

    for raw in ([], ["--raw"]):
        rc, _, err = run(capsys, "viscosity", "export-data", "--out", str(tmp_path / "t.parquet"), "--points", "30", *raw)
        assert rc == 0, err
        rc, _, err = run(capsys, "viscosity", "export-data", "--out", str(tmp_path / "t.csv"), "--points", "30", *raw)
        assert rc == 0, err
        a, b = read_viscosity_training(tmp_path / "t.parquet"), read_viscosity_training(tmp_path / "t.csv")
        assert a.form == b.form == ("raw" if raw else "features")
        np.testing.assert_array_equal(a.features, b.features)
        np.testing.assert_array_equal(a.groups, b.groups)
    for args, needle in ((["--points", "10"], "points"), (["--out", str(tmp_path / "x.json")], "a .csv or a .parquet"),
                         (["--out", str(tmp_path)], "folder")):
        argv = ["viscosity", "export-data", "--out", str(tmp_path / "bad.csv"), *args]
        rc, _, err = run(capsys, *argv)
        assert_one_error_line(rc, err, needle)
    assert not (tmp_path / "bad.csv").exists() and not (tmp_path / "x.json").exists()
    assert not list(tmp_path.glob(".tmp-*"))


def _feature_file_defects():
    head = "log10_cst,frequency_hz,angle_deg," + ",".join(f"y{k}" for k in range(11))
    good = "0.0,0.5,0.0," + ",".join(["0.09"] * 11)
    return {
        "empty": ("", "empty"),
        "missing column": (head.replace(",y7", "") + "\n" + good.rsplit(",", 1)[0] + "\n", "'y7'"),
        "text": (head + "\n" + good + "\n" + good.replace("0.5", "fast", 1) + "\n", "row 2 (line 3) column 'frequency_hz'"),
        "NaN": (head + "\n" + good + "\n" + good[:-4] + "nan\n", "row 2 (line 3) column 'y10'"),
    }


README_RAW_HEADER = "sample,grasp_id,log10_cst,frequency_hz,angle_deg,time_s,texel0,texel1,texel2"


def test_export_data_never_replaces_a_users_file_in_the_documented_layout(capsys, tmp_path):
    """The README's raw header with the user's rows is the user's data: refused, byte for byte kept;
    so is an export without the marker line (another program's, or one of before the marker). An
    export (with its marker) is replaced; it reads back with the marker skipped."""
    from bayesense.tables import read_viscosity_training

    assert README_RAW_HEADER in (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    mine = tmp_path / "my_lab_samples.csv"
    mine.write_text(README_RAW_HEADER + "\n0,0,2.079,0.55,10.0,3.000,212,187,40\n0,0,2.079,0.55,10.0,3.033,215,185,41\n")
    before = mine.read_bytes()
    rc, _, err = run(capsys, "viscosity", "export-data", "--out", str(mine), "--raw", "--points", "30")
    assert_one_error_line(rc, err, "exists and is not a training-data export written by bayesense",
                          "# bayesense", "remove it or give another path")
    assert mine.read_bytes() == before
    f = tmp_path / "sim.csv"
    for _ in range(2):  # the second export replaces the first
        rc, _, err = run(capsys, "viscosity", "export-data", "--out", str(f), "--points", "30")
        assert rc == 0, err
    first, header = f.read_text().splitlines()[:2]
    assert first.startswith("# bayesense ") and first.endswith(": viscosity export-data --points 30 --seed 0")
    assert header.startswith("log10_cst,frequency_hz,angle_deg,grasp_id,y0")
    assert read_viscosity_training(f).features.shape == (30, 11)
    unmarked = tmp_path / "old_export.csv"  # the same export without its marker line
    unmarked.write_text("\n".join(f.read_text().splitlines()[1:]) + "\n")
    rc, _, err = run(capsys, "viscosity", "export-data", "--out", str(unmarked), "--points", "30")
    assert_one_error_line(rc, err, "is not a training-data export written by bayesense")
    from bayesense.experiments import softrobot_data as D

    log = D.write_log(tmp_path / "log.csv", D.simulated_log("test1", 0)[0].segment(0, 40), source="a test")
    rc, _, err = run(capsys, "viscosity", "export-data", "--out", str(log), "--points", "30")
    assert_one_error_line(rc, err, "is another kind of bayesense table", "not a training-data export")


def test_a_full_disk_is_one_error_line_naming_the_path(capsys, model_dir, tmp_path, monkeypatch):
    """ENOSPC (simulated: conftest.fill_the_disk) while writing a result, a model or an export: one
    line `error: cannot write PATH: No space left on device`, exit 2; the file that was there is
    kept byte for byte, and the folder the command would have made is not left behind."""
    from conftest import fill_the_disk

    def trained(**_k):
        gp = viscosity_gp()
        return V.TrainResult(gp, {gp.kind: {"nll": 0.0, "rmse": 0.0, "seconds": 0.0}}, 1, 0)

    monkeypatch.setattr(V, "train_sensor_model", trained)
    res = tmp_path / "res.json"
    rc, _, err = run(capsys, "viscosity", "estimate", "--viscosity", "300", "--steps", "1", "--model",
                     str(model_dir), "--json", str(res))
    assert rc == 0, err
    before = res.read_bytes()
    fill_the_disk(monkeypatch)
    tiny = tmp_path / "tiny"
    for argv, path in (
        (["viscosity", "estimate", "--viscosity", "300", "--steps", "2", "--model", str(model_dir),
          "--json", str(res)], res),
        (["viscosity", "estimate", "--viscosity", "300", "--steps", "2", "--model", str(model_dir),
          "--json", str(tiny / "x.json")], tiny / "x.json"),
        (["viscosity", "train", "--points", "30", "--out", str(tiny / "m")], tiny / "m" / "model.safetensors"),
        (["viscosity", "export-data", "--points", "30", "--out", str(tiny / "x.csv")], tiny / "x.csv"),
    ):
        rc, _, err = run(capsys, *argv)
        lines = err.splitlines()  # after the work's (finished) progress bar, if any
        assert rc == 2 and "Traceback" not in err and [ln for ln in lines if "error" in ln] == lines[-1:], err
        assert lines[-1].startswith(f"error: cannot write {path}: No space left on device"), err
        assert not tiny.exists(), argv
    assert res.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["res.json"]  # no temporary file either


@pytest.mark.parametrize("defect", ["empty", "missing column", "text", "NaN"])
def test_train_on_malformed_feature_file(capsys, tmp_path, monkeypatch, defect):
    monkeypatch.setattr(V, "train_sensor_model", REAL_TRAIN)
    text, needle = _feature_file_defects()[defect]
    bad = tmp_path / "bad.csv"
    bad.write_text(text)
    out = tmp_path / "out"
    rc, _, err = run(capsys, "viscosity", "train", "--data", str(bad), "--out", str(out))
    assert_one_error_line(rc, err, needle)
    assert not out.exists()


@pytest.mark.parametrize("defect", ["missing sample column", "text in a texel", "NaN texel", "wrong rate",
                                    "angle changes within a sample", "theta changes within a sample", "too few frames"])
def test_train_on_malformed_raw_file(capsys, tmp_path, monkeypatch, defect):
    from test_tables import RAW_DEFECTS, raw_rows, raw_text

    monkeypatch.setattr(V, "train_sensor_model", REAL_TRAIN)
    breaker, needle = RAW_DEFECTS[defect]
    bad = tmp_path / "bad.csv"
    bad.write_text(raw_text(*breaker(*raw_rows(3)[:2])))
    out = tmp_path / "out"
    rc, _, err = run(capsys, "viscosity", "train", "--data", str(bad), "--out", str(out))
    assert rc == 2
    import re

    assert len(err.splitlines()) == 1 and re.search(needle, err), err
    assert not out.exists()


def test_estimate_from_raw_observations_equals_the_feature_log(capsys, model_dir, tmp_path):
    from bayesense.tables import read_viscosity_observations, write_csv
    from test_tables import raw_rows, raw_text

    header, rows, _, _ = raw_rows(3, frames=50, rate=25.0)  # 2 s at 25 Hz: the shortest recording allowed
    raw = tmp_path / "raw.csv"
    raw.write_text(raw_text(header, rows))
    acts, y = read_viscosity_observations(raw, rate_hz=25.0)
    cols = {"frequency_hz": acts[:, 0], "angle_deg": acts[:, 1], **{f"y{k}": y[:, k] for k in range(11)}}
    feat = write_csv(tmp_path / "feat.csv", cols)
    got, ref = tmp_path / "raw.json", tmp_path / "feat.json"
    for path, js, extra in ((raw, got, ["--rate", "25"]), (feat, ref, [])):
        rc, _, err = run(capsys, "viscosity", "estimate", "--observations", str(path), "--model", str(model_dir),
                         "--json", str(js), *extra)
        assert rc == 0, err
    a, b = json.loads(got.read_text())["steps"], json.loads(ref.read_text())["steps"]
    assert [(r["mean"], r["variance"]) for r in a] == [(r["mean"], r["variance"]) for r in b] and len(a) == 3
    # at the default 30 Hz the time column disagrees: one line, and checked before the model is loaded
    rc, _, err = run(capsys, "viscosity", "estimate", "--observations", str(raw), "--model", str(model_dir))
    assert_one_error_line(rc, err, "row 2 (line 3) column 'time_s'")
    rc, _, err = run(capsys, "viscosity", "estimate", "--observations", str(raw), "--rate", "4")
    assert_one_error_line(rc, err, "frame rate")


def test_ctrl_c_keeps_the_steps_already_made(capsys, model_dir, tmp_path, monkeypatch):
    """An interrupted run exits 130 and its --json holds the steps made so far, marked as such."""
    real = V.run_estimation

    def interrupted(*a, on_step=None, **k):
        def stop_after_3(rec):
            on_step(rec)
            if rec.step == 3:
                raise KeyboardInterrupt
        return real(*a, on_step=stop_after_3, **k)

    monkeypatch.setattr(V, "run_estimation", interrupted)
    out = tmp_path / "run.json"
    rc, _, err = run(capsys, "viscosity", "estimate", "--viscosity", "30", "--steps", "10", "--model", str(model_dir),
                     "--json", str(out))
    assert rc == 130 and "aborted" in err
    js = json.loads(out.read_text())
    assert js["interrupted_after_step"] == 3 and [s["step"] for s in js["steps"]] == [1, 2, 3]
    ref = real(V.load_sensor_model(model_dir), 30.0, "active", 3, 0)  # the same first steps as an uninterrupted run
    assert [s["mean"] for s in js["steps"]] == [s.mean for s in ref.steps]


def test_paths_print_as_given(capsys, model_dir, tmp_path):
    """A path with rich-markup brackets prints literally (it is not markup), and nothing fails."""
    out = tmp_path / "run[bold]x[/].json"
    rc, stdout, err = run(capsys, "viscosity", "estimate", "--viscosity", "30", "--steps", "1", "--model",
                          str(model_dir), "--json", str(out))
    assert rc == 0, err
    assert f"wrote {out}" in stdout.replace("\n", "") and out.exists()


def test_outputs_of_one_estimate_must_not_collide(capsys, model_dir, tmp_path):
    rep = tmp_path / "rep"
    for json_out, needle in ((rep / "config.json", "writes a file of that name"), (rep, "name the same path")):
        rc, out, err = run(capsys, "viscosity", "estimate", "--viscosity", "30", "--steps", "2", "--model",
                           str(model_dir), "--json", str(json_out), "--report", str(rep))
        assert_one_error_line(rc, err, needle)
        assert "step" not in out and not rep.exists()


def test_the_help_states_the_librarys_step_limit():
    assert cli.MAX_STEPS_HELP == V.MAX_STEPS


def test_version_flag_and_python_m(capsys):
    import platform

    import torch

    import bayesense

    assert cli.main(["--version"]) == 0
    want = f"bayesense {bayesense.__version__} (torch {torch.__version__}, Python {platform.python_version()})"
    assert capsys.readouterr().out.strip() == want
    # `python -m bayesense` is the same command line (exit codes included)
    r = subprocess.run([sys.executable, "-m", "bayesense", "--version"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and r.stdout.strip() == want
    r = subprocess.run([sys.executable, "-m", "bayesense", "viscosity", "estimate", "--viscosity", "-1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "error:" in r.stderr and "Traceback" not in r.stderr


# ------------------------------------------------------------------------------------------------
# review (session 19): inputs refused with a clear one-line error instead of accepted or misreported
# ------------------------------------------------------------------------------------------------
def _band_rows(n, rng):
    """``n`` rows of normalized band powers (each row sums to 1, as features_from_texels gives them)."""
    y = rng.uniform(0.01, 0.2, (n, 11))
    return y / y.sum(1, keepdims=True)


def _write_features(path, y, theta=None, actions=None, rng=None, cst=None):
    """A feature-form file: log10_cst (if given; or viscosity_cst from ``cst``), frequency_hz,
    angle_deg, y0..y10."""
    from bayesense.tables import write_csv

    rng = rng or np.random.default_rng(0)
    n = y.shape[0]
    a = actions if actions is not None else np.column_stack([rng.uniform(0.3, 1.1, n), rng.uniform(-25, 25, n)])
    cols = {} if theta is None else {"log10_cst": np.asarray(theta, dtype=float)}
    if cst is not None:
        cols["viscosity_cst"] = np.asarray(cst, dtype=float)
    cols.update({"frequency_hz": a[:, 0], "angle_deg": a[:, 1], **{f"y{k}": y[:, k] for k in range(11)}})
    return write_csv(path, cols)


def _soft_folder(tmp_path):
    d = tmp_path / "soft"
    d.mkdir()
    (d / "models.json").write_text(json.dumps({"format": "bayesense-softrobot-models", "experiment": "softrobot"}))
    return d


def test_a_soft_robot_model_folder_is_named_as_such(capsys, tmp_path):
    """A: --model at a soft-robot folder (or its models.json) says so, instead of 'no model … train one
    there' (which wrote a viscosity model into it) or 'header too large'."""
    soft = _soft_folder(tmp_path)
    folders = [soft] + ([V.packaged_model_path().parent.parent / "softrobot"]
                        if (V.packaged_model_path().parent.parent / "softrobot" / "models.json").exists() else [])
    for d in folders:
        for m in (d, d / "models.json"):
            rc, out, err = run(capsys, "viscosity", "estimate", "--viscosity", "300", "--model", str(m))
            assert_one_error_line(rc, err, "this is a soft-robot model folder (models.json); expected a viscosity model")
            assert "train one" not in err and "step" not in out
    with pytest.raises(V.ModelFileError, match="soft-robot model folder"):
        V.load_sensor_model(soft)


def test_train_out_refuses_a_soft_robot_folder_and_the_reverse(capsys, tmp_path, monkeypatch):
    """A: `viscosity train --out` into a soft-robot folder, and `softrobot train --out` into a viscosity
    model folder, are refused before any work; nothing is written."""
    monkeypatch.setattr(V, "train_sensor_model", REAL_TRAIN)  # refused before collecting data
    soft = _soft_folder(tmp_path)
    for out in (soft, soft / "model.safetensors"):
        rc, _, err = run(capsys, "viscosity", "train", "--points", "30", "--out", str(out))
        assert_one_error_line(rc, err, "soft-robot model folder (models.json)", "give another path")
        assert sorted(p.name for p in soft.iterdir()) == ["models.json"]
    from bayesense.errors import OutputPathError

    with pytest.raises(OutputPathError, match="soft-robot model folder"):
        V.save_sensor_model(viscosity_gp(), soft)
    visc = tmp_path / "visc"
    V.save_sensor_model(viscosity_gp(), visc)
    before = (visc / "model.safetensors").read_bytes()
    rc, _, err = run(capsys, "softrobot", "train", "--quick", "--out", str(visc))
    assert_one_error_line(rc, err, "holds a viscosity sensor model (model.safetensors)")
    assert sorted(p.name for p in visc.iterdir()) == ["model.safetensors"]
    assert (visc / "model.safetensors").read_bytes() == before


@pytest.mark.parametrize("rho", ["1e8", "1e7", "1e6", "2800"])
def test_estimate_refuses_a_density_too_high_for_the_slosh_model(capsys, model_dir, rho):
    """B: the fill must be at least 0.2 R deep (≈ 2794 kg/m³ for 160 g here); above it one line, no
    numpy warnings, before any shaking."""
    rc, out, err = run(capsys, "viscosity", "estimate", "--viscosity", "300", "--density", rho, "--steps", "2",
                       "--model", str(model_dir))
    assert_one_error_line(rc, err, "shallower than 0.2 × radius = 9 mm", "density in (209.6, 2794] kg/m³")
    assert "RuntimeWarning" not in err and "step" not in out


def test_estimate_observations_rows_must_sum_to_1(capsys, model_dir, tmp_path):
    """C: rows of y0..y10 that are each in [0, 1] but do not sum to 1 are refused, naming the row; values
    written with 3 decimals (sum off by up to 5.5e-3) are accepted."""
    rng = np.random.default_rng(1)
    y = _band_rows(5, rng)
    for d in (3, 4):
        ok = _write_features(tmp_path / f"ok{d}.csv", np.round(y, d))
        rc, _, err = run(capsys, "viscosity", "estimate", "--observations", str(ok), "--model", str(model_dir))
        assert rc == 0, err
    bad = _write_features(tmp_path / "o_sum.csv", np.full((5, 11), 0.5))
    rc, out, err = run(capsys, "viscosity", "estimate", "--observations", str(bad), "--model", str(model_dir))
    assert_one_error_line(rc, err, "row 1 (line 3) columns y0..y10 sum to 5.5", "each row sums to 1")  # line 1: the marker, line 2: the header
    assert "step" not in out
    y3 = y.copy()
    y3[2] *= 1.01  # only row 3 off, by 1 %
    rc, _, err = run(capsys, "viscosity", "estimate", "--observations", str(_write_features(tmp_path / "o3.csv", y3)),
                     "--model", str(model_dir))
    assert_one_error_line(rc, err, "row 3 (line 5) columns y0..y10 sum to 1.01")


def test_train_data_rows_must_sum_to_1(capsys, tmp_path, monkeypatch):
    """C: the training reader shares the rule (its all-zero rows stay allowed)."""
    monkeypatch.setattr(V, "train_sensor_model", REAL_TRAIN)
    rng = np.random.default_rng(2)
    y = _band_rows(30, rng)
    y[7] *= 2
    f = _write_features(tmp_path / "d.csv", y, theta=np.repeat([0.0, 2.0, 3.0], 10), rng=rng)
    rc, _, err = run(capsys, "viscosity", "train", "--data", str(f), "--out", str(tmp_path / "m"))
    assert_one_error_line(rc, err, "row 8 (line 10) columns y0..y10 sum to 2")
    assert not (tmp_path / "m").exists()


@pytest.mark.parametrize(("defect", "needle"), [
    ("consttheta", "needs recordings of at least 2 distinct viscosities (log10_cst), got 1"),
    ("allsame", "needs recordings of at least 2 distinct viscosities (log10_cst), got 1"),
    ("constaction", "needs at least 2 distinct actions (frequency_hz, angle_deg), got 1"),
    ("consty", "the features do not vary over the rows"),
    ("constcst", "2 distinct viscosities (viscosity_cst), got 1 (every row has viscosity_cst = 120)"),
])
def test_train_refuses_data_that_cannot_identify_viscosity(capsys, tmp_path, monkeypatch, defect, needle):
    """D: refused before fitting, in the library's training entry, and an existing model in --out is
    left as it was (d_allsame used to overwrite it)."""
    from bayesense.errors import InsufficientDataError

    monkeypatch.setattr(V, "train_sensor_model", REAL_TRAIN)
    rng = np.random.default_rng(3)
    n = 30
    theta, y = np.repeat([0.0, 2.0, 3.0], 10), _band_rows(n, rng)
    acts = np.column_stack([rng.uniform(0.3, 1.1, n), rng.uniform(-25, 25, n)])
    if defect in ("consttheta", "allsame"):
        theta = np.ones(n)
    if defect in ("allsame", "constaction"):
        acts = np.tile([0.5, 0.0], (n, 1))
    if defect == "consty":
        y = np.tile(y[:1], (n, 1))
    f = (_write_features(tmp_path / f"d_{defect}.csv", y, actions=acts, cst=np.full(n, 120.0)) if defect == "constcst"
         else _write_features(tmp_path / f"d_{defect}.csv", y, theta=theta, actions=acts))
    out = tmp_path / "m"
    V.save_sensor_model(viscosity_gp(), out)
    before = (out / "model.safetensors").read_bytes()
    rc, _, err = run(capsys, "viscosity", "train", "--data", str(f), "--out", str(out))
    assert_one_error_line(rc, err, needle)
    assert "signal_var" not in err
    assert (out / "model.safetensors").read_bytes() == before
    with pytest.raises(InsufficientDataError, match=needle.split(" (")[0]):
        REAL_TRAIN(data=f)


@pytest.mark.parametrize(("args", "needle"), [
    (["--data", "D", "--points", "500"], "--points is the number of recordings to collect on the simulated rig"),
    (["--data", "D", "--points", "5070"], "it does not apply to --data"),  # given, even at the default value
    (["--points", "30", "--rate", "30"], "--rate describes a --data file"),
    (["--form", "raw"], "--form describes a --data file"),
    (["--points", "30", "--form", "raw", "--theta-col", "th"], "--theta-col, --form describe a --data file"),
    (["--data", "D", "--rate", "30"], "a frame rate (--rate) applies to the raw form only"),
])
def test_train_refuses_options_that_do_not_apply(capsys, tmp_path, monkeypatch, args, needle):
    """E: an option that does not apply is refused (one line naming it), not silently ignored."""
    monkeypatch.setattr(V, "train_sensor_model", REAL_TRAIN)  # the file's form is known once it is read
    f = _write_features(tmp_path / "d.csv", _band_rows(30, np.random.default_rng(4)), theta=np.repeat([0.0, 2.0, 3.0], 10))
    args = [str(f) if a == "D" else a for a in args]
    rc, _, err = run(capsys, "viscosity", "train", *args, "--out", str(tmp_path / "m"))
    assert_one_error_line(rc, err, needle)
    assert not (tmp_path / "m").exists()


def test_estimate_refuses_rate_with_feature_observations(capsys, model_dir, tmp_path):
    """E: --rate is the frame rate of raw --observations; with a feature-form file it is refused."""
    f = _write_features(tmp_path / "o.csv", _band_rows(3, np.random.default_rng(5)))
    rc, out, err = run(capsys, "viscosity", "estimate", "--observations", str(f), "--rate", "30",
                       "--model", str(model_dir))
    assert_one_error_line(rc, err, "is in the feature form", "--rate")
    assert "step" not in out


def test_points_must_be_a_multiple_of_3_and_the_help_says_so(capsys, tmp_path, monkeypatch):
    """F: --points 1000 is refused up front in --points wording, by train and export-data; both helps
    state the rule."""
    monkeypatch.setattr(V, "train_sensor_model", REAL_TRAIN)
    for cmd in (["train", "--out", str(tmp_path / "m")], ["export-data", "--out", str(tmp_path / "t.csv")]):
        rc, _, err = run(capsys, "viscosity", *cmd, "--points", "1000")
        assert_one_error_line(rc, err, "--points", "must be a multiple of the 3 training liquids", "999 or 1002")
        assert "number of liquids" not in err
        rc, out, _ = run(capsys, "viscosity", cmd[0], "--help")
        assert rc == 0 and "multiple of 3" in " ".join(out.replace("│", " ").split())
    assert not (tmp_path / "m").exists() and not (tmp_path / "t.csv").exists()
    with pytest.raises(V.ConfigError, match="n_points.*multiple of the 3 training liquids"):
        V.check_points(1000)
    assert V.check_points(999) == 999


def test_messages_print_plain_numbers_and_articles(capsys, model_dir, tmp_path):
    """G: a feature value prints as a number, not a numpy repr; "an index.html"."""
    y = _band_rows(3, np.random.default_rng(6))
    y[1, 2] = -0.5
    rc, _, err = run(capsys, "viscosity", "estimate", "--observations", str(_write_features(tmp_path / "neg.csv", y)),
                     "--model", str(model_dir))
    assert_one_error_line(rc, err, "column 'y2' is -0.5;")
    assert "np.float64" not in err
    site = tmp_path / "site"
    site.mkdir()
    (site / "index.html").write_text("<html>mine</html>")
    rc, _, err = run(capsys, "viscosity", "estimate", "--viscosity", "30", "--steps", "1", "--model", str(model_dir),
                     "--report", str(site))
    assert_one_error_line(rc, err, "holds an index.html that bayesense did not write")


def test_demo_help_says_what_viscosity_does_and_a_training_liquid_is_accepted(capsys, monkeypatch, tmp_path):
    """G: `demo --viscosity` may be a training liquid's viscosity; the help no longer says otherwise."""
    from bayesense import cli_demo

    rc, out, _ = run(capsys, "demo", "--help")
    text = " ".join(out.replace("│", " ").split())
    assert rc == 0 and "not a training liquid" not in text and "0.1 … 10000" in text
    seen = {}

    def fake_demo(**kw):
        seen.update(kw)
        return {"report": kw["report_dir"], "seconds": 0.0}

    monkeypatch.setattr(cli_demo, "run_demo", fake_demo)
    rc, _, err = run(capsys, "demo", "--viscosity", "120", "--report", str(tmp_path / "demo"))
    assert rc == 0, err
    assert seen["viscosity_cst"] == 120.0


def test_demo_lines_stay_one_line_when_piped(monkeypatch):
    """The demo's default printer keeps a line of text on one line at any console width (a log
    read with grep), while a table still fits the width."""
    import io

    from rich.console import Console
    from rich.table import Table

    from bayesense import cli_demo

    buf = io.StringIO()
    monkeypatch.setattr(cli_demo, "console", Console(file=buf, width=40, force_terminal=False))
    line = "  step  1  shake f=0.50 Hz φ= +0.0°  →  belief  1.92 ± 0.95 log10 cSt   chosen in   0.0 ms"
    cli_demo._show(line)
    assert buf.getvalue() == line + "\n"
    t = Table()
    t.add_column("a long header that must wrap")
    t.add_row("x" * 60)
    buf.truncate(0)
    buf.seek(0)
    cli_demo._show(t)
    assert max(len(r) for r in buf.getvalue().splitlines()) <= 40
