"""Coverage and MSE of the viscosity estimator on viscosities outside the training set.

    python benchmarks/viscosity_unseen.py [--model DIR] [--strategies active,random,frequency]
                                          [--seeds 9001,9002] [--viscosities 2,5,...]
                                          [--out out/viscosity_unseen.json] [--density mix|line]

Glycerol–water mixes at 2, 5, 15, 30, 60, 250, 600 cSt (densities from the Dow table) plus the
training viscosities 1, 120 and 1200 cSt (``--viscosities`` for others), 20 steps each, one run per
seed; prints per strategy the
MSE of the final posterior mean (log10 cSt), the 95 % interval coverage and every run's error.

``--density line`` runs the same bottles with the density the sensor model implicitly assumes
instead: interpolated in θ = log10 cSt through the three training liquids (water 998, motor oil
875, glycerine 1260 kg/m³). Comparing the two isolates the density confound (the fill height of
the 160 g contents sets the slosh mode, and the model has no density input).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

import bayesense
from bayesense.errors import BayesenseError, ConfigError
from bayesense.experiments import viscosity as V
from bayesense.io import atomic_file
from bayesense.outputs import check_output_file, is_bayesense_json
from bayesense.sim.bottle import TRAINING_LIQUIDS

VISCOSITIES = (2, 5, 15, 30, 60, 250, 600, 1, 120, 1200)


def line_density(viscosity_cst: float) -> float:
    """The density on the training liquids' line, piecewise linear in log10 cSt (clamped at the ends)."""
    th = [math.log10(liq.viscosity_cst) for liq in TRAINING_LIQUIDS]
    rho = [liq.density_kg_m3 for liq in TRAINING_LIQUIDS]
    return float(np.interp(math.log10(viscosity_cst), th, rho))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=None, help="sensor model folder or file (default: the shipped model)")
    ap.add_argument("--strategies", default="active,random,frequency",
                    help="comma-separated strategies: active, random, grid, frequency")
    ap.add_argument("--seeds", default="9001,9002",
                    help="comma-separated seed sets; each (viscosity, seed) run uses seed * 7 + int(viscosity)")
    ap.add_argument("--viscosities", default=",".join(str(v) for v in VISCOSITIES),
                    help="comma-separated viscosities (cSt) to run")
    ap.add_argument("--steps", type=int, default=20, help="steps per run (>= 1)")
    ap.add_argument("--out", default="out/viscosity_unseen.json", help="JSON file to write")
    ap.add_argument("--density", choices=("mix", "line"), default="mix",
                    help="mix: glycerol-water densities (the default bottles); line: the training liquids' line")
    a = ap.parse_args()
    try:
        run(a)
    except BayesenseError as exc:  # bad options: one line, as the command line's
        raise SystemExit(f"error: {exc}") from None


RESULT = "viscosity unseen"  # this script's JSON, the only file its --out replaces


def _ours(path: Path) -> bool:
    """Empty, or this script's JSON: by its "result", or (written before it had one) strategies
    only, each with its runs and coverage."""
    if is_bayesense_json(path, RESULT):
        return True
    try:
        d = json.loads(path.read_text())
        return bool(d) and all(isinstance(v, dict) and {"runs", "coverage_95", "mse_final"} <= v.keys()
                               for v in d.values())
    except (OSError, ValueError, AttributeError):
        return False


def _numbers(text: str, kind, option: str) -> list:
    try:
        return [kind(v) for v in text.split(",")]
    except ValueError:
        raise ConfigError(f"{option} must be comma-separated {kind.__name__}s, got {text!r}") from None


def run(a) -> None:
    seeds = _numbers(a.seeds, int, "--seeds")
    viscosities = _numbers(a.viscosities, float, "--viscosities")
    for strat in a.strategies.split(","):  # every option checked before the first run
        for c in viscosities:
            V.check_run_options(c, strat, a.steps)
    out = check_output_file(a.out, "--out", _ours, f"a {RESULT} result (this script's JSON)")
    torch.set_num_threads(1)
    gp = V.load_sensor_model(a.model)
    result = {"result": RESULT, "bayesense_version": bayesense.__version__}
    for strat in a.strategies.split(","):
        rows = []
        t0 = time.time()
        for c in viscosities:
            for sd in seeds:
                rho = line_density(c) if a.density == "line" else None
                r = V.run_estimation(gp, c, strat, a.steps, sd * 7 + int(c), time_cap_s=0.3, density_kg_m3=rho)
                err = r.final.mean - r.true_log10_cst
                sdv = math.sqrt(r.final.variance)
                rows.append({"viscosity_cst": c, "seed": sd, "error": err, "sd": sdv,
                             "covered": abs(err) <= 1.959964 * sdv})
        e = np.array([r["error"] for r in rows])
        cov = float(np.mean([r["covered"] for r in rows]))
        result[strat] = {"mse_final": float(np.mean(e**2)), "coverage_95": cov, "density": a.density, "runs": rows}
        print(f"{strat}: MSE {np.mean(e**2):.3f}  coverage {cov:.2f}  ({len(rows)} runs, {time.time() - t0:.0f} s)")
        for c in viscosities:
            sel = [r for r in rows if r["viscosity_cst"] == c]
            print(f"   {c:6g} cSt  errors {[round(r['error'], 2) for r in sel]}  sd {[round(r['sd'], 2) for r in sel]}")
    with atomic_file(out, suffix=".json") as tmp:
        Path(tmp).write_text(json.dumps(result, indent=2))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
