"""A fused estimator (issue 12): encoder, joint-torque sensor and accelerometer together.

Beyond the seeds. De Luca et al.'s observer (12) uses theta and q'' only; our rig also measures the
transmitted torque tau_J = K (theta - q) + D (theta' - q') (plant (1), transmission row), with a
constant sensor offset o (tau_J,meas = tau_J + o + noise). Per joint, state
z = (theta, q, theta', q', d, b, o): d a motor-side disturbance torque (unmodelled friction), b the
bias of the q'' input (the accelerometer's offset seen through T_A^+, or the model's), o the torque
sensor's offset:

    theta'' = B^-1 (u + d - K (theta - q) - D (theta' - q') - S^T q'')     motor row of (2), d added
    q''     = a - b                                                        input: q'' from (11)
    d' = w_d,  b' = w_b,  o' = w_o                                         random walks
    y1 = theta                                                             encoder
    y2 = K (theta - q) + D (theta' - q') + o                               torque sensor
    y3 = tau_J,meas - (M(q) (a - b) + c(q, q') + g(q) + S theta'') - M0 b = o - M0 b     link row of (1)/(2)

y3 is the link row of De Luca (1) (M(q) q'' + S theta'' + c(q, q') + g(q) = tau_J), the rigid link
model from Pinocchio (RNEA at the prior q, q'), used as a measurement: with q'' = a - b from the
accelerometer it gives the true elastic torque independently of the torque sensor, so y3 measures
the sensor's offset. In the filter y3 is formed with the prior's b and read as o - M0 b (M0 =
M(q_initial): the design stays linear and time invariant; the b error enters through M(q) as
-M(q) (b - b_hat), modelled as -M0 (b - b_hat): exact where b is known, (M(q) - M0)(b_hat - b)
off otherwise). It exists only where q'' comes from the accelerometer (or is given): with q'' from
the model driven by the measured torque it is zero by construction.

What is observable (tests/unit/test_fused.py checks the ranks; PBH test on (A, H), A continuous):
- without y3 (the previous design), per joint rank 6 of 7: o is not observable, only d + o and
  K delta + o are (at rest u + d = K delta and y2 = K delta + o: (delta + e, d + K e, o - K e)
  gives the same outputs for every e). Any method on theta and tau_J alone reads o / K as torsion.
- with y3, rank 7 per joint and 7n for the coupled model (the M0 coupling through b included):
  b from the drift (q from theta - delta must stay where q'' integrates to), then o = y3 + M0 b,
  then d from the motor row. That needs the link model right (mass, centre of mass, S); a wrong
  link mass is read as offset. And in "model" mode (accelerometer flagged, T_A singular, joints 4-6
  of six) there is no y3: o is held at its last estimate (its error map eigenvalue is exactly 1:
  nothing corrects it, nothing moves it), the rest of the state is designed as before.
- a wrong nominal K is not observable here either: y2 fixes K delta + D delta' + o, and only an
  absolute q (or an online stiffness estimate from delta'' = theta'' - q'' against tau_J'') would
  separate K from delta. With K_nom = (1 + e) K an estimate that reads the torsion through
  tau_J / K_nom (naive, and this one: its y2 row is K_nom delta + D delta' + o) is off by
  -delta e / (1 + e), an RMS torsion error of |e| / (1 + e) RMS(delta) (0.091 RMS(delta) at +10 %,
  0.111 at -10 %) whatever the noise: the report's "K floor". Observer (12) reads the torsion from
  the motor row, (u - B theta'' + friction error) / K_nom: the same K error plus its friction bias,
  which can partly cancel it (it does on joint 2 of the 30 deg move at -10 %). 0.7x the better of
  the two is then out of reach wherever the floor exceeds 0.7x of it (it does on every joint of
  the K +-10 % scenarios). observer.kind fused_k estimates K online (gateway/estimation/stiffness.py).

Two kinds (observer.kind): ``fused``, the previous design (offset_state and rest_calibration
False: o held at zero, the outputs y1, y2 only), and ``fused_link``, with both: better wherever the
link model is right (the report's fused scenarios, matched: RMS torsion error 2-8x smaller than
fused's), worse where it is not, since y3 and the rest calibration read a link-model error as offset
(control_long_fullstate, the standard gateway config's link mass +5 %: 1.3-2.1x larger). So fused
stays as it was and fused_link is chosen by the user who trusts the link model.

Rest calibration at start-up (``rest_calibration``): the gateway starts with the
arm at rest (as initial_state_from_rest assumes), where q'' = 0 and tau_J = g(q) exactly, so the
first sample gives o = tau_J,meas - g(q) on every joint (no accelerometer needed, joints 4-6 too)
and b = a - 0: both start at their values up to one sample's noise, rather than at zero, and the
filter averages from there.

Design choice, q'' as an *input* (as in (12)), not as a measured output: with q'' measured the link
row would need M(q) and n(q, q') in the state model (nonlinear, coupled); as an input the model stays
linear, decentralized (up to the S^T q'' input term, as (7), and the M0 b term of y3) and time
invariant, so the gains are computed once and the error dynamics are exactly designed. The
accelerometer's noise enters as process noise through the q'' input, and in y3 through M0 (R
carries the y2-y3 cross covariance of the shared torque noise; the correlation of y3 with the
process noise is neglected: a design approximation, not an error of the implemented map).

q'' source per joint and cycle: (11), q'' = T_A^+(q) (y2' - W_A(q, q')), for the joints the
accelerometer serves (the first three; on six joints the solve for joints 1-3 takes joints 4-6's
q'' from the model). Where there is no accelerometer (joints 4-6), T_A is singular (sigma_min below
the threshold) or the reading is flagged (saturated, robot fault), q'' comes from the link row of
model (1) driven by the *measured* joint torque less the estimated offset:
q'' = M(q)^-1 (tau_J - o - n(q, q')) (Pinocchio ABA; S neglected).

Gains: a discrete steady-state Kalman gain (scipy.linalg.solve_discrete_are) from the sensors'
noise figures in the robot description (encoder counts or the wire's resolution, whichever is
coarser; torque-sensor noise and wire resolution; accelerometer noise density, mapped to q'' through
T_A at the initial pose; for the model-based q'', the torque noise through M^-1 plus a model floor).
Why Kalman rather than pole placement: with two or three measured outputs per joint the gain is not
unique for given poles, and the weights between a 1e-6 rad encoder wire and a 0.5 N m torque sensor
are exactly what the noise figures decide. Two gain sets (accelerometer q'' with y3 / model q''
without), chosen per cycle; where a mode has no y3 for a joint, its o is left out of that design
(gain row zero). The same check as for (12): the error map's eigenvalues are computed and must lie
inside the unit circle, the held offsets' exactly on it (ValueError otherwise).

Engines: ``update`` is the reference; the native engine runs the same cycle (the prior and posterior
products over the preallocated input, (11) with the damped least squares, ABA, the link row's RNEA,
the finiteness check, the counters) in gateway/native/fused.hpp with the design handed over
(native_design, bind_native; again after every re-design). Agreement to 1e-9 relative over 10 s closed
loops: tests/parity/test_native_fused_parity.py. Its routes differ there, for the same quantities (rounding
apart): the model's q'' (joints beyond the accelerometer's) by M(q), n(q, q') and a Cholesky solve
(this reference: pin.aba), the link row's RNEA(q, q', a - b) then M (a - b) + n from them where it
follows in the same cycle (fused_link / fused_k on six joints); where the model's joints are all 1-dof
revolute or prismatic, M(q) (composite rigid bodies in the world frame), n(q, q') and (10)'s T_A, W_A
(this reference: forward kinematics, the frame's classical acceleration, the joint Jacobians) come
from one pass over the world placements and Jacobian columns of computeJointJacobians (fused.hpp
tree_pass, frame_from_tree), instead of Pinocchio's CRBA, NLE and a second forward kinematics;
elsewhere Pinocchio's CRBA and NLE, or ABA (world convention), and its kinematics (cheaper than the
reference's calls on 6 dof: bench_fused.py).

Discrete form at period T (exact: ZOH for u, first-order hold for q'', as observer.discretize):
    prediction  z-_k = Phi z_{k-1} + Gu u_{k-1} + G0 a_{k-1} + G1 a_k
    correction  z_k  = z-_k + L (y_k - H z-_k)
so the noise-free error obeys e_k = (I - L H) Phi e_{k-1}: its eigenvalues are the designed ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy.linalg import solve_discrete_are

from robot_model.accelerometer import AccelerometerKinematics
from robot_model.description import RobotDescription
from robot_model.dynamics import mass_matrix
from gateway.estimation.least_squares import damped_least_squares
from gateway.estimation.observer import ObserverOutput, discretize

STATES = 7  # theta, q, theta', q', d, b, o (block order: each a block of n)
ACCEL_JOINTS = 3  # the one 3-axis accelerometer serves at most three joints
MODEL_DDQ_FLOOR_RAD_S2 = 0.3  # q'' error of the model-based q'' beyond the torque noise (mass, S, friction-free link)
LINK_ROW_FLOOR_NM = 0.5  # y3's error beyond the sensors' noise: W_A and T_A at the estimated q, (M(q) - M0) b
OFFSET_STEP_NM = 2e-3  # random-walk step of the torque sensor's offset per cycle (tuning: about 1 s to settle)


def input_views(w: np.ndarray, n: int) -> tuple[np.ndarray, ...]:
    """The fused update's input buffer w = (z, u_(k-1), a_(k-1), a_k, theta, tau_J, y3_nl) and views
    of its parts, made once: (w, z, u_(k-1), a_(k-1), the prior's input (z, u_(k-1), a_(k-1)), a_k,
    theta, tau_J, y3_nl). Writing into a view made once costs about half of a slice's assignment
    (the slice object and its parsing, per part and cycle)."""
    ns = STATES * n
    return (w, w[:ns], w[ns:ns + n], w[ns + n:ns + 2 * n], w[:ns + 2 * n], w[ns + 2 * n:ns + 3 * n],
            w[ns + 3 * n:ns + 4 * n], w[ns + 4 * n:ns + 5 * n], w[ns + 5 * n:])


def fused_matrices(B: np.ndarray, K: np.ndarray, D: np.ndarray, S: np.ndarray | None = None,
                   M0: np.ndarray | None = None, link_rows: tuple[int, ...] = ()
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A, Gu, Ga, H) of the model above: z' = A z + Gu u + Ga a, y = H z, z in block order.
    H's rows: y1 = theta (n), y2 = tau_J + o (n), y3 = o - M0 b for the joints in ``link_rows``."""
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
    ddq_accel_rad_s2: np.ndarray  # q'' from (11)
    ddq_model_rad_s2: np.ndarray  # q'' from the link row and the measured tau_J
    d_step_nm: np.ndarray  # random-walk step of the disturbance per cycle
    b_step_rad_s2: np.ndarray  # random-walk step of the q'' input's bias per cycle
    o_step_nm: np.ndarray | None = None  # random-walk step of the torque sensor's offset per cycle
    link_row_floor_nm: float = LINK_ROW_FLOOR_NM


def noise_figures(desc: RobotDescription, theta_lsb_rad: float = 0.0, tau_lsb_nm: float = 0.0,
                  acc_lsb_mps2: float = 0.0, d_step_nm: float | np.ndarray | None = None,
                  b_step_rad_s2: float = 2e-4, o_step_nm: float = OFFSET_STEP_NM) -> NoiseFigures:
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


def design_gains(Phi: np.ndarray, H: np.ndarray, Q: np.ndarray, R: np.ndarray, n: int,
                 link_rows: tuple[int, ...]) -> GainSet:
    """Kalman design on the states that are observable in this mode: the offsets of the joints
    without a link row (y3) are left out (held; gain row zero, error eigenvalue 1)."""
    nx = Phi.shape[0]
    held = [6 * n + j for j in range(n) if j not in link_rows]
    keep = np.array([i for i in range(nx) if i not in held])
    Lk, P = kalman_gain(Phi[np.ix_(keep, keep)], H[:, keep], Q[np.ix_(keep, keep)], R)
    L = np.zeros((nx, H.shape[0]))
    L[keep] = Lk
    eig = np.linalg.eigvals(error_map(Phi, H, L))
    return GainSet(L, H, R, link_rows, keep, P, eig)


class FusedEstimator:
    """Encoder + torque sensor + accelerometer, with disturbance, q''-bias and torque-offset states
    (module docstring).

    ``update`` mirrors AccelerationObserver.update, with the measured joint torque added; ``xi`` is
    (theta, q, theta', q'), ``state`` the full z with the offset o last."""

    def __init__(self, desc: RobotDescription, period_s: float, noise: NoiseFigures | None = None,
                 sigma_min_threshold: float = 0.05, offset_state: bool = False, rest_calibration: bool = False) -> None:
        self.n = n = desc.n
        self.desc = desc
        self.B, self.K, self.D = desc.B, desc.K, desc.D
        S = desc.S if desc.S is not None and np.any(desc.S) else None
        self.S = S
        self._S_over_B = None if S is None else S / self.B  # S B^-1 (columns scaled)
        self.noise = noise or noise_figures(desc)
        self.accel_joints = m = min(n, ACCEL_JOINTS)
        self.offset_state = offset_state
        self.rest_calibration = rest_calibration
        self.M0 = mass_matrix(desc.model, desc.model.createData(), desc.q_initial_rad)
        # the link row y3 is measured in "accel" mode for the accelerometer's joints (offset_state)
        self.link_rows = {"accel": tuple(range(m)) if offset_state else (), "model": ()}
        self.period_s = period_s
        self._design_for(np.asarray(desc.K, dtype=float))
        # the update's input buffer (its size does not depend on K: a re-design keeps it; fused_k's
        # update hands it a ring of them)
        self._input = input_views(np.zeros(STATES * n + 5 * n + len(self.link_rows["accel"])), n)
        self._accelerometer = AccelerometerKinematics(desc.model, desc.accel_frame_id)
        self._data = desc.model.createData()
        self.sigma_min_threshold = sigma_min_threshold
        self.state = np.zeros(STATES * n)
        # the prior (q, q', d, b, o) of the cycle, one buffer and its views made once (read within the cycle only)
        prior = np.zeros(5 * n)
        self._prior_out = (prior, prior[:n], prior[n:2 * n], prior[2 * n:], prior[3 * n:4 * n], prior[4 * n:])
        self._a_prev: np.ndarray | None = None
        self._singular_cycles = 0
        self._model_cycles = 0  # cycles the accelerometer joints ran on encoder and torque alone
        self._native = None  # the native cycle (gateway._native.GatewayCycle) that runs this estimator, if any

    # the counters: of the engine that runs (the native cycle, where bound: bind_native)
    singular_cycles = property(lambda self: self._native.singular_cycles if self._native is not None
                               else self._singular_cycles, doc="cycles with T_A near singular ((11) damped)")
    model_cycles = property(lambda self: self._native.model_cycles if self._native is not None
                            else self._model_cycles, doc="cycles on encoder and torque alone (model q'')")

    def native_design(self) -> tuple:
        """The design's matrices as GatewayCycle.set_fused takes them (the per-cycle products and the
        first cycle's L, H; FusedEstimator.update is the reference the native cycle mirrors)."""
        n, c = self.n, np.ascontiguousarray
        ga, gm = self.design["accel"], self.design["model"]
        SB = np.zeros((n, n)) if self._S_over_B is None else self._S_over_B
        ST = np.zeros((n, n)) if self.S is None else self.S.T
        ns = STATES * n  # the native cycle checks the state's finiteness itself: fast_w without the sum row
        return (c(self._prior_w), c(self._fast_w["accel"][:ns]), c(self._fast_w["model"][:ns]), c(ga.L), c(ga.H),
                c(gm.L), c(gm.H), c(self.M0), c(SB), c(ST), self.S is not None, len(self.link_rows["accel"]),
                self.accel_joints, self.rest_calibration)

    def bind_native(self, native) -> None:
        """Hand the design to the native cycle that will run this estimator; the counters and the
        state's readers (disturbance_nm, ...) read it from then on."""
        native.set_fused(*self.native_design())
        self._native = native

    def _design_for(self, K: np.ndarray) -> None:
        """The model, its discretization and both gain sets for the stiffness K (at construction, and
        again for kind fused_k when its online estimate K_hat has moved): everything that depends on K."""
        n, m, S, noise = self.n, self.accel_joints, self.S, self.noise
        self.K = K
        A, Gu, Ga, H = fused_matrices(self.B, K, self.D, S)
        self.A = A
        disc = discretize(A, Gu, Ga, self.period_s)
        self.Phi = disc.Phi
        self._transition = np.hstack([disc.Phi, disc.Gu, disc.G0, disc.G1])  # z, u_prev, a_prev, a_prev
        self._G1 = disc.G1.copy()
        Ga_d = disc.G0 + disc.G1
        with_acc = noise.ddq_model_rad_s2.copy()
        with_acc[:m] = noise.ddq_accel_rad_s2[:m]
        o_step = noise.o_step_nm if noise.o_step_nm is not None else np.full(n, OFFSET_STEP_NM)
        self.design: dict[str, GainSet] = {}
        for mode, sigma in (("accel", with_acc), ("model", noise.ddq_model_rad_s2)):
            rows = self.link_rows[mode]
            Hm = fused_matrices(self.B, K, self.D, S, self.M0, rows)[3]
            Rm = measurement_noise(noise, self.M0, sigma, rows)
            Qm = process_noise(Ga_d, sigma, noise.d_step_nm, noise.b_step_rad_s2, o_step)
            gs = design_gains(self.Phi, Hm, Qm, Rm, n, rows)
            inside = np.abs(gs.eigenvalues)
            held = n - len(rows)
            if np.sum(inside >= 1.0 - 1e-12) > held or np.any(inside > 1.0 + 1e-12):
                raise ValueError(f"fused estimator ({mode} gains): error map not stable, max |eig| "
                                 f"{np.max(inside):.6f} beyond the {held} held offsets")
            self.design[mode] = gs
        self.H = self.design["accel"].H
        self.R = self.design["accel"].R
        self.gains = {mode: gs.L for mode, gs in self.design.items()}
        self.P = {mode: gs.P for mode, gs in self.design.items()}
        self.eigenvalues = {mode: gs.eigenvalues for mode, gs in self.design.items()}
        # one cycle as two products: the prior's q, q' rows (for T_A, W_A and the model), then the
        # posterior z_k = (I - L H) (T v + G1 (a_k - a_{k-1})) + L y_k in one stacked product
        ns = STATES * n
        rows = np.r_[n:2 * n, 3 * n:4 * n]
        self._prior = self._transition[np.r_[rows, 4 * n:7 * n]].copy()  # q, q', d, b, o of the prior
        self._posterior = {mode: np.hstack([(np.eye(ns) - gs.L @ gs.H) @ self._transition,
                                            (np.eye(ns) - gs.L @ gs.H) @ self._G1, gs.L])
                           for mode, gs in self.design.items()}
        self._fast = {mode: self._folded(mode) for mode in self.design}
        # the same products over the update's preallocated input w = (z, u_{k-1}, a_{k-1}, a_k, theta,
        # tau_J, y3_nl) (input_views; no concatenation per cycle): a_{k-1}'s two columns and -da's summed,
        # da's moved to a_k; the model mode's y3 columns zero (its slot is zeroed too)
        r = len(self.link_rows["accel"])
        ns = STATES * n
        self._ones = np.ones(ns)  # the first cycle's finiteness check (later cycles: the sum row of _fast_w)
        self._prior_w = np.hstack([self._prior[:, :ns + n], self._prior[:, ns + n:ns + 2 * n]
                                   + self._prior[:, ns + 2 * n:ns + 3 * n]])
        self._fast_w = {}
        for mode, F in self._fast.items():
            cz, cu = F[:, :ns], F[:, ns:ns + n]
            c0, c1, cda = F[:, ns + n:ns + 2 * n], F[:, ns + 2 * n:ns + 3 * n], F[:, ns + 3 * n:ns + 4 * n]
            rest = F[:, ns + 4 * n:]
            pad = np.zeros((ns, r - (rest.shape[1] - 2 * n)))
            F = np.hstack([cz, cu, c0 + c1 - cda, cda, rest, pad])
            # and one row more, the column sums: its product is the sum of the new state's entries (to
            # rounding), the state's finiteness check without a second product per cycle. A NaN or inf
            # input reaches every row (0 * NaN and 0 * inf included): flagged in that cycle. A state that
            # overflows from finite inputs (entries beyond 1e308, opposite infinities may cancel in the
            # sum) is flagged one cycle later, when it is an input
            self._fast_w[mode] = np.ascontiguousarray(np.vstack([F, F.sum(axis=0)]))

    @property
    def xi(self) -> np.ndarray:
        return self.state[:4 * self.n]

    def reset(self, xi0: np.ndarray, d0: np.ndarray | None = None, o0: np.ndarray | None = None) -> None:
        n = self.n
        self.state = np.concatenate([np.asarray(xi0, dtype=float)[:4 * n], np.zeros(n) if d0 is None else d0,
                                     np.zeros(n), np.zeros(n) if o0 is None else o0])
        self._a_prev = None

    def model_ddq(self, q: np.ndarray, dq: np.ndarray, tau_j: np.ndarray) -> np.ndarray:
        """q'' = M(q)^-1 (tau_J - n(q, q')): the link row of (1) driven by the measured torque."""
        return np.asarray(pin.aba(self.desc.model, self._data, q, dq, tau_j)).copy()

    def link_row_residual(self, q: np.ndarray, dq: np.ndarray, a: np.ndarray, tau_j: np.ndarray,
                          u_prev: np.ndarray, d: np.ndarray, o: np.ndarray, b: np.ndarray) -> np.ndarray:
        """y3 = tau_J,meas - (M(q) (a - b) + c(q, q') + g(q) + S theta'') - M0 b, the link row of
        (1)/(2) (RNEA) at the prior's q, q', b; theta'' from the motor row of (2) with the prior's d
        and o (only where S is not zero). Its model is o - M0 b: the prior's b inside the RNEA and
        M0 b outside make the error of the constant M0 (M(q) - M0)(b_hat - b), zero where b is known."""
        ddq = a - b
        r = tau_j - pin.rnea(self.desc.model, self._data, q, dq, ddq) - self.M0 @ b
        if self.S is not None:
            r -= self._S_over_B @ (u_prev + d - tau_j + o - self.S.T @ ddq)
        return r

    def accel_ddq(self, acc: np.ndarray, q: np.ndarray, dq: np.ndarray, ddq_model: np.ndarray | None
                  ) -> tuple[np.ndarray, float, bool]:
        """(11) for the accelerometer joints, the other joints' q'' (model) moved to the right side
        (``ddq_model`` None where the accelerometer serves every joint: zeros where (11) fails)."""
        m = self.accel_joints
        T, W = self._accelerometer.jacobians(q, dq)
        rhs = acc - W if self.n == m else acc - W - T[:, m:] @ ddq_model[m:]
        x, smin, singular = damped_least_squares((T if self.n == m else T[:, :m]).tolist(), rhs.tolist(),
                                                 self.sigma_min_threshold)
        if not (math.isfinite(smin) and math.isfinite(sum(x))):
            return (np.zeros(self.n) if ddq_model is None else ddq_model), 0.0, True
        if self.n == m:
            return np.array(x), smin, singular
        out = ddq_model.copy()
        out[:m] = x
        return out, smin, singular

    def update(self, theta: np.ndarray, u_prev: np.ndarray, tau_j: np.ndarray, acc: np.ndarray | None = None,
               ddq: np.ndarray | None = None, acc_usable: bool = True) -> ObserverOutput:
        """One cycle: theta_k, tau_J_k and the accelerometer (or q'') of cycle k, torque of cycle k-1.
        ``acc_usable`` False (a flagged reading): q'' from encoder and torque alone this cycle.
        A given ``ddq`` counts as a measured q'' (as the accelerometer's): the link row y3 is used."""
        n = self.n
        a_prev = self._a_prev
        z = self.state
        if a_prev is None:
            q, dq = z[n:2 * n], z[3 * n:4 * n]
            if self.rest_calibration:
                # at rest (the start-up's premise): q'' = 0 and tau_J = g(q), so the first sample gives
                # the offset on every joint (the q'' input's bias b = a - 0 follows below)
                z = z.copy()
                z[6 * n:] = tau_j - np.asarray(pin.computeGeneralizedGravity(self.desc.model, self._data, q))
            dbo = z[4 * n:].copy()
            b, o = dbo[n:2 * n], dbo[2 * n:]
        else:
            w, w_z, w_u, w_a_prev, w_prior, w_a, w_theta, w_tau, w_y3 = self._input
            w_z[...] = z
            w_u[...] = u_prev
            w_a_prev[...] = a_prev
            prior, q, dq, dbo, b, o = self._prior_out
            np.matmul(self._prior_w, w_prior, out=prior)
        smin, singular, mode = float("inf"), False, "accel"
        if ddq is None:
            # the model's q'' input: the measured torque less the offset estimate
            a = self.model_ddq(q, dq, tau_j - o) if (n > self.accel_joints or acc is None or not acc_usable) else None
            if acc is not None and acc_usable:
                a, smin, singular = self.accel_ddq(acc, q, dq, a)
                if singular:
                    self._singular_cycles += 1
                    a = self.model_ddq(q, dq, tau_j - o)
            if acc is None or not acc_usable or singular:
                mode = "model"
                self._model_cycles += 1
        else:
            a = np.asarray(ddq, dtype=float).copy()
        if a_prev is None and self.rest_calibration:
            z[5 * n:6 * n] = dbo[n:2 * n] = a
        gs = self.design[mode]
        rows = len(gs.link_rows)  # the link rows are the first joints
        if a_prev is None:
            y = np.concatenate((theta, tau_j, self.link_row_residual(q, dq, a, tau_j, u_prev, dbo[:n], o,
                                                                     dbo[n:2 * n])[:rows]))
            self.state = z + gs.L @ (y - gs.H @ z)
            total = self._ones @ self.state
        else:
            ns = STATES * n
            w_a[...] = a
            w_theta[...] = theta
            w_tau[...] = tau_j
            if rows:  # y3's linear terms are in the folded product (_folded): only the RNEA part here
                tau = pin.rnea(self.desc.model, self._data, q, dq, a - b)
                if rows == n:  # into its slot, without a temporary
                    np.subtract(tau_j, tau, out=w_y3)
                else:
                    np.subtract(tau_j[:rows], tau[:rows], out=w_y3)
            else:
                w_y3[...] = 0.0
            z_sum = self._fast_w[mode] @ w
            self.state, total = z_sum[:ns], z_sum[ns]
        if not math.isfinite(total):
            singular, smin = True, 0.0  # a NaN reading: flagged, the gateway faults on it
        self._a_prev = a
        return ObserverOutput(self.xi, a, smin, singular)

    def _folded(self, mode: str) -> np.ndarray:
        """The posterior with y3's terms that are linear in (v, a_k - a_{k-1}, tau_J) folded in, so a
        cycle computes only y3_nl = tau_J,meas - RNEA(q, q', a - b) and one product:
        y3 = y3_nl + C_v v + C_da da + C_tau tau_J (link_row_residual, with b, d, o from the prior
        and a = da + a_{k-1}); z_k = Post (v, da, y1, y2, y3) = Post' (v, da, y1, y2, y3_nl)."""
        n, gs = self.n, self.design[mode]
        post = self._posterior[mode].copy()
        rows = list(gs.link_rows)
        if not rows:
            return post
        nv = STATES * n + 3 * n
        P = self._transition  # prior of z from v (the d, b, o rows have no a_k term)
        Pb, Pd, Po = P[5 * n:6 * n], P[4 * n:5 * n], P[6 * n:7 * n]
        Eu = np.zeros((n, nv))
        Eu[:, STATES * n:STATES * n + n] = np.eye(n)
        Ea = np.zeros((n, nv))
        Ea[:, STATES * n + n:STATES * n + 2 * n] = np.eye(n)  # a_{k-1}
        SB = np.zeros((n, n)) if self._S_over_B is None else self._S_over_B
        ST = np.zeros((n, n)) if self.S is None else self.S.T
        C_v = -self.M0 @ Pb - SB @ (Eu + Pd + Po) + SB @ ST @ (Ea - Pb)
        C_da = SB @ ST
        C_tau = SB
        L3 = post[:, nv + n + 2 * n:]  # the y3 columns
        post[:, :nv] += L3 @ C_v[rows]
        post[:, nv:nv + n] += L3 @ C_da[rows]
        post[:, nv + 2 * n:nv + 3 * n] += L3 @ C_tau[rows]
        return post

    def linear_step(self, mode: str, v: np.ndarray, da: np.ndarray, y: np.ndarray) -> np.ndarray:
        """The designed linear part of a cycle: z_k = (I - L H) (T v + G1 (a_k - a_{k-1})) + L y_k,
        v = (z_{k-1}, u_{k-1}, a_{k-1}, a_{k-1}), y = (theta, tau_J, y3 of the mode's link rows)."""
        return self._posterior[mode] @ np.concatenate((v, da, y))

    def _live_state(self) -> np.ndarray:
        return self._native.fused_state() if self._native is not None else self.state

    @property
    def disturbance_nm(self) -> np.ndarray:
        return self._live_state()[4 * self.n:5 * self.n]

    @property
    def ddq_bias_rad_s2(self) -> np.ndarray:
        return self._live_state()[5 * self.n:6 * self.n]

    @property
    def torque_offset_nm(self) -> np.ndarray:
        return self._live_state()[6 * self.n:]


# The wire's resolution per layout (configs/elastic_hil.dbc; tests/unit/test_fused.py checks them against it):
# (theta rad, tau_J N m, acceleration m/s^2) per least significant bit.
WIRE_LSB = {"classical": (1e-6, 0.25, 0.0048), "fd": (1e-6, 0.1, 0.0012)}


def estimator_for_layout(desc: RobotDescription, period_s: float, layout: str | None,
                         sigma_min_threshold: float = 0.05, offset_state: bool = False,
                         rest_calibration: bool = False) -> FusedEstimator:
    """The fused estimator with the noise figures of ``layout``'s wire (None: the sensors' own)."""
    lsb = WIRE_LSB.get(layout or "", (0.0, 0.0, 0.0))
    return FusedEstimator(desc, period_s, noise_figures(desc, *lsb), sigma_min_threshold, offset_state,
                          rest_calibration)
