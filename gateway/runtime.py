"""The gateway's cycle: CAN in -> one sample per robot cycle -> observer -> controller -> CAN out,
driven by the robot's SYNC (never by a free host timer), with a lifecycle and a safety layer.

Lifecycle (ros2_control's): INACTIVE reads, estimates, publishes and logs but sends no torque;
ACTIVE commands torque; FAULT sends the safe command (zero torque, enable off) until re-armed.
Safety: torque and torque-rate limits, stale sensors for N cycles -> FAULT, E-stop, heartbeat.
Sinks (Zenoh, MCAP) take data through bounded queues: nothing they do can block the cycle.
"""

from __future__ import annotations

import enum
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import can
import numpy as np

from drivers.can_errors import ControllerState, decode_error_frame
from drivers.frames import (
    ALIVE_MODULO, FdTorqueCommand, FrameDatabase, GatewayState, Heartbeat, RobotMode, TorqueCommand,
)
from gateway.assembler import MISSING, CycleAssembler, Sample, SampleFlag
from gateway.config import GatewayConfig
from gateway.control import UnsafeGainError
from gateway.estimation import EstimationControl
from gateway.mcap_log import McapLog

HEARTBEAT_PHASE = 5
STATS_WINDOW = 600_000
MAX_PENDING_REQUESTS = 1000
GIL_SWITCH_INTERVAL_S = 2e-4
BUS_RETRY_S = 0.01  # a failed receive: wait this long before the next try
MODES = ("arm", "disarm", "estop")  # requests without a payload (cmd/mode on Zenoh)
PAYLOAD_REQUESTS = ("setpoint", "gains", "torque")  # requests that carry a JSON object


def gateway_metadata(cfg: GatewayConfig) -> dict[str, dict[str, str]]:
    """What an MCAP records about the gateway that produced it (replay reads sample_timeout_s)."""
    return {"gateway": {"config": str(cfg.path), "robot": cfg.nominal.name, "controller": cfg.controller,
                        "layout": cfg.bus.layout, "cycle_hz": str(cfg.bus.cycle_hz),
                        "sample_timeout_s": repr(cfg.safety.sample_timeout_s), "engine": cfg.engine}}


class State(enum.Enum):
    INACTIVE = "INACTIVE"
    ACTIVE = "ACTIVE"
    FAULT = "FAULT"


_WIRE_STATE = {State.INACTIVE: GatewayState.INACTIVE, State.ACTIVE: GatewayState.ACTIVE, State.FAULT: GatewayState.FAULT}


@dataclass
class Stats:
    cycles: int = 0
    commands_sent: int = 0
    overruns: int = 0
    faults: int = 0
    incomplete_samples: int = 0
    bus_errors: int = 0  # failed receives and sends (an adapter gone, a full TX queue)
    error_frames: int = 0  # the CAN controller's error reports (SocketCAN error frames)
    # the last 10 minutes at 1 kHz: percentiles of a long run without memory that grows for ever
    latency_us: deque[float] = field(default_factory=lambda: deque(maxlen=STATS_WINDOW))
    compute_us: deque[float] = field(default_factory=lambda: deque(maxlen=STATS_WINDOW))

    def summary(self) -> dict[str, Any]:
        lat = np.asarray(self.latency_us) if self.latency_us else np.zeros(1)
        comp = np.asarray(self.compute_us) if self.compute_us else np.zeros(1)
        return {"cycles": self.cycles, "commands_sent": self.commands_sent, "overruns": self.overruns,
                "faults": self.faults, "incomplete_samples": self.incomplete_samples, "bus_errors": self.bus_errors,
                "error_frames": self.error_frames,
                "latency_us_p50": float(np.percentile(lat, 50)), "latency_us_p99": float(np.percentile(lat, 99)),
                "latency_us_max": float(lat.max()), "compute_us_p50": float(np.percentile(comp, 50)),
                "compute_us_p99": float(np.percentile(comp, 99))}


@dataclass(frozen=True)
class Request:
    """A request from outside the cycle (Zenoh), applied between cycles and logged on /events."""

    kind: str  # arm | disarm | estop | setpoint | gains | torque
    payload: dict[str, Any]


class Gateway:
    def __init__(self, config: GatewayConfig, bus: can.BusABC, db: FrameDatabase | None = None,
                 mcap: McapLog | None = None, publish: Callable[[str, Any], None] | None = None,
                 clock: Callable[[], float] = time.time, lockstep: bool = False) -> None:
        self.cfg = config
        # a lock-step robot advances a cycle on its command: INACTIVE then answers every cycle with
        # zero torque and enable off, or the robot would wait out its timeout on each one
        self.lockstep = lockstep
        self.bus = bus
        self.db = db or FrameDatabase()
        self.layout = config.bus.bus_layout
        self.n = config.nominal.n
        self.mcap = mcap
        self.publish = publish
        self.clock = clock
        self.assembler = CycleAssembler(self.db, self.layout, self.n, config.safety.sample_timeout_s)
        kind = config.controller if config.controller != "external" else "none"
        self.core = EstimationControl(config.nominal, 1.0 / config.bus.cycle_hz, kind, config.bandwidth_rad_s,
                                      config.observer_omega_rad_s, config.friction_compensation, config.torque_source,
                                      config.move, config.gains, config.sigma_min_threshold, config.feedforward,
                                      config.gain_scheduling, engine=config.engine)
        self.core.design(config.nominal.q_initial_rad)  # now, not in the first cycle
        self.state = State.INACTIVE
        self.fault_reason = ""
        self._fault_causes: list[str] = []  # of the present FAULT, first (fault_reason) first
        self.can_controller = ControllerState.ERROR_ACTIVE  # as its error frames report it
        self.stats = Stats()
        # a deque: append and popleft are atomic under the GIL, and an empty check costs nothing,
        # where queue.Queue takes a lock and raises Empty on every cycle
        self.requests: deque[Request] = deque()
        self._cmd_type = FdTorqueCommand if self.layout.fd else TorqueCommand
        self._unobserved_zeros = (0.0,) * (self.layout.joints - self.n)
        self._last_tau = np.zeros(self.n)
        self._torque_limit = np.broadcast_to(config.safety.torque_limit_nm, (self.n,)).tolist()
        self._applied_prev = np.zeros(self.n)
        self._stale = 0
        self._hold: dict[str, np.ndarray] = {}
        self._external_tau: np.ndarray | None = None
        self._external_age = 0
        self._rearm_pending = config.safety.auto_arm
        self._estop = False
        self._last_rx_s = clock()
        self._busy_until_s = self._last_rx_s

    # ---- outside requests (thread-safe: only enqueued here) ---------------------------------
    def request(self, kind: str, payload: dict[str, Any] | None = None) -> bool:
        if len(self.requests) >= MAX_PENDING_REQUESTS:
            return False  # a flooding client is refused, never queued without bound
        self.requests.append(Request(kind, payload or {}))
        return True

    def status(self) -> dict[str, Any]:
        return {"state": self.state.value, "fault_reason": self.fault_reason, "fault_causes": list(self._fault_causes),
                "controller": self.cfg.controller, "can_controller": self.can_controller.value,
                "robot": self.cfg.nominal.name, "joints": self.n, "layout": self.layout.name,
                "frame_errors": self.assembler.errors.__dict__, "gains": self._gains(), **self.stats.summary()}

    def _gains(self) -> dict[str, Any]:
        ctrl = self.core.controller
        return {} if ctrl is None else {k: np.asarray(v).tolist() for k, v in ctrl.gains.items()}

    # ---- the loop ----------------------------------------------------------------------------
    def run(self, should_stop: Callable[[], bool], max_cycles: int | None = None, idle_timeout_s: float | None = None) -> None:
        """Serve cycles until ``should_stop()``, ``max_cycles`` samples, or no frame for ``idle_timeout_s``."""
        # a sink thread (MCAP, Zenoh) that holds the GIL when a frame arrives would keep the cycle
        # waiting up to CPython's switch interval, 5 ms by default: five cycles
        if sys.getswitchinterval() > GIL_SWITCH_INTERVAL_S:
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        self._send_heartbeat(None)  # "here I am": a lock-step robot starts its cycle 0 on it
        self._last_rx_s = self._last_hello_s = self.clock()
        while not should_stop():
            if max_cycles is not None and self.stats.cycles >= max_cycles:
                return
            try:
                msg = self.bus.recv(0.002 if self.assembler.current is None else self.cfg.safety.sample_timeout_s / 4)
            except can.CanError as exc:  # the adapter went away (ENETDOWN, ENODEV, a driver error)
                self._bus_error("receive", exc)
                time.sleep(BUS_RETRY_S)  # no frames can come: poll for the bus coming back, not spin
                msg = None
            if msg is not None and msg.is_error_frame:  # the controller's report, not a frame of the contract
                self._controller_report(msg)
                msg = None
            # frames are timed by their arrival (the kernel's timestamp on SocketCAN), not by when this
            # loop got to them: a loop held up for a moment does not turn complete cycles into timeouts
            now = (msg.timestamp or self.clock()) if msg is not None else self.clock()
            # the deadline rule first, then the frame: a frame that arrives after its cycle's
            # timeout finds the cycle closed (replay applies the same rule to the recorded times)
            samples: list[Sample] = self.assembler.poll(now)
            if msg is not None:
                self._last_rx_s = now
                self._log_frame("/can/rx", msg)
                samples += self.assembler.feed(msg, now)
            for s in samples:
                try:
                    self.process(s)
                except Exception as exc:  # never die silently with the robot waiting: fault, safe command
                    if self.state is not State.FAULT:
                        print(f"gateway: internal error in cycle {s.cycle}: {exc!r}; FAULT, safe command",
                              file=sys.stderr, flush=True)
                    self._fault(f"internal error in cycle {s.cycle}: {exc!r}")
                    self._send_command(s.cycle, np.zeros(self.n), enable=False)
                    self.stats.cycles += 1
            if samples:
                self._busy_until_s = self.clock()  # silence counts from the end of our own work
            if msg is None:
                self._check_silence(now)
                if self.stats.cycles == 0 and now - self._last_hello_s > 0.5:
                    self._send_heartbeat(None)  # repeat "here I am" until the robot's first cycle arrives
                    self._last_hello_s = now
                if idle_timeout_s is not None and now - self._last_rx_s > idle_timeout_s:
                    return

    def _check_silence(self, now: float) -> None:
        period = 1.0 / self.cfg.bus.cycle_hz
        # the robot's pace: 1 ms in real time; in lock-step up to its own timeout per cycle (the
        # gateway's sample timeout is set from it), so silence means several of those
        limit = (self.cfg.safety.stale_cycles + 1) * period + 4 * self.cfg.safety.sample_timeout_s
        if self.state is State.ACTIVE and now - max(self._last_rx_s, self._busy_until_s) > limit:
            self._fault(f"robot silent for more than {self.cfg.safety.stale_cycles} cycles")
            self._send_heartbeat(None)

    # ---- one cycle ---------------------------------------------------------------------------
    def process(self, s: Sample) -> None:
        k = s.cycle
        t_start = time.perf_counter()
        self._apply_requests(k)
        theta, tau_j, acc = self._with_hold(s)
        if s.flags & MISSING:
            self.stats.incomplete_samples += 1
            self._stale += 1
            if self._stale >= self.cfg.safety.stale_cycles and self.state is not State.FAULT:
                self._fault(f"sensors stale for {self._stale} cycles ({SampleFlag(s.flags & MISSING)!r})")
        else:
            self._stale = 0
        if theta is None:
            self.stats.cycles += 1
            return  # nothing to estimate from yet
        res = self.core.step(k, theta, tau_j if tau_j is not None else np.zeros(self.n),
                             acc if acc is not None else np.zeros(3), tau_applied_prev=self._applied_prev)
        tau = res.tau_cmd
        if self.cfg.controller == "external":
            tau = self._external_torque()
        if not np.all(np.isfinite(tau)):
            self._fault("controller produced a non-finite torque")
        tau = self._limit(tau)
        if self._rearm_pending and not self._estop:
            self._activate(k)
        send = self.state is State.ACTIVE
        cmd_tau = tau if send else np.zeros(self.n)
        # the moment the command went to the bus (not when send() returned: the wake-up of a
        # receiver in this process can hold the GIL for a while); None when none is due
        commands = send or self.state is State.FAULT or self.lockstep
        t_command_s = self._send_command(k, cmd_tau, enable=send) if commands else None
        robot_running = self.assembler.robot_status is None or self.assembler.robot_status.mode is RobotMode.RUNNING
        self._applied_prev = cmd_tau if (send and robot_running) else np.zeros(self.n)
        self._last_tau = cmd_tau
        if k % 10 == HEARTBEAT_PHASE:
            self._send_heartbeat(k)
        compute = (time.perf_counter() - t_start) * 1e6
        # from the SYNC's arrival to the command's hand-off. Only a cycle that sends a command has a
        # deadline: INACTIVE cycles show their processing time
        latency = ((t_command_s if t_command_s is not None else self.clock()) - s.t_sync_s) * 1e6
        if t_command_s is not None:
            if latency > 1e6 / self.cfg.bus.cycle_hz:
                self.stats.overruns += 1
            self.stats.latency_us.append(latency)
        self.stats.compute_us.append(compute)
        self.stats.cycles += 1
        self._emit(k, s, theta, tau_j, acc, res, cmd_tau, latency, compute)

    def _with_hold(self, s: Sample):
        """Missing values are replaced by the last valid ones (flagged in the sample, counted as stale)."""
        out = []
        for name in ("theta", "tau_j", "acc"):
            v = getattr(s, name)
            if v is None:
                v = self._hold.get(name)
            else:
                self._hold[name] = v
            out.append(v)
        return out

    def _limit(self, tau: np.ndarray) -> np.ndarray:
        """The torque limit, then (while ACTIVE) the rate limit against the last command sent."""
        rate = self.cfg.safety.torque_rate_limit_nm_per_cycle
        out = [min(max(t, -lim), lim) for t, lim in zip(tau.tolist(), self._torque_limit)]
        if self.state is State.ACTIVE:
            out = [min(max(t, last - rate), last + rate) for t, last in zip(out, self._last_tau.tolist())]
        return np.array(out)

    def _external_torque(self) -> np.ndarray:
        self._external_age += 1
        if self._external_tau is None:
            return np.zeros(self.n)
        if self._external_age > self.cfg.safety.external_timeout_cycles and self.state is State.ACTIVE:
            self._fault(f"external controller silent for {self._external_age} cycles")
        return self._external_tau

    def _activate(self, k: int) -> None:
        self.state = State.ACTIVE
        self._rearm_pending = False
        self.fault_reason = ""
        self._fault_causes = []
        self._stale = 0
        self._last_tau = np.zeros(self.n)  # ramp up from zero through the rate limit
        self._send_heartbeat(k, rearm=True)
        self._event(k, "activated", {})

    def _fault(self, reason: str) -> bool:
        """FAULT with its first cause kept as ``fault_reason``; each new cause is one event (a cause
        that repeats every cycle, like a dead bus, is not). True if the cause was new."""
        if self.state is State.FAULT and reason in self._fault_causes:
            return False
        if self.state is not State.FAULT:
            self.stats.faults += 1
            self.fault_reason = reason
            self._fault_causes = []
        self.state = State.FAULT
        self._fault_causes.append(reason)
        self._event(self._open_cycle(), "fault", {"reason": reason})
        return True

    def _open_cycle(self) -> int:
        """The cycle being assembled, for events raised outside a cycle's processing (-1: none)."""
        return self.assembler.current.cycle if self.assembler.current else -1

    def _controller_report(self, msg: can.Message) -> None:
        """A SocketCAN error frame: counted; a change of the controller's state is one event; bus-off
        is a FAULT (nothing we send reaches the robot until the controller restarts)."""
        self.stats.error_frames += 1
        report = decode_error_frame(msg.arbitration_id, bytes(msg.data))
        if report.state is None or report.state is self.can_controller:
            return
        self.can_controller = report.state
        self._event(self._open_cycle(), "can_controller",
                    {"state": report.state.value, "classes": list(report.classes)})
        if report.state is ControllerState.BUS_OFF:
            reason = f"CAN controller bus-off on {self.cfg.bus.interface}:{self.cfg.bus.channel}"
            print(f"gateway: {reason}; FAULT (torque again only after a re-arm)", file=sys.stderr, flush=True)
            self._fault(reason)

    def _bus_error(self, direction: str, exc: Exception) -> None:
        """A failed receive or send: FAULT (the robot's watchdog zeroes its torque when our commands
        stop), one line on stderr per new cause, the count in the stats."""
        self.stats.bus_errors += 1
        reason = f"bus {direction} failed on {self.cfg.bus.interface}:{self.cfg.bus.channel}: {exc}"
        if self._fault(reason):
            print(f"gateway: {reason}; FAULT, retrying the bus (torque again only after a re-arm)",
                  file=sys.stderr, flush=True)

    def _apply_requests(self, k: int) -> None:
        before_first_cycle: list[Request] = []
        while self.requests:
            r = self.requests.popleft()
            if r.kind == "setpoint" and self.core.k0 is None:
                # a move starts from the reference the first cycle sets up: one sent while the
                # gateway waited for the robot is applied in the cycle after, not refused
                before_first_cycle.append(r)
                continue
            if r.kind == "arm":
                self._rearm_pending = True
                self._estop = False
            elif r.kind == "disarm":
                self.state = State.INACTIVE
                self._rearm_pending = False
            elif r.kind == "estop":
                self._estop = True
                self._rearm_pending = False
                self._fault("E-stop requested")
                self._send_heartbeat(k, estop=True)
            elif r.kind == "setpoint":
                refusal = self._new_move(k, r.payload)
                if refusal:
                    self._event(k, "setpoint_refused", {"reason": refusal, "requested": r.payload})
                    continue
            elif r.kind == "torque":
                tau, refusal = self._external_request(r.payload)
                if refusal:  # the last good torque stays; a client that only sends bad ones goes silent
                    self._event(k, "torque_refused", {"reason": refusal, "requested": r.payload})
                    continue
                self._external_tau, self._external_age = tau, 0
            elif r.kind == "refused":  # a request the Zenoh side could not read
                self._event(k, "request_refused", r.payload)
                continue
            elif r.kind == "gains":
                refusal = self._set_gains(r.payload)
                if refusal:  # the old gains stay; one event says which condition and numbers
                    self._event(k, "gains_refused", {"reason": refusal, "requested": r.payload})
                    continue
            self._event(k, r.kind, r.payload)
        self.requests.extendleft(reversed(before_first_cycle))

    def _external_request(self, payload: Any) -> tuple[np.ndarray | None, str]:
        """An external controller's torque request: (tau_m over the observed joints, '') or (None, why not)."""
        tau = payload.get("tau_m") if isinstance(payload, dict) else None
        if not isinstance(tau, list) or len(tau) != self.n or not all(
                isinstance(t, (int, float)) and not isinstance(t, bool) for t in tau):
            return None, f"a torque request is {{\"tau_m\": [{self.n} numbers, N m]}}, got {payload!r}"
        return np.asarray(tau, dtype=float), ""

    def _set_gains(self, payload: Any) -> str:
        """Apply a run-time gain change to the active controller; the reason it was refused, or ''."""
        ctrl = self.core.controller
        if ctrl is None:
            return f"no controller takes gains (controller {self.cfg.controller!r})"  # designed before the first cycle
        if not isinstance(payload, dict):
            return f"gains must be a JSON object of gain name to per-joint values, got {payload!r}"
        try:
            ctrl.set_gains(payload)
        except (UnsafeGainError, ValueError, TypeError) as e:
            return str(e)
        return ""

    def _new_move(self, k: int, p: Any) -> str:
        """A rest-to-rest move from where the reference will be when it starts (PLAN_LEAD_S from
        now: it is planned off the cycle meanwhile); the reason it was refused, or ''."""
        try:
            if not isinstance(p, dict):
                raise ValueError(f"a setpoint is a JSON object {{joint, amplitude_deg, duration_s}}, got {p!r}")
            self.core.plan_move(k, int(p.get("joint", 1)), float(np.deg2rad(float(p.get("amplitude_deg", 0.0)))),
                                float(p.get("duration_s", 1.0)))
        except (ValueError, TypeError) as e:
            return str(e)
        return ""

    # ---- bus out -----------------------------------------------------------------------------
    def _send(self, frame) -> float:
        """Encode and send ``frame``; returns the clock when it was handed to the bus."""
        cid, data = self.db.encode(frame)
        codec = self.db.codecs_by_id[cid]
        msg = can.Message(arbitration_id=cid, data=data, is_extended_id=False, is_fd=codec.is_fd,
                          bitrate_switch=codec.is_fd)
        t_s = self.clock()
        try:
            self.bus.send(msg)
        except can.CanError as exc:
            self._bus_error("send", exc)
            return t_s
        self._log_frame("/can/tx", msg)
        return t_s

    def _send_command(self, k: int, tau: np.ndarray, enable: bool) -> float:
        full = tuple(tau.tolist()) + self._unobserved_zeros  # joints beyond the observed ones get 0
        t_s = self._send(self._cmd_type(k % ALIVE_MODULO, full, enable))
        self.stats.commands_sent += 1
        return t_s

    def _send_heartbeat(self, k: int | None, rearm: bool = False, estop: bool = False) -> None:
        alive = 0 if k is None else k % ALIVE_MODULO
        self._send(Heartbeat(alive, _WIRE_STATE[self.state], rearm, estop or self._estop))

    # ---- sinks -------------------------------------------------------------------------------
    def _t_ns(self) -> int:
        return time.time_ns()

    def _log_frame(self, topic: str, msg: can.Message) -> None:
        if self.mcap is not None:
            t_ns = int(msg.timestamp * 1e9) if topic == "/can/rx" and msg.timestamp else self._t_ns()
            self.mcap.log(topic, t_ns, msg)  # formatted by the log's thread (frame_record)

    def _event(self, k: int, kind: str, payload: dict[str, Any]) -> None:
        if self.mcap is not None:
            self.mcap.log("/events", self._t_ns(), {"cycle": k, "kind": kind, "payload": payload})
        if self.publish is not None:
            self.publish("events", {"cycle": k, "kind": kind, "payload": payload})

    def _emit(self, k, s, theta, tau_j, acc, res, tau, latency, compute) -> None:
        if self.mcap is None and self.publish is None:
            return
        n = self.n
        xi = res.estimate.xi
        sig = res.estimate.sigma_min
        recs = {
            "measurement": {"cycle": k, "theta": theta, "tau_j": tau_j if tau_j is not None else np.zeros(n),
                            "acc": acc if acc is not None else np.zeros(3), "flags": int(s.flags)},
            "estimate": {"cycle": k, "theta": xi[:n], "q": xi[n:2 * n], "dtheta": xi[2 * n:3 * n], "dq": xi[3 * n:],
                         "ddq": res.estimate.ddq, "sigma_min": sig if np.isfinite(sig) else -1.0},
            "command": {"cycle": k, "tau_m": tau, "q_d": res.q_d, "mode": self.state.value,
                        "controller": self.cfg.controller},
            "diagnostics": {"cycle": k, "latency_us": latency, "compute_us": compute, "overruns": self.stats.overruns,
                            "frame_errors": self.assembler.errors.total(), "state": self.state.value},
        }
        t = self._t_ns()
        for name, rec in recs.items():
            if self.mcap is not None:
                self.mcap.log(f"/{name}", t, rec)
            if self.publish is not None:
                self.publish(name, rec)
