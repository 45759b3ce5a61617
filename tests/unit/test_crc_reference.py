"""Our CRC-8 SAE J1850 against a well-kept library's (crccheck, installed with cantools).

The hot path keeps its own table-driven CRC: crccheck's Crc8SaeJ1850.calc costs ~20 us a frame
here against ~2 us for ours (measured: `python -m timeit`), and a cycle checks ~6 frames."""

from __future__ import annotations

import random

from crccheck.crc import Crc8SaeJ1850

from drivers.crc import crc8_j1850, frame_crc
from drivers.codec import FrameDatabase


def test_our_crc_equals_crccheck_on_random_data_and_every_contract_id() -> None:
    rng = random.Random(7)
    db = FrameDatabase()
    ids = sorted(db.codecs_by_id)
    for _ in range(3000):
        data = bytes(rng.randrange(256) for _ in range(rng.choice((3, 4, 7, 8, 16, 48, 64))))
        cid = rng.choice(ids)
        assert crc8_j1850(data) == Crc8SaeJ1850.calc(data)
        assert frame_crc(cid, data) == Crc8SaeJ1850.calc(bytes((cid & 0xFF, cid >> 8)) + data[1:])


def test_every_encoded_frame_carries_crccheck_s_crc_in_byte_0() -> None:
    from tests.unit.test_frames import GOLDEN  # the golden frames of the contract, both layouts

    db = FrameDatabase()
    for frame, _cid, _hex in GOLDEN:
        cid, data = db.encode(frame)
        assert data[0] == Crc8SaeJ1850.calc(bytes((cid & 0xFF, cid >> 8)) + bytes(data[1:]))
