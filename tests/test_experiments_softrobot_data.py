"""Tests of bayesense.experiments.softrobot_data: soft-robot logs from the rig and from files.

Reference answers: a log written and read back is bit-identical (CSV through the shortest
round-trip ``repr``, Parquet as float64); a simulated training record exported to CSV splits back
into exactly the simulator's train/validation records; models trained from that CSV equal models
trained directly from the simulator with the same seed (the data are the same bits and the fit is
deterministic on one thread, so the tolerance is zero); filtering an exported test log gives the
per-step estimates of filtering the simulated run. Malformed files raise DataFileError naming the
row and column; a failed save leaves no model folder behind.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from bayesense.errors import ConfigError, DataFileError
from bayesense.experiments import softrobot as S
from bayesense.experiments import softrobot_data as D

QUICK = replace(S.TrainConfig.quick(), calibration=None)
SEED = 1


@pytest.fixture(scope="module")
def training_csv(tmp_path_factory):
    rec, off = D.simulated_log("training", SEED)
    assert off == 0.0
    return D.write_log(tmp_path_factory.mktemp("sr_logs") / "train.csv", rec)


@pytest.fixture(scope="module")
def trained(training_csv):
    """The same quick configuration and seed, from the simulator and from the exported CSV."""
    sim = S.train_models(SEED, QUICK)
    data = D.read_training_log(training_csv)
    return sim, S.train_models(SEED, QUICK, data=data)


def test_log_round_trips_bit_for_bit(tmp_path):
    rec, _ = D.simulated_log("test3", 0, angle="truth")
    back = D.read_log(D.write_log(tmp_path / "t.csv", rec), angle="required")
    for a in ("pressure_kpa", "sensor_v", "camera_deg"):
        np.testing.assert_array_equal(getattr(back, a), getattr(rec, a))
    assert back.dt_s == rec.dt_s and back.line_numbers[0] == 3  # after the marker line and the header
    pytest.importorskip("pyarrow")
    back = D.read_log(D.write_log(tmp_path / "t.parquet", rec), angle="required")
    np.testing.assert_array_equal(back.sensor_v, rec.sensor_v)
    np.testing.assert_array_equal(back.camera_deg, rec.camera_deg)


def test_exported_training_record_splits_back_into_the_simulators(training_csv):
    sim = D.simulated_training_data(SEED)
    f = D.read_training_log(training_csv)
    assert (len(f.train), len(f.valid)) == (len(sim.train), len(sim.valid)) == (22400, 5600)
    for part in ("train", "valid"):
        a, b = getattr(sim, part), getattr(f, part)
        np.testing.assert_array_equal(a.pressure_kpa, b.pressure_kpa)
        np.testing.assert_array_equal(a.sensor_v, b.sensor_v)
        np.testing.assert_array_equal(a.camera_deg, b.camera_deg)  # the camera labels are the angle column
    assert f.source["kind"] == "file" and f.source["split_row"] == 22401
    assert f.source["valid_fraction"] == sim.source["valid_fraction"] == 0.2


def test_training_from_the_exported_csv_equals_training_from_the_simulator(trained):
    sim, fil = trained
    for name in ("actuator", "sensor", "ss_transition", "ss_sensor"):
        a, b = sim.info["gp_validation"][name]["sparse"], fil.info["gp_validation"][name]["sparse"]
        assert (a["rmse"], a["nll"], a["num_train"]) == (b["rmse"], b["nll"], b["num_train"]), name
    assert ({k: v["best_val_elbo"] for k, v in sim.info["cvae_validation"].items()}
            == {k: v["best_val_elbo"] for k, v in fil.info["cvae_validation"].items()})
    assert sim.info["baseline_validation"] == fil.info["baseline_validation"]
    assert fil.info["data"]["kind"] == "file" and sim.info["data"]["kind"] == "simulator"
    assert fil.pressure_range_kpa == sim.pressure_range_kpa == (0.0, 75.0)
    # the filters on a test signal (test3: hidden +5 kPa offset), every method
    sig = {"test3": S.BenchmarkConfig.quick().signals()["test3"]}
    ra = S.evaluate(sim, sig, seeds=[0])["results"]
    rb = S.evaluate(fil, sig, seeds=[0])["results"]
    for m in S.METHODS:
        assert ra[m]["test3"][0].nrmse_pct == rb[m]["test3"][0].nrmse_pct, m
        assert ra[m]["test3"][0].coverage_95 == rb[m]["test3"][0].coverage_95, m


def test_a_file_skips_the_rig_calibration_and_keeps_the_default_settings(training_csv):
    cfg = replace(S.TrainConfig.quick(), cvae_max_epochs=2, rnn_max_epochs=1)
    m = S.train_models(SEED, cfg, data=D.read_training_log(training_csv))
    assert "skipped" in m.info["calibration"]
    assert m.dbn_config == cfg.dbn


def test_filtering_an_exported_test_log_equals_filtering_the_simulated_run(trained, tmp_path):
    _, models = trained
    path = D.write_log(tmp_path / "test1.csv", D.simulated_log("test1", 4, angle="truth")[0])
    res = S.filter_log(models, D.read_log(path, angle="optional"), ["polyfit", "gpr-ekf", "vai-pf"], seed=4)
    # softrobot filter --seed 4 runs test1 (the first signal) with rig seed [4, 0] and PF stream 4000
    ev = S.evaluate(models, {"test1": (S.test_signals()["test1"], 0.0)}, ["polyfit", "gpr-ekf", "vai-pf"], [4], keep=True)
    for m, e in res.estimates.items():
        ref = ev["results"][m]["test1"][0]
        np.testing.assert_array_equal(e.mean, ref.estimate.mean)
        if e.var is not None:
            np.testing.assert_array_equal(e.var, ref.estimate.var)
        assert res.metrics[m]["nrmse_pct"] == ref.nrmse_pct and res.metrics[m]["coverage_95"] == ref.coverage_95
    cols = S.log_filter_columns(res)
    assert list(cols)[:4] == ["time_s", "pressure_kpa", "sensor_v", "angle_deg"]
    assert "polyfit_var_deg2" not in cols and "vai-pf_var_deg2" in cols


def test_a_log_without_angles_gives_estimates_only(trained, tmp_path):
    _, models = trained
    rec = D.simulated_log("test2", 0)[0]
    path = D.write_log(tmp_path / "noangle.csv", replace(rec, camera_deg=None).segment(0, 60))
    res = S.filter_log(models, D.read_log(path, angle="optional"), ["gpr-ekf"], seed=0)
    assert res.metrics["gpr-ekf"]["nrmse_pct"] is None and res.estimates["gpr-ekf"].mean.shape == (60,)
    payload = S.log_filter_payload(res, "m")
    assert payload["data"]["reference"] is None and len(payload["methods"]["gpr-ekf"]["mean_deg"]) == 60


def test_filter_log_refuses_a_log_outside_the_trained_range_or_rate(trained, tmp_path):
    _, models = trained
    rec = D.simulated_log("test1", 0)[0].segment(0, 40)
    u = rec.pressure_kpa.copy()
    u[17] = 80.0
    path = D.write_log(tmp_path / "high.csv", replace(rec, pressure_kpa=u))  # line 1: the marker
    with pytest.raises(DataFileError, match=r"row 18 \(line 20\) column 'pressure_kpa' is 80 kPa"):
        S.filter_log(models, D.read_log(path), ["polyfit"])
    with pytest.raises(ConfigError, match="50 Hz"):
        S.filter_log(models, replace(rec, dt_s=0.02), ["polyfit"])


def _body(n=30, **bad):
    rows = [[f"{0.04 * i!r}", f"{10.0 + i % 7}", "0.025", f"{3.0 + i % 5}"] for i in range(n)]
    for (r, c), v in bad.get("cells", {}).items():
        rows[r][c] = v
    return "time_s,pressure_kpa,sensor_v,angle_deg\n" + "".join(",".join(r) + "\n" for r in rows)


@pytest.mark.parametrize("text, match", [
    ("time_s,pressure_kpa,angle_deg\n0,1,2\n", "missing column.*'sensor_v'"),
    (_body(cells={(4, 2): "volts"}), r"row 5 \(line 6\) column 'sensor_v' holds 'volts'"),
    (_body(cells={(6, 1): "nan"}), r"row 7 \(line 8\) column 'pressure_kpa' is nan"),
    (_body(cells={(2, 3): ""}), r"row 3 \(line 4\) column 'angle_deg' is empty"),
    (_body(cells={(9, 0): "0.5"}), r"row 10 \(line 11\) column 'time_s': time step"),
    ("", "empty"),
    (_body(n=5), "5 rows; at least 10"),
])
def test_read_log_names_the_row_and_column(tmp_path, text, match):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(DataFileError, match=match):
        D.read_log(p, angle="required")


def test_custom_columns_and_rate(tmp_path):
    p = tmp_path / "mine.csv"
    p.write_text("t,u,v,x\n" + "".join(f"{i * 0.02!r},{i},0.03,{i / 2}\n" for i in range(20)))
    rec = D.read_log(p, rate_hz=50.0, columns=D.LogColumns(pressure="u", angle="x", sensor="v", time="t"))
    assert rec.dt_s == 0.02 and rec.camera_deg[4] == 2.0
    mine = D.LogColumns(pressure="u", angle="x", sensor="v", time="t")
    with pytest.raises(DataFileError, match="column 't'"):
        D.read_log(p, rate_hz=25.0, columns=mine)
    with pytest.raises(ConfigError):
        D.read_log(p, rate_hz=-1.0, columns=mine)


def test_training_needs_enough_rows_and_a_sane_split(tmp_path):
    rec = D.simulated_log("test1", 0)[0]
    with pytest.raises(DataFileError, match="at least 1000"):
        D.read_training_log(D.write_log(tmp_path / "short.csv", rec.segment(0, 999)))
    with pytest.raises(ConfigError):
        D.read_training_log(tmp_path / "short.csv", valid_fraction=0.9)
    with pytest.raises(DataFileError, match="validation rows"):
        D.split_record(rec, valid_fraction=0.05)  # 1200 rows: 60 validation rows


def test_a_failed_save_leaves_no_model_folder(trained, tmp_path, monkeypatch):
    sim, _ = trained
    out = tmp_path / "models"

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(S, "save_rnn", boom)
    with pytest.raises(OSError):
        S.save_models(sim, out)
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    S.save_models(sim, out)
    S.save_models(sim, out)  # over an existing folder
    assert sorted(p.name for p in tmp_path.iterdir()) == ["models"]
    assert S.load_models(out).info["data"]["kind"] == "simulator"
