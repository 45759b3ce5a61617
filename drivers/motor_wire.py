"""Motor position on the classical layout: the low bits of the position at 1e-6 rad every cycle,
unwrapped at the gateway, and the coarse absolute position in a slow frame.

The wire (configs/elastic_hil.dbc):
- ROBOT_MOTOR_POS, every cycle: ``u mod 2**17`` per joint, with ``u = round(theta / 1e-6)`` the
  link-side motor position in micro-radians (the KR15's encoder resolves 2 pi / (600 * 16384) =
  6.4e-7 rad, so 1e-6 rad is the FD layout's resolution and about 1.6 encoder counts, where the old
  17-bit signal at 5e-5 rad threw away 78 counts). Wrap range W = 2**17 urad = 0.131072 rad.
- ROBOT_MOTOR_ABS, in cycles k mod 10 = 2, 4, 6 for joints 1, 2, 3 (joint number in the frame): ``u >> 13`` as 10 signed bits (8.192 mrad, +-4.194 rad), of the same cycle's ``u``. It
  references the unwrapping at start-up and checks it afterwards: ``u >> 13`` must equal what the
  gateway unwrapped, exactly (the 4 bits 13..16 overlap the low bits; the 6 above them count wraps).

Unwrapping (``unwrap``): the step between two received positions is taken as the one in
[-W/2, W/2) congruent to the low-bit difference, which is the true step while
|theta'| * gap * dt < W / 2. The gateway bridges gaps of up to UNWRAP_BRIDGE_CYCLES cycles (4 lost
frames: the default ``safety.stale_cycles`` is 5, so every gap the stale rule lets pass is
bridged), so the speed it promises is

    v_max = W / 2 / (UNWRAP_BRIDGE_CYCLES * dt) = 13.1 rad/s at 1 kHz

(65.5 rad/s for consecutive frames, 32.8 rad/s bridging one lost frame). A config whose URDF
velocity limit of a carried joint exceeds it is refused at load (``check_classical_wire``); the
KR15's joints 1-3 (2.72 rad/s) and the LWR axis (2.0 rad/s) are 4.8x and 6.6x below.

Why this wire and not another, within the same bus load (drivers/busload.py): every cycle already
costs 690 of 1000 bit times at 1 Mbit/s (the event heartbeat fills the cycles without STATUS or
heartbeat), so a new frame may not be longer than a 3-byte heartbeat (85 bit times) and must take
a cycle an event heartbeat would otherwise use. 3 bytes leave 12 bits after CRC and counter: not
enough for three absolute positions, so the frame carries one joint (2 bits) and its coarse
position (10 bits). Three slots in ten cycles (k mod 10 = 2, 4, 6) reference all three joints by
cycle 6, re-check each joint every 10 cycles, and leave five of ten cycles (1, 3, 5, 7, 8, 9 less
the heartbeat's own 5, which an event may take) to event heartbeats: no cycle waits more than one
cycle for an event slot, as before (k = 0 carries STATUS). At start-up the robot sends all three
joints' absolute frames of cycle 0 before SYNC 0, a burst of its own (255 bit times; in real time a
cycle period ahead of SYNC 0), so the gateway estimates and commands from cycle 0 as on the FD
layout; a gateway that missed it waits for the periodic frames (theta from cycle 7 on at the latest)
and sends nothing but the safe command meanwhile: without a command the robot applies no torque and
the arm sags under gravity, so the reference has to come early. Sending the integer encoder count instead
of micro-radians would carry the encoder exactly (6.4e-7 rad here), but then the DBC's scale
would depend on the robot (gear, counts per rev); 1e-6 rad keeps the contract robot-independent
and equal to the FD layout's, and the rounding it adds (RMS 2.9e-7 rad) is below the encoder's own.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from plumbing.validation import ConfigError

THETA_LSB_RAD = 1e-6
LOW_BITS = 17
WRAP_COUNTS = 1 << LOW_BITS
WRAP_RAD = WRAP_COUNTS * THETA_LSB_RAD  # 0.131072 rad
COARSE_SHIFT = 13  # ROBOT_MOTOR_ABS carries u >> 13 (8.192 mrad per LSB)
COARSE_BITS = 10
COARSE_LSB_RAD = (1 << COARSE_SHIFT) * THETA_LSB_RAD
COARSE_RANGE_RAD = (1 << (COARSE_BITS - 1)) * COARSE_LSB_RAD  # +-4.194304 rad
ABS_PERIOD_CYCLES = 10
ABS_PHASES = (2, 4, 6)  # the cycles (mod 10) of joints 1, 2, 3's absolute frames
ABS_JOINTS = len(ABS_PHASES)
UNWRAP_BRIDGE_CYCLES = 5  # the longest gap between two position frames that is unwrapped (4 lost)
ABS_MISMATCH_LIMIT = 2  # consecutive disagreeing absolute frames of one joint: its position is lost


def micro_counts(theta_rad: float) -> int:
    """The position in micro-radians, as the robot puts it on the wire (nearest integer)."""
    return int(round(theta_rad / THETA_LSB_RAD))


def low_counts(u: int) -> int:
    """ROBOT_MOTOR_POS's value: the low LOW_BITS bits of ``u`` (0 .. WRAP_COUNTS - 1)."""
    return u & (WRAP_COUNTS - 1)


def coarse_counts(u: int) -> int:
    """ROBOT_MOTOR_ABS's value: ``floor(u / 2**13)`` (Python's >> floors negative numbers too)."""
    return u >> COARSE_SHIFT


def abs_joint_for_cycle(k: int) -> int:
    """Which joint (1..3) the robot's ROBOT_MOTOR_ABS of cycle k carries (it is named in the frame)."""
    return ABS_PHASES.index(k % ABS_PERIOD_CYCLES) + 1


def unwrap(u_prev: int, low: int) -> int:
    """The position whose low bits are ``low`` nearest to ``u_prev``: u_prev plus the step in
    [-W/2, W/2) congruent to ``low - u_prev`` modulo W."""
    step = ((low - u_prev + WRAP_COUNTS // 2) % WRAP_COUNTS) - WRAP_COUNTS // 2
    return u_prev + step


def reference(coarse: int, low: int) -> int | None:
    """The absolute position from the coarse and low parts of one cycle, or None where they
    contradict each other (the overlapping bits 13..16 differ)."""
    base = coarse << COARSE_SHIFT
    rest = (low - base) % WRAP_COUNTS
    return base + rest if rest < (1 << COARSE_SHIFT) else None


def max_unwrap_speed_rad_s(cycle_hz: float, bridge_cycles: int = UNWRAP_BRIDGE_CYCLES) -> float:
    """The speed below which unwrapping across ``bridge_cycles`` cycles is unambiguous: W/2 per gap."""
    return WRAP_RAD / 2 * cycle_hz / bridge_cycles


def check_classical_wire(velocity_limit_rad_s: np.ndarray, q_lower_rad: np.ndarray, q_upper_rad: np.ndarray,
                         joint_names: tuple[str, ...], cycle_hz: float, where: str) -> None:
    """Refuse, in one line, a robot whose carried joints move too fast to unwrap or beyond the
    absolute frame's range (classical layout only; the FD layout carries 32-bit positions)."""
    v_max = max_unwrap_speed_rad_s(cycle_hz)
    for name, v, lo, hi in zip(joint_names, velocity_limit_rad_s, q_lower_rad, q_upper_rad):
        if not np.isfinite(v) or v <= 0 or v >= v_max:
            raise ConfigError(
                f"{where}: joint {name}: URDF velocity limit {v:g} rad/s is not below {v_max:.2f} rad/s, the speed "
                f"up to which the classical layout's {WRAP_RAD:g} rad position wrap unwraps at {cycle_hz:g} Hz "
                f"across {UNWRAP_BRIDGE_CYCLES - 1} lost frames; use layout: fd or a higher cycle rate")
        if max(abs(lo), abs(hi)) >= COARSE_RANGE_RAD:
            raise ConfigError(
                f"{where}: joint {name}: URDF position limits [{lo:g}, {hi:g}] rad exceed the classical layout's "
                f"absolute position range +-{COARSE_RANGE_RAD:g} rad; use layout: fd")


@dataclass
class MotorUnwrapper:
    """The gateway's side, per joint: referenced by an absolute frame, then unwrapped frame by frame
    and checked against every later absolute frame. Pure state machine: no bus, no clock."""

    joints: int
    bridge_cycles: int = UNWRAP_BRIDGE_CYCLES
    position: list[int | None] = field(init=False)  # unwrapped micro-radians of the last position frame
    last_low: list[int | None] = field(init=False)
    last_cycle: int | None = field(init=False, default=None)
    ever_referenced: bool = field(init=False, default=False)
    mismatches_in_row: list[int] = field(init=False)

    def __post_init__(self) -> None:
        self.position = [None] * self.joints
        self.last_low = [None] * self.joints
        self.mismatches_in_row = [0] * self.joints

    @property
    def referenced(self) -> bool:
        return all(p is not None for p in self.position)

    def feed_low(self, cycle: int, lows: tuple[int, ...]) -> bool:
        """A position frame of ``cycle``; False where it lost a joint's track (a gap past the bridge)."""
        kept = True
        gap = None if self.last_cycle is None else cycle - self.last_cycle
        for j in range(self.joints):
            p = self.position[j]
            if p is not None:
                if gap is not None and 1 <= gap <= self.bridge_cycles:
                    self.position[j] = unwrap(p, lows[j])
                else:
                    self.position[j] = None
                    kept = False
            self.last_low[j] = lows[j]
        self.last_cycle = cycle
        return kept

    def feed_abs(self, cycle: int, joint: int, coarse: int) -> bool | None:
        """An absolute frame for joint ``joint`` (1-based) of ``cycle``: True where it agrees with
        (or references) the track, False where it disagrees, None where there is no position frame of
        that cycle to compare it with (late, or its position frame was lost)."""
        j = joint - 1
        if j >= self.joints:
            return True  # a joint the gateway does not observe (padding of the layout)
        low = self.last_low[j]
        if self.last_cycle != cycle or low is None:
            return None
        p = self.position[j]
        if p is None:
            ref = reference(coarse, low)
            if ref is None:
                return False
            self.position[j] = ref
            self.mismatches_in_row[j] = 0
            self.ever_referenced = self.ever_referenced or self.referenced
            return True
        if coarse_counts(p) == coarse:
            self.mismatches_in_row[j] = 0
            return True
        self.mismatches_in_row[j] += 1
        if self.mismatches_in_row[j] >= ABS_MISMATCH_LIMIT:
            self.position[j] = None  # two independent frames say the track is wrong: it is lost
            self.mismatches_in_row[j] = 0
        return False

    def theta_rad(self) -> np.ndarray | None:
        if not self.referenced:
            return None
        return np.array([p * THETA_LSB_RAD for p in self.position])  # type: ignore[operator]


def check_description_on_layout(desc: object, layout_fd: bool, cycle_hz: float, where: str) -> None:
    """``check_classical_wire`` for a RobotDescription's joints (nothing to check on the FD layout)."""
    if layout_fd:
        return
    model = desc.model  # type: ignore[attr-defined]
    check_classical_wire(np.asarray(model.velocityLimit, dtype=float), desc.q_lower_rad,  # type: ignore[attr-defined]
                         desc.q_upper_rad, desc.joint_names, cycle_hz, where)  # type: ignore[attr-defined]


# the robot sends every joint's absolute frame of cycle 0 before SYNC 0 (virtual_robot/node.py): a
# gateway that heard it has theta from cycle 0. One that missed it has it from this cycle of the
# periodic frames (joints 1, 2, 3 in cycles 2, 4, 6) on
FIRST_REFERENCED_CYCLE = max(ABS_PHASES) + 1
