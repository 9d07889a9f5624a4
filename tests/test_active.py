"""Tests of bayesense.active: Gaussian mutual information, the action optimizer, the strategies.

Reference answers (STYLE.md, habit 7):

* ``gaussian_mi`` equals 1/2 log det Sigma - 1/2 log det(Sigma - C S^-1 C^T) computed densely, and
  the entropy form 1/2 (log det Sigma + log det S - log det J) of the joint covariance J;
  for y = A theta + eps it equals the closed form 1/2 log det(I + Sigma A^T R^-1 A);
* ``InformationObjective(gp, mu, Sigma)(x)`` equals ``gaussian_mi`` on
  ``gp.moments([mu, x], blockdiag(Sigma, 0))``; its gradient equals central differences;
* ``optimize_action`` finds the known maximizer of analytic objectives, never returns less than
  the best scored start, stays in the box, and reaches >= 99 % of a dense-grid maximum of the MI;
* strategies: step 1 is (0.5 Hz, 0 deg); random is uniform (KS test, mean within 4 SE); grid
  and frequency follow their definitions.

Tolerances. Dense vs Cholesky log-determinants: both backward stable, so they differ by at most
~ c n eps cond(J) (Higham, Ch. 10); we use c = 50. Partial vs full moments: the same sums of U^2
terms evaluated in another order differ by <= U eps sum|terms| (Higham, Ch. 4); propagated to the
MI through its gradient in (C, S) (``mi_roundoff_tol``). Finite differences: Richardson, the error
of D(h/2) is ~ |D(h) - D(h/2)| / 3, plus round-off ~ eps |f| / h.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats

from bayesense.active import (
    ActionBox,
    ActiveStrategy,
    FrequencyStrategy,
    GridStrategy,
    InformationObjective,
    RandomStrategy,
    gaussian_mi,
    make_strategy,
    optimize_action,
    scoring_grid_for,
)
from bayesense.active.optimize import SCORE_PARTS, _start_indices
from bayesense.errors import ConfigError, NonFiniteError, OutOfDomainError, ShapeError
from bayesense.experiments.viscosity import BOX, FIRST_ACTION
from bayesense.gaussian import Gaussian
from bayesense.models import GP, GPHyper, build_params
from test_experiments_viscosity import viscosity_gp

F64 = torch.float64
EPS = torch.finfo(F64).eps


@pytest.fixture(scope="module")
def gp():
    return viscosity_gp()


def random_joint(Du, E, seed):
    """Blocks (Sigma, C, S) of a random positive definite joint covariance J of (theta, y), and J."""
    g = torch.Generator().manual_seed(seed)
    G = torch.randn(Du + E, Du + E, generator=g, dtype=F64)
    J = G @ G.T + 0.3 * torch.eye(Du + E, dtype=F64)
    return J[:Du, :Du], J[:Du, Du:], J[Du:, Du:], J


def dense_mi(Sigma, C, S):
    post = Sigma - C @ torch.linalg.inv(S) @ C.T
    return 0.5 * torch.logdet(Sigma) - 0.5 * torch.logdet(post)


def logdet_tol(J, value=1.0):
    return 50 * J.shape[-1] * EPS * float(torch.linalg.cond(J)) * max(1.0, abs(float(value)))


# ------------------------------------------------------------------------------------------------
# gaussian_mi
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("Du", [1, 2])
@pytest.mark.parametrize("E", [1, 3, 11])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gaussian_mi_equals_dense_log_det(Du, E, seed):
    Sigma, C, S, J = random_joint(Du, E, seed)
    got = gaussian_mi(Sigma, C, S)
    ref = dense_mi(Sigma, C, S)
    ent = 0.5 * (torch.logdet(Sigma) + torch.logdet(S) - torch.logdet(J))  # I = H(theta) + H(y) - H(theta, y)
    tol = logdet_tol(J, ref)
    assert got.shape == ()
    assert float(got) == pytest.approx(float(ref), abs=tol)
    assert float(got) == pytest.approx(float(ent), abs=tol)
    assert float(got) > 0


@pytest.mark.parametrize("Du", [1, 2])
def test_gaussian_mi_linear_gaussian_closed_form(Du):
    """theta ~ N(m, P), y = A theta + eps, eps ~ N(0, R): I = 1/2 log det(I + P A^T R^-1 A)."""
    E = 4
    g = torch.Generator().manual_seed(10 + Du)
    Gp = torch.randn(Du, Du, generator=g, dtype=F64)
    P = Gp @ Gp.T + 0.5 * torch.eye(Du, dtype=F64)
    A = torch.randn(E, Du, generator=g, dtype=F64)
    Gr = torch.randn(E, E, generator=g, dtype=F64)
    R = Gr @ Gr.T + 0.2 * torch.eye(E, dtype=F64)
    C = P @ A.T
    S = A @ P @ A.T + R
    ref = 0.5 * torch.logdet(torch.eye(Du, dtype=F64) + P @ A.T @ torch.linalg.solve(R, A))
    J = torch.cat([torch.cat([P, C], 1), torch.cat([C.T, S], 1)], 0)
    assert float(gaussian_mi(P, C, S)) == pytest.approx(float(ref), abs=logdet_tol(J, ref))


def test_gaussian_mi_small_information_is_accurate():
    """Scalar theta, one output: I = 1/2 log1p(a^2 P / r); relative accuracy where 1 - x loses digits."""
    P, r = torch.tensor([[0.7]], dtype=F64), 0.3
    for a in (1e-9, 1e-6, 1e-3, 1.0, 30.0):
        C = P * a
        S = torch.tensor([[a * a * 0.7 + r]], dtype=F64)
        ref = 0.5 * math.log1p(a * a * 0.7 / r)
        # two triangular solves, a square and log1p: a handful of roundings, each <= eps relative
        assert float(gaussian_mi(P, C, S)) == pytest.approx(ref, rel=16 * EPS)


def test_gaussian_mi_batched_equals_loop():
    items = [random_joint(2, 3, s) for s in range(6)]
    Sig = torch.stack([it[0] for it in items]).reshape(2, 3, 2, 2)
    C = torch.stack([it[1] for it in items]).reshape(2, 3, 2, 3)
    S = torch.stack([it[2] for it in items]).reshape(2, 3, 3, 3)
    got = gaussian_mi(Sig, C, S).reshape(-1)
    for k, (s, c, ss, J) in enumerate(items):
        assert float(got[k]) == pytest.approx(float(gaussian_mi(s, c, ss)), abs=logdet_tol(J))
    # a batch of actions against one belief (the optimizer's case): broadcast belief_cov
    one = gaussian_mi(items[0][0], C, S)
    assert one.shape == (2, 3)
    Cf, Sf = C.reshape(6, 2, 3), S.reshape(6, 3, 3)
    for k, (_, _, _, J) in enumerate(items):
        ref = float(gaussian_mi(items[0][0], Cf[k], Sf[k]))
        assert float(one.reshape(-1)[k]) == pytest.approx(ref, abs=logdet_tol(J))


def test_gaussian_mi_zero_information():
    Sigma, _, S, _ = random_joint(2, 3, 0)
    assert float(gaussian_mi(Sigma, torch.zeros(2, 3, dtype=F64), S)) == 0.0


# ------------------------------------------------------------------------------------------------
# InformationObjective
# ------------------------------------------------------------------------------------------------
def random_gp_2theta(seed=4):
    """A GP over [theta1, theta2, f, phi] (2-D hidden parameter), via build_params on random data."""
    g = torch.Generator().manual_seed(seed)
    N, D, E = 40, 4, 3
    X = torch.randn(N, D, generator=g, dtype=F64)
    W = torch.randn(D, E, generator=g, dtype=F64)
    Y = torch.sin(1.5 * X @ W) + 0.1 * torch.randn(N, E, generator=g, dtype=F64)
    hyp = GPHyper(0.6 + torch.rand(D, generator=g, dtype=F64), torch.tensor(1.1, dtype=F64),
                  torch.tensor(0.05, dtype=F64), torch.zeros(E, dtype=F64))
    return GP(build_params(X, Y, hyp, "fitc", torch.randn(12, D, generator=g, dtype=F64)))


def full_moment_mi(gp, mu, Sigma, x):
    """gaussian_mi on gp.moments([mu, x], blockdiag(Sigma, 0)) for each action row of ``x``."""
    Du = mu.shape[0]
    D = gp.input_dim
    cov = torch.zeros(D, D, dtype=F64)
    cov[:Du, :Du] = Sigma
    out = []
    for xi in x:
        mo = gp.moments(torch.cat([mu, xi]), cov)
        out.append(gaussian_mi(Sigma, mo.cross_cov[:Du], mo.cov))
    return torch.stack(out)


def mi_roundoff_tol(obj: InformationObjective, x: torch.Tensor) -> torch.Tensor:
    """Bound on |MI(partial moments) - MI(full moments)| from re-ordered sums (see module doc)."""
    pm = obj.partial
    p = pm.gp.params
    U = p.num_support
    gamma = 10 * U * EPS
    tols = []
    for xi in x:
        m = obj.moments(xi)
        C = m.cross_cov.detach().clone().requires_grad_(True)
        S = m.cov.detach().clone().requires_grad_(True)
        gC, gS = torch.autograd.grad(gaussian_mi(obj.belief_cov, C, S), (C, S))
        diff = (xi - pm.Zk) / pm.lsk
        kx = torch.exp(-0.5 * diff.pow(2).sum(-1))
        bk = (kx.unsqueeze(-1) * p.beta).abs()
        mt = (pm.q_u * kx) @ p.beta
        scale_S = bk.T @ pm.Q_u.abs() @ bk + mt.abs().unsqueeze(-1) * mt.abs() + (
            p.signal_var + (kx @ pm.BQ_u.abs() @ kx) + p.noise_var)
        scale_C = pm.Cproj.abs() @ ((pm.q_u * kx).unsqueeze(-1) * p.beta.abs())
        tols.append(gamma * ((gS.abs() * scale_S).sum() + (gC.abs() * scale_C).sum()))
    return torch.stack(tols)


def test_objective_equals_full_moments_scalar_theta(gp):
    g = torch.Generator().manual_seed(0)
    x = BOX.from_unit(torch.rand(7, 2, generator=g, dtype=F64))
    for mu, var in ((1.5, 0.7), (0.3, 0.2), (3.0, 0.01)):
        mu_t, Sig = torch.tensor([mu], dtype=F64), torch.tensor([[var]], dtype=F64)
        obj = InformationObjective(gp, mu_t, Sig)
        got = obj(x)
        ref = full_moment_mi(gp, mu_t, Sig, x)
        assert got.shape == (7,)
        assert torch.all((got - ref).abs() <= mi_roundoff_tol(obj, x)), (got - ref)
        assert torch.all(got > 0)


def test_objective_equals_full_moments_2d_theta():
    gp2 = random_gp_2theta()
    mu = torch.tensor([0.2, -0.4], dtype=F64)
    Sig = torch.tensor([[0.5, 0.2], [0.2, 0.3]], dtype=F64)
    obj = InformationObjective(gp2, mu, Sig)
    x = torch.tensor([[0.1, 0.3], [-1.0, 0.8], [1.2, -0.5]], dtype=F64)
    got = obj(x)
    ref = full_moment_mi(gp2, mu, Sig, x)
    assert torch.all((got - ref).abs() <= mi_roundoff_tol(obj, x)), (got - ref)
    # the uncertain dims need not come first: the same GP with its inputs ordered [f, φ, θ1, θ2]
    perm = [2, 3, 0, 1]
    gp_perm = gp2.with_params(support=gp2.params.support[:, perm], lengthscale=gp2.params.lengthscale[perm])
    obj_perm = InformationObjective(gp_perm, mu, Sig, uncertain_dims=[2, 3])
    assert torch.all((obj_perm(x) - got).abs() <= 2 * mi_roundoff_tol(obj, x)), obj_perm(x) - got


def _fd_check(f, u0, noise, h=1e-3):
    """Compare autograd and Richardson central differences of scalar ``f`` at ``u0``.

    ``noise`` bounds the evaluation error of ``f`` near ``u0``; the Richardson combination
    (4 D(h/2) - D(h)) / 3 amplifies it by at most 3 / h, and its truncation error is far below the
    error estimate |D(h) - D(h/2)| of D(h/2).
    """
    u = u0.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(f(u), u)
    for d in range(u0.shape[0]):
        e = torch.zeros_like(u0)
        e[d] = 1.0
        with torch.no_grad():
            D1 = (f(u0 + h * e) - f(u0 - h * e)) / (2 * h)
            D2 = (f(u0 + h / 2 * e) - f(u0 - h / 2 * e)) / h
        rich = (4 * D2 - D1) / 3
        tol = abs(float(D1 - D2)) + 3 * noise / h
        assert float(g[d]) == pytest.approx(float(rich), abs=tol), (d, float(g[d]), float(rich), tol)


def test_objective_gradient_equals_finite_differences(gp):
    for mu, var in ((1.5, 0.7), (0.3, 0.2)):
        obj = InformationObjective(gp, [mu], [[var]])
        for u0 in ([0.27, 0.61], [0.05, 0.93], [0.8, 0.4]):
            u0 = torch.tensor(u0, dtype=F64)
            noise = float(mi_roundoff_tol(obj, BOX.from_unit(u0).unsqueeze(0))[0])
            _fd_check(lambda u, obj=obj: obj(BOX.from_unit(u)), u0, noise)
    gp2 = random_gp_2theta()
    obj2 = InformationObjective(gp2, [0.2, -0.4], [[0.5, 0.2], [0.2, 0.3]])
    x0 = torch.tensor([0.1, 0.3], dtype=F64)
    _fd_check(lambda x: obj2(x), x0, float(mi_roundoff_tol(obj2, x0.unsqueeze(0))[0]))


def _autograd_value_and_grad(obj, x):
    u = x.clone().requires_grad_(True)
    v = obj(u)
    (g,) = torch.autograd.grad(v.sum(), u)
    return v.detach(), g


def test_objective_value_and_grad_equal_autograd(gp):
    """The closed-form gradient the optimizer steps with equals autograd through ``__call__`` (one
    closed form differentiated two ways: rounding, relative to the largest derivative per dim),
    for scalar θ and for a 2-D θ; the value is ``__call__``'s."""
    g = torch.Generator().manual_seed(5)
    x = BOX.from_unit(torch.rand(30, 2, generator=g, dtype=F64))
    x[:2] = torch.tensor([BOX.lower, BOX.upper], dtype=F64)
    cases = [(InformationObjective(gp, [mu], [[var]]), x) for mu, var in ((1.5, 0.7), (0.3, 0.2), (3.0, 0.01))]
    gp2 = random_gp_2theta()
    cases.append((InformationObjective(gp2, [0.2, -0.4], [[0.5, 0.2], [0.2, 0.3]]),
                  torch.randn(20, 2, generator=g, dtype=F64)))
    for obj, xs in cases:
        v_ref, g_ref = _autograd_value_and_grad(obj, xs)
        v, gr = obj.value_and_grad(xs)
        torch.testing.assert_close(v, v_ref, rtol=1e-13, atol=0)
        assert float(((gr - g_ref).abs() / g_ref.abs().amax(0)).max()) <= 1e-8


def test_objective_rejects_bad_beliefs(gp):
    with pytest.raises(NonFiniteError):
        InformationObjective(gp, [float("nan")], [[0.5]])
    with pytest.raises(ValueError):  # NotPSDError
        InformationObjective(gp, [1.0], [[-0.5]])


# ------------------------------------------------------------------------------------------------
# ActionBox
# ------------------------------------------------------------------------------------------------
def test_box_unit_map_grid_and_validation():
    x = torch.tensor([[0.3, -25.0], [1.1, 25.0], [0.7, 0.0]], dtype=F64)
    torch.testing.assert_close(BOX.to_unit(x), torch.tensor([[0, 0], [1, 1], [0.5, 0.5]], dtype=F64))
    torch.testing.assert_close(BOX.from_unit(BOX.to_unit(x)), x, rtol=0, atol=4 * EPS * 25)
    G = BOX.grid((3, 5))
    assert G.shape == (15, 2)
    assert set(G[:, 0].tolist()) == set(torch.linspace(0.3, 1.1, 3, dtype=F64).tolist())
    assert set(G[:, 1].tolist()) == {-25.0, -12.5, 0.0, 12.5, 25.0}
    assert BOX.validate([1.1, 25.0]).shape == (2,)
    with pytest.raises(OutOfDomainError, match="frequency"):
        BOX.validate([1.2, 0.0])
    with pytest.raises(OutOfDomainError, match="angle"):
        BOX.validate([[0.5, 0.0], [0.5, -30.0]])
    with pytest.raises(ShapeError):
        BOX.validate([0.5, 0.0, 1.0])
    with pytest.raises(NonFiniteError):
        BOX.validate([float("nan"), 0.0])


# ------------------------------------------------------------------------------------------------
# optimize_action
# ------------------------------------------------------------------------------------------------
def bump(c, w):
    c, w = torch.tensor(c, dtype=F64), torch.tensor(w, dtype=F64)
    return lambda x: torch.exp(-0.5 * (((x - c) / w) ** 2).sum(-1))


def inside(box: ActionBox, x) -> bool:
    return bool(((x >= box.lo()) & (x <= box.hi())).all())


def test_optimize_interior_bump():
    """Known maximizer c inside the box. Adam's steps in the unit cube are ~lr, so the stopping
    rule (no gain for 5 steps) resolves the maximizer to within lr per unit coordinate."""
    c, w = (0.77, 7.3), (0.15, 15.0)
    f = bump(c, w)
    res = optimize_action(f, BOX, time_cap_s=math.inf, lr=0.03)
    uc = BOX.to_unit(torch.tensor(c, dtype=F64))
    assert float((BOX.to_unit(res.x) - uc).abs().max()) <= 0.03
    # value within the quadratic model of that resolution: 1 - f <= 1/2 sum((lr*span/w)^2)
    span = BOX.hi() - BOX.lo()
    assert res.value >= 1 - 0.5 * float(((0.03 * span / torch.tensor(w, dtype=F64)) ** 2).sum())
    assert res.value == pytest.approx(float(f(res.x)), rel=4 * EPS)
    assert res.value >= res.start_value and inside(BOX, res.x)
    assert res.stopped_by in ("converged", "max_iters")


def test_optimize_maximum_on_the_boundary():
    """Separable bump centred outside the box in f: the maximizer is (1.1 Hz, phi_c) on the edge."""
    f = bump((1.3, -10.0), (0.15, 15.0))
    res = optimize_action(f, BOX, time_cap_s=math.inf)
    assert float(res.x[0]) == BOX.upper[0]  # projected exactly onto the face
    assert abs(float(res.x[1]) + 10.0) <= 0.03 * 50.0
    best = float(f(torch.tensor([1.1, -10.0], dtype=F64)))
    assert best * (1 - 0.5 * (0.03 * 50 / 15) ** 2) <= res.value <= best
    # a linear objective: the corner
    lin = optimize_action(lambda x: x[..., 0] / 0.8 + x[..., 1] / 50.0, BOX, time_cap_s=math.inf)
    assert lin.x.tolist() == [1.1, 25.0]


@pytest.mark.parametrize("seed", [None, 7])
def test_optimize_anytime_with_no_time(seed):
    """A zero time cap returns the best point of the scoring's first part: every SCORE_PARTS-th
    point of the grid (and random points), a coarse cover of the box."""
    f = bump((0.77, 7.3), (0.15, 15.0))
    gen = None if seed is None else torch.Generator().manual_seed(seed)
    res = optimize_action(f, BOX, time_cap_s=0.0, grid_points=5, n_random=9, generator=gen)
    u = BOX.to_unit(BOX.grid(5))  # the scored points, exactly as the optimizer forms them
    if seed is not None:
        u = torch.cat([u, torch.rand(9, 2, generator=torch.Generator().manual_seed(seed), dtype=F64)])
    cand = BOX.from_unit(u)[::SCORE_PARTS]
    vals = f(cand)
    assert res.stopped_by == "time_cap" and res.iterations == 0
    assert res.evaluations == cand.shape[0]
    assert res.value == res.start_value == float(vals.max()) == float(f(res.x))
    assert res.x.tolist() == cand[int(vals.argmax())].tolist()


def _fake_clock(monkeypatch, step_s: float):
    """Make optimize's clock advance by ``step_s`` at every reading (deterministic time)."""
    import bayesense.active.optimize as opt

    now = [0.0]

    def clock():
        now[0] += step_s
        return now[0]

    monkeypatch.setattr(opt.time, "perf_counter", clock)


def test_optimize_time_cap_stops_the_ascent_and_returns_the_best_seen(monkeypatch):
    """With a clock that advances 1 ms per reading, a 10 ms cap is hit after a known number of
    steps: the result is the best value seen up to then, never below the best start, and equal to
    an uncapped search stopped by max_iters at that step."""
    f = bump((0.77, 7.3), (0.15, 15.0))
    kw = dict(grid_points=5, n_random=0, lr=0.005, tol=0.0, patience=10**6)
    _fake_clock(monkeypatch, 1e-3)
    res = optimize_action(f, BOX, time_cap_s=0.010, **kw)
    assert res.stopped_by == "time_cap"
    assert res.evaluations == 25 + min(8, 25) * res.iterations
    # readings: t0 = 1 ms (deadline 11 ms), two in the scoring (2, 3 ms), one before each step
    # (4, 5, ... ms): the check before an 8th step reads 11 ms, so 7 steps
    assert res.iterations == 7
    ref = optimize_action(f, BOX, time_cap_s=math.inf, max_iters=res.iterations, **kw)
    assert ref.stopped_by == "max_iters"
    assert res.value == ref.value and res.x.tolist() == ref.x.tolist()
    assert res.value >= res.start_value


def test_optimize_time_cap_bounds_the_scoring(monkeypatch):
    """A clock that jumps past the cap at the scoring's first part leaves the other parts unscored:
    the best of the first part is returned."""
    f = bump((0.77, 7.3), (0.15, 15.0))
    _fake_clock(monkeypatch, 1.0)
    res = optimize_action(f, BOX, time_cap_s=1.5, grid_points=9, n_random=0)
    first = BOX.from_unit(BOX.to_unit(BOX.grid(9)))[::SCORE_PARTS]  # as the optimizer forms them
    assert res.stopped_by == "time_cap" and res.iterations == 0 and res.evaluations == first.shape[0]
    assert res.value == float(f(first).max())


def test_optimize_time_cap_must_be_a_nonnegative_number():
    f = bump((0.77, 7.3), (0.15, 15.0))
    for bad in (-0.1, math.nan):
        with pytest.raises(ConfigError, match="time_cap_s"):
            optimize_action(f, BOX, time_cap_s=bad)


def test_optimize_never_worse_than_its_starts_and_stays_in_box(gp):
    g = torch.Generator().manual_seed(1)
    objs = [bump((0.2, 30.0), (0.3, 10.0)), bump((0.5, 0.0), (0.02, 2.0)),
            InformationObjective(gp, [1.5], [[0.7]]), InformationObjective(gp, [2.9], [[0.05]])]
    for f in objs:
        for iters in (0, 1, 3, 60):
            res = optimize_action(f, BOX, time_cap_s=math.inf, max_iters=iters, generator=g)
            assert res.value >= res.start_value
            assert inside(BOX, res.x)
            assert res.iterations <= iters


@pytest.mark.parametrize(("mu", "var"), [(1.5, 0.7), (0.3, 0.2)])
def test_optimize_mi_reaches_99_percent_of_dense_grid(gp, mu, var):
    obj = InformationObjective(gp, [mu], [[var]])
    grid = BOX.grid(101)
    with torch.no_grad():
        grid_max = float(obj(grid).max())
    res = optimize_action(obj, BOX, time_cap_s=math.inf, generator=torch.Generator().manual_seed(0))
    assert res.value >= 0.99 * grid_max
    assert res.value == pytest.approx(float(obj(res.x.unsqueeze(0))[0]), rel=1e-12)
    assert inside(BOX, res.x)


def test_optimize_matches_torch_adam():
    """The written-out Adam equals torch.optim.Adam on the same starts (another implementation)."""
    f = bump((0.77, 7.3), (0.15, 15.0))
    n_iter = 4
    res = optimize_action(f, BOX, time_cap_s=math.inf, max_iters=n_iter + 1, tol=0.0, n_starts=3, lr=0.03)
    cand = BOX.to_unit(BOX.grid(8))
    vals = f(BOX.from_unit(cand))
    u = cand[torch.topk(vals, 3).indices].clone().requires_grad_(True)
    opt = torch.optim.Adam([u], lr=0.03)
    best = float(vals.max())
    for _ in range(n_iter + 1):
        opt.zero_grad()
        v = f(BOX.from_unit(u))
        best = max(best, float(v.detach().max()))
        (-v.sum()).backward()
        opt.step()
        with torch.no_grad():
            u.clamp_(0.0, 1.0)
    assert res.value == pytest.approx(best, rel=1e-12)


def test_optimize_halving_climbs_a_crest_narrower_than_a_step():
    """A crest 0.006 wide (0.6 of Adam's first steps), slanted across both dims and rising along
    its length to 1.3 at (0.73, 1): with a fixed step the starts oscillate across it and the
    search stalls below 99 % of the maximum; one halving of the step on the stall (the default)
    reaches 99.5 %."""
    box = ActionBox((0.0, 0.0), (1.0, 1.0))

    def f(x):
        d = x[..., 0] - 0.43 - 0.3 * x[..., 1]
        return (0.3 * torch.exp(-(d / 0.1) ** 2) + torch.exp(-(d / 0.006) ** 2)) * (0.8 + 0.2 * x[..., 1])

    top = 1.3
    fixed = optimize_action(f, box, grid_points=(9, 5), halvings=0, time_cap_s=math.inf)
    halved = optimize_action(f, box, grid_points=(9, 5), time_cap_s=math.inf)
    assert fixed.value < 0.99 * top  # the stall the halving is for
    assert halved.value >= 0.995 * top
    assert halved.value <= top * (1 + 1e-12) and halved.iterations > fixed.iterations


def test_scoring_grid_aligns_with_evenly_spaced_crease_nodes(gp):
    """With the nodes of a piecewise-linear field, each dim gets the smallest size >= the
    lengthscale rule's whose points include every node; uneven or partial node sets are ignored."""
    base = scoring_grid_for(gp, BOX)
    nodes = tuple(torch.linspace(lo, hi, 13, dtype=F64) for lo, hi in zip(BOX.lower, BOX.upper, strict=True))
    shape = scoring_grid_for(gp, BOX, align=nodes)
    grid = BOX.grid(shape)
    for d, (n, b) in enumerate(zip(shape, base, strict=True)):
        assert (n - 1) % 12 == 0 and b <= n < b + 12
        coords = torch.unique(grid[:, d])
        assert coords.numel() == n
        assert float((coords[:, None] - nodes[d][None, :]).abs().min(0).values.max()) <= 1e-12 * (BOX.upper[d] - BOX.lower[d])
    assert shape != base  # the case is not trivial: 13 nodes are not on the unaligned grid
    uneven = nodes[0].clone()
    uneven[5] += 0.01
    partial = torch.linspace(BOX.lower[1], 0.5 * (BOX.lower[1] + BOX.upper[1]), 7, dtype=F64)
    assert scoring_grid_for(gp, BOX, align=(uneven, partial)) == base
    assert scoring_grid_for(gp, BOX, align=(None, nodes[1])) == (base[0], shape[1])
    with pytest.raises(ShapeError, match="one entry per action dim"):
        scoring_grid_for(gp, BOX, align=(nodes[0],))


def test_active_search_uses_the_objectives_crease_nodes(gp, monkeypatch):
    """ActiveStrategy.search passes an objective's ``crease_nodes`` to the scoring grid."""
    import bayesense.active.strategies as S

    nodes = tuple(torch.linspace(lo, hi, 13, dtype=F64) for lo, hi in zip(BOX.lower, BOX.upper, strict=True))
    obj = InformationObjective(gp, [0.3], [[0.2]])
    seen = {}

    def spy(objective, box, **kw):
        seen.update(kw)
        return optimize_action(objective, box, **kw)

    monkeypatch.setattr(S, "optimize_action", spy)
    strat = ActiveStrategy(BOX, FIRST_ACTION, 20, gp=gp, time_cap_s=math.inf)
    strat.search(obj, None)
    assert tuple(seen["grid_points"]) == scoring_grid_for(gp, BOX)
    obj.crease_nodes = nodes
    strat.search(obj, None)
    assert tuple(seen["grid_points"]) == scoring_grid_for(gp, BOX, align=nodes) != scoring_grid_for(gp, BOX)


# ------------------------------------------------------------------------------------------------
# strategies
# ------------------------------------------------------------------------------------------------
def _belief():
    return Gaussian(torch.tensor([1.5], dtype=F64), torch.tensor([[1.0]], dtype=F64))


@pytest.mark.parametrize("name", ["active", "random", "grid", "frequency"])
def test_step_one_is_the_normalization_action(gp, name):
    s = make_strategy(name, BOX, FIRST_ACTION, 20, gp=gp)
    sel = s.select(1, _belief(), torch.Generator().manual_seed(0))
    assert sel.action.tolist() == [0.5, 0.0]
    assert sel.select_ms >= 0


def test_random_strategy_is_uniform_over_the_box():
    s = RandomStrategy(BOX, FIRST_ACTION, 20)
    g = torch.Generator().manual_seed(123)
    n = 2000
    X = torch.stack([s.select(2 + k % 19, _belief(), g).action for k in range(n)])
    assert inside(BOX, X)
    U = BOX.to_unit(X).numpy()
    for d in range(2):
        # fixed seed: deterministic; the threshold is the false-alarm rate of a true uniform
        assert stats.kstest(U[:, d], "uniform").pvalue > 1e-3
        se = 1 / math.sqrt(12 * n)
        assert abs(U[:, d].mean() - 0.5) <= 4 * se
    assert abs(np.corrcoef(U.T)[0, 1]) <= 4 / math.sqrt(n)  # independent dims


@pytest.mark.parametrize("num_steps", [8, 10, 20])
def test_grid_strategy_visits_distinct_points_covering_the_box(num_steps):
    s = GridStrategy(BOX, FIRST_ACTION, num_steps)
    g = torch.Generator().manual_seed(0)
    X = torch.stack([s.select(t, _belief(), g).action for t in range(2, num_steps + 1)])
    assert inside(BOX, X)
    assert len({tuple(r) for r in X.tolist()}) == num_steps - 1  # no repeats within a run
    assert X[:, 0].min() == BOX.lower[0] and X[:, 0].max() == BOX.upper[0]
    assert X[:, 1].min() == BOX.lower[1] and X[:, 1].max() == BOX.upper[1]
    # points of one rectangular grid
    pts = s.points()
    nf, na = len(set(pts[:, 0].tolist())), len(set(pts[:, 1].tolist()))
    assert pts.shape[0] == nf * na >= num_steps - 1
    if num_steps == 10:  # 9 = 3 x 3: exactly the full grid of the box
        assert {tuple(r) for r in X.tolist()} == {tuple(r) for r in BOX.grid(3).tolist()}
    # serpentine: consecutive points differ in one coordinate only
    assert all(int((a != b).sum()) == 1 for a, b in zip(X, X[1:], strict=False))


def test_frequency_strategy_increases_with_zero_angle():
    n = 20
    s = FrequencyStrategy(BOX, FIRST_ACTION, n)
    X = torch.stack([s.select(t, _belief(), torch.Generator()).action for t in range(2, n + 1)])
    torch.testing.assert_close(X[:, 0], torch.linspace(0.3, 1.1, n - 1, dtype=F64), rtol=0, atol=4 * EPS)
    assert torch.all(X[:, 1] == 0.0)
    assert torch.all(X[1:, 0] > X[:-1, 0])


def test_active_strategy_maximizes_mi(gp):
    s = ActiveStrategy(BOX, FIRST_ACTION, 20, gp=gp, time_cap_s=math.inf)
    b = Gaussian(torch.tensor([0.3], dtype=F64), torch.tensor([[0.2]], dtype=F64))
    sel = s.select(2, b, torch.Generator().manual_seed(0))
    obj = InformationObjective(gp, [0.3], [[0.2]])
    assert sel.mi == pytest.approx(float(obj(sel.action.unsqueeze(0))[0]), rel=1e-12)
    assert sel.detail is not None and sel.detail.value == sel.mi
    assert inside(BOX, sel.action)
    # against the maximum over a 201 x 201 grid of the box (the benchmark's reference)
    grid_max = float(obj(BOX.grid(201)).max())
    assert sel.mi >= 0.99 * grid_max


def test_active_strategy_counts_building_the_objective_in_its_cap(gp, monkeypatch):
    """The cap runs from the start of the selection: an objective that took longer than the cap
    to build leaves the search no time (the scoring's first part only)."""
    _fake_clock(monkeypatch, 1e-3)
    import bayesense.active.optimize as opt

    def slow_factory(belief):
        for _ in range(600):  # 0.6 s on the fake clock, against a 0.5 s cap
            opt.time.perf_counter()
        return InformationObjective(gp, belief.mean, belief.cov)

    s = ActiveStrategy(BOX, FIRST_ACTION, 20, gp=gp, time_cap_s=0.5, objective_factory=slow_factory)
    b = Gaussian(torch.tensor([0.3], dtype=F64), torch.tensor([[0.2]], dtype=F64))
    sel = s.select(2, b, torch.Generator().manual_seed(0))
    assert sel.detail.stopped_by == "time_cap" and sel.detail.iterations == 0
    assert sel.detail.evaluations < 0.3 * s.search(slow_factory(b), None, math.inf).evaluations


def test_make_strategy_errors(gp):
    with pytest.raises(ConfigError, match="bogus"):
        make_strategy("bogus", BOX, FIRST_ACTION, 20, gp=gp)
    with pytest.raises(ConfigError, match="sensor model"):
        make_strategy("active", BOX, FIRST_ACTION, 20)
    with pytest.raises(ConfigError, match="time_cap_s"):  # options of "active" are not silently ignored
        make_strategy("random", BOX, FIRST_ACTION, 20, time_cap_s=0.1)
    assert make_strategy("active", BOX, FIRST_ACTION, 5, gp=gp, time_cap_s=0.1).time_cap_s == 0.1


def two_bumps(a, wa, b, wb, hb):
    fa, fb = bump(a, wa), bump(b, wb)
    return lambda x: torch.maximum(fa(x), hb * fb(x))


def test_optimize_starts_at_each_local_maximum_of_the_grid():
    """A broad bump of height 1 and a narrower one of height 1.3 whose grid points all score below
    the broad bump's top grid points: the best-k scored points would all start on the broad bump
    (checked below), the grid's local maxima start one on each, and the search ends on the higher."""
    a, wa, b, wb, hb = (0.55, -5.0), (0.2, 20.0), (1.0, 18.0), (0.012, 3.0), 1.3
    f = two_bumps(a, wa, b, wb, hb)
    cand = BOX.grid(8)
    vals = f(cand)
    top = cand[torch.topk(vals, 2).indices]
    assert all(float(bump(a, wa)(x)) > hb * float(bump(b, wb)(x)) for x in top)  # both on the broad bump
    starts = _start_indices(vals, (8, 8), 64, 2)
    assert any(hb * float(bump(b, wb)(cand[i])) > float(bump(a, wa)(cand[i])) for i in starts)
    res = optimize_action(f, BOX, time_cap_s=math.inf, n_starts=2)
    assert res.value >= 0.99 * hb


def test_start_indices_rank_local_maxima_then_the_rest():
    g = torch.tensor([[0.0, 1.0, 0.0, 0.0],
                      [0.0, 0.9, 0.0, 0.5],
                      [0.0, 0.0, 0.0, 0.0]], dtype=F64)
    extra = torch.tensor([0.7, 2.0, 0.95], dtype=F64)  # 2 given candidates, then 1 random point
    vals = torch.cat([g.reshape(-1), extra])
    idx = _start_indices(vals, (3, 4), 12, 6, n_peak=14).tolist()
    # peaks: the two grid local maxima (1.0 at 1, 0.5 at 7) and both candidates (2.0, 0.7);
    # then the rest by value: the random 0.95 and the grid's 0.9 (at 5)
    assert idx == [13, 1, 12, 7, 14, 5]


def test_optimize_candidates_reach_a_peak_between_grid_points():
    """A needle (0.004 Hz wide) beside a broad bump: the scoring grid and the search from it end on
    the bump; a candidate action 0.003 Hz from the needle finds it."""
    needle, wn = (0.963, -20.7), (0.004, 6.0)
    f = two_bumps((0.5, 10.0), (0.15, 20.0), needle, wn, 1.2)
    without = optimize_action(f, BOX, time_cap_s=math.inf)
    assert without.value < 1.01
    near = torch.tensor([[0.966, -19.0], [0.4, 24.0]], dtype=F64)
    res = optimize_action(f, BOX, time_cap_s=math.inf, candidates=near)
    assert res.value >= 0.99 * 1.2
    assert abs(float(res.x[0]) - needle[0]) < 0.002
    assert res.evaluations >= 64 + 2
    with pytest.raises(ShapeError):
        optimize_action(f, BOX, candidates=torch.zeros(3, 3, dtype=F64))


def test_start_indices_skip_duplicate_points():
    """A visited action at a grid point (a box corner) is one start, not two."""
    grid = BOX.grid((3, 3))
    cand = torch.cat([grid, grid[-1:]])  # the last grid point again, as a given candidate
    vals = -((cand - torch.tensor([1.1, 25.0], dtype=F64)) / torch.tensor([0.8, 50.0], dtype=F64)).pow(2).sum(1)
    idx = _start_indices(vals, (3, 3), 9, 3, n_peak=10, points=cand).tolist()
    assert len(idx) == 3 and len({tuple(cand[i].tolist()) for i in idx}) == 3
    assert _start_indices(vals, (3, 3), 9, 3, n_peak=10).tolist()[:2] in ([8, 9], [9, 8])  # without points: both


class _WithGradient:
    """A bump that supplies its own gradient, counting the calls of each path."""

    def __init__(self, c, w):
        self.f = bump(c, w)
        self.calls = {"value": 0, "value_and_grad": 0}

    def __call__(self, x):
        self.calls["value"] += 1
        return self.f(x)

    def value_and_grad(self, x):
        self.calls["value_and_grad"] += 1
        u = x.detach().clone().requires_grad_(True)
        v = self.f(u)
        (g,) = torch.autograd.grad(v.sum(), u)
        return v.detach(), g


def test_optimize_uses_an_objectives_own_gradient_and_follows_the_same_path():
    """An objective with ``value_and_grad`` is scored by value (in two calls: the scoring's first
    part, then the rest, with no cap), then stepped with its own gradient (no autograd through
    __call__); the search is the autograd one step for step."""
    c, w = (0.77, 7.3), (0.15, 15.0)
    own = _WithGradient(c, w)
    res = optimize_action(own, BOX, time_cap_s=math.inf, generator=torch.Generator().manual_seed(3))
    ref = optimize_action(bump(c, w), BOX, time_cap_s=math.inf, generator=torch.Generator().manual_seed(3))
    assert own.calls["value"] == 2 and own.calls["value_and_grad"] == res.iterations >= 2
    assert res.iterations == ref.iterations and res.stopped_by == ref.stopped_by
    torch.testing.assert_close(res.x, ref.x, rtol=0, atol=1e-12)
    assert res.value == pytest.approx(ref.value, rel=1e-14)
