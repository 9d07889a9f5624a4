r"""Simulated shaking bottle held by a three-fingered hand with tactile arrays (SPEC §3A, paper 000 §IV-A).

The rig plays the lab of paper 000: a wrist joint rocks a bottle holding 160 g of liquid; the six
tactile pads of the hand (486 texels) record the grip pressures at 30 frames/s; the estimator has
to infer the liquid's viscosity from those readings. Ground truth (slosh state, wrench, pad
forces) is returned separately from what an estimator may see (:class:`Recording`).

**Frames.** The plane of motion is the tank frame :math:`(x', z')`: :math:`z'` along the bottle's
axis (up when the bottle stands level), :math:`x'` across it; the origin is on the wrist axis.
:math:`J = [[0, -1], [1, 0]]` is the rotation by +90°.

**Wrist trajectory** (commanded joint angle of the last arm joint)

.. math:: q(t) = \varphi + A\, r(t) \sin(2\pi f t), \qquad r(t) = \tfrac12\bigl(1 - \cos(\pi t / T_r)\bigr)\ (t < T_r),\ 1\ \text{after},

with the action :math:`x = (f, \varphi)`. The paper defines the rotation angle as "the angle of the
last arm joint at one of the end-points of the shaking trajectory" and says that at 0° "the bottle
is held horizontally while being shaken"; we read :math:`\varphi` as the posture the wrist rocks
about (:math:`q` swings between :math:`\varphi \pm A`), so that :math:`\varphi = 0` is the level
bottle. :math:`A` = :data:`SHAKE_AMPLITUDE_DEG` = 15° (assumed). The tank turns by
:math:`\vartheta = s\,q` with :math:`s` = :data:`TANK_ANGLE_SIGN` = −1: a sign convention, chosen
so that, as in the paper's Fig. 5a, the informative high-frequency region lies at positive angles.
Every action starts with the liquid in the tilted posture, plus a residual slosh left by the
arm's move between actions (pendulum angle and rate drawn N(0, σ²), N(0, (ω₁σ)²),
σ = :data:`RESIDUAL_SLOSH_RAD` = 0.005 rad, assumed), the amplitude ramped in over
:math:`T_r` = 2 s; 3 s of settling precede the 5 s recording. Water (ζ ≈ 0.006, decay time
1/ζω₁ ≈ 9 s) still rings at :math:`f_1` after 3 s, oil and glycerine do not; at low drive
frequency, where little else lies in the feature band, that faint ring is one of water's cues.

**Slosh** — first-mode equivalent pendulum (Abramson, NASA SP-106 ch. 6; Dodge 2000) of an upright
cylinder of radius :math:`R` filled to :math:`h = m / (\rho \pi R^2)`:

.. math::
    \omega_1^2 = \frac{g \xi}{R}\tanh\frac{\xi h}{R},\quad
    L_1 = \frac{R}{\xi}\coth\frac{\xi h}{R},\quad
    m_1 = m \frac{R}{2.2 h}\tanh\frac{\xi h}{R},\quad m_0 = m - m_1,\quad \xi = 1.841,

bob height above the liquid's c.g. :math:`h_1 = h/2 - (2R/\xi)\tanh(\xi h / 2R)`, hinge
:math:`L_1` above the bob (Dodge 2000; the same height as the Housner / ACI 350.3 convective mass
with base pressure included, minus :math:`L_1`). The fixed mass :math:`m_0` sits at :math:`h_0` above
the liquid's c.g., :math:`m_0 h_0 + m_1 h_1 = 0`, so that the model keeps the liquid's c.g. at
:math:`h/2` (above the free surface at these shallow fills, as Dodge notes is usual). Pendulum angle :math:`\psi` relative to the tank, hinge at
:math:`p_H` (tank frame), :math:`\hat t = (\cos\psi, \sin\psi)`:

.. math::
    \ddot\psi = -\ddot q\Bigl(1 + \frac{(J p_H)\cdot\hat t}{L_1}\Bigr) + \dot q^2 \frac{p_H\cdot\hat t}{L_1}
                - \omega_1^2 \sin(q + \psi) - 2\zeta\omega_1\dot\psi,

(written with :math:`q` for the tank rotation :math:`\vartheta`), integrated with fixed-step RK4
(:attr:`BottleRigConfig.substeps` per frame), vectorized over recordings. The :math:`\dot q^2`
term (centripetal; the bottle sits :math:`X_b` off the wrist axis) and the part of the first term
that the tilted pendulum (:math:`\psi \approx -q`) turns into products :math:`q\ddot q` drive the
slosh mode at :math:`2f`, with a size set by the mean tilt; :math:`\omega_1^2\sin(q + \psi)` and the
rest of the first term drive it at :math:`1f`. Gravity's even term :math:`m g \cos q` loads the
pads at :math:`2f` (φ = 0) or :math:`1f` (φ ≠ 0) through the axial force. Damping ratio (Stephens et al. 1962, NASA TN D-1367; the same correlation as in Dodge 2000; bulk term Lamb):

.. math::
    \zeta = 0.79\sqrt{\frac{\nu}{g^{1/2}R^{3/2}}}\Bigl[1 + \frac{0.318}{\sinh(\xi h/R)}
            \Bigl(1 + \frac{1 - h/R}{\cosh(\xi h/R)}\Bigr)\Bigr] + \frac{\nu k^2}{\omega_1},\qquad k = \xi / R.

**Geometry and why.** :data:`BOTTLE_RADIUS_M` = 45 mm (a wide jar, assumed). With 160 g the fill
is 20–29 mm deep and the slosh mode sits at 2.6–2.9 Hz (water 2.80, motor oil 2.90, 30 cSt mix 2.66,
glycerine 2.62 Hz): at the top of the 1.35–2.9 Hz feature band, above every drive frequency
(f ≤ 1.1 Hz, :math:`f/f_1 \le 0.42`), so the 1f response is quasi-static and nearly the same for
every liquid, while :math:`2f` reaches :math:`0.76\text{–}0.84\,f_1` at the top of the action box and
:math:`3f` crosses :math:`f_1` near f ≈ 0.9 Hz: only there does a lightly damped liquid ring and a
heavily damped one not. A 30 mm bottle (mode at ≈3.9 Hz, above the band) would hide the mode;
55 mm (mode at 1.9–2.2 Hz) would put the 2f resonance inside the action box for every liquid. Equal mass but different
density gives different fill heights and so different :math:`f_1` and :math:`m_1` (the confound).

**Wrench on the bottle** (what the hand supplies, tank frame), rigid part :math:`m_r = m_b + m_0`
at :math:`p_c`, bob at :math:`p = p_H + L_1(\sin\psi, -\cos\psi)`, gravity
:math:`g' = -g(\sin q, \cos q)`:

.. math::
    F = m_r(\ddot q J p_c - \dot q^2 p_c - g') + m_1(a'_{bob} - g'),\quad
    M = (p_c - G)\times m_r(\cdot) + I_r\ddot q + (p - G)\times m_1(a'_{bob} - g')

(moments about the grip centre :math:`G`: Newton–Euler of the whole system, so the bob's term
acts at the bob, which includes the damping couple between pendulum and tank, the part of
:math:`m_1(a'_{bob} - g')` across the rod;
:math:`I_r` is the rigid part's inertia about its own c.g. :math:`p_c`, parallel-axis terms
included; :math:`m_0`'s own share is the frozen liquid's, :math:`m_0(3R^2 + h^2)/12`, assumed).

The wrist axis passes through the grip centre's height (:data:`WRIST_AXIS_HEIGHT_M` =
:data:`GRIP_HEIGHT_M` = 50 mm above the bottom), the bottle's axis :data:`BOTTLE_AXIS_OFFSET_M` =
90 mm from it.

**Grip model.** Fingers 1 (upper, :math:`z' = z_G + d`) and 2 (lower) on the :math:`-x'` side,
thumb on the :math:`+x'` side, two pads each (proximal 14×6 and distal 13×6 texels, 3.4 mm pitch:
6 pads, 486 texels, Schunk SDH/DSA layout). Joints are position-held after a force-controlled
grasp, so the lateral force :math:`F_{x'}` moves :math:`\pm F_{x'}/2` between the two sides, the
moment :math:`M` moves :math:`\pm M / 2d` between the two fingers, and the axial force
:math:`F_{z'}` is carried by friction in proportion to the pads' normal forces, shifting each
contact patch by (shear / tangential stiffness) along the pad. Each pad's contact is a
Hertz-scaled footprint (radius :math:`a = a_1 N^{1/3}`, Gaussian pressure of s.d. :math:`a/2`
carrying :math:`N`): the peak pressure grows as :math:`N^{1/3}`, an even (and odd) contact
nonlinearity that maps 1f loads into 2f readings, and edge texels respond nonlinearly to the
patch shift.

**Readings.** counts = round(gain · drift(t) · sensitivity · pressure + noise), 0 below the
threshold, clipped to 0..4095 (12 bit), 30 frames/s. Per grasp: pad forces, patch centres, a
per-texel gain spread ±15 %, and a per-pad multiplicative drift (creep toward a few % lower over
~10 s plus slow wobble) that continues across the recordings of one grasp (pass
``start_time_s``). The threshold (40 counts, ≈13 noise s.d.) keeps ≈23 texels (15–31) responsive
per grasp; a higher one makes edge texels switch on and off within a cycle, a strongly
grasp-dependent nonlinearity (at 90 counts the grasp-to-grasp feature s.d. at f = 1.1 Hz was 3×
larger).

**Grasp repeatability.** The contact centre of each pad is drawn within ±0.25 texel
(±0.85 mm) of the pad's middle (:attr:`BottleRigConfig.patch_jitter_texels`, assumed: a
position-repeatable re-grasp of the same bottle at the same height). It is the grasp parameter
that the features depend on most: at the informative actions (f ≈ 0.94 Hz, φ = 20°, log
features :func:`~bayesense.features.tactile.stabilize_features`) the between-grasp s.d. of a
bin, averaged over the bins, was 0.21 (water) / 0.13 (oil) at ±1.5 texels, 0.15 / 0.11 at ±0.5,
0.10 / 0.08 at ±0.25 and 0.11 / 0.07 at 0, against within-grasp s.d. 0.09–0.14; pad forces, the
proximal share, gain spread and drift each moved it by ≤ 0.02. A run keeps one grasp, so this part
of the error repeats from step to step (the estimator models it: :mod:`bayesense.experiments.viscosity_noise`).

**Where the liquids separate (measured with the earlier ±1.5-texel grasp jitter, a new grasp per
recording, 16 per liquid and action, 9×7 grid over the box).** d′ = between-liquid feature distance / pooled
feature s.d.: water–glycerine median 1.3, max 4.7 (41 % of the grid below 1); water–oil median
0.65, max 4.9 (67 % below 1; informative mainly at f ≈ 0.9 Hz where 3f meets water's mode);
oil–glycerine median 0.05, max 2.5 (76 % below 1; informative at f ≥ 1.0 Hz, where 2f approaches
the mode). The feature s.d. is ≈0.07–0.09 per bin at f ≤ 0.6 Hz (little but noise and weak
harmonics in the band) and 0.01–0.03 at f ≥ 0.8 Hz; most of the latter is grasp to grasp.

Every physical parameter is a module constant or a :class:`BottleRigConfig` field with its source
or "(assumed)".
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from bayesense.errors import ConfigError, NonFiniteError, OutOfDomainError, ShapeError

from ..checks import is_finite_real, is_int, is_real, real_scalar, to_numpy

__all__ = [
    "ACTION_BOX",
    "ALL_LIQUIDS",
    "FRAME_RATE_HZ",
    "GLYCERINE",
    "MIN_FILL_RADIUS_RATIO",
    "MIX_30",
    "MOTOR_OIL",
    "N_PADS",
    "N_TEXELS",
    "PAD_SHAPES",
    "RECORD_S",
    "REFERENCE_ACTION",
    "SETTLE_S",
    "TRAINING_LIQUIDS",
    "WATER",
    "BottleRig",
    "BottleRigConfig",
    "BottleSession",
    "Grasp",
    "Liquid",
    "Recording",
    "RecordingTruth",
    "SloshParameters",
    "check_action",
    "damping_ratio",
    "density_range_kg_m3",
    "fill_height_m",
    "glycerol_water_density",
    "integrate_slosh",
    "liquid_from_viscosity",
    "slosh_frequency_hz",
    "slosh_parameters",
    "wrist_trajectory",
]

# ----------------------------------------------------------------------------------------------
# Constants with their sources
# ----------------------------------------------------------------------------------------------

GRAVITY_M_S2 = 9.81  # standard gravity
XI_1 = 1.841  # first root of J1'(x) = 0: first antisymmetric slosh mode of a cylinder (SP-106)
SP106_MASS_DENOM = 2.2  # m1 = m R/(2.2 h) tanh(xi h/R): 2.2 ~ xi (xi^2 - 1) / 2 = 2.199 (SP-106 Table 6.1)
STEPHENS_BL_COEF = 0.79  # 4.98 / (2 pi): log decrement -> damping ratio (Stephens et al. 1962, TN D-1367)
STEPHENS_BRACKET_COEF = 0.318  # same source; "verify before relying on the constants" (SPEC)
# Shallowest fill the slosh model is used for, as a fraction of the radius: h >= 0.2 R (chosen; 9 mm,
# ~2800 kg/m³ for 160 g in this bottle). The one-mode linear pendulum (SP-106, Dodge 2000) assumes a
# small wave amplitude against the depth; as h/R -> 0 the mode becomes a shallow-water wave whose
# response to the 15° shake is no longer small against h (bores, hydraulic jumps), and the Stephens
# damping's bottom term 1/sinh(xi h/R), fitted on fills of order R, takes over (at 0.2 R the bracket
# is 2.5, at the training liquids' 0.44-0.64 R 1.5-1.3; at 1e8 kg/m³ the integration overflows). The
# training liquids sit well inside; 0.2 R leaves room for liquids up to ~2.2x glycerine's density.
MIN_FILL_RADIUS_RATIO = 0.2

LIQUID_MASS_KG = 0.160  # contents matched to 160 g (paper 000 §IV-A)
BOTTLE_RADIUS_M = 0.045  # inner radius (assumed; chosen so f1 is at the top of the feature band)
BOTTLE_MASS_KG = 0.100  # empty bottle (assumed)
BOTTLE_HEIGHT_M = 0.12  # (assumed)
BOTTLE_AXIS_OFFSET_M = 0.09  # bottle axis to wrist axis, across the bottle (assumed: palm + radius)
GRIP_HEIGHT_M = 0.05  # grip centre above the bottle's bottom (assumed)
WRIST_AXIS_HEIGHT_M = 0.05  # wrist axis above the bottle's bottom (assumed)
FINGER_HALF_SPACING_M = 0.02  # fingers 1 and 2 at z_G +- d (assumed)

SHAKE_AMPLITUDE_DEG = 15.0  # wrist rocks +-15 deg about the action angle (assumed)
RAMP_S = 2.0  # amplitude ramp-in at the start of each action (assumed)
RESIDUAL_SLOSH_RAD = 0.005  # s.d. of the pendulum angle left by the repositioning move between actions (assumed)
SETTLE_S = 3.0  # settling before recording (paper 000 §IV-B)
RECORD_S = 5.0  # recording length (paper 000 §IV-A)
FRAME_RATE_HZ = 30.0  # DSA tactile frame rate, <= 30 fps (Schunk SDH DSA driver)

TANK_ANGLE_SIGN = -1.0  # tank-frame rotation = TANK_ANGLE_SIGN * joint angle (sign convention, see docstring)
ACTION_BOX = ((0.3, 1.1), (-25.0, 25.0))  # (f Hz, phi deg) explored in training (paper 000 §IV-A)
REFERENCE_ACTION = (0.5, 0.0)  # step 1 of every run, used to normalize the sensor (paper §IV-B)

# Tactile pads (Schunk SDH with DSA 9205/9210 arrays): 3 fingers x (proximal 14x6, distal 13x6).
PAD_NAMES = ("finger1_proximal", "finger1_distal", "finger2_proximal", "finger2_distal",
             "thumb_proximal", "thumb_distal")
PAD_SHAPES = ((14, 6), (13, 6), (14, 6), (13, 6), (14, 6), (13, 6))  # (rows along finger, cols along z')
N_PADS = 6
N_TEXELS = sum(r * c for r, c in PAD_SHAPES)  # 486
PAD_OFFSETS = tuple(int(v) for v in np.cumsum([0] + [r * c for r, c in PAD_SHAPES])[:-1])
TEXEL_PITCH_MM = 3.4  # (SPEC table, DSA 9205)
ADC_MAX = 4095  # 12-bit readings


VISCOSITY_DOMAIN_CST = (0.1, 1.0e4)  # θ in [-1, 4], the paper's belief axis (Fig. 3)
# the contact centre stays on the pad: within half the narrowest pad dimension (6 columns) of its middle
MAX_PATCH_JITTER_TEXELS = (min(c for _, c in PAD_SHAPES) - 1) / 2  # 2.5 texels


def _as_float_array(v, name: str, unit: str, error=OutOfDomainError) -> np.ndarray:
    """``v`` (a number, an array-like of numbers or a tensor) as a float64 array; ``error`` if not numeric."""
    a = None if v is None or isinstance(v, str | bytes) else to_numpy(v)
    try:
        a = np.asarray(a)
    except (TypeError, ValueError):  # ragged nested sequences
        a = None
    if a is None or a.dtype.kind not in "iuf":
        raise error(f"{name} must be a number ({unit}) or an array of numbers, got {v!r}")
    return a.astype(float, copy=False)


def _as_scalar(v, name: str, unit: str) -> float:
    a = _as_float_array(v, name, unit)
    if a.ndim != 0:
        raise ShapeError(f"{name} must be one number ({unit}), got shape {a.shape}")
    return float(a)


def _as_rng(rng, name: str = "rng") -> np.random.Generator:
    """A numpy Generator from a Generator or a non-negative int seed (ConfigError otherwise)."""
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is not None and not isinstance(rng, bool | np.bool_):  # None: fresh entropy, not reproducible
        try:
            return np.random.default_rng(rng)
        except (TypeError, ValueError):
            pass
    raise ConfigError(f"{name} must be a numpy Generator or a non-negative int seed, got {rng!r}")


def _as_config(config) -> BottleRigConfig:
    if config is None:
        return BottleRigConfig()
    if not isinstance(config, BottleRigConfig):
        raise ConfigError(f"config must be a BottleRigConfig (or None for the default), got {config!r}")
    return config


def _check_viscosity(cst: np.ndarray, name: str = "viscosity") -> np.ndarray:
    cst = np.asarray(cst, dtype=float)
    if not np.all(np.isfinite(cst)):
        raise OutOfDomainError(f"{name} must be finite (cSt), got {cst[~np.isfinite(cst)][:3].tolist()}")
    lo, hi = VISCOSITY_DOMAIN_CST
    bad = (cst < lo) | (cst > hi)
    if np.any(bad):
        raise OutOfDomainError(
            f"{name} must lie in [{lo}, {hi:g}] cSt (theta = log10 cSt in [-1, 4]); got "
            f"{cst[bad][:3].tolist()}"
        )
    return cst


# ----------------------------------------------------------------------------------------------
# Liquids
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Liquid:
    """A liquid in the bottle.

    Attributes:
        name: label.
        viscosity_cst: kinematic viscosity in cSt (mm²/s).
        density_kg_m3: density in kg/m³ (sets the fill height of the 160 g contents).
    """

    name: str
    viscosity_cst: float
    density_kg_m3: float

    def __post_init__(self) -> None:
        """Raises OutOfDomainError unless the viscosity lies in :data:`VISCOSITY_DOMAIN_CST` and the
        density is a finite number > 0 (both stored as floats)."""
        cst = _as_float_array(self.viscosity_cst, f"Liquid {self.name!r} viscosity_cst", "cSt")
        rho = _as_float_array(self.density_kg_m3, f"Liquid {self.name!r} density_kg_m3", "kg/m³")
        if cst.ndim or rho.ndim:
            raise ShapeError(f"Liquid {self.name!r}: viscosity_cst and density_kg_m3 must be single numbers, "
                             f"got shapes {cst.shape}, {rho.shape}")
        _check_viscosity(cst, f"Liquid {self.name!r} viscosity")
        if not (math.isfinite(float(rho)) and rho > 0):
            raise OutOfDomainError(f"Liquid {self.name!r} density must be a finite number > 0 kg/m³, got {float(rho)!r}")
        object.__setattr__(self, "viscosity_cst", float(cst))
        object.__setattr__(self, "density_kg_m3", float(rho))

    @property
    def theta(self) -> float:
        """θ = log10 of the viscosity in cSt (the estimated parameter)."""
        return math.log10(self.viscosity_cst)

    @property
    def viscosity_m2_s(self) -> float:
        return self.viscosity_cst * 1e-6


WATER = Liquid("water", 1.0, 998.0)  # SPEC table
MOTOR_OIL = Liquid("motor oil", 120.0, 875.0)  # density assumed (SPEC table)
GLYCERINE = Liquid("glycerine", 1200.0, 1260.0)  # SPEC table
MIX_30 = Liquid("water-glycerine 30 cSt", 30.0, 1195.0)  # ~75 % glycerol (SPEC table); never trained
TRAINING_LIQUIDS = (WATER, MOTOR_OIL, GLYCERINE)
ALL_LIQUIDS = (WATER, MOTOR_OIL, GLYCERINE, MIX_30)

# Glycerol-water at 20 °C: (mass %, dynamic viscosity cP, density kg/m³), Dow glycerine tables
# (values as tabulated there, to ~1 %). Kinematic viscosity = cP / (density / 1000).
_GLYCEROL_WATER_TABLE = np.array([
    (0, 1.005, 998.2), (10, 1.31, 1022.1), (20, 1.76, 1046.9), (30, 2.50, 1072.7),
    (40, 3.72, 1099.3), (50, 6.00, 1126.3), (60, 10.8, 1153.4), (70, 22.5, 1180.5),
    (75, 35.5, 1193.8), (80, 60.1, 1207.2), (85, 109.0, 1220.7), (90, 219.0, 1235.2),
    (95, 523.0, 1248.5), (100, 1410.0, 1261.1),
])
_GW_LOG_CST = np.log10(_GLYCEROL_WATER_TABLE[:, 1] / (_GLYCEROL_WATER_TABLE[:, 2] / 1000.0))
_GW_DENSITY = _GLYCEROL_WATER_TABLE[:, 2]


def glycerol_water_density(viscosity_cst: np.ndarray | float) -> np.ndarray:
    """Density (kg/m³) of the glycerol–water mix with this kinematic viscosity at 20 °C.

    Linear interpolation in log10(cSt) along the Dow table; clamped to water (998 kg/m³) below
    1 cSt and to pure glycerol (1261 kg/m³) above ≈1118 cSt.
    """
    cst = np.asarray(viscosity_cst, dtype=float)
    return np.interp(np.log10(cst), _GW_LOG_CST, _GW_DENSITY)


def liquid_from_viscosity(viscosity_cst: float) -> Liquid:
    """The liquid with this viscosity (cSt).

    A viscosity equal (to 1e-9 relative) to a built-in liquid's returns that liquid (so 120 cSt is
    :data:`MOTOR_OIL` at 875 kg/m³). Any other value is a glycerol–water mix whose density is
    interpolated along the glycerol–water line (:func:`glycerol_water_density`).

    Raises:
        OutOfDomainError: non-finite or outside :data:`VISCOSITY_DOMAIN_CST`.
    """
    if isinstance(viscosity_cst, Liquid):
        return viscosity_cst
    try:  # a number (or a one-value array/tensor): not a bool or a string such as "1_000"
        cst = real_scalar(viscosity_cst, "viscosity")
    except (OutOfDomainError, ShapeError) as exc:
        raise OutOfDomainError(f"viscosity must be a number in cSt, got {viscosity_cst!r}") from exc
    _check_viscosity(np.array([cst]))
    for liq in ALL_LIQUIDS:
        if abs(cst - liq.viscosity_cst) <= 1e-9 * liq.viscosity_cst:
            return liq
    return Liquid(f"glycerol-water {cst:g} cSt", cst, float(glycerol_water_density(cst)))


def _as_liquids(liquids) -> list[Liquid]:
    if isinstance(liquids, Liquid):
        return [liquids]
    if isinstance(liquids, str | bytes):
        raise OutOfDomainError(f"liquids must be a Liquid, a viscosity in cSt or a sequence of them, got the string "
                               f"{liquids!r} (the built-in liquids are WATER, MOTOR_OIL, GLYCERINE, MIX_30)")
    liquids = to_numpy(liquids)
    if isinstance(liquids, np.ndarray) and liquids.ndim == 0:
        return [liquid_from_viscosity(float(liquids))]
    if not isinstance(liquids, np.ndarray) and not hasattr(liquids, "__iter__"):
        return [liquid_from_viscosity(liquids)]  # one viscosity
    if isinstance(liquids, np.ndarray):
        if liquids.ndim != 1:
            raise ShapeError(f"liquids must be 1-D (N,), got shape {liquids.shape}")
        return [liquid_from_viscosity(float(v)) for v in liquids]
    return [liquid_from_viscosity(v) for v in liquids]


# ----------------------------------------------------------------------------------------------
# Configuration
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BottleRigConfig:
    """All parameters of the bottle rig (SI units unless the name says otherwise).

    Every field carries its source or "(assumed)" in the comment next to it.
    """

    gravity_m_s2: float = GRAVITY_M_S2
    liquid_mass_kg: float = LIQUID_MASS_KG  # paper 000
    radius_m: float = BOTTLE_RADIUS_M  # (assumed) see module docstring
    bottle_mass_kg: float = BOTTLE_MASS_KG  # (assumed)
    bottle_height_m: float = BOTTLE_HEIGHT_M  # (assumed)
    axis_offset_m: float = BOTTLE_AXIS_OFFSET_M  # (assumed)
    grip_height_m: float = GRIP_HEIGHT_M  # (assumed)
    axis_height_m: float = WRIST_AXIS_HEIGHT_M  # (assumed)
    finger_half_spacing_m: float = FINGER_HALF_SPACING_M  # (assumed)
    amplitude_deg: float = SHAKE_AMPLITUDE_DEG  # (assumed)
    ramp_s: float = RAMP_S  # (assumed)
    residual_slosh_rad: float = RESIDUAL_SLOSH_RAD  # (assumed) s.d. of the slosh left by the move between actions
    settle_s: float = SETTLE_S  # paper 000
    record_s: float = RECORD_S  # paper 000
    frame_rate_hz: float = FRAME_RATE_HZ  # DSA, <= 30 fps
    substeps: int = 6  # RK4 steps per frame (dt = 1/180 s; omega1 dt < 0.1)
    # tactile pads
    texel_pitch_mm: float = TEXEL_PITCH_MM  # SPEC table
    contact_radius_mm_per_n13: float = 2.0  # Hertz a = a1 N^(1/3), elastomer E* ~ 1 MPa on R ~ 10 mm (assumed)
    sensitivity_counts_per_kpa: float = 9.0  # 12-bit full scale ~ 450 kPa (assumed)
    threshold_counts: int = 40  # DSA adjustable threshold, ~13 noise s.d. (assumed setting)
    noise_counts: float = 3.0  # sigma, 2-5 counts (assumed, SPEC)
    gain_spread: float = 0.15  # per-texel, per-grasp gain U(1 - s, 1 + s) (assumed, SPEC)
    finger_force_n: tuple[float, float] = (2.0, 5.0)  # each finger's grip force U(lo, hi); thumb = sum (assumed)
    pad_share: tuple[float, float] = (0.35, 0.65)  # proximal share of a finger's force (assumed)
    tangential_stiffness_n_per_mm: float = 1.0  # pad shear stiffness (assumed)
    patch_jitter_texels: float = 0.25  # contact centre within +-jitter (texels; 0.25 = +-0.85 mm) of the pad middle: a position-repeatable re-grasp of the same bottle (assumed; see module docstring)
    window_half_texels: int = 1  # texels simulated around each contact centre (3x3 per pad; farther ones stay below threshold)
    drift_creep: tuple[float, float] = (-0.06, -0.02)  # per-pad creep amplitude U(lo, hi) (assumed)
    drift_tau_s: float = 10.0  # creep time constant (assumed: "a few % over ~10 s")
    drift_wobble: float = 0.01  # s.d. of each of 3 slow sinusoids, periods 37/61/97 s (assumed)

    def __post_init__(self) -> None:
        positive = ("gravity_m_s2", "liquid_mass_kg", "radius_m", "bottle_mass_kg", "bottle_height_m",
                    "finger_half_spacing_m", "frame_rate_hz", "record_s", "texel_pitch_mm",
                    "contact_radius_mm_per_n13", "sensitivity_counts_per_kpa",
                    "tangential_stiffness_n_per_mm", "drift_tau_s")
        for name in positive:
            v = getattr(self, name)
            if not (is_finite_real(v) and v > 0):
                raise ConfigError(f"BottleRigConfig.{name} must be a positive finite number, got {v!r}")
        for name in ("amplitude_deg", "ramp_s", "residual_slosh_rad", "settle_s", "noise_counts", "gain_spread",
                     "drift_wobble", "patch_jitter_texels", "grip_height_m", "axis_height_m"):
            v = getattr(self, name)
            if not (is_finite_real(v) and v >= 0):
                raise ConfigError(f"BottleRigConfig.{name} must be a finite number >= 0, got {v!r}")
        if not is_finite_real(self.axis_offset_m):
            raise ConfigError(f"BottleRigConfig.axis_offset_m must be finite, got {self.axis_offset_m!r}")
        for name in ("finger_force_n", "pad_share", "drift_creep"):
            pair = getattr(self, name)
            if isinstance(pair, np.ndarray) and pair.shape == (2,) and pair.dtype.kind in "iuf":
                pair = (float(pair[0]), float(pair[1]))  # a numpy pair, kept as a tuple (hashable config)
                object.__setattr__(self, name, pair)
            if not (isinstance(pair, tuple | list) and len(pair) == 2 and all(is_real(v) for v in pair)):
                raise ConfigError(f"BottleRigConfig.{name} must be a (lo, hi) pair of numbers, got {pair!r}")
            lo, hi = pair
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ConfigError(f"BottleRigConfig.{name} must be a (lo, hi) pair with lo <= hi, got {(lo, hi)!r}")
        if self.finger_force_n[0] <= 0 or not 0 < self.pad_share[0] <= self.pad_share[1] < 1:
            raise ConfigError("BottleRigConfig: finger forces must be > 0 and pad shares inside (0, 1)")
        if not (isinstance(self.substeps, int) and not isinstance(self.substeps, bool) and self.substeps >= 1):
            raise ConfigError(f"BottleRigConfig.substeps must be an int >= 1, got {self.substeps!r}")
        if not (isinstance(self.window_half_texels, int) and not isinstance(self.window_half_texels, bool)
                and self.window_half_texels >= 0):
            raise ConfigError("BottleRigConfig.window_half_texels must be an int >= 0")
        if not (is_real(self.threshold_counts) and 0 <= self.threshold_counts <= ADC_MAX):
            raise ConfigError(f"BottleRigConfig.threshold_counts must be a number in 0..{ADC_MAX}, "
                              f"got {self.threshold_counts!r}")
        if self.gain_spread >= 1:
            raise ConfigError("BottleRigConfig.gain_spread must be < 1")
        if self.patch_jitter_texels > MAX_PATCH_JITTER_TEXELS:
            raise ConfigError(
                f"BottleRigConfig.patch_jitter_texels must be in [0, {MAX_PATCH_JITTER_TEXELS:g}] texels (the contact "
                f"centre stays on the 6-column pads), got {self.patch_jitter_texels!r}")
        if self.n_frames < 1:
            raise ConfigError(f"BottleRigConfig.record_s = {self.record_s!r} s at {self.frame_rate_hz!r} fps gives "
                              f"{self.n_frames} frames; a recording needs at least one (record_s >= "
                              f"{0.5 / self.frame_rate_hz:.3g} s; the paper uses 5 s)")

    @property
    def n_frames(self) -> int:
        """Frames per recording (150 at 30 fps for 5 s)."""
        return int(round(self.record_s * self.frame_rate_hz))

    @property
    def n_settle_frames(self) -> int:
        return int(round(self.settle_s * self.frame_rate_hz))

    @property
    def step_duration_s(self) -> float:
        """Settling + recording: the time one action takes (drift clock advance per step)."""
        return (self.n_settle_frames + self.n_frames) / self.frame_rate_hz

    def without_noise(self) -> BottleRigConfig:
        """The same rig with sensor noise, gain spread and drift switched off (readings still 12-bit)."""
        return dataclasses.replace(self, noise_counts=0.0, gain_spread=0.0, drift_creep=(0.0, 0.0),
                                   drift_wobble=0.0, residual_slosh_rad=0.0)


# ----------------------------------------------------------------------------------------------
# Slosh physics (closed forms)
# ----------------------------------------------------------------------------------------------


def fill_height_m(density_kg_m3, mass_kg: float = LIQUID_MASS_KG, radius_m: float = BOTTLE_RADIUS_M):
    """Fill height h = m / (ρ π R²) of the contents (m)."""
    return mass_kg / (np.asarray(density_kg_m3, dtype=float) * math.pi * radius_m**2)


def slosh_frequency_hz(radius_m, fill_height_m, gravity_m_s2: float = GRAVITY_M_S2):
    """First slosh mode of an upright cylinder, f1 = ω1/2π, ω1² = (g ξ/R) tanh(ξ h/R) (SP-106)."""
    R = np.asarray(radius_m, dtype=float)
    h = np.asarray(fill_height_m, dtype=float)
    w2 = gravity_m_s2 * XI_1 / R * np.tanh(XI_1 * h / R)
    return np.sqrt(w2) / (2 * math.pi)


def damping_ratio(viscosity_cst, radius_m, fill_height_m, gravity_m_s2: float = GRAVITY_M_S2):
    """Damping ratio of the first slosh mode: (total, boundary layer, bulk).

    ζ_BL = 0.79 √(ν / (g^½ R^{3/2})) [1 + 0.318/sinh(ξh/R) (1 + (1 − h/R)/cosh(ξh/R))]
    (Stephens et al. 1962; Dodge 2000) and ζ_bulk = ν k²/ω1 with k = ξ/R (Lamb).
    """
    nu = np.asarray(viscosity_cst, dtype=float) * 1e-6
    R = np.asarray(radius_m, dtype=float)
    h = np.asarray(fill_height_m, dtype=float)
    x = XI_1 * h / R
    bracket = 1.0 + STEPHENS_BRACKET_COEF / np.sinh(x) * (1.0 + (1.0 - h / R) / np.cosh(x))
    zeta_bl = STEPHENS_BL_COEF * np.sqrt(nu / (math.sqrt(gravity_m_s2) * R**1.5)) * bracket
    omega = 2 * math.pi * slosh_frequency_hz(R, h, gravity_m_s2)
    zeta_bulk = nu * (XI_1 / R) ** 2 / omega
    return zeta_bl + zeta_bulk, zeta_bl, zeta_bulk


@dataclass(frozen=True)
class SloshParameters:
    """First-mode equivalent pendulum of one liquid in the bottle (SI units; arrays allowed).

    Attributes:
        fill_height_m: h.
        frequency_hz: f1 (inviscid, SP-106).
        omega_rad_s: ω1 = 2π f1.
        zeta, zeta_boundary_layer, zeta_bulk: damping ratios.
        slosh_mass_kg: m1; rigid_liquid_mass_kg: m0 = m − m1.
        pendulum_length_m: L1 = g/ω1².
        bob_height_m: height of m1 above the bottle's bottom (h/2 + h1).
        hinge_height_m: bob height + L1.
        rigid_height_m: height of m0 above the bottle's bottom, h/2 + h0 with m0 h0 + m1 h1 = 0, so
            that the model keeps the liquid's centre of gravity at h/2 (Dodge 2000).
    """

    fill_height_m: np.ndarray
    frequency_hz: np.ndarray
    omega_rad_s: np.ndarray
    zeta: np.ndarray
    zeta_boundary_layer: np.ndarray
    zeta_bulk: np.ndarray
    slosh_mass_kg: np.ndarray
    rigid_liquid_mass_kg: np.ndarray
    pendulum_length_m: np.ndarray
    bob_height_m: np.ndarray
    hinge_height_m: np.ndarray
    rigid_height_m: np.ndarray


def _slosh_arrays(viscosity_cst, density_kg_m3, cfg: BottleRigConfig) -> SloshParameters:
    R, m, g = cfg.radius_m, cfg.liquid_mass_kg, cfg.gravity_m_s2
    h = fill_height_m(density_kg_m3, m, R)
    f1 = slosh_frequency_hz(R, h, g)
    w1 = 2 * math.pi * f1
    zeta, zbl, zbulk = damping_ratio(viscosity_cst, R, h, g)
    x = XI_1 * h / R
    m1 = m * R / (SP106_MASS_DENOM * h) * np.tanh(x)
    L1 = R / XI_1 / np.tanh(x)
    # bob above the liquid c.g. (negative: below it at these shallow fills). Dodge 2000's spring-mass
    # h_1, equal to the Housner/ACI 350.3 convective height (base pressure included) minus L1.
    h1 = h / 2 - (2 * R / XI_1) * np.tanh(XI_1 * h / (2 * R))
    bob = h / 2 + h1
    h0 = -m1 * h1 / (m - m1)  # m0 h0 + m1 h1 = 0: the model's c.g. is the liquid's (Dodge 2000)
    return SloshParameters(fill_height_m=h, frequency_hz=f1, omega_rad_s=w1, zeta=zeta,
                           zeta_boundary_layer=zbl, zeta_bulk=zbulk, slosh_mass_kg=m1,
                           rigid_liquid_mass_kg=m - m1, pendulum_length_m=L1, bob_height_m=bob,
                           hinge_height_m=bob + L1, rigid_height_m=h / 2 + h0)


def slosh_parameters(liquid: Liquid | float, config: BottleRigConfig | None = None) -> SloshParameters:
    """The equivalent-pendulum parameters of ``liquid`` (a :class:`Liquid` or a viscosity in cSt)."""
    cfg = _as_config(config)
    liq = liquid_from_viscosity(liquid)
    _check_fits([liq], cfg)
    p = _slosh_arrays(np.array(liq.viscosity_cst), np.array(liq.density_kg_m3), cfg)
    return SloshParameters(**{f.name: float(getattr(p, f.name)) for f in dataclasses.fields(p)})


# ----------------------------------------------------------------------------------------------
# Trajectory and integration
# ----------------------------------------------------------------------------------------------


def check_action(frequency_hz, angle_deg) -> tuple[np.ndarray, np.ndarray]:
    """Validate actions against :data:`ACTION_BOX`; returns float arrays.

    Raises:
        OutOfDomainError: not numeric, non-finite, f outside [0.3, 1.1] Hz or |φ| > 25°.
    """
    f = _as_float_array(frequency_hz, "frequency_hz", "Hz")
    a = _as_float_array(angle_deg, "angle_deg", "deg")
    from ..active.box import edge_tolerance

    (flo, fhi), (alo, ahi) = ACTION_BOX
    ftol, atol = edge_tolerance((flo, alo), (fhi, ahi))  # a float32 1.1 Hz is on the edge
    if not (np.all(np.isfinite(f)) and np.all(np.isfinite(a))):
        raise OutOfDomainError("actions must be finite: frequency in [0.3, 1.1] Hz, angle in [-25, 25] deg")
    if np.any((f < flo - ftol) | (f > fhi + ftol)):
        bad = f[(f < flo - ftol) | (f > fhi + ftol)]
        raise OutOfDomainError(f"shaking frequency must lie in [{flo}, {fhi}] Hz, got {bad[:3].tolist()}")
    if np.any((a < alo - atol) | (a > ahi + atol)):
        bad = a[(a < alo - atol) | (a > ahi + atol)]
        raise OutOfDomainError(f"rotation angle must lie in [{alo}, {ahi}] deg, got {bad[:3].tolist()}")
    return np.clip(f, flo, fhi), np.clip(a, alo, ahi)


def _one_action(frequency_hz, angle_deg) -> tuple[np.ndarray, np.ndarray]:
    """One action, checked: 0-d float arrays (ShapeError for arrays: one recording takes one action)."""
    f, a = check_action(frequency_hz, angle_deg)
    if f.ndim or a.ndim:
        raise ShapeError(f"one action is two numbers (frequency_hz, angle_deg), got shapes {f.shape}, {a.shape}; "
                         "record_batch takes arrays")
    return f, a


def density_range_kg_m3(cfg: BottleRigConfig | None = None) -> tuple[float, float]:
    """The densities the rig simulates, ``(lo, hi)`` kg/m³: above ``lo`` the contents fit in the
    bottle (fill below its height); up to ``hi`` they fill at least :data:`MIN_FILL_RADIUS_RATIO`
    × R, the shallowest fill the one-mode linear slosh model is meant for. (209.6, 2794) by default."""
    cfg = _as_config(cfg)
    area = math.pi * cfg.radius_m**2
    return (cfg.liquid_mass_kg / (area * cfg.bottle_height_m),
            cfg.liquid_mass_kg / (area * MIN_FILL_RADIUS_RATIO * cfg.radius_m))


def _liquid_label(liq: Liquid) -> str:
    """``liquid 'name' (ρ kg/m³)`` for messages (the density left out when the name gives it)."""
    return f"liquid {liq.name!r}" + ("" if "kg/m³" in liq.name else f" ({liq.density_kg_m3:g} kg/m³)")


def _check_fits(liquids: Sequence[Liquid], cfg: BottleRigConfig) -> None:
    """OutOfDomainError when a liquid's contents do not fit in the bottle (fill height above its
    height) or fill it too shallowly for the slosh model (below :data:`MIN_FILL_RADIUS_RATIO` × R)."""
    h = fill_height_m(np.array([liq.density_kg_m3 for liq in liquids]), cfg.liquid_mass_kg, cfg.radius_m)
    rho_min, rho_max = density_range_kg_m3(cfg)
    span = f"density in ({rho_min:.4g}, {rho_max:.4g}] kg/m³ with this configuration"
    bad = np.flatnonzero(~(h < cfg.bottle_height_m))
    if bad.size:
        liq = liquids[int(bad[0])]
        raise OutOfDomainError(
            f"{_liquid_label(liq)}: {cfg.liquid_mass_kg * 1e3:g} g fills "
            f"{h[bad[0]] * 1e3:.4g} mm of the {cfg.bottle_height_m * 1e3:g} mm bottle; the contents must fit "
            f"({span})")
    h_min = MIN_FILL_RADIUS_RATIO * cfg.radius_m
    bad = np.flatnonzero(~(h >= h_min * (1 - 1e-12)))
    if bad.size:
        liq = liquids[int(bad[0])]
        raise OutOfDomainError(
            f"{_liquid_label(liq)}: {cfg.liquid_mass_kg * 1e3:g} g fills only {h[bad[0]] * 1e3:.4g} mm of the "
            f"{cfg.radius_m * 1e3:g} mm-radius bottle, shallower than {MIN_FILL_RADIUS_RATIO:g} × radius = "
            f"{h_min * 1e3:.4g} mm, the shallowest fill its one-mode linear slosh model is meant for ({span})")


def _check_grasp(grasp, cfg: BottleRigConfig) -> Grasp:
    """A :class:`Grasp` with the field shapes of ``cfg`` (W = 2 window_half_texels + 1), finite, forces > 0."""
    if not isinstance(grasp, Grasp):
        raise ConfigError(f"grasp must be a Grasp (BottleRig.new_grasp) or None, got {grasp!r}")
    W = 2 * cfg.window_half_texels + 1
    n_w = _DRIFT_PERIODS_S.size
    shapes = {"pad_force_n": (N_PADS,), "patch_centre": (N_PADS, 2), "texel_gain": (N_PADS, W, W),
              "drift_creep": (N_PADS,), "drift_wobble": (N_PADS, n_w), "drift_phase": (N_PADS, n_w)}
    for name, shape in shapes.items():
        v = _as_float_array(getattr(grasp, name), f"grasp.{name}", "array", error=ShapeError)
        if v.shape != shape:
            raise ShapeError(f"grasp.{name} must have shape {shape} for this rig, got {v.shape}")
        if not np.all(np.isfinite(v)):
            raise NonFiniteError(f"grasp.{name} holds NaN/inf values; finite values are required")
    if not np.all(np.asarray(grasp.pad_force_n) > 0):
        raise OutOfDomainError(f"grasp.pad_force_n must be > 0 N on every pad, got {np.asarray(grasp.pad_force_n).tolist()}")
    return grasp


def _check_responsive(counts: np.ndarray, cfg: BottleRigConfig) -> None:
    """ConfigError when a recording has no responsive texel (every reading 0): no signal to featurize."""
    live = counts.reshape(counts.shape[0], -1).any(axis=1)
    if not live.all():
        bad = np.flatnonzero(~live)
        raise ConfigError(
            f"recording(s) {bad[:5].tolist()} have no responsive texel (every reading below threshold_counts="
            f"{cfg.threshold_counts!r}): this rig configuration puts the contacts off the simulated texels or "
            f"below the threshold (tangential_stiffness_n_per_mm={cfg.tangential_stiffness_n_per_mm!r}, "
            f"sensitivity_counts_per_kpa={cfg.sensitivity_counts_per_kpa!r}, contact_radius_mm_per_n13="
            f"{cfg.contact_radius_mm_per_n13!r}); the defaults keep ~23 texels responsive")


def wrist_trajectory(t, frequency_hz, angle_deg, config: BottleRigConfig | None = None):
    """Commanded wrist angle q(t) and its derivatives (rad, rad/s, rad/s²), t from the action's start.

    Args:
        t: times (s), any shape broadcastable with the actions.
        frequency_hz, angle_deg: action(s).

    Returns:
        (q, dq, ddq), broadcast shape.
    """
    cfg = _as_config(config)
    t = np.asarray(t, dtype=float)
    w = 2 * math.pi * np.asarray(frequency_hz, dtype=float)
    phi0 = np.deg2rad(np.asarray(angle_deg, dtype=float))
    A = math.radians(cfg.amplitude_deg)
    if cfg.ramp_s > 0:
        u = np.clip(t / cfg.ramp_s, 0.0, 1.0)
        inside = (t < cfg.ramp_s).astype(float)
        k = math.pi / cfg.ramp_s
        r = 0.5 * (1 - np.cos(math.pi * u))
        dr = inside * 0.5 * k * np.sin(math.pi * u)
        ddr = inside * 0.5 * k * k * np.cos(math.pi * u)
    else:
        r, dr, ddr = np.ones_like(t), np.zeros_like(t), np.zeros_like(t)
    s, c = np.sin(w * t), np.cos(w * t)
    q = phi0 + A * r * s
    dq = A * (dr * s + r * w * c)
    ddq = A * (ddr * s + 2 * dr * w * c - r * w * w * s)
    return q, dq, ddq


def _pendulum_rhs(psi, dpsi, q, dq, ddq, XH, ZH, L, w2, c2):
    cp, sp = np.cos(psi), np.sin(psi)
    jp_t = -ZH * cp + XH * sp  # (J p_H) . t_hat
    p_t = XH * cp + ZH * sp  # p_H . t_hat
    return -ddq * (1.0 + jp_t / L) + dq * dq * p_t / L - w2 * np.sin(q + psi) - c2 * dpsi


def _integrate(frequency_hz, angle_deg, sp: SloshParameters, cfg: BottleRigConfig, psi0=None, dpsi0=None):
    """RK4 over settling + recording.

    Returns:
        (6, N, T): ψ, ψ̇, ψ̈ and the tank rotation ϑ, ϑ̇, ϑ̈ (ϑ = TANK_ANGLE_SIGN q) at the recorded frames.
    """
    f = np.atleast_1d(np.asarray(frequency_hz, float))
    phi = np.atleast_1d(np.asarray(angle_deg, float))
    n_set, n_rec, sub = cfg.n_settle_frames, cfg.n_frames, cfg.substeps
    dt = 1.0 / (cfg.frame_rate_hz * sub)
    XH = cfg.axis_offset_m
    ZH = np.atleast_1d(sp.hinge_height_m) - cfg.axis_height_m
    L = np.atleast_1d(sp.pendulum_length_m)
    w2 = cfg.gravity_m_s2 / L
    c2 = 2.0 * np.atleast_1d(sp.zeta) * np.atleast_1d(sp.omega_rad_s)
    psi = -TANK_ANGLE_SIGN * np.deg2rad(phi) if psi0 is None else np.array(psi0, float)  # level: hangs vertical
    dpsi = np.zeros_like(psi) if dpsi0 is None else np.array(dpsi0, float)
    N = psi.shape[0]
    out = np.empty((6, N, n_rec))
    sgn = TANK_ANGLE_SIGN

    def traj(t):  # tank rotation and its derivatives at times t (s), (..., 1) against the N actions
        q, dq, ddq = wrist_trajectory(t, f, phi, cfg)
        return sgn * q, sgn * dq, sgn * ddq

    args = (XH, ZH, L, w2, c2)
    t = 0.0
    qa = tuple(v[0] for v in traj(np.zeros((1, 1))))
    times = np.empty((2 * sub, 1))
    for frame in range(n_set + n_rec):
        if frame >= n_set:
            j = frame - n_set
            acc = _pendulum_rhs(psi, dpsi, *qa, *args)
            out[0, :, j], out[1, :, j], out[2, :, j] = psi, dpsi, acc
            out[3, :, j], out[4, :, j], out[5, :, j] = qa
        # the frame's midpoint and end times, accumulated as the steps below advance, in one
        # trajectory call (one per step pair cost half of a recording's simulation time)
        tt = t
        for k in range(sub):
            times[2 * k, 0] = tt + 0.5 * dt
            times[2 * k + 1, 0] = tt + dt
            tt += dt
        Q = traj(times)
        for k in range(sub):
            qm = (Q[0][2 * k], Q[1][2 * k], Q[2][2 * k])
            qb = (Q[0][2 * k + 1], Q[1][2 * k + 1], Q[2][2 * k + 1])
            k1p, k1v = dpsi, _pendulum_rhs(psi, dpsi, *qa, *args)
            p2, v2 = psi + 0.5 * dt * k1p, dpsi + 0.5 * dt * k1v
            k2p, k2v = v2, _pendulum_rhs(p2, v2, *qm, *args)
            p3, v3 = psi + 0.5 * dt * k2p, dpsi + 0.5 * dt * k2v
            k3p, k3v = v3, _pendulum_rhs(p3, v3, *qm, *args)
            p4, v4 = psi + dt * k3p, dpsi + dt * k3v
            k4p, k4v = v4, _pendulum_rhs(p4, v4, *qb, *args)
            psi = psi + dt / 6.0 * (k1p + 2 * k2p + 2 * k3p + k4p)
            dpsi = dpsi + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
            t += dt
            qa = qb
    return out


def integrate_slosh(liquid: Liquid | float, frequency_hz: float, angle_deg: float,
                    config: BottleRigConfig | None = None, initial: tuple[float, float] | None = None):
    """Integrate the slosh pendulum of one action (no sensor); for checks and plots.

    Args:
        liquid: a :class:`Liquid` or a viscosity (cSt).
        frequency_hz, angle_deg: the action.
        config: rig configuration (its ``amplitude_deg`` may be 0 for free motion).
        initial: (ψ0 rad, ψ̇0 rad/s) at t = 0; default: the liquid level in the tilted posture.

    Returns:
        (times (T,), ψ (T,), tank rotation ϑ (T,)) at the recorded frames (3 s .. 8 s).
    """
    cfg = _as_config(config)
    liq = liquid_from_viscosity(liquid)
    _check_fits([liq], cfg)
    f, phi = _one_action(frequency_hz, angle_deg)
    sp = _slosh_arrays(np.array([liq.viscosity_cst]), np.array([liq.density_kg_m3]), cfg)
    psi0 = dpsi0 = None
    if initial is not None:
        ini = _as_float_array(initial, "initial", "ψ0 rad, ψ̇0 rad/s", error=ShapeError)
        if ini.shape != (2,):
            raise ShapeError(f"initial must be (ψ0 rad, ψ̇0 rad/s), two numbers, got shape {ini.shape}")
        if not np.all(np.isfinite(ini)):
            raise NonFiniteError(f"initial must be finite (ψ0 rad, ψ̇0 rad/s), got {ini.tolist()}")
        psi0, dpsi0 = ini[:1].copy(), ini[1:].copy()
    sim = _integrate(f[None], phi[None], sp, cfg, psi0=psi0, dpsi0=dpsi0)
    times = (cfg.n_settle_frames + np.arange(cfg.n_frames)) / cfg.frame_rate_hz
    return times, sim[0, 0], sim[3, 0]


def _wrench(sim: np.ndarray, sp: SloshParameters, cfg: BottleRigConfig) -> np.ndarray:
    """Hand wrench on bottle + contents (tank frame): (F_x', F_z', M) with shape (3, N, T)."""
    psi, dpsi, ddpsi, q, dq, ddq = sim
    g = cfg.gravity_m_s2
    col = lambda v: np.atleast_1d(np.asarray(v, float))[:, None]  # noqa: E731
    m1, m0 = col(sp.slosh_mass_kg), col(sp.rigid_liquid_mass_kg)
    L = col(sp.pendulum_length_m)
    zb = -cfg.axis_height_m  # bottom of the bottle (tank frame; origin on the wrist axis)
    XH, ZH = cfg.axis_offset_m, zb + col(sp.hinge_height_m)
    # rigid part: bottle (thin-walled tube, c.g. at mid-height) + m0 at h/2 + h0 (the model's c.g. is the
    # liquid's). m0's own inertia is the frozen liquid's share, m0 (3R² + h²)/12 (assumed: Dodge's
    # I0 = I_F - m0 h0² - m1 h1² is not used). Ir is about the rigid part's c.g. (xc, zc): each piece's
    # own inertia plus its parallel-axis term.
    mb = cfg.bottle_mass_kg
    zc_b = zb + cfg.bottle_height_m / 2
    zc_0 = zb + col(sp.rigid_height_m)
    mr = mb + m0
    zc = (mb * zc_b + m0 * zc_0) / mr
    xc = cfg.axis_offset_m
    R = cfg.radius_m
    Ir = (mb * (R**2 / 2 + cfg.bottle_height_m**2 / 12) + m0 * (3 * R**2 + col(sp.fill_height_m) ** 2) / 12
          + mb * (zc_b - zc) ** 2 + m0 * (zc_0 - zc) ** 2)
    gx, gz = -g * np.sin(q), -g * np.cos(q)
    # rigid acceleration in the tank frame: ddq J p - dq^2 p
    arx = ddq * (-zc) - dq * dq * xc
    arz = ddq * xc - dq * dq * zc
    frx, frz = mr * (arx - gx), mr * (arz - gz)
    cp, sp_ = np.cos(psi), np.sin(psi)
    ex, ez = sp_, -cp  # rod direction
    tx, tz = cp, sp_  # tangent
    px, pz = XH + L * ex, ZH + L * ez  # bob position
    abx = L * ddpsi * tx - L * dpsi**2 * ex + 2 * dq * L * dpsi * (-tz) + ddq * (-pz) - dq * dq * px
    abz = L * ddpsi * tz - L * dpsi**2 * ez + 2 * dq * L * dpsi * tx + ddq * px - dq * dq * pz
    fbx, fbz = m1 * (abx - gx), m1 * (abz - gz)
    Fx, Fz = frx + fbx, frz + fbz
    gxg, gzg = cfg.axis_offset_m, zb + cfg.grip_height_m  # grip centre G on the bottle axis
    # the bob's force acts at the bob, not the hinge: the damping torque between pendulum and tank,
    # (p - p_H) x m1 (a_bob - g'), is part of what the hand supplies (whole-system Newton-Euler)
    M = ((xc - gxg) * frz - (zc - gzg) * frx) + Ir * ddq + ((px - gxg) * fbz - (pz - gzg) * fbx)
    return np.stack([Fx, Fz, M])


# ----------------------------------------------------------------------------------------------
# Grasp and tactile readings
# ----------------------------------------------------------------------------------------------

_DRIFT_PERIODS_S = np.array([37.0, 61.0, 97.0])  # slow wobble periods (assumed)


@dataclass(frozen=True)
class Grasp:
    """One grasp of the bottle: drawn once, used by every recording until the bottle is re-gripped.

    Attributes:
        pad_force_n: (6,) static normal force per pad (N), order :data:`PAD_NAMES`.
        patch_centre: (6, 2) contact centre per pad in texel units (row, col), fractional.
        texel_gain: (6, W, W) gain of the simulated texels around each centre (W = 2 w + 1).
        drift_creep: (6,) creep amplitude per pad (fractional gain change as t → ∞).
        drift_wobble: (6, 3) amplitudes of the slow sinusoids; drift_phase: (6, 3) their phases.
    """

    pad_force_n: np.ndarray
    patch_centre: np.ndarray
    texel_gain: np.ndarray
    drift_creep: np.ndarray
    drift_wobble: np.ndarray
    drift_phase: np.ndarray

    @staticmethod
    def draw(rng: np.random.Generator | int, config: BottleRigConfig | None = None) -> Grasp:
        """Draw a grasp with the generator ``rng`` (or an int seed)."""
        cfg = _as_config(config)
        rng = _as_rng(rng)
        flo, fhi = cfg.finger_force_n
        f1, f2 = rng.uniform(flo, fhi, size=2)
        thumb = f1 + f2  # force-controlled grasp: the thumb balances the two fingers
        slo, shi = cfg.pad_share
        shares = rng.uniform(slo, shi, size=3)
        force = np.array([f1 * shares[0], f1 * (1 - shares[0]), f2 * shares[1], f2 * (1 - shares[1]),
                          thumb * shares[2], thumb * (1 - shares[2])])
        centre = np.empty((N_PADS, 2))
        for k, (nr, nc) in enumerate(PAD_SHAPES):
            centre[k] = ((nr - 1) / 2, (nc - 1) / 2) + rng.uniform(-1, 1, size=2) * cfg.patch_jitter_texels
        W = 2 * cfg.window_half_texels + 1
        gain = rng.uniform(1 - cfg.gain_spread, 1 + cfg.gain_spread, size=(N_PADS, W, W))
        clo, chi = cfg.drift_creep
        creep = rng.uniform(clo, chi, size=N_PADS)
        wob = rng.normal(0.0, cfg.drift_wobble, size=(N_PADS, _DRIFT_PERIODS_S.size))
        phase = rng.uniform(0, 2 * math.pi, size=(N_PADS, _DRIFT_PERIODS_S.size))
        return Grasp(force, centre, gain, creep, wob, phase)


def _stack_grasps(grasps: Sequence[Grasp]) -> dict[str, np.ndarray]:
    return {f.name: np.stack([getattr(g, f.name) for g in grasps]) for f in dataclasses.fields(Grasp)}


def _texel_layout(centre: np.ndarray, cfg: BottleRigConfig):
    """Candidate texels around each contact centre.

    Args:
        centre: (G, 6, 2) contact centres (row, col).

    Returns:
        index (G, 6, W, W) int flat texel index (-1 outside the pad), dy, dz (G, 6, W, W) offsets (mm)
        of the texel centres from the contact centre (dy along the rows, dz along the columns = z').
    """
    w = cfg.window_half_texels
    off = np.arange(-w, w + 1)
    base = np.rint(centre).astype(int)  # (G, 6, 2)
    rows = base[..., 0, None, None] + off[:, None]  # (G, 6, W, 1)
    cols = base[..., 1, None, None] + off[None, :]  # (G, 6, 1, W)
    rows, cols = np.broadcast_arrays(rows, cols)
    nr = np.array([s[0] for s in PAD_SHAPES])[None, :, None, None]
    nc = np.array([s[1] for s in PAD_SHAPES])[None, :, None, None]
    offs = np.array(PAD_OFFSETS)[None, :, None, None]
    valid = (rows >= 0) & (rows < nr) & (cols >= 0) & (cols < nc)
    index = np.where(valid, offs + rows * nc + cols, -1)
    dy = (rows - centre[..., 0, None, None]) * cfg.texel_pitch_mm
    dz = (cols - centre[..., 1, None, None]) * cfg.texel_pitch_mm
    return index, dy, dz


def _pad_loads(wrench: np.ndarray, pad_force0: np.ndarray, cfg: BottleRigConfig):
    """Pad normal forces (N, T, 6) and contact shifts along z' (mm) from the hand wrench (3, N, T)."""
    Fx, Fz, M = wrench
    n0 = pad_force0[:, None, :]  # (N, 1, 6)
    fingers = n0[..., :4]
    thumb = n0[..., 4:]
    # lateral: the finger side (at -x') pushes +x' -> +Fx/2 there, -Fx/2 on the thumb side
    d_f = fingers / fingers.sum(-1, keepdims=True) * (0.5 * Fx)[..., None]
    d_t = -thumb / thumb.sum(-1, keepdims=True) * (0.5 * Fx)[..., None]
    # moment: carried by the two fingers at z_G +- d: lower finger +M/2d, upper -M/2d
    pair = M / (2 * cfg.finger_half_spacing_m)
    f1 = n0[..., 0:2] / n0[..., 0:2].sum(-1, keepdims=True) * (-pair)[..., None]
    f2 = n0[..., 2:4] / n0[..., 2:4].sum(-1, keepdims=True) * (pair)[..., None]
    dN = np.concatenate([d_f[..., :2] + f1, d_f[..., 2:] + f2, d_t], axis=-1)
    N = np.maximum(n0 + dN, 0.05)  # contacts never fully open in the simulated range
    shear = Fz[..., None] * N / N.sum(-1, keepdims=True)
    shift = -shear / cfg.tangential_stiffness_n_per_mm  # weight drags the pad surface down (-z')
    return N, shift


def _drift(t_abs: np.ndarray, g: dict[str, np.ndarray], cfg: BottleRigConfig) -> np.ndarray:
    """Per-pad multiplicative drift at absolute times since the grasp: (N, T, 6)."""
    tt = t_abs[..., None]  # (N, T, 1)
    creep = g["drift_creep"][:, None, :] * (1 - np.exp(-tt / cfg.drift_tau_s))
    ph = 2 * math.pi * tt[..., None] / _DRIFT_PERIODS_S + g["drift_phase"][:, None, :, :]
    wob = (g["drift_wobble"][:, None, :, :] * (np.sin(ph) - np.sin(g["drift_phase"][:, None, :, :]))).sum(-1)
    return 1.0 + creep + wob


def _readings(N, shift, t_abs, g: dict[str, np.ndarray], dy, dz, cfg: BottleRigConfig, rng, noise=None):
    """Texel counts of the candidate texels.

    Args:
        N, shift: (n, T, 6) pad normal forces (N) and contact shifts (mm).
        t_abs: (n, T) time since the grasp (drift clock).
        g: stacked grasp arrays for these n recordings.
        dy, dz: (n, 6, W, W) texel offsets from the contact centres (mm).
        rng: draws the sensor noise, (n, T, 6, W, W) float32 standard normals, unless ``noise``
            gives them.

    Returns:
        (n, T, 6, W, W) float32 integer-valued counts in 0..4095 (0 below the threshold).
    """
    f32 = np.float32
    a = cfg.contact_radius_mm_per_n13 * np.cbrt(N)  # Hertz radius (mm)
    s2 = (0.5 * a) ** 2  # Gaussian footprint variance (mm^2)
    peak = N / (2 * math.pi * s2) * 1e3  # N/mm^2 = MPa -> kPa, footprint centre
    peak *= cfg.sensitivity_counts_per_kpa * _drift(t_abs, g, cfg)  # counts at the centre (n, T, 6)
    arg = dz.astype(f32)[:, None] - shift.astype(f32)[..., None, None]  # (n, T, 6, W, W)
    np.square(arg, out=arg)
    arg += np.square(dy.astype(f32))[:, None]
    arg *= (-0.5 / s2).astype(f32)[..., None, None]
    np.exp(arg, out=arg)
    arg *= peak.astype(f32)[..., None, None]
    arg *= g["texel_gain"].astype(f32)[:, None]
    if cfg.noise_counts > 0:
        arg += f32(cfg.noise_counts) * (rng.standard_normal(size=arg.shape, dtype=f32) if noise is None else noise)
    np.rint(arg, out=arg)
    arg *= arg >= cfg.threshold_counts
    np.minimum(arg, f32(ADC_MAX), out=arg)
    return arg


# ----------------------------------------------------------------------------------------------
# Recordings and the rig
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RecordingTruth:
    """Ground truth of a recording; estimators never see it.

    Attributes:
        liquid: the liquid; theta: log10 cSt.
        slosh: equivalent-pendulum parameters.
        slosh_angle_rad: (T,) pendulum angle relative to the tank, ψ.
        wrench: (T, 3) hand wrench on the bottle (F_x' N, F_z' N, M N·m).
        pad_force_n: (T, 6) pad normal forces.
        grasp: the grasp used.
    """

    liquid: Liquid
    theta: float
    slosh: SloshParameters
    slosh_angle_rad: np.ndarray
    wrench: np.ndarray
    pad_force_n: np.ndarray
    grasp: Grasp


@dataclass(frozen=True)
class Recording:
    """One 5 s tactile recording after 3 s of settling.

    Attributes:
        texels: (T, 486) uint16 counts in 0..4095.
        times: (T,) s since the start of this action (3.0 .. 8.0 - 1/30).
        commanded_angle_deg: (T,) wrist joint angle q(t) in degrees (for plotting).
        frequency_hz, angle_deg: the action.
        frame_rate_hz: 30.
        truth: ground truth, kept apart.
    """

    texels: np.ndarray
    times: np.ndarray
    commanded_angle_deg: np.ndarray
    frequency_hz: float
    angle_deg: float
    frame_rate_hz: float
    truth: RecordingTruth = field(repr=False)


@dataclass(frozen=True)
class _Batch:
    counts: np.ndarray  # (N, T, 6, W, W)
    index: np.ndarray  # (N, 6, W, W)
    wrench: np.ndarray  # (3, N, T)
    pad_force: np.ndarray  # (N, T, 6)
    sim: np.ndarray  # (6, N, T)
    slosh: SloshParameters
    sim_f: np.ndarray  # (N,) the actions
    sim_phi: np.ndarray


class BottleRig:
    """The shaking-bottle rig. Stateless apart from its configuration; randomness is passed in.

    Example:
        >>> rig = BottleRig()
        >>> rng = np.random.default_rng(0)
        >>> grasp = rig.new_grasp(rng)
        >>> rec = rig.record(WATER, 0.5, 0.0, rng, grasp=grasp)
        >>> rec.texels.shape
        (150, 486)
    """

    def __init__(self, config: BottleRigConfig | None = None) -> None:
        self.config = _as_config(config)

    # -- helpers ------------------------------------------------------------------------------
    def new_grasp(self, rng: np.random.Generator | int) -> Grasp:
        """Draw a new grasp (see :meth:`Grasp.draw`)."""
        return Grasp.draw(rng, self.config)

    def frame_times(self) -> np.ndarray:
        """(T,) recording frame times since the start of an action (s)."""
        cfg = self.config
        return (cfg.n_settle_frames + np.arange(cfg.n_frames)) / cfg.frame_rate_hz

    def _simulate(self, liquids: list[Liquid], f, phi, grasps: dict[str, np.ndarray], gidx, start_times,
                  rng: np.random.Generator, chunk: int = 256, sequential_draws: bool = False) -> _Batch:
        """Physics for all recordings at once, then the texel readings in chunks of ``chunk``.

        With ``sequential_draws`` the random numbers are drawn as ``n`` one-recording calls draw
        them (each recording's initial slosh, then its sensor noise), so the batch is bitwise the
        same as those calls (the integration and the readings are elementwise over recordings).
        """
        cfg = self.config
        visc = np.array([liq.viscosity_cst for liq in liquids])
        dens = np.array([liq.density_kg_m3 for liq in liquids])
        sp = _slosh_arrays(visc, dens, cfg)
        n = len(liquids)
        W = 2 * cfg.window_half_texels + 1
        noise = None
        if sequential_draws:
            kick = np.empty((2, n))
            one = (1, cfg.n_frames, N_PADS, W, W)
            if cfg.noise_counts > 0:
                noise = np.empty((n, *one[1:]), dtype=np.float32)
            for i in range(n):
                kick[:, i:i + 1] = rng.normal(0.0, cfg.residual_slosh_rad, size=(2, 1))
                if noise is not None:
                    noise[i:i + 1] = rng.standard_normal(size=one, dtype=np.float32)
        else:
            kick = rng.normal(0.0, cfg.residual_slosh_rad, size=(2, n))
        psi0 = -TANK_ANGLE_SIGN * np.deg2rad(np.asarray(phi, float)) + kick[0]
        sim = _integrate(f, phi, sp, cfg, psi0=psi0, dpsi0=kick[1] * sp.omega_rad_s)
        wrench = _wrench(sim, sp, cfg)
        N, shift = _pad_loads(wrench, grasps["pad_force_n"][gidx], cfg)
        index, dy, dz = _texel_layout(grasps["patch_centre"], cfg)  # per grasp
        t_abs = np.asarray(start_times, float)[:, None] + self.frame_times()[None, :]
        counts = np.empty((n, cfg.n_frames, N_PADS, W, W), dtype=np.float32)
        for lo in range(0, n, chunk):
            hi = min(n, lo + chunk)
            sel = gidx[lo:hi]
            g = {k: v[sel] for k, v in grasps.items()}
            counts[lo:hi] = _readings(N[lo:hi], shift[lo:hi], t_abs[lo:hi], g, dy[sel], dz[sel], cfg, rng,
                                      None if noise is None else noise[lo:hi])
        index = index[gidx]
        counts *= (index >= 0)[:, None]
        return _Batch(counts, index, wrench, N, sim, sp, np.atleast_1d(np.asarray(f, float)),
                      np.atleast_1d(np.asarray(phi, float)))

    @staticmethod
    def _scatter(counts: np.ndarray, index: np.ndarray) -> np.ndarray:
        n, T = counts.shape[:2]
        out = np.zeros((n, T, N_TEXELS), dtype=np.uint16)
        flat_idx = index.reshape(n, -1)
        flat_c = counts.reshape(n, T, -1)
        for i in range(n):
            ok = flat_idx[i] >= 0
            out[i][:, flat_idx[i][ok]] = flat_c[i][:, ok]
        return out

    # -- public API ----------------------------------------------------------------------------
    def record(self, liquid: Liquid | float, frequency_hz: float, angle_deg: float,
               rng: np.random.Generator | int, grasp: Grasp | None = None,
               start_time_s: float = 0.0) -> Recording:
        """One recording: 3 s settling, then 5 s of tactile frames.

        Args:
            liquid: a :class:`Liquid` or a viscosity in cSt (:func:`liquid_from_viscosity`).
            frequency_hz: shaking frequency f in [0.3, 1.1].
            angle_deg: rotation angle φ in [-25, 25].
            rng: generator (or non-negative int seed) for the sensor noise (and the grasp when
                ``grasp`` is None).
            grasp: the current grasp; None draws a new one from ``rng``.
            start_time_s: time since the grasp was taken at the start of this action (drift clock);
                a run of steps on one grasp passes ``k * config.step_duration_s``.

        Raises:
            OutOfDomainError: bad viscosity or action, or contents that do not fit in the bottle.
            ShapeError: an array where one action (two numbers) is expected; a malformed grasp.
            ConfigError: a bad ``rng`` or ``grasp``; a configuration leaving no responsive texel.
        """
        liq = liquid_from_viscosity(liquid)
        _check_fits([liq], self.config)
        f, phi = _one_action(frequency_hz, angle_deg)
        start_time_s = _as_scalar(start_time_s, "start_time_s", "s")
        if not math.isfinite(start_time_s) or start_time_s < 0:
            raise OutOfDomainError(f"start_time_s must be finite and >= 0, got {start_time_s}")
        rng = _as_rng(rng)
        if grasp is None:
            grasp = self.new_grasp(rng)
        g = _stack_grasps([_check_grasp(grasp, self.config)])
        b = self._simulate([liq], f[None], phi[None], g, np.zeros(1, dtype=int), [start_time_s], rng)
        _check_responsive(b.counts, self.config)
        return self._recording(b, 0, liq, grasp, self._scatter(b.counts, b.index)[0])

    def _recording(self, b: _Batch, i: int, liq: Liquid, grasp: Grasp, texels: np.ndarray) -> Recording:
        """The :class:`Recording` of recording ``i`` of a simulated batch."""
        q = TANK_ANGLE_SIGN * b.sim[3, i]  # joint angle from the tank rotation
        sp1 = SloshParameters(**{k.name: float(np.atleast_1d(getattr(b.slosh, k.name))[i])
                                 for k in dataclasses.fields(SloshParameters)})
        truth = RecordingTruth(liquid=liq, theta=liq.theta, slosh=sp1, slosh_angle_rad=b.sim[0, i].copy(),
                               wrench=b.wrench[:, i].T.copy(), pad_force_n=b.pad_force[i].copy(), grasp=grasp)
        return Recording(texels=texels, times=self.frame_times(), commanded_angle_deg=np.rad2deg(q),
                         frequency_hz=float(b.sim_f[i]), angle_deg=float(b.sim_phi[i]),
                         frame_rate_hz=self.config.frame_rate_hz, truth=truth)

    def record_sequence(self, liquid: Liquid | float, frequencies_hz, angles_deg, rng: np.random.Generator | int,
                        grasp: Grasp, start_times_s) -> list[Recording]:
        """Recordings of known actions in a row on one grasp, simulated together.

        The same recordings, bitwise, as :meth:`record` called for each action in turn with the
        same generator, grasp and start times (the random numbers are drawn in that order), for a
        fraction of the time: the integration runs once for all of them.

        Args:
            liquid: a :class:`Liquid` or a viscosity in cSt. frequencies_hz, angles_deg: (S,) actions.
            rng: generator (or non-negative int seed) for the sensor noise. grasp: the grasp.
            start_times_s: (S,) drift clock of each action (finite, >= 0).

        Raises:
            as :meth:`record`; ShapeError when the arrays are not all (S,), S >= 1.
        """
        liq = liquid_from_viscosity(liquid)
        _check_fits([liq], self.config)
        f = np.atleast_1d(_as_float_array(frequencies_hz, "frequencies_hz", "Hz"))
        phi = np.atleast_1d(_as_float_array(angles_deg, "angles_deg", "deg"))
        starts = np.atleast_1d(_as_float_array(start_times_s, "start_times_s", "s", error=ShapeError))
        n = f.shape[0]
        if f.ndim != 1 or n == 0 or phi.shape != (n,) or starts.shape != (n,):
            raise ShapeError(f"frequencies_hz, angles_deg and start_times_s must all be (S,) with S >= 1, got "
                             f"{f.shape}, {phi.shape}, {starts.shape}")
        f, phi = check_action(f, phi)  # clamped onto the box within its edge tolerance, as record() does
        if not np.all(np.isfinite(starts)) or np.any(starts < 0):
            raise OutOfDomainError(f"start_times_s must be finite and >= 0, got {starts.tolist()}")
        rng = _as_rng(rng)
        g = _stack_grasps([_check_grasp(grasp, self.config)])
        b = self._simulate([liq] * n, f, phi, g, np.zeros(n, dtype=int), starts, rng, sequential_draws=True)
        _check_responsive(b.counts, self.config)
        texels = self._scatter(b.counts, b.index)
        return [self._recording(b, i, liq, grasp, texels[i]) for i in range(n)]

    def simulate_compact(self, liquids, frequencies_hz, angles_deg, seed: np.random.Generator | int, *,
                         recordings_per_grasp: int = 1, grasp: Grasp | None = None,
                         start_times_s=None):
        """Like :meth:`record_batch` but returns only the simulated texels (the rest read 0).

        Returns:
            counts (N, T, K) float32 integer-valued counts of the K = 6 W² candidate texels,
            index (N, K) their flat texel index (-1: outside the pad, counts 0 there).
            Scattering ``counts`` into zeros at ``index`` gives :meth:`record_batch`'s array; the
            features of :mod:`bayesense.features.tactile` are the same on either (all-zero texels
            do not change the principal component).
        """
        liqs, f, phi, grasp_list, gidx, starts, rng = self._prepare(
            liquids, frequencies_hz, angles_deg, seed, recordings_per_grasp, grasp, start_times_s)
        b = self._simulate(liqs, f, phi, _stack_grasps(grasp_list), gidx, starts, rng)
        _check_responsive(b.counts, self.config)
        n, T = b.counts.shape[:2]
        return b.counts.reshape(n, T, -1), b.index.reshape(n, -1)

    def _prepare(self, liquids, frequencies_hz, angles_deg, seed, recordings_per_grasp, grasp, start_times_s):
        liqs = _as_liquids(liquids)
        f = np.atleast_1d(_as_float_array(frequencies_hz, "frequencies_hz", "Hz"))
        phi = np.atleast_1d(_as_float_array(angles_deg, "angles_deg", "deg"))
        n = len(liqs)
        if f.ndim != 1 or phi.ndim != 1 or f.shape[0] != n or phi.shape[0] != n:
            raise ShapeError(f"liquids, frequencies_hz and angles_deg must all be (N,), got {n}, {f.shape}, "
                             f"{phi.shape}")
        if n == 0:
            raise ShapeError("record_batch needs at least one recording (N >= 1)")
        check_action(f, phi)
        _check_fits(liqs, self.config)
        if not (is_int(recordings_per_grasp) and recordings_per_grasp >= 1):
            raise ConfigError(f"recordings_per_grasp must be an int >= 1, got {recordings_per_grasp!r}")
        rng = _as_rng(seed, "seed")
        if grasp is not None:
            grasp_list = [_check_grasp(grasp, self.config)]
            gidx = np.zeros(n, dtype=int)
            default_starts = np.arange(n) * self.config.step_duration_s
        else:
            n_g = -(-n // recordings_per_grasp)
            grasp_list = [self.new_grasp(rng) for _ in range(n_g)]
            gidx = np.arange(n) // recordings_per_grasp
            default_starts = (np.arange(n) % recordings_per_grasp) * self.config.step_duration_s
        if start_times_s is None:
            starts = default_starts
        else:
            starts = _as_float_array(start_times_s, "start_times_s", "s", error=ShapeError)
            if starts.shape != (n,):
                raise ShapeError(f"start_times_s must be (N,) = ({n},), got {starts.shape}")
            if not np.all(np.isfinite(starts)) or np.any(starts < 0):
                raise NonFiniteError("start_times_s must be finite and >= 0")
        return liqs, f, phi, grasp_list, gidx, starts, rng

    def record_batch(self, liquids, frequencies_hz, angles_deg, seed: np.random.Generator | int, *,
                     recordings_per_grasp: int = 1, grasp: Grasp | None = None,
                     start_times_s=None) -> np.ndarray:
        """Many recordings at once, vectorized.

        Args:
            liquids: (N,) viscosities in cSt (array) or a sequence of :class:`Liquid` / cSt values
                (one :class:`Liquid` or viscosity for N = 1).
            frequencies_hz: (N,) shaking frequencies.
            angles_deg: (N,) rotation angles.
            seed: generator or non-negative int seed (grasps and noise).
            recordings_per_grasp: consecutive recordings sharing one grasp (drift continues over
                them, start times ``k * step_duration_s``); default 1 (a new grasp each).
            grasp: one fixed grasp for all recordings (drift clock advancing each recording).
            start_times_s: (N,) drift clock per recording, overriding the defaults.

        Returns:
            (N, T, 486) uint16 counts (T = 150). Memory: 146 kB per recording.
        """
        counts, index = self.simulate_compact(liquids, frequencies_hz, angles_deg, seed,
                                              recordings_per_grasp=recordings_per_grasp, grasp=grasp,
                                              start_times_s=start_times_s)
        return self._scatter(counts.astype(np.uint16), index)


class BottleSession:
    """A run on one grasped bottle: a thin stateful shell over :meth:`BottleRig.record`.

    Holds the liquid, the grasp and the drift clock (advanced by ``config.step_duration_s`` per
    action). ``shake(f, phi)`` returns the next :class:`Recording`.
    """

    def __init__(self, rig: BottleRig, liquid: Liquid | float, rng: np.random.Generator | int) -> None:
        if not isinstance(rig, BottleRig):
            raise ConfigError(f"rig must be a BottleRig, got {rig!r}")
        self.rig = rig
        self.liquid = liquid_from_viscosity(liquid)
        self.rng = _as_rng(rng)
        self.grasp = rig.new_grasp(self.rng)
        self.clock_s = 0.0

    def shake(self, frequency_hz: float, angle_deg: float) -> Recording:
        rec = self.rig.record(self.liquid, frequency_hz, angle_deg, self.rng, grasp=self.grasp,
                              start_time_s=self.clock_s)
        self.clock_s += self.rig.config.step_duration_s
        return rec

    def shake_many(self, frequencies_hz, angles_deg) -> list[Recording]:
        """The next S actions known in advance: the recordings, bitwise, that S calls of
        :meth:`shake` give, simulated together (:meth:`BottleRig.record_sequence`)."""
        f = np.atleast_1d(_as_float_array(frequencies_hz, "frequencies_hz", "Hz"))
        if f.ndim != 1:
            raise ShapeError(f"frequencies_hz must be (S,), got shape {f.shape}")
        starts, clock = [], self.clock_s
        for _ in range(f.shape[0]):  # the drift clock as shake() advances it, one addition per action
            starts.append(clock)
            clock += self.rig.config.step_duration_s
        recs = self.rig.record_sequence(self.liquid, f, angles_deg, self.rng, self.grasp, starts)
        self.clock_s = clock
        return recs
