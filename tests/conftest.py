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


def folded_pose(desc):
    """The pose (0, -pi/2, q3) that puts the accelerometer nearest axis 1 (De Luca et al. Fig. 2):
    sigma_min(T_A) -> 0 there, the singular case of (11)."""
    import numpy as np
    import pinocchio as pin

    data = desc.model.createData()
    best = None
    for q3 in np.linspace(0.0, 2.6, 261):
        q = np.array([0.0, -1.5708, q3])
        pin.framesForwardKinematics(desc.model, data, q)
        r = np.linalg.norm(data.oMf[desc.accel_frame_id].translation[:2])
        best = (r, q) if best is None or r < best[0] else best
    return best[1]
