"""The soft-robot models refuse what they were not trained on: sensor voltages far outside the
training data's range (another unit, sensor or wiring), pressures outside the trained range at
``make_estimator(...).run``, and a CVAE file of the other role (the two have the same sizes).
Valid records are not refused: every test signal of the simulated rig, with its +5 kPa offset,
passes."""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest

from bayesense.api import SoftRobotEstimator
from bayesense.errors import ConfigError, DataFileError, ModelFileError, OutOfDomainError
from bayesense.experiments import softrobot as S
from bayesense.experiments import softrobot_data as SD
from bayesense.experiments import softrobot_estimators as SE
from bayesense.models.cvae import load_cvae, save_cvae
from bayesense.sim import pneunet as PN
from bayesense.sim import pneunet_data as PD

pytestmark = pytest.mark.skipif(not (S.packaged_model_dir() / "models.json").exists(), reason="no shipped models")


@pytest.fixture(scope="module")
def models():
    return S.load_models(S.packaged_model_dir())


@pytest.fixture(scope="module")
def rec():
    return PN.run(PD.test_signals()["test3"][:80], PD.TEST_OFFSETS["test3"], seed=0)


def test_shipped_range_is_the_training_data_range(models):
    """The shipped range is the seed-0 training data's (regenerated here: same sizes, same angle range)."""
    d = SD.simulated_training_data(models.info["seed"])
    assert len(d.train) == models.info["num_train"]
    assert [float(d.train.camera_deg.min()), float(d.train.camera_deg.max())] == models.info["angle_range_deg"]
    assert models.sensor_range_v == (float(d.train.sensor_v.min()), float(d.train.sensor_v.max()))
    lo, hi = models.sensor_range_v
    w = hi - lo
    assert models.sensor_domain_v == pytest.approx((lo - S.SENSOR_MARGIN_SPANS * w, hi + S.SENSOR_MARGIN_SPANS * w))


@pytest.mark.parametrize("name", ["test1", "test2", "test3"])
def test_every_test_signal_is_inside_the_domain(models, name):
    """Valid input is accepted: the full test signals (three rig seeds, test 3 with its offset)."""
    lo, hi = models.sensor_domain_v
    for seed in (0, 1, 2):
        y = PD.run_test_signal(name, seed).sensor_v
        assert lo <= y.min() and y.max() <= hi
        SE.check_sensor_domain(y, models.sensor_domain_v, "sensor_v")  # does not raise


def test_step_refuses_a_reading_in_millivolts_and_keeps_its_state(models, rec):
    est, ref = SoftRobotEstimator("gpr-ekf", models=models), SoftRobotEstimator("gpr-ekf", models=models)
    u, y = rec.pressure_kpa, rec.sensor_v
    for t in range(5):
        a, b = est.step(float(u[t]), float(y[t])), ref.step(float(u[t]), float(y[t]))
        assert a.mean == b.mean
    with pytest.raises(OutOfDomainError, match=r"mV\? the models take volts"):
        est.step(float(u[5]), float(y[5]) * 1e3)
    with pytest.raises(OutOfDomainError, match="sensor models accept"):
        est.step(float(u[5]), -float(y[5]))  # a sign flip: no mV hint, still refused
    for t in range(5, 10):  # the refused steps left the estimator as it was
        a, b = est.step(float(u[t]), float(y[t])), ref.step(float(u[t]), float(y[t]))
        assert (a.mean, a.variance, a.step) == (b.mean, b.variance, b.step)


@pytest.mark.parametrize("method", S.METHODS)
def test_make_estimator_run_checks_what_the_models_were_trained_on(models, rec, method):
    est = S.make_estimator(method, models, seed=3)
    assert est.pressure_range_kpa == models.pressure_range_kpa and est.sensor_domain_v == models.sensor_domain_v
    good = est.run(rec.pressure_kpa, rec.sensor_v)
    assert np.all(np.isfinite(good.mean))
    u = rec.pressure_kpa.copy()
    u[7] = 90.0
    with pytest.raises(OutOfDomainError, match=r"pressure_kpa\[7\] = 90 kPa is above the trained range"):
        est.run(u, rec.sensor_v)
    y = rec.sensor_v.copy()
    y[11] = 2.5
    with pytest.raises(OutOfDomainError, match=r"sensor_v\[11\] = 2\.5 V"):
        est.run(rec.pressure_kpa, y)
    again = S.make_estimator(method, models, seed=3).run(rec.pressure_kpa, rec.sensor_v)
    np.testing.assert_array_equal(again.mean, good.mean)


def test_run_methods_refuses_a_voltage_outside_the_domain(models, rec):
    y = rec.sensor_v * 1e3
    with pytest.raises(OutOfDomainError, match=r"sensor_v\[0\] = .* V, outside"):
        S.run_methods(models, rec.pressure_kpa, y, methods=("polyfit",))


def test_filter_log_names_the_row(models, rec, tmp_path):
    y = rec.sensor_v.copy()
    y[30] = 0.5
    r = SD.Record(rec.pressure_kpa, y, None, 0.04)
    with pytest.raises(DataFileError, match=r"column 'sensor_v' is 0\.5 V, outside"):
        S.filter_log(models, r, methods=("polyfit",))
    ok = S.filter_log(models, SD.Record(rec.pressure_kpa, rec.sensor_v, None, 0.04), methods=("polyfit",))
    assert math.isfinite(float(ok.estimates["polyfit"].mean[-1]))


def test_models_without_a_recorded_range_are_not_checked(models, rec):
    """Model folders written before the range was recorded load and run unchecked, as before."""
    info = {k: v for k, v in models.info.items() if k != "sensor_range_v"}
    old = S.SoftRobotModels(**{**models.__dict__, "info": info})
    assert old.sensor_range_v is None and old.sensor_domain_v is None
    y = rec.sensor_v * 2.0
    est = S.make_estimator("polyfit", old)
    assert est.run(rec.pressure_kpa, y).mean.shape == y.shape
    SoftRobotEstimator("polyfit", models=old).step(10.0, 0.25)


def _copy(tmp_path):
    d = tmp_path / "m"
    shutil.copytree(S.packaged_model_dir(), d)
    return d


def _drop_sha(d):
    m = json.loads((d / "models.json").read_text())
    for v in m["files"].values():
        v.pop("sha256", None)
    (d / "models.json").write_text(json.dumps(m))


def test_shipped_cvaes_carry_their_roles(models):
    assert models.actuator_cvae.meta["role"] == "actuator" and models.sensor_cvae.meta["role"] == "sensor"


def test_a_swapped_cvae_file_is_refused(tmp_path):
    d = _copy(tmp_path)
    a, s = d / "actuator_cvae.safetensors", d / "sensor_cvae.safetensors"
    tmp = d / "x"
    a.rename(tmp), s.rename(a), tmp.rename(s)
    _drop_sha(d)  # without the manifest's checksums, the roles alone catch the swap
    with pytest.raises(ModelFileError, match="holds the 'sensor' CVAE; actuator_cvae must be the 'actuator' CVAE"):
        S.load_models(d)


def test_a_cvae_file_without_a_role_still_loads(tmp_path, models):
    """Files written before roles were stamped carry none; they load (the manifest's checksum guards them)."""
    d = _copy(tmp_path)
    c = load_cvae(d / "sensor_cvae.safetensors")
    c.meta = {}
    save_cvae(c, d / "sensor_cvae.safetensors")
    assert load_cvae(d / "sensor_cvae.safetensors").meta == {}
    _drop_sha(d)
    assert S.load_models(d).sensor_cvae.meta == {}


def test_save_models_refuses_swapped_cvaes_and_stamps_roles(models, tmp_path):
    swapped = S.SoftRobotModels(**{**models.__dict__, "actuator_cvae": models.sensor_cvae,
                                   "sensor_cvae": models.actuator_cvae})
    with pytest.raises(ConfigError, match="swapped"):
        S.save_models(swapped, tmp_path / "bad")
    assert not (tmp_path / "bad").exists()
    c = load_cvae(S.packaged_model_dir() / "actuator_cvae.safetensors")
    c.meta = {}
    unstamped = S.SoftRobotModels(**{**models.__dict__, "actuator_cvae": c})
    S.save_models(unstamped, tmp_path / "ok")
    assert load_cvae(tmp_path / "ok" / "actuator_cvae.safetensors").meta["role"] == "actuator"


def test_cvae_meta_must_be_an_object(tmp_path):
    c = load_cvae(S.packaged_model_dir() / "sensor_cvae.safetensors")
    c.meta = ["sensor"]
    with pytest.raises(ConfigError, match="CVAE.meta must be a dict"):
        save_cvae(c, tmp_path / "c.safetensors")
    assert not (tmp_path / "c.safetensors").exists()


@pytest.mark.parametrize("bad", [[0.03, 0.02], [0.02], "0.02-0.03", [0.02, float("nan")], [0.02, 0.02]])
def test_a_bad_recorded_range_is_refused(tmp_path, bad):
    d = _copy(tmp_path)
    m = json.loads((d / "models.json").read_text())
    m["info"]["sensor_range_v"] = bad
    (d / "models.json").write_text(json.dumps(m))
    with pytest.raises(ModelFileError, match="info.sensor_range_v must be"):
        S.load_models(d)


def test_filter_log_reports_nan_as_non_finite(models, rec):
    """NaN is a non-finite value, not a voltage outside the domain (a review found the wrong error)."""
    from bayesense.errors import NonFiniteError

    y = rec.sensor_v.copy()
    y[4] = float("nan")
    with pytest.raises(NonFiniteError, match="sensor_v holds NaN/inf"):
        S.filter_log(models, SD.Record(rec.pressure_kpa, y, None, 0.04), methods=("polyfit",))


def test_save_models_does_not_change_the_models(models, tmp_path):
    c = load_cvae(S.packaged_model_dir() / "actuator_cvae.safetensors")
    c.meta = {}
    S.save_models(S.SoftRobotModels(**{**models.__dict__, "actuator_cvae": c}), tmp_path / "m")
    assert c.meta == {}  # stamped in the file only
    assert load_cvae(tmp_path / "m" / "actuator_cvae.safetensors").meta == {"experiment": "softrobot", "role": "actuator"}


@pytest.mark.parametrize("case, phrase", [("same", "same CVAE object"), ("list", "meta must be a dict"),
                                          ("missing", None)])
def test_save_models_cvae_meta_cases(models, tmp_path, case, phrase):
    c = load_cvae(S.packaged_model_dir() / "sensor_cvae.safetensors")
    if case == "same":
        m = S.SoftRobotModels(**{**models.__dict__, "actuator_cvae": c, "sensor_cvae": c})
    elif case == "list":
        c.meta = ["sensor"]
        m = S.SoftRobotModels(**{**models.__dict__, "sensor_cvae": c})
    else:  # an object without the attribute (made before it existed): treated as unannotated
        del c.meta
        m = S.SoftRobotModels(**{**models.__dict__, "sensor_cvae": c})
    if phrase is None:
        S.save_models(m, tmp_path / "m")
        assert load_cvae(tmp_path / "m" / "sensor_cvae.safetensors").meta["role"] == "sensor"
    else:
        with pytest.raises(ConfigError, match=phrase):
            S.save_models(m, tmp_path / "m")
        assert not (tmp_path / "m").exists()


@pytest.mark.parametrize("col", ["sensor_v", "pressure_kpa", "camera_deg"])
def test_training_on_a_constant_column_is_refused_before_fitting(col):
    """A constant column leaves nothing to learn and no range to check inputs against (a review
    found a constant sensor column gave models that saved but did not load)."""
    from bayesense.errors import InsufficientDataError

    r = PN.run(PD.test_signals()["test1"][:1500], 0.0, seed=0)
    cols = {"pressure_kpa": r.pressure_kpa, "sensor_v": r.sensor_v, "camera_deg": r.camera_deg}
    cols[col] = np.full_like(cols[col], 0.025 if col == "sensor_v" else 10.0)
    data = SD.split_record(SD.Record(cols["pressure_kpa"], cols["sensor_v"], cols["camera_deg"], 0.04), 0.2,
                           {"kind": "memory"})
    with pytest.raises(InsufficientDataError, match=f"{col} column is constant"):
        S.train_models(0, S.TrainConfig(max_samples=1000), data=data)
