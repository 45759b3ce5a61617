"""Adapters: python-can's real slcan interface over a pseudo-terminal whose device is unplugged and
plugged back in (tests/slcan_device.py speaks the slcan protocol); every python-can failure at open
is one line naming the interface and what it needs, exit 2."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import can
import pytest

from drivers.bus import BusSettings, open_bus
from drivers.codec import FrameDatabase
from elastic_hil.app import run_in_process
from gateway.runtime.gateway import Gateway, State
from tests.slcan_device import SlcanDevice
from tests.integration.test_gateway_runtime import _configs

pytest.importorskip("serial", reason="the slcan interface needs pyserial (elastic-hil[slcan])")


def _recorded_robot_frames(tmp_path: Path, cycles: int) -> list[list[can.Message]]:
    """The robot's frames of a lock-step run, cycle by cycle (each list starts with its SYNC)."""
    rc, gc = _configs()
    log = tmp_path / "bus.log"
    run_in_process(rc, gc, cycles, None, lockstep=True, can_log=log)
    db = FrameDatabase()
    robot_ids = {db.codecs_by_name[n].frame_id for n in db.sent_by("ROBOT")}
    sync = db.codecs_by_name["ROBOT_SYNC"].frame_id
    out: list[list[can.Message]] = []
    for m in can.LogReader(str(log)):
        if m.arbitration_id not in robot_ids:
            continue
        if m.arbitration_id == sync:
            # a recorded robot hears no command: its SYNC says so (PrevFresh/PrevApplied 0); with the
            # recorded bits, a cycle the gateway missed under load read as a second master's command
            frame = replace(db.decode(m.arbitration_id, m.data), prev_applied=False, prev_fresh=False)
            m = can.Message(arbitration_id=m.arbitration_id, data=db.encode(frame)[1], is_extended_id=False)
        if m.arbitration_id == sync or not out:
            out.append([])
        out[-1].append(m)
    return out


def _wait(condition, timeout_s: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition() and time.monotonic() < deadline:
        time.sleep(0.02)
    return condition()


def test_a_gateway_on_slcan_survives_the_adapter_being_unplugged_and_plugged_back(tmp_path: Path) -> None:
    cycles = _recorded_robot_frames(tmp_path, 3000)
    device = SlcanDevice(tmp_path / "ttyCAN0")
    _, gc = _configs(sample_timeout_s=0.05, auto_arm=True)
    settings = BusSettings(interface="slcan", channel=str(device.link), bitrate=1_000_000,
                           options={"sleep_after_open": 0})
    gc = replace(gc, bus=replace(gc.bus, interface="slcan", channel=str(device.link)))
    db = FrameDatabase()
    ids = db.received_by("GATEWAY", gc.bus.bus_layout)
    gw = Gateway(gc, open_bus(settings, ids), db, reopen_bus=lambda: open_bus(settings, ids))
    stop, fed = threading.Event(), threading.Event()
    cmd_id = db.codecs_by_name["GW_TORQUE_CMD"].frame_id

    def robot() -> None:  # the recorded robot's frames onto the 'bus' behind the adapter, 3 ms a cycle
        for cycle in cycles:
            if stop.is_set():
                return
            for m in cycle:
                device.inject(m)  # nothing reaches the host while the adapter is unplugged
            time.sleep(0.003)
        fed.set()

    def commands(enabled: bool | None = None) -> int:
        return sum(1 for m in list(device.received) if m.arbitration_id == cmd_id
                   and (enabled is None or bool(m.data[-1] & 1) == enabled))

    threads = [threading.Thread(target=gw.run, args=(stop.is_set,), daemon=True), threading.Thread(target=robot, daemon=True)]
    for t in threads:
        t.start()
    try:
        assert _wait(lambda: gw.state is State.ACTIVE and commands() > 50), (gw.state, gw.fault_reason)
        device.unplug()
        assert _wait(lambda: gw.state is State.FAULT and gw.fault_reason.startswith("bus ")), gw.fault_reason
        time.sleep(0.5)
        device.plug_in()
        assert _wait(lambda: device.is_open)  # the gateway opened the new device (its backoff is <= 2 s)
        device.received.clear()
        read_before = gw.stats.cycles
        assert _wait(lambda: gw.stats.cycles > read_before + 50)  # it reads through the new device
        assert gw.state is State.FAULT and commands(enabled=True) == 0  # no torque without a re-arm
        gw.request("arm")
        assert _wait(lambda: gw.state is State.ACTIVE and commands(enabled=True) > 20), (gw.state, gw.fault_reason)
        assert not fed.is_set()  # all of it happened while the robot was still sending
    finally:
        stop.set()
        for t in threads:
            t.join(5)
        from drivers.bus import close_bus
        close_bus(gw.bus)
        device.unplug()


@pytest.mark.parametrize("interface, needs", [("kvaser", "CANlib"), ("pcan", "PCAN-Basic"),
                                              ("gs_usb", "elastic-hil[gs_usb]"), ("no_such_interface", "")])
def test_an_adapter_that_cannot_open_is_one_line_naming_what_it_needs(interface: str, needs: str) -> None:
    r = subprocess.run([sys.executable, "-m", "gateway", "-i", interface, "-c", "0", "--no-zenoh", "--cycles", "1"],
                       capture_output=True, text=True, timeout=120)
    errors = [line for line in r.stderr.splitlines() if line.startswith("elastic-hil gateway: error:")]
    assert r.returncode == 2 and len(errors) == 1 and "Traceback" not in r.stderr, r.stderr
    assert f"interface={interface!r}" in errors[0] and needs in errors[0]


def test_bus_check_opens_the_adapter_listens_and_names_the_contract_frames(tmp_path: Path, capsys) -> None:
    import json

    from elastic_hil.cli import main

    device = SlcanDevice(tmp_path / "ttyCAN0")
    db = FrameDatabase()
    stop = threading.Event()

    def robot() -> None:
        from drivers.frames import Sync
        k = 0
        while not stop.is_set():
            cid, data = db.encode(Sync(alive=k % 16, cycle=k))
            device.inject(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
            device.inject(can.Message(arbitration_id=0x7FF, data=b"\x00", is_extended_id=False))
            k += 1
            time.sleep(0.01)

    t = threading.Thread(target=robot, daemon=True)
    t.start()
    try:
        rc = main(["bus-check", "-i", "slcan", "-c", str(device.link), "--bus-kwargs", "sleep_after_open=0",
                   "--seconds", "1.0", "--json"])
    finally:
        stop.set()
        t.join(2)
        device.unplug()
    report = json.loads(capsys.readouterr().out)
    assert rc == 0 and report["opened"] and report["interfaces"]["slcan"] == "ok"
    assert report["frames"]["ROBOT_SYNC"] > 10 and report["frames"]["0x7FF (not in the contract)"] > 10
    assert not [c for c in device.commands if c[0] in "tTdDbB"]  # it listened: nothing was transmitted
    assert main(["bus-check", "-i", "kvaser", "-c", "0", "--json"]) == 2
    assert json.loads(capsys.readouterr().out)["opened"] is False
