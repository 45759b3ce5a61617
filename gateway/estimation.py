"""One cycle of estimation and control, without any bus: measurements in, torque out.

The gateway runtime calls ``EstimationControl.step`` once per robot cycle; the tests call it on
the plant directly. Friction: the observer's model (1) assumes motor friction compensated
(De Luca et al. Sec. II), so the torque fed to the observer is the command minus the nominal
friction estimate, and the command carries the compensation (Albu-Schaeffer (6)'s tau_F term).
"""

from __future__ import annotations

import sys
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from drivers.robot_description import RobotDescription, mass_matrix
from gateway.control import (
    AlbuSchaefferController, ControlInput, FullStateController, LinearizedJoints, MotorPD, albu_gains_for_bandwidth,
    FrictionCompensation, check_albu_schaeffer_gains, design_gain_schedule, full_state_gains,
    gravity_stiffness_bound, motor_pd_for_bandwidth,
)
from gateway.observer import AccelerationObserver, ObserverOutput, initial_state_from_rest
from gateway.trajectory import (
    ReferenceTable, elastic_inverse_dynamics, gravity_reference, rest_to_rest, rigid_reference,
)

CONTROLLERS = ("full_state", "motor_pd", "albu_schaeffer", "none")
ENGINES = ("native", "python")  # the compiled cycle (gateway/native) or the Python reference it is tested against
PLAN_LEAD_S = 0.1  # a move requested at run time starts this long after the request (its planning time)


@dataclass(frozen=True)
class MoveSpec:
    """A rest-to-rest move of one joint (1-based), relative to the start pose."""

    joint: int = 1
    amplitude_rad: float = np.deg2rad(30.0)
    duration_s: float = 1.0
    start_s: float = 0.2
    total_s: float = 3.0


class CycleResult(NamedTuple):
    tau_cmd: np.ndarray
    estimate: ObserverOutput
    x_d: np.ndarray
    q_d: np.ndarray


FEEDFORWARDS = ("elastic", "rigid", "gravity")


def native_module():
    """gateway._native (built by .ci/setup), or None where it is not built."""
    try:
        from gateway import _native
    except ImportError:
        return None
    return _native


_fallback_said = False


def resolve_engine(requested: str = "native") -> str:
    """The engine that will run: ``requested``, or python where the native core is not built
    (said once per process, on stderr)."""
    global _fallback_said
    if requested not in ENGINES:
        raise ValueError(f"engine {requested!r}: expected one of {ENGINES}")
    if requested == "native" and native_module() is None:
        if not _fallback_said:
            print("gateway: engine native is not built (gateway._native missing; bash .ci/setup builds it): "
                  "running the python engine", file=sys.stderr)
            _fallback_said = True
        return "python"
    return requested


def reference_for_move(nominal: RobotDescription, q_start: np.ndarray, move: MoveSpec, period_s: float,
                       feedforward: str = "elastic") -> ReferenceTable:
    """The move's reference: elastic INVDYN (for (13)), the rigid-model one (an industrial motor PD),
    or gravity only (Tomei's PD / a regulator following the set point)."""
    n = nominal.n
    t = np.arange(int(round(move.total_s / period_s)) + 1) * period_s - move.start_s
    q_end = q_start.copy()
    if 1 <= move.joint <= n:
        q_end[move.joint - 1] += move.amplitude_rad
    derivs = rest_to_rest(t, move.duration_s, q_start, q_end)
    if feedforward == "rigid":
        return rigid_reference(nominal.model, nominal.B, nominal.K, derivs, period_s)
    if feedforward == "gravity":
        return gravity_reference(nominal.model, nominal.K, derivs, period_s)
    return elastic_inverse_dynamics(nominal.model, nominal.B, nominal.K, nominal.D, nominal.S, derivs, period_s)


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


class EstimationControl:
    """Observer (12) + one controller + the reference of the active move."""

    def __init__(self, nominal: RobotDescription, period_s: float, controller_kind: str = "full_state",
                 bandwidth_rad_s: float = 30.0, observer_omega_rad_s: float = 250.0,
                 friction_comp: bool = True, torque_source: str = "observer", move: MoveSpec | None = None,
                 gains: dict | None = None, sigma_min_threshold: float = 0.05,
                 feedforward: str | None = None, gain_scheduling: bool = False, engine: str = "native") -> None:
        from gateway.observer import default_observer_eigenvalues

        self.engine = resolve_engine(engine)
        self.nominal = nominal
        self.period_s = period_s
        self.observer = AccelerationObserver(
            nominal.B, nominal.K, nominal.D, period_s, default_observer_eigenvalues(observer_omega_rad_s), nominal.S,
            nominal.model, nominal.accel_frame_id, sigma_min_threshold)
        self.kind = controller_kind
        self.bandwidth = bandwidth_rad_s
        self.torque_source = torque_source
        self.gains = gains
        self.friction_comp = friction_comp
        self.gain_scheduling = gain_scheduling
        self.move = move or MoveSpec(amplitude_rad=0.0)
        # the motor-only PD knows no elasticity beyond static deflection (an industrial controller);
        # full-state control (13) gets De Luca's elastic INVDYN
        self.feedforward = feedforward or ("rigid" if controller_kind == "motor_pd" else "elastic")
        if self.feedforward not in FEEDFORWARDS:
            raise ValueError(f"feedforward {self.feedforward!r}: expected one of {FEEDFORWARDS}")
        self.controller = None
        self._designed = False
        self._planner: ThreadPoolExecutor | None = None
        self._pending: list[tuple[int, int, Future[ReferenceTable]]] = []  # (switch cycle, k0, plan), in order
        self.reference: ReferenceTable | None = None
        self.k0: int | None = None
        self._u_obs_prev = np.zeros(nominal.n)
        self._tau_f_prev = np.zeros(nominal.n)
        self._friction_law = FrictionCompensation(nominal.friction, nominal.K)
        self._native = self._native_cycle() if self.engine == "native" else None
        self._bound_revision = -1
        self._zeros = np.zeros(nominal.n)

    def _native_cycle(self):
        """The compiled cycle, given the matrices the Python design computed (observer (12)'s exact
        discretization, friction (4)'s parameters); the controller is bound once designed."""
        ob, fr, n = self.observer, self._friction_law, self.nominal.n
        c, a, v, k = (np.array([p[i] for p in fr.params]) for i in range(4))
        return native_module().GatewayCycle(
            self.nominal.model.saveToString(), int(self.nominal.accel_frame_id), n,
            np.ascontiguousarray(ob._transition), np.ascontiguousarray(ob._G1_y2), float(ob.sigma_min_threshold),
            c, a, v, k, float(fr.band), bool(self.friction_comp))

    def _bind_controller(self) -> None:
        """Hand the designed (or changed) gains to the native cycle."""
        ctrl, nat = self.controller, self._native
        if ctrl is None:
            nat.set_no_controller()
        elif isinstance(ctrl, AlbuSchaefferController):
            nat.set_albu_gains(ctrl.K, ctrl.kP, ctrl.kD, ctrl.kT, ctrl.kS, ctrl.torque_source == "sensor")
            if ctrl.schedule is not None:
                sch = ctrl.schedule
                nat.set_schedule(np.ascontiguousarray(sch.m_grid, dtype=float),
                                 np.ascontiguousarray(sch.gains, dtype=float).reshape(len(sch.m_grid), -1))
                ctrl.live_gains = nat.albu_gains
            else:
                nat.clear_schedule()
        else:
            nat.set_state_feedback(np.ascontiguousarray(ctrl.feedback_matrix))
        self._bound_revision = -1 if ctrl is None else ctrl.revision

    def design(self, q_design: np.ndarray) -> None:
        """Design the controller on the nominal model linearized at q_design. The gateway calls it
        before its first cycle (at the configured initial pose), since a design takes from
        milliseconds (pole placement) to seconds (the gain search under (24), (27), (36)), which
        no cycle can wait for; otherwise ``start`` designs at the measured start pose."""
        self.controller = build_controller(self.kind, self.nominal, np.asarray(q_design, dtype=float), self.bandwidth,
                                           self.torque_source, self.gains, self.gain_scheduling)
        self._designed = True
        if self._native is not None:
            self._bind_controller()

    def set_controller(self, controller) -> None:
        """Use a controller designed elsewhere (a twin of another engine's design: the gain search
        takes seconds), as ``design`` would have built it."""
        self.controller = controller
        self._designed = True
        if self._native is not None:
            self._bind_controller()

    def start(self, k: int, theta: np.ndarray) -> None:
        """Initialize at rest (xi from theta and gravity), plan the move (and design, if not yet)."""
        n = self.nominal.n
        xi0 = initial_state_from_rest(theta, self.nominal.K, self.nominal.model)
        self.observer.reset(xi0)
        if self._native is not None:
            self._native.reset(xi0)
        q0 = xi0[n:2 * n]
        if not self._designed:
            self.design(q0)
        self.reference, self.k0 = self._hold(q0), k
        self._schedule(k + int(round(self.move.start_s / self.period_s)), k, q0, self.move)

    def plan_move(self, k: int, joint: int, amplitude_rad: float, duration_s: float,
                  lead_s: float = PLAN_LEAD_S) -> int:
        """A rest-to-rest move from where the reference will be ``lead_s`` from now; it starts then,
        and the reference runs on unchanged until then. Returns the cycle the move starts in."""
        if self.reference is None or self.k0 is None:
            raise ValueError("no reference yet: a move can be planned from the first cycle on")
        if not 1 <= joint <= self.nominal.n:
            raise ValueError(f"joint {joint}: expected 1 .. {self.nominal.n}")
        if not (np.isfinite(amplitude_rad) and np.isfinite(duration_s) and duration_s > 0):
            raise ValueError(f"a move needs a finite amplitude and a duration > 0 s, got {amplitude_rad} rad, "
                             f"{duration_s} s")
        k_start = k + int(round(lead_s / self.period_s))
        table, k0 = self._table_for(k_start)
        q_start = table.at(k_start - k0)[0][self.nominal.n:2 * self.nominal.n].copy()
        self._schedule(k_start, k_start, q_start, MoveSpec(joint, amplitude_rad, duration_s, 0.0, duration_s + 0.05))
        return k_start

    def reference_at(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(x_d, tau_d) of cycle k: the present reference, or from its start cycle on a planned one
        (waited for if its planning is not done: the values never depend on timing)."""
        while self._pending and k >= self._pending[0][0]:
            _, self.k0, future = self._pending.pop(0)
            self.reference = future.result()
        return self.reference.at(k - self.k0)

    def wait_planned(self) -> None:
        """Block until every planned move is computed (benchmarks; the cycle never needs to)."""
        for _, _, future in self._pending:
            future.result()

    def _table_for(self, k: int) -> tuple[ReferenceTable, int]:
        """The table (and its k0) that will serve cycle k, without switching to it."""
        table, k0 = self.reference, self.k0
        for k_switch, k0_p, future in self._pending:
            if k >= k_switch:
                table, k0 = future.result(), k0_p
        return table, k0

    def _hold(self, q: np.ndarray) -> ReferenceTable:
        """Rest at q under the same feedforward as a move (a few samples: INVDYN takes derivatives)."""
        still = MoveSpec(self.move.joint, 0.0, 1.0, 1.0, 2.0 * self.period_s)
        return reference_for_move(self.nominal, q, still, self.period_s, self.feedforward)

    def _schedule(self, k_switch: int, k0: int, q_start: np.ndarray, move: MoveSpec) -> None:
        """Plan ``move`` (tens of milliseconds of INVDYN: many cycles) in the planner thread; it
        replaces any planned move that would start at or after it."""
        if move.amplitude_rad == 0.0 or not 1 <= move.joint <= self.nominal.n:
            return
        if self._planner is None:
            self._planner = ThreadPoolExecutor(max_workers=1, thread_name_prefix="move-planner")
        future = self._planner.submit(reference_for_move, self.nominal, q_start, move, self.period_s, self.feedforward)
        self._pending = [p for p in self._pending if p[0] < k_switch] + [(k_switch, k0, future)]

    def step(self, k: int, theta: np.ndarray, tau_j: np.ndarray, acc: np.ndarray | None,
             ddq: np.ndarray | None = None, tau_applied_prev: np.ndarray | None = None) -> CycleResult:
        """Cycle k: estimate x_k from theta_k and the accelerometer (or q''), then the command for k."""
        if self.k0 is None:
            self.start(k, theta)
        if self._native is not None:
            return self._native_step(k, theta, tau_j, acc, ddq, tau_applied_prev)
        n = self.nominal.n
        # what performed work on theta last cycle: the applied torque minus the friction compensation in it
        u_obs = self._u_obs_prev if tau_applied_prev is None else tau_applied_prev - self._tau_f_prev
        est = self.observer.update(theta, u_obs, acc=acc, ddq=ddq)
        x_d, tau_d = self.reference_at(k)
        q_d = x_d[n:2 * n]
        if self.controller is None:
            tau = np.zeros(n)
        else:
            tau = self.controller(ControlInput(est.xi, theta, tau_j, x_d, tau_d, q_d))
        tau_f = self._friction(est.xi)
        self._tau_f_prev = tau_f
        cmd = tau + tau_f
        self._u_obs_prev = tau  # what performs work on theta, per model (1)
        return CycleResult(cmd, est, x_d, q_d)

    def _native_step(self, k: int, theta: np.ndarray, tau_j: np.ndarray, acc: np.ndarray | None,
                     ddq: np.ndarray | None, tau_applied_prev: np.ndarray | None) -> CycleResult:
        """``step`` on the native engine: the reference from Python (a table look-up), then observer
        and controller in one call. A fresh output array per cycle: callers may keep the results."""
        ctrl = self.controller
        if ctrl is not None and ctrl.revision != self._bound_revision:
            self._bind_controller()  # a run-time gain change
        n = self.nominal.n
        x_d, tau_d = self.reference_at(k)
        out = np.empty(8 * n + 2)
        z = self._zeros
        flags = 1
        if tau_applied_prev is None:
            tau_applied_prev, flags = z, 0
        if ddq is not None:
            flags |= 2
        try:
            self._native.step(theta, tau_j, self._acc_zero if acc is None else acc, x_d, tau_d, tau_applied_prev,
                              z if ddq is None else ddq, out, flags)
        except TypeError:  # lists or other array-likes: as float arrays
            args = (theta, tau_j, self._acc_zero if acc is None else acc, x_d, tau_d, tau_applied_prev,
                    z if ddq is None else ddq)
            self._native.step(*(np.ascontiguousarray(a, dtype=float) for a in args), out, flags)
        est = ObserverOutput(out[:4 * n], out[4 * n:5 * n], float(out[8 * n]), bool(out[8 * n + 1]))
        return CycleResult(out[5 * n:6 * n], est, x_d, x_d[n:2 * n])

    _acc_zero = np.zeros(3)

    @property
    def singular_cycles(self) -> int:
        """Cycles in which T_A was near singular (damped solve), of the engine that runs."""
        return self._native.singular_cycles if self._native is not None else self.observer.singular_cycles

    def _friction(self, xi: np.ndarray) -> np.ndarray:
        if not self.friction_comp:
            return np.zeros(self.nominal.n)
        n = self.nominal.n
        x = xi.tolist()
        return self._friction_law(x[2 * n:3 * n], x[:n], x[n:2 * n])
