"""The hand-off from the cycle to the sinks: it never blocks, its bound holds, and it drops the
right end when full (MCAP keeps what came first, a live Zenoh stream keeps the latest)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from plumbing.jsonenc import dumps
from plumbing.sink_worker import SinkWorker


@pytest.mark.parametrize("drop_oldest", [False, True])
def test_a_stuck_sink_never_blocks_put_and_drops_the_right_end(drop_oldest: bool) -> None:
    release = threading.Event()
    seen: list[int] = []

    def handle(item: int) -> None:
        release.wait(10)  # the sink is stuck (a full disk, a slow network) until released
        seen.append(item)

    w = SinkWorker(handle, "test-sink", max_items=10, poll_s=0.001, drop_oldest=drop_oldest)
    w.put(0)
    deadline = time.time() + 5
    while len(w._items) and time.time() < deadline:
        time.sleep(0.001)  # until the worker has taken item 0 and is stuck in it
    producer = threading.Thread(target=lambda: [w.put(i) for i in range(1, 26)])
    producer.start()
    producer.join(5)
    # all 25 puts returned while the sink is still stuck in item 0: put never waits for the sink
    assert not producer.is_alive() and seen == [] and not release.is_set()
    release.set()
    assert w.close(5)
    assert w.dropped == 15 and w.handled == 11
    assert seen == [0] + (list(range(16, 26)) if drop_oldest else list(range(1, 11)))


def test_a_lossless_sink_makes_the_producer_wait_and_keeps_every_item_within_its_bound() -> None:
    # lock-step and replay: no deadline, so a slow sink slows the producer instead of losing data,
    # and the backlog (the memory it takes) never exceeds max_items
    seen: list[int] = []
    peak = [0]
    w = SinkWorker(lambda i: (time.sleep(0.0005), seen.append(i)), "test-sink", max_items=8, poll_s=0.001,
                   wait_when_full=True)
    for i in range(200):
        w.put(i)
        peak[0] = max(peak[0], len(w._items))
    assert w.close(10)
    assert seen == list(range(200)) and w.dropped == 0 and peak[0] <= 8


def test_sink_json_takes_numpy_and_writes_valid_json_for_non_finite_values() -> None:
    out = dumps({"theta": np.array([0.1, -2.5e-7, 3.0]), "sigma_min": float("nan"), "cycle": np.int64(7)})
    assert out == b'{"theta":[0.1,-2.5e-7,3.0],"sigma_min":null,"cycle":7}'
