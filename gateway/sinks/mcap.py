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
  /tf, /accelerometer, /log, /robot_description             Foxglove's schemas (gateway.sinks.foxglove_bridge)
Attachments: the files the run was configured with (configs, DBC, URDF), when given.
Written by a separate process (``McapLog``): chunks flushed every ``flush_s`` (default 0.5 s);
SIGINT/SIGTERM of the gateway finalize the file, and so does a hard kill of the gateway (the writer
sees its pipe close), which loses only the records not yet handed over (about 2 ms).

A disk that fails (full, a file-size limit, an I/O error): the writer cuts the file back to the end
of its last complete chunk, says so in one stderr line and exits; the gateway keeps running (its
``McapLog.failure`` says why, and the cycle logs one ``log_failed`` event on Zenoh). The file is a
readable MCAP up to that chunk, without a summary (``read_mcap`` reads it and says it ends early).
A record that cannot be serialized is dropped alone (counted), never with the records beside it.
Chunk, data-section and summary CRCs are written; ``read_mcap`` checks them and names a bad chunk.
"""

from __future__ import annotations

import json
import os
import zlib
from dataclasses import dataclass, field
import select
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

import orjson
from mcap.writer import CompressionType, Writer

from plumbing.jsonenc import dumps
from plumbing.sink_worker import SinkWorker
from gateway.sinks.foxglove_schemas import schema_for
from gateway.sinks.records import cycle_records

_CYCLE = "<cycle>"  # the topic of a hand-off that is one cycle's four records (McapLog.log_cycle)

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
WRITER_DISK_FAILED = 3  # the writer's exit status when the file could not be written


def check_log_path(path: str | Path, where: str = "--log") -> Path:
    """A path an MCAP can be written to, checked before anything is opened: an existing folder, not a
    directory itself, writable (a file that does not exist yet is not left behind)."""
    p = Path(path)
    if p.is_dir():
        raise ValueError(f"{where} {p}: is a directory; give a file name, e.g. {p / 'run.mcap'}")
    if not p.parent.is_dir():
        raise ValueError(f"{where} {p}: the folder {p.parent} does not exist")
    if p.exists() and not p.is_file():
        raise ValueError(f"{where} {p}: not a regular file")
    try:
        if os.statvfs(p.parent).f_blocks == 0:  # /proc, /sys: files there are the kernel's, not storage
            raise ValueError(f"{where} {p}: {p.parent} is on a file system that stores no files (like /proc)")
    except OSError:
        pass
    existed = p.exists()
    try:
        fd = os.open(p, os.O_WRONLY | os.O_CREAT, 0o644)  # no O_TRUNC: a check destroys nothing
        os.close(fd)
    except OSError as exc:
        raise ValueError(f"{where} {p}: cannot be written: {exc.strerror or exc}") from None
    if not existed:
        p.unlink(missing_ok=True)
    return p


REALTIME_QUEUE = 200_000  # records (~10 a cycle): a 20 s stall of the serializer before anything drops
LOSSLESS_QUEUE = 10_000  # records: 1 s of a lock-step run's records ahead of the serializer at most


class McapLog:
    """Non-blocking MCAP sink. ``log(topic, t_ns, obj)`` only appends to a hand-off; a thread here
    serializes (orjson) and pipes batches to a writer *process* (``python -m gateway.sinks.mcap``)
    that owns the file.

    Why a process: the MCAP writer costs about 8 us of Python per message and a cycle logs about
    ten; in a thread that time competes for the GIL with the cycle itself. Out of process, the
    file also survives a hard kill of the gateway: the writer sees its stdin close, writes what
    it got and finalizes (summary and index), so a crash loses only the last hand-off (2 ms).
    The writer runs in its own session and ignores SIGINT/SIGTERM: a Ctrl-C to the terminal's
    process group reaches the gateway, which then closes the log in order.
    """

    def __init__(self, path: str | Path, flush_s: float = 0.5, queue_size: int | None = None,
                 metadata: dict[str, dict[str, str]] | None = None, poll_s: float = 0.002,
                 attachments: list[Path] | None = None, lossless: bool = False) -> None:
        """``lossless`` (lock-step, replay): the cycle waits for room in a hand-off of
        ``LOSSLESS_QUEUE`` records instead of dropping; real time: never waits, drops beyond
        ``REALTIME_QUEUE`` records (about 20 s of records) and counts them."""
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        open(self.path, "wb").close()  # a path that cannot be written fails here, not in the writer
        self.flush_s = flush_s
        self.count: dict[str, int] = {}
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[1])  # the writer imports this package, installed or not
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self._proc = subprocess.Popen([sys.executable, "-m", "gateway.sinks.mcap", str(self.path), repr(flush_s)],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, start_new_session=True)
        self.failure: str | None = None  # why the file stopped being written (the writer's own words)
        self.serialize_errors = 0  # records dropped alone because they could not be serialized
        self._failure_taken = False
        self.lost_records = 0  # handed over after the writer stopped
        meta = {name: {k: str(v) for k, v in values.items()} for name, values in (metadata or {}).items()}
        self._batch: list[tuple[str, int, Any]] = []
        self._closed = False
        files = [{"name": Path(f).name, "media_type": _media_type(Path(f)), "data": Path(f).read_text()}
                 for f in (attachments or [])]
        self._write_pipe(json.dumps({"metadata": meta, "attachments": files}).encode())
        if queue_size is None:
            queue_size = LOSSLESS_QUEUE if lossless else REALTIME_QUEUE
        self._worker = SinkWorker(self._pack, "mcap-serializer", queue_size, poll_s, on_idle=self._send_batch,
                                  wait_when_full=lossless)

    @property
    def dropped(self) -> int:
        return self._worker.dropped

    @property
    def errors(self) -> int:
        """Batches and records that did not reach the file (those after a disk failure included)."""
        return self._worker.errors + self.lost_records

    def log(self, topic: str, t_ns: int, obj: Any) -> None:
        self._worker.put((topic, t_ns, obj))

    def log_cycle(self, t_ns: int, cycle: tuple) -> None:
        """One cycle's /measurement, /estimate, /command and /diagnostics as one hand-off: the tuple of
        gateway.sinks.records, made into the four records by this log's thread (one item of the queue)."""
        self._worker.put((_CYCLE, t_ns, cycle))

    def _pack(self, item: tuple[str, int, Any]) -> None:
        if self.failure is not None:
            self.lost_records += 1  # the file is closed for good (see failure)
            return
        topic, t_ns, obj = item
        if topic is _CYCLE:
            for name, rec in cycle_records(obj):
                topic = f"/{name}"
                self._batch.append((topic, t_ns, rec))
                self.count[topic] = self.count.get(topic, 0) + 1
            return
        if not isinstance(obj, dict):
            obj = frame_record(obj)  # a raw CAN frame: formatted here, off the cycle thread
        self._batch.append((topic, t_ns, obj))
        self.count[topic] = self.count.get(topic, 0) + 1

    def _send_batch(self) -> None:
        """All records drained since the last batch as one JSON array (the writer process splits it
        into messages): one serializer call; only a batch that fails is redone record by record, so
        a record that cannot be serialized loses only itself."""
        if self._batch and self.failure is None:
            batch, self._batch = self._batch, []
            try:
                blob = dumps(batch)
            except (TypeError, ValueError):  # orjson.JSONEncodeError is a TypeError
                blob = b"[" + b",".join(self._each_serialized(batch)) + b"]"
            self._write_pipe(blob)
        elif self.failure is not None:
            self._batch.clear()  # the file is closed for good: nothing to hand over
        self._check_writer()

    def _each_serialized(self, batch: list[tuple[str, int, Any]]) -> list[bytes]:
        out = []
        for topic, t_ns, obj in batch:
            try:
                out.append(dumps([topic, t_ns, obj]))
            except (TypeError, ValueError) as exc:
                self.serialize_errors += 1
                self.count[topic] -= 1
                self._worker.errors += 1
                self._worker.last_error = f"a {topic} record at {t_ns} ns not serializable, dropped alone: {exc}"
        return out

    def take_failure(self) -> str | None:
        """The disk failure, the first time it is asked for after it happened (the cycle logs it once)."""
        if self.failure is None or self._failure_taken:
            return None
        self._failure_taken = True
        return self.failure

    def _check_writer(self) -> None:
        """A writer that exited before the end: the disk failed (its reason on its stdout)."""
        if self.failure is None and self._proc.poll() is not None and not self._closed:
            reason = (self._proc.stdout.read() or b"").decode(errors="replace").strip()
            if not reason:  # killed (OOM, a signal): it could not say so itself
                reason = f"the MCAP writer exited with {self._proc.returncode}; records from now on are not written"
                print(f"mcap: {self.path}: {reason}", file=sys.stderr, flush=True)
            self.failure = reason

    def _write_pipe(self, blob: bytes | bytearray) -> None:
        """One framed batch to the writer (from the serializer thread: a slow disk never reaches the cycle)."""
        if self._proc.poll() is not None:
            self._check_writer()
            raise OSError(f"the MCAP writer exited with {self._proc.returncode}; records are lost")
        try:
            self._proc.stdin.write(_FRAME.pack(len(blob)))
            self._proc.stdin.write(blob)
            self._proc.stdin.flush()
        except BrokenPipeError:  # it exited between the check and the write
            self._proc.wait()
            self._check_writer()
            raise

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
        if self._proc.returncode != 0 and self.failure is None:
            self._worker.errors += 1
            self._worker.last_error = f"MCAP writer exited with {self._proc.returncode}"
            reason = (self._proc.stdout.read() or b"").decode(errors="replace").strip()
            if reason:  # the disk failed while the writer caught up after the last cycle: its own words
                self.failure = reason
                return
        if self.failure is not None:
            return  # the writer said why, once, when it happened
        if self.errors or self.dropped:  # one clear line: the log is not complete
            print(f"mcap: {self.path}: {self.dropped} records dropped (hand-off full), {self.errors} records or "
                  f"batches not written (last error: {self._worker.last_error or 'none'})", file=sys.stderr, flush=True)


def write_mcap_from_stdin(path: str, flush_s: float) -> None:
    """The writer process: framed batches from stdin to ``path`` until the end marker or EOF,
    chunks flushed every ``flush_s``; then the summary and index."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # past a file-size limit: an EFBIG error, handled, not a kill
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
    f = open(path, "wb")
    good_end = 0  # where the last record known to be on disk ends: the file is cut back to it on failure
    lost = {"records": 0, "last": ""}
    try:
        w = Writer(f, chunk_size=512 * 1024, compression=CompressionType.ZSTD, enable_data_crcs=True)
        w.start(profile="", library="elastic-hil")
        for name, values in metadata.items():
            w.add_metadata(name, values)
        now_ns = time.time_ns()
        for a in attachments:
            w.add_attachment(create_time=now_ns, log_time=now_ns, name=a["name"], media_type=a["media_type"],
                             data=a["data"].encode())
        f.flush()
        good_end = f.tell()
        channels: dict[str, int] = {}
        last_flush = time.monotonic()

        def chunk_written() -> None:
            """After every message: a chunk that went out is on disk now, or the error shows. Per
            message, not per batch: a batch of many chunks cut back to its start on a full disk
            would lose every chunk of it that fitted."""
            nonlocal good_end
            if f.tell() != good_end:
                f.flush()
                good_end = f.tell()
        while True:
            while frames:
                blob = frames.pop(0)
                if not blob:
                    open_ = False
                    break
                _write_batch(w, channels, blob, lost, chunk_written)
            if not open_:
                break
            open_ = read_more(flush_s)
            if time.monotonic() - last_flush >= flush_s:
                w.flush()
                f.flush()  # to the OS now: a full disk shows within flush_s, not at the end
                good_end = f.tell()
                last_flush = time.monotonic()
        w.finish()
        f.close()
    except OSError as exc:  # ENOSPC, EFBIG (a file-size limit), EIO: keep what is complete, say so once
        _disk_failed(path, f, good_end, exc)
    if lost["records"]:
        print(f"mcap writer: {path}: {lost['records']} records could not be written and were dropped alone "
              f"(last: {lost['last']})", file=sys.stderr, flush=True)


def _disk_failed(path: str, f, good_end: int, exc: OSError) -> None:
    """Cut the file back to its last complete record (truncating needs no space), tell the user on
    stderr and the gateway on stdout, and exit: the gateway runs on without its log."""
    try:
        os.ftruncate(f.fileno(), good_end)
        cut = f"cut back to {good_end} bytes, readable up to there"
    except OSError as exc2:
        cut = f"could not be cut back to {good_end} bytes ({exc2.strerror})"
    reason = f"writing {path} failed: {exc.strerror or exc} (errno {exc.errno}); recording stopped, the file {cut}"
    print(f"mcap writer: {reason}; the gateway runs on without its log", file=sys.stderr, flush=True)
    sys.stdout.write(reason)
    sys.stdout.flush()
    os._exit(WRITER_DISK_FAILED)  # not sys.exit: closing the file would try to flush what did not fit


def _write_batch(w: Writer, channels: dict[str, int], blob: bytes, lost: dict[str, Any],
                 after_message: Callable[[], None] = lambda: None) -> None:
    """One batch, message by message: a record that cannot be written costs only itself (an I/O
    error is the disk's, not the record's: it goes up)."""
    try:
        records = orjson.loads(blob)
    except orjson.JSONDecodeError as exc:
        lost["records"] += 1
        lost["last"] = f"a batch that is not JSON: {exc}"
        return
    for rec in records:
        try:
            topic, t_ns, obj = rec
            cid = channels.get(topic)
            if cid is None:
                name, schema = schema_for(topic) or (_schema_name(topic), _schema(topic))
                sid = w.register_schema(name=name, encoding="jsonschema", data=schema)
                cid = channels[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            w.add_message(cid, log_time=t_ns, data=orjson.dumps(obj), publish_time=t_ns)
            after_message()
        except OSError:
            raise
        except Exception as exc:
            lost["records"] += 1
            lost["last"] = repr(exc)


class McapFileError(ValueError):
    """An MCAP that cannot be read in full: the message says where and why (one line)."""


@dataclass
class McapContents:
    """What ``read_mcap`` found: messages in file order, the metadata records, and whether the file
    was finalized (a file cut short by a full disk or a kill has no summary)."""

    messages: list[tuple[str, int, bytes]] = field(default_factory=list)  # (topic, log_time ns, data)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    chunks: int = 0
    finalized: bool = False


def read_mcap(path: str | Path, topics: set[str] | None = None, allow_truncated: bool = False) -> McapContents:
    """Read an MCAP from start to end, checking every CRC it carries: each chunk's (naming the bad
    chunk), the data section's and the summary's, and each chunk's message index against the chunk.
    A file that ends early raises (naming the byte and what was read) unless ``allow_truncated``."""
    from mcap.exceptions import EndOfFile, InvalidMagic, McapError
    from mcap.records import Channel, Chunk, DataEnd, Footer, Message, MessageIndex, Metadata
    from mcap.stream_reader import CRCValidationError, StreamReader

    path = Path(path)
    out = McapContents()
    channels: dict[int, str] = {}
    chunk_at = 0  # file offset where the current chunk ends
    record_end = 0  # where the last complete record ends
    expected_index: dict[int, list[tuple[int, int]]] = {}  # the last chunk's messages, per channel
    got_index: dict[int, list[tuple[int, int]]] = {}

    def where() -> str:
        return f"chunk {out.chunks} (ending at byte {chunk_at})" if out.chunks else "the file's start"

    def check_index() -> None:
        if expected_index and {c: sorted(v) for c, v in got_index.items()} != \
                {c: sorted(v) for c, v in expected_index.items()}:
            raise McapFileError(f"{path}: {where()}: its message index does not match the chunk's messages")
        expected_index.clear()
        got_index.clear()

    try:
        size = path.stat().st_size
        with open(path, "rb") as f:
            reader = StreamReader(f, validate_crcs=True, emit_chunks=True, record_size_limit=1 << 30)
            for record in reader.records:
                record_end = reader._stream.count
                if not isinstance(record, MessageIndex):
                    check_index()
                if isinstance(record, Chunk):
                    out.chunks += 1
                    chunk_at = reader._stream.count
                    try:
                        inner = _chunk_records(record)
                    except CRCValidationError as exc:
                        raise McapFileError(f"{path}: chunk {out.chunks} (ending at byte {chunk_at}, log times "
                                            f"{record.message_start_time}..{record.message_end_time} ns) is "
                                            f"corrupt: {exc}") from None
                    except Exception as exc:  # a corrupt length or compressed stream
                        raise McapFileError(f"{path}: chunk {out.chunks} (ending at byte {chunk_at}) is corrupt: "
                                            f"{type(exc).__name__}: {exc}") from None
                    for offset, r in inner:
                        if isinstance(r, Channel):
                            channels[r.id] = r.topic
                        elif isinstance(r, Message):
                            expected_index.setdefault(r.channel_id, []).append((r.log_time, offset))
                            if r.channel_id not in channels:
                                raise McapFileError(f"{path}: chunk {out.chunks}: a message on unknown channel "
                                                    f"{r.channel_id}")
                            if topics is None or channels[r.channel_id] in topics:
                                out.messages.append((channels[r.channel_id], r.log_time, r.data))
                elif isinstance(record, MessageIndex):
                    got_index[record.channel_id] = list(record.records)
                elif isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Metadata):
                    out.metadata[record.name] = dict(record.metadata)
                elif isinstance(record, DataEnd):
                    check_index()
                elif isinstance(record, Footer):
                    _check_summary_crc(path, record, size)
                    out.finalized = True
    except McapFileError:
        raise
    except EndOfFile:
        if allow_truncated:
            return out
        how = "after" if record_end == size else f"inside a record at byte {record_end} of {size}, after"
        raise McapFileError(f"{path}: ends {how} {where()} without its summary: not finalized (a full disk or a "
                            f"killed writer); {len(out.messages)} messages before it") from None
    except CRCValidationError as exc:
        raise McapFileError(f"{path}: the data section's CRC does not match (a corrupt byte outside the chunks' "
                            f"own CRCs, after {where()}): {exc}") from None
    except InvalidMagic:
        raise McapFileError(f"{path}: not an MCAP file (bad magic bytes)") from None
    except (McapError, ValueError, UnicodeDecodeError, struct.error, OverflowError, MemoryError) as exc:
        raise McapFileError(f"{path}: corrupt record after {where()}: {type(exc).__name__}: {exc}") from None
    except OSError as exc:
        raise McapFileError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return out


def _chunk_records(chunk) -> list[tuple[int, Any]]:
    """The records of a chunk with their offsets in its uncompressed data (what a message index
    lists); the chunk's CRC checked first."""
    from mcap.opcode import Opcode
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import get_chunk_data_stream

    stream, length = get_chunk_data_stream(chunk, validate_crc=True)
    out: list[tuple[int, Any]] = []
    while stream.count < length:
        at = stream.count
        opcode = stream.read1()
        n = stream.read8()
        if opcode == Opcode.CHANNEL:
            out.append((at, Channel.read(stream)))
        elif opcode == Opcode.MESSAGE:
            out.append((at, Message.read(stream, n)))
        elif opcode == Opcode.SCHEMA:
            out.append((at, Schema.read(stream)))
        else:
            stream.read(n)
    return out


def _check_summary_crc(path: Path, footer, size: int) -> None:
    """The footer's CRC over the summary section (chunk indexes, statistics): a flip there would
    mislead a seeking reader (Foxglove) though a streaming one never looks at it."""
    if footer.summary_crc == 0 or footer.summary_start == 0:
        return
    end = size - 8 - 4  # the bytes before the footer's own CRC field and the closing magic
    with open(path, "rb") as f:
        f.seek(footer.summary_start)
        data = f.read(end - footer.summary_start)
    if zlib.crc32(data) != footer.summary_crc:
        raise McapFileError(f"{path}: the summary section's CRC does not match (bytes {footer.summary_start}.."
                            f"{end}: chunk index or statistics corrupt)")


def _media_type(path: Path) -> str:
    return {".yaml": "application/yaml", ".yml": "application/yaml", ".urdf": "application/xml",
            ".xml": "application/xml", ".json": "application/json", ".json5": "application/json5"}.get(
        path.suffix.lower(), "text/plain")


def frame_record(msg) -> dict[str, Any]:
    """A CAN frame's record: from a Message (received) or (id, data, fd) (sent: standard IDs only)."""
    if type(msg) is tuple:
        cid, data, fd = msg
        return {"id": cid, "extended": False, "fd": bool(fd), "dlc": len(data), "data": bytes(data).hex()}
    return {"id": msg.arbitration_id, "extended": bool(msg.is_extended_id), "fd": bool(msg.is_fd),
            "dlc": len(msg.data), "data": bytes(msg.data).hex()}


if __name__ == "__main__":
    write_mcap_from_stdin(sys.argv[1], float(sys.argv[2]))
