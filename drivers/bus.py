"""Opening a python-can bus from configuration, with python-can's own conventions.

The ``bus`` block of a config maps onto ``can.Bus(**kwargs)``: ``interface`` and ``channel`` are
python-can names (socketcan, virtual, pcan, kvaser, slcan, vector, ...). Keys left out (or null)
are resolved by python-can itself from the ``CAN_INTERFACE``, ``CAN_CHANNEL``, ``CAN_BITRATE`` and
``CAN_CONFIG`` environment variables and from ``can.conf`` / ``~/.canrc``, exactly as python-can
documents (keyword arguments > environment > config file). Interface-specific options go in
``options`` and are passed through untouched.

What a node receives: only the contract's frames meant for it (``receive_ids``), as kernel filters on
SocketCAN (python-can filters in software elsewhere), unless ``receive_all``. On SocketCAN the socket's
receive buffer is raised to ``rx_buffer_bytes``: the kernel's default (about 320 frames, python-can
#657) is 50 ms of this contract's traffic, and a host that holds the reader up longer would lose frames.

python-can's ``udp_multicast`` (a bus between processes on a host without CAN) is opened only in a
network namespace whose interfaces are exactly ``lo``: anywhere else its datagrams to 239.x.x.x leave the
machine (the host's route for them is eth0). ``elastic-hil run --realtime`` makes such a namespace itself.
"""

from __future__ import annotations

import socket
import sys
from dataclasses import dataclass, field, replace
from typing import Any, Iterable, Mapping

import can

from drivers.busload import BusLoadReport, bus_load, check_bus_budget
from plumbing.validation import ConfigError, as_block, check_keys, get_number
from drivers.errors import BusConfigError
from drivers.fast_io import FAST_IO_MODES, FastIOBus, fast_io_bus
from drivers.codec import FrameDatabase
from drivers.schedule import Layout, layout_by_name

BUS_KEYS = frozenset({"interface", "channel", "bitrate", "data_bitrate", "fd", "layout", "cycle_hz",
                      "max_load", "receive_all", "rx_buffer_bytes", "fast_io", "options"})
SO_RCVBUFFORCE = getattr(socket, "SO_RCVBUFFORCE", 33)  # Linux: past net.core.rmem_max, needs CAP_NET_ADMIN


@dataclass(frozen=True)
class BusSettings:
    interface: str | None = "virtual"
    channel: str | None = "elastic-hil"
    bitrate: int = 1_000_000
    data_bitrate: int = 2_000_000
    fd: bool = False
    layout: str = "classical"
    cycle_hz: float = 1000.0
    max_load: float = 0.70
    receive_all: bool = False  # true: no ID filter, every frame on the bus reaches the node (and its log)
    rx_buffer_bytes: int = 4 * 1024 * 1024  # SocketCAN receive buffer: about 1 s of this contract's frames
    fast_io: str = "auto"  # auto: per-frame recv/send natively where the socket allows (drivers.fast_io); off
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def bus_layout(self) -> Layout:
        return layout_by_name(self.layout)

    def with_overrides(self, **kw: Any) -> "BusSettings":
        return replace(self, **{k: v for k, v in kw.items() if v is not None})


def bus_settings_from_mapping(block: Mapping[str, Any] | None, where: str = "bus") -> BusSettings:
    """Validate a ``bus`` config block (unknown keys, types, the FD/layout pairing)."""
    block = as_block(block, where)
    check_keys(block, BUS_KEYS, where)
    d = BusSettings()
    for key in ("interface", "channel"):
        if key in block and block[key] is not None and not isinstance(block[key], str):
            raise ConfigError(f"{where}.{key}: expected a python-can name (string), got {block[key]!r}")
    fd = block.get("fd", d.fd)
    for key in ("fd", "receive_all"):
        if not isinstance(block.get(key, False), bool):
            raise ConfigError(f"{where}.{key}: expected true or false, got {block[key]!r}")
    layout = block.get("layout", "fd" if fd else d.layout)
    try:
        lay = layout_by_name(layout)
    except Exception as exc:
        raise ConfigError(f"{where}.layout: {exc}") from None
    if lay.fd and not fd:
        raise ConfigError(f"{where}: layout {layout!r} uses CAN FD frames; set fd: true")
    fast_io = block.get("fast_io", d.fast_io)
    if fast_io is False or fast_io is True:  # YAML 1.1 reads a bare off/on as a boolean
        fast_io = "auto" if fast_io else "off"
    if fast_io not in FAST_IO_MODES:
        raise ConfigError(f"{where}.fast_io: expected one of {', '.join(FAST_IO_MODES)}, got {block['fast_io']!r}")
    options = block.get("options", {})
    if not isinstance(options, dict):
        raise ConfigError(f"{where}.options: expected a mapping of python-can keyword arguments")
    return BusSettings(
        interface=block.get("interface", d.interface),
        channel=block.get("channel", d.channel),
        bitrate=int(get_number(block, "bitrate", where, d.bitrate, positive=True)),
        data_bitrate=int(get_number(block, "data_bitrate", where, d.data_bitrate, positive=True)),
        fd=fd,
        layout=layout,
        cycle_hz=get_number(block, "cycle_hz", where, d.cycle_hz, positive=True, maximum=10_000),
        max_load=get_number(block, "max_load", where, d.max_load, positive=True, maximum=1.0),
        receive_all=block.get("receive_all", d.receive_all),
        rx_buffer_bytes=int(get_number(block, "rx_buffer_bytes", where, d.rx_buffer_bytes, positive=True,
                                       maximum=1 << 30)),
        fast_io=fast_io,
        options=dict(options),
    )


def checked_bus_load(settings: BusSettings, db: FrameDatabase) -> BusLoadReport:
    """The layout's worst-case load at the configured rate; raises ``BusBudgetError`` when over budget."""
    report = bus_load(db, settings.bus_layout, settings.cycle_hz, settings.bitrate,
                      settings.data_bitrate if settings.fd else None)
    check_bus_budget(report, settings.max_load)
    return report


def python_can_kwargs(settings: BusSettings) -> dict[str, Any]:
    """Keyword arguments for ``can.Bus``; None-valued keys are left to python-can's resolution."""
    kw: dict[str, Any] = {"interface": settings.interface, "channel": settings.channel}
    kw = {k: v for k, v in kw.items() if v is not None}
    if settings.interface not in (None, "virtual", "socketcan"):
        kw["bitrate"] = settings.bitrate  # socketcan's bitrate is set with `ip link`, virtual has none
        if settings.fd:
            kw["data_bitrate"] = settings.data_bitrate
    if settings.fd:
        kw["fd"] = True
    if settings.interface == "virtual":
        kw.setdefault("receive_own_messages", False)
    if settings.interface == UDP_MULTICAST:
        kw["fd"] = settings.fd  # its default is FD on: a classical node refuses FD frames as on a real bus
    kw.update(settings.options)
    return kw


UDP_MULTICAST = "udp_multicast"
UDP_MULTICAST_GROUP = "239.74.163.2"  # python-can's IPv4 default; the private namespace routes 239/8 to lo


def udp_multicast_refusal(interfaces: Iterable[str]) -> str | None:
    """Why ``udp_multicast`` must not open in a namespace with these interfaces, or None where it may:
    only a namespace with nothing but ``lo`` keeps its multicast datagrams on this machine."""
    names = sorted(set(interfaces))
    if names == ["lo"]:
        return None
    others = ", ".join(n for n in names if n != "lo") or "no lo"
    return (f"refusing python-can's udp_multicast: this network namespace has {others} besides lo, and its "
            f"multicast datagrams would leave the machine; run it in a private namespace (elastic-hil run "
            f"--realtime makes one; or unshare -n) or use a CAN bus (socketcan, vcan)")


def namespace_interfaces() -> list[str]:
    """The interfaces this process's network namespace really has (``/sys/class/net`` shows the host's
    inside a namespace made by ``unshare -n``: sysfs is not remounted)."""
    return [name for _, name in socket.if_nameindex()]


def resolved_interface(kw: Mapping[str, Any]) -> str | None:
    """The interface python-can will open for these keyword arguments (they, then CAN_INTERFACE and
    can.conf): the guard must see what an environment variable chose too."""
    try:
        return can.util.load_config(config=dict(kw)).get("interface")
    except (can.CanInterfaceNotImplementedError, ValueError, OSError):
        return kw.get("interface")


def open_bus(settings: BusSettings, receive_ids: Iterable[int] | None = None) -> can.BusABC:
    """Open the configured bus; any failure becomes one ``BusConfigError`` naming interface and channel.

    ``receive_ids``: the 11-bit IDs this node reads (``FrameDatabase.received_by``); the bus delivers
    only those unless ``settings.receive_all``. None: everything. ``udp_multicast`` is refused outside a
    namespace that has only ``lo`` (``udp_multicast_refusal``)."""
    kw = python_can_kwargs(settings)
    if resolved_interface(kw) == UDP_MULTICAST:
        refusal = udp_multicast_refusal(namespace_interfaces())
        if refusal:
            raise BusConfigError(refusal)
    try:
        bus = can.Bus(**kw)
    except (can.CanError, OSError, ImportError, ValueError, TypeError, NotImplementedError, NameError,
            AttributeError) as exc:
        # python-can's interfaces fail in many ways when a driver or library is missing (kvaser: NameError)
        raise BusConfigError(
            f"cannot open CAN bus interface={kw.get('interface', '<from env/can.conf>')!r} "
            f"channel={kw.get('channel', '<from env/can.conf>')!r}: {type(exc).__name__}: {exc}"
            f"{missing_piece(kw.get('interface'), exc)}"
        ) from None
    if receive_ids is not None and not settings.receive_all:
        bus.set_filters([{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(set(receive_ids))])
    sock = getattr(bus, "socket", None)
    if sock is None:  # udp_multicast keeps its socket one level down: the same short default buffer
        sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if isinstance(sock, socket.socket):
        got = raise_receive_buffer(sock, settings.rx_buffer_bytes)
        if got < settings.rx_buffer_bytes:
            print(f"bus {settings.interface}:{settings.channel}: receive buffer {got} bytes, asked "
                  f"{settings.rx_buffer_bytes}: raise net.core.rmem_max or give the process CAP_NET_ADMIN",
                  file=sys.stderr, flush=True)
    fast, why = fast_io_bus(bus, settings.fast_io)
    if why and settings.fast_io == "auto" and resolved_interface(kw) in FAST_IO_INTERFACES:
        print(f"bus {settings.interface}:{settings.channel}: {why}", file=sys.stderr, flush=True)
    return fast


FAST_IO_INTERFACES = frozenset({"socketcan", UDP_MULTICAST})  # where drivers.fast_io can take over


def raise_receive_buffer(sock: socket.socket, n_bytes: int) -> int:
    """Ask for an n_bytes receive buffer (forced past rmem_max where allowed); returns what the kernel
    grants, in the units asked (it books twice the value for its own overhead and reports that)."""
    for option in (SO_RCVBUFFORCE, socket.SO_RCVBUF):
        try:
            sock.setsockopt(socket.SOL_SOCKET, option, n_bytes)
            break
        except OSError:  # PermissionError without CAP_NET_ADMIN: the capped SO_RCVBUF is next
            continue
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) // 2


IN_PROCESS_INTERFACES = frozenset({"virtual"})  # python-can buses that never leave their process


def cross_process_refusal(settings: BusSettings) -> str:
    """Why a node started as its own process must not open this bus ('' if it may): python-can's
    ``virtual`` interface only connects buses inside one process, so a robot and a gateway started
    as two programs on it never meet (the gateway used to end after "0 cycles" without a hint)."""
    if settings.interface in IN_PROCESS_INTERFACES:
        return (f"interface {settings.interface!r} connects buses inside one process only, so this "
                f"process would never meet the other side; buses that cross processes: socketcan (a CAN adapter "
                f"or vcan0: -i socketcan -c vcan0), the adapters python-can supports (pcan, kvaser, slcan, ...), "
                f"or udp_multicast inside a private network namespace; for one process use `elastic-hil run`")
    return ""


def close_bus(bus: can.BusABC) -> str:
    """Shut a bus down without raising: a vanished adapter (an unplugged USB-serial port) fails its
    own shutdown, and that must not cost the caller its own clean-up. The error text, or ''."""
    try:
        bus.shutdown()
    except Exception as exc:  # python-can raises CanOperationError, serial ports OSError/SerialException
        return f"{type(exc).__name__}: {exc}"
    return ""


# what an interface needs beyond python-can itself: the extra to install, or the vendor's library
INTERFACE_NEEDS = {
    "slcan": "pip install 'elastic-hil[slcan]' (pyserial)",
    "serial": "pip install 'elastic-hil[slcan]' (pyserial)",
    "seeedstudio": "pip install 'elastic-hil[slcan]' (pyserial)",
    "gs_usb": "pip install 'elastic-hil[gs_usb]' (gs_usb, pyusb, libusb)",
    "pcan": "PEAK's PCAN-Basic library (libpcanbasic) and pip install 'elastic-hil[pcan]'",
    "kvaser": "Kvaser's CANlib (libcanlib.so, from Kvaser's Linux driver package)",
    "vector": "Vector's XL Driver Library (Windows only)",
    "ixxat": "IXXAT's VCI driver",
    "neovi": "pip install 'elastic-hil[neovi]' (python-ics)",
    "socketcan": "a Linux kernel with CAN (modprobe can_raw; vcan for a virtual one)",
    "udp_multicast": "pip install msgpack; only inside a private network namespace (README, 'Real time')",
}


def missing_piece(interface: str | None, exc: Exception) -> str:
    """A hint naming what is missing, for the errors that mean a driver or library is absent."""
    hint = INTERFACE_NEEDS.get(str(interface))
    absent = isinstance(exc, (ImportError, NameError, AttributeError, NotImplementedError, OSError)) or \
        "not installed" in str(exc) or "library" in str(exc).lower()
    return f"; it needs {hint}" if hint and absent else ""


# python-can buses whose send() keeps nothing of the Message once it returns (socketcan and udp_multicast
# pack it into bytes, virtual deep-copies it): for them a sender may reuse one Message per frame ID,
# replacing its data per send. Any other bus (a TappedBus queues it for its log) gets a fresh Message.
# Both senders use it (the gateway's and the robot's send paths); the MCAP log gets (id, data, fd).
SEND_KEEPS_NOTHING = frozenset({"can.interfaces.socketcan.socketcan.SocketcanBus",
                                "can.interfaces.udp_multicast.bus.UdpMulticastBus",
                                "can.interfaces.virtual.VirtualBus", "drivers.fast_io.FastIOBus"})


def send_keeps_nothing(bus: object) -> bool:
    t = type(bus)
    return f"{t.__module__}.{t.__qualname__}" in SEND_KEEPS_NOTHING


class TxMessages:
    """The Messages a sender hands to ``bus.send``: one reused per frame ID where that bus's send keeps
    nothing of it (its data replaced per send), else a fresh one each time. The gateway's and the
    robot's send paths both take theirs from here."""

    def __init__(self, fd_ids: Iterable[int]) -> None:
        self.fd_ids = frozenset(fd_ids)  # the frame IDs sent as CAN FD (with bit-rate switch)
        self.reused: dict[int, can.Message] = {}
        self._reuse_for: tuple[object, bool] = (None, False)  # (bus, whether its send keeps nothing)
        self._direct_for: tuple[object, Any] = (None, None)  # (bus, its native send_frame or None)

    def fresh(self, cid: int, data: bytes) -> can.Message:
        fd = cid in self.fd_ids
        return can.Message(arbitration_id=cid, data=data, is_extended_id=False, is_fd=fd, bitrate_switch=fd)

    def for_send(self, bus: object, cid: int, data: bytes) -> can.Message:
        """The Message to send ``data`` on ``bus`` with now (a new bus, after a reopen, is looked at anew)."""
        if self._reuse_for[0] is not bus:
            self._reuse_for = (bus, send_keeps_nothing(bus))
        if not self._reuse_for[1]:
            return self.fresh(cid, data)
        msg = self.reused.get(cid)
        if msg is None:
            msg = self.reused[cid] = self.fresh(cid, data)
        else:
            msg.data = bytearray(data)  # the ID's length: dlc stays
        return msg

    def send(self, bus: can.BusABC, cid: int, data: bytes) -> None:
        """Send ``data`` as frame ``cid`` on ``bus``: on a fast-I/O bus straight from (id, data, is_fd),
        else as the Message of ``for_send``. Raises what the bus's send raises (can.CanError)."""
        if self._direct_for[0] is not bus:
            # exactly a FastIOBus: a TappedBus around one forwards send_frame, but must see a Message
            self._direct_for = (bus, bus.io.send_frame if type(bus) is FastIOBus else None)
        direct = self._direct_for[1]
        if direct is not None and not bus._is_shutdown:
            direct(cid, data, cid in self.fd_ids)
        else:
            bus.send(self.for_send(bus, cid, data))
