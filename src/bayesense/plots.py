"""Figures (PNG) of both experiments. Every axis carries a label with its unit."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

STRATEGY_COLORS = {"active": "tab:red", "random": "tab:blue", "frequency": "tab:green", "grid": "black"}


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> str:
    """Save ``fig`` as PNG at ``path`` atomically (:func:`bayesense.io.atomic_file`: a link written
    through, the mode of an existing file kept); its metadata names bayesense as the software, which
    is how an output folder tells its figures from another program's (:mod:`bayesense.outputs`)."""
    import matplotlib

    from . import __version__
    from .io import atomic_file

    with atomic_file(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight", format="png",
                    metadata={"Software": f"bayesense {__version__} (matplotlib {matplotlib.__version__})"})
    _plt().close(fig)
    return path.name


# ------------------------------------------------------------------------------------------------
# viscosity (paper 000)
# ------------------------------------------------------------------------------------------------
def viscosity_gp_slices(gp, path: Path, n: int = 81) -> str:
    """Fig. 2: GP mean over the action grid at the 1.5 Hz and 1.8 Hz output bins, water vs glycerine."""
    import torch

    from .experiments.viscosity_noise import whitening_of
    from .features.tactile import FEATURE_FREQS_HZ

    plt = _plt()
    w = whitening_of(gp)
    tr = gp.meta.get("observation_transform") or {}
    unit = f"ln(normalized power + {tr['floor']:g})" if tr.get("name") == "log_floor" else "normalized power"
    lo, hi = gp.meta.get("box_lower", [0.3, -25]), gp.meta.get("box_upper", [1.1, 25])
    f = np.linspace(lo[0], hi[0], n)
    a = np.linspace(lo[1], hi[1], n)
    F, A = np.meshgrid(f, a, indexing="xy")
    bins = [int(np.argmin(np.abs(FEATURE_FREQS_HZ - b))) for b in (1.5, 1.8)]
    fig, axes = plt.subplots(2, 2, figsize=(9, 7), constrained_layout=True)
    for j, (lname, th) in enumerate((("water (1 cSt)", 0.0), ("glycerine (1200 cSt)", math.log10(1200)))):
        Z = torch.as_tensor(np.column_stack([np.full(F.size, th), F.ravel(), A.ravel()]), dtype=torch.float64)
        m, _ = gp.predict(Z)
        m = m.numpy()
        if w is not None:  # back to feature units (log band power) at each action
            m = w.invert(m, Z[:, 1:].numpy())
        for i, b in enumerate(bins):
            ax = axes[i, j]
            im = ax.pcolormesh(F, A, m[:, b].reshape(F.shape), shading="auto", cmap="jet")
            fig.colorbar(im, ax=ax, label=unit)
            ax.set_title(f"{lname}: power at {FEATURE_FREQS_HZ[b]:.2f} Hz")
            ax.set_xlabel("shaking frequency f [Hz]")
            ax.set_ylabel("rotation angle φ [deg]")
    return _save(fig, path)


def viscosity_run(run, path: Path) -> str:
    """Fig. 3: a run step by step (every other step): commanded joint angle, tactile signal, belief."""
    plt = _plt()
    steps = [s for s in run.steps if s.commanded_angle is not None][::2]
    n = max(1, len(steps))
    fig, axes = plt.subplots(3, n, figsize=(1.7 * n + 1, 6), sharey="row", squeeze=False)
    th = np.linspace(-1, 4, 400)
    prior_m, prior_v = run.prior
    for k, s in enumerate(steps):
        ax = axes[0, k]
        ax.plot(s.times, s.commanded_angle, color="tab:blue", lw=1)
        ax.set_title(f"t={s.step}\n{s.frequency_hz:.2f} Hz, {s.angle_deg:+.0f}°", fontsize=8)
        ax = axes[1, k]
        ax.plot(s.times, s.tactile, color="tab:orange", lw=0.8)
        ax = axes[2, k]
        pdf = np.exp(-0.5 * (th - s.mean) ** 2 / s.variance) / math.sqrt(2 * math.pi * s.variance)
        ax.fill_between(th, pdf, color="tab:red", alpha=0.5)
        if run.true_log10_cst is not None:
            ax.axvline(run.true_log10_cst, color="k", ls="--", lw=0.8)
        ax.set_xlim(-1, 4)
        ax.set_xlabel("log10 ν [cSt]", fontsize=8)
        for r in range(3):
            axes[r, k].tick_params(labelsize=7)
        axes[0, k].set_xlabel("time [s]", fontsize=7)
        axes[1, k].set_xlabel("time [s]", fontsize=7)
    axes[0, 0].set_ylabel("joint angle [deg]")
    axes[1, 0].set_ylabel("tactile PC [a.u.]")
    axes[2, 0].set_ylabel("belief density")
    truth = f"true log10 ν = {run.true_log10_cst:.2f}" if run.true_log10_cst is not None else ""
    fig.suptitle(f"{run.strategy} run, {truth} (prior N({prior_m}, {prior_v}))")
    fig.tight_layout()
    return _save(fig, path)


def _per_step(strategies: dict, key: str, ylabel: str, title: str, path: Path) -> str:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    for s, r in strategies.items():
        v = r[key]
        ax.semilogy(np.arange(1, len(v) + 1), v, marker="o", ms=3, label=s, color=STRATEGY_COLORS.get(s))
    ax.set_xlabel("step")
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # steps are whole numbers
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend()
    ax.grid(alpha=0.3, which="both")
    return _save(fig, path)


def viscosity_variance(strategies: dict, path: Path) -> str:
    """Fig. 4: mean posterior variance vs step, one line per strategy (log scale)."""
    return _per_step(strategies, "variance_per_step", "posterior variance of log10 ν [(log10 cSt)²]",
                     "posterior variance (mean over liquids and trials)", path)


def viscosity_mse(strategies: dict, path: Path) -> str:
    """MSE of the posterior mean vs step, one line per strategy (log scale)."""
    return _per_step(strategies, "mse_per_step", "MSE of posterior mean [(log10 cSt)²]",
                     "estimation error (mean over liquids and trials)", path)


def viscosity_landscapes(arrays: dict, path: Path) -> str:
    """Fig. 5: information landscapes for the broad and the narrow belief."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(arrays), figsize=(5.2 * len(arrays), 4.2), constrained_layout=True)
    axes = np.atleast_1d(axes)
    for ax, (name, (F, A, MI)) in zip(axes, arrays.items(), strict=True):
        im = ax.pcolormesh(F, A, MI, shading="auto", cmap="jet")
        i = np.unravel_index(np.argmax(MI), MI.shape)
        ax.plot(F[i], A[i], "w*", ms=12, mec="k")
        fig.colorbar(im, ax=ax, label="mutual information I(θ; y | x) [nats]")
        ax.set_xlabel("shaking frequency f [Hz]")
        ax.set_ylabel("rotation angle φ [deg]")
        ax.set_title(f"{name} belief")
    return _save(fig, path)


def viscosity_argmax_sweep(sweep: dict, path: Path, land: dict | None = None) -> str:
    """Where the landscape peaks, belief by belief: argmax frequency and angle against the belief
    mean, one line per belief variance, GP-only (solid, as Fig. 5) and the estimator's first-step
    objective (dashed); the two Fig. 5 beliefs' argmax (``land``) starred."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10.4, 4.0), constrained_layout=True)
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for key, ls in (("gp", "-"), ("model", "--")):
        rows = sweep.get(key) or []
        for c, v in zip(colors, sweep["variances"], strict=False):
            rs = sorted((r for r in rows if r["variance"] == v), key=lambda r: r["mean"])
            if not rs:
                continue
            m = [r["mean"] for r in rs]
            lab = f"{'GP (Fig. 5)' if key == 'gp' else 'estimator'}, variance {v:g}"
            for ax, j in zip(axes, (0, 1), strict=True):
                ax.plot(m, [r["argmax"][j] for r in rs], ls, color=c, marker=".", label=lab)
    for name, d in (land or {}).items():
        b = d["belief"]
        for ax, j in zip(axes, (0, 1), strict=True):
            ax.plot(b["mean"], d["argmax"][j], "k*", ms=11)
            ax.annotate(f"Fig. 5 {name}", (b["mean"], d["argmax"][j]), textcoords="offset points",
                        xytext=(4, 6), fontsize=8)
    axes[0].set_ylabel("argmax shaking frequency f [Hz]")
    axes[1].set_ylabel("argmax rotation angle φ [deg]")
    for ax in axes:
        ax.set_xlabel("belief mean [log10 cSt]")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7, loc="best")
    fig.suptitle(f"most informative action vs belief ({sweep['grid']}×{sweep['grid']} grid)")
    return _save(fig, path)


VISCOSITY_FIGURES = ("fig2_gp_slices", "fig3_run", "fig4_variance", "fig4b_mse", "fig5_landscapes",
                     "fig5c_argmax_sweep")  # the benchmark's figure files (.png), as viscosity_figures names them


def viscosity_figures(gp, runs: dict, figure_run, land_arrays: dict, out: Path, *, sweep: dict | None = None,
                      land: dict | None = None) -> dict:
    """Write Figs. 2–5 (+ MSE per step, + the landscape sweep when given) into ``out``; returns name → file."""
    from .experiments.viscosity import RunResult  # noqa: F401  (type only)

    strategies = {}
    for s, rs in runs.items():
        strategies[s] = {
            "variance_per_step": np.mean([[st.variance for st in r.steps] for r in rs], 0).tolist(),
            "mse_per_step": np.mean([[(st.mean - r.true_log10_cst) ** 2 for st in r.steps] for r in rs], 0).tolist(),
        }
    figs = {
        "fig2_gp_slices": viscosity_gp_slices(gp, out / "fig2_gp_slices.png"),
        "fig4_variance": viscosity_variance(strategies, out / "fig4_variance.png"),
        "fig4b_mse": viscosity_mse(strategies, out / "fig4b_mse.png"),
        "fig5_landscapes": viscosity_landscapes(land_arrays, out / "fig5_landscapes.png"),
    }
    if figure_run is not None:
        figs["fig3_run"] = viscosity_run(figure_run, out / "fig3_run.png")
    if sweep is not None:
        figs["fig5c_argmax_sweep"] = viscosity_argmax_sweep(sweep, out / "fig5c_argmax_sweep.png", land)
    return figs
