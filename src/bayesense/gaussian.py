r"""Gaussian belief type and the numerics everyone uses.

Shape convention (used throughout bayesense): batch dimensions first, ``(*batch, D)`` for a
mean and ``(*batch, D, D)`` for a covariance.
"""

from __future__ import annotations

import reprlib
import warnings
from dataclasses import dataclass

import numpy as np
import torch

from .checks import as_int, real_array
from .errors import ConfigError, NonFiniteError, NotPSDError, NumericalWarning, ShapeError

DEFAULT_DTYPE = torch.float64


def rounding_rtol(dtype: torch.dtype) -> float:
    """Relative size of rounding in a matrix of ``dtype`` that a check must let pass: 1e-8 for
    float64, 64 ulps (7.6e-6) for float32, whose rounding alone is ~1.2e-7."""
    return max(1e-8, 64 * torch.finfo(dtype).eps)


def as_tensor(x, dtype: torch.dtype = DEFAULT_DTYPE, name: str = "array") -> torch.Tensor:
    """Convert numpy arrays / lists / tensors of real numbers to a tensor of ``dtype`` (no copy when
    possible). Booleans and complex numbers are refused: a cast would read True as 1 and drop an
    imaginary part silently (:func:`bayesense.checks.real_array`)."""
    if isinstance(x, torch.Tensor):
        if x.dtype == torch.bool or x.is_complex():
            raise ShapeError(f"{name} must hold real numbers, got a tensor of {x.dtype}")
        t = x.to(dtype) if x.dtype != dtype else x
    else:
        if isinstance(x, np.ndarray):
            x = real_array(x, name)  # ShapeError naming what it holds (bools, complex, strings)
        elif isinstance(x, str | bytes):
            raise ShapeError(f"{name} must hold real numbers, got a string {reprlib.repr(x)}")
        elif _holds_bool_or_complex(x):
            raise ShapeError(f"{name} must hold real numbers, got booleans or complex numbers in {reprlib.repr(x)}")
        try:  # lists may hold tensors (with gradients), numpy scalars, Decimals: torch converts them
            t = torch.as_tensor(x, dtype=dtype)
        except (TypeError, ValueError, RuntimeError) as exc:  # e.g. strings, ragged lists
            raise ShapeError(f"{name} could not be converted to a numeric array: {exc}") from exc
    return t


def _holds_bool_or_complex(x) -> bool:
    """A bool or complex scalar, or a (nested) list/tuple holding one (or a bool/complex tensor or array)."""
    if isinstance(x, bool | np.bool_ | complex | np.complexfloating):
        return True
    if isinstance(x, torch.Tensor):
        return x.dtype == torch.bool or x.is_complex()
    if isinstance(x, np.ndarray):
        return x.dtype.kind in "bc"
    if isinstance(x, list | tuple):
        return any(_holds_bool_or_complex(v) for v in x)
    return False


def check_finite(x: torch.Tensor, name: str = "array") -> torch.Tensor:
    """Raise :class:`NonFiniteError` if ``x`` holds NaN or inf."""
    if not bool(torch.isfinite(x).all()):
        bad = (~torch.isfinite(x)).nonzero()
        first = tuple(int(i) for i in bad[0]) if bad.numel() else ()
        raise NonFiniteError(
            f"{name} holds {int((~torch.isfinite(x)).sum())} NaN/inf value(s) (first at index {first}); "
            "finite values are required"
        )
    return x


def check_generator(generator) -> torch.Generator:
    """Raise :class:`ConfigError` unless ``generator`` is a ``torch.Generator`` (randomness is explicit)."""
    if not isinstance(generator, torch.Generator):
        raise ConfigError(f"generator must be a torch.Generator (randomness is explicit), got {type(generator).__name__}")
    return generator


def symmetrize(A: torch.Tensor) -> torch.Tensor:
    """Return ``(A + A^T) / 2`` over the last two dims."""
    return 0.5 * (A + A.transpose(-1, -2))


@dataclass
class CholeskyInfo:
    """What :func:`cholesky` had to do: the jitter added (0 when none) and the number of tries."""

    jitter: float
    tries: int


def cholesky(
    A: torch.Tensor,
    *,
    max_tries: int = 8,
    initial_jitter: float = 1e-10,
    name: str = "matrix",
    warn: bool = True,
    return_info: bool = False,
):
    r"""Cholesky factor with jitter that grows only when needed and is reported.

    Tries ``A`` as is; on failure adds ``jitter * mean(diag A) * I`` with jitter growing ×10 per
    try, starting at ``initial_jitter``. Emits :class:`NumericalWarning` when jitter was needed and
    raises :class:`NotPSDError` when ``max_tries`` are exhausted.

    Args:
        A: ``(*batch, n, n)`` symmetric matrix.

    Returns:
        ``L`` ``(*batch, n, n)`` lower-triangular, or ``(L, CholeskyInfo)`` when ``return_info``.
    """
    try:
        L, info = torch.linalg.cholesky_ex(A)
    except (RuntimeError, TypeError) as exc:  # not a tensor, not square, not floating point
        raise ShapeError(f"{name} must be a floating-point tensor (*batch, n, n); got "
                         f"{type(A).__name__} {tuple(getattr(A, 'shape', ()))}: {exc}") from exc
    if not bool((info != 0).any()):
        return (L, CholeskyInfo(0.0, 0)) if return_info else L
    if not bool(torch.isfinite(A).all()):
        raise NonFiniteError(f"{name} holds NaN/inf values; cannot factorize")
    diag_mean = A.diagonal(dim1=-2, dim2=-1).abs().mean(-1).clamp_min(torch.finfo(A.dtype).tiny)
    eye = torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
    jitter = initial_jitter
    for t in range(1, max_tries + 1):
        Aj = A + (jitter * diag_mean)[..., None, None] * eye
        L, info = torch.linalg.cholesky_ex(Aj)
        if not bool((info != 0).any()):
            if warn:
                warnings.warn(
                    f"{name} was not numerically positive definite; added jitter {jitter:.1e}×mean(diag)",
                    NumericalWarning,
                    stacklevel=2,
                )
            return (L, CholeskyInfo(jitter, t)) if return_info else L
        jitter *= 10.0
    raise NotPSDError(
        f"{name} is not positive definite even with jitter {jitter / 10:.1e}×mean(diag) "
        f"(smallest eigenvalue {float(torch.linalg.eigvalsh(symmetrize(A)).min()):.3e}); "
        "expected a symmetric positive definite matrix"
    )


def psd_solve(A: torch.Tensor, B: torch.Tensor, *, name: str = "matrix") -> torch.Tensor:
    """Solve ``A X = B`` for symmetric positive definite ``A`` via a (jittered) Cholesky.

    Args:
        A: ``(*batch, n, n)``. B: ``(*batch, n, k)``.
    """
    L = cholesky(A, name=name)
    return torch.cholesky_solve(B, L)


def logdet_psd(A: torch.Tensor, *, name: str = "matrix") -> torch.Tensor:
    """log det of a symmetric positive definite matrix ``(*batch, n, n)`` -> ``(*batch,)``."""
    L = cholesky(A, name=name)
    return 2.0 * torch.log(L.diagonal(dim1=-2, dim2=-1)).sum(-1)


def check_psd(cov: torch.Tensor, *, name: str = "covariance", tol: float = 1e-9) -> torch.Tensor:
    """Check ``cov`` is a symmetric positive *semi*-definite matrix; raise :class:`NotPSDError`.

    Singular covariances (e.g. a zero block for a known action) are accepted.
    """
    if not isinstance(cov, torch.Tensor):
        raise ShapeError(f"{name} must be a torch tensor (*batch, n, n); got {type(cov).__name__}")
    if cov.dim() < 2 or cov.shape[-1] != cov.shape[-2]:
        raise ShapeError(f"{name} must be square in its last two dims, got shape {tuple(cov.shape)}")
    if cov.numel() == 0:
        raise ShapeError(f"{name} is empty (shape {tuple(cov.shape)}); expected at least a 1x1 covariance")
    check_finite(cov, name)
    given, cov = cov, cov.detach()  # a check, not part of any autograd graph
    scale = cov.diagonal(dim1=-2, dim2=-1).abs().amax().clamp_min(1.0)
    asym = (cov - cov.transpose(-1, -2)).abs().amax()
    if float(asym) > 1e-8 * float(scale):
        raise NotPSDError(f"{name} is not symmetric (max |A - A^T| = {float(asym):.3e})")
    ev = torch.linalg.eigvalsh(symmetrize(cov)).amin()
    if float(ev) < -tol * float(scale):
        raise NotPSDError(
            f"{name} is not positive semi-definite (smallest eigenvalue {float(ev):.3e}); "
            "expected a covariance matrix"
        )
    return given


def _valid_index(p) -> bool:
    """One component of a batch index: an integer, a slice, ``...``, None, or integers/bools (an array)."""
    if p is None or p is Ellipsis or isinstance(p, slice | bool):
        return True
    if not isinstance(p, torch.Tensor):
        if hasattr(p, "__index__"):
            return True
        if isinstance(p, str | bytes) or not hasattr(p, "__len__"):
            return False
        try:
            p = torch.as_tensor(p)
        except (TypeError, ValueError, RuntimeError):
            return False
    return p.numel() == 0 or p.dtype == torch.bool or not (p.is_floating_point() or p.is_complex())


def joseph_update(P: torch.Tensor, K: torch.Tensor, H: torch.Tensor, R: torch.Tensor) -> torch.Tensor:
    r"""Joseph-form covariance update :math:`(I-KH)P(I-KH)^T + K R K^T`, symmetrized.

    Args:
        P: ``(*b, n, n)`` prior covariance. K: ``(*b, n, m)`` gain. H: ``(*b, m, n)``. R: ``(*b, m, m)``.
    """
    n = P.shape[-1]
    eye = torch.eye(n, dtype=P.dtype, device=P.device)
    IKH = eye - K @ H
    return symmetrize(IKH @ P @ IKH.transpose(-1, -2) + K @ R @ K.transpose(-1, -2))


@dataclass(frozen=True)
class Gaussian:
    r"""A (batched) multivariate Gaussian :math:`\mathcal{N}(\mu, \Sigma)`.

    Attributes:
        mean: ``(*batch, D)``.
        cov: ``(*batch, D, D)``.
    """

    mean: torch.Tensor
    cov: torch.Tensor

    def __post_init__(self):
        # shape/dtype checks only (they run on every filter step); values: Gaussian.create, the filters' entry
        m, c = self.mean, self.cov
        if not (isinstance(m, torch.Tensor) and isinstance(c, torch.Tensor)):
            raise ShapeError(f"Gaussian needs torch tensors for mean and cov; got {type(m).__name__} and "
                             f"{type(c).__name__} (use Gaussian.create for numpy arrays or lists)")
        if m.dim() < 1 or c.dim() < 2:
            raise ShapeError(
                f"Gaussian needs mean (*batch, D) and cov (*batch, D, D); got {tuple(m.shape)}, "
                f"{tuple(c.shape)}"
            )
        D = m.shape[-1]
        if c.shape[-2:] != (D, D):
            raise ShapeError(f"cov must end in ({D}, {D}) to match mean; got {tuple(c.shape)}")
        if m.dtype != c.dtype or not m.is_floating_point():
            raise ShapeError(f"Gaussian mean and cov must share one floating-point dtype; got {m.dtype} and {c.dtype}")
        if m.shape[:-1] != c.shape[:-2]:
            try:
                torch.broadcast_shapes(m.shape[:-1], c.shape[:-2])
            except RuntimeError:
                raise ShapeError(f"Gaussian mean batch shape {tuple(m.shape[:-1])} and cov batch shape "
                                 f"{tuple(c.shape[:-2])} do not broadcast") from None

    @classmethod
    def create(cls, mean, cov, dtype: torch.dtype = DEFAULT_DTYPE, validate: bool = True) -> Gaussian:
        """Build from arrays, scalars allowed (a scalar variance becomes a 1×1 covariance)."""
        m = as_tensor(mean, dtype, "mean")
        c = as_tensor(cov, dtype, "cov")
        if m.dim() == 0:
            m = m.reshape(1)
        if c.dim() == 0:
            c = c.reshape(1, 1)
        elif c.dim() == 1 and m.shape[-1] == c.shape[-1] and m.dim() == 1:
            c = torch.diag(c)
        g = cls(m, c)
        if g.dim == 0:
            raise ShapeError(f"Gaussian needs at least one dimension; got mean {tuple(m.shape)}")
        if validate:
            check_finite(m, "mean")
            check_psd(c, name="cov")
        return g

    @property
    def dim(self) -> int:
        return self.mean.shape[-1]

    @property
    def batch_shape(self) -> torch.Size:
        return self.mean.shape[:-1]

    @property
    def var(self) -> torch.Tensor:
        """Marginal variances ``(*batch, D)``."""
        return self.cov.diagonal(dim1=-2, dim2=-1)

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """log N(x | mean, cov) for ``x`` ``(*batch, D)`` -> ``(*batch,)``."""
        if not isinstance(x, torch.Tensor):
            x = as_tensor(x, self.mean.dtype, "x")
        check_finite(x, "x")
        if x.shape[-1:] != (self.dim,):
            raise ShapeError(f"x must end in D={self.dim} to match the Gaussian; got shape {tuple(x.shape)}")
        L = cholesky(self.cov, name="Gaussian covariance")
        r = (x - self.mean).unsqueeze(-1)
        w = torch.linalg.solve_triangular(L, r, upper=False).squeeze(-1)
        logdet = 2.0 * torch.log(L.diagonal(dim1=-2, dim2=-1)).sum(-1)
        D = self.dim
        return -0.5 * (w.pow(2).sum(-1) + logdet + D * torch.log(torch.tensor(2 * torch.pi, dtype=x.dtype)))

    def sample(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """``n`` samples ``(n, *batch, D)`` using the given generator (positive semi-definite cov ok).

        Raises:
            ConfigError: ``n`` not an integer >= 0, no ``torch.Generator``. NonFiniteError: NaN/inf in
            the mean or covariance. NotPSDError: a covariance with a clearly negative eigenvalue
            (beyond rounding); it is not clipped to a point mass.
        """
        n_int = as_int(n)
        if n_int is None or n_int < 0:
            raise ConfigError(f"the number of samples n must be an integer >= 0, got {n!r}")
        n = n_int
        check_generator(generator)
        check_finite(self.mean, "Gaussian mean")
        L = cholesky(self.cov + 0.0, name="Gaussian covariance", warn=False) if self._pd() else self._psd_sqrt()
        eps = torch.randn((n, *self.mean.shape), generator=generator, dtype=self.mean.dtype)
        return self.mean + (L @ eps.unsqueeze(-1)).squeeze(-1)

    def _pd(self) -> bool:
        return not bool((torch.linalg.cholesky_ex(self.cov)[1] != 0).any())

    def _psd_sqrt(self) -> torch.Tensor:
        """A square root of a singular PSD covariance; eigenvalues below zero by more than rounding
        (:func:`rounding_rtol` ``·max|λ|`` of the matrix) raise :class:`NotPSDError` instead of being clipped to 0."""
        check_finite(self.cov, "Gaussian covariance")
        evals, evecs = torch.linalg.eigh(symmetrize(self.cov))
        ev = evals.detach()
        top = ev.abs().amax(-1)
        worst = (ev.amin(-1) / top.clamp_min(torch.finfo(ev.dtype).tiny)).amin()
        if float(worst) < -rounding_rtol(ev.dtype):
            raise NotPSDError(
                f"Gaussian covariance has a negative eigenvalue ({float(worst):.3g} × its largest |eigenvalue|); "
                "expected a positive semi-definite covariance (build beliefs with Gaussian.create to validate them)"
            )
        return evecs * evals.clamp_min(0).sqrt().unsqueeze(-2)

    def __getitem__(self, idx) -> Gaussian:
        """Index the batch dimensions (never the event dimensions): ``g[i]``, ``g[1:3]``, ``g[mask]``.

        Raises:
            ShapeError: an unbatched Gaussian, an index out of range or with more dims than the batch.
            ConfigError: an index of the wrong type (a string, a float).
        """
        bs = torch.broadcast_shapes(self.mean.shape[:-1], self.cov.shape[:-2])
        if len(bs) == 0:
            raise ShapeError(f"this Gaussian has no batch dimensions (mean {tuple(self.mean.shape)}); only a "
                             "batched Gaussian (*batch, D) can be indexed")
        parts = idx if isinstance(idx, tuple) else (idx,)
        for p in parts:
            if not _valid_index(p):  # torch would truncate [0.5] to [0] silently
                raise ConfigError(f"a Gaussian is indexed over its batch shape {tuple(bs)} with integers, slices, "
                                  f"bool masks or integer tensors; got {idx!r}")
        if not any(p is Ellipsis for p in parts):
            parts = (*parts, Ellipsis)
        D = self.dim
        mean, cov = self.mean.expand(*bs, D), self.cov.expand(*bs, D, D)  # a shared (broadcast) part
        try:
            return Gaussian(mean[(*parts, slice(None))], cov[(*parts, slice(None), slice(None))])
        except IndexError as exc:
            if any(k in str(exc) for k in ("out of", "too many", "shape", "size")):  # bounds, dims, mask shape
                raise ShapeError(f"index {idx!r} does not fit the Gaussian's batch shape {tuple(bs)} "
                                 f"(batch size {bs[0]}): {exc}") from None
            raise ConfigError(f"a Gaussian is indexed over its batch shape {tuple(bs)} with integers, slices, "
                              f"bool masks or integer tensors; got {idx!r} ({exc})") from None
        except (TypeError, ValueError, RuntimeError) as exc:
            raise ConfigError(f"a Gaussian is indexed over its batch shape {tuple(bs)} with integers, slices, "
                              f"bool masks or integer tensors; got {idx!r} ({exc})") from None

    def __iter__(self):
        """The Gaussians along the first batch dimension (explicit: iteration does not rely on an IndexError)."""
        bs = torch.broadcast_shapes(self.mean.shape[:-1], self.cov.shape[:-2])
        if len(bs) == 0:
            raise ShapeError(f"this Gaussian has no batch dimensions (mean {tuple(self.mean.shape)}); only a "
                             "batched Gaussian can be iterated")
        return (self[i] for i in range(bs[0]))

