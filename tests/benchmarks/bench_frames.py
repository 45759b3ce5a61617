"""Benchmark that prints figures (not a test): `python tests/benchmarks/bench_frames.py [--cycles N]`.

The gateway's frame path in one process, no bus: the reference codec (drivers/frames.py,
``FrameDatabase.decode``/``encode``) against the generated per-ID codec (drivers/fast_frames.py) that
the gateway runs, which returns the same frames and bytes (tests/unit/test_fast_frames.py). Rows:

- decode, per frame: each frame the gateway receives on either layout, from a python-can Message's
  bytearray to the typed frame (the reference gets ``bytes(data)``, as the assembler gave it);
- encode, per frame: the torque command of each layout (reference ``encode`` of the frame; fast:
  ``encode`` of the same frame, and ``pack`` from its fields without building the frame);
- assembly, per cycle: ``feed`` of every frame of ``--cycles`` cycles (classical: SYNC, MOTOR_POS,
  JOINT_TORQUE, ACCEL, with STATUS and MOTOR_ABS on their slots; FD: SYNC, FD_SENSORS, STATUS):
  ``CycleAssembler`` with the reference decoder (``fast_decode=False``), with the fast one (what the
  python engine runs), and ``NativeCycleAssembler`` (gateway/native/assembler.hpp: what the native
  engine runs; the same samples, tests/parity/test_native_assembler.py), each building its Samples.

Each figure is the best of ``--repeats`` runs (the least disturbed by other load), the codecs
interleaved run by run; each ratio is between two figures of the same run (the per-frame rows:
reference / fast; the assembly rows: reference / fast and fast / native). One core, CPython 3.11.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Callable

import can

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from drivers.fast_frames import FastFrames  # noqa: E402
from drivers.codec import FrameDatabase  # noqa: E402
from drivers.frames import (  # noqa: E402
    Accel, FdSensors, FdTorqueCommand, JointTorque, MotorAbsolute, MotorPosition, RobotFault, RobotMode, RobotStatus,
    Sync, TorqueCommand, WatchdogState,
)
from drivers.schedule import CLASSICAL, FD  # noqa: E402
from drivers.motor_wire import ABS_PERIOD_CYCLES, ABS_PHASES # noqa: E402
from gateway.runtime.assembler import CycleAssembler # noqa: E402

try:
    from gateway.runtime.native_assembler import NativeCycleAssembler  # noqa: E402
except ImportError:  # gateway._native not built: the native column is left out
    NativeCycleAssembler = None  # type: ignore[assignment,misc]


def best_us(fn: Callable[[], object], number: int, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t0) / number)
    return best * 1e6


def cycle_messages(db: FrameDatabase, fd: bool, cycles: int) -> list[can.Message]:
    """The robot's frames of ``cycles`` cycles, in the robot's order, as python-can hands them over."""
    out: list[can.Message] = []

    def put(frame: object, t: float) -> None:
        cid, data = db.encode(frame)
        out.append(can.Message(timestamp=t, arbitration_id=cid, data=bytearray(data), is_extended_id=False,
                               is_fd=db.codecs_by_id[cid].is_fd, bitrate_switch=db.codecs_by_id[cid].is_fd))

    status = RobotStatus(0, RobotMode.RUNNING, RobotFault.NONE, WatchdogState.ARMED)
    for k in range(cycles):
        t, a = k * 1e-3, k % 16
        theta = tuple(0.3 + 1e-4 * k * (j + 1) for j in range(6 if fd else 3))
        if k == 0 and not fd:  # the robot's start-up reference, before SYNC 0
            for j in range(3):
                put(MotorAbsolute.of(0, j + 1, theta[j]), t)
        put(Sync(a, k % 65536, True, True), t)
        if fd:
            put(FdSensors(a, theta, (1.0,) * 6, (0.1, 9.8, 0.2)), t)
        else:
            put(MotorPosition(a, theta), t)
            put(JointTorque(a, (1.0, 2.0, 3.0)), t)
            put(Accel(a, (0.1, 9.8, 0.2)), t)
            if k % ABS_PERIOD_CYCLES in ABS_PHASES:
                j = ABS_PHASES.index(k % ABS_PERIOD_CYCLES)
                put(MotorAbsolute.of(a, j + 1, theta[j]), t)
        if k % 10 == 0:
            put(RobotStatus(a, status.mode, status.faults, status.watchdog), t)
    return out


def assembly_us(db: FrameDatabase, fd: bool, msgs: list[can.Message], cycles: int, kind: str) -> tuple[float, int]:
    """Wall time per cycle of feeding every frame (and the samples it closed); kind: reference, fast, native."""
    layout, n = (FD, 6) if fd else (CLASSICAL, 3)
    asm = (NativeCycleAssembler(db, layout, n, timeout_s=1.0) if kind == "native" else
           CycleAssembler(db, layout, n, timeout_s=1.0, fast_decode=kind == "fast"))
    closed = 0
    t0 = time.perf_counter()
    for m in msgs:
        closed += len(asm.feed(m, m.timestamp))
    dt = time.perf_counter() - t0
    assert asm.errors.total() == 0, asm.errors
    return dt / cycles * 1e6, closed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--cycles", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--number", type=int, default=20000, help="calls per timed run of the per-frame rows")
    args = ap.parse_args()
    db = FrameDatabase()
    fast = FastFrames(db)
    print(f"frame path, reference (drivers/frames.py) vs generated (drivers/fast_frames.py); best of {args.repeats}, "
          f"load average {os.getloadavg()[0]:.2f}")
    print(f"{'row':44s} {'reference us':>13s} {'fast us':>9s} {'ratio':>7s}")
    samples = [Sync(5, 12345, True, True), MotorPosition(7, (0.012345, 0.1, 0.131071)),
               JointTorque(15, (100.25, -512.5, 0.0)), Accel(0, (0.0048, -9.8112, 39.0)),
               MotorAbsolute(12, 2, -1.253376),
               RobotStatus(2, RobotMode.RUNNING, RobotFault.NONE, WatchdogState.ARMED),
               FdSensors(3, (0.1, -0.2, 1.5, -3.0, 100.0, -2000.0), (1.0, -2.0, 300.5, -3276.8, 0.0, 3276.7),
                         (1.2, -9.8004, 39.3))]
    for frame in samples:
        cid, data = db.encode(frame)
        ba = bytearray(data)
        ref = fst = float("inf")
        for _ in range(args.repeats):  # interleaved
            ref = min(ref, best_us(lambda: db.decode(cid, bytes(ba)), args.number, 1))
            fst = min(fst, best_us(lambda: fast.decode(cid, ba), args.number, 1))
        print(f"{'decode ' + frame.NAME:44s} {ref:13.2f} {fst:9.2f} {ref / fst:7.1f}")
    for cmd in (TorqueCommand(9, (250.0, -1000.0, 2047.75), True),
                FdTorqueCommand(1, (1.0, 2.0, -3.0, 1000.0, -2000.0, 0.1), False)):
        pack = fast.packers[type(cmd)]
        ref = enc = pk = float("inf")
        for _ in range(args.repeats):
            ref = min(ref, best_us(lambda: db.encode(cmd), args.number, 1))
            enc = min(enc, best_us(lambda: fast.encode(cmd), args.number, 1))
            pk = min(pk, best_us(lambda: pack(cmd.alive, cmd.tau_m_nm, cmd.enable), args.number, 1))
        print(f"{'encode ' + cmd.NAME + ' (frame)':44s} {ref:13.2f} {enc:9.2f} {ref / enc:7.1f}")
        print(f"{'encode ' + cmd.NAME + ' (pack from fields)':44s} {ref:13.2f} {pk:9.2f} {ref / pk:7.1f}")
    kinds = ("reference", "fast", "native") if NativeCycleAssembler is not None else ("reference", "fast")
    print(f"{'row':44s} {'reference us':>13s} {'fast us':>9s} {'ratio':>7s} {'native us':>10s} {'fast/native':>12s}")
    for fd in (False, True):
        msgs = cycle_messages(db, fd, args.cycles)
        best = dict.fromkeys(kinds, float("inf"))
        for _ in range(args.repeats):  # interleaved
            closed = set()
            for kind in kinds:
                us, n_closed = assembly_us(db, fd, msgs, args.cycles, kind)
                best[kind] = min(best[kind], us)
                closed.add(n_closed)
            assert len(closed) == 1, closed
        ref, fst = best["reference"], best["fast"]
        name = f"assembly per cycle, {'FD' if fd else 'classical'} ({len(msgs) / args.cycles:.1f} frames)"
        nat = (f" {best['native']:10.2f} {fst / best['native']:12.1f}" if "native" in best
               else " (gateway._native not built)")
        print(f"{name:44s} {ref:13.2f} {fst:9.2f} {ref / fst:7.1f}{nat}")


if __name__ == "__main__":
    main()
