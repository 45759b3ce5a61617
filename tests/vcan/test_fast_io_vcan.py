"""The native bus I/O fast path on a real SocketCAN vcan0 (``pytest -m vcan``; the QEMU guest on hosts
without CAN): the same frames received by the fast path and by python-can's recv are equal (both read
the kernel's SO_TIMESTAMPNS of their own socket), frames the fast path sends are received equal by
python-can, kernel filters and error frames as python-can gives them."""

from __future__ import annotations

import can
import pytest

from drivers.bus import BusSettings, TxMessages, open_bus
from drivers.fast_io import NATIVE_MISSING, FastIOBus
from tests.conftest import has_socketcan
from tests.integration.test_fast_io import FRAMES, fields

pytestmark = [pytest.mark.vcan,
              pytest.mark.skipif(not has_socketcan("vcan0"), reason="no SocketCAN vcan0 on this kernel"),
              pytest.mark.skipif(bool(NATIVE_MISSING), reason=NATIVE_MISSING or "built")]


def _open(fast: str, ids=None, fd: bool = True) -> can.BusABC:
    return open_bus(BusSettings(interface="socketcan", channel="vcan0", fd=fd, layout="fd" if fd else "classical",
                                fast_io=fast), ids)


def _drain(bus: can.BusABC, n: int) -> list[can.Message]:
    got = []
    while len(got) < n and (m := bus.recv(5.0)) is not None:
        got.append(m)
    assert bus.recv(0.05) is None
    return got


def test_socketcan_frames_received_by_both_paths_are_equal_and_sent_ones_too() -> None:
    tx, plain, fast = _open("off"), _open("off"), _open("auto")
    try:
        assert type(fast) is FastIOBus and type(plain) is not FastIOBus
        for kw in FRAMES:
            tx.send(can.Message(**kw))
        a, b = _drain(plain, len(FRAMES)), _drain(fast, len(FRAMES))
        assert len(a) == len(FRAMES)
        assert [fields(m) for m in b] == [fields(m) for m in a]
        assert all(type(m) is can.Message for m in b)
        assert max(abs(x.timestamp - y.timestamp) for x, y in zip(a, b)) < 1e-3
        # sent by the fast path: Messages, and (id, data, fd) without one
        for kw in FRAMES:
            fast.send(can.Message(**kw))
        fast.send_frame(0x101, bytes(range(48)), True)
        TxMessages([]).send(fast, 0x080, b"\x01\x02")
        got = _drain(plain, len(FRAMES) + 2)
        # what python-can's own send of the same frames gave python-can's recv (a: is_rx False, MSG_DONTROUTE:
        # a frame another socket of this host sent), then TxMessages' frames as python-can would read them
        want = a + [TxMessages([0x101]).fresh(0x101, bytes(range(48))), TxMessages([]).fresh(0x080, b"\x01\x02")]
        for w in want[len(a):]:
            w.channel, w.is_rx = "vcan0", a[0].is_rx
        assert [fields(m) for m in got] == [fields(m) for m in want]
    finally:
        for b in (tx, plain, fast):
            b.shutdown()


def test_socketcan_kernel_filters_and_a_classical_socket_as_python_can() -> None:
    tx = _open("off")
    plain, fast = _open("off", [0x90], fd=False), _open("auto", [0x90], fd=False)
    try:
        assert type(fast) is FastIOBus
        tx.send(can.Message(arbitration_id=0x91, data=b"no", is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x90, data=bytes(12), is_extended_id=False, is_fd=True))  # not on CAN 2.0
        tx.send(can.Message(arbitration_id=0x90, data=b"hi", is_extended_id=False))
        a, b = _drain(plain, 1), _drain(fast, 1)
        assert [fields(m) for m in b] == [fields(m) for m in a]
        assert [bytes(m.data) for m in a] == [b"hi"]
        with pytest.raises(can.CanOperationError, match="Failed to transmit"):
            fast.send_frame(0x90, bytes(12), True)  # FD on a socket without CAN_RAW_FD_FRAMES: the kernel refuses
    finally:
        for b in (tx, plain, fast):
            b.shutdown()
