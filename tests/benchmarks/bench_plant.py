"""Benchmark that prints figures (not a test): the plant + sensors real-time factor at 1 kHz.

    python tests/benchmarks/bench_plant.py [--chunks N] [--cycles C]

What one timed cycle is (the same before and after): what the robot node does per cycle apart from
the bus, i.e. tau_J (joint_torque), SensorModel.sample (seeded noise on, truth and readings) and
ElasticJointPlant.step_cycle. No CAN frames are built or sent (frame packing is the node's, not
the plant's). KR15/2, a smooth torque about the gravity hold.

"before" is main at 48c4e92: its Python glue around the native calls (the state concatenated into
one array, six copies for the truth made one by one, two Generator calls per cycle for the noise)
kept here verbatim as subclasses (MainGluePlant, MainGlueSensors) that call the kernels' entry
points of that time, which the extension still has. "main" is main at 9cad2f8 (the row after the
step above), also kept verbatim (MainPlant, MainSensors): tau_J computed in Python by the cycle,
frozen Truth and Readings. "after" is the code as it is (tau_J computed in the sensor kernel's call,
``SensorModel.sample(..., tau_j=None, ...)``, as the node does; Truth and Readings with slots, not
frozen). All run the
same C++ kernels, in the same process, in alternated chunks of cycles (``best_rtf``: the fastest
chunk of each variant counts; this host is shared, and the fastest chunk is the least disturbed).
The Python engine is timed too, before and after (its only change is the noise drawn in blocks).

Goals (issue 10): >= 50x real time for 3 joints (2 substeps), >= 20x for 6 joints (8 substeps;
virtual_robot/plant.py, "Substeps", says why 8 stay: friction (4), not RK4, sets them). The row
6 joints / 2 substeps shows what the substeps cost.
Also the bare native calls (the two kernels without the Python around them).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import fields, make_dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from drivers.robot_description import load_robot_description
from virtual_robot.plant import ElasticJointPlant, PlantState, joint_torque
from virtual_robot.sensors import Readings, SensorModel, Truth

ROBOT = Path(__file__).resolve().parents[2] / "configs" / "robots" / "kr15_2.yaml"


class MainGluePlant(ElasticJointPlant):
    """ElasticJointPlant with main's (48c4e92) Python around the native call, verbatim."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self._x_in = np.empty(4 * self.desc.n)

    def _step_cycle_native(self, tau_m_nm: np.ndarray) -> PlantState:
        s, n = self.state, self.desc.n
        np.concatenate((s.q, s.theta, s.dq, s.dtheta), out=self._x_in)
        out = np.empty(8 * n)
        self._kernel.step_cycle(self._x_in, np.ascontiguousarray(tau_m_nm, dtype=float), out)
        s.q, s.theta, s.dq, s.dtheta, self.ddq, self.ddtheta, self.tau_f, self.tau_m_applied = out.reshape(8, n)
        s.t_s += 1.0 / self.cycle_hz
        return s


class MainGlueSensors(SensorModel):
    """SensorModel with main's (48c4e92) noise draws and Python around the native call, verbatim."""

    def _noise(self) -> tuple[np.ndarray, np.ndarray]:
        d = self.desc
        if not self.noise:
            return self._zero_acc, self._zero_tau
        return self.rng.normal(0.0, d.accelerometer.noise_rms_mps2, 3), self.rng.normal(0.0, 1.0, d.n) * d.torque_noise_nm

    def _sample_native(self, cycle, t_s, q, theta, dq, dtheta, ddq, tau_j, tau_m, acc_range_mps2):
        d = self.desc
        n = d.n
        acc_noise, tau_noise = self._noise()
        theta, q, dtheta, dq, ddq, tau_j = (np.array(a, dtype=float) for a in (theta, q, dtheta, dq, ddq, tau_j))
        out = np.empty(2 * n + 7)
        rng_limit = d.accelerometer.range_mps2 if acc_range_mps2 is None else float(acc_range_mps2)
        self._kernel.sample(q, theta, dq, ddq, tau_j, acc_noise, tau_noise, self.acc_bias, self.tau_offset,
                            rng_limit, out)
        truth = Truth(cycle, t_s, theta, q, dtheta, dq, ddq, tau_j, np.array(tau_m, dtype=float), out[0:3])
        return truth, Readings(out[6:6 + n], out[6 + n:6 + 2 * n], out[3:6], bool(out[6 + 2 * n]))


def _frozen_twin(cls: type) -> type:
    """main 9cad2f8's frozen form of a (now slotted) value class: the same fields, built field by field
    through object.__setattr__ as a frozen dataclass is (the cost the "main" rows time)."""
    return make_dataclass(f"Frozen{cls.__name__}", [(f.name, f.type) for f in fields(cls)], frozen=True)


FrozenTruth = _frozen_twin(Truth)
FrozenReadings = _frozen_twin(Readings)


class MainPlant(ElasticJointPlant):
    """ElasticJointPlant with main's (9cad2f8) Python around the native call (8n out, no tau_J), verbatim."""

    def _step_cycle_native(self, tau_m_nm: np.ndarray) -> PlantState:
        s = self.state
        out = np.empty(8 * self.desc.n)
        inputs = (s.q, s.theta, s.dq, s.dtheta, tau_m_nm)
        try:
            self._kernel.step_cycle(*inputs, out)
        except TypeError:
            self._kernel.step_cycle(*(np.ascontiguousarray(a, dtype=float) for a in inputs), out)
        q, th, dq, dth, ddq, ddth, tf, tm = self._out_slices[:8]
        s.q, s.theta, s.dq, s.dtheta = out[q], out[th], out[dq], out[dth]
        self.ddq, self.ddtheta, self.tau_f, self.tau_m_applied = out[ddq], out[ddth], out[tf], out[tm]
        s.t_s += self._cycle_s
        return s


class MainSensors(SensorModel):
    """SensorModel with main's (9cad2f8) frozen Truth and Readings, verbatim otherwise."""

    def _sample_native(self, cycle, t_s, q, theta, dq, dtheta, ddq, tau_j, tau_m, acc_range_mps2):
        n = self.desc.n
        acc_noise, tau_noise = self._noise()
        rng_limit = self.desc.accelerometer.range_mps2 if acc_range_mps2 is None else float(acc_range_mps2)
        out = np.empty(9 * n + 7)
        inputs = (q, theta, dq, dtheta, ddq, tau_j, tau_m)
        try:
            self._kernel.sample(*inputs, acc_noise, tau_noise, self.acc_bias, self.tau_offset, rng_limit, out)
        except TypeError:
            inputs = tuple(np.ascontiguousarray(a, dtype=float) for a in inputs)
            self._kernel.sample(*inputs, acc_noise, tau_noise, self.acc_bias, self.tau_offset, rng_limit, out)
        th, q_, dth, dq_, ddq_, tj, tm, f, acc, th_meas, tau_meas, sat = self._out_slices
        truth = FrozenTruth(cycle, t_s, out[th], out[q_], out[dth], out[dq_], out[ddq_], out[tj], out[tm], out[f])
        return truth, FrozenReadings(out[th_meas], out[tau_meas], out[acc], bool(out[sat]))


GLUE = {"before": (MainGluePlant, MainGlueSensors), "main": (MainPlant, MainSensors),
        "after": (ElasticJointPlant, SensorModel)}


def plant_cycles(engine: str, joints: int, substeps: int, glue: str) -> Callable[[int], float]:
    """A plant + sensors at 1 kHz; the returned function runs it on for ``cycles`` cycles and returns
    the wall seconds they took. tau_J: computed in Python each cycle (before, main), taken from the
    plant's step (after)."""
    desc = load_robot_description(ROBOT, joints)
    plant_cls, sensor_cls = GLUE[glue]
    plant = plant_cls(desc, substeps=substeps, engine=engine)
    sensors = sensor_cls(desc, seed=0, engine=engine)
    g = plant.state.theta - plant.state.q  # K^-1 g at rest
    hold = desc.K * g
    done = 0

    def run(cycles: int) -> float:
        nonlocal done
        t0 = time.perf_counter()
        if glue == "after":
            for k in range(done, done + cycles):
                s = plant.state
                sensors.sample(k, s.t_s, s.q, s.theta, s.dq, s.dtheta, plant.ddq, None, plant.tau_m_applied)
                plant.step_cycle(hold + 20.0 * np.sin(2 * np.pi * 0.5 * k * 1e-3))
        else:
            for k in range(done, done + cycles):
                s = plant.state
                tj = joint_torque(desc.K, desc.D, s.q, s.theta, s.dq, s.dtheta)
                sensors.sample(k, s.t_s, s.q, s.theta, s.dq, s.dtheta, plant.ddq, tj, plant.tau_m_applied)
                plant.step_cycle(hold + 20.0 * np.sin(2 * np.pi * 0.5 * k * 1e-3))
        done += cycles
        return time.perf_counter() - t0

    return run


def bare_native_us(joints: int, substeps: int, cycles: int) -> tuple[float, float]:
    """Microseconds per call of the two kernels alone (buffers reused, no Python work between)."""
    desc = load_robot_description(ROBOT, joints)
    plant = ElasticJointPlant(desc, substeps=substeps, engine="native")
    sensors = SensorModel(desc, seed=0, engine="native")
    n = desc.n
    s, out = plant.state, np.empty(8 * n)
    tau = desc.K * (s.theta - s.q)
    t0 = time.perf_counter()
    for _ in range(cycles):
        plant._kernel.step_cycle(s.q, s.theta, s.dq, s.dtheta, tau, out)
    step = (time.perf_counter() - t0) / cycles * 1e6
    z3, zn, sout = np.zeros(3), np.zeros(n), np.empty(9 * n + 7)
    q, th = s.q.copy(), s.theta.copy()
    t0 = time.perf_counter()
    for _ in range(cycles):
        sensors._kernel.sample(q, th, zn, zn, zn, None, zn, z3, zn, z3, zn, 39.2, sout)
    return step, (time.perf_counter() - t0) / cycles * 1e6


def best_rtf(chunks: int, runs: dict[str, tuple[Callable[[int], float], int]]) -> dict[str, float]:
    """Real-time factor of each variant: ``chunks`` chunks of its cycles, the variants alternated chunk
    by chunk (a load burst of this shared host hits all of them alike); the fastest chunk of each counts."""
    best = {k: float("inf") for k in runs}
    for _ in range(chunks):
        for k, (run, cycles) in runs.items():
            best[k] = min(best[k], run(cycles) / cycles)
    return {k: 1e-3 / v for k, v in best.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--chunks", type=int, default=12, help="alternated chunks per variant; the fastest counts")
    ap.add_argument("--cycles", type=int, default=200, help="cycles per Python-engine chunk (native: 10 times)")
    a = ap.parse_args()
    print("plant + sensors at 1 kHz (tau_J, SensorModel.sample, ElasticJointPlant.step_cycle; no frames), "
          f"real-time factor (x), KR15/2, fastest of {a.chunks} alternated chunks; before = main 48c4e92, main = 9cad2f8")
    print(f"{'joints':>6} {'substeps':>8} {'py before':>10} {'py after':>9} {'nat before':>11} {'nat main':>9}"
          f" {'nat after':>10} {'after/before':>13} {'after/main':>11} {'goal':>6} {'step us':>8} {'sample us':>10}")
    for joints, substeps, goal in ((3, 2, 50), (6, 8, 20), (6, 2, None)):
        py_cycles = a.cycles // 4 if substeps > 2 else a.cycles
        r = best_rtf(a.chunks, {
            "pb": (plant_cycles("python", joints, substeps, "before"), py_cycles),
            "pa": (plant_cycles("python", joints, substeps, "after"), py_cycles),
            "nb": (plant_cycles("native", joints, substeps, "before"), 10 * a.cycles),
            "nm": (plant_cycles("native", joints, substeps, "main"), 10 * a.cycles),
            "na": (plant_cycles("native", joints, substeps, "after"), 10 * a.cycles),
        })
        step, sample = bare_native_us(joints, substeps, 10 * a.cycles)
        print(f"{joints:>6} {substeps:>8} {r['pb']:>9.2f}x {r['pa']:>8.2f}x {r['nb']:>10.1f}x {r['nm']:>8.1f}x"
              f" {r['na']:>9.1f}x {r['na'] / r['nb']:>12.2f}x {r['na'] / r['nm']:>10.2f}x"
              f" {('>=' + str(goal)) if goal else '':>6} {step:>8.2f} {sample:>10.2f}")


if __name__ == "__main__":
    main()
