"""Bad input at the viscosity experiment's public entry points: typed errors, raised before any state changes.

Covers the black-box review's findings on ``experiments/viscosity.py``, ``viscosity_noise.py``,
``api.py`` and ``io.py`` (numbers in the test names): model files that must not be overwritten (1),
the run belief's checks (2), features that are not band powers (3), beliefs handed out as copies
(4), model-file metadata validated and checksummed (5), seeds (12), ``model_observation``'s shapes
(13), training options (14) and the remaining argument checks (18). State safety is checked against
a reference answer: after a refused call, the next valid update gives exactly (bit for bit) what a
belief that never saw the refused call gives.
"""

from __future__ import annotations

import copy
import json
import math
import shutil

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

from bayesense.api import ViscosityEstimator
from bayesense.errors import (
    ConfigError,
    DataFileError,
    ModelFileError,
    NonFiniteError,
    OutOfDomainError,
    OutputPathError,
    ShapeError,
)
from bayesense.experiments import viscosity as V
from bayesense.experiments.viscosity_noise import RunBelief
from bayesense.io import META_CHECKSUM_KEY, META_KEY, meta_sha256, read_bundle, write_bundle
from bayesense.models import GP

F64 = torch.float64
ACTIONS = [(0.5, 0.0), (0.9, 20.0), (0.95, 10.0)]

pytestmark = pytest.mark.skipif(not V.packaged_model_path().exists(), reason="no shipped viscosity model")


@pytest.fixture(scope="module")
def gp() -> GP:
    """The shipped model: whitening and the grasp-bias noise model, i.e. every path of the belief."""
    return V.load_sensor_model(V.packaged_model_path())


@pytest.fixture(scope="module")
def feats() -> list[np.ndarray]:
    """Features of three recordings of a 300 cSt bottle at :data:`ACTIONS` (normalized band powers)."""
    from bayesense.features.tactile import features_from_texels
    from bayesense.sim.bottle import BottleRig

    rig = BottleRig()
    return [features_from_texels(rig.record(300.0, f, a, i).texels) for i, (f, a) in enumerate(ACTIONS)]


@pytest.fixture(scope="module")
def obs(gp, feats) -> list[torch.Tensor]:
    return [V.model_observation(gp, y, a) for y, a in zip(feats, ACTIONS, strict=True)]


def _x(i: int) -> torch.Tensor:
    return torch.tensor(ACTIONS[i], dtype=F64)


def _snapshot(rb: RunBelief):
    return rb.state.mean.clone(), rb.state.cov.clone(), rb.actions.clone()


def _assert_same(rb: RunBelief, snap) -> None:
    m, P, X = snap
    assert torch.equal(rb.state.mean, m) and torch.equal(rb.state.cov, P) and torch.equal(rb.actions, X)


def _header(path) -> tuple[dict, dict]:
    with safe_open(str(path), framework="pt") as f:
        return {k: f.get_tensor(k).clone() for k in f.keys()}, json.loads(f.metadata()[META_KEY])


# ------------------------------------------------------------------------------------------------
# 1: save_sensor_model never replaces what is not a viscosity model, never writes non-finite parameters
# ------------------------------------------------------------------------------------------------
def test_1_save_refuses_to_overwrite_files_that_are_not_viscosity_models(gp, tmp_path):
    csv = tmp_path / "data.csv"
    csv.write_text("a,b\n1,2\n")
    with pytest.raises(OutputPathError, match="refusing to overwrite"):
        V.save_sensor_model(gp, csv)
    assert csv.read_text() == "a,b\n1,2\n"
    folder = tmp_path / "proj"
    folder.mkdir()
    (folder / "model.safetensors").write_bytes(b"someone else's file")
    with pytest.raises(OutputPathError, match="refusing to overwrite"):
        V.save_sensor_model(gp, folder)
    assert (folder / "model.safetensors").read_bytes() == b"someone else's file"
    soft = tmp_path / "sr.safetensors"  # a bayesense model, but the soft robot's
    shutil.copyfile(V.packaged_model_path().parent.parent / "softrobot" / "sensor_gp.safetensors", soft)
    before = soft.read_bytes()
    with pytest.raises(OutputPathError, match="not a viscosity sensor model"):
        V.save_sensor_model(gp, soft)
    assert soft.read_bytes() == before
    with pytest.raises(OutputPathError):
        V.save_sensor_model(gp, "/dev/null")
    # a new path, and then the viscosity model just written, may be (over)written
    new = V.save_sensor_model(gp, tmp_path / "m")
    assert new == tmp_path / "m" / "model.safetensors"
    assert V.save_sensor_model(gp, tmp_path / "m") == new
    assert V.load_sensor_model(new).meta == gp.meta


def test_1_save_refuses_non_finite_parameters_and_bad_arguments_before_writing(gp, tmp_path):
    nan = gp.with_params(noise_var=torch.tensor(float("nan"), dtype=F64))
    with pytest.raises(NonFiniteError, match="noise_var"):
        V.save_sensor_model(nan, tmp_path / "nan")
    inf = gp.with_params(beta=gp.params.beta.clone().index_fill_(0, torch.tensor([3]), math.inf))
    with pytest.raises(NonFiniteError, match="beta"):
        V.save_sensor_model(inf, tmp_path / "inf")
    with pytest.raises(ConfigError, match="GP"):
        V.save_sensor_model("not a model", tmp_path / "x")
    with pytest.raises(ConfigError, match="JSON"):
        V.save_sensor_model(GP(gp.params, gp.hyper, meta={**gp.meta, "tags": {1, 2}}), tmp_path / "set")
    bad_meta = copy.deepcopy(gp.meta)
    bad_meta["observation_transform"]["floor"] = -1.0  # a model load would refuse
    with pytest.raises(ModelFileError, match="floor"):
        V.save_sensor_model(GP(gp.params, gp.hyper, meta=bad_meta), tmp_path / "floor")
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing written, not even a folder


# ------------------------------------------------------------------------------------------------
# 5: the metadata is validated at load and covered by a checksum
# ------------------------------------------------------------------------------------------------
def test_5_shipped_model_header_carries_a_valid_meta_checksum():
    _, head = _header(V.packaged_model_path())
    assert head[META_CHECKSUM_KEY] == meta_sha256(head)
    assert "tensors_sha256" in head


def test_5_write_bundle_checksums_the_header_and_read_bundle_verifies_it(tmp_path):
    p = tmp_path / "b.safetensors"
    tensors = {"w": torch.arange(4, dtype=F64)}
    # tuples and non-string keys are stored as JSON reads them back, so the checksum still matches
    write_bundle(p, tensors, {"format": "t", "format_version": 1, "cfg": {"a": (1, 2), 10: "x", 9: "y"}})
    _, meta = read_bundle(p, "t", 1)
    assert meta["cfg"] == {"a": [1, 2], "10": "x", "9": "y"} and META_CHECKSUM_KEY not in meta
    t, head = _header(p)
    head["cfg"]["a"] = [1, 3]  # edited after saving: refused
    save_file(t, str(p), metadata={META_KEY: json.dumps(head)})
    with pytest.raises(ModelFileError, match="header"):
        read_bundle(p, "t", 1)
    del head[META_CHECKSUM_KEY]  # a file written before the header checksum: loads
    save_file(t, str(p), metadata={META_KEY: json.dumps(head)})
    assert read_bundle(p, "t", 1)[1]["cfg"]["a"] == [1, 3]


def test_5_an_edited_header_of_a_checksummed_model_is_refused(gp, tmp_path):
    t, head = _header(V.packaged_model_path())
    head["meta"]["grasp_bias"]["theta_jitter"] = 0.5  # plausible, but not what was saved
    p = tmp_path / "edited.safetensors"
    save_file(t, str(p), metadata={META_KEY: json.dumps(head)})
    with pytest.raises(ModelFileError, match="header"):
        V.load_sensor_model(p)


def _edit(path, name: str, fn):
    """The shipped model with its metadata edited by ``fn`` and without the header checksum (a
    file from before it), written to ``path / name``."""
    t, head = _header(V.packaged_model_path())
    head.pop(META_CHECKSUM_KEY)
    fn(head["meta"])
    p = path / f"{name}.safetensors"
    save_file(t, str(p), metadata={META_KEY: json.dumps(head)})
    return p


def _tr(m):
    return m["observation_transform"]


@pytest.mark.parametrize(("name", "fn", "field"), [
    ("no_floor", lambda m: _tr(m).pop("floor"), "observation_transform.floor"),
    ("floor_str", lambda m: _tr(m).__setitem__("floor", "x"), "observation_transform.floor"),
    ("floor_negative", lambda m: _tr(m).__setitem__("floor", -1.0), "observation_transform.floor"),
    ("transform_list", lambda m: m.__setitem__("observation_transform", [1]), "observation_transform"),
    ("transform_unknown", lambda m: _tr(m).__setitem__("name", "sqrt"), "observation_transform.name"),
    ("whitening_5", lambda m: _tr(m)["whitening"].__setitem__("center", [0.0] * 5),
     "observation_transform.whitening.center"),
    ("whitening_junk", lambda m: _tr(m).__setitem__("whitening", {"center": 1}), "observation_transform.whitening"),
    ("grasp_bias_list", lambda m: m.__setitem__("grasp_bias", [1, 2]), "grasp_bias"),
    ("grasp_bias_junk", lambda m: m.__setitem__("grasp_bias", {"noise_cov": "x"}), "grasp_bias"),
    ("theta_jitter_huge", lambda m: m["grasp_bias"].__setitem__("theta_jitter", 1e6), "grasp_bias.theta_jitter"),
    ("theta_jitter_negative", lambda m: m["grasp_bias"].__setitem__("theta_jitter", -1.0), "grasp_bias"),
    ("box_str", lambda m: m.__setitem__("box_lower", "ab"), "box_lower"),
    ("box_nan", lambda m: m.__setitem__("box_lower", [float("nan"), -25.0]), "box_lower"),
    ("box_3", lambda m: m.__setitem__("box_upper", [1.1, 25.0, 1.0]), "box_upper"),
    ("box_inverted", lambda m: m.__setitem__("box_lower", [2.0, 30.0]), "box_lower"),
    ("box_wider", lambda m: (m.__setitem__("box_lower", [0.1, -90.0]), m.__setitem__("box_upper", [3.0, 90.0])),
     "box_lower/box_upper"),
    ("first_action_out", lambda m: m.__setitem__("first_action", [5.0, 0.0]), "first_action"),
    ("theta_range", lambda m: m.__setitem__("theta_range", [3.0, 0.0]), "theta_range"),
])
def test_5_load_validates_the_metadata_and_names_the_field(tmp_path, name, fn, field):
    p = _edit(tmp_path, name, fn)
    with pytest.raises(ModelFileError) as info:
        V.load_sensor_model(p)
    assert f"'{field}'" in str(info.value)
    assert str(p) in str(info.value)


def test_5_without_any_checksum_a_negative_signal_variance_is_refused_at_load(tmp_path):
    t, head = _header(V.packaged_model_path())
    head.pop(META_CHECKSUM_KEY)
    head.pop("tensors_sha256")
    p = tmp_path / "neg.safetensors"
    save_file({**t, "signal_var": -t["signal_var"]}, str(p), metadata={META_KEY: json.dumps(head)})
    with pytest.raises(ModelFileError, match="signal_var"):
        V.load_sensor_model(p)
    save_file(t, str(p), metadata={META_KEY: json.dumps(head)})  # the same file, unedited: loads
    assert V.load_sensor_model(p).kind == head["kind"]


def test_5_in_memory_models_get_the_same_checks(gp):
    meta = copy.deepcopy(gp.meta)
    meta["box_upper"] = [0.2, 25.0]
    with pytest.raises(ModelFileError, match="box_lower"):
        ViscosityEstimator(GP(gp.params, gp.hyper, meta=meta))


# ------------------------------------------------------------------------------------------------
# 2: RunBelief refuses bad input before touching its state
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("prior", [(1.5, -1.0), (1.5, 0.0), (float("nan"), 1.0), (1.5, math.inf), (1.5,),
                                   (1.5, 1.0, 2.0), "ab", 1.5])
def test_2_run_belief_refuses_a_bad_prior_at_construction(gp, prior):
    with pytest.raises(ConfigError, match="prior"):
        RunBelief(gp, prior)


@pytest.mark.parametrize(("x", "y", "error"), [
    (None, float("nan"), NonFiniteError),
    (None, math.inf, NonFiniteError),
    ((5.0, 90.0), None, OutOfDomainError),
    ((0.3 - 1e-6, 0.0), None, OutOfDomainError),
    ((float("nan"), 0.0), None, NonFiniteError),
    ((0.9, 20.0, 1.0), None, ShapeError),
    (None, "short", ShapeError),
])
def test_2_a_refused_update_leaves_the_belief_exactly_as_it_was(gp, obs, x, y, error):
    rb, ref = RunBelief(gp, (1.5, 1.0)), RunBelief(gp, (1.5, 1.0))
    rb.update(_x(0), obs[0])
    ref.update(_x(0), obs[0])
    rb.prepare(_x(1))  # prepared work survives a refused update too
    snap = _snapshot(rb)
    bad_x = _x(1) if x is None else torch.tensor(x, dtype=F64)
    if y is None:
        bad_y = obs[1]
    elif y == "short":
        bad_y = obs[1][:10]
    else:
        bad_y = obs[1].clone()
        bad_y[4] = y
    with pytest.raises(error):
        rb.update(bad_x, bad_y)
    _assert_same(rb, snap)
    ll = rb.update(_x(1), obs[1])
    assert rb.used_prepared
    assert ll == ref.update(_x(1), obs[1])
    assert torch.equal(rb.state.mean, ref.state.mean) and torch.equal(rb.state.cov, ref.state.cov)


@pytest.mark.parametrize(("x", "error"), [((float("nan"), 0.0), NonFiniteError), ((5.0, 90.0), OutOfDomainError),
                                          ((0.5,), ShapeError)])
def test_2_prepare_and_predict_refuse_bad_actions(gp, obs, x, error):
    rb = RunBelief(gp, (1.5, 1.0))
    rb.update(_x(0), obs[0])
    snap = _snapshot(rb)
    with pytest.raises(error):
        rb.prepare(torch.tensor(x, dtype=F64))
    with pytest.raises(error):
        rb.predict_observation(torch.tensor(x, dtype=F64))
    _assert_same(rb, snap)


def test_2_a_model_without_noise_model_refuses_bad_input_too(gp, obs):
    plain = GP(gp.params, gp.hyper, meta={k: v for k, v in gp.meta.items() if k != "grasp_bias"})
    rb = RunBelief(plain, (1.5, 1.0))
    assert rb.bias is None
    rb.update(_x(0), obs[0])
    snap = _snapshot(rb)
    bad = obs[1].clone()
    bad[0] = float("nan")
    with pytest.raises(NonFiniteError):
        rb.update(_x(1), bad)
    with pytest.raises(OutOfDomainError):
        rb.update(torch.tensor([5.0, 90.0], dtype=F64), obs[1])
    with pytest.raises(NonFiniteError):
        rb.prepare(torch.tensor([float("nan"), 0.0], dtype=F64))
    _assert_same(rb, snap)


# ------------------------------------------------------------------------------------------------
# 4: beliefs handed out are copies
# ------------------------------------------------------------------------------------------------
def test_4_theta_and_estimator_belief_are_copies_that_later_updates_leave_alone(gp, feats, obs):
    rb = RunBelief(gp, (1.5, 1.0))
    rb.update(_x(0), obs[0])
    kept = rb.theta
    m0, v0 = float(kept.mean[0]), float(kept.cov[0, 0])
    rb.update(_x(1), obs[1])
    assert (float(kept.mean[0]), float(kept.cov[0, 0])) == (m0, v0)
    assert float(rb.theta.cov[0, 0]) != v0
    est = ViscosityEstimator(gp, strategy="random")
    history = []
    for y, a in zip(feats, ACTIONS, strict=True):
        e = est.update(a, y)
        history.append((est.belief, e))
    for b, e in history:  # each belief kept says what its step's Estimate said
        assert (float(b.mean[0]), float(b.cov[0, 0])) == (e.mean, e.variance)
    assert len({e.variance for _, e in history}) == len(history)


# ------------------------------------------------------------------------------------------------
# 3 and 13: features must be normalized band powers of the model's size; the action must fit
# ------------------------------------------------------------------------------------------------
def test_3_estimator_refuses_features_that_are_not_band_powers_and_keeps_its_belief(gp, feats):
    est = ViscosityEstimator(gp, strategy="random")
    est.update(ACTIONS[0], feats[0])
    ref = ViscosityEstimator(gp, strategy="random")
    ref.update(ACTIONS[0], feats[0])
    before = est.belief
    for bad in (feats[1] * 100, np.zeros(11), -feats[1], np.full(11, 1.5)):
        with pytest.raises(OutOfDomainError, match="band powers"):
            est.update(ACTIONS[1], bad)
        assert est.step_count == 1
        assert torch.equal(est.belief.mean, before.mean) and torch.equal(est.belief.cov, before.cov)
    e, r = est.update(ACTIONS[1], feats[1]), ref.update(ACTIONS[1], feats[1])
    assert (e.mean, e.variance, e.step) == (r.mean, r.variance, r.step)


def test_3_model_observation_applies_the_feature_table_rule(gp, feats):
    x = ACTIONS[1]
    for bad in (feats[1] * 100, np.zeros(11), -feats[1]):
        with pytest.raises(OutOfDomainError, match="band powers"):
            V.model_observation(gp, bad, x)
    rows = np.vstack([feats[1], feats[1] * 0])
    with pytest.raises(OutOfDomainError, match="all zeros"):
        V.model_observation(gp, rows, np.array([x, x]))
    edge = np.zeros(11)
    edge[3] = 1 + 1e-10  # within the table's 1e-9 tolerance, as estimate_from_file accepts it
    assert torch.isfinite(V.model_observation(gp, edge, x)).all()
    edge[3] = 1 + 1e-8
    with pytest.raises(OutOfDomainError):
        V.model_observation(gp, edge, x)


def test_3_features_must_sum_to_1_within_6e_3(gp, feats):
    """Each value in [0, 1] is not enough: a row of band powers sums to 1 (within BAND_SUM_TOL = 6e-3,
    so values written with 3 decimals pass: 11 roundings of at most 5e-4). The estimator refuses the
    rest and keeps its belief."""
    from bayesense.tables import BAND_SUM_TOL

    assert BAND_SUM_TOL == 6e-3 and 11 * 0.5e-3 < BAND_SUM_TOL
    x = ACTIONS[1]
    with pytest.raises(OutOfDomainError, match="sums to 5.5"):
        V.model_observation(gp, np.full(11, 0.5), x)
    rows = np.vstack([feats[1], feats[1] * 1.01])
    with pytest.raises(OutOfDomainError, match="observation row 2 sums to 1.01"):
        V.model_observation(gp, rows, np.array([x, x]))
    for y in (np.round(feats[1], 3), np.round(feats[1], 4), feats[1] * (1 + 5.5e-3), feats[1] * (1 - 5.5e-3)):
        assert torch.isfinite(V.model_observation(gp, y, x)).all()
    with pytest.raises(OutOfDomainError, match="sums to 1.007"):
        V.model_observation(gp, feats[1] * 1.007, x)
    est = ViscosityEstimator(gp, strategy="random")
    with pytest.raises(OutOfDomainError, match="sums to"):
        est.update(x, feats[1] * 0.9)
    assert est.step_count == 0


def test_3_estimate_from_file_refuses_the_same_rows(gp, feats, tmp_path):
    from bayesense.tables import write_csv

    def write(ys):
        cols = {"frequency_hz": np.array([a[0] for a in ACTIONS]), "angle_deg": np.array([a[1] for a in ACTIONS])}
        cols.update({f"y{k}": np.array([y[k] for y in ys]) for k in range(11)})
        return write_csv(tmp_path / "obs.csv", cols)

    assert len(V.estimate_from_file(gp, write(feats)).steps) == 3
    with pytest.raises(DataFileError, match="band powers"):
        V.estimate_from_file(gp, write([feats[0], feats[1] * 100, feats[2]]))
    with pytest.raises(DataFileError, match="step 2 holds only zeros"):
        V.estimate_from_file(gp, write([feats[0], np.zeros(11), feats[2]]))


@pytest.mark.parametrize(("y", "x", "error"), [
    ("5", (0.9, 20.0), ShapeError),
    ("12", (0.9, 20.0), ShapeError),
    ("ok", (0.5,), ShapeError),
    ("ok", (0.5, 0.0, 1.0), ShapeError),
    ("ok", (float("nan"), 0.0), NonFiniteError),
    ("ok", (5.0, 90.0), OutOfDomainError),
    ("abc", (0.9, 20.0), ShapeError),
])
def test_13_model_observation_checks_sizes_and_the_action(gp, feats, y, x, error):
    yy = {"5": feats[1][:5], "12": np.r_[feats[1], 0.0], "ok": feats[1], "abc": "abc"}[y]
    with pytest.raises(error):
        V.model_observation(gp, yy, x)


def test_13_model_observation_takes_tensors_with_gradients(gp, feats):
    y = torch.tensor(feats[1], requires_grad=True)
    x = torch.tensor(ACTIONS[1], dtype=F64, requires_grad=True)
    assert torch.equal(V.model_observation(gp, y, x), V.model_observation(gp, feats[1], ACTIONS[1]))


# ------------------------------------------------------------------------------------------------
# 12: seeds
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [-1, "a", 1.5, None, True, 2**63])
def test_12_seeds_must_be_non_negative_integers(gp, seed):
    with pytest.raises(ConfigError, match="seed"):
        V.run_estimation(gp, 300.0, "random", 1, seed=seed)
    with pytest.raises(ConfigError, match="seed"):
        ViscosityEstimator(gp, seed=seed)
    with pytest.raises(ConfigError, match="seed"):
        V.train_sensor_model(seed=seed, n_points=30)


def test_12_a_numpy_integer_seed_is_the_same_seed(gp):
    a = V.run_estimation(gp, 300.0, "random", 2, seed=np.int64(7))
    b = V.run_estimation(gp, 300.0, "random", 2, seed=7)
    assert [(s.mean, s.variance) for s in a.steps] == [(s.mean, s.variance) for s in b.steps]


# ------------------------------------------------------------------------------------------------
# 14: training options
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("vf", [float("nan"), -0.5, 0.0, 1.0, 2.0, "a", True])
def test_14_valid_fraction_must_be_a_share_in_0_1(vf):
    with pytest.raises(ConfigError, match="valid_fraction"):
        V.train_sensor_model(n_points=30, valid_fraction=vf)


def test_14_a_valid_fraction_that_holds_out_everything_is_named():
    with pytest.raises(ConfigError, match="valid_fraction=0.99 holds out all"):
        V.train_sensor_model(n_points=30, valid_fraction=0.99)


def test_14_check_points_names_the_library_argument():
    with pytest.raises(ConfigError, match="n_points"):
        V.check_points(29)


# ------------------------------------------------------------------------------------------------
# 18: the other arguments of save/load, landscape, estimate_from_file and ViscosityEstimator.update
# ------------------------------------------------------------------------------------------------
def test_18_load_refuses_a_path_that_is_not_a_path():
    with pytest.raises(ConfigError, match="path"):
        V.load_sensor_model(5)


@pytest.mark.parametrize(("args", "kw", "match"), [
    ((1.5, 1.0, 0), {}, "n must"), ((1.5, 1.0, 2.5), {}, "n must"), ((1.5, 1.0, -3), {}, "n must"),
    ((1.5, 0.0, 5), {}, "prior"), ((1.5, -1.0, 5), {}, "prior"), ((float("nan"), 1.0, 5), {}, "prior"),
    ((50.0, 1.0, 5), {}, "prior mean"), ((1.5, 1.0, 5), {"chunk": 0}, "chunk"),
])
def test_18_landscape_checks_its_arguments(gp, args, kw, match):
    with pytest.raises(ConfigError, match=match):
        V.landscape(gp, *args, **kw)


def test_18_estimate_from_file_refuses_unknown_column_options(gp, tmp_path):
    with pytest.raises(ConfigError, match="foo"):
        V.estimate_from_file(gp, tmp_path / "never_read.csv", columns={"foo": 1})
    with pytest.raises(ConfigError, match="columns"):
        V.estimate_from_file(gp, tmp_path / "never_read.csv", columns=["y"])
    with pytest.raises(ConfigError, match="on_step"):
        V.estimate_from_file(gp, tmp_path / "never_read.csv", on_step="print")


def test_18_run_estimation_refuses_a_rig_or_callback_of_the_wrong_kind(gp):
    with pytest.raises(ConfigError, match="rig"):
        V.run_estimation(gp, 300.0, "random", 1, rig="x")
    with pytest.raises(ConfigError, match="on_step"):
        V.run_estimation(gp, 300.0, "random", 1, on_step="x")
    with pytest.raises(ConfigError, match="GP"):
        V.run_estimation("x", 300.0, "random", 1)


def test_18_estimator_update_reports_the_shape_it_was_given(gp, feats):
    est = ViscosityEstimator(gp, strategy="random")
    with pytest.raises(ShapeError, match=r"\(2, 2\)"):
        est.update([[0.5, 0.0], [0.6, 0.0]], feats[0])
    with pytest.raises(ShapeError, match=r"\(2, 11\)"):
        est.update(ACTIONS[0], np.vstack([feats[0], feats[0]]))
    assert est.step_count == 0 and float(est.belief.cov[0, 0]) == 1.0
    # gradients are dropped, not an error
    e = est.update(torch.tensor(ACTIONS[0], dtype=F64, requires_grad=True), torch.tensor(feats[0], requires_grad=True))
    assert e.step == 1


# ---------------------------------------------------------------------------------------------
# valid inputs the checks must let through (review of session 13)
# ---------------------------------------------------------------------------------------------


def test_float32_actions_on_the_box_edge_are_accepted_and_clamped(gp, feats):
    """``torch.tensor([1.1, 25.0])`` is float32: 1.10000002 lies 2.4e-8 above the box. It is on the
    edge, not outside: every entry point accepts it and uses the edge itself (same numbers as the
    float64 action); a value 1e-4 out is still refused."""
    from bayesense.active.box import edge_tolerance
    from bayesense.sim.bottle import check_action

    x32 = torch.tensor([1.1, 25.0])
    assert x32.dtype == torch.float32 and float(x32[0]) > 1.1
    x64 = torch.tensor([1.1, 25.0], dtype=F64)
    y = feats[0]
    np.testing.assert_array_equal(V.model_observation(gp, y, x32).numpy(), V.model_observation(gp, y, x64).numpy())
    a, b = RunBelief(gp, V.PRIOR), RunBelief(gp, V.PRIOR)
    yo = V.model_observation(gp, y, x64)
    assert a.update(x32, yo) == b.update(x64, yo)
    torch.testing.assert_close(a.state.mean, b.state.mean, rtol=0, atol=0)
    np.testing.assert_array_equal(a.actions.numpy(), [[1.1, 25.0]])
    assert V.model_box(gp).validate(x32).tolist() == [1.1, 25.0]
    f, phi = check_action(np.float32(1.1), np.float32(-25.0))
    assert float(f) == 1.1 and float(phi) == -25.0
    # the tolerance is a few float32 ulps, not a loophole
    tol = edge_tolerance(V.BOX.lower, V.BOX.upper)
    assert tol[0] < 1e-6 and tol[1] < 2e-5
    with pytest.raises(OutOfDomainError):
        V.model_observation(gp, y, torch.tensor([1.1 + 1e-4, 25.0], dtype=F64))
    with pytest.raises(OutOfDomainError):
        RunBelief(gp, V.PRIOR).update(torch.tensor([1.1, 25.0 + 1e-3], dtype=F64), yo)
    with pytest.raises(OutOfDomainError):
        check_action(1.1 + 1e-4, 0.0)


def test_a_one_row_action_with_one_observation(gp, feats):
    y = feats[1]
    np.testing.assert_array_equal(V.model_observation(gp, y, np.array([ACTIONS[1]])).numpy(),
                                  V.model_observation(gp, y, np.array(ACTIONS[1])).numpy())


def test_metadata_set_by_hand_as_numpy_is_usable(gp):
    """A box set in memory as numpy arrays (a file holds JSON lists) is checked as numbers."""
    g = GP(gp.params, gp.hyper, meta={**gp.meta, "box_lower": np.array([0.4, -20.0]),
                                      "box_upper": np.array([1.0, 20.0])})
    V.check_sensor_meta(g)
    assert V.model_box(g).lower == (0.4, -20.0)
    with pytest.raises(ModelFileError, match="box_lower"):
        V.check_sensor_meta(GP(gp.params, gp.hyper, meta={**gp.meta, "box_lower": np.array([1.05, -20.0]),
                                                           "box_upper": np.array([1.0, 20.0])}))


# ------------------------------------------------------------------------------------------------
# session 20's API review: strings and booleans as numbers, loose shapes, beliefs far outside the model
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("prior", ["12", {"a": 1, "b": 2}, ("1.5", "1.0"), (True, True), (1.5 + 0j, 1.0), 3.0])
def test_prior_must_be_two_real_numbers(gp, prior):
    """``prior="12"`` was read as mean 1, variance 2; a dict raised KeyError."""
    with pytest.raises(ConfigError, match="two real numbers"):
        ViscosityEstimator(model=gp, prior=prior)
    with pytest.raises(ConfigError, match="two real numbers"):
        V.landscape(gp, *prior, n=3) if isinstance(prior, tuple) else V.check_run_options(30.0, prior=prior)


def test_prior_given_as_arrays_is_the_same_prior(gp):
    assert V._check_prior(np.array([1.5, 1.0])) == V._check_prior(torch.tensor([1.5, 1.0])) == (1.5, 1.0)


@pytest.mark.parametrize("cst", [True, "300", None, [30.0]])
def test_viscosity_must_be_a_number(gp, cst):
    """``run_estimation(gp, True)`` ran a 1 cSt bottle and ``check_liquid("300")`` a 300 cSt one."""
    with pytest.raises(OutOfDomainError, match="viscosity"):
        V.run_estimation(gp, cst, strategy="random", steps=1)
    with pytest.raises(OutOfDomainError, match="viscosity"):
        V.check_liquid(cst)
    assert V.check_liquid(np.float64(30.0)) == V.check_liquid(30)


@pytest.mark.parametrize("shape", [(2, 1), (1, 1, 2)])
def test_estimator_action_must_be_one_action(gp, feats, shape):
    est = ViscosityEstimator(model=gp, strategy="random")
    with pytest.raises(ShapeError, match=r"shape \(2,\) or \(1, 2\)"):
        est.update(np.reshape([0.5, 0.0], shape), feats[0])
    with pytest.raises(ShapeError, match=r"shape \(11,\) or \(1, 11\)"):
        est.update((0.5, 0.0), feats[0][:, None])
    with pytest.raises(ShapeError, match="real numbers"):
        est.update((True, False), feats[0])
    with pytest.raises(ShapeError, match="real numbers"):
        est.update((0.5 + 1j, 0.0), feats[0])
    assert est.step_count == 0
    a = est.update([[0.5, 0.0]], feats[0][None, :])  # one row of each is one action, one observation
    b = ViscosityEstimator(model=gp, strategy="random").update((0.5, 0.0), feats[0])
    assert (a.mean, a.variance) == (b.mean, b.variance)


def test_a_belief_far_outside_the_model_warns(gp, feats, tmp_path):
    """Band powers unlike any recording (all power in the last bin) drive the mean below 0.1 cSt:
    each such update warns; updates on the rig's own recordings do not."""
    import warnings

    from bayesense.errors import ExtrapolationWarning
    from bayesense.tables import write_csv

    est = ViscosityEstimator(model=gp, strategy="random", seed=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the rig's recordings: no warning of any kind
        for a, y in zip(ACTIONS, feats, strict=True):
            e = est.update(a, y)
    assert -1 <= e.mean <= 4
    est = ViscosityEstimator(model=gp, strategy="random", seed=1)
    y = np.eye(11)[10]
    with pytest.warns(ExtrapolationWarning, match="outside \\[-1, 4\\].*extrapolation"):
        for a in ACTIONS * 4:
            e = est.update(a, y)
    assert e.mean < -1
    rows = np.array(ACTIONS * 4)
    cols = {"frequency_hz": rows[:, 0], "angle_deg": rows[:, 1]} | {f"y{k}": np.full(len(rows), y[k]) for k in range(11)}
    path = write_csv(tmp_path / "far.csv", cols)
    with pytest.warns(ExtrapolationWarning) as rec:
        res = V.estimate_from_file(gp, path)
    assert len(rec) == 1 and res.steps[-1].mean == pytest.approx(e.mean, abs=1e-12)  # once per file


def test_cli_shows_a_warning_as_one_line(gp, tmp_path, capsys, monkeypatch):
    from bayesense import cli
    from bayesense.tables import write_csv

    rows = np.array(ACTIONS * 4)
    y = np.eye(11)[10]
    cols = {"frequency_hz": rows[:, 0], "angle_deg": rows[:, 1]} | {f"y{k}": np.full(len(rows), y[k]) for k in range(11)}
    path = write_csv(tmp_path / "far.csv", cols)
    d = tmp_path / "m"
    V.save_sensor_model(gp, d)
    rc = cli.main(["viscosity", "estimate", "--observations", str(path), "--model", str(d)])
    err = capsys.readouterr().err
    assert rc == 0
    lines = [ln for ln in err.splitlines() if "warning" in ln]
    assert len(lines) == 1 and lines[0].startswith("warning: step ") and "extrapolation" in lines[0]
    assert "ExtrapolationWarning" not in err and ".py:" not in err  # not Python's path:line form


@pytest.mark.parametrize("y", ["abc", np.float64(1.0), np.ones((2, 2, 11)) / 11, [True] + [False] * 10])
def test_check_band_powers_refuses_what_is_not_a_vector_or_rows_of_numbers(y):
    with pytest.raises(ShapeError):
        V.check_band_powers(y)
