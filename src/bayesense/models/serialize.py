"""Save and load GP models as safetensors + JSON (format ``bayesense.gp``, version 1)."""

from __future__ import annotations

import os

import torch

from ..errors import ModelFileError
from ..io import read_bundle, require_tensors, write_bundle
from .gp import GP, GPHyper, GPParams

GP_FORMAT = "bayesense.gp"
GP_FORMAT_VERSION = 1
_TENSORS = ["support", "beta", "B", "lengthscale", "signal_var", "noise_var", "mean_const"]


def save(model: GP, path: str | os.PathLike) -> None:
    """Write ``model`` to ``path`` (atomic; safetensors with a JSON header, never pickle)."""
    if not isinstance(model, GP):
        from ..errors import ConfigError

        raise ConfigError(f"save expects a bayesense.models.GP, got {type(model).__name__}")
    p = model.params
    tensors = {name: getattr(p, name) for name in _TENSORS}
    meta = {"format": GP_FORMAT, "format_version": GP_FORMAT_VERSION, "kind": p.kind, "meta": model.meta}
    write_bundle(path, tensors, meta)


def load(path: str | os.PathLike, expect_experiment: str | None = None) -> GP:
    """Read a model written by :func:`save`.

    Args:
        expect_experiment: if given, the model's ``meta['experiment']`` must equal it.

    Raises:
        ModelFileError: missing, corrupt, truncated, foreign, or for another experiment.
    """
    tensors, meta = read_bundle(path, GP_FORMAT, GP_FORMAT_VERSION)
    require_tensors(path, tensors, _TENSORS)
    kind = meta.get("kind")
    if kind not in ("exact", "vfe", "fitc"):
        raise ModelFileError(f"{path}: unknown GP kind {kind!r} in header")
    t = {k: tensors[k].to(torch.float64) for k in _TENSORS}
    U, D = t["support"].shape if t["support"].dim() == 2 else (None, None)
    ok = (
        U is not None
        and t["beta"].dim() == 2 and t["beta"].shape[0] == U
        and t["B"].shape == (U, U)
        and t["lengthscale"].shape == (D,)
        and t["mean_const"].shape == (t["beta"].shape[1],)
        and t["signal_var"].dim() == 0 and t["noise_var"].dim() == 0
    )
    if not ok:
        raise ModelFileError(f"{path}: tensor shapes are inconsistent; the file is corrupt")
    if not all(bool(torch.isfinite(v).all()) for v in t.values()):
        raise ModelFileError(f"{path}: the model holds NaN/inf values; the file is corrupt")
    for name, ok, want in (("lengthscale", bool((t["lengthscale"] > 0).all()), "> 0"),
                           ("signal_var", float(t["signal_var"]) > 0, "> 0"),
                           ("noise_var", float(t["noise_var"]) >= 0, ">= 0")):
        if not ok:
            raise ModelFileError(f"{path}: the model's {name} must be {want}, got {t[name].tolist()}; the file is "
                                 "corrupt or was not written by bayesense")
    if not bool((t["B"] == t["B"].T).all()):
        raise ModelFileError(f"{path}: the model's matrix B is not symmetric; the file is corrupt")
    params = GPParams(kind=kind, **t)
    user_meta = meta.get("meta") or {}
    if not isinstance(user_meta, dict):
        raise ModelFileError(f"{path}: the model's 'meta' header entry is not a JSON object")
    if expect_experiment is not None and user_meta.get("experiment") != expect_experiment:
        raise ModelFileError(
            f"{path} is a model for experiment {user_meta.get('experiment')!r}, expected {expect_experiment!r}"
        )
    hyp = GPHyper(t["lengthscale"], t["signal_var"], t["noise_var"], t["mean_const"])
    return GP(params, hyp, meta=user_meta)
