"""Memory soak: lock-step robot and gateway in one process, MCAP and Zenoh (loopback)
on, for --minutes; prints the RSS after the first minute and at the end, the growth and its
extrapolation to one hour (goal: <= 20 MB over 1 h after the first minute).

    .venv/bin/python tests/benchmarks/bench_soak.py --minutes 10
"""

from __future__ import annotations

import argparse
import collections
import gc
import socket
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from plumbing.zenoh_session import ZenohSettings  # noqa: E402
from elastic_hil.app import run_in_process  # noqa: E402
from gateway.config import load_gateway_config  # noqa: E402
from virtual_robot.config import load_robot_config  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def object_counts() -> collections.Counter:
    """Live Python objects by type: a leak of Python objects shows here, a high-water mark of the
    allocator (RSS that a past backlog left behind) does not."""
    return collections.Counter(type(o).__name__ for o in gc.get_objects())


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    a = ap.parse_args()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rc = load_robot_config(CONFIGS / "robot.yaml")
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    gc = replace(gc, zenoh=replace(gc.zenoh, enabled=True, listen=(f"tcp/127.0.0.1:{port}",), connect=()))
    assert isinstance(gc.zenoh, ZenohSettings)
    marks: dict[str, tuple[float, float, int]] = {}
    counts: dict[str, collections.Counter] = {}
    t0 = time.monotonic()
    end_s = a.minutes * 60.0

    def stop() -> bool:
        return time.monotonic() - t0 > end_s

    def hook(k, robot, gateway, _stop) -> None:
        el = time.monotonic() - t0
        if "first_minute" not in marks and el >= 60.0:
            marks["first_minute"] = (el, rss_mb(), k)
            counts["first_minute"] = object_counts()
        if k % 20000 == 10000 and "first_minute" in marks:
            counts["last"] = object_counts()
        if k % 20000 == 0:  # the MCAP hand-off queue is bounded (200,000 records): a backlog is not a leak
            backlog = len(gateway.mcap._worker._items) if gateway.mcap is not None else 0
            print(f"  {el:7.0f} s  cycle {k:>9}  RSS {rss_mb():7.1f} MB  MCAP backlog {backlog} records  "
                  f"{gateway.state.value}{' (' + gateway.fault_reason + ')' if gateway.fault_reason else ''}", flush=True)

    with tempfile.TemporaryDirectory() as d:
        run = run_in_process(rc, gc, 10**9, Path(d) / "soak.mcap", zenoh=True, should_stop=stop, robot_hook=hook)
        el, rss_end = time.monotonic() - t0, rss_mb()
    k_end = run.robot.cycle
    if "first_minute" not in marks:
        print(f"ran {el:.0f} s ({k_end} cycles): too short for the after-the-first-minute figure")
        return
    t1, rss1, k1 = marks["first_minute"]
    growth = rss_end - rss1
    per_hour = growth / max(el - t1, 1e-9) * 3600.0
    print(f"cycles {k_end} in {el:.0f} s; RSS after the first minute {rss1:.1f} MB (cycle {k1}), at the end "
          f"{rss_end:.1f} MB: +{growth:.1f} MB over {el - t1:.0f} s, linear extrapolation {per_hour:.1f} MB/h "
          f"(goal <= 20 MB/h); gateway state {run.gateway.state.value}"
          + (f" ({run.gateway.fault_reason}; {run.gateway.stats.faults} faults)" if run.gateway.fault_reason else ""))
    if "last" in counts:
        grown = (counts["last"] - counts["first_minute"]).most_common(8)
        print(f"live Python objects {sum(counts['first_minute'].values())} after the first minute, "
              f"{sum(counts['last'].values())} late in the run; most grown types: {grown}")


if __name__ == "__main__":
    main()
