"""Small-motion (linearized) modes of the elastic-joint robot, De Luca et al. (2) about an equilibrium.

With x = (q, theta) and no damping, (2) linearized at a rest point with link position q0 reads

    [[M, S], [S^T, B]] x'' + [[K + G, -K], [-K, K]] x = 0,    G = dg/dq (q0),

so the angular frequencies are the square roots of the eigenvalues of M_full^-1 K_full. Of the
2n modes, n are elastic (motor against link through the spring) and n are the rigid-body modes
(zero without gravity, +-sqrt(gravity stiffness) with it).
"""

from __future__ import annotations

import numpy as np

from robot_model.description import RobotDescription
from robot_model.dynamics import gravity_jacobian, mass_matrix


def linearized_matrices(desc: RobotDescription, q0: np.ndarray, gravity: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """(M_full, K_full) of the linearization of De Luca (2) at the rest point with link position q0."""
    data = desc.model.createData()
    M = mass_matrix(desc.model, data, q0)
    G = gravity_jacobian(desc.model, data, q0) if gravity else np.zeros((desc.n, desc.n))
    K = np.diag(desc.K)
    Mf = np.block([[M, desc.S], [desc.S.T, np.diag(desc.B)]])
    Kf = np.block([[K + G, -K], [-K, K]])
    return Mf, Kf


def modal_frequencies(desc: RobotDescription, q0: np.ndarray, gravity: bool = True) -> np.ndarray:
    """All 2n angular frequencies (rad/s), ascending; negative eigenvalues give -sqrt(|lambda|)."""
    Mf, Kf = linearized_matrices(desc, q0, gravity)
    lam = np.sort(np.linalg.eigvals(np.linalg.solve(Mf, Kf)).real)
    return np.sign(lam) * np.sqrt(np.abs(lam))


def elastic_frequencies(desc: RobotDescription, q0: np.ndarray) -> np.ndarray:
    """The n elastic-mode frequencies (rad/s) at q0 (gravity stiffness included), ascending."""
    return modal_frequencies(desc, q0)[desc.n:]


def workspace_mode_range(desc: RobotDescription, samples: int = 400, seed: int = 0,
                         margin_rad: float = 0.2) -> tuple[float, float, np.ndarray]:
    """(min, max) over sampled poses of the lowest elastic frequency, and the pose of the minimum."""
    rng = np.random.default_rng(seed)
    lo_lim, hi_lim = desc.q_lower_rad + margin_rad, desc.q_upper_rad - margin_rad
    lowest = []
    poses = rng.uniform(lo_lim, hi_lim, size=(samples, desc.n))
    for q in poses:
        lowest.append(elastic_frequencies(desc, q)[0])
    lowest = np.asarray(lowest)
    return float(lowest.min()), float(lowest.max()), poses[int(np.argmin(lowest))]
