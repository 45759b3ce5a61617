"""A campaign's results on disk: one folder per run (its result, the MCAP where kept), which runs keep
their MCAP, and the table of all runs (``results.csv``, wall-clock times in ``timings.csv``)."""

from __future__ import annotations

import bisect
import csv
import json
import math
from pathlib import Path
from typing import Any, Mapping, Sequence


class ResultStore:
    """One folder per run (``runs/<key>/result.json``, the MCAP where kept), written as each run ends."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.runs = out / "runs"
        self.runs.mkdir(parents=True, exist_ok=True)

    def path(self, key: str) -> Path:
        return self.runs / key / "result.json"

    def has(self, key: str, retry_failed: bool = False) -> bool:
        p = self.path(key)
        if not p.is_file():
            return False
        if retry_failed:
            return json.loads(p.read_text()).get("status") in ("ok", "refused")
        return True

    def load(self, key: str) -> dict[str, Any] | None:
        p = self.path(key)
        return json.loads(p.read_text()) if p.is_file() else None

    def write(self, spec: Mapping[str, Any], res: Mapping[str, Any]) -> None:
        d = self.runs / spec["key"]
        d.mkdir(parents=True, exist_ok=True)
        if res.get("mcap") is not None:
            (d / "run.mcap").write_bytes(res["mcap"])
        body = {"key": spec["key"], "params": spec["params"], "status": res["status"], "reason": res["reason"],
                "row": res.get("row") or {}, "wall_s": res.get("wall_s"), "cpu_s": res.get("cpu_s"),
                "traceback": res.get("traceback")}
        tmp = d / "result.json.tmp"
        tmp.write_text(json.dumps(body, indent=1, default=float))
        tmp.replace(d / "result.json")  # atomic: a stopped campaign never leaves half a result


def _flat_params(params: Mapping[str, Any]) -> dict[str, Any]:
    """Table columns of the parameters: lists and mappings as compact JSON, controller as its kind."""
    out: dict[str, Any] = {}
    for k, v in params.items():
        if k == "controller" and isinstance(v, Mapping):
            out["controller"] = v["kind"]
            out["controller_spec"] = json.dumps(v, sort_keys=True, separators=(",", ":"))
        elif isinstance(v, (list, tuple, Mapping)):
            out[k] = json.dumps(v, sort_keys=True, separators=(",", ":"))
        else:
            out[k] = v
    return out


def write_table(specs: Sequence[Mapping[str, Any]], store: ResultStore, path: Path) -> list[dict[str, Any]]:
    """results.csv: one row per run in campaign order; floats written exactly (repr), so equal runs give
    equal bytes. Wall-clock times go to timings.csv, not into the table."""
    rows: list[dict[str, Any]] = []
    timings: list[dict[str, Any]] = []
    for i, spec in enumerate(specs):
        res = store.load(spec["key"]) or {"status": "missing", "reason": "", "row": {}}
        rows.append({"run": i, "key": spec["key"], **_flat_params(spec["params"]), "status": res["status"],
                     "reason": res["reason"], **res.get("row", {})})
        timings.append({"run": i, "key": spec["key"], "wall_s": res.get("wall_s"), "cpu_s": res.get("cpu_s")})
    cols: list[str] = []
    for r in rows:
        cols += [c for c in r if c not in cols]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, cols, restval="", lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    with open(path.with_name("timings.csv"), "w", newline="") as f:
        w = csv.DictWriter(f, ["run", "key", "wall_s", "cpu_s"], lineterminator="\n")
        w.writeheader()
        w.writerows(timings)
    return rows


def _score(res: Mapping[str, Any] | None, by: str) -> float | None:
    if not res or res.get("status") not in ("ok", "timeout"):
        return None
    v = (res.get("row") or {}).get(by)
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None


class McapKeeper:
    """Which runs keep their MCAP: all, none, or the N worst by one figure, decided as results arrive
    (the N worst held in memory, O(N) per result: thousands of runs are not re-read or re-sorted)."""

    def __init__(self, store: ResultStore, keep: tuple[str, int], by: str, specs: Sequence[Mapping[str, Any]]) -> None:
        self.store, self.keep, self.by = store, keep, by
        self.top: list[tuple[float, str]] = []  # (-score, key), ascending: the worst first
        self.keys = [s["key"] for s in specs]
        if keep[0] == "worst":
            for s in specs:
                self._add(s["key"], _score(store.load(s["key"]), by))

    def _add(self, key: str, v: float | None) -> str | None:
        """Insert; the key that fell out of the N worst (or None)."""
        if v is None or any(k == key for _, k in self.top):
            return None
        bisect.insort(self.top, (-v, key))
        return self.top.pop()[1] if len(self.top) > self.keep[1] else None

    def wanted(self) -> set[str]:
        if self.keep[0] == "all":
            return set(self.keys)
        return {k for _, k in self.top} if self.keep[0] == "worst" else set()

    def wants(self, key: str, res: Mapping[str, Any]) -> bool:
        """Record ``res``; True when its MCAP is to be written (the MCAP it displaced is removed)."""
        if self.keep[0] != "worst":
            return self.keep[0] == "all"
        out = self._add(key, _score(res, self.by))
        if out is not None and out != key:
            p = self.store.runs / out / "run.mcap"
            if p.exists():
                p.unlink()
        return any(k == key for _, k in self.top)

    def prune(self) -> None:
        keep = self.wanted()
        for k in self.keys:
            p = self.store.runs / k / "run.mcap"
            if p.exists() and k not in keep:
                p.unlink()
