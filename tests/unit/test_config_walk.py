"""Every number and every boolean of the shipped configs, probed with what a typo or a hostile file
puts there: NaN, infinity, a string, a boolean for a number; "no", 1 for a boolean; and every
mapping, list and string with a value of another kind. Each must be one ConfigError naming the key
(NaN compares false with every limit, so a NaN limit is no limit)."""

from __future__ import annotations

import copy
import math
from pathlib import Path
from typing import Any, Iterator

import pytest
import yaml

from plumbing.validation import ConfigError
from robot_model.description import load_robot_description
from elastic_hil.scenario import SCENARIOS, load_scenario
from gateway.config import gateway_config_from_mapping
from virtual_robot.config import robot_config_from_mapping

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
PASSED_THROUGH = {"options"}  # python-can's own keyword arguments: its business, not ours
SCALAR_OR_LIST = {"value"}  # a fault's bias: per joint, or one number for all
BAD_NUMBERS = (math.nan, math.inf, -math.inf, 10 ** 400, "12", True)
BAD_BOOLS = ("no", "false", 1, None)


def _leaves(obj: Any, path: tuple = ()) -> Iterator[tuple[tuple, Any]]:
    if isinstance(obj, dict):
        for k, v in obj.items():
            if k not in PASSED_THROUGH:
                yield from _leaves(v, path + (k,))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _leaves(v, path + (i,))
    elif isinstance(obj, (bool, int, float)):
        yield path, obj


def _with(data: dict, path: tuple, value: Any) -> dict:
    out = copy.deepcopy(data)
    node = out
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return out


def _nodes(obj: Any, path: tuple = ()) -> Iterator[tuple[tuple, Any]]:
    """Every mapping, list and string below ``obj`` (numbers and booleans are _leaves' business)."""
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, list) else ()
    for k, v in items:
        if k in PASSED_THROUGH:
            continue
        if isinstance(v, (dict, list, str)):
            yield path + (k,), v
        yield from _nodes(v, path + (k,))


def _probes(data: dict) -> Iterator[tuple[tuple, Any]]:
    for path, v in _leaves(data):
        for bad in BAD_BOOLS if isinstance(v, bool) else BAD_NUMBERS:
            yield path, bad
    for path, v in _nodes(data):  # a value of the wrong kind where a block, a list or a name belongs
        others = {dict: (5, [1], "x"), list: (5, "x", {"a": 1})}.get(type(v), (5, [1], {"a": 1}))
        if path[-1] in SCALAR_OR_LIST:
            others = tuple(o for o in others if not isinstance(o, (int, float)))
        for bad in others:
            yield path, bad


def _key_named(path: tuple) -> str:
    return next(str(p) for p in reversed(path) if isinstance(p, str))


def _check(load, data: dict) -> tuple[int, list[str]]:
    """Probe every leaf; the failures as 'path = value: what happened'."""
    bad, n = [], 0
    for path, value in _probes(data):
        n += 1
        try:
            load(_with(data, path, value))
        except ConfigError as exc:
            if _key_named(path) not in str(exc):
                bad.append(f"{path} = {value!r}: message does not name the key: {exc}")
            continue
        except Exception as exc:  # a traceback for the user
            bad.append(f"{path} = {value!r}: {type(exc).__name__}: {exc}")
            continue
        bad.append(f"{path} = {value!r}: accepted")
    return n, bad


@pytest.mark.parametrize("name", ["gateway.yaml"])
def test_every_gateway_number_and_boolean_is_checked(name) -> None:
    data = yaml.safe_load((CONFIGS / name).read_text())
    n, bad = _check(lambda d: gateway_config_from_mapping(d, CONFIGS, name), data)
    assert n > 100 and not bad, "\n".join(bad)


def test_every_robot_node_number_and_boolean_is_checked() -> None:
    data = yaml.safe_load((CONFIGS / "robot.yaml").read_text())
    data["faults"] = [{"kind": "bad_counter", "frame": "ROBOT_ACCEL", "offset": 3, "start": 500, "end": 501},
                      {"kind": "drop_frame", "frame": "ROBOT_ACCEL", "start": 10, "end": 20, "every": 2},
                      {"kind": "delay_frame", "frame": "ROBOT_SYNC", "cycles": 2, "start": 10, "end": 20},
                      {"kind": "bias_sensor", "sensor": "torque", "value": [1.0, 2.0, 3.0], "start": 1},
                      {"kind": "bias_sensor", "sensor": "accel", "value": 0.5, "start": 1},
                      {"kind": "accel_saturation", "range_mps2": 10.0, "start": 1},
                      {"kind": "encoder_glitch", "joint": 2, "counts": 50, "start": 1, "end": 3}]
    n, bad = _check(lambda d: robot_config_from_mapping(d, CONFIGS, "robot.yaml"), data)
    assert n > 60 and not bad, "\n".join(bad)


@pytest.mark.parametrize("name", ["kr15_2.yaml", "lwr_axis2.yaml"])
def test_every_robot_description_number_is_checked(tmp_path, name) -> None:
    data = yaml.safe_load((CONFIGS / "robots" / name).read_text())
    data["urdf"] = str(CONFIGS / "robots" / data["urdf"])

    def load(d: dict) -> None:
        p = tmp_path / name
        p.write_text(yaml.safe_dump(d))
        load_robot_description(p, None)

    n, bad = _check(load, data)
    assert n > 100 and not bad, "\n".join(bad)


# one scenario per robot: the others have the same keys (each probe loads both robots' models)
@pytest.mark.parametrize("name", ["observer_short", "lwr_axis2_statefeedback"])
def test_every_scenario_number_and_boolean_is_checked(tmp_path, name) -> None:
    data = yaml.safe_load((SCENARIOS / f"{name}.yaml").read_text())
    for key, default in (("robot_config", "../robot.yaml"), ("gateway_config", "../gateway.yaml")):
        data[key] = str((SCENARIOS / data.get(key, default)).resolve())
    if "robot" in data and "robot" in data["robot"]:
        data["robot"]["robot"] = str((CONFIGS / data["robot"]["robot"]).resolve())
    if "gateway" in data and "robot" in data["gateway"]:
        data["gateway"]["robot"] = str((CONFIGS / data["gateway"]["robot"]).resolve())

    def load(d: dict) -> None:
        p = tmp_path / f"{name}.yaml"
        p.write_text(yaml.safe_dump(d))
        load_scenario(p)

    n, bad = _check(load, data)
    assert n > 10 and not bad, "\n".join(bad)
