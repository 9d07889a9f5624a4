"""Tests of bayesense.models.gp: exact GP, VFE and FITC against GPyTorch and Pyro, and fitting.

The ladder of reference answers (STYLE.md, habit 7):

* exact GP posterior and log marginal likelihood == GPyTorch ``ExactGP`` (one single-output model
  per output column, since our outputs share the hyperparameters);
* VFE predictions and collapsed bound == Pyro ``SparseGPRegression(approx="VFE")`` with the same
  jitter, and the bound == GPyTorch SGPR (``InducingPointKernel``, no jitter);
* FITC predictions and log-likelihood == Pyro ``SparseGPRegression(approx="FITC")``;
* VFE/FITC with the pseudo-inputs at the training inputs == the exact GP, to first order in the jitter;
* fitting recovers a known noise variance to within its sampling error.

Hyperparameters are set on the reference library first and *read back* from it (its constraint
transforms round), so both sides see bit-identical values.

Tolerances: ``n * eps * cond(K)`` is the first-order forward-error bound of a Cholesky solve with
the ``n x n`` matrix ``K`` (Higham, Ch. 10); ``SAFETY`` covers the handful of chained solves.
"""

import math

import numpy as np
import pytest
import torch

from bayesense.errors import ConfigError, InsufficientDataError, NonFiniteError, ShapeError
from bayesense.models import (
    GP,
    GPHyper,
    build_params,
    fit_gp,
    grid_inducing,
    log_marginal_likelihood,
    predict,
    predict_with_grad,
)
from bayesense.models.kernels import se_kernel, se_kernel_vec, sq_dist

gpytorch = pytest.importorskip("gpytorch")
pyro = pytest.importorskip("pyro")
pgp = pytest.importorskip("pyro.contrib.gp")

F64 = torch.float64
EPS = torch.finfo(F64).eps
SAFETY = 10.0
JITTER = 1e-6  # our default, added to K_uu's diagonal exactly as Pyro does


def cond(K):
    ev = torch.linalg.eigvalsh(K)
    return float(ev[-1] / ev[0])


def sparse_cond(X, Zu, hyp, kind, jitter):
    """Condition number governing the sparse algebra: max of cond(K_uu + jI) and cond(Sigma_u^-1),
    Sigma_u^-1 = K_uu + K_uf Lambda^-1 K_fu (the two matrices we factorize)."""
    U = Zu.shape[0]
    Kuu = se_kernel(Zu, Zu, hyp.lengthscale, hyp.signal_var) + jitter * torch.eye(U, dtype=F64)
    Kuf = se_kernel(Zu, X, hyp.lengthscale, hyp.signal_var)
    lam = hyp.noise_var.expand(X.shape[0])
    if kind == "fitc":
        lam = lam + hyp.signal_var - (Kuf * torch.linalg.solve(Kuu, Kuf)).sum(0)
    return max(cond(Kuu), cond(Kuu + (Kuf / lam) @ Kuf.T))


def rel_err(a, b):
    """Norm-wise relative error max|a - b| / max|b| (entries of b may cross zero)."""
    return float((a - b).abs().max() / b.abs().max())


def make_data(N, D, E, seed, M=15):
    g = torch.Generator().manual_seed(seed)
    X = torch.rand(N, D, generator=g, dtype=F64) * 4.0 - 2.0
    W = torch.randn(D, E, generator=g, dtype=F64)
    Y = torch.sin(X @ W) + 0.1 * torch.randn(N, E, generator=g, dtype=F64)
    Xs = torch.rand(M, D, generator=g, dtype=F64) * 5.0 - 2.5  # also a little outside the data
    return X, Y, Xs


# ----------------------------------------------------------------------------------------------
# kernels
# ----------------------------------------------------------------------------------------------
def test_kernel_forms_agree_and_match_the_definition():
    g = torch.Generator().manual_seed(0)
    A = torch.randn(5, 3, generator=g, dtype=F64)
    B = torch.randn(4, 3, generator=g, dtype=F64)
    ls = torch.tensor([0.5, 1.0, 2.0], dtype=F64)
    ref = torch.stack([torch.stack([1.7 * torch.exp(-0.5 * (((a - b) / ls) ** 2).sum()) for b in B]) for a in A])
    assert torch.allclose(se_kernel(A, B, ls, torch.tensor(1.7, dtype=F64)), ref, rtol=1e-13, atol=0)
    assert torch.allclose(se_kernel_vec(A, B, ls, 1.7), ref, rtol=1e-14, atol=0)
    assert float(sq_dist(A, A, ls).diagonal().abs().max()) <= 64 * EPS


# ----------------------------------------------------------------------------------------------
# exact GP vs GPyTorch
# ----------------------------------------------------------------------------------------------
class _GPyTorchExact(gpytorch.models.ExactGP):
    def __init__(self, x, y, likelihood, constant_mean, D):
        super().__init__(x, y, likelihood)
        self.mean_module = gpytorch.means.ConstantMean() if constant_mean else gpytorch.means.ZeroMean()
        self.covar_module = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=D))

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def _gpytorch_exact(X, y, ls, sv, nv, const):
    lik = gpytorch.likelihoods.GaussianLikelihood().double()
    model = _GPyTorchExact(X, y, lik, const is not None, X.shape[1]).double()
    model.covar_module.base_kernel.lengthscale = ls
    model.covar_module.outputscale = torch.tensor(sv, dtype=F64)
    lik.noise = torch.tensor(nv, dtype=F64)  # above GPyTorch's noise floor 1e-4
    if const is not None:
        model.mean_module.constant.data.fill_(float(const))
    with torch.no_grad():  # read back what GPyTorch really uses
        back = (model.covar_module.base_kernel.lengthscale.reshape(-1).clone(),
                model.covar_module.outputscale.reshape(()).clone(), lik.noise.reshape(()).clone())
    return model, lik, back


def _gpytorch_exact_outputs(model, lik, X, y, Xs):
    """(log marginal likelihood, mean, latent variance, y variance) from GPyTorch, exact numerics."""
    with (gpytorch.settings.fast_pred_var(False), gpytorch.settings.max_cholesky_size(10**6),
          gpytorch.settings.fast_computations(False, False, False), torch.no_grad()):
        model.train()
        lik.train()
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(lik, model)
        lml = mll(model(X), y) * X.shape[0]  # GPyTorch divides by N
        model.eval()
        lik.eval()
        f = model(Xs)
        yp = lik(f)
        return lml, f.mean, f.variance, yp.variance


@pytest.mark.parametrize("mean", ["zero", "constant"])
@pytest.mark.parametrize("D", [1, 3])
def test_exact_gp_equals_gpytorch(mean, D):
    N, E = 40, 3
    X, Y, Xs = make_data(N, D, E, seed=10 + D)
    ls = torch.linspace(0.6, 1.8, D, dtype=F64)
    sv, nv = 1.7, 0.03
    consts = torch.tensor([0.4, -0.2, 1.1], dtype=F64) if mean == "constant" else None
    lml_total = 0.0
    errs = {}
    for e in range(E):
        model, lik, (ls_b, sv_b, nv_b) = _gpytorch_exact(X, Y[:, e], ls, sv, nv, None if consts is None else consts[e])
        lml_ref, mu_ref, vf_ref, vy_ref = _gpytorch_exact_outputs(model, lik, X, Y[:, e], Xs)
        lml_total = lml_total + lml_ref
        mc = torch.zeros(1, dtype=F64) if consts is None else consts[e : e + 1]
        hyp = GPHyper(ls_b, sv_b, nv_b, mc)
        Ye = Y[:, e : e + 1]
        params = build_params(X, Ye, hyp, "exact")
        mu, vy = predict(params, Xs)
        _, vf = predict(params, Xs, include_noise=False)
        lml = log_marginal_likelihood(X, Ye, hyp, "exact")
        tol = SAFETY * N * EPS * cond(se_kernel(X, X, ls_b, sv_b) + nv_b * torch.eye(N, dtype=F64))
        assert tol <= 1e-8  # the brief's bar; the derived bound is tighter
        errs[e] = (rel_err(mu[:, 0], mu_ref), rel_err(vf[:, 0], vf_ref), rel_err(vy[:, 0], vy_ref),
                   rel_err(lml, lml_ref))
        assert max(errs[e]) <= tol, (errs[e], tol)
    # the multi-output model shares the hyperparameters: its LML is the sum over the columns
    hyp = GPHyper(ls_b, sv_b, nv_b, torch.zeros(E, dtype=F64) if consts is None else consts)
    assert rel_err(log_marginal_likelihood(X, Y, hyp, "exact"), lml_total) <= tol
    mu_all, _ = predict(build_params(X, Y, hyp, "exact"), Xs)
    for e in range(E):
        mu_e, _ = predict(build_params(X, Y[:, e : e + 1], GPHyper(ls_b, sv_b, nv_b, hyp.mean_const[e : e + 1])), Xs)
        assert rel_err(mu_all[:, e], mu_e[:, 0]) <= tol
    print(f"exact vs GPyTorch (mean={mean}, D={D}): max rel diff {max(max(v) for v in errs.values()):.2e}")


# ----------------------------------------------------------------------------------------------
# VFE / FITC vs Pyro (same jitter), VFE vs GPyTorch SGPR (no jitter)
# ----------------------------------------------------------------------------------------------
def _pyro_sparse(X, y, Zu, ls, sv, nv, approx, const):
    pyro.clear_param_store()
    kernel = pgp.kernels.RBF(input_dim=X.shape[1], variance=torch.tensor(sv, dtype=F64), lengthscale=ls.clone())
    mean_fn = None if const is None else (lambda x: torch.full(x.shape[:1], const, dtype=F64))
    gpr = pgp.models.SparseGPRegression(X, y, kernel, Zu.clone(), noise=torch.tensor(nv, dtype=F64),
                                        mean_function=mean_fn, approx=approx, jitter=JITTER)
    with torch.no_grad():
        back = (kernel.lengthscale.detach().clone(), kernel.variance.detach().clone(), gpr.noise.detach().clone())
    return gpr, back


def _pyro_log_density(gpr):
    """log p(y) (FITC) or the collapsed bound (VFE): the model's joint log density.

    With no latent sample sites the ELBO equals it; check that, too. Returns (total, trace factor).
    """
    tr = pyro.poutine.trace(gpr.model).get_trace()
    total = tr.log_prob_sum()
    elbo = -pyro.infer.Trace_ELBO().differentiable_loss(gpr.model, gpr.guide)
    assert torch.allclose(total, elbo, rtol=1e-14, atol=0)
    factor = sum(s["fn"].log_prob(s["value"]) for n, s in tr.nodes.items()
                 if s["type"] == "sample" and n.endswith("trace_term"))
    return total.detach(), torch.as_tensor(factor, dtype=F64).detach()


@pytest.mark.parametrize("approx", ["VFE", "FITC"])
@pytest.mark.parametrize("E,const", [(1, 0.3), (3, None)], ids=["E1-constmean", "E3-zeromean"])
def test_sparse_gp_equals_pyro(approx, E, const):
    N, D, U = 60, 2, 12
    X, Y, Xs = make_data(N, D, E, seed=20 + E)
    g = torch.Generator().manual_seed(21)
    # a perturbed grid: well conditioned, so the round-off bound below is tight enough to catch a
    # jitter mismatch (which would show at ~1e-6 relative)
    Zu = torch.as_tensor(grid_inducing([(-2, 2), (-2, 2)], (4, 3))) + 0.1 * torch.randn(U, D, generator=g, dtype=F64)
    ls = torch.tensor([0.7, 1.3], dtype=F64)
    y_pyro = Y[:, 0].contiguous() if E == 1 else Y.T.contiguous()  # Pyro: (N,) or (E, N)
    gpr, (ls_b, sv_b, nv_b) = _pyro_sparse(X, y_pyro, Zu, ls, 1.7, 0.03, approx, const)
    with torch.no_grad():
        mu_ref, vy_ref = gpr(Xs, full_cov=False, noiseless=False)
        _, vf_ref = gpr(Xs, full_cov=False, noiseless=True)
    mu_ref = mu_ref.reshape(E, -1).T
    vy_ref, vf_ref = vy_ref.reshape(E, -1)[0], vf_ref.reshape(E, -1)[0]  # shared over outputs
    lml_ref, trace_factor = _pyro_log_density(gpr)

    hyp = GPHyper(ls_b, sv_b, nv_b, torch.full((E,), 0.0 if const is None else const, dtype=F64))
    kind = approx.lower()
    params = build_params(X, Y, hyp, kind, Zu)
    mu, vy = predict(params, Xs)
    _, vf = predict(params, Xs, include_noise=False)
    lml = log_marginal_likelihood(X, Y, hyp, kind, Zu)
    if kind == "vfe" and E > 1:
        # Pyro adds the trace term -tr(K_ff - Q_ff) / (2 sigma^2) once for a batch of E outputs;
        # the bound for E independent outputs has it E times.
        assert float(trace_factor) < 0
        lml_ref = lml_ref + (E - 1) * trace_factor

    tol = SAFETY * U * EPS * sparse_cond(X, Zu, hyp, kind, JITTER)
    errs = (rel_err(mu, mu_ref), rel_err(vf[:, 0], vf_ref), rel_err(vy[:, 0], vy_ref), rel_err(lml, lml_ref))
    print(f"{approx} vs Pyro (E={E}): max rel diff {max(errs):.2e} (tol {tol:.1e})")
    assert max(errs) <= tol, (errs, tol)


class _GPyTorchSGPR(gpytorch.models.ExactGP):
    def __init__(self, x, y, likelihood, Zu):
        super().__init__(x, y, likelihood)
        self.mean_module = gpytorch.means.ZeroMean()
        self.base = gpytorch.kernels.ScaleKernel(gpytorch.kernels.RBFKernel(ard_num_dims=x.shape[1]))
        self.covar_module = gpytorch.kernels.InducingPointKernel(self.base, inducing_points=Zu.clone(),
                                                                 likelihood=likelihood)

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def test_vfe_equals_gpytorch_sgpr():
    """GPyTorch's SGPR: same collapsed bound (its trace term is an added loss term), same mean.

    With its diagonal correction off, GPyTorch predicts the DTC variance, which lacks VFE's
    ``k(z,z) - q(z,z)``; we add it back. GPyTorch adds no jitter, so we use ``jitter=0``.
    """
    N, D, U = 60, 2, 12
    X, Y, Xs = make_data(N, D, 1, seed=30)
    Zu = torch.as_tensor(grid_inducing([(-2, 2), (-2, 2)], (4, 3)))
    lik = gpytorch.likelihoods.GaussianLikelihood().double()
    model = _GPyTorchSGPR(X, Y[:, 0], lik, Zu).double()
    model.base.base_kernel.lengthscale = torch.tensor([0.7, 1.3], dtype=F64)
    model.base.outputscale = torch.tensor(1.7, dtype=F64)
    lik.noise = torch.tensor(0.03, dtype=F64)
    with (torch.no_grad(), gpytorch.settings.fast_pred_var(False), gpytorch.settings.max_cholesky_size(10**6),
          gpytorch.settings.sgpr_diagonal_correction(False)):
        hyp = GPHyper(model.base.base_kernel.lengthscale.reshape(-1).clone(),
                      model.base.outputscale.reshape(()).clone(), lik.noise.reshape(()).clone(),
                      torch.zeros(1, dtype=F64))
        model.train()
        lik.train()
        bound_ref = gpytorch.mlls.ExactMarginalLogLikelihood(lik, model)(model(X), Y[:, 0]) * N
        model.eval()
        lik.eval()
        f = model(Xs)
        mu_ref, vdtc_ref = f.mean, f.variance
    bound = log_marginal_likelihood(X, Y, hyp, "vfe", Zu, jitter=0.0)
    params = build_params(X, Y, hyp, "vfe", Zu, jitter=0.0)
    mu, vf = predict(params, Xs, include_noise=False)
    Kuu = se_kernel(Zu, Zu, hyp.lengthscale, hyp.signal_var)
    Kus = se_kernel(Zu, Xs, hyp.lengthscale, hyp.signal_var)
    qss = (Kus * torch.linalg.solve(Kuu, Kus)).sum(0)
    vdtc = vf[:, 0] - (hyp.signal_var - qss)
    tol = SAFETY * U * EPS * sparse_cond(X, Zu, hyp, "vfe", 0.0)
    # the DTC variance is a difference of O(signal_var) terms: compare on that scale
    errs = (rel_err(bound, bound_ref), rel_err(mu[:, 0], mu_ref),
            float((vdtc - vdtc_ref).abs().max() / hyp.signal_var))
    print(f"VFE vs GPyTorch SGPR: max rel diff {max(errs):.2e} (tol {tol:.1e})")
    assert max(errs) <= tol, (errs, tol)


@pytest.mark.parametrize("kind", ["vfe", "fitc"])
def test_sparse_gp_with_inducing_at_the_data_is_the_exact_gp(kind):
    """Z_u = X makes Q_ff = K (K + jI)^-1 K = K - jI + O(j^2): VFE is the exact GP with the noise lowered
    by j, plus the trace term -tr(K - Q) / (2 s2) ~ -N j / (2 s2) per output; FITC's Lambda adds the j
    back. First-order tolerances (factor 2 for the neglected O(j^2) and round-off):
    LML: 2 j (|dLML/ds2| + E N / (2 s2)); mean: 2 j (|dm/ds2| + |K^-1 k_*| |(K + s2 I)^-1 y|);
    variance: 2 j (|dv/ds2| + |K^-1 k_*|^2); the |K^-1 k_*| terms come from
    k_*^T (K + jI)^-1 = k_*^T K^-1 - j k_*^T K^-2 + O(j^2).
    """
    N, E = 15, 2
    X = torch.linspace(-2, 2, N, dtype=F64).unsqueeze(-1)
    Y = torch.cat([torch.sin(2 * X), torch.cos(X)], 1)
    Xs = torch.linspace(-2.5, 2.5, 11, dtype=F64).unsqueeze(-1)
    ls, sv = torch.tensor([0.8], dtype=F64), torch.tensor(1.0, dtype=F64)
    nv = torch.tensor(0.05, dtype=F64, requires_grad=True)
    hyp = GPHyper(ls, sv, nv, torch.zeros(E, dtype=F64))
    exact = log_marginal_likelihood(X, Y, hyp, "exact")
    (dlml,) = torch.autograd.grad(exact, nv)
    # exact predictions written out, differentiable in the noise
    K, ks = se_kernel(X, X, ls, sv), se_kernel(X, Xs, ls, sv)  # (N, N), (N, M)
    Kn = K + nv * torch.eye(N, dtype=F64)
    m_ex = ks.T @ torch.linalg.solve(Kn, Y)  # (M, E)
    v_ex = sv - (ks * torch.linalg.solve(Kn, ks)).sum(0) + nv  # (M,)
    dm = torch.autograd.functional.jacobian(  # d mean / d s2, (M, E)
        lambda s: ks.T @ torch.linalg.solve(K + s * torch.eye(N, dtype=F64), Y), nv.detach())
    dv = torch.autograd.functional.jacobian(
        lambda s: sv - (ks * torch.linalg.solve(K + s * torch.eye(N, dtype=F64), ks)).sum(0) + s, nv.detach())
    kinv_ks = (torch.linalg.solve(K, ks) ** 2).sum(0)  # |K^-1 k_*|^2, (M,)
    alpha = torch.linalg.solve(Kn.detach(), Y).norm(dim=0)  # |(K + s2 I)^-1 y_e|, (E,)

    sparse = log_marginal_likelihood(X, Y, hyp, kind, X, jitter=JITTER).detach()
    tol = 2 * JITTER * (float(dlml.abs()) + E * N / (2 * float(nv.detach())))
    d_lml = abs(float(sparse - exact.detach()))
    ps = build_params(X, Y, hyp, kind, X, jitter=JITTER)
    ms, vs = predict(ps, Xs)
    d_m, d_v = (ms - m_ex.detach()).abs(), (vs[:, 0] - v_ex.detach()).abs()
    print(f"{kind} at Z_u = X: LML {d_lml:.1e} (tol {tol:.1e}), mean {float(d_m.max()):.1e}, "
          f"var {float(d_v.max()):.1e}")
    assert d_lml <= tol
    assert bool((d_m <= 2 * JITTER * (dm.abs() + kinv_ks.sqrt()[:, None] * alpha) + 1e-12).all())
    assert bool((d_v <= 2 * JITTER * (dv.abs() + kinv_ks) + 1e-12).all())


def test_vfe_bound_is_below_the_exact_lml_and_fitc_differs():
    X, Y, _ = make_data(50, 2, 2, seed=40)
    hyp = GPHyper.create([0.9, 1.1], 1.2, 0.05, num_outputs=2)
    Zu = X[:8]
    exact = log_marginal_likelihood(X, Y, hyp, "exact")
    vfe = log_marginal_likelihood(X, Y, hyp, "vfe", Zu)
    fitc = log_marginal_likelihood(X, Y, hyp, "fitc", Zu)
    assert float(vfe) < float(exact)  # Titsias (2009): a lower bound
    assert abs(float(fitc - vfe)) > 1.0


# ----------------------------------------------------------------------------------------------
# prediction API
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["exact", "vfe", "fitc"])
def test_predict_with_grad_matches_autograd(kind):
    X, Y, Xs = make_data(30, 3, 2, seed=50, M=4)
    hyp = GPHyper.create([0.9, 1.1, 1.5], 1.2, 0.05, mean_const=[0.3, -0.1])
    params = build_params(X, Y, hyp, kind, X[:10])
    mean, jac, var = predict_with_grad(params, Xs)
    m_ref, v_ref = predict(params, Xs)
    assert torch.allclose(mean, m_ref, rtol=1e-13, atol=1e-14) and torch.allclose(var, v_ref[:, 0], rtol=1e-13)
    for i in range(Xs.shape[0]):
        J = torch.autograd.functional.jacobian(lambda z: predict(params, z)[0], Xs[i])
        assert torch.allclose(jac[i], J, rtol=1e-10, atol=1e-12)
    gp = GP(params)
    m1, j1, v1 = gp.predict_with_grad(Xs[0].numpy())
    assert torch.allclose(j1, jac[0], rtol=1e-14, atol=1e-15)


def test_predict_shapes_and_single_point():
    X, Y, Xs = make_data(20, 2, 3, seed=51)
    gp = GP(build_params(X, Y, GPHyper.create([1.0, 1.0], 1.0, 0.1, num_outputs=3)))
    m, v = gp.predict(Xs)
    assert m.shape == v.shape == (Xs.shape[0], 3)
    assert torch.equal(v[:, 0], v[:, 2])  # one variance shared by the outputs
    m1, v1 = gp.predict(Xs[0])
    assert m1.shape == (3,) and torch.allclose(m1, m[0], rtol=1e-14)
    mb, _ = gp.predict(Xs.reshape(3, 5, 2))
    assert mb.shape == (3, 5, 3)
    _, vf = gp.predict(Xs, include_noise=False)
    assert torch.allclose(v - vf, gp.params.noise_var.expand_as(v), rtol=1e-12)
    assert gp.input_dim == 2 and gp.output_dim == 3 and gp.kind == "exact" and "exact" in repr(gp)
    with pytest.raises(ShapeError, match="D=2"):
        gp.predict(torch.zeros(4, 3, dtype=F64))


def test_y_of_shape_n_is_one_output():
    X, Y, Xs = make_data(25, 2, 1, seed=52)
    hyp = GPHyper.create([1.0, 0.7], 1.0, 0.1)
    for kind in ("exact", "vfe", "fitc"):
        a = build_params(X, Y, hyp, kind, X[:6])
        b = build_params(X, Y[:, 0], hyp, kind, X[:6])
        assert torch.equal(a.beta, b.beta) and torch.equal(a.B, b.B)
        assert torch.equal(log_marginal_likelihood(X, Y, hyp, kind, X[:6]),
                           log_marginal_likelihood(X, Y[:, 0], hyp, kind, X[:6]))
    g1 = fit_gp(X, Y[:, 0], "exact", max_rounds=2)
    g2 = fit_gp(X, Y, "exact", max_rounds=2)
    assert g1.output_dim == 1 and torch.equal(g1.params.beta, g2.params.beta)


def test_numpy_and_torch_inputs_give_identical_fits():
    X, Y, Xs = make_data(30, 2, 2, seed=53)
    for kind in ("exact", "fitc"):
        sparse = {} if kind == "exact" else {"num_inducing": 8}
        a = fit_gp(X, Y, kind, max_rounds=3, seed=1, **sparse)
        b = fit_gp(X.numpy(), Y.numpy(), kind, max_rounds=3, seed=1, **sparse)
        for name in ("support", "beta", "B", "lengthscale", "signal_var", "noise_var", "mean_const"):
            assert torch.equal(getattr(a.params, name), getattr(b.params, name)), name
        assert torch.equal(a.predict(Xs)[0], b.predict(Xs.numpy())[0])


# ----------------------------------------------------------------------------------------------
# fitting
# ----------------------------------------------------------------------------------------------
def _noisy_problem(N, Nv, nv, seed):
    def f(X):
        return torch.cat([torch.sin(1.5 * X[:, :1]) + 0.5 * torch.cos(X[:, 1:2]),
                          0.7 * torch.cos(X[:, :1] + X[:, 1:2])], 1)

    g = torch.Generator().manual_seed(seed)
    X = torch.rand(N, 2, generator=g, dtype=F64) * 4 - 2
    Xv = torch.rand(Nv, 2, generator=g, dtype=F64) * 4 - 2
    Y = f(X) + nv**0.5 * torch.randn(N, 2, generator=g, dtype=F64)
    Yv = f(Xv) + nv**0.5 * torch.randn(Nv, 2, generator=g, dtype=F64)
    return X, Y, Xv, Yv


def _valid_nll(gp, Xv, Yv):
    m, v = gp.predict(Xv)
    return float(0.5 * (torch.log(2 * math.pi * v) + (Yv - m) ** 2 / v).mean())


@pytest.mark.parametrize("kind", ["exact", "vfe", "fitc"])
def test_fit_recovers_the_noise_variance_and_improves_the_lml(kind):
    N, E, nv = 200, 2, 0.04
    X, Y, Xv, Yv = _noisy_problem(N, 50, nv, seed=0)
    Zu = torch.as_tensor(grid_inducing([(-2, 2), (-2, 2)], (4, 4))) if kind != "exact" else None
    init = GPHyper(X.std(0), Y.var(), 0.1 * Y.var(), Y.mean(0))
    gp = fit_gp(X, Y, kind, inducing_init=Zu, validation=(Xv, Yv), init_hyper=init, mean="constant")
    # ML estimate of a noise variance from N*E residuals has relative standard error sqrt(2/(N E))
    se = math.sqrt(2.0 / (N * E))
    rel = float(gp.hyper.noise_var) / nv - 1.0
    print(f"fit {kind}: noise rel. error {rel:+.3f} (SE {se:.3f})")
    assert abs(rel) <= 4 * se
    Zfit = None if kind == "exact" else gp.params.support
    lml_fit = log_marginal_likelihood(X, Y, gp.hyper, kind, Zfit)
    lml_init = log_marginal_likelihood(X, Y, init, kind, Zu)
    assert float(lml_fit) >= float(lml_init)
    assert gp.report.final_objective == pytest.approx(-float(lml_fit) / (N * E), rel=1e-12)
    # the returned parameters are build_params at the returned hyperparameters
    again = build_params(X, Y, gp.hyper, kind, Zfit)
    assert torch.allclose(again.beta, gp.params.beta, rtol=1e-12, atol=1e-12)
    if kind != "exact":
        assert gp.params.num_support == 16


@pytest.mark.parametrize("kind", ["exact", "fitc"])
def test_fit_report_fields_and_early_stopping(kind):
    N, Nv = 120, 40
    X, Y, Xv, Yv = _noisy_problem(N, Nv, 0.04, seed=1)
    sparse = {} if kind == "exact" else {"num_inducing": 12}
    gp = fit_gp(X, Y, kind, validation=(Xv, Yv), patience=1, iters_per_round=3, max_rounds=30, **sparse)
    r = gp.report
    assert (r.kind, r.num_train, r.num_valid) == (kind, N, Nv)
    assert r.seconds > 0 and len(r.history) >= 1
    phases = ["hyperparameters"] + (["pseudo-inputs"] if kind != "exact" else [])
    assert [h["phase"] for h in r.history if h["round"] == 0] == phases
    for h in r.history:
        assert math.isfinite(h["objective"]) and math.isfinite(h["valid_nll"])
    nlls = [h["valid_nll"] for h in r.history]
    assert r.best_valid_nll in nlls and r.best_valid_nll <= min(nlls) + 1e-6
    # the returned model is the best-on-validation snapshot ...
    assert _valid_nll(gp, Xv, Yv) == pytest.approx(r.best_valid_nll, rel=1e-10)
    best = next(h for h in r.history if h["valid_nll"] == r.best_valid_nll)
    # ... and the objective logged with that round belongs to those parameters
    assert r.final_objective == pytest.approx(best["objective"], rel=1e-10)
    assert r.stopped_early  # patience=1 on a 30-round budget stops on the first non-improving round
    last = r.history[-1]
    assert last["valid_nll"] >= r.best_valid_nll - 1e-6 and len(r.history) < 30 * len(phases)


def test_fit_without_validation_and_with_a_random_split():
    X, Y, _, _ = _noisy_problem(15, 1, 0.04, seed=2)
    r = fit_gp(X, Y, "exact", max_rounds=3).report  # N < 20: no split
    assert (r.num_train, r.num_valid, r.best_valid_nll, r.stopped_early) == (15, 0, None, False)
    assert all("valid_nll" not in h for h in r.history)
    X, Y, _, _ = _noisy_problem(100, 1, 0.04, seed=3)
    gp = fit_gp(X, Y, "vfe", num_inducing=10, valid_fraction=0.2, max_rounds=2, seed=4)
    assert (gp.report.num_train, gp.report.num_valid) == (80, 20)
    calls = []
    fit_gp(X, Y, "exact", max_rounds=2, progress=lambda *a: calls.append(a))
    assert calls and calls[0][0] == "hyperparameters" and calls[0][2] == 2


def test_fit_respects_the_time_budget():
    X, Y, _, _ = _noisy_problem(100, 1, 0.04, seed=5)
    gp = fit_gp(X, Y, "fitc", num_inducing=10, max_seconds=0.0, max_rounds=50)
    assert len(gp.report.history) == 1 and gp.report.final_objective is not None


# ----------------------------------------------------------------------------------------------
# input validation
# ----------------------------------------------------------------------------------------------
def test_more_inducing_points_than_data_is_insufficient_data():
    X, Y, _ = make_data(10, 2, 1, seed=60)
    with pytest.raises(InsufficientDataError):
        fit_gp(X, Y, "vfe", num_inducing=11)
    with pytest.raises(InsufficientDataError):
        fit_gp(X, Y, "fitc", inducing_init=torch.zeros(11, 2, dtype=F64))
    with pytest.raises(InsufficientDataError):
        fit_gp(X[:1], Y[:1], "exact")


@pytest.mark.parametrize("where", ["X", "Y"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_nonfinite_data_is_rejected(where, bad):
    X, Y, _ = make_data(12, 2, 2, seed=61)
    (X if where == "X" else Y)[3, 1] = bad
    hyp = GPHyper.create([1.0, 1.0], 1.0, 0.1, num_outputs=2)
    with pytest.raises(NonFiniteError, match=where):
        fit_gp(X, Y)
    with pytest.raises(NonFiniteError):
        build_params(X, Y, hyp)
    with pytest.raises(NonFiniteError):
        log_marginal_likelihood(X.numpy(), Y.numpy(), hyp, "vfe", torch.zeros(2, 2, dtype=F64))


@pytest.mark.parametrize(
    "X,Y,err",
    [
        (np.zeros((5, 2, 2)), np.zeros((5, 1)), ShapeError),
        (np.zeros((5, 2)), np.zeros((5, 1, 1)), ShapeError),
        (np.zeros((5, 2)), np.zeros((4, 1)), ShapeError),
        (np.zeros((0, 2)), np.zeros((0, 1)), InsufficientDataError),
        (np.zeros((5, 0)), np.zeros((5, 1)), InsufficientDataError),
        (np.zeros((5, 2)), np.zeros((5, 0)), InsufficientDataError),
        ([["a", "b"]] * 5, np.zeros(5), ShapeError),
    ],
    ids=["X-3d", "Y-3d", "rows", "empty", "no-inputs", "no-outputs", "strings"],
)
def test_bad_shapes_are_rejected(X, Y, err):
    hyp = GPHyper.create([1.0, 1.0], 1.0, 0.1)
    with pytest.raises(err):
        fit_gp(X, Y)
    with pytest.raises(err):
        build_params(X, Y, hyp)


def test_bad_options_are_rejected():
    X, Y, _ = make_data(25, 2, 1, seed=62)
    hyp = GPHyper.create([1.0, 1.0], 1.0, 0.1)
    with pytest.raises(ConfigError):
        fit_gp(X, Y, "sor")
    with pytest.raises(ConfigError):
        fit_gp(X, Y, mean="linear")
    with pytest.raises(ConfigError):
        build_params(X, Y, hyp, "sor")
    with pytest.raises(ConfigError):
        log_marginal_likelihood(X, Y, hyp, "sor")
    with pytest.raises(ShapeError):
        fit_gp(X, Y, "vfe", inducing_init=torch.zeros(5, 3, dtype=F64))
    with pytest.raises(ShapeError):
        fit_gp(X, Y, "vfe", num_inducing=4, inducing_init=torch.zeros(5, 2, dtype=F64))
    with pytest.raises(NonFiniteError):
        fit_gp(X, Y, "vfe", inducing_init=torch.full((5, 2), float("nan"), dtype=F64))
    with pytest.raises(ShapeError):
        fit_gp(X, Y, validation=(np.zeros((5, 3)), np.zeros(5)))


def test_grid_inducing():
    Z = grid_inducing([(0.0, 1.0), (-1.0, 1.0)], (2, 3))
    assert Z.shape == (6, 2)
    assert np.array_equal(Z[:3], [[0.0, -1.0], [0.0, 0.0], [0.0, 1.0]])
    assert np.array_equal(Z[3:, 0], [1.0, 1.0, 1.0])
