"""CRC-8 SAE J1850 (AUTOSAR E2E profile 1 flavour) protecting every frame of the contract."""

from __future__ import annotations

CRC8_POLY = 0x1D
CRC8_INIT = 0xFF
CRC8_XOROUT = 0xFF


def _make_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_TABLE = _make_table(CRC8_POLY)


def crc8_j1850(data: bytes | bytearray | memoryview, init: int = CRC8_INIT) -> int:
    """CRC-8 SAE J1850: poly 0x1D, init 0xFF, no reflection, final xor 0xFF (check 0x4B)."""
    crc = init
    table = _TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ CRC8_XOROUT


def frame_crc(can_id: int, data: bytes | bytearray | memoryview) -> int:
    """CRC over the CAN ID (2 bytes, little endian: the 'data ID') and data bytes 1..n-1.

    Including the ID means a frame that arrives under the wrong ID fails the check.
    """
    crc = CRC8_INIT
    table = _TABLE
    for byte in (can_id & 0xFF, (can_id >> 8) & 0xFF):
        crc = table[crc ^ byte]
    for byte in memoryview(data)[1:]:
        crc = table[crc ^ byte]
    return crc ^ CRC8_XOROUT
