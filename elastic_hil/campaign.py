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

import bisect
import copy
import csv
import functools
import hashlib
import itertools
import json
import math
import shutil
import sys
import tempfile
import time
import traceback
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import yaml

from plumbing.validation import ConfigError, check_keys, get_number, load_yaml
from elastic_hil.scenario import SCENARIOS, KEYS as SCENARIO_KEYS, deep_merge, standard_file

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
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
SENSOR_FRAMES = {"classical": ("ROBOT_MOTOR_POS", "ROBOT_JOINT_TORQUE", "ROBOT_ACCEL"), "fd": ("ROBOT_FD_SENSORS",)}
PAYLOAD_FRAME = "flange"


# ---- the campaign file -------------------------------------------------------------------------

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
    w = str(p)
    check_keys(data, TOP, w, required={"base"})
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
    keep_raw = str(data.get("keep", "none")).strip()
    parts = keep_raw.split()
    if parts == ["none"] or parts == ["all"]:
        keep = (parts[0], 0)
    elif len(parts) == 2 and parts[0] == "worst" and parts[1].isdigit() and int(parts[1]) > 0:
        keep = ("worst", int(parts[1]))
    else:
        raise ConfigError(f"{w}.keep: expected 'worst N', 'all' or 'none', got {data.get('keep')!r}")
    # validate the base now (one clear message) and learn the number of simulated joints
    sc = build_scenario(base, {}, None)
    n = sc.robot_config().description.n
    grid = data.get("grid") or {}
    if not isinstance(grid, Mapping):
        raise ConfigError(f"{w}.grid: expected a mapping axis -> list of values, got {grid!r}")
    for axis, values in grid.items():
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{w}.grid.{axis}: expected a non-empty list of values, got {values!r}")
        for v in values:
            check_axis_value(axis, v, f"{w}.grid", n)
    samples = data.get("samples")
    if samples is not None:
        sw = f"{w}.samples"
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
    runs = expand_runs(grid, samples, n)
    seen: set[tuple[str, str]] = set()
    for i, r in enumerate(runs):  # sampled values too: a choice list may hold a bad entry
        for axis, v in r.items():
            check_axis_value(axis, v, f"{w}: run {i}", n)
            tag = (axis, json.dumps(v, sort_keys=True, default=repr))
            if is_scenario_axis(axis) and tag not in seen:
                seen.add(tag)
                try:
                    build_scenario(base, {axis: v}, n)
                except ConfigError as e:
                    raise ConfigError(f"{w}: axis {axis} = {v!r}: {e}") from None
    rep = data.get("report") or {}
    check_keys(rep, {"maps"}, f"{w}.report")
    maps = []
    for i, m in enumerate(rep.get("maps") or []):
        mw = f"{w}.report.maps[{i}]"
        check_keys(m, {"x", "y", "z", "by", "title"}, mw, required={"x", "y"})
        maps.append(dict(m))
    base_sc = sc
    timeout_s = get_number(data, "timeout_s", w, 300.0, positive=True)
    lst = get_number(data, "lockstep_timeout_s", w, positive=True) if "lockstep_timeout_s" in data else None
    return Campaign(str(data.get("name", p.stem)), str(data.get("title", data.get("name", p.stem))), p, base_name,
                    base, get_number(data, "run_s", w, base_sc.run_s, positive=True, maximum=600), timeout_s, lst,
                    keep, str(data.get("worst_by", "residual_p2p")), tuple(runs), tuple(maps), n)


# ---- one run: parameters -> scenario -> plant -> lock-step run -> one row ------------------------

@functools.lru_cache(maxsize=64)
def _file_digest(portable: str) -> str:
    p = _resolve_portable(portable)
    return hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "missing"


def run_key(base: Mapping[str, Any], params: Mapping[str, Any], run_s: float, lockstep_timeout_s: float | None) -> str:
    """The run's identity: a hash of everything in the campaign that decides its result (parameters, the
    base scenario, the robot and gateway config files' contents), not of where it runs."""
    files = [_file_digest(str(base[k])) for k in ("robot_config", "gateway_config") if k in base]
    blob = json.dumps({"base": base, "params": params, "run_s": run_s, "lockstep_timeout_s": lockstep_timeout_s,
                       "files": files}, sort_keys=True, separators=(",", ":"), default=repr)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def run_spec(c: Campaign, params: Mapping[str, Any], keep_mcap: bool | None = None) -> dict[str, Any]:
    return {"key": run_key(c.base, params, c.run_s, c.lockstep_timeout_s), "campaign": c.name, "base": c.base,
            "params": dict(params), "run_s": c.run_s, "timeout_s": c.timeout_s,
            "lockstep_timeout_s": c.lockstep_timeout_s,
            "keep_mcap": (c.keep[0] != "none") if keep_mcap is None else keep_mcap}


def scenario_mapping(base: Mapping[str, Any], params: Mapping[str, Any], n: int | None) -> dict[str, Any]:
    """The scenario keys this run's parameters set (controller, move, seed, bus faults, ...)."""
    s = copy.deepcopy(dict(base))
    s["robot_config"] = str(_resolve_portable(str(s["robot_config"])))
    s["gateway_config"] = str(_resolve_portable(str(s["gateway_config"])))
    gw: dict[str, Any] = {}
    ctrl = params.get("controller")
    if isinstance(ctrl, str):
        s["controller"] = ctrl
    elif isinstance(ctrl, Mapping):
        s["controller"] = ctrl["kind"]
        for k in ("bandwidth_rad_s", "feedforward"):
            if k in ctrl:
                s[k] = ctrl[k]
        for k in ("gains", "torque_source"):
            if k in ctrl:
                gw.setdefault("controller", {})[k] = ctrl[k]
    for k in ("bandwidth_rad_s", "feedforward"):
        if k in params:
            s[k] = params[k]
    if "gains" in params:
        gw.setdefault("controller", {})["gains"] = params["gains"]
    if "gains" in gw.get("controller", {}) and n is not None:
        gw["controller"]["gains"] = {k: _per_joint(v, n) for k, v in gw["controller"]["gains"].items()}
    if "observer_omega_rad_s" in params:
        gw.setdefault("observer", {})["omega_rad_s"] = params["observer_omega_rad_s"]
    if gw:
        s["gateway"] = deep_merge(s.get("gateway") or {}, gw)
    traj = dict(s.get("trajectory") or {})
    traj.update(params.get("move") or {})
    for k in ("amplitude_deg", "duration_s"):
        if k in params:
            traj[k] = params[k]
    if traj:
        s["trajectory"] = traj
    if "seed" in params:
        s["seed"] = int(params["seed"])
    for axis in sorted(a for a in params if is_scenario_axis(a)):
        keys = axis.split(".")[1:]
        over: Any = copy.deepcopy(params[axis])
        for k in reversed(keys[1:]):
            over = {k: over}
        s = deep_merge(s, {keys[0]: over})
    return s


def _per_joint(v: Any, n: int) -> list[float]:
    return [float(x) for x in v] if isinstance(v, (list, tuple)) else [float(v)] * n


def bus_faults(params: Mapping[str, Any], layout: str, cycles: int, seed: int) -> list[dict[str, Any]]:
    """Seeded per-cycle drops and delays of the sensor frames (single-cycle faults of virtual_robot.faults)."""
    out: list[dict[str, Any]] = []
    drop, delay = float(params.get("drop_rate", 0.0)), float(params.get("delay_rate", 0.0))
    if drop <= 0 and delay <= 0:
        return out
    rng = np.random.default_rng([seed, 0xB05])
    late = int(params.get("delay_cycles", 1))
    for frame in SENSOR_FRAMES[layout]:
        u = rng.random((cycles, 2))
        for k in range(1, cycles):  # cycle 0 opens the run: no fault before the first sample
            if u[k, 0] < drop:
                out.append({"kind": "drop_frame", "frame": frame, "start": k, "end": k + 1})
            elif u[k, 1] < delay:
                out.append({"kind": "delay_frame", "frame": frame, "cycles": late, "start": k, "end": k + 1})
    return out


def plant_description(desc: Any, params: Mapping[str, Any]) -> Any:
    """The virtual robot's true description with this run's mismatch: per-joint scales of K, D, B (S
    with B), friction and link mass, a payload at the flange, the accelerometer's mount error and noise."""
    import pinocchio as pin

    n = desc.n
    s = {a: np.asarray(_per_joint(params.get(a, 1.0), n)) for a in SCALE_AXES}
    model = desc.model.copy()
    for i in range(n):  # body of joint i+1 (a reduced model has its locked bodies merged into the last one)
        if s["link_mass"][i] != 1.0:
            I = model.inertias[i + 1]
            model.inertias[i + 1] = pin.Inertia(I.mass * s["link_mass"][i], I.lever, I.inertia * s["link_mass"][i])
    payload = float(params.get("payload_kg", 0.0))
    if payload > 0:
        if not model.existFrame(PAYLOAD_FRAME):
            raise ConfigError(f"payload_kg: robot {desc.name} has no frame {PAYLOAD_FRAME!r} to carry it")
        f = model.frames[model.getFrameId(PAYLOAD_FRAME)]
        point = pin.Inertia(payload, np.zeros(3), np.zeros((3, 3)))
        model.inertias[f.parentJoint] = model.inertias[f.parentJoint] + f.placement.act(point)
    acc = desc.accelerometer
    mount = params.get("accel_mount_deg", 0.0)
    rpy = np.deg2rad(np.asarray(mount if isinstance(mount, (list, tuple)) else [mount, 0.0, 0.0], dtype=float))
    if np.any(rpy != 0):
        fr = model.frames[desc.accel_frame_id]
        model.frames[desc.accel_frame_id] = pin.Frame(fr.name, fr.parentJoint, fr.parentFrame,
                                                      fr.placement * pin.SE3(pin.rpy.rpyToMatrix(*rpy), np.zeros(3)),
                                                      fr.type)
    if "accel_noise_scale" in params:
        acc = replace(acc, noise_density_ug_per_sqrt_hz=acc.noise_density_ug_per_sqrt_hz * float(params["accel_noise_scale"]))
    fr = desc.friction
    friction = type(fr)(*(getattr(fr, f) * s["friction"] for f in fr.__dataclass_fields__))
    B = desc.B * s["motor_inertia"]
    return desc.with_changes(model=model, K=desc.K * s["stiffness"], D=desc.D * s["damping"], B=B,
                             S=desc.S * s["motor_inertia"][:, None], friction=friction, accelerometer=acc)


def build_scenario(base: Mapping[str, Any], params: Mapping[str, Any], n: int | None,
                   extra_faults: Sequence[Mapping[str, Any]] = ()):
    """The existing scenario mechanism (load_scenario) on a temporary file: one validation path."""
    from elastic_hil.scenario import load_scenario

    s = scenario_mapping(base, params, n)
    s["name"] = str(s.get("name", "campaign_run"))
    if extra_faults:
        s["faults"] = list(s.get("faults") or []) + [dict(f) for f in extra_faults]
    with tempfile.TemporaryDirectory(prefix="elastic-hil-run-") as d:
        f = Path(d) / "scenario.yaml"
        f.write_text(yaml.safe_dump(s, sort_keys=False))
        try:
            return load_scenario(f)
        except ConfigError as e:  # name the run's scenario, not a temporary file (the table stays reproducible)
            raise ConfigError(str(e).replace(str(f), f"scenario {s['name']!r} with this run's parameters")) from None


@functools.lru_cache(maxsize=256)
def _albu_design(B: float, K: float, D: float, m: float, omega: float, alpha: float) -> tuple[float, ...]:
    """The gateway's own gain search of (14) (seconds per joint), once per worker process and parameters."""
    from gateway.control.controllers import albu_gains_for_bandwidth
    return tuple(albu_gains_for_bandwidth(B, K, D, m, omega, alpha))


def gateway_gains_check(gc: Any) -> dict[str, list[float]] | None:
    """Before a run starts: the controller the gateway will build, checked as the gateway checks it
    ((24), (27), (36) and closed-loop stability of the linearized joints for (14); reachability for
    the pole-placed ones). Returns explicit (14) gains to hand the gateway (its search, cached), or None.
    Raises ``UnsafeGainError`` with the gateway's reason."""
    from robot_model.dynamics import mass_matrix
    from gateway.control.controllers import (LinearizedJoints, albu_state_gain, check_albu_schaeffer_gains,
                                 full_state_gains, gravity_stiffness_bound, motor_pd_for_bandwidth)

    nom = gc.nominal
    B, K, D = nom.B, nom.K, nom.D
    m = np.diag(mass_matrix(nom.model, nom.model.createData(), nom.q_initial_rad))
    if gc.controller == "albu_schaeffer":
        alpha = gravity_stiffness_bound(nom.model, nom.q_lower_rad, nom.q_upper_rad, 500)
        if gc.gains:
            kP, kD, kT, kS = (np.asarray(gc.gains[k], dtype=float) for k in GAIN_KEYS)
        elif gc.gain_scheduling:
            return None
        else:
            g = [_albu_design(float(B[i]), float(K[i]), float(D[i]), float(m[i]), float(gc.bandwidth_rad_s), alpha)
                 for i in range(nom.n)]
            kP, kD, kT, kS = (np.array([x[j] for x in g]) for j in range(4))
        check_albu_schaeffer_gains(K, D, kP, kD, kT, kS, alpha)
        LinearizedJoints(B, K, D, m).check_stable(albu_state_gain(K, kP, kD, kT, kS).T, "(14)")
        return {"kP": kP.tolist(), "kD": kD.tolist(), "kT": kT.tolist(), "kS": kS.tolist()}
    if gc.controller == "full_state":
        for i in range(nom.n):
            full_state_gains(B[i], K[i], D[i], m[i], gc.bandwidth_rad_s)
    elif gc.controller == "motor_pd":
        for i in range(nom.n):
            motor_pd_for_bandwidth(B[i], K[i], D[i], m[i], gc.bandwidth_rad_s)
    return None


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
        gc = sc.gateway_config()
        try:
            gains = gateway_gains_check(gc)
        except UnsafeGainError as e:
            out.update(status="refused", reason=f"gains refused before the run: {e}")
            return out
        if gains is not None and not gc.gains:
            gc = replace(gc, gains={k: np.asarray(v) for k, v in gains.items()})
        deadline = time.monotonic() + float(spec["timeout_s"])
        mcap = tmp / "run.mcap"
        r = run_in_process(rc, gc, cycles, mcap, lockstep=sc.lockstep, should_stop=lambda: time.monotonic() > deadline)
        done = r.robot.stats.cycles
        if done < cycles:
            out.update(status="timeout", reason=f"timed out after {spec['timeout_s']:g} s at cycle {done} of {cycles}")
        gs = r.gateway.stats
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
        row.update(state=r.gateway.state.value, fault_reason=r.gateway.fault_reason, faults=gs.faults,
                   incomplete_samples=gs.incomplete_samples, frame_errors=r.gateway.assembler.errors.total(),
                   refusals=_refusals(mcap), watchdog_trips=r.robot.stats.watchdog_trips,
                   lockstep_timeouts=r.robot.stats.lockstep_timeouts, cycles=done)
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


def _cpu_s() -> float:
    import resource
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


# ---- the cluster, the results on disk, resume --------------------------------------------------

def local_cluster(workers: int | None = None):
    """A Dask LocalCluster on this machine's cores: scheduler and workers on 127.0.0.1, no dashboard,
    one single-threaded worker process per core (runs never share a GIL)."""
    import os
    from distributed import LocalCluster
    n = workers or len(os.sched_getaffinity(0))
    return LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None,
                        scheduler_port=0, worker_dashboard_address=None, silence_logs=40)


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
    rows, timings = [], []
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


def gather_runs(client: Any, specs: Sequence[Mapping[str, Any]], on_result: Callable[[Mapping[str, Any], dict], None],
                progress: bool = True, label: str = "runs") -> None:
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

    def on_result(spec: Mapping[str, Any], res: dict) -> None:
        if not keeper.wants(spec["key"], res):
            res = dict(res, mcap=None)
        store.write(spec, res)

    if todo:
        own = client is None
        cluster = None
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
    rep = None
    if report:
        rep = write_report(c, rows, out)
    return CampaignOutcome(out / "results.csv", rep, rows, len(todo), len(specs) - len(todo),
                           time.perf_counter() - t0)


# ---- the report: robustness maps ---------------------------------------------------------------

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
    out = []
    for r in rows:
        t = {}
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
