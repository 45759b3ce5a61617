"""The native engine's cycle assembler: gateway.runtime.assembler.CycleAssembler's per-frame path
in C++ (gateway/native/assembler.hpp, in gateway._native), the reference's samples, counters and
words frame by frame (tests/parity/test_native_assembler.py).

Nothing of the bus contract is written in C++: ``assembler_plan`` hands it the frame IDs, lengths,
flags, signal places, scales, offsets, signedness and enum member sets of the same compiled DBC
codecs the reference decodes with (drivers/frames.py MessageCodec / SignalLayout), the CRC-8 table
of drivers/crc.py and the constants of drivers/motor_wire.py and gateway/runtime/assembler.py. What C++
knows is what each frame's fields mean (the role of ROBOT_SYNC, ROBOT_MOTOR_POS, ...) in the field
order of drivers/frames.py's ``_FIELD_SIGNALS``.

Per frame there is no Python at all: ``feed`` and ``poll`` are the C++ methods, ``current`` and the
rejection attributes C++ properties. Once per closed cycle C++ builds the reference's ``Sample``
(numpy float64 arrays, a ``SampleFlag``); the open cycle (``current``) is a small ``OpenCycle``
with ``.cycle`` and ``.t_sync_s``, not a Sample being filled. ``errors`` is the reference's own
``FrameErrorCounts``, which C++ counts into (errors are rare): ``errors.foreign += 1`` and
``errors.total()`` work as on the reference. Importing this module needs gateway._native built.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from drivers.crc import CRC8_INIT, CRC8_XOROUT, _TABLE
from drivers.fast_frames import _ENUM_FIELDS, _members
from drivers.frames import (
    _CONVERTERS, _FIELD_SIGNALS, ALIVE_MODULO, FRAME_TYPES, Accel, FdSensors, JointTorque, MotorAbsolute, MotorPosition, RobotFault, RobotStatus, Sync,
)
from drivers.codec import FrameDatabase
from drivers.schedule import Layout
from drivers.motor_wire import (
    ABS_MISMATCH_LIMIT, COARSE_LSB_RAD, COARSE_SHIFT, THETA_LSB_RAD, WRAP_COUNTS, MotorUnwrapper,
)
from gateway import _native
from gateway.runtime.assembler import RESYNC_RUN, FrameErrorCounts, Sample, SampleFlag

# the roles of gateway/native/assembler.hpp (enum Role): what a frame's fields mean there
_ROLES: dict[type, int] = {Sync: 1, MotorPosition: 2, JointTorque: 3, Accel: 4, MotorAbsolute: 5, RobotStatus: 6,
                           FdSensors: 7}
_JOINT_NUMBERS = (1, 2, 3)  # drivers.frames._joint_number: the joints a ROBOT_MOTOR_ABS may name
SYNC_MODULO = 65536  # CycleAssembler._sync_step's counter range (ROBOT_SYNC.CycleCounter's 16 bits)


def _codec_plan(db: FrameDatabase, name: str, cls: type, layout: Layout) -> dict:
    """One frame of the DBC for C++: its signals (AliveCounter, then the fields' signals in
    ``_FIELD_SIGNALS`` order) with the reference's arithmetic, the enum checks, its role here."""
    codec = db.codecs_by_name[name]
    sensors = (FdSensors,) if layout.fd else (MotorPosition, JointTorque, Accel)
    role = _ROLES.get(cls, 0)
    if cls in (MotorPosition, JointTorque, Accel, FdSensors) and cls not in sensors:
        role = 0  # another layout's sensor frame: decoded and checked, then ignored (as the reference does)
    if cls is MotorAbsolute and layout.fd:
        role = 0
    names = ["AliveCounter"]
    checks = []
    for fname, sig in _FIELD_SIGNALS[cls].items():
        if isinstance(sig, tuple):
            names += sig
            continue
        s = codec.signal(sig)
        plain = s.is_integer and not s.signed and (int(s.scale), int(s.offset)) == (1, 0)
        if fname in _ENUM_FIELDS or fname == "joint":
            if not plain:
                raise ValueError(f"{name}.{sig}: an enum field needs a plain unsigned integer signal")
            members = _members(_ENUM_FIELDS[fname], s.length_bits) if fname in _ENUM_FIELDS else tuple(
                j if j in _JOINT_NUMBERS else None for j in range(1 << s.length_bits))
            checks.append((len(names), [m is not None for m in members]))
        elif fname in _CONVERTERS and not s.is_integer:
            raise ValueError(f"{name}.{sig}: an integer or bool field on a scaled signal")
        names.append(sig)
    signals = []
    for sname in names:
        s = codec.signal(sname)
        signals.append((s.start_bit, s.length_bits, s.signed, s.scale, s.offset, s.is_integer))
    return {"frame_id": codec.frame_id, "length": codec.length, "is_extended": codec.is_extended,
            "is_fd": codec.is_fd, "role": role, "sensor": cls in sensors, "signals": signals, "checks": checks}


def assembler_plan(db: FrameDatabase, layout: Layout, joints: int, timeout_s: float, max_sync_gap: int,
                   errors: FrameErrorCounts, robot_fault_bits: int) -> dict:
    """Everything gateway/native/assembler.hpp needs, from the DBC codecs and the reference's constants."""
    if set(db.codecs_by_name) != set(FRAME_TYPES):  # the reference's decode knows FRAME_TYPES' IDs only
        raise ValueError(f"{db.dbc_path}: frames {sorted(set(db.codecs_by_name) - set(FRAME_TYPES))} have no type")
    widest = max(len(sig) for sig in _FIELD_SIGNALS[FdSensors if layout.fd else MotorPosition].values()
                 if isinstance(sig, tuple))
    if not 1 <= joints <= widest:
        raise ValueError(f"layout {layout.name}: {joints} joints, its frames carry 1..{widest}")
    cycle_bits = db.codecs_by_name[Sync.NAME].signal(_FIELD_SIGNALS[Sync]["cycle"]).length_bits
    if 1 << cycle_bits != SYNC_MODULO:
        raise ValueError(f"ROBOT_SYNC's cycle counter has {cycle_bits} bits; the assembler's rules take 16")
    own = [db.codecs_by_name[n].frame_id for n in layout.gateway_cycle_frames]
    own.append(db.codecs_by_name["GW_HEARTBEAT"].frame_id)
    return {
        "joints": joints, "timeout_s": float(timeout_s), "max_sync_gap": int(max_sync_gap), "resync_run": RESYNC_RUN,
        "alive_modulo": ALIVE_MODULO, "sync_modulo": SYNC_MODULO, "theta_lsb_rad": THETA_LSB_RAD,
        "coarse_lsb_rad": COARSE_LSB_RAD, "coarse_shift": COARSE_SHIFT, "wrap_counts": WRAP_COUNTS,
        "bridge_cycles": MotorUnwrapper(joints).bridge_cycles, "abs_mismatch_limit": ABS_MISMATCH_LIMIT,
        "robot_fault_bits": int(robot_fault_bits), "fault_accel_bits": int(RobotFault.ACCEL_SATURATED),
        "flags": {f.name: int(f) for f in SampleFlag if f.name},
        "crc_table": list(_TABLE), "crc_init": CRC8_INIT, "crc_xorout": CRC8_XOROUT, "own_ids": own,
        "codecs": [_codec_plan(db, name, cls, layout) for name, cls in FRAME_TYPES.items()],
        "errors": errors, "sample": Sample, "sample_fields": _sample_fields(), "flag": SampleFlag,
        "np_empty": np.empty,
    }


def _sample_fields() -> list[str]:
    """Sample's fields in order; C++ sets them on a bare instance, which is what the dataclass's
    generated __init__ does where there is no __post_init__, no slots and no frozen."""
    params = Sample.__dataclass_params__  # type: ignore[attr-defined]
    if hasattr(Sample, "__post_init__") or hasattr(Sample, "__slots__") or params.frozen or not params.init:
        raise TypeError("gateway.runtime.assembler.Sample is no longer a plain dataclass: build it by its __init__")
    return [f.name for f in dataclasses.fields(Sample)]


class NativeCycleAssembler(_native.CycleAssemblerCore):
    """``CycleAssembler(db, layout, joints, timeout_s, max_sync_gap)`` with its per-frame path in C++:
    ``feed(msg, t_s)``, ``poll(t_s)``, ``current``, ``timeout_s``, ``errors``, ``sync_rejects_in_row``,
    ``last_sync_rejection``, ``last_rejected_alive``, ``last_position_loss`` as there; ``unwrapper`` is a
    copy of the C++ unwrapper's state (classical layout; None on FD)."""

    def __init__(self, db: FrameDatabase, layout: Layout, joints: int, timeout_s: float = 0.0005,
                 max_sync_gap: int = 1, errors: FrameErrorCounts | None = None,
                 robot_status: RobotStatus | None = None) -> None:
        self.db, self.layout, self.joints, self.max_sync_gap = db, layout, joints, max_sync_gap
        errors = errors if errors is not None else FrameErrorCounts()
        faults = int(robot_status.faults) if robot_status is not None else 0
        super().__init__(assembler_plan(db, layout, joints, timeout_s, max_sync_gap, errors, faults))

    @property
    def unwrapper(self) -> MotorUnwrapper | None:
        """A MotorUnwrapper holding the C++ unwrapper's present state (a copy: changing it changes nothing)."""
        if self.layout.fd:
            return None
        u = MotorUnwrapper(self.joints)
        u.position, u.last_low, u.last_cycle, u.ever_referenced, u.mismatches_in_row = self.unwrapper_state()
        return u
