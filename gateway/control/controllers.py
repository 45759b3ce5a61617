"""Joint controllers for elastic-joint robots, as pure functions of (parameters, state, reference).

- Motor PD with gravity compensation (Tomei [10] / Albu-Schaeffer's baseline):
      tau_m = K_P (theta_d - theta) + K_D (theta_d' - theta') + tau_ff,
  tau_ff = g(q_d) for regulation (theta_d = q_d + K^-1 g(q_d), (17)) or tau_d for tracking.
- Albu-Schaeffer and Hirzinger (6) / (14):
      tau_m = K_P q1~ - K_D q1' - K_T K^-1 tau - K_S K^-1 tau' + (K + K_T) K^-1 g(q2d) + tau_F,
  q1 = theta (motor), q2 = q (link), tau = K (q1 - q2) the joint torque, q1d from (17).
  Checked at start-up against (24), (27) and (36); refused otherwise.
- De Luca's observer-based full-state controller (13): tau = K_P (x_d - xi) + tau_d, with K_P per
  joint from pole placement on the linearized joint.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import pinocchio as pin
from scipy.signal import place_poles

from robot_model.description import Friction
from robot_model.dynamics import gravity_jacobian


class UnsafeGainError(ValueError):
    """Gains that violate a stability condition of Albu-Schaeffer and Hirzinger; names it and the numbers."""


# ---- linearized single joint ---------------------------------------------------------------

def joint_state_space(B: float, K: float, D: float, m: float) -> tuple[np.ndarray, np.ndarray]:
    """(A, b) of one elastic joint with constant link inertia m, state (theta, q, theta', q'), input tau_m."""
    A = np.array([[0, 0, 1, 0], [0, 0, 0, 1],
                  [-K / B, K / B, -D / B, D / B], [K / m, -K / m, D / m, -D / m]], dtype=float)
    b = np.array([[0.0], [0.0], [1.0 / B], [0.0]])
    return A, b


def closed_loop_poles(B: float, K: float, D: float, m: float, k_state: np.ndarray) -> np.ndarray:
    """Poles of tau = -k_state . x on the linearized joint (x = deviation of (theta, q, theta', q'))."""
    A, b = joint_state_space(B, K, D, m)
    return np.linalg.eigvals(A - b @ np.asarray(k_state, dtype=float).reshape(1, 4))


def bandwidth(poles: np.ndarray) -> float:
    """The slowest closed-loop pole's magnitude (rad/s)."""
    return float(np.min(np.abs(poles)))


def min_damping(poles: np.ndarray) -> float:
    return float(np.min(-poles.real / np.maximum(np.abs(poles), 1e-12)))


def full_state_gains(B: float, K: float, D: float, m: float, slow_rad_s: float = 30.0,
                     fast_rad_s: float | None = None, zeta_slow: float = 0.9, zeta_fast: float = 0.7) -> np.ndarray:
    """K_P row of (13) for one joint by pole placement: a pair at slow_rad_s and one at fast_rad_s."""
    A, b = joint_state_space(B, K, D, m)
    w_el = np.sqrt(K * (1 / B + 1 / m))
    wf = fast_rad_s if fast_rad_s is not None else max(2.0 * slow_rad_s, w_el)
    poles = []
    for w, z in ((slow_rad_s, zeta_slow), (wf, zeta_fast)):
        poles += [complex(-z * w, w * np.sqrt(1 - z * z)), complex(-z * w, -w * np.sqrt(1 - z * z))]
    return place_poles(A, b, np.asarray(poles)).gain_matrix.ravel()


def _pd_state_gain(kp: float, kd: float) -> np.ndarray:
    return np.array([kp, 0.0, kd, 0.0])


def motor_pd_for_bandwidth(B: float, K: float, D: float, m: float, omega_rad_s: float,
                           zeta: float = 1.0) -> tuple[float, float]:
    """(k_p, k_d) of a motor-only PD tuned as industrial PDs are, as if the joint were rigid
    (inertia B + m, critically damped: k_p = (B + m) w^2, k_d = 2 zeta w (B + m)), with w chosen so
    that the slowest closed-loop pole of the *elastic* joint is at omega: equal slowest bandwidth."""
    J = B + m

    def slowest(w: float) -> float:
        return bandwidth(closed_loop_poles(B, K, D, m, _pd_state_gain(J * w * w, 2 * zeta * w * J)))

    lo, hi = 1e-3, 1e4
    if slowest(hi) < omega_rad_s:
        raise UnsafeGainError(f"no motor PD reaches a slowest closed-loop pole of {omega_rad_s} rad/s "
                              f"(the locked-motor link mode sqrt(K/m) = {np.sqrt(K / m):.1f} rad/s bounds it)")
    for _ in range(100):
        w = 0.5 * (lo + hi)
        if slowest(w) < omega_rad_s:
            lo = w
        else:
            hi = w
    poles = closed_loop_poles(B, K, D, m, _pd_state_gain(J * hi * hi, 2 * zeta * hi * J))
    if np.max(poles.real) >= 0:
        raise UnsafeGainError(f"the motor PD for {omega_rad_s} rad/s is unstable on the elastic joint: poles {poles}")
    return J * hi * hi, 2 * zeta * hi * J


def albu_state_gain(K: float | np.ndarray, kP: float | np.ndarray, kD: float | np.ndarray, kT: float | np.ndarray,
                    kS: float | np.ndarray) -> np.ndarray:
    """(14) as linear state feedback on (theta, q, theta', q') deviations: -(kP + kT) th + kT q - (kD + kS) th' + kS q'
    (per-joint arrays give one column per joint)."""
    return np.array([kP + kT, -kT, kD + kS, -kS])


def albu_gains_for_bandwidth(B: float, K: float, D: float, m: float, omega_rad_s: float,
                             alpha: float) -> tuple[float, float, float, float]:
    """(k_P, k_D, k_T, k_S) of (14) with bandwidth omega, best damped, satisfying (24), (27), (36).

    k_S = k_T d / k makes the numerator of (36) vanish, so any k_D > 0 is passive; the search runs
    over k_T (torque feedback: the motor inertia seen by the link shrinks by k / (k + k_T)) and k_D,
    with k_P set by bisection for the bandwidth.
    """
    best = None
    for kT in np.concatenate([[0.0], np.geomspace(0.05 * K, 20 * K, 24)]):
        kS = kT * D / K
        for kD in np.geomspace(1.0, 1e5, 50):
            lo, hi = 1e-3, 1e8
            for _ in range(50):
                kP = np.sqrt(lo * hi)
                if bandwidth(closed_loop_poles(B, K, D, m, albu_state_gain(K, kP, kD, kT, kS))) < omega_rad_s:
                    lo = kP
                else:
                    hi = kP
            kP = hi
            poles = closed_loop_poles(B, K, D, m, albu_state_gain(K, kP, kD, kT, kS))
            if np.max(poles.real) >= 0 or abs(bandwidth(poles) / omega_rad_s - 1) > 1e-3:
                continue
            try:
                check_albu_schaeffer_gains(np.array([K]), np.array([D]), np.array([kP]), np.array([kD]),
                                           np.array([kT]), np.array([kS]), alpha)
            except UnsafeGainError:
                continue
            score = min_damping(poles)
            if best is None or score > best[0]:
                best = (score, kP, kD, kT, kS)
    if best is None:
        raise UnsafeGainError(f"no gains of (14) reach {omega_rad_s} rad/s within (24), (27), (36)")
    return best[1], best[2], best[3], best[4]


def stiffness_controller_kp(K: float, kT: float, link_stiffness_nm_per_rad: float) -> float:
    """k_P of (14) for a stiffness controller: the link then yields to an external torque with the
    stiffness k k_P / (k_P + k_T + k) (the series of joint and controller springs, cf. (27), (40)),
    so k_P = k_s (k_T + k) / (k - k_s). Position control is the limit k_s -> k; torque control is
    k_P = 0 (outside the regulation proof, which needs k_P > 0)."""
    if not 0 < link_stiffness_nm_per_rad < K:
        raise UnsafeGainError(f"a link stiffness of {link_stiffness_nm_per_rad:g} N m/rad needs 0 < k_s < k = {K:g}")
    return link_stiffness_nm_per_rad * (kT + K) / (K - link_stiffness_nm_per_rad)


# ---- stability conditions of Albu-Schaeffer and Hirzinger -----------------------------------

def gravity_stiffness_bound(model: pin.Model, lower: np.ndarray, upper: np.ndarray, samples: int = 2000,
                            seed: int = 0) -> float:
    """alpha of (11)/(12): a bound of ||dg/dq||_2 over the joint limits (sampled, plus the box corners)."""
    rng = np.random.default_rng(seed)
    data = model.createData()
    n = model.nq
    pts = list(rng.uniform(lower, upper, size=(samples, n)))
    if n <= 6:
        for mask in range(1 << n):
            pts.append(np.where([(mask >> i) & 1 for i in range(n)], upper, lower))
    alpha = max(np.linalg.norm(gravity_jacobian(model, data, q), 2) for q in pts)
    return float(alpha) * 1.05  # 5 % margin for what sampling missed


def check_albu_schaeffer_gains(K: np.ndarray, D: np.ndarray, kP: np.ndarray, kD: np.ndarray, kT: np.ndarray,
                               kS: np.ndarray, alpha: float) -> None:
    """Raise ``UnsafeGainError`` unless (24), (27) and (36) hold for every joint."""
    for i in range(len(K)):
        k, d = K[i], D[i]
        if not k + kT[i] > 0:
            raise UnsafeGainError(f"joint {i + 1}: (24) needs k + k_T > 0, got {k:g} + {kT[i]:g}")
        if not kP[i] > 0:
            raise UnsafeGainError(f"joint {i + 1}: (27) needs k_P > 0, got {kP[i]:g}")
        if not alpha < k:
            raise UnsafeGainError(f"joint {i + 1}: (27) needs alpha < k: alpha = {alpha:g} N m/rad, k = {k:g}")
        bound = k * kP[i] / (kP[i] + kT[i] + k)
        if not alpha < bound:
            raise UnsafeGainError(f"joint {i + 1}: (27) needs alpha < k k_P / (k_P + k_T + k) = {bound:g}; "
                                  f"alpha = {alpha:g} N m/rad (raise k_P = {kP[i]:g})")
        if d <= 0:
            if abs(kS[i] * k - kT[i] * d) > 0:
                raise UnsafeGainError(f"joint {i + 1}: (36) with d = 0 needs k_S k = k_T d (i.e. k_S = 0)")
            continue
        need = (kS[i] * k - kT[i] * d) ** 2 / (4 * k * d * (k + kT[i]))
        if not kD[i] > need:
            raise UnsafeGainError(f"joint {i + 1}: (36) needs k_D > (k_S k - k_T d)^2 / (4 k d (k + k_T)) = "
                                  f"{need:g}; k_D = {kD[i]:g} (k_S = {kS[i]:g}, k_T = {kT[i]:g}, k = {k:g}, d = {d:g})")


def lyapunov_18(model: pin.Model, data: pin.Data, J: np.ndarray, K: np.ndarray, kP: np.ndarray, kT: np.ndarray,
                q1: np.ndarray, q2: np.ndarray, dq1: np.ndarray, dq2: np.ndarray, q1d: np.ndarray,
                q2d: np.ndarray) -> float:
    """V of Albu-Schaeffer (18); U_G from Pinocchio's potential energy (its gradient is g(q), (10))."""
    M = pin.crba(model, data, q2)
    M = np.triu(M) + np.triu(M, 1).T
    w = K / (K + kT)
    e1, e2 = q1d - q1, q2d - q2
    g_d = pin.computeGeneralizedGravity(model, data, q2d).copy()
    U = pin.computePotentialEnergy(model, data, q2)
    U_d = pin.computePotentialEnergy(model, data, q2d)
    return float(0.5 * dq1 @ (w * J * dq1) + 0.5 * dq2 @ M @ dq2 + 0.5 * (e1 - e2) @ (K * (e1 - e2))
                 + 0.5 * e1 @ (kP * w * e1) + U - U_d + e2 @ g_d)


# ---- friction compensation -------------------------------------------------------------------

class FrictionCompensation:
    """Nominal Albu-Schaeffer (4) sliding friction, smoothed through zero velocity (tanh) so the
    compensation never chatters on estimation noise:
        tau_F = (c + a |tau_j|) tanh(theta' / band) + v theta',   tau_j = K (theta - q).
    Plain floats per joint, parameters unpacked once: on three joints a third of numpy's cost."""

    def __init__(self, fr: Friction, K: np.ndarray, velocity_band_rad_s: float = 0.02) -> None:
        self.params = list(zip(fr.coulomb_nm.tolist(), fr.torque_coeff.tolist(), fr.viscous_nms_per_rad.tolist(),
                               np.asarray(K, dtype=float).tolist()))
        self.band = velocity_band_rad_s

    def __call__(self, dtheta: Sequence[float], theta: Sequence[float], q: Sequence[float]) -> np.ndarray:
        band = self.band
        return np.array([(c + a * abs(k * (th - qq))) * math.tanh(w / band) + v * w
                         for (c, a, v, k), w, th, qq in zip(self.params, dtheta, theta, q)])


# ---- controllers (small stateful classes around the pure laws) -------------------------------

class ControlInput(NamedTuple):
    """What a controller may use in one cycle (SI, observed joints)."""

    xi: np.ndarray  # observer estimate (theta, q, theta', q')
    theta_meas: np.ndarray
    tau_j_meas: np.ndarray
    x_d: np.ndarray  # desired (theta, q, theta', q')
    tau_d: np.ndarray  # nominal torque from INVDYN
    q_d: np.ndarray  # desired link position (regulation set point)


def state_feedback_matrix(k_rows: np.ndarray) -> np.ndarray:
    """The n x 4n matrix of per-joint rows (k_theta, k_q, k_theta', k_q') acting on the stacked
    xi = (theta, q, theta', q'): block diagonal per joint, so the law stays decentralized."""
    k_rows = np.asarray(k_rows, dtype=float)
    n = k_rows.shape[0]
    F = np.zeros((n, 4 * n))
    idx = np.arange(n)
    for j in range(4):
        F[idx, j * n + idx] = k_rows[:, j]
    return F


@dataclass(frozen=True)
class LinearizedJoints:
    """The per-joint models (B, K, D, m_ii at the design pose) a controller was designed on: gains
    changed at run time are checked on them before they are applied."""

    B: np.ndarray
    K: np.ndarray
    D: np.ndarray
    m: np.ndarray

    def check_stable(self, k_rows: np.ndarray, what: str) -> None:
        """Raise ``UnsafeGainError`` unless tau = -k_rows . x is asymptotically stable on every joint."""
        for i in range(len(self.B)):
            poles = closed_loop_poles(self.B[i], self.K[i], self.D[i], self.m[i], k_rows[i])
            if not np.max(poles.real) < 0:
                raise UnsafeGainError(f"joint {i + 1}: {what} gains {np.round(k_rows[i], 6).tolist()} leave the "
                                      f"linearized joint unstable (closed-loop poles {np.round(poles, 3).tolist()})")


def _gain_vector(payload: dict[str, Any], key: str, n: int, default: np.ndarray) -> np.ndarray:
    if key not in payload:
        return default
    v = np.asarray(payload[key], dtype=float).ravel()
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise UnsafeGainError(f"gain {key!r}: expected {n} finite numbers, got {payload[key]!r}")
    return v


def _check_gain_keys(payload: dict[str, Any], allowed: tuple[str, ...], name: str) -> None:
    unknown = sorted(set(payload) - set(allowed))
    if unknown:
        raise UnsafeGainError(f"{name} has no gains {unknown}; its gains are {list(allowed)}")


class _TrackingStateFeedback:
    """tau = F (x_d - xi) + tau_d with a block-diagonal F: motor PD and (13) alike."""

    name = "state_feedback"

    def __init__(self, k_rows: np.ndarray, joints: LinearizedJoints | None) -> None:
        self.revision = 0  # bumped by every gain change: the native engine re-reads the gains then
        self.joints = joints
        self._k_rows = np.asarray(k_rows, dtype=float)
        self._F = state_feedback_matrix(self._k_rows)

    @property
    def k_rows(self) -> np.ndarray:
        return self._k_rows.copy()

    def _set_rows(self, k_rows: np.ndarray) -> None:
        if self.joints is not None:
            self.joints.check_stable(k_rows, self.name)
        self._k_rows = k_rows
        self._F = state_feedback_matrix(k_rows)
        self.revision += 1

    @property
    def feedback_matrix(self) -> np.ndarray:
        """F of tau = F (x_d - xi) + tau_d (n x 4n)."""
        return self._F

    def __call__(self, c: ControlInput) -> np.ndarray:
        return self._F @ (c.x_d - c.xi) + c.tau_d


class MotorPD(_TrackingStateFeedback):
    """tau = K_P (theta_d - theta) + K_D (theta_d' - theta') + tau_d: motor states only."""

    name = "motor_pd"
    GAINS = ("kp", "kd")

    def __init__(self, kp: np.ndarray, kd: np.ndarray, joints: LinearizedJoints | None = None) -> None:
        super().__init__(self._rows(np.asarray(kp, dtype=float), np.asarray(kd, dtype=float)), joints)

    @staticmethod
    def _rows(kp: np.ndarray, kd: np.ndarray) -> np.ndarray:
        z = np.zeros_like(kp)
        return np.column_stack([kp, z, kd, z])

    @property
    def kp(self) -> np.ndarray:
        return self._k_rows[:, 0].copy()

    @property
    def kd(self) -> np.ndarray:
        return self._k_rows[:, 2].copy()

    @property
    def gains(self) -> dict[str, np.ndarray]:
        return {"kp": self.kp, "kd": self.kd}

    def set_gains(self, payload: dict[str, Any]) -> None:
        """{"kp": [...], "kd": [...]} (either or both); refused unless positive and stable."""
        _check_gain_keys(payload, self.GAINS, self.name)
        n = len(self._k_rows)
        kp, kd = (_gain_vector(payload, k, n, v) for k, v in (("kp", self.kp), ("kd", self.kd)))
        if not (np.all(kp > 0) and np.all(kd > 0)):
            raise UnsafeGainError(f"motor PD needs k_p > 0 and k_d > 0, got kp {kp.tolist()}, kd {kd.tolist()}")
        self._set_rows(self._rows(kp, kd))


class FullStateController(_TrackingStateFeedback):
    """De Luca et al. (13): tau = K_P (x_d - xi) + tau_d, K_P block diagonal (one row of 4 per joint)."""

    name = "full_state"
    GAINS = ("k_rows",)

    def __init__(self, k_rows: np.ndarray, joints: LinearizedJoints | None = None) -> None:
        super().__init__(k_rows, joints)

    @property
    def gains(self) -> dict[str, np.ndarray]:
        return {"k_rows": self.k_rows}

    def set_gains(self, payload: dict[str, Any]) -> None:
        """{"k_rows": [[k_theta, k_q, k_theta', k_q'], ...]} per joint; refused unless stable."""
        _check_gain_keys(payload, self.GAINS, self.name)
        rows = np.asarray(payload.get("k_rows", self._k_rows), dtype=float)
        if rows.shape != self._k_rows.shape or not np.all(np.isfinite(rows)):
            raise UnsafeGainError(f"gain 'k_rows': expected {self._k_rows.shape[0]} rows of 4 finite numbers, "
                                  f"got {payload.get('k_rows')!r}")
        self._set_rows(rows)


@dataclass(frozen=True)
class GainSchedule:
    """Gains of (14) designed on a grid of link inertias m_ii (Albu-Schaeffer and Hirzinger, Fig. 7):
    per joint, (k_P, k_D, k_T, k_S) for each grid inertia, every point checked against (24), (27), (36);
    ``at(m)`` interpolates linearly in m (between two passive designs)."""

    m_grid: np.ndarray  # (n, G)
    gains: np.ndarray  # (n, G, 4)

    def at(self, m: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        out = np.empty((len(m), 4))
        for i in range(len(m)):
            for j in range(4):
                out[i, j] = np.interp(m[i], self.m_grid[i], self.gains[i, :, j])
        return out[:, 0], out[:, 1], out[:, 2], out[:, 3]


def design_gain_schedule(B: np.ndarray, K: np.ndarray, D: np.ndarray, m_min: np.ndarray, m_max: np.ndarray,
                         omega_rad_s: float, alpha: float, points: int = 5) -> GainSchedule:
    n = len(B)
    grid = np.vstack([np.geomspace(max(m_min[i], 1e-3), m_max[i], points) for i in range(n)])
    gains = np.array([[albu_gains_for_bandwidth(B[i], K[i], D[i], m, omega_rad_s, alpha) for m in grid[i]]
                      for i in range(n)])
    return GainSchedule(grid, gains)


class AlbuSchaefferController:
    """(6)/(14) with gravity term (K + K_T) K^-1 g(q2d); torque from the sensor or from the observer.

    Linear in the estimate for fixed gains and set point, so a cycle is one product: with
    tau = K (q1 - q2) and tau' = K (q1' - q2'),
        tau_m = -(k_P + k_T) q1 + k_T q2 - (k_D + k_S) q1' + k_S q2' + k_P q1d + (K + k_T) K^-1 g(q2d),
    (with the sensor's tau: -k_P q1 - k_T K^-1 tau_meas - ...). The matrix is rebuilt when the gains
    change (run-time change, or the schedule of Fig. 7 every 10 cycles), the offset when q2d does.
    """

    name = "albu_schaeffer"
    GAINS = ("kP", "kD", "kT", "kS")

    def __init__(self, model: pin.Model, K: np.ndarray, kP: np.ndarray, kD: np.ndarray, kT: np.ndarray,
                 kS: np.ndarray, torque_source: str = "observer", schedule: GainSchedule | None = None,
                 alpha: float | None = None, D: np.ndarray | None = None) -> None:
        if torque_source not in ("observer", "sensor"):
            raise ValueError(f"torque_source {torque_source!r}: expected 'observer' or 'sensor'")
        self.model = model
        self.K = np.asarray(K, dtype=float)
        self.torque_source = torque_source  # "sensor": tau from the joint-torque sensor, tau' from the observer
        self.schedule = schedule  # gain scheduling with m_ii(q) (their Fig. 7), re-read every 10 cycles
        self.alpha = alpha  # the gravity-stiffness bound of (27), for checking run-time gain changes
        self.D = D
        self.revision = 0  # bumped by every gain change: the native engine re-reads the gains then
        # set by the native engine, whose schedule evaluates the gains of Fig. 7: the gains it applies now
        self.live_gains: Callable[[], tuple[np.ndarray, ...]] | None = None
        self._data = model.createData()
        self._calls = 0
        self._q2d_key: bytes | None = None
        self._g_d = np.zeros(len(self.K))
        self._q1d = np.zeros(len(self.K))
        self._apply(*(np.asarray(g, dtype=float) for g in (kP, kD, kT, kS)))

    @property
    def gains(self) -> dict[str, np.ndarray]:
        if self.live_gains is not None and self.schedule is not None:
            return dict(zip(self.GAINS, (np.array(g, dtype=float) for g in self.live_gains())))
        return {"kP": self.kP.copy(), "kD": self.kD.copy(), "kT": self.kT.copy(), "kS": self.kS.copy()}

    def _apply(self, kP: np.ndarray, kD: np.ndarray, kT: np.ndarray, kS: np.ndarray) -> None:
        self.kP, self.kD, self.kT, self.kS = kP, kD, kT, kS
        self.revision += 1
        sensor = self.torque_source == "sensor"
        rows = albu_state_gain(self.K, kP, kD, kT, kS).T  # (14) on (q1, q2, q1', q2'), tau = K (q1 - q2)
        if sensor:  # -k_T K^-1 tau from the torque sensor instead of from K (q1 - q2)
            rows[:, 0] -= kT
            rows[:, 1] += kT
        self._F = -state_feedback_matrix(rows)
        self._tau_gain = -kT / self.K if sensor else None
        self._offset = None  # rebuilt with the set point

    def set_gains(self, payload: dict[str, Any]) -> None:
        """{"kP": [...], "kD": ..., "kT": ..., "kS": ...} (any subset); refused unless (24), (27), (36) hold."""
        _check_gain_keys(payload, self.GAINS, self.name)
        n = len(self.K)
        new = {k: _gain_vector(payload, k, n, v) for k, v in self.gains.items()}
        if self.alpha is None or self.D is None:
            raise UnsafeGainError("this controller was built without alpha and D: (27) and (36) cannot be checked, "
                                  "so run-time gain changes are refused")
        check_albu_schaeffer_gains(self.K, self.D, new["kP"], new["kD"], new["kT"], new["kS"], self.alpha)
        self.schedule = None  # gains set by hand override the schedule
        self._apply(new["kP"], new["kD"], new["kT"], new["kS"])

    def reference(self, q2d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(q1d, g(q2d)) with q1d = q2d + K^-1 g(q2d), (17); cached while q2d is unchanged."""
        key = q2d.tobytes()  # an exact comparison at a fifth of np.array_equal's cost
        if key != self._q2d_key:
            self._q2d_key = key
            self._g_d = pin.computeGeneralizedGravity(self.model, self._data, q2d).copy()
            self._q1d = q2d + self._g_d / self.K
            self._offset = None
        return self._q1d, self._g_d

    def __call__(self, c: ControlInput) -> np.ndarray:
        if self.schedule is not None and self._calls % 10 == 0:
            n = len(self.K)
            M = pin.crba(self.model, self._data, c.xi[n:2 * n])
            self._apply(*self.schedule.at(np.diag(M).copy()))
        self._calls += 1
        q1d, g_d = self.reference(c.q_d)
        if self._offset is None:
            self._offset = self.kP * q1d + (self.K + self.kT) / self.K * g_d
        tau = self._F @ c.xi + self._offset
        if self._tau_gain is not None:
            tau += self._tau_gain * c.tau_j_meas
        return tau
