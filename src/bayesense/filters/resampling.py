r"""Resampling schemes as interchangeable pure functions.

Every scheme has the signature ``scheme(weights (*b, N), generator) -> indices (*b, N)`` (int64,
ancestors in ``0..N-1``) and is unbiased: the expected number of offspring of particle ``i`` is
:math:`N w_i` (Douc, Cappé & Moulines 2005, "Comparison of resampling schemes for particle
filtering"; Chopin & Papaspiliopoulos 2020, Ch. 9). ``weights`` need not be exactly normalized
(they are divided by their sum) and particles of weight zero are never selected.

* :func:`systematic` — one uniform per trial, points :math:`(i + U)/N` (lowest variance in
  practice; the default).
* :func:`stratified` — one uniform per stratum, :math:`(i + U_i)/N`.
* :func:`multinomial` — :math:`N` i.i.d. draws.
* :func:`residual` — :math:`\lfloor N w_i \rfloor` deterministic copies, the rest multinomial on
  the residual weights.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from ..checks import as_int
from ..errors import ConfigError, NonFiniteError, OutOfDomainError, ShapeError

Tensor = torch.Tensor
Resampler = Callable[[Tensor, torch.Generator], Tensor]


def _cdf(weights: Tensor) -> Tensor:
    c = torch.cumsum(weights, dim=-1)
    return c / c[..., -1:]


def _invert(cdf: Tensor, points: Tensor) -> Tensor:
    """Ancestors: the first ``i`` with ``cdf_i > point`` (zero-weight particles never chosen)."""
    idx = torch.searchsorted(cdf.contiguous(), points.contiguous(), right=True)
    return idx.clamp_max(cdf.shape[-1] - 1)


def _ancestors_from_counts_below(E: Tensor) -> Tensor:
    """Sorted ancestors ``(*b, N)`` from ``E_i`` = number of (sorted) points below ``cdf_i``, ``(*b, N)``.

    Slot ``k``'s ancestor is the first ``i`` with ``E_i > k``, i.e. ``#{i : E_i <= k}``: a histogram
    of ``E`` and a cumulative sum — O(N), no binary searches (``searchsorted`` is ~5x slower here).
    """
    N = E.shape[-1]
    hist = torch.zeros((*E.shape[:-1], N + 1), dtype=torch.int64).scatter_add_(-1, E, torch.ones_like(E))
    return torch.cumsum(hist[..., :N], dim=-1).clamp_max(N - 1)


def _systematic(weights: Tensor, generator: torch.Generator) -> Tensor:
    """Systematic resampling: points ``(k + U) / N`` with one ``U ~ U[0, 1)`` per trial.

    Args:
        weights: ``(*b, N)`` non-negative. generator: the random stream.

    Returns:
        ``(*b, N)`` int64 ancestor indices (sorted).
    """
    N = weights.shape[-1]
    u = torch.rand((*weights.shape[:-1], 1), generator=generator, dtype=weights.dtype)
    # number of points (k + U)/N below cdf_i: #{k >= 0 : k < N cdf_i - U} = ceil(N cdf_i - U)
    E = torch.ceil(N * _cdf(weights) - u).clamp_(0, N).to(torch.int64)
    return _ancestors_from_counts_below(E)


def _stratified(weights: Tensor, generator: torch.Generator) -> Tensor:
    """Stratified resampling: points ``(k + U_k) / N`` with independent ``U_k ~ U[0, 1)``.

    Args:
        weights: ``(*b, N)``. generator: the random stream.

    Returns:
        ``(*b, N)`` int64 ancestor indices (sorted).
    """
    N = weights.shape[-1]
    u = torch.rand(weights.shape, generator=generator, dtype=weights.dtype)
    # points below a = N cdf_i: every k < floor(a), plus k = floor(a) when U_k < a - floor(a)
    a = N * _cdf(weights)
    j = torch.floor(a).clamp_(0, N)
    ji = j.to(torch.int64)
    extra = (ji < N) & (torch.gather(u, -1, ji.clamp_max(N - 1)) < a - j)
    return _ancestors_from_counts_below(ji + extra.to(torch.int64))


def _multinomial(weights: Tensor, generator: torch.Generator) -> Tensor:
    """Multinomial resampling: ``N`` i.i.d. ancestors with probabilities ``w``.

    Args:
        weights: ``(*b, N)``. generator: the random stream.

    Returns:
        ``(*b, N)`` int64 ancestor indices (in draw order).
    """
    u = torch.rand(weights.shape, generator=generator, dtype=weights.dtype)
    return _invert(_cdf(weights), u)


def offspring_counts(indices: Tensor, num_particles: int) -> Tensor:
    """Number of offspring of each particle ``(*b, N)`` from ancestor indices ``(*b, M)``."""
    N = as_int(num_particles)
    if N is None or N < 1:
        raise ConfigError(f"num_particles must be an integer >= 1, got {num_particles!r}")
    num_particles = N
    _check_index_tensor(indices, "indices")
    if indices.numel() and (int(indices.min()) < 0 or int(indices.max()) >= num_particles):
        raise OutOfDomainError(f"ancestor indices must lie in 0..{num_particles - 1}; got "
                               f"{int(indices.min())}..{int(indices.max())}")
    counts = torch.zeros((*indices.shape[:-1], num_particles), dtype=torch.int64)
    return counts.scatter_add_(-1, indices, torch.ones_like(indices))


def _counts_to_indices(counts: Tensor) -> Tensor:
    """Ancestor indices ``(*b, N)`` (sorted) from offspring counts ``(*b, N)`` that sum to ``N``."""
    return _ancestors_from_counts_below(torch.cumsum(counts, dim=-1).clamp_max(counts.shape[-1]))


def _residual(weights: Tensor, generator: torch.Generator) -> Tensor:
    """Residual resampling: ``floor(N w_i)`` copies of each, the remaining ``R`` multinomially.

    Args:
        weights: ``(*b, N)``. generator: the random stream.

    Returns:
        ``(*b, N)`` int64 ancestor indices (sorted).
    """
    N = weights.shape[-1]
    w = weights / weights.sum(-1, keepdim=True)
    Nw = N * w
    det = torch.floor(Nw)
    rem = (N - det.sum(-1)).round().to(torch.int64)  # (*b,) residual draws per trial, 0 <= R < N
    res = (Nw - det).clamp_min(0.0)  # (*b, N) residual weights (sum R)
    has = rem > 0
    res = torch.where(has.unsqueeze(-1), res, torch.ones_like(res))  # avoid 0/0 where no draws
    draws = _multinomial(res, generator)  # (*b, N); only the first R are used
    keep = torch.arange(N) < rem.unsqueeze(-1)  # (*b, N)
    extra = torch.zeros_like(draws).scatter_add_(-1, draws, keep.to(torch.int64))
    return _counts_to_indices(det.to(torch.int64) + extra)


def _check_index_tensor(t, name: str) -> None:
    if not isinstance(t, Tensor) or t.dim() < 1 or t.dtype not in (torch.int64, torch.int32):
        raise ShapeError(f"{name} must be an int64 tensor (*b, N); got {type(t).__name__} "
                         f"{getattr(t, 'dtype', '')} {tuple(getattr(t, 'shape', ()))}")


def _check_weights(weights, generator) -> Tensor:
    """Public resamplers' entry check (the particle filter calls the unchecked ones on its own weights).

    Returns the weights, divided by their per-trial maximum when their sum is not a normal float
    (finite weights such as ``[1e308, 1e308]`` overflow the cumulative sum, subnormal ones lose
    precision); otherwise unchanged, so the draws are those of the unchecked scheme.
    """
    if not isinstance(weights, Tensor) or weights.dim() < 1 or not weights.is_floating_point():
        raise ShapeError(f"weights must be a floating-point tensor (*b, N); got {type(weights).__name__} "
                         f"{getattr(weights, 'dtype', '')} {tuple(getattr(weights, 'shape', ()))}")
    if weights.shape[-1] == 0:
        raise ShapeError(f"weights hold no particles (shape {tuple(weights.shape)}); expected N >= 1")
    if not isinstance(generator, torch.Generator):
        raise ConfigError(f"generator must be a torch.Generator (randomness is explicit), got {type(generator).__name__}")
    if not bool(torch.isfinite(weights).all()):
        raise NonFiniteError("weights hold NaN/inf values; expected finite non-negative weights")
    if bool((weights < 0).any()):
        raise OutOfDomainError(f"weights must be non-negative; the smallest is {float(weights.min()):.3g}")
    total = weights.sum(-1)
    if not bool((total > 0).all()):
        raise OutOfDomainError("the weights of some trial are all zero; expected at least one positive weight")
    if not bool((total.isfinite() & (total >= torch.finfo(weights.dtype).tiny)).all()):
        weights = weights / weights.amax(-1, keepdim=True)  # the largest becomes 1: the sum is at most N
    return weights


def systematic(weights: Tensor, generator: torch.Generator) -> Tensor:
    """Systematic resampling: points ``(k + U) / N`` with one ``U ~ U[0, 1)`` per trial.

    Args:
        weights: ``(*b, N)`` non-negative, finite, not all zero. generator: the random stream.

    Returns:
        ``(*b, N)`` int64 ancestor indices (sorted).
    """
    weights = _check_weights(weights, generator)
    return _systematic(weights, generator)


def stratified(weights: Tensor, generator: torch.Generator) -> Tensor:
    """Stratified resampling: points ``(k + U_k) / N`` with independent ``U_k ~ U[0, 1)``.

    Args:
        weights: ``(*b, N)`` non-negative, finite, not all zero. generator: the random stream.

    Returns:
        ``(*b, N)`` int64 ancestor indices (sorted).
    """
    weights = _check_weights(weights, generator)
    return _stratified(weights, generator)


def multinomial(weights: Tensor, generator: torch.Generator) -> Tensor:
    """Multinomial resampling: ``N`` i.i.d. ancestors with probabilities ``w``.

    Args:
        weights: ``(*b, N)`` non-negative, finite, not all zero. generator: the random stream.

    Returns:
        ``(*b, N)`` int64 ancestor indices (in draw order).
    """
    weights = _check_weights(weights, generator)
    return _multinomial(weights, generator)


def residual(weights: Tensor, generator: torch.Generator) -> Tensor:
    """Residual resampling: ``floor(N w_i)`` copies of each, the remaining ``R`` multinomially.

    Args:
        weights: ``(*b, N)`` non-negative, finite, not all zero. generator: the random stream.

    Returns:
        ``(*b, N)`` int64 ancestor indices (sorted).
    """
    weights = _check_weights(weights, generator)
    return _residual(weights, generator)


def counts_to_indices(counts: Tensor) -> Tensor:
    """Ancestor indices ``(*b, N)`` (sorted) from offspring counts ``(*b, N)`` that sum to ``N``."""
    _check_index_tensor(counts, "counts")
    N = counts.shape[-1]
    if bool((counts < 0).any()) or not bool((counts.sum(-1) == N).all()):
        raise OutOfDomainError(f"offspring counts must be non-negative and sum to N={N} in every trial; got sums "
                               f"{counts.sum(-1).reshape(-1)[:5].tolist()} and minimum {int(counts.min())}")
    return _counts_to_indices(counts)


_UNCHECKED: dict = {systematic: _systematic, stratified: _stratified, multinomial: _multinomial,
                    residual: _residual}
_BODIES = frozenset(_UNCHECKED.values())


def unchecked(scheme: Resampler) -> Resampler:
    """The entry-check-free body of a built-in scheme (the filters' own weights are valid); else ``scheme``."""
    try:
        return _UNCHECKED.get(scheme, scheme)
    except TypeError:  # an unhashable callable (an instance of a non-frozen dataclass with __call__)
        return scheme


def is_builtin(scheme: Resampler) -> bool:
    """Whether ``scheme`` is one of the built-in schemes (or its unchecked body): its output needs no check."""
    try:
        return scheme in _UNCHECKED or scheme in _BODIES
    except TypeError:
        return False


RESAMPLERS: dict[str, Resampler] = {
    "systematic": systematic,
    "stratified": stratified,
    "multinomial": multinomial,
    "residual": residual,
}


def get_resampler(scheme: str | Resampler) -> Resampler:
    """A resampling function by name (``RESAMPLERS``) or the callable itself."""
    if callable(scheme):
        return scheme
    try:
        return RESAMPLERS[scheme]
    except (KeyError, TypeError):
        raise ConfigError(f"unknown resampling scheme {scheme!r}; expected one of {sorted(RESAMPLERS)}") from None
