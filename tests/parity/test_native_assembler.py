"""The native cycle assembler (gateway/native/assembler.hpp through gateway.runtime.native_assembler) against
the reference, gateway.runtime.assembler.CycleAssembler: both fed the same frames give the same samples
(every field, the arrays bit for bit), the same error counters and the same attributes after every
frame, on normal streams of both layouts and on seeded fuzzed ones; the reference's own behaviour
tests run on the native class too. Real python-can Messages through the real DBC codec."""

from __future__ import annotations

import random
from dataclasses import replace
from typing import Any, Callable

import can
import numpy as np
import pytest

from drivers.crc import frame_crc
from drivers.schedule import CLASSICAL, FD, Layout
from drivers.frames import (
    Accel, FdSensors, Heartbeat, GatewayState, JointTorque, MotorAbsolute, MotorPosition, RobotFault, RobotMode, RobotStatus, Sync, TorqueCommand, FdTorqueCommand, WatchdogState,
)
from drivers.codec import FrameDatabase
from drivers.motor_wire import ABS_PERIOD_CYCLES, ABS_PHASES, COARSE_LSB_RAD, abs_joint_for_cycle, max_unwrap_speed_rad_s
from gateway.runtime.assembler import RESYNC_RUN, CycleAssembler, Sample, SampleFlag

native_assembler = pytest.importorskip("gateway.runtime.native_assembler", reason="gateway._native not built (.ci/setup)")
NativeCycleAssembler = native_assembler.NativeCycleAssembler

DB = FrameDatabase()
TIMEOUT_S = 0.0005
SYNC_ID = DB.frame_id(Sync)


def _msg(frame, **flags: Any) -> can.Message:
    cid, data = DB.encode(frame)
    codec = DB.codecs_by_id[cid]
    return can.Message(arbitration_id=cid, data=bytearray(data), is_extended_id=False, is_fd=codec.is_fd,
                       bitrate_switch=codec.is_fd, **flags)


def _array_key(a: np.ndarray | None) -> Any:
    if a is None:
        return None
    assert isinstance(a, np.ndarray)
    return (a.dtype.str, a.shape, a.flags.writeable, a.tobytes())  # bit for bit


def sample_key(s: Sample) -> tuple:
    assert type(s) is Sample and type(s.flags) is SampleFlag
    return (s.cycle, s.t_sync_s, _array_key(s.theta), _array_key(s.tau_j), _array_key(s.acc), int(s.flags),
            s.t_complete_s, s.prev_applied, s.prev_fresh)


def state_key(asm: Any) -> tuple:
    cur = asm.current
    u = asm.unwrapper
    unwrap = None if u is None else (list(u.position), list(u.last_low), u.last_cycle, u.ever_referenced,
                                     list(u.mismatches_in_row))
    return (dict(vars(asm.errors)), asm.errors.total(), asm.sync_rejects_in_row, asm.last_sync_rejection,
            asm.last_rejected_alive, asm.last_position_loss, None if cur is None else (cur.cycle, cur.t_sync_s),
            asm.timeout_s, unwrap)


Step = tuple[str, Any, float]  # ("feed", msg, t) or ("poll", None, t)


def run_both(layout: Layout, joints: int, steps: list[Step], max_sync_gap: int = 1,
             reference: Callable[..., Any] = CycleAssembler) -> tuple[list[Sample], Any]:
    """Feed/poll both assemblers step by step; assert equal samples and state after every step."""
    ref = reference(DB, layout, joints, TIMEOUT_S, max_sync_gap)
    nat = NativeCycleAssembler(DB, layout, joints, TIMEOUT_S, max_sync_gap)
    assert state_key(ref) == state_key(nat)
    out: list[Sample] = []
    for i, (op, msg, t) in enumerate(steps):
        if op == "feed":
            a, b = ref.feed(msg, t), nat.feed(msg, t)
        else:
            a, b = ref.poll(t), nat.poll(t)
        assert [sample_key(s) for s in a] == [sample_key(s) for s in b], f"step {i}: {op} {msg} at {t}"
        assert state_key(ref) == state_key(nat), f"step {i}: {op} {msg} at {t}"
        # the runtime answers a rejected SYNC and clears the attribute: both must take that
        if ref.last_rejected_alive is not None and i % 3 == 0:
            ref.last_rejected_alive = nat.last_rejected_alive = None
        out += b
    return out, nat


# ---- normal streams ---------------------------------------------------------------------------------

def classical_cycle(k: int, theta: np.ndarray, tau: tuple = (1.25, -2.5, 3.0), acc: tuple = (0.1, 9.8, -0.2),
                    status: RobotStatus | None = None) -> list[can.Message]:
    """Cycle k as the robot sends it (tests/unit/test_wire.py's order): SYNC, sensors, MOTOR_ABS in its slot, STATUS."""
    a = k % 16
    frames: list[Any] = [Sync(a, k % 65536, k % 3 != 0, k % 5 != 0), MotorPosition(a, tuple(float(t) for t in theta)),
                         JointTorque(a, tau), Accel(a, acc)]
    if k % ABS_PERIOD_CYCLES in ABS_PHASES:
        j = abs_joint_for_cycle(k)
        frames.append(MotorAbsolute.of(a, j, float(theta[j - 1])))
    if k % 10 == 0:
        frames.append(status or RobotStatus(a, RobotMode.RUNNING, RobotFault.NONE, WatchdogState.ARMED))
    return [_msg(f) for f in frames]


def fd_cycle(k: int, theta: np.ndarray, tau: tuple, acc: tuple, status: RobotStatus | None = None) -> list[can.Message]:
    a = k % 16
    frames: list[Any] = [Sync(a, k % 65536, True, k % 7 != 0), FdSensors(a, tuple(map(float, theta)), tau, acc)]
    if k % 10 == 0:
        frames.append(status or RobotStatus(a, RobotMode.RUNNING, RobotFault.NONE, WatchdogState.ARMED))
    return [_msg(f) for f in frames]


def timed(cycles: list[list[can.Message]], t0: float = 100.0) -> list[Step]:
    steps: list[Step] = []
    for k, msgs in enumerate(cycles):
        for j, m in enumerate(msgs):
            t = t0 + k * 1e-3 + j * 2e-5
            steps += [("poll", None, t), ("feed", m, t)]
    return steps


def _status(k: int, faults: RobotFault) -> RobotStatus:
    return RobotStatus(k % 16, RobotMode.RUNNING, faults, WatchdogState.ARMED)


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_classical_through_many_wraps_at_the_highest_allowed_speed_is_identical(direction: float) -> None:
    v = 0.999 * max_unwrap_speed_rad_s(1000.0) * direction
    start, speeds = np.array([-1.3, 0.2, 1.3]) * direction, np.array([v, -v, 0.5 * v])
    burst = [_msg(MotorAbsolute.of(0, j, float(start[j - 1]))) for j in (1, 2, 3)]  # the start-up reference
    faults = {40: RobotFault.ACCEL_SATURATED, 50: RobotFault.TORQUE_SATURATED | RobotFault.OVERRUN}
    cycles = [classical_cycle(k, start + speeds * k * 1e-3, tau=(0.25 * k, -0.5 * k, 2047.75), acc=(0.0048 * k, 9.81, -39.3216),
                              status=_status(k, faults.get(k, RobotFault.NONE)) if k % 10 == 0 else None)
              for k in range(300)]
    cycles[0] = burst + cycles[0]
    samples, nat = run_both(CLASSICAL, 3, timed(cycles))
    assert len(samples) == 300 and all(s.theta is not None for s in samples)
    assert abs(v) * 0.3 / 0.131072 > 29  # wraps of joint 1
    assert nat.errors.total() == 0
    flagged = {s.cycle for s in samples if s.flags & SampleFlag.ACCEL_SATURATED}
    # STATUS comes after its cycle's sensor frames: its bits flag the samples of the next ten cycles
    assert flagged == set(range(41, 51)) and all(s.flags & SampleFlag.ROBOT_FAULT for s in samples[41:61])
    assert not samples[40].flags & SampleFlag.ROBOT_FAULT and not samples[61].flags & SampleFlag.ROBOT_FAULT


def test_fd_over_many_cycles_is_identical() -> None:
    rng = np.random.default_rng(3)
    cycles = []
    for k in range(300):
        theta = np.round(rng.uniform(-2000, 2000, 6), 6)
        tau = tuple(float(x) for x in np.round(rng.uniform(-3276.8, 3276.7, 6), 1))
        acc = tuple(float(x) for x in rng.uniform(-39, 39, 3))
        cycles.append(fd_cycle(k, theta, tau, acc, status=_status(k, RobotFault.ACCEL_SATURATED if k == 100 else
                                                                   RobotFault.NONE) if k % 10 == 0 else None))
    samples, nat = run_both(FD, 6, timed(cycles))
    assert len(samples) == 300 and nat.errors.total() == 0 and nat.unwrapper is None
    assert {s.cycle for s in samples if s.flags & SampleFlag.ACCEL_SATURATED} == set(range(101, 111))


@pytest.mark.parametrize("layout,joints", [(CLASSICAL, 2), (FD, 4)])
def test_fewer_joints_than_the_layout_carries_is_identical(layout: Layout, joints: int) -> None:
    theta = np.array([0.3, -0.7, 1.1, 0.5, -0.25, 2.0])
    if layout.fd:
        cycles = [fd_cycle(k, theta + 1e-3 * k, (1.0,) * 6, (0.1, 9.8, 0.2)) for k in range(40)]
    else:
        cycles = [classical_cycle(k, theta[:3] + 1e-3 * k) for k in range(40)]
    samples, _ = run_both(layout, joints, timed(cycles))
    assert len(samples) == 40 and any(s.theta is not None and s.theta.shape == (joints,) for s in samples)


# ---- fuzzed streams ---------------------------------------------------------------------------------

def _raw(cid: int, data: bytes, **flags: Any) -> can.Message:
    return can.Message(arbitration_id=cid, data=bytearray(data), is_extended_id=flags.pop("is_extended_id", False),
                       **flags)


def _with_crc(cid: int, data: bytearray) -> bytes:
    data[0] = frame_crc(cid, data)
    return bytes(data)


def fuzzed(layout: Layout, seed: int, cycles: int = 400) -> list[Step]:
    """The robot's frames of ``cycles`` cycles with every kind of fault put in, seeded."""
    rng = random.Random(seed)
    joints = layout.joints
    history: list[can.Message] = []
    steps: list[Step] = []
    counter_offset = 0  # a restart: the SYNC counter starts again somewhere else
    t = 500.0
    theta = np.array([0.3, -0.7, 1.1, 0.2, -0.4, 0.9][:joints])
    speed = np.array([3.0, -2.0, 1.0, 0.5, -0.5, 1.5][:joints])
    for k in range(cycles):
        if k in (150, 300):
            counter_offset = rng.randrange(65536)  # runs of RESYNC_RUN rejected SYNCs, then followed
        th = theta + speed * k * 1e-3
        c = (k + counter_offset) % 65536
        a = c % 16
        status = _status(a, rng.choice([RobotFault.NONE, RobotFault.NONE, RobotFault.ACCEL_SATURATED,
                                        RobotFault.CMD_TIMEOUT])) if k % 10 == 0 else None
        if layout.fd:
            msgs = fd_cycle(c, th, tuple(rng.choice((0.0, 1.5, -3276.8)) for _ in range(6)), (0.1, 9.8, 0.2),
                            status)
        else:
            msgs = classical_cycle(c, th, status=status)
            if k == 0:
                msgs = [_msg(MotorAbsolute.of(0, j, float(th[j - 1]))) for j in (1, 2, 3)] + msgs
        out: list[can.Message] = []
        for m in msgs:
            r = rng.random()
            cid, data = m.arbitration_id, bytes(m.data)
            if cid == SYNC_ID and rng.random() < 0.9:
                out.append(m)  # a SYNC lost seldom: past max_sync_gap every later one is rejected until a RESYNC_RUN
                continue
            if cid == DB.frame_id(MotorAbsolute) and rng.random() < 0.1:  # a good CRC over a disagreeing value
                f = DB.decode(cid, data)
                out.append(_msg(replace(f, theta_coarse_rad=f.theta_coarse_rad + rng.choice((1, -1, 3)) * COARSE_LSB_RAD)))
                continue
            if r < 0.04:
                continue  # dropped
            if r < 0.07:
                out += [m, m]  # duplicated
                continue
            if r < 0.09:
                b = bytearray(data)
                i = rng.randrange(len(b) * 8)
                b[i // 8] ^= 1 << (i % 8)  # a bit flip: CRC
                out.append(_raw(cid, bytes(b), is_fd=m.is_fd))
                continue
            if r < 0.10:
                out.append(_raw(cid, data[:-1] if rng.random() < 0.5 else data + b"\0", is_fd=m.is_fd))  # length
                continue
            if r < 0.11:
                flag = rng.choice(["is_extended_id", "is_fd", "is_remote_frame"])
                kw: dict[str, Any] = {"is_fd": m.is_fd}
                kw[flag] = not kw.get(flag, False)
                out.append(_raw(cid, data, **kw))
                continue
            out.append(m)
        if rng.random() < 0.1 and history:
            out.insert(rng.randrange(len(out) + 1), rng.choice(history[-30:]))  # a frame of an earlier cycle
        if rng.random() < 0.1 and len(out) > 2:
            i = rng.randrange(len(out) - 1)
            out[i], out[i + 1] = out[i + 1], out[i]  # reordered
        extra = rng.random()
        if extra < 0.03:
            out.append(_raw(rng.choice([0x7FF, 0x123, 0x1ABCDEF]), bytes(rng.randrange(256) for _ in range(8)),
                            is_extended_id=rng.random() < 0.5))  # unknown IDs
        elif extra < 0.06:
            own = TorqueCommand(a, (1.0, 2.0, 3.0), True) if not layout.fd else FdTorqueCommand(a, (1.0,) * 6, True)
            out.append(_msg(rng.choice([own, Heartbeat(a, GatewayState.ACTIVE, False, False)])))  # the gateway's own
        elif extra < 0.08:
            other = FdTorqueCommand(a, (1.0,) * 6, True) if not layout.fd else TorqueCommand(a, (1.0, 2.0, 3.0), True)
            out.append(_msg(other))  # the other layout's command: decoded, not ours, ignored
        elif extra < 0.10:
            out.append(_msg(Sync(a, c)))  # a SYNC repeated
        elif extra < 0.12:
            out.append(_msg(Sync(a, (c + rng.randrange(2, 40000)) % 65536)))  # a jump
        elif extra < 0.14:  # an enum value outside its members, with a good CRC
            codec = DB.codec("ROBOT_STATUS")
            b = bytearray(DB.encode(RobotStatus(a, RobotMode.RUNNING, RobotFault.NONE, WatchdogState.ARMED))[1])
            b[1] = (b[1] & 0x0F) | (rng.choice((6, 7, 15)) << 4)  # Mode (bits 12-15)
            out.append(_raw(codec.frame_id, _with_crc(codec.frame_id, b)))
        elif extra < 0.16 and not layout.fd:  # an absolute frame for no joint, with a good CRC
            codec = DB.codec("ROBOT_MOTOR_ABS")
            b = bytearray(DB.encode(MotorAbsolute(a, 1, 0.0))[1])
            b[1] &= 0xCF
            out.append(_raw(codec.frame_id, _with_crc(codec.frame_id, b)))
        elif extra < 0.18 and not layout.fd:  # the FD layout's sensor frame on the classical bus
            out.append(_msg(FdSensors(a, (0.0,) * 6, (0.0,) * 6, (0.0, 0.0, 9.8))))
        elif extra < 0.20 and layout.fd:  # a classical sensor frame on the FD bus
            out.append(_msg(MotorPosition(a, (0.0,) * 3)))
        spacing = rng.choice((1e-5, 1e-5, 2e-5, 1.5e-4))  # some cycles stretch past the sample timeout
        for j, m in enumerate(out):
            tj = t + j * spacing
            steps += [("poll", None, tj), ("feed", m, tj)]
        if rng.random() < 0.2:
            steps.append(("poll", None, t + rng.choice((3e-4, 6e-4, 9e-4))))
        history += out
        t += 1e-3
    return steps


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("layout", [CLASSICAL, FD], ids=["classical", "fd"])
def test_fuzzed_streams_are_identical_after_every_frame(layout: Layout, seed: int) -> None:
    samples, nat = run_both(layout, layout.joints, fuzzed(layout, seed), max_sync_gap=1 + seed % 3)
    e = nat.errors
    # the stream exercised what it is for (a generator that stopped faulting would make this pass vacuously)
    assert min(e.bad_crc, e.bad_length, e.unknown_id, e.late, e.missing, e.invalid, e.bad_flags, e.sync_rejected,
               e.cycle_jumps if seed % 3 else 1) > 0, e
    if not layout.fd:  # FD's one sensor frame closes its cycle: a second copy is late, never repeated
        assert e.repeated > 0 and e.abs_mismatch > 0 and nat.last_position_loss, e
    assert any(s.flags & SampleFlag.TIMEOUT for s in samples) and any(s.flags & SampleFlag.CYCLE_JUMP for s in samples)
    assert any(s.flags & SampleFlag.ROBOT_FAULT for s in samples)
    assert nat.last_sync_rejection.startswith("SYNC counter ")


def test_a_sync_gap_above_one_and_a_resync_run_are_identical() -> None:
    theta = np.array([0.3, -0.7, 1.1])
    ks = list(range(0, 30)) + list(range(32, 40)) + list(range(45, 50)) + list(range(7, 7 + RESYNC_RUN + 10))
    cycles = [classical_cycle(k, theta) for k in ks]
    samples, nat = run_both(CLASSICAL, 3, timed(cycles), max_sync_gap=3)
    # 29 -> 32: accepted, a jump; 39 -> 45..49: rejected (5); back to 7..26: rejected, the 20th of that
    # run followed forward (a jump too)
    assert nat.errors.cycle_jumps == 2 and nat.errors.sync_rejected == 5 + RESYNC_RUN
    cyc = [s.cycle for s in samples]
    assert cyc == sorted(cyc)


def random_payload_cycles(layout: Layout, seed: int, cycles: int = 300) -> list[Step]:
    """Each cycle's SYNC, then its frames with random payloads (every raw value of every signal, signed
    extremes, enum values outside their members, absolute frames for any joint and coarse value) under
    the cycle's alive counter and a good CRC: the values decoded and stored bit for bit."""
    rng = random.Random(seed)
    names = (["ROBOT_FD_SENSORS"] if layout.fd else ["ROBOT_MOTOR_POS", "ROBOT_JOINT_TORQUE", "ROBOT_ACCEL"])
    extra = ["ROBOT_STATUS"] + ([] if layout.fd else ["ROBOT_MOTOR_ABS"] * 2)
    steps: list[Step] = []
    u = [rng.randrange(-4_000_000, 4_000_000) for _ in range(3)]  # classical: the true micro-radians
    for k in range(cycles):
        t = 300.0 + k * 1e-3
        a = k % 16
        msgs = [_msg(Sync(a, k, rng.random() < 0.5, rng.random() < 0.5))]
        for name in names + rng.sample(extra, rng.randrange(len(extra) + 1)):
            codec = DB.codec(name)
            if name == "ROBOT_MOTOR_POS" and rng.random() < 0.8:
                # steps up to near W/2 (65536 urad), any low bits: unwrapped, referenced, checked and lost
                u = [max(-4_190_000, min(4_180_000, x + rng.randrange(-60_000, 60_000))) for x in u]
                msgs.append(_msg(MotorPosition(a, tuple(x * 1e-6 for x in u))))
                continue
            if name == "ROBOT_MOTOR_ABS" and rng.random() < 0.7:  # the true coarse value of a joint
                j = rng.randrange(1, 4)
                msgs.append(_msg(MotorAbsolute(a, j, (u[j - 1] >> 13) * COARSE_LSB_RAD)))
                continue
            b = bytearray(rng.randrange(256) for _ in range(codec.length))
            b[1] = (b[1] & 0xF0) | a  # AliveCounter: bits 8..11
            msgs.append(_raw(codec.frame_id, _with_crc(codec.frame_id, b), is_fd=codec.is_fd))
        rng.shuffle(msgs[1:])
        steps += [("feed", m, t + j * 1e-5) for j, m in enumerate(msgs)]
    return steps


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("layout", [CLASSICAL, FD], ids=["classical", "fd"])
def test_random_payloads_with_good_crcs_decode_and_assemble_identically(layout: Layout, seed: int) -> None:
    samples, nat = run_both(layout, layout.joints, random_payload_cycles(layout, seed))
    assert nat.errors.invalid > 0 and len(samples) == 300
    assert any(s.tau_j is not None and s.tau_j.min() < -1000 for s in samples)  # signed values came through
    if layout.fd:
        assert all(s.theta is not None for s in samples)
    else:
        assert nat.errors.abs_mismatch > 0 and sum(s.theta is not None for s in samples) > 50
        assert nat.last_position_loss


# ---- the comparison catches a deliberate difference ----------------------------------------------------

class _OneFlagMore(CycleAssembler):
    def _close(self, t_s: float) -> Sample:
        s = super()._close(t_s)
        if s.cycle == 37:
            s.flags |= SampleFlag.LATE_FRAME
        return s


class _OneUlpOff(CycleAssembler):
    def _close(self, t_s: float) -> Sample:
        s = super()._close(t_s)
        if s.cycle == 23 and s.tau_j is not None:
            s.tau_j = s.tau_j.copy()
            s.tau_j[1] = np.nextafter(s.tau_j[1], np.inf)
        return s


class _OneCountMore(CycleAssembler):
    def _close(self, t_s: float) -> Sample:
        if self.current is not None and self.current.cycle == 11:
            self.errors.missing += 1
        return super()._close(t_s)


@pytest.mark.parametrize("mutant", [_OneFlagMore, _OneUlpOff, _OneCountMore])
def test_the_comparison_catches_one_difference(mutant: type) -> None:
    theta = np.array([0.3, -0.7, 1.1])
    cycles = [classical_cycle(k, theta) for k in range(50)]
    run_both(CLASSICAL, 3, timed(cycles))  # the true reference: equal
    with pytest.raises(AssertionError):
        run_both(CLASSICAL, 3, timed(cycles), reference=mutant)


# ---- the interface the runtime and replay use -----------------------------------------------------------

def test_errors_are_a_frame_error_counts_the_runtime_can_count_into() -> None:
    nat = NativeCycleAssembler(DB, CLASSICAL, 3, TIMEOUT_S)
    nat.errors.foreign += 1
    nat.feed(_raw(0x123, b"\0" * 8), 0.0)
    assert nat.errors.total() == 2 and nat.errors.unknown_id == 1 and nat.errors.foreign == 1
    assert nat.poll(1.0) == [] and nat.current is None
    nat.feed(_msg(Sync(0, 0)), 1.0)
    assert (nat.current.cycle, nat.current.t_sync_s) == (0, 1.0)
    closed = nat.poll(1.0 + 2 * TIMEOUT_S)
    assert len(closed) == 1 and closed[0].flags & SampleFlag.TIMEOUT and nat.current is None
    nat.last_rejected_alive = 5
    nat.last_rejected_alive = None
    assert nat.last_rejected_alive is None


def test_ids_no_frame_can_have_are_unknown_on_both() -> None:
    steps: list[Step] = [("feed", _msg(Sync(0, 0)), 0.0)]
    for cid in (-1, (1 << 32) + SYNC_ID, 1 << 70, 0x1FFFFFFF):
        m = _msg(Sync(1, 1))
        m.arbitration_id = cid  # python-can checks nothing unless asked
        steps.append(("feed", m, 1e-5))
    _, nat = run_both(CLASSICAL, 3, steps)
    assert nat.errors.unknown_id == 4 and nat.current.cycle == 0


def test_a_layout_with_more_joints_than_its_frames_carry_is_refused() -> None:
    with pytest.raises(ValueError, match="joints"):
        NativeCycleAssembler(DB, CLASSICAL, 4, TIMEOUT_S)


def test_the_native_engine_s_gateway_uses_the_native_assembler_and_the_python_engine_the_reference() -> None:
    from pathlib import Path

    from gateway.config import load_gateway_config
    from gateway.runtime.gateway import Gateway

    gc = load_gateway_config(Path(__file__).resolve().parents[2] / "configs" / "gateway.yaml")
    for engine, cls in (("native", NativeCycleAssembler), ("python", CycleAssembler)):
        bus = can.Bus(interface="virtual", channel=f"native-asm-{engine}")
        try:
            gw = Gateway(replace(gc, engine=engine), bus, DB)
            assert type(gw.assembler) is cls
        finally:
            bus.shutdown()


# ---- the reference's behaviour tests, on the native class ---------------------------------------------------

def _behaviour_tests() -> list[Any]:
    import tests.safety.test_safety_bus as sb
    import tests.unit.test_wire as w

    names = {w: ["test_a_sweep_through_many_wraps_at_the_highest_allowed_speed_decodes_exactly",
                 "test_past_the_promised_speed_a_bridged_gap_aliases_and_the_absolute_frame_catches_it",
                 "test_a_corrupted_absolute_frame_is_detected_counted_and_persisting_loses_the_position",
                 "test_a_frame_whose_halves_contradict_is_counted_and_does_not_reference",
                 "test_at_start_up_no_theta_until_every_joint_is_referenced_and_a_late_absolute_frame_is_refused",
                 "test_the_start_up_burst_before_sync_0_gives_theta_in_cycle_0",
                 "test_an_absolute_frame_for_no_joint_is_refused_and_counted"],
             sb: ["test_a_forged_sync_jump_is_rejected_and_the_next_true_cycle_goes_on",
                  "test_a_duplicated_sync_does_not_open_a_second_cycle",
                  "test_a_restarted_robot_is_rejected_then_followed_forward",
                  "test_a_configured_gap_is_accepted_and_flagged",
                  "test_frames_with_flags_the_dbc_does_not_give_are_rejected"]}
    return [pytest.param(mod, name, id=f"{mod.__name__.rsplit('.', 1)[1]}::{name}") for mod, ns in names.items()
            for name in ns]


@pytest.mark.parametrize("module,name", _behaviour_tests())
def test_the_reference_s_behaviour_tests_pass_on_the_native_class(module: Any, name: str, monkeypatch) -> None:
    monkeypatch.setattr(module, "CycleAssembler", NativeCycleAssembler)
    fn = getattr(module, name)
    if "direction" in fn.__code__.co_varnames[:fn.__code__.co_argcount]:
        for direction in (1.0, -1.0):
            fn(direction)
    else:
        fn()


# ---- the MCAP / replay path ------------------------------------------------------------------------------

def test_a_recorded_run_with_faults_replays_the_same_through_either_assembler(tmp_path, monkeypatch) -> None:
    """A live run (native engine: the native assembler) with lost, corrupted and miscounted frames,
    replayed bit for bit; and the same replay with the reference assembler under the native engine
    gives the same estimates and commands."""
    from elastic_hil.app import run_in_process
    from gateway.replay import replay
    from tests.integration.test_gateway_runtime import _configs
    from virtual_robot.faults import Fault

    rc, gc = _configs()
    assert gc.engine == "native"
    rc = replace(rc, faults=(Fault("drop_frame", 30, 60, {"frame": "ROBOT_JOINT_TORQUE", "every": 3}),
                             Fault("corrupt_crc", 70, 75, {"frame": "ROBOT_MOTOR_POS"}),
                             Fault("bad_counter", 90, 93, {"frame": "ROBOT_ACCEL", "offset": 1})))
    run = run_in_process(rc, gc, 150, tmp_path / "f.mcap", channel="native-asm-replay")
    errors = dict(vars(run.gateway.assembler.errors))
    assert type(run.gateway.assembler) is NativeCycleAssembler and errors["bad_crc"] > 0 and errors["late"] > 0
    native = replay(tmp_path / "f.mcap", gc)
    assert native.engine == "native" and native.replayed == native.recorded and native.replayed
    assert native.replayed_commands == native.recorded_commands
    monkeypatch.setattr(native_assembler, "NativeCycleAssembler", CycleAssembler)  # what Gateway builds
    reference = replay(tmp_path / "f.mcap", gc)
    assert reference.replayed == native.replayed and reference.replayed_commands == native.replayed_commands
