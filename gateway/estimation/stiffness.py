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

exact for the filtered signals up to the ZOH (that of theta and that of theta'' differ by
O((a T)^2), 0.4 % at a = 60 rad/s): all transfer functions are strictly proper (s^(p+3) F theta
too), so every regressor is a state of one filter per signal, read at the same instant (a biproper
output would add the ZOH's jump u_k - u_(k-1) to the sample: 1 % error in K in the synthetic test).
With p = 0 (``band_pass=False``, for the test that shows why p = 1) a constant q'' bias b leaves
b / a^5 in phi_K for ever: it is uncorrelated with y, so it only adds to sum phi_K^2 and biases
K_hat towards zero. With p = 1 it decays as b t^4 e^(-a t) / 24 and its share in the sums vanishes.
tau_J's offset and g(q) in the accelerometer's model need no care: p + 2 >= 2 derivatives remove
constants and ramps.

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

The band: a = 60 rad/s puts the filters' pass band (|s^3 F| peaks at sqrt(3/2) a = 73 rad/s,
11.7 Hz) on the joint modes (9-11 Hz), where the torsion moves most against the rigid motion;
a = 20 rad/s (the moves' own band) let (11)'s q'' errors in: K_ls 9 % off on joint 2 of the
three-joint move, noise free.

Cost: per cycle nothing but the slot (fused_k's fused update writes the three signals into this
estimate's storage row of the cycle: its input buffer is that row); every 10 cycles four small
products run the filters over the block in readout space (the per-sample recursion, to rounding)
and give the readouts' Gram matrix, and the gate adds (K4)'s forgetting in plain floats
(_store_rows). Python
engine, 3 joints: ~3-4 us a cycle in all (tests/benchmarks/bench_fused.py: fused_k against
fused_link), of it the block end ~17-20 us every 10th cycle and the cycle after it ~6 us slower
(caches). A re-design (two DAREs, a few ms) happens only when K_hat moved by more than 1 %: a few
times per run, off the cycle in a thread and applied REDESIGN_LAG_CYCLES later, that cycle waiting
for it if it is not done (StiffnessAdaptiveEstimator; redesign_lag_cycles=None: in the cycle).

Engines: on the native engine (gateway/native/fused.hpp, StiffCore) the samples, the block's product
and the gate run in the native cycle; this class is its reference (tests/parity/test_native_fused_parity.py)
and reads its K_hat, sums and flags from there once bound (bind_native). The re-design stays in Python
(StiffnessAdaptiveEstimator.native_block_end): the native cycle stops before its controller, Python
derives the new gains and hands them and the shifted state back, then the cycle finishes.

Identifiability: E / N and R^2 are the figures that decide (the report lists E / N per joint at the
end of each run). Joints that a move barely excites (2 and 3 on the 30 deg joint-1 move) do get
their K where the joint mode rings enough; where not, K_nom stays and the K floor with it.
"""

from __future__ import annotations

import copy
import math
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from robot_model.description import RobotDescription
from gateway.estimation.fused import STATES, WIRE_LSB, FusedEstimator, NoiseFigures, input_views, noise_figures
from gateway.estimation.observer import ObserverOutput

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
    equation is ill conditioned here: the states' scales span a^4)."""
    row, ff = f.output_row(j)
    x, total = f.Bd.copy(), ff**2
    for _ in range(int(math.ceil(40.0 / f.a_rad_s / period_s))):
        total += float(row @ x) ** 2
        x = f.Ad @ x
    return sigma**2 * total


BLOCK_CYCLES = 10  # (K4) and the gate run once per block of samples (the filters' math is per sample, exact)


def column_map(f: RegressorFilter, block: int, read_scale: np.ndarray) -> np.ndarray:
    """The filter over a block for one signal column as one matrix: from (x_0, u_0 .. u_(block-1))
    to (x_block, read_scale[i] x_i for each sample i), x_(i+1) = Ad x_i + Bd u_i (every signal has
    the same filter, so one matrix serves all columns). Built by running unit inputs through it."""
    n_in = FILTER_ORDER + block
    out = np.zeros((FILTER_ORDER * (block + 1), n_in))
    for c in range(n_in):
        e = np.zeros(n_in)
        e[c] = 1.0
        x, reads = e[:FILTER_ORDER], []
        for i in range(block):
            reads.append(read_scale[i] * x)
            x = f.Ad @ x + f.Bd * e[FILTER_ORDER + i]
        out[:, c] = np.concatenate([x] + reads)
    return out


def block_maps(f: RegressorFilter, rows: np.ndarray, cols: int, block: int) -> np.ndarray:
    """The filter over a block of ``block`` samples of ``cols`` signals as one matrix (the native
    cycle's form): from (x_0 flattened, u_0 .. u_(block-1)) to (x_block, and ``rows`` @ x_i for each
    sample i), each readout row picking filter states (rows: r x (FILTER_ORDER * cols), over x
    flattened row-major, x of shape (FILTER_ORDER, cols)). The input is (x_0; u) of shape
    (FILTER_ORDER + block, cols) flattened, so this is column_map spread over the signals: x_block
    per signal (a Kronecker product with the identity) and each sample's readouts contracted with
    that sample's state rows."""
    M = column_map(f, block, np.ones(block))
    per_state = rows.reshape(rows.shape[0], FILTER_ORDER, cols)
    reads = [np.einsum("rsc,sk->rkc", per_state, M[FILTER_ORDER * (i + 1):FILTER_ORDER * (i + 2)]
                       ).reshape(rows.shape[0], -1) for i in range(block)]
    return np.vstack([np.kron(M[:FILTER_ORDER], np.eye(cols))] + reads)


class StiffnessEstimator:
    """(K3)/(K4) per joint: ``update`` with theta, q'' (from (11)) and tau_J of a cycle; ``K_hat``.

    Per cycle the samples are only stored; every BLOCK_CYCLES cycles the regressor filters run over
    the block (column_map, in readout space: the per-sample recursion, to rounding), the sums of (K4) take
    the block with the forgetting weights lambda^(B-1-i), and the gate is checked once: K_hat may
    change every 10 ms (``update`` returns True then)."""

    def __init__(self, K_nom: np.ndarray, D_nom: np.ndarray, period_s: float, theta_sigma_rad: np.ndarray,
                 ddq_sigma_rad_s2: np.ndarray, joints: int | None = None, a_rad_s: float = FILTER_POLE_RAD_S,
                 forgetting: float = FORGETTING, excitation_ratio: float = EXCITATION_RATIO,
                 band: tuple[float, float] = K_BAND, band_pass: bool = True, fit_min: float = FIT_MIN,
                 deadband: float = DEADBAND, steady_s: float = STEADY_S,
                 steady_tolerance: float = STEADY_TOLERANCE, block: int = BLOCK_CYCLES,
                 row_width: int | None = None, row_offset: int = 0) -> None:
        self.K_nom = np.asarray(K_nom, dtype=float).copy()
        self.D_nom = np.asarray(D_nom, dtype=float).copy()
        n = len(self.K_nom)
        self.n = n
        self.joints = m = n if joints is None else joints  # the first ``joints`` are identified (accelerometer's)
        self.p = p = 1 if band_pass else 0
        self.filter = f = regressor_filter(a_rad_s, period_s)
        self.forgetting = forgetting
        self.excitation_ratio = excitation_ratio
        self.fit_min = fit_min
        self.deadband = deadband
        self.steady_tolerance = steady_tolerance
        self.lo, self.hi = band[0] * self.K_nom, band[1] * self.K_nom
        # signals: q'', theta, tau_J of the identified joints (3 m columns, the order of the fused
        # estimator's input buffer); readouts per sample:
        # phi_K = s^(p+2) F theta - s^p F q'' and y - D phi_D = s^(p+2) F tau - D (s^(p+3) F theta - s^(p+1) F q'')
        cols = 3 * m
        rows = np.zeros((2 * m, FILTER_ORDER * cols))
        dd, th, tq = 0, m, 2 * m  # column offsets
        for j in range(m):
            rows[j, (p + 2) * cols + th + j], rows[j, p * cols + dd + j] = 1.0, -1.0
            rows[m + j, (p + 2) * cols + tq + j] = 1.0
            rows[m + j, (p + 3) * cols + th + j] = -self.D_nom[j]
            rows[m + j, (p + 1) * cols + dd + j] = self.D_nom[j]
        self.block = block
        self._map = block_maps(f, rows, cols, block)  # the native cycle's form of the block (native_parameters)
        self._i = 0
        self._block_measured = True
        self._weights = forgetting ** np.arange(block - 1, -1, -1.0)
        self._lam_block = forgetting**block
        th = np.broadcast_to(np.asarray(theta_sigma_rad, float), (n,))
        dd = np.broadcast_to(np.asarray(ddq_sigma_rad_s2, float), (n,))
        # the noise of phi_K: the encoder's through s^(p+2) F and that of q'' through s^p F (independent)
        self.noise_var = np.array([stationary_variance(f, p + 2, th[j], period_s)
                                   + stationary_variance(f, p, dd[j], period_s) for j in range(n)])
        self._started = False
        self._noise_block = self.noise_var[:m] * self._weights.sum()
        self._store_rows(rows, cols, row_width, row_offset)
        self._K_hat = self.K_nom.copy()
        self._native = None  # the native cycle that runs this estimate, if any (bind_native)
        # per-joint gate state as Python lists (the gate runs in plain floats); excited, ever_excited and
        # rejected (K_nom rejected by the data: K_hat follows K_ls from then on) are read as arrays
        self._excited, self._ever, self._rejected = [False] * n, [False] * n, [False] * n
        self._K_hat_list, self._K_nom_list = self.K_nom.tolist(), self.K_nom.tolist()
        self._lo_list, self._hi_list = self.lo.tolist(), self.hi.tolist()
        # blocks since the last one with a cycle on the model's q''; the start counts as one: the fused
        # estimator's own start-up transient (q, q' converging) makes (11)'s q'' wrong there (K_ls 6 % off
        # on a matched run)
        self._settle = int(math.ceil(SETTLE_AFTER_MODEL_CYCLES_A / a_rad_s / period_s / block))
        self._quiet = 0
        self._steady = max(1, int(math.ceil(steady_s / period_s / block)))
        self._k_ls_ring = [[0.0] * m for _ in range(self._steady)]  # K_ls of the last steady_s (gate held)
        self._streak = [0] * m  # consecutive blocks the gate held
        self._blocks = 0

    def native_parameters(self) -> dict:
        """What GatewayCycle.set_stiffness takes: the block map, the forgetting weights and the gate's
        figures (the per-cycle and per-block work of this class runs there; this class is its reference)."""
        m, c = self.joints, np.ascontiguousarray
        return dict(block_map=c(self._map), joints=m, block=self.block, c0=float(self.filter.c[0]),
                    weights=c(self._weights), lam_block=float(self._lam_block), noise_block=c(self._noise_block),
                    K_nom=c(self.K_nom), lo=c(self.lo), hi=c(self.hi), kappa=float(self.excitation_ratio),
                    fit_min=float(self.fit_min), tol=float(self.steady_tolerance), deadband=float(self.deadband),
                    settle=int(self._settle), steady=int(self._steady))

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
        sums = self._native.stiffness_sums() if self._native is not None else np.array(self._S)
        return np.concatenate((sums[i * m:(i + 1) * m], np.zeros(self.n - m)))

    def _flag(self, i: int, py: list[bool]) -> np.ndarray:
        return self._native.stiffness_flags()[i] > 0.5 if self._native is not None else np.array(py)

    E = property(lambda self: self._sum(0), doc="sum of phi_K^2 per joint (forgetting weights)")
    r = property(lambda self: self._sum(1), doc="sum of phi_K (y - D phi_D) per joint")
    Y = property(lambda self: self._sum(2), doc="sum of (y - D phi_D)^2 per joint")
    N = property(lambda self: self._sum(3), doc="what the sensors' noise alone would give for E")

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

    def update(self, theta: np.ndarray, ddq: np.ndarray, tau_j: np.ndarray, measured: bool = True) -> bool:
        """One cycle. ``measured``: whether q'' came from the accelerometer (or was given) this cycle.
        Returns True when K_hat changed (at most once per block)."""
        m = self.joints
        return self.update_stacked(np.concatenate((ddq[:m], theta[:m], tau_j[:m])), measured)

    def update_stacked(self, signals: np.ndarray, measured: bool = True) -> bool:
        """``update`` with (q'', theta, tau_J) of the identified joints in one array (copied)."""
        self.store_sample(signals)
        return self.update_in_row(measured)

    def store_sample(self, signals: np.ndarray) -> None:
        """Write (q'', theta, tau_J) of the identified joints into this slot's row (``update_in_row`` next)."""
        self._rows[self._i][self._cols] = signals

    def sample_row(self, i: int) -> np.ndarray:
        """The storage row of sample i of each block (``row_width`` values, the signals at
        ``row_offset``): a caller that writes the signals there (the fused update's input buffer, for
        fused_k) calls ``update_in_row`` instead of ``update``: no copy per cycle."""
        return self._rows[i]

    def update_in_row(self, measured: bool = True) -> bool:
        """``update`` for a sample the caller wrote into ``sample_row(slot)``."""
        if not self._started:  # the filters start at rest on the first sample (no start-up transient)
            self._started = True
            x0 = np.zeros((FILTER_ORDER, self._samples.shape[1]))
            x0[0] = self._samples[self._i] / self.filter.c[0]
            self.set_filter_state(x0)
        self._block_measured &= bool(measured)
        self._i += 1
        if self._i < self.block:
            return False
        self._i = 0
        return self._end_of_block()

    @property
    def slot(self) -> int:
        """The sample's index in the running block."""
        return self._i

    def _store_rows(self, rows: np.ndarray, cols: int, row_width: int | None, row_offset: int) -> None:
        """The block's storage and its products, laid out so that a block end is four small numpy
        products and a list (each numpy call costs ~2-5 us there: cold caches, every 10th cycle).

        The samples: one array of ``block`` rows, sample i's signals at ``row_offset`` of a row of
        ``row_width`` (a caller's buffer may be that row: sample_row). The filters: every signal has
        the same filter and the readouts are linear in its states, so the block is run in readout
        space. With Q = (Q_0 .. Q_4), Q_s the readouts' weights on state s of each signal (``rows``
        split by state, cols x 2 m each), V = (x_0 Q; u_0 Q .. u_(B-1) Q) holds per row what x_0 and
        each sample contribute to every readout through every state, and
            sqrt(w_i) (readouts of sample i) = sum_(r, s) column_map[F + i F + s, r] V[r, s-th block]
        (one product with V's rows split by state: _read_map), while the next block's x_0 Q is
        column_map[:F] V (_state_map): x_0 Q, not x_0, is all the next block needs. The readouts'
        Gram matrix Z^T Z then holds the block's E, r and Y of every joint (Z's rows carry sqrt(w_i)),
        and (K4)'s forgetting and the noise's share are added in plain floats by the gate. V is
        double-buffered (the next block's x_0 Q is written into the other one: no overlap)."""
        m, B, width = self.joints, self.block, cols if row_width is None else row_width
        F, R = FILTER_ORDER, 2 * m
        if row_offset < 0 or row_offset + cols > width:
            raise ValueError(f"stiffness estimate: {cols} signals at {row_offset} do not fit a row of {width}")
        self._cols = slice(row_offset, row_offset + cols)
        self._store = np.zeros((B, width))
        self._rows = [self._store[i] for i in range(B)]
        self._samples = self._store[:, self._cols]  # u_0 .. u_(B-1), one column per signal (a strided view)
        self._readout_rows = np.ascontiguousarray(np.hstack([rows[:, s * cols:(s + 1) * cols].T for s in range(F)]))
        C = column_map(self.filter, B, np.sqrt(self._weights))
        self._state_map = np.ascontiguousarray(C[:F])
        read = np.zeros((B, (F + B) * F))  # over V reshaped to ((F + B) F, 2 m): row r F + s is V[r, s-th block]
        for s in range(F):
            read[:, np.arange(F + B) * F + s] = C[F + s::F][:B]
        self._read_map = read
        self._V = [np.zeros((F + B, F * R)) for _ in range(2)]
        self._V_by_state = [v.reshape((F + B) * F, R) for v in self._V]
        self._side = 0  # which V holds the running block
        self._Z = np.zeros((B, R))
        self._gram = np.zeros((R, R))
        self._gram_flat = self._gram.reshape(-1)
        self._S = [0.0] * (4 * m)  # (E, r, Y, N) per joint: S[j], S[m + j], S[2 m + j], S[3 m + j]
        self._noise_list = self._noise_block.tolist()

    def set_filter_state(self, x0: np.ndarray) -> None:
        """Start the running block's filters from state x0 (FILTER_ORDER x signals): what the block
        keeps of it, x0 Q (_store_rows)."""
        np.matmul(x0, self._readout_rows, out=self._V[self._side][:FILTER_ORDER])

    @property
    def filter_state_readouts(self) -> np.ndarray:
        """x_0 Q of the running block: the filters' state as the readouts see it (_store_rows); a copy."""
        return self._V[self._side][:FILTER_ORDER].copy()

    def _end_of_block(self) -> bool:
        """The block's samples in readout space and the next block's start (two products: _store_rows);
        where the block counts, its readouts and their Gram matrix (two more), then (K4)'s forgetting and
        the gate per joint in plain Python floats and lists (three joints: cheaper than a dozen small
        numpy calls)."""
        m, side = self.joints, self._side
        V = self._V[side]
        np.matmul(self._samples, self._readout_rows, out=V[FILTER_ORDER:])
        self._side = 1 - side  # the next block's x_0 Q into the other buffer
        np.matmul(self._state_map, V, out=self._V[1 - side][:FILTER_ORDER])
        measured, self._block_measured = self._block_measured, True
        self._quiet = self._quiet + 1 if measured else 0
        if self._quiet <= self._settle:  # the filters ran on; the sums take nothing (nor forget)
            self._excited = [False] * self.n
            self._streak = [0] * m
            return False
        np.matmul(self._read_map, self._V_by_state[side], out=self._Z)
        np.matmul(self._Z.T, self._Z, out=self._gram)
        g, S, lam, noise, R = self._gram_flat.tolist(), self._S, self._lam_block, self._noise_list, 2 * m
        kappa, fit_min, tol, band = self.excitation_ratio, self.fit_min, self.steady_tolerance, self.deadband
        ring = self._k_ls_ring[self._blocks % self._steady]  # K_ls steady_s ago (where the streak is that long)
        self._blocks += 1
        excited = [False] * self.n
        K_hat = self._K_hat_list
        changed = False
        for j in range(m):
            # (K4): lambda^B (the old sums) + the block's weighted terms (Gram entries) + the noise's share
            S[j] = E = lam * S[j] + g[j * (R + 1)]
            S[m + j] = r = lam * S[m + j] + g[j * R + m + j]
            S[2 * m + j] = Y = lam * S[2 * m + j] + g[(m + j) * (R + 1)]
            S[3 * m + j] = N = lam * S[3 * m + j] + noise[j]
            if not (E > 0.0 and E >= kappa * N and r * r >= fit_min * E * Y):
                self._streak[j] = 0
                continue
            self._streak[j] += 1
            k_ls = r / E
            old, ring[j] = ring[j], k_ls
            k_nom = self._K_nom_list[j]
            if self._streak[j] <= self._steady or abs(k_ls - old) > tol * k_nom:
                continue
            excited[j] = self._ever[j] = True
            if abs(k_ls / k_nom - 1.0) > band:
                self._rejected[j] = True
            if self._rejected[j]:
                k_new = min(max(k_ls, self._lo_list[j]), self._hi_list[j])
                changed |= k_new != K_hat[j]
                K_hat[j] = k_new
        self._excited = excited
        if changed:
            self._K_hat = np.array(K_hat)
        return changed

    excited = property(lambda self: self._flag(0, self._excited), doc="per joint: the gate held at the last block")
    ever_excited = property(lambda self: self._flag(1, self._ever), doc="per joint: the gate held at some block")
    rejected = property(lambda self: self._flag(2, self._rejected),
                        doc="per joint: K_nom rejected, K_hat follows K_ls")


K_REDESIGN_TOLERANCE = 0.01  # re-derive the fused estimator's gains when K_hat moved by more than 1 %
# a re-design (two DAREs, a few ms) runs in a thread and is applied this many cycles after the cycle that
# asked for it (waiting for the thread there if it is not done): the cycle is never late for it, and a
# lock-step run replays bit for bit (the same design, applied in the same cycle). 10 ms: the design
# (3 joints) measured 7.7-9.4 ms on the loaded 2-core host, so a real-time cycle may still wait there
# for a few ms (and the thread takes the GIL between LAPACK calls); a longer lag runs longer on the old K (noise-free three-joint
# move, joint 2's K_hat error at the end: -0.87 % at 5 cycles, -0.97 % at 10, -1.06 % at 20)
REDESIGN_LAG_CYCLES = 10
# what FusedEstimator._design_for sets (all of it depends on K): handed over from the thread's copy
DESIGN_ATTRIBUTES = ("K", "A", "Phi", "_transition", "_G1", "design", "H", "R", "gains", "P", "eigenvalues",
                     "_prior", "_posterior", "_fast", "_ones", "_prior_w", "_fast_w")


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
    it happens a few times per run, never per cycle.

    Off the cycle (``redesign_lag_cycles``, REDESIGN_LAG_CYCLES by default; None: in the cycle that
    asked): the design for K_hat is computed in a thread on a copy of this estimator, and applied (the
    gains and the torsion's rescaling above) in the cycle ``redesign_lag_cycles`` after the one whose
    block moved K_hat, after that cycle's update, waiting for the thread there if it is not done. K_hat
    moving again meanwhile is checked once the pending design is applied."""

    def __init__(self, desc: RobotDescription, period_s: float, noise: NoiseFigures | None = None,
                 sigma_min_threshold: float = 0.05, redesign_lag_cycles: int | None = REDESIGN_LAG_CYCLES,
                 **stiffness_kw) -> None:
        super().__init__(desc, period_s, noise, sigma_min_threshold, offset_state=True, rest_calibration=True)
        nf = self.noise
        n, m, ns = self.n, self.accel_joints, STATES * self.n
        # where the accelerometer serves every joint, the fused update's input buffer of each cycle is the
        # stiffness estimate's storage row of its slot: the update writes (a_k, theta_k, tau_J,k) there
        # anyway, the 3 m signals in order, so (K4) reads its samples without a copy
        self._direct = m == n
        rows = dict(row_width=len(self._input[0]), row_offset=ns + 2 * n) if self._direct else {}
        self.stiffness = StiffnessEstimator(desc.K, desc.D, period_s, nf.theta_rad, nf.ddq_accel_rad_s2,
                                            self.accel_joints, **rows, **stiffness_kw)
        self.redesigns = 0
        self.redesigns_refused = 0
        self._K_refused = np.full(self.n, np.inf)  # the last K_hat whose design was refused
        if redesign_lag_cycles is not None and redesign_lag_cycles < 1:
            raise ValueError(f"redesign_lag_cycles: at least 1 (or None: in the cycle), got {redesign_lag_cycles}")
        self.redesign_lag_cycles = redesign_lag_cycles
        self._designer: ThreadPoolExecutor | None = None
        self._pending: list | None = None  # [cycles left, future of the design, K_new] of an off-cycle re-design
        st = self.stiffness
        # (joints beyond the accelerometer's: the signals are copied into the rows, the update keeps its own buffer)
        self._ring = ([input_views(st.sample_row(i), n) for i in range(st.block)] if self._direct
                      else [self._input] * st.block)
        self._input = self._ring[0]  # the fused update's input buffer of the next cycle (its slot's row)
        self._in_row = False  # whether the next cycle's fused update writes its signals into its row
        # the next sample's slot must stay below this for the short path of update (0: the full path)
        self._inline_end = 0
        self._model_mark = self._model_cycles  # model cycles at the running block's start

    @property
    def K_hat(self) -> np.ndarray:
        return self.stiffness.K_hat

    def update(self, theta: np.ndarray, u_prev: np.ndarray, tau_j: np.ndarray, acc: np.ndarray | None = None,
               ddq: np.ndarray | None = None, acc_usable: bool = True) -> ObserverOutput:
        out = FusedEstimator.update(self, theta, u_prev, tau_j, acc, ddq, acc_usable)
        st = self.stiffness
        slot = st._i + 1  # the next sample's slot (StiffnessEstimator.slot, update_in_row's bookkeeping)
        if slot < self._inline_end:
            # the 9 of 10 cycles that end no block: the sample is in its row already (the fused update
            # wrote it), only the slot moves on; whether the block's q'' was all measured is decided
            # at its end from the model cycles (_stored)
            st._i = slot
            self._input = self._ring[slot]
            return out
        return self._stored(out, theta, tau_j)

    def _stored(self, out: ObserverOutput, theta: np.ndarray, tau_j: np.ndarray) -> ObserverOutput:
        """``update`` past the fused update where the short path does not serve: the first cycle
        (its signals are not in the row), joints beyond the accelerometer's (copied), a block's end
        (K4's sums and the gate) and the cycles of a pending re-design (counted down)."""
        st = self.stiffness
        if not (self._in_row and self._direct):
            m = st.joints
            st.store_sample(np.concatenate((out.ddq[:m], theta[:m], tau_j[:m])))
        self._in_row = True
        # q'' from (11) (or given) in every cycle of the block so far: no model cycle since its start
        changed = st.update_in_row(self._model_cycles == self._model_mark)  # K_hat moved (once per block)
        if st.slot == 0:
            self._model_mark = self._model_cycles
        if self._pending is not None:
            self._tick()
        elif changed:
            self._maybe_redesign(st.K_hat)
        self._input = self._ring[st.slot]
        self._inline_end = st.block if self._direct and self._pending is None else 0
        return out

    def reset(self, xi0: np.ndarray, d0: np.ndarray | None = None, o0: np.ndarray | None = None) -> None:
        super().reset(xi0, d0, o0)
        self._in_row, self._inline_end = False, 0  # the next cycle is a first one: its signals are copied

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
        if self._designer is None:
            self._designer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="fused-k-redesign")
        shadow = copy.copy(self)  # the design reads only what K does not change (B, D, S, noise, M0)
        future: Future = self._designer.submit(self._design_on, shadow, K_new)
        self._pending = [self.redesign_lag_cycles, future, K_new]
        self._inline_end = 0  # update's full path while it is pending: each cycle counts it down (_tick)
        if self._native is not None:
            self._native.stop_after(self.redesign_lag_cycles)

    @staticmethod
    def _design_on(shadow: "StiffnessAdaptiveEstimator", K_new: np.ndarray) -> dict:
        """The thread's work: _design_for on the copy; its attributes, to be applied in the cycle due."""
        FusedEstimator._design_for(shadow, K_new)
        return {name: getattr(shadow, name) for name in DESIGN_ATTRIBUTES}

    def _tick(self) -> None:
        self._pending[0] -= 1
        if self._pending[0] == 0:
            self._apply_pending()

    def _apply_pending(self) -> None:
        """The due cycle: the thread's design (waited for if not done) and the torsion's rescaling, as
        ``redesign`` does in the cycle; then K_hat's latest move is checked against the new K."""
        _, future, K_new = self._pending
        self._pending = None
        try:
            attrs = future.result()
        except (ValueError, np.linalg.LinAlgError):
            self.redesigns_refused += 1
            self._K_refused = K_new
        else:
            K_old = self.K
            for name, value in attrs.items():
                setattr(self, name, value)
            self._shift_torsion(K_old, K_new)
        self._maybe_redesign(self.stiffness.K_hat)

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
        K_before = self.K
        if self._pending is not None:
            if reason & 2:
                self._apply_pending()
        elif reason & 1:
            self._maybe_redesign(self.stiffness.K_hat)
        if self.K is not K_before:  # a design applied (in this cycle, or the thread's)
            nat.set_fused(*self.native_design())
            nat.set_fused_state(self.state)

    def redesign(self, K_new: np.ndarray) -> None:
        K_old = self.K
        try:
            self._design_for(K_new)
        except (ValueError, np.linalg.LinAlgError):
            self.redesigns_refused += 1
            self._K_refused = K_new
            self._design_for(K_old)
            return
        self._shift_torsion(K_old, K_new)

    def _shift_torsion(self, K_old: np.ndarray, K_new: np.ndarray) -> None:
        """delta_new = delta K_old / K_new: the transmitted torque K delta of the state is kept."""
        n = self.n
        self.redesigns += 1
        z = self.state
        delta = z[:n] - z[n:2 * n]
        z[n:2 * n] = z[:n] - delta * K_old / K_new


def stiffness_estimator_for_layout(desc: RobotDescription, period_s: float, layout: str | None,
                                   sigma_min_threshold: float = 0.05, **stiffness_kw) -> StiffnessAdaptiveEstimator:
    """observer.kind fused_k with the noise figures of ``layout``'s wire (None: the sensors' own)."""
    lsb = WIRE_LSB.get(layout or "", (0.0, 0.0, 0.0))
    return StiffnessAdaptiveEstimator(desc, period_s, noise_figures(desc, *lsb), sigma_min_threshold, **stiffness_kw)
