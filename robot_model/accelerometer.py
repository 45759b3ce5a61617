"""The accelerometer's kinematics on the link it is mounted on: specific force (9) and the
Jacobians T_A, W_A of (10) (De Luca et al.)."""

from __future__ import annotations

import numpy as np
import pinocchio as pin


class AccelerometerKinematics:
    """The accelerometer's kinematics: its specific force (9) and T_A(q), W_A(q, q') of
    De Luca et al. (10), in the sensor frame: y2' = T_A q'' + W_A.

    Observer (12) and the sensor model evaluate them every cycle, so the per-call overhead matters
    as much as Pinocchio's work: one kinematics pass serves W_A and T_A (the Jacobians reuse its
    placements), the zero acceleration and the gravity vector are made once, and the sensor's
    rotation is read through a view into ``data`` (Pinocchio updates it in place; checked here
    once, with a fallback to reading it each call should a binding ever return copies).
    """

    def __init__(self, model: pin.Model, frame_id: int, data: pin.Data | None = None) -> None:
        self.model, self.frame_id = model, frame_id
        self.data = data if data is not None else model.createData()
        self._zero = np.zeros(model.nv)
        self._gravity = model.gravity.linear.copy()
        self._rotation = self._rotation_view()

    def _rotation_view(self) -> np.ndarray | None:
        m, d, f = self.model, self.data, self.frame_id
        view = d.oMf[f].rotation
        for q in (np.full(m.nq, 0.3), np.zeros(m.nq)):  # the view must follow a new placement
            pin.framesForwardKinematics(m, d, q)
            if not np.array_equal(view, d.oMf[f].rotation):
                return None
        return view

    def specific_force(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
        """Specific force in the sensor frame, De Luca et al. (9): S_R_W (W_p_A'' + W_g0).

        With Pinocchio's gravity vector g (pointing down, ``model.gravity``) g0 = -g, so a sensor
        at rest reads +|g| along the world's up axis, expressed in its own frame.
        """
        m, d, f = self.model, self.data, self.frame_id
        pin.forwardKinematics(m, d, q, dq, ddq)
        pin.updateFramePlacement(m, d, f)
        R = self._rotation if self._rotation is not None else d.oMf[f].rotation
        return pin.getFrameClassicalAcceleration(m, d, f, pin.LOCAL).linear - R.T @ self._gravity

    def jacobians(self, q: np.ndarray, dq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(T_A, W_A) of (10): W_A is (9) at q'' = 0, T_A the linear rows of the frame Jacobian."""
        m, d, f = self.model, self.data, self.frame_id
        W = self.specific_force(q, dq, self._zero)
        pin.computeJointJacobians(m, d)  # from the placements of forwardKinematics above
        J = pin.getFrameJacobian(m, d, f, pin.LOCAL)
        return (J[:3] if J.ndim == 2 else J.reshape(6, m.nv)[:3]), W  # a 1-DOF Jacobian comes back flat
