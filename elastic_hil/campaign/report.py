"""The campaign report: ``report.md`` with the runs by status, the failures and their reasons, the
robustness maps (line maps and heat maps of a figure of merit over the axes, PNG) and the MCAPs kept."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from elastic_hil.campaign.schema import Campaign


def _axis_value(v: Any) -> float | str | None:
    """A table cell as a map coordinate: numbers as they are, per-joint lists (JSON) by their mean."""
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return float(v)
    if isinstance(v, str) and v.startswith("["):
        try:
            return float(np.mean(json.loads(v)))
        except (ValueError, TypeError):
            return v
    return v if v not in (None, "") else None


def _groups(rows: Sequence[Mapping[str, Any]], by: str | None) -> dict[Any, list[Mapping[str, Any]]]:
    g: dict[Any, list[Mapping[str, Any]]] = {}
    for r in rows:
        g.setdefault(r.get(by, "") if by else "", []).append(r)
    return g


def plot_line_map(rows: Sequence[Mapping[str, Any]], x: str, y: str, by: str | None, title: str, path: Path) -> None:
    """y (a figure of merit) over x (an axis), one line per value of ``by``: mean, with the min-max band
    over the axes not shown."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    for label, grp in _groups(rows, by).items():
        pts: dict[float, list[float]] = {}
        for r in grp:
            xv, yv = _axis_value(r.get(x)), r.get(y)
            if isinstance(xv, float) and isinstance(yv, float) and math.isfinite(yv):
                pts.setdefault(xv, []).append(yv)
        if not pts:
            continue
        xs = sorted(pts)
        mean = [float(np.mean(pts[v])) for v in xs]
        ax.plot(xs, mean, "o-", label=f"{by} = {label}" if by else y)
        if any(len(pts[v]) > 1 for v in xs):
            ax.fill_between(xs, [min(pts[v]) for v in xs], [max(pts[v]) for v in xs], alpha=0.15)
    ax.set_xlabel(x)
    ax.set_ylabel(y)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_heat_map(rows: Sequence[Mapping[str, Any]], x: str, y: str, z: str, by: str | None, title: str,
                  path: Path) -> None:
    """z over the (x, y) grid, one panel per value of ``by`` (mean over the axes not shown)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = _groups(rows, by)
    fig, axes = plt.subplots(1, len(groups), figsize=(4.2 * len(groups) + 1.0, 3.8), squeeze=False,
                             layout="constrained")
    vals = [r.get(z) for r in rows if isinstance(r.get(z), float) and math.isfinite(r.get(z))]
    vmin, vmax = (min(vals), max(vals)) if vals else (0.0, 1.0)
    for ax, (label, grp) in zip(axes[0], groups.items()):
        xs = sorted({v for r in grp if isinstance(v := _axis_value(r.get(x)), float)})
        ys = sorted({v for r in grp if isinstance(v := _axis_value(r.get(y)), float)})
        cell: dict[tuple[float, float], list[float]] = {}
        for r in grp:
            xv, yv, zv = _axis_value(r.get(x)), _axis_value(r.get(y)), r.get(z)
            if isinstance(xv, float) and isinstance(yv, float) and isinstance(zv, float) and math.isfinite(zv):
                cell.setdefault((xv, yv), []).append(zv)
        grid = np.full((len(ys), len(xs)), np.nan)
        for (xv, yv), zs in cell.items():
            grid[ys.index(yv), xs.index(xv)] = np.mean(zs)
        im = ax.imshow(grid, origin="lower", aspect="auto", vmin=vmin, vmax=vmax, cmap="viridis")
        ax.set_xticks(range(len(xs)), [f"{v:g}" for v in xs])
        ax.set_yticks(range(len(ys)), [f"{v:g}" for v in ys])
        for (i, j), v in np.ndenumerate(grid):
            if np.isfinite(v):
                ax.text(j, i, f"{v:.3g}", ha="center", va="center", fontsize=7, color="w")
        ax.set_xlabel(x)
        ax.set_ylabel(y)
        ax.set_title(f"{by} = {label}" if by else z, fontsize=9)
    fig.colorbar(im, ax=axes[0].tolist(), label=z)
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _typed_rows(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    for r in rows:
        t: dict[str, Any] = {}
        for k, v in r.items():
            t[k] = float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v
        out.append(t)
    return out


def write_report(c: Campaign, rows: Sequence[Mapping[str, Any]], out: Path) -> Path:
    """report.md with the run counts by status, the failures with their reasons, and the maps (PNG)."""
    rows = _typed_rows(rows)
    status: dict[str, int] = {}
    for r in rows:
        status[r["status"]] = status.get(r["status"], 0) + 1
    lines = [f"# Campaign: {c.title}", "", f"Base scenario `{c.base_name}`, {len(rows)} runs of {c.run_s:g} s, "
             f"lock-step. Table: `results.csv` (one row per run: parameters, then figures of merit).", "",
             "| status | runs |", "|---|---|"] + [f"| {k} | {v} |" for k, v in sorted(status.items())] + [""]
    bad = [r for r in rows if r["status"] not in ("ok",)]
    if bad:
        lines += ["## Runs that did not complete", "", "| run | key | status | reason |", "|---|---|---|---|"]
        lines += [f"| {r['run']:g} | {r['key']} | {r['status']} | {str(r['reason'])[:200]} |" for r in bad[:50]]
        lines.append("")
    ok = [r for r in rows if r["status"] == "ok"]
    for i, m in enumerate(c.maps):
        title = m.get("title") or (f"{m['z']} over {m['x']} and {m['y']}" if "z" in m else f"{m['y']} vs {m['x']}")
        png = f"map_{i + 1}.png"
        if "z" in m:
            plot_heat_map(ok, m["x"], m["y"], m["z"], m.get("by"), title, out / png)
        else:
            plot_line_map(ok, m["x"], m["y"], m.get("by"), title, out / png)
        lines += [f"## {title}", "", f"![{title}]({png})", ""]
    kept = sorted(p.parent.name for p in (out / "runs").glob("*/run.mcap"))
    if kept:
        lines += ["## MCAPs kept", "", f"keep: {c.keep[0]}{' ' + str(c.keep[1]) if c.keep[0] == 'worst' else ''}"
                  f" (by {c.worst_by}): " + ", ".join(f"`runs/{k}/run.mcap`" for k in kept), ""]
    lines += ["Estimation errors: observer (12) against the virtual robot's ground truth, from 0.1 s on, per joint "
              "(`_j1`...) and for the moving joint; residual vibration: peak-to-peak link position of the moving "
              "joint in the 1 s after the move; scales are the plant's parameters against the robot file.", ""]
    path = out / "report.md"
    path.write_text("\n".join(lines))
    return path
