"""The fast frame codec (drivers/fast_frames.py) against the reference (drivers/frames.py): the same
frames, the same bytes and the same errors, for every frame type of both layouts."""

from __future__ import annotations

import dataclasses
import math
import random

import pytest

from drivers.crc import frame_crc
from drivers.errors import CrcError, FrameError, FrameLengthError, SignalRangeError, UnknownFrameError
from drivers.fast_frames import FastFrames
from drivers.schedule import CLASSICAL, FD
from drivers.frames import FRAME_TYPES, _FIELD_SIGNALS
from drivers.codec import FrameDatabase
from tests.unit.test_frames import GOLDEN

DB = FrameDatabase()
FAST = FastFrames(DB)
CODECS = [DB.codecs_by_name[name] for name in FRAME_TYPES]


def _same(a: object, b: object) -> bool:
    """Equal and of the same type, element by element (0.0 and -0.0 or True and 1 are not the same)."""
    if isinstance(a, tuple) or isinstance(b, tuple):
        return type(a) is type(b) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return type(a) is type(b) and repr(a) == repr(b)


def _same_frame(a: object, b: object) -> bool:
    return type(a) is type(b) and all(_same(getattr(a, f), getattr(b, f)) for f in (x.name for x in dataclasses.fields(a)))


def _outcome(fn, *args):
    try:
        return "ok", fn(*args)
    except (FrameError, SignalRangeError) as exc:
        return "error", (type(exc), str(exc), getattr(exc, "can_id", None))


def _check_decode(can_id: int, data: bytes | bytearray) -> str:
    ref = _outcome(DB.decode, can_id, bytes(data))
    fast = _outcome(FAST.decode, can_id, bytearray(data))  # python-can hands a bytearray
    fast_b = _outcome(FAST.decode, can_id, bytes(data))
    for got in (fast, fast_b):
        assert got[0] == ref[0], (hex(can_id), data.hex(), ref, got)
        if ref[0] == "ok":
            assert _same_frame(got[1], ref[1]), (hex(can_id), data.hex(), ref[1], got[1])
        else:
            assert got[1] == ref[1], (hex(can_id), data.hex())
    return ref[0] if ref[0] == "ok" else ref[1][0].__name__


def _with_crc(can_id: int, body: bytearray) -> bytearray:
    body[0] = frame_crc(can_id, body)
    return body


def _signal_extremes(codec) -> list[tuple[str, int]]:
    """(signal, raw) at the raw range's ends, at the DBC range's ends and one step beyond them."""
    out = []
    for s in codec.signals:
        if s.name == "CRC":
            continue
        raws = {s.raw_min, s.raw_max, 0, 1, -1 if s.signed else 0}
        for phys in (s.minimum, s.maximum):
            r = int(round((phys - s.offset) / s.scale))
            raws |= {r - 1, r, r + 1}
        out += [(s.name, r) for r in sorted(raws) if s.raw_min <= r <= s.raw_max]
    return out


def test_the_reference_and_the_fast_path_cover_both_layouts_frame_by_frame() -> None:
    ids = {DB.codecs_by_name[n].frame_id for lay in (CLASSICAL, FD) for n in lay.all_frames()}
    assert ids == set(FAST.decoders) == set(DB.codecs_by_id)
    assert set(FAST.encoders) == set(FRAME_TYPES.values())


@pytest.mark.parametrize("frame, can_id, hexdata", GOLDEN, ids=[g[0].NAME for g in GOLDEN])
def test_golden_frames_decode_and_encode_identically(frame, can_id: int, hexdata: str) -> None:
    data = bytes.fromhex(hexdata)
    assert _check_decode(can_id, data) == "ok"
    assert FAST.encode(frame) == DB.encode(frame) == (can_id, data)
    assert _same_frame(FAST.decode(can_id, data), DB.decode(can_id, data))


@pytest.mark.parametrize("codec", CODECS, ids=[c.name for c in CODECS])
def test_random_payloads_decode_identically_valid_bad_crc_and_bad_length(codec) -> None:
    rng = random.Random(codec.frame_id)
    cid, n = codec.frame_id, codec.length
    seen: dict[str, int] = {}
    for _ in range(1500):  # every raw value of every signal at random, alive counters of any cycle among them
        body = _with_crc(cid, bytearray(rng.getrandbits(8) for _ in range(n)))
        what = _check_decode(cid, body)
        seen[what] = seen.get(what, 0) + 1
        bad = bytearray(body)  # a flipped bit anywhere: CrcError
        bit = rng.randrange(8 * n)
        bad[bit // 8] ^= 1 << (bit % 8)
        assert _check_decode(cid, bad) == "CrcError"
        wrong = bytearray(body)  # the CRC of another ID: a frame under the wrong ID fails
        wrong[0] = frame_crc(cid ^ 1, wrong)
        if wrong[0] != body[0]:
            assert _check_decode(cid, wrong) == "CrcError"
    for length in range(0, 65):  # every wrong length, with a CRC right for its bytes
        if length != n:
            body = bytearray(rng.getrandbits(8) for _ in range(length))
            if length:
                body = _with_crc(cid, body)
            assert _check_decode(cid, body) == "FrameLengthError"
    assert seen.get("ok", 0) > 0, seen
    for sname, raw in _signal_extremes(codec):  # each signal at and beyond its ranges, the rest random
        s = codec.signal(sname)
        for _ in range(5):
            word = int.from_bytes(bytes(rng.getrandbits(8) for _ in range(n)), "little")
            mask = (1 << s.length_bits) - 1
            word = (word & ~(mask << s.start_bit)) | ((raw & mask) << s.start_bit)
            _check_decode(cid, _with_crc(cid, bytearray(word.to_bytes(n, "little"))))


def test_enum_values_outside_their_members_are_the_reference_s_invalid_field_errors() -> None:
    status = DB.codecs_by_name["ROBOT_STATUS"]
    for mode_raw in range(16):
        body = bytearray(3)
        body[1] = mode_raw << 4
        what = _check_decode(status.frame_id, _with_crc(status.frame_id, body))
        assert what == ("ok" if mode_raw <= 5 else "FrameError")
    ab = DB.codecs_by_name["ROBOT_MOTOR_ABS"]
    body = _with_crc(ab.frame_id, bytearray(3))  # joint 0
    assert _check_decode(ab.frame_id, body) == "FrameError"


def test_unknown_ids_are_the_reference_s_unknown_frame_errors() -> None:
    for cid in (0x000, 0x081, 0x7FF, 0x1FFFFFFF):
        with pytest.raises(UnknownFrameError):
            FAST.decode(cid, b"\x00" * 8)
        assert _check_decode(cid, b"\x00" * 8) == "UnknownFrameError"


def _random_value(rng: random.Random, s) -> float:
    pick = rng.random()
    if pick < 0.05:
        return rng.choice([math.nan, math.inf, -math.inf])
    if pick < 0.2:  # beyond the range: saturates on the reference's slow path
        return rng.choice([s.minimum, s.maximum]) + rng.choice([-1, 1]) * rng.uniform(0, 3) * abs(s.maximum - s.minimum)
    if pick < 0.3:
        return rng.choice([s.minimum, s.maximum, 0.0, -0.0, s.scale, -s.scale])
    return rng.uniform(s.minimum, s.maximum)


@pytest.mark.parametrize("name", list(FRAME_TYPES))
def test_random_frames_encode_to_the_same_bytes_or_the_same_error(name: str) -> None:
    cls = FRAME_TYPES[name]
    codec = DB.codecs_by_name[name]
    rng = random.Random(name)
    golden = next(g[0] for g in GOLDEN if g[0].NAME == name)
    for _ in range(1500):
        kwargs = {"alive": rng.choice([rng.randrange(16), rng.randrange(-100, 100), 65535])}
        for fname, sig in _FIELD_SIGNALS[cls].items():
            if isinstance(sig, tuple):
                size = len(sig) if rng.random() > 0.02 else len(sig) + rng.choice([-1, 1])
                kwargs[fname] = tuple(_random_value(rng, codec.signal(sig[min(i, len(sig) - 1)])) for i in range(size))
            else:
                current = getattr(golden, fname)
                kwargs[fname] = type(current)(rng.choice(list(type(current)))) if hasattr(type(current), "__members__") \
                    else (rng.random() < 0.5 if isinstance(current, bool) else
                          rng.randint(1, 3) if fname == "joint" else _random_value(rng, codec.signal(sig)))
        frame = cls(**kwargs)
        ref = _outcome(DB.encode, frame)
        fast = _outcome(FAST.encode, frame)
        assert fast[0] == ref[0], (frame, ref, fast)
        assert fast[1] == ref[1], frame
        packed = _outcome(FAST.packers[cls], *(getattr(frame, f.name) for f in dataclasses.fields(frame)))
        assert packed == ref, frame


def test_the_torque_command_at_the_limits_and_numpy_floats_encode_identically() -> None:
    import numpy as np

    from drivers.frames import FdTorqueCommand, TorqueCommand

    for cls, n in ((TorqueCommand, 3), (FdTorqueCommand, 6)):
        s = DB.codecs_by_name[cls.NAME].signal("TauCmd1")
        for v in (s.minimum, s.maximum, s.minimum - s.scale / 2, s.maximum + s.scale / 2, 0.5 * s.scale, -0.0):
            for tau in ((v,) * n, tuple(np.full(n, v)), tuple(np.full(n, v).tolist())):
                for enable in (True, False, np.bool_(True), 1):
                    frame = cls(7, tau, enable)
                    assert FAST.encode(frame) == DB.encode(frame), (cls.NAME, v, enable)


def test_one_codec_per_database_freed_with_it() -> None:
    import gc
    import weakref

    db = FrameDatabase()
    fast = FastFrames.of(db)
    assert FastFrames.of(db) is fast and FastFrames.of(DB) is not fast
    ref = weakref.ref(db)
    del db, fast
    gc.collect()
    assert ref() is None  # a gateway made and dropped (tests make thousands) leaves nothing behind


def _native_packers() -> FastFrames:
    """The codec with drivers._native's FramePacker: .ci/setup builds it (README), so missing is a failure."""
    assert FAST.native, "drivers._native not built: run .ci/setup"
    return FAST


def _tie(rng: random.Random, s) -> float:
    """A value whose (v - offset) / scale is (about) k + 0.5: where round-half-to-even decides."""
    k = rng.randint(int(s.raw_min), int(s.raw_max) - 1) if s.raw_max > s.raw_min else 0
    return (k + 0.5) * s.scale + s.offset


def _any_value(rng: random.Random, s, in_tuple: bool) -> object:
    """What a sender might hand a packer, and some things it should not."""
    pick = rng.random()
    if pick < 0.15:
        return _tie(rng, s)
    if pick < 0.25:
        v = rng.randint(int(s.minimum) - 2, int(s.maximum) + 2) if abs(s.maximum) < 1e9 else rng.randint(-5, 5)
        return v  # an int where a float is usual (and beyond the range at the ends)
    if pick < 0.30:
        return rng.random() < 0.5  # a bool
    if pick < 0.34:
        import numpy as np

        return np.float64(rng.uniform(s.minimum, s.maximum))  # a float subclass: the generated path's
    if pick < 0.36:
        return rng.choice([2 ** 70, -(2 ** 70), 2 ** 53 + 1, "1.5", None])
    return _random_value(rng, s)


@pytest.mark.parametrize("name", list(FRAME_TYPES))
def test_the_native_packer_gives_the_generated_packer_s_bytes_or_its_error(name: str) -> None:
    """drivers/native/frame_pack.cpp against the generated pack_<NAME>: the same (CAN ID, data) or the same
    exception (type and words), over tuples and lists, ints, bools, ties, -0.0, NaN, out of range, wrong
    lengths, numpy floats and things no sender gives."""
    fast = _native_packers()
    cls = FRAME_TYPES[name]
    codec = DB.codecs_by_name[name]
    native, python = fast.packers[cls], fast.python_packers[cls]
    assert native is not python
    rng = random.Random("native " + name)

    def outcome(fn, *args):
        try:
            return "ok", fn(*args)
        except Exception as exc:  # noqa: BLE001 (compared, type and words)
            return "error", (type(exc), str(exc))

    for _ in range(3000):
        args: list[object] = [rng.choice([rng.randrange(16), rng.randrange(-100, 100), 65535, 2 ** 64, 3.0])]
        for sig in _FIELD_SIGNALS[cls].values():
            if isinstance(sig, tuple):
                size = len(sig) if rng.random() > 0.02 else len(sig) + rng.choice([-1, 1])
                items = [_any_value(rng, codec.signal(sig[min(i, len(sig) - 1)]), True) for i in range(size)]
                args.append(tuple(items) if rng.random() < 0.8 else items)
            else:
                args.append(_any_value(rng, codec.signal(sig), False))
        assert outcome(native, *args) == outcome(python, *args), (name, args)


def test_the_native_packer_takes_the_senders_arguments_itself_and_hands_the_rest_on() -> None:
    """The fast path is exercised (the bytes compared above are the C code's, not the fallback's): the
    arguments the robot and the gateway send never reach the fallback; an enum, NaN or a numpy float do."""
    from drivers.fast_frames import _native_packer
    from drivers.frames import RobotFault, RobotMode, RobotStatus, Sync, TorqueCommand, WatchdogState

    _native_packers()
    calls: list[tuple] = []

    def packer(cls):
        python = FAST.python_packers[cls]

        def fallback(*args):
            calls.append(args)
            return python(*args)
        return _native_packer(DB.codecs_by_name[cls.NAME], cls, fallback)

    sync, cmd, status = packer(Sync), packer(TorqueCommand), packer(RobotStatus)
    assert sync(5, 1234, True, False) == FAST.python_packers[Sync](5, 1234, True, False)
    assert cmd(21, (1.0, -2.5, 0.0), True) == FAST.python_packers[TorqueCommand](21, (1.0, -2.5, 0.0), True)
    assert cmd(3, [0.125, -0.0, 40], False) == FAST.python_packers[TorqueCommand](3, [0.125, -0.0, 40], False)
    assert calls == []
    status(1, RobotMode.READY, RobotFault(0), WatchdogState.ARMED)
    with pytest.raises(SignalRangeError):  # the reference's word for it, through the fallback
        cmd(3, (math.nan, 0.0, 0.0), True)
    import numpy as np

    cmd(3, (np.float64(1.0), 0.0, 0.0), True)
    assert len(calls) == 3
