"""The bus I/O fast path: per-frame recv/send in native code on the socket python-can opened.

python-can keeps opening the bus, its configuration, its filters and its error handling; on the two
interfaces whose socket format is fixed (SocketCAN's CAN_RAW, python-can's udp_multicast) the
per-frame work goes to ``drivers._native`` (drivers/native/bus_io.cpp): one ppoll + recvmsg with the
GIL released, the frame parsed and a real ``can.Message`` filled in C, python-can's filters applied
there (BusABC._matches_filters on udp_multicast; SocketCAN's are the kernel's), and a send that packs
the frame without a Message (``FastIOBus.send_frame``: what TxMessages hands over).

Why a real can.Message and not a lighter type: every consumer (the assembler, the MCAP and CAN logs,
the robot's decoder) reads it as python-can gives it, and filling its 12 slots in C costs less than
the parse (bench_recv_path: the fast recv against python-can's, in one run).

What stays python-can's: a udp datagram that is not exactly the map python-can packs goes through its
own ``unpack_message`` (which raises CanOperationError where it must), sends with a timeout or of a
Message with unusual field types go through the bus's own ``send``, and everything else (shutdown,
filters, state, fileno, periodic sends) is the wrapped bus's.
"""

from __future__ import annotations

import socket
import time
from typing import Any, Iterable

import can

try:
    from drivers import _native
except ImportError as exc:  # the extension was not built (a plain checkout without .ci/setup)
    _native = None
    NATIVE_MISSING = f"drivers._native not built ({exc}); run .ci/setup"
else:
    _native.init(can.Message, can.CanOperationError, can.CanTimeoutError)
    NATIVE_MISSING = ""

FAST_IO_MODES = ("auto", "off")


class _ShutDown:
    """The native I/O of a bus that was shut down: its descriptor number may already be another socket's."""

    def _closed(self, *_: Any) -> Any:
        raise can.CanOperationError("the bus was shut down")

    recv = send_frame = send_message = set_filters = _closed


def _native_filters(filters: Iterable[dict] | None) -> list[tuple[int, int, int]] | None:
    """python-can's filter dicts as (can_id, can_mask, extended: 1, 0 or -1 where the key is absent)."""
    if filters is None:
        return None
    return [(int(f["can_id"]), int(f["can_mask"]), int(bool(f["extended"])) if "extended" in f else -1)
            for f in filters]


class FastIOBus(can.BusABC):
    """A python-can bus whose per-frame recv/send run natively; everything else is the wrapped bus."""

    def __init__(self, inner: can.BusABC, io: Any, kind: str) -> None:
        # not BusABC.__init__: its set_filters(None) would clear the filters the wrapped bus has
        self._inner = inner
        self.io = io
        self.kind = kind  # "socketcan" or "udp_multicast"
        self._periodic_tasks = []
        self._can_protocol = inner._can_protocol
        self.channel_info = f"{inner.channel_info} (fast I/O)"
        self._sync_filters()
        self._is_shutdown = False

    # ---- the fast path ---------------------------------------------------------------------------
    def recv(self, timeout: float | None = None) -> can.Message | None:
        """BusABC.recv: a Message that passes the filters, or None when ``timeout`` s passed."""
        start = time.monotonic()
        left = -1.0 if timeout is None else max(timeout, 0.0)
        while True:
            got = self.io.recv(left)
            if type(got) is not tuple:
                return got
            msg = self._unpack(*got)  # a datagram not of python-can's shape: its own unpack judges it
            if msg is not None and self._inner._matches_filters(msg):
                return msg
            if timeout is not None:
                left = timeout - (time.monotonic() - start)
                if left <= 0:
                    return None

    def _unpack(self, datagram: bytes, timestamp: float) -> can.Message | None:
        """UdpMulticastBus._recv_internal's unpack, as it is (python-can 4.6.1)."""
        from can.interfaces.udp_multicast.utils import unpack_message
        try:
            msg = unpack_message(datagram, replace={"timestamp": timestamp}, check=True)
        except Exception as exc:
            raise can.CanOperationError("could not unpack received message") from exc
        if self._can_protocol is not can.CanProtocol.CAN_FD and msg.is_fd:
            return None
        return msg

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if timeout is not None or not self.io.send_message(msg):
            self._inner.send(msg, timeout)  # a send timeout, or fields python-can packs its own way

    def send_frame(self, cid: int, data: bytes, is_fd: bool) -> None:
        """Send an 11-bit frame (FD with bit-rate switch where ``is_fd``) without a can.Message."""
        self.io.send_frame(cid, data, is_fd)

    # ---- everything else is the wrapped bus's ----------------------------------------------------
    def _sync_filters(self) -> None:
        inner = self._inner
        if self.kind == "socketcan" and getattr(inner, "_is_filtered", False):
            self.io.set_filters(None)  # the kernel filters: python-can matches nothing more itself
        else:
            self.io.set_filters(_native_filters(inner._filters))

    def set_filters(self, filters: can.typechecking.CanFilters | None = None) -> None:
        self._inner.set_filters(filters)
        self._sync_filters()

    @property
    def filters(self) -> can.typechecking.CanFilters | None:
        return self._inner.filters

    @filters.setter
    def filters(self, filters: can.typechecking.CanFilters | None) -> None:
        self.set_filters(filters)

    @property
    def state(self) -> can.BusState:
        return self._inner.state

    @state.setter
    def state(self, new_state: can.BusState) -> None:
        self._inner.state = new_state

    def fileno(self) -> int:
        return self._inner.fileno()

    def flush_tx_buffer(self) -> None:
        self._inner.flush_tx_buffer()

    def send_periodic(self, *args: Any, **kwargs: Any) -> Any:
        return self._inner.send_periodic(*args, **kwargs)

    def stop_all_periodic_tasks(self, remove_tasks: bool = True) -> None:
        self._inner.stop_all_periodic_tasks(remove_tasks)

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        self._is_shutdown = True
        self.io = _ShutDown()
        self._inner.shutdown()

    def __getattr__(self, name: str) -> Any:  # socket, _multicast, channel, ...: the wrapped bus's
        if name == "_inner":
            raise AttributeError(name)
        return getattr(self._inner, name)


def fast_io_bus(bus: can.BusABC, mode: str = "auto") -> tuple[can.BusABC, str]:
    """``bus`` on the native fast path, or ``bus`` itself and why not (one line).

    ``mode``: ``auto`` (where the interface's socket is one this module reads) or ``off``."""
    if mode == "off":
        return bus, "fast I/O off (bus.fast_io: off)"
    if isinstance(bus, FastIOBus):
        return bus, ""
    t = type(bus)
    name = f"{t.__module__}.{t.__qualname__}"
    if name == "can.interfaces.socketcan.socketcan.SocketcanBus":
        sock = getattr(bus, "socket", None)
        if not isinstance(sock, socket.socket) or not getattr(bus, "channel", ""):
            # channel "" is python-can's any-interface socket: frames name their interface, sends need one
            return bus, "fast I/O: a SocketCAN bus bound to every interface (channel '') stays python-can's"
        if NATIVE_MISSING:
            return bus, f"fast I/O unavailable: {NATIVE_MISSING}"
        return FastIOBus(bus, _native.SocketcanIO(sock.fileno(), bus.channel), "socketcan"), ""
    if name == "can.interfaces.udp_multicast.bus.UdpMulticastBus":
        mc = getattr(bus, "_multicast", None)
        sock = getattr(mc, "_socket", None)
        if not isinstance(sock, socket.socket) or sock.type != socket.SOCK_DGRAM:
            return bus, "fast I/O: udp_multicast without its UDP socket stays python-can's"
        if mc.max_buffer != 4096:
            return bus, f"fast I/O: udp_multicast with max_buffer {mc.max_buffer} stays python-can's"
        if NATIVE_MISSING:
            return bus, f"fast I/O unavailable: {NATIVE_MISSING}"
        fd_enabled = bus._can_protocol is can.CanProtocol.CAN_FD
        try:
            io = _native.UdpMulticastIO(sock.fileno(), fd_enabled, mc.group, mc.port, bool(mc.timestamp_nanosecond))
        except ValueError as exc:  # a group given by name: python-can's sendto resolves it, we do not
            return bus, f"fast I/O: udp_multicast {exc}: stays python-can's"
        return FastIOBus(bus, io, "udp_multicast"), ""
    return bus, f"fast I/O: interface {name} stays python-can's (only socketcan and udp_multicast have one)"


def io_name(bus: object) -> str:
    """Which I/O a bus uses, for reports: 'fast I/O (udp_multicast)' or 'python-can'."""
    return f"fast I/O ({bus.kind})" if isinstance(bus, FastIOBus) else "python-can"
