r"""Gaussian mutual information between the hidden parameter and the next observation.

For the Gaussian approximation of the joint of θ and y given action x (SPEC §1; the paper's printed
Eq. 8 is garbled):

.. math:: I(\theta; y\mid x) = \tfrac12\log\det\Sigma - \tfrac12\log\det\big(\Sigma - C S^{-1} C^\top\big)

with :math:`\Sigma` the belief covariance, :math:`C = \mathrm{Cov}[\theta, y]`, :math:`S = \mathrm{Cov}[y]` from the
exact GP moments. For scalar θ it is :math:`-\tfrac12\log(1 - C S^{-1}C^\top/\Sigma)`.
"""

from __future__ import annotations

import math

import torch

from ..errors import ConfigError, NotPSDError, OutOfDomainError, ShapeError
from ..gaussian import as_tensor, check_finite, cholesky, rounding_rtol, symmetrize

# a belief mean this many (belief-widened) lengthscales from every pseudo-input is where the sensor
# model has no data: every kernel weight underflows and the objective is 0 for every action
FAR_FROM_DATA_LENGTHSCALES = 20.0


def _float_tensor(x, name: str) -> torch.Tensor:
    if isinstance(x, torch.Tensor) and x.is_floating_point():
        return x  # its dtype kept
    return as_tensor(x, name=name)  # float64; booleans and complex numbers refused


def gaussian_mi(belief_cov: torch.Tensor, C: torch.Tensor, S: torch.Tensor) -> torch.Tensor:
    r"""Gaussian mutual information, batched.

    Args:
        belief_cov: ``(..., Du, Du)`` :math:`\Sigma`. C: ``(..., Du, E)`` Cov[θ, y]. S: ``(..., E, E)``.
            Tensors (their dtype kept) or array-likes (float64).

    Returns:
        ``(...)`` nats. Computed as :math:`-\tfrac12\log\det(I - L^{-1} C S^{-1} C^\top L^{-\top})` with
        :math:`\Sigma = LL^\top`, which is well conditioned when the information gain is small.

    Raises:
        ShapeError: shapes that do not fit together. NonFiniteError: NaN/inf.
        NotPSDError: Σ or S not positive definite, or a joint covariance ``[[Σ, C], [Cᵀ, S]]`` that
            is not positive semi-definite (:math:`C S^{-1} C^\top` exceeding Σ).
    """
    belief_cov = _float_tensor(belief_cov, "belief_cov")
    C = _float_tensor(C, "C")
    S = _float_tensor(S, "S")
    if belief_cov.dim() < 2 or C.dim() < 2 or S.dim() < 2:
        raise ShapeError(f"gaussian_mi needs belief_cov (..., Du, Du), C (..., Du, E), S (..., E, E); got shapes "
                         f"{tuple(belief_cov.shape)}, {tuple(C.shape)}, {tuple(S.shape)}")
    Du, E = C.shape[-2:]
    if belief_cov.shape[-2:] != (Du, Du) or S.shape[-2:] != (E, E):
        raise ShapeError(f"gaussian_mi: C is (..., {Du}, {E}), so belief_cov must be (..., {Du}, {Du}) and S "
                         f"(..., {E}, {E}); got {tuple(belief_cov.shape)} and {tuple(S.shape)}")
    if Du == 0 or E == 0:
        raise ShapeError(f"gaussian_mi needs at least one hidden and one observed dim; got C of shape {tuple(C.shape)}")
    try:
        torch.broadcast_shapes(belief_cov.shape[:-2], C.shape[:-2], S.shape[:-2])
    except RuntimeError:
        raise ShapeError(f"gaussian_mi: the batch shapes of belief_cov {tuple(belief_cov.shape)}, C {tuple(C.shape)} "
                         f"and S {tuple(S.shape)} do not broadcast") from None
    for t, name in ((belief_cov, "belief_cov"), (C, "C"), (S, "S")):
        check_finite(t, name)
    for t, name in ((belief_cov, "belief_cov"), (S, "S")):  # Cholesky would read the lower triangle only
        asym = float((t - t.transpose(-1, -2)).detach().abs().amax())
        if asym > rounding_rtol(t.dtype) * max(1.0, float(t.detach().diagonal(dim1=-2, dim2=-1).abs().amax())):
            raise NotPSDError(f"{name} is not symmetric (max |A - A^T| = {asym:.3e}); expected a covariance matrix")
    with torch.no_grad():
        Sd, Cd, Bd = S.detach(), C.detach(), belief_cov.detach()
        if bool((torch.linalg.cholesky_ex(Bd).info != 0).any()):
            raise NotPSDError("belief_cov must be positive definite (a zero-variance belief has nothing to learn)")
        LS = cholesky(Sd, name="S", warn=False)
        A = torch.linalg.solve_triangular(LS, Cd.transpose(-1, -2), upper=False)  # (..., E, Du)
        P = symmetrize(Bd - A.transpose(-1, -2) @ A)  # Σ - C S^-1 C^T
        scale = Bd.diagonal(dim1=-2, dim2=-1).abs().amax(-1)
        if bool((torch.linalg.eigvalsh(P).amin(-1) < -1e-9 * scale).any()):
            raise NotPSDError("the joint covariance [[belief_cov, C], [C^T, S]] is not positive semi-definite: "
                              "C S^-1 C^T exceeds belief_cov (C too large for these covariances)")
    return _gaussian_mi(belief_cov, C, S)


def _gaussian_mi(belief_cov: torch.Tensor, C: torch.Tensor, S: torch.Tensor) -> torch.Tensor:
    """:func:`gaussian_mi` without its input checks: the objective's path, evaluated per optimizer step."""
    LS = cholesky(S, name="S", warn=False)
    A = torch.linalg.solve_triangular(LS, C.transpose(-1, -2), upper=False)  # (..., E, Du) L_S^-1 C^T
    Lb = torch.linalg.cholesky(belief_cov)
    Bm = torch.linalg.solve_triangular(Lb, A.transpose(-1, -2), upper=False)  # (..., Du, E)
    R = Bm @ Bm.transpose(-1, -2)  # (..., Du, Du)  L^-1 C S^-1 C^T L^-T, eigenvalues in [0, 1)
    Du = R.shape[-1]
    if Du == 1:
        return -0.5 * torch.log1p(-R[..., 0, 0].clamp_max(1 - 1e-15))
    eye = torch.eye(Du, dtype=R.dtype)
    return -0.5 * torch.logdet(eye - R)


class InformationObjective:
    """I(θ; y | x) as a function of the action only, with every belief-only term cached.

    Args:
        gp: sensor model over inputs ordered as ``[θ dims..., action dims...]``.
        belief_mean: ``(Du,)``; belief_cov: ``(Du, Du)``, positive definite.
        uncertain_dims: input dims of θ (default: the first ``Du``).
        box: the action box; when given, :meth:`__call__` refuses actions outside it
            (OutOfDomainError). :meth:`value_and_grad`, the optimizer's per-step path, does not
            check: :func:`~bayesense.active.optimize_action` keeps its iterates inside the box.
            Without a box no action is checked (the model's answer far outside its data is 0).

    Raises:
        ConfigError: ``gp`` is not a sensor model. ShapeError: mean/cov/dims sizes that do not fit
        the model. NonFiniteError / NotPSDError: a NaN mean, a covariance that is not positive
        definite (a zero variance too). OutOfDomainError: a belief mean more than
        :data:`FAR_FROM_DATA_LENGTHSCALES` lengthscales from all of the model's data.
    """

    def __init__(self, gp, belief_mean, belief_cov, uncertain_dims=None, box=None):
        params = getattr(gp, "params", None)
        if not (hasattr(gp, "partial_moments") and hasattr(params, "support") and hasattr(params, "lengthscale")):
            raise ConfigError(f"gp must be a bayesense sensor model (a GP), got {gp!r}")
        belief_mean = as_tensor(belief_mean, name="belief mean")
        if belief_mean.dim() > 2 or (belief_mean.dim() == 2 and belief_mean.shape[0] != 1):  # (Du,) or a (1, Du) row
            raise ShapeError(f"belief mean must be a vector (Du,) or one row (1, Du), got shape "
                             f"{tuple(belief_mean.shape)}")
        belief_mean = belief_mean.reshape(-1)
        Du = belief_mean.shape[0]
        D = int(params.support.shape[-1])
        if uncertain_dims is not None and (isinstance(uncertain_dims, str | bytes)
                                           or not hasattr(uncertain_dims, "__iter__")):
            raise ShapeError(f"uncertain_dims must be a sequence of input dims (ints), got {uncertain_dims!r}")
        dims = list(range(Du)) if uncertain_dims is None else list(uncertain_dims)
        if not 1 <= Du < D or len(dims) != Du or len(set(dims)) != Du or not all(
                hasattr(d, "__index__") and not isinstance(d, bool) and 0 <= d < D for d in dims):
            raise ShapeError(f"the belief mean has {Du} value(s) and uncertain_dims {dims}; the sensor model has {D} "
                             f"inputs: expected 1..{D - 1} distinct dims in 0..{D - 1}, one per mean value")
        cov = as_tensor(belief_cov, name="belief cov")
        if cov.shape != (Du, Du) and not (Du == 1 and cov.dim() < 2 and cov.numel() == 1):  # (Du, Du); a scalar for Du 1
            raise ShapeError(f"belief_cov must be ({Du}, {Du}) for a mean of {Du} value(s), got shape {tuple(cov.shape)}")
        if box is not None and not isinstance(getattr(box, "dim", None), int):
            raise ConfigError(f"box must be an ActionBox, got {box!r}")
        if box is not None and box.dim != D - Du:
            raise ShapeError(f"the belief has {Du} dim(s) and the box {box.dim} action dim(s), but the sensor model "
                             f"has {D} inputs: with this box the belief must have {D - box.dim} dim(s) (the hidden "
                             "parameter's)")
        with torch.no_grad():
            m, c = belief_mean.detach(), cov.detach().reshape(Du, Du)
            if bool(torch.isfinite(m).all()) and bool(torch.isfinite(c).all()):
                widened = c.diagonal().abs() + params.lengthscale[dims].pow(2)
                d2 = ((params.support[:, dims] - m).pow(2) / widened).sum(-1)
                if d2.numel() and float(d2.min()) > FAR_FROM_DATA_LENGTHSCALES**2:
                    raise OutOfDomainError(
                        f"belief mean {m.tolist()} lies {math.sqrt(float(d2.min())):.3g} lengthscales from all of the "
                        f"sensor model's data (more than {FAR_FROM_DATA_LENGTHSCALES:g}): the model knows nothing there")
        self.partial = gp.partial_moments(belief_mean, belief_cov, dims)
        self.belief_cov = self.partial.cov_u
        if bool((torch.linalg.cholesky_ex(self.belief_cov.detach()).info != 0).any()):
            raise NotPSDError(f"belief_cov must be positive definite, got {self.belief_cov.tolist()} "
                              "(a zero-variance belief has nothing left to learn)")
        self.box = box

    def moments(self, x: torch.Tensor):
        return self.partial(x)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """MI ``(...)`` for actions ``x`` ``(..., Dx)`` (model units); differentiable in ``x``.

        Raises:
            OutOfDomainError: with a ``box``, an action outside it. NonFiniteError: NaN actions.
        """
        if self.box is not None:
            x = self.box.validate(x)
        m = self.partial(x)
        return _gaussian_mi(self.belief_cov, m.cross_cov, m.cov)

    def value_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        r"""MI and its gradient in ``x``: ``(...)`` and ``(..., Dx)``, in closed form (no autograd graph).

        With :math:`A = S^{-1}C^\top` and :math:`P = \Sigma - C S^{-1} C^\top`,
        :math:`\partial I = \operatorname{tr}(P^{-1}\,\partial C\,A) - \tfrac12\operatorname{tr}(A P^{-1} A^\top \partial S)`,
        the derivatives of :math:`C` and :math:`S` from :meth:`~bayesense.models.moments.PartialMoments.jet`.
        The value is :func:`gaussian_mi`'s. What :func:`~bayesense.active.optimize_action` steps with.
        """
        m, _, dS, dC = self.partial.jet(x)  # dS (..., Dx, E, E), dC (..., Dx, Du, E)
        value = _gaussian_mi(self.belief_cov, m.cross_cov, m.cov)
        C = m.cross_cov  # (..., Du, E)
        LS = cholesky(m.cov, name="S", warn=False)
        A = torch.cholesky_solve(C.transpose(-1, -2), LS)  # (..., E, Du)
        P = self.belief_cov - C @ A  # (..., Du, Du)
        Du = P.shape[-1]
        if Du == 1:
            live = (P[..., 0, 0] > 1e-15 * self.belief_cov[0, 0]).to(P.dtype)  # gaussian_mi's clamp
            Pinv = (live / P[..., 0, 0].clamp_min(1e-15 * self.belief_cov[0, 0]))[..., None, None]
        else:
            Pinv = torch.cholesky_inverse(cholesky(0.5 * (P + P.transpose(-1, -2)), name="posterior cov", warn=False))
        AP = (A @ Pinv).unsqueeze(-3)  # (..., 1, E, Du)
        g = ((dC.transpose(-1, -2) * AP).sum((-1, -2))  # tr(P^-1 dC A) = sum(dC^T ⊙ A P^-1)
             - 0.5 * ((AP @ A.transpose(-1, -2).unsqueeze(-3)) * dS).sum((-1, -2)))
        return value, g
