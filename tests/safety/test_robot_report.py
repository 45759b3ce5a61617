"""The loop checks itself: the robot's report in each SYNC (PrevApplied, PrevFresh) against the
command the gateway sent for that cycle. A robot applying torque the gateway sent with enable off,
or a robot that stops applying the gateway's enabled commands while it is ACTIVE (a tripped
watchdog, a disabled drive), is a FAULT in the next cycle, with its reason."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

from mcap.reader import make_reader

from drivers.frames import WatchdogState
from elastic_hil.app import run_in_process
from gateway.config import load_gateway_config
from gateway.runtime.gateway import State
from virtual_robot.config import load_robot_config

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
_ch = itertools.count()


def _faults(path: Path) -> list[dict]:
    with open(path, "rb") as f:
        return [json.loads(m.data) for _, c, m in make_reader(f).iter_messages()
                if c.topic == "/events" and json.loads(m.data)["kind"] == "fault"]


def test_a_tripped_watchdog_while_active_is_a_fault_in_the_next_cycle(tmp_path: Path) -> None:
    rc, gc = load_robot_config(CONFIGS / "robot.yaml"), load_gateway_config(CONFIGS / "gateway.yaml")
    seen = {}

    def trip(k, robot, gateway, stop) -> None:
        if k == 600:
            seen["before"] = gateway.state
            robot.watchdog = WatchdogState.TRIPPED  # the drive stops applying, as after a stall of its master

    run_in_process(rc, gc, 700, tmp_path / "w.mcap", channel=f"report-{next(_ch)}", robot_hook=trip)
    [fault] = _faults(tmp_path / "w.mcap")
    assert seen["before"] is State.ACTIVE
    assert "stopped applying" in fault["payload"]["reason"]
    assert fault["cycle"] == 601  # the SYNC of 601 reports cycle 600


def test_torque_applied_against_enable_off_is_a_fault(tmp_path: Path) -> None:
    rc, gc = load_robot_config(CONFIGS / "robot.yaml"), load_gateway_config(CONFIGS / "gateway.yaml")

    def faulty_drive(k, robot, gateway, stop) -> None:
        if k == 600:
            gateway.request("disarm")  # lock-step: INACTIVE still answers every cycle, with enable off
        if k == 650:
            receive = robot._receive_commands

            def ignoring_enable(cycle: int) -> bool:  # a drive that keeps its enable on whatever it is sent
                got = receive(cycle)
                robot._enable = True
                return got
            robot._receive_commands = ignoring_enable

    run = run_in_process(rc, gc, 700, tmp_path / "e.mcap", channel=f"report-{next(_ch)}", robot_hook=faulty_drive)
    [fault] = _faults(tmp_path / "e.mcap")
    assert "commanded with enable off" in fault["payload"]["reason"] and fault["cycle"] == 651
    assert run.gateway.state is State.FAULT


def test_a_run_whose_robot_obeys_raises_no_fault(tmp_path: Path) -> None:
    rc, gc = load_robot_config(CONFIGS / "robot.yaml"), load_gateway_config(CONFIGS / "gateway.yaml")

    def operator(k, robot, gateway, stop) -> None:  # disarm and re-arm: the check restarts with the arm
        if k == 300:
            gateway.request("disarm")
        if k == 400:
            gateway.request("arm")

    run = run_in_process(rc, gc, 700, tmp_path / "ok.mcap", channel=f"report-{next(_ch)}", robot_hook=operator)
    assert _faults(tmp_path / "ok.mcap") == [] and run.gateway.state is State.ACTIVE
