"""Where the gateway's cycle spends its time in the real loop: per-stage wall time of each cycle,
switched on by ``ELASTIC_HIL_STAGES=1`` (or ``Gateway(..., stage_times=StageTimes())``); off, the
cycle pays one ``is None`` test per stage boundary.

Each stage boundary is one ``perf_counter_ns`` (~60 ns): the time since the previous boundary goes to
the stage that just ended. A cycle's row is the sum over the frames of that cycle (SYNC, sensor frames,
STATUS) and its processing; rows go into a preallocated array (the last ``capacity`` cycles), so the
cycle allocates nothing for it. ``receive`` is the one stage not timed by the cycle's own clock: from
the frame's kernel receive timestamp to ``recv()`` returning it (the wake-up of this process, the GIL,
python-can's unpacking), summed over the cycle's frames.
"""

from __future__ import annotations

import os
import time
from array import array

import numpy as np

STAGES = ("receive", "decode + assembly", "rx frame hand-off", "requests + hold", "estimation glue",
          "native call", "limits + safety", "event heartbeat", "command encode + send", "stats + sink hand-off",
          "periodic heartbeat")
(RECEIVE, DECODE, RX_SINK, REQUESTS, GLUE, NATIVE, LIMITS, EVENT_HB, SEND, SINKS, PERIODIC_HB) = range(len(STAGES))
ENV = "ELASTIC_HIL_STAGES"


def from_environment() -> "StageTimes | None":
    return StageTimes() if os.environ.get(ENV, "") not in ("", "0") else None


class StageTimes:
    def __init__(self, capacity: int = 200_000) -> None:
        self.n = len(STAGES)
        self.capacity = capacity
        self._rows = array("q", bytes(8 * self.n * capacity))  # ns, row-major; zeroed, preallocated
        self._acc = array("q", bytes(8 * self.n))  # the cycle being timed
        self.cycles = 0  # rows written (the last ``capacity`` kept)
        self._last = time.perf_counter_ns()
        self.native_ns = 0  # set by the engine around its native call (gateway.estimation)

    def frame(self, kernel_timestamp_s: float | None) -> None:
        """A frame came out of recv(): its receive latency; the cycle's own clock restarts here."""
        now = time.perf_counter_ns()
        if kernel_timestamp_s:
            self._acc[RECEIVE] += max(0, time.time_ns() - int(kernel_timestamp_s * 1e9))
        self._last = now

    def restart(self) -> None:
        self._last = time.perf_counter_ns()

    def mark(self, stage: int) -> None:
        """The stage ``stage`` ended now."""
        now = time.perf_counter_ns()
        self._acc[stage] += now - self._last
        self._last = now

    def split_native(self) -> None:
        """The engine's native call out of the glue stage just marked."""
        ns, self.native_ns = self.native_ns, 0
        self._acc[GLUE] -= ns
        self._acc[NATIVE] += ns

    def end_cycle(self) -> None:
        o = (self.cycles % self.capacity) * self.n
        self._rows[o:o + self.n] = self._acc
        for i in range(self.n):
            self._acc[i] = 0
        self.cycles += 1

    def table(self) -> np.ndarray:
        """(cycles kept, stages) in microseconds."""
        rows = np.frombuffer(self._rows, dtype=np.int64).reshape(self.capacity, self.n)
        return rows[:min(self.cycles, self.capacity)] / 1000.0

    def summary_line(self) -> str:
        """One line: p50/p99 of each stage (us per cycle), then of their sum without receive."""
        t = self.table()
        if len(t) == 0:
            return "gateway: stages: no cycle timed"
        parts = [f"{name} {np.percentile(t[:, i], 50):.1f}/{np.percentile(t[:, i], 99):.1f}"
                 for i, name in enumerate(STAGES)]
        own = t[:, 1:].sum(axis=1)
        parts.append(f"own work {np.percentile(own, 50):.1f}/{np.percentile(own, 99):.1f}")
        return f"gateway: stages p50/p99 us per cycle over {len(t)} cycles: " + "; ".join(parts)


def parse_summary(line: str) -> dict[str, tuple[float, float]]:
    """The stage figures of ``summary_line`` back: name -> (p50, p99)."""
    body = line.split(": ", 2)[-1]
    out = {}
    for part in body.split("; "):
        name, _, fig = part.rpartition(" ")
        p50, _, p99 = fig.partition("/")
        try:
            out[name] = (float(p50), float(p99))
        except ValueError:
            continue
    return out
