r"""Simulated PneuNet bending actuator with an embedded eGaIn strain sensor (SPEC §3B, paper 001 §VI).

The rig plays the lab of paper 001: a pressure regulator drives a PneuNet actuator whose bending
angle :math:`x_t` (degrees) a camera measures for training, while an eGaIn strain sensor, read
through a voltage divider and an ADC, gives the voltage :math:`y_t`. Everything runs at 25 Hz, with
an internal step ``1 / (25 * substeps)`` s.

Signal chain (``h`` is the internal step, ``k`` its index; a tick ``t`` is ``k = t * substeps``):

1. **Regulator** — setpoint :math:`s = \mathrm{clip}(u\,(1 + \nu\,n) + \delta_u, 0, 75)` held
   between ticks (zero-order hold), delayed by the dead time :math:`d`, first-order lag
   :math:`\tau_r \dot p = s(t - d) - p`, integrated exactly for a piecewise-constant setpoint, output
   rounded to the resolution :math:`\Delta_p`.
2. **Rate-independent hysteresis** — Prandtl–Ishlinskii operator
   :math:`H[p] = \sum_i w_i\,\mathcal{P}_{r_i}[p]`, play operators
   :math:`\mathcal{P}_r[p]_k = \min(p_k + r, \max(p_k - r, \mathcal{P}_r[p]_{k-1}))` started
   at rest after deflation (:math:`\mathcal{P}_{r_i} = r_i`), rescaled to an effective pressure
   :math:`p_e = 75\,(H - c)/(75 - 2c)`, :math:`c = \sum_i w_i r_i`, so that the loop is pinched at
   0 and 75 kPa and :math:`p_e \in [0, 75]`. Minor loops come for free.
3. **Quasi-static angle** — :math:`\theta_{qs} = \theta_{75}[(1-\beta)(p_e/75) + \beta (p_e/75)^3]`.
4. **Creep** (generalized Maxwell / Prony series on the angle) —
   :math:`x = (1 - \sum_j c_j)\,\theta_{qs} + \sum_j c_j z_j`, :math:`\tau_j \dot z_j = \theta_{qs} - z_j`;
   a step of :math:`\theta_{qs}` gives :math:`x(t) = \theta_{qs}(1 - \sum_j c_j e^{-t/\tau_j})`.
5. **Sensor** — geometric strain :math:`\varepsilon_g = k_\varepsilon\,x_{\mathrm{rad}}` (channel off the
   neutral axis); viscoelastic lag of the Ecoflex sensing layer
   :math:`\varepsilon_v = (1 - c_s)\varepsilon_g + c_s z_s`, :math:`\tau_s \dot z_s = \varepsilon_g - z_s`;
   rate-independent friction of the layer
   :math:`\varepsilon_s = (1 - w_s)\varepsilon_v + w_s(\mathcal{P}_{r_s}[\varepsilon_v] - r_s)`
   (the sensor stays sensitive after a reversal, slope :math:`1 - w_s`; alone, this element makes
   :math:`y_t` an exact function of :math:`(y_{t-1}, x_t, x_{t-1})`, the paper's sensor model);
   resistance :math:`R = R_0 (1 + \delta_R)(1 + \varepsilon_s)^2 (1 + \alpha p)` with slow drift
   :math:`\delta_R` (Ornstein–Uhlenbeck, stationary start) and pressure cross-sensitivity
   :math:`\alpha`; divider :math:`V = V_s R / (R + R_s)`; ADC noise then quantization to the LSB.
6. **Camera** — :math:`x + \mathcal{N}(0, \sigma_c^2)`, for training labels only.

Timing: the reading at tick ``t`` (sensor, camera, truth) is taken at time ``t / 25`` s, just
before the command ``u_t`` is applied, so ``x_{t+1}`` depends on ``u_t, u_{t-1}, ...`` — the
causal structure of the actuator model :math:`p(x_{t+1} \mid x_t, u_t, u_{t-1})` (paper Eq. 12).

What an estimator may see is kept apart from the ground truth: :class:`Run` holds the nominal
pressure, the ADC voltage and the noisy camera angle; :class:`RunTruth` holds the rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, is_dataclass, replace

import numpy as np
from scipy.signal import lfilter

from bayesense.checks import MAX_SEED, is_finite_real, is_int, real_array, real_scalar
from bayesense.errors import ConfigError, InsufficientDataError, NonFiniteError, OutOfDomainError, ShapeError

__all__ = [
    "ActuatorConfig",
    "CameraConfig",
    "PneuNetConfig",
    "RegulatorConfig",
    "Run",
    "RunTruth",
    "SensorConfig",
    "adc_quantize",
    "creep",
    "divider_voltage",
    "effective_pressure",
    "first_order_lag",
    "parameter_sources",
    "play_operator",
    "quasi_static_angle",
    "regulator",
    "run",
    "validate_pressure",
]

P_MIN_KPA = 0.0
P_MAX_KPA = 75.0
MAX_SUBSTEPS = 1000
MAX_ADC_BITS = 32


def _check_reals(cfg, names) -> None:
    """Every field in ``names`` a finite real number (not a bool, not a string)."""
    for n in names:
        v = getattr(cfg, n)
        if not is_finite_real(v):
            raise ConfigError(f"{type(cfg).__name__}.{n} must be a finite real number, got {v!r}")


def _real_tuple(cfg, name: str) -> np.ndarray:
    try:
        a = real_array(getattr(cfg, name), f"{type(cfg).__name__}.{name}")
    except ShapeError as exc:
        raise ConfigError(str(exc)) from exc
    if a.ndim != 1 or not np.all(np.isfinite(a)):
        raise ConfigError(f"{type(cfg).__name__}.{name} must be a 1-D sequence of finite numbers, got {getattr(cfg, name)!r}")
    return a


def _param(default, source: str):
    """A dataclass field carrying its source (or "(assumed)") in ``metadata['source']``."""
    return field(default=default, metadata={"source": source})


@dataclass(frozen=True)
class RegulatorConfig:
    """Pressure regulator (SMC ITV2011 in paper 001 §VI-B) as a first-order lag with dead time."""

    tau_s: float = _param(0.10, "SMC ITV series manual (response ~0.1 s); SPEC range 0.05-0.2 s (assumed)")
    dead_time_s: float = _param(0.02, "SPEC range 10-30 ms (assumed)")
    resolution_kpa: float = _param(
        0.2, "0.2 % of the ITV2011 0.1 MPa full scale (SMC ITV manual, SPEC table)"
    )

    def __post_init__(self) -> None:
        _check_reals(self, ("tau_s", "dead_time_s", "resolution_kpa"))
        if not (self.tau_s > 0 and self.dead_time_s >= 0 and self.resolution_kpa >= 0):
            raise ConfigError(f"regulator needs tau_s > 0, dead_time_s >= 0, resolution_kpa >= 0; got {self}")


@dataclass(frozen=True)
class ActuatorConfig:
    """PneuNet actuator: Prandtl–Ishlinskii hysteresis, cubic pressure–angle curve, Maxwell creep."""

    play_thresholds_kpa: tuple[float, ...] = _param(
        (0.0, 2.0, 4.0, 8.0, 12.0), "SPEC table, PI form of the hysteresis-compensation literature (assumed)"
    )
    play_weights: tuple[float, ...] = _param(
        (0.4, 0.2, 0.15, 0.15, 0.1), "SPEC table, gives a ~10 % FS loop (assumed)"
    )
    theta75_deg: float = _param(140.0, "SPEC range 90-180 deg at 75 kPa (assumed; mid-range)")
    beta: float = _param(0.4, "SPEC range 0.3-0.5, shape after Polygerinos et al. 2015 (assumed)")
    creep_weights: tuple[float, ...] = _param((0.10, 0.05), "SPEC table c1, c2 (assumed)")
    creep_tau_s: tuple[float, ...] = _param((0.5, 30.0), "SPEC ranges 0.3-1 s and 20-60 s (assumed)")

    def __post_init__(self) -> None:
        _check_reals(self, ("theta75_deg", "beta"))
        if self.play_thresholds_kpa is None or self.play_weights is None:
            raise ConfigError("play_thresholds_kpa and play_weights must be non-empty and of equal length")
        r = _real_tuple(self, "play_thresholds_kpa") if np.ndim(self.play_thresholds_kpa) == 1 else np.zeros((0, 0))
        w = _real_tuple(self, "play_weights") if np.ndim(self.play_weights) == 1 else np.zeros((0, 0))
        if r.ndim != 1 or r.shape != w.shape or r.size == 0:
            raise ConfigError("play_thresholds_kpa and play_weights must be non-empty and of equal length")
        if np.any(r < 0) or np.any(w <= 0):
            raise ConfigError("play thresholds must be >= 0 and play weights > 0")
        if not 2.0 * float(w @ r) / float(w.sum()) < P_MAX_KPA:
            raise ConfigError("play thresholds too wide for the 0-75 kPa range (need 2*sum(w*r)/sum(w) < 75)")
        c = _real_tuple(self, "creep_weights")
        tau = _real_tuple(self, "creep_tau_s")
        if c.shape != tau.shape or np.any(c < 0) or c.sum() >= 1.0 or np.any(tau <= 0):
            raise ConfigError("creep weights must be >= 0 with sum < 1, one time constant > 0 per weight")
        if not (self.theta75_deg > 0 and 0.0 <= self.beta <= 1.0):
            raise ConfigError("need theta75_deg > 0 and 0 <= beta <= 1")


@dataclass(frozen=True)
class SensorConfig:
    """eGaIn strain sensor, its divider read-out and the ADC (paper 001 §VI-B, SPEC table)."""

    r0_ohm: float = _param(2.5, "soft robotics toolkit, eGaIn 29.4e-8 Ohm m channel (SPEC table)")
    strain_per_rad: float = _param(
        0.05, "channel ~4 mm off the neutral axis over ~80 mm bending length: eps = (h/L) * angle (assumed)"
    )
    lag_weight: float = _param(0.2, "viscoelastic share of the Ecoflex 00-30 sensing layer (assumed)")
    lag_tau_s: float = _param(0.6, "relaxation time of the Ecoflex sensing layer (assumed)")
    hysteresis_weight: float = _param(
        0.5, "share of the sensing layer's strain passing through its friction (play) element (assumed)"
    )
    play_strain: float = _param(
        0.006, "play half-width of the sensing layer in strain: loop width 2*w*r ~ 5 % of the span (assumed)"
    )
    pressure_sensitivity_per_kpa: float = _param(
        5e-4, "0.05 %/kPa, inside SPEC's 0.01-0.1 %/kPa after Yeo et al. 2016 (assumed)"
    )
    drift_std_frac: float = _param(1e-3, "stationary std of the relative R0 drift, 0.1 % (assumed)")
    drift_tau_s: float = _param(300.0, "correlation time of the R0 drift (assumed)")
    supply_v: float = _param(0.5, "paper 001 §VI-B: 0.5 V source")
    series_ohm: float = _param(50.0, "paper 001 §VI-B: external 50 Ohm resistor")
    adc_bits: int = _param(16, "NI USB-6211, 16-bit (paper 001 §VI-B)")
    adc_min_v: float = _param(-0.2, "NI USB-6211 smallest input range +-0.2 V")
    adc_max_v: float = _param(0.2, "NI USB-6211 smallest input range +-0.2 V")
    adc_noise_v: float = _param(15e-6, "SPEC range 10-30 uV rms (assumed)")

    def __post_init__(self) -> None:
        _check_reals(self, [f.name for f in fields(self) if f.name != "adc_bits"])
        if not is_finite_real(self.adc_bits):
            raise ConfigError(f"SensorConfig.adc_bits must be an integer, got {self.adc_bits!r}")
        ok = (
            self.r0_ohm > 0
            and self.strain_per_rad > 0
            and 0.0 <= self.lag_weight < 1.0
            and self.lag_tau_s > 0
            and 0.0 <= self.hysteresis_weight <= 1.0
            and self.play_strain >= 0
            and self.pressure_sensitivity_per_kpa >= 0
            and self.drift_std_frac >= 0
            and self.drift_tau_s > 0
            and self.supply_v > 0
            and self.series_ohm > 0
            and int(self.adc_bits) == self.adc_bits
            and 1 <= self.adc_bits <= MAX_ADC_BITS
            and self.adc_max_v > self.adc_min_v
            and self.adc_noise_v >= 0
        )
        if not ok:
            raise ConfigError(f"invalid sensor configuration: {self}")

    @property
    def adc_lsb_v(self) -> float:
        """ADC least significant bit in volts: range / 2**bits (6.1 uV for +-0.2 V at 16 bits)."""
        return (self.adc_max_v - self.adc_min_v) / 2 ** int(self.adc_bits)


@dataclass(frozen=True)
class CameraConfig:
    """RGB camera tracking two markers (LifeCam Studio in paper 001), labels for training only."""

    noise_deg: float = _param(0.7, "SPEC range 0.5-1 deg (assumed)")

    def __post_init__(self) -> None:
        _check_reals(self, ("noise_deg",))
        if not self.noise_deg >= 0:
            raise ConfigError(f"camera noise_deg must be >= 0, got {self.noise_deg}")


@dataclass(frozen=True)
class PneuNetConfig:
    """The whole rig. ``PneuNetConfig()`` is the default lab; see :meth:`noise_free`."""

    sample_rate_hz: float = _param(25.0, "paper 001 §VI-B: 25 Hz")
    substeps: int = _param(10, "internal step 4 ms = 1/(25*10) s, fine against tau_r and dead time (assumed)")
    regulator: RegulatorConfig = field(default_factory=RegulatorConfig, metadata={"source": "nested"})
    actuator: ActuatorConfig = field(default_factory=ActuatorConfig, metadata={"source": "nested"})
    sensor: SensorConfig = field(default_factory=SensorConfig, metadata={"source": "nested"})
    camera: CameraConfig = field(default_factory=CameraConfig, metadata={"source": "nested"})

    def __post_init__(self) -> None:
        for name, cls in (("regulator", RegulatorConfig), ("actuator", ActuatorConfig), ("sensor", SensorConfig),
                          ("camera", CameraConfig)):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f"PneuNetConfig.{name} must be a {cls.__name__}, got {getattr(self, name)!r}")
        _check_reals(self, ("sample_rate_hz",))
        if not is_finite_real(self.substeps):
            raise ConfigError(f"PneuNetConfig.substeps must be an integer, got {self.substeps!r}")
        if not (self.sample_rate_hz > 0 and int(self.substeps) == self.substeps
                and 1 <= self.substeps <= MAX_SUBSTEPS):
            raise ConfigError(f"need sample_rate_hz > 0 and an integer substeps in 1 … {MAX_SUBSTEPS}")
        d = self.regulator.dead_time_s / self.substep_s
        if abs(d - round(d)) > 1e-6:
            raise ConfigError(
                f"dead time {self.regulator.dead_time_s} s must be a whole number of internal steps "
                f"({self.substep_s} s); change substeps or dead_time_s"
            )

    @property
    def dt_s(self) -> float:
        """Sample period (s)."""
        return 1.0 / self.sample_rate_hz

    @property
    def substep_s(self) -> float:
        """Internal integration step (s)."""
        return self.dt_s / int(self.substeps)

    @property
    def dead_time_steps(self) -> int:
        """Regulator dead time in internal steps."""
        return int(round(self.regulator.dead_time_s / self.substep_s))

    def noise_free(self) -> PneuNetConfig:
        """The same rig with no ADC noise, no sensor drift and no camera noise (quantization kept)."""
        return replace(
            self,
            sensor=replace(self.sensor, adc_noise_v=0.0, drift_std_frac=0.0),
            camera=replace(self.camera, noise_deg=0.0),
        )


def parameter_sources(config: object) -> dict[str, str]:
    """Every parameter of a (nested) config dataclass mapped to its stated source.

    Returns:
        ``{"regulator.tau_s": "...", ...}`` for every leaf parameter.
    """
    if not is_dataclass(config):
        raise ConfigError(f"parameter_sources needs a config dataclass (e.g. PneuNetConfig()), got {config!r}")
    out: dict[str, str] = {}
    for f in fields(config):  # type: ignore[arg-type]
        value = getattr(config, f.name)
        if is_dataclass(value):
            out.update({f"{f.name}.{k}": v for k, v in parameter_sources(value).items()})
        else:
            out[f.name] = f.metadata.get("source", "")
    return out


# --------------------------------------------------------------------------------------------------
# Building blocks (pure functions, vectorized)
# --------------------------------------------------------------------------------------------------


def first_order_lag(s: np.ndarray, a: float | np.ndarray, y0: float | np.ndarray = 0.0) -> np.ndarray:
    r"""Exact discretization of :math:`\tau \dot y = s - y` for a zero-order-held input.

    :math:`y_0` given, :math:`y_{k} = a\,y_{k-1} + (1 - a)\,s_{k-1}` with :math:`a = e^{-h/\tau}`.

    Args:
        s: input, shape ``(*batch, K)`` (held constant over each step).
        a: pole ``exp(-h / tau)``, scalar or shape ``(*batch,)``.
        y0: initial value, scalar or shape ``(*batch,)``.

    Returns:
        ``y``, shape ``(*batch, K)``; ``y[..., k]`` depends on ``s[..., :k]`` only.
    """
    s = np.asarray(s, dtype=float)
    a = np.broadcast_to(np.asarray(a, dtype=float), s.shape[:-1])
    y0 = np.broadcast_to(np.asarray(y0, dtype=float), s.shape[:-1])
    out = np.empty_like(s)
    for idx in np.ndindex(s.shape[:-1]):
        ai = float(a[idx])
        # y_k - y0 a^k follows the zero-state recursion; lfilter does it in C.
        zs = lfilter([0.0, 1.0 - ai], [1.0, -ai], s[idx])
        out[idx] = zs + float(y0[idx]) * ai ** np.arange(s.shape[-1])
    return out


def play_operator(x: np.ndarray, r: float | np.ndarray, y0: float | np.ndarray) -> np.ndarray:
    r"""Play (backlash) operator :math:`y_k = \min(x_k + r, \max(x_k - r, y_{k-1}))`, :math:`y_{-1} = y_0`.

    Each step is a clamp :math:`y \mapsto \mathrm{clip}(y, x_k - r, x_k + r)`; clamps compose into
    clamps (:math:`\mathrm{clip}(\mathrm{clip}(y, a_1, b_1), a_2, b_2) = \mathrm{clip}(y,
    \mathrm{clip}(a_1, a_2, b_2), \mathrm{clip}(b_1, a_2, b_2))`), so the whole recursion is an
    associative prefix scan done here in :math:`\lceil\log_2 K\rceil` vectorized passes. The result
    is exact (only selections, no arithmetic on the state).

    Args:
        x: input, shape ``(*batch, K)``.
        r: thresholds >= 0, scalar or shape ``(*batch,)``.
        y0: state before the first sample, scalar or shape ``(*batch,)``.

    Returns:
        ``y``, shape ``(*batch, K)``.
    """
    x = np.asarray(x, dtype=float)
    r = np.asarray(r, dtype=float)[..., None]
    lo = x - r  # (*batch, K)
    hi = x + r
    lo, hi = np.broadcast_arrays(lo, hi)
    lo = lo.copy()
    hi = hi.copy()
    n = x.shape[-1]
    k = 1
    while k < n:
        # prefix over [.., i-k] (earlier) followed by block (i-k, i] (later): later ∘ earlier
        new_lo = np.clip(lo[..., :-k], lo[..., k:], hi[..., k:])
        new_hi = np.clip(hi[..., :-k], lo[..., k:], hi[..., k:])
        lo[..., k:] = new_lo
        hi[..., k:] = new_hi
        k *= 2
    y0 = np.asarray(y0, dtype=float)[..., None]
    return np.clip(y0, lo, hi)


def effective_pressure(p_kpa: np.ndarray, config: ActuatorConfig) -> np.ndarray:
    """Prandtl–Ishlinskii output rescaled to an effective pressure in [0, 75] kPa.

    Args:
        p_kpa: pressure, shape ``(K,)``, starting from rest (the play states start at ``r_i``, the
            state after a full deflation).

    Returns:
        ``p_e``, shape ``(K,)``.
    """
    r = np.asarray(config.play_thresholds_kpa, dtype=float)
    w = np.asarray(config.play_weights, dtype=float)
    w = w / w.sum()
    plays = play_operator(np.broadcast_to(p_kpa, (r.size, p_kpa.shape[-1])), r, r)  # (n_play, K)
    h = w @ plays
    c = float(w @ r)
    return (h - c) * P_MAX_KPA / (P_MAX_KPA - 2.0 * c)


def quasi_static_angle(p_e_kpa: np.ndarray, config: ActuatorConfig) -> np.ndarray:
    r"""Quasi-static curve :math:`\theta_{75}[(1-\beta)(p/75) + \beta (p/75)^3]` in degrees."""
    q = np.asarray(p_e_kpa, dtype=float) / P_MAX_KPA
    return config.theta75_deg * ((1.0 - config.beta) * q + config.beta * q**3)


def creep(theta_qs: np.ndarray, step_s: float, config: ActuatorConfig) -> np.ndarray:
    r"""Generalized Maxwell creep: :math:`x = (1-\sum c_j)\theta_{qs} + \sum c_j z_j`, :math:`\tau_j\dot z_j = \theta_{qs} - z_j`.

    Starts from rest (:math:`z_j = 0`). A step of height :math:`\Theta` at ``k = 0`` gives exactly
    :math:`x_k = \Theta (1 - \sum_j c_j e^{-k h/\tau_j})`.

    Args:
        theta_qs: quasi-static angle, shape ``(K,)``.
        step_s: integration step ``h`` (s).

    Returns:
        angle, shape ``(K,)``.
    """
    c = np.asarray(config.creep_weights, dtype=float)
    tau = np.asarray(config.creep_tau_s, dtype=float)
    x = (1.0 - c.sum()) * theta_qs
    for cj, tj in zip(c, tau, strict=True):
        x = x + cj * first_order_lag(theta_qs, math.exp(-step_s / tj))
    return x


def regulator(setpoint_kpa: np.ndarray, config: PneuNetConfig) -> np.ndarray:
    """Regulator output at the internal rate from setpoints held over each sample.

    Args:
        setpoint_kpa: setpoint per sample, shape ``(T,)``, already clamped to [0, 75].

    Returns:
        pressure at every internal step, shape ``(T * substeps,)``; index ``t * substeps`` is the
        pressure at tick ``t``, which depends on setpoints ``< t`` only (dead time < one sample).
    """
    ns = int(config.substeps)
    held = np.repeat(setpoint_kpa, ns)  # (K,)
    d = config.dead_time_steps
    delayed = np.concatenate([np.zeros(d), held[: held.size - d]]) if d else held
    p = first_order_lag(delayed, math.exp(-config.substep_s / config.regulator.tau_s))
    res = config.regulator.resolution_kpa
    if res > 0:
        p = res * np.round(p / res)
    return np.clip(p, P_MIN_KPA, P_MAX_KPA)


def divider_voltage(r_ohm: np.ndarray, config: SensorConfig) -> np.ndarray:
    """Voltage across the sensor in the divider: ``V_s * R / (R + R_s)``."""
    r_ohm = np.asarray(r_ohm, dtype=float)
    return config.supply_v * r_ohm / (r_ohm + config.series_ohm)


def adc_quantize(v: np.ndarray, config: SensorConfig) -> np.ndarray:
    """Round to the ADC grid ``adc_min_v + code * lsb``, codes clipped to ``[0, 2**bits - 1]``."""
    lsb = config.adc_lsb_v
    code = np.clip(
        np.round((np.asarray(v, dtype=float) - config.adc_min_v) / lsb), 0, 2 ** int(config.adc_bits) - 1
    )
    return config.adc_min_v + code * lsb


# --------------------------------------------------------------------------------------------------
# The rig
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunTruth:
    """Ground truth of a run, never shown to an estimator. All arrays have shape ``(T,)``.

    Attributes:
        angle_deg: true bending angle x_t (deg).
        commanded_pressure_kpa: regulator setpoint actually issued at tick t
            (nominal + hidden offset + hidden noise, clamped to [0, 75]).
        actual_pressure_kpa: regulator output pressure at tick t (kPa).
        effective_pressure_kpa: Prandtl–Ishlinskii effective pressure p_e (kPa).
        quasi_static_angle_deg: theta(p_e) before creep (deg).
        geometric_strain: strain of the sensor channel from the curvature.
        sensor_strain: strain seen by the eGaIn channel after the sensing layer's lag.
        drift_frac: relative R0 drift.
        sensor_resistance_ohm: sensor resistance R (Ohm).
        sensor_v_clean: divider voltage before ADC noise and quantization (V).
        offset_kpa: the hidden pressure offset of this run.
    """

    angle_deg: np.ndarray
    commanded_pressure_kpa: np.ndarray
    actual_pressure_kpa: np.ndarray
    effective_pressure_kpa: np.ndarray
    quasi_static_angle_deg: np.ndarray
    geometric_strain: np.ndarray
    sensor_strain: np.ndarray
    drift_frac: np.ndarray
    sensor_resistance_ohm: np.ndarray
    sensor_v_clean: np.ndarray
    offset_kpa: float


@dataclass(frozen=True)
class Run:
    """One recorded run. The first three arrays (shape ``(T,)``) are what an estimator may see.

    Attributes:
        pressure_kpa: the nominal pressure u_t the estimators are told (kPa).
        sensor_v: ADC reading of the sensor voltage y_t (V).
        camera_deg: noisy camera angle (deg), a training label only.
        truth: ground truth, kept apart.
        dt_s: sample period (s).
    """

    pressure_kpa: np.ndarray
    sensor_v: np.ndarray
    camera_deg: np.ndarray
    truth: RunTruth
    dt_s: float

    def __len__(self) -> int:
        return int(self.pressure_kpa.shape[0])

    @property
    def time_s(self) -> np.ndarray:
        """Sample times (s), shape ``(T,)``."""
        return np.arange(len(self)) * self.dt_s

    def segment(self, start: int, stop: int) -> Run:
        """Samples ``start:stop`` of every array (visible and truth)."""
        sl = slice(start, stop)
        t = self.truth
        truth = RunTruth(
            **{f.name: getattr(t, f.name)[sl] for f in fields(t) if f.name != "offset_kpa"},
            offset_kpa=t.offset_kpa,
        )
        return Run(self.pressure_kpa[sl], self.sensor_v[sl], self.camera_deg[sl], truth, self.dt_s)


def _as_generator(seed: int | np.random.Generator) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    if is_int(seed) and 0 <= int(seed) <= MAX_SEED:
        return np.random.default_rng(int(seed))
    raise ConfigError(f"seed must be an integer in 0 … 2**63 - 1 or a numpy Generator, got {seed!r}")


def validate_pressure(p_kpa: np.ndarray, name: str = "nominal_pressure_kpa", min_len: int = 3) -> np.ndarray:
    """Check a pressure sequence: 1-D, finite, within [0, 75] kPa, at least ``min_len`` samples.

    Raises:
        ShapeError, NonFiniteError, OutOfDomainError, InsufficientDataError.
    """
    if not (is_int(min_len) and min_len >= 0):
        raise ConfigError(f"min_len must be an integer >= 0, got {min_len!r}")
    p = real_array(p_kpa, name)
    if p.ndim != 1:
        raise ShapeError(f"{name} must be 1-D of shape (T,), got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        bad = int(np.flatnonzero(~np.isfinite(p))[0])
        raise NonFiniteError(f"{name} holds a non-finite value at index {bad}; pressures must be finite")
    if p.size and (p.min() < P_MIN_KPA or p.max() > P_MAX_KPA):
        raise OutOfDomainError(
            f"{name} spans [{p.min():.3g}, {p.max():.3g}] kPa; the rig accepts {P_MIN_KPA}-{P_MAX_KPA} kPa"
        )
    if p.size < min_len:
        raise InsufficientDataError(f"{name} has {p.size} samples; at least {min_len} are needed")
    return p


def run(
    nominal_pressure_kpa: np.ndarray,
    offset_kpa: float = 0.0,
    *,
    seed: int | np.random.Generator,
    input_noise_frac: float = 0.0,
    config: PneuNetConfig | None = None,
) -> Run:
    """Run the rig on a nominal pressure sequence.

    The regulator is commanded ``clip(u * (1 + input_noise_frac * n_t) + offset_kpa, 0, 75)`` with
    ``n_t ~ N(0, 1)`` i.i.d.; the estimators are told ``u`` only. The rig starts at rest (0 kPa,
    fully deflated, no creep, sensor relaxed); sensor drift starts from its stationary law.

    Args:
        nominal_pressure_kpa: nominal command u_t, shape ``(T,)``, in [0, 75] kPa, T >= 3.
        offset_kpa: hidden pressure offset (Test 3: +5 kPa); ``u + offset`` must stay in [0, 75].
        seed: int seed or ``numpy.random.Generator`` (required; draws: input noise, drift,
            ADC noise, camera noise, each a ``(T,)`` standard normal, in that order).
        input_noise_frac: hidden relative noise on the command (0.01 = 1 %).
        config: rig parameters; default ``PneuNetConfig()``.

    Returns:
        :class:`Run` with the visible arrays and the :class:`RunTruth`.

    Raises:
        ShapeError, NonFiniteError, OutOfDomainError, InsufficientDataError, ConfigError.
    """
    cfg = PneuNetConfig() if config is None else config
    if not isinstance(cfg, PneuNetConfig):
        raise ConfigError(f"config must be a PneuNetConfig (or None for the default rig), got {config!r}")
    u = validate_pressure(nominal_pressure_kpa)
    offset_kpa = real_scalar(offset_kpa, "offset_kpa")
    if not math.isfinite(offset_kpa):
        raise NonFiniteError(f"offset_kpa must be finite, got {offset_kpa}")
    input_noise_frac = real_scalar(input_noise_frac, "input_noise_frac", ConfigError)
    if not (math.isfinite(input_noise_frac) and 0 <= input_noise_frac <= 1):
        raise ConfigError(f"input_noise_frac must be a relative noise in [0, 1], got {input_noise_frac}")
    validate_pressure(u + offset_kpa, name="nominal_pressure_kpa + offset_kpa")
    rng = _as_generator(seed)
    n_t = u.size
    noise_in, noise_drift, noise_adc, noise_cam = rng.standard_normal((4, n_t))

    ns = int(cfg.substeps)
    h = cfg.substep_s
    ticks = slice(None, None, ns)
    act, sen = cfg.actuator, cfg.sensor

    # 1. regulator
    command = np.clip(u * (1.0 + input_noise_frac * noise_in) + offset_kpa, P_MIN_KPA, P_MAX_KPA)
    p = regulator(command, cfg)  # (K,)
    # 2-4. actuator
    p_e = effective_pressure(p, act)
    theta_qs = quasi_static_angle(p_e, act)
    angle = creep(theta_qs, h, act)
    # 5. sensor (internal rate for the lag, then ticks)
    eps_g = sen.strain_per_rad * np.deg2rad(angle)
    eps_v = (1.0 - sen.lag_weight) * eps_g + sen.lag_weight * first_order_lag(
        eps_g, math.exp(-h / sen.lag_tau_s)
    )
    eps_play = play_operator(eps_v, sen.play_strain, sen.play_strain) - sen.play_strain
    eps_s = (1.0 - sen.hysteresis_weight) * eps_v + sen.hysteresis_weight * eps_play
    phi = math.exp(-cfg.dt_s / sen.drift_tau_s)
    innov = sen.drift_std_frac * noise_drift
    innov[1:] *= math.sqrt(1.0 - phi * phi)  # first sample: stationary draw
    drift = lfilter([1.0], [1.0, -phi], innov)
    p_t, eps_s_t = p[ticks], eps_s[ticks]
    resistance = (
        sen.r0_ohm * (1.0 + drift) * (1.0 + eps_s_t) ** 2 * (1.0 + sen.pressure_sensitivity_per_kpa * p_t)
    )
    v_clean = divider_voltage(resistance, sen)
    sensor_v = adc_quantize(v_clean + sen.adc_noise_v * noise_adc, sen)
    # 6. camera
    angle_t = angle[ticks]
    camera = angle_t + cfg.camera.noise_deg * noise_cam

    truth = RunTruth(
        angle_deg=angle_t,
        commanded_pressure_kpa=command,
        actual_pressure_kpa=p_t,
        effective_pressure_kpa=p_e[ticks],
        quasi_static_angle_deg=theta_qs[ticks],
        geometric_strain=eps_g[ticks],
        sensor_strain=eps_s_t,
        drift_frac=drift,
        sensor_resistance_ohm=resistance,
        sensor_v_clean=v_clean,
        offset_kpa=float(offset_kpa),
    )
    return Run(pressure_kpa=u.copy(), sensor_v=sensor_v, camera_deg=camera, truth=truth, dt_s=cfg.dt_s)
