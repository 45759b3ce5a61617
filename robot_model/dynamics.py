"""What the rigid links and the joint springs give at a configuration: M(q), g(q), dg/dq and the
static equilibrium of the elastic joints (De Luca et al. (1), Albu-Schaeffer (2), (17)).

Free functions of (model, data, ...), Pinocchio's style: the model is constant, ``data`` is the
caller's scratch workspace.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin


def mass_matrix(model: pin.Model, data: pin.Data, q: np.ndarray) -> np.ndarray:
    """Full symmetric M(q) (Pinocchio's CRBA fills the upper triangle only)."""
    M = pin.crba(model, data, q)
    return np.triu(M) + np.triu(M, 1).T


def gravity_torque(model: pin.Model, data: pin.Data, q: np.ndarray) -> np.ndarray:
    """g(q) of De Luca (1) / Albu-Schaeffer (2), N m."""
    return pin.computeGeneralizedGravity(model, data, q).copy()


def gravity_jacobian(model: pin.Model, data: pin.Data, q: np.ndarray) -> np.ndarray:
    """dg/dq, N m/rad (Pinocchio's analytical static-torque derivatives)."""
    return pin.computeGeneralizedGravityDerivatives(model, data, q).copy()


def link_position_at_rest(model: pin.Model, K: np.ndarray, theta: np.ndarray, q_guess: np.ndarray | None = None,
                          tol: float = 1e-12, max_iter: int = 100, data: pin.Data | None = None) -> np.ndarray:
    """Link position at rest for motor position theta: q = theta - K^-1 g(q) (Albu-Schaeffer (17)).

    Fixed-point iteration (the iterative algorithm De Luca et al. cite from [7]); it contracts
    when ||K^-1 dg/dq|| < 1, which the stiffness check of Albu-Schaeffer (27) also requires.
    Stops when a step moves q by less than ``tol`` (rad) or after ``max_iter`` steps (``tol`` 0:
    exactly ``max_iter`` steps).
    """
    data = model.createData() if data is None else data
    q = np.array(theta, dtype=float) if q_guess is None else np.array(q_guess, dtype=float)
    for _ in range(max_iter):
        q_new = theta - pin.computeGeneralizedGravity(model, data, q) / K
        if np.max(np.abs(q_new - q)) < tol:
            return q_new
        q = q_new
    return q


def motor_position_at_rest(model: pin.Model, K: np.ndarray, q: np.ndarray, data: pin.Data | None = None) -> np.ndarray:
    """Motor position that holds the links at rest at q: theta = q + K^-1 g(q) (Albu-Schaeffer (17))."""
    data = model.createData() if data is None else data
    return q + pin.computeGeneralizedGravity(model, data, q) / K
