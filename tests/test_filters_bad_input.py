"""Bad-input handling of the filters and the Gaussian type (review session 20, sections 4, 12, 13).

Each case hands a public function an input that used to give a raw Python/torch exception or a
silently wrong result and asserts the typed error of :mod:`bayesense.errors` and a key phrase of its
message (or, for finite weights whose sum overflows, the correct result). The pure steps
(``predict``, ``update``, ``step``, ``pf_step``) make only cheap type/shape checks; a test pins that
they still run unchanged on valid input.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from bayesense.errors import ConfigError, NonFiniteError, NotPSDError, OutOfDomainError, ShapeError
from bayesense.filters import (
    ExactMoments,
    GaussianFilter,
    Linearized,
    ParticleBelief,
    ParticleFilter,
    StateSpaceModel,
    Unscented,
    autograd_jacobian,
    gaussian_log_likelihood,
    linear_gaussian,
    multinomial,
    pf_run,
    pf_step,
    predict,
    repair_covariance,
    residual,
    run,
    step,
    stratified,
    systematic,
    update,
)
from bayesense.gaussian import Gaussian

D = torch.float64


def _lg():
    return StateSpaceModel(linear_gaussian(torch.eye(2, dtype=D), 0.01 * torch.eye(2, dtype=D)),
                           linear_gaussian([[1.0, 0.0]], [[0.1]]))


def _prior():
    return Gaussian.create(torch.zeros(2), torch.eye(2))


def _init(N=50, seed=0):
    return ParticleBelief.from_gaussian(_prior(), N, torch.Generator().manual_seed(seed))


# ------------------------------------------------------------------------------------------------
# 1. resampling: finite weights whose sum overflows are equal weights
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("scheme", [systematic, stratified, multinomial, residual], ids=lambda f: f.__name__)
@pytest.mark.parametrize("big", [1e308, torch.finfo(D).max])
def test_resampling_huge_finite_weights_are_equal_weights(scheme, big):
    w = torch.tensor([big, big, 0.0, big], dtype=D)
    got = scheme(w, torch.Generator().manual_seed(3))
    want = scheme(torch.tensor([1.0, 1.0, 0.0, 1.0], dtype=D), torch.Generator().manual_seed(3))
    assert torch.equal(got, want)
    assert 2 not in got.tolist()  # the zero-weight particle is never selected


@pytest.mark.parametrize("scheme", [systematic, stratified], ids=lambda f: f.__name__)
def test_resampling_huge_weights_batched_and_float32(scheme):
    w = torch.tensor([[1e308, 1e308], [0.2, 0.8]], dtype=D)
    got = scheme(w, torch.Generator().manual_seed(0))
    want = scheme(torch.tensor([[1.0, 1.0], [0.2, 0.8]], dtype=D), torch.Generator().manual_seed(0))
    assert torch.equal(got, want)
    w32 = torch.tensor([3e38, 3e38], dtype=torch.float32)
    got32 = scheme(w32, torch.Generator().manual_seed(0))
    assert torch.equal(got32, scheme(torch.ones(2), torch.Generator().manual_seed(0)))


@pytest.mark.parametrize("scheme", [systematic, stratified, multinomial, residual], ids=lambda f: f.__name__)
def test_resampling_subnormal_weights(scheme):
    w = torch.tensor([5e-324, 0.0, 5e-324], dtype=D)  # sum is positive but subnormal
    got = scheme(w, torch.Generator().manual_seed(1))
    assert torch.equal(got, scheme(torch.tensor([1.0, 0.0, 1.0], dtype=D), torch.Generator().manual_seed(1)))


def test_resampling_normal_weights_unchanged():
    """The rescaling only happens when the sum is not a normal float: ordinary draws stay bit-identical."""
    from bayesense.filters.resampling import _stratified, _systematic
    w = torch.rand(7, 30, generator=torch.Generator().manual_seed(4), dtype=D)
    for pub, body in ((systematic, _systematic), (stratified, _stratified)):
        assert torch.equal(pub(w, torch.Generator().manual_seed(5)), body(w, torch.Generator().manual_seed(5)))


# ------------------------------------------------------------------------------------------------
# 2. particle filter: a user resampler's output is checked
# ------------------------------------------------------------------------------------------------
def _bad_range(w, gen):
    return torch.zeros(w.shape, dtype=torch.long) + 10**6


@pytest.mark.parametrize(("resampler", "err", "phrase"), [
    (_bad_range, OutOfDomainError, "0..49"),
    (lambda w, gen: torch.full(w.shape, -1, dtype=torch.long), OutOfDomainError, "0..49"),
    (lambda w, gen: torch.zeros(w.shape), ShapeError, "integer"),
    (lambda w, gen: torch.zeros(w.shape, dtype=torch.bool), ShapeError, "integer"),
    (lambda w, gen: [0] * w.shape[-1], ShapeError, "integer"),
    (lambda w, gen: None, ShapeError, "integer"),
    (lambda w, gen: torch.zeros(w.shape[-1] - 1, dtype=torch.long), ShapeError, "shape"),
    (lambda w, gen: torch.zeros((2, *w.shape), dtype=torch.long), ShapeError, "shape"),
])
def test_pf_user_resampler_output_checked(resampler, err, phrase):
    obs = torch.randn(3, 1, dtype=D, generator=torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(1)
    with pytest.raises(err, match="resampler") as exc:
        pf_run(_init(), _lg(), obs, generator=g, resample=resampler, ess_threshold=1.0)
    assert phrase in str(exc.value)


def test_pf_user_resampler_named_in_error():
    obs = torch.zeros(2, 1, dtype=D)
    with pytest.raises(OutOfDomainError, match="_bad_range"):
        pf_run(_init(), _lg(), obs, generator=torch.Generator(), resample=_bad_range, ess_threshold=1.0)
    pf = ParticleFilter(_lg(), _init(), generator=torch.Generator(), resample=_bad_range, ess_threshold=1.0)
    with pytest.raises(OutOfDomainError, match="_bad_range"):
        pf.step(None, [0.1])
    with pytest.raises(OutOfDomainError, match="_bad_range"):
        pf_step(_init(), _lg(), None, torch.zeros(1, dtype=D), generator=torch.Generator(), resample=_bad_range,
                ess_threshold=1.0)


def test_pf_valid_user_resampler_works():
    """A valid user resampler (int32 output, an unhashable callable object) is accepted."""
    @dataclass
    class Mine:  # a non-frozen dataclass: unhashable
        calls: int = 0

        def __call__(self, w, gen):
            self.calls += 1
            return systematic(w, gen).to(torch.int32)

    mine = Mine()
    obs = torch.randn(4, 1, dtype=D, generator=torch.Generator().manual_seed(0))
    r = pf_run(_init(), _lg(), obs, generator=torch.Generator().manual_seed(2), resample=mine, ess_threshold=1.0)
    assert mine.calls > 0 and bool(torch.isfinite(r.means).all())
    ref = pf_run(_init(), _lg(), obs, generator=torch.Generator().manual_seed(2), resample=systematic,
                 ess_threshold=1.0)
    assert torch.equal(r.means, ref.means)


# ------------------------------------------------------------------------------------------------
# 3. Gaussian indexing
# ------------------------------------------------------------------------------------------------
def _batched():
    return Gaussian.create(torch.zeros(3, 2), torch.eye(2).expand(3, 2, 2))


@pytest.mark.parametrize("idx", [5, -4, (0, 0), (slice(None), 1)])
def test_gaussian_index_out_of_range(idx):
    with pytest.raises(ShapeError, match=r"batch shape \(3,\)") as exc:
        _batched()[idx]
    assert "batch size 3" in str(exc.value)


@pytest.mark.parametrize("idx", ["a", 1.5, type(None), [0.5], object()])
def test_gaussian_index_wrong_type(idx):
    with pytest.raises(ConfigError, match=r"batch shape \(3,\)"):
        _batched()[idx]


def test_gaussian_index_unbatched():
    with pytest.raises(ShapeError, match="no batch dimensions"):
        _prior()[0]
    with pytest.raises(ShapeError, match="no batch dimensions"):
        list(_prior())


def test_gaussian_index_valid():
    g = Gaussian.create(torch.arange(6.0).reshape(3, 2), torch.eye(2).expand(3, 2, 2) * torch.arange(1.0, 4.0)[:, None, None])
    assert torch.equal(g[1].mean, g.mean[1]) and torch.equal(g[1].cov, g.cov[1])
    assert g[1:].batch_shape == (2,) and g[torch.tensor([True, False, True])].batch_shape == (2,)
    assert g[torch.tensor([2, 0])].mean[0, 0] == 4.0
    assert g[..., 0].batch_shape == ()  # the Ellipsis covers the batch dims only, never the event dim
    assert [h.mean[0].item() for h in g] == [0.0, 2.0, 4.0]
    shared = Gaussian(torch.zeros(3, 2, dtype=D), torch.eye(2, dtype=D))  # a broadcast covariance
    assert shared[2].cov.shape == (2, 2) and len(list(shared)) == 3


# ------------------------------------------------------------------------------------------------
# 4. gaussian_log_likelihood
# ------------------------------------------------------------------------------------------------
def test_gaussian_log_likelihood_array_likes():
    ll = gaussian_log_likelihood([0.0], [0.0], [[1.0]])
    assert ll.dtype == D and math.isclose(float(ll), -0.5 * math.log(2 * math.pi))
    ll2 = gaussian_log_likelihood(np.array([1.0, 0.0]), torch.zeros(2, dtype=D), np.eye(2))
    assert math.isclose(float(ll2), -0.5 - math.log(2 * math.pi))
    ll32 = gaussian_log_likelihood([0.0], torch.zeros(1), [[1.0]])  # the given tensor's dtype is kept
    assert ll32.dtype == torch.float32


@pytest.mark.parametrize("bad", [["a"], [True], None, [[0.0], [0.0, 1.0]]])
def test_gaussian_log_likelihood_not_numbers(bad):
    with pytest.raises(ShapeError):
        gaussian_log_likelihood(bad, [0.0], [[1.0]])


@pytest.mark.parametrize("where", ["y", "mean"])
@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_gaussian_log_likelihood_non_finite(where, value):
    args = {"y": torch.zeros(4, 1, dtype=D), "mean": torch.zeros(4, 1, dtype=D)}
    args[where][2, 0] = value
    with pytest.raises(NonFiniteError, match=where):
        gaussian_log_likelihood(args["y"], args["mean"], torch.eye(1, dtype=D))


def test_gaussian_log_likelihood_shapes_and_underflow():
    with pytest.raises(ShapeError, match="one m"):
        gaussian_log_likelihood(torch.zeros(2), torch.zeros(3), torch.eye(3))
    with pytest.raises(ShapeError):
        gaussian_log_likelihood(torch.tensor(0.0), torch.tensor(0.0), torch.tensor(1.0))
    # a finite but enormous residual: the density underflows to -inf, which is the right answer
    assert float(gaussian_log_likelihood(torch.tensor([1e300], dtype=D), torch.zeros(1, dtype=D),
                                         torch.eye(1, dtype=D))) == -math.inf


# ------------------------------------------------------------------------------------------------
# 5, 6. repair_covariance mask, autograd_jacobian
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [torch.tensor([True, False]), torch.tensor([[True, False, True]] * 2),
                                 torch.tensor([1, 0, 1]), [True, False, True]])
def test_repair_covariance_mask(bad):
    with pytest.raises(ShapeError, match=r"batch shape \(3,\)"):
        repair_covariance(torch.eye(2).expand(3, 2, 2), bad)


def test_repair_covariance_mask_valid():
    C = torch.stack([torch.eye(2, dtype=D), torch.tensor([[1.0, 2.0], [2.0, 1.0]], dtype=D)])
    out = repair_covariance(C, torch.tensor([False, True]))
    assert torch.equal(out[0], C[0]) and float(torch.linalg.eigvalsh(out[1]).min()) > 0
    assert torch.equal(repair_covariance(C, torch.tensor(False)), C)  # a 0-d mask broadcasts
    with pytest.raises(ShapeError, match="floating-point"):
        repair_covariance(torch.eye(2, dtype=torch.long))


def test_autograd_jacobian_checks():
    with pytest.raises(ConfigError, match="callable"):
        autograd_jacobian(3, torch.zeros(2), None)
    with pytest.raises(ShapeError, match="floating-point tensor"):
        autograd_jacobian(lambda x, u: x, [0.0, 1.0], None)
    with pytest.raises(ShapeError, match="floating-point tensor"):
        autograd_jacobian(lambda x, u: x, torch.zeros(2, dtype=torch.long), None)
    y, J = autograd_jacobian(lambda x, u: 2 * x, torch.zeros(2, dtype=D), None)
    assert torch.equal(J, 2 * torch.eye(2, dtype=D))


# ------------------------------------------------------------------------------------------------
# 7. the pure steps' cheap checks
# ------------------------------------------------------------------------------------------------
def test_pure_update_y_wrong_size():
    with pytest.raises(ShapeError, match="m=1"):
        update(_prior(), _lg(), torch.zeros(3, dtype=D), moments=Linearized())
    with pytest.raises(ShapeError, match="m=1"):
        step(_prior(), _lg(), None, torch.zeros(2, dtype=D), moments=Linearized())
    with pytest.raises(ShapeError, match="m=1"):
        step(_prior(), _lg(), None, torch.tensor(0.0, dtype=D), moments=Linearized())
    with pytest.raises(ShapeError, match="None"):
        update(_prior(), _lg(), None, moments=Linearized())


def test_pure_y_as_list_is_converted():
    ref = update(_prior(), _lg(), torch.tensor([0.1], dtype=D), moments=Linearized())
    got = update(_prior(), _lg(), [0.1], moments=Linearized())
    assert torch.equal(got.filtered.mean, ref.filtered.mean)
    got_np = step(_prior(), _lg(), None, np.array([0.1]), moments=Linearized())
    ref_step = step(_prior(), _lg(), None, torch.tensor([0.1], dtype=D), moments=Linearized())
    assert torch.equal(got_np.filtered.mean, ref_step.filtered.mean)
    with pytest.raises(ShapeError, match="real numbers"):
        update(_prior(), _lg(), [True], moments=Linearized())
    with pytest.raises(ShapeError, match="real numbers"):
        update(_prior(), _lg(), "a", moments=Linearized())


@pytest.mark.parametrize("moments", ["ekf", None, Linearized, (Linearized(),), (Linearized(),) * 3, 3])
def test_pure_moments_not_a_strategy(moments):
    y = torch.zeros(1, dtype=D)
    with pytest.raises(ConfigError, match="moments must be a strategy"):
        step(_prior(), _lg(), None, y, moments=moments)
    with pytest.raises(ConfigError, match="moments must be a strategy"):
        predict(_prior(), _lg(), moments=moments)
    with pytest.raises(ConfigError, match="moments must be a strategy"):
        update(_prior(), _lg(), y, moments=moments)


def test_run_moments_one_tuple_refused():
    with pytest.raises(ConfigError, match="moments must be a strategy"):
        run(_prior(), _lg(), torch.zeros(3, 1, dtype=D), moments=(Linearized(),))


def test_pure_belief_and_model_types():
    with pytest.raises(ConfigError, match="Gaussian"):
        predict((torch.zeros(2), torch.eye(2)), _lg(), moments=Linearized())
    with pytest.raises(ConfigError, match="transition"):
        predict(_prior(), None, moments=Linearized())
    with pytest.raises(ConfigError, match="observation"):
        update(_prior(), StateSpaceModel(_lg().transition, None), torch.zeros(1, dtype=D), moments=Linearized())
    with pytest.raises(ConfigError, match="ParticleBelief"):
        pf_step(_prior(), _lg(), None, torch.zeros(1, dtype=D), generator=torch.Generator())


def test_pure_batch_and_mask_shapes():
    prior3 = Gaussian.create(torch.zeros(3, 2), torch.eye(2).expand(3, 2, 2))
    with pytest.raises(ShapeError, match="batch shape"):
        step(prior3, _lg(), None, torch.zeros(4, 1, dtype=D), moments=Linearized())
    with pytest.raises(ShapeError, match="inputs"):
        predict(_prior(), _lg(), 1.0, moments=Linearized())
    with pytest.raises(ShapeError, match="observed"):
        step(prior3, _lg(), None, torch.zeros(3, 1, dtype=D), moments=Linearized(), observed=torch.ones(4).bool())
    with pytest.raises(ShapeError, match="bool"):
        step(prior3, _lg(), None, torch.zeros(3, 1, dtype=D), moments=Linearized(), observed=torch.ones(3))
    # an unbatched belief meeting batched observations broadcasts (as before)
    s = step(_prior(), _lg(), None, torch.zeros(4, 1, dtype=D), moments=Linearized(),
             observed=torch.tensor([True, False, True, True]))
    assert s.filtered.mean.shape == (4, 2) and s.observed.tolist() == [True, False, True, True]


def test_pure_update_indefinite_belief():
    bad = Gaussian(torch.zeros(2, dtype=D), -torch.eye(2, dtype=D))
    with pytest.raises(NotPSDError, match="negative eigenvalue"):
        update(bad, _lg(), torch.zeros(1, dtype=D), moments=Linearized())


def test_pf_step_checks():
    g = torch.Generator().manual_seed(0)
    init = _init()
    with pytest.raises(ShapeError, match="m=1"):
        pf_step(init, _lg(), None, torch.zeros(3, dtype=D), generator=g)
    with pytest.raises(ShapeError, match="broadcast to"):
        pf_step(init, _lg(), None, torch.zeros(4, 1, dtype=D), generator=g)
    with pytest.raises(ShapeError, match="real numbers"):
        pf_step(init, _lg(), None, [True], generator=g)
    with pytest.raises(ConfigError, match="generator"):
        pf_step(init, _lg(), None, torch.zeros(1, dtype=D), generator=None)
    with pytest.raises(ConfigError, match="resampling scheme"):
        pf_step(init, _lg(), None, torch.zeros(1, dtype=D), generator=g, resample="bogus")
    with pytest.raises(ConfigError, match="ess_threshold"):
        pf_step(init, _lg(), None, torch.zeros(1, dtype=D), generator=g, ess_threshold="0.5")
    with pytest.raises(ConfigError, match="ess_threshold"):
        pf_step(init, _lg(), None, torch.zeros(1, dtype=D), generator=g, ess_threshold=2.0)


def test_pure_steps_unchanged_on_valid_input():
    """The pure steps agree with run / pf_run (which now call the unchecked bodies) on valid input."""
    lg, prior = _lg(), _prior()
    obs = torch.randn(4, 1, dtype=D, generator=torch.Generator().manual_seed(0))
    for moments in (Linearized(), Unscented(), ExactMoments()):
        r = run(prior, lg, obs, moments=moments)
        b = prior
        for t in range(4):
            b = step(b, lg, None, obs[t], moments=moments).filtered
        assert torch.allclose(b.mean, r.filtered.mean[-1], atol=0, rtol=0)
    init = _init()
    r = pf_run(init, lg, obs, generator=torch.Generator().manual_seed(7))
    g = torch.Generator().manual_seed(7)
    b = init
    for t in range(4):
        s = pf_step(b, lg, None, obs[t], generator=g, resample="systematic", ess_threshold=np.float64(0.5))
        b = s.belief
    assert torch.equal(s.mean, r.means[-1])


# ------------------------------------------------------------------------------------------------
# 8. Gaussian.sample refuses negative eigenvalues
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("cov", [-torch.eye(1, dtype=D), torch.diag(torch.tensor([1.0, -0.01], dtype=D)),
                                 -1e-300 * torch.eye(2, dtype=D), torch.tensor([[1.0, 2.0], [2.0, 1.0], ], dtype=D)])
def test_gaussian_sample_negative_eigenvalues(cov):
    g = Gaussian(torch.zeros(cov.shape[-1], dtype=D), cov)
    with pytest.raises(NotPSDError, match="negative eigenvalue"):
        g.sample(3, torch.Generator())


def test_gaussian_sample_psd_singular_and_rounding_ok():
    gen = torch.Generator().manual_seed(0)
    point = Gaussian(torch.ones(2, dtype=D), torch.zeros(2, 2, dtype=D)).sample(3, gen)  # a point mass
    assert torch.equal(point, torch.ones(3, 2, dtype=D))
    v = torch.tensor([[1.0], [1.0]], dtype=D)
    rank1 = v @ v.T - 1e-17 * torch.eye(2, dtype=D)  # rounding-level negative eigenvalue: accepted
    x = Gaussian(torch.zeros(2, dtype=D), rank1).sample(5, gen)
    assert torch.allclose(x[:, 0], x[:, 1])


def test_gaussian_sample_non_finite():
    with pytest.raises(NonFiniteError, match="covariance"):
        Gaussian(torch.zeros(1, dtype=D), torch.full((1, 1), math.nan, dtype=D)).sample(2, torch.Generator())
    with pytest.raises(NonFiniteError, match="mean"):
        Gaussian(torch.tensor([math.nan], dtype=D), torch.eye(1, dtype=D)).sample(2, torch.Generator())


# ------------------------------------------------------------------------------------------------
# 9. booleans are not numbers (gaussian.as_tensor covers these)
# ------------------------------------------------------------------------------------------------
def test_bool_inputs_refused():
    with pytest.raises(ShapeError, match="real numbers"):
        Gaussian.create([True], [[True]])
    with pytest.raises(ShapeError, match="real numbers"):
        Gaussian.create(torch.tensor([True]), torch.eye(1))
    obs = torch.randn(3, 1, dtype=D, generator=torch.Generator().manual_seed(0))
    with pytest.raises(ShapeError, match="real numbers"):
        run(_prior(), _lg(), obs > 0, moments=Linearized())
    with pytest.raises(ShapeError, match="real numbers"):
        run(_prior(), _lg(), obs, inputs=torch.ones(3, 1, dtype=torch.bool), moments=Linearized())
    with pytest.raises(ShapeError, match="real numbers"):
        pf_run(_init(), _lg(), obs > 0, generator=torch.Generator())
    with pytest.raises(ShapeError, match="real numbers"):
        GaussianFilter(_lg(), _prior(), moments=Linearized()).step(None, torch.tensor([True]))
    with pytest.raises(ShapeError, match="real numbers"):
        ParticleFilter(_lg(), _init(), generator=torch.Generator()).step(None, np.array([True]))
    with pytest.raises(ShapeError, match="real numbers"):
        Gaussian.create([1.0 + 1.0j], [[1.0]])
