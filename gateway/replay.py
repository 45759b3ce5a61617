"""Offline replay: re-run assembler, observer and controller on recorded frames.

Sources: an MCAP written by the gateway (its /can/rx frames and /events), or a candump / ASC / BLF
log read through python-can's ``LogReader``. The gateway sees the recorded receive times as its
clock, so a replay of an MCAP under the same config reproduces the recorded /estimate bit for bit.
An MCAP is read with every CRC checked (``gateway.mcap_log.read_mcap``): a corrupt chunk or a file
cut short is one ``McapFileError`` naming where, before anything is replayed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator

import can

from drivers.frames import FrameDatabase
from drivers.jsonenc import dumps
from gateway.config import GatewayConfig
from gateway.mcap_log import McapFileError, read_mcap
from gateway.runtime import Gateway


class _DiscardBus(can.BusABC):
    """Where the replayed gateway's commands go: nowhere (a replay must not drive a robot)."""

    def __init__(self) -> None:
        super().__init__(channel="replay")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        return None

    def _recv_internal(self, timeout: float | None):
        return None, False


@dataclass
class ReplayResult:
    replayed: list[dict[str, Any]] = field(default_factory=list)
    recorded: list[dict[str, Any]] = field(default_factory=list)

    def identical(self) -> int:
        """How many recorded /estimate messages the replay reproduced exactly (same JSON)."""
        rec = {r["cycle"]: json.dumps(r, sort_keys=True) for r in self.recorded}
        return sum(1 for r in self.replayed if rec.get(r["cycle"]) == json.dumps(r, sort_keys=True))


def mcap_metadata(path: Path, name: str) -> dict[str, str]:
    return read_mcap(path, topics=set()).metadata.get(name, {})


def _mcap_frames(path: Path) -> tuple[list[tuple[float, can.Message]], list[dict], list[dict], dict]:
    """Frames, events, estimates and metadata of a gateway MCAP, every CRC checked first: a corrupt
    or truncated file is one ``McapFileError`` naming the chunk or byte, never a replay of bad data."""
    contents = read_mcap(path, topics={"/can/rx", "/events", "/estimate"})
    frames, events, estimates = [], [], []
    for topic, log_time, data in contents.messages:
        try:
            obj = json.loads(data)
            if topic == "/can/rx":
                frames.append((log_time / 1e9, can.Message(arbitration_id=obj["id"], data=bytes.fromhex(obj["data"]),
                                                           is_extended_id=obj["extended"], is_fd=obj["fd"])))
            elif topic == "/events":
                events.append(obj)
            else:
                estimates.append(obj)
        except (ValueError, KeyError, TypeError) as exc:  # CRCs match but the content is not the gateway's
            raise McapFileError(f"{path}: a {topic} message at {log_time} ns is not what the gateway writes: "
                                f"{type(exc).__name__}: {exc}") from None
    return frames, events, estimates, contents.metadata


def _log_frames(path: Path) -> Iterator[tuple[float, can.Message]]:
    try:
        for msg in can.LogReader(str(path)):
            yield msg.timestamp, msg
    except (ValueError, OSError, EOFError, KeyError, IndexError) as exc:  # python-can's readers raise these
        raise McapFileError(f"{path}: cannot read as a CAN log: {type(exc).__name__}: {exc}") from None


def replay(path: str | Path, config: GatewayConfig) -> ReplayResult:
    path = Path(path)
    result = ReplayResult()
    if path.suffix == ".mcap":
        frames, events, result.recorded, metadata = _mcap_frames(path)
        meta = metadata.get("gateway", {})
        if "sample_timeout_s" in meta:  # the live run's timeout closes the same cycles the same way
            config = replace(config, safety=replace(config.safety, sample_timeout_s=float(meta["sample_timeout_s"])))
    else:
        frames, events = list(_log_frames(path)), []
    requests: dict[int, list[dict]] = {}
    for e in events:
        if e["kind"] in ("arm", "disarm", "estop", "setpoint", "gains", "torque"):
            requests.setdefault(int(e["cycle"]), []).append(e)
    clock = {"t": frames[0][0] if frames else 0.0}
    estimates = result.replayed

    def publish(name: str, rec: dict[str, Any]) -> None:
        if name == "estimate":
            estimates.append(json.loads(dumps(rec)))  # as the MCAP sink writes it

    bus = _DiscardBus()
    gw = Gateway(config, bus, FrameDatabase(), None, publish, clock=lambda: clock["t"])
    gw.authority = None  # the recorded requests are the ones the live run's authority let through
    original = gw.process

    def process_with_requests(sample) -> None:
        for e in requests.get(sample.cycle, []):
            gw.request(e["kind"], e["payload"])
        original(sample)

    gw.process = process_with_requests  # type: ignore[method-assign]
    for t, msg in frames:
        clock["t"] = t
        for s in gw.assembler.poll(t) + gw.assembler.feed(msg, t):
            gw.process(s)
    for s in gw.assembler.poll(float("inf")):
        gw.process(s)
    bus.shutdown()
    return result
