"""Per-stage wall time of a real-time cycle, for either side of the bus (the robot's cycle uses it;
gateway/runtime/stages.py builds the gateway's on it, with its receive-latency stage).

Each stage boundary is one ``perf_counter_ns`` (~60 ns): the time since the previous boundary goes to
the stage that just ended. Rows go into a preallocated array (the last ``capacity`` cycles), so the
cycle allocates nothing for it; off (None), the cycle pays one ``is None`` test per boundary.
"""

from __future__ import annotations

import time
from array import array
from typing import Sequence

import numpy as np


class StageTable:
    def __init__(self, stages: Sequence[str], capacity: int = 200_000) -> None:
        self.stages = tuple(stages)
        self.n = len(self.stages)
        self.capacity = capacity
        self._rows = array("q", bytes(8 * self.n * capacity))  # ns, row-major; zeroed, preallocated
        self._acc = array("q", bytes(8 * self.n))  # the cycle being timed
        self.cycles = 0  # rows written (the last ``capacity`` kept)
        self._last = time.perf_counter_ns()

    def restart(self) -> None:
        """The cycle's clock starts now (what came before belongs to no stage)."""
        self._last = time.perf_counter_ns()

    def mark(self, stage: int) -> None:
        """The stage ``stage`` ended now."""
        now = time.perf_counter_ns()
        self._acc[stage] += now - self._last
        self._last = now

    def add(self, stage: int, ns: int) -> None:
        """A figure measured by other means (a lateness) for this cycle's ``stage``."""
        self._acc[stage] += ns

    def end_cycle(self) -> None:
        o = (self.cycles % self.capacity) * self.n
        self._rows[o:o + self.n] = self._acc
        for i in range(self.n):
            self._acc[i] = 0
        self.cycles += 1

    def table(self, skip: int = 0) -> np.ndarray:
        """(cycles kept, stages) in microseconds, from row ``skip`` on (oldest first while none wrapped)."""
        rows = np.frombuffer(self._rows, dtype=np.int64).reshape(self.capacity, self.n)
        return rows[min(skip, self.cycles, self.capacity):min(self.cycles, self.capacity)] / 1000.0

    def summary_line(self, who: str, own: Sequence[int], skip: int = 0) -> str:
        """One line: p50/p99 of each stage (us per cycle), then of the sum of the stages ``own``."""
        t = self.table(skip)
        if len(t) == 0:
            return f"{who}: stages: no cycle timed"
        parts = [f"{name} {np.percentile(t[:, i], 50):.1f}/{np.percentile(t[:, i], 99):.1f}"
                 for i, name in enumerate(self.stages)]
        s = t[:, list(own)].sum(axis=1)
        parts.append(f"own work {np.percentile(s, 50):.1f}/{np.percentile(s, 99):.1f}")
        return f"{who}: stages p50/p99 us per cycle over {len(t)} cycles: " + "; ".join(parts)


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
