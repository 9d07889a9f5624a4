r"""Our GPs (:class:`bayesense.models.GP`) as filter conditionals.

The GP's input is assembled from selected state components and selected known inputs, and the
conditional's output is the GP's outputs followed by copied ("pass-through") state components:

.. math::
    z = \big(x_{s_1}, \dots, x_{s_a},\ u_{c_1}, \dots, u_{c_b}\big), \qquad
    \mathrm{out} = \big(f(z) + \varepsilon,\ x_{p_1}, \dots, x_{p_c}\big), \quad
    \varepsilon \sim \mathcal N\big(0, \mathrm{diag}\,\mathbb V[y(z)]\big),

with :math:`f` the GP's predictive mean and :math:`\mathbb V[y(z)]` its predictive variance
(latent plus noise, state dependent). Example, the soft-robot DBN (SPEC §2) with hidden state
:math:`r_t = (x_t, x_{t-1})` and inputs :math:`(u_t, u_{t-1}, y_{t-1})`:

* transition ``GPConditional(actuator, state_dim=2, state_inputs=[0], input_index=[0, 1], passthrough=[0])``
  gives :math:`r_{t+1} = (f_{act}(x_t, u_t, u_{t-1}), x_t)` with noise on the first component only;
* observation ``GPConditional(sensor, state_dim=2, state_inputs=[0, 1], input_index=[2])`` gives
  :math:`y_t = h(x_t, x_{t-1}, y_{t-1})`.

The GP must have been fitted on inputs in that order (state components first, then inputs).

Offers every conditional method: ``mean``/``noise_cov`` (UKF), ``linearize`` (EKF; analytic
Jacobian of the GP mean, no autograd), ``moments``
(GP-ADF; the GP's exact SE-kernel moments, :meth:`bayesense.models.GP.moments`), ``sample`` and
``log_likelihood`` (particle filter).

For the exact moments the input covariance is the state block :math:`\Sigma_{ss}` padded with
zeros for the known inputs, and the state–output cross-covariance follows from the GP's
:math:`\mathrm{Cov}[z_s, f]` by Gaussian conditioning (:math:`f` depends on :math:`x` only through
:math:`x_s`): :math:`\mathrm{Cov}[x, f] = \Sigma_{x s}\Sigma_{ss}^{-1}\mathrm{Cov}[x_s, f]` (a
Cholesky solve; a plain reordering when :math:`s` covers the whole state).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from ..checks import as_int
from ..errors import ConfigError, ShapeError
from ..gaussian import psd_solve
from .ssm import Linearization, Moments

Tensor = torch.Tensor
LOG2PI = math.log(2.0 * math.pi)


def _selector(idx: list[int]):
    """``x -> x[..., idx]``: a view when ``idx`` is a contiguous increasing range, else a gather."""
    if idx and idx == list(range(idx[0], idx[0] + len(idx))):
        sl = slice(idx[0], idx[0] + len(idx))
        return lambda x: x[..., sl]
    t = torch.tensor(idx, dtype=torch.long)
    return lambda x: x.index_select(-1, t)


class GPConditional:
    """A fitted GP as a transition or observation conditional (see the module docstring).

    Args:
        gp: a :class:`bayesense.models.GP` with ``input_dim == len(state_inputs) + len(input_index)``.
        state_dim: ``n``, the dimension of the filter's state ``x``.
        state_inputs: state components fed to the GP (first, in this order).
        input_index: components of the per-step inputs fed to the GP (after the state ones).
        passthrough: state components copied to the output after the GP outputs (noise-free).
    """

    def __init__(self, gp, state_dim: int, state_inputs: Sequence[int], input_index: Sequence[int] = (),
                 passthrough: Sequence[int] = ()):
        if not hasattr(gp, "params") or not hasattr(gp, "fast"):
            raise ConfigError(f"GPConditional needs a fitted bayesense.models.GP, got {type(gp).__name__}")
        self.gp = gp
        p = gp.params
        self.params = p
        n = as_int(state_dim)
        if n is None or n < 1:
            raise ConfigError(f"state_dim must be an integer >= 1, got {state_dim!r}")
        self.state_dim = n
        for name, idx in (("state_inputs", state_inputs), ("input_index", input_index), ("passthrough", passthrough)):
            if isinstance(idx, str | bytes) or not all(as_int(i) is not None for i in idx):
                raise ConfigError(f"{name} must be a sequence of integer indices, got {idx!r}")
        self.s = [as_int(i) for i in state_inputs]
        self.c = [int(i) for i in input_index]
        self.p = [int(i) for i in passthrough]
        n = self.state_dim
        for name, idx in (("state_inputs", self.s), ("passthrough", self.p)):
            if any(not 0 <= i < n for i in idx):
                raise ShapeError(f"{name} {idx} out of range for state_dim={n}")
        if any(i < 0 for i in self.c):
            raise ShapeError(f"input_index {self.c} must hold indices >= 0")
        if len(self.s) == 0 and len(self.c) == 0:
            raise ConfigError("the GP needs at least one input (state_inputs or input_index)")
        if len(self.s) + len(self.c) != p.input_dim:
            raise ShapeError(
                f"the GP has {p.input_dim} inputs but state_inputs ({len(self.s)}) + input_index "
                f"({len(self.c)}) = {len(self.s) + len(self.c)}"
            )
        if len(set(self.s)) != len(self.s):
            raise ConfigError(f"state_inputs must not repeat a component; got {self.s}")
        dt = p.support.dtype
        self.E = p.output_dim
        self.dim = self.E + len(self.p)
        self._sel_s = _selector(self.s)
        self._sel_c = _selector(self.c)
        self._sel_p = _selector(self.p)
        eye = torch.eye(n, dtype=dt)
        self._Ssel = eye[self.s]  # (ns, n)
        self._Psel = eye[self.p]  # (np, n)
        self._Sz = torch.cat([self._Ssel, torch.zeros(len(self.c), n, dtype=dt)])  # (D, n): dz/dx
        self._full = sorted(self.s) == list(range(n))
        self._noise_mask = torch.diag(torch.cat([torch.ones(self.E, dtype=dt), torch.zeros(len(self.p), dtype=dt)]))
        self._eval = gp.fast

    def check_inputs(self, k: int | None) -> None:
        """Raise :class:`ShapeError` unless per-step inputs of ``k`` components (``None``: none) hold
        every component this conditional reads (checked at the entry of `run` / `pf_run` and by the
        streaming filters' `step`, which is cheap: a comparison of two ints)."""
        if not self.c:
            return
        if k is None:
            raise ShapeError(f"this GP conditional reads inputs {self.c}; inputs are required")
        if max(self.c) >= k:
            raise ShapeError(f"this GP conditional reads input components {self.c}, but the inputs have only {k}")

    # --- input assembly -------------------------------------------------------------------
    def _z(self, x: Tensor, inputs: Tensor | None) -> Tensor:
        if not self.c:
            return self._sel_s(x)
        if inputs is None:
            raise ShapeError(f"this GP conditional reads inputs {self.c}; inputs are required")
        if not self.s:
            return self._sel_c(inputs)
        return torch.cat([self._sel_s(x), self._sel_c(inputs)], dim=-1)

    def _with_passthrough(self, f: Tensor, x: Tensor) -> Tensor:
        if not self.p:
            return f
        return torch.cat([f, self._sel_p(x)], dim=-1)

    def _noise(self, var_y: Tensor) -> Tensor:
        """Shared y-variance ``(...,)`` -> ``(..., m, m)`` diagonal noise with zeros for pass-through."""
        return var_y[..., None, None] * self._noise_mask

    # --- conditional methods --------------------------------------------------------------
    def mean(self, x: Tensor, inputs: Tensor | None) -> Tensor:
        """Conditional mean ``(..., m)`` for ``x`` ``(..., n)``, ``inputs`` ``(..., k)``."""
        m, _ = self._eval.mean_var(self._z(x, inputs))
        return self._with_passthrough(m, x)

    def noise_cov(self, x: Tensor, inputs: Tensor | None) -> Tensor:
        """GP predictive variance of y at ``x`` as a diagonal ``(..., m, m)`` (0 for pass-through)."""
        _, v = self._eval.mean_var(self._z(x, inputs))
        return self._noise(v)

    def linearize(self, x: Tensor, inputs: Tensor | None) -> Linearization:
        """Mean ``(..., m)``, analytic Jacobian ``(..., m, n)`` and noise ``(..., m, m)`` at ``x``."""
        mean, jz, var = self._eval.mean_jac_var(self._z(x, inputs))  # (...,E) (...,E,D) (...)
        J = jz @ self._Sz  # (..., E, n)
        if self.p:
            J = torch.cat([J, self._Psel.expand(*J.shape[:-2], *self._Psel.shape)], dim=-2)  # (..., m, n)
        return Linearization(self._with_passthrough(mean, x), J, self._noise(var))

    def moments(self, mean: Tensor, cov: Tensor, inputs: Tensor | None) -> Moments:
        """Exact moments of the output for ``x ~ N(mean (..., n), cov (..., n, n))``."""
        ns, nc = len(self.s), len(self.c)
        mz = self._z(mean, inputs)  # (..., D)
        cov_s = self._Ssel @ cov @ self._Ssel.T  # (..., ns, ns)
        cov_z = torch.nn.functional.pad(cov_s, (0, nc, 0, nc))  # (..., D, D), known inputs: zero block
        mo = self.gp.moments(mz, cov_z, validate=False)
        C_sf = mo.cross_cov[..., :ns, :]  # (..., ns, E) Cov[x_s, f]
        if self._full:
            C_xf = self._Ssel.T @ C_sf  # (..., n, E)
        else:
            C_xf = (cov @ self._Ssel.T) @ psd_solve(cov_s, C_sf, name="covariance of the GP's state inputs")
        if not self.p:
            return Moments(mo.mean, mo.cov, C_xf)
        C_pf = self._Psel @ C_xf  # (..., np, E)
        cov_p = self._Psel @ cov @ self._Psel.T  # (..., np, np)
        top = torch.cat([mo.cov, C_pf.transpose(-1, -2)], dim=-1)
        bottom = torch.cat([C_pf, cov_p], dim=-1)
        out_cov = torch.cat([top, bottom], dim=-2)
        out_mean = torch.cat([mo.mean, self._sel_p(mean)], dim=-1)
        cross = torch.cat([C_xf, cov @ self._Psel.T], dim=-1)
        return Moments(out_mean, out_cov, cross)

    def sample(self, x: Tensor, inputs: Tensor | None, generator: torch.Generator) -> Tensor:
        """One draw of the output per leading index, ``(..., m)``.

        A cloud ``(N, n)`` is evaluated by kernel interpolation over its varying inputs where that
        pays (:meth:`bayesense.models.FastPredictor.mean_var_cloud`: every kernel entry within
        α²·4 eps, as accurate as the dense evaluation), else densely.
        """
        m, v = self._eval.mean_var_cloud(self._z(x, inputs))
        eps = torch.randn(m.shape, generator=generator, dtype=m.dtype)
        return self._with_passthrough(m + v.sqrt().unsqueeze(-1) * eps, x)

    def log_likelihood(self, x: Tensor, inputs: Tensor | None, y: Tensor) -> Tensor:
        """``log p(y | x)`` ``(...,)`` with the GP's Gaussian predictive (independent outputs)."""
        if self.p:
            raise ConfigError("a GP conditional with pass-through components has no density; "
                              "use it as a transition, not an observation")
        m, v = self._eval.mean_var_cloud(self._z(x, inputs))  # as in sample
        v = v.unsqueeze(-1)
        return -0.5 * (((y - m).pow(2) / v) + torch.log(v) + LOG2PI).sum(-1)
