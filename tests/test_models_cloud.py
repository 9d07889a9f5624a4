"""The particle-cloud GP evaluation (kernel interpolation, :mod:`bayesense.models.cloud`).

References: the a-priori interpolation bound is checked against the interpolation error measured
on a fine grid; the cloud's mean and variance against the same GP evaluated in extended precision
(numpy longdouble, 64-bit mantissa), with a tolerance made of the dense float64 path's own error
on the same points plus the bound's contribution (module docstring of ``cloud``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from bayesense.filters import GPConditional
from bayesense.models import GP, GPHyper, build_params
from bayesense.models.cloud import (
    KERNEL_TOL,
    _lagrange_basis,
    _log_bound,
    _nodes_weights,
    chebyshev_degree,
    plan_cloud,
)

D = torch.float64
EPS = float(np.finfo(np.float64).eps)


def _lebesgue(n: int) -> float:
    return 2.0 / math.pi * math.log(n + 1) + 1.0  # Chebyshev points: Λ_n ≤ (2/π) log(n + 1) + 1


@pytest.mark.parametrize("q", [1e-3, 0.01, 0.05, 0.2, 1.0, 3.0])
def test_degree_meets_its_bound_and_is_the_least_that_does(q):
    n = chebyshev_degree(q)
    assert n is not None
    assert _log_bound(n, q) <= math.log(KERNEL_TOL)
    assert _log_bound(n - 1, q) > math.log(KERNEL_TOL)  # one less would not do
    tn, _ = _nodes_weights(n)
    t = torch.linspace(-1.0, 1.0, 4001, dtype=D)
    lam = _lagrange_basis(t, n)
    worst = 0.0
    for X in np.linspace(-3 * q - 2, 3 * q + 2, 61):  # support points inside and outside the box
        g_nodes = torch.from_numpy(np.exp(-0.5 * (q * tn - X) ** 2))
        g = torch.exp(-0.5 * (q * t - X) ** 2)
        worst = max(worst, float((lam @ g_nodes - g).abs().max()))
    assert worst <= KERNEL_TOL + (_lebesgue(n) + 1) * EPS


def test_lagrange_basis_is_a_partition_of_unity_and_exact_on_the_nodes():
    n = 9
    tn, _ = _nodes_weights(n)
    lam = _lagrange_basis(torch.from_numpy(tn), n)
    torch.testing.assert_close(lam, torch.eye(n + 1, dtype=D), rtol=0, atol=0)
    t = torch.rand(100, generator=torch.Generator().manual_seed(0), dtype=D) * 2 - 1
    torch.testing.assert_close(_lagrange_basis(t, n).sum(-1), torch.ones(100, dtype=D), rtol=0, atol=8 * EPS)
    # a polynomial of degree ≤ n is reproduced
    p = lambda x: 1 - 2 * x + 0.5 * x**3 - x**9  # noqa: E731
    torch.testing.assert_close(_lagrange_basis(t, n) @ torch.from_numpy(p(tn)), p(t), rtol=0, atol=1e-14)


def _gp(kind: str, N: int = 300, seed: int = 0, noise: float = 1e-4) -> GP:
    """A GP on a smooth 3-input function (exact: U = N support points; sparse: 200 pseudo-inputs)."""
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(N, 3, generator=g, dtype=D)
    f = torch.sin(3 * X[:, :1]) + 0.5 * X[:, 1:2] ** 2 - 0.3 * X[:, 2:3] * X[:, :1]
    Y = f + math.sqrt(noise) * torch.randn(N, 1, generator=g, dtype=D)
    hyp = GPHyper.create([0.6, 0.9, 1.3], 0.5, noise, [0.1], num_outputs=1)
    return GP(build_params(X, Y, hyp, kind=kind, inducing=X[:200] if kind != "exact" else None))


def _reference(gp: GP, z: torch.Tensor):
    """Mean and latent variance in extended precision (longdouble) from the stored parameters."""
    p = gp.params
    ld = np.longdouble
    Z = p.support.numpy().astype(ld)
    ls = p.lengthscale.numpy().astype(ld)
    d = (z.numpy().astype(ld)[:, None, :] - Z[None]) / ls
    k = ld(float(p.signal_var)) * np.exp(-0.5 * (d * d).sum(-1))
    m = p.mean_const.numpy().astype(ld) + k @ p.beta.numpy().astype(ld)
    quad = np.einsum("nu,uv,nv->n", k, p.B.numpy().astype(ld), k)
    return m, ld(float(p.signal_var)) - quad, k


def _cloud(N: int, spreads, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    base = torch.tensor([0.45, 0.5, 0.4], dtype=D)
    return base + (torch.rand(N, 3, generator=g, dtype=D) - 0.5) * torch.tensor(spreads, dtype=D)


@pytest.mark.parametrize("kind", ["exact", "vfe"])
@pytest.mark.parametrize("spreads", [(0.1, 0.0, 0.0), (0.0, 0.3, 0.0), (0.05, 0.0, 0.08), (0.12, 0.15, 0.0)])
def test_cloud_is_as_accurate_as_the_dense_evaluation(kind, spreads):
    gp = _gp(kind)
    ev = gp.fast
    z = _cloud(1000, spreads)
    plan = plan_cloud(z, ev.ls, ev.B.shape[0])
    assert plan is not None and len(plan.varying) == sum(s > 0 for s in spreads)
    m_ref, vf_ref, k = _reference(gp, z)
    m_d, v_d = ev.mean_var(z)
    m_c, v_c = ev.mean_var_cloud(z)
    sn2 = float(gp.params.noise_var)
    err_d_m = np.abs(m_d.numpy() - m_ref).max()
    err_d_v = np.abs(v_d.numpy() - sn2 - vf_ref).max()
    # what the interpolation may add: every kernel entry within α² (tol + rounding) (a-priori bound)
    U = ev.B.shape[0]
    sf2 = float(gp.params.signal_var)
    n_max = max(plan.degrees)
    dk = math.sqrt(U) * sf2 * (KERNEL_TOL + (_lebesgue(n_max) + 1) * EPS * len(plan.varying))
    B2 = float(torch.linalg.matrix_norm(ev.B, 2))
    k2 = float(np.sqrt((k.astype(float) ** 2).sum(-1)).max())
    bound_m = dk * float(torch.linalg.vector_norm(ev.beta))
    bound_v = dk * B2 * (2 * k2 + dk)
    assert np.abs(m_c.numpy() - m_ref).max() <= 2 * err_d_m + bound_m
    assert np.abs(v_c.numpy() - sn2 - vf_ref).max() <= 2 * err_d_v + bound_v
    assert bool((v_c >= sn2).all())


def test_cloud_falls_back_to_the_dense_evaluation():
    gp = _gp("exact")
    ev = gp.fast
    for z in (_cloud(500, (0.1, 0.1, 0.1)),  # three varying dims
              _cloud(20, (0.1, 0.0, 0.0)),  # too few particles
              _cloud(1000, (0.1, 0.0, 0.0)).reshape(2, 500, 3),  # a batch of clouds
              _cloud(1000, (40.0, 0.0, 0.0))):  # wider than any degree resolves
        for a, b in zip(ev.mean_var_cloud(z), ev.mean_var(z), strict=True):
            assert torch.equal(a, b)
    z = _cloud(1000, (0.1, 0.0, 0.0))
    z[7, 0] = float("nan")
    m, v = ev.mean_var_cloud(z)
    assert torch.isnan(m[7]).all() and torch.isfinite(m[:7]).all() and torch.isfinite(m[8:]).all()


def test_identical_particles_give_the_point_prediction():
    gp = _gp("exact")
    ev = gp.fast
    z = torch.tensor([[0.3, 0.6, 0.2]], dtype=D).expand(400, 3)
    m, v = ev.mean_var_cloud(z)
    m0, v0 = ev.mean_var(z[:1])
    assert m.shape == (400, 1) and v.shape == (400,)
    torch.testing.assert_close(m, m0.expand(400, 1), rtol=0, atol=0)
    torch.testing.assert_close(v, v0.expand(400), rtol=0, atol=0)


def test_gp_conditional_particle_methods_use_the_cloud():
    """The PF's sample and log_likelihood are the cloud evaluation's (whose accuracy is tested above)."""
    gp = _gp("exact")
    ev = gp.fast
    obs = GPConditional(gp, 2, [0, 1], [0])  # y = h(x_t, x_{t-1}, input)
    g = torch.Generator().manual_seed(3)
    x = torch.tensor([0.4, 0.5], dtype=D) + 0.05 * torch.randn(1000, 2, generator=g, dtype=D)
    u = torch.tensor([0.3], dtype=D).expand(1000, 1)
    y = torch.tensor([[0.2]], dtype=D).expand(1000, 1)
    z = torch.cat([x, u], -1)
    assert plan_cloud(z, ev.ls, ev.B.shape[0]) is not None  # the interpolated path is the one taken
    m_c, v_c = ev.mean_var_cloud(z)
    ll_c = -0.5 * (((y - m_c) ** 2 / v_c[:, None]) + torch.log(v_c[:, None]) + math.log(2 * math.pi)).sum(-1)
    torch.testing.assert_close(obs.log_likelihood(x, u, y), ll_c, rtol=1e-14, atol=0)
    tr = GPConditional(gp, 2, [0], [0, 1], [0])  # x_{t+1} = f(x_t, u_t, u_{t-1}); x_t copied
    uu = torch.tensor([0.3, 0.7], dtype=D).expand(1000, 2)
    a = tr.sample(x, uu, torch.Generator().manual_seed(5))
    z2 = torch.cat([x[:, :1], uu], -1)
    assert plan_cloud(z2, ev.ls, ev.B.shape[0]) is not None
    m2, v2 = ev.mean_var_cloud(z2)
    e = torch.randn(m2.shape, generator=torch.Generator().manual_seed(5), dtype=D)
    torch.testing.assert_close(a[:, :1], m2 + v2.sqrt()[:, None] * e, rtol=1e-14, atol=0)
    torch.testing.assert_close(a[:, 1], x[:, 0], rtol=0, atol=0)
