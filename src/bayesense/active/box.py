"""The action box: bounds, validation, and the map to the unit cube the optimizer works in."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..errors import OutOfDomainError, ShapeError
from ..gaussian import as_tensor, check_finite


@dataclass(frozen=True)
class ActionBox:
    """Axis-aligned box of actions.

    Attributes:
        lower, upper: per-dimension bounds (tuples of floats). names/units: for messages and plots.
    """

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    names: tuple[str, ...] = ()
    units: tuple[str, ...] = ()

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

    def validate(self, x, name: str = "action", tol: float = 1e-9) -> torch.Tensor:
        """Check shape ``(..., dim)``, finiteness and that ``x`` lies in the box; return it as a tensor."""
        x = as_tensor(x, name=name)
        if x.shape[-1:] != (self.dim,):
            raise ShapeError(f"{name} must end in {self.dim} values {self.names}; got shape {tuple(x.shape)}")
        check_finite(x, name)
        lo, hi = self.lo(), self.hi()
        span = hi - lo
        bad = (x < lo - tol * span) | (x > hi + tol * span)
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
        return x

    def grid(self, n: int | tuple[int, ...]) -> torch.Tensor:
        """A full grid ``(prod(n), dim)`` over the box (``n`` points per dim)."""
        ns = (n,) * self.dim if isinstance(n, int) else tuple(n)
        axes = [torch.linspace(lo, hi, k, dtype=torch.float64) for lo, hi, k in zip(self.lower, self.upper, ns, strict=True)]
        mesh = torch.meshgrid(*axes, indexing="ij")
        return torch.stack([m.reshape(-1) for m in mesh], -1)
