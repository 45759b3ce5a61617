"""Command authority: one controlling client at a time, as libfranka has it.

Who may talk to the gateway at all is Zenoh's job (access control, user/password, TLS; see
``plumbing.zenoh_session``). Among the clients that may, this module decides which one commands:

- a client takes control with its id: ``cmd/mode {"mode": "arm", "client": "<id>"}``;
- while it holds control, ``arm``, ``setpoint``, ``gains`` and ``torque`` from any other client
  (or from one that gives no id) are refused, by one ``control_refused`` event naming both;
- control ends when the holder releases it (``{"mode": "release", "client": "<id>"}``) or its lease
  lapses: no request from it (``cmd/heartbeat {"client": "<id>"}`` is the cheapest) for
  ``lease_cycles`` robot cycles (``control_lapsed``);
- ``estop`` and ``disarm`` are taken from anyone: stopping is never a privilege;
- with nobody holding control, requests without an id are taken as before (one client on a bench),
  unless ``required``, where a client must take control first.

Time is counted in robot cycles, not host seconds: a stalled host does not lapse a lease early,
and the decision is a pure function of the requests and the cycle numbers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

CONTROLLED = frozenset({"arm", "setpoint", "gains", "torque"})  # need control (or nobody holding it)
OWN = frozenset({"release", "heartbeat"})  # handled here, never reach the cycle
MAX_CLIENT_ID_CHARS = 64


@dataclass
class Verdict:
    """What to do with one request: its payload without the ``client`` field (None: refused or
    consumed here) and the events to log, as (kind, payload)."""

    payload: dict[str, Any] | None
    events: list[tuple[str, dict[str, Any]]] = field(default_factory=list)


@dataclass
class ControlAuthority:
    lease_cycles: int
    required: bool = False
    holder: str | None = None
    last_seen_cycle: int = 0  # the holder's last accepted request

    def expire(self, k: int) -> list[tuple[str, dict[str, Any]]]:
        """The lease check of cycle ``k``: a holder silent for more than ``lease_cycles`` loses control."""
        if self.holder is not None and k - self.last_seen_cycle > self.lease_cycles:
            gone, self.holder = self.holder, None
            return [("control_lapsed", {"client": gone, "silent_cycles": k - self.last_seen_cycle,
                                        "lease_cycles": self.lease_cycles})]
        return []

    def decide(self, kind: str, payload: Any, k: int) -> Verdict:
        """Apply the rules above to one request of kind ``kind`` in cycle ``k``."""
        if kind not in CONTROLLED and kind not in OWN:
            return Verdict(payload)  # estop, disarm, refusals, and whatever else: not a matter of control
        body = dict(payload) if isinstance(payload, dict) else {}
        client = body.pop("client", None)
        if client is not None and (not isinstance(client, str) or not client or len(client) > MAX_CLIENT_ID_CHARS):
            return self._refuse(kind, client, f"a client id is a non-empty string of at most "
                                              f"{MAX_CLIENT_ID_CHARS} characters, got {client!r}")
        rest = body if isinstance(payload, dict) else payload  # a non-object payload stays for the cycle to refuse
        if kind in OWN:
            if client is None or client != self.holder:
                holder = self.holder or "nobody"
                return self._refuse(kind, client, f"{kind} from {client or 'a client without an id'}, "
                                                  f"but control is held by {holder}")
            self.last_seen_cycle = k
            if kind == "release":
                self.holder = None
                return Verdict(None, [("control_released", {"client": client})])
            return Verdict(None)  # a heartbeat: the lease renewed, nothing to log
        if self.holder is not None and client != self.holder:
            who = client if client is not None else "a client without an id"
            return self._refuse(kind, client, f"{kind} from {who} refused: control is held by {self.holder} "
                                              f"(until it releases or its lease of {self.lease_cycles} cycles lapses)")
        if self.holder is None and client is None:
            if self.required:
                return self._refuse(kind, None, f'{kind} without a client id: take control first with '
                                                f'cmd/mode {{"mode": "arm", "client": "<id>"}}')
            return Verdict(rest)
        events: list[tuple[str, dict[str, Any]]] = []
        if self.holder is None:
            if kind != "arm":  # control is taken by arming, not by the first setpoint that comes along
                if self.required:
                    return self._refuse(kind, client, f'{kind} from {client}, who does not hold control: take it '
                                                      f'first with cmd/mode {{"mode": "arm", "client": "{client}"}}')
                return Verdict(rest)
            self.holder = client
            events.append(("control_taken", {"client": client, "lease_cycles": self.lease_cycles}))
        self.last_seen_cycle = k
        return Verdict(rest, events)

    def _refuse(self, kind: str, client: Any, reason: str) -> Verdict:
        return Verdict(None, [("control_refused", {"request": kind, "client": client, "holder": self.holder,
                                                   "reason": reason})])

    def status(self, k: int | None) -> dict[str, Any]:
        left = None
        if self.holder is not None and k is not None and k >= 0:
            left = max(0, self.lease_cycles - (k - self.last_seen_cycle))
        return {"holder": self.holder, "lease_cycles": self.lease_cycles, "lease_left_cycles": left,
                "required": self.required}
