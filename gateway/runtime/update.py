"""One cycle of estimation and control, without any bus: measurements in, torque out.

The gateway runtime calls ``EstimationControl.step`` once per robot cycle; the tests call it on
the plant directly. Friction: the observer's model (1) assumes motor friction compensated
(De Luca et al. Sec. II), so the torque fed to the observer is the command minus the nominal
friction estimate, and the command carries the compensation (Albu-Schaeffer (6)'s tau_F term).
"""

from __future__ import annotations

import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np
import pinocchio as pin

from plumbing.engines import EngineChoice
from robot_model.description import RobotDescription
from robot_model.dynamics import mass_matrix
from plumbing.sink_worker import HoldOff
from gateway.control.controllers import (
    AlbuSchaefferController, ControlInput, FullStateController, LinearizedJoints, MotorPD, albu_gains_for_bandwidth,
    FrictionCompensation, check_albu_schaeffer_gains, design_gain_schedule, full_state_gains,
    gravity_stiffness_bound, motor_pd_for_bandwidth,
)
from gateway.estimation.fused import estimator_for_layout
from gateway.estimation.stiffness import stiffness_estimator_for_layout
from gateway.estimation.observer import AccelerationObserver, ObserverOutput, initial_state_from_rest
from gateway.control.trajectory import (
    JointLimits, ReferenceTable, elastic_inverse_dynamics, gravity_reference, move_kinematic_violations,
    reference_violations, rest_to_rest, rigid_reference,
)

@dataclass
class _PlannedMove:
    """A move being planned or waiting for its start cycle."""

    k_switch: int
    k0: int
    future: "Future[tuple[ReferenceTable, list[str]]]"
    move: "MoveSpec"
    tag: object = None  # what the requester sent (reported back with the decision)
    decided: bool = False


# (12), the fused estimator of issue 12, or it with the torque-offset state on the link row of (1)
# (fused_link: needs the link model right, gateway/estimation/fused.py), or that with the online
# stiffness estimate as its spring model (fused_k, gateway/estimation/stiffness.py)
OBSERVER_KINDS = ("deluca", "fused", "fused_link", "fused_k")
CONTROLLERS = ("full_state", "motor_pd", "albu_schaeffer", "none")
PLAN_LEAD_S = 0.1  # a move requested at run time starts this long after the request (its planning time)


@dataclass(frozen=True)
class MoveSpec:
    """A rest-to-rest move relative to the start pose: of one joint (1-based) by ``amplitude_rad``,
    or of several at once by ``amplitudes_rad`` (one per joint; then ``joint`` and ``amplitude_rad``
    name the joint that moves most, for reports)."""

    joint: int = 1
    amplitude_rad: float = np.deg2rad(30.0)
    duration_s: float = 1.0
    start_s: float = 0.2
    total_s: float = 3.0
    amplitudes_rad: tuple[float, ...] | None = None

    def delta(self, n: int) -> np.ndarray:
        """The move's change of link position per joint (n joints)."""
        if self.amplitudes_rad is not None:
            return np.asarray(self.amplitudes_rad, dtype=float)[:n].copy()
        out = np.zeros(n)
        if 1 <= self.joint <= n:
            out[self.joint - 1] = self.amplitude_rad
        return out


def move_of(amplitudes_rad: np.ndarray, duration_s: float, start_s: float = 0.0) -> MoveSpec:
    """A multi-joint MoveSpec (total_s: the move and 50 ms of rest after it)."""
    a = np.asarray(amplitudes_rad, dtype=float)
    j = int(np.argmax(np.abs(a)))
    return MoveSpec(j + 1, float(a[j]), duration_s, start_s, start_s + duration_s + 0.05, tuple(a.tolist()))


def joint_limits(nominal: RobotDescription) -> JointLimits:
    return JointLimits(nominal.q_lower_rad, nominal.q_upper_rad, np.asarray(nominal.model.velocityLimit, dtype=float),
                       nominal.torque_limit_nm)


def is_tracking(controller_kind: str, feedforward: str) -> bool:
    """A tracked reference (its velocity and INVDYN torque matter), or a set point a regulator follows."""
    return controller_kind in ("full_state", "motor_pd") and feedforward in ("elastic", "rigid")


def move_violations(nominal: RobotDescription, q_start: np.ndarray, move: MoveSpec, period_s: float,
                    tracking: bool = True, planned: ReferenceTable | None = None,
                    pace: Callable[[], None] | None = None) -> list[str]:
    """Every limit a move breaks (empty: feasible). Tracked moves: positions, velocities and the
    elastic INVDYN torque demand; set points (a regulator's reference): positions and g(q_d).
    ``planned``: the move's table if already planned with the same feedforward as the check needs;
    ``pace``: the planning's yield to the cycle (reference_for_move)."""
    if not np.any(move.delta(nominal.n)):
        return []
    limits = joint_limits(nominal)
    out = move_kinematic_violations(q_start, move.delta(nominal.n), move.duration_s, limits, velocity=tracking)
    if out:
        return out  # no planning for a move already refused
    table = planned if planned is not None else reference_for_move(
        nominal, q_start, move, period_s, "elastic" if tracking else "gravity", pace)
    if pace is not None:
        pace()
    return reference_violations(table, limits, velocity=tracking)


class CycleResult(NamedTuple):
    tau_cmd: np.ndarray
    estimate: ObserverOutput
    x_d: np.ndarray
    q_d: np.ndarray
    acc_flagged: bool = False  # the accelerometer reading was not used this cycle (see model_link_acceleration)


def accelerometer_at_full_scale(acc: np.ndarray, range_mps2: float, lsb_mps2: float) -> bool:
    """A reading at the sensor's full scale on any axis: clipped (the MEMS saturates at +-range).
    (Plain floats: a numpy reduction costs ten times more, in every cycle.)"""
    return max(map(abs, np.asarray(acc, dtype=float).tolist())) >= range_mps2 - 0.5 * lsb_mps2


def model_link_acceleration(model, data, xi: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """q'' from the link row of model (1) at the estimated state, for a cycle without a usable
    accelerometer: M(q) q'' + n(q, q') = K (theta - q) + D (theta' - q') (S neglected: small).
    It replaces y2 of (12) as the damped inverse replaces T_A^+ near a singular T_A: a flagged,
    bounded stand-in, never the clipped reading fed into (11)."""
    n = len(K)
    theta, q, dtheta, dq = xi[:n], xi[n:2 * n], xi[2 * n:3 * n], xi[3 * n:]
    tau_j = K * (theta - q) + D * (dtheta - dq)
    return np.asarray(pin.aba(model, data, q, dq, tau_j)).copy()


FEEDFORWARDS = ("elastic", "rigid", "gravity")


def native_module():
    """gateway._native (built by .ci/setup), or None where it is not built."""
    try:
        from gateway import _native
    except ImportError:
        return None
    if not hasattr(_native, "CycleAssemblerCore"):  # built from older sources than these (the assembler came last)
        return None
    return _native


_ENGINE = EngineChoice("gateway: engine native is not built (gateway._native missing or older than these sources; "
                       "bash .ci/setup builds it): running the python engine")


def resolve_engine(requested: str = "native") -> str:
    """The engine that will run: ``requested``, or python where the native core is not built
    (said once per process, on stderr; plumbing.engines)."""
    return _ENGINE.resolve(requested, lambda: native_module() is not None)


def reference_for_move(nominal: RobotDescription, q_start: np.ndarray, move: MoveSpec, period_s: float,
                       feedforward: str = "elastic", pace: Callable[[], None] | None = None) -> ReferenceTable:
    """The move's reference: elastic INVDYN (for (13)), the rigid-model one (an industrial motor PD),
    or gravity only (Tomei's PD / a regulator following the set point). ``pace``: called every few
    samples while the table is built (the planner thread's wait at the cycle gate; None: no waits)."""
    n = nominal.n
    if pace is not None:  # the blend below is one vectorized stretch of the GIL: an open cycle goes first
        pace()
    t = np.arange(int(round(move.total_s / period_s)) + 1) * period_s - move.start_s
    q_end = q_start + move.delta(n)
    derivs = rest_to_rest(t, move.duration_s, q_start, q_end)
    if feedforward == "rigid":
        return rigid_reference(nominal.model, nominal.B, nominal.K, derivs, period_s, pace)
    if feedforward == "gravity":
        return gravity_reference(nominal.model, nominal.K, derivs, period_s, pace)
    return elastic_inverse_dynamics(nominal.model, nominal.B, nominal.K, nominal.D, nominal.S, derivs, period_s,
                                    pace=pace)


def rest_reference(nominal: RobotDescription, q: np.ndarray, period_s: float) -> ReferenceTable:
    """Rest at q: the static equilibrium each feedforward reduces to when q_d is constant (all its
    derivatives zero): tau_J,d = g(q), theta_d = q + K^-1 g(q) (model (2) at rest; Albu-Schaeffer (17)),
    tau_d = g(q), no velocity. In closed form, one gravity call: INVDYN on a constant trajectory gives the
    same to rounding (tests/unit/test_trajectory_limits.py) after ~1 ms of numpy, in the first estimated cycle."""
    return gravity_reference(nominal.model, nominal.K, [np.asarray(q, dtype=float)[None, :]], period_s)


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
                 feedforward: str | None = None, gain_scheduling: bool = False, observer_kind: str = "deluca",
                 wire_layout: str | None = None, engine: str = "native") -> None:
        from gateway.estimation.observer import default_observer_eigenvalues

        self.engine = resolve_engine(engine)
        self.nominal = nominal
        self.period_s = period_s
        if observer_kind not in OBSERVER_KINDS:
            raise ValueError(f"observer kind {observer_kind!r}: expected one of {OBSERVER_KINDS}")
        self.observer_kind = observer_kind
        if observer_kind == "fused_k":  # fused_link with the online stiffness estimate (gateway/estimation/stiffness.py)
            self.observer = stiffness_estimator_for_layout(nominal, period_s, wire_layout, sigma_min_threshold)
        elif observer_kind != "deluca":  # issue 12: encoder, torque sensor and accelerometer (gateway/estimation/fused.py)
            link = observer_kind == "fused_link"
            self.observer = estimator_for_layout(nominal, period_s, wire_layout, sigma_min_threshold, link, link)
        else:
            self.observer = AccelerationObserver(
                nominal.B, nominal.K, nominal.D, period_s, default_observer_eigenvalues(observer_omega_rad_s),
                nominal.S, nominal.model, nominal.accel_frame_id, sigma_min_threshold)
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
        self._pending: list[_PlannedMove] = []  # in start order
        self._busy_until: int | None = None  # the cycle the last accepted move ends in
        self._decisions: list[tuple[_PlannedMove, str]] = []
        self.plan_wait_s: float | None = None  # how long a cycle may wait for a late plan (None: for ever, offline)
        self.plans_deferred = 0  # cycles a move started late because its plan was not done
        self.reference: ReferenceTable | None = None
        self.k0: int | None = None
        self._u_obs_prev = np.zeros(nominal.n)
        self._tau_f_prev = np.zeros(nominal.n)
        self._friction_law = FrictionCompensation(nominal.friction, nominal.K)
        self._model_data = nominal.model.createData()
        self.acc_flagged_cycles = 0
        # the native cycle runs observer (12) or the fused estimators (issue 12: gateway/native/fused.hpp,
        # fused_k's stiffness estimate included), with the controller, in one call per cycle
        self._fused = observer_kind != "deluca"
        self._native = self._native_cycle() if self.engine == "native" else None
        self._native_xi: np.ndarray | None = None  # the native cycle's last estimate (q'' of a flagged sample)
        self._bound_revision = -1
        self._zeros = np.zeros(nominal.n)

    def _native_cycle(self):
        """The compiled cycle, given the matrices the Python design computed (observer (12)'s exact
        discretization, friction (4)'s parameters); the controller is bound once designed."""
        ob, fr, n = self.observer, self._friction_law, self.nominal.n
        c, a, v, k = (np.array([p[i] for p in fr.params]) for i in range(4))
        # a fused kind: (12)'s matrices unused (zeros), the fused design is bound below
        transition = np.zeros((4 * n, 9 * n)) if self._fused else np.ascontiguousarray(ob._transition)
        g1 = np.zeros((4 * n, n)) if self._fused else np.ascontiguousarray(ob._G1_y2)
        nat = native_module().GatewayCycle(
            self.nominal.model.saveToString(), int(self.nominal.accel_frame_id), n, transition, g1,
            float(ob.sigma_min_threshold), c, a, v, k, float(fr.band), bool(self.friction_comp))
        if self._fused:
            ob.bind_native(nat)  # its counters, K_hat and sums read the native cycle from now on
        return nat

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
        self.reference, self.k0 = rest_reference(self.nominal, q0, self.period_s), k  # rest where it is
        self._schedule(k + int(round(self.move.start_s / self.period_s)), k, q0, self.move)

    def plan_move(self, k: int, joint: int, amplitude_rad: float, duration_s: float,
                  lead_s: float = PLAN_LEAD_S, amplitudes_rad: np.ndarray | None = None, tag: object = None) -> int:
        """A rest-to-rest move of ``joint`` by ``amplitude_rad`` (or of every joint by its entry of
        ``amplitudes_rad``) from where the reference rests; it starts ``lead_s`` from now, and the
        reference runs on unchanged until then. Returns the cycle the move starts in.

        Checked before it is accepted (ValueError naming joint, figure and limit): the end pose
        against the position limits and the blend's peak velocity against the velocity limits now;
        the INVDYN torque demand once planned (off the cycle): a move that asks too much is then
        refused (``take_decisions``, which also reports it accepted, with ``tag``) and never starts. One move at a time: a move requested while
        another is planned or running is refused, never queued behind it or silently replacing it."""
        if self.reference is None or self.k0 is None:
            raise ValueError("no reference yet: a move can be planned from the first cycle on")
        n = self.nominal.n
        if amplitudes_rad is None:
            if not 1 <= joint <= n:
                raise ValueError(f"joint {joint}: expected 1 .. {n}")
            delta = np.zeros(n)
            delta[joint - 1] = amplitude_rad
        else:
            delta = np.asarray(amplitudes_rad, dtype=float)
            if delta.shape != (n,):
                raise ValueError(f"a multi-joint move has one amplitude per joint ({n}), got {len(delta)}")
        if not (np.all(np.isfinite(delta)) and np.isfinite(duration_s) and duration_s > 0):
            raise ValueError(f"a move needs a finite amplitude and a duration > 0 s, got {delta.tolist()} rad, "
                             f"{duration_s} s")
        if self._busy_until is not None and k < self._busy_until:
            raise ValueError(f"busy: the move in progress runs until cycle {self._busy_until} (one move at a time; "
                             f"send this one again after it)")
        k_start = k + int(round(lead_s / self.period_s))
        table, k0 = self._table_for(k_start)
        q_start = table.at(k_start - k0)[0][n:2 * n].copy()
        move = move_of(delta, duration_s)
        refused = move_kinematic_violations(q_start, delta, duration_s, joint_limits(self.nominal),
                                            velocity=is_tracking(self.kind, self.feedforward))
        if refused:
            raise ValueError("; ".join(refused))
        self._schedule(k_start, k_start, q_start, move, tag)
        return k_start

    def take_decisions(self) -> list[tuple[MoveSpec, object, int, str]]:
        """Moves decided since the last call, once planned and checked: (move, tag, start cycle,
        reason refused or ''). A plan done early is decided at once; otherwise at the latest in the
        cycle it would start (a refused one never starts; the reference rests where it is)."""
        for entry in list(self._pending):
            if not entry.decided and entry.future.done():
                self._decide(entry)
        out, self._decisions = self._decisions, []
        return [(e.move, e.tag, e.k_switch, reason) for e, reason in out]

    def _decide(self, entry: _PlannedMove) -> bool:
        """Record the check's outcome once; drop a refused move. True if accepted."""
        refused = entry.future.result()[1]
        if not entry.decided:
            entry.decided = True
            self._decisions.append((entry, "; ".join(refused)))
        if refused:
            if entry in self._pending:
                self._pending.remove(entry)
            self._busy_until = max((self._end_cycle(p.k_switch, p.move) for p in self._pending), default=None)
        return not refused

    def reference_at(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(x_d, tau_d) of cycle k: the present reference, or from its start cycle on a planned one.
        A plan not done by its start cycle is waited for at most ``plan_wait_s`` (0 in real time: the
        cycle never waits for a plan); then the present reference holds and the move starts whole
        in a later cycle (issue 14: a 300 s move held one cycle for 2.4 s)."""
        while self._pending and k >= self._pending[0].k_switch:
            entry = self._pending[0]
            if not entry.future.done():
                try:
                    entry.future.result(timeout=self.plan_wait_s)
                except TimeoutError:
                    entry.k0 += k + 1 - entry.k_switch
                    entry.k_switch = k + 1
                    self.plans_deferred += 1
                    # the move still runs whole, later: busy as long (a request meanwhile is refused as busy,
                    # never planned from this plan's table while the cycle would wait for it, _table_for)
                    self._busy_until = max(self._busy_until or 0, self._end_cycle(entry.k_switch, entry.move))
                    break
            if self._decide(entry):
                self._pending.pop(0)
                self.k0, self.reference = entry.k0, entry.future.result()[0]
        return self.reference.at(k - self.k0)

    def wait_planned(self) -> None:
        """Block until every planned move is computed (benchmarks; the cycle never needs to)."""
        for entry in self._pending:
            entry.future.result()

    def _table_for(self, k: int) -> tuple[ReferenceTable, int]:
        """The table (and its k0) that will serve cycle k, without switching to it."""
        table, k0 = self.reference, self.k0
        for p in self._pending:
            if k >= p.k_switch and not p.future.result()[1]:
                table, k0 = p.future.result()[0], p.k0
        return table, k0

    def _schedule(self, k_switch: int, k0: int, q_start: np.ndarray, move: MoveSpec, tag: object = None) -> None:
        """Plan ``move`` (tens of milliseconds of INVDYN: many cycles) and check it against the
        limits (move_violations) in the planner thread; it starts in cycle k_switch unless refused."""
        if not np.any(move.delta(self.nominal.n)):
            return
        future = self.start_planner().submit(self._plan_checked, q_start, move)
        self._pending.append(_PlannedMove(k_switch, k0, future, move, tag))
        self._busy_until = self._end_cycle(k_switch, move)

    def _end_cycle(self, k_switch: int, move: MoveSpec) -> int:
        """The cycle a move starting in cycle k_switch ends in (the busy window's end)."""
        return k_switch + int(round(move.duration_s / self.period_s))

    def start_planner(self) -> ThreadPoolExecutor:
        """The planner thread, started now if not yet. A real-time gateway starts it before its first cycle:
        started by the first cycle's move, the thread's start-up (and its first hold of the GIL) fell in that
        cycle. Lock-step and offline start it with the first move (no deadline there)."""
        if self._planner is None:
            self._planner = ThreadPoolExecutor(max_workers=1, thread_name_prefix="move-planner")
            self._planner.submit(lambda: None).result()  # its one thread running, waiting for work
        return self._planner

    def _plan_checked(self, q_start: np.ndarray, move: MoveSpec) -> tuple[ReferenceTable, list[str]]:
        """The planner thread's work: it waits at the cycle gate every few samples and between the stages of
        the plan (HoldOff: in real time most of the plan's ~10 ms of Python take the GIL between the cycles;
        lock-step and offline never close the gate, so it never waits there)."""
        pace = HoldOff()
        table = reference_for_move(self.nominal, q_start, move, self.period_s, self.feedforward, pace)
        tracking = is_tracking(self.kind, self.feedforward)
        same = self.feedforward == ("elastic" if tracking else "gravity")
        return table, move_violations(self.nominal, q_start, move, self.period_s, tracking, table if same else None,
                                      pace)

    def step(self, k: int, theta: np.ndarray, tau_j: np.ndarray, acc: np.ndarray | None,
             ddq: np.ndarray | None = None, tau_applied_prev: np.ndarray | None = None,
             acc_faulted: bool = False) -> CycleResult:
        """Cycle k: estimate x_k from theta_k and the accelerometer (or q''), then the command for k.
        ``acc_faulted``: the robot reports the accelerometer saturated (ROBOT_STATUS); then, as for
        a reading at full scale, q'' comes from the model (model_link_acceleration), flagged."""
        if self.k0 is None:
            self.start(k, theta)
        n = self.nominal.n
        spec = self.nominal.accelerometer
        flagged = ddq is None and acc is not None and (
            acc_faulted or accelerometer_at_full_scale(acc, spec.range_mps2, spec.lsb_mps2))
        if flagged:
            self.acc_flagged_cycles += 1
        if self._native is not None and self._fused:  # flagged or absent: encoder and torque alone (flags 4)
            res = self._native_step(k, theta, tau_j, acc, ddq, tau_applied_prev, 4 if (flagged or acc is None) else 0)
            if flagged:
                res = res._replace(estimate=res.estimate._replace(sigma_min=0.0, singular=True), acc_flagged=True)
            return res
        if self._native is not None:
            if self._native_xi is None:
                self._native_xi = self.observer.xi.copy()  # the rest state start() set
            if flagged:  # q'' from the model at the last estimate, as the python engine does below
                ddq = model_link_acceleration(self.nominal.model, self._model_data, self._native_xi,
                                              self.nominal.K, self.nominal.D)
            res = self._native_step(k, theta, tau_j, acc, ddq, tau_applied_prev)
            self._native_xi = res.estimate.xi
            if flagged:
                res = res._replace(estimate=res.estimate._replace(sigma_min=0.0, singular=True), acc_flagged=True)
            return res
        # what performed work on theta last cycle: the applied torque minus the friction compensation in it
        u_obs = self._u_obs_prev if tau_applied_prev is None else tau_applied_prev - self._tau_f_prev
        if self.observer_kind != "deluca":  # fused: flagged, it goes on with encoder and torque alone
            est = self.observer.update(theta, u_obs, tau_j, acc=acc, ddq=ddq, acc_usable=not flagged)
        else:
            if flagged:
                ddq = model_link_acceleration(self.nominal.model, self._model_data, self.observer.xi,
                                              self.nominal.K, self.nominal.D)
            est = self.observer.update(theta, u_obs, acc=acc, ddq=ddq)
        if flagged:
            est = est._replace(sigma_min=0.0, singular=True)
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
        return CycleResult(cmd, est, x_d, q_d, flagged)

    def _native_step(self, k: int, theta: np.ndarray, tau_j: np.ndarray, acc: np.ndarray | None,
                     ddq: np.ndarray | None, tau_applied_prev: np.ndarray | None, extra_flags: int = 0) -> CycleResult:
        """``step`` on the native engine: the reference from Python (a table look-up), then observer
        and controller in one call. A fresh output array per cycle: callers may keep the results."""
        ctrl = self.controller
        if ctrl is not None and ctrl.revision != self._bound_revision:
            self._bind_controller()  # a run-time gain change
        n = self.nominal.n
        x_d, tau_d = self.reference_at(k)
        out = np.empty(8 * n + 2)
        z = self._zeros
        flags = 1 | extra_flags
        if tau_applied_prev is None:
            tau_applied_prev, flags = z, extra_flags
        if ddq is not None:
            flags |= 2
        st = self.stage_times
        t0 = time.perf_counter_ns() if st is not None else 0
        try:
            waits = self._native.step(theta, tau_j, self._acc_zero if acc is None else acc, x_d, tau_d,
                                      tau_applied_prev, z if ddq is None else ddq, out, flags)
        except TypeError:  # lists or other array-likes: as float arrays
            args = (theta, tau_j, self._acc_zero if acc is None else acc, x_d, tau_d, tau_applied_prev,
                    z if ddq is None else ddq)
            waits = self._native.step(*(np.ascontiguousarray(a, dtype=float) for a in args), out, flags)
        if waits:  # fused_k: K_hat moved at this block's end, or an off-cycle re-design is due
            self.observer.native_block_end(waits)  # the re-design (Python), then this cycle's controller
            self._native.finish(out)
        if st is not None:
            st.native_ns = time.perf_counter_ns() - t0
        est = ObserverOutput(out[:4 * n], out[4 * n:5 * n], float(out[8 * n]), bool(out[8 * n + 1]))
        return CycleResult(out[5 * n:6 * n], est, x_d, x_d[n:2 * n])

    _acc_zero = np.zeros(3)
    stage_times = None  # a gateway.runtime.stages.StageTimes while the gateway times its stages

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
