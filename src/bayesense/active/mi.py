r"""Gaussian mutual information between the hidden parameter and the next observation.

For the Gaussian approximation of the joint of θ and y given action x (SPEC §1; the paper's printed
Eq. 8 is garbled):

.. math:: I(\theta; y\mid x) = \tfrac12\log\det\Sigma - \tfrac12\log\det\big(\Sigma - C S^{-1} C^\top\big)

with :math:`\Sigma` the belief covariance, :math:`C = \mathrm{Cov}[\theta, y]`, :math:`S = \mathrm{Cov}[y]` from the
exact GP moments. For scalar θ it is :math:`-\tfrac12\log(1 - C S^{-1}C^\top/\Sigma)`.
"""

from __future__ import annotations

import torch

from ..gaussian import cholesky


def gaussian_mi(belief_cov: torch.Tensor, C: torch.Tensor, S: torch.Tensor) -> torch.Tensor:
    r"""Gaussian mutual information, batched.

    Args:
        belief_cov: ``(..., Du, Du)`` :math:`\Sigma`. C: ``(..., Du, E)`` Cov[θ, y]. S: ``(..., E, E)``.

    Returns:
        ``(...)`` nats. Computed as :math:`-\tfrac12\log\det(I - L^{-1} C S^{-1} C^\top L^{-\top})` with
        :math:`\Sigma = LL^\top`, which is well conditioned when the information gain is small.
    """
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
        belief_mean: ``(Du,)``; belief_cov: ``(Du, Du)``.
        uncertain_dims: input dims of θ (default: the first ``Du``).
    """

    def __init__(self, gp, belief_mean, belief_cov, uncertain_dims=None):
        belief_mean = torch.as_tensor(belief_mean, dtype=torch.float64).reshape(-1)
        Du = belief_mean.shape[0]
        dims = list(range(Du)) if uncertain_dims is None else list(uncertain_dims)
        self.partial = gp.partial_moments(belief_mean, belief_cov, dims)
        self.belief_cov = self.partial.cov_u

    def moments(self, x: torch.Tensor):
        return self.partial(x)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """MI ``(...)`` for actions ``x`` ``(..., Dx)`` (model units); differentiable in ``x``."""
        m = self.partial(x)
        return gaussian_mi(self.belief_cov, m.cross_cov, m.cov)

    def value_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        r"""MI and its gradient in ``x``: ``(...)`` and ``(..., Dx)``, in closed form (no autograd graph).

        With :math:`A = S^{-1}C^\top` and :math:`P = \Sigma - C S^{-1} C^\top`,
        :math:`\partial I = \operatorname{tr}(P^{-1}\,\partial C\,A) - \tfrac12\operatorname{tr}(A P^{-1} A^\top \partial S)`,
        the derivatives of :math:`C` and :math:`S` from :meth:`~bayesense.models.moments.PartialMoments.jet`.
        The value is :func:`gaussian_mi`'s. What :func:`~bayesense.active.optimize_action` steps with.
        """
        m, _, dS, dC = self.partial.jet(x)  # dS (..., Dx, E, E), dC (..., Dx, Du, E)
        value = gaussian_mi(self.belief_cov, m.cross_cov, m.cov)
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
