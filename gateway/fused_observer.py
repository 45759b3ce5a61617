"""A fused estimator (issue 12): encoder, joint-torque sensor and accelerometer together.

Beyond the seeds. De Luca et al.'s observer (12) uses theta and q'' only; our rig also measures the
transmitted torque tau_J = K (theta - q) + D (theta' - q') (plant (1), transmission row). Per joint,
state z = (theta, q, theta', q', d, b), d a motor-side disturbance torque (unmodelled friction), b
the bias of the q'' input (the accelerometer's offset seen through T_A^+, or the model's):

    theta'' = B^-1 (u + d - K (theta - q) - D (theta' - q') - S^T q'')     motor row of (2), d added
    q''     = a - b                                                        input: q'' from (11)
    d'      = w_d,  b' = w_b                                               random walks
    y       = (theta, tau_J) = (theta, K (theta - q) + D (theta' - q'))   measured outputs

Design choice, q'' as an *input* (as in (12)), not as a measured output: with q'' measured the link
row would need M(q) and n(q, q') in the filter (a nonlinear, coupled model); as an input the model
stays linear, decentralized (up to the S^T q'' input term, as (7)) and time invariant, so the gains
are computed once and the error dynamics are exactly designed. The accelerometer's noise enters as
process noise through the q'' input.

q'' source per joint and cycle: (11), q'' = T_A^+(q) (y2' - W_A(q, q')), for the joints the
accelerometer serves (the first three; on six joints the solve for joints 1-3 takes joints 4-6's
q'' from the model). Where there is no accelerometer (joints 4-6), T_A is singular (sigma_min below
the threshold) or the reading is flagged (saturated, robot fault), q'' comes from the link row of
model (1) driven by the *measured* joint torque: q'' = M(q)^-1 (tau_J - n(q, q')) (Pinocchio ABA;
S neglected). That is encoder and torque sensor alone: no accelerometer needed, and unlike
model_link_acceleration it does not depend on the nominal stiffness K.

Gains: a discrete steady-state Kalman gain (scipy.linalg.solve_discrete_are) from the sensors'
noise figures in the robot description (encoder counts or the wire's resolution, whichever is
coarser; torque-sensor noise and wire resolution; accelerometer noise density, mapped to q'' through
T_A at the initial pose; for the model-based q'', the torque noise through M^-1 plus a model floor).
Why Kalman rather than pole placement: with two measured outputs per joint the gain is not unique
for given poles, and the weights between a 5e-5 rad encoder wire and a 0.5 N m torque sensor are
exactly what the noise figures decide. Two gain sets (accelerometer q'' / model q''), chosen per
cycle. The same check as for (12): the error map's eigenvalues are computed and must lie inside
the unit circle (ValueError otherwise).

Discrete form at period T (exact: ZOH for u, first-order hold for q'', as observer.discretize):
    prediction  z-_k = Phi z_{k-1} + Gu u_{k-1} + G0 a_{k-1} + G1 a_k
    correction  z_k  = z-_k + L (y_k - H z-_k)
so the noise-free error obeys e_k = (I - L H) Phi e_{k-1}: its eigenvalues are the designed ones.

What it cannot remove (unobservable in this model): a constant torque-sensor offset (it reads as
torsion offset / K, as for the naive theta - tau_J / K) and an error of the nominal K (the torsion
is then off by that fraction). Both would need an absolute reference for q (the accelerometer's
gravity direction at rest) or an online stiffness estimate: not done here.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy.linalg import solve_discrete_are

from drivers.robot_description import AccelerometerKinematics, RobotDescription, mass_matrix
from gateway.least_squares import damped_least_squares
from gateway.observer import ObserverOutput, discretize

STATES = 6  # theta, q, theta', q', d, b (block order: each a block of n)
ACCEL_JOINTS = 3  # the one 3-axis accelerometer serves at most three joints
MODEL_DDQ_FLOOR_RAD_S2 = 0.3  # q'' error of the model-based q'' beyond the torque noise (mass, S, friction-free link)


def fused_matrices(B: np.ndarray, K: np.ndarray, D: np.ndarray, S: np.ndarray | None = None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, Gu, Ga, H) of the model above: z' = A z + Gu u + Ga a, y = H z, z in block order."""
    n = len(B)
    I, Z = np.eye(n), np.zeros((n, n))
    Bi = np.diag(1.0 / B)
    Km, Dm = np.diag(K), np.diag(D)
    BiS = Z if S is None else Bi @ S.T
    A = np.block([[Z, Z, I, Z, Z, Z], [Z, Z, Z, I, Z, Z], [-Bi @ Km, Bi @ Km, -Bi @ Dm, Bi @ Dm, Bi, BiS],
                  [Z, Z, Z, Z, Z, -I], [Z, Z, Z, Z, Z, Z], [Z, Z, Z, Z, Z, Z]])
    Gu = np.vstack([Z, Z, Bi, Z, Z, Z])
    Ga = np.vstack([Z, Z, -BiS, I, Z, Z])
    H = np.block([[I, Z, Z, Z, Z, Z], [Km, -Km, Dm, -Dm, Z, Z]])
    return A, Gu, Ga, H


@dataclass(frozen=True)
class NoiseFigures:
    """Per joint, per sample: measurement noise (theta, tau_J) and process noise (q'' input, d)."""

    theta_rad: np.ndarray
    tau_nm: np.ndarray
    ddq_accel_rad_s2: np.ndarray  # q'' from (11)
    ddq_model_rad_s2: np.ndarray  # q'' from the link row and the measured tau_J
    d_step_nm: np.ndarray  # random-walk step of the disturbance per cycle
    b_step_rad_s2: np.ndarray  # random-walk step of the q'' input's bias per cycle


def noise_figures(desc: RobotDescription, theta_lsb_rad: float = 0.0, tau_lsb_nm: float = 0.0,
                  acc_lsb_mps2: float = 0.0, d_step_nm: float | np.ndarray | None = None,
                  b_step_rad_s2: float = 2e-4) -> NoiseFigures:
    """The filter's noise figures from the robot description and the wire's resolutions (lsb)."""
    n = desc.n
    enc_lsb = 2.0 * math.pi / (desc.encoder_counts_per_rev * desc.gear_ratio)  # link side
    theta = np.maximum(enc_lsb, theta_lsb_rad) / math.sqrt(12.0)
    tau = np.sqrt(desc.torque_noise_nm**2 + tau_lsb_nm**2 / 12.0)
    q0 = desc.q_initial_rad
    M = mass_matrix(desc.model, desc.model.createData(), q0)
    Mi = np.linalg.inv(M)
    ddq_model = np.sqrt(np.diag(Mi @ np.diag(tau**2) @ Mi.T) + MODEL_DDQ_FLOOR_RAD_S2**2)
    spec = desc.accelerometer
    acc_sigma = math.sqrt(spec.noise_rms_mps2**2 + max(acc_lsb_mps2, spec.lsb_mps2)**2 / 12.0)
    m = min(n, ACCEL_JOINTS)
    T, _ = AccelerometerKinematics(desc.model, desc.accel_frame_id).jacobians(q0, np.zeros(n))
    Ta = T[:, :m]
    ddq_accel = ddq_model.copy()
    if np.linalg.matrix_rank(Ta) == m:
        ddq_accel[:m] = acc_sigma * np.sqrt(np.diag(np.linalg.inv(Ta.T @ Ta)))
    if d_step_nm is None:
        # friction changes by its Coulomb level within some 20 cycles at a velocity reversal
        d_step_nm = np.maximum(desc.friction.coulomb_nm, 0.1) / 20.0
    return NoiseFigures(theta, tau, ddq_accel, ddq_model, np.broadcast_to(np.asarray(d_step_nm, float), (n,)).copy(),
                        np.full(n, b_step_rad_s2))


def kalman_gain(Phi: np.ndarray, H: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state gain L = P H^T (H P H^T + R)^-1 of the a priori covariance P of the DARE
    P = Phi P Phi^T - Phi P H^T (H P H^T + R)^-1 H P Phi^T + Q. Returns (L, P)."""
    P = solve_discrete_are(Phi.T, H.T, Q, R)
    L = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    return L, P


def error_map(Phi: np.ndarray, H: np.ndarray, L: np.ndarray) -> np.ndarray:
    """e_k = (I - L H) Phi e_{k-1}: the noise-free error of the filtered estimate."""
    return (np.eye(Phi.shape[0]) - L @ H) @ Phi


def designed_eigenvalues(Phi: np.ndarray, H: np.ndarray, P: np.ndarray, R: np.ndarray) -> np.ndarray:
    """The Kalman design's closed-loop eigenvalues, from the a priori (predictor) form
    Phi - Phi P H^T (H P H^T + R)^-1 H: similar to error_map, computed independently of it."""
    Kp = Phi @ P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    return np.linalg.eigvals(Phi - Kp @ H)


def process_noise(Ga_d: np.ndarray, ddq_sigma: np.ndarray, d_step: np.ndarray, b_step: np.ndarray) -> np.ndarray:
    """Q: the q'' input's noise through its discrete input matrix, and d's and b's random walks."""
    n = len(ddq_sigma)
    Q = Ga_d @ np.diag(ddq_sigma**2) @ Ga_d.T
    Q[4 * n:, 4 * n:] += np.diag(np.concatenate([d_step**2, b_step**2]))
    return Q + 1e-30 * np.eye(Q.shape[0])  # numerically positive definite; changes nothing measurable


class FusedEstimator:
    """Encoder + torque sensor + accelerometer, with a friction/disturbance state (module docstring).

    ``update`` mirrors AccelerationObserver.update, with the measured joint torque added; ``xi`` is
    (theta, q, theta', q'), ``state`` the full z with d last."""

    def __init__(self, desc: RobotDescription, period_s: float, noise: NoiseFigures | None = None,
                 sigma_min_threshold: float = 0.05) -> None:
        self.n = n = desc.n
        self.desc = desc
        self.B, self.K, self.D = desc.B, desc.K, desc.D
        S = desc.S if desc.S is not None and np.any(desc.S) else None
        self.noise = noise or noise_figures(desc)
        A, Gu, Ga, H = fused_matrices(desc.B, desc.K, desc.D, S)
        self.A, self.H = A, H
        disc = discretize(A, Gu, Ga, period_s)
        self.Phi = disc.Phi
        self._transition = np.hstack([disc.Phi, disc.Gu, disc.G0, disc.G1])  # z, u_prev, a_prev, a_prev
        self._G1 = disc.G1.copy()
        Ga_d = disc.G0 + disc.G1
        self.R = np.diag(np.concatenate([self.noise.theta_rad**2, self.noise.tau_nm**2]))
        self.accel_joints = m = min(n, ACCEL_JOINTS)
        with_acc = self.noise.ddq_model_rad_s2.copy()
        with_acc[:m] = self.noise.ddq_accel_rad_s2[:m]
        self.gains: dict[str, np.ndarray] = {}
        self.P: dict[str, np.ndarray] = {}
        self.eigenvalues: dict[str, np.ndarray] = {}
        for mode, sigma in (("accel", with_acc), ("model", self.noise.ddq_model_rad_s2)):
            L, P = kalman_gain(self.Phi, H, process_noise(Ga_d, sigma, self.noise.d_step_nm, self.noise.b_step_rad_s2), self.R)
            eig = np.linalg.eigvals(error_map(self.Phi, H, L))
            if not np.all(np.abs(eig) < 1.0):
                raise ValueError(f"fused estimator ({mode} gains): error map not stable, max |eig| "
                                 f"{np.max(np.abs(eig)):.6f}")
            self.gains[mode], self.eigenvalues[mode], self.P[mode] = L, eig, P
        # one cycle as two products: the prior's q, q' rows (for T_A, W_A and the model), then the
        # posterior z_k = (I - L H) (T v + G1 (a_k - a_{k-1})) + L y_k in one stacked product
        ns = STATES * n
        rows = np.r_[n:2 * n, 3 * n:4 * n]
        self._prior_q_dq = self._transition[rows].copy()
        self._posterior = {mode: np.hstack([(np.eye(ns) - L @ H) @ self._transition, (np.eye(ns) - L @ H) @ self._G1, L])
                           for mode, L in self.gains.items()}
        self._accelerometer = AccelerometerKinematics(desc.model, desc.accel_frame_id)
        self._data = desc.model.createData()
        self.sigma_min_threshold = sigma_min_threshold
        self.state = np.zeros(STATES * n)
        self._a_prev: np.ndarray | None = None
        self.singular_cycles = 0
        self.model_cycles = 0  # cycles the accelerometer joints ran on encoder and torque alone

    @property
    def xi(self) -> np.ndarray:
        return self.state[:4 * self.n]

    def reset(self, xi0: np.ndarray, d0: np.ndarray | None = None) -> None:
        n = self.n
        self.state = np.concatenate([np.asarray(xi0, dtype=float)[:4 * n], np.zeros(n) if d0 is None else d0,
                                     np.zeros(n)])
        self._a_prev = None

    def model_ddq(self, q: np.ndarray, dq: np.ndarray, tau_j: np.ndarray) -> np.ndarray:
        """q'' = M(q)^-1 (tau_J - n(q, q')): the link row of (1) driven by the measured torque."""
        return np.asarray(pin.aba(self.desc.model, self._data, q, dq, tau_j)).copy()

    def accel_ddq(self, acc: np.ndarray, q: np.ndarray, dq: np.ndarray, ddq_model: np.ndarray
                  ) -> tuple[np.ndarray, float, bool]:
        """(11) for the accelerometer joints, the other joints' q'' (model) moved to the right side."""
        m = self.accel_joints
        T, W = self._accelerometer.jacobians(q, dq)
        rhs = acc - W if self.n == m else acc - W - T[:, m:] @ ddq_model[m:]
        x, smin, singular = damped_least_squares(T[:, :m].tolist(), rhs.tolist(), self.sigma_min_threshold)
        if not (math.isfinite(smin) and math.isfinite(sum(x))):
            return ddq_model, 0.0, True
        if self.n == m:
            return np.array(x), smin, singular
        out = ddq_model.copy()
        out[:m] = x
        return out, smin, singular

    def update(self, theta: np.ndarray, u_prev: np.ndarray, tau_j: np.ndarray, acc: np.ndarray | None = None,
               ddq: np.ndarray | None = None, acc_usable: bool = True) -> ObserverOutput:
        """One cycle: theta_k, tau_J_k and the accelerometer (or q'') of cycle k, torque of cycle k-1.
        ``acc_usable`` False (a flagged reading): q'' from encoder and torque alone this cycle."""
        n = self.n
        a_prev = self._a_prev
        z = self.state
        if a_prev is None:
            v = None
            q, dq = z[n:2 * n], z[3 * n:4 * n]
        else:
            v = np.concatenate((z, u_prev, a_prev, a_prev))
            q_dq = self._prior_q_dq @ v
            q, dq = q_dq[:n], q_dq[n:]
        smin, singular, mode = float("inf"), False, "accel"
        if ddq is None:
            a = self.model_ddq(q, dq, tau_j) if (n > self.accel_joints or acc is None or not acc_usable) else None
            if acc is not None and acc_usable:
                a, smin, singular = self.accel_ddq(acc, q, dq, a if a is not None else np.zeros(n))
                if singular:
                    self.singular_cycles += 1
                    a = self.model_ddq(q, dq, tau_j)
            if acc is None or not acc_usable or singular:
                mode = "model"
                self.model_cycles += 1
        else:
            a = np.asarray(ddq, dtype=float).copy()
        y = np.concatenate((theta, tau_j))
        if v is None:
            self.state = z + self.gains[mode] @ (y - self.H @ z)
        else:
            self.state = self._posterior[mode] @ np.concatenate((v, a - a_prev, y))
        if not math.isfinite(float(self.state.sum())):
            singular, smin = True, 0.0  # a NaN reading: flagged, the gateway faults on it
        self._a_prev = a
        return ObserverOutput(self.xi, a, smin, singular)

    @property
    def disturbance_nm(self) -> np.ndarray:
        return self.state[4 * self.n:5 * self.n]

    @property
    def ddq_bias_rad_s2(self) -> np.ndarray:
        return self.state[5 * self.n:]


# The wire's resolution per layout (configs/elastic_hil.dbc; tests/test_fused.py checks them against it):
# (theta rad, tau_J N m, acceleration m/s^2) per least significant bit.
WIRE_LSB = {"classical": (1e-6, 0.25, 0.0048), "fd": (1e-6, 0.1, 0.0012)}


def estimator_for_layout(desc: RobotDescription, period_s: float, layout: str | None,
                         sigma_min_threshold: float = 0.05) -> FusedEstimator:
    """The fused estimator with the noise figures of ``layout``'s wire (None: the sensors' own)."""
    lsb = WIRE_LSB.get(layout or "", (0.0, 0.0, 0.0))
    return FusedEstimator(desc, period_s, noise_figures(desc, *lsb), sigma_min_threshold)
