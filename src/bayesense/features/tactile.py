r"""Tactile preprocessing of paper 000 §IV-A: texel time series → 11-D normalized power spectrum.

Pipeline, per recording ``X`` of shape (T, D) (T frames at ``frame_rate`` Hz, D texels):

1. **Per-step renormalization against drift.** Each texel's own least-squares line (mean and
   linear trend over the 5 s) is removed, so a slow baseline/gain drift of the pads leaves no
   trend for the principal component to pick up.
2. **First principal component.** ``v`` = leading eigenvector of ``XᵀX`` (texels whose readings
   never vary add nothing to ``XᵀX`` and are skipped, which makes 486 texels cheap); the projected
   series ``s = X v``. Sign fixed deterministically: the loading vector has a non-negative sum
   (ties: its largest-magnitude entry is positive). Spectra do not depend on the sign, plots do.
3. **Power spectrum at 11 frequencies.** A Hann window (the 5 s window holds a non-integer number
   of drive periods and the 1f line, up to 1.1 Hz, is the strongest; the Hann window keeps its
   leakage out of the 1.35 Hz bin and makes each bin a smooth function of the drive frequency,
   which the GP sensor model needs), then the discrete-time Fourier transform evaluated exactly at
   :data:`FEATURE_FREQS_HZ` = 1.35, 1.50, ..., 2.85 Hz (11 values, spacing 0.15 Hz):
   :math:`P_k = |\sum_n w_n s_n e^{-2\pi i f_k n / f_s}|^2`. For the rig's 150 frames at 30 fps
   this is *exactly* bins 9..19 of a 200-point FFT of the recording zero-padded from 150 to 200
   frames (bin spacing 30/200 = 0.15 Hz; bin 9 = 1.35 Hz, bin 19 = 2.85 Hz; 2.9 Hz would be bin
   19.33, so the band [1.35, 2.9] Hz holds exactly these 11 bins). Evaluating the 11 frequencies
   directly gives the same numbers for any frame rate and length (no FFT size to round).
4. **Normalization over the band.** ``y = P / ΣP`` (sums to 1), removing grip strength and
   contact location effects as in the paper.

**Reference normalization (run level).** The paper records f = 0.5 Hz, φ = 0 at step 1 "since the
sensor values had to be normalized to account for slight variations in grip force and grip
location", and "re-normalized [the time series] at each time step in order to combat drifting".
What we do: every step is renormalized on its own — per-texel detrending (drift), its own first
principal component (grip location), normalization over the band (grip strength) — so the
feature of a step never depends on earlier steps and a training recording is processed exactly as
a run's step. :class:`RunNormalizer` keeps the step-1 reference's loading vector and first-PC
scale and uses them only to express each step's PC series in reference units with the sign
aligned to the reference (the "tactile signal" of paper Fig. 3, comparable across steps).
We also tried dividing each texel by its detrended s.d. in the reference before the PCA (which
cancels the ±15 % per-texel gain spread): on the simulated rig it lost information — the mean over
a 9×7 action grid of the between-liquid Fisher information per step (24 grasps per liquid, pooled
noise) fell from 0.56 to 0.10 (water–oil) and from 0.64 to 0.42 (oil–glycerine) — because it
inflates texels that carry mostly noise; so the features do not use it.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from bayesense.checks import is_finite_real, is_real, to_numpy
from bayesense.errors import ConfigError, InsufficientDataError, LayoutWarning, NonFiniteError, ShapeError

__all__ = [
    "BAND_HZ",
    "FEATURE_FREQS_HZ",
    "MIN_DURATION_S",
    "N_FEATURES",
    "RunNormalizer",
    "FEATURE_LOG_FLOOR",
    "band_power",
    "detrend",
    "features_from_texels",
    "pc_series",
    "principal_component",
    "stabilize_features",
]

N_FEATURES = 11
BAND_HZ = (1.35, 2.9)
FEATURE_BIN_HZ = 0.15  # 30 fps / 200-point (zero-padded) FFT
FEATURE_FREQS_HZ = BAND_HZ[0] + FEATURE_BIN_HZ * np.arange(N_FEATURES)  # 1.35, 1.50, ..., 2.85 Hz
FEATURE_FREQS_HZ.setflags(write=False)
MIN_DURATION_S = 2.0  # the band spans 1.55 Hz; below 2 s the spectral resolution (0.5 Hz) is too coarse
MIN_FRAMES = 16
RIG_TEXELS = 486  # texels of the bottle rig's hand (bayesense.sim.bottle.N_TEXELS): a (486, T) array is transposed
# a recording whose detrended readings are below this fraction of their raw energy holds nothing but
# a linear trend (plus rounding): detrending a pure line leaves ~1e-30 of it, a rig recording >= 1e-8
REL_VARIANCE_FLOOR = 1e-20


def _as_array(x, name: str) -> np.ndarray:
    """``x`` as a numpy array; torch tensors are detached first (a requires_grad tensor converts too)."""
    try:
        return np.asarray(to_numpy(x))
    except (TypeError, ValueError) as exc:  # ragged nested sequences
        raise ShapeError(f"{name} could not be converted to a numeric array: {exc}") from exc


def _check_frame_rate(frame_rate) -> float:
    """A positive finite frame rate (Hz) as a float: Python, numpy or 0-d torch numbers; bools refused."""
    fr = frame_rate.detach().cpu().numpy() if hasattr(frame_rate, "detach") else frame_rate
    a = np.asarray(fr) if isinstance(fr, int | float | np.number | np.ndarray) else None
    if a is None or a.ndim != 0 or a.dtype.kind not in "iuf" or not (math.isfinite(float(a)) and float(a) > 0):
        raise ShapeError(f"frame_rate must be a positive number (Hz), got {frame_rate!r}")
    return float(a)


_CHUNK = 512  # recordings per block: bounds the float64 working set


def _check_texels(texels, frame_rate: float) -> tuple[np.ndarray, bool, float]:
    """Validate; returns the readings as (N, T, D) in their own dtype (no copy), whether one was given
    and the frame rate as a float."""
    x = _as_array(texels, "texels")
    if x.dtype.kind not in "uif":
        raise ShapeError(f"texels must be a numeric array, got dtype {x.dtype}")
    if x.ndim not in (2, 3):
        raise ShapeError(f"texels must be (T, D) or (N, T, D), got shape {x.shape}")
    if x.shape[-2] == RIG_TEXELS and x.shape[-1] != RIG_TEXELS:
        # a warning, not an error: a 486-frame recording of another sensor is legitimate
        warnings.warn(
            f"texels of shape {x.shape} look transposed: the layout is (frames, texels) and {RIG_TEXELS} (the rig's "
            f"texel count) is on the frame axis; if so, pass the array transposed to (..., {x.shape[-1]}, "
            f"{RIG_TEXELS})", LayoutWarning, stacklevel=3)
    single = x.ndim == 2
    x = x[None] if single else x
    if x.dtype.kind == "f":
        for lo in range(0, x.shape[0], _CHUNK):
            bad = ~np.isfinite(x[lo:lo + _CHUNK])
            if bad.any():
                raise NonFiniteError(f"texels hold NaN/inf values (first in recording "
                                     f"{lo + int(np.argwhere(bad)[0][0])}); finite counts required")
    frame_rate = _check_frame_rate(frame_rate)
    if frame_rate / 2 <= BAND_HZ[1]:
        raise InsufficientDataError(
            f"frame_rate {frame_rate} Hz: Nyquist must exceed {BAND_HZ[1]} Hz (need > {2 * BAND_HZ[1]} fps)")
    T = x.shape[1]
    if T < MIN_FRAMES or T / frame_rate < MIN_DURATION_S:
        raise InsufficientDataError(
            f"recording too short: {T} frames at {frame_rate} fps = {T / frame_rate:.2f} s; need at least "
            f"{MIN_DURATION_S} s and {MIN_FRAMES} frames (the paper uses 5 s at 30 fps)")
    if x.shape[0] < 1 or x.shape[2] < 1:
        raise ShapeError(f"texels need N >= 1 recordings and D >= 1 texel columns, got shape {x.shape}")
    return x, single, frame_rate


def detrend(x: np.ndarray) -> np.ndarray:
    """Remove each column's least-squares line over time. x: (N, T, D) → (N, T, D) float64."""
    x = np.asarray(x, dtype=np.float64)
    if x.ndim < 2:
        raise ShapeError(f"detrend needs (..., T, D) readings, got shape {x.shape}")
    T = x.shape[-2]
    tc = np.arange(T) - (T - 1) / 2.0
    tc = tc / np.sqrt((tc * tc).sum())
    mean = x.mean(axis=-2, keepdims=True)
    slope = np.einsum("t,ntd->nd", tc, x)[:, None, :]
    return x - mean - tc[None, :, None] * slope


def principal_component(x: np.ndarray, return_loadings: bool = False):
    """Detrend each texel, then project on the first principal component.

    Texels whose readings never change contribute nothing to ``XᵀX``; only the changing ones are
    kept (padded with constant columns to the batch maximum), so 486 texels with ≈20 responsive
    ones cost a 20 × 20 eigenproblem — the result is the same as with all columns.

    Args:
        x: (N, T, D) readings (any numeric dtype; detrending is idempotent, so centred input is fine).
        return_loadings: also return the unit loading vectors.

    Returns:
        (N, T) projected series ``X v`` (sign convention of the module docstring), and with
        ``return_loadings`` the (N, D) loadings ``v`` (zero on non-varying texels).

    Raises:
        InsufficientDataError: a recording with no varying texel, or none varying beyond a linear
            trend (relative to the readings' size, :data:`REL_VARIANCE_FLOOR`).
        NonFiniteError: readings so large that their squares overflow.
    """
    x = _as_array(x, "x")
    if x.ndim != 3 or x.dtype.kind not in "uif":
        raise ShapeError(f"x must be a numeric (N, T, D) array, got shape {x.shape}, dtype {x.dtype}")
    N, _, D = x.shape
    active = x.max(axis=1) != x.min(axis=1)  # (N, D), cheap on the raw dtype
    if not active.any(axis=1).all():
        bad = np.flatnonzero(~active.any(axis=1))
        raise InsufficientDataError(
            f"recording(s) {bad[:5].tolist()} have no varying texel: no principal component exists")
    k = int(active.sum(axis=1).max())
    cols = np.argsort(~active, axis=1, kind="stable")[:, :k]  # (N, K) changing columns first
    xk = np.take_along_axis(x, cols[:, None, :], axis=2).astype(np.float64, copy=False)  # (N, T, K)
    with np.errstate(over="ignore"):  # overflowing readings are refused just below
        xa = detrend(xk)  # (N, T, K)
        var = (xa * xa).sum(axis=(1, 2))
    if not np.all(np.isfinite(var)):
        bad = np.flatnonzero(~np.isfinite(var))
        raise NonFiniteError(
            f"recording(s) {bad[:5].tolist()}: the readings are too large for float64 (their squares overflow); "
            "rescale them (bayesense features do not depend on the scale)")
    raw = np.einsum("ntk,ntk->n", xk, xk)
    flat = var <= REL_VARIANCE_FLOOR * raw
    if np.any(flat):
        bad = np.flatnonzero(flat)
        raise InsufficientDataError(
            f"recording(s) {bad[:5].tolist()} have no texel varying beyond a linear trend (the detrended readings "
            f"hold less than {REL_VARIANCE_FLOOR:g} of their energy: rounding noise)")
    C = np.einsum("ntd,nte->nde", xa, xa)  # (N, K, K)
    _, vecs = np.linalg.eigh(C)
    v = vecs[..., -1]  # (N, K) leading eigenvector
    s = v.sum(axis=-1)
    big = np.take_along_axis(v, np.abs(v).argmax(axis=-1)[:, None], axis=-1)[:, 0]
    sign = np.where(np.abs(s) > 1e-9 * np.abs(v).sum(axis=-1), np.sign(s), np.sign(big))
    v = v * sign[:, None]
    series = np.einsum("ntd,nd->nt", xa, v)
    if not return_loadings:
        return series
    full = np.zeros((N, D))
    np.put_along_axis(full, cols, v, axis=1)
    return series, full


def _blocks(x: np.ndarray, fn) -> np.ndarray:
    return np.concatenate([fn(x[lo:lo + _CHUNK]) for lo in range(0, x.shape[0], _CHUNK)], axis=0)


def _dtft_matrix(T: int, frame_rate: float) -> np.ndarray:
    n = np.arange(T)
    w = np.hanning(T)  # symmetric Hann window
    return w[:, None] * np.exp(-2j * np.pi * np.outer(n, FEATURE_FREQS_HZ) / frame_rate)  # (T, 11)


def band_power(series: np.ndarray, frame_rate: float) -> np.ndarray:
    """Hann-windowed power at :data:`FEATURE_FREQS_HZ`. series: (N, T) → (N, 11) (not normalized)."""
    series = np.asarray(series, dtype=float)
    E = _dtft_matrix(series.shape[-1], frame_rate)
    z = series @ E
    return z.real**2 + z.imag**2


def _normalize(p: np.ndarray) -> np.ndarray:
    tot = p.sum(axis=-1, keepdims=True)
    if np.any(tot <= 0):
        bad = np.flatnonzero(tot[:, 0] <= 0)
        raise InsufficientDataError(f"recording(s) {bad[:5].tolist()} have no power in {BAND_HZ} Hz")
    return p / tot


def features_from_texels(texels, frame_rate: float = 30.0) -> np.ndarray:
    """The paper's 11-D feature of one or many recordings.

    Args:
        texels: (T, D) or (N, T, D) readings, frames first (D = 486 on the rig; all-zero texels are
            harmless). numpy, nested lists or torch (detached). An array with exactly 486 frames
            and another number of texel columns gives a :class:`~bayesense.errors.LayoutWarning`
            (it looks like a transposed rig recording: the rig records 150 frames of 486 texels),
            and is processed as given.
        frame_rate: frames per second (30 on the rig): a positive Python, numpy or 0-d torch number.

    Returns:
        (11,) or (N, 11) band-normalized power at :data:`FEATURE_FREQS_HZ` (each row sums to 1).

    Raises:
        ShapeError: not (T, D) / (N, T, D), not numeric, or a frame rate
            that is not a positive number.
        NonFiniteError: NaN/inf readings, or readings whose squares overflow.
        InsufficientDataError: shorter than :data:`MIN_DURATION_S` / 16 frames, a frame rate whose
            Nyquist frequency is below 2.9 Hz, or a recording with no varying texel.
    """
    x, single, frame_rate = _check_texels(texels, frame_rate)
    y = _blocks(x, lambda b: _normalize(band_power(principal_component(b), frame_rate)))
    return y[0] if single else y


FEATURE_LOG_FLOOR = 0.02  # floor c of stabilize_features: ~1/5 of the flat-spectrum level 1/11 (chosen, see below)


def stabilize_features(y, floor: float | None = None) -> np.ndarray:
    r"""Variance-stabilizing output transform of the sensor model: :math:`\tilde y = \ln(y + c)`.

    Not part of the paper's features (:func:`features_from_texels` stays the paper's normalized
    spectrum); it is applied identically to the training targets and to every observation fed to
    the filter, so the GP models :math:`\tilde y = g(\theta, x) + \varepsilon`.

    Why a log: a band's power near the slosh mode scales like :math:`1/\zeta^2` (resonant
    amplification) and the damping ratio like a power of ν, so a bin's log power is close to linear
    in θ = log10 ν, which a GP with one θ lengthscale shared by all outputs and only three training
    θ levels can interpolate; and spectral noise is multiplicative (a bin's s.d. grows with its
    level), which the log turns into roughly constant noise. The floor :math:`c` keeps bins that
    hold almost nothing (quantization and grasp-dependent junk, :math:`y \ll c`) from dominating
    the shared noise variance.

    Args:
        y: (..., 11) features (each row sums to 1); numpy, lists or torch (detached). The transform
            is elementwise and does not check the number of features (the sensor model's
            :func:`~bayesense.experiments.viscosity.model_observation` does).
        floor: c > 0 (default :data:`FEATURE_LOG_FLOOR`).

    Returns:
        array of the same shape.

    Raises:
        ShapeError: ``y`` not a numeric array of at least one dim; ``floor`` not a positive number.
        NonFiniteError: ``y`` holds NaN/inf or negative values.
    """
    y = _as_array(y, "features")
    if y.dtype.kind not in "iuf" or y.ndim < 1:
        raise ShapeError(f"features must be a numeric array (..., 11), got {y.dtype} of shape {y.shape}")
    y = y.astype(float, copy=False)
    floor = FEATURE_LOG_FLOOR if floor is None else floor
    if not (is_real(floor) and floor > 0 and math.isfinite(floor)):
        raise ShapeError(f"floor must be a positive finite number, got {floor!r}")
    if np.any(y < 0) or not np.all(np.isfinite(y)):
        raise NonFiniteError("features must be finite and >= 0 (normalized band powers)")
    return np.log(y + floor)


def pc_series(texels, frame_rate: float = 30.0) -> np.ndarray:
    """The detrended first-PC series, scaled to unit s.d. (for plots). (T, D) → (T,), (N, T, D) → (N, T)."""
    x, single, _ = _check_texels(texels, frame_rate)
    s = _blocks(x, principal_component)
    s = s / s.std(axis=-1, keepdims=True)
    return s[0] if single else s


@dataclass(frozen=True)
class RunNormalizer:
    """Step-1 reference of a run (see "Reference normalization" in the module docstring).

    Attributes:
        loadings: (D,) first-PC loading vector of the reference recording.
        scale: s.d. of the reference's first-PC series (counts).
        frame_rate: frames per second.
    """

    loadings: np.ndarray
    scale: float
    frame_rate: float = 30.0

    def __post_init__(self) -> None:
        v = _as_array(self.loadings, "loadings")
        if v.dtype.kind not in "iuf" or v.ndim != 1 or v.size < 1:
            raise ShapeError(f"loadings must be a numeric (D,) vector, got {v.dtype} of shape {v.shape}")
        if not np.all(np.isfinite(v)):
            raise NonFiniteError("loadings hold NaN/inf values; finite values are required")
        sc = self.scale
        if not (is_finite_real(sc) and sc > 0):
            raise ConfigError(f"scale must be a positive finite number (the reference's first-PC s.d.), got {sc!r}")
        object.__setattr__(self, "loadings", v)
        object.__setattr__(self, "frame_rate", _check_frame_rate(self.frame_rate))

    @staticmethod
    def from_reference(reference_texels, frame_rate: float = 30.0) -> RunNormalizer:
        """Build from the step-1 recording (T, D) at the reference action (0.5 Hz, 0°)."""
        x, single, frame_rate = _check_texels(reference_texels, frame_rate)
        if not single:
            raise ShapeError(f"reference_texels must be one recording (T, D), got {np.shape(reference_texels)}")
        s, v = principal_component(x, return_loadings=True)
        return RunNormalizer(loadings=v[0], scale=float(s[0].std()), frame_rate=float(frame_rate))

    def _check(self, texels) -> tuple[np.ndarray, bool]:
        x, single, _ = _check_texels(texels, self.frame_rate)
        if x.shape[-1] != self.loadings.shape[0]:
            raise ShapeError(f"texels have D = {x.shape[-1]} columns but the reference had {self.loadings.shape[0]}")
        return x, single

    def features(self, texels) -> np.ndarray:
        """11-D feature(s) of a step (T, D) or of several steps (N, T, D) of this run.

        Each step is renormalized on its own (detrend, first PC, band normalization), so this is
        :func:`features_from_texels`; the reference does not enter (band normalization already
        removes the grip-strength scale, and per-texel reference scaling measurably lost
        information, see the module docstring).
        """
        x, single = self._check(texels)
        y = _blocks(x, lambda b: _normalize(band_power(principal_component(b), self.frame_rate)))
        return y[0] if single else y

    def series(self, texels) -> np.ndarray:
        """First-PC series of step(s) in units of the reference's s.d., sign aligned with the reference.

        (T, D) → (T,) or (N, T, D) → (N, T): the "tactile signal" row of paper Fig. 3, comparable
        from step to step of a run.
        """
        x, single = self._check(texels)

        def block(b):
            s, v = principal_component(b, return_loadings=True)
            return s * np.where(v @ self.loadings < 0, -1.0, 1.0)[:, None]

        s = _blocks(x, block) / max(self.scale, np.finfo(float).tiny)
        return s[0] if single else s
