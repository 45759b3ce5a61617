"""Campaign throughput and overhead (prints figures, not pass/fail):
`python tests/benchmarks/bench_campaign.py [--runs 8] [--seconds 2.0]`.

- runs per minute on a Dask LocalCluster with 1 and with 2 worker processes, the same campaign of
  2 s lock-step runs (both sides on ``--engine``, native by default), and their ratio (goal >= 1.8x
  on 2 cores);
- overhead per run: the campaign's wall time per run minus the run's own time inside the worker
  (scheduling, transfer, result writing), against that run time (goal <= 5 %); and the same run
  called directly in this process, for comparison;
- what this machine's other tenants took meanwhile: load average and CPU steal from /proc/stat,
  and the cores the whole machine was busy on;
- on paper: runs per hour of a 100-core cluster from the measured per-run cost.
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import tempfile
import time
from pathlib import Path

import yaml


def cpu_counters() -> tuple[float, float, float]:
    """(busy, steal, total) jiffies of all CPUs since boot."""
    with open("/proc/stat") as f:
        v = [float(x) for x in f.readline().split()[1:]]
    user, nice, system, idle, iowait, irq, softirq, steal = (v + [0.0] * 8)[:8]
    return user + nice + system + irq + softirq, steal, sum(v[:8])


class Meter:
    def __enter__(self) -> "Meter":
        self.c0, self.t0, self.l0 = cpu_counters(), time.perf_counter(), os.getloadavg()[0]
        return self

    def __exit__(self, *exc: object) -> None:
        c1 = cpu_counters()
        self.wall_s = time.perf_counter() - self.t0
        d = [b - a for a, b in zip(self.c0, c1)]
        self.busy_cores = d[0] / d[2] * (os.cpu_count() or 1) if d[2] else 0.0
        self.steal_pct = 100 * d[1] / d[2] if d[2] else 0.0
        self.load = (self.l0 + os.getloadavg()[0]) / 2

    def line(self) -> str:
        return f"machine busy {self.busy_cores:.2f} of {os.cpu_count()} cores, steal {self.steal_pct:.1f} %, load {self.load:.2f}"


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--runs", type=int, default=8, help="runs per measurement")
    p.add_argument("--seconds", type=float, default=2.0, help="simulated seconds per run")
    p.add_argument("--engine", choices=("native", "python"), default="native",
                   help="the robot's and the gateway's engine in every run")
    args = p.parse_args()

    from distributed import Client

    from elastic_hil.campaign import execute_run, load_campaign, local_cluster, run_campaign

    tmp = Path(tempfile.mkdtemp(prefix="bench-campaign-"))
    f = tmp / "bench.yaml"
    f.write_text(yaml.safe_dump({"name": "bench", "base": "control_long_fullstate", "run_s": args.seconds,
                                 "keep": "none", "grid": {"seed": list(range(1, args.runs + 1))},
                                 "scenario": {"gateway": {"engine": args.engine},
                                              "robot": {"node": {"engine": args.engine}}}}))
    c = load_campaign(f)
    print(f"campaign: {args.runs} lock-step runs of {args.seconds:g} s (control_long_fullstate, 3 joints, "
          f"{args.engine} engine on both sides), {os.cpu_count()} CPUs here")

    execute_run(c.specs()[0])  # imports and first-use costs, paid once per worker in a campaign too
    with Meter() as m0:
        direct = [execute_run(s)["wall_s"] for s in c.specs()[1:3]]
    print(f"direct, in this process: {statistics.mean(direct):.2f} s per run; {m0.line()}")

    per_min, over, cpu, wall_in = {}, {}, {}, {}
    for workers in (1, 2):
        with local_cluster(workers) as cluster, Client(cluster) as client:
            client.run(lambda: __import__("elastic_hil.campaign"))  # imports paid once per worker, as in a campaign
            with Meter() as m:
                res = run_campaign(c, tmp / f"w{workers}", client=client, progress=False, report=False)
        for r in res.rows:
            assert r["status"] == "ok", r["reason"]
        t = list(csv.DictReader(open(tmp / f"w{workers}" / "timings.csv")))
        walls, cpus = [float(r["wall_s"]) for r in t], [float(r["cpu_s"]) for r in t]
        per_min[workers] = 60.0 * len(walls) / m.wall_s
        # the campaign's wall time per run beyond the runs' own (back to back on each worker)
        over[workers] = (m.wall_s - sum(walls) / workers) / len(walls)
        cpu[workers], wall_in[workers] = statistics.mean(cpus), statistics.mean(walls)
        print(f"{workers} worker(s): {per_min[workers]:.1f} runs/min ({m.wall_s:.1f} s for {len(walls)} runs; per run "
              f"{wall_in[workers]:.2f} s wall, {cpu[workers]:.2f} s CPU inside the worker); {m.line()}")
    mean_run = wall_in[1]
    cores_per_run = cpu[1] / wall_in[1]
    print(f"throughput 2 vs 1 worker, measured: {per_min[2] / per_min[1]:.2f}x (goal >= 1.8x; the machine's other "
          f"tenants take their share, see load above)")
    print(f"CPU per run {cpu[1]:.2f} s with 1 worker, {cpu[2]:.2f} s with 2 (robot thread, gateway thread, MCAP writer "
          f"process): runs per CPU-minute {60.0 / cpu[1]:.1f} and {60.0 / cpu[2]:.1f}; one run kept {cores_per_run:.2f} "
          f"cores busy (below its idle value where the machine is shared)")
    print(f"overhead per run (1 worker: campaign wall per run - run time in the worker): {1e3 * over[1]:.0f} ms = "
          f"{100 * over[1] / mean_run:.1f} % of a {args.seconds:g} s lock-step run ({mean_run:.2f} s wall) (goal <= 5 %); "
          f"2 workers: {1e3 * over[2]:.0f} ms; the same run called directly here: {statistics.mean(direct):.2f} s")
    print(f"on paper, 100 cores: {100 * 3600 / cpu[1]:,.0f} runs/hour ({100 / cores_per_run:.0f} workers of "
          f"{cores_per_run:.2f} cores, {cpu[1]:.2f} CPU-s per run)")


if __name__ == "__main__":
    main()
