r"""A GP's predictive mean and variance over a particle cloud, through kernel interpolation.

A particle filter evaluates the GP at N particles per step, and the predictive variance
:math:`\alpha^2 - k(z)^\top B\, k(z)` costs :math:`2 N U^2` flops (180 MFLOP for N = 1000
particles on U = 300 support points: 2.3 ms on one core at BLAS peak). In a filter step most of
the GP's inputs are the same for every particle (the known controls and past observations) and the
rest, the state components, vary over a cloud that is small against the kernel's lengthscales.
The SE kernel factorizes over input dims, :math:`k_i(z) = \alpha^2\prod_d g_{id}(z_d)`,
:math:`g_{id}(t) = \exp(-(t - Z_{id})^2 / 2\ell_d^2)`, so on the cloud's bounding box each kernel
row is a product of one-dimensional Gaussians in the varying dims, and those are interpolated in
Chebyshev points to a bound fixed in advance:

.. math::
    k(z) \approx \Psi(z) W, \qquad W = K(\text{nodes}, Z)\ (R \times U), \qquad
    \Psi(z) = \bigotimes_{d\ \text{varying}} \lambda_d(z_d),

with :math:`\lambda_d` the Lagrange basis of the :math:`n_d + 1` Chebyshev points of the second
kind on the box's side (barycentric formula, forward stable) and :math:`R = \prod_d (n_d + 1)`.
Then :math:`m(z) = m_0 + \Psi(z)(W\beta)` and :math:`k^\top B k = \Psi(z) M \Psi(z)^\top`,
:math:`M = W B W^\top`: the cost is :math:`2RU^2 + 2NR^2` instead of :math:`2NU^2` (at N = 1000,
U = 300 and 8 × 8 nodes, 20 instead of 180 MFLOP).

**Error bound (a priori).** On a side of half-width :math:`h` (in units of its lengthscale,
:math:`q = h/\ell_d`), :math:`g` continues analytically to the Bernstein ellipse
:math:`E_\rho`, where :math:`|g| \le \exp(q^2\beta_\rho^2/2)`, :math:`\beta_\rho = (\rho - \rho^{-1})/2`
(the imaginary half-axis; the real part only lowers :math:`|g|`), and the degree-:math:`n`
Chebyshev interpolant satisfies :math:`\|g - p_n\|_\infty \le 4 M_\rho \rho^{-n} / (\rho - 1)`
(Trefethen, *Approximation Theory and Approximation Practice*, Thm. 8.2), minimized over
:math:`\rho`. :func:`chebyshev_degree` takes the least :math:`n` whose bound is at most
:data:`KERNEL_TOL` / (number of varying dims) (a product of factors bounded by 1 adds their errors,
to first order), so every entry of every interpolated kernel row is within
:math:`\alpha^2\,` :data:`KERNEL_TOL` of the kernel. That is the size of the kernel's own rounding
(a few ulps), so mean and variance differ from the dense evaluation by what its rounding
contributes (the variance's :math:`\alpha^2 - k^\top B k` cancels many digits for an exact GP
with small noise, on either path). The tests check the difference against this bound.

Used only where it pays: 2-D input ``(N, D)``, at most :data:`MAX_VARYING` varying dims (dims
whose values differ across the cloud; the others must be equal for every particle, as inputs
broadcast to the particles are), and a cost model saying it is at least twice cheaper; otherwise
the dense evaluation runs (:meth:`FastPredictor.mean_var_cloud` falls back).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch

Tensor = torch.Tensor

KERNEL_TOL = 4.0 * np.finfo(np.float64).eps  # ≈ 8.9e-16: per-entry bound on the interpolated kernel / α²
MAX_VARYING = 2  # tensor-product nodes grow as the product of the per-dim counts
MAX_DEGREE = 48
_PAD = 1e-9  # relative widening of the box: particles on its faces stay off the outer nodes


_RHO = np.geomspace(1.01, 1e6, 600)


def _log_bound(n: np.ndarray, q: np.ndarray) -> np.ndarray:
    """log of min over ρ of 4 exp(q² β_ρ² / 2) ρ^-n / (ρ - 1), the interpolation error bound (module
    docstring), for degrees ``n`` and half-widths ``q`` (broadcast together)."""
    beta = 0.5 * (_RHO - 1.0 / _RHO)
    n = np.asarray(n, float)[..., None]
    q = np.asarray(q, float)[..., None]
    return (math.log(4.0) + 0.5 * (q * beta) ** 2 - n * np.log(_RHO) - np.log(_RHO - 1.0)).min(-1)


@lru_cache(maxsize=8)
def _thresholds(tol: float) -> np.ndarray:
    """``q_n`` for n = 0..MAX_DEGREE: the largest half-width / lengthscale whose bound is ≤ ``tol``
    (0 where even a vanishing box is not resolved); bisection, all degrees at once."""
    n = np.arange(MAX_DEGREE + 1)
    log_tol = math.log(tol)
    lo, hi = np.zeros(n.shape), np.full(n.shape, 64.0)
    for _ in range(48):
        mid = 0.5 * (lo + hi)
        ok = _log_bound(n, mid) <= log_tol
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    lo[_log_bound(n, np.zeros(n.shape)) > log_tol] = 0.0
    return lo


def chebyshev_degree(q: float, tol: float = KERNEL_TOL) -> int | None:
    """The least degree whose a-priori bound (module docstring) is ≤ ``tol`` at ``q = h/ℓ``; None past :data:`MAX_DEGREE`."""
    th = _thresholds(float(tol))
    ok = np.nonzero(th >= q)[0]
    return int(ok[0]) if ok.size else None


@lru_cache(maxsize=64)
def _nodes_weights(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Chebyshev points of the second kind cos(jπ/n), j = 0..n, and their barycentric weights."""
    j = np.arange(n + 1)
    t = np.cos(np.pi * j / n)
    w = (-1.0) ** j
    w[0] *= 0.5
    w[-1] *= 0.5
    return t, w


def _lagrange_basis(t: Tensor, n: int) -> Tensor:
    """``(N, n + 1)``: the Lagrange basis of the degree-``n`` Chebyshev points at ``t`` in [-1, 1]."""
    tn, wn = _nodes_weights(n)
    nodes = torch.from_numpy(tn)
    diff = t.unsqueeze(-1) - nodes  # (N, n + 1)
    hit = diff == 0.0
    c = torch.from_numpy(wn) / torch.where(hit, 1.0, diff)
    lam = c / c.sum(-1, keepdim=True)
    if bool(hit.any()):  # a point on a node: that node's basis function is 1 there, the others 0
        rows = hit.any(-1)
        lam[rows] = hit[rows].to(lam.dtype)
    return lam


class CloudPlan:
    """The nodes and per-dim degrees for one cloud (see :func:`plan_cloud`)."""

    def __init__(self, varying: list[int], centre: Tensor, half: Tensor, degrees: list[int], grid: Tensor):
        self.varying = varying
        self.centre = centre
        self.half = half
        self.degrees = degrees
        self.grid = grid  # (R, D): the tensor-product nodes, fixed dims at their common value

    @property
    def num_nodes(self) -> int:
        return self.grid.shape[0]

    def basis(self, z: Tensor) -> Tensor:
        """``Ψ(z)`` ``(N, R)``: the tensor-product Lagrange basis at the cloud's points (grid order)."""
        psi = None
        for d, cd, hd, n in zip(self.varying, self.centre, self.half, self.degrees, strict=True):
            lam = _lagrange_basis((z[:, d] - cd) / hd, n)
            psi = lam if psi is None else (psi.unsqueeze(-1) * lam.unsqueeze(-2)).flatten(-2)
        return psi


def plan_cloud(z: Tensor, lengthscale: Tensor, num_support: int, tol: float = KERNEL_TOL) -> CloudPlan | None:
    """Nodes for the interpolated evaluation at ``z`` ``(N, D)``, or None where the dense one is due.

    None when a value is not finite, more than :data:`MAX_VARYING` dims vary, a degree would pass :data:`MAX_DEGREE`, or
    the cost model (interpolated :math:`2RU^2 + 2NR^2 + RU` against dense :math:`2NU^2`) does not
    give at least a factor 2.
    """
    N, D = z.shape
    lo, hi = z.aminmax(dim=0)
    if not bool(torch.isfinite(lo).all() and torch.isfinite(hi).all()):
        return None  # the dense path keeps non-finite values to their own particles
    vary = (hi > lo).tolist()
    varying = [d for d in range(D) if vary[d]]
    if len(varying) > MAX_VARYING:
        return None
    U = num_support
    ls = lengthscale.tolist()
    centre, half, degrees = [], [], []
    for d in varying:
        c = 0.5 * (float(hi[d]) + float(lo[d]))
        h = 0.5 * (float(hi[d]) - float(lo[d])) * (1.0 + _PAD)
        n = chebyshev_degree(h / ls[d], tol / max(len(varying), 1))
        if n is None:
            return None
        centre.append(c)
        half.append(h)
        degrees.append(max(n, 1))
    R = int(np.prod([n + 1 for n in degrees])) if degrees else 1
    if 2 * R * U * U + 2 * N * R * R + R * U > N * U * U:
        return None
    # the grid: fixed dims at their common value (row 0), varying dims over the nodes, the last
    # varying dim fastest (the order of CloudPlan.basis)
    grid = z[:1].expand(R, D).clone()
    if varying:
        axes = [torch.from_numpy(c + h * _nodes_weights(n)[0]) for c, h, n in zip(centre, half, degrees, strict=True)]
        mesh = torch.meshgrid(*axes, indexing="ij")
        for d, m in zip(varying, mesh, strict=True):
            grid[:, d] = m.reshape(-1)
    return CloudPlan(varying, torch.tensor(centre, dtype=z.dtype), torch.tensor(half, dtype=z.dtype), degrees, grid)
