"""The hand-off from the cycle thread to a sink's thread (MCAP writer, Zenoh publisher).

The cycle only appends to a bounded deque: atomic under the GIL, no lock, no wake-up call,
about a tenth of a microsecond (``queue.Queue.put`` takes a lock and notifies a condition on
every item). The worker polls every ``poll_s``, drains in slices and yields the GIL after each
slice, so a cycle that wakes while the sink is busy waits for at most one slice, not a burst.

The cycle gate: while a cycle is open (its SYNC in, its command not yet out), the cycle thread sets
``CYCLE_GATE.busy`` and every worker waits before its next item (at most ``HOLD_OFF_MAX_S`` at a time):
otherwise a worker that took the GIL in a gap between two of the cycle's frames holds it when the next
frame arrives, and the cycle waits for it. The work is the same; it moves to the idle part of the period.
A held-off worker blocks on an event that the gate's opening sets (no GIL while it waits), where a poll
would wake it, and have it ask for the GIL, several times in an open cycle (CycleGate).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from typing import Any, Callable, Iterable, Iterator

from plumbing.cycle_gate import HoldOff

SLICE = 16  # items between two voluntary GIL hand-overs


class SinkWorker:
    """``put`` never blocks in real time; when ``max_items`` are pending it drops the new item, or
    the oldest (``drop_oldest``: a live stream wants the latest data), and counts it.

    ``wait_when_full``: lock-step and offline use, where no deadline exists and a lost record would
    make an exact run inexact: ``put`` waits for the worker to make room instead (back-pressure),
    which also bounds the memory a backlog can take (a 1 h lock-step soak ran ahead of its MCAP
    serializer and kept the allocator's high-water mark of a 200,000-record backlog)."""

    def __init__(self, handle: Callable[[Any], None], name: str, max_items: int, poll_s: float,
                 drop_oldest: bool = False, on_idle: Callable[[], None] | None = None,
                 wait_when_full: bool = False) -> None:
        self._handle = handle
        self._on_idle = on_idle
        self._items: deque[Any] = deque()
        self.max_items = max_items
        self.poll_s = poll_s
        self.drop_oldest = drop_oldest
        self.wait_when_full = wait_when_full
        self.handled = 0
        self.dropped = 0
        self.errors = 0
        self.last_error = ""
        self._closing = False
        self._hold = HoldOff()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def put(self, item: Any) -> bool:
        if self.wait_when_full:
            while len(self._items) >= self.max_items and self._thread.is_alive() and not self._closing:
                time.sleep(self.poll_s)  # the worker drains; a dead worker falls through to dropping
        if len(self._items) >= self.max_items:
            self.dropped += 1
            if not self.drop_oldest:
                return False
            try:
                self._items.popleft()
            except IndexError:
                pass
        self._items.append(item)
        return True

    def paced(self, parts: Iterable[Any]) -> Iterator[Any]:
        """The parts of one item (a cycle's samples) one by one, the gate's wait before each but the
        first: a cycle that opened meanwhile gets the GIL, the rest waits for its command."""
        for i, part in enumerate(parts):
            if i:
                self._hold_off()
            yield part

    def _hold_off(self) -> None:
        """Wait while the cycle is open: the worker's GIL time goes to the idle part of the period (HoldOff)."""
        self._hold(skip=self._closing)

    def _run(self) -> None:
        items = self._items
        while True:
            n = 0
            while items:
                self._hold_off()
                item = items.popleft()
                try:
                    self._handle(item)
                    self.handled += 1
                except Exception as exc:  # a failing sink is reported, never fatal
                    self.errors += 1
                    self.last_error = str(exc)
                n += 1
                if n % SLICE == 0:
                    time.sleep(0)  # let a waiting cycle thread take the GIL
            if self._on_idle is not None:
                self._hold_off()
                try:
                    self._on_idle()
                except Exception as exc:
                    self.errors += 1
                    self.last_error = str(exc)
            if self._closing and not items:
                return
            time.sleep(self.poll_s)

    def close(self, timeout_s: float | None = None) -> bool:
        """Handle what is pending, then stop; True if the worker finished within ``timeout_s``."""
        self._closing = True
        self._thread.join(timeout_s)
        return not self._thread.is_alive()
