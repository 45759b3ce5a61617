"""The gateway's config file: the nominal robot it assumes, bus, observer, controller, move, safety,
Zenoh, logging. Validated on load: unknown keys, wrong types, unsafe gains give one clear message."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from drivers.bus import BusSettings, bus_settings_from_mapping
from drivers.config import ConfigError, check_keys, get_number, get_vector, load_yaml
from drivers.robot_description import RobotDescription, load_robot_description, scaled_description
from drivers.zenoh_session import ZenohSettings, zenoh_settings_from_mapping
from gateway.estimation import CONTROLLERS, ENGINES, FEEDFORWARDS, MoveSpec, resolve_engine

TOP = frozenset({"robot", "joints_observed", "nominal_scale", "bus", "observer", "controller", "move", "safety",
                 "zenoh", "log", "engine"})
SCALE = frozenset({"link_mass", "stiffness", "motor_inertia", "damping", "friction"})
OBSERVER = frozenset({"omega_rad_s", "sigma_min_threshold"})
CONTROLLER = frozenset({"kind", "bandwidth_rad_s", "torque_source", "friction_compensation", "feedforward", "gains",
                        "gain_scheduling"})
MOVE = frozenset({"joint", "amplitude_deg", "duration_s", "start_s"})
SAFETY = frozenset({"torque_limit_nm", "torque_rate_limit_nm_per_cycle", "stale_cycles", "auto_arm",
                    "external_timeout_cycles", "sample_timeout_s"})
LOG = frozenset({"mcap", "flush_s"})
KINDS = CONTROLLERS + ("external",)


@dataclass(frozen=True)
class SafetySettings:
    torque_limit_nm: np.ndarray
    torque_rate_limit_nm_per_cycle: float = 200.0
    stale_cycles: int = 5
    auto_arm: bool = True
    external_timeout_cycles: int = 20
    sample_timeout_s: float = 0.0005


@dataclass(frozen=True)
class GatewayConfig:
    path: Path
    nominal: RobotDescription
    bus: BusSettings
    observer_omega_rad_s: float
    sigma_min_threshold: float
    controller: str
    bandwidth_rad_s: float
    torque_source: str
    friction_compensation: bool
    feedforward: str | None
    gains: dict | None
    move: MoveSpec
    safety: SafetySettings
    zenoh: ZenohSettings
    mcap_path: Path | None = None
    flush_s: float = 0.5
    gain_scheduling: bool = False
    extra: dict[str, Any] = field(default_factory=dict)
    engine: str = "native"  # the cycle's engine that runs: native (gateway/native) or python (the reference)


def gateway_config_from_mapping(data: Mapping[str, Any], base: Path, where: str) -> GatewayConfig:
    check_keys(data, TOP, where, required={"robot"})
    n = data.get("joints_observed")
    desc = load_robot_description((base / str(data["robot"])).resolve(), None if n is None else int(n))
    sc = dict(data.get("nominal_scale") or {})
    check_keys(sc, SCALE, f"{where}: nominal_scale")
    desc = scaled_description(desc, **{k: get_number(sc, k, f"{where}: nominal_scale", positive=True) for k in sc})
    bus = bus_settings_from_mapping(data.get("bus"), f"{where}: bus")
    if desc.n > bus.bus_layout.joints:
        raise ConfigError(f"{where}: {desc.n} observed joints but bus layout {bus.layout!r} carries {bus.bus_layout.joints}")
    ob = dict(data.get("observer") or {})
    check_keys(ob, OBSERVER, f"{where}: observer")
    cb = dict(data.get("controller") or {})
    cw = f"{where}: controller"
    check_keys(cb, CONTROLLER, cw)
    kind = cb.get("kind", "full_state")
    if kind not in KINDS:
        raise ConfigError(f"{cw}.kind: {kind!r}; expected one of {list(KINDS)}")
    ts = cb.get("torque_source", "observer")
    if ts not in ("observer", "sensor"):
        raise ConfigError(f"{cw}.torque_source: expected 'observer' or 'sensor', got {ts!r}")
    ff = cb.get("feedforward")
    if ff is not None and ff not in FEEDFORWARDS:
        raise ConfigError(f"{cw}.feedforward: expected one of {list(FEEDFORWARDS)}, got {ff!r}")
    gains = cb.get("gains")
    if gains is not None:
        check_keys(gains, {"kP", "kD", "kT", "kS"}, f"{cw}.gains", required={"kP", "kD", "kT", "kS"})
        gains = {k: get_vector(gains, k, f"{cw}.gains", desc.n) for k in gains}
    mb = dict(data.get("move") or {})
    mw = f"{where}: move"
    check_keys(mb, MOVE, mw)
    joint = int(get_number(mb, "joint", mw, 1, minimum=1, maximum=desc.n))
    move = MoveSpec(joint, np.deg2rad(get_number(mb, "amplitude_deg", mw, 0.0, minimum=-180, maximum=180)),
                    get_number(mb, "duration_s", mw, 1.0, positive=True), get_number(mb, "start_s", mw, 0.2, minimum=0),
                    total_s=get_number(mb, "start_s", mw, 0.2, minimum=0) + get_number(mb, "duration_s", mw, 1.0, positive=True) + 0.05)
    sb = dict(data.get("safety") or {})
    sw = f"{where}: safety"
    check_keys(sb, SAFETY, sw)
    limit = np.asarray(get_vector(sb, "torque_limit_nm", sw, desc.n, positive=True)) if "torque_limit_nm" in sb \
        else desc.torque_limit_nm.copy()
    if "auto_arm" in sb and not isinstance(sb["auto_arm"], bool):
        raise ConfigError(f"{sw}.auto_arm: expected true or false")
    safety = SafetySettings(
        limit, get_number(sb, "torque_rate_limit_nm_per_cycle", sw, 200.0, positive=True),
        int(get_number(sb, "stale_cycles", sw, 5, minimum=1)), sb.get("auto_arm", True),
        int(get_number(sb, "external_timeout_cycles", sw, 20, minimum=1)),
        get_number(sb, "sample_timeout_s", sw, 0.5 / bus.cycle_hz, positive=True))
    lb = dict(data.get("log") or {})
    check_keys(lb, LOG, f"{where}: log")
    engine = data.get("engine", "native")
    if engine not in ENGINES:
        raise ConfigError(f"{where}: engine: expected one of {list(ENGINES)}, got {engine!r}")
    return GatewayConfig(
        Path(where), desc, bus, get_number(ob, "omega_rad_s", f"{where}: observer", 250.0, positive=True),
        get_number(ob, "sigma_min_threshold", f"{where}: observer", 0.05, positive=True), kind,
        get_number(cb, "bandwidth_rad_s", cw, 30.0, positive=True), ts, bool(cb.get("friction_compensation", True)),
        ff, gains, move, safety, zenoh_settings_from_mapping(data.get("zenoh", {"enabled": False}), f"{where}: zenoh"),
        Path(lb["mcap"]) if lb.get("mcap") else None, get_number(lb, "flush_s", f"{where}: log", 0.5, positive=True),
        bool(cb.get("gain_scheduling", False)), engine=resolve_engine(engine))


def load_gateway_config(path: str | Path) -> GatewayConfig:
    p = Path(path)
    return gateway_config_from_mapping(load_yaml(p), p.parent, str(p))
