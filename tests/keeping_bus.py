"""A python-can bus whose send() keeps the Message it was given, as a TappedBus's log queue does: the
case in which a sender must not reuse one Message per frame ID (tests of both sides' send paths)."""

from __future__ import annotations

import can


class KeepingBus(can.BusABC):
    def __init__(self) -> None:
        super().__init__(channel="keeping")
        self.sent: list[can.Message] = []

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def _recv_internal(self, timeout: float | None):
        return None, False
