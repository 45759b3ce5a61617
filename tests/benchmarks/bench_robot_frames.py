"""The robot's per-cycle frame work in one process (not a test; prints figures):
`python tests/benchmarks/bench_robot_frames.py [--cycles N]`.

6 joints on the FD layout, no faults, a python-can virtual bus (its send keeps nothing: the reused
Message path) and nobody listening: per cycle, the sensors' sample and the encode + send of the cycle's
frames (SYNC, FD_SENSORS, STATUS every 10th), with the reference FrameDatabase, the generated codec
(drivers/fast_frames.py) with its Python packers, and the same with drivers._native's FramePacker (the
default where built: drivers/native/frame_pack.cpp), interleaved in blocks in one run; and the decode of
one FD command. A last table: each packer alone per call, generated Python against native.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import can
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from drivers.fast_frames import FastFrames  # noqa: E402
from drivers.codec import FrameDatabase  # noqa: E402
from drivers.frames import Accel, FdSensors, FdTorqueCommand, JointTorque, MotorPosition, Sync, TorqueCommand  # noqa: E402
from drivers.schedule import FD  # noqa: E402
from robot_model.description import load_robot_description  # noqa: E402
from virtual_robot.node import NodeConfig, RobotNode  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--cycles", type=int, default=20000)
    a = p.parse_args()
    desc = load_robot_description(ROOT / "configs" / "robots" / "kr15_2.yaml", 6)
    bus = can.Bus(interface="virtual", channel="bench-robot-frames", receive_own_messages=False)
    codecs = ("reference codec", "generated, Python packers", "generated, native packers")
    nodes = {}
    for name in codecs:
        db = FrameDatabase()  # each its own FastFrames (FastFrames.of keeps one per database)
        db.__dict__["_fast_frames"] = FastFrames(db, native=name.endswith("native packers"))
        nodes[name] = RobotNode(desc, bus, db, FD, NodeConfig(lockstep=True), reference_codec=name == codecs[0])
    if not nodes[codecs[2]]._frames.native:
        raise SystemExit("drivers._native not built: run .ci/setup")
    cmd = db.encode(FdTorqueCommand(3, (1.5, -2.0, 0.25, 7.0, -0.5, 3.0), True))
    msg = can.Message(arbitration_id=cmd[0], data=cmd[1], is_fd=True)
    per = {ref: {"sample": [], "encode + send": [], "command decode": []} for ref in nodes}
    block = 500
    try:
        for b in range(0, a.cycles, block):
            for ref, node in nodes.items():
                t_s = t_e = t_d = 0
                for k in range(b, b + block):
                    t0 = time.perf_counter_ns()
                    _, r = node.sample(k)
                    t1 = time.perf_counter_ns()
                    node._send_cycle_frames(k, r)
                    t2 = time.perf_counter_ns()
                    node._handle(msg, 3)
                    t3 = time.perf_counter_ns()
                    t_s += t1 - t0
                    t_e += t2 - t1
                    t_d += t3 - t2
                per[ref]["sample"].append(t_s / block / 1e3)
                per[ref]["encode + send"].append(t_e / block / 1e3)
                per[ref]["command decode"].append(t_d / block / 1e3)
    finally:
        bus.shutdown()
    print(f"robot frame work per cycle, 6 joints, FD layout, no faults, {a.cycles} cycles each, us "
          f"(median over blocks of {block} cycles, interleaved)")
    print("| stage | " + " | ".join(codecs) + " | reference / native | Python / native packers |")
    print("|---|---|---|---|---|---|")
    for stage in per[codecs[0]]:
        m = [float(np.median(per[c][stage])) for c in codecs]
        print(f"| {stage} | {m[0]:.2f} | {m[1]:.2f} | {m[2]:.2f} | {m[0] / m[2]:.2f} | {m[1] / m[2]:.2f} |")
    packer_table(FastFrames(FrameDatabase()))


def packer_table(fast: FastFrames) -> None:
    """Each per-cycle frame's packer alone, per call (best of 7 blocks of 20,000 calls, interleaved)."""
    calls = [(Sync, (5, 12345, True, False)),
             (FdSensors, (3, (0.1, -0.2, 1.5, -3.0, 100.0, -2000.0), (1.0, -2.0, 300.5, -3276.8, 0.0, 3276.7),
                          (1.2, -9.8004, 39.3))),
             (MotorPosition, (7, (0.012345, 0.1, 0.131071))), (JointTorque, (15, (100.25, -512.5, 0.0))),
             (Accel, (0, (0.0048, -9.8112, 39.0))), (TorqueCommand, (9, (250.0, -1000.0, 2047.75), True)),
             (FdTorqueCommand, (1, (1.0, 2.0, -3.0, 1000.0, -2000.0, 0.1), False))]
    print("each packer alone, us per call (best of 7 blocks of 20,000 calls, interleaved)")
    print("| frame | generated Python packer | native FramePacker | ratio |")
    print("|---|---|---|---|")
    n = 20000
    for cls, args in calls:
        py, nat = fast.python_packers[cls], fast.packers[cls]
        assert py(*args) == nat(*args)
        best = {py: float("inf"), nat: float("inf")}
        for _ in range(7):
            for fn in (py, nat):
                t0 = time.perf_counter_ns()
                for _ in range(n):
                    fn(*args)
                best[fn] = min(best[fn], (time.perf_counter_ns() - t0) / n / 1e3)
        print(f"| {cls.NAME} | {best[py]:.2f} | {best[nat]:.2f} | {best[py] / best[nat]:.1f} |")


if __name__ == "__main__":
    main()
