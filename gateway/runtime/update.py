"""One cycle of estimation and control, without any bus: measurements in, torque out.

The gateway runtime calls ``EstimationControl.step`` once per robot cycle; the tests call it on
the plant directly. Friction: the observer's model (1) assumes motor friction compensated
(De Luca et al. Sec. II), so the torque fed to the observer is the command minus the nominal
friction estimate, and the command carries the compensation (Albu-Schaeffer (6)'s tau_F term).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from gateway.control.controllers import AlbuSchaefferController, ControlInput, FrictionCompensation
from gateway.control.design import ControllerSettings, build_controller
from gateway.control.moves import FEEDFORWARDS, PLAN_LEAD_S, MoveSpec
from gateway.control.planner import MovePlanner
from gateway.control.trajectory import ReferenceTable
from gateway.engine import CycleFlag, StepStop, cycle_output_layout, native_module, resolve_engine
from gateway.estimation.observer import ObserverOutput, initial_state_from_rest
from gateway.estimation.registry import Cycle, ObserverSettings, make_observer
from robot_model.description import RobotDescription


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


# CycleFlag and StepStop as plain ints on the cycle's path: an IntFlag operation is a Python-level call
_APPLIED_TORQUE, _DDQ_GIVEN, _NO_ACCELEROMETER = (int(f) for f in (CycleFlag.APPLIED_TORQUE, CycleFlag.DDQ_GIVEN,
                                                                   CycleFlag.NO_ACCELEROMETER))
_DONE = int(StepStop.DONE)


@dataclass(frozen=True)
class EstimationSettings:
    """What one cycle's estimation and control is built from: the loop's period, the observer and
    controller blocks of the gateway config, the configured move (None: rest), the wire (its
    quantization sets the fused kinds' noise figures) and the engine."""

    period_s: float
    controller: ControllerSettings = ControllerSettings()
    observer: ObserverSettings = ObserverSettings()
    move: MoveSpec | None = None
    wire_layout: str | None = None
    engine: str = "native"


class EstimationControl:
    """Observer (12) (or a fused kind) + one controller + the reference of the active move."""

    def __init__(self, nominal: RobotDescription, settings: EstimationSettings) -> None:
        s, ctl = settings, settings.controller
        self.settings = settings
        self.engine = resolve_engine(s.engine)
        self.nominal = nominal
        self.period_s = s.period_s
        self.observer_kind = s.observer.kind
        self.observer = make_observer(nominal, s.observer, Cycle(s.period_s, s.wire_layout))
        self.kind = ctl.kind
        self.bandwidth = ctl.bandwidth_rad_s
        self.torque_source = ctl.torque_source
        self.gains = ctl.gains
        self.friction_comp = ctl.friction_compensation
        self.gain_scheduling = ctl.gain_scheduling
        self.move = s.move or MoveSpec(amplitude_rad=0.0)
        # the motor-only PD knows no elasticity beyond static deflection (an industrial controller);
        # full-state control (13) gets De Luca's elastic INVDYN
        self.feedforward = ctl.feedforward or ("rigid" if ctl.kind == "motor_pd" else "elastic")
        if self.feedforward not in FEEDFORWARDS:
            raise ValueError(f"feedforward {self.feedforward!r}: expected one of {FEEDFORWARDS}")
        self.controller = None
        self._designed = False
        self.planner = MovePlanner(nominal, s.period_s, ctl.kind, self.feedforward)
        self._u_obs_prev = np.zeros(nominal.n)
        self._tau_f_prev = np.zeros(nominal.n)
        self._friction_law = FrictionCompensation(nominal.friction, nominal.K)
        self._model_data = nominal.model.createData()
        self.acc_flagged_cycles = 0
        # the native cycle runs observer (12) or the fused estimators (gateway/native/fused.hpp,
        # fused_k's stiffness estimate included), with the controller, in one call per cycle
        self._fused = self.observer_kind != "deluca"
        self._native = self._native_cycle() if self.engine == "native" else None
        self._native_xi: np.ndarray | None = None  # the native cycle's last estimate (q'' of a flagged sample)
        self._bound_revision = -1
        self._zeros = np.zeros(nominal.n)
        self._layout = cycle_output_layout(nominal.n)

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
        self.planner.rest(k, q0)  # rest where it is
        self.planner.schedule(k + int(round(self.move.start_s / self.period_s)), k, q0, self.move)

    # the reference and the moves: the planner's (gateway.control.planner)
    def plan_move(self, k: int, joint: int, amplitude_rad: float, duration_s: float,
                  lead_s: float = PLAN_LEAD_S, amplitudes_rad: np.ndarray | None = None, tag: object = None) -> int:
        """A rest-to-rest move from where the reference rests (MovePlanner.plan_move)."""
        return self.planner.plan_move(k, joint, amplitude_rad, duration_s, lead_s, amplitudes_rad, tag)

    def take_decisions(self) -> list[tuple[MoveSpec, object, int, str]]:
        return self.planner.take_decisions()

    def reference_at(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        return self.planner.reference_at(k)

    def wait_planned(self) -> None:
        self.planner.wait_planned()

    def start_planner(self):
        return self.planner.start_planner()

    @property
    def reference(self) -> ReferenceTable | None:
        return self.planner.reference

    @property
    def k0(self) -> int | None:
        return self.planner.k0

    @property
    def plans_deferred(self) -> int:
        return self.planner.plans_deferred

    @property
    def plan_wait_s(self) -> float | None:
        return self.planner.plan_wait_s

    @plan_wait_s.setter
    def plan_wait_s(self, value: float | None) -> None:
        self.planner.plan_wait_s = value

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
            res = self._native_step(k, theta, tau_j, acc, ddq, tau_applied_prev,
                                    _NO_ACCELEROMETER if (flagged or acc is None) else 0)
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
                     ddq: np.ndarray | None, tau_applied_prev: np.ndarray | None,
                     extra_flags: int = 0) -> CycleResult:
        """``step`` on the native engine: the reference from Python (a table look-up), then observer
        and controller in one call. A fresh output array per cycle: callers may keep the results."""
        ctrl = self.controller
        if ctrl is not None and ctrl.revision != self._bound_revision:
            self._bind_controller()  # a run-time gain change
        n = self.nominal.n
        x_d, tau_d = self.reference_at(k)
        lay = self._layout
        out = np.empty(lay.size)
        z = self._zeros
        flags = _APPLIED_TORQUE | extra_flags
        if tau_applied_prev is None:
            tau_applied_prev, flags = z, extra_flags
        if ddq is not None:
            flags |= _DDQ_GIVEN
        st = self.stage_times
        t0 = time.perf_counter_ns() if st is not None else 0
        try:
            waits = self._native.step(theta, tau_j, self._acc_zero if acc is None else acc, x_d, tau_d,
                                      tau_applied_prev, z if ddq is None else ddq, out, flags)
        except TypeError:  # lists or other array-likes: as float arrays
            args = (theta, tau_j, self._acc_zero if acc is None else acc, x_d, tau_d, tau_applied_prev,
                    z if ddq is None else ddq)
            waits = self._native.step(*(np.ascontiguousarray(a, dtype=float) for a in args), out, flags)
        if waits != _DONE:  # fused_k: K_hat moved at this block's end, or an off-cycle re-design is due
            self.observer.native_block_end(waits)  # the re-design (Python), then this cycle's controller
            self._native.finish(out)
        if st is not None:
            st.native_ns = time.perf_counter_ns() - t0
        est = ObserverOutput(out[lay.xi], out[lay.ddq], float(out[lay.sigma_min]), bool(out[lay.singular]))
        return CycleResult(out[lay.tau_cmd], est, x_d, x_d[n:2 * n])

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
