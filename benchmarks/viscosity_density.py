"""What an unknown density does to the viscosity sensor model's reading, and what the training data can say about it.

    python benchmarks/viscosity_density.py [--model DIR] [--viscosities 3,7,12,30] [--grasps 12]
                                           [--seed 0] [--out out/viscosity_density.json]

Part 1, the confound. For each viscosity, the same bottle is recorded twice: with the
glycerol–water density (the benchmark's bottles) and with the density the sensor model implicitly
assumes (interpolated in θ through water 998, motor oil 875 and glycerine 1260 kg/m³, as
``viscosity_unseen.py --density line``). Each is recorded at a 8×5 grid of actions, one grasp per
sweep and ``--grasps`` sweeps, and the model-space observations are averaged per action. The
difference Δ(x) (the density's effect at action x) is fitted by least squares, over all actions
and outputs at once, by one common shift of θ (loading ∂μ/∂θ at each action) and by one common
shift of the frequency (loading ∂μ/∂f, what a moved slosh resonance would look like if the model
only had to be read at another frequency). R² says how much of Δ each explains.

Part 2, what the training data say. The model's training set (seed ``--seed``, as ``viscosity
train``) is split by liquid; each liquid is predicted by the model conditioned on the other two
(same hyperparameters and pseudo-inputs, as the discrepancy fit does), and each recording's
residual is read as a θ error by generalized least squares along ∂μ/∂θ with the estimator's
observation covariance (noise, grasp part, discrepancy field, latent variance). The
information-weighted mean per left-out liquid is the shift that persists over a run of that liquid.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from viscosity_unseen import line_density  # this folder is on sys.path when run as a script

from bayesense.experiments import viscosity as V
from bayesense.sim.bottle import BottleRig, Liquid, glycerol_water_density
from bayesense.sim.bottle_data import run_recording_features

FREQS = np.linspace(0.35, 1.05, 8)
ANGLES = np.linspace(-20.0, 20.0, 5)


def mean_observations(gp, liquid: Liquid, actions: np.ndarray, grasps: int, seed: int) -> np.ndarray:
    """``(A, E)`` model-space observations at each action, averaged over ``grasps`` sweeps (one grasp each)."""
    rig = BottleRig()
    sweep = np.vstack([V.model_first_action(gp), actions])  # step 1 is the reference action
    acc = np.zeros((actions.shape[0], gp.output_dim))
    for g in range(grasps):
        run = run_recording_features(liquid, sweep, np.random.default_rng([seed, g]), rig=rig)
        acc += V.model_observation(gp, run.features[1:], actions).numpy()
    return acc / grasps


def common_shift_fit(delta: np.ndarray, loading: np.ndarray) -> tuple[float, float]:
    """Least-squares ``c`` in ``delta ≈ c · loading`` over every action and output, and its R²."""
    d, L = delta.ravel(), loading.ravel()
    c = float(L @ d / (L @ L))
    return c, float(1.0 - ((d - c * L) ** 2).sum() / (d**2).sum())


def model_gradients(gp, theta: float, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(A, E)`` ∂μ/∂θ and ∂μ/∂f of the model's mean at θ and each action."""
    X = torch.tensor(np.column_stack([np.full(len(actions), theta), actions]), dtype=torch.float64,
                     requires_grad=True)
    mu, _ = gp.predict(X, include_noise=False)
    J = np.stack([torch.autograd.grad(mu[:, e].sum(), X, retain_graph=e + 1 < mu.shape[1])[0].numpy()
                  for e in range(mu.shape[1])], 1)
    return J[:, :, 0], J[:, :, 1]


def confound(gp, viscosities, grasps: int, seed: int) -> list[dict]:
    acts = np.array([(f, a) for f in FREQS for a in ANGLES])
    rows = []
    for k, cst in enumerate(viscosities):
        th = math.log10(cst)
        rho_mix, rho_line = float(glycerol_water_density(cst)), line_density(cst)
        y_mix = mean_observations(gp, Liquid("mix", cst, rho_mix), acts, grasps, seed + 1000 * k)
        y_line = mean_observations(gp, Liquid("line", cst, rho_line), acts, grasps, seed + 1000 * k + 500)
        Jt, Jf = model_gradients(gp, th, acts)
        delta = y_mix - y_line
        c_t, r2_t = common_shift_fit(delta, Jt)
        c_f, r2_f = common_shift_fit(delta, Jf)
        rows.append({"viscosity_cst": cst, "density_mix": rho_mix, "density_line": rho_line,
                     "theta_shift": c_t, "theta_shift_r2": r2_t,
                     "theta_shift_per_100_kg_m3": 100.0 * c_t / (rho_mix - rho_line),
                     "frequency_shift_hz": c_f, "frequency_shift_r2": r2_f,
                     "delta_rms": float(np.sqrt((delta**2).mean()))})
        r = rows[-1]
        print(f"{cst:g} cSt: density {rho_mix:.0f} (mix) vs {rho_line:.0f} (line): common θ shift "
              f"{c_t:+.3f} (R² {r2_t:.2f}; {r['theta_shift_per_100_kg_m3']:+.3f} per 100 kg/m³), common "
              f"frequency shift {c_f:+.4f} Hz (R² {r2_f:.3f}); r.m.s. Δ {r['delta_rms']:.3f}", flush=True)
    return rows


def leave_one_liquid_out(gp, seed: int) -> list[dict]:
    from bayesense.experiments.viscosity_noise import NoiseWhitening, grasp_bias_of
    from bayesense.features.tactile import stabilize_features
    from bayesense.sim.bottle_data import collect_training_data

    d = collect_training_data(n_points=int(gp.meta.get("num_train", 4563)) + int(gp.meta.get("num_valid", 507)),
                              seed=seed)
    X = torch.as_tensor(np.column_stack([d.theta, d.actions]), dtype=torch.float64)
    tr = gp.meta["observation_transform"]
    Y = torch.as_tensor(NoiseWhitening.from_meta(tr["whitening"]).apply(stabilize_features(d.features), d.actions))
    train = ~V._validation_mask(X.shape[0], 0.1, seed, d.grasp_id)
    Xt, Yt = X[train], Y[train]
    bias = grasp_bias_of(gp)
    noise = bias.noise_cov.numpy()
    Sd = bias.disc_cov.numpy()
    E = Yt.shape[1]
    rows = []
    for lv, m, mu, var, D in V.leave_one_liquid_out(gp, Xt, Yt, theta_grad=True):
        R = (Yt[m] - mu).numpy()
        v = bias.disc_scale.at(Xt[m, 1:]).clamp_min(0).numpy()
        S = noise[None] + v[:, None, None] * Sd[None]
        S[:, np.arange(E), np.arange(E)] += var.mean(1).numpy()[:, None]
        q = np.linalg.solve(S, D[..., None])[..., 0]
        info = np.einsum("ne,ne->n", q, D)
        err = np.einsum("ne,ne->n", q, R) / info
        w = info / info.sum()
        mean = float(w @ err)
        rows.append({"left_out_log10_cst": float(lv), "recordings": int(m.sum()), "persistent_theta_shift": mean,
                     "median_theta_error": float(np.median(err)),
                     "weighted_sd_theta_error": float(np.sqrt(w @ (err - mean) ** 2))})
        print(f"left out θ = {lv:.2f}: persistent θ shift {mean:+.3f} (information-weighted mean of "
              f"{int(m.sum())} recordings; median {np.median(err):+.3f}, weighted s.d. "
              f"{rows[-1]['weighted_sd_theta_error']:.3f})", flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None)
    ap.add_argument("--viscosities", default="3,7,12,30")
    ap.add_argument("--grasps", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/viscosity_density.json")
    a = ap.parse_args()
    torch.set_num_threads(1)
    gp = V.load_sensor_model(a.model)
    t0 = time.perf_counter()
    out = {"confound": confound(gp, [float(v) for v in a.viscosities.split(",")], a.grasps, a.seed),
           "leave_one_liquid_out": leave_one_liquid_out(gp, a.seed), "seconds": time.perf_counter() - t0}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {a.out} ({out['seconds']:.0f} s)")


if __name__ == "__main__":
    main()
