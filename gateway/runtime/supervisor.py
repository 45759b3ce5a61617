"""The gateway's safety layer: its lifecycle, the E-stop latch, the stale rule and the torque limits.

Lifecycle (ros2_control's): INACTIVE reads, estimates, publishes and logs but sends no torque;
ACTIVE commands torque; FAULT sends the safe command (zero torque, enable off) until re-armed.
A FAULT keeps its first cause; only an arm leaves it. An E-stop is latched: only a reset request
clears it, and only an arm after that gives torque again.
"""

from __future__ import annotations

import enum
import sys
from typing import Callable

import numpy as np

from drivers.frames import GatewayState
from gateway.config import SafetySettings
from gateway.runtime.assembler import MISSING, SampleFlag
from gateway.runtime.stats import Stats

_MISSING = int(MISSING)  # a plain int: an IntFlag operation costs microseconds, a cycle tests it


class State(enum.Enum):
    INACTIVE = "INACTIVE"
    ACTIVE = "ACTIVE"
    FAULT = "FAULT"


WIRE_STATE = {State.INACTIVE: GatewayState.INACTIVE, State.ACTIVE: GatewayState.ACTIVE, State.FAULT: GatewayState.FAULT}

EventSink = Callable[[int, str, dict], None]  # (cycle, kind, payload) -> /events


class Supervisor:
    """The lifecycle and the latches of one gateway. ``event`` logs an event; ``open_cycle`` names
    the cycle being assembled, for a FAULT raised outside a cycle's processing."""

    def __init__(self, safety: SafetySettings, n: int, arm_at_start: bool, stats: Stats, event: EventSink,
                 open_cycle: Callable[[], int]) -> None:
        self.safety = safety
        self.state = State.INACTIVE
        self.fault_reason = ""
        self.fault_causes: list[str] = []  # of the present FAULT, first (fault_reason) first
        self.rearm_pending = arm_at_start
        self.estop_latched = False  # only a reset request clears it
        # event heartbeats (re-arm, E-stop) wait for a cycle the schedule has room in (Layout.event_slot)
        self.heartbeat_rearm = self.heartbeat_estop = False
        self.stale_cycles = 0  # consecutive samples with a value missing
        self.torque_limit_nm = np.broadcast_to(safety.torque_limit_nm, (n,)).tolist()
        self._stats, self._event, self._open_cycle = stats, event, open_cycle

    @property
    def arm_due(self) -> bool:
        """An arm waits to be carried out (not while the E-stop is latched)."""
        return self.rearm_pending and not self.estop_latched

    def fault(self, reason: str, k: int | None = None) -> bool:
        """FAULT with its first cause kept as ``fault_reason``; each new cause is one event (a cause
        that repeats every cycle, like a dead bus, is not), logged in cycle k (None: the cycle being
        assembled). True if the cause was new."""
        self.rearm_pending = False  # a FAULT raised while an arm is pending is not overwritten by it
        if self.state is State.FAULT and reason in self.fault_causes:
            return False
        if self.state is not State.FAULT:
            self._stats.faults += 1
            self.fault_reason = reason
            self.fault_causes = []
        self.state = State.FAULT
        self.fault_causes.append(reason)
        self._event(self._open_cycle() if k is None else k, "fault", {"reason": reason})
        return True

    def activate(self, k: int) -> None:
        """ACTIVE from cycle k. The last command is not reset: it is the last one sent (zero after
        INACTIVE or FAULT), so the rate limit ramps from where the robot really is."""
        self.state = State.ACTIVE
        self.rearm_pending = False
        self.fault_reason = ""
        self.fault_causes = []
        self.stale_cycles = 0
        self.heartbeat_rearm = True  # sent this cycle, or the next one with room on the bus
        self._event(k, "activated", {})

    def request_arm(self, k: int) -> bool:
        """An arm request: refused while the E-stop is latched (False), else carried out in the next
        estimated cycle."""
        if self.estop_latched:
            self._event(k, "arm_refused", {"reason": "E-stop latched: send a reset request first"})
            return False
        if self.state is not State.ACTIVE:
            self.rearm_pending = True
        return True

    def estop(self, k: int) -> None:
        """E-stop: latched (only a reset request clears it), FAULT, the robot told at once."""
        self.estop_latched = True
        self.rearm_pending = False
        self.fault("E-stop requested")
        self.heartbeat_estop = True  # this cycle's command already has enable off; the robot hears it
        self._event(k, "estop", {})  # in this cycle or the next with room on the bus (Layout.event_slot)

    def disarm(self, k: int) -> None:
        """No torque; from ACTIVE to INACTIVE. A FAULT stays a FAULT (only an arm leaves it)."""
        self.rearm_pending = False
        if self.state is State.ACTIVE:
            self.state = State.INACTIVE
        self._event(k, "disarm", {})

    def reset(self) -> None:
        """Clear the E-stop latch (torque again only after an arm)."""
        if self.estop_latched:
            print("gateway: E-stop reset by request (torque again only after an arm)", file=sys.stderr, flush=True)
        self.estop_latched = False

    def count_stale(self, flags: int) -> bool:
        """The stale rule on one sample's flags: a value missing for ``stale_cycles`` samples in a row
        is a FAULT (in FAULT too: an arm meanwhile does not win). True if a value is missing."""
        if not flags & _MISSING:
            self.stale_cycles = 0
            return False
        self._stats.incomplete_samples += 1
        self.stale_cycles += 1
        if self.stale_cycles >= self.safety.stale_cycles:
            self.fault(f"sensors stale for {self.safety.stale_cycles} cycles ({SampleFlag(flags & _MISSING)!r})")
        return True

    def limit(self, tau: list[float], last: list[float]) -> list[float]:
        """The torque limit, then the rate limit against the last command sent (N m). Always: the last
        command is zero after INACTIVE or FAULT, so an (re)arm ramps from zero."""
        rate = self.safety.torque_rate_limit_nm_per_cycle
        return [min(max(min(max(t, -lim), lim), prev - rate), prev + rate)
                for t, lim, prev in zip(tau, self.torque_limit_nm, last)]
