"""The gateway's engine: its native core (gateway._native, built by .ci/setup) or the Python
reference of the same equations."""

from __future__ import annotations

from plumbing.engines import EngineChoice


def native_module():
    """gateway._native (built by .ci/setup), or None where it is not built."""
    try:
        from gateway import _native
    except ImportError:
        return None
    if not hasattr(_native, "CycleAssemblerCore"):  # built from older sources than these (the assembler came last)
        return None
    return _native


_ENGINE = EngineChoice("gateway: engine native is not built (gateway._native missing or older than these sources; "
                       "bash .ci/setup builds it): running the python engine")


def resolve_engine(requested: str = "native") -> str:
    """The engine that will run: ``requested``, or python where the native core is not built
    (said once per process, on stderr; plumbing.engines)."""
    return _ENGINE.resolve(requested, lambda: native_module() is not None)
