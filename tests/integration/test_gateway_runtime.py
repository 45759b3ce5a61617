"""The gateway over a real python-can bus, robot and gateway in lock-step: facts of the runtime."""

from __future__ import annotations

import contextlib
import itertools
import json
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from elastic_hil.app import run_in_process
from gateway.runtime.assembler import SampleFlag
from gateway.config import load_gateway_config
from gateway.replay import replay
from gateway.runtime.gateway import State
from virtual_robot.config import load_robot_config
from virtual_robot.faults import Fault

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
_ch = itertools.count()


def _configs(lockstep_timeout_s: float = 1.0, **gw_safety):
    # lock-step: the gateway waits lockstep_timeout_s / 2 for a cycle's frames, so only a frame that is
    # really missing times out, never one from a sender the (shared, noisy) host stalled for a moment
    rc = load_robot_config(CONFIGS / "robot.yaml")
    rc = replace(rc, node=replace(rc.node, lockstep_timeout_s=lockstep_timeout_s))
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    if gw_safety:
        gc = replace(gc, safety=replace(gc.safety, **gw_safety))
    return rc, gc


def _read(path: Path) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None  # finalized: summary section written
        for schema, channel, message in reader.iter_messages():
            assert schema is not None and schema.encoding == "jsonschema" and json.loads(schema.data)["properties"]
            out.setdefault(channel.topic, []).append(json.loads(message.data))
    return out


@pytest.fixture(scope="module")
def closed_loop(tmp_path_factory):
    path = tmp_path_factory.mktemp("run") / "run.mcap"
    rc, gc = _configs()
    run = run_in_process(rc, gc, 2000, path, channel=f"rt-{next(_ch)}")
    return run, path, _read(path), gc


def test_closed_loop_has_an_estimate_and_a_command_every_cycle(closed_loop) -> None:
    run, _, topics, _ = closed_loop
    cycles = [m["cycle"] for m in topics["/estimate"]]
    assert cycles == list(range(2000))
    assert [m["cycle"] for m in topics["/command"]] == cycles
    assert run.robot.stats.commands_fresh >= 1998  # the first cycle waits for the controller design
    q1 = run.robot.plant.state.q[0]
    assert np.rad2deg(q1 - 0.0) == pytest.approx(30.0, abs=0.2)  # the 30 deg move happened


def test_mcap_holds_exactly_the_frames_sent(closed_loop) -> None:
    run, _, topics, _ = closed_loop
    assert len(topics["/can/rx"]) == run.robot.stats.frames_sent
    assert len(topics["/can/tx"]) == run.gateway.stats.commands_sent + sum(
        1 for m in topics["/can/tx"] if m["id"] == 0x0B1)
    assert set(topics) >= {"/can/rx", "/can/tx", "/measurement", "/estimate", "/command", "/diagnostics", "/truth"}
    assert [m["cycle"] for m in topics["/truth"]] == list(range(2000))


def test_replay_reproduces_the_estimates_bit_for_bit(closed_loop) -> None:
    _, path, _, gc = closed_loop
    res = replay(path, gc)
    assert len(res.recorded) == 2000 and res.identical() == 2000


def test_dropped_accelerometer_frame_is_flagged_in_its_own_cycle(tmp_path) -> None:
    rc, gc = _configs()
    rc = replace(rc, faults=(Fault("drop_frame", 300, 301, {"frame": "ROBOT_ACCEL"}),))
    run = run_in_process(rc, gc, 400, tmp_path / "r.mcap", channel=f"rt-{next(_ch)}")
    meas = {m["cycle"]: m for m in _read(tmp_path / "r.mcap")["/measurement"]}
    assert meas[300]["flags"] & SampleFlag.MISSING_ACCEL
    assert all(meas[k]["flags"] == 0 for k in range(250, 400) if k != 300)
    assert run.gateway.state is State.ACTIVE  # one missing frame is not a fault


def test_silent_sensors_fault_the_gateway_within_n_plus_1_cycles(tmp_path) -> None:
    n = 5
    rc, gc = _configs(lockstep_timeout_s=0.1, stale_cycles=n)  # 40 silent cycles, each waited for
    silent_from = 300
    rc = replace(rc, faults=tuple(Fault("drop_frame", silent_from, None, {"frame": f})
                                  for f in ("ROBOT_MOTOR_POS", "ROBOT_JOINT_TORQUE", "ROBOT_ACCEL")))
    run = run_in_process(rc, gc, 340, tmp_path / "s.mcap", channel=f"rt-{next(_ch)}")
    cmds = {m["cycle"]: m for m in _read(tmp_path / "s.mcap")["/command"]}
    first_fault = min(k for k, m in cmds.items() if m["mode"] == "FAULT")
    assert silent_from < first_fault <= silent_from + n + 1
    assert all(m["tau_m"] == [0.0, 0.0, 0.0] for k, m in cmds.items() if k >= first_fault)
    assert run.gateway.state is State.FAULT and "stale" in run.gateway.fault_reason
    assert np.all(run.robot.plant.tau_m_applied == 0.0)  # the safe command reached the robot


def test_bad_crc_and_bad_counter_frames_are_rejected_and_counted(tmp_path) -> None:
    import can
    from drivers.bus import BusSettings, open_bus
    from drivers.errors import CrcError
    from drivers.frames import Accel
    from drivers.codec import FrameDatabase

    rc, gc = _configs()
    # cycle 210's accelerometer frame reaches the bus in cycle 211, after its SYNC: a valid CRC but
    # the alive counter of the cycle before (stale data inside an open cycle)
    rc = replace(rc, faults=(Fault("delay_frame", 210, 211, {"frame": "ROBOT_ACCEL", "cycles": 1}),
                             # the robot's own disturbances: a bit error, and a counter 5 cycles off with a valid CRC
                             Fault("corrupt_crc", 220, 221, {"frame": "ROBOT_MOTOR_POS"}),
                             Fault("bad_counter", 230, 231, {"frame": "ROBOT_JOINT_TORQUE", "offset": 5})))
    ch = f"rt-{next(_ch)}"
    intruder = open_bus(BusSettings(interface="virtual", channel=ch))
    db = FrameDatabase()

    def inject(k, robot, gateway, stop) -> None:
        if k == 200:
            cid, data = db.encode(Accel(5, (0.0, 0.0, 9.8)))
            intruder.send(can.Message(arbitration_id=cid, data=bytes([data[0] ^ 0x5A]) + data[1:], is_extended_id=False))

    try:
        run = run_in_process(rc, gc, 260, tmp_path / "c.mcap", channel=ch, robot_hook=inject)
    finally:
        intruder.shutdown()
    errors = run.gateway.assembler.errors
    assert errors.bad_crc == 2  # the intruder's and the robot's
    topics = _read(tmp_path / "c.mcap")
    meas = {m["cycle"]: m for m in topics["/measurement"]}
    accel = []
    for m in topics["/can/rx"]:
        if m["id"] == db.frame_id(Accel):
            with contextlib.suppress(CrcError):  # the intruder's frame
                accel.append(db.decode(m["id"], bytes.fromhex(m["data"])))
    stale, own = accel[210], accel[211]  # in bus order: cycle 210's frame came after SYNC 211, before 211's own
    assert (stale.alive, own.alive) == (210 % 16, 211 % 16) and stale.acc_mps2 != own.acc_mps2
    assert meas[210]["flags"] & SampleFlag.MISSING_ACCEL
    # cycle 211 flags the stale frame and uses its own reading, not the stale one
    assert meas[211]["flags"] == SampleFlag.LATE_FRAME
    assert meas[211]["acc"] == list(own.acc_mps2)
    assert meas[220]["flags"] & (SampleFlag.BAD_FRAME | SampleFlag.MISSING_POSITION) == \
        SampleFlag.BAD_FRAME | SampleFlag.MISSING_POSITION
    assert meas[230]["flags"] & (SampleFlag.LATE_FRAME | SampleFlag.MISSING_TORQUE) == \
        SampleFlag.LATE_FRAME | SampleFlag.MISSING_TORQUE
    assert all(meas[k]["flags"] == 0 for k in (219, 221, 229, 231))
    # each late frame beyond the stale one and the off counter is a frame whose cycle had closed
    # without it (a host that stalled the sender)
    assert 2 <= errors.late <= errors.missing
    assert run.gateway.state is State.ACTIVE


def test_a_bus_off_report_faults_the_gateway_and_a_re_arm_needs_the_controller_back(tmp_path, capsys) -> None:
    """The CAN controller's error frames (SocketCAN's format, on a real python-can bus): a change of
    its state is one event, bus-off is a FAULT with one line, after the restart a re-arm resumes."""
    import can
    from drivers.bus import BusSettings, open_bus

    rc, gc = _configs()
    ch = f"rt-{next(_ch)}"
    gc = replace(gc, bus=replace(gc.bus, receive_all=True))  # python-can's software filters drop error frames
    controller = open_bus(BusSettings(interface="virtual", channel=ch))
    reports = {100: (0x004, 0x20), 101: (0x004, 0x20), 110: (0x040, 0), 111: (0x040, 0), 130: (0x100, 0)}
    seen = {}

    def bus_trouble(k, robot, gateway, stop) -> None:
        if k in reports:
            cid, status = reports[k]
            controller.send(can.Message(arbitration_id=cid, is_error_frame=True, is_extended_id=False,
                                        data=bytes([0, status, 0, 0, 0, 0, 0, 0])))
        if k == 125:
            seen["during"] = (gateway.state, gateway.status()["can_controller"])
        if k == 140:
            gateway.request("arm")

    try:
        run = run_in_process(rc, gc, 200, tmp_path / "off.mcap", channel=ch, robot_hook=bus_trouble)
    finally:
        controller.shutdown()
    assert seen["during"] == (State.FAULT, "bus_off")
    assert run.gateway.state is State.ACTIVE and run.gateway.fault_reason == ""
    assert run.gateway.stats.error_frames == 5 and run.gateway.assembler.errors.unknown_id == 0
    assert run.robot.stats.frames_unknown == 0  # the robot ignores them too
    events = _read(tmp_path / "off.mcap")["/events"]
    assert [e["payload"]["state"] for e in events if e["kind"] == "can_controller"] == \
        ["error_passive", "bus_off", "error_active"]
    assert capsys.readouterr().err.count("bus-off") == 1


def test_robot_watchdog_trips_when_the_gateway_stops(tmp_path) -> None:
    from drivers.frames import WatchdogState

    rc, gc = _configs(lockstep_timeout_s=0.01)

    def stop_gateway(k, robot, gateway, stop) -> None:
        if k == 200:
            stop.set()

    run = run_in_process(rc, gc, 260, None, channel=f"rt-{next(_ch)}", robot_hook=stop_gateway)
    assert run.robot.watchdog is WatchdogState.TRIPPED
    assert run.robot.stats.watchdog_trips == 1
    assert np.all(run.robot.plant.tau_m_applied == 0.0)


def _run_for_three_seconds(out: Path) -> subprocess.Popen:
    """`elastic-hil run` in its own process, three seconds into its run (its MCAP open)."""
    proc = subprocess.Popen([sys.executable, "-m", "elastic_hil", "run", "--seconds", "60", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=CONFIGS.parent)
    deadline = time.time() + 60
    while time.time() < deadline and not (out / "run.mcap").exists():
        time.sleep(0.2)
    time.sleep(3.0)
    return proc


def test_sigterm_mid_run_leaves_a_finalized_mcap(tmp_path) -> None:
    out = tmp_path / "sig"
    proc = _run_for_three_seconds(out)
    proc.send_signal(signal.SIGTERM)
    proc.wait(60)
    assert proc.returncode == 0, proc.stderr.read().decode()[-2000:]
    topics = _read(out / "run.mcap")
    n = len(topics["/estimate"])
    assert 100 < n < 60_000
    assert json.loads((out / "metrics.json").read_text())["run"]["gateway"]["cycles"] >= n - 1


def test_estop_disarm_and_rearm_through_the_request_queue(tmp_path) -> None:
    from drivers.frames import RobotMode

    rc, gc = _configs()
    seen = {}

    def operator(k, robot, gateway, stop) -> None:
        if k == 300:
            gateway.request("estop")
        if k == 330:
            seen["after_estop"] = (gateway.state, robot.mode, robot.plant.tau_m_applied.copy())
            gateway.request("arm")  # refused: the E-stop latches
        if k == 340:
            seen["after_arm_alone"] = gateway.state
            gateway.request("reset")
            gateway.request("arm")
        if k == 360:
            seen["after_arm"] = (gateway.state, robot.mode)
            gateway.request("disarm")
        if k == 390:
            seen["after_disarm"] = gateway.state

    run = run_in_process(rc, gc, 400, tmp_path / "e.mcap", channel=f"rt-{next(_ch)}", robot_hook=operator)
    state, mode, tau = seen["after_estop"]
    assert state is State.FAULT and mode is RobotMode.ESTOP and np.all(tau == 0.0)
    assert seen["after_arm_alone"] is State.FAULT
    assert seen["after_arm"] == (State.ACTIVE, RobotMode.RUNNING)
    assert seen["after_disarm"] is State.INACTIVE
    # lock-step: the disarmed gateway still answers every cycle, with zero torque and enable off
    assert run.robot.stats.lockstep_timeouts == 0 and np.all(run.robot.plant.tau_m_applied == 0.0)
    cmds = {m["cycle"]: m for m in _read(tmp_path / "e.mcap")["/command"]}
    assert all(cmds[k]["mode"] == "INACTIVE" and cmds[k]["tau_m"] == [0.0, 0.0, 0.0] for k in range(365, 400))
    kinds = [e["kind"] for e in _read(tmp_path / "e.mcap")["/events"]]
    assert kinds[:2] == ["activated", "fault"] and "estop" in kinds and "disarm" in kinds
    assert "arm_refused" in kinds and "reset" in kinds


def test_external_controller_torques_are_forwarded_under_the_limits(tmp_path) -> None:
    rc, gc = _configs()
    gc = replace(gc, controller=replace(gc.controller, kind="external"))
    big = [5000.0, -300.0, 100.0]

    def external(k, robot, gateway, stop) -> None:
        if k >= 50 and k % 5 == 0:
            gateway.request("torque", {"tau_m": big})

    run = run_in_process(rc, gc, 150, tmp_path / "x.mcap", channel=f"rt-{next(_ch)}", robot_hook=external)
    cmds = {m["cycle"]: m for m in _read(tmp_path / "x.mcap")["/command"]}
    last = cmds[149]["tau_m"]
    assert last[0] == pytest.approx(gc.safety.torque_limit_nm[0])  # clipped to the torque limit
    assert last[1:] == pytest.approx(big[1:])
    steps = np.diff([cmds[k]["tau_m"][0] for k in range(40, 150)])
    assert np.max(np.abs(steps)) <= gc.safety.torque_rate_limit_nm_per_cycle + 1e-9  # and the rate limit
    assert run.gateway.state is State.ACTIVE


def test_malformed_external_torques_are_refused_and_the_last_good_one_stays(tmp_path) -> None:
    rc, gc = _configs()
    gc = replace(gc, controller=replace(gc.controller, kind="external"))
    good = [10.0, -20.0, 5.0]
    bad = [{"tau_m": [1.0, 2.0]}, {"tau_m": "fast"}, {"tau": good}, {"tau_m": [1.0, True, 2.0]}]

    def external(k, robot, gateway, stop) -> None:
        if 20 <= k < 120 and k % 5 == 0:
            gateway.request("torque", {"tau_m": good} if k < 60 else bad[(k // 5) % len(bad)])

    run = run_in_process(rc, gc, 120, tmp_path / "b.mcap", channel=f"rt-{next(_ch)}", robot_hook=external)
    topics = _read(tmp_path / "b.mcap")
    refused = [e for e in topics["/events"] if e["kind"] == "torque_refused"]
    assert len(refused) == 12 and all("3 numbers" in e["payload"]["reason"] for e in refused)
    cmds = {m["cycle"]: m for m in topics["/command"]}
    # the last good torque (cycle 55) is held through the refused ones, within the external timeout...
    assert cmds[70]["tau_m"] == pytest.approx(good) and cmds[70]["mode"] == "ACTIVE"
    # ...and a client that sends only refused requests for longer is a silent one: FAULT, zero torque
    assert run.gateway.state is State.FAULT and "external controller silent" in run.gateway.fault_reason
    assert cmds[119]["tau_m"] == [0.0, 0.0, 0.0]


def test_external_controller_that_goes_silent_faults_the_gateway(tmp_path) -> None:
    rc, gc = _configs()
    gc = replace(gc, controller=replace(gc.controller, kind="external"))

    def external(k, robot, gateway, stop) -> None:
        if 20 <= k < 60:
            gateway.request("torque", {"tau_m": [0.0, -900.0, -300.0]})

    run = run_in_process(rc, gc, 120, None, channel=f"rt-{next(_ch)}", robot_hook=external)
    assert run.gateway.state is State.FAULT and "external" in run.gateway.fault_reason


def test_replay_from_a_candump_log(tmp_path, closed_loop) -> None:
    """Frames from a candump log (python-can's own writer and reader) replay through the same code."""
    import can
    _, path, topics, gc = closed_loop
    log = tmp_path / "run.log"
    frames = topics["/can/rx"][:4400]  # about 1000 cycles: 4.4 frames a cycle (ROBOT_MOTOR_ABS in 3 of 10)
    cut = max(i for i, m in enumerate(frames) if m["id"] == 0x080)  # end at a cycle boundary
    with can.Logger(str(log)) as writer:
        t = 1000.0
        for m in frames[:cut]:
            t += 0.00025
            writer.on_message_received(can.Message(timestamp=t, arbitration_id=m["id"], data=bytes.fromhex(m["data"]),
                                                   is_extended_id=m["extended"], is_fd=m["fd"], channel="vcan0"))
    res = replay(log, replace(gc, safety=replace(gc.safety, sample_timeout_s=0.05)))
    recorded = {m["cycle"]: m for m in topics["/estimate"]}
    assert len(res.replayed) >= 950
    same = sum(1 for r in res.replayed if json.dumps(r, sort_keys=True) == json.dumps(recorded[r["cycle"]], sort_keys=True))
    assert same == len(res.replayed)


def test_gain_changes_over_the_request_path_are_checked_and_refusals_logged(tmp_path) -> None:
    rc, gc = _configs()
    gc = replace(gc, controller=replace(gc.controller, kind="motor_pd"))
    seen = {}

    def tuner(k, robot, gateway, stop) -> None:
        if k == 50:
            seen["kp"] = gateway.status()["gains"]["kp"]
            gateway.request("gains", {"kp": [-1.0, 1.0, 1.0]})  # unsafe: refused, nothing changes
            gateway.request("gains", {"k_p": [1.0, 1.0, 1.0]})  # no such gain: refused
        if k == 60:
            seen["after_refusal"] = gateway.status()["gains"]["kp"]
            gateway.request("gains", {"kp": [0.9 * v for v in seen["kp"]]})
        if k == 70:
            seen["after_change"] = gateway.status()["gains"]["kp"]

    run_in_process(rc, gc, 80, tmp_path / "g.mcap", channel=f"rt-{next(_ch)}", robot_hook=tuner)
    assert seen["after_refusal"] == seen["kp"]
    assert seen["after_change"] == pytest.approx([0.9 * v for v in seen["kp"]])
    events = _read(tmp_path / "g.mcap")["/events"]
    refused = [e["payload"]["reason"] for e in events if e["kind"] == "gains_refused"]
    assert len(refused) == 2 and "k_p > 0" in refused[0] and "'k_p'" in refused[1]
    assert [e["kind"] for e in events].count("gains") == 1


def test_a_setpoint_sent_before_the_first_cycle_is_applied_once_the_reference_exists(tmp_path) -> None:
    """A client may publish a setpoint while the gateway still waits for the robot: the move is
    planned in cycle 1 (from the reference cycle 0 set up), not refused, and it moves the arm."""
    from gateway.control.moves import PLAN_LEAD_S

    rc, gc = _configs()
    gc = replace(gc, move=replace(gc.move, amplitude_rad=0.0))

    def early_client(k, robot, gateway, stop) -> None:
        if k == 0:  # before the robot's first frame
            gateway.request("setpoint", {"joint": 2, "amplitude_deg": 5.0, "duration_s": 0.3})

    run = run_in_process(rc, gc, 700, tmp_path / "p.mcap", channel=f"rt-{next(_ch)}", robot_hook=early_client)
    events = _read(tmp_path / "p.mcap")["/events"]
    moves = [e for e in events if "setpoint" in e["kind"]]  # accepted once planned and checked
    assert [e["kind"] for e in moves] == ["setpoint"] and moves[0]["payload"]["start_cycle"] == 1 + round(PLAN_LEAD_S * 1000)
    assert 1 <= moves[0]["cycle"] <= moves[0]["payload"]["start_cycle"]
    q2 = run.robot.plant.state.q[1] - rc.description.q_initial_rad[1]
    assert np.rad2deg(q2) == pytest.approx(5.0, abs=0.2)  # started at 1 + PLAN_LEAD_S, done by 700
    assert 1 + round(PLAN_LEAD_S * 1000) + 300 < 700


def test_hard_kill_of_the_gateway_still_leaves_a_finalized_mcap(tmp_path) -> None:
    """SIGKILL gives the gateway no chance to close its log; the writer process sees the pipe
    close, writes what it was handed and finalizes: the file reads back with its summary."""
    out = tmp_path / "kill"
    proc = _run_for_three_seconds(out)
    proc.kill()
    proc.wait(60)
    end = time.time() + 30  # the writer finishes on its own after its parent is gone
    topics = None
    while time.time() < end:
        try:
            topics = _read(out / "run.mcap")
            break
        except Exception:
            time.sleep(0.5)
    assert topics is not None, "the MCAP was not finalized after a hard kill"
    assert len(topics["/estimate"]) > 100


def test_a_dead_mcap_writer_is_reported_and_never_hangs_the_gateway(tmp_path, capsys) -> None:
    """The writer process killed mid-run (a disk-full or OOM stand-in): logging goes on without
    blocking, close() returns, and one line on stderr says the log is incomplete."""
    from gateway.sinks.mcap_client import McapLog

    log = McapLog(tmp_path / "dead.mcap", poll_s=0.001)
    for i in range(100):
        log.log("/events", i, {"cycle": i, "kind": "x", "payload": {}})
    time.sleep(0.2)
    log._proc.kill()  # the fault: the writer is gone
    log._proc.wait(10)
    t0 = time.time()
    for i in range(100, 5000):
        log.log("/events", i, {"cycle": i, "kind": "x", "payload": {}})
    log.close()
    assert time.time() - t0 < 30
    assert log.errors > 0
    assert "not written" in capsys.readouterr().err
