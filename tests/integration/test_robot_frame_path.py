"""The robot's frame path on real python-can buses: with the generated codec (drivers/fast_frames.py) the
robot sends the reference codec's bytes, frame for frame, through runs with frame faults, decodes
commands and heartbeats (bad ones too) to the same state, and reuses a Message only where the bus's
send keeps nothing of it."""

from __future__ import annotations

import itertools
import time
from pathlib import Path

import can
import numpy as np
import pytest

from drivers.bus import send_keeps_nothing
from drivers.can_log import TappedBus
from drivers.schedule import CLASSICAL, FD
from drivers.frames import FdTorqueCommand, GatewayState, Heartbeat, RobotMode
from drivers.codec import FrameDatabase
from robot_model.description import load_robot_description
from plumbing.stage_table import StageTable, parse_summary
from virtual_robot.faults import FaultInjector, fault_from_mapping
from virtual_robot.node import ROBOT_STAGES, NodeConfig, RobotNode
from tests.keeping_bus import KeepingBus
from tests.integration.test_robot_node import _gravity, run_node

KR15 = Path(__file__).resolve().parents[2] / "configs" / "robots" / "kr15_2.yaml"
DB = FrameDatabase()
_ch = itertools.count()


def _faults(names: tuple[str, ...]) -> list:
    """Every frame fault on the layout's frames, overlapping, with an end, plus sensor faults."""
    sync, sensors = names[0], names[1]
    m = [
        {"kind": "corrupt_crc", "frame": sensors, "start": 3, "end": 9},
        {"kind": "corrupt_crc", "frame": "ROBOT_STATUS", "start": 10, "end": 31},
        {"kind": "bad_counter", "frame": sync, "start": 5, "end": 8, "offset": 3},
        {"kind": "bad_counter", "frame": sensors, "start": 12, "end": 15},
        {"kind": "delay_frame", "frame": sensors, "start": 16, "end": 20, "cycles": 2},
        {"kind": "delay_frame", "frame": sync, "start": 40, "end": 41, "cycles": 1},
        {"kind": "drop_frame", "frame": names[-1], "start": 22, "end": 30, "every": 3},
        {"kind": "bus_silence", "start": 33, "end": 35},
        {"kind": "stuck_sensor", "sensor": "encoder", "start": 24, "end": 28},
        {"kind": "bias_sensor", "sensor": "torque", "value": 0.5, "start": 26, "end": 44},
        {"kind": "encoder_glitch", "joint": 2, "counts": 7, "start": 30, "end": 32},
        {"kind": "accel_saturation", "range_mps2": 2.0, "start": 45, "end": 47},
    ]
    return [fault_from_mapping(f) for f in m]


def _wire(msgs: list[can.Message]) -> list[tuple[int, bytes, int, bool]]:
    return [(m.arbitration_id, bytes(m.data), m.dlc, m.is_fd) for m in msgs]


@pytest.mark.parametrize("layout,joints", [(CLASSICAL, 3), (FD, 6)])
def test_sent_frames_are_the_reference_s_bytes_through_frame_faults(layout, joints) -> None:
    desc = load_robot_description(KR15, joints)
    sent = {}
    for reference in (False, True):
        bus = KeepingBus()
        node = RobotNode(desc, bus, DB, layout, NodeConfig(lockstep=True, noise=True, seed=5),
                         FaultInjector(_faults(layout.robot_cycle_frames)), reference_codec=reference)
        for k in range(60):  # the send half of step(): sample, the cycle's frames, the plant
            node.cycle = k
            _, r = node.sample(k)
            node._send_cycle_frames(k, r)
            node.plant.step_cycle(np.full(joints, 3.0 * np.sin(0.1 * k)))
        sent[reference] = _wire(bus.sent)
        assert not node._tx.reused  # a bus that keeps what it is sent: a fresh Message each time
    assert sent[False] == sent[True]
    assert len(sent[False]) > 100
    # the faults did reach the wire: a CRC the reference refuses, a counter off by its offset
    bad = sum(1 for cid, data, _, _ in sent[False] if not _decodes(cid, data))
    assert bad >= 6


def _decodes(cid: int, data: bytes) -> bool:
    try:
        DB.decode(cid, data)
        return True
    except Exception:
        return False


def test_a_lockstep_run_with_faults_and_bad_commands_is_the_same_with_either_codec() -> None:
    desc = load_robot_description(KR15)
    runs = {}
    for reference in (False, True):
        from tests.integration import test_robot_node as t

        orig = t.RobotNode
        t.RobotNode = lambda *a, **kw: orig(*a, reference_codec=reference, **kw)  # type: ignore[misc]
        try:
            node, resp, applied = run_node(desc, DB, 50, responder_kw={"corrupt_cycles": {7, 8, 30}},
                                           faults=_faults(CLASSICAL.robot_cycle_frames), noise=True)
        finally:
            t.RobotNode = orig  # type: ignore[misc]
        assert node.reference_codec is reference
        runs[reference] = (_wire(resp.received), node.stats, applied)
    (w0, s0, a0), (w1, s1, a1) = runs[False], runs[True]
    assert s0 == s1 and s0.commands_bad_crc == 3 and s0.commands_fresh == 44  # 3 bad CRC, 2 silent, 1 SYNC late
    assert w0 == w1
    assert np.array_equal(a0, a1)


def _fd_node(reference: bool) -> RobotNode:
    return RobotNode(load_robot_description(KR15, 6), KeepingBus(), DB, FD, NodeConfig(lockstep=True),
                     reference_codec=reference)


def test_fd_commands_and_heartbeats_decode_to_the_same_state_with_either_codec() -> None:
    rng = np.random.default_rng(11)
    frames = [Heartbeat(0, GatewayState.ACTIVE, True, False)]
    for k in range(30):
        frames.append(FdTorqueCommand(k % 16, tuple(float(x) for x in rng.uniform(-200, 200, 6)), bool(k % 5)))
    frames += [Heartbeat(3, GatewayState.ACTIVE, False, True), FdTorqueCommand(2, (1.0,) * 6, True),
               Heartbeat(4, GatewayState.ACTIVE, True, False)]
    wire = [DB.encode(f) for f in frames]
    wire.insert(5, (wire[4][0], bytes([wire[4][1][0] ^ 0xFF]) + wire[4][1][1:]))  # a bad CRC
    wire.insert(9, (wire[8][0], wire[8][1][:-1]))  # a short one
    wire.insert(12, (0x7EF, b"\x00"))  # an ID no codec has
    out = {}
    for reference in (False, True):
        node = _fd_node(reference)
        trace = []
        for i, (cid, data) in enumerate(wire):
            k = DB.decode(cid, data).alive if _decodes(cid, data) else 0
            k = k + 1 if i % 4 == 0 else k  # every 4th a cycle the frame's counter does not name: stale
            fresh = node._handle(can.Message(arbitration_id=cid, data=data, is_fd=True), k)
            trace.append((fresh, node._tau_cmd.tolist(), node._enable, node.estop, node.watchdog, node.fault_bits))
        out[reference] = (trace, node.stats)
    assert out[False] == out[True]
    stats = out[False][1]
    assert (stats.commands_bad_crc, stats.commands_bad_length, stats.frames_unknown) == (1, 1, 1)
    assert stats.commands_fresh > 0 and stats.commands_stale > 0


def test_one_reused_message_per_id_on_a_bus_whose_send_keeps_nothing() -> None:
    ch = f"robot-frame-path-{next(_ch)}"
    tx = can.Bus(interface="virtual", channel=ch)
    rx = can.Bus(interface="virtual", channel=ch)
    try:
        assert send_keeps_nothing(tx) and not send_keeps_nothing(TappedBus(tx, None))  # type: ignore[arg-type]
        desc = load_robot_description(KR15, 6)
        node = RobotNode(desc, tx, DB, FD, NodeConfig(lockstep=True, noise=True))
        ref = RobotNode(desc, KeepingBus(), DB, FD, NodeConfig(lockstep=True, noise=True), reference_codec=True)
        for k in range(25):
            for n in (node, ref):
                n.cycle = k
                _, r = n.sample(k)
                n._send_cycle_frames(k, r)
                n.plant.step_cycle(np.zeros(6))
        got = []
        while (m := rx.recv(0.5)) is not None:
            got.append(m)
        assert _wire(got) == _wire(ref.bus.sent)  # type: ignore[attr-defined]
        assert sorted(node._tx.reused) == sorted({m.arbitration_id for m in got})  # one Message per ID
    finally:
        tx.shutdown()
        rx.shutdown()


def test_the_stage_table_times_a_real_time_cycle_and_names_every_stage() -> None:
    """Real time on a virtual bus with no gateway: every cycle waits out its command window (60 % of
    the cycle) and sleeps the rest, so the wait stage is near 600 us and the lateness is >= 0."""
    desc = load_robot_description(KR15)
    st = StageTable(ROBOT_STAGES)
    bus = can.Bus(interface="virtual", channel=f"robot-stages-{next(_ch)}")
    try:
        node = RobotNode(desc, bus, DB, CLASSICAL, NodeConfig(cycle_hz=200.0), stage_times=st)
        node.run(40)
    finally:
        bus.shutdown()
    assert st.cycles == 40
    lines = node.stage_summary()
    fig = parse_summary(lines[0])
    assert set(ROBOT_STAGES) | {"own work"} == set(fig)
    assert fig["command wait"][0] > 0.5 * 0.6 * 5000  # the 3 ms window at 200 Hz (generous: a loaded host)
    assert 0 < fig["plant step"][0] < fig["own work"][0]
    assert "wake-up lateness" in lines[1] and node.mode is RobotMode.READY


def test_the_command_window_is_range_checked_by_name_and_sets_how_long_a_cycle_waits() -> None:
    """node.command_window_us: checked against the period at load; a robot with no gateway waits out its
    window every cycle, so the wait stage follows the setting (1 ms vs the default 60 % = 3 ms at 200 Hz)."""
    from plumbing.validation import ConfigError
    from virtual_robot.config import node_config_from_mapping

    assert node_config_from_mapping({"command_window_us": 850}, 1000.0, "node").command_window_us == 850.0
    assert node_config_from_mapping({}, 1000.0, "node").command_window_us is None
    for bad in (0, 49, 901, float("nan"), "late"):
        with pytest.raises(ConfigError, match=r"node\.command_window_us"):
            node_config_from_mapping({"command_window_us": bad}, 1000.0, "node")
    desc = load_robot_description(KR15)
    with pytest.raises(ValueError, match="command_window_us"):
        RobotNode(desc, can.Bus(interface="virtual", channel="unused-window"), DB, CLASSICAL,
                  NodeConfig(cycle_hz=1000.0, command_window_us=1000.0))
    waits = {}
    for window_us in (None, 1000.0):
        st = StageTable(ROBOT_STAGES)
        bus = can.Bus(interface="virtual", channel=f"robot-window-{next(_ch)}")
        try:
            node = RobotNode(desc, bus, DB, CLASSICAL, NodeConfig(cycle_hz=200.0, command_window_us=window_us),
                             stage_times=st)
            node.run(30)
        finally:
            bus.shutdown()
        waits[window_us] = parse_summary(node.stage_summary()[0])["command wait"][0]
        assert node.stats.commands_missed == 30
    # the wait runs from the frames' send to the window's end (window less the cycle's own work before it);
    # a loaded host may stretch it (a late wake-up of recv), so only the order and a generous floor
    assert 0.5 * 1000.0 <= waits[1000.0] < 0.5 * waits[None] and waits[None] >= 0.5 * 3000.0


def test_spin_us_is_range_checked_by_name_and_a_spinning_robot_keeps_its_cycles() -> None:
    from plumbing.validation import ConfigError
    from virtual_robot.config import node_config_from_mapping

    assert node_config_from_mapping({"spin_us": 80}, 1000.0, "node").spin_us == 80.0
    for bad in (-1, 501, float("nan"), "fast"):
        with pytest.raises(ConfigError, match=r"node\.spin_us"):
            node_config_from_mapping({"spin_us": bad}, 1000.0, "node")
    desc = load_robot_description(KR15)
    st = StageTable(ROBOT_STAGES)
    bus = can.Bus(interface="virtual", channel=f"robot-spin-{next(_ch)}")
    try:
        node = RobotNode(desc, bus, DB, CLASSICAL, NodeConfig(cycle_hz=200.0, spin_us=200.0), stage_times=st)
        t0 = time.monotonic()
        node.run(30)
        wall = time.monotonic() - t0
    finally:
        bus.shutdown()
    # a spin ends at the deadline, never before it: 30 cycles of 5 ms take at least 29 periods
    assert node.stats.cycles == 30 and wall >= 29 * 0.005
    assert "spin 200 us" in node.stage_summary()[1]
