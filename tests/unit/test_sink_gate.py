"""The sinks' cycle gate (plumbing.sink_worker.CycleGate): a held-off worker blocks on an event, woken
by the gate's opening (not by a poll, not only by its timeout); the cycle pays for a wake-up only when
a worker waits. Real threads; every wait has a margin of seconds (a loaded host)."""

from __future__ import annotations

import threading
import time

from plumbing.cycle_gate import HOLD_OFF_MAX_S, CycleGate
from plumbing.sink_worker import SinkWorker


def _waiter(gate: CycleGate, timeout_s: float, out: list[float]) -> threading.Thread:
    def run() -> None:
        t0 = time.monotonic()
        gate.wait_open(timeout_s)
        out.append(time.monotonic() - t0)
    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def test_open_wakes_a_held_off_worker_long_before_its_timeout() -> None:
    gate = CycleGate()
    gate.busy = True
    waited: list[float] = []
    th = _waiter(gate, 60.0, waited)
    deadline = time.monotonic() + 10.0
    while not gate._waiting and time.monotonic() < deadline:
        time.sleep(0.001)
    assert gate._waiting, "the worker never began to wait"
    time.sleep(0.05)
    assert th.is_alive()  # still held off while busy
    gate.open()
    th.join(20.0)
    assert not th.is_alive() and waited[0] < 30.0  # woken by open(), not by its 60 s timeout
    assert not gate._waiting


def test_an_open_gate_does_not_hold_off_and_opening_without_waiters_signals_nothing() -> None:
    gate = CycleGate()
    gate.busy = True
    gate.open()
    assert not gate.busy and not gate._opened.is_set()  # no worker waited: no event work on the cycle
    waited: list[float] = []
    _waiter(gate, 60.0, waited).join(20.0)
    assert waited and waited[0] < 30.0  # busy is False: returns at once, whatever the event says


def test_a_worker_held_off_by_the_module_gate_runs_its_items_once_the_gate_opens() -> None:
    from plumbing import cycle_gate as cg

    got: list[int] = []
    cg.CYCLE_GATE.busy = True
    w = SinkWorker(got.append, "gate-open-test", 100, 0.001)
    try:
        w.put(1)
        time.sleep(0.2)  # past HOLD_OFF_MAX_S: the first item goes on at its cap even with the gate closed
        assert HOLD_OFF_MAX_S < 0.2
        cg.CYCLE_GATE.open()
        w.put(2)
        deadline = time.monotonic() + 20.0
        while len(got) < 2 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert got == [1, 2]
    finally:
        cg.CYCLE_GATE.open()
        w.close(5.0)
