"""MCAP recording: one file per run, JSON messages with JSON Schemas (Foxglove plots every field),
int-nanosecond log times, written by a thread so the cycle never waits on the disk.

Topics (SI units; arrays over the observed joints in joint order; ``cycle`` is the robot's):
  /can/rx, /can/tx   {id, extended, fd, dlc, data}          every raw frame (data as hex)
  /measurement       {cycle, theta, tau_j, acc, flags}
  /estimate          {cycle, theta, q, dtheta, dq, ddq, sigma_min}
  /command           {cycle, tau_m, q_d, mode, controller}
  /diagnostics       {cycle, latency_us, compute_us, overruns, frame_errors, state}
  /truth             {cycle, theta, q, dtheta, dq, ddq, tau_j}  (the virtual robot's, via Zenoh)
  /events            {cycle, kind, payload}                   arm/disarm/E-stop/setpoints/gains as applied
Chunks are flushed every ``flush_s`` (default 0.5 s): a hard kill loses at most that much plus the
hand-off (the writer drains it every 2 ms); SIGINT/SIGTERM finalize the file (summary and index).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from drivers.jsonenc import dumps
from drivers.sink_worker import SinkWorker

_NUM = {"type": "number"}
_ARR = {"type": "array", "items": _NUM}
_INT = {"type": "integer"}
SCHEMAS: dict[str, dict[str, Any]] = {
    "/can/rx": {"id": _INT, "extended": {"type": "boolean"}, "fd": {"type": "boolean"}, "dlc": _INT,
                "data": {"type": "string"}},
    "/measurement": {"cycle": _INT, "theta": _ARR, "tau_j": _ARR, "acc": _ARR, "flags": _INT},
    "/estimate": {"cycle": _INT, "theta": _ARR, "q": _ARR, "dtheta": _ARR, "dq": _ARR, "ddq": _ARR,
                  "sigma_min": _NUM},
    "/command": {"cycle": _INT, "tau_m": _ARR, "q_d": _ARR, "mode": {"type": "string"},
                 "controller": {"type": "string"}},
    "/diagnostics": {"cycle": _INT, "latency_us": _NUM, "compute_us": _NUM, "overruns": _INT,
                     "frame_errors": _INT, "state": {"type": "string"}},
    "/truth": {"cycle": _INT, "theta": _ARR, "q": _ARR, "dtheta": _ARR, "dq": _ARR, "ddq": _ARR, "tau_j": _ARR},
    "/events": {"cycle": _INT, "kind": {"type": "string"}, "payload": {"type": "object"}},
}
SCHEMAS["/can/tx"] = SCHEMAS["/can/rx"]
UNITS = {"theta": "rad", "q": "rad", "dtheta": "rad/s", "dq": "rad/s", "ddq": "rad/s^2", "tau_j": "N m",
         "tau_m": "N m", "acc": "m/s^2", "q_d": "rad", "latency_us": "us", "compute_us": "us"}


def _schema(topic: str) -> bytes:
    props = {}
    for k, v in SCHEMAS[topic].items():
        props[k] = dict(v, **({"description": UNITS[k]} if k in UNITS else {}))
    return json.dumps({"type": "object", "title": topic.strip("/").replace("/", "_"), "properties": props,
                       "required": list(props)}).encode()


class McapLog:
    """Non-blocking MCAP sink: ``log(topic, t_ns, obj)`` hands over; a thread serializes and writes."""

    def __init__(self, path: str | Path, flush_s: float = 0.5, queue_size: int = 200_000,
                 metadata: dict[str, dict[str, str]] | None = None, poll_s: float = 0.002) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.path, "wb")
        self._w = Writer(self._f, chunk_size=512 * 1024, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="elastic-hil")
        for name, values in (metadata or {}).items():
            self._w.add_metadata(name, {k: str(v) for k, v in values.items()})
        self._channels: dict[str, int] = {}
        self.flush_s = flush_s
        self.count: dict[str, int] = {}
        self._last_flush = time.monotonic()
        self._closed = False
        self._worker = SinkWorker(self._write, "mcap-writer", queue_size, poll_s, on_idle=self._maybe_flush)

    @property
    def dropped(self) -> int:
        return self._worker.dropped

    @property
    def errors(self) -> int:
        return self._worker.errors

    def log(self, topic: str, t_ns: int, obj: Any) -> None:
        self._worker.put((topic, t_ns, obj))

    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._w.register_schema(name=topic.strip("/").replace("/", "_"), encoding="jsonschema", data=_schema(topic))
            cid = self._channels[topic] = self._w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        return cid

    def _write(self, item: tuple[str, int, Any]) -> None:
        topic, t_ns, obj = item
        self._w.add_message(self._channel(topic), log_time=t_ns, data=dumps(obj), publish_time=t_ns)
        self.count[topic] = self.count.get(topic, 0) + 1

    def _maybe_flush(self) -> None:
        if time.monotonic() - self._last_flush >= self.flush_s:
            self._w.flush()
            self._last_flush = time.monotonic()

    def close(self) -> None:
        """Write what is pending, the summary and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._worker.close()
        self._w.finish()
        self._f.close()


def frame_record(msg) -> dict[str, Any]:
    return {"id": msg.arbitration_id, "extended": bool(msg.is_extended_id), "fd": bool(msg.is_fd),
            "dlc": len(msg.data), "data": bytes(msg.data).hex()}
