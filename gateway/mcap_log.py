"""MCAP recording: one file per run, JSON messages with JSON Schemas (Foxglove plots every field),
int-nanosecond log times, written by a separate process so the cycle never waits on the disk.

Topics (SI units; arrays over the observed joints in joint order; ``cycle`` is the robot's):
  /can/rx, /can/tx   {id, extended, fd, dlc, data}          every raw frame (data as hex)
  /measurement       {cycle, theta, tau_j, acc, flags}
  /estimate          {cycle, theta, q, dtheta, dq, ddq, sigma_min}
  /command           {cycle, tau_m, q_d, mode, controller}
  /diagnostics       {cycle, latency_us, compute_us, overruns, frame_errors, state}
  /truth             {cycle, theta, q, dtheta, dq, ddq, tau_j}  (the virtual robot's, via Zenoh)
  /events            {cycle, kind, payload}                   arm/disarm/E-stop/setpoints/gains as applied,
                                                             faults, CAN controller state changes
  /tf, /accelerometer, /log, /robot_description             Foxglove's schemas (gateway.foxglove_io)
Attachments: the files the run was configured with (configs, DBC, URDF), when given.
Written by a separate process (``McapLog``): chunks flushed every ``flush_s`` (default 0.5 s);
SIGINT/SIGTERM of the gateway finalize the file, and so does a hard kill of the gateway (the writer
sees its pipe close), which loses only the records not yet handed over (about 2 ms).
"""

from __future__ import annotations

import json
import os
import select
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import orjson
from mcap.writer import CompressionType, Writer

from drivers.jsonenc import dumps
from drivers.sink_worker import SinkWorker
from gateway.foxglove_schemas import schema_for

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


def _schema_name(topic: str) -> str:
    return topic.strip("/").replace("/", "_")  # /can/rx -> can_rx


def _schema(topic: str) -> bytes:
    props = {}
    for k, v in SCHEMAS.get(topic, {}).items():  # a topic without a schema gets an open one
        props[k] = dict(v, **({"description": UNITS[k]} if k in UNITS else {}))
    return json.dumps({"type": "object", "title": _schema_name(topic), "properties": props,
                       "required": list(props)}).encode()


WRITER_NICENESS = 10
_FRAME = struct.Struct("<I")  # on the pipe: batch length, then the batch; length 0 ends the file


class McapLog:
    """Non-blocking MCAP sink. ``log(topic, t_ns, obj)`` only appends to a hand-off; a thread here
    serializes (orjson) and pipes batches to a writer *process* (``python -m gateway.mcap_log``)
    that owns the file.

    Why a process: the MCAP writer costs about 8 us of Python per message and a cycle logs about
    ten; in a thread that time competes for the GIL with the cycle itself. Out of process, the
    file also survives a hard kill of the gateway: the writer sees its stdin close, writes what
    it got and finalizes (summary and index), so a crash loses only the last hand-off (2 ms).
    The writer runs in its own session and ignores SIGINT/SIGTERM: a Ctrl-C to the terminal's
    process group reaches the gateway, which then closes the log in order.
    """

    def __init__(self, path: str | Path, flush_s: float = 0.5, queue_size: int = 200_000,
                 metadata: dict[str, dict[str, str]] | None = None, poll_s: float = 0.002,
                 attachments: list[Path] | None = None) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        open(self.path, "wb").close()  # a path that cannot be written fails here, not in the writer
        self.flush_s = flush_s
        self.count: dict[str, int] = {}
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])  # the writer imports this package, installed or not
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self._proc = subprocess.Popen([sys.executable, "-m", "gateway.mcap_log", str(self.path), repr(flush_s)],
                                      stdin=subprocess.PIPE, env=env, start_new_session=True)
        meta = {name: {k: str(v) for k, v in values.items()} for name, values in (metadata or {}).items()}
        self._batch: list[tuple[str, int, Any]] = []
        self._closed = False
        files = [{"name": Path(f).name, "media_type": _media_type(Path(f)), "data": Path(f).read_text()}
                 for f in (attachments or [])]
        self._write_pipe(json.dumps({"metadata": meta, "attachments": files}).encode())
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
        if not isinstance(obj, dict):
            obj = frame_record(obj)  # a raw CAN frame: formatted here, off the cycle thread
        self._batch.append((topic, t_ns, obj))
        self.count[topic] = self.count.get(topic, 0) + 1

    def _send_batch(self) -> None:
        """All records drained since the last batch as one JSON array: one serializer call here
        (the writer process splits it into messages)."""
        if self._batch:
            batch, self._batch = self._batch, []
            self._write_pipe(dumps(batch))

    def _write_pipe(self, blob: bytes | bytearray) -> None:
        """One framed batch to the writer (from the serializer thread: a slow disk never reaches the cycle)."""
        if self._proc.poll() is not None:
            raise OSError(f"the MCAP writer exited with {self._proc.returncode}; records are lost")
        self._proc.stdin.write(_FRAME.pack(len(blob)))
        self._proc.stdin.write(blob)
        self._proc.stdin.flush()

    def close(self, timeout_s: float = 60.0) -> None:
        """Hand over what is pending; the writer finalizes the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if not self._worker.close(timeout_s):  # a writer that stopped reading: do not hang on it
            self._proc.kill()
        try:
            self._proc.stdin.write(_FRAME.pack(0))  # the end: finalize
            self._proc.stdin.close()
        except OSError:
            pass  # the writer is gone; it finalized when its stdin broke
        try:
            self._proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        if self._proc.returncode != 0:
            self._worker.errors += 1
            self._worker.last_error = f"MCAP writer exited with {self._proc.returncode}"
        if self.errors or self.dropped:  # one clear line: the log is not complete
            print(f"mcap: {self.path}: {self.dropped} records dropped (hand-off full), {self.errors} batches "
                  f"not written (last error: {self._worker.last_error or 'none'})", file=sys.stderr, flush=True)


def write_mcap_from_stdin(path: str, flush_s: float) -> None:
    """The writer process: framed batches from stdin to ``path`` until the end marker or EOF,
    chunks flushed every ``flush_s``; then the summary and index."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        os.nice(WRITER_NICENESS)  # where CPUs are few, the control cycle goes first; the log catches up
    except OSError:
        pass
    fd = sys.stdin.buffer.fileno()
    buf = bytearray()
    frames: list[bytes] = []

    def read_more(timeout_s: float) -> bool:
        """Read what is there (waiting up to timeout_s) into frames; False at EOF."""
        ready, _, _ = select.select([fd], [], [], timeout_s)
        if not ready:
            return True
        chunk = os.read(fd, 1 << 20)
        if not chunk:
            return False
        buf.extend(chunk)
        while len(buf) >= _FRAME.size:
            (n,) = _FRAME.unpack_from(buf, 0)
            if len(buf) < _FRAME.size + n:
                break
            frames.append(bytes(buf[_FRAME.size:_FRAME.size + n]))
            del buf[:_FRAME.size + n]
        return True

    open_ = True
    while open_ and not frames:
        open_ = read_more(1.0)
    head = json.loads(frames.pop(0)) if frames else {}
    metadata, attachments = head.get("metadata", {}), head.get("attachments", [])
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=512 * 1024, compression=CompressionType.ZSTD)
        w.start(profile="", library="elastic-hil")
        for name, values in metadata.items():
            w.add_metadata(name, values)
        now_ns = time.time_ns()
        for a in attachments:
            w.add_attachment(create_time=now_ns, log_time=now_ns, name=a["name"], media_type=a["media_type"],
                             data=a["data"].encode())
        channels: dict[str, int] = {}
        last_flush = time.monotonic()
        try:
            while True:
                while frames:
                    blob = frames.pop(0)
                    if not blob:
                        open_ = False
                        break
                    try:
                        _write_batch(w, channels, blob)
                    except Exception as exc:  # one bad batch must not cost the rest of the file
                        print(f"mcap writer: a batch was lost: {exc!r}", file=sys.stderr, flush=True)
                if not open_:
                    break
                open_ = read_more(flush_s)
                if time.monotonic() - last_flush >= flush_s:
                    w.flush()
                    last_flush = time.monotonic()
        finally:
            w.finish()


def _write_batch(w: Writer, channels: dict[str, int], blob: bytes) -> None:
    for topic, t_ns, obj in orjson.loads(blob):
        cid = channels.get(topic)
        if cid is None:
            name, schema = schema_for(topic) or (_schema_name(topic), _schema(topic))
            sid = w.register_schema(name=name, encoding="jsonschema", data=schema)
            cid = channels[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        w.add_message(cid, log_time=t_ns, data=orjson.dumps(obj), publish_time=t_ns)


def _media_type(path: Path) -> str:
    return {".yaml": "application/yaml", ".yml": "application/yaml", ".urdf": "application/xml",
            ".xml": "application/xml", ".json": "application/json", ".json5": "application/json5"}.get(
        path.suffix.lower(), "text/plain")


def frame_record(msg) -> dict[str, Any]:
    return {"id": msg.arbitration_id, "extended": bool(msg.is_extended_id), "fd": bool(msg.is_fd),
            "dlc": len(msg.data), "data": bytes(msg.data).hex()}


if __name__ == "__main__":
    write_mcap_from_stdin(sys.argv[1], float(sys.argv[2]))
