"""Small type predicates, conversions and checks the input checks share (no numerics here).

``bool`` is an ``int`` subclass in Python and numpy's ``bool_`` converts to a number, so a check
for "an integer" or "a number" that does not exclude them would take ``True`` as 1.
"""

from __future__ import annotations

import decimal
import math
import numbers

import numpy as np

from .errors import ConfigError, OutOfDomainError, ShapeError

MAX_SEED = 2**63 - 1  # numpy's and torch's generators both take 0 … 2**63 - 1


def is_int(v) -> bool:
    """A Python or numpy integer, not a bool."""
    return isinstance(v, int | np.integer) and not isinstance(v, bool | np.bool_)


def is_real(v) -> bool:
    """A Python or numpy integer or float (maybe NaN/inf), not a bool."""
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool | np.bool_)


def is_finite_real(v) -> bool:
    """:func:`is_real` and finite (not NaN or ±inf)."""
    return is_real(v) and math.isfinite(v)


def as_int(v) -> int | None:
    """``v`` as an int when it is an integer value, else None: a Python or numpy integer, an
    integral finite float (``1e3`` particles), or a 0-d array/tensor holding one; never a bool."""
    if isinstance(v, bool | np.bool_):
        return None
    if isinstance(v, int | np.integer):
        return int(v)
    if isinstance(v, float | np.floating):
        return int(v) if math.isfinite(v) and float(v).is_integer() else None
    v = to_numpy(v)
    if isinstance(v, np.ndarray) and v.ndim == 0 and v.dtype.kind in "iuf":
        return as_int(v.item())
    return None


def to_numpy(x):
    """A torch tensor as a numpy array, detached first (so a requires_grad tensor converts); else ``x``."""
    if hasattr(x, "detach") and hasattr(x, "numpy"):
        return x.detach().cpu().numpy()
    return x


def real_array(x, name: str) -> np.ndarray:
    """``x`` as a float64 array (no copy for one already), refusing what is not real numbers.

    Strings, None, bools and complex values are refused (numpy would cast a bool to 0/1 and drop an
    imaginary part silently); a torch tensor is detached first (a ``requires_grad`` one converts).

    Raises:
        ShapeError: not convertible to an array of real numbers.
    """
    x = to_numpy(x)
    if isinstance(x, np.ndarray) and x.dtype.kind == "f":
        return np.asarray(x, dtype=float)
    try:
        a = np.asarray(x)
    except (TypeError, ValueError) as exc:  # ragged nested lists
        raise ShapeError(f"{name} could not be read as an array of real numbers ({exc})") from exc
    if a.dtype.kind in "iuf":
        return a.astype(float)
    if a.dtype.kind == "O" and not any(isinstance(v, bool | np.bool_) or not is_real(v) for v in a.ravel()):
        return a.astype(float)
    kinds = {"b": "booleans", "c": "complex numbers", "U": "strings", "S": "bytes", "O": "non-numeric objects"}
    raise ShapeError(f"{name} must hold real numbers, got {kinds.get(a.dtype.kind, a.dtype)} ({a.dtype})")


def real_scalar(v, name: str, err: type = OutOfDomainError) -> float:
    """One real number as a float: a Python/numpy int or float, another real number type (Fraction,
    Decimal), or an array/tensor holding exactly one (0-d or of size 1, e.g. ``torch.tensor([30.])``).

    Raises:
        ShapeError: an array of more than one value. ``err``: not a real number (None, a string, a
        bool, complex).
    """
    try:
        if is_real(v):
            return float(v)
        if isinstance(v, numbers.Real | decimal.Decimal) and not isinstance(v, bool):
            return float(v)
    except OverflowError:  # an int beyond float's range (10**400)
        raise err(f"{name} must be a real number within float range (about ±1.8e308), got an integer of "
                  f"{len(str(abs(int(v))))} digits") from None
    v = to_numpy(v)
    if isinstance(v, np.ndarray):
        if v.size != 1:
            raise ShapeError(f"{name} must be a single number, got an array of shape {v.shape}")
        if v.dtype.kind in "iuf":
            return float(v.reshape(()))
    raise err(f"{name} must be a real number, got {v!r}")


def real_or_nan(v) -> float:
    """:func:`real_scalar`'s number, or NaN for what is not one real number (a bool, a string, None,
    an array of several values): for an option check that then tests the range, NaN failing it."""
    try:
        return real_scalar(v, "value", ConfigError)
    except (ConfigError, ShapeError):
        return math.nan


def check_callback(fn, name: str = "progress", takes: str = "advance(n)") -> None:
    """A callback option: a callable or None (ConfigError otherwise), checked before any work, since
    it is first called after some."""
    if fn is not None and not callable(fn):
        raise ConfigError(f"{name} must be a callable {takes} or None, got {type(fn).__name__}: {fn!r}"[:300])


def check_seed(seed, name: str = "seed") -> int:
    """A seed: an integer in 0 … 2**63 - 1 (numpy's and torch's generators both take it)."""
    n = as_int(seed)
    if n is None or not 0 <= n <= MAX_SEED:
        raise ConfigError(f"{name} must be an integer in 0 … 2**63 - 1, got {seed!r}")
    return n
