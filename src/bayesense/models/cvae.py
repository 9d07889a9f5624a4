r"""Conditional variational auto-encoder for a learned conditional density :math:`p(t \mid s)`.

Paper 001, section V (Eqs. 21–24): the soft robot's actuator model
:math:`p(x_{t+1} \mid x_t, u_t, u_{t-1})` and sensor model :math:`p(y_t \mid x_t, x_{t-1}, y_{t-1})`
are each a CVAE with a conditioning input ``s`` (dim ``S``) and a target ``t`` (dim ``T``):

.. math::

    q_\phi(z \mid s, t) = \mathcal N(z;\, \mu_\phi(s, t),\, \mathrm{diag}\,\sigma^2_\phi(s, t)), \qquad
    p_\theta(t \mid s, z) = \mathcal N(t;\, m_\theta(s, z),\, \mathrm{diag}\,v_\theta(s, z)), \qquad
    p(z) = \mathcal N(0, I),

    \log p(t \mid s) \ge \mathcal L = \mathbb E_{q_\phi}[\log p_\theta(t \mid s, z)]
        - \mathrm{KL}(q_\phi(z \mid s, t) \,\|\, p(z))                       \quad\text{(Eqs. 23–24)},

    p(t \mid s) \approx \int p_\theta(t \mid s, z)\, p(z)\, dz
        \approx \frac1K \sum_{k=1}^K p_\theta(t \mid s, z_k),\; z_k \sim p(z)  \quad\text{(Eq. 22)}.

At test time the encoder is dropped: :meth:`CVAE.sample` and :meth:`CVAE.log_likelihood` use the
prior. :meth:`CVAE.log_likelihood_iw` uses the encoder as an importance proposal, for evaluation.

Shapes: batch dimensions first, ``s`` is ``(..., S)``, ``t`` is ``(..., T)``, ``z`` is ``(..., L)``;
leading dimensions broadcast. Networks run in float32; inputs and targets are standardized (in float64) with
the training set's mean and standard deviation, stored with the model; every public method takes
and returns *original* units. Decoder variances are floored at ``min_var`` (standardized units).

The particle filter's hot path is :class:`DecoderKernel` (``model.decoder_kernel()``): plain
tensors with the input standardization folded into the first layer, no validation, no autograd.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import ConfigError, InsufficientDataError, ModelFileError, NonFiniteError, ShapeError
from ..gaussian import as_tensor
from ..io import read_bundle, require_tensors, write_bundle

__all__ = [
    "CVAE",
    "CVAE_FORMAT",
    "CVAE_FORMAT_VERSION",
    "CVAEConfig",
    "CVAEEpoch",
    "CVAEFitInfo",
    "DecoderKernel",
    "fit_cvae",
    "gaussian_log_density",
    "kl_to_standard_normal",
    "load_cvae",
    "save_cvae",
]

CVAE_FORMAT = "bayesense.cvae"
CVAE_FORMAT_VERSION = 1
_LOG_2PI = math.log(2.0 * math.pi)
_DTYPE = torch.float32  # networks
_STD_DTYPE = torch.float64  # standardization (large offsets / small spreads stay exact)
# log-variance heads are clamped to this range before exp (keeps exp finite for far-out inputs)
_LOGVAR_MIN, _LOGVAR_MAX = -30.0, 20.0


# --------------------------------------------------------------------------------------------
# configuration and fit records


@dataclass(frozen=True)
class CVAEConfig:
    """Sizes of a CVAE (paper 001: latent 10, hidden layers 250 and 60 with ReLU).

    Attributes:
        cond_dim: ``S``, dimension of the conditioning input ``s``.
        target_dim: ``T``, dimension of the target ``t``.
        latent_dim: ``L``, dimension of ``z`` (prior ``N(0, I)``).
        hidden: widths of the ReLU hidden layers, shared by encoder and decoder.
        min_var: floor on the decoder variance, in standardized target units.
    """

    cond_dim: int
    target_dim: int
    latent_dim: int = 10
    hidden: tuple[int, ...] = (250, 60)
    min_var: float = 1e-6

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        for name in ("cond_dim", "target_dim", "latent_dim"):
            v = getattr(self, name)
            if not isinstance(v, int | np.integer) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"CVAEConfig.{name} must be an integer >= 1, got {v!r}")
        if len(self.hidden) < 1 or any(h < 1 for h in self.hidden):
            raise ConfigError(f"CVAEConfig.hidden must be one or more widths >= 1, got {self.hidden!r}")
        if not (math.isfinite(self.min_var) and self.min_var > 0):
            raise ConfigError(f"CVAEConfig.min_var must be a finite number > 0, got {self.min_var!r}")

    def to_json(self) -> dict:
        return {
            "cond_dim": self.cond_dim,
            "target_dim": self.target_dim,
            "latent_dim": self.latent_dim,
            "hidden": list(self.hidden),
            "min_var": self.min_var,
        }


@dataclass(frozen=True)
class CVAEEpoch:
    """What :func:`fit_cvae` hands to its ``progress`` callback after every epoch.

    ELBOs are means per datum, in nats, in original target units.
    """

    epoch: int
    train_elbo: float
    val_elbo: float
    best_val_elbo: float
    best_epoch: int
    lr: float
    seconds: float


@dataclass(frozen=True)
class CVAEFitInfo:
    """How a :func:`fit_cvae` run went.

    Attributes:
        epochs_run: epochs completed.
        best_epoch: epoch (1-based) whose weights were kept (best validation ELBO).
        best_val_elbo: validation ELBO per datum at ``best_epoch`` (nats, original units).
        stop_reason: ``"early_stopping"``, ``"max_epochs"``, ``"max_seconds"``, or ``"diverged"``
            (the validation ELBO became NaN/inf; the best earlier weights are kept).
        seconds: wall-clock training time.
        n_train, n_val: data sizes.
        train_elbo, val_elbo: per-epoch history (per datum, nats, original units).
        settings: the training options used (lr, batch size, ...).
    """

    epochs_run: int
    best_epoch: int
    best_val_elbo: float
    stop_reason: str
    seconds: float
    n_train: int
    n_val: int
    train_elbo: tuple[float, ...] = ()
    val_elbo: tuple[float, ...] = ()
    settings: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["train_elbo"] = list(self.train_elbo)
        d["val_elbo"] = list(self.val_elbo)
        return d

    @classmethod
    def from_json(cls, d: dict) -> CVAEFitInfo:
        names = {f.name for f in dataclasses.fields(cls)}
        kw = {k: v for k, v in d.items() if k in names}
        kw["train_elbo"] = tuple(float(v) for v in kw.get("train_elbo", ()))
        kw["val_elbo"] = tuple(float(v) for v in kw.get("val_elbo", ()))
        return cls(**kw)


# --------------------------------------------------------------------------------------------
# numerics shared by training, the model's methods and the fast kernel


def gaussian_log_density(x: torch.Tensor, mean: torch.Tensor, var: torch.Tensor) -> torch.Tensor:
    """Log density of a diagonal Gaussian, summed over the last dim.

    Args:
        x, mean, var: ``(..., D)``, broadcastable.

    Returns:
        ``(...)``.
    """
    return -0.5 * (((x - mean) ** 2) / var + torch.log(var) + _LOG_2PI).sum(-1)


def kl_to_standard_normal(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    r"""Closed-form :math:`\mathrm{KL}(\mathcal N(\mu, \mathrm{diag}\,e^{\ell}) \,\|\, \mathcal N(0, I))`.

    :math:`\tfrac12 \sum_j (\mu_j^2 + e^{\ell_j} - 1 - \ell_j)`.

    Args:
        mu, logvar: ``(..., L)``.

    Returns:
        ``(...)``.
    """
    return 0.5 * (mu * mu + torch.exp(logvar) - 1.0 - logvar).sum(-1)


def _trunk(pre: torch.Tensor, weights, biases, bufs: list[torch.Tensor] | None = None) -> torch.Tensor:
    """ReLU MLP from the first layer's pre-activation ``pre`` (consumed in place) to the head.

    With ``bufs`` (one 2-D ``(>= rows, width)`` buffer per later layer, head included) and a 2-D
    ``pre``, results are written into the buffers instead of fresh allocations (no autograd).
    """
    h = torch.relu_(pre)
    last = len(weights) - 1
    for i, (w, b) in enumerate(zip(weights, biases, strict=True)):
        if bufs is None:
            h = F.linear(h, w, b)
        else:
            h = torch.addmm(b, h, w.t(), out=bufs[i][: h.shape[0]])
        if i < last:
            h = torch.relu_(h)
    return h


def _split_head(out: torch.Tensor, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Head output ``(..., 2 D)`` -> mean ``(..., D)``, clamped log-variance ``(..., D)``."""
    return out[..., :dim], out[..., dim:].clamp(_LOGVAR_MIN, _LOGVAR_MAX)


def _uniform(shape, fan_in: int, generator: torch.Generator) -> torch.Tensor:
    # PyTorch's nn.Linear default (kaiming_uniform with a=sqrt(5)): U(-1/sqrt(fan_in), 1/sqrt(fan_in)),
    # drawn from an explicit generator so that fits are reproducible without global seeds.
    bound = 1.0 / math.sqrt(fan_in)
    return (torch.rand(shape, generator=generator, dtype=_DTYPE) * 2.0 - 1.0) * bound


class _TwoInputMLP(nn.Module):
    """ReLU MLP on two inputs ``(a, b)`` whose first layer is split, ``W_a a + W_b b + b_1``.

    The split lets ``a`` and ``b`` carry different batch shapes that broadcast (particles x z
    samples) without materializing their concatenation. Output: a Gaussian head (mean, logvar).
    """

    def __init__(self, dim_a: int, dim_b: int, hidden: tuple[int, ...], dim_out: int, generator):
        super().__init__()
        fan_in = dim_a + dim_b
        self.w_a = nn.Parameter(_uniform((hidden[0], dim_a), fan_in, generator))
        self.w_b = nn.Parameter(_uniform((hidden[0], dim_b), fan_in, generator))
        self.b_1 = nn.Parameter(_uniform((hidden[0],), fan_in, generator))
        widths = (*hidden, 2 * dim_out)
        self.weights = nn.ParameterList(
            [nn.Parameter(_uniform((widths[i + 1], widths[i]), widths[i], generator)) for i in range(len(hidden))]
        )
        self.biases = nn.ParameterList(
            [nn.Parameter(_uniform((widths[i + 1],), widths[i], generator)) for i in range(len(hidden))]
        )
        self.dim_out = dim_out

    def forward(self, a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pre = F.linear(a, self.w_a) + F.linear(b, self.w_b, self.b_1)
        return _split_head(_trunk(pre, list(self.weights), list(self.biases)), self.dim_out)


# --------------------------------------------------------------------------------------------
# input checking


def _tensor(x, name: str, dtype: torch.dtype = _STD_DTYPE) -> torch.Tensor:
    return as_tensor(x, dtype=dtype, name=name)


def _check_finite(t: torch.Tensor, name: str) -> None:
    if not bool(torch.isfinite(t).all()):
        n_bad = int((~torch.isfinite(t)).sum())
        raise NonFiniteError(f"{name} holds {n_bad} NaN/inf value(s); finite values are required")


def _check_last(t: torch.Tensor, dim: int, name: str, shape_doc: str) -> None:
    if t.dim() < 1 or t.shape[-1] != dim:
        raise ShapeError(f"{name} must have shape {shape_doc} with last dim {dim}, got {tuple(t.shape)}")


def _check_generator(generator) -> torch.Generator:
    if not isinstance(generator, torch.Generator):
        raise ConfigError(
            f"generator must be a torch.Generator (randomness is explicit), got {type(generator).__name__}"
        )
    return generator


def _out_dtype(x) -> torch.dtype:
    return x.dtype if isinstance(x, torch.Tensor) and x.dtype.is_floating_point else _DTYPE


# --------------------------------------------------------------------------------------------
# the model


class CVAE(nn.Module):
    r"""A trained conditional VAE for :math:`p(t \mid s)` (paper 001, Eqs. 21–24).

    Encoder :math:`q_\phi(z \mid s, t)` and decoder :math:`p_\theta(t \mid s, z)` are diagonal
    Gaussians whose mean and log-variance come from ReLU MLPs (``config.hidden``); the prior is
    :math:`\mathcal N(0, I_L)`. Standardization (``s_mean``, ``s_scale``, ``t_mean``, ``t_scale``)
    is stored as buffers; every method takes and returns original units.

    Made by :func:`fit_cvae` or :func:`load_cvae`; parameters are frozen (``requires_grad`` off)
    once fitted. There is no train/eval switch that changes what a method returns.

    Attributes:
        config: :class:`CVAEConfig`.
        fit_info: :class:`CVAEFitInfo` of the run that produced it (``None`` if unknown).
        meta: free JSON-serializable annotations saved with the model (e.g. the role a model plays
            in a larger experiment, as the soft-robot DBN's ``{"role": "sensor"}``); ``{}`` if none.
    """

    def __init__(
        self,
        config: CVAEConfig,
        *,
        s_mean: torch.Tensor,
        s_scale: torch.Tensor,
        t_mean: torch.Tensor,
        t_scale: torch.Tensor,
        generator: torch.Generator,
    ):
        super().__init__()
        self.config = config
        S, T, L, H = config.cond_dim, config.target_dim, config.latent_dim, config.hidden
        self.encoder = _TwoInputMLP(S, T, H, L, generator)
        self.decoder = _TwoInputMLP(S, L, H, T, generator)
        for name, v, d in (("s_mean", s_mean, S), ("s_scale", s_scale, S), ("t_mean", t_mean, T), ("t_scale", t_scale, T)):
            self.register_buffer(name, torch.as_tensor(v, dtype=_STD_DTYPE).reshape(d).clone())
        self.fit_info: CVAEFitInfo | None = None
        self.meta: dict = {}

    # ---- standardized-space internals (also used by training) ----------------------------

    def _std_s(self, s: torch.Tensor) -> torch.Tensor:
        """Raw ``s`` (float64) -> standardized float32 network input."""
        return ((s - self.s_mean) / self.s_scale).to(_DTYPE)

    def _std_t(self, t: torch.Tensor) -> torch.Tensor:
        return ((t - self.t_mean) / self.t_scale).to(_DTYPE)

    def _log_t_scale(self) -> torch.Tensor:
        return torch.log(self.t_scale).sum()

    def _decode_std(self, s_std, z) -> tuple[torch.Tensor, torch.Tensor]:
        """Standardized decoder mean and floored variance ``(..., T)``."""
        m, lv = self.decoder(s_std, z)
        return m, torch.exp(lv) + self.config.min_var

    def _elbo_std(self, s_std, t_std, eps) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-datum ELBO in standardized units with reparameterization noise ``eps (M, ..., L)``.

        Returns (elbo ``(...)`` averaged over the M samples, kl ``(...)``).
        """
        mu, lv = self.encoder(s_std, t_std)
        z = mu + torch.exp(0.5 * lv) * eps  # (M, ..., L)
        m, var = self._decode_std(s_std, z)
        rec = gaussian_log_density(t_std, m, var).mean(0)
        kl = kl_to_standard_normal(mu, lv)
        return rec - kl, kl

    # ---- input handling ------------------------------------------------------------------

    def _s(self, s) -> torch.Tensor:
        t = _tensor(s, "s")
        _check_last(t, self.config.cond_dim, "s", "(..., S)")
        _check_finite(t, "s")
        return t

    def _t(self, target) -> torch.Tensor:
        t = _tensor(target, "target")
        _check_last(t, self.config.target_dim, "target", "(..., T)")
        _check_finite(t, "target")
        return t

    def _z(self, z) -> torch.Tensor:
        t = _tensor(z, "z", _DTYPE)
        _check_last(t, self.config.latent_dim, "z", "(..., L)")
        _check_finite(t, "z")
        return t

    @staticmethod
    def _batch(*tensors: torch.Tensor) -> torch.Size:
        try:
            return torch.broadcast_shapes(*(t.shape[:-1] for t in tensors))
        except RuntimeError as exc:
            shapes = ", ".join(str(tuple(t.shape)) for t in tensors)
            raise ShapeError(f"leading (batch) dimensions do not broadcast: {shapes}") from exc

    @staticmethod
    def _count(n, name: str) -> int:
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
            raise ConfigError(f"{name} must be an integer >= 1, got {n!r}")
        return int(n)

    # ---- public API ----------------------------------------------------------------------

    def decoder_params(self, s, z) -> tuple[torch.Tensor, torch.Tensor]:
        r"""Mean and variance of :math:`p_\theta(t \mid s, z)` in original units.

        Args:
            s: ``(..., S)`` conditioning inputs.
            z: ``(..., L)`` latent values; leading dims broadcast against ``s``.

        Returns:
            ``(mean, var)``, each ``(..., T)``.
        """
        dt = _out_dtype(s)
        s_, z_ = self._s(s), self._z(z)
        self._batch(s_, z_)
        m, var = self._decode_std(self._std_s(s_), z_)
        return (self.t_mean + self.t_scale * m).to(dt), (var * self.t_scale**2).to(dt)

    def encode(self, s, target) -> tuple[torch.Tensor, torch.Tensor]:
        r"""Mean and variance of the encoder :math:`q_\phi(z \mid s, t)`, each ``(..., L)``.

        Args:
            s: ``(..., S)``; target: ``(..., T)``; leading dims broadcast.
        """
        dt = _out_dtype(s)
        s_, t_ = self._s(s), self._t(target)
        self._batch(s_, t_)
        mu, lv = self.encoder(self._std_s(s_), self._std_t(t_))
        return mu.to(dt), torch.exp(lv).to(dt)

    def kl_to_prior(self, s, target) -> torch.Tensor:
        r""":math:`\mathrm{KL}(q_\phi(z \mid s, t) \,\|\, \mathcal N(0, I))`, closed form, ``(...)``."""
        dt = _out_dtype(s)
        s_, t_ = self._s(s), self._t(target)
        self._batch(s_, t_)
        mu, lv = self.encoder(self._std_s(s_), self._std_t(t_))
        return kl_to_standard_normal(mu, lv).to(dt)

    def sample(self, s, generator: torch.Generator, n: int | None = None) -> torch.Tensor:
        r"""Draw targets from :math:`p(t \mid s) = \int p_\theta(t \mid s, z) p(z) dz` (encoder unused).

        Args:
            s: ``(..., S)`` conditioning inputs.
            generator: source of all randomness.
            n: number of draws per input; ``None`` for one.

        Returns:
            ``(..., T)`` if ``n`` is None, else ``(n, ..., T)``.
        """
        _check_generator(generator)
        dt = _out_dtype(s)
        s_ = self._s(s)
        lead = s_.shape[:-1] if n is None else (self._count(n, "n"), *s_.shape[:-1])
        L = self.config.latent_dim
        # one draw for z and the output noise, in this order (DecoderKernel.sample does the same)
        noise = torch.randn((*lead, L + self.config.target_dim), generator=generator, dtype=_DTYPE)
        m, var = self._decode_std(self._std_s(s_), noise[..., :L])
        return (self.t_mean + self.t_scale * (m + var.sqrt() * noise[..., L:])).to(dt)

    def log_likelihood(
        self,
        s,
        target,
        *,
        num_z: int | None = None,
        generator: torch.Generator | None = None,
        z=None,
    ) -> torch.Tensor:
        r"""Estimate :math:`\log p(t \mid s)` by K prior samples of ``z`` (paper Eq. 22).

        :math:`\log \frac1K \sum_k p_\theta(t \mid s, z_k)`, ``z_k ~ N(0, I)``, computed with
        log-sum-exp. The estimate of :math:`p` is unbiased; its log is biased low by about
        ``Var/(2 K p^2)``.

        Args:
            s: ``(..., S)`` conditioning inputs.
            target: ``(..., T)``; leading dims broadcast against ``s`` (e.g. one observation
                ``(T,)`` for ``(N, S)`` particles).
            num_z: K; default 32 when ``z`` is not given.
            generator: draws ``z (K, L)``, shared by every batch element (common random numbers).
            z: instead of ``generator``: a fixed sample ``(K, L)`` shared by the batch, or
                ``(..., K, L)`` per element.

        Returns:
            ``(...)``, the broadcast batch shape.
        """
        dt = _out_dtype(s)
        s_, t_ = self._s(s), self._t(target)
        batch = self._batch(s_, t_)
        z_ = self._resolve_z(num_z, generator, z)
        self._check_z_batch(z_, batch)
        m, var = self._decode_std(self._std_s(s_)[..., None, :], z_)  # (..., K, T)
        lp = gaussian_log_density(self._std_t(t_)[..., None, :], m, var)  # (..., K)
        K = z_.shape[-2]
        return (torch.logsumexp(lp, -1) - math.log(K) - self._log_t_scale()).to(dt)

    def _resolve_z(self, num_z, generator, z) -> torch.Tensor:
        if z is not None:
            if generator is not None:
                raise ConfigError("give either z or generator to log_likelihood, not both")
            z_ = self._z(z)
            if z_.dim() < 2:
                raise ShapeError(f"z must have shape (K, L) or (..., K, L), got {tuple(z_.shape)}")
            if num_z is not None and int(num_z) != z_.shape[-2]:
                raise ConfigError(f"num_z={num_z} disagrees with the {z_.shape[-2]} z samples given")
            return z_
        if generator is None:
            raise ConfigError("log_likelihood needs a generator (or a fixed z sample); randomness is explicit")
        _check_generator(generator)
        K = self._count(32 if num_z is None else num_z, "num_z")
        return torch.randn((K, self.config.latent_dim), generator=generator, dtype=_DTYPE)

    @staticmethod
    def _check_z_batch(z: torch.Tensor, batch: torch.Size) -> None:
        zb = z.shape[:-2]
        try:
            torch.broadcast_shapes(zb, batch)
        except RuntimeError as exc:
            raise ShapeError(f"z batch dims {tuple(zb)} do not broadcast with the batch {tuple(batch)}") from exc

    def log_likelihood_iw(self, s, target, *, num_samples: int = 64, generator: torch.Generator) -> torch.Tensor:
        r"""Importance-sampled :math:`\log p(t \mid s)` with the encoder as proposal (for evaluation).

        :math:`\log \frac1K \sum_k p_\theta(t \mid s, z_k) p(z_k) / q_\phi(z_k \mid s, t)`,
        ``z_k ~ q_φ``; a lower bound in expectation that tightens as K grows (IWAE bound) and
        equals the ELBO for K = 1.

        Args:
            s: ``(..., S)``; target: ``(..., T)``; leading dims broadcast.
            num_samples: K.
            generator: source of the proposal draws.

        Returns:
            ``(...)``.
        """
        _check_generator(generator)
        K = self._count(num_samples, "num_samples")
        dt = _out_dtype(s)
        s_, t_ = self._s(s), self._t(target)
        batch = self._batch(s_, t_)
        ss, ts = self._std_s(s_), self._std_t(t_)
        mu, lv = self.encoder(ss, ts)  # (..., L)
        L = self.config.latent_dim
        eps = torch.randn((*batch, K, L), generator=generator, dtype=_DTYPE)
        std = torch.exp(0.5 * lv)[..., None, :]
        z = mu[..., None, :] + std * eps  # (..., K, L)
        m, var = self._decode_std(ss[..., None, :], z)
        log_lik = gaussian_log_density(ts[..., None, :], m, var)  # (..., K)
        log_prior = -0.5 * (z * z + _LOG_2PI).sum(-1)
        log_q = -0.5 * (eps * eps + _LOG_2PI).sum(-1) - 0.5 * lv.sum(-1)[..., None]
        lw = log_lik + log_prior - log_q
        return (torch.logsumexp(lw, -1) - math.log(K) - self._log_t_scale()).to(dt)

    def elbo(self, s, target, *, generator: torch.Generator, num_samples: int = 1) -> torch.Tensor:
        r"""Per-datum ELBO (paper Eq. 24), ``num_samples`` reparameterized draws, closed-form KL.

        Args:
            s: ``(..., S)``; target: ``(..., T)``; leading dims broadcast.
            generator: source of the draws.
            num_samples: draws averaged in the reconstruction term.

        Returns:
            ``(...)``, in nats, original units.
        """
        _check_generator(generator)
        M = self._count(num_samples, "num_samples")
        dt = _out_dtype(s)
        s_, t_ = self._s(s), self._t(target)
        batch = self._batch(s_, t_)
        eps = torch.randn((M, *batch, self.config.latent_dim), generator=generator, dtype=_DTYPE)
        e, _ = self._elbo_std(self._std_s(s_), self._std_t(t_), eps)
        return (e - self._log_t_scale()).to(dt)

    def decoder_kernel(self, chunk_rows: int = 16384) -> DecoderKernel:
        """A snapshot of the decoder as plain tensors, for the particle filter's hot loop."""
        return DecoderKernel.from_model(self, chunk_rows=self._count(chunk_rows, "chunk_rows"))


# --------------------------------------------------------------------------------------------
# fast path


@dataclass(frozen=True, eq=False)
class DecoderKernel:
    r"""The decoder :math:`p_\theta(t \mid s, z)` as plain float32 tensors, for hot loops.

    Raw ``s`` and targets go in (standardized here in float64, then float32 for the network);
    nothing is validated and nothing is recorded for autograd (``torch.no_grad``). Outputs take
    the floating dtype of ``s``. Same numerics as :class:`CVAE` (shared helpers).

    Attributes:
        w_s: ``(H1, S)``, w_z: ``(H1, L)``, b_1: ``(H1,)`` first layer (on standardized inputs).
        weights, biases: the remaining layers and the head (``(2T, H_last)``).
        s_mean, s_scale: ``(S,)`` float64 input standardization.
        t_mean, t_scale: ``(T,)`` float64 target standardization.
        log_norm: ``sum(log t_scale)``, subtracted from standardized log densities.
        min_var: decoder variance floor (standardized units).
        chunk_rows: rows (particles x z samples) evaluated per chunk in :meth:`log_likelihood`;
            bounds the work buffers (``chunk_rows x H1`` floats, reused across calls per thread).

    Cost (measured, one core of the 2-core dev machine, hidden (250, 60), 1000 rows): one
    decoder pass ≈ 0.45–0.55 ms, dominated by the 250x60 layer; the K-sample estimate costs ≈ K
    passes (K = 16: ≈ 6–7 ms). For a particle filter step within ~1 ms use
    :meth:`log_likelihood_fresh` (one fresh z per particle, unbiased) or a small shared K.
    """

    w_s: torch.Tensor
    w_z: torch.Tensor
    b_1: torch.Tensor
    weights: tuple[torch.Tensor, ...]
    biases: tuple[torch.Tensor, ...]
    s_mean: torch.Tensor
    s_scale: torch.Tensor
    t_mean: torch.Tensor
    t_scale: torch.Tensor
    log_norm: float
    min_var: float
    latent_dim: int
    chunk_rows: int = 16384
    _workspace: threading.local = field(default_factory=threading.local, init=False, repr=False, compare=False)

    @classmethod
    def from_model(cls, model: CVAE, chunk_rows: int = 16384) -> DecoderKernel:
        with torch.no_grad():
            d = model.decoder
            return cls(
                w_s=d.w_a.detach().clone().contiguous(),
                w_z=d.w_b.detach().clone().contiguous(),
                b_1=d.b_1.detach().clone().contiguous(),
                weights=tuple(w.detach().clone().contiguous() for w in d.weights),
                biases=tuple(b.detach().clone().contiguous() for b in d.biases),
                s_mean=model.s_mean.clone(),
                s_scale=model.s_scale.clone(),
                t_mean=model.t_mean.clone(),
                t_scale=model.t_scale.clone(),
                log_norm=float(model._log_t_scale()),
                min_var=model.config.min_var,
                latent_dim=model.config.latent_dim,
                chunk_rows=int(chunk_rows),
            )

    def z_contribution(self, z: torch.Tensor) -> torch.Tensor:
        """First-layer term of a fixed latent sample, ``W_z z + b_1``: ``(..., K, L) -> (..., K, H1)``.

        Precompute it once per filter step (or once per run for common random numbers) and pass
        it to :meth:`log_likelihood` as ``zc``.
        """
        with torch.no_grad():
            return F.linear(z.to(_DTYPE), self.w_z, self.b_1)

    def _head(self, pre: torch.Tensor, bufs) -> tuple[torch.Tensor, torch.Tensor]:
        m, lv = _split_head(_trunk(pre, self.weights, self.biases, bufs), self.t_mean.shape[0])
        return m, torch.exp_(lv).add_(self.min_var)

    def _buffers(self, rows: int, n_first: int) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
        """Per-thread work buffers (reused across calls: fresh ~1 MB tensors cost page faults).

        Returns (first-layer buffer ``(>= n_first, H1)``, chunk buffer ``(>= rows, H1)``, one buffer
        per later layer). Results handed back to callers never alias these buffers.
        """
        ws = self._workspace
        if getattr(ws, "rows", 0) < rows or getattr(ws, "n_first", 0) < n_first:
            rows = max(rows, getattr(ws, "rows", 0))
            n_first = max(n_first, getattr(ws, "n_first", 0))
            h1 = self.b_1.shape[0]
            ws.first = torch.empty(n_first, h1, dtype=_DTYPE)
            ws.chunk = torch.empty(rows, h1, dtype=_DTYPE)
            ws.layers = [torch.empty(rows, w.shape[0], dtype=_DTYPE) for w in self.weights]
            ws.rows, ws.n_first = rows, n_first
        return ws.first, ws.chunk, ws.layers

    def sample(self, s: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        r"""One draw :math:`t \sim p(t \mid s)` per row, fresh z per row: ``s (N, S) -> (N, T)``.

        Draws z, then the output noise, in one call, as :meth:`CVAE.sample` does.
        """
        with torch.no_grad():
            dt = _out_dtype(s)
            L, N = self.latent_dim, s.shape[0]
            noise = torch.randn((N, L + self.t_mean.shape[0]), generator=generator, dtype=_DTYPE)
            first, _, layers = self._buffers(N, N)
            pre = torch.addmm(self.b_1, self._std_s(s), self.w_s.t(), out=first[:N])
            pre.addmm_(noise[:, :L], self.w_z.t())
            m, var = self._head(pre, layers)
            return (self.t_mean + self.t_scale * var.sqrt_().mul_(noise[:, L:]).add_(m)).to(dt)

    def _std_s(self, s: torch.Tensor) -> torch.Tensor:
        return ((s.to(_STD_DTYPE) - self.s_mean) / self.s_scale).to(_DTYPE)

    def log_likelihood_fresh(self, s: torch.Tensor, target: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
        r"""``log p_θ(t | s, z)`` with one fresh ``z ~ N(0, I)`` per row: ``(N, S), (T,) | (N, T) -> (N,)``.

        ``exp`` of it is an unbiased estimate of :math:`p(t \mid s)` (Eq. 22 with K = 1 per row),
        which is all a particle filter needs for valid weights (random-weight / pseudo-marginal
        argument); it is the cheapest estimate, one decoder pass per row.
        """
        with torch.no_grad():
            N, L = s.shape[0], self.latent_dim
            z = torch.randn((N, L), generator=generator, dtype=_DTYPE)
            t_std = ((target.to(_STD_DTYPE) - self.t_mean) / self.t_scale).to(_DTYPE)
            first, _, layers = self._buffers(N, N)
            pre = torch.addmm(self.b_1, self._std_s(s), self.w_s.t(), out=first[:N])
            pre.addmm_(z, self.w_z.t())
            m, var = self._head(pre, layers)
            return (gaussian_log_density(t_std, m, var) - self.log_norm).to(_out_dtype(s))


    def log_likelihood(self, s: torch.Tensor, target: torch.Tensor, zc: torch.Tensor) -> torch.Tensor:
        r"""Eq. 22 estimate :math:`\log \frac1K \sum_k p_\theta(t \mid s, z_k)` for many rows.

        Args:
            s: ``(N, S)`` conditioning inputs (raw units, any float dtype).
            target: ``(T,)`` one observation for all rows, or ``(N, T)``.
            zc: :meth:`z_contribution` of the z sample: ``(K, H1)`` shared by all rows, or
                ``(N, K, H1)`` per row (e.g. ``K = 1`` fresh draw per particle: an unbiased
                likelihood estimate, as in a random-weight particle filter).

        Returns:
            ``(N,)`` log-likelihoods.
        """
        with torch.no_grad():
            N, K, H1 = s.shape[0], zc.shape[-2], self.b_1.shape[0]
            T = self.t_mean.shape[0]
            t_std = ((target.to(_STD_DTYPE) - self.t_mean) / self.t_scale).to(_DTYPE)
            step = max(1, self.chunk_rows // K)
            first, chunk, layers = self._buffers(min(N, step) * K, N)
            s_part = torch.mm(self._std_s(s), self.w_s.t(), out=first[:N])  # (N, H1)
            out = torch.empty(N, dtype=_DTYPE)
            per_row_t = t_std.dim() == 2
            per_row_z = zc.dim() == 3
            off = math.log(K) + self.log_norm
            for i in range(0, N, step):
                j = min(N, i + step)
                n = j - i
                zc_i = zc[i:j] if per_row_z else zc
                pre = chunk[: n * K]
                torch.add(s_part[i:j, None, :], zc_i, out=pre.view(n, K, H1))
                m, var = self._head(pre, layers)  # (n K, T)
                t_i = t_std[i:j, None, :] if per_row_t else t_std
                lp = gaussian_log_density(t_i, m.view(n, K, T), var.view(n, K, T))  # (n, K)
                out[i:j] = torch.logsumexp(lp, -1) - off
            return out.to(_out_dtype(s))


# --------------------------------------------------------------------------------------------
# training


def _as_2d(x, name: str, dim: int | None = None) -> torch.Tensor:
    t = as_tensor(x, dtype=torch.float64, name=name)
    if t.dim() != 2:
        raise ShapeError(f"{name} must be 2-D (N, D), got shape {tuple(t.shape)} (use x[:, None] for one column)")
    if t.shape[0] == 0 or t.shape[1] == 0:
        raise InsufficientDataError(f"{name} is empty (shape {tuple(t.shape)})")
    if dim is not None and t.shape[1] != dim:
        raise ShapeError(f"{name} has {t.shape[1]} columns, expected {dim} (as in the training data)")
    _check_finite(t, name)
    return t


def _check_positive_int(v, name: str) -> int:
    if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
        raise ConfigError(f"{name} must be an integer >= 1, got {v!r}")
    return int(v)


def fit_cvae(
    S,
    Y,
    S_val,
    Y_val,
    *,
    seed: int,
    latent_dim: int = 10,
    hidden: tuple[int, ...] = (250, 60),
    batch_size: int = 256,
    lr: float = 1e-3,
    lr_decay: float = 0.99,
    lr_decay_every: int = 100,
    max_epochs: int = 2500,
    patience: int = 100,
    min_delta: float = 0.0,
    min_var: float = 1e-6,
    num_threads: int | None = None,
    progress: Callable[[CVAEEpoch], None] | None = None,
    max_seconds: float | None = None,
) -> CVAE:
    r"""Train a :class:`CVAE` for :math:`p(Y \mid S)` by maximizing the ELBO (paper 001, Eq. 24).

    Adam on minibatches (reshuffled every epoch), one reparameterized z draw per datum, closed-form
    KL; step decay ``lr * lr_decay ** (epoch // lr_decay_every)``; after every epoch the
    validation ELBO is evaluated with a fixed noise draw (so it changes only with the weights),
    and training stops after ``patience`` epochs without an improvement larger than
    ``min_delta``; the best epoch's weights are kept.

    Defaults follow the paper (network 250/60 ReLU, latent 10, batch 256, Adam, decay ×0.99 every
    100 epochs, at most 2500 epochs) except the base learning rate: the paper's ``lr=1e-4`` does
    not converge within the 10-minute budget. Measured on 28,000 PneuNet-like samples (22,400
    train / 5,600 validation, 1 thread, ~0.23 s CPU per epoch): ``lr=1e-3`` early-stops after
    625 epochs (best at 525, validation ELBO 2.882 nats) in ~3 minutes; ``lr=1e-4`` is still
    improving at epoch 2500 (best 2.877 at epoch 2469), ~10 minutes on a quiet machine. Pass
    ``lr=1e-4, patience=2500`` for the paper's exact setting. ``patience=100`` epochs (the paper
    gives none) equals one decay period.

    Args:
        S: ``(N, S)`` conditioning inputs (numpy or torch).
        Y: ``(N, T)`` targets.
        S_val: ``(M, S)`` validation inputs; Y_val: ``(M, T)`` validation targets.
        seed: seeds weight init, shuffling and the reparameterization noise.
        latent_dim, hidden, min_var: network sizes (see :class:`CVAEConfig`).
        batch_size: minibatch size (paper: 256).
        lr, lr_decay, lr_decay_every: Adam's learning rate and its step decay.
        max_epochs: epoch cap (paper: 2500).
        patience: early-stopping patience, epochs.
        min_delta: improvement (nats per datum) that counts for early stopping.
        num_threads: torch intra-op threads during the fit (restored afterwards); ``None`` keeps
            the current setting.
        progress: called with a :class:`CVAEEpoch` after every epoch.
        max_seconds: wall-clock cap; training stops after the epoch that crosses it.

    Returns:
        The fitted, frozen :class:`CVAE`; ``model.fit_info`` records the run.

    Raises:
        ShapeError, NonFiniteError, InsufficientDataError: bad data.
        ConfigError: bad options.
    """
    S_ = _as_2d(S, "S")
    Y_ = _as_2d(Y, "Y")
    if S_.shape[0] != Y_.shape[0]:
        raise ShapeError(f"S has {S_.shape[0]} rows but Y has {Y_.shape[0]}")
    Sv = _as_2d(S_val, "S_val", S_.shape[1])
    Yv = _as_2d(Y_val, "Y_val", Y_.shape[1])
    if Sv.shape[0] != Yv.shape[0]:
        raise ShapeError(f"S_val has {Sv.shape[0]} rows but Y_val has {Yv.shape[0]}")
    N = S_.shape[0]
    if N < 2:
        raise InsufficientDataError(f"need at least 2 training points to standardize, got {N}")
    batch_size = _check_positive_int(batch_size, "batch_size")
    max_epochs = _check_positive_int(max_epochs, "max_epochs")
    patience = _check_positive_int(patience, "patience")
    lr_decay_every = _check_positive_int(lr_decay_every, "lr_decay_every")
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise ConfigError(f"seed must be an integer, got {seed!r}")
    if not (math.isfinite(lr) and lr > 0):
        raise ConfigError(f"lr must be > 0, got {lr!r}")
    if not (0 < lr_decay <= 1):
        raise ConfigError(f"lr_decay must be in (0, 1], got {lr_decay!r}")
    if not (math.isfinite(min_delta) and min_delta >= 0):
        raise ConfigError(f"min_delta must be >= 0, got {min_delta!r}")
    if max_seconds is not None and not (max_seconds > 0):
        raise ConfigError(f"max_seconds must be > 0 or None, got {max_seconds!r}")
    if num_threads is not None:
        num_threads = _check_positive_int(num_threads, "num_threads")
    try:
        hidden = tuple(hidden)
    except TypeError as exc:
        raise ConfigError(f"hidden must be a sequence of layer widths, got {hidden!r}") from exc
    config = CVAEConfig(S_.shape[1], Y_.shape[1], latent_dim, hidden, min_var)

    old_threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(num_threads)
    try:
        return _fit(
            config, S_, Y_, Sv, Yv, seed=int(seed), batch_size=batch_size, lr=float(lr),
            lr_decay=float(lr_decay), lr_decay_every=lr_decay_every, max_epochs=max_epochs,
            patience=patience, min_delta=float(min_delta), progress=progress, max_seconds=max_seconds,
        )
    finally:
        if num_threads is not None:
            torch.set_num_threads(old_threads)


def _scale(x: torch.Tensor) -> torch.Tensor:
    sd = x.std(0)
    # a constant column carries no information; leave it unscaled rather than divide by ~0
    return torch.where(sd > 1e-12 * (1.0 + x.abs().max(0).values), sd, torch.ones_like(sd))


def _fit(config, S, Y, Sv, Yv, *, seed, batch_size, lr, lr_decay, lr_decay_every, max_epochs, patience,
         min_delta, progress, max_seconds) -> CVAE:
    t0 = time.perf_counter()
    g = torch.Generator().manual_seed(seed)
    s_mean, s_scale = S.mean(0), _scale(S)
    t_mean, t_scale = Y.mean(0), _scale(Y)
    model = CVAE(config, s_mean=s_mean, s_scale=s_scale, t_mean=t_mean, t_scale=t_scale, generator=g)
    Ss, Ys, Svs, Yvs = model._std_s(S), model._std_t(Y), model._std_s(Sv), model._std_t(Yv)
    log_norm = float(model._log_t_scale())
    N, L = Ss.shape[0], config.latent_dim
    eps_val = torch.randn((1, Svs.shape[0], L), generator=torch.Generator().manual_seed(seed + 1), dtype=_DTYPE)

    params = [p for p in model.parameters()]
    opt = torch.optim.Adam(params, lr=lr, fused=True)
    best_val, best_epoch, best_state = -math.inf, 0, None
    train_hist: list[float] = []
    val_hist: list[float] = []
    stop_reason = "max_epochs"
    epoch = 0
    for epoch in range(1, max_epochs + 1):
        cur_lr = lr * lr_decay ** ((epoch - 1) // lr_decay_every)
        for group in opt.param_groups:
            group["lr"] = cur_lr
        perm = torch.randperm(N, generator=g)
        Se, Ye = Ss[perm], Ys[perm]
        eps_all = torch.randn((1, N, L), generator=g, dtype=_DTYPE)
        total = 0.0
        for i in range(0, N, batch_size):
            sb, yb, eb = Se[i : i + batch_size], Ye[i : i + batch_size], eps_all[:, i : i + batch_size]
            e, _ = model._elbo_std(sb, yb, eb)
            loss = -e.mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            total -= float(loss.detach()) * sb.shape[0]
        train_elbo = total / N - log_norm
        with torch.no_grad():
            val_e, _ = model._elbo_std(Svs, Yvs, eps_val)
            val_elbo = float(val_e.mean()) - log_norm
        if not math.isfinite(val_elbo):
            if best_state is None:
                raise NonFiniteError(
                    f"validation ELBO is {val_elbo} after the first epoch; lower lr (now {cur_lr:g})"
                )
            stop_reason = "diverged"  # keep the best weights seen so far
            break
        train_hist.append(train_elbo)
        val_hist.append(val_elbo)
        if val_elbo > best_val + min_delta or best_state is None:
            best_val, best_epoch = val_elbo, epoch
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
        elapsed = time.perf_counter() - t0
        if progress is not None:
            progress(CVAEEpoch(epoch, train_elbo, val_elbo, best_val, best_epoch, cur_lr, elapsed))
        if epoch - best_epoch >= patience:
            stop_reason = "early_stopping"
            break
        if max_seconds is not None and elapsed >= max_seconds:
            stop_reason = "max_seconds"
            break

    model.load_state_dict(best_state)
    model.requires_grad_(False)
    model.eval()
    model.fit_info = CVAEFitInfo(
        epochs_run=epoch,
        best_epoch=best_epoch,
        best_val_elbo=best_val,
        stop_reason=stop_reason,
        seconds=time.perf_counter() - t0,
        n_train=N,
        n_val=int(Svs.shape[0]),
        train_elbo=tuple(train_hist),
        val_elbo=tuple(val_hist),
        settings={
            "seed": seed, "batch_size": batch_size, "lr": lr, "lr_decay": lr_decay,
            "lr_decay_every": lr_decay_every, "max_epochs": max_epochs, "patience": patience,
            "min_delta": min_delta, "max_seconds": max_seconds,
        },
    )
    return model


# --------------------------------------------------------------------------------------------
# files


def _digest(tensors: dict[str, torch.Tensor]) -> str:
    h = hashlib.sha256()
    for k in sorted(tensors):
        t = tensors[k].detach().contiguous().cpu()
        h.update(k.encode())
        h.update(str(tuple(t.shape)).encode())
        h.update(t.numpy().tobytes())
    return h.hexdigest()


def save_cvae(model: CVAE, path: str | os.PathLike, *, meta: dict | None = None) -> None:
    """Write ``model`` to ``path``: safetensors tensors + JSON header (format ``bayesense.cvae`` v1).

    Atomic (temporary file, then rename); never pickles. The header holds the config, the fit
    record, the annotations (``meta``, default ``model.meta``) and a SHA-256 of the tensors, so a
    corrupted file is detected on load.

    Raises:
        ConfigError: not a CVAE, or the annotations are not a dict of JSON values.
    """
    if not isinstance(model, CVAE):
        raise ConfigError(f"save_cvae expects a CVAE, got {type(model).__name__}")
    extra = getattr(model, "meta", {}) if meta is None else meta
    if not isinstance(extra, dict):
        raise ConfigError(f"CVAE.meta must be a dict of JSON values, got {type(extra).__name__}")
    tensors = {k: v.detach().contiguous() for k, v in model.state_dict().items()}
    header = {
        "format": CVAE_FORMAT,
        "format_version": CVAE_FORMAT_VERSION,
        "config": model.config.to_json(),
        "fit_info": model.fit_info.to_json() if model.fit_info is not None else None,
        "sha256": _digest(tensors),
    }
    if extra:
        header["meta"] = extra
    write_bundle(path, tensors, header)


def load_cvae(path: str | os.PathLike) -> CVAE:
    """Read a model written by :func:`save_cvae`.

    Raises:
        ModelFileError: missing, truncated, corrupt or foreign file, or a newer format version.
    """
    tensors, meta = read_bundle(path, CVAE_FORMAT, CVAE_FORMAT_VERSION)
    try:
        cfg = meta["config"]
        config = CVAEConfig(
            cond_dim=int(cfg["cond_dim"]),
            target_dim=int(cfg["target_dim"]),
            latent_dim=int(cfg["latent_dim"]),
            hidden=tuple(int(h) for h in cfg["hidden"]),
            min_var=float(cfg["min_var"]),
        )
    except (KeyError, TypeError, ValueError, ConfigError) as exc:
        raise ModelFileError(f"{path}: the CVAE config in the header is missing or invalid ({exc})") from exc
    model = CVAE(
        config,
        s_mean=torch.zeros(config.cond_dim),
        s_scale=torch.ones(config.cond_dim),
        t_mean=torch.zeros(config.target_dim),
        t_scale=torch.ones(config.target_dim),
        generator=torch.Generator().manual_seed(0),
    )
    expected = model.state_dict()
    require_tensors(path, tensors, list(expected))
    extra = sorted(set(tensors) - set(expected))
    if extra:
        raise ModelFileError(f"{path} holds unexpected tensor(s) {extra}; the file is foreign or corrupt")
    for k, v in expected.items():
        if tensors[k].shape != v.shape or tensors[k].dtype != v.dtype:
            raise ModelFileError(
                f"{path}: tensor {k!r} has shape {tuple(tensors[k].shape)} / {tensors[k].dtype}, "
                f"expected {tuple(v.shape)} / {v.dtype}; the file is corrupt"
            )
    if meta.get("sha256") != _digest(tensors):
        raise ModelFileError(f"{path}: tensor checksum mismatch; the file is corrupt")
    if not all(bool(torch.isfinite(t).all()) for t in tensors.values()):
        raise ModelFileError(f"{path}: the model holds NaN/inf values; the file is corrupt")
    if not all(bool((tensors[k] > 0).all()) for k in ("s_scale", "t_scale")):
        raise ModelFileError(f"{path}: standardization scales must be positive; the file is corrupt")
    model.load_state_dict(tensors)
    model.requires_grad_(False)
    model.eval()
    fi = meta.get("fit_info")
    if fi is not None:
        try:
            model.fit_info = CVAEFitInfo.from_json(fi)
        except (TypeError, ValueError, AttributeError) as exc:
            raise ModelFileError(f"{path}: the fit record in the header is invalid ({exc})") from exc
    extra = meta.get("meta", {})
    if not isinstance(extra, dict):
        raise ModelFileError(f"{path}: the header's 'meta' must be an object, got {type(extra).__name__}")
    model.meta = dict(extra)
    return model
