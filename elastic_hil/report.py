"""Metrics and figures of a run, from its MCAP alone (what Foxglove would show)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.reader import make_reader


@dataclass
class RunData:
    cycle: np.ndarray
    t_s: np.ndarray
    est: dict[str, np.ndarray]
    truth: dict[str, np.ndarray]
    q_d: np.ndarray
    tau_m: np.ndarray


def load_run(path: Path, cycle_hz: float = 1000.0) -> RunData:
    topics: dict[str, dict[int, dict]] = {"/estimate": {}, "/truth": {}, "/command": {}}
    with open(path, "rb") as f:
        for _s, ch, msg in make_reader(f).iter_messages(topics=list(topics)):
            o = json.loads(msg.data)
            topics[ch.topic][o["cycle"]] = o
    cycles = np.array(sorted(set(topics["/estimate"]) & set(topics["/truth"]) & set(topics["/command"])))
    est = {k: np.array([topics["/estimate"][c][k] for c in cycles]) for k in ("theta", "q", "dtheta", "dq")}
    tru = {k: np.array([topics["/truth"][c][k] for c in cycles]) for k in ("theta", "q", "dtheta", "dq")}
    return RunData(cycles, cycles / cycle_hz, est, tru, np.array([topics["/command"][c]["q_d"] for c in cycles]),
                   np.array([topics["/command"][c]["tau_m"] for c in cycles]))


def metrics(run: RunData, joint: int, amplitude_rad: float, move_end_s: float) -> dict[str, float]:
    """Estimation errors, tracking error, overshoot, residual vibration (p2p link position in the 1 s
    after the move ends), settling time (to within 2 % of the amplitude, from the move's end)."""
    j = joint - 1
    rms = lambda v: float(np.sqrt(np.mean(np.square(v))))  # noqa: E731
    skip = run.t_s >= 0.1
    out: dict[str, float] = {}
    for k in ("theta", "q", "dtheta", "dq"):
        e = (run.est[k] - run.truth[k])[skip, j]
        out[f"rms_err_{k}"] = rms(e)
        out[f"peak_err_{k}"] = float(np.max(np.abs(e)))
    tors_e = ((run.est["theta"] - run.est["q"]) - (run.truth["theta"] - run.truth["q"]))[skip, j]
    tors = (run.truth["theta"] - run.truth["q"])[:, j]
    out["rms_err_torsion"] = rms(tors_e)
    out["peak_err_torsion"] = float(np.max(np.abs(tors_e)))
    out["peak_torsion"] = float(np.max(np.abs(tors)))
    out["torsion_swing"] = float(np.ptp(tors))
    out["peak_dq"] = float(np.max(np.abs(run.truth["dq"][:, j])))
    q = run.truth["q"][:, j]
    qd = run.q_d[:, j]
    out["rms_tracking"] = rms(q - qd)
    target = qd[-1]
    a = abs(amplitude_rad) if amplitude_rad else 1.0
    s = np.sign(amplitude_rad) if amplitude_rad else 1.0
    out["overshoot"] = float(max(0.0, s * (q - target).max() if s > 0 else -(q - target).min()) / a)
    after = run.t_s >= move_end_s
    window = after & (run.t_s < move_end_s + 1.0)
    out["residual_p2p"] = float(np.ptp(q[window])) if window.any() else float("nan")
    outside = np.nonzero(after & (np.abs(q - target) > 0.02 * a))[0]
    out["settling_s"] = float(run.t_s[outside[-1]] - move_end_s) if len(outside) else 0.0
    return out


def plot_observer(run: RunData, joint: int, title: str, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    j = joint - 1
    fig, axes = plt.subplots(5, 1, figsize=(9, 11), sharex=True)
    rows = [("theta", "motor position theta [rad]"), ("q", "link position q [rad]"),
            ("dtheta", "motor velocity theta' [rad/s]"), ("dq", "link velocity q' [rad/s]")]
    for ax, (k, label) in zip(axes, rows):
        ax.plot(run.t_s, run.truth[k][:, j], label="true", lw=1.6)
        ax.plot(run.t_s, run.est[k][:, j], "--", label="estimated", lw=1.2)
        ax.set_ylabel(label)
        ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.3)
    tt = (run.truth["theta"] - run.truth["q"])[:, j] * 1e3
    te = (run.est["theta"] - run.est["q"])[:, j] * 1e3
    axes[4].plot(run.t_s, tt, label="true", lw=1.6)
    axes[4].plot(run.t_s, te, "--", label="estimated", lw=1.2)
    axes[4].set_ylabel("torsion theta - q [mrad]")
    axes[4].set_xlabel("time [s]")
    axes[4].legend(loc="best", fontsize=8)
    axes[4].grid(alpha=0.3)
    fig.suptitle(f"{title}\njoint {joint}")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_comparison(runs: dict[str, RunData], joint: int, title: str, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    j = joint - 1
    fig, axes = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    first = next(iter(runs.values()))
    axes[0].plot(first.t_s, np.rad2deg(first.q_d[:, j]), "k:", label="desired q_d", lw=1.2)
    for name, r in runs.items():
        axes[0].plot(r.t_s, np.rad2deg(r.truth["q"][:, j]), label=f"{name}: link q", lw=1.2)
        axes[1].plot(r.t_s, np.rad2deg(r.truth["q"][:, j] - r.q_d[:, j]), label=name, lw=1.2)
        axes[2].plot(r.t_s, r.tau_m[:, j], label=name, lw=1.0)
    axes[0].set_ylabel("link position [deg]")
    axes[1].set_ylabel("tracking error q - q_d [deg]")
    axes[2].set_ylabel("motor torque command [N m]")
    axes[2].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    fig.suptitle(f"{title}\njoint {joint}")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
