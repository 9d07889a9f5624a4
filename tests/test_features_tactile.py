"""Tests of the tactile preprocessing (bayesense.features.tactile)."""

from __future__ import annotations

import numpy as np
import pytest

from bayesense.errors import InsufficientDataError, NonFiniteError, ShapeError
from bayesense.features import FEATURE_FREQS_HZ, N_FEATURES, RunNormalizer, features_from_texels
from bayesense.features.tactile import band_power, detrend, pc_series, principal_component

FS = 30.0
T = 150
t = np.arange(T) / FS


def planted(series: np.ndarray, D: int = 486, seed: int = 0, noise: float = 0.0, n_active: int = 20):
    """Texels X = 1000 + s(t) u^T (+ noise) with a sparse unit loading u on n_active texels."""
    rng = np.random.default_rng(seed)
    u = np.zeros(D)
    idx = rng.choice(D, n_active, replace=False)
    u[idx] = rng.uniform(0.2, 1.0, n_active) * rng.choice([-1, 1], n_active)
    u /= np.linalg.norm(u)
    X = 1000.0 + np.outer(series, u)
    X[:, idx] += noise * rng.standard_normal((T, n_active))
    X[:, np.setdiff1d(np.arange(D), idx)] = 0.0
    return X, u


def test_feature_frequencies_are_the_eleven_bins_in_the_band():
    assert N_FEATURES == 11 and FEATURE_FREQS_HZ.shape == (11,)
    np.testing.assert_allclose(FEATURE_FREQS_HZ, 1.35 + 0.15 * np.arange(11), atol=1e-12)
    assert FEATURE_FREQS_HZ[0] >= 1.35 and FEATURE_FREQS_HZ[-1] <= 2.9
    # the zero-padded 200-point FFT at 30 fps has exactly these bins in [1.35, 2.9] Hz
    fft_freqs = np.fft.rfftfreq(200, 1 / FS)
    in_band = fft_freqs[(fft_freqs >= 1.35 - 1e-9) & (fft_freqs <= 2.9)]
    np.testing.assert_allclose(in_band, FEATURE_FREQS_HZ, atol=1e-12)


def test_band_power_equals_zero_padded_fft_bins():
    rng = np.random.default_rng(1)
    s = rng.standard_normal((3, T))
    ref = np.abs(np.fft.fft(s * np.hanning(T), n=200, axis=-1)[:, 9:20]) ** 2
    np.testing.assert_allclose(band_power(s, FS), ref, rtol=1e-10)


@pytest.mark.parametrize("k", range(11))
def test_pure_sinusoid_puts_its_power_in_its_bin(k):
    f = FEATURE_FREQS_HZ[k]
    X, _ = planted(50.0 * np.sin(2 * np.pi * f * t + 0.3))
    y = features_from_texels(X, FS)
    assert int(np.argmax(y)) == k
    # Hann window: the line's power sits in its bin and the neighbours within the main lobe (+-0.4 Hz)
    far = np.abs(FEATURE_FREQS_HZ - f) > 0.45
    assert y[far].sum() < 0.01
    assert y.sum() == pytest.approx(1.0, rel=1e-12)


def test_sinusoid_on_a_bin_matches_the_hann_kernel():
    # cos = (e^{+i} + e^{-i}) / 2: the bin power is |A + B|^2 / 4, A = sum_n w_n e^{i 2 pi (f0 - fk) n / fs}
    # the Hann kernel of the line and B = sum_n w_n e^{-i 2 pi (f0 + fk) n / fs} its negative-frequency
    # image (< 1e-3 of the kernel's peak here); exact up to rounding
    f0 = 1.8
    s = np.cos(2 * np.pi * f0 * t)
    n = np.arange(T)[:, None]
    w = np.hanning(T)[:, None]
    A = (w * np.exp(2j * np.pi * (f0 - FEATURE_FREQS_HZ) * n / FS)).sum(0)
    B = (w * np.exp(-2j * np.pi * (f0 + FEATURE_FREQS_HZ) * n / FS)).sum(0)
    p = band_power(s[None], FS)[0]
    np.testing.assert_allclose(p, np.abs(A + B) ** 2 / 4, rtol=1e-9, atol=1e-12 * float(np.abs(A).max()) ** 2)
    assert np.abs(B).max() < 0.032 * np.abs(A).max()  # the image's amplitude: < 1e-3 in power


def test_pca_recovers_a_planted_component():
    s = 40 * np.sin(2 * np.pi * 0.7 * t) + 10 * np.sin(2 * np.pi * 2.1 * t)
    X, u = planted(s, noise=1.0, seed=3)
    series, v = principal_component(X[None], return_loadings=True)
    s_true = detrend(s[None, :, None])[0, :, 0]
    corr = np.corrcoef(series[0], s_true)[0, 1]
    assert abs(corr) > 0.999
    # loadings = +-u; the sign convention makes the loading sum non-negative
    assert abs(abs(v[0] @ u) - 1) < 1e-3
    assert v[0].sum() >= 0
    assert np.all(v[0][u == 0] == 0)


def test_sign_convention_is_deterministic():
    s = np.sin(2 * np.pi * 0.9 * t)
    X, _ = planted(s, seed=4)
    a = principal_component(X[None])
    b = principal_component((2000.0 - X)[None])  # flips the texels' sign, not the spectrum
    np.testing.assert_allclose(np.abs(a), np.abs(b), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(features_from_texels(X), features_from_texels(2000.0 - X), rtol=1e-10)


def test_features_invariant_to_gain_offset_and_linear_drift():
    rng = np.random.default_rng(5)
    s = 30 * np.sin(2 * np.pi * 0.8 * t) + 5 * np.sin(2 * np.pi * 1.6 * t + 1.0) + 2 * rng.standard_normal(T)
    X, _ = planted(s, seed=5)
    y = features_from_texels(X)
    trend = np.outer(t, rng.uniform(-5, 5, X.shape[1]))  # per-texel linear drift
    np.testing.assert_allclose(features_from_texels(3.7 * X + 12.0 + trend), y, rtol=1e-9, atol=1e-12)


def test_batch_equals_loop_and_shapes():
    rng = np.random.default_rng(6)
    X = np.stack([planted(rng.standard_normal(T) + 5 * np.sin(2 * np.pi * (0.5 + 0.1 * i) * t), seed=i)[0]
                  for i in range(4)])
    Y = features_from_texels(X, FS)
    assert Y.shape == (4, 11)
    for i in range(4):
        np.testing.assert_allclose(Y[i], features_from_texels(X[i], FS), rtol=1e-12)
    assert np.all(Y >= 0)
    np.testing.assert_allclose(Y.sum(axis=1), 1.0, rtol=1e-12)
    # integer readings (the rig's uint16) give the same features as floats
    Xi = np.rint(X).astype(np.uint16)
    np.testing.assert_allclose(features_from_texels(Xi), features_from_texels(Xi.astype(float)), rtol=1e-12)


def test_zero_columns_do_not_change_the_features():
    X, _ = planted(np.sin(2 * np.pi * 0.9 * t) + 0.2 * np.sin(2 * np.pi * 2.3 * t), seed=7)
    active = np.flatnonzero(X.std(axis=0) > 0)
    np.testing.assert_allclose(features_from_texels(X), features_from_texels(X[:, active]), rtol=1e-10)


def test_run_normalizer_series_is_in_reference_units_and_sign_aligned():
    D = 10
    ref = np.zeros((T, D))
    ref[:, 0] = 100 + 20 * np.sin(2 * np.pi * 0.5 * t)  # reference loads texel 0 only
    norm = RunNormalizer.from_reference(ref, FS)
    np.testing.assert_allclose(norm.series(ref).std(), 1.0, rtol=1e-12)
    # a step whose loading (-1, 2)/sqrt 5 has a positive sum but points away from the reference
    s2 = 10 * np.sin(2 * np.pi * 0.9 * t)
    u2 = np.zeros(D)
    u2[:2] = np.array([-1.0, 2.0]) / np.sqrt(5)
    step = 500 + np.outer(s2, u2)
    plain = pc_series(step)  # unit s.d., plain sign convention (loading = +u2)
    aligned = norm.series(step)
    s2_d = detrend(s2[None, :, None])[0, :, 0]
    ref_sd = detrend(ref[None, :, :1])[0, :, 0].std()
    np.testing.assert_allclose(aligned, -s2_d / ref_sd, rtol=1e-9, atol=1e-9)
    assert np.corrcoef(plain, aligned)[0, 1] == pytest.approx(-1.0, abs=1e-9)
    # features do not depend on the reference
    np.testing.assert_allclose(norm.features(step), features_from_texels(step), rtol=1e-12)
    with pytest.raises(ShapeError):
        norm.features(np.zeros((T, D + 1)))


def test_bad_inputs_raise_typed_errors():
    X, _ = planted(np.sin(2 * np.pi * 0.9 * t))
    with pytest.raises(ShapeError):
        features_from_texels(X[:, 0])  # 1-D
    with pytest.raises(ShapeError):
        features_from_texels(X[None, None])  # 4-D
    with pytest.raises(ShapeError):
        features_from_texels(np.array([["a"] * 3] * 20))
    bad = X.copy()
    bad[3, 5] = np.nan
    with pytest.raises(NonFiniteError):
        features_from_texels(bad)
    with pytest.raises(InsufficientDataError, match="too short"):
        features_from_texels(X[:45])  # 1.5 s
    with pytest.raises(InsufficientDataError):
        features_from_texels(np.full((T, 486), 7.0))  # nothing varies
    with pytest.raises(InsufficientDataError, match="Nyquist"):
        features_from_texels(X, frame_rate=5.0)
    with pytest.raises(ShapeError):
        features_from_texels(X, frame_rate=-30.0)
    with pytest.raises(ShapeError):
        RunNormalizer.from_reference(X[None])


def test_stabilize_features_is_log_with_floor_and_checks_inputs():
    from bayesense.features.tactile import FEATURE_LOG_FLOOR, stabilize_features

    y = np.array([[0.0, 0.25, 0.75], [0.5, 0.5, 0.0]])
    np.testing.assert_allclose(stabilize_features(y), np.log(y + FEATURE_LOG_FLOOR), rtol=1e-12)
    np.testing.assert_allclose(stabilize_features(y, floor=0.1), np.log(y + 0.1), rtol=1e-12)
    # monotone, so it keeps the order of the bins; finite at zero power
    assert np.all(np.isfinite(stabilize_features(np.zeros(11))))
    with pytest.raises(NonFiniteError):
        stabilize_features(np.array([0.5, -0.1]))
    with pytest.raises(ShapeError):
        stabilize_features(y, floor=0.0)
