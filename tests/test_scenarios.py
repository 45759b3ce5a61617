"""Scenario files: the standard set loads and validates; a bad key is named; a short run reports."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.config import ConfigError
from elastic_hil.scenario import SCENARIOS, STANDARD_SET, load_scenario


def test_the_standard_set_loads_and_validates() -> None:
    for name in STANDARD_SET:
        sc = load_scenario(SCENARIOS / f"{name}.yaml")
        assert sc.name == name
        assert sc.gateway_config().controller in ("full_state", "motor_pd", "albu_schaeffer")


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
    assert m["rms_err_dq"] < 0.05 * m["peak_dq"]  # the short move, over the wire (5e-5 rad theta steps)
    assert "observer_short" in (tmp_path / "report.md").read_text()
