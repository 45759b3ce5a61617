"""One run's scenario: the base scenario with the run's parameters applied (controller, gains, move,
seed, ``scenario.<key>`` axes), its seeded bus faults, the plant it simulates (the robot file's
description with the run's mismatch), the gateway's gain check before it starts, and the run's identity
(``run_key``) and self-contained task description (``run_spec``)."""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np
import yaml

from plumbing.validation import ConfigError
from elastic_hil.campaign.schema import GAIN_KEYS, SCALE_AXES, Campaign, _resolve_portable, is_scenario_axis
from elastic_hil.scenario import deep_merge

if TYPE_CHECKING:
    from elastic_hil.scenario import Scenario

SENSOR_FRAMES = {"classical": ("ROBOT_MOTOR_POS", "ROBOT_JOINT_TORQUE", "ROBOT_ACCEL"), "fd": ("ROBOT_FD_SENSORS",)}
PAYLOAD_FRAME = "flange"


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
    """One run's self-contained task description: its key, the base scenario, its parameters, run length
    and time-outs, and whether its MCAP comes back (what a worker needs, nothing else)."""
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
                   extra_faults: Sequence[Mapping[str, Any]] = ()) -> Scenario:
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
    if gc.controller.kind == "albu_schaeffer":
        alpha = gravity_stiffness_bound(nom.model, nom.q_lower_rad, nom.q_upper_rad, 500)
        if gc.controller.gains:
            kP, kD, kT, kS = (np.asarray(gc.controller.gains[k], dtype=float) for k in GAIN_KEYS)
        elif gc.controller.gain_scheduling:
            return None
        else:
            g = [_albu_design(float(B[i]), float(K[i]), float(D[i]), float(m[i]), float(gc.controller.bandwidth_rad_s), alpha)
                 for i in range(nom.n)]
            kP, kD, kT, kS = (np.array([x[j] for x in g]) for j in range(4))
        check_albu_schaeffer_gains(K, D, kP, kD, kT, kS, alpha)
        LinearizedJoints(B, K, D, m).check_stable(albu_state_gain(K, kP, kD, kT, kS).T, "(14)")
        return {"kP": kP.tolist(), "kD": kD.tolist(), "kT": kT.tolist(), "kS": kS.tolist()}
    if gc.controller.kind == "full_state":
        for i in range(nom.n):
            full_state_gains(B[i], K[i], D[i], m[i], gc.controller.bandwidth_rad_s)
    elif gc.controller.kind == "motor_pd":
        for i in range(nom.n):
            motor_pd_for_bandwidth(B[i], K[i], D[i], m[i], gc.controller.bandwidth_rad_s)
    return None
