"""Bad-input handling of the engine: the Gaussian type, the filters and the GP models.

Each case hands a public entry point an input the engine probe found mishandled (an untyped
exception from the internals, a silent NaN, or a silently accepted wrong input) and asserts the
typed error bayesense promises (:mod:`bayesense.errors`) and a key phrase of its message. The pure
per-step functions (``step``, ``pf_step``, ``predict``, ``update``) check only types and shapes (a few
µs; tests/test_filters_bad_input.py), not values: the sequence and streaming entry points validate
the values once.
"""

from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest
import torch

from bayesense.errors import (
    ConfigError,
    InsufficientDataError,
    ModelFileError,
    NonFiniteError,
    NotPSDError,
    OutOfDomainError,
    OutputPathError,
    ShapeError,
)
from bayesense.filters import (
    AdditiveNoise,
    ExactMoments,
    GaussianFilter,
    GPConditional,
    Linearized,
    ParticleBelief,
    ParticleFilter,
    StateSpaceModel,
    Unscented,
    counts_to_indices,
    gaussian_log_likelihood,
    linear_gaussian,
    multinomial,
    offspring_counts,
    pf_run,
    repair_covariance,
    residual,
    run,
    stratified,
    systematic,
)
from bayesense.gaussian import Gaussian, check_psd, cholesky
from bayesense.io import write_bundle
from bayesense.models import GP, GPHyper, build_params, grid_inducing, load, log_marginal_likelihood, save
from bayesense.models import fit_gp as _fit_gp
from bayesense.models import predict_with_grad as module_predict_with_grad
from bayesense.models.baselines import sliding_windows

F64 = torch.float64
NAN, INF = float("nan"), float("inf")
EYE2 = torch.eye(2, dtype=F64)


def T(x):
    return torch.tensor(x, dtype=F64)


def gen():
    return torch.Generator().manual_seed(0)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    X = rng.uniform(-2, 2, (30, 2))
    return X, np.sin(X[:, :1]) + 0.05 * rng.standard_normal((30, 1))


@pytest.fixture(scope="module")
def gp(data):
    X, Y = data
    hyp = GPHyper.create([1.0, 1.0], 1.0, 0.01)
    return GP(build_params(X, Y, hyp), hyp, meta={"experiment": "test"})


@pytest.fixture(scope="module")
def lin():
    """x_t = F x_{t-1} + G u_t + noise (one input), y_t = x_0 + noise."""
    return StateSpaceModel(linear_gaussian([[0.9, 0.1], [0.0, 0.95]], np.diag([1e-2, 2e-2]), control_matrix=[[0.1], [0.0]]),
                           linear_gaussian([[1.0, 0.0]], [[0.05]]))


@pytest.fixture(scope="module")
def prior():
    return Gaussian.create([0.0, 1.0], np.eye(2))


@pytest.fixture(scope="module")
def pb(prior):
    return ParticleBelief.from_gaussian(prior, 20, gen())


YS, US = torch.zeros(5, 1, dtype=F64), torch.zeros(5, 1, dtype=F64)


def fit_gp(X, Y, **kw):
    return _fit_gp(X, Y, max_rounds=kw.pop("max_rounds", 1), iters_per_round=kw.pop("iters_per_round", 2), **kw)


# ------------------------------------------------------------------------------------------------
# the Gaussian type
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("mean, cov, phrase", [
    (np.zeros(2), np.eye(2), "torch tensors"),
    ([0.0, 0.0], [[1.0, 0.0], [0.0, 1.0]], "torch tensors"),
    (None, None, "torch tensors"),
    (torch.zeros(2), EYE2, "floating-point dtype"),
    (torch.zeros(2, dtype=torch.long), torch.eye(2, dtype=torch.long), "floating-point dtype"),
    (torch.zeros(3, 2, dtype=F64), EYE2.expand(4, 2, 2), "do not broadcast"),
])
def test_gaussian_refuses_non_tensors_mixed_dtypes_and_mismatched_batches(mean, cov, phrase):
    with pytest.raises(ShapeError, match=phrase):
        Gaussian(mean, cov)


def test_gaussian_keeps_broadcastable_batches_and_create_refuses_an_empty_belief():
    assert Gaussian(torch.zeros(4, 2, dtype=F64), EYE2).batch_shape == (4,)
    with pytest.raises(ShapeError, match="at least one dimension"):
        Gaussian.create([], np.zeros((0, 0)))
    with pytest.raises(ShapeError, match="do not broadcast"):
        Gaussian.create(np.zeros((3, 2)), np.stack([np.eye(2)] * 4))


@pytest.mark.parametrize("cov, phrase", [(T([1.0, 2.0]), "square"), (torch.zeros(0, 0, dtype=F64), "empty"),
                                         (np.eye(2), "torch tensor")])
def test_check_psd_refuses_vectors_empty_and_numpy(cov, phrase):
    with pytest.raises(ShapeError, match=phrase):
        check_psd(cov)


def test_log_prob_checks_x():
    g = Gaussian.create([0.0, 0.0], np.eye(2))
    with pytest.raises(ShapeError, match="must end in D=2"):
        g.log_prob(torch.zeros(3, dtype=F64))
    with pytest.raises(NonFiniteError, match="x holds"):
        g.log_prob(T([NAN, 0.0]))
    assert float(g.log_prob(np.zeros(2))) == float(g.log_prob(torch.zeros(2, dtype=F64)))  # numpy now converts


@pytest.mark.parametrize("n", [-1, 1.5, "3", True])
def test_sample_refuses_bad_counts(n):
    with pytest.raises(ConfigError, match="integer >= 0"):
        Gaussian.create([0.0], [[1.0]]).sample(n, gen())


def test_sample_refuses_a_missing_generator():
    with pytest.raises(ConfigError, match="torch.Generator"):
        Gaussian.create([0.0], [[1.0]]).sample(3, None)


@pytest.mark.parametrize("A", [torch.ones(2, 3, dtype=F64), T([1.0, 2.0]), torch.eye(2, dtype=torch.long), np.eye(2)])
def test_cholesky_refuses_non_matrices(A):
    with pytest.raises(ShapeError, match=r"floating-point tensor \(\*batch, n, n\)"):
        cholesky(A)


# ------------------------------------------------------------------------------------------------
# Gaussian filter entry points (run, GaussianFilter)
# ------------------------------------------------------------------------------------------------
def test_run_and_streaming_refuse_a_prior_that_is_not_a_gaussian(lin):
    with pytest.raises(ConfigError, match="prior must be a bayesense.gaussian.Gaussian"):
        run(None, lin, YS, US, moments=Linearized())
    with pytest.raises(ConfigError, match="prior must be a bayesense.gaussian.Gaussian"):
        GaussianFilter(lin, None, moments=Linearized())


@pytest.mark.parametrize("cov", [T([[1.0, 2.0], [2.0, 1.0]]), T([[1.0, 0.9], [0.0, 1.0]])])
def test_run_and_streaming_refuse_a_prior_covariance_that_is_not_psd(lin, cov):
    bad = Gaussian(torch.zeros(2, dtype=F64), cov)  # the dataclass itself checks shapes only
    with pytest.raises(NotPSDError, match="prior covariance"):
        run(bad, lin, YS, US, moments=Linearized())
    with pytest.raises(NotPSDError, match="prior covariance"):
        GaussianFilter(lin, bad, moments=Unscented())


def test_streaming_reset_checks_the_new_prior(lin, prior):
    gf = GaussianFilter(lin, prior, moments=Linearized())
    with pytest.raises(NonFiniteError, match="prior mean"):
        gf.reset(Gaussian(T([NAN, 0.0]), EYE2))
    with pytest.raises(ConfigError, match="prior must be"):
        gf.reset(None)


@pytest.mark.parametrize("moments", [None, "ekf", (Linearized(),) * 3])
def test_run_refuses_something_that_is_not_a_moment_strategy(lin, prior, moments):
    with pytest.raises(ConfigError, match="moments must be a strategy"):
        run(prior, lin, YS, US, moments=moments)


def test_run_and_streaming_refuse_inputs_the_model_does_not_read(lin, prior):
    with pytest.raises(ShapeError, match="reads inputs of 1 component"):
        run(prior, lin, YS, torch.zeros(5, 3, dtype=F64), moments=Linearized())
    with pytest.raises(ShapeError, match="inputs are required"):
        run(prior, lin, YS, None, moments=Linearized())
    with pytest.raises(ShapeError, match="reads inputs of 1 component"):
        GaussianFilter(lin, prior, moments=Linearized()).step(torch.zeros(3, dtype=F64), YS[0])
    # the streaming filters check each input size once: a valid size first, then a wrong one, is
    # still refused (every time), and the valid size keeps working; same for the particle filter
    for f in (GaussianFilter(lin, prior, moments=Linearized()),
              ParticleFilter(lin, ParticleBelief.from_gaussian(prior, 20, gen()), generator=gen())):
        f.step(US[0], YS[0])
        for _ in range(2):
            with pytest.raises(ShapeError, match="reads inputs of 1 component"):
                f.step(torch.zeros(3, dtype=F64), YS[0])
        f.step(US[0], YS[0])
        assert f.t == 2


def test_a_gp_conditional_refuses_inputs_without_the_components_it_reads(gp):
    m = StateSpaceModel(GPConditional(gp, 1, [0], [3]), linear_gaussian([[1.0]], [[0.05]]))
    p1 = Gaussian.create([0.0], [[1.0]])
    with pytest.raises(ShapeError, match=r"reads input components \[3\], but the inputs have only 1"):
        run(p1, m, YS, US, moments=Linearized())  # was: silently read an empty slice
    with pytest.raises(ShapeError, match="inputs are required"):
        GaussianFilter(m, p1, moments=Linearized()).step(None, YS[0])


def test_streaming_step_refuses_batches_that_do_not_match_the_belief(lin):
    b3 = Gaussian(torch.zeros(3, 2, dtype=F64), EYE2.expand(3, 2, 2))
    gf = GaussianFilter(lin, b3, moments=Linearized())
    with pytest.raises(ShapeError, match="y batch shape"):
        gf.step(torch.zeros(3, 1, dtype=F64), torch.zeros(4, 1, dtype=F64))
    with pytest.raises(ShapeError, match="inputs batch shape"):
        gf.step(torch.zeros(4, 1, dtype=F64), torch.zeros(3, 1, dtype=F64))
    with pytest.raises(ShapeError, match="scalar"):
        gf.step(torch.tensor(0.0, dtype=F64), torch.zeros(3, 1, dtype=F64))
    gf.step(torch.zeros(3, 1, dtype=F64), torch.zeros(1, dtype=F64))  # broadcasting still works


def test_a_prior_of_another_dtype_than_the_model_is_named(lin):
    p32 = Gaussian.create([0.0, 1.0], np.eye(2), dtype=torch.float32)
    with pytest.raises(ShapeError, match="prior mean and covariance have dtype torch.float32 but the model.s "
                                         "transition computes in torch.float64"):
        run(p32, lin, YS, US, moments=Linearized())
    with pytest.raises(ShapeError, match="torch.float32"):
        GaussianFilter(lin, p32, moments=Linearized())


@pytest.mark.parametrize("kw", [dict(alpha="a"), dict(beta=NAN), dict(kappa=INF), dict(alpha=True)])
def test_unscented_refuses_non_numbers(kw):
    with pytest.raises(ConfigError, match="must be a finite number"):
        Unscented(**kw)


def test_repair_covariance_refuses_nan_and_non_matrices():
    with pytest.raises(NonFiniteError, match="covariance to repair"):
        repair_covariance(T([[NAN, 0.0], [0.0, 1.0]]))
    for bad in (T([1.0, 2.0]), np.eye(2)):
        with pytest.raises(ShapeError, match=r"\(\*b, n, n\)"):
            repair_covariance(bad)


def test_gaussian_log_likelihood_refuses_mismatched_sizes():
    with pytest.raises(ShapeError, match="with one m"):
        gaussian_log_likelihood(T([0.0, 1.0]), T([0.0]), T([[1.0]]))


# ------------------------------------------------------------------------------------------------
# state-space model building blocks
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kw, phrase", [
    (dict(dim=0, mean_fn=lambda x, u: x, noise=torch.zeros(0, 0, dtype=F64)), "dim must be an integer >= 1"),
    (dict(dim=-1, mean_fn=lambda x, u: x, noise=lambda x, u: None), "dim must be an integer >= 1"),
    (dict(dim=1.5, mean_fn=lambda x, u: x, noise=lambda x, u: None), "dim must be an integer >= 1"),
    (dict(dim="2", mean_fn=lambda x, u: x, noise=EYE2), "dim must be an integer >= 1"),
    (dict(dim=1, mean_fn=3, noise=torch.eye(1, dtype=F64)), "mean_fn must be callable"),
    (dict(dim=1, mean_fn=lambda x, u: x, noise=None), "needs a noise covariance"),
    (dict(dim=1, mean_fn=lambda x, u: x, noise=torch.eye(1, dtype=F64), num_inputs=-1), "num_inputs"),
])
def test_additive_noise_refuses_bad_construction(kw, phrase):
    with pytest.raises(ConfigError, match=phrase):
        AdditiveNoise(**kw)


def test_linear_gaussian_refuses_an_empty_matrix():
    with pytest.raises(ShapeError, match="non-empty matrix"):
        linear_gaussian(np.zeros((0, 2)), np.zeros((0, 0)))


@pytest.mark.parametrize("args, kw, err, phrase", [
    (("gp", 2, [0, 1]), {}, ConfigError, "fitted bayesense.models.GP"),
    ((None, 0, [], [0, 1]), {}, ConfigError, "state_dim must be an integer >= 1"),
    ((None, -1, [], [0, 1]), {}, ConfigError, "state_dim must be an integer >= 1"),
    ((None, 1.5, [0, 1]), {}, ConfigError, "state_dim must be an integer >= 1"),
    ((None, 2, "01"), {}, ConfigError, "state_inputs must be a sequence of integer"),
    ((None, 2, [0.5, 1]), {}, ConfigError, "state_inputs must be a sequence of integer"),
    ((None, 1, [0], [-1]), {}, ShapeError, "indices >= 0"),
])
def test_gp_conditional_refuses_bad_construction(gp, args, kw, err, phrase):
    args = tuple(gp if a is None else a for a in args[:1]) + args[1:]
    with pytest.raises(err, match=phrase):
        GPConditional(*args, **kw)


# ------------------------------------------------------------------------------------------------
# particle beliefs and the particle filter
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("x, lw, phrase", [
    (np.zeros((5, 2)), np.zeros(5), "torch tensors"),
    (None, None, "torch tensors"),
    (torch.zeros(0, 2, dtype=F64), torch.zeros(0, dtype=F64), "at least one particle"),
    (torch.zeros(5, 2, dtype=torch.long), torch.zeros(5, dtype=F64), "floating-point dtype"),
    (torch.zeros(5, 2), torch.zeros(5, dtype=F64), "floating-point dtype"),
])
def test_particle_belief_refuses_bad_tensors(x, lw, phrase):
    with pytest.raises(ShapeError, match=phrase):
        ParticleBelief(x, lw)


@pytest.mark.parametrize("x", [torch.zeros(0, 2, dtype=F64), torch.zeros(5, dtype=F64), np.zeros((5, 2)),
                               torch.zeros(5, 2, dtype=torch.long)])
def test_uniform_particles_refuse_bad_tensors(x):
    with pytest.raises(ShapeError, match="particles must be"):
        ParticleBelief.uniform(x)


@pytest.mark.parametrize("n", [2.7, "10", True, NAN, 0, -5])
def test_from_gaussian_refuses_bad_particle_counts(prior, n):
    with pytest.raises(ConfigError, match="num_particles must be an integer >= 1"):
        ParticleBelief.from_gaussian(prior, n, gen())


def test_from_gaussian_checks_belief_and_generator(prior):
    with pytest.raises(ConfigError, match="torch.Generator"):
        ParticleBelief.from_gaussian(prior, 10, None)
    with pytest.raises(ConfigError, match="belief must be"):
        ParticleBelief.from_gaussian(None, 10, gen())
    with pytest.raises(NonFiniteError, match="belief mean"):
        ParticleBelief.from_gaussian(Gaussian(T([NAN, 0.0]), EYE2), 10, gen())
    with pytest.raises(NotPSDError, match="belief covariance"):
        ParticleBelief.from_gaussian(Gaussian(torch.zeros(2, dtype=F64), T([[1.0, 2.0], [2.0, 1.0]])), 10, gen())
    assert ParticleBelief.from_gaussian(prior, np.int64(3), gen()).num_particles == 3


@pytest.mark.parametrize("lw, err, phrase", [
    (torch.full((20,), NAN, dtype=F64), NonFiniteError, "NaN or \\+inf"),
    (torch.full((20,), INF, dtype=F64), NonFiniteError, "NaN or \\+inf"),
    (torch.zeros(20, dtype=F64), OutOfDomainError, "not normalized"),
    (torch.full((20,), -INF, dtype=F64), OutOfDomainError, "not normalized"),
])
def test_pf_entry_points_refuse_bad_initial_weights(lin, pb, lw, err, phrase):
    bad = ParticleBelief(pb.particles, lw)
    with pytest.raises(err, match=phrase):
        pf_run(bad, lin, YS, US, generator=gen())
    with pytest.raises(err, match=phrase):
        ParticleFilter(lin, bad, generator=gen())


def test_pf_entry_points_refuse_non_finite_particles(lin, pb):
    bad = ParticleBelief(torch.full((20, 2), NAN, dtype=F64), pb.log_weights)
    with pytest.raises(NonFiniteError, match="particles"):
        pf_run(bad, lin, YS, US, generator=gen())


@pytest.mark.parametrize("kw, phrase", [
    (dict(generator=None), "torch.Generator"), (dict(generator=0), "torch.Generator"),
    (dict(ess_threshold="a"), "ess_threshold"), (dict(resample=["x"]), "unknown resampling scheme"),
])
def test_pf_run_refuses_bad_options(lin, pb, kw, phrase):
    kw = {"generator": gen(), **kw}
    with pytest.raises(ConfigError, match=phrase):
        pf_run(pb, lin, YS, US, **kw)


def test_pf_entry_points_refuse_something_that_is_not_a_particle_belief_or_model(lin, pb, prior):
    for initial in (None, prior):
        with pytest.raises(ConfigError, match="initial must be a ParticleBelief"):
            pf_run(initial, lin, YS, US, generator=gen())
    with pytest.raises(ConfigError, match="initial must be a ParticleBelief"):
        ParticleFilter(lin, None, generator=gen())
    with pytest.raises(ConfigError, match="must be a StateSpaceModel"):
        pf_run(pb, None, YS, US, generator=gen())
    with pytest.raises(ConfigError, match="must be a StateSpaceModel"):
        run(prior, None, YS, US, moments=Linearized())
    with pytest.raises(ConfigError, match="torch.Generator"):
        ParticleFilter(lin, pb, generator=None)


def test_pf_streaming_refuses_batches_that_do_not_fit_the_particles(lin, pb):
    pf3 = ParticleFilter(lin, ParticleBelief.uniform(torch.zeros(3, 20, 2, dtype=F64)), generator=gen())
    with pytest.raises(ShapeError, match="does not broadcast to the belief's batch shape"):
        pf3.step(torch.zeros(3, 1, dtype=F64), torch.zeros(4, 1, dtype=F64))
    with pytest.raises(ShapeError, match="does not broadcast to the belief's batch shape"):
        ParticleFilter(lin, pb, generator=gen()).step(torch.zeros(3, 1, dtype=F64), torch.zeros(3, 1, dtype=F64))
    with pytest.raises(ShapeError, match="reads inputs of 1 component"):
        ParticleFilter(lin, pb, generator=gen()).step(torch.zeros(3, dtype=F64), YS[0])
    pf3.step(torch.zeros(1, dtype=F64), torch.zeros(3, 1, dtype=F64))  # broadcasting into the batch works


def test_pf_particles_of_another_dtype_than_the_model_are_named(lin, pb):
    p32 = ParticleBelief(pb.particles.float(), pb.log_weights.float())
    with pytest.raises(ShapeError, match="particles have dtype torch.float32"):
        pf_run(p32, lin, YS, US, generator=gen())


# ------------------------------------------------------------------------------------------------
# resampling
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("scheme", [systematic, stratified, multinomial, residual])
@pytest.mark.parametrize("w, err, phrase", [
    (T([0.5, -0.2, 0.7]), OutOfDomainError, "non-negative"),
    (T([0.5, NAN, 0.7]), NonFiniteError, "NaN/inf"),
    (T([INF, 1.0]), NonFiniteError, "NaN/inf"),
    (T([0.0, 0.0, 0.0]), OutOfDomainError, "all zero"),
    (torch.zeros(0, dtype=F64), ShapeError, "no particles"),
    (np.array([0.5, 0.5]), ShapeError, "floating-point tensor"),
    (torch.tensor(1.0, dtype=F64), ShapeError, "floating-point tensor"),
    (torch.tensor([1, 2]), ShapeError, "floating-point tensor"),
])
def test_resamplers_refuse_bad_weights(scheme, w, err, phrase):
    with pytest.raises(err, match=phrase):
        scheme(w, gen())


@pytest.mark.parametrize("scheme", [systematic, stratified, multinomial, residual])
def test_resamplers_refuse_a_missing_generator_and_keep_unnormalized_weights(scheme):
    with pytest.raises(ConfigError, match="torch.Generator"):
        scheme(T([0.5, 0.5]), None)
    idx = scheme(T([2.0, 3.0, 5.0]), gen())
    assert idx.shape == (3,) and int(idx.min()) >= 0 and int(idx.max()) <= 2
    # closed form: all the weight on one particle, normalized or not, makes every ancestor that one
    for w in (T([0.0, 7.0, 0.0, 0.0]), T([0.0, 1.0, 0.0, 0.0])):
        assert torch.equal(scheme(w, gen()), torch.ones(4, dtype=torch.long))


def test_offspring_counts_and_counts_to_indices_check_their_inputs():
    with pytest.raises(OutOfDomainError, match="must lie in 0..2"):
        offspring_counts(torch.tensor([0, 5]), 3)
    with pytest.raises(ConfigError, match="num_particles"):
        offspring_counts(torch.tensor([0, 1]), -1)
    with pytest.raises(ShapeError, match="int64 tensor"):
        offspring_counts(torch.tensor([0.0, 1.0]), 2)
    for counts in (torch.tensor([5, 0, 0]), torch.tensor([2, -1, 2])):
        with pytest.raises(OutOfDomainError, match="sum to N=3"):
            counts_to_indices(counts)
    with pytest.raises(ShapeError, match="int64 tensor"):
        counts_to_indices(torch.tensor([1.0, 1.0, 1.0]))
    assert counts_to_indices(torch.tensor([0, 2, 1])).tolist() == [1, 1, 2]


# ------------------------------------------------------------------------------------------------
# GP fitting and hyperparameters
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kw, phrase", [
    (dict(kind="vfe", num_inducing=2.5), "num_inducing must be an integer"),
    (dict(kind="vfe", num_inducing="5"), "num_inducing must be an integer"),
    (dict(seed="a"), "seed must be an integer"), (dict(seed=1.5), "seed must be an integer"),
    (dict(valid_fraction=NAN), "valid_fraction"), (dict(valid_fraction=-1), "valid_fraction"),
    (dict(max_rounds=-1), "max_rounds must be an integer >= 0"),
    (dict(iters_per_round=0), "iters_per_round must be an integer >= 1"),
    (dict(patience=0), "patience must be an integer >= 1"),
    (dict(min_noise_var=-1.0), "min_noise_var must be a finite number >= 0"),
    (dict(min_noise_var=NAN), "min_noise_var must be a finite number >= 0"),
    (dict(max_seconds=-1), "max_seconds"), (dict(meta=[1, 2]), "meta must be a dict"),
    (dict(progress=5), "progress must be a callable"),
    (dict(init_hyper={"a": 1}), "must be a GPHyper"),
])
def test_fit_gp_refuses_bad_options(data, kw, phrase):
    with pytest.raises(ConfigError, match=phrase):
        fit_gp(*data, **kw)


def test_fit_gp_refuses_hyperparameters_and_validation_of_the_wrong_shape(data):
    with pytest.raises(ShapeError, match="lengthscale"):
        fit_gp(*data, init_hyper=GPHyper.create([1.0, 1.0, 1.0], 1.0, 0.1))
    with pytest.raises(ShapeError, match="mean_const"):
        fit_gp(*data, init_hyper=GPHyper.create([1.0, 1.0], 1.0, 0.1, num_outputs=3))
    with pytest.raises(ShapeError, match="validation must be a pair"):
        fit_gp(*data, validation=np.zeros((5, 2)))


@pytest.mark.parametrize("args, err, phrase", [
    (([NAN, 1.0], 1.0, 0.1), NonFiniteError, "lengthscale"),
    (([-1.0, 1.0], 1.0, 0.1), OutOfDomainError, "lengthscales must be > 0"),
    (([0.0, 1.0], 1.0, 0.1), OutOfDomainError, "lengthscales must be > 0"),
    (([1.0, 1.0], -1.0, 0.1), OutOfDomainError, "signal_var must be > 0"),
    (([1.0, 1.0], 1.0, -0.1), OutOfDomainError, "noise_var must be >= 0"),
    (([1.0, 1.0], [1.0, 2.0], 0.1), ShapeError, "scalar signal_var"),
    (([[1.0, 1.0], [1.0, 1.0]], 1.0, 0.1), ShapeError, "lengthscale"),
])
def test_gphyper_create_refuses_bad_values(args, err, phrase):
    with pytest.raises(err, match=phrase):
        GPHyper.create(*args)


def test_gphyper_create_keeps_zero_noise():
    assert float(GPHyper.create([1.0], 1.0, 0.0).noise_var) == 0.0


@pytest.mark.parametrize("fn", [log_marginal_likelihood, build_params])
def test_lml_and_build_params_check_hyperparameters_and_inducing_points(data, fn):
    X, Y = data
    hyp = GPHyper.create([1.0, 1.0], 1.0, 0.1)
    with pytest.raises(ShapeError, match="do not fit data with D=2"):
        fn(X, Y, GPHyper.create([1.0, 1.0, 1.0], 1.0, 0.1))
    with pytest.raises(ConfigError, match="need inducing points"):
        fn(X, Y, hyp, "vfe")
    with pytest.raises(ShapeError, match=r"shape \(U, 2\)"):
        fn(X, Y, hyp, "fitc", np.zeros((4, 3)))
    with pytest.raises(ShapeError, match=r"shape \(U, 2\)"):
        fn(X, Y, hyp, "vfe", np.zeros(2))
    with pytest.raises(InsufficientDataError, match="at least one inducing point"):
        fn(X, Y, hyp, "vfe", np.zeros((0, 2)))
    with pytest.raises(NonFiniteError, match="inducing"):
        fn(X, Y, hyp, "vfe", np.full((4, 2), NAN))


def test_gp_prediction_refuses_non_finite_and_scalar_inputs(gp):
    for bad in ([[NAN, 0.0]], [[INF, 0.0]]):
        with pytest.raises(NonFiniteError, match="test inputs Z"):
            gp.predict(np.array(bad))
    with pytest.raises(ShapeError, match="must end in D=2"):
        gp.predict(1.0)
    with pytest.raises(NonFiniteError, match="z holds"):
        gp.predict_with_grad(np.array([NAN, 0.0]))
    with pytest.raises(ShapeError, match=r"\(\.\.\., D=2\)"):
        gp.predict_with_grad(np.zeros(3))
    with pytest.raises(ShapeError, match=r"\(\.\.\., D=2\)"):
        module_predict_with_grad(gp.params, np.zeros(2))


def test_gp_moments_refuse_batches_that_do_not_broadcast(gp):
    with pytest.raises(ShapeError, match="do not broadcast"):
        gp.moments(np.zeros((3, 2)), np.stack([np.eye(2)] * 4))


@pytest.mark.parametrize("mean, cov, dims, err, phrase", [
    (np.zeros(1), np.eye(1), [5], ShapeError, "distinct input dims in 0..1"),
    (np.zeros(1), np.eye(1), [-1], ShapeError, "distinct input dims in 0..1"),
    (np.zeros(2), np.eye(2), [0, 0], ShapeError, "distinct input dims"),
    (np.zeros(1), np.eye(1), [0, 1], ShapeError, "belief needs mean"),
    (np.zeros(1), np.eye(2), [0], ShapeError, "belief needs mean"),
    (np.zeros(1), np.eye(1), "0", ConfigError, "sequence of integer input dims"),
    (np.zeros(1), np.eye(1), [0.5], ConfigError, "sequence of integer input dims"),
])
def test_partial_moments_refuse_bad_dims_and_beliefs(gp, mean, cov, dims, err, phrase):
    with pytest.raises(err, match=phrase):
        gp.partial_moments(mean, cov, dims)


def test_partial_moments_refuse_non_finite_known_inputs(gp):
    pm = gp.partial_moments(np.zeros(1), 0.1 * np.eye(1), [0])
    with pytest.raises(NonFiniteError, match="known inputs"):
        pm(T([[NAN]]))
    with pytest.raises(NonFiniteError, match="known inputs"):
        pm.jet(T([[INF]]))


@pytest.mark.parametrize("bounds, shape, err, phrase", [
    ([(0, 1), (0, 1)], [3], ConfigError, "one integer >= 1 per input dim"),
    ([(0, 1)], [0], ConfigError, "one integer >= 1 per input dim"),
    ([(0, 1)], [-2], ConfigError, "one integer >= 1 per input dim"),
    ([(NAN, 1)], [3], NonFiniteError, "bounds hold NaN"),
    ([1, 2], [3], ShapeError, r"\(lo, hi\) pairs"),
])
def test_grid_inducing_refuses_bad_boxes(bounds, shape, err, phrase):
    with pytest.raises(err, match=phrase):
        grid_inducing(bounds, shape)


def test_gp_constructor_refuses_non_params_and_non_dict_meta(gp):
    with pytest.raises(ConfigError, match="GP needs GPParams"):
        GP(None)
    with pytest.raises(ConfigError, match="meta must be a dict"):
        GP(gp.params, meta=[1])


# ------------------------------------------------------------------------------------------------
# save / load
# ------------------------------------------------------------------------------------------------
def test_load_and_save_refuse_paths_that_are_not_paths(gp):
    for bad in (None, 3):
        with pytest.raises(ModelFileError, match="str or os.PathLike"):
            load(bad)
        with pytest.raises(OutputPathError, match="str or os.PathLike"):
            save(gp, bad)
    with pytest.raises(ConfigError, match="save expects a bayesense.models.GP"):
        save("notagp", "x.safetensors")


def _edit_header(path, out, fn):
    raw = path.read_bytes()
    n = struct.unpack("<Q", raw[:8])[0]
    head = json.loads(raw[8:8 + n])
    inner = json.loads(head["__metadata__"]["bayesense"])
    fn(inner)
    head["__metadata__"]["bayesense"] = json.dumps(inner)
    b = json.dumps(head).encode()
    b += b" " * ((8 - len(b) % 8) % 8)
    out.write_bytes(struct.pack("<Q", len(b)) + b + raw[8 + n:])
    return out


def test_load_refuses_a_boolean_format_version(gp, tmp_path):
    p = tmp_path / "m.safetensors"
    save(gp, p)
    q = _edit_header(p, tmp_path / "v.safetensors",
                     lambda m: (m.__setitem__("format_version", True), m.pop("meta_sha256")))
    with pytest.raises(ModelFileError, match="format version True"):
        load(q)


@pytest.mark.parametrize("name, value, phrase", [
    ("lengthscale", lambda p: -p.lengthscale, "lengthscale must be > 0"),
    ("lengthscale", lambda p: 0 * p.lengthscale, "lengthscale must be > 0"),
    ("signal_var", lambda p: torch.tensor(-1.0, dtype=F64), "signal_var must be > 0"),
    ("noise_var", lambda p: torch.tensor(-1.0, dtype=F64), "noise_var must be >= 0"),
    ("B", lambda p: p.B + torch.triu(torch.ones_like(p.B), 1), "not symmetric"),
])
def test_load_refuses_values_no_fitted_gp_has_even_with_valid_checksums(gp, tmp_path, name, value, phrase):
    p = gp.params
    t = {k: getattr(p, k) for k in ("support", "beta", "B", "lengthscale", "signal_var", "noise_var", "mean_const")}
    t[name] = value(p)
    q = tmp_path / "bad.safetensors"
    write_bundle(q, t, {"format": "bayesense.gp", "format_version": 1, "kind": "exact", "meta": {}})
    with pytest.raises(ModelFileError, match=phrase):
        load(q)


def test_a_saved_gp_still_loads_and_predicts_identically(gp, tmp_path):
    p = tmp_path / "ok.safetensors"
    save(gp, p)
    z = torch.tensor([[0.3, -0.4]], dtype=F64)
    assert torch.equal(load(p, expect_experiment="test").predict(z)[0], gp.predict(z)[0])


# ------------------------------------------------------------------------------------------------
# baselines
# ------------------------------------------------------------------------------------------------
def test_sliding_windows_refuses_bad_windows_and_2d_input():
    with pytest.raises(ConfigError, match="window length k"):
        sliding_windows(np.arange(5.0), -1)
    with pytest.raises(ShapeError, match="1-D"):
        sliding_windows(np.zeros((3, 3)), 2)
    assert sliding_windows(np.arange(3.0), 0).shape == (3, 1)


def test_valid_edge_inputs_are_still_accepted(lin, prior, gp):
    one = Gaussian(torch.zeros(1, 2, dtype=F64), EYE2.expand(1, 2, 2))
    assert run(one, lin, torch.zeros(1, 5, 1, dtype=F64), torch.zeros(1, 5, 1, dtype=F64),
               moments=Linearized()).filtered.mean.shape == (1, 5, 2)
    m1 = StateSpaceModel(linear_gaussian([[0.9]], [[0.1]]), linear_gaussian([[1.0]], [[0.1]]))
    assert run(Gaussian.create([0.0], [[1.0]]), m1, YS, moments=ExactMoments()).log_likelihood.isfinite()
    assert run(prior, lin, np.zeros((5, 1)), np.zeros((5, 1)), moments=Unscented()).num_repairs == 0
    assert pf_run(ParticleBelief.from_gaussian(prior, 1, gen()), lin, YS, US, generator=gen()).means.shape == (5, 2)
    assert math.isfinite(float(gp.predict(torch.zeros(3, 2))[0].sum()))  # float32 test inputs convert


# ------------------------------------------------------------------------------------------------
# valid inputs a review found refused by the first version of these checks (each compared with the
# plain form it stands for: the same result, bit for bit, or to float32 rounding)
# ------------------------------------------------------------------------------------------------
def _own_fn_model(dtype):
    samp = lambda x, u, g: x + 0.1 * torch.randn(x.shape, generator=g, dtype=x.dtype)  # noqa: E731
    ll = lambda x, u, y: -0.5 * ((y - x) / 0.05).pow(2).sum(-1)  # noqa: E731
    return StateSpaceModel(AdditiveNoise(1, lambda x, u: x, [[0.01]], sample_fn=samp),
                           AdditiveNoise(1, lambda x, u: x, [[0.0025]], log_likelihood_fn=ll))


def test_a_float32_particle_filter_with_its_own_sampler_and_likelihood_runs():
    """The AdditiveNoise noise matrices (float64) are not used when the model brings its own sample
    and likelihood functions, so they must not force float64 particles."""
    out = {}
    for dt in (torch.float32, F64):
        g = torch.Generator().manual_seed(0)
        init = ParticleBelief.from_gaussian(Gaussian.create(torch.zeros(1), torch.eye(1), dtype=dt), 500, g)
        out[dt] = pf_run(init, _own_fn_model(dt), torch.full((5, 1), 0.3, dtype=dt), generator=g)
    assert out[torch.float32].means.dtype == torch.float32
    # reference: the Kalman filter of the same linear-Gaussian model; the particle means may differ by
    # Monte Carlo error, s.d. / sqrt(ESS) with ESS >= N / 2 = 250 (resampling at half)
    kf = run(Gaussian.create([0.0], [[1.0]]), StateSpaceModel(linear_gaussian([[1.0]], [[0.01]]),
                                                              linear_gaussian([[1.0]], [[0.0025]])),
             torch.full((5, 1), 0.3, dtype=F64), moments=Linearized())
    tol = 5.0 * (kf.filtered.cov[:, 0, 0] / 250.0).sqrt()
    for dt in (torch.float32, F64):
        assert ((out[dt].means[:, 0].double() - kf.filtered.mean[:, 0]).abs() < tol).all()


@pytest.mark.parametrize("n", [100.0, np.float64(100.0), np.int64(100), torch.tensor(100), np.array(100)])
def test_integer_valued_counts_are_counts(prior, n):
    ref = ParticleBelief.from_gaussian(prior, 100, gen())
    got = ParticleBelief.from_gaussian(prior, n, gen())
    assert torch.equal(got.particles, ref.particles)
    assert torch.equal(prior.sample(n, gen()), prior.sample(100, gen()))
    assert torch.equal(offspring_counts(torch.zeros(1, 3, dtype=torch.long), n), offspring_counts(
        torch.zeros(1, 3, dtype=torch.long), 100))


def test_index_tensors_and_integral_dims_are_accepted(gp):
    a = GPConditional(gp, 2, torch.arange(2))
    b = GPConditional(gp, 2, [0, 1])
    assert a.s == b.s == [0, 1]
    pm_t = gp.partial_moments(T([0.1]), T([[0.2]]), torch.tensor([0]))
    pm_l = gp.partial_moments(T([0.1]), T([[0.2]]), [0])
    x = T([[0.3], [-0.5]])
    assert torch.equal(pm_t(x).mean, pm_l(x).mean)
    assert AdditiveNoise(2.0, lambda x, u: x, np.eye(2)).dim == 2


def test_a_belief_with_a_batch_of_one_is_accepted_by_partial_moments(gp):
    x = T([[0.3], [-0.5]])
    one = gp.partial_moments(torch.zeros(1, 1, dtype=F64), 0.01 * torch.ones(1, 1, 1, dtype=F64), [0])
    ref = gp.partial_moments(torch.zeros(1, dtype=F64), 0.01 * torch.ones(1, 1, dtype=F64), [0])
    assert torch.equal(one(x).mean, ref(x).mean) and torch.equal(one(x).cov, ref(x).cov)


@pytest.mark.parametrize("thr", [np.array(0.5), torch.tensor(0.5), np.float32(0.5)])
def test_a_zero_d_ess_threshold_and_unscented_parameters_are_numbers(lin, prior, pb, thr):
    ref = pf_run(pb, lin, YS, US, generator=gen(), ess_threshold=0.5)
    got = pf_run(pb, lin, YS, US, generator=gen(), ess_threshold=thr)
    assert torch.equal(got.means, ref.means)
    ParticleFilter(lin, pb, generator=gen(), ess_threshold=thr)
    u_ref = run(prior, lin, YS, US, moments=Unscented(alpha=0.5))
    u_got = run(prior, lin, YS, US, moments=Unscented(alpha=torch.tensor(0.5)))
    assert torch.equal(u_got.filtered.mean, u_ref.filtered.mean)
    with pytest.raises(ConfigError, match="fraction of N"):
        pf_run(pb, lin, YS, US, generator=gen(), ess_threshold=np.array(1.5))


def test_float32_log_weights_normalized_by_the_user_are_normalized():
    """``lw - logsumexp(lw)`` in float32 leaves a residual of a few 1e-5; that is a normalized belief."""
    g = torch.Generator().manual_seed(3)
    x = torch.randn(2000, 1, generator=g, dtype=torch.float32)
    lw = 30.0 * torch.randn(2000, generator=g, dtype=torch.float32)
    lw = lw - torch.logsumexp(lw, 0)
    pb32 = ParticleBelief(x, lw)
    out = pf_run(pb32, _own_fn_model(torch.float32), torch.full((3, 1), 0.3, dtype=torch.float32),
                 generator=torch.Generator().manual_seed(0))
    assert out.means.isfinite().all()
    with pytest.raises(OutOfDomainError, match="not normalized"):
        pf_run(ParticleBelief(x, lw + 0.01), _own_fn_model(torch.float32), torch.full((3, 1), 0.3, dtype=torch.float32),
               generator=torch.Generator().manual_seed(0))


def test_hyperparameters_and_fit_options_take_integral_and_nested_forms(data):
    assert torch.equal(GPHyper.create([1.0], 1.0, 0.1, mean_const=[[0.5]]).mean_const, T([0.5]))
    assert GPHyper.create([1.0], 1.0, 0.1, num_outputs=np.int64(3)).mean_const.shape == (3,)
    X, Y = data
    a = fit_gp(X, Y, kind="vfe", num_inducing=10, seed=1)
    b = fit_gp(X, Y, kind="vfe", num_inducing=10.0, seed=1.0)
    assert torch.equal(a.params.beta, b.params.beta)


@pytest.mark.parametrize("beta", [-100.0, -1e-9])
def test_unscented_refuses_a_negative_beta(beta):
    """beta >= 0 (Julier 2002; Wan & van der Merwe 2000); beta = 0 and the default 2 are fine."""
    with pytest.raises(ConfigError, match="beta must be >= 0"):
        Unscented(beta=beta)
    assert Unscented(beta=0.0).beta == 0.0 and Unscented().beta == 2.0
