"""The gateway on Zenoh. Key expressions, under ``<prefix>/<robot>/gateway``:

published every cycle (JSON, SI units, arrays over the observed joints):
  .../measurement   {cycle, theta, tau_j, acc, flags}
  .../estimate      {cycle, theta, q, dtheta, dq, ddq, sigma_min}
  .../command       {cycle, tau_m, q_d, mode, controller}
  .../diagnostics   {cycle, latency_us, compute_us, overruns, frame_errors, state}
  .../events        {cycle, kind, payload}
subscribed (requests; applied between cycles, never inside one):
  .../cmd/mode      {"mode": "arm" | "disarm" | "estop" | "reset" | "release", "client": "<id>"}
                    (E-stop latches: only reset clears it, then arm; E-stop, disarm and reset are never
                    dropped by a full queue; arm with a client id takes control: one controlling client
                    at a time, see gateway.runtime.authority; release gives it up)
  .../cmd/heartbeat {"client": "<id>"}   (renews the holder's lease; any of its requests does too)
  .../cmd/setpoint  {"joint": 1, "amplitude_deg": 10, "duration_s": 1.0}, or all joints at once
                    {"amplitude_deg": [10, -5, 3], "duration_s": 1.0}   (a new rest-to-rest move,
                    planned off the cycle; it starts 0.1 s after the request (one sent before the
                    first cycle: in cycle 1). Checked first: end pose and peak velocity against the
                    limits at once, the INVDYN torque demand once planned; a `setpoint` event (with
                    start_cycle) says it was accepted, a `setpoint_refused` event names joint, figure
                    and limit. One move at a time: one sent while another is planned or running is
                    refused ("busy"), never queued or silently replacing it)
  .../cmd/gains     per-joint gains of the active controller, any subset: motor_pd {"kp", "kd"},
                    full_state {"k_rows": [[k_theta, k_q, k_theta', k_q'], ...]}, albu_schaeffer
                    {"kP", "kD", "kT", "kS"}; checked first ((24), (27), (36), or closed-loop
                    stability on the linearized joints), refused with a `gains_refused` event
  .../cmd/torque    {"tau_m": [...]}   (external controller mode: forwarded under limits and watchdog;
                    one not of n numbers is refused with a `torque_refused` event, the last good one stays)
  anything else under cmd/ (not JSON, over 4 KiB or 4 levels deep, a non-finite number, a wrong type,
  an unknown mode or key) becomes one `request_refused` event; in FAULT setpoint, gains, torque too
queryable:
  .../status        the gateway's state, configuration summary and statistics
and the virtual robot's ground truth ``<prefix>/<robot>/truth`` is recorded on /truth.
"""

from __future__ import annotations

import json
from typing import Any

from plumbing.jsonenc import dumps
from plumbing.zenoh_session import NonBlockingPublisher, ZenohSettings, open_session
from gateway.runtime.requests import MAX_PAYLOAD_BYTES, from_key, parse_payload
from gateway.sinks.records import cycle_records

MAX_MESSAGE_BYTES = 16 * MAX_PAYLOAD_BYTES  # 64 KiB: the truth record of 6 joints is ~1 kB, a request <= 4 KiB


def gateway_prefix(settings: ZenohSettings, robot: str) -> str:
    return f"{settings.prefix}/{robot}/gateway"


class GatewayZenoh:
    def __init__(self, settings: ZenohSettings, robot: str, joints: int) -> None:
        self.settings = settings
        self.prefix = gateway_prefix(settings, robot)
        # what the keys need: requests of <= MAX_PAYLOAD_BYTES and the robot's truth records (~1 kB);
        # a 20 MB payload is refused by Zenoh itself, before it is ever held in this process
        self.session = open_session(settings, MAX_MESSAGE_BYTES)
        self.publisher = NonBlockingPublisher(self.session, settings.queue_size)
        self.gateway = None
        self.mcap = None
        self.on_truth = None  # another sink of the truth records (the Foxglove bridge)
        self.joints = joints
        self._decls: list[Any] = []
        s = self.session
        self._decls.append(s.declare_subscriber(f"{self.prefix}/cmd/*", self._on_request))
        self._decls.append(s.declare_subscriber(f"{settings.prefix}/{robot}/truth", self._on_truth))
        self._decls.append(s.declare_queryable(f"{self.prefix}/status", self._on_status))

    def attach(self, gateway, mcap=None, on_truth=None) -> None:
        self.gateway = gateway
        self.mcap = mcap
        self.on_truth = on_truth

    def publish(self, name: str, rec: dict[str, Any]) -> None:
        self.publisher.put(f"{self.prefix}/{name}", rec)

    def publish_cycle(self, cycle: tuple) -> None:
        """One cycle's four keys as one hand-off; the records are made in the publisher's thread."""
        self.publisher.put_expanded(self._cycle_samples, cycle)

    def _cycle_samples(self, cycle: tuple) -> list[tuple[str, dict[str, Any]]]:
        return [(f"{self.prefix}/{name}", rec) for name, rec in cycle_records(cycle)]

    def _on_request(self, sample) -> None:  # runs in a Zenoh thread: only validate and enqueue
        gateway = self.gateway  # once: close() drops it while a late callback may still run
        if gateway is None:
            return
        key = str(sample.key_expr)
        kind = key.rsplit("/", 1)[-1]
        # size and nesting depth bounded before parsing; NaN, Infinity, 1e309 refused (gateway.runtime.requests)
        payload, why = parse_payload(sample.payload.to_bytes())
        if not why:
            req, why = from_key(kind, payload, self.joints)
        if why:  # refused where the cycle logs it: nothing a client sends vanishes unseen
            gateway.request("refused", {"key": key, "reason": why})
            return
        gateway.request(req.kind, req.payload)

    def _on_truth(self, sample) -> None:
        mcap, on_truth = self.mcap, self.on_truth
        if mcap is None and on_truth is None:
            return
        try:
            t = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        n = self.joints
        rec = {"cycle": t["cycle"], **{k: t[k][:n] for k in ("theta", "q", "dtheta", "dq", "ddq", "tau_j")}}
        import time
        if mcap is not None:
            mcap.log("/truth", time.time_ns(), rec)
        if on_truth is not None:
            on_truth(rec)

    def _on_status(self, query) -> None:
        gateway = self.gateway
        if gateway is None:
            return
        query.reply(f"{self.prefix}/status", dumps(gateway.status()))

    def close(self) -> None:
        self.publisher.close()
        for d in self._decls:
            try:
                d.undeclare()
            except Exception:
                pass
        self.session.close()
        # Zenoh's threads may release the callbacks (bound methods of this object) after the
        # interpreter has gone: nothing of the gateway stays reachable from them (nanobind would
        # report its native objects as leaked at exit)
        self.gateway = self.mcap = self.on_truth = None
