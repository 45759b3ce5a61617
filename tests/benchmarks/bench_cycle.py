"""Benchmark (prints figures, not pass/fail): the gateway's cycle, observer (12) + each controller,
3 joints, as called from Python (``EstimationControl.step``), on the python and native engines;
and the bare Pinocchio C++ calls the cycle needs, timed in the native harness of the same run
(``GatewayCycle.time_pinocchio_ns``). Goals: native <= 15 us and <= 3x the bare calls.

    .venv/bin/python tests/benchmarks/bench_cycle.py [--cycles N] [--repeats R]

The robot is held at rest (the same measurements every cycle) while the reference runs through a
30 degree move of joint 1 (so the Albu-Schaeffer reference (17) needs g(q_d) every cycle of it);
each figure is the best of R repeats of N cycles (a shared host stalls: the best is the code's cost).
"native kernel in harness" is the same cycle timed inside C++ (``GatewayCycle.time_step_ns``, held
inputs): the difference to "native engine" is the call from Python (the reference look-up, the
argument conversion, the results as arrays).

A second table: the gateway's whole cycle in its real code path (``Gateway.run``: receive, decode and
CRC, assembly, requests, estimation and control, limits, command encode and send, sink hand-off), the
robot's frames of N cycles queued beforehand on a python-can virtual bus, so the loop never waits:
CPU time of the cycle's thread per cycle (``time.thread_time_ns``, what load disturbs least), without
sinks and with the MCAP log (the Foxglove topics in it) on; best of R repeats.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from robot_model.description import load_robot_description
from gateway.runtime.update import EstimationControl, EstimationSettings
from gateway.control.design import ControllerSettings
from gateway.control.moves import MoveSpec
from virtual_robot.plant import ElasticJointPlant
from virtual_robot.sensors import SensorModel

ROBOT = Path(__file__).resolve().parents[2] / "configs" / "robots" / "kr15_2.yaml"
KINDS = (("motor_pd", False), ("full_state", False), ("albu_schaeffer", False), ("albu_schaeffer", True))


def per_cycle_us(ec: EstimationControl, r, cycles: int, repeats: int) -> float:
    zero = np.zeros(len(r.theta))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for k in range(1, cycles + 1):  # cycles 1..N: the move runs from 0.2 s to 0.8 s of them
            ec.step(k, r.theta, r.tau_j, r.acc, tau_applied_prev=zero)
        best = min(best, (time.perf_counter() - t0) / cycles * 1e6)
    return best


def gateway_cycle_cpu_us(cycles: int, mcap_path: Path | None, stages: bool = False) -> float:
    """CPU time of the cycle thread per cycle of ``Gateway.run`` on frames queued beforehand; ``stages``:
    also print the run's per-stage table (gateway.runtime.stages; its timer costs are in the figure then)."""
    import can
    import yaml

    from drivers.codec import FrameDatabase
    from gateway.config import load_gateway_config
    from gateway.sinks.foxglove_bridge import FoxgloveBridge, FoxgloveSettings
    from gateway.sinks.mcap_client import McapLog
    from gateway.runtime.gateway import Gateway
    from virtual_robot.config import load_robot_config
    from virtual_robot.faults import FaultInjector
    from virtual_robot.node import RobotNode

    configs = ROBOT.parents[1]
    rc = load_robot_config(configs / "robot.yaml")
    gc = load_gateway_config(configs / "gateway.yaml")
    channel = f"bench-cycle-{time.monotonic_ns()}"
    robot_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    gw_bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    db = FrameDatabase()
    node = RobotNode(rc.description, robot_bus, db, rc.bus.bus_layout, rc.node, FaultInjector([]), None)
    for k in range(cycles + 1):
        for m in node.cycle_messages(k, node.sample(k)[1]):
            robot_bus.send(m)
    mcap = McapLog(mcap_path) if mcap_path is not None else None
    fox = FoxgloveBridge(gc.nominal, gc.bus.cycle_hz, FoxgloveSettings(), mcap) if mcap is not None else None
    from gateway.runtime.stages import StageTimes

    gw = Gateway(gc, gw_bus, db, mcap, fox.publish if fox else None, stage_times=StageTimes() if stages else None)
    try:
        gw.run(lambda: False, 1, 1.0)  # cycle 0 (its first-cycle work) outside the figure
        t0 = time.thread_time_ns()
        gw.run(lambda: False, cycles + 1, 1.0)
        cpu_us = (time.thread_time_ns() - t0) / 1e3 / cycles
        if stages:  # "receive" here is the wait of frames queued beforehand: not a figure
            print(f"frames queued beforehand, {'MCAP' if mcap is not None else 'no sinks'}: {gw.stages.summary_line()}")
        return cpu_us
    finally:
        if fox is not None:
            fox.close()
        if mcap is not None:
            mcap.close()
        gw_bus.shutdown()
        robot_bus.shutdown()


def gateway_table(cycles: int, repeats: int, stages: bool = False) -> None:
    import tempfile

    if stages:
        gateway_cycle_cpu_us(cycles, None, stages=True)
    with tempfile.TemporaryDirectory() as d:
        no_sinks = min(gateway_cycle_cpu_us(cycles, None) for _ in range(repeats))
        with_mcap = min(gateway_cycle_cpu_us(cycles, Path(d) / f"c{i}.mcap") for i in range(repeats))
    print(f"the gateway's cycle in Gateway.run, 3 joints, frames queued beforehand (best of {repeats} x {cycles} "
          f"cycles), CPU time of the cycle thread per cycle")
    print("| sinks | CPU us per cycle |")
    print("|---|---|")
    print(f"| none | {no_sinks:.1f} |")
    print(f"| MCAP (+ Foxglove topics) | {with_mcap:.1f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--gateway-only", action="store_true", help="only the second table (Gateway.run)")
    ap.add_argument("--stages", action="store_true", help="with --gateway-only: first one run's per-stage table")
    args = ap.parse_args()
    if args.gateway_only:
        return gateway_table(args.cycles, args.repeats, args.stages)
    desc = load_robot_description(ROBOT, 3)
    plant = ElasticJointPlant(desc)
    s = plant.state
    _, r = SensorModel(desc, seed=0).sample(0, 0.0, s.q, s.theta, s.dq, s.dtheta, plant.ddq, np.zeros(3), np.zeros(3))
    move = MoveSpec(1, np.deg2rad(30.0), 0.6, 0.2, 1.0)
    rows = []
    designs: dict[str, object] = {}
    for kind, scheduled in KINDS:
        us = {}
        for engine in ("python", "native"):
            ec = EstimationControl(desc, EstimationSettings(1e-3, ControllerSettings(kind), move=move, engine=engine))
            if kind not in designs:  # the same design for both engines (the gain search takes seconds)
                ec.design(desc.q_initial_rad)
                designs[kind] = _twin(ec.controller)  # before a cycle changes its state
            ctrl = _twin(designs[kind])
            if scheduled:
                ctrl = _twin(ctrl, _schedule_around(desc, ctrl))
            ec.set_controller(ctrl)
            ec.step(0, r.theta, r.tau_j, r.acc, tau_applied_prev=np.zeros(3))
            ec.wait_planned()  # the move's INVDYN runs in the planner thread: not part of a cycle
            us[engine] = per_cycle_us(ec, r, args.cycles, args.repeats)
            if engine == "native":
                nat = ec._native
                q, dq = ec.observer.xi[3:6].copy(), np.zeros(3)
                bare_obs = min(nat.time_pinocchio_ns(q, dq, args.cycles) for _ in range(args.repeats)) / 1e3
                gravity = kind == "albu_schaeffer"
                bare = min(nat.time_pinocchio_ns(q, dq, args.cycles, gravity, scheduled)
                           for _ in range(args.repeats)) / 1e3
                # the kernel alone, in the harness, at one reference point of the move: q_d held, so
                # Albu-Schaeffer's g(q_d) is cached: compared with the bare calls without g (the
                # engine is spent after this: last figure of its row)
                x_a, tau_a = ec.reference_at(500)
                kernel = min(nat.time_step_ns(r.theta, r.tau_j, r.acc, x_a, tau_a, args.cycles)
                             for _ in range(args.repeats)) / 1e3
                kernel_bare = min(nat.time_pinocchio_ns(q, dq, args.cycles, False, scheduled)
                                  for _ in range(args.repeats)) / 1e3
        rows.append((f"{kind}{' + schedule (Fig. 7)' if scheduled else ''}", us["python"], us["native"], bare,
                     bare_obs, kernel, kernel / kernel_bare))
    print("observer (12) + controller per cycle, 3 joints (KR15/2), as called from Python "
          f"(best of {args.repeats} x {args.cycles} cycles)")
    print("| controller | python engine us | native engine us | speed-up | native kernel in harness us "
          "| bare Pinocchio C++ us | native / bare | kernel / bare |")
    print("|---|---|---|---|---|---|---|---|")
    for name, py, nat, bare, _, kernel, kernel_ratio in rows:
        print(f"| {name} | {py:.1f} | {nat:.1f} | {py / nat:.1f}x | {kernel:.2f} | {bare:.2f} | {nat / bare:.1f}x "
              f"| {kernel_ratio:.1f}x |")
    print(f"bare calls: (10)'s kinematics (forward kinematics, frame placement and classical acceleration, joint "
          f"and frame Jacobians) {rows[0][4]:.2f} us; Albu-Schaeffer adds g(q_d) per cycle of a move, the "
          f"schedule M(q) every 10th cycle (kernel / bare: against the bare calls without g, the kernel's q_d being "
          f"held). Goals: native <= 15 us and <= 3x bare.")
    print()
    gateway_table(args.cycles, args.repeats)


def _schedule_around(desc, ctrl):
    """A gain schedule of Fig. 7 on 5 inertias over the workspace, k_P and k_D growing as sqrt(m_ii)
    from the design (the design of a schedule by the gain search finds no gains at 30 rad/s for
    every inertia of the KR15/2's joints; the cycle's cost does not depend on the values)."""
    from gateway.control.controllers import GainSchedule, check_albu_schaeffer_gains
    from gateway.control.design import inertia_range

    lo, hi = inertia_range(desc, samples=100)
    grid = np.vstack([np.geomspace(lo[i], hi[i], 5) for i in range(desc.n)])
    f = np.sqrt(grid / grid[:, 2:3])
    gains = np.stack([np.stack([[ctrl.kP[i] * x, ctrl.kD[i] * x, ctrl.kT[i], ctrl.kS[i]] for x in f[i]])
                      for i in range(desc.n)])
    for g in range(grid.shape[1]):
        check_albu_schaeffer_gains(ctrl.K, ctrl.D, *(gains[:, g, j] for j in range(4)), ctrl.alpha)
    return GainSchedule(grid, gains)


def _twin(ctrl, schedule=None):
    """A second controller object with the same design (each engine keeps its own state)."""
    from gateway.control.controllers import AlbuSchaefferController, FullStateController, MotorPD

    if isinstance(ctrl, MotorPD):
        return MotorPD(ctrl.kp, ctrl.kd, ctrl.joints)
    if isinstance(ctrl, FullStateController):
        return FullStateController(ctrl.k_rows, ctrl.joints)
    assert isinstance(ctrl, AlbuSchaefferController)
    return AlbuSchaefferController(ctrl.model, ctrl.K, ctrl.kP, ctrl.kD, ctrl.kT, ctrl.kS, ctrl.torque_source,
                                   schedule=schedule or ctrl.schedule, alpha=ctrl.alpha, D=ctrl.D)


if __name__ == "__main__":
    main()
