r"""The six state estimators of paper 001 (Table I) on one interface.

Every estimator maps a record of nominal pressures :math:`u_{0:T-1}` (kPa) and sensor voltages
:math:`y_{0:T-1}` (V) to estimates of the bending angle :math:`x_{0:T-1}` (deg), step by step:
``make_estimator(name, models).run(pressure_kpa, sensor_v) -> Estimate(mean, var, step_ms)``, or
one sample at a time through ``.stream().step(u_t, y_t) -> (mean, var)``. ``run`` checks its
record (shape, finiteness, the models' trained pressure range and sensor domain); a stream's
``step`` is the bare filter and checks nothing: :class:`bayesense.api.SoftRobotEstimator` is the
checked streaming form (a refused step leaves it as it was).

Timing convention (the rig's, :mod:`bayesense.sim.pneunet`): the readings at tick ``t`` (sensor,
camera, truth) are taken just before the command ``u_t`` is applied, so :math:`x_t` depends on
:math:`u_{t-1}, u_{t-2}, \dots` and the rig starts at rest (:math:`x_0 = 0`, :math:`u_{-1} = 0`).

=============  ============================================================================  ==============
name           estimator                                                                     uncertainty
=============  ============================================================================  ==============
``polyfit``    :math:`\hat x_t = \mathrm{poly}(u_t)` (memoryless)                             no
``ss-ekf``     EKF on GPs :math:`x_t = f(x_{t-1}, u_{t-1})`, :math:`y_t = h(x_t)`               yes
``rnn``        GRU on :math:`u_{t-k:t}`                                                        no
``gpr-dbn``    the actuator GP run open loop (predict-only Gaussian filter, no sensor)        yes
``gpr-ekf``    EKF on the DBN of Eq. 12 (actuator + sensor GPs)                              yes
``vai-pf``     particle filter (Algorithm 1) on the DBN with CVAE actuator and sensor        yes
=============  ============================================================================  ==============

**The DBN (paper Eq. 12).** Actuator :math:`x_{t+1} \sim p(\cdot \mid x_t, u_t, u_{t-1})`, sensor
:math:`y_t \sim p(\cdot \mid y_{t-1}, x_t, x_{t-1})`. The filters' hidden state is
:math:`r_t = (x_t, x_{t-1})` with :math:`(u_{t-1}, u_{t-2}, y_{t-1})` entering step ``t`` as known
inputs (SPEC §2); the transition is
``GPConditional(actuator, state_dim=2, state_inputs=[0], input_index=[0, 1], passthrough=[0])``
and the observation ``GPConditional(sensor, state_dim=2, state_inputs=[0, 1], input_index=[2])``.

**Input-offset node (a disturbance observer).** The regulator's actual pressure may sit a few kPa
off the nominal one (paper Test 3, 8 %). With ``DBNConfig.offset_walk_sd_kpa > 0`` (the default of
the shipped models) the state is augmented to :math:`r_t = (x_t, x_{t-1}, b_t)`, the actuator
reads the pressures :math:`u + b_t` and :math:`b_{t+1} = b_t + \eta_t`,
:math:`\eta_t \sim \mathcal N(0, \sigma_b^2)` — a slowly drifting offset of the input, which also
absorbs the actuator model's slowly varying (temporally correlated) errors that an i.i.d.
process noise cannot describe. With :math:`\sigma_b = 0` and a zero offset prior this is exactly the
Eq. 12 filter (``DBNConfig.eq12()``). The sensor model is unchanged.

Noise: process noise from the actuator GP's predictive variance, measurement noise from the sensor
GP's predictive variance (paper Eq. 19–20), Joseph-form update (the filter core). For the PF the
CVAE decoders' samples and likelihoods play those roles.

**No uncertainty (polyfit, rnn).** These two give a point estimate only: ``Estimate.var`` is
``None`` and a stream's ``step`` returns ``(mean, None)``. :class:`bayesense.api.SoftRobotEstimator`,
whose ``Estimate.variance`` is always a float, reports ``variance = nan`` for them, so its ``sd`` and
``interval95()`` are NaN too: a sentinel for "this method has no uncertainty", not a numerical
failure (check ``method in PROBABILISTIC`` before using an interval).

**Weight collapse (vai-pf).** When a sensor reading is very unlikely under every predicted angle
(far more than its noise from all of them: a jump of the reading, another sensor or unit), the
weights fall onto a handful of particles; with an effective sample size below
:data:`ESS_COLLAPSE` the weighted variance is ~0 (exactly 0 once the others underflow), a 95 %
interval of zero width that says nothing about the posterior. Such a step is replaced by the
regularized particle filter's (Musso, Oudjane & Le Gland 2001): the reported variance is that of
the weighted particles smoothed by a Gaussian kernel of covariance :math:`h^2 S` (:math:`S` the
predictive cloud's covariance, :math:`h` Silverman's bandwidth for the ESS), the resampled particles
are roughened by draws from that kernel, and a :class:`~bayesense.errors.NumericalWarning` says so
(per step from a stream, once per record from :meth:`Estimator.run`). The mean is unchanged. On
the benchmark's signals the ESS stays above 2 (smallest seen ~3 of 1000 particles), so this never
acts there.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from ..checks import as_int, check_seed, is_finite_real, is_real, real_array
from ..errors import (
    ConfigError,
    InsufficientDataError,
    NonFiniteError,
    NumericalWarning,
    OutOfDomainError,
    ShapeError,
)
from ..filters import GPConditional, Linearization, Linearized, StateSpaceModel, step
from ..filters.particle import ParticleBelief, pf_step
from ..filters.resampling import get_resampler
from ..gaussian import Gaussian

__all__ = [
    "ESS_COLLAPSE",
    "METHODS",
    "PROBABILISTIC",
    "SENSOR_MV_PER_V",
    "CVAEActuatorTransition",
    "CVAESensorObservation",
    "DBNConfig",
    "Estimate",
    "Estimator",
    "OffsetActuatorTransition",
    "Stream",
    "dbn_state_space_model",
    "make_estimator",
    "validate_record",
]

METHODS = ("polyfit", "ss-ekf", "rnn", "gpr-dbn", "gpr-ekf", "vai-pf")
PROBABILISTIC = ("ss-ekf", "gpr-dbn", "gpr-ekf", "vai-pf")
MAX_PARTICLES = 1_000_000  # 12 MB of float32 states a step; more is a typo, not a filter
SENSOR_MV_PER_V = 1e3  # the models work in mV: sensor voltages are ~24-30 mV with ~20 uV noise
# vai-pf: fewer effective particles than this after weighting is a collapse of the weights (module
# docstring, "Weight collapse"); on the benchmark's signals the smallest ESS seen is ~3 of 1000
ESS_COLLAPSE = 2.0
_F64 = torch.float64
_F32 = torch.float32


# ------------------------------------------------------------------------------------------------
# results and the common interface
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Estimate:
    """Estimates of the bending angle for one record.

    Attributes:
        method: estimator name.
        mean: ``(T,)`` estimated angle (deg).
        var: ``(T,)`` variance of the estimate (deg²), or ``None`` (no uncertainty: polyfit, rnn).
        step_ms: ``(T,)`` wall-clock time of each streaming step (ms).
    """

    method: str
    mean: np.ndarray
    var: np.ndarray | None
    step_ms: np.ndarray

    def interval(self, level: float = 0.95) -> tuple[np.ndarray, np.ndarray] | None:
        """Central Gaussian interval ``(lower, upper)``, each ``(T,)``, or ``None`` without variance."""
        if self.var is None:
            return None
        from scipy.stats import norm

        z = float(norm.ppf(0.5 + level / 2.0))
        sd = np.sqrt(np.maximum(self.var, 0.0))
        return self.mean - z * sd, self.mean + z * sd


class Stream:
    """A streaming estimator: ``step(u_t, y_t) -> (mean, var)`` once per 25 Hz sample.

    ``var`` is ``None`` for estimators without uncertainty (polyfit, rnn; ``SoftRobotEstimator``
    reports it as NaN). Made by :meth:`Estimator.stream`.
    """

    def step(self, pressure_kpa: float, sensor_v: float) -> tuple[float, float | None]:  # pragma: no cover
        raise NotImplementedError


class Estimator:
    """Common shell: :meth:`run` validates a record once, then times every streaming step.

    Attributes:
        pressure_range_kpa: the models' trained pressure range; ``run`` refuses a record outside it.
        sensor_domain_v: the sensor voltages ``run`` accepts (``SoftRobotModels.sensor_domain_v``).
            Both are set by :func:`make_estimator`; ``None`` leaves that check off.
    """

    name: str = ""
    probabilistic: bool = False
    pressure_range_kpa: tuple[float, float] | None = None
    sensor_domain_v: tuple[float, float] | None = None

    def stream(self) -> Stream:  # pragma: no cover - every estimator overrides it
        raise NotImplementedError

    def run(self, pressure_kpa, sensor_v) -> Estimate:
        """Estimate the angle over a whole record.

        Args:
            pressure_kpa: ``(T,)`` nominal pressures u_t (kPa).
            sensor_v: ``(T,)`` sensor voltages y_t (V).

        Returns:
            :class:`Estimate` with ``step_ms`` measured per streaming step.

        Raises:
            ShapeError, NonFiniteError, InsufficientDataError: a malformed record.
            OutOfDomainError: a pressure outside :attr:`pressure_range_kpa` or a voltage outside
                :attr:`sensor_domain_v` (refused, not clipped).

        Warns:
            NumericalWarning: vai-pf only, once per record, when the particle weights collapsed at
                some samples (module docstring, "Weight collapse"; those samples' variance is the
                regularized filter's).
        """
        u, y = validate_record(pressure_kpa, sensor_v)
        if self.pressure_range_kpa is not None:
            check_trained_range(u, self.pressure_range_kpa, "pressure_kpa")
        check_sensor_domain(y, self.sensor_domain_v, "sensor_v")
        s = self.stream()
        if hasattr(s, "warn_each"):  # vai-pf: one warning for the record, not one per collapsed step
            s.warn_each = False
        T = u.size
        mean = np.empty(T)
        var = np.empty(T) if self.probabilistic else None
        ms = np.empty(T)
        clock = time.perf_counter
        for t in range(T):
            t0 = clock()
            m, v = s.step(float(u[t]), float(y[t]))
            ms[t] = (clock() - t0) * 1e3
            mean[t] = m
            if var is not None:
                var[t] = v
        if getattr(s, "collapses", None):
            warnings.warn(collapse_message(s.collapses, s.belief.num_particles), NumericalWarning, stacklevel=2)
        return Estimate(self.name, mean, var, ms)


def validate_record(pressure_kpa, sensor_v, min_len: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """Check a record: two 1-D finite arrays of equal length ``>= min_len``.

    Raises:
        ShapeError, NonFiniteError, InsufficientDataError.
    """
    u = real_array(pressure_kpa, "pressure_kpa")
    y = real_array(sensor_v, "sensor_v")
    if u.ndim != 1 or y.ndim != 1:
        raise ShapeError(f"pressure_kpa and sensor_v must be 1-D (T,), got shapes {u.shape} and {y.shape}")
    if u.size != y.size:
        raise ShapeError(f"pressure_kpa has {u.size} samples but sensor_v has {y.size}")
    if u.size < min_len:
        raise InsufficientDataError(f"the record has {u.size} samples; at least {min_len} are needed")
    for a, name in ((u, "pressure_kpa"), (y, "sensor_v")):
        if not np.all(np.isfinite(a)):
            raise NonFiniteError(f"{name} holds NaN/inf (first at index {int(np.flatnonzero(~np.isfinite(a))[0])})")
    return u, y


def check_trained_range(u: np.ndarray, trained_range, name: str) -> None:
    """Raise :class:`OutOfDomainError` naming the first sample of ``u`` (kPa) outside ``(lo, hi)``."""
    lo, hi = trained_range
    if u.min() < lo:
        i = int(np.argmin(u))
        raise OutOfDomainError(f"{name}[{i}] = {u[i]:g} kPa is below the trained range {lo:g}-{hi:g} kPa "
                               "(pressures must be >= 0)")
    if u.max() > hi:
        i = int(np.argmax(u))
        raise OutOfDomainError(f"{name}[{i}] = {u[i]:g} kPa is above the trained range {lo:g}-{hi:g} kPa; "
                               "the models are not trained there (refused, not clipped)")


def sensor_domain_message(value: float, domain: tuple[float, float]) -> str:
    """Why a sensor reading is refused, and what was expected (shared by every entry point)."""
    lo, hi = domain
    hint = " (a reading in mV? the models take volts)" if 1e3 * lo <= abs(value) <= 1e3 * hi else ""
    return (f"{value:.6g} V, outside the {lo:.4g}-{hi:.4g} V the sensor models accept (their training "
            f"range widened by its span on each side){hint}; this is another sensor, unit or wiring")


def check_sensor_domain(y: np.ndarray, domain, name: str) -> None:
    """Raise :class:`OutOfDomainError` naming the first voltage of ``y`` outside ``domain`` (``None``: no check)."""
    if domain is None or y.size == 0:
        return
    lo, hi = domain
    bad = np.flatnonzero((y < lo) | (y > hi))
    if bad.size:
        i = int(bad[0])
        raise OutOfDomainError(f"{name}[{i}] = {sensor_domain_message(float(y[i]), domain)}")


# ------------------------------------------------------------------------------------------------
# the DBN's configuration and its Gaussian-filter state-space model
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DBNConfig:
    r"""Settings shared by the two DBN filters (GPR+EKF, VaI+PF).

    Attributes:
        x0_sd_deg: prior sd of the initial angle around rest (0 deg).
        offset_prior_sd_kpa: prior sd of the input offset b_0 (kPa); 0 with
            ``offset_walk_sd_kpa = 0`` gives the plain Eq. 12 filter.
        offset_walk_sd_kpa: random-walk sd of b per 25 Hz step (kPa).
        num_particles: particles of VaI+PF (paper Algorithm 1: N).
        ess_threshold: resample when ESS < threshold · N.
        resampling: "systematic" (default), "stratified", "multinomial" or "residual".
        num_z: latent samples marginalizing the sensor CVAE's z (Eq. 22, log-mean-exp), drawn
            fresh every step and shared by the particles (see :class:`CVAESensorObservation`).
        process_noise_scale: multiplies the actuator model's predictive variance (GP: Q; CVAE: the
            spread of the samples around their mean), 1 = as learned.
        sensor_noise_scale: multiplies the sensor model's predictive variance (GP: R), 1 = as learned.
        pf_jitter_deg: sd of Gaussian roughening added to every propagated particle's angle
            (Gordon, Salmond & Smith 1993), deg; 0 = none.
        pf_sensor_noise_scale: VaI+PF's counterpart of ``sensor_noise_scale``: the sensor
            likelihood is tempered, :math:`p(y \mid \cdot)^{1/\kappa}` (for a Gaussian, its variance
            times :math:`\kappa`), 1 = as learned.
    """

    x0_sd_deg: float = 0.5
    offset_prior_sd_kpa: float = 0.0
    offset_walk_sd_kpa: float = 0.02
    num_particles: int = 1000
    ess_threshold: float = 0.5
    resampling: str = "systematic"
    num_z: int = 1
    process_noise_scale: float = 1.0
    sensor_noise_scale: float = 1.0
    pf_jitter_deg: float = 0.0
    pf_sensor_noise_scale: float = 1.0

    def __post_init__(self):
        for name in ("x0_sd_deg", "offset_prior_sd_kpa", "offset_walk_sd_kpa", "process_noise_scale",
                     "sensor_noise_scale", "pf_jitter_deg", "pf_sensor_noise_scale"):
            v = getattr(self, name)
            if not (is_finite_real(v) and v >= 0):
                raise ConfigError(f"DBNConfig.{name} must be a finite number >= 0, got {v!r}")
            if type(v) is not float:  # a numpy scalar or an int: a plain float, so the config stays JSON
                object.__setattr__(self, name, float(v))
        for name in ("x0_sd_deg", "process_noise_scale", "sensor_noise_scale", "pf_sensor_noise_scale"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"DBNConfig.{name} must be > 0")
        for name in ("num_particles", "num_z"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise ConfigError(f"DBNConfig.{name} must be an integer >= 1, got {v!r}")
        if self.num_particles > MAX_PARTICLES:
            raise ConfigError(f"DBNConfig.num_particles must be at most {MAX_PARTICLES:,}, got {self.num_particles:,}")
        if not (is_real(self.ess_threshold) and 0.0 <= self.ess_threshold <= 1.0):
            raise ConfigError(f"DBNConfig.ess_threshold must be in [0, 1], got {self.ess_threshold}")
        get_resampler(self.resampling)

    @property
    def with_offset(self) -> bool:
        """Whether the state carries the input-offset node b."""
        return self.offset_prior_sd_kpa > 0 or self.offset_walk_sd_kpa > 0

    @classmethod
    def eq12(cls, **kw) -> DBNConfig:
        """The plain Eq. 12 DBN: hidden state (x_t, x_{t-1}), no offset node."""
        return cls(offset_prior_sd_kpa=0.0, offset_walk_sd_kpa=0.0, **kw)

    def to_json(self) -> dict:
        return dict(self.__dict__)

    @classmethod
    def from_json(cls, d: dict) -> DBNConfig:
        if not isinstance(d, dict):
            raise ConfigError(f"a DBNConfig is read from a JSON object (a dict), got {type(d).__name__}")
        names = list(cls().__dict__)
        unknown = [k for k in d if k not in names]
        if unknown:  # a typo ("num_particle") would otherwise be dropped and the default used silently
            raise ConfigError(f"unknown DBNConfig key(s) {', '.join(repr(k) for k in unknown)}; expected only "
                              f"{', '.join(names)}")
        return cls(**d)


class OffsetActuatorTransition:
    r"""The actuator GP as the transition of the offset-augmented state :math:`r = (x_t, x_{t-1}, b)`.

    .. math::
        r_{t} = \big(f(x_{t-1},\, u_{t-1} + b_{t-1},\, u_{t-2} + b_{t-1}) + w_t,\ x_{t-1},\ b_{t-1} + \eta_t\big),
        \quad w_t \sim \mathcal N(0, \mathbb V[f]),\ \eta_t \sim \mathcal N(0, \sigma_b^2).

    The GP is evaluated by a :class:`~bayesense.filters.GPConditional` on the "virtual state"
    :math:`v = A r + B\,\mathrm{inputs} = (x, u_{t-1} + b, u_{t-2} + b)`; its Jacobian follows by the
    chain rule, :math:`\partial f/\partial r = (\partial f/\partial v) A`.

    Args:
        actuator_gp: GP on ``(x_t, u_t, u_{t-1}) -> x_{t+1}``.
        walk_sd_kpa: :math:`\sigma_b`.
        noise_scale: multiplies :math:`\mathbb V[f]`.
    """

    dim = 3

    def __init__(self, actuator_gp, walk_sd_kpa: float, noise_scale: float = 1.0):
        self.inner = GPConditional(actuator_gp, state_dim=3, state_inputs=[0, 1, 2])
        self.noise_scale = float(noise_scale)
        self.q_b = float(walk_sd_kpa) ** 2
        # dv/dr for v = (x, u_{t-1} + b, u_{t-2} + b): rows of A
        self.A = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0]], dtype=_F64)
        self._pass = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=_F64)  # x -> x_prev, b -> b
        self._e00 = torch.zeros(3, 3, dtype=_F64)
        self._e00[0, 0] = self.noise_scale
        self._qb = torch.zeros(3, 3, dtype=_F64)
        self._qb[2, 2] = self.q_b

    def linearize(self, x: torch.Tensor, inputs: torch.Tensor) -> Linearization:
        """Mean ``(..., 3)``, Jacobian ``(..., 3, 3)`` and noise ``(..., 3, 3)`` at ``x`` ``(..., 3)``."""
        b = x[..., 2:3]
        v = torch.cat([x[..., :1], inputs[..., :2] + b], dim=-1)  # (..., 3)
        m, J, N = self.inner.linearize(v, None)  # (...,1) (...,1,3) (...,1,1)
        mean = torch.cat([m, x[..., :1], b], dim=-1)
        jac = torch.cat([J @ self.A, self._pass.expand(*J.shape[:-2], 2, 3)], dim=-2)
        noise = N * self._e00 + self._qb  # diag(V[f] * scale, 0, sigma_b^2)
        return Linearization(mean, jac, noise)


class ScaledNoise:
    """A conditional whose ``linearize`` noise covariance is multiplied by ``scale`` (mean, Jacobian as is)."""

    def __init__(self, cond, scale: float):
        self.cond = cond
        self.scale = float(scale)
        self.dim = cond.dim

    def linearize(self, x, inputs) -> Linearization:
        m, J, N = self.cond.linearize(x, inputs)
        return Linearization(m, J, N * self.scale)


def dbn_state_space_model(actuator_gp, sensor_gp, config: DBNConfig) -> StateSpaceModel:
    """The GPR+EKF state-space model (Eq. 12, optionally with the offset node; module docstring)."""
    if config.with_offset:
        trans = OffsetActuatorTransition(actuator_gp, config.offset_walk_sd_kpa, config.process_noise_scale)
        obs = GPConditional(sensor_gp, state_dim=3, state_inputs=[0, 1], input_index=[2])
    else:
        trans = GPConditional(actuator_gp, state_dim=2, state_inputs=[0], input_index=[0, 1], passthrough=[0])
        obs = GPConditional(sensor_gp, state_dim=2, state_inputs=[0, 1], input_index=[2])
        if config.process_noise_scale != 1.0:
            trans = ScaledNoise(trans, config.process_noise_scale)
    if config.sensor_noise_scale != 1.0:
        obs = ScaledNoise(obs, config.sensor_noise_scale)
    return StateSpaceModel(trans, obs)


def _dbn_prior(config: DBNConfig, dtype=_F64) -> Gaussian:
    v = config.x0_sd_deg**2
    if config.with_offset:
        diag = [v, v, max(config.offset_prior_sd_kpa**2, 1e-12)]
    else:
        diag = [v, v]
    return Gaussian(torch.zeros(len(diag), dtype=dtype), torch.diag(torch.tensor(diag, dtype=dtype)))


# ------------------------------------------------------------------------------------------------
# Gaussian-filter estimators: GPR+EKF, SS+EKF, GPR-DBN forward
# ------------------------------------------------------------------------------------------------
class _GaussianStream(Stream):
    """Streams the filter core's pure :func:`~bayesense.filters.step` (EKF moments)."""

    def __init__(self, model: StateSpaceModel, prior: Gaussian, make_inputs: Callable, use_y: bool):
        self.model = model
        self.belief = prior
        self.make_inputs = make_inputs
        self.use_y = use_y
        self.moments = Linearized()
        self.t = 0
        self.u1 = 0.0  # u_{t-1}
        self.u2 = 0.0  # u_{t-2}
        self.y1 = math.nan  # y_{t-1} (mV)
        self._y = torch.empty(1, dtype=_F64)

    def step(self, pressure_kpa: float, sensor_v: float):
        y_mv = sensor_v * SENSOR_MV_PER_V
        if self.t > 0:
            inputs = self.make_inputs(self.u1, self.u2, self.y1)
            if self.use_y:
                self._y = torch.tensor([y_mv], dtype=_F64)
                s = step(self.belief, self.model, inputs, self._y, moments=self.moments)
            else:
                s = step(self.belief, self.model, inputs, None, moments=self.moments)
            self.belief = s.filtered
        self.u2, self.u1, self.y1 = self.u1, pressure_kpa, y_mv
        self.t += 1
        return float(self.belief.mean[0]), float(self.belief.cov[0, 0])


def _dbn_inputs(u1: float, u2: float, y1: float) -> torch.Tensor:
    return torch.tensor([u1, u2, y1], dtype=_F64)


def _ss_inputs(u1: float, u2: float, y1: float) -> torch.Tensor:
    return torch.tensor([u1], dtype=_F64)


class GPREKF(Estimator):
    """GPR+EKF on the DBN (paper §IV, Eqs. 12 and 19–20; module docstring)."""

    name = "gpr-ekf"
    probabilistic = True

    def __init__(self, actuator_gp, sensor_gp, config: DBNConfig):
        self.config = config
        self.model = dbn_state_space_model(actuator_gp, sensor_gp, config)
        self.prior = _dbn_prior(config)

    def stream(self) -> Stream:
        return _GaussianStream(self.model, self.prior, _dbn_inputs, use_y=True)


class GPRDBNForward(Estimator):
    """GPR-DBN forward: the actuator GP alone, open loop (predict-only Gaussian filter, Eq. 12 state)."""

    name = "gpr-dbn"
    probabilistic = True

    def __init__(self, actuator_gp, sensor_gp, config: DBNConfig):
        self.model = dbn_state_space_model(actuator_gp, sensor_gp, DBNConfig.eq12(x0_sd_deg=config.x0_sd_deg))
        self.prior = _dbn_prior(DBNConfig.eq12(x0_sd_deg=config.x0_sd_deg))

    def stream(self) -> Stream:
        return _GaussianStream(self.model, self.prior, _dbn_inputs, use_y=False)


class SSEKF(Estimator):
    """Conventional state-space EKF: GPs x_t = f(x_{t-1}, u_{t-1}) and y_t = h(x_t) (paper §VI-B).

    The paper writes :math:`x_t = f(x_{t-1}, u_t)` with its own input index; on this rig the
    command that acts on :math:`x_t` is :math:`u_{t-1}` (the reading precedes the command).
    """

    name = "ss-ekf"
    probabilistic = True

    def __init__(self, transition_gp, sensor_gp, x0_sd_deg: float):
        self.model = StateSpaceModel(GPConditional(transition_gp, state_dim=1, state_inputs=[0], input_index=[0]),
                                     GPConditional(sensor_gp, state_dim=1, state_inputs=[0]))
        self.prior = Gaussian(torch.zeros(1, dtype=_F64), torch.full((1, 1), x0_sd_deg**2, dtype=_F64))

    def stream(self) -> Stream:
        return _GaussianStream(self.model, self.prior, _ss_inputs, use_y=True)


# ------------------------------------------------------------------------------------------------
# memoryless / feed-forward baselines
# ------------------------------------------------------------------------------------------------
class _PolyStream(Stream):
    def __init__(self, coef: np.ndarray):
        self.coef = coef

    def step(self, pressure_kpa: float, sensor_v: float):
        return float(np.polyval(self.coef, pressure_kpa)), None


class PolyFitEstimator(Estimator):
    """PolyFit: :math:`\\hat x_t = \\mathrm{poly}(u_t)` (paper §VI-B; :class:`~bayesense.models.baselines.PolyFit`)."""

    name = "polyfit"

    def __init__(self, polyfit):
        self.polyfit = polyfit

    def stream(self) -> Stream:
        return _PolyStream(self.polyfit.coef)


class _RNNStream(Stream):
    def __init__(self, rnn):
        self.rnn = rnn
        c = rnn.config
        self.window = np.full(c.window + 1, c.pad_value)

    def step(self, pressure_kpa: float, sensor_v: float):
        self.window[:-1] = self.window[1:]
        self.window[-1] = pressure_kpa
        return float(self.rnn.predict_windows(self.window[None])[0]), None


class RNNEstimator(Estimator):
    """RNN: a GRU on the window :math:`u_{t-k:t}` (:class:`~bayesense.models.baselines.WindowGRU`)."""

    name = "rnn"

    def __init__(self, rnn):
        self.rnn = rnn

    def stream(self) -> Stream:
        return _RNNStream(self.rnn)


# ------------------------------------------------------------------------------------------------
# VaI+PF: CVAE conditionals and the particle filter (Algorithm 1)
# ------------------------------------------------------------------------------------------------
class CVAEActuatorTransition:
    r"""The actuator CVAE as a particle-filter transition on :math:`r = (x_t, x_{t-1}[, b])`.

    Per particle, :math:`x_t \sim p_\theta(x_t \mid x_{t-1}, u_{t-1} + b, u_{t-2} + b, z)` with a
    fresh :math:`z \sim \mathcal N(0, I)` (the decoder, encoder dropped: paper Fig. 9b), then
    :math:`r_t = (x_t, x_{t-1}[, b + \eta])`. Uses the CVAE's fast :class:`DecoderKernel`.

    With ``increment=True`` the CVAE's target is the increment :math:`x_t - x_{t-1}` (what
    :func:`~bayesense.experiments.softrobot.train_models` fits): the same conditional density of
    :math:`x_t`, shifted by the known :math:`x_{t-1}` (unit Jacobian).

    Args:
        actuator_cvae: CVAE of ``x_{t+1}`` (or its increment) given ``s = (x_t, u_t, u_{t-1})``.
        with_offset: state carries b. walk_sd_kpa: sd of b's random walk per step.
        increment: the CVAE models ``x_{t+1} - x_t``.
    """

    def __init__(self, actuator_cvae, with_offset: bool, walk_sd_kpa: float, increment: bool = True,
                 jitter_deg: float = 0.0):
        self.kernel = actuator_cvae.decoder_kernel()
        self.jitter = float(jitter_deg)
        self.last: torch.Tensor | None = None  # the particles of the last sample() call
        self.with_offset = bool(with_offset)
        self.increment = bool(increment)
        self.dim = 3 if with_offset else 2
        self.walk_sd = float(walk_sd_kpa)

    def sample(self, x: torch.Tensor, inputs: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        """``x`` ``(N, n)``, ``inputs`` ``(N, 3)`` = (u_{t-1}, u_{t-2}, y_{t-1}) -> ``(N, n)``."""
        u = inputs[..., 0:2]
        if self.with_offset:
            u = u + x[..., 2:3]
        x_prev = x[..., 0:1]
        s = torch.cat([x_prev, u], dim=-1).to(_F32)
        x_new = self.kernel.sample(s, generator).to(x.dtype)  # (N, 1)
        if self.increment:
            x_new = x_new + x_prev
        if self.jitter > 0:
            x_new = x_new + self.jitter * torch.randn(x_new.shape, generator=generator, dtype=x.dtype)
        parts = [x_new, x_prev]
        if self.with_offset:
            eta = torch.randn(x[..., 2:3].shape, generator=generator, dtype=x.dtype)
            parts.append(x[..., 2:3] + self.walk_sd * eta)
        self.last = torch.cat(parts, dim=-1)  # the predictive cloud, read by VaI+PF's collapse repair
        return self.last


class CVAESensorObservation:
    r"""The sensor CVAE as a particle-filter observation: :math:`\log p(y_t \mid x_t, x_{t-1}, y_{t-1})`.

    Eq. 22 marginalizes z by ``num_z`` prior draws (log-mean-exp), drawn fresh from ``generator``
    at every call (explicit randomness). By default the draws are shared by all particles of a step
    (common random numbers: the particles' weights are compared under the same z); with
    ``z_per_particle`` each particle gets its own (a random-weight particle filter; with
    ``num_z = 1`` an unbiased estimate of each particle's likelihood). With ``increment=True`` the
    CVAE's target is :math:`y_t - y_{t-1}` (the density of :math:`y_t` shifted by the known
    :math:`y_{t-1}`).

    Args:
        sensor_cvae: CVAE of ``y_t`` (mV, or its increment) given ``s = (x_t, x_{t-1}, y_{t-1})``.
        generator: the stream of z draws. num_z: K. increment: the CVAE models ``y_t - y_{t-1}``.
        z_per_particle: independent z draws per particle instead of shared ones.
        temper: :math:`\kappa`; the log-likelihood is divided by it (1 = the CVAE's likelihood).
    """

    dim = 1

    def __init__(self, sensor_cvae, generator: torch.Generator, num_z: int = 1, increment: bool = True,
                 z_per_particle: bool = False, temper: float = 1.0):
        self.kernel = sensor_cvae.decoder_kernel()
        self.inv_temper = 1.0 / float(temper)
        self.generator = generator
        self.num_z = int(num_z)
        self.increment = bool(increment)
        self.z_per_particle = bool(z_per_particle)

    def log_likelihood(self, x: torch.Tensor, inputs: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``x`` ``(N, n)``, ``inputs`` ``(N, 3)``, ``y`` ``(N, 1)`` (mV, one observation) -> ``(N,)``."""
        y1 = inputs[..., 2]
        s = torch.stack([x[..., 0], x[..., 1], y1], dim=-1).to(_F32)
        target = (y[..., 0] - y1 if self.increment else y[..., 0]).to(_F32)
        lead = (s.shape[0], self.num_z) if self.z_per_particle else (self.num_z,)
        z = torch.randn((*lead, self.kernel.latent_dim), generator=self.generator, dtype=_F32)
        zc = self.kernel.z_contribution(z)  # (N, K, H1) or (K, H1)
        ll = self.kernel.log_likelihood(s, target[:1], zc).to(x.dtype)
        return ll if self.inv_temper == 1.0 else ll * self.inv_temper


class _PFStream(Stream):
    """VaI+PF one sample at a time; repairs a collapse of the weights (module docstring, "Weight collapse").

    Attributes:
        collapses: ``[(t, ess), ...]``, the 0-based steps whose weights collapsed and their ESS.
        warn_each: emit a :class:`~bayesense.errors.NumericalWarning` at every collapsed step
            (:meth:`Estimator.run` turns it off and warns once per record instead).
    """

    def __init__(self, model: StateSpaceModel, initial: ParticleBelief, generator: torch.Generator,
                 config: DBNConfig):
        self.model = model
        self.belief = initial
        self.generator = generator
        self.resample = get_resampler(config.resampling)
        self.ess_threshold = config.ess_threshold
        self.t = 0
        self.u1 = 0.0
        self.u2 = 0.0
        self.y1 = math.nan
        self.last = None  # the last PFStep (for figures; after a collapse, the repaired one)
        self.collapses: list[tuple[int, float]] = []
        self.warn_each = True
        m = initial.mean()
        v = initial.cov()
        self._out = (float(m[0]), float(v[0, 0]))

    def step(self, pressure_kpa: float, sensor_v: float):
        y_mv = sensor_v * SENSOR_MV_PER_V
        if self.t > 0:
            inputs = torch.tensor([self.u1, self.u2, self.y1], dtype=_F32)
            y = torch.tensor([y_mv], dtype=_F32)
            prev = self.belief
            s = pf_step(prev, self.model, inputs, y, generator=self.generator, resample=self.resample,
                        ess_threshold=self.ess_threshold)
            ess = float(s.ess)
            if ess < ESS_COLLAPSE:
                s = self._regularize(prev, s, ess)
                self.collapses.append((self.t, ess))
                if self.warn_each:
                    warnings.warn(collapse_message(self.collapses, prev.num_particles, self.t, sensor_v,
                                                   float(s.log_likelihood)), NumericalWarning, stacklevel=3)
            self.belief = s.belief
            self.last = s
            self._out = (float(s.mean[0]), float(s.cov[0, 0]))
        self.u2, self.u1, self.y1 = self.u1, pressure_kpa, y_mv
        self.t += 1
        return self._out

    def _regularize(self, prev: ParticleBelief, s, ess: float):
        r"""The regularized PF's step (Musso, Oudjane & Le Gland 2001) in place of a collapsed one.

        The posterior is the weighted particles smoothed by a Gaussian kernel of covariance
        :math:`h^2 S`, with :math:`S` the covariance of the predictive cloud (the propagated
        particles under the previous weights: the weighted one is ~0 here) and Silverman's bandwidth
        :math:`h = (4 / ((n + 2)\,\mathrm{ESS}))^{1/(n+4)}`. Its covariance, the weighted one plus
        :math:`h^2 S`, is reported; resampled particles are roughened by draws from the kernel (left
        as they are when ``ess_threshold = 0`` asked for no resampling).
        """
        pred = getattr(self.model.transition, "last", None)
        if pred is None or pred.shape != prev.particles.shape:  # pragma: no cover - our own transition sets it
            return s
        S = ParticleBelief(pred, prev.log_weights).cov()  # (n, n)
        n = S.shape[-1]
        h2 = (4.0 / ((n + 2) * max(ess, 1.0))) ** (2.0 / (n + 4))
        K = h2 * S
        belief = s.belief
        if bool(s.resampled):
            lam, V = torch.linalg.eigh(K.to(_F64))
            L = (V * lam.clamp_min(0.0).sqrt()).to(pred.dtype)  # K = L L^T
            eps = torch.randn(belief.particles.shape, generator=self.generator, dtype=pred.dtype)
            belief = ParticleBelief(belief.particles + eps @ L.T, belief.log_weights)
        return dataclasses.replace(s, belief=belief, cov=s.cov + K)


def collapse_message(collapses: list[tuple[int, float]], num_particles: int, t: int | None = None,
                     sensor_v: float | None = None, log_lik: float | None = None) -> str:
    """Why vai-pf warns of a weight collapse, and what it did (one step, or a record's summary)."""
    if t is not None:
        where = (f"vai-pf, sample {t} (0-based): the particle weights collapsed onto {collapses[-1][1]:.3g} "
                 f"effective particle(s) of {num_particles} (sensor {sensor_v:.6g} V, log-likelihood of the "
                 f"reading {log_lik:.4g} nats)")
    else:
        steps = ", ".join(str(k) for k, _ in collapses[:5]) + (", ..." if len(collapses) > 5 else "")
        where = (f"vai-pf: the particle weights collapsed (effective sample size < {ESS_COLLAPSE:g} of "
                 f"{num_particles}) at {len(collapses)} sample(s) of the record (0-based {steps}; smallest ESS "
                 f"{min(e for _, e in collapses):.3g})")
    return (f"{where}; the weighted spread of so few particles is no estimate of the posterior's "
            "(it is ~0), so the variance reported there is the regularized particle filter's (the weighted "
            "particles smoothed by a kernel of the predictive spread) and the resampled particles were "
            "roughened. Usually a sensor reading the models find implausible (a jump, another sensor or "
            "unit), or too few particles (DBNConfig.num_particles)")


class VaIPF(Estimator):
    """VaI+PF: particle filter (paper Algorithm 1) with the CVAE actuator and sensor models.

    A step whose weights collapse (ESS < :data:`ESS_COLLAPSE`) is regularized and warned of
    (:class:`~bayesense.errors.NumericalWarning`; module docstring, "Weight collapse").

    Args:
        actuator_cvae, sensor_cvae: the two CVAEs. config: :class:`DBNConfig`.
        seed: seeds the particle filter's random stream (initial particles, transition and z
            draws, resampling).
        increment: the CVAEs model the increments ``x_{t+1} - x_t`` and ``y_t - y_{t-1}``.
    """

    name = "vai-pf"
    probabilistic = True

    def __init__(self, actuator_cvae, sensor_cvae, config: DBNConfig, seed: int, increment: bool = True):
        if as_int(seed) is None:
            raise ConfigError(f"vai-pf needs an integer seed (its randomness is explicit), got {seed!r}")
        self.seed = check_seed(seed, "the vai-pf seed")
        self.config = config
        self.actuator_cvae = actuator_cvae
        self.sensor_cvae = sensor_cvae
        self.increment = bool(increment)

    def stream(self) -> Stream:
        g = torch.Generator().manual_seed(self.seed)
        cfg = self.config
        trans = CVAEActuatorTransition(self.actuator_cvae, cfg.with_offset, cfg.offset_walk_sd_kpa, self.increment,
                                       cfg.pf_jitter_deg)
        obs = CVAESensorObservation(self.sensor_cvae, g, cfg.num_z, self.increment,
                                    temper=cfg.pf_sensor_noise_scale)
        model = StateSpaceModel(trans, obs)
        initial = ParticleBelief.from_gaussian(_dbn_prior(cfg, _F32), cfg.num_particles, g)
        return _PFStream(model, initial, g, cfg)


# ------------------------------------------------------------------------------------------------
# factory
# ------------------------------------------------------------------------------------------------
def make_estimator(name: str, models, *, seed: int | None = None, config: DBNConfig | None = None) -> Estimator:
    """An estimator by name, built on a :class:`~bayesense.experiments.softrobot.SoftRobotModels`.

    Args:
        name: one of :data:`METHODS`.
        models: the trained models.
        seed: random stream of ``vai-pf`` (required for it; the other estimators are deterministic
            and take no seed).
        config: DBN filter settings; default: the ones stored with the models.

    Raises:
        ConfigError: unknown name, or ``vai-pf`` without a seed.
    """
    if not isinstance(name, str) or name not in METHODS:
        raise ConfigError(f"unknown method {name!r}; choose from {', '.join(METHODS)}")
    if not all(hasattr(models, a) for a in ("dbn_config", "actuator_gp", "sensor_cvae", "polyfit", "rnn")):
        raise ConfigError(f"models must be a SoftRobotModels (bayesense.experiments.softrobot.load_models), got {models!r}"[:300])
    if config is not None and not isinstance(config, DBNConfig):
        raise ConfigError(f"config must be a DBNConfig or None (the models' own), got {config!r}")
    if seed is not None and not isinstance(seed, int | np.integer) or isinstance(seed, bool):
        raise ConfigError(f"seed must be an integer or None, got {seed!r}")
    cfg = config if config is not None else models.dbn_config
    if name == "polyfit":
        est = PolyFitEstimator(models.polyfit)
    elif name == "rnn":
        est = RNNEstimator(models.rnn)
    elif name == "ss-ekf":
        est = SSEKF(models.ss_transition_gp, models.ss_sensor_gp, cfg.x0_sd_deg)
    elif name == "gpr-dbn":
        est = GPRDBNForward(models.actuator_gp, models.sensor_gp, cfg)
    elif name == "gpr-ekf":
        est = GPREKF(models.actuator_gp, models.sensor_gp, cfg)
    elif seed is None:
        raise ConfigError("vai-pf is a particle filter: give it an integer seed (randomness is explicit)")
    else:
        est = VaIPF(models.actuator_cvae, models.sensor_cvae, cfg, seed,
                    increment=getattr(models, "cvae_target", "increment") == "increment")
    # run() refuses records outside what the models were trained on, as the other entry points do
    est.pressure_range_kpa = getattr(models, "pressure_range_kpa", None)
    est.sensor_domain_v = getattr(models, "sensor_domain_v", None)
    return est
