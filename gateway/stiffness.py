"""Online joint-stiffness estimate for the fused estimator (issue 12, observer.kind ``fused_k``).

Beyond the seeds. Why: with the nominal K off by a factor 1 + e, every estimate that reads the
torsion through tau_J / K_nom (naive, fused, fused_link) is off by -delta e / (1 + e) (the report's
"K floor"); only a K identified from the dynamics removes it. What identifies K: the transmission row
of De Luca's plant (1),

    tau_J = K delta + D delta',    delta = theta - q                                      (1), row tau_J   (K1)

differentiated twice, with delta'' = theta'' - q'' from the encoder and the link acceleration of (11)
(the accelerometer): a relation between measured signals and K alone (D at its nominal value):

    tau_J'' = K delta'' + D delta'''                                                          (K2)

Band-pass regressors. Each signal goes through the same stable filter F(s) = 1 / (s + a)^5 and
(K2) is multiplied by s^p / s^2 (p = 1 here):

    y     = s^(p+2) F tau_J            (the torque, p + 2 derivatives: its constant offset o is gone)
    phi_K = s^p F (s^2 theta - q'')    (delta'', p derivatives: q'''s constant bias b is gone)
    phi_D = s^(p+1) F (s^2 theta - q'')
    y - D_nom phi_D = K phi_K                                                                 (K3)

exact for the filtered signals: all transfer functions are strictly proper (s^(p+3) F theta too), so
every regressor is a state of one filter per signal, read at the same instant (a biproper output
would add the ZOH's jump u_k - u_(k-1) to the sample: 1 % error in K in the synthetic test). With p = 0 (``low_pass``,
for the test that shows why p = 1) a constant q'' bias b leaves b / a^5 in phi_K for ever: it is
uncorrelated with y, so it only adds to sum phi_K^2 and biases K_hat towards zero. With p = 1 it
decays as b t^4 e^(-a t) / 24 and its share in the sums vanishes. tau_J's offset and g(q) in
the accelerometer's model need no care: p + 2 >= 2 derivatives remove constants and ramps.

Least squares (K4): per joint, with forgetting factor lambda (memory 1 / (1 - lambda) cycles),
    E_k = lambda E_{k-1} + phi_K^2,   r_k = lambda r_{k-1} + phi_K (y - D_nom phi_D),   K_ls = r_k / E_k.

Persistent excitation, and when K_nom is given up (all per joint):
- energy: E_k against the sum N_k = sigma_phi^2 (1 - lambda^k) / (1 - lambda) the sensors' noise
  alone would give (sigma_phi^2: the stationary variance of phi_K from the encoder's and the
  accelerometer's noise figures through the discrete filter, from its impulse response). Noise in
  phi_K biases K_ls by E_true / (E_true + N) (errors in variables): E_k >= kappa N_k, kappa = 1000
  (bias under 0.1 %; kappa = 100 let the first 50 ms of a move through, K_ls 5 % off there).
- fit: R^2 = r^2 / (E Y) >= 0.98 (Y the sum of the squared regressand). N counts white noise
  only; what the energy test cannot see is (11)'s q'' error at the *estimated* q, q' (W_A's
  velocity terms, g(q_hat)), systematic and move-shaped. Where it dominates phi_K the fit is poor:
  joints 2 and 3 on a joint-1 move reach E / N of thousands with R^2 0.8 and 0.4 (a = 20 rad/s).
- steady: both held for 50 ms and K_ls moved by at most 2 % of K_nom over them.
- dead band: K_nom stands until an excited K_ls differs from it by more than 5 % (K_ls's own
  systematic error, from (11)'s q'', is 0.3-1.5 % on the report's runs: a K_hat moved by less would
  only add that error to a right K_nom); from then on K_hat follows every excited K_ls, clamped to
  [0.5, 2] K_nom.
Before a joint was ever excited K_hat is K_nom exactly; after, the last excited estimate is held (K
is constant; rest carries no information on it). Cycles whose q'' did not come from the
accelerometer (flagged, T_A singular, joints 4-6), the first 10 / a after them and after the start
(the fused estimator's own start-up transient, which makes (11)'s q'' wrong) are not accumulated:
the model's q'' is computed from tau_J and would make (K3) circular.

The band: a = 60 rad/s puts the filters' pass band (s^3 F peaks near 0.6 a) on the joint modes
(9-11 Hz), where the torsion moves most against the rigid motion; a = 20 rad/s (the moves' own
band) let (11)'s q'' errors in: K_ls 9 % off on joint 2 of the three-joint move, noise free.

Identifiability: E / N and R^2 are the figures that decide (the report lists E / N per joint at the
end of each run). Joints that a move barely excites (2 and 3 on the 30 deg joint-1 move) do get
their K where the joint mode rings enough; where not, K_nom stays and the K floor with it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from drivers.robot_description import RobotDescription
from gateway.fused_observer import WIRE_LSB, FusedEstimator, NoiseFigures, noise_figures
from gateway.observer import ObserverOutput

FILTER_ORDER = 5  # all outputs needed (up to s^4 F theta) are states: strictly proper, no feed-through
FILTER_POLE_RAD_S = 60.0  # a: the band (peak of s^3 F near 2 a / 3 ... a) around the joint modes (9-11 Hz)
FORGETTING = 0.9995  # memory 2 s: K is a constant, forgetting only bounds the weight of old data
EXCITATION_RATIO = 1000.0  # kappa: E >= kappa N (errors-in-variables bias of K_hat below 0.1 %)
FIT_MIN = 0.98  # R^2 of (K3): below it phi_K is not the torsion's acceleration (q'' errors dominate)
STEADY_S = 0.05  # the gate must hold this long, with K_ls steady, before K_ls is taken
STEADY_TOLERANCE = 0.02  # K_ls may move by at most 2 % of K_nom over STEADY_S
DEADBAND = 0.05  # K_nom stands until K_ls differs from it by more than this (K_ls's systematic error: (11)'s q'')
K_BAND = (0.5, 2.0)  # K_hat within this band around K_nom
SETTLE_AFTER_MODEL_CYCLES_A = 10.0  # after a cycle on the model's q'', 10 / a s until the filters forget it


@dataclass(frozen=True)
class RegressorFilter:
    """The discrete (ZOH) form of F(s) = 1 / (s + a)^5 in companion form x' = A x + e_5 u: x_(j+1) is
    s^j F u (j = 0..4) and s^5 F u = u - c x. One state per signal column."""

    Ad: np.ndarray  # 5 x 5
    Bd: np.ndarray  # 5
    c: np.ndarray  # the characteristic polynomial's coefficients binom(5, k) a^(5 - k), k = 0..4
    a_rad_s: float

    def output_row(self, j: int) -> tuple[np.ndarray, float]:
        """(row, feed-through) of s^j F: the state row and the input's direct gain."""
        if j < FILTER_ORDER:
            return np.eye(FILTER_ORDER)[j], 0.0
        return -self.c, 1.0


def regressor_filter(a_rad_s: float, period_s: float) -> RegressorFilter:
    c = np.array([math.comb(FILTER_ORDER, k) * a_rad_s ** (FILTER_ORDER - k) for k in range(FILTER_ORDER)])
    A = np.zeros((FILTER_ORDER, FILTER_ORDER))
    A[:-1, 1:] = np.eye(FILTER_ORDER - 1)
    A[-1] = -c
    M = np.zeros((FILTER_ORDER + 1, FILTER_ORDER + 1))
    M[:FILTER_ORDER, :FILTER_ORDER] = A
    M[FILTER_ORDER - 1, FILTER_ORDER] = 1.0
    E = expm(M * period_s)
    return RegressorFilter(E[:FILTER_ORDER, :FILTER_ORDER], E[:FILTER_ORDER, FILTER_ORDER].copy(), c, a_rad_s)


def stationary_variance(f: RegressorFilter, j: int, sigma: float, period_s: float) -> float:
    """Variance of s^j F u for white u of variance sigma^2 per sample: sigma^2 times the sum of the
    squared impulse response (to 40 / a, where it is below 1e-12 of its peak; the discrete Lyapunov
    equation is ill conditioned here, the states' scales span a^4)."""
    row, ff = f.output_row(j)
    x, total = f.Bd.copy(), ff**2
    for _ in range(int(math.ceil(40.0 / f.a_rad_s / period_s))):
        total += float(row @ x) ** 2
        x = f.Ad @ x
    return sigma**2 * total


class StiffnessEstimator:
    """(K3)/(K4) per joint: ``update`` with theta, q'' (from (11)) and tau_J of a cycle; ``K_hat``."""

    def __init__(self, K_nom: np.ndarray, D_nom: np.ndarray, period_s: float, theta_sigma_rad: np.ndarray,
                 ddq_sigma_rad_s2: np.ndarray, joints: int | None = None, a_rad_s: float = FILTER_POLE_RAD_S,
                 forgetting: float = FORGETTING, excitation_ratio: float = EXCITATION_RATIO,
                 band: tuple[float, float] = K_BAND, band_pass: bool = True, fit_min: float = FIT_MIN,
                 deadband: float = DEADBAND, steady_s: float = STEADY_S,
                 steady_tolerance: float = STEADY_TOLERANCE) -> None:
        self.K_nom = np.asarray(K_nom, dtype=float).copy()
        self.D_nom = np.asarray(D_nom, dtype=float).copy()
        n = len(self.K_nom)
        self.n = n
        self.joints = n if joints is None else joints  # the first ``joints`` are identified (accelerometer's)
        self.p = 1 if band_pass else 0
        self.filter = f = regressor_filter(a_rad_s, period_s)
        self.forgetting = forgetting
        self.excitation_ratio = excitation_ratio
        self.fit_min = fit_min
        self.deadband = deadband
        self.rejected = np.zeros(n, dtype=bool)  # K_nom rejected by the data: K_hat follows K_ls from then on
        self.lo, self.hi = band[0] * self.K_nom, band[1] * self.K_nom
        # readout rows over the stacked filter state (5 x 3n: theta, q'', tau_J columns), per joint
        p = self.p
        self._rows = np.vstack([f.output_row(j)[0] for j in (p + 2, p, p + 3, p + 1)])  # theta: phi_K, phi_D
        self._ff = np.array([f.output_row(j)[1] for j in (p + 2, p, p + 3, p + 1)])
        self._y_row, self._y_ff = f.output_row(p + 2)
        th = np.broadcast_to(np.asarray(theta_sigma_rad, float), (n,))
        dd = np.broadcast_to(np.asarray(ddq_sigma_rad_s2, float), (n,))
        # phi_K's noise: theta's through s^(p+2) F and q'''s through s^p F (independent)
        self.noise_var = np.array([stationary_variance(f, p + 2, th[j], period_s)
                                   + stationary_variance(f, p, dd[j], period_s)
                                   for j in range(n)])
        self._x: np.ndarray | None = None
        self.E = np.zeros(n)
        self.r = np.zeros(n)
        self.Y = np.zeros(n)  # sum of the regressand's squares: the fit's R^2 = r^2 / (E Y)
        self.N = np.zeros(n)
        self.K_hat = self.K_nom.copy()
        self.excited = np.zeros(n, dtype=bool)
        self._cycle = 0
        self.ever_excited = np.zeros(n, dtype=bool)
        self._settle = int(math.ceil(SETTLE_AFTER_MODEL_CYCLES_A / a_rad_s / period_s))
        # cycles since the last one on the model's q''; the start counts as one: the fused estimator's own
        # start-up transient (q, q' converging) makes (11)'s q'' wrong there (K_ls 6 % off on a matched run)
        self._quiet = np.zeros(n, dtype=int)
        self._steady = int(math.ceil(steady_s / period_s))
        self.steady_tolerance = steady_tolerance
        self._k_ls_ring = np.zeros((self._steady, n))  # K_ls of the last STEADY_S (while the gate held)
        self._streak = np.zeros(n, dtype=int)  # consecutive cycles the gate held

    @property
    def excitation(self) -> np.ndarray:
        """E / N per joint: the regressor's energy over what the sensors' noise alone gives."""
        return np.divide(self.E, self.N, out=np.zeros(self.n), where=self.N > 0)

    @property
    def fit(self) -> np.ndarray:
        """R^2 = r^2 / (E Y) per joint: the share of the filtered torque that K phi_K explains."""
        den = self.E * self.Y
        return np.divide(self.r * self.r, den, out=np.zeros(self.n), where=den > 0)

    def update(self, theta: np.ndarray, ddq: np.ndarray, tau_j: np.ndarray, measured: np.ndarray | bool = True
               ) -> np.ndarray:
        """One cycle. ``measured``: per joint, whether q'' came from the accelerometer. Returns K_hat."""
        n = self.n
        u = np.concatenate((theta, ddq, tau_j))
        if self._x is None:  # the filters start at rest on the first sample (no start-up transient)
            x = np.zeros((FILTER_ORDER, 3 * n))
            x[0] = u / self.filter.c[0]
            self._x = x
        x = self._x
        # outputs at time kT (the state x_k and the input u_k), then the state's step
        th, dd, tq = x[:, :n], x[:, n:2 * n], x[:, 2 * n:]
        r, ff, p = self._rows, self._ff, self.p
        phi_k = r[0] @ th + ff[0] * theta - (r[1] @ dd + ff[1] * ddq)
        phi_d = r[2] @ th + ff[2] * theta - (r[3] @ dd + ff[3] * ddq)
        y = self._y_row @ tq + self._y_ff * tau_j
        self._x = self.filter.Ad @ x + np.outer(self.filter.Bd, u)
        meas = np.broadcast_to(np.asarray(measured, dtype=bool), (n,)).copy()
        meas[self.joints:] = False
        self._quiet = np.where(meas, self._quiet + 1, 0)
        use = self._quiet > self._settle
        lam = self.forgetting
        self.E = np.where(use, lam * self.E + phi_k * phi_k, self.E)
        yk = y - self.D_nom * phi_d
        self.r = np.where(use, lam * self.r + phi_k * yk, self.r)
        self.Y = np.where(use, lam * self.Y + yk * yk, self.Y)
        self.N = np.where(use, lam * self.N + self.noise_var, self.N)
        gate = use & (self.E >= self.excitation_ratio * self.N) & (self.E > 0) & (self.fit >= self.fit_min)
        self._streak = np.where(gate, self._streak + 1, 0)
        self.excited[:] = False
        if np.any(gate):
            k_ls = np.divide(self.r, self.E, out=self.K_hat.copy(), where=self.E > 0)
            slot = self._cycle % self._steady
            old = self._k_ls_ring[slot].copy()  # K_ls STEADY_S ago (valid where the streak is that long)
            self._k_ls_ring[slot] = k_ls
            self.excited = (gate & (self._streak > self._steady)
                            & (np.abs(k_ls - old) <= self.steady_tolerance * self.K_nom))
            self.rejected |= self.excited & (np.abs(k_ls / self.K_nom - 1.0) > self.deadband)
            self.K_hat = np.where(self.excited & self.rejected, np.clip(k_ls, self.lo, self.hi), self.K_hat)
            self.ever_excited |= self.excited
        self._cycle += 1
        return self.K_hat


K_REDESIGN_TOLERANCE = 0.01  # re-derive the fused estimator's gains when K_hat moved by more than 1 %


class StiffnessAdaptiveEstimator(FusedEstimator):
    """observer.kind ``fused_k``: fused_link (offset state on the link row, rest calibration) whose
    spring model is the online estimate K_hat (StiffnessEstimator, (K3)/(K4)) rather than K_nom.

    Each cycle: the fused update with the current design, then (K4) on that cycle's theta, tau_J and
    the q'' the update used (from (11) where the accelerometer served it). When K_hat differs from the
    design's K by more than K_REDESIGN_TOLERANCE on some joint, the model, its discretization and the
    Kalman gains are derived again for K_hat (FusedEstimator._design_for, with the same stability
    check on the error map's eigenvalues as the first design: a ValueError keeps the old design), and
    the state's torsion is rescaled so that the transmitted torque K delta it stands for is kept:
    delta_new = delta K_old / K_new (q = theta - delta_new). A re-design costs a few ms (two DAREs):
    it happens a few times per run, never per cycle."""

    def __init__(self, desc: RobotDescription, period_s: float, noise: NoiseFigures | None = None,
                 sigma_min_threshold: float = 0.05, **stiffness_kw) -> None:
        super().__init__(desc, period_s, noise, sigma_min_threshold, offset_state=True, rest_calibration=True)
        nf = self.noise
        self.stiffness = StiffnessEstimator(desc.K, desc.D, period_s, nf.theta_rad, nf.ddq_accel_rad_s2,
                                            self.accel_joints, **stiffness_kw)
        self.redesigns = 0
        self.redesigns_refused = 0
        self._K_refused = np.full(self.n, np.inf)  # the last K_hat whose design was refused

    @property
    def K_hat(self) -> np.ndarray:
        return self.stiffness.K_hat

    @property
    def fit(self) -> np.ndarray:
        """R^2 = r^2 / (E Y) per joint: the share of the filtered torque that K phi_K explains."""
        den = self.E * self.Y
        return np.divide(self.r * self.r, den, out=np.zeros(self.n), where=den > 0)

    def update(self, theta: np.ndarray, u_prev: np.ndarray, tau_j: np.ndarray, acc: np.ndarray | None = None,
               ddq: np.ndarray | None = None, acc_usable: bool = True) -> ObserverOutput:
        model_before = self.model_cycles
        out = super().update(theta, u_prev, tau_j, acc, ddq, acc_usable)
        measured = self.model_cycles == model_before  # q'' from (11) (or given) this cycle, not the model's
        K_hat = self.stiffness.update(theta, out.ddq, tau_j, measured)
        if (np.any(np.abs(K_hat / self.K - 1.0) > K_REDESIGN_TOLERANCE)
                and np.any(np.abs(K_hat / self._K_refused - 1.0) > K_REDESIGN_TOLERANCE)):
            self.redesign(K_hat.copy())
        return out

    def redesign(self, K_new: np.ndarray) -> None:
        n, K_old = self.n, self.K
        try:
            self._design_for(K_new)
        except (ValueError, np.linalg.LinAlgError):
            self.redesigns_refused += 1
            self._K_refused = K_new
            self._design_for(K_old)
            return
        self.redesigns += 1
        z = self.state
        delta = z[:n] - z[n:2 * n]
        z[n:2 * n] = z[:n] - delta * K_old / K_new


def stiffness_estimator_for_layout(desc: RobotDescription, period_s: float, layout: str | None,
                                   sigma_min_threshold: float = 0.05, **stiffness_kw) -> StiffnessAdaptiveEstimator:
    """observer.kind fused_k with the noise figures of ``layout``'s wire (None: the sensors' own)."""
    lsb = WIRE_LSB.get(layout or "", (0.0, 0.0, 0.0))
    return StiffnessAdaptiveEstimator(desc, period_s, noise_figures(desc, *lsb), sigma_min_threshold, **stiffness_kw)
