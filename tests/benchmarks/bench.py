"""Benchmarks that print figures (not tests): run `python tests/benchmarks/bench.py [--seconds S]`.

- plant + sensors real-time factor, 3 and 6 joints, at 1 kHz with the default substeps
- observer (12) + each controller: cost per cycle, and its ratio to the Pinocchio calls it cannot avoid
- decode throughput against the 1 Mbit/s worst-case frame rate (about 7,400 frames/s)
- gateway receive-to-send latency on the in-process bus, and a bare python-can echo loop, same run
"""

from __future__ import annotations

import argparse
import threading
import time
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pinocchio as pin

from drivers.busload import classical_frame_bits_worst
from drivers.codec import FrameDatabase
from drivers.frames import MotorPosition
from robot_model.accelerometer import AccelerometerKinematics
from robot_model.description import load_robot_description
from gateway.runtime.update import EstimationControl, EstimationSettings
from gateway.control.design import ControllerSettings
from gateway.control.moves import MoveSpec
from virtual_robot.plant import ElasticJointPlant, joint_torque
from virtual_robot.sensors import SensorModel

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
ROBOT = CONFIGS / "robots" / "kr15_2.yaml"


def bench_plant(joints: int, cycles: int, substeps: int) -> float:
    desc = load_robot_description(ROBOT, joints)
    plant = ElasticJointPlant(desc, substeps=substeps)
    sensors = SensorModel(desc, seed=0)
    tau = np.zeros(joints)
    t0 = time.perf_counter()
    for k in range(cycles):
        s = plant.state
        tj = joint_torque(desc.K, desc.D, s.q, s.theta, s.dq, s.dtheta)
        sensors.sample(k, s.t_s, s.q, s.theta, s.dq, s.dtheta, plant.ddq, tj, plant.tau_m_applied)
        plant.step_cycle(tau)
    dt = time.perf_counter() - t0
    return cycles * 1e-3 / dt


def bench_gateway_math(cycles: int) -> None:
    desc = load_robot_description(ROBOT)
    sensors = SensorModel(desc, seed=0)
    plant = ElasticJointPlant(desc)
    s = plant.state
    _, r = sensors.sample(0, 0.0, s.q, s.theta, s.dq, s.dtheta, plant.ddq, np.zeros(3), np.zeros(3))
    model, f = desc.model, desc.accel_frame_id
    data = model.createData()
    zero = np.zeros(model.nv)
    t0 = time.perf_counter()
    for _ in range(cycles):  # what (12) cannot avoid, bare: kinematics, frame acceleration and Jacobian, gravity
        pin.forwardKinematics(model, data, s.q, s.dq, zero)
        pin.updateFramePlacement(model, data, f)
        pin.getFrameClassicalAcceleration(model, data, f, pin.LOCAL)
        pin.computeJointJacobians(model, data)
        pin.getFrameJacobian(model, data, f, pin.LOCAL)
        pin.computeGeneralizedGravity(model, data, s.q)
    pin_us = (time.perf_counter() - t0) / cycles * 1e6
    kin = AccelerometerKinematics(model, f)
    t0 = time.perf_counter()
    for _ in range(cycles):  # the same as (10) needs them: T_A, W_A with the sensor rotation, and g
        kin.jacobians(s.q, s.dq)
        pin.computeGeneralizedGravity(model, kin.data, s.q)
    ta_us = (time.perf_counter() - t0) / cycles * 1e6
    print(f"pinocchio floor: bare calls {pin_us:.1f} us/cycle; as T_A, W_A (10) and g {ta_us:.1f} us/cycle")
    for kind in ("full_state", "motor_pd", "albu_schaeffer"):
        ec = EstimationControl(desc, EstimationSettings(1e-3, ControllerSettings(kind), move=MoveSpec(1, 0.5, 0.6, 0.2, 1.0)))
        zero = np.zeros(3)  # the robot is held: constant measurements, no applied torque
        ec.step(0, r.theta, r.tau_j, r.acc, tau_applied_prev=zero)
        ec.wait_planned()  # the move's INVDYN runs in the planner thread: not part of a cycle
        t0 = time.perf_counter()
        for k in range(1, cycles + 1):
            ec.step(k, r.theta, r.tau_j, r.acc, tau_applied_prev=zero)
        us = (time.perf_counter() - t0) / cycles * 1e6
        print(f"observer (12) + {kind:<15}: {us:6.1f} us/cycle, {us / pin_us:4.1f}x the bare Pinocchio calls, "
              f"{us / ta_us:4.1f}x T_A, W_A and g")


def bench_decode(n: int) -> None:
    db = FrameDatabase()
    cid, data = db.encode(MotorPosition(3, (0.1, 0.2, 0.3)))
    t0 = time.perf_counter()
    for _ in range(n):
        db.decode(cid, data)
    rate = n / (time.perf_counter() - t0)
    limit = 1e6 / classical_frame_bits_worst(8)
    print(f"decode: {rate:,.0f} frames/s = {rate / limit:.1f}x the 1 Mbit/s worst-case limit ({limit:,.0f} frames/s)")


def bench_echo(seconds: float) -> np.ndarray:
    """A bare python-can echo on the in-process bus: the floor for receive-to-send latency."""
    a = can.Bus(interface="virtual", channel="bench-echo")
    b = can.Bus(interface="virtual", channel="bench-echo")
    stop = threading.Event()

    def echo() -> None:
        while not stop.is_set():
            m = b.recv(0.01)
            if m is not None:
                b.send(can.Message(arbitration_id=0x90, data=m.data, is_extended_id=False))

    t = threading.Thread(target=echo, daemon=True)
    t.start()
    lat = []
    t_end = time.perf_counter() + seconds
    next_t = time.perf_counter()
    while time.perf_counter() < t_end:
        t0 = time.perf_counter()
        a.send(can.Message(arbitration_id=0x80, data=b"\x00" * 4, is_extended_id=False))
        m = a.recv(0.1)
        if m is not None:
            lat.append((time.perf_counter() - t0) * 1e6)
        next_t += 1e-3
        time.sleep(max(0.0, next_t - time.perf_counter()))
    stop.set()
    t.join()
    a.shutdown()
    b.shutdown()
    return np.asarray(lat)


def robot_frames_at_rest(cycles: int) -> list[list[can.Message]]:
    """The virtual robot's own frames (SYNC, sensors, status; counters and CRC) for ``cycles``
    cycles of its plant held at rest, the sensor noise fresh every cycle: made before the clock
    starts, so the stand-in robot that sends them costs the gateway's process no more than the
    echo's sender does."""
    from drivers.codec import FrameDatabase
    from virtual_robot.config import load_robot_config
    from virtual_robot.faults import FaultInjector
    from virtual_robot.node import RobotNode

    rc = load_robot_config(CONFIGS / "robot.yaml")
    bus = can.Bus(interface="virtual", channel="bench-frames")
    node = RobotNode(rc.description, bus, FrameDatabase(), rc.bus.bus_layout, rc.node, FaultInjector([]), None)
    out = []
    for k in range(cycles):
        _, readings = node.sample(k)
        out.append(node.cycle_messages(k, readings))
    bus.shutdown()
    return out


def bench_gateway_on_time(seconds: float, log_mcap: bool) -> dict[str, float]:
    """The gateway in its thread on the in-process bus, a stand-in robot in this one sending each
    cycle's frames at 1 kHz and timing the command's return (as the echo is timed)."""
    import tempfile

    from drivers.bus import open_bus
    from drivers.frames import ALIVE_MODULO, TorqueCommand
    from drivers.codec import FrameDatabase
    from gateway.config import load_gateway_config
    from gateway.sinks.mcap_client import McapLog
    from gateway.runtime.gateway import Gateway, gateway_metadata

    cycles = int(seconds * 1000)
    frames = robot_frames_at_rest(cycles)
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    channel = f"bench-gw-{int(log_mcap)}"
    robot_bus = can.Bus(interface="virtual", channel=channel)
    db = FrameDatabase()
    gw_bus = open_bus(replace(gc.bus, channel=channel), db.received_by("GATEWAY", gc.bus.bus_layout))
    tmp = tempfile.TemporaryDirectory()
    mcap = McapLog(Path(tmp.name) / "bench.mcap", metadata=gateway_metadata(gc)) if log_mcap else None
    gw = Gateway(gc, gw_bus, db, mcap, None)
    stop = threading.Event()
    t = threading.Thread(target=gw.run, args=(stop.is_set,), name="gateway", daemon=True)
    t.start()
    cmd_id = db.frame_id(TorqueCommand)
    time.sleep(0.2)  # the gateway's hello heartbeat
    while robot_bus.recv(0) is not None:
        pass
    rtt, missed, late = [], 0, 0
    next_t = time.perf_counter()
    for k, msgs in enumerate(frames):
        while robot_bus.recv(0) is not None:  # what came after its cycle ended (counted as missed)
            pass
        t0 = time.perf_counter()
        for m in msgs:
            robot_bus.send(m)
        deadline = next_t + 1e-3
        while True:  # the command of this cycle, or the cycle is over
            m = robot_bus.recv(max(0.0, deadline - time.perf_counter()))
            if m is None:
                missed += 1
                break
            if m.arbitration_id == cmd_id and db.decode(m.arbitration_id, m.data).alive == k % ALIVE_MODULO:
                rtt.append((time.perf_counter() - t0) * 1e6)
                break
        next_t = deadline
        slack = next_t - time.perf_counter()
        if slack > 0:
            time.sleep(slack)
        else:
            late += 1  # the stand-in robot itself fell behind: start the next cycle now
            next_t = time.perf_counter()
    stop.set()
    t.join(5)
    if mcap is not None:
        mcap.close()
    robot_bus.shutdown()
    gw_bus.shutdown()
    tmp.cleanup()
    s = gw.stats.summary()
    steady = np.asarray(gw.stats.latency_us)[1000:]  # after the first second: the first cycle plans the move
    s.update(steady_p50=float(np.percentile(steady, 50)), steady_p99=float(np.percentile(steady, 99)),
             steady_max=float(steady.max()), steady_overruns=int(np.sum(steady > 1000.0)), steady_cycles=len(steady))
    r = np.asarray(rtt[1000:])
    return {**s, "rtt_p50": float(np.percentile(r, 50)), "rtt_p99": float(np.percentile(r, 99)),
            "rtt_max": float(r.max()), "missed": missed, "robot_late": late,
            "logged": sum(mcap.count.values()) if mcap else 0, "dropped": mcap.dropped if mcap else 0}


def cpu_times() -> tuple[int, int] | None:
    """(steal, total) jiffies of all CPUs from /proc/stat (Linux), to say how much of a run the
    hypervisor took away: on a shared virtual machine that, not the code, sets the worst cycles."""
    try:
        fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    return (fields[7] if len(fields) > 7 else 0), sum(fields)


def steal_percent(before: tuple[int, int] | None) -> str:
    after = cpu_times()
    if before is None or after is None or after[1] == before[1]:
        return "steal n/a"
    return f"CPU steal {100.0 * (after[0] - before[0]) / (after[1] - before[1]):.1f} %"


def bench_latency(seconds: float) -> None:
    t_cpu = cpu_times()
    echo = bench_echo(min(seconds, 10.0))
    e99 = float(np.percentile(echo, 99))
    print(f"bare python-can echo: p50 {np.percentile(echo, 50):.0f} us, p99 {e99:.0f} us, max {echo.max():.0f} us; "
          f"round trips over 1 ms: {int(np.sum(echo > 1000.0))} of {len(echo)} (the machine's own deadline misses); "
          f"{steal_percent(t_cpu)}")
    for log_mcap in (False, True):
        t_cpu = cpu_times()
        s = bench_gateway_on_time(seconds, log_mcap)
        steal = steal_percent(t_cpu)
        print(f"gateway at 1 kHz for {seconds:g} s ({'MCAP log on' if log_mcap else 'no sinks'}): "
              f"SYNC-to-command latency p50 {s['latency_us_p50']:.0f} us, p99 {s['latency_us_p99']:.0f} us, "
              f"max {s['latency_us_max']:.0f} us; compute p50 {s['compute_us_p50']:.0f} us, p99 {s['compute_us_p99']:.0f} us; "
              f"overruns {s['overruns']} of {s['cycles']} cycles; {steal} (frames made before the clock included)")
        print(f"  after the first second: latency p50 {s['steady_p50']:.0f} us, p99 {s['steady_p99']:.0f} us, max "
              f"{s['steady_max']:.0f} us, overruns {s['steady_overruns']} of {s['steady_cycles']}; "
              f"p99 / (2 x echo p99 + 100 us) = {s['steady_p99'] / (2 * e99 + 100):.2f}")
        print(f"  round trip at the robot (after 1 s): p50 {s['rtt_p50']:.0f} us, p99 {s['rtt_p99']:.0f} us, max "
              f"{s['rtt_max']:.0f} us; commands missed {s['missed']} (whole run); "
              f"p99 / (2 x echo p99 + 100 us) = {s['rtt_p99'] / (2 * e99 + 100):.2f}"
              + (f"; MCAP messages {s['logged']}, dropped {s['dropped']}" if log_mcap else ""))


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seconds", type=float, default=60.0, help="length of each real-time latency run")
    a = p.parse_args()
    n = 2000
    for joints, sub in ((3, 2), (6, 2)):
        print(f"plant + sensors, {joints} joints, {sub} substeps: {bench_plant(joints, n, sub):.1f}x real time")
    bench_gateway_math(2000)
    bench_decode(100_000)
    bench_latency(a.seconds)


if __name__ == "__main__":
    main()
