"""Figures (PNG) of the soft-robot experiment (paper 001 Figs. 8, 10, 12). Every axis has a unit."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .plots import _plt, _save

METHOD_COLORS = {"polyfit": "tab:gray", "ss-ekf": "tab:purple", "rnn": "tab:olive", "gpr-dbn": "tab:orange",
                 "gpr-ekf": "tab:red", "vai-pf": "tab:blue"}
METHOD_LABELS = {"polyfit": "(a) PolyFit", "ss-ekf": "(b) SS+EKF", "rnn": "(c) RNN", "gpr-dbn": "(d) GPR-DBN forward",
                 "gpr-ekf": "(e) GPR+EKF", "vai-pf": "(f) VaI+PF"}
DT_S = 0.04


def _concat(runs: dict, names, attr):
    parts = []
    for n in names:
        r = runs[n][0]
        parts.append(np.asarray(attr(r)))
    return np.concatenate(parts)


def _boundaries(ax, lengths, labels):
    t = 0.0
    for n, lab in zip(lengths, labels, strict=True):
        ax.axvline(t, color="k", lw=0.5, alpha=0.3)
        ax.text(t + 0.5, 1.0, lab, transform=ax.get_xaxis_transform(), fontsize=7, va="top")
        t += n * DT_S


def fig8_data(signals: dict, runs: dict, path: Path, seed: int = 0) -> str:
    """Fig. 8: (a) one training epoch's input, (b) test inputs nominal vs actual, (c) angle, (d) sensor."""
    from .sim.pneunet_data import EPOCH_SAMPLES, training_inputs

    plt = _plt()
    names = list(signals)
    train_u, _ = training_inputs(seed)
    fig, axes = plt.subplots(4, 1, figsize=(10, 9), constrained_layout=True)
    ax = axes[0]
    ep = train_u[:EPOCH_SAMPLES]
    ax.plot(np.arange(ep.size) * DT_S, ep, lw=0.7, color="tab:blue")
    ax.set_title("(a) training input, one epoch (periodic 4/6/8/10 s, then random steps every 3 s; 1 % noise)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("pressure u [kPa]")
    lengths = [runs[n][0].pressure_kpa.size for n in names]
    t = np.arange(sum(lengths)) * DT_S
    nominal = _concat(runs, names, lambda r: r.pressure_kpa)
    actual = _concat(runs, names, lambda r: r.truth.actual_pressure_kpa)
    ax = axes[1]
    ax.plot(t, actual, color="tab:blue", lw=0.9, label="actual (regulator output)")
    ax.plot(t, nominal, color="tab:red", lw=0.9, ls="--", label="nominal (given to the estimators)")
    ax.set_title("(b) test input pressure")
    ax.set_ylabel("pressure [kPa]")
    ax.legend(fontsize=8, loc="upper right")
    ax = axes[2]
    ax.plot(t, _concat(runs, names, lambda r: r.truth.angle_deg), color="k", lw=0.9, label="true angle")
    ax.plot(t, _concat(runs, names, lambda r: r.camera_deg), color="tab:green", lw=0.4, alpha=0.6,
            label="camera (noisy)")
    ax.set_title("(c) actuator state")
    ax.set_ylabel("bending angle x [deg]")
    ax.legend(fontsize=8, loc="upper right")
    ax = axes[3]
    ax.plot(t, _concat(runs, names, lambda r: r.sensor_v) * 1e3, color="tab:orange", lw=0.8)
    ax.set_title("(d) eGaIn sensor output")
    ax.set_ylabel("sensor voltage y [mV]")
    ax.set_xlabel("time [s]")
    for a in axes[1:]:
        _boundaries(a, lengths, names)
        a.set_xlabel("time [s]")
        a.grid(alpha=0.3)
    return _save(fig, path)


def fig10_estimates(ev: dict, names, path: Path) -> str:
    """Fig. 10: each method's estimated angle against the truth over the tests, and its hysteresis curve."""
    results, runs = ev["results"], ev["runs"]
    lengths = [runs[n][0].pressure_kpa.size for n in names]
    rows = []
    for m in results:
        ests = [results[m][n][0].estimate for n in names]
        var = None if ests[0].var is None else np.concatenate([e.var for e in ests])
        nr = ", ".join(f"{n} {results[m][n][0].nrmse_pct:.2f}%" for n in names)
        rows.append((m, np.concatenate([e.mean for e in ests]), var, f"{METHOD_LABELS.get(m, m)} — nRMSE {nr}"))
    return _estimate_rows(np.arange(sum(lengths)) * DT_S, _concat(runs, names, lambda r: r.pressure_kpa),
                          _concat(runs, names, lambda r: r.truth.angle_deg), "true angle", rows, path,
                          boundaries=(lengths, names))


def _estimate_rows(t, nominal, reference, ref_label: str, rows, path: Path, boundaries=None) -> str:
    """One row per method: the estimate (± 95 %) against a reference over time, and angle vs nominal pressure.

    ``rows``: ``[(method, mean (T,), var (T,) or None, title)]``; ``reference`` ``(T,)`` or ``None``.
    """
    plt = _plt()
    fig, axes = plt.subplots(len(rows), 2, figsize=(12, 2.1 * len(rows) + 0.5),
                             gridspec_kw={"width_ratios": [3.2, 1]}, constrained_layout=True, squeeze=False)
    for i, (m, mean, var, title) in enumerate(rows):
        col = METHOD_COLORS.get(m, "tab:red")
        ax = axes[i, 0]
        if reference is not None:
            ax.plot(t, reference, color="k", lw=0.8, label=ref_label)
        if var is not None:
            sd = np.sqrt(np.maximum(var, 0))
            ax.fill_between(t, mean - 1.96 * sd, mean + 1.96 * sd, color=col, alpha=0.25, lw=0, label="95 % interval")
        ax.plot(t, mean, color=col, lw=0.8, label="estimate")
        ax.set_title(title, fontsize=9)
        ax.set_ylabel("angle x [deg]")
        if boundaries is not None:
            _boundaries(ax, *boundaries)
        ax.grid(alpha=0.3)
        if i == 0:
            ax.legend(fontsize=7, loc="upper right", ncol=3)
        ax = axes[i, 1]
        if reference is not None:
            ax.plot(nominal, reference, color="k", lw=0.5, label=ref_label)
        ax.plot(nominal, mean, color=col, lw=0.5, label="estimate")
        ax.set_ylabel("angle x [deg]")
        ax.grid(alpha=0.3)
        if i == 0:
            ax.set_title("hysteresis: angle vs nominal input", fontsize=9)
            ax.legend(fontsize=7)
    for ax in axes[:, 0]:
        ax.set_xlabel("time [s]")
    for ax in axes[:, 1]:
        ax.set_xlabel("nominal pressure u [kPa]")
    return _save(fig, path)


def log_estimates(res, path: Path) -> str:
    """Each method's estimate on a user's log (:class:`~bayesense.experiments.softrobot.LogFilterResult`),
    against the log's angle column when it has one."""
    rec = res.record
    rows = []
    for m, e in res.estimates.items():
        nr = res.metrics[m]["nrmse_pct"]
        rows.append((m, e.mean, e.var, METHOD_LABELS.get(m, m) + ("" if nr is None else f" — nRMSE {nr:.2f}%")))
    return _estimate_rows(rec.time_s, rec.pressure_kpa, rec.camera_deg, "logged angle", rows, path)


def log_inputs(record, path: Path) -> str:
    """A log's columns over time: nominal pressure [kPa], sensor voltage [mV] and, if present, the angle [deg]."""
    plt = _plt()
    n = 2 if record.camera_deg is None else 3
    fig, axes = plt.subplots(n, 1, figsize=(10, 2.2 * n + 0.4), constrained_layout=True)
    t = record.time_s
    axes[0].plot(t, record.pressure_kpa, color="tab:red", lw=0.8)
    axes[0].set_ylabel("pressure u [kPa]")
    axes[0].set_title("nominal pressure (given to the estimators)", fontsize=9)
    axes[1].plot(t, np.asarray(record.sensor_v) * 1e3, color="tab:orange", lw=0.8)
    axes[1].set_ylabel("sensor y [mV]")
    axes[1].set_title("sensor voltage", fontsize=9)
    if n == 3:
        axes[2].plot(t, record.camera_deg, color="k", lw=0.8)
        axes[2].set_ylabel("angle x [deg]")
        axes[2].set_title("logged angle (the reference of the scores; never given to the estimators)", fontsize=9)
    for a in axes:
        a.grid(alpha=0.3)
        a.set_xlabel("time [s]")
    return _save(fig, path)


def particle_snapshot(models, run, step_index: int, seed: int):
    """One VaI+PF step of Algorithm 1 laid open: predicted particles, weights and resampled particles.

    Streams the PF over ``run`` up to ``step_index - 1``, then performs step ``step_index`` by hand
    with the same conditionals: propagate (B_t), weight by the sensor likelihood (W_t), resample.

    Returns:
        dict with ``predicted`` ``(N,)``, ``weights`` ``(N,)``, ``resampled`` ``(N,)``, ``truth``,
        ``time_s``.
    """
    import torch

    from .experiments.softrobot_estimators import SENSOR_MV_PER_V, make_estimator

    est = make_estimator("vai-pf", models, seed=seed)
    s = est.stream()
    u, y = run.pressure_kpa, run.sensor_v
    k = int(min(max(step_index, 2), u.size - 1))
    for t in range(k):
        s.step(float(u[t]), float(y[t]))
    belief = s.belief
    inputs = torch.tensor([s.u1, s.u2, s.y1], dtype=torch.float32)
    x_prev = belief.particles
    inp = inputs.expand(x_prev.shape[0], 3)
    x_new = s.model.transition.sample(x_prev, inp, s.generator)
    yk = torch.full((x_prev.shape[0], 1), float(y[k]) * SENSOR_MV_PER_V, dtype=torch.float32)
    ll = s.model.observation.log_likelihood(x_new, inp, yk)
    lw = belief.log_weights + ll
    w = torch.softmax(lw, dim=0)
    idx = s.resample(w, s.generator)
    res = x_new[idx]
    return {"predicted": x_new[:, 0].numpy().astype(float), "weights": w.numpy().astype(float),
            "resampled": res[:, 0].numpy().astype(float), "truth": float(run.truth.angle_deg[k]),
            "time_s": k * DT_S}


def fig12_particles(models, run, path: Path, seed: int = 0, frac: float = 35.5 / 48.0) -> str:
    """Fig. 12: the PF's resampling procedure at one step of a test (paper: 35.5 s into Fig. 10f)."""
    plt = _plt()
    snap = particle_snapshot(models, run, int(frac * run.pressure_kpa.size), seed)
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), constrained_layout=True, sharex=True)
    lo = min(snap["predicted"].min(), snap["truth"]) - 0.5
    hi = max(snap["predicted"].max(), snap["truth"]) + 0.5
    bins = np.linspace(lo, hi, 40)
    axes[0].hist(snap["predicted"], bins=bins, color="tab:blue", alpha=0.8)
    axes[0].set_title("(a) predicted particles $B_t$ (actuator CVAE)", fontsize=9)
    axes[0].set_ylabel("particles")
    axes[1].hist(snap["predicted"], bins=bins, weights=snap["weights"], color="tab:orange", alpha=0.8)
    axes[1].set_title("(b) weights $W_t$ (sensor CVAE likelihood), mass per bin", fontsize=9)
    axes[1].set_ylabel("probability")
    axes[2].hist(snap["resampled"], bins=bins, color="tab:green", alpha=0.8)
    axes[2].set_title("(c) resampled particles (systematic)", fontsize=9)
    axes[2].set_ylabel("particles")
    for a in axes:
        a.axvline(snap["truth"], color="k", ls="--", lw=1, label="true angle")
        a.set_xlabel("bending angle x [deg]")
        a.grid(alpha=0.3)
    axes[2].legend(fontsize=8)
    fig.suptitle(f"VaI+PF at t = {snap['time_s']:.2f} s", fontsize=10)
    return _save(fig, path)
