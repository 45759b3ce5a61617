"""The virtual robot's bus node on a real python-can bus (in-process virtual; socketcan in the guest)."""

from __future__ import annotations

import itertools
from pathlib import Path

import can
import numpy as np
import pinocchio as pin
import pytest

from drivers.bus import BusSettings, open_bus
from drivers.schedule import CLASSICAL
from drivers.codec import FrameDatabase
from drivers.frames import RobotFault, RobotMode, RobotStatus, WatchdogState
from robot_model.description import load_robot_description
from tests.responder import Responder
from virtual_robot.faults import Fault, FaultInjector, fault_from_mapping
from virtual_robot.node import NodeConfig, RobotNode

KR15 = Path(__file__).resolve().parents[2] / "configs" / "robots" / "kr15_2.yaml"
_channels = itertools.count()


@pytest.fixture(scope="module")
def kr15():
    return load_robot_description(KR15)


def _buses(interface: str = "virtual", channel: str | None = None):
    s = BusSettings(interface=interface, channel=channel or f"node-test-{next(_channels)}")
    return open_bus(s), open_bus(s)


def _gravity(desc):
    data = desc.model.createData()
    g = pin.computeGeneralizedGravity(desc.model, data, desc.q_initial_rad)
    return lambda k: tuple(float(x) for x in g)


def run_node(desc, db, cycles, responder_kw=None, faults=None, watchdog=20, interface="virtual", channel=None,
             noise=False, lockstep_timeout_s=0.5):
    # lock-step: a cycle waits at most lockstep_timeout_s for its command, so a cycle without one costs
    # that much; a short timeout would count an answer the (shared, noisy) host delayed as missing
    robot_bus, gw_bus = _buses(interface, channel)
    node = RobotNode(desc, robot_bus, db, CLASSICAL,
                     NodeConfig(lockstep=True, lockstep_timeout_s=lockstep_timeout_s, watchdog_cycles=watchdog,
                                noise=noise),
                     FaultInjector(faults or []))
    resp = Responder(gw_bus, db, _gravity(desc), **(responder_kw or {}))
    resp.start()
    applied = []
    try:
        for _ in range(cycles):
            node.step()
            applied.append(node.plant.tau_m_applied.copy())
    finally:
        resp.stop_flag.set()
        resp.join(2)
        robot_bus.shutdown()
        gw_bus.shutdown()
    return node, resp, np.asarray(applied)


def _decoded(db, msgs, name):
    cid = db.codec(name).frame_id
    return [db.decode(m.arbitration_id, bytes(m.data)) for m in msgs if m.arbitration_id == cid]


def test_every_cycle_carries_the_contract_frames_and_commands_apply(kr15) -> None:
    db = FrameDatabase()
    node, resp, applied = run_node(kr15, db, 60)
    syncs = _decoded(db, resp.received, "ROBOT_SYNC")
    assert [s.cycle for s in syncs] == list(range(60))
    for name in ("ROBOT_MOTOR_POS", "ROBOT_JOINT_TORQUE", "ROBOT_ACCEL"):
        frames = _decoded(db, resp.received, name)
        assert [f.alive for f in frames] == [k % 16 for k in range(60)]
    assert len(_decoded(db, resp.received, "ROBOT_STATUS")) == 6  # every 10th cycle
    # first cycle has no arm yet (heartbeat arrives with the first command); then torque flows
    assert node.stats.commands_fresh == 60
    assert np.allclose(applied[5:], applied[5], atol=1e-9) and np.linalg.norm(applied[5]) > 100
    # the arm holds its pose under gravity compensation (to within its elastic sag)
    assert np.max(np.abs(node.plant.state.q - kr15.q_initial_rad)) < 1e-3


def test_watchdog_zeroes_torque_within_n_cycles_and_needs_a_rearm(kr15) -> None:
    db = FrameDatabase()
    n = 10
    node, resp, applied = run_node(kr15, db, 80, {"answer_until": 40}, watchdog=n, lockstep_timeout_s=0.05)
    assert np.linalg.norm(applied[39]) > 100
    zero_from = next(k for k in range(40, 80) if np.all(applied[k] == 0))
    assert zero_from <= 40 + n  # torque zero within N cycles of the last command
    assert np.all(applied[zero_from:] == 0)
    assert node.watchdog is WatchdogState.TRIPPED
    statuses = [s for s in _decoded(db, resp.received, "ROBOT_STATUS")]
    last = statuses[-1]
    assert last.mode is RobotMode.WATCHDOG_TRIPPED and RobotFault.CMD_TIMEOUT in last.faults
    assert last.watchdog is WatchdogState.TRIPPED
    assert node.stats.watchdog_trips == 1
    # the misses of a running loop, none of them start-up
    assert node.stats.commands_missed == 40 and node.stats.commands_missed_before_first == 0


def test_cycles_before_the_first_command_are_counted_apart(kr15, monkeypatch) -> None:
    """A gateway that answers only from cycle 6 (its start-up): those 6 misses are the start-up's, so a
    real-time figure can count from the first command (bench_realtime's 6-joint run)."""
    import virtual_robot.node as node_module

    monkeypatch.setattr(node_module, "FIRST_COMMAND_TIMEOUT_S", 0.05)  # cycle 0 would wait 300 s for it
    db = FrameDatabase()
    node, _, _ = run_node(kr15, db, 20, {"answer_from": 6}, lockstep_timeout_s=0.05)
    st = node.stats
    assert (st.commands_fresh, st.commands_missed, st.commands_missed_before_first) == (14, 6, 6)
    assert st.overruns == st.overruns_before_first_command == 0  # lock-step has no deadline


def test_bad_crc_commands_are_rejected_and_counted(kr15) -> None:
    db = FrameDatabase()
    node, _, applied = run_node(kr15, db, 30, {"corrupt_cycles": {10, 11, 12}})
    assert node.stats.commands_bad_crc == 3
    assert node.stats.commands_fresh == 27
    # the last valid torque is reused while corrupted commands are dropped (libfranka's contract)
    assert np.allclose(applied[10:13], applied[9])


def test_dropped_accelerometer_frame_is_missing_in_its_cycle(kr15) -> None:
    db = FrameDatabase()
    faults = [fault_from_mapping({"kind": "drop_frame", "frame": "ROBOT_ACCEL", "start": 7, "end": 8})]
    _, resp, _ = run_node(kr15, db, 15, faults=faults)
    alive = [f.alive for f in _decoded(db, resp.received, "ROBOT_ACCEL")]
    assert 7 not in alive and len(alive) == 14


def test_bus_silence_and_stuck_sensor(kr15) -> None:
    db = FrameDatabase()
    faults = [Fault("bus_silence", 5, 8), Fault("stuck_sensor", 10, 20, {"sensor": "accel"})]
    _, resp, _ = run_node(kr15, db, 25, faults=faults, watchdog=50, noise=True)
    sent_cycles = [k for k in range(25) if not 5 <= k < 8]
    assert [s.cycle for s in _decoded(db, resp.received, "ROBOT_SYNC")] == sent_cycles
    by_cycle = dict(zip(sent_cycles, _decoded(db, resp.received, "ROBOT_ACCEL")))
    assert all(by_cycle[k].acc_mps2 == by_cycle[10].acc_mps2 for k in range(10, 20))
    assert by_cycle[21].acc_mps2 != by_cycle[10].acc_mps2


def test_corrupt_crc_and_bad_counter_faults_on_the_wire(kr15) -> None:
    from drivers.errors import CrcError
    db = FrameDatabase()
    faults = [fault_from_mapping({"kind": "corrupt_crc", "frame": "ROBOT_ACCEL", "start": 4, "end": 5}),
              fault_from_mapping({"kind": "bad_counter", "frame": "ROBOT_MOTOR_POS", "offset": 3, "start": 6, "end": 8})]
    _, resp, _ = run_node(kr15, db, 10, faults=faults)
    accel = [m for m in resp.received if m.arbitration_id == db.codec("ROBOT_ACCEL").frame_id]
    with pytest.raises(CrcError):
        db.decode(accel[4].arbitration_id, bytes(accel[4].data))
    assert [db.decode(m.arbitration_id, bytes(m.data)).alive for i, m in enumerate(accel) if i != 4] == \
        [k for k in range(10) if k != 4]
    assert [f.alive for f in _decoded(db, resp.received, "ROBOT_MOTOR_POS")] == [0, 1, 2, 3, 4, 5, 9, 10, 8, 9]


def test_a_fault_on_a_frame_the_robot_does_not_send_is_named() -> None:
    from plumbing.validation import ConfigError
    with pytest.raises(ConfigError, match="frame the robot sends.*got 'ROBOT_ACEL'"):
        fault_from_mapping({"kind": "drop_frame", "frame": "ROBOT_ACEL"})
    with pytest.raises(ConfigError, match="offset"):
        fault_from_mapping({"kind": "bad_counter", "frame": "ROBOT_ACCEL", "offset": 16})


def test_unknown_fault_kind_is_named() -> None:
    from plumbing.validation import ConfigError
    with pytest.raises(ConfigError, match="unknown fault 'explode'"):
        fault_from_mapping({"kind": "explode"})


def test_a_fault_missing_what_its_cycle_reads_is_refused_by_name(kr15) -> None:
    """accel_saturation without its range, a glitch without joint or counts, a bias without its value, a
    joint the robot does not simulate, a per-joint bias of the wrong length: refused when loaded (or
    injected), not found missing in the middle of a run (the robot's cycle read them unchecked)."""
    from plumbing.validation import ConfigError
    cases = [({"kind": "accel_saturation"}, "accel_saturation needs range_mps2"),
             ({"kind": "encoder_glitch", "joint": 2}, "encoder_glitch needs counts"),
             ({"kind": "encoder_glitch", "counts": 5}, "encoder_glitch needs joint"),
             ({"kind": "bias_sensor", "sensor": "torque"}, "bias_sensor needs value"),
             ({"kind": "encoder_glitch", "joint": 4, "counts": 5}, "joint: 4, but the robot simulates 3 joints"),
             ({"kind": "bias_sensor", "sensor": "torque", "value": [1.0, 2.0]}, "expected a list of 3 numbers"),
             ({"kind": "bias_sensor", "sensor": "accel", "value": [1.0, 2.0, 3.0, 4.0]}, "expected a list of 3")]
    for m, message in cases:
        with pytest.raises(ConfigError, match=message):
            fault_from_mapping(m, "fault", kr15.n)


def test_a_zenoh_fault_request_is_checked_before_it_reaches_the_cycle(kr15, capsys) -> None:
    """The run-time path (virtual_robot.cli._inject, what a put on elastic-hil/<robot>/faults calls): a
    request the cycle could not carry out is one stderr line and is not injected; the robot runs on."""
    from virtual_robot.cli import _inject

    class Sample:  # the one attribute of a zenoh.Sample that _inject reads
        def __init__(self, text: str) -> None:
            self.payload = type("Payload", (), {"to_bytes": lambda _self: text.encode()})()

    db = FrameDatabase()
    robot_bus, gw_bus = _buses()
    node = RobotNode(kr15, robot_bus, db, CLASSICAL, NodeConfig(lockstep=True, lockstep_timeout_s=0.05),
                     FaultInjector([]))
    resp = Responder(gw_bus, db, _gravity(kr15))
    resp.start()
    try:
        for text in ('{"kind": "accel_saturation", "start": 0, "end": 5}', '[1, 2]',
                     '{"kind": "encoder_glitch", "joint": 9, "counts": 3}'):
            _inject(Sample(text), node.faults, node)
        assert node.faults.faults == []
        err = capsys.readouterr().err
        assert err.count("robot: ignored fault request") == 3 and "needs range_mps2" in err and "JSON object" in err
        # the subscriber's own callback reaches the node through the run's targets; once they are emptied (the
        # run over: Zenoh may still hold the callback) a request reaches nothing, and holds nothing alive
        from virtual_robot.cli import _inject_into

        targets = {"node": node, "injector": node.faults}
        _inject_into(Sample('{"kind": "accel_saturation", "range_mps2": 5.0, "start": 0, "end": 3}'), targets)
        assert len(node.faults.faults) == 1
        targets.clear()
        _inject_into(Sample('{"kind": "accel_saturation", "range_mps2": 4.0, "start": 0, "end": 3}'), targets)
        assert len(node.faults.faults) == 1
        for _ in range(6):
            node.step()  # the injected one applies, and nothing missing is read
        assert node.stats.cycles == 6
    finally:
        resp.stop_flag.set()
        resp.join(2)
        robot_bus.shutdown()
        gw_bus.shutdown()
