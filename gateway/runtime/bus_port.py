"""The gateway's hardware side (ros2_control's read / write): the bus object, what goes out on it
and what it reports about itself.

Out: every frame encoded by the compiled codec (drivers.fast_frames), remembered a while so its
echo is known as ours, logged on /can/tx. In: a receive that fails (an adapter unplugged) is a
FAULT, and the bus object is replaced with backoff; the CAN controller's error frames are counted,
and bus-off is a FAULT.
"""

from __future__ import annotations

import sys
import time
from typing import Any, Callable

import can
import numpy as np

from drivers.bus import TxMessages  # one Message per ID reused only where send() keeps nothing
from drivers.can_errors import ControllerState, decode_error_frame
from drivers.fast_frames import FastFrames
from drivers.frames import ALIVE_MODULO, FdTorqueCommand, GatewayState, Heartbeat, TorqueCommand
from drivers.codec import FrameDatabase
from drivers.schedule import Layout
from gateway.runtime.stats import RECENT_TX_FRAMES, RecentFrames, Stats
from gateway.runtime.supervisor import EventSink, Supervisor

BUS_RETRY_S = 0.01  # a failed receive: wait this long before the next try
REOPEN_BACKOFF_S = (0.05, 0.1, 0.2, 0.5, 1.0, 2.0)  # a lost adapter: waits between attempts to reopen it


class BusPort:
    """One gateway's bus. ``listen_only``: nothing is ever transmitted (a bus another master drives,
    a log played back). ``reopen_bus`` opens a new bus object for one that died (None: the same
    object is retried; SocketCAN comes back by itself when its link does)."""

    def __init__(self, bus: can.BusABC, db: FrameDatabase, layout: Layout, n: int, where: str, *,
                 supervisor: Supervisor, stats: Stats, event: EventSink, open_cycle: Callable[[], int],
                 clock: Callable[[], float], mcap: Any = None, listen_only: bool = False,
                 reopen_bus: Callable[[], can.BusABC] | None = None) -> None:
        self.bus, self.db, self.layout, self.n, self.where = bus, db, layout, n, where
        self.listen_only, self.clock, self.mcap = listen_only, clock, mcap
        self._sup, self._stats, self._event, self._open_cycle = supervisor, stats, event, open_cycle
        self._reopen_bus = reopen_bus
        self._bus_closed = False
        self._reopen_tries = 0
        self._reopen_at_s = 0.0
        self.own_ids = frozenset(db.codecs_by_name[name].frame_id for name in db.sent_by("GATEWAY"))
        self.recent_tx = RecentFrames(RECENT_TX_FRAMES)  # to tell our echoes from a second master
        # the frame path's generated codec (the reference's bytes, tests/unit/test_fast_frames.py)
        self.frames = FastFrames.of(db)
        self.fd_ids = frozenset(cid for cid, c in db.codecs_by_id.items() if c.is_fd)
        self.tx = TxMessages(self.fd_ids)
        self.cmd_type = FdTorqueCommand if layout.fd else TorqueCommand
        self._pack_command = self.frames.packers[self.cmd_type]  # (alive, tau_m, enable) -> (id, data)
        self._unobserved_zeros = (0.0,) * (layout.joints - n)
        self.can_controller = ControllerState.ERROR_ACTIVE  # as its error frames report it
        # the torque the robot holds is our last command that arrived in time: what was sent, for which cycle
        self.sent_tau = np.zeros(n)
        self.sent_cycle = -2
        self.sent_enable = False
        # alive counters of the zero commands answering rejected SYNCs since our last cycle's command
        self.safe_alives: set[int] = set()

    # ---- in -------------------------------------------------------------------------------------
    def recv(self, timeout_s: float) -> can.Message | None:
        """The next frame within ``timeout_s``, or None; a failed receive is a FAULT and the bus is
        reopened (or retried) here."""
        try:
            return self.bus.recv(timeout_s)
        except can.CanError as exc:  # the adapter went away (ENETDOWN, ENODEV, a driver error)
            self.bus_error("receive", exc)
            if self._reopen_bus is not None:
                self.reopen()
            else:
                time.sleep(BUS_RETRY_S)  # no frames can come: poll for the bus coming back, not spin
            return None

    def controller_report(self, msg: can.Message) -> None:
        """A SocketCAN error frame: counted; a change of the controller's state is one event; bus-off
        is a FAULT (nothing we send reaches the robot until the controller restarts)."""
        self._stats.error_frames += 1
        report = decode_error_frame(msg.arbitration_id, bytes(msg.data))
        if report.state is None or report.state is self.can_controller:
            return
        self.can_controller = report.state
        self._event(self._open_cycle(), "can_controller", {"state": report.state.value, "classes": list(report.classes)})
        if report.state is ControllerState.BUS_OFF:
            reason = f"CAN controller bus-off on {self.where}"
            print(f"gateway: {reason}; FAULT (torque again only after a re-arm)", file=sys.stderr, flush=True)
            self._sup.fault(reason)

    def bus_error(self, direction: str, exc: Exception) -> None:
        """A failed receive or send: FAULT (the robot's watchdog zeroes its torque when our commands
        stop), one line on stderr per new cause, the count in the stats."""
        self._stats.bus_errors += 1
        reason = f"bus {direction} failed on {self.where}: {exc}"
        if self._sup.fault(reason):
            print(f"gateway: {reason}; FAULT, retrying the bus (torque again only after a re-arm)",
                  file=sys.stderr, flush=True)

    def reopen(self) -> None:
        """Close the dead bus object (once; its own errors ignored) and try to open a new one, waiting
        REOPEN_BACKOFF_S between attempts. The FAULT stays: torque again only after a re-arm."""
        from drivers.bus import close_bus

        if not self._bus_closed:
            close_bus(self.bus)
            self._bus_closed = True
        wait = self._reopen_at_s - time.monotonic()
        if wait > 0:
            time.sleep(min(wait, BUS_RETRY_S))
            return
        try:
            bus = self._reopen_bus()
        except Exception as exc:  # not there yet (unplugged, driver gone): try again later
            delay = REOPEN_BACKOFF_S[min(self._reopen_tries, len(REOPEN_BACKOFF_S) - 1)]
            if self._reopen_tries == 0:
                print(f"gateway: cannot reopen the bus on {self.where} yet ({exc}); retrying every "
                      f"{REOPEN_BACKOFF_S[0]}..{REOPEN_BACKOFF_S[-1]} s", file=sys.stderr, flush=True)
            self._reopen_tries += 1
            self._reopen_at_s = time.monotonic() + delay
            return
        self.bus, self._bus_closed, self._reopen_tries = bus, False, 0
        print(f"gateway: bus on {self.where} reopened; FAULT until re-armed", file=sys.stderr, flush=True)
        self._event(self._open_cycle(), "bus_reopened", {"bus": self.where})

    # ---- out ------------------------------------------------------------------------------------
    def send(self, frame: Any) -> float:
        """Encode and send ``frame``; returns the clock when it was handed to the bus."""
        if self.listen_only:
            return self.clock()
        return self.send_data(*self.frames.encode(frame))

    def send_data(self, cid: int, data: bytes) -> float:
        """Send one encoded frame; returns the clock when it was handed to the bus."""
        t_s = self.clock()
        self.recent_tx.add(cid, data)
        try:  # straight from (id, data) on a fast-I/O bus, else a Message (drivers.bus.TxMessages)
            self.tx.send(self.bus, cid, data)  # the MCAP log gets (id, data, fd), not the Message
        except can.CanError as exc:
            self.bus_error("send", exc)
            return t_s
        if self.mcap is not None:  # formatted by the log's thread (frame_record)
            self.mcap.log("/can/tx", time.time_ns(), (cid, data, cid in self.fd_ids))
        return t_s

    def send_command(self, k: int, tau: np.ndarray, enable: bool, tau_list: list[float] | None = None) -> float:
        """Cycle k's torque command (joints beyond the observed ones get 0); returns when it went out."""
        full = tuple(tau.tolist() if tau_list is None else tau_list) + self._unobserved_zeros
        if self.listen_only:
            t_s = self.clock()
        else:
            t_s = self.send_data(*self._pack_command(k % ALIVE_MODULO, full, enable))
        self.sent_tau, self.sent_cycle, self.sent_enable = tau, k, enable
        self.safe_alives.clear()
        self._stats.commands_sent += 1
        return t_s

    def send_safe_answer(self, alive: int) -> None:
        """The safe command (zero torque, enable off) for a SYNC that serves no cycle; a robot that
        takes it holds zero, and it is ours (not a second master's)."""
        self.send(self.cmd_type(alive, (0.0,) * self.layout.joints, False))
        self.safe_alives.add(alive)

    def send_heartbeat(self, k: int | None, state: GatewayState, rearm: bool, estop: bool) -> None:
        alive = 0 if k is None else k % ALIVE_MODULO
        self.send(Heartbeat(alive, state, rearm, estop))

    def second_master(self, detail: str) -> None:
        """Someone else commands the robot: FAULT, and an E-stop heartbeat, which stops the robot's
        torque whatever commands it takes (ours are zero, the other's may not be). One line per new cause."""
        reason = f"a second master on the bus: {detail}"
        if self._sup.fault(reason):
            print(f"gateway: {reason}; FAULT, E-stop sent to the robot", file=sys.stderr, flush=True)
        self.send(Heartbeat(0, GatewayState.FAULT, False, True))
