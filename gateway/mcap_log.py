"""MCAP recording: one file per run, JSON messages with JSON Schemas (Foxglove plots every field),
int-nanosecond log times, written by a separate process so the cycle never waits on the disk.

Topics (SI units; arrays over the observed joints in joint order; ``cycle`` is the robot's):
  /can/rx, /can/tx   {id, extended, fd, dlc, data}          every raw frame (data as hex)
  /measurement       {cycle, theta, tau_j, acc, flags}
  /estimate          {cycle, theta, q, dtheta, dq, ddq, sigma_min}
  /command           {cycle, tau_m, q_d, mode, controller}
  /diagnostics       {cycle, latency_us, compute_us, overruns, frame_errors, state}
  /truth             {cycle, theta, q, dtheta, dq, ddq, tau_j}  (the virtual robot's, via Zenoh)
  /events            {cycle, kind, payload}                   arm/disarm/E-stop/setpoints/gains as applied
Written by a separate process (``McapLog``): chunks flushed every ``flush_s`` (default 0.5 s);
SIGINT/SIGTERM of the gateway finalize the file, and so does a hard kill of the gateway (the writer
sees its pipe close), which loses only the records not yet handed over (about 2 ms).
"""

from __future__ import annotations

import json
import multiprocessing
import signal
import struct
import sys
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
    for k, v in SCHEMAS.get(topic, {}).items():  # a topic without a schema gets an open one
        props[k] = dict(v, **({"description": UNITS[k]} if k in UNITS else {}))
    return json.dumps({"type": "object", "title": topic.strip("/").replace("/", "_"), "properties": props,
                       "required": list(props)}).encode()


_RECORD = struct.Struct("<HQI")  # topic length, log time (ns), data length; then topic, data


class McapLog:
    """Non-blocking MCAP sink. ``log(topic, t_ns, obj)`` only appends to a hand-off; a thread here
    serializes (orjson) and pipes batches to a writer *process* that owns the file.

    Why a process: the MCAP writer costs about 8 us of Python per message and a cycle logs about
    ten; in a thread that time competes for the GIL with the cycle itself. Out of process, the
    file also survives a hard kill of the gateway: the writer sees the pipe close, writes what
    it got and finalizes (summary and index), so a crash loses only the last hand-off (2 ms).
    """

    def __init__(self, path: str | Path, flush_s: float = 0.5, queue_size: int = 200_000,
                 metadata: dict[str, dict[str, str]] | None = None, poll_s: float = 0.002) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        open(self.path, "wb").close()  # a path that cannot be written fails here, not in the writer
        self.flush_s = flush_s
        self.count: dict[str, int] = {}
        ctx = multiprocessing.get_context("spawn")  # nothing of this process's threads or locks
        recv_end, self._conn = ctx.Pipe(duplex=False)
        meta = {name: {k: str(v) for k, v in values.items()} for name, values in (metadata or {}).items()}
        self._proc = ctx.Process(target=write_mcap_from_pipe, args=(str(self.path), flush_s, meta, recv_end),
                                 name="mcap-writer", daemon=False)
        self._proc.start()
        recv_end.close()
        self._batch = bytearray()
        self._closed = False
        self._worker = SinkWorker(self._pack, "mcap-serializer", queue_size, poll_s, on_idle=self._send_batch)

    @property
    def dropped(self) -> int:
        return self._worker.dropped

    @property
    def errors(self) -> int:
        return self._worker.errors

    def log(self, topic: str, t_ns: int, obj: Any) -> None:
        self._worker.put((topic, t_ns, obj))

    def _pack(self, item: tuple[str, int, Any]) -> None:
        topic, t_ns, obj = item
        data, name = dumps(obj), topic.encode()
        self._batch += _RECORD.pack(len(name), t_ns, len(data))
        self._batch += name
        self._batch += data
        self.count[topic] = self.count.get(topic, 0) + 1

    def _send_batch(self) -> None:
        if self._batch:
            batch, self._batch = self._batch, bytearray()
            self._conn.send_bytes(batch)

    def close(self, timeout_s: float = 60.0) -> None:
        """Hand over what is pending; the writer finalizes the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._worker.close()
        try:
            self._conn.send_bytes(b"")  # the end: finalize
        except OSError:
            pass  # the writer is gone; it finalized when the pipe broke
        self._conn.close()
        self._proc.join(timeout_s)
        if self._proc.exitcode not in (0, None):
            self._worker.errors += 1
            self._worker.last_error = f"MCAP writer exited with {self._proc.exitcode}"


def write_mcap_from_pipe(path: str, flush_s: float, metadata: dict[str, dict[str, str]], conn: Any) -> None:
    """The writer process: records from ``conn`` to ``path`` until the end marker or the pipe closes,
    chunks flushed every ``flush_s``; then the summary and index. Deaf to SIGINT and SIGTERM: a
    Ctrl-C or a TERM to the process group must not cut the file before the gateway has finished."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=512 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="", library="elastic-hil")
        for name, values in metadata.items():
            w.add_metadata(name, values)
        channels: dict[str, int] = {}
        last_flush = time.monotonic()
        try:
            while True:
                if conn.poll(flush_s):
                    try:
                        blob = conn.recv_bytes()
                    except EOFError:
                        break
                    if not blob:
                        break
                    try:
                        _write_batch(w, channels, blob)
                    except Exception as exc:  # one bad batch must not cost the rest of the file
                        print(f"mcap writer: a batch was lost: {exc!r}", file=sys.stderr, flush=True)
                if time.monotonic() - last_flush >= flush_s:
                    w.flush()
                    last_flush = time.monotonic()
        finally:
            w.finish()


def _write_batch(w: Writer, channels: dict[str, int], blob: bytes) -> None:
    view, pos, size = memoryview(blob), 0, _RECORD.size
    while pos < len(blob):
        n_topic, t_ns, n_data = _RECORD.unpack_from(blob, pos)
        pos += size
        topic = bytes(view[pos:pos + n_topic]).decode()
        pos += n_topic
        data = bytes(view[pos:pos + n_data])
        pos += n_data
        cid = channels.get(topic)
        if cid is None:
            sid = w.register_schema(name=topic.strip("/").replace("/", "_"), encoding="jsonschema",
                                    data=_schema(topic))
            cid = channels[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        w.add_message(cid, log_time=t_ns, data=data, publish_time=t_ns)


def frame_record(msg) -> dict[str, Any]:
    return {"id": msg.arbitration_id, "extended": bool(msg.is_extended_id), "fd": bool(msg.is_fd),
            "dlc": len(msg.data), "data": bytes(msg.data).hex()}
