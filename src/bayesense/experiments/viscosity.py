r"""Active viscosity estimation (paper 000) on the simulated shaking-bottle rig.

Protocol (SPEC §1, §3A):

* sensor model: a sparse GP over :math:`z = [\theta, f, \varphi]` (θ = log10 cSt) with 297 pseudo-inputs
  initialized on a grid (3 training θ levels × 11 frequencies × 9 angles), hyperparameters shared
  by the 11 outputs, trained on 5070 recordings of the three training liquids; FITC and VFE are
  both fitted on the same split and the one with the lower held-out NLL is kept;
* sequential estimation: belief :math:`\mathcal N(\mu_t, \Sigma_t)` over θ, prior N(1.5, 1.0);
  each step chooses an action, shakes for 3 s + 5 s, turns the recording into the 11-D feature and
  updates the belief with paper Eqs. 6–7 through the exact-moments Gaussian filter (GP-ADF update);
* strategies: active (MI maximization), random, grid, frequency; step 1 is always (0.5 Hz, 0°).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from .. import __version__
from ..active import ActionBox, InformationObjective, make_strategy
from ..checks import check_callback, check_seed, is_finite_real, is_int, real_scalar, to_numpy
from ..errors import (
    ConfigError,
    InsufficientDataError,
    ModelFileError,
    NonFiniteError,
    OutOfDomainError,
    ShapeError,
)
from ..features.tactile import FEATURE_LOG_FLOOR, N_FEATURES
from ..filters import ExactMoments, GPConditional, StateSpaceModel, update
from ..gaussian import Gaussian
from ..models import GP, GPHyper, fit_gp, grid_inducing, load, save
from ..progress import stage
from ..tables import BAND_SUM_TOL  # a row of features sums to 1 within it, in a file as in the API
from .viscosity_noise import (
    NoiseWhitening,
    RunBelief,
    estimate_discrepancy,
    estimate_discrepancy_theta_scale,
    estimate_grasp_bias,
    estimate_theta_jitter,
    estimate_whitening,
)

EXPERIMENT = "viscosity"
BOX = ActionBox((0.3, -25.0), (1.1, 25.0), names=("frequency", "angle"), units=("Hz", "deg"))
FIRST_ACTION = (0.5, 0.0)
PRIOR = (1.5, 1.0)
TRAIN_THETA = (0.0, math.log10(120.0), math.log10(1200.0))
INDUCING_SHAPE = (3, 33, 3)  # θ levels × frequencies × angles = 297 (see inducing_grid)
FIT_MAX_ROUNDS = 25  # L-BFGS rounds per phase of the sensor model's fit (fit_gp's default; early stopping ends sooner)
FIT_PHASES = 2  # hyperparameters, then the pseudo-inputs
INIT_LENGTHSCALE = (1.0, 0.05, 15.0)  # initial (θ, f Hz, φ deg) lengthscales (see train_sensor_model)
THETA_PLOT_RANGE = (-1.0, 4.0)


# ------------------------------------------------------------------------------------------------
# sensor model
# ------------------------------------------------------------------------------------------------
@dataclass
class TrainResult:
    """A fitted sensor model and the held-out comparison of the approximations that were fitted."""

    model: GP
    validation: dict  # kind -> {"nll", "rmse", "seconds"}
    num_train: int
    num_valid: int


def inducing_grid() -> np.ndarray:
    """The 297 initial pseudo-inputs: training θ levels × a 33 × 3 (f × φ) grid over the action box."""
    nt, nf, na = INDUCING_SHAPE
    th = np.array(TRAIN_THETA)
    f = np.linspace(BOX.lower[0], BOX.upper[0], nf)
    a = np.linspace(BOX.lower[1], BOX.upper[1], na)
    grid = grid_inducing([(0, 1), (f[0], f[-1]), (a[0], a[-1])], (nt, nf, na))
    grid[:, 0] = np.repeat(th, nf * na)
    return grid


def _validation_mask(n: int, fraction: float, seed: int, groups=None) -> torch.Tensor:
    """Held-out rows: whole grasp sessions when ``groups`` is given (else rows), seeded.

    Recordings of one grasp share its pad forces, contact patches and texel gains, so a row-wise
    split leaks the grasp into the validation set and early stopping then rewards fitting grasps;
    holding out whole grasps measures what a run on a new grasp sees.
    """
    gen = torch.Generator().manual_seed(seed + 7919)
    if groups is None:
        perm = torch.randperm(n, generator=gen)
        mask = torch.zeros(n, dtype=torch.bool)
        mask[perm[:max(1, int(round(fraction * n)))]] = True
        return mask
    g = torch.as_tensor(np.asarray(groups), dtype=torch.long)
    uniq = torch.unique(g)
    pick = uniq[torch.randperm(uniq.numel(), generator=gen)[:max(1, int(round(fraction * uniq.numel())))]]
    return torch.isin(g, pick)


def _heldout_metrics(gp: GP, Xv: torch.Tensor, Yv: torch.Tensor) -> dict:
    m, v = gp.predict(Xv)
    nll = float(0.5 * (torch.log(2 * math.pi * v) + (Yv - m).pow(2) / v).mean())
    rmse = float((Yv - m).pow(2).mean().sqrt())
    return {"nll": nll, "rmse": rmse}


def train_sensor_model(
    seed: int = 0,
    n_points: int = 5070,
    kind: str = "auto",
    *,
    data=None,
    data_columns=None,
    valid_fraction: float = 0.1,
    progress: Callable[[int], None] | None = None,
    whiten: bool = True,
    grasp_bias: bool = True,
    discrepancy: bool = True,
    theta_jitter: bool = True,
) -> TrainResult:
    """Collect the paper's training set on the rig (or read ``data``) and fit the sensor model.

    Args:
        seed: rig and split seed. n_points: recordings (paper: 5070).
        kind: "fitc", "vfe" or "auto" (fit both, keep the lower held-out NLL).
        data: optional path of a user table, feature or raw form (:mod:`bayesense.tables`).
        data_columns: options of :func:`bayesense.tables.read_viscosity_samples` (a dict), or
            ``(theta_col, "f_col,phi_col", feature_prefix)``, for ``data``.
        valid_fraction: held-out fraction used for early stopping and the comparison: whole grasp
            sessions on the simulated rig (:func:`_validation_mask`) and for a user table with a
            ``grasp_id`` column, rows for a user table without one.
        progress: optional ``advance(n)`` callback.
        whiten: model the action-dependent noise level (:mod:`.viscosity_noise`, needs repeated
            (θ, action) rows; skipped when there are too few).
        grasp_bias: fit the within-grasp error correlation (needs grasp sessions: the simulated rig,
            or a user table with a grasp column).
        discrepancy: with ``grasp_bias``, also fit the model's error at an unseen liquid from
            leave-one-liquid-out residuals of every training liquid (:func:`_discrepancy`).
        theta_jitter: with ``grasp_bias``, also fit the variance of a per-recording perturbation
            of θ by maximum likelihood on the held-out sessions
            (:func:`.viscosity_noise.estimate_theta_jitter`).

    Choices within the paper's protocol (5070 recordings, 297 grid-initialized pseudo-inputs,
    shared hyperparameters, FITC and VFE compared on held-out NLL):

    * targets are :func:`bayesense.features.tactile.stabilize_features` of the paper's features
      (log with a floor); every observation given to this model must go through the same function;
    * pseudo-inputs start on 3 θ levels × 33 frequencies × 3 angles (:data:`INDUCING_SHAPE`):
      the features change with f on a scale of ≈0.05 Hz (a harmonic n·f crosses a 0.15 Hz bin's
      Hann main lobe in 0.8/n Hz), finer than an 11-level grid (0.08 Hz) resolves;
    * initial lengthscales :data:`INIT_LENGTHSCALE` (θ 1, f 0.05 Hz, φ 15°) instead of the data
      s.d., signal variance the target variance, noise a tenth of it.
    """
    check_kind(kind)
    seed = check_seed(seed)
    valid_fraction = check_valid_fraction(valid_fraction)
    check_callback(progress)
    if data is not None:
        from ..tables import read_viscosity_training

        opts = data_columns if isinstance(data_columns, dict) else dict(
            zip(("theta_col", "action_cols", "feature_prefix"), data_columns or (), strict=False))
        s = read_viscosity_training(data, **opts)
        theta, actions, feats, groups = s.theta, s.actions, s.features, s.groups
        source = str(data)
        check_training_set(theta, actions, feats, where=source, theta_col=s.theta_col or "log10_cst",
                           action_cols=opts.get("action_cols") or "frequency_hz,angle_deg")
    else:
        check_points(n_points)
        from ..sim.bottle_data import collect_training_data

        stage(progress, "collecting recordings", n_points)
        d = collect_training_data(n_points=n_points, seed=seed, progress=progress)
        theta, actions, feats = d.theta, d.actions, d.features
        groups = d.grasp_id
        source = "simulated rig"
    from ..features.tactile import stabilize_features

    X = torch.as_tensor(np.column_stack([theta, actions]), dtype=torch.float64)
    BOX.validate(X[:, 1:], name="training action")
    Ylog = stabilize_features(feats)
    whitening = estimate_whitening(theta, actions, Ylog, BOX.lower, BOX.upper) if whiten else None
    Y = torch.as_tensor(whitening.apply(Ylog, actions) if whitening is not None else Ylog, dtype=torch.float64)
    N = X.shape[0]
    vmask = _validation_mask(N, valid_fraction, seed, groups)
    nv = int(vmask.sum())
    if nv >= N:
        raise ConfigError(f"valid_fraction={valid_fraction:g} holds out all {N} rows"
                          + (" (every grasp session)" if groups is not None else "")
                          + "; lower it to leave training data")
    Xv, Yv, Xt, Yt = X[vmask], Y[vmask], X[~vmask], Y[~vmask]
    init = inducing_grid()
    if Xt.shape[0] < init.shape[0]:
        init = None
    kinds = ("fitc", "vfe") if kind == "auto" else (kind,)
    mc0 = Yt.mean(0)
    yvar = float((Yt - mc0).pow(2).mean())
    init_hyper = GPHyper.create(INIT_LENGTHSCALE, yvar, 0.1 * yvar, mc0)
    fitted, metrics = {}, {}
    for k in kinds:
        t0 = time.perf_counter()
        stage(progress, f"fitting {k.upper()} (L-BFGS rounds)", FIT_PHASES * FIT_MAX_ROUNDS)
        gp = fit_gp(Xt, Yt, kind=k, inducing_init=init, num_inducing=None if init is not None else min(297, Xt.shape[0]),
                    seed=seed, mean="constant", validation=(Xv, Yv), init_hyper=init_hyper,
                    max_rounds=FIT_MAX_ROUNDS, progress=(lambda *_: progress(1)) if progress else None)
        metrics[k] = {**_heldout_metrics(gp, Xv, Yv), "seconds": time.perf_counter() - t0}
        fitted[k] = gp
    best = min(kinds, key=lambda k: metrics[k]["nll"])
    gp = fitted[best]
    th = X[:, 0]
    bias_meta, bias_info = None, None
    if grasp_bias and groups is not None:
        stage(progress, "fitting the noise model", 1 + bool(discrepancy) + bool(theta_jitter and nv >= 2))
        with torch.no_grad():
            resid = (Yt - gp.predict(Xt)[0]).numpy()
        gtrain = np.asarray(groups)[~vmask.numpy()]
        fit, bias_info = estimate_grasp_bias(resid, Xt[:, 1:].numpy(), gtrain, float(gp.params.noise_var), seed=seed)
        _advance(progress)
        if discrepancy:
            disc = _discrepancy(gp, Xt, Yt, gtrain, seed, noise_cov=fit.noise_cov.numpy())
            _advance(progress)
            if disc is not None:
                Sd, lsd, field, bias_info["discrepancy"] = disc
                dinfo = bias_info["discrepancy"]
                fit = dataclasses.replace(fit, disc_cov=Sd, disc_lengthscale=lsd, disc_scale=field,
                                          disc_long_share=dinfo["long_share"],
                                          disc_long_lengthscale=tuple(dinfo["long_lengthscale"]))
        if theta_jitter and nv >= 2:
            # on the held-out sessions (they took part only in early stopping and the FITC/VFE
            # choice): in-sample residuals are shrunk toward the GP's mean. They are sessions of
            # the training liquids, so without the unseen-liquid discrepancy
            s2, bias_info["theta_jitter"] = estimate_theta_jitter(
                gp, fit, Xv[:, 0], Xv[:, 1:], Yv, np.asarray(groups)[vmask.numpy()], discrepancy=False)
            fit = dataclasses.replace(fit, theta_jitter=s2)
            _advance(progress)
        bias_meta = fit.to_meta()
    gp.meta = {
        "experiment": EXPERIMENT,
        "kind": best,
        "inputs": ["log10_cst", "frequency_hz", "angle_deg"],
        "box_lower": list(BOX.lower),
        "box_upper": list(BOX.upper),
        "first_action": list(FIRST_ACTION),
        "theta_range": [float(th.min()), float(th.max())],
        "num_train": int(Xt.shape[0]),
        "num_valid": int(nv),
        "validation": metrics,
        "seed": seed,
        "source": source,
        "bayesense_version": __version__,
        "observation_transform": {"name": "log_floor", "floor": FEATURE_LOG_FLOOR,
                                  **({"whitening": whitening.to_meta()} if whitening is not None else {})},
    }
    if bias_meta is not None:
        gp.meta["grasp_bias"] = bias_meta
        gp.meta["grasp_bias_fit"] = bias_info
    return TrainResult(gp, metrics, int(Xt.shape[0]), int(nv))


def _advance(progress) -> None:
    if progress is not None:
        progress(1)


def check_training_set(theta, actions, features, *, where: str = "the training data", theta_col: str = "log10_cst",
                       action_cols: str = "frequency_hz,angle_deg") -> None:
    """Refuse training data that cannot identify viscosity, before any fit: the sensor model maps
    (θ, action) to the features, so it needs at least 2 distinct θ levels, at least 2 distinct actions
    and features that vary over the rows (a constant target has no signal variance to fit).

    Raises:
        InsufficientDataError: naming what does not vary (by its column names).
    """
    th = np.unique(np.asarray(theta, dtype=np.float64))
    if th.size < 2:
        value = 10 ** float(th[0]) if theta_col == "viscosity_cst" else float(th[0])  # θ is log10 cSt
        raise InsufficientDataError(f"{where}: training needs recordings of at least 2 distinct viscosities "
                                    f"({theta_col}), got {th.size} (every row has {theta_col} = {value:g}); "
                                    "the model learns how the features change with the viscosity")
    a = np.unique(np.asarray(actions, dtype=np.float64), axis=0)
    if a.shape[0] < 2:
        names = [c.strip() for c in action_cols.split(",")]
        same = ", ".join(f"{n} = {v:g}" for n, v in zip(names, a[0], strict=False))
        raise InsufficientDataError(f"{where}: training needs at least 2 distinct actions ({', '.join(names)}), got 1 "
                                    f"(every row has {same}); the model learns how the features change with the "
                                    "action")
    y = np.asarray(features, dtype=np.float64)
    if not (y.max(0) > y.min(0)).any():
        raise InsufficientDataError(f"{where}: the features do not vary over the rows (every row has the same "
                                    f"{y.shape[1]} feature values); there is nothing to fit")


def leave_one_liquid_out(gp: GP, X: torch.Tensor, Y: torch.Tensor, theta_grad: bool = False):
    """Each training level predicted by the model conditioned on the other levels only.

    With the fitted hyperparameters and pseudo-inputs (:func:`bayesense.models.gp.build_params`).
    Yields ``(level, mask, mean, var, dmu_dtheta)`` per θ level: the rows of that level, the fold
    model's latent mean and variance there (``(n, E)``, detached) and, with ``theta_grad``, its
    ``∂μ/∂θ`` at those rows (``(n, E)`` numpy, else None).
    """
    from ..models.gp import build_params

    th = X[:, 0].numpy()
    for lv in np.unique(np.round(th, 9)):
        m = np.abs(th - lv) < 1e-8
        p = build_params(X[~m], Y[~m], gp.hyper, kind=gp.kind,
                         inducing=gp.params.support if gp.kind != "exact" else None)
        fold = GP(p, gp.hyper, meta={})
        Xm = X[m].clone().requires_grad_(theta_grad)
        mu, var = fold.predict(Xm, include_noise=False)
        D = None
        if theta_grad:  # one output at a time
            D = np.stack([torch.autograd.grad(mu[:, e].sum(), Xm, retain_graph=e + 1 < mu.shape[1])[0][:, 0].numpy()
                          for e in range(mu.shape[1])], 1)
        yield float(lv), m, mu.detach(), var.detach(), D


def _discrepancy(gp: GP, X: torch.Tensor, Y: torch.Tensor, groups, seed: int, noise_cov=None):
    """Leave-one-liquid-out residuals → the model-discrepancy offset.

    Each training level is predicted by the model conditioned on the other levels only
    (:func:`leave_one_liquid_out`); the residuals go to
    :func:`.viscosity_noise.estimate_discrepancy`, one stratum per left-out liquid. None with fewer
    than 3 levels.

    Why every level, not only the interior ones (an unseen viscosity inside the trained range looks
    like an interpolation): the model's θ axis is not density-free. The three training liquids
    tie viscosity to density (water 998, motor oil 875, glycerine 1260 kg/m³), and the slosh mode
    moves with the fill height of 160 g, so an unseen liquid whose density departs from that tie
    (a glycerol–water mix, 1060–1250 kg/m³) is off the model's liquid line, much as an
    extrapolation is. With the interior fold only (motor oil), the variance was ~2.3× smaller
    and the estimator overconfident on such mixes (95 % coverage 0.50 over 2–600 cSt).

    With ``noise_cov`` (the fitted observation noise, white and grasp parts) the variance field is
    then rescaled so that the discrepancy matches the same residuals along the direction the
    estimator reads θ from (:func:`.viscosity_noise.estimate_discrepancy_theta_scale`; each fold
    model's ∂μ/∂θ at its left-out rows); ``info["theta_scale"]`` records the fit.
    """
    if np.unique(np.round(X[:, 0].numpy(), 9)).size < 3:
        return None
    R, A, G, L, D, V = [], [], [], [], [], []
    for lv, m, mu, var, dmu in leave_one_liquid_out(gp, X, Y, theta_grad=noise_cov is not None):
        if noise_cov is not None:  # the fold model's dμ/dθ at its left-out rows
            D.append(dmu)
            V.append(var.mean(1).numpy())
        R.append((Y[m] - mu).numpy())
        A.append(X[m, 1:].numpy())
        G.append(np.asarray(groups)[m])
        L.append(np.full(int(m.sum()), lv))
    ls = [float(v) for v in gp.params.lengthscale[1:]]
    R, A, G, L = np.vstack(R), np.vstack(A), np.concatenate(G), np.concatenate(L)
    out = estimate_discrepancy(R, A, G, BOX.lower, BOX.upper, ls, strata=L, seed=seed)
    if out is None or noise_cov is None:
        return out
    Sd, lsd, field, info = out
    try:
        kappa, info["theta_scale"] = estimate_discrepancy_theta_scale(R, np.vstack(D), A, G, L, noise_cov,
                                                                      np.concatenate(V), Sd, field)
    except InsufficientDataError as e:  # a user table without such pairs: keep the pooled scale
        kappa, info["theta_scale"] = 1.0, {"kappa": 1.0, "skipped": str(e)}
    field = dataclasses.replace(field, var=field.var * kappa)
    info["var_mean"], info["var_max"] = float(field.var.mean()), float(field.var.max())
    return Sd, lsd, field, info


BAND_POWER_TOL = 1e-9  # the rule of a feature table (bayesense.tables): each value in [0, 1 + 1e-9]


def _numeric(v, name: str) -> np.ndarray:
    """``v`` (array-like or tensor, gradients dropped) as a float64 array, or :class:`ShapeError`."""
    try:
        return np.asarray(to_numpy(v), dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{name} must be numeric; could not convert it ({exc})") from exc


def check_band_powers(y: np.ndarray, name: str = "observation") -> None:
    """Refuse what cannot be the paper's feature: normalized band powers, each in [0, 1] (the
    tolerance of a feature table, :data:`BAND_POWER_TOL`), a row summing to 1 (within
    :data:`BAND_SUM_TOL`, as a feature table's rows must).

    Raises:
        ShapeError: not real numbers, or not a vector ``(E,)`` or rows ``(n, E)`` (the paper: E = 11).
        NonFiniteError: NaN/inf. OutOfDomainError: a value outside [0, 1], a row of zeros, or a
            row whose sum is not 1.
    """
    from ..checks import real_array

    y = real_array(y, name)
    if y.ndim not in (1, 2) or y.shape[-1] < 2:
        raise ShapeError(f"{name} must be band powers, a vector ({N_FEATURES},) or rows (n, {N_FEATURES}); got shape "
                         f"{y.shape}")
    if not np.isfinite(y).all():
        raise NonFiniteError(f"{name} holds NaN/inf values; {N_FEATURES} finite feature values are required")
    if not ((y >= 0).all() and (y <= 1 + BAND_POWER_TOL).all()):
        bad = np.argwhere((y < 0) | (y > 1 + BAND_POWER_TOL))[0]
        raise OutOfDomainError(f"{name}[{', '.join(str(int(i)) for i in bad)}] is {float(y[tuple(bad)])!r}; the "
                               "features are band powers normalized over 1.35–2.9 Hz (each in [0, 1], a row summing "
                               "to 1, as bayesense.features.tactile.features_from_texels returns them)")
    sums = y.reshape(-1, y.shape[-1]).sum(-1)
    if (sums <= 0).any():
        raise OutOfDomainError(f"{name} is all zeros; the features are band powers normalized over 1.35–2.9 Hz "
                               "(a row summing to 1): a recording without power in the band has no feature")
    off = np.flatnonzero(~(np.abs(sums - 1.0) <= BAND_SUM_TOL))
    if off.size:
        which = f"{name} row {int(off[0]) + 1}" if y.ndim == 2 else name
        raise OutOfDomainError(f"{which} sums to {float(sums[off[0]]):.6g}; the features are band powers normalized "
                               f"over 1.35–2.9 Hz, so each row sums to 1 (within {BAND_SUM_TOL:g})")


def model_observation(gp: GP, features, action=None) -> torch.Tensor:
    """Map the paper's 11-D features to the model's observation space (as the model was trained).

    Models trained by :func:`train_sensor_model` record ``observation_transform`` in their meta
    (:func:`bayesense.features.tactile.stabilize_features`, a log with a floor); models without it
    take the features as they are.

    Args:
        features: ``(E,)`` or ``(N, E)`` normalized band powers (:func:`check_band_powers`).
        action: ``(2,)`` or ``(N, 2)`` actions in the model's box; needed by a whitening model.

    Raises:
        ShapeError, NonFiniteError, OutOfDomainError: features or action of the wrong size, not
            finite, not band powers, or an action outside the model's box.
    """
    from ..features.tactile import stabilize_features

    E = gp.output_dim
    y = _numeric(features, "observation")
    if y.ndim not in (1, 2) or y.shape[-1] != E:
        raise ShapeError(f"observation must be {E} feature values, or (N, {E}) rows; got shape {y.shape}")
    check_band_powers(y)
    tr = gp.meta.get("observation_transform")
    if tr is None:
        pass
    elif isinstance(tr, dict) and tr.get("name") == "log_floor":
        y = stabilize_features(y, float(tr["floor"]))
        if "whitening" in tr:
            if action is None:
                raise ConfigError("this model whitens observations by the action: pass the action with the features")
            a = _numeric(action, "action")
            if y.ndim == 1 and a.size == 2:
                a = a.reshape(2)  # a (1, 2) action with one observation
            want = (2,) if y.ndim == 1 else (y.shape[0], 2)
            if a.shape != want and not (y.ndim == 2 and a.shape == (2,)):
                raise ShapeError(f"action must be {want} for observation(s) of shape {y.shape}; got shape {a.shape}")
            lo = np.asarray(gp.meta.get("box_lower", BOX.lower), dtype=np.float64)
            hi = np.asarray(gp.meta.get("box_upper", BOX.upper), dtype=np.float64)
            if not ((a >= lo) & (a <= hi)).all():  # False for NaN too
                # raises, saying what is wrong, or clamps a value on an edge (ActionBox.validate)
                a = model_box(gp).validate(torch.from_numpy(np.array(a, dtype=np.float64))).numpy()
            y = NoiseWhitening.from_meta(tr["whitening"]).apply(y, a)
    else:
        raise ModelFileError(f"the model asks for an unknown observation transform {tr!r}")
    return torch.as_tensor(y, dtype=torch.float64)


def _cache_dir() -> Path:
    return Path(os.environ.get("BAYESENSE_CACHE", Path.home() / ".cache" / "bayesense"))


def packaged_model_path() -> Path:
    """Where the shipped default model lives inside the package."""
    return Path(__file__).resolve().parent.parent / "assets" / "viscosity" / "model.safetensors"


def default_model_path() -> Path:
    """The shipped model if present, else the user cache (trained on first use)."""
    p = packaged_model_path()
    return p if p.exists() else _cache_model_path()


def _resolve(path) -> Path:
    """A model path: an existing file or a name ending in ``.safetensors`` is the file itself;
    anything else is a folder holding ``model.safetensors``."""
    p = Path(path)
    if p.is_file() or (not p.is_dir() and p.suffix.lower() == ".safetensors"):
        return p
    return p / "model.safetensors"


def _cache_model_path() -> Path:
    return _cache_dir() / "viscosity" / "model.safetensors"


def _model_path(path, what: str) -> Path:
    if isinstance(path, bool) or not isinstance(path, str | os.PathLike):
        raise ConfigError(f"{what} must be a file or folder path (str or os.PathLike), got {path!r}")
    return _resolve(path)


SOFTROBOT_MANIFEST = "models.json"  # bayesense.experiments.softrobot.MANIFEST (not imported: it loads torch models)


def _softrobot_folder(path: Path) -> Path | None:
    """The soft-robot model folder that ``path`` (a resolved viscosity model path) points into:
    its manifest itself, or ``model.safetensors`` in a folder holding a soft-robot manifest; else None."""
    if path.name == SOFTROBOT_MANIFEST and path.is_file():
        return path.parent
    if path.name != SOFTROBOT_MANIFEST and (path.parent / SOFTROBOT_MANIFEST).is_file():
        return path.parent
    return None


def is_viscosity_model_file(path: Path) -> bool:
    """An empty file, or a bayesense GP model file of this experiment (by its header only): what
    :func:`save_sensor_model` may replace. Another experiment's model is not."""
    from ..models.serialize import GP_FORMAT
    from ..outputs import is_bayesense_model

    if not is_bayesense_model(path):
        return False
    if path.stat().st_size == 0:
        return True
    try:
        import json

        from safetensors import safe_open

        from ..io import META_KEY

        with safe_open(str(path), framework="pt") as f:
            head = json.loads(f.metadata()[META_KEY])
        return head.get("format") == GP_FORMAT and (head.get("meta") or {}).get("experiment") == EXPERIMENT
    except Exception:  # an unreadable header: not one to replace
        return False


def check_model_output(out=None, inputs=(), option: str = "--out") -> Path:
    """Validate where :func:`save_sensor_model` will write (before training): returns the file path.

    The path may be new, or an existing viscosity model file (:func:`is_viscosity_model_file`);
    anything else (another program's file, another experiment's model, a folder, a device) is
    refused with :class:`~bayesense.errors.OutputPathError`.
    """
    from ..errors import OutputPathError
    from ..outputs import check_output_file, is_bayesense_model

    path = _model_path(out, "the model path") if out is not None else _cache_model_path()
    soft = _softrobot_folder(path)
    if soft is not None:
        where = "is" if out is not None and soft == Path(out) else f"is inside {soft}, which is"
        raise OutputPathError(f"{option} {out}: {where} a soft-robot model folder ({SOFTROBOT_MANIFEST}); a viscosity "
                              "model needs a folder (or file) of its own, not mixed with those; give another path")
    if path.is_file() and is_bayesense_model(path) and not is_viscosity_model_file(path):
        raise OutputPathError(f"{option} {path}: holds a bayesense model that is not a {EXPERIMENT} sensor model "
                              "(another experiment's); refusing to overwrite it (give another path)")
    return check_output_file(path, option, is_viscosity_model_file, "a model file", inputs)


def save_sensor_model(gp: GP, out=None) -> Path:
    """Save to ``out`` (a folder or a file path); default: the user cache.

    Refuses (before anything is written) a model with non-finite parameters
    (:class:`~bayesense.errors.NonFiniteError`) or metadata that :func:`load_sensor_model` would
    refuse (:class:`~bayesense.errors.ModelFileError`), and an output path that
    :func:`check_model_output` refuses (:class:`~bayesense.errors.OutputPathError`).
    """
    _require_gp(gp)
    for name in ("support", "beta", "B", "lengthscale", "signal_var", "noise_var", "mean_const"):
        v = getattr(gp.params, name)
        if not bool(torch.isfinite(v).all()):
            raise NonFiniteError(f"the model's parameter {name} holds NaN/inf values; refusing to save it "
                                 "(a model file must hold finite parameters)")
    check_sensor_meta(gp, "the model to save")
    path = check_model_output(out, option="model path")
    save(gp, path)
    return path


def load_sensor_model(path=None, progress_console=None) -> GP:
    """Load a viscosity sensor model; with no path, the default one (trained and cached on first use).

    Raises:
        ModelFileError: missing, corrupt or foreign file, a header changed after it was written
            (its checksum), or metadata that does not describe a working viscosity model
            (:func:`check_sensor_meta`; the message names the field).
    """
    if path is not None:
        p = _model_path(path, "the model path")
        soft = _softrobot_folder(p)
        if soft is not None and not (p.name != SOFTROBOT_MANIFEST and p.is_file()):
            raise ModelFileError(f"{path}: this is a soft-robot model folder ({SOFTROBOT_MANIFEST}); expected a "
                                 "viscosity model (a folder holding model.safetensors, or the file itself, from "
                                 "`bayesense viscosity train`)")
        if not p.exists():
            raise ModelFileError(f"no model at {p}; train one with `bayesense viscosity train --out {path}`")
        gp = load(p, expect_experiment=EXPERIMENT)
        _check_model(gp, str(p))
        return gp
    p = default_model_path()
    if p.exists():
        gp = load(p, expect_experiment=EXPERIMENT)
        _check_model(gp, str(p))
        return gp
    if progress_console is not None:
        progress_console.print("no default viscosity model yet: training one on the simulated rig (first use only)")
    from ..progress import progress_bar

    with progress_bar("training default viscosity model", None, progress_console is not None) as adv:
        res = train_sensor_model(progress=adv)
    save_sensor_model(res.model, p)
    return res.model


def model_box(gp: GP) -> ActionBox:
    lo = gp.meta.get("box_lower", list(BOX.lower))
    hi = gp.meta.get("box_upper", list(BOX.upper))
    return ActionBox(tuple(lo), tuple(hi), BOX.names, BOX.units)


def model_first_action(gp: GP) -> tuple[float, float]:
    """The step-1 (normalization) action the model records in its meta (``first_action``, checked
    against its box on loading); :data:`FIRST_ACTION` for models that do not record one."""
    fa = gp.meta.get("first_action", FIRST_ACTION)
    return (float(fa[0]), float(fa[1]))


THETA_JITTER_MAX = 1.0  # the bound estimate_theta_jitter fits the θ jitter's variance within (its max_var)
LOG_SCALE_MAX = 700.0  # |log s(x)| of the whitening: exp of it stays a finite, non-zero float64


def _short(v) -> str:
    r = repr(v)
    return r if len(r) <= 80 else r[:77] + "..."


def _real_pair(v) -> bool:
    if isinstance(v, np.ndarray | torch.Tensor) and tuple(v.shape) == (2,):
        v = v.tolist()  # set by hand in memory (a file's JSON holds lists)
    return (isinstance(v, list | tuple) and len(v) == 2
            and all(is_finite_real(t) for t in v))


def check_sensor_meta(gp: GP, where: str = "the model") -> None:
    """Check the metadata a viscosity sensor model carries, before anything uses it.

    Every entry is optional (older models, and models built by hand, lack some), but one present
    must be usable: ``box_lower``/``box_upper`` two finite numbers each, lower < upper, inside the
    action box models are trained on (:data:`BOX`); ``first_action`` inside that box;
    ``theta_range`` two finite numbers in order; ``inputs`` three names;
    ``observation_transform`` the ``log_floor`` transform with a finite floor > 0 and, if it
    whitens, a whitening of E outputs with |log scale| ≤ :data:`LOG_SCALE_MAX`; ``grasp_bias`` a
    valid noise model of E outputs (:meth:`GraspBias.from_meta
    <bayesense.experiments.viscosity_noise.GraspBias.from_meta>`) with a θ jitter ≤
    :data:`THETA_JITTER_MAX`. The GP's signal and noise variances and lengthscales must be > 0.

    Raises:
        ModelFileError: naming the field that is wrong and what was expected.
    """
    from .viscosity_noise import GraspBias

    def bad(field_: str, expected: str, got) -> ModelFileError:
        return ModelFileError(f"{where}: metadata field {field_!r} must be {expected}; got {_short(got)}")

    meta = gp.meta
    if not isinstance(meta, dict):
        raise ModelFileError(f"{where}: the model's metadata must be a dict, got {type(meta).__name__}")
    E = gp.output_dim
    p = gp.params
    for name, t in (("signal_var", p.signal_var), ("noise_var", p.noise_var), ("lengthscale", p.lengthscale)):
        if not (bool(torch.isfinite(t).all()) and bool((t > 0).all())):
            raise ModelFileError(f"{where}: the GP's {name} must be finite and > 0; got {_short(t.tolist())}")
    lo = meta.get("box_lower", list(BOX.lower))
    hi = meta.get("box_upper", list(BOX.upper))
    for key, v in (("box_lower", lo), ("box_upper", hi)):
        if not _real_pair(v):
            raise bad(key, "two finite numbers [frequency Hz, angle deg]", v)
    if not all(a < b for a, b in zip(lo, hi, strict=True)):
        raise bad("box_lower", f"below box_upper {list(hi)} in each dim", lo)
    if not all(B0 <= a and b <= B1 for a, b, B0, B1 in zip(lo, hi, BOX.lower, BOX.upper, strict=True)):
        raise bad("box_lower/box_upper", f"inside the box models are trained on, {list(BOX.lower)} … "
                  f"{list(BOX.upper)}", [list(lo), list(hi)])
    if "first_action" in meta:
        fa = meta["first_action"]
        if not (_real_pair(fa) and all(a <= v <= b for v, a, b in zip(fa, lo, hi, strict=True))):
            raise bad("first_action", f"two finite numbers inside the box {list(lo)} … {list(hi)}", fa)
    if "theta_range" in meta:
        tr_ = meta["theta_range"]
        if not (_real_pair(tr_) and tr_[0] <= tr_[1]):
            raise bad("theta_range", "two finite numbers [low, high] log10 cSt, low <= high", tr_)
    if "inputs" in meta:
        ins = meta["inputs"]
        if not (isinstance(ins, list) and len(ins) == gp.input_dim and all(isinstance(n, str) for n in ins)):
            raise bad("inputs", f"a list of {gp.input_dim} input names", ins)
    tr = meta.get("observation_transform")
    if tr is not None:
        if not isinstance(tr, dict):
            raise bad("observation_transform", "a JSON object {'name': 'log_floor', 'floor': c, ...}", tr)
        if tr.get("name") != "log_floor":
            raise bad("observation_transform.name", "'log_floor' (the only transform this bayesense knows)",
                      tr.get("name"))
        c = tr.get("floor")
        if isinstance(c, bool) or not isinstance(c, int | float) or not (math.isfinite(c) and c > 0):
            raise bad("observation_transform.floor", "a finite number > 0 (the log's floor)", c)
        if "whitening" in tr:
            if not isinstance(tr["whitening"], dict):
                raise bad("observation_transform.whitening", "a JSON object", tr["whitening"])
            try:
                w = NoiseWhitening.from_meta(tr["whitening"])
            except ModelFileError as exc:
                raise ModelFileError(f"{where}: metadata field 'observation_transform.whitening': {exc}") from None
            if w.center.shape != (E,):
                raise bad("observation_transform.whitening.center", f"{E} values (one per output)",
                          f"{w.center.size} values")
            if not (np.abs(w.log_scale) <= LOG_SCALE_MAX).all():
                raise bad("observation_transform.whitening.log_scale", f"values within ±{LOG_SCALE_MAX:g}",
                          float(np.abs(w.log_scale).max()))
    gb = meta.get("grasp_bias")
    if gb is not None:
        if not isinstance(gb, dict):
            raise bad("grasp_bias", "a JSON object (the noise model)", gb)
        try:
            g = GraspBias.from_meta(gb, E)
        except ModelFileError as exc:
            raise ModelFileError(f"{where}: metadata field 'grasp_bias': {exc}") from None
        if g.theta_jitter > THETA_JITTER_MAX:
            raise bad("grasp_bias.theta_jitter", f"a variance in [0, {THETA_JITTER_MAX:g}] (log10 cSt)², the range "
                      "it is fitted in", g.theta_jitter)


# ------------------------------------------------------------------------------------------------
# the sequential estimator
# ------------------------------------------------------------------------------------------------
def observation_model(gp: GP) -> StateSpaceModel:
    """θ is static; y = f(θ, x) + ε with the action x as the known input."""
    from ..filters import linear_gaussian

    obs = GPConditional(gp, state_dim=1, state_inputs=[0], input_index=[0, 1])
    static = linear_gaussian(torch.eye(1, dtype=torch.float64), torch.zeros(1, 1, dtype=torch.float64))
    return StateSpaceModel(static, obs)


_EXACT = ExactMoments()


def update_belief(model: StateSpaceModel, belief: Gaussian, action: torch.Tensor, y: torch.Tensor):
    """Paper Eqs. 6–7: μ ← μ + C S⁻¹(y − m), Σ ← Σ − C S⁻¹ Cᵀ, via the exact-moments filter update."""
    return update(belief, model, y, action, moments=_EXACT)


@dataclass
class StepRecord:
    """One step of a run (what the JSON holds, plus optional signals for figures)."""

    step: int
    frequency_hz: float
    angle_deg: float
    mean: float
    variance: float
    select_ms: float
    update_ms: float
    predicted_mi: float | None = None
    log_likelihood: float | None = None
    prepare_ms: float = 0.0  # the update's action-only part, done before the recording (RunBelief.prepare)
    commanded_angle: np.ndarray | None = field(default=None, repr=False)
    tactile: np.ndarray | None = field(default=None, repr=False)
    times: np.ndarray | None = field(default=None, repr=False)
    observation: np.ndarray | None = field(default=None, repr=False)  # model-space y (for replays)


@dataclass
class RunResult:
    strategy: str
    true_log10_cst: float | None
    prior: tuple[float, float]
    steps: list[StepRecord]
    seed: int | None = None
    density_kg_m3: float | None = None  # the simulated bottle's liquid (None: logged data)

    def to_json(self) -> dict:
        keys = ("step", "frequency_hz", "angle_deg", "mean", "variance", "select_ms", "update_ms",
                "prepare_ms", "predicted_mi", "log_likelihood")
        from ..outputs import VISCOSITY_ESTIMATE

        return {
            "result": VISCOSITY_ESTIMATE,
            "strategy": self.strategy,
            "true_log10_cst": self.true_log10_cst,
            "density_kg_m3": self.density_kg_m3,
            "prior": {"mean": self.prior[0], "variance": self.prior[1]},
            "seed": self.seed,
            "steps": [{k: getattr(s, k) for k in keys} for s in self.steps],
        }

    @property
    def final(self) -> StepRecord:
        return self.steps[-1]


MAX_STEPS = 200  # the belief carries one offset block of 11 values per distinct action (paper: 20 steps)
MAX_POINTS = 100_000  # training recordings (paper: 5070); the sparse GP's fit grows linearly beyond
PRIOR_MEAN_RANGE = THETA_PLOT_RANGE  # log10 cSt: the belief axis, the simulator's 0.1 … 10000 cSt
PRIOR_VAR_MAX = 100.0  # s.d. 10 decades: far broader than the axis; beyond it the moments lose precision


def _check_viscosity(v) -> float:
    from ..sim.bottle import VISCOSITY_DOMAIN_CST

    try:
        v = real_scalar(v, "viscosity (cSt)")  # a number: not a bool or a string
    except ShapeError as exc:
        raise OutOfDomainError(f"viscosity must be one number in cSt, got {v!r}") from exc
    if not math.isfinite(v) or v <= 0:
        raise OutOfDomainError(f"viscosity must be a finite value > 0 cSt, got {v}")
    lo, hi = VISCOSITY_DOMAIN_CST
    if not lo <= v <= hi:
        raise OutOfDomainError(f"viscosity must lie in [{lo:g}, {hi:g}] cSt (the simulated rig's range, "
                               f"θ = log10 cSt in [{math.log10(lo):g}, {math.log10(hi):g}]), got {v:g}")
    return v


def _check_prior(prior) -> tuple[float, float]:
    bad = ConfigError(f"prior must be (mean, variance): two real numbers, got {prior!r}")
    if isinstance(prior, str | bytes | dict) or not hasattr(prior, "__len__"):
        raise bad  # a string or a mapping would be read item by item
    try:
        if len(prior) != 2:
            raise ValueError("not two values")
        m, v = (real_scalar(prior[i], f"prior {('mean', 'variance')[i]}", ConfigError) for i in range(2))
    except (TypeError, ValueError, IndexError) as exc:  # ConfigError and ShapeError are ValueErrors
        raise bad from exc
    if not (math.isfinite(m) and math.isfinite(v)) or v <= 0:
        raise ConfigError(f"prior must have a finite mean and a variance > 0, got mean={m}, variance={v}")
    lo, hi = PRIOR_MEAN_RANGE
    if not lo <= m <= hi:
        raise ConfigError(f"prior mean must lie in [{lo:g}, {hi:g}] log10 cSt (0.1 … 10000 cSt), got {m:g}")
    if v > PRIOR_VAR_MAX:
        raise ConfigError(f"prior variance must be at most {PRIOR_VAR_MAX:g} (log10 cSt)², got {v:g}")
    return m, v


def warn_if_outside_domain(mean: float, step: int) -> bool:
    """Warn (:class:`~bayesense.errors.ExtrapolationWarning`) when a belief's mean leaves the θ range
    the rig and the prior cover (:data:`PRIOR_MEAN_RANGE`, 0.1 … 10000 cSt). The model was trained on
    0 … 3.08; far beyond it the observations are unlike any it has seen, the likelihood is an
    extrapolation and a narrow interval there means nothing. Returns whether it warned."""
    lo, hi = PRIOR_MEAN_RANGE
    if lo <= mean <= hi:
        return False
    import warnings

    from ..errors import ExtrapolationWarning

    warnings.warn(f"step {step}: the belief's mean {mean:.3g} log10 cSt ({10 ** min(mean, 300):.3g} cSt) lies "
                  f"outside [{lo:g}, {hi:g}] (0.1 … 10000 cSt), the range the rig and model cover: the observations "
                  "are unlike the trained liquids' and the estimate is an extrapolation", ExtrapolationWarning,
                  stacklevel=3)
    return True


def _check_steps(steps) -> int:
    try:
        ok = int(steps) == steps and not isinstance(steps, bool)
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok or not 1 <= steps <= MAX_STEPS:
        raise ConfigError(f"steps must be an integer in 1 … {MAX_STEPS}, got {steps!r} (each distinct action "
                          "adds 11 values to the belief; the paper runs 20)")
    return int(steps)


def check_points(n_points) -> int:
    """Training recordings to collect: an integer in 30 … :data:`MAX_POINTS`, a multiple of the 3
    training liquids (each gets an equal share)."""
    from ..tables import MIN_TRAINING_SAMPLES

    try:
        ok = int(n_points) == n_points and not isinstance(n_points, bool)
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok or not MIN_TRAINING_SAMPLES <= n_points <= MAX_POINTS:
        raise ConfigError(f"the number of training recordings (n_points, --points) must be an integer in "
                          f"{MIN_TRAINING_SAMPLES} … {MAX_POINTS}, got {n_points!r}")
    n, k = int(n_points), len(TRAIN_THETA)
    if n % k:
        near = [m for m in (n // k * k, n // k * k + k) if MIN_TRAINING_SAMPLES <= m <= MAX_POINTS]
        raise ConfigError(f"the number of training recordings (n_points, --points) must be a multiple of the {k} "
                          f"training liquids (each gets an equal share); got {n} (nearest: "
                          f"{' or '.join(map(str, near))})")
    return int(n_points)


def check_valid_fraction(valid_fraction) -> float:
    """The held-out share of the training data: a number in (0, 1)."""
    try:
        v = float(valid_fraction)
    except (TypeError, ValueError):
        v = math.nan
    if isinstance(valid_fraction, bool) or not 0.0 < v < 1.0:
        raise ConfigError(f"valid_fraction must be a number in (0, 1) (the held-out share of the training data), "
                          f"got {valid_fraction!r}")
    return v


def check_kind(kind: str) -> str:
    """The sparse-GP approximation to train: "fitc", "vfe" or "auto" (both, the better kept)."""
    if kind not in ("auto", "fitc", "vfe"):
        raise ConfigError(f"kind must be 'auto', 'fitc' or 'vfe'; got {kind!r}")
    return kind


def _require_gp(gp) -> None:
    from ..models import GP as _GP

    if not isinstance(gp, _GP):
        raise ConfigError(f"expected a sensor model (bayesense.models.GP, e.g. from load_sensor_model()), "
                          f"got {type(gp).__name__}")


def _check_model(gp: GP, where: str = "the model") -> None:
    """Refuse a model that is not a viscosity sensor model: its meta must name the experiment (as
    :func:`bayesense.io.load` requires of a file), it must map [θ, f, φ] to the 11 features, and its
    metadata must be usable (:func:`check_sensor_meta`)."""
    _require_gp(gp)
    exp = gp.meta.get("experiment") if isinstance(gp.meta, dict) else None
    if exp != EXPERIMENT:
        raise ModelFileError(f"the model is for experiment {exp!r}, not {EXPERIMENT!r}" if exp is not None else
                             f"the model's meta names no experiment; a {EXPERIMENT} sensor model needs "
                             f"meta['experiment'] = {EXPERIMENT!r}")
    D, E = gp.params.input_dim, gp.params.output_dim
    if (D, E) != (3, N_FEATURES):
        raise ModelFileError(f"{where}: a {EXPERIMENT} sensor model maps [log10 cSt, frequency, angle] (3 inputs) to "
                             f"{N_FEATURES} features; this one has {D} inputs and {E} outputs")
    check_sensor_meta(gp, where)


def check_run_options(viscosity_cst, strategy: str = "active", steps: int = 20, prior=PRIOR):
    """Validate a run's options before any model is loaded (or trained): ``(cst, steps, (mean, var))``."""
    from ..active.strategies import check_strategy_name

    cst = _check_viscosity(viscosity_cst)
    check_strategy_name(strategy)
    return cst, _check_steps(steps), _check_prior(prior)


def run_estimation(
    gp: GP,
    viscosity_cst: float,
    strategy: str = "active",
    steps: int = 20,
    seed: int = 0,
    *,
    prior=PRIOR,
    time_cap_s: float = 0.5,
    on_step: Callable[[StepRecord], None] | None = None,
    keep_signals: bool = False,
    rig=None,
    density_kg_m3: float | None = None,
) -> RunResult:
    """One run on a simulated bottle of ``viscosity_cst``: select → shake → features → update.

    Args:
        gp: the sensor model. viscosity_cst: the bottle's true viscosity (cSt, > 0).
        density_kg_m3: the liquid's density (sets the 160 g fill height, hence the slosh mode);
            default: the built-in liquid of that viscosity, else a glycerol–water mix
            (:func:`bayesense.sim.bottle.liquid_from_viscosity`).
        strategy: "active", "random", "grid" or "frequency". steps: number of steps (≥ 1).
        seed: seeds the rig (grasp, noise) and the random strategy.
        prior: ``(mean, variance)`` of θ = log10 cSt. time_cap_s: active-search cap per step.
        on_step: called with each :class:`StepRecord` as soon as it is known (live display).
        keep_signals: keep commanded angle and tactile PC signal per step (for Fig. 3).
    """
    from ..features.tactile import features_from_texels, pc_series
    from ..sim.bottle import BottleRig, BottleSession

    viscosity_cst, steps, (pm, pv) = check_run_options(viscosity_cst, strategy, steps, prior)
    seed = check_seed(seed)
    _check_model(gp)
    _check_callback(on_step)
    if rig is not None and not isinstance(rig, BottleRig):
        raise ConfigError(f"rig must be a bayesense.sim.bottle.BottleRig (or None: the default rig), got {type(rig).__name__}")
    rig = rig or BottleRig()
    liquid = check_liquid(viscosity_cst, density_kg_m3, rig)
    box = model_box(gp)
    rb = RunBelief(gp, (pm, pv))
    strat = make_strategy(strategy, box, model_first_action(gp), steps, gp=gp,
                          **({"time_cap_s": time_cap_s, "objective_factory": lambda _b: rb.objective()}
                             if strategy == "active" else {}))
    session = BottleSession(rig, liquid, np.random.default_rng(seed))
    gen = torch.Generator().manual_seed(seed)
    planned = None
    if not strat.adaptive:
        # a strategy that does not read the belief: its actions are known before the first recording,
        # so the rig simulates them together (bitwise the recordings of one shake() per step, in a
        # fraction of the time); the loop below still selects, updates and reports step by step
        planned = [strat.select(t, rb.theta, gen) for t in range(1, steps + 1)]
        xs = [box.validate(sel.action) for sel in planned]
        recordings = iter(session.shake_many([float(x[0]) for x in xs], [float(x[1]) for x in xs]))
    records = []
    for t in range(1, steps + 1):
        if planned is None:
            sel = strat.select(t, rb.theta, gen)
            x = box.validate(sel.action)
        else:
            sel, x = planned[t - 1], xs[t - 1]
        # the part of the update that needs only the action is done before the shake, as
        # ViscosityEstimator.next_action does on a robot (the recording takes 8 s); same belief to rounding
        t0 = time.perf_counter()
        rb.prepare(x)
        prepare_ms = (time.perf_counter() - t0) * 1e3
        rec = session.shake(float(x[0]), float(x[1])) if planned is None else next(recordings)
        # each recording renormalized on its own (per-step renormalization against drift), exactly
        # as the training recordings were (bayesense.sim.bottle_data)
        y = model_observation(gp, features_from_texels(rec.texels, rig.config.frame_rate_hz), x.numpy())
        t0 = time.perf_counter()
        ll = rb.update(x, y)
        update_ms = (time.perf_counter() - t0) * 1e3
        belief = rb.theta
        r = StepRecord(t, float(x[0]), float(x[1]), float(belief.mean[0]), float(belief.cov[0, 0]),
                       sel.select_ms, update_ms, sel.mi, ll, prepare_ms=prepare_ms)
        r.observation = y.numpy().copy()
        if keep_signals:
            r.commanded_angle = np.asarray(rec.commanded_angle_deg)
            r.times = np.asarray(rec.times)
            r.tactile = pc_series(np.asarray(rec.texels, dtype=float), rig.config.frame_rate_hz)
        records.append(r)
        if on_step is not None:
            on_step(r)
    return RunResult(strategy, math.log10(viscosity_cst), (pm, pv), records, seed, liquid.density_kg_m3)


def check_liquid(viscosity_cst: float, density_kg_m3: float | None = None, rig=None):
    """The simulated bottle's liquid, checked before any work: the built-in liquid of that viscosity
    or a glycerol–water mix (:func:`bayesense.sim.bottle.liquid_from_viscosity`), or, with
    ``density_kg_m3``, a liquid of that viscosity and density.

    Raises:
        OutOfDomainError: a viscosity outside the rig's domain, a density that is not a finite
            number > 0, contents that do not fit in the bottle (density too low for 160 g), or a fill
            too shallow for the slosh model (density too high:
            :func:`bayesense.sim.bottle.density_range_kg_m3`, 209.6 … 2794 kg/m³ by default).
    """
    from ..sim.bottle import BottleRig, Liquid, _check_fits, liquid_from_viscosity

    viscosity_cst = _check_viscosity(viscosity_cst)
    if density_kg_m3 is None:
        liquid = liquid_from_viscosity(viscosity_cst)
    else:
        rho = f"{density_kg_m3:g}" if is_finite_real(density_kg_m3) else repr(density_kg_m3)
        liquid = Liquid(f"{float(viscosity_cst):g} cSt at {rho} kg/m³", viscosity_cst, density_kg_m3)
    _check_fits([liquid], (rig or BottleRig()).config)
    return liquid


def _check_callback(on_step) -> None:
    check_callback(on_step, "on_step", "taking a StepRecord")


def _check_columns(columns, reader) -> dict:
    """``columns`` (None or a dict of ``reader``'s options) as keyword arguments, or ConfigError."""
    import inspect

    if columns is None:
        return {}
    if not isinstance(columns, dict):
        raise ConfigError(f"columns must be a dict of column options, got {type(columns).__name__}")
    from ..tables import read_viscosity_samples

    names = {n for f in (reader, read_viscosity_samples) for n, prm in inspect.signature(f).parameters.items()
             if prm.kind in (prm.POSITIONAL_OR_KEYWORD, prm.KEYWORD_ONLY)} - {"path", "theta_col"}
    unknown = sorted(str(k) for k in columns if k not in names)
    if unknown:
        raise ConfigError(f"unknown column option(s) {unknown}; the options are {sorted(names)}")
    return dict(columns)


def estimate_from_file(gp: GP, path, *, prior=PRIOR, on_step=None, columns=None) -> RunResult:
    """Run the sequential estimator over logged (action, observation) rows of a user file."""
    from ..tables import read_viscosity_observations

    _check_model(gp)
    pm, pv = _check_prior(prior)
    _check_callback(on_step)
    opts = _check_columns(columns, read_viscosity_observations)
    actions, feats = read_viscosity_observations(path, **opts)
    box = model_box(gp)
    box.validate(torch.as_tensor(actions, dtype=torch.float64), name=f"{path}: logged action")
    empty = np.flatnonzero(feats.sum(-1) <= 0)
    if empty.size:
        from ..errors import DataFileError

        raise DataFileError(f"{path}: step {int(empty[0]) + 1} holds only zeros; the features are band powers "
                            "normalized over 1.35–2.9 Hz (each in [0, 1], a row summing to 1)")
    rb = RunBelief(gp, (pm, pv))
    records = []
    warned = False
    for i in range(actions.shape[0]):
        x = torch.as_tensor(actions[i], dtype=torch.float64)
        y = model_observation(gp, feats[i], actions[i])
        t0 = time.perf_counter()
        ll = rb.update(x, y)
        belief = rb.theta
        r = StepRecord(i + 1, float(x[0]), float(x[1]), float(belief.mean[0]), float(belief.cov[0, 0]),
                       0.0, (time.perf_counter() - t0) * 1e3, None, ll)
        records.append(r)
        if not warned:  # once per file: the first step that leaves the range
            warned = warn_if_outside_domain(r.mean, r.step)
        if on_step:
            on_step(r)
    return RunResult("logged", None, (pm, pv), records, None)


# ------------------------------------------------------------------------------------------------
# the strategy comparison (paper §IV-B, Figs. 2–5)
# ------------------------------------------------------------------------------------------------
LIQUIDS_CST = {"water": 1.0, "motor_oil": 120.0, "glycerine": 1200.0, "mix_30cst": 30.0}


# beliefs N(mean, variance) of the landscape sweep (benchmark JSON ``landscape_sweep``), over θ = log10 cSt
SWEEP_MEANS = tuple(float(m) for m in np.round(np.arange(-0.5, 3.76, 0.25), 2))
SWEEP_VARIANCES = (0.04, 0.2, 0.7)


@dataclass
class BenchmarkConfig:
    steps: int = 20
    trials: dict = field(default_factory=lambda: {"active": 6, "random": 6, "frequency": 3, "grid": 3})
    liquids: dict = field(default_factory=lambda: dict(LIQUIDS_CST))
    landscape_grid: int = 201
    sweep_grid: int = 101  # the landscape sweep's grid (capped by landscape_grid)
    sweep_means: tuple = SWEEP_MEANS
    sweep_variances: tuple = SWEEP_VARIANCES
    optimality_beliefs: int = 12  # beliefs from the active runs checked against the 201×201 grid
    time_cap_s: float = 0.5
    botorch: bool = True
    is_quick: bool = False

    @classmethod
    def quick(cls) -> BenchmarkConfig:
        return cls(steps=8, trials={"active": 2, "random": 2, "frequency": 1, "grid": 1},
                   landscape_grid=61, optimality_beliefs=3, is_quick=True)

    def total_work(self) -> int:
        return len(self.liquids) * sum(self.trials.values()) + 3 + self.optimality_beliefs


def _values_on(obj, points: torch.Tensor, chunk: int = 2048) -> torch.Tensor:
    """The objective at many actions, in chunks (bounded memory), without gradients."""
    with torch.no_grad():
        return torch.cat([obj(points[i:i + chunk]) for i in range(0, points.shape[0], chunk)])


MAX_LANDSCAPE_GRID = 2001  # n × n objective evaluations: 4 million at this size


def _check_count(v, name: str, lo: int, hi: int) -> int:
    if not (is_int(v) and lo <= int(v) <= hi):
        raise ConfigError(f"{name} must be an integer in {lo} … {hi}, got {v!r}")
    return int(v)


def landscape(gp: GP, mean: float, var: float, n: int = 201, chunk: int = 2048, noise_model: bool = False):
    """MI over an ``n × n`` grid of the action box: ``(F, A, MI)`` arrays of shape ``(n, n)``.

    ``noise_model=False``: the GP's I(θ; y | x) for the belief N(mean, var), as the paper's Fig. 5;
    True: the estimator's first-step objective, with the model's noise model (offsets at their
    prior, θ jitter) when it has one.
    """
    _check_model(gp)
    mean, var = _check_prior((mean, var))
    n = _check_count(n, "n", 1, MAX_LANDSCAPE_GRID)
    chunk = _check_count(chunk, "chunk", 1, 10**7)
    box = model_box(gp)
    obj = RunBelief(gp, (mean, var)).objective() if noise_model else InformationObjective(gp, [mean], [[var]])
    grid = box.grid(n)
    vals = _values_on(obj, grid, chunk)
    F = grid[:, 0].reshape(n, n).numpy()
    A = grid[:, 1].reshape(n, n).numpy()
    return F, A, vals.reshape(n, n).numpy()


def _landscape_summary(F: np.ndarray, A: np.ndarray, MI: np.ndarray) -> dict:
    """Maximum, median and argmax ``[f, φ]`` of one landscape (the JSON's ``landscape`` entries)."""
    i = np.unravel_index(np.argmax(MI), MI.shape)
    return {"max_mi": float(MI.max()), "median_mi": float(np.median(MI)), "argmax": [float(F[i]), float(A[i])],
            "max_over_median": float(MI.max() / max(np.median(MI), 1e-300))}


def landscape_sweep(gp: GP, means=SWEEP_MEANS, variances=SWEEP_VARIANCES, n: int = 101,
                    noise_model: bool = False) -> list[dict]:
    """Where the information landscape peaks, belief by belief: one row per (mean, variance).

    Fig. 5 shows two beliefs; this maps the landscape's argmax, maximum and median over beliefs
    N(mean, variance) on an ``n × n`` grid (:func:`landscape`, GP-only or, with ``noise_model``,
    the estimator's first-step objective), which shows for which beliefs the most informative
    action changes and where to.
    """
    rows = []
    for v in variances:
        for m in means:
            rows.append({"mean": float(m), "variance": float(v),
                         **_landscape_summary(*landscape(gp, float(m), float(v), n, noise_model=noise_model))})
    return rows


def sweep_segments(rows: list[dict], variance: float, tol_hz: float = 0.05) -> list[dict]:
    """The sweep's rows at ``variance`` cut into runs of consecutive means whose argmax frequency
    stays within ``tol_hz`` of the run's first: ``[{"means": (lo, hi), "f": (lo, hi), "phi": (lo, hi)}]``."""
    rs = sorted((r for r in rows if r["variance"] == variance), key=lambda r: r["mean"])
    segs: list[list[dict]] = []
    for r in rs:
        if segs and abs(r["argmax"][0] - segs[-1][0]["argmax"][0]) <= tol_hz:
            segs[-1].append(r)
        else:
            segs.append([r])

    def span(vals):
        return (min(vals), max(vals))

    return [{"means": span([r["mean"] for r in g]), "f": span([r["argmax"][0] for r in g]),
             "phi": span([r["argmax"][1] for r in g])} for g in segs]


def format_span(lo_hi, fmt: str, sep: str = "..") -> str:
    """``"lo..hi"`` of a (lo, hi) pair in format ``fmt``, one value when both print alike (no "-0.0")."""
    a, b = (f"{0.0 if float(f'{x:{fmt}}') == 0 else x:{fmt}}" for x in lo_hi)
    return a if a == b else f"{a}{sep}{b}"


def _botorch_peer(obj, box: ActionBox, time_cap_s: float, seed: int):
    """The same MI objective maximized with BoTorch's optimize_acqf (restarts, time limit)."""
    try:
        from botorch.acquisition import AcquisitionFunction
        from botorch.optim import optimize_acqf
    except ImportError:
        return None

    class _MI(AcquisitionFunction):
        def __init__(self, f):
            torch.nn.Module.__init__(self)
            self.f = f

        def forward(self, X):  # (b, q=1, d) -> (b,)
            return self.f(X[..., 0, :])

    bounds = torch.tensor([box.lower, box.upper], dtype=torch.float64)
    with torch.random.fork_rng():  # the caller's global generator is left as it was
        torch.manual_seed(seed)  # BoTorch's initial-condition sampler draws from the global generator
        t0 = time.perf_counter()
        x, v = optimize_acqf(_MI(obj), bounds=bounds, q=1, num_restarts=8, raw_samples=64, timeout_sec=time_cap_s)
    return {"ms": (time.perf_counter() - t0) * 1e3, "mi": float(v), "x": x.reshape(-1).tolist()}


def _replayed_belief(gp: GP, run: RunResult, steps: int) -> RunBelief:
    """A fresh belief fed the run's first ``steps`` (action, observation) pairs: the run's state then."""
    rb = RunBelief(gp, run.prior)
    for st in run.steps[:steps]:
        rb.update(torch.tensor([st.frequency_hz, st.angle_deg], dtype=torch.float64),
                  torch.as_tensor(st.observation, dtype=torch.float64))
    return rb


def _replay_sequences(runs: list[RunResult]) -> list[list[tuple[torch.Tensor, torch.Tensor]]]:
    """Each run's (action, observation) pairs as tensors (runs without recorded observations left out)."""
    return [[(torch.tensor([st.frequency_hz, st.angle_deg], dtype=torch.float64),
              torch.as_tensor(st.observation, dtype=torch.float64)) for st in r.steps]
            for r in runs if all(st.observation is not None for st in r.steps)]


def _replay_update_ms(gp: GP, runs: list[RunResult], repeats: int = 3) -> float | None:
    """Median belief-update time with the rig and the action search out of the loop.

    The runs' (action, observation) sequences are fed again to fresh beliefs, ``repeats`` times;
    in the loop itself each update follows a simulated recording and an action search that evict
    the state from the cache, which is the other figure the benchmark reports.
    """
    seqs = _replay_sequences(runs)
    if not seqs:
        return None
    times = []
    for _ in range(repeats):
        for seq in seqs:
            rb = RunBelief(gp, runs[0].prior)
            for x, y in seq:
                t0 = time.perf_counter()
                rb.update(x, y)
                times.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(times))


def _idle_update_ms(gp: GP, runs: list[RunResult], idle_s: float = 0.05, max_runs: int = 2) -> dict | None:
    """Belief-update times after an idle wait, as on a robot that waits for its recording.

    The first ``max_runs`` runs' (action, observation) sequences are replayed with the process
    asleep for ``idle_s`` before each observation: once with the whole update after the wait, once
    with :meth:`RunBelief.prepare` before it and only the correction after. After a wait the caches
    and the CPU are cold, and every operation costs more than in a busy loop.
    """
    seqs = _replay_sequences(runs)[:max_runs]
    if not seqs:
        return None
    whole, prep, corr = [], [], []
    for seq in seqs:
        a, b = RunBelief(gp, runs[0].prior), RunBelief(gp, runs[0].prior)
        for x, y in seq:
            time.sleep(idle_s)
            t0 = time.perf_counter()
            a.update(x, y)
            whole.append((time.perf_counter() - t0) * 1e3)
            t0 = time.perf_counter()
            b.prepare(x)
            prep.append((time.perf_counter() - t0) * 1e3)
            time.sleep(idle_s)
            t0 = time.perf_counter()
            b.update(x, y)
            corr.append((time.perf_counter() - t0) * 1e3)
    return {"idle_ms": idle_s * 1e3, "steps": len(whole), "update_ms_median": float(np.median(whole)),
            "prepare_ms_median": float(np.median(prep)), "correct_ms_median": float(np.median(corr))}


def run_benchmark(gp: GP, cfg: BenchmarkConfig | None = None, seed: int = 0, out_dir=None,
                  progress: Callable[[int], None] | None = None) -> dict:
    """Run the strategy comparison, the landscapes and the speed checks; write JSON and figures."""
    import warnings

    cfg = cfg or BenchmarkConfig()
    adv = progress or (lambda n=1: None)
    t_start = time.perf_counter()
    runs: dict[str, list[RunResult]] = {s: [] for s in cfg.trials}
    figure_run = None
    for li, (lname, cst) in enumerate(cfg.liquids.items()):
        for strategy, n in cfg.trials.items():
            for k in range(n):
                rseed = seed * 100003 + li * 1009 + k  # same rig draw for every strategy (common random numbers)
                keep = strategy == "active" and k == 0 and lname in ("water", "glycerine")
                r = run_estimation(gp, cst, strategy, cfg.steps, rseed, time_cap_s=cfg.time_cap_s, keep_signals=keep)
                r.liquid = lname  # type: ignore[attr-defined]
                runs[strategy].append(r)
                if keep and (figure_run is None or lname == "glycerine"):
                    figure_run = r  # Fig. 3 shows the glycerine run when there is one, else water
                adv(1)
    strategies = {}
    for s, rs in runs.items():
        err = np.array([[(st.mean - r.true_log10_cst) ** 2 for st in r.steps] for r in rs])
        var = np.array([[st.variance for st in r.steps] for r in rs])
        cover = np.array([abs(r.final.mean - r.true_log10_cst) <= 1.959964 * math.sqrt(r.final.variance) for r in rs])
        sel = np.array([st.select_ms for r in rs for st in r.steps[1:]]) if cfg.steps > 1 else np.array([0.0])
        per_liquid = {}
        for lname in cfg.liquids:
            idx = [i for i, r in enumerate(rs) if r.liquid == lname]  # type: ignore[attr-defined]
            per_liquid[lname] = {"mse_final": float(err[idx, -1].mean()),
                                 "final_mean": float(np.mean([rs[i].final.mean for i in idx])),
                                 "true_log10_cst": float(rs[idx[0]].true_log10_cst)}
        strategies[s] = {
            "mse_final": float(err[:, -1].mean()),
            "mse_per_step": err.mean(0).tolist(),
            "variance_per_step": var.mean(0).tolist(),
            "coverage_95": float(cover.mean()),
            "select_ms_median": float(np.median(sel)),
            "select_ms_p95": float(np.percentile(sel, 95)),
            "update_ms_median": float(np.median([st.update_ms for r in rs for st in r.steps])),
            "trials": len(rs),
            "per_liquid": per_liquid,
        }
    others = [s for s in strategies if s != "active"]
    steps_to_match = None
    if "active" in strategies and others:
        target = min(strategies[s]["variance_per_step"][-1] for s in others)
        for i, v in enumerate(strategies["active"]["variance_per_step"]):
            if v <= target:
                steps_to_match = i + 1
                break

    # landscapes (Fig. 5)
    box = model_box(gp)
    land = {}
    land_arrays = {}
    land_model = {}
    for name, (m, v) in {"broad": (1.5, 0.7), "narrow": (0.3, 0.2)}.items():
        for out, noise_model in ((land, False), (land_model, True)):
            F, A, MI = landscape(gp, m, v, cfg.landscape_grid, noise_model=noise_model)
            out[name] = {"belief": {"mean": m, "variance": v}, **_landscape_summary(F, A, MI)}
            if not noise_model:
                land_arrays[name] = (F, A, MI)
        adv(1)
    # the argmax over a range of beliefs (the two of Fig. 5 are two points of it)
    n_sweep = min(cfg.sweep_grid, cfg.landscape_grid)
    sweep = {"grid": n_sweep, "means": list(cfg.sweep_means), "variances": list(cfg.sweep_variances),
             **{key: landscape_sweep(gp, cfg.sweep_means, cfg.sweep_variances, n_sweep, noise_model=nm)
                for key, nm in (("gp", False), ("model", True))}}
    adv(1)

    # optimality and speed of the active search vs a 201×201 grid and BoTorch, on the objective the
    # loop optimizes: the first step's (prior offsets only) for the landscape beliefs, and the
    # states of active runs part-way (their recorded actions and observations replayed into a fresh
    # belief, which rebuilds the state exactly), history and offsets included
    states = [(f"prior {m}, {v}", 0, RunBelief(gp, (m, v))) for m, v in ((1.5, 0.7), (0.3, 0.2))]
    visited = [(r, t) for r in runs.get("active", []) if all(st.observation is not None for st in r.steps)
               for t in range(1, len(r.steps) - 1)]
    if visited:
        pick = np.linspace(0, len(visited) - 1, min(cfg.optimality_beliefs, len(visited))).astype(int)
        for i in pick:
            r, t = visited[i]
            states.append((f"{r.liquid} seed {r.seed} after step {t}", t, _replayed_belief(gp, r, t)))  # type: ignore[attr-defined]
    opt_rows = []
    searcher = make_strategy("active", box, model_first_action(gp), gp=gp, time_cap_s=cfg.time_cap_s)  # the loop's search
    gen = torch.Generator().manual_seed(seed)
    grid = box.grid(201)
    for j, (label, t, rb) in enumerate(states):
        obj = rb.objective()
        grid_max = float(_values_on(obj, grid).max())
        ours = [searcher.search(obj, gen) for _ in range(3)]
        th = rb.theta
        row = {"state": label, "steps_replayed": t, "belief": [float(th.mean[0]), float(th.cov[0, 0])],
               "visited_actions": rb.num_blocks,
               "grid_max_mi": grid_max,
               "ours_ms": float(np.median([o.seconds * 1e3 for o in ours])),
               "ours_mi": float(np.median([o.value for o in ours]))}
        row["ours_ratio"] = row["ours_mi"] / row["grid_max_mi"]
        if cfg.botorch:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                peer = _botorch_peer(obj, box, cfg.time_cap_s, seed + j)
            if peer is not None:
                row.update({"botorch_ms": peer["ms"], "botorch_mi": peer["mi"],
                            "botorch_ratio": peer["mi"] / row["grid_max_mi"]})
        opt_rows.append(row)
        if j >= 2:
            adv(1)
    speed = {
        "active_select_ms_median": strategies.get("active", {}).get("select_ms_median"),
        # after the observation, with the action-only part prepared before the recording (as on a robot)
        "belief_update_ms_median": float(np.median([st.update_ms for rs in runs.values() for r in rs for st in r.steps])),
        "belief_prepare_ms_median": float(np.median([st.prepare_ms for rs in runs.values() for r in rs for st in r.steps])),
        "belief_update_ms_replay_median": _replay_update_ms(gp, runs.get("active", [])),
        "after_idle": _idle_update_ms(gp, runs.get("active", [])),
        "optimizer_vs_grid": opt_rows,
        "ours_ratio_min": float(min(r["ours_ratio"] for r in opt_rows)),
        "ours_ratio_median": float(np.median([r["ours_ratio"] for r in opt_rows])),
        "ours_ms_median": float(np.median([r["ours_ms"] for r in opt_rows])),
    }
    if opt_rows and "botorch_ms" in opt_rows[0]:
        speed["botorch_ms_median"] = float(np.median([r["botorch_ms"] for r in opt_rows]))
        speed["botorch_ratio_median"] = float(np.median([r["botorch_ratio"] for r in opt_rows]))
        speed["botorch_ratio_min"] = float(min(r["botorch_ratio"] for r in opt_rows))
    from ..outputs import VISCOSITY_BENCHMARK

    result = {
        "result": VISCOSITY_BENCHMARK,
        "config": {**asdict(cfg), "seed": seed},
        "model": {k: gp.meta.get(k) for k in ("kind", "num_train", "num_valid", "validation", "seed")},
        "strategies": strategies,
        "steps_to_match": steps_to_match,
        "landscape": land,
        "landscape_model": land_model,
        "landscape_sweep": sweep,
        "speed": speed,
        "paper": {"mse_final": {"active": 0.48, "frequency": 0.52, "random": ">=0.72", "grid": ">=0.72"},
                  "steps_to_match": "7-10"},
        "seconds": time.perf_counter() - t_start,
        "bayesense_version": __version__,
    }
    if out_dir is not None:
        import json

        from ..io import make_folders, remove_folders
        from ..plots import viscosity_figures
        from ..report import atomic_write_text

        out = Path(out_dir)
        created = make_folders(out)
        try:
            result["figures"] = viscosity_figures(gp, runs, figure_run, land_arrays, out, sweep=sweep, land=land)
            atomic_write_text(out / "viscosity.json", json.dumps(result, indent=2))
        except BaseException:
            remove_folders(created)  # only a folder it made that is still empty
            raise
    return result


def format_benchmark(result: dict):
    """A rich table of the comparison beside the paper's figures."""
    from rich.table import Table

    t = Table(title="viscosity: strategy comparison (MSE of log10 cSt after the last step)")
    for c in ("strategy", "trials", "MSE final", "paper", "var final", "coverage 95%", "select ms (median)"):
        t.add_column(c, justify="right")
    paper = result["paper"]["mse_final"]
    for s, r in result["strategies"].items():
        t.add_row(s, str(r["trials"]), f"{r['mse_final']:.3f}", str(paper.get(s, "")),
                  f"{r['variance_per_step'][-1]:.4f}", f"{r['coverage_95']:.2f}", f"{r['select_ms_median']:.1f}")
    sp = result["speed"]

    def land(d):
        return ", ".join(f"{k} max/median={v['max_over_median']:.1f} argmax=[{v['argmax'][0]:.3f}, {v['argmax'][1]:.2f}]"
                         for k, v in d.items())

    def sweep(rows, variances):
        out = []
        for v in variances:
            segs = "; ".join(f"mean {format_span(g['means'], 'g')}: {format_span(g['f'], '.3f')} Hz, "
                             f"{format_span(g['phi'], '+.1f')} deg"
                             for g in sweep_segments(rows, v))
            out.append(f"  variance {v:g}: {segs}")
        return out

    sw = result.get("landscape_sweep")
    lines = [t,
             f"steps_to_match: {result['steps_to_match']} (paper: 7-10)",
             "landscape (GP, as Fig. 5): " + land(result["landscape"]),
             *(["landscape (the estimator's first-step objective, noise model included): "
                + land(result["landscape_model"])] if result.get("landscape_model") else []),
             *([f"landscape argmax over beliefs N(mean, variance) (GP, {sw['grid']}x{sw['grid']} grid):",
                *sweep(sw["gp"], sw["variances"])] if sw else []),
             f"active select median {sp['active_select_ms_median']:.1f} ms; belief update median "
             f"{sp['belief_update_ms_median']:.3f} ms in the loop after the observation"
             + (f" (its action-only part, {sp['belief_prepare_ms_median']:.3f} ms, done before the recording)"
                if sp.get("belief_prepare_ms_median") is not None else "")
             + (f", {sp['belief_update_ms_replay_median']:.3f} ms in one go replayed alone"
                if sp.get("belief_update_ms_replay_median") is not None else "")
             + (f"; after a {sp['after_idle']['idle_ms']:.0f} ms idle wait (a robot waiting for its recording) "
                f"{sp['after_idle']['update_ms_median']:.3f} ms in one go, "
                f"{sp['after_idle']['correct_ms_median']:.3f} ms when prepared before the wait"
                if sp.get("after_idle") else "")
             + f"; optimizer reaches {100 * sp['ours_ratio_min']:.2f}% (min) / "
             f"{100 * sp['ours_ratio_median']:.2f}% (median) of the 201x201 grid max of the loop's objective "
             f"in {sp['ours_ms_median']:.1f} ms"]
    if "botorch_ms_median" in sp:
        lines.append(f"BoTorch optimize_acqf (8 restarts, 64 raw samples, same cap): {sp['botorch_ms_median']:.0f} ms, "
                     f"{100 * sp['botorch_ratio_median']:.2f}% (median) / {100 * sp['botorch_ratio_min']:.2f}% (min) of grid max")
    from rich.console import Group

    return Group(*lines)
