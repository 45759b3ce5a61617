"""The reference the controller follows, and the moves planned for it off the cycle.

A move's reference (tens of milliseconds of INVDYN: many cycles) is computed in a planner thread
and checked against the limits there; the cycle only looks up its row, and switches to a new
table in the cycle the move starts. One move at a time: a move requested while another is
planned or running is refused, never queued behind it or silently replacing it.
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from gateway.control.moves import (
    MAX_MOVE_S, PLAN_LEAD_S, MoveSpec, is_tracking, joint_limits, move_of, move_violations, reference_for_move,
    rest_reference,
)
from gateway.control.trajectory import ReferenceTable, move_kinematic_violations
from plumbing.cycle_gate import HoldOff
from robot_model.description import RobotDescription


@dataclass
class _PlannedMove:
    """A move being planned or waiting for its start cycle."""

    k_switch: int
    k0: int
    future: "Future[tuple[ReferenceTable, list[str]]]"
    move: MoveSpec
    tag: object = None  # what the requester sent (reported back with the decision)
    decided: bool = False


class MovePlanner:
    """The present reference (``reference`` from cycle ``k0``) and the moves that follow it."""

    def __init__(self, nominal: RobotDescription, period_s: float, controller_kind: str, feedforward: str) -> None:
        self.nominal, self.period_s = nominal, period_s
        self.kind, self.feedforward = controller_kind, feedforward
        self._planner: ThreadPoolExecutor | None = None
        self._pending: list[_PlannedMove] = []  # in start order
        self._busy_until: int | None = None  # the cycle the last accepted move ends in
        self._decisions: list[tuple[_PlannedMove, str]] = []
        self.plan_wait_s: float | None = None  # how long a cycle may wait for a late plan (None: for ever, offline)
        self.plans_deferred = 0  # cycles a move started late because its plan was not done
        self.reference: ReferenceTable | None = None
        self.k0: int | None = None

    def rest(self, k: int, q: np.ndarray) -> None:
        """From cycle k on, rest at q (the static equilibrium)."""
        self.reference, self.k0 = rest_reference(self.nominal, q, self.period_s), k

    def plan_move(self, k: int, joint: int, amplitude_rad: float, duration_s: float,
                  lead_s: float = PLAN_LEAD_S, amplitudes_rad: np.ndarray | None = None, tag: object = None) -> int:
        """A rest-to-rest move of ``joint`` by ``amplitude_rad`` (or of every joint by its entry of
        ``amplitudes_rad``) from where the reference rests; it starts ``lead_s`` from now, and the
        reference runs on unchanged until then. Returns the cycle the move starts in.

        Checked before it is accepted (ValueError naming joint, figure and limit): the end pose
        against the position limits and the blend's peak velocity against the velocity limits now;
        the INVDYN torque demand once planned (off the cycle): a move that asks too much is then
        refused (``take_decisions``, which also reports it accepted, with ``tag``) and never starts."""
        if self.reference is None or self.k0 is None:
            raise ValueError("no reference yet: a move can be planned from the first cycle on")
        n = self.nominal.n
        if amplitudes_rad is None:
            if not 1 <= joint <= n:
                raise ValueError(f"joint {joint}: expected 1 .. {n}")
            delta = np.zeros(n)
            delta[joint - 1] = amplitude_rad
        else:
            delta = np.asarray(amplitudes_rad, dtype=float)
            if delta.shape != (n,):
                raise ValueError(f"a multi-joint move has one amplitude per joint ({n}), got {len(delta)}")
        if not (np.all(np.isfinite(delta)) and np.isfinite(duration_s) and 0 < duration_s <= MAX_MOVE_S):
            raise ValueError(f"a move needs a finite amplitude and a duration in (0, {MAX_MOVE_S:g}] s, got "
                             f"{delta.tolist()} rad, {duration_s} s")
        if self._busy_until is not None and k < self._busy_until:
            raise ValueError(f"busy: the move in progress runs until cycle {self._busy_until} (one move at a time; "
                             f"send this one again after it)")
        k_start = k + int(round(lead_s / self.period_s))
        table, k0 = self._table_for(k_start)
        q_start = table.at(k_start - k0)[0][n:2 * n].copy()
        move = move_of(delta, duration_s)
        refused = move_kinematic_violations(q_start, delta, duration_s, joint_limits(self.nominal),
                                            velocity=is_tracking(self.kind, self.feedforward))
        if refused:
            raise ValueError("; ".join(refused))
        self.schedule(k_start, k_start, q_start, move, tag)
        return k_start

    def take_decisions(self) -> list[tuple[MoveSpec, object, int, str]]:
        """Moves decided since the last call, once planned and checked: (move, tag, start cycle,
        reason refused or ''). A plan done early is decided at once; otherwise at the latest in the
        cycle it would start (a refused one never starts; the reference rests where it is)."""
        for entry in list(self._pending):
            if not entry.decided and entry.future.done():
                self._decide(entry)
        out, self._decisions = self._decisions, []
        return [(e.move, e.tag, e.k_switch, reason) for e, reason in out]

    def _decide(self, entry: _PlannedMove) -> bool:
        """Record the check's outcome once; drop a refused move. True if accepted."""
        refused = entry.future.result()[1]
        if not entry.decided:
            entry.decided = True
            self._decisions.append((entry, "; ".join(refused)))
        if refused:
            if entry in self._pending:
                self._pending.remove(entry)
            self._busy_until = max((self._end_cycle(p.k_switch, p.move) for p in self._pending), default=None)
        return not refused

    def reference_at(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(x_d, tau_d) of cycle k: the present reference, or from its start cycle on a planned one.
        A plan not done by its start cycle is waited for at most ``plan_wait_s`` (0 in real time: the
        cycle never waits for a plan); then the present reference holds and the move starts whole
        in a later cycle (a long move's plan never holds a cycle)."""
        while self._pending and k >= self._pending[0].k_switch:
            entry = self._pending[0]
            if not entry.future.done():
                try:
                    entry.future.result(timeout=self.plan_wait_s)
                except TimeoutError:
                    entry.k0 += k + 1 - entry.k_switch
                    entry.k_switch = k + 1
                    self.plans_deferred += 1
                    # the move still runs whole, later: busy as long (a request meanwhile is refused as busy,
                    # never planned from this plan's table while the cycle would wait for it, _table_for)
                    self._busy_until = max(self._busy_until or 0, self._end_cycle(entry.k_switch, entry.move))
                    break
            if self._decide(entry):
                self._pending.pop(0)
                self.k0, self.reference = entry.k0, entry.future.result()[0]
        return self.reference.at(k - self.k0)

    def wait_planned(self) -> None:
        """Block until every planned move is computed (benchmarks; the cycle never needs to)."""
        for entry in self._pending:
            entry.future.result()

    def _table_for(self, k: int) -> tuple[ReferenceTable, int]:
        """The table (and its k0) that will serve cycle k, without switching to it."""
        table, k0 = self.reference, self.k0
        for p in self._pending:
            if k >= p.k_switch and not p.future.result()[1]:
                table, k0 = p.future.result()[0], p.k0
        return table, k0

    def schedule(self, k_switch: int, k0: int, q_start: np.ndarray, move: MoveSpec, tag: object = None) -> None:
        """Plan ``move`` and check it against the limits (move_violations) in the planner thread; it
        starts in cycle k_switch unless refused."""
        if not np.any(move.delta(self.nominal.n)):
            return
        future = self.start_planner().submit(self._plan_checked, q_start, move)
        self._pending.append(_PlannedMove(k_switch, k0, future, move, tag))
        self._busy_until = self._end_cycle(k_switch, move)

    def _end_cycle(self, k_switch: int, move: MoveSpec) -> int:
        """The cycle a move starting in cycle k_switch ends in (the busy window's end)."""
        return k_switch + int(round(move.duration_s / self.period_s))

    def start_planner(self) -> ThreadPoolExecutor:
        """The planner thread, started now if not yet. A real-time gateway starts it before its first cycle:
        started by the first cycle's move, the thread's start-up (and its first hold of the GIL) fell in that
        cycle. Lock-step and offline start it with the first move (no deadline there)."""
        if self._planner is None:
            self._planner = ThreadPoolExecutor(max_workers=1, thread_name_prefix="move-planner")
            self._planner.submit(lambda: None).result()  # its one thread running, waiting for work
        return self._planner

    def _plan_checked(self, q_start: np.ndarray, move: MoveSpec) -> tuple[ReferenceTable, list[str]]:
        """The planner thread's work: it waits at the cycle gate every few samples and between the stages of
        the plan (HoldOff: in real time most of the plan's Python takes the GIL between the cycles;
        lock-step and offline never close the gate, so it never waits there)."""
        pace = HoldOff()
        table = reference_for_move(self.nominal, q_start, move, self.period_s, self.feedforward, pace)
        tracking = is_tracking(self.kind, self.feedforward)
        same = self.feedforward == ("elastic" if tracking else "gravity")
        return table, move_violations(self.nominal, q_start, move, self.period_s, tracking, table if same else None,
                                      pace)
