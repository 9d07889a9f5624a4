"""Whole-sequence validation shared by the Gaussian and particle filters (done once, up front)."""

from __future__ import annotations

from typing import NamedTuple

import torch

from ..checks import as_int
from ..errors import ConfigError, ShapeError
from ..gaussian import DEFAULT_DTYPE, as_tensor, check_finite

MISSING_POLICIES = ("raise", "skip")


class PreparedSequence(NamedTuple):
    """Per-step views of a validated sequence.

    Attributes:
        ys: ``T`` tensors ``(*b, m)``. us: ``T`` tensors ``(*b, k)`` or ``None`` (no inputs).
        step_observed: per step ``None`` when every trial is observed, else a ``(*b,)`` bool mask.
        observed: ``(*b, T)`` bool, True where the observation is used.
        batch_shape: the broadcast batch shape of prior, observations and inputs.
    """

    ys: tuple
    us: tuple | None
    step_observed: tuple
    observed: torch.Tensor
    batch_shape: torch.Size


def check_missing_policy(missing: str) -> None:
    if missing not in MISSING_POLICIES:
        raise ConfigError(f"missing must be one of {MISSING_POLICIES}, got {missing!r}")


def check_inputs_fit(model, k: int | None) -> None:
    """Let each conditional that can say so (``check_inputs(k)``) refuse inputs of ``k`` components
    (``None``: no inputs) once, up front, instead of failing inside a model function."""
    for cond in (model.transition, model.observation):
        chk = getattr(cond, "check_inputs", None)
        if callable(chk):
            chk(k)


def check_model_dtype(model, dtype: torch.dtype, what: str, particle: bool = False) -> None:
    """Raise :class:`ShapeError` when a conditional computes in a dtype other than the belief's
    ``dtype`` (the model functions would fail on the mix): a GP conditional (its support points), or
    a constant noise matrix the filter actually uses. The particle filter (``particle=True``) does
    not use an ``AdditiveNoise``'s noise when it has its own ``sample_fn`` (transition) or
    ``log_likelihood_fn`` (observation), so those are left to the user's functions."""
    for part, own_fn in (("transition", "sample_fn"), ("observation", "log_likelihood_fn")):
        cond = getattr(model, part)
        t = getattr(getattr(cond, "params", None), "support", None)
        if t is None and not (particle and getattr(cond, own_fn, None) is not None):
            t = getattr(cond, "noise", None)
        if isinstance(t, torch.Tensor) and t.dtype != dtype:
            raise ShapeError(f"the {what} have dtype {dtype} but the model's {part} computes in {t.dtype}; give "
                             f"the {what} in {t.dtype} (e.g. Gaussian.create(mean, cov, dtype={t.dtype}))")


def check_model_object(model) -> None:
    """Raise :class:`ConfigError` unless ``model`` has a transition and an observation conditional."""
    for part in ("transition", "observation"):
        if getattr(model, part, None) is None:
            raise ConfigError(f"model must be a StateSpaceModel with a transition and an observation; got "
                              f"{type(model).__name__} without a {part}")


def check_model_dims(model) -> None:
    """Raise :class:`ConfigError` unless both conditionals have an integer ``dim >= 1``."""
    for part in ("transition", "observation"):
        cond = getattr(model, part)
        n = as_int(getattr(cond, "dim", None))
        if n is None or n < 1:
            raise ConfigError(f"the model's {part} ({type(cond).__name__}) needs an integer dim >= 1, got "
                              f"{getattr(cond, 'dim', None)!r}")


def prepare_sequence(obs_dim: int, observations, inputs, missing: str, prior_batch: torch.Size,
                     dtype: torch.dtype = DEFAULT_DTYPE) -> PreparedSequence:
    """Validate ``observations`` ``(*b, T, m)`` and ``inputs`` ``(*b, T, k)`` once and split them per step.

    NaN/inf in inputs always raise :class:`NonFiniteError`; in observations they raise unless
    ``missing="skip"``, which marks a step of a trial unobserved when any component is non-finite.
    """
    check_missing_policy(missing)
    Y = as_tensor(observations, dtype, "observations")
    if Y.dim() < 2 or Y.shape[-1] != obs_dim:
        raise ShapeError(f"observations must have shape (*batch, T, {obs_dim}); got {tuple(Y.shape)}")
    T = Y.shape[-2]
    if T < 1:
        raise ShapeError("observations hold no time steps (T = 0)")
    if inputs is not None:
        U = as_tensor(inputs, dtype, "inputs")
        if U.dim() < 2 or U.shape[-2] != T:
            raise ShapeError(f"inputs must have shape (*batch, T={T}, k); got {tuple(U.shape)}")
        check_finite(U, "inputs (controls / known past observations)")
    else:
        U = None
    try:
        batch = torch.broadcast_shapes(prior_batch, Y.shape[:-2], *(() if U is None else (U.shape[:-2],)))
    except RuntimeError as exc:
        raise ShapeError(
            f"batch shapes of prior {tuple(prior_batch)}, observations {tuple(Y.shape[:-2])} and inputs "
            f"{None if U is None else tuple(U.shape[:-2])} do not broadcast: {exc}"
        ) from exc
    if missing == "raise":
        check_finite(Y, "observations (pass missing='skip' to predict through missing steps)")
        observed = torch.ones((*batch, T), dtype=torch.bool)
        step_observed = (None,) * T
    else:
        observed = torch.isfinite(Y).all(-1).expand(*batch, T)  # (*b, T)
        all_obs = observed.reshape(-1, T).all(0).tolist()
        cols = observed.unbind(-1)
        step_observed = tuple(None if a else c for a, c in zip(all_obs, cols, strict=True))
    ys = Y.unbind(-2)
    us = None if U is None else U.unbind(-2)
    return PreparedSequence(ys, us, step_observed, observed, batch)


def check_step(inputs, y, obs_dim: int, missing: str, dtype: torch.dtype, batch: torch.Size | None = None,
               into: bool = False):
    """Validate one streaming step: ``(u, y, observed)``; ``observed`` is None when every y is finite.

    Non-finite inputs raise; non-finite observations raise unless ``missing == "skip"``. With
    ``batch`` (the belief's batch shape) the batch dims of ``inputs`` and ``y`` must broadcast with
    it (``into``: broadcast *to* it, as particles carry the full batch shape).
    """
    u = None if inputs is None else check_finite(as_tensor(inputs, dtype, "inputs"), "inputs")
    if u is not None and u.dim() < 1:
        raise ShapeError(f"inputs must have shape (*batch, k); got a scalar (shape {tuple(u.shape)})")
    observed = None
    if y is not None:
        y = as_tensor(y, dtype, "y")
        if y.dim() < 1 or y.shape[-1] != obs_dim:
            raise ShapeError(f"y must end in m={obs_dim}; got shape {tuple(y.shape)}")
    if batch is not None:
        for name, t in (("inputs", u), ("y", y)):
            if t is None or t.shape[:-1] == batch:
                continue
            try:
                ok = torch.broadcast_shapes(batch, t.shape[:-1])
            except RuntimeError:
                ok = None
            if ok is None or (into and ok != batch):
                raise ShapeError(f"{name} batch shape {tuple(t.shape[:-1])} does not "
                                 f"{'broadcast to' if into else 'broadcast with'} the belief's batch shape "
                                 f"{tuple(batch)}")
    if y is not None:
        fin = torch.isfinite(y).all(-1)
        if not bool(fin.all()):
            if missing == "raise":
                check_finite(y, "y (pass missing='skip' to predict through missing observations)")
            observed = fin
    return u, y, observed


def _step_tensor(t, dtype: torch.dtype, name: str) -> torch.Tensor:
    """``t`` as a tensor of ``dtype``: a no-op for one already; lists and arrays converted (bools refused)."""
    if isinstance(t, torch.Tensor) and t.dtype == dtype:
        return t
    return as_tensor(t, dtype, name)


def _broadcast(a: tuple, b: tuple) -> tuple | None:
    """The broadcast of two shapes, or None (pure Python: ``torch.broadcast_shapes`` costs ~10 µs)."""
    out = []
    for i in range(1, max(len(a), len(b)) + 1):
        x = a[-i] if i <= len(a) else 1
        z = b[-i] if i <= len(b) else 1
        if x != z and x != 1 and z != 1:
            return None
        out.append(z if x == 1 else x)
    return tuple(reversed(out))


def _check_batch(t: torch.Tensor, batch: tuple, name: str, into: bool, event_dims: int = 1,
                 against: str = "the belief's batch shape") -> None:
    b = t.shape[:t.dim() - event_dims]
    if b == batch:
        return
    ok = _broadcast(tuple(batch), tuple(b))
    if ok is None or (into and ok != tuple(batch)):
        raise ShapeError(f"{name} batch shape {tuple(b)} does not {'broadcast to' if into else 'broadcast with'} "
                         f"{against} {tuple(batch)}")


def check_pure_step(model, inputs, y, observed, dtype: torch.dtype, batch: torch.Size, into: bool = False,
                    transition: bool = True):
    """The cheap checks of the pure (hot-path) steps: ``(inputs, y)`` as tensors of the belief's ``dtype``.

    Types and shapes only, a few µs (no pass over the values, no factorization): the model has a
    transition (when ``transition``) and, with a ``y``, an observation; ``y`` ends in the observation
    dim; the batch dims of ``inputs``, ``y`` and ``observed`` broadcast with the belief's ``batch``
    and each other (``into``: to ``batch``, as particles carry the full batch shape); ``observed`` is
    a bool tensor. Values (NaN/inf, positive definiteness) are the validating entries' job (``run``,
    ``pf_run``, the streaming filters).
    """
    obs = getattr(model, "observation", None)
    if (inputs is None and observed is None and type(y) is torch.Tensor and y.dtype == dtype and obs is not None
            and (not transition or getattr(model, "transition", None) is not None)
            and y.shape[:-1] == batch and y.dim() >= 1 and y.shape[-1] == getattr(obs, "dim", None)):
        return inputs, y  # the common case (a y of the belief's batch shape, no inputs), in one test
    for part, needed, cond in (("transition", transition, getattr(model, "transition", None)),
                               ("observation", y is not None, obs)):
        if needed and cond is None:
            raise ConfigError(f"model must be a StateSpaceModel with a {part} conditional for this step; got "
                              f"{type(model).__name__} without one")
    step_batch = tuple(batch)
    if inputs is not None:
        inputs = _step_tensor(inputs, dtype, "inputs")
        if inputs.dim() < 1:
            raise ShapeError(f"inputs must have shape (*batch, k); got a scalar (shape {tuple(inputs.shape)})")
        _check_batch(inputs, batch, "inputs", into)
        if not into:
            step_batch = _broadcast(step_batch, tuple(inputs.shape[:-1]))
    if y is not None:
        y = _step_tensor(y, dtype, "y")
        m = getattr(obs, "dim", None)
        if y.dim() < 1 or (isinstance(m, int) and y.shape[-1] != m):
            raise ShapeError(f"y must have shape (*batch, m) with m={m} (the observation dim); got shape "
                             f"{tuple(y.shape)}")
        _check_batch(y, batch, "y", into)
        if not into and inputs is not None:
            step_batch = _broadcast(step_batch, tuple(y.shape[:-1]))
            if step_batch is None:
                raise ShapeError(f"the batch shapes of inputs {tuple(inputs.shape[:-1])} and y "
                                 f"{tuple(y.shape[:-1])} do not broadcast with each other")
        elif not into:
            step_batch = _broadcast(step_batch, tuple(y.shape[:-1]))
    if observed is not None:
        if not isinstance(observed, torch.Tensor) or observed.dtype != torch.bool:
            raise ShapeError(f"observed must be a bool tensor (*batch,); got {type(observed).__name__} "
                             f"{getattr(observed, 'dtype', '')}")
        against = "the belief's batch shape" if step_batch == tuple(batch) else \
            "the step's batch shape (belief, inputs and y)"
        _check_batch(observed, step_batch, "observed", True, event_dims=0, against=against)
    return inputs, y
