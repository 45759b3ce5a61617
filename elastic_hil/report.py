"""Metrics and figures of a run, from its MCAP alone (what Foxglove would show)."""

from __future__ import annotations

import json
import textwrap
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from scipy.signal import butter, filtfilt

from robot_model.description import RobotDescription
from elastic_hil.naive import naive_with_torque_sensor, naive_without_torque_sensor
from gateway.control.moves import MoveSpec


@dataclass
class RunData:
    cycle: np.ndarray
    t_s: np.ndarray
    est: dict[str, np.ndarray]
    truth: dict[str, np.ndarray]
    q_d: np.ndarray
    tau_m: np.ndarray
    meas: dict[str, np.ndarray] = field(default_factory=dict)  # theta, tau_j as the gateway received them


def load_run(path: Path, cycle_hz: float = 1000.0) -> RunData:
    topics: dict[str, dict[int, dict]] = {"/estimate": {}, "/truth": {}, "/command": {}, "/measurement": {}}
    with open(path, "rb") as f:
        for _s, ch, msg in make_reader(f).iter_messages(topics=list(topics)):
            o = json.loads(msg.data)
            topics[ch.topic][o["cycle"]] = o
    cycles = np.array(sorted(set(topics["/estimate"]) & set(topics["/truth"]) & set(topics["/command"])
                             & set(topics["/measurement"])))
    est = {k: np.array([topics["/estimate"][c][k] for c in cycles]) for k in ("theta", "q", "dtheta", "dq")}
    tru = {k: np.array([topics["/truth"][c][k] for c in cycles]) for k in ("theta", "q", "dtheta", "dq")}
    meas = {k: np.array([topics["/measurement"][c][k] for c in cycles]) for k in ("theta", "tau_j", "acc", "flags")}
    # the torque that reached the motors (the command while the gateway sends and the robot runs)
    meas["tau_applied"] = np.array([topics["/command"][c].get("tau_applied", topics["/command"][c]["tau_m"])
                                    for c in cycles])
    return RunData(cycles, cycles / cycle_hz, est, tru, np.array([topics["/command"][c]["q_d"] for c in cycles]),
                   np.array([topics["/command"][c]["tau_m"] for c in cycles]), meas)


def _rms(v: np.ndarray, axis: int = 0) -> np.ndarray:
    return np.sqrt(np.mean(np.square(v), axis=axis))


def estimation_errors(estimate: dict[str, np.ndarray], truth: dict[str, np.ndarray]) -> dict[str, list[float]]:
    """RMS and peak error per joint of q, q' and the torsion theta - q, over every sample given
    (the report passes all of them: from cycle 0 on, start-up included)."""
    out: dict[str, list[float]] = {}
    tors_e = (estimate["theta"] - estimate["q"]) - (truth["theta"] - truth["q"])
    for name, e in (("q", estimate["q"] - truth["q"]), ("dq", estimate["dq"] - truth["dq"]), ("torsion", tors_e)):
        out[f"rms_err_{name}"] = _rms(e).tolist()
        out[f"peak_err_{name}"] = np.max(np.abs(e), axis=0).tolist()
    return out


# the elastic modes (KR15/2 9-11 Hz, LWR axis 2 10.7 Hz): zero-phase, flat to 1 % over 7-21 Hz, -6 dB at the edges
VIBRATION_BAND_HZ = (5.0, 30.0)
SETTLE_BAND = 0.02
EDGE_S = 0.1  # zero-phase filters are unreliable this close to the record's end


def step_metrics(t_s: np.ndarray, y: np.ndarray, y_start: float, y_final: float, t_ref_start_s: float,
                 t_ref_end_s: float, band_hz: tuple[float, float] = VIBRATION_BAND_HZ,
                 window_s: float = 1.0) -> dict[str, float]:
    """Step (or move) response metrics of a link position y(t), separating response and vibration:

    - smooth response: y low-passed below band_hz[0] (4th-order Butterworth, zero-phase);
      vibration: y band-passed in band_hz (the elastic modes), zero-phase.
    - overshoot: the smooth response's largest excursion past y_final, in parts of the step;
    - rise time: 10 % to 90 % of the step (smooth response);
    - settling time: after the reference's end, until the link position itself stays within 2 % of
      the step (vibration included: the arm is there);
    - residual vibration: peak-to-peak of the vibration in the window_s from the settling time on
      (the last window_s of the record if it never settles), so neither the step itself nor the
      slow approach counts. The closed loops here (20-30 rad/s) ring at about 5 Hz, just below
      the elastic modes (55-68 rad/s): what rings in the band after settling counts as vibration."""
    t_s = np.asarray(t_s, dtype=float)
    y = np.asarray(y, dtype=float)
    fs = 1.0 / float(np.median(np.diff(t_s)))
    b, a = butter(4, band_hz[0], btype="low", fs=fs)
    smooth = filtfilt(b, a, y)
    b, a = butter(4, band_hz, btype="bandpass", fs=fs)
    vib = filtfilt(b, a, y)
    step = y_final - y_start
    if step == 0:
        step = 1.0
    x = (smooth - y_start) / step  # 0 before, 1 at the set point
    after = t_s >= t_ref_start_s
    out = {"overshoot": float(max(0.0, (x[after] - 1.0).max())) if after.any() else float("nan")}
    i10 = np.nonzero(after & (x >= 0.1))[0]
    i90 = np.nonzero(after & (x >= 0.9))[0]
    out["rise_s"] = float(t_s[i90[0]] - t_s[i10[0]]) if len(i10) and len(i90) else float("nan")
    usable = t_s <= t_s[-1] - EDGE_S
    last_usable = int(np.nonzero(usable)[0][-1])
    raw = (y - y_start) / step
    outside = np.nonzero((t_s >= t_ref_end_s) & usable & (np.abs(raw - 1.0) > SETTLE_BAND))[0]
    if not len(outside):
        settled_at = t_ref_end_s
    elif outside[-1] >= last_usable:
        settled_at = float("nan")  # never settled within the record
    else:
        settled_at = float(t_s[outside[-1] + 1])
    out["settling_s"] = settled_at - t_ref_end_s
    # never settled: the vibration of the record's last window_s
    t0 = settled_at if np.isfinite(settled_at) else max(t_ref_end_s, t_s[last_usable] - window_s)
    window = (t_s >= t0) & (t_s < t0 + window_s) & usable
    out["residual_vibration_p2p"] = float(np.ptp(vib[window])) if window.sum() > 10 else float("nan")
    out["residual_vibration_rms"] = float(_rms(vib[window])) if window.sum() > 10 else float("nan")
    out["vibration_window_s"] = float(window.sum() / fs)
    return out


def model_mismatch(truth: RobotDescription, nominal: RobotDescription) -> dict[str, list[float]]:
    """How far the gateway's nominal model is from the plant, per joint: nominal / true - 1."""
    n = nominal.n
    rel = lambda a, b: (np.asarray(a, dtype=float)[:n] / np.asarray(b, dtype=float)[:n] - 1.0).tolist()  # noqa: E731
    masses = lambda d: [d.model.inertias[i].mass for i in range(1, n + 1)]  # noqa: E731
    out = {"K": rel(nominal.K, truth.K), "B": rel(nominal.B, truth.B), "D": rel(nominal.D, truth.D),
           "link mass": rel(masses(nominal), masses(truth)),
           "friction": rel(nominal.friction.coulomb_nm, truth.friction.coulomb_nm)}
    nz = truth.S[:n, :n] != 0
    if np.any(nz):
        out["S"] = (nominal.S[:n, :n][nz] / truth.S[:n, :n][nz] - 1.0).tolist()
    return out


def mismatch_text(mismatch: dict[str, list[float]]) -> str:
    """'K -5 %, link mass +5 %, friction -20 %' (per joint in brackets where joints differ; exact ones left out)."""
    parts = []
    for k, v in mismatch.items():
        v = np.round(np.asarray(v) * 100, 1)
        if np.all(v == 0):
            continue
        parts.append(f"{k} {v[0]:+g} %" if np.all(v == v[0]) else f"{k} [{', '.join(f'{x:+g}' for x in v)}] %")
    return ", ".join(parts) if parts else "none (nominal = plant)"


ESTIMATORS = ("observer_12", "naive_torque_sensor", "naive_no_torque_sensor")


def torsion_floor_from_k(run: RunData, nominal: RobotDescription, truth: RobotDescription) -> np.ndarray:
    """RMS torsion error, per joint, of an estimate that reads the torsion through the nominal K:
    delta_hat = tau_J / K_nom = delta K / K_nom, so the error is delta (K / K_nom - 1) and its RMS
    |K / K_nom - 1| RMS(delta) (zero where K is matched). A floor for the naive estimate and the fused
    one (whose torque-sensor row is K_nom delta + D delta' + o) whatever their noise: an error of the
    same size, of the other sign and correlated with delta, could lower it, nothing else can."""
    n = nominal.n
    ratio = np.asarray(truth.K, dtype=float)[:n] / np.asarray(nominal.K, dtype=float)[:n]
    return np.abs(ratio - 1.0) * _rms(run.truth["theta"] - run.truth["q"])


def fused_shadow_estimate(run: RunData, nominal: RobotDescription, period_s: float, layout: str | None,
                          friction_compensation: bool = True, link: bool = False,
                          stiffness: bool = False) -> dict[str, np.ndarray]:
    """The fused estimator on a recorded run, beside the loop: the same measurements
    (theta, tau_J, accelerometer, sample flags) and the same torque input the loop's observer (12)
    had (the applied command of the last cycle minus the friction compensation the loop computed
    from its own estimate). The loop itself ran on (12): a comparison from one run, not two.
    ``link``: observer.kind fused_link (the torque-offset state on the link row, rest calibration);
    ``stiffness``: observer.kind fused_k (fused_link with the online K estimate; the result also holds
    K_hat, excitation E / N and re-designs at the end of the run)."""
    from gateway.control.controllers import FrictionCompensation
    from gateway.runtime.update import accelerometer_at_full_scale
    from gateway.estimation.fused import estimator_for_layout
    from gateway.estimation.observer import initial_state_from_rest
    from gateway.runtime.assembler import SampleFlag

    n = nominal.n
    if stiffness:
        from gateway.estimation.stiffness import stiffness_estimator_for_layout
        est = stiffness_estimator_for_layout(nominal, period_s, layout)
    else:
        est = estimator_for_layout(nominal, period_s, layout, offset_state=link, rest_calibration=link)
    friction = FrictionCompensation(nominal.friction, nominal.K)
    spec = nominal.accelerometer
    out = np.empty((len(run.cycle), 4 * n))
    tau_f_prev = np.zeros(n)
    for i in range(len(run.cycle)):
        theta, tau_j, acc = run.meas["theta"][i], run.meas["tau_j"][i], run.meas["acc"][i]
        if i == 0:
            est.reset(initial_state_from_rest(theta, nominal.K, nominal.model))
        usable = not (int(run.meas["flags"][i]) & SampleFlag.ACCEL_SATURATED or
                      accelerometer_at_full_scale(acc, spec.range_mps2, spec.lsb_mps2))
        # /command of cycle k records the torque applied in k-1 (the robot's report in k's SYNC): the
        # input of step k, less the friction compensation that command carried
        u = run.meas["tau_applied"][i] - tau_f_prev
        out[i] = est.update(theta, u, tau_j, acc=acc, acc_usable=usable).xi
        tau_f_prev = friction(run.est["dtheta"][i].tolist(), run.est["theta"][i].tolist(),
                              run.est["q"][i].tolist()) if friction_compensation else np.zeros(n)
    res = {"theta": out[:, :n], "q": out[:, n:2 * n], "dtheta": out[:, 2 * n:3 * n], "dq": out[:, 3 * n:]}
    if stiffness:
        res.update(K_hat=est.K_hat.copy(), excitation=est.stiffness.excitation.copy(),
                   redesigns=np.array([est.redesigns]))
    return res


def metrics(run: RunData, move: MoveSpec, nominal: RobotDescription, truth: RobotDescription, step: bool,
            period_s: float = 1e-3, fused: dict[str, np.ndarray] | None = None,
            fused_link: dict[str, np.ndarray] | None = None, fused_k: dict[str, np.ndarray] | None = None) -> dict:
    """Everything the report states about one run, from cycle 0 on, for every observed joint.

    ``move``: the configured move (its largest joint is the one whose response is measured);
    ``step``: a set point (the reference faster than the closed loop) rather than a tracked move."""
    j = move.joint - 1
    naive_ts = naive_with_torque_sensor(run.meas["theta"], run.meas["tau_j"], nominal.K, period_s)
    naive_nt = naive_without_torque_sensor(run.meas["theta"], nominal.model, nominal.K, period_s)
    out: dict = {"estimation": {"observer_12": estimation_errors(run.est, run.truth),
                                "naive_torque_sensor": estimation_errors(naive_ts, run.truth),
                                "naive_no_torque_sensor": estimation_errors(naive_nt, run.truth)}}
    if fused is not None:  # fused_shadow_estimate: the fused estimator on the same recorded run
        out["estimation"]["fused"] = estimation_errors(fused, run.truth)
    if fused_link is not None:  # the same with observer.kind fused_link
        out["estimation"]["fused_link"] = estimation_errors(fused_link, run.truth)
    if fused_k is not None:  # the same with observer.kind fused_k: K_hat at the end against the plant's K
        out["estimation"]["fused_k"] = estimation_errors(fused_k, run.truth)
        out["stiffness"] = {"K_hat": fused_k["K_hat"].tolist(),
                            "K_true": np.asarray(truth.K, float)[:nominal.n].tolist(),
                            "K_nom": np.asarray(nominal.K, float).tolist(),
                            "excitation": fused_k["excitation"].tolist(), "redesigns": int(fused_k["redesigns"][0])}
    out["torsion_floor_k"] = torsion_floor_from_k(run, nominal, truth).tolist()
    first = run.t_s < 0.2
    out["startup_peak_err_dq"] = np.max(np.abs(run.est["dq"] - run.truth["dq"])[first], axis=0).tolist()
    tors = run.truth["theta"] - run.truth["q"]
    out["peak_dq"] = np.max(np.abs(run.truth["dq"]), axis=0).tolist()
    out["peak_torsion"] = np.max(np.abs(tors), axis=0).tolist()
    out["torsion_swing"] = np.ptp(tors, axis=0).tolist()
    out["mismatch"] = model_mismatch(truth, nominal)
    out["peak_tau_m"] = np.max(np.abs(run.tau_m), axis=0).tolist()
    out["torque_limit_nm"] = np.asarray(nominal.torque_limit_nm, dtype=float).tolist()
    out["joint"] = move.joint
    out["step"] = step
    q, qd = run.truth["q"][:, j], run.q_d[:, j]
    out["rms_tracking"] = float(_rms(q - qd))
    out["peak_tracking"] = float(np.max(np.abs(q - qd)))
    if np.any(move.delta(nominal.n)):
        out["response"] = step_metrics(run.t_s, q, float(qd[0]), float(qd[-1]), move.start_s,
                                       move.start_s + move.duration_s)
    return out


def plot_observer(run: RunData, joint: int, title: str, path: Path, nominal: RobotDescription | None = None,
                  period_s: float = 1e-3, fused: dict[str, np.ndarray] | None = None) -> None:
    """theta, q, theta', q' and torsion of one joint: true, observer (12) and (with ``nominal``) the
    practitioner's estimates from the same measurements (elastic_hil.naive)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    j = joint - 1
    naive_ts = naive_nt = None
    if nominal is not None and run.meas:
        naive_ts = naive_with_torque_sensor(run.meas["theta"], run.meas["tau_j"], nominal.K, period_s)
        naive_nt = naive_without_torque_sensor(run.meas["theta"], nominal.model, nominal.K, period_s)
    fig, axes = plt.subplots(5, 1, figsize=(9, 12), sharex=True)
    rows = [("theta", "motor position theta [rad]"), ("q", "link position q [rad]"),
            ("dtheta", "motor velocity theta' [rad/s]"), ("dq", "link velocity q' [rad/s]")]
    for ax, (k, label) in zip(axes, rows):
        ax.plot(run.t_s, run.truth[k][:, j], label="true", lw=1.6)
        ax.plot(run.t_s, run.est[k][:, j], "--", label="observer (12)", lw=1.2)
        if naive_ts is not None and k in ("q", "dq"):
            ax.plot(run.t_s, naive_ts[k][:, j], ":", label="naive, torque sensor", lw=1.2)
        if fused is not None:
            ax.plot(run.t_s, fused[k][:, j], "-", label="fused", lw=0.9, alpha=0.8)
        ax.set_ylabel(label)
        ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.3)
    tt = (run.truth["theta"] - run.truth["q"])[:, j] * 1e3
    te = (run.est["theta"] - run.est["q"])[:, j] * 1e3
    axes[4].plot(run.t_s, tt, label="true", lw=1.6)
    axes[4].plot(run.t_s, te, "--", label="observer (12)", lw=1.2)
    if naive_ts is not None:
        axes[4].plot(run.t_s, (naive_ts["theta"] - naive_ts["q"])[:, j] * 1e3, ":", label="naive: tau_J / K", lw=1.2)
        axes[4].plot(run.t_s, (naive_nt["theta"] - naive_nt["q"])[:, j] * 1e3, "-.",
                     label="naive without torque sensor: g(q) / K", lw=1.0)
    if fused is not None:
        axes[4].plot(run.t_s, (fused["theta"] - fused["q"])[:, j] * 1e3, "-", label="fused", lw=0.9,
                     alpha=0.8)
    axes[4].set_ylabel("torsion theta - q [mrad]")
    axes[4].set_xlabel("time [s]")
    axes[4].legend(loc="best", fontsize=8)
    axes[4].grid(alpha=0.3)
    fig.suptitle(textwrap.fill(title, 90) + f"\njoint {joint}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_comparison(runs: dict[str, RunData], joint: int, title: str, path: Path) -> None:
    """Link position, tracking error, its 5-30 Hz band (the vibration step_metrics measures) and the
    motor torque of one joint, for each named run."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    j = joint - 1
    fig, axes = plt.subplots(4, 1, figsize=(9, 11), sharex=True)
    first = next(iter(runs.values()))
    axes[0].plot(first.t_s, np.rad2deg(first.q_d[:, j]), "k:", label="desired q_d", lw=1.2)
    for name, r in runs.items():
        fs = 1.0 / float(np.median(np.diff(r.t_s)))
        b, a = butter(4, VIBRATION_BAND_HZ, btype="bandpass", fs=fs)
        axes[0].plot(r.t_s, np.rad2deg(r.truth["q"][:, j]), label=f"{name}: link q", lw=1.2)
        axes[1].plot(r.t_s, 1e3 * (r.truth["q"][:, j] - r.q_d[:, j]), label=name, lw=1.2)
        axes[2].plot(r.t_s, 1e3 * filtfilt(b, a, r.truth["q"][:, j]), label=name, lw=1.0)
        axes[3].plot(r.t_s, r.tau_m[:, j], label=name, lw=1.0)
    axes[0].set_ylabel("link position [deg]")
    axes[1].set_ylabel("tracking error q - q_d [mrad]")
    axes[2].set_ylabel(f"link q, {VIBRATION_BAND_HZ[0]:g}-{VIBRATION_BAND_HZ[1]:g} Hz band [mrad]")
    axes[2].text(0.01, 0.03, "zero-phase band-pass: a step's own content shows while it moves; the residual "
                 "vibration is measured from the settling time on", transform=axes[2].transAxes, fontsize=7)
    axes[3].set_ylabel("motor torque command [N m]")
    axes[3].set_xlabel("time [s]")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    fig.suptitle(textwrap.fill(title, 90) + f"\njoint {joint}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
