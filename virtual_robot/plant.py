"""Elastic-joint plant: De Luca et al. (1) and the coupled model (2) with constant S.

    M(q) q'' + S theta'' + C(q, q') q' + g(q) = tau_J                    (link)
    S^T q'' + B theta'' + tau_J = tau_m - tau_F                           (motor)
    tau_J = K (theta - q) + D (theta' - q')                               (transmission)

(De Luca writes D(q' - theta') + K(q - theta) on the link side: the same thing.) Link-side
friction d(q, q') is zero; motor friction tau_F follows Albu-Schaeffer (4) with a Stribeck term.
Links come from Pinocchio (ABA/CRBA/RNEA); integration is classical RK4 at a fixed substep with
motor torque held over each cycle (zero-order hold, as a drive applies it) and friction (4) treated
as events (docs/plant.md; ``friction_scheme="held"`` holds friction over each substep instead).

The integrator's design (why 2 substeps, friction as events: reversals and break-aways located
inside a substep, a stuck motor held exactly) and the alternatives weighed: docs/plant.md; its
accuracy against a 32-substep reference: tests/benchmarks/bench_plant_accuracy.py.

Two engines run the same cycle: ``native`` (virtual_robot/native/plant_kernel.cpp, one C++ call
per cycle with the GIL released, the default) and ``python`` (this file, the readable reference the
native engine is tested against: tests/parity/test_native_plant_parity.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

import numpy as np
import pinocchio as pin

from plumbing.engines import EngineChoice
from robot_model.description import RobotDescription
from robot_model.dynamics import link_position_at_rest, mass_matrix, motor_position_at_rest
from virtual_robot.friction import first_zero_crossing, friction_torque, sliding_friction

# Pinocchio's ABA with the spatial quantities in the world frame: the same recursion as LOCAL (the
# default) to rounding, and cheaper on these 3- and 6-joint chains (tests/benchmarks/bench_plant.py). Both engines use it, so
# they run the same algorithm; gateway/native/fused.hpp does the same.
ABA_CONVENTION = pin.Convention.WORLD

_native_module: ModuleType | None = None


def native_module() -> ModuleType | None:
    """The compiled plant kernels (virtual_robot._native), or None where they were not built."""
    global _native_module
    if _native_module is None:
        try:
            from virtual_robot import _native  # type: ignore[attr-defined]
        except ImportError:
            return None
        _native_module = _native
    return _native_module


_ENGINE = EngineChoice("virtual robot: the native plant engine (virtual_robot._native) is not built; "
                       "running engine: python (run `bash .ci/setup` to build it)")


def resolve_engine(engine: str) -> str:
    """The engine that will run: ``native`` falls back to ``python`` where the extension is not
    built, with one line on stderr (once per process) saying so (plumbing.engines)."""
    return _ENGINE.resolve(engine, lambda: native_module() is not None)


@dataclass
class PlantState:
    """Continuous state of the elastic-joint robot (link side, SI)."""

    q: np.ndarray  # link positions, rad
    theta: np.ndarray  # motor positions reflected through the gear, rad
    dq: np.ndarray
    dtheta: np.ndarray
    t_s: float = 0.0

    def copy(self) -> "PlantState":
        return PlantState(self.q.copy(), self.theta.copy(), self.dq.copy(), self.dtheta.copy(), self.t_s)

    def vector(self) -> np.ndarray:
        return np.concatenate([self.q, self.theta, self.dq, self.dtheta])


def joint_torque(K: np.ndarray, D: np.ndarray, q: np.ndarray, theta: np.ndarray, dq: np.ndarray,
                 dtheta: np.ndarray) -> np.ndarray:
    """Transmitted elastic torque tau_J = K (theta - q) + D (theta' - q'), De Luca (1)."""
    return K * (theta - q) + D * (dtheta - dq)


def stiffest_mode_rad_s(desc: RobotDescription, samples: int = 200, seed: int = 0) -> float:
    """Largest |lambda| (rad/s) of De Luca (2) linearized with its damping, over sampled poses.

    x = (q, theta, q', theta'), A = [[0, I], [-M_f^-1 K_f, -M_f^-1 D_f]] (virtual_robot.modes for M_f,
    K_f; D_f is D in K's pattern). RK4 is stable for |lambda| h up to 2.78 on the real axis and 2.83
    on the imaginary one: this number over the substep rate says how far the integrator is from it.
    """
    from virtual_robot.modes import linearized_matrices  # modes needs nothing of the plant

    n = desc.n
    D = np.diag(desc.D)
    Df = np.block([[D, -D], [-D, D]])
    rng = np.random.default_rng(seed)
    poses = [desc.q_initial_rad, *rng.uniform(desc.q_lower_rad, desc.q_upper_rad, size=(samples, n))]
    worst = 0.0
    for q in poses:
        Mf, Kf = linearized_matrices(desc, q)
        A = np.block([[np.zeros((2 * n, 2 * n)), np.eye(2 * n)],
                      [-np.linalg.solve(Mf, Kf), -np.linalg.solve(Mf, Df)]])
        worst = max(worst, float(np.max(np.abs(np.linalg.eigvals(A)))))
    return worst


def static_link_position(desc: RobotDescription, theta: np.ndarray, q_guess: np.ndarray | None = None,
                         tol: float = 1e-12, max_iter: int = 100) -> np.ndarray:
    """Link position at rest for motor position theta: q = theta - K^-1 g(q) (Albu-Schaeffer (17);
    robot_model.dynamics.link_position_at_rest on the description's model and K)."""
    return link_position_at_rest(desc.model, desc.K, theta, q_guess, tol, max_iter)


def rest_state(desc: RobotDescription, q: np.ndarray) -> PlantState:
    """The equilibrium with link position q: theta = q + K^-1 g(q) (Albu-Schaeffer (17))."""
    theta = motor_position_at_rest(desc.model, desc.K, q)
    z = np.zeros(desc.n)
    return PlantState(q.copy(), theta, z.copy(), z.copy())


FRICTION_SCHEMES = ("events", "held")
MAX_EVENTS_PER_SUBSTEP_PER_JOINT = 2  # reversals + break-aways located per substep (then the step is taken whole)


@dataclass
class ElasticJointPlant:
    """Integrates the elastic-joint robot; ``desc`` holds the true parameters."""

    desc: RobotDescription
    cycle_hz: float = 1000.0
    substeps: int = 2
    gravity: bool = True
    friction_enabled: bool = True
    engine: str = "native"  # "native" | "python"; native falls back to python where not built
    friction_scheme: str = "events"  # "events" (see "Substeps") | "held" (friction held per substep, main's)
    state: PlantState = field(init=False)
    _data: pin.Data = field(init=False, repr=False)
    _aba_model: pin.Model | None = field(init=False, repr=False)
    _kernel: Any = field(init=False, repr=False, default=None)

    def __post_init__(self) -> None:
        if self.friction_scheme not in FRICTION_SCHEMES:
            raise ValueError(f"friction_scheme: expected one of {FRICTION_SCHEMES}, got {self.friction_scheme!r}")
        self.engine = resolve_engine(self.engine)
        self.model = self.desc.model.copy()
        if not self.gravity:
            self.model.gravity.linear = np.zeros(3)
        self._data = self.model.createData()
        self.Binv = 1.0 / self.desc.B
        SBS = self.desc.S @ np.diag(self.Binv) @ self.desc.S.T
        self._coupled = bool(np.any(self.desc.S))
        # S B^-1 S^T diagonal (no two rows of S share a column; the KR15/2's single (2,3) entry):
        # the Schur complement M - S B^-1 S^T is M with a diagonal "armature", so ABA solves it in O(n).
        self._SB = self.desc.S * self.Binv  # S B^-1 (B diagonal)
        # tau_J = K (theta - q) + D (theta' - q') as one row block acting on x = (q, theta, q', theta')
        Kd, Dd = np.diag(self.desc.K), np.diag(self.desc.D)
        self._Kx = np.hstack([-Kd, Kd, -Dd, Dd])
        if not self._coupled:
            self._aba_data = self._data
        if np.allclose(SBS, np.diag(np.diag(SBS))):
            self._aba_model = self.model.copy() if self._coupled else self.model
            if self._coupled:
                self._aba_model.armature = self.model.armature - np.diag(SBS)
            self._aba_data = self._aba_model.createData()
        else:
            self._aba_model = None
        self._base_armature = self.model.armature.copy()
        self._free_key = (True,) * self.desc.n  # the free motors the ABA model's armature is set for
        self.state = rest_state(self.desc, self.desc.q_initial_rad) if self.gravity else PlantState(
            self.desc.q_initial_rad.copy(), self.desc.q_initial_rad.copy(), np.zeros(self.desc.n), np.zeros(self.desc.n))
        self.tau_f = np.zeros(self.desc.n)
        self.tau_m_applied = np.zeros(self.desc.n)
        self.ddq = np.zeros(self.desc.n)
        self.ddtheta = np.zeros(self.desc.n)
        if self.engine == "native":
            self._kernel = self._make_kernel()
            n = self.desc.n
            self._out_size = 8 * n
            self._out_slices = tuple(slice(i * n, (i + 1) * n) for i in range(8))
        self._out: np.ndarray | None = None  # the native engine's last cycle output, and its views
        self._out_views: tuple[np.ndarray, ...] | None = None
        self._cycle_s = 1.0 / self.cycle_hz

    def _make_kernel(self) -> Any:
        d, fr = self.desc, self.desc.friction
        f64 = lambda a: np.ascontiguousarray(a, dtype=float)  # noqa: E731
        return native_module().PlantKernel(  # type: ignore[union-attr]
            d.model.saveToString(), f64(d.B), f64(d.K), f64(d.D), f64(d.S), f64(d.torque_limit_nm),
            f64(fr.coulomb_nm), f64(fr.torque_coeff), f64(fr.viscous_nms_per_rad), f64(fr.stiction_nm),
            f64(fr.stribeck_velocity_rad_s), float(self.cycle_hz), int(self.substeps), bool(self.gravity),
            bool(self.friction_enabled), self.friction_scheme == "events")

    @property
    def h_s(self) -> float:
        return 1.0 / (self.cycle_hz * self.substeps)

    def accelerations(self, q: np.ndarray, theta: np.ndarray, dq: np.ndarray, dtheta: np.ndarray,
                      tau_motor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(q'', theta'') of De Luca (2) (of (1) when S = 0); tau_motor = tau_m - tau_F."""
        d = self.desc
        tau_j = d.K * (theta - q) + d.D * (dtheta - dq)
        r_m = tau_motor - tau_j
        if not self._coupled:
            ddq = pin.aba(self.model, self._data, q, dq, tau_j, ABA_CONVENTION)
            return ddq, r_m * self.Binv
        if self._aba_model is not None:
            # (M - S B^-1 S^T) q'' = tau_J - n(q, q') - S B^-1 r_m
            self._set_armature(np.ones(d.n, dtype=bool))
            ddq = pin.aba(self._aba_model, self._aba_data, q, dq, tau_j - self._SB @ r_m, ABA_CONVENTION)
        else:
            M = mass_matrix(self.model, self._data, q)
            nle = pin.nonLinearEffects(self.model, self._data, q, dq)
            ddq = np.linalg.solve(M - self._SB @ d.S.T, tau_j - nle - self._SB @ r_m)
        return ddq, self.Binv * (r_m - d.S.T @ ddq)

    def step_cycle(self, tau_m_nm: np.ndarray) -> PlantState:
        """Advance one control cycle with motor torque tau_m (saturated at the torque limit). A torque
        that is not finite is refused (ValueError, state unchanged): NaN never passes the stiction
        comparison of (4), so it would hold a stuck motor for ever and turn a moving one's state NaN."""
        if self._kernel is not None:
            return self._step_cycle_native(tau_m_nm)
        d = self.desc
        bad = [i + 1 for i, v in enumerate(np.asarray(tau_m_nm, dtype=float).tolist()) if not math.isfinite(v)]
        if bad:
            raise ValueError(f"plant: motor torque command of joint {bad[0]} is not finite; the plant refuses it "
                             f"(state unchanged)")
        tau_m = np.clip(tau_m_nm, -d.torque_limit_nm, d.torque_limit_nm)
        self.tau_m_applied = tau_m
        s = self.state
        h = self.h_s
        n = d.n
        x = np.concatenate([s.q, s.theta, s.dq, s.dtheta])
        if self.friction_scheme == "events":
            breakaway = np.zeros(n)
            for _ in range(self.substeps):
                x = self._substep_events(x, h, tau_m, breakaway)
            s.q, s.theta, s.dq, s.dtheta = x[:n].copy(), x[n:2 * n].copy(), x[2 * n:3 * n].copy(), x[3 * n:].copy()
            s.t_s += 1.0 / self.cycle_hz
            free, direction, k1, tau_c = self._contact(x, tau_m, np.zeros(n))
            self.ddq, self.ddtheta = k1[2 * n:3 * n].copy(), k1[3 * n:].copy()
            tau_j = self._Kx @ x
            if self.friction_enabled:
                self.tau_f = np.where(free, sliding_friction(d.friction, x[3 * n:], tau_j, direction), tau_c)
            else:
                self.tau_f = np.zeros(n)
            return s
        for _ in range(self.substeps):
            if self.friction_enabled:
                tau_j = self._Kx @ x
                self.tau_f = friction_torque(d.friction, x[3 * n:], tau_j, tau_m - tau_j, d.B, h)
            x = self._rk4(x, h, tau_m - self.tau_f)
        s.q, s.theta, s.dq, s.dtheta = x[:n].copy(), x[n:2 * n].copy(), x[2 * n:3 * n].copy(), x[3 * n:].copy()
        s.t_s += 1.0 / self.cycle_hz
        self.ddq, self.ddtheta = self.accelerations(s.q, s.theta, s.dq, s.dtheta, tau_m - self.tau_f)
        return s

    def _step_cycle_native(self, tau_m_nm: np.ndarray) -> PlantState:
        """step_cycle in one C++ call (GIL released). As in the Python engine the state, q'', theta'',
        tau_F and the applied torque are fresh arrays after each cycle (nobody's old reference moves)."""
        s = self.state
        out = np.empty(self._out_size)
        prev = self.cycle_buffer(state_only=True)
        try:
            if prev is not None:  # the state is still the last cycle's views (written in place or not)
                self._kernel.step_state(prev, tau_m_nm, out)
            else:  # the state as it is now, set from outside, read in place by the kernel
                self._kernel.step_cycle(s.q, s.theta, s.dq, s.dtheta, tau_m_nm, out)
        except TypeError:  # not contiguous float64 (a list, ints, a strided view): convert and retry
            inputs = (s.q, s.theta, s.dq, s.dtheta, tau_m_nm)
            self._kernel.step_cycle(*(np.ascontiguousarray(a, dtype=float) for a in inputs), out)
        q, th, dq, dth, ddq, ddth, tf, tm = self._out_slices  # views of one fresh buffer (slicing: no copies)
        s.q, s.theta, s.dq, s.dtheta = out[q], out[th], out[dq], out[dth]
        self.ddq, self.ddtheta, self.tau_f, self.tau_m_applied = out[ddq], out[ddth], out[tf], out[tm]
        self._out, self._out_views = out, (s.q, s.theta, s.dq, s.dtheta, self.ddq, self.tau_m_applied)
        s.t_s += self._cycle_s
        return s

    def cycle_buffer(self, state_only: bool = False) -> np.ndarray | None:
        """The native engine's last cycle output (q, theta, q', theta', q'', theta'', tau_F, tau_m; 8n)
        while the state, q'' and the applied torque are still its views (``state_only``: the state's
        four), else None (python engine, before the first cycle, or an array replaced from outside).
        Values written into those views in place are in it, as they are views: the kernels may read
        this one array instead of one per quantity (fewer arrays crossing into C++ per call)."""
        v = self._out_views
        if v is None:
            return None
        s = self.state
        if s.q is not v[0] or s.theta is not v[1] or s.dq is not v[2] or s.dtheta is not v[3]:
            return None
        if not state_only and (self.ddq is not v[4] or self.tau_m_applied is not v[5]):
            return None
        return self._out

    # --- the event scheme (plant docstring, "Substeps") ---

    def _derivative(self, x: np.ndarray, tau_m: np.ndarray, free: np.ndarray,
                    direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x' of De Luca (2) ((1) when S = 0) with sliding friction (4) in ``direction`` on the free
        motors and the stuck motors held (theta'' = 0), and the torque that holds each stuck motor.

        A stuck motor j drops out of the motor equation: its column of S no longer carries theta_j'',
        so the Schur complement is M - S_F B^-1 S_F^T (S_F: S with the stuck columns zeroed), still
        diagonal for the KR15/2, so ABA with the armature of the free set solves it. The holding torque
        is what friction must supply for theta_j'' = 0: tau_m - tau_J - (S^T q'')_j (the stiction test).
        """
        d, n = self.desc, self.desc.n
        tau_j = self._Kx @ x
        q, dq, dth = x[:n], x[2 * n:3 * n], x[3 * n:]
        tau_f = sliding_friction(d.friction, dth, tau_j, direction) if self.friction_enabled else 0.0
        r_m = np.where(free, tau_m - tau_f - tau_j, 0.0)  # B theta'' + S^T q'' of the free motors
        k = np.empty(4 * n)
        k[:2 * n] = x[2 * n:]
        if not self._coupled:
            ddq = pin.aba(self.model, self._data, q, dq, tau_j, ABA_CONVENTION)
            k[2 * n:3 * n] = ddq
            k[3 * n:] = self.Binv * r_m
            return k, tau_m - tau_j
        SB_f = self._SB * free  # S B^-1 with the stuck motors' columns zeroed
        if self._aba_model is not None:
            self._set_armature(free)
            ddq = pin.aba(self._aba_model, self._aba_data, q, dq, tau_j - SB_f @ r_m, ABA_CONVENTION)
        else:
            M = mass_matrix(self.model, self._data, q)
            nle = pin.nonLinearEffects(self.model, self._data, q, dq)
            ddq = np.linalg.solve(M - SB_f @ d.S.T, tau_j - nle - SB_f @ r_m)
        s_ddq = d.S.T @ ddq
        k[2 * n:3 * n] = ddq
        k[3 * n:] = np.where(free, self.Binv * (r_m - s_ddq), 0.0)
        return k, tau_m - tau_j - s_ddq

    def _set_armature(self, free: np.ndarray) -> None:
        """The ABA model's armature for the free motors: M's minus diag(S_F B^-1 S_F^T)."""
        key = tuple(bool(f) for f in free)
        if key != self._free_key:
            self._aba_model.armature = self._base_armature - np.sum(self._SB * free * self.desc.S, axis=1)
            self._free_key = key

    def _contact(self, x: np.ndarray, tau_m: np.ndarray,
                 breakaway: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Stick/slip decision of (4) at x: (free mask, direction of sliding, x' there, holding torque).

        A motor at rest (theta' = 0 exactly, which only a located reversal or a stuck phase produces)
        sticks while its holding torque stays within the stiction limit tau_S + mu |tau_J|, else it
        slides away in the direction of that torque; ``breakaway`` (+1 / -1, 0 = none) marks motors
        whose break-away event was located in this cycle. Moving motors slide in sign(theta').
        """
        n = self.desc.n
        dth = x[3 * n:]
        direction = np.where(breakaway != 0.0, breakaway, np.sign(dth))
        free = np.ones(n, dtype=bool)
        if self.friction_enabled:
            free = (dth != 0.0) | (breakaway != 0.0)
        k, tau_c = self._derivative(x, tau_m, free, direction)
        fr = self.desc.friction
        for _ in range(n):  # release the stuck motors whose holding torque exceeds the limit
            if free.all():
                break
            limit = fr.stiction_nm + fr.torque_coeff * np.abs(self._Kx @ x)
            over = ~free & (np.abs(tau_c) > limit)
            if not over.any():
                break
            free = free | over
            direction = np.where(over, np.sign(tau_c), direction)
            k, tau_c = self._derivative(x, tau_m, free, direction)
        return free, direction, k, tau_c

    def _rk4_stages(self, x: np.ndarray, h: float, k1: np.ndarray, tau_m: np.ndarray, free: np.ndarray,
                    direction: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Classical RK4 of the event scheme from x' = k1 at x: (x after h, the last stage's point
        x + h k3 and holding torque there: the end-of-step estimate the break-away test uses)."""
        k2, _ = self._derivative(x + 0.5 * h * k1, tau_m, free, direction)
        k3, _ = self._derivative(x + 0.5 * h * k2, tau_m, free, direction)
        k4, tau_c4 = self._derivative(x + h * k3, tau_m, free, direction)
        return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4), x + h * k3, tau_c4

    def _substep_events(self, x: np.ndarray, h: float, tau_m: np.ndarray, breakaway: np.ndarray) -> np.ndarray:
        """One substep of the event scheme: RK4 with sliding friction in every stage, split at the
        first located event (a free motor's theta' reversing, a stuck motor's holding torque reaching
        the stiction limit), the stick/slip decision of (4) taken at the event (``_contact``)."""
        n, fr = self.desc.n, self.desc.friction
        remaining = h
        for _ in range(MAX_EVENTS_PER_SUBSTEP_PER_JOINT * n):
            breakaway[x[3 * n:] != 0.0] = 0.0  # a break-away is over once the motor moves
            free, direction, k1, tau_c0 = self._contact(x, tau_m, breakaway)
            x_end, x4, tau_c4 = self._rk4_stages(x, remaining, k1, tau_m, free, direction)
            if not self.friction_enabled:
                return x_end
            t_event, joint, kind, breakaway_sign = remaining, -1, 0, 0.0
            v0, v1 = x[3 * n:], x_end[3 * n:]
            for j in np.nonzero(free & (direction * v1 < 0.0))[0]:  # reversal: theta' changed sign
                t = first_zero_crossing(float(v0[j]), float(k1[3 * n + j]), float(v1[j]), remaining)
                if t < t_event:
                    t_event, joint, kind = t, int(j), 1
            if not free.all():  # break-away: the holding torque at the last stage over the limit
                e0 = np.abs(tau_c0) - (fr.stiction_nm + fr.torque_coeff * np.abs(self._Kx @ x))
                e1 = np.abs(tau_c4) - (fr.stiction_nm + fr.torque_coeff * np.abs(self._Kx @ x4))
                for j in np.nonzero(~free & (e1 > 0.0))[0]:
                    t = remaining * float(-e0[j] / (e1[j] - e0[j]))  # linear in the holding torque
                    if t < t_event:
                        t_event, joint, kind = t, int(j), 2
                        breakaway_sign = float(np.sign(tau_c4[j]))
            if joint < 0 or not t_event < remaining:
                return x_end
            x, _, _ = self._rk4_stages(x, t_event, k1, tau_m, free, direction)
            if kind == 1:
                x[3 * n + joint] = 0.0  # at the reversal: theta' = 0, (4) decides at the next start
            else:
                breakaway[joint] = breakaway_sign
            remaining -= t_event
        free, direction, k1, _ = self._contact(x, tau_m, breakaway)
        return self._rk4_stages(x, remaining, k1, tau_m, free, direction)[0]

    def _rk4(self, x: np.ndarray, h: float, tau_motor: np.ndarray) -> np.ndarray:
        """Classical RK4 on x = (q, theta, q', theta') with tau_motor held (zero-order hold)."""
        n = self.desc.n
        if self._coupled and self._aba_model is None:
            return self._rk4_generic(x, h, tau_motor)
        Kx, Binv, SB, ST = self._Kx, self.Binv, self._SB, self.desc.S.T
        b_m = Binv * tau_motor
        c = SB @ tau_motor
        coupled, model, data = self._coupled, self._aba_model or self.model, self._aba_data
        k = np.empty((4, 4 * n))
        xs = x
        for i, a in enumerate((0.5 * h, 0.5 * h, h, 0.0)):
            tau_j = Kx @ xs
            ki = k[i]
            ki[: 2 * n] = xs[2 * n:]
            if coupled:
                # (M - S B^-1 S^T) q'' = (I + S B^-1) tau_J - S B^-1 tau_motor - n(q, q')
                ddq = pin.aba(model, data, xs[:n], xs[2 * n:3 * n], tau_j + SB @ tau_j - c, ABA_CONVENTION)
                ki[2 * n:3 * n] = ddq
                ki[3 * n:] = b_m - Binv * tau_j - Binv * (ST @ ddq)
            else:
                ki[2 * n:3 * n] = pin.aba(model, data, xs[:n], xs[2 * n:3 * n], tau_j, ABA_CONVENTION)
                ki[3 * n:] = b_m - Binv * tau_j
            if a:
                xs = x + a * ki
        return x + (h / 6.0) * (k[0] + 2.0 * k[1] + 2.0 * k[2] + k[3])

    def energy(self, state: PlantState | None = None) -> float:
        """Total energy: link and motor kinetic (with the S coupling), spring, gravity (J)."""
        s = state or self.state
        d = self.desc
        M = mass_matrix(self.model, self._data, s.q)
        kin = 0.5 * s.dq @ M @ s.dq + 0.5 * s.dtheta @ (d.B * s.dtheta) + s.dq @ d.S @ s.dtheta
        spring = 0.5 * (s.theta - s.q) @ (d.K * (s.theta - s.q))
        return float(kin + spring + pin.computePotentialEnergy(self.model, self._data, s.q))

    def _rk4_generic(self, x: np.ndarray, h: float, tau_motor: np.ndarray) -> np.ndarray:
        """RK4 through the dense solve, for an S whose S B^-1 S^T is not diagonal."""
        n = self.desc.n

        def f(z: np.ndarray) -> np.ndarray:
            ddq, ddth = self.accelerations(z[:n], z[n:2 * n], z[2 * n:3 * n], z[3 * n:], tau_motor)
            return np.concatenate([z[2 * n:], ddq, ddth])

        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
