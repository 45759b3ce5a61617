"""Frames in, one sample per robot cycle out: counters and CRC checked; late, missing, repeated and
out-of-order frames detected and counted (never silently used).

Classical layout: ROBOT_MOTOR_POS carries the positions modulo 0.131072 rad; they are unwrapped here
(drivers/motor_wire.py) once ROBOT_MOTOR_ABS referenced every observed joint. Until then a sample
has no theta and says POSITION_UNREFERENCED (not a missing frame): the runtime neither estimates nor
arms. An absolute frame that disagrees with the unwrapped position is a counted frame error
(``abs_mismatch``); a second one in a row for a joint, or a gap past the unwrap bridge, loses that
joint's position: its samples miss theta (MISSING_POSITION), and the stale rule faults.

The robot's ROBOT_SYNC opens cycle k; the sensor frames of cycle k carry alive = k mod 16. A
cycle's sample is complete when all sensor frames of the layout arrived; it is closed incomplete
(with the missing frames flagged) when the next SYNC arrives or ``timeout_s`` after its SYNC.

CycleAssembler is the readable reference and the python engine's assembler; the native engine runs
gateway.runtime.native_assembler.NativeCycleAssembler (this per-frame path in C++), tested against it frame
by frame (tests/parity/test_native_assembler.py): a change here is a change there.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import can
import numpy as np

from drivers.errors import CrcError, FrameError, FrameLengthError, UnknownFrameError
from drivers.fast_frames import FastFrames
from drivers.frames import (
    ALIVE_MODULO, Accel, FdSensors, JointTorque, MotorAbsolute, MotorPosition, RobotFault, RobotStatus, Sync,
)
from drivers.codec import FrameDatabase
from drivers.schedule import Layout
from drivers.motor_wire import COARSE_LSB_RAD, THETA_LSB_RAD, MotorUnwrapper


class SampleFlag(enum.IntFlag):
    OK = 0
    MISSING_POSITION = 1
    MISSING_TORQUE = 2
    MISSING_ACCEL = 4
    LATE_FRAME = 8  # a frame of an earlier cycle arrived in this one (rejected)
    REPEATED_FRAME = 16  # the same frame twice in one cycle (second rejected)
    BAD_FRAME = 32  # CRC, length or unknown ID (rejected)
    CYCLE_JUMP = 64  # SYNC counter skipped cycles
    TIMEOUT = 128  # closed by the timeout, not by completion
    ROBOT_FAULT = 256  # the robot's last ROBOT_STATUS reported fault bits (RobotFault)
    ACCEL_SATURATED = 512  # ... among them ACCEL_SATURATED: the accelerometer reading is not to be used
    POSITION_UNREFERENCED = 1024  # classical layout: no absolute frame has referenced every joint yet


# the flags the per-frame path tests as plain ints: an IntFlag operation is a Python-level call
_FAULT_BITS_ACCEL = int(RobotFault.ACCEL_SATURATED)
_UNREFERENCED = int(SampleFlag.POSITION_UNREFERENCED)
RESYNC_RUN = 20  # rejected SYNCs counting up by 1 among themselves: the robot restarted, follow it
MISSING = SampleFlag.MISSING_POSITION | SampleFlag.MISSING_TORQUE | SampleFlag.MISSING_ACCEL


@dataclass
class Sample:
    cycle: int  # unwrapped robot cycle counter
    t_sync_s: float
    theta: np.ndarray | None = None
    tau_j: np.ndarray | None = None
    acc: np.ndarray | None = None
    flags: SampleFlag = SampleFlag.OK
    t_complete_s: float = 0.0
    # the robot's report in this cycle's SYNC about cycle k-1: it applied its held command (not
    # zero), and that held command is the one for k-1 (it arrived in time)
    prev_applied: bool = False
    prev_fresh: bool = False


@dataclass
class FrameErrorCounts:
    bad_crc: int = 0
    bad_length: int = 0
    unknown_id: int = 0
    late: int = 0
    repeated: int = 0
    missing: int = 0
    cycle_jumps: int = 0  # SYNC counter advanced by more than 1, within the allowed gap (accepted)
    invalid: int = 0
    bad_flags: int = 0  # extended, FD or remote flag not as the DBC says
    sync_rejected: int = 0  # SYNC repeated, gone back (a restart) or jumped past the allowed gap
    foreign: int = 0  # a frame with one of the gateway's own IDs that the gateway did not send
    abs_mismatch: int = 0  # ROBOT_MOTOR_ABS disagrees with the unwrapped ROBOT_MOTOR_POS (or with its own low bits)

    def total(self) -> int:
        return sum(vars(self).values())

    def breakdown(self) -> str:
        """The nonzero kinds, e.g. "late 5, missing 3" (empty where there are none): the summary line's
        reader wants the kind, not only the sum."""
        return ", ".join(f"{name} {count}" for name, count in vars(self).items() if count)


@dataclass
class CycleAssembler:
    db: FrameDatabase
    layout: Layout
    joints: int
    timeout_s: float = 0.0005
    max_sync_gap: int = 1  # a SYNC counter may advance by 1..max_sync_gap (above 1: flagged CYCLE_JUMP)
    errors: FrameErrorCounts = field(default_factory=FrameErrorCounts)
    robot_status: RobotStatus | None = None
    # decode with the per-ID generated decoders (drivers.fast_frames: the reference's frames and errors,
    # tests/unit/test_fast_frames.py); False: FrameDatabase.decode itself (the benchmark's comparison)
    fast_decode: bool = True

    def __post_init__(self) -> None:
        self._decode = FastFrames.of(self.db).decode if self.fast_decode else (
            lambda cid, data: self.db.decode(cid, bytes(data)))
        # the per-ID generated decoders themselves (FastFrames.decode's own look-up, without its call);
        # an ID without one, and every ID with fast_decode off, goes to _decode
        self._decoders = FastFrames.of(self.db).decoders if self.fast_decode else {}
        # (extended, FD) of each ID as the DBC says: a frame flagged otherwise is not ours
        self._frame_kinds = {cid: (c.is_extended, c.is_fd) for cid, c in self.db.codecs_by_id.items()}
        self._sync_id = self.db.frame_id(Sync)
        self._status_id = self.db.frame_id(RobotStatus)
        sensor_types = [FdSensors] if self.layout.fd else [MotorPosition, JointTorque, Accel]
        self._sensor_ids = {self.db.frame_id(t): t for t in sensor_types}
        # each sensor frame's store, by ID (the frame's type follows from its ID: no isinstance chain per frame)
        store_of = {MotorPosition: self._store_position, JointTorque: self._store_torque, Accel: self._store_accel,
                    FdSensors: self._store_fd}
        self._stores = {cid: store_of[t] for cid, t in self._sensor_ids.items()}
        self._own_ids = {self.db.codecs_by_name[n].frame_id for n in self.layout.gateway_cycle_frames}
        self._own_ids.add(self.db.codecs_by_name["GW_HEARTBEAT"].frame_id)
        # classical: positions arrive modulo a wrap and are unwrapped; FD: absolute 32-bit positions
        self._abs_id = None if self.layout.fd else self.db.frame_id(MotorAbsolute)
        self.unwrapper = None if self.layout.fd else MotorUnwrapper(self.joints)
        self.last_position_loss = ""
        self._pending_flags = SampleFlag.OK
        # absolute frames that came before their cycle's position frame (the robot's start-up reference)
        self._pending_abs: dict[int, MotorAbsolute] = {}
        self.current: Sample | None = None
        self._got: set[int] = set()
        self._last_cycle16: int | None = None
        self._cycle = -1
        self.sync_rejects_in_row = 0  # consecutive rejected SYNCs: the runtime faults when it persists
        self.last_sync_rejection = ""
        self.last_rejected_alive: int | None = None  # the runtime answers it with the safe command in FAULT
        self._rejected_run: tuple[int, int] | None = None  # (last rejected counter, consistent run length)
        # int(robot_status.faults) of the last ROBOT_STATUS (0: none yet)
        self._robot_fault_bits = int(self.robot_status.faults) if self.robot_status is not None else 0

    def feed(self, msg: can.Message, t_s: float) -> list[Sample]:
        """One received frame; returns the samples it closed (0, 1 or 2)."""
        cid = msg.arbitration_id
        if cid in self._own_ids:
            return []  # our own IDs: the runtime tells its own echoes from a second master's frames
        kind = self._frame_kinds.get(cid)
        if kind is not None and (msg.is_remote_frame or (bool(msg.is_extended_id), bool(msg.is_fd)) != kind):
            self.errors.bad_flags += 1  # e.g. an extended 0x080 is not our SYNC
            self._flag(SampleFlag.BAD_FRAME)
            return []
        try:
            dec = self._decoders.get(cid)
            frame = dec(msg.data) if dec is not None else self._decode(cid, msg.data)
        except CrcError:
            self.errors.bad_crc += 1
            self._flag(SampleFlag.BAD_FRAME)
            return []
        except FrameLengthError:
            self.errors.bad_length += 1
            self._flag(SampleFlag.BAD_FRAME)
            return []
        except UnknownFrameError:
            self.errors.unknown_id += 1
            return []
        except FrameError:
            self.errors.invalid += 1
            self._flag(SampleFlag.BAD_FRAME)
            return []
        # the IDs of SYNC, STATUS, ABS and the sensor frames are distinct: the sensor frames, the most
        # of a cycle's frames, are looked at first
        store = self._stores.get(cid)
        if store is not None:
            cur = self.current
            if cur is None or frame.alive != cur.cycle % ALIVE_MODULO:  # type: ignore[union-attr]
                self.errors.late += 1
                self._flag(SampleFlag.LATE_FRAME)
                return []
            got = self._got
            if cid in got:
                self.errors.repeated += 1
                cur.flags |= SampleFlag.REPEATED_FRAME
                return []
            got.add(cid)
            store(cur, frame)
            if len(got) == len(self._stores):
                return [self._close(t_s)]
            return []
        out: list[Sample] = []
        if cid == self._sync_id:
            step = self._sync_step(frame)  # type: ignore[arg-type]
            if step is None:
                return out  # rejected: the open cycle stays open (a duplicate is not a new cycle)
            if self.current is not None:
                out.append(self._close(t_s))
            self._open(frame, step, t_s)  # type: ignore[arg-type]
            return out
        if cid == self._status_id:
            self.robot_status = frame  # type: ignore[assignment]
            self._robot_fault_bits = int(frame.faults)  # type: ignore[union-attr]
            return out
        if cid == self._abs_id:
            self._absolute(frame)  # type: ignore[arg-type]
        return out

    def poll(self, t_s: float) -> list[Sample]:
        """Close the open cycle if its timeout has passed."""
        if self.current is not None and t_s - self.current.t_sync_s > self.timeout_s:
            s = self._close(t_s)
            s.flags |= SampleFlag.TIMEOUT
            return [s]
        return []

    def _sync_step(self, sync: Sync) -> int | None:
        """How far this SYNC advances the cycle (1..max_sync_gap), or None: rejected and counted (a
        repeat, a counter gone back, a jump past the gap). A run of rejected SYNCs that count up by 1
        among themselves for ``RESYNC_RUN`` cycles is a robot that restarted: it is followed (the
        runtime has faulted by then), the unwrapped cycle still only goes forward."""
        c16 = sync.cycle
        if self._last_cycle16 is None:
            return 0
        step = (c16 - self._last_cycle16) % 65536
        if 1 <= step <= self.max_sync_gap:
            self.sync_rejects_in_row = 0
            self._rejected_run = None
            return step
        self.errors.sync_rejected += 1
        self.sync_rejects_in_row += 1
        self.last_rejected_alive = sync.alive
        what = "repeated" if step == 0 else f"went from {self._last_cycle16} to {c16}"
        self.last_sync_rejection = f"SYNC counter {what} (allowed: +1..+{self.max_sync_gap})"
        self._flag(SampleFlag.REPEATED_FRAME if step == 0 else SampleFlag.CYCLE_JUMP)
        run = self._rejected_run
        n = run[1] + 1 if run is not None and (c16 - run[0]) % 65536 == 1 else 1
        self._rejected_run = (c16, n)
        if n >= RESYNC_RUN:
            self._rejected_run = None
            self.sync_rejects_in_row = 0
            return (c16 - self._cycle) % 65536 or 65536  # forward to the next cycle with this counter
        return None

    def _open(self, sync: Sync, step: int, t_s: float) -> None:
        c16 = sync.cycle
        flags = SampleFlag.OK
        if self._last_cycle16 is None:
            self._cycle = c16
        else:
            if step > 1:
                self.errors.cycle_jumps += 1
                flags |= SampleFlag.CYCLE_JUMP
            self._cycle += step
        self._last_cycle16 = c16
        pending = self._pending_flags
        self.current = Sample(self._cycle, t_s, flags=flags | pending if pending is not SampleFlag.OK else flags,
                              prev_applied=sync.prev_applied, prev_fresh=sync.prev_fresh)
        self._pending_flags = SampleFlag.OK
        self._got = set()

    def _absolute(self, frame: MotorAbsolute) -> None:
        """ROBOT_MOTOR_ABS, sent after its cycle's sensor frames: checked against (or referencing) the
        position unwrapped from that cycle's ROBOT_MOTOR_POS."""
        u = self.unwrapper
        assert u is not None
        if u.last_cycle is None or u.last_cycle % ALIVE_MODULO != frame.alive:
            self._pending_abs[frame.joint] = frame  # its position frame may still come; else late
            return
        self._check_absolute(u.last_cycle, frame)

    def _check_absolute(self, cycle: int, frame: MotorAbsolute) -> None:
        u = self.unwrapper
        assert u is not None
        coarse = int(round(frame.theta_coarse_rad / COARSE_LSB_RAD))
        if u.feed_abs(cycle, frame.joint, coarse) is False:
            self.errors.abs_mismatch += 1
            lost = frame.joint <= self.joints and u.position[frame.joint - 1] is None and u.ever_referenced
            if lost:
                self.last_position_loss = (f"joint {frame.joint}: ROBOT_MOTOR_ABS disagreed twice in a row with the "
                                           f"unwrapped position")
            if self.current is not None:
                self.current.flags |= SampleFlag.BAD_FRAME
            else:
                self._pending_flags |= SampleFlag.BAD_FRAME

    def _store_position(self, s: Sample, frame: MotorPosition) -> None:
        n = self.joints
        if self.unwrapper is None:
            s.theta = np.asarray(frame.theta_rad[:n])
            return
        lows = [round(t / THETA_LSB_RAD) for t in frame.theta_rad[:n]]  # round() of a float is an int
        if not self.unwrapper.feed_low(s.cycle, lows):
            self.last_position_loss = (f"cycle {s.cycle}: ROBOT_MOTOR_POS gap past the unwrap bridge of "
                                       f"{self.unwrapper.bridge_cycles} cycles")
        pending, self._pending_abs = self._pending_abs, {}
        for ab in pending.values():
            if ab.alive == s.cycle % ALIVE_MODULO:
                self._check_absolute(s.cycle, ab)
            else:
                self.errors.late += 1  # no position frame of its cycle came to compare it with
                s.flags |= SampleFlag.LATE_FRAME
        s.theta = self.unwrapper.theta_rad()
        if s.theta is None and not self.unwrapper.ever_referenced:
            s.flags |= SampleFlag.POSITION_UNREFERENCED

    def _store_torque(self, s: Sample, frame: JointTorque) -> None:
        s.tau_j = np.asarray(frame.tau_j_nm[:self.joints])

    def _store_accel(self, s: Sample, frame: Accel) -> None:
        s.acc = np.asarray(frame.acc_mps2)

    def _store_fd(self, s: Sample, frame: FdSensors) -> None:
        n = self.joints
        s.theta = np.asarray(frame.theta_rad[:n])
        s.tau_j = np.asarray(frame.tau_j_nm[:n])
        s.acc = np.asarray(frame.acc_mps2)

    def _close(self, t_s: float) -> Sample:
        s = self.current
        assert s is not None
        s.t_complete_s = t_s
        if s.theta is None or s.tau_j is None or s.acc is None:
            # a position frame that came before any absolute one: no estimate, no arm, but not a lost frame
            unreferenced = bool(s.flags._value_ & _UNREFERENCED)
            for missing, flag in ((s.theta is None and not unreferenced, SampleFlag.MISSING_POSITION),
                                  (s.tau_j is None, SampleFlag.MISSING_TORQUE), (s.acc is None, SampleFlag.MISSING_ACCEL)):
                if missing:
                    s.flags |= flag
                    self.errors.missing += 1
        # the robot latches a fault bit until its next ROBOT_STATUS (every STATUS_PERIOD_CYCLES):
        # every sample from a status with the bit until one without it is flagged
        faults = self._robot_fault_bits
        if faults:
            s.flags |= SampleFlag.ROBOT_FAULT
            if faults & _FAULT_BITS_ACCEL:
                s.flags |= SampleFlag.ACCEL_SATURATED
        self.current = None
        return s

    def _flag(self, flag: SampleFlag) -> None:
        if self.current is not None:
            self.current.flags |= flag
