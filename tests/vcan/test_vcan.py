"""Real SocketCAN: run against vcan0 wherever AF_CAN exists (``pytest -m vcan``, or the QEMU guest)."""

from __future__ import annotations

import can
import pytest

from drivers.bus import BusSettings, open_bus
from drivers.codec import FrameDatabase
from tests.conftest import has_socketcan
from tests.unit.test_frames import GOLDEN

pytestmark = [pytest.mark.vcan,
              pytest.mark.skipif(not has_socketcan("vcan0"), reason="no SocketCAN vcan0 on this kernel")]


def _pair(fd: bool):
    s = BusSettings(interface="socketcan", channel="vcan0", fd=fd, layout="fd" if fd else "classical")
    return open_bus(s), open_bus(s)


def _configs_on_vcan0(lockstep_timeout_s: float):
    """The shipped robot and gateway configs, both on vcan0; the robot lock-step with this timeout."""
    from dataclasses import replace
    from pathlib import Path

    from gateway.config import load_gateway_config
    from virtual_robot.config import load_robot_config

    configs = Path(__file__).resolve().parents[2] / "configs"
    rc = load_robot_config(configs / "robot.yaml")
    gc = load_gateway_config(configs / "gateway.yaml")
    vcan = dict(interface="socketcan", channel="vcan0")
    rc = replace(rc, bus=replace(rc.bus, **vcan), node=replace(rc.node, lockstep_timeout_s=lockstep_timeout_s))
    return rc, replace(gc, bus=replace(gc.bus, **vcan))


def _recv_skip_others(bus: can.BusABC, timeout: float = 2.0) -> can.Message:
    msg = bus.recv(timeout)
    assert msg is not None, "frame did not arrive on vcan0"
    return msg


def test_frame_arrives_with_identical_bytes() -> None:
    a, b = _pair(fd=False)
    try:
        sent = can.Message(arbitration_id=0x123, data=bytes(range(8)), is_extended_id=False)
        a.send(sent)
        got = _recv_skip_others(b)
        assert (got.arbitration_id, bytes(got.data), got.dlc, got.is_fd) == (0x123, bytes(range(8)), 8, False)
    finally:
        a.shutdown(); b.shutdown()


@pytest.mark.parametrize("index", range(len(GOLDEN)), ids=[g[0].NAME for g in GOLDEN])
def test_every_frame_round_trips_over_socketcan(db: FrameDatabase, index: int) -> None:
    frame, can_id, hexdata = GOLDEN[index]
    codec = db.codec(frame.NAME)
    a, b = _pair(fd=True)
    try:
        cid, data = db.encode(frame)
        a.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False, is_fd=codec.is_fd,
                           bitrate_switch=codec.is_fd))
        got = _recv_skip_others(b)
        assert got.is_fd == codec.is_fd
        assert got.arbitration_id == can_id and bytes(got.data).hex() == hexdata
        assert db.decode(got.arbitration_id, bytes(got.data)) == db.decode(can_id, bytes.fromhex(hexdata))
    finally:
        a.shutdown(); b.shutdown()


def test_fd_frame_of_64_bytes_arrives_whole() -> None:
    a, b = _pair(fd=True)
    try:
        payload = bytes((7 * i) & 0xFF for i in range(64))
        a.send(can.Message(arbitration_id=0x321, data=payload, is_fd=True, bitrate_switch=True, is_extended_id=False))
        got = _recv_skip_others(b)
        assert got.is_fd and got.dlc == 64 and bytes(got.data) == payload
    finally:
        a.shutdown(); b.shutdown()


def test_the_gateway_socket_holds_a_burst_that_python_cans_default_drops() -> None:
    """python-can #657: a SocketCAN socket holds about 320 frames by default, 50 ms of this contract's
    traffic. The gateway's socket (rx_buffer_bytes, kernel ID filters) keeps all of a burst its
    reader did not get to, and never sees the frames that are not meant for it."""
    from drivers.bus import raise_receive_buffer
    from drivers.schedule import CLASSICAL
    from drivers.frames import Sync, TorqueCommand

    db = FrameDatabase()
    settings = BusSettings(interface="socketcan", channel="vcan0")
    ours = open_bus(settings, db.received_by("GATEWAY", CLASSICAL))
    default = can.Bus(interface="socketcan", channel="vcan0")  # python-can as it comes
    default.set_filters([{"can_id": 0x080, "can_mask": 0x7FF, "extended": False}])
    sender = can.Bus(interface="socketcan", channel="vcan0")
    n = 3000  # half a second of the contract's frames, none read meanwhile
    try:
        assert raise_receive_buffer(ours.socket, settings.rx_buffer_bytes) >= settings.rx_buffer_bytes
        cid, data = db.encode(Sync(0, 0))
        foreign = db.encode(TorqueCommand(0, (0.0, 0.0, 0.0), False))
        for i in range(n):
            sender.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
            if i % 100 == 0:  # a command of another node: filtered in the kernel, never queued for us
                sender.send(can.Message(arbitration_id=foreign[0], data=foreign[1], is_extended_id=False))
        got = {}
        for name, bus in (("ours", ours), ("default", default)):
            ids = []
            while (m := bus.recv(0.2)) is not None:
                ids.append(m.arbitration_id)
            got[name] = ids
        print(f"\nburst of {n}: gateway socket kept {len(got['ours'])}, python-can default {len(got['default'])}")
        assert got["ours"] == [cid] * n
        assert len(got["default"]) < n  # the complaint is real on this kernel
    finally:
        for b in (ours, default, sender):
            b.shutdown()


def test_the_controllers_error_frames_reach_the_gateway_through_its_filters() -> None:
    """The kernel passes error frames whatever the ID filters: the gateway's socket sees a bus-off."""
    from drivers.can_errors import ControllerState, decode_error_frame
    from drivers.schedule import CLASSICAL

    db = FrameDatabase()
    gateway = open_bus(BusSettings(interface="socketcan", channel="vcan0"), db.received_by("GATEWAY", CLASSICAL))
    controller = can.Bus(interface="socketcan", channel="vcan0")
    try:
        controller.send(can.Message(arbitration_id=0x040, is_error_frame=True, is_extended_id=False, data=bytes(8)))
        got = _recv_skip_others(gateway)
        assert got.is_error_frame and decode_error_frame(got.arbitration_id, bytes(got.data)).state is \
            ControllerState.BUS_OFF
    finally:
        gateway.shutdown(); controller.shutdown()


def test_robot_node_runs_lockstep_over_socketcan() -> None:
    from tests.integration.test_robot_node import KR15, run_node
    from robot_model.description import load_robot_description
    db = FrameDatabase()
    desc = load_robot_description(KR15)
    node, resp, applied = run_node(desc, db, 20, interface="socketcan", channel="vcan0")
    assert node.stats.commands_fresh == 20
    assert len([m for m in resp.received if m.arbitration_id == 0x080]) == 20


def test_robot_and_gateway_close_the_loop_over_socketcan(tmp_path) -> None:
    from elastic_hil.app import run_in_process

    rc, gc = _configs_on_vcan0(lockstep_timeout_s=2.0)
    run = run_in_process(rc, gc, 150, tmp_path / "vcan.mcap")
    assert run.gateway.stats.cycles == 150
    assert run.robot.stats.commands_fresh >= 149
    assert run.mcap.count["/can/rx"] == run.robot.stats.frames_sent


def test_an_adapter_that_goes_down_faults_the_gateway_once_and_it_recovers_the_bus(tmp_path, capsys) -> None:
    """The interface goes down mid-run (an unplugged adapter; here `ip link set vcan0 down`) and comes
    back: neither node dies, the gateway faults once with one line naming the bus, sends torque
    again only after a re-arm, and its log is whole."""
    import subprocess

    from elastic_hil.app import run_in_process
    from gateway.runtime.gateway import State
    from tests.integration.test_gateway_runtime import _read

    rc, gc = _configs_on_vcan0(lockstep_timeout_s=0.2)
    seen = {}

    def unplug(k, robot, gateway, stop) -> None:
        if k == 100:
            subprocess.run(["ip", "link", "set", "vcan0", "down"], check=True)
        if k == 130:
            subprocess.run(["ip", "link", "set", "vcan0", "up"], check=True)
        if k == 160:
            seen["state_after_outage"] = gateway.state
            gateway.request("arm")

    try:
        run = run_in_process(rc, gc, 260, tmp_path / "down.mcap", robot_hook=unplug)
    finally:
        subprocess.run(["ip", "link", "set", "vcan0", "up"], check=False)
    err = capsys.readouterr().err
    print(err)
    assert seen["state_after_outage"] is State.FAULT
    assert run.gateway.state is State.ACTIVE  # re-armed once the bus was back
    assert run.robot.stats.tx_errors > 0 and run.robot.stats.watchdog_trips >= 1
    assert len([line for line in err.splitlines() if "vcan0" in line]) <= 2  # the outage, not a line per cycle
    events = _read(tmp_path / "down.mcap")["/events"]
    # one fault event per distinct cause of the one outage: the bus error, the robot's silence, its SYNC
    # counter's jump, the motor positions lost until the next absolute frames (drivers.motor_wire)
    assert 1 <= [e["kind"] for e in events].count("fault") <= 4
    assert not any("second master" in e["payload"]["reason"] for e in events if e["kind"] == "fault")
    assert run.gateway.stats.cycles > 200


def test_scenario_over_vcan_as_two_processes_matches_the_in_process_run(tmp_path) -> None:
    """One scenario end to end over SocketCAN vcan0, lock-step, robot and gateway as two processes;
    its MCAP is checked and its estimates equal those of the in-process run with the same seed."""
    import json
    from dataclasses import replace

    from mcap.reader import make_reader

    from elastic_hil.runs import run_scenario
    from elastic_hil.scenario import load_scenario

    import os
    from pathlib import Path

    out = Path(os.environ.get("ELASTIC_HIL_GUEST_RUN", tmp_path))  # kept on the host when run in the guest
    tmp_path = out
    sc = replace(load_scenario("observer_short"), run_s=0.12)
    # the emulated guest is ~70x slower: lock-step waits long enough that no cycle ever times out
    sc.robot_mapping.setdefault("node", {})["lockstep_timeout_s"] = 20.0
    # no figures: in the emulated guest matplotlib's import and drawing took most of this test's time
    run_scenario(sc, tmp_path / "vcan", "socketcan", "vcan0", can_log=tmp_path / "vcan" / "bus.log", figures=False)
    run_scenario(sc, tmp_path / "inproc", figures=False)

    def estimates(path):
        out = {}
        with open(path, "rb") as f:
            reader = make_reader(f)
            assert reader.get_summary() is not None
            for _s, _c, m in reader.iter_messages(topics=["/estimate"]):
                o = json.loads(m.data)
                out[o["cycle"]] = json.dumps(o, sort_keys=True)
        return out

    over_vcan = estimates(tmp_path / "vcan" / "run.mcap")
    in_process = estimates(tmp_path / "inproc" / "run.mcap")
    assert len(over_vcan) == len(in_process) == 120
    assert over_vcan == in_process

    # the candump log the gateway wrote through SocketCAN (python-can's writer) replays to the same
    # estimates: within 1e-9 rad, rad/s (it records no configuration: the scenario's is given)
    from gateway.replay import replay

    replayed = {r["cycle"]: r for r in replay(tmp_path / "vcan" / "bus.log", sc.gateway_config()).replayed}
    recorded = {k: json.loads(v) for k, v in in_process.items()}
    assert set(recorded) <= set(replayed)
    worst = max(abs(a - b) for k, r in recorded.items() for key in ("theta", "q", "dtheta", "dq")
                for a, b in zip(r[key], replayed[k][key]))
    assert worst <= 1e-9, worst
