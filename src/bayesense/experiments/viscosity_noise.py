r"""The viscosity sensor's noise, as a run sees it: heteroscedastic in the action, correlated within a grasp.

Three facts about the tactile features that the paper's homoscedastic, independent-noise sensor model
misses, measured on the simulated rig (and true of any re-grasped bottle):

1. **The noise level depends on the action** by more than an order of magnitude. At f ≤ 0.6 Hz
   little but noise and weak harmonics lies in the 1.35–2.9 Hz band and the (log) features
   scatter with s.d. ≈ 0.65; at f ≥ 0.9 Hz, where the harmonics meet the slosh mode, the s.d. is
   0.02–0.1. One noise variance shared by all actions (the paper's GP) is then set by the noisy
   region: ≈ 20× too large where the information is and too small nowhere, which blurs the model
   exactly where it matters.

   *Whitening* (:class:`NoiseWhitening`): the model is trained on, and compares,
   :math:`y' = (y - c) / s(x)`, with :math:`s(x)` the feature noise s.d. at action :math:`x`
   estimated from repeated recordings of the same (liquid, action) in the training data and
   smoothed over the action box. The transform is known and invertible at a known action, so the
   mutual information :math:`I(\theta; y \mid x) = I(\theta; y' \mid x)` is unchanged by it, and
   the GP's shared noise variance now fits every region.

2. **Within one grasp the errors repeat.** A run keeps one grasp of the bottle; the contact
   patches and texel gains of that grasp shift the features by an amount that persists from step
   to step at the same action and fades over a few hundredths of a hertz / degrees of action
   (measured correlation of per-grasp mean features: ≈ 0.4–0.5 for actions 0.04 Hz / 5° apart,
   ≈ 0 for actions far apart). A filter that treats each step's error as independent becomes
   overconfident as soon as an action is repeated — and the MI-optimal action often is.

   *Offset state* (:class:`GraspBias`, :class:`RunBelief`): with
   :math:`y' = f(\theta, x) + s(x) + w`, :math:`s(x) = \sum_c b_c(x)`, the filter's state is
   :math:`[\theta, s(x_1), \dots, s(x_K)]`, the offset sum at each distinct action visited. Each
   component :math:`b_c` is a Gaussian process over the action,
   :math:`\mathrm{Cov}[b_c(x), b_c(x')] = \sqrt{v_c(x) v_c(x')}\,\rho_c(x, x')\,\Sigma_c`, so a new
   action's sum is a linear regression on the stored sums plus an independent part (exact; a
   Markov-only version, tried first, let the optimizer "reset" the offset by alternating two
   tilts). The components:

   * the grasp's (:math:`v \equiv 1`; :math:`\Sigma_b` and :math:`\ell_b` fitted to the products of GP
     residuals of recording pairs within the same training grasp session, a covariogram over the
     action distance; :math:`w` keeps the rest of the GP's noise,
     :math:`\Sigma_w = \Sigma_\text{noise} - \Sigma_b`, with :math:`\Sigma_\text{noise}` the GP's noise
     level with the measured correlation between neighbouring spectral bins, ≈ 0.5–0.8);
   * the model's discrepancy at a liquid it was not trained on (:func:`estimate_discrepancy`: an
     action-dependent variance :math:`v_d(x)` from leave-one-liquid-out residuals of every
     training liquid in turn, and a correlation over the action that mixes the GP's action
     lengthscales with a fitted long-range part: a liquid the model has not seen tends to be
     "off" in the same direction over much of the box).

   The moments stay exact: the offsets enter linearly and are jointly Gaussian with :math:`\theta`,
   so :math:`E[s \mid \theta]` is linear in :math:`\theta` and
   :math:`\mathrm{Cov}[s, f(\theta, x)] = \Sigma_{s\theta}\Sigma_{\theta\theta}^{-1}\mathrm{Cov}[\theta, f]`;
   hence (with :math:`m, S_f, C_{\theta f}` the GP's exact uncertain-input moments)
   :math:`E[y'] = m + \mu_s`,
   :math:`\mathrm{Cov}[y'] = S_f - \sigma^2 I + \Sigma_w + \Sigma_{ss} + K + K^\top` with
   :math:`K = \mathrm{Cov}[s, f]`, and, for the state z,
   :math:`\mathrm{Cov}[z, y'] = \mathrm{Cov}[z, f] + \mathrm{Cov}[z, s]`.
   The mutual information for a candidate action uses the offsets predicted there from the whole
   history, so a repeated action's diminishing return is priced in.

3. **A recording's effective viscosity scatters around its label.** On held-out grasp sessions
   the features look as if θ itself were perturbed a little per recording (the grip and the
   liquid's state change the damping the pads feel). *θ jitter* (:func:`estimate_theta_jitter`):
   :math:`y' = f(\theta + \varepsilon, x) + s(x) + w`, :math:`\varepsilon \sim \mathcal N(0,
   \sigma_\varepsilon^2)` per recording, the variance fitted by maximum likelihood on the held-out
   sessions (input noise on one GP input, as in NIGP). Exact: f's moments are taken at the input
   :math:`u = \theta + \varepsilon` with variance :math:`\Sigma_{\theta\theta} + \sigma_\varepsilon^2`,
   and :math:`\mathrm{Cov}[z, f] = \mathrm{Cov}[z, \theta]\,\mathrm{Var}[u]^{-1}\mathrm{Cov}[u, f]`.
   It caps what one recording can say about θ (at most :math:`1/\sigma_\varepsilon^2` of
   information), which matters exactly where the model is sharpest.

Models without these entries in their metadata (older files, or user tables without repeated
actions / grasp sessions) run exactly as before: homoscedastic, independent steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from scipy.linalg import lapack as _lapack

from ..errors import (
    ConfigError,
    InsufficientDataError,
    ModelFileError,
    NonFiniteError,
    NotPSDError,
    ShapeError,
)
from ..gaussian import Gaussian, as_tensor, check_finite, cholesky
from ..models.moments import scalar_moments_np, scalar_moments_plan

F64 = torch.float64

__all__ = ["OFFSET_NUGGET", "BiasedInformationObjective", "GraspBias", "NoiseWhitening", "OffsetComponent", "RunBelief",
           "ScaleField", "estimate_discrepancy", "estimate_grasp_bias", "estimate_theta_jitter", "estimate_whitening",
           "offset_nugget"]


# ------------------------------------------------------------------------------------------------
# 1. whitening: y' = (y - c) / s(x)
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class NoiseWhitening:
    """Per-action feature noise s.d. ``s(x)`` on a grid over the action box, and the centre ``c``.

    Attributes:
        center: ``(E,)`` c. f_nodes: ``(nf,)``, a_nodes: ``(na,)`` grid nodes (model units).
        log_scale: ``(nf, na)`` log s at the nodes (bilinear in between, clamped outside).
    """

    center: np.ndarray
    f_nodes: np.ndarray
    a_nodes: np.ndarray
    log_scale: np.ndarray

    def scale(self, actions) -> np.ndarray:
        """s(x) ``(N,)`` for actions ``(N, 2)`` (or ``(2,)`` → ``()``)."""
        a = np.asarray(actions, dtype=float)
        single = a.ndim == 1
        a = a.reshape(-1, 2)

        def locate(nodes, v):
            v = np.clip(v, nodes[0], nodes[-1])
            i = np.clip(np.searchsorted(nodes, v, side="right") - 1, 0, len(nodes) - 2)
            return i, (v - nodes[i]) / (nodes[i + 1] - nodes[i])

        i, u = locate(self.f_nodes, a[:, 0])
        j, w = locate(self.a_nodes, a[:, 1])
        L = self.log_scale
        ls = ((1 - u) * (1 - w) * L[i, j] + u * (1 - w) * L[i + 1, j] + (1 - u) * w * L[i, j + 1]
              + u * w * L[i + 1, j + 1])
        s = np.exp(ls)
        return s[0] if single else s

    def apply(self, Y, actions) -> np.ndarray:
        """``y' = (y - c) / s(x)`` row by row."""
        Y = np.asarray(Y, dtype=float)
        s = self.scale(np.asarray(actions, dtype=float).reshape(-1, 2)).reshape(-1)
        out = (Y.reshape(-1, self.center.size) - self.center) / s[:, None]
        return out.reshape(Y.shape)

    def invert(self, Yw, actions) -> np.ndarray:
        """``y = c + s(x) y'`` (for plotting the model in feature units)."""
        Yw = np.asarray(Yw, dtype=float)
        s = self.scale(np.asarray(actions, dtype=float).reshape(-1, 2)).reshape(-1)
        return (Yw.reshape(-1, self.center.size) * s[:, None] + self.center).reshape(Yw.shape)

    def to_meta(self) -> dict:
        return {"center": self.center.tolist(), "f_nodes": self.f_nodes.tolist(),
                "a_nodes": self.a_nodes.tolist(), "log_scale": self.log_scale.tolist()}

    @classmethod
    def from_meta(cls, d: dict) -> NoiseWhitening:
        if not isinstance(d, dict):
            raise ModelFileError(f"the model's noise whitening entry must be a JSON object, got {type(d).__name__}")
        try:
            w = cls(np.asarray(d["center"], float), np.asarray(d["f_nodes"], float),
                    np.asarray(d["a_nodes"], float), np.asarray(d["log_scale"], float))
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFileError(f"the model's noise whitening entry is malformed ({exc})") from exc
        ok = (w.center.ndim == 1 and w.f_nodes.ndim == 1 and w.a_nodes.ndim == 1 and w.f_nodes.size >= 2
              and w.a_nodes.size >= 2 and w.log_scale.shape == (w.f_nodes.size, w.a_nodes.size)
              and np.all(np.diff(w.f_nodes) > 0) and np.all(np.diff(w.a_nodes) > 0)
              and all(np.isfinite(v).all() for v in (w.center, w.f_nodes, w.a_nodes, w.log_scale)))
        if not ok:
            raise ModelFileError("the model's noise whitening entry is malformed (shapes or values)")
        return w


def _nearest_node(v: float, nodes: np.ndarray) -> int:
    """Index of the evenly spaced ``nodes`` closest to ``v`` (clamped to the grid)."""
    return int(np.clip(np.rint((v - nodes[0]) / (nodes[1] - nodes[0])), 0, nodes.size - 1))


def _fill_from_nearest(grid: np.ndarray, filled: np.ndarray) -> np.ndarray:
    """``grid`` with every unfilled node given the value of its nearest filled one (in place)."""
    if not filled.all():
        I, J = np.nonzero(filled)
        for i, j in zip(*np.nonzero(~filled), strict=True):
            k = np.argmin((I - i) ** 2 + (J - j) ** 2)
            grid[i, j] = grid[I[k], J[k]]
    return grid


def estimate_whitening(theta, actions, Y, box_lower, box_upper, nodes: tuple[int, int] = (13, 13),
                       min_groups: int = 20, smooth_cells: float = 0.7) -> NoiseWhitening | None:
    """Estimate s(x) from repeated recordings of the same (θ, action); None if too few repeats.

    Rows with equal θ and action (to 1e-6) form a group; each group with ≥ 2 rows gives the
    within-group variance pooled over the outputs. Groups are assigned to the nearest node of an
    ``nodes`` grid over the box, pooled per node (weighted by degrees of freedom), empty nodes take
    their nearest filled neighbour, and log s is smoothed with a Gaussian of ``smooth_cells`` nodes.
    """
    from scipy.ndimage import gaussian_filter

    theta = np.asarray(theta, float).reshape(-1)
    A = np.asarray(actions, float).reshape(-1, 2)
    Y = np.asarray(Y, float)
    key = np.round(np.column_stack([theta, A]) * 1e6).astype(np.int64)
    _, inv, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    keep = np.flatnonzero(counts >= 2)
    if keep.size < min_groups:
        return None
    nf, na = nodes
    fn = np.linspace(box_lower[0], box_upper[0], nf)
    an = np.linspace(box_lower[1], box_upper[1], na)
    ss = np.zeros((nf, na))
    dof = np.zeros((nf, na))
    for g in keep:
        rows = np.flatnonzero(inv == g)
        n = rows.size
        v = Y[rows].var(0, ddof=1).mean()
        f, a = A[rows[0]]
        i, j = _nearest_node(f, fn), _nearest_node(a, an)
        ss[i, j] += (n - 1) * v
        dof[i, j] += n - 1
    filled = dof > 0
    logv = np.full((nf, na), np.nan)
    logv[filled] = np.log(np.maximum(ss[filled] / dof[filled], 1e-300))
    logv = gaussian_filter(_fill_from_nearest(logv, filled), smooth_cells, mode="nearest")
    return NoiseWhitening(center=Y.mean(0), f_nodes=fn, a_nodes=an, log_scale=0.5 * logv)


# ------------------------------------------------------------------------------------------------
# 2. the grasp-bias state
# ------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ScaleField:
    """A variance field over the action box on an evenly spaced node grid (bilinear in between, clamped outside)."""

    f_nodes: torch.Tensor
    a_nodes: torch.Tensor
    var: torch.Tensor  # (nf, na), >= 0

    def __post_init__(self):
        if not (self.f_nodes.ndim == 1 and self.a_nodes.ndim == 1 and self.f_nodes.numel() >= 2
                and self.a_nodes.numel() >= 2 and self.var.shape == (self.f_nodes.numel(), self.a_nodes.numel())):
            raise ShapeError(f"a scale field needs 1-D node vectors of >= 2 values each and values (nf, na); got "
                             f"nodes {tuple(self.f_nodes.shape)} and {tuple(self.a_nodes.shape)}, values "
                             f"{tuple(self.var.shape)}")
        for name, n in (("frequency", self.f_nodes), ("angle", self.a_nodes)):
            # the lookups locate a cell from the node range alone, so the nodes must be evenly spaced
            d = torch.diff(n)
            if not (bool(torch.isfinite(n).all()) and bool((d > 0).all())
                    and float((d - d.mean()).abs().max()) <= 1e-9 * float(d.mean())):
                raise ShapeError(f"a scale field's {name} nodes must be finite, increasing and evenly spaced; got "
                                 f"{n.tolist()}")
        if not bool(torch.isfinite(self.var).all()):
            raise NonFiniteError("a scale field's values (variances) must be finite; got NaN or inf")
        if not bool((self.var >= 0).all()):
            raise NotPSDError(f"a scale field's values are variances and must be >= 0; got minimum {float(self.var.min())}")
        nf, na = self.f_nodes.numel(), self.a_nodes.numel()
        lo = torch.stack([self.f_nodes[0], self.a_nodes[0]])
        hi = torch.stack([self.f_nodes[-1], self.a_nodes[-1]])
        # for _cell, both dims at once (the action search looks the field up ~10 times per
        # selection): the node range, index scale and last cell per dim, the nodes end to end with
        # each dim's offset, the values flattened, and the flat offsets of a cell's four corners
        object.__setattr__(self, "_geometry", (
            lo, hi, torch.tensor([nf - 1, na - 1], dtype=F64) / (hi - lo), torch.tensor([nf - 2, na - 2]),
            torch.cat([self.f_nodes, self.a_nodes]), torch.tensor([0, nf]), self.var.reshape(-1),
            torch.tensor([0, na, 1, na + 1]), na))
        object.__setattr__(self, "_geometry_np", tuple(g.detach().numpy() if isinstance(g, torch.Tensor) else g
                                                       for g in self._geometry))

    def _cell(self, x: torch.Tensor):
        """The corner values (v00, v10, v01, v11) of the cell holding ``x`` (clamped to the node
        range) and the fractional position (u, w) in it; differentiable in ``x``."""
        lo, hi, scale, last, nodes, offset, flat, corner, na = self._geometry
        v = torch.clamp(x, lo, hi)
        i = torch.minimum(torch.floor((v.detach() - lo) * scale).long().clamp_min(0), last)  # (..., 2)
        k = i + offset
        left = nodes[k]
        frac = ((v - left) / (nodes[k + 1] - left)).unbind(-1)
        corners = flat[(i[..., 0] * na + i[..., 1]).unsqueeze(-1) + corner].unbind(-1)
        return corners, frac[0], frac[1]

    def at(self, x: torch.Tensor) -> torch.Tensor:
        """Variance at actions ``x`` ``(..., 2)`` → ``(...)``; differentiable in ``x``."""
        (v00, v10, v01, v11), u, w = self._cell(x)
        return (1 - u) * (1 - w) * v00 + u * (1 - w) * v10 + (1 - u) * w * v01 + u * w * v11

    def at_with_grad_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`at` and its gradient in ``x``, in numpy, for actions ``x`` ``(B, 2)``: ``(B,)`` and
        ``(B, 2)``, the gradient 0 beyond a clamped side and passing on it, as autograd's through
        :meth:`at` (the action search's inner loop; see
        :meth:`BiasedInformationObjective.value_and_grad`)."""
        lo, hi, scale, last, nodes, offset, flat, corner, na = self._geometry_np
        inside = ((x >= lo) & (x <= hi)).astype(x.dtype)
        v = np.clip(x, lo, hi)
        i = np.minimum(np.maximum(np.floor((v - lo) * scale).astype(np.int64), 0), last)  # (B, 2)
        k = i + offset
        left = nodes[k]
        step = nodes[k + 1] - left
        frac, dfrac = (v - left) / step, inside / step
        u, w = frac[:, 0], frac[:, 1]
        v00, v10, v01, v11 = flat[(i[:, 0] * na + i[:, 1])[:, None] + corner].T
        val = (1 - u) * (1 - w) * v00 + u * (1 - w) * v10 + (1 - u) * w * v01 + u * w * v11
        gf = ((1 - w) * (v10 - v00) + w * (v11 - v01)) * dfrac[:, 0]
        ga = ((1 - u) * (v01 - v00) + u * (v11 - v10)) * dfrac[:, 1]
        return val, np.stack([gf, ga], -1)

    def at_float(self, f: float, a: float) -> float:
        """:meth:`at` for one action given as floats (the filter's hot path; not differentiable)."""
        tab = self.__dict__.get("_table")
        if tab is None:
            fn, an = self.f_nodes.tolist(), self.a_nodes.tolist()
            tab = (fn[0], fn[-1], len(fn), an[0], an[-1], len(an), self.var.tolist(), fn, an)
            object.__setattr__(self, "_table", tab)
        f0, f1, nf, a0, a1, na, V, fn, an = tab

        def locate(v, lo, hi, n, nodes):
            v = min(max(v, lo), hi)
            i = min(max(int(math.floor((v - lo) * ((n - 1) / (hi - lo)))), 0), n - 2)
            return i, (v - nodes[i]) / (nodes[i + 1] - nodes[i])

        i, u = locate(f, f0, f1, nf, fn)
        j, w = locate(a, a0, a1, na, an)
        return ((1 - u) * (1 - w) * V[i][j] + u * (1 - w) * V[i + 1][j] + (1 - u) * w * V[i][j + 1]
                + u * w * V[i + 1][j + 1])

    def to_meta(self) -> dict:
        return {"f_nodes": self.f_nodes.tolist(), "a_nodes": self.a_nodes.tolist(), "var": self.var.tolist()}

    @classmethod
    def from_meta(cls, d: dict) -> ScaleField:
        # the constructor checks the shapes, the nodes' spacing and the values (ShapeError /
        # NonFiniteError / NotPSDError, all ValueErrors, which the model loader reports as a malformed file)
        return cls(torch.tensor(d["f_nodes"], dtype=F64), torch.tensor(d["a_nodes"], dtype=F64),
                   torch.tensor(d["var"], dtype=F64))


@dataclass(frozen=True)
class OffsetComponent:
    r"""A persistent offset over the action: covariance :math:`v(x)^{1/2} v(x')^{1/2}\,\rho(x, x')\,\Sigma`."""

    cov: torch.Tensor  # (E, E) Σ
    lengthscale: tuple[float, float]
    scale: ScaleField | None = None  # v(x); None: 1
    long_share: float = 0.0  # w: ρ = (1 - w) SE(ℓ) + w SE(ℓ_long)
    long_lengthscale: tuple[float, float] | None = None

    def var_at(self, x: torch.Tensor) -> torch.Tensor:
        return torch.ones(x.shape[:-1], dtype=F64) if self.scale is None else self.scale.at(x)

    def _mixture(self):
        """``[(weight, ℓ²), …]``: ρ = Σ weight · SE(ℓ)."""
        out = [(1.0 - self.long_share, torch.as_tensor(self.lengthscale, dtype=F64).pow(2))]
        if self.long_share > 0:
            out.append((self.long_share, torch.as_tensor(self.long_lengthscale, dtype=F64).pow(2)))
        return out

    def corr(self, x: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
        """Correlation ρ(x, X) of the offsets (before the scale), broadcast over the last dim."""
        d2 = (x - X).pow(2)
        return sum(wt * torch.exp(-0.5 * (d2 / l2).sum(-1)) for wt, l2 in self._mixture())

    def corr_np(self, x: np.ndarray, X: np.ndarray) -> np.ndarray:
        """:meth:`corr` in numpy (the filter's hot path)."""
        k = np.exp(-0.5 * (((x - X) / np.asarray(self.lengthscale)) ** 2).sum(-1))
        if self.long_share > 0:
            k2 = np.exp(-0.5 * (((x - X) / np.asarray(self.long_lengthscale)) ** 2).sum(-1))
            k = (1.0 - self.long_share) * k + self.long_share * k2
        return k

    def kernel(self, x: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
        """Scalar kernel between ``x`` ``(..., 2)`` and ``X`` ``(K, 2)`` → ``(..., K)``."""
        k = self.corr(x.unsqueeze(-2), X)
        if self.scale is not None:
            k = k * (self.scale.at(x).unsqueeze(-1) * self.scale.at(X)).clamp_min(0).sqrt()
        return k


@dataclass(frozen=True)
class GraspBias:
    """The noise of the whitened features as a run sees it.

    Attributes:
        noise_cov: ``(E, E)`` total observation-noise covariance (the GP's noise level, with the
            measured correlation between neighbouring spectral bins).
        bias_cov: ``(E, E)`` the part of it that is the grasp's offset ``b`` (≤ noise_cov).
        lengthscale: ``(f Hz, φ deg)`` over which the offset decorrelates.
    """

    noise_cov: torch.Tensor
    bias_cov: torch.Tensor
    lengthscale: tuple[float, float]
    disc_cov: torch.Tensor | None = None
    disc_lengthscale: tuple[float, float] | None = None
    disc_scale: ScaleField | None = None
    disc_long_share: float = 0.0
    disc_long_lengthscale: tuple[float, float] | None = None
    theta_jitter: float = 0.0  # variance of a per-recording perturbation of θ: y = f(θ + ε, x) + ...

    @property
    def white_cov(self) -> torch.Tensor:
        return self.noise_cov - self.bias_cov

    @property
    def components(self) -> list[OffsetComponent]:
        """The persistent offsets: the grasp's, then the model discrepancy's (if fitted)."""
        out = [OffsetComponent(self.bias_cov, self.lengthscale)]
        if self.disc_cov is not None:
            out.append(OffsetComponent(self.disc_cov, self.disc_lengthscale, self.disc_scale,
                                       self.disc_long_share, self.disc_long_lengthscale))
        return out

    def to_meta(self) -> dict:
        d = {"noise_cov": self.noise_cov.tolist(), "bias_cov": self.bias_cov.tolist(),
             "lengthscale": list(self.lengthscale)}
        if self.disc_cov is not None:
            d.update({"disc_cov": self.disc_cov.tolist(), "disc_lengthscale": list(self.disc_lengthscale)})
            if self.disc_scale is not None:
                d["disc_scale"] = self.disc_scale.to_meta()
            if self.disc_long_share > 0:
                d.update({"disc_long_share": float(self.disc_long_share),
                          "disc_long_lengthscale": list(self.disc_long_lengthscale)})
        if self.theta_jitter > 0:
            d["theta_jitter"] = float(self.theta_jitter)
        return d

    @classmethod
    def from_meta(cls, d: dict, E: int) -> GraspBias:
        if not isinstance(d, dict):
            raise ModelFileError(f"the model's noise-model entry must be a JSON object, got {type(d).__name__}")
        try:
            disc = d.get("disc_cov")
            g = cls(torch.tensor(d["noise_cov"], dtype=F64), torch.tensor(d["bias_cov"], dtype=F64),
                    (float(d["lengthscale"][0]), float(d["lengthscale"][1])),
                    None if disc is None else torch.tensor(disc, dtype=F64),
                    None if disc is None else (float(d["disc_lengthscale"][0]), float(d["disc_lengthscale"][1])),
                    None if d.get("disc_scale") is None else ScaleField.from_meta(d["disc_scale"]),
                    float(d.get("disc_long_share", 0.0)),
                    None if d.get("disc_long_lengthscale") is None
                    else (float(d["disc_long_lengthscale"][0]), float(d["disc_long_lengthscale"][1])),
                    float(d.get("theta_jitter", 0.0)))
        except (KeyError, TypeError, ValueError, IndexError, RuntimeError) as exc:
            raise ModelFileError(f"the model's noise-model entry is malformed ({exc})") from exc
        covs = [g.noise_cov, g.bias_cov] + ([] if g.disc_cov is None else [g.disc_cov])
        lss = ([g.lengthscale] + ([] if g.disc_cov is None else [g.disc_lengthscale])
               + ([g.disc_long_lengthscale] if g.disc_long_share > 0 else []))
        ok = (all(c.shape == (E, E) and bool(torch.isfinite(c).all()) for c in covs)
              and all(ls is not None and math.isfinite(v) and v > 0 for ls in lss for v in ls)
              and 0.0 <= g.disc_long_share <= 1.0 and math.isfinite(g.theta_jitter) and g.theta_jitter >= 0)
        if ok:
            ok = (float(torch.linalg.eigvalsh(g.white_cov).min()) > 0
                  and float(torch.linalg.eigvalsh(g.bias_cov).min()) >= -1e-12
                  and (g.disc_cov is None or float(torch.linalg.eigvalsh(g.disc_cov).min()) >= -1e-12))
        if not ok:
            raise ModelFileError(f"the model's noise-model entry is invalid: covariances must be {E}x{E}, "
                                 "0 <= bias_cov < noise_cov, disc_cov >= 0, lengthscales > 0, "
                                 "0 <= disc_long_share <= 1, theta_jitter >= 0")
        return g


def _psd_clip(A: np.ndarray, lo: float = 0.0) -> np.ndarray:
    A = 0.5 * (A + A.T)
    w, V = np.linalg.eigh(A)
    return (V * np.maximum(w, lo)) @ V.T


def _covariogram(prod: np.ndarray, d: np.ndarray, lf_grid, la_grid) -> tuple[float, float, float]:
    """Least-squares fit of ``v exp(-½((Δf/ℓf)² + (Δφ/ℓφ)²))`` to pair products: ``(v, ℓf, ℓφ)``, ℓ on the grids."""
    best = None
    for lf in lf_grid:
        for la in la_grid:
            k = np.exp(-0.5 * ((d[:, 0] / lf) ** 2 + (d[:, 1] / la) ** 2))
            kk = float(k @ k)
            if kk <= 0:
                continue
            v = max(float(prod @ k) / kk, 0.0)
            sse = float(((prod - v * k) ** 2).sum())
            if best is None or sse < best[0]:
                best = (sse, v, float(lf), float(la))
    return best[1:]


def estimate_grasp_bias(residuals, actions, groups, noise_var: float, max_share: float = 0.9,
                        max_pairs: int = 200_000, seed: int = 0) -> tuple[GraspBias, dict]:
    r"""Fit the noise model to GP residuals of the training recordings.

    * ``noise_cov``: the residual covariance across the E outputs, rescaled so that its mean
      diagonal equals the GP's noise variance (the GP keeps its calibrated level; the neighbouring
      spectral bins' correlation, ≈ 0.5–0.8 from the window's leakage, is what is added).
    * ``bias_cov`` and ``lengthscale``: a covariogram ``Σ_b exp(-½‖Δx/ℓ‖²)`` fitted by least squares
      to the residual products of recording pairs within one grasp session (ℓ on a log grid with the
      products averaged over outputs, then the matrix Σ_b in closed form), projected so that
      ``0 ≤ Σ_b ≤ max_share · noise_cov``.

    Returns:
        the fit and a summary dict (pairs used, fitted values).
    """
    R = np.asarray(residuals, float)
    A = np.asarray(actions, float).reshape(-1, 2)
    g = np.asarray(groups).reshape(-1)
    if not (R.shape[0] == A.shape[0] == g.shape[0]):
        raise ShapeError(f"residuals {R.shape}, actions {A.shape} and groups {g.shape} must have equal rows")
    order = np.argsort(g, kind="stable")
    gs = g[order]
    starts = np.flatnonzero(np.r_[True, gs[1:] != gs[:-1]])
    ends = np.r_[starts[1:], gs.size]
    ii, jj = [], []
    for s, e in zip(starts, ends, strict=True):
        idx = order[s:e]
        if idx.size < 2:
            continue
        a, b = np.triu_indices(idx.size, 1)
        ii.append(idx[a])
        jj.append(idx[b])
    if not ii:
        raise ConfigError("grasp sessions with at least two recordings are needed to fit the grasp bias")
    ii, jj = np.concatenate(ii), np.concatenate(jj)
    if ii.size > max_pairs:
        pick = np.random.default_rng(seed).choice(ii.size, max_pairs, replace=False)
        ii, jj = ii[pick], jj[pick]
    prod = (R[ii] * R[jj]).mean(1)
    d = A[ii] - A[jj]
    v, lf, la = _covariogram(prod, d, np.geomspace(0.005, 1.0, 31), np.geomspace(0.5, 200.0, 31))
    k = np.exp(-0.5 * ((d[:, 0] / lf) ** 2 + (d[:, 1] / la) ** 2))
    Sb = (R[ii] * k[:, None]).T @ R[jj] / float(k @ k)
    Sb = _psd_clip(Sb)
    C = np.cov(R.T)
    N = C * (noise_var / float(np.mean(np.diag(C))))
    # 0 <= Sb <= max_share * N: clip the eigenvalues of N^-1/2 Sb N^-1/2 to [0, max_share]
    L = np.linalg.cholesky(N)
    Li = np.linalg.inv(L)
    M = _psd_clip(Li @ Sb @ Li.T)
    w, V = np.linalg.eigh(M)
    capped = bool(w.max() > max_share)
    Sb = L @ ((V * np.clip(w, 0.0, max_share)) @ V.T) @ L.T
    Sb = 0.5 * (Sb + Sb.T)
    fit = GraspBias(torch.tensor(N, dtype=F64), torch.tensor(Sb, dtype=F64), (float(lf), float(la)))
    info = {"pairs": int(ii.size), "mean_bias_var_fitted": v, "mean_bias_var": float(np.mean(np.diag(Sb))),
            "lengthscale": list(fit.lengthscale), "noise_var": float(noise_var),
            "residual_var": float(np.mean(np.diag(C))), "capped": capped}
    return fit, info


def _nnls2(g11: float, g12: float, g22: float, b1: float, b2: float) -> tuple[float, np.ndarray]:
    """min ‖y - c₁k₁ - c₂k₂‖² over c ≥ 0 from the normal equations: ``(SSE - ‖y‖², c)``."""
    cands = []
    det = g11 * g22 - g12 * g12
    if det > 1e-300:
        c = np.array([(g22 * b1 - g12 * b2) / det, (g11 * b2 - g12 * b1) / det])
        if (c >= 0).all():
            cands.append(c)
    cands += [np.array([max(b1 / g11, 0.0) if g11 > 0 else 0.0, 0.0]),
              np.array([0.0, max(b2 / g22, 0.0) if g22 > 0 else 0.0])]
    G, b = np.array([[g11, g12], [g12, g22]]), np.array([b1, b2])
    return min(((float(c @ G @ c - 2 * c @ b), c) for c in cands), key=lambda t: t[0])


def _same_action_pairs(A: np.ndarray, g: np.ndarray, strata=None):
    """Pairs of rows recorded at the same action (to 1e-6) in different grasp sessions, and within
    the same stratum when ``strata`` is given: one ``(i, j)`` pair of index arrays per such action."""
    key = np.round(A * 1e6).astype(np.int64)
    if strata is not None:
        _, st = np.unique(np.asarray(strata).reshape(-1), return_inverse=True)
        key = np.column_stack([key, st.reshape(-1)])
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    order = np.argsort(inv, kind="stable")
    gs = inv[order]
    starts = np.flatnonzero(np.r_[True, gs[1:] != gs[:-1]])
    for s0, e0 in zip(starts, np.r_[starts[1:], gs.size], strict=True):
        rows = order[s0:e0]
        if rows.size < 2:
            continue
        i, j = np.triu_indices(rows.size, 1)
        ok = g[rows[i]] != g[rows[j]]
        if ok.any():
            yield rows[i[ok]], rows[j[ok]]


def estimate_discrepancy(residuals, actions, groups, box_lower, box_upper, lengthscale,
                         nodes: tuple[int, int] = (13, 13), smooth_cells: float = 0.7, min_groups: int = 20,
                         strata=None, seed: int = 0, max_pairs: int = 200_000):
    r"""The model's error at a liquid it was not trained on, as a persistent, action-dependent offset.

    ``residuals`` are leave-one-liquid-out residuals: a liquid's recordings against the model
    conditioned on the *other* liquids only (same hyperparameters and pseudo-inputs). Two recordings
    of the same action from *different* grasp sessions share no grasp offset, so the mean of their
    residual products is the part that persists for that liquid at that action whatever the grasp:
    the model's interpolation error between its training liquids, including what their different
    densities (fill heights) do to the slosh mode. It is large near the drive harmonics' resonance
    and small elsewhere, so its variance is a field :math:`v(x)` over the action box (per node of a
    grid, smoothed, clipped at 0); its shape across outputs :math:`\Sigma_d` (mean diagonal 1) is the
    mean of the same products as matrices.

    Its correlation over the action is a mixture
    :math:`\rho(x, x') = (1 - w)\,\mathrm{SE}_\ell + w\,\mathrm{SE}_{\ell_L}`: a part that varies
    like the model does (``lengthscale``: the GP's action lengthscales) and a long-range part, the
    liquid being "off" in the same direction over much of the box (for the viscosity model,
    leave-one-liquid-out pair products keep ~⅓ of their lag-0 value at 0.2–0.4 Hz apart). ``w`` and
    :math:`\ell_L` are fitted by non-negative least squares to
    :math:`\overline{r_i r_j} \approx \sqrt{v(x_i) v(x_j)}\,\rho(x_i, x_j)` over up to
    ``max_pairs`` random pairs of recordings per stratum from different sessions (``seed``), with
    :math:`\ell_L` on a grid up to 2.5× the box.

    ``strata`` (optional, one label per row, e.g. the left-out liquid): pairs are formed only
    within a stratum, so residuals of different liquids at the same action are never multiplied;
    the field and Σ_d then pool every stratum's pairs.

    Returns:
        ``(Σ_d, lengthscale, ScaleField, info)``, or None without ``min_groups`` repeated actions;
        ``info["long_share"]`` and ``info["long_lengthscale"]`` are the mixture's ``w`` and
        :math:`\ell_L`.
    """
    from scipy.ndimage import gaussian_filter

    R = np.asarray(residuals, float)
    A = np.asarray(actions, float).reshape(-1, 2)
    g = np.asarray(groups).reshape(-1)
    nf, na = nodes
    fn = np.linspace(box_lower[0], box_upper[0], nf)
    an = np.linspace(box_lower[1], box_upper[1], na)
    acc = np.zeros((nf, na))
    cnt = np.zeros((nf, na))
    M = np.zeros((R.shape[1], R.shape[1]))
    n_pairs = 0
    n_groups = 0
    for i, j in _same_action_pairs(A, g, strata):
        ri, rj = R[i], R[j]
        f, a = A[i[0]]
        u, v = _nearest_node(f, fn), _nearest_node(a, an)
        acc[u, v] += (ri * rj).mean(1).sum()
        cnt[u, v] += i.size
        M += ri.T @ rj
        n_pairs += int(i.size)
        n_groups += 1
    if n_groups < min_groups:
        return None
    filled = cnt > 0
    var = np.full((nf, na), np.nan)
    var[filled] = acc[filled] / cnt[filled]
    var = np.maximum(gaussian_filter(_fill_from_nearest(var, filled), smooth_cells, mode="nearest"), 0.0)
    Sd = _psd_clip(M / n_pairs)
    Sd = Sd / max(float(np.mean(np.diag(Sd))), 1e-300)
    field = ScaleField(torch.tensor(fn, dtype=F64), torch.tensor(an, dtype=F64), torch.tensor(var, dtype=F64))
    # the correlation over the action: random pairs of recordings (different sessions, same stratum)
    rng = np.random.default_rng(seed)
    st_all = np.zeros(R.shape[0], np.int64) if strata is None else np.unique(
        np.asarray(strata).reshape(-1), return_inverse=True)[1].reshape(-1)
    vx = field.at(torch.tensor(A, dtype=F64)).clamp_min(0).numpy()
    prods, dists, scales = [], [], []
    for sv in np.unique(st_all):
        rows = np.flatnonzero(st_all == sv)
        if rows.size < 2:
            continue
        i = rng.integers(0, rows.size, 2 * max_pairs)
        j = rng.integers(0, rows.size, 2 * max_pairs)
        ok = (i != j) & (g[rows[i]] != g[rows[j]])
        i, j = rows[i[ok][:max_pairs]], rows[j[ok][:max_pairs]]
        prods.append((R[i] * R[j]).mean(1))
        dists.append(np.abs(A[i] - A[j]))
        scales.append(np.sqrt(vx[i] * vx[j]))
    prod, dist, scl = np.concatenate(prods), np.concatenate(dists), np.concatenate(scales)
    k1 = scl * np.exp(-0.5 * ((dist / np.asarray(lengthscale, dtype=float)) ** 2).sum(1))
    span = np.asarray(box_upper, float) - np.asarray(box_lower, float)
    best = None
    d2f, d2a = dist[:, 0] ** 2, dist[:, 1] ** 2
    g11, b1 = float(k1 @ k1), float(k1 @ prod)
    for lf in np.geomspace(span[0] / 40, 2.5 * span[0], 25):
        for la in np.geomspace(span[1] / 50, 8.0 * span[1], 25):
            k2 = scl * np.exp(-0.5 * (d2f / lf**2 + d2a / la**2))
            sse, coef = _nnls2(g11, float(k1 @ k2), float(k2 @ k2), b1, float(k2 @ prod))
            if best is None or sse < best[0]:
                best = (sse, coef, float(lf), float(la))
    _, coef, lf, la = best
    share = float(coef[1] / coef.sum()) if coef.sum() > 0 else 0.0
    info = {"pairs": n_pairs, "actions": n_groups, "var_mean": float(var.mean()), "var_max": float(var.max()),
            "lengthscale": [float(v) for v in lengthscale], "long_share": share,
            "long_lengthscale": [lf, la], "correlation_pairs": int(prod.size),
            "lag0_scale": float(coef.sum())}
    return torch.tensor(Sd, dtype=F64), (float(lengthscale[0]), float(lengthscale[1])), field, info


def estimate_discrepancy_theta_scale(residuals, theta_grad, actions, groups, strata, noise_cov, latent_var,
                                     disc_cov, field: ScaleField) -> tuple[float, dict]:
    r"""The discrepancy's scale along the direction the estimator reads θ from (method of moments).

    :func:`estimate_discrepancy` sizes the discrepancy from residual products averaged over all E
    outputs, and shapes it across outputs by their mean outer product :math:`\Sigma_d`. The
    estimator reads θ from one direction per action, that of :math:`d = \partial\mu/\partial\theta`
    weighted by the observation covariance :math:`S`: :math:`\hat g = S^{-1} d / \sqrt{d^\top
    S^{-1} d}`, whose residual :math:`z = \hat g^\top r` carries all the information about θ that
    one recording has. If the model's error at an unseen liquid lies along that direction more than
    the pooled :math:`\Sigma_d` says, the runs' intervals are too narrow however well the other
    directions fit. So the scale :math:`\kappa` of the discrepancy field is set by matching the
    products of :math:`z` over pairs of recordings of the same action from different sessions of
    the same left-out liquid (what persists for that liquid, as in :func:`estimate_discrepancy`)
    to what the discrepancy implies for them:

    .. math::
        \kappa = \frac{\sum_{ij} z_i z_j}{\sum_{ij} v(x_i)\, \hat g_i^\top \Sigma_d \hat g_j}.

    :math:`S` is the observation covariance with the unscaled field: one moment step, not iterated
    (the rescaled field changes S, and so ĝ, a little).

    Args:
        residuals: ``(N, E)`` leave-one-liquid-out residuals (the left-out liquid against the
            model conditioned on the others). theta_grad: ``(N, E)`` that fold model's
            :math:`\partial\mu/\partial\theta` at each row. actions: ``(N, 2)``. groups: ``(N,)``
            grasp sessions. strata: ``(N,)`` the left-out liquid of each row.
        noise_cov: ``(E, E)`` the observation noise (white and grasp parts). latent_var: ``(N,)``
            the fold model's latent variance at each row (added to the diagonal).
        disc_cov, field: the discrepancy's :math:`\Sigma_d` and variance field :math:`v(x)`.

    Returns:
        ``(kappa, info)``: ``info`` has the pair count, the summed measured and implied products,
        and the same per stratum.
    """
    R = np.asarray(residuals, float)
    D = np.asarray(theta_grad, float)
    A = np.asarray(actions, float).reshape(-1, 2)
    g = np.asarray(groups).reshape(-1)
    st = np.asarray(strata).reshape(-1)
    N, E = R.shape
    if D.shape != (N, E) or A.shape[0] != N or g.shape[0] != N or st.shape[0] != N:
        raise ShapeError(f"residuals {R.shape}, theta_grad {D.shape}, actions {A.shape}, groups {g.shape} and "
                         f"strata {st.shape} must have the same rows (and residuals and theta_grad E columns)")
    Sd = np.asarray(disc_cov, float)
    v = field.at(torch.as_tensor(A, dtype=F64)).clamp_min(0).numpy()
    S = np.asarray(noise_cov, float)[None] + v[:, None, None] * Sd[None]
    S[:, np.arange(E), np.arange(E)] += np.asarray(latent_var, float).reshape(N, 1)
    q = np.linalg.solve(S, D[..., None])[..., 0]  # S^{-1} d
    info_theta = np.einsum("ne,ne->n", q, D)
    ghat = q / np.sqrt(np.maximum(info_theta, 1e-300))[:, None]
    z = np.einsum("ne,ne->n", ghat, R)
    _, lab = np.unique(st, return_inverse=True)
    lab = lab.reshape(-1)
    meas, impl = np.zeros(lab.max() + 1), np.zeros(lab.max() + 1)
    npairs = 0
    for i, j in _same_action_pairs(A, g, st):
        k = lab[i[0]]
        meas[k] += float(z[i] @ z[j])
        impl[k] += float(v[i] @ np.einsum("ne,ef,nf->n", ghat[i], Sd, ghat[j]))
        npairs += int(i.size)
    if npairs == 0 or impl.sum() <= 0:
        raise InsufficientDataError("no pairs of recordings of the same action from different sessions of a "
                                    "left-out liquid where the discrepancy is non-zero: its scale along θ "
                                    "cannot be measured")
    kappa = max(float(meas.sum() / impl.sum()), 0.0)
    info = {"kappa": kappa, "pairs": npairs, "measured": float(meas.sum()), "implied": float(impl.sum()),
            "per_stratum_measured": meas.tolist(), "per_stratum_implied": impl.tolist()}
    return kappa, info


def estimate_theta_jitter(gp, bias: GraspBias, theta, actions, Y, groups=None, max_var: float = 1.0,
                          discrepancy: bool = True) -> tuple[float, dict]:
    r"""The variance :math:`\sigma_\varepsilon^2` of a per-recording perturbation of θ, by maximum likelihood on held-out rows.

    The sensor model with it is :math:`y' = f(\theta + \varepsilon, x) + s(x) + w`,
    :math:`\varepsilon \sim \mathcal N(0, \sigma_\varepsilon^2)` independent per recording: a
    recording's *effective* viscosity scatters around its label (the grasp's contact and the
    liquid's state change the damping the pads feel), as in a GP with input noise (McHutchon &
    Rasmussen 2011, "NIGP"), here on the one input the estimator is after. The filter's moments
    stay exact: f is evaluated at the uncertain input :math:`u = \theta + \varepsilon`, whose
    belief has variance :math:`\Sigma_{\theta\theta} + \sigma_\varepsilon^2`, and
    :math:`\mathrm{Cov}[\text{state}, f] = \mathrm{Cov}[\text{state}, \theta]\,\mathrm{Var}[u]^{-1}\,\mathrm{Cov}[u, f]`.

    Each row ``k`` (known θ_k and action x_k, whitened features y_k) has, under the model, the
    marginal :math:`\mathcal N(E[f(\theta_k + \varepsilon, x_k)],\ \mathrm{Cov}[f] + \Sigma_w +
    \Sigma_b + v_d(x_k)\Sigma_d)` (the GP's exact uncertain-input moments, the white noise, the
    grasp offset and, with ``discrepancy``, the discrepancy offset at that action, as the filter
    sees a first step);
    :math:`\sigma_\varepsilon^2` maximizes the sum of these log-densities over the rows, on
    ``[0, max_var]``. Rows of one grasp session share offsets, so this is a composite likelihood:
    its standard error is the sandwich form with the sessions (``groups``) as clusters.

    The rows must be held out from the GP's fit (the model selection's validation sessions):
    in-sample residuals are shrunk toward the GP's mean. When they are fresh sessions of the
    *training* liquids, pass ``discrepancy=False``: the discrepancy offset is the model's error at
    a liquid it was not trained on (:func:`estimate_discrepancy`), which these rows do not have;
    counting it would explain part of their variance twice. On the shipped model's 39 held-out
    sessions: 0.30 ± 0.07 without it (a log-likelihood gain of 96 nats over 0), 0 with it (after
    :func:`estimate_discrepancy_theta_scale`).

    Returns:
        ``(σ², info)``: info holds ``theta_jitter``, ``se`` (sandwich), ``loglik_gain`` (at σ²
        against 0), ``rows`` and ``clusters``.
    """
    from scipy.optimize import minimize_scalar

    th = np.asarray(theta, float).reshape(-1)
    A = np.asarray(actions, float).reshape(-1, 2)
    Yn = np.asarray(Y, float)
    if not (th.shape[0] == A.shape[0] == Yn.shape[0]) or th.shape[0] < 2:
        raise ShapeError(f"theta {th.shape}, actions {A.shape} and Y {Yn.shape} need equal rows (≥ 2)")
    if not (np.isfinite(th).all() and np.isfinite(A).all() and np.isfinite(Yn).all()):
        raise NonFiniteError("theta, actions and Y hold NaN/inf values; finite values are required")
    if Yn.ndim != 2 or Yn.shape[1] != gp.output_dim:
        raise ShapeError(f"Y must be (N, {gp.output_dim}); got {Yn.shape}")
    if not (math.isfinite(max_var) and max_var > 0):
        raise ConfigError(f"max_var must be finite and > 0; got {max_var}")
    plan = scalar_moments_plan(gp, 0)
    E = plan.E
    base = (bias.white_cov - plan.nv * torch.eye(E, dtype=F64)).numpy()
    At = torch.from_numpy(A)
    comps = bias.components if discrepancy else bias.components[:1]  # [grasp, discrepancy]
    offs = sum(comp.var_at(At).numpy()[:, None, None] * comp.cov.numpy()[None] for comp in comps)
    fixed = base[None] + offs  # (N, E, E): everything but f's moments
    resid0 = Yn - plan.mean_const_np

    def row_nll(s2: float) -> np.ndarray:
        out = np.empty(th.shape[0])
        for k in range(th.shape[0]):
            mt, Sf, _ = scalar_moments_np(plan, float(th[k]), max(s2, 1e-12), A[k])
            L = np.linalg.cholesky(Sf + fixed[k])
            z = np.linalg.solve(L, resid0[k] - mt)
            out[k] = 0.5 * (z @ z) + np.log(np.diag(L)).sum() + 0.5 * E * math.log(2 * math.pi)
        return out

    res = minimize_scalar(lambda v: float(row_nll(v).sum()), bounds=(0.0, max_var), method="bounded",
                          options={"xatol": 1e-5})
    s2 = float(res.x)
    nll0 = float(row_nll(0.0).sum())
    if nll0 <= float(res.fun):
        s2 = 0.0
    # sandwich standard error: H = d²NLL/dσ², J = Σ_clusters (dNLL_g/dσ²)², var = J / H²
    h = max(1e-3, 0.05 * s2)
    lo = max(s2 - h, 0.0)
    hi = lo + 2 * h
    mid = 0.5 * (lo + hi)
    n_lo, n_mid, n_hi = row_nll(lo), row_nll(mid), row_nll(hi)
    H = float((n_hi.sum() - 2 * n_mid.sum() + n_lo.sum()) / h**2)
    score = (n_hi - n_lo) / (2 * h)
    g = np.arange(th.shape[0]) if groups is None else np.unique(np.asarray(groups).reshape(-1), return_inverse=True)[1]
    J = float((np.bincount(g.reshape(-1), weights=score) ** 2).sum())
    se = math.sqrt(J) / H if H > 0 else float("inf")
    info = {"theta_jitter": s2, "se": se, "loglik_gain": nll0 - float(row_nll(s2).sum()) if s2 > 0 else 0.0,
            "rows": int(th.shape[0]), "clusters": int(g.max() + 1)}
    return s2, info


# ------------------------------------------------------------------------------------------------
# the run's belief over [θ, offset sums at x_1, ..., x_K] and its updates
# ------------------------------------------------------------------------------------------------
OFFSET_NUGGET = 1e-6  # the offset sum's nugget, relative to its mean variance at the action
NUGGET_FLOOR = 1e-15  # ... plus this (absolute), so that K_ss stays definite where every v_c(x) is 0


def offset_nugget(mean_var: float) -> float:
    """The nugget's variance at an action whose offsets have mean variance ``mean_var``."""
    return OFFSET_NUGGET * mean_var + NUGGET_FLOOR


def _np_vector(v, size: int, name: str) -> np.ndarray:
    """``v`` (tensor or array-like) as a float64 numpy vector of ``size`` values (a view when it can be)."""
    a = v.detach().numpy() if isinstance(v, torch.Tensor) else np.asarray(v)
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    if a.shape[0] != size:
        raise ShapeError(f"{name} must have {size} values; got {a.shape[0]}")
    return a


REUSE_RHO = 0.999  # an action this correlated with a visited one reuses that action's offsets


def _chol_lower(A: np.ndarray, name: str) -> np.ndarray:
    """Lower Cholesky factor of a small symmetric positive definite matrix, through LAPACK directly
    (``numpy.linalg.cholesky`` costs ~4 µs of call overhead on an 11×11 matrix, ``dpotrf`` ~1 µs);
    the library's jittered factorization when rounding made it indefinite."""
    c, info = _lapack.dpotrf(A, lower=1, clean=1)
    if info == 0:
        return c
    return cholesky(torch.from_numpy(np.ascontiguousarray(A)), name=name, warn=False).numpy()


def _tri_inv_lower(L: np.ndarray) -> np.ndarray:
    """Inverse of a lower-triangular factor with a positive diagonal (LAPACK ``dtrtri``: ~1 µs
    against ~7 µs for ``numpy.linalg.inv`` at 11×11)."""
    Li, info = _lapack.dtrtri(L, lower=1)
    if info != 0:  # a zero pivot: impossible for a Cholesky factor, which has a positive diagonal
        raise NotPSDError(f"triangular factor is singular at pivot {info}")
    return Li


class _Prepared(NamedTuple):
    """:meth:`RunBelief.prepare`'s work for one action and state (what :meth:`RunBelief.update` needs)."""

    x: np.ndarray
    state: Gaussian  # the state it was prepared from (identity)
    mean: np.ndarray  # the state's mean with the new offset block
    actions: np.ndarray
    y_mean: np.ndarray
    Li: np.ndarray  # inverse Cholesky factor of the innovation covariance
    W: np.ndarray  # Li C^T
    logdet: float
    buffer: torch.Tensor  # the spare buffer holding the downdated covariance
    cov: torch.Tensor  # its corner
    staged: tuple | None  # _stage_chol's views, None when a visited block is reused


class RunBelief:
    r"""The belief of one estimation run over θ and, when the model has a noise model, the offsets.

    The state is :math:`[\theta, s(x_1), \dots, s(x_K)]`, one block of E values per distinct
    action visited (an action with correlation ≥ :data:`REUSE_RHO` to a visited one reuses its
    block), where :math:`s(x) = \sum_c b_c(x)` is the sum of the persistent offsets (the grasp's,
    and the model's discrepancy when the model has one) at that action: the observation sees only
    the sum. Under the prior each component is a Gaussian process over the action with covariance
    :math:`k_c(x, x')\,\Sigma_c` (:math:`k_c = \sqrt{v_c(x) v_c(x')}\,\rho_c(x, x')`), independent
    of the others and of θ, so :math:`s` is a multi-output Gaussian process with covariance
    :math:`K(x, x') = \sum_c k_c(x, x')\Sigma_c`. The data depend on the offsets only through the
    stored sums, so a new action's sum given them is the prior regression
    :math:`s(x) = G^\top s_{1:K} + e`, :math:`G = K_{ss}^{-1} K_{s x}`,
    :math:`e \sim \mathcal N(0, K(x, x) - K_{xs} K_{ss}^{-1} K_{sx})` independent of everything
    stored: appending it keeps every moment exact. Holding the sum, not each component, halves the
    state against one block per component (≤ 221 instead of ≤ 441 values for 20 steps of the
    viscosity model), which is what the update's cost scales with (its downdate is quadratic in it).
    The inverse :math:`L^{-1}` of :math:`K_{ss}`'s Cholesky factor over the stored actions grows
    by a block row per new action (L itself is never needed). The sum carries a nugget, an independent offset per distinct action of variance
    :func:`offset_nugget` (1e-6 of the offsets' mean variance there): it is part of the model, so
    the moments stay exact, and it bounds the condition number of :math:`K_{ss}` when the optimizer
    returns to near a visited action (without it, :math:`K_{ss}` reached a condition number of
    1e11 in 16 steps of a run). With the model's θ jitter :math:`\sigma_\varepsilon^2`
    (:func:`estimate_theta_jitter`) the GP is evaluated at :math:`u = \theta + \varepsilon`, a fresh
    ε per recording, independent of the state.

    Args:
        gp: the sensor model (its meta says whether to whiten and which noise model to use).
        prior: ``(mean, variance)`` of θ.
    """

    def __init__(self, gp, prior: tuple[float, float]):
        from .viscosity import _check_prior, _require_gp, model_box, observation_model

        _require_gp(gp)
        pm, pv = _check_prior(prior)  # before any state exists
        self.gp = gp
        self.bias = grasp_bias_of(gp)
        self.E = gp.output_dim
        self.box = model_box(gp)
        # the box as floats (the update's check costs ~0.2 µs); values within ActionBox.validate's
        # edge tolerance of an edge are clamped onto it, as validate does
        self._box_f = tuple((float(a), float(b)) for a, b in zip(self.box.lower, self.box.upper, strict=True))
        self.model = observation_model(gp)  # θ static, y = f(θ, x) + ε: paper Eqs. 6–7
        self.state = Gaussian(torch.tensor([pm], dtype=F64), torch.tensor([[pv]], dtype=F64))
        self.actions = torch.zeros(0, 2, dtype=F64)  # visited actions, one block each
        self._prepared: _Prepared | None = None  # RunBelief.prepare's work, for one action and state
        self.used_prepared = False  # whether the last update used it
        if self.bias is not None:
            self._adjust = self.bias.white_cov - gp.params.noise_var * torch.eye(self.E, dtype=F64)
            self.comps = self.bias.components
            self.C = len(self.comps)
            self._cov_np = [comp.cov.numpy() for comp in self.comps]
            self._adjust_np = self._adjust.numpy()
            self._mplan = scalar_moments_plan(gp, 0)
            self._jit = float(self.bias.theta_jitter)
            # every component's correlation as one mixture of SE terms: rho (K, C) = exp(-½ d² ⋅ ils2) @ mix
            ils2, mix = [], []
            for c, comp in enumerate(self.comps):
                for w, ls in ((1.0 - comp.long_share, comp.lengthscale), (comp.long_share, comp.long_lengthscale)):
                    if w > 0:
                        ils2.append(1.0 / np.asarray(ls, dtype=float) ** 2)
                        mix.append(np.eye(self.C)[c] * w)
            self._ils2 = np.array(ils2).T  # (2, Q)
            self._mix = np.array(mix)  # (Q, C)
            self._sig_flat = np.stack(self._cov_np).reshape(self.C, -1)  # (C, E E): the Σ_c, flattened
            self._sv = np.zeros((0, self.C))  # sqrt v_c at the stored actions
            self._nug = np.zeros(0)  # the nugget's variance at the stored actions
            # the inverse of K_ss's lower Cholesky factor L, grown a block row per new action
            # (a view of a capacity buffer: no copy per action)
            self._linv = np.zeros((0, 0))

    @property
    def theta(self) -> Gaussian:
        """The marginal belief over θ (what the strategies and the user see): a copy, which later
        updates leave as it is (the state's covariance is overwritten in place, see :meth:`_buffer`)."""
        return Gaussian(self.state.mean[:1].clone(), self.state.cov[:1, :1].clone())

    def _action(self, x) -> np.ndarray:
        """``x`` as a numpy 2-vector, finite and inside the model's box (else ShapeError,
        NonFiniteError or OutOfDomainError); nothing is changed."""
        xn = _np_vector(x, 2, "action")
        (f0, f1), (a0, a1) = self._box_f
        f, a = float(xn[0]), float(xn[1])
        if not (f0 <= f <= f1 and a0 <= a <= a1):  # False for NaN too
            # raises, saying what is wrong, or clamps a value on an edge to within the tolerance
            xn = self.box.validate(torch.from_numpy(xn.copy())).numpy()
        return xn

    def _observation(self, y) -> np.ndarray:
        yn = _np_vector(y, self.E, "observation")
        if not np.isfinite(yn).all():
            raise NonFiniteError(f"observation holds NaN/inf values; {self.E} finite model-space values are required")
        return yn

    @property
    def num_blocks(self) -> int:
        return self.actions.shape[0]

    def block_index(self, k: int) -> slice:
        """State indices of the offset sum at the ``k``-th stored action."""
        return slice(1 + k * self.E, 1 + (k + 1) * self.E)

    def prior_kernel(self, c: int) -> np.ndarray:
        """``(K, K)`` component ``c``'s scalar prior kernel :math:`k_c` over the stored actions."""
        X = self.actions.numpy()
        sv = self._sv[:, c]
        return self.comps[c].corr_np(X[:, None, :], X[None, :, :]) * np.outer(sv, sv)

    def prior_offset_cov(self) -> np.ndarray:
        r"""``K_ss`` ``(K E, K E)``: the prior covariance of the stored offset sums (with the nugget)."""
        K, E = self.num_blocks, self.E
        out = np.zeros((K * E, K * E))
        for c in range(self.C):
            out += np.kron(self.prior_kernel(c), self._cov_np[c])
        out[np.diag_indices(K * E)] += np.repeat(self._nug, E)
        return out

    def _buffer(self, size: int) -> torch.Tensor:
        """The capacity buffer whose top-left ``n × n`` corner is the state's covariance (≥ ``size`` square).

        Updates happen in place there: a new offset block is written into the spare rows and
        columns beside the current state, and the downdate ``P - W^T W`` is one in-place BLAS call,
        so an update neither copies nor allocates an n×n array (at n ≈ 200–400 that traffic cost
        more than the arithmetic). Hence, as FilterPy's filters overwrite ``P``, a :attr:`state`
        taken before an update is overwritten by it: copy it to keep it.
        """
        B = self.__dict__.get("_buf")
        cov = self.state.cov
        n = cov.shape[0]
        inside = (B is not None and cov.data_ptr() == B.data_ptr() and cov.stride() == (B.shape[1], 1))
        if inside and B.shape[0] >= size:
            return B
        cap = max(size, 64, 2 * B.shape[0] if inside else 0)
        B2 = torch.empty(cap, cap, dtype=F64)
        B2[:n, :n] = cov
        self._buf = B2
        return B2

    def _extend(self, x: np.ndarray, in_place: bool = False):
        """``(mean, cov, actions, k, grow)``: the state with the offset block of ``x`` (appended if new), numpy.

        ``grow`` is None when a visited block is reused, else ``(G, chol F, sqrt v(x), nugget)``,
        what the new block row of :math:`L^{-1}` is made of (:meth:`_commit_chol`). With
        ``in_place`` the covariance is the capacity buffer's corner (see :meth:`_buffer`; the current state's values are untouched);
        otherwise a new array, or the current one when a visited block is reused.
        """
        K, E = self.num_blocks, self.E
        m = self.state.mean.numpy()
        n = m.shape[0]
        if in_place:
            Bn = self._buffer(n + E).numpy()
            P = Bn[:n, :n]
        else:
            P = self.state.cov.numpy()
        X = self.actions.numpy()
        vx = np.array([1.0 if comp.scale is None else max(comp.scale.at_float(float(x[0]), float(x[1])), 0.0)
                       for comp in self.comps])
        Kxx = (vx @ self._sig_flat).reshape(E, E)
        nug = offset_nugget(float(Kxx.trace()) / E)
        Kxx[np.diag_indices(E)] += nug  # the nugget: its own, white across actions
        if K:
            dx = X - x
            rho = np.exp(-0.5 * ((dx * dx) @ self._ils2)) @ self._mix  # (K, C)
            k = int(np.argmax(rho[:, 0]))
            if float(rho[k].min()) >= REUSE_RHO:
                return m, (P if in_place else P.copy()), X, k, None
            # K_sx = sum_c k_c(X, x) Σ_c  (K E, E),  k_c(X, x) = rho_c sqrt(v_c(X) v_c(x))
            Ksx = ((rho * self._sv * np.sqrt(vx)) @ self._sig_flat).reshape(K * E, E)
            # the three (K E)-sized products through torch (zero-copy views, strided corners
            # included): its thread setting is the one the CLI pins; numpy's BLAS would spread these
            # small products over threads, whose hand-off costs more than the product. L^{-1} is kept
            # beside L so that W is a product, not a triangular solve: in the loop, after a
            # recording, the solve's first call cost 0.14 ms against 0.03 ms for the product
            t = torch.from_numpy
            Li = t(self._linv)
            W = Li @ t(Ksx)  # L^{-1} K_sx
            G = (Li.T @ W).numpy()  # (K E, E): s_new = G^T s + e
            W = W.numpy()
            F = Kxx - W.T @ W  # the new action's part not explained by the stored sums
            F = 0.5 * (F + F.T)
            m_new = G.T @ m[1:]
            C_new = (t(P[:, 1:]) @ t(G)).numpy()  # (n, E) Cov[state, s_new]
            V_new = G.T @ C_new[1:] + F
        else:
            W = G = np.zeros((0, E))
            F = Kxx
            m_new = np.zeros(E)
            C_new = np.zeros((n, E))
            V_new = Kxx.copy()
        LF = _chol_lower(F, "offset conditional covariance")  # F ≥ nugget in exact arithmetic
        grow = (G, LF, np.sqrt(vx), nug)
        if in_place:
            P2 = Bn[:n + E, :n + E]
        else:
            P2 = np.empty((n + E, n + E))
            P2[:n, :n] = P
        P2[:n, n:] = C_new
        P2[n:, :n] = C_new.T
        P2[n:, n:] = 0.5 * (V_new + V_new.T)
        return np.concatenate([m, m_new]), P2, np.concatenate([X, x.reshape(1, 2)]), K, grow

    def _commit_chol(self, grow) -> None:
        """Append the new action's block row ``[-LF^{-1} W^T L^{-1}, LF^{-1}]`` to :math:`L^{-1}`,
        the inverse of ``K_ss``'s Cholesky factor L, whose new block row is ``[W^T, LF]``
        (``W = L^{-1} K_sx``, ``LF = chol F``; ``W^T L^{-1} = G^T``).

        This is block forward substitution, with rounding error of order cond(L) times the unit
        roundoff: measured max |L^{-1} L - I| ≤ 3e-10 at cond(K_ss) = 2e8 (40 actions 0.003 Hz
        apart; the nugget bounds the condition number), and a solve through it agrees with a
        triangular solve to 2e-13 relative. A test checks both on 30 near-repeated actions.
        """
        self._linv, self._sv, self._nug = self._stage_chol(grow)

    def _stage_chol(self, grow):
        """:meth:`_commit_chol`'s writes, into the capacity buffers' rows beyond the stored actions
        (nothing the current state reads): returns the views ``(L^{-1}, sqrt v, nugget)`` to commit."""
        G, LF, sv, nug = grow
        m, E = G.shape[0], LF.shape[0]
        # L^{-1} grows by the block row [-LF^{-1} W^T L^{-1}, LF^{-1}]
        Bi = self.__dict__.get("_Libuf")
        if Bi is None or Bi.shape[0] < m + E:  # grow the capacity (amortized: no copy per action)
            Bi2 = np.zeros((max(m + E, 64, 2 * (0 if Bi is None else Bi.shape[0])),) * 2)
            Bi2[:m, :m] = self._linv
            self._Libuf = Bi = Bi2
        LFi = _tri_inv_lower(LF)
        Bi[m:m + E, :m] = -LFi @ G.T  # W^T L^{-1} = G^T
        Bi[m:m + E, m:m + E] = LFi
        Bi[:m, m:m + E] = 0.0
        K = self._sv.shape[0]
        SB = self.__dict__.get("_svbuf")
        if SB is None or SB.shape[0] <= K:  # capacity buffers for sqrt v_c and the nugget (views)
            SB2 = np.zeros((max(16, 2 * K + 1), self.C))
            SB2[:K] = self._sv
            NB2 = np.zeros(SB2.shape[0])
            NB2[:K] = self._nug
            self._svbuf, self._nugbuf = SB2, NB2
            SB = SB2
        SB[K] = sv
        self._nugbuf[K] = nug
        return Bi[:m + E, :m + E], SB[:K + 1], self._nugbuf[:K + 1]

    def _predict(self, x: np.ndarray, in_place: bool = False):
        m, P, X, k, grow = self._extend(x, in_place)
        sel = self.block_index(k)
        # f's moments under the θ marginal (numpy throughout: no tensors on the update's hot path)
        # of its input u = θ + ε (ε the per-recording jitter, independent of the state): Var u = P_θθ + σ_ε²
        var_u = float(P[0, 0]) + self._jit
        f_mean, f_cov, f_cross = scalar_moments_np(self._mplan, float(m[0]), var_u, x)
        # (n, E) Cov[state, f] by Gaussian conditioning on u (Cov[state, u] = Cov[state, θ])
        C_sf = np.outer(P[:, 0], f_cross / var_u)
        PH = P[:, sel]  # (n, E) Cov[state, offset sum]
        Kbf = C_sf[sel]  # Cov[offset sum, f]
        S = f_cov + self._adjust_np + PH[sel] + Kbf + Kbf.T
        y_mean = self._mplan.mean_const_np + f_mean + m[sel]
        return m, P, X, y_mean, 0.5 * (S + S.T), C_sf + PH, grow

    def predict_observation(self, x: torch.Tensor):
        """Exact moments of the next model-space observation at action ``x`` (nothing is changed).

        Returns ``(state, actions, y_mean (E,), S (E, E), C (n, E) = Cov[state, y])``, ``state`` being
        the belief with the action's offset block in place.
        """
        m, P, X, y_mean, S, C, _ = self._predict(self._action(x))
        t = torch.from_numpy
        return Gaussian(t(m), t(P)), t(X), t(y_mean), t(S), t(C)

    def prepare(self, x) -> bool:
        """Do now the part of the next update at action ``x`` that does not depend on the observation.

        A Gaussian update's gain, covariance downdate and the offsets' new block depend on the
        action only, and a robot knows the action seconds before its recording arrives (3 s settling
        and 5 s recording in paper 000). After ``prepare(x)``, :meth:`update` with the same ``x``
        (equal values) and no other update in between only forms the innovation and moves the
        mean; the belief it gives is the one :meth:`update` alone gives (the same operations, to
        rounding: the covariance downdate runs on a copy in a second buffer). The state is
        untouched until then, and any other :meth:`update` discards the prepared work. A no-op for
        a model without a noise model. Returns whether work was prepared.
        """
        if self.bias is None:
            self._action(x)
            return False
        xn = self._action(x).copy()
        self._prepared = None
        m, P, X, y_mean, S, C, grow = self._predict(xn, in_place=True)
        Li, W, logdet = self._gain(S, C)
        n2 = m.shape[0]
        B = self._buf
        spare = self.__dict__.get("_spare")
        if spare is None or spare.shape != B.shape or spare.data_ptr() == self.state.cov.data_ptr():
            # (the last case: a state put back by the caller that lives in the spare buffer)
            spare = torch.empty_like(B)
        cov = spare[:n2, :n2]
        cov.copy_(B[:n2, :n2])  # the state's covariance with the new block, as _predict wrote it
        Wt = torch.from_numpy(W)
        cov.addmm_(Wt.T, Wt, alpha=-1.0)
        self._spare = spare
        self._prepared = _Prepared(xn, self.state, m, X, y_mean, Li, W, logdet, spare, cov,
                                   None if grow is None else self._stage_chol(grow))
        return True

    def _gain(self, S: np.ndarray, C: np.ndarray):
        """``(L^{-1}, W = L^{-1} C^T, log det S)`` with L the Cholesky factor of the innovation covariance."""
        L = _chol_lower(S, "innovation covariance")
        # L^{-1} once (E×E), then products: a triangular solve with n right-hand sides through
        # scipy costs more in call overhead and copies than the arithmetic at these sizes
        Li = _tri_inv_lower(L)
        return Li, Li @ C.T, 2.0 * float(np.log(np.diag(L)).sum())

    def _loglik(self, z: np.ndarray, logdet: float) -> float:
        return float(-0.5 * (z @ z) - 0.5 * logdet - 0.5 * self.E * math.log(2 * math.pi))

    def update(self, x: torch.Tensor, y_model: torch.Tensor) -> float:
        """Condition on the model-space observation ``y_model`` at action ``x``; returns log p(y).

        Uses the work of a :meth:`prepare` for the same action and state when there is one.
        """
        if self.bias is None:
            from .viscosity import update_belief

            self._action(x)  # checked before anything changes
            self._observation(y_model)
            x = torch.as_tensor(x, dtype=F64).detach().reshape(2)
            upd = update_belief(self.model, self.state, x, y_model)
            self.state = upd.filtered
            return float(upd.log_likelihood)
        xn = self._action(x)  # both checked before anything changes
        y = self._observation(y_model)
        # every update makes a new state object, so the identity check also says "no update since"
        prep, self._prepared = self._prepared, None
        self.used_prepared = prep is not None and prep.state is self.state and np.array_equal(prep.x, xn)
        if self.used_prepared:
            z = prep.Li @ (y - prep.y_mean)
            self._spare, self._buf = self._buf, prep.buffer  # the downdated covariance's buffer is the state's now
            self.state = Gaussian(torch.from_numpy(prep.mean + prep.W.T @ z), prep.cov)
            if prep.staged is not None:
                self._linv, self._sv, self._nug = prep.staged
            self.actions = torch.from_numpy(prep.actions)
            return self._loglik(z, prep.logdet)
        m, P, X, y_mean, S, C, grow = self._predict(xn, in_place=True)
        Li, W, logdet = self._gain(S, C)
        z = Li @ (y - y_mean)
        # P ← P - W^T W in place in the buffer (one BLAS call on the strided corner, no n×n
        # temporaries). The result is symmetric to rounding (bitwise with the BLAS here); the small
        # matrices drawn from the state are symmetrized where they are factorized.
        n2 = m.shape[0]
        cov = self._buf[:n2, :n2]
        Wt = torch.from_numpy(W)
        cov.addmm_(Wt.T, Wt, alpha=-1.0)
        self.state = Gaussian(torch.from_numpy(m + W.T @ z), cov)
        if grow is not None:
            self._commit_chol(grow)
        self.actions = torch.from_numpy(X)
        return self._loglik(z, logdet)

    def objective(self):
        """I(θ; y | x) for the next action, with each candidate's offsets given the history."""
        from ..active import InformationObjective

        if self.bias is None:
            return InformationObjective(self.gp, self.state.mean[:1], self.state.cov[:1, :1])
        return BiasedInformationObjective(self)


class BiasedInformationObjective:
    r"""I(θ; y' | x) under the offset state, as a function of the action only (batched, differentiable).

    A candidate's offset sum has, given the history,
    :math:`\mathrm{Cov}[\theta, s(x)] = \Sigma_{\theta s} K_{ss}^{-1} K_{sx}` and
    :math:`\mathrm{Cov}[s(x)] = K(x, x) + K_{xs} M K_{sx}`,
    :math:`M = K_{ss}^{-1}(\Sigma_{ss} - K_{ss})K_{ss}^{-1}`. With :math:`K_{sx} = \sum_c p_c(x)
    \otimes \Sigma_c` (:math:`p_c(x)` the K scalar kernel values of component c), both are
    contractions of the candidate's :math:`C K` scalars with matrices built once per step from
    :math:`M` and :math:`\Sigma_{\theta s} K_{ss}^{-1}`, so the optimizer's inner loop costs
    O((C K E)^2) per candidate whatever the state's size.
    """

    def __init__(self, run: RunBelief):
        st = run.state
        jit = run._jit
        # the GP's input is u = θ + ε: its moments under Var u = Σ_θθ + σ_ε²
        self.partial = run.gp.partial_moments(st.mean[:1].clone(), st.cov[:1, :1].clone() + jit, [0])
        self.var_t = st.cov[0, 0].clone()  # not a view: the filter's state buffer changes in place
        self.shrink = float(self.var_t / (self.var_t + jit))  # Cov[θ, f] = Σ_θθ / Var u · Cov[u, f]
        self.comps = run.comps
        self.E = E = run.E
        self.K = K = run.num_blocks
        self.adjust = run._adjust
        self.actions = run.actions
        eye = torch.eye(E, dtype=F64)
        cov_nug = [comp.cov + OFFSET_NUGGET * comp.cov.diagonal().mean() * eye for comp in self.comps]
        self.floor = NUGGET_FLOOR * eye
        C = run.C
        # the components as stacked tables, so that the number of calls of one evaluation does not
        # grow with the components but for one lookup per scale field (at the optimizer's 8 starts
        # the calls, not their arithmetic, are the time): the K(x, x) + nugget matrices (C, E E); the mixture
        # of SE terms of every correlation, rho_c = exp(-½ d² ⋅ ils2) @ mix (RunBelief's tables);
        # for its gradient (value_and_grad), mix_g[q, (dim, c)] = ils2[dim, q] mix[q, c]
        self._cn = torch.stack(cov_nug).reshape(C, E * E)
        self._ils2 = torch.from_numpy(run._ils2)  # (2, Q)
        self._mix = torch.from_numpy(run._mix)  # (Q, C)
        mix_g = (run._ils2[:, :, None] * run._mix[None]).transpose(1, 0, 2).reshape(-1, 2 * C)
        self._scaled = [c for c, comp in enumerate(self.comps) if comp.scale is not None]
        if K:
            self.sX = torch.from_numpy(run._sv.copy())  # (K, C) sqrt v_c(X)
            # all in torch, whose thread setting the CLI pins: numpy's threaded BLAS stalled now and
            # then on these 220×220 products (up to 30 ms against a 0.3 ms median)
            # from the filter's L^{-1} (K_ss = L L^T): K_ss^{-1} Σ_sθ = L^{-T} L^{-1} Σ_sθ and
            # M = L^{-T} (L^{-1} Σ_ss L^{-T} - I) L^{-1}, without rebuilding or refactoring K_ss
            cov = st.cov
            Li = torch.from_numpy(run._linv)
            u = Li.T @ (Li @ cov[1:, 0])  # K_ss^{-1} Σ_sθ
            W = Li @ cov[1:, 1:] @ Li.T
            W.diagonal().sub_(1.0)
            M = Li.T @ W @ Li
            M4 = 0.5 * (M + M.T)
            U = u.reshape(K, E)
            Sig = [comp.cov for comp in self.comps]
            self.C_tb = torch.cat([U @ Sig[c] for c in range(C)])  # (C K, E), rows (c, k)
            # the quadratic term a^T C a with a the candidate's C K scalars, as one GEMM on the
            # pairs a_(c,k) a_(d,l): C_pair[((c, k), (d, l)), (i, j)] = (Σ_c M[k, :, l, :] Σ_d)[i, j]
            # (on 647 candidates 1.3 ms against 6.6 ms for the two-stage contraction before).
            # It has the symmetry C_pair[(p, q), (i, j)] = C_pair[(q, p), (j, i)]; see set_pairs.
            Mb = M4.reshape(K, E, K, E).permute(0, 2, 1, 3)  # (K, K, E, E): the blocks M[k, :, l, :]
            Cp = torch.empty(C, K, C, K, E, E, dtype=F64)
            for c in range(C):
                left = Sig[c] @ Mb
                for d in range(C):
                    Cp[c, :, d] = left @ Sig[d]
            self.set_pairs(Cp.reshape(C * K * C * K, E * E))
        # numpy views of the above for value_and_grad
        self._np = (self._cn.numpy(), run._ils2, run._mix, mix_g, self.adjust.detach().numpy(), self.floor.numpy(),
                    float(self.var_t), self.actions.numpy(),
                    *((self.sX.numpy(), self.C_tb.numpy(), self._ut_full.numpy()) if K else (None, None, None)))

    def set_pairs(self, C_pair: torch.Tensor) -> None:
        """Set the pairs' table from ``C_pair`` ``((C K)², E²)`` (the constructor's; a test sets a
        perturbed one), which must have the symmetry ``C_pair[(p, q), (i, j)] = C_pair[(q, p), (j, i)]``.

        By it the quadratic term P = Σ_pq a_p a_q ``C_pair[(p, q)]`` is symmetric in (i, j), and
        its derivative is Z + Zᵀ with Z = Σ_pq da_p a_q ``C_pair[(p, q)]``. Both need only
        ``C_sym[(p, q), (i, j)] = C_pair[(p, q), (i, j)] + C_pair[(p, q), (j, i)]`` on i <= j:
        P = ½ (a ⊗ a) C_sym and Z + Zᵀ = (da ⊗ a) C_sym, each copied out to the full E×E. One
        table of E(E+1)/2 columns instead of E²: 0.55 of the products and of the memory (the
        scoring of ~700 candidates is arithmetic-bound, and the table grows as K²)."""
        E = self.E
        ut = torch.triu_indices(E, E)
        self.C_sym = (C_pair[:, ut[0] * E + ut[1]] + C_pair[:, ut[1] * E + ut[0]]).contiguous()  # ((C K)², E(E+1)/2)
        full = torch.zeros(E, E, dtype=torch.long)
        full[ut[0], ut[1]] = torch.arange(ut.shape[1])
        full[ut[1], ut[0]] = torch.arange(ut.shape[1])
        self._ut_full = full.reshape(-1)  # (E E): the column of each (i, j)

    def pairs_table(self) -> torch.Tensor:
        """The part of ``C_pair`` symmetric in (i, j), ``((C K)², E²)``: all that the objective
        depends on (None without visited actions)."""
        return 0.5 * self.C_sym[:, self._ut_full] if self.K else None

    @property
    def crease_nodes(self) -> tuple | None:
        """Per action dim, the nodes of the bilinear variance fields (their creases), for the
        action search's scoring grid (:func:`bayesense.active.scoring_grid_for`'s ``align``);
        None when no component has a field. All fields of a model share one node grid; if two
        differ in a dim, that dim gets None."""
        fields = [comp.scale for comp in self.comps if comp.scale is not None]
        if not fields:
            return None
        out = []
        for name in ("f_nodes", "a_nodes"):
            first = getattr(fields[0], name)
            same = all(getattr(fl, name).shape == first.shape and torch.equal(getattr(fl, name), first)
                       for fl in fields[1:])
            out.append(first if same else None)
        return tuple(out)

    @property
    def suggested_starts(self) -> torch.Tensor:
        """The visited actions, as extra starting candidates for the action search (see
        :func:`bayesense.active.optimize_action`'s ``candidates``)."""
        return self.actions

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return self._evaluate(x)

    def value_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        r""":meth:`__call__` and its gradient in ``x``, ``(...)`` and ``(..., 2)``, in closed form.

        What the optimizer's inner loop calls: the same arithmetic as :meth:`__call__`, carried with
        its derivatives along the two action dims (the GP moments by
        :meth:`~bayesense.models.moments.PartialMoments.jet_np`), then
        :math:`\partial r = (2 w^\top \partial C - w^\top \partial S\, w) / \Sigma_{\theta\theta}`,
        :math:`w = S^{-1} C`, and :math:`\partial I = \tfrac12 \partial r / (1 - r)`. In numpy, with
        the few products over the pseudo-inputs or the visited pairs and the Cholesky factor in
        torch: at the optimizer's 8 starts the ~300 calls, not their arithmetic, are the time, and
        a numpy call on these small arrays costs a third of a torch call (one evaluation at 8
        starts and 10 visited actions: 0.7 ms, against 1.2 ms for the same steps in torch in
        inference mode and 1.7 ms outside it). Checked
        against autograd through :meth:`__call__` in ``tests/test_viscosity_noise.py``.

        Raises:
            ShapeError: ``x`` not ``(..., 2)``. NonFiniteError: NaN/inf actions.
        """
        x = as_tensor(x, name="action")
        if x.shape[-1:] != (2,):
            raise ShapeError(f"actions must be (..., 2) [frequency, angle], got shape {tuple(x.shape)}")
        check_finite(x, "action")
        batch = x.shape[:-1]
        if x.numel() == 0:
            return torch.zeros(batch, dtype=F64), torch.zeros(*batch, 2, dtype=F64)
        value, grad = self._value_and_grad_np(x.detach().reshape(-1, 2).numpy())
        return torch.from_numpy(value).reshape(batch), torch.from_numpy(grad).reshape(*batch, 2)

    def _value_and_grad_np(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`value_and_grad` for ``x`` ``(B, 2)``, checked; the arithmetic of :meth:`_evaluate`."""
        cn, ils2, mix, mix_g, adjust, floor, vt, X, sX, C_tb, ut_full = self._np
        _, Sf, Cu, dmt, dS_f, dC_f = self.partial.jet_np(x)
        B, E, C = x.shape[0], self.E, len(self.comps)
        C_tf = Cu[:, 0, :] * self.shrink  # (B, E) Cov[θ, f]
        dC_tf = dC_f[:, :, 0, :] * self.shrink  # (B, 2, E)
        vx, dvx = np.ones((B, C)), np.zeros((B, 2, C))
        for c in self._scaled:  # v_c(x) clamped at 0, the gradient passing at 0 (torch's clamp_min)
            v, g = self.comps[c].scale.at_with_grad_np(x)
            vx[:, c] = np.maximum(v, 0.0)
            dvx[:, :, c] = g * (v >= 0)[:, None]
        P_bb = floor + (vx @ cn).reshape(B, E, E)
        dP_bb = (dvx @ cn).reshape(B, 2, E, E)
        if self.K:
            d = x[:, None, :] - X  # (B, K, 2)
            ew = np.exp(-0.5 * ((d * d) @ ils2))  # (B, K, Q)
            p = ew @ mix  # (B, K, C)
            sv = np.sqrt(vx)  # (B, C)
            dp = -(d[..., None] * (ew @ mix_g).reshape(B, -1, 2, C))  # (B, K, 2, C)
            pos = sv > 0
            dsv = np.where(pos[:, None, :], 0.5 * dvx / np.where(pos, sv, 1.0)[:, None, :], 0.0)  # (B, 2, C)
            a = (p * (sv[:, None, :] * sX)).transpose(0, 2, 1).reshape(B, -1)  # (B, C K), order (c, k)
            da = (dp * sv[:, None, None, :] + p[:, :, None, :] * dsv[:, None, :, :]) * sX[:, None, :]
            A = np.concatenate([a[:, None, :], da.transpose(0, 2, 3, 1).reshape(B, 2, -1)], 1)  # (B, 3, C K)
            P_tbs = A @ C_tb  # (B, 3, E)
            CK = a.shape[-1]
            # ½ (a ⊗ a) C_sym and (da ⊗ a) C_sym = d(a^T C a), see set_pairs
            Q = (torch.from_numpy((A[:, :, :, None] * a[:, None, None, :]).reshape(B * 3, CK * CK))
                 @ self.C_sym).numpy()[:, ut_full].reshape(B, 3, E, E)
            P_tb, dP_tb = P_tbs[:, 0], P_tbs[:, 1:]
            P_bb = P_bb + 0.5 * Q[:, 0]
            dP_bb = dP_bb + Q[:, 1:]
        else:
            P_tb, dP_tb = np.zeros((B, E)), np.zeros((B, 2, E))
        Kc = P_tb[:, :, None] * (C_tf / vt)[:, None, :]  # Cov[b, f] = Σ_bθ Σ_θθ⁻¹ C_θf
        S = Sf + adjust + P_bb + Kc + Kc.transpose(0, 2, 1)
        Cv = C_tf + P_tb  # (B, E)
        S = 0.5 * (S + S.transpose(0, 2, 1))
        try:
            np.linalg.cholesky(S)  # positive definite: w = S^-1 C by LU (with the check, 31 µs at 8 starts against 46 µs in torch)
            w = np.linalg.solve(S, Cv[:, :, None])[..., 0]  # (B, E)
        except np.linalg.LinAlgError:  # not numerically: the jittered factor of __call__
            L = cholesky(torch.from_numpy(S), name="S", warn=False)
            w = torch.cholesky_solve(torch.from_numpy(Cv[:, :, None]), L)[..., 0].numpy()
        r = (Cv * w).sum(-1) / vt
        rc = np.minimum(r, 1 - 1e-15)
        value = -0.5 * np.log1p(-rc)
        dK = dP_tb[..., None] * (C_tf / vt)[:, None, None, :] + P_tb[:, None, :, None] * (dC_tf / vt)[:, :, None, :]
        dS = dS_f + dP_bb + dK + dK.transpose(0, 1, 3, 2)  # (B, 2, E, E)
        dC = dC_tf + dP_tb  # (B, 2, E)
        wSw = ((dS @ w[:, None, :, None])[..., 0] * w[:, None, :]).sum(-1)  # (B, 2)
        dr = (2.0 * (dC * w[:, None, :]).sum(-1) - wSw) / vt
        return value, 0.5 * dr * ((r < 1 - 1e-15) / (1.0 - rc))[:, None]

    def _evaluate(self, x: torch.Tensor):
        """The MI at ``x`` ``(..., 2)``, differentiable (autograd) in ``x``."""
        m = self.partial(x)  # cov (..., E, E), cross_cov (..., 1, E) = Cov[u, f]
        C_tf = m.cross_cov[..., 0, :] * self.shrink  # (..., E) Cov[θ, f]
        batch, E, C = x.shape[:-1], self.E, len(self.comps)
        # v_c(x), each scale field looked up once (1 for a component without one), clamped at 0
        vx = torch.ones(*batch, C, dtype=F64)
        if self._scaled:
            vs = torch.stack([self.comps[c].scale.at(x).clamp_min(0) for c in self._scaled], -1)
            vx = vs if len(self._scaled) == C else vx.index_copy(-1, torch.tensor(self._scaled), vs)
        # K(x, x) + the new action's nugget, OFFSET_NUGGET tr K(x, x) / E + NUGGET_FLOOR, folded into
        # the components' matrices
        P_bb = self.floor + (vx @ self._cn).unflatten(-1, (E, E))
        if self.K:
            d = x.unsqueeze(-2) - self.actions  # (..., K, 2)
            ew = torch.exp(-0.5 * (d.pow(2) @ self._ils2))  # (..., K, Q) the SE terms
            p = ew @ self._mix  # (..., K, C) rho_c(x, X)
            a = (p * (vx.sqrt().unsqueeze(-2) * self.sX)).transpose(-1, -2).flatten(-2)  # (..., C K), order (c, k)
            # P_tb = a C_tb and the quadratic term a^T C a as one GEMM over the pairs (see set_pairs)
            P_tb = a @ self.C_tb  # (..., E)
            ut = 0.5 * ((a.unsqueeze(-1) * a.unsqueeze(-2)).flatten(-2) @ self.C_sym)  # (..., E(E+1)/2)
            P_bb = P_bb + ut.index_select(-1, self._ut_full).unflatten(-1, (E, E))
        else:
            P_tb = torch.zeros_like(C_tf)
        vt = self.var_t
        K = P_tb.unsqueeze(-1) * (C_tf / vt).unsqueeze(-2)  # Cov[b, f] = Σ_bθ Σ_θθ⁻¹ C_θf
        S = m.cov + self.adjust + P_bb + K + K.transpose(-1, -2)
        C = C_tf + P_tb  # (..., E)
        L = cholesky(0.5 * (S + S.transpose(-1, -2)), name="S", warn=False)
        z = torch.linalg.solve_triangular(L, C.unsqueeze(-1), upper=False)  # (..., E, 1)
        r = z[..., 0].pow(2).sum(-1) / vt
        return -0.5 * torch.log1p(-r.clamp_max(1 - 1e-15))


def whitening_of(gp) -> NoiseWhitening | None:
    tr = gp.meta.get("observation_transform") or {}
    if not isinstance(tr, dict):
        raise ModelFileError(f"the model's observation_transform must be a JSON object, got {type(tr).__name__}")
    w = tr.get("whitening")
    return None if w is None else NoiseWhitening.from_meta(w)


def grasp_bias_of(gp) -> GraspBias | None:
    d = gp.meta.get("grasp_bias")
    return None if d is None else GraspBias.from_meta(d, gp.output_dim)
