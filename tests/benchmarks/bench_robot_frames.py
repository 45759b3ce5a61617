"""The robot's per-cycle frame work in one process (not a test; prints figures):
`python tests/benchmarks/bench_robot_frames.py [--cycles N]`.

6 joints on the FD layout, no faults, a python-can virtual bus (its send keeps nothing: the reused
Message path) and nobody listening: per cycle, the sensors' sample and the encode + send of the cycle's
frames (SYNC, FD_SENSORS, STATUS every 10th), with the generated codec (drivers/fast_frames.py) and with
the reference FrameDatabase, interleaved in blocks in one run; and the decode of one FD command.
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

from drivers.frames import FD, FdTorqueCommand, FrameDatabase  # noqa: E402
from drivers.robot_description import load_robot_description  # noqa: E402
from virtual_robot.node import NodeConfig, RobotNode  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--cycles", type=int, default=20000)
    a = p.parse_args()
    desc = load_robot_description(ROOT / "configs" / "robots" / "kr15_2.yaml", 6)
    db = FrameDatabase()
    bus = can.Bus(interface="virtual", channel="bench-robot-frames", receive_own_messages=False)
    nodes = {ref: RobotNode(desc, bus, db, FD, NodeConfig(lockstep=True), reference_codec=ref) for ref in (False, True)}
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
    print("| stage | reference codec | generated codec | ratio |")
    print("|---|---|---|---|")
    for stage in per[False]:
        ref, fast = float(np.median(per[True][stage])), float(np.median(per[False][stage]))
        print(f"| {stage} | {ref:.2f} | {fast:.2f} | {ref / fast:.2f} |")


if __name__ == "__main__":
    main()
