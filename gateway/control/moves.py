"""Moves and their references: a rest-to-rest move (MoveSpec), the reference each feedforward
gives for it (De Luca's elastic INVDYN for (13), the rigid model's, or gravity only), the rest
reference (Albu-Schaeffer (17)) and the limits a move must keep."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from gateway.control.trajectory import (
    JointLimits, ReferenceTable, elastic_inverse_dynamics, gravity_reference, move_kinematic_violations,
    reference_violations, rest_to_rest, rigid_reference,
)
from robot_model.description import RobotDescription

FEEDFORWARDS = ("elastic", "rigid", "gravity")
PLAN_LEAD_S = 0.1  # a move requested at run time starts this long after the request (its planning time)
MAX_MOVE_S = 60.0  # the longest move (and configured start): its plan is a table of one row per cycle


@dataclass(frozen=True)
class MoveSpec:
    """A rest-to-rest move relative to the start pose: of one joint (1-based) by ``amplitude_rad``,
    or of several at once by ``amplitudes_rad`` (one per joint; then ``joint`` and ``amplitude_rad``
    name the joint that moves most, for reports)."""

    joint: int = 1
    amplitude_rad: float = np.deg2rad(30.0)
    duration_s: float = 1.0
    start_s: float = 0.2
    total_s: float = 3.0
    amplitudes_rad: tuple[float, ...] | None = None

    def delta(self, n: int) -> np.ndarray:
        """The move's change of link position per joint (n joints)."""
        if self.amplitudes_rad is not None:
            return np.asarray(self.amplitudes_rad, dtype=float)[:n].copy()
        out = np.zeros(n)
        if 1 <= self.joint <= n:
            out[self.joint - 1] = self.amplitude_rad
        return out


def move_of(amplitudes_rad: np.ndarray, duration_s: float, start_s: float = 0.0) -> MoveSpec:
    """A multi-joint MoveSpec (total_s: the move and 50 ms of rest after it)."""
    a = np.asarray(amplitudes_rad, dtype=float)
    j = int(np.argmax(np.abs(a)))
    return MoveSpec(j + 1, float(a[j]), duration_s, start_s, start_s + duration_s + 0.05, tuple(a.tolist()))


def joint_limits(nominal: RobotDescription) -> JointLimits:
    return JointLimits(nominal.q_lower_rad, nominal.q_upper_rad, np.asarray(nominal.model.velocityLimit, dtype=float),
                       nominal.torque_limit_nm)


def is_tracking(controller_kind: str, feedforward: str) -> bool:
    """A tracked reference (its velocity and INVDYN torque matter), or a set point a regulator follows."""
    return controller_kind in ("full_state", "motor_pd") and feedforward in ("elastic", "rigid")


def move_violations(nominal: RobotDescription, q_start: np.ndarray, move: MoveSpec, period_s: float,
                    tracking: bool = True, planned: ReferenceTable | None = None,
                    pace: Callable[[], None] | None = None) -> list[str]:
    """Every limit a move breaks (empty: feasible). Tracked moves: positions, velocities and the
    elastic INVDYN torque demand; set points (a regulator's reference): positions and g(q_d).
    ``planned``: the move's table if already planned with the same feedforward as the check needs;
    ``pace``: the planning's yield to the cycle (reference_for_move)."""
    if not np.any(move.delta(nominal.n)):
        return []
    limits = joint_limits(nominal)
    out = move_kinematic_violations(q_start, move.delta(nominal.n), move.duration_s, limits, velocity=tracking)
    if out:
        return out  # no planning for a move already refused
    table = planned if planned is not None else reference_for_move(
        nominal, q_start, move, period_s, "elastic" if tracking else "gravity", pace)
    if pace is not None:
        pace()
    return reference_violations(table, limits, velocity=tracking)


def reference_for_move(nominal: RobotDescription, q_start: np.ndarray, move: MoveSpec, period_s: float,
                       feedforward: str = "elastic", pace: Callable[[], None] | None = None) -> ReferenceTable:
    """The move's reference: elastic INVDYN (for (13)), the rigid-model one (an industrial motor PD),
    or gravity only (Tomei's PD / a regulator following the set point). ``pace``: called every few
    samples while the table is built (the planner thread's wait at the cycle gate; None: no waits)."""
    n = nominal.n
    if pace is not None:  # the blend below is one vectorized stretch of the GIL: an open cycle goes first
        pace()
    t = np.arange(int(round(move.total_s / period_s)) + 1) * period_s - move.start_s
    q_end = q_start + move.delta(n)
    derivs = rest_to_rest(t, move.duration_s, q_start, q_end)
    if feedforward == "rigid":
        return rigid_reference(nominal.model, nominal.B, nominal.K, derivs, period_s, pace)
    if feedforward == "gravity":
        return gravity_reference(nominal.model, nominal.K, derivs, period_s, pace)
    return elastic_inverse_dynamics(nominal.model, nominal.B, nominal.K, nominal.D, nominal.S, derivs, period_s,
                                    pace=pace)


def rest_reference(nominal: RobotDescription, q: np.ndarray, period_s: float) -> ReferenceTable:
    """Rest at q: the static equilibrium each feedforward reduces to when q_d is constant (all its
    derivatives zero): tau_J,d = g(q), theta_d = q + K^-1 g(q) (model (2) at rest; Albu-Schaeffer (17)),
    tau_d = g(q), no velocity. In closed form, one gravity call: INVDYN on a constant trajectory gives the
    same to rounding (tests/unit/test_trajectory_limits.py), but costs a table's worth of numpy in the first estimated cycle."""
    return gravity_reference(nominal.model, nominal.K, [np.asarray(q, dtype=float)[None, :]], period_s)
