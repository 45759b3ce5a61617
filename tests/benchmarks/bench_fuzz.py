"""Fuzz figures: N fuzzed frames and M fuzzed requests through the gateway's real cycle
(tests/fuzz_gateway.py). Prints crashes, limit violations and the share of bad inputs counted.

    .venv/bin/python tests/benchmarks/bench_fuzz.py --frames 1000000 --requests 100000
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tests.fuzz_gateway import fuzz  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--requests", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    t0 = time.perf_counter()
    res, gw = fuzz(a.frames, a.requests, a.seed, channel="bench-fuzz")
    wall = time.perf_counter() - t0
    counted = 100.0 * (res.bad_frames - res.bad_uncounted) / max(res.bad_frames, 1)
    print(f"frames {res.frames} (bad {res.bad_frames}, counted {counted:.3f} %), requests {res.requests} "
          f"(refused {res.requests_refused}), commands {res.commands}")
    print(f"exceptions {len(res.exceptions)}, torque-limit violations {res.limit_violations}, rate-limit violations "
          f"{res.rate_violations}, enabled while not ACTIVE {res.enabled_not_active}")
    print(f"frame errors {gw.assembler.errors.__dict__}")
    print(f"wall {wall:.1f} s ({res.frames / wall:,.0f} frames/s)")


if __name__ == "__main__":
    main()
