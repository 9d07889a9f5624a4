"""Real-time action optimizer: batched multi-start projected gradient ascent with a hard time cap.

Paper 000 §III-D: gradient ascent from several starting points run in parallel, capped in wall-clock
time (500 ms there), anytime — when stopped it returns the best action seen, which is never worse
than the best starting point. Only action-dependent terms are recomputed inside the loop (the
objective caches belief terms, see :class:`bayesense.active.mi.InformationObjective`).

Procedure: (1) score a fixed coarse grid plus a few random points in one batch (no gradients);
(2) take the grid's local maxima, best first, as starting points (then the best of the rest, up to
``n_starts``); (3) run Adam on all of them at once in the unit
cube, projecting back onto the box after every step, halving the step size once on the first
stall; stop at convergence, ``max_iters`` or the time cap, whichever comes first.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from ..checks import is_finite_real, is_int
from ..errors import ConfigError, NonFiniteError, ShapeError
from ..gaussian import as_tensor
from .box import ActionBox

# the options of optimize_action besides the objective, the box and the time cap
OPTIMIZER_OPTIONS = ("grid_points", "n_random", "n_starts", "max_iters", "lr", "tol", "generator", "candidates",
                     "patience", "halvings", "patience_after_halving")


def _int_option(name: str, v, lo: int) -> int:
    if not (is_int(v) and v >= lo):
        raise ConfigError(f"{name} must be an int >= {lo}, got {v!r}")
    return int(v)


def _real_option(name: str, v, positive: bool) -> float:
    if not (is_finite_real(v) and (v > 0 if positive else v >= 0)):
        raise ConfigError(f"{name} must be a finite number {'>' if positive else '>='} 0, got {v!r}")
    return float(v)


def check_optimizer_options(box: ActionBox, **options) -> dict:
    """Validate options of :func:`optimize_action` (names in :data:`OPTIMIZER_OPTIONS`) for ``box``.

    Returns them checked: ints as ints, ``grid_points`` as a per-dim tuple, ``candidates`` as an
    ``(M, Dx)`` float64 tensor inside the box (detached) or None. Raises ConfigError for an
    unknown name or a bad value (ShapeError / OutOfDomainError / NonFiniteError for bad candidates).
    """
    if not isinstance(box, ActionBox):
        raise ConfigError(f"box must be an ActionBox, got {box!r}")
    unknown = sorted(set(options) - set(OPTIMIZER_OPTIONS))
    if unknown:
        raise ConfigError(f"unknown optimizer option(s) {', '.join(unknown)}; expected {', '.join(OPTIMIZER_OPTIONS)}")
    out = dict(options)
    if "grid_points" in out:
        out["grid_points"] = box.grid_shape(out["grid_points"], name="grid_points")
    for name, lo in (("n_random", 0), ("n_starts", 1), ("max_iters", 0), ("patience", 1), ("halvings", 0),
                     ("patience_after_halving", 1)):
        if name in out:
            out[name] = _int_option(name, out[name], lo)
    if "lr" in out:
        out["lr"] = _real_option("lr", out["lr"], positive=True)
    if "tol" in out:
        out["tol"] = _real_option("tol", out["tol"], positive=False)
    if out.get("generator") is not None and not isinstance(out["generator"], torch.Generator):
        raise ConfigError(f"generator must be a torch.Generator or None, got {out['generator']!r}")
    c = out.get("candidates")
    if c is not None:
        c = c.detach() if isinstance(c, torch.Tensor) else as_tensor(c, name="candidate action")
        out["candidates"] = box.validate(c, name="candidate action").reshape(-1, box.dim) if c.numel() else None
    return out


def scoring_grid_for(gp, box: ActionBox, action_dims=None, min_points: int = 11, max_points: int = 41,
                     per_lengthscale: float = 2.5, align=None) -> tuple[int, ...]:
    """Scoring-grid size per action dim: ``per_lengthscale`` points per GP lengthscale across the box.

    An SE-kernel GP cannot vary much within a lengthscale, so a grid with one point per lengthscale
    cannot step over an informative region entirely; gradient ascent then refines the best ones.
    Two per lengthscale (the default) also separate neighbouring local maxima of the MI: on the
    viscosity benchmark beliefs one per lengthscale reached 98.2 % of the 201×201 grid maximum at
    worst, two reached 99.5 %. At least ``min_points`` per dim: the information objective of a run
    with a noise model varies over shorter action scales than the GP (its grasp offset decorrelates
    over ~5°). With the 4 angles that the viscosity GP's 33° lengthscale gives, a late step of a
    run whose maximum lay at the box's edge between two visited angles was found at 84 %. Over 21
    states of viscosity runs, 6 angles (and ``lr`` 0.01 below) raised the median from 99.35 % to
    99.99 % of the 201×201 grid maximum and the worst from 82 % to 89.6 % (a peak narrower than
    the scoring grid's spacing), at 32 ms against 26 ms.

    The defaults (2.5 per lengthscale, 11 to 41 points: 41 frequencies × 11 angles on the
    viscosity box, 0.02 Hz × 5° apart) follow the model with the θ-scaled discrepancy and the
    fitted θ jitter, whose late-run objectives have several peaks within 5 % of each other,
    ~0.01 Hz wide and ~10° long: on 16 states of four runs, 33 × 6 found 95.4 % at worst, 41 × 11
    99.84 % (and 99.66 % against 99.37 % on 21 further states) for ~6 ms more per selection.

    ``align``: per action dim, None or the node coordinates of a piecewise-linear field inside the
    objective (:attr:`crease_nodes` of
    :class:`~bayesense.experiments.viscosity_noise.BiasedInformationObjective`). Such a field has
    creases at its nodes, and the objective's local maxima sit on them more often than anywhere
    else (in late viscosity-run states, the maximum along the angle was a crease in 3 of the 3
    worst searches). When the ``n_d`` nodes are evenly spaced from the box's lower to its upper
    edge, the dim gets the smallest size from the rule above, or more, whose points include every
    node (``n - 1`` a multiple of ``n_d - 1``; this may exceed ``max_points``): 41 × 11 becomes
    49 × 13 on the viscosity box with its 13 × 13 noise-field nodes. Other node sets are ignored.
    Over 768 states of 96 benchmark runs this alone cut the searches below 99 % of the 201×201 grid
    maximum from 15 to 3 (with 8 starts and the step halving of :func:`optimize_action`, to 0).
    """
    _int_option("min_points", min_points, 1)
    _int_option("max_points", max_points, min_points)
    _real_option("per_lengthscale", per_lengthscale, positive=True)
    ls = getattr(getattr(gp, "params", None), "lengthscale", None)
    if ls is None or not hasattr(gp, "input_dim"):
        raise ConfigError(f"gp must be a bayesense GP (its lengthscales size the grid), got {gp!r}")
    if not isinstance(box, ActionBox):
        raise ConfigError(f"box must be an ActionBox, got {box!r}")
    dims = list(range(gp.input_dim - box.dim, gp.input_dim)) if action_dims is None else list(action_dims)
    if len(dims) != box.dim or not all(is_int(d) and 0 <= d < gp.input_dim for d in dims):
        raise ShapeError(f"action_dims must be {box.dim} input dim(s) of the model (0 … {gp.input_dim - 1}), "
                         f"got {action_dims!r}")
    align = (None,) * len(dims) if align is None else tuple(align)
    if len(align) != len(dims):
        raise ShapeError(f"align needs one entry per action dim ({len(dims)}), got {len(align)}")
    out = []
    for d, lo, hi, nodes in zip(dims, box.lower, box.upper, align, strict=True):
        n = int(min(max(math.ceil(per_lengthscale * (hi - lo) / float(ls[d])) + 1, min_points), max_points))
        step = _even_steps(nodes, lo, hi)
        if step:
            n = 1 + step * max(1, math.ceil((n - 1) / step))
        out.append(n)
    return tuple(out)


def _even_steps(nodes, lo: float, hi: float) -> int:
    """``len(nodes) - 1`` if ``nodes`` are evenly spaced from ``lo`` to ``hi`` (to 1e-9 of the span), else 0."""
    if nodes is None:
        return 0
    v = np.asarray(torch.as_tensor(nodes, dtype=torch.float64).detach(), dtype=float).reshape(-1)
    if v.size < 2 or not np.all(np.isfinite(v)):
        return 0
    tol = 1e-9 * (hi - lo)
    if np.abs(v - np.linspace(lo, hi, v.size)).max() > tol:
        return 0
    return int(v.size - 1)


def _start_indices(vals: torch.Tensor, grid_shape: tuple[int, ...], n_grid: int, k: int,
                   n_peak: int | None = None, points: torch.Tensor | None = None) -> torch.Tensor:
    """The ``k`` starting points: the scoring grid's local maxima, best first, then the best of the rest.

    ``vals`` holds the grid's values first, then the given candidates (up to ``n_peak``, ranked
    with the local maxima), then the random points (ranked with the rest). With ``points`` (the
    candidates' coordinates) a point equal to one already chosen is skipped.

    A local maximum is a grid point at least as high as every neighbour of its 3×3(×…) block.
    Taking the best ``k`` points instead put every start on the one or two highest ridges, which
    the starts then climbed together, and missed a separate peak that was higher between grid
    points: a late step of a viscosity run ended at 96 % of the 201×201 grid maximum from a box
    corner while the maximum lay on a ridge whose grid points were all below the corner's value.
    """
    g = vals[:n_grid].reshape(grid_shape)
    nb = g.clone()
    for d in range(g.dim()):  # the 3^D-block maximum as D one-dimensional running maxima
        if g.shape[d] > 1:
            pad = torch.full_like(nb.narrow(d, 0, 1), -math.inf)
            ext = torch.cat([pad, nb, pad], dim=d)
            n = g.shape[d]
            nb = torch.maximum(torch.maximum(ext.narrow(d, 0, n), ext.narrow(d, 1, n)), ext.narrow(d, 2, n))
    is_peak = torch.zeros_like(vals, dtype=torch.bool)
    is_peak[:n_grid] = (g >= nb).reshape(-1)
    is_peak[n_grid:n_grid if n_peak is None else n_peak] = True
    order = torch.argsort(vals, descending=True)
    ranked = torch.cat([order[is_peak[order]], order[~is_peak[order]]])
    if points is None:
        return ranked[:k]
    # distinct starts only: a visited action can coincide with a grid point (a box corner)
    pts = points.detach().numpy()
    out: list[int] = []
    for i in ranked.tolist():
        if all(np.abs(pts[i] - pts[j]).max() > 1e-9 for j in out):
            out.append(i)
            if len(out) == k:
                break
    return torch.tensor(out, dtype=torch.long)


@dataclass(frozen=True)
class OptimizeResult:
    """Outcome of :func:`optimize_action`.

    Attributes:
        x: ``(Dx,)`` best action found (model units). value: objective there.
        seconds: wall-clock time used. iterations: gradient steps taken. evaluations: actions scored.
        stopped_by: "converged", "max_iters" or "time_cap". start_value: best value among the starts.
    """

    x: torch.Tensor
    value: float
    seconds: float
    iterations: int
    evaluations: int
    stopped_by: str
    start_value: float


def check_time_cap(value, name: str = "time_cap_s", unit: str = "seconds", positive: bool = False) -> float:
    """A search's wall-clock cap: a number ≥ 0 (> 0 with ``positive``; ``math.inf``: no cap)."""
    from ..checks import real_or_nan
    from ..errors import ConfigError

    v = real_or_nan(value)  # a number, or a 0-d / one-value array or tensor; not a bool, a string or None
    if math.isnan(v) or v < 0 or (positive and v == 0):
        raise ConfigError(f"{name} must be a number of {unit} {'>' if positive else '>='} 0 (inf: no cap), "
                          f"got {value!r}")
    return v


SCORE_PARTS = 4


def _score(objective, X: torch.Tensor, deadline: float) -> tuple[torch.Tensor, int]:
    """The objective at the scoring points ``X``, within the cap: ``(values (-inf where unscored), count)``.

    The first part (every :data:`SCORE_PARTS`-th point, a coarse cover of the whole box) is always
    scored; the rest in one batch when its time, extrapolated from the first part's, fits before
    the deadline, else part by part with the deadline checked between parts. Values do not depend
    on the batching (the objectives evaluate each point on its own).
    """
    n = X.shape[0]
    vals = torch.full((n,), -math.inf, dtype=torch.float64)
    parts = min(SCORE_PARTS, n)

    def objective(x, f=objective):  # a few calls per search: check what the objective returns
        v = f(x)
        if not (isinstance(v, torch.Tensor) and v.shape == (x.shape[0],) and v.is_floating_point()):
            raise ShapeError(f"the objective must return a float tensor of shape ({x.shape[0]},) for "
                             f"{x.shape[0]} actions, got {v!r:.80}")
        return v

    with torch.no_grad():
        t = time.perf_counter()
        vals[0::parts] = objective(X[0::parts])
        done = -(-n // parts)
        if parts == 1:
            return vals, done
        now = time.perf_counter()
        if now + (now - t) * (parts - 1) < deadline:
            rest = torch.arange(n) % parts != 0
            vals[rest] = objective(X[rest])
            return vals, n
        for i in range(1, parts):
            if time.perf_counter() >= deadline:
                break
            vals[i::parts] = objective(X[i::parts])
            done += X[i::parts].shape[0]
    return vals, done


def optimize_action(
    objective: Callable[[torch.Tensor], torch.Tensor],
    box: ActionBox,
    *,
    time_cap_s: float = 0.5,
    grid_points: int | tuple[int, ...] = 8,
    n_random: int = 16,
    n_starts: int = 8,
    max_iters: int = 60,
    lr: float = 0.01,
    tol: float = 1e-6,
    generator: torch.Generator | None = None,
    candidates: torch.Tensor | None = None,
    patience: int = 5,
    halvings: int = 1,
    patience_after_halving: int = 3,
) -> OptimizeResult:
    """Maximize ``objective`` over ``box``.

    Args:
        objective: maps actions ``(B, Dx)`` (model units) to values ``(B,)``; differentiable. If
            it also has ``value_and_grad(x) -> (values (B,), d values / d x (B, Dx))``, the
            gradient steps use that (no autograd graph), as the information objectives of
            :mod:`bayesense.active.mi` and :mod:`bayesense.experiments.viscosity_noise` do; it
            must agree with ``objective(x)`` (a subclass that overrides ``__call__`` overrides
            it too).
        box: the action box.
        time_cap_s: hard wall-clock cap (seconds); the best action seen so far is returned when hit.
            It bounds the scoring too, except for its first part (:func:`_score`: a coarse cover
            of the box, so that there is an action to return) and any single objective call.
        grid_points: points per dimension of the coarse scoring grid (an int, or one per dim;
            :func:`scoring_grid_for` sizes it from a GP's lengthscales).
        n_random: extra uniformly random scoring points (drawn with ``generator``).
        n_starts: gradient-ascent starts (the best scored points).
        max_iters: maximum gradient steps.
        lr: Adam step size in unit-cube coordinates. 0.01 (0.008 Hz, 0.5° on the viscosity box):
            the MI ridges along the drive frequency are ~0.01 Hz wide and Adam's first steps move
            every coordinate by about ``lr``; with 0.03 the start on the ridge of the broad belief's
            first-step objective overshot it and the search ended at 97.8 % of the 201×201 grid
            maximum.
        tol, patience: the search stalls when no start improved the best value by more than
            ``tol`` (relative) for ``patience`` steps.
        halvings, patience_after_halving: on a stall, halve the step size and go on (stalling
            then after ``patience_after_halving`` steps), at most ``halvings`` times; the next
            stall stops the search. Late in a viscosity run the maximum is often a crest
            ~0.01 Hz wide, about one Adam step: the starts oscillated across it and stalled
            below its top. Over 768 states of 96 benchmark runs (with the aligned scoring grid
            of :func:`scoring_grid_for` and 8 starts) one halving took the worst search from
            98.70 % to 99.39 % of the 201×201 grid maximum and the median from 100.04 % to
            100.07 %, for ~6 ms more (median search 30 ms, against 22 ms with the previous 6
            starts, no halving and the unaligned grid, whose worst was 95.2 %; one thread).
        n_starts: 8; with 6, the visited actions (ranked with the grid's local maxima, and many of
            them near-optimal late in a run) took every start in one state of 384, and a higher
            peak on an unvisited crease was never climbed (96.7 %; with 8, 98.70 % at worst).
        generator: randomness for the random scoring points (None: no random points).
        candidates: ``(M, Dx)`` further actions (model units, inside the box) scored with the
            grid and ranked with its local maxima as starts. The active strategy passes the actions
            a run has already visited (``objective.suggested_starts``): late in a run the most
            informative action often lies within 0.01 Hz of one of them, where the grasp offset is
            already known, on a peak narrower than the scoring grid's spacing.

    Raises:
        ConfigError: a bad option (checked once, here: :func:`check_optimizer_options`).
        NonFiniteError: the objective is NaN or +inf at a scored action. ShapeError: it returns
            something other than one float per action.
    """
    time_cap_s = check_time_cap(time_cap_s)
    t0 = time.perf_counter()
    deadline = t0 + time_cap_s
    if not callable(objective):
        raise ConfigError(f"objective must be callable (actions (n, dim) -> values (n,)), got {objective!r}")
    if not isinstance(box, ActionBox):
        raise ConfigError(f"box must be an ActionBox, got {box!r}")
    opts = check_optimizer_options(
        box, grid_points=grid_points, n_random=n_random, n_starts=n_starts, max_iters=max_iters, lr=lr, tol=tol,
        generator=generator, candidates=candidates, patience=patience, halvings=halvings,
        patience_after_halving=patience_after_halving)
    grid_shape, candidates = opts["grid_points"], opts["candidates"]
    cand = box.to_unit(box.grid(grid_shape))
    n_grid = cand.shape[0]
    n_peak = n_grid
    if candidates is not None:
        extra = box.to_unit(candidates).clamp(0.0, 1.0)
        cand = torch.cat([cand, extra])
        n_peak += extra.shape[0]
    if generator is not None and n_random > 0:
        cand = torch.cat([cand, torch.rand(n_random, box.dim, generator=generator, dtype=torch.float64)])
    vals, evaluations = _score(objective, box.from_unit(cand), deadline)
    bad = torch.isnan(vals) | (vals == math.inf)
    if bool(bad.any()):
        i = int(bad.nonzero()[0, 0])
        raise NonFiniteError(f"the objective is NaN/inf at {int(bad.sum())} of {evaluations} scored actions "
                             f"(first at {box.from_unit(cand[i]).tolist()}); finite values are required")
    best_i = int(torch.argmax(vals))
    if evaluations < cand.shape[0]:  # the cap fell during the scoring: the best scored point
        u_best = cand[best_i]
        return OptimizeResult(x=box.from_unit(u_best).detach(), value=float(vals[best_i]),
                              seconds=time.perf_counter() - t0, iterations=0, evaluations=evaluations,
                              stopped_by="time_cap", start_value=float(vals[best_i]))
    best_val, best_u = float(vals[best_i]), cand[best_i].clone()
    start_value = best_val
    k = min(n_starts, cand.shape[0])
    # an objective that gives its own gradient (value_and_grad(x) -> (values, d values / d x)) is
    # differentiated in closed form; any other through autograd
    value_and_grad = getattr(objective, "value_and_grad", None)
    u = cand[_start_indices(vals, grid_shape, n_grid, k, n_peak, cand)].clone()
    if value_and_grad is None:
        u.requires_grad_(True)
    span = box.hi() - box.lo()
    # Adam (Kingma & Ba 2015, torch.optim.Adam's defaults) written out: the first construction of a
    # torch.optim optimizer in a process imports torch._dynamo (~1 s), which broke the time cap.
    b1, b2, eps = 0.9, 0.999, 1e-8
    m1 = torch.zeros_like(u, requires_grad=False)
    m2 = torch.zeros_like(u, requires_grad=False)
    stopped_by = "max_iters"
    it = 0
    stall = 0
    for it in range(1, max_iters + 1):
        if time.perf_counter() >= deadline:
            stopped_by = "time_cap"
            it -= 1
            break
        if value_and_grad is None:
            v = objective(box.from_unit(u))
        else:
            v, gx = value_and_grad(box.from_unit(u))
        evaluations += k
        with torch.no_grad():
            j = int(torch.argmax(v))
            stall = 0 if float(v[j]) > best_val + tol * max(abs(best_val), 1e-12) else stall + 1
            if float(v[j]) > best_val:
                best_val, best_u = float(v[j]), u[j].detach().clone()
        if stall >= patience:
            if halvings <= 0:
                stopped_by = "converged"
                break
            halvings -= 1
            lr *= 0.5
            patience, stall = patience_after_halving, 0
        if value_and_grad is None:
            if not v.requires_grad:
                raise ConfigError("the objective's values do not depend on the action through autograd (a constant, "
                                  "or computed outside torch): gradient ascent needs a differentiable objective, or "
                                  "one with value_and_grad(x) -> (values, gradients)")
            (g,) = torch.autograd.grad(v.sum(), u)  # ascent direction; starts are independent
        else:
            g = gx * span  # chain rule to the unit cube
        with torch.no_grad():
            m1.mul_(b1).add_(g, alpha=1 - b1)
            m2.mul_(b2).addcmul_(g, g, value=1 - b2)
            denom = (m2.sqrt() / math.sqrt(1 - b2**it)).add_(eps)
            u.addcdiv_(m1, denom, value=lr / (1 - b1**it))
            u.clamp_(0.0, 1.0)
    return OptimizeResult(
        x=box.from_unit(best_u).detach(),
        value=best_val,
        seconds=time.perf_counter() - t0,
        iterations=it,
        evaluations=evaluations,
        stopped_by=stopped_by,
        start_value=start_value,
    )
