r"""Exact moments of a GP's output for a Gaussian input (SE kernel).

For :math:`z \sim \mathcal N(\mu, \Sigma)`, support points :math:`Z_i`, :math:`\Lambda=\mathrm{diag}(\ell^2)`
(Girard 2003; Quiñonero-Candela 2003; Deisenroth 2010, §2.3; SPEC §1):

.. math::
    q_i &= \alpha^2 |\Sigma\Lambda^{-1}+I|^{-1/2}
           \exp\!\big(-\tfrac12 (Z_i-\mu)^\top(\Sigma+\Lambda)^{-1}(Z_i-\mu)\big), \qquad m_a = m_{0,a} + \beta_a^\top q,\\
    Q_{ij} &= \alpha^4 |2\Sigma\Lambda^{-1}+I|^{-1/2}
           \exp\!\big(-\tfrac14 (Z_i-Z_j)^\top\Lambda^{-1}(Z_i-Z_j)\big)
           \exp\!\big(-\tfrac12 \zeta_{ij}^\top(\Sigma+\Lambda/2)^{-1}\zeta_{ij}\big),
           \quad \zeta_{ij} = \tfrac{Z_i+Z_j}{2}-\mu,\\
    S_{ab} &= \beta_a^\top Q \beta_b - \tilde m_a \tilde m_b + \delta_{ab}\big(\alpha^2 - \mathrm{tr}(BQ) + \sigma^2\big),\\
    C_{\cdot a} &= \Sigma(\Sigma+\Lambda)^{-1}\textstyle\sum_i \beta_{ai} q_i (Z_i-\mu).

The :math:`Q` form above is the SPEC's :math:`k(Z_i,\mu)k(Z_j,\mu)\exp(\zeta^\top(\Sigma+\Lambda/2)^{-1}\Sigma\Lambda^{-1}\zeta)`
rewritten with :math:`(\Sigma+\Lambda/2)^{-1}\Sigma\Lambda^{-1} = \Lambda^{-1} - \tfrac12(\Sigma+\Lambda/2)^{-1}`:
symmetric, free of :math:`\Sigma^{-1}`, and its first exponential is input independent (cached on the
model). Only Cholesky solves with :math:`\Sigma+\Lambda` and :math:`\Sigma+\Lambda/2` are needed, which are
positive definite even for singular :math:`\Sigma` (e.g. a known action), and for :math:`\Sigma=0`
everything reduces to the deterministic prediction.

:class:`PartialMoments` is the cached form used when only some input dims are uncertain (the
belief over θ) and the rest are known (the action x): for a known dim the factors separate,
:math:`q = q_\theta \odot k_x` and :math:`Q = Q_\theta \odot k_x k_x^\top`, so per candidate action only
:math:`k_x` (``U`` values) is recomputed.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import numpy as np
import torch

from ..checks import as_int
from ..errors import ConfigError, ShapeError
from ..gaussian import as_tensor, check_finite, check_psd, cholesky, symmetrize
from .gp import GP, _check_bool

PRUNE_LOG_TOL = math.log(1e-16)  # skip support points whose known-input kernel factor is below this


class Moments(NamedTuple):
    """Moments of y for a Gaussian input.

    Attributes:
        mean: ``(..., E)``. cov: ``(..., E, E)`` (y, incl. noise). cross_cov: ``(..., D, E)`` = Cov[z, y].
    """

    mean: torch.Tensor
    cov: torch.Tensor
    cross_cov: torch.Tensor


def _require_gp(gp, fn: str) -> None:
    if not isinstance(gp, GP):
        raise ConfigError(f"{fn} expects a bayesense.models.GP (from fit_gp or load), got {type(gp).__name__}")


def _check_inputs(D, mean, cov, validate):
    mean = as_tensor(mean, name="mean")
    cov = as_tensor(cov, name="cov")
    if mean.shape[-1:] != (D,):
        raise ShapeError(f"input mean must end in D={D}; got {tuple(mean.shape)}")
    if cov.shape[-2:] != (D, D):
        raise ShapeError(f"input cov must end in ({D}, {D}); got {tuple(cov.shape)}")
    if validate:
        check_finite(mean, "input mean")
        check_psd(cov, name="input cov")
    try:
        batch = torch.broadcast_shapes(mean.shape[:-1], cov.shape[:-2])
    except RuntimeError:
        raise ShapeError(f"input mean batch shape {tuple(mean.shape[:-1])} and cov batch shape "
                         f"{tuple(cov.shape[:-2])} do not broadcast") from None
    return mean.expand(*batch, D), cov.expand(*batch, D, D)


def gp_moments(gp, mean, cov, validate: bool = True) -> Moments:
    """Exact output moments of ``gp`` for input ``N(mean, cov)``, batched over leading dims.

    Args:
        gp: a :class:`bayesense.models.gp.GP`.
        mean: ``(..., D)``. cov: ``(..., D, D)`` positive semi-definite (singular allowed).
        validate: check finiteness and PSD of the inputs (skip on hot paths).

    Returns:
        :class:`Moments`; differentiable by autograd w.r.t. ``mean`` and ``cov``.
    """
    _require_gp(gp, "gp_moments")
    validate = _check_bool(validate, "validate")
    p = gp.params
    D = p.input_dim
    mean, cov = _check_inputs(D, mean, cov, validate)
    support, beta, B, log_cross = p.support, p.beta, p.B, gp.log_support_cross
    if mean.dim() == 1:
        # Known inputs (zero rows/cols of cov) enter every term through the factor
        # k_x,i = exp(-1/2 |(Z_i - x)/l|^2): support points with k_x,i below PRUNE_TOL of the largest
        # contribute nothing at double precision and are skipped (an exact-to-rounding shortcut).
        known = (cov == 0).all(-1) & (cov == 0).all(-2)
        if bool(known.any()):
            kx = (-0.5 * ((support[:, known] - mean[known]) / p.lengthscale[known]).pow(2).sum(-1))
            keep = kx > kx.max() + PRUNE_LOG_TOL
            if not bool(keep.all()):
                idx = keep.nonzero().squeeze(-1)
                support, beta = support[idx], beta[idx]
                B, log_cross = B[idx][:, idx], log_cross[idx][:, idx]
    ls2 = p.lengthscale.pow(2)  # (D,)
    Lam = torch.diag(ls2)
    W = support - mean.unsqueeze(-2)  # (..., U, D)  Z_i - mu
    Wt = W.transpose(-1, -2)  # (..., D, U)

    # q
    L1 = cholesky(cov + Lam, name="Sigma + Lambda", warn=False)
    S1W = torch.cholesky_solve(Wt, L1)  # (..., D, U) (Sigma+Lam)^-1 (Z_i - mu)
    quad1 = (Wt * S1W).sum(-2)  # (..., U)
    logdet1 = 2.0 * torch.log(L1.diagonal(dim1=-2, dim2=-1)).sum(-1) - torch.log(ls2).sum()
    q = p.signal_var * torch.exp(-0.5 * logdet1.unsqueeze(-1) - 0.5 * quad1)  # (..., U)
    mt = q @ beta  # (..., E)

    # Q, in one fused pass: log Q_ij = a_i + a_j - 1/4 v_i^T v_j - 1/4 |Z_i - Z_j|^2_{Lam^-1}
    # with v_i = L2^-1 (Z_i - mu) (so v_i^T v_j = (Z_i-mu)^T (Sigma+Lam/2)^-1 (Z_j-mu)) and
    # a_i = -|v_i|^2/8 + (2 log alpha^2 - 1/2 log|2 Sigma Lam^-1 + I|)/2; the last term is cached.
    L2 = cholesky(cov + 0.5 * Lam, name="Sigma + Lambda/2", warn=False)
    V = torch.linalg.solve_triangular(L2, Wt, upper=False).transpose(-1, -2)  # (..., U, D)
    logdet2 = 2.0 * torch.log(L2.diagonal(dim1=-2, dim2=-1)).sum(-1) - torch.log(0.5 * ls2).sum()
    a = -0.125 * V.pow(2).sum(-1) + (torch.log(p.signal_var) - 0.25 * logdet2).unsqueeze(-1)  # (..., U)
    one = torch.ones_like(a).unsqueeze(-1)
    left = torch.cat([V, a.unsqueeze(-1), one], -1)  # (..., U, D+2)
    right = torch.cat([-0.25 * V, one, a.unsqueeze(-1)], -1)  # (..., U, D+2)
    Q = torch.exp(left @ right.transpose(-1, -2) + log_cross)  # (..., U, U)

    bQb = beta.T @ (Q @ beta)  # (..., E, E)
    trBQ = Q.flatten(-2) @ B.flatten()  # (...,)  tr(BQ) = sum(B * Q), B symmetric
    E = p.output_dim
    eye = torch.eye(E, dtype=Q.dtype)
    S = bQb - mt.unsqueeze(-1) * mt.unsqueeze(-2) + (p.signal_var - trBQ + p.noise_var)[..., None, None] * eye
    S = symmetrize(S)

    inner = Wt @ (q.unsqueeze(-1) * beta)  # (..., D, E)
    C = cov @ torch.cholesky_solve(inner, L1)  # (..., D, E)
    return Moments(p.mean_const + mt, S, C)


class PartialMoments:
    r"""Moments for inputs whose uncertain dims have a fixed belief and whose other dims are known.

    Construct once per belief (caches :math:`q_\theta`, :math:`Q_\theta`, :math:`B\odot Q_\theta`); then
    call with the known part (the action) as often as needed — batched and differentiable.

    Args:
        gp: the GP. mean_u: ``(Du,)`` belief mean of the uncertain dims. cov_u: ``(Du, Du)``.
        uncertain_dims: indices of the uncertain input dims (the rest are the known dims, in order).
    """

    def __init__(self, gp, mean_u, cov_u, uncertain_dims):
        _require_gp(gp, "PartialMoments")
        p = gp.params
        D = p.input_dim
        self.gp = gp
        if isinstance(uncertain_dims, str | bytes) or not all(as_int(d) is not None for d in uncertain_dims):
            raise ConfigError(f"uncertain_dims must be a sequence of integer input dims, got {uncertain_dims!r}")
        self.u_idx = [as_int(d) for d in uncertain_dims]
        if not self.u_idx or any(not 0 <= d < D for d in self.u_idx) or len(set(self.u_idx)) != len(self.u_idx):
            raise ShapeError(f"uncertain_dims must be distinct input dims in 0..{D - 1}, at least one; got {self.u_idx}")
        self.k_idx = [d for d in range(D) if d not in self.u_idx]
        Du = len(self.u_idx)
        mean_u = as_tensor(mean_u, name="belief mean")
        cov_u = as_tensor(cov_u, name="belief cov")
        def fits(t, event):  # the event shape after leading 1s (a batch of one), or one value for Du = 1
            return (Du == 1 and t.numel() == 1) or (
                tuple(t.shape[t.dim() - len(event):]) == event and all(k == 1 for k in t.shape[:t.dim() - len(event)]))

        if not (fits(mean_u, (Du,)) and fits(cov_u, (Du, Du))):  # a batch of one, (1, Du) / (1, Du, Du), is fine
            raise ShapeError(f"with {Du} uncertain dim(s) the belief needs mean ({Du},) and cov ({Du}, {Du}); got "
                             f"{tuple(mean_u.shape)} and {tuple(cov_u.shape)}")
        mean_u = mean_u.reshape(Du)
        cov_u = cov_u.reshape(Du, Du)
        check_finite(mean_u, "belief mean")
        check_psd(cov_u, name="belief cov")
        self.mean_u, self.cov_u = mean_u, cov_u
        ls2 = p.lengthscale.pow(2)
        ls2u = ls2[self.u_idx]
        Zu = p.support[:, self.u_idx]  # (U, Du)
        self.Zk = p.support[:, self.k_idx]  # (U, Dk)
        self.lsk = p.lengthscale[self.k_idx]
        W = Zu - mean_u  # (U, Du)
        L1 = cholesky(cov_u + torch.diag(ls2u), name="Sigma + Lambda", warn=False)
        S1W = torch.cholesky_solve(W.T, L1)
        quad1 = (W.T * S1W).sum(0)
        logdet1 = 2.0 * torch.log(L1.diagonal()).sum() - torch.log(ls2u).sum()
        self.q_u = p.signal_var * torch.exp(-0.5 * logdet1 - 0.5 * quad1)  # (U,)
        self._W, self._Zu, self._ls2u = W, Zu, ls2u
        # Q_u = E[k_u(z) k_u(z)^T] over the belief is a Gram matrix (PSD) and numerically low-rank
        # over a few uncertain dims, so beta^T diag(k) Q_u diag(k) beta goes through an (r x U)
        # factor F, F^T F = Q_u, r << U. With one uncertain dim F is the closed-form rank-one series
        # of scalar_belief_moments (no U×U eigendecomposition: it was 4 ms of a 40 ms action search;
        # F is then a function of the belief's values, not differentiable in them), and B ⊙ Q_u is
        # B ⊙ F^T F (an r-deep product instead of the dense closed form's U×U exponentials and
        # products: ~1.7 ms less per selection of the viscosity model. Against an extended-precision
        # reference on the shipped viscosity model, Q_u is within 5e-16 of its largest entry either
        # way, and k^T (B ⊙ Q_u) k within 2–4e-10 of the signal variance with F as with the dense
        # form, whose error, from B's large entries, is 2–3e-10). Otherwise, and for a belief wide
        # against the lengthscale, F holds the eigenpairs above 1e-14 of the largest of the dense Q_u.
        self.FQ_u = _series_factor(Zu[:, 0] - mean_u[0], float(cov_u[0, 0]), float(ls2u[0]),
                                   p.signal_var) if Du == 1 else None
        if self.FQ_u is None:
            Q = self.Q_u
            w, V = torch.linalg.eigh(0.5 * (Q + Q.T))
            keep = w > 1e-14 * w.max().clamp_min(1e-300)
            self.FQ_u = (V[:, keep] * w[keep].sqrt()).T.contiguous()  # (r, U)
            self.BQ_u = p.B * Q  # (U, U)
        else:
            self.BQ_u = p.B * (self.FQ_u.T @ self.FQ_u)
        # cross-covariance for the uncertain block: Sigma_u (Sigma_u+Lam_u)^-1 W^T (q ⊙ beta)
        self.Cproj = cov_u @ torch.cholesky_solve(W.T, L1)  # (Du, U)
        # Everything a call needs that is linear in the known-dims kernel row k_x comes out of one
        # GEMM k_x @ G, G = [q_u ⊙ beta | F_iu beta_ue | Cproj_du q_u beta_ue] (U × (E + rE + Du E)):
        # the mean, T = F diag(k_x) beta and C = Cproj diag(q_u k_x) beta, with no (..., r, U)
        # intermediate: with the expanded-square kernel row below, a call on 451 candidates of the
        # viscosity model takes 2.4 ms against 6.1 ms before both (one thread)
        beta = p.beta
        E = beta.shape[-1]
        self._r = self.FQ_u.shape[0]
        # known-dims kernel row as exp(x~ . z~ - |x~|^2/2 - |z~|^2/2) with x~ = (x - c) / l: one
        # (..., 3) @ (3, U) GEMM instead of a (..., U, Dk) difference tensor, centred on c, the
        # pseudo-inputs' mean, to keep the cancellation small: on the viscosity model's 201×201
        # action grid it differs from the direct form by 2e-14 at most, 2.5e-14 relative where
        # k > 1e-3 (the exponent's rounding grows with |z~|^2, but a far pseudo-input's k is 0)
        self._zc = self.Zk.mean(0) if self.Zk.shape[0] else torch.zeros(self.Zk.shape[-1], dtype=self.Zk.dtype)
        zt = (self.Zk - self._zc) / self.lsk  # (U, Dk)
        self._zt_aug = torch.cat([zt.T, -0.5 * zt.pow(2).sum(-1).unsqueeze(0)], 0)  # (Dk + 1, U)
        qb = self.q_u.unsqueeze(-1) * beta  # (U, E)
        G_T = (self.FQ_u.T.unsqueeze(-1) * beta.unsqueeze(-2)).reshape(-1, self._r * E)  # (U, r E)
        G_C = (self.Cproj.T.unsqueeze(-1) * qb.unsqueeze(-2)).reshape(-1, Du * E)  # (U, Du E)
        self._G = torch.cat([qb, G_T, G_C], dim=-1)

    @functools.cached_property
    def Q_u(self) -> torch.Tensor:
        r"""``(U, U)`` :math:`E[k_u(z) k_u(z)^\top]` over the belief, in closed form (dense; with one
        uncertain dim the evaluation uses the factor ``FQ_u`` instead)."""
        p = self.gp.params
        W, ls2u = self._W, self._ls2u
        L2 = cholesky(self.cov_u + 0.5 * torch.diag(ls2u), name="Sigma + Lambda/2", warn=False)
        G = W @ torch.cholesky_solve(W.T, L2)
        d = G.diagonal()
        zpz = 0.25 * (d[:, None] + d[None, :] + 2.0 * G)
        logdet2 = 2.0 * torch.log(L2.diagonal()).sum() - torch.log(0.5 * ls2u).sum()
        from .kernels import sq_dist

        cross_u = torch.exp(-0.25 * sq_dist(self._Zu, self._Zu, p.lengthscale[self.u_idx]))
        return p.signal_var**2 * cross_u * torch.exp(-0.5 * logdet2 - 0.5 * zpz)

    def __call__(self, x: torch.Tensor) -> Moments:
        """Moments for known inputs ``x`` ``(..., Dk)``; cross_cov is ``(..., Du, E)`` (uncertain block)."""
        return self._evaluate(x, grad=False)[0]

    def jet(self, x: torch.Tensor):
        """:meth:`__call__` with the derivatives along each known input dim, in closed form.

        For a real-time optimizer: one pass gives the moments and their gradients, without an
        autograd graph (the graph's bookkeeping cost more than the arithmetic at a few candidates).

        Returns:
            ``(moments, d_mean, d_cov, d_cross)``: the :class:`Moments` of :meth:`__call__` and their
            derivatives with respect to ``x[..., d]``, of shapes ``(..., Dk, E)``,
            ``(..., Dk, E, E)`` and ``(..., Dk, Du, E)``.
        """
        return self._evaluate(x, grad=True)

    @functools.cached_property
    def _np_tables(self):
        """:meth:`jet_np`'s tables: numpy views of the cached terms (the GEMM operands stay torch)."""
        p = self.gp.params
        zt = self._zt_aug.detach()
        Dk = len(self.k_idx)
        return (self._zc.detach().numpy(), self.lsk.detach().numpy(), zt[:Dk].numpy(), zt[Dk].numpy(),
                self._G.detach(), self.BQ_u.detach(), float(p.signal_var) + float(p.noise_var),
                p.mean_const.detach().numpy(), np.eye(p.output_dim))

    def jet_np(self, x: np.ndarray):
        """:meth:`jet` in numpy for a few known inputs ``x`` ``(B, Dk)`` (float64, finite: not
        checked): ``(mean (B, E), cov (B, E, E), cross_cov (B, Du, E), d_mean (B, Dk, E),
        d_cov (B, Dk, E, E), d_cross (B, Dk, Du, E))``, the same arithmetic as :meth:`jet`.

        What an optimizer's inner loop calls at its ~8 starts: there the time is the calls, not
        their arithmetic, and a numpy call on these small arrays costs a third of a torch call.
        The two products with ``U`` rows go through torch (zero-copy), whose thread setting the
        CLI pins and whose GEMM is faster here.
        """
        zc, lsk, zt, zn, G, BQ, var0, mc, eye = self._np_tables
        B, Dk = x.shape
        E, r, Du = eye.shape[0], self._r, len(self.u_idx)
        xt = (x - zc) / lsk  # (B, Dk)
        kx = np.exp(np.minimum(xt @ zt + zn - 0.5 * (xt * xt).sum(-1, keepdims=True), 0.0))  # (B, U)
        dkx = kx[:, None, :] * (zt - xt[:, :, None]) / lsk[:, None]  # (B, Dk, U)
        rows = np.concatenate([kx[:, None, :], dkx], 1)  # (B, 1 + Dk, U)
        lin = (torch.from_numpy(rows.reshape(B * (1 + Dk), -1)) @ G).numpy().reshape(B, 1 + Dk, -1)
        mt = lin[:, 0, :E]
        T = lin[:, 0, E:E + r * E].reshape(B, r, E)
        C = lin[:, 0, E + r * E:].reshape(B, Du, E)
        kB = (torch.from_numpy(kx) @ BQ).numpy()
        bQb = T.transpose(0, 2, 1) @ T
        S = bQb - mt[:, :, None] * mt[:, None, :] + (var0 - (kB * kx).sum(-1))[:, None, None] * eye
        S = 0.5 * (S + S.transpose(0, 2, 1))
        dmt = lin[:, 1:, :E]  # (B, Dk, E)
        dT = lin[:, 1:, E:E + r * E].reshape(B, Dk, r, E)
        dC = lin[:, 1:, E + r * E:].reshape(B, Dk, Du, E)
        X = T.transpose(0, 2, 1)[:, None] @ dT  # (B, Dk, E, E)
        dtr = 2.0 * (dkx * kB[:, None, :]).sum(-1)  # (B, Dk)
        md = mt[:, None, :, None] * dmt[:, :, None, :]  # (B, Dk, E, E): mt dmt^T
        dS = X + X.transpose(0, 1, 3, 2) - md - md.transpose(0, 1, 3, 2) - dtr[..., None, None] * eye
        return mc + mt, S, C, dmt, dS, dC

    def _evaluate(self, x: torch.Tensor, grad: bool):
        p = self.gp.params
        x = as_tensor(x, name="known inputs")
        Dk = len(self.k_idx)
        if x.shape[-1:] != (Dk,):
            raise ShapeError(f"known inputs must end in Dk={Dk}; got {tuple(x.shape)}")
        if not bool(torch.isfinite(x).all()):
            check_finite(x, "known inputs")
        xt = (x - self._zc) / self.lsk  # (..., Dk)
        xt_aug = torch.cat([xt, torch.ones(*xt.shape[:-1], 1, dtype=xt.dtype)], -1)  # (..., Dk + 1)
        # (..., U) normalized kernel over known dims, exp(-|x~ - z~|^2 / 2) expanded (see __init__)
        kx = torch.exp((xt_aug @ self._zt_aug - 0.5 * xt.pow(2).sum(-1, keepdim=True)).clamp_max(0.0))
        rows = kx.unsqueeze(-2)  # (..., 1, U)
        if grad:  # d k_x / d x_d = k_x (z~_d - x~_d) / l_d
            dkx = kx.unsqueeze(-2) * (self._zt_aug[:Dk] - xt.unsqueeze(-1)) / self.lsk.unsqueeze(-1)  # (..., Dk, U)
            rows = torch.cat([rows, dkx], -2)
        E, r, Du = p.output_dim, self._r, len(self.u_idx)
        lin = rows @ self._G  # (..., 1 [+ Dk], E + r E + Du E), see __init__
        mt = lin[..., 0, :E]  # (..., E) = (q_u ⊙ k_x) @ beta
        T = lin[..., 0, E:E + r * E].unflatten(-1, (r, E))  # (..., r, E) = F diag(k_x) beta
        C = lin[..., 0, E + r * E:].unflatten(-1, (Du, E))  # (..., Du, E) = Cproj diag(q) beta
        bQb = T.transpose(-1, -2) @ T  # (..., E, E) = beta^T diag(kx) Q_u diag(kx) beta
        kB = kx @ self.BQ_u  # (..., U); B ⊙ Q_u is symmetric
        trBQ = (kB * kx).sum(-1)  # (...,)
        eye = torch.eye(E, dtype=kx.dtype)
        S = bQb - mt.unsqueeze(-1) * mt.unsqueeze(-2) + (p.signal_var - trBQ + p.noise_var)[..., None, None] * eye
        mo = Moments(p.mean_const + mt, symmetrize(S), C)
        if not grad:
            return mo, None, None, None
        dmt = lin[..., 1:, :E]  # (..., Dk, E)
        dT = lin[..., 1:, E:E + r * E].unflatten(-1, (r, E))  # (..., Dk, r, E)
        dC = lin[..., 1:, E + r * E:].unflatten(-1, (Du, E))  # (..., Dk, Du, E)
        X = T.transpose(-1, -2).unsqueeze(-3) @ dT  # (..., Dk, E, E)
        dtr = 2.0 * (dkx * kB.unsqueeze(-2)).sum(-1)  # (..., Dk)
        md = mt.unsqueeze(-2).unsqueeze(-1) * dmt.unsqueeze(-2)  # (..., Dk, E, E): mt dmt^T
        dS = X + X.transpose(-1, -2) - md - md.transpose(-1, -2) - dtr[..., None, None] * eye
        return mo, dmt, dS, dC


SERIES_TERMS_MAX = 40  # beyond this many series terms, scalar_belief_moments takes the dense form


def _series_terms(t: float) -> int:
    """Terms of :math:`e^{a d_i d_j} = \\sum_n (a d_i d_j)^n / n!` to keep, ``t = a max d²``: until the
    next term, relative to the first (t^(n-1)/n!), is below 1e-17; ``SERIES_TERMS_MAX + 1`` when
    more would be needed (the caller then takes the dense form)."""
    n_terms, term = 1, 1.0
    while term > 1e-17 and n_terms <= SERIES_TERMS_MAX:
        n_terms += 1
        term *= t / n_terms
    return n_terms


def _series_factor(d: torch.Tensor, s: float, L: float, signal_var) -> torch.Tensor | None:
    r"""``(n, U)`` factor F with :math:`F^\top F = Q_u` for one uncertain dim (belief variance ``s``,
    lengthscale² ``L``, ``d`` = support − mean): the series of :func:`scalar_belief_moments`,
    :math:`Q_{u,ij} = q_i q_j h_i h_j e^{a d_i d_j}` with :math:`e^{a d_i d_j} = \sum_n (a d_i d_j)^n/n!`,
    cut where the next term is below 1e-17 of the first. None when more than
    :data:`SERIES_TERMS_MAX` terms would be needed (a belief wide against the lengthscale)."""
    r = s / L
    a = s / (L * (L + 2.0 * s))
    b = s * s / (2.0 * L * (L + 2.0 * s) * (L + s))
    c_h = 0.5 * (math.log1p(r) - 0.5 * math.log1p(2.0 * r))
    d2 = d * d
    n_terms = _series_terms(a * float(d2.max()))
    if n_terms > SERIES_TERMS_MAX:
        return None
    # q h = α² (1 + r)^{-1/2} exp(-d²/(2(s + L))) exp(c_h - b d²)
    qh = signal_var * torch.exp(-0.5 * d2 / (s + L) - 0.5 * math.log1p(r) + c_h - b * d2)
    x = math.sqrt(a) * d
    rows = [qh]
    for n in range(1, n_terms):
        rows.append(rows[-1] * x * (1.0 / math.sqrt(n)))
    return torch.stack(rows)


def scalar_belief_moments(gp, mean, var, known, dim: int = 0, plan: ScalarMomentsPlan | None = None) -> Moments:
    r"""Exact moments when one input dim is uncertain, :math:`z_d \sim \mathcal N(\mu, s)`, and the rest known.

    The one-step form of :class:`PartialMoments` for a filter update (one belief, one action, no
    caching). With :math:`k_i` the kernel factor of the known dims, :math:`\delta_i = Z_{i,d} - \mu`,
    :math:`L = \ell_d^2` and :math:`w_i = q_{\theta,i} k_i` (so :math:`\tilde m = \beta^\top w`), the
    ratio :math:`R_{ij} = Q_{ij} / (w_i w_j)` has the closed form

    .. math::
        R_{ij} = h_i h_j\, e^{a\delta_i\delta_j},\quad
        h_i = \Bigl(\frac{1 + s/L}{\sqrt{1 + 2s/L}}\Bigr)^{1/2} e^{-b\delta_i^2},\quad
        a = \frac{s}{L(L+2s)},\quad b = \frac{s^2}{2L(L+2s)(L+s)},

    and :math:`R \to 1` as :math:`s \to 0`. The output covariance is taken in centred form,
    :math:`\beta^\top\mathrm{diag}(w)(R - 1)\mathrm{diag}(w)\beta`, not as
    :math:`\beta^\top Q\beta - \tilde m\tilde m^\top`, whose two terms nearly cancel when the
    lengthscale is long against the belief (they agree to ~7 digits on the viscosity model). With
    :math:`e^{a\delta_i\delta_j} = \sum_n (a\delta_i\delta_j)^n/n!` and
    :math:`h_ih_j - 1 = (h_i-1)(h_j-1) + (h_i-1) + (h_j-1)`, both :math:`R - 1` and :math:`R` are
    sums of rank-one terms; the series is cut where its next term, relative to its first, is below
    1e-17 (:math:`a\max\delta^2` is ~0.01 on the viscosity model, so 4–6 terms), which makes the
    cost O(U E n) plus n products with :math:`B`. When :math:`a\max\delta^2` is large (a belief
    wider than the lengthscale) and more than :data:`SERIES_TERMS_MAX` terms would be needed, the
    dense U×U form is used.

    Args:
        gp: the GP. mean, var: the belief of input dim ``dim`` (scalars, ``var`` ≥ 0).
        known: ``(D - 1,)`` the other input dims, in order.
        plan: :func:`scalar_moments_plan` of ``gp`` and ``dim`` (a filter builds it once; built
            here when None).

    Returns:
        :class:`Moments` with ``cross_cov`` of shape ``(1, E)`` (Cov[z_dim, y]). Computed in numpy
        (float64) for speed: not differentiable; :func:`gp_moments` is.
    """
    if plan is None:
        plan = scalar_moments_plan(gp, dim)
    elif plan.params is not gp.params or plan.dim != dim:
        raise ShapeError("the moments plan was built for another model or input dim")
    known = as_tensor(known, name="known inputs").reshape(-1)
    if known.shape[0] != plan.D - 1:
        raise ShapeError(f"known inputs must have D-1={plan.D - 1} values; got {known.shape[0]}")
    mu = float(as_tensor(mean, name="belief mean").reshape(()))
    s = float(as_tensor(var, name="belief variance").reshape(()))
    mt, S, C = scalar_moments_np(plan, mu, s, known.detach().numpy())
    t_ = torch.from_numpy
    return Moments(plan.mean_const + t_(mt), t_(S), t_(C[None, :]))


def scalar_moments_np(plan: ScalarMomentsPlan, mu: float, s: float, known: np.ndarray):
    """The numpy core of :func:`scalar_belief_moments`, inputs unchecked: ``(mean − the model's
    constant mean (E,), cov (E, E), cross_cov (E,))`` (a filter's hot path: no tensors are made)."""
    Zk, beta, B, Zd = plan.Zk, plan.beta, plan.B, plan.Zd
    diff = Zk - known / plan.lsk
    L = plan.L
    d = Zd - mu  # (U,)
    d2 = d * d
    r = s / L
    c_h = 0.5 * (math.log1p(r) - 0.5 * math.log1p(2.0 * r))  # log of h's constant factor
    # w = q_θ ⊙ k: log w = log α² - log(1 + r)/2 - δ²/(2(s + L)) - |diff|²/2
    w = np.exp(-0.5 * ((diff * diff).sum(1) + d2 / (s + L)) + (plan.log_sv - 0.5 * math.log1p(r)))
    mt = w @ beta  # (E,)
    a = s / (L * (L + 2.0 * s))
    b = s * s / (2.0 * L * (L + 2.0 * s) * (L + s))
    E = plan.E
    n_terms = _series_terms(a * float(d2.max()))
    if n_terms <= SERIES_TERMS_MAX:
        hm1 = np.expm1(c_h - b * d2)
        x = math.sqrt(a) * d
        V = np.empty((d.shape[0], n_terms))  # diag(w) R diag(w) = V V^T
        V[:, 0] = w * (hm1 + 1.0)
        for n in range(1, n_terms):
            V[:, n] = V[:, n - 1] * x * (1.0 / math.sqrt(n))  # w h (sqrt(a) δ)^n / sqrt(n!)
        Pm = beta.T @ np.concatenate([V[:, 1:], (w * hm1)[:, None]], 1)  # (E, n)
        P1 = Pm[:, -1]
        Sf = Pm @ Pm.T + np.outer(P1, mt) + np.outer(mt, P1)
        # B V through torch: its thread setting is the one the CLI pins (numpy's BLAS would hand
        # this small product to threads)
        trBQ = float((V * (plan.B_t @ torch.from_numpy(V)).numpy()).sum())
    else:
        logR = (2.0 * c_h + a * np.outer(d, d)) - b * (d2[:, None] + d2[None, :])
        wb = w[:, None] * beta
        Sf = wb.T @ (np.expm1(logR) @ wb)
        trBQ = float(w @ ((B * np.exp(logR)) @ w))
    S = Sf + (plan.sv - trBQ + plan.nv) * np.eye(E)
    C = (w * d) @ beta * (s / (s + L))  # (E,)
    return mt, 0.5 * (S + S.T), C


class ScalarMomentsPlan(NamedTuple):
    """What :func:`scalar_belief_moments` reads from the model, as numpy views (built once)."""

    params: object
    dim: int
    D: int
    E: int
    Zk: np.ndarray  # (U, D-1) known dims of the support, over their lengthscales
    Zd: np.ndarray  # (U,) the uncertain dim of the support
    lsk: np.ndarray  # (D-1,)
    L: float  # lengthscale² of the uncertain dim
    beta: np.ndarray
    B: np.ndarray
    B_t: torch.Tensor
    log_sv: float
    sv: float
    nv: float
    mean_const: torch.Tensor
    mean_const_np: np.ndarray  # (E,) or () the same, numpy


def scalar_moments_plan(gp, dim: int = 0) -> ScalarMomentsPlan:
    """The model's arrays for :func:`scalar_belief_moments` with input ``dim`` uncertain (zero-copy
    numpy views where possible: this is a filter's hot path, a few dozen small operations that cost
    ~1 µs each in numpy against ~5 µs as torch ops). Rebuild it if the model's parameters change."""
    _require_gp(gp, "scalar_moments_plan")
    p = gp.params
    D = p.input_dim
    if as_int(dim) is None:
        raise ConfigError(f"dim must be an integer input dim in 0..{D - 1}; got {dim!r}")
    dim = as_int(dim)
    if not 0 <= dim < D:
        raise ShapeError(f"dim must be in 0..{D - 1}; got {dim}")
    k_idx = [j for j in range(D) if j != dim]
    Z = p.support.detach().numpy()
    ls = p.lengthscale.detach().numpy()
    lsk = np.ascontiguousarray(ls[k_idx])
    B = p.B.detach()
    return ScalarMomentsPlan(p, dim, D, p.output_dim, np.ascontiguousarray(Z[:, k_idx] / lsk),
                             np.ascontiguousarray(Z[:, dim]), lsk, float(ls[dim]) ** 2,
                             p.beta.detach().numpy(), B.numpy(), B, math.log(float(p.signal_var)),
                             float(p.signal_var), float(p.noise_var), p.mean_const.detach(),
                             p.mean_const.detach().numpy())
