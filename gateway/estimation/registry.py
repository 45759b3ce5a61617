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
    """The gateway config's ``observer`` block: the kind, (12)'s bandwidth (|lambda| of its four
    eigenvalues per joint, De Luca et al. Sec. V.A) and the damped solve's threshold on sigma_min(T_A)."""

    kind: str = "deluca"
    omega_rad_s: float = 250.0
    sigma_min_threshold: float = 0.05


@dataclass(frozen=True)
class Cycle:
    """What every kind needs of the loop: its period and its wire (the wire's quantization sets the
    fused kinds' noise figures; None: the sensors' own)."""

    period_s: float
    wire_layout: str | None = None


def _deluca(nominal: RobotDescription, s: ObserverSettings, c: Cycle) -> AccelerationObserver:
    return AccelerationObserver(nominal.B, nominal.K, nominal.D, c.period_s, default_observer_eigenvalues(s.omega_rad_s),
                                nominal.S, nominal.model, nominal.accel_frame_id, s.sigma_min_threshold)


def _fused(nominal: RobotDescription, s: ObserverSettings, c: Cycle) -> Any:
    return estimator_for_layout(nominal, c.period_s, c.wire_layout, s.sigma_min_threshold)


def _fused_link(nominal: RobotDescription, s: ObserverSettings, c: Cycle) -> Any:
    return estimator_for_layout(nominal, c.period_s, c.wire_layout, s.sigma_min_threshold, offset_state=True,
                                rest_calibration=True)


def _fused_k(nominal: RobotDescription, s: ObserverSettings, c: Cycle) -> Any:
    return stiffness_estimator_for_layout(nominal, c.period_s, c.wire_layout, s.sigma_min_threshold)


OBSERVERS: dict[str, Callable[[RobotDescription, ObserverSettings, Cycle], Any]] = {
    "deluca": _deluca,
    "fused": _fused,
    "fused_link": _fused_link,
    "fused_k": _fused_k,
}
OBSERVER_KINDS = tuple(OBSERVERS)


def make_observer(nominal: RobotDescription, settings: ObserverSettings, cycle: Cycle) -> Any:
    """The estimator of ``settings.kind`` on the nominal model (ValueError naming the kinds for another name)."""
    if settings.kind not in OBSERVERS:
        raise ValueError(f"observer kind {settings.kind!r}: expected one of {OBSERVER_KINDS}")
    return OBSERVERS[settings.kind](nominal, settings, cycle)
