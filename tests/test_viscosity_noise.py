"""The viscosity noise model (bayesense.experiments.viscosity_noise).

References:
* whitening: a synthetic data set with known per-action noise s.d.; the estimate's relative error
  is bounded by the chi-square spread of a pooled variance (derived below);
* the grasp-offset covariogram: residuals drawn from the model itself, the fitted offset variance
  within 5 standard errors of the truth;
* the run belief's moments of the next observation: Monte Carlo over the joint of θ, the stored
  offsets, the GP's predictive and the white noise (5 standard errors);
* the biased information objective equals the Gaussian MI computed from those moments;
* the update equals a dense Gaussian conditioning of the joint [state, y].
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math

import numpy as np
import pytest
import torch
from scipy.linalg import solve_triangular
from scipy.optimize import brentq

from bayesense.errors import (
    ConfigError,
    ModelFileError,
    NonFiniteError,
    NotPSDError,
    NumericalWarning,
    ShapeError,
)
from bayesense.experiments.viscosity_noise import (
    OFFSET_NUGGET,
    BiasedInformationObjective,
    GraspBias,
    NoiseWhitening,
    RunBelief,
    ScaleField,
    estimate_discrepancy,
    estimate_grasp_bias,
    estimate_theta_jitter,
    estimate_whitening,
    offset_nugget,
)
from bayesense.gaussian import Gaussian, cholesky
from bayesense.models import fit_gp

F64 = torch.float64
LO, HI = (0.3, -25.0), (1.1, 25.0)


def test_whitening_recovers_a_known_noise_level_and_round_trips():
    rng = np.random.default_rng(11)
    f = np.linspace(LO[0], HI[0], 13)
    a = np.linspace(LO[1], HI[1], 13)
    F, A = np.meshgrid(f, a, indexing="ij")
    acts = np.repeat(np.column_stack([F.ravel(), A.ravel()]), 6, axis=0)  # 6 repeats per action
    theta = np.zeros(acts.shape[0])
    s_true = 0.05 + 0.6 * np.exp(-((acts[:, 0] - 0.3) / 0.3) ** 2)  # noisy at low f, as the rig
    E = 11
    Y = 0.2 * np.sin(3 * acts[:, :1] + np.arange(E)) + s_true[:, None] * rng.standard_normal((acts.shape[0], E))
    w = estimate_whitening(theta, acts, Y, LO, HI, smooth_cells=0.0)
    s_hat = w.scale(acts)
    # pooled variance per node: 5 dof x 11 outputs = 55 dof; sd of log s^2 ~ sqrt(2/55); 5 sd on log s
    tol = 5 * 0.5 * math.sqrt(2 / 55)
    assert np.max(np.abs(np.log(s_hat / s_true))) <= tol
    Yw = w.apply(Y, acts)
    np.testing.assert_allclose(w.invert(Yw, acts), Y, rtol=0, atol=1e-12)
    # meta round trip, and a broken entry is refused
    w2 = NoiseWhitening.from_meta(w.to_meta())
    np.testing.assert_array_equal(w2.scale(acts), s_hat)
    bad = w.to_meta()
    bad["log_scale"] = bad["log_scale"][:3]
    with pytest.raises(ModelFileError):
        NoiseWhitening.from_meta(bad)
    # too few repeated groups: no whitening
    assert estimate_whitening(theta[:10], acts[::6][:10], Y[:10], LO, HI) is None


def _sample_sessions(bias: GraspBias, n_sessions: int, per: int, rng):
    E = bias.noise_cov.shape[0]
    Lb = np.linalg.cholesky(bias.bias_cov.numpy())
    Lw = np.linalg.cholesky(bias.white_cov.numpy())
    R, acts, groups = [], [], []
    ls = np.asarray(bias.lengthscale)
    for g in range(n_sessions):
        x = np.column_stack([rng.uniform(LO[0], HI[0], per), rng.uniform(LO[1], HI[1], per)])
        d = (x[:, None, :] - x[None, :, :]) / ls
        P = np.exp(-0.5 * (d**2).sum(-1)) + 1e-9 * np.eye(per)
        Lp = np.linalg.cholesky(P)
        B = Lp @ rng.standard_normal((per, E)) @ Lb.T  # Cov = P ⊗ Σ_b
        W = rng.standard_normal((per, E)) @ Lw.T
        R.append(B + W)
        acts.append(x)
        groups.append(np.full(per, g))
    return np.vstack(R), np.vstack(acts), np.concatenate(groups)


def test_grasp_bias_fit_recovers_the_model():
    E = 3
    N = np.array([[1.0, 0.4, 0.0], [0.4, 1.0, 0.3], [0.0, 0.3, 1.0]])
    Sb = 0.4 * N
    truth = GraspBias(torch.tensor(N, dtype=F64), torch.tensor(Sb, dtype=F64), (0.08, 5.0))
    rng = np.random.default_rng(3)
    R, acts, groups = _sample_sessions(truth, 600, 13, rng)
    fit, info = estimate_grasp_bias(R, acts, groups, noise_var=1.0)
    # the fitted mean offset variance: pair products of close pairs; SE from the spread of the
    # per-session estimates is ~0.02 here (600 sessions); 5 SE
    assert abs(info["mean_bias_var"] - 0.4) <= 0.1
    assert 0.04 <= fit.lengthscale[0] <= 0.16 and 2.5 <= fit.lengthscale[1] <= 10.0
    # noise_cov keeps the GP's level (mean diag = noise_var) and the measured correlation
    assert float(fit.noise_cov.diagonal().mean()) == pytest.approx(1.0, rel=1e-12)
    assert float(fit.noise_cov[0, 1]) == pytest.approx(0.4, abs=0.05)
    # 0 <= bias_cov < noise_cov
    assert float(torch.linalg.eigvalsh(fit.bias_cov).min()) >= -1e-12
    assert float(torch.linalg.eigvalsh(fit.white_cov).min()) > 0
    GraspBias.from_meta(fit.to_meta(), E)  # valid
    with pytest.raises(ModelFileError):
        GraspBias.from_meta({**fit.to_meta(), "bias_cov": (2 * fit.noise_cov).tolist()}, E)
    with pytest.raises(ConfigError):
        estimate_grasp_bias(R[:5], acts[:5], np.arange(5), 1.0)  # no session with two recordings


@pytest.fixture(scope="module", params=["grasp", "grasp+discrepancy", "grasp+discrepancy+long",
                                        "grasp+discrepancy+long+jitter"])
def biased_gp(request):
    return _toy_biased_gp(request.param)


@functools.cache
def _toy_biased_gp(kind: str):
    """A small sensor-like GP over [θ, f, φ] with E=3 outputs and a noise model in its meta:
    the grasp offset alone, or with an action-dependent discrepancy offset as a second component
    (its correlation with a long-range share; and with θ's per-recording jitter, σ_ε² = 0.05)."""
    gen = torch.Generator().manual_seed(5)
    n = 300
    X = torch.stack([torch.rand(n, generator=gen, dtype=F64) * 3,
                     0.3 + 0.8 * torch.rand(n, generator=gen, dtype=F64),
                     -25 + 50 * torch.rand(n, generator=gen, dtype=F64)], 1)
    Y = torch.stack([torch.sin(X[:, 0] * 2 * X[:, 1]), torch.cos(X[:, 0]) * X[:, 2] / 25, X[:, 0] * X[:, 1]], 1)
    Y = Y + 0.1 * torch.randn(Y.shape, generator=gen, dtype=F64)
    gp = fit_gp(X, Y, kind="exact", seed=0, max_rounds=4)
    nv = float(gp.params.noise_var)
    N = nv * torch.tensor([[1.0, 0.3, 0.1], [0.3, 1.0, 0.2], [0.1, 0.2, 1.0]], dtype=F64)
    bias = GraspBias(N, 0.5 * N, (0.1, 8.0))
    if kind.startswith("grasp+discrepancy"):
        fn, an = torch.linspace(0.3, 1.1, 5, dtype=F64), torch.linspace(-25, 25, 3, dtype=F64)
        var = 0.02 + 0.3 * nv * (fn[:, None] - 0.3) * torch.ones(1, 3, dtype=F64)
        if kind.endswith("tilted"):  # varying along the angle too
            var = var * (1.0 + 0.5 * (an / 25.0 + 1.0))
        Sd = torch.tensor([[1.0, -0.2, 0.0], [-0.2, 1.0, 0.4], [0.0, 0.4, 1.0]], dtype=F64)
        long = (0.4, (1.5, 90.0)) if "long" in kind else (0.0, None)
        jit = 0.05 if "jitter" in kind else 0.0  # θ's per-recording perturbation
        bias = GraspBias(N, 0.5 * N, (0.1, 8.0), Sd, (0.25, 30.0), ScaleField(fn, an, var), *long, jit)
    gp.meta = {**gp.meta, "grasp_bias": bias.to_meta()}
    return gp


def _history(gp, actions, ys=None):
    rb = RunBelief(gp, (1.5, 0.6))
    for i, x in enumerate(actions):
        x = torch.tensor(x, dtype=F64)
        y = torch.tensor(ys[i], dtype=F64) if ys is not None else rb.predict_observation(x)[2]
        rb.update(x, y + 0.05)
    return rb


HISTORY = [(0.6, 0.0), (0.9, 10.0), (0.92, 12.0), (0.6, 0.0)]  # the last one repeats the first


def test_predicted_observation_moments_match_monte_carlo(biased_gp):
    gp = biased_gp
    rb = _history(gp, HISTORY)
    assert rb.num_blocks == 3  # the repeat reused its block
    E = 3
    for x in ((0.9, 11.0), (0.6, 0.0), (1.05, -20.0)):
        st, acts, ym, S, C = rb.predict_observation(torch.tensor(x, dtype=F64))
        k = int(torch.argmin(((acts - torch.tensor(x, dtype=F64)) ** 2).sum(-1)))
        gen = torch.Generator().manual_seed(17)
        M = 100_000
        Ls = torch.linalg.cholesky(st.cov + 1e-12 * torch.eye(st.cov.shape[0], dtype=F64))
        s = st.mean + torch.randn(M, st.cov.shape[0], generator=gen, dtype=F64) @ Ls.T
        # the GP's input: θ plus the recording's own perturbation ε ~ N(0, σ_ε²) (0 without jitter)
        u = s[:, :1] + math.sqrt(rb.bias.theta_jitter) * torch.randn(M, 1, generator=gen, dtype=F64)
        z = torch.cat([u, torch.tensor(x, dtype=F64).expand(M, 2)], 1)
        fm, fv = gp.predict(z)  # predictive incl. the GP's noise
        latent = (fv - gp.params.noise_var).clamp_min(0).reshape(M, -1)  # (M, 1) or (M, E)
        f = fm + latent.sqrt() * torch.randn(M, E, generator=gen, dtype=F64)
        Lw = torch.linalg.cholesky(rb.bias.white_cov)
        offset = s[:, rb.block_index(k)]  # the components' sum
        y = f + offset + torch.randn(M, E, generator=gen, dtype=F64) @ Lw.T
        ybar = y.mean(0)
        se_m = y.std(0) / math.sqrt(M)
        assert torch.all((ybar - ym).abs() <= 5 * se_m)
        yc, sc = y - ybar, s - s.mean(0)
        Smc = yc.T @ yc / (M - 1)
        Cmc = sc.T @ yc / (M - 1)
        se_S = (yc.unsqueeze(-1) * yc.unsqueeze(-2)).std(0) / math.sqrt(M)
        se_C = (sc.unsqueeze(-1) * yc.unsqueeze(-2)).std(0) / math.sqrt(M)
        assert torch.all((Smc - S).abs() <= 5 * se_S + 1e-12)
        assert torch.all((Cmc - C).abs() <= 5 * se_C + 1e-12)


def test_update_is_gaussian_conditioning_and_objective_is_its_mi(biased_gp):
    gp = biased_gp
    rb = _history(gp, HISTORY[:3])
    obj = rb.objective()
    assert isinstance(obj, BiasedInformationObjective)
    xs = torch.tensor([[0.9, 11.0], [0.6, 0.0], [1.05, -20.0], [0.3, 25.0]], dtype=F64)
    vals = obj(xs)
    for x, v in zip(xs, vals, strict=True):
        st, _, ym, S, C = rb.predict_observation(x)
        Ct = C[:1]
        mi = -0.5 * torch.log1p(-(Ct @ torch.linalg.solve(S, Ct.T))[0, 0] / st.cov[0, 0])
        # the objective inverts K_ss explicitly (condition number < 1e4 here): agreement to ~1e-10.
        # An exact repeat, (0.6, 0), is the one exception: the filter reuses the visited block while
        # the objective, continuous in the action, gives every candidate its own nugget, so the two
        # differ by the nugget's share of the offsets' variance (OFFSET_NUGGET = 1e-6)
        repeat = bool((x == torch.tensor(HISTORY[0], dtype=F64)).all())
        assert float(v) == pytest.approx(float(mi), rel=10 * OFFSET_NUGGET if repeat else 1e-8, abs=1e-12)
    # differentiable in the action
    x = xs[:1].clone().requires_grad_(True)
    obj(x).sum().backward()
    assert torch.isfinite(x.grad).all()
    # update = dense conditioning of the joint Gaussian [state, y]
    x = xs[2]
    st, acts, ym, S, C = rb.predict_observation(x)
    y = ym + torch.tensor([0.3, -0.2, 0.1], dtype=F64)
    rb.update(x, y)
    G = torch.linalg.solve(S, C.T).T
    torch.testing.assert_close(rb.state.mean, st.mean + G @ (y - ym), rtol=0, atol=1e-10)
    torch.testing.assert_close(rb.state.cov, st.cov - G @ C.T, rtol=0, atol=1e-10)


def test_offset_sum_state_equals_the_batch_gaussian_with_theta_known(biased_gp):
    """With θ known (prior variance 1e-12) the model is linear-Gaussian: the observations are jointly
    N(f(θ, X), blockdiag(GP variance I + white noise) + [K(x_i, x_j)]), K the sum of the components'
    kernels plus the sum's nugget (with θ's per-recording jitter, f(θ, x) and the GP variance are
    the uncertain-input moments at N(θ, σ_ε²), independent across steps). The filter's sequential log-likelihoods (each new action's offset
    sum regressed on the stored sums) must add up to that batch density, and its next-observation
    moments must equal the batch conditional (exact up to θ's 1e-12 variance)."""
    gp = biased_gp
    bias = RunBelief(gp, (1.2, 1e-12)).bias
    comps = bias.components
    acts = torch.tensor([[0.6, 0.0], [0.9, 10.0], [0.93, 14.0], [0.6, 0.0], [1.0, -20.0], [0.45, 22.0],
                         [0.91, 11.0]], dtype=F64)  # the 4th repeats the 1st
    nh = 6
    T, E = acts.shape[0], 3
    z = torch.cat([torch.full((T, 1), 1.2, dtype=F64), acts], 1)
    jit = bias.theta_jitter
    with torch.no_grad():
        if jit == 0:
            fm, fv = gp.predict(z)
            f_cov = [torch.diag((fv - gp.params.noise_var).clamp_min(0).reshape(T, -1).expand(T, E)[t])
                     for t in range(T)]
        else:
            # θ known, each recording's input θ + ε with its own ε ~ N(0, σ_ε²): the f-parts are
            # independent across steps with the GP's uncertain-input moments (general code path)
            mo = gp.moments(z, torch.diag(torch.tensor([jit, 0.0, 0.0], dtype=F64)).expand(T, 3, 3))
            fm = mo.mean
            f_cov = [mo.cov[t] - gp.params.noise_var * torch.eye(E, dtype=F64) for t in range(T)]
    Kb = torch.zeros(T * E, T * E, dtype=F64)
    for comp in comps:
        Kb += torch.kron(comp.kernel(acts, acts), comp.cov)
    # the sum's nugget: independent per distinct action, shared by repeats of one
    nug = torch.tensor([offset_nugget(float(Kb[t * E:(t + 1) * E, t * E:(t + 1) * E].diagonal().mean()))
                        for t in range(T)], dtype=F64)
    same = (acts[:, None, :] == acts[None, :, :]).all(-1).to(F64)
    Kb += torch.kron(same * nug.sqrt()[:, None] * nug.sqrt()[None, :], torch.eye(E, dtype=F64))
    Sig = Kb + torch.block_diag(*[f_cov[t] + bias.white_cov for t in range(T)])
    gen = torch.Generator().manual_seed(4)
    y = fm.reshape(-1) + torch.linalg.cholesky(Sig) @ torch.randn(T * E, generator=gen, dtype=F64)
    rb = RunBelief(gp, (1.2, 1e-12))
    ll = sum(rb.update(acts[t], y[t * E:(t + 1) * E]) for t in range(nh))
    h = slice(0, nh * E)
    ref = torch.distributions.MultivariateNormal(fm.reshape(-1)[h], Sig[h, h]).log_prob(y[h])
    assert ll == pytest.approx(float(ref), rel=1e-9, abs=1e-7)
    assert rb.num_blocks == nh - 1  # the repeat reused its block
    # the next observation: the batch conditional of y_T given y_1..T-1
    nxt = slice(nh * E, T * E)
    G = torch.linalg.solve(Sig[h, h], Sig[h, nxt])
    m_ref = fm.reshape(-1)[nxt] + G.T @ (y[h] - fm.reshape(-1)[h])
    S_ref = Sig[nxt, nxt] - Sig[nxt, h] @ G
    _, _, ym, S, _ = rb.predict_observation(acts[nh])
    torch.testing.assert_close(ym, m_ref, rtol=0, atol=1e-7)
    torch.testing.assert_close(S, S_ref, rtol=0, atol=1e-7)


def test_near_repeated_actions_keep_the_offset_algebra_accurate(biased_gp):
    """30 actions 0.01 Hz apart (correlation 0.995 to the previous one: a new block each, as an
    optimizer creeping along a ridge makes them) drive K_ss's condition number up; its Cholesky
    factor must still reproduce K_ss, and the objective must still equal the filter's MI (an
    inverse updated block by block lost every digit in such a run)."""
    gp = biased_gp
    rb = RunBelief(gp, (1.5, 0.6))
    gen = torch.Generator().manual_seed(21)
    for t in range(30):
        x = torch.tensor([0.6 + 0.01 * t, 5.0], dtype=F64)
        _, _, ym, S, _ = rb.predict_observation(x)
        rb.update(x, ym + torch.linalg.cholesky(S) @ torch.randn(3, generator=gen, dtype=F64))
    assert rb.num_blocks == 30
    Kss = rb.prior_offset_cov()
    ev = np.linalg.eigvalsh(Kss)
    assert ev.max() / ev.min() > 1e5, ev.max() / ev.min()  # the regime the test is about
    # the inverse of K_ss's Cholesky factor, grown block row by block row, stays that inverse: a
    # fresh factorization of K_ss (LAPACK's) times it gives I, and a solve through it is a
    # triangular solve's, both to the first-order perturbation bound of a Cholesky factor,
    # n eps cond(K_ss) (the two factors are each backward stable, so they differ by that much)
    n = Kss.shape[0]
    tol = n * np.finfo(float).eps * ev.max() / ev.min()
    L = np.linalg.cholesky(Kss)
    Li = rb._linv
    assert np.abs(np.triu(Li, 1)).max() == 0.0
    err = np.abs(Li @ L - np.eye(n)).max()
    assert err <= tol, (err, tol)
    rhs = np.random.default_rng(3).standard_normal((n, 3))
    ref = solve_triangular(L, rhs, lower=True)
    assert np.abs(Li @ rhs - ref).max() <= tol * np.abs(ref).max()
    obj = rb.objective()
    for x in torch.tensor([[0.7, 6.0], [1.0, -10.0], [0.35, 20.0]], dtype=F64):
        st, _, ym, S, C = rb.predict_observation(x)
        Ct = C[:1]
        mi = -0.5 * torch.log1p(-(Ct @ torch.linalg.solve(S, Ct.T))[0, 0] / st.cov[0, 0])
        assert float(obj(x[None])[0]) == pytest.approx(float(mi), rel=1e-6, abs=1e-12)


def _obs_sequence(n: int, seed: int):
    """Actions (with exact repeats and buffer growth: 3 outputs x 30 blocks > the 64-wide buffer)
    and observations for the prepare tests."""
    gen = torch.Generator().manual_seed(seed)
    xs = [torch.tensor([0.3 + 0.8 * float(torch.rand(1, generator=gen)),
                        -25.0 + 50.0 * float(torch.rand(1, generator=gen))], dtype=F64) for _ in range(n)]
    if n > 12:
        xs[7] = xs[3].clone()
        xs[12] = xs[11].clone()
    ys = [torch.randn(3, generator=gen, dtype=F64) * 0.3 for _ in range(n)]
    return xs, ys


def _same_state(a: RunBelief, b: RunBelief):
    assert torch.equal(a.state.mean, b.state.mean)
    assert torch.equal(a.state.cov, b.state.cov)
    assert torch.equal(a.actions, b.actions)
    assert np.array_equal(a._linv, b._linv) and np.array_equal(a._sv, b._sv) and np.array_equal(a._nug, b._nug)


def test_prepared_update_is_the_update(biased_gp):
    """prepare(x) then update(x, y) gives the belief and log-likelihood update(x, y) alone gives,
    bit for bit (same operations; the downdate on a copy), through new blocks, reused blocks and
    the buffers' growth; prepare leaves the state as it was; work prepared for another action or
    another state is discarded, not used."""
    gp = biased_gp
    xs, ys = _obs_sequence(30, 4)
    ref, rb = RunBelief(gp, (1.5, 0.6)), RunBelief(gp, (1.5, 0.6))
    for t, (x, y) in enumerate(zip(xs, ys, strict=True)):
        ll_ref = ref.update(x, y)
        mean0, cov0 = rb.state.mean.clone(), rb.state.cov.clone()
        if t % 5 == 2:
            rb.prepare(xs[(t + 1) % len(xs)])  # another action: update must not use it
        else:
            rb.prepare(x)
            if t % 5 == 4:
                rb.prepare(x)  # twice: the second replaces the first
        assert torch.equal(rb.state.mean, mean0) and torch.equal(rb.state.cov, cov0)
        prepared_cov = rb._prepared.cov  # where the prepared downdate lies
        ll = rb.update(x, y)
        assert ll == ll_ref
        _same_state(rb, ref)
        # the prepared path was taken exactly when the action matched (the state is that downdate)
        assert rb.used_prepared == (t % 5 != 2)
        assert (rb.state.cov.data_ptr() == prepared_cov.data_ptr()) == (t % 5 != 2)
    assert rb.num_blocks == 28  # two repeats reused their blocks


def test_prepared_update_after_the_state_is_replaced(biased_gp):
    gp = biased_gp
    xs, ys = _obs_sequence(4, 5)
    ref, rb = RunBelief(gp, (1.5, 0.6)), RunBelief(gp, (1.5, 0.6))
    for x, y in zip(xs[:2], ys[:2], strict=True):
        ref.update(x, y)
        rb.update(x, y)
    rb.prepare(xs[2])
    # a user edit of the state between prepare and update (the prepared gain belongs to the old one)
    rb.state = Gaussian(rb.state.mean.clone(), rb.state.cov.clone() * 1.5)
    ref.state = Gaussian(ref.state.mean.clone(), ref.state.cov.clone() * 1.5)
    assert rb.update(xs[2], ys[2]) == ref.update(xs[2], ys[2])
    assert torch.equal(rb.state.mean, ref.state.mean) and torch.equal(rb.state.cov, ref.state.cov)


def test_prepare_leaves_a_state_put_back_alone(biased_gp):
    """A caller who keeps a state (no copy) and puts it back after a prepared update (the same action
    again, so the blocks still match) finds it intact: the next prepare must not write into the
    buffer it lives in (the buffer the swap made spare)."""
    gp = biased_gp
    xs, ys = _obs_sequence(3, 7)
    rb, ref = RunBelief(gp, (1.5, 0.6)), RunBelief(gp, (1.5, 0.6))
    rb.update(xs[0], ys[0])
    ref.update(xs[0], ys[0])
    saved = rb.state
    mean0, cov0 = saved.mean.clone(), saved.cov.clone()
    assert rb.prepare(xs[0])
    rb.update(xs[0], ys[1])  # the same action: its block is reused, the state keeps its size
    rb.state = saved
    assert rb.prepare(xs[0])
    assert torch.equal(rb.state.mean, mean0) and torch.equal(rb.state.cov, cov0)
    assert rb.update(xs[0], ys[2]) == ref.update(xs[0], ys[2])
    assert torch.equal(rb.state.mean, ref.state.mean) and torch.equal(rb.state.cov, ref.state.cov)


def test_prepared_update_rejects_a_bad_observation_and_keeps_the_work(biased_gp):
    gp = biased_gp
    xs, ys = _obs_sequence(3, 6)
    ref, rb = RunBelief(gp, (1.5, 0.6)), RunBelief(gp, (1.5, 0.6))
    ref.update(xs[0], ys[0])
    rb.update(xs[0], ys[0])
    rb.prepare(xs[1])
    with pytest.raises(ShapeError, match="observation must have 3 values"):
        rb.update(xs[1], torch.zeros(4, dtype=F64))
    assert rb._prepared is not None  # nothing was consumed
    assert rb.update(xs[1], ys[1]) == ref.update(xs[1], ys[1])
    _same_state(rb, ref)


def test_repeating_an_action_has_diminishing_information(biased_gp):
    """With a persistent offset, the second look at the same action is worth less than a fresh one."""
    gp = biased_gp
    x = torch.tensor([[0.9, 10.0]], dtype=F64)
    rb = RunBelief(gp, (1.5, 0.6))
    first = float(rb.objective()(x))
    rb.update(x[0], rb.predict_observation(x[0])[2])
    again = float(rb.objective()(x))
    # reference: the same belief but with the offset forgotten (independent noise)
    rb2 = RunBelief(gp, (1.5, 0.6))
    rb2.update(x[0], rb2.predict_observation(x[0])[2])
    rb2.actions = torch.zeros(0, 2, dtype=F64)
    rb2.state = rb2.theta
    fresh = float(rb2.objective()(x))
    assert again < fresh < first


def test_discrepancy_field_from_repeated_actions():
    """Residuals = a persistent per-action offset (variance v(x), shared by every session) + noise;
    pairs from different sessions at the same action recover v(x) within its sampling error."""
    rng = np.random.default_rng(8)
    f = np.linspace(LO[0], HI[0], 13)
    a = np.linspace(LO[1], HI[1], 13)
    F, A = np.meshgrid(f, a, indexing="ij")
    grid = np.column_stack([F.ravel(), A.ravel()])
    v_true = 0.1 + 2.0 * ((grid[:, 0] - 0.3) / 0.8) ** 2
    E, reps = 4, 12
    offset = np.sqrt(v_true)[:, None] * rng.standard_normal((grid.shape[0], E))  # one draw per action
    acts = np.repeat(grid, reps, axis=0)
    R = np.repeat(offset, reps, axis=0) + rng.standard_normal((acts.shape[0], E))
    groups = np.tile(np.arange(reps), grid.shape[0])  # every repeat from another session
    Sd, ls, field, info = estimate_discrepancy(R, acts, groups, LO, HI, (0.05, 40.0), smooth_cells=0.0)
    assert ls == (0.05, 40.0) and info["actions"] == 169
    v_hat = field.at(torch.as_tensor(grid)).numpy()
    # per action: the mean of 66 pair products of (offset + noise); the offset is one draw, so the
    # estimate is the realized |offset|^2 / E plus noise; compare the smooth trend over frequency
    by_f = [v_hat[grid[:, 0] == fi].mean() for fi in f]
    true_f = [v_true[grid[:, 0] == fi].mean() for fi in f]
    # 13 actions x 4 outputs per frequency: chi-square(52)/52 spread, ~0.2 relative; 5 sd
    assert np.all(np.abs(np.array(by_f) - np.array(true_f)) <= 5 * 0.2 * np.array(true_f) + 0.1)
    assert float(np.mean(np.diag(Sd.numpy()))) == pytest.approx(1.0)
    assert estimate_discrepancy(R[:30], acts[:30], groups[:30], LO, HI, (0.05, 40.0)) is None
    # the filter's scalar lookup equals the batched one, inside and (clamped) outside the box
    pts = np.vstack([rng.uniform([0.2, -30.0], [1.2, 30.0], (50, 2)), [LO, HI]])
    ref = field.at(torch.as_tensor(pts)).numpy()
    np.testing.assert_allclose([field.at_float(f, a) for f, a in pts], ref, rtol=1e-13, atol=1e-15)
    # ... and so does the numpy form, whose gradient (the action search's) is autograd's through at
    # (0 beyond a clamped side, passing on it: the box's corners are in pts)
    u = torch.as_tensor(pts).clone().requires_grad_(True)
    (g_ref,) = torch.autograd.grad(field.at(u).sum(), u)
    v_np, g_np = field.at_with_grad_np(pts)
    np.testing.assert_allclose(v_np, ref, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(g_np, g_ref.numpy(), rtol=1e-12, atol=1e-14)
    assert bool((g_ref[:50][(pts[:50, 0] > HI[0])][:, 0] == 0).all())


def test_scale_field_refuses_what_its_lookups_cannot_read():
    """The lookups (at, at_float, at_with_grad_np) locate a cell from the node range alone, so the
    constructor refuses nodes that are not evenly spaced (they would be read wrong: nodes
    [0.3, 0.4, 1.1] with values [0, 1, 2] would give 3.0 at 0.6 instead of 1 + 2/7), mismatched
    shapes, and values that are not variances; a model file carrying any of them is malformed."""
    an = torch.tensor([-25.0, 25.0], dtype=F64)
    ok = ScaleField(torch.tensor([0.3, 0.7, 1.1], dtype=F64), an, torch.tensor([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]],
                                                                                dtype=F64))
    assert float(ok.at(torch.tensor([0.6, 0.0], dtype=F64))) == pytest.approx(0.75, abs=1e-15)  # evenly spaced: read right
    with pytest.raises(ShapeError, match="evenly spaced"):
        ScaleField(torch.tensor([0.3, 0.4, 1.1], dtype=F64), an, ok.var)
    with pytest.raises(ShapeError, match="increasing"):
        ScaleField(torch.tensor([1.1, 0.7, 0.3], dtype=F64), an, ok.var)
    with pytest.raises(ShapeError, match="increasing"):
        ScaleField(torch.tensor([0.3, float("nan"), 1.1], dtype=F64), an, ok.var)
    with pytest.raises(ShapeError, match=r"values \(nf, na\)"):
        ScaleField(ok.f_nodes, an, ok.var.T)
    with pytest.raises(ShapeError, match=">= 2 values"):
        ScaleField(ok.f_nodes[:1], an, ok.var[:1])
    with pytest.raises(NonFiniteError):
        ScaleField(ok.f_nodes, an, torch.full((3, 2), float("inf"), dtype=F64))
    with pytest.raises(NotPSDError, match=">= 0"):
        ScaleField(ok.f_nodes, an, ok.var - 0.5)
    gp = _toy_biased_gp("grasp+discrepancy")
    meta = dict(gp.meta["grasp_bias"])
    field = meta["disc_scale"]
    uneven = list(field["f_nodes"])
    uneven[1] += 0.01
    for bad in ({**field, "f_nodes": uneven}, {**field, "var": [[-1.0] * len(r) for r in field["var"]]},
                {**field, "var": field["var"][:-1]}):
        with pytest.raises(ModelFileError, match="malformed"):
            GraspBias.from_meta({**meta, "disc_scale": bad}, gp.output_dim)


def test_discrepancy_correlation_share_is_recovered():
    """Offsets drawn from the mixture model itself: per stratum (a liquid) a part that varies over the
    action (SE, the given lengthscale) plus a part shared by every action of that stratum (share
    w = 0.4), times sqrt(v(x)); the fitted long-range share and lengthscale recover it."""
    rng = np.random.default_rng(12)
    f = np.linspace(LO[0], HI[0], 7)
    a = np.linspace(LO[1], HI[1], 7)
    F, A = np.meshgrid(f, a, indexing="ij")
    grid = np.column_stack([F.ravel(), A.ravel()])
    ls = np.array([0.1, 10.0])
    Lp = np.linalg.cholesky(np.exp(-0.5 * ((((grid[:, None] - grid[None]) / ls) ** 2).sum(-1))) + 1e-9 * np.eye(49))
    v = 0.5 + ((grid[:, 0] - 0.3) / 0.8)
    E, reps, n_strata, w = 4, 4, 40, 0.4
    R, acts, groups, strata = [], [], [], []
    for st in range(n_strata):
        short = Lp @ rng.standard_normal((49, E))
        long = np.repeat(rng.standard_normal((1, E)), 49, axis=0)
        offset = np.sqrt(v)[:, None] * (math.sqrt(1 - w) * short + math.sqrt(w) * long)
        R.append(np.repeat(offset, reps, axis=0) + 0.5 * rng.standard_normal((49 * reps, E)))
        acts.append(np.repeat(grid, reps, axis=0))
        groups.append(st * reps + np.tile(np.arange(reps), 49))
        strata.append(np.full(49 * reps, st))
    Sd, ls_out, field, info = estimate_discrepancy(np.vstack(R), np.vstack(acts), np.concatenate(groups), LO, HI,
                                                   tuple(ls), smooth_cells=0.0, strata=np.concatenate(strata),
                                                   max_pairs=20_000)
    # the shared part is one E-vector per stratum: 40 x 4 = 160 chi-square dof, relative SE of its
    # variance ~ sqrt(2/160) = 0.11, i.e. ~0.05 on w; 4 SE
    assert abs(info["long_share"] - w) <= 0.2
    # the shared part is constant over the box: its fitted lengthscale is longer than the box
    assert info["long_lengthscale"][0] >= HI[0] - LO[0] and info["long_lengthscale"][1] >= HI[1] - LO[1]
    # the same data as one stratum per session's liquid is kept apart: no pairs across strata
    assert info["correlation_pairs"] > 0
    fit = GraspBias(torch.eye(E, dtype=F64), 0.5 * torch.eye(E, dtype=F64), (0.1, 8.0), Sd, ls_out, field,
                    info["long_share"], tuple(info["long_lengthscale"]))
    back = GraspBias.from_meta(fit.to_meta(), E)
    assert back.disc_long_share == pytest.approx(info["long_share"]) and back.components[1].long_share > 0
    with pytest.raises(ModelFileError):
        GraspBias.from_meta({**fit.to_meta(), "disc_long_share": 1.5}, E)


def _jittered_rows(gp, bias, s2, n, gen):
    """Rows of y' = f(θ + ε, x) + offsets + w with ε ~ N(0, s2) drawn explicitly: f sampled from the
    GP's predictive at the perturbed input, the offsets (grasp + discrepancy at x) and the white
    noise independently per row."""
    th = 0.3 + 2.4 * torch.rand(n, generator=gen, dtype=F64)
    acts = torch.stack([0.3 + 0.8 * torch.rand(n, generator=gen, dtype=F64),
                        -25 + 50 * torch.rand(n, generator=gen, dtype=F64)], 1)
    u = th + math.sqrt(s2) * torch.randn(n, generator=gen, dtype=F64)
    with torch.no_grad():
        fm, fv = gp.predict(torch.cat([u[:, None], acts], 1))
    E = fm.shape[1]
    latent = (fv - gp.params.noise_var).clamp_min(0).reshape(n, -1).expand(n, E)
    y = fm + latent.sqrt() * torch.randn(n, E, generator=gen, dtype=F64)
    y = y + torch.randn(n, E, generator=gen, dtype=F64) @ torch.linalg.cholesky(bias.white_cov).T
    for comp in bias.components:
        Lc = torch.linalg.cholesky(comp.cov + 1e-12 * torch.eye(E, dtype=F64))
        y = y + comp.var_at(acts).sqrt()[:, None] * (torch.randn(n, E, generator=gen, dtype=F64) @ Lc.T)
    return th, acts, y


@pytest.mark.parametrize("s2", [0.0, 0.04])
def test_theta_jitter_is_recovered_by_maximum_likelihood(s2):
    """Rows drawn with θ perturbed by a known N(0, s2) (explicit sampling, not the moments the fit
    uses): the fit must land within 3 of its own sandwich standard errors, which must be small
    enough for that to say something (< 0.02)."""
    gp = _toy_biased_gp("grasp+discrepancy")
    bias = RunBelief(gp, (1.5, 1.0)).bias
    th, acts, y = _jittered_rows(gp, bias, s2, 1500, torch.Generator().manual_seed(31))
    est, info = estimate_theta_jitter(gp, bias, th, acts, y)
    assert info["rows"] == info["clusters"] == 1500
    assert 0 < info["se"] < 0.02
    assert abs(est - s2) <= 3 * info["se"], (est, info)
    assert (info["loglik_gain"] > 0) == (est > 0)


def test_theta_jitter_without_the_discrepancy_for_trained_liquids():
    """Rows of a *trained* liquid carry no discrepancy offset: drawn without it, the fit with
    ``discrepancy=False`` recovers the jitter (within 3 s.e.) and equals the fit under a noise model
    that has no discrepancy; counting the discrepancy explains part of the variance twice and
    biases the jitter low."""
    import dataclasses

    gp = _toy_biased_gp("grasp+discrepancy")
    bias = RunBelief(gp, (1.5, 1.0)).bias
    no_disc = dataclasses.replace(bias, disc_cov=None, disc_scale=None)
    th, acts, y = _jittered_rows(gp, no_disc, 0.04, 1500, torch.Generator().manual_seed(32))
    est, info = estimate_theta_jitter(gp, bias, th, acts, y, discrepancy=False)
    assert abs(est - 0.04) <= 3 * info["se"] and info["se"] < 0.02, (est, info)
    assert est == estimate_theta_jitter(gp, no_disc, th, acts, y)[0]
    assert estimate_theta_jitter(gp, bias, th, acts, y)[0] < est


def test_theta_jitter_bad_input():
    gp = _toy_biased_gp("grasp+discrepancy")
    bias = RunBelief(gp, (1.5, 1.0)).bias
    th, acts, y = _jittered_rows(gp, bias, 0.01, 20, torch.Generator().manual_seed(2))
    with pytest.raises(ShapeError):
        estimate_theta_jitter(gp, bias, th[:10], acts, y)
    with pytest.raises(ShapeError):
        estimate_theta_jitter(gp, bias, th, acts, y[:, :2])
    y_bad = y.clone()
    y_bad[3, 1] = float("nan")
    with pytest.raises(NonFiniteError):
        estimate_theta_jitter(gp, bias, th, acts, y_bad)
    with pytest.raises(ConfigError):
        estimate_theta_jitter(gp, bias, th, acts, y, max_var=0.0)


def test_theta_jitter_in_the_model_file(biased_gp):
    """theta_jitter round-trips through the model's meta; absent means 0 (older files); negative
    or non-finite is a malformed file."""
    gp = biased_gp
    E = gp.output_dim
    meta = dict(gp.meta["grasp_bias"])
    meta.pop("theta_jitter", None)
    assert GraspBias.from_meta(meta, E).theta_jitter == 0.0
    assert GraspBias.from_meta({**meta, "theta_jitter": 0.07}, E).to_meta()["theta_jitter"] == 0.07
    for bad in (-0.01, float("nan"), "x"):
        with pytest.raises(ModelFileError):
            GraspBias.from_meta({**meta, "theta_jitter": bad}, E)


def _theta_scale_data(rng, kappa_true, along_d: float, n_act=500, reps=4, E=3, alternate=False):
    """Two left-out liquids; at each action a persistent offset (shared by the sessions of that
    liquid) of covariance kappa_true Σ_d + along_d d dᵀ/|d|², plus white noise of covariance S0.
    ``alternate``: the offset's sign alternates over the sessions (anti-correlated residuals)."""
    Sd = np.array([[2.4, 0.5, 0.0], [0.5, 0.3, -0.1], [0.0, -0.1, 0.3]])  # mean diagonal 1
    acts = np.column_stack([rng.uniform(LO[0], HI[0], n_act), rng.uniform(LO[1], HI[1], n_act)])
    R, D, A, G, L = [], [], [], [], []
    for liquid in range(2):
        d = rng.standard_normal((n_act, E)) + np.array([1.0, -0.5, 0.2])  # dμ/dθ per action
        for k in range(n_act):
            u = d[k] / np.linalg.norm(d[k])
            C = kappa_true * Sd + along_d * np.outer(u, u)
            b = np.linalg.cholesky(C) @ rng.standard_normal(E)
            for s in range(reps):
                R.append(-b if alternate and s % 2 else b)  # the white noise (covariance S0) is added below
                D.append(d[k])
                A.append(acts[k])
                G.append(100 * liquid + s)
                L.append(liquid)
    field = ScaleField(torch.tensor([LO[0], HI[0]], dtype=F64), torch.tensor([LO[1], HI[1]], dtype=F64),
                       torch.ones(2, 2, dtype=F64))
    S0 = np.diag([0.2, 2.0, 1.0])
    R = [r + np.sqrt(np.diag(S0)) * rng.standard_normal(E) for r in R]
    return (np.array(R), np.array(D), np.array(A), np.array(G), np.array(L), S0,
            np.zeros(len(R)), Sd, field)


@pytest.mark.parametrize(("kappa_true", "along_d"), [(1.0, 0.0), (2.5, 0.0), (1.0, 2.0)])
def test_discrepancy_theta_scale_is_the_projected_moment(kappa_true, along_d):
    """Method of moments along the θ direction: the discrepancy scaled by κ matches the persistent
    offset's variance along ĝ = S⁻¹d/√(dᵀS⁻¹d) on average over the pairs. With the offset exactly
    κ Σ_d, κ is recovered; with extra variance only along d, κ grows by what that adds along ĝ.
    Tolerance: 4 s.e. from 8 independent replications."""
    from bayesense.experiments.viscosity_noise import estimate_discrepancy_theta_scale

    ks, expected = [], []
    for rep in range(8):
        args = _theta_scale_data(np.random.default_rng(100 + rep), kappa_true, along_d)
        R, D, A, G, L, S0, lat, Sd, field = args
        k, info = estimate_discrepancy_theta_scale(R, D, A, G, L, S0, lat, Sd, field)
        assert info["pairs"] == 2 * 500 * 6
        ks.append(k)
        # the expected value: the pair-weighted ratio of ĝᵀ(κΣ_d + a u uᵀ)ĝ to ĝᵀΣ_dĝ
        S = S0 + Sd
        q = np.linalg.solve(S, D.T).T
        gh = q / np.sqrt((q * D).sum(1))[:, None]
        u = D / np.linalg.norm(D, axis=1)[:, None]
        num = kappa_true * np.einsum("ne,ef,nf->n", gh, Sd, gh) + along_d * (gh * u).sum(1) ** 2
        den = np.einsum("ne,ef,nf->n", gh, Sd, gh)
        expected.append(num.sum() / den.sum())
    ks = np.array(ks)
    se = ks.std(ddof=1) / np.sqrt(len(ks))
    assert abs(ks.mean() - np.mean(expected)) <= 4 * se + 1e-12
    if along_d == 0.0:
        assert np.mean(expected) == pytest.approx(kappa_true)
    else:
        assert np.mean(expected) > kappa_true + 0.5  # the θ direction carries more than Σ_d says


def test_discrepancy_theta_scale_is_zero_when_sessions_disagree():
    """Pairs from different sessions whose residuals anti-correlate (the offset's sign alternating
    over 4 sessions: 4 of each action's 6 pairs negative) measure a negative moment along θ; the
    scale is a variance ratio, so it is clipped to 0, and the raw moment is reported."""
    from bayesense.experiments.viscosity_noise import estimate_discrepancy_theta_scale

    R, D, A, G, L, S0, lat, Sd, field = _theta_scale_data(np.random.default_rng(7), 1.0, 0.0, alternate=True)
    k, info = estimate_discrepancy_theta_scale(R, D, A, G, L, S0, lat, Sd, field)
    # expected measured/implied: (2 - 4) / 6 = -1/3 of kappa_true; s.e. 0.025 (8 seeds), 5 s.e.
    assert info["measured"] / info["implied"] == pytest.approx(-1 / 3, abs=0.12)
    assert k == 0.0 and info["kappa"] == 0.0


def test_discrepancy_theta_scale_bad_input():
    from bayesense.errors import InsufficientDataError
    from bayesense.experiments.viscosity_noise import estimate_discrepancy_theta_scale

    R, D, A, G, L, S0, lat, Sd, field = _theta_scale_data(np.random.default_rng(0), 1.0, 0.0, n_act=5)
    with pytest.raises(ShapeError):
        estimate_discrepancy_theta_scale(R, D[:, :2], A, G, L, S0, lat, Sd, field)
    with pytest.raises(ShapeError):
        estimate_discrepancy_theta_scale(R, D, A[:-1], G, L, S0, lat, Sd, field)
    with pytest.raises(InsufficientDataError):  # every recording from one session: no pairs
        estimate_discrepancy_theta_scale(R, D, A, np.zeros_like(G), L, S0, lat, Sd, field)


@pytest.mark.parametrize("kind", ["grasp", "grasp+discrepancy+long", "grasp+discrepancy+long+jitter+tilted"])
@pytest.mark.parametrize("history", [0, 3])
def test_objective_value_and_grad_equal_autograd(kind, history):
    """The closed-form gradient that the optimizer uses equals autograd through ``__call__``, with
    and without stored offsets, inside the box and on its faces and corners (where the scale field
    is clamped, as autograd's clamp)."""
    gp = _toy_biased_gp(kind)
    rb = _history(gp, HISTORY[:history]) if history else RunBelief(gp, (1.5, 0.6))
    obj = rb.objective()
    gen = torch.Generator().manual_seed(23)
    lo, hi = torch.tensor(LO, dtype=F64), torch.tensor(HI, dtype=F64)
    x = lo + (hi - lo) * torch.rand(40, 2, generator=gen, dtype=F64)
    x[:4] = torch.tensor([[0.3, -25.0], [1.1, 25.0], [0.3, 25.0], [0.7, -25.0]], dtype=F64)
    x[4] = torch.tensor(HISTORY[1], dtype=F64)  # on a visited action
    x[5:7] = torch.tensor([[1.15, 3.0], [0.6, -27.0]], dtype=F64)  # just outside: the clamped field
    u = x.clone().requires_grad_(True)
    v_ref = obj(u)
    (g_ref,) = torch.autograd.grad(v_ref.sum(), u)
    v, g = obj.value_and_grad(x)
    torch.testing.assert_close(v, v_ref.detach(), rtol=1e-12, atol=1e-15)
    # per action dim, relative to the largest derivative along it (rounding of one closed form
    # evaluated in two orders; measured ~1e-9 on the shipped model, 1.4e-11 to 1.1e-10 here)
    scale = g_ref.abs().amax(0)
    assert float(((g - g_ref).abs() / scale).max()) <= 1e-9
    if history:
        # a second pairs' table: the objective's closed form relies on the symmetry
        # C_pair[(p, q), (i, j)] = C_pair[(q, p), (j, i)] alone, so perturb the table by a random
        # matrix that has it (positive semidefinite, so that S stays positive definite)
        E = obj.E
        table = obj.pairs_table()
        CK = math.isqrt(table.shape[0])
        A = torch.randn(CK * E, CK * E, generator=gen, dtype=F64) / (CK * E)
        R = (A @ A.T).reshape(CK, E, CK, E).permute(0, 2, 1, 3).reshape(CK * CK, E * E)  # rows (p, i), cols (q, j)
        obj.set_pairs(table + 0.1 * float(table.abs().max()) * R)
        u = x.clone().requires_grad_(True)
        v_ref = obj(u)
        (g_ref,) = torch.autograd.grad(v_ref.sum(), u)
        v, g = obj.value_and_grad(x)
        torch.testing.assert_close(v, v_ref.detach(), rtol=1e-12, atol=1e-15)
        assert float(((g - g_ref).abs() / g_ref.abs().amax(0)).max()) <= 1e-9



def test_objective_value_and_grad_refuses_bad_actions_and_takes_the_jittered_factor(biased_gp, monkeypatch):
    """value_and_grad checks its input as __call__ does; where numpy finds S not positive definite
    it takes __call__'s jittered Cholesky factor instead, with __call__'s values and autograd's
    gradient."""
    rb = _history(biased_gp, HISTORY[:3])
    obj = rb.objective()
    with pytest.raises(ShapeError):
        obj.value_and_grad(torch.zeros(4, 3, dtype=F64))
    with pytest.raises(NonFiniteError):
        obj.value_and_grad(torch.tensor([[0.5, math.nan]], dtype=F64))
    x = torch.tensor([[0.9, 11.0], [0.6, 0.0], [1.05, -20.0]], dtype=F64)
    v, g = obj.value_and_grad(x)
    assert v.shape == (3,) and g.shape == (3, 2)
    v1, g1 = obj.value_and_grad(x[1])  # one action: shapes () and (2,)
    # (a batch of one takes another BLAS kernel: the GP variance's k^T (B ⊙ Q) k, whose rounding
    # is ~3e-10 of the signal variance through B's large entries, differs at that level; on the
    # shipped model the MI then differs by up to 1.3e-8 relative, here by less)
    assert v1.shape == () and g1.shape == (2,) and float(v1) == pytest.approx(float(v[1]), rel=1e-8)
    v0, g0 = obj.value_and_grad(torch.zeros(0, 2, dtype=F64))  # no actions: empty results
    assert v0.shape == (0,) and g0.shape == (0, 2)
    torch.testing.assert_close(obj(torch.zeros(3, 0, 2, dtype=F64)), torch.zeros(3, 0, dtype=F64))

    # the fallback, on an S that numpy truly refuses. Capture S = S(x0) and C = C(x0) from the
    # numpy path, then subtract mu v v^T from the objective's constant part (so from S at every
    # action), v orthogonal to S^-1 C and mu such that S - mu v v^T has the smallest eigenvalue
    # -3e-5 of S's mean diagonal: numpy's Cholesky fails and the jittered factor takes 1e-4 x mean
    # diag (1e-5 leaves it indefinite). By Sherman-Morrison (S - mu v v^T)^-1 C = S^-1 C for any
    # mu, so at x0 the MI is the unchanged objective's up to the jitter's effect.
    x0 = x[:1]
    real_chol, real_solve, seen = np.linalg.cholesky, np.linalg.solve, {}
    monkeypatch.setattr(np.linalg, "cholesky", lambda a: seen.setdefault("S", a.copy()) is not None and real_chol(a))
    monkeypatch.setattr(np.linalg, "solve", lambda a, b: seen.setdefault("C", b[..., 0].copy()) is not None
                        and real_solve(a, b))
    obj.value_and_grad(x0)
    monkeypatch.undo()
    S, C = seen["S"][0], seen["C"][0]
    dm = float(np.mean(np.diag(S)))
    w = np.linalg.solve(S, C)
    v_dir = np.random.default_rng(3).standard_normal(S.shape[0])
    v_dir -= (v_dir @ w) / (w @ w) * w
    v_dir /= np.linalg.norm(v_dir)
    vv = np.outer(v_dir, v_dir)
    mu_star = 1.0 / float(v_dir @ np.linalg.solve(S, v_dir))  # S - mu* v v^T is singular
    mu = brentq(lambda m: float(np.linalg.eigvalsh(S - m * vv)[0]) + 3e-5 * dm, mu_star, 10 * mu_star,
                xtol=1e-14 * mu_star)

    def with_adjust(o, adjust):  # the objective with another constant part of S
        o = copy.copy(o)
        o.adjust = adjust
        o._np = obj._np[:4] + (adjust.numpy(),) + obj._np[5:]
        return o

    bad = with_adjust(obj, obj.adjust - mu * torch.from_numpy(vv))
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.cholesky(S - mu * vv)
    with pytest.warns(NumericalWarning, match="jitter 1.0e-04"):
        cholesky(torch.from_numpy(S - mu * vv), name="S")
    v2, g2 = bad.value_and_grad(x0)
    # the value: __call__'s on the same S (the same jittered factor; measured <= 1.5e-11 relative)
    # and the unchanged objective's but for the jitter (measured <= 7.8e-5)
    torch.testing.assert_close(v2, bad(x0), rtol=1e-9, atol=0.0)
    torch.testing.assert_close(v2, v[:1], rtol=5e-4, atol=0.0)
    # the gradient: that of S - mu v v^T + j I with the jitter j held fixed (autograd through the
    # fallback would also differentiate j = 1e-4 mean diag S(x); the unchanged objective is no
    # reference, as the jitter scales w's component along the near-null direction by -3/7). Given
    # explicitly, that matrix is positive definite, so numpy's path and autograd through __call__
    # (no jitter) both take it. The fallback equals the former to rounding (measured <= 2.3e-12 of
    # the largest entry); the closed form and autograd differ by S's rounding floor (~3e-10 of the
    # signal variance, the BQ_u note in PartialMoments) over the smallest eigenvalue,
    # 7e-5 of the mean diagonal (measured <= 2.4e-8)
    j_abs = 1e-4 * float(np.mean(np.abs(np.diag(S - mu * vv))))
    fixed = with_adjust(bad, bad.adjust + j_abs * torch.eye(S.shape[0], dtype=F64))
    v3, g3 = fixed.value_and_grad(x0)
    u = x0.clone().requires_grad_(True)
    (g_fix,) = torch.autograd.grad(fixed(u).sum(), u)
    scale = float(g_fix.abs().max())
    torch.testing.assert_close(v3, v2, rtol=1e-12, atol=0.0)
    torch.testing.assert_close(g2, g3, rtol=0.0, atol=1e-10 * scale)
    torch.testing.assert_close(g3, g_fix, rtol=0.0, atol=2e-7 * scale)


def test_objective_value_and_grad_where_the_discrepancy_field_is_zero():
    """The fitted discrepancy field is clipped at 0, so it can vanish over part of the box. There
    the closed form takes torch's convention for clamp_min(0) (the gradient passes at 0): on the
    edge of the zero region it equals autograd, inside it both give the flat field's 0."""
    base = _toy_biased_gp("grasp+discrepancy")
    bias = GraspBias.from_meta(base.meta["grasp_bias"], 3)
    fn, an = bias.disc_scale.f_nodes, bias.disc_scale.a_nodes
    var = bias.disc_scale.var.clone()
    var[fn <= 0.5] = 0.0  # zero for f <= 0.5 Hz, rising after
    gp = copy.copy(base)  # the toy model is cached for the other tests: change a copy's meta only
    gp.meta = {**base.meta,
               "grasp_bias": dataclasses.replace(bias, disc_scale=ScaleField(fn, an, var)).to_meta()}
    obj = RunBelief(gp, (1.5, 0.6)).objective()
    x = torch.tensor([[0.5, 0.0], [0.5, 12.0], [0.4, -3.0], [0.7, 5.0]], dtype=F64)
    u = x.clone().requires_grad_(True)
    v_ref = obj(u)
    (g_ref,) = torch.autograd.grad(v_ref.sum(), u)
    v, g = obj.value_and_grad(x)
    torch.testing.assert_close(v, v_ref.detach(), rtol=1e-12, atol=1e-15)
    assert torch.isfinite(g).all()
    assert float(((g - g_ref).abs() / g_ref.abs().amax(0)).max()) <= 1e-8


def test_objective_crease_nodes_are_the_variance_fields_nodes(biased_gp):
    """The action search aligns its scoring grid with these (bayesense.active.scoring_grid_for):
    the discrepancy's field nodes when the model has one, None for the grasp offset alone."""
    obj = RunBelief(biased_gp, (1.5, 0.6)).objective()
    field = next((c.scale for c in obj.comps if c.scale is not None), None)
    if field is None:
        assert obj.crease_nodes is None
    else:
        f_nodes, a_nodes = obj.crease_nodes
        assert torch.equal(f_nodes, field.f_nodes) and torch.equal(a_nodes, field.a_nodes)
        assert f_nodes.numel() == 5 and a_nodes.numel() == 3


def test_crease_nodes_of_fields_on_different_grids():
    """Two fields whose nodes differ in a dim give None there (no single grid holds both)."""
    from types import SimpleNamespace

    fn, an = torch.linspace(0.3, 1.1, 5, dtype=F64), torch.linspace(-25, 25, 3, dtype=F64)
    one = ScaleField(fn, an, torch.ones(5, 3, dtype=F64))
    other = ScaleField(fn, torch.linspace(-25, 25, 5, dtype=F64), torch.ones(5, 5, dtype=F64))
    fake = SimpleNamespace(comps=[SimpleNamespace(scale=one), SimpleNamespace(scale=other), SimpleNamespace(scale=None)])
    f_nodes, a_nodes = BiasedInformationObjective.crease_nodes.fget(fake)
    assert torch.equal(f_nodes, fn) and a_nodes is None
