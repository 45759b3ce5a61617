"""The gateway's cycle: CAN in -> one sample per robot cycle -> estimation and control -> CAN out,
driven by the robot's SYNC (never by a free host timer).

One cycle is read -> update -> write (ros2_control's order): the assembler closes a sample from the
frames (read), ``EstimationControl.step`` estimates and computes the command (update), the
supervisor's limits and lifecycle decide what goes out and the bus port sends it (write). The parts:
gateway.runtime.supervisor (lifecycle, E-stop latch, stale rule, limits), gateway.runtime.bus_port
(the bus), gateway.runtime.request_desk (requests, one handler per kind). Sinks (Zenoh, MCAP) take
data through bounded queues: nothing they do can block the cycle.
"""

from __future__ import annotations

import math
import os
import sys
import time
from dataclasses import replace
from typing import Any, Callable

import can
import numpy as np

from drivers.frames import ALIVE_MODULO
from drivers.codec import FrameDatabase
from gateway.config import GatewayConfig
from gateway.runtime import stages as stg
from gateway.runtime.assembler import CycleAssembler, Sample, SampleFlag
from gateway.runtime.authority import ControlAuthority
from gateway.runtime.bus_port import BusPort
from gateway.runtime.request_desk import GainCheck, RequestQueue, apply_requests
from gateway.runtime.requests import MODES, PAYLOAD_REQUESTS, Request
from gateway.runtime.stats import Stats
from gateway.runtime.supervisor import WIRE_STATE, State, Supervisor
from gateway.runtime.update import CycleResult, EstimationControl, EstimationSettings
from gateway.sinks.mcap_client import McapLog
from gateway.sinks.records import CycleRecord
from gateway.sinks.base import cycle_publisher
from plumbing.cycle_gate import CYCLE_GATE

HEARTBEAT_PHASE = 5  # the periodic heartbeat goes out in cycles k with k % 10 == HEARTBEAT_PHASE
_ACCEL_SATURATED = int(SampleFlag.ACCEL_SATURATED)  # a plain int: an IntFlag operation costs microseconds
# a sink thread holding the GIL when a frame arrives delays the cycle up to this (CPython's default is
# 5 ms: five cycles); bench_realtime.py --switch-interval measures the choice
GIL_SWITCH_INTERVAL_S = float(os.environ.get("ELASTIC_HIL_SWITCH_INTERVAL_S", "5e-5"))
__all__ = ["Gateway", "State", "Request", "MODES", "PAYLOAD_REQUESTS", "gateway_metadata"]


def gateway_metadata(cfg: GatewayConfig) -> dict[str, dict[str, str]]:
    """What an MCAP records about the gateway that produced it: replay reads sample_timeout_s (the
    live value, after any lock-step override) and resolved_config (the configuration, as JSON)."""
    import json

    return {"gateway": {"config": str(cfg.path), "robot": cfg.nominal.name, "controller": cfg.controller.kind,
                        "layout": cfg.bus.layout, "cycle_hz": str(cfg.bus.cycle_hz),
                        "sample_timeout_s": repr(cfg.safety.sample_timeout_s), "engine": cfg.engine,
                        "resolved_config": json.dumps(cfg.resolved, sort_keys=True, default=str)}}


class ExternalTorque:
    """The last torque an external controller sent (``controller: external``) and its age in cycles."""

    def __init__(self, n: int) -> None:
        self.tau: np.ndarray | None = None
        self.age = 0
        self._zeros = np.zeros(n)

    def set(self, tau: np.ndarray) -> None:
        self.tau, self.age = tau, 0

    def next(self) -> tuple[np.ndarray, int]:
        """This cycle's torque (zero before the first request) and its age."""
        self.age += 1
        return (self._zeros if self.tau is None else self.tau), self.age


class Gateway:
    """One gateway on one bus. ``lockstep``: the robot advances a cycle on its command, so INACTIVE
    answers every cycle with zero torque and enable off (or the robot would wait out its timeout on
    each one). ``listen_only``: never a frame out, never ACTIVE. ``reopen_bus``: opens a new bus
    object for one that died (a USB adapter unplugged)."""

    def __init__(self, config: GatewayConfig, bus: can.BusABC, db: FrameDatabase | None = None,
                 mcap: McapLog | None = None, publish: Callable[[str, Any], None] | None = None,
                 clock: Callable[[], float] = time.time, lockstep: bool = False, listen_only: bool = False,
                 reopen_bus: Callable[[], can.BusABC] | None = None,
                 stage_times: stg.StageTimes | None = None) -> None:
        self.cfg = config
        # per-stage timing of each cycle (gateway.runtime.stages): given, or ELASTIC_HIL_STAGES=1; else off
        self.stages = stage_times if stage_times is not None else stg.from_environment()
        self.listen_only, self.lockstep = listen_only, lockstep
        self.db = db or FrameDatabase()
        self.layout = config.bus.bus_layout
        self.n = n = config.nominal.n
        self.mcap = mcap
        self.publish = publish
        self._publish_for: Any = None  # the publish that _publish_cycle serves (publish may be replaced)
        self._publish_cycle: Callable[[CycleRecord], None] | None = None
        self.clock = clock
        self.stats = Stats()
        self.supervisor = Supervisor(config.safety, n, config.safety.auto_arm and not listen_only, self.stats,
                                     self.event, self._open_cycle)
        self.port = BusPort(bus, self.db, self.layout, n, f"{config.bus.interface}:{config.bus.channel}",
                            supervisor=self.supervisor, stats=self.stats, event=self.event,
                            open_cycle=self._open_cycle, clock=clock, mcap=mcap, listen_only=listen_only,
                            reopen_bus=reopen_bus)
        # the native engine assembles in C++ (gateway/native: the reference's samples and counters,
        # tests/parity/test_native_assembler.py); the python engine keeps the readable reference
        if config.engine == "native":
            from gateway.runtime.native_assembler import NativeCycleAssembler
            assembler_type: type = NativeCycleAssembler
        else:
            assembler_type = CycleAssembler
        self.assembler = assembler_type(self.db, self.layout, n, config.safety.sample_timeout_s,
                                        config.safety.max_sync_gap)
        ctl = config.controller  # an external controller's torque comes from a client: no design here
        ctl = replace(ctl, kind="none") if ctl.kind == "external" else ctl
        self.core = EstimationControl(config.nominal, EstimationSettings(
            1.0 / config.bus.cycle_hz, ctl, config.observer, config.move, config.bus.layout, config.engine))
        self.core.design(config.nominal.q_initial_rad)  # now, not in the first cycle
        if not lockstep:  # its thread's start would fall in the first estimated cycle (the first move's plan)
            self.core.start_planner()
        # the cycle never waits for a move's plan in real time; lock-step waits a bounded while, so two
        # runs agree unless planning is very late (then the move starts later, with an event)
        self.core.plan_wait_s = config.safety.sample_timeout_s / 2 if lockstep else 0.0
        self._plans_deferred = 0
        self._move_late = False
        self.request_queue = RequestQueue(n)
        self.requests = self.request_queue.pending
        self.external = ExternalTorque(n)
        self.gain_check = GainCheck(self)
        # one controlling client at a time (None: a replay, whose requests were decided live)
        self.authority: ControlAuthority | None = ControlAuthority(
            max(1, round(config.authority.lease_s * config.bus.cycle_hz)), config.authority.required)
        self._last_tau = np.zeros(n)
        self._last_tau_list = [0.0] * n  # the same, as floats (the rate limit's operand)
        self._zero_list = [0.0] * n
        self._zeros_n = np.zeros(n)  # what stands in for a value not measured yet (never written)
        self._zeros_n.flags.writeable = False
        self._zeros_3 = np.zeros(3)
        self._zeros_3.flags.writeable = False
        self._applied_prev = np.zeros(n)
        self._robot_held = np.zeros(n)  # the torque the robot holds: its last command that arrived in time
        self._robot_applying = False  # since the last arm, the robot has applied an enabled command of ours
        self._hold: dict[str, np.ndarray] = {}
        self._stale_cycles = config.safety.stale_cycles  # read per frame (read): looked up once
        self._last_rx_s = clock()
        self._busy_until_s = self._last_rx_s

    # ---- the parts' state, as the tests and tools read it ------------------------------------
    @property
    def state(self) -> State:
        return self.supervisor.state

    @property
    def fault_reason(self) -> str:
        return self.supervisor.fault_reason

    @property
    def bus(self) -> can.BusABC:
        return self.port.bus  # the port may have reopened it

    @property
    def can_controller(self):
        return self.port.can_controller

    # ---- outside requests (thread-safe: only enqueued here) ---------------------------------
    def request(self, kind: str, payload: dict[str, Any] | None = None) -> bool:
        """Queue one request (any thread); True if it was queued (RequestQueue.put)."""
        return self.request_queue.put(kind, payload)

    def status(self) -> dict[str, Any]:
        sup = self.supervisor
        return {"state": sup.state.value, "fault_reason": sup.fault_reason, "fault_causes": list(sup.fault_causes),
                "controller": self.cfg.controller.kind, "can_controller": self.port.can_controller.value,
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

    def hello(self) -> None:
        """"Here I am": a lock-step robot starts its cycle 0 on it. A gateway that arms by itself also
        re-arms the robot with it: cycle 0 carries STATUS, so its own re-arm heartbeat would wait a cycle."""
        self._send_heartbeat(None, rearm=self.supervisor.rearm_pending)

    def _run(self, should_stop: Callable[[], bool], max_cycles: int | None, idle_timeout_s: float | None) -> None:
        # a sink thread (MCAP, Zenoh) that holds the GIL when a frame arrives would keep the cycle
        # waiting up to CPython's switch interval
        if sys.getswitchinterval() > GIL_SWITCH_INTERVAL_S or "ELASTIC_HIL_SWITCH_INTERVAL_S" in os.environ:
            sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
        self.hello()
        self._last_rx_s = self._last_hello_s = self.clock()
        # what every frame reads, looked up once per run (none of it changes while the loop runs)
        assembler, stats, clock, port, st = self.assembler, self.stats, self.clock, self.port, self.stages
        timeout_open_s = self.cfg.safety.sample_timeout_s / 4
        gated = not self.lockstep
        while not should_stop():
            if max_cycles is not None and stats.cycles >= max_cycles:
                return
            msg = port.recv(0.002 if assembler.current is None else timeout_open_s)
            if msg is not None:
                if st is not None:
                    st.frame(msg.timestamp)
                if msg.is_error_frame:  # the controller's report, not a frame of the contract
                    port.controller_report(msg)
                    msg = None
            # frames are timed by their arrival (the kernel's timestamp on SocketCAN), not by when this
            # loop got to them: a loop held up for a moment does not turn complete cycles into timeouts
            now = (msg.timestamp or clock()) if msg is not None else clock()
            samples = self.read(msg, now)
            if samples:
                for s in samples:
                    self._process_guarded(s)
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
                    self.hello()  # repeat until the robot's first cycle
                    self._last_hello_s = now
                if idle_timeout_s is not None and now - self._last_rx_s > idle_timeout_s:
                    return

    _no_samples: list[Sample] = []  # never appended to: a frame that closes nothing shares it

    def read(self, msg: can.Message | None, now: float) -> list[Sample]:
        """One frame (or none) at time ``now`` into the assembler: the samples it closes. The deadline
        rule first, then the frame: a frame that arrives after its cycle's timeout finds the cycle
        closed (replay applies the same rule to the recorded times)."""
        assembler, st = self.assembler, self.stages
        cur = assembler.current  # CycleAssembler.poll's own test, here: most frames find the cycle in time
        samples = assembler.poll(now) if cur is not None and now - cur.t_sync_s > assembler.timeout_s else self._no_samples
        if msg is None:
            return samples
        self._last_rx_s = now
        if st is not None:
            st.mark(stg.DECODE)
        if self.mcap is not None:
            self._log_frame("/can/rx", msg)
        if st is not None:
            st.mark(stg.RX_SINK)
        cid, port = msg.arbitration_id, self.port
        if cid in port.own_ids and not port.recent_tx.seen(cid, bytes(msg.data)):  # bytes only for our IDs
            assembler.errors.foreign += 1
            self.port.second_master("frames with the gateway's own IDs that it did not send")
        closed = assembler.feed(msg, now)
        if closed:
            samples = samples + closed if samples else closed
        if st is not None:
            st.mark(stg.DECODE)
        if assembler.sync_rejects_in_row == self._stale_cycles:  # persists: FAULT, once
            self.supervisor.fault(f"{assembler.sync_rejects_in_row} SYNCs in a row rejected, the last: "
                                  f"{assembler.last_sync_rejection}")
        alive = assembler.last_rejected_alive
        if alive is not None:
            assembler.last_rejected_alive = None
            if self.supervisor.state is State.FAULT:  # no cycle is served, but the robot gets the safe command
                self.port.send_safe_answer(alive)
        return samples

    def _process_guarded(self, s: Sample) -> None:
        """``process``, never dying silently with the robot waiting: an internal error is a FAULT
        and the safe command."""
        try:
            self.process(s)
        except Exception as exc:
            if self.supervisor.state is not State.FAULT:
                print(f"gateway: internal error in cycle {s.cycle}: {exc!r}; FAULT, safe command",
                      file=sys.stderr, flush=True)
            self.supervisor.fault(f"internal error in cycle {s.cycle}: {exc!r}")
            self.port.send_command(s.cycle, np.zeros(self.n), enable=False)
            self.stats.cycles += 1

    def _check_silence(self, now: float) -> None:
        period = 1.0 / self.cfg.bus.cycle_hz
        # the robot's pace: 1 ms in real time; in lock-step up to its own timeout per cycle (the
        # gateway's sample timeout is set from it), so silence means several of those
        limit = (self.cfg.safety.stale_cycles + 1) * period + 4 * self.cfg.safety.sample_timeout_s
        if self.supervisor.state is State.ACTIVE and now - max(self._last_rx_s, self._busy_until_s) > limit:
            self.supervisor.fault(f"robot silent for more than {self.cfg.safety.stale_cycles} cycles")
            self._send_heartbeat(None)

    # ---- one cycle: read (the sample) -> update -> write ---------------------------------------
    def process(self, s: Sample) -> None:
        k = s.cycle
        t_start = time.perf_counter()
        st, sup = self.stages, self.supervisor
        if st is not None:
            st.restart()
        apply_requests(self, k)
        if self.mcap is not None and (why := self.mcap.take_failure()):  # the disk failed: said once, run on
            self.event(k, "log_failed", {"path": str(self.mcap.path), "reason": why})
        theta, tau_j, acc = self._with_hold(s)
        flags = int(s.flags)
        sup.count_stale(flags)
        self._account_applied(s)
        if theta is None:  # nothing to estimate from yet (classical: no absolute position frame so far)
            self._answer_without_estimate(k)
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
        self._note_late_move(k)
        self.write(k, s, res, t_start, (theta, tau_j, acc))

    def _answer_without_estimate(self, k: int) -> None:
        """A cycle with no position yet: the safe answer wherever an estimated cycle would answer
        (lock-step, FAULT, a gateway that arms itself: a real-time robot then hears its master every
        cycle from the first); an INACTIVE listener stays silent on another master's bus."""
        sup = self.supervisor
        if self.lockstep or sup.state is State.FAULT or sup.arm_due:
            self.port.send_command(k, np.zeros(self.n), enable=False)
        self._send_event_heartbeat(k)  # an E-stop meanwhile: the robot hears it now, not from cycle 7
        self.stats.cycles += 1
        if self.stages is not None:
            self.stages.end_cycle()

    def _note_late_move(self, k: int) -> None:
        late = self.core.plans_deferred != self._plans_deferred
        if late and not self._move_late:  # one event when a move starts being late, not one a cycle
            self.event(k, "move_late", {"reason": "the move's plan was not done by its start cycle: the "
                                                  "reference holds and the move starts whole, later"})
        self._move_late, self._plans_deferred = late, self.core.plans_deferred

    def write(self, k: int, s: Sample, res: CycleResult, t_start: float, measured: tuple) -> None:
        """Cycle k's command through the limits and the lifecycle onto the bus, then the sinks."""
        st, sup = self.stages, self.supervisor
        tau = res.tau_cmd
        if self.cfg.controller.kind == "external":
            tau = self._external_torque()
        tau_list = tau.tolist()  # the limits on plain floats: numpy's per-call overhead is most of their cost
        if not all(map(math.isfinite, tau_list)):
            sup.fault("controller produced a non-finite torque")
        if sup.arm_due:
            sup.activate(k)  # before the limits: the first command after an arm is ramped too
            self._robot_applying = False  # the robot applies again once re-armed: checked from then on
        limited = sup.limit(tau_list, self._last_tau_list)
        send = sup.state is State.ACTIVE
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
        commands = send or sup.state is State.FAULT or self.lockstep
        t_command_s = self.port.send_command(k, cmd_tau, enable=send, tau_list=cmd_list) if commands else None
        if st is not None:
            st.mark(stg.SEND)
        self._last_tau, self._last_tau_list = cmd_tau, cmd_list
        self._account_cycle(k, s, res, cmd_tau, t_start, t_command_s, measured)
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

    def _account_cycle(self, k: int, s: Sample, res: CycleResult, cmd_tau: np.ndarray, t_start: float,
                       t_command_s: float | None, measured: tuple) -> None:
        """The cycle's timing into the stats, and its record to the sinks."""
        compute = (time.perf_counter() - t_start) * 1e6
        # from the SYNC's arrival to the command's hand-off. Only a cycle that sends a command has a
        # deadline: INACTIVE cycles show their processing time
        latency = ((t_command_s if t_command_s is not None else self.clock()) - s.t_sync_s) * 1e6
        if t_command_s is not None and latency > 1e6 / self.cfg.bus.cycle_hz:
            self.stats.overruns += 1
        self.stats.add(latency if t_command_s is not None else None, compute)
        self.stats.cycles += 1
        self._emit(k, s, measured, res, cmd_tau, latency, compute)

    def _account_applied(self, s: Sample) -> None:
        """The torque the robot applied in cycle k-1, from its report in cycle k's SYNC: the command
        for k-1 if it arrived in time (else the older one it holds), or zero. The observer's momentum
        balance (De Luca et al. (12)) integrates this torque, so a wrong guess biases it from cycle 0."""
        port = self.port
        if s.prev_fresh:
            if port.sent_cycle == s.cycle - 1:
                self._robot_held = port.sent_tau
            elif (s.cycle - 1) % ALIVE_MODULO in port.safe_alives:
                # our zero command answering a SYNC the assembler rejected (a counter jump after an
                # outage): the robot holds zero
                self._robot_held = np.zeros(self.n)
            else:  # the robot took a command for k-1 that we did not send: a second master on the bus
                self.assembler.errors.foreign += 1
                port.second_master("the robot took commands for cycles the gateway did not command")
        self._applied_prev = self._robot_held if s.prev_applied else np.zeros(self.n)
        if not self.listen_only:
            self._check_robot_report(s)

    def _check_robot_report(self, s: Sample) -> None:
        """The robot's report on cycle k-1 against the command we sent for it, where that command
        arrived in time (a late one leaves the robot holding an older): torque applied that we sent
        with enable off is a FAULT, and so is a robot that stops applying our enabled commands while
        we are ACTIVE after it had applied them (its watchdog tripped, its drive disabled)."""
        port, sup = self.port, self.supervisor
        if not (s.prev_fresh and port.sent_cycle == s.cycle - 1):
            return
        if not port.sent_enable:
            if s.prev_applied:
                sup.fault("the robot applied torque the gateway commanded with enable off", s.cycle)
        elif sup.state is State.ACTIVE:
            if s.prev_applied:
                self._robot_applying = True
            elif self._robot_applying:
                sup.fault("the robot stopped applying the gateway's enabled commands (its watchdog tripped or "
                          "its drive was disabled)", s.cycle)

    def _with_hold(self, s: Sample) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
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

    def _external_torque(self) -> np.ndarray:
        tau, age = self.external.next()
        if self.external.tau is not None and age > self.cfg.safety.external_timeout_cycles \
                and self.supervisor.state is State.ACTIVE:
            self.supervisor.fault(f"external controller silent for {age} cycles")
        return tau

    def _open_cycle(self) -> int:
        """The cycle being assembled, for events raised outside a cycle's processing (-1: none)."""
        return self.assembler.current.cycle if self.assembler.current else -1

    # ---- heartbeats --------------------------------------------------------------------------
    def _send_event_heartbeat(self, k: int) -> bool:
        """The event heartbeat due (re-arm, E-stop), in cycle k if it has room for it (Layout.event_slot);
        True if it went out."""
        sup = self.supervisor
        if not (sup.heartbeat_rearm or sup.heartbeat_estop) or not self.layout.event_slot(k, "GW_HEARTBEAT"):
            return False
        self._send_heartbeat(k, rearm=sup.heartbeat_rearm, estop=sup.heartbeat_estop)
        sup.heartbeat_rearm = sup.heartbeat_estop = False
        return True

    def _send_heartbeat(self, k: int | None, rearm: bool = False, estop: bool = False) -> None:
        sup = self.supervisor
        self.port.send_heartbeat(k, WIRE_STATE[sup.state], rearm, estop or sup.estop_latched)

    # ---- sinks -------------------------------------------------------------------------------
    def _t_ns(self) -> int:
        return time.time_ns()

    def _log_frame(self, topic: str, msg: can.Message) -> None:
        if self.mcap is not None:
            t_ns = int(msg.timestamp * 1e9) if topic == "/can/rx" and msg.timestamp else self._t_ns()
            self.mcap.log(topic, t_ns, msg)  # formatted by the log's thread (frame_record)

    def event(self, k: int, kind: str, payload: dict[str, Any]) -> None:
        """One event of cycle k on /events (and to the live sinks)."""
        if kind.endswith("_refused"):
            self.stats.requests_refused += 1
        if self.mcap is not None:
            self.mcap.log("/events", self._t_ns(), {"cycle": k, "kind": kind, "payload": payload})
        if self.publish is not None:
            self.publish("events", {"cycle": k, "kind": kind, "payload": payload})

    def _emit(self, k: int, s: Sample, measured: tuple, res: CycleResult, tau: np.ndarray, latency: float,
              compute: float) -> None:
        """One record of the cycle's own objects to each sink: the dicts and JSON are made in the sinks'
        threads (gateway.sinks.records), not on the cycle."""
        if self.publish is not self._publish_for:
            self._publish_for = self.publish
            self._publish_cycle = cycle_publisher(self.publish) if self.publish is not None else None
        if self.mcap is None and self._publish_cycle is None:
            return
        est = res.estimate
        theta, tau_j, acc = measured  # as the estimate saw them (missing values held)
        c = CycleRecord(k, theta, tau_j, acc, int(s.flags), est.xi, est.ddq, est.sigma_min, res.acc_flagged, tau,
                        res.q_d, self.supervisor.state.value, self.cfg.controller.kind, self._applied_prev, latency, compute,
                        self.stats.overruns, self.assembler.errors.total(), self.n)
        if self.mcap is not None:
            self.mcap.log_cycle(self._t_ns(), c)
        if self._publish_cycle is not None:
            self._publish_cycle(c)
