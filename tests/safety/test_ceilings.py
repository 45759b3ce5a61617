"""Every finite value has a ceiling: a config value past what the wire, the robot or the loop can
mean is refused at load with one message naming the field; a setpoint too long to plan is refused
as an event, and the gateway runs on; a key given twice in one YAML mapping is refused, never
silently the last one."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from elastic_hil.app import run_in_process
from gateway.config import MAX_SAMPLE_TIMEOUT_S, gateway_config_from_mapping, load_gateway_config
from gateway.control.moves import MAX_MOVE_S
from gateway.runtime.gateway import State
from plumbing.validation import ConfigError, load_yaml
from virtual_robot.config import load_robot_config, robot_config_from_mapping

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
_ch = itertools.count()


def _gateway(**blocks) -> dict:
    data = yaml.safe_load((CONFIGS / "gateway.yaml").read_text())
    for key, block in blocks.items():
        data[key] = {**data.get(key, {}), **block}
    return data


def _load_gateway(data: dict):
    return gateway_config_from_mapping(data, CONFIGS, "gateway.yaml")


@pytest.mark.parametrize("block, key, value", [
    ("safety", "torque_rate_limit_nm_per_cycle", 1e12),
    ("safety", "stale_cycles", 10**9),
    ("safety", "external_timeout_cycles", 10**9),
    ("safety", "sample_timeout_s", 1e12),
    ("move", "duration_s", 1e9),
    ("move", "start_s", 1e9),
])
def test_a_value_past_its_ceiling_is_refused_naming_the_field(block: str, key: str, value: float) -> None:
    with pytest.raises(ConfigError, match=f"{block}.{key}: must be <="):
        _load_gateway(_gateway(**{block: {key: value}}))


def test_the_ceilings_leave_the_shipped_config_as_it_was() -> None:
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    assert np.array_equal(gc.safety.torque_limit_nm, gc.nominal.torque_limit_nm)  # under the wire's 2047.75 N m
    assert gc.safety.sample_timeout_s <= MAX_SAMPLE_TIMEOUT_S and gc.move.duration_s <= MAX_MOVE_S


def test_a_torque_limit_above_the_wire_or_the_robot_is_refused() -> None:
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    robot = gc.nominal.torque_limit_nm.tolist()
    above_robot = [robot[0] + 1.0] + robot[1:]
    with pytest.raises(ConfigError, match=r"torque_limit_nm\[0\]: .* above the robot file's"):
        _load_gateway(_gateway(safety={"torque_limit_nm": above_robot}))
    with pytest.raises(ConfigError, match=r"torque_limit_nm\[1\]: 1e\+06 N m .* classical wire's 2047.75 N m"):
        _load_gateway(_gateway(safety={"torque_limit_nm": [robot[0], 1e6, robot[2]]}))
    within = [r - 1.0 for r in robot]
    assert _load_gateway(_gateway(safety={"torque_limit_nm": within})).safety.torque_limit_nm.tolist() == within


@pytest.mark.parametrize("key, value", [("watchdog_cycles", 10**9), ("lockstep_timeout_s", 1e12)])
def test_the_robots_watchdog_and_wait_have_ceilings(key: str, value: float) -> None:
    data = yaml.safe_load((CONFIGS / "robot.yaml").read_text())
    data["node"] = {**(data.get("node") or {}), key: value}
    with pytest.raises(ConfigError, match=f"node.{key}: must be <="):
        robot_config_from_mapping(data, CONFIGS, "robot.yaml")


def test_a_key_given_twice_is_refused_with_both_lines(tmp_path: Path) -> None:
    text = (CONFIGS / "gateway.yaml").read_text() + "\nsafety:\n  torque_rate_limit_nm_per_cycle: 1000000\n"
    f = tmp_path / "gateway.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as err:
        load_yaml(f)
    first = next(i for i, line in enumerate(text.splitlines()) if line.startswith("safety:")) + 1
    message = str(err.value)
    assert "\n" not in message and "duplicate key 'safety'" in message and f"first on line {first}" in message
    assert load_yaml(CONFIGS / "gateway.yaml")  # the shipped one has no key twice


def test_a_setpoint_too_long_to_plan_is_refused_and_the_gateway_runs_on(tmp_path: Path) -> None:
    rc, gc = load_robot_config(CONFIGS / "robot.yaml"), load_gateway_config(CONFIGS / "gateway.yaml")
    seen = {}

    def client(k, robot, gateway, stop) -> None:
        if k == 900:  # after the configured move
            gateway.request("setpoint", {"joint": 1, "amplitude_deg": 5.0, "duration_s": 1e9})
        if k == 990:
            seen["state"] = gateway.state

    run_in_process(rc, gc, 1000, tmp_path / "c.mcap", channel=f"ceil-{next(_ch)}", robot_hook=client)
    with open(tmp_path / "c.mcap", "rb") as f:
        events = [json.loads(m.data) for _, c, m in make_reader(f).iter_messages() if c.topic == "/events"]
    refused = [e for e in events if e["kind"] == "setpoint_refused"]
    assert seen["state"] is State.ACTIVE and not any(e["kind"] == "fault" for e in events)
    assert len(refused) == 1 and f"(0, {MAX_MOVE_S:g}] s" in refused[0]["payload"]["reason"]
