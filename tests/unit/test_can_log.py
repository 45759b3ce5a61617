"""CAN logs out: the frames a run puts on the bus, written by python-can's writers (candump .log,
.asc, .blf) and read back by python-can's readers, equal the MCAP's raw frames; the candump log
replays through the gateway; a bad --can-log path is one line and exit 2 before any bus opens."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import can
import pytest

from elastic_hil.app import run_in_process
from elastic_hil.scenario import load_scenario
from tests.integration.test_gateway_runtime import _read

CYCLES = 150


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_a_run_s_can_log_holds_exactly_the_frames_of_its_mcap(tmp_path: Path, suffix: str) -> None:
    sc = load_scenario("observer_short")
    log = tmp_path / f"bus{suffix}"
    run_in_process(sc.robot_config(), sc.gateway_config(), CYCLES, tmp_path / "run.mcap", lockstep=True, can_log=log)
    rec = _read(tmp_path / "run.mcap")
    frames = list(can.LogReader(str(log)))
    tx = [m for m in frames if not m.is_rx] if suffix != ".log" else None
    mcap_all = sorted((r["id"], r["data"]) for r in rec["/can/rx"] + rec["/can/tx"])
    assert sorted((m.arbitration_id, bytes(m.data).hex()) for m in frames) == mcap_all
    if tx is not None:  # ASC and BLF keep the direction: the gateway's own frames are Tx
        assert sorted((m.arbitration_id, bytes(m.data).hex()) for m in tx) == sorted(
            (r["id"], r["data"]) for r in rec["/can/tx"])
    times = [m.timestamp for m in frames]  # ASC keeps times relative to its start, the others absolute
    assert 0 < max(times) - min(times) < 120 and min(times) >= 0  # the sent frames are stamped too (not 0)


def test_the_candump_log_of_a_run_replays_through_the_gateway(tmp_path: Path) -> None:
    from gateway.replay import replay

    sc = load_scenario("observer_short")
    log = tmp_path / "bus.log"
    gw_cfg = sc.gateway_config()
    run_in_process(sc.robot_config(), gw_cfg, CYCLES, tmp_path / "run.mcap", lockstep=True, can_log=log)
    res = replay(log, gw_cfg)
    assert len(res.replayed) >= CYCLES - 2  # every cycle of the log estimated again


@pytest.mark.parametrize("bad", ["missing-folder/x.log", "bus.unknown", "."])
def test_a_bad_can_log_path_is_one_line_and_exit_2_before_the_bus_opens(tmp_path: Path, bad: str) -> None:
    target = tmp_path / bad if bad != "." else tmp_path
    r = subprocess.run([sys.executable, "-m", "gateway", "-i", "socketcan", "-c", "no-such-can9", "--no-zenoh",
                        "--can-log", str(target), "--cycles", "1"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "--can-log" in lines[0] and "Traceback" not in r.stderr, r.stderr
