"""Scenario files (``configs/scenarios/*.yaml``): one HIL run, validated on load.

Schema (all keys but ``name`` optional; paths relative to the scenario file):
  name: str                       identifier, also the file stem by convention
  title: str                      what the run shows
  kind: observer | control        which figures the report draws
  robot_config: path              the virtual robot's node config   (default ../robot.yaml)
  gateway_config: path            the gateway's config              (default ../gateway.yaml)
  robot: {...}                    deep-merged into the robot config (e.g. robot: robots/lwr_axis2.yaml)
  gateway: {...}                  deep-merged into the gateway config
  controller: str                 gateway controller.kind
  bandwidth_rad_s: float          gateway controller.bandwidth_rad_s
  feedforward: elastic | rigid | gravity
  trajectory: {joint, amplitude_deg, duration_s, start_s}   (amplitude_deg: a number for ``joint``, or a
                                  list, one per joint: a multi-joint move; checked against the limits)
  noise: bool                     sensor noise on the robot
  seed: int                       the robot's noise seed
  faults: [ ... ]                 robot faults (virtual_robot.faults)
  run_s: float                    run length
  clock: lockstep | realtime
  bus: {...}                      merged into both bus blocks (interface, channel, ...)
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from plumbing.validation import ConfigError, check_keys, get_block, get_int, get_number, get_path, get_str, load_yaml
from gateway.config import GatewayConfig, gateway_config_from_mapping
from virtual_robot.config import RobotConfig, robot_config_from_mapping

KEYS = frozenset({"name", "title", "kind", "robot_config", "gateway_config", "robot", "gateway", "controller",
                  "bandwidth_rad_s", "feedforward", "trajectory", "noise", "seed", "faults", "run_s", "clock", "bus"})
SCENARIOS = Path(__file__).resolve().parents[1] / "configs" / "scenarios"
# each a different run (test_scenarios checks it): the 30 deg observer figure is control_long_fullstate's
# the estimators compared: matched and K off by 10 %, on the 30 deg and a three-joint move
FUSED_SET = ("fused_30deg", "fused_30deg_k10", "fused_3joint", "fused_3joint_k10")
STANDARD_SET = ("observer_short", "control_long_fullstate", "control_long_fullstate_rigid", "control_long_pd_elastic",
                "control_long_pd", "lwr_axis2_pd", "lwr_axis2_statefeedback") + FUSED_SET
# the control comparison: feedback (motor PD, full-state (13)) x feedforward (rigid, elastic INVDYN)
CONTROL_GRID = {("motor PD", "rigid"): "control_long_pd", ("motor PD", "elastic"): "control_long_pd_elastic",
                ("full-state (13)", "rigid"): "control_long_fullstate_rigid",
                ("full-state (13)", "elastic"): "control_long_fullstate"}


@dataclass(frozen=True)
class Scenario:
    name: str
    title: str
    kind: str
    path: Path
    robot_mapping: dict[str, Any]
    gateway_mapping: dict[str, Any]
    robot_base: Path
    gateway_base: Path
    run_s: float
    lockstep: bool

    def robot_config(self) -> RobotConfig:
        return robot_config_from_mapping(self.robot_mapping, self.robot_base, f"{self.path} (robot)")

    def gateway_config(self) -> GatewayConfig:
        return gateway_config_from_mapping(self.gateway_mapping, self.gateway_base, f"{self.path} (gateway)")

    def setup(self) -> str:
        """What the run depends on (both configs, length, clock), without name and title: two
        scenarios with the same setup are the same run under two names."""
        import json
        strip = lambda m: {k: v for k, v in m.items() if k not in ("zenoh", "log")}  # noqa: E731
        return json.dumps([strip(self.robot_mapping), strip(self.gateway_mapping), str(self.robot_base),
                           str(self.gateway_base), self.run_s, self.lockstep], sort_keys=True, default=str)

    def is_step(self) -> bool:
        """A set-point step: the reference is faster than the closed loop (duration x bandwidth < 1),
        so the response is a step response, not the tracking of a move."""
        g = self.gateway_config()
        return g.move.duration_s * g.controller.bandwidth_rad_s < 1.0

    def with_bus(self, **bus: Any) -> "Scenario":
        from dataclasses import replace
        r, g = copy.deepcopy(self.robot_mapping), copy.deepcopy(self.gateway_mapping)
        r.setdefault("bus", {}).update(bus)
        g.setdefault("bus", {}).update(bus)
        return replace(self, robot_mapping=r, gateway_mapping=g)


def deep_merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), dict):
            out[k] = deep_merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def standard_file(path: str | Path, folder: Path) -> Path:
    """``path`` as given, or the standard file of that name in ``folder`` (``observer_short`` ->
    configs/scenarios/observer_short.yaml) when no such file exists."""
    p = Path(path)
    if not p.exists() and (folder / f"{path}.yaml").exists():
        return folder / f"{path}.yaml"
    return p


def load_scenario(path: str | Path) -> Scenario:
    p = standard_file(path, SCENARIOS)
    data = load_yaml(p)
    w = str(p)
    check_keys(data, KEYS, w, required={"name"})
    kind = data.get("kind", "control")
    if kind not in ("observer", "control"):
        raise ConfigError(f"{w}.kind: expected 'observer' or 'control', got {kind!r}")
    clock = data.get("clock", "lockstep")
    if clock not in ("lockstep", "realtime"):
        raise ConfigError(f"{w}.clock: expected 'lockstep' or 'realtime', got {clock!r}")
    rpath = get_path({"robot_config": "../robot.yaml", **data}, "robot_config", w, p.parent)
    gpath = get_path({"gateway_config": "../gateway.yaml", **data}, "gateway_config", w, p.parent)
    robot = deep_merge(load_yaml(rpath), get_block(data, "robot", w))
    gateway = deep_merge(load_yaml(gpath), get_block(data, "gateway", w))
    if not isinstance(gateway.get("controller", {}), dict):
        raise ConfigError(f"{w}: gateway.controller: expected a mapping of keys, got {gateway['controller']!r}")
    robot["zenoh"] = dict(robot.get("zenoh") or {}, enabled=False)  # in-process runs keep truth in the MCAP
    gateway["zenoh"] = dict(gateway.get("zenoh") or {}, enabled=False)
    ctrl = gateway.setdefault("controller", {})
    for key, target in (("controller", "kind"), ("bandwidth_rad_s", "bandwidth_rad_s"), ("feedforward", "feedforward")):
        if key in data:
            ctrl[target] = data[key]
    if "trajectory" in data:
        check_keys(data["trajectory"], {"joint", "amplitude_deg", "duration_s", "start_s"}, f"{w}.trajectory")
        gateway["move"] = dict(data["trajectory"])
    node = robot.setdefault("node", {})
    if "noise" in data:
        if not isinstance(data["noise"], bool):
            raise ConfigError(f"{w}.noise: expected true or false")
        node["noise"] = data["noise"]
    if "seed" in data:
        node["seed"] = get_int(data, "seed", w, minimum=0)
    if "faults" in data:
        robot["faults"] = list(data["faults"] or [])
    for block in (robot, gateway):
        block.setdefault("bus", {}).update(get_block(data, "bus", w))
    name = get_str(data, "name", w, "")
    sc = Scenario(name, get_str(data, "title", w, name), kind, p, robot, gateway, rpath.parent,
                  gpath.parent, get_number(data, "run_s", w, 2.0, positive=True, maximum=600), clock == "lockstep")
    sc.robot_config()  # validate both now: one clear message naming the field
    sc.gateway_config()
    return sc
