"""Opening a python-can bus from configuration, with python-can's own conventions.

The ``bus`` block of a config maps onto ``can.Bus(**kwargs)``: ``interface`` and ``channel`` are
python-can names (socketcan, virtual, pcan, kvaser, slcan, vector, ...). Keys left out (or null)
are resolved by python-can itself from the ``CAN_INTERFACE``, ``CAN_CHANNEL``, ``CAN_BITRATE`` and
``CAN_CONFIG`` environment variables and from ``can.conf`` / ``~/.canrc``, exactly as python-can
documents (keyword arguments > environment > config file). Interface-specific options go in
``options`` and are passed through untouched.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Mapping

import can

from drivers.busload import BusLoadReport, bus_load, check_bus_budget
from drivers.config import ConfigError, check_keys, get_number
from drivers.errors import BusConfigError
from drivers.frames import FrameDatabase, Layout, layout_by_name

BUS_KEYS = frozenset({"interface", "channel", "bitrate", "data_bitrate", "fd", "layout", "cycle_hz",
                      "max_load", "options"})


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
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def bus_layout(self) -> Layout:
        return layout_by_name(self.layout)

    def with_overrides(self, **kw: Any) -> "BusSettings":
        return replace(self, **{k: v for k, v in kw.items() if v is not None})


def bus_settings_from_mapping(block: Mapping[str, Any] | None, where: str = "bus") -> BusSettings:
    """Validate a ``bus`` config block (unknown keys, types, the FD/layout pairing)."""
    block = dict(block or {})
    check_keys(block, BUS_KEYS, where)
    d = BusSettings()
    for key in ("interface", "channel"):
        if key in block and block[key] is not None and not isinstance(block[key], str):
            raise ConfigError(f"{where}.{key}: expected a python-can name (string), got {block[key]!r}")
    fd = block.get("fd", d.fd)
    if not isinstance(fd, bool):
        raise ConfigError(f"{where}.fd: expected true or false, got {fd!r}")
    layout = block.get("layout", "fd" if fd else d.layout)
    try:
        lay = layout_by_name(layout)
    except Exception as exc:
        raise ConfigError(f"{where}.layout: {exc}") from None
    if lay.fd and not fd:
        raise ConfigError(f"{where}: layout {layout!r} uses CAN FD frames; set fd: true")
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
    kw.update(settings.options)
    return kw


def open_bus(settings: BusSettings) -> can.BusABC:
    """Open the configured bus; any failure becomes one ``BusConfigError`` naming interface and channel."""
    kw = python_can_kwargs(settings)
    try:
        return can.Bus(**kw)
    except (can.CanError, OSError, ImportError, ValueError, TypeError, NotImplementedError) as exc:
        raise BusConfigError(
            f"cannot open CAN bus interface={kw.get('interface', '<from env/can.conf>')!r} "
            f"channel={kw.get('channel', '<from env/can.conf>')!r}: {exc}"
        ) from None
