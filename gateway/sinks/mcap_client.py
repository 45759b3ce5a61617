"""MCAP recording, the gateway's side: one file per run, JSON messages with JSON Schemas (Foxglove plots every field),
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
sees its pipe close), which loses only the records not yet handed over (the last few cycles).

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
import subprocess
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from gateway.sinks.mcap_format import PIPE_FRAME, frame_record, media_type
from gateway.sinks.records import cycle_records
from plumbing.jsonenc import dumps
from plumbing.sink_worker import SinkWorker

if TYPE_CHECKING:
    from robot_model.description import RobotDescription

_CYCLE = "<cycle>"  # the topic of a hand-off that is one cycle's four records (McapLog.log_cycle)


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
    serializes (orjson) and pipes batches to a writer *process* (``python -m gateway.sinks.mcap_writer``)
    that owns the file.

    Why a process: the MCAP writer's Python per message, times the ten messages a cycle logs,
    would in a thread compete for the GIL with the cycle itself. Out of process, the
    file also survives a hard kill of the gateway: the writer sees its stdin close, writes what
    it got and finalizes (summary and index), so a crash loses only the last hand-off.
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
        self._proc = subprocess.Popen([sys.executable, "-m", "gateway.sinks.mcap_writer", str(self.path), repr(flush_s)],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, start_new_session=True)
        self.failure: str | None = None  # why the file stopped being written (the writer's own words)
        self.serialize_errors = 0  # records dropped alone because they could not be serialized
        self._failure_taken = False
        self.lost_records = 0  # handed over after the writer stopped
        meta = {name: {k: str(v) for k, v in values.items()} for name, values in (metadata or {}).items()}
        self._batch: list[tuple[str, int, Any]] = []
        self._closed = False
        files = [{"name": Path(f).name, "media_type": media_type(Path(f)), "data": Path(f).read_text()}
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
            self._proc.stdin.write(PIPE_FRAME.pack(len(blob)))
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
            self._proc.stdin.write(PIPE_FRAME.pack(0))  # the end: finalize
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


def run_files(gateway_config_path: Path, desc: "RobotDescription", dbc_path: Path) -> list[Path]:
    """The files a run was configured with, to attach to its MCAP (what a reader needs to redo it)."""
    # a scenario's gateway config is named "<scenario file> (gateway)": the file is the scenario
    files = [Path(str(gateway_config_path).split(" (")[0]), Path(desc.source), Path(dbc_path)]
    if desc.urdf_path is not None:
        files.append(Path(desc.urdf_path))
    return [f for f in files if f.is_file()]
