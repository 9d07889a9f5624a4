r"""Baseline state estimators of paper 001 (Table I): polynomial fit and a recurrent network.

* :class:`PolyFit` — a memoryless polynomial :math:`x_t = \sum_j c_j u_t^j` fitted by least squares
  (``numpy.polyfit``); the degree is chosen on the validation split. It cannot represent hysteresis.
* :class:`WindowGRU` — a GRU that reads the last ``k + 1`` inputs :math:`u_{t-k:t}` and returns
  :math:`\hat x_t` from its last hidden state through a linear head (paper 001 §VI-B: "an RNN
  that maps the past inputs :math:`u_{t-k:t}` to the state :math:`x_t`"). Windows that reach before
  the start of a record are left-padded with the rest pressure 0 kPa (the rig starts at rest).

Both take and return original units (kPa in, degrees out). Files are safetensors + a JSON header
(formats ``bayesense.polyfit`` and ``bayesense.rnn``, version 1), never pickle.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ..checks import is_int
from ..errors import ConfigError, InsufficientDataError, ModelFileError, NonFiniteError, ShapeError
from ..io import read_bundle, require_tensors, write_bundle

__all__ = [
    "POLYFIT_FORMAT",
    "RNN_FORMAT",
    "PolyFit",
    "RNNConfig",
    "RNNFitInfo",
    "WindowGRU",
    "fit_polyfit",
    "fit_rnn",
    "load_polyfit",
    "load_rnn",
    "save_polyfit",
    "save_rnn",
    "sliding_windows",
]

POLYFIT_FORMAT = "bayesense.polyfit"
RNN_FORMAT = "bayesense.rnn"
FORMAT_VERSION = 1


def _vector(a, name: str, min_len: int = 1) -> np.ndarray:
    v = np.asarray(a, dtype=float)
    if v.ndim != 1:
        raise ShapeError(f"{name} must be 1-D of shape (T,), got shape {v.shape}")
    if v.size < min_len:
        raise InsufficientDataError(f"{name} has {v.size} samples; at least {min_len} are needed")
    if not np.all(np.isfinite(v)):
        raise NonFiniteError(f"{name} holds NaN/inf values; finite values are required")
    return v


# ------------------------------------------------------------------------------------------------
# polynomial fit
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PolyFit:
    r"""Memoryless polynomial :math:`\hat x = \sum_{j=0}^{d} c_j u^{d-j}` (``numpy.polyval`` order).

    Attributes:
        coef: ``(d + 1,)`` coefficients, highest power first (as :func:`numpy.polyfit` returns).
        valid_rmse: RMSE on the validation split the degree was chosen on (NaN if none).
    """

    coef: np.ndarray
    valid_rmse: float = math.nan

    @property
    def degree(self) -> int:
        return int(self.coef.size - 1)

    def predict(self, u) -> np.ndarray:
        """``x_hat`` ``(T,)`` for inputs ``u`` ``(T,)`` (kPa)."""
        return np.polyval(self.coef, _vector(u, "u"))


def fit_polyfit(u, x, degree: int | None = None, *, u_val=None, x_val=None, max_degree: int = 7) -> PolyFit:
    """Least-squares polynomial ``u -> x``.

    Args:
        u: ``(N,)`` inputs. x: ``(N,)`` targets.
        degree: fixed degree; when ``None`` the degree in ``1..max_degree`` with the lowest RMSE on
            ``(u_val, x_val)`` is chosen (those are then required).
        u_val, x_val: ``(M,)`` validation split.
        max_degree: largest degree tried.

    Returns:
        :class:`PolyFit`.
    """
    u = _vector(u, "u", 2)
    x = _vector(x, "x", 2)
    if u.size != x.size:
        raise ShapeError(f"u has {u.size} samples but x has {x.size}")
    if degree is not None:
        if isinstance(degree, bool) or int(degree) != degree or degree < 0:
            raise ConfigError(f"degree must be an integer >= 0, got {degree!r}")
        if degree + 1 > u.size:
            raise InsufficientDataError(f"degree {degree} needs at least {degree + 1} points, got {u.size}")
        coef = np.polyfit(u, x, int(degree))
        vr = math.nan
        if u_val is not None and x_val is not None:
            vr = float(np.sqrt(np.mean((np.polyval(coef, _vector(u_val, "u_val")) - _vector(x_val, "x_val")) ** 2)))
        return PolyFit(coef, vr)
    if u_val is None or x_val is None:
        raise ConfigError("give a degree, or a validation split (u_val, x_val) to choose it on")
    uv, xv = _vector(u_val, "u_val"), _vector(x_val, "x_val")
    if uv.size != xv.size:
        raise ShapeError(f"u_val has {uv.size} samples but x_val has {xv.size}")
    best: PolyFit | None = None
    for d in range(1, int(max_degree) + 1):
        if d + 1 > u.size:
            break
        coef = np.polyfit(u, x, d)
        r = float(np.sqrt(np.mean((np.polyval(coef, uv) - xv) ** 2)))
        if best is None or r < best.valid_rmse:
            best = PolyFit(coef, r)
    assert best is not None
    return best


def save_polyfit(model: PolyFit, path: str | os.PathLike) -> None:
    """Write ``model`` (safetensors + JSON header, atomic)."""
    write_bundle(path, {"coef": torch.as_tensor(model.coef, dtype=torch.float64)},
                 {"format": POLYFIT_FORMAT, "format_version": FORMAT_VERSION, "valid_rmse": model.valid_rmse})


def load_polyfit(path: str | os.PathLike) -> PolyFit:
    """Read a file written by :func:`save_polyfit`. Raises :class:`ModelFileError` when unreadable."""
    tensors, meta = read_bundle(path, POLYFIT_FORMAT, FORMAT_VERSION)
    require_tensors(path, tensors, ["coef"])
    c = tensors["coef"].to(torch.float64).numpy()
    if c.ndim != 1 or c.size < 1 or not np.all(np.isfinite(c)):
        raise ModelFileError(f"{path}: polynomial coefficients are malformed; the file is corrupt")
    vr = meta.get("valid_rmse")
    return PolyFit(c.copy(), float(vr) if isinstance(vr, int | float) else math.nan)


# ------------------------------------------------------------------------------------------------
# recurrent network on a window of inputs
# ------------------------------------------------------------------------------------------------
def sliding_windows(u: np.ndarray, k: int, pad_value: float = 0.0) -> np.ndarray:
    """All windows ``u_{t-k:t}`` of a sequence, left-padded: ``(T,) -> (T, k + 1)``.

    Row ``t`` is ``[u_{t-k}, ..., u_t]`` with ``u_s = pad_value`` for ``s < 0``.
    """
    if not is_int(k) or k < 0:
        raise ConfigError(f"the window length k must be an integer >= 0, got {k!r}")
    u = _vector(u, "u")
    padded = np.concatenate([np.full(k, pad_value), u])
    return np.lib.stride_tricks.sliding_window_view(padded, k + 1)


@dataclass(frozen=True)
class RNNConfig:
    """Sizes and scalings of :class:`WindowGRU`.

    Attributes:
        window: ``k``; the network reads ``k + 1`` inputs ``u_{t-k:t}``.
        hidden: GRU hidden size. layers: GRU layers.
        u_scale: inputs are divided by it (kPa). x_mean, x_scale: output de-standardization (deg).
        pad_value: input value assumed before the record starts (kPa, rest).
    """

    window: int = 64
    hidden: int = 32
    layers: int = 1
    u_scale: float = 75.0
    x_mean: float = 0.0
    x_scale: float = 1.0
    pad_value: float = 0.0

    def __post_init__(self):
        for name in ("window", "hidden", "layers"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                raise ConfigError(f"RNNConfig.{name} must be an integer >= 1, got {v!r}")
        if not (self.u_scale > 0 and self.x_scale > 0):
            raise ConfigError("RNNConfig.u_scale and x_scale must be > 0")

    def to_json(self) -> dict:
        return {k: getattr(self, k) for k in ("window", "hidden", "layers", "u_scale", "x_mean", "x_scale",
                                              "pad_value")}


@dataclass(frozen=True)
class RNNFitInfo:
    """How :func:`fit_rnn` went: epochs, best validation RMSE (deg), stop reason, seconds."""

    epochs_run: int
    best_epoch: int
    best_valid_rmse: float
    stop_reason: str
    seconds: float

    def to_json(self) -> dict:
        return dict(self.__dict__)


class WindowGRU(nn.Module):
    r"""GRU on a window of past inputs, :math:`\hat x_t = w^\top h_k(u_{t-k:t}) + b` (paper 001 §VI-B, RNN).

    Args:
        config: :class:`RNNConfig`.
        generator: draws the initial weights (explicit randomness).
    """

    def __init__(self, config: RNNConfig, generator: torch.Generator):
        super().__init__()
        self.config = config
        self.gru = nn.GRU(1, config.hidden, num_layers=config.layers, batch_first=True)
        self.head = nn.Linear(config.hidden, 1)
        with torch.no_grad():
            for p in self.parameters():
                bound = 1.0 / math.sqrt(config.hidden)
                p.copy_((torch.rand(p.shape, generator=generator, dtype=p.dtype) * 2 - 1) * bound)
        self.fit_info: RNNFitInfo | None = None

    def _forward_std(self, w: torch.Tensor) -> torch.Tensor:
        """Standardized output ``(B,)`` for scaled windows ``(B, k + 1)``."""
        out, _ = self.gru(w.unsqueeze(-1))
        return self.head(out[:, -1]).squeeze(-1)

    def predict_windows(self, windows) -> np.ndarray:
        """``x_hat`` ``(B,)`` (deg) for windows ``(B, k + 1)`` of inputs (kPa)."""
        c = self.config
        w = torch.as_tensor(np.asarray(windows, dtype=np.float32) / c.u_scale)
        if w.dim() != 2 or w.shape[-1] != c.window + 1:
            raise ShapeError(f"windows must have shape (B, {c.window + 1}), got {tuple(w.shape)}")
        with torch.inference_mode():
            return (self._forward_std(w).double().numpy() * c.x_scale + c.x_mean)

    def predict(self, u) -> np.ndarray:
        """``x_hat`` ``(T,)`` for a whole input record ``u`` ``(T,)`` (kPa), starting from rest."""
        u = _vector(u, "u")
        return self.predict_windows(sliding_windows(u, self.config.window, self.config.pad_value))


def fit_rnn(
    u_train,
    x_train,
    u_valid,
    x_valid,
    *,
    seed: int,
    window: int = 64,
    hidden: int = 32,
    layers: int = 1,
    lr: float = 3e-3,
    batch_size: int = 256,
    max_epochs: int = 60,
    patience: int = 8,
    max_seconds: float | None = None,
    progress: Callable[[int, float], None] | None = None,
) -> WindowGRU:
    """Train a :class:`WindowGRU` on one or more records by minimizing the squared error (Adam).

    Each record is cut into its sliding windows (left-padded with the rest pressure); training
    stops after ``patience`` epochs without a better validation RMSE, and the best epoch is kept.

    Args:
        u_train, x_train: ``(T,)`` arrays, or lists of them (one per continuous record).
        u_valid, x_valid: the validation record(s), same form.
        seed: weight init and shuffling.
        window: ``k``. hidden, layers: GRU sizes.
        lr, batch_size, max_epochs, patience: optimizer settings.
        max_seconds: optional wall-clock cap.
        progress: called ``(epoch, valid_rmse)`` after every epoch.

    Returns:
        The fitted :class:`WindowGRU` (``fit_info`` records the run).
    """
    def records(u, x, name):
        us = u if isinstance(u, list | tuple) else [u]
        xs = x if isinstance(x, list | tuple) else [x]
        if len(us) != len(xs):
            raise ShapeError(f"{name}: {len(us)} input records but {len(xs)} target records")
        out = []
        for a, b in zip(us, xs, strict=True):
            a, b = _vector(a, f"u_{name}"), _vector(b, f"x_{name}")
            if a.size != b.size:
                raise ShapeError(f"{name}: a record has {a.size} inputs but {b.size} targets")
            out.append((a, b))
        return out

    tr = records(u_train, x_train, "train")
    va = records(u_valid, x_valid, "valid")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise ConfigError(f"seed must be an integer, got {seed!r}")
    x_all = np.concatenate([b for _, b in tr])
    if x_all.size < 2:
        raise InsufficientDataError("need at least 2 training samples")
    cfg = RNNConfig(window=int(window), hidden=int(hidden), layers=int(layers), u_scale=75.0,
                    x_mean=float(x_all.mean()), x_scale=float(max(x_all.std(), 1e-6)))
    g = torch.Generator().manual_seed(int(seed))
    model = WindowGRU(cfg, g)

    def tensors(recs):
        W = np.concatenate([sliding_windows(a, cfg.window, cfg.pad_value) for a, _ in recs]) / cfg.u_scale
        X = (np.concatenate([b for _, b in recs]) - cfg.x_mean) / cfg.x_scale
        return torch.as_tensor(W, dtype=torch.float32), torch.as_tensor(X, dtype=torch.float32)

    Wt, Xt = tensors(tr)
    Wv, Xv = tensors(va)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    t0 = time.perf_counter()
    best, best_epoch, best_state, stop = math.inf, 0, None, "max_epochs"
    epoch = 0
    for epoch in range(1, int(max_epochs) + 1):
        perm = torch.randperm(Wt.shape[0], generator=g)
        for i in range(0, Wt.shape[0], batch_size):
            idx = perm[i: i + batch_size]
            loss = torch.mean((model._forward_std(Wt[idx]) - Xt[idx]) ** 2)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        with torch.no_grad():
            pv = torch.cat([model._forward_std(Wv[i: i + 4096]) for i in range(0, Wv.shape[0], 4096)])
            rmse = float(torch.sqrt(torch.mean((pv - Xv) ** 2))) * cfg.x_scale
        if not math.isfinite(rmse):
            raise NonFiniteError(f"RNN validation error became {rmse} at epoch {epoch}; lower lr (now {lr:g})")
        if rmse < best:
            best, best_epoch = rmse, epoch
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        if progress is not None:
            progress(epoch, rmse)
        if epoch - best_epoch >= patience:
            stop = "early_stopping"
            break
        if max_seconds is not None and time.perf_counter() - t0 > max_seconds:
            stop = "max_seconds"
            break
    model.load_state_dict(best_state)
    model.requires_grad_(False)
    model.eval()
    model.fit_info = RNNFitInfo(epoch, best_epoch, best, stop, time.perf_counter() - t0)
    return model


def save_rnn(model: WindowGRU, path: str | os.PathLike) -> None:
    """Write ``model`` (safetensors state dict + JSON config/fit record, atomic, never pickle)."""
    tensors = {k: v.detach().to(torch.float32).contiguous() for k, v in model.state_dict().items()}
    meta = {"format": RNN_FORMAT, "format_version": FORMAT_VERSION, "config": model.config.to_json(),
            "fit_info": model.fit_info.to_json() if model.fit_info is not None else None}
    write_bundle(path, tensors, meta)


def load_rnn(path: str | os.PathLike) -> WindowGRU:
    """Read a file written by :func:`save_rnn`. Raises :class:`ModelFileError` when unreadable."""
    tensors, meta = read_bundle(path, RNN_FORMAT, FORMAT_VERSION)
    try:
        cfg = RNNConfig(**{k: meta["config"][k] for k in RNNConfig().to_json()})
    except (KeyError, TypeError, ConfigError) as exc:
        raise ModelFileError(f"{path}: the RNN config in the header is missing or invalid ({exc})") from exc
    model = WindowGRU(cfg, torch.Generator().manual_seed(0))
    expected = model.state_dict()
    require_tensors(path, tensors, list(expected))
    for k, v in expected.items():
        if tensors[k].shape != v.shape:
            raise ModelFileError(f"{path}: tensor {k!r} has shape {tuple(tensors[k].shape)}, expected {tuple(v.shape)}")
        if not bool(torch.isfinite(tensors[k]).all()):
            raise ModelFileError(f"{path}: tensor {k!r} holds NaN/inf; the file is corrupt")
    model.load_state_dict({k: tensors[k] for k in expected})
    model.requires_grad_(False)
    model.eval()
    fi = meta.get("fit_info")
    if isinstance(fi, dict):
        try:
            model.fit_info = RNNFitInfo(**fi)
        except TypeError as exc:
            raise ModelFileError(f"{path}: the RNN fit record is invalid ({exc})") from exc
    return model
