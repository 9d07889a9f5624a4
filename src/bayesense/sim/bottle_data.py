"""The data protocols of paper 000 on the simulated bottle rig (SPEC §1, paper §IV-A/B).

**Training data** (:func:`collect_training_data`). 5070 points by default, split evenly over the
training liquids (water, motor oil, glycerine: 1690 each). Per liquid, half the points come from a
fixed 13 × 13 grid over the action box (f ∈ [0.3, 1.1] Hz × φ ∈ [−25°, 25°], each grid action
recorded ``n_per_liquid // 2 // 169`` times, 5 for 1690, the rest of that half filled by the first
grid actions once more), the other half from actions drawn uniformly over the box. The liquid's
actions are shuffled and recorded in grasp sessions of ``recordings_per_grasp`` (13) recordings:
the bottle is re-gripped (a new :class:`~bayesense.sim.bottle.Grasp`) every 13 recordings, and the
drift clock runs on through a session (``k * step_duration_s``). Each recording is 5 s at 30 fps
after 3 s of settling; features come from :func:`bayesense.features.tactile.features_from_texels`
(each recording renormalized on its own, as a run's step is).

**A run's recordings** (:func:`run_recording_features`): one grasp, the given actions in order,
drift continuing, features and the plotting signals of paper Fig. 3.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from bayesense.checks import check_callback, check_seed, is_int
from bayesense.errors import ConfigError, ShapeError
from bayesense.features.tactile import RunNormalizer, features_from_texels
from bayesense.sim.bottle import (
    ACTION_BOX,
    TRAINING_LIQUIDS,
    BottleRig,
    Grasp,
    Liquid,
    check_action,
    liquid_from_viscosity,
    wrist_trajectory,
)

__all__ = ["TrainingData", "RunFeatures", "action_grid", "collect_training_data", "run_recording_features"]

DEFAULT_GRID_SHAPE = (13, 13)  # (frequencies, angles)
DEFAULT_RECORDINGS_PER_GRASP = 13
_CHUNK = 1024  # recordings simulated per call (bounds memory: ~33 MB of compact counts)


@dataclass(frozen=True)
class TrainingData:
    """Sensor-model training data.

    Attributes:
        theta: (N,) log10 viscosity (cSt) of the liquid.
        actions: (N, 2) (f Hz, φ deg).
        features: (N, 11) normalized band powers.
        grasp_id: (N,) index of the grasp session (for grouped validation splits).
        from_grid: (N,) True for the grid part, False for the random part.
        texels: (N, T, K) the recordings the features came from (float32 counts of the K = 54
            simulated texels, see :meth:`~bayesense.sim.bottle.BottleRig.simulate_compact`), or
            None unless ``collect_training_data(..., keep_texels=True)``.
    """

    theta: np.ndarray
    actions: np.ndarray
    features: np.ndarray
    grasp_id: np.ndarray
    from_grid: np.ndarray
    texels: np.ndarray | None = None

    @property
    def inputs(self) -> np.ndarray:
        """(N, 3) z = [θ, f, φ], the sensor model's input."""
        return np.column_stack([self.theta, self.actions])


def action_grid(shape: tuple[int, int] = DEFAULT_GRID_SHAPE) -> np.ndarray:
    """(nf * na, 2) grid over :data:`ACTION_BOX`, frequency-major (at most 10**7 points)."""
    if not (isinstance(shape, tuple | list) and len(shape) == 2 and all(is_int(k) and k >= 1 for k in shape)):
        raise ConfigError(f"the action grid's shape must be two ints >= 1 (frequencies, angles), got {shape!r}")
    nf, na = (int(k) for k in shape)
    if nf * na > 10**7:
        raise ConfigError(f"an action grid of {nf} x {na} = {nf * na:,} points is more than 10,000,000")
    (flo, fhi), (alo, ahi) = ACTION_BOX
    F, A = np.meshgrid(np.linspace(flo, fhi, nf), np.linspace(alo, ahi, na), indexing="ij")
    return np.column_stack([F.ravel(), A.ravel()])


def collect_training_data(n_points: int = 5070, seed: int | np.random.Generator = 0,
                          liquids: Sequence[Liquid | float] = TRAINING_LIQUIDS,
                          grid_shape: tuple[int, int] = DEFAULT_GRID_SHAPE,
                          progress: Callable[[int], None] | None = None, *,
                          recordings_per_grasp: int = DEFAULT_RECORDINGS_PER_GRASP,
                          rig: BottleRig | None = None, keep_texels: bool = False) -> TrainingData:
    """Record the training set of paper 000 on the simulated rig (module docstring).

    Args:
        n_points: total number of recordings; must be a multiple of ``len(liquids)``.
        seed: int seed or generator (actions, grasps, noise).
        liquids: training liquids (default water, motor oil, glycerine).
        grid_shape: (n_f, n_φ) of the fixed grid.
        progress: optional ``advance(n)`` callback, called with the number of recordings done.
        recordings_per_grasp: recordings per grasp session.
        rig: the rig (default configuration if None).
        keep_texels: also return the recordings (``TrainingData.texels``; 5070 recordings hold
            ≈165 MB), e.g. to export the raw form; the draws and features are the same either way.

    Returns:
        :class:`TrainingData`, rows grouped by liquid.
    """
    liqs = [liquid_from_viscosity(v) for v in liquids]
    if not liqs:
        raise ConfigError("collect_training_data needs at least one liquid")
    if not (isinstance(n_points, int | np.integer) and n_points >= 2 * len(liqs)):
        raise ConfigError(f"n_points must be an int >= {2 * len(liqs)}, got {n_points!r}")
    if n_points % len(liqs):
        raise ConfigError(f"n_points ({n_points}) must be a multiple of the number of liquids ({len(liqs)})")
    if len(grid_shape) != 2 or min(grid_shape) < 2:
        raise ConfigError(f"grid_shape must be two ints >= 2, got {grid_shape!r}")
    check_callback(progress)
    if rig is not None and not isinstance(rig, BottleRig):
        raise ConfigError(f"rig must be a BottleRig or None, got {type(rig).__name__}")
    if not isinstance(seed, np.random.Generator):
        seed = check_seed(seed)  # an int in 0 … 2**63 - 1: None (fresh entropy) would not be reproducible
    rig = rig or BottleRig()
    rng = np.random.default_rng(seed)
    per = n_points // len(liqs)
    n_grid = per // 2
    grid = action_grid(tuple(int(v) for v in grid_shape))
    reps = math.ceil(n_grid / len(grid))
    (flo, fhi), (alo, ahi) = ACTION_BOX
    thetas, actions, feats, gids, from_grid, texels = [], [], [], [], [], []
    gid_base = 0
    for liq in liqs:
        grid_part = np.tile(grid, (reps, 1))[:n_grid]
        rand_part = np.column_stack([rng.uniform(flo, fhi, per - n_grid), rng.uniform(alo, ahi, per - n_grid)])
        acts = np.vstack([grid_part, rand_part])
        is_grid = np.r_[np.ones(n_grid, bool), np.zeros(per - n_grid, bool)]
        order = rng.permutation(per)
        acts, is_grid = acts[order], is_grid[order]
        y = np.empty((per, 11))
        step = math.ceil(_CHUNK / recordings_per_grasp) * recordings_per_grasp  # whole grasp sessions
        for lo in range(0, per, step):
            hi = min(per, lo + step)
            counts, _ = rig.simulate_compact([liq] * (hi - lo), acts[lo:hi, 0], acts[lo:hi, 1], rng,
                                             recordings_per_grasp=recordings_per_grasp)
            y[lo:hi] = features_from_texels(counts, rig.config.frame_rate_hz)
            if keep_texels:
                texels.append(counts)
            if progress is not None:
                progress(hi - lo)
        thetas.append(np.full(per, liq.theta))
        actions.append(acts)
        feats.append(y)
        gids.append(gid_base + np.arange(per) // recordings_per_grasp)
        gid_base += -(-per // recordings_per_grasp)
        from_grid.append(is_grid)
    return TrainingData(theta=np.concatenate(thetas), actions=np.vstack(actions), features=np.vstack(feats),
                        grasp_id=np.concatenate(gids), from_grid=np.concatenate(from_grid),
                        texels=np.concatenate(texels) if keep_texels else None)


@dataclass(frozen=True)
class RunFeatures:
    """The recordings of one run on one grasped bottle.

    Attributes:
        liquid: the liquid (ground truth); theta: its log10 cSt.
        actions: (S, 2) (f Hz, φ deg) per step.
        features: (S, 11) observation per step.
        times: (T,) frame times within a step (s since the step's action started).
        commanded_angle_deg: (S, T) wrist joint angle during each recording.
        tactile_signal: (S, T) first-PC series in units of step 1's s.d., sign aligned to step 1.
    """

    liquid: Liquid
    theta: float
    actions: np.ndarray
    features: np.ndarray
    times: np.ndarray
    commanded_angle_deg: np.ndarray
    tactile_signal: np.ndarray


def run_recording_features(liquid: Liquid | float, actions, seed: int | np.random.Generator, *,
                           rig: BottleRig | None = None, grasp: Grasp | None = None) -> RunFeatures:
    """Record a run whose actions are known in advance (random, grid, frequency strategies).

    One grasp for the whole run (drawn from ``seed`` unless given), drift continuing from step to
    step; step 1 should be the reference action (0.5 Hz, 0°) — it is what the tactile signal is
    expressed against. For adaptive strategies use :class:`~bayesense.sim.bottle.BottleSession`
    and :func:`~bayesense.features.tactile.features_from_texels` step by step.

    Args:
        liquid: a :class:`Liquid` or a viscosity in cSt.
        actions: (S, 2) (f Hz, φ deg).
        seed: int seed or generator.
        rig: the rig (default configuration if None).
        grasp: the grasp (drawn from ``seed`` if None).
    """
    rig = rig or BottleRig()
    liq = liquid_from_viscosity(liquid)
    acts = np.asarray(actions, dtype=float)
    if acts.ndim != 2 or acts.shape[1] != 2 or acts.shape[0] < 1:
        raise ShapeError(f"actions must be (S, 2) with S >= 1, got shape {acts.shape}")
    check_action(acts[:, 0], acts[:, 1])
    rng = np.random.default_rng(seed)
    grasp = grasp if grasp is not None else rig.new_grasp(rng)
    S = acts.shape[0]
    starts = np.arange(S) * rig.config.step_duration_s
    counts, _ = rig.simulate_compact([liq] * S, acts[:, 0], acts[:, 1], rng, grasp=grasp, start_times_s=starts)
    fr = rig.config.frame_rate_hz
    feats = features_from_texels(counts, fr)
    norm = RunNormalizer.from_reference(counts[0], fr)
    times = rig.frame_times()
    q, _, _ = wrist_trajectory(times[None, :], acts[:, :1], acts[:, 1:], rig.config)
    return RunFeatures(liquid=liq, theta=liq.theta, actions=acts, features=feats, times=times,
                       commanded_angle_deg=np.rad2deg(q), tactile_signal=norm.series(counts))

