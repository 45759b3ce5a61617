"""Running a campaign: one run as a pure function of its task description (``execute_run``: scenario,
plant, lock-step run, figures of merit, never raises), the Dask ``distributed`` cluster, the
submit/gather loop, and ``run_campaign`` (resume, the table, the report)."""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
import time
import traceback
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping, Sequence

import numpy as np

from elastic_hil.campaign.report import write_report
from elastic_hil.campaign.scenario import bus_faults, build_scenario, gateway_gains_check, plant_description
from elastic_hil.campaign.schema import Campaign
from elastic_hil.campaign.store import McapKeeper, ResultStore, write_table

if TYPE_CHECKING:
    from distributed import LocalCluster

    from elastic_hil.scenario import Scenario


def joint_errors(run: Any) -> dict[str, float]:
    """RMS and peak estimation errors of q, q' and the torsion theta - q per joint, from 0.1 s on."""
    skip = run.t_s >= 0.1
    out: dict[str, float] = {}
    tors_e = (run.est["theta"] - run.est["q"]) - (run.truth["theta"] - run.truth["q"])
    errs = {"q": run.est["q"] - run.truth["q"], "dq": run.est["dq"] - run.truth["dq"], "torsion": tors_e}
    for name, e in errs.items():
        e = e[skip]
        for j in range(e.shape[1]):
            out[f"rms_err_{name}_j{j + 1}"] = float(np.sqrt(np.mean(np.square(e[:, j]))))
            out[f"peak_err_{name}_j{j + 1}"] = float(np.max(np.abs(e[:, j])))
    return out


def figures_of_merit(run: Any, gc: Any, truth: Any, sc: Any) -> dict[str, float]:
    """The report's figures of merit of one run as flat table columns, from ``elastic_hil.report.metrics``
    (either of its two forms: the single-joint one, or the per-joint, per-estimator one with response
    and vibration separated), plus ``joint_errors`` (observer (12), per joint, from 0.1 s on)."""
    import inspect
    from elastic_hil import report

    nan = float("nan")
    if "step" in inspect.signature(report.metrics).parameters:
        m = report.metrics(run, gc.move, gc.nominal, truth, sc.is_step(), 1.0 / gc.bus.cycle_hz)
        resp = m.get("response") or {}
        j = int(m.get("joint", gc.move.joint)) - 1
        row: dict[str, float] = {"residual_p2p": resp.get("residual_vibration_p2p", nan),
                                 "residual_rms": resp.get("residual_vibration_rms", nan),
                                 "overshoot": resp.get("overshoot", nan), "rise_s": resp.get("rise_s", nan),
                                 "settling_s": resp.get("settling_s", nan), "rms_tracking": m["rms_tracking"],
                                 "peak_tracking": m.get("peak_tracking", nan), "peak_dq": m["peak_dq"][j],
                                 "peak_torsion": m["peak_torsion"][j], "torsion_swing": m["torsion_swing"][j]}
        for est, errs in m["estimation"].items():  # per estimator: "error vs mismatch per estimator" maps
            for name, vals in errs.items():
                for i, v in enumerate(vals):
                    row[f"{est}.{name}_j{i + 1}"] = float(v)
    else:
        m = report.metrics(run, gc.move.joint, gc.move.amplitude_rad, gc.move.start_s + gc.move.duration_s)
        row = {k: float(m[k]) for k in sorted(m)}
    row.update(joint_errors(run))
    return {k: float(v) for k, v in row.items()}


def _refusals(mcap: Path) -> int:
    from mcap.reader import make_reader
    count = 0
    with open(mcap, "rb") as f:
        for _s, _ch, msg in make_reader(f).iter_messages(topics=["/events"]):
            if json.loads(msg.data).get("kind", "").endswith("_refused"):
                count += 1
    return count


def execute_run(spec: Mapping[str, Any]) -> dict[str, Any]:
    """One campaign run, a pure function of ``spec`` (parameters and seed): never raises. Returns
    {"key", "status": ok | failed | timeout | refused, "reason", "row": {...}, "wall_s", "mcap": bytes | None}."""
    from elastic_hil.app import run_in_process
    from elastic_hil.report import load_run
    from gateway.control.controllers import UnsafeGainError

    t0, c0 = time.perf_counter(), _cpu_s()
    out: dict[str, Any] = {"key": spec["key"], "status": "ok", "reason": "", "row": {}, "mcap": None}
    tmp = Path(tempfile.mkdtemp(prefix="elastic-hil-campaign-"))
    try:
        sc, rc, gc, cycles = _prepare_run(spec)
        try:
            gains = gateway_gains_check(gc)
        except UnsafeGainError as e:
            out.update(status="refused", reason=f"gains refused before the run: {e}")
            return out
        if gains is not None and not gc.controller.gains:
            gc = replace(gc, controller=replace(gc.controller, gains={k: np.asarray(v) for k, v in gains.items()}))
        deadline = time.monotonic() + float(spec["timeout_s"])
        mcap = tmp / "run.mcap"
        r = run_in_process(rc, gc, cycles, mcap, lockstep=sc.lockstep, should_stop=lambda: time.monotonic() > deadline)
        done = r.robot.stats.cycles
        if done < cycles:
            out.update(status="timeout", reason=f"timed out after {spec['timeout_s']:g} s at cycle {done} of {cycles}")
        row: dict[str, Any] = {}
        try:
            with warnings.catch_warnings(), np.errstate(all="ignore"):
                warnings.simplefilter("ignore", RuntimeWarning)  # a short or stopped run: empty windows are NaN
                run = load_run(mcap, gc.bus.cycle_hz)
                row = figures_of_merit(run, gc, rc.description, sc)
        except (ValueError, IndexError):
            if out["status"] == "ok":
                raise
            # a run stopped early may hold too few cycles for figures: its status and reason say why
        row.update(_run_counts(r, mcap))
        out["row"] = row
        if spec.get("keep_mcap"):
            out["mcap"] = mcap.read_bytes()
    except Exception as e:  # a run that raises is a result, not the end of the campaign
        out.update(status="failed", reason=f"{type(e).__name__}: {e}",
                   traceback="".join(traceback.format_exception(e))[-4000:])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        out["wall_s"] = time.perf_counter() - t0
        out["cpu_s"] = _cpu_s() - c0  # this process's threads and the MCAP writer it started and reaped
    return out


def _prepare_run(spec: Mapping[str, Any]) -> tuple[Scenario, Any, Any, int]:
    """The run's scenario, the robot's config (its plant with the run's mismatch and bus faults, the
    lock-step wait), the gateway's config, and the number of cycles to run."""
    params = spec["params"]
    sc0 = build_scenario(spec["base"], {}, None)
    rc0 = sc0.robot_config()
    n = rc0.description.n
    cycles = int(round(float(spec["run_s"]) * rc0.bus.cycle_hz))
    seed = int(params.get("seed", rc0.node.seed))
    faults = bus_faults(params, rc0.bus.layout, cycles, seed)
    sc = build_scenario(spec["base"], params, n, faults)
    rc = sc.robot_config()
    rc = replace(rc, description=plant_description(rc.description, params))
    if spec.get("lockstep_timeout_s"):
        rc = replace(rc, node=replace(rc.node, lockstep_timeout_s=float(spec["lockstep_timeout_s"])))
    return sc, rc, sc.gateway_config(), cycles


def _run_counts(r: Any, mcap: Path) -> dict[str, Any]:
    """The table columns after the figures of merit: the gateway's final state and counts, the robot's."""
    gs = r.gateway.stats
    return dict(state=r.gateway.state.value, fault_reason=r.gateway.fault_reason, faults=gs.faults,
                incomplete_samples=gs.incomplete_samples, frame_errors=r.gateway.assembler.errors.total(),
                refusals=_refusals(mcap), watchdog_trips=r.robot.stats.watchdog_trips,
                lockstep_timeouts=r.robot.stats.lockstep_timeouts, cycles=r.robot.stats.cycles)


def _cpu_s() -> float:
    import resource
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def local_cluster(workers: int | None = None) -> LocalCluster:
    """A Dask LocalCluster on this machine's cores: scheduler and workers on 127.0.0.1, no dashboard,
    one single-threaded worker process per core (runs never share a GIL)."""
    import os
    from distributed import LocalCluster
    n = workers or len(os.sched_getaffinity(0))
    return LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None,
                        scheduler_port=0, worker_dashboard_address=None, silence_logs=40)


@dataclass
class CampaignOutcome:
    table: Path
    report: Path | None
    rows: list[dict[str, Any]]
    ran: int         # runs executed this time
    skipped: int     # runs whose results were already there (resume)
    elapsed_s: float


def submit_runs(client: Any, specs: Sequence[Mapping[str, Any]]) -> list[Any]:
    """Futures keyed by the run's hash (Dask keys: the same run is never computed twice at once)."""
    return [client.submit(execute_run, s, key=f"elastic-hil-run-{s['key']}", pure=False, retries=0) for s in specs]


def gather_runs(client: Any, specs: Sequence[Mapping[str, Any]],
                on_result: Callable[[Mapping[str, Any], dict[str, Any]], None], progress: bool = True,
                label: str = "runs") -> None:
    """Submit, then handle each result as it arrives (a worker that dies is a failed run, not a stop)."""
    from distributed import as_completed
    from tqdm import tqdm

    by_key = {f"elastic-hil-run-{s['key']}": s for s in specs}
    futures = submit_runs(client, specs)
    bar = tqdm(total=len(specs), desc=label, file=sys.stderr, disable=not progress, unit="run", dynamic_ncols=True)
    try:
        for fut in as_completed(futures):
            spec = by_key[fut.key]
            try:
                res = fut.result()
            except Exception as e:  # KilledWorker, a lost connection: the run is recorded, the rest go on
                res = {"key": spec["key"], "status": "failed", "reason": f"worker lost: {type(e).__name__}: {e}",
                       "row": {}, "mcap": None, "wall_s": None}
            on_result(spec, res)
            fut.release()
            bar.update(1)
            bar.set_postfix_str(res["status"], refresh=False)
    finally:
        bar.close()


def run_campaign(c: Campaign, out: Path, scheduler: str | None = None, workers: int | None = None,
                 progress: bool = True, retry_failed: bool = False, client: Any = None,
                 report: bool = True) -> CampaignOutcome:
    """Run what is missing in ``out`` (resume), then write results.csv and the report."""
    from distributed import Client

    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    store = ResultStore(out)
    specs = c.specs()
    (out / "campaign.json").write_text(json.dumps({"name": c.name, "title": c.title, "source": str(c.path),
                                                   "runs": len(specs)}, indent=1))
    todo = [s for s in specs if not store.has(s["key"], retry_failed)]
    todo = list({s["key"]: s for s in todo}.values())  # two equal parameter sets are one run

    keeper = McapKeeper(store, c.keep, c.worst_by, specs)

    def on_result(spec: Mapping[str, Any], res: dict[str, Any]) -> None:
        if not keeper.wants(spec["key"], res):
            res = dict(res, mcap=None)
        store.write(spec, res)

    if todo:
        own = client is None
        cluster: LocalCluster | None = None
        if own:
            if scheduler:
                client = Client(scheduler)
            else:
                cluster = local_cluster(workers)
                client = Client(cluster)
        try:
            gather_runs(client, todo, on_result, progress, c.name)
        finally:
            if own:
                client.close()
                if cluster is not None:
                    cluster.close()
    keeper.prune()
    rows = write_table(specs, store, out / "results.csv")
    rep: Path | None = None
    if report:
        rep = write_report(c, rows, out)
    return CampaignOutcome(out / "results.csv", rep, rows, len(todo), len(specs) - len(todo),
                           time.perf_counter() - t0)
