"""Decoding arbitrary bytes never raises anything but the project's typed ``FrameError``."""

from __future__ import annotations

from hypothesis import given, settings, strategies as st

from drivers.errors import FrameError
from drivers.codec import FrameDatabase

DB = FrameDatabase()
KNOWN_IDS = sorted(DB.codecs_by_id)


@settings(max_examples=3000, deadline=None)
@given(can_id=st.one_of(st.sampled_from(KNOWN_IDS), st.integers(0, 0x1FFFFFFF)),
       data=st.binary(min_size=0, max_size=64), check_crc=st.booleans(), strict_length=st.booleans())
def test_decode_arbitrary_bytes_raises_only_frame_errors(can_id: int, data: bytes, check_crc: bool,
                                                         strict_length: bool) -> None:
    try:
        DB.decode(can_id, data, check_crc=check_crc, strict_length=strict_length)
    except FrameError:
        pass


@settings(max_examples=500, deadline=None)
@given(can_id=st.sampled_from(KNOWN_IDS), payload=st.data())
def test_right_length_bytes_with_valid_crc_decode_or_fail_typed(can_id: int, payload) -> None:
    from drivers.crc import frame_crc
    codec = DB.codecs_by_id[can_id]
    body = bytearray(payload.draw(st.binary(min_size=codec.length, max_size=codec.length)))
    body[0] = frame_crc(can_id, body)
    try:
        frame = DB.decode(can_id, bytes(body))
    except FrameError:
        return  # only enum fields may be out of range
    # a decoded frame re-encodes to the same bytes, except unused (reserved) bits
    _, again = DB.encode(frame)
    assert DB.decode(can_id, again) == frame
