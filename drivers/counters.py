"""Alive-counter supervision per CAN ID: a repeated counter is a stale frame, a jump is frames lost."""

from __future__ import annotations

import enum
from dataclasses import dataclass

from drivers.errors import CounterError
from drivers.frames import ALIVE_MODULO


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
