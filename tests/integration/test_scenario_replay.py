"""Replay that holds: every standard scenario's MCAP replays bit for bit with the configuration it
embeds (no config given, whatever configs/gateway.yaml says); a CAN log of a run replays with its
scenario's config; the CLI reports the largest difference per topic and fails when not reproduced."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from elastic_hil.app import run_in_process
from elastic_hil.scenario import STANDARD_SET, load_scenario
from gateway.replay import replay

CYCLES = 350  # past each scenario's move or step start (0.2 s)


@pytest.mark.parametrize("name", STANDARD_SET)
def test_every_standard_scenario_replays_bit_for_bit_from_its_embedded_configuration(tmp_path: Path, name: str) -> None:
    sc = load_scenario(name)
    path = tmp_path / "run.mcap"
    run_in_process(sc.robot_config(), sc.gateway_config(), CYCLES, path, lockstep=sc.lockstep)
    res = replay(path)  # nothing told: the MCAP's own configuration
    assert res.config_source == "embedded in the MCAP"
    assert len(res.recorded) >= CYCLES - 2 and res.identical() == len(res.recorded)
    assert res.largest_difference() == {"estimate": 0.0, "command": 0.0} and res.within(0.0)


def test_a_can_log_replays_with_its_scenario_and_the_cli_reports_per_topic(tmp_path: Path) -> None:
    sc = load_scenario("lwr_axis2_pd")  # not the default gateway.yaml's robot: the config must come along
    mcap, log = tmp_path / "run.mcap", tmp_path / "bus.log"
    run_in_process(sc.robot_config(), sc.gateway_config(), CYCLES, mcap, lockstep=True, can_log=log)
    recorded = replay(mcap)
    from_log = replay(log, sc.gateway_config())
    assert len(from_log.replayed) >= CYCLES - 2
    # the log has no estimates of its own; its replay equals the MCAP's replay
    by_cycle = {r["cycle"]: r for r in recorded.replayed}
    diffs = [abs(a - b) for r in from_log.replayed if r["cycle"] in by_cycle
             for a, b in zip(r["q"], by_cycle[r["cycle"]]["q"])]
    assert len(diffs) >= CYCLES - 2 and max(diffs) <= 1e-12

    cli = [sys.executable, "-m", "elastic_hil.cli", "replay"]
    ok = subprocess.run(cli + [str(mcap), "--json", "--out", str(tmp_path / "again.mcap")],
                        capture_output=True, text=True, timeout=300)
    report = json.loads(ok.stdout)
    assert ok.returncode == 0 and report["reproduced"] and report["largest_difference"]["estimate"] == 0.0
    assert (tmp_path / "again.mcap").stat().st_size > 1000
    # replayed under another configuration (the KR15's default gateway config) it is not reproduced: exit 1
    other = subprocess.run(cli + [str(mcap), "--config", str(Path(__file__).resolve().parents[2] / "configs" /
                                                             "gateway.yaml"), "--json"],
                           capture_output=True, text=True, timeout=300)
    assert other.returncode in (1, 2), other.stderr  # refused (joint count) or not reproduced, never "identical"
    bad = subprocess.run(cli + [str(log)], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "records no configuration" in bad.stderr
