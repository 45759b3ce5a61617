"""Command-line flags the programs share, defined without importing anything heavy, so that
``--help`` answers at once. The bus flags carry python-can's own names (``can.logger``,
``can.player``, ``can.viewer``): ``-i/--interface``, ``-c/--channel``, ``-b/--bitrate``, ``--fd``,
``--data-bitrate``, ``--bus-kwargs key=value ...``; given, they override the config's ``bus`` block."""

from __future__ import annotations

import argparse
import ast
from pathlib import Path
from typing import Any


def _bus_kwarg(text: str) -> tuple[str, Any]:
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"--bus-kwargs takes key=value pairs, got {text!r}")
    try:
        return key, ast.literal_eval(value)  # 1000, True, 'x' ... as python-can's own parser does
    except (ValueError, SyntaxError):
        return key, value


def add_bus_arguments(p: argparse.ArgumentParser, interface_help: str | None = None) -> None:
    g = p.add_argument_group("bus arguments (python-can's names; override the config's bus block)")
    g.add_argument("-i", "--interface", help=interface_help or "python-can interface: socketcan, pcan, kvaser, slcan, ...")
    g.add_argument("-c", "--channel", help="python-can channel, e.g. vcan0, can0, PCAN_USBBUS1, /dev/ttyACM0")
    g.add_argument("-b", "--bitrate", type=int, help="nominal bitrate in bit/s")
    g.add_argument("--fd", action="store_true", default=None, help="CAN FD")
    g.add_argument("--data-bitrate", type=int, help="CAN FD data-phase bitrate in bit/s")
    g.add_argument("--bus-kwargs", nargs="+", type=_bus_kwarg, metavar="KEY=VALUE", default=[],
                   help="passed to can.Bus(...) as they are, e.g. --bus-kwargs receive_own_messages=False")


def bus_overrides(args: argparse.Namespace, options: dict[str, Any]) -> dict[str, Any]:
    """The keyword overrides of BusSettings.with_overrides for the flags given (None: not given)."""
    extra = dict(getattr(args, "bus_kwargs", None) or [])
    return {"interface": getattr(args, "interface", None), "channel": getattr(args, "channel", None),
            "bitrate": getattr(args, "bitrate", None), "fd": getattr(args, "fd", None),
            "data_bitrate": getattr(args, "data_bitrate", None),
            "options": {**options, **extra} if extra else None}


def add_can_log_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--can-log", type=Path, metavar="FILE",
                   help="also write every frame this node receives and sends as a CAN log (.log candump, "
                        ".asc, .blf, ... by extension; python-can's writers)")
    p.add_argument("--can-log-max-mb", type=float, default=0.0,
                   help="rotate the CAN log at this size (python-can's SizedRotatingLogger); 0: one file")


def add_json_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true",
                   help="machine-readable: only JSON on stdout (prose goes to stderr)")
