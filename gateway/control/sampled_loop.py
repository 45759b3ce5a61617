"""Gain changes checked on the SAMPLED closed loop at the loop rate, not only in continuous time.

The gateway computes tau_m,k from the estimate of cycle k and the robot holds it until cycle k+1:
a zero-order hold. On the linearized elastic joint (the controller's design model, De Luca et al.
(1) / Albu-Schaeffer (2) with constant link inertia m_ii), x' = A x + b tau_m, the exact discrete
model over one period T is

    x_{k+1} = A_d x_k + b_d tau_k,   A_d = e^{A T},   b_d = int_0^T e^{A s} ds b

(computed as one matrix exponential of the augmented [[A, b], [0, 0]] T). With tau_k = -k . x_k
the loop is x_{k+1} = (A_d - b_d k) x_k: stable iff its spectral radius is below 1. Gains that are
stable in continuous time but far too high for the rate (x1000) put eigenvalues outside the unit
circle: the torque chatters at the limits. The estimate is taken as the state (the observer's own
dynamics are not in this model), so a margin is kept.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm

from gateway.control.controllers import joint_state_space

SPECTRAL_RADIUS_MAX = 0.999  # the designs here: 0.972-0.996 at 1 kHz; gains x1000: 138-332


def zero_order_hold(A: np.ndarray, b: np.ndarray, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(A_d, b_d) of x' = A x + b u with u held over each period (the augmented-exponential form)."""
    n, m = A.shape[0], b.shape[1]
    aug = np.zeros((n + m, n + m))
    aug[:n, :n], aug[:n, n:] = A, b
    E = expm(aug * period_s)
    return E[:n, :n], E[:n, n:]


def sampled_spectral_radius(B: float, K: float, D: float, m: float, k_state: np.ndarray, period_s: float) -> float:
    """Spectral radius of A_d - b_d k on one linearized joint, state (theta, q, theta', q')."""
    A, b = joint_state_space(B, K, D, m)
    Ad, bd = zero_order_hold(A, b, period_s)
    return float(np.max(np.abs(np.linalg.eigvals(Ad - bd @ np.asarray(k_state, dtype=float).reshape(1, 4)))))


def state_rows(controller: object) -> np.ndarray | None:
    """The per-joint state gains (n x 4, tau = -rows . x) of a linear controller, None for others."""
    from gateway.control.controllers import AlbuSchaefferController, albu_state_gain
    if isinstance(controller, AlbuSchaefferController):
        return np.asarray(albu_state_gain(controller.K, controller.kP, controller.kD, controller.kT, controller.kS)).T
    rows = getattr(controller, "k_rows", None)
    return None if rows is None else np.asarray(rows, dtype=float)


def sampled_gain_refusal(rows: np.ndarray, design_rows: np.ndarray, B: np.ndarray, K: np.ndarray, D: np.ndarray,
                         m: np.ndarray, period_s: float, max_gain_ratio: float,
                         radius_max: float = SPECTRAL_RADIUS_MAX) -> str:
    """Why the gains ``rows`` may not be applied (the first joint that fails), or ''.

    Two checks per joint: the configured bound (no gain above ``max_gain_ratio`` times the largest
    designed gain of that joint) and the sampled closed loop (spectral radius <= ``radius_max``)."""
    for i in range(rows.shape[0]):
        if not np.all(np.isfinite(rows[i])):
            return f"joint {i + 1}: gains {rows[i].tolist()} are not finite"
        bound = max_gain_ratio * float(np.max(np.abs(design_rows[i])))
        big = float(np.max(np.abs(rows[i])))
        if big > bound:
            return (f"joint {i + 1}: a state gain of {big:.6g} exceeds the configured bound {bound:.6g} "
                    f"(safety.max_gain_ratio {max_gain_ratio:g} x the designed {bound / max_gain_ratio:.6g})")
        rho = sampled_spectral_radius(B[i], K[i], D[i], m[i], rows[i], period_s)
        if not rho <= radius_max:
            return (f"joint {i + 1}: the sampled closed loop at {1.0 / period_s:g} Hz has spectral radius "
                    f"{rho:.6g} > {radius_max:g} (unstable or without margin at the loop rate)")
    return ""
