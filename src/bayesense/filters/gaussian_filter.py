r"""One Gaussian filter, with the moment computation as a strategy (EKF, UKF, ADF).

Predict (inputs :math:`u_t`): :math:`x_t \mid y_{1:t-1} \approx \mathcal N(\hat x, \hat P)` with
:math:`\hat x = \mathbb E[f]`, :math:`\hat P = \mathrm{Cov}[f] + \mathbb E[Q]` from the strategy.

Update (Särkkä 2013, Alg. 5.4/5.14; Joseph 1964): from the strategy's :math:`\hat y, S, C`,

.. math::
    K = C S^{-1}, \quad \mu = \hat x + K (y - \hat y), \quad P = \hat P - C S^{-1} C^\top,

and :math:`\log p(y_t \mid y_{1:t-1}) \approx \log\mathcal N(y; \hat y, S)`. With
:math:`S = LL^\top` one triangular solve :math:`[W, w] = L^{-1}[C^\top, y-\hat y]` gives everything:
:math:`\mu = \hat x + W^\top w`, :math:`P = \hat P - W^\top W`, the log-likelihood from :math:`w`
and :math:`\log|L|`. When the strategy linearized (EKF: :math:`C = \hat P H^\top`,
:math:`S = H\hat P H^\top + R`) the covariance uses the Joseph form
:math:`(I-KH)\hat P(I-KH)^\top + KRK^\top` (:func:`bayesense.gaussian.joseph_update`), with
:math:`K^\top = L^{-\top}W`.

Robustness: every predicted and filtered covariance is symmetrized and checked by a Cholesky; one
that lost positive-definiteness is repaired (eigenvalues clipped to a small positive floor),
reported with :class:`~bayesense.errors.NumericalWarning` and flagged in ``repaired``; NaN/inf in
a belief raises :class:`~bayesense.errors.NonFiniteError` (a model function returned non-finite
values) instead of propagating.

Missing data: NaN/inf observations raise by default; ``missing="skip"`` predicts through them (a
trial's step is skipped when any component of its observation is non-finite; its
``log_likelihood`` is 0 and its ``innovation`` NaN). Non-finite inputs always raise.

The functions :func:`predict`, :func:`update`, :func:`step` are pure (belief in, belief out) and do
not validate values (hot path): they only make cheap type and shape checks (a Gaussian belief, a
moment strategy, ``y`` of the observation's size; a few µs per call); :func:`run` validates the whole
sequence once; :class:`GaussianFilter` is
a thin streaming shell over :func:`step` that validates each call. Everything is differentiable
(e.g. the log-likelihood w.r.t. model parameters); for speed, call inside ``torch.inference_mode()``
(autograd Jacobians of :class:`~bayesense.filters.ssm.AdditiveNoise` still work there).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch

from ..errors import ConfigError, NonFiniteError, NotPSDError, NumericalWarning, ShapeError
from ..gaussian import Gaussian, check_finite, check_psd, cholesky, joseph_update, rounding_rtol, symmetrize
from ._sequence import (
    check_inputs_fit,
    check_missing_policy,
    check_model_dims,
    check_model_dtype,
    check_model_object,
    check_pure_step,
    check_step,
    prepare_sequence,
)
from .moments import ExactMoments, Linearized, MomentStrategy, Unscented

Tensor = torch.Tensor
LOG2PI = math.log(2.0 * math.pi)


# ----------------------------------------------------------------------------------------------
# results
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Update:
    """Result of :func:`update`.

    Attributes:
        filtered: the posterior belief ``(*b, n)``.
        log_likelihood: ``(*b,)`` log N(y; ŷ, S) (0 where not observed).
        innovation: ``(*b, m)`` y − ŷ (NaN where not observed).
        innovation_cov: ``(*b, m, m)`` S.
        observed: ``(*b,)`` bool. repaired: ``(*b,)`` bool, the filtered covariance needed a repair.
    """

    filtered: Gaussian
    log_likelihood: Tensor
    innovation: Tensor
    innovation_cov: Tensor
    observed: Tensor
    repaired: Tensor


@dataclass(frozen=True)
class Step:
    """Result of one :func:`step`: predicted and filtered beliefs and the update's diagnostics.

    Attributes:
        predicted: belief over ``x_t`` given ``y_{1:t-1}``. filtered: given ``y_{1:t}``.
        log_likelihood: ``(*b,)`` log p(y_t | y_{1:t-1}) (0 where not observed).
        innovation: ``(*b, m)`` or ``None`` when no observation was given (predict-only step).
        innovation_cov: ``(*b, m, m)`` or ``None`` likewise.
        observed: ``(*b,)`` bool. repaired: ``(*b,)`` bool, a covariance needed a repair this step.
    """

    predicted: Gaussian
    filtered: Gaussian
    log_likelihood: Tensor
    innovation: Tensor | None
    innovation_cov: Tensor | None
    observed: Tensor
    repaired: Tensor


@dataclass(frozen=True)
class FilterResult:
    """A whole filtered sequence, time on dim ``-2`` of states (``(*b, T, n)``).

    Attributes:
        predicted: means ``(*b, T, n)``, covariances ``(*b, T, n, n)``.
        filtered: means ``(*b, T, n)``, covariances ``(*b, T, n, n)``.
        log_likelihoods: ``(*b, T)`` per-step log p(y_t | y_{1:t-1}).
        innovations: ``(*b, T, m)`` (NaN where not observed). innovation_covs: ``(*b, T, m, m)``.
        observed: ``(*b, T)`` bool. repaired: ``(*b, T)`` bool.
    """

    predicted: Gaussian
    filtered: Gaussian
    log_likelihoods: Tensor
    innovations: Tensor
    innovation_covs: Tensor
    observed: Tensor
    repaired: Tensor

    @property
    def log_likelihood(self) -> Tensor:
        """Total log marginal likelihood ``(*b,)``."""
        return self.log_likelihoods.sum(-1)

    @property
    def num_repairs(self) -> int:
        return int(self.repaired.sum())


# ----------------------------------------------------------------------------------------------
# numerics
# ----------------------------------------------------------------------------------------------
def repair_covariance(cov: Tensor, bad: Tensor | None = None) -> Tensor:
    """Nearest-PSD repair: symmetrize and clip eigenvalues at ``1e3·eps·max|λ|``.

    Args:
        cov: ``(*b, n, n)``. bad: ``(*b,)`` bool, which matrices to repair (all when ``None``).
    """
    if not isinstance(cov, torch.Tensor) or cov.dim() < 2 or cov.shape[-1] != cov.shape[-2]:
        raise ShapeError(f"repair_covariance needs a tensor (*b, n, n); got {type(cov).__name__} "
                         f"{tuple(getattr(cov, 'shape', ()))}")
    if not cov.is_floating_point():
        raise ShapeError(f"repair_covariance needs a floating-point covariance; got {cov.dtype}")
    if bad is not None:
        batch = cov.shape[:-2]
        if not isinstance(bad, torch.Tensor) or bad.dtype != torch.bool:
            raise ShapeError(f"the repair mask bad must be a bool tensor of the batch shape {tuple(batch)}; got "
                             f"{type(bad).__name__} {getattr(bad, 'dtype', '')}")
        try:
            ok = torch.broadcast_shapes(bad.shape, batch) == batch
        except RuntimeError:
            ok = False
        if not ok:
            raise ShapeError(f"the repair mask bad has shape {tuple(bad.shape)}; expected the covariances' batch "
                             f"shape {tuple(batch)} (one flag per matrix)")
    check_finite(cov, "covariance to repair")
    C = symmetrize(cov)
    evals, evecs = torch.linalg.eigh(C)
    floor = 1e3 * torch.finfo(C.dtype).eps * evals.abs().amax(-1, keepdim=True).clamp_min(
        torch.finfo(C.dtype).tiny)
    fixed = symmetrize((evecs * evals.clamp_min(floor).unsqueeze(-2)) @ evecs.transpose(-1, -2))
    return fixed if bad is None else torch.where(bad[..., None, None], fixed, cov)


def _refuse_indefinite_input(cov: Tensor) -> None:
    """On the slow (repair) path only: raise :class:`NotPSDError` when the belief covariance handed in
    has a clearly negative eigenvalue (below ``-rounding_rtol·max|λ|``: 1e-8 in float64), which a repair would hide. The filters'
    own beliefs are positive definite (checked by a Cholesky each step), so this only refuses a bad
    belief given to a pure step."""
    c = cov.detach()
    if not bool(torch.isfinite(c).all()):
        return  # NaN/inf: the NonFiniteError of the step reports it
    ev = torch.linalg.eigvalsh(symmetrize(c))
    worst = float((ev.amin(-1) / ev.abs().amax(-1).clamp_min(torch.finfo(ev.dtype).tiny)).amin())
    if worst < -rounding_rtol(ev.dtype):
        raise NotPSDError(f"the belief covariance handed to the filter step has a negative eigenvalue ({worst:.3g} × "
                          "its largest |eigenvalue|); expected a positive semi-definite covariance (validate beliefs "
                          "with Gaussian.create, or filter with run / GaussianFilter)")


def _checked(mean: Tensor, cov: Tensor, what: str, source: Tensor | None = None) -> tuple[Gaussian, Tensor]:
    """Symmetrized, finite, positive definite (repaired if needed) belief and the repair mask ``(*b,)``.

    ``source``: the covariance of the belief the step started from; when a repair is needed, one with
    a clearly negative eigenvalue raises :class:`NotPSDError` instead (slow path only)."""
    cov = 0.5 * (cov + cov.mT)
    _, info = torch.linalg.cholesky_ex(cov)
    bad = info != 0
    if not bool(torch.isfinite(mean).all() & ~bad.any()):
        if not (bool(torch.isfinite(cov).all()) and bool(torch.isfinite(mean).all())):
            raise NonFiniteError(
                f"the {what} belief became NaN/inf: a model function (mean, Jacobian, noise or moments) "
                "returned non-finite values for a finite belief"
            )
        if source is not None:
            _refuse_indefinite_input(source)
        warnings.warn(f"{what} covariance lost positive-definiteness in {int(bad.sum())} trial(s); "
                      "repaired by clipping its eigenvalues", NumericalWarning, stacklevel=3)
        cov = repair_covariance(cov, bad)
    return Gaussian(mean, cov), bad


def _factor_innovation_cov(S: Tensor, source: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor | None]:
    """Cholesky factor of S ``(*b, m, m)``; an indefinite S is repaired (warned) rather than raised
    (unless it comes from an indefinite belief covariance ``source``: :class:`NotPSDError`)."""
    L, info = torch.linalg.cholesky_ex(S)
    if not bool(info.any()):
        return S, L, None
    if not bool(torch.isfinite(S).all()):
        raise NonFiniteError("the innovation covariance S became NaN/inf: a model function returned "
                             "non-finite values for a finite belief")
    if source is not None:
        _refuse_indefinite_input(source)
    bad = info != 0
    warnings.warn(f"innovation covariance S lost positive-definiteness in {int(bad.sum())} trial(s); "
                  "repaired by clipping its eigenvalues", NumericalWarning, stacklevel=3)
    S = repair_covariance(S, bad)
    return S, cholesky(S, name="innovation covariance S"), bad


def _pair(moments):
    return (moments, moments) if not isinstance(moments, tuple) else moments


def _predict(belief: Gaussian, model, inputs, strategy) -> tuple[Gaussian, Tensor]:
    jm = strategy(model.transition, belief, inputs)
    return _checked(jm.mean, jm.cov, "predicted", belief.cov)


def _update(belief: Gaussian, model, y: Tensor, inputs, strategy, observed: Tensor | None) -> Update:
    jm = strategy(model.observation, belief, inputs)
    S, L, bad_S = _factor_innovation_cov(jm.cov, belief.cov)  # (*b, m, m), L L^T = S
    r = y - jm.mean  # (*b, m)
    if observed is not None:
        r = torch.where(observed.unsqueeze(-1), r, 0.0)
    P = belief.cov  # (*b, n, n)
    n = P.shape[-1]
    Ct = jm.cross_cov.mT  # (*b, m, n)
    if Ct.shape[:-2] != r.shape[:-1]:  # e.g. an unbatched belief meeting batched observations
        bs = torch.broadcast_shapes(Ct.shape[:-2], r.shape[:-1])
        Ct, r = Ct.expand(*bs, *Ct.shape[-2:]), r.expand(*bs, r.shape[-1])
    rhs = torch.cat([Ct, r.unsqueeze(-1)], dim=-1)  # (*b, m, n+1)
    Ww = torch.linalg.solve_triangular(L, rhs, upper=False)  # L^-1 [C^T, r]
    W, w = Ww[..., :n], Ww[..., n]  # (*b, m, n), (*b, m)
    mean = belief.mean + (w.unsqueeze(-2) @ W).squeeze(-2)  # mu + C S^-1 r = mu + W^T w
    if jm.jacobian is not None:
        Kt = torch.linalg.solve_triangular(L.mT, W, upper=True)  # (*b, m, n) = S^-1 C^T
        cov = joseph_update(P, Kt.mT, jm.jacobian, jm.noise_cov)
    else:
        cov = P - W.mT @ W  # P - C S^-1 C^T
    logdet = 2.0 * torch.log(L.diagonal(dim1=-2, dim2=-1)).sum(-1)
    ll = -0.5 * (w.pow(2).sum(-1) + logdet + y.shape[-1] * LOG2PI)  # (*b,)
    if observed is not None:
        o = observed.unsqueeze(-1)
        mean = torch.where(o, mean, belief.mean)
        cov = torch.where(o.unsqueeze(-1), cov, P)
        ll = torch.where(observed, ll, 0.0)
        r = torch.where(o, r, math.nan)
        obs_mask = observed.expand(ll.shape)
    else:
        obs_mask = torch.ones(ll.shape, dtype=torch.bool)
    filtered, bad = _checked(mean, cov, "filtered", P)
    if bad_S is not None:
        bad = bad | bad_S
    return Update(filtered, ll, r, S, obs_mask, bad)


# ----------------------------------------------------------------------------------------------
# pure steps
# ----------------------------------------------------------------------------------------------
def predict(belief: Gaussian, model, inputs: Tensor | None = None, *,
            moments: MomentStrategy | tuple[MomentStrategy, MomentStrategy]) -> Gaussian:
    """Predict ``x_t`` from the belief over ``x_{t-1}`` with the transition.

    Args:
        belief: ``(*b, n)``. model: a :class:`~bayesense.filters.ssm.StateSpaceModel`.
        inputs: ``(*b, k)`` known inputs of step ``t`` or ``None``.
        moments: a strategy, or a pair ``(transition strategy, observation strategy)``.

    Returns:
        The predicted belief ``(*b, n)`` (covariance repaired and warned about if it was not PD).

    Raises:
        ConfigError: ``belief`` is not a Gaussian, ``moments`` not a strategy. ShapeError: ``inputs``
        of the wrong shape (only such cheap checks; values are not validated).
    """
    inputs, _ = _check_pure(belief, model, moments, inputs, None, None)
    return _predict(belief, model, inputs, _pair(moments)[0])[0]


def update(belief: Gaussian, model, y: Tensor, inputs: Tensor | None = None, *,
           moments: MomentStrategy | tuple[MomentStrategy, MomentStrategy],
           observed: Tensor | None = None) -> Update:
    """Condition the (predicted) belief on ``y_t`` with the observation model.

    Args:
        belief: ``(*b, n)``. y: ``(*b, m)``. inputs: ``(*b, k)`` or ``None``.
        moments: a strategy, or a pair ``(transition, observation)``.
        observed: optional ``(*b,)`` bool; trials with False keep the prior (no update).

    Raises:
        ConfigError: ``belief`` is not a Gaussian, ``moments`` not a strategy. ShapeError: ``y`` missing
        or not ``(*b, m)`` with the observation's ``m``, ``inputs``/``observed`` of the wrong shape
        (only such cheap checks; values are not validated).
    """
    if y is None:
        raise ShapeError("update needs an observation y (*b, m); got None (use predict for a predict-only step)")
    inputs, y = _check_pure(belief, model, moments, inputs, y, observed, transition=False)
    return _update(belief, model, y, inputs, _pair(moments)[1], observed)


def step(belief: Gaussian, model, inputs: Tensor | None, y: Tensor | None, *,
         moments: MomentStrategy | tuple[MomentStrategy, MomentStrategy],
         observed: Tensor | None = None) -> Step:
    """One filter step: predict ``x_t`` with inputs ``u_t``, then update with ``y_t``.

    Pure; no value checks (hot path), only cheap type/shape ones; :func:`run` and :class:`GaussianFilter`
    validate.

    Args:
        belief: filtered belief over ``x_{t-1}``, ``(*b, n)``.
        model: a :class:`~bayesense.filters.ssm.StateSpaceModel`.
        inputs: ``(*b, k)`` or ``None``.
        y: ``(*b, m)``, or ``None`` for a predict-only step.
        moments: a strategy (:class:`Linearized`, :class:`Unscented`, :class:`ExactMoments`) or a
            pair ``(transition strategy, observation strategy)``.
        observed: optional ``(*b,)`` bool mask of the trials whose ``y`` is used.

    Raises:
        ConfigError: ``belief`` is not a Gaussian, ``moments`` not a strategy. ShapeError: ``y`` not
        ``(*b, m)`` with the observation's ``m``, ``inputs``/``observed`` of the wrong shape (only such
        cheap checks; values are not validated).
    """
    inputs, y = _check_pure(belief, model, moments, inputs, y, observed)
    return _step(belief, model, inputs, y, moments, observed)


def _step(belief: Gaussian, model, inputs: Tensor | None, y: Tensor | None, moments,
          observed: Tensor | None) -> Step:
    """:func:`step` without its checks (``run`` and ``GaussianFilter`` validated everything)."""
    mt, mo = _pair(moments)
    pred, bad_p = _predict(belief, model, inputs, mt)
    if y is None:
        zero = torch.zeros(pred.batch_shape, dtype=pred.mean.dtype)
        return Step(pred, pred, zero, None, None, torch.zeros(zero.shape, dtype=torch.bool), bad_p)
    u = _update(pred, model, y, inputs, mo, observed)
    return Step(pred, u.filtered, u.log_likelihood, u.innovation, u.innovation_cov, u.observed,
                bad_p | u.repaired)


def _check_pure(belief, model, moments, inputs, y, observed, transition: bool = True):
    """The pure steps' cheap checks (types and shapes, no pass over values): ``(inputs, y)`` as tensors."""
    if not isinstance(belief, Gaussian):
        raise ConfigError(f"belief must be a bayesense.gaussian.Gaussian, got {type(belief).__name__}")
    if type(moments) not in _BUILTIN_STRATEGIES:  # the fast path: one of ours, an instance
        _check_moments(moments)
    return check_pure_step(model, inputs, y, observed, belief.mean.dtype, belief.batch_shape,
                           transition=transition)


_BUILTIN_STRATEGIES = frozenset({Linearized, Unscented, ExactMoments})


def _check_moments(moments) -> None:
    parts = moments if isinstance(moments, tuple) else (moments,)
    if len(parts) != (2 if isinstance(moments, tuple) else 1) or not all(
            callable(m) and callable(getattr(m, "check", None)) and not isinstance(m, type) for m in parts):
        hint = " (a class: pass an instance, e.g. Linearized())" if any(isinstance(m, type) for m in parts) else ""
        raise ConfigError(f"moments must be a strategy (Linearized(), Unscented(), ExactMoments()) or a pair "
                          f"(transition strategy, observation strategy); got {moments!r}{hint}")


def _check_prior(prior, model) -> None:
    """The prior, once at the entry: a finite Gaussian with a PSD covariance of the model's state dim."""
    if not isinstance(prior, Gaussian):
        raise ConfigError(f"prior must be a bayesense.gaussian.Gaussian, got {type(prior).__name__}")
    if prior.dim != model.state_dim:
        raise ShapeError(f"prior has dimension {prior.dim} but the transition has dim {model.state_dim}")
    check_model_dtype(model, prior.mean.dtype, "prior mean and covariance")
    check_finite(prior.mean, "prior mean")
    check_psd(prior.cov, name="prior covariance")


_NO_PRIOR = object()


def _check_model(model, moments, prior=_NO_PRIOR) -> None:
    check_model_object(model)
    _check_moments(moments)
    mt, mo = _pair(moments)
    mt.check(model.transition)
    mo.check(model.observation)
    check_model_dims(model)
    if prior is not _NO_PRIOR:
        _check_prior(prior, model)


def run(prior: Gaussian, model, observations, inputs=None, *,
        moments: MomentStrategy | tuple[MomentStrategy, MomentStrategy],
        missing: str = "raise") -> FilterResult:
    """Filter a whole sequence (a batch of independent trials in one call).

    Validates once up front (shapes; NaN/inf → :class:`~bayesense.errors.NonFiniteError`), then
    loops :func:`step`.

    Args:
        prior: belief over ``x_0``, ``(*b, n)`` or ``(n,)`` (broadcast over trials).
        model: a :class:`~bayesense.filters.ssm.StateSpaceModel`.
        observations: ``(*b, T, m)``.
        inputs: ``(*b, T, k)`` known inputs per step, or ``None``.
        moments: strategy, or pair ``(transition, observation)``.
        missing: "raise" (default) or "skip" (predict without updating through non-finite
            observations).

    Returns:
        :class:`FilterResult`.
    """
    _check_model(model, moments, prior)
    seq = prepare_sequence(model.obs_dim, observations, inputs, missing, prior.batch_shape,
                           prior.mean.dtype)
    check_inputs_fit(model, None if seq.us is None else seq.us[0].shape[-1])
    n = prior.dim
    belief = Gaussian(prior.mean.expand(*seq.batch_shape, n), prior.cov.expand(*seq.batch_shape, n, n))
    preds_m, preds_c, filt_m, filt_c, lls, innov, icov, rep = ([] for _ in range(8))
    for t, y in enumerate(seq.ys):
        u = None if seq.us is None else seq.us[t]
        s = _step(belief, model, u, y, moments, seq.step_observed[t])
        belief = s.filtered
        preds_m.append(s.predicted.mean)
        preds_c.append(s.predicted.cov)
        filt_m.append(s.filtered.mean)
        filt_c.append(s.filtered.cov)
        lls.append(s.log_likelihood)
        innov.append(s.innovation)
        icov.append(s.innovation_cov)
        rep.append(s.repaired)

    def stk(xs, dim):
        b = len(seq.batch_shape)
        return torch.stack([x.expand((*seq.batch_shape, *x.shape[b:])) for x in xs], dim=b + dim)

    return FilterResult(
        predicted=Gaussian(stk(preds_m, 0), stk(preds_c, 0)),
        filtered=Gaussian(stk(filt_m, 0), stk(filt_c, 0)),
        log_likelihoods=stk(lls, 0),
        innovations=stk(innov, 0),
        innovation_covs=stk(icov, 0),
        observed=seq.observed,
        repaired=stk(rep, 0),
    )


# ----------------------------------------------------------------------------------------------
# streaming shell
# ----------------------------------------------------------------------------------------------
class GaussianFilter:
    """Streaming Gaussian filter: a thin stateful shell over :func:`step`.

    Example::

        kf = GaussianFilter(model, prior, moments=Linearized())
        for u, y in stream:
            out = kf.step(u, y)      # Step: predicted, filtered, log_likelihood, innovation, ...

    Args:
        model: a :class:`~bayesense.filters.ssm.StateSpaceModel`.
        prior: belief over ``x_0`` ``(*b, n)``.
        moments: strategy or pair ``(transition, observation)``.
        missing: "raise" or "skip" (non-finite observations predict without updating).
    """

    def __init__(self, model, prior: Gaussian, *, moments, missing: str = "raise"):
        _check_model(model, moments, prior)
        check_missing_policy(missing)
        self.model = model
        self.moments = moments
        self.missing = missing
        self._belief = prior
        self.t = 0
        self._inputs_k = -1  # the input size last checked against the model (-1: none yet)

    @property
    def belief(self) -> Gaussian:
        """The current filtered belief."""
        return self._belief

    def reset(self, prior: Gaussian) -> None:
        """Start again from ``prior`` (time index back to 0)."""
        _check_prior(prior, self.model)
        self._belief = prior
        self.t = 0

    def step(self, inputs=None, y=None) -> Step:
        """Advance one step with inputs ``u_t`` ``(*b, k)`` and observation ``y_t`` ``(*b, m)`` (or ``None``)."""
        u, y, observed = check_step(inputs, y, self.model.obs_dim, self.missing, self._belief.mean.dtype,
                                    self._belief.batch_shape)
        k = None if u is None else u.shape[-1]
        if k != self._inputs_k:  # the model's needs do not change: check each input size once
            check_inputs_fit(self.model, k)
            self._inputs_k = k
        s = _step(self._belief, self.model, u, y, self.moments, observed)
        self._belief = s.filtered
        self.t += 1
        return s


__all__ = ["FilterResult", "GaussianFilter", "Step", "Update", "predict",
           "repair_covariance", "run", "step", "update"]
