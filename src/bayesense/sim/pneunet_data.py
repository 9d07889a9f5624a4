"""The data protocol of paper 001 §VI-B on the simulated PneuNet rig (SPEC §2, paper Fig. 8).

Training/validation inputs (25 Hz, 28,000 samples in all). One *epoch* is 224 s = 5,600 samples:

* periodic inflation/deflation ``u = 37.5 (1 - cos(2 pi t / P))`` over 0-75 kPa, five cycles of
  each period P = 4, 6, 8, 10 s: 5 * (4 + 6 + 8 + 10) s = 140 s = 3,500 samples;
* random steps every 3 s targeting the levels 40, 20, 60, 40, 75 kPa: 28 steps of 3 s = 84 s =
  2,100 samples; each block of five steps visits the five listed levels in a seeded random order
  (the last block is cut after its third step).

The epoch is applied five times: epochs 1-4 are training (22,400 samples, 1 % multiplicative
random noise on the commanded pressure, which is also what is recorded as u), epoch 5 is
validation (5,600 samples, noise-free). 5 * 5,600 = 28,000.

Test signals (48 s = 1,200 samples each, all starting at rest):

* ``test1``: triangle wave with varying peak amplitudes (8 s per triangle, from 0 kPa);
* ``test2``: mixture of three raised-cosine sine waves of different frequencies;
* ``test3``: a raised-cosine sine wave, run with a +5 kPa offset hidden from the estimators.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bayesense.checks import check_seed, real_array
from bayesense.errors import ConfigError, InsufficientDataError, NonFiniteError, ShapeError
from bayesense.sim.pneunet import P_MAX_KPA, PneuNetConfig, Run, _as_generator, run

__all__ = [
    "EPOCH_SAMPLES",
    "N_EPOCHS",
    "PERIODS_S",
    "SAMPLE_RATE_HZ",
    "STEP_LEVELS_KPA",
    "TEST_OFFSETS",
    "TOTAL_SAMPLES",
    "SoftRobotDataset",
    "collect_training_data",
    "nrmse",
    "run_test_signal",
    "test_signals",
    "training_inputs",
]

SAMPLE_RATE_HZ = 25.0
PERIODS_S = (4.0, 6.0, 8.0, 10.0)  # paper §VI-B
CYCLES_PER_PERIOD = 5  # (assumed) so that an epoch is 224 s
STEP_LEVELS_KPA = (40.0, 20.0, 60.0, 40.0, 75.0)  # paper §VI-B
STEP_HOLD_S = 3.0  # paper §VI-B
STEPS_PER_EPOCH = 28  # (assumed) 84 s of steps completes the 224 s epoch
N_EPOCHS = 5  # paper §VI-B: five applications, the last one is validation
TRAIN_NOISE_FRAC = 0.01  # paper §VI-B: 1 % random noise on the training inputs
EPOCH_SAMPLES = int(
    round(SAMPLE_RATE_HZ * (CYCLES_PER_PERIOD * sum(PERIODS_S) + STEPS_PER_EPOCH * STEP_HOLD_S))
)
TOTAL_SAMPLES = N_EPOCHS * EPOCH_SAMPLES  # 28,000 (paper §VI-B)

TEST_DURATION_S = 48.0
TEST_OFFSETS: dict[str, float] = {"test1": 0.0, "test2": 0.0, "test3": 5.0}


def _rng(seed: int | np.random.Generator) -> np.random.Generator:
    return _as_generator(seed)  # an integer in 0 … 2**63 - 1 or a Generator (None would draw fresh entropy)


def _periodic_block() -> np.ndarray:
    """Five raised-cosine cycles of each period, shape ``(3500,)``."""
    parts = []
    for period in PERIODS_S:
        n = int(round(CYCLES_PER_PERIOD * period * SAMPLE_RATE_HZ))
        t = np.arange(n) / SAMPLE_RATE_HZ
        parts.append(0.5 * P_MAX_KPA * (1.0 - np.cos(2.0 * np.pi * t / period)))
    return np.concatenate(parts)


def _step_block(rng: np.random.Generator) -> np.ndarray:
    """28 steps of 3 s; every five steps a random order of the five levels, shape ``(2100,)``."""
    n_hold = int(round(STEP_HOLD_S * SAMPLE_RATE_HZ))
    levels: list[float] = []
    while len(levels) < STEPS_PER_EPOCH:
        levels.extend(np.asarray(STEP_LEVELS_KPA)[rng.permutation(len(STEP_LEVELS_KPA))].tolist())
    return np.repeat(np.asarray(levels[:STEPS_PER_EPOCH]), n_hold)


def training_inputs(seed: int | np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The paper's training and validation pressure sequences.

    Args:
        seed: int or ``numpy.random.Generator`` (drives the step order and the 1 % input noise).

    Returns:
        ``(train_u, valid_u)`` of shapes ``(22400,)`` and ``(5600,)`` in kPa, within [0, 75];
        ``train_u`` carries the 1 % multiplicative noise (clipped to [0, 75]).
    """
    rng = _rng(seed)
    epochs = [np.concatenate([_periodic_block(), _step_block(rng)]) for _ in range(N_EPOCHS)]
    train = np.concatenate(epochs[:-1])
    train = np.clip(train * (1.0 + TRAIN_NOISE_FRAC * rng.standard_normal(train.size)), 0.0, P_MAX_KPA)
    return train, epochs[-1]


@dataclass(frozen=True)
class SoftRobotDataset:
    """Training data of the PneuNet experiment.

    Attributes:
        train: the first four epochs (22,400 samples) as one :class:`Run` (visible arrays + truth).
        valid: the last epoch (5,600 samples), recorded right after ``train`` in the same session.
        dt_s: sample period (s).
    """

    train: Run
    valid: Run
    dt_s: float


def collect_training_data(
    seed: int | np.random.Generator, config: PneuNetConfig | None = None
) -> SoftRobotDataset:
    """Run the rig once, continuously, over train then validation inputs and split the record.

    Args:
        seed: int or ``numpy.random.Generator``; inputs and rig noise use independent streams.
        config: rig parameters; default ``PneuNetConfig()``.

    Returns:
        :class:`SoftRobotDataset`.
    """
    if isinstance(seed, np.random.Generator):
        rng_inputs, rng_rig = seed.spawn(2)
    else:
        seed = check_seed(seed)
        rng_inputs, rng_rig = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    train_u, valid_u = training_inputs(rng_inputs)
    rec = run(np.concatenate([train_u, valid_u]), seed=rng_rig, config=config)
    n = train_u.size
    return SoftRobotDataset(train=rec.segment(0, n), valid=rec.segment(n, len(rec)), dt_s=rec.dt_s)


def test_signals() -> dict[str, np.ndarray]:
    """Nominal test pressures (kPa), each shape ``(1200,)`` at 25 Hz.

    Returns:
        ``{'test1': ..., 'test2': ..., 'test3': ...}``; with :data:`TEST_OFFSETS` added, every
        signal stays within [0, 75] kPa (test3: nominal 5-65, actual 10-70 kPa).
    """
    n = int(round(TEST_DURATION_S * SAMPLE_RATE_HZ))
    t = np.arange(n) / SAMPLE_RATE_HZ
    # Test 1: triangles 0 -> peak -> 0, 8 s each, varying peaks.
    peaks = np.array([30.0, 60.0, 45.0, 75.0, 20.0, 55.0])
    tri_period = TEST_DURATION_S / peaks.size
    phase = (t % tri_period) / tri_period
    test1 = peaks[np.minimum((t // tri_period).astype(int), peaks.size - 1)] * (
        1.0 - np.abs(2.0 * phase - 1.0)
    )
    # Test 2: mixture of sines of different frequencies (raised cosines so it starts at 0 kPa).
    amps, freqs = (20.0, 10.0, 6.0), (0.10, 0.27, 0.55)
    test2 = sum(a * (1.0 - np.cos(2.0 * np.pi * f * t)) for a, f in zip(amps, freqs, strict=True))
    # Test 3: one sine, nominal 5-65 kPa; the rig adds a hidden +5 kPa.
    test3 = 5.0 + 30.0 * (1.0 - np.cos(2.0 * np.pi * t / 8.0))
    return {"test1": test1, "test2": np.asarray(test2), "test3": test3}


test_signals.__test__ = False  # type: ignore[attr-defined]  # not a pytest test when imported by name


def run_test_signal(name: str, seed: int | np.random.Generator, config: PneuNetConfig | None = None) -> Run:
    """Run the rig on test signal ``name`` with its hidden offset from :data:`TEST_OFFSETS`."""
    signals = test_signals()
    if not isinstance(name, str) or name not in signals:
        raise ConfigError(f"unknown test signal {name!r}; expected one of {sorted(signals)}")
    return run(signals[name], TEST_OFFSETS[name], seed=seed, config=config)


def nrmse(x_est: np.ndarray, x_ref: np.ndarray) -> np.ndarray | float:
    r"""Normalized RMSE, paper 001 Eq. 32: :math:`\sqrt{\overline{(x_{est}-x_{ref})^2}} / (\max x_{ref} - \min x_{ref})`.

    Args:
        x_est: estimates, shape ``(*batch, T)``.
        x_ref: reference, shape ``(*batch, T)`` (same shape).

    Returns:
        nRMSE as a fraction (multiply by 100 for %), a float or shape ``(*batch,)``.

    Raises:
        ShapeError: shapes differ or are 0-D. NonFiniteError: NaN/inf.
        InsufficientDataError: fewer than 2 samples, or the reference has zero range.
    """
    est = real_array(x_est, "x_est")
    ref = real_array(x_ref, "x_ref")
    if est.shape != ref.shape or est.ndim == 0:
        raise ShapeError(f"x_est {est.shape} and x_ref {ref.shape} must have the same shape (*batch, T)")
    if not (np.all(np.isfinite(est)) and np.all(np.isfinite(ref))):
        raise NonFiniteError("x_est and x_ref must be finite")
    if est.shape[-1] < 2:
        raise InsufficientDataError(f"nRMSE needs at least 2 samples, got {est.shape[-1]}")
    span = ref.max(axis=-1) - ref.min(axis=-1)
    if np.any(span <= 0):
        raise InsufficientDataError("x_ref has zero range; nRMSE is undefined")
    out = np.sqrt(np.mean((est - ref) ** 2, axis=-1)) / span
    return float(out) if out.ndim == 0 else out
