"""CAN logs that other tools read: candump ``.log``, Vector ``.asc``, ``.blf`` (and python-can's other
formats, by extension), written by python-can's own writers off the cycle.

``TappedBus`` hands every frame a node receives or sends to a ``CanLogSink``: the cycle only
appends to a bounded deque (plumbing.sink_worker); the sink's thread writes. A sent frame gets the
time it was handed to the bus and ``is_rx = False``, so ASC/BLF show the direction (Tx/Rx).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import can

from plumbing.sink_worker import SinkWorker

WRITABLE = (".log", ".asc", ".blf", ".csv", ".trc", ".txt", ".mf4")


def check_can_log_path(path: Path) -> str:
    """Why ``path`` cannot take a CAN log ('' if it can): checked before any bus is opened."""
    suffix = "".join(Path(path).suffixes[-1:]).lower()
    if suffix not in WRITABLE:
        return f"--can-log {path}: unknown format {suffix or '(none)'}; use one of {', '.join(WRITABLE)}"
    parent = Path(path).resolve().parent
    if not parent.is_dir():
        return f"--can-log {path}: no such folder {parent}"
    if Path(path).is_dir():
        return f"--can-log {path}: is a folder"
    return ""


class CanLogSink:
    """python-can's ``Logger`` (or ``SizedRotatingLogger`` with ``max_bytes``) fed from a worker thread."""

    def __init__(self, path: Path, max_bytes: int = 0, queue_size: int = 200_000) -> None:
        self.path = Path(path)
        self.writer: can.Listener = (can.SizedRotatingLogger(str(path), max_bytes=max_bytes) if max_bytes
                                     else can.Logger(str(path)))
        self.frames = 0
        self._worker = SinkWorker(self._write, "can-log", queue_size, 0.005)

    def put(self, msg: can.Message) -> None:
        self._worker.put(msg)

    def _write(self, msg: can.Message) -> None:
        self.writer.on_message_received(msg)
        self.frames += 1

    @property
    def dropped(self) -> int:
        return self._worker.dropped

    def close(self) -> None:
        self._worker.close(10.0)
        self.writer.stop()
        if self._worker.dropped or self._worker.errors:
            print(f"can-log: {self.path}: {self._worker.dropped} frames dropped, {self._worker.errors} not written "
                  f"({self._worker.last_error or 'no error text'})", file=sys.stderr, flush=True)


class TappedBus:
    """A python-can bus whose received and sent frames also go to a CAN log; everything else is the
    bus itself (attributes are forwarded), so the node using it cannot tell."""

    def __init__(self, bus: can.BusABC, sink: CanLogSink) -> None:
        self._bus = bus
        self._sink = sink

    def recv(self, timeout: float | None = None) -> can.Message | None:
        msg = self._bus.recv(timeout)
        if msg is not None:
            self._sink.put(msg)
        return msg

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._bus.send(msg, timeout)
        msg.timestamp = time.time()  # a frame we make has none; the log wants when it went out
        msg.is_rx = False
        self._sink.put(msg)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._bus, name)

    def __iter__(self):
        while True:
            msg = self.recv(1.0)
            if msg is not None:
                yield msg


def open_can_log(args: argparse.Namespace) -> CanLogSink | None:
    """The ``--can-log`` sink of a CLI (checked first: a bad path is one line, exit 2, no bus opened)."""
    path = getattr(args, "can_log", None)
    if path is None:
        return None
    why = check_can_log_path(path)
    if why:
        raise ValueError(why)
    return CanLogSink(path, int(getattr(args, "can_log_max_mb", 0.0) * 1e6))
