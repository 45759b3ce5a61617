"""MCAP files under failure: a disk that fills, a record that cannot be serialized, a log path that
cannot be written, a file corrupted or cut short. Real files, a real writer process, a real limit."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from gateway.sinks.mcap_reader import McapFileError, read_mcap
from gateway.sinks.mcap_client import McapLog

ROOT = Path(__file__).resolve().parents[2]


def _cli(capsys, *argv: str) -> tuple[int, str]:
    """The ``elastic-hil`` command line, in this process: (exit status, stderr)."""
    from elastic_hil.cli import main

    capsys.readouterr()
    rc = main(list(argv))
    return rc, capsys.readouterr().err

FULL_DISK_RUN = textwrap.dedent("""
    import json, resource, sys
    from pathlib import Path
    from elastic_hil.app import run_in_process
    from gateway.config import load_gateway_config
    from virtual_robot.config import load_robot_config
    path, limit, cycles = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
    # a disk with `limit` bytes left, for this process and its writer: past it a write fails (EFBIG)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
    events = []
    def hook(k, robot, gateway, stop):
        if k == 0:  # the cycle's events as a Zenoh client would see them
            gateway.publish = lambda name, rec: events.append(rec) if name == "events" else None
    run = run_in_process(load_robot_config("configs/robot.yaml"), load_gateway_config("configs/gateway.yaml"),
                         cycles, path, channel="full-disk", robot_hook=hook)
    print(json.dumps({"cycles": run.gateway.stats.cycles, "state": run.gateway.state.value,
                      "failure": run.mcap.failure, "events": [e for e in events if e["kind"] == "log_failed"]}))
""")


def test_a_full_disk_stops_the_log_at_once_and_the_gateway_runs_on(tmp_path) -> None:
    # room for the attachments and the first chunk (~160 kB); the writer may lag the lock-step run by
    # its bounded hand-off (10,000 records, ~1000 cycles) and a pipe read: the limit is hit well before the end
    path, limit, cycles = tmp_path / "full.mcap", 400_000, 4000
    proc = subprocess.run([sys.executable, "-c", FULL_DISK_RUN, str(path), str(limit), str(cycles)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["cycles"] == cycles and out["state"] == "ACTIVE"  # the cycle never noticed, but for one event
    assert "File too large" in out["failure"] and "recording stopped" in out["failure"]
    [event] = out["events"]  # one event, in the cycle after the failure, not at close
    assert event["payload"]["reason"] == out["failure"] and event["cycle"] < cycles - 100
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len([ln for ln in lines if "recording stopped" in ln]) == 1 and "Traceback" not in proc.stderr, lines
    # the file: cut back to its last complete record, every CRC in it good, readable up to there
    assert 0 < path.stat().st_size <= limit
    with pytest.raises(McapFileError, match="without its summary: not finalized"):
        read_mcap(path)
    contents = read_mcap(path, allow_truncated=True)
    commands = [json.loads(d)["cycle"] for t, _, d in contents.messages if t == "/command"]
    assert contents.chunks >= 1 and len(commands) > 100 and commands == list(range(commands[0], commands[-1] + 1))
    assert commands[-1] < event["cycle"]
    assert "recording stopped" in contents.metadata["elastic-hil.log_cut"]["reason"]
    # a reader that is not ours, with its defaults, reads the same messages up to the cut
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        theirs = [(c.topic, m.log_time, m.data) for _, c, m in make_reader(f).iter_messages()]
    assert sorted(theirs) == sorted(contents.messages)  # (the same records; their order within a chunk may differ)


def test_a_record_that_cannot_be_serialized_loses_only_itself(tmp_path) -> None:
    path = tmp_path / "r.mcap"
    log = McapLog(path, flush_s=0.05, poll_s=0.2)  # a slow drain: the three records share one batch
    log.log("/events", 1, {"cycle": 1, "kind": "a", "payload": {}})
    log.log("/events", 2, {"cycle": 2, "kind": "b", "payload": {"n": 2 ** 70}})  # past orjson's 64-bit ints
    log.log("/events", 3, {"cycle": 3, "kind": "c", "payload": {}})
    log.close()
    kinds = [json.loads(d)["kind"] for _, _, d in read_mcap(path).messages]
    assert kinds == ["a", "c"] and log.serialize_errors == 1 and log.count["/events"] == 2


@pytest.mark.parametrize("bad", ["missing/run.mcap", "/proc/run.mcap", ".", "/dev/null"])
def test_a_log_path_that_cannot_be_written_is_one_line_and_exit_2_before_the_bus(tmp_path, capsys, bad) -> None:
    log = str(tmp_path / bad) if not bad.startswith("/") else bad
    # an interface that does not exist: had the bus been opened first, its error would be the one seen
    rc, err = _cli(capsys, "gateway", "--no-zenoh", "--log", log, "-i", "no-such-interface")
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and "--log" in lines[0] and "interface" not in lines[0], lines
    assert not (tmp_path / "missing").exists()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> Path:
    from elastic_hil.app import run_in_process
    from gateway.config import load_gateway_config
    from virtual_robot.config import load_robot_config

    path = tmp_path_factory.mktemp("mcap") / "run.mcap"
    run_in_process(load_robot_config(ROOT / "configs" / "robot.yaml"),
                   load_gateway_config(ROOT / "configs" / "gateway.yaml"), 1200, path, channel="mcap-files")
    return path


def _chunk_spans(path: Path) -> list[tuple[int, int]]:
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    spans, start = [], 0
    with open(path, "rb") as f:
        reader = StreamReader(f, emit_chunks=True)
        for record in reader.records:
            end = reader._stream.count
            if isinstance(record, Chunk):
                spans.append((start, end))
            start = end
    return spans


def test_every_byte_flip_is_refused_and_a_bad_chunk_is_named(recorded, tmp_path, capsys) -> None:
    data = recorded.read_bytes()
    spans = _chunk_spans(recorded)
    assert len(spans) >= 3
    # nine places spread over the file (header, chunks, indexes, summary, footer) and the middle of chunk 3
    places = [len(data) * i // 9 for i in range(9)] + [len(data) - 9, (spans[2][0] + spans[2][1]) // 2]
    flipped = tmp_path / "flipped.mcap"
    for pos in places:
        b = bytearray(data)
        b[pos] ^= 0x10
        flipped.write_bytes(bytes(b))
        with pytest.raises(McapFileError) as exc:
            read_mcap(flipped)
        if spans[2][0] <= pos < spans[2][1]:
            assert "chunk 3 " in str(exc.value)
    rc, err = _cli(capsys, "replay", str(flipped))  # the last one: inside chunk 3
    assert rc == 2 and err.count("\n") == 1 and "chunk 3 " in err, err


def test_a_truncated_file_is_one_line_and_a_nonzero_exit(recorded, tmp_path, capsys) -> None:
    data = recorded.read_bytes()
    cut = tmp_path / "cut.mcap"
    for n in (len(data) // 2, len(data) - 20, 5):
        cut.write_bytes(data[:n])
        rc, err = _cli(capsys, "replay", str(cut))
        assert rc != 0 and err.count("\n") == 1 and "Traceback" not in err, err
        assert "not finalized" in err or "corrupt" in err
    assert _cli(capsys, "replay", str(recorded))[0] == 0  # and the whole file still replays bit for bit
