"""Offline replay: re-run assembler, observer and controller on recorded frames.

Sources: an MCAP written by the gateway (its /can/rx frames and /events), or a candump / ASC / BLF
log read through python-can's ``LogReader``. The gateway sees the recorded receive times as its
clock, so a replay of an MCAP under the same config reproduces the recorded /estimate bit for bit.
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
from gateway.estimation import resolve_engine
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
    engine: str = ""  # the cycle's engine the replay ran

    def identical(self) -> int:
        """How many recorded /estimate messages the replay reproduced exactly (same JSON)."""
        rec = {r["cycle"]: json.dumps(r, sort_keys=True) for r in self.recorded}
        return sum(1 for r in self.replayed if rec.get(r["cycle"]) == json.dumps(r, sort_keys=True))


def mcap_metadata(path: Path, name: str) -> dict[str, str]:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        for m in make_reader(f).iter_metadata():
            if m.name == name:
                return dict(m.metadata)
    return {}


def _mcap_frames(path: Path) -> tuple[list[tuple[float, can.Message]], list[dict], list[dict]]:
    from mcap.reader import make_reader

    frames, events, estimates = [], [], []
    with open(path, "rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages(topics=["/can/rx", "/events", "/estimate"]):
            obj = json.loads(message.data)
            if channel.topic == "/can/rx":
                data = bytes.fromhex(obj["data"])
                frames.append((message.log_time / 1e9, can.Message(arbitration_id=obj["id"], data=data,
                                                                   is_extended_id=obj["extended"], is_fd=obj["fd"])))
            elif channel.topic == "/events":
                events.append(obj)
            else:
                estimates.append(obj)
    return frames, events, estimates


def _log_frames(path: Path) -> Iterator[tuple[float, can.Message]]:
    for msg in can.LogReader(str(path)):
        yield msg.timestamp, msg


def replay(path: str | Path, config: GatewayConfig, engine: str | None = None) -> ReplayResult:
    """Replay under ``config`` with ``engine`` (native | python); None: the engine that recorded the
    MCAP (bit for bit holds within one engine; the two agree to rounding), else the config's."""
    path = Path(path)
    result = ReplayResult()
    if path.suffix == ".mcap":
        frames, events, result.recorded = _mcap_frames(path)
        meta = mcap_metadata(path, "gateway")
        if "sample_timeout_s" in meta:  # the live run's timeout closes the same cycles the same way
            config = replace(config, safety=replace(config.safety, sample_timeout_s=float(meta["sample_timeout_s"])))
        if engine is None:
            engine = meta.get("engine")
    else:
        frames, events = list(_log_frames(path)), []
    config = replace(config, engine=resolve_engine(engine or config.engine))
    result.engine = config.engine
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
