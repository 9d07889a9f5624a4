"""Bad input at the soft-robot experiment's public entry points: typed errors, raised before any state changes.

Covers the probe of ``api.SoftRobotEstimator``, ``experiments/softrobot*.py`` and ``sim/pneunet*.py``:
non-numeric, non-scalar and non-finite step inputs, seeds, method names, corrupt or foreign model
folders, rig configurations, benchmark/calibration/training options and records. State safety is
checked against a reference answer: after refused steps, the next valid steps give exactly (bit for
bit) what an estimator that never saw them gives. Reuses the shipped models; no training.
"""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
import torch

from bayesense.api import SoftRobotEstimator
from bayesense.errors import (
    ConfigError,
    DataFileError,
    ModelFileError,
    NonFiniteError,
    OutOfDomainError,
    ShapeError,
)
from bayesense.experiments import softrobot as S
from bayesense.experiments import softrobot_data as SD
from bayesense.experiments import softrobot_estimators as SE
from bayesense.sim import pneunet as PN
from bayesense.sim import pneunet_data as PD

pytestmark = pytest.mark.skipif(not (S.packaged_model_dir() / "models.json").exists(), reason="no shipped models")


@pytest.fixture(scope="module")
def models():
    return S.load_models(S.packaged_model_dir())


@pytest.fixture(scope="module")
def rec():
    return PN.run(PD.test_signals()["test1"][:60], 0.0, seed=0)


# ------------------------------------------------------------------------------------------------
# SoftRobotEstimator.step
# ------------------------------------------------------------------------------------------------
BAD_STEP = [
    (None, OutOfDomainError, "real number"), ("10", OutOfDomainError, "real number"),
    (True, OutOfDomainError, "real number"), (1 + 0j, OutOfDomainError, "real number"),
    (np.complex128(1.0), OutOfDomainError, "real number"), (np.array(["a"])[0], OutOfDomainError, "real number"),
    (np.array([]), ShapeError, "single number"),
    (torch.tensor([1.0, 2.0]), ShapeError, "single number"), ([1.0], OutOfDomainError, "real number"),
    (float("nan"), NonFiniteError, "finite"), (torch.tensor(float("inf")), NonFiniteError, "finite"),
]


@pytest.mark.parametrize("bad, err, phrase", BAD_STEP)
@pytest.mark.parametrize("which", ["pressure", "sensor"])
def test_step_refuses_non_real_or_non_scalar(models, bad, err, phrase, which):
    est = SoftRobotEstimator("gpr-ekf", models=models)
    args = (bad, 0.027) if which == "pressure" else (10.0, bad)
    with pytest.raises(err, match=phrase):
        est.step(*args)
    assert est.step_count == 0


@pytest.mark.parametrize("method", ["gpr-ekf", "vai-pf", "rnn"])
def test_refused_steps_leave_the_estimator_as_it_was(models, rec, method):
    ref = SoftRobotEstimator(method, models=models, seed=5)
    est = SoftRobotEstimator(method, models=models, seed=5)
    bad = [(float("nan"), 0.027, NonFiniteError), (10.0, math.inf, NonFiniteError), (200.0, 0.027, OutOfDomainError),
           ("x", 0.027, OutOfDomainError), (np.ones(2), 0.027, ShapeError), (None, 0.027, OutOfDomainError),
           (10.0, 1 + 1j, OutOfDomainError), (True, 0.027, OutOfDomainError)]
    for t in range(12):
        a = ref.step(float(rec.pressure_kpa[t]), float(rec.sensor_v[t]))
        for u, y, err in bad:
            with pytest.raises(err):
                est.step(u, y)
        b = est.step(float(rec.pressure_kpa[t]), float(rec.sensor_v[t]))
        assert (a.mean, a.step) == (b.mean, b.step)
        assert a.variance == b.variance or (math.isnan(a.variance) and math.isnan(b.variance))


def test_step_takes_numpy_and_torch_scalars_without_warnings(models, rec):
    u, y = float(rec.pressure_kpa[5]), float(rec.sensor_v[5])
    ref = SoftRobotEstimator("gpr-ekf", models=models)
    want = [ref.step(u, y).mean, ref.step(12.0, y).mean, ref.step(13.0, y).mean]
    est = SoftRobotEstimator("gpr-ekf", models=models)
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a requires_grad tensor used to warn on float()
        got = [est.step(torch.tensor(u, dtype=torch.float64, requires_grad=True), np.array(y)).mean,
               est.step(np.int64(12), np.float64(y)).mean, est.step(13, torch.tensor(y, dtype=torch.float64)).mean]
    assert got == want


@pytest.mark.parametrize("seed", [None, 1.5, "a", True, -1, 2**70])
@pytest.mark.parametrize("method", ["gpr-ekf", "vai-pf"])
def test_estimator_refuses_bad_seed_for_every_method(models, seed, method):
    with pytest.raises(ConfigError, match="seed"):
        SoftRobotEstimator(method, models=models, seed=seed)


@pytest.mark.parametrize("method", [None, 3, ["gpr-ekf"], "GPR-EKF"])
def test_estimator_refuses_bad_method(models, method):
    with pytest.raises(ConfigError, match="unknown method"):
        SoftRobotEstimator(method, models=models)


@pytest.mark.parametrize("m", [3, object(), {"a": 1}])
def test_estimator_refuses_models_that_are_not_a_path(m):
    with pytest.raises(ModelFileError, match="a model folder is a path"):
        SoftRobotEstimator("gpr-ekf", models=m)


# ------------------------------------------------------------------------------------------------
# model folders
# ------------------------------------------------------------------------------------------------
def _copy(tmp_path, name="m"):
    d = tmp_path / name
    shutil.copytree(S.packaged_model_dir(), d)
    return d


def _edit(d, fn, drop_sha=False):
    m = json.loads((d / "models.json").read_text())
    out = fn(m)
    if drop_sha:
        for v in m["files"].values():
            v.pop("sha256", None)
    (d / "models.json").write_text(json.dumps(m if out is None else out))
    return d


@pytest.mark.parametrize("edit, phrase", [
    (lambda m: m.__setitem__("experiment", "viscosity"), "experiment 'viscosity'"),
    (lambda m: m.__setitem__("format_version", True), "format version"),
    (lambda m: m.__setitem__("files", [1]), "'files' must be an object"),
    (lambda m: m["files"].__setitem__("polyfit", "polyfit.safetensors"), "must name a file"),
    (lambda m: m["files"]["polyfit"].__setitem__("name", 3), "must name a file"),
    (lambda m: m["files"]["polyfit"].__setitem__("name", "."), "must name a file"),
    (lambda m: m["files"]["polyfit"].__setitem__("name", "/etc/hostname"), "must name a file"),
    (lambda m: m.__setitem__("dbn_config", [1]), "invalid dbn_config"),
    (lambda m: m["dbn_config"].__setitem__("ess_threshold", "a"), "ess_threshold"),
    (lambda m: m.__setitem__("info", [1]), "'info' must be an object"),
    (lambda m: m["info"].__setitem__("pressure_range_kpa", [1]), "pressure_range_kpa"),
    (lambda m: m["info"].__setitem__("pressure_range_kpa", None), "pressure_range_kpa"),
    (lambda m: m["info"].__setitem__("pressure_range_kpa", ["a", "b"]), "pressure_range_kpa"),
    (lambda m: m["info"].__setitem__("pressure_range_kpa", [0, float("inf")]), "pressure_range_kpa"),
    (lambda m: m["info"].__setitem__("pressure_range_kpa", [-10, 200]), "pressure_range_kpa"),
    (lambda m: m["info"].__setitem__("pressure_range_kpa", [75, 0]), "pressure_range_kpa"),
    (lambda m: m["info"].__setitem__("sample_rate_hz", "a"), "sample_rate_hz"),
    (lambda m: m["info"].__setitem__("sample_rate_hz", float("nan")), "sample_rate_hz"),
])
def test_malformed_manifest_is_a_model_file_error(tmp_path, edit, phrase):
    d = _edit(_copy(tmp_path), edit)
    with pytest.raises(ModelFileError, match=phrase):
        S.load_models(d)


def test_manifest_that_is_a_folder(tmp_path):
    d = _copy(tmp_path)
    (d / "models.json").unlink()
    (d / "models.json").mkdir()
    with pytest.raises(ModelFileError, match="is not a file"):
        S.load_models(d)


@pytest.mark.parametrize("dst, src, phrase", [
    ("actuator_gp", "sensor_gp", "'sensor' GP"), ("actuator_gp", "ss_sensor_gp", "'ss_sensor' GP"),
    ("sensor_gp", "actuator_gp", "'actuator' GP"), ("ss_transition_gp", "ss_sensor_gp", "'ss_sensor' GP"),
])
def test_gp_file_of_another_role_is_refused(tmp_path, dst, src, phrase):
    d = _copy(tmp_path)
    (d / f"{dst}.safetensors").write_bytes((d / f"{src}.safetensors").read_bytes())
    _edit(d, lambda m: None, drop_sha=True)
    with pytest.raises(ModelFileError, match=phrase):
        S.load_models(d)


def test_model_file_that_is_a_folder(tmp_path):
    d = _copy(tmp_path)
    (d / "polyfit.safetensors").unlink()
    (d / "polyfit.safetensors").mkdir()
    _edit(d, lambda m: None, drop_sha=True)
    with pytest.raises(ModelFileError, match="missing"):
        S.load_models(d)


# ------------------------------------------------------------------------------------------------
# estimators, run_methods, evaluate, benchmark, calibration, training options
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("u, err, phrase", [
    (np.array(["a"] * 10), ShapeError, "real numbers"), (np.ones(10) + 1j, ShapeError, "complex"),
    (np.ones(10, bool), ShapeError, "booleans"), (np.array([1.0] * 9 + [None], dtype=object), ShapeError, "real numbers"),
])
def test_records_of_non_real_values_are_refused(models, rec, u, err, phrase):
    with pytest.raises(err, match=phrase):
        SE.make_estimator("gpr-ekf", models).run(u, rec.sensor_v[:10])
    with pytest.raises(err, match=phrase):
        S.run_methods(models, u, rec.sensor_v[:10], ("gpr-ekf",))


def test_make_estimator_argument_checks(models):
    with pytest.raises(ConfigError, match="SoftRobotModels"):
        SE.make_estimator("gpr-ekf", None)
    with pytest.raises(ConfigError, match="DBNConfig"):
        SE.make_estimator("gpr-ekf", models, config={"a": 1})
    with pytest.raises(ConfigError, match="2\\*\\*63"):
        SE.make_estimator("vai-pf", models, seed=2**64)
    with pytest.raises(ConfigError, match="integer"):
        SE.make_estimator("gpr-ekf", models, seed="a")


@pytest.mark.parametrize("kw, phrase", [
    (dict(num_particles=10**9), "at most"), (dict(ess_threshold="a"), "ess_threshold"), (dict(ess_threshold=None), "ess_threshold"),
    (dict(x0_sd_deg=True), "x0_sd_deg"), (dict(ess_threshold=True), "ess_threshold"),
])
def test_dbn_config_refuses(kw, phrase):
    with pytest.raises(ConfigError, match=phrase):
        SE.DBNConfig(**kw)
    with pytest.raises(ConfigError, match="dict"):
        SE.DBNConfig.from_json([1])


def test_dbn_config_takes_numpy_scalars_as_plain_floats():
    c = SE.DBNConfig(x0_sd_deg=np.float32(0.5), num_particles=np.int64(10))
    assert type(c.x0_sd_deg) is float and c.x0_sd_deg == 0.5
    json.dumps(c.to_json(), default=int)


@pytest.mark.parametrize("kw, phrase", [
    (dict(methods=()), "empty"), (dict(methods="polyfit"), "sequence of method names"), (dict(methods=None), "sequence"),
    (dict(methods=("polyfit", "polyfit")), "twice"), (dict(seed=None), "seed"), (dict(seed="a"), "seed"),
    (dict(seed=1.5), "seed"), (dict(seed=True), "seed"), (dict(seed=-1), "seed"),
])
def test_run_methods_refuses(models, rec, kw, phrase):
    kw = {"methods": ("vai-pf",), **kw}
    with pytest.raises(ConfigError, match=phrase):
        S.run_methods(models, rec.pressure_kpa, rec.sensor_v, **kw)


GOOD = {"a": (np.linspace(0, 20, 20), 0.0)}


@pytest.mark.parametrize("kw, err, phrase", [
    (dict(signals=[]), ConfigError, "non-empty dict"), (dict(signals={}), ConfigError, "non-empty dict"),
    (dict(signals={"a": np.ones(20)}), ShapeError, "pair"), (dict(signals={"a": (np.ones(20), 0.0, 1)}), ShapeError, "pair"),
    (dict(signals={"a": (np.ones(20), "x")}), OutOfDomainError, "offset_kpa"),
    (dict(methods=()), ConfigError, "empty"), (dict(seeds=()), ConfigError, "seeds"), (dict(seeds=5), ConfigError, "seeds"),
    (dict(seeds=[1.5]), ConfigError, "seed"), (dict(seeds=[True]), ConfigError, "seed"), (dict(seeds=[-1]), ConfigError, "seed"),
    (dict(seeds=["a"]), ConfigError, "seed"), (dict(config={}), ConfigError, "DBNConfig"),
])
def test_evaluate_refuses(models, kw, err, phrase):
    kw = {"signals": GOOD, "methods": ("polyfit",), **kw}
    with pytest.raises(err, match=phrase):
        S.evaluate(models, **kw)
    with pytest.raises(ConfigError, match="SoftRobotModels"):
        S.evaluate(None, GOOD, ("polyfit",))


@pytest.mark.parametrize("kw", [dict(seeds=0), dict(seeds=-1), dict(seeds=1.5), dict(seeds=True), dict(duration_s=0.0),
                                dict(duration_s=-1.0), dict(duration_s=float("nan")), dict(duration_s=1e9),
                                dict(duration_s="a"), dict(robustness_runs=-1), dict(robustness_runs=1.5),
                                dict(robustness_duration_s=float("nan")), dict(robustness_duration_s=0.1),
                                dict(figures="yes")])
def test_benchmark_config_refuses(kw):
    with pytest.raises(ConfigError, match="BenchmarkConfig"):
        S.BenchmarkConfig(**kw)


@pytest.mark.parametrize("kw, phrase", [(dict(seed=-1), "seed"), (dict(seed="a"), "seed"), (dict(seed=1.5), "seed"),
                                        (dict(methods=()), "empty"), (dict(cfg={"seeds": 1}), "BenchmarkConfig")])
def test_run_benchmark_refuses(models, kw, phrase):
    kw = {"cfg": S.BenchmarkConfig(seeds=1, duration_s=2.0, figures=False, robustness_runs=0), "methods": ("polyfit",), **kw}
    with pytest.raises(ConfigError, match=phrase):
        S.run_benchmark(models, **kw)


@pytest.mark.parametrize("kw", [dict(num_inducing=0), dict(num_inducing=1.5), dict(num_inducing="a"), dict(num_inducing=True),
                                dict(hyper_subset=0), dict(exact_subset=-1), dict(cvae_lr=0.0), dict(cvae_lr=float("nan")),
                                dict(rnn_window=0), dict(rnn_max_seconds=-1.0), dict(max_samples=5), dict(max_samples=1.5),
                                dict(dbn="x"), dict(calibration="x")])
def test_train_config_refuses(kw):
    with pytest.raises(ConfigError, match="TrainConfig"):
        S.TrainConfig(**kw)


def test_train_models_refuses_bad_arguments_before_any_work():
    with pytest.raises(ConfigError, match="TrainConfig"):
        S.train_models(0, {"a": 1})
    with pytest.raises(ConfigError, match="TrainingData"):
        S.train_models(0, S.TrainConfig.quick(), data="x")
    with pytest.raises(ConfigError, match="seed"):
        S.train_models(-1, S.TrainConfig.quick())


@pytest.mark.parametrize("kw", [dict(runs=0), dict(runs=1.5), dict(duration_s=0.0), dict(duration_s=float("nan")),
                                dict(walks_kpa=()), dict(walks_kpa=(-1.0,)), dict(walks_kpa=(float("nan"),)),
                                dict(noise_scales=(0.0,)), dict(jitters_deg=(-1.0,)), dict(pf_noise_scales=()),
                                dict(walks_kpa=0.1)])
def test_calibration_config_refuses(kw):
    with pytest.raises(ConfigError, match="CalibrationConfig"):
        S.CalibrationConfig(**kw)


@pytest.mark.parametrize("kw, phrase", [
    (dict(n=0), "n must"), (dict(n=1.5), "n must"), (dict(duration_s=0.0), "duration_s"), (dict(duration_s=float("inf")), "duration_s"),
    (dict(duration_s=0.05), "duration_s"), (dict(max_offset_kpa=-5.0), "max_offset_kpa"),
    (dict(max_offset_kpa=float("nan")), "max_offset_kpa"), (dict(seed=-1), "seed"), (dict(seed=None), "seed"),
])
def test_calibration_signals_refuses(kw, phrase):
    kw = {"seed": 0, **kw}
    with pytest.raises(ConfigError, match=phrase):
        S.calibration_signals(**kw)


@pytest.mark.parametrize("kw, phrase", [(dict(seed="a"), "seed"), (dict(camera_sd_deg=float("nan")), "camera_sd_deg"),
                                        (dict(camera_sd_deg=0.0), "camera_sd_deg"), (dict(cfg="x"), "CalibrationConfig")])
def test_calibrate_dbn_refuses(models, kw, phrase):
    kw = {"seed": 0, **kw}
    with pytest.raises(ConfigError, match=phrase):
        S.calibrate_dbn(models, **kw)


@pytest.mark.parametrize("x, err", [(np.r_[1.0, np.nan, 2, 3], NonFiniteError), (np.array([]), Exception),
                                    (np.ones(2), Exception), (np.ones((5, 5)), ShapeError), (np.array(1.0), ShapeError),
                                    (np.array(["a"] * 5), ShapeError), (None, ShapeError), (np.ones(5) + 1j, ShapeError)])
def test_label_functions_refuse_bad_labels(x, err):
    from bayesense.errors import BayesenseError

    with pytest.raises(err) as e1:
        S.camera_noise_sd(x)
    with pytest.raises(err) as e2:
        S.denoise_labels(x)
    assert isinstance(e1.value, BayesenseError) and isinstance(e2.value, BayesenseError)


@pytest.mark.parametrize("kw", [dict(noise_sd_deg=float("nan")), dict(noise_sd_deg=-1.0), dict(widths=()),
                                dict(widths=(0.0,)), dict(widths=(-1.0,)), dict(widths=(float("nan"),)), dict(widths=(1e9,))])
def test_denoise_labels_refuses_bad_options(kw):
    with pytest.raises(ConfigError):
        S.denoise_labels(np.arange(20.0), **kw)


@pytest.mark.parametrize("p, off, tr, err", [
    (np.array(["a"] * 20), 0.0, (0, 75), ShapeError), (np.ones(20) + 1j, 0.0, (0, 75), ShapeError),
    (np.ones(20, bool), 0.0, (0, 75), ShapeError), (np.ones(20), "a", (0, 75), OutOfDomainError),
    (np.ones(20), None, (0, 75), OutOfDomainError), (np.ones(20), np.ones(2), (0, 75), ShapeError),
    (np.ones(20), True, (0, 75), OutOfDomainError), (np.ones(20), 0.0, (float("nan"), 75), ConfigError),
    (np.ones(20), 0.0, "ab", ConfigError), (np.ones(20), 0.0, None, ConfigError), (np.ones(20), 0.0, (0,), ConfigError),
])
def test_validate_nominal_pressure_refuses(p, off, tr, err):
    with pytest.raises(err):
        S.validate_nominal_pressure(p, off, tr)


def test_validate_nominal_pressure_takes_a_grad_tensor():
    u = S.validate_nominal_pressure(torch.ones(20, requires_grad=True) * 10)
    assert u.dtype == np.float64 and u[0] == 10.0


def test_save_models_refuses_a_non_model(tmp_path):
    with pytest.raises(ConfigError, match="SoftRobotModels"):
        S.save_models(None, tmp_path / "out")
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------------------------------------
# the simulated rig
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("u, phrase", [(np.array(["a", "b", "c"]), "real numbers"), (np.array([1 + 1j, 2, 3]), "complex"),
                                       (np.array([True, False, True]), "booleans"), (None, "real numbers")])
def test_rig_refuses_non_real_pressures(u, phrase):
    with pytest.raises(ShapeError, match=phrase):
        PN.run(u, seed=0)


def test_rig_takes_grad_tensors_like_arrays():
    a = PN.run(torch.ones(5, requires_grad=True) * 10, seed=0)
    b = PN.run(np.full(5, 10.0), seed=0)
    np.testing.assert_array_equal(a.sensor_v, b.sensor_v)


@pytest.mark.parametrize("kw, err, phrase", [
    (dict(offset_kpa="a"), OutOfDomainError, "offset_kpa"), (dict(offset_kpa=None), OutOfDomainError, "offset_kpa"),
    (dict(offset_kpa=1 + 0j), OutOfDomainError, "offset_kpa"), (dict(offset_kpa=True), OutOfDomainError, "offset_kpa"),
    (dict(offset_kpa=np.array([1.0, 2.0])), ShapeError, "offset_kpa"),
    (dict(input_noise_frac="a"), ConfigError, "input_noise_frac"), (dict(input_noise_frac=1e300), ConfigError, "input_noise_frac"),
    (dict(input_noise_frac=True), ConfigError, "input_noise_frac"), (dict(seed=-1), ConfigError, "seed"),
    (dict(seed=1.5), ConfigError, "seed"), (dict(seed=np.random.RandomState(0)), ConfigError, "seed"),
    (dict(config="x"), ConfigError, "PneuNetConfig"), (dict(config={}), ConfigError, "PneuNetConfig"),
])
def test_rig_refuses_bad_arguments(kw, err, phrase):
    kw = {"seed": 0, **kw}
    with pytest.raises(err, match=phrase):
        PN.run(np.full(5, 10.0), **kw)


def test_rig_takes_numpy_and_tensor_scalars_as_offset():
    a = PN.run(np.full(5, 10.0), 1.0, seed=0)
    for off in (np.float32(1.0), torch.tensor(1.0), np.int64(1)):
        np.testing.assert_array_equal(PN.run(np.full(5, 10.0), off, seed=0).sensor_v, a.sensor_v)


@pytest.mark.parametrize("make", [
    lambda: PN.RegulatorConfig(tau_s="a"), lambda: PN.RegulatorConfig(tau_s=None), lambda: PN.RegulatorConfig(tau_s=float("inf")),
    lambda: PN.RegulatorConfig(resolution_kpa=float("inf")), lambda: PN.RegulatorConfig(tau_s=True),
    lambda: PN.ActuatorConfig(play_thresholds_kpa=("a",) * 5), lambda: PN.ActuatorConfig(theta75_deg=float("inf")),
    lambda: PN.ActuatorConfig(theta75_deg="a"), lambda: PN.ActuatorConfig(creep_weights=(float("nan"), 0.1)),
    lambda: PN.ActuatorConfig(creep_tau_s=(float("inf"), 1.0)), lambda: PN.ActuatorConfig(creep_weights=((0.1,),), creep_tau_s=((1.0,),)),
    lambda: PN.SensorConfig(r0_ohm=float("inf")), lambda: PN.SensorConfig(adc_bits=10**6), lambda: PN.SensorConfig(adc_bits="a"),
    lambda: PN.SensorConfig(adc_bits=None), lambda: PN.SensorConfig(adc_bits=float("inf")), lambda: PN.SensorConfig(adc_bits=True),
    lambda: PN.SensorConfig(r0_ohm="a"), lambda: PN.CameraConfig(noise_deg=float("inf")), lambda: PN.CameraConfig(noise_deg="a"),
    lambda: PN.PneuNetConfig(sample_rate_hz=float("inf")), lambda: PN.PneuNetConfig(substeps="a"),
    lambda: PN.PneuNetConfig(substeps=None), lambda: PN.PneuNetConfig(substeps=float("inf")), lambda: PN.PneuNetConfig(substeps=10**9),
    lambda: PN.PneuNetConfig(substeps=True), lambda: PN.PneuNetConfig(regulator="x"), lambda: PN.PneuNetConfig(sensor=None),
    lambda: PN.PneuNetConfig(camera={}), lambda: PN.PneuNetConfig(actuator=1), lambda: PN.PneuNetConfig(sample_rate_hz="a"),
    lambda: PN.parameter_sources(1), lambda: PN.validate_pressure(np.array([]), min_len=-1),
])
def test_rig_configs_refuse_bad_values(make):
    with pytest.raises(ConfigError):
        make()


@pytest.mark.parametrize("seed", [None, 1.5, "a", True, -1])
def test_data_protocol_refuses_bad_seeds(seed):
    with pytest.raises(ConfigError, match="seed"):
        PD.training_inputs(seed)
    with pytest.raises(ConfigError, match="seed"):
        PD.run_test_signal("test1", seed)
    with pytest.raises(ConfigError, match="seed"):
        PD.collect_training_data(seed)
    with pytest.raises(ConfigError, match="seed"):
        SD.simulated_log("test1", seed=seed)
    with pytest.raises(ConfigError, match="seed"):
        SD.simulated_training_data(seed)


@pytest.mark.parametrize("a, b", [(np.array(["a", "b"]), np.array([1.0, 2.0])), (np.ones(3) + 1j, np.arange(3.0)),
                                  (np.array([True, False]), np.array([1.0, 2.0])), (np.array([1.0, 2.0]), np.array([True, False]))])
def test_nrmse_refuses_non_real(a, b):
    with pytest.raises(ShapeError, match="real numbers|booleans|complex"):
        PD.nrmse(a, b)


def test_nrmse_takes_grad_tensors():
    assert PD.nrmse(torch.ones(3, requires_grad=True), torch.arange(3.0)) == PD.nrmse(np.ones(3), np.arange(3.0))


# ------------------------------------------------------------------------------------------------
# records and logs
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kw, err, phrase", [
    (dict(dt_s=0.0), ConfigError, "dt_s"), (dict(dt_s=float("nan")), ConfigError, "dt_s"), (dict(dt_s="a"), ConfigError, "dt_s"),
    (dict(pressure_kpa=np.ones((1, 60))), ShapeError, "1-D"), (dict(pressure_kpa=None), ShapeError, "real numbers"),
    (dict(pressure_kpa=np.array(["a"] * 60)), ShapeError, "real numbers"), (dict(sensor_v=np.ones(59)), ShapeError, "samples"),
    (dict(camera_deg=np.ones(55)), ShapeError, "samples"),
])
def test_record_refuses_malformed_arrays(rec, kw, err, phrase):
    base = dict(pressure_kpa=rec.pressure_kpa, sensor_v=rec.sensor_v, camera_deg=rec.truth.angle_deg, dt_s=0.04)
    with pytest.raises(err, match=phrase):
        SD.Record(**{**base, **kw})


def test_record_takes_lists_as_arrays(models, rec):
    a = SD.Record(list(rec.pressure_kpa), list(rec.sensor_v), None, 0.04)
    b = SD.Record(rec.pressure_kpa, rec.sensor_v, None, 0.04)
    assert SD.Record(rec.pressure_kpa, rec.sensor_v, None, 0.04).pressure_kpa is rec.pressure_kpa  # no copy
    ea = S.filter_log(models, a, ("polyfit",)).estimates["polyfit"].mean
    np.testing.assert_array_equal(ea, S.filter_log(models, b, ("polyfit",)).estimates["polyfit"].mean)


def test_filter_log_refuses(models, rec):
    good = SD.Record(rec.pressure_kpa, rec.sensor_v, rec.truth.angle_deg, 0.04)
    with pytest.raises(ConfigError, match="Record"):
        S.filter_log(models, (rec.pressure_kpa, rec.sensor_v), ("polyfit",))
    with pytest.raises(ConfigError, match="Record"):
        S.filter_log(models, rec, ("polyfit",))  # a simulator Run
    with pytest.raises(ConfigError, match="empty"):
        S.filter_log(models, good, ())
    with pytest.raises(ConfigError, match="seed"):
        S.filter_log(models, good, ("vai-pf",), seed=-1)
    nan_ref = SD.Record(rec.pressure_kpa, rec.sensor_v, np.r_[rec.truth.angle_deg[:-1], np.nan], 0.04)
    with pytest.raises(DataFileError, match="angle column holds NaN"):
        S.filter_log(models, nan_ref, ("polyfit",))
    nan_u = SD.Record(np.r_[rec.pressure_kpa[:-1], np.nan], rec.sensor_v, None, 0.04)
    with pytest.raises(DataFileError, match="outside the trained range"):
        S.filter_log(models, nan_u, ("polyfit",))


def test_filter_log_large_seed_keeps_within_the_generator(models, rec):
    good = SD.Record(rec.pressure_kpa, rec.sensor_v, None, 0.04)
    assert S.filter_log(models, good, ("vai-pf",), seed=2**62).estimates["vai-pf"].mean.shape == (60,)


def test_data_helpers_refuse(rec, tmp_path):
    good = SD.Record(rec.pressure_kpa, rec.sensor_v, rec.truth.angle_deg, 0.04)
    for f in ("a", None, float("nan")):
        with pytest.raises(ConfigError, match="validation fraction"):
            SD.split_record(good, f)
        with pytest.raises(ConfigError, match="validation fraction"):
            SD.read_training_log(tmp_path / "x.csv", valid_fraction=f)
    with pytest.raises(ConfigError, match="Record"):
        SD.split_record(None)
    long = SD.Record(np.tile(rec.pressure_kpa, 20), np.tile(rec.sensor_v, 20), np.tile(rec.truth.angle_deg, 20), 0.04)
    bad = SD.Record(long.pressure_kpa, long.sensor_v, np.r_[long.camera_deg[:-1], np.nan], 0.04)
    with pytest.raises(DataFileError, match="camera_deg is NaN"):
        SD.split_record(bad)
    with pytest.raises(ConfigError, match="trained range"):
        SD.check_pressure_range(good, float("nan"), 75)
    with pytest.raises(ConfigError, match="trained range"):
        SD.check_pressure_range(good, 75, 0)
    for r in (float("nan"), "a", 0):
        with pytest.raises(ConfigError, match="rate"):
            SD.require_rate_match(good, r)
    path = SD.write_log(tmp_path / "ok.csv", good)
    for kw, phrase in ((dict(min_rows=-1), "min_rows"), (dict(min_rows="a"), "min_rows"), (dict(min_rows=1.5), "min_rows"),
                       (dict(columns="x"), "LogColumns")):
        with pytest.raises(ConfigError, match=phrase):
            SD.read_log(path, **kw)
    with pytest.raises(DataFileError, match="file path"):
        SD.read_log(None)
    with pytest.raises(ConfigError, match="distinct"):
        SD.LogColumns(pressure="sensor_v")


# ------------------------------------------------------------------------------------------------
# valid inputs a review found refused by the first version of these checks (each gives what the
# plain form it stands for gives, bit for bit)
# ------------------------------------------------------------------------------------------------
def test_step_takes_one_element_tensors_and_other_real_number_types(models, rec):
    from decimal import Decimal
    from fractions import Fraction

    u, y = float(rec.pressure_kpa[5]), float(rec.sensor_v[5])
    ref = SoftRobotEstimator("gpr-ekf", models=models)
    want = [ref.step(u, y).mean, ref.step(12.0, y).mean, ref.step(12.5, y).mean]
    est = SoftRobotEstimator("gpr-ekf", models=models)
    got = [est.step(torch.tensor([u], dtype=torch.float64), torch.tensor([y], dtype=torch.float64)).mean,
           est.step(Fraction(12), np.array([y])).mean, est.step(Decimal("12.5"), y).mean]
    assert got == want


def test_collections_of_any_kind_are_collections(models, rec):
    sig = {"a": (np.linspace(0, 20, 30), 0.0)}
    ref = S.evaluate(models, sig, ("polyfit", "gpr-ekf"), seeds=[0, 1])["results"]
    for methods, seeds in ((np.array(["polyfit", "gpr-ekf"]), np.arange(2)), ({"polyfit": 1, "gpr-ekf": 2}.keys(), (0, 1)),
                           (("polyfit", "gpr-ekf"), torch.arange(2))):
        got = S.evaluate(models, sig, methods, seeds=seeds)["results"]
        for m in ("polyfit", "gpr-ekf"):
            assert [r.nrmse_pct for r in got[m]["a"]] == [r.nrmse_pct for r in ref[m]["a"]]
    grid = S.CalibrationConfig(walks_kpa=np.linspace(0, 0.1, 3))
    assert grid.walks_kpa == S.CalibrationConfig(walks_kpa=(0.0, 0.05, 0.1)).walks_kpa
    x = rec.camera_deg
    (xa, ia), (xb, ib) = S.denoise_labels(x, widths=np.array([1.0, 2.0])), S.denoise_labels(x, widths=(1.0, 2.0))
    np.testing.assert_array_equal(xa, xb)
    assert ia == ib
    u = np.linspace(0, 20, 30)
    np.testing.assert_array_equal(S.validate_nominal_pressure(u, 0.0, np.array([0.0, 75.0])),
                                  S.validate_nominal_pressure(u, 0.0, (0.0, 75.0)))


def test_configs_take_numpy_flags_integral_counts_and_no_time_cap():
    assert S.BenchmarkConfig(figures=np.True_).figures is True
    cfg = S.TrainConfig(num_inducing=100.0, cvae_max_seconds=math.inf, rnn_max_seconds=math.inf)
    assert cfg.num_inducing == 100 and isinstance(cfg.num_inducing, int)
    assert cfg.cvae_max_seconds == cfg.rnn_max_seconds == math.inf
    with pytest.raises(ConfigError, match="seconds > 0"):
        S.TrainConfig(cvae_max_seconds=0.0)


def test_fractions_and_row_counts_take_zero_d_and_integral_forms(tmp_path):
    r = PN.run(np.linspace(0, 30, 1500), 0.0, seed=1)
    record = SD.Record(r.pressure_kpa, r.sensor_v, r.camera_deg, 0.04)
    a = SD.split_record(record, 0.2)
    b = SD.split_record(record, torch.tensor(0.2, dtype=torch.float64))
    np.testing.assert_array_equal(a.valid.pressure_kpa, b.valid.pressure_kpa)
    path = tmp_path / "log.csv"
    SD.write_log(path, record)
    np.testing.assert_array_equal(SD.read_log(path, rate_hz=25.0, min_rows=5.0).pressure_kpa,
                                  SD.read_log(path, rate_hz=25.0, min_rows=5).pressure_kpa)


def test_run_methods_refuses_pressures_outside_the_trained_range_as_the_other_entry_points(models, rec):
    lo, hi = models.pressure_range_kpa
    u = np.array(rec.pressure_kpa, dtype=float)
    ok = S.run_methods(models, u, rec.sensor_v, ("polyfit",))["polyfit"].mean
    np.testing.assert_array_equal(ok, S.make_estimator("polyfit", models).run(u, rec.sensor_v).mean)
    for bad, phrase in ((hi + 1.0, "above the trained range"), (lo - 1.0, "below the trained range")):
        v = u.copy()
        v[7] = bad
        with pytest.raises(OutOfDomainError, match=rf"pressure_kpa\[7\] = .*{phrase}"):
            S.run_methods(models, v, rec.sensor_v, ("polyfit",))
