"""Requests from outside the cycle, validated at the edge: one pure function per step, used by the
Zenoh side (bytes in) and by ``Gateway.request`` (Python objects in) alike.

What passes is finite and of the right type, never coerced: NaN, Infinity and 1e309 are refused on
every key; ``"joint": "1"``, ``1.9`` and ``true`` are not joints. The payload's size and JSON nesting
depth are bounded before it is parsed, and a refusal quotes at most ``QUOTE_CHARS`` of it.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

# cmd/mode; reset is the only way out of a latched E-stop; release gives up control (gateway.runtime.authority)
MODES = ("arm", "disarm", "estop", "reset", "release")
SAFETY_KINDS = frozenset({"estop", "disarm", "reset"})  # never dropped by a full queue
COMMANDING = ("setpoint", "gains", "torque")  # requests that command the arm
PAYLOAD_REQUESTS = COMMANDING + ("heartbeat",)  # heartbeat {"client": id} renews a holder's lease
MAX_CLIENT_CHARS = 64
MAX_PAYLOAD_BYTES = 4096  # the largest legal request (6 rows of 4 gains) is a few hundred bytes
MAX_DEPTH = 4  # {"k_rows": [[...], ...]} is 3 deep
QUOTE_CHARS = 200


@dataclass(frozen=True)
class Request:
    """A request from outside the cycle, applied between cycles and logged on /events."""

    kind: str  # arm | disarm | estop | reset | setpoint | gains | torque | refused
    payload: dict[str, Any]


def quote(obj: Any) -> str:
    """A bounded repr for an event: a 20 MB payload is not echoed into the log."""
    text = repr(obj)
    return text if len(text) <= QUOTE_CHARS else text[:QUOTE_CHARS] + f"... ({len(text)} chars)"


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def nesting_depth(text: bytes) -> int:
    """Deepest [ / { nesting in JSON text, strings skipped: a cheap scan before json.loads."""
    depth = deepest = 0
    in_str = esc = False
    for ch in text:
        if in_str:
            if esc:
                esc = False
            elif ch == 0x5C:  # backslash
                esc = True
            elif ch == 0x22:
                in_str = False
        elif ch == 0x22:
            in_str = True
        elif ch in (0x5B, 0x7B):
            depth += 1
            deepest = max(deepest, depth)
        elif ch in (0x5D, 0x7D):
            depth -= 1
    return deepest


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a finite number")


def parse_payload(raw: bytes) -> tuple[Any, str]:
    """Bytes of one request -> (object, '') or (None, why not): size, depth, JSON, finiteness."""
    if len(raw) > MAX_PAYLOAD_BYTES:
        return None, f"payload of {len(raw)} bytes, at most {MAX_PAYLOAD_BYTES}"
    depth = nesting_depth(raw)
    if depth > MAX_DEPTH:
        return None, f"JSON nested {depth} deep, at most {MAX_DEPTH}"
    try:
        obj = json.loads(raw, parse_constant=_no_constant)
    except (ValueError, RecursionError) as exc:  # UnicodeDecodeError is a ValueError
        return None, f"not JSON: {exc}"
    return obj, ""


def non_finite(obj: Any, depth: int = 0) -> str:
    """The first non-finite number (or too deep a structure) in ``obj``, described; '' if none."""
    if depth > MAX_DEPTH:
        return f"nested more than {MAX_DEPTH} deep"
    if isinstance(obj, float) and not math.isfinite(obj):
        return f"{obj!r} is not a finite number"
    if isinstance(obj, int) and not isinstance(obj, bool) and abs(obj) > 1e300:
        return "an integer beyond any physical value"
    if isinstance(obj, dict):
        for k, v in obj.items():
            why = non_finite(v, depth + 1)
            if why:
                return f"{k}: {why}"
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            why = non_finite(v, depth + 1)
            if why:
                return why
    return ""


def validate(kind: str, payload: Any, joints: int) -> tuple[Request | None, str]:
    """(Request, '') for one well-formed request of ``kind`` with ``payload``, or (None, why not).

    Shapes: modes carry nothing; torque {"tau_m": [joints numbers]}; setpoint and gains objects of
    numbers (their meaning is checked where they are applied); "joint" an integer in 1..joints."""
    if kind in MODES:
        payload = {} if payload is None else payload
        if not isinstance(payload, dict) or not set(payload) <= {"client"}:
            return None, f'{kind} carries nothing but an optional {{"client": id}}, got {quote(payload)}'
        why = _client_refusal(payload, required=False)
        return (None, f"{kind}: {why}") if why else (Request(kind, dict(payload)), "")
    if kind not in PAYLOAD_REQUESTS:
        keys = ", ".join(MODES + PAYLOAD_REQUESTS)
        return None, f"no such request {quote(kind)}; the requests are {keys}"
    if not isinstance(payload, dict):
        return None, f"a {kind} request is a JSON object, got {quote(payload)}"
    why = non_finite(payload) or _client_refusal(payload, required=kind == "heartbeat")
    if why:
        return None, f"{kind}: {why}"
    if kind == "heartbeat":
        if set(payload) != {"client"}:
            return None, f'a heartbeat is {{"client": id}}, got {quote(payload)}'
        return Request(kind, dict(payload)), ""
    client = {k: v for k, v in payload.items() if k == "client"}
    payload = {k: v for k, v in payload.items() if k != "client"}  # checked below without its id
    if kind == "torque":
        tau = payload.get("tau_m")
        if set(payload) != {"tau_m"} or not isinstance(tau, list) or len(tau) != joints \
                or not all(_is_number(t) for t in tau):
            return None, f'a torque request is {{"tau_m": [{joints} numbers, N m]}}, got {quote(payload)}'
    elif kind == "setpoint":
        joint = payload.get("joint", 1)
        if not (isinstance(joint, int) and not isinstance(joint, bool)) or not 1 <= joint <= joints:
            return None, f"setpoint joint: an integer 1..{joints}, got {quote(joint)}"
        for key, v in payload.items():  # numbers, or lists of numbers (one per joint)
            if key != "joint" and not (_is_number(v) or isinstance(v, list) and all(_is_number(x) for x in v)):
                return None, f"setpoint {quote(key)}: a number or a list of numbers, got {quote(v)}"
    elif kind == "gains":
        for key, v in payload.items():
            flat = [x for row in v for x in (row if isinstance(row, list) else [row])] if isinstance(v, list) else [v]
            if not all(_is_number(x) for x in flat):
                return None, f"gains {quote(key)}: numbers (per joint, or rows of numbers), got {quote(v)}"
    return Request(kind, {**payload, **client}), ""


def _client_refusal(payload: dict[str, Any], required: bool) -> str:
    """Why a request's "client" (command authority's id) is refused, or ''."""
    if "client" not in payload:
        return 'a "client" id is needed' if required else ""
    c = payload["client"]
    if not isinstance(c, str) or not 0 < len(c) <= MAX_CLIENT_CHARS or not c.isprintable():
        return f'"client" is a printable string of 1..{MAX_CLIENT_CHARS} characters, got {quote(c)}'
    return ""


def from_key(kind: str, payload: Any, joints: int) -> tuple[Request | None, str]:
    """A Zenoh request: ``cmd/mode`` with {"mode": ...} becomes the mode's own request."""
    if kind == "mode":
        mode = payload.get("mode") if isinstance(payload, dict) else None
        # "client" belongs to command authority (checked where the holder is kept)
        if not isinstance(mode, str) or mode not in MODES or not set(payload) <= {"mode", "client"}:
            modes = " | ".join(f'"{m}"' for m in MODES)
            return None, f'expected {{"mode": {modes}}}, got {quote(payload)}'
        return validate(mode, {k: v for k, v in payload.items() if k == "client"}, joints)
    return validate(kind, payload, joints)
