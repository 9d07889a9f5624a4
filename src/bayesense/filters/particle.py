r"""Bootstrap particle filter with particles batched as one tensor.

Step ``t`` (Gordon, Salmond & Smith 1993; Doucet & Johansen 2009, Alg. "SIS with resampling";
paper 001, Algorithm 1), from weighted particles :math:`\{x^i_{t-1}, w^i_{t-1}\}`:

1. propagate :math:`x^i_t \sim p(x_t \mid x^i_{t-1}, u_t)` (the transition's ``sample``);
2. weight :math:`\log \tilde w^i_t = \log w^i_{t-1} + \log p(y_t \mid x^i_t, u_t)` (log domain);
3. log marginal likelihood increment :math:`\log \sum_i w^i_{t-1} p(y_t \mid x^i_t)`
   (log-sum-exp; its exponential is an unbiased estimate of :math:`p(y_t\mid y_{1:t-1})`);
4. estimates (weighted mean and covariance) from the normalized weights;
5. if :math:`\mathrm{ESS} = 1/\sum_i (w^i_t)^2 < \tau N`, resample (systematic by default) and
   reset the weights to :math:`1/N`.

Shapes: particles ``(*b, N, n)``, log-weights ``(*b, N)`` (normalized: log-sum-exp 0), where
``*b`` are independent trials. Randomness comes only from the explicit ``generator``.

All-zero weights (every particle has likelihood 0, i.e. log-likelihood −inf, in a trial): the
update is skipped for that trial — its particles are reset to the predictive ones (propagated,
with the previous weights) — the step's log-likelihood is −inf (the estimate of the likelihood is
truly 0), the trial is flagged ``degenerate`` and a :class:`~bayesense.errors.NumericalWarning` is
emitted. NaN or +inf log-likelihoods raise :class:`~bayesense.errors.NonFiniteError`.

Missing data: as in the Gaussian filter, ``missing="raise"`` (default) or ``"skip"`` (predict
without weighting through non-finite observations).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import torch

from ..checks import as_int, real_scalar
from ..errors import ConfigError, NonFiniteError, NumericalWarning, OutOfDomainError, ShapeError
from ..gaussian import Gaussian, check_finite, check_generator, check_psd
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
from .resampling import Resampler, get_resampler, is_builtin, systematic, unchecked
from .ssm import require

Tensor = torch.Tensor


@dataclass(frozen=True)
class ParticleBelief:
    """Weighted particles.

    Attributes:
        particles: ``(*b, N, n)``.
        log_weights: ``(*b, N)`` normalized (``logsumexp(log_weights, -1) == 0``).
    """

    particles: Tensor
    log_weights: Tensor

    def __post_init__(self):
        # shape/dtype checks only (they run on every step); values are checked at the filters' entry
        x, lw = self.particles, self.log_weights
        if not (isinstance(x, torch.Tensor) and isinstance(lw, torch.Tensor)):
            raise ShapeError(f"particles and log_weights must be torch tensors; got {type(x).__name__} and "
                             f"{type(lw).__name__}")
        if x.dim() < 2 or lw.shape != x.shape[:-1]:
            raise ShapeError(
                f"particles must be (*b, N, n) and log_weights (*b, N); got {tuple(x.shape)} "
                f"and {tuple(lw.shape)}"
            )
        if x.shape[-2] == 0 or x.shape[-1] == 0:
            raise ShapeError(f"a particle belief needs at least one particle of dimension >= 1; got {tuple(x.shape)}")
        if x.dtype != lw.dtype or not x.is_floating_point():
            raise ShapeError(f"particles and log_weights must share one floating-point dtype; got {x.dtype} "
                             f"and {lw.dtype}")

    @classmethod
    def uniform(cls, particles: Tensor) -> ParticleBelief:
        """Equally weighted particles ``(*b, N, n)``."""
        if not isinstance(particles, torch.Tensor) or particles.dim() < 2 or particles.shape[-2] < 1:
            raise ShapeError(f"particles must be a tensor (*b, N, n) with N >= 1; got {type(particles).__name__} "
                             f"{tuple(getattr(particles, 'shape', ()))}")
        if not particles.is_floating_point():
            raise ShapeError(f"particles must be floating point, got {particles.dtype}")
        N = particles.shape[-2]
        return cls(particles, torch.full(particles.shape[:-1], -math.log(N), dtype=particles.dtype))

    @classmethod
    def from_gaussian(cls, belief: Gaussian, num_particles: int, generator: torch.Generator) -> ParticleBelief:
        """``num_particles`` equally weighted draws from a Gaussian belief ``(*b, n)``."""
        N = as_int(num_particles)
        if N is None or N < 1:
            raise ConfigError(f"num_particles must be an integer >= 1, got {num_particles!r}")
        num_particles = N
        if not isinstance(belief, Gaussian):
            raise ConfigError(f"belief must be a bayesense.gaussian.Gaussian, got {type(belief).__name__}")
        check_generator(generator)
        check_finite(belief.mean, "belief mean")
        check_psd(belief.cov, name="belief covariance")
        x = belief.sample(int(num_particles), generator)  # (N, *b, n)
        return cls.uniform(torch.movedim(x, 0, -2).contiguous())

    @property
    def num_particles(self) -> int:
        return self.particles.shape[-2]

    @property
    def dim(self) -> int:
        return self.particles.shape[-1]

    @property
    def batch_shape(self) -> torch.Size:
        return self.particles.shape[:-2]

    @property
    def weights(self) -> Tensor:
        """Normalized weights ``(*b, N)``."""
        return self.log_weights.exp()

    def mean(self) -> Tensor:
        """Weighted mean ``(*b, n)``."""
        return _weighted_moments(self.particles, self.weights)[0]

    def cov(self) -> Tensor:
        """Weighted covariance ``(*b, n, n)`` (no small-sample correction)."""
        return _weighted_moments(self.particles, self.weights)[1]

    def ess(self) -> Tensor:
        """Effective sample size ``1 / Σ w²`` ``(*b,)``."""
        return torch.exp(-torch.logsumexp(2.0 * self.log_weights, dim=-1))

    def to_gaussian(self) -> Gaussian:
        """The moment-matched Gaussian ``(*b, n)``."""
        m, c = _weighted_moments(self.particles, self.weights)
        return Gaussian(m, c)


def _weighted_moments(x: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
    """Mean ``(*b, n)`` and covariance ``(*b, n, n)`` of particles ``x`` ``(*b, N, n)`` with weights ``(*b, N)``."""
    mean = (w.unsqueeze(-2) @ x).squeeze(-2)  # (*b, n)
    d = x - mean.unsqueeze(-2)  # (*b, N, n)
    cov = d.transpose(-1, -2) @ (w.unsqueeze(-1) * d)  # (*b, n, n)
    return mean, 0.5 * (cov + cov.transpose(-1, -2))


@dataclass(frozen=True)
class PFStep:
    """Result of one :func:`pf_step`.

    Attributes:
        belief: the particles to carry to the next step (after resampling, if it happened).
        mean: ``(*b, n)`` weighted filtered mean (before resampling). cov: ``(*b, n, n)``.
        log_likelihood: ``(*b,)`` estimate of log p(y_t | y_{1:t-1}) (0 unobserved, −inf degenerate).
        ess: ``(*b,)`` effective sample size after weighting, before resampling.
        resampled: ``(*b,)`` bool. degenerate: ``(*b,)`` bool (all weights were zero).
        observed: ``(*b,)`` bool.
    """

    belief: ParticleBelief
    mean: Tensor
    cov: Tensor
    log_likelihood: Tensor
    ess: Tensor
    resampled: Tensor
    degenerate: Tensor
    observed: Tensor


@dataclass(frozen=True)
class PFResult:
    """A whole particle-filtered sequence (time on dim ``-2`` of states).

    Attributes:
        means: ``(*b, T, n)``. covs: ``(*b, T, n, n)``. log_likelihoods: ``(*b, T)``.
        ess: ``(*b, T)``. resampled, degenerate, observed: ``(*b, T)`` bool.
        final: the particle belief after the last step.
    """

    means: Tensor
    covs: Tensor
    log_likelihoods: Tensor
    ess: Tensor
    resampled: Tensor
    degenerate: Tensor
    observed: Tensor
    final: ParticleBelief

    @property
    def log_likelihood(self) -> Tensor:
        """Estimated total log marginal likelihood ``(*b,)``."""
        return self.log_likelihoods.sum(-1)

    @property
    def filtered(self) -> Gaussian:
        """The filtered means and covariances as a (moment-matched) Gaussian ``(*b, T, n)``."""
        return Gaussian(self.means, self.covs)


def _expand_to(t: Tensor | None, x: Tensor) -> Tensor | None:
    """``(*b, k)`` -> ``(*b, N, k)`` matching particles ``x`` ``(*b, N, n)``."""
    if t is None:
        return None
    return t.unsqueeze(-2).expand(*x.shape[:-1], t.shape[-1])


def _check_threshold(ess_threshold: float) -> float:
    """The threshold as a float (a number, or a 0-d array/tensor holding one), in [0, 1]."""
    try:
        v = real_scalar(ess_threshold, "ess_threshold", ConfigError)
    except ShapeError as exc:
        raise ConfigError(str(exc)) from exc
    if not 0.0 <= v <= 1.0:  # also refuses NaN
        raise ConfigError(f"ess_threshold is a fraction of N in [0, 1]; got {ess_threshold!r}")
    return v


def pf_step(belief: ParticleBelief, model, inputs: Tensor | None, y: Tensor | None, *,
            generator: torch.Generator, resample: Resampler = systematic, ess_threshold: float = 0.5,
            observed: Tensor | None = None) -> PFStep:
    """One bootstrap particle-filter step (propagate, weight, estimate, maybe resample).

    Pure; no value checks (hot path), only cheap type/shape ones (a particle belief, a generator, ``y``
    of the observation's size, a valid ``ess_threshold`` and resampler); :func:`pf_run` and
    :class:`ParticleFilter` validate. The output of a resampler other than the built-in ones is checked
    (an int64 tensor ``(*b, N)`` of indices in ``0..N-1``).

    Args:
        belief: particles over ``x_{t-1}`` ``(*b, N, n)`` (carrying the full batch shape).
        model: a :class:`~bayesense.filters.ssm.StateSpaceModel` whose transition has
            ``sample(x (*b, N, n), inputs (*b, N, k), generator) -> (*b, N, n)`` and whose observation
            has ``log_likelihood(x (*b, N, n), inputs (*b, N, k), y (*b, N, m)) -> (*b, N)``.
        inputs: ``(*b, k)`` or ``None``. y: ``(*b, m)`` or ``None`` (predict only).
        generator: the random stream (propagation and resampling).
        resample: a resampling function (:mod:`~bayesense.filters.resampling`).
        ess_threshold: resample when ESS < ``ess_threshold · N`` (0 never, 1 whenever not uniform).
        observed: optional ``(*b,)`` bool mask of the trials whose ``y`` is used.

    Raises:
        ConfigError: not a ParticleBelief, generator, resampler or threshold in [0, 1]. ShapeError:
        ``y``/``inputs``/``observed`` of the wrong shape, or a resampler's output of the wrong shape or
        dtype. OutOfDomainError: a resampler returned indices outside ``0..N-1``.
    """
    if not isinstance(belief, ParticleBelief):
        raise ConfigError(f"belief must be a ParticleBelief, got {type(belief).__name__}")
    check_generator(generator)
    if not callable(resample):
        resample = get_resampler(resample)  # a name; anything else is a ConfigError
    if not (type(ess_threshold) is float and 0.0 <= ess_threshold <= 1.0):
        ess_threshold = _check_threshold(ess_threshold)
    inputs, y = check_pure_step(model, inputs, y, observed, belief.particles.dtype, belief.batch_shape, into=True)
    return _pf_step(belief, model, inputs, y, generator, resample, ess_threshold, observed)


_INT_DTYPES = (torch.int64, torch.int32, torch.int16, torch.int8, torch.uint8)


def _check_resampled(idx, w: Tensor, resample) -> Tensor:
    """The ancestors a user resampler returned: an integer tensor of the weights' shape, in ``0..N-1``."""
    who = f"resample={getattr(resample, '__name__', None) or type(resample).__name__}"
    if not isinstance(idx, torch.Tensor) or idx.dtype not in _INT_DTYPES:
        raise ShapeError(f"the resampler {who} must return an integer (int64) tensor of ancestor indices "
                         f"{tuple(w.shape)}; got {type(idx).__name__} {getattr(idx, 'dtype', '')}")
    if idx.shape != w.shape:
        raise ShapeError(f"the resampler {who} must return ancestor indices of the weights' shape {tuple(w.shape)} "
                         f"(*b, N); got shape {tuple(idx.shape)}")
    N = w.shape[-1]
    lo, hi = int(idx.min()), int(idx.max())
    if lo < 0 or hi >= N:
        raise OutOfDomainError(f"the resampler {who} returned ancestor indices {lo}..{hi}; expected indices of the "
                               f"N={N} particles, in 0..{N - 1}")
    return idx if idx.dtype == torch.int64 else idx.to(torch.int64)


def _pf_step(belief: ParticleBelief, model, inputs: Tensor | None, y: Tensor | None, generator: torch.Generator,
             resample: Resampler, ess_threshold: float, observed: Tensor | None) -> PFStep:
    """:func:`pf_step` without its entry checks (``pf_run`` and ``ParticleFilter`` validated everything)."""
    x_prev, lw_prev = belief.particles, belief.log_weights
    N = x_prev.shape[-2]
    x = model.transition.sample(x_prev, _expand_to(inputs, x_prev), generator)  # (*b, N, n)
    batch = x.shape[:-2]
    no = torch.zeros(batch, dtype=torch.bool)
    if y is None:
        lw, inc, degenerate, obs = lw_prev.expand(x.shape[:-1]), torch.zeros(batch, dtype=x.dtype), no, no
    else:
        ll = model.observation.log_likelihood(x, _expand_to(inputs, x), _expand_to(y, x))  # (*b, N)
        if observed is not None:
            ll = torch.where(observed.unsqueeze(-1), ll, 0.0)
            obs = observed.expand(batch)
        else:
            obs = ~no
        a = lw_prev + ll  # (*b, N)
        inc = torch.logsumexp(a, dim=-1)  # (*b,)
        degenerate = no
        if not bool(torch.isfinite(inc).all()):
            if bool(torch.isnan(ll).any()) or bool((ll == math.inf).any()):
                raise NonFiniteError("the observation log_likelihood returned NaN or +inf for some particles")
            degenerate = inc == -math.inf  # (*b,)
            warnings.warn(
                f"all particle weights are zero in {int(degenerate.sum())} trial(s); their particles are "
                "reset to the predictive ones (update skipped, log-likelihood -inf)",
                NumericalWarning, stacklevel=2)
            a = torch.where(degenerate.unsqueeze(-1), lw_prev.expand(a.shape), a)
            norm = torch.where(degenerate, 0.0, inc)
            lw = a - norm.unsqueeze(-1)
        else:
            lw = a - inc.unsqueeze(-1)
    w = lw.exp()
    mean, cov = _weighted_moments(x, w)
    ess = torch.exp(-torch.logsumexp(2.0 * lw, dim=-1))  # (*b,)
    need = ess < ess_threshold * N
    if bool(need.any()):
        idx = unchecked(resample)(w, generator)  # (*b, N); the weights are the filter's own, valid
        if not is_builtin(resample):
            idx = _check_resampled(idx, w, resample)
        xr = torch.gather(x, -2, idx.unsqueeze(-1).expand(x.shape))
        lwr = torch.full_like(lw, -math.log(N))
        if bool(need.all()):
            x, lw = xr, lwr
        else:
            x = torch.where(need[..., None, None], xr, x)
            lw = torch.where(need.unsqueeze(-1), lwr, lw)
    return PFStep(ParticleBelief(x, lw), mean, cov, inc, ess, need, degenerate, obs)


def _check_pf_model(model) -> None:
    check_model_object(model)
    require(model.transition, ("sample",), "the particle filter's transition")
    require(model.observation, ("log_likelihood",), "the particle filter's observation")
    check_model_dims(model)


def _check_initial(initial, model) -> None:
    """The initial particles, once at the entry: finite, of the model's state dim, with normalized log-weights."""
    if not isinstance(initial, ParticleBelief):
        raise ConfigError(f"initial must be a ParticleBelief (e.g. ParticleBelief.from_gaussian), got "
                          f"{type(initial).__name__}")
    if initial.dim != model.state_dim:
        raise ShapeError(f"particles have dimension {initial.dim}, the transition has {model.state_dim}")
    check_model_dtype(model, initial.particles.dtype, "particles", particle=True)
    check_finite(initial.particles, "particles")
    lw = initial.log_weights
    if bool(torch.isnan(lw).any()) or bool((lw == math.inf).any()):
        raise NonFiniteError("log_weights hold NaN or +inf; expected normalized log-weights (logsumexp 0)")
    total = torch.logsumexp(lw, dim=-1)
    # float32 weights normalized by the user (lw - logsumexp(lw)) keep a residual of a few 1e-5
    tol = max(1e-6, 1e3 * torch.finfo(lw.dtype).eps)
    if not bool((total.abs() <= tol).all()):
        worst = float(total[(total.abs() > tol) | total.isnan()].reshape(-1)[0])
        raise OutOfDomainError(f"log_weights are not normalized: logsumexp over the particles is {worst:.3g} in "
                               "some trial (weights summing to 0 give -inf); expected 0, i.e. weights summing to "
                               "one (subtract torch.logsumexp(log_weights, -1, keepdim=True))")


def pf_run(initial: ParticleBelief, model, observations, inputs=None, *, generator: torch.Generator,
           resample: Resampler | str = systematic, ess_threshold: float = 0.5,
           missing: str = "raise") -> PFResult:
    """Particle-filter a whole sequence (a batch of independent trials in one call).

    Args:
        initial: particles over ``x_0`` ``(*b, N, n)`` or ``(N, n)`` (broadcast over trials), e.g.
            :meth:`ParticleBelief.from_gaussian`.
        model: a :class:`~bayesense.filters.ssm.StateSpaceModel` (see :func:`pf_step`).
        observations: ``(*b, T, m)``. inputs: ``(*b, T, k)`` or ``None``.
        generator: the random stream.
        resample: a resampling function or its name ("systematic", "stratified", "multinomial",
            "residual").
        ess_threshold: resample when ESS < ``ess_threshold · N``.
        missing: "raise" or "skip".

    Returns:
        :class:`PFResult`.
    """
    _check_pf_model(model)
    ess_threshold = _check_threshold(ess_threshold)
    check_generator(generator)
    resample = get_resampler(resample)
    _check_initial(initial, model)
    seq = prepare_sequence(model.obs_dim, observations, inputs, missing, initial.batch_shape,
                           initial.particles.dtype)
    check_inputs_fit(model, None if seq.us is None else seq.us[0].shape[-1])
    N, n = initial.num_particles, initial.dim
    belief = ParticleBelief(initial.particles.expand(*seq.batch_shape, N, n),
                            initial.log_weights.expand(*seq.batch_shape, N))
    means, covs, lls, ess, rs, dg = ([] for _ in range(6))
    for t, y in enumerate(seq.ys):
        u = None if seq.us is None else seq.us[t]
        s = _pf_step(belief, model, u, y, generator, resample, ess_threshold, seq.step_observed[t])
        belief = s.belief
        means.append(s.mean)
        covs.append(s.cov)
        lls.append(s.log_likelihood)
        ess.append(s.ess)
        rs.append(s.resampled)
        dg.append(s.degenerate)
    b = len(seq.batch_shape)

    def stk(xs):
        return torch.stack(xs, dim=b)

    return PFResult(stk(means), stk(covs), stk(lls), stk(ess), stk(rs), stk(dg), seq.observed, belief)


class ParticleFilter:
    """Streaming particle filter: a thin stateful shell over :func:`pf_step`.

    Args:
        model: a :class:`~bayesense.filters.ssm.StateSpaceModel` (see :func:`pf_step`).
        initial: particles over ``x_0`` ``(*b, N, n)``.
        generator: the random stream (kept and advanced by every step).
        resample: resampling function or name. ess_threshold: fraction of N.
        missing: "raise" or "skip".
    """

    def __init__(self, model, initial: ParticleBelief, *, generator: torch.Generator,
                 resample: Resampler | str = systematic, ess_threshold: float = 0.5, missing: str = "raise"):
        _check_pf_model(model)
        ess_threshold = _check_threshold(ess_threshold)
        check_missing_policy(missing)
        check_generator(generator)
        _check_initial(initial, model)
        self.model = model
        self.generator = generator
        self.resample = get_resampler(resample)
        self.ess_threshold = ess_threshold
        self.missing = missing
        self._belief = initial
        self.t = 0
        self._inputs_k = -1  # the input size last checked against the model (-1: none yet)

    @property
    def belief(self) -> ParticleBelief:
        return self._belief

    def step(self, inputs=None, y=None) -> PFStep:
        """Advance one step with inputs ``(*b, k)`` and observation ``(*b, m)`` (or ``None``)."""
        u, y, observed = check_step(inputs, y, self.model.obs_dim, self.missing, self._belief.particles.dtype,
                                    self._belief.batch_shape, into=True)
        k = None if u is None else u.shape[-1]
        if k != self._inputs_k:  # the model's needs do not change: check each input size once
            check_inputs_fit(self.model, k)
            self._inputs_k = k
        s = _pf_step(self._belief, self.model, u, y, self.generator, self.resample, self.ess_threshold, observed)
        self._belief = s.belief
        self.t += 1
        return s
