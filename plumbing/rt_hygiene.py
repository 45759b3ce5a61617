"""Real-time hygiene of one cycle process (the robot's, the gateway's): applied where the process is
permitted, one line each on stderr saying what was applied and what was not, and why.

- CPU affinity: the process (all its threads) on its own core, robot and gateway on different ones. Both sides pick
  from the same allowed set by role (``pick_cpu``), so two processes started apart never share a core
  where there are two.
- SCHED_FIFO for the cycle thread, with SCHED_RESET_ON_FORK: threads and processes started later
  (Zenoh's, the MCAP writer, the planner) stay ordinary and cannot hold the core against the cycle.
- Memory locked (``mlockall``, current and future pages, on fault where the kernel has it: a thread's
  8 MiB stack is locked as it is used, not all at once): no page of the cycle waits for the disk.
- The garbage collector: one full collection, then everything alive ``gc.freeze()``d into the permanent
  generation and automatic collection off, so no collection ever starts inside a cycle. The cycle
  itself makes no reference cycles (arrays and tuples), so nothing piles up; ``exit_line`` says
  how much a final collection found, as a check, and ``restore_gc`` (also on a failed run's way out)
  unfreezes and re-enables the collector, so the shutdown collects the start-up's reference cycles.

Linux only for affinity, SCHED_FIFO and mlockall; elsewhere each is reported as not available.
"""

from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import errno
import gc
import os
import sys
from dataclasses import dataclass, field

ROLES = ("robot", "gateway")
DEFAULT_FIFO_PRIORITY = 80  # above ordinary work and the kernel's softirq threads, below the watchdogs (99)
MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4  # <sys/mman.h>


def pick_cpu(role: str, allowed: set[int] | frozenset[int]) -> int:
    """The core the ``role``'s cycle thread takes from the cores this process may use: the last two,
    robot then gateway (core 0 is where the host's interrupts and housekeeping usually land); with one
    core both share it."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    cores = sorted(allowed)
    if not cores:
        raise ValueError("no CPU is allowed to this process")
    if len(cores) == 1:
        return cores[0]
    return cores[-2] if role == "robot" else cores[-1]


def pin_process(cpu: int) -> int:
    """Every thread of this process on ``cpu`` (threads started later inherit it); returns how many.

    All of them, not only the cycle's: a helper thread (Zenoh's callback, the MCAP feeder) that holds
    the GIL on the other side's core is preempted there by that side's SCHED_FIFO cycle, and this cycle
    would wait for the GIL that long. On this core it runs exactly when the cycle waits for it."""
    tasks = [int(t) for t in os.listdir("/proc/self/task")] if os.path.isdir("/proc/self/task") else [0]
    for tid in tasks:
        try:
            os.sched_setaffinity(tid, {cpu})
        except ProcessLookupError:  # a thread that ended meanwhile
            continue
    return len(tasks)


@dataclass
class Hygiene:
    """What to apply: ``cpu`` None picks by role, -1 leaves affinity alone; ``fifo_priority`` 0 stays
    SCHED_OTHER; ``lock_memory`` and ``freeze_gc`` as named."""

    role: str
    cpu: int | None = None
    fifo_priority: int = DEFAULT_FIFO_PRIORITY
    lock_memory: bool = True
    freeze_gc: bool = True
    lines: list[str] = field(default_factory=list)  # one per item, what apply() did

    def apply(self) -> list[str]:
        """Apply each item to the calling thread (the cycle's) and process; returns (and prints) one line
        each. Call it after start-up work, right before the first cycle."""
        self.lines = [self._affinity(), self._fifo(), self._mlock(), self._gc()]
        for line in self.lines:
            print(f"{self.role} realtime: {line}", file=sys.stderr, flush=True)
        return self.lines

    def _affinity(self) -> str:
        if self.cpu == -1:
            return "cpu affinity: left as it is (asked)"
        if not hasattr(os, "sched_setaffinity"):
            return "cpu affinity: not available on this system"
        allowed = os.sched_getaffinity(0)
        cpu = pick_cpu(self.role, allowed) if self.cpu is None else self.cpu
        try:
            threads = pin_process(cpu)
        except OSError as exc:
            return f"cpu affinity: core {cpu} not applied: {exc} (allowed {sorted(allowed)})"
        shared = " (the only core: robot and gateway share it)" if len(allowed) == 1 else ""
        return f"cpu affinity: core {cpu} of {sorted(allowed)} for all {threads} threads{shared}"

    def _fifo(self) -> str:
        if self.fifo_priority <= 0:
            return "SCHED_FIFO: off (asked); SCHED_OTHER"
        if not hasattr(os, "SCHED_FIFO"):
            return "SCHED_FIFO: not available on this system"
        policy = os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0)
        try:
            os.sched_setscheduler(0, policy, os.sched_param(self.fifo_priority))
        except OSError as exc:
            return (f"SCHED_FIFO priority {self.fifo_priority} not applied: {exc.strerror} (needs root, "
                    f"CAP_SYS_NICE or an rtprio limit in /etc/security/limits.conf); SCHED_OTHER")
        return f"SCHED_FIFO priority {self.fifo_priority} (threads started later stay SCHED_OTHER)"

    def _mlock(self) -> str:
        if not self.lock_memory:
            return "memory lock: off (asked)"
        name = ctypes.util.find_library("c")
        if sys.platform != "linux" or name is None:
            return "memory lock: mlockall not available on this system"
        libc = ctypes.CDLL(name, use_errno=True)
        for flags, how in ((MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT, "current and future pages, on fault"),
                           (MCL_CURRENT | MCL_FUTURE, "current and future pages")):
            if libc.mlockall(flags) == 0:
                return f"memory locked (mlockall: {how})"
            err = ctypes.get_errno()
            if err != errno.EINVAL:  # EINVAL: a kernel without MCL_ONFAULT; try without it
                break
        return (f"memory lock not applied: mlockall: {os.strerror(err)} (needs root, CAP_IPC_LOCK or a "
                f"memlock limit above the process's size: ulimit -l)")

    def _gc(self) -> str:
        if not self.freeze_gc:
            return "garbage collector: left on (asked)"
        gc.collect()
        gc.freeze()
        gc.disable()
        return f"garbage collector: {gc.get_freeze_count()} objects frozen, automatic collection off"

    def restore_gc(self) -> None:
        """The frozen objects back into the collected generations and the collector on (idempotent):
        without it the shutdown's collection never reaches the start-up's reference cycles, and nanobind
        reports their native objects as leaked at exit ("nanobind: leaked 13 instances!"). The cycle
        processes call it on every way out, a failed run's too."""
        if self.freeze_gc:
            gc.unfreeze()
            gc.enable()

    def exit_line(self) -> str:
        """After the last cycle: what a full collection finds (garbage the cycle left in reference
        cycles while the collector was off), and the collector back on."""
        if not self.freeze_gc:
            return ""
        found = gc.collect()
        self.restore_gc()
        line = f"{self.role} realtime: garbage collector was off for the run; a final collection found {found} objects"
        print(line, file=sys.stderr, flush=True)
        return line


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The hygiene options of a cycle process's command line (robot, gateway)."""
    g = p.add_argument_group("real-time hygiene (real-time runs only; each item reported on stderr)")
    g.add_argument("--cpu", type=int, default=None,
                   help="core for the cycle thread (default: robot the second-last, gateway the last allowed; -1: leave)")
    g.add_argument("--fifo-priority", type=int, default=DEFAULT_FIFO_PRIORITY,
                   help=f"SCHED_FIFO priority of the cycle thread (default {DEFAULT_FIFO_PRIORITY}; 0: SCHED_OTHER)")
    g.add_argument("--no-mlock", action="store_true", help="do not lock the process's memory")
    g.add_argument("--keep-gc", action="store_true", help="leave the garbage collector on during the cycles")
    g.add_argument("--no-rt-hygiene", action="store_true", help="apply none of the above")


def from_arguments(role: str, args: argparse.Namespace) -> Hygiene | None:
    """The hygiene the parsed options ask for; None when ``--no-rt-hygiene``."""
    if getattr(args, "no_rt_hygiene", False):
        return None
    return Hygiene(role, getattr(args, "cpu", None), getattr(args, "fifo_priority", DEFAULT_FIFO_PRIORITY),
                   not getattr(args, "no_mlock", False), not getattr(args, "keep_gc", False))
