"""``elastic-hil run`` and ``elastic-hil demo``: scenarios end to end, MCAP, report, figures."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from elastic_hil.naive import NAIVE_FILTER
from elastic_hil.report import (
    ESTIMATORS, VIBRATION_BAND_HZ, fused_shadow_estimate, load_run, metrics, mismatch_text, plot_comparison,
    plot_observer,
)
from elastic_hil.scenario import CONTROL_GRID, FUSED_SET, STANDARD_SET, Scenario, load_scenario


def _progress(label: str):
    """A tqdm bar on stderr, updated by the run's cycle callback (off on a non-terminal: CI logs)."""
    from tqdm import tqdm

    bars: list[Any] = []

    def show(k: int, total: int) -> None:
        if not bars:
            bars.append(tqdm(total=total, desc=f"{label:<26}", unit="cycle", file=sys.stderr, mininterval=0.5,
                             disable=None, leave=True))
        bar = bars[0]
        bar.update(k - bar.n)
        if k >= total:
            bar.close()
    return show


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _absolute(mapping: dict[str, Any], base: Path) -> dict[str, Any]:
    m = dict(mapping)
    m["robot"] = str((base / str(m["robot"])).resolve())
    return m


def _feedforward(gc) -> str:
    if gc.controller.kind == "albu_schaeffer":
        return "gravity g(q_d) (regulator (6))"
    return gc.controller.feedforward or ("rigid" if gc.controller.kind == "motor_pd" else "elastic")


def run_scenario(sc: Scenario, out: Path, interface: str | None = None, channel: str | None = None,
                 stop=None, foxglove=None, can_log: Path | None = None, realtime: bool = False,
                 figures: bool = True) -> dict[str, Any]:
    """Run one scenario into ``out``: run.mcap, metrics.json, report.md, PNG figures. Returns the result.
    ``foxglove`` (gateway.sinks.foxglove_bridge.FoxgloveSettings) with ``live`` serves the run to Foxglove too;
    ``can_log`` writes the bus as a candump/ASC/BLF file as well; ``realtime``: two real-time processes;
    ``figures=False``: no PNGs (matplotlib's import and drawing are most of a short run's time)."""
    out.mkdir(parents=True, exist_ok=True)
    mcap = out / "run.mcap"
    gc = sc.gateway_config()
    rc = sc.robot_config()
    cycles = int(round(sc.run_s * gc.bus.cycle_hz))
    if realtime:  # two processes against the wall clock (elastic_hil.realtime_run)
        from elastic_hil.realtime_run import run_realtime_processes
        stats = run_realtime_processes(sc, out, cycles, interface, channel, _gateway_args(foxglove, can_log))
    elif interface is not None:
        stats = _run_two_processes(sc.with_bus(interface=interface, channel=channel), out, cycles, foxglove, can_log)
    else:
        from elastic_hil.app import run_in_process
        r = run_in_process(rc, gc, cycles, mcap, lockstep=sc.lockstep, progress=_progress(sc.name),
                           should_stop=stop, foxglove=foxglove, can_log=can_log)
        stats = {"robot": r.robot.stats.__dict__, "gateway": r.gateway.stats.summary(), "state": r.gateway.state.value,
                 "fault": r.gateway.fault_reason, "frame_errors": r.gateway.assembler.errors.__dict__}
    run = load_run(mcap, gc.bus.cycle_hz)
    period = 1.0 / gc.bus.cycle_hz
    fused = fused_shadow_estimate(run, gc.nominal, period, gc.bus.layout, gc.controller.friction_compensation)
    fused_link = fused_shadow_estimate(run, gc.nominal, period, gc.bus.layout, gc.controller.friction_compensation, link=True)
    fused_k = fused_shadow_estimate(run, gc.nominal, period, gc.bus.layout, gc.controller.friction_compensation, stiffness=True)
    m = metrics(run, gc.move, gc.nominal, rc.description, sc.is_step(), period, fused, fused_link, fused_k)
    result = {"scenario": sc.name, "title": sc.title, "kind": sc.kind, "controller": gc.controller.kind,
              "feedforward": _feedforward(gc), "step": sc.is_step(), "metrics": m, "run": stats}
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    figs: dict[str, str] = {}
    if figures:
        figs[f"{sc.name}: observer (12) and naive estimates"] = (f"{sc.name}.png" if sc.kind == "observer"
                                                                 else f"{sc.name}_observer.png")
        plot_observer(run, gc.move.joint, sc.title, out / figs[next(iter(figs))], gc.nominal, period, fused)
        if sc.kind == "control":
            plot_comparison({gc.controller.kind: run}, gc.move.joint, sc.title, out / f"{sc.name}.png")
            figs[f"{sc.name}: response"] = f"{sc.name}.png"
    (out / "report.md").write_text(_report([result], figs, f"Run: {sc.title}",
                                           "\n".join(fused_section({sc.name: result}, (sc.name,)))))
    return result


def _gateway_args(foxglove=None, can_log: Path | None = None) -> list[str]:
    """The gateway process's flags for a live Foxglove server and a CAN log."""
    return ((["--foxglove", "--foxglove-host", foxglove.host, "--foxglove-port", str(foxglove.port)]
             if foxglove is not None and foxglove.live else [])
            + (["--can-log", str(can_log)] if can_log is not None else []))


def _run_two_processes(sc: Scenario, out: Path, cycles: int, foxglove=None,
                       can_log: Path | None = None) -> dict[str, Any]:
    """Robot and gateway as two processes on a real bus (lock-step); truth over Zenoh on loopback."""
    port = _free_port()
    robot = _absolute(sc.robot_mapping, sc.robot_base)
    gateway = _absolute(sc.gateway_mapping, sc.gateway_base)
    robot["zenoh"] = {"enabled": True, "prefix": "elastic-hil", "listen": [f"tcp/127.0.0.1:{port}"], "connect": []}
    gateway["zenoh"] = {"enabled": True, "prefix": "elastic-hil", "listen": [], "connect": [f"tcp/127.0.0.1:{port}"]}
    lockstep_timeout = float((robot.get("node") or {}).get("lockstep_timeout_s", 1.0))
    gateway.setdefault("safety", {})["sample_timeout_s"] = lockstep_timeout / 2  # as the in-process run does
    (out / "robot.yaml").write_text(yaml.safe_dump(robot))
    (out / "gateway.yaml").write_text(yaml.safe_dump(gateway))
    py = sys.executable
    gw = subprocess.Popen([py, "-m", "gateway", "--config", str(out / "gateway.yaml"), "--lockstep", "--log",
                           str(out / "run.mcap"), "--cycles", str(cycles), "--idle-timeout", "60"]
                          + _gateway_args(foxglove, can_log),
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rb = subprocess.run([py, "-m", "virtual_robot", "--config", str(out / "robot.yaml"), "--lockstep", "--cycles",
                         str(cycles)], capture_output=True, text=True, timeout=3600)
    gw_out, _ = gw.communicate(timeout=600)
    (out / "processes.log").write_text(rb.stdout + rb.stderr + gw_out)
    if rb.returncode != 0 or gw.returncode != 0:
        raise RuntimeError(f"two-process run failed (robot {rb.returncode}, gateway {gw.returncode}); see "
                           f"{out / 'processes.log'}")
    return {"robot_log": rb.stdout.strip().splitlines()[-1:], "gateway_log": gw_out.strip().splitlines()[-1:]}


def _f(x: float, scale: float = 1.0, fmt: str = ".3g") -> str:
    return "n/a" if x is None or not np.isfinite(x) else format(x * scale, fmt)


def _scenario_table(results: list[dict[str, Any]]) -> list[str]:
    lines = ["| scenario | what it runs | controller | feedforward | plant vs the gateway's nominal model |",
             "|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r['scenario']} | {r['title']} | {r['controller']} | {r['feedforward']} | "
                     f"{mismatch_text(r['metrics']['mismatch'])} |")
    return lines


def _estimation_table(results: list[dict[str, Any]]) -> list[str]:
    lines = ["| scenario | joint | peak q' [rad/s] | RMS err q' [rad/s]: (12) / naive TS / naive no TS | "
             "peak err q' in 0-0.2 s, (12) [rad/s] | peak torsion [mrad] | RMS err torsion [mrad]: (12) / naive TS / "
             "naive no TS | RMS err q [mrad]: (12) / naive TS |", "|---|---|---|---|---|---|---|---|"]
    for r in results:
        m = r["metrics"]
        e = m["estimation"]
        for j in range(len(m["peak_dq"])):
            dq = " / ".join(_f(e[k]["rms_err_dq"][j]) for k in ESTIMATORS)
            tors = " / ".join(_f(e[k]["rms_err_torsion"][j], 1e3) for k in ESTIMATORS)
            q = " / ".join(_f(e[k]["rms_err_q"][j], 1e3) for k in ESTIMATORS[:2])
            lines.append(f"| {r['scenario']} | {j + 1} | {_f(m['peak_dq'][j])} | {dq} | "
                         f"{_f(m['startup_peak_err_dq'][j])} | {_f(m['peak_torsion'][j], 1e3)} | {tors} | {q} |")
    return lines


def _response_table(results: list[dict[str, Any]], step: bool) -> list[str]:
    rows = [r for r in results if r["kind"] == "control" and r["step"] == step and "response" in r["metrics"]]
    if not rows:
        return []
    head = "| scenario | controller | feedforward | RMS tracking [mrad] | peak tracking [mrad] | overshoot [%] | " + \
        ("rise 10-90 % [s] | " if step else "") + "settling [s] | residual vibration p2p / RMS [mrad] |"
    lines = [head, "|---|---|---|---|---|---|" + ("---|" if step else "") + "---|---|"]
    for r in rows:
        m, resp = r["metrics"], r["metrics"]["response"]
        lines.append(f"| {r['scenario']} | {r['controller']} | {r['feedforward']} | {_f(m['rms_tracking'], 1e3)} | "
                     f"{_f(m['peak_tracking'], 1e3)} | {_f(resp['overshoot'], 100)} | "
                     + (f"{_f(resp['rise_s'])} | " if step else "")
                     + f"{_f(resp['settling_s'])} | {_f(resp['residual_vibration_p2p'], 1e3)} / "
                     f"{_f(resp['residual_vibration_rms'], 1e3)} |")
    return lines


DEFINITIONS = (
    f"Definitions. Estimation errors: against the virtual robot's ground truth, over every cycle from cycle 0 "
    f"(the start-up included), for every observed joint. Estimators: observer (12) (De Luca et al.: encoder and "
    f"accelerometer, no torque sensor); naive TS: q = theta - tau_J / K from the joint torque sensor; naive no TS: "
    f"q = theta - K^-1 g(q), the static deflection, from the encoder alone; both naive ones take velocities by "
    f"{NAIVE_FILTER} (elastic_hil/naive.py), from the same recorded measurements and the same nominal K. "
    f"Responses (joint that moves most): the link position low-passed below {VIBRATION_BAND_HZ[0]:g} Hz is the "
    f"response (overshoot past the set point in % of the step; rise 10-90 %); settling: after the reference ends, "
    f"until the link position stays within 2 % of the step; residual vibration: peak-to-peak of the link position "
    f"band-passed {VIBRATION_BAND_HZ[0]:g}-{VIBRATION_BAND_HZ[1]:g} Hz (zero-phase 4th-order Butterworth, flat to 1 % "
    f"over 7-21 Hz; the elastic "
    f"modes are at 9-11 Hz, the closed loops ring near 5 Hz) in the 1 s from the settling time on: vibration, not "
    f"the step.")


def _report(results: list[dict[str, Any]], figures: dict[str, str], title: str, extra: str = "") -> str:
    lines = [f"# {title}", "", "## Scenarios", ""] + _scenario_table(results)
    lines += ["", "## State estimation, per joint", ""] + _estimation_table(results)
    moves, steps = _response_table(results, False), _response_table(results, True)
    if moves:
        lines += ["", "## Control: tracked moves", ""] + moves
    if steps:
        lines += ["", "## Control: set-point steps", ""] + steps
    lines += ["", DEFINITIONS, ""]
    if extra:
        lines += [extra, ""]
    for name, fig in figures.items():
        lines += [f"## {name}", "", f"![{name}]({fig})", ""]
    return "\n".join(lines)


def _pct(a: float, b: float) -> str:
    return f"{100 * a / b:.2f} %" if b else "n/a"


def _facts(by: dict[str, dict[str, Any]]) -> list[str]:
    """Each figure with what it shows; every number from this run's metrics."""
    m = {k: v["metrics"] for k, v in by.items()}
    fs = m["control_long_fullstate"]
    j = fs["joint"] - 1
    e12, ets, ent = (fs["estimation"][k] for k in ESTIMATORS)
    vib = {key: m[name]["response"]["residual_vibration_p2p"] for key, name in CONTROL_GRID.items()}
    vib_rms = {key: m[name]["response"]["residual_vibration_rms"] for key, name in CONTROL_GRID.items()}

    def vib_text(key) -> str:
        return f"{1e3 * vib[key]:.3f} / {1e3 * vib_rms[key]:.3f}"

    def smaller(a, b) -> str:
        """Which of two runs vibrates less, by p2p and by RMS."""
        name = lambda k: f"{k[0]} + {k[1]} ff"  # noqa: E731
        out = []
        for label, d in (("p2p", vib), ("RMS", vib_rms)):
            lo, hi = (a, b) if d[a] < d[b] else (b, a)
            out.append(f"{label}: {name(lo)} {d[hi] / d[lo]:.1f}x smaller" if d[lo] else f"{label}: n/a")
        return ", ".join(out)

    rms = {key: m[name]["rms_tracking"] for key, name in CONTROL_GRID.items()}
    peak_tau = {key: m[name]["peak_tau_m"][j] for key, name in CONTROL_GRID.items()}
    lim = fs["torque_limit_nm"][j]
    ratio = lambda a, b: f"{a / b:.1f}x" if b else "n/a"  # noqa: E731
    pd, sf = m["lwr_axis2_pd"]["response"], m["lwr_axis2_statefeedback"]["response"]
    mismatch = "; ".join(f"{k}: {mismatch_text(v['mismatch'])}" for k, v in m.items())
    lines = [
        "## Facts (what each figure shows)", "",
        f"- Model mismatch, the gateway's nominal model against the plant: {mismatch}.",
        f"- Observer (12), 30 deg move (control_long_fullstate), joint {j + 1}, from cycle 0: RMS link-velocity error "
        f"{e12['rms_err_dq'][j]:.2e} rad/s = {_pct(e12['rms_err_dq'][j], fs['peak_dq'][j])} of the peak link velocity "
        f"{fs['peak_dq'][j]:.2f} rad/s (goal <= 2 %); RMS torsion error {1e3 * e12['rms_err_torsion'][j]:.3f} mrad = "
        f"{_pct(e12['rms_err_torsion'][j], fs['peak_torsion'][j])} of the peak torsion "
        f"{1e3 * fs['peak_torsion'][j]:.3f} mrad (goal <= 5 %). The start-up: peak q' error in the first 0.2 s "
        f"{', '.join(f'{x:.3f}' for x in fs['startup_peak_err_dq'])} rad/s on joints 1-{len(fs['peak_dq'])} "
        f"(the arm rests then).",
        f"- Torsion with a joint torque sensor: the naive tau_J / K has RMS error "
        f"{1e3 * ets['rms_err_torsion'][j]:.3f} mrad against {1e3 * e12['rms_err_torsion'][j]:.3f} mrad for (12) "
        f"({ratio(e12['rms_err_torsion'][j], ets['rms_err_torsion'][j])} in favour of "
        f"{'the sensor' if ets['rms_err_torsion'][j] < e12['rms_err_torsion'][j] else '(12)'}): a torque sensor measures "
        f"the torsion directly, only K's error scales it.",
        f"- Without a torque sensor (the KR15/2 has none) the naive static deflection g(q) / K misses the dynamic "
        f"torsion: RMS error {1e3 * ent['rms_err_torsion'][j]:.3f} mrad, "
        f"{ratio(ent['rms_err_torsion'][j], e12['rms_err_torsion'][j])} that of (12). Link velocity: (12) "
        f"{e12['rms_err_dq'][j]:.2e}, naive TS {ets['rms_err_dq'][j]:.2e}, naive no TS {ent['rms_err_dq'][j]:.2e} rad/s RMS "
        f"({NAIVE_FILTER}; its lag and the encoder's steps on the wire are what it costs).",
        f"- Feedback at equal feedforward (30 deg move, 30 rad/s; residual vibration p2p / RMS in the 1 s after the "
        f"move): with the elastic INVDYN feedforward, motor PD {vib_text(('motor PD', 'elastic'))} vs full-state (13) "
        f"{vib_text(('full-state (13)', 'elastic'))} mrad ({smaller(('motor PD', 'elastic'), ('full-state (13)', 'elastic'))}); "
        f"with the rigid one, {vib_text(('motor PD', 'rigid'))} vs {vib_text(('full-state (13)', 'rigid'))} mrad "
        f"({smaller(('motor PD', 'rigid'), ('full-state (13)', 'rigid'))}).",
        f"- Feedforward at equal feedback: rigid vs elastic INVDYN, under motor PD {vib_text(('motor PD', 'rigid'))} vs "
        f"{vib_text(('motor PD', 'elastic'))} mrad ({smaller(('motor PD', 'rigid'), ('motor PD', 'elastic'))}); under "
        f"(13) {vib_text(('full-state (13)', 'rigid'))} vs {vib_text(('full-state (13)', 'elastic'))} mrad "
        f"({smaller(('full-state (13)', 'rigid'), ('full-state (13)', 'elastic'))}). RMS tracking error: "
        f"{', '.join(f'{a} + {b} ff {1e3 * v:.2f} mrad' for (a, b), v in rms.items())}. Peak motor torque of joint "
        f"{j + 1} against its {lim:.0f} N m limit: "
        f"{', '.join(f'{a} + {b} ff {v:.0f} N m' + (' (at the limit)' if v >= 0.999 * lim else '') for (a, b), v in peak_tau.items())}.",
        f"- The industrial baseline against the full method (motor PD + rigid ff vs (13) + elastic ff): "
        f"{smaller(('motor PD', 'rigid'), ('full-state (13)', 'elastic'))}; the two rows above say how much of it is "
        f"feedforward and how much feedback.",
        f"- LWR axis 2, a 5 deg set-point step at 20 rad/s, state feedback (6) vs PD (Tomei): overshoot "
        f"{_f(sf['overshoot'], 100)} vs {_f(pd['overshoot'], 100)} %, rise {_f(sf['rise_s'])} vs {_f(pd['rise_s'])} s, "
        f"settling {_f(sf['settling_s'])} vs {_f(pd['settling_s'])} s, residual vibration "
        f"{_f(sf['residual_vibration_p2p'], 1e3)} vs {_f(pd['residual_vibration_p2p'], 1e3)} mrad p2p (the step is "
        f"87.3 mrad).",
    ]
    return lines


def fused_section(by: dict[str, dict[str, Any]], names: tuple[str, ...] = FUSED_SET) -> list[str]:
    """Fused vs (12) and the naive estimate (torque sensor), per observed joint, from the
    same recorded runs (the fused estimator shadows the loop, which runs on (12)); the goals:
    fused <= 0.5x the better of the two on RMS q' error, <= 0.7x on RMS torsion error."""
    lines = ["## Fused estimator: encoder + torque sensor + accelerometer", "",
             "The loop ran on observer (12); the fused estimator (observer.kind: fused, gateway/estimation/fused.py) "
             "was replayed on the same recorded measurements and torque inputs, so all three estimates come from "
             "one run. Ratio: fused / the better of (12) and naive TS; goals <= 0.5 (q') and <= 0.7 (torsion). "
             "K floor: the RMS torsion error |K / K_nom - 1| RMS(delta) of any estimate that reads the torsion "
             "as tau_J / K_nom, over the same better one: where it exceeds 0.7 the torsion goal is out of reach "
             "for an estimator with the nominal K (fused_k estimates K online).", "",
             "fused_link: the same with the torque sensor's offset estimated on the link row of (1) and a rest "
             "calibration at start-up (it needs the link model right: a link-mass error is read as offset). "
             "fused_k: fused_link with the online stiffness estimate (gateway/estimation/stiffness.py) as its spring model.", "",
             "| scenario | K mismatch | joint | estimator | RMS err q' [rad/s]: fused / (12) / naive TS | ratio | "
             "RMS err torsion [mrad]: fused / (12) / naive TS | ratio | K floor | goals met |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name in names:
        if name not in by:
            continue
        m = by[name]["metrics"]
        e = m["estimation"]
        if "fused" not in e:
            continue
        k_text = mismatch_text({"K": m["mismatch"]["K"]})
        for j in range(len(m["peak_dq"])):
            for kind in ("fused", "fused_link", "fused_k"):
                if kind not in e:
                    continue
                row = {}
                for key in ("rms_err_dq", "rms_err_torsion"):
                    f, d, nv = (e[x][key][j] for x in (kind, "observer_12", "naive_torque_sensor"))
                    row[key] = (f, d, nv, f / min(d, nv) if min(d, nv) > 0 else float("nan"))
                dq, tors = row["rms_err_dq"], row["rms_err_torsion"]
                ok = dq[3] <= 0.5 and tors[3] <= 0.7
                floor = m.get("torsion_floor_k", [float("nan")] * (j + 1))[j] / min(tors[1], tors[2])
                lines.append(f"| {name} | {k_text} | {j + 1} | {kind} | {_f(dq[0])} / {_f(dq[1])} / {_f(dq[2])} | "
                             f"{_f(dq[3], 1, '.2f')} | {_f(tors[0], 1e3)} / {_f(tors[1], 1e3)} / {_f(tors[2], 1e3)} | "
                             f"{_f(tors[3], 1, '.2f')} | {_f(floor, 1, '.2f')} | {'yes' if ok else 'no'} |")
    stiff = [(name, by[name]["metrics"]["stiffness"]) for name in names
             if name in by and "stiffness" in by[name]["metrics"]]
    if stiff:  # fused_k's online K (gateway/estimation/stiffness.py) at the end of each run against the plant's
        lines += ["", "fused_k: the online stiffness estimate at the end of the run, K_hat / K of the plant per joint "
                  "(K_nom / K where it was never excited or stayed within the 5 % dead band), the excitation "
                  "E / N (threshold 1000) and the re-designs of the gains:", ""]
        for name, st in stiff:
            ratio = ", ".join(f"{h / t:.4f}" for h, t in zip(st["K_hat"], st["K_true"]))
            nom = ", ".join(f"{k / t:.3f}" for k, t in zip(st["K_nom"], st["K_true"]))
            exc = ", ".join(f"{x:.3g}" for x in st["excitation"])
            lines.append(f"- {name}: K_hat / K [{ratio}] (K_nom / K [{nom}]), E / N [{exc}], "
                         f"{st['redesigns']} re-designs")
    return lines


def run_demo(out: Path) -> list[dict[str, Any]]:
    """The standard set: observer figures, the 2 x 2 control comparison, state feedback vs PD; one report."""
    out.mkdir(parents=True, exist_ok=True)
    scenarios = [load_scenario(name) for name in STANDARD_SET]
    setups = {}
    for sc in scenarios:  # no run twice under two names
        if sc.setup() in setups:
            raise ValueError(f"scenarios {setups[sc.setup()]} and {sc.name} are the same run")
        setups[sc.setup()] = sc.name
    results, runs = [], {}
    for sc in scenarios:
        results.append(run_scenario(sc, out / sc.name))
        runs[sc.name] = load_run(out / sc.name / "run.mcap")
    by = {r["scenario"]: r for r in results}
    figs = {}
    for name, label in (("observer_short", "observer_short"), ("control_long_fullstate", "observer_long")):
        sc = next(s for s in scenarios if s.name == name)
        gc = sc.gateway_config()
        plot_observer(runs[name], gc.move.joint, f"{name}: observer (12) and the naive estimates", out / f"{label}.png",
                      gc.nominal, 1.0 / gc.bus.cycle_hz)
        figs[f"{label}: observer (12) vs the naive estimates ({name})"] = f"{label}.png"
    plot_comparison({f"{fb} + {ff} ff": runs[name] for (fb, ff), name in CONTROL_GRID.items()}, 1,
                    "30 deg move at 30 rad/s: feedback (motor PD, full-state (13)) x feedforward (rigid, elastic)",
                    out / "control_long.png")
    figs["control_long: feedback x feedforward"] = "control_long.png"
    plot_comparison({"PD (Tomei)": runs["lwr_axis2_pd"], "state feedback (6)": runs["lwr_axis2_statefeedback"]}, 1,
                    "LWR axis 2: PD vs Albu-Schaeffer state feedback at 20 rad/s", out / "lwr_axis2.png")
    figs["lwr_axis2: PD vs state feedback (6)"] = "lwr_axis2.png"
    facts = _facts(by) + [""] + fused_section(by, FUSED_SET + ("control_long_fullstate",))
    (out / "report.md").write_text(_report(results, figs, "elastic-hil demo: the seeds' experiments on the HIL",
                                           "\n".join(facts)))
    (out / "summary.json").write_text(json.dumps(results, indent=2))
    print("\n".join(facts))
    return results
