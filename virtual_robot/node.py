"""The virtual robot's CAN node: each cycle send the contract's frames, apply the latest valid
torque command (CRC and counter checked), step the plant.

Two clocks: ``lockstep`` (the robot advances cycle k once the command for k has arrived, or a
timeout passes: deterministic, and right for the slow QEMU guest) and real time (wall clock,
1 kHz by default; a command that misses the cycle is counted and the last torque is reused, as in
libfranka's contract; overruns are counted).

Command watchdog: after ``watchdog_cycles`` cycles without a valid command for the current cycle
the motor torque goes to zero and the status frame says CMD_TIMEOUT / WATCHDOG_TRIPPED; torque
flows again only after an explicit re-arm (GW_HEARTBEAT with Rearm = 1).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import can
import numpy as np

from drivers.bus import TxMessages
from drivers.errors import CrcError, FrameError
from drivers.fast_frames import FastFrames
from drivers.frames import (
    ALIVE_MODULO, Accel, FdSensors, FdTorqueCommand, Heartbeat, JointTorque, MotorAbsolute, MotorPosition, RobotFault, RobotMode, RobotStatus, Sync, TorqueCommand, WatchdogState,
)
from drivers.codec import FrameDatabase
from drivers.schedule import Layout
from drivers.motor_wire import abs_joint_for_cycle
from robot_model.description import RobotDescription
from plumbing.stage_table import StageTable
from virtual_robot.faults import FaultInjector
from virtual_robot.plant import ElasticJointPlant
from virtual_robot.sensors import Readings, SensorModel, Truth

# the real-time robot waits for its command until this long after the cycle's start (node.command_window_us;
# the rest of the cycle is the plant's step and the sleep); None: COMMAND_WINDOW of the period
COMMAND_WINDOW = 0.6
FIRST_COMMAND_TIMEOUT_S = 300.0  # a lock-step robot waits this long for its gateway to come up
STOP_POLL_S = 0.05  # a waiting robot looks at its stop request this often (Ctrl-C within 0.5 s)

# the real-time cycle's stages (ELASTIC_HIL_ROBOT_STAGES=1, plumbing/stage_table.py): "command wait" is the
# time in recv() for the command (the gateway's), "wake-up lateness" how late the sleep to the next
# cycle returned; the rest is the robot's own work
ROBOT_STAGES = ("sensors + faults", "truth hand-off", "frame encode", "send", "command wait", "command decode",
                "watchdog + mode", "plant step", "stats + sleep setup", "wake-up lateness")
(ST_SENSORS, ST_TRUTH, ST_ENCODE, ST_SEND, ST_WAIT, ST_DECODE, ST_WATCHDOG, ST_PLANT, ST_STATS,
 ST_LATE) = range(len(ROBOT_STAGES))
ROBOT_OWN_STAGES = tuple(i for i in range(len(ROBOT_STAGES)) if i not in (ST_WAIT, ST_LATE))
STAGES_ENV = "ELASTIC_HIL_ROBOT_STAGES"


def stages_from_environment() -> StageTable | None:
    import os

    return StageTable(ROBOT_STAGES) if os.environ.get(STAGES_ENV, "") not in ("", "0") else None


@dataclass(frozen=True)
class NodeConfig:
    cycle_hz: float = 1000.0
    watchdog_cycles: int = 20  # libfranka stops after 20 lost packets
    lockstep: bool = False
    lockstep_timeout_s: float = 1.0
    substeps: int = 2
    seed: int = 0
    noise: bool = True
    friction: bool = True
    engine: str = "native"  # plant + sensors: "native" (C++, virtual_robot/native) or "python" (the reference)
    # real time: sleep to this long before the next cycle, then spin on the clock (0: sleep all the way);
    # a spin costs its CPU time, worth it only on a core of its own
    spin_us: float = 0.0
    # real time: how long after the cycle's start the command for it is still taken (None: 60 % of the
    # period); later takes more of a slow gateway's commands, and leaves the plant's step less room
    command_window_us: float | None = None


@dataclass
class NodeStats:
    cycles: int = 0
    commands_fresh: int = 0
    commands_missed: int = 0  # cycles without a valid command for that cycle
    # of those, the cycles before the first fresh command (the gateway's start-up: not arming yet is
    # not a miss of a running loop), and the overruns in them: a real-time figure counts from there
    commands_missed_before_first: int = 0
    overruns_before_first_command: int = 0
    commands_bad_crc: int = 0
    commands_bad_length: int = 0
    commands_stale: int = 0  # counter not the current cycle's
    frames_unknown: int = 0
    overruns: int = 0
    watchdog_trips: int = 0
    lockstep_timeouts: int = 0
    tx_errors: int = 0
    rx_errors: int = 0  # failed receives (the adapter went down)
    frames_sent: int = 0


@dataclass
class RobotNode:
    desc: RobotDescription
    bus: can.BusABC
    db: FrameDatabase
    layout: Layout
    config: NodeConfig = field(default_factory=NodeConfig)
    faults: FaultInjector = field(default_factory=FaultInjector)
    truth_sink: Callable[[Truth], None] | None = None
    # the frame codec: the generated per-ID one (drivers/fast_frames.py, the reference's bytes) or the
    # reference FrameDatabase (tests compare the two over runs with faults)
    reference_codec: bool = False
    stage_times: StageTable | None = None  # per-stage timing of the real-time cycle (off: None)

    def __post_init__(self) -> None:
        if self.desc.n > self.layout.joints:
            raise ValueError(f"robot {self.desc.name} simulates {self.desc.n} joints but bus layout "
                             f"{self.layout.name} carries {self.layout.joints}; use the fd layout")
        self.plant = ElasticJointPlant(self.desc, self.config.cycle_hz, self.config.substeps,
                                       friction_enabled=self.config.friction, engine=self.config.engine)
        self.sensors = SensorModel(self.desc, self.config.seed, self.config.noise, engine=self.plant.engine)
        self.cycle = 0
        period_s = 1.0 / self.config.cycle_hz
        window_us = self.config.command_window_us
        self._window_s = COMMAND_WINDOW * period_s if window_us is None else window_us * 1e-6
        if not 0.0 < self._window_s < period_s:
            raise ValueError(f"node.command_window_us {window_us}: expected more than 0 and less than the "
                             f"period ({period_s * 1e6:g} us)")
        self.stats = NodeStats()
        self.watchdog = WatchdogState.WAITING
        self.mode = RobotMode.INIT
        self.fault_bits = RobotFault.NONE
        self.estop = False
        self._tau_cmd = np.zeros(self.desc.n)
        self._enable = False
        self._cycles_without_cmd = 0
        self._delayed: list[tuple[int, tuple[int, bytes]]] = []  # (cycle to send in, (id, data))
        self._stuck: dict[str, np.ndarray] = {}
        self._cmd_type = FdTorqueCommand if self.layout.fd else TorqueCommand
        self._cmd_id = self.db.frame_id(self._cmd_type)
        self._hb_id = self.db.frame_id(Heartbeat)
        self._sync_id = self.db.frame_id(Sync)
        self._next_deadline: float | None = None
        self.last_truth: Truth | None = None
        self._started = False
        self._should_stop: Callable[[], bool] | None = None
        # what cycle k-1 did, reported in cycle k's SYNC: the gateway's observer needs the applied torque
        self._prev_applied = False
        self._prev_fresh = False
        self._frames = FastFrames.of(self.db)
        self._zero_tau = np.zeros(self.desc.n)  # read only: the plant copies what it applies
        self._pad_zeros = (0.0,) * (self.layout.joints - self.desc.n)
        # one reused Message per ID where the bus's send keeps nothing (drivers.bus.TxMessages)
        self._tx = TxMessages(c.frame_id for c in self.db.codecs_by_id.values() if c.is_fd)
        self.first_fresh_cycle: int | None = None  # the stage table's running part starts there

    # ---- one cycle -------------------------------------------------------------------------
    def wait_for_gateway(self, timeout_s: float = FIRST_COMMAND_TIMEOUT_S) -> bool:
        """Lock-step start handshake: send nothing until the gateway's first heartbeat is seen, so
        cycle 0 is never lost to a gateway that is still starting (two runs with one seed agree)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not self._stop_requested():
            msg = self._recv(min(STOP_POLL_S, max(deadline - time.monotonic(), 0.0)))
            if msg is not None and msg.arbitration_id == self._hb_id:
                return True
        return False

    def _stop_requested(self) -> bool:
        return self._should_stop is not None and self._should_stop()

    def step(self) -> None:
        """Send cycle k's frames, take the command for k, step the plant to k + 1."""
        k = self.cycle
        if k == 0 and self.config.lockstep and not self._started:
            self._started = True
            self.wait_for_gateway()
        st = self.stage_times
        if st is not None:
            st.restart()
        truth, readings = self.sample(k)
        self.last_truth = truth
        if st is not None:
            st.mark(ST_SENSORS)
        if self.truth_sink is not None:
            self.truth_sink(truth)
            if st is not None:
                st.mark(ST_TRUTH)
        if k == 0:
            self._send_start_reference(readings)
            if st is not None:
                st.restart()
        self._send_cycle_frames(k, readings)
        got_fresh = self._receive_commands(k)
        if got_fresh and self.first_fresh_cycle is None:
            self.first_fresh_cycle = k
        self._update_watchdog(got_fresh)
        applies = self.watchdog is WatchdogState.ARMED and self._enable and not self.estop
        tau = self._tau_cmd if applies else self._zero_tau
        self._prev_applied, self._prev_fresh = applies, got_fresh
        self.mode = self._mode()
        if st is not None:
            st.mark(ST_WATCHDOG)
        self.plant.step_cycle(tau)
        if st is not None:
            st.mark(ST_PLANT)
        self.cycle += 1
        self.stats.cycles += 1
        if not self.config.lockstep:
            self._wait_real_time()
        if st is not None:
            st.end_cycle()

    def run(self, cycles: int, should_stop: Callable[[], bool] | None = None) -> None:
        """Run ``cycles`` cycles, or until ``should_stop()``: checked between cycles and, at least every
        STOP_POLL_S, while a lock-step cycle waits (Ctrl-C never waits out a 300 s start-up window)."""
        self._should_stop = should_stop
        for _ in range(cycles):
            if should_stop is not None and should_stop():
                break
            self.step()

    def stage_summary(self) -> list[str]:
        """The stage table's lines (ELASTIC_HIL_ROBOT_STAGES=1): p50/p99 per stage over the running part
        (from the first fresh command on), and the wake-up lateness's p50/p99/max."""
        st = self.stage_times
        if st is None:
            return []
        skip = self.first_fresh_cycle or 0
        lines = [st.summary_line("robot", ROBOT_OWN_STAGES, skip)]
        late = st.table(skip)[:, ST_LATE]
        if len(late):
            lines.append(f"robot: wake-up lateness us over {len(late)} cycles (spin {self.config.spin_us:g} us): "
                         f"p50 {np.percentile(late, 50):.1f}, p99 {np.percentile(late, 99):.1f}, max {late.max():.1f}")
        return lines

    # ---- pieces -----------------------------------------------------------------------------
    def sample(self, k: int) -> tuple[Truth, Readings]:
        """Ground truth and the (faulted) sensor readings of cycle k, from the plant's present state."""
        p = self.plant
        sat_range = None
        if self.faults.faults:
            for f in self.faults.active(k, "accel_saturation"):
                sat_range = float(f.params["range_mps2"])
        # the state's tau_J (1); native: the kernel reads the plant's cycle output in place
        truth, r = self.sensors.sample_plant(k, p, sat_range)
        if not self.faults.faults and not self._stuck:  # no fault at all: the readings as sampled (fresh arrays)
            if r.acc_saturated:
                self.fault_bits |= RobotFault.ACCEL_SATURATED
            return truth, r
        theta, tau, acc = r.theta.copy(), r.tau_j.copy(), r.acc.copy()
        for f in self.faults.active(k, "encoder_glitch"):
            j = int(f.params["joint"]) - 1
            theta[j] += float(f.params["counts"]) * 2 * np.pi / (self.desc.gear_ratio[j] * self.desc.encoder_counts_per_rev[j])
        values = {"encoder": theta, "torque": tau, "accel": acc}
        for f in self.faults.active(k, "bias_sensor"):
            values[f.params["sensor"]] = values[f.params["sensor"]] + np.asarray(f.params["value"], dtype=float)
        for name in list(self._stuck):
            if not any(f.params["sensor"] == name for f in self.faults.active(k, "stuck_sensor")):
                del self._stuck[name]
        for f in self.faults.active(k, "stuck_sensor"):
            values[f.params["sensor"]] = self._stuck.setdefault(f.params["sensor"], values[f.params["sensor"]].copy())
        if r.acc_saturated:
            self.fault_bits |= RobotFault.ACCEL_SATURATED
        return truth, Readings(values["encoder"], values["torque"], values["accel"], r.acc_saturated)

    def _pad(self, v: np.ndarray) -> tuple[float, ...]:
        """The simulated joints' values as floats (tolist gives each float64 as it is), zeros for the
        layout's joints beyond them."""
        return tuple(v.tolist()) + self._pad_zeros

    def _frame_args(self, k: int, r: Readings) -> list[tuple[type, tuple]]:
        """Cycle k's frames as (frame type, its fields from alive on), SYNC first: what the frame objects
        hold, for the packers (drivers/fast_frames.py) that encode without building one."""
        a = k % ALIVE_MODULO
        frames: list[tuple[type, tuple]] = [(Sync, (a, k % 65536, self._prev_applied, self._prev_fresh))]
        acc = tuple(r.acc.tolist())
        theta = self._pad(r.theta)
        if self.layout.fd:
            frames.append((FdSensors, (a, theta, self._pad(r.tau_j), acc)))
        else:
            frames += [(MotorPosition, (a, theta)), (JointTorque, (a, self._pad(r.tau_j))), (Accel, (a, acc))]
        for name, period, phase in self.layout.periodic_frames:
            if name == RobotStatus.NAME and k % period == phase:
                frames.append((RobotStatus, (a, self._mode(), self.fault_bits, self.watchdog)))
                self.fault_bits &= RobotFault.CMD_TIMEOUT | RobotFault.ESTOP  # latched ones stay
            elif name == MotorAbsolute.NAME and k % period == phase:  # one joint in turn (drivers/motor_wire.py)
                j = abs_joint_for_cycle(k)
                m = MotorAbsolute.of(a, j, theta[j - 1])
                frames.append((MotorAbsolute, (m.alive, m.joint, m.theta_coarse_rad)))
        return frames

    def _frames_for(self, k: int, r: Readings) -> list[object]:
        return [cls(*args) for cls, args in self._frame_args(k, r)]

    def _encode(self, cls: type, args: tuple) -> tuple[int, bytes]:
        if self.reference_codec:
            return self.db.encode(cls(*args))
        return self._frames.packers[cls](*args)

    def _send_start_reference(self, r: Readings) -> None:
        """Classical layout: every joint's ROBOT_MOTOR_ABS of cycle 0 before its SYNC, so a gateway that
        listens from the start has positions from cycle 0 on (drivers/motor_wire.py). A burst of its
        own (3 x 85 bit times), a cycle period ahead of SYNC 0 in real time: no cycle gets busier."""
        if self.layout.fd:
            return
        theta = self._pad(r.theta)
        for j in range(1, self.layout.joints + 1):
            if self.faults.drops(0, MotorAbsolute.NAME):
                continue
            try:
                self.bus.send(self._message(MotorAbsolute.of(0, j, theta[j - 1])))
                self.stats.frames_sent += 1
            except can.CanError:
                self.stats.tx_errors += 1
        if not self.config.lockstep:
            time.sleep(1.0 / self.config.cycle_hz)

    def _message(self, frame) -> can.Message:
        cid, data = self.db.encode(frame)
        return self._tx.fresh(cid, data)

    def cycle_messages(self, k: int, r: Readings) -> list[can.Message]:
        """Cycle k's frames (SYNC first) as CAN messages, before any injected fault."""
        return [self._message(f) for f in self._frames_for(k, r)]

    def _send_cycle_frames(self, k: int, r: Readings) -> None:
        st = self.stage_times
        out: list[tuple[int, bytes]] = []
        faults = self.faults
        if not faults.faults and not self._delayed:  # no fault: encode and send, nothing else to ask
            frames = [self._encode(cls, args) for cls, args in self._frame_args(k, r)]
            if st is not None:
                st.mark(ST_ENCODE)
            self._send_frames(frames)
            return
        for cls, args in self._frame_args(k, r):
            name = cls.NAME  # type: ignore[attr-defined]
            if faults.drops(k, name):
                continue
            offset = faults.counter_offset(k, name)
            if offset:  # encoded with the wrong counter: the CRC is valid, only the counter is off
                args = ((args[0] + offset) % ALIVE_MODULO, *args[1:])
            cid, data = self._encode(cls, args)
            if faults.corrupts_crc(k, name):
                data = bytes([data[0] ^ 0xFF]) + data[1:]
            delay = faults.delay_cycles(k, name)
            if delay:  # kept for later
                self._delayed.append((k + delay, (cid, data)))
                continue
            out.append((cid, data))
        due = [m for c, m in self._delayed if c <= k]
        if due:
            self._delayed = [(c, m) for c, m in self._delayed if c > k]
            # a frame held back in a TX queue goes out once the cycle's SYNC (the lowest ID) has won
            # arbitration: it lands inside the open cycle, where only its alive counter betrays it
            at = 1 if out and out[0][0] == self._sync_id else 0
            out[at:at] = due
        if st is not None:
            st.mark(ST_ENCODE)
        if faults.silent(k):
            return
        self._send_frames(out)

    def _send_frames(self, frames: list[tuple[int, bytes]]) -> None:
        """The cycle's (id, data) frames, each sent as TxMessages sends it (no Message on a fast-I/O bus)."""
        bus, tx, stats = self.bus, self._tx, self.stats
        for cid, data in frames:
            try:
                tx.send(bus, cid, data)
                stats.frames_sent += 1
            except can.CanError:
                stats.tx_errors += 1  # a full TX queue: the frame is lost, as on a real bus
        if self.stage_times is not None:
            self.stage_times.mark(ST_SEND)

    def _receive_commands(self, k: int) -> bool:
        """Drain the bus until the command for cycle k arrives or the window closes.

        Lock-step: the window is ``lockstep_timeout_s``. Real time: the command must arrive within
        ``command_window_us`` of the cycle's start (default ``COMMAND_WINDOW`` of the period; the rest
        is the plant's compute time), else the last
        torque is reused and the cycle counts as missed.
        """
        if self.config.lockstep:
            # cycle 0 waits for whatever start-up work a gateway does in its first cycle: lock-step
            # must not depend on how fast that is, or two runs with the same seed would differ
            wait = max(self.config.lockstep_timeout_s, FIRST_COMMAND_TIMEOUT_S) if k == 0 else self.config.lockstep_timeout_s
            deadline = time.monotonic() + wait
        else:
            if self._next_deadline is None:
                self._next_deadline = time.monotonic()
            deadline = self._next_deadline + self._window_s
        st = self.stage_times
        while True:
            msg = self._recv(min(max(deadline - time.monotonic(), 0.0), STOP_POLL_S))
            if st is not None:
                st.mark(ST_WAIT)
            if msg is None:
                if time.monotonic() < deadline and not self._stop_requested():
                    continue  # a failed receive or a poll for Ctrl-C, not the end of the window
                break
            handled = self._handle(msg, k)
            if st is not None:
                st.mark(ST_DECODE)
            if handled:
                return True
        if self.config.lockstep:
            self.stats.lockstep_timeouts += 1
        return False

    def _recv(self, timeout_s: float) -> can.Message | None:
        """One receive; a failed one (the adapter went down) is counted, waited out briefly, and None:
        the plant steps on and the watchdog zeroes the torque, as a drive does when its bus dies."""
        try:
            return self.bus.recv(timeout_s)
        except can.CanError:
            self.stats.rx_errors += 1
            time.sleep(min(timeout_s, 0.01))
            return None

    def _handle(self, msg: can.Message, k: int) -> bool:
        if msg.is_error_frame:  # the controller's report about the bus, not a command
            return False
        cid = msg.arbitration_id
        if cid == self._cmd_id:
            try:
                cmd = self._decode(cid, msg.data)
            except FrameError as exc:
                if isinstance(exc, CrcError):
                    self.stats.commands_bad_crc += 1
                else:
                    self.stats.commands_bad_length += 1
                self.fault_bits |= RobotFault.CMD_INVALID
                return False
            if cmd.alive != k % ALIVE_MODULO:
                self.stats.commands_stale += 1
                self.fault_bits |= RobotFault.CMD_INVALID
                return False
            self._tau_cmd = np.asarray(cmd.tau_m_nm[: self.desc.n])  # type: ignore[attr-defined]
            self._enable = bool(cmd.enable)  # type: ignore[attr-defined]
            self.stats.commands_fresh += 1
            return True
        if cid == self._hb_id:
            try:
                hb = self._decode(cid, msg.data)
            except FrameError:
                return False
            if hb.estop:  # type: ignore[attr-defined]
                self.estop = True
                self.fault_bits |= RobotFault.ESTOP
            elif hb.rearm:  # type: ignore[attr-defined]
                self.estop = False
                self.fault_bits = RobotFault.NONE
                self.watchdog = WatchdogState.ARMED
                self._cycles_without_cmd = 0
            return False
        self.stats.frames_unknown += int(cid not in self.db.codecs_by_id)
        return False

    def _decode(self, cid: int, data: bytes | bytearray):
        """= ``db.decode(cid, bytes(data))`` (strict: the same frame or the same FrameError), generated per ID."""
        if self.reference_codec:
            return self.db.decode(cid, bytes(data))
        return self._frames.decode(cid, data)

    def _update_watchdog(self, got_fresh: bool) -> None:
        if got_fresh:
            self._cycles_without_cmd = 0
            return
        self.stats.commands_missed += 1
        if self.stats.commands_fresh == 0:
            self.stats.commands_missed_before_first += 1
        self._cycles_without_cmd += 1
        if self.watchdog is WatchdogState.ARMED and self._cycles_without_cmd >= self.config.watchdog_cycles:
            self.watchdog = WatchdogState.TRIPPED
            self.fault_bits |= RobotFault.CMD_TIMEOUT
            self.stats.watchdog_trips += 1
            self._enable = False

    def _mode(self) -> RobotMode:
        if self.estop:
            return RobotMode.ESTOP
        if self.watchdog is WatchdogState.TRIPPED:
            return RobotMode.WATCHDOG_TRIPPED
        if self.watchdog is WatchdogState.ARMED and self._enable:
            return RobotMode.RUNNING
        return RobotMode.READY

    def _wait_real_time(self) -> None:
        """Sleep to the start of the next cycle; a cycle that ends past it is an overrun."""
        assert self._next_deadline is not None
        self._next_deadline += 1.0 / self.config.cycle_hz
        now = time.monotonic()
        st = self.stage_times
        if now > self._next_deadline:
            self.stats.overruns += 1
            if self.stats.commands_fresh == 0:
                self.stats.overruns_before_first_command += 1
            self.fault_bits |= RobotFault.OVERRUN
            self._next_deadline = now  # skip ahead instead of bursting to catch up
            if st is not None:
                st.mark(ST_STATS)
            return
        if st is not None:
            st.mark(ST_STATS)
        spin_s = self.config.spin_us * 1e-6
        if spin_s > 0.0:
            if self._next_deadline - now > spin_s:
                time.sleep(self._next_deadline - now - spin_s)
            while time.monotonic() < self._next_deadline:
                pass
        else:
            time.sleep(self._next_deadline - now)
        if st is not None:
            st.add(ST_LATE, max(0, int((time.monotonic() - self._next_deadline) * 1e9)))
