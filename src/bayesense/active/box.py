"""The action box: bounds, validation, and the map to the unit cube the optimizer works in."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..checks import is_int, real_or_nan, real_scalar
from ..errors import ConfigError, NonFiniteError, OutOfDomainError, ShapeError
from ..gaussian import as_tensor, check_finite

_F32_EPS = float(np.finfo(np.float32).eps)


def edge_tolerance(lower, upper) -> np.ndarray:
    """How far outside ``[lower, upper]`` (per dim) a value may lie and still count as on the edge.

    1e-9 of the span, or 4 float32 ulps of the edge if that is more: ``torch.tensor([1.1, 25.0])``
    is float32 by default, and float32(1.1) = 1.10000002 lies 2.4e-8 above the box's top. Values
    within the tolerance are accepted and clamped onto the box.
    """
    lo, hi = np.asarray(lower, dtype=np.float64), np.asarray(upper, dtype=np.float64)
    return np.maximum(1e-9 * (hi - lo), 4 * _F32_EPS * np.maximum(np.abs(lo), np.abs(hi)))


MAX_EDGE_TOL = 1.0  # validate(tol=...): at most a whole span outside counts as "on the edge"
MAX_GRID_POINTS = 10**7  # grid(): 160 MB of float64 actions in 2-D


@dataclass(frozen=True)
class ActionBox:
    """Axis-aligned box of actions.

    Attributes:
        lower, upper: per-dimension bounds (tuples of floats, ``lower < upper``, at least one dim).
        names/units: for messages and plots (empty, or one per dim).

    Raises:
        ShapeError: bounds of different lengths, no dims, non-numeric bounds, or names/units not
            one per dim. NonFiniteError: NaN/inf bounds. ConfigError: ``lower >= upper`` in a dim.
    """

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    names: tuple[str, ...] = ()
    units: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        def bounds(v) -> tuple[float, ...]:
            if isinstance(v, str | bytes) or not hasattr(v, "__iter__"):  # a string would be read char by char
                raise ShapeError(f"box bounds must be sequences of numbers, got {self.lower!r}, {self.upper!r}")
            try:
                return tuple(real_scalar(b, "a box bound", ShapeError) for b in v)
            except ShapeError as exc:  # a bound that is not one real number (a bool, a string, an array)
                raise ShapeError(f"box bounds must be sequences of numbers, got {self.lower!r}, "
                                 f"{self.upper!r}") from exc

        lo, hi = bounds(self.lower), bounds(self.upper)
        if len(lo) != len(hi) or not lo:
            raise ShapeError(f"box lower and upper need one bound per dim (at least one), got {len(lo)} and {len(hi)}")
        if not all(math.isfinite(v) for v in lo + hi):
            raise NonFiniteError(f"box bounds must be finite, got lower {lo}, upper {hi}")
        bad = [d for d in range(len(lo)) if not lo[d] < hi[d]]
        if bad:
            d = bad[0]
            raise ConfigError(f"box dim {d} needs lower < upper, got [{lo[d]:g}, {hi[d]:g}]")
        for name in ("names", "units"):
            v = tuple(getattr(self, name))
            if v and len(v) != len(lo):
                raise ShapeError(f"box {name} must be empty or one per dim ({len(lo)}), got {v!r}")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)

    @property
    def dim(self) -> int:
        return len(self.lower)

    def lo(self) -> torch.Tensor:
        return torch.tensor(self.lower, dtype=torch.float64)

    def hi(self) -> torch.Tensor:
        return torch.tensor(self.upper, dtype=torch.float64)

    def to_unit(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.lo()) / (self.hi() - self.lo())

    def from_unit(self, u: torch.Tensor) -> torch.Tensor:
        return self.lo() + u * (self.hi() - self.lo())

    def validate(self, x, name: str = "action", tol: float | None = None) -> torch.Tensor:
        """Check shape ``(..., dim)``, finiteness and that ``x`` lies in the box; return it as a tensor.

        Values within the tolerance of an edge are clamped onto it. ``tol``: None for
        :func:`edge_tolerance` (a float32 1.1 Hz is on the edge), else that fraction of each
        dim's span (0: strictly inside or on the box).
        """
        if tol is not None:
            t = real_or_nan(tol)  # a number or a 0-d array/tensor; not a bool or a string
            if not 0.0 <= t <= MAX_EDGE_TOL:  # NaN fails too (it once let every action through)
                raise ConfigError(f"tol must be a number in [0, {MAX_EDGE_TOL:g}] (a fraction of each dim's span "
                                  f"within which a value just outside is put on the edge), got {tol!r}")
            tol = t
        x = as_tensor(x, name=name)
        if x.shape[-1:] != (self.dim,):
            raise ShapeError(f"{name} must end in {self.dim} values {self.names}; got shape {tuple(x.shape)}")
        check_finite(x, name)
        lo, hi = self.lo(), self.hi()
        tol = torch.as_tensor(edge_tolerance(self.lower, self.upper) if tol is None else
                              float(tol) * (np.asarray(self.upper, float) - np.asarray(self.lower, float)), dtype=x.dtype)
        bad = (x < lo - tol) | (x > hi + tol)
        if bool(bad.any()):
            idx = tuple(int(i) for i in bad.nonzero()[0])
            d = idx[-1]
            label = self.names[d] if self.names else f"dim {d}"
            unit = f" {self.units[d]}" if self.units else ""
            row = f" (row {idx[0] + 1})" if x.dim() == 2 and x.shape[0] > 1 else ""
            raise OutOfDomainError(  # repr: a value just outside the box never prints as its edge
                f"{name}{row} {label}={float(x[idx])!r}{unit} is outside the trained box "
                f"[{self.lower[d]:g}, {self.upper[d]:g}]{unit}"
            )
        if bool(((x < lo) | (x > hi)).any()):  # on the edge to within the tolerance
            x = torch.minimum(torch.maximum(x, lo), hi)
        return x

    def grid_shape(self, n: int | tuple[int, ...], name: str = "grid points") -> tuple[int, ...]:
        """``n`` (an int, or one per dim) as points per dim, each an int >= 1 (ConfigError / ShapeError)."""
        if is_int(n):
            ns = (int(n),) * self.dim
        elif isinstance(n, tuple | list):
            if len(n) != self.dim:
                raise ShapeError(f"{name} needs one count per box dim ({self.dim}), got {n!r}")
            if not all(is_int(k) for k in n):
                raise ConfigError(f"{name} must be ints >= 1, got {n!r}")
            ns = tuple(int(k) for k in n)
        else:
            raise ConfigError(f"{name} must be an int >= 1 or one int per box dim, got {n!r}")
        if min(ns) < 1:
            raise ConfigError(f"{name} must be >= 1 per dim, got {n!r}")
        return ns

    def grid(self, n: int | tuple[int, ...]) -> torch.Tensor:
        """A full grid ``(prod(n), dim)`` over the box (``n`` points per dim, each >= 1)."""
        ns = self.grid_shape(n)
        if math.prod(ns) > MAX_GRID_POINTS:
            raise ConfigError(f"a grid of {' x '.join(map(str, ns))} = {math.prod(ns):,} points is more than "
                              f"{MAX_GRID_POINTS:,}; use fewer points per dim")
        axes = [torch.linspace(lo, hi, k, dtype=torch.float64) for lo, hi, k in zip(self.lower, self.upper, ns, strict=True)]
        mesh = torch.meshgrid(*axes, indexing="ij")
        return torch.stack([m.reshape(-1) for m in mesh], -1)
