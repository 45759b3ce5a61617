"""Typed frames of the bus contract: frozen dataclasses in SI units, one per DBC message
(``configs/elastic_hil.dbc``), and which DBC signal each field is.

The DBC is the single source of truth for IDs, lengths, bit positions and scalings; the codec
(drivers.codec) is compiled from it, the schedules (which frames a cycle carries) are
drivers.schedule, the alive-counter supervision drivers.counters.

Conventions on the wire (all frames):
- byte 0: CRC-8 SAE J1850 over the CAN ID and data bytes 1..n-1 (``drivers.crc.frame_crc``);
- bits 8..11: alive counter = robot cycle k mod 16 (the gateway's command for cycle k carries
  k mod 16 too, so a late or repeated command is detectable by the robot);
- little-endian (Intel) signals, SI units: rad, N m, m/s^2.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, ClassVar, Union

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
