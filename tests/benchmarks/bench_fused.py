"""Benchmark that prints figures (not a test): `python tests/benchmarks/bench_fused.py [--cycles N]`.

Cost per cycle of the fused estimator against observer (12) on the same engine (numpy +
Pinocchio, this process), on the same recorded sensor stream of a 30 deg move (3 joints, classical
wire resolution) and on 6 joints (FD): observer.kind fused (no offset state) and fused_link
(with the link row y3: one RNEA more per cycle) and fused_k (fused_link with the online stiffness
estimate, gateway/estimation/stiffness.py: the native cycle runs its filters and (K4) once per
10-cycle block, the Python reference per sample; a re-design of the gains, when K_hat moves, is a
cycle of its own). They run interleaved in blocks, so a stall of the shared host hits both.
Figures: the ratio of the fastest blocks (least disturbed by other work on a shared host: the robust
one there) and of the medians. The goal (each kind <= 1.3x (12)) is the native engine's: the Python
engine is the readable reference and has no cost goal. ``--runs`` repeats the whole comparison; the
summary gives the best run's fastest-block ratio, the median of the runs' medians and the load
average.

Two engines, each against its own (12): python (the estimator objects' ``update``, numpy + Pinocchio)
and native (gateway._native.GatewayCycle.step, one call per cycle from Python, as the gateway makes it:
observer (12) or the fused update, with fused_k's stiffness estimate; controller none and friction
compensation off, so the call is the estimator alone plus the call's own cost, the same for every
kind)."""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from robot_model.description import load_robot_description
from gateway.runtime.update import EstimationControl, EstimationSettings
from gateway.control.design import ControllerSettings
from gateway.estimation.registry import ObserverSettings
from gateway.control.moves import MoveSpec
from gateway.estimation.fused import estimator_for_layout
from gateway.estimation.observer import AccelerationObserver, default_observer_eigenvalues, initial_state_from_rest
from gateway.estimation.stiffness import stiffness_estimator_for_layout
from virtual_robot.plant import ElasticJointPlant, joint_torque
from virtual_robot.sensors import SensorModel

ROBOT = Path(__file__).resolve().parents[2] / "configs" / "robots" / "kr15_2.yaml"


def record(joints: int, cycles: int) -> tuple[object, list[tuple[np.ndarray, ...]]]:
    """Sensor readings and the loop's torque input of a closed-loop move (full-state (13) on (12))."""
    desc = load_robot_description(ROBOT, joints)
    plant = ElasticJointPlant(desc, substeps=2 if joints <= 3 else 8)
    sensors = SensorModel(desc, seed=1)
    move = MoveSpec(1, np.deg2rad(30.0 if joints <= 3 else 10.0), 0.6, 0.1, cycles / 1000.0)
    ec = EstimationControl(desc, EstimationSettings(1e-3, move=move))
    out = []
    for k in range(cycles):
        s = plant.state
        tj = joint_torque(desc.K, desc.D, s.q, s.theta, s.dq, s.dtheta)
        _, r = sensors.sample(k, s.t_s, s.q, s.theta, s.dq, s.dtheta, plant.ddq, tj, plant.tau_m_applied)
        u_prev = ec._u_obs_prev.copy()
        res = ec.step(k, r.theta, r.tau_j, r.acc)
        out.append((r.theta.copy(), r.tau_j.copy(), r.acc.copy(), u_prev))
        plant.step_cycle(res.tau_cmd)
    return desc, out


def native_engine(desc, kind: str, layout: str, theta0: np.ndarray):
    """The native cycle of observer.kind ``kind`` (controller none, friction compensation off: the
    estimator alone) and a step function over the recorded stream."""
    ec = EstimationControl(desc, EstimationSettings(1e-3, ControllerSettings("none", friction_compensation=False), ObserverSettings(kind),
                                               wire_layout=layout, engine="native"))
    assert ec.engine == "native"
    ec.start(0, theta0)
    nat, n = ec._native, desc.n
    x_d, tau_d, z = np.zeros(4 * n), np.zeros(n), np.zeros(n)
    out = np.empty(8 * n + 2)

    def step(r) -> None:
        reason = nat.step(r[0], r[1], r[2], x_d, tau_d, r[3], z, out, 1)
        if reason:  # K_hat moved or a re-design is due: Python's part, then the rest of the cycle
            ec.observer.native_block_end(reason)
            nat.finish(out)

    return step


def bench_native(joints: int, cycles: int, layout: str, block: int = 50) -> tuple[list[float], ...]:
    """As ``bench``, on the native engine."""
    desc, stream = record(joints, cycles)
    steps = [native_engine(desc, kind, layout, stream[0][0]) for kind in ("deluca", "fused_link", "fused", "fused_k")]
    times: list[list[float]] = [[] for _ in steps]
    for start in range(0, cycles - block + 1, block):  # interleaved: all see the same host
        for t, step in zip(times, steps):
            t.append(time_block(step, stream, start, block))
    return tuple(times)


def native_cycle_alone(joints: int, layout: str, reps: int = 20000, tries: int = 5) -> dict[str, float]:
    """The native cycle without the call from Python (GatewayCycle.time_step_ns: one recorded sample of
    the move repeated ``reps`` times in C++, fastest of ``tries``), per kind, in ns: what the engine
    itself costs, where the per-call figures above add the same call overhead to every kind."""
    desc, stream = record(joints, 400)
    theta, tau_j, acc, _ = stream[300]
    n = desc.n
    out = {}
    for kind in ("deluca", "fused", "fused_link", "fused_k"):
        ec = EstimationControl(desc, EstimationSettings(1e-3, ControllerSettings("none", friction_compensation=False), ObserverSettings(kind),
                                                   wire_layout=layout, engine="native"))
        ec.start(0, stream[0][0])
        out[kind] = min(ec._native.time_step_ns(theta, tau_j, acc, np.zeros(4 * n), np.zeros(n), reps)
                        for _ in range(tries))
    return out


def time_block(step, stream, start: int, size: int) -> float:
    t0 = time.perf_counter()
    for i in range(start, start + size):
        step(stream[i])
    return (time.perf_counter() - t0) / size


def bench(joints: int, cycles: int, layout: str, block: int = 50) -> tuple[list[float], ...]:
    desc, stream = record(joints, cycles)
    xi0 = initial_state_from_rest(stream[0][0], desc.K, desc.model)
    d12 = AccelerationObserver(desc.B, desc.K, desc.D, 1e-3, default_observer_eigenvalues(250.0), desc.S, desc.model,
                               desc.accel_frame_id)
    fu = estimator_for_layout(desc, 1e-3, layout, offset_state=True, rest_calibration=True)  # fused_link
    f0 = estimator_for_layout(desc, 1e-3, layout)  # fused: without the link row y3
    fk = stiffness_estimator_for_layout(desc, 1e-3, layout)  # fused_k (K matched here: no re-design)
    for e in (d12, fu, f0, fk):
        e.reset(xi0)
    t12, tfu, tf0, tfk = [], [], [], []
    for start in range(0, cycles - block + 1, block):  # interleaved: all see the same host
        t12.append(time_block(lambda r: d12.update(r[0], r[3], acc=r[2]), stream, start, block))
        tfu.append(time_block(lambda r: fu.update(r[0], r[3], r[1], acc=r[2]), stream, start, block))
        tf0.append(time_block(lambda r: f0.update(r[0], r[3], r[1], acc=r[2]), stream, start, block))
        tfk.append(time_block(lambda r: fk.update(r[0], r[3], r[1], acc=r[2]), stream, start, block))
    return t12, tfu, tf0, tfk


GOAL = 1.3  # the native engine: the fused estimator's cost per cycle within 1.3x of (12)'s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cycles", type=int, default=2000)
    ap.add_argument("--runs", type=int, default=3, help="independent runs (>= 3: the spread on a shared host)")
    ap.add_argument("--engine", choices=("both", "python", "native"), default="both")
    a = ap.parse_args()
    engines = ("python", "native") if a.engine == "both" else (a.engine,)
    for (joints, layout), engine in ((c, e) for c in ((3, "classical"), (6, "fd")) for e in engines):
        ratios: dict[str, list[tuple[float, float]]] = {"fused": [], "fused_link": [], "fused_k": []}
        for run in range(a.runs):
            t12, tfu, tf0, tfk = (bench if engine == "python" else bench_native)(joints, a.cycles, layout)
            load = os.getloadavg()[0]
            for label, f in (("fastest block", min), ("median", lambda x: float(np.median(x)))):
                print(f"{engine} engine, {joints} joints ({layout}), run {run + 1}, {label}, load {load:.2f}: observer (12) "
                      f"{f(t12) * 1e6:.1f} us/cycle; fused {f(tf0) * 1e6:.1f} us/cycle, ratio to (12) "
                      f"{f(tf0) / f(t12):.2f}; fused_link {f(tfu) * 1e6:.1f} us/cycle, ratio {f(tfu) / f(t12):.2f}; "
                      f"fused_k {f(tfk) * 1e6:.1f} us/cycle, ratio {f(tfk) / f(t12):.2f}")
            med = lambda x: float(np.median(x))
            for name, t in (("fused", tf0), ("fused_link", tfu), ("fused_k", tfk)):
                ratios[name].append((min(t) / min(t12), med(t) / med(t12)))
        # over the runs: the best run's fastest-block ratio and the median of the runs' median ratios
        for name, r in ratios.items():
            fastest, median = min(x[0] for x in r), float(np.median([x[1] for x in r]))
            goal = (f" (goal <= {GOAL}): " + ("goal met" if max(fastest, median) <= GOAL else "goal not met")
                    if engine == "native" else " (the reference: no cost goal)")
            print(f"{engine} engine, {joints} joints ({layout}), {name} over {a.runs} runs (1-min load average now "
                  f"{os.getloadavg()[0]:.2f}): ratio to (12) fastest {fastest:.2f}, median {median:.2f}{goal}")
        if engine == "native":
            # the same cycle with the baseline products (ELASTIC_HIL_NO_AVX2, read when a cycle is built):
            # what the AVX2 posterior kernel buys, A/B in this process, alternating
            user_setting = os.environ.pop("ELASTIC_HIL_NO_AVX2", None)  # put back after the A/B
            for kernels in ("AVX2 where the CPU has it", "baseline kernels", "AVX2 where the CPU has it",
                            "baseline kernels"):
                if kernels == "baseline kernels":
                    os.environ["ELASTIC_HIL_NO_AVX2"] = "1"
                t = native_cycle_alone(joints, layout)
                os.environ.pop("ELASTIC_HIL_NO_AVX2", None)
                print(f"native engine, {joints} joints ({layout}), the cycle alone (time_step_ns, C++, no call from "
                      f"Python; {kernels}): observer (12) {t['deluca']:.0f} ns; " + "; ".join(
                          f"{k} {t[k]:.0f} ns, ratio {t[k] / t['deluca']:.2f}" for k in ("fused", "fused_link", "fused_k")))
            if user_setting is not None:
                os.environ["ELASTIC_HIL_NO_AVX2"] = user_setting


if __name__ == "__main__":
    main()
