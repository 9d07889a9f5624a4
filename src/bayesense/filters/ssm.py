r"""State-space models that learned models plug into.

A state-space model is a pair of conditionals,

.. math::
    x_t \sim p(x_t \mid x_{t-1}, u_t) \quad\text{(transition)}, \qquad
    y_t \sim p(y_t \mid x_t, u_t) \quad\text{(observation)},

where :math:`u_t` is the per-step vector of *known inputs*: controls, and also known past
observations (the soft-robot DBN feeds :math:`u_t, u_{t-1}, y_{t-1}`). One inputs vector is given
per step and handed to both conditionals; each uses the components it needs.

Time convention: the filters start from a prior over :math:`x_0` and each step ``t = 1..T`` first
*predicts* :math:`x_t` with the transition (inputs :math:`u_t`), then *updates* with :math:`y_t`
(the same :math:`u_t`), like FilterPy's ``predict(); update(z)``.

Conditionals are duck-typed; each inference method uses a subset of the methods below and checks
for them once, up front (:class:`~bayesense.errors.ConfigError` when one is missing):

* ``dim`` — the output dimension ``m`` (everyone);
* ``mean(x, inputs)`` and ``noise_cov(x, inputs)`` — :class:`~bayesense.filters.moments.Unscented`
  (noise evaluated at the belief mean);
* ``linearize(x, inputs) -> Linearization`` — :class:`~bayesense.filters.moments.Linearized` (EKF);
* ``moments(mean, cov, inputs) -> Moments`` — :class:`~bayesense.filters.moments.ExactMoments`
  (assumed-density filter; GP-ADF with our GPs);
* ``sample(x, inputs, generator)`` — the particle filter's transition;
* ``log_likelihood(x, inputs, y)`` — the particle filter's observation (e.g. a CVAE decoder's
  likelihood marginalized over its latent samples).

Shapes: a conditional's callables receive ``x`` ``(..., n)`` and ``inputs`` ``(..., k)`` (or
``None`` for models without inputs) **with broadcast-compatible leading dims** (the filters expand inputs
over particles and sigma points) and must broadcast over those leading dims, each leading index
being an independent evaluation (this is what makes batched trials, sigma points and particles one
call).

:class:`AdditiveNoise` builds a conditional from callables, :func:`linear_gaussian` builds the
linear-Gaussian one, and :class:`~bayesense.filters.gp_conditional.GPConditional` adapts our GPs.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol, runtime_checkable

import torch

from ..checks import as_int
from ..errors import ConfigError, ShapeError
from ..gaussian import DEFAULT_DTYPE, as_tensor, check_finite, check_psd, cholesky
from ..models.moments import Moments  # (mean, cov incl. noise, cross_cov): the type our GPs return

Tensor = torch.Tensor
LOG2PI = math.log(2.0 * math.pi)


class Linearization(NamedTuple):
    """A conditional linearized at a point: ``out ≈ mean + jacobian (x' - x) + noise``.

    Attributes:
        mean: ``(..., m)`` conditional mean at ``x``.
        jacobian: ``(..., m, n)`` d mean / d x at ``x``.
        noise_cov: ``(..., m, m)`` or ``(m, m)`` additive noise covariance at ``x``.
    """

    mean: Tensor
    jacobian: Tensor
    noise_cov: Tensor


@runtime_checkable
class GaussianConditional(Protocol):
    """What the Gaussian filter's strategies may call (each uses a subset; see the module doc)."""

    dim: int

    def mean(self, x: Tensor, inputs: Tensor | None) -> Tensor: ...

    def noise_cov(self, x: Tensor, inputs: Tensor | None) -> Tensor: ...

    def linearize(self, x: Tensor, inputs: Tensor | None) -> Linearization: ...

    def moments(self, mean: Tensor, cov: Tensor, inputs: Tensor | None) -> Moments: ...


@runtime_checkable
class SamplingConditional(Protocol):
    """What the particle filter calls: a sampler (transition) and a log-likelihood (observation)."""

    dim: int

    def sample(self, x: Tensor, inputs: Tensor | None, generator: torch.Generator) -> Tensor: ...

    def log_likelihood(self, x: Tensor, inputs: Tensor | None, y: Tensor) -> Tensor: ...


def require(cond, methods: tuple[str, ...], who: str) -> None:
    """Raise :class:`ConfigError` unless ``cond`` offers every method in ``methods``."""
    missing = [m for m in methods if not callable(getattr(cond, m, None))]
    if missing:
        raise ConfigError(
            f"{who} needs a conditional with method(s) {missing}; {type(cond).__name__} does not offer them"
        )


def autograd_jacobian(fn: Callable[[Tensor, Tensor | None], Tensor], x: Tensor, inputs: Tensor | None):
    """Mean and Jacobian of a broadcasting function by reverse-mode autograd.

    ``fn`` must treat leading dims independently, so one backward pass per output dim (``m`` in
    all) gives the whole batch's Jacobian rows. Works inside ``torch.inference_mode()``. When grad
    mode is on the Jacobian is built with ``create_graph=True`` (differentiable).

    Args:
        fn: ``(x (..., n), inputs (..., k) | None) -> (..., m)``.
        x: ``(..., n)``. inputs: ``(..., k)`` or ``None``.

    Returns:
        ``(mean (..., m), jacobian (..., m, n))``.

    Raises:
        ConfigError: ``fn`` is not callable. ShapeError: ``x`` is not a floating-point tensor.
    """
    if not callable(fn):
        raise ConfigError(f"autograd_jacobian needs a callable fn(x, inputs) -> (..., m); got {type(fn).__name__}")
    if not isinstance(x, Tensor) or not x.is_floating_point() or x.dim() < 1:
        raise ShapeError(f"autograd_jacobian needs x as a floating-point tensor (..., n); got {type(x).__name__} "
                         f"{getattr(x, 'dtype', '')} {tuple(getattr(x, 'shape', ()))}")
    if torch.is_inference_mode_enabled():
        with torch.inference_mode(False):
            xc = x.clone()
            ic = None if inputs is None else inputs.clone()
            y, J = autograd_jacobian(fn, xc, ic)
        return y.detach(), J.detach()
    # Differentiable mode only when grad mode is on and the output depends on something that
    # requires grad (x itself or the model's parameters); otherwise no graph is kept.
    y_plain = fn(x, inputs) if torch.is_grad_enabled() else None
    differentiable = y_plain is not None and y_plain.requires_grad
    with torch.enable_grad():
        xg = x if (differentiable and x.requires_grad) else x.detach().requires_grad_(True)
        y = fn(xg, inputs)
        rows = []
        for i in range(y.shape[-1]):
            (g,) = torch.autograd.grad(y[..., i].sum(), xg, retain_graph=True, create_graph=differentiable,
                                       allow_unused=True)
            rows.append(torch.zeros_like(xg) if g is None else g)
    J = torch.stack(rows, dim=-2)  # (..., m, n)
    if differentiable:
        return (y if x.requires_grad else y_plain), J
    return y.detach(), J.detach()


def _psd_factor(cov: Tensor) -> Tensor:
    """A square root ``L`` with ``L L^T = cov`` for a PSD (possibly singular) covariance ``(..., m, m)``."""
    L, info = torch.linalg.cholesky_ex(cov)
    if not bool((info != 0).any()):
        return L
    evals, evecs = torch.linalg.eigh(0.5 * (cov + cov.transpose(-1, -2)))
    return evecs * evals.clamp_min(0.0).sqrt().unsqueeze(-2)


def gaussian_log_likelihood(y: Tensor, mean: Tensor, cov: Tensor) -> Tensor:
    """log N(y | mean, cov) with a Cholesky factorization; broadcasting.

    Args:
        y: ``(..., m)``. mean: ``(..., m)``. cov: ``(..., m, m)`` positive definite. Tensors, or
            arrays/lists of real numbers (converted to the dtype of the tensors given, else float64).

    Returns:
        ``(...,)``; ``-inf`` only where a finite residual is so large its density underflows.

    Raises:
        ShapeError: not real numbers, or the sizes do not match. NonFiniteError: NaN/inf in ``y``,
        ``mean`` or ``cov`` (found from a non-finite result, so the finite case costs nothing extra).
        NotPSDError: ``cov`` not positive definite (even with jitter).
    """
    if not (isinstance(y, Tensor) and isinstance(mean, Tensor) and isinstance(cov, Tensor)):
        dtype = next((t.dtype for t in (y, mean, cov) if isinstance(t, Tensor) and t.is_floating_point()),
                     DEFAULT_DTYPE)
        y, mean, cov = (as_tensor(t, dtype, name) for t, name in ((y, "y"), (mean, "mean"), (cov, "cov")))
    if y.dim() < 1 or mean.dim() < 1 or cov.dim() < 2 or y.shape[-1:] != mean.shape[-1:] or \
            cov.shape[-2:] != (mean.shape[-1], mean.shape[-1]):
        raise ShapeError(f"gaussian_log_likelihood needs y (..., m), mean (..., m) and cov (..., m, m) with one m; "
                         f"got {tuple(y.shape)}, {tuple(mean.shape)}, {tuple(cov.shape)}")
    L, info = torch.linalg.cholesky_ex(cov)
    if bool((info != 0).any()):
        L = cholesky(cov, name="observation noise covariance")
    ll = _log_likelihood_factored(y - mean, L, 2.0 * torch.log(L.diagonal(dim1=-2, dim2=-1)).sum(-1))
    if not math.isfinite(float(ll.detach().sum())):  # one reduction (a NaN or ±inf anywhere shows in the sum)
        for t, name in ((y, "y"), (mean, "mean"), (cov, "cov")):
            check_finite(t, f"gaussian_log_likelihood {name}")
    return ll


def _log_likelihood_factored(r: Tensor, L: Tensor, logdet: Tensor) -> Tensor:
    """log N(r | 0, L L^T) ``(...,)`` for residuals ``r`` ``(..., m)``; one flat solve when ``L`` is shared."""
    m = r.shape[-1]
    if L.dim() == 2:  # one factor for every leading index: a single (m, M) triangular solve
        w = torch.linalg.solve_triangular(L, r.reshape(-1, m).mT, upper=False).mT.reshape(r.shape)
    else:
        w = torch.linalg.solve_triangular(L, r.unsqueeze(-1), upper=False).squeeze(-1)
    return -0.5 * (w.pow(2).sum(-1) + logdet + m * LOG2PI)


@dataclass(frozen=True)
class AdditiveNoise:
    r"""A conditional with additive Gaussian noise built from callables.

    .. math:: \mathrm{out} = f(x, u) + \varepsilon, \qquad \varepsilon \sim \mathcal N(0, Q(x, u)).

    Args:
        dim: output dimension ``m``.
        mean_fn: ``f(x (..., n), inputs (..., k) | None) -> (..., m)``; must broadcast.
        noise: ``Q`` as a constant ``(m, m)`` tensor, or a callable
            ``(x, inputs) -> (..., m, m)`` (state dependent, e.g. a GP's predictive variance).
        jacobian_fn: optional analytic Jacobian ``(x, inputs) -> (..., m, n)``; without it
            :meth:`linearize` uses autograd on ``mean_fn``.
        moments_fn: optional exact Gaussian-input moments
            ``(mean (..., n), cov (..., n, n), inputs) -> Moments`` (``cov`` incl. noise).
        sample_fn: optional sampler ``(x, inputs, generator) -> (..., m)``; default
            ``f(x) + chol(Q) ε``.
        log_likelihood_fn: optional ``(x, inputs, y) -> (...,)``; default ``log N(y | f(x), Q)``.
        num_inputs: optional number of input components the callables read (``k``); when given the
            filters check the inputs against it once, up front (:meth:`check_inputs`).
    """

    dim: int
    mean_fn: Callable[[Tensor, Tensor | None], Tensor]
    noise: Tensor | Callable[[Tensor, Tensor | None], Tensor]
    jacobian_fn: Callable[[Tensor, Tensor | None], Tensor] | None = None
    moments_fn: Callable[[Tensor, Tensor, Tensor | None], Moments] | None = None
    sample_fn: Callable[[Tensor, Tensor | None, torch.Generator], Tensor] | None = None
    log_likelihood_fn: Callable[[Tensor, Tensor | None, Tensor], Tensor] | None = None
    num_inputs: int | None = None
    _noise_factor: Tensor | None = field(default=None, init=False, repr=False, compare=False)
    _noise_chol: tuple | None = field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self):
        n = as_int(self.dim)
        if n is None or n < 1:
            raise ConfigError(f"AdditiveNoise dim must be an integer >= 1, got {self.dim!r}")
        object.__setattr__(self, "dim", n)
        for name in ("mean_fn", "jacobian_fn", "moments_fn", "sample_fn", "log_likelihood_fn"):
            f = getattr(self, name)
            if (f is not None or name == "mean_fn") and not callable(f):
                raise ConfigError(f"AdditiveNoise {name} must be callable, got {type(f).__name__}")
        if self.num_inputs is not None and (as_int(self.num_inputs) is None or self.num_inputs < 0):
            raise ConfigError(f"AdditiveNoise num_inputs must be an integer >= 0 or None, got {self.num_inputs!r}")
        if self.noise is None:
            raise ConfigError("AdditiveNoise needs a noise covariance (m, m) or a callable; got None")
        if not callable(self.noise):
            Q = as_tensor(self.noise, name="noise")
            if Q.shape[-2:] != (self.dim, self.dim):
                raise ShapeError(f"noise covariance must end in ({self.dim}, {self.dim}); got {tuple(Q.shape)}")
            check_psd(Q, name="noise covariance")
            object.__setattr__(self, "noise", Q)
            object.__setattr__(self, "_noise_factor", _psd_factor(Q))
            L, info = torch.linalg.cholesky_ex(Q)
            if not bool(info.any()):  # PD: cache the factor and log-determinant for the likelihood
                object.__setattr__(self, "_noise_chol", (L, 2.0 * torch.log(L.diagonal(dim1=-2, dim2=-1)).sum(-1)))

    def check_inputs(self, k: int | None) -> None:
        """Raise :class:`ShapeError` unless inputs of ``k`` components (``None``: none) suit ``num_inputs``."""
        if self.num_inputs is None or self.num_inputs == 0:
            return
        if k is None:
            raise ShapeError(f"this conditional reads {self.num_inputs} input component(s); inputs are required")
        if k != self.num_inputs:
            raise ShapeError(f"this conditional reads inputs of {self.num_inputs} component(s); got inputs with {k}")

    def mean(self, x: Tensor, inputs: Tensor | None) -> Tensor:
        """Conditional mean ``(..., m)`` for ``x`` ``(..., n)``."""
        return self.mean_fn(x, inputs)

    def noise_cov(self, x: Tensor, inputs: Tensor | None) -> Tensor:
        """Noise covariance ``(m, m)`` (constant) or ``(..., m, m)``."""
        return self.noise(x, inputs) if callable(self.noise) else self.noise

    def linearize(self, x: Tensor, inputs: Tensor | None) -> Linearization:
        """Mean, Jacobian ``(..., m, n)`` (supplied or autograd) and noise at ``x`` ``(..., n)``."""
        if self.jacobian_fn is not None:
            mean, J = self.mean_fn(x, inputs), self.jacobian_fn(x, inputs)
        else:
            mean, J = autograd_jacobian(self.mean_fn, x, inputs)
        return Linearization(mean, J, self.noise_cov(x, inputs))

    def moments(self, mean: Tensor, cov: Tensor, inputs: Tensor | None) -> Moments:
        """Exact Gaussian-input moments (only when ``moments_fn`` was given)."""
        if self.moments_fn is None:
            raise ConfigError("this AdditiveNoise conditional has no moments_fn; ExactMoments needs one")
        return self.moments_fn(mean, cov, inputs)

    def sample(self, x: Tensor, inputs: Tensor | None, generator: torch.Generator) -> Tensor:
        """One draw per leading index: ``(..., m)`` for ``x`` ``(..., n)``."""
        if self.sample_fn is not None:
            return self.sample_fn(x, inputs, generator)
        mean = self.mean_fn(x, inputs)
        L = self._noise_factor if self._noise_factor is not None else _psd_factor(self.noise_cov(x, inputs))
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        if L.dim() == 2:
            return mean + eps @ L.mT
        return mean + (L @ eps.unsqueeze(-1)).squeeze(-1)

    def log_likelihood(self, x: Tensor, inputs: Tensor | None, y: Tensor) -> Tensor:
        """``log p(y | x)`` ``(...,)`` for ``x`` ``(..., n)``, ``y`` ``(..., m)``."""
        if self.log_likelihood_fn is not None:
            return self.log_likelihood_fn(x, inputs, y)
        if self._noise_chol is not None:
            return _log_likelihood_factored(y - self.mean_fn(x, inputs), *self._noise_chol)
        return gaussian_log_likelihood(y, self.mean_fn(x, inputs), self.noise_cov(x, inputs))


def linear_gaussian(F, noise_cov, control_matrix=None, offset=None) -> AdditiveNoise:
    r"""The linear-Gaussian conditional :math:`\mathrm{out} = F x + G u + b + \varepsilon`, :math:`\varepsilon\sim\mathcal N(0, Q)`.

    Exact linearization and exact moments (:math:`FΣF^T + Q`, cross-cov :math:`ΣF^T`), so every
    Gaussian-filter strategy reduces to the Kalman filter on it.

    Args:
        F: ``(m, n)``. noise_cov: ``(m, m)``. control_matrix: ``G`` ``(m, k)`` or ``None``.
        offset: ``b`` ``(m,)`` or ``None``.
    """
    F = as_tensor(F, DEFAULT_DTYPE, "F")
    if F.dim() != 2 or F.numel() == 0:
        raise ShapeError(f"F must be a non-empty matrix (m, n); got shape {tuple(F.shape)}")
    check_finite(F, "F")
    m = F.shape[0]
    G = None if control_matrix is None else check_finite(as_tensor(control_matrix, name="control_matrix"),
                                                         "control_matrix")
    if G is not None and (G.dim() != 2 or G.shape[0] != m):
        raise ShapeError(f"control_matrix must have shape ({m}, k); got {tuple(G.shape)}")
    b = None if offset is None else check_finite(as_tensor(offset, name="offset"), "offset")
    if b is not None and b.shape != (m,):
        raise ShapeError(f"offset must have shape ({m},); got {tuple(b.shape)}")
    Ft = F.T

    def mean_fn(x, inputs):
        out = x @ Ft
        if G is not None:
            if inputs is None:
                raise ShapeError("this linear-Gaussian model has a control matrix; inputs are required")
            out = out + inputs @ G.T
        return out if b is None else out + b

    def jac_fn(x, inputs):
        return F.expand(*x.shape[:-1], *F.shape)

    Q = as_tensor(noise_cov, name="noise_cov")

    def moments_fn(mean, cov, inputs):
        PFt = cov @ Ft  # (..., n, m)
        return Moments(mean_fn(mean, inputs), F @ PFt + Q, PFt)

    return AdditiveNoise(m, mean_fn, Q, jacobian_fn=jac_fn, moments_fn=moments_fn,
                         num_inputs=None if G is None else G.shape[1])


@dataclass(frozen=True)
class StateSpaceModel:
    """A transition and an observation conditional (see the module docstring for the time convention).

    Attributes:
        transition: conditional of ``x_t`` given ``x_{t-1}`` and inputs; ``transition.dim == n``.
        observation: conditional of ``y_t`` given ``x_t`` and inputs; ``observation.dim == m``.
    """

    transition: object
    observation: object

    @property
    def state_dim(self) -> int:
        return int(self.transition.dim)

    @property
    def obs_dim(self) -> int:
        return int(self.observation.dim)
