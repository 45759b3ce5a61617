"""The gateway's engine: its native core (gateway._native, built by .ci/setup) or the Python
reference of the same equations."""

from __future__ import annotations

import enum
from dataclasses import dataclass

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


@dataclass(frozen=True)
class CycleOutputLayout:
    """The native cycle's output vector for n joints: xi (4n), q'' (n), the command tau + tau_f (n),
    the controller's tau (n), friction tau_f (n), sigma_min, singular (0/1): 8n + 2 numbers."""

    n: int

    @property
    def size(self) -> int:
        return 8 * self.n + 2

    @property
    def xi(self) -> slice:
        return slice(0, 4 * self.n)

    @property
    def ddq(self) -> slice:
        return slice(4 * self.n, 5 * self.n)

    @property
    def tau_cmd(self) -> slice:
        return slice(5 * self.n, 6 * self.n)

    @property
    def sigma_min(self) -> int:
        return 8 * self.n

    @property
    def singular(self) -> int:
        return 8 * self.n + 1
