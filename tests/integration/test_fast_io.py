"""The native bus I/O fast path (drivers.fast_io, drivers/native/bus_io.cpp) against python-can's own.

Wire format: what the native side packs is byte for byte what python-can packs (udp_multicast's msgpack,
SocketCAN's can_frame/canfd_frame), and what it parses equals python-can's Message. On real buses:
udp_multicast inside a private network namespace (frames of every kind received by both paths from one
sender; sent by the fast path and received by python-can; filters; bad datagrams). SocketCAN on a real
vcan0: tests/vcan/test_fast_io_vcan.py (the QEMU guest here).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import can
import msgpack
import pytest
from can.interfaces.socketcan.socketcan import build_can_frame, dissect_can_frame
from can.interfaces.udp_multicast.utils import pack_message, unpack_message

from drivers.bus import BusSettings, TxMessages, bus_settings_from_mapping, open_bus
from plumbing.validation import ConfigError
from drivers.fast_io import NATIVE_MISSING, FastIOBus, fast_io_bus
from elastic_hil import realtime_run as namespaces

ROOT = Path(__file__).resolve().parents[2]
native = pytest.mark.skipif(bool(NATIVE_MISSING), reason=NATIVE_MISSING or "built")

FIELDS = ("arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel", "dlc", "is_fd",
          "is_rx", "bitrate_switch", "error_state_indicator")


def fields(m: can.Message) -> tuple:
    """Every attribute but the timestamp, data as bytes (a bytearray in both)."""
    assert type(m.data) is bytearray
    return tuple(getattr(m, f) for f in FIELDS) + (bytes(m.data),)


# the frames of the parity checks: classic, FD with BRS, extended, RTR, error frame, empty, 64-byte FD
FRAMES = [
    dict(arbitration_id=0x123, data=bytes(range(8)), is_extended_id=False),
    dict(arbitration_id=0x124, data=bytes(range(64)), is_extended_id=False, is_fd=True, bitrate_switch=True),
    dict(arbitration_id=0x125, data=bytes(range(12)), is_extended_id=False, is_fd=True, error_state_indicator=True),
    dict(arbitration_id=0x1ABCDEF, data=b"\x01\x02\x03", is_extended_id=True),
    dict(arbitration_id=0x321, dlc=4, is_extended_id=False, is_remote_frame=True),
    dict(arbitration_id=0x004, data=bytes(8), is_extended_id=False, is_error_frame=True),
    dict(arbitration_id=0x7FF, data=b"", is_extended_id=False),
    dict(arbitration_id=0x050, data=bytes([0xA5] * 64), is_extended_id=False, is_fd=True, bitrate_switch=True),
]


# ---- udp_multicast's msgpack, without a socket ----------------------------------------------------
@native
@pytest.mark.parametrize("kw", FRAMES, ids=lambda kw: hex(kw["arbitration_id"]))
def test_udp_datagram_parses_to_what_python_can_unpacks(kw):
    from drivers import _native
    io = _native.UdpMulticastIO(-1, True, "239.74.163.2", 43113, True)
    datagram = pack_message(can.Message(**kw, channel="239.74.163.2"))
    ours = io.parse(datagram, 1234.5)
    theirs = unpack_message(datagram, replace={"timestamp": 1234.5}, check=True)
    assert type(ours) is can.Message
    assert fields(ours) == fields(theirs) and ours.timestamp == theirs.timestamp
    assert ours.equals(theirs, timestamp_delta=None)


@native
@pytest.mark.parametrize("cid, data, fd", [(0x80, b"\x01" * 8, False), (0x101, bytes(48), True),
                                           (0x7FF, b"", False), (0x10, bytes(range(64)), True)])
def test_udp_send_frame_packs_exactly_what_python_can_packs_of_txmessages_message(cid, data, fd):
    from drivers import _native
    io = _native.UdpMulticastIO(-1, True, "239.74.163.2", 43113, True)
    msg = TxMessages([cid] if fd else []).fresh(cid, data)
    assert io.pack_frame(cid, data, fd) == pack_message(msg)


@native
def test_a_datagram_not_of_python_cans_shape_is_never_made_into_a_frame():
    from drivers import _native
    io = _native.UdpMulticastIO(-1, False, "239.74.163.2", 43113, True)
    good = pack_message(can.Message(arbitration_id=0x90, data=b"hi", is_extended_id=False))
    as_dict = msgpack.unpackb(good)
    bad = {
        "truncated": good[:-3],
        "trailing bytes": good + b"\x00",
        "another shape (a list)": msgpack.packb(list(as_dict.values())),
        "an unknown key": msgpack.packb({**as_dict, "colour": "red"}),
        "dlc 9 on a classic frame": msgpack.packb({**as_dict, "dlc": 9, "data": bytes(9)}),
        "dlc and data apart": msgpack.packb({**as_dict, "dlc": 5}),
        "an 11-bit ID of 12 bits": msgpack.packb({**as_dict, "arbitration_id": 0x800}),
        "a flag as an int": msgpack.packb({**as_dict, "is_fd": 1}),
        "data as a str": msgpack.packb({**as_dict, "data": "hi"}),
        "remote and error": msgpack.packb({**as_dict, "is_remote_frame": True, "is_error_frame": True, "data": b""}),
        "empty": b"",
    }
    for why, datagram in bad.items():
        assert io.parse(datagram, 1.0) is None, why  # the fast path hands it to python-can's unpack
    assert fields(io.parse(good, 1.0)) == fields(unpack_message(good, replace={"timestamp": 1.0}, check=True))


# ---- SocketCAN's frames, without a socket ---------------------------------------------------------
@native
@pytest.mark.parametrize("kw", FRAMES, ids=lambda kw: hex(kw["arbitration_id"]))
def test_socketcan_frame_bytes_and_dissection_equal_python_cans(kw):
    from drivers import _native
    msg = can.Message(**kw)
    frame = build_can_frame(msg)
    io = _native.SocketcanIO(-1, "vcan0")
    got = io.dissect(frame, 12.25, True)
    can_id, dlc, flags, data = dissect_can_frame(frame)
    assert (got.dlc, bytes(got.data)) == (dlc, b"" if msg.is_remote_frame else data)
    assert fields(got) == fields(can.Message(**kw, channel="vcan0", is_rx=True))
    # what the native send writes for a Message: build_can_frame's bytes
    n = len(msg.data)
    length = msg.dlc if msg.is_remote_frame else min(i for i in can.util.CAN_FD_DLC if i >= n)
    flag_bits = (4 if msg.is_fd else 0) | (1 if msg.bitrate_switch else 0) | (2 if msg.error_state_indicator else 0)
    cid = msg.arbitration_id | (0x80000000 if msg.is_extended_id else 0) | (0x40000000 if msg.is_remote_frame else 0) \
        | (0x20000000 if msg.is_error_frame else 0)
    assert _native.SocketcanIO.build(cid, length, flag_bits, msg.dlc, bytes(msg.data), msg.is_fd) == frame


@native
def test_a_can_frame_the_kernel_never_delivers_raises_instead_of_becoming_a_frame():
    from drivers import _native
    io = _native.SocketcanIO(-1, "vcan0")
    good = build_can_frame(can.Message(arbitration_id=0x10, data=bytes(8), is_extended_id=False))
    too_long = bytearray(good)
    too_long[4] = 12  # a classical can_frame with 12 payload bytes: python-can would make a dlc-12 frame of it
    with pytest.raises(can.CanOperationError, match="payload length 12"):
        io.dissect(bytes(too_long), 1.0, True)
    fd = bytearray(build_can_frame(can.Message(arbitration_id=0x10, data=bytes(64), is_fd=True, is_extended_id=False)))
    fd[4] = 65
    with pytest.raises(can.CanOperationError, match="payload length 65"):
        io.dissect(bytes(fd), 1.0, True)
    with pytest.raises(can.CanOperationError, match="neither"):
        io.dissect(good[:12], 1.0, True)
    # len8_dlc: a classical 8-byte frame may carry DLC 9..15, as python-can reads it
    long_dlc = bytearray(good)
    long_dlc[7] = 13
    assert io.dissect(bytes(long_dlc), 1.0, True).dlc == dissect_can_frame(bytes(long_dlc))[1] == 13


# ---- configuration and the opening -----------------------------------------------------------------
def test_the_fast_io_key_takes_auto_or_off_and_refuses_anything_else():
    assert bus_settings_from_mapping({}).fast_io == "auto"
    assert bus_settings_from_mapping({"fast_io": "off"}).fast_io == "off"
    assert bus_settings_from_mapping({"fast_io": False}).fast_io == "off"  # YAML's bare off
    with pytest.raises(ConfigError, match="fast_io"):
        bus_settings_from_mapping({"fast_io": "fast"})


def test_a_bus_without_a_socket_we_read_stays_python_cans_with_the_reason():
    with open_bus(BusSettings(interface="virtual", channel="fast-io-virtual")) as bus:
        assert type(bus) is not FastIOBus
        same, why = fast_io_bus(bus)
        assert same is bus and "virtual" in why.lower()
        assert fast_io_bus(bus, "off") == (bus, "fast I/O off (bus.fast_io: off)")


# ---- udp_multicast for real, in a private network namespace -----------------------------------------
def _udp_checks() -> dict:
    """Run inside the namespace (see the test below); returns what it saw, as JSON-able values."""
    import socket
    import time

    from can.interfaces.udp_multicast.bus import UdpMulticastBus

    def settings(fd: bool, fast: str) -> BusSettings:
        return BusSettings(interface="udp_multicast", channel="239.74.163.2", fd=fd,
                           layout="fd" if fd else "classical", fast_io=fast)

    out: dict = {}
    tx = open_bus(settings(True, "off"))
    plain = open_bus(settings(True, "off"))
    fast = open_bus(settings(True, "auto"))
    plain_classic = open_bus(settings(False, "off"))
    fast_classic = open_bus(settings(False, "auto"))
    filtered_plain = open_bus(settings(True, "off"), [0x90])
    filtered_fast = open_bus(settings(True, "auto"), [0x90])
    buses = [tx, plain, fast, plain_classic, fast_classic, filtered_plain, filtered_fast]
    out["types"] = [type(b).__name__ for b in buses]

    def drain(bus: can.BusABC, n: int) -> list:
        got = []
        while len(got) < n and (m := bus.recv(2.0)) is not None:
            got.append(m)
        assert bus.recv(0.05) is None
        return got

    def rows(msgs: list) -> list:
        return [[x.hex() if isinstance(x, bytes) else x for x in fields(m)] for m in msgs]

    try:
        # 1. every kind of frame from one python-can sender, read by both paths
        t_sent = time.time()
        for kw in FRAMES:
            tx.send(can.Message(**kw))
        a, b = drain(plain, len(FRAMES)), drain(fast, len(FRAMES))
        t_read = time.time()
        out["recv_plain"], out["recv_fast"] = rows(a), rows(b)
        out["fast_type"] = sorted({type(m).__name__ for m in b})
        out["ts_exact"] = sum(x.timestamp == y.timestamp for x, y in zip(a, b))
        out["ts_max_diff"] = max(abs(x.timestamp - y.timestamp) for x, y in zip(a, b))
        out["ts_window_s"] = t_read - t_sent
        out["ts_in_window"] = all(t_sent - 1e-3 <= m.timestamp <= t_read + 1e-3 for m in a + b)
        # a classical bus drops FD frames, either way
        out["classic_plain"], out["classic_fast"] = rows(drain(plain_classic, 8)), rows(drain(fast_classic, 8))
        # 2. sent by the fast path (Messages and (id, data, fd)), read by python-can
        for kw in FRAMES:
            fast.send(can.Message(**kw))
        fast.send_frame(0x101, bytes(range(48)), True)
        fast.send_frame(0x080, b"\x01\x02", False)
        out["sent_fast_seen_plain"] = rows(drain(plain, len(FRAMES) + 2))
        out["sent_plain_reference"] = rows([unpack_message(pack_message(can.Message(**kw)), check=True) for kw in FRAMES]
                                           + [TxMessages([0x101]).fresh(0x101, bytes(range(48))),
                                              TxMessages([]).fresh(0x080, b"\x01\x02")])
        try:
            fast_classic.send_frame(0x101, bytes(12), True)
            out["classic_fd_send"] = "sent"
        except can.CanOperationError as exc:
            out["classic_fd_send"] = str(exc)
        for bus in buses[1:]:
            while bus.recv(0.02) is not None:
                pass
        # 3. filters: the gateway's receive IDs
        tx.send(can.Message(arbitration_id=0x91, data=b"no", is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x90, data=b"hi", is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x90, data=b"ext", is_extended_id=True))
        out["filtered_plain"] = rows(drain(filtered_plain, 3))
        out["filtered_fast"] = rows(drain(filtered_fast, 3))
        # a timeout of 0 after a filtered-out frame returns None, as BusABC.recv does
        tx.send(can.Message(arbitration_id=0x91, data=b"no", is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x90, data=b"hi", is_extended_id=False))
        time.sleep(0.05)
        out["zero_timeout"] = [filtered_plain.recv(0.0) is None, filtered_fast.recv(0.0) is None]
        for bus in buses[1:]:
            while bus.recv(0.02) is not None:
                pass
        # 4. bad datagrams from a raw socket: both paths raise CanOperationError, neither makes a frame
        good = pack_message(can.Message(arbitration_id=0x90, data=b"hi", is_extended_id=False))
        as_dict = msgpack.unpackb(good)
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        verdicts = {}
        for why, datagram in {"truncated": good[:-3], "another shape": msgpack.packb([1, 2, 3]),
                              "dlc 9 classic": msgpack.packb({**as_dict, "dlc": 9, "data": bytes(9)}),
                              "unknown key": msgpack.packb({**as_dict, "colour": 1})}.items():
            raw.sendto(datagram, ("239.74.163.2", 43113))
            seen = []
            for bus in (plain, fast):
                try:
                    seen.append(f"frame {bus.recv(2.0)}")
                except can.CanOperationError as exc:
                    seen.append(f"{type(exc).__name__}: {exc}")
            verdicts[why] = seen
        raw.close()
        out["bad"] = verdicts
        # 5. a shut-down bus refuses, it never reads a descriptor number that may be another socket's now
        fast.shutdown()
        try:
            fast.recv(0.01)
            out["after_shutdown"] = "read"
        except can.CanOperationError as exc:
            out["after_shutdown"] = str(exc)
        out["inner_type"] = type(fast._inner).__name__ if isinstance(fast._inner, UdpMulticastBus) else "?"
    finally:
        for bus in buses:
            bus.shutdown()
    return out


def _namespace_or_skip() -> None:
    problem = namespaces.namespace_problem()
    if problem:
        pytest.skip(f"no private network namespace here (unshare -n): {problem}")


@pytest.fixture(scope="module")
def udp() -> dict:
    _namespace_or_skip()
    if NATIVE_MISSING:
        pytest.skip(NATIVE_MISSING)
    code = "import json, tests.integration.test_fast_io as t; print('RESULT', json.dumps(t._udp_checks()))"
    r = subprocess.run(namespaces.namespace_command([sys.executable, "-c", code]), capture_output=True, text=True,
                       timeout=120, cwd=ROOT)
    lines = [line for line in r.stdout.splitlines() if line.startswith("RESULT ")]
    assert r.returncode == 0 and lines, r.stdout + r.stderr
    return json.loads(lines[-1][len("RESULT "):])


def test_udp_buses_open_on_the_fast_path_by_default(udp):
    assert udp["types"] == ["UdpMulticastBus", "UdpMulticastBus", "FastIOBus", "UdpMulticastBus", "FastIOBus",
                            "UdpMulticastBus", "FastIOBus"]
    assert udp["fast_type"] == ["Message"]


def test_udp_every_kind_of_frame_is_received_equal_by_both_paths(udp):
    assert len(udp["recv_plain"]) == len(FRAMES)
    assert udp["recv_fast"] == udp["recv_plain"]
    # both read the kernel's SO_TIMESTAMPNS of their own copy of the datagram, on the wall clock. On
    # loopback the kernel stamps a datagram that had no stamp when its reader takes it, so the two
    # copies differ by at most the time between the two reads (a loaded host: tens of ms), never by more
    assert udp["ts_in_window"], udp
    assert udp["ts_max_diff"] <= udp["ts_window_s"] + 1e-3, udp


def test_udp_a_classical_bus_drops_fd_frames_on_both_paths(udp):
    assert udp["classic_fast"] == udp["classic_plain"]
    assert len(udp["classic_plain"]) == sum(not kw.get("is_fd", False) for kw in FRAMES)
    assert udp["classic_fd_send"] == "cannot send FD message over bus with CAN FD disabled"


def test_udp_frames_sent_by_the_fast_path_are_received_equal_by_python_can(udp):
    assert udp["sent_fast_seen_plain"] == udp["sent_plain_reference"]


def test_udp_filters_are_python_cans(udp):
    assert udp["filtered_fast"] == udp["filtered_plain"]
    assert [r[0] for r in udp["filtered_plain"]] == [0x90]  # the 11-bit filter: neither 0x91 nor an extended 0x90
    assert udp["zero_timeout"] == [True, True]


def test_udp_bad_datagrams_raise_on_both_paths_and_never_become_frames(udp):
    for why, (plain, fast) in udp["bad"].items():
        assert plain.startswith("CanOperationError") and fast == plain, (why, plain, fast)


def test_udp_a_shut_down_fast_bus_refuses_to_read(udp):
    assert udp["after_shutdown"] == "the bus was shut down"
