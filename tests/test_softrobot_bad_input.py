"""Soft-robot bad input and silently wrong results (review sections 4, 8, 12, 14).

* vai-pf: a weight collapse (ESS ~ 1) no longer gives a variance of exactly 0; the step is
  regularized and a NumericalWarning says so; normal data is untouched (no warning).
* ``progress`` that is not callable: ConfigError before any work.
* a models.json ``dbn_config`` with an unknown key: ModelFileError naming it.
* ``read_log`` / ``read_training_log`` rate given as a bool, string, ...: ConfigError.
* polyfit / rnn: variance NaN through ``SoftRobotEstimator`` (a documented sentinel, unchanged).

Reuses the shipped models; no training.
"""

from __future__ import annotations

import json
import math
import shutil
import warnings

import numpy as np
import pytest

from bayesense.api import SoftRobotEstimator
from bayesense.errors import ConfigError, ModelFileError, NumericalWarning
from bayesense.experiments import softrobot as S
from bayesense.experiments import softrobot_data as SD
from bayesense.experiments import softrobot_estimators as SE
from bayesense.sim import pneunet as PN
from bayesense.sim import pneunet_data as PD

pytestmark = pytest.mark.skipif(not (S.packaged_model_dir() / "models.json").exists(), reason="no shipped models")

# the review's reproducer: at rest, then the sensor jumps across its whole domain in one 25 Hz step
JUMP = [(0.0, 0.0174), (75.0, 0.0366)]


@pytest.fixture(scope="module")
def models():
    return S.load_models(S.packaged_model_dir())


@pytest.fixture(scope="module")
def rec():
    return PN.run(PD.test_signals()["test1"][:100], 0.0, seed=0)


def _copy(tmp_path):
    d = tmp_path / "m"
    shutil.copytree(S.packaged_model_dir(), d)
    return d


# ------------------------------------------------------------------------------------------------
# 1. vai-pf weight collapse
# ------------------------------------------------------------------------------------------------
def test_vai_pf_collapse_warns_and_reports_a_nonzero_variance(models):
    est = SoftRobotEstimator("vai-pf", models=models)
    est.step(*JUMP[0])
    with pytest.warns(NumericalWarning, match=r"collapsed onto 1 effective particle.*regularized"):
        e = est.step(*JUMP[1])
    stream = est._stream
    assert stream.collapses and stream.collapses[0][0] == 1
    # the regularized variance: about the predictive cloud's (~1 deg² here), never 0
    assert 0.1 < e.variance < 10.0
    lo, hi = e.interval95()
    assert hi - lo > 1.0
    # the resampled particles were roughened: not one point any more
    assert np.unique(stream.belief.particles[:, 0].numpy()).size > 100
    # the reported variance is that of the carried particle cloud (up to Monte Carlo error)
    cloud = float(stream.belief.cov()[0, 0])
    assert 0.5 * e.variance < cloud < 2.0 * e.variance
    with warnings.catch_warnings():
        warnings.simplefilter("error", NumericalWarning)
        nxt = est.step(75.0, 0.0366)  # the next step is an ordinary one
    assert math.isfinite(nxt.variance) and nxt.variance > 0


def test_vai_pf_collapse_mean_is_the_surviving_particle(models):
    """The repair widens the variance only: the mean is the weighted one the filter computed."""
    s = SE.make_estimator("vai-pf", models, seed=0).stream()
    s.step(*JUMP[0])
    with pytest.warns(NumericalWarning):
        m, v = s.step(*JUMP[1])
    assert m == pytest.approx(float(s.last.mean[0]))
    assert v == pytest.approx(float(s.last.cov[0, 0])) and v > 0.1


def test_vai_pf_run_warns_once_per_record(models, rec):
    u, y = rec.pressure_kpa.copy(), rec.sensor_v.copy()
    lo, hi = models.sensor_domain_v
    y[[20, 21, 40, 41]] = [lo, hi, lo, hi]  # two jumps across the whole sensor domain
    est = SE.make_estimator("vai-pf", models, seed=0)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        out = est.run(u, y)
    num = [x for x in w if issubclass(x.category, NumericalWarning)]
    assert len(num) == 1, [str(x.message) for x in w]
    assert "sample(s) of the record" in str(num[0].message)
    assert np.all(out.var > 0) and np.all(np.isfinite(out.var))


def test_vai_pf_collapse_without_resampling_leaves_the_particles(models):
    """ess_threshold = 0 asks for no resampling: only the reported variance is widened."""
    cfg = SE.DBNConfig(**{**models.dbn_config.to_json(), "ess_threshold": 0.0})
    s = SE.make_estimator("vai-pf", models, seed=0, config=cfg).stream()
    s.step(*JUMP[0])
    with pytest.warns(NumericalWarning, match="collapsed"):
        _, v = s.step(*JUMP[1])
    assert v > 0.1
    assert not bool(s.last.resampled)
    assert s.belief.particles.data_ptr() == s.model.transition.last.data_ptr()  # the predictive cloud, as is


def test_vai_pf_normal_data_never_warns_and_is_reproducible(models, rec):
    with warnings.catch_warnings():
        warnings.simplefilter("error", NumericalWarning)
        a = SE.make_estimator("vai-pf", models, seed=3).run(rec.pressure_kpa, rec.sensor_v)
        b = SE.make_estimator("vai-pf", models, seed=3).run(rec.pressure_kpa, rec.sensor_v)
    np.testing.assert_array_equal(a.mean, b.mean)
    np.testing.assert_array_equal(a.var, b.var)
    assert np.all(a.var > 0)


# ------------------------------------------------------------------------------------------------
# 2. progress must be callable, checked before any work
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("progress", [3, "x", True, [print]])
def test_run_methods_refuses_a_progress_that_is_not_callable_up_front(models, rec, monkeypatch, progress):
    ran = []
    real = S.make_estimator
    monkeypatch.setattr(S, "make_estimator", lambda *a, **k: ran.append(a[0]) or real(*a, **k))
    with pytest.raises(ConfigError, match="progress must be a callable"):
        S.run_methods(models, rec.pressure_kpa, rec.sensor_v, methods=["gpr-ekf", "polyfit"], progress=progress)
    assert ran == []  # refused before the first method ran


def test_run_methods_refuses_a_config_that_is_not_a_dbn_config_up_front(models, rec):
    with pytest.raises(ConfigError, match="config must be a DBNConfig"):
        S.run_methods(models, rec.pressure_kpa, rec.sensor_v, methods=["polyfit", "gpr-ekf"], config={"a": 1})


def test_run_methods_progress_still_works(models, rec):
    calls = []
    S.run_methods(models, rec.pressure_kpa, rec.sensor_v, methods=["polyfit", "gpr-ekf"], progress=calls.append)
    assert calls == [1, 1]


def test_other_entry_points_refuse_a_progress_that_is_not_callable(models, rec):
    sig = {"a": (rec.pressure_kpa, 0.0)}
    with pytest.raises(ConfigError, match="progress"):
        S.evaluate(models, sig, ["polyfit"], progress=3)
    with pytest.raises(ConfigError, match="progress"):
        S.run_benchmark(models, S.BenchmarkConfig.quick(), methods=["polyfit"], progress=3)
    with pytest.raises(ConfigError, match="progress"):
        S.calibrate_dbn(models, 0, S.CalibrationConfig.quick(), progress=3)
    with pytest.raises(ConfigError, match="progress"):
        S.train_models(0, S.TrainConfig.quick(), progress="stage")
    with pytest.raises(ConfigError, match="progress"):
        S.load_models(progress=3)
    record = SD.Record(rec.pressure_kpa, rec.sensor_v, None, 1.0 / 25.0)
    with pytest.raises(ConfigError, match="progress"):
        S.filter_log(models, record, ["polyfit"], progress=3)


# ------------------------------------------------------------------------------------------------
# 3. dbn_config: unknown keys refused
# ------------------------------------------------------------------------------------------------
def test_dbn_config_from_json_refuses_an_unknown_key():
    good = SE.DBNConfig().to_json()
    assert SE.DBNConfig.from_json(good) == SE.DBNConfig()
    assert SE.DBNConfig.from_json({"num_particles": 10}) == SE.DBNConfig(num_particles=10)
    with pytest.raises(ConfigError, match=r"unknown DBNConfig key\(s\) 'bogus'.*num_particles"):
        SE.DBNConfig.from_json({**good, "bogus": 1})
    with pytest.raises(ConfigError, match="'num_particle'"):  # a typo is not dropped silently
        SE.DBNConfig.from_json({"num_particle": 10})


@pytest.mark.parametrize("edit, phrase", [
    (lambda c: c.__setitem__("bogus", 1), r"invalid dbn_config.*unknown DBNConfig key\(s\) 'bogus'"),
    (lambda c: c.__setitem__("num_particle", 10), "'num_particle'"),
])
def test_models_json_with_an_unknown_dbn_config_key_is_a_model_file_error(tmp_path, edit, phrase):
    d = _copy(tmp_path)
    m = json.loads((d / "models.json").read_text())
    edit(m["dbn_config"])
    (d / "models.json").write_text(json.dumps(m))
    with pytest.raises(ModelFileError, match=phrase):
        S.load_models(d)


@pytest.mark.parametrize("value", [[], 0, "", False])
def test_models_json_with_a_dbn_config_that_is_not_an_object(tmp_path, value):
    d = _copy(tmp_path)
    m = json.loads((d / "models.json").read_text())
    m["dbn_config"] = value  # falsy, but not "missing": it used to be read as the defaults
    (d / "models.json").write_text(json.dumps(m))
    with pytest.raises(ModelFileError, match="invalid dbn_config"):
        S.load_models(d)


def test_models_json_without_dbn_config_uses_the_defaults(tmp_path):
    d = _copy(tmp_path)
    m = json.loads((d / "models.json").read_text())
    del m["dbn_config"]
    (d / "models.json").write_text(json.dumps(m))
    assert S.load_models(d).dbn_config == SE.DBNConfig()


# ------------------------------------------------------------------------------------------------
# 4. read_log's rate
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def log_path(tmp_path_factory, rec):
    p = tmp_path_factory.mktemp("log") / "log.csv"
    SD.write_log(p, SD.Record(rec.pressure_kpa, rec.sensor_v, rec.camera_deg, 1.0 / 25.0))
    return p


@pytest.mark.parametrize("rate", ["25", True, np.bool_(True), False, None, float("nan"), float("inf"), 0, -25.0,
                                  1 + 0j, [25.0], np.array([25.0, 30.0])])
def test_read_log_refuses_a_rate_that_is_not_a_real_number_of_hz(log_path, rate):
    with pytest.raises(ConfigError, match=r"rate_hz must be a finite real number of Hz > 0"):
        SD.read_log(log_path, rate_hz=rate)


def test_read_log_rate_is_checked_before_the_file(tmp_path):
    with pytest.raises(ConfigError, match="rate_hz"):
        SD.read_log(tmp_path / "missing.csv", rate_hz=True)


@pytest.mark.parametrize("rate", [25, 25.0, np.float64(25.0), np.int64(25)])
def test_read_log_takes_real_rates(log_path, rate):
    r = SD.read_log(log_path, rate_hz=rate)
    assert r.dt_s == pytest.approx(0.04)
    assert r.rate_hz == pytest.approx(25.0)


def test_read_training_log_refuses_a_bool_rate(log_path):
    with pytest.raises(ConfigError, match="rate_hz"):
        SD.read_training_log(log_path, rate_hz=True)


# ------------------------------------------------------------------------------------------------
# 5. polyfit / rnn: variance NaN (documented sentinel, behaviour unchanged)
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["polyfit", "rnn"])
def test_point_estimators_report_nan_variance_as_documented(models, method):
    e = SoftRobotEstimator(method, models=models).step(30.0, 0.0262)
    assert math.isfinite(e.mean) and math.isnan(e.variance) and math.isnan(e.sd)
    assert method not in SE.PROBABILISTIC
    assert "variance = nan" in SE.__doc__ and method in SE.__doc__


def test_write_log_with_its_arguments_swapped_is_a_config_error(tmp_path, rec):
    record = SD.Record(rec.pressure_kpa, rec.sensor_v, None, 1.0 / 25.0)
    with pytest.raises(ConfigError, match=r"write_log\(path, record\): record must be a Record"):
        SD.write_log(record, tmp_path / "log.csv")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="columns must be a LogColumns"):
        SD.write_log(tmp_path / "log.csv", record, columns={"time": "t"})
    assert not (tmp_path / "log.csv").exists()
