"""The gateway's cycle: CAN in -> one sample per robot cycle -> observer -> controller -> CAN out,
driven by the robot's SYNC (never by a free host timer), with a lifecycle and a safety layer.

Lifecycle (ros2_control's): INACTIVE reads, estimates, publishes and logs but sends no torque;
ACTIVE commands torque; FAULT sends the safe command (zero torque, enable off) until re-armed.
Safety: torque and torque-rate limits, stale sensors for N cycles -> FAULT, E-stop, heartbeat.
Sinks (Zenoh, MCAP) take data through bounded queues: nothing they do can block the cycle.
"""

from __future__ import annotations

import enum
import math
import os
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import can
import numpy as np

from drivers.bus import TxMessages  # one Message per ID reused only where send() keeps nothing
from drivers.can_errors import ControllerState, decode_error_frame
from drivers.fast_frames import FastFrames
from drivers.frames import (
    ALIVE_MODULO, FdTorqueCommand, FrameDatabase, GatewayState, Heartbeat, TorqueCommand,
)
from gateway.runtime.assembler import MISSING, CycleAssembler, Sample, SampleFlag
from gateway.runtime.authority import ControlAuthority
from gateway.config import GatewayConfig
from gateway.control.controllers import UnsafeGainError
from gateway.runtime.update import EstimationControl
from robot_model.dynamics import mass_matrix
from gateway.sinks.mcap import McapLog
from gateway.runtime.requests import COMMANDING, MODES, PAYLOAD_REQUESTS, SAFETY_KINDS, Request, quote, validate
from gateway.sinks.records import cycle_publisher
from gateway.control.sampled_loop import sampled_gain_refusal, state_rows
from plumbing.sink_worker import CYCLE_GATE
from gateway.runtime import stages as stg

HEARTBEAT_PHASE = 5
# the flags as plain ints: an IntFlag operation costs microseconds, a cycle tests three
_MISSING = int(MISSING)
_ACCEL_SATURATED = int(SampleFlag.ACCEL_SATURATED)
RECENT_WINDOW = 10_000  # raw latencies kept (benchmarks slice them); percentiles come from the histograms
MAX_PENDING_REQUESTS = 1000  # ordinary requests; past it the newest are refused (counted, one event a cycle)
MAX_PENDING_SAFETY = 1000  # E-stop, disarm, reset beyond the ordinary ones; past it E-stop and disarm still latch
# a sink thread holding the GIL when a frame arrives delays the cycle up to this (benchmarks vary it:
# bench_realtime.py --switch-interval; with MCAP + Zenoh on, SYNC-to-command p99 / misses, 30 s: 200 us
# 407 us / 0.16 %, 100 us 379 us / 0.16 %, 50 us 312 us / 0.04 %, without sinks 262 us / 0.04 %; 60 s:
# 200 us 490 us / 0.31 %, 50 us 318 us / 0.04 %)
GIL_SWITCH_INTERVAL_S = float(os.environ.get("ELASTIC_HIL_SWITCH_INTERVAL_S", "5e-5"))
BUS_RETRY_S = 0.01  # a failed receive: wait this long before the next try
REOPEN_BACKOFF_S = (0.05, 0.1, 0.2, 0.5, 1.0, 2.0)  # a lost adapter: waits between attempts to reopen it
__all__ = ["Gateway", "State", "Request", "MODES", "PAYLOAD_REQUESTS"]  # the request kinds live in gateway.runtime.requests


def gateway_metadata(cfg: GatewayConfig) -> dict[str, dict[str, str]]:
    """What an MCAP records about the gateway that produced it: replay reads sample_timeout_s (the
    live value, after any lock-step override) and resolved_config (the configuration, as JSON)."""
    import json

    return {"gateway": {"config": str(cfg.path), "robot": cfg.nominal.name, "controller": cfg.controller,
                        "layout": cfg.bus.layout, "cycle_hz": str(cfg.bus.cycle_hz),
                        "sample_timeout_s": repr(cfg.safety.sample_timeout_s), "engine": cfg.engine,
                        "resolved_config": json.dumps(cfg.resolved, sort_keys=True, default=str)}}


# our own frames remembered to tell their echoes (udp_multicast loops them back) from a second master's:
# about 1 s of them, so a gateway whose receive queue lags behind a stall (this host: tens of ms) does
# not take its own echoes for another master (16 of them did, and each E-stop heartbeat it then sent
# was one more echo to miss)
RECENT_TX_FRAMES = 2048


class RecentFrames:
    """The last ``size`` (id, data) pairs sent, with O(1) membership (a deque's ``in`` is O(size))."""

    def __init__(self, size: int) -> None:
        self._order: deque[tuple[int, bytes]] = deque()
        self._count: dict[tuple[int, bytes], int] = {}
        self.size = size

    def add(self, can_id: int, data: bytes) -> None:
        key = (can_id, data)
        order, count = self._order, self._count
        order.append(key)
        count[key] = count.get(key, 0) + 1
        if len(order) > self.size:
            old = order.popleft()
            left = count[old] - 1
            if left:
                count[old] = left
            else:
                del count[old]

    def seen(self, can_id: int, data: bytes) -> bool:
        return (can_id, data) in self._count

    def __contains__(self, key: tuple[int, bytes]) -> bool:
        return key in self._count


class State(enum.Enum):
    INACTIVE = "INACTIVE"
    ACTIVE = "ACTIVE"
    FAULT = "FAULT"


_WIRE_STATE = {State.INACTIVE: GatewayState.INACTIVE, State.ACTIVE: GatewayState.ACTIVE, State.FAULT: GatewayState.FAULT}


class LogHistogram:
    """Counts in geometric bins (1 % wide, 0.1 us .. 100 s): percentiles of a run of any length within
    1 % in fixed memory (2085 counts, under 80 kB), where a window of raw samples grew to 46 MB over 600 s."""

    LO, RATIO, BINS = 0.1, 1.01, 2084

    def __init__(self) -> None:
        # a list of Python ints, counted into by add (a numpy element's get and set cost ~0.2 us each,
        # twice a cycle); ``counts`` is the same as an array
        self._counts = [0] * (self.BINS + 1)  # the last bin: everything below LO
        self.n = 0
        self.max = 0.0
        self._log_ratio = math.log(self.RATIO)

    @property
    def counts(self) -> np.ndarray:
        return np.array(self._counts, dtype=np.int64)

    def add(self, v: float) -> None:
        if v > self.LO:
            i = min(int(math.log(v / self.LO) / self._log_ratio), self.BINS - 1)
        else:
            i = self.BINS
        self._counts[i] += 1
        self.n += 1
        if v > self.max:
            self.max = v

    def percentile(self, p: float) -> float:
        """The upper edge of the bin holding the p-th percentile (0 when empty)."""
        if self.n == 0:
            return 0.0
        order = np.concatenate(([self.BINS], np.arange(self.BINS)))  # below LO first
        cum = np.cumsum(self.counts[order])
        j = int(np.searchsorted(cum, p / 100.0 * self.n, side="left"))
        b = order[min(j, self.BINS)]
        return 0.0 if b == self.BINS else min(self.LO * self.RATIO ** (b + 1), self.max)


@dataclass
class Stats:
    cycles: int = 0
    commands_sent: int = 0
    overruns: int = 0
    faults: int = 0
    incomplete_samples: int = 0
    bus_errors: int = 0  # failed receives and sends (an adapter gone, a full TX queue)
    error_frames: int = 0  # the CAN controller's error reports (SocketCAN error frames)
    requests_refused: int = 0  # every *_refused event (bad, in FAULT, E-stop latched, queue full)
    # CPU time of Gateway.run: the whole process (sink threads too) and the cycle's thread alone
    cpu_process_ns: int = 0
    cpu_thread_ns: int = 0
    cpu_cycles: int = 0
    # the whole run as histograms (fixed memory), the last RECENT_WINDOW raw values beside them
    latency_hist: LogHistogram = field(default_factory=LogHistogram)
    compute_hist: LogHistogram = field(default_factory=LogHistogram)
    latency_us: deque[float] = field(default_factory=lambda: deque(maxlen=RECENT_WINDOW))
    compute_us: deque[float] = field(default_factory=lambda: deque(maxlen=RECENT_WINDOW))

    def add(self, latency_us: float | None, compute_us: float) -> None:
        if latency_us is not None:
            self.latency_hist.add(latency_us)
            self.latency_us.append(latency_us)
        self.compute_hist.add(compute_us)
        self.compute_us.append(compute_us)

    def summary(self) -> dict[str, Any]:
        lat, comp = self.latency_hist, self.compute_hist
        return {"cycles": self.cycles, "commands_sent": self.commands_sent, "overruns": self.overruns,
                "faults": self.faults, "incomplete_samples": self.incomplete_samples, "bus_errors": self.bus_errors,
                "error_frames": self.error_frames, "requests_refused": self.requests_refused,
                "latency_us_p50": lat.percentile(50), "latency_us_p99": lat.percentile(99),
                "latency_us_max": lat.max, "compute_us_p50": comp.percentile(50),
                "compute_us_p99": comp.percentile(99),
                "cpu_us_per_cycle": self.cpu_process_ns / 1e3 / max(self.cpu_cycles, 1),
                "cycle_thread_cpu_us_per_cycle": self.cpu_thread_ns / 1e3 / max(self.cpu_cycles, 1)}


class Gateway:
    def __init__(self, config: GatewayConfig, bus: can.BusABC, db: FrameDatabase | None = None,
                 mcap: McapLog | None = None, publish: Callable[[str, Any], None] | None = None,
                 clock: Callable[[], float] = time.time, lockstep: bool = False, listen_only: bool = False,
                 reopen_bus: Callable[[], can.BusABC] | None = None,
                 stage_times: stg.StageTimes | None = None) -> None:
        self.cfg = config
        # per-stage timing of each cycle (gateway.runtime.stages): given, or ELASTIC_HIL_STAGES=1; else off
        self.stages = stage_times if stage_times is not None else stg.from_environment()
        # listen-only (a bus another master drives, a log played back): never a frame out, never ACTIVE
        self.listen_only = listen_only
        # a bus object that died (a USB adapter unplugged) is closed and opened anew by this, with backoff;
        # without it the same object is retried (SocketCAN comes back by itself when its link does)
        self._reopen_bus = reopen_bus
        self._bus_closed = False
        self._reopen_tries = 0
        self._reopen_at_s = 0.0
        # a lock-step robot advances a cycle on its command: INACTIVE then answers every cycle with
        # zero torque and enable off, or the robot would wait out its timeout on each one
        self.lockstep = lockstep
        self.bus = bus
        self.db = db or FrameDatabase()
        self.layout = config.bus.bus_layout
        self.n = config.nominal.n
        self.mcap = mcap
        self.publish = publish
        self._publish_for: Any = None  # the publish that _publish_cycle serves (publish may be replaced)
        self._publish_cycle: Callable[[tuple], None] | None = None
        self.clock = clock
        # the native engine assembles in C++ (gateway/native/assembler.cpp: the reference's samples and
        # counters, tests/parity/test_native_assembler.py); the python engine keeps the readable reference
        if config.engine == "native":
            from gateway.runtime.native_assembler import NativeCycleAssembler
            assembler_type: type = NativeCycleAssembler
        else:
            assembler_type = CycleAssembler
        self.assembler = assembler_type(self.db, self.layout, self.n, config.safety.sample_timeout_s,
                                        config.safety.max_sync_gap)
        self._own_ids = frozenset(self.db.codecs_by_name[name].frame_id for name in self.db.sent_by("GATEWAY"))
        self._recent_tx = RecentFrames(RECENT_TX_FRAMES)  # to tell our echoes from a second master
        # the frame path's generated codec (drivers.fast_frames: the reference's bytes, tests/unit/test_fast_frames.py)
        self._frames = FastFrames.of(self.db)
        self._fd_ids = frozenset(cid for cid, c in self.db.codecs_by_id.items() if c.is_fd)
        self._tx = TxMessages(self._fd_ids)
        kind = config.controller if config.controller != "external" else "none"
        self.core = EstimationControl(config.nominal, 1.0 / config.bus.cycle_hz, kind, config.bandwidth_rad_s,
                                      config.observer_omega_rad_s, config.friction_compensation, config.torque_source,
                                      config.move, config.gains, config.sigma_min_threshold, config.feedforward,
                                      config.gain_scheduling, config.observer_kind, config.bus.layout,
                                      engine=config.engine)
        self.core.design(config.nominal.q_initial_rad)  # now, not in the first cycle
        if not lockstep:  # its thread's start would fall in the first estimated cycle (the first move's plan)
            self.core.start_planner()
        # the cycle never waits for a move's plan in real time; lock-step waits a bounded while, so two
        # runs agree unless planning is very late (then the move starts later, with an event)
        self.core.plan_wait_s = config.safety.sample_timeout_s / 2 if lockstep else 0.0
        self._plans_deferred = 0
        self._move_late = False
        self.state = State.INACTIVE
        self.fault_reason = ""
        self._fault_causes: list[str] = []  # of the present FAULT, first (fault_reason) first
        self.can_controller = ControllerState.ERROR_ACTIVE  # as its error frames report it
        self.stats = Stats()
        # a deque: append and popleft are atomic under the GIL, and an empty check costs nothing,
        # where queue.Queue takes a lock and raises Empty on every cycle
        self.requests: deque[Request] = deque()
        self._cmd_type = FdTorqueCommand if self.layout.fd else TorqueCommand
        self._pack_command = self._frames.packers[self._cmd_type]  # (alive, tau_m, enable) -> (id, data)
        self._unobserved_zeros = (0.0,) * (self.layout.joints - self.n)
        self._last_tau = np.zeros(self.n)
        self._last_tau_list = [0.0] * self.n  # the same, as floats (the rate limit's operand)
        self._zero_list = [0.0] * self.n
        self._zeros_n = np.zeros(self.n)  # what stands in for a value not measured yet (never written)
        self._zeros_n.flags.writeable = False
        self._zeros_3 = np.zeros(3)
        self._zeros_3.flags.writeable = False
        self._torque_limit = np.broadcast_to(config.safety.torque_limit_nm, (self.n,)).tolist()
        self._applied_prev = np.zeros(self.n)
        # the torque the robot holds (its last command that arrived in time) and our last command sent
        self._robot_held = np.zeros(self.n)
        self._sent_tau = np.zeros(self.n)
        self._sent_cycle = -2
        # alive counters of the zero commands answering rejected SYNCs since our last cycle's command
        self._safe_alives: set[int] = set()
        self._stale = 0
        self._hold: dict[str, np.ndarray] = {}
        self._external_tau: np.ndarray | None = None
        self._external_age = 0
        self._rearm_pending = config.safety.auto_arm and not listen_only
        self._estop = False  # latched: only a reset request clears it
        # event heartbeats (re-arm, E-stop) wait for a cycle the schedule has room in (Layout.event_slot)
        self._heartbeat_rearm = self._heartbeat_estop = False
        # set from a client's thread when the queue is past even its safety room: applied first
        self._estop_overflow = False
        self._disarm_overflow = False
        self._refused_full = 0  # ordinary requests refused by a full queue since the last cycle
        ctrl = self.core.controller
        self._design_rows = state_rows(ctrl) if ctrl is not None else None
        self._design_m = np.diag(mass_matrix(config.nominal.model, config.nominal.model.createData(),
                                             config.nominal.q_initial_rad))
        self._last_rx_s = clock()
        self._busy_until_s = self._last_rx_s
        # one controlling client at a time (None: a replay, whose requests were decided live)
        self.authority: ControlAuthority | None = ControlAuthority(
            max(1, round(config.authority.lease_s * config.bus.cycle_hz)), config.authority.required)

    # ---- outside requests (thread-safe: only enqueued here) ---------------------------------
    def request(self, kind: str, payload: dict[str, Any] | None = None) -> bool:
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
        pending = len(self.requests)
        if req.kind in SAFETY_KINDS:
            if pending < MAX_PENDING_REQUESTS + MAX_PENDING_SAFETY:
                self.requests.append(req)
                return True
            if req.kind == "estop":  # never dropped: a flag the next cycle reads first
                self._estop_overflow = True
            elif req.kind == "disarm":
                self._disarm_overflow = True
            else:
                self._refused_full += 1
            return req.kind != "reset"
        if pending >= MAX_PENDING_REQUESTS:
            self._refused_full += 1  # a flooding client is refused, never queued without bound
            return False
        self.requests.append(req)
        return True

    def status(self) -> dict[str, Any]:
        return {"state": self.state.value, "fault_reason": self.fault_reason, "fault_causes": list(self._fault_causes),
                "controller": self.cfg.controller, "can_controller": self.can_controller.value,
                "robot": self.cfg.nominal.name, "joints": self.n, "layout": self.layout.name,
                "frame_errors": self.assembler.errors.__dict__, "gains": self._gains(),
                "control": self.authority.status(self._open_cycle()) if self.authority else None, **self.stats.summary()}

    def _gains(self) -> dict[str, Any]:
        ctrl = self.core.controller
        return {} if ctrl is None else {k: np.asarray(v).tolist() for k, v in ctrl.gains.items()}

    # ---- the loop ----------------------------------------------------------------------------
    def run(self, should_stop: Callable[[], bool], max_cycles: int | None = None, idle_timeout_s: float | None = None) -> None:
        """Serve cycles until ``should_stop()``, ``max_cycles`` samples, or no frame for ``idle_timeout_s``."""
        cpu0, thread0, cycles0 = time.process_time_ns(), time.thread_time_ns(), self.stats.cycles
        try:
            self._run(should_stop, max_cycles, idle_timeout_s)
        finally:  # CPU time per cycle: what load disturbs less than wall time
            CYCLE_GATE.open()
            self.stats.cpu_process_ns += time.process_time_ns() - cpu0
            self.stats.cpu_thread_ns += time.thread_time_ns() - thread0
            self.stats.cpu_cycles += self.stats.cycles - cycles0

    def _run(self, should_stop: Callable[[], bool], max_cycles: int | None, idle_timeout_s: float | None) -> None:
        st = self.stages
        # a sink thread (MCAP, Zenoh) that holds the GIL when a frame arrives would keep the cycle
        # waiting up to CPython's switch interval, 5 ms by default: five cycles
        if sys.getswitchinterval() > GIL_SWITCH_INTERVAL_S or "ELASTIC_HIL_SWITCH_INTERVAL_S" in os.environ:
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        # "here I am": a lock-step robot starts its cycle 0 on it. A gateway that arms by itself also
        # re-arms the robot with it: cycle 0 carries STATUS, so its own re-arm heartbeat would wait a cycle
        self._send_heartbeat(None, rearm=self._rearm_pending)
        self._last_rx_s = self._last_hello_s = self.clock()
        # what every frame reads, looked up once per run (none of it changes while the loop runs; the bus
        # does, after a reopen, so it is read from self): the per-frame path is most of the cycle's frames
        assembler, stats, clock = self.assembler, self.stats, self.clock
        own_ids, sent_by_us = self._own_ids, self._recent_tx.seen
        stale_cycles = self.cfg.safety.stale_cycles
        timeout_open_s = self.cfg.safety.sample_timeout_s / 4
        gated = not self.lockstep
        no_samples: list[Sample] = []  # never appended to: a frame that closes nothing shares it
        while not should_stop():
            if max_cycles is not None and stats.cycles >= max_cycles:
                return
            try:
                msg = self.bus.recv(0.002 if assembler.current is None else timeout_open_s)
            except can.CanError as exc:  # the adapter went away (ENETDOWN, ENODEV, a driver error)
                self._bus_error("receive", exc)
                if self._reopen_bus is not None:
                    self._reopen()
                else:
                    time.sleep(BUS_RETRY_S)  # no frames can come: poll for the bus coming back, not spin
                msg = None
            if msg is not None:
                if st is not None:
                    st.frame(msg.timestamp)
                if msg.is_error_frame:  # the controller's report, not a frame of the contract
                    self._controller_report(msg)
                    msg = None
            # frames are timed by their arrival (the kernel's timestamp on SocketCAN), not by when this
            # loop got to them: a loop held up for a moment does not turn complete cycles into timeouts
            now = (msg.timestamp or clock()) if msg is not None else clock()
            # the deadline rule first, then the frame: a frame that arrives after its cycle's
            # timeout finds the cycle closed (replay applies the same rule to the recorded times).
            # CycleAssembler.poll's own test, here: most frames find the cycle within its timeout
            cur = assembler.current
            samples = (assembler.poll(now) if cur is not None and now - cur.t_sync_s > assembler.timeout_s
                       else no_samples)
            if msg is not None:
                self._last_rx_s = now
                if st is not None:
                    st.mark(stg.DECODE)
                if self.mcap is not None:
                    self._log_frame("/can/rx", msg)
                if st is not None:
                    st.mark(stg.RX_SINK)
                cid = msg.arbitration_id
                if cid in own_ids and not sent_by_us(cid, bytes(msg.data)):
                    assembler.errors.foreign += 1
                    self._second_master("frames with the gateway's own IDs that it did not send")
                closed = assembler.feed(msg, now)
                if closed:
                    samples = samples + closed if samples else closed
                if st is not None:
                    st.mark(stg.DECODE)
                if assembler.sync_rejects_in_row == stale_cycles:  # persists: FAULT, once
                    self._fault(f"{assembler.sync_rejects_in_row} SYNCs in a row rejected, the last: "
                                f"{assembler.last_sync_rejection}")
                alive = assembler.last_rejected_alive
                if alive is not None:
                    assembler.last_rejected_alive = None
                    if self.state is State.FAULT:  # no cycle is served, but the robot gets the safe command
                        self._send(self._cmd_type(alive, (0.0,) * self.layout.joints, False))
                        self._safe_alives.add(alive)  # ours: a robot that takes it is not a second master's
            if samples:
                for s in samples:
                    try:
                        self.process(s)
                    except Exception as exc:  # never die silently with the robot waiting: fault, safe command
                        if self.state is not State.FAULT:
                            print(f"gateway: internal error in cycle {s.cycle}: {exc!r}; FAULT, safe command",
                                  file=sys.stderr, flush=True)
                        self._fault(f"internal error in cycle {s.cycle}: {exc!r}")
                        self._send_command(s.cycle, np.zeros(self.n), enable=False)
                        stats.cycles += 1
                self._busy_until_s = clock()  # silence counts from the end of our own work
            # the sinks' threads wait while a cycle is open (plumbing.sink_worker): none holds the GIL when
            # the cycle's next frame arrives; they run once its command is out. Real time only: lock-step
            # has no deadline, and its lossless MCAP hand-off waits for the sinks
            if gated and assembler.current is not None:
                CYCLE_GATE.busy = True
            elif CYCLE_GATE.busy:
                CYCLE_GATE.open()  # wakes the sinks held off (a cycle closed without a command, lock-step)
            if msg is None:
                self._check_silence(now)
                if stats.cycles == 0 and now - self._last_hello_s > 0.5:
                    self._send_heartbeat(None, rearm=self._rearm_pending)  # repeat until the robot's first cycle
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
        st = self.stages
        if st is not None:
            st.restart()
        self._apply_requests(k)
        if self.mcap is not None and (why := self.mcap.take_failure()):  # the disk failed: said once, run on
            self._event(k, "log_failed", {"path": str(self.mcap.path), "reason": why})
        theta, tau_j, acc = self._with_hold(s)
        flags = int(s.flags)
        if flags & _MISSING:
            self.stats.incomplete_samples += 1
            self._stale += 1
            if self._stale >= self.cfg.safety.stale_cycles:  # in FAULT too: an arm meanwhile does not win
                self._fault(f"sensors stale for {self.cfg.safety.stale_cycles} cycles ({SampleFlag(flags & _MISSING)!r})")
        else:
            self._stale = 0
        self._account_applied(s)
        if theta is None:  # nothing to estimate from yet (classical: no absolute position frame so far)
            # the safe answer wherever an estimated cycle would answer (lock-step, FAULT, a gateway that arms
            # itself: a real-time robot then hears its master every cycle from the first, where a cycle without
            # an answer is a deadline miss to it); an INACTIVE listener stays silent on another master's bus
            if self.lockstep or self.state is State.FAULT or (self._rearm_pending and not self._estop):
                self._send_command(k, np.zeros(self.n), enable=False)
            self._send_event_heartbeat(k)  # an E-stop meanwhile: the robot hears it now, not from cycle 7
            self.stats.cycles += 1
            if st is not None:
                st.end_cycle()
            return
        if st is not None:
            st.mark(stg.REQUESTS)
            self.core.stage_times = st  # the engine times its native call into it
        res = self.core.step(k, theta, tau_j if tau_j is not None else self._zeros_n,
                             acc if acc is not None else self._zeros_3, tau_applied_prev=self._applied_prev,
                             acc_faulted=bool(flags & _ACCEL_SATURATED))
        if st is not None:
            st.mark(stg.GLUE)
            st.split_native()
        tau = res.tau_cmd
        late = self.core.plans_deferred != self._plans_deferred
        if late and not self._move_late:  # one event when a move starts being late, not one a cycle
            self._event(k, "move_late", {"reason": "the move's plan was not done by its start cycle: the "
                                                   "reference holds and the move starts whole, later"})
        self._move_late, self._plans_deferred = late, self.core.plans_deferred
        if self.cfg.controller == "external":
            tau = self._external_torque()
        tau_list = tau.tolist()  # the limits on plain floats: numpy's per-call overhead is most of their cost
        if not all(map(math.isfinite, tau_list)):
            self._fault("controller produced a non-finite torque")
        if self._rearm_pending and not self._estop:
            self._activate(k)  # before the limits: the first command after an arm is ramped too
        limited = self._limit(tau_list)
        send = self.state is State.ACTIVE
        cmd_list = limited if send else self._zero_list
        cmd_tau = np.array(cmd_list)
        if st is not None:
            st.mark(stg.LIMITS)
        # an event heartbeat (re-arm, E-stop) goes before the command, so a robot re-armed in this
        # cycle applies this cycle's command; only in a cycle with room for it (Layout.event_slot).
        # The periodic one (state only: no effect on the robot's cycle) goes after it, with the sinks
        event_heartbeat = self._send_event_heartbeat(k)
        if event_heartbeat and st is not None:
            st.mark(stg.EVENT_HB)
        # the moment the command went to the bus (not when send() returned: the wake-up of a
        # receiver in this process can hold the GIL for a while); None when none is due
        commands = send or self.state is State.FAULT or self.lockstep
        t_command_s = self._send_command(k, cmd_tau, enable=send, tau_list=cmd_list) if commands else None
        if st is not None:
            st.mark(stg.SEND)
        self._last_tau, self._last_tau_list = cmd_tau, cmd_list
        compute = (time.perf_counter() - t_start) * 1e6
        # from the SYNC's arrival to the command's hand-off. Only a cycle that sends a command has a
        # deadline: INACTIVE cycles show their processing time
        latency = ((t_command_s if t_command_s is not None else self.clock()) - s.t_sync_s) * 1e6
        if t_command_s is not None:
            if latency > 1e6 / self.cfg.bus.cycle_hz:
                self.stats.overruns += 1
        self.stats.add(latency if t_command_s is not None else None, compute)
        self.stats.cycles += 1
        self._emit(k, s, theta, tau_j, acc, res, cmd_tau, latency, compute)
        if st is not None:
            st.mark(stg.SINKS)
        if k % 10 == HEARTBEAT_PHASE and not event_heartbeat:
            self._send_heartbeat(k)
            if st is not None:
                st.mark(stg.PERIODIC_HB)
        # the command is out and the cycle's own work done: the sinks may run (plumbing.sink_worker). Not
        # at the send: a sink thread woken then takes the GIL from the hand-off, for a switch interval
        CYCLE_GATE.open()
        if st is not None:
            st.end_cycle()

    def _account_applied(self, s: Sample) -> None:
        """The torque the robot applied in cycle k-1, from its report in cycle k's SYNC: the command
        for k-1 if it arrived in time (else the older one it holds), or zero. The observer's momentum
        balance (De Luca et al. (12)) integrates this torque, so a wrong guess biases it from cycle 0."""
        if s.prev_fresh:
            if self._sent_cycle == s.cycle - 1:
                self._robot_held = self._sent_tau
            elif (s.cycle - 1) % ALIVE_MODULO in self._safe_alives:
                # our zero command answering a SYNC the assembler rejected (a counter jump after an
                # outage): the robot holds zero
                self._robot_held = np.zeros(self.n)
            else:  # the robot took a command for k-1 that we did not send: a second master on the bus
                self.assembler.errors.foreign += 1
                self._second_master("the robot took commands for cycles the gateway did not command")
        self._applied_prev = self._robot_held if s.prev_applied else np.zeros(self.n)

    def _with_hold(self, s: Sample):
        """Missing values are replaced by the last valid ones (flagged in the sample, counted as stale)."""
        hold = self._hold
        theta, tau_j, acc = s.theta, s.tau_j, s.acc
        if theta is None:
            theta = hold.get("theta")
        else:
            hold["theta"] = theta
        if tau_j is None:
            tau_j = hold.get("tau_j")
        else:
            hold["tau_j"] = tau_j
        if acc is None:
            acc = hold.get("acc")
        else:
            hold["acc"] = acc
        return theta, tau_j, acc

    def _limit(self, tau: list[float]) -> list[float]:
        """The torque limit, then (while ACTIVE) the rate limit against the last command sent (N m)."""
        rate = self.cfg.safety.torque_rate_limit_nm_per_cycle
        # the torque limit inside, the rate limit outside; always: the last command is zero after
        # INACTIVE or FAULT, so an (re)arm ramps from zero
        return [min(max(min(max(t, -lim), lim), last - rate), last + rate)
                for t, lim, last in zip(tau, self._torque_limit, self._last_tau_list)]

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
        # no reset of _last_tau: it is the last command sent (zero after INACTIVE or FAULT), so the
        # rate limit ramps from where the robot really is
        self._heartbeat_rearm = True  # sent this cycle, or the next one with room on the bus
        self._event(k, "activated", {})

    def _fault(self, reason: str) -> bool:
        """FAULT with its first cause kept as ``fault_reason``; each new cause is one event (a cause
        that repeats every cycle, like a dead bus, is not). True if the cause was new."""
        self._rearm_pending = False  # a FAULT raised while an arm is pending is not overwritten by it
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

    def _second_master(self, detail: str) -> None:
        """Someone else commands the robot: FAULT, and an E-stop heartbeat, which stops the robot's
        torque whatever commands it takes (ours are zero, the other's may not be). One line per new cause."""
        reason = f"a second master on the bus: {detail}"
        if self._fault(reason):
            print(f"gateway: {reason}; FAULT, E-stop sent to the robot", file=sys.stderr, flush=True)
        self._send(Heartbeat(0, GatewayState.FAULT, False, True))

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

    def _reopen(self) -> None:
        """Close the dead bus object (once; its own errors ignored) and try to open a new one, waiting
        REOPEN_BACKOFF_S between attempts. The FAULT stays: torque again only after a re-arm."""
        from drivers.bus import close_bus

        where = f"{self.cfg.bus.interface}:{self.cfg.bus.channel}"
        if not self._bus_closed:
            close_bus(self.bus)
            self._bus_closed = True
        wait = self._reopen_at_s - time.monotonic()
        if wait > 0:
            time.sleep(min(wait, BUS_RETRY_S))
            return
        try:
            bus = self._reopen_bus()
        except Exception as exc:  # not there yet (unplugged, driver gone): try again later
            delay = REOPEN_BACKOFF_S[min(self._reopen_tries, len(REOPEN_BACKOFF_S) - 1)]
            if self._reopen_tries == 0:
                print(f"gateway: cannot reopen the bus on {where} yet ({exc}); retrying every "
                      f"{REOPEN_BACKOFF_S[0]}..{REOPEN_BACKOFF_S[-1]} s", file=sys.stderr, flush=True)
            self._reopen_tries += 1
            self._reopen_at_s = time.monotonic() + delay
            return
        self.bus, self._bus_closed, self._reopen_tries = bus, False, 0
        print(f"gateway: bus on {where} reopened; FAULT until re-armed", file=sys.stderr, flush=True)
        self._event(self._open_cycle(), "bus_reopened", {"bus": where})

    def _apply_requests(self, k: int) -> None:
        if not (self.requests or self._estop_overflow or self._disarm_overflow or self._refused_full):
            # the common cycle: nothing queued, nothing overflowed (what the loop below does with none)
            if self.authority is not None:
                for kind, payload in self.authority.expire(k):
                    self._event(k, kind, payload)
            self._move_decisions(k)
            return
        if self._estop_overflow:
            self._estop_overflow = False
            self._do_estop(k)
        if self._disarm_overflow:
            self._disarm_overflow = False
            self._do_disarm(k)
        if self._refused_full:
            n_refused, self._refused_full = self._refused_full, 0
            self._event(k, "request_refused", {"reason": f"request queue full: {n_refused} newest ordinary "
                                                         f"requests refused (E-stop, disarm, reset are kept)"})
        before_first_cycle: list[Request] = []
        for kind, payload in self.authority.expire(k) if self.authority else ():
            self._event(k, kind, payload)
        while self.requests:
            r = self.requests.popleft()
            if r.kind == "refused":  # a request that failed validation: torque_refused, ..., request_refused
                what = r.payload.get("kind")
                self._event(k, f"{what}_refused" if what in COMMANDING else "request_refused", r.payload)
                continue
            if self.listen_only and r.kind in ("arm", "torque"):
                self._event(k, "request_refused", {"kind": r.kind, "reason": "listen-only: this gateway never transmits"})
                continue
            if self.state is State.FAULT and r.kind in COMMANDING:
                self._event(k, "request_refused", {"kind": r.kind, "reason": f"in FAULT ({self.fault_reason}): "
                                                   f"only reset and arm are taken", "requested": quote(r.payload)})
                continue
            if r.kind == "setpoint" and self.core.k0 is None:
                # a move starts from the reference the first cycle sets up: one sent while the
                # gateway waited for the robot is applied in the cycle after, not refused
                before_first_cycle.append(r)
                continue
            if self.authority is not None:  # who holds control decides; the payload goes on without its id
                verdict = self.authority.decide(r.kind, r.payload, k)
                for kind, payload in verdict.events:
                    self._event(k, kind, payload)
                if verdict.payload is None:
                    continue
                r = Request(r.kind, verdict.payload)
            if r.kind == "arm":
                if self._estop:
                    self._event(k, "arm_refused", {"reason": "E-stop latched: send a reset request first"})
                    continue
                if self.state is not State.ACTIVE:
                    self._rearm_pending = True
            elif r.kind == "disarm":
                self._do_disarm(k)
                continue
            elif r.kind == "estop":
                self._do_estop(k)
                continue
            elif r.kind == "reset":
                if self._estop:
                    print("gateway: E-stop reset by request (torque again only after an arm)", file=sys.stderr,
                          flush=True)
                self._estop = False
            elif r.kind == "setpoint":
                refusal = self._new_move(k, r.payload)
                if refusal:
                    self._event(k, "setpoint_refused", {"reason": refusal, "requested": quote(r.payload)})
                continue  # accepted: its "setpoint" event comes once its plan passed the torque check
            elif r.kind == "torque":
                tau, refusal = self._external_request(r.payload)
                if refusal:  # the last good torque stays; a client that only sends bad ones goes silent
                    self._event(k, "torque_refused", {"reason": refusal, "requested": quote(r.payload)})
                    continue
                self._external_tau, self._external_age = tau, 0
            elif r.kind == "gains":
                refusal = self._set_gains(r.payload)
                if refusal:  # the old gains stay; one event says which condition and numbers
                    self._event(k, "gains_refused", {"reason": refusal, "requested": quote(r.payload)})
                    continue
            self._event(k, r.kind, r.payload)
        self.requests.extendleft(reversed(before_first_cycle))
        self._move_decisions(k)

    def _do_estop(self, k: int) -> None:
        """E-stop: latched (only a reset request clears it), FAULT, the robot told at once."""
        self._estop = True
        self._rearm_pending = False
        self._fault("E-stop requested")
        self._heartbeat_estop = True  # this cycle's command already has enable off; the robot hears it
        self._event(k, "estop", {})  # in this cycle or the next with room on the bus (Layout.event_slot)

    def _do_disarm(self, k: int) -> None:
        """No torque; from ACTIVE to INACTIVE. A FAULT stays a FAULT (only an arm leaves it)."""
        self._rearm_pending = False
        if self.state is State.ACTIVE:
            self.state = State.INACTIVE
        self._event(k, "disarm", {})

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
        old = ctrl.gains
        schedule = getattr(ctrl, "schedule", None)
        try:
            ctrl.set_gains(payload)
        except (UnsafeGainError, ValueError, TypeError) as e:
            return str(e)
        rows = state_rows(ctrl)
        if rows is None or self._design_rows is None:
            return ""
        nom = self.cfg.nominal
        refusal = sampled_gain_refusal(rows, self._design_rows, nom.B, nom.K, nom.D, self._design_m,
                                       1.0 / self.cfg.bus.cycle_hz, self.cfg.safety.max_gain_ratio)
        if refusal:  # continuous-time stable, but not at the loop rate (or past the bound): the old ones back
            ctrl.set_gains(old)
            if schedule is not None:
                ctrl.schedule = schedule
        return refusal

    def _new_move(self, k: int, p: Any) -> str:
        """A rest-to-rest move from where the reference rests (planned off the cycle, it starts
        PLAN_LEAD_S from now), checked against the limits first (EstimationControl.plan_move); the
        reason it was refused, or ''. {"joint": j, "amplitude_deg": a} moves one joint,
        {"amplitude_deg": [a1, .., an]} all observed joints at once."""
        form = f'{{"joint": 1..{self.n}, "amplitude_deg": deg, "duration_s": s}} or {{"amplitude_deg": [{self.n} deg], ' \
               f'"duration_s": s}}'
        try:
            if not isinstance(p, dict):
                raise ValueError(f"a setpoint is a JSON object {form}, got {p!r}")
            a = p.get("amplitude_deg", 0.0)
            duration = float(p.get("duration_s", 1.0))
            if isinstance(a, list):
                if "joint" in p or len(a) != self.n or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                               for x in a):
                    raise ValueError(f"a multi-joint setpoint is {form}, got {p!r}")
                self.core.plan_move(k, 0, 0.0, duration, amplitudes_rad=np.deg2rad(np.asarray(a, dtype=float)),
                                    tag=(k, p))
            else:
                self.core.plan_move(k, int(p.get("joint", 1)), float(np.deg2rad(float(a))), duration, tag=(k, p))
        except (ValueError, TypeError) as e:
            return str(e)
        return ""

    def _move_decisions(self, k: int) -> None:
        """Moves planned and checked since the last cycle: a `setpoint` event for each accepted one
        (with the cycle it was requested in, which replay re-applies it in, and its start cycle), a
        `setpoint_refused` event for each whose plan broke a limit."""
        for move, tag, k_start, reason in self.core.take_decisions():
            if tag is None:  # the configured move: logged by its config, an event only if refused
                k_req, requested = -1, {"amplitude_deg": np.rad2deg(move.delta(self.n)).tolist(),
                                        "duration_s": move.duration_s, "configured": True}
            else:
                k_req, requested = tag
            if reason:
                self._event(k, "setpoint_refused", {"reason": reason, "requested": requested, "request_cycle": k_req})
            elif tag is not None:
                self._event(k, "setpoint", dict(requested, request_cycle=k_req, start_cycle=k_start))

    # ---- bus out -----------------------------------------------------------------------------
    def _send(self, frame) -> float:
        """Encode and send ``frame``; returns the clock when it was handed to the bus."""
        if self.listen_only:
            return self.clock()
        return self._send_data(*self._frames.encode(frame))

    def _send_data(self, cid: int, data: bytes) -> float:
        """Send one encoded frame; returns the clock when it was handed to the bus."""
        t_s = self.clock()
        self._recent_tx.add(cid, data)
        try:  # straight from (id, data) on a fast-I/O bus, else a Message (drivers.bus.TxMessages)
            self._tx.send(self.bus, cid, data)  # the MCAP log gets (id, data, fd), not the Message
        except can.CanError as exc:
            self._bus_error("send", exc)
            return t_s
        if self.mcap is not None:
            self.mcap.log("/can/tx", self._t_ns(), (cid, data, cid in self._fd_ids))  # formatted by the log's thread (frame_record)
        return t_s

    def _send_command(self, k: int, tau: np.ndarray, enable: bool, tau_list: list[float] | None = None) -> float:
        # joints beyond the observed ones get 0
        full = tuple(tau.tolist() if tau_list is None else tau_list) + self._unobserved_zeros
        if self.listen_only:
            t_s = self.clock()
        else:
            t_s = self._send_data(*self._pack_command(k % ALIVE_MODULO, full, enable))
        self._sent_tau, self._sent_cycle = tau, k
        self._safe_alives.clear()
        self.stats.commands_sent += 1
        return t_s

    def _send_event_heartbeat(self, k: int) -> bool:
        """The event heartbeat due (re-arm, E-stop), in cycle k if it has room for it (Layout.event_slot);
        True if it went out."""
        if not (self._heartbeat_rearm or self._heartbeat_estop) or not self.layout.event_slot(k, "GW_HEARTBEAT"):
            return False
        self._send_heartbeat(k, rearm=self._heartbeat_rearm, estop=self._heartbeat_estop)
        self._heartbeat_rearm = self._heartbeat_estop = False
        return True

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
        if kind.endswith("_refused"):
            self.stats.requests_refused += 1
        if self.mcap is not None:
            self.mcap.log("/events", self._t_ns(), {"cycle": k, "kind": kind, "payload": payload})
        if self.publish is not None:
            self.publish("events", {"cycle": k, "kind": kind, "payload": payload})

    def _emit(self, k, s, theta, tau_j, acc, res, tau, latency, compute) -> None:
        """One tuple of the cycle's own objects to each sink: the dicts and JSON are made in the sinks'
        threads (gateway.sinks.records), not on the cycle."""
        if self.publish is not self._publish_for:
            self._publish_for = self.publish
            self._publish_cycle = cycle_publisher(self.publish) if self.publish is not None else None
        if self.mcap is None and self._publish_cycle is None:
            return
        est = res.estimate
        c = (k, theta, tau_j, acc, int(s.flags), est.xi, est.ddq, est.sigma_min, res.acc_flagged, tau, res.q_d,
             self.state.value, self.cfg.controller, self._applied_prev, latency, compute, self.stats.overruns,
             self.assembler.errors.total(), self.n)
        if self.mcap is not None:
            self.mcap.log_cycle(self._t_ns(), c)
        if self._publish_cycle is not None:
            self._publish_cycle(c)
