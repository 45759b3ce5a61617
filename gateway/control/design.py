"""A controller of a named kind designed on the nominal model, linearized at a pose: full-state
(13) by pole placement, motor PD, or Albu-Schaeffer's state feedback (6) under (24), (27), (36)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gateway.control.controllers import (
    AlbuSchaefferController, FullStateController, LinearizedJoints, MotorPD, albu_gains_for_bandwidth,
    check_albu_schaeffer_gains, design_gain_schedule, full_state_gains, gravity_stiffness_bound,
    motor_pd_for_bandwidth,
)
from robot_model.description import RobotDescription
from robot_model.dynamics import mass_matrix

CONTROLLERS = ("full_state", "motor_pd", "albu_schaeffer", "none")


@dataclass(frozen=True)
class ControllerSettings:
    """The gateway config's ``controller`` block: the kind (or ``external``: torque from a client),
    the slowest closed-loop poles, the torque that (6) feeds back, friction compensation (4), the
    feedforward (None: rigid for the motor PD, elastic INVDYN otherwise), given gains (else designed)
    and gain scheduling over m_ii(q)."""

    kind: str = "full_state"
    bandwidth_rad_s: float = 30.0
    torque_source: str = "observer"
    friction_compensation: bool = True
    feedforward: str | None = None
    gains: dict | None = None
    gain_scheduling: bool = False


def inertia_range(nominal: RobotDescription, samples: int = 300, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """min and max of each m_ii(q) over the joint limits (sampled)."""
    rng = np.random.default_rng(seed)
    data = nominal.model.createData()
    diag = np.array([np.diag(mass_matrix(nominal.model, data, q))
                     for q in rng.uniform(nominal.q_lower_rad, nominal.q_upper_rad, size=(samples, nominal.n))])
    return diag.min(axis=0), diag.max(axis=0)


def build_controller(kind: str, nominal: RobotDescription, q_start: np.ndarray, bandwidth_rad_s: float,
                     torque_source: str = "observer", gains: dict | None = None, gain_scheduling: bool = False):
    """Controller of ``kind`` designed on the nominal model linearized at q_start (m_ii(q_start))."""
    if kind not in CONTROLLERS:
        raise ValueError(f"controller kind {kind!r}: expected one of {CONTROLLERS}")
    n = nominal.n
    M = mass_matrix(nominal.model, nominal.model.createData(), q_start)
    m = np.diag(M)
    B, K, D = nominal.B, nominal.K, nominal.D
    joints = LinearizedJoints(B, K, D, m)
    if kind == "full_state":
        rows = np.vstack([full_state_gains(B[i], K[i], D[i], m[i], bandwidth_rad_s) for i in range(n)])
        return FullStateController(rows, joints)
    if kind == "motor_pd":
        pd = [motor_pd_for_bandwidth(B[i], K[i], D[i], m[i], bandwidth_rad_s) for i in range(n)]
        return MotorPD(np.array([p[0] for p in pd]), np.array([p[1] for p in pd]), joints)
    if kind == "albu_schaeffer":
        alpha = gravity_stiffness_bound(nominal.model, nominal.q_lower_rad, nominal.q_upper_rad, 500)
        if gains:
            kP, kD, kT, kS = (np.asarray(gains[k], dtype=float) for k in ("kP", "kD", "kT", "kS"))
        else:
            g = [albu_gains_for_bandwidth(B[i], K[i], D[i], m[i], bandwidth_rad_s, alpha) for i in range(n)]
            kP, kD, kT, kS = (np.array([x[j] for x in g]) for j in range(4))
        check_albu_schaeffer_gains(K, D, kP, kD, kT, kS, alpha)
        schedule = None
        if gain_scheduling:
            lo, hi = inertia_range(nominal)
            schedule = design_gain_schedule(B, K, D, lo, hi, bandwidth_rad_s, alpha)
        return AlbuSchaefferController(nominal.model, K, kP, kD, kT, kS, torque_source, schedule=schedule,
                                       alpha=alpha, D=D)
    return None
