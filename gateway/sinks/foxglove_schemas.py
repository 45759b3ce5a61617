"""Foxglove's message shapes for the topics the Foxglove bridge adds, as JSON Schemas under
Foxglove's schema names (with JSON encoding the *name* tells Foxglove what a topic is). Kept apart
from gateway.sinks.foxglove_bridge so the MCAP writer process can register them without loading Pinocchio."""

from __future__ import annotations

import json
from typing import Any

_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}
_TRANSFORM = {"type": "object", "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"},
                                                "child_frame_id": {"type": "string"}, "translation": _VEC3,
                                                "rotation": _QUAT}}
FOXGLOVE_SCHEMAS: dict[str, tuple[str, dict[str, Any]]] = {
    "/tf": ("foxglove.FrameTransforms", {"type": "object", "properties": {
        "transforms": {"type": "array", "items": _TRANSFORM}, "cycle": {"type": "integer"}}}),
    "/accelerometer": ("foxglove.SceneUpdate", {"type": "object", "properties": {
        "deletions": {"type": "array"}, "entities": {"type": "array"}}}),
    "/log": ("foxglove.Log", {"type": "object", "properties": {
        "timestamp": _TIME, "level": {"type": "integer"}, "message": {"type": "string"},
        "name": {"type": "string"}, "file": {"type": "string"}, "line": {"type": "integer"}}}),
    "/robot_description": ("std_msgs/msg/String", {"type": "object", "properties": {"data": {"type": "string"}}}),
}


def schema_for(topic: str) -> tuple[str, bytes] | None:
    """(schema name, JSON Schema) of a Foxglove topic, or None for the gateway's own topics."""
    if topic not in FOXGLOVE_SCHEMAS:
        return None
    name, body = FOXGLOVE_SCHEMAS[topic]
    return name, json.dumps(dict(body, title=name)).encode()


def stamp(t_ns: int) -> dict[str, int]:
    """A Foxglove timestamp from integer nanoseconds."""
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}
