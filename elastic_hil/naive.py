"""A practitioner's estimate of the elastic-joint state, beside observer (12) in the report.

What one would write without De Luca et al.'s observer, from the same recorded measurements:
- with a joint torque sensor: the link position from the spring of model (1),
      q = theta - K^-1 tau_J                        (tau_J = K (theta - q), damping neglected)
- without one: the static deflection only, q = theta - K^-1 g(q) (fixed point per sample, as the
  gateway's start-up does at rest), which misses every dynamic torsion;
- velocities from filtered differences: backward difference (x_k - x_{k-1}) / T, then a causal
  2nd-order Butterworth low-pass at NAIVE_CUTOFF_HZ (online, as the observer is; the filter's lag
  is part of what it costs).
Both use the gateway's nominal K (and model): the same mismatch the observer lives with.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
from scipy.signal import butter, lfilter

from robot_model.dynamics import link_position_at_rest

NAIVE_CUTOFF_HZ = 50.0
NAIVE_FILTER_ORDER = 2
NAIVE_FILTER = (f"backward difference, then a causal {NAIVE_FILTER_ORDER}nd-order Butterworth low-pass at "
                f"{NAIVE_CUTOFF_HZ:g} Hz")


def filtered_difference(x: np.ndarray, period_s: float, cutoff_hz: float = NAIVE_CUTOFF_HZ,
                        order: int = NAIVE_FILTER_ORDER) -> np.ndarray:
    """d/dt of samples x (N, n) by backward differences, low-passed causally; from rest (0 at k = 0)."""
    x = np.asarray(x, dtype=float)
    d = np.vstack([np.zeros((1,) + x.shape[1:]), np.diff(x, axis=0) / period_s])
    b, a = butter(order, cutoff_hz, btype="low", fs=1.0 / period_s)
    return lfilter(b, a, d, axis=0)


def naive_with_torque_sensor(theta: np.ndarray, tau_j: np.ndarray, K: np.ndarray, period_s: float,
                             cutoff_hz: float = NAIVE_CUTOFF_HZ) -> dict[str, np.ndarray]:
    """(theta, q, theta', q') from the encoder and the joint torque sensor: q = theta - tau_J / K."""
    theta = np.asarray(theta, dtype=float)
    q = theta - np.asarray(tau_j, dtype=float) / K
    return {"theta": theta, "q": q, "dtheta": filtered_difference(theta, period_s, cutoff_hz),
            "dq": filtered_difference(q, period_s, cutoff_hz)}


def static_link_position(theta: np.ndarray, model: pin.Model, K: np.ndarray, iterations: int = 8) -> np.ndarray:
    """q = theta - K^-1 g(q) per sample (the deflection under gravity alone), by fixed-point passes."""
    data = model.createData()
    out = np.empty_like(theta)
    for i, th in enumerate(theta):  # a contraction: |dg/dq / K| is a few per cent here
        out[i] = link_position_at_rest(model, K, th, tol=0.0, max_iter=iterations, data=data)
    return out


def naive_without_torque_sensor(theta: np.ndarray, model: pin.Model, K: np.ndarray, period_s: float,
                                cutoff_hz: float = NAIVE_CUTOFF_HZ) -> dict[str, np.ndarray]:
    """(theta, q, theta', q') from the encoder alone: the static deflection, filtered differences."""
    theta = np.asarray(theta, dtype=float)
    q = static_link_position(theta, model, K)
    return {"theta": theta, "q": q, "dtheta": filtered_difference(theta, period_s, cutoff_hz),
            "dq": filtered_difference(q, period_s, cutoff_hz)}
