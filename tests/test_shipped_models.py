"""The default models shipped in the package load and perform as recorded when they were trained."""

import math

import numpy as np
import pytest
import torch

from bayesense.experiments import viscosity as V


@pytest.mark.skipif(not V.packaged_model_path().exists(), reason="no shipped viscosity model")
def test_shipped_viscosity_model_loads_and_predicts_fresh_rig_data_as_recorded():
    gp = V.load_sensor_model(V.packaged_model_path())
    meta = gp.meta
    assert meta["experiment"] == "viscosity"
    assert gp.params.num_support == 297 and gp.input_dim == 3 and gp.output_dim == 11
    assert meta["kind"] in ("fitc", "vfe") and meta["kind"] == gp.kind
    # the kept kind is the one with the lower held-out NLL, as train_sensor_model promises
    val = meta["validation"]
    assert gp.kind == min(val, key=lambda k: val[k]["nll"])
    # fresh recordings (new grasps, a seed not used in training) score like the recorded held-out split:
    # the mean per-point NLL agrees within 4 standard errors of that mean
    from bayesense.sim.bottle_data import collect_training_data

    d = collect_training_data(n_points=1014, seed=424242)  # one full 13x13 grid + as many random actions per liquid, as in training
    pick = np.arange(1014)
    X = torch.as_tensor(np.column_stack([d.theta, d.actions])[pick], dtype=torch.float64)
    Y = V.model_observation(gp, d.features[pick], d.actions[pick])
    m, v = gp.predict(X)
    nll = (0.5 * (torch.log(2 * math.pi * v) + (Y - m).pow(2) / v)).mean(-1)  # per point, mean over outputs
    se = float(nll.std()) / math.sqrt(nll.numel())
    assert abs(float(nll.mean()) - val[gp.kind]["nll"]) <= 4 * se


@pytest.mark.skipif(not V.packaged_model_path().exists(), reason="no shipped viscosity model")
def test_shipped_viscosity_model_is_the_default():
    assert V.default_model_path() == V.packaged_model_path()


@pytest.mark.skipif(not V.packaged_model_path().exists(), reason="no shipped viscosity model")
@pytest.mark.parametrize(("cst", "seed"), [(1.0, 61), (30.0, 62), (120.0, 63), (1200.0, 64), (8.0, 65), (400.0, 66)])
def test_shipped_model_estimates_a_bottle_within_its_interval(cst, seed):
    """End to end on the simulated rig (trained and unseen viscosities): 20 active steps leave the
    truth within 3 posterior s.d. (a calibrated posterior misses that by chance in 0.3 % of runs;
    the viscous end's known bias, ≈ −0.3 at s.d. ≈ 0.26, is inside it) and the interval narrower
    than the prior's by a factor of ≥ 3 (s.d. 1 → ≤ 0.33; the benchmark's runs end at 0.25–0.28)."""
    gp = V.load_sensor_model()
    r = V.run_estimation(gp, cst, "active", 20, seed=seed, time_cap_s=math.inf)
    sd = math.sqrt(r.final.variance)
    assert abs(r.final.mean - math.log10(cst)) <= 3 * sd
    assert sd <= 1 / 3
