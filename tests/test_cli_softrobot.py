"""The ``bayesense softrobot`` commands: help, bad input (one line, exit 2), and the JSON schemas.

Uses small models (``train --quick``) so the module runs in seconds; the last test runs the CI-size
benchmark on the models shipped with the package.
"""

from __future__ import annotations

import base64
import json
import re

import numpy as np
import pytest

from bayesense.cli import main
from bayesense.experiments import softrobot as S

TESTS = ("test1", "test2", "test3", "overall")


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("sr_cli_models")
    assert main(["softrobot", "train", "--quick", "--out", str(d), "--seed", "1"]) == 0
    return d


@pytest.fixture(autouse=True)
def _own_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("BAYESENSE_CACHE", str(tmp_path / "cache"))


def _err_lines(capsys):
    return [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]


def _check_report(folder, figures, words):
    """index.html embeds every figure byte for byte (and keeps a copy beside it), holds the results
    table, the configuration with the seed, and the versions."""
    html = (folder / "index.html").read_text(encoding="utf-8")
    embedded = [base64.b64decode(m) for m in re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', html)]
    assert embedded == [(folder / f).read_bytes() for f in figures]
    for w in [*words, "<table>", "Configuration", "&quot;seed", "Versions", "torch"]:
        assert w in html, w


DATA_OPTS = ["--data", "--rate", "--pressure-col", "--angle-col", "--sensor-col", "--time-col"]


@pytest.mark.parametrize("cmd, words", [
    ("train", ["--out", "--seed", "--quick", "--valid-fraction", *DATA_OPTS]),
    ("filter", ["--pressure-csv", "--offset-kpa", "--method", "--model", "--json", "--csv", "--report", "--seed",
                *DATA_OPTS]),
    ("benchmark", ["--seeds", "--out", "--quick", "--model", "--seed", "--report"]),
    ("export-data", ["--out", "--signal", "--angle", "--seed"]),
])
def test_help_explains_every_option(cmd, words, capsys):
    assert main(["softrobot", cmd, "--help"]) == 0
    out = capsys.readouterr().out
    for w in words:
        assert w in out


def test_train_writes_a_model_folder(model_dir):
    man = json.loads((model_dir / S.MANIFEST).read_text())
    assert man["format"] == "bayesense.softrobot-models"
    for entry in man["files"].values():
        assert (model_dir / entry["name"]).exists()


BAD_CSV = {
    "no_column": "p\n1\n2\n",
    "nan": "pressure_kpa\n" + "10\n" * 20 + "nan\n",
    "non_numeric": "pressure_kpa\n10\nabc\n" + "10\n" * 20,
    "negative": "pressure_kpa\n-1\n" + "10\n" * 20,
    "above_range": "pressure_kpa\n" + "10\n" * 20 + "90\n",
    "too_short": "pressure_kpa\n1\n2\n3\n",
    "empty": "pressure_kpa\n",
}


@pytest.mark.parametrize("case", sorted(BAD_CSV))
def test_filter_refuses_bad_csv_in_one_line(case, model_dir, tmp_path, capsys):
    p = tmp_path / f"{case}.csv"
    p.write_text(BAD_CSV[case])
    rc = main(["softrobot", "filter", "--model", str(model_dir), "--pressure-csv", str(p)])
    lines = _err_lines(capsys)
    assert rc == 2
    assert len(lines) == 1 and lines[0].startswith("error:"), lines


@pytest.mark.parametrize("args", [
    ["--method", "kalman"],
    ["--method", "gpr-ekf,nope"],
    ["--offset-kpa", "30"],  # test signals + 30 kPa exceed the regulator's 75 kPa
])
def test_filter_refuses_bad_options_in_one_line(args, model_dir, capsys):
    rc = main(["softrobot", "filter", "--model", str(model_dir), *args])
    lines = _err_lines(capsys)
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error:"), lines


def test_missing_model_folder_is_one_line(tmp_path, capsys):
    rc = main(["softrobot", "filter", "--model", str(tmp_path / "none"), "--method", "polyfit"])
    lines = _err_lines(capsys)
    assert rc == 2 and len(lines) == 1 and "train" in lines[0]


def test_filter_json_schema(model_dir, tmp_path):
    p = tmp_path / "chirp.csv"
    p.write_text("pressure_kpa\n" + "".join(f"{30 + 25 * ((i % 50) / 50):.3f}\n" for i in range(120)))
    out = tmp_path / "f.json"
    rc = main(["softrobot", "filter", "--model", str(model_dir), "--pressure-csv", str(p), "--offset-kpa", "3",
               "--method", "polyfit", "--method", "gpr-ekf,vai-pf", "--json", str(out), "--seed", "2",
               "--report", str(tmp_path / "rep")])
    assert rc == 0
    _check_report(tmp_path / "rep", ["fig8_data.png", "fig10_estimates.png"], ["chirp nRMSE %", "gpr-ekf"])
    res = json.loads(out.read_text())
    assert set(res["methods"]) == {"polyfit", "gpr-ekf", "vai-pf"}
    for name, r in res["methods"].items():
        assert {"nrmse_pct", "step_ms_median", "coverage_95"} <= set(r)
        assert r["nrmse_pct"] > 0 and r["step_ms_median"] > 0
        assert (r["coverage_95"] is None) == (name == "polyfit")
        assert set(r["per_signal"]) == {"chirp"}
    assert res["signals"]["chirp"] == {"samples": 120, "offset_kpa": 3.0}


def test_benchmark_quick_json_schema(model_dir, tmp_path):
    out = tmp_path / "bench"
    assert main(["softrobot", "benchmark", "--quick", "--model", str(model_dir), "--out", str(out),
                 "--report", str(tmp_path / "rep")]) == 0
    _check_report(tmp_path / "rep", ["fig8_data.png", "fig10_estimates.png", "fig12_particles.png"],
                  ["Table I", "test3 nRMSE %", "vai-pf", "Random sequences", "&quot;seeds&quot;"])
    res = json.loads((out / "softrobot.json").read_text())
    assert set(res["methods"]) == set(S.METHODS)
    for r in res["methods"].values():
        for t in TESTS:
            assert set(r["nrmse_pct"][t]) == {"mean", "std"}
        assert r["step_ms_median"] > 0
    for f in ("fig8_data", "fig10_estimates", "fig12_particles"):
        assert (out / res["figures"][f]).exists()
    assert res["paper"]["nrmse_pct"]["gpr-ekf"]["test1"]["mean"] == 0.69


@pytest.mark.skipif(not (S.packaged_model_dir() / S.MANIFEST).exists(), reason="no models shipped in the package")
def test_benchmark_quick_with_the_shipped_models(tmp_path, capsys):
    out = tmp_path / "bench"
    assert main(["softrobot", "benchmark", "--quick", "--out", str(out)]) == 0
    res = json.loads((out / "softrobot.json").read_text())
    printed = capsys.readouterr().out
    assert "Table I" in printed and str(S.packaged_model_dir()) in printed.replace("\n", "")
    # the quick size's checks are labelled as indicative (one seed, 16 s): not the acceptance checks
    assert "checks (quick size" in printed.replace("\n", " ")
    full = S.format_table(dict(res, config=dict(res["config"], quick=False)))
    assert "checks: " in full and "quick size" not in full
    # the DBN filters beat the open-loop forward model and PolyFit on every test even at this size
    for d in ("gpr-ekf", "vai-pf"):
        for b in ("polyfit", "gpr-dbn"):
            for t in TESTS:
                assert res["methods"][d]["nrmse_pct"][t]["mean"] < res["methods"][b]["nrmse_pct"][t]["mean"]


# ------------------------------------------------------------------------------------------------
# your own data: export, train --data, filter --data
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("sr_cli_logs")
    assert main(["softrobot", "export-data", "--out", str(d / "train.csv"), "--seed", "1"]) == 0
    assert main(["softrobot", "export-data", "--out", str(d / "test1.csv"), "--signal", "test1", "--angle", "truth",
                 "--seed", "3"]) == 0
    return d


def test_train_from_an_exported_csv_equals_training_on_the_rig(logs, model_dir, tmp_path, capsys):
    out = tmp_path / "mine"
    assert main(["softrobot", "train", "--data", str(logs / "train.csv"), "--quick", "--out", str(out), "--seed", "1"]) == 0
    assert "last 5600 rows" in capsys.readouterr().out
    rig, mine = (json.loads((d / S.MANIFEST).read_text())["info"] for d in (model_dir, out))
    for name, v in rig["gp_validation"].items():  # same seed, same bits: the same held-out accuracy
        a, b = v["sparse"], mine["gp_validation"][name]["sparse"]
        assert (a["rmse"], a["nll"]) == (b["rmse"], b["nll"]), name
    assert rig["baseline_validation"] == mine["baseline_validation"]
    assert mine["data"]["path"] == str(logs / "train.csv") and mine["sample_rate_hz"] == 25.0


def test_filter_data_equals_filtering_the_simulated_signal(logs, model_dir, tmp_path):
    js, cs, rep = tmp_path / "f.json", tmp_path / "f.csv", tmp_path / "rep"
    methods = "polyfit,gpr-ekf,vai-pf"
    assert main(["softrobot", "filter", "--data", str(logs / "test1.csv"), "--model", str(model_dir), "--method",
                 methods, "--seed", "3", "--json", str(js), "--csv", str(cs), "--report", str(rep)]) == 0
    res = json.loads(js.read_text())
    # `softrobot filter --seed 3` on the rig: test1 is its first signal (rig seed [3, 0], PF stream 3000)
    models = S.load_models(model_dir)
    ev = S.evaluate(models, {"test1": (S.test_signals()["test1"], 0.0)}, methods.split(","), [3], keep=True)
    from bayesense.tables import numeric_column, read_table

    table = read_table(cs)
    for m, r in res["methods"].items():
        ref = ev["results"][m]["test1"][0]
        assert r["nrmse_pct"] == ref.nrmse_pct and r["coverage_95"] == ref.coverage_95
        np.testing.assert_array_equal(r["mean_deg"], ref.estimate.mean)
        np.testing.assert_array_equal(numeric_column(table, f"{m}_mean_deg"), ref.estimate.mean)
        if ref.estimate.var is not None:
            np.testing.assert_array_equal(numeric_column(table, f"{m}_var_deg2"), ref.estimate.var)
    assert res["data"]["rows"] == 1200 and res["data"]["reference"] == "angle column"
    _check_report(rep, ["log_inputs.png", "log_estimates.png"], ["nRMSE %", "final sd [deg]", "vai-pf"])


def test_filter_data_without_an_angle_column(model_dir, tmp_path, capsys):
    p = tmp_path / "mine.csv"  # custom column names, 50 rows, no angle
    p.write_text("t,p,v\n" + "".join(f"{0.04 * i!r},{20 + 10 * np.sin(i / 8):.4f},0.0255\n" for i in range(50)))
    js = tmp_path / "f.json"
    assert main(["softrobot", "filter", "--data", str(p), "--pressure-col", "p", "--sensor-col", "v", "--time-col", "t",
                 "--model", str(model_dir), "--method", "gpr-ekf", "--json", str(js)]) == 0
    assert "estimates only" in capsys.readouterr().out.replace("\n", " ")
    r = json.loads(js.read_text())["methods"]["gpr-ekf"]
    assert r["nrmse_pct"] is None and r["coverage_95"] is None and len(r["mean_deg"]) == len(r["var_deg2"]) == 50


def _rows(n=1200, bad=None):
    """A log with the default columns (time_s, pressure_kpa, sensor_v, angle_deg); ``bad``: {(row, col): text}."""
    rows = [[repr(0.04 * i), f"{30 + 20 * np.sin(i / 30):.3f}", "0.0251", f"{20 + 15 * np.sin(i / 30):.3f}"]
            for i in range(n)]
    for (r, c), v in (bad or {}).items():
        rows[r][c] = v
    return "time_s,pressure_kpa,sensor_v,angle_deg\n" + "".join(",".join(r) + "\n" for r in rows)


BAD_LOGS = {  # name: (file text, words the one line must hold)
    "missing_column": ("time_s,pressure_kpa,angle_deg\n0,1,2\n", ["missing column", "'sensor_v'"]),
    "text_in_numeric": (_rows(bad={(41, 2): "high"}), ["row 42 (line 43)", "'sensor_v'", "'high'"]),
    "nan_row": (_rows(bad={(99, 1): "nan", (99, 2): "nan", (99, 3): "nan"}), ["row 100 (line 101)", "'pressure_kpa'", "nan"]),
    "empty_cell": (_rows(bad={(7, 3): ""}), ["row 8 (line 9)", "'angle_deg'", "empty"]),
    "wrong_rate": (_rows(bad={(500, 0): repr(0.04 * 500 + 0.02)}), ["row 501 (line 502)", "'time_s'", "25 Hz"]),
    "empty": ("", ["empty"]),
    "header_only": ("time_s,pressure_kpa,sensor_v,angle_deg\n", ["no data rows"]),
    "too_few_rows": (_rows(n=8), ["8 rows", "at least"]),
}


def _assert_refused(rc, capsys, words, out_dir):
    lines = _err_lines(capsys)
    assert rc == 2
    assert len(lines) == 1 and lines[0].startswith("error:"), lines
    for w in words:
        assert w in lines[0], (w, lines[0])
    assert list(out_dir.iterdir()) == [], "nothing may be left in the output folder"


@pytest.mark.parametrize("case", sorted(BAD_LOGS))
def test_train_refuses_a_malformed_log_in_one_line(case, tmp_path, capsys):
    text, words = BAD_LOGS[case]
    p = tmp_path / "log.csv"
    p.write_text(text)
    out = tmp_path / "out"
    out.mkdir()
    if case == "too_few_rows":
        words = ["8 rows", "at least 1000"]
    rc = main(["softrobot", "train", "--data", str(p), "--quick", "--out", str(out / "models")])
    _assert_refused(rc, capsys, words, out)


@pytest.mark.parametrize("case", sorted(BAD_LOGS))
def test_filter_refuses_a_malformed_log_in_one_line(case, model_dir, tmp_path, capsys):
    text, words = BAD_LOGS[case]
    p = tmp_path / "log.csv"
    p.write_text(text)
    out = tmp_path / "out"
    out.mkdir()
    rc = main(["softrobot", "filter", "--data", str(p), "--angle-col", "angle_deg", "--model", str(model_dir),
               "--method", "polyfit", "--json", str(out / "f.json"), "--csv", str(out / "f.csv"),
               "--report", str(out / "rep")])
    _assert_refused(rc, capsys, words, out)


@pytest.mark.parametrize("args, words", [
    (["--pressure-csv", "x.csv"], ["not both"]),
    (["--offset-kpa", "2"], ["--offset-kpa"]),
    (["--rate", "50"], ["50 Hz", "25 Hz"]),
    (["--rate", "0"], ["rate"]),
])
def test_filter_data_refuses_bad_options_in_one_line(args, words, logs, model_dir, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    rc = main(["softrobot", "filter", "--data", str(logs / "test1.csv"), "--time-col", "none", "--model",
               str(model_dir), "--method", "polyfit", "--json", str(out / "f.json"), *args])
    _assert_refused(rc, capsys, words, out)


@pytest.mark.parametrize("cmd", [["train", "--rate", "30"], ["train", "--valid-fraction", "0.3"],
                                 ["filter", "--pressure-col", "p"], ["filter", "--csv", "x.csv"]])
def test_data_options_without_data_are_refused(cmd, model_dir, capsys):
    rc = main(["softrobot", *cmd, "--model", str(model_dir)] if cmd[0] == "filter" else ["softrobot", *cmd])
    lines = _err_lines(capsys)
    assert rc == 2 and len(lines) == 1 and "--data" in lines[0], lines


def test_filter_data_refuses_pressures_outside_the_trained_range(model_dir, tmp_path, capsys):
    p = tmp_path / "high.csv"
    p.write_text(_rows(n=40, bad={(12, 1): "80"}))
    out = tmp_path / "out"
    out.mkdir()
    rc = main(["softrobot", "filter", "--data", str(p), "--model", str(model_dir), "--json", str(out / "f.json")])
    _assert_refused(rc, capsys, ["row 13 (line 14)", "'pressure_kpa'", "80 kPa", "trained range"], out)


def test_outputs_are_checked_first_and_never_replace_foreign_files(model_dir, tmp_path, capsys):
    """Before any simulation or filtering: another program's file is refused, left as it was; a seed
    outside 0 … 2^63 − 1 is refused on one line; an earlier export is replaced."""
    notes = tmp_path / "notes.csv"
    notes.write_text("a,b\n1,2\n")
    for argv, needle in (
        (["softrobot", "export-data", "--out", str(notes)], "is not a log export written by bayesense"),
        (["softrobot", "filter", "--model", str(model_dir), "--json", str(notes)],
         "is not a softrobot filter result written by bayesense"),
        (["softrobot", "filter", "--model", str(model_dir), "--report", str(notes)], "is a file, not a folder"),
        (["softrobot", "benchmark", "--quick", "--model", str(model_dir), "--out", str(notes)], "is a file"),
        (["softrobot", "train", "--quick", "--out", str(notes)], "is a file, not a folder"),
        (["softrobot", "filter", "--model", str(model_dir), "--seed", "-1"], "--seed"),
    ):
        capsys.readouterr()
        assert main(argv) == 2, argv
        lines = _err_lines(capsys)
        assert len(lines) == 1 and lines[0].startswith("error:") and needle in lines[0], (argv, lines)
        assert notes.read_text() == "a,b\n1,2\n"
    log = tmp_path / "log.csv"
    for _ in range(2):  # the second export replaces the first
        assert main(["softrobot", "export-data", "--out", str(log), "--signal", "test1"]) == 0
    first, header = log.read_text().splitlines()[:2]
    assert first.startswith("# bayesense ") and first.endswith(": softrobot export-data --signal test1 "
                                                                  "--angle camera --seed 0")
    assert header == "time_s,pressure_kpa,sensor_v,angle_deg"


def test_outputs_never_replace_a_users_log_or_another_kinds_result(model_dir, logs, tmp_path, capsys):
    """The README's log header with the user's rows is the user's data, not an export: refused.
    A viscosity estimate's JSON is not a filter result, nor a filter --csv an export: refused before
    any filtering, each file byte for byte as it was."""
    mine = tmp_path / "my_lab_log.csv"
    mine.write_text("time_s,pressure_kpa,sensor_v,angle_deg\n0.0,0.0,0.023828,-0.577\n0.04,0.073,0.023840,0.707\n")
    estimate = tmp_path / "e_cross.json"
    estimate.write_text(json.dumps({"result": "viscosity estimate", "strategy": "active", "true_log10_cst": 2.0,
                                    "prior": {}, "seed": 0, "steps": [], "bayesense_version": "0.1.0"}))
    old = tmp_path / "e_old.json"  # an estimate of before "result": told by its keys
    old.write_text(json.dumps({"strategy": "active", "true_log10_cst": 2.0, "prior": {}, "seed": 0, "steps": []}))
    csv_out = tmp_path / "est.csv"
    assert main(["softrobot", "filter", "--data", str(logs / "test1.csv"), "--model", str(model_dir), "--method",
                 "polyfit", "--csv", str(csv_out)]) == 0
    assert csv_out.read_text().startswith("# bayesense ")
    data = ["--data", str(logs / "test1.csv"), "--model", str(model_dir), "--method", "gpr-ekf,polyfit"]
    for argv, victim, needle in (
        (["export-data", "--out", str(mine), "--signal", "test1"], mine,
         "exists and is not a log export written by bayesense"),
        (["filter", *data, "--json", str(estimate)], estimate,
         "exists and is a bayesense viscosity estimate result, not a softrobot filter result"),
        (["filter", *data, "--json", str(old)], old, "is a bayesense viscosity estimate result"),
        (["export-data", "--out", str(csv_out), "--signal", "test1"], csv_out,
         "is another kind of bayesense table (bayesense "),
        (["filter", *data, "--csv", str(logs / "train.csv")], logs / "train.csv", "another kind of bayesense table"),
    ):
        before = victim.read_bytes()
        capsys.readouterr()
        assert main(["softrobot", *argv]) == 2, argv
        captured = capsys.readouterr()
        lines = [ln for ln in captured.err.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("error:") and needle in lines[0], (argv, lines)
        assert "polyfit" not in captured.out and victim.read_bytes() == before


def test_a_full_disk_is_one_error_line(model_dir, tmp_path, monkeypatch, capsys):
    """ENOSPC (simulated: conftest.fill_the_disk) on an export or the models: one line naming the
    path, exit 2, no folder left behind."""
    from conftest import fill_the_disk

    fill_the_disk(monkeypatch)
    tiny = tmp_path / "tiny"
    for argv, path in ((["export-data", "--out", str(tiny / "x.csv"), "--signal", "test1"], tiny / "x.csv"),
                       (["train", "--quick", "--out", str(tiny / "m")], tiny / "m")):
        capsys.readouterr()
        assert main(["softrobot", *argv]) == 2, argv
        lines = _err_lines(capsys)
        assert [ln for ln in lines if "error" in ln] == lines[-1:], lines
        assert lines[-1].startswith(f"error: cannot write {path}: No space left on device"), lines
        assert not tiny.exists(), argv


def test_a_result_never_lands_in_the_model_folder_it_reads(model_dir, tmp_path, capsys):
    """--json inside the --model folder (e.g. over its manifest) is refused before any filtering;
    so is a --csv that is also the --json, and a --csv that is not .csv/.parquet."""
    before = (model_dir / "models.json").read_bytes()
    log = tmp_path / "log.csv"
    assert main(["softrobot", "export-data", "--out", str(log), "--signal", "test1"]) == 0
    for argv, needle in (
        (["softrobot", "filter", "--model", str(model_dir), "--json", str(model_dir / "models.json")],
         "is inside an input of this command"),
        (["softrobot", "filter", "--model", str(model_dir), "--data", str(log), "--json", str(tmp_path / "e.csv"),
          "--csv", str(tmp_path / "e.csv")], "name the same file"),
        (["softrobot", "filter", "--model", str(model_dir), "--data", str(log), "--csv", str(tmp_path / "e.tsv")],
         "write a .csv or a .parquet file"),
    ):
        capsys.readouterr()
        assert main(argv) == 2, argv
        lines = _err_lines(capsys)
        assert len(lines) == 1 and needle in lines[0], (argv, lines)
    assert (model_dir / "models.json").read_bytes() == before
    S.load_models(model_dir)
