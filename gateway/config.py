"""The gateway's config file: the nominal robot it assumes, bus, observer, controller, move, safety,
Zenoh, logging. Validated on load: unknown keys, wrong types, unsafe gains give one clear message."""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from drivers.bus import BusSettings, bus_settings_from_mapping
from drivers.codec import FrameDatabase
from plumbing.engines import ENGINES
from drivers.motor_wire import check_description_on_layout
from plumbing.validation import (ConfigError, check_keys, get_block, get_bool, get_int, get_number, get_path,
                            get_vector, load_yaml)
from robot_model.description import RobotDescription, load_robot_description, scaled_description
from plumbing.zenoh_session import ZenohSettings, zenoh_settings_from_mapping
from gateway.control.design import CONTROLLERS, ControllerSettings
from gateway.control.moves import FEEDFORWARDS, MAX_MOVE_S, MoveSpec, is_tracking, move_of, move_violations
from gateway.estimation.registry import OBSERVER_KINDS, ObserverSettings
from gateway.engine import resolve_engine

TOP = frozenset({"robot", "joints_observed", "nominal_scale", "bus", "observer", "controller", "move", "safety",
                 "zenoh", "log", "authority", "engine"})
SCALE = frozenset({"link_mass", "stiffness", "motor_inertia", "damping", "friction", "coupling"})
OBSERVER = frozenset({"kind", "omega_rad_s", "sigma_min_threshold"})
CONTROLLER = frozenset({"kind", "bandwidth_rad_s", "torque_source", "friction_compensation", "feedforward", "gains",
                        "gain_scheduling"})
MOVE = frozenset({"joint", "amplitude_deg", "duration_s", "start_s"})
SAFETY = frozenset({"torque_limit_nm", "torque_rate_limit_nm_per_cycle", "stale_cycles", "auto_arm",
                    "external_timeout_cycles", "sample_timeout_s", "max_sync_gap", "max_gain_ratio"})
LOG = frozenset({"mcap", "flush_s"})
AUTHORITY = frozenset({"lease_s", "required"})
KINDS = CONTROLLERS + ("external",)
MAX_SAMPLE_TIMEOUT_S = 30.0  # how long a cycle's frames may be waited for: half the longest lock-step wait


@dataclass(frozen=True)
class SafetySettings:
    torque_limit_nm: np.ndarray
    torque_rate_limit_nm_per_cycle: float = 200.0
    stale_cycles: int = 5
    auto_arm: bool = True
    external_timeout_cycles: int = 20
    sample_timeout_s: float = 0.0005
    max_sync_gap: int = 1  # SYNC counter steps 2..max_sync_gap are lost cycles (flagged); beyond: rejected
    max_gain_ratio: float = 10.0  # run-time gains: at most this times the designed ones (per joint)


@dataclass(frozen=True)
class AuthoritySettings:
    """One controlling client at a time (gateway.runtime.authority): its lease, and whether a client must hold
    control to command at all."""

    lease_s: float = 1.0
    required: bool = False


@dataclass(frozen=True)
class GatewayConfig:
    path: Path
    nominal: RobotDescription
    bus: BusSettings
    observer: ObserverSettings
    controller: ControllerSettings
    move: MoveSpec
    safety: SafetySettings
    zenoh: ZenohSettings
    mcap_path: Path | None = None
    flush_s: float = 0.5
    authority: AuthoritySettings = AuthoritySettings()
    extra: dict[str, Any] = field(default_factory=dict)
    # the mapping this config was made from, the robot path made absolute: what an MCAP embeds so a
    # replay runs with exactly this configuration (gateway_config_from_mapping(resolved, ...) rebuilds it)
    resolved: dict[str, Any] = field(default_factory=dict)
    engine: str = "native"  # the cycle's engine that runs: native (gateway/native) or python (the reference)


def nominal_scale(block: Mapping[str, Any], key: str, where: str, n: int) -> float | np.ndarray:
    """A nominal_scale entry: one factor for all joints, or a list of one per observed joint."""
    if isinstance(block.get(key), (list, tuple)):
        return np.asarray(get_vector(block, key, where, n, positive=True))
    return get_number(block, key, where, positive=True)


def observer_settings(ob: Mapping[str, Any], ow: str) -> ObserverSettings:
    """The ``observer`` block."""
    check_keys(ob, OBSERVER, ow)
    kind = ob.get("kind", "deluca")
    if kind not in OBSERVER_KINDS:
        raise ConfigError(f"{ow}.kind: {kind!r}; expected one of {list(OBSERVER_KINDS)}")
    return ObserverSettings(str(kind), get_number(ob, "omega_rad_s", ow, 250.0, positive=True),
                            get_number(ob, "sigma_min_threshold", ow, 0.05, positive=True))


def controller_settings(cb: Mapping[str, Any], cw: str, n: int) -> ControllerSettings:
    """The ``controller`` block (``n``: the observed joints, one gain each)."""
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
        gains = {k: get_vector(gains, k, f"{cw}.gains", n) for k in gains}
    return ControllerSettings(kind, get_number(cb, "bandwidth_rad_s", cw, 30.0, positive=True), ts,
                              get_bool(cb, "friction_compensation", cw, True), ff, gains,
                              get_bool(cb, "gain_scheduling", cw, False))


def safety_settings(sb: Mapping[str, Any], sw: str, desc: RobotDescription, bus: BusSettings) -> SafetySettings:
    """The ``safety`` block, every value under a ceiling: a torque limit within what the wire's
    command frame carries and the robot file's own limit, a rate limit of at most one full swing per
    cycle, and counts and timeouts of at most a second or so of the loop."""
    check_keys(sb, SAFETY, sw)
    wire_nm = FrameDatabase().torque_command_range_nm(bus.bus_layout)
    if "torque_limit_nm" in sb:
        limit = np.asarray(get_vector(sb, "torque_limit_nm", sw, desc.n, positive=True))
        for j, (lim, robot_lim) in enumerate(zip(limit, desc.torque_limit_nm)):
            if lim > min(wire_nm, robot_lim):
                raise ConfigError(f"{sw}.torque_limit_nm[{j}]: {lim:g} N m is above the robot file's "
                                  f"{robot_lim:g} N m or the {bus.layout} wire's {wire_nm:g} N m")
    else:
        limit = np.minimum(desc.torque_limit_nm, wire_nm)
    cycles_per_s = int(round(bus.cycle_hz))
    return SafetySettings(
        limit, get_number(sb, "torque_rate_limit_nm_per_cycle", sw, 200.0, positive=True,
                          maximum=2.0 * float(np.max(limit))),
        get_int(sb, "stale_cycles", sw, 5, minimum=1, maximum=max(1, cycles_per_s // 10)),
        get_bool(sb, "auto_arm", sw, True),
        get_int(sb, "external_timeout_cycles", sw, 20, minimum=1, maximum=cycles_per_s),
        get_number(sb, "sample_timeout_s", sw, 0.5 / bus.cycle_hz, positive=True, maximum=MAX_SAMPLE_TIMEOUT_S),
        get_int(sb, "max_sync_gap", sw, 1, minimum=1, maximum=100),
        get_number(sb, "max_gain_ratio", sw, 10.0, minimum=1.0, maximum=1e6))


def gateway_config_from_mapping(data: Mapping[str, Any], base: Path, where: str) -> GatewayConfig:
    check_keys(data, TOP, where, required={"robot"})
    n = None if data.get("joints_observed") is None else get_int(data, "joints_observed", where, minimum=1)
    desc = load_robot_description(get_path(data, "robot", where, base), n)
    sc = get_block(data, "nominal_scale", where)
    check_keys(sc, SCALE, f"{where}: nominal_scale")
    desc = scaled_description(desc, **{k: nominal_scale(sc, k, f"{where}: nominal_scale", desc.n) for k in sc})
    bus = bus_settings_from_mapping(data.get("bus"), f"{where}: bus")
    if desc.n > bus.bus_layout.joints:
        raise ConfigError(f"{where}: {desc.n} observed joints but bus layout {bus.layout!r} carries {bus.bus_layout.joints}")
    check_description_on_layout(desc, bus.bus_layout.fd, bus.cycle_hz, where)  # the classical wire's unwrap speed
    observer = observer_settings(get_block(data, "observer", where), f"{where}: observer")
    controller = controller_settings(get_block(data, "controller", where), f"{where}: controller", desc.n)
    mb = get_block(data, "move", where)
    mw = f"{where}: move"
    check_keys(mb, MOVE, mw)
    duration = get_number(mb, "duration_s", mw, 1.0, positive=True, maximum=MAX_MOVE_S)
    start = get_number(mb, "start_s", mw, 0.2, minimum=0, maximum=MAX_MOVE_S)
    if isinstance(mb.get("amplitude_deg"), (list, tuple)):
        if "joint" in mb:
            raise ConfigError(f"{mw}: a list amplitude_deg moves every joint (one entry each); drop 'joint'")
        amps = np.deg2rad(get_vector(mb, "amplitude_deg", mw, desc.n))
        move = replace(move_of(amps, duration, start), total_s=start + duration + 0.05)
    else:
        joint = get_int(mb, "joint", mw, 1, minimum=1, maximum=desc.n)
        move = MoveSpec(joint, np.deg2rad(get_number(mb, "amplitude_deg", mw, 0.0, minimum=-180, maximum=180)),
                        duration, start, total_s=start + duration + 0.05)
    safety = safety_settings(get_block(data, "safety", where), f"{where}: safety", desc, bus)
    kind, ff = controller.kind, controller.feedforward
    kind_ff = ff or ("rigid" if kind == "motor_pd" else "elastic")
    refused = move_violations(desc, desc.q_initial_rad, move, 1.0 / bus.cycle_hz, is_tracking(kind, kind_ff))
    if refused:  # planned from the configured initial pose, as the gateway will (it rests there)
        raise ConfigError(f"{mw}.amplitude_deg: the move is refused: " + "; ".join(refused))
    ab = get_block(data, "authority", where)
    aw = f"{where}: authority"
    check_keys(ab, AUTHORITY, aw)
    authority = AuthoritySettings(get_number(ab, "lease_s", aw, 1.0, positive=True, maximum=3600),
                                  get_bool(ab, "required", aw, False))
    lb = get_block(data, "log", where)
    check_keys(lb, LOG, f"{where}: log")
    if lb.get("mcap") is not None and not isinstance(lb["mcap"], str):
        raise ConfigError(f"{where}: log.mcap: expected a file path or null, got {lb['mcap']!r}")
    engine = data.get("engine", "native")
    if engine not in ENGINES:
        raise ConfigError(f"{where}: engine: expected one of {list(ENGINES)}, got {engine!r}")
    engine = resolve_engine(engine)  # the native cycle runs (12) and the fused kinds (gateway/native/fused.hpp)
    return GatewayConfig(
        Path(where), desc, bus, observer, controller, move, safety,
        zenoh_settings_from_mapping(data.get("zenoh", {"enabled": False}), f"{where}: zenoh"),
        Path(lb["mcap"]) if lb.get("mcap") else None, get_number(lb, "flush_s", f"{where}: log", 0.5, positive=True),
        authority, resolved=resolved_mapping(data, base), engine=engine)


def resolved_mapping(data: Mapping[str, Any], base: Path) -> dict[str, Any]:
    """``data`` as plain JSON-able values with the robot description's path absolute."""
    out = copy.deepcopy(dict(data))
    out["robot"] = str((base / str(data["robot"])).resolve())
    return out


def load_gateway_config(path: str | Path) -> GatewayConfig:
    p = Path(path)
    return gateway_config_from_mapping(load_yaml(p), p.parent, str(p))
