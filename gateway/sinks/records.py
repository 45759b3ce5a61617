"""One cycle's records, handed to the sinks as one record and made into their dicts off the cycle.

The cycle thread builds one record of objects that already exist (``CycleRecord``);
the MCAP serializer, the Zenoh publisher and the Foxglove bridge call ``cycle_records`` in their own
threads. What each topic and key carries is what the gateway built on the cycle before (the four
dicts of ``cycle_records``; tests/unit/test_sink_records.py holds them to it).

How a sink takes a record: gateway.sinks.base.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

class CycleRecord(NamedTuple):
    """One cycle's values as the cycle made them. The arrays are the cycle's own, never written after
    the hand-off (the gateway and the engine make new ones each cycle)."""

    cycle: int
    theta: np.ndarray  # motor positions (held through a missing frame), rad
    tau_j: np.ndarray | None  # joint torques, N m (None: not measured yet)
    acc: np.ndarray | None  # accelerometer, m/s^2 (None: not measured yet)
    flags: int  # the sample's SampleFlag bits
    xi: np.ndarray  # the estimate (theta, q, theta', q')
    ddq: np.ndarray  # the q'' the estimate used, rad/s^2
    sigma_min: float  # sigma_min(T_A) of (11) (NaN: not computed)
    acc_flagged: bool  # the accelerometer reading was not used this cycle
    tau_m: np.ndarray  # the command sent (after the limits), N m
    q_d: np.ndarray  # the reference's link position, rad
    mode: str  # the gateway's state
    controller: str
    tau_applied: np.ndarray  # the torque the robot applied in cycle k-1 (its report), N m
    latency_us: float
    compute_us: float
    overruns: int
    frame_errors: int
    n: int  # observed joints


CYCLE_NAMES = ("measurement", "estimate", "command", "diagnostics")


def cycle_records(c: CycleRecord) -> tuple[tuple[str, dict[str, Any]], ...]:
    """The four records of one cycle, (name, record), in the order they are logged and published."""
    n, xi, sig = c.n, c.xi, c.sigma_min
    return (
        ("measurement", {"cycle": c.cycle, "theta": c.theta, "tau_j": c.tau_j if c.tau_j is not None else np.zeros(n),
                         "acc": c.acc if c.acc is not None else np.zeros(3), "flags": c.flags}),
        ("estimate", {"cycle": c.cycle, "theta": xi[:n], "q": xi[n:2 * n], "dtheta": xi[2 * n:3 * n], "dq": xi[3 * n:],
                      "ddq": c.ddq, "sigma_min": sig if math.isfinite(sig) else -1.0, "acc_flagged": c.acc_flagged}),
        ("command", {"cycle": c.cycle, "tau_m": c.tau_m, "q_d": c.q_d, "mode": c.mode, "controller": c.controller,
                     "tau_applied": c.tau_applied}),  # applied in cycle k-1 (the robot's report): this step's input
        ("diagnostics", {"cycle": c.cycle, "latency_us": c.latency_us, "compute_us": c.compute_us,
                         "overruns": c.overruns, "frame_errors": c.frame_errors, "state": c.mode}),
    )
