"""The fused estimators' model and its Kalman design (docs/estimators.md section 3).

Beyond the seeds. Per joint the state is z = (theta, q, theta', q', d, b, o), in blocks of n; the
model is the motor row of De Luca et al. (2) with a disturbance d, q'' as an input a with a bias b
(as in (12)), and the torque sensor's offset o:

    theta'' = B^-1 (u + d - K (theta - q) - D (theta' - q') - S^T q'')     motor row of [DL] (2), d added
    q''     = a - b                                                        the input: q'' from [DL] (11)
    d' = w_d,  b' = w_b,  o' = w_o                                         random walks
    y1 = theta                                                             encoder
    y2 = K (theta - q) + D (theta' - q') + o                               torque sensor, [DL] (1) transmission
    y3 = o - M0 b                                                          link row of [DL] (1)/(2)

discretized exactly at the period T (ZOH on u, first-order hold on a, as [DL] (12)'s
discretization in observer.discretize):

    prediction   z-_k = Phi z_(k-1) + Gu u_(k-1) + G0 a_(k-1) + G1 a_k
    correction   z_k  = z-_k + L (y_k - H z-_k),     so  e_k = (I - L H) Phi e_(k-1)

with L = P H^T (H P H^T + R)^-1, P from the discrete algebraic Riccati equation. Two gain sets: the
accelerometer's q'' with y3 ("accel"), the model's q'' without ("model"); where a mode has no y3
for a joint, its o is left out of that design (held: gain row zero, error eigenvalue exactly 1).

Everything here is a pure function of (model inputs, K) -> matrices: ``fused_design`` returns the
immutable ``FusedDesign`` a re-design (fused_k) computes off the cycle and the estimator swaps in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_are

from robot_model.accelerometer import AccelerometerKinematics
from robot_model.description import RobotDescription
from robot_model.dynamics import mass_matrix
from gateway.estimation.observer import discretize

STATES = 7  # theta, q, theta', q', d, b, o (block order: each a block of n)
ACCEL_JOINTS = 3  # the one 3-axis accelerometer serves at most three joints
MODEL_DDQ_FLOOR_RAD_S2 = 0.3  # q'' error of the model-based q'' beyond the torque noise (mass, S, friction-free link)
LINK_ROW_FLOOR_NM = 0.5  # y3's error beyond the sensors' noise: W_A and T_A at the estimated q, (M(q) - M0) b
OFFSET_STEP_NM = 2e-3  # random-walk step of the torque sensor's offset per cycle (tuning: about 1 s to settle)
B_STEP_RAD_S2 = 2e-4  # random-walk step of the q'' input's bias per cycle


def fused_matrices(B: np.ndarray, K: np.ndarray, D: np.ndarray, S: np.ndarray | None = None,
                   M0: np.ndarray | None = None, link_rows: tuple[int, ...] = ()
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, Gu, Ga, H) of the model above: z' = A z + Gu u + Ga a, y = H z, z in block order.
    A's theta'' row is the motor row of [DL] (2) with d; H's rows: y1 = theta (n),
    y2 = tau_J + o (n, the transmission row of [DL] (1)), y3 = o - M0 b for the joints in ``link_rows``."""
    n = len(B)
    I, Z = np.eye(n), np.zeros((n, n))
    Bi = np.diag(1.0 / B)
    Km, Dm = np.diag(K), np.diag(D)
    BiS = Z if S is None else Bi @ S.T
    A = np.block([[Z, Z, I, Z, Z, Z, Z], [Z, Z, Z, I, Z, Z, Z], [-Bi @ Km, Bi @ Km, -Bi @ Dm, Bi @ Dm, Bi, BiS, Z],
                  [Z, Z, Z, Z, Z, -I, Z], [Z, Z, Z, Z, Z, Z, Z], [Z, Z, Z, Z, Z, Z, Z], [Z, Z, Z, Z, Z, Z, Z]])
    Gu = np.vstack([Z, Z, Bi, Z, Z, Z, Z])
    Ga = np.vstack([Z, Z, -BiS, I, Z, Z, Z])
    H = np.block([[I, Z, Z, Z, Z, Z, Z], [Km, -Km, Dm, -Dm, Z, Z, I]])
    if link_rows:
        rows = list(link_rows)
        Mb = -(np.eye(n) if M0 is None else M0)[rows]
        H = np.vstack([H, np.hstack([np.zeros((len(rows), 5 * n)), Mb, I[rows]])])
    return A, Gu, Ga, H


def observability_rank(A: np.ndarray, H: np.ndarray, rtol: float = 1e-9) -> int:
    """rank of the observable subspace of (A, H): n minus the deficits of the PBH test
    rank [s I - A; H] over the eigenvalues s of A (robust where the Kalman matrix
    [H; H A; ...] is ill conditioned: K ~ 1e5 beside unit blocks)."""
    nx = A.shape[0]
    scale = np.diag(1.0 / np.maximum(np.max(np.abs(np.vstack([A, H])), axis=0), 1.0))  # columns to order 1
    deficit = 0
    for s in np.unique(np.round(np.linalg.eigvals(A), 9)):
        Mx = np.vstack([s * np.eye(nx) - A, H]) @ scale
        sv = np.linalg.svd(Mx, compute_uv=False)
        deficit += nx - int(np.sum(sv > rtol * sv[0]))
    return nx - deficit


@dataclass(frozen=True)
class NoiseFigures:
    """Per joint, per sample: measurement noise (theta, tau_J) and process noise (q'' input, d, b, o)."""

    theta_rad: np.ndarray
    tau_nm: np.ndarray
    ddq_accel_rad_s2: np.ndarray  # q'' from [DL] (11)
    ddq_model_rad_s2: np.ndarray  # q'' from the link row of [DL] (1) and the measured tau_J
    d_step_nm: np.ndarray  # random-walk step of the disturbance per cycle
    b_step_rad_s2: np.ndarray  # random-walk step of the q'' input's bias per cycle
    o_step_nm: np.ndarray | None = None  # random-walk step of the torque sensor's offset per cycle
    link_row_floor_nm: float = LINK_ROW_FLOOR_NM


def noise_figures(desc: RobotDescription, theta_lsb_rad: float = 0.0, tau_lsb_nm: float = 0.0,
                  acc_lsb_mps2: float = 0.0, *, d_step_nm: float | np.ndarray | None = None,
                  b_step_rad_s2: float = B_STEP_RAD_S2, o_step_nm: float = OFFSET_STEP_NM) -> NoiseFigures:
    """The filter's noise figures from the robot description and the wire's resolutions (lsb): the
    coarser of encoder counts and wire, torque noise and lsb, the accelerometer's noise mapped to q''
    through T_A of [DL] (10) at the initial pose, the torque noise through M^-1 plus a model floor."""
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
                        np.full(n, b_step_rad_s2), np.full(n, float(o_step_nm)))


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


def process_noise(Ga_d: np.ndarray, ddq_sigma: np.ndarray, d_step: np.ndarray, b_step: np.ndarray,
                  o_step: np.ndarray | None = None) -> np.ndarray:
    """Q: the q'' input's noise through its discrete input matrix, and d's, b's and o's random walks."""
    n = len(ddq_sigma)
    Q = Ga_d @ np.diag(ddq_sigma**2) @ Ga_d.T
    Q[4 * n:, 4 * n:] += np.diag(np.concatenate([d_step**2, b_step**2, np.zeros(n) if o_step is None else o_step**2]))
    return Q + 1e-30 * np.eye(Q.shape[0])  # numerically positive definite; changes nothing measurable


def measurement_noise(noise: NoiseFigures, M0: np.ndarray, ddq_sigma: np.ndarray, link_rows: tuple[int, ...]
                      ) -> np.ndarray:
    """R of (y1, y2, y3): y3's noise is the torque noise less M0 times the q'' noise (plus a floor);
    y2 and y3 share the torque sensor's noise (their cross covariance)."""
    n = len(noise.tau_nm)
    rows = list(link_rows)
    St = np.diag(noise.tau_nm**2)
    R33 = (St + M0 @ np.diag(ddq_sigma**2) @ M0.T)[np.ix_(rows, rows)] + noise.link_row_floor_nm**2 * np.eye(len(rows))
    R = np.zeros((2 * n + len(rows),) * 2)
    R[:n, :n] = np.diag(noise.theta_rad**2)
    R[n:2 * n, n:2 * n] = St
    R[n:2 * n, 2 * n:] = St[:, rows]
    R[2 * n:, n:2 * n] = St[rows]
    R[2 * n:, 2 * n:] = R33
    return R


@dataclass(frozen=True)
class GainSet:
    """One mode's design: the gain on every state (zero rows for the held offsets), the output map,
    the DARE solution of the designed (observable) part, and the error map's eigenvalues."""

    L: np.ndarray
    H: np.ndarray
    R: np.ndarray
    link_rows: tuple[int, ...]
    keep: np.ndarray  # the states in the design (all but the offsets without y3)
    P: np.ndarray  # a priori covariance of the kept states
    eigenvalues: np.ndarray


def design_gains(Phi: np.ndarray, H: np.ndarray, Q: np.ndarray, R: np.ndarray, link_rows: tuple[int, ...]
                 ) -> GainSet:
    """Kalman design on the states that are observable in this mode: the offsets of the joints
    without a link row (y3) are left out (held; gain row zero, error eigenvalue 1)."""
    nx = Phi.shape[0]
    n = nx // STATES
    held = [6 * n + j for j in range(n) if j not in link_rows]
    keep = np.array([i for i in range(nx) if i not in held])
    Lk, P = kalman_gain(Phi[np.ix_(keep, keep)], H[:, keep], Q[np.ix_(keep, keep)], R)
    L = np.zeros((nx, H.shape[0]))
    L[keep] = Lk
    eig = np.linalg.eigvals(error_map(Phi, H, L))
    return GainSet(L, H, R, link_rows, keep, P, eig)


@dataclass(frozen=True)
class DesignInputs:
    """What a design needs besides the stiffness K; none of it changes when K does."""

    B: np.ndarray
    D: np.ndarray
    S: np.ndarray | None  # None where S is zero
    M0: np.ndarray  # M(q_initial): y3's (constant) coupling through b
    noise: NoiseFigures
    period_s: float
    accel_joints: int  # the joints the accelerometer serves (the first ones)
    link_rows: tuple[int, ...]  # the joints with a link row y3 in "accel" mode (none in "model" mode)


@dataclass(frozen=True)
class FusedDesign:
    """Everything that depends on K: the model, its exact discretization and both gain sets.
    Immutable; a re-design makes a new one (``fused_design``)."""

    K: np.ndarray
    A: np.ndarray  # z' = A z + Gu u + Ga a (continuous)
    Phi: np.ndarray  # discrete: z-_k = Phi z + Gu u_(k-1) + G0 a_(k-1) + G1 a_k
    Gu: np.ndarray
    G0: np.ndarray
    G1: np.ndarray
    accel: GainSet  # q'' from [DL] (11), with y3 on the link rows
    model: GainSet  # q'' from the link row of [DL] (1) driven by the measured torque, no y3

    def gains(self, mode: str) -> GainSet:
        """The gain set of a cycle's mode: "accel" or "model"."""
        return self.accel if mode == "accel" else self.model

    @property
    def transition(self) -> np.ndarray:
        """[Phi Gu G0 G1]: the prediction over (z_(k-1), u_(k-1), a_(k-1), a_k)."""
        return np.hstack([self.Phi, self.Gu, self.G0, self.G1])


def fused_design(inputs: DesignInputs, K: np.ndarray) -> FusedDesign:
    """The model for stiffness K, its discretization and the two Kalman gain sets; the error map's
    eigenvalues must lie inside the unit circle, the held offsets' exactly on it (ValueError)."""
    n, m, noise = len(inputs.B), inputs.accel_joints, inputs.noise
    A, Gu, Ga, _ = fused_matrices(inputs.B, K, inputs.D, inputs.S)
    disc = discretize(A, Gu, Ga, inputs.period_s)
    Ga_d = disc.G0 + disc.G1
    with_acc = noise.ddq_model_rad_s2.copy()
    with_acc[:m] = noise.ddq_accel_rad_s2[:m]
    o_step = noise.o_step_nm if noise.o_step_nm is not None else np.full(n, OFFSET_STEP_NM)
    sets = {}
    for mode, sigma, rows in (("accel", with_acc, inputs.link_rows), ("model", noise.ddq_model_rad_s2, ())):
        H = fused_matrices(inputs.B, K, inputs.D, inputs.S, inputs.M0, rows)[3]
        R = measurement_noise(noise, inputs.M0, sigma, rows)
        Q = process_noise(Ga_d, sigma, noise.d_step_nm, noise.b_step_rad_s2, o_step)
        gs = design_gains(disc.Phi, H, Q, R, rows)
        inside = np.abs(gs.eigenvalues)
        held = n - len(rows)
        if np.sum(inside >= 1.0 - 1e-12) > held or np.any(inside > 1.0 + 1e-12):
            raise ValueError(f"fused estimator ({mode} gains): error map not stable, max |eig| "
                             f"{np.max(inside):.6f} beyond the {held} held offsets")
        sets[mode] = gs
    return FusedDesign(K, A, disc.Phi, disc.Gu, disc.G0, disc.G1, sets["accel"], sets["model"])


def predict(design: FusedDesign, z: np.ndarray, u_prev: np.ndarray, a_prev: np.ndarray, a: np.ndarray) -> np.ndarray:
    """The prediction z-_k = Phi z_(k-1) + Gu u_(k-1) + G0 a_(k-1) + G1 a_k (exact: ZOH on u, FOH on
    the q'' input a)."""
    return design.Phi @ z + design.Gu @ u_prev + design.G0 @ a_prev + design.G1 @ a


def correct(gains: GainSet, z_pred: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The correction z_k = z-_k + L (y_k - H z-_k), y = (y1, y2, y3 of the mode's link rows)."""
    return z_pred + gains.L @ (y - gains.H @ z_pred)
