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

SLICE = 16  # items between two voluntary GIL hand-overs
HOLD_OFF_MAX_S = 2e-3  # a worker held off by the gate goes on after this at the latest (a cycle that never closes stops nothing)


class CycleGate:
    """Set by the gateway's cycle thread: ``busy`` True from a cycle's SYNC until its command is out.

    ``busy`` is a plain attribute (the cycle thread writes it at every frame); the cycle thread opens the
    gate with ``open()``, which also wakes the workers held off (only if there are any: a cycle without
    sinks pays one test). A held-off worker blocks in ``wait_open`` on an event (no GIL while it waits)
    that it clears itself before it looks at ``busy`` once more, so the cycle thread never clears it:
    closing the gate costs the cycle a store, opening it a set() when someone waits. Written to False
    directly (tests), a held-off worker goes on at the end of its HOLD_OFF_MAX_S; so does one whose
    wake-up another worker's clear() took between its look at ``busy`` and its wait (rare, and never
    more than that bound: the sink is late, nothing is lost)."""

    def __init__(self) -> None:
        self.busy = False
        self._opened = threading.Event()
        self._waiting: set[int] = set()  # the workers in wait_open (set.add/discard: atomic under the GIL)

    def open(self) -> None:
        self.busy = False
        if self._waiting:
            self._opened.set()

    def wait_open(self, timeout_s: float) -> None:
        """Block (GIL released) until ``open()`` or ``timeout_s``; returns at once if the gate is open."""
        me = threading.get_ident()
        self._waiting.add(me)
        try:
            self._opened.clear()
            if self.busy:  # looked at after the clear: an open() from now on sets the event again
                self._opened.wait(timeout_s)
        finally:
            self._waiting.discard(me)


CYCLE_GATE = CycleGate()


class HoldOff:
    """A background thread's wait at the gate (a sink worker before each item, the move planner between
    samples): while the cycle is open, block until it closes, at most HOLD_OFF_MAX_S per opening. A cycle
    held open long (a frame lost, a robot stalled) gets one wait, then the thread runs on until the gate
    has been seen open again: a background thread is slowed, never stopped. One per thread."""

    def __init__(self, gate: CycleGate = CYCLE_GATE) -> None:
        self._gate = gate
        self._held_since: float | None = None  # when the gate began holding this thread off

    def __call__(self, skip: bool = False) -> None:
        """Wait while the cycle is open (``skip``: go on at once, as a closing sink does)."""
        gate = self._gate
        if not gate.busy or skip:
            self._held_since = None
            return
        now = time.monotonic()
        if self._held_since is None:
            self._held_since = now
        left = self._held_since + HOLD_OFF_MAX_S - now
        if left > 0:
            gate.wait_open(left)
        if not gate.busy:
            self._held_since = None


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
