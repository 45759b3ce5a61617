"""The bus cannot be used to get past the gateway. SYNC counter supervision (a jump, a
repeat, a restart are counted and rejected; persisting, a FAULT), frame flags as the DBC says, and a
second master on the bus (a frame with the gateway's own ID it did not send) detected and reported."""

from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path

import can
import numpy as np

from drivers.bus import open_bus
from drivers.schedule import CLASSICAL
from drivers.frames import Accel, JointTorque, MotorAbsolute, MotorPosition, RobotMode, Sync, TorqueCommand
from drivers.codec import FrameDatabase
from elastic_hil.app import run_in_process
from gateway.runtime.assembler import CycleAssembler, SampleFlag
from gateway.config import load_gateway_config
from gateway.runtime.gateway import State
from virtual_robot.config import load_robot_config

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
DB = FrameDatabase()
_ch = itertools.count()


def _msg(frame, **flags) -> can.Message:
    cid, data = DB.encode(frame)
    return can.Message(arbitration_id=cid, data=data, is_extended_id=False, **flags)


def _cycle(k: int, sync_counter: int | None = None) -> list[can.Message]:
    a = k % 16
    return [_msg(Sync(a, k % 65536 if sync_counter is None else sync_counter)), _msg(MotorPosition(a, (0.0,) * 3)),
            _msg(JointTorque(a, (0.0,) * 3)), _msg(Accel(a, (0.0, 0.0, 9.81)))]


def _feed(asm: CycleAssembler, msgs: list[can.Message], t: float = 0.0) -> list:
    out = []
    for m in msgs:
        out += asm.feed(m, t)
    return out


def test_a_forged_sync_jump_is_rejected_and_the_next_true_cycle_goes_on() -> None:
    asm = CycleAssembler(DB, CLASSICAL, 3, timeout_s=1.0)
    got = [s.cycle for k in range(5) for s in _feed(asm, _cycle(k))]
    # SYNC(k + 32768) with an alive counter that fits: it used to open cycle 32772 (q_d jumped 25.7 deg)
    assert _feed(asm, [_msg(Sync(5 % 16, 4 + 32768))]) == []
    got += [s.cycle for k in range(5, 8) for s in _feed(asm, _cycle(k))]
    assert got == list(range(8)) and asm.errors.sync_rejected == 1 and asm.sync_rejects_in_row == 0


def test_a_duplicated_sync_does_not_open_a_second_cycle() -> None:
    asm = CycleAssembler(DB, CLASSICAL, 3, timeout_s=1.0)
    _feed(asm, _cycle(0) + [_msg(MotorAbsolute.of(0, j, 0.0)) for j in (1, 2, 3)])  # positions referenced
    msgs = _cycle(1)
    out = _feed(asm, msgs[:1] + msgs[:1] + msgs[1:])  # the SYNC twice, then the sensors
    assert [s.cycle for s in out] == [1] and asm.errors.sync_rejected == 1
    assert out[0].flags & SampleFlag.REPEATED_FRAME and out[0].theta is not None


def test_a_restarted_robot_is_rejected_then_followed_forward() -> None:
    asm = CycleAssembler(DB, CLASSICAL, 3, timeout_s=1.0)
    for k in range(100, 110):
        _feed(asm, _cycle(k))
    samples = [s for k in range(40) for s in _feed(asm, _cycle(k))]  # counting from 0 again
    assert asm.errors.sync_rejected == 20  # counted, and the 20th of a run counting up by 1 is followed
    cycles = [s.cycle for s in samples]
    assert cycles == sorted(cycles) and cycles[0] > 109 and all(c % 65536 % 16 == (c % 16) for c in cycles)


def test_a_configured_gap_is_accepted_and_flagged() -> None:
    asm = CycleAssembler(DB, CLASSICAL, 3, timeout_s=1.0, max_sync_gap=3)
    _feed(asm, _cycle(0))
    out = _feed(asm, _cycle(3))
    assert [s.cycle for s in out] == [3] and out[0].flags & SampleFlag.CYCLE_JUMP and asm.errors.cycle_jumps == 1


def test_frames_with_flags_the_dbc_does_not_give_are_rejected() -> None:
    asm = CycleAssembler(DB, CLASSICAL, 3, timeout_s=1.0)
    _feed(asm, _cycle(0))
    bad = [_msg(Sync(1, 1), is_remote_frame=True), _msg(Sync(1, 1), is_fd=True)]
    ext = _msg(Sync(1, 1))
    ext.is_extended_id = True
    assert _feed(asm, bad + [ext]) == [] and asm.errors.bad_flags == 3 and asm.current is None


def _configs():
    rc = load_robot_config(CONFIGS / "robot.yaml")
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    return rc, gc


def test_persistent_sync_jumps_fault_the_gateway(tmp_path) -> None:
    rc, gc = _configs()
    ch = f"sb-{next(_ch)}"

    def forger(k, robot, gateway, stop) -> None:
        if k == 200:
            robot.cycle += 1000  # the robot's counter leaps: every SYNC from now on is 1000 ahead
    run = run_in_process(rc, gc, 240, tmp_path / "j.mcap", channel=ch, robot_hook=forger)
    g = run.gateway
    assert g.state is State.FAULT and "SYNCs in a row rejected" in g.fault_reason
    assert g.assembler.errors.sync_rejected >= gc.safety.stale_cycles


def test_a_second_master_is_detected_reported_and_the_robot_stopped(tmp_path) -> None:
    rc, gc = _configs()
    ch = f"sb-{next(_ch)}"
    rogue = open_bus(replace(gc.bus, channel=ch))
    seen = {}

    def second_master(k, robot, gateway, stop) -> None:
        if 300 <= k < 400:  # 1400 N m commands with the right counter and CRC, from another node
            cid, data = DB.encode(TorqueCommand((k + 0) % 16, (1400.0, 1400.0, 1400.0), True))
            rogue.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
        if k == 399:
            seen["tau"] = robot.plant.tau_m_applied.copy()
            seen["mode"] = robot.mode
    try:
        run = run_in_process(rc, gc, 400, tmp_path / "m.mcap", channel=ch, robot_hook=second_master)
    finally:
        rogue.shutdown()
    g = run.gateway
    assert g.state is State.FAULT and "second master" in g.fault_reason
    assert g.assembler.errors.foreign >= 1
    assert seen["mode"] is RobotMode.ESTOP and np.all(seen["tau"] == 0.0)


def test_a_bus_outage_is_not_taken_for_a_second_master(tmp_path) -> None:
    # the robot's bus is silent for 30 lock-step cycles while it keeps stepping: its SYNC counter jumps
    # and the gateway (in FAULT) answers the rejected SYNCs with zero commands. A robot that takes
    # those is not commanded by anybody else: no second-master fault, and a re-arm brings it back
    from virtual_robot.faults import Fault
    from tests.integration.test_gateway_runtime import _read

    rc = load_robot_config(CONFIGS / "robot.yaml")
    rc = replace(rc, node=replace(rc.node, lockstep_timeout_s=0.2),
                 faults=(Fault("bus_silence", 100, 130, {}),))
    gc = load_gateway_config(CONFIGS / "gateway.yaml")

    def operator(k, robot, gateway, stop) -> None:
        if k == 160:
            gateway.request("arm")

    run = run_in_process(rc, gc, 260, tmp_path / "o.mcap", channel=f"sb-{next(_ch)}", robot_hook=operator)
    reasons = [e["payload"]["reason"] for e in _read(tmp_path / "o.mcap")["/events"] if e["kind"] == "fault"]
    assert any("silent" in r for r in reasons) and any("SYNC" in r for r in reasons), reasons
    assert not any("second master" in r for r in reasons), reasons
    assert run.gateway.state is State.ACTIVE and run.gateway.assembler.errors.foreign == 0
