r"""Soft-robot state estimation (paper 001) on the simulated PneuNet rig: models, protocol, benchmark.

Protocol (SPEC §2, paper §VI):

* **data** — :func:`bayesense.sim.pneunet_data.collect_training_data`: four training epochs
  (22,400 samples, 1 % input noise) and one validation epoch (5,600), 28,000 in all. The models
  are trained on what the lab records: the (noisy) nominal input :math:`u`, the noisy camera
  angle :math:`x` (deg) and the sensor voltage :math:`y` (used in mV). Evaluation is against the
  rig's true angle. A user's log (CSV/Parquet: pressure, angle label, sensor at a fixed rate) goes
  through the same fitting: :mod:`bayesense.experiments.softrobot_data` splits it the same way
  (the last 20 % validates) and ``train_models(data=...)`` fits it; :func:`filter_log` estimates
  the angle of a log from its pressure and sensor columns alone.
* **models** — :class:`SoftRobotModels`: actuator :math:`p(x_{t+1} \mid x_t, u_t, u_{t-1})` and sensor
  :math:`p(y_t \mid x_t, x_{t-1}, y_{t-1})` as sparse GPs (ARD SE, constant mean; VFE with
  pseudo-inputs) and as CVAEs (latent 10, hidden 250/60, the paper's Adam schedule; their
  targets are the increments :math:`x_{t+1} - x_t` and :math:`y_t - y_{t-1}`, the same densities
  shifted by a known input); the SS+EKF GPs :math:`x_t = f(x_{t-1}, u_{t-1})`, :math:`y_t = h(x_t)`;
  PolyFit; a window GRU. GP inputs are ordered state components first, then known inputs (the
  :class:`~bayesense.filters.GPConditional` convention).
* **errors in variables** — the camera labels are noisy (≈0.7°, estimated from the labels by
  :func:`camera_noise_sd`). Where the angle is an *input* of a sensor model (DBN sensor GP and
  CVAE, SS sensor GP) it is replaced by the labels smoothed with the Gaussian width that minimizes
  Stein's unbiased risk estimate (:func:`denoise_labels`; regression calibration); targets keep
  the raw labels. Noisy inputs otherwise attenuate the sensor model's dependence on the angle
  (measured: ∂h/∂x_t about half of the value fitted on true angles).
* **sparse GPs** — type-II ML of the hyperparameters with the collapsed VFE bound (Titsias 2009) on
  a random subset (``TrainConfig.hyper_subset`` points) with fixed pseudo-inputs (a random subset
  of the training inputs), then the predictive form conditioned on all 22,400 training points
  (:func:`bayesense.models.build_params`, cost O(N U²)). Their held-out accuracy is compared with
  an exact GP on a random subset (``TrainConfig.exact_subset``) in ``info['gp_validation']``.
* **DBN filter settings** — :func:`calibrate_dbn` chooses the input-offset node's random walk and
  the PF's roughening on calibration runs (random chirps, staircases, steps, smooth sequences with
  random hidden offsets; never the test signals) by the log predictive density of the camera labels.
* **estimators** — :mod:`bayesense.experiments.softrobot_estimators`.
* **metric** — nRMSE (paper Eq. 32) per test signal and overall (mean of the three), mean and std
  over seeds (each seed re-runs the rig: new ADC noise, drift, and the PF's random stream); the
  median per-step latency (one torch thread); for the probabilistic estimators, the 95 %-interval
  coverage of the true angle.

Default models (:func:`default_model_dir`): your own in the user cache ``$BAYESENSE_CACHE/softrobot``
(default ``~/.cache/bayesense/softrobot``, written by ``bayesense softrobot train``) if present,
else the ones shipped in ``bayesense/assets/softrobot/`` (written by ``bayesense softrobot train
--out src/bayesense/assets/softrobot``); if neither exists they are trained once into the cache.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from .. import __version__
from ..checks import (
    MAX_SEED,
    as_int,
    check_callback,
    check_seed,
    is_finite_real,
    is_int,
    is_real,
    real_array,
    real_scalar,
    to_numpy,
)
from ..errors import (
    ConfigError,
    DataFileError,
    InsufficientDataError,
    ModelFileError,
    OutOfDomainError,
    ShapeError,
)
from ..models import GP, build_params, fit_gp, load, save
from ..models.baselines import (
    PolyFit,
    WindowGRU,
    fit_polyfit,
    fit_rnn,
    load_polyfit,
    load_rnn,
    save_polyfit,
    save_rnn,
)
from ..models.cvae import CVAE, fit_cvae, load_cvae, save_cvae
from ..outputs import SOFTROBOT_BENCHMARK, SOFTROBOT_FILTER
from ..sim.pneunet import P_MAX_KPA, P_MIN_KPA, run
from ..sim.pneunet_data import TEST_DURATION_S, TEST_OFFSETS, nrmse, test_signals
from .softrobot_data import Record, TrainingData, simulated_training_data
from .softrobot_estimators import (
    METHODS,
    PROBABILISTIC,
    SENSOR_MV_PER_V,
    DBNConfig,
    Estimate,
    check_trained_range,
    make_estimator,
    validate_record,
)

__all__ = [
    "EXPERIMENT",
    "CalibrationConfig",
    "DBNConfig",
    "Estimate",
    "calibrate_dbn",
    "calibration_signals",
    "camera_noise_sd",
    "denoise_labels",
    "summarize",
    "METHODS",
    "MIN_SAMPLES",
    "PAPER_STEP_MS",
    "PAPER_TABLE",
    "BenchmarkConfig",
    "SignalResult",
    "SoftRobotModels",
    "TrainConfig",
    "default_model_dir",
    "filter_log",
    "filter_payload",
    "LogFilterResult",
    "log_filter_columns",
    "log_filter_payload",
    "run_methods",
    "user_model_dir",
    "evaluate",
    "format_table",
    "load_models",
    "make_estimator",
    "packaged_model_dir",
    "read_pressure_csv",
    "run_benchmark",
    "save_models",
    "train_models",
    "training_pairs",
    "validate_nominal_pressure",
]

EXPERIMENT = "softrobot"
MODELS_FORMAT = "bayesense.softrobot-models"
MODELS_FORMAT_VERSION = 1
MIN_TRAIN_SAMPLES = 100  # TrainConfig.max_samples: fewer leaves the sparse GPs and the CVAEs nothing to fit
MAX_CAL_OFFSET_KPA = 30.0  # calibration_signals: the sequences keep 73 - 2 * offset kPa of span at least
MIN_SAMPLES = 10  # 0.4 s at 25 Hz: the shortest record the estimators accept
ROBUSTNESS_SEED_OFFSET = 5000  # benchmark's random sequences: calibration_signals(seed + 5000), never the calibration seed
SAMPLE_RATE_HZ = 25.0
# SoftRobotModels.sensor_domain_v: how far (in spans of the training data's sensor range) a reading may
# lie outside that range. The test signals reach about 1 % of the span below it (rig seeds 0-59; the +5 kPa offset,
# drift, noise); a reading in mV instead of V lies thousands of spans out.
SENSOR_MARGIN_SPANS = 1.0

# Paper 001, Table I: nRMSE % mean (std)
PAPER_TABLE: dict[str, dict[str, tuple[float, float]]] = {
    "polyfit": {"test1": (8.77, 0.03), "test2": (8.39, 0.04), "test3": (6.08, 0.02), "overall": (8.10, 0.03)},
    "ss-ekf": {"test1": (5.50, 0.04), "test2": (4.68, 0.03), "test3": (3.88, 0.06), "overall": (4.81, 0.05)},
    "rnn": {"test1": (3.53, 0.18), "test2": (2.57, 0.29), "test3": (4.13, 0.11), "overall": (3.21, 0.18)},
    "gpr-dbn": {"test1": (2.45, 0.01), "test2": (1.34, 0.01), "test3": (2.86, 0.02), "overall": (2.05, 0.01)},
    "gpr-ekf": {"test1": (0.69, 0.04), "test2": (0.67, 0.09), "test3": (2.09, 0.17), "overall": (1.12, 0.14)},
    "vai-pf": {"test1": (1.22, 0.05), "test2": (0.83, 0.04), "test3": (1.15, 0.07), "overall": (1.01, 0.02)},
}
PAPER_STEP_MS = {"gpr-ekf": 28.0, "vai-pf": 39.0}

TRAIN_STAGES = ("collect", "actuator GP", "sensor GP", "ss_transition GP", "ss_sensor GP", "exact actuator",
                "exact sensor", "actuator CVAE", "sensor CVAE", "PolyFit", "RNN", "calibration")

_FILES = {
    "actuator_gp": "actuator_gp.safetensors",
    "sensor_gp": "sensor_gp.safetensors",
    "ss_transition_gp": "ss_transition_gp.safetensors",
    "ss_sensor_gp": "ss_sensor_gp.safetensors",
    "actuator_cvae": "actuator_cvae.safetensors",
    "sensor_cvae": "sensor_cvae.safetensors",
    "polyfit": "polyfit.safetensors",
    "rnn": "rnn.safetensors",
}
MANIFEST = "models.json"


# ------------------------------------------------------------------------------------------------
# training data
# ------------------------------------------------------------------------------------------------
def training_pairs(record, sensor_inputs_deg: np.ndarray | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Input/target pairs of every model from one continuous record (a :class:`~bayesense.sim.pneunet.Run`).

    Uses what the lab sees: nominal ``u`` (kPa), camera angle ``x`` (deg), sensor ``y`` (mV).
    ``sensor_inputs_deg`` (``(T,)``, e.g. :func:`denoise_labels` of the camera) replaces the camera
    angle where it is an *input* of a sensor model (``sensor``, ``ss_sensor``): regression
    calibration for the errors-in-variables problem; targets always keep the raw labels.

    Returns:
        ``{"actuator": (X (T-2, 3) = [x_t, u_t, u_{t-1}], Y (T-2,) = x_{t+1}),
        "sensor": ([x_t, x_{t-1}, y_{t-1}], y_t), "ss_transition": ([x_{t-1}, u_{t-1}], x_t),
        "ss_sensor": ([x_t], y_t), "polyfit": (u_t, x_t)}``.
    """
    u = np.asarray(record.pressure_kpa, dtype=float)
    x = np.asarray(record.camera_deg, dtype=float)
    y = np.asarray(record.sensor_v, dtype=float) * SENSOR_MV_PER_V
    xs = x if sensor_inputs_deg is None else np.asarray(sensor_inputs_deg, dtype=float)
    if xs.shape != x.shape:
        raise ShapeError(f"sensor_inputs_deg must have shape {x.shape}, got {xs.shape}")
    return {
        "actuator": (np.column_stack([x[1:-1], u[1:-1], u[:-2]]), x[2:]),
        "sensor": (np.column_stack([xs[1:], xs[:-1], y[:-1]]), y[1:]),
        "ss_transition": (np.column_stack([x[:-1], u[:-1]]), x[1:]),
        "ss_sensor": (xs[:, None], y),
        "polyfit": (u, x),
    }


def denoise_labels(camera_deg, noise_sd_deg: float | None = None,
                   widths: Sequence[float] = (0.5, 0.75, 1.0, 1.25, 1.5, 2.0, 3.0)) -> tuple[np.ndarray, dict]:
    r"""Camera labels smoothed by a Gaussian kernel whose width minimizes Stein's unbiased risk estimate.

    For a linear smoother :math:`\hat x = S x^{cam}` of labels with white noise of variance
    :math:`\sigma_c^2`, :math:`\mathrm{SURE} = \overline{(\hat x - x^{cam})^2} - \sigma_c^2 + 2\sigma_c^2
    \,\mathrm{tr}(S)/n` is an unbiased estimate of :math:`\overline{(\hat x - x)^2}` (the error
    against the true angle) — so the width is chosen from the labels alone. Used as the regression-
    calibration substitute :math:`\mathbb E[x \mid x^{cam}]` for the noisy inputs of the sensor
    models (Carroll et al., *Measurement Error in Nonlinear Models*, ch. 4).

    Args:
        camera_deg: ``(T,)`` labels of one continuous record.
        noise_sd_deg: label noise sd (default :func:`camera_noise_sd` of the record).
        widths: candidate kernel sds in samples.

    Returns:
        ``(smoothed (T,), {"width_samples", "noise_sd_deg", "sure": {width: value}})``.
    """
    from scipy.ndimage import gaussian_filter1d

    x = _labels(camera_deg)
    if noise_sd_deg is not None and not (is_finite_real(noise_sd_deg) and noise_sd_deg >= 0):
        raise ConfigError(f"noise_sd_deg must be a finite sd >= 0 deg (or None: estimated), got {noise_sd_deg!r}")
    widths_in, widths = widths, _as_list(widths)
    if (not widths
            or not all(is_finite_real(w) and 0 < w <= x.size for w in widths)):
        raise ConfigError(f"widths must be a non-empty sequence of kernel sds in (0, {x.size}] samples, got {widths_in!r}")
    sc = camera_noise_sd(x) if noise_sd_deg is None else float(noise_sd_deg)
    sure = {}
    best, best_w = None, None
    for w in widths:
        xs = gaussian_filter1d(x, float(w), mode="nearest")
        imp = np.zeros(8 * int(math.ceil(w)) + 9)
        imp[imp.size // 2] = 1.0
        w0 = float(gaussian_filter1d(imp, float(w))[imp.size // 2])  # tr(S)/n: the kernel's centre weight
        sure[str(w)] = float(np.mean((xs - x) ** 2) - sc**2 + 2.0 * sc**2 * w0)
        if best is None or sure[str(w)] < sure[str(best_w)]:
            best, best_w = xs, w
    return best, {"width_samples": float(best_w), "noise_sd_deg": sc, "sure": sure}


_GP_INPUTS = {
    "actuator": ["x_t [deg]", "u_t [kPa]", "u_{t-1} [kPa]"],
    "sensor": ["x_t [deg]", "x_{t-1} [deg]", "y_{t-1} [mV]"],
    "ss_transition": ["x_{t-1} [deg]", "u_{t-1} [kPa]"],
    "ss_sensor": ["x_t [deg]"],
}
_GP_OUTPUTS = {"actuator": "x_{t+1} [deg]", "sensor": "y_t [mV]", "ss_transition": "x_t [deg]",
               "ss_sensor": "y_t [mV]"}


# ------------------------------------------------------------------------------------------------
# models
# ------------------------------------------------------------------------------------------------
@dataclass
class SoftRobotModels:
    """Every model the six estimators need, with the DBN filter settings and the training record.

    Attributes:
        actuator_gp: GP ``(x_t, u_t, u_{t-1}) -> x_{t+1}`` (deg).
        sensor_gp: GP ``(x_t, x_{t-1}, y_{t-1}) -> y_t`` (mV).
        ss_transition_gp: GP ``(x_{t-1}, u_{t-1}) -> x_t``. ss_sensor_gp: GP ``x_t -> y_t``.
        actuator_cvae, sensor_cvae: CVAEs of the same two conditionals.
        polyfit: :class:`~bayesense.models.baselines.PolyFit`. rnn: :class:`~bayesense.models.baselines.WindowGRU`.
        dbn_config: :class:`~bayesense.experiments.softrobot_estimators.DBNConfig` of the DBN filters.
        info: JSON-serializable training record (sizes, seconds, held-out accuracies, settings).
        cvae_target: ``"increment"`` (the CVAEs model ``x_{t+1} - x_t`` and ``y_t - y_{t-1}``, the
            same conditional densities shifted by a known input) or ``"level"``.
    """

    actuator_gp: GP
    sensor_gp: GP
    ss_transition_gp: GP
    ss_sensor_gp: GP
    actuator_cvae: CVAE
    sensor_cvae: CVAE
    polyfit: PolyFit
    rnn: WindowGRU
    dbn_config: DBNConfig = field(default_factory=DBNConfig)
    info: dict = field(default_factory=dict)
    cvae_target: str = "increment"

    @property
    def pressure_range_kpa(self) -> tuple[float, float]:
        """The nominal-pressure range the models were trained on."""
        r = self.info.get("pressure_range_kpa", [P_MIN_KPA, P_MAX_KPA])
        return float(r[0]), float(r[1])

    @property
    def sensor_range_v(self) -> tuple[float, float] | None:
        """The sensor voltages of the training data (min, max); ``None`` for models that did not record them."""
        r = self.info.get("sensor_range_v")
        return None if r is None else (float(r[0]), float(r[1]))

    @property
    def sensor_domain_v(self) -> tuple[float, float] | None:
        """The sensor voltages accepted as input: the training range widened by
        :data:`SENSOR_MARGIN_SPANS` of its span on each side (drift, a perturbed pressure and noise
        stay inside; a reading in mV, a sign flip or another sensor do not). ``None``: unchecked."""
        r = self.sensor_range_v
        if r is None:
            return None
        w = SENSOR_MARGIN_SPANS * (r[1] - r[0])
        return r[0] - w, r[1] + w


@dataclass(frozen=True)
class TrainConfig:
    """Sizes and budgets of :func:`train_models` (defaults: the paper-scale run).

    Attributes:
        num_inducing: pseudo-inputs of the DBN GPs (actuator, sensor).
        num_inducing_ss: pseudo-inputs of the SS+EKF GPs (2-D and 1-D inputs need fewer).
        hyper_subset: training points used to fit the GP hyperparameters (VFE bound).
        gp_max_rounds: L-BFGS rounds (10 iterations each) of the hyperparameter fit.
        exact_subset: size of the exact-GP comparison fit (0: skip).
        cvae_lr, cvae_max_epochs, cvae_patience, cvae_max_seconds: CVAE training (paper: Adam,
            batch 256, decay ×0.99 every 100 epochs, ≤ 2500 epochs, early stopping).
        rnn_window: ``k`` of the GRU (reads u_{t-k:t}). rnn_hidden: GRU width.
        rnn_max_epochs, rnn_max_seconds: GRU training budget.
        max_samples: cut every record to its first ``max_samples`` (``None``: all; tests use small).
        dbn: the DBN filter settings stored with the models (before calibration).
        calibration: grid and runs of :func:`calibrate_dbn` (``None``: keep ``dbn`` as given).
    """

    num_inducing: int = 300
    num_inducing_ss: int = 150
    hyper_subset: int = 4000
    gp_max_rounds: int = 10
    exact_subset: int = 2000
    cvae_lr: float = 1e-4
    cvae_max_epochs: int = 2500
    cvae_patience: int = 100
    cvae_max_seconds: float = 240.0
    rnn_window: int = 64
    rnn_hidden: int = 32
    rnn_max_epochs: int = 40
    rnn_max_seconds: float = 240.0
    max_samples: int | None = None
    dbn: DBNConfig = field(default_factory=DBNConfig)
    calibration: CalibrationConfig | None = field(default_factory=lambda: CalibrationConfig())

    def __post_init__(self) -> None:
        for n in ("num_inducing", "num_inducing_ss", "hyper_subset", "gp_max_rounds", "cvae_max_epochs",
                  "cvae_patience", "rnn_window", "rnn_hidden", "rnn_max_epochs"):
            _check_int(self, n, 1)
        _check_int(self, "exact_subset", 0)
        v = self.cvae_lr
        if not (is_finite_real(v) and v > 0):
            raise ConfigError(f"TrainConfig.cvae_lr must be a finite number > 0, got {v!r}")
        for n in ("cvae_max_seconds", "rnn_max_seconds"):  # inf: no time cap (the fits take it)
            v = getattr(self, n)
            if not (is_real(v) and v > 0):
                raise ConfigError(f"TrainConfig.{n} must be a number of seconds > 0 (inf: no cap), got {v!r}")
        if self.max_samples is not None:
            _check_int(self, "max_samples", MIN_TRAIN_SAMPLES)
        if not isinstance(self.dbn, DBNConfig):
            raise ConfigError(f"TrainConfig.dbn must be a DBNConfig, got {self.dbn!r}")
        if self.calibration is not None and not isinstance(self.calibration, CalibrationConfig):
            raise ConfigError(f"TrainConfig.calibration must be a CalibrationConfig or None, got {self.calibration!r}")

    @classmethod
    def quick(cls) -> TrainConfig:
        """A small configuration (tests, smoke runs): seconds, not minutes."""
        return cls(num_inducing=40, num_inducing_ss=20, hyper_subset=400, gp_max_rounds=3, exact_subset=0,
                   cvae_lr=1e-3, cvae_max_epochs=40, cvae_patience=10, cvae_max_seconds=20.0, rnn_window=8, rnn_hidden=8,
                   rnn_max_epochs=2, rnn_max_seconds=20.0, max_samples=1500,
                   calibration=CalibrationConfig.quick())

    def to_json(self) -> dict:
        d = dict(self.__dict__)
        d["dbn"] = self.dbn.to_json()
        d["calibration"] = None if self.calibration is None else dict(self.calibration.__dict__)
        return d


def _check_int(cfg, name: str, lo: int, hi: int | None = None) -> None:
    v = getattr(cfg, name)
    n = as_int(v)
    if not (n is not None and n >= lo and (hi is None or n <= hi)):
        rng = f">= {lo}" if hi is None else f"in {lo} … {hi}"
        raise ConfigError(f"{type(cfg).__name__}.{name} must be an integer {rng}, got {v!r}")
    object.__setattr__(cfg, name, n)  # an integral float (1e3) or numpy integer is stored as an int


def _as_list(v) -> list | None:
    """A 1-D collection as a list: a list/tuple, a 1-D numpy array or tensor, a set, dict keys or
    another iterable; None for a string, a scalar or a multi-dimensional array."""
    if isinstance(v, str | bytes):
        return None
    v = to_numpy(v)
    if isinstance(v, np.ndarray):
        return v.tolist() if v.ndim == 1 else None
    try:
        return list(v)
    except TypeError:
        return None


def _check_methods(methods) -> tuple[str, ...]:
    """A non-empty sequence of distinct method names (a lone string is refused, not split into letters)."""
    names = _as_list(methods)
    if names is None:
        raise ConfigError(f"methods must be a sequence of method names such as ('gpr-ekf',), got {methods!r}")
    methods = names
    if not methods:
        raise ConfigError(f"methods is empty; name at least one of {', '.join(METHODS)}")
    for m in methods:
        if not isinstance(m, str) or m not in METHODS:
            raise ConfigError(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    if len(set(methods)) != len(methods):
        raise ConfigError(f"methods lists a method twice: {list(methods)}")
    return tuple(methods)


def _check_models(models) -> None:
    if not isinstance(models, SoftRobotModels):
        raise ConfigError(f"models must be a SoftRobotModels (load_models or train_models), got {models!r}"[:300])


def _check_progress(progress, what: str = "1 per unit of work") -> None:
    """``progress`` must be a callable or None; refused before any work (it is first called after some)."""
    check_callback(progress, takes=f"(called with {what})")


def _pf_seed(seed: int, k: int) -> int:
    """The particle filter's stream ``seed * 1000 + k`` (kept within a generator's 63-bit range)."""
    return (int(seed) * 1000 + k) % (MAX_SEED + 1)


def _gp_metrics(gp: GP, X: np.ndarray, Y: np.ndarray) -> dict:
    m, v = gp.predict(torch.as_tensor(X, dtype=torch.float64))
    m, v = m[:, 0].numpy(), v[:, 0].numpy()
    return {"rmse": float(np.sqrt(np.mean((m - Y) ** 2))),
            "nll": float(np.mean(0.5 * np.log(2 * math.pi * v) + 0.5 * (m - Y) ** 2 / v))}


def _fit_sparse_gp(name: str, X, Y, Xv, Yv, *, num_inducing: int, cfg: TrainConfig, seed: int) -> GP:
    """VFE hyperparameters on a subset, then conditioned on all of ``X`` (see the module docstring)."""
    rng = np.random.default_rng([seed, len(name)])
    n_sub = min(cfg.hyper_subset, X.shape[0])
    idx = rng.choice(X.shape[0], n_sub, replace=False)
    U = min(num_inducing, n_sub)
    t0 = time.perf_counter()
    nv = min(Xv.shape[0], 1500)
    vidx = rng.choice(Xv.shape[0], nv, replace=False)
    gp_sub = fit_gp(X[idx], Y[idx], kind="vfe", num_inducing=U, seed=seed, mean="constant",
                    validation=(Xv[vidx], Yv[vidx]), optimize_inducing=False, max_rounds=cfg.gp_max_rounds)
    params = build_params(X, Y, gp_sub.hyper, "vfe", gp_sub.params.support)
    seconds = time.perf_counter() - t0
    meta = {"experiment": EXPERIMENT, "role": name, "inputs": _GP_INPUTS[name], "output": _GP_OUTPUTS[name],
            "kind": "vfe", "num_inducing": U, "num_train": int(X.shape[0]), "hyper_subset": n_sub,
            "input_lower": X.min(0).tolist(), "input_upper": X.max(0).tolist(), "fit_seconds": seconds,
            "bayesense_version": __version__}
    gp = GP(params, gp_sub.hyper, meta=meta)
    gp.meta["validation"] = _gp_metrics(gp, Xv, Yv)
    return gp


def _exact_comparison(name: str, X, Y, Xv, Yv, n: int, seed: int) -> dict:
    rng = np.random.default_rng([seed, 7, len(name)])
    idx = rng.choice(X.shape[0], min(n, X.shape[0]), replace=False)
    vidx = rng.choice(Xv.shape[0], min(Xv.shape[0], 1500), replace=False)
    t0 = time.perf_counter()
    gp = fit_gp(X[idx], Y[idx], kind="exact", seed=seed, mean="constant", validation=(Xv[vidx], Yv[vidx]),
                max_rounds=10)
    out = _gp_metrics(gp, Xv, Yv)
    out.update(num_train=int(idx.size), fit_seconds=time.perf_counter() - t0)
    return out


def train_models(seed: int = 0, config: TrainConfig | None = None,
                 progress: Callable[[str], None] | None = None, *, data: TrainingData | None = None) -> SoftRobotModels:
    """Fit every model on a training record (``bayesense softrobot train [--data FILE]``).

    Args:
        seed: seeds the subsets and every model's initialization, and — without ``data`` — the
            rig's training run.
        config: sizes and budgets; default :class:`TrainConfig` (paper scale).
        progress: called with a short description as each of the :data:`TRAIN_STAGES` starts.
        data: the training and validation records (:func:`~bayesense.experiments.softrobot_data.read_training_log`
            for a user's log); default: collected on the simulated rig
            (:func:`~bayesense.experiments.softrobot_data.simulated_training_data` with ``seed``).
            Both go through the same fitting; the DBN calibration (:func:`calibrate_dbn`) runs
            the simulated rig, so it is done for simulator data only: models trained from a file
            keep ``config.dbn`` (the defaults are the shipped calibration's choice), and
            ``info["calibration"]`` says so.

    Returns:
        :class:`SoftRobotModels` with ``info`` holding timings and held-out accuracies.
    """
    cfg = TrainConfig() if config is None else config
    _check_progress(progress, "a short description of each stage")
    say = progress or (lambda s: None)
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise ConfigError(f"seed must be an integer, got {seed!r}")
    check_seed(seed)
    if not isinstance(cfg, TrainConfig):
        raise ConfigError(f"config must be a TrainConfig, got {config!r}")
    if data is not None and not isinstance(data, TrainingData):
        raise ConfigError(f"data must be a TrainingData (softrobot_data.read_training_log), got {data!r}"[:300])
    t_all = time.perf_counter()
    if data is None:
        say("collecting training data on the rig")
        data = simulated_training_data(int(seed))
    else:
        say(f"training data from {data.source.get('path', data.source.get('kind'))}")
    train, valid = data.train, data.valid
    if cfg.max_samples is not None:
        train = train.segment(0, min(len(train), int(cfg.max_samples)))
        valid = valid.segment(0, min(len(valid), max(int(cfg.max_samples) // 4, 200)))
    for col, unit in (("pressure_kpa", "kPa"), ("sensor_v", "V"), ("camera_deg", "deg")):
        a = getattr(train, col)
        if float(np.ptp(a)) <= 0:  # nothing to learn from, and no range to check later inputs against
            raise InsufficientDataError(f"the training data's {col} column is constant ({a[0]:g} {unit}) over its "
                                        f"{len(train)} training rows; the models need it to vary")
    # regression calibration of the sensor models' noisy angle inputs (errors in variables)
    cam_sd = camera_noise_sd(train.camera_deg)
    xs_train, den = denoise_labels(train.camera_deg, cam_sd)
    xs_valid = denoise_labels(valid.camera_deg, cam_sd, widths=(den["width_samples"],))[0]
    P, V = training_pairs(train, xs_train), training_pairs(valid, xs_valid)
    # the simulated regulator's full range; a file's: the pressures it was trained on
    p_range = ([P_MIN_KPA, P_MAX_KPA] if data.from_simulator
               else [float(np.min(train.pressure_kpa)), float(np.max(train.pressure_kpa))])
    info: dict = {"seed": int(seed), "num_train": len(train), "num_valid": len(valid),
                  "train_config": cfg.to_json(), "bayesense_version": __version__, "data": data.source,
                  "sample_rate_hz": 1.0 / float(train.dt_s),
                  "pressure_range_kpa": p_range,
                  "angle_range_deg": [float(train.camera_deg.min()), float(train.camera_deg.max())],
                  "sensor_range_v": [float(train.sensor_v.min()), float(train.sensor_v.max())],
                  "seconds": {}, "gp_validation": {}, "camera_sd_deg_train": cam_sd, "label_denoising": den}

    gps = {}
    t_gp = time.perf_counter()
    for name in ("actuator", "sensor", "ss_transition", "ss_sensor"):
        say(f"fitting the {name} GP")
        U = cfg.num_inducing if name in ("actuator", "sensor") else cfg.num_inducing_ss
        gps[name] = _fit_sparse_gp(name, *P[name], *V[name], num_inducing=U, cfg=cfg, seed=int(seed))
        info["gp_validation"][name] = {"sparse": dict(gps[name].meta["validation"], kind="vfe", num_inducing=U,
                                                      num_train=int(P[name][0].shape[0]),
                                                      fit_seconds=gps[name].meta["fit_seconds"])}
    info["seconds"]["gps"] = time.perf_counter() - t_gp
    if cfg.exact_subset > 0:
        t_ex = time.perf_counter()
        for name in ("actuator", "sensor"):
            say(f"exact-GP comparison for the {name} ({cfg.exact_subset} points)")
            info["gp_validation"][name]["exact_subset"] = _exact_comparison(
                name, *P[name], *V[name], cfg.exact_subset, int(seed))
        info["seconds"]["exact_comparison"] = time.perf_counter() - t_ex
    else:
        say("exact-GP comparison skipped")
        say("exact-GP comparison skipped")

    cvaes = {}
    t_cv = time.perf_counter()
    for name, col in (("actuator", 0), ("sensor", 2)):
        say(f"training the {name} CVAE")
        X, Y = P[name]
        Xv, Yv = V[name]
        # the increment of the target over its own past value (x_t for the actuator, y_{t-1} for the sensor)
        T, Tv = (Y - X[:, col])[:, None], (Yv - Xv[:, col])[:, None]
        cvaes[name] = fit_cvae(X, T, Xv, Tv, seed=int(seed), lr=cfg.cvae_lr,
                               max_epochs=cfg.cvae_max_epochs, patience=cfg.cvae_patience,
                               max_seconds=cfg.cvae_max_seconds)
        cvaes[name].meta = {"experiment": EXPERIMENT, "role": name}
    info["seconds"]["cvaes"] = time.perf_counter() - t_cv
    info["cvae_validation"] = {k: {"best_val_elbo": m.fit_info.best_val_elbo, "epochs": m.fit_info.epochs_run,
                                   "best_epoch": m.fit_info.best_epoch, "stop": m.fit_info.stop_reason,
                                   "seconds": m.fit_info.seconds} for k, m in cvaes.items()}

    say("fitting PolyFit")
    pf = fit_polyfit(*P["polyfit"], u_val=V["polyfit"][0], x_val=V["polyfit"][1])
    say("training the RNN")
    t_rnn = time.perf_counter()
    rnn = fit_rnn(train.pressure_kpa, train.camera_deg, valid.pressure_kpa, valid.camera_deg, seed=int(seed),
                  window=cfg.rnn_window, hidden=cfg.rnn_hidden, max_epochs=cfg.rnn_max_epochs,
                  max_seconds=cfg.rnn_max_seconds)
    info["seconds"]["rnn"] = time.perf_counter() - t_rnn
    info["baseline_validation"] = {"polyfit": {"degree": pf.degree, "rmse": pf.valid_rmse},
                                   "rnn": {"window": rnn.config.window, "rmse": rnn.fit_info.best_valid_rmse}}
    models = SoftRobotModels(gps["actuator"], gps["sensor"], gps["ss_transition"], gps["ss_sensor"],
                             cvaes["actuator"], cvaes["sensor"], pf, rnn, cfg.dbn, info, cvae_target="increment")
    if cfg.calibration is not None and not data.from_simulator:
        say("calibration skipped (it runs the simulated rig; trained from a file)")
        info["calibration"] = {"skipped": "trained from a file: calibrate_dbn runs the simulated rig, so the "
                                          "models keep TrainConfig.dbn", "dbn_config": cfg.dbn.to_json()}
    elif cfg.calibration is not None:
        say("calibrating the DBN filters on calibration runs")
        t_cal = time.perf_counter()
        models.dbn_config, info["calibration"] = calibrate_dbn(models, int(seed) + 1, cfg.calibration,
                                                               camera_sd_deg=info["camera_sd_deg_train"])
        info["seconds"]["calibration"] = time.perf_counter() - t_cal
    else:
        say("calibration skipped")
    info["seconds"]["total"] = time.perf_counter() - t_all
    return models


# ------------------------------------------------------------------------------------------------
# model files
# ------------------------------------------------------------------------------------------------
def user_model_dir() -> Path:
    """The user cache folder: ``$BAYESENSE_CACHE/softrobot`` (default ``~/.cache/bayesense/softrobot``)."""
    return Path(os.environ.get("BAYESENSE_CACHE", Path.home() / ".cache" / "bayesense")) / EXPERIMENT


def packaged_model_dir() -> Path:
    """Where the shipped default models live inside the package."""
    return Path(__file__).resolve().parent.parent / "assets" / EXPERIMENT


def default_model_dir() -> Path:
    """Models the commands use without ``--model``.

    Your own models in the user cache (written by ``bayesense softrobot train`` without ``--out``)
    if present, else the models shipped in the package, else the user cache (trained there on
    first use).
    """
    user = user_model_dir()
    if (user / MANIFEST).exists():
        return user
    p = packaged_model_dir()
    return p if (p / MANIFEST).exists() else user


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def check_models_output(out_dir, inputs=(), option: str = "--out") -> Path:
    """Validate a model folder before training: new, or holding bayesense's files under the names
    :func:`save_models` writes (which it replaces; other files in the folder stay). A folder
    holding a viscosity sensor model (``model.safetensors``) is refused: the two would mix."""
    from ..errors import OutputPathError
    from ..outputs import check_output_dir, is_bayesense_model
    from .viscosity import is_viscosity_model_file

    visc = Path(out_dir) / "model.safetensors"
    if str(out_dir).strip() and visc.is_file() and visc.stat().st_size > 0 and is_viscosity_model_file(visc):
        raise OutputPathError(f"{option} {out_dir}: holds a viscosity sensor model (model.safetensors); soft-robot "
                              "models need a folder of their own, not mixed with it; give another folder")

    def manifest_ok(f: Path) -> bool:
        try:
            return json.loads(f.read_text(encoding="utf-8")).get("format") == MODELS_FORMAT
        except (OSError, ValueError, AttributeError):
            return False

    return check_output_dir(out_dir, option, {MANIFEST: manifest_ok, **{n: is_bayesense_model for n in _FILES.values()}},
                            inputs)


def _cvae_metas(models: SoftRobotModels) -> dict[str, dict]:
    """Each CVAE's ``meta`` stamped with the role of its slot (``"actuator"``/``"sensor"``), so that
    loading can tell a swapped file (the two have the same sizes). The models are not changed.

    Raises:
        ConfigError: a CVAE already stamped with the other role (the two are swapped), one object
            in both slots, or a ``meta`` that is not a dict.
    """
    if models.actuator_cvae is models.sensor_cvae:
        raise ConfigError("models.actuator_cvae and models.sensor_cvae are the same CVAE object; each role needs its own")
    out = {}
    for slot in ("actuator_cvae", "sensor_cvae"):
        role = slot.removesuffix("_cvae")
        meta = getattr(getattr(models, slot), "meta", {})
        if not isinstance(meta, dict):
            raise ConfigError(f"models.{slot}.meta must be a dict of JSON values, got {type(meta).__name__}")
        got = meta.get("role", role)
        if got != role:
            raise ConfigError(f"models.{slot} is the {got!r} CVAE; it must be the {role!r} one (the two are swapped)")
        out[slot] = {**meta, "experiment": EXPERIMENT, "role": role}
    return out


def save_models(models: SoftRobotModels, out_dir) -> Path:
    """Write every model into ``out_dir`` (safetensors + JSON, never pickle) and a manifest ``models.json``.

    Atomic as far as the file system allows: everything is written into a temporary folder first
    (inside ``out_dir`` when it exists, so on its file system; else beside it), so a failure leaves
    ``out_dir`` as it was (or absent). A new folder is then renamed into place; into an existing
    one (other files in it are kept) the model files go in one by one (links written through,
    modes kept: :func:`bayesense.outputs.install`) and the new manifest last. A folder is a model
    folder with its manifest, whose checksums :func:`load_models` verifies, so a failure between
    the two leaves a folder that loading refuses as corrupt rather than a mix of two model sets.
    """
    import shutil
    import tempfile

    from ..io import is_write_failure, make_folders, remove_folders, write_failure
    from ..outputs import install

    _check_models(models)
    metas = _cvae_metas(models)
    out = check_models_output(out_dir, option="model folder")
    exists = out.is_dir()
    parent = out.parent if str(out.parent) else Path(".")
    created = [] if exists else make_folders(parent)
    stage = None
    ok = False
    try:
        stage = Path(tempfile.mkdtemp(dir=out if exists else parent, prefix=f".tmp-{out.name}-"))
        os.chmod(stage, 0o755)  # mkdtemp creates 0700; model folders are meant to be shared
        save(models.actuator_gp, stage / _FILES["actuator_gp"])
        save(models.sensor_gp, stage / _FILES["sensor_gp"])
        save(models.ss_transition_gp, stage / _FILES["ss_transition_gp"])
        save(models.ss_sensor_gp, stage / _FILES["ss_sensor_gp"])
        for k, meta in metas.items():
            save_cvae(getattr(models, k), stage / _FILES[k], meta=meta)
        save_polyfit(models.polyfit, stage / _FILES["polyfit"])
        save_rnn(models.rnn, stage / _FILES["rnn"])
        manifest = {"format": MODELS_FORMAT, "format_version": MODELS_FORMAT_VERSION, "experiment": EXPERIMENT,
                    "files": {k: {"name": v, "sha256": _sha256(stage / v)} for k, v in _FILES.items()},
                    "dbn_config": models.dbn_config.to_json(), "cvae_target": models.cvae_target, "info": models.info}
        (stage / MANIFEST).write_text(json.dumps(manifest, indent=2, default=float), encoding="utf-8")
        for f in stage.iterdir():
            os.chmod(f, 0o644)
        if not exists:
            stage.rename(out)
        else:
            for name in [*_FILES.values(), MANIFEST]:
                install(stage / name, out / name)
        ok = True
    except OSError as exc:  # a full disk, say: one line naming the model folder
        if not is_write_failure(exc):
            raise
        raise write_failure(out, exc) from exc
    finally:
        if stage is not None and stage.exists():
            shutil.rmtree(stage, ignore_errors=True)
        if not ok:
            remove_folders(created)
    return out


def _load_dir(d: Path) -> SoftRobotModels:
    mpath = d / MANIFEST
    if not d.exists():
        raise ModelFileError(f"no model folder at {d}; train one with `bayesense softrobot train --out {d}`")
    if not mpath.exists():
        raise ModelFileError(f"{d} holds no {MANIFEST}; it is not a soft-robot model folder "
                             f"(train one with `bayesense softrobot train --out {d}`)")
    if not mpath.is_file():
        raise ModelFileError(f"{mpath} is not a file; it is not a soft-robot model folder")
    try:
        manifest = json.loads(mpath.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ModelFileError(f"{mpath} is not valid JSON ({exc})") from exc
    if not isinstance(manifest, dict) or manifest.get("format") != MODELS_FORMAT:
        raise ModelFileError(f"{mpath} is not a soft-robot model manifest (format {MODELS_FORMAT!r})")
    ver = manifest.get("format_version")
    if not is_int(ver) or not 1 <= ver <= MODELS_FORMAT_VERSION:
        raise ModelFileError(f"{mpath} has format version {ver!r}; this bayesense reads 1..{MODELS_FORMAT_VERSION}")
    if manifest.get("experiment", EXPERIMENT) != EXPERIMENT:
        raise ModelFileError(f"{mpath} is for experiment {manifest.get('experiment')!r}, expected {EXPERIMENT!r}")
    files = manifest.get("files") or {}
    if not isinstance(files, dict):
        raise ModelFileError(f"{mpath}: 'files' must be an object mapping each model to its file, got {files!r}"[:300])
    paths = {}
    for k, default in _FILES.items():
        entry = files.get(k) or {"name": default}
        name = entry.get("name", default) if isinstance(entry, dict) else None
        if not (isinstance(name, str) and name and Path(name).name == name and name not in (".", "..")):
            raise ModelFileError(f"{mpath}: the entry of {k!r} must name a file inside the folder, got {entry!r}"[:300])
        p = d / name
        if not p.is_file():
            raise ModelFileError(f"{d}: model file {p.name} is missing; retrain with `bayesense softrobot train`")
        if "sha256" in entry and _sha256(p) != entry["sha256"]:
            raise ModelFileError(f"{p}: checksum does not match {MANIFEST}; the file is corrupt or was replaced")
        paths[k] = p
    try:
        dbn = manifest.get("dbn_config")
        cfg = DBNConfig.from_json({} if dbn is None else dbn)  # unknown keys and non-objects refused
    except (TypeError, ConfigError) as exc:
        raise ModelFileError(f"{mpath}: invalid dbn_config ({exc})") from exc
    info = _check_info(manifest.get("info") or {}, mpath)
    gps = {}
    for k, role in (("actuator_gp", "actuator"), ("sensor_gp", "sensor"), ("ss_transition_gp", "ss_transition"),
                    ("ss_sensor_gp", "ss_sensor")):
        gps[k] = load(paths[k], expect_experiment=EXPERIMENT)
        got = gps[k].meta.get("role", role)
        if got != role or gps[k].params.input_dim != len(_GP_INPUTS[role]):
            raise ModelFileError(f"{paths[k]} holds the {got!r} GP with {gps[k].params.input_dim} inputs; {k} must be the "
                                 f"{role!r} GP with inputs {_GP_INPUTS[role]} (a file of another role was put there)")
    cvaes = {k: load_cvae(paths[k]) for k in ("actuator_cvae", "sensor_cvae")}
    for k, c in cvaes.items():
        role = k.removesuffix("_cvae")
        got = c.meta.get("role", role)  # files written before the role was stamped carry none
        if got != role:
            raise ModelFileError(f"{paths[k]} holds the {got!r} CVAE; {k} must be the {role!r} CVAE "
                                 "(a file of another role was put there)")
        if (c.config.cond_dim, c.config.target_dim) != (3, 1):
            raise ModelFileError(f"{paths[k]}: a CVAE of {c.config.cond_dim} inputs and {c.config.target_dim} targets; "
                                 f"{k} must have 3 inputs and 1 target")
    return SoftRobotModels(
        **gps, **cvaes,
        polyfit=load_polyfit(paths["polyfit"]),
        rnn=load_rnn(paths["rnn"]),
        dbn_config=cfg,
        info=info,
        cvae_target=_cvae_target(manifest, mpath),
    )


def _check_info(info, mpath: Path) -> dict:
    """The manifest's training record: an object whose pressure range and rate, when given, are usable."""
    if not isinstance(info, dict):
        raise ModelFileError(f"{mpath}: 'info' must be an object, got {type(info).__name__}")
    r = info.get("pressure_range_kpa", [P_MIN_KPA, P_MAX_KPA])
    if not (isinstance(r, list | tuple) and len(r) == 2 and all(is_finite_real(v) for v in r)
            and 0 <= r[0] <= r[1]):
        raise ModelFileError(f"{mpath}: info.pressure_range_kpa must be [low, high] kPa with 0 <= low <= high, "
                             f"got {r!r}"[:300])
    v = info.get("sensor_range_v")
    if v is not None and not (isinstance(v, list | tuple) and len(v) == 2 and all(is_finite_real(a) for a in v)
                              and v[0] < v[1]):
        raise ModelFileError(f"{mpath}: info.sensor_range_v must be [low, high] V with low < high, got {v!r}"[:300])
    rate = info.get("sample_rate_hz", SAMPLE_RATE_HZ)
    if not (is_finite_real(rate) and rate > 0):
        raise ModelFileError(f"{mpath}: info.sample_rate_hz must be a finite rate > 0 Hz, got {rate!r}")
    return info


def _cvae_target(manifest: dict, mpath: Path) -> str:
    t = manifest.get("cvae_target", "increment")
    if t not in ("increment", "level"):
        raise ModelFileError(f"{mpath}: cvae_target must be 'increment' or 'level', got {t!r}")
    return t


def load_models(path=None, *, progress: Callable[[str], None] | None = None) -> SoftRobotModels:
    """Load the soft-robot models from a folder, or the default ones.

    Without ``path``: :func:`default_model_dir` (your own models in the user cache, else the ones
    shipped in ``bayesense/assets/softrobot``); if neither exists, :func:`train_models` runs once (paper scale, a few
    minutes; ``progress`` reports the stages) and its models are cached for every later call.

    Raises:
        ModelFileError: the folder is missing, incomplete, corrupt or for another experiment.
    """
    _check_progress(progress, "a short description of each training stage")
    if path is not None:
        if not isinstance(path, str | os.PathLike):
            raise ModelFileError(f"a model folder is a path (str or os.PathLike), got {type(path).__name__}: {path!r}"[:300])
        return _load_dir(Path(path))
    d = default_model_dir()
    if (d / MANIFEST).exists():
        return _load_dir(d)
    if progress is not None:
        progress(f"no default soft-robot models yet: training them once into {d} (first use only)")
    models = train_models(0, progress=progress)
    save_models(models, d)
    return models


# ------------------------------------------------------------------------------------------------
# user input
# ------------------------------------------------------------------------------------------------
def validate_nominal_pressure(p, offset_kpa: float = 0.0, trained_range=(P_MIN_KPA, P_MAX_KPA),
                              name: str = "pressure_kpa") -> np.ndarray:
    """Check a nominal pressure sequence before it is run: refuses (never clips) bad values.

    Requires a 1-D finite sequence of at least :data:`MIN_SAMPLES` samples within the trained
    range (0–75 kPa), and ``p + offset_kpa`` within the rig's 0–75 kPa.

    Raises:
        ShapeError, NonFiniteError, InsufficientDataError, OutOfDomainError.
    """
    p = real_array(p, name)
    u, _ = validate_record(p, np.zeros(np.shape(p)), min_len=MIN_SAMPLES)
    offset_kpa = real_scalar(offset_kpa, "offset_kpa")
    r = _as_list(trained_range)
    if not (r is not None and len(r) == 2 and all(is_real(v) and not math.isnan(v) for v in r) and r[0] <= r[1]):
        raise ConfigError(f"trained_range must be (low, high) kPa with low <= high, got {trained_range!r}")
    check_trained_range(u, r, name)
    if not math.isfinite(offset_kpa):
        raise OutOfDomainError(f"offset {offset_kpa} kPa is not finite")
    a = u + offset_kpa
    if a.min() < P_MIN_KPA or a.max() > P_MAX_KPA:
        raise OutOfDomainError(f"nominal pressure + offset spans [{a.min():.3g}, {a.max():.3g}] kPa; the rig's "
                               f"regulator accepts {P_MIN_KPA:g}-{P_MAX_KPA:g} kPa (lower the offset or the pressures)")
    return u


def read_pressure_csv(path) -> np.ndarray:
    """Read a nominal pressure sequence: a CSV with a column ``pressure_kpa``, one row per 25 Hz sample.

    An optional ``time_s`` column must step by 0.04 s. Bad cells raise with their row number.

    Raises:
        DataFileError: missing file/column, empty or non-numeric cells, NaN/inf.
        OutOfDomainError, InsufficientDataError: via :func:`validate_nominal_pressure` (negative,
            above 75 kPa, fewer than :data:`MIN_SAMPLES` rows).
    """
    from ..tables import check_rate, numeric_column, read_table, require_columns

    table = read_table(path)
    require_columns(table, ["pressure_kpa"], "nominal pressure in kPa, one row per 25 Hz sample")
    u = numeric_column(table, "pressure_kpa")
    check_rate(table, SAMPLE_RATE_HZ)
    bad = np.flatnonzero(u < 0)
    if bad.size:
        raise DataFileError(f"{path}: row {bad[0] + 1} column 'pressure_kpa' is {u[bad[0]]:g}; pressures must be >= 0 kPa")
    high = np.flatnonzero(u > P_MAX_KPA)
    if high.size:
        raise OutOfDomainError(f"{path}: row {high[0] + 1} column 'pressure_kpa' is {u[high[0]]:g} kPa, above the "
                               f"trained range {P_MIN_KPA:g}-{P_MAX_KPA:g} kPa (refused, not clipped)")
    if u.size < MIN_SAMPLES:
        raise InsufficientDataError(f"{path}: {u.size} rows; at least {MIN_SAMPLES} samples (0.4 s at 25 Hz) are needed")
    return u


# ------------------------------------------------------------------------------------------------
# calibration signals (never the paper's test signals)
# ------------------------------------------------------------------------------------------------
def calibration_signals(seed: int, n: int = 12, duration_s: float = 40.0,
                        max_offset_kpa: float = 5.0) -> dict[str, tuple[np.ndarray, float]]:
    """Random nominal sequences with random hidden offsets, for choosing the DBN filter settings.

    Families in turn: chirp (raised cosine, frequency swept 0.05-0.5 Hz, random amplitude), staircase
    (random step height and hold), random steps (random levels every 1-4 s, smoothed by nothing),
    and band-limited random (smoothed noise). Offsets are uniform in ``±max_offset_kpa`` for half
    of the runs and 0 for the rest; every sequence stays within the rig's range after the offset.
    Independent of :func:`~bayesense.sim.pneunet_data.test_signals`.

    Returns:
        ``{name: (nominal pressure (T,) kPa, offset kPa)}``.
    """
    seed = check_seed(seed)
    if as_int(n) is None or n < 1:
        raise ConfigError(f"n must be an integer >= 1, got {n!r}")
    n = as_int(n)
    if not (is_finite_real(duration_s) and MIN_SAMPLES / SAMPLE_RATE_HZ <= duration_s <= 3600.0):
        raise ConfigError(f"duration_s must be from {MIN_SAMPLES / SAMPLE_RATE_HZ:g} to 3600 s, got {duration_s!r}")
    if not (is_finite_real(max_offset_kpa) and 0 <= max_offset_kpa <= MAX_CAL_OFFSET_KPA):
        raise ConfigError(f"max_offset_kpa must be in 0 … {MAX_CAL_OFFSET_KPA:g} kPa, got {max_offset_kpa!r}")
    rng = np.random.default_rng([int(seed), 4242])
    T = int(round(duration_s * SAMPLE_RATE_HZ))
    t = np.arange(T) / SAMPLE_RATE_HZ
    out: dict[str, tuple[np.ndarray, float]] = {}
    for i in range(n):
        fam = ("chirp", "staircase", "steps", "smooth")[i % 4]
        off = float(rng.uniform(-max_offset_kpa, max_offset_kpa)) if i % 2 == 1 else 0.0
        lo, hi = max(0.0, -off) + 1.0, min(P_MAX_KPA, P_MAX_KPA - off) - 1.0
        if fam == "chirp":
            f0, f1 = 0.05, rng.uniform(0.2, 0.5)
            phase = 2 * np.pi * (f0 * t + 0.5 * (f1 - f0) * t**2 / duration_s)
            amp = rng.uniform(0.5, 1.0) * (hi - lo)
            u = lo + 0.5 * amp * (1 - np.cos(phase))
        elif fam == "staircase":
            hold = int(rng.uniform(2.0, 5.0) * SAMPLE_RATE_HZ)
            n_up = max(2, T // hold // 2)
            levels = np.linspace(lo, hi, n_up)
            seq = np.concatenate([levels, levels[::-1]])
            u = np.repeat(seq, hold)[:T]
            u = np.concatenate([u, np.full(T - u.size, seq[-1])]) if u.size < T else u
        elif fam == "steps":
            u = np.empty(T)
            k = 0
            while k < T:
                h = int(rng.uniform(1.0, 4.0) * SAMPLE_RATE_HZ)
                u[k:k + h] = rng.uniform(lo, hi)
                k += h
        else:
            from scipy.ndimage import gaussian_filter1d

            w = gaussian_filter1d(rng.standard_normal(T), sigma=rng.uniform(8, 30))
            w = (w - w.min()) / max(w.max() - w.min(), 1e-9)
            u = lo + w * (hi - lo)
        out[f"cal{i:02d}_{fam}"] = (np.clip(u, lo, hi), off)
    return out


def _labels(camera_deg, name: str = "camera_deg") -> np.ndarray:
    """Angle labels of one record: 1-D, finite, at least 3 samples."""
    x = real_array(camera_deg, name)
    if x.ndim != 1:
        raise ShapeError(f"{name} must be 1-D (T,), got shape {x.shape}")
    if x.size < 3:
        raise InsufficientDataError(f"{name} has {x.size} samples; at least 3 are needed")
    if not np.all(np.isfinite(x)):
        from ..errors import NonFiniteError

        raise NonFiniteError(f"{name} holds NaN/inf (first at index {int(np.flatnonzero(~np.isfinite(x))[0])})")
    return x


def camera_noise_sd(camera_deg) -> float:
    r"""Robust estimate of the camera-label noise sd from a record's labels alone (deg).

    For white label noise of sd σ the second differences have variance 6σ²; the true angle's
    second differences at 25 Hz are small except at steps, which the median absolute deviation
    ignores: :math:`\hat\sigma = 1.4826\,\mathrm{MAD}(\Delta^2 x)/\sqrt 6`.
    """
    d2 = np.diff(_labels(camera_deg), 2)
    return float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / math.sqrt(6.0))


@dataclass(frozen=True)
class CalibrationConfig:
    """The grids and the runs of :func:`calibrate_dbn`.

    Attributes:
        walks_kpa: candidate random-walk sds of the input-offset node (per step). Every grid is
            ordered from the most parsimonious candidate outwards (see :func:`calibrate_dbn`).
        noise_scales: candidate common scales of GPR+EKF's process and measurement noise (Q and R
            both multiplied: the gain barely moves, the covariance grows).
        jitters_deg: candidate roughening sds of VaI+PF.
        pf_noise_scales: candidate temperings of VaI+PF's sensor likelihood.
        runs: calibration runs (:func:`calibration_signals`). duration_s: their length.
    """

    walks_kpa: tuple[float, ...] = (0.0, 0.01, 0.02, 0.05, 0.1)
    noise_scales: tuple[float, ...] = (1.0, 1.5, 2.0, 3.0)
    jitters_deg: tuple[float, ...] = (0.0, 0.5, 1.0, 1.5, 2.0)
    pf_noise_scales: tuple[float, ...] = (1.0, 1.5, 2.0)
    runs: int = 8
    duration_s: float = 30.0

    def __post_init__(self) -> None:
        for n, lo, strict in (("walks_kpa", 0.0, False), ("noise_scales", 0.0, True), ("jitters_deg", 0.0, False),
                              ("pf_noise_scales", 0.0, True)):
            g = getattr(self, n)
            vals = _as_list(g)
            ok = bool(vals) and all(is_finite_real(v) and (v > lo if strict else v >= lo) for v in vals)
            if not ok:
                raise ConfigError(f"CalibrationConfig.{n} must be a non-empty tuple of finite numbers "
                                  f"{'>' if strict else '>='} {lo:g}, got {g!r}")
            object.__setattr__(self, n, tuple(vals))  # a numpy grid is stored as a tuple of floats
        _check_int(self, "runs", 1)
        v = self.duration_s
        if not (is_finite_real(v) and MIN_SAMPLES / SAMPLE_RATE_HZ <= v <= 3600.0):
            raise ConfigError(f"CalibrationConfig.duration_s must be from {MIN_SAMPLES / SAMPLE_RATE_HZ:g} to 3600 s, got {v!r}")

    @classmethod
    def quick(cls) -> CalibrationConfig:
        return cls(walks_kpa=(0.0, 0.02), noise_scales=(1.0, 2.0), jitters_deg=(0.0, 1.0), pf_noise_scales=(1.0,),
                   runs=2, duration_s=6.0)


def _log_score(est: Estimate, camera: np.ndarray, cam_var: float) -> float:
    v = est.var + cam_var
    return float(np.mean(-0.5 * np.log(2 * math.pi * v) - 0.5 * (camera - est.mean) ** 2 / v))


def calibrate_dbn(models: SoftRobotModels, seed: int, cfg: CalibrationConfig | None = None,
                  camera_sd_deg: float | None = None,
                  progress: Callable[[int], None] | None = None) -> tuple[DBNConfig, dict]:
    r"""Choose the DBN filters' disturbance and noise settings on calibration runs, never on the test signals.

    The lab runs the rig on random nominal sequences with random hidden offsets
    (:func:`calibration_signals`, seed ``seed``) and records the camera; each candidate setting is
    scored by the mean log predictive density of the *camera labels*,
    :math:`\log \mathcal N(x^{cam}_t;\ \hat x_t,\ \hat\sigma_t^2 + \sigma_c^2)` (a proper scoring
    rule: rewards accuracy and calibration), with :math:`\sigma_c` from :func:`camera_noise_sd`.
    Coordinate-wise, in this order: the offset node's random walk (GPR+EKF), a common scale of
    GPR+EKF's Q and R; then, with that walk, VaI+PF's roughening and the tempering of its sensor
    likelihood. The grids start from "as learned" (scale 1, no roughening) and each choice follows
    the one-standard-error rule: the most parsimonious candidate within one paired standard error
    (over the runs) of the best score.

    Returns:
        ``(DBNConfig, report)``; the report holds every score and, for information only, the
        truth-based nRMSE and coverage of each candidate on the calibration runs.
    """
    _check_models(models)
    seed = check_seed(seed)
    cfg = CalibrationConfig() if cfg is None else cfg
    if not isinstance(cfg, CalibrationConfig):
        raise ConfigError(f"cfg must be a CalibrationConfig, got {cfg!r}")
    if camera_sd_deg is not None and not (is_finite_real(camera_sd_deg) and camera_sd_deg > 0):
        raise ConfigError(f"camera_sd_deg must be a finite sd > 0 deg (or None: estimated), got {camera_sd_deg!r}")
    _check_progress(progress, "1 after every calibration run")
    adv = progress or (lambda n=1: None)
    signals = calibration_signals(seed, n=cfg.runs, duration_s=cfg.duration_s)
    # start from the models as learned (whatever an earlier calibration chose is not reused)
    base = replace(models.dbn_config, process_noise_scale=1.0, sensor_noise_scale=1.0, pf_jitter_deg=0.0,
                   pf_sensor_noise_scale=1.0)
    runs = [run(u, off, seed=np.random.default_rng([int(seed), 77, i])) for i, (u, off) in enumerate(signals.values())]
    cam_sd = camera_sd_deg if camera_sd_deg is not None else float(np.median([camera_noise_sd(r.camera_deg) for r in runs]))

    def score(method: str, dbn: DBNConfig) -> dict:
        ls, nr, cov = [], [], []
        for i, r in enumerate(runs):
            est = make_estimator(method, models, seed=int(seed) * 1000 + i, config=dbn).run(r.pressure_kpa, r.sensor_v)
            ls.append(_log_score(est, r.camera_deg, cam_sd**2))
            nr.append(100.0 * float(nrmse(est.mean, r.truth.angle_deg)))
            cov.append(_coverage(est, r.truth.angle_deg))
            adv(1)
        return {"log_score": float(np.mean(ls)), "log_score_runs": [float(v) for v in ls],
                "nrmse_pct_truth": float(np.mean(nr)), "coverage_95_truth": float(np.mean(cov))}

    def best(table: dict, grid) -> float:
        """One-standard-error rule (Breiman et al. 1984): the most parsimonious candidate (the grids
        are ordered from "as learned" outwards) whose mean score is within one paired standard
        error of the best one's."""
        top = max(grid, key=lambda v: table[str(v)]["log_score"])
        top_runs = np.asarray(table[str(top)]["log_score_runs"])
        for v in grid:
            d = top_runs - np.asarray(table[str(v)]["log_score_runs"])  # paired over the runs
            se = float(d.std(ddof=1) / math.sqrt(d.size)) if d.size > 1 else 0.0
            if float(d.mean()) <= se:
                return v
        return top

    report: dict = {"camera_sd_deg": cam_sd, "runs": len(runs), "duration_s": cfg.duration_s,
                    "signals": list(signals), "gpr-ekf": {"walk": {}, "noise_scale": {}},
                    "vai-pf": {"jitter": {}, "noise_scale": {}}}
    with _OneThread():
        e, p = report["gpr-ekf"], report["vai-pf"]
        for w in cfg.walks_kpa:
            e["walk"][str(w)] = score("gpr-ekf", replace(base, offset_walk_sd_kpa=float(w)))
        w = best(e["walk"], cfg.walks_kpa)
        for k in cfg.noise_scales:
            e["noise_scale"][str(k)] = score("gpr-ekf", replace(base, offset_walk_sd_kpa=float(w),
                                                                  process_noise_scale=float(k),
                                                                  sensor_noise_scale=float(k)))
        k = best(e["noise_scale"], cfg.noise_scales)
        for j in cfg.jitters_deg:
            p["jitter"][str(j)] = score("vai-pf", replace(base, offset_walk_sd_kpa=float(w), pf_jitter_deg=float(j)))
        j = best(p["jitter"], cfg.jitters_deg)
        for kp in cfg.pf_noise_scales:
            p["noise_scale"][str(kp)] = score("vai-pf", replace(base, offset_walk_sd_kpa=float(w), pf_jitter_deg=float(j),
                                                                 pf_sensor_noise_scale=float(kp)))
        kp = best(p["noise_scale"], cfg.pf_noise_scales)
    chosen = replace(base, offset_walk_sd_kpa=float(w), process_noise_scale=float(k), sensor_noise_scale=float(k),
                     pf_jitter_deg=float(j), pf_sensor_noise_scale=float(kp))
    report["chosen"] = {"offset_walk_sd_kpa": float(w), "noise_scale": float(k), "pf_jitter_deg": float(j),
                        "pf_sensor_noise_scale": float(kp)}
    return chosen, report


# ------------------------------------------------------------------------------------------------
# evaluation
# ------------------------------------------------------------------------------------------------
@dataclass
class SignalResult:
    """One method on one signal and seed.

    Attributes:
        nrmse_pct: nRMSE (Eq. 32) in %. coverage_95: fraction of steps whose 95 % interval holds
        the true angle (``None`` without uncertainty). step_ms_median: median streaming step (ms).
        estimate: the :class:`Estimate` (kept only when asked).
    """

    nrmse_pct: float
    coverage_95: float | None
    step_ms_median: float
    estimate: Estimate | None = None


def _coverage(est: Estimate, truth: np.ndarray) -> float | None:
    if est.var is None:
        return None
    sd = np.sqrt(np.maximum(est.var, 0.0))
    return float(np.mean(np.abs(est.mean - truth) <= 1.959964 * sd))


class _OneThread:
    """Run torch on one thread inside the block (latencies are per core, SPEC §4); restore after."""

    def __enter__(self):
        self.n = torch.get_num_threads()
        torch.set_num_threads(1)

    def __exit__(self, *exc):
        torch.set_num_threads(self.n)


def evaluate(models: SoftRobotModels, signals: dict[str, tuple[np.ndarray, float]], methods: Sequence[str] = METHODS,
             seeds: Sequence[int] = (0,), *, keep: bool = False, config: DBNConfig | None = None,
             progress: Callable[[int], None] | None = None) -> dict:
    """Run the rig on every signal and seed and estimate with every method.

    Args:
        models: trained models.
        signals: ``{name: (nominal pressure (T,) kPa, hidden offset kPa)}``.
        methods: estimator names (:data:`METHODS`).
        seeds: one rig run per seed and signal (rig seed ``[seed, signal index]``; the PF's seed
            is derived from the same pair).
        keep: keep the estimates and the runs (for figures).
        config: DBN filter settings (default: the models').
        progress: called with 1 after every (signal, seed, method).

    Returns:
        ``{"results": {method: {signal: [SignalResult per seed]}}, "runs": {signal: [Run per seed]}}``
        (``runs`` only with ``keep``).
    """
    _check_models(models)
    methods = _check_methods(methods)
    if not isinstance(signals, dict) or not signals:
        raise ConfigError(f"signals must be a non-empty dict {{name: (pressure (T,) kPa, offset kPa)}}, got {signals!r}"[:300])
    for sname, sig in signals.items():
        if not (isinstance(sig, tuple | list) and len(sig) == 2):
            raise ShapeError(f"signal {sname!r} must be a pair (nominal pressure (T,) kPa, hidden offset kPa)")
    seed_list = _as_list(seeds)
    if not seed_list:
        raise ConfigError(f"seeds must be a non-empty sequence of integers, got {seeds!r}")
    seeds = [check_seed(sd) for sd in seed_list]
    if config is not None and not isinstance(config, DBNConfig):
        raise ConfigError(f"config must be a DBNConfig or None (the models' own), got {config!r}")
    _check_progress(progress, "1 after every (signal, seed, method)")
    adv = progress or (lambda n=1: None)
    results: dict = {m: {s: [] for s in signals} for m in methods}
    runs: dict = {s: [] for s in signals}
    for sname, (u, offset) in signals.items():  # refuse bad input before any work
        validate_nominal_pressure(u, offset, models.pressure_range_kpa, name=sname)
    with _OneThread():
        _evaluate_into(models, signals, methods, seeds, keep, config, adv, results, runs)
    out = {"results": results}
    if keep:
        out["runs"] = runs
    return out


def _evaluate_into(models, signals, methods, seeds, keep, config, adv, results, runs) -> None:
    for si, (sname, (u, offset)) in enumerate(signals.items()):
        u = validate_nominal_pressure(u, offset, models.pressure_range_kpa, name=sname)
        for seed in seeds:
            rec = run(u, offset, seed=np.random.default_rng([int(seed), si]))
            truth = rec.truth.angle_deg
            if keep:
                runs[sname].append(rec)
            ests = run_methods(models, rec.pressure_kpa, rec.sensor_v, methods, _pf_seed(seed, si),
                               config=config, progress=adv)
            for m, e in ests.items():
                results[m][sname].append(SignalResult(100.0 * float(nrmse(e.mean, truth)), _coverage(e, truth),
                                                      float(np.median(e.step_ms)), e if keep else None))


def run_methods(models: SoftRobotModels, pressure_kpa, sensor_v, methods: Sequence[str] = METHODS, seed: int = 0, *,
                config: DBNConfig | None = None, progress: Callable[[int], None] | None = None) -> dict[str, Estimate]:
    """Every method on one record (the common path of :func:`evaluate` and :func:`filter_log`).

    Args:
        pressure_kpa, sensor_v: ``(T,)`` nominal pressure (kPa) and sensor voltage (V).
        methods: estimator names. seed: the particle filter's random stream.
        config: DBN filter settings (default: the models'). progress: called with 1 per method.

    Returns:
        ``{method: Estimate}`` in the order of ``methods``.

    Raises:
        OutOfDomainError: a pressure outside the models' trained range (refused, not clipped, as
        :func:`evaluate`, :func:`filter_log` and ``SoftRobotEstimator.step`` refuse it), or a
        sensor voltage outside :attr:`SoftRobotModels.sensor_domain_v`.
        ShapeError / NonFiniteError / ConfigError: a malformed record or option (a ``config`` that
        is not a DBNConfig, a ``progress`` that is not callable), all before the first method runs.
    """
    _check_models(models)
    methods = _check_methods(methods)
    seed = check_seed(seed)
    validate_record(pressure_kpa, sensor_v)
    if config is not None and not isinstance(config, DBNConfig):
        raise ConfigError(f"config must be a DBNConfig or None (the models' own), got {config!r}")
    _check_progress(progress, "1 after every method")
    # the trained pressure range and the sensor domain: each estimator's run() checks them (make_estimator
    # gives it the models' ranges), before its first step
    adv = progress or (lambda n=1: None)
    out = {}
    for m in methods:
        out[m] = make_estimator(m, models, seed=int(seed), config=config).run(pressure_kpa, sensor_v)
        adv(1)
    return out


# ------------------------------------------------------------------------------------------------
# filtering a user's log
# ------------------------------------------------------------------------------------------------
@dataclass
class LogFilterResult:
    """Estimates of every method on one log (:func:`filter_log`).

    Attributes:
        record: the log. estimates: ``{method: Estimate}`` (per-step mean, variance, step time).
        metrics: ``{method: {"nrmse_pct", "coverage_95", "step_ms_median"}}``; the first two are
            against the log's angle column (``None`` without one; ``coverage_95`` also ``None`` for
            estimators without uncertainty).
        seed: the seed given (the particle filter's stream is ``seed * 1000``, the one
            :func:`evaluate` gives the first signal).
    """

    record: Record
    estimates: dict[str, Estimate]
    metrics: dict[str, dict]
    seed: int


def filter_log(models: SoftRobotModels, record: Record, methods: Sequence[str] = METHODS, seed: int = 0, *,
               progress: Callable[[int], None] | None = None) -> LogFilterResult:
    """Estimate the angle of a logged record from its pressure and sensor columns alone.

    The angle column, when the record has one, is used only to score the estimates (nRMSE, Eq. 32,
    and the 95 %-interval coverage). The record must be at the models' rate and within their
    trained pressure range (:func:`~bayesense.experiments.softrobot_data.read_log` then
    :func:`~bayesense.experiments.softrobot_data.check_pressure_range` name the row at fault).

    Raises:
        ConfigError: unknown method, a log at another rate than the models'.
        DataFileError: pressures outside the trained range, sensor voltages outside
            :attr:`SoftRobotModels.sensor_domain_v`; a constant angle column (nRMSE undefined).
    """
    from .softrobot_data import check_pressure_range, check_sensor_column, require_rate_match

    _check_models(models)
    methods = _check_methods(methods)
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise ConfigError(f"seed must be an integer, got {seed!r}")
    check_seed(seed)
    if not isinstance(record, Record):
        raise ConfigError(f"record must be a softrobot_data.Record (read_log), got {type(record).__name__}")
    _check_progress(progress, "1 after every method")
    require_rate_match(record, models.info.get("sample_rate_hz", SAMPLE_RATE_HZ))
    check_pressure_range(record, *models.pressure_range_kpa)
    check_sensor_column(record, models.sensor_domain_v)
    u, y = validate_record(record.pressure_kpa, record.sensor_v, min_len=MIN_SAMPLES)
    ref = record.camera_deg
    if ref is not None and ref.shape != u.shape:
        raise ShapeError(f"the angle column has {ref.size} samples but the record has {u.size}")
    if ref is not None and not np.all(np.isfinite(ref)):
        raise DataFileError(f"{record.where(int(np.flatnonzero(~np.isfinite(ref))[0]))}: the angle column holds NaN/inf")
    if ref is not None and float(np.ptp(ref)) <= 0:
        where = f"{record.path}: " if record.path is not None else ""
        raise DataFileError(f"{where}the angle column is constant ({ref[0]:g} deg); nRMSE against it is undefined "
                            "(leave the column out to get the estimates only)")
    with _OneThread():
        ests = run_methods(models, u, y, methods, _pf_seed(seed, 0), progress=progress)
    metrics = {}
    for m, e in ests.items():
        metrics[m] = {"nrmse_pct": None if ref is None else 100.0 * float(nrmse(e.mean, ref)),
                      "coverage_95": None if ref is None else _coverage(e, ref),
                      "step_ms_median": float(np.median(e.step_ms))}
    return LogFilterResult(record, ests, metrics, int(seed))


def log_filter_payload(res: LogFilterResult, model: str, columns: dict | None = None) -> dict:
    """The JSON of ``filter --data``: the log, and per method the scores and the per-step estimates.

    Schema: ``methods.<name>.{nrmse_pct, coverage_95, step_ms_median, mean_deg: [T], var_deg2: [T] | null}``,
    ``data.{path, rows, rate_hz, columns, reference}``, ``time_s: [T]``, ``seed``, ``model``.
    """
    rec = res.record
    methods = {}
    for m, e in res.estimates.items():
        methods[m] = dict(res.metrics[m], mean_deg=[float(v) for v in e.mean],
                          var_deg2=None if e.var is None else [float(v) for v in e.var])
    return {"result": SOFTROBOT_FILTER, "experiment": EXPERIMENT, "mode": "log", "seed": res.seed, "model": model,
            "data": {"path": None if rec.path is None else str(rec.path), "rows": len(rec), "rate_hz": rec.rate_hz,
                     "columns": columns, "reference": None if rec.camera_deg is None else "angle column"},
            "time_s": [float(t) for t in rec.time_s], "methods": methods}


def log_filter_columns(res: LogFilterResult) -> dict[str, np.ndarray]:
    """The per-step CSV of ``filter --data``: ``time_s, pressure_kpa, sensor_v[, angle_deg]``, then
    ``<method>_mean_deg`` and, for estimators with uncertainty, ``<method>_var_deg2``."""
    rec = res.record
    cols = {"time_s": rec.time_s, "pressure_kpa": rec.pressure_kpa, "sensor_v": rec.sensor_v}
    if rec.camera_deg is not None:
        cols["angle_deg"] = rec.camera_deg
    for m, e in res.estimates.items():
        cols[f"{m}_mean_deg"] = e.mean
        if e.var is not None:
            cols[f"{m}_var_deg2"] = e.var
    return cols


def filter_payload(ev: dict, signals: dict, seed: int, model: str) -> dict:
    """The ``filter`` command's JSON: ``methods.<name>.{nrmse_pct, step_ms_median, coverage_95, per_signal}``.

    ``nrmse_pct`` and ``coverage_95`` are means over the signals (``coverage_95`` is ``None`` for
    estimators without uncertainty); ``per_signal.<signal>`` holds each signal's values.
    """
    out = {}
    for m, per in ev["results"].items():
        rows = {s: per[s][0] for s in signals}
        covs = [r.coverage_95 for r in rows.values() if r.coverage_95 is not None]
        out[m] = {"nrmse_pct": float(np.mean([r.nrmse_pct for r in rows.values()])),
                  "step_ms_median": float(np.median([r.step_ms_median for r in rows.values()])),
                  "coverage_95": float(np.mean(covs)) if covs else None,
                  "per_signal": {s: {"nrmse_pct": r.nrmse_pct, "coverage_95": r.coverage_95,
                                     "step_ms_median": r.step_ms_median} for s, r in rows.items()}}
    return {"result": SOFTROBOT_FILTER, "experiment": EXPERIMENT, "methods": out, "seed": int(seed), "model": model,
            "signals": {k: {"samples": int(np.asarray(v[0]).size), "offset_kpa": float(v[1])}
                        for k, v in signals.items()}}


def summarize(results: dict, signal_names: Sequence[str]) -> dict:
    """Per method: nRMSE % mean/std over seeds per signal and overall (the mean over signals per seed),
    coverage (pooled over seeds) and the median step time."""
    out = {}
    for m, per in results.items():
        nr = {s: np.array([r.nrmse_pct for r in per[s]]) for s in signal_names}
        overall = np.mean(np.stack([nr[s] for s in signal_names]), axis=0)
        entry = {"nrmse_pct": {s: {"mean": float(nr[s].mean()), "std": float(nr[s].std(ddof=1)) if nr[s].size > 1 else 0.0}
                               for s in signal_names}}
        entry["nrmse_pct"]["overall"] = {"mean": float(overall.mean()),
                                         "std": float(overall.std(ddof=1)) if overall.size > 1 else 0.0}
        cov = {s: [r.coverage_95 for r in per[s] if r.coverage_95 is not None] for s in signal_names}
        if m in PROBABILISTIC:
            entry["coverage_95"] = {s: float(np.mean(cov[s])) for s in signal_names}
            entry["coverage_95"]["overall"] = float(np.mean([c for s in signal_names for c in cov[s]]))
        else:
            entry["coverage_95"] = None
        entry["step_ms_median"] = float(np.median([r.step_ms_median for s in signal_names for r in per[s]]))
        out[m] = entry
    return out


# ------------------------------------------------------------------------------------------------
# benchmark (Table I)
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BenchmarkConfig:
    """Size of :func:`run_benchmark`.

    Attributes:
        seeds: number of seeds (rig runs per test signal).
        duration_s: length of each test signal (``None``: the full 48 s).
        figures: write the PNG figures.
        robustness_runs, robustness_duration_s: extra runs on random chirps, staircases, random steps
            and smooth random sequences with random hidden offsets (:func:`calibration_signals` with
            a seed of their own, not the calibration one), one rig run each (0: skip).
        is_quick: the CI smoke size.
    """

    seeds: int = 5
    duration_s: float | None = None
    figures: bool = True
    robustness_runs: int = 12
    robustness_duration_s: float = 40.0
    is_quick: bool = False

    def __post_init__(self) -> None:
        _check_int(self, "seeds", 1, 1000)
        _check_int(self, "robustness_runs", 0, 1000)
        lo, hi = MIN_SAMPLES / SAMPLE_RATE_HZ, TEST_DURATION_S
        for n in ("duration_s", "robustness_duration_s"):
            v = getattr(self, n)
            if n == "duration_s" and v is None:
                continue
            if not (is_finite_real(v) and lo <= v <= (hi if n == "duration_s" else 3600.0)):
                top = f"{hi:g} s (the test signals' length)" if n == "duration_s" else "3600 s"
                raise ConfigError(f"BenchmarkConfig.{n} must be a duration from {lo:g} s to {top}, got {v!r}")
        for n in ("figures", "is_quick"):
            if not isinstance(getattr(self, n), bool | np.bool_):
                raise ConfigError(f"BenchmarkConfig.{n} must be True or False, got {getattr(self, n)!r}")
            object.__setattr__(self, n, bool(getattr(self, n)))

    @classmethod
    def quick(cls) -> BenchmarkConfig:
        return cls(seeds=1, duration_s=16.0, figures=True, robustness_runs=2, robustness_duration_s=10.0,
                   is_quick=True)

    def signals(self) -> dict[str, tuple[np.ndarray, float]]:
        sig = test_signals()
        n = None if self.duration_s is None else int(round(self.duration_s * SAMPLE_RATE_HZ))
        return {k: (v[:n] if n else v, TEST_OFFSETS[k]) for k, v in sig.items()}


def run_benchmark(models: SoftRobotModels, cfg: BenchmarkConfig | None = None, seed: int = 0, out_dir=None,
                  methods: Sequence[str] = METHODS, progress: Callable[[int], None] | None = None) -> dict:
    """Table I: every method on the three test signals over ``cfg.seeds`` seeds; JSON and figures.

    Writes ``out_dir/softrobot.json`` (schema: ``methods.<name>.nrmse_pct.{test1,test2,test3,overall}.{mean,std}``,
    ``methods.<name>.step_ms_median``, ``methods.<name>.coverage_95``, ``paper``, ``checks``,
    ``models``) and, with ``cfg.figures``, ``fig8_data.png``, ``fig10_estimates.png``,
    ``fig12_particles.png``.
    """
    cfg = BenchmarkConfig() if cfg is None else cfg
    if not isinstance(cfg, BenchmarkConfig):
        raise ConfigError(f"cfg must be a BenchmarkConfig, got {cfg!r}")
    _check_models(models)
    methods = _check_methods(methods)
    seed = check_seed(seed)
    if int(seed) + cfg.seeds - 1 > MAX_SEED:
        raise ConfigError(f"seed {seed} + {cfg.seeds} seeds runs past 2**63 - 1")
    _check_progress(progress, "1 after every (signal, seed, method)")
    t0 = time.perf_counter()
    signals = cfg.signals()
    seeds = [int(seed) + k for k in range(cfg.seeds)]
    ev = evaluate(models, signals, methods, seeds, keep=cfg.figures, progress=progress)
    names = list(signals)
    summary = summarize(ev["results"], names)
    dbn = [m for m in ("gpr-ekf", "vai-pf") if m in summary]
    base = [m for m in ("polyfit", "ss-ekf", "rnn", "gpr-dbn") if m in summary]
    checks = {}
    if dbn and base:
        checks["dbn_beat_every_baseline_on_every_test"] = all(
            summary[d]["nrmse_pct"][s]["mean"] < summary[b]["nrmse_pct"][s]["mean"]
            for d in dbn for b in base for s in names)
    for d in dbn:
        cov = summary[d]["coverage_95"]["overall"]
        checks[f"{d}_coverage_in_0.85_0.99"] = bool(0.85 <= cov <= 0.99)
    robustness = None
    if cfg.robustness_runs > 0:
        rsig = calibration_signals(int(seed) + ROBUSTNESS_SEED_OFFSET, n=cfg.robustness_runs,
                                   duration_s=cfg.robustness_duration_s)
        rev = evaluate(models, rsig, methods, [int(seed)], progress=progress)["results"]
        robustness = {"signals": {k: {"offset_kpa": v[1]} for k, v in rsig.items()}, "methods": {}}
        for m in methods:
            nr = [rev[m][k][0].nrmse_pct for k in rsig]
            cov = [rev[m][k][0].coverage_95 for k in rsig]
            robustness["methods"][m] = {"nrmse_pct_mean": float(np.mean(nr)), "nrmse_pct_max": float(np.max(nr)),
                                        "nrmse_pct": dict(zip(rsig, nr, strict=True)),
                                        "coverage_95_mean": None if cov[0] is None else float(np.mean(cov)),
                                        "coverage_95_min": None if cov[0] is None else float(np.min(cov))}
        for d in dbn:
            for b in ("polyfit", "gpr-dbn"):
                if b in rev:
                    checks[f"{d}_beats_{b}_on_every_robustness_signal"] = all(
                        rev[d][k][0].nrmse_pct < rev[b][k][0].nrmse_pct for k in rsig)
    if "gpr-ekf" in summary:
        checks["gpr-ekf_step_ms_le_0.5"] = bool(summary["gpr-ekf"]["step_ms_median"] <= 0.5)
    if "vai-pf" in summary:
        checks["vai-pf_step_ms_le_2"] = bool(summary["vai-pf"]["step_ms_median"] <= 2.0)
    result = {
        "result": SOFTROBOT_BENCHMARK,
        "experiment": EXPERIMENT,
        "bayesense_version": __version__,
        "methods": summary,
        "paper": {"nrmse_pct": {m: {k: {"mean": v[0], "std": v[1]} for k, v in t.items()} for m, t in PAPER_TABLE.items()},
                  "step_ms": PAPER_STEP_MS},
        "checks": checks,
        "config": {"seeds": seeds, "duration_s": cfg.duration_s, "quick": cfg.is_quick, "methods": list(methods),
                   "signals": {k: {"samples": int(v[0].size), "offset_kpa": v[1]} for k, v in signals.items()},
                   "dbn_config": models.dbn_config.to_json(),
                   "num_particles": models.dbn_config.num_particles, "torch_threads": torch.get_num_threads()},
        "robustness": robustness,
        "models": {k: models.info.get(k) for k in ("gp_validation", "cvae_validation", "baseline_validation",
                                                     "calibration", "seconds", "num_train", "num_valid")},
        "seconds": None,
        "figures": {},
    }
    created = []
    if out_dir is not None:
        from ..io import make_folders

        created = make_folders(out_dir)  # removed again if nothing could be written into it
    try:
        _write_benchmark(result, cfg, out_dir, signals, ev, names, models, seed, t0)
    except BaseException:
        from ..io import remove_folders

        remove_folders(created)
        raise
    return result


def _write_benchmark(result, cfg, out_dir, signals, ev, names, models, seed, t0) -> None:
    """The benchmark's figures and softrobot.json into ``out_dir`` (none without it)."""
    if cfg.figures and out_dir is not None:
        from .. import plots_softrobot as P

        out = Path(out_dir)
        result["figures"]["fig8_data"] = P.fig8_data(signals, ev["runs"], out / "fig8_data.png", seed=int(seed))
        result["figures"]["fig10_estimates"] = P.fig10_estimates(ev, names, out / "fig10_estimates.png")
        result["figures"]["fig12_particles"] = P.fig12_particles(models, ev["runs"][names[-1]][0],
                                                                 out / "fig12_particles.png", seed=int(seed))
    result["seconds"] = time.perf_counter() - t0
    if out_dir is not None:
        from ..report import atomic_write_text

        atomic_write_text(Path(out_dir) / "softrobot.json", json.dumps(result, indent=2))


def format_table(result: dict) -> str:
    """Table I as text: measured nRMSE % mean (std) over seeds beside the paper's [in brackets], the
    median step time, the 95 %-interval coverage, and the robustness runs."""
    methods = list(result["methods"])
    tests = ["test1", "test2", "test3", "overall"]
    n_seeds = len(result.get("config", {}).get("seeds", [])) or "?"
    head = f"{'method':<9}" + "".join(f"{t:>21}" for t in tests) + f"{'step ms':>16}{'cover 95%':>11}"
    lines = [f"Table I — nRMSE % mean (std) over {n_seeds} seed(s), paper 001 in [brackets]", head]
    for m in methods:
        r = result["methods"][m]
        row = f"{m:<9}"
        for t in tests:
            v = r["nrmse_pct"][t]
            p = PAPER_TABLE.get(m, {}).get(t)
            row += f"{v['mean']:6.2f} ({v['std']:4.2f}) [{p[0]:5.2f}]".rjust(21) if p else f"{v['mean']:6.2f} ({v['std']:4.2f})".rjust(21)
        ps = PAPER_STEP_MS.get(m)
        row += (f"{r['step_ms_median']:.3f}" + (f" [{ps:.0f}]" if ps else "")).rjust(16)
        c = r.get("coverage_95")
        row += (f"{c['overall']:.3f}" if c else "-").rjust(11)
        lines.append(row)
    rob = result.get("robustness")
    if rob:
        lines.append(f"random sequences ({len(rob['signals'])} chirps/staircases/steps/smooth, random offsets "
                     "within ±5 kPa): nRMSE % mean (max), coverage mean (min)")
        for m, r in rob["methods"].items():
            c = "" if r["coverage_95_mean"] is None else f"   coverage {r['coverage_95_mean']:.3f} ({r['coverage_95_min']:.3f})"
            lines.append(f"  {m:<9}{r['nrmse_pct_mean']:6.2f} ({r['nrmse_pct_max']:5.2f}){c}")
    checks = result.get("checks") or {}
    if checks:
        quick = bool((result.get("config") or {}).get("quick"))
        head = ("checks (quick size, one seed on 16 s of each signal: indicative only; the acceptance checks "
                "are the full benchmark's): " if quick else "checks: ")
        lines.append(head + ", ".join(f"{k}={'yes' if v else 'NO'}" for k, v in checks.items()))
    return "\n".join(lines)


def replace_dbn_config(models: SoftRobotModels, **kw) -> SoftRobotModels:
    """A shallow copy of ``models`` with some DBN filter settings replaced."""
    return replace(models, dbn_config=replace(models.dbn_config, **kw))
