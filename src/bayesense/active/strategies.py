"""Action-selection strategies behind one interface (paper 000 §IV-B).

Every strategy maps (step index, current belief) to the next action. Step 1 is always the
normalization action (f = 0.5 Hz, φ = 0 in the viscosity experiment) for every strategy; a
strategy only decides steps 2, 3, ...

- :class:`RandomStrategy`: uniform over the trained box.
- :class:`GridStrategy`: a grid covering the box, visited over the run (boustrophedon order).
- :class:`FrequencyStrategy`: the first action dim increases over the run, the others fixed.
- :class:`ActiveStrategy`: maximizes I(θ; y | x) with the real-time optimizer.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import ClassVar

import torch

from ..checks import as_int, is_int
from ..errors import ConfigError, ShapeError
from ..gaussian import Gaussian
from .box import ActionBox
from .mi import InformationObjective
from .optimize import (
    OPTIMIZER_OPTIONS,
    OptimizeResult,
    check_optimizer_options,
    check_time_cap,
    optimize_action,
    scoring_grid_for,
)

ACTIVE_OPTIONS = ("time_cap_s", "optimizer_options", "objective_factory")  # options of "active" only


@dataclass(frozen=True)
class Selection:
    """A chosen action and how it was chosen.

    Attributes:
        action: ``(Dx,)`` model units. select_ms: wall-clock time spent choosing.
        mi: predicted information gain (nats) where known. detail: optimizer result, if any.
    """

    action: torch.Tensor
    select_ms: float
    mi: float | None = None
    detail: OptimizeResult | None = None


@dataclass
class Strategy:
    """Base class. ``first_action`` is used at step 1 by every strategy.

    Args:
        box: the trained action box. first_action: the normalization action, ``(Dx,)`` inside the
            box. num_steps: run length, an int >= 1.

    Raises:
        ConfigError: ``box`` not an ActionBox, ``num_steps`` not an int >= 1. ShapeError /
        OutOfDomainError / NonFiniteError: ``first_action`` not ``(Dx,)`` finite values in the box.
    """

    box: ActionBox
    first_action: tuple[float, ...]
    num_steps: int = 20
    name: str = field(default="base", init=False)
    # whether select() reads the belief; when not, a run may choose every action before its first
    # recording (the same actions: the generator is the only other input)
    adaptive: ClassVar[bool] = False

    def __post_init__(self) -> None:
        if not isinstance(self.box, ActionBox):
            raise ConfigError(f"box must be an ActionBox, got {self.box!r}")
        x = self.box.validate(self.first_action, name="first_action")
        if x.dim() != 1:
            raise ShapeError(f"first_action must be one action ({self.box.dim},), got shape {tuple(x.shape)}")
        self.first_action = tuple(float(v) for v in x.detach().tolist())
        n = self.num_steps
        if not (is_int(n) and n >= 1):
            raise ConfigError(f"num_steps must be an int >= 1, got {n!r}")
        self.num_steps = int(n)

    def select(self, step: int, belief: Gaussian, generator: torch.Generator) -> Selection:
        """Next action at 1-based ``step`` given the current ``belief``.

        Past ``num_steps``, the grid strategy starts its serpentine again and the frequency
        strategy stays at the top frequency.

        Raises:
            ConfigError: ``step`` not an integer >= 1 (an integral float such as 2.0 is one).
        """
        t0 = time.perf_counter()
        k = as_int(step)
        if k is None or k < 1:
            raise ConfigError(f"step must be an integer >= 1 (1-based), got {step!r}")
        step = k
        if step == 1:
            x = torch.tensor(self.first_action, dtype=torch.float64)
            return Selection(x, (time.perf_counter() - t0) * 1e3)
        return self._select(step, belief, generator, t0)

    def _select(self, step, belief, generator, t0) -> Selection:  # pragma: no cover - abstract
        raise NotImplementedError


@dataclass
class RandomStrategy(Strategy):
    name: str = field(default="random", init=False)

    def _select(self, step, belief, generator, t0):
        u = torch.rand(self.box.dim, generator=generator, dtype=torch.float64)
        return Selection(self.box.from_unit(u), (time.perf_counter() - t0) * 1e3)


@dataclass
class GridStrategy(Strategy):
    """A grid of ``num_steps - 1`` (rounded up to a rectangle) points visited in serpentine order."""

    name: str = field(default="grid", init=False)

    def points(self) -> torch.Tensor:
        n = max(1, self.num_steps - 1)
        if self.box.dim == 1:
            return self.box.grid(n)
        nf = math.ceil(math.sqrt(n))
        na = math.ceil(n / nf)
        rows = []
        fs = torch.linspace(self.box.lower[0], self.box.upper[0], nf, dtype=torch.float64)
        angs = torch.linspace(self.box.lower[1], self.box.upper[1], na, dtype=torch.float64)
        for i, f in enumerate(fs):
            order = angs if i % 2 == 0 else angs.flip(0)
            for a in order:
                rows.append(torch.stack([f, a]))
        return torch.stack(rows)

    def _select(self, step, belief, generator, t0):
        pts = self.points()
        x = pts[(step - 2) % pts.shape[0]]
        return Selection(x, (time.perf_counter() - t0) * 1e3)


@dataclass
class FrequencyStrategy(Strategy):
    """Frequency increasing linearly from the box's low to high end over steps 2..num_steps; φ = 0."""

    name: str = field(default="frequency", init=False)

    def _select(self, step, belief, generator, t0):
        n = max(1, self.num_steps - 1)
        frac = 0.0 if n == 1 else (step - 2) / (n - 1)
        frac = min(max(frac, 0.0), 1.0)
        f = self.box.lower[0] + frac * (self.box.upper[0] - self.box.lower[0])
        rest = [0.0 if lo <= 0.0 <= hi else 0.5 * (lo + hi) for lo, hi in zip(self.box.lower[1:], self.box.upper[1:], strict=True)]
        return Selection(torch.tensor([f, *rest], dtype=torch.float64), (time.perf_counter() - t0) * 1e3)


@dataclass
class ActiveStrategy(Strategy):
    """MI maximization with the real-time optimizer (time cap default 500 ms, as the paper)."""

    gp: object = None
    time_cap_s: float = 0.5
    optimizer_options: dict = field(default_factory=dict)
    objective_factory: object = None  # belief -> objective; default InformationObjective(gp, mean, cov)
    name: str = field(default="active", init=False)
    adaptive: ClassVar[bool] = True

    def __post_init__(self):
        super().__post_init__()
        self.time_cap_s = check_time_cap(self.time_cap_s)  # here, not only in the search: _select passes what is left of it
        params = getattr(self.gp, "params", None)
        if not (hasattr(params, "lengthscale") and hasattr(self.gp, "input_dim")
                and (self.objective_factory is not None or hasattr(self.gp, "partial_moments"))):
            raise ConfigError(f"the active strategy needs a sensor model (a GP) as gp, got {self.gp!r}")
        if self.gp.input_dim <= self.box.dim:
            raise ShapeError(f"the sensor model has {self.gp.input_dim} inputs; the box's {self.box.dim} action dims "
                             "leave none for the hidden parameter")
        if self.objective_factory is not None and not callable(self.objective_factory):
            raise ConfigError(f"objective_factory must be callable (belief -> objective), got {self.objective_factory!r}")
        if not isinstance(self.optimizer_options, dict):
            raise ConfigError(f"optimizer_options must be a dict, got {self.optimizer_options!r}")
        if "generator" in self.optimizer_options:
            raise ConfigError("optimizer_options cannot set generator: the run passes its own to select()")
        check_optimizer_options(self.box, **self.optimizer_options)  # once, not at every selection

    def search(self, objective, generator: torch.Generator | None, time_cap_s: float | None = None) -> OptimizeResult:
        """Maximize ``objective`` as this strategy does: the model's scoring grid (aligned with the
        objective's ``crease_nodes`` if it has any), the objective's suggested starts (if any), the
        strategy's time cap (or ``time_cap_s``) and optimizer options."""
        opts = {"grid_points": scoring_grid_for(self.gp, self.box, align=getattr(objective, "crease_nodes", None)),
                "candidates": getattr(objective, "suggested_starts", None), **self.optimizer_options}
        cap = self.time_cap_s if time_cap_s is None else time_cap_s
        return optimize_action(objective, self.box, time_cap_s=cap, generator=generator, **opts)

    def _select(self, step, belief, generator, t0):
        if self.objective_factory is not None:
            objective = self.objective_factory(belief)
        else:
            if not (hasattr(belief, "mean") and hasattr(belief, "cov")):
                raise ConfigError(f"the active strategy needs the current belief (a Gaussian) from step 2 on, got {belief!r}")
            objective = InformationObjective(self.gp, belief.mean, belief.cov, box=self.box)
        # the cap counts from the start of the selection: building the objective (its belief-only
        # terms) is part of the step's time
        res = self.search(objective, generator, max(0.0, self.time_cap_s - (time.perf_counter() - t0)))
        return Selection(res.x, (time.perf_counter() - t0) * 1e3, mi=res.value, detail=res)


STRATEGIES = ("active", "random", "grid", "frequency")


def check_strategy_name(name: str) -> str:
    """Raise :class:`ConfigError` unless ``name`` is one of ``STRATEGIES``."""
    if name not in STRATEGIES:
        raise ConfigError(f"unknown strategy {name!r}; expected one of {', '.join(STRATEGIES)}")
    return name


def make_strategy(name: str, box: ActionBox, first_action, num_steps: int = 20, gp=None, **kw) -> Strategy:
    """Build a strategy by name: one of ``STRATEGIES``.

    ``gp`` is used by "active" only; ``kw`` (:data:`ACTIVE_OPTIONS`: ``time_cap_s``,
    ``optimizer_options``, ``objective_factory``) are options of the active strategy and are
    refused for the others rather than silently ignored. Every option is checked here
    (ConfigError), ``first_action`` against the box.
    """
    check_strategy_name(name)
    if name == "active":
        if gp is None:
            raise ConfigError("the active strategy needs a sensor model (gp)")
        unknown = sorted(set(kw) - set(ACTIVE_OPTIONS))
        if unknown:
            raise ConfigError(f"unknown option(s) {', '.join(unknown)} for the active strategy; expected "
                              f"{', '.join(ACTIVE_OPTIONS)} (optimizer_options: {', '.join(OPTIMIZER_OPTIONS)})")
        return ActiveStrategy(box, first_action, num_steps, gp=gp, **kw)
    if kw:
        raise ConfigError(f"the {name} strategy takes no options; got {', '.join(sorted(kw))}")
    cls = {"random": RandomStrategy, "grid": GridStrategy, "frequency": FrequencyStrategy}[name]
    return cls(box, first_action, num_steps)
