r"""Moment strategies: how the Gaussian filter computes E[f], Cov[f] and Cov[x, f].

For a belief :math:`x \sim \mathcal N(\mu, P)` and a conditional
:math:`\mathrm{out} = f(x, u) + \varepsilon`, every Gaussian filter needs

.. math::
    \hat y = \mathbb E[f(x)], \qquad S = \mathrm{Cov}[\mathrm{out}], \qquad C = \mathrm{Cov}[x, \mathrm{out}],

and differs only in how it approximates them (dynamax's generalized Gaussian filter; Särkkä,
*Bayesian Filtering and Smoothing*, 2013, Alg. 5.4/5.5 EKF, Alg. 5.14 UKF, Sec. 5.6 ADF):

* :class:`Linearized` — first-order Taylor expansion at :math:`\mu` (EKF): :math:`\hat y=f(\mu)`,
  :math:`S = HPH^\top + Q(\mu)`, :math:`C = PH^\top`. Jacobians supplied by the conditional's
  ``linearize`` (analytic for our GPs) or by autograd (:class:`~bayesense.filters.ssm.AdditiveNoise`).
* :class:`Unscented` — scaled sigma points (Julier & Uhlmann 2004; Wan & van der Merwe 2000,
  Eqs. 15): the same points and weights as FilterPy's ``MerweScaledSigmaPoints``.
* :class:`ExactMoments` — the conditional's own exact moments (assumed-density filter; for a GP
  with SE kernel: GP-ADF, Deisenroth et al. 2009).

The noise of :class:`Linearized` and :class:`Unscented` is evaluated at the belief mean
(``noise_cov(μ, u)``): a sigma-point average can be indefinite when the centre weight is negative.

A strategy is a frozen dataclass called as ``strategy(conditional, belief, inputs)``; its output
also feeds mutual-information computations (the same moments).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import torch

from ..checks import real_scalar
from ..errors import ConfigError, ShapeError
from ..gaussian import Gaussian, cholesky
from .ssm import require

Tensor = torch.Tensor


class JointMoments(NamedTuple):
    """Joint Gaussian moments of ``(x, out)`` under the belief, as one strategy computed them.

    Attributes:
        mean: ``(*b, m)`` E[out]. cov: ``(*b, m, m)`` Cov[out] including noise.
        cross_cov: ``(*b, n, m)`` Cov[x, out].
        jacobian: ``(*b, m, n)`` when the strategy linearized (EKF), else ``None``; with it the
            update uses the textbook Joseph form.
        noise_cov: ``(*b, m, m)`` or ``(m, m)`` the noise that went into ``cov`` (with ``jacobian``).
    """

    mean: Tensor
    cov: Tensor
    cross_cov: Tensor
    jacobian: Tensor | None = None
    noise_cov: Tensor | None = None


class MomentStrategy(Protocol):
    """``strategy(conditional, belief, inputs) -> JointMoments``; ``check(conditional)`` up front."""

    def __call__(self, cond, belief: Gaussian, inputs: Tensor | None) -> JointMoments: ...

    def check(self, cond) -> None: ...


@dataclass(frozen=True)
class Linearized:
    """First-order linearization at the belief mean (EKF).

    Uses ``cond.linearize(μ, u) -> Linearization(mean, jacobian, noise_cov)``.
    """

    def check(self, cond) -> None:
        require(cond, ("linearize",), "Linearized (EKF)")

    def __call__(self, cond, belief: Gaussian, inputs: Tensor | None) -> JointMoments:
        mean, H, R = cond.linearize(belief.mean, inputs)
        PHt = belief.cov @ H.transpose(-1, -2)  # (*b, n, m)
        S = H @ PHt + R  # (*b, m, m)
        return JointMoments(mean, S, PHt, H, R)


@functools.lru_cache(maxsize=64)
def _ut_weights(n: int, alpha: float, beta: float, kappa: float, dtype: torch.dtype):
    lam = alpha**2 * (n + kappa) - n
    c = 0.5 / (n + lam)
    wm = torch.full((2 * n + 1,), c, dtype=dtype)
    wc = wm.clone()
    wm[0] = lam / (n + lam)
    wc[0] = lam / (n + lam) + (1.0 - alpha**2 + beta)
    return math.sqrt(n + lam), wm, wc


@dataclass(frozen=True)
class Unscented:
    r"""Scaled unscented transform (UKF).

    :math:`\lambda = \alpha^2(n+\kappa) - n`; points :math:`\mu`, :math:`\mu \pm \sqrt{n+\lambda}\,L_{:,i}`
    with :math:`LL^\top = P`; weights :math:`W^m_0=\lambda/(n+\lambda)`,
    :math:`W^c_0 = W^m_0 + 1-\alpha^2+\beta`, :math:`W_i = 1/(2(n+\lambda))` (Wan & van der Merwe
    2000). The default :math:`\alpha=1, \beta=2, \kappa=0` keeps every covariance weight
    non-negative (so the predicted covariance stays PSD); FilterPy's parameters map one to one.

    Uses ``cond.mean`` on all ``2n+1`` points in one call and ``cond.noise_cov`` at the mean.

    Args:
        alpha: spread of the points (> 0). beta: prior-knowledge term (2 is optimal for Gaussians).
        kappa: secondary scaling; ``n + kappa > 0`` required.
    """

    alpha: float = 1.0
    beta: float = 2.0
    kappa: float = 0.0

    def __post_init__(self):
        for name in ("alpha", "beta", "kappa"):
            v = getattr(self, name)
            try:
                f = real_scalar(v, f"Unscented {name}", ConfigError)
            except (ShapeError, ConfigError):
                f = math.nan
            if not math.isfinite(f):
                raise ConfigError(f"Unscented {name} must be a finite number, got {v!r}")
            object.__setattr__(self, name, f)  # a 0-d array/tensor or numpy scalar is stored as a float
        if not self.alpha > 0:
            raise ConfigError(f"Unscented alpha must be > 0, got {self.alpha}")
        if not self.beta >= 0:  # Julier 2002, Wan & van der Merwe 2000: beta >= 0 (2 optimal for Gaussians)
            raise ConfigError(f"Unscented beta must be >= 0 (2 is optimal for Gaussian priors), got {self.beta:g}")

    def check(self, cond) -> None:
        require(cond, ("mean", "noise_cov"), "Unscented (UKF)")

    def sigma_points(self, belief: Gaussian) -> tuple[Tensor, Tensor, Tensor]:
        """Sigma points ``(*b, 2n+1, n)`` and the mean / covariance weights ``(2n+1,)`` each."""
        n = belief.dim
        if self.alpha**2 * (n + self.kappa) <= 0:
            raise ConfigError(f"Unscented needs alpha^2 (n + kappa) > 0; got n={n}, kappa={self.kappa}")
        scale, wm, wc = _ut_weights(n, float(self.alpha), float(self.beta), float(self.kappa),
                                    belief.mean.dtype)
        L = cholesky(belief.cov, name="UKF state covariance")  # jitter only if needed (reported)
        Lt = scale * L.transpose(-1, -2)  # (*b, n, n): row i = scaled column i of L
        mu = belief.mean.unsqueeze(-2)  # (*b, 1, n)
        pts = torch.cat([mu, mu + Lt, mu - Lt], dim=-2)  # (*b, 2n+1, n)
        return pts, wm, wc

    def __call__(self, cond, belief: Gaussian, inputs: Tensor | None) -> JointMoments:
        pts, wm, wc = self.sigma_points(belief)
        S_pts = pts.shape[-2]
        inp = None if inputs is None else inputs.unsqueeze(-2).expand(*inputs.shape[:-1], S_pts,
                                                                       inputs.shape[-1])
        Y = cond.mean(pts, inp)  # (*b, 2n+1, m)
        ybar = wm @ Y  # (*b, m)
        dY = Y - ybar.unsqueeze(-2)  # (*b, 2n+1, m)
        dX = pts - belief.mean.unsqueeze(-2)  # (*b, 2n+1, n)
        wdY = wc.unsqueeze(-1) * dY  # (*b, 2n+1, m)
        S = dY.transpose(-1, -2) @ wdY + cond.noise_cov(belief.mean, inputs)  # (*b, m, m)
        C = dX.transpose(-1, -2) @ wdY  # (*b, n, m)
        return JointMoments(ybar, S, C)


@dataclass(frozen=True)
class ExactMoments:
    """The conditional's own Gaussian-input moments (assumed-density filter; GP-ADF for our GPs).

    Uses ``cond.moments(μ, P, u) -> Moments(mean, cov incl. noise, cross_cov)``.
    """

    def check(self, cond) -> None:
        require(cond, ("moments",), "ExactMoments (ADF)")
        if getattr(cond, "moments_fn", True) is None:
            raise ConfigError("ExactMoments needs a conditional with exact moments; this one has no moments_fn")

    def __call__(self, cond, belief: Gaussian, inputs: Tensor | None) -> JointMoments:
        mo = cond.moments(belief.mean, belief.cov, inputs)
        return JointMoments(mo.mean, mo.cov, mo.cross_cov)
