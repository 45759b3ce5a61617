"""The virtual robot's own config file: which robot, which bus, the node's clock and watchdog, Zenoh, faults."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from drivers.bus import BusSettings, bus_settings_from_mapping
from plumbing.engines import ENGINES
from drivers.motor_wire import check_description_on_layout
from plumbing.validation import ConfigError, as_block, check_keys, get_int, get_number, get_path, load_yaml
from robot_model.description import RobotDescription, load_robot_description
from plumbing.zenoh_session import ZenohSettings, zenoh_settings_from_mapping
from virtual_robot.faults import Fault, fault_from_mapping
from virtual_robot.node import NodeConfig

TOP_KEYS = frozenset({"robot", "joints_simulated", "bus", "node", "zenoh", "faults"})
NODE_KEYS = frozenset({"watchdog_cycles", "lockstep", "lockstep_timeout_s", "substeps", "seed", "noise", "friction",
                       "engine", "spin_us", "command_window_us"})


@dataclass(frozen=True)
class RobotConfig:
    path: Path
    description: RobotDescription
    bus: BusSettings
    node: NodeConfig
    zenoh: ZenohSettings
    faults: tuple[Fault, ...] = field(default_factory=tuple)


def node_config_from_mapping(block: Mapping[str, Any] | None, cycle_hz: float, where: str) -> NodeConfig:
    block = as_block(block, where)
    check_keys(block, NODE_KEYS, where)
    d = NodeConfig()
    for key in ("lockstep", "noise", "friction"):
        if key in block and not isinstance(block[key], bool):
            raise ConfigError(f"{where}.{key}: expected true or false, got {block[key]!r}")
    engine = block.get("engine", d.engine)
    if engine not in ENGINES:
        raise ConfigError(f"{where}.engine: expected native or python, got {engine!r}")
    return NodeConfig(
        cycle_hz=cycle_hz,
        # ceilings: a watchdog of at most a second of lost commands, a lock-step wait of at most a minute
        watchdog_cycles=get_int(block, "watchdog_cycles", where, d.watchdog_cycles, minimum=1,
                                maximum=max(1, int(round(cycle_hz)))),
        lockstep=block.get("lockstep", d.lockstep),
        lockstep_timeout_s=get_number(block, "lockstep_timeout_s", where, d.lockstep_timeout_s, positive=True,
                                      maximum=60.0),
        substeps=get_int(block, "substeps", where, d.substeps, minimum=1, maximum=64),
        seed=get_int(block, "seed", where, d.seed, minimum=0),
        noise=block.get("noise", d.noise), friction=block.get("friction", d.friction), engine=engine,
        spin_us=get_number(block, "spin_us", where, d.spin_us, minimum=0.0, maximum=500.0),
        command_window_us=command_window_us(block, cycle_hz, where),
    )


def command_window_us(block: Mapping[str, Any], cycle_hz: float, where: str) -> float | None:
    """node.command_window_us: 50 us up to the period less 100 us (the plant's step and the sleep need
    that much of the cycle); absent or null: 60 % of the period."""
    if block.get("command_window_us") is None:
        return None
    period_us = 1e6 / cycle_hz
    return get_number(block, "command_window_us", where, None, minimum=50.0, maximum=period_us - 100.0)


def robot_config_from_mapping(data: Mapping[str, Any], base: Path, where: str) -> RobotConfig:
    check_keys(data, TOP_KEYS, where, required={"robot"})
    robot_path = get_path(data, "robot", where, base)
    n = None if data.get("joints_simulated") is None else get_int(data, "joints_simulated", where, minimum=1)
    desc = load_robot_description(robot_path, n)
    bus = bus_settings_from_mapping(data.get("bus"), f"{where}: bus")
    if desc.n > bus.bus_layout.joints:
        raise ConfigError(f"{where}: robot simulates {desc.n} joints but bus layout {bus.layout!r} carries "
                          f"{bus.bus_layout.joints}; use layout: fd (with fd: true) for six joints")
    check_description_on_layout(desc, bus.bus_layout.fd, bus.cycle_hz, where)  # the classical wire's unwrap speed
    node = node_config_from_mapping(data.get("node"), bus.cycle_hz, f"{where}: node")
    zen = zenoh_settings_from_mapping(data.get("zenoh", {"enabled": False}), f"{where}: zenoh")
    faults_list = data.get("faults") or []
    if not isinstance(faults_list, list):
        raise ConfigError(f"{where}.faults: expected a list of faults, got {faults_list!r}")
    faults = tuple(fault_from_mapping(f, f"{where}: faults[{i}]", desc.n) for i, f in enumerate(faults_list))
    return RobotConfig(Path(where), desc, bus, node, zen, faults)


def load_robot_config(path: str | Path) -> RobotConfig:
    p = Path(path)
    return robot_config_from_mapping(load_yaml(p), p.parent, str(p))
