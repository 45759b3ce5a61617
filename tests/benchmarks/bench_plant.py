"""Benchmark that prints figures (not a test): the plant + sensors real-time factor at 1 kHz.

    python tests/benchmarks/bench_plant.py [--chunks N] [--cycles C]

What one timed cycle is: what the robot node does per cycle apart from the bus, i.e.
``SensorModel.sample_plant`` (tau_J of the state, seeded noise on, truth and readings; on the native
engine the kernel reads the plant's last cycle output in place), ElasticJointPlant.step_cycle, and the
bench's own torque profile (one np.sin a cycle, about 1 us, counted against the plant). No CAN frames are built or sent (frame
packing is the node's, not the plant's). KR15/2, a smooth torque about the gravity hold (the motors
move and reverse, so the event scheme's reversals and stuck phases are in the figures).

Rows: 3 joints with main's friction held per substep and with the event scheme, 2 substeps each (what
the event scheme itself costs); 6 joints held at 8 substeps (what 6 joints needed before) and at 2
(the same substeps as the new default, for the scheme's own cost there), 6 joints with the event
scheme at 2 substeps (the new default: virtual_robot/plant.py, "Substeps") and at 1. All run in the same process, in alternated
chunks of cycles (``best_rtf``: the fastest chunk of each variant counts; this host is shared, and
the fastest chunk is the least disturbed); "vs 6/held/8" is the native row's ratio to that row, in
this one run. The Python engine (the reference) is timed too, with fewer cycles per chunk.

Goals: >= 50x real time for 3 joints, >= 20x for 6 joints. Also the bare native calls
(the two kernels without the Python around them).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Callable

import numpy as np

from robot_model.description import load_robot_description
from virtual_robot.plant import ElasticJointPlant
from virtual_robot.sensors import SensorModel

ROBOT = Path(__file__).resolve().parents[2] / "configs" / "robots" / "kr15_2.yaml"


def plant_cycles(engine: str, joints: int, substeps: int, scheme: str) -> Callable[[int], float]:
    """A plant + sensors at 1 kHz; the returned function runs it on for ``cycles`` cycles and returns
    the wall seconds they took. tau_J computed in the sensor kernel's call (``tau_j=None``), as the
    robot node does."""
    desc = load_robot_description(ROBOT, joints)
    plant = ElasticJointPlant(desc, substeps=substeps, engine=engine, friction_scheme=scheme)
    sensors = SensorModel(desc, seed=0, engine=engine)
    g = plant.state.theta - plant.state.q  # K^-1 g at rest
    hold = desc.K * g
    done = 0

    def run(cycles: int) -> float:
        nonlocal done
        t0 = time.perf_counter()
        for k in range(done, done + cycles):
            sensors.sample_plant(k, plant)
            plant.step_cycle(hold + 20.0 * np.sin(2 * np.pi * 0.5 * k * 1e-3))
        done += cycles
        return time.perf_counter() - t0

    return run


def bare_native_us(joints: int, substeps: int, scheme: str, cycles: int) -> tuple[float, float]:
    """Microseconds per call of the two kernels alone, as the node's path calls them (step_state and
    sample_state on the plant's cycle output; buffers reused, no Python work between)."""
    desc = load_robot_description(ROBOT, joints)
    plant = ElasticJointPlant(desc, substeps=substeps, engine="native", friction_scheme=scheme)
    sensors = SensorModel(desc, seed=0, engine="native")
    n = desc.n
    s = plant.state  # at rest (the layout of the plant's cycle output, q'' and the torques zero)
    tau = desc.K * (s.theta - s.q)
    state, out = np.concatenate([s.q, s.theta, s.dq, s.dtheta, np.zeros(4 * n)]), np.empty(8 * n)
    t0 = time.perf_counter()
    for _ in range(cycles):
        plant._kernel.step_state(state, tau, out)
    step = (time.perf_counter() - t0) / cycles * 1e6
    sout = np.empty(9 * n + 7)
    t0 = time.perf_counter()
    for _ in range(cycles):
        sensors._kernel.sample_state(state, -1, 39.2, sout)
    return step, (time.perf_counter() - t0) / cycles * 1e6


def best_rtf(chunks: int, runs: dict[str, tuple[Callable[[int], float], int]]) -> dict[str, float]:
    """Real-time factor of each variant: ``chunks`` chunks of its cycles, the variants alternated chunk
    by chunk (a load burst of this shared host hits all of them alike); the fastest chunk of each counts."""
    best = {k: float("inf") for k in runs}
    for _ in range(chunks):
        for k, (run, cycles) in runs.items():
            best[k] = min(best[k], run(cycles) / cycles)
    return {k: 1e-3 / v for k, v in best.items()}


ROWS = ((3, "held", 2, None), (3, "events", 2, 50), (6, "held", 8, None), (6, "held", 2, None), (6, "events", 2, 20),
        (6, "events", 1, None))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chunks", type=int, default=12, help="alternated chunks per variant; the fastest counts")
    ap.add_argument("--cycles", type=int, default=200, help="cycles per Python-engine chunk (native: 10 times)")
    a = ap.parse_args()
    print("plant + sensors at 1 kHz (SensorModel.sample_plant, ElasticJointPlant.step_cycle; no frames), "
          f"real-time factor (x), KR15/2, fastest of {a.chunks} alternated chunks, all rows in this one run")
    runs = {}
    for joints, scheme, substeps, _ in ROWS:
        py_cycles = max(a.cycles // (2 * substeps), 10)
        runs[("py", joints, scheme, substeps)] = (plant_cycles("python", joints, substeps, scheme), py_cycles)
        runs[("nat", joints, scheme, substeps)] = (plant_cycles("native", joints, substeps, scheme), 10 * a.cycles)
    r = best_rtf(a.chunks, runs)
    base = r[("nat", 6, "held", 8)]
    print(f"{'joints':>6} {'friction':>8} {'substeps':>8} {'python':>8} {'native':>8} {'vs 6/held/8':>12}"
          f" {'goal':>6} {'step us':>8} {'sample us':>10}")
    for joints, scheme, substeps, goal in ROWS:
        step, sample = bare_native_us(joints, substeps, scheme, 10 * a.cycles)
        nat = r[("nat", joints, scheme, substeps)]
        print(f"{joints:>6} {scheme:>8} {substeps:>8} {r[('py', joints, scheme, substeps)]:>7.2f}x {nat:>7.1f}x"
              f" {nat / base:>11.2f}x {('>=' + str(goal)) if goal else '':>6} {step:>8.2f} {sample:>10.2f}")


if __name__ == "__main__":
    main()
