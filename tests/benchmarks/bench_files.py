"""Figures for the file and authority paths (printed, not pass/fail):
`python tests/benchmarks/bench_files.py [--cycles N]`.

- the MCAP serializer: one orjson call per batch (what it does) vs one per record (what it falls back
  to for a batch that holds a record that cannot be serialized), same records, same run
- reading an MCAP: the mcap library's reader (no CRC check) vs read_mcap (chunk, data-section and
  summary CRCs and message indexes checked), same file
- the authority: the cost of one decision and of the per-cycle lease check
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from plumbing.jsonenc import dumps
from gateway.runtime.authority import ControlAuthority
from gateway.sinks.mcap_reader import read_mcap

ROOT = Path(__file__).resolve().parents[2]


def _records(cycles: int) -> list[tuple[str, int, dict]]:
    rng = np.random.default_rng(0)
    out = []
    for k in range(cycles):
        v = rng.standard_normal(3)
        out += [("/estimate", k, {"cycle": k, "theta": v, "q": v, "dtheta": v, "dq": v, "ddq": v, "sigma_min": 0.4}),
                ("/command", k, {"cycle": k, "tau_m": v, "q_d": v, "mode": "ACTIVE", "controller": "full_state"}),
                ("/can/rx", k, {"id": 0x0A0, "extended": False, "fd": False, "dlc": 8, "data": "00" * 8})]
    return out


def bench_serializer(cycles: int) -> tuple[float, float]:
    recs = _records(cycles)
    t0 = time.perf_counter()
    for i in range(0, len(recs), 30):  # a batch: about ten cycles' records
        dumps(recs[i:i + 30])
    batch_us = (time.perf_counter() - t0) / len(recs) * 1e6
    t0 = time.perf_counter()
    for i in range(0, len(recs), 30):
        b"[" + b",".join(dumps(list(r)) for r in recs[i:i + 30]) + b"]"
    record_us = (time.perf_counter() - t0) / len(recs) * 1e6
    return batch_us, record_us


def bench_read(cycles: int) -> tuple[int, int, float, float]:
    from mcap.reader import make_reader

    from elastic_hil.app import run_in_process
    from gateway.config import load_gateway_config
    from virtual_robot.config import load_robot_config

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "run.mcap"
        run_in_process(load_robot_config(ROOT / "configs" / "robot.yaml"),
                       load_gateway_config(ROOT / "configs" / "gateway.yaml"), cycles, path, channel="bench-files")
        t0 = time.perf_counter()
        with open(path, "rb") as f:
            n_lib = sum(1 for _ in make_reader(f).iter_messages())
        lib_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        n_checked = len(read_mcap(path).messages)
        checked_s = time.perf_counter() - t0
    return n_lib, n_checked, lib_s, checked_s


def bench_authority(n: int) -> tuple[float, float]:
    a = ControlAuthority(lease_cycles=1000)
    a.decide("arm", {"client": "alice"}, 0)
    t0 = time.perf_counter()
    for k in range(n):
        a.decide("torque", {"tau_m": [1.0, 2.0, 3.0], "client": "alice"}, k)
    decide_us = (time.perf_counter() - t0) / n * 1e6
    t0 = time.perf_counter()
    for k in range(n):
        a.expire(k)
    expire_us = (time.perf_counter() - t0) / n * 1e6
    return decide_us, expire_us


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--cycles", type=int, default=3000)
    args = p.parse_args()
    batch_us, record_us = bench_serializer(args.cycles * 3)
    print(f"MCAP serializer: {batch_us:.2f} us/record one call per batch, {record_us:.2f} us/record one call per "
          f"record, the fallback for a failing batch (ratio {record_us / batch_us:.2f})")
    n_lib, n_checked, lib_s, checked_s = bench_read(args.cycles)
    print(f"MCAP read, {args.cycles} cycles: mcap reader {n_lib} messages in {lib_s * 1e3:.0f} ms (no CRC check), "
          f"read_mcap {n_checked} in {checked_s * 1e3:.0f} ms, every CRC checked (ratio {checked_s / lib_s:.2f})")
    decide_us, expire_us = bench_authority(200_000)
    print(f"authority: {decide_us:.2f} us per request decided, {expire_us:.3f} us per cycle for the lease check")


if __name__ == "__main__":
    main()
