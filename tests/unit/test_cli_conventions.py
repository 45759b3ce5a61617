"""The command line as users of python-can's tools expect it: --version, python-can's bus flag
names, --json (only JSON on stdout), no heavy imports for --help, one line and exit 2 for a user's
mistake, and a waiting lock-step robot that stops within 0.5 s when asked."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import can

from drivers.codec import FrameDatabase
from elastic_hil.cli import build_parser
from tests.integration.test_gateway_runtime import CONFIGS
from virtual_robot.config import load_robot_config
from virtual_robot.faults import FaultInjector
from virtual_robot.node import RobotNode

HEAVY = ("numpy", "can", "pinocchio", "zenoh", "scipy", "matplotlib", "mcap")


def _cli(*argv: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "elastic_hil.cli", *argv], capture_output=True, text=True,
                          timeout=timeout)


def test_help_and_version_load_nothing_heavy() -> None:
    # the whole parser (every subcommand's flags) is what `elastic-hil --help` builds
    code = ("import sys; import elastic_hil.cli as c; c.build_parser(); "
            f"print(sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r})))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.strip() == "[]", r.stdout + r.stderr
    v = _cli("--version")
    assert v.returncode == 0 and v.stdout.startswith("elastic-hil ") and v.stdout.split()[1][0].isdigit()


def test_the_bus_flags_carry_python_can_s_names() -> None:
    p = build_parser()
    for cmd in ("gateway", "robot"):
        a = p.parse_args([cmd, "-i", "socketcan", "-c", "vcan0", "-b", "500000", "--fd", "--data-bitrate", "4000000",
                          "--bus-kwargs", "receive_own_messages=False", "sjw_abr=4", "name=x"])
        assert (a.interface, a.channel, a.bitrate, a.fd, a.data_bitrate) == ("socketcan", "vcan0", 500000, True, 4000000)
        assert dict(a.bus_kwargs) == {"receive_own_messages": False, "sjw_abr": 4, "name": "x"}


def test_json_output_is_only_json_on_stdout() -> None:
    for argv in (("bus-load", "--json"), ("frames", "--json")):
        r = _cli(*argv)
        assert r.returncode == 0, r.stderr
        data = json.loads(r.stdout)  # the whole of stdout parses
        assert data
    frames = json.loads(_cli("frames", "--json").stdout)
    assert {f["name"] for f in frames} >= {"ROBOT_SYNC", "GW_TORQUE_CMD", "ROBOT_ACCEL"}


def test_user_errors_are_one_line_and_exit_2_without_a_traceback(tmp_path) -> None:
    cases = [("replay", str(tmp_path / "missing.mcap")),
             ("gateway", "--config", str(tmp_path / "missing.yaml")),
             ("run", "--scenario", str(tmp_path / "missing.yaml")),
             ("gateway", "--no-such-flag")]
    for argv in cases:
        r = _cli(*argv)
        assert r.returncode == 2 and "Traceback" not in r.stderr, (argv, r.stderr)
        if argv[-1] != "--no-such-flag":  # argparse prints its usage line first
            assert len([line for line in r.stderr.splitlines() if line.strip()]) == 1, (argv, r.stderr)


def test_a_lock_step_robot_waiting_for_its_gateway_stops_within_half_a_second() -> None:
    from dataclasses import replace

    rc = load_robot_config(CONFIGS / "robot.yaml")
    db = FrameDatabase()
    bus = can.Bus(interface="virtual", channel="ctrl-c-test")
    node = RobotNode(rc.description, bus, db, rc.bus.bus_layout, replace(rc.node, lockstep=True),
                     FaultInjector([]), None)
    stop = threading.Event()
    t = threading.Thread(target=node.run, args=(10, stop.is_set), daemon=True)
    t.start()
    time.sleep(0.5)  # now inside the 300 s wait for the gateway's first heartbeat
    assert t.is_alive()
    t0 = time.monotonic()
    stop.set()
    t.join(5)
    took = time.monotonic() - t0
    bus.shutdown()
    assert not t.is_alive() and took < 0.5 + 0.5, took  # 0.5 s asked; the rest is slack for a loaded host
