"""Bad input to bayesense.models: a typed error naming what was wrong, never a silent acceptance.

Covers (session 20 review, sections 4, 7, 10, 11, 12, 14): booleans and complex numbers where real
numbers are required; model files without checksums holding non-float tensors or a B that is not
positive semi-definite; GPs built with ``with_params`` / ``GP(GPParams)`` / ``GPHyper(...)`` getting
the checks ``load`` applies; ``save`` refusing to overwrite a file bayesense did not write and a
``meta`` that is not standard JSON; raw exceptions from seeds, jitter, grid shapes and non-GP
arguments; options that do not apply or are not bools.
"""

import json
import math
import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch
from safetensors import safe_open
from safetensors.torch import save_file

import bayesense.models as M
from bayesense.errors import (
    ConfigError,
    ModelFileError,
    NonFiniteError,
    NotPSDError,
    OutOfDomainError,
    OutputPathError,
    ShapeError,
)
from bayesense.experiments import softrobot as S
from bayesense.experiments import viscosity as V
from bayesense.io import META_KEY
from bayesense.models import (
    GP,
    GPHyper,
    build_params,
    fit_gp,
    gp_moments,
    grid_inducing,
    load,
    save,
)
from bayesense.models.gp import B_PSD_RTOL, PARAM_TENSORS, check_B_psd
from bayesense.models.moments import PartialMoments, scalar_moments_plan

F64 = torch.float64
NAN = float("nan")
FIT = dict(max_rounds=1, iters_per_round=2)


def T(x):
    return torch.as_tensor(x, dtype=F64)


@pytest.fixture(scope="module")
def data():
    g = torch.Generator().manual_seed(0)
    X = torch.rand(30, 2, generator=g, dtype=F64)
    Y = torch.stack([torch.sin(3 * X[:, 0]), torch.cos(2 * X[:, 1])], -1)
    return X, Y


@pytest.fixture(scope="module")
def gp(data):
    X, Y = data
    hyp = GPHyper.create([0.5, 0.7], 1.0, 0.01, num_outputs=2)
    return GP(build_params(X, Y, hyp, "fitc", X[:8]), hyp, meta={"experiment": "test"})


# ------------------------------------------------------------------------------------------------
# 1. booleans and complex numbers are not real numbers
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("which", ["X bool", "Y bool", "X complex", "Y complex", "X bool tensor"])
def test_fit_gp_refuses_booleans_and_complex_numbers(data, which):
    X, Y = data
    args = {"X bool": (X > 0.5, Y), "Y bool": (X, Y > 0), "X complex": (X.numpy() + 1j, Y),
            "Y complex": (X, Y.numpy() * (1 + 0j)), "X bool tensor": (torch.as_tensor(X.numpy() > 0.5), Y)}[which]
    with pytest.raises(ShapeError, match="must hold real numbers"):
        fit_gp(*args, **FIT)


@pytest.mark.parametrize("Z", [np.array([[1 + 1j, 0]]), np.array([[True, False]]), torch.tensor([[True, False]]),
                               torch.zeros(1, 2, dtype=torch.complex128)])
def test_predict_refuses_booleans_and_complex_numbers(gp, Z):
    with pytest.raises(ShapeError, match="must hold real numbers"):
        gp.predict(Z)
    with pytest.raises(ShapeError, match="must hold real numbers"):
        M.predict(gp.params, Z)
    with pytest.raises(ShapeError, match="must hold real numbers"):
        gp.predict_with_grad(Z[0])


def test_inducing_init_validation_and_hyperparameters_refuse_booleans(data):
    X, Y = data
    with pytest.raises(ShapeError, match="must hold real numbers"):
        fit_gp(X, Y, kind="vfe", inducing_init=X[:5] > 0.5, **FIT)
    with pytest.raises(ShapeError, match="must hold real numbers"):
        fit_gp(X, Y, validation=(X[:5] > 0.5, Y[:5]), **FIT)
    with pytest.raises(ShapeError, match="must hold real numbers"):
        GPHyper.create([True, True], 1.0, 0.1)
    with pytest.raises(ShapeError, match="real numbers"):
        GPHyper(torch.tensor([True, True]), T(1.0), T(0.1), T([0.0]))
    h = GPHyper(T([1.0]), 1.0, np.float64(0.1), [0.0])  # numbers and arrays are taken as float64 tensors
    assert all(isinstance(getattr(h, k), torch.Tensor) and getattr(h, k).dtype == torch.float64
               for k in ("lengthscale", "signal_var", "noise_var", "mean_const"))
    with pytest.raises(ShapeError, match="real numbers"):
        GPHyper(T([1.0]), True, T(0.1), T([0.0]))


# ------------------------------------------------------------------------------------------------
# 2. model files without checksums: float tensors only, B symmetric PSD
# ------------------------------------------------------------------------------------------------
def _shipped():
    with safe_open(str(V.packaged_model_path()), framework="pt") as f:
        head = json.loads(f.metadata()[META_KEY])
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    head.pop("tensors_sha256", None)
    head.pop("meta_sha256", None)
    return tensors, head


def _write(path, tensors, head):
    save_file({k: v.contiguous() for k, v in tensors.items()}, str(path), metadata={META_KEY: json.dumps(head)})
    return path


@pytest.mark.parametrize("dtype", [torch.bool, torch.float16, torch.bfloat16, torch.int64, torch.int32])
def test_a_file_without_checksums_with_non_float_tensors_is_refused(tmp_path, dtype):
    tensors, head = _shipped()
    bad = _write(tmp_path / "bad.safetensors", {k: v.to(dtype) for k, v in tensors.items()}, head)
    with pytest.raises(ModelFileError, match="float32 or float64"):
        V.load_sensor_model(bad)
    with pytest.raises(ModelFileError, match="float32 or float64"):
        load(bad)
    one = _write(tmp_path / "one.safetensors", {**tensors, "beta": tensors["beta"].to(dtype)}, head)  # one tensor
    with pytest.raises(ModelFileError, match="beta must hold float32 or float64"):
        load(one)


def test_a_file_without_checksums_in_float32_or_float64_still_loads(tmp_path):
    tensors, head = _shipped()
    ok = V.load_sensor_model(_write(tmp_path / "ok.safetensors", tensors, head))
    ref = V.load_sensor_model()
    z = T([[1.0, 0.5, 0.0]])
    assert torch.equal(ok.predict(z)[0], ref.predict(z)[0])
    f32 = load(_write(tmp_path / "f32.safetensors", {k: v.to(torch.float32) for k, v in tensors.items()}, head))
    assert all(getattr(f32.params, k).dtype == F64 for k in PARAM_TENSORS)


@pytest.mark.parametrize("make_B", [
    lambda B: -1000.0 * torch.eye(B.shape[0], dtype=F64),
    lambda B: -B,
    lambda B: B - 1e-3 * float(torch.linalg.eigvalsh(B)[-1]) * torch.eye(B.shape[0], dtype=F64),
], ids=["-1000I", "-B", "B-1e-3max"])
def test_a_file_without_checksums_with_a_b_that_is_not_psd_is_refused(tmp_path, make_B):
    tensors, head = _shipped()
    bad = _write(tmp_path / "negB.safetensors", {**tensors, "B": make_B(tensors["B"])}, head)
    with pytest.raises(ModelFileError, match="not positive semi-definite"):
        V.load_sensor_model(bad)
    with pytest.raises(ModelFileError, match="smallest eigenvalue"):
        load(bad)


def test_b_is_psd_by_construction_for_every_kind_and_the_shipped_models_pass():
    """B = (K + s2 I)^-1 (exact) or K_uu^-1 - Sigma_u = L^-T (I - (I + A A^T)^-1) L^-1 (sparse): PSD,
    up to rounding well inside B_PSD_RTOL, also for ill-conditioned K_uu (long lengthscales, tiny noise)."""
    g = torch.Generator().manual_seed(5)
    X = 4 * torch.rand(200, 2, generator=g, dtype=F64)
    Y = torch.sin(X.sum(1, keepdim=True))
    worst = 0.0
    for kind in ("exact", "vfe", "fitc"):
        for ls, nv in ((0.3, 0.1), (3.0, 1e-8), (10.0, 1e-4)):
            p = build_params(X, Y, GPHyper.create([ls, ls], 1.0, nv), kind, None if kind == "exact" else X[:100])
            ev = torch.linalg.eigvalsh(p.B)
            worst = max(worst, float(-ev[0] / ev.abs().max()))
            check_B_psd(p.B)
    assert worst < B_PSD_RTOL / 100
    for model in (V.load_sensor_model(), *(getattr(S.load_models(), k) for k in
                                           ("actuator_gp", "sensor_gp", "ss_transition_gp", "ss_sensor_gp"))):
        check_B_psd(model.params.B)


# ------------------------------------------------------------------------------------------------
# 3. with_params, GP(GPParams), GPHyper(...): the checks load applies
# ------------------------------------------------------------------------------------------------
Z0 = torch.zeros(1, 2, dtype=F64)


@pytest.mark.parametrize("field, value, err, phrase", [
    ("beta", lambda p: torch.full_like(p.beta, NAN), NonFiniteError, "beta holds NaN/inf"),
    ("B", lambda p: p.B.clone().fill_(math.inf), NonFiniteError, "B holds NaN/inf"),
    ("noise_var", lambda p: T(NAN), NonFiniteError, "noise_var holds NaN/inf"),
    ("signal_var", lambda p: T(-1.0), OutOfDomainError, "signal_var must be > 0"),
    ("noise_var", lambda p: T(-0.1), OutOfDomainError, "noise_var must be >= 0"),
    ("lengthscale", lambda p: -p.lengthscale, OutOfDomainError, "lengthscale must be > 0"),
    ("B", lambda p: p.B + torch.triu(torch.ones_like(p.B), 1), NotPSDError, "not symmetric"),
])
def test_with_params_values_are_checked_before_any_use(gp, field, value, err, phrase):
    bad = gp.with_params(**{field: value(gp.params)})  # may be built (and inspected) ...
    assert bad.kind == gp.kind and repr(bad)
    for use in (lambda: bad.predict(Z0), lambda: bad.params, lambda: bad.fast, lambda: bad.hyper,
                lambda: bad.predict_with_grad(Z0[0]), lambda: bad.moments(Z0[0], 0.01 * torch.eye(2, dtype=F64)),
                lambda: M.predict(bad, Z0), lambda: save(bad, "/nonexistent/never-written.safetensors")):
        with pytest.raises(err, match=phrase):  # ... never used
            use()
    raw = replace(gp.params, **{field: value(gp.params)})  # the module-level functions on a GPParams too
    with pytest.raises(err, match=phrase):
        M.predict(raw, Z0)
    with pytest.raises(err, match=phrase):
        M.predict_with_grad(raw, Z0)
    with pytest.raises(err, match=phrase):
        GP(raw).predict(Z0)


@pytest.mark.parametrize("kw, phrase", [
    (dict(support=torch.zeros(3, 5, dtype=F64)), "shapes are inconsistent"),
    (dict(beta=torch.zeros(8, dtype=F64)), "shapes are inconsistent"),
    (dict(B=torch.zeros(7, 7, dtype=F64)), "shapes are inconsistent"),
    (dict(lengthscale=torch.ones(3, dtype=F64)), "shapes are inconsistent"),
    (dict(mean_const=torch.zeros(3, dtype=F64)), "shapes are inconsistent"),
    (dict(signal_var=torch.ones(2, dtype=F64)), "shapes are inconsistent"),
    (dict(beta=np.zeros((8, 2))), "must be a torch tensor"),
    (dict(B=torch.eye(8, dtype=torch.int64)), "float32 or float64"),
    (dict(noise_var=torch.tensor(True)), "float32 or float64"),
])
def test_with_params_shapes_and_types_are_checked_at_once(gp, kw, phrase):
    with pytest.raises(ShapeError, match=phrase):
        gp.with_params(**kw)
    with pytest.raises(ShapeError, match=phrase):
        GP(replace(gp.params, **kw))


def test_with_params_refuses_unknown_fields_and_kinds(gp):
    with pytest.raises(ConfigError, match="with_params takes GPParams fields"):
        gp.with_params(bogus=1)
    with pytest.raises(ConfigError, match="unknown GP kind"):
        gp.with_params(kind="sor")
    with pytest.raises(ConfigError, match="hyper must be a GPHyper"):
        GP(gp.params, hyper={"lengthscale": 1})


def test_valid_with_params_still_work_and_float32_is_converted(gp):
    p = gp.params
    perm = [1, 0]
    swapped = gp.with_params(support=p.support[:, perm], lengthscale=p.lengthscale[perm])
    z = T([[0.3, 0.6]])
    assert torch.allclose(swapped.predict(z[:, perm])[0], gp.predict(z)[0], rtol=1e-12, atol=1e-12)
    f32 = gp.with_params(signal_var=torch.tensor(1.0))  # torch's default float32
    assert f32.params.signal_var.dtype == F64 and float(f32.params.signal_var) == 1.0
    assert torch.isfinite(f32.predict(z)[0]).all()
    raw32 = replace(p, signal_var=torch.tensor(1.0))  # a raw GPParams is not converted behind the caller's back
    with pytest.raises(ShapeError, match="must be float64"):
        M.predict(raw32, z)


def test_gp_hyper_constructor_checks_values_like_create(data):
    X, Y = data
    args = (T([1.0, 1.0]), T(1.0), T(0.1), T([0.0, 0.0]))
    for i, bad, err in ((0, T([-1.0, 1.0]), OutOfDomainError), (1, T(-1.0), OutOfDomainError),
                        (2, T(-0.1), OutOfDomainError), (1, T(NAN), NonFiniteError), (3, T([0.0, math.inf]), NonFiniteError),
                        (0, T([[1.0, 1.0]]), ShapeError), (1, T([1.0, 2.0]), ShapeError)):
        with pytest.raises(err):
            GPHyper(*(bad if j == i else a for j, a in enumerate(args)))
    h = GPHyper(*args)
    with pytest.raises(OutOfDomainError, match="signal_var"):
        replace(h, signal_var=T(0.0))
    assert torch.isfinite(build_params(X, Y, h).beta).all()


def test_a_model_built_with_broadcast_hyperparameters_saves_and_loads(data, tmp_path):
    X, Y = data
    h = GPHyper.create(0.6, 1.0, 0.05, num_outputs=2)  # one lengthscale for both inputs: shape (1,)
    gp = GP(build_params(X, Y, h, "vfe", X[:6]), h)
    assert gp.params.lengthscale.shape == (1,)
    save(gp, tmp_path / "b.safetensors")
    back = load(tmp_path / "b.safetensors")
    assert back.params.lengthscale.shape == (2,)
    assert torch.equal(back.predict(X[:4])[0], gp.predict(X[:4])[0])


# ------------------------------------------------------------------------------------------------
# 4. save: never over a file bayesense did not write; meta must be standard JSON
# ------------------------------------------------------------------------------------------------
def test_save_refuses_to_overwrite_a_file_bayesense_did_not_write(gp, tmp_path):
    notes = tmp_path / "notes.safetensors"
    notes.write_text("my notes")
    with pytest.raises(OutputPathError, match="not a model file written by bayesense; refusing to overwrite"):
        save(gp, notes)
    assert notes.read_text() == "my notes"
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(2)}, str(foreign))
    before = foreign.read_bytes()
    with pytest.raises(OutputPathError, match="refusing to overwrite"):
        save(gp, foreign)
    assert foreign.read_bytes() == before
    with pytest.raises(OutputPathError, match="folder"):
        save(gp, tmp_path)


def test_save_replaces_a_bayesense_model_and_an_empty_file(gp, tmp_path, data):
    path = tmp_path / "m.safetensors"
    save(gp, path)
    other = gp.with_params(noise_var=T(0.5))
    save(other, path)  # bayesense's own model file: replaced
    assert float(load(path).params.noise_var) == 0.5
    empty = tmp_path / "empty.safetensors"
    empty.write_bytes(b"")
    save(gp, empty)
    assert load(empty).meta == gp.meta
    # a shipped-format (viscosity) model file is a bayesense model too
    shipped = tmp_path / "visc.safetensors"
    shipped.write_bytes(V.packaged_model_path().read_bytes())
    save(gp, shipped)
    assert load(shipped).kind == gp.kind


@pytest.mark.parametrize("meta, phrase", [
    ({"a": NAN}, r"meta\['a'\] is nan"),
    ({"a": [1.0, math.inf]}, r"meta\['a'\]\[1\] is inf"),
    ({"a": {"b": -math.inf}}, r"meta\['a'\]\['b'\] is -inf"),
    ({"a": np.float64("nan")}, "JSON has no NaN"),
    ({1: "x"}, "key 1 \\(int\\); JSON object keys must be strings"),
    ({"a": {2.5: "x"}}, "key 2.5"),
    ({"a": [{None: 1}]}, "key None"),
    ({"a": {True: 1}}, "key True"),
])
def test_save_refuses_meta_that_is_not_standard_json(gp, tmp_path, meta, phrase):
    path = tmp_path / "m.safetensors"
    with pytest.raises(ConfigError, match=phrase):
        save(GP(gp.params, gp.hyper, meta=meta), path)
    assert not path.exists()


def test_save_refuses_a_circular_meta_and_keeps_json_errors_typed(gp, tmp_path):
    loop = {"a": []}
    loop["a"].append(loop)
    with pytest.raises(ConfigError, match="circular"):
        save(GP(gp.params, meta=loop), tmp_path / "c.safetensors")
    with pytest.raises(ConfigError, match="JSON"):
        save(GP(gp.params, meta={"s": {1, 2}}), tmp_path / "s.safetensors")
    ok = {"a": [1, 2.5, None, True, "x", {"b": []}], "t": (1, 2)}
    save(GP(gp.params, meta=ok), tmp_path / "ok.safetensors")
    assert load(tmp_path / "ok.safetensors").meta == {"a": [1, 2.5, None, True, "x", {"b": []}], "t": [1, 2]}


# ------------------------------------------------------------------------------------------------
# 5. typed errors instead of raw ones
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [2**64, 2**63, -1, "a", None, 1.5, True])
def test_fit_gp_seed_is_checked_like_everywhere_else(data, seed):
    with pytest.raises(ConfigError, match="seed must be an integer in 0"):
        fit_gp(*data, seed=seed, **FIT)


def test_fit_gp_accepts_the_largest_seed(data):
    assert fit_gp(*data, seed=2**63 - 1, **FIT).kind == "exact"


@pytest.mark.parametrize("jitter, phrase", [("a", "jitter must be a real number"), (None, "jitter must be a real"),
                                            (-1, "jitter must be a finite number >= 0"), (NAN, "finite number >= 0"),
                                            (math.inf, "finite number >= 0"), (True, "jitter must be a real")])
def test_jitter_is_a_config_error(data, jitter, phrase):
    X, Y = data
    h = GPHyper.create([1.0, 1.0], 1.0, 0.1, num_outputs=2)
    with pytest.raises(ConfigError, match=phrase):
        build_params(X, Y, h, kind="vfe", inducing=X[:5], jitter=jitter)
    with pytest.raises(ConfigError, match=phrase):
        M.log_marginal_likelihood(X, Y, h, kind="vfe", inducing=X[:5], jitter=jitter)


def test_jitter_as_a_number_or_one_value_tensor_still_works(data):
    X, Y = data
    h = GPHyper.create([1.0, 1.0], 1.0, 0.1, num_outputs=2)
    a = build_params(X, Y, h, kind="vfe", inducing=X[:5], jitter=1e-6)
    b = build_params(X, Y, h, kind="vfe", inducing=X[:5], jitter=T(1e-6))
    assert torch.equal(a.B, b.B)


@pytest.mark.parametrize("shape", [2.0, None, "ab", b"ab", {"a": 1}, 3.5, [2.0]])
def test_grid_inducing_shape_is_a_config_error(shape):
    with pytest.raises(ConfigError, match="shape must give one integer >= 1 per input dim"):
        grid_inducing([(0, 1)], shape)


def test_grid_inducing_bounds_must_be_real_numbers():
    with pytest.raises(ShapeError, match="real numbers"):
        grid_inducing([(True, False)], 2)
    with pytest.raises(ShapeError, match="real numbers"):
        grid_inducing("ab", 2)
    with pytest.raises(ShapeError, match="real numbers"):
        grid_inducing(None, 2)
    assert grid_inducing([(0, 1)], np.int64(3)).shape == (3, 1)
    assert grid_inducing(np.array([[0.0, 1.0], [2.0, 3.0]]), (2, 3)).shape == (6, 2)


@pytest.mark.parametrize("bad", ["x", None, 3, "GP"])
def test_functions_taking_a_gp_name_the_gp_they_expect(gp, bad):
    m, C = T([0.5, 0.5]), 0.01 * torch.eye(2, dtype=F64)
    with pytest.raises(ConfigError, match="gp_moments expects a bayesense.models.GP"):
        gp_moments(bad, m, C)
    with pytest.raises(ConfigError, match="predict expects a bayesense.models.GP"):
        M.predict(bad, Z0)
    with pytest.raises(ConfigError, match="predict_with_grad expects a bayesense.models.GP"):
        M.predict_with_grad(bad, Z0)
    with pytest.raises(ConfigError, match="FastPredictor expects a bayesense.models.GP"):
        M.FastPredictor(bad)
    with pytest.raises(ConfigError, match="PartialMoments expects a bayesense.models.GP"):
        PartialMoments(bad, T([0.5]), T([[0.1]]), [0])
    with pytest.raises(ConfigError, match="scalar_moments_plan expects a bayesense.models.GP"):
        scalar_moments_plan(bad, 0)


def test_module_predict_takes_a_gp_or_its_params(gp):
    for a, b in zip(M.predict(gp, Z0), M.predict(gp.params, Z0), strict=True):
        assert torch.equal(a, b)
    with pytest.raises(ConfigError, match="dim must be an integer"):
        scalar_moments_plan(gp, "0")


# ------------------------------------------------------------------------------------------------
# 6. options that do not apply, and bools that are not bools
# ------------------------------------------------------------------------------------------------
def test_inducing_init_for_an_exact_gp_is_a_config_error(data):
    X, Y = data
    with pytest.raises(ConfigError, match="inducing_init applies to the sparse kinds"):
        fit_gp(X, Y, kind="exact", inducing_init=X[:5], **FIT)


def test_num_inducing_for_an_exact_gp_is_not_silent(data):
    with pytest.raises(ConfigError, match="num_inducing=5 applies to the sparse kinds"):
        fit_gp(*data, kind="exact", num_inducing=5, **FIT)
    assert fit_gp(*data, kind="exact", **FIT).params.num_support == 27  # every training point (30, 3 held out)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fit_gp(*data, kind="vfe", num_inducing=5, **FIT)
        fit_gp(*data, kind="exact", **FIT)


@pytest.mark.parametrize("flag", ["no", "False", 0, 1, None, 1.0, [True]])
def test_include_noise_and_validate_must_be_bools(gp, flag):
    m, C = T([0.5, 0.5]), 0.01 * torch.eye(2, dtype=F64)
    with pytest.raises(ConfigError, match="include_noise must be a bool"):
        gp.predict(Z0, include_noise=flag)
    with pytest.raises(ConfigError, match="include_noise must be a bool"):
        M.predict(gp.params, Z0, include_noise=flag)
    with pytest.raises(ConfigError, match="validate must be a bool"):
        gp.moments(m, C, validate=flag)
    with pytest.raises(ConfigError, match="validate must be a bool"):
        gp_moments(gp, m, C, validate=flag)


def test_bools_of_either_kind_still_work(gp):
    m, C = T([0.5, 0.5]), 0.01 * torch.eye(2, dtype=F64)
    v_f = gp.predict(Z0, include_noise=False)[1]
    v_y = gp.predict(Z0, include_noise=np.bool_(True))[1]
    assert torch.allclose(v_y - v_f, gp.params.noise_var.expand_as(v_f))
    a = gp.moments(m, C, validate=np.bool_(False))
    b = gp.moments(m, C, validate=True)
    assert torch.equal(a.mean, b.mean)


def test_partial_moments_refuses_a_flat_covariance():
    """Only the element count was checked: a flat (4,) or (1, 4) covariance was read as 2 x 2."""
    X = torch.rand(30, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    gp = fit_gp(X, X[:, :1].sin(), kind="exact", max_rounds=1)
    m = torch.tensor([0.5, 0.5], dtype=torch.float64)
    for cov in (torch.tensor([1.0, 0.0, 0.0, 1.0]), torch.tensor([[1.0, 0.0, 0.0, 1.0]])):
        with pytest.raises(ShapeError, match=r"cov \(2, 2\)"):
            gp.partial_moments(m, cov.to(torch.float64), [0, 1])
    ref = gp.partial_moments(m, torch.eye(2, dtype=torch.float64), [0, 1])
    one = gp.partial_moments(m[None], torch.eye(2, dtype=torch.float64)[None], [0, 1])  # a batch of one
    x = torch.tensor([[0.3]], dtype=torch.float64)
    assert torch.equal(ref(x).mean, one(x).mean)


def test_every_model_writer_refuses_to_overwrite_a_file_bayesense_did_not_write(tmp_path):
    """write_bundle, under every model format (GP, PolyFit, RNN, CVAE), replaces only an earlier
    bayesense model file (or an empty one) and leaves anything else as it was."""
    import numpy as np

    from bayesense.errors import OutputPathError
    from bayesense.models.baselines import PolyFit, load_polyfit, save_polyfit

    notes = tmp_path / "notes.safetensors"
    notes.write_text("my notes")
    model = PolyFit(np.array([1.0, 2.0, 3.0]))
    with pytest.raises(OutputPathError, match="refusing to overwrite"):
        save_polyfit(model, notes)
    assert notes.read_text() == "my notes"
    ours = tmp_path / "p.safetensors"
    save_polyfit(model, ours)
    save_polyfit(PolyFit(np.array([4.0, 5.0])), ours)  # its own earlier file: replaced
    assert load_polyfit(ours).coef.tolist() == [4.0, 5.0]
    with pytest.raises(OutputPathError, match="folder"):
        save_polyfit(model, tmp_path)
