"""Which frames each cycle carries: the two layouts of the bus contract (classical CAN, 3 joints;
CAN FD, 6 joints), their periodic frames and the slots an event frame may take."""

from __future__ import annotations

from dataclasses import dataclass

from drivers.errors import FrameError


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
