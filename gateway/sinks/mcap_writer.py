"""The MCAP writer process (``python -m gateway.sinks.mcap_writer PATH FLUSH_S``): framed batches of
records from its stdin into one MCAP file, chunks flushed every ``flush_s``, then the summary and
index. A disk that fails: the file is cut back to its last complete chunk, one stderr line, exit
status WRITER_DISK_FAILED. The gateway's side is gateway.sinks.mcap_client."""

from __future__ import annotations

import json
import os
import select
import signal
import sys
import time
from typing import Any, Callable

import orjson
from mcap.writer import CompressionType, Writer

from gateway.sinks.foxglove_schemas import schema_for
from gateway.sinks.mcap_format import LOG_CUT, PIPE_FRAME, WRITER_DISK_FAILED, schema_name
from gateway.sinks.mcap_format import schema as topic_schema

WRITER_NICENESS = 10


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
        while len(buf) >= PIPE_FRAME.size:
            (n,) = PIPE_FRAME.unpack_from(buf, 0)
            if len(buf) < PIPE_FRAME.size + n:
                break
            frames.append(bytes(buf[PIPE_FRAME.size:PIPE_FRAME.size + n]))
            del buf[:PIPE_FRAME.size + n]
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
    _close_cut_file(f.fileno(), good_end, reason)
    print(f"mcap writer: {reason}; the gateway runs on without its log", file=sys.stderr, flush=True)
    sys.stdout.write(reason)
    sys.stdout.flush()
    os._exit(WRITER_DISK_FAILED)  # not sys.exit: closing the file would try to flush what did not fit


def cut_file_tail(reason: str) -> bytes:
    """What closes a file cut back after a disk failure, in the few bytes the cut freed: a Metadata
    record ``LOG_CUT`` saying why, DataEnd, a Footer without a summary and the closing magic. Any MCAP
    reader then reads it (the mcap package's defaults included: a footer without a summary sends
    them through the file from its start), and ours names the cut."""
    from mcap.data_stream import RecordBuilder
    from mcap.records import DataEnd, Footer, Metadata
    from mcap.writer import MCAP0_MAGIC

    b = RecordBuilder()
    Metadata(name=LOG_CUT, metadata={"reason": reason}).write(b)
    DataEnd(data_section_crc=0).write(b)  # 0: not computed (the spec's value for "none")
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(b)
    return b.end() + MCAP0_MAGIC


def _close_cut_file(fd: int, good_end: int, reason: str) -> None:
    """Append the cut file's closing records; where even they do not fit, leave the file as cut."""
    tail = cut_file_tail(reason[:512])
    try:
        if os.pwrite(fd, tail, good_end) != len(tail):
            raise OSError("short write")
        os.fsync(fd)
    except OSError:
        try:
            os.ftruncate(fd, good_end)
        except OSError:
            pass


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
                name, schema = schema_for(topic) or (schema_name(topic), topic_schema(topic))
                sid = w.register_schema(name=name, encoding="jsonschema", data=schema)
                cid = channels[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            w.add_message(cid, log_time=t_ns, data=orjson.dumps(obj), publish_time=t_ns)
            after_message()
        except OSError:
            raise
        except Exception as exc:
            lost["records"] += 1
            lost["last"] = repr(exc)


if __name__ == "__main__":
    write_mcap_from_stdin(sys.argv[1], float(sys.argv[2]))
