"""One cycle's records, handed to the sinks as one tuple and made into their dicts off the cycle.

The cycle thread builds one tuple of objects that already exist (``CycleTuple``, about 0.3 us);
the MCAP serializer, the Zenoh publisher and the Foxglove bridge call ``cycle_records`` in their own
threads. What each topic and key carries is what the gateway built on the cycle before (the four
dicts of ``cycle_records``; tests/unit/test_sink_records.py holds them to it).

A sink that wants the tuple offers ``publish_cycle``; any other ``publish(name, rec)`` callable (a
replay's collector, a test's) is served the four dicts through ``cycle_publisher``, on the caller's
thread, as before.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

# (cycle, theta, tau_j | None, acc | None, flags, xi, ddq, sigma_min, acc_flagged, tau_m, q_d, mode,
#  controller, tau_applied, latency_us, compute_us, overruns, frame_errors, n): the arrays are the
#  cycle's own (never written after the hand-off: the gateway and the engine make new ones each cycle)
CycleTuple = tuple
CYCLE_NAMES = ("measurement", "estimate", "command", "diagnostics")


def cycle_records(c: CycleTuple) -> tuple[tuple[str, dict[str, Any]], ...]:
    """The four records of one cycle, (name, record), in the order they are logged and published."""
    (k, theta, tau_j, acc, flags, xi, ddq, sig, acc_flagged, tau, q_d, mode, controller, applied,
     latency, compute, overruns, frame_errors, n) = c
    return (
        ("measurement", {"cycle": k, "theta": theta, "tau_j": tau_j if tau_j is not None else np.zeros(n),
                         "acc": acc if acc is not None else np.zeros(3), "flags": flags}),
        ("estimate", {"cycle": k, "theta": xi[:n], "q": xi[n:2 * n], "dtheta": xi[2 * n:3 * n], "dq": xi[3 * n:],
                      "ddq": ddq, "sigma_min": sig if math.isfinite(sig) else -1.0, "acc_flagged": acc_flagged}),
        ("command", {"cycle": k, "tau_m": tau, "q_d": q_d, "mode": mode, "controller": controller,
                     "tau_applied": applied}),  # applied in cycle k-1 (the robot's report): this step's input
        ("diagnostics", {"cycle": k, "latency_us": latency, "compute_us": compute, "overruns": overruns,
                         "frame_errors": frame_errors, "state": mode}),
    )


def cycle_publisher(publish: Callable[[str, Any], None]) -> Callable[[CycleTuple], None]:
    """How to hand ``publish`` one cycle: its sink's own ``publish_cycle`` (the dicts are made in the
    sink's thread), else the four dicts made here and published one by one."""
    own = getattr(publish, "publish_cycle", None)
    if own is None:
        own = getattr(getattr(publish, "__self__", None), "publish_cycle", None)
    if own is not None:
        return own

    def expand(c: CycleTuple) -> None:
        for name, rec in cycle_records(c):
            publish(name, rec)
    return expand
