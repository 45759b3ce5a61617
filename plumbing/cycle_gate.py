"""The cycle gate: while a cycle is open (its SYNC in, its command not yet out), the cycle thread sets
``CYCLE_GATE.busy``, and every other thread of the process that does Python work beside the cycle (a
sink's worker, the move planner) waits at the gate before its next piece of work (``HoldOff``, at most
``HOLD_OFF_MAX_S`` at a time): otherwise a thread that took the GIL in a gap between two of the
cycle's frames holds it when the next frame arrives, and the cycle waits for it. The work is the
same; it moves to the idle part of the period.
"""

from __future__ import annotations

import threading
import time

HOLD_OFF_MAX_S = 2e-3  # a thread held off by the gate goes on after this at the latest (a cycle that never closes stops nothing)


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
