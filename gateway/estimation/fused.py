"""The fused estimators: encoder, joint-torque sensor and accelerometer in one Kalman filter.

Beyond the seeds (docs/estimators.md section 3). De Luca et al.'s observer (12) uses theta and q''
only; the rig also measures the transmitted torque tau_J = K (theta - q) + D (theta' - q') of
[DL] (1), with a constant sensor offset o. The model, its discretization and the gains are in
fused_design.py: per joint z = (theta, q, theta', q', d, b, o) with a motor-side disturbance d, the
bias b of the q'' input and the offset o, the outputs y1 = theta, y2 = tau_J + o and, where q'' is
measured, the link row of [DL] (1)/(2) as a measurement of the offset:

    y3 = tau_J,meas - (M(q) (a - b) + c(q, q') + g(q) + S theta'') - M0 b = o - M0 b

(the rigid link model from Pinocchio, RNEA at the prior's q, q', b; M0 = M(q_initial) keeps the
design linear and time invariant). One cycle, per the equations:

    q, q', d, b, o of the prediction with a_k = a_(k-1)      (where T_A, W_A of (10) are evaluated)
    a_k from [DL] (11), or from the link row of [DL] (1) driven by the measured torque
    z-_k = Phi z_(k-1) + Gu u_(k-1) + G0 a_(k-1) + G1 a_k      prediction (ZOH on u, FOH on a)
    z_k  = z-_k + L (y_k - H z-_k)                             correction, L of the cycle's mode

What is observable (tests/unit/test_fused.py checks the ranks, PBH test on (A, H)):
- without y3, per joint rank 6 of 7: o is not observable, only d + o and K delta + o are (at rest
  u + d = K delta and y2 = K delta + o: (delta + e, d + K e, o - K e) gives the same outputs for
  every e). Any method on theta and tau_J alone reads o / K as torsion.
- with y3, rank 7 per joint and 7n coupled: b from the drift, then o = y3 + M0 b, then d from the
  motor row. That needs the link model right (mass, centre of mass, S); a wrong link mass is read
  as offset. Without y3 (accelerometer flagged, T_A singular, joints 4-6) o is held at its last
  estimate (its error map eigenvalue is exactly 1).
- a wrong nominal K is not observable either: y2 fixes K delta + D delta' + o. With K_nom = (1 + e) K
  an estimate that reads the torsion through tau_J / K_nom is off by -delta e / (1 + e) (the report's
  "K floor"); observer.kind fused_k estimates K online (stiffness.py).

Two kinds: ``fused`` (offset_state and rest_calibration False: o held at zero, outputs y1, y2 only)
and ``fused_link`` (both): better wherever the link model is right, worse where it is not.

Rest calibration (``rest_calibration``): the arm starts at rest, where q'' = 0 and tau_J = g(q)
exactly, so the first sample gives o = tau_J,meas - g(q) on every joint and b = a - 0.

q'' source per joint and cycle: [DL] (11), q'' = T_A^+(q) (y2' - W_A(q, q')), for the joints the
accelerometer serves (the first three; on six joints the solve for joints 1-3 takes joints 4-6's q''
from the model). Elsewhere, where T_A is singular (sigma_min below the threshold) or the reading is
flagged, q'' comes from the link row of [DL] (1) driven by the measured torque less the estimated
offset, q'' = M(q)^-1 (tau_J - o - n(q, q')) (Pinocchio ABA; S neglected), with the "model" gains.

Engines: ``update`` is the reference; the native cycle (gateway/native/fused.hpp) runs the same
cycle with the design handed over by ``bind_native`` (native_forms.fused_native_design: the same
matrices rearranged into products over its input). Where the model's joints allow, it takes M(q),
n(q, q') and (10)'s T_A, W_A from one pass over the world placements and a Cholesky solve instead
of this reference's ABA, RNEA and kinematics: the same quantities, to rounding
(tests/parity/test_native_fused_parity.py: 1e-9 relative over 10 s closed loops).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import pinocchio as pin

from robot_model.accelerometer import AccelerometerKinematics
from robot_model.description import RobotDescription
from robot_model.dynamics import mass_matrix
from gateway.estimation.fused_design import (
    ACCEL_JOINTS, STATES, DesignInputs, FusedDesign, GainSet, NoiseFigures, correct, designed_eigenvalues,
    error_map, fused_design, fused_matrices, kalman_gain, noise_figures, observability_rank, predict,
)
from gateway.estimation.least_squares import damped_least_squares
from gateway.estimation.native_forms import fused_native_design
from gateway.estimation.observer import ObserverOutput

# the fused kinds' names, this module's and fused_design's (where callers import them from here)
__all__ = ["ACCEL_JOINTS", "STATES", "WIRE_LSB", "DesignInputs", "FusedDesign", "FusedEstimator", "GainSet",
           "NoiseFigures", "Prior", "correct", "designed_eigenvalues", "error_map", "estimator_for_layout",
           "fused_design", "fused_matrices", "kalman_gain", "noise_figures", "observability_rank", "predict"]

# The wire's resolution per layout (configs/elastic_hil.dbc; tests/unit/test_fused.py checks them against it):
# (theta rad, tau_J N m, acceleration m/s^2) per least significant bit.
WIRE_LSB = {"classical": (1e-6, 0.25, 0.0048), "fd": (1e-6, 0.1, 0.0012)}


class Prior(NamedTuple):
    """The blocks of the prediction where a cycle's q'' and y3 are evaluated."""

    q: np.ndarray
    dq: np.ndarray
    d: np.ndarray
    b: np.ndarray
    o: np.ndarray

    @staticmethod
    def of(z: np.ndarray, n: int) -> "Prior":
        return Prior(z[n:2 * n], z[3 * n:4 * n], z[4 * n:5 * n], z[5 * n:6 * n], z[6 * n:])


class FusedEstimator:
    """Encoder + torque sensor + accelerometer, with disturbance, q''-bias and torque-offset states
    (module docstring).

    ``update`` mirrors AccelerationObserver.update, with the measured joint torque added; ``xi`` is
    (theta, q, theta', q'), ``state`` the full z with the offset o last; ``design`` the immutable
    FusedDesign in use (K, Phi, both gain sets)."""

    def __init__(self, desc: RobotDescription, period_s: float, noise: NoiseFigures | None = None,
                 sigma_min_threshold: float = 0.05, offset_state: bool = False, rest_calibration: bool = False) -> None:
        self.n = n = desc.n
        self.desc = desc
        self.B, self.D = desc.B, desc.D
        self.S = desc.S if desc.S is not None and np.any(desc.S) else None
        self.noise = noise or noise_figures(desc)
        self.accel_joints = m = min(n, ACCEL_JOINTS)
        self.offset_state = offset_state
        self.rest_calibration = rest_calibration
        self.M0 = mass_matrix(desc.model, desc.model.createData(), desc.q_initial_rad)
        self.period_s = period_s
        self.sigma_min_threshold = sigma_min_threshold
        # the link row y3 is measured in "accel" mode for the accelerometer's joints (offset_state)
        self.inputs = DesignInputs(self.B, self.D, self.S, self.M0, self.noise, period_s, m,
                                   tuple(range(m)) if offset_state else ())
        self.design: FusedDesign = fused_design(self.inputs, np.asarray(desc.K, dtype=float))
        self._native_form: tuple[FusedDesign, tuple] | None = None  # (design, its native form)
        self._accelerometer = AccelerometerKinematics(desc.model, desc.accel_frame_id)
        self._data = desc.model.createData()
        self.state = np.zeros(STATES * n)
        self._a_prev: np.ndarray | None = None  # the q'' input of the last cycle (None: the next is a first)
        self._singular_cycles = 0
        self._model_cycles = 0  # cycles the accelerometer joints ran on encoder and torque alone
        self._native = None  # the native cycle (gateway._native.GatewayCycle) that runs this estimator, if any

    # the counters: of the engine that runs (the native cycle, where bound: bind_native)
    singular_cycles = property(lambda self: self._native.singular_cycles if self._native is not None
                               else self._singular_cycles, doc="cycles with T_A near singular ((11) damped)")
    model_cycles = property(lambda self: self._native.model_cycles if self._native is not None
                            else self._model_cycles, doc="cycles on encoder and torque alone (model q'')")

    @property
    def K(self) -> np.ndarray:
        """The stiffness of the design in use."""
        return self.design.K

    def native_design(self) -> tuple:
        """The design in use as GatewayCycle.set_fused takes it (native_forms.fused_native_design)."""
        if self._native_form is None or self._native_form[0] is not self.design:
            self._native_form = (self.design, fused_native_design(self.design, self.inputs, self.rest_calibration))
        return self._native_form[1]

    def bind_native(self, native) -> None:
        """Hand the design to the native cycle that will run this estimator; the counters and the
        state's readers (disturbance_nm, ...) read it from then on."""
        native.set_fused(*self.native_design())
        self._native = native

    @property
    def xi(self) -> np.ndarray:
        return self.state[:4 * self.n]

    def reset(self, xi0: np.ndarray, d0: np.ndarray | None = None, o0: np.ndarray | None = None) -> None:
        n = self.n
        self.state = np.concatenate([np.asarray(xi0, dtype=float)[:4 * n], np.zeros(n) if d0 is None else d0,
                                     np.zeros(n), np.zeros(n) if o0 is None else o0])
        self._a_prev = None

    def model_ddq(self, q: np.ndarray, dq: np.ndarray, tau_j: np.ndarray) -> np.ndarray:
        """q'' = M(q)^-1 (tau_J - n(q, q')): the link row of [DL] (1) driven by the measured torque."""
        return np.asarray(pin.aba(self.desc.model, self._data, q, dq, tau_j)).copy()

    def link_row_residual(self, prior: Prior, a: np.ndarray, tau_j: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """y3 = tau_J,meas - (M(q) (a - b) + c(q, q') + g(q) + S theta'') - M0 b, the link row of
        [DL] (1)/(2) (RNEA) at the prior's q, q', b; theta'' from the motor row of [DL] (2),
        B theta'' = u + d - (tau_J,meas - o) - S^T q'', with the prior's d and o (only where S is
        not zero). Its model is o - M0 b: the prior's b inside the RNEA and M0 b outside make the
        error of the constant M0 (M(q) - M0)(b_hat - b), zero where b is known."""
        ddq = a - prior.b
        r = tau_j - pin.rnea(self.desc.model, self._data, prior.q, prior.dq, ddq) - self.M0 @ prior.b
        if self.S is not None:
            theta_dd = (u_prev + prior.d - (tau_j - prior.o) - self.S.T @ ddq) / self.B
            r = r - self.S @ theta_dd
        return r

    def accel_ddq(self, acc: np.ndarray, q: np.ndarray, dq: np.ndarray, ddq_model: np.ndarray | None
                  ) -> tuple[np.ndarray, float, bool]:
        """[DL] (11) for the accelerometer joints, q'' = T_A^+ (y2' - W_A - T_A,rest q''_rest), the
        other joints' q'' (model) moved to the right side (``ddq_model`` None where the accelerometer
        serves every joint). Damped near a singular T_A; (zeros or the model's q'', 0, True) where
        the solve is not finite."""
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

    def link_acceleration(self, prior: Prior, tau_j: np.ndarray, acc: np.ndarray | None, ddq: np.ndarray | None,
                          acc_usable: bool) -> tuple[np.ndarray, float, bool, str]:
        """The cycle's q'' input a_k at the prior and its mode: (a, sigma_min, singular, "accel" or
        "model"). A given ``ddq`` counts as measured; otherwise [DL] (11) where the accelerometer is
        usable and T_A regular, the link row of [DL] (1) driven by tau_J - o (model_ddq) elsewhere."""
        if ddq is not None:
            return np.asarray(ddq, dtype=float).copy(), float("inf"), False, "accel"
        usable = acc is not None and acc_usable
        a = self.model_ddq(prior.q, prior.dq, tau_j - prior.o) if (self.n > self.accel_joints or not usable) else None
        smin, singular = float("inf"), False
        if usable:
            a, smin, singular = self.accel_ddq(acc, prior.q, prior.dq, a)
            if singular:
                self._singular_cycles += 1
                a = self.model_ddq(prior.q, prior.dq, tau_j - prior.o)
        if not usable or singular:
            self._model_cycles += 1
            return a, smin, singular, "model"
        return a, smin, singular, "accel"

    def update(self, theta: np.ndarray, u_prev: np.ndarray, tau_j: np.ndarray, acc: np.ndarray | None = None,
               ddq: np.ndarray | None = None, acc_usable: bool = True) -> ObserverOutput:
        """One cycle: theta_k, tau_J_k and the accelerometer (or q'') of cycle k, torque of cycle k-1.
        ``acc_usable`` False (a flagged reading): q'' from encoder and torque alone this cycle.
        A given ``ddq`` counts as a measured q'' (as the accelerometer's): the link row y3 is used.
        The first cycle after ``reset`` corrects the reset's state without a prediction."""
        n, design, a_prev = self.n, self.design, self._a_prev
        first = a_prev is None
        if first:
            z = self.state.copy()
            if self.rest_calibration:  # at rest: q'' = 0 and tau_J = g(q), so the first sample gives o
                z[6 * n:] = tau_j - np.asarray(pin.computeGeneralizedGravity(self.desc.model, self._data, z[n:2 * n]))
            prior = Prior.of(z, n)
        else:
            z = self.state
            prior = Prior.of(predict(design, z, u_prev, a_prev, a_prev), n)  # the prediction with a_k = a_(k-1)
        a, smin, singular, mode = self.link_acceleration(prior, tau_j, acc, ddq, acc_usable)
        if first:
            if self.rest_calibration:  # and b = a - 0
                z[5 * n:6 * n] = a
                prior = prior._replace(b=a)
            z_pred = z
        else:
            z_pred = predict(design, z, u_prev, a_prev, a)
        gains = design.gains(mode)
        rows = len(gains.link_rows)  # the link rows are the first joints
        y3 = self.link_row_residual(prior, a, tau_j, u_prev)[:rows] if rows else np.zeros(0)
        self.state = correct(gains, z_pred, np.concatenate((theta, tau_j, y3)))
        if not np.all(np.isfinite(self.state)):
            singular, smin = True, 0.0  # a NaN reading: flagged, the gateway faults on it
        self._a_prev = a
        return ObserverOutput(self.xi, a, smin, singular)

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


def estimator_for_layout(desc: RobotDescription, period_s: float, layout: str | None,
                         sigma_min_threshold: float = 0.05, offset_state: bool = False,
                         rest_calibration: bool = False) -> FusedEstimator:
    """The fused estimator with the noise figures of ``layout``'s wire (None: the sensors' own)."""
    lsb = WIRE_LSB.get(layout or "", (0.0, 0.0, 0.0))
    return FusedEstimator(desc, period_s, noise_figures(desc, *lsb), sigma_min_threshold, offset_state,
                          rest_calibration)
