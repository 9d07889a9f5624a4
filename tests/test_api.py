"""Tests of bayesense.api: the streaming estimators for a control loop.

Reference answers: ``ViscosityEstimator.update`` equals paper Eqs. 6-7 by hand (the helper of
test_experiments_viscosity, same tolerance derivation), and a stream of updates equals
:func:`bayesense.experiments.viscosity.estimate_from_file` over the same rows; the first action
is the normalization action (0.5 Hz, 0 deg); bad input raises the typed errors.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bayesense.api import Estimate, ViscosityEstimator
from bayesense.errors import ConfigError, ModelFileError, NonFiniteError, OutOfDomainError, ShapeError
from bayesense.experiments import viscosity as V
from test_experiments_viscosity import foreign_gp, hand_update, update_tol, viscosity_gp


@pytest.fixture(scope="module")
def gp():
    return viscosity_gp()


def _y(seed=0):
    y = np.random.default_rng(seed).uniform(0.0, 0.2, 11)
    return y / y.sum()  # band powers: they sum to 1


@pytest.mark.parametrize("strategy", ["active", "random", "grid", "frequency"])
def test_first_action_is_the_normalization_action(gp, strategy):
    est = ViscosityEstimator(model=gp, strategy=strategy)
    assert est.next_action() == (0.5, 0.0)


def test_update_equals_eqs_6_7(gp):
    est = ViscosityEstimator(model=gp, prior=(1.2, 0.9), time_cap_s=math.inf)
    m, v = 1.2, 0.9
    for k in range(3):
        a = est.next_action()
        V.BOX.validate(a, tol=0.0)
        y = _y(k)
        e = est.update(a, y)
        m_ref, v_ref, _, S, _ = hand_update(gp, m, v, a, y)
        tol = update_tol(S, m, v) * (k + 1)
        assert isinstance(e, Estimate) and e.step == k + 1
        assert e.mean == pytest.approx(m_ref, abs=tol) and e.variance == pytest.approx(v_ref, abs=tol)
        assert e.update_ms >= 0 and e.select_ms >= 0
        assert e.prepare_ms == 0.0  # no noise model: nothing to prepare, the update did all of it
        assert e.sd == math.sqrt(e.variance)
        lo, hi = e.interval95()
        assert (lo + hi) / 2 == pytest.approx(e.mean, abs=1e-15) and hi - lo == pytest.approx(2 * 1.959964 * e.sd)
        assert e.variance <= v * (1 + 8 * np.finfo(float).eps)  # Eq. 7
        m, v = e.mean, e.variance
    assert est.step_count == 3


@pytest.mark.filterwarnings("ignore::bayesense.errors.ExtrapolationWarning")  # random band powers: like no liquid
def test_next_action_prepares_the_update_it_is_used_by():
    """With the shipped model (noise model: the prepared path exists), the estimator's updates equal
    a RunBelief's plain updates on the same (action, observation) pairs, whether the user reports
    the proposed action (prepared: ``prepare_ms`` > 0) or another one (not: ``prepare_ms`` == 0)."""
    from bayesense.experiments.viscosity_noise import RunBelief

    gp = V.load_sensor_model()
    est = ViscosityEstimator(model=gp, time_cap_s=math.inf)
    ref = RunBelief(gp, (1.5, 1.0))
    for k in range(4):
        a = est.next_action()
        if k == 2:
            a = (0.77, -3.0)  # the robot did something else
        y = _y(k)
        e = est.update(a, y)
        x = torch.tensor(a, dtype=torch.float64)
        ref.update(x, V.model_observation(gp, y, x.numpy()))
        assert (e.mean, e.variance) == (float(ref.theta.mean[0]), float(ref.theta.cov[0, 0]))
        assert est._run.used_prepared == (k != 2)
        assert (e.prepare_ms > 0) == (k != 2)


def test_stream_equals_estimate_from_file(gp, tmp_path):
    from bayesense.tables import write_csv

    actions = np.array([[0.5, 0.0], [0.9, 12.0], [0.35, -20.0]])
    ys = np.stack([_y(s) for s in range(3)])
    cols = {"frequency_hz": actions[:, 0], "angle_deg": actions[:, 1]} | {f"y{k}": ys[:, k] for k in range(11)}
    ref = V.estimate_from_file(gp, write_csv(tmp_path / "o.csv", cols), prior=(1.5, 1.0))
    est = ViscosityEstimator(model=gp, strategy="random")
    for a, y, r in zip(actions, ys, ref.steps, strict=True):
        e = est.update(a, y)  # torch and numpy inputs alike
        assert (e.mean, e.variance) == (r.mean, r.variance)
    est2 = ViscosityEstimator(model=gp, strategy="random")
    e = est2.update(torch.tensor(actions[0]), torch.tensor(ys[0]))
    assert (e.mean, e.variance) == (ref.steps[0].mean, ref.steps[0].variance)


def test_model_from_a_path(gp, tmp_path):
    V.save_sensor_model(gp, tmp_path / "m")
    est = ViscosityEstimator(model=tmp_path / "m", strategy="grid")
    a = est.next_action()
    e = est.update(a, _y())
    ref = ViscosityEstimator(model=gp, strategy="grid").update(a, _y())
    assert (e.mean, e.variance) == (ref.mean, ref.variance)


def test_bad_updates(gp):
    est = ViscosityEstimator(model=gp, strategy="random")
    with pytest.raises(OutOfDomainError, match="frequency"):
        est.update((1.5, 0.0), _y())
    with pytest.raises(OutOfDomainError, match="angle"):
        est.update((0.5, -40.0), _y())
    with pytest.raises(NonFiniteError):
        est.update((0.5, 0.0), np.full(11, np.nan))
    with pytest.raises(NonFiniteError):
        est.update((float("nan"), 0.0), _y())
    with pytest.raises(ShapeError, match="11"):
        est.update((0.5, 0.0), _y()[:10])
    with pytest.raises(ShapeError):
        est.update((0.5, 0.0, 1.0), _y())
    with pytest.raises(ShapeError):
        est.update("fast", _y())
    # nothing above changed the belief
    assert est.step_count == 0
    assert float(est.belief.mean[0]) == 1.5 and float(est.belief.cov[0, 0]) == 1.0


@pytest.mark.parametrize(("kw", "error"), [({"strategy": "bogus"}, ConfigError), ({"prior": (1.5, 0.0)}, ConfigError),
                                           ({"prior": (float("nan"), 1.0)}, ConfigError), ({"steps": 0}, ConfigError)])
def test_bad_options(gp, kw, error):
    with pytest.raises(error):
        ViscosityEstimator(model=gp, **kw)


def test_bad_options_are_refused_before_the_default_model(monkeypatch, tmp_path):
    monkeypatch.setenv("BAYESENSE_CACHE", str(tmp_path))

    def no_training(*a, **k):
        raise AssertionError("the default model must not be trained for a bad option")

    monkeypatch.setattr(V, "train_sensor_model", no_training)
    with pytest.raises(ConfigError):
        ViscosityEstimator(strategy="bogus")
    with pytest.raises(ModelFileError):
        ViscosityEstimator(model=tmp_path / "missing")


def test_model_of_another_experiment_is_refused():
    with pytest.raises(ModelFileError, match="softrobot"):
        ViscosityEstimator(model=foreign_gp("softrobot"))


def test_soft_robot_estimator_with_default_models():
    from bayesense.experiments import softrobot as S

    if not (S.default_model_dir() / S.MANIFEST).exists():
        pytest.skip("no default soft-robot models (shipped or cached); training them is not a unit test")
    from bayesense.api import SoftRobotEstimator

    est = SoftRobotEstimator()
    e = est.step(10.0, 0.025)
    assert e.step == 1 and math.isfinite(e.mean)
    with pytest.raises(NonFiniteError):
        est.step(float("nan"), 0.025)
    with pytest.raises(OutOfDomainError):
        est.step(500.0, 0.025)
    with pytest.raises(OutOfDomainError, match="sensor models accept"):
        est.step(10.0, 0.25)  # ten times the divider's voltage: another sensor or wiring
