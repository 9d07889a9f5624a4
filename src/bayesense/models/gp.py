r"""Multi-output Gaussian processes with shared hyperparameters: exact, FITC (SPGP) and VFE.

All outputs share one ARD squared-exponential kernel (signal variance :math:`\alpha^2`,
lengthscales :math:`\ell`), one noise variance :math:`\sigma^2` and the support points, so one
Cholesky serves every output (paper 000, Sec. III-D). Every kind ends in the same predictive form
(SPEC §1, "sparse predictive form")

.. math::
    m(z_*) = m_0 + k_u(z_*)^\top \beta, \qquad
    \mathbb{V}[f(z_*)] = \alpha^2 - k_u(z_*)^\top B\, k_u(z_*), \qquad
    \mathbb{V}[y(z_*)] = \mathbb{V}[f(z_*)] + \sigma^2,

with, for the sparse kinds, :math:`\Lambda = \mathrm{diag}(K_{ff}-Q_{ff}) + \sigma^2 I` (FITC) or
:math:`\sigma^2 I` (VFE), :math:`\Sigma_u = (K_{uu} + K_{uf}\Lambda^{-1}K_{fu})^{-1}`,
:math:`\beta = \Sigma_u K_{uf}\Lambda^{-1}(Y - m_0)`, :math:`B = K_{uu}^{-1} - \Sigma_u`; and for the
exact GP support = training inputs, :math:`\beta = (K+\sigma^2 I)^{-1}(Y-m_0)`,
:math:`B = (K+\sigma^2I)^{-1}`.

Hyperparameters maximize the log marginal likelihood (exact, FITC; Snelson & Ghahramani 2006) or
the collapsed bound (VFE; Titsias 2009). As paper 000 does, hyperparameters are optimized first
with the pseudo-inputs fixed, then the pseudo-inputs; both phases stop early when the predictive
NLL on a held-out validation split stops improving.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from ..checks import as_int, check_seed, is_int, is_real, real_array, real_scalar
from ..errors import (
    ConfigError,
    InsufficientDataError,
    NonFiniteError,
    NotPSDError,
    OutOfDomainError,
    ShapeError,
)
from ..gaussian import DEFAULT_DTYPE, as_tensor, check_finite, cholesky
from .cloud import plan_cloud
from .kernels import se_kernel, se_kernel_vec

Tensor = torch.Tensor

KINDS = ("exact", "vfe", "fitc")
LOG2PI = math.log(2.0 * math.pi)


# ----------------------------------------------------------------------------------------------
# hyperparameters and the fitted predictive parameters
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class GPHyper:
    """Kernel and likelihood hyperparameters (constrained, natural units).

    Attributes:
        lengthscale: ``(D,)``. signal_var: ``()`` :math:`\\alpha^2`. noise_var: ``()`` :math:`\\sigma^2`.
        mean_const: ``(E,)`` constant prior mean per output (zeros for a zero mean).
    """

    lengthscale: torch.Tensor
    signal_var: torch.Tensor
    noise_var: torch.Tensor
    mean_const: torch.Tensor

    def __post_init__(self):
        """Checked like :meth:`create` (real numbers, finite, lengthscales and signal variance > 0,
        noise >= 0); numbers and arrays are taken as float64 tensors (:meth:`create` also reshapes)."""
        for name in ("lengthscale", "signal_var", "noise_var", "mean_const"):
            v = getattr(self, name)
            if not isinstance(v, torch.Tensor):
                object.__setattr__(self, name, as_tensor(v, name=f"GPHyper.{name}"))  # no bools, strings
        _check_hyper_types(self)
        _check_hyper_values(self)

    @classmethod
    def _unchecked(cls, lengthscale, signal_var, noise_var, mean_const) -> GPHyper:
        """No checks: the optimizer's trial points inside a fit (a line search may try an overflowing
        step, which must give a non-finite objective, not an exception)."""
        h = object.__new__(cls)
        for name, v in (("lengthscale", lengthscale), ("signal_var", signal_var), ("noise_var", noise_var),
                        ("mean_const", mean_const)):
            object.__setattr__(h, name, v)
        return h

    @classmethod
    def create(cls, lengthscale, signal_var, noise_var, mean_const=None, num_outputs: int = 1):
        """Build from numbers or arrays, checked: lengthscales and signal variance > 0, noise >= 0, all finite."""
        if as_int(num_outputs) is None or num_outputs < 1:
            raise ConfigError(f"num_outputs must be an integer >= 1, got {num_outputs!r}")
        num_outputs = as_int(num_outputs)
        ls = as_tensor(lengthscale, name="lengthscale")
        sv = as_tensor(signal_var, name="signal_var")
        nv = as_tensor(noise_var, name="noise_var")
        mc = torch.zeros(num_outputs, dtype=DEFAULT_DTYPE) if mean_const is None else as_tensor(mean_const, name="mean_const")
        if ls.dim() > 1 or ls.numel() == 0 or sv.numel() != 1 or nv.numel() != 1:  # mean_const is flattened, as before
            raise ShapeError(f"GPHyper needs lengthscale (D,), scalar signal_var and noise_var, mean_const (E,); got "
                             f"{tuple(ls.shape)}, {tuple(sv.shape)}, {tuple(nv.shape)}, {tuple(mc.shape)}")
        return cls(ls.reshape(-1), sv.reshape(()), nv.reshape(()), mc.reshape(-1))


def _check_hyper_types(h: GPHyper) -> None:
    for name in ("lengthscale", "signal_var", "noise_var", "mean_const"):
        v = getattr(h, name)
        if not isinstance(v, torch.Tensor) or v.dtype == torch.bool or v.is_complex():
            what = f"a tensor of {v.dtype}" if isinstance(v, torch.Tensor) else type(v).__name__
            raise ShapeError(f"GPHyper.{name} must be a tensor of real numbers, got {what} (GPHyper.create takes "
                             "numbers and arrays)")
    if h.lengthscale.dim() > 1 or h.lengthscale.numel() == 0 or h.signal_var.numel() != 1 or \
            h.noise_var.numel() != 1 or h.mean_const.dim() > 1:
        raise ShapeError(f"GPHyper needs lengthscale (D,), scalar signal_var and noise_var, mean_const (E,); got "
                         f"{tuple(h.lengthscale.shape)}, {tuple(h.signal_var.shape)}, {tuple(h.noise_var.shape)}, "
                         f"{tuple(h.mean_const.shape)}")


def _check_hyper_values(h: GPHyper) -> None:
    ls, sv, nv = h.lengthscale.detach(), h.signal_var.detach(), h.noise_var.detach()
    for name in ("lengthscale", "signal_var", "noise_var", "mean_const"):
        check_finite(getattr(h, name).detach(), name)
    if not bool((ls > 0).all()):
        raise OutOfDomainError(f"lengthscales must be > 0; got {ls.tolist()}")
    if not float(sv) > 0:
        raise OutOfDomainError(f"signal_var must be > 0; got {float(sv)}")
    if not float(nv) >= 0:
        raise OutOfDomainError(f"noise_var must be >= 0; got {float(nv)}")


def _check_hyper_shapes(h, D: int, E: int) -> None:
    if not isinstance(h, GPHyper):
        raise ConfigError(f"hyperparameters must be a GPHyper (GPHyper.create), got {type(h).__name__}")
    if h.lengthscale.shape not in ((D,), (1,)) or h.signal_var.numel() != 1 or h.noise_var.numel() != 1 or \
            h.mean_const.shape not in ((E,), (1,), ()):
        raise ShapeError(f"hyperparameters do not fit data with D={D} inputs and E={E} outputs: lengthscale "
                         f"{tuple(h.lengthscale.shape)} (expected ({D},)), mean_const {tuple(h.mean_const.shape)} "
                         f"(expected ({E},))")


def _prepare_inducing(inducing, D: int) -> torch.Tensor:
    if inducing is None:
        raise ConfigError("the sparse kinds ('vfe', 'fitc') need inducing points (U, D)")
    Zu = as_tensor(inducing, name="inducing")
    if Zu.dim() != 2 or Zu.shape[1] != D:
        raise ShapeError(f"inducing points must have shape (U, {D}); got {tuple(Zu.shape)}")
    if Zu.shape[0] == 0:
        raise InsufficientDataError("need at least one inducing point; got none")
    check_finite(Zu, "inducing")
    return Zu


@dataclass(frozen=True)
class GPParams:
    r"""Everything prediction needs: the shared predictive form (support points, β, B).

    Attributes:
        kind: "exact", "vfe" or "fitc".
        support: ``(U, D)`` support points (training inputs for exact, pseudo-inputs otherwise).
        beta: ``(U, E)``. B: ``(U, U)`` symmetric.
        lengthscale: ``(D,)``. signal_var: ``()``. noise_var: ``()``. mean_const: ``(E,)``.
    """

    kind: str
    support: torch.Tensor
    beta: torch.Tensor
    B: torch.Tensor
    lengthscale: torch.Tensor
    signal_var: torch.Tensor
    noise_var: torch.Tensor
    mean_const: torch.Tensor

    @property
    def input_dim(self) -> int:
        return self.support.shape[-1]

    @property
    def output_dim(self) -> int:
        return self.beta.shape[-1]

    @property
    def num_support(self) -> int:
        return self.support.shape[0]


PARAM_TENSORS = ("support", "beta", "B", "lengthscale", "signal_var", "noise_var", "mean_const")
PARAM_DTYPES = (torch.float32, torch.float64)
B_PSD_RTOL = 1e-5  # fitted models: smallest eigenvalue of B >= -2e-8 x the largest (rounding); -1e-5 refused
_CHECKED = "_bayesense_checked"  # set on a GPParams whose shapes and values passed (it is frozen)


def check_param_tensors(kind, tensors: dict, strict: bool = False) -> dict[str, torch.Tensor]:
    """The predictive form's kind, tensor types and shapes (cheap); returns the tensors as float64.

    ``strict`` (a model file): ``lengthscale`` ``(D,)``, ``mean_const`` ``(E,)``, 0-d variances;
    otherwise also the broadcasting shapes :func:`build_params` keeps from a hyperparameter
    (``lengthscale`` ``(1,)``, ``mean_const`` ``(1,)`` or ``()``, variances of one value).

    Raises:
        ConfigError: unknown kind. ShapeError: a tensor that is not a float32/float64 torch tensor,
        or shapes that do not fit together.
    """
    if kind not in KINDS:
        raise ConfigError(f"unknown GP kind {kind!r}; expected one of {KINDS}")
    for name in PARAM_TENSORS:
        v = tensors[name]
        if not isinstance(v, torch.Tensor):
            raise ShapeError(f"the GP's {name} must be a torch tensor (float64), got {type(v).__name__}")
        if v.dtype not in PARAM_DTYPES:
            raise ShapeError(f"the GP's {name} must hold float32 or float64 values, got {v.dtype}")
    t = {k: tensors[k].to(torch.float64) for k in PARAM_TENSORS}
    U, D = t["support"].shape if t["support"].dim() == 2 else (None, None)
    E = t["beta"].shape[1] if t["beta"].dim() == 2 else None
    if strict:
        ls_ok = (D,)
        mc_ok = ((E,),)
        scalar_ok = all(t[k].dim() == 0 for k in ("signal_var", "noise_var"))
    else:
        ls_ok = {(D,), (1,)}
        mc_ok = ((E,), (1,), ())
        scalar_ok = all(t[k].dim() <= 1 and t[k].numel() == 1 for k in ("signal_var", "noise_var"))
    ok = (U is not None and E is not None and t["beta"].shape[0] == U and t["B"].shape == (U, U)
          and (t["lengthscale"].shape == ls_ok if strict else t["lengthscale"].shape in ls_ok)
          and t["mean_const"].shape in mc_ok and scalar_ok)
    if not ok:
        got = ", ".join(f"{k} {tuple(t[k].shape)}" for k in PARAM_TENSORS)
        raise ShapeError(f"the GP's tensor shapes are inconsistent: {got}; expected support (U, D), beta (U, E), "
                         "B (U, U), lengthscale (D,), mean_const (E,) and scalar signal_var and noise_var")
    return t


def check_param_values(t) -> None:
    """The predictive form's values (cheap, no decomposition): finite, lengthscales and signal
    variance > 0, noise variance >= 0, B exactly symmetric (as :func:`build_params` makes it).
    ``t``: a dict of the tensors or a :class:`GPParams`.

    Raises:
        NonFiniteError, OutOfDomainError, NotPSDError (B not symmetric).
    """
    def get(k):
        return (t[k] if isinstance(t, dict) else getattr(t, k)).detach()

    for name in PARAM_TENSORS:
        if not np.isfinite(get(name).cpu().numpy()).all():  # numpy: ~10x faster than torch.isfinite here
            raise NonFiniteError(f"the GP's {name} holds NaN/inf values; finite values are required")
    for name, ok, want in (("lengthscale", bool((get("lengthscale") > 0).all()), "> 0"),
                           ("signal_var", float(get("signal_var")) > 0, "> 0"),
                           ("noise_var", float(get("noise_var")) >= 0, ">= 0")):
        if not ok:
            raise OutOfDomainError(f"the GP's {name} must be {want}, got {get(name).tolist()}")
    B = get("B")
    Bn = B.cpu().numpy()
    if not np.array_equal(Bn, Bn.T):
        raise NotPSDError(f"the GP's matrix B is not symmetric (largest |B - B^T| = {float((B - B.T).abs().max()):.3g});"
                          " B must be symmetric positive semi-definite")


def check_B_psd(B: torch.Tensor, rtol: float = B_PSD_RTOL) -> None:
    r"""B positive semi-definite within rounding: smallest eigenvalue >= ``-rtol`` x the largest in
    magnitude. For every kind B is PSD by construction, :math:`(K+\sigma^2 I)^{-1}` (exact) or
    :math:`K_{uu}^{-1} - \Sigma_u = L_{uu}^{-\top}(I - (I + AA^\top)^{-1})L_{uu}^{-1}` (sparse). One
    eigendecomposition (~4 ms for 300 x 300): for loading a file, not for hot paths.

    Raises:
        NotPSDError.
    """
    if B.numel() == 0:
        return
    try:
        ev = torch.linalg.eigvalsh(B)
    except RuntimeError as exc:  # torch.linalg.LinAlgError: no convergence
        raise NotPSDError(f"the GP's matrix B has no eigendecomposition ({exc}); B must be symmetric PSD") from None
    scale = float(ev.abs().max())
    if float(ev[0]) < -rtol * scale:
        raise NotPSDError(f"the GP's matrix B is not positive semi-definite: its smallest eigenvalue is "
                          f"{float(ev[0]):.4g}, below -{rtol:g} x its largest magnitude {scale:.4g} (B = (K + "
                          "noise I)^-1 for an exact GP, K_uu^-1 - Sigma_u for a sparse one, both PSD)")


def _checked_params(params: GPParams) -> GPParams:
    """``params`` with its shapes and (cheap) values checked, once per object (the result is
    recorded on it); float32 tensors are refused here (:class:`GP` converts them)."""
    if params.__dict__.get(_CHECKED) is not True:
        t = check_param_tensors(params.kind, params.__dict__)
        if any(t[k] is not getattr(params, k) for k in PARAM_TENSORS):
            raise ShapeError("the GP's tensors must be float64; wrap the GPParams in bayesense.models.GP(...), which "
                             "converts float32 ones")
        check_param_values(t)
        object.__setattr__(params, _CHECKED, True)
    return params


def _params_of(model, fn: str) -> GPParams:
    """The checked :class:`GPParams` of ``model``: a :class:`GP` or its ``GPParams``."""
    if isinstance(model, GP):
        return model.params
    if isinstance(model, GPParams):
        return _checked_params(model)
    raise ConfigError(f"{fn} expects a bayesense.models.GP (or its GPParams, gp.params), got {type(model).__name__}")


def _check_bool(v, name: str) -> bool:
    if not isinstance(v, bool | np.bool_):
        raise ConfigError(f"{name} must be a bool (True or False), got {v!r}")
    return bool(v)


def _check_jitter(jitter) -> float:
    j = real_scalar(jitter, "jitter", ConfigError)
    if not (math.isfinite(j) and j >= 0):
        raise ConfigError(f"jitter must be a finite number >= 0, got {jitter!r}")
    return j


# ----------------------------------------------------------------------------------------------
# data validation
# ----------------------------------------------------------------------------------------------
def _prepare_xy(X, Y) -> tuple[torch.Tensor, torch.Tensor]:
    X = as_tensor(X, name="X")
    Y = as_tensor(Y, name="Y")
    if X.dim() == 1:
        X = X.unsqueeze(-1)
    if Y.dim() == 1:
        Y = Y.unsqueeze(-1)
    if X.dim() != 2:
        raise ShapeError(f"X must have shape (N, D); got {tuple(X.shape)}")
    if Y.dim() != 2:
        raise ShapeError(f"Y must have shape (N, E) or (N,); got {tuple(Y.shape)}")
    if X.shape[0] != Y.shape[0]:
        raise ShapeError(f"X and Y must have the same number of rows; got {X.shape[0]} and {Y.shape[0]}")
    if X.shape[0] == 0 or X.shape[1] == 0 or Y.shape[1] == 0:
        raise InsufficientDataError(f"empty data: X {tuple(X.shape)}, Y {tuple(Y.shape)}")
    check_finite(X, "X")
    check_finite(Y, "Y")
    return X, Y


# ----------------------------------------------------------------------------------------------
# the shared algebra
# ----------------------------------------------------------------------------------------------
@dataclass
class _SparseTerms:
    Luu: torch.Tensor  # (U, U)
    LB: torch.Tensor  # (U, U) chol(I + A A^T)
    c: torch.Tensor  # (U, E)
    Lam: torch.Tensor  # (N,)
    A: torch.Tensor  # (U, N)
    Rt: torch.Tensor  # (N, E)
    trace_term: torch.Tensor  # tr(K_ff - Q_ff)


def _sparse_terms(X, Y, Zu, hyp: GPHyper, kind: str, jitter: float) -> _SparseTerms:
    U = Zu.shape[0]
    Kuu = se_kernel(Zu, Zu, hyp.lengthscale, hyp.signal_var)
    Kuu = Kuu + jitter * torch.eye(U, dtype=Kuu.dtype)
    Luu = cholesky(Kuu, name="K_uu")
    Kuf = se_kernel(Zu, X, hyp.lengthscale, hyp.signal_var)  # (U, N)
    V = torch.linalg.solve_triangular(Luu, Kuf, upper=False)  # (U, N)
    qff = V.pow(2).sum(0)  # (N,)
    resid_diag = (hyp.signal_var - qff).clamp_min(0.0)
    if kind == "fitc":
        Lam = resid_diag + hyp.noise_var
    else:
        Lam = hyp.noise_var.expand(X.shape[0])
    sl = Lam.sqrt()
    A = V / sl  # (U, N)
    Bm = A @ A.T + torch.eye(U, dtype=A.dtype)
    LB = cholesky(Bm, name="I + A A^T")
    Rt = (Y - hyp.mean_const) / sl.unsqueeze(-1)  # (N, E)
    c = torch.linalg.solve_triangular(LB, A @ Rt, upper=False)  # (U, E)
    return _SparseTerms(Luu, LB, c, Lam, A, Rt, resid_diag.sum())


def log_marginal_likelihood(X, Y, hyper: GPHyper, kind: str = "exact", inducing=None, jitter: float = 1e-6):
    r"""Log marginal likelihood (exact, FITC) or collapsed ELBO (VFE), summed over points and outputs.

    Args:
        X: ``(N, D)``. Y: ``(N, E)``. inducing: ``(U, D)`` pseudo-inputs (sparse kinds).
    Returns:
        scalar tensor.
    """
    X, Y = _prepare_xy(X, Y)
    N, E = Y.shape
    _check_hyper_shapes(hyper, X.shape[1], E)
    jitter = _check_jitter(jitter)
    if kind == "exact":
        K = se_kernel(X, X, hyper.lengthscale, hyper.signal_var) + hyper.noise_var * torch.eye(N, dtype=X.dtype)
        L = cholesky(K, name="K + noise")
        R = Y - hyper.mean_const
        a = torch.linalg.solve_triangular(L, R, upper=False)
        logdet = 2.0 * torch.log(L.diagonal()).sum()
        return -0.5 * (a.pow(2).sum() + E * logdet + N * E * LOG2PI)
    if kind not in ("vfe", "fitc"):
        raise ConfigError(f"unknown GP kind {kind!r}; expected one of {KINDS}")
    Zu = _prepare_inducing(inducing, X.shape[1])
    t = _sparse_terms(X, Y, Zu, hyper, kind, jitter)
    logdet = 2.0 * torch.log(t.LB.diagonal()).sum() + torch.log(t.Lam).sum()
    quad = t.Rt.pow(2).sum() - t.c.pow(2).sum()
    lml = -0.5 * (E * logdet + quad + N * E * LOG2PI)
    if kind == "vfe":
        lml = lml - 0.5 * E * t.trace_term / hyper.noise_var
    return lml


def build_params(X, Y, hyper: GPHyper, kind: str = "exact", inducing=None, jitter: float = 1e-6) -> GPParams:
    """Condition on data: compute the shared predictive form for given hyperparameters."""
    X, Y = _prepare_xy(X, Y)
    N = X.shape[0]
    _check_hyper_shapes(hyper, X.shape[1], Y.shape[1])
    jitter = _check_jitter(jitter)
    if kind == "exact":
        K = se_kernel(X, X, hyper.lengthscale, hyper.signal_var) + hyper.noise_var * torch.eye(N, dtype=X.dtype)
        L = cholesky(K, name="K + noise")
        beta = torch.cholesky_solve(Y - hyper.mean_const, L)
        Bmat = torch.cholesky_inverse(L)
        support = X
    elif kind in ("vfe", "fitc"):
        Zu = _prepare_inducing(inducing, X.shape[1])
        t = _sparse_terms(X, Y, Zu, hyper, kind, jitter)
        U = Zu.shape[0]
        eye = torch.eye(U, dtype=X.dtype)
        # beta = Luu^-T LB^-T c ; B = Luu^-T (I - (I+AA^T)^-1) Luu^-1
        tmp = torch.linalg.solve_triangular(t.LB.T, t.c, upper=True)
        beta = torch.linalg.solve_triangular(t.Luu.T, tmp, upper=True)
        Binv = torch.cholesky_inverse(t.LB)
        Luu_inv = torch.linalg.solve_triangular(t.Luu, eye, upper=False)
        Bmat = Luu_inv.T @ (eye - Binv) @ Luu_inv
        support = Zu
    else:
        raise ConfigError(f"unknown GP kind {kind!r}; expected one of {KINDS}")
    Bmat = 0.5 * (Bmat + Bmat.T)
    return GPParams(
        kind=kind,
        support=support.detach().clone(),
        # contiguous, so a model loaded from file (always contiguous) predicts bitwise identically
        beta=beta.detach().contiguous(),
        B=Bmat.detach().contiguous(),
        lengthscale=hyper.lengthscale.detach().clone(),
        signal_var=hyper.signal_var.detach().clone(),
        noise_var=hyper.noise_var.detach().clone(),
        mean_const=hyper.mean_const.detach().clone(),
    )


def predict(params: GPParams, Z, *, include_noise: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Predictive mean ``(..., E)`` and variance ``(..., E)`` at test inputs ``Z`` ``(..., D)``.

    ``params``: a :class:`GP`'s ``params`` (or the GP itself)."""
    params = _params_of(params, "predict")
    include_noise = _check_bool(include_noise, "include_noise")
    Z = as_tensor(Z, name="Z")
    if Z.dim() < 1 or Z.shape[-1] != params.input_dim:
        raise ShapeError(f"test inputs must end in D={params.input_dim}; got shape {tuple(Z.shape)}")
    check_finite(Z, "test inputs Z")
    kz = se_kernel_vec(Z, params.support, params.lengthscale, params.signal_var)  # (..., U)
    mean = params.mean_const + kz @ params.beta
    var_f = (params.signal_var - ((kz @ params.B) * kz).sum(-1)).clamp_min(0.0)
    var = var_f + params.noise_var if include_noise else var_f
    return mean, var.unsqueeze(-1).expand(mean.shape)


def predict_with_grad(params: GPParams, z: torch.Tensor):
    """Mean ``(..., E)``, Jacobian ``(..., E, D)`` of the mean, and y-variance ``(...,)`` (analytic).

    Used on hot paths (EKF linearization): no autograd; ``z`` must be a tensor of the model's dtype,
    its shape is checked, its values are not (the filters use :class:`FastPredictor`; :meth:`GP.predict_with_grad`
    converts and checks).
    """
    params = _params_of(params, "predict_with_grad")
    if not isinstance(z, torch.Tensor) or z.dim() < 1 or z.shape[-1] != params.input_dim:
        raise ShapeError(f"z must be a tensor (..., D={params.input_dim}); got {type(z).__name__} "
                         f"{tuple(getattr(z, 'shape', ()))}")
    diff = params.support - z.unsqueeze(-2)  # (..., U, D): Z_i - z
    kz = params.signal_var * torch.exp(-0.5 * (diff / params.lengthscale).pow(2).sum(-1))  # (..., U)
    mean = params.mean_const + kz @ params.beta
    # d k_i / d z = k_i (Z_i - z) / l^2
    dk = kz.unsqueeze(-1) * diff / params.lengthscale.pow(2)  # (..., U, D)
    jac = params.beta.T @ dk  # (..., E, D)
    var = (params.signal_var - ((kz @ params.B) * kz).sum(-1)).clamp_min(0.0) + params.noise_var
    return mean, jac, var


class FastPredictor:
    r"""The GP's predictive form evaluated for filtering hot paths (one fused pass, no autograd).

    Same quantities as :func:`bayesense.models.predict` / :func:`bayesense.models.predict_with_grad`
    (tested equal to them), organized for speed: the log-kernel as one matmul of augmented vectors,
    :math:`\log k_i = \log\alpha^2 - \tfrac12\|Z_i/\ell\|^2 + (Z_i/\ell)^\top(z/\ell) - \tfrac12\|z/\ell\|^2`
    (the models' difference form builds a ``(..., U, D)`` tensor, ~30x slower for 1000 particles;
    the expansion's rounding, ~eps·‖z/ℓ‖², is negligible in float64 for standardized inputs), the
    mean and the Jacobian of the mean from the kernel vector
    already computed: :math:`\partial m_e/\partial z = (\sum_i \beta_{ie} k_i Z_i - (k^\top\beta)_e z)/\ell^2`.
    """

    def __init__(self, params):
        params = _params_of(params, "FastPredictor")
        self.ls = params.lengthscale  # (D,)
        self.ls2 = params.lengthscale.pow(2)
        Zs = params.support / params.lengthscale  # (U, D)
        U, E = params.beta.shape
        D = params.support.shape[-1]
        self.E, self.D = E, D
        # log k_i(z) = [zs, -|zs|^2/2, 1] . [Zs_i, 1, log sf2 - |Zs_i|^2/2]: one matmul, no (.., U, D) tensor
        c0 = torch.log(params.signal_var) - 0.5 * Zs.pow(2).sum(-1)  # (U,)
        self.Zaug = torch.cat([Zs.mT, torch.ones(1, U, dtype=Zs.dtype), c0.unsqueeze(0)]).contiguous()  # (D+2, U)
        # k^T [beta | beta_e Z_d]: the mean and the Jacobian's first term in one matmul
        self.G = torch.cat([params.beta, (params.beta.unsqueeze(-1) * params.support.unsqueeze(-2)).reshape(U, E * D)],
                           dim=-1)  # (U, E + E*D)
        self.beta = params.beta  # (U, E)
        self.B = params.B  # (U, U)
        self.sf2 = params.signal_var
        self.sn2 = params.noise_var
        self.m0 = params.mean_const  # (E,)

    def kernel(self, z: Tensor) -> Tensor:
        """``k_u(z)`` ``(..., U)`` for ``z`` ``(..., D)``."""
        zs = z / self.ls
        half_sq = -0.5 * (zs * zs).sum(-1, keepdim=True)
        zaug = torch.cat([zs, half_sq, torch.ones_like(half_sq)], dim=-1)  # (..., D+2)
        return torch.exp(zaug @ self.Zaug)  # rounding may put k a few ulps above sf2: harmless

    def var_y(self, k: Tensor) -> Tensor:
        """Predictive variance of y ``(...,)`` from the kernel vector ``(..., U)``."""
        return self._var_from_quad(torch.linalg.vecdot(k @ self.B, k))

    def _var_from_quad(self, quad: Tensor) -> Tensor:
        """y-variance from the quadratic form ``k^T B k``."""
        return (self.sf2 - quad).clamp_min(0.0) + self.sn2

    def mean_var(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """Mean ``(..., E)`` and y-variance ``(...,)``."""
        k = self.kernel(z)
        return self.m0 + k @ self.beta, self.var_y(k)

    def mean_var_cloud(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """:meth:`mean_var` at a particle cloud ``(N, D)``, by kernel interpolation where it pays.

        Most inputs of a particle filter's GP are the same for every particle; over the few that
        vary, each kernel row is interpolated in Chebyshev points on the cloud's bounding box to
        within α²·4 eps per entry (a-priori bound; :mod:`bayesense.models.cloud`), so the variance
        costs :math:`2RU^2 + 2NR^2` instead of :math:`2NU^2`. Falls back to :meth:`mean_var` for
        batched input, more than two varying dims, or no gain.
        """
        if z.dim() != 2 or z.shape[0] < 32:
            return self.mean_var(z)
        plan = plan_cloud(z, self.ls, self.B.shape[0])
        if plan is None:
            return self.mean_var(z)
        W = self.kernel(plan.grid)  # (R, U)
        Wb = W @ self.beta  # (R, E)
        M = (W @ self.B) @ W.T  # (R, R)
        psi = plan.basis(z)
        if psi is None:  # every particle at the same input
            N = z.shape[0]
            return (self.m0 + Wb).expand(N, -1), self.var_y(W).expand(N)
        quad = torch.linalg.vecdot(psi @ M, psi)
        return self.m0 + psi @ Wb, self._var_from_quad(quad)

    def mean_jac_var(self, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Mean ``(..., E)``, Jacobian ``(..., E, D)`` and y-variance ``(...,)``."""
        k = self.kernel(z)  # (..., U)
        kG = k @ self.G  # (..., E + E*D)
        kb = kG[..., : self.E]  # (..., E)  sum_i beta_ie k_i
        kbZ = kG[..., self.E:].unflatten(-1, (self.E, self.D))  # (..., E, D)  sum_i beta_ie k_i Z_i
        jac = (kbZ - kb.unsqueeze(-1) * z.unsqueeze(-2)) / self.ls2
        return self.m0 + kb, jac, self.var_y(k)



# ----------------------------------------------------------------------------------------------
# the model object
# ----------------------------------------------------------------------------------------------
@dataclass
class FitReport:
    """What a fit did: phases, iterations, the best validation NLL, timings."""

    kind: str
    num_train: int
    num_valid: int
    history: list = field(default_factory=list)
    best_valid_nll: float | None = None
    seconds: float = 0.0
    stopped_early: bool = False
    final_objective: float | None = None


class GP:
    """A fitted multi-output GP: a thin object around :class:`GPParams`.

    Attributes:
        params: the frozen predictive parameters. hyper: the hyperparameters.
        meta: free-form JSON-serializable metadata saved with the model (e.g. experiment name,
            input names, the trained input box).

    The parameters' kind, types and shapes are checked at construction (float32 tensors are
    converted to float64); their values (finite, variances and lengthscales in range, B symmetric:
    :func:`check_param_values`, no decomposition) once, when the model is first used (``gp.params``,
    ``predict``, ``moments`` …), so a model holding NaN can still be built and inspected, never used.
    """

    def __init__(self, params: GPParams, hyper: GPHyper | None = None, meta: dict | None = None,
                 report: FitReport | None = None):
        if not isinstance(params, GPParams):
            raise ConfigError(f"GP needs GPParams (from fit_gp, build_params or load), got {type(params).__name__}")
        if hyper is not None and not isinstance(hyper, GPHyper):
            raise ConfigError(f"hyper must be a GPHyper (GPHyper.create) or None, got {type(hyper).__name__}")
        if meta is not None and not isinstance(meta, dict):
            raise ConfigError(f"meta must be a dict (JSON-serializable), got {type(meta).__name__}")
        self.params = params  # checks the shapes (the setter)
        self._hyper = hyper
        self.meta = dict(meta or {})
        self.report = report

    @property
    def params(self) -> GPParams:
        """The predictive parameters, their values checked on first access (:func:`check_param_values`)."""
        return _checked_params(self._params)

    @params.setter
    def params(self, params: GPParams) -> None:
        if not isinstance(params, GPParams):
            raise ConfigError(f"GP needs GPParams (from fit_gp, build_params or load), got {type(params).__name__}")
        t = check_param_tensors(params.kind, params.__dict__)
        if any(t[k] is not getattr(params, k) for k in PARAM_TENSORS):  # float32 converted
            params = replace(params, **t)
        self._params = params
        self._hyper = None
        self._support_cross = None
        self._fast = None

    @property
    def hyper(self) -> GPHyper:
        """The hyperparameters (given, or those of :attr:`params`)."""
        if self._hyper is None:
            p = self.params
            self._hyper = GPHyper(p.lengthscale, p.signal_var, p.noise_var, p.mean_const)
        return self._hyper

    # sizes
    @property
    def input_dim(self) -> int:
        return self._params.input_dim

    @property
    def output_dim(self) -> int:
        return self._params.output_dim

    @property
    def kind(self) -> str:
        return self._params.kind

    def predict(self, Z, include_noise: bool = True):
        """Predictive mean and variance ``(M, E)`` each (variance of y incl. noise by default)."""
        return predict(self.params, Z, include_noise=include_noise)

    def predict_with_grad(self, z):
        """Mean, Jacobian and y-variance at ``z`` ``(..., D)`` (see :func:`bayesense.models.predict_with_grad`)."""
        return predict_with_grad(self.params, check_finite(as_tensor(z, name="z"), "z"))

    @property
    def fast(self) -> FastPredictor:
        """Cached :class:`FastPredictor` for hot paths (filters, particle clouds)."""
        if self._fast is None:
            self._fast = FastPredictor(self.params)
        return self._fast

    @property
    def log_support_cross(self) -> torch.Tensor:
        r"""Cached :math:`-\tfrac14 (Z_i-Z_j)^\top\Lambda^{-1}(Z_i-Z_j)` ``(U, U)``, input independent."""
        if self._support_cross is None:
            from .kernels import sq_dist

            Z = self.params.support
            self._support_cross = -0.25 * sq_dist(Z, Z, self.params.lengthscale)
        return self._support_cross

    def moments(self, mean, cov, validate: bool = True):
        """Exact moments of y for Gaussian input z ~ N(mean, cov); see :func:`bayesense.models.moments.gp_moments`."""
        from .moments import gp_moments

        return gp_moments(self, mean, cov, validate=validate)

    def partial_moments(self, mean_u, cov_u, uncertain_dims):
        """Moments with cached belief terms; see :class:`bayesense.models.moments.PartialMoments`."""
        from .moments import PartialMoments

        return PartialMoments(self, mean_u, cov_u, uncertain_dims)

    def with_params(self, **kw) -> GP:
        """A copy with some :class:`GPParams` fields replaced (checked as :class:`GP` checks them)."""
        fields = ("kind", *PARAM_TENSORS)
        bad = sorted(k for k in kw if k not in fields)
        if bad:
            raise ConfigError(f"with_params takes GPParams fields {fields}; got {bad}")
        return GP(replace(self._params, **kw), meta=self.meta)

    def __repr__(self) -> str:
        p = self._params
        return (f"GP(kind={p.kind!r}, D={p.input_dim}, E={p.output_dim}, U={p.num_support}, "
                f"lengthscale={p.lengthscale.tolist()}, signal_var={float(p.signal_var):.4g}, "
                f"noise_var={float(p.noise_var):.4g})")


# ----------------------------------------------------------------------------------------------
# fitting
# ----------------------------------------------------------------------------------------------
def _validation_nll(params: GPParams, Xv, Yv) -> float:
    try:
        m, v = predict(params, Xv)
    except (NonFiniteError, OutOfDomainError, NotPSDError):  # a numerically failed round: no improvement
        return math.inf
    return float(0.5 * (torch.log(2 * math.pi * v) + (Yv - m).pow(2) / v).mean())


def fit_gp(
    X,
    Y,
    kind: str = "exact",
    num_inducing: int | None = None,
    inducing_init=None,
    seed: int = 0,
    *,
    mean: str = "zero",
    valid_fraction: float = 0.1,
    validation: tuple | None = None,
    init_hyper: GPHyper | None = None,
    optimize_inducing: bool = True,
    max_rounds: int = 25,
    iters_per_round: int = 10,
    patience: int = 3,
    jitter: float = 1e-6,
    min_noise_var: float = 1e-8,
    max_seconds: float | None = None,
    progress: Callable[[str, int, int], None] | None = None,
    meta: dict | None = None,
) -> GP:
    r"""Fit a multi-output GP with shared hyperparameters.

    Args:
        X: ``(N, D)`` inputs. Y: ``(N, E)`` or ``(N,)`` outputs. numpy or torch.
        kind: "exact", "vfe" (Titsias) or "fitc" (SPGP).
        num_inducing: U, number of pseudo-inputs (sparse kinds). Defaults to ``min(N, 300)``.
        inducing_init: ``(U, D)`` initial pseudo-inputs (e.g. a grid); default: a random subset of
            the training inputs drawn with ``seed``.
        seed: seeds the validation split and the default pseudo-input subset.
        mean: "zero" or "constant" (a learned constant mean per output).
        valid_fraction: fraction of points held out for early stopping (ignored if ``validation``
            is given, or when N < 20).
        validation: explicit ``(X_val, Y_val)`` held-out split.
        optimize_inducing: run the second phase that moves the pseudo-inputs.
        max_rounds, iters_per_round: L-BFGS budget per phase; validation NLL checked per round.
        patience: rounds without validation improvement before stopping a phase.
        max_seconds: optional wall-clock budget for the whole fit.
        progress: optional callback ``(phase, round, max_rounds)``.
        meta: metadata stored on the model.

    Returns:
        :class:`GP`; ``gp.report`` tells what the fit did.
    """
    t0 = time.perf_counter()
    if kind not in KINDS:
        raise ConfigError(f"unknown GP kind {kind!r}; expected one of {KINDS}")
    if mean not in ("zero", "constant"):
        raise ConfigError(f"mean must be 'zero' or 'constant', got {mean!r}")
    _check_fit_options(seed=seed, num_inducing=num_inducing, valid_fraction=valid_fraction, max_rounds=max_rounds,
                       iters_per_round=iters_per_round, patience=patience, jitter=jitter,
                       min_noise_var=min_noise_var, max_seconds=max_seconds, meta=meta, progress=progress)
    if kind == "exact" and inducing_init is not None:
        raise ConfigError("inducing_init applies to the sparse kinds ('vfe', 'fitc') only; kind='exact' uses every "
                          "training point as support (leave inducing_init unset, or choose a sparse kind)")
    if kind == "exact" and num_inducing is not None:
        raise ConfigError(f"num_inducing={num_inducing!r} applies to the sparse kinds ('vfe', 'fitc') only; "
                          "kind='exact' uses every training point as support (leave num_inducing unset)")
    X, Y = _prepare_xy(X, Y)
    N, D = X.shape
    E = Y.shape[1]
    gen = torch.Generator().manual_seed(check_seed(seed))
    if validation is not None:
        if not isinstance(validation, tuple | list) or len(validation) != 2:
            raise ShapeError(f"validation must be a pair (X_val, Y_val); got {type(validation).__name__}")
        Xv, Yv = _prepare_xy(*validation)
        if Xv.shape[1] != D or Yv.shape[1] != E:
            raise ShapeError(f"validation data must have D={D}, E={E}; got {tuple(Xv.shape)}, {tuple(Yv.shape)}")
        Xt, Yt = X, Y
    elif valid_fraction > 0 and N >= 20:
        perm = torch.randperm(N, generator=gen)
        nv = max(1, int(round(valid_fraction * N)))
        Xv, Yv = X[perm[:nv]], Y[perm[:nv]]
        Xt, Yt = X[perm[nv:]], Y[perm[nv:]]
    else:
        Xv = Yv = None
        Xt, Yt = X, Y
    Nt = Xt.shape[0]
    if Nt < 2:
        raise InsufficientDataError(f"need at least 2 training points, got {Nt}")

    if kind != "exact":
        if inducing_init is not None:
            Zu0 = as_tensor(inducing_init, name="inducing_init")
            if Zu0.dim() != 2 or Zu0.shape[1] != D:
                raise ShapeError(f"inducing_init must have shape (U, {D}); got {tuple(Zu0.shape)}")
            check_finite(Zu0, "inducing_init")
            U = Zu0.shape[0]
        else:
            U = int(num_inducing) if num_inducing is not None else min(Nt, 300)
            if U > Nt:
                raise InsufficientDataError(f"{U} inducing points requested but only {Nt} training points")
            Zu0 = Xt[torch.randperm(Nt, generator=gen)[:U]].clone()
        if num_inducing is not None and int(num_inducing) != U:
            raise ShapeError(f"num_inducing={num_inducing} but inducing_init has {U} rows")
        if U > Nt:
            raise InsufficientDataError(f"{U} inducing points but only {Nt} training points")
        if U < 1:
            raise InsufficientDataError("need at least one inducing point")
    else:
        Zu0 = None

    # --- initial hyperparameters (unconstrained parametrization: logs) ---
    if init_hyper is not None:
        _check_hyper_shapes(init_hyper, D, E)
        _check_hyper_values(init_hyper)
    if init_hyper is None:
        xstd = Xt.std(0).clamp_min(1e-3) if Nt > 1 else torch.ones(D, dtype=X.dtype)
        mc0 = Yt.mean(0) if mean == "constant" else torch.zeros(E, dtype=X.dtype)
        yvar = (Yt - mc0).pow(2).mean().clamp_min(1e-6)
        init_hyper = GPHyper(xstd, yvar, 0.1 * yvar, mc0)
    raw_ls = torch.log(init_hyper.lengthscale.clone()).requires_grad_(True)
    raw_sf = torch.log(init_hyper.signal_var.clone()).requires_grad_(True)
    raw_sn = torch.log((init_hyper.noise_var - min_noise_var).clamp_min(1e-12)).requires_grad_(True)
    mc = init_hyper.mean_const.clone().requires_grad_(mean == "constant")
    Zu = Zu0.clone().requires_grad_(False) if Zu0 is not None else None

    def hyper_now() -> GPHyper:
        return GPHyper._unchecked(torch.exp(raw_ls), torch.exp(raw_sf), torch.exp(raw_sn) + min_noise_var, mc)

    def objective():
        return -log_marginal_likelihood(Xt, Yt, hyper_now(), kind, Zu, jitter) / (Nt * E)

    report = FitReport(kind=kind, num_train=Nt, num_valid=0 if Xv is None else Xv.shape[0])

    def snapshot():
        return [t.detach().clone() for t in (raw_ls, raw_sf, raw_sn, mc)] + (
            [Zu.detach().clone()] if Zu is not None else [])

    def restore(s):
        with torch.no_grad():
            for t, v in zip((raw_ls, raw_sf, raw_sn, mc), s[:4], strict=True):
                t.copy_(v)
            if Zu is not None:
                Zu.copy_(s[4])

    def current_params() -> GPParams:
        with torch.no_grad():
            return build_params(Xt, Yt, hyper_now(), kind, Zu, jitter)

    phases = [("hyperparameters", [raw_ls, raw_sf, raw_sn] + ([mc] if mean == "constant" else []))]
    if kind != "exact" and optimize_inducing:
        phases.append(("pseudo-inputs", None))

    best_nll = math.inf
    best = snapshot()
    for phase, plist in phases:
        if phase == "pseudo-inputs":
            Zu.requires_grad_(True)
            for t in (raw_ls, raw_sf, raw_sn, mc):
                t.requires_grad_(False)
            plist = [Zu]
        opt = torch.optim.LBFGS(plist, lr=1.0, max_iter=iters_per_round, history_size=20,
                                line_search_fn="strong_wolfe", tolerance_grad=1e-9, tolerance_change=1e-12)

        def closure(opt=opt):
            opt.zero_grad()
            loss = objective()
            loss.backward()
            return loss

        bad = 0
        last_obj = math.inf
        for rnd in range(max_rounds):
            try:
                opt.step(closure)  # returns the objective *before* the step; record the one after it
                with torch.no_grad():
                    obj = float(objective())
            except Exception as exc:  # numerical failure inside a line search: keep best so far
                report.history.append({"phase": phase, "round": rnd, "error": str(exc)})
                restore(best)
                break
            if not math.isfinite(obj):
                restore(best)
                break
            entry = {"phase": phase, "round": rnd, "objective": obj}
            if Xv is not None:
                nll = _validation_nll(current_params(), Xv, Yv)
                entry["valid_nll"] = nll
                if nll < best_nll - 1e-6:
                    best_nll, best, bad = nll, snapshot(), 0
                else:
                    bad += 1
            else:
                best = snapshot()
            report.history.append(entry)
            if progress is not None:
                progress(phase, rnd + 1, max_rounds)
            if bad >= patience:
                report.stopped_early = True
                break
            if abs(last_obj - obj) < 1e-9 * max(1.0, abs(obj)):
                break
            last_obj = obj
            if max_seconds is not None and time.perf_counter() - t0 > max_seconds:
                break
        restore(best)
        if max_seconds is not None and time.perf_counter() - t0 > max_seconds:
            break
    with torch.no_grad():
        hyp = GPHyper(*(t.detach().clone() for t in (torch.exp(raw_ls), torch.exp(raw_sf),
                                                     torch.exp(raw_sn) + min_noise_var, mc)))
        params = build_params(Xt, Yt, hyp, kind, None if Zu is None else Zu.detach(), jitter)
        report.final_objective = float(objective())
    report.best_valid_nll = None if best_nll == math.inf else best_nll
    report.seconds = time.perf_counter() - t0
    return GP(params, hyp, meta=meta, report=report)


def _check_fit_options(*, seed, num_inducing, valid_fraction, max_rounds, iters_per_round, patience, jitter,
                       min_noise_var, max_seconds, meta, progress) -> None:
    check_seed(seed)
    if num_inducing is not None and (as_int(num_inducing) is None or num_inducing < 1):
        raise ConfigError(f"num_inducing must be an integer >= 1 or None, got {num_inducing!r}")
    if not is_real(valid_fraction) or not 0.0 <= valid_fraction < 1.0:
        raise ConfigError(f"valid_fraction must be a number in [0, 1), got {valid_fraction!r}")
    for name, v, lo in (("max_rounds", max_rounds, 0), ("iters_per_round", iters_per_round, 1),
                        ("patience", patience, 1)):
        if as_int(v) is None or v < lo:
            raise ConfigError(f"{name} must be an integer >= {lo}, got {v!r}")
    for name, v in (("jitter", jitter), ("min_noise_var", min_noise_var)):
        if not is_real(v) or not (math.isfinite(v) and v >= 0):
            raise ConfigError(f"{name} must be a finite number >= 0, got {v!r}")
    if max_seconds is not None and (not is_real(max_seconds) or not max_seconds >= 0):
        raise ConfigError(f"max_seconds must be a number >= 0 or None, got {max_seconds!r}")
    if meta is not None and not isinstance(meta, dict):
        raise ConfigError(f"meta must be a dict (JSON-serializable), got {type(meta).__name__}")
    if progress is not None and not callable(progress):
        raise ConfigError(f"progress must be a callable (phase, round, max_rounds) or None, got {type(progress).__name__}")


def grid_inducing(bounds, shape) -> np.ndarray:
    """A full grid of pseudo-inputs over a box: ``bounds`` ``[(lo, hi), ...]`` and ``shape`` per dim."""
    try:
        b = real_array(bounds, "bounds")
    except ShapeError as exc:
        raise ShapeError(f"bounds must be a list of (lo, hi) pairs of real numbers; got {bounds!r} ({exc})") from None
    if b.ndim != 2 or b.shape[1] != 2 or b.shape[0] == 0:
        raise ShapeError(f"bounds must be a list of (lo, hi) pairs, one per input dim; got shape {b.shape}")
    if not np.isfinite(b).all():
        raise NonFiniteError("bounds hold NaN/inf values; finite (lo, hi) pairs are required")
    given = shape
    if is_int(shape):
        shape = [shape]
    elif isinstance(shape, str | bytes | dict) or not hasattr(shape, "__iter__"):
        raise ConfigError(f"shape must give one integer >= 1 per input dim ({b.shape[0]}); got {given!r}")
    shape = list(shape)
    if len(shape) != b.shape[0] or not all(is_int(n) and n >= 1 for n in shape):
        raise ConfigError(f"shape must give one integer >= 1 per input dim ({b.shape[0]}); got {given!r}")
    axes = [np.linspace(lo, hi, int(n)) for (lo, hi), n in zip(b, shape, strict=True)]
    mesh = np.meshgrid(*axes, indexing="ij")
    return np.stack([m.reshape(-1) for m in mesh], axis=-1)
