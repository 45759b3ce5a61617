"""JSON bytes for the sinks (MCAP, Zenoh): orjson, numpy arrays and scalars natively.

The sinks serialize every record of every cycle in their own threads, which share the GIL with
the cycle: orjson does in about a microsecond what ``json.dumps`` with a ``tolist`` default does
in tens, and it writes non-finite floats as ``null`` (valid JSON) instead of ``NaN``.
"""

from __future__ import annotations

from typing import Any

import orjson

_OPTIONS = orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS


def _fallback(obj: Any) -> Any:
    if hasattr(obj, "tolist"):  # numpy arrays orjson does not take (non-contiguous, object dtype)
        return obj.tolist()
    raise TypeError(f"{type(obj).__name__} is not JSON serializable")


def dumps(obj: Any) -> bytes:
    """``obj`` as compact JSON bytes."""
    return orjson.dumps(obj, default=_fallback, option=_OPTIONS)
