"""What the MCAP log puts in its file and on its pipe: the JSON Schema of each topic (SI units in
the fields' descriptions), the framing of the batches the client pipes to the writer process, and
the record of a raw CAN frame."""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

PIPE_FRAME = struct.Struct("<I")  # on the pipe: batch length, then the batch; length 0 ends the file
WRITER_DISK_FAILED = 3  # the writer's exit status when the file could not be written
LOG_CUT = "elastic-hil.log_cut"  # the Metadata record that closes a file cut by a disk failure (its reason)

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


def schema_name(topic: str) -> str:
    return topic.strip("/").replace("/", "_")  # /can/rx -> can_rx


def schema(topic: str) -> bytes:
    props = {}
    for k, v in SCHEMAS.get(topic, {}).items():  # a topic without a schema gets an open one
        props[k] = dict(v, **({"description": UNITS[k]} if k in UNITS else {}))
    return json.dumps({"type": "object", "title": schema_name(topic), "properties": props,
                       "required": list(props)}).encode()


def media_type(path: Path) -> str:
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
