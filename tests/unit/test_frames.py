"""The bus contract: golden byte tables, range ends and saturation, CRC and alive counters."""

from __future__ import annotations

import pytest

from drivers.crc import crc8_j1850, frame_crc
from drivers.errors import CrcError, FrameError, FrameLengthError, SignalRangeError, UnknownFrameError, CounterError
from drivers.frames import (
    Accel, FdSensors, FdTorqueCommand, GatewayState, Heartbeat, JointTorque, MotorAbsolute, MotorPosition, RobotFault, RobotMode, RobotStatus, Sync, TorqueCommand, WatchdogState, FRAME_TYPES,
)
from drivers.counters import AliveCounterMonitor, CounterStatus
from drivers.codec import FrameDatabase
from drivers.schedule import CLASSICAL, FD

# values -> bytes, computed once and checked by hand for Sync and JointTorque (see comments) and
# against cantools' own encoder for all: a change of layout must be a conscious change here.
GOLDEN = [
    # cycle 12345 = 0x3039 little endian in bytes 2-3, alive 5 in byte 1
    (Sync(alive=5, cycle=12345), 0x080, "27053930"),
    # positions modulo 0.131072 rad at 1e-6 rad, unsigned: Theta1 = 12345 = 0x3039 from bit 12: byte 1 =
    # 0x97 (alive 7, then the low nibble 9), byte 2 = 0x03; Theta3 = 131071, the top of the wrap
    (MotorPosition(alive=7, theta_rad=(0.012345, 0.1, 0.131071)), 0x0A0, "b3970303d4f0ff7f"),
    # TauJ1 = 100.25 / 0.25 = 401 = 0x191 from bit 12: byte 1 = 0x1F (alive 15), byte 2 = 0x19
    (JointTorque(alive=15, tau_j_nm=(100.25, -512.5, 0.0)), 0x0A1, "6b1f19f8df0000"),
    (Accel(alive=0, acc_mps2=(0.0048, -9.8112, 39.0)), 0x0A2, "20100010e0bd1f"),
    (TorqueCommand(alive=9, tau_m_nm=(250.0, -1000.0, 2047.75), enable=True), 0x090, "27893e80c1ff5f"),
    (FdSensors(alive=3, theta_rad=(0.1, -0.2, 1.5, -3.0, 100.0, -2000.0),
               tau_j_nm=(1.0, -2.0, 300.5, -3276.8, 0.0, 3276.7), acc_mps2=(1.2, -9.8004, 39.3)), 0x0A8,
     "cb03a0860100c0f2fcff60e316004039d2ff00e1f505006cca880a00ecffbd0b00800000ff7fe80319e0ee7f00000000"),
    (FdTorqueCommand(alive=1, tau_m_nm=(1.0, 2.0, -3.0, 1000.0, -2000.0, 0.1), enable=False), 0x098,
     "1d010a001400e2ff1027e0b101000000"),
    (RobotStatus(alive=2, mode=RobotMode.WATCHDOG_TRIPPED, faults=RobotFault.CMD_TIMEOUT | RobotFault.OVERRUN,
                 watchdog=WatchdogState.TRIPPED), 0x0B0, "ac3291"),
    (Heartbeat(alive=4, state=GatewayState.ACTIVE, rearm=True, estop=False), 0x0B1, "1a1401"),
    # joint 2 (bits 12-13), ThetaCoarse = -1.253376 / 0.008192 = -153 (10 bits signed) from bit 14
    (MotorAbsolute(alive=12, joint=2, theta_coarse_rad=-1.253376), 0x0A3, "b0ecd9"),
]


def _close(a, b, tol):
    if isinstance(a, tuple):
        return all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))
    return a == b


@pytest.mark.parametrize("frame, can_id, hexdata", GOLDEN, ids=[g[0].NAME for g in GOLDEN])
def test_golden_bytes_both_ways(db: FrameDatabase, frame, can_id: int, hexdata: str) -> None:
    cid, data = db.encode(frame)
    assert cid == can_id
    assert data.hex() == hexdata
    back = db.decode(can_id, bytes.fromhex(hexdata))
    assert type(back) is type(frame)
    for name in frame.__dataclass_fields__:
        assert _close(getattr(back, name), getattr(frame, name), 1e-9), name


def test_golden_table_covers_every_frame_of_the_database(db: FrameDatabase) -> None:
    assert {g[0].NAME for g in GOLDEN} == set(FRAME_TYPES) == set(db.codecs_by_name)


@pytest.mark.parametrize("frame, can_id, hexdata", GOLDEN, ids=[g[0].NAME for g in GOLDEN])
def test_our_codec_agrees_with_cantools(db: FrameDatabase, frame, can_id: int, hexdata: str) -> None:
    data = bytes.fromhex(hexdata)
    ours = db.codec(frame.NAME).unpack(data)
    theirs = db.db.decode_message(can_id, data, decode_choices=False)
    for k, v in ours.items():
        assert theirs[k] == pytest.approx(v, abs=1e-12), k
    assert db.db.encode_message(can_id, theirs) == data


def test_range_ends_round_trip_exactly(db: FrameDatabase) -> None:
    c = db.codec("GW_TORQUE_CMD").signal("TauCmd1")
    assert (c.minimum, c.maximum) == (-2048.0, 2047.75)
    for v in (c.minimum, c.maximum, 0.0, c.scale, -c.scale):
        frame = TorqueCommand(0, (v, v, v), False)
        assert db.decode(*db.encode(frame)).tau_m_nm == (v, v, v)


def test_out_of_range_saturates_and_is_reported(db: FrameDatabase) -> None:
    frame = JointTorque(1, (3000.0, -3000.0, 0.0))
    data, saturated = db.encode_checked(frame)
    assert saturated == ("TauJ1", "TauJ2")
    back = db.decode(0x0A1, data)
    assert back.tau_j_nm == (2047.75, -2048.0, 0.0)
    with pytest.raises(SignalRangeError, match="TauJ1"):
        db.encode(frame, saturate=False)
    with pytest.raises(SignalRangeError, match="NaN"):
        db.encode(MotorPosition(1, (float("nan"), 0.0, 0.0)))


def test_resolution_is_the_scale(db: FrameDatabase) -> None:
    # a value half an LSB off rounds to the nearest step
    back = db.decode(*db.encode(Accel(0, (0.0048 * 10 + 0.0024 * 0.99, 0.0, 0.0))))
    assert back.acc_mps2[0] == pytest.approx(0.048)


def test_crc8_j1850_check_value() -> None:
    # the catalogued check value of CRC-8/SAE-J1850 for b"123456789"
    assert crc8_j1850(b"123456789") == 0x4B


def test_every_single_bit_flip_is_detected(db: FrameDatabase) -> None:
    for frame, can_id, hexdata in GOLDEN:
        data = bytes.fromhex(hexdata)
        for bit in range(8 * len(data)):
            bad = bytearray(data)
            bad[bit // 8] ^= 1 << (bit % 8)
            with pytest.raises(CrcError):
                db.decode(can_id, bytes(bad))


def test_crc_covers_the_id(db: FrameDatabase) -> None:
    # JointTorque bytes sent under the accelerometer's ID (same length) fail the CRC
    data = bytes.fromhex(GOLDEN[2][2])
    assert frame_crc(0x0A2, data) != data[0]
    with pytest.raises(CrcError):
        db.decode(0x0A2, data)


def test_wrong_length_and_unknown_id_are_typed(db: FrameDatabase) -> None:
    with pytest.raises(FrameLengthError, match="length 3, expected 4"):
        db.decode(0x080, b"\x00\x01\x02")
    with pytest.raises(UnknownFrameError, match="0x7FF"):
        db.decode(0x7FF, b"")
    # FD frames padded beyond the DBC length are accepted only when asked
    cid, data = db.encode(FdTorqueCommand(0, (0.0,) * 6, False))
    with pytest.raises(FrameLengthError):
        db.decode(cid, data + bytes(4))
    assert db.decode(cid, data + bytes(4), strict_length=False).enable is False


def test_invalid_enum_value_is_a_frame_error(db: FrameDatabase) -> None:
    codec = db.codec("ROBOT_STATUS")
    data = bytearray(3)
    data[1] = 9 << 4  # Mode 9: no such mode (the DBC allows 0..5)
    data[0] = frame_crc(codec.frame_id, data)
    with pytest.raises(FrameError, match="invalid field value"):
        db.decode(codec.frame_id, data)


def test_alive_counter_ok_repeat_jump_and_wrap() -> None:
    mon = AliveCounterMonitor()
    assert mon.check(0x0A0, 14).status is CounterStatus.FIRST
    assert mon.check(0x0A0, 15).status is CounterStatus.OK
    assert mon.check(0x0A0, 0).status is CounterStatus.OK  # wraps mod 16
    assert mon.check(0x0A0, 0).status is CounterStatus.REPEATED
    jump = mon.check(0x0A0, 3)
    assert (jump.status, jump.lost) == (CounterStatus.JUMP, 2)
    with pytest.raises(CounterError, match="0x0A0"):
        mon.check(0x0A0, 3, strict=True)
    assert mon.check(0x0A1, 3).status is CounterStatus.FIRST  # per ID


def test_layouts_name_only_frames_of_the_database(db: FrameDatabase) -> None:
    for layout in (CLASSICAL, FD):
        for name in layout.all_frames():
            assert db.codec(name).is_fd == (name in ("ROBOT_FD_SENSORS", "GW_FD_TORQUE_CMD"))
    accel_signals = [s.name for s in db.codec("ROBOT_ACCEL").signals if s.name.startswith("Acc")]
    assert accel_signals == ["AccX", "AccY", "AccZ"]  # the KUKA setup's three extra signals
