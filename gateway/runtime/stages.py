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

from plumbing.stage_table import StageTable

STAGES = ("receive", "decode + assembly", "rx frame hand-off", "requests + hold", "estimation glue",
          "native call", "limits + safety", "event heartbeat", "command encode + send", "stats + sink hand-off",
          "periodic heartbeat")
(RECEIVE, DECODE, RX_SINK, REQUESTS, GLUE, NATIVE, LIMITS, EVENT_HB, SEND, SINKS, PERIODIC_HB) = range(len(STAGES))
ENV = "ELASTIC_HIL_STAGES"


def from_environment() -> "StageTimes | None":
    return StageTimes() if os.environ.get(ENV, "") not in ("", "0") else None


class StageTimes(StageTable):
    """plumbing.stage_table.StageTable with the gateway's stages, its receive latency and the native
    call split out of the glue."""

    def __init__(self, capacity: int = 200_000) -> None:
        super().__init__(STAGES, capacity)
        self.native_ns = 0  # set by the engine around its native call (gateway.runtime.update)

    def frame(self, kernel_timestamp_s: float | None) -> None:
        """A frame came out of recv(): its receive latency; the cycle's own clock restarts here."""
        now = time.perf_counter_ns()
        if kernel_timestamp_s:
            self._acc[RECEIVE] += max(0, time.time_ns() - int(kernel_timestamp_s * 1e9))
        self._last = now

    def split_native(self) -> None:
        """The engine's native call out of the glue stage just marked."""
        ns, self.native_ns = self.native_ns, 0
        self._acc[GLUE] -= ns
        self._acc[NATIVE] += ns

    def summary_line(self) -> str:  # type: ignore[override]
        """One line: p50/p99 of each stage (us per cycle), then of their sum without receive."""
        return super().summary_line("gateway", own=range(1, self.n))
