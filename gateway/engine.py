"""The gateway's engine: its native core (gateway._native, built by .ci/setup) or the Python
reference of the same equations."""

from __future__ import annotations

import enum
from typing import NamedTuple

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


class CycleFlag(enum.IntFlag):
    """What ``GatewayCycle.step`` is told about its inputs (gateway/native)."""

    APPLIED_TORQUE = 1  # tau_applied_prev is the robot's report (else the last controller torque)
    DDQ_GIVEN = 2  # q'' is given (the ideal observer, or the model's stand-in for a flagged reading)
    NO_ACCELEROMETER = 4  # fused kinds: the accelerometer flagged or absent, encoder and torque alone


class StepStop(enum.IntEnum):
    """Why ``GatewayCycle.step`` returned before its controller (then ``finish`` completes the cycle)."""

    DONE = 0  # it ran to the end
    K_HAT_MOVED = 1  # fused_k's K_hat moved at this block's end: re-design first
    REDESIGN_DUE = 2  # the cycle an off-cycle re-design was due in


class CycleOutputLayout(NamedTuple):
    """The native cycle's output vector for n joints: xi (4n), q'' (n), the command tau + tau_f (n),
    the controller's tau (n), friction tau_f (n), sigma_min, singular (0/1): 8n + 2 numbers. Made
    once per engine (``cycle_output_layout``): the cycle only indexes with it."""

    size: int
    xi: slice
    ddq: slice
    tau_cmd: slice
    sigma_min: int
    singular: int


def cycle_output_layout(n: int) -> CycleOutputLayout:
    return CycleOutputLayout(8 * n + 2, slice(0, 4 * n), slice(4 * n, 5 * n), slice(5 * n, 6 * n), 8 * n, 8 * n + 1)
