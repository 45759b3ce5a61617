"""Feeds that must never drive a robot: a gateway with --listen-only, fed a recorded bus by a player,
estimates every cycle and transmits nothing (auto_arm on, and an arm request, notwithstanding);
separate processes on python-can's in-process `virtual` interface are refused with one line."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import can

from drivers.codec import FrameDatabase
from elastic_hil.app import run_in_process
from gateway.runtime.gateway import Gateway, State
from tests.integration.test_gateway_runtime import _configs

CYCLES = 200


def test_a_listen_only_gateway_fed_by_a_player_estimates_and_never_transmits(tmp_path: Path) -> None:
    rc, gc = _configs()
    log = tmp_path / "bus.log"
    run_in_process(rc, gc, CYCLES, None, lockstep=True, can_log=log)
    db = FrameDatabase()
    robot_ids = {db.codecs_by_name[n].frame_id for n in db.sent_by("ROBOT")}
    recorded = [m for m in can.LogReader(str(log)) if m.arbitration_id in robot_ids]

    channel = "listen-only-test"
    gc = replace(gc, safety=replace(gc.safety, auto_arm=True))
    spy = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    gw_bus = can.Bus(interface="virtual", channel=channel)
    player = can.Bus(interface="virtual", channel=channel)
    gw = Gateway(gc, gw_bus, db, listen_only=True)
    gw.request("arm")
    stop = threading.Event()
    t = threading.Thread(target=gw.run, args=(stop.is_set,), daemon=True)
    t.start()
    try:
        for m in recorded:  # the player: the robot's frames, a cycle at a time (a pause before each SYNC)
            if m.arbitration_id == db.codecs_by_name["ROBOT_SYNC"].frame_id:
                time.sleep(0.002)
            player.send(can.Message(arbitration_id=m.arbitration_id, data=m.data, is_extended_id=False))
        deadline = time.monotonic() + 30
        while gw.stats.cycles < CYCLES - 2 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        stop.set()
        t.join(5)
    seen = []
    while (m := spy.recv(0.05)) is not None:
        seen.append(m.arbitration_id)
    for b in (spy, gw_bus, player):
        b.shutdown()
    gateway_ids = {db.codecs_by_name[n].frame_id for n in db.sent_by("GATEWAY")}
    assert gw.stats.cycles >= CYCLES - 2  # it estimated the played cycles
    assert not gateway_ids & set(seen), sorted(set(seen) & gateway_ids)  # and never sent a frame
    # never ACTIVE (a host stall between a played SYNC and its sensors may FAULT it on stale data: still silent)
    assert gw.state is not State.ACTIVE and set(seen) <= robot_ids


def test_separate_processes_on_the_virtual_interface_are_refused_with_one_line() -> None:
    for module in ("gateway", "virtual_robot"):
        r = subprocess.run([sys.executable, "-m", module, "-i", "virtual", "--no-zenoh", "--cycles", "1"],
                           capture_output=True, text=True, timeout=120)
        lines = [line for line in r.stderr.splitlines() if line.strip()]
        assert r.returncode == 2 and len(lines) == 1 and "inside one process" in lines[0], r.stderr
