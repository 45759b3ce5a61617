"""Benchmark that prints figures (not a test): the plant + sensors real-time factor at 1 kHz.

    python tests/benchmarks/bench_plant.py [--seconds S]

Per cycle it does what the robot node does: tau_J, SensorModel.sample (seeded noise on), then
ElasticJointPlant.step_cycle, for the Python engine and the native one (virtual_robot/native), in the
same run, so the ratio is measured on one machine in one load. Also the bare native calls (the two
C++ kernels without the Python around them), to show where the rest of a native cycle goes.
Goals (issue 10): >= 50x real time for 3 joints, >= 20x for 6 joints.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from drivers.robot_description import load_robot_description
from virtual_robot.plant import ElasticJointPlant, joint_torque
from virtual_robot.sensors import SensorModel

ROBOT = Path(__file__).resolve().parents[2] / "configs" / "robots" / "kr15_2.yaml"


def plant_rtf(engine: str, joints: int, substeps: int, cycles: int) -> float:
    """Real-time factor (simulated seconds per wall second) of plant + sensors at 1 kHz."""
    desc = load_robot_description(ROBOT, joints)
    plant = ElasticJointPlant(desc, substeps=substeps, engine=engine)
    sensors = SensorModel(desc, seed=0, engine=engine)
    g = plant.state.theta - plant.state.q  # K^-1 g at rest
    hold = desc.K * g
    t0 = time.perf_counter()
    for k in range(cycles):
        s = plant.state
        tj = joint_torque(desc.K, desc.D, s.q, s.theta, s.dq, s.dtheta)
        sensors.sample(k, s.t_s, s.q, s.theta, s.dq, s.dtheta, plant.ddq, tj, plant.tau_m_applied)
        plant.step_cycle(hold + 20.0 * np.sin(2 * np.pi * 0.5 * k * 1e-3))
    return cycles * 1e-3 / (time.perf_counter() - t0)


def bare_native_us(joints: int, substeps: int, cycles: int) -> tuple[float, float]:
    """Microseconds per call of the two kernels alone (buffers reused, no Python work between)."""
    desc = load_robot_description(ROBOT, joints)
    plant = ElasticJointPlant(desc, substeps=substeps, engine="native")
    sensors = SensorModel(desc, seed=0, engine="native")
    n = desc.n
    x, out = plant.state.vector(), np.empty(8 * n)
    tau = desc.K * (plant.state.theta - plant.state.q)
    t0 = time.perf_counter()
    for _ in range(cycles):
        plant._kernel.step_cycle(x, tau, out)
    step = (time.perf_counter() - t0) / cycles * 1e6
    z3, zn, sout = np.zeros(3), np.zeros(n), np.empty(2 * n + 7)
    q, th = plant.state.q.copy(), plant.state.theta.copy()
    t0 = time.perf_counter()
    for _ in range(cycles):
        sensors._kernel.sample(q, th, zn, zn, zn, z3, zn, z3, zn, 39.2, sout)
    return step, (time.perf_counter() - t0) / cycles * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="simulated seconds per Python-engine row")
    a = ap.parse_args()
    cyc = int(a.seconds * 1000)
    print("plant + sensors at 1 kHz, real-time factor (x), KR15/2, both engines in this run")
    print(f"{'joints':>6} {'substeps':>8} {'python':>9} {'native':>9} {'native/python':>14} {'goal':>6}"
          f" {'step us':>8} {'sample us':>10}")
    for joints, substeps, goal in ((3, 2, 50), (6, 8, 20), (6, 2, None)):
        py = plant_rtf("python", joints, substeps, cyc)
        nat = plant_rtf("native", joints, substeps, 10 * cyc)
        step, sample = bare_native_us(joints, substeps, 10 * cyc)
        print(f"{joints:>6} {substeps:>8} {py:>8.2f}x {nat:>8.1f}x {nat / py:>13.1f}x {('>=' + str(goal)) if goal else '':>6}"
              f" {step:>8.2f} {sample:>10.2f}")


if __name__ == "__main__":
    main()
