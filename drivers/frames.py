"""Typed frames of the bus contract, compiled once from the CAN database (``configs/elastic_hil.dbc``).

The DBC is the single source of truth for IDs, lengths, bit positions and scalings; cantools
parses it, and each message is compiled into a small integer codec (cantools' own
``encode``/``decode`` are cross-checked against it in the tests). On top sit frozen dataclasses
in SI units, the CRC-8 and alive counter of every frame, and explicit strictness.

Conventions on the wire (all frames):
- byte 0: CRC-8 SAE J1850 over the CAN ID and data bytes 1..n-1 (``drivers.crc.frame_crc``);
- bits 8..11: alive counter = robot cycle k mod 16 (the gateway's command for cycle k carries
  k mod 16 too, so a late or repeated command is detectable by the robot);
- little-endian (Intel) signals, SI units: rad, N m, m/s^2.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, ClassVar, Mapping, Union

import cantools

from drivers.crc import frame_crc
from drivers.errors import CounterError, CrcError, FrameError, FrameLengthError, SignalRangeError, UnknownFrameError

DEFAULT_DBC = Path(__file__).resolve().parents[1] / "configs" / "elastic_hil.dbc"
ALIVE_MODULO = 16
# ROBOT_MOTOR_POS carries positions modulo its signals' range (drivers/motor_wire.py): encoding keeps
# the low bits of the raw value instead of saturating
WRAPPING_FRAMES = frozenset({"ROBOT_MOTOR_POS"})
MOTOR_LSB_RAD = 1e-6  # = drivers.motor_wire.THETA_LSB_RAD (tests/unit/test_wire.py checks it against the DBC)
MOTOR_COARSE_SHIFT = 13
WRAP_LIMIT = 1e6  # a wrapping signal keeps the low bits of any |value| below this; beyond it saturates


class RobotMode(enum.IntEnum):
    INIT = 0
    READY = 1  # healthy, no torque applied (watchdog waiting for a re-arm)
    RUNNING = 2  # applying commanded torque
    WATCHDOG_TRIPPED = 3
    ESTOP = 4
    FAULT = 5


class RobotFault(enum.IntFlag):
    NONE = 0
    CMD_TIMEOUT = 1  # no valid command for N cycles
    CMD_INVALID = 2  # a command with bad CRC, length or counter was seen since the last status
    TORQUE_SATURATED = 4
    ACCEL_SATURATED = 8
    OVERRUN = 16  # the real-time clock missed a cycle
    ESTOP = 32


class WatchdogState(enum.IntEnum):
    WAITING = 0  # no torque until a re-arm (start-up, after a trip)
    ARMED = 1
    TRIPPED = 2


class GatewayState(enum.IntEnum):
    INACTIVE = 0
    ACTIVE = 1
    FAULT = 2


@dataclass(frozen=True, slots=True)
class Sync:
    """ROBOT_SYNC: start of robot cycle ``cycle`` (mod 65536), and what the robot did in cycle k-1:
    ``prev_applied`` (it applied its held torque command, not zero) and ``prev_fresh`` (the command
    for k-1 arrived in time and became the held one). The gateway's observer needs the torque that
    was really applied, from cycle 0 on; these two bits let it know it without guessing."""

    NAME: ClassVar[str] = "ROBOT_SYNC"
    alive: int
    cycle: int
    prev_applied: bool = False
    prev_fresh: bool = False


@dataclass(frozen=True, slots=True)
class MotorPosition:
    """ROBOT_MOTOR_POS: motor positions theta of joints 1-3, reflected through the gear (rad), on the
    wire as the low 17 bits of round(theta / 1e-6 rad): encoded from any theta, decoded as theta
    modulo 0.131072 rad in [0, 0.131072). The gateway unwraps it (drivers/motor_wire.py)."""

    NAME: ClassVar[str] = "ROBOT_MOTOR_POS"
    alive: int
    theta_rad: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class MotorAbsolute:
    """ROBOT_MOTOR_ABS: the coarse absolute motor position of one joint (1-3), floor(u / 8192) 8.192 mrad
    steps of the same cycle's u = round(theta / 1e-6 rad) (``of`` computes it): references and checks
    the gateway's unwrapping of ROBOT_MOTOR_POS."""

    NAME: ClassVar[str] = "ROBOT_MOTOR_ABS"
    alive: int
    joint: int
    theta_coarse_rad: float

    @classmethod
    def of(cls, alive: int, joint: int, theta_rad: float) -> "MotorAbsolute":
        u = int(round(theta_rad / MOTOR_LSB_RAD))
        return cls(alive, joint, (u >> MOTOR_COARSE_SHIFT) * MOTOR_LSB_RAD * (1 << MOTOR_COARSE_SHIFT))


@dataclass(frozen=True, slots=True)
class JointTorque:
    """ROBOT_JOINT_TORQUE: joint torque sensor readings of joints 1-3 (N m)."""

    NAME: ClassVar[str] = "ROBOT_JOINT_TORQUE"
    alive: int
    tau_j_nm: tuple[float, ...]


@dataclass(frozen=True, slots=True)
class Accel:
    """ROBOT_ACCEL: accelerometer specific force in the sensor frame (m/s^2): the 3 extra signals."""

    NAME: ClassVar[str] = "ROBOT_ACCEL"
    alive: int
    acc_mps2: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class TorqueCommand:
    """GW_TORQUE_CMD: motor torque (link side, N m) for joints 1-3, answering cycle k (alive = k mod 16)."""

    NAME: ClassVar[str] = "GW_TORQUE_CMD"
    alive: int
    tau_m_nm: tuple[float, ...]
    enable: bool


@dataclass(frozen=True, slots=True)
class FdSensors:
    """ROBOT_FD_SENSORS (CAN FD): theta (rad) and joint torque (N m) of joints 1-6, accelerometer."""

    NAME: ClassVar[str] = "ROBOT_FD_SENSORS"
    alive: int
    theta_rad: tuple[float, ...]
    tau_j_nm: tuple[float, ...]
    acc_mps2: tuple[float, float, float]


@dataclass(frozen=True, slots=True)
class FdTorqueCommand:
    """GW_FD_TORQUE_CMD (CAN FD): motor torque (N m) for joints 1-6."""

    NAME: ClassVar[str] = "GW_FD_TORQUE_CMD"
    alive: int
    tau_m_nm: tuple[float, ...]
    enable: bool


@dataclass(frozen=True, slots=True)
class RobotStatus:
    """ROBOT_STATUS: mode, fault bits, command-watchdog state."""

    NAME: ClassVar[str] = "ROBOT_STATUS"
    alive: int
    mode: RobotMode
    faults: RobotFault
    watchdog: WatchdogState


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """GW_HEARTBEAT: gateway lifecycle state; ``rearm`` asks the robot to re-arm its watchdog."""

    NAME: ClassVar[str] = "GW_HEARTBEAT"
    alive: int
    state: GatewayState
    rearm: bool
    estop: bool


TypedFrame = Union[Sync, MotorPosition, MotorAbsolute, JointTorque, Accel, TorqueCommand, FdSensors, FdTorqueCommand, RobotStatus, Heartbeat]

_ACC = ("AccX", "AccY", "AccZ")


def _n(prefix: str, count: int) -> tuple[str, ...]:
    return tuple(f"{prefix}{i + 1}" for i in range(count))


# field -> signal name (scalar) or signal names (tuple field); the converter maps a decoded
# number to the field's type and raises ValueError for values outside an enum.
_FIELD_SIGNALS: dict[type, dict[str, str | tuple[str, ...]]] = {
    Sync: {"cycle": "CycleCounter", "prev_applied": "PrevApplied", "prev_fresh": "PrevFresh"},
    MotorPosition: {"theta_rad": _n("Theta", 3)},
    MotorAbsolute: {"joint": "Joint", "theta_coarse_rad": "ThetaCoarse"},
    JointTorque: {"tau_j_nm": _n("TauJ", 3)},
    Accel: {"acc_mps2": _ACC},
    TorqueCommand: {"tau_m_nm": _n("TauCmd", 3), "enable": "TorqueEnable"},
    FdSensors: {"theta_rad": _n("Theta", 6), "tau_j_nm": _n("TauJ", 6), "acc_mps2": _ACC},
    FdTorqueCommand: {"tau_m_nm": _n("TauCmd", 6), "enable": "TorqueEnable"},
    RobotStatus: {"mode": "Mode", "faults": "FaultBits", "watchdog": "Watchdog"},
    Heartbeat: {"state": "State", "rearm": "Rearm", "estop": "EStop"},
}
_CONVERTERS: dict[str, Callable[[float], Any]] = {
    "cycle": int,
    "joint": lambda v: _joint_number(int(v)),
    "enable": bool,
    "prev_applied": bool,
    "prev_fresh": bool,
    "rearm": bool,
    "estop": bool,
    "mode": lambda v: RobotMode(int(v)),
    "faults": lambda v: RobotFault(int(v)),
    "watchdog": lambda v: WatchdogState(int(v)),
    "state": lambda v: GatewayState(int(v)),
}


def _joint_number(j: int) -> int:
    if not 1 <= j <= 3:
        raise ValueError(f"joint number {j}, expected 1..3")
    return j


FRAME_TYPES: dict[str, type] = {cls.NAME: cls for cls in _FIELD_SIGNALS}  # type: ignore[attr-defined]


@dataclass(frozen=True, slots=True)
class SignalLayout:
    """One signal's place on the wire, from the DBC (little endian only)."""

    name: str
    start_bit: int
    length_bits: int
    signed: bool
    scale: float
    offset: float
    minimum: float
    maximum: float
    is_integer: bool

    @property
    def raw_min(self) -> int:
        return -(1 << (self.length_bits - 1)) if self.signed else 0

    @property
    def raw_max(self) -> int:
        return (1 << (self.length_bits - 1)) - 1 if self.signed else (1 << self.length_bits) - 1

    def to_raw(self, value: float, saturate: bool = True) -> tuple[int, bool]:
        """Physical value -> raw integer, and whether it was saturated to the signal's range."""
        if isinstance(value, float) and math.isnan(value):
            raise SignalRangeError(f"signal {self.name}: NaN cannot be encoded")
        clipped = min(max(value, self.minimum), self.maximum)
        if clipped != value and not saturate:
            raise SignalRangeError(
                f"signal {self.name}: {value} outside [{self.minimum}, {self.maximum}]"
            )
        raw = int(round((clipped - self.offset) / self.scale))
        return min(max(raw, self.raw_min), self.raw_max), clipped != value

    def from_raw(self, raw: int) -> float | int:
        if self.is_integer:
            return raw * int(self.scale) + int(self.offset)
        return raw * self.scale + self.offset


class MessageCodec:
    """Compiled codec of one DBC message: raw bit packing, CRC and alive counter."""

    def __init__(self, message: cantools.database.can.Message) -> None:
        self.frame_id: int = message.frame_id
        self.name: str = message.name
        self.length: int = message.length
        self.is_fd: bool = bool(message.is_fd)
        self.is_extended: bool = bool(message.is_extended_frame)
        self.cycle_time_ms: int | None = message.cycle_time
        self.senders: tuple[str, ...] = tuple(message.senders)  # the DBC's BU_ nodes: ROBOT, GATEWAY
        layouts = []
        for s in message.signals:
            if s.byte_order != "little_endian":
                raise FrameError(f"{message.name}.{s.name}: only little-endian signals are supported")
            is_int = float(s.scale).is_integer() and float(s.offset).is_integer()
            lo = s.minimum if s.minimum is not None else None
            hi = s.maximum if s.maximum is not None else None
            sl = SignalLayout(s.name, s.start, s.length, bool(s.is_signed), float(s.scale), float(s.offset),
                              0.0, 0.0, is_int)
            lo = sl.raw_min * sl.scale + sl.offset if lo is None else float(lo)
            hi = sl.raw_max * sl.scale + sl.offset if hi is None else float(hi)
            layouts.append(SignalLayout(s.name, s.start, s.length, bool(s.is_signed), float(s.scale),
                                        float(s.offset), lo, hi, is_int))
        self.signals: tuple[SignalLayout, ...] = tuple(layouts)
        self._by_name = {s.name: s for s in layouts}
        # values within the physical range take the fast path only where that range maps inside
        # the raw range (checked here); elsewhere an empty range sends every value to to_raw
        self._pack_plan = tuple(
            (s.name, s.start_bit, (1 << s.length_bits) - 1,
             *((-WRAP_LIMIT, WRAP_LIMIT) if self.name in WRAPPING_FRAMES and s.name.startswith("Theta")
               else (s.minimum, s.maximum) if self._range_fits_raw(s) else (math.inf, -math.inf)),
             s.scale, s.offset, s)
            for s in layouts if s.name != "CRC"
        )
        self._unpack_plan = tuple(
            (s.name, s.start_bit, (1 << s.length_bits) - 1, (1 << (s.length_bits - 1)) if s.signed else 0,
             s.scale, s.offset, s.is_integer) for s in layouts if s.name not in ("CRC",)
        )

    @staticmethod
    def _range_fits_raw(s: SignalLayout) -> bool:
        raws = [int(round((v - s.offset) / s.scale)) for v in (s.minimum, s.maximum)]
        return all(s.raw_min <= r <= s.raw_max for r in raws)

    def signal(self, name: str) -> SignalLayout:
        return self._by_name[name]

    def pack(self, values: Mapping[str, float], saturate: bool = True) -> tuple[bytes, tuple[str, ...]]:
        """Signal values -> data bytes with the CRC in byte 0; also the names of saturated signals.

        The common case (every value within its range) runs on a precompiled plan, the same
        arithmetic as ``SignalLayout.to_raw``; any out-of-range or NaN value takes that slow path."""
        word = 0
        saturated: list[str] = []
        for name, start, mask, lo, hi, scale, offset, s in self._pack_plan:
            value = values.get(name, 0)
            if lo <= value <= hi:  # False for NaN as well
                raw = int(round((value - offset) / scale))
            else:
                raw, sat = s.to_raw(value, saturate)
                if sat:
                    saturated.append(name)
            word |= (raw & mask) << start
        data = bytearray(word.to_bytes(self.length, "little"))
        data[0] = frame_crc(self.frame_id, data)
        return bytes(data), tuple(saturated)

    def unpack(self, data: bytes | bytearray) -> dict[str, float | int]:
        """Data bytes -> signal values (CRC and length are not checked here)."""
        word = int.from_bytes(data, "little")
        out: dict[str, float | int] = {}
        for name, start, mask, sign_bit, scale, offset, is_int in self._unpack_plan:
            raw = (word >> start) & mask
            if sign_bit and raw & sign_bit:
                raw -= sign_bit << 1
            out[name] = raw * int(scale) + int(offset) if is_int else raw * scale + offset
        return out


@dataclass(frozen=True, slots=True)
class Layout:
    """Which frames one cycle carries: the classical (3 joints) or the CAN FD (6 joints) layout."""

    name: str
    joints: int
    fd: bool
    robot_cycle_frames: tuple[str, ...]
    gateway_cycle_frames: tuple[str, ...]
    # (frame, period in cycles, phase): sent on cycles k with k % period == phase
    periodic_frames: tuple[tuple[str, int, int], ...]
    # frames also sent on an event (the heartbeat that re-arms or E-stops the robot): at most one
    # per cycle, only in a cycle no other periodic frame is due in (see event_slot)
    event_frames: tuple[str, ...] = ()

    def all_frames(self) -> tuple[str, ...]:
        # a frame with several periodic slots (ROBOT_MOTOR_ABS) is named once
        return tuple(dict.fromkeys(self.robot_cycle_frames + self.gateway_cycle_frames
                                   + tuple(f for f, _, _ in self.periodic_frames)))

    def due(self, k: int) -> tuple[str, ...]:
        """The periodic frames scheduled in cycle k."""
        return tuple(f for f, period, phase in self.periodic_frames if k % period == phase)

    def event_slot(self, k: int, frame: str) -> bool:
        """May the event frame ``frame`` be sent in cycle k? Only where no other periodic frame is
        due (in its own periodic slot it replaces the periodic instance): so an event never makes a
        cycle busier than the busiest periodic one (bus-load model: drivers.busload)."""
        return all(f == frame for f in self.due(k))


STATUS_PERIOD_CYCLES = 10
_PERIODIC = (("ROBOT_STATUS", STATUS_PERIOD_CYCLES, 0), ("GW_HEARTBEAT", STATUS_PERIOD_CYCLES, 5))
_EVENT = ("GW_HEARTBEAT",)
# the absolute motor position of joints 1, 2, 3 in three of the cycles an event heartbeat could take
# (= drivers.motor_wire.ABS_PERIOD_CYCLES, ABS_PHASES): the busiest cycle is no busier
MOTOR_ABS_SLOTS = tuple(("ROBOT_MOTOR_ABS", STATUS_PERIOD_CYCLES, phase) for phase in (2, 4, 6))
CLASSICAL = Layout("classical", 3, False, ("ROBOT_SYNC", "ROBOT_MOTOR_POS", "ROBOT_JOINT_TORQUE", "ROBOT_ACCEL"),
                   ("GW_TORQUE_CMD",), _PERIODIC + MOTOR_ABS_SLOTS, _EVENT)
FD = Layout("fd", 6, True, ("ROBOT_SYNC", "ROBOT_FD_SENSORS"), ("GW_FD_TORQUE_CMD",), _PERIODIC, _EVENT)
LAYOUTS: dict[str, Layout] = {CLASSICAL.name: CLASSICAL, FD.name: FD}


def layout_by_name(name: str) -> Layout:
    try:
        return LAYOUTS[name]
    except KeyError:
        raise FrameError(f"unknown bus layout {name!r}; expected one of {sorted(LAYOUTS)}") from None


class FrameDatabase:
    """The bus contract: typed frames <-> (CAN ID, data bytes), with strictness as arguments."""

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC) -> None:
        self.dbc_path = Path(dbc_path)
        self.db = cantools.database.load_file(str(self.dbc_path), strict=True)
        self.codecs_by_id: dict[int, MessageCodec] = {}
        self.codecs_by_name: dict[str, MessageCodec] = {}
        for m in self.db.messages:
            codec = MessageCodec(m)
            self.codecs_by_id[codec.frame_id] = codec
            self.codecs_by_name[codec.name] = codec
        missing = set(FRAME_TYPES) - set(self.codecs_by_name)
        if missing:
            raise FrameError(f"{self.dbc_path}: the database lacks frames {sorted(missing)}")
        self._type_by_id = {self.codecs_by_name[name].frame_id: cls for name, cls in FRAME_TYPES.items()}

    def codec(self, name: str) -> MessageCodec:
        return self.codecs_by_name[name]

    def frame_id(self, frame_type: type) -> int:
        return self.codecs_by_name[frame_type.NAME].frame_id  # type: ignore[attr-defined]

    def sent_by(self, node: str) -> frozenset[str]:
        """The names of the frames that ``node`` (a DBC node: ROBOT or GATEWAY) sends."""
        names = frozenset(c.name for c in self.codecs_by_name.values() if node in c.senders)
        if not names:
            raise FrameError(f"unknown bus node {node!r}; the DBC's senders are "
                             f"{sorted({n for c in self.codecs_by_name.values() for n in c.senders})}")
        return names

    def received_by(self, node: str, layout: Layout) -> tuple[int, ...]:
        """The IDs that ``node`` reads in ``layout``: the layout's frames that the other node sends."""
        own = self.sent_by(node)
        return tuple(sorted(self.codecs_by_name[n].frame_id for n in layout.all_frames() if n not in own))

    def watched_by(self, node: str, layout: Layout) -> tuple[int, ...]:
        """``received_by`` plus the node's own IDs: a frame with one of those that the node did not
        send is a second master on the bus, and only a node that hears them can tell."""
        return tuple(sorted(self.codecs_by_name[n].frame_id for n in layout.all_frames()))

    def encode(self, frame: TypedFrame, saturate: bool = True) -> tuple[int, bytes]:
        """Typed frame -> (CAN ID, data). Values beyond a signal's range saturate (or raise)."""
        data, _ = self.encode_checked(frame, saturate)
        return self.codecs_by_name[frame.NAME].frame_id, data

    def encode_checked(self, frame: TypedFrame, saturate: bool = True) -> tuple[bytes, tuple[str, ...]]:
        """Like ``encode`` but returns (data, names of saturated signals)."""
        codec = self.codecs_by_name[frame.NAME]
        values: dict[str, float] = {"AliveCounter": frame.alive % ALIVE_MODULO}
        for fname, sig in _FIELD_SIGNALS[type(frame)].items():
            value = getattr(frame, fname)
            if isinstance(sig, tuple):
                if len(value) != len(sig):
                    raise SignalRangeError(f"{frame.NAME}.{fname}: expected {len(sig)} values, got {len(value)}")
                for s, v in zip(sig, value):
                    values[s] = float(v)
            else:
                values[sig] = int(value) if isinstance(value, (bool, enum.Enum)) else value
        return codec.pack(values, saturate)

    def decode(self, can_id: int, data: bytes | bytearray, *, check_crc: bool = True,
               strict_length: bool = True) -> TypedFrame:
        """(CAN ID, data) -> typed frame. Raises only ``FrameError`` subclasses on bad input."""
        codec = self.codecs_by_id.get(can_id)
        if codec is None:
            raise UnknownFrameError(f"unknown CAN ID 0x{can_id:03X}", can_id)
        n = len(data)
        if n != codec.length and (strict_length or n < codec.length):
            raise FrameLengthError(f"{codec.name} (0x{can_id:03X}): length {n}, expected {codec.length}", can_id)
        if check_crc:
            crc = frame_crc(can_id, data[: codec.length])
            if crc != data[0]:
                raise CrcError(f"{codec.name} (0x{can_id:03X}): CRC 0x{data[0]:02X}, expected 0x{crc:02X}", can_id)
        values = codec.unpack(bytes(data[: codec.length]))
        cls = self._type_by_id[can_id]
        kwargs: dict[str, Any] = {"alive": int(values["AliveCounter"])}
        try:
            for fname, sig in _FIELD_SIGNALS[cls].items():
                if isinstance(sig, tuple):
                    kwargs[fname] = tuple(float(values[s]) for s in sig)
                else:
                    conv = _CONVERTERS.get(fname, float)
                    kwargs[fname] = conv(values[sig])
        except ValueError as exc:
            raise FrameError(f"{codec.name} (0x{can_id:03X}): invalid field value: {exc}", can_id) from None
        return cls(**kwargs)


class CounterStatus(enum.Enum):
    FIRST = "first"
    OK = "ok"
    REPEATED = "repeated"
    JUMP = "jump"


@dataclass(frozen=True, slots=True)
class CounterCheck:
    status: CounterStatus
    lost: int  # frames missed between the last and this one (JUMP only)

    @property
    def ok(self) -> bool:
        return self.status in (CounterStatus.OK, CounterStatus.FIRST)


class AliveCounterMonitor:
    """Per-ID alive-counter supervision: repeated (stale) and jumped (lost frames) counters."""

    def __init__(self, modulo: int = ALIVE_MODULO) -> None:
        self.modulo = modulo
        self._last: dict[int, int] = {}

    def reset(self, can_id: int | None = None) -> None:
        if can_id is None:
            self._last.clear()
        else:
            self._last.pop(can_id, None)

    def check(self, can_id: int, alive: int, *, strict: bool = False, step: int = 1) -> CounterCheck:
        """Compare ``alive`` with the last counter seen on ``can_id``; expected: last + step."""
        last = self._last.get(can_id)
        self._last[can_id] = alive
        if last is None:
            return CounterCheck(CounterStatus.FIRST, 0)
        delta = (alive - last) % self.modulo
        if delta == step % self.modulo:
            return CounterCheck(CounterStatus.OK, 0)
        if delta == 0:
            result = CounterCheck(CounterStatus.REPEATED, 0)
        else:
            result = CounterCheck(CounterStatus.JUMP, (delta - step) % self.modulo)
        if strict:
            raise CounterError(f"0x{can_id:03X}: alive counter {last} -> {alive} ({result.status.value})", can_id)
        return result
