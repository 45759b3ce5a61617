"""The acceleration-based state observer of De Luca, Schroeder and Thuemmel.

State x = (x1, x2, x3, x4) = (theta, q, theta', q') per joint block, input u = tau, outputs
y1 = theta, y2 = q'' (3).

- Theorem 1, model (1), observer (6):
      xi' = [A; 0] xi + G u + L (y1 - C xi) + [0; 0; 0; I] y2,
  error e' = A_obs e, A_obs = [A; 0] - L C, independent of the link dynamics (Remark 1).
- Theorem 2, model (2) with constant S (the paper states only the result; derivation here):
  the motor row of (2) is theta'' = B^-1 (tau - S^T q'' - D (theta' - q') - K (theta - q)).
  With q'' = y2 measured, the observer
      xi' = [A; 0] xi + G u + L (y1 - C xi) + [0; 0; -B^-1 S^T; I] y2                  (7)
  gives e3' = B^-1 (K (e2 - e1) + D (e4 - e3)) - L3 e1: the S^T q'' terms cancel exactly, so the
  error dynamics are A_obs e, the same as Theorem 1's. It is no longer decentralized (Remark 4):
  y2 of joint 3 enters the motor row of joint 2 through S_23.
- Implementable observer (12): y2 = T_A^+(xi2) (y2' - W_A(xi2, xi4)) from the accelerometer per
  (9)-(11), with T_A, W_A from Pinocchio at the estimated state.
- Gains: Remark 3's closed form, per joint, from four desired eigenvalues.
- Discretization at the loop period T: Phi = expm(A_obs T), so the discrete eigenvalues are exactly
  exp(lambda T) of the designed ones. The torque u is zero-order held (a drive holds it over the
  cycle: exact); the measurements y1, y2 are first-order held (linear between samples: exact for
  piecewise-linear signals), so the estimate at cycle k uses the samples of cycle k, without lag.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pinocchio as pin
from scipy.linalg import expm

from robot_model.accelerometer import AccelerometerKinematics
from robot_model.dynamics import link_position_at_rest
from gateway.estimation.least_squares import damped_least_squares


def char_poly_coefficients(eigenvalues: np.ndarray) -> np.ndarray:
    """(a3, a2, a1, a0) of p*(lambda) = lambda^4 + a3 lambda^3 + a2 lambda^2 + a1 lambda + a0 (Remark 3)."""
    c = np.real(np.poly(np.asarray(eigenvalues, dtype=complex)))
    return c[1:]


def remark3_gains(B: float, K: float, D: float, eigenvalues: np.ndarray) -> np.ndarray:
    """(L1, L2, L3, L4) of one joint from Remark 3's closed form (De Luca et al.)."""
    a3, a2, a1, a0 = char_poly_coefficients(eigenvalues)
    L1 = a3 - D / B
    L2 = B / K * a1 - B * D / K**2 * a0
    L3 = a2 - D / B * a3 + (D**2 - K * B) / B**2
    L4 = B / K * a0
    return np.array([L1, L2, L3, L4])


def default_observer_eigenvalues(omega_rad_s: float = 250.0) -> np.ndarray:
    """Well damped, |lambda| = omega: two pairs at damping 0.9 and 0.7 (De Luca et al., Sec. V.A)."""
    out = []
    for zeta in (0.9, 0.7):
        wd = omega_rad_s * np.sqrt(1 - zeta**2)
        out += [complex(-zeta * omega_rad_s, wd), complex(-zeta * omega_rad_s, -wd)]
    return np.asarray(out)


def observer_matrices(B: np.ndarray, K: np.ndarray, D: np.ndarray, S: np.ndarray | None = None
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """([A; 0], G, C, E) of (4), (6) and (7): xi' = [A;0] xi + G u + L (y1 - C xi) + E y2."""
    n = len(B)
    I, Z = np.eye(n), np.zeros((n, n))
    Bi = np.diag(1.0 / B)
    Km, Dm = np.diag(K), np.diag(D)
    A0 = np.block([[Z, Z, I, Z], [Z, Z, Z, I], [-Bi @ Km, Bi @ Km, -Bi @ Dm, Bi @ Dm], [Z, Z, Z, Z]])
    G = np.vstack([Z, Z, Bi, Z])
    C = np.hstack([I, Z, Z, Z])
    E = np.vstack([Z, Z, Z if S is None else -Bi @ S.T, I])
    return A0, G, C, E


def gain_matrix(L_per_joint: np.ndarray) -> np.ndarray:
    """Stack per-joint (L1..L4) rows into the (4n x n) block-diagonal L of Theorem 1."""
    n = L_per_joint.shape[0]
    L = np.zeros((4 * n, n))
    for j in range(4):
        L[j * n:(j + 1) * n, :] = np.diag(L_per_joint[:, j])
    return L


@dataclass(frozen=True)
class DiscreteObserver:
    """xi_k = Phi xi_{k-1} + Gu u_{k-1} + G0 v_{k-1} + G1 v_k, v = (y1, y2) (ZOH on u, FOH on v)."""

    A_obs: np.ndarray
    Phi: np.ndarray
    Gu: np.ndarray
    G0: np.ndarray
    G1: np.ndarray
    period_s: float


def discretize(A_obs: np.ndarray, Bu: np.ndarray, Bv: np.ndarray, T: float) -> DiscreteObserver:
    """Exact discretization: ZOH for the torque input, first-order hold for the measurements.

    With M = [[A, Bu, Bv, 0], [0, 0, 0, 0], [0, 0, 0, I/T], [0, 0, 0, 0]], expm(M T) holds Phi,
    the ZOH integral Gamma_u, and the FOH integrals Gamma_0 (of e^{As}) and Gamma_1 (of e^{As} (T-s)/T).
    """
    nx, nu, nv = A_obs.shape[0], Bu.shape[1], Bv.shape[1]
    size = nx + nu + 2 * nv
    M = np.zeros((size, size))
    M[:nx, :nx] = A_obs
    M[:nx, nx:nx + nu] = Bu
    M[:nx, nx + nu:nx + nu + nv] = Bv
    M[nx + nu:nx + nu + nv, nx + nu + nv:] = np.eye(nv) / T
    F = expm(M * T)
    Phi = F[:nx, :nx]
    Gu = F[:nx, nx:nx + nu]
    Gam1 = F[:nx, nx + nu:nx + nu + nv]  # integral of e^{A(T-s)} Bv ds, for v held at v_{k-1}
    Gam2 = F[:nx, nx + nu + nv:]  # integral of e^{A(T-s)} Bv s/T ds: the ramp part
    # v(s) = v_{k-1} + (v_k - v_{k-1}) s / T  ->  xi_k = Phi xi + Gu u + (Gam1 - Gam2) v_{k-1} + Gam2 v_k
    return DiscreteObserver(A_obs, Phi, Gu, Gam1 - Gam2, Gam2, T)


class ObserverOutput(NamedTuple):
    xi: np.ndarray  # (theta, q, theta', q') estimate, 4n
    ddq: np.ndarray  # the link acceleration fed in (11)
    sigma_min: float  # smallest singular value of T_A (inf for the ideal observer)
    singular: bool


class AccelerationObserver:
    """The implementable observer (12) (or the ideal one, (6)/(7), when q'' is given).

    One cycle is two matrix-vector products: the prediction with last cycle's q'' (for T_A, W_A at
    the predicted state), then its correction by the FOH input matrix times the change of q''.
    """

    def __init__(self, B: np.ndarray, K: np.ndarray, D: np.ndarray, period_s: float,
                 eigenvalues: np.ndarray | None = None, S: np.ndarray | None = None,
                 model: pin.Model | None = None, accel_frame_id: int | None = None,
                 sigma_min_threshold: float = 0.05) -> None:
        self.n = n = len(B)
        self.B, self.K, self.D = B, K, D
        self.S = S if S is not None and np.any(S) else None
        eig = default_observer_eigenvalues() if eigenvalues is None else np.asarray(eigenvalues)
        self.eigenvalues = eig
        self.L_per_joint = np.vstack([remark3_gains(B[i], K[i], D[i], eig) for i in range(n)])
        A0, G, C, E = observer_matrices(B, K, D, self.S)
        self.L = gain_matrix(self.L_per_joint)
        self.A_obs = A0 - self.L @ C
        d = self.disc = discretize(self.A_obs, G, np.hstack([self.L, E]), period_s)
        # xi_k = [Phi Gu G0 G1] [xi_{k-1}; u_{k-1}; v_{k-1}; v_k] with v = (y1, y2): one product
        self._transition = np.hstack([d.Phi, d.Gu, d.G0, d.G1])
        self._G1_y2 = d.G1[:, n:].copy()
        self._accelerometer = AccelerometerKinematics(model, accel_frame_id) if model is not None else None
        self.sigma_min_threshold = sigma_min_threshold
        self.xi = np.zeros(4 * n)
        self._v_prev: np.ndarray | None = None  # (y1, y2) of the last cycle
        self.singular_cycles = 0

    def reset(self, xi0: np.ndarray) -> None:
        self.xi = np.asarray(xi0, dtype=float).copy()
        self._v_prev = None

    def ddq_from_accelerometer(self, acc: np.ndarray, q: np.ndarray, dq: np.ndarray) -> tuple[np.ndarray, float, bool]:
        """(11): q'' = T_A^+(q) (y2' - W_A(q, q')); damped least squares near a singularity."""
        T, W = self._accelerometer.jacobians(q, dq)
        if self.n <= 3:
            x, smin, singular = damped_least_squares(T.tolist(), (acc - W).tolist(), self.sigma_min_threshold)
            finite = math.isfinite(smin) and math.isfinite(sum(x))
            ddq = np.array(x)
        else:  # more joints than the sensor has axes: T_A is rank deficient by construction
            U, s, Vt = np.linalg.svd(T, full_matrices=False)
            smin = float(s[-1])
            singular = smin < self.sigma_min_threshold
            lam2 = self.sigma_min_threshold**2 if singular else 0.0
            ddq = Vt.T @ ((s / (s**2 + lam2)) * (U.T @ (acc - W)))
            finite = math.isfinite(smin) and bool(np.all(np.isfinite(ddq)))
        if not finite:
            # a diverged estimate or a non-finite reading (NaN propagates through T_A, W_A and the
            # solve): flagged, the gateway faults on it
            return np.zeros(self.n), 0.0, True
        return ddq, smin, singular

    def update(self, theta: np.ndarray, u_prev: np.ndarray, acc: np.ndarray | None = None,
               ddq: np.ndarray | None = None) -> ObserverOutput:
        """One cycle: measurements of cycle k (theta, accelerometer or q''), torque of cycle k-1."""
        n = self.n
        v_prev = self._v_prev
        if v_prev is not None:
            # the state predicted with this cycle's theta and last cycle's q'' (theta must be
            # first-order held too: the gains L are large, half a sample of theta change times
            # L4 T / 2 would be a velocity error of order 0.1 rad/s)
            pred = self._transition @ np.concatenate((self.xi, u_prev, v_prev, theta, v_prev[n:]))
        else:
            pred = self.xi
        smin, singular = float("inf"), False
        if ddq is None:
            ddq, smin, singular = self.ddq_from_accelerometer(acc, pred[n:2 * n], pred[3 * n:])
            if singular:
                self.singular_cycles += 1
        if v_prev is not None:
            # xi_k: the prediction corrected by the FOH input of the q'' actually measured now
            self.xi = pred + self._G1_y2 @ (ddq - v_prev[n:])
        self._v_prev = v = np.concatenate((theta, ddq))  # a copy: callers may reuse their arrays
        ddq = v[n:]
        return ObserverOutput(self.xi, ddq, smin, singular)


def initial_state_from_rest(theta: np.ndarray, K: np.ndarray, model: pin.Model, tol: float = 1e-12,
                            max_iter: int = 100) -> np.ndarray:
    """xi(0) at rest: xi1 = theta, xi2 = q from q = theta - K^-1 g(q) (Albu-Schaeffer (17),
    robot_model.dynamics.link_position_at_rest), velocities 0."""
    q = link_position_at_rest(model, K, theta, tol=tol, max_iter=max_iter)
    z = np.zeros_like(theta)
    return np.concatenate([theta, q, z, z])
