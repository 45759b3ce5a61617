"""Motor friction of Albu-Schaeffer (4) with a Stribeck term, as the plant integrates it: the sticking
and sliding law, the sliding friction with its direction held between reversals, and where inside
a substep a velocity reverses (docs/plant.md)."""

from __future__ import annotations

import numpy as np

from robot_model.description import Friction


def friction_torque(fr: Friction, dtheta: np.ndarray, tau_j: np.ndarray, tau_drive: np.ndarray,
                    B: np.ndarray, h_s: float) -> np.ndarray:
    """Motor friction of Albu-Schaeffer (4), stick-slip without chattering.

    Sliding: tau_F = (tau_C + mu |tau_J|) sign(theta') + (tau_S - tau_C) exp(-(theta'/v_s)^2) sign(theta')
    + d_1 theta'. The paper's zero-velocity band |theta'| <= eps is taken as the band in which
    friction could stop the motor within one substep h (eps = tau_F,max h / B): there the friction
    is the torque that brings theta' to zero at the end of the substep, if that is within the
    stiction limit tau_S + mu |tau_J| (stick); otherwise the limit itself opposes the drive (break away).
    ``tau_drive`` is the net torque on the rotor without friction (tau_m - tau_J).
    """
    coulomb = fr.coulomb_nm + fr.torque_coeff * np.abs(tau_j)
    static_max = fr.stiction_nm + fr.torque_coeff * np.abs(tau_j)
    vs = np.maximum(fr.stribeck_velocity_rad_s, 1e-9)
    sliding = (coulomb + (fr.stiction_nm - fr.coulomb_nm) * np.exp(-(dtheta / vs) ** 2)) * np.sign(dtheta) \
        + fr.viscous_nms_per_rad * dtheta
    stop = tau_drive + B * dtheta / h_s  # friction that zeroes theta' after h
    eps = static_max * h_s / B
    in_band = np.abs(dtheta) <= eps
    stick = np.clip(stop, -static_max, static_max)
    return np.where(in_band, stick, sliding)


def sliding_friction(fr: Friction, dtheta: np.ndarray, tau_j: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """Sliding motor friction of Albu-Schaeffer (4) in a held direction of motion (+1 / -1):

    tau_F = (tau_C + mu |tau_J| + (tau_S - tau_C) exp(-(theta'/v_s)^2)) direction + d_1 theta'.

    With ``direction`` = sign(theta') this is (4) itself; held over a step between velocity reversals
    it is smooth in the state (the event scheme's stages; at theta' = 0 it equals the stiction limit
    tau_S + mu |tau_J| times the direction, so a break-away starts continuously).
    """
    vs = np.maximum(fr.stribeck_velocity_rad_s, 1e-9)
    level = fr.coulomb_nm + fr.torque_coeff * np.abs(tau_j) + (fr.stiction_nm - fr.coulomb_nm) * np.exp(-(dtheta / vs) ** 2)
    return level * direction + fr.viscous_nms_per_rad * dtheta


def first_zero_crossing(v0: float, a0: float, v1: float, span: float) -> float:
    """Time in (0, span] at which theta' of one motor crosses zero within an RK4 step (event scheme).

    theta'(t) ~ v0 + a0 t + c t^2, the quadratic through the step's start value v0, start slope a0
    (theta'' of the first RK4 stage) and end value v1 (v1 has the other sign than the motion): its
    first root, located to O(h^3) (a secant on v0, v1 alone: O(h^2)). Falls back to the secant where
    the quadratic has no root in the step (rounding).
    """
    c = (v1 - v0 - a0 * span) / (span * span)
    best = span * v0 / (v0 - v1) if v0 != v1 else span
    if c != 0.0:
        disc = a0 * a0 - 4.0 * c * v0
        if disc >= 0.0:
            r = np.sqrt(disc)
            for t in sorted(((-a0 - r) / (2.0 * c), (-a0 + r) / (2.0 * c))):
                if 0.0 < t <= span:
                    return float(t)
    elif a0 != 0.0 and 0.0 < -v0 / a0 <= span:
        return float(-v0 / a0)
    return float(min(max(best, 0.0), span))
