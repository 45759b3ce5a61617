"""``elastic-hil run`` and ``elastic-hil demo``: scenarios end to end, MCAP, report, figures."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

import yaml

from elastic_hil.report import load_run, metrics, plot_comparison, plot_observer
from elastic_hil.scenario import STANDARD_SET, Scenario, load_scenario


def _progress(label: str):
    def show(k: int, total: int) -> None:
        if k % max(total // 40, 1) == 0 or k == total:
            bar = "#" * (30 * k // total)
            print(f"\r{label:<26} [{bar:<30}] {k}/{total} cycles", end="" if k < total else "\n", flush=True,
                  file=sys.stderr)
    return show


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _absolute(mapping: dict[str, Any], base: Path) -> dict[str, Any]:
    m = dict(mapping)
    m["robot"] = str((base / str(m["robot"])).resolve())
    return m


def run_scenario(sc: Scenario, out: Path, interface: str | None = None, channel: str | None = None,
                 stop=None, realtime: bool = False) -> dict[str, Any]:
    """Run one scenario into ``out``: run.mcap, metrics.json, report.md, PNG figure. Returns the metrics."""
    out.mkdir(parents=True, exist_ok=True)
    mcap = out / "run.mcap"
    gc = sc.gateway_config()
    cycles = int(round(sc.run_s * gc.bus.cycle_hz))
    if realtime:  # two processes against the wall clock (elastic_hil.realtime)
        from elastic_hil.realtime import run_realtime_processes
        stats = run_realtime_processes(sc, out, cycles, interface, channel)
    elif interface is not None:
        stats = _run_two_processes(sc.with_bus(interface=interface, channel=channel), out, cycles)
    else:
        from elastic_hil.app import run_in_process
        r = run_in_process(sc.robot_config(), gc, cycles, mcap, lockstep=sc.lockstep, progress=_progress(sc.name),
                           should_stop=stop)
        stats = {"robot": r.robot.stats.__dict__, "gateway": r.gateway.stats.summary(), "state": r.gateway.state.value,
                 "fault": r.gateway.fault_reason, "frame_errors": r.gateway.assembler.errors.__dict__}
    run = load_run(mcap, gc.bus.cycle_hz)
    m = metrics(run, gc.move.joint, gc.move.amplitude_rad, gc.move.start_s + gc.move.duration_s)
    result = {"scenario": sc.name, "title": sc.title, "controller": gc.controller, "metrics": m, "run": stats}
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    fig = out / f"{sc.name}.png"
    if sc.kind == "observer":
        plot_observer(run, gc.move.joint, sc.title, fig)
    else:
        plot_comparison({gc.controller: run}, gc.move.joint, sc.title, fig)
    (out / "report.md").write_text(_report([result], {sc.name: fig.name}, f"Run: {sc.title}"))
    return result


def _run_two_processes(sc: Scenario, out: Path, cycles: int) -> dict[str, Any]:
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
                           str(out / "run.mcap"), "--cycles", str(cycles), "--idle-timeout", "60"],
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rb = subprocess.run([py, "-m", "virtual_robot", "--config", str(out / "robot.yaml"), "--lockstep", "--cycles",
                         str(cycles)], capture_output=True, text=True, timeout=3600)
    gw_out, _ = gw.communicate(timeout=600)
    (out / "processes.log").write_text(rb.stdout + rb.stderr + gw_out)
    if rb.returncode != 0 or gw.returncode != 0:
        raise RuntimeError(f"two-process run failed (robot {rb.returncode}, gateway {gw.returncode}); see "
                           f"{out / 'processes.log'}")
    return {"robot_log": rb.stdout.strip().splitlines()[-1:], "gateway_log": gw_out.strip().splitlines()[-1:]}


FIGURES_OF_MERIT = [("rms_err_dq", "RMS err q' [rad/s]", 1.0), ("peak_err_dq", "peak err q' [rad/s]", 1.0),
                    ("rms_err_torsion", "RMS err torsion [mrad]", 1e3), ("peak_err_torsion", "peak err torsion [mrad]", 1e3),
                    ("rms_tracking", "RMS tracking [mrad]", 1e3), ("overshoot", "overshoot [%]", 100.0),
                    ("residual_p2p", "residual vib. p2p [mrad]", 1e3), ("settling_s", "settling [s]", 1.0)]


def _report(results: list[dict[str, Any]], figures: dict[str, str], title: str, extra: str = "") -> str:
    lines = [f"# {title}", "", "| scenario | controller | " + " | ".join(h for _, h, _ in FIGURES_OF_MERIT) + " |",
             "|---|---|" + "---|" * len(FIGURES_OF_MERIT)]
    for r in results:
        m = r["metrics"]
        lines.append(f"| {r['scenario']} | {r['controller']} | " +
                     " | ".join(f"{m[k] * s:.3g}" for k, _, s in FIGURES_OF_MERIT) + " |")
    lines += ["", "Residual vibration: peak-to-peak link position of the moving joint in the 1 s after the trajectory "
              "ends. Settling: time after the trajectory's end until the link stays within 2 % of the amplitude. "
              "Estimation errors: observer (12) against the virtual robot's ground truth, from 0.1 s on.", ""]
    if extra:
        lines += [extra, ""]
    for name, fig in figures.items():
        lines += [f"## {name}", "", f"![{name}]({fig})", ""]
    return "\n".join(lines)


def run_demo(out: Path) -> list[dict[str, Any]]:
    """The standard set: observer figures, full-state vs PD, state feedback vs PD; one report."""
    out.mkdir(parents=True, exist_ok=True)
    results, runs = [], {}
    for name in STANDARD_SET:
        sc = load_scenario(name)
        results.append(run_scenario(sc, out / name))
        runs[name] = load_run(out / name / "run.mcap")
    figs = {}
    for name in ("observer_short", "observer_long"):
        sc = load_scenario(name)
        plot_observer(runs[name], 1, sc.title, out / f"{name}.png")
        figs[name] = f"{name}.png"
    plot_comparison({"motor PD": runs["control_long_pd"], "full-state (13)": runs["control_long_fullstate"]}, 1,
                    "30 deg move: motor PD vs full-state control at 30 rad/s", out / "control_long.png")
    figs["control_long"] = "control_long.png"
    plot_comparison({"PD (Tomei)": runs["lwr_axis2_pd"], "state feedback (6)": runs["lwr_axis2_statefeedback"]}, 1,
                    "LWR axis 2: PD vs Albu-Schaeffer state feedback at 20 rad/s", out / "lwr_axis2.png")
    figs["lwr_axis2"] = "lwr_axis2.png"
    by = {r["scenario"]: r["metrics"] for r in results}
    ol = by["observer_long"]
    ratio = by["control_long_pd"]["residual_p2p"] / max(by["control_long_fullstate"]["residual_p2p"], 1e-12)
    facts = [
        "## Facts",
        "",
        f"- Observer, 30 deg move: RMS link-velocity error {ol['rms_err_dq']:.2e} rad/s = "
        f"{100 * ol['rms_err_dq'] / ol['peak_dq']:.2f} % of the peak link velocity {ol['peak_dq']:.2f} rad/s (goal <= 2 %); "
        f"RMS torsion error {ol['rms_err_torsion']:.2e} rad = {100 * ol['rms_err_torsion'] / ol['peak_torsion']:.2f} % of the "
        f"peak torsion {ol['peak_torsion']:.2e} rad (goal <= 5 %).",
        f"- Full-state vs motor PD at equal bandwidth: residual vibration {ratio:.1f}x smaller (goal >= 5x); overshoot "
        f"{100 * by['control_long_fullstate']['overshoot']:.2f} % vs {100 * by['control_long_pd']['overshoot']:.2f} %.",
        f"- LWR axis 2, state feedback vs PD at 20 rad/s: overshoot {100 * by['lwr_axis2_statefeedback']['overshoot']:.1f} % "
        f"vs {100 * by['lwr_axis2_pd']['overshoot']:.1f} %, settling {by['lwr_axis2_statefeedback']['settling_s']:.3f} s vs "
        f"{by['lwr_axis2_pd']['settling_s']:.3f} s, residual vibration {1e3 * by['lwr_axis2_statefeedback']['residual_p2p']:.3f} "
        f"vs {1e3 * by['lwr_axis2_pd']['residual_p2p']:.3f} mrad.",
    ]
    (out / "report.md").write_text(_report(results, figs, "elastic-hil demo: the seeds' experiments on the HIL",
                                           "\n".join(facts)))
    (out / "summary.json").write_text(json.dumps(results, indent=2))
    print("\n".join(facts))
    return results
