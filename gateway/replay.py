"""Offline replay: re-run assembler, observer and controller on recorded frames.

Sources: an MCAP written by the gateway (its /can/rx frames and /events), or a candump / ASC / BLF /
CSV log read through python-can's ``LogReader``. The gateway sees the recorded receive times as its
clock, so a replay of an MCAP under the same config reproduces the recorded /estimate bit for bit.

Which configuration: an MCAP embeds the one it ran with (metadata ``gateway.resolved_config``, and the
robot description and URDF as attachments), and replay uses it unless given another. A CAN log
records none: it needs one (``--config`` / ``--scenario``), and since it records no sample timeout
either, a cycle ends when it is complete or when the next SYNC arrives (LOG_SAMPLE_TIMEOUT_S), so any
complete cycle closes as it did live whatever the recording host's timing was; ``sample_timeout_s``
sets the live deadline instead (a frame later than it is then late, as it was live).

An MCAP is read with every CRC checked (``gateway.sinks.mcap_reader.read_mcap``): a corrupt chunk or a file
cut short is one ``McapFileError`` naming where, before anything is replayed.
"""

from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Iterator

import can

from drivers.codec import FrameDatabase
from plumbing.jsonenc import dumps
from gateway.config import GatewayConfig, gateway_config_from_mapping
from gateway.engine import resolve_engine
from gateway.sinks.mcap_reader import McapFileError, read_mcap
from gateway.runtime.gateway import Gateway

LOG_SAMPLE_TIMEOUT_S = 60.0  # a CAN log's cycle ends when complete or at the next SYNC, not at a deadline
COMPARED = ("estimate", "command")  # the topics a replay recomputes and checks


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
    replayed: list[dict[str, Any]] = field(default_factory=list)  # /estimate
    recorded: list[dict[str, Any]] = field(default_factory=list)
    replayed_commands: list[dict[str, Any]] = field(default_factory=list)
    recorded_commands: list[dict[str, Any]] = field(default_factory=list)
    config_source: str = ""  # where the configuration came from (the MCAP, a file)
    sample_timeout_s: float = 0.0
    engine: str = ""  # the cycle's engine the replay ran

    def identical(self) -> int:
        """How many recorded /estimate messages the replay reproduced exactly (same JSON)."""
        rec = {r["cycle"]: json.dumps(r, sort_keys=True) for r in self.recorded}
        return sum(1 for r in self.replayed if rec.get(r["cycle"]) == json.dumps(r, sort_keys=True))

    def largest_difference(self) -> dict[str, float | None]:
        """Per topic, the largest absolute difference of any number between recorded and replayed
        messages of the same cycle (None: nothing recorded to compare; inf: a cycle or field missing)."""
        pairs = {"estimate": (self.recorded, self.replayed), "command": (self.recorded_commands, self.replayed_commands)}
        return {topic: _largest_difference(rec, rep) for topic, (rec, rep) in pairs.items()}

    def within(self, tolerance: float) -> bool:
        """Every recorded estimate and command reproduced within ``tolerance`` (0: bit for bit)."""
        if tolerance == 0.0:
            same = self.identical() == len(self.recorded)
            return same and self.largest_difference()["command"] in (None, 0.0)
        return all(d is None or d <= tolerance for d in self.largest_difference().values())


def _numbers(obj: Any) -> list[float]:
    if isinstance(obj, bool) or obj is None:
        return []
    if isinstance(obj, (int, float)):
        return [float(obj)]
    if isinstance(obj, list):
        return [x for v in obj for x in _numbers(v)]
    if isinstance(obj, dict):
        return [x for k in sorted(obj) for x in _numbers(obj[k])]
    return []


def _largest_difference(recorded: list[dict[str, Any]], replayed: list[dict[str, Any]]) -> float | None:
    if not recorded:
        return None
    got = {r["cycle"]: r for r in replayed}
    worst = 0.0
    for r in recorded:
        other = got.get(r["cycle"])
        if other is None:
            return float("inf")
        a, b = _numbers(r), _numbers(other)
        if len(a) != len(b):
            return float("inf")
        worst = max([worst] + [abs(x - y) for x, y in zip(a, b)])
    return worst


def mcap_metadata(path: Path, name: str) -> dict[str, str]:
    return read_mcap(path, topics=set()).metadata.get(name, {})


def _mcap_frames(path: Path) -> tuple[list[tuple[float, can.Message]], list[dict], list[dict], list[dict], dict]:
    """Frames, events, estimates, commands and metadata of a gateway MCAP, every CRC checked first: a
    corrupt or truncated file is one ``McapFileError`` naming the chunk or byte, never a replay of bad data."""
    contents = read_mcap(path, topics={"/can/rx", "/events", "/estimate", "/command"})
    frames, events, estimates, commands = [], [], [], []
    kept = {"/events": events, "/estimate": estimates, "/command": commands}
    for topic, log_time, data in contents.messages:
        try:
            obj = json.loads(data)
            if topic == "/can/rx":
                frames.append((log_time / 1e9, can.Message(arbitration_id=obj["id"], data=bytes.fromhex(obj["data"]),
                                                           is_extended_id=obj["extended"], is_fd=obj["fd"])))
            else:
                kept[topic].append(obj)
        except (ValueError, KeyError, TypeError) as exc:  # CRCs match but the content is not the gateway's
            raise McapFileError(f"{path}: a {topic} message at {log_time} ns is not what the gateway writes: "
                                f"{type(exc).__name__}: {exc}") from None
    return frames, events, estimates, commands, contents.metadata


def embedded_config(path: Path, metadata: dict, workdir: Path) -> GatewayConfig | None:
    """The configuration an MCAP recorded (None if it recorded none): the resolved gateway mapping,
    with the robot description and its URDF taken from the file's attachments when it carries them
    (so the replay does not depend on files that may have changed since)."""
    from mcap.reader import make_reader

    text = metadata.get("gateway", {}).get("resolved_config")
    if not text:
        return None
    mapping = json.loads(text)
    with open(path, "rb") as f:
        attachments = {a.name: a.data for a in make_reader(f).iter_attachments()}
    robot = Path(mapping["robot"])
    if robot.name in attachments:
        import yaml

        urdf = str((yaml.safe_load(attachments[robot.name]) or {}).get("urdf", ""))
        if urdf and urdf == Path(urdf).name and urdf in attachments:  # both files, side by side as recorded
            (workdir / robot.name).write_bytes(attachments[robot.name])
            (workdir / urdf).write_bytes(attachments[urdf])
            mapping["robot"] = str(workdir / robot.name)
    return gateway_config_from_mapping(mapping, workdir, f"{path} (embedded configuration)")


def _log_frames(path: Path) -> Iterator[tuple[float, can.Message]]:
    try:
        for msg in can.LogReader(str(path)):
            yield msg.timestamp, msg
    except (ValueError, OSError, EOFError, KeyError, IndexError) as exc:  # python-can's readers raise these
        raise McapFileError(f"{path}: cannot read as a CAN log: {type(exc).__name__}: {exc}") from None


def replay(path: str | Path, config: GatewayConfig | None = None, sample_timeout_s: float | None = None,
           out: Path | None = None, engine: str | None = None) -> ReplayResult:
    """Replay ``path`` (MCAP or CAN log) through the gateway; ``config`` overrides an MCAP's embedded
    one (a log needs it); ``out`` writes the replayed run as an MCAP; ``engine`` (native | python):
    None runs the engine that recorded the MCAP (bit for bit holds within one engine; the two agree
    to rounding), else the config's."""
    path = Path(path)
    result = ReplayResult()
    with tempfile.TemporaryDirectory(prefix="elastic-hil-replay-") as tmp:
        if path.suffix == ".mcap":
            frames, events, result.recorded, result.recorded_commands, metadata = _mcap_frames(path)
            if config is None:
                config = embedded_config(path, metadata, Path(tmp))
                if config is None:
                    raise ValueError(f"{path} records no configuration (an older file): give --config or --scenario")
                result.config_source = "embedded in the MCAP"
            else:
                result.config_source = str(config.path)
            meta = metadata.get("gateway", {})
            if sample_timeout_s is None and "sample_timeout_s" in meta:  # the live run's: same cycles closed
                sample_timeout_s = float(meta["sample_timeout_s"])
            if engine is None:
                engine = meta.get("engine")
        else:
            if config is None:
                raise ValueError(f"{path}: a CAN log records no configuration: give --config or --scenario")
            result.config_source = str(config.path)
            frames, events = list(_log_frames(path)), []
            if sample_timeout_s is None:
                sample_timeout_s = LOG_SAMPLE_TIMEOUT_S
        if sample_timeout_s is not None:
            config = replace(config, safety=replace(config.safety, sample_timeout_s=sample_timeout_s))
        config = replace(config, engine=resolve_engine(engine or config.engine))
        result.sample_timeout_s, result.engine = config.safety.sample_timeout_s, config.engine
        _run(config, frames, events, result, out)
    return result


def _run(config: GatewayConfig, frames: list[tuple[float, can.Message]], events: list[dict], result: ReplayResult,
         out: Path | None) -> None:
    requests: dict[int, list[dict]] = {}
    for e in events:
        if e["kind"] in ("arm", "disarm", "estop", "setpoint", "gains", "torque"):
            # a setpoint is logged once planned and checked, some cycles after its request
            k = e["payload"].get("request_cycle", e["cycle"]) if e["kind"] == "setpoint" else e["cycle"]
            requests.setdefault(int(k), []).append(e)
    clock = {"t": frames[0][0] if frames else 0.0}
    kept = {"estimate": result.replayed, "command": result.replayed_commands}

    def publish(name: str, rec: dict[str, Any]) -> None:
        if name in kept:
            kept[name].append(json.loads(dumps(rec)))  # as the MCAP sink writes it

    mcap = None
    if out is not None:
        from gateway.sinks.mcap_client import McapLog
        from gateway.runtime.gateway import gateway_metadata
        mcap = McapLog(out, metadata=gateway_metadata(config), lossless=True)  # offline: nothing may drop
    bus = _DiscardBus()
    gw = Gateway(config, bus, FrameDatabase(), mcap, publish, clock=lambda: clock["t"])
    gw.authority = None  # the recorded requests are the ones the live run's authority let through
    gw.core.plan_wait_s = None  # offline: wait for every plan, as the recorded run's start cycles need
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
    if mcap is not None:
        mcap.close()
