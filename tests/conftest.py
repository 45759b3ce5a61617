"""Shared fixtures: the frame database, and helpers to know whether SocketCAN exists here."""

from __future__ import annotations

import socket

import pytest

from drivers.codec import FrameDatabase


def has_socketcan(channel: str = "vcan0") -> bool:
    """True where AF_CAN exists and ``channel`` can be bound (a real Linux box or the QEMU guest)."""
    if not hasattr(socket, "AF_CAN"):
        return False
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError:
        return False
    try:
        s.bind((channel,))
        return True
    except OSError:
        return False
    finally:
        s.close()


@pytest.fixture(scope="session")
def db() -> FrameDatabase:
    return FrameDatabase()
