"""The classical wire carries the encoder's resolution: positions modulo
0.131072 rad at 1e-6 rad every cycle, unwrapped at the gateway, referenced and checked by the coarse
absolute frame ROBOT_MOTOR_ABS. Real frames through the real codec and the gateway's assembler."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import can
import numpy as np
import pytest

from plumbing.validation import ConfigError
from drivers.schedule import CLASSICAL, FD
from drivers.frames import (
    MOTOR_COARSE_SHIFT, MOTOR_LSB_RAD, Accel, JointTorque, MotorAbsolute, MotorPosition, Sync,
)
from drivers.codec import FrameDatabase
from drivers.motor_wire import (
    ABS_PERIOD_CYCLES, ABS_PHASES, COARSE_BITS, COARSE_LSB_RAD, COARSE_SHIFT, FIRST_REFERENCED_CYCLE, LOW_BITS,
    THETA_LSB_RAD, UNWRAP_BRIDGE_CYCLES, WRAP_RAD, abs_joint_for_cycle, coarse_counts, low_counts, max_unwrap_speed_rad_s,
    micro_counts, reference, unwrap,
)
from gateway.runtime.assembler import MISSING, CycleAssembler, FrameErrorCounts, SampleFlag
from gateway.config import gateway_config_from_mapping, load_gateway_config
from virtual_robot.config import robot_config_from_mapping

DB = FrameDatabase()
CONFIGS = Path(__file__).resolve().parents[2] / "configs"
ROBOTS = CONFIGS / "robots"


def _msg(frame) -> can.Message:
    cid, data = DB.encode(frame)
    return can.Message(arbitration_id=cid, data=data, is_extended_id=False)


def _cycle_frames(k: int, theta: np.ndarray, *, drop_position: bool = False, abs_joint_value=None) -> list:
    """Cycle k as the robot sends it: SYNC, sensors, then ROBOT_MOTOR_ABS in its slot."""
    a = k % 16
    frames = [Sync(a, k % 65536)]
    if not drop_position:
        frames.append(MotorPosition(a, tuple(float(t) for t in theta)))
    frames += [JointTorque(a, (0.0,) * 3), Accel(a, (0.0, 0.0, 9.81))]
    if k % ABS_PERIOD_CYCLES in ABS_PHASES:
        j = abs_joint_for_cycle(k)
        frame = MotorAbsolute.of(a, j, float(theta[j - 1]))
        if abs_joint_value is not None:
            frame = abs_joint_value(frame)
        if frame is not None:
            frames.append(frame)
    return [_msg(f) for f in frames]


def _feed(asm: CycleAssembler, msgs: list[can.Message]) -> list:
    out = []
    for m in msgs:
        out += asm.feed(m, 0.0)
    return out


def test_the_dbc_says_what_the_unwrapper_assumes() -> None:
    pos, ab = DB.codec("ROBOT_MOTOR_POS"), DB.codec("ROBOT_MOTOR_ABS")
    for i in (1, 2, 3):
        s = pos.signal(f"Theta{i}")
        assert (s.scale, s.length_bits, s.signed) == (THETA_LSB_RAD, LOW_BITS, False)
        assert s.maximum == pytest.approx(WRAP_RAD - THETA_LSB_RAD)
    c = ab.signal("ThetaCoarse")
    assert (c.scale, c.length_bits, c.signed) == (pytest.approx(COARSE_LSB_RAD), COARSE_BITS, True)
    assert (MOTOR_LSB_RAD, MOTOR_COARSE_SHIFT) == (THETA_LSB_RAD, COARSE_SHIFT)
    assert sorted(p for f, period, p in CLASSICAL.periodic_frames if f == "ROBOT_MOTOR_ABS"
                  and period == ABS_PERIOD_CYCLES) == list(ABS_PHASES)
    assert [abs_joint_for_cycle(k) for k in (2, 4, 6, 12, 14, 16)] == [1, 2, 3, 1, 2, 3]
    assert "ROBOT_MOTOR_ABS" not in FD.all_frames()
    assert ab.length == 3  # no longer than a heartbeat: the busiest cycle stays as it was (test_busload)


def test_the_wire_keeps_the_low_bits_of_any_position() -> None:
    for theta in (0.5, -1.25, 3.0, -4.1, 1e-6, -1e-6):
        back = DB.decode(*DB.encode(MotorPosition(0, (theta, 0.0, 0.0)))).theta_rad[0]
        assert micro_counts(back) == low_counts(micro_counts(theta))
        assert back == pytest.approx(theta % WRAP_RAD, abs=1e-9)


def test_unwrap_step_is_the_nearest_and_reference_is_exact() -> None:
    u = -1_234_567
    for step in (-WRAP_RAD / 2 / THETA_LSB_RAD, -1, 0, 1, WRAP_RAD / 2 / THETA_LSB_RAD - 1):
        v = u + int(step)
        assert unwrap(u, low_counts(v)) == v
    assert unwrap(u, low_counts(u + (1 << LOW_BITS) // 2)) == u - (1 << LOW_BITS) // 2  # past W/2: aliased
    for v in (-4_000_000, -1, 0, 8191, 8192, 4_000_000):
        assert reference(coarse_counts(v), low_counts(v)) == v
        assert reference(coarse_counts(v) + 1, low_counts(v)) is None  # a coarse value one step off contradicts


def test_the_promised_speed_is_half_the_wrap_per_bridged_gap() -> None:
    assert max_unwrap_speed_rad_s(1000.0, 1) == pytest.approx(65.536)
    assert max_unwrap_speed_rad_s(1000.0, 2) == pytest.approx(32.768)  # one dropped frame bridged
    assert max_unwrap_speed_rad_s(1000.0) == pytest.approx(65.536 / UNWRAP_BRIDGE_CYCLES)


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_a_sweep_through_many_wraps_at_the_highest_allowed_speed_decodes_exactly(direction: float) -> None:
    v = 0.999 * max_unwrap_speed_rad_s(1000.0) * direction  # the fastest joint a config may have
    asm = CycleAssembler(DB, CLASSICAL, 3, timeout_s=1.0)
    start = np.array([-1.3, 0.2, 1.3]) * direction
    speeds = np.array([v, -v, 0.5 * v])
    # four lost position frames in a row, twice: gaps of UNWRAP_BRIDGE_CYCLES cycles at full speed
    dropped = set(range(100, 100 + UNWRAP_BRIDGE_CYCLES - 1)) | set(range(150, 150 + UNWRAP_BRIDGE_CYCLES - 1))
    checked = 0
    for k in range(200):
        theta = start + speeds * k * 1e-3
        for s in _feed(asm, _cycle_frames(k, theta, drop_position=k in dropped)):
            if s.cycle in dropped:
                assert s.flags & SampleFlag.MISSING_POSITION
                continue
            if s.cycle < FIRST_REFERENCED_CYCLE:
                assert s.theta is None and s.flags & SampleFlag.POSITION_UNREFERENCED
                assert not s.flags & MISSING
                continue
            truth = start + speeds * s.cycle * 1e-3
            assert [micro_counts(t) for t in s.theta] == [micro_counts(t) for t in truth]  # exact, every joint
            checked += 1
    wraps = abs(v) * 0.2 / WRAP_RAD
    assert checked == 200 - FIRST_REFERENCED_CYCLE - len(dropped) and wraps > 19
    assert asm.errors.abs_mismatch == 0 and asm.errors.missing == len(dropped)


def test_past_the_promised_speed_a_bridged_gap_aliases_and_the_absolute_frame_catches_it() -> None:
    """The bound is tight: 1 % above it, a gap of UNWRAP_BRIDGE_CYCLES cycles aliases by one wrap."""
    v = 1.01 * max_unwrap_speed_rad_s(1000.0)
    asm = CycleAssembler(DB, CLASSICAL, 3, timeout_s=1.0)
    dropped = set(range(20, 20 + UNWRAP_BRIDGE_CYCLES - 1))
    errors = []
    for k in range(40):
        theta = np.array([v * k * 1e-3, 0.0, 0.0])
        for s in _feed(asm, _cycle_frames(k, theta, drop_position=k in dropped)):
            if s.theta is not None:
                errors.append(s.theta[0] - v * s.cycle * 1e-3)
    assert abs(errors[-1]) == pytest.approx(WRAP_RAD, abs=1e-5)  # one wrap off after the gap
    assert asm.errors.abs_mismatch == 1  # joint 1's next absolute frame (cycle 32) says so


def test_a_corrupted_absolute_frame_is_detected_counted_and_persisting_loses_the_position() -> None:
    asm = CycleAssembler(DB, CLASSICAL, 3, timeout_s=1.0)
    theta = np.array([0.3, -0.7, 1.1])
    corrupt_at = {24, 34}  # joint 2's slot (k mod 10 == 4), twice in a row for that joint

    def corrupt(k):  # a good CRC over a wrong value: one coarse step (8.192 mrad) off
        return lambda f: replace(f, theta_coarse_rad=f.theta_coarse_rad + COARSE_LSB_RAD) if k in corrupt_at else f

    samples = [s for k in range(45) for s in _feed(asm, _cycle_frames(k, theta, abs_joint_value=corrupt(k)))]
    by_cycle = {s.cycle: s for s in samples}
    assert [abs_joint_for_cycle(k) for k in sorted(corrupt_at)] == [2, 2]
    assert asm.errors.abs_mismatch == 2
    assert by_cycle[25].flags & SampleFlag.BAD_FRAME and by_cycle[25].theta is not None  # once: counted, kept
    assert np.allclose(by_cycle[25].theta, theta, atol=1e-6)
    assert all(by_cycle[k].flags & SampleFlag.MISSING_POSITION for k in range(35, 45))  # twice: lost -> stale
    assert "joint 2" in asm.last_position_loss
    # the next absolute frame of joint 2 references it again (the runtime has faulted by then)
    more = [s for k in range(45, 50) for s in _feed(asm, _cycle_frames(k, theta))]
    assert more[-1].theta is not None and np.allclose(more[-1].theta, theta, atol=1e-6)


def test_a_frame_whose_halves_contradict_is_counted_and_does_not_reference() -> None:
    asm = CycleAssembler(DB, CLASSICAL, 3, timeout_s=1.0)
    theta = np.array([0.3, -0.7, 1.1])
    bad = lambda f: replace(f, theta_coarse_rad=f.theta_coarse_rad + 3 * COARSE_LSB_RAD)  # noqa: E731
    samples = [s for k in range(8) for s in _feed(asm, _cycle_frames(k, theta, abs_joint_value=bad))]
    assert asm.errors.abs_mismatch == 3 and asm.unwrapper is not None and asm.unwrapper.position == [None] * 3
    assert all(s.theta is None and s.flags & SampleFlag.POSITION_UNREFERENCED for s in samples)


def test_at_start_up_no_theta_until_every_joint_is_referenced_and_a_late_absolute_frame_is_refused() -> None:
    asm = CycleAssembler(DB, CLASSICAL, 3, timeout_s=1.0)
    theta = np.array([0.3, -0.7, 1.1])
    # joint 1's absolute frame of cycle 2 arrives a cycle late (its counter says 2, the last position 3's)
    late = []
    out = []
    for k in range(30):
        msgs = _cycle_frames(k, theta, abs_joint_value=(lambda f: None) if k == 2 else None)
        if k == 2:
            late.append(_msg(MotorAbsolute.of(2, 1, float(theta[0]))))
        elif k == 3:
            msgs += late
        out += _feed(asm, msgs)
    first = min(s.cycle for s in out if s.theta is not None)
    # joint 1 waits for its next slot (cycle 12): the first referenced cycle is 13, not 7
    assert first == 13 and FIRST_REFERENCED_CYCLE == 7
    assert asm.errors.late == 1 and asm.errors.missing == 0 and asm.errors.abs_mismatch == 0
    assert all(s.flags & SampleFlag.POSITION_UNREFERENCED and not s.flags & MISSING for s in out if s.cycle < first)


def test_the_gateway_neither_estimates_nor_arms_before_the_first_absolute_frame(tmp_path) -> None:
    from elastic_hil.app import run_in_process
    from gateway.runtime.gateway import State
    from tests.integration.test_gateway_runtime import _configs, _read
    from virtual_robot.faults import Fault

    rc, gc = _configs()
    rc = replace(rc, faults=(Fault("drop_frame", 0, 40, {"frame": "ROBOT_MOTOR_ABS"}),))
    run = run_in_process(rc, gc, 120, tmp_path / "w.mcap", channel="wire-startup")
    topics = _read(tmp_path / "w.mcap")
    est = [m["cycle"] for m in topics["/estimate"]]
    # the first absolute frames after the drop: joints 1, 2, 3 in cycles 42, 44, 46
    assert est == list(range(47, 120))
    cmds = topics["/command"]
    assert cmds[0]["cycle"] == 47 and run.gateway.state is State.ACTIVE
    assert run.gateway.assembler.errors.total() == 0  # waiting is not an error
    assert run.robot.stats.watchdog_trips == 0


def _gateway_mapping(**bus) -> dict:
    return {"robot": str(ROBOTS / "kr15_2.yaml"), "bus": bus}


def test_a_config_too_fast_to_unwrap_is_refused_in_one_line(tmp_path) -> None:
    # KR15 joints 1-3: 2.72 rad/s; at 200 Hz the wire unwraps up to 65.536e-3 / 2 * 200 / 5 = 2.62 rad/s
    with pytest.raises(ConfigError, match=r"velocity limit 2\.72271 rad/s is not below 2\.62 rad/s") as exc:
        gateway_config_from_mapping(_gateway_mapping(cycle_hz=200), CONFIGS, "gw.yaml")
    assert "\n" not in str(exc.value) and str(exc.value).startswith("gw.yaml: joint ")
    with pytest.raises(ConfigError, match="velocity limit"):
        robot_config_from_mapping({"robot": str(ROBOTS / "kr15_2.yaml"), "bus": {"cycle_hz": 200}}, CONFIGS, "robot.yaml")
    # the FD layout carries 32-bit positions: nothing to unwrap, accepted
    gateway_config_from_mapping(_gateway_mapping(cycle_hz=200, layout="fd", fd=True, data_bitrate=2_000_000),
                                CONFIGS, "gw.yaml")
    # a URDF whose joint is faster than the wire allows at 1 kHz
    urdf = (ROBOTS / "kr15_2.urdf").read_text().replace('velocity="2.722714"', 'velocity="20.0"', 1)
    (tmp_path / "fast.urdf").write_text(urdf)
    (tmp_path / "fast.yaml").write_text((ROBOTS / "kr15_2.yaml").read_text().replace("urdf: kr15_2.urdf",
                                                                                      "urdf: fast.urdf"))
    with pytest.raises(ConfigError, match=r"velocity limit 20 rad/s is not below 13\.11 rad/s"):
        gateway_config_from_mapping({"robot": str(tmp_path / "fast.yaml")}, tmp_path, "gw.yaml")


def test_the_shipped_configs_pass_the_check() -> None:
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    assert np.all(np.asarray(gc.nominal.model.velocityLimit) < max_unwrap_speed_rad_s(gc.bus.cycle_hz))


def test_the_start_up_burst_before_sync_0_gives_theta_in_cycle_0() -> None:
    asm = CycleAssembler(DB, CLASSICAL, 3, timeout_s=1.0)
    theta = np.array([0.3, -0.7, 1.1])
    burst = [_msg(MotorAbsolute.of(0, j, float(theta[j - 1]))) for j in (1, 2, 3)]
    out = _feed(asm, burst + _cycle_frames(0, theta) + _cycle_frames(1, theta))
    assert [s.cycle for s in out] == [0, 1] and all(s.theta is not None for s in out)
    assert np.allclose(out[0].theta, theta, atol=1e-6) and asm.errors.total() == 0


def test_an_absolute_frame_for_no_joint_is_refused_and_counted() -> None:
    from drivers.errors import FrameError

    codec = DB.codec("ROBOT_MOTOR_ABS")
    from drivers.crc import frame_crc

    packed, _ = codec.pack({"AliveCounter": 0, "Joint": 1, "ThetaCoarse": 0.0})
    raw = bytearray(packed)
    raw[1] &= 0xCF  # Joint (bits 12-13) = 0, beyond what the encoder lets out; then a good CRC
    raw[0] = frame_crc(codec.frame_id, raw)
    data = bytes(raw)
    with pytest.raises(FrameError, match="joint number 0"):
        DB.decode(codec.frame_id, data)
    asm = CycleAssembler(DB, CLASSICAL, 3, timeout_s=1.0)
    _feed(asm, [can.Message(arbitration_id=codec.frame_id, data=data, is_extended_id=False)])
    assert asm.errors.invalid == 1


def test_the_summary_names_each_kind_of_frame_error_that_occurred() -> None:
    errors = FrameErrorCounts()
    assert errors.breakdown() == ""
    errors.late += 2
    errors.abs_mismatch += 1
    assert errors.breakdown() == "late 2, abs_mismatch 1"
    assert errors.total() == 3


def _real_time_start_up(cycles: int, estop_at: int | None = None, listen_only: bool = False, **safety):
    """A real-time (not lock-step) gateway's first cycles from a real robot node's frames, on a virtual bus:
    the samples' flags by cycle, the command frames and the heartbeats it sent (decoded), the gateway."""
    import can

    from drivers.frames import Heartbeat, TorqueCommand
    from gateway.runtime.gateway import Gateway
    from tests.integration.test_gateway_runtime import _configs
    from virtual_robot.faults import FaultInjector
    from virtual_robot.node import RobotNode

    rc, gc = _configs(**safety)
    robot_bus, gw_bus, listener = (can.Bus(interface="virtual", channel="rt-startup") for _ in range(3))
    try:
        node = RobotNode(rc.description, robot_bus, DB, rc.bus.bus_layout, rc.node, FaultInjector([]), None)
        gw = Gateway(gc, gw_bus, DB, None, None, lockstep=False, listen_only=listen_only)
        sent: dict[type, list] = {TorqueCommand: [], Heartbeat: []}
        flags = {}
        for k in range(cycles):
            if k == estop_at:
                gw.request("estop")
            for m in node.cycle_messages(k, node.sample(k)[1]):
                for s in gw.assembler.feed(m, k * 1e-3):
                    flags[s.cycle] = s.flags
                    gw.process(s)
            while (m := listener.recv(0.0)) is not None:
                if m.arbitration_id in (DB.frame_id(TorqueCommand), DB.frame_id(Heartbeat)):
                    frame = DB.decode(m.arbitration_id, bytes(m.data))
                    sent[type(frame)].append((k, frame))
    finally:
        for b in (robot_bus, gw_bus, listener):
            b.shutdown()
    return flags, sent[TorqueCommand], sent[Heartbeat], gw


def test_a_real_time_gateway_answers_every_cycle_from_the_first_with_the_safe_command_until_referenced() -> None:
    """Real time (not lock-step): cycles 0-6 have no position yet (classical wire), and a gateway that arms
    itself still answers each, zero torque and enable off, with its own counter; from the first referenced
    cycle on the controller's. A cycle without an answer is a deadline miss to a real-time robot
    (bench_realtime counted 7 of them at every start-up before)."""
    from drivers.frames import ALIVE_MODULO
    from gateway.runtime.gateway import State

    flags, commands, _, gw = _real_time_start_up(12)
    unreferenced = [k for k, f in flags.items() if f & SampleFlag.POSITION_UNREFERENCED]
    assert unreferenced == list(range(FIRST_REFERENCED_CYCLE)) and sorted(flags) == list(range(len(flags)))
    # one per cycle, in order, each in its own cycle
    assert [(k, c.alive) for k, c in commands] == [(k, k % ALIVE_MODULO) for k in range(len(flags))]
    assert all(not c.enable and not any(c.tau_m_nm) for _, c in commands[:FIRST_REFERENCED_CYCLE])
    assert gw.stats.commands_sent == len(flags) and gw.state is State.ACTIVE


def test_an_inactive_real_time_gateway_stays_silent_before_and_after_the_first_position() -> None:
    """A gateway that does not arm itself (auto_arm off), or listens only, sends no command in real time:
    it may sit on a bus another master drives (the README's INACTIVE), with a position or without."""
    from gateway.runtime.gateway import State

    for kwargs in ({"auto_arm": False}, {"listen_only": True}):
        flags, commands, _, gw = _real_time_start_up(12, **kwargs)
        assert len(flags) == 12 and commands == [] and gw.stats.commands_sent == 0, kwargs
        assert gw.state is State.INACTIVE


def test_an_estop_before_the_first_position_reaches_the_robot_at_once() -> None:
    """E-stop requested in cycle 2 (no position until cycle 7): FAULT, the safe command from that cycle on
    and the E-stop heartbeat in the first cycle with room for an event (3), not from cycle 7."""
    from gateway.runtime.gateway import State

    flags, commands, heartbeats, gw = _real_time_start_up(12, estop_at=2, auto_arm=False)
    assert [k for k, _ in commands] == list(range(2, 12)) and not any(c.enable for _, c in commands)
    assert [k for k, hb in heartbeats if hb.estop][0] == 3 and gw.state is State.FAULT
