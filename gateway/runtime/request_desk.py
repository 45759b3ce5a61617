"""Requests from outside the cycle: queued from any thread (bounded; the safety kinds keep room of
their own), applied at the start of a cycle, one handler per kind (``HANDLERS``).

Before a handler runs, the request passes the gates every kind shares: a refusal from validation is
logged as such, a listen-only gateway takes no arm or torque, FAULT takes no commanding request, and
the control authority decides who may send it. Every request ends in one event on /events: its own
kind when applied, ``<kind>_refused`` or ``request_refused`` with the reason when not.
"""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from gateway.control.controllers import UnsafeGainError
from gateway.control.sampled_loop import sampled_gain_refusal, state_rows
from gateway.runtime.requests import COMMANDING, SAFETY_KINDS, Request, quote, validate
from gateway.runtime.supervisor import State
from robot_model.dynamics import mass_matrix

if TYPE_CHECKING:
    from gateway.runtime.gateway import Gateway

MAX_PENDING_REQUESTS = 1000  # ordinary requests; past it the newest are refused (counted, one event a cycle)
MAX_PENDING_SAFETY = 1000  # E-stop, disarm, reset beyond the ordinary ones; past it E-stop and disarm still latch


class RequestQueue:
    """The requests waiting for the next cycle. A deque: append and popleft are atomic under the
    GIL, and an empty check costs nothing, where queue.Queue takes a lock on every cycle."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.pending: deque[Request] = deque()
        # set from a client's thread when the queue is past even its safety room: applied first
        self.estop_overflow = False
        self.disarm_overflow = False
        self.refused_full = 0  # ordinary requests refused by a full queue since the last cycle

    def put(self, kind: str, payload: dict[str, Any] | None = None) -> bool:
        """Queue one request (any thread); True if it was queued. Validated here (gateway.runtime.requests):
        a bad one is queued as a refusal, logged by the cycle. A full queue refuses the newest
        ordinary requests (counted, one event) and keeps E-stop, disarm and reset."""
        if kind == "refused":  # the Zenoh side could not read it: its reason is the payload
            req = Request("refused", dict(payload or {}))
        else:
            req, why = validate(kind, payload, self.n)
            if req is None:
                req = Request("refused", {"kind": kind if isinstance(kind, str) else quote(kind), "reason": why,
                                          "requested": quote(payload)})
        pending = len(self.pending)
        if req.kind in SAFETY_KINDS:
            if pending < MAX_PENDING_REQUESTS + MAX_PENDING_SAFETY:
                self.pending.append(req)
                return True
            if req.kind == "estop":  # never dropped: a flag the next cycle reads first
                self.estop_overflow = True
            elif req.kind == "disarm":
                self.disarm_overflow = True
            else:
                self.refused_full += 1
            return req.kind != "reset"
        if pending >= MAX_PENDING_REQUESTS:
            self.refused_full += 1  # a flooding client is refused, never queued without bound
            return False
        self.pending.append(req)
        return True

    @property
    def idle(self) -> bool:
        """Nothing queued, nothing overflowed: the common cycle."""
        return not (self.pending or self.estop_overflow or self.disarm_overflow or self.refused_full)


class GainCheck:
    """What a run-time gain change is checked against: the designed controller's rows and the
    link inertias it was designed at (the sampled-loop check, gateway.control.sampled_loop)."""

    def __init__(self, gw: "Gateway") -> None:
        ctrl, nominal = gw.core.controller, gw.cfg.nominal
        self.design_rows = state_rows(ctrl) if ctrl is not None else None
        self.design_m = np.diag(mass_matrix(nominal.model, nominal.model.createData(), nominal.q_initial_rad))

    def refusal(self, gw: "Gateway", payload: Any) -> str:
        """Apply a run-time gain change to the active controller; the reason it was refused, or ''."""
        ctrl = gw.core.controller
        if ctrl is None:
            return f"no controller takes gains (controller {gw.cfg.controller.kind!r})"  # designed before the first cycle
        if not isinstance(payload, dict):
            return f"gains must be a JSON object of gain name to per-joint values, got {payload!r}"
        old = ctrl.gains
        schedule = getattr(ctrl, "schedule", None)
        try:
            ctrl.set_gains(payload)
        except (UnsafeGainError, ValueError, TypeError) as e:
            return str(e)
        rows = state_rows(ctrl)
        if rows is None or self.design_rows is None:
            return ""
        nom = gw.cfg.nominal
        refusal = sampled_gain_refusal(rows, self.design_rows, nom.B, nom.K, nom.D, self.design_m,
                                       1.0 / gw.cfg.bus.cycle_hz, gw.cfg.safety.max_gain_ratio)
        if refusal:  # continuous-time stable, but not at the loop rate (or past the bound): the old ones back
            ctrl.set_gains(old)
            if schedule is not None:
                ctrl.schedule = schedule
        return refusal


# ---- the handlers: (gateway, cycle, payload) -> True when the request's own event is to be logged ----
def _arm(gw: "Gateway", k: int, payload: dict[str, Any]) -> bool:
    return gw.supervisor.request_arm(k)


def _disarm(gw: "Gateway", k: int, payload: dict[str, Any]) -> bool:
    gw.supervisor.disarm(k)  # logs its own event
    return False


def _estop(gw: "Gateway", k: int, payload: dict[str, Any]) -> bool:
    gw.supervisor.estop(k)  # logs its own event
    return False


def _reset(gw: "Gateway", k: int, payload: dict[str, Any]) -> bool:
    gw.supervisor.reset()
    return True


def _setpoint(gw: "Gateway", k: int, payload: dict[str, Any]) -> bool:
    refusal = new_move(gw, k, payload)
    if refusal:
        gw.event(k, "setpoint_refused", {"reason": refusal, "requested": quote(payload)})
    return False  # accepted: its "setpoint" event comes once its plan passed the torque check


def _torque(gw: "Gateway", k: int, payload: dict[str, Any]) -> bool:
    tau, refusal = external_torque_request(payload, gw.n)
    if refusal:  # the last good torque stays; a client that only sends bad ones goes silent
        gw.event(k, "torque_refused", {"reason": refusal, "requested": quote(payload)})
        return False
    gw.external.set(tau)
    return True


def _gains(gw: "Gateway", k: int, payload: dict[str, Any]) -> bool:
    refusal = gw.gain_check.refusal(gw, payload)
    if refusal:  # the old gains stay; one event says which condition and numbers
        gw.event(k, "gains_refused", {"reason": refusal, "requested": quote(payload)})
        return False
    return True


HANDLERS: dict[str, Callable[["Gateway", int, dict[str, Any]], bool]] = {
    "arm": _arm, "disarm": _disarm, "estop": _estop, "reset": _reset,
    "setpoint": _setpoint, "torque": _torque, "gains": _gains,
}


def apply_requests(gw: "Gateway", k: int) -> None:
    """Cycle k's requests: the overflowed safety ones first, then the queue in order; then the moves
    decided since the last cycle."""
    queue = gw.request_queue
    if queue.idle:  # what the loop below does with nothing queued
        _expire_control(gw, k)
        move_decisions(gw, k)
        return
    if queue.estop_overflow:
        queue.estop_overflow = False
        gw.supervisor.estop(k)
    if queue.disarm_overflow:
        queue.disarm_overflow = False
        gw.supervisor.disarm(k)
    if queue.refused_full:
        n_refused, queue.refused_full = queue.refused_full, 0
        gw.event(k, "request_refused", {"reason": f"request queue full: {n_refused} newest ordinary "
                                                  f"requests refused (E-stop, disarm, reset are kept)"})
    before_first_cycle: list[Request] = []
    _expire_control(gw, k)
    while queue.pending:
        r = _gated(gw, k, queue.pending.popleft(), before_first_cycle)
        if r is None:
            continue
        handler = HANDLERS.get(r.kind)
        if handler is None or handler(gw, k, r.payload):
            gw.event(k, r.kind, r.payload)
    queue.pending.extendleft(reversed(before_first_cycle))
    move_decisions(gw, k)


def _expire_control(gw: "Gateway", k: int) -> None:
    for kind, payload in gw.authority.expire(k) if gw.authority is not None else ():
        gw.event(k, kind, payload)


def _gated(gw: "Gateway", k: int, r: Request, before_first_cycle: list[Request]) -> Request | None:
    """The request as its handler gets it (its control id taken off by the authority), or None where
    a gate refused it (logged) or it waits for the first cycle."""
    if r.kind == "refused":  # a request that failed validation: torque_refused, ..., request_refused
        what = r.payload.get("kind")
        gw.event(k, f"{what}_refused" if what in COMMANDING else "request_refused", r.payload)
        return None
    if gw.listen_only and r.kind in ("arm", "torque"):
        gw.event(k, "request_refused", {"kind": r.kind, "reason": "listen-only: this gateway never transmits"})
        return None
    sup = gw.supervisor
    if sup.state is State.FAULT and r.kind in COMMANDING:
        gw.event(k, "request_refused", {"kind": r.kind, "reason": f"in FAULT ({sup.fault_reason}): "
                                        f"only reset and arm are taken", "requested": quote(r.payload)})
        return None
    if r.kind == "setpoint" and gw.core.k0 is None:
        # a move starts from the reference the first cycle sets up: one sent while the
        # gateway waited for the robot is applied in the cycle after, not refused
        before_first_cycle.append(r)
        return None
    if gw.authority is not None:  # who holds control decides; the payload goes on without its id
        verdict = gw.authority.decide(r.kind, r.payload, k)
        for kind, payload in verdict.events:
            gw.event(k, kind, payload)
        if verdict.payload is None:
            return None
        r = Request(r.kind, verdict.payload)
    return r


def external_torque_request(payload: Any, n: int) -> tuple[np.ndarray | None, str]:
    """An external controller's torque request: (tau_m over the observed joints, '') or (None, why not)."""
    tau = payload.get("tau_m") if isinstance(payload, dict) else None
    if not isinstance(tau, list) or len(tau) != n or not all(
            isinstance(t, (int, float)) and not isinstance(t, bool) for t in tau):
        return None, f"a torque request is {{\"tau_m\": [{n} numbers, N m]}}, got {payload!r}"
    return np.asarray(tau, dtype=float), ""


def new_move(gw: "Gateway", k: int, p: Any) -> str:
    """A rest-to-rest move from where the reference rests (planned off the cycle, it starts
    PLAN_LEAD_S from now), checked against the limits first (MovePlanner.plan_move); the
    reason it was refused, or ''. {"joint": j, "amplitude_deg": a} moves one joint,
    {"amplitude_deg": [a1, .., an]} all observed joints at once."""
    n = gw.n
    form = f'{{"joint": 1..{n}, "amplitude_deg": deg, "duration_s": s}} or {{"amplitude_deg": [{n} deg], ' \
           f'"duration_s": s}}'
    try:
        if not isinstance(p, dict):
            raise ValueError(f"a setpoint is a JSON object {form}, got {p!r}")
        a = p.get("amplitude_deg", 0.0)
        duration = float(p.get("duration_s", 1.0))
        if isinstance(a, list):
            if "joint" in p or len(a) != n or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                      for x in a):
                raise ValueError(f"a multi-joint setpoint is {form}, got {p!r}")
            gw.core.plan_move(k, 0, 0.0, duration, amplitudes_rad=np.deg2rad(np.asarray(a, dtype=float)), tag=(k, p))
        else:
            gw.core.plan_move(k, int(p.get("joint", 1)), float(np.deg2rad(float(a))), duration, tag=(k, p))
    except (ValueError, TypeError) as e:
        return str(e)
    return ""


def move_decisions(gw: "Gateway", k: int) -> None:
    """Moves planned and checked since the last cycle: a `setpoint` event for each accepted one
    (with the cycle it was requested in, which replay re-applies it in, and its start cycle), a
    `setpoint_refused` event for each whose plan broke a limit."""
    for move, tag, k_start, reason in gw.core.take_decisions():
        if tag is None:  # the configured move: logged by its config, an event only if refused
            k_req, requested = -1, {"amplitude_deg": np.rad2deg(move.delta(gw.n)).tolist(),
                                    "duration_s": move.duration_s, "configured": True}
        else:
            k_req, requested = tag
        if reason:
            gw.event(k, "setpoint_refused", {"reason": reason, "requested": requested, "request_cycle": k_req})
        elif tag is not None:
            gw.event(k, "setpoint", dict(requested, request_cycle=k_req, start_cycle=k_start))
