"""Tests of bayesense.experiments.viscosity: the sequential estimator, file input and the benchmark.

Reference answers (STYLE.md, habit 7):

* the belief update of a step equals paper Eqs. 6-7 written out by hand with ``gp.moments`` on the
  input N([mu, x], blockdiag(Sigma, 0)) and a dense solve: mu + C S^-1 (y - m), Sigma - C S^-1 C^T;
  a whole run equals that update applied by hand to the recordings of an identically seeded rig;
* Eq. 7 subtracts a PSD term, so the variance never increases;
* ``estimate_from_file`` equals the same hand updates over the logged rows;
* the benchmark JSON is checked against its own definitions (``steps_to_match``, MSE / variance
  per step, the landscape maximum recomputed from :func:`landscape`).

Round-off tolerances: the filter factors S by Cholesky, the reference uses an LU solve; both are
backward stable, so they differ by at most ~ c * E * eps * cond(S) relative to the size of the
terms (Higham, Ch. 9/10); ``update_tol`` uses c = 10.

The small sensor model used by every viscosity test file is built once per session by
:func:`viscosity_gp` (600 simulated recordings, FITC with 40 pseudo-inputs, a few seconds).
"""

from __future__ import annotations

import functools
import json
import math

import numpy as np
import pytest
import torch

from bayesense.active import make_strategy
from bayesense.active.optimize import optimize_action, scoring_grid_for
from bayesense.errors import ConfigError, DataFileError, ModelFileError, NonFiniteError, OutOfDomainError
from bayesense.experiments import viscosity as V
from bayesense.gaussian import Gaussian
from bayesense.models import GP

F64 = torch.float64
EPS = torch.finfo(F64).eps
KEYS = ("step", "frequency_hz", "angle_deg", "mean", "variance", "select_ms")


# ------------------------------------------------------------------------------------------------
# the shared small sensor model (imported by the other viscosity test files)
# ------------------------------------------------------------------------------------------------
@functools.lru_cache(maxsize=1)
def viscosity_gp() -> GP:
    """A small viscosity sensor model, as ``train_sensor_model`` builds it but at test size.

    Treat as read-only: it is shared by every test of the session.
    """
    from bayesense.models import fit_gp
    from bayesense.sim.bottle_data import collect_training_data

    d = collect_training_data(n_points=600, seed=1)
    X = np.column_stack([d.theta, d.actions])
    meta = {"experiment": V.EXPERIMENT, "kind": "fitc", "inputs": ["log10_cst", "frequency_hz", "angle_deg"],
            "box_lower": list(V.BOX.lower), "box_upper": list(V.BOX.upper),
            "first_action": list(V.FIRST_ACTION), "seed": 0}
    return fit_gp(X, d.features, kind="fitc", num_inducing=40, mean="constant", seed=0, meta=meta)


def foreign_gp(experiment: str = "softrobot") -> GP:
    """The shared model's parameters under another experiment's name."""
    gp = viscosity_gp()
    return GP(gp.params, gp.hyper, meta={**gp.meta, "experiment": experiment})


@pytest.fixture(scope="module")
def gp():
    return viscosity_gp()


def hand_update(gp: GP, mean: float, var: float, x, y):
    """Paper Eqs. 6-7 by hand: returns (mean', var', m, S, C) with a dense LU solve."""
    x = torch.as_tensor(x, dtype=F64)
    y = torch.as_tensor(y, dtype=F64)
    z = torch.cat([torch.tensor([mean], dtype=F64), x])
    cov = torch.zeros(3, 3, dtype=F64)
    cov[0, 0] = var
    mo = gp.moments(z, cov)
    C = mo.cross_cov[:1]  # (1, E) Cov[theta, y]
    K = torch.linalg.solve(mo.cov, C.T).T  # (1, E) C S^-1
    return (float(mean + K @ (y - mo.mean)), float(var - K @ C.T), mo.mean, mo.cov, C)


def update_tol(S: torch.Tensor, *terms: float) -> float:
    """10 * E * eps * cond(S) times the size of the terms being compared."""
    E = S.shape[-1]
    return 10.0 * E * EPS * float(torch.linalg.cond(S)) * max(1.0, *(abs(t) for t in terms))


def record_run(gp, cst, actions, seed):
    """The features an identically seeded rig records for ``actions`` (the run's own code path);
    ``cst`` a viscosity or a :class:`~bayesense.sim.bottle.Liquid`."""
    from bayesense.features.tactile import features_from_texels
    from bayesense.sim.bottle import BottleRig, BottleSession

    rig = BottleRig()
    session = BottleSession(rig, cst, np.random.default_rng(seed))
    ys = []
    for f, a in actions:
        rec = session.shake(float(f), float(a))
        ys.append(np.asarray(features_from_texels(rec.texels, rig.config.frame_rate_hz), dtype=float))
    return ys


# ------------------------------------------------------------------------------------------------
# the belief update (paper Eqs. 6-7)
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("mean", "var", "x"), [(1.5, 1.0, (0.5, 0.0)), (0.3, 0.2, (0.83, -12.5)),
                                                (2.8, 0.05, (1.1, 25.0))])
def test_update_belief_equals_eqs_6_7(gp, mean, var, x):
    g = torch.Generator().manual_seed(int(10 * mean))
    mo = gp.moments(torch.tensor([mean, *x], dtype=F64), torch.diag(torch.tensor([var, 0.0, 0.0], dtype=F64)))
    # an observation near the predicted one, drawn from the predictive distribution
    y = mo.mean + torch.linalg.cholesky(mo.cov) @ torch.randn(gp.output_dim, generator=g, dtype=F64)
    upd = V.update_belief(V.observation_model(gp), Gaussian(torch.tensor([mean], dtype=F64),
                                                            torch.tensor([[var]], dtype=F64)),
                          torch.tensor(x, dtype=F64), y)
    m_ref, v_ref, _, S, _ = hand_update(gp, mean, var, x, y)
    tol = update_tol(S, mean, var)
    assert float(upd.filtered.mean[0]) == pytest.approx(m_ref, abs=tol)
    assert float(upd.filtered.cov[0, 0]) == pytest.approx(v_ref, abs=tol)
    assert 0.0 < v_ref <= var  # Eq. 7 removes a PSD term


def test_run_equals_hand_updates_on_the_same_recordings(gp):
    """A frequency run (deterministic actions) redone by hand on an identically seeded rig."""
    steps, cst, seed = 5, 30.0, 11
    run = V.run_estimation(gp, cst, "frequency", steps, seed)
    actions = [(s.frequency_hz, s.angle_deg) for s in run.steps]
    assert actions[0] == V.FIRST_ACTION
    ys = record_run(gp, cst, actions, seed)
    m, v = V.PRIOR
    for rec, x, y in zip(run.steps, actions, ys, strict=True):
        m_new, v_new, _, S, _ = hand_update(gp, m, v, x, y)
        tol = update_tol(S, m, v) * rec.step  # errors of earlier steps carry over, at most additively
        assert rec.mean == pytest.approx(m_new, abs=tol)
        assert rec.variance == pytest.approx(v_new, abs=tol)
        m, v = rec.mean, rec.variance


@pytest.mark.parametrize("strategy", ["random", "grid", "frequency"])
def test_planned_runs_record_what_step_by_step_shakes_record(gp, strategy):
    """A strategy that ignores the belief has its recordings simulated together; they are bitwise
    those of one shake per step on an identically seeded rig."""
    run = V.run_estimation(gp, 120.0, strategy, 6, 4)
    actions = [(s.frequency_hz, s.angle_deg) for s in run.steps]
    assert len(set(actions)) > 1
    for rec, x, y in zip(run.steps, actions, record_run(gp, 120.0, actions, 4), strict=True):
        assert np.array_equal(rec.observation, V.model_observation(gp, y, x).numpy())


def test_run_records_and_json(gp):
    seen = []
    run = V.run_estimation(gp, 30.0, "active", 3, seed=0, on_step=seen.append, time_cap_s=math.inf)
    assert [s.step for s in run.steps] == [1, 2, 3]
    assert seen == run.steps
    js = run.to_json()
    json.dumps(js)  # plain JSON types only
    assert js["true_log10_cst"] == pytest.approx(math.log10(30.0), rel=1e-15)
    assert js["strategy"] == "active"
    assert js["prior"] == {"mean": V.PRIOR[0], "variance": V.PRIOR[1]}
    for row, rec in zip(js["steps"], run.steps, strict=True):
        assert set(KEYS) <= set(row)
        assert all(isinstance(row[k], int | float) for k in KEYS)
        assert row["mean"] == rec.mean and row["variance"] == rec.variance
    s1 = js["steps"][0]
    assert (s1["frequency_hz"], s1["angle_deg"]) == V.FIRST_ACTION
    for row in js["steps"]:
        V.BOX.validate([row["frequency_hz"], row["angle_deg"]], tol=0.0)
        assert row["select_ms"] >= 0.0


@pytest.mark.parametrize("strategy", ["active", "random", "grid", "frequency"])
def test_variance_never_increases(gp, strategy):
    run = V.run_estimation(gp, 120.0, strategy, 4, seed=3, time_cap_s=math.inf)
    var = [V.PRIOR[1]] + [s.variance for s in run.steps]
    # Eq. 7: Sigma - C S^-1 C^T <= Sigma exactly; in floating point up to a few ulps of Sigma
    assert all(b <= a * (1 + 8 * EPS) for a, b in zip(var, var[1:], strict=False))
    assert all(v > 0 for v in var)


def test_run_is_reproducible(gp):
    a = V.run_estimation(gp, 30.0, "random", 3, seed=5)
    b = V.run_estimation(gp, 30.0, "random", 3, seed=5)
    assert [(s.frequency_hz, s.angle_deg, s.mean, s.variance) for s in a.steps] == \
           [(s.frequency_hz, s.angle_deg, s.mean, s.variance) for s in b.steps]


@pytest.mark.parametrize(("kw", "error"), [
    ({"viscosity_cst": 0.0}, OutOfDomainError),
    ({"viscosity_cst": -3.0}, OutOfDomainError),
    ({"viscosity_cst": float("nan")}, OutOfDomainError),
    ({"viscosity_cst": float("inf")}, OutOfDomainError),
    ({"viscosity_cst": "thick"}, OutOfDomainError),
    ({"steps": 0}, ConfigError),
    ({"steps": -2}, ConfigError),
    ({"steps": 2.5}, ConfigError),
    ({"steps": float("nan")}, ConfigError),
    ({"steps": float("inf")}, ConfigError),
    ({"strategy": "bogus"}, ConfigError),
    ({"prior": (1.5, 0.0)}, ConfigError),
    ({"prior": (float("nan"), 1.0)}, ConfigError),
    ({"prior": ("a", 1.0)}, ConfigError),
])
def test_run_bad_input(gp, kw, error):
    args = {"viscosity_cst": 30.0, "strategy": "random", "steps": 2, **kw}
    with pytest.raises(error):
        V.run_estimation(gp, **args)


def test_run_with_a_given_density(gp):
    """``density_kg_m3`` sets the bottle's liquid: the built-in 30 cSt mix's own density gives the
    default run exactly; another density moves the slosh mode and so the observations."""
    from bayesense.sim.bottle import MIX_30, Liquid

    key = lambda r: [(s.frequency_hz, s.angle_deg, s.mean, s.variance) for s in r.steps]  # noqa: E731
    base = V.run_estimation(gp, 30.0, "random", 3, seed=5)
    same = V.run_estimation(gp, 30.0, "random", 3, seed=5, density_kg_m3=MIX_30.density_kg_m3)
    assert key(same) == key(base) and same.true_log10_cst == base.true_log10_cst
    light = V.run_estimation(gp, 30.0, "random", 3, seed=5, density_kg_m3=900.0)
    actions = [(s.frequency_hz, s.angle_deg) for s in light.steps]
    assert actions == [(s.frequency_hz, s.angle_deg) for s in base.steps]  # same random actions
    assert [s.mean for s in light.steps] != [s.mean for s in base.steps]
    # the recordings are bitwise those of a rig shaking a 30 cSt liquid of 900 kg/m³, not of the mix
    ys = record_run(gp, Liquid("30 cSt, 900 kg/m³", 30.0, 900.0), actions, 5)
    for rec, x, y in zip(light.steps, actions, ys, strict=True):
        assert np.array_equal(rec.observation, V.model_observation(gp, y, x).numpy())
    for rec, x, y in zip(base.steps, actions, record_run(gp, MIX_30, actions, 5), strict=True):
        assert np.array_equal(rec.observation, V.model_observation(gp, y, x).numpy())


@pytest.mark.parametrize("rho", [float("nan"), -1.0, 0.0, "heavy", 50.0])
def test_run_refuses_a_bad_density_before_shaking(gp, rho):
    seen = []
    with pytest.raises(OutOfDomainError, match="density|fills"):
        V.run_estimation(gp, 30.0, "random", 2, seed=1, density_kg_m3=rho, on_step=seen.append)
    assert seen == []


def test_run_refuses_a_model_of_another_experiment():
    with pytest.raises(ModelFileError, match="softrobot"):
        V.run_estimation(foreign_gp(), 30.0, "random", 2)


def test_check_run_options_happens_before_any_model():
    assert V.check_run_options(30, "grid", 4, (1.0, 0.5)) == (30.0, 4, (1.0, 0.5))
    with pytest.raises(OutOfDomainError):
        V.check_run_options(0.0, "grid", 4)
    with pytest.raises(ConfigError):
        V.check_run_options(30.0, "bogus", 4)


# ------------------------------------------------------------------------------------------------
# logged observations
# ------------------------------------------------------------------------------------------------
def _logged_rows(gp, n=4, seed=2):
    actions = [V.FIRST_ACTION, (0.9, 12.0), (0.35, -20.0), (0.7, 3.0)][:n]
    ys = record_run(gp, 120.0, actions, seed)
    return np.array(actions, dtype=float), np.array(ys)


def _write_obs_csv(path, actions, ys):
    from bayesense.tables import write_csv

    cols = {"frequency_hz": actions[:, 0], "angle_deg": actions[:, 1]}
    cols.update({f"y{k}": ys[:, k] for k in range(ys.shape[1])})
    return write_csv(path, cols)


def test_estimate_from_file_equals_hand_updates(gp, tmp_path):
    actions, ys = _logged_rows(gp)
    path = _write_obs_csv(tmp_path / "obs.csv", actions, ys)
    seen = []
    res = V.estimate_from_file(gp, path, prior=(1.0, 0.8), on_step=seen.append)
    assert res.true_log10_cst is None and len(res.steps) == len(actions) == len(seen)
    m, v = 1.0, 0.8
    for rec, x, y in zip(res.steps, actions, ys, strict=True):
        m_new, v_new, _, S, _ = hand_update(gp, m, v, x, y)
        tol = update_tol(S, m, v) * rec.step
        assert (rec.frequency_hz, rec.angle_deg) == tuple(x)
        assert rec.mean == pytest.approx(m_new, abs=tol)
        assert rec.variance == pytest.approx(v_new, abs=tol)
        m, v = rec.mean, rec.variance
    json.dumps(res.to_json())


def test_estimate_from_file_bad_input(gp, tmp_path):
    actions, ys = _logged_rows(gp, n=2)
    bad = actions.copy()
    bad[1, 0] = 1.5  # above the trained 1.1 Hz
    with pytest.raises(OutOfDomainError, match="frequency"):
        V.estimate_from_file(gp, _write_obs_csv(tmp_path / "out.csv", bad, ys))
    ok = _write_obs_csv(tmp_path / "ok.csv", actions, ys)
    with pytest.raises(ModelFileError):
        V.estimate_from_file(foreign_gp(), ok)
    with pytest.raises(ConfigError):
        V.estimate_from_file(gp, ok, prior=(0.0, -1.0))
    short = tmp_path / "short.csv"
    short.write_text("frequency_hz,angle_deg,y0\n0.5,0,0.1\n")
    with pytest.raises(DataFileError, match="y1"):
        V.estimate_from_file(gp, short)


# ------------------------------------------------------------------------------------------------
# model files, box, landscape
# ------------------------------------------------------------------------------------------------
def test_save_load_round_trip_and_refusals(gp, tmp_path):
    path = V.save_sensor_model(gp, tmp_path / "m")
    assert path == tmp_path / "m" / "model.safetensors" and path.exists()
    back = V.load_sensor_model(tmp_path / "m")
    Z = torch.tensor([[1.0, 0.6, 5.0], [0.0, 1.1, -25.0]], dtype=F64)
    for a, b in zip(gp.predict(Z), back.predict(Z), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert V.model_box(back) == V.model_box(gp)
    with pytest.raises(ModelFileError):
        V.load_sensor_model(tmp_path / "missing")
    V.save_sensor_model(foreign_gp(), tmp_path / "soft")
    with pytest.raises(ModelFileError, match="softrobot"):
        V.load_sensor_model(tmp_path / "soft")


def test_inducing_grid_and_model_box(gp):
    Z = V.inducing_grid()
    assert Z.shape == (297, 3)
    assert sorted(set(np.round(Z[:, 0], 12))) == sorted(np.round(V.TRAIN_THETA, 12))
    assert Z[:, 1].min() == V.BOX.lower[0] and Z[:, 1].max() == V.BOX.upper[0]
    assert Z[:, 2].min() == V.BOX.lower[1] and Z[:, 2].max() == V.BOX.upper[1]
    assert len({tuple(r) for r in np.round(Z, 12)}) == 297
    box = V.model_box(gp)
    assert (box.lower, box.upper) == (V.BOX.lower, V.BOX.upper)


def test_landscape_equals_pointwise_objective(gp):
    from bayesense.active import InformationObjective

    F, A, MI = V.landscape(gp, 0.3, 0.2, n=9, chunk=7)  # chunks that do not divide the grid
    obj = InformationObjective(gp, [0.3], [[0.2]])
    assert F.shape == A.shape == MI.shape == (9, 9)
    with torch.no_grad():
        for i in (0, 4, 8):
            for j in (0, 3, 8):
                ref = float(obj(torch.tensor([[F[i, j], A[i, j]]], dtype=F64))[0])
                assert MI[i, j] == pytest.approx(ref, rel=64 * EPS * gp.params.num_support)
    assert np.all(MI >= 0)


# ------------------------------------------------------------------------------------------------
# the benchmark (small)
# ------------------------------------------------------------------------------------------------
def test_benchmark_small(gp, tmp_path):
    cfg = V.BenchmarkConfig(steps=3, trials={"active": 1, "random": 1, "frequency": 1, "grid": 1},
                            liquids={"water": 1.0, "mix": 30.0}, landscape_grid=21, optimality_beliefs=1,
                            botorch=False, time_cap_s=math.inf)  # no cap: the searches do not depend on the clock
    ticks = []
    res = V.run_benchmark(gp, cfg, seed=0, out_dir=tmp_path, progress=ticks.append)
    assert sum(ticks) == cfg.total_work()
    on_disk = json.loads((tmp_path / "viscosity.json").read_text())
    assert on_disk["steps_to_match"] == res["steps_to_match"]
    S = on_disk["strategies"]
    assert set(S) == set(cfg.trials)
    for name, r in S.items():
        for k in ("mse_final", "mse_per_step", "variance_per_step", "coverage_95", "select_ms_median", "trials"):
            assert k in r, (name, k)
        assert r["trials"] == cfg.trials[name] * len(cfg.liquids)
        assert len(r["mse_per_step"]) == len(r["variance_per_step"]) == cfg.steps
        assert r["mse_final"] == r["mse_per_step"][-1]
        assert 0.0 <= r["coverage_95"] <= 1.0
        v = r["variance_per_step"]  # a mean of non-increasing sequences is non-increasing
        assert all(b <= a * (1 + 8 * EPS) for a, b in zip(v, v[1:], strict=False))
        # the MSE of the final step equals the per-liquid MSEs weighted by their trials (equal here)
        assert r["mse_final"] == pytest.approx(np.mean([p["mse_final"] for p in r["per_liquid"].values()]),
                                               rel=1e-12)
    # steps_to_match: first 1-based step at which active's mean variance is <= the best final
    # variance of the other strategies (None if never)
    target = min(S[s]["variance_per_step"][-1] for s in S if s != "active")
    hits = [i + 1 for i, v in enumerate(S["active"]["variance_per_step"]) if v <= target]
    assert on_disk["steps_to_match"] == (hits[0] if hits else None)
    # the landscapes, recomputed
    for name, (m, v) in {"broad": (1.5, 0.7), "narrow": (0.3, 0.2)}.items():
        L = on_disk["landscape"][name]
        F, A, MI = V.landscape(gp, m, v, cfg.landscape_grid)
        assert L["max_mi"] == pytest.approx(float(MI.max()), rel=1e-12)
        assert L["median_mi"] == pytest.approx(float(np.median(MI)), rel=1e-12)
        i = np.unravel_index(np.argmax(MI), MI.shape)
        assert L["argmax"] == pytest.approx([float(F[i]), float(A[i])], rel=1e-12)
        assert L["max_mi"] >= L["median_mi"] > 0
        Lm = on_disk["landscape_model"][name]
        _, _, MIm = V.landscape(gp, m, v, cfg.landscape_grid, noise_model=True)
        assert Lm["max_mi"] == pytest.approx(float(MIm.max()), rel=1e-12)
        assert Lm["median_mi"] == pytest.approx(float(np.median(MIm)), rel=1e-12)
    # the landscape sweep: every belief of the configured grid, both objectives, recomputed at two
    sw = on_disk["landscape_sweep"]
    assert sw["grid"] == min(cfg.sweep_grid, cfg.landscape_grid) == 21
    for key, nm in (("gp", False), ("model", True)):
        rows = sw[key]
        assert [(r["mean"], r["variance"]) for r in rows] == [(m, v) for v in cfg.sweep_variances
                                                               for m in cfg.sweep_means]
        for m, v in ((1.5, 0.7), (3.0, 0.04)):
            r = next(r for r in rows if r["mean"] == m and r["variance"] == v)
            F, A, MI = V.landscape(gp, m, v, sw["grid"], noise_model=nm)
            i = np.unravel_index(np.argmax(MI), MI.shape)
            assert r["argmax"] == pytest.approx([float(F[i]), float(A[i])], rel=1e-12)
            assert r["max_mi"] == pytest.approx(float(MI.max()), rel=1e-12)
            assert r["median_mi"] == pytest.approx(float(np.median(MI)), rel=1e-12)
    # the active optimizer against the 201x201 grid of the loop's own objective (the benchmark's
    # check, spec target 99 %), on the prior states and on replayed states of the active runs
    rows = on_disk["speed"]["optimizer_vs_grid"]
    sp = on_disk["speed"]
    idle = sp["after_idle"]
    assert idle["steps"] == 2 * cfg.steps
    assert on_disk["speed"]["ours_ratio_min"] >= 0.99
    assert [r["steps_replayed"] for r in rows[:2]] == [0, 0] and all(r["steps_replayed"] > 0 for r in rows[2:])
    assert len(rows) == 2 + cfg.optimality_beliefs
    figs = on_disk["figures"]
    from bayesense.plots import VISCOSITY_FIGURES  # the names the CLI's --out check protects

    assert set(figs) == set(VISCOSITY_FIGURES)
    for f in figs.values():
        data = (tmp_path / f).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000
    assert not list(tmp_path.glob(".tmp-*"))
    V.format_benchmark(res)  # renders


def test_sweep_segments_cut_where_the_argmax_frequency_jumps():
    rows = [{"mean": m, "variance": v, "argmax": [f, a]}
            for v, pts in ((0.2, [(0.0, 0.93, 2.0), (0.5, 0.95, 5.0), (1.0, 0.97, 3.0), (1.5, 1.10, 22.0),
                                  (2.0, 1.09, 23.0), (2.5, 0.40, -25.0)]),
                           (0.7, [(0.0, 0.50, 0.0)]))
            for m, f, a in pts]
    # unsorted input; the tolerance is taken from each segment's first row (0.97 is within 0.05 of 0.93)
    segs = V.sweep_segments(rows[::-1], 0.2)
    assert segs == [{"means": (0.0, 1.0), "f": (0.93, 0.97), "phi": (2.0, 5.0)},
                    {"means": (1.5, 2.0), "f": (1.09, 1.10), "phi": (22.0, 23.0)},
                    {"means": (2.5, 2.5), "f": (0.40, 0.40), "phi": (-25.0, -25.0)}]
    assert V.sweep_segments(rows, 0.7) == [{"means": (0.0, 0.0), "f": (0.5, 0.5), "phi": (0.0, 0.0)}]
    assert V.sweep_segments(rows, 0.04) == []
    assert len(V.sweep_segments(rows, 0.2, tol_hz=0.015)) == 5  # 0.93 | 0.95 | 0.97 | 1.10, 1.09 | 0.40
    assert V.format_span((-1e-9, 5.8), "+.1f") == "+0.0..+5.8"  # no "-0.0"
    assert V.format_span((1.1, 1.1), ".3f") == "1.100" and V.format_span((0, 2.5), "g", " … ") == "0 … 2.5"


def test_quick_config_is_smaller_than_the_default():
    q, d = V.BenchmarkConfig.quick(), V.BenchmarkConfig()
    assert q.is_quick and not d.is_quick
    assert q.steps < d.steps and q.total_work() < d.total_work()
    assert d.trials == {"active": 6, "random": 6, "frequency": 3, "grid": 3} and d.steps == 20


def test_figures_label_every_axis(gp, tmp_path, monkeypatch):
    """plots.py: every plotted axis carries labels (colorbars carry theirs), files are PNGs."""
    from bayesense import plots

    seen = []
    real_save = plots._save

    def spy(fig, path):
        seen.append([(ax.get_xlabel(), ax.get_ylabel(), ax.yaxis.get_ticklabels()[0].get_visible()
                      if ax.yaxis.get_ticklabels() else False, ax.get_label()) for ax in fig.axes])
        return real_save(fig, path)

    monkeypatch.setattr(plots, "_save", spy)
    run = V.run_estimation(gp, 30.0, "frequency", 4, seed=0, keep_signals=True)
    strategies = {"frequency": {"variance_per_step": [s.variance for s in run.steps],
                                "mse_per_step": [(s.mean - run.true_log10_cst) ** 2 for s in run.steps]}}
    land = {"broad": V.landscape(gp, 1.5, 0.7, 9), "narrow": V.landscape(gp, 0.3, 0.2, 9)}
    names = [plots.viscosity_gp_slices(gp, tmp_path / "f2.png", n=9), plots.viscosity_run(run, tmp_path / "f3.png"),
             plots.viscosity_variance(strategies, tmp_path / "f4.png"), plots.viscosity_mse(strategies, tmp_path / "m.png"),
             plots.viscosity_landscapes(land, tmp_path / "f5.png")]
    sweep = {"grid": 9, "variances": [0.2], "gp": V.landscape_sweep(gp, (0.0, 2.0), (0.2,), 9),
             "model": V.landscape_sweep(gp, (0.0, 2.0), (0.2,), 9, noise_model=True)}
    landd = {"broad": {"belief": {"mean": 1.5, "variance": 0.7}, "argmax": [0.9, 5.0]}}
    names.append(plots.viscosity_argmax_sweep(sweep, tmp_path / "f5c.png", landd))
    assert names == ["f2.png", "f3.png", "f4.png", "m.png", "f5.png", "f5c.png"]
    for n in names:
        assert (tmp_path / n).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.glob(".tmp-*"))
    for axes in seen:
        for xlabel, ylabel, _, label in axes:
            if label == "<colorbar>":
                assert ylabel, "colorbar without a label"
                continue
            assert xlabel, axes
        # the first axes of each figure names its quantity on y
        assert axes[0][1], axes
    # units in brackets on the data axes (f [Hz], phi [deg]) of the slice and landscape figures
    for axes in (seen[0], seen[4], seen[5]):
        for xlabel, ylabel, _, label in axes:
            if label != "<colorbar>":
                assert "[" in xlabel and "[" in ylabel, (xlabel, ylabel)
    assert any("[nats]" in ylabel for _, ylabel, _, _ in seen[4])


@pytest.mark.parametrize(("cst", "seed"), [(30.0, 3), (1.0, 5)])
def test_predicted_information_is_the_updates_variance_reduction(cst, seed):
    """For scalar θ, I(θ; y | x) = ½ log(Σ_before / Σ_after) of the Gaussian update at x. The active
    step's objective (offsets given the history, shipped model) must predict the reduction the
    filter then makes, at every step whose action opens a new offset block (an action within
    REUSE_RHO of a visited one reuses that block in the update, which the objective's candidate does
    not). Both are the same closed form evaluated along different paths (torch moments / the
    filter's numpy): observed differences ≤ 1.5e-10, bound 1e-8; a missing or wrong term is ≥ 1e-4."""
    gp = V.load_sensor_model()
    r = V.run_estimation(gp, cst, "active", 12, seed=seed, time_cap_s=math.inf)
    checked = 0
    prev_var, prev_blocks = V.PRIOR[1], 0
    for t, st in enumerate(r.steps, start=1):
        blocks = V._replayed_belief(gp, r, t).num_blocks
        if t >= 2 and blocks > prev_blocks:
            assert st.predicted_mi == pytest.approx(0.5 * math.log(prev_var / st.variance), abs=1e-8)
            checked += 1
        prev_var, prev_blocks = st.variance, blocks
    assert checked >= 8


def test_botorch_peer_optimizes_the_same_objective_and_ours_is_not_worse():
    """The benchmark's peer: BoTorch's optimize_acqf on the loop's own objective (shipped model, the
    broad prior's first search and a replayed state). Its value is the objective at its action,
    inside the box, a real optimum (≥ 95 % of the 201×201 grid maximum), and our search reaches at
    least 99 % of it; the caller's global torch generator is untouched."""
    gp = V.load_sensor_model()
    box = V.model_box(gp)
    r = V.run_estimation(gp, 120.0, "active", 5, seed=8, time_cap_s=math.inf)
    ours_search = make_strategy("active", box, V.FIRST_ACTION, gp=gp, time_cap_s=math.inf)
    for t in (1, 5):
        obj = V._replayed_belief(gp, r, t).objective()
        torch.manual_seed(123)
        before = torch.rand(3)
        torch.manual_seed(123)
        peer = V._botorch_peer(obj, box, 60.0, seed=t)
        assert torch.equal(torch.rand(3), before)
        x = torch.tensor(peer["x"], dtype=F64)
        assert bool(((x >= box.lo()) & (x <= box.hi())).all())
        with torch.no_grad():
            assert peer["mi"] == pytest.approx(float(obj(x[None])[0]), rel=1e-12)
            grid_max = float(V._values_on(obj, box.grid(201)).max())
        assert peer["mi"] >= 0.95 * grid_max
        ours = ours_search.search(obj, torch.Generator().manual_seed(t))
        assert ours.value >= 0.99 * peer["mi"]


def test_model_observation_is_the_log_floor_then_the_whitening_at_the_action():
    """The shipped model's observation transform, against its closed form: ln(y + c), centred and
    divided by s(x) = exp(bilinear interpolation of the log-scale nodes); at a node s is the node's
    value, at a cell's centre the geometric mean of its four corners."""
    gp = V.load_sensor_model()
    tr = gp.meta["observation_transform"]
    wh = tr["whitening"]
    c, F, A, L = (np.asarray(wh[k], float) for k in ("center", "f_nodes", "a_nodes", "log_scale"))
    y = np.random.default_rng(4).dirichlet(np.ones(11))
    for (f, a), log_s in (((F[3], A[5]), L[3, 5]),
                          ((0.5 * (F[3] + F[4]), 0.5 * (A[5] + A[6])), L[3:5, 5:7].mean())):
        got = V.model_observation(gp, y, np.array([f, a])).numpy()
        ref = (np.log(y + tr["floor"]) - c) / math.exp(log_s)
        np.testing.assert_allclose(got, ref, rtol=1e-13, atol=1e-13)
    with pytest.raises(ConfigError, match="pass the action"):
        V.model_observation(gp, y)
    bad = y.copy()
    bad[2] = np.nan
    with pytest.raises(NonFiniteError, match="NaN"):
        V.model_observation(gp, bad, np.array([0.5, 0.0]))
    odd = GP(gp.params, gp.hyper, meta={**gp.meta, "observation_transform": {"name": "sqrt"}})
    with pytest.raises(ModelFileError, match="unknown observation transform"):
        V.model_observation(odd, y, np.array([0.5, 0.0]))
    plain = GP(gp.params, gp.hyper, meta={k: v for k, v in gp.meta.items() if k != "observation_transform"})
    assert V.model_observation(plain, y).numpy().tolist() == y.tolist()


def test_models_that_are_not_viscosity_sensor_models_are_refused(gp):
    """In memory as on disk: a model must name this experiment and map 3 inputs to 11 features."""
    unnamed = GP(gp.params, gp.hyper, meta={k: v for k, v in gp.meta.items() if k != "experiment"})
    with pytest.raises(ModelFileError, match="names no experiment"):
        V.run_estimation(unnamed, 30.0, "random", 2)
    from bayesense.models import GPHyper, build_params

    X = torch.rand(30, 3, generator=torch.Generator().manual_seed(0), dtype=F64)
    hyp = GPHyper.create([1.0, 1.0, 1.0], 1.0, 0.1, torch.zeros(2, dtype=F64))
    few = GP(build_params(X, torch.sin(X[:, :2]), hyp, "exact"), meta={"experiment": V.EXPERIMENT})
    with pytest.raises(ModelFileError, match="3 inputs.*11 features.*2 outputs"):
        V.run_estimation(few, 30.0, "random", 2)


def test_validation_split_holds_out_whole_grasp_sessions():
    """Recordings of one grasp share its forces and gains: the held-out rows are whole sessions,
    round(fraction × sessions) of them, fixed by the seed; without groups, round(fraction × rows) rows."""
    groups = np.repeat(np.arange(40), 13)[:-5]  # 40 sessions, the last one short
    for seed in (0, 1):
        m = V._validation_mask(groups.size, 0.1, seed, groups).numpy()
        held = np.unique(groups[m])
        assert held.size == 4
        assert all(m[groups == g].all() for g in held) and not m[~np.isin(groups, held)].any()
        assert np.array_equal(m, V._validation_mask(groups.size, 0.1, seed, groups).numpy())
    assert not np.array_equal(V._validation_mask(groups.size, 0.1, 0, groups).numpy(),
                              V._validation_mask(groups.size, 0.1, 1, groups).numpy())
    rows = V._validation_mask(groups.size, 0.1, 0).numpy()
    assert int(rows.sum()) == round(0.1 * groups.size)


def test_replayed_belief_is_the_runs_state():
    """The benchmark's optimality check rebuilds a run's state from its recorded actions and
    observations: it must be the state the run had (shipped model: offsets, jitter and all)."""
    gp = V.load_sensor_model()
    r = V.run_estimation(gp, 30.0, "active", 4, seed=3, time_cap_s=math.inf)
    for t in (1, 3):
        rb = V._replayed_belief(gp, r, t)
        assert float(rb.theta.mean[0]) == pytest.approx(r.steps[t - 1].mean, rel=1e-12, abs=1e-12)
        assert float(rb.theta.cov[0, 0]) == pytest.approx(r.steps[t - 1].variance, rel=1e-12)
        assert rb.num_blocks == len({(s.frequency_hz, s.angle_deg) for s in r.steps[:t]})


def test_optimizer_reaches_the_grid_maximum_on_the_shipped_models_first_step():
    """The broad belief's first-step objective under the shipped noise model has its maximum on a
    ridge ~0.01 Hz wide at −17° and a lower one at +8°. A search that stopped when its best start
    stalled, with Adam steps of 0.03 in the unit box (0.024 Hz), ended on the lower one at 97.8 %
    of the 201×201 grid maximum. It must reach 99 % (the spec's target) on both landscape beliefs."""
    gp = V.load_sensor_model()
    box = V.model_box(gp)
    grid = box.grid(201)
    for belief in ((1.5, 0.7), (0.3, 0.2)):
        obj = V.RunBelief(gp, belief).objective()
        with torch.no_grad():
            gmax = float(torch.cat([obj(grid[i:i + 4096]) for i in range(0, grid.shape[0], 4096)]).max())
        res = optimize_action(obj, box, time_cap_s=math.inf, generator=torch.Generator().manual_seed(0),
                              grid_points=scoring_grid_for(gp, box))
        assert res.value >= 0.99 * gmax, (belief, res.value / gmax)


def test_discrepancy_fit_is_scaled_along_theta():
    """The leave-one-liquid-out discrepancy with the θ-direction scale: the same pooled field times
    the recorded κ = measured / implied θ-projected products (on the rig's data and the shipped model;
    the small test model's measured sum is ≤ 0 on this data, so its κ is clipped to 0)."""
    from bayesense.sim.bottle_data import collect_training_data

    gp = V.load_sensor_model()

    d = collect_training_data(n_points=1500, seed=3)
    X = torch.as_tensor(np.column_stack([d.theta, d.actions]), dtype=torch.float64)
    Y = torch.as_tensor(d.features, dtype=torch.float64)
    S0 = float(gp.params.noise_var) * np.eye(gp.output_dim)
    base = V._discrepancy(gp, X, Y, d.grasp_id, 0)
    Sd, ls, field, info = V._discrepancy(gp, X, Y, d.grasp_id, 0, noise_cov=S0)
    ts = info["theta_scale"]
    assert ts["pairs"] > 0 and math.isfinite(ts["kappa"]) and ts["kappa"] > 0
    assert ts["kappa"] == pytest.approx(ts["measured"] / ts["implied"], rel=1e-12)
    assert sum(ts["per_stratum_implied"]) == pytest.approx(ts["implied"], rel=1e-12)
    assert torch.equal(Sd, base[0]) and ls == base[1]
    torch.testing.assert_close(field.var, base[2].var * ts["kappa"], rtol=1e-14, atol=0)
    assert info["var_mean"] == pytest.approx(float(field.var.mean()), rel=1e-14)


@pytest.mark.parametrize("strategy", ["active", "random", "grid", "frequency"])
def test_step_one_is_the_models_recorded_first_action(gp, strategy):
    """Step 1 uses the normalization action the model records (``meta['first_action']``): the paper's
    (0.5 Hz, 0°) for every model bayesense trains; another recorded one is honoured, the same in the
    simulation loop and in the streaming estimator."""
    from bayesense.api import ViscosityEstimator

    assert V.model_first_action(gp) == (0.5, 0.0) == V.FIRST_ACTION
    other = GP(gp.params, gp.hyper, meta={**gp.meta, "first_action": [0.62, -7.5]})
    run = V.run_estimation(other, 30.0, strategy, steps=2, seed=3)
    assert (run.steps[0].frequency_hz, run.steps[0].angle_deg) == (0.62, -7.5)
    assert ViscosityEstimator(model=other, strategy=strategy, seed=3).next_action() == (0.62, -7.5)
    legacy = GP(gp.params, gp.hyper, meta={k: v for k, v in gp.meta.items() if k != "first_action"})
    assert V.model_first_action(legacy) == V.FIRST_ACTION
