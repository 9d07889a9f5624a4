"""Tests of bayesense.models.moments: exact output moments of a GP for a Gaussian input.

Reference answers (STYLE.md, habit 7):

* Monte Carlo over z ~ N(mu, Sigma) with 1e5 samples, using ``predict`` (itself checked against
  GPyTorch/Pyro in test_models_gp.py) for E[y|z] and Var[y|z]; each entry is compared within
  ``Z_MC`` standard errors estimated from the same samples;
* Sigma = 0 reduces to ``predict``;
* autograd gradients equal finite differences (gradcheck);
* batched calls equal a loop over single calls;
* the cached ``PartialMoments`` equals ``gp.moments`` with a zero block at the known dims.

Round-off tolerances for two evaluations of the same closed form in a different order use the
summation bound |fl(sum x_i) - sum x_i| <= n eps sum |x_i| (Higham, Ch. 4): the moments are sums of
U^2 terms beta_ai Q_ij beta_bj and B_ij Q_ij, so ``roundoff_scale`` is n eps times the sum of their
absolute values.
"""

import numpy as np
import pytest
import torch

from bayesense.errors import NonFiniteError, NotPSDError, ShapeError
from bayesense.models import GP, GPHyper, Moments, build_params, predict
from bayesense.models import moments as M

F64 = torch.float64
EPS = torch.finfo(F64).eps
N_MC = 100_000
# ~10 models x <= 55 compared entries: a 5-sigma bound has false-alarm probability ~ 550 * 5.7e-7 ~ 3e-4.
Z_MC = 5.0
SAFETY = 10.0


def random_gp(D, E, kind, const, seed, N=20, U=8):
    """A GP conditioned on random data via build_params (random lengthscales, optional constant mean)."""
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(N, D, generator=g, dtype=F64)
    W = torch.randn(D, E, generator=g, dtype=F64)
    Y = torch.sin(2.0 * X @ W) + 0.3 * torch.randn(N, E, generator=g, dtype=F64)
    ls = 0.5 + torch.rand(D, generator=g, dtype=F64)
    mc = 2.0 * torch.randn(E, generator=g, dtype=F64) if const else torch.zeros(E, dtype=F64)
    hyp = GPHyper(ls, torch.tensor(1.3, dtype=F64), torch.tensor(0.05, dtype=F64), mc)
    Zu = None if kind == "exact" else torch.randn(U, D, generator=g, dtype=F64)
    return GP(build_params(X, Y, hyp, kind, Zu))


def input_factor(D, cov_type, seed, uncertain=None):
    """A square root R (D, r) of the input covariance Sigma = R R^T, and the mean.

    ``full``: r = D; ``lowrank``: r = D - 1 (>= 1), a rank-deficient Sigma; ``known``: zero rows at
    the known dims (``uncertain`` lists the others).
    """
    g = torch.Generator().manual_seed(seed)
    mu = 0.5 * torch.randn(D, generator=g, dtype=F64)
    if cov_type == "full":
        R = 0.6 * torch.randn(D, D, generator=g, dtype=F64)
    elif cov_type == "lowrank":
        R = 0.6 * torch.randn(D, max(1, D - 1), generator=g, dtype=F64)
    else:
        R = torch.zeros(D, D, dtype=F64)
        R[uncertain] = 0.7 * torch.randn(len(uncertain), D, generator=g, dtype=F64)
    return mu, R


def mc_moments(gp, mu, R, n, seed):
    """Monte Carlo moments of y for z = mu + R eps, with per-entry standard errors.

    Per-sample quantities whose means are the estimators: m(z) for the mean,
    (m_a - mbar_a)(m_b - mbar_b) + delta_ab v(z) for Cov[y] (law of total covariance),
    (z_d - zbar_d)(m_a - mbar_a) for Cov[z, y]; SE = sample std / sqrt(n).
    """
    g = torch.Generator().manual_seed(seed)
    z = mu + torch.randn(n, R.shape[1], generator=g, dtype=F64) @ R.T  # (n, D)
    m, v = predict(gp.params, z)  # (n, E) each
    dm = m - m.mean(0)
    dz = z - z.mean(0)
    E = m.shape[1]
    eye = torch.eye(E, dtype=F64)
    cov_s = dm.unsqueeze(-1) * dm.unsqueeze(-2) + v.unsqueeze(-1) * eye  # (n, E, E)
    cross_s = dz.unsqueeze(-1) * dm.unsqueeze(-2)  # (n, D, E)
    est = Moments(m.mean(0), cov_s.mean(0), cross_s.mean(0))
    se = Moments(m.std(0) / n**0.5, cov_s.std(0) / n**0.5, cross_s.std(0) / n**0.5)
    return est, se


def roundoff_scale(gp, mean, cov):
    """n eps sum|terms| for the moments' sums (see module docstring); a scalar per batch element."""
    mo = gp.moments(mean, cov)
    p = gp.params
    ab = p.beta.abs()
    # |Q| <= alpha^4 |2 Sigma / Lambda + I|^-1/2, |q| <= alpha^2: bound the sums by their sizes
    U = p.num_support
    big = (ab.sum(0).max() ** 2 * p.signal_var**2 + p.B.abs().sum() * p.signal_var**2
           + mo.mean.abs().max() ** 2 + p.signal_var + p.noise_var)
    return SAFETY * U * U * EPS * float(big)


CASES = [
    # D, E, kind, constant mean, input covariance, uncertain dims (for "known")
    (1, 1, "exact", False, "full", None),
    (2, 3, "vfe", True, "full", None),
    (3, 5, "fitc", False, "full", None),
    (1, 4, "vfe", True, "full", None),
    (4, 2, "exact", True, "lowrank", None),
    (4, 5, "fitc", True, "lowrank", None),
    (4, 4, "vfe", False, "known", [0]),
    (3, 1, "fitc", True, "known", [0, 1]),
    (2, 5, "exact", False, "known", [1]),
    (3, 3, "exact", True, "known", [2, 0]),
]


@pytest.mark.parametrize("D,E,kind,const,cov_type,unc", CASES,
                         ids=[f"D{c[0]}-E{c[1]}-{c[2]}-{'const' if c[3] else 'zero'}-{c[4]}" for c in CASES])
def test_moments_match_monte_carlo(D, E, kind, const, cov_type, unc):
    seed = 100 * D + 10 * E + len(kind)
    gp = random_gp(D, E, kind, const, seed)
    mu, R = input_factor(D, cov_type, seed + 1, unc)
    cov = R @ R.T
    mo = gp.moments(mu, cov)
    assert mo.mean.shape == (E,) and mo.cov.shape == (E, E) and mo.cross_cov.shape == (D, E)
    est, se = mc_moments(gp, mu, R, N_MC, seed + 2)
    floor = roundoff_scale(gp, mu, cov)  # entries with zero spread (e.g. known dims) are exact both ways
    worst = 0.0
    for name, a, b, s in zip(Moments._fields, mo, est, se, strict=True):
        z = (a - b).abs() / (Z_MC * s + floor)
        worst = max(worst, float(z.max()) * Z_MC)
        assert bool((z <= 1.0).all()), f"{name}: analytic {a} vs MC {b} +- {s}"
    print(f"moments vs MC {D=} {E=} {kind} {cov_type}: worst |diff| = {worst:.2f} SE")
    # the moments must move away from the point prediction (otherwise the test would be weak)
    m0, v0 = predict(gp.params, mu)
    assert float((mo.cov.diagonal() - v0).abs().max()) > 10 * float(se.cov.diagonal().max())
    if unc is not None:  # known dims: zero cross-covariance, exactly
        known = [d for d in range(D) if d not in unc]
        assert torch.equal(mo.cross_cov[known], torch.zeros(len(known), E, dtype=F64))
    assert torch.equal(mo.cov, mo.cov.T)
    assert float(torch.linalg.eigvalsh(mo.cov).min()) > 0


@pytest.mark.parametrize("kind", ["exact", "vfe", "fitc"])
def test_zero_input_covariance_reduces_to_predict(kind):
    D, E = 3, 4
    gp = random_gp(D, E, kind, True, seed=7)
    g = torch.Generator().manual_seed(8)
    mus = torch.randn(6, D, generator=g, dtype=F64)
    mo = gp.moments(mus, torch.zeros(D, D, dtype=F64))
    m, v = predict(gp.params, mus)
    scale = float(m.abs().max() + v.max())
    assert float((mo.mean - m).abs().max()) <= 1e-10 * scale
    assert float((mo.cov - torch.diag_embed(v)).abs().max()) <= 1e-10 * scale
    assert torch.equal(mo.cross_cov, torch.zeros(6, D, E, dtype=F64))
    # and continuously so: Sigma = s I moves the moments by O(s)
    small = gp.moments(mus, 1e-9 * torch.eye(D, dtype=F64))
    assert float((small.mean - m).abs().max()) <= 1e-6 * scale


@pytest.mark.parametrize("cov_type,unc", [("full", None), ("known", [0, 2])])
@pytest.mark.parametrize("kind", ["exact", "fitc"])
def test_moments_gradients_equal_finite_differences(kind, cov_type, unc):
    """gradcheck (central differences, step h = 1e-6) of all three moments w.r.t. mean and the input
    covariance, parametrized as Sigma = R R^T so that perturbations stay symmetric PSD. Central
    differences err by ~h^2 |f'''| / 6 ~ 1e-12 (truncation) + eps |f| / h ~ 2e-10 |f| (round-off), so
    atol = 1e-8 holds for |f| <~ 10 with a 5x margin."""
    D, E = 3, 2
    gp = random_gp(D, E, kind, True, seed=9, N=12, U=6)
    mu, R = input_factor(D, cov_type, 10, unc)

    def f(m, R_):
        return tuple(gp.moments(m, R_ @ R_.T))

    assert max(float(t.abs().max()) for t in f(mu, R)) < 10
    assert torch.autograd.gradcheck(f, (mu.clone().requires_grad_(), R.clone().requires_grad_()),
                                    eps=1e-6, atol=1e-8, rtol=1e-6)

    def g(m, C):  # directly in the covariance, symmetrized (Sigma's free parameters)
        return tuple(gp.moments(m, 0.5 * (C + C.T), validate=False))

    C = R @ R.T + 0.05 * torch.eye(D, dtype=F64)
    assert torch.autograd.gradcheck(g, (mu.clone().requires_grad_(), C.requires_grad_()),
                                    eps=1e-6, atol=1e-8, rtol=1e-6)


@pytest.mark.parametrize("kind", ["exact", "vfe"])
def test_batched_moments_equal_a_loop(kind):
    D, E = 3, 3
    gp = random_gp(D, E, kind, True, seed=11)
    g = torch.Generator().manual_seed(12)
    mus = torch.randn(3, 2, D, generator=g, dtype=F64)
    Rs = 0.5 * torch.randn(3, 2, D, D, generator=g, dtype=F64)
    Rs[0, 1, 1:] = 0.0  # one element with a known block
    covs = Rs @ Rs.transpose(-1, -2)
    batched = gp.moments(mus, covs)
    assert batched.mean.shape == (3, 2, E) and batched.cov.shape == (3, 2, E, E)
    assert batched.cross_cov.shape == (3, 2, D, E)
    shared = gp.moments(mus, covs[1, 0])  # one covariance broadcast over the batch of means
    for i in range(3):
        for j in range(2):
            tol = roundoff_scale(gp, mus[i, j], covs[i, j])
            for a, b in zip(batched, gp.moments(mus[i, j], covs[i, j]), strict=True):
                assert float((a[i, j] - b).abs().max()) <= tol
            for a, b in zip(shared, gp.moments(mus[i, j], covs[1, 0]), strict=True):
                assert float((a[i, j] - b).abs().max()) <= tol


def _assemble(mean_u, cov_u, x, u_idx, D):
    """Full input mean (..., D) and covariance (..., D, D) with a zero block at the known dims."""
    k_idx = [d for d in range(D) if d not in u_idx]
    mean = torch.zeros(*x.shape[:-1], D, dtype=F64)
    mean[..., u_idx] = mean_u
    mean[..., k_idx] = x
    cov = torch.zeros(D, D, dtype=F64)
    cov[_ix(u_idx, u_idx)] = cov_u
    return mean, cov


def _ix(a, b):
    return (torch.tensor(a)[:, None], torch.tensor(b)[None, :])


@pytest.mark.parametrize(("u_idx", "eig"), [([0], False), ([0], True), ([0, 2], True), ([3, 1], True)])
@pytest.mark.parametrize("kind", ["exact", "vfe", "fitc"])
def test_partial_moments_equal_full_moments_with_a_known_block(kind, u_idx, eig, monkeypatch):
    """One uncertain dim factors Q_u by the closed-form series; with ``eig`` (forced for one dim,
    always for several, and for beliefs wide against the lengthscale) by its eigendecomposition."""
    if eig and len(u_idx) == 1:
        monkeypatch.setattr(M, "SERIES_TERMS_MAX", 0)
    D, E = 4, 3
    gp = random_gp(D, E, kind, True, seed=13)
    g = torch.Generator().manual_seed(14)
    Du, Dk = len(u_idx), D - len(u_idx)
    mean_u = 0.5 * torch.randn(Du, generator=g, dtype=F64)
    Ru = 0.6 * torch.randn(Du, Du, generator=g, dtype=F64)
    cov_u = Ru @ Ru.T
    x = torch.randn(5, 2, Dk, generator=g, dtype=F64)
    pm = gp.partial_moments(mean_u, cov_u, u_idx)
    out = pm(x)
    mean, cov = _assemble(mean_u, cov_u, x, u_idx, D)
    ref = gp.moments(mean, cov)
    assert out.mean.shape == (5, 2, E) and out.cov.shape == (5, 2, E, E) and out.cross_cov.shape == (5, 2, Du, E)
    tol = roundoff_scale(gp, mean[0, 0], cov)
    assert float((out.mean - ref.mean).abs().max()) <= tol
    assert float((out.cov - ref.cov).abs().max()) <= tol
    assert float((out.cross_cov - ref.cross_cov[..., u_idx, :]).abs().max()) <= tol
    # a single known input, and numpy input
    one = pm(x[0, 0].numpy())
    assert one.mean.shape == (E,) and float((one.cov - ref.cov[0, 0]).abs().max()) <= tol
    # the low-rank factor used for beta^T diag(k) Q diag(k) beta reproduces Q to rounding
    Qmax = float(pm.Q_u.abs().max())
    assert float((pm.FQ_u.T @ pm.FQ_u - pm.Q_u).abs().max()) <= 1e-12 * Qmax


def test_partial_moments_are_differentiable_in_the_known_inputs():
    D, E = 3, 2
    gp = random_gp(D, E, "fitc", True, seed=15, N=12, U=6)
    pm = gp.partial_moments(torch.tensor([0.2], dtype=F64), torch.tensor([[0.3]], dtype=F64), [0])
    x = torch.tensor([[0.1, -0.4], [0.7, 0.2]], dtype=F64, requires_grad=True)
    # same finite-difference error budget as test_moments_gradients_equal_finite_differences
    assert torch.autograd.gradcheck(lambda x_: tuple(pm(x_)), (x,), eps=1e-6, atol=1e-8, rtol=1e-6)


def test_bad_input_covariances_and_shapes_are_rejected():
    D = 2
    gp = random_gp(D, 2, "exact", False, seed=16)
    mu = torch.zeros(D, dtype=F64)
    with pytest.raises(NotPSDError):
        gp.moments(mu, torch.tensor([[1.0, 0.0], [0.0, -0.5]], dtype=F64))
    with pytest.raises(NotPSDError):
        gp.moments(mu, torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=F64))
    with pytest.raises(NotPSDError):
        gp.moments(mu, torch.tensor([[1.0, 0.3], [0.0, 1.0]], dtype=F64))  # not symmetric
    with pytest.raises(NonFiniteError):
        gp.moments(torch.tensor([float("nan"), 0.0], dtype=F64), torch.eye(D, dtype=F64))
    with pytest.raises(ShapeError):
        gp.moments(torch.zeros(3, dtype=F64), torch.eye(D, dtype=F64))
    with pytest.raises(ShapeError):
        gp.moments(mu, torch.eye(3, dtype=F64))
    with pytest.raises(NotPSDError):
        gp.partial_moments([0.0], [[-1.0]], [0])
    pm = gp.partial_moments([0.0], [[1.0]], [0])
    with pytest.raises(ShapeError):
        pm(torch.zeros(4, 2, dtype=F64))  # one known dim, not two


@pytest.mark.parametrize("dense", [False, True], ids=["series", "dense"])
@pytest.mark.parametrize("dim", [0, 2])
@pytest.mark.parametrize("kind", ["exact", "vfe", "fitc"])
def test_scalar_belief_moments_equal_full_moments(kind, dim, dense, monkeypatch):
    """The one-uncertain-dim filter form (centred covariance, series or dense) equals gp.moments
    with a zero known block, to the same rounding bound, from a point belief to one wider than
    the lengthscale."""
    from bayesense.models import moments as M

    if dense:
        monkeypatch.setattr(M, "SERIES_TERMS_MAX", 1)  # every call takes the dense U x U form
    D, E = 3, 4
    gp = random_gp(D, E, kind, True, seed=21)
    g = torch.Generator().manual_seed(22)
    for var in (0.0, 1e-6, 0.05, 0.8, 9.0):
        mu = float(0.5 * torch.randn((), generator=g, dtype=F64))
        x = torch.randn(D - 1, generator=g, dtype=F64)
        mean = torch.empty(D, dtype=F64)
        mean[dim] = mu
        mean[[j for j in range(D) if j != dim]] = x
        cov = torch.zeros(D, D, dtype=F64)
        cov[dim, dim] = var
        ref = gp.moments(mean, cov)
        out = M.scalar_belief_moments(gp, mu, var, x, dim=dim)
        tol = roundoff_scale(gp, mean, cov)
        assert out.mean.shape == (E,) and out.cov.shape == (E, E) and out.cross_cov.shape == (1, E)
        assert float((out.mean - ref.mean).abs().max()) <= tol
        assert float((out.cov - ref.cov).abs().max()) <= tol
        assert float((out.cross_cov[0] - ref.cross_cov[dim]).abs().max()) <= tol
    with pytest.raises(ShapeError):
        M.scalar_belief_moments(gp, 0.0, 1.0, torch.zeros(D, dtype=F64))



@pytest.mark.parametrize(("u_idx", "eig"), [([0], False), ([0], True), ([0, 2], True)])
@pytest.mark.parametrize("kind", ["exact", "fitc"])
def test_partial_moments_jet_equals_the_autograd_jacobian(kind, u_idx, eig, monkeypatch):
    """``jet``'s closed-form derivatives along each known input equal autograd through ``__call__``
    (the same closed form differentiated another way), and its moments equal ``__call__``'s."""
    if eig:
        monkeypatch.setattr(M, "SERIES_TERMS_MAX", 0)
    D, E = 4, 3
    gp = random_gp(D, E, kind, True, seed=21)
    g = torch.Generator().manual_seed(22)
    Du, Dk = len(u_idx), D - len(u_idx)
    Ru = 0.6 * torch.randn(Du, Du, generator=g, dtype=F64)
    pm = gp.partial_moments(0.5 * torch.randn(Du, generator=g, dtype=F64), Ru @ Ru.T, u_idx)
    x = 1.5 * torch.randn(7, Dk, generator=g, dtype=F64)
    mo, d_mean, d_cov, d_cross = pm.jet(x)
    ref = pm(x)
    for a, b in zip(mo, ref, strict=True):  # the same products, batched differently
        torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-15)
    assert d_mean.shape == (7, Dk, E) and d_cov.shape == (7, Dk, E, E) and d_cross.shape == (7, Dk, Du, E)
    # jet_np (the optimizer's inner loop, in numpy): the same arithmetic, rounding aside
    for got, want in zip(pm.jet_np(x.numpy()), (mo.mean, mo.cov, mo.cross_cov, d_mean, d_cov, d_cross), strict=True):
        assert got.shape == want.shape
        assert float(np.abs(got - want.numpy()).max()) <= 1e-12 * float(want.abs().max())
    for got, field in ((d_mean, "mean"), (d_cov, "cov"), (d_cross, "cross_cov")):
        J = torch.autograd.functional.jacobian(lambda z, f=field: getattr(pm(z), f), x)  # (7, ..., 7, Dk)
        per = torch.stack([J[b, ..., b, :] for b in range(7)]).movedim(-1, 1)  # (7, Dk, ...)
        # two evaluations of one closed form: rounding relative to the largest derivative
        assert float((got - per).abs().max()) <= 1e-10 * float(per.abs().max())
    with pytest.raises(ShapeError):
        pm.jet(torch.zeros(3, Dk + 1, dtype=F64))


def test_partial_moments_with_every_dim_uncertain():
    """Dk = 0 (no known inputs): the moments are the full moments at the belief, and ``jet`` has
    no derivatives to give."""
    D, E = 2, 3
    gp = random_gp(D, E, "fitc", True, seed=23)
    mean = torch.tensor([0.1, -0.3], dtype=F64)
    cov = torch.tensor([[0.3, 0.05], [0.05, 0.2]], dtype=F64)
    pm = gp.partial_moments(mean, cov, [0, 1])
    x = torch.zeros(4, 0, dtype=F64)
    out = pm(x)
    ref = gp.moments(mean, cov)
    tol = roundoff_scale(gp, mean, cov)
    assert out.mean.shape == (4, E) and out.cross_cov.shape == (4, D, E)
    assert float((out.mean - ref.mean).abs().max()) <= tol
    assert float((out.cov - ref.cov).abs().max()) <= tol
    assert float((out.cross_cov - ref.cross_cov).abs().max()) <= tol
    mo, d_mean, d_cov, d_cross = pm.jet(x)
    assert d_mean.shape == (4, 0, E) and d_cov.shape == (4, 0, E, E) and d_cross.shape == (4, 0, D, E)
    torch.testing.assert_close(mo.cov, out.cov, rtol=1e-13, atol=1e-15)
