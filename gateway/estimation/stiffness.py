"""Online joint-stiffness estimate (K1)-(K4) for the fused estimator: observer.kind ``fused_k``.

Beyond the seeds (docs/estimators.md section 4). Why: with the nominal K off by a factor 1 + e,
every estimate that reads the torsion through tau_J / K_nom (naive, fused, fused_link) is off by
-delta e / (1 + e) (the report's "K floor"); only a K identified from the dynamics removes it. What
identifies K: the transmission row of De Luca et al.'s plant (1),

    tau_J = K delta + D delta',    delta = theta - q                                          (K1)

differentiated twice, with delta'' = theta'' - q'' from the encoder and the link acceleration of
[DL] (11) (the accelerometer): a relation between measured signals and K alone (D nominal):

    tau_J'' = K delta'' + D delta'''                                                          (K2)

Band-pass regressors. Each signal goes through the same stable filter F(s) = 1 / (s + a)^5 and
(K2) is multiplied by s^p / s^2 (p = 1; ``band_pass=False``: p = 0):

    y     = s^(p+2) F tau_J            (the torque, p + 2 derivatives: its constant offset o is gone)
    phi_K = s^p F (s^2 theta - q'')    (delta'', p derivatives: q'''s constant bias b is gone)
    phi_D = s^(p+1) F (s^2 theta - q'')
    y - D_nom phi_D = K phi_K                                                                 (K3)

All transfer functions are strictly proper (s^(p+3) F theta too), so every regressor is a state of
one filter per signal, read at the same instant; (K3) holds for the sampled signals up to the ZOH
(that of theta and that of theta'' differ by O((a T)^2)). With p = 0 a constant q'' bias b leaves
b / a^5 in phi_K for ever: uncorrelated with y, it only adds to sum phi_K^2 and biases K towards
zero. With p = 1 it decays as b t^4 e^(-a t) / 24.

Least squares with forgetting (K4), per joint and sample, forgetting factor lambda:

    E_k = lambda E_(k-1) + phi_K^2,   r_k = lambda r_(k-1) + phi_K (y - D_nom phi_D),   K_ls = r_k / E_k

with Y_k (of (y - D_nom phi_D)^2) and N_k (of sigma_phi^2, what the sensors' noise alone gives for E:
the stationary variance of phi_K from the encoder's and the accelerometer's noise through the
discrete filter) summed the same way. The gate (every block of ``block_cycles`` samples; all per joint):

- energy: E >= kappa N (noise in phi_K biases K_ls by E_true / (E_true + N): errors in variables);
- fit: R^2 = r^2 / (E Y) >= fit_min ((11)'s q'' error at the estimated state is systematic, not
  white: where it dominates phi_K the fit is poor);
- steady: both held for ``steady_s`` with K_ls moving by at most ``steady_tolerance`` K_nom;
- dead band: K_nom stands until an excited K_ls differs from it by more than ``deadband``; from then
  on K_hat follows every excited K_ls, clamped to ``band`` times K_nom.

Before a joint is ever excited K_hat is K_nom exactly; afterwards the last excited estimate is held
(K is constant; rest carries no information on it). A block with a cycle whose q'' did not come from
the accelerometer (flagged, T_A singular, joints 4-6), and the blocks of 10 / a after it and after the
start (the fused estimator's own start-up transient makes (11)'s q'' wrong there), are dropped from
(K4): the model's q'' is computed from tau_J and would make (K3) circular; the filters run on.

Why these values: kappa = 1000 keeps the errors-in-variables bias below 0.1 % (kappa = 100 let the
first 50 ms of a move through, K_ls 5 % off there); fit_min = 0.98 rejects joints whose phi_K is
mostly (11)'s q'' error (joints 2 and 3 on a joint-1 move reach E / N of thousands with R^2 0.8 and
0.4 at a = 20 rad/s); the 5 % dead band lies above K_ls's own systematic error on the report's runs
(0.3-1.5 %, from (11)'s q''); a = 60 rad/s puts the pass band on the joint modes, where the torsion
moves most against the rigid motion (a = 20 rad/s, the moves' own band, let (11)'s q'' errors in:
K_ls 9 % off on joint 2 of the three-joint move, noise free).

Re-design (``StiffnessAdaptiveEstimator``): when K_hat moves by more than K_REDESIGN_TOLERANCE the
fused estimator's design is made again for K_hat (fused_design.fused_design: two DAREs), off the
cycle in a thread, and swapped in REDESIGN_LAG_CYCLES cycles after the cycle whose block moved K_hat,
that cycle waiting for it if it is not done: lock-step runs and replays stay bit for bit.

Engines: this class is the reference of the native cycle's StiffCore (gateway/native/stiffness.hpp), to
which ``bind_native`` hands the same settings (native_forms.stiffness_native_parameters); K_hat, the
sums and the flags are read from there once bound. The re-design stays in Python (native_block_end).
"""

from __future__ import annotations

import math
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from robot_model.description import RobotDescription
from gateway.estimation.fused import WIRE_LSB, FusedEstimator, NoiseFigures, noise_figures
from gateway.estimation.fused_design import DesignInputs, FusedDesign, fused_design
from gateway.estimation.native_forms import fused_native_design, stiffness_native_parameters
from gateway.estimation.observer import ObserverOutput
from gateway.estimation.regressor_filter import FILTER_ORDER, regressor_filter, stationary_variance

FILTER_POLE_RAD_S = 60.0  # a: the band (|s^3 F| peaks at sqrt(3/2) a) on the joint modes (9-11 Hz)
FORGETTING = 0.9995  # lambda, memory 1 / (1 - lambda) = 2 s: K is a constant, forgetting only bounds old data
EXCITATION_RATIO = 1000.0  # kappa: E >= kappa N (errors-in-variables bias of K_hat below 0.1 %)
FIT_MIN = 0.98  # R^2 of (K3): below it phi_K is not the torsion's acceleration (q'' errors dominate)
STEADY_S = 0.05  # the gate must hold this long, with K_ls steady, before K_ls is taken
STEADY_TOLERANCE = 0.02  # K_ls may move by at most 2 % of K_nom over STEADY_S
DEADBAND = 0.05  # K_nom stands until K_ls differs from it by more than this (K_ls's systematic error: (11)'s q'')
K_BAND = (0.5, 2.0)  # K_hat within this band around K_nom
BLOCK_CYCLES = 10  # the gate runs once per block of samples ((K3) and (K4) run per sample)
SETTLE_AFTER_MODEL_CYCLES_A = 10.0  # after a cycle on the model's q'', 10 / a s until the filters forget it
K_REDESIGN_TOLERANCE = 0.01  # re-design the fused estimator when K_hat moved by more than 1 %
REDESIGN_LAG_CYCLES = 10  # a re-design (off the cycle) is applied this many cycles after the one that asked


@dataclass(frozen=True)
class StiffnessSettings:
    """The tuning of (K3), (K4) and the gate (the module's constants are the defaults)."""

    filter_pole_rad_s: float = FILTER_POLE_RAD_S  # a of F(s) = 1 / (s + a)^5
    band_pass: bool = True  # p = 1 in (K3); False: p = 0, the low-pass regressors
    forgetting: float = FORGETTING  # lambda of (K4)
    excitation_ratio: float = EXCITATION_RATIO  # kappa
    fit_min: float = FIT_MIN
    steady_s: float = STEADY_S
    steady_tolerance: float = STEADY_TOLERANCE
    deadband: float = DEADBAND
    band: tuple[float, float] = K_BAND
    block_cycles: int = BLOCK_CYCLES
    settle_time_constants: float = SETTLE_AFTER_MODEL_CYCLES_A  # settling after a model q'': this many 1 / a


@dataclass(frozen=True)
class Sums:
    """(K4)'s sums per joint, with the forgetting weights: E of phi_K^2, r of phi_K (y - D phi_D),
    Y of (y - D phi_D)^2 and N of sigma_phi^2 (what the sensors' noise alone gives for E)."""

    E: np.ndarray
    r: np.ndarray
    Y: np.ndarray
    N: np.ndarray

    @staticmethod
    def zero(m: int) -> "Sums":
        return Sums(np.zeros(m), np.zeros(m), np.zeros(m), np.zeros(m))

    def step(self, lam: float, phi_K: np.ndarray, e: np.ndarray, noise_var: np.ndarray) -> "Sums":
        """(K4): E_k = lambda E_(k-1) + phi_K^2, r_k = lambda r_(k-1) + phi_K e, Y_k = lambda Y_(k-1) + e^2,
        N_k = lambda N_(k-1) + sigma_phi^2, with e = y - D_nom phi_D of (K3)."""
        return Sums(lam * self.E + phi_K * phi_K, lam * self.r + phi_K * e, lam * self.Y + e * e,
                    lam * self.N + noise_var)


class StiffnessEstimator:
    """(K3)/(K4) per joint: ``update`` with theta, q'' (from (11)) and tau_J of a cycle; ``K_hat``.

    Each sample: the regressors of (K3) read from the filters' states, the sums of (K4) updated, the
    filters advanced. Every ``block_cycles`` samples the gate decides (``update`` returns True when
    K_hat changed); a block that does not count is dropped from (K4) (its sums return to the block's
    start). ``E``, ``r``, ``Y``, ``N`` are the sums the gate last took."""

    def __init__(self, K_nom: np.ndarray, D_nom: np.ndarray, period_s: float, theta_sigma_rad: np.ndarray,
                 ddq_sigma_rad_s2: np.ndarray, joints: int | None = None,
                 settings: StiffnessSettings = StiffnessSettings()) -> None:
        self.settings = s = settings
        self.K_nom = np.asarray(K_nom, dtype=float).copy()
        self.D_nom = np.asarray(D_nom, dtype=float).copy()
        self.n = n = len(self.K_nom)
        self.joints = m = n if joints is None else joints  # the first ``joints`` are identified (accelerometer's)
        self.p = p = 1 if s.band_pass else 0
        self.filter = f = regressor_filter(s.filter_pole_rad_s, period_s)
        self.lo, self.hi = s.band[0] * self.K_nom, s.band[1] * self.K_nom
        th = np.broadcast_to(np.asarray(theta_sigma_rad, float), (n,))
        dd = np.broadcast_to(np.asarray(ddq_sigma_rad_s2, float), (n,))
        # sigma_phi^2: the encoder's noise through s^(p+2) F and that of q'' through s^p F (independent)
        self.noise_var = np.array([stationary_variance(f, p + 2, th[j], period_s)
                                   + stationary_variance(f, p, dd[j], period_s) for j in range(n)])
        # blocks dropped after one with a model q'' (and after the start: the fused estimator's own
        # start-up transient makes (11)'s q'' wrong there), and the blocks the gate must hold
        self.settle_blocks = int(math.ceil(s.settle_time_constants / s.filter_pole_rad_s / period_s / s.block_cycles))
        self.steady_blocks = max(1, int(math.ceil(s.steady_s / period_s / s.block_cycles)))
        self._native = None  # the native cycle that runs this estimate, if any (bind_native)
        self.x: np.ndarray | None = None  # the filters' states: x[j] = s^j F u per signal (q'', theta, tau_J)
        self._sums = self._running = Sums.zero(m)  # at the last block's end; running through this block
        self._slot = 0  # the sample's index in the running block
        self._block_measured = True  # every q'' of the running block from (11) (or given)
        self._quiet = 0  # counted blocks since the last one with a model q'' (the start counts as one)
        self._K_hat = self.K_nom.copy()
        self._excited, self._ever, self._rejected = np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool)
        self._streak = [0] * m  # consecutive blocks the gate held
        self._k_ls_ring = [[0.0] * m for _ in range(self.steady_blocks)]  # K_ls of the last steady_s (gate held)
        self._blocks = 0  # counted blocks

    def native_parameters(self) -> dict:
        """What GatewayCycle.set_stiffness takes (native_forms.stiffness_native_parameters)."""
        return stiffness_native_parameters(self)

    def bind_native(self, native) -> None:
        """Run on the native cycle from now on (before its first sample): K_hat, the sums and the
        gate's flags read it."""
        native.set_stiffness(**self.native_parameters())
        self._native = native

    @property
    def K_hat(self) -> np.ndarray:
        """The stiffness in use per joint (K_nom until the data rejected it), of the engine that runs."""
        return self._native.stiffness_K_hat() if self._native is not None else self._K_hat

    def _sum(self, i: int) -> np.ndarray:
        m = self.joints
        if self._native is not None:
            part = self._native.stiffness_sums()[i * m:(i + 1) * m]
        else:
            part = (self._sums.E, self._sums.r, self._sums.Y, self._sums.N)[i]
        return np.concatenate((part, np.zeros(self.n - m)))

    def _flag(self, i: int, py: np.ndarray) -> np.ndarray:
        return self._native.stiffness_flags()[i] > 0.5 if self._native is not None else py.copy()

    E = property(lambda self: self._sum(0), doc="sum of phi_K^2 per joint (forgetting weights)")
    r = property(lambda self: self._sum(1), doc="sum of phi_K (y - D phi_D) per joint")
    Y = property(lambda self: self._sum(2), doc="sum of (y - D phi_D)^2 per joint")
    N = property(lambda self: self._sum(3), doc="what the sensors' noise alone would give for E")
    excited = property(lambda self: self._flag(0, self._excited), doc="per joint: the gate held at the last block")
    ever_excited = property(lambda self: self._flag(1, self._ever), doc="per joint: the gate held at some block")
    rejected = property(lambda self: self._flag(2, self._rejected),
                        doc="per joint: K_nom rejected, K_hat follows K_ls")

    @property
    def excitation(self) -> np.ndarray:
        """E / N per joint: the regressor's energy over what the sensors' noise alone gives."""
        E, N = self.E, self.N
        return np.divide(E, N, out=np.zeros(self.n), where=N > 0)

    @property
    def fit(self) -> np.ndarray:
        """R^2 = r^2 / (E Y) per joint: the share of the filtered torque that K phi_K explains."""
        E, r, Y = self.E, self.r, self.Y
        den = E * Y
        return np.divide(r * r, den, out=np.zeros(self.n), where=den > 0)

    @property
    def slot(self) -> int:
        """The next sample's index in the running block."""
        return self._slot

    def regressors(self) -> tuple[np.ndarray, np.ndarray]:
        """(K3) at this sample from the filters' states (before this sample's input):
        (phi_K, y - D_nom phi_D) per joint, phi_K = s^p F (s^2 theta - q''), phi_D = s^(p+1) F (s^2 theta - q''),
        y = s^(p+2) F tau_J."""
        m, p, x = self.joints, self.p, self.x
        ddq, theta, tau = x[:, :m], x[:, m:2 * m], x[:, 2 * m:]
        phi_K = theta[p + 2] - ddq[p]
        phi_D = theta[p + 3] - ddq[p + 1]
        return phi_K, tau[p + 2] - self.D_nom[:m] * phi_D

    def update(self, theta: np.ndarray, ddq: np.ndarray, tau_j: np.ndarray, measured: bool = True) -> bool:
        """One sample. ``measured``: whether q'' came from the accelerometer (or was given) this cycle.
        Returns True when K_hat changed (at most once per block)."""
        m, f = self.joints, self.filter
        u = np.concatenate((ddq[:m], theta[:m], tau_j[:m])).astype(float)
        if self.x is None:  # the filters start at rest on the first sample: s^0 F u = u / a^5, the rest 0
            self.x = np.zeros((FILTER_ORDER, 3 * m))
            self.x[0] = u / f.c[0]
        phi_K, e = self.regressors()
        self._running = self._running.step(self.settings.forgetting, phi_K, e, self.noise_var[:m])  # (K4)
        self.x = f.Ad @ self.x + np.outer(f.Bd, u)  # x_(i+1) = Ad x_i + Bd u_i, per signal
        self._block_measured &= bool(measured)
        self._slot += 1
        if self._slot < self.settings.block_cycles:
            return False
        self._slot = 0
        return self._end_of_block()

    def _end_of_block(self) -> bool:
        """The block's end: it counts unless it had a model q'' or lies within the settling after one
        (then its samples are dropped from (K4), neither added nor forgotten); the gate on the sums."""
        measured, self._block_measured = self._block_measured, True
        self._quiet = self._quiet + 1 if measured else 0
        if self._quiet <= self.settle_blocks:
            self._running = self._sums
            self._excited = np.zeros(self.n, bool)
            self._streak = [0] * self.joints
            return False
        self._sums = self._running
        return self._gate(self._sums)

    def _gate(self, sums: Sums) -> bool:
        """Energy, fit, steadiness and dead band per joint (module docstring); K_hat = K_ls = r / E of
        (K4), clamped to the band, where they hold. True when K_hat changed."""
        s = self.settings
        ring = self._k_ls_ring[self._blocks % self.steady_blocks]  # K_ls steady_blocks counted blocks ago
        self._blocks += 1
        self._excited = np.zeros(self.n, bool)
        K_hat = self._K_hat.copy()
        for j in range(self.joints):
            E, r, Y, N = float(sums.E[j]), float(sums.r[j]), float(sums.Y[j]), float(sums.N[j])
            if not (E > 0.0 and E >= s.excitation_ratio * N and r * r >= s.fit_min * E * Y):  # energy, fit
                self._streak[j] = 0
                continue
            self._streak[j] += 1
            k_ls = r / E  # (K4)
            old, ring[j] = ring[j], k_ls
            k_nom = float(self.K_nom[j])
            if self._streak[j] <= self.steady_blocks or abs(k_ls - old) > s.steady_tolerance * k_nom:  # steady
                continue
            self._excited[j] = self._ever[j] = True
            if abs(k_ls / k_nom - 1.0) > s.deadband:  # dead band: K_nom rejected from now on
                self._rejected[j] = True
            if self._rejected[j]:
                K_hat[j] = min(max(k_ls, float(self.lo[j])), float(self.hi[j]))  # clamped to the band
        changed = not np.array_equal(K_hat, self._K_hat)
        if changed:
            self._K_hat = K_hat
        return changed


class StiffnessAdaptiveEstimator(FusedEstimator):
    """observer.kind ``fused_k``: fused_link (offset state on the link row, rest calibration) whose
    spring model is the online estimate K_hat (StiffnessEstimator, (K3)/(K4)) rather than K_nom.

    Each cycle: the fused update with the current design, then (K3)/(K4) on that cycle's theta, tau_J
    and the q'' the update used. When K_hat differs from the design's K by more than
    K_REDESIGN_TOLERANCE on some joint, the design is made again for K_hat (fused_design, with the same
    stability check: a ValueError keeps the old design) and the state's torsion rescaled so that the
    transmitted torque K delta it stands for is kept (``shift_torsion``).

    Off the cycle (``redesign_lag_cycles``; None: in the cycle that asked): the new design is made in
    a thread and swapped in (one assignment) in the cycle ``redesign_lag_cycles`` after the one whose
    block moved K_hat, after that cycle's update, waiting for the thread there if it is not done.
    K_hat moving again meanwhile is checked once the pending design is applied."""

    def __init__(self, desc: RobotDescription, period_s: float, noise: NoiseFigures | None = None,
                 sigma_min_threshold: float = 0.05, redesign_lag_cycles: int | None = REDESIGN_LAG_CYCLES,
                 stiffness: StiffnessSettings = StiffnessSettings()) -> None:
        super().__init__(desc, period_s, noise, sigma_min_threshold, offset_state=True, rest_calibration=True)
        nf = self.noise
        self.stiffness = StiffnessEstimator(desc.K, desc.D, period_s, nf.theta_rad, nf.ddq_accel_rad_s2,
                                            self.accel_joints, stiffness)
        self.redesigns = 0
        self.redesigns_refused = 0
        self._K_refused = np.full(self.n, np.inf)  # the last K_hat whose design was refused
        if redesign_lag_cycles is not None and redesign_lag_cycles < 1:
            raise ValueError(f"redesign_lag_cycles: at least 1 (or None: in the cycle), got {redesign_lag_cycles}")
        self.redesign_lag_cycles = redesign_lag_cycles
        self._designer: ThreadPoolExecutor | None = None
        self._pending: _Pending | None = None  # an off-cycle re-design, until it is applied

    @property
    def K_hat(self) -> np.ndarray:
        return self.stiffness.K_hat

    def update(self, theta: np.ndarray, u_prev: np.ndarray, tau_j: np.ndarray, acc: np.ndarray | None = None,
               ddq: np.ndarray | None = None, acc_usable: bool = True) -> ObserverOutput:
        model_cycles = self._model_cycles
        out = FusedEstimator.update(self, theta, u_prev, tau_j, acc, ddq, acc_usable)
        measured = self._model_cycles == model_cycles  # q'' from (11), or given, in this cycle
        changed = self.stiffness.update(theta, out.ddq, tau_j, measured)
        if self._pending is not None:
            self._tick()
        elif changed:
            self._maybe_redesign(self.stiffness.K_hat)
        return out

    def _maybe_redesign(self, K_hat: np.ndarray) -> bool:
        """Re-design for K_hat where it moved beyond K_REDESIGN_TOLERANCE from the design's K (and from
        the last refused one): now, or off the cycle (submitted; applied redesign_lag_cycles later).
        True if a re-design was done or submitted."""
        if (np.any(np.abs(K_hat / self.K - 1.0) > K_REDESIGN_TOLERANCE)
                and np.any(np.abs(K_hat / self._K_refused - 1.0) > K_REDESIGN_TOLERANCE)):
            if self.redesign_lag_cycles is None:
                self.redesign(K_hat.copy())
            else:
                self._submit(K_hat.copy())
            return True
        return False

    def _submit(self, K_new: np.ndarray) -> None:
        """The design for K_new in a thread (a pure function of the immutable design inputs), due in
        redesign_lag_cycles cycles."""
        if self._designer is None:
            self._designer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="fused-k-redesign")
        future = self._designer.submit(_design_job, self.inputs, K_new, self.rest_calibration,
                                       self._native is not None)
        self._pending = _Pending(self.redesign_lag_cycles, future, K_new)
        if self._native is not None:
            self._native.stop_after(self.redesign_lag_cycles)

    def _tick(self) -> None:
        self._pending.cycles_left -= 1
        if self._pending.cycles_left == 0:
            self._apply_pending()

    def _apply_pending(self) -> None:
        """The due cycle: the thread's design (waited for if not done) swapped in and the torsion
        rescaled, as ``redesign`` does in the cycle; then K_hat's latest move is checked against it."""
        pending, self._pending = self._pending, None
        try:
            design, native_form = pending.future.result()
        except (ValueError, np.linalg.LinAlgError):
            self.redesigns_refused += 1
            self._K_refused = pending.K_new
        else:
            self._swap_design(design, native_form)
        self._maybe_redesign(self.stiffness.K_hat)

    def redesign(self, K_new: np.ndarray) -> None:
        """The design for K_new, in the cycle (a refused design keeps the old one)."""
        try:
            design = fused_design(self.inputs, K_new)
        except (ValueError, np.linalg.LinAlgError):
            self.redesigns_refused += 1
            self._K_refused = K_new
            return
        self._swap_design(design, None)

    def _swap_design(self, design: FusedDesign, native_form: tuple | None) -> None:
        K_old = self.design.K
        self.design = design
        self._native_form = None if native_form is None else (design, native_form)
        self.redesigns += 1
        self.shift_torsion(K_old, design.K)

    def shift_torsion(self, K_old: np.ndarray, K_new: np.ndarray) -> None:
        """delta_new = delta K_old / K_new: the transmitted torque K delta of (K1) that the state
        stands for is kept (q = theta - delta_new)."""
        n, z = self.n, self.state
        delta = z[:n] - z[n:2 * n]
        z[n:2 * n] = z[:n] - delta * K_old / K_new

    def bind_native(self, native) -> None:
        super().bind_native(native)
        self.stiffness.bind_native(native)

    def native_block_end(self, reason: int = 1) -> None:
        """On the native engine, a cycle that stopped before its controller (GatewayCycle.step's
        ``reason``: 1 its block moved K_hat, 2 an off-cycle re-design is due, stop_after): the same
        decision as ``update`` in Python; a new design and the state with its shifted q go back to the
        native cycle before that cycle's controller runs (the caller's finish)."""
        nat = self._native
        self.state = nat.fused_state()
        before = self.design
        if self._pending is not None:
            if reason & 2:
                self._apply_pending()
        elif reason & 1:
            self._maybe_redesign(self.stiffness.K_hat)
        if self.design is not before:  # a design applied (in this cycle, or the thread's)
            nat.set_fused(*self.native_design())
            nat.set_fused_state(self.state)


@dataclass
class _Pending:
    """An off-cycle re-design: the cycles until it is due, the thread's future, the K it is for."""

    cycles_left: int
    future: Future
    K_new: np.ndarray


def _design_job(inputs: DesignInputs, K_new: np.ndarray, rest_calibration: bool, for_native: bool
                ) -> tuple[FusedDesign, tuple | None]:
    """The re-design thread's work: the design for K_new, and its native form where a native cycle
    runs the estimator (so that the due cycle only hands it over)."""
    design = fused_design(inputs, K_new)
    return design, (fused_native_design(design, inputs, rest_calibration) if for_native else None)


def stiffness_estimator_for_layout(desc: RobotDescription, period_s: float, layout: str | None,
                                   sigma_min_threshold: float = 0.05,
                                   stiffness: StiffnessSettings = StiffnessSettings()) -> StiffnessAdaptiveEstimator:
    """observer.kind fused_k with the noise figures of ``layout``'s wire (None: the sensors' own)."""
    lsb = WIRE_LSB.get(layout or "", (0.0, 0.0, 0.0))
    return StiffnessAdaptiveEstimator(desc, period_s, noise_figures(desc, *lsb), sigma_min_threshold,
                                      stiffness=stiffness)
