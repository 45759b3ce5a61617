"""Scenario files: the standard set loads and validates; a bad key is named; a short run reports."""

from __future__ import annotations

from pathlib import Path

import pytest

from plumbing.validation import ConfigError
from elastic_hil.scenario import SCENARIOS, STANDARD_SET, load_scenario


def test_the_standard_set_loads_and_validates() -> None:
    for name in STANDARD_SET:
        sc = load_scenario(SCENARIOS / f"{name}.yaml")
        assert sc.name == name
        assert sc.gateway_config().controller.kind in ("full_state", "motor_pd", "albu_schaeffer")


def test_unknown_scenario_key_is_named(tmp_path: Path) -> None:
    f = tmp_path / "bad.yaml"
    f.write_text("name: bad\ntrajectroy: {joint: 1}\n")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['trajectroy'\]"):
        load_scenario(f)


def test_wrong_type_in_a_merged_block_names_the_field(tmp_path: Path) -> None:
    f = tmp_path / "bad2.yaml"
    f.write_text(f"name: bad2\nrobot_config: {SCENARIOS.parent / 'robot.yaml'}\n"
                 f"gateway_config: {SCENARIOS.parent / 'gateway.yaml'}\ngateway: {{safety: {{stale_cycles: many}}}}\n")
    with pytest.raises(ConfigError, match=r"safety.stale_cycles: expected a number"):
        load_scenario(f)


def test_a_short_scenario_run_writes_mcap_report_and_figure(tmp_path: Path) -> None:
    from dataclasses import replace

    from elastic_hil.runs import run_scenario

    sc = replace(load_scenario("observer_short"), run_s=0.6)
    result = run_scenario(sc, tmp_path)
    for f in ("run.mcap", "report.md", "metrics.json", "observer_short.png"):
        assert (tmp_path / f).stat().st_size > 0
    m = result["metrics"]
    e = m["estimation"]["observer_12"]
    assert len(e["rms_err_dq"]) == 3  # every observed joint
    assert e["rms_err_dq"][0] < 0.05 * m["peak_dq"][0]  # the short move, over the wire (5e-5 rad theta steps)
    text = (tmp_path / "report.md").read_text()
    assert "observer_short" in text and "K -5 %, link mass +5 %, friction -20 %" in text  # the mismatch is stated
    assert "from cycle 0" in text


def test_no_standard_scenario_is_another_under_a_second_name() -> None:
    setups = {}
    for name in STANDARD_SET:
        sc = load_scenario(name)
        assert sc.setup() not in setups, f"{name} is the same run as {setups.get(sc.setup())}"
        setups[sc.setup()] = name
    # the reviewer's pair: observer_long was control_long_fullstate under another name
    assert "observer_long" not in STANDARD_SET
    assert load_scenario("lwr_axis2_pd").is_step() and not load_scenario("control_long_pd").is_step()


def test_nominal_scale_per_joint_and_scalar(tmp_path: Path) -> None:
    """K, B, D, friction, link mass and S scale per joint; a scalar means all joints."""
    import numpy as np

    from robot_model.description import load_robot_description
    from gateway.config import gateway_config_from_mapping

    robots = SCENARIOS.parent / "robots"
    truth = load_robot_description(robots / "kr15_2.yaml", 3)
    scale = {"stiffness": [0.9, 1.0, 1.1], "damping": 2.0, "motor_inertia": [1.0, 1.2, 1.0],
             "friction": [0.5, 1.0, 1.0], "link_mass": [1.0, 1.3, 1.0], "coupling": [1.0, 1.0, 0.5]}
    cfg = gateway_config_from_mapping({"robot": "kr15_2.yaml", "nominal_scale": scale}, robots, "t")
    nom = cfg.nominal
    assert np.allclose(nom.K, truth.K * [0.9, 1.0, 1.1])
    assert np.allclose(nom.D, truth.D * 2.0)
    assert np.allclose(nom.B, truth.B * [1.0, 1.2, 1.0])
    assert np.allclose(nom.friction.coulomb_nm, truth.friction.coulomb_nm * [0.5, 1.0, 1.0])
    masses = [nom.model.inertias[i].mass / truth.model.inertias[i].mass for i in (1, 2, 3)]
    assert np.allclose(masses, [1.0, 1.3, 1.0])
    assert np.isclose(nom.S[1, 2], truth.S[1, 2] * 0.5)  # S no longer follows B: its own scale
    with pytest.raises(ConfigError, match=r"nominal_scale.stiffness: expected a list of 3 numbers"):
        gateway_config_from_mapping({"robot": "kr15_2.yaml", "nominal_scale": {"stiffness": [1.0, 1.0]}}, robots, "t")
    with pytest.raises(ConfigError, match=r"nominal_scale.friction\[1\]: must be > 0"):
        gateway_config_from_mapping({"robot": "kr15_2.yaml", "nominal_scale": {"friction": [1.0, 0.0, 1.0]}}, robots,
                                    "t")
