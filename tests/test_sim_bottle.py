"""Tests of the simulated shaking-bottle rig (bayesense.sim.bottle, bayesense.sim.bottle_data)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from bayesense.errors import ConfigError, OutOfDomainError, ShapeError
from bayesense.features.tactile import N_FEATURES, features_from_texels
from bayesense.sim.bottle import (
    ALL_LIQUIDS,
    GLYCERINE,
    MIX_30,
    MOTOR_OIL,
    N_TEXELS,
    TANK_ANGLE_SIGN,
    WATER,
    BottleRig,
    BottleRigConfig,
    BottleSession,
    Grasp,
    Liquid,
    damping_ratio,
    fill_height_m,
    integrate_slosh,
    liquid_from_viscosity,
    slosh_frequency_hz,
    slosh_parameters,
    wrist_trajectory,
)
from bayesense.sim.bottle_data import action_grid, collect_training_data, run_recording_features

G = 9.81


# ---------------------------------------------------------------------------------------------
# closed forms
# ---------------------------------------------------------------------------------------------


def test_fill_height_matches_mass_and_density():
    # 160 g of water in a 45 mm radius cylinder: h = 0.16 / (998 pi 0.045^2) = 25.201 mm
    assert fill_height_m(998.0, 0.160, 0.045) == pytest.approx(0.160 / (998.0 * math.pi * 0.045**2), rel=1e-12)
    assert slosh_parameters(WATER).fill_height_m == pytest.approx(0.025201, abs=1e-6)
    # denser liquid, same mass -> shallower fill (the confound)
    assert slosh_parameters(GLYCERINE).fill_height_m < slosh_parameters(WATER).fill_height_m


@pytest.mark.parametrize("R,h", [(0.03, 0.0567), (0.045, 0.0252), (0.045, 0.02)])
def test_slosh_frequency_is_sp106_formula(R, h):
    xi = 1.841
    expected = math.sqrt(G * xi / R * math.tanh(xi * h / R)) / (2 * math.pi)
    assert slosh_frequency_hz(R, h) == pytest.approx(expected, rel=1e-12)


def test_slosh_frequency_deep_tank_limit_and_spec_range():
    # deep tank: tanh -> 1, f1 = sqrt(g xi / R) / 2 pi
    assert slosh_frequency_hz(0.03, 10.0) == pytest.approx(math.sqrt(G * 1.841 / 0.03) / (2 * math.pi), rel=1e-12)
    # SPEC table: 3.5-4.3 Hz for R = 25-35 mm and 160 g
    for R in (0.025, 0.035):
        cfg = dataclasses.replace(BottleRigConfig(), radius_m=R)
        for liq in ALL_LIQUIDS:
            assert 3.45 < slosh_parameters(liq, cfg).frequency_hz < 4.35


def test_pendulum_equivalent_is_consistent():
    # SP-106: L1 = (R/xi) coth(xi h/R) gives g / L1 = omega1^2 exactly; m1 = m R/(2.2 h) tanh(xi h/R)
    for liq in ALL_LIQUIDS:
        sp = slosh_parameters(liq)
        assert G / sp.pendulum_length_m == pytest.approx(sp.omega_rad_s**2, rel=1e-12)
        R, h = 0.045, sp.fill_height_m
        assert sp.slosh_mass_kg == pytest.approx(0.160 * R / (2.2 * h) * math.tanh(1.841 * h / R), rel=1e-12)
        assert sp.slosh_mass_kg + sp.rigid_liquid_mass_kg == pytest.approx(0.160, rel=1e-12)


def test_slosh_mode_sits_at_top_of_feature_band_above_all_drive_frequencies():
    for liq in ALL_LIQUIDS:
        f1 = slosh_parameters(liq).frequency_hz
        assert 2.55 < f1 < 2.95  # top of the 1.35-2.9 Hz band
        assert 1.1 / f1 < 0.45  # 1f quasi-static everywhere in the action box
        assert 0.74 < 2 * 1.1 / f1 < 0.86  # 2f approaches the mode at the top of the box


def test_damping_ratios_in_spec_ranges():
    # SPEC table (R = 30 mm): water ~0.006, 30 cSt ~0.04, oil ~0.09, glycerine 0.3-0.5
    cfg30 = dataclasses.replace(BottleRigConfig(), radius_m=0.03)
    z = {liq.name: slosh_parameters(liq, cfg30).zeta for liq in ALL_LIQUIDS}
    assert 0.005 < z[WATER.name] < 0.008
    assert 0.03 < z[MIX_30.name] < 0.05
    assert 0.07 < z[MOTOR_OIL.name] < 0.11
    assert 0.3 < z[GLYCERINE.name] < 0.5
    # on the rig (R = 45 mm) too
    assert 0.004 < slosh_parameters(WATER).zeta < 0.008
    assert 0.3 < slosh_parameters(GLYCERINE).zeta < 0.5
    # the bulk term nu k^2 / omega1 matters only for glycerine
    sp = slosh_parameters(GLYCERINE)
    assert sp.zeta_bulk == pytest.approx(1.2e-3 * (1.841 / 0.045) ** 2 / sp.omega_rad_s, rel=1e-12)
    assert sp.zeta_bulk > 0.25 * sp.zeta
    assert slosh_parameters(WATER).zeta_bulk < 0.05 * slosh_parameters(WATER).zeta


def test_boundary_layer_damping_scales_with_sqrt_viscosity():
    _, bl1, _ = damping_ratio(1.0, 0.045, 0.025)
    _, bl100, _ = damping_ratio(100.0, 0.045, 0.025)
    assert bl100 / bl1 == pytest.approx(10.0, rel=1e-12)


# ---------------------------------------------------------------------------------------------
# dynamics
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("liquid", [WATER, MOTOR_OIL, GLYCERINE])
def test_free_slosh_matches_damped_oscillator(liquid):
    cfg = dataclasses.replace(BottleRigConfig(), amplitude_deg=0.0)
    psi0 = 1e-3  # small: sin(psi) = psi to 2e-7 relative
    t, psi, tank = integrate_slosh(liquid, 0.5, 0.0, cfg, initial=(psi0, 0.0))
    sp = slosh_parameters(liquid)
    w, z = sp.omega_rad_s, sp.zeta
    wd = w * math.sqrt(1 - z * z)
    expected = psi0 * np.exp(-z * w * t) * (np.cos(wd * t) + z * w / wd * np.sin(wd * t))
    # RK4 at omega dt ~ 0.1 over 1440 steps: global error ~1e-4 relative; nonlinearity ~1e-7
    np.testing.assert_allclose(psi, expected, rtol=0, atol=2e-3 * psi0)
    np.testing.assert_array_equal(tank, 0.0)


def test_static_tilt_liquid_level_and_weight():
    cfg = dataclasses.replace(BottleRigConfig(), amplitude_deg=0.0, residual_slosh_rad=0.0)
    rig = BottleRig(cfg)
    phi = 20.0
    rec = rig.record(WATER, 0.7, phi, 0)
    vartheta = TANK_ANGLE_SIGN * math.radians(phi)
    # free surface stays level: the pendulum hangs vertical relative to gravity
    np.testing.assert_allclose(rec.truth.slosh_angle_rad, -vartheta, atol=1e-12)
    # the hand carries the weight: F = m g (sin vartheta, cos vartheta) in the tank frame, no moment about G
    m = cfg.bottle_mass_kg + cfg.liquid_mass_kg
    Fx, Fz, _ = rec.truth.wrench.T
    np.testing.assert_allclose(Fx, m * G * math.sin(vartheta), rtol=1e-10)
    np.testing.assert_allclose(Fz, m * G * math.cos(vartheta), rtol=1e-10)


def test_equivalent_model_keeps_the_liquid_centre_of_gravity_and_its_static_shift():
    """Dodge's m0 h0 + m1 h1 = 0: the model's c.g. is the liquid's (h/2). Tilted by ε, the pendulum
    hanging vertical moves the c.g. across the tank by m1 L1 sin ε / m; the liquid with a level free
    surface moves it by R² tan ε / (4h) (the wedge), which the one-mode model carries to 1.3 %
    (2/(ξ²(ξ²−1)) = 0.2469 against 1/4)."""
    cfg = BottleRigConfig()
    m = cfg.liquid_mass_kg
    for liq in ALL_LIQUIDS:
        sp = slosh_parameters(liq)
        cg = (sp.rigid_liquid_mass_kg * sp.rigid_height_m + sp.slosh_mass_kg * sp.bob_height_m) / m
        assert cg == pytest.approx(sp.fill_height_m / 2, rel=1e-12)
        assert sp.rigid_height_m > sp.fill_height_m / 2 > sp.bob_height_m  # shallow fill: m0 above, m1 below
        eps = 1e-3
        model = sp.slosh_mass_kg * sp.pendulum_length_m * math.sin(eps) / m
        wedge = cfg.radius_m**2 * math.tan(eps) / (4 * sp.fill_height_m)
        assert model == pytest.approx(wedge, rel=0.015)


@pytest.mark.parametrize("liq", [WATER, MOTOR_OIL, GLYCERINE])
def test_static_moment_is_that_of_the_liquid_with_a_level_surface(liq):
    """Held still at a tilt ϑ, the hand's moment about the grip centre is the weight's moment about
    it. The reference is the real system: the bottle, and the liquid with a level free surface,
    whose c.g. moves by −R² tan ϑ / 4h across the tank and R² tan² ϑ / 8h up (exact for a cylinder
    while the surface meets neither end). The one-mode model carries the shift to 1.2 % and, being
    linear, leaves out the c.g.'s rise, whose moment is tan² ϑ / 2 of the shift's (0.38 % at 5°;
    measured: 1.25 % at 1°, 1.62 % at 5°, 3.42 % at 12°); the two set the tolerance. m0 at h/2
    instead of Dodge's h0 would be off by 9.7× the tolerance or more."""
    cfg = dataclasses.replace(BottleRigConfig(), amplitude_deg=0.0, residual_slosh_rad=0.0)
    phi = 5.0
    rec = BottleRig(cfg).record(liq, 0.7, phi, 0)
    vt = TANK_ANGLE_SIGN * math.radians(phi)
    sp = slosh_parameters(liq)
    R, h, m, mb = cfg.radius_m, sp.fill_height_m, cfg.liquid_mass_kg, cfg.bottle_mass_kg
    zb = -cfg.axis_height_m
    gx, gz = cfg.axis_offset_m, zb + cfg.grip_height_m
    # the real system's parts, tank frame: (mass, x, z)
    parts = [(mb, cfg.axis_offset_m, zb + cfg.bottle_height_m / 2),
             (m, cfg.axis_offset_m - R**2 * math.tan(vt) / (4 * h), zb + h / 2 + R**2 * math.tan(vt) ** 2 / (8 * h))]
    # static: the hand supplies -Σ m g', g' = -g (sin ϑ, cos ϑ) in the tank frame
    exact = sum(mi * G * ((x - gx) * math.cos(vt) - (z - gz) * math.sin(vt)) for mi, x, z in parts)
    # the one-mode model's c.g. shift differs from the wedge's by the factor 8/(ξ²(ξ²−1)) - 1 = −1.2 %,
    # and the rise's moment, m g sin ϑ R² tan² ϑ / 8h, is tan² ϑ / 2 of the shift's
    xi = 1.841
    shift = R**2 * abs(math.tan(vt)) / (4 * h)
    tol = 1.5 * m * G * (abs(8 / (xi**2 * (xi**2 - 1)) - 1) + math.tan(vt) ** 2 / 2) * shift + 1e-3 * m * G * shift
    M = rec.truth.wrench[:, 2]
    np.testing.assert_allclose(M, exact, rtol=0, atol=tol)
    # what m0 at h/2 (the liquid's c.g. not kept) would have added: m0 g sin ϑ times the c.g. error
    cg_error = sp.rigid_liquid_mass_kg * (sp.rigid_height_m - h / 2) / m
    assert m * G * abs(math.sin(vt)) * cg_error > 5 * tol


def _world_wrench_about_grip(sim, sp, cfg, dt=1e-5):
    """Hand wrench by Newton–Euler on the whole system (bottle, m0, bob as a point), written
    independently of the rig's code: positions rotated into the world frame, accelerations by central
    differences of analytic kinematics, the moment Σ (r_i − r_G) × m_i (a_i − g) + Σ I_i ϑ̈ about the
    grip centre, the force rotated back into the tank frame."""
    q_fn, psi_fn = sim
    R, H, h = cfg.radius_m, cfg.bottle_height_m, sp.fill_height_m
    zb = -cfg.axis_height_m
    X = cfg.axis_offset_m
    pieces = {  # tank-frame position functions of ψ and masses
        "bottle": (cfg.bottle_mass_kg, lambda psi: np.array([X, zb + H / 2]) + 0 * psi[..., None]),
        "m0": (sp.rigid_liquid_mass_kg, lambda psi: np.array([X, zb + sp.rigid_height_m]) + 0 * psi[..., None]),
        "bob": (sp.slosh_mass_kg, lambda psi: np.stack([X + sp.pendulum_length_m * np.sin(psi),
                                                         zb + sp.hinge_height_m - sp.pendulum_length_m * np.cos(psi)],
                                                        axis=-1)),
    }
    grip = np.array([X, zb + cfg.grip_height_m])

    def world(p_tank, q):
        c, s_ = np.cos(q), np.sin(q)
        return np.stack([c * p_tank[..., 0] - s_ * p_tank[..., 1], s_ * p_tank[..., 0] + c * p_tank[..., 1]], -1)

    def at(t):
        q, psi = q_fn(t), psi_fn(t)
        return {k: world(f(psi), q) for k, (_, f) in pieces.items()} | {"G": world(grip + 0 * psi[..., None], q)}

    def ddq_fn(t):
        return (q_fn(t + dt) - 2 * q_fn(t) + q_fn(t - dt)) / dt**2

    def wrench(t):
        p0, pp, pm = at(t), at(t + dt), at(t - dt)
        g = np.array([0.0, -cfg.gravity_m_s2])
        F = np.zeros(t.shape + (2,))
        M = np.zeros(t.shape)
        for k, (mass, _) in pieces.items():
            a = (pp[k] - 2 * p0[k] + pm[k]) / dt**2
            f = mass * (a - g)
            F += f
            r = p0[k] - p0["G"]
            M += r[..., 0] * f[..., 1] - r[..., 1] * f[..., 0]
        I_own = cfg.bottle_mass_kg * (R**2 / 2 + H**2 / 12) + sp.rigid_liquid_mass_kg * (3 * R**2 + h**2) / 12
        M += I_own * ddq_fn(t)
        q = q_fn(t)
        c, s_ = np.cos(q), np.sin(q)
        return np.stack([c * F[..., 0] + s_ * F[..., 1], -s_ * F[..., 0] + c * F[..., 1], M])
    return wrench


@pytest.mark.parametrize("liq", [WATER, GLYCERINE])
def test_wrench_is_newton_euler_of_the_whole_system(liq):
    """The rig's hand wrench (F in the tank frame, moment about the grip centre) against Newton–Euler
    on the parts, for arbitrary smooth tank and pendulum motions: it must hold whatever the forces
    between pendulum and tank (hinge, damping), and it checks the rigid part's inertia about its own
    c.g. (the parallel-axis terms) and the bob's moment arm."""
    from bayesense.sim.bottle import _wrench

    cfg = BottleRigConfig()
    sp = slosh_parameters(liq)
    w1, w2 = 2 * math.pi * 0.9, 2 * math.pi * 2.7
    q_fn = lambda t: 0.2 + 0.3 * np.sin(w1 * t)  # noqa: E731
    psi_fn = lambda t: -0.2 + 0.25 * np.sin(w2 * t + 0.4) + 0.05 * np.cos(3 * w1 * t)  # noqa: E731
    t = np.linspace(0.0, 2.0, 157)
    q, dq, ddq = q_fn(t), 0.3 * w1 * np.cos(w1 * t), -0.3 * w1**2 * np.sin(w1 * t)
    psi = psi_fn(t)
    dpsi = 0.25 * w2 * np.cos(w2 * t + 0.4) - 0.15 * w1 * np.sin(3 * w1 * t)
    ddpsi = -0.25 * w2**2 * np.sin(w2 * t + 0.4) - 0.45 * w1**2 * np.cos(3 * w1 * t)
    code = _wrench(np.stack([psi, dpsi, ddpsi, q, dq, ddq])[:, None, :], sp, cfg)[:, 0]
    ref = _world_wrench_about_grip((q_fn, psi_fn), sp, cfg)(t)
    # central differences at dt = 1e-5 s: truncation ~1e-10, rounding ~1e-16 * r / dt² ~ 1e-7
    # relative (measured 5e-8 for F, 2.4-3.1e-7 for M); the parallel-axis terms this checks are
    # 1.5-1.8 % of M
    np.testing.assert_allclose(code[:2], ref[:2], rtol=0, atol=2e-6 * np.abs(ref[:2]).max())
    np.testing.assert_allclose(code[2], ref[2], rtol=0, atol=2e-6 * np.abs(ref[2]).max())


def test_config_takes_numpy_pairs():
    cfg = BottleRigConfig(finger_force_n=np.array([3.0, 5.0]), pad_share=np.array([0.4, 0.6]))
    assert cfg.finger_force_n == (3.0, 5.0) and cfg.pad_share == (0.4, 0.6)
    with pytest.raises(ConfigError):
        BottleRigConfig(finger_force_n=np.array([3.0, 5.0, 6.0]))


def test_commanded_angle_is_the_wrist_trajectory():
    rig = BottleRig()
    rec = rig.record(WATER, 0.8, -10.0, 1)
    A = rig.config.amplitude_deg
    # after the ramp-in the joint angle is phi + A sin(2 pi f t)
    np.testing.assert_allclose(rec.commanded_angle_deg, -10.0 + A * np.sin(2 * math.pi * 0.8 * rec.times),
                               atol=1e-9)
    q, dq, ddq = wrist_trajectory(np.array([0.0, 0.5]), 0.8, 0.0, rig.config)
    assert q[0] == 0.0 and dq[0] == 0.0  # the motion starts from rest
    # derivatives: finite differences of q
    t = np.linspace(0.2, 2.0, 7)
    h = 1e-6
    qp, _, _ = wrist_trajectory(t + h, 0.8, 5.0, rig.config)
    qm, _, _ = wrist_trajectory(t - h, 0.8, 5.0, rig.config)
    _, dq_t, _ = wrist_trajectory(t, 0.8, 5.0, rig.config)
    np.testing.assert_allclose((qp - qm) / (2 * h), dq_t, rtol=1e-6, atol=1e-8)


def test_centripetal_and_gravity_terms_put_power_at_2f():
    # rigid-body wrench of a glycerine bottle (heavily damped slosh): the axial force carries gravity's
    # even term m g cos(q) -> a 2f line at phi = 0
    rig = BottleRig(BottleRigConfig().without_noise())
    rec = rig.record(GLYCERINE, 0.6, 0.0, 0, grasp=rig.new_grasp(0))
    Fz = rec.truth.wrench[:, 1]
    n = np.arange(Fz.size)
    w = np.hanning(Fz.size)

    def amp(freq):
        return abs((w * (Fz - Fz.mean()) * np.exp(-2j * np.pi * freq * n / 30.0)).sum())

    assert amp(1.2) > 5 * amp(0.9)
    assert amp(1.2) > 5 * amp(1.5)


@pytest.mark.parametrize("liquid", [GLYCERINE, WATER], ids=lambda liq: liq.name)
@pytest.mark.parametrize("f", [0.4, 0.6])
def test_tilt_moves_power_from_2f_to_1f_through_gravity(liquid, f):
    """The axial force carries the weight's component M g cos(φ0 + A sin ωt). Its part odd in the
    tilt, M g [cos(φ0 + a) − cos(−φ0 + a)] = −2 M g sin φ0 sin(A sin ωt), is a 1f line (plus odd
    harmonics) that tilting adds; at φ0 = 0 the weight gives only even harmonics. The difference
    of the recorded 1f lines at ±20° is that closed form; what remains is the slosh bob's own
    tilt-odd motion (measured ≤ 0.1 % below 0.7 Hz; bound 1 %)."""
    cfg = BottleRigConfig().without_noise()
    rig = BottleRig(cfg)

    def line(phi, freq, signal=None):
        rec = rig.record(liquid, f, phi, 0, grasp=rig.new_grasp(0))
        x = rec.truth.wrench[:, 1] if signal is None else signal(rec.times)
        return (np.hanning(x.size) * (x - x.mean()) * np.exp(-2j * np.pi * freq * rec.times)).sum()

    M, A = cfg.bottle_mass_kg + cfg.liquid_mass_kg, math.radians(cfg.amplitude_deg)
    odd = lambda t: -2 * math.sin(math.radians(20.0)) * M * cfg.gravity_m_s2 * np.sin(A * np.sin(2 * math.pi * f * t))  # noqa: E731
    ratio = (line(20.0, f) - line(-20.0, f)) / line(20.0, f, odd)
    assert abs(ratio - 1) < 0.01
    # so the tilt moves power between the 1f and 2f bands
    r0 = abs(line(0.0, f)) / abs(line(0.0, 2 * f))
    r20 = abs(line(20.0, f)) / abs(line(20.0, 2 * f))
    assert r20 > 1.5 * r0


# ---------------------------------------------------------------------------------------------
# readings
# ---------------------------------------------------------------------------------------------


def test_readings_are_12bit_integers_with_threshold():
    rig = BottleRig()
    rec = rig.record(WATER, 0.9, 10.0, np.random.default_rng(3))
    x = rec.texels
    assert x.shape == (150, N_TEXELS) and N_TEXELS == 486
    assert x.dtype == np.uint16
    assert x.max() <= 4095
    nz = x[x > 0]
    assert nz.min() >= rig.config.threshold_counts
    assert rec.times.shape == (150,)
    np.testing.assert_allclose(np.diff(rec.times), 1 / 30.0)
    assert rec.times[0] == pytest.approx(3.0)


def test_about_twenty_responsive_texels_per_grasp():
    rig = BottleRig()
    n = 60
    f = np.full(n, 0.8)
    a = np.zeros(n)
    counts, index = rig.simulate_compact([WATER] * n, f, a, 7)
    responsive = (counts > 0).any(axis=1).sum(axis=1)
    assert 15 <= responsive.mean() <= 25
    assert responsive.min() >= 6


def test_compact_and_full_arrays_give_the_same_readings_and_features():
    rig = BottleRig()
    n = 5
    f, a = np.linspace(0.3, 1.1, n), np.linspace(-25, 25, n)
    full = rig.record_batch([WATER] * n, f, a, 11)
    counts, index = rig.simulate_compact([WATER] * n, f, a, 11)
    for i in range(n):
        ok = index[i] >= 0
        np.testing.assert_array_equal(full[i][:, index[i][ok]], counts[i][:, ok])
        assert full[i].sum() == counts[i].sum()
    np.testing.assert_allclose(features_from_texels(full), features_from_texels(counts), rtol=1e-10, atol=1e-14)


def test_batch_equals_loop_without_noise():
    cfg = BottleRigConfig().without_noise()
    rig = BottleRig(cfg)
    grasp = rig.new_grasp(5)
    acts = [(0.3, -25.0), (0.75, 3.0), (1.1, 25.0)]
    liqs = [WATER, GLYCERINE, 30.0]
    batch = rig.record_batch(liqs, [a[0] for a in acts], [a[1] for a in acts], 0, grasp=grasp,
                             start_times_s=[0.0, 8.0, 16.0])
    for i, ((f, phi), liq) in enumerate(zip(acts, liqs, strict=True)):
        rec = rig.record(liq, f, phi, 123, grasp=grasp, start_time_s=8.0 * i)
        np.testing.assert_array_equal(rec.texels, batch[i])


def test_same_seed_same_recording_different_seed_differs():
    rig = BottleRig()
    a = rig.record(MOTOR_OIL, 0.6, 5.0, 42).texels
    b = rig.record(MOTOR_OIL, 0.6, 5.0, 42).texels
    c = rig.record(MOTOR_OIL, 0.6, 5.0, 43).texels
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_grasp_draw_respects_ranges():
    cfg = BottleRigConfig()
    for seed in range(20):
        g = Grasp.draw(seed, cfg)
        assert np.all((g.texel_gain >= 0.85) & (g.texel_gain <= 1.15))
        # force-controlled grasp: thumb pads balance the four finger pads
        assert g.pad_force_n[4:].sum() == pytest.approx(g.pad_force_n[:4].sum(), rel=1e-12)
        assert np.all((g.pad_force_n > 0.5) & (g.pad_force_n < 8.0))


def test_drift_continues_across_steps_of_one_grasp():
    # static bottle, no noise, only creep: the reading ratio between steps equals the creep law
    cfg = dataclasses.replace(BottleRigConfig(), amplitude_deg=0.0, residual_slosh_rad=0.0, noise_counts=0.0,
                              drift_creep=(-0.05, -0.05), drift_wobble=0.0)
    rig = BottleRig(cfg)
    grasp = rig.new_grasp(2)
    r0 = rig.record(WATER, 0.5, 0.0, 0, grasp=grasp, start_time_s=0.0)
    r1 = rig.record(WATER, 0.5, 0.0, 0, grasp=grasp, start_time_s=80.0)
    i = int(np.argmax(r0.texels[0]))
    t0, t1 = r0.times[0], 80.0 + r1.times[0]

    def d(t):
        return 1 - 0.05 * (1 - math.exp(-t / cfg.drift_tau_s))

    ratio = r1.texels[0, i] / r0.texels[0, i]
    assert ratio == pytest.approx(d(t1) / d(t0), abs=1.0 / r0.texels[0, i])  # rounding of the counts


def test_session_advances_the_clock_and_keeps_the_grasp():
    rig = BottleRig()
    s = BottleSession(rig, GLYCERINE, 0)
    r1 = s.shake(0.5, 0.0)
    r2 = s.shake(0.9, 10.0)
    assert r1.truth.grasp is r2.truth.grasp
    assert s.clock_s == pytest.approx(2 * rig.config.step_duration_s)
    assert r2.truth.theta == pytest.approx(math.log10(1200.0))


# ---------------------------------------------------------------------------------------------
# liquids and validation
# ---------------------------------------------------------------------------------------------


def test_builtin_liquids_and_interpolated_density():
    assert (WATER.viscosity_cst, WATER.density_kg_m3) == (1.0, 998.0)
    assert (MOTOR_OIL.viscosity_cst, MOTOR_OIL.density_kg_m3) == (120.0, 875.0)
    assert (GLYCERINE.viscosity_cst, GLYCERINE.density_kg_m3) == (1200.0, 1260.0)
    assert (MIX_30.viscosity_cst, MIX_30.density_kg_m3) == (30.0, 1195.0)
    assert liquid_from_viscosity(120.0) is MOTOR_OIL
    assert liquid_from_viscosity(GLYCERINE) is GLYCERINE
    # a table point of the glycerol-water line: 75 % glycerol, 35.5 cP at 1193.8 kg/m3
    liq = liquid_from_viscosity(35.5 / 1.1938)
    assert isinstance(liq, Liquid)
    assert liq.density_kg_m3 == pytest.approx(1193.8, abs=1e-6)
    # density rises monotonically along the line
    d = [liquid_from_viscosity(v).density_kg_m3 for v in (2.0, 5.0, 50.0, 500.0)]
    assert d == sorted(d)
    assert WATER.theta == 0.0 and GLYCERINE.theta == pytest.approx(3.0792, abs=1e-4)


@pytest.mark.parametrize("visc", [0.0, -1.0, float("nan"), float("inf"), 0.01, 1e5])
def test_bad_viscosity_raises(visc):
    with pytest.raises(OutOfDomainError, match="cSt"):
        liquid_from_viscosity(visc)
    with pytest.raises(OutOfDomainError):
        BottleRig().record(visc, 0.5, 0.0, 0)


@pytest.mark.parametrize("f,phi,word", [(0.2, 0.0, "frequency"), (1.2, 0.0, "frequency"),
                                        (0.5, 26.0, "angle"), (0.5, -30.0, "angle"),
                                        (float("nan"), 0.0, "finite")])
def test_actions_outside_the_box_raise(f, phi, word):
    with pytest.raises(OutOfDomainError, match=word):
        BottleRig().record(WATER, f, phi, 0)
    with pytest.raises(OutOfDomainError):
        BottleRig().record_batch([1.0, 1.0], [0.5, f], [0.0, phi], 0)


def test_batch_shape_errors_and_config_errors():
    rig = BottleRig()
    with pytest.raises(ShapeError):
        rig.record_batch([1.0, 2.0], [0.5], [0.0, 0.0], 0)
    with pytest.raises(ShapeError):
        rig.record_batch(np.ones((2, 2)), [0.5, 0.5], [0.0, 0.0], 0)
    with pytest.raises(ConfigError):
        rig.record_batch([1.0], [0.5], [0.0], 0, recordings_per_grasp=0)
    with pytest.raises(ConfigError):
        BottleRigConfig(radius_m=-0.01)
    with pytest.raises(ConfigError):
        BottleRigConfig(substeps=0)


# ---------------------------------------------------------------------------------------------
# the rig is not trivial
# ---------------------------------------------------------------------------------------------


def test_liquids_separate_strongly_only_in_some_regions():
    """Fixed grasp, no noise: water-glycerine feature distance over a 9 x 7 action grid."""
    rig = BottleRig(BottleRigConfig().without_noise())
    grasp = rig.new_grasp(3)
    acts = action_grid((9, 7))
    n = len(acts)
    y = {}
    for liq in (WATER, GLYCERINE):
        counts, _ = rig.simulate_compact([liq] * n, acts[:, 0], acts[:, 1], 0, grasp=grasp,
                                         start_times_s=np.zeros(n))
        y[liq.name] = features_from_texels(counts)
    d = np.linalg.norm(y[WATER.name] - y[GLYCERINE.name], axis=1)
    # measured: max 0.418 vs median 0.060 (ratio 7.0); 0.64 vs 0.115 (5.6) before session 13's fix of
    # the rigid part's c.g. and inertia, which shrank the moment that the two fingers share. The
    # bounds are round numbers below those measurements, not reference values: they say the rig is
    # not trivial (the liquids differ strongly somewhere, and little over much of the box)
    assert d.max() > 4 * np.median(d)
    assert np.quantile(d, 0.25) < 0.1  # in a quarter of the box the liquids look alike (measured 0.027)
    assert d.max() > 0.3


def test_oil_and_glycerine_separate_above_noise_only_near_the_mode():
    """With noise and a new grasp per recording: 2f near the slosh mode (f = 1.1 Hz) separates the viscous
    liquids; at 0.5 Hz (everything quasi-static, little in the band) the difference is below the noise."""
    rig = BottleRig()
    n = 16

    def dprime(f, phi):
        y = [features_from_texels(rig.simulate_compact([liq] * n, [f] * n, [phi] * n, seed)[0])
             for seed, liq in ((10, MOTOR_OIL), (11, GLYCERINE))]
        var = [v.var(axis=0, ddof=1) for v in y]
        d2 = ((y[0].mean(0) - y[1].mean(0)) ** 2).sum() - (var[0] + var[1]).sum() / n  # unbiased
        return math.sqrt(max(d2, 0.0)) / math.sqrt(0.5 * (var[0] + var[1]).mean())

    assert dprime(1.1, 0.0) > 1.5
    assert dprime(0.5, 0.0) < 0.8


def test_collect_training_data_protocol_small():
    n = 3 * 130
    seen = []
    data = collect_training_data(n_points=n, seed=1, grid_shape=(5, 5), progress=seen.append)
    assert data.features.shape == (n, N_FEATURES) and data.actions.shape == (n, 2)
    assert sum(seen) == n
    np.testing.assert_allclose(data.features.sum(axis=1), 1.0, rtol=1e-12)
    np.testing.assert_array_equal(np.unique(data.theta), np.log10([1.0, 120.0, 1200.0]))
    assert data.from_grid.sum() == 3 * 65
    assert np.all((data.actions[:, 0] >= 0.3) & (data.actions[:, 0] <= 1.1))
    assert np.all(np.abs(data.actions[:, 1]) <= 25.0)
    grid = action_grid((5, 5))
    g = data.actions[data.from_grid]
    assert all(np.any(np.all(np.isclose(grid, row), axis=1)) for row in g)
    assert data.grasp_id.max() + 1 == 3 * 10  # 13 recordings per grasp
    assert data.inputs.shape == (n, 3)
    with pytest.raises(ConfigError):
        collect_training_data(n_points=100, seed=0)  # not a multiple of 3


def test_run_recording_features():
    acts = np.array([[0.5, 0.0], [0.9, 10.0], [1.1, 25.0]])
    run = run_recording_features(MIX_30, acts, 4)
    assert run.features.shape == (3, N_FEATURES)
    assert run.commanded_angle_deg.shape == (3, 150) and run.tactile_signal.shape == (3, 150)
    assert run.tactile_signal[0].std() == pytest.approx(1.0, rel=1e-9)
    np.testing.assert_allclose(run.commanded_angle_deg[1], 10.0 + 15.0 * np.sin(2 * np.pi * 0.9 * run.times),
                               atol=1e-9)
    with pytest.raises(ShapeError):
        run_recording_features(WATER, np.zeros(3), 0)


def _reference_rk4(f, phi, sp, cfg, psi0, dpsi0):
    """The rig's RK4 written plainly: the trajectory evaluated at each stage's time, one call each."""
    from bayesense.sim.bottle import TANK_ANGLE_SIGN, _pendulum_rhs, wrist_trajectory

    sub, dt = cfg.substeps, 1.0 / (cfg.frame_rate_hz * cfg.substeps)
    args = (cfg.axis_offset_m, sp.hinge_height_m - cfg.axis_height_m, sp.pendulum_length_m,
            cfg.gravity_m_s2 / sp.pendulum_length_m, 2.0 * sp.zeta * sp.omega_rad_s)

    def traj(t):
        return tuple(TANK_ANGLE_SIGN * v for v in wrist_trajectory(t, f, phi, cfg))

    psi, dpsi, t = psi0.copy(), dpsi0.copy(), 0.0
    out = []
    for frame in range(cfg.n_settle_frames + cfg.n_frames):
        if frame >= cfg.n_settle_frames:
            out.append(psi.copy())
        for _ in range(sub):
            qa, qm, qb = traj(t), traj(t + 0.5 * dt), traj(t + dt)
            k1p, k1v = dpsi, _pendulum_rhs(psi, dpsi, *qa, *args)
            k2p, k2v = dpsi + 0.5 * dt * k1v, _pendulum_rhs(psi + 0.5 * dt * k1p, dpsi + 0.5 * dt * k1v, *qm, *args)
            k3p, k3v = dpsi + 0.5 * dt * k2v, _pendulum_rhs(psi + 0.5 * dt * k2p, dpsi + 0.5 * dt * k2v, *qm, *args)
            k4p, k4v = dpsi + dt * k3v, _pendulum_rhs(psi + dt * k3p, dpsi + dt * k3v, *qb, *args)
            psi = psi + dt / 6.0 * (k1p + 2 * k2p + 2 * k3p + k4p)
            dpsi = dpsi + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
            t += dt
    return np.stack(out, -1)


@pytest.mark.parametrize("kw", [{}, {"substeps": 1}, {"ramp_s": 0.0, "substeps": 3}])
def test_integration_matches_a_plain_rk4(kw):
    """_integrate evaluates each frame's trajectory in one call; the slosh angle it gives is that of
    a plain RK4 that evaluates it at every stage (to rounding)."""
    from bayesense.sim.bottle import BottleRigConfig, _integrate, _slosh_arrays

    cfg = BottleRigConfig(**kw)
    rng = np.random.default_rng(3)
    f, phi = np.array([0.31, 0.74, 1.09]), np.array([-25.0, 3.0, 18.0])
    sp = _slosh_arrays(np.array([1.0, 30.0, 1200.0]), np.array([998.0, 1194.0, 1260.0]), cfg)
    psi0, dpsi0 = rng.normal(0, 0.01, 3), rng.normal(0, 0.05, 3)
    got = _integrate(f, phi, sp, cfg, psi0=psi0.copy(), dpsi0=dpsi0.copy())[0]
    want = _reference_rk4(f, phi, sp, cfg, psi0, dpsi0)
    assert got.shape == want.shape == (3, cfg.n_frames)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)
    assert np.abs(want).max() > 0.01  # the bottle sloshes: the comparison is not of zeros


@pytest.mark.parametrize("liquid", [WATER, MIX_30, GLYCERINE])
def test_shake_many_is_bitwise_a_sequence_of_shakes(liquid):
    """Known actions simulated together give the recordings (and leave the generator and clock)
    exactly as one shake() per action does."""
    rig = BottleRig()
    acts = [(0.5, 0.0), (0.93, 7.5), (1.1, -25.0), (0.3, 25.0)]
    one, many = BottleSession(rig, liquid, 11), BottleSession(rig, liquid, 11)
    want = [one.shake(f, a) for f, a in acts]
    got = many.shake_many([f for f, _ in acts], [a for _, a in acts])
    assert len(got) == len(want)
    for w, g in zip(want, got, strict=True):
        assert np.array_equal(w.texels, g.texels) and w.texels.any()
        assert np.array_equal(w.commanded_angle_deg, g.commanded_angle_deg)
        assert (w.frequency_hz, w.angle_deg) == (g.frequency_hz, g.angle_deg)
        assert np.array_equal(w.truth.slosh_angle_rad, g.truth.slosh_angle_rad)
        assert np.array_equal(w.truth.wrench, g.truth.wrench)
        assert w.truth.slosh == g.truth.slosh
    assert many.clock_s == one.clock_s
    assert many.rng.random() == one.rng.random()
    # and the session goes on as it would have
    assert np.array_equal(many.shake(0.6, 3.0).texels, one.shake(0.6, 3.0).texels)


def test_record_sequence_rejects_bad_input():
    rig = BottleRig()
    grasp = rig.new_grasp(0)
    with pytest.raises(ShapeError):
        rig.record_sequence(WATER, [0.5, 0.6], [0.0], 0, grasp, [0.0, 8.0])
    with pytest.raises(ShapeError):
        rig.record_sequence(WATER, [], [], 0, grasp, [])
    with pytest.raises(OutOfDomainError):
        rig.record_sequence(WATER, [0.5, 0.6], [0.0, 0.0], 0, grasp, [0.0, -1.0])
    with pytest.raises(OutOfDomainError):
        rig.record_sequence(WATER, [0.5, 2.0], [0.0, 0.0], 0, grasp, [0.0, 8.0])
    s = BottleSession(rig, WATER, 0)
    with pytest.raises(ShapeError):
        s.shake_many([[0.5, 0.6]], [[0.0, 0.0]])
    assert s.clock_s == 0.0
