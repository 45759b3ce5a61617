"""Campaigns (``configs/campaigns/*.yaml``): one base scenario, axes to vary, hundreds of lock-step runs
on a Dask ``distributed`` cluster, one table, one report with robustness maps.

Schema (validated on load: unknown keys and wrong types are named; paths relative to the file):
  name: str                        identifier (default: the file stem)
  title: str
  base: str                        a scenario file or a standard scenario name (configs/scenarios/)
  scenario: {...}                  scenario keys merged onto the base (e.g. gateway: {nominal_scale: ...})
  run_s: float                     run length (default: the base's)
  timeout_s: float                 wall-clock limit per run (default 300); a run past it is recorded as timeout
  lockstep_timeout_s: float        the robot's lock-step wait (default the base's); a dropped frame costs half of it
  keep: worst N | all | none       which runs keep their MCAP (default none)
  worst_by: str                    the figure of merit that ranks 'worst' (default residual_p2p)
  grid: {axis: [values], ...}      full factorial product
  samples: {n, seed, axes: {axis: {uniform: [lo, hi]} | {log_uniform: [lo, hi]} | {choice: [...]} |
            {integers: [lo, hi]}, per_joint: bool}}   seeded random samples, combined with every grid point
  report: {maps: [{x: axis, y: figure, by: axis, title: str} | {x: axis, y: axis, z: figure, by: axis}]}

Axes (every run is a pure function of these values and its seed):
  stiffness, damping, motor_inertia, friction, link_mass: scale of the PLANT's K, D, B (and S), friction
      parameters, link masses (and inertias) against the robot file, a number or one per simulated joint.
      The gateway's nominal model stays what the scenario says (its ``nominal_scale``); main's scenarios
      scale only the nominal model, uniformly, so the plant is scaled here, per joint (``plant_description``).
  payload_kg: a point mass at the plant's ``flange`` frame (unknown to the gateway).
  accel_mount_deg: the plant's accelerometer mounted rotated by this (roll about the sensor's x, or [r, p, y]).
  accel_noise_scale: the accelerometer's noise density times this.
  drop_rate: per cycle and sensor frame, the probability the frame is dropped (seeded by ``seed``).
  delay_rate, delay_cycles: per cycle and sensor frame, the probability it is sent ``delay_cycles`` late.
  controller: a controller kind, or {kind, bandwidth_rad_s, feedforward, gains, torque_source}.
  bandwidth_rad_s, feedforward, gains ({kP, kD, kT, kS} of (14)), observer_omega_rad_s.
  scenario.<key>[.<sub>...]: any other scenario key, e.g. scenario.gateway.observer.sigma_min_threshold
      (checked by the scenario loader for each value when the campaign is loaded).
  move: {joint, amplitude_deg, duration_s, start_s}; amplitude_deg, duration_s alone.
  seed: the robot's noise seed (and of the bus faults).
"""

from __future__ import annotations

import copy
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping, Sequence

import numpy as np

from plumbing.validation import ConfigError, check_keys, get_number, load_yaml
from elastic_hil.scenario import SCENARIOS, KEYS as SCENARIO_KEYS, deep_merge, standard_file

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
CAMPAIGNS = CONFIGS / "campaigns"
TOP = frozenset({"name", "title", "base", "scenario", "run_s", "timeout_s", "lockstep_timeout_s", "keep",
                 "worst_by", "grid", "samples", "report"})
SCALE_AXES = ("stiffness", "damping", "motor_inertia", "friction", "link_mass")
NUMBER_AXES = {"payload_kg": (0.0, None), "accel_noise_scale": (0.0, None), "drop_rate": (0.0, 1.0),
               "delay_rate": (0.0, 1.0), "bandwidth_rad_s": (1e-9, None), "observer_omega_rad_s": (1e-9, None),
               "amplitude_deg": (-180.0, 180.0), "duration_s": (1e-9, None)}
AXES = frozenset(SCALE_AXES) | frozenset(NUMBER_AXES) | {"accel_mount_deg", "delay_cycles", "controller",
                                                          "feedforward", "gains", "move", "seed"}
CONTROLLER_KEYS = frozenset({"kind", "bandwidth_rad_s", "feedforward", "gains", "torque_source"})
GAIN_KEYS = ("kP", "kD", "kT", "kS")
DISTRIBUTIONS = frozenset({"uniform", "log_uniform", "choice", "integers"})


@dataclass(frozen=True)
class Campaign:
    name: str
    title: str
    path: Path
    base_name: str
    base: dict[str, Any]            # the base scenario's mapping, overrides merged, config paths portable
    run_s: float
    timeout_s: float
    lockstep_timeout_s: float | None
    keep: tuple[str, int]           # ("none"|"all"|"worst", N)
    worst_by: str
    runs: tuple[dict[str, Any], ...]  # the parameters of each run, in campaign order
    maps: tuple[dict[str, Any], ...] = field(default_factory=tuple)
    joints: int = 3

    def specs(self) -> list[dict[str, Any]]:
        """One self-contained task description per run (what a worker needs, nothing else)."""
        from elastic_hil.campaign.scenario import run_spec  # scenario.py builds on this module

        return [run_spec(self, p) for p in self.runs]


def _portable(path: Path) -> str:
    """A config path a worker on another machine resolves against its own install: configs/... stays relative."""
    p = path.resolve()
    try:
        return "configs:" + str(p.relative_to(CONFIGS))
    except ValueError:
        return str(p)


def _resolve_portable(s: str) -> Path:
    return CONFIGS / s[len("configs:"):] if s.startswith("configs:") else Path(s)


def _base_scenario(ref: str, campaign_path: Path) -> tuple[str, dict[str, Any], Path]:
    p = (campaign_path.parent / ref)
    if not p.is_file():
        p = SCENARIOS / f"{ref}.yaml"
    if not p.is_file():
        raise ConfigError(f"{campaign_path}.base: no scenario file {ref!r} (relative to the campaign or a standard name "
                          f"in {SCENARIOS})")
    return p.stem, load_yaml(p), p


def _check_scale(v: Any, where: str, n: int) -> None:
    if isinstance(v, (list, tuple)):
        if len(v) != n:
            raise ConfigError(f"{where}: expected a number or a list of {n} numbers (one per simulated joint), got {v!r}")
        for i, x in enumerate(v):
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not x > 0:
                raise ConfigError(f"{where}[{i}]: expected a number > 0, got {x!r}")
    elif isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0:
        raise ConfigError(f"{where}: expected a number > 0 or a list of {n}, got {v!r}")


def _check_number(v: Any, where: str, lo: float | None, hi: float | None) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ConfigError(f"{where}: expected a number, got {v!r}")
    if lo is not None and v < lo or hi is not None and v > hi:
        raise ConfigError(f"{where}: must be in [{lo}, {hi if hi is not None else 'inf'}], got {v!r}")


def _check_gains(v: Any, where: str, n: int) -> None:
    if not isinstance(v, Mapping):
        raise ConfigError(f"{where}: expected {{kP, kD, kT, kS}}, got {v!r}")
    check_keys(v, set(GAIN_KEYS), where, required=set(GAIN_KEYS))
    for k in GAIN_KEYS:
        x = v[k]
        xs = x if isinstance(x, (list, tuple)) else [x]
        if isinstance(x, (list, tuple)) and len(x) != n:
            raise ConfigError(f"{where}.{k}: expected a number or {n} numbers, got {x!r}")
        for i, e in enumerate(xs):
            if isinstance(e, bool) or not isinstance(e, (int, float)) or not math.isfinite(e):
                raise ConfigError(f"{where}.{k}: expected finite numbers, got {x!r}")


def is_scenario_axis(axis: str) -> bool:
    """``scenario.<key>[.<sub>...]``: any scenario key (e.g. scenario.gateway.observer.omega_rad_s), checked
    by the scenario loader itself."""
    parts = axis.split(".")
    return len(parts) >= 2 and parts[0] == "scenario" and parts[1] in SCENARIO_KEYS - {"name"} and all(parts)


def check_axis_value(axis: str, v: Any, where: str, n: int) -> None:
    """One clear message naming the axis and what is wrong with its value."""
    if is_scenario_axis(axis):
        return  # validated with the scenario (load_campaign builds one per distinct value)
    if axis not in AXES:
        raise ConfigError(f"{where}: unknown axis {axis!r}; expected one of {sorted(AXES)} or scenario.<key>[.<sub>]")
    w = f"{where}.{axis}"
    if axis in SCALE_AXES:
        _check_scale(v, w, n)
    elif axis in NUMBER_AXES:
        _check_number(v, w, *NUMBER_AXES[axis])
    elif axis == "accel_mount_deg":
        if isinstance(v, (list, tuple)):
            if len(v) != 3:
                raise ConfigError(f"{w}: expected a number or [roll, pitch, yaw] in degrees, got {v!r}")
            for x in v:
                _check_number(x, w, -180.0, 180.0)
        else:
            _check_number(v, w, -180.0, 180.0)
    elif axis in ("delay_cycles", "seed"):
        if isinstance(v, bool) or not isinstance(v, int) or v < (1 if axis == "delay_cycles" else 0):
            raise ConfigError(f"{w}: expected a whole number >= {1 if axis == 'delay_cycles' else 0}, got {v!r}")
    elif axis == "controller":
        if isinstance(v, str):
            return
        if not isinstance(v, Mapping):
            raise ConfigError(f"{w}: expected a controller kind or a mapping with {sorted(CONTROLLER_KEYS)}, got {v!r}")
        check_keys(v, CONTROLLER_KEYS, w, required={"kind"})
        if "bandwidth_rad_s" in v:
            _check_number(v["bandwidth_rad_s"], f"{w}.bandwidth_rad_s", 1e-9, None)
        if "gains" in v:
            _check_gains(v["gains"], f"{w}.gains", n)
    elif axis == "feedforward":
        if not isinstance(v, str):
            raise ConfigError(f"{w}: expected a string, got {v!r}")
    elif axis == "gains":
        _check_gains(v, w, n)
    elif axis == "move":
        if not isinstance(v, Mapping):
            raise ConfigError(f"{w}: expected {{joint, amplitude_deg, duration_s, start_s}}, got {v!r}")
        check_keys(v, {"joint", "amplitude_deg", "duration_s", "start_s"}, w)
        for k, x in v.items():
            _check_number(x, f"{w}.{k}", None, None)


def _draw(rng: np.random.Generator, spec: Mapping[str, Any], n: int) -> Any:
    (kind,) = [k for k in spec if k in DISTRIBUTIONS]
    arg = spec[kind]
    size = n if spec.get("per_joint") else None

    def plain(x: Any) -> Any:
        return [float(e) for e in x] if isinstance(x, np.ndarray) and x.dtype.kind == "f" else \
            [int(e) for e in x] if isinstance(x, np.ndarray) else (float(x) if isinstance(x, (float, np.floating))
                                                                    else int(x) if isinstance(x, np.integer) else x)
    if kind == "uniform":
        return plain(rng.uniform(arg[0], arg[1], size))
    if kind == "log_uniform":
        return plain(np.exp(rng.uniform(np.log(arg[0]), np.log(arg[1]), size)))
    if kind == "integers":
        return plain(rng.integers(arg[0], arg[1] + 1, size))
    return copy.deepcopy(arg[int(rng.integers(0, len(arg)))])


def _check_distribution(spec: Any, where: str) -> None:
    if not isinstance(spec, Mapping):
        raise ConfigError(f"{where}: expected one of {sorted(DISTRIBUTIONS)} (e.g. {{uniform: [0.8, 1.2]}}), got {spec!r}")
    check_keys(spec, DISTRIBUTIONS | {"per_joint"}, where)
    kinds = [k for k in spec if k in DISTRIBUTIONS]
    if len(kinds) != 1:
        raise ConfigError(f"{where}: expected exactly one of {sorted(DISTRIBUTIONS)}, got {sorted(spec)}")
    arg = spec[kinds[0]]
    if not isinstance(arg, list) or not arg:
        raise ConfigError(f"{where}.{kinds[0]}: expected a list, got {arg!r}")
    if kinds[0] != "choice":
        if len(arg) != 2 or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in arg) or arg[0] > arg[1]:
            raise ConfigError(f"{where}.{kinds[0]}: expected [low, high] with low <= high, got {arg!r}")
        if kinds[0] == "log_uniform" and arg[0] <= 0:
            raise ConfigError(f"{where}.log_uniform: needs low > 0, got {arg!r}")
    if "per_joint" in spec and not isinstance(spec["per_joint"], bool):
        raise ConfigError(f"{where}.per_joint: expected true or false")


def expand_runs(grid: Mapping[str, list[Any]] | None, samples: Mapping[str, Any] | None, n: int) -> list[dict[str, Any]]:
    """The runs' parameters: every grid point (product, in file order) times every seeded sample."""
    grid = dict(grid or {})
    names = list(grid)
    points = [dict(zip(names, combo)) for combo in itertools.product(*(grid[k] for k in names))] if names else [{}]
    draws: list[dict[str, Any]] = [{}]
    if samples:
        rng = np.random.default_rng(int(samples.get("seed", 0)))
        axes = samples.get("axes") or {}
        draws = [{a: _draw(rng, axes[a], n) for a in axes} for _ in range(int(samples["n"]))]
    return [dict(p, **d) for p in points for d in draws]


def load_campaign(path: str | Path) -> Campaign:
    p = standard_file(path, CAMPAIGNS)
    return campaign_from_mapping(load_yaml(p), p)


def campaign_from_mapping(data: Mapping[str, Any], p: Path) -> Campaign:
    """A campaign from its mapping; ``p`` names it in messages and anchors its relative paths."""
    from elastic_hil.campaign.scenario import build_scenario  # scenario.py builds on this module

    w = str(p)
    check_keys(data, TOP, w, required={"base"})
    base_name, base = _merged_base(data, p)
    keep = _parse_keep(data, w)
    # validate the base now (one clear message) and learn the number of simulated joints
    base_sc = build_scenario(base, {}, None)
    n = base_sc.robot_config().description.n
    grid = _checked_grid(data, w, n)
    samples = data.get("samples")
    if samples is not None:
        _check_samples(samples, grid, f"{w}.samples")
    runs = expand_runs(grid, samples, n)
    for axis, v in _checked_run_values(runs, w, n):  # each distinct scenario-axis value, built once
        try:
            build_scenario(base, {axis: v}, n)
        except ConfigError as e:
            raise ConfigError(f"{w}: axis {axis} = {v!r}: {e}") from None
    maps = _report_maps(data, w)
    timeout_s = get_number(data, "timeout_s", w, 300.0, positive=True)
    lst = get_number(data, "lockstep_timeout_s", w, positive=True) if "lockstep_timeout_s" in data else None
    return Campaign(str(data.get("name", p.stem)), str(data.get("title", data.get("name", p.stem))), p, base_name,
                    base, get_number(data, "run_s", w, base_sc.run_s, positive=True, maximum=600), timeout_s, lst,
                    keep, str(data.get("worst_by", "residual_p2p")), tuple(runs), tuple(maps), n)


def _merged_base(data: Mapping[str, Any], p: Path) -> tuple[str, dict[str, Any]]:
    """The base scenario's name and mapping with the campaign's ``scenario`` keys merged onto it, its
    robot and gateway config paths portable (anchored where they were written)."""
    w = str(p)
    if not isinstance(data["base"], str):
        raise ConfigError(f"{w}.base: expected a scenario name or path, got {data['base']!r}")
    base_name, raw, base_path = _base_scenario(data["base"], p)
    over = data.get("scenario") or {}
    if not isinstance(over, Mapping):
        raise ConfigError(f"{w}.scenario: expected a mapping of scenario keys, got {over!r}")
    check_keys(over, SCENARIO_KEYS - {"name"}, f"{w}.scenario")
    base = deep_merge(raw, over)
    for key, default in (("robot_config", "../robot.yaml"), ("gateway_config", "../gateway.yaml")):
        rel = over.get(key)
        anchor = p.parent if rel is not None else base_path.parent
        base[key] = _portable(anchor / str(rel if rel is not None else raw.get(key, default)))
    return base_name, base


def _parse_keep(data: Mapping[str, Any], w: str) -> tuple[str, int]:
    """``keep``: ("none", 0), ("all", 0) or ("worst", N)."""
    keep_raw = str(data.get("keep", "none")).strip()
    parts = keep_raw.split()
    if parts == ["none"] or parts == ["all"]:
        return (parts[0], 0)
    if len(parts) == 2 and parts[0] == "worst" and parts[1].isdigit() and int(parts[1]) > 0:
        return ("worst", int(parts[1]))
    raise ConfigError(f"{w}.keep: expected 'worst N', 'all' or 'none', got {data.get('keep')!r}")


def _checked_grid(data: Mapping[str, Any], w: str, n: int) -> Mapping[str, Any]:
    """``grid``: a mapping axis -> non-empty list of values, every value checked for its axis."""
    grid = data.get("grid") or {}
    if not isinstance(grid, Mapping):
        raise ConfigError(f"{w}.grid: expected a mapping axis -> list of values, got {grid!r}")
    for axis, values in grid.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{w}.grid.{axis}: expected a non-empty list of values, got {values!r}")
        for v in values:
            check_axis_value(axis, v, f"{w}.grid", n)
    return grid


def _check_samples(samples: Any, grid: Mapping[str, Any], sw: str) -> None:
    """``samples``: {n, seed, axes}, each axis known, not also a grid axis, with one distribution."""
    if not isinstance(samples, Mapping):
        raise ConfigError(f"{sw}: expected {{n, seed, axes}}, got {samples!r}")
    check_keys(samples, {"n", "seed", "axes"}, sw, required={"n", "axes"})
    get_number(samples, "n", sw, minimum=1)
    if "seed" in samples:
        get_number(samples, "seed", sw, minimum=0)
    if not isinstance(samples["axes"], Mapping) or not samples["axes"]:
        raise ConfigError(f"{sw}.axes: expected a mapping axis -> distribution")
    for axis, spec in samples["axes"].items():
        if axis not in AXES and not is_scenario_axis(axis):
            raise ConfigError(f"{sw}.axes: unknown axis {axis!r}; expected one of {sorted(AXES)} or "
                              f"scenario.<key>")
        if axis in grid:
            raise ConfigError(f"{sw}.axes.{axis}: also a grid axis; vary it in one place")
        _check_distribution(spec, f"{sw}.axes.{axis}")


def _checked_run_values(runs: Sequence[Mapping[str, Any]], w: str, n: int) -> Iterator[tuple[str, Any]]:
    """Check every run's values (sampled values too: a choice list may hold a bad entry); yield each
    distinct value of a ``scenario.<key>`` axis once, for the scenario loader to check, as it is met."""
    seen: set[tuple[str, str]] = set()
    for i, r in enumerate(runs):
        for axis, v in r.items():
            check_axis_value(axis, v, f"{w}: run {i}", n)
            tag = (axis, json.dumps(v, sort_keys=True, default=repr))
            if is_scenario_axis(axis) and tag not in seen:
                seen.add(tag)
                yield axis, v


def _report_maps(data: Mapping[str, Any], w: str) -> list[dict[str, Any]]:
    """``report.maps``: each a mapping of x, y (and z, by, title)."""
    rep = data.get("report") or {}
    check_keys(rep, {"maps"}, f"{w}.report")
    maps: list[dict[str, Any]] = []
    for i, m in enumerate(rep.get("maps") or []):
        mw = f"{w}.report.maps[{i}]"
        check_keys(m, {"x", "y", "z", "by", "title"}, mw, required={"x", "y"})
        maps.append(dict(m))
    return maps
