"""``elastic-hil tune FILE``: controller gains by Optuna over campaign runs on the same Dask cluster.

Each trial proposes gains; BEFORE any run they are checked as the gateway checks them at start-up
((24), (27), (36) of Albu-Schaeffer and Hirzinger and closed-loop stability of the linearized joints
for (14); a reachable slowest pole for full-state (13) and the motor PD): a trial that fails is
PRUNED, never simulated. A safe trial runs every point of ``over`` (e.g. the payload range) as
campaign runs, and its cost is ``reduce`` (max: worst case, or mean) of ``figure`` over them; a
run that fails, times out or ends in FAULT fails the trial. The best trial is written as a gains
file in the gateway config's own format (its ``controller`` block) and as a complete gateway
config that ``elastic-hil gateway --config`` loads.

Schema (unknown keys and wrong types named):
  name, title: str
  base, scenario, run_s, timeout_s, lockstep_timeout_s: as in a campaign file
  controller: {kind, bandwidth_rad_s, feedforward, torque_source}   the controller being tuned
  over: {axis: [values]}            the grid every trial runs (campaign axes)
  search: {gain: {low, high, log, per_joint, relative} | number}   kP, kD, kT, kS of (14)
                                    (albu_schaeffer only; all four or none) and/or bandwidth_rad_s; a
                                    number fixes it; relative: true searches a factor on the gateway's
                                    own design at bandwidth_rad_s, per joint
  cost: {figure: residual_p2p, reduce: max | mean}
  trials: int (default 20), parallel: int (trials in flight, default: the workers), seed: int (default 0)
"""

from __future__ import annotations

import copy
import json
import math
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import yaml

from plumbing.validation import ConfigError, check_keys, get_number, load_yaml
from elastic_hil.campaign import (CAMPAIGNS, CONTROLLER_KEYS, GAIN_KEYS, Campaign, ResultStore, build_scenario,
                                  campaign_from_mapping, gateway_gains_check, local_cluster, run_spec)
from elastic_hil.scenario import standard_file

TOP = frozenset({"name", "title", "base", "scenario", "run_s", "timeout_s", "lockstep_timeout_s", "controller",
                 "over", "search", "cost", "trials", "parallel", "seed"})
SEARCHABLE = frozenset(GAIN_KEYS) | {"bandwidth_rad_s"}
REDUCE = {"max": max, "mean": lambda v: float(np.mean(v))}


@dataclass(frozen=True)
class Tuning:
    name: str
    title: str
    path: Path
    campaign: Campaign            # base, run length, time-outs; its runs are the ``over`` grid
    controller: dict[str, Any]
    search: dict[str, Any]
    figure: str
    reduce: str
    trials: int
    parallel: int | None
    seed: int


def load_tuning(path: str | Path) -> Tuning:
    p = standard_file(path, CAMPAIGNS)
    data = load_yaml(p)
    w = str(p)
    check_keys(data, TOP, w, required={"base", "controller", "search"})
    ctrl = data["controller"]
    if not isinstance(ctrl, Mapping):
        raise ConfigError(f"{w}.controller: expected {{kind, bandwidth_rad_s, ...}}, got {ctrl!r}")
    check_keys(ctrl, CONTROLLER_KEYS - {"gains"}, f"{w}.controller", required={"kind"})
    search = data["search"]
    if not isinstance(search, Mapping) or not search:
        raise ConfigError(f"{w}.search: expected a mapping gain -> {{low, high, log, per_joint}} or a number")
    check_keys(search, SEARCHABLE, f"{w}.search")
    gains = set(search) & set(GAIN_KEYS)
    if gains and gains != set(GAIN_KEYS):
        raise ConfigError(f"{w}.search: the gains of (14) go together: got {sorted(gains)}, need all of {list(GAIN_KEYS)}")
    if gains and ctrl["kind"] != "albu_schaeffer":
        raise ConfigError(f"{w}.search: kP, kD, kT, kS are gains of albu_schaeffer (14); controller.kind is "
                          f"{ctrl['kind']!r}, whose only configurable knob is bandwidth_rad_s")
    for k, s in search.items():
        sw = f"{w}.search.{k}"
        if isinstance(s, (int, float)) and not isinstance(s, bool):
            continue
        if not isinstance(s, Mapping):
            raise ConfigError(f"{sw}: expected {{low, high, log, per_joint}} or a number, got {s!r}")
        check_keys(s, {"low", "high", "log", "per_joint", "relative"}, sw, required={"low", "high"})
        if s.get("relative") and k not in GAIN_KEYS:
            raise ConfigError(f"{sw}.relative: only the gains of (14) scale the gateway's own design")
        lo, hi = get_number(s, "low", sw), get_number(s, "high", sw)
        if not lo <= hi or (s.get("log") and lo <= 0):
            raise ConfigError(f"{sw}: needs low <= high (and low > 0 with log), got [{lo}, {hi}]")
        for b in ("log", "per_joint", "relative"):
            if b in s and not isinstance(s[b], bool):
                raise ConfigError(f"{sw}.{b}: expected true or false")
    cost = dict(data.get("cost") or {})
    check_keys(cost, {"figure", "reduce"}, f"{w}.cost")
    red = cost.get("reduce", "max")
    if red not in REDUCE:
        raise ConfigError(f"{w}.cost.reduce: expected one of {sorted(REDUCE)}, got {red!r}")
    over = data.get("over") or {}
    if not isinstance(over, Mapping):
        raise ConfigError(f"{w}.over: expected a mapping axis -> list of values")
    for axis in over:
        if axis in ("controller", "gains", "bandwidth_rad_s") or axis in SEARCHABLE:
            raise ConfigError(f"{w}.over.{axis}: the tuned controller's settings come from controller and search")
    # the over-grid as a campaign: the same schema checks, the same run specs (and so the same cache)
    cdata = {k: data[k] for k in ("base", "scenario", "run_s", "timeout_s", "lockstep_timeout_s") if k in data}
    cdata.update(name=str(data.get("name", p.stem)))
    if over:
        cdata["grid"] = dict(over)
    camp = replace(campaign_from_mapping(cdata, p), path=p)
    return Tuning(str(data.get("name", p.stem)), str(data.get("title", data.get("name", p.stem))), p, camp,
                  dict(ctrl), dict(search), str(cost.get("figure", "residual_p2p")), red,
                  int(get_number(data, "trials", w, 20, minimum=1)),
                  int(get_number(data, "parallel", w, minimum=1)) if "parallel" in data else None,
                  int(get_number(data, "seed", w, 0, minimum=0)))


def suggest(trial: Any, search: Mapping[str, Any], n: int) -> dict[str, Any]:
    """The trial's settings: gains per joint (a scalar range gives one value for all joints)."""
    out: dict[str, Any] = {}
    for k in sorted(search):
        s = search[k]
        if isinstance(s, (int, float)):
            v: Any = float(s)
        elif s.get("per_joint"):
            v = [trial.suggest_float(f"{k}_j{j + 1}", float(s["low"]), float(s["high"]), log=bool(s.get("log")))
                 for j in range(n)]
        else:
            v = trial.suggest_float(k, float(s["low"]), float(s["high"]), log=bool(s.get("log")))
        out[k] = v
    return out


def design_gains(t: Tuning) -> dict[str, list[float]]:
    """The gateway's own (14) design at the controller's bandwidth (what ``relative: true`` scales)."""
    sc = build_scenario(t.campaign.base, {"controller": {k: v for k, v in t.controller.items()}}, t.campaign.joints)
    gains = gateway_gains_check(sc.gateway_config())
    if gains is None:
        raise ConfigError(f"{t.path}: search ... relative: true needs the gateway's (14) design, which this "
                          f"controller does not have")
    return gains


def trial_controller(t: Tuning, values: Mapping[str, Any], n: int,
                     design: Mapping[str, list[float]] | None = None) -> dict[str, Any]:
    """The controller block of a trial; ``relative`` gains are factors on ``design``, per joint."""
    ctrl = copy.deepcopy(t.controller)
    if "bandwidth_rad_s" in values:
        ctrl["bandwidth_rad_s"] = values["bandwidth_rad_s"]
    if "kP" in values:
        gains = {}
        for k in GAIN_KEYS:
            v = np.asarray(values[k] if isinstance(values[k], list) else [float(values[k])] * n, dtype=float)
            s = t.search[k]
            if isinstance(s, Mapping) and s.get("relative"):
                v = v * np.asarray((design or {})[k], dtype=float)
            gains[k] = [float(x) for x in v]
        ctrl["gains"] = gains
    return ctrl


def precheck(t: Tuning, ctrl: Mapping[str, Any]) -> str:
    """'' when the gateway would accept this controller, else its reason (the trial is pruned)."""
    from gateway.control.controllers import UnsafeGainError
    sc = build_scenario(t.campaign.base, {"controller": dict(ctrl)}, t.campaign.joints)
    try:
        gateway_gains_check(sc.gateway_config())
    except (UnsafeGainError, ConfigError) as e:
        return str(e)
    return ""


@dataclass
class TuneOutcome:
    best_cost: float
    best_trial: int
    best_controller: dict[str, Any]
    trials: int
    pruned: int
    failed: int
    runs: int
    gains_file: Path
    gateway_file: Path
    elapsed_s: float


def _trial_cost(t: Tuning, results: list[Mapping[str, Any]]) -> tuple[float | None, str]:
    vals = []
    for r in results:
        if r["status"] != "ok":
            return None, f"{r['status']}: {r['reason']}"
        if r["row"].get("state") == "FAULT" or r["row"].get("faults", 0):
            return None, f"gateway FAULT: {r['row'].get('fault_reason')}"
        v = r["row"].get(t.figure)
        if not isinstance(v, (int, float)) or not math.isfinite(v):
            return None, f"{t.figure} is {v!r}"
        vals.append(float(v))
    return REDUCE[t.reduce](vals), ""


def write_gains(t: Tuning, ctrl: Mapping[str, Any], cost: float, out: Path) -> tuple[Path, Path]:
    """gains.yaml: the gateway config's ``controller`` block; gateway.yaml: a complete gateway config with it."""
    from elastic_hil.campaign.schema import _resolve_portable
    from elastic_hil.scenario import deep_merge

    block = {"kind": ctrl["kind"]}
    for k in ("bandwidth_rad_s", "feedforward", "torque_source"):
        if k in ctrl:
            block[k] = ctrl[k]
    if "gains" in ctrl:
        block["gains"] = {k: [float(x) for x in ctrl["gains"][k]] for k in GAIN_KEYS}
    note = (f"# {t.title}: tuned by `elastic-hil tune {t.path}`; cost {t.reduce} {t.figure} over "
            f"{json.dumps(dict(t.campaign.runs[0]) if len(t.campaign.runs) == 1 else [dict(r) for r in t.campaign.runs])} "
            f"= {cost:.6g}\n")
    gains_file = out / "gains.yaml"
    gains_file.write_text(note + "# merge into a gateway config (the controller block), or use gateway.yaml\n"
                          + yaml.safe_dump({"controller": block}, sort_keys=False))
    base = t.campaign.base
    gpath = _resolve_portable(str(base["gateway_config"]))
    g = deep_merge(load_yaml(gpath), base.get("gateway") or {})
    g["robot"] = str((gpath.parent / str(g["robot"])).resolve())
    for k in ("feedforward", "bandwidth_rad_s"):
        if k in base and k not in block:
            block[k] = base[k]
    g = deep_merge(g, {"controller": block})
    if "trajectory" in base:
        g["move"] = dict(base["trajectory"])
    gateway_file = out / "gateway.yaml"
    gateway_file.write_text(note + yaml.safe_dump(g, sort_keys=False))
    return gains_file, gateway_file


class _TuningRun:
    """One tuning's ask-and-tell loop: trials asked from the Optuna study, each trial's runs on the
    Dask client (started at the first safe trial: a tuning whose trials are all pruned runs nothing),
    told back as they complete, every trial recorded in trials.jsonl."""

    def __init__(self, t: Tuning, out: Path, study: Any, design: Any, scheduler: str | None, workers: int | None,
                 client: Any, progress: bool) -> None:
        from tqdm import tqdm

        self.t, self.out, self.study, self.design = t, out, study, design
        self.scheduler, self.workers, self.client, self.cluster = scheduler, workers, client, None
        self.store = ResultStore(out)
        self.n = t.campaign.joints
        self.log = (out / "trials.jsonl").open("w")
        self.bar = tqdm(total=t.trials, desc=t.name, file=sys.stderr, disable=not progress, unit="trial")
        self.asked = self.pruned = self.failed = self.runs = 0
        self.inflight: dict[int, dict[str, Any]] = {}
        self.owner: dict[str, tuple[int, dict[str, Any]]] = {}  # future key -> (trial, run spec)
        self.ac: Any = None  # made with the client (it needs one)

    def get_client(self) -> Any:
        from distributed import Client

        if self.client is None:
            if self.scheduler:
                self.client = Client(self.scheduler)
            else:
                self.cluster = local_cluster(self.workers)
                self.client = Client(self.cluster)
        return self.client

    def parallel(self, given_client: bool) -> int:
        """Trials in flight at once: the tuning's own figure, the cluster's workers, or the CPUs."""
        if self.t.parallel:
            return self.t.parallel
        if given_client or self.scheduler:
            return max(1, len(self.get_client().scheduler_info().get("workers", {})))
        return self.workers or len(os.sched_getaffinity(0))

    def record(self, trial: Any, state: str, ctrl: Mapping[str, Any], cost: float | None, reason: str) -> None:
        self.log.write(json.dumps({"trial": trial.number, "state": state, "controller": ctrl, "cost": cost,
                                   "reason": reason}, default=float) + "\n")
        self.log.flush()
        self.bar.update(1)

    def finish(self, num: int) -> None:
        from optuna.trial import TrialState

        f = self.inflight.pop(num)
        cost, why = _trial_cost(self.t, [f["results"][s["key"]] for s in f["specs"]])
        if cost is None:
            self.failed += 1
            self.study.tell(f["trial"], state=TrialState.FAIL)
            self.record(f["trial"], "failed", f["ctrl"], None, why)
        else:
            self.study.tell(f["trial"], cost)
            self.record(f["trial"], "complete", f["ctrl"], cost, "")

    def launch(self) -> None:
        """Ask one trial: pruned at once if its gains are unsafe, else its runs submitted (or found
        in the store from an earlier, stopped tuning)."""
        from distributed import as_completed
        from optuna.trial import TrialState

        from elastic_hil.campaign import execute_run

        t = self.t
        trial = self.study.ask()
        self.asked += 1
        ctrl = trial_controller(t, suggest(trial, t.search, self.n), self.n, self.design)
        why = precheck(t, ctrl)
        if why:  # unsafe: pruned before any simulation
            self.pruned += 1
            self.study.tell(trial, state=TrialState.PRUNED)
            self.record(trial, "pruned", ctrl, None, why)
            return
        specs = [run_spec(t.campaign, dict(p, controller=ctrl), keep_mcap=False) for p in t.campaign.runs]
        entry = {"trial": trial, "ctrl": ctrl, "specs": specs, "results": {}}
        self.inflight[trial.number] = entry
        for s in specs:
            done = self.store.load(s["key"])
            if done is not None:  # the same run in an earlier (stopped) tuning: not run again
                entry["results"][s["key"]] = done
                continue
            if self.ac is None:
                self.get_client()
                self.ac = as_completed()
            fut = self.client.submit(execute_run, s, key=f"elastic-hil-run-{s['key']}-t{trial.number}", pure=False)
            self.owner[fut.key] = (trial.number, s)
            self.ac.add(fut)
            self.runs += 1
        if len(entry["results"]) == len(specs):
            self.finish(trial.number)

    def collect_one(self) -> None:
        """The next run to complete, into the store and its trial (told once all its runs are in)."""
        fut = next(self.ac)
        num, s = self.owner.pop(fut.key)
        try:
            res = fut.result()
        except Exception as e:
            res = {"key": s["key"], "status": "failed", "reason": f"worker lost: {type(e).__name__}: {e}", "row": {},
                   "mcap": None, "wall_s": None}
        self.store.write(s, res)
        fut.release()
        entry = self.inflight[num]
        entry["results"][s["key"]] = res
        if len(entry["results"]) == len(entry["specs"]):
            self.finish(num)

    def loop(self, parallel: int) -> None:
        while self.asked < self.t.trials or self.inflight:
            while self.asked < self.t.trials and len(self.inflight) < parallel:
                self.launch()
            if self.inflight:
                self.collect_one()

    def close(self, own_client: bool) -> None:
        self.bar.close()
        self.log.close()
        if own_client and self.client is not None:
            self.client.close()
            if self.cluster is not None:
                self.cluster.close()


def _first_trial(t: Tuning, n: int) -> dict[str, float]:
    """The gateway's own design as trial 0 (every relative factor 1): the tuned gains are never worse
    on this cost."""
    first: dict[str, float] = {}
    for k, sp in t.search.items():
        if isinstance(sp, Mapping) and sp.get("relative") and sp["low"] <= 1.0 <= sp["high"]:
            first.update({f"{k}_j{j + 1}": 1.0 for j in range(n)} if sp.get("per_joint") else {k: 1.0})
    return first


def tune(t: Tuning, out: Path, scheduler: str | None = None, workers: int | None = None, progress: bool = True,
         client: Any = None) -> TuneOutcome:
    import optuna
    from optuna.trial import TrialState

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    t0 = time.perf_counter()
    out.mkdir(parents=True, exist_ok=True)
    n = t.campaign.joints
    relative = any(isinstance(s, Mapping) and s.get("relative") for s in t.search.values())
    design = design_gains(t) if relative else None
    study = optuna.create_study(direction="minimize", sampler=optuna.samplers.TPESampler(seed=t.seed),
                                study_name=t.name)
    first = _first_trial(t, n) if relative else {}
    if first:
        study.enqueue_trial(first, skip_if_exists=True)
    own = client is None
    run = _TuningRun(t, out, study, design, scheduler, workers, client, progress)
    try:
        run.loop(run.parallel(given_client=not own))
    finally:
        run.close(own)
    done = [tr for tr in study.trials if tr.state == TrialState.COMPLETE]
    if not done:
        raise ValueError(f"tune {t.path}: no trial completed ({run.pruned} pruned before any run by the stability "
                         f"conditions, {run.failed} failed); see {out / 'trials.jsonl'}")
    best = study.best_trial
    best_ctrl = trial_controller(t, suggest(optuna.trial.FixedTrial(best.params), t.search, n), n, design)
    gains_file, gateway_file = write_gains(t, best_ctrl, float(best.value), out)
    return TuneOutcome(float(best.value), best.number, best_ctrl, run.asked, run.pruned, run.failed, run.runs,
                       gains_file, gateway_file, time.perf_counter() - t0)
