"""Reading a run's MCAP back with every CRC checked: a corrupt chunk or a file cut short is named,
never read as if it were whole (``read_mcap``)."""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gateway.sinks.mcap_format import LOG_CUT

class McapFileError(ValueError):
    """An MCAP that cannot be read in full: the message says where and why (one line)."""


@dataclass
class McapContents:
    """What ``read_mcap`` found: messages in file order, the metadata records, and whether the file
    was finalized (a file cut short by a full disk or a kill has no summary; one the writer cut after
    a disk failure ends with a ``LOG_CUT`` metadata record saying why)."""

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
                    out.finalized = LOG_CUT not in out.metadata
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
    if LOG_CUT in out.metadata and not allow_truncated:  # closed by the writer after a disk failure
        raise McapFileError(f"{path}: ends after {where()} without its summary: not finalized (the writer cut "
                            f"it: {out.metadata[LOG_CUT].get('reason', '')}); {len(out.messages)} messages before it")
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
