"""A minimal stand-in for the gateway in robot-node tests: answers each SYNC with a command."""

from __future__ import annotations

import threading
from typing import Callable

import can

from drivers.codec import FrameDatabase
from drivers.frames import GatewayState, Heartbeat, Sync, TorqueCommand


class Responder(threading.Thread):
    """Answers SYNC(k) with TorqueCommand(alive=k mod 16); re-arms the robot first; stops on request."""

    def __init__(self, bus: can.BusABC, db: FrameDatabase, torque: Callable[[int], tuple[float, float, float]],
                 answer_until: int | None = None, corrupt_cycles: set[int] | None = None,
                 answer_from: int = 0) -> None:
        super().__init__(daemon=True)
        self.bus, self.db, self.torque = bus, db, torque
        self.answer_until = answer_until
        self.answer_from = answer_from  # a gateway still starting up: no commands before this cycle
        self.corrupt_cycles = corrupt_cycles or set()
        self.stop_flag = threading.Event()
        self.received: list[can.Message] = []
        self.rearm = True

    def run(self) -> None:
        sync_id = self.db.frame_id(Sync)
        cid, data = self.db.encode(Heartbeat(0, GatewayState.INACTIVE, False, False))  # the start handshake
        self.bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
        while not self.stop_flag.is_set():
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            self.received.append(msg)
            if msg.arbitration_id != sync_id:
                continue
            k = self.db.decode(sync_id, bytes(msg.data)).cycle
            if self.rearm:
                cid, data = self.db.encode(Heartbeat(k, GatewayState.ACTIVE, True, False))
                self.bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
                self.rearm = False
            if (self.answer_until is not None and k >= self.answer_until) or k < self.answer_from:
                continue
            cid, data = self.db.encode(TorqueCommand(k % 16, self.torque(k), True))
            if k in self.corrupt_cycles:
                data = bytes([data[0] ^ 0xFF]) + data[1:]
            self.bus.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
        # the frames the robot sent after the last SYNC this answered (the rest of that cycle's) are
        # still queued when the stop comes: kept, so a test sees every frame the robot sent
        while (msg := self.bus.recv(0)) is not None:
            self.received.append(msg)
