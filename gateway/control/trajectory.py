"""Rest-to-rest link trajectories and the elastic-joint inverse dynamics that feed De Luca's (13).

q_d(t) is a degree-9 polynomial blend with zero velocity, acceleration, jerk and snap at both
ends, so its derivatives up to the 4th are smooth: what the inverse dynamics of an elastic joint
needs (theta_d'' contains q_d'''' when D = 0).

INVDYN for model (2) with visco-elastic joints (De Luca et al. Sec. V.B, [17], [19]):
    tau_J,d = M(q_d) q_d'' + S theta_d'' + n(q_d, q_d')        (link row of (2))
    D delta' + K delta = tau_J,d,   delta = theta_d - q_d         (transmission)
    tau_d = B theta_d'' + S^T q_d'' + tau_J,d                      (motor row of (2))
With D > 0 the torsion delta follows a stable first-order filter of tau_J,d (integrated exactly
per sample); with D = 0, delta = K^-1 tau_J,d. S couples theta_d'' back into tau_J,d: it is
strictly upper triangular and small, resolved by fixed-point passes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np
import pinocchio as pin
from scipy.signal import lfilter

from robot_model.dynamics import motor_position_at_rest

PACE_SAMPLES = 8  # samples between two calls of a table builder's pace (a few Pinocchio calls each)
# s(tau) = 126 tau^5 - 420 tau^6 + 540 tau^7 - 315 tau^8 + 70 tau^9: s(0)=0, s(1)=1, derivatives 1..4 zero at both ends
_BLEND = np.array([70.0, -315.0, 540.0, -420.0, 126.0, 0.0, 0.0, 0.0, 0.0, 0.0])


def blend(tau: np.ndarray, order: int) -> np.ndarray:
    """The order-th derivative (with respect to tau) of the degree-9 rest-to-rest blend."""
    c = np.polyder(_BLEND, order) if order else _BLEND
    t = np.clip(tau, 0.0, 1.0)
    out = np.polyval(c, t)
    return np.where((tau < 0) | (tau > 1), 0.0 if order else np.where(tau > 1, 1.0, 0.0), out)


def rest_to_rest(t_s: np.ndarray, duration_s: float, q_start: np.ndarray, q_end: np.ndarray) -> list[np.ndarray]:
    """[q_d, q_d', q_d'', q_d''', q_d''''] at times t_s (each shape (len(t), n))."""
    tau = np.asarray(t_s, dtype=float) / duration_s
    dq = np.asarray(q_end) - np.asarray(q_start)
    out = []
    for order in range(5):
        b = blend(tau, order) / duration_s**order
        out.append((q_start if order == 0 else 0.0) + np.outer(b, dq))
    return out


@dataclass(frozen=True)
class ReferenceTable:
    """Per cycle: desired state x_d = (theta_d, q_d, theta_d', q_d') and nominal torque tau_d."""

    period_s: float
    x_d: np.ndarray  # (N, 4n)
    tau_d: np.ndarray  # (N, n)
    tau_j_d: np.ndarray  # (N, n)
    q_d: np.ndarray  # (N, n)

    def at(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        i = min(max(k, 0), len(self.tau_d) - 1)
        return self.x_d[i], self.tau_d[i]


def _paced(N: int, pace: Callable[[], None] | None) -> Iterator[int]:
    """0 .. N-1, with ``pace`` called before every PACE_SAMPLES-th (the move planner's wait at the gateway's
    cycle gate, plumbing.sink_worker.HoldOff: a plan computed beside real-time cycles takes the GIL mostly
    between them; it returns at once where the gate is never closed, lock-step and offline). None: no calls."""
    for i in range(N):
        if pace is not None and i % PACE_SAMPLES == 0:
            pace()
        yield i


def elastic_inverse_dynamics(model: pin.Model, B: np.ndarray, K: np.ndarray, D: np.ndarray, S: np.ndarray,
                             derivs: list[np.ndarray], period_s: float, passes: int = 3,
                             pace: Callable[[], None] | None = None) -> ReferenceTable:
    """INVDYN (x_d, tau_d) of the sampled trajectory ``derivs`` = [q, q', q'', q''', q''''] (see module doc).
    ``pace``: called every PACE_SAMPLES samples of the per-sample loop (_paced) and before each pass."""
    q, dq, ddq, d3q, d4q = derivs
    N, n = q.shape
    data = model.createData()
    tau_rigid = np.zeros((N, n))
    dtau_dq, dtau_dv, M_upper = (np.zeros((N, n, n)) for _ in range(3))
    for i in _paced(N, pace):
        tau_rigid[i] = pin.rnea(model, data, q[i], dq[i], ddq[i])
        pin.computeRNEADerivatives(model, data, q[i], dq[i], ddq[i])
        dtau_dq[i], dtau_dv[i], M_upper[i] = data.dtau_dq, data.dtau_dv, data.M  # M: upper triangle only
    M = np.triu(M_upper) + np.swapaxes(np.triu(M_upper, 1), 1, 2)
    # d tau_rigid / dt = dtau/dq q' + dtau/dq' q'' + M q''' (all samples at once)
    dtau_rigid = (np.einsum("kij,kj->ki", dtau_dq, dq) + np.einsum("kij,kj->ki", dtau_dv, ddq)
                  + np.einsum("kij,kj->ki", M, d3q))
    # d2 tau_rigid / dt2 by central differences of the analytic first derivative
    d2tau_rigid = np.gradient(dtau_rigid, period_s, axis=0)
    ddtheta = ddq.copy()
    for _ in range(passes):
        if pace is not None:  # each pass is a vectorized stretch (gradients, the torsion filter)
            pace()
        tau_j = tau_rigid + ddtheta @ S.T
        dtau_j = dtau_rigid + np.gradient(ddtheta, period_s, axis=0) @ S.T
        d2tau_j = d2tau_rigid
        if np.all(D == 0):
            delta = tau_j / K
            ddelta = dtau_j / K
            dddelta = d2tau_j / K
        else:
            delta, ddelta = _torsion_filter(tau_j, dtau_j, K, D, period_s)
            dddelta = (dtau_j - K * ddelta) / np.where(D > 0, D, 1.0)
        ddtheta = ddq + dddelta
    theta = q + delta
    dtheta = dq + ddelta
    tau_d = ddtheta * B + ddq @ S + tau_j
    x_d = np.hstack([theta, q, dtheta, dq])
    return ReferenceTable(period_s, x_d, tau_d, tau_j, q)


def _torsion_filter(tau_j: np.ndarray, dtau_j: np.ndarray, K: np.ndarray, D: np.ndarray,
                    T: float) -> tuple[np.ndarray, np.ndarray]:
    """delta with D delta' + K delta = tau_J, from rest (delta(0) = K^-1 tau_J(0)); exact for FOH input."""
    a = np.where(D > 0, K / np.where(D > 0, D, 1.0), np.inf)
    # exact solution with tau_J linear over each sample: the particular part follows the ramp,
    # delta_p(t) = (tau + slope (t - 1/a)) / K, so delta_i = dp1_i + (delta_{i-1} - dp0_i) e:
    # the first-order recursion delta_i = e delta_{i-1} + (dp1_i - e dp0_i), run by lfilter
    e = np.exp(-a * T)
    slope = np.diff(tau_j, axis=0) / T
    dp0 = (tau_j[:-1] - slope / a) / K
    dp1 = (tau_j[1:] - slope / a) / K
    delta = np.empty_like(tau_j)
    delta[0] = tau_j[0] / K
    for j in range(tau_j.shape[1]):
        zi = np.array([e[j] * delta[0, j]])
        delta[1:, j], _ = lfilter([1.0], [1.0, -e[j]], dp1[:, j] - e[j] * dp0[:, j], zi=zi)
    ddelta = (tau_j - K * delta) / np.where(D > 0, D, 1.0)
    return delta, ddelta


def rigid_reference(model: pin.Model, B: np.ndarray, K: np.ndarray, derivs: list[np.ndarray],
                    period_s: float, pace: Callable[[], None] | None = None) -> ReferenceTable:
    """What a controller that ignores joint elasticity commands: tau_d = (M + B) q_d'' + n(q_d, q_d'),
    theta_d = q_d + K^-1 g(q_d) (static deflection only), theta_d' = q_d'."""
    q, dq, ddq = derivs[:3]
    data = model.createData()
    N, n = q.shape
    tau_d = np.zeros((N, n))
    theta = np.zeros((N, n))
    for i in _paced(N, pace):
        tau_d[i] = pin.rnea(model, data, q[i], dq[i], ddq[i]) + B * ddq[i]
        theta[i] = motor_position_at_rest(model, K, q[i], data)
    x_d = np.hstack([theta, q, dq, dq])
    return ReferenceTable(period_s, x_d, tau_d, tau_d - B * ddq, q)


def gravity_reference(model: pin.Model, K: np.ndarray, derivs: list[np.ndarray], period_s: float,
                      pace: Callable[[], None] | None = None) -> ReferenceTable:
    """Tomei's PD with gravity compensation (a regulator following the set point q_d(t)):
    theta_d = q_d + K^-1 g(q_d) (Albu-Schaeffer (17)), no velocity reference, tau_d = g(q_d)."""
    q = derivs[0]
    data = model.createData()
    N, n = q.shape
    g = np.array([pin.computeGeneralizedGravity(model, data, q[i]) for i in _paced(N, pace)])
    z = np.zeros((N, n))
    return ReferenceTable(period_s, np.hstack([q + g / K, q, z, z]), g, g, q)


# the blend's largest slope: s'(1/2) = 630 (1/2)^4 (1/2)^4, so |q_d'| <= BLEND_PEAK_SLOPE |dq| / duration
BLEND_PEAK_SLOPE = 630.0 / 256.0


@dataclass(frozen=True)
class JointLimits:
    """What a planned move must stay within, per joint (link side): URDF position and velocity
    limits, the drive's torque limit."""

    q_lower_rad: np.ndarray
    q_upper_rad: np.ndarray
    dq_max_rad_s: np.ndarray
    tau_max_nm: np.ndarray


def _deg(x: float) -> str:
    return f"{np.rad2deg(x):+.1f} deg"


def move_kinematic_violations(q_start: np.ndarray, dq: np.ndarray, duration_s: float,
                              limits: JointLimits, velocity: bool = True) -> list[str]:
    """Position and velocity limits of the rest-to-rest blend from q_start by dq, before any planning.
    The blend is monotonic (s in [0, 1]), so positions stay between start and end; its peak
    velocity is BLEND_PEAK_SLOPE |dq| / duration. One message per violated limit: joint, figure, limit."""
    out = []
    q_end = np.asarray(q_start, dtype=float) + np.asarray(dq, dtype=float)
    for i, (qe, lo, hi) in enumerate(zip(q_end, limits.q_lower_rad, limits.q_upper_rad)):
        if qe > hi:
            out.append(f"joint {i + 1}: the move ends at {_deg(qe)}, past its upper position limit {_deg(hi)}")
        elif qe < lo:
            out.append(f"joint {i + 1}: the move ends at {_deg(qe)}, past its lower position limit {_deg(lo)}")
    if velocity:
        peak = BLEND_PEAK_SLOPE * np.abs(np.asarray(dq, dtype=float)) / duration_s
        for i, (v, vmax) in enumerate(zip(peak, limits.dq_max_rad_s)):
            if v > vmax:
                out.append(f"joint {i + 1}: the move's peak link velocity is {v:.3g} rad/s, over its limit "
                           f"{vmax:.3g} rad/s (a longer duration lowers it)")
    return out


def reference_violations(table: ReferenceTable, limits: JointLimits, velocity: bool = True) -> list[str]:
    """Limits along a planned reference: link position q_d, link velocity q_d' (tracked references),
    and the motor torque demand tau_d (INVDYN (see module doc), or g(q_d) for a set point) against
    the torque limit. One message per violated limit, with the worst figure and the cycle it occurs in."""
    n = table.q_d.shape[1]
    out = []
    for i in range(n):
        q = table.q_d[:, i]
        if q.max() > limits.q_upper_rad[i]:
            out.append(f"joint {i + 1}: link position reaches {_deg(q.max())}, past its upper limit "
                       f"{_deg(limits.q_upper_rad[i])}")
        if q.min() < limits.q_lower_rad[i]:
            out.append(f"joint {i + 1}: link position reaches {_deg(q.min())}, past its lower limit "
                       f"{_deg(limits.q_lower_rad[i])}")
        if velocity:
            v = np.abs(table.x_d[:, 3 * n + i])
            if v.max() > limits.dq_max_rad_s[i]:
                out.append(f"joint {i + 1}: link velocity reaches {v.max():.3g} rad/s, over its limit "
                           f"{limits.dq_max_rad_s[i]:.3g} rad/s")
        tau = np.abs(table.tau_d[:, i])
        if tau.max() > limits.tau_max_nm[i]:
            out.append(f"joint {i + 1}: the motor torque demand reaches {tau.max():.4g} N m, over its limit "
                       f"{limits.tau_max_nm[i]:.4g} N m")
    return out
