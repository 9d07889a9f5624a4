"""Save and load GP models as safetensors + JSON (format ``bayesense.gp``, version 1)."""

from __future__ import annotations

import math
import os

from ..errors import BayesenseError, ConfigError, ModelFileError, OutputPathError
from ..io import read_bundle, require_tensors, write_bundle
from .gp import (
    _CHECKED,
    GP,
    PARAM_TENSORS,
    GPHyper,
    GPParams,
    check_B_psd,
    check_param_tensors,
    check_param_values,
)

GP_FORMAT = "bayesense.gp"
GP_FORMAT_VERSION = 1
_TENSORS = list(PARAM_TENSORS)


def _check_json_meta(v, where: str = "meta", _stack: tuple = ()) -> None:
    """Refuse what :func:`json.dumps` would write as non-standard JSON (NaN, Infinity) or change
    on reading back (a non-string key becomes a string); other types are left to the writer."""
    if isinstance(v, dict | list | tuple):
        if any(v is s for s in _stack):
            raise ConfigError(f"the model's {where} refers to itself (a circular reference); it cannot be written "
                              "as JSON")
        items = v.items() if isinstance(v, dict) else enumerate(v)
        for k, x in items:
            if isinstance(v, dict) and not isinstance(k, str):
                raise ConfigError(f"the model's {where} has the key {k!r} ({type(k).__name__}); JSON object keys "
                                  "must be strings (it would read back as a different key)")
            _check_json_meta(x, f"{where}[{k!r}]", (*_stack, v))
    elif isinstance(v, float) and not math.isfinite(v):
        raise ConfigError(f"the model's {where} is {v}; JSON has no NaN or infinity (the file would not be "
                          "standard JSON): store a finite number or None")


def save(model: GP, path: str | os.PathLike) -> None:
    """Write ``model`` to ``path`` (atomic; safetensors with a JSON header, never pickle).

    ``path`` may be new, or a file bayesense wrote (a model file; an empty file); anything else is
    refused, never overwritten (:func:`bayesense.outputs.check_output_file`).

    Raises:
        ConfigError: not a GP, or ``meta`` holding NaN/inf or non-string keys.
        NonFiniteError, OutOfDomainError, NotPSDError: parameters no model file may hold.
        OutputPathError: ``path`` is not a path, or holds something bayesense did not write.
    """
    from ..outputs import check_output_file, is_bayesense_model

    if not isinstance(model, GP):
        raise ConfigError(f"save expects a bayesense.models.GP, got {type(model).__name__}")
    if not isinstance(path, str | os.PathLike):
        raise OutputPathError(f"a model path must be a str or os.PathLike, got {type(path).__name__}")
    p = model.params  # values checked
    _check_json_meta(model.meta)
    check_output_file(path, "model path", is_bayesense_model, "a model file")
    D, E = p.input_dim, p.output_dim
    tensors = {name: getattr(p, name) for name in _TENSORS}
    # the broadcasting shapes build_params may keep, written out in full (what load requires)
    tensors["lengthscale"] = tensors["lengthscale"].expand(D)
    tensors["mean_const"] = tensors["mean_const"].expand(E)
    tensors["signal_var"] = tensors["signal_var"].reshape(())
    tensors["noise_var"] = tensors["noise_var"].reshape(())
    meta = {"format": GP_FORMAT, "format_version": GP_FORMAT_VERSION, "kind": p.kind, "meta": model.meta}
    write_bundle(path, tensors, meta)


def load(path: str | os.PathLike, expect_experiment: str | None = None) -> GP:
    """Read a model written by :func:`save`.

    Files without checksums (an older format) are accepted once their tensors are float32/float64
    of consistent shapes and their values are those of a fitted GP (:func:`~bayesense.models.gp.check_param_values`,
    and B positive semi-definite: :func:`~bayesense.models.gp.check_B_psd`).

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
    try:
        t = check_param_tensors(kind, tensors, strict=True)
        check_param_values(t)
        check_B_psd(t["B"])
    except BayesenseError as exc:
        raise ModelFileError(f"{path}: {exc}; the file is corrupt or was not written by bayesense") from None
    params = GPParams(kind=kind, **t)
    object.__setattr__(params, _CHECKED, True)  # just checked
    user_meta = meta.get("meta") or {}
    if not isinstance(user_meta, dict):
        raise ModelFileError(f"{path}: the model's 'meta' header entry is not a JSON object")
    if expect_experiment is not None and user_meta.get("experiment") != expect_experiment:
        raise ModelFileError(
            f"{path} is a model for experiment {user_meta.get('experiment')!r}, expected {expect_experiment!r}"
        )
    hyp = GPHyper(t["lengthscale"], t["signal_var"], t["noise_var"], t["mean_const"])
    return GP(params, hyp, meta=user_meta)

