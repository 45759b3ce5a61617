"""Benchmark that prints figures (not a test): `python tests/benchmarks/bench_wire.py [--cycles N]`.

Observer (12)'s q' error on joints 1-3 over three wires, same robot and run (goal: the
classical layout within 1.5x of the FD layout's, same estimator):

- classical, 5e-5 rad (before): the old ROBOT_MOTOR_POS, emulated exactly on the new wire: the robot
  rounds its encoder reading to 5e-5 rad steps, as the old 17-bit signal did (its +-3.28 rad range is
  not reached here), and the new wire carries such steps without loss;
- classical, 1e-6 rad (this wire): the low 17 bits, unwrapped, referenced by ROBOT_MOTOR_ABS;
- FD, 1e-6 rad: ROBOT_FD_SENSORS, the same 3-joint plant on the CAN FD layout.

Everything else is the same: configs/robot.yaml and configs/gateway.yaml (KR15/2, joints 1-3, the
30 deg move of joint 1 under full-state control (13), seed 0, sensor noise and friction on),
lock-step in one process, the engine named below on both sides. What still differs between the
classical and FD rows: the accelerometer's wire LSB (0.0048 vs 0.0012 m/s^2) and the joint torque's
(0.25 vs 0.1 N m, unused by (12)). Errors: RMS against the plant's truth over every cycle (each wire
estimates from cycle 0: the robot's start-up burst of ROBOT_MOTOR_ABS references the classical one),
and from cycle 100 on (past the observer's start-up transient, before the move at 200).
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from elastic_hil.app import run_in_process
from elastic_hil.report import estimation_errors, load_run
from gateway.config import load_gateway_config
from virtual_robot.config import load_robot_config

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
OLD_LSB_RAD = 5e-5


def _coarse_encoder(robot) -> None:
    """Round the robot's encoder readings to the old wire's 5e-5 rad steps (before any frame is made)."""
    sample = robot.sample

    def sample_coarse(k):
        truth, r = sample(k)
        return truth, replace(r, theta=np.round(r.theta / OLD_LSB_RAD) * OLD_LSB_RAD)
    robot.sample = sample_coarse


def run(wire: str, cycles: int, engine: str, out: Path, windows: tuple[int, ...]) -> dict[str, object]:
    rc, gc = load_robot_config(CONFIGS / "robot.yaml"), load_gateway_config(CONFIGS / "gateway.yaml")
    rc = replace(rc, node=replace(rc.node, engine=engine))
    gc = replace(gc, engine=engine)
    if wire == "fd":
        rc = replace(rc, bus=replace(rc.bus, fd=True, layout="fd"))
        gc = replace(gc, bus=replace(gc.bus, fd=True, layout="fd"))

    def hook(k, robot, gateway, stop) -> None:
        if k == 0 and wire == "classical-5e-5":
            _coarse_encoder(robot)
    path = out / f"{wire}.mcap"
    r = run_in_process(rc, gc, cycles, path, lockstep=True, channel=f"bench-wire-{wire}", robot_hook=hook)
    data = load_run(path)
    out_: dict[str, object] = {"first": int(data.cycle[0]), "engine": r.gateway.cfg.engine,
                               "flagged": int(np.count_nonzero(data.meas["flags"])),
                               }
    for w in windows:
        keep = data.cycle >= w
        errs = estimation_errors({k: v[keep] for k, v in data.est.items()}, {k: v[keep] for k, v in data.truth.items()})
        out_[w] = (np.array(errs["rms_err_dq"]), np.array(errs["rms_err_torsion"]))
    return out_


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cycles", type=int, default=1500)
    ap.add_argument("--engine", default="native", choices=("native", "python"))
    ap.add_argument("--settled-from", type=int, default=100,
                    help="second window: from this cycle on (past the start-up transient, before the move at 200)")
    a = ap.parse_args()
    windows = (0, a.settled_from)
    with tempfile.TemporaryDirectory() as tmp:
        res = {w: run(w, a.cycles, a.engine, Path(tmp), windows) for w in ("classical-5e-5", "classical", "fd")}
    labels = {"classical-5e-5": "classical 5e-5 rad (before)", "classical": "classical 1e-6 rad (now)",
              "fd": "FD 1e-6 rad"}
    print(f"observer (12) RMS q' error, KR15/2 joints 1-3, 30 deg move of joint 1, {a.cycles} cycles lock-step, "
          f"engine {res['fd']['engine']} (both sides)")
    for win in windows:
        fd = res["fd"][win][0]  # type: ignore[index]
        print(f" cycles {win}..{a.cycles - 1}:")
        print(f"  {'wire':<28} {'q1 rad/s':>10} {'q2 rad/s':>10} {'q3 rad/s':>10} {'/ FD (j1, j2, j3)':>20} "
              f"{'torsion j1 mrad':>16}")
        for w, r in res.items():
            dq, tors = r[win]  # type: ignore[misc]
            ratio = ", ".join(f"{x:.2f}" for x in dq / fd)
            print(f"  {labels[w]:<28} " + " ".join(f"{x:>10.2e}" for x in dq) + f" {ratio:>20} {tors[0] * 1e3:>16.4f}")
        print(f"  classical (now) / FD, worst joint: {float(np.max(res['classical'][win][0] / fd)):.2f} (goal <= 1.5)")
    for w, r in res.items():
        print(f" {labels[w]}: first estimate in cycle {r['first']}; {r['flagged']} samples flagged")


if __name__ == "__main__":
    main()
