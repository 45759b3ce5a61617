"""The gateway's counters and timing figures: fixed-memory latency histograms, the run's stats, and
the frames it sent lately (to tell its own echoes from a second master's frames)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

RECENT_WINDOW = 10_000  # raw latencies kept (benchmarks slice them); percentiles come from the histograms
# our own frames remembered to tell their echoes (udp_multicast loops them back) from a second master's:
# about 1 s of them, so a gateway whose receive queue lags behind a stall (this host: tens of ms) does
# not take its own echoes for another master (16 of them did, and each E-stop heartbeat it then sent
# was one more echo to miss)
RECENT_TX_FRAMES = 2048


class RecentFrames:
    """The last ``size`` (id, data) pairs sent, with O(1) membership (a deque's ``in`` is O(size))."""

    def __init__(self, size: int) -> None:
        self._order: deque[tuple[int, bytes]] = deque()
        self._count: dict[tuple[int, bytes], int] = {}
        self.size = size

    def add(self, can_id: int, data: bytes) -> None:
        key = (can_id, data)
        order, count = self._order, self._count
        order.append(key)
        count[key] = count.get(key, 0) + 1
        if len(order) > self.size:
            old = order.popleft()
            left = count[old] - 1
            if left:
                count[old] = left
            else:
                del count[old]

    def seen(self, can_id: int, data: bytes) -> bool:
        return (can_id, data) in self._count

    def __contains__(self, key: tuple[int, bytes]) -> bool:
        return key in self._count


class LogHistogram:
    """Counts in geometric bins (1 % wide, 0.1 us .. 100 s): percentiles of a run of any length within
    1 % in fixed memory (2085 counts, under 80 kB), where a window of raw samples grew to 46 MB over 600 s."""

    LO, RATIO, BINS = 0.1, 1.01, 2084

    def __init__(self) -> None:
        # a list of Python ints, counted into by add (a numpy element's get and set are Python-level calls,
        # twice a cycle); ``counts`` is the same as an array
        self._counts = [0] * (self.BINS + 1)  # the last bin: everything below LO
        self.n = 0
        self.max = 0.0
        self._log_ratio = math.log(self.RATIO)

    @property
    def counts(self) -> np.ndarray:
        return np.array(self._counts, dtype=np.int64)

    def add(self, v: float) -> None:
        if v > self.LO:
            i = min(int(math.log(v / self.LO) / self._log_ratio), self.BINS - 1)
        else:
            i = self.BINS
        self._counts[i] += 1
        self.n += 1
        if v > self.max:
            self.max = v

    def percentile(self, p: float) -> float:
        """The upper edge of the bin holding the p-th percentile (0 when empty)."""
        if self.n == 0:
            return 0.0
        order = np.concatenate(([self.BINS], np.arange(self.BINS)))  # below LO first
        cum = np.cumsum(self.counts[order])
        j = int(np.searchsorted(cum, p / 100.0 * self.n, side="left"))
        b = order[min(j, self.BINS)]
        return 0.0 if b == self.BINS else min(self.LO * self.RATIO ** (b + 1), self.max)


@dataclass
class Stats:
    cycles: int = 0
    commands_sent: int = 0
    overruns: int = 0
    faults: int = 0
    incomplete_samples: int = 0
    bus_errors: int = 0  # failed receives and sends (an adapter gone, a full TX queue)
    error_frames: int = 0  # the CAN controller's error reports (SocketCAN error frames)
    requests_refused: int = 0  # every *_refused event (bad, in FAULT, E-stop latched, queue full)
    # CPU time of Gateway.run: the whole process (sink threads too) and the cycle's thread alone
    cpu_process_ns: int = 0
    cpu_thread_ns: int = 0
    cpu_cycles: int = 0
    # the whole run as histograms (fixed memory), the last RECENT_WINDOW raw values beside them
    latency_hist: LogHistogram = field(default_factory=LogHistogram)
    compute_hist: LogHistogram = field(default_factory=LogHistogram)
    latency_us: deque[float] = field(default_factory=lambda: deque(maxlen=RECENT_WINDOW))
    compute_us: deque[float] = field(default_factory=lambda: deque(maxlen=RECENT_WINDOW))

    def add(self, latency_us: float | None, compute_us: float) -> None:
        if latency_us is not None:
            self.latency_hist.add(latency_us)
            self.latency_us.append(latency_us)
        self.compute_hist.add(compute_us)
        self.compute_us.append(compute_us)

    def summary(self) -> dict[str, Any]:
        lat, comp = self.latency_hist, self.compute_hist
        return {"cycles": self.cycles, "commands_sent": self.commands_sent, "overruns": self.overruns,
                "faults": self.faults, "incomplete_samples": self.incomplete_samples, "bus_errors": self.bus_errors,
                "error_frames": self.error_frames, "requests_refused": self.requests_refused,
                "latency_us_p50": lat.percentile(50), "latency_us_p99": lat.percentile(99),
                "latency_us_max": lat.max, "compute_us_p50": comp.percentile(50),
                "compute_us_p99": comp.percentile(99),
                "cpu_us_per_cycle": self.cpu_process_ns / 1e3 / max(self.cpu_cycles, 1),
                "cycle_thread_cpu_us_per_cycle": self.cpu_thread_ns / 1e3 / max(self.cpu_cycles, 1)}
