"""Bad-input handling of the bottle rig, the tactile features and the action-selection room.

Each test hands a public entry point an input the API review (findings 6–18) found mishandled and
asserts the typed error bayesense promises (:mod:`bayesense.errors`); valid neighbours of those
inputs are checked to still work, with the same numbers where a conversion is involved.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch

from bayesense.errors import (
    ConfigError,
    InsufficientDataError,
    NonFiniteError,
    NotPSDError,
    OutOfDomainError,
    ShapeError,
)
from bayesense.sim import bottle as B

F64 = torch.float64


@pytest.fixture(scope="module")
def rig():
    return B.BottleRig()


@pytest.fixture(scope="module")
def rec(rig):
    return rig.record(300.0, 0.9, 20.0, 0)


# ------------------------------------------------------------------------------------------------
# finding 6: Liquid objects are validated on construction
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("visc, dens", [(1e9, 1000.0), (1e-9, 1000.0), (-5.0, 1e3), (float("nan"), 1e3),
                                        (10.0, 0.0), (10.0, -100.0), (10.0, float("inf")), ("x", 1e3)])
def test_liquid_refuses_bad_viscosity_or_density(visc, dens):
    with pytest.raises(OutOfDomainError):
        B.Liquid("bad", visc, dens)


def test_liquid_keeps_valid_values_and_checks_the_fill(rig):
    liq = B.Liquid("mix", 300, np.float64(1243.0))
    assert (liq.viscosity_cst, liq.density_kg_m3) == (300.0, 1243.0)
    assert liq.theta == pytest.approx(math.log10(300.0), rel=1e-15)
    with pytest.raises(OutOfDomainError, match="fit"):  # 160 g at 100 kg/m³ would fill 25 cm of a 12 cm bottle
        rig.record(B.Liquid("light", 10.0, 100.0), 0.5, 0.0, 0)


def test_density_range_bounds_the_fill_both_ways(rig):
    """Above the range the 160 g would fill less than 0.2 R = 9 mm (the one-mode linear slosh model's
    shallowest fill, MIN_FILL_RADIUS_RATIO): refused by every entry point that shakes, with the range."""
    import warnings

    from bayesense.experiments import viscosity as V

    lo, hi = B.density_range_kg_m3()
    assert lo == pytest.approx(0.160 / (math.pi * 0.045**2 * 0.12), rel=1e-12)  # fills the 120 mm bottle
    assert hi == pytest.approx(0.160 / (math.pi * 0.045**2 * 0.2 * 0.045), rel=1e-12)  # fills 0.2 R = 9 mm
    assert B.fill_height_m(hi) == pytest.approx(B.MIN_FILL_RADIUS_RATIO * 0.045, rel=1e-12)
    assert 2794 < hi < 2795
    assert V.check_liquid(300.0, 2794.0).density_kg_m3 == 2794.0  # just inside
    assert B.slosh_parameters(B.Liquid("dense", 300.0, 2794.0)).fill_height_m > 0.009
    for rho in (2800.0, 1e6, 1e8):
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # refused before any arithmetic could overflow
            with pytest.raises(OutOfDomainError, match=r"shallower than 0.2 × radius = 9 mm.*\(209.6, 2794\] kg/m³"):
                V.check_liquid(300.0, rho)
            with pytest.raises(OutOfDomainError, match="shallowest fill"):
                rig.record(B.Liquid("heavy", 300.0, rho), 0.5, 0.0, 0)
            with pytest.raises(OutOfDomainError, match="shallowest fill"):
                B.slosh_parameters(B.Liquid("heavy", 300.0, rho))
    with pytest.raises(OutOfDomainError, match=r"the contents must fit \(density in \(209.6, 2794\]"):
        V.check_liquid(300.0, 100.0)
    # every built-in liquid (and the glycerol-water line) lies well inside
    for liq in B.ALL_LIQUIDS:
        assert lo < liq.density_kg_m3 < hi / 2


# ------------------------------------------------------------------------------------------------
# findings 12 (rng), 15 (config), 16 (record / record_batch arguments)
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("rng", [-1, "x", 1.5, True, None])  # None: a different recording at every call
def test_record_refuses_bad_rng(rig, rng):
    with pytest.raises(ConfigError, match="rng"):
        rig.record(300.0, 0.5, 0.0, rng)
    with pytest.raises(ConfigError):
        rig.record_batch([300.0], [0.5], [0.0], rng)


@pytest.mark.parametrize("kw", [dict(record_s=0.01), dict(threshold_counts="40"), dict(finger_force_n=(1.0,)),
                                dict(finger_force_n="ab"), dict(patch_jitter_texels=100.0),
                                dict(patch_jitter_texels=2.6), dict(frame_rate_hz=True), dict(substeps=True)])
def test_rig_config_refuses_bad_values(kw):
    with pytest.raises(ConfigError):
        B.BottleRigConfig(**kw)


def test_rig_config_edge_of_jitter_range_is_valid():
    assert B.BottleRigConfig(patch_jitter_texels=B.MAX_PATCH_JITTER_TEXELS).patch_jitter_texels == 2.5


def test_config_leaving_no_responsive_texel_is_refused():
    rig = B.BottleRig(B.BottleRigConfig(tangential_stiffness_n_per_mm=1e-12))
    with pytest.raises(ConfigError, match="no responsive texel"):
        rig.record(300.0, 0.5, 0.0, 0)
    with pytest.raises(ConfigError, match="no responsive texel"):
        rig.record_batch([300.0, 1.0], [0.5, 0.5], [0.0, 0.0], 0)


@pytest.mark.parametrize("config", [{}, "x", 5])
def test_rig_refuses_non_config(config):
    with pytest.raises(ConfigError):
        B.BottleRig(config)
    with pytest.raises(ConfigError):
        B.slosh_parameters(300.0, config)


@pytest.mark.parametrize("f, phi, err", [([0.5], 0.0, ShapeError), (np.array([0.5, 0.6]), 0.0, ShapeError),
                                         (None, 0.0, OutOfDomainError), ("a", 0.0, OutOfDomainError),
                                         (0.5, None, OutOfDomainError)])
def test_record_refuses_non_scalar_or_non_numeric_action(rig, f, phi, err):
    with pytest.raises(err):
        rig.record(300.0, f, phi, 0)


@pytest.mark.parametrize("start", ["x", None, [1.0, 2.0]])
def test_record_refuses_bad_start_time(rig, start):
    with pytest.raises((OutOfDomainError, ShapeError)):
        rig.record(300.0, 0.5, 0.0, 0, start_time_s=start)


def test_record_refuses_malformed_grasp(rig):
    g = rig.new_grasp(0)
    with pytest.raises(ConfigError):
        rig.record(300.0, 0.5, 0.0, 0, grasp="x")
    with pytest.raises(ShapeError):
        rig.record(300.0, 0.5, 0.0, 0, grasp=dataclasses.replace(g, pad_force_n=np.ones(3)))
    with pytest.raises(NonFiniteError):
        rig.record(300.0, 0.5, 0.0, 0, grasp=dataclasses.replace(g, pad_force_n=np.full(6, np.nan)))
    with pytest.raises(ShapeError):
        rig.record_batch([300.0], [0.5], [0.0], 0, grasp=dataclasses.replace(g, texel_gain=np.ones((6, 5, 5))))


def test_record_batch_scalars_strings_and_grad_tensors(rig):
    one = rig.record_batch(300.0, 0.5, 0.0, 3)
    np.testing.assert_array_equal(one, rig.record_batch([300.0], [0.5], [0.0], 3))
    with pytest.raises(OutOfDomainError, match="string 'water'"):
        rig.record_batch("water", 0.5, 0.0, 0)
    f = torch.tensor([0.5], dtype=F64, requires_grad=True)  # finding 7
    np.testing.assert_array_equal(rig.record_batch([300.0], f, [0.0], 3), one)


def test_check_action_and_integrate_slosh_inputs():
    with pytest.raises(OutOfDomainError):
        B.check_action("a", 0)
    f, a = B.check_action(torch.tensor(0.5, requires_grad=True), 0.0)  # finding 7
    assert (float(f), float(a)) == (0.5, 0.0)
    with pytest.raises(NonFiniteError):
        B.integrate_slosh(300.0, 0.5, 0.0, initial=(float("nan"), 0.0))
    with pytest.raises(ShapeError):
        B.integrate_slosh(300.0, 0.5, 0.0, initial=(0.1,))
    with pytest.raises(ConfigError):
        B.BottleSession(None, 300.0, 0)


def test_rng_as_generator_or_seed_gives_the_same_recording(rig):
    a = rig.record(300.0, 0.7, 5.0, 11).texels
    b = rig.record(300.0, 0.7, 5.0, np.random.default_rng(11)).texels
    np.testing.assert_array_equal(a, b)


# ------------------------------------------------------------------------------------------------
# findings 7, 8, 17: tactile features
# ------------------------------------------------------------------------------------------------
def test_features_accept_grad_tensors_and_numpy_or_torch_frame_rates(rec):
    from bayesense.features.tactile import features_from_texels, stabilize_features

    ref = features_from_texels(rec.texels, 30.0)
    X = torch.tensor(rec.texels.astype(float), requires_grad=True)
    np.testing.assert_array_equal(features_from_texels(X), ref)
    for fr in (np.int64(30), np.float32(30.0), torch.tensor(30.0), 30):
        np.testing.assert_array_equal(features_from_texels(rec.texels, fr), ref)
    y = torch.tensor(ref, requires_grad=True)
    np.testing.assert_array_equal(stabilize_features(y), stabilize_features(ref))


@pytest.mark.parametrize("fr", [True, "30", [30.0], None])
def test_features_refuse_non_numeric_frame_rate(rec, fr):
    from bayesense.features.tactile import features_from_texels

    with pytest.raises(ShapeError, match="frame_rate"):
        features_from_texels(rec.texels, fr)


def test_features_warn_on_a_transposed_rig_array(rec):
    import warnings

    from bayesense.errors import LayoutWarning
    from bayesense.features.tactile import features_from_texels

    assert rec.texels.shape == (150, 486)
    with pytest.warns(LayoutWarning, match="transposed"):
        features_from_texels(rec.texels.T)
    with pytest.warns(LayoutWarning, match="transposed"):
        features_from_texels(np.stack([rec.texels.T] * 2))
    # a rig-sized array the right way round, and other texel counts, give no warning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert features_from_texels(rec.texels).shape == (11,)
        assert features_from_texels(rec.texels[:, :200]).shape == (11,)


def test_features_overflow_ragged_and_linear_trend(rec):
    from bayesense.features.tactile import features_from_texels

    with pytest.raises(NonFiniteError, match="too large"):
        features_from_texels(rec.texels.astype(float) * 1e200)
    with pytest.raises(ShapeError):
        features_from_texels([[1, 2], [3]])
    trend = np.arange(150.0)[:, None] * np.array([[1.0, 2.0, -3.0]]) + 7.0  # exact lines: no signal
    with pytest.raises(InsufficientDataError, match="linear trend"):
        features_from_texels(trend)


def test_stabilize_features_refuses_scalars_strings_and_bad_floor(rec):
    from bayesense.features.tactile import features_from_texels, stabilize_features

    y = features_from_texels(rec.texels)
    for bad in (0.5, "abc", np.array("x")):
        with pytest.raises(ShapeError):
            stabilize_features(bad)
    for floor in ("a", True, float("nan"), -1.0):
        with pytest.raises(ShapeError, match="floor"):
            stabilize_features(y, floor)


def test_run_normalizer_refuses_bad_scale_and_loadings(rec):
    from bayesense.features.tactile import RunNormalizer

    with pytest.raises(ConfigError):
        RunNormalizer(np.ones(486), 0.0)
    with pytest.raises(ConfigError):
        RunNormalizer(np.ones(486), float("nan"))
    with pytest.raises(ShapeError):
        RunNormalizer(np.ones((486, 2)), 1.0)
    with pytest.raises(NonFiniteError):
        RunNormalizer(np.full(486, np.nan), 1.0)
    with pytest.raises(ShapeError):
        RunNormalizer(np.ones(486), 1.0, frame_rate=-1.0)
    ref = RunNormalizer.from_reference(rec.texels)
    as_list = RunNormalizer(ref.loadings.tolist(), ref.scale)
    np.testing.assert_array_equal(as_list.series(rec.texels), ref.series(rec.texels))


# ------------------------------------------------------------------------------------------------
# findings 9, 10, 11, 18 (box): the action-selection room
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def model():
    from bayesense.experiments import viscosity as V

    gp = V.load_sensor_model()
    return gp, V.model_box(gp), V.FIRST_ACTION


@pytest.mark.parametrize("lo, hi, err", [((0.0,), (0.0,), ConfigError), ((1.0,), (0.0,), ConfigError),
                                         ((), (), ShapeError), ((0.0, 0.0), (1.0,), ShapeError),
                                         ((float("nan"),), (1.0,), NonFiniteError), (("a",), (1.0,), ShapeError)])
def test_action_box_refuses_bad_bounds(lo, hi, err):
    from bayesense.active import ActionBox

    with pytest.raises(err):
        ActionBox(lo, hi)


@pytest.mark.parametrize("n, err", [(-1, ConfigError), (0, ConfigError), ((3,), ShapeError), (2.5, ConfigError),
                                    (True, ConfigError)])
def test_box_grid_refuses_bad_counts(model, n, err):
    _, box, _ = model
    with pytest.raises(err):
        box.grid(n)


def test_gaussian_mi_checks_its_inputs():
    from bayesense.active import gaussian_mi

    eye1, eye2 = torch.eye(1, dtype=F64), torch.eye(2, dtype=F64)
    C = 0.1 * torch.ones(1, 2, dtype=F64)
    ref = gaussian_mi(eye1, C, eye2)
    assert float(gaussian_mi(np.eye(1), C.numpy(), np.eye(2))) == float(ref)  # numpy accepted, same value
    with pytest.raises(NotPSDError):
        gaussian_mi(-eye1, C, eye2)
    with pytest.raises(NotPSDError):
        gaussian_mi(0 * eye1, C, eye2)
    with pytest.raises(ShapeError):
        gaussian_mi(eye1, torch.ones(1, 3, dtype=F64), eye2)
    with pytest.raises(NonFiniteError):
        gaussian_mi(eye1, torch.full((1, 2), float("nan"), dtype=F64), eye2)
    with pytest.raises(NotPSDError, match="joint"):  # C S^-1 C^T = 2 > Σ = 0.01: was clamped to 17.27 nats
        gaussian_mi(0.01 * eye1, torch.ones(1, 2, dtype=F64), eye2)
    with pytest.raises(NotPSDError, match="joint"):  # two θ dims, inconsistent: was NaN
        gaussian_mi(0.01 * eye2, torch.ones(2, 2, dtype=F64), eye2)


def test_information_objective_checks_belief_and_box(model):
    from bayesense.active import InformationObjective

    gp, box, _ = model
    with pytest.raises(NotPSDError):
        InformationObjective(gp, [1.5], [[0.0]])
    with pytest.raises(ShapeError):
        InformationObjective(gp, [1.5, 1.0], [[1.0]])
    with pytest.raises(ShapeError):
        InformationObjective(gp, "a", [[1.0]])
    with pytest.raises(OutOfDomainError, match="lengthscales"):
        InformationObjective(gp, [1e6], [[1.0]])
    with pytest.raises(ConfigError):
        InformationObjective("x", [1.5], [[1.0]])
    x = torch.tensor([[0.9, 20.0]], dtype=F64)
    checked = InformationObjective(gp, [1.5], [[1.0]], box=box)
    plain = InformationObjective(gp, [1.5], [[1.0]])
    assert torch.equal(checked(x), plain(x))
    with pytest.raises(OutOfDomainError):
        checked(torch.tensor([[5.0, 90.0]], dtype=F64))
    with pytest.raises(NonFiniteError):
        checked(torch.tensor([[float("nan"), 0.0]], dtype=F64))


@pytest.mark.parametrize("kw", [dict(grid_points=0), dict(grid_points=-3), dict(grid_points=(5,)),
                                dict(grid_points=2.5), dict(n_starts=0), dict(n_starts=-1), dict(max_iters=-5),
                                dict(lr=-0.01), dict(lr=float("nan")), dict(tol=float("nan")), dict(n_random=-2),
                                dict(patience=0), dict(halvings=-1), dict(generator=5)])
def test_optimize_action_refuses_bad_options(model, kw):
    from bayesense.active import InformationObjective, optimize_action

    gp, box, _ = model
    with pytest.raises((ConfigError, ShapeError)):
        optimize_action(InformationObjective(gp, [1.5], [[1.0]]), box, time_cap_s=0.5, **kw)


def test_optimize_action_box_candidates_and_bad_objectives(model):
    from bayesense.active import InformationObjective, optimize_action

    gp, box, _ = model
    io = InformationObjective(gp, [1.5], [[1.0]])
    with pytest.raises(ConfigError, match="ActionBox"):
        optimize_action(io, ((0.3, -25.0), (1.1, 25.0)))
    ref = optimize_action(io, box, time_cap_s=math.inf, candidates=torch.tensor([[0.5, 0.0]], dtype=F64))
    for c in ([[0.5, 0.0]], np.array([[0.5, 0.0]]), torch.tensor([[0.5, 0.0]], dtype=F64, requires_grad=True)):
        res = optimize_action(io, box, time_cap_s=math.inf, candidates=c)
        assert torch.equal(res.x, ref.x) and res.value == ref.value
    with pytest.raises(NonFiniteError):
        optimize_action(lambda x: torch.full((x.shape[0],), float("nan"), dtype=F64), box)
    with pytest.raises(ShapeError):
        optimize_action(lambda x: x.sum(), box)


def test_make_strategy_checks_first_action_steps_and_options(model):
    from bayesense.active import make_strategy

    gp, box, first = model
    with pytest.raises(OutOfDomainError):
        make_strategy("random", box, (5.0, 90.0))
    with pytest.raises(ShapeError):
        make_strategy("random", box, (0.5, 0.0, 1.0))
    with pytest.raises(ShapeError):
        make_strategy("random", box, 0.5)
    for n in (0, -5, 2.5, "a", True):
        with pytest.raises(ConfigError, match="num_steps"):
            make_strategy("grid", box, first, num_steps=n)
    with pytest.raises(ConfigError, match="foo"):
        make_strategy("active", box, first, gp=gp, foo=1)
    with pytest.raises(ConfigError, match="foo"):
        make_strategy("active", box, first, gp=gp, optimizer_options={"foo": 1})
    with pytest.raises(ConfigError, match="lr"):
        make_strategy("active", box, first, gp=gp, optimizer_options={"lr": -1.0})
    with pytest.raises(ConfigError):
        make_strategy("active", box, first, gp="x")
    st = make_strategy("grid", box, np.array(first), num_steps=np.int64(5))
    assert st.first_action == tuple(float(v) for v in first) and st.num_steps == 5


# ------------------------------------------------------------------------------------------------
# session 20's API review: booleans, strings and loose shapes in the action-selection room
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("lo, hi", [("01", "12"), (("0", "0"), ("1", "1")), ((False,), (True,)), (0.3, 1.1)])
def test_action_box_refuses_strings_and_bools_as_bounds(lo, hi):
    from bayesense.active import ActionBox

    with pytest.raises(ShapeError, match="sequences of numbers"):
        ActionBox(lo, hi)
    # numpy and torch bounds are numbers
    assert ActionBox(np.array([0.3, -25.0]), torch.tensor([1.1, 25.0], dtype=F64)).upper == (1.1, 25.0)


@pytest.mark.parametrize("tol", [float("nan"), 1e6, 1.5, -1e-3, "a", True])
def test_box_validate_refuses_a_bad_edge_tolerance(model, tol):
    """A NaN or huge tol once let any action through, clamped onto the edge."""
    _, box, _ = model
    with pytest.raises(ConfigError, match="tol"):
        box.validate([50.0, 400.0], tol=tol)
    with pytest.raises(OutOfDomainError):
        box.validate([50.0, 400.0], tol=0.05)
    assert box.validate([1.1 + 1e-4, 0.0], tol=1e-3).tolist() == [1.1, 0.0]  # 1e-4 Hz is within 0.1 % of 0.8 Hz
    assert box.validate([1.1 + 1e-4, 0.0], tol=torch.tensor(1e-3)).tolist() == [1.1, 0.0]  # a 0-d tensor too


def test_box_grid_refuses_a_grid_too_large_to_build(model):
    _, box, _ = model
    with pytest.raises(ConfigError, match="more than 10,000,000"):
        box.grid(10**6)  # 10^12 points: was an 8 TB allocation


def test_gaussian_mi_refuses_asymmetric_covariances_and_bad_batches():
    """Cholesky reads the lower triangle only: an asymmetric Σ or S once gave the MI of its lower half."""
    from bayesense.active import gaussian_mi

    eye1 = torch.eye(1, dtype=F64)
    half = torch.tensor([[1.0, 0.5], [0.0, 1.0]], dtype=F64)
    with pytest.raises(NotPSDError, match="belief_cov is not symmetric"):
        gaussian_mi(half, torch.full((2, 1), 0.1, dtype=F64), eye1)
    with pytest.raises(NotPSDError, match="S is not symmetric"):
        gaussian_mi(eye1, torch.full((1, 2), 0.1, dtype=F64), half)
    with pytest.raises(ShapeError, match="do not broadcast"):
        gaussian_mi(eye1.expand(3, 1, 1), 0.1 * eye1.expand(4, 1, 1), eye1)
    with pytest.raises(ShapeError, match="at least one"):
        gaussian_mi(torch.zeros(0, 0, dtype=F64), torch.zeros(0, 1, dtype=F64), eye1)
    with pytest.raises(ShapeError, match="real numbers"):
        gaussian_mi(torch.eye(1, dtype=torch.bool), 0.1 * eye1, eye1)
    # the closed form of one θ dim and one output: -½ log(1 - c²/(σ² s))
    assert float(gaussian_mi(2.0 * eye1, 0.5 * eye1, 3.0 * eye1)) == pytest.approx(-0.5 * math.log(1 - 0.25 / 6), 1e-14)


def test_information_objective_refuses_loose_shapes_and_bools(model):
    from bayesense.active import InformationObjective

    gp, _, _ = model
    x = torch.tensor([[0.9, 20.0]], dtype=F64)
    ref = InformationObjective(gp, [1.5], [[1.0]])(x)
    for cov in (1.0, [1.0], [[1.0]], np.array([[1.0]])):  # one θ dim: a scalar variance is fine
        assert torch.equal(InformationObjective(gp, [1.5], cov)(x), ref)
    with pytest.raises(ShapeError, match=r"\(1, 1\)"):
        InformationObjective(gp, [1.5], [[1.0, 0.0]])
    with pytest.raises(ShapeError, match="vector"):
        InformationObjective(gp, [[1.5], [2.0]], [[1.0]])
    assert torch.equal(InformationObjective(gp, [[1.5]], [[1.0]])(x), ref)  # one row (1, Du) is the vector
    with pytest.raises(ShapeError, match="uncertain_dims"):
        InformationObjective(gp, [1.5], [[1.0]], uncertain_dims=0)
    with pytest.raises(ShapeError, match="real numbers"):
        InformationObjective(gp, [True], [[1.0]])
    with pytest.raises(ShapeError, match="real numbers"):
        InformationObjective(gp, [1.5 + 1j], [[1.0]])


def test_optimize_action_refuses_a_non_callable_or_non_differentiable_objective(model):
    from bayesense.active import optimize_action

    _, box, _ = model
    with pytest.raises(ConfigError, match="callable"):
        optimize_action(3, box)
    with pytest.raises(ConfigError, match="autograd"):  # was autograd's "element 0 of tensors does not require grad"
        optimize_action(lambda X: torch.zeros(X.shape[0], dtype=F64), box, time_cap_s=math.inf)


@pytest.mark.parametrize("cap", ["0.1", True, None, [0.1]])
def test_time_cap_must_be_a_number(model, cap):
    """A string cap passed the check and failed mid-run, at the first active selection."""
    from bayesense.active import InformationObjective, make_strategy, optimize_action

    gp, box, first = model
    with pytest.raises(ConfigError, match="time_cap_s"):
        make_strategy("active", box, first, gp=gp, time_cap_s=cap)
    with pytest.raises(ConfigError, match="time_cap_s"):
        optimize_action(InformationObjective(gp, [1.5], [[1.0]]), box, time_cap_s=cap)
    for ok in (np.float32(0.25), torch.tensor(0.25), np.array([0.25])):  # numbers, as seeds and steps take them
        assert make_strategy("active", box, first, gp=gp, time_cap_s=ok).time_cap_s == 0.25


def test_scoring_grid_for_refuses_a_non_model_or_bad_dims(model):
    from bayesense.active.optimize import scoring_grid_for

    gp, box, _ = model
    assert scoring_grid_for(gp, box) == scoring_grid_for(gp, box, action_dims=[1, 2])
    with pytest.raises(ConfigError, match="GP"):
        scoring_grid_for("gp", box)
    with pytest.raises(ShapeError, match="action_dims"):
        scoring_grid_for(gp, box, action_dims=[7, 8])


def test_strategies_refuse_bad_steps_and_go_on_past_their_plan(model):
    from bayesense.active import make_strategy

    gp, box, first = model
    g = torch.Generator().manual_seed(0)
    for name in ("random", "grid", "frequency"):
        s = make_strategy(name, box, first, 5)
        for step in (0, -1, 2.5, True, "2"):
            with pytest.raises(ConfigError, match="step must be an integer"):
                s.select(step, None, g)
    grid, freq = make_strategy("grid", box, first, 5), make_strategy("frequency", box, first, 5)
    assert torch.equal(grid.select(2.0, None, g).action, grid.select(2, None, g).action)  # an integral float
    # past the plan: the grid starts its serpentine again, the frequency sweep stays at the top
    assert torch.equal(grid.select(6, None, g).action, grid.select(2, None, g).action)
    assert freq.select(9, None, g).action.tolist() == freq.select(5, None, g).action.tolist() == [1.1, 0.0]


@pytest.mark.parametrize("seed", [-1, 1.5, "3", None, True])
def test_training_data_seed_must_be_a_seed(seed):
    """None wrote a file that no seed reproduces (its marker said --seed None); True was seed 1."""
    from bayesense.sim.bottle_data import collect_training_data

    with pytest.raises(ConfigError, match="seed"):
        collect_training_data(n_points=30, seed=seed)


def test_training_data_progress_and_rig_checked_before_the_work():
    from bayesense.experiments import viscosity as V
    from bayesense.sim.bottle_data import collect_training_data

    with pytest.raises(ConfigError, match="progress"):
        collect_training_data(n_points=30, seed=0, progress=3)
    with pytest.raises(ConfigError, match="rig"):
        collect_training_data(n_points=30, seed=0, rig="rig")
    with pytest.raises(ConfigError, match="progress"):
        V.train_sensor_model(n_points=30, progress=3)
    a = collect_training_data(n_points=30, seed=np.int64(5))
    b = collect_training_data(n_points=30, seed=np.random.default_rng(5))  # a generator stands for its seed
    assert np.array_equal(a.features, b.features)


def test_an_active_strategy_given_a_belief_of_the_wrong_size_says_so(model):
    from bayesense.active import make_strategy
    from bayesense.gaussian import Gaussian

    gp, box, first = model
    s = make_strategy("active", box, first, gp=gp, num_steps=5)
    with pytest.raises(ShapeError, match="the belief has 2 dim.*must have 1 dim"):
        s.select(2, Gaussian.create([1.5, 0.0], torch.eye(2, dtype=F64)), torch.Generator().manual_seed(0))


@pytest.mark.parametrize("shape", [(-1, 3), 5, (2.5, 3), (0, 3), (10**5, 10**5), (True, 3)])
def test_action_grid_checks_its_shape(shape):
    from bayesense.sim.bottle_data import action_grid

    with pytest.raises(ConfigError, match="action grid"):
        action_grid(shape)
    assert action_grid((3, 2)).shape == (6, 2)


def test_write_table_refuses_what_it_would_silently_change(tmp_path):
    from bayesense.tables import numeric_column, read_table, write_table

    for cols, err, match in (({"a": np.array(["x", "y"])}, ShapeError, "strings"),
                             ({"a": np.array([1 + 2j])}, ShapeError, "complex"),
                             ({"a": np.zeros((2, 3)), "b": np.arange(6)}, ShapeError, "1-D"),
                             ({}, ConfigError, "one or more")):
        with pytest.raises(err, match=match):
            write_table(tmp_path / "w.csv", cols)
    p = write_table(tmp_path / "w.csv", {"a": np.array([0.5, 1.5]), "n": np.array([1, 2]), "b": np.array([True, False]),
                                          "v": np.array([[2.0], [3.0]])})  # a column vector (n, 1) is one column
    t = read_table(p)
    assert numeric_column(t, "a").tolist() == [0.5, 1.5] and numeric_column(t, "b").tolist() == [1.0, 0.0]
    assert numeric_column(t, "v").tolist() == [2.0, 3.0]
    pq = pytest.importorskip("pyarrow.parquet")
    q = write_table(tmp_path / "w.parquet", {"t": np.array([1.0, 2.0], dtype=np.float32)})
    assert str(pq.read_table(q).schema.field("t").type) == "float"  # float32 stays float32


def test_the_shared_option_checks():
    """checks.real_or_nan (what the time-cap, tol and rate checks read a number with) and
    checks.check_callback (every progress / on_step option)."""
    from fractions import Fraction

    from bayesense.checks import check_callback, real_or_nan

    for v, want in ((2, 2.0), (np.float32(0.5), 0.5), (torch.tensor(0.25), 0.25), (np.array([3.0]), 3.0),
                    (Fraction(1, 4), 0.25)):
        assert real_or_nan(v) == want
    for v in (True, "1", None, [1.0], np.array([1.0, 2.0]), 1 + 0j):
        assert math.isnan(real_or_nan(v))
    check_callback(None)
    check_callback(print)
    with pytest.raises(ConfigError, match="on_step must be a callable taking a StepRecord or None, got int: 3"):
        check_callback(3, "on_step", "taking a StepRecord")
