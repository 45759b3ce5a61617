"""The observer kinds by name: ``observer.kind`` in the gateway config picks one of ``OBSERVERS``.

- ``deluca``: the acceleration-based observer (12) of De Luca, Schroeder and Thuemmel (observer.py)
- ``fused``: encoder, joint-torque sensor and accelerometer in one Kalman filter (fused.py)
- ``fused_link``: ``fused`` with the torque sensor's offset estimated on the link row of (1) and a
  rest calibration at start-up (it needs the link model right)
- ``fused_k``: ``fused_link`` with the online stiffness estimate (K3)/(K4) as its spring model
  (stiffness.py)

A kind is a function of (nominal model, settings) that returns the estimator; adding one is one
entry here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

from gateway.estimation.fused import estimator_for_layout
from gateway.estimation.observer import AccelerationObserver, default_observer_eigenvalues
from gateway.estimation.stiffness import stiffness_estimator_for_layout
from robot_model.description import RobotDescription


@dataclass(frozen=True)
class ObserverSettings:
    """What every kind may need: the cycle, the wire (its quantization sets the fused kinds' noise
    figures), the damped solve's threshold on sigma_min(T_A) and (12)'s bandwidth."""

    period_s: float
    wire_layout: str | None = None
    sigma_min_threshold: float = 0.05
    omega_rad_s: float = 250.0


def _deluca(nominal: RobotDescription, s: ObserverSettings) -> AccelerationObserver:
    return AccelerationObserver(nominal.B, nominal.K, nominal.D, s.period_s, default_observer_eigenvalues(s.omega_rad_s),
                                nominal.S, nominal.model, nominal.accel_frame_id, s.sigma_min_threshold)


def _fused(nominal: RobotDescription, s: ObserverSettings) -> Any:
    return estimator_for_layout(nominal, s.period_s, s.wire_layout, s.sigma_min_threshold)


def _fused_link(nominal: RobotDescription, s: ObserverSettings) -> Any:
    return estimator_for_layout(nominal, s.period_s, s.wire_layout, s.sigma_min_threshold, offset_state=True,
                                rest_calibration=True)


def _fused_k(nominal: RobotDescription, s: ObserverSettings) -> Any:
    return stiffness_estimator_for_layout(nominal, s.period_s, s.wire_layout, s.sigma_min_threshold)


OBSERVERS: dict[str, Callable[[RobotDescription, ObserverSettings], Any]] = {
    "deluca": _deluca,
    "fused": _fused,
    "fused_link": _fused_link,
    "fused_k": _fused_k,
}
OBSERVER_KINDS = tuple(OBSERVERS)


def make_observer(kind: str, nominal: RobotDescription, settings: ObserverSettings) -> Any:
    """The estimator of ``kind`` on the nominal model (ValueError naming the kinds for another name)."""
    if kind not in OBSERVERS:
        raise ValueError(f"observer kind {kind!r}: expected one of {OBSERVER_KINDS}")
    return OBSERVERS[kind](nominal, settings)
