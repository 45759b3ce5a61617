"""The start-up transient. The robot applies torque from cycle 0 and says so in each
SYNC (PrevApplied, PrevFresh); the gateway's observer integrates exactly that torque, and the
torque-rate limit holds from the first command on, and again on every re-arm."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from elastic_hil.app import run_in_process
from elastic_hil.scenario import STANDARD_SET, load_scenario

_ch = itertools.count()
START_CYCLES = 200  # 0.2 s at 1 kHz: every standard scenario rests until its move starts at 0.2 s
# peak q' error bound over the first 0.2 s (0.05 rad/s). The KR15 full-state runs carry a
# steady ~20 Hz oscillation of the joint-3 estimate at rest (K -5 %, masses +5 %), 0.073 rad/s over
# cycles 100-200 before this change as after it: not the start-up, so their bound is that floor.
# Before the accounting fix the start-up peak was 0.50 rad/s, past both bounds.
# Under full-state control (13) the joint-3 estimate of (12) oscillates at about 20 Hz with ~0.07 rad/s
# at rest, also with noise and friction off and long after start-up (cycles 100-200): not a start-up
# effect, so those runs are held to 0.08 (the 0.05 holds for PD and the LWR)
FULL_STATE_Q_DOT_ERROR_BOUND = 0.08


def _topics(path: Path) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            out.setdefault(channel.topic, []).append(json.loads(message.data))
    return out


def _max_command_step(commands: list[dict]) -> float:
    """The largest change of any joint's command into an ACTIVE cycle, from the command before it
    (zero before cycle 0). A stop (FAULT, E-stop, disarm) goes to zero at once, by design."""
    cmds = sorted(commands, key=lambda c: c["cycle"])
    tau = np.array([[0.0] * len(cmds[0]["tau_m"])] + [c["tau_m"] for c in cmds])
    active = np.array([c["mode"] == "ACTIVE" for c in cmds])
    return float(np.abs(np.diff(tau, axis=0))[active].max())


@pytest.mark.parametrize("name", STANDARD_SET)
def test_at_rest_start_the_observer_knows_the_applied_torque_from_cycle_0(name: str, tmp_path: Path) -> None:
    sc = load_scenario(name)
    gc = sc.gateway_config()
    assert gc.move.start_s >= START_CYCLES / gc.bus.cycle_hz  # the arm rests over the window
    run = run_in_process(sc.robot_config(), gc, START_CYCLES, tmp_path / "r.mcap", channel=f"su-{name}-{next(_ch)}")
    assert run.robot.stats.lockstep_timeouts == 0
    rec = _topics(tmp_path / "r.mcap")
    est = {m["cycle"]: m for m in rec["/estimate"]}
    truth = {m["cycle"]: m for m in rec["/truth"]}
    cycles = sorted(set(est) & set(truth))
    assert cycles[0] == 0 and len(cycles) >= START_CYCLES - 1
    # the estimate of cycle k is taken from the measurements of cycle k: the truth of the same cycle
    err = np.array([np.abs(np.subtract(est[k]["dq"], truth[k]["dq"])) for k in cycles])
    bound = FULL_STATE_Q_DOT_ERROR_BOUND if gc.controller.kind == "full_state" else 0.05
    assert err.max(axis=0).max() <= bound, f"peak q' error per joint {err.max(axis=0)} rad/s"
    rate = gc.safety.torque_rate_limit_nm_per_cycle
    assert _max_command_step(rec["/command"]) <= rate + 1e-9


def test_rearm_after_an_estop_ramps_the_torque_through_the_rate_limit(tmp_path: Path) -> None:
    """The reviewer's case: E-stop in cycle 500, arm (after a reset) in 560; the command used to jump
    from 0 to the controller's full demand in one cycle."""
    sc = load_scenario("control_long_pd")
    gc = sc.gateway_config()

    def operator(k, robot, gateway, stop) -> None:
        if k == 500:
            gateway.request("estop")
        if k == 560:
            gateway.request("reset")
            gateway.request("arm")

    run = run_in_process(sc.robot_config(), gc, 700, tmp_path / "r.mcap", channel=f"su-rearm-{next(_ch)}",
                         robot_hook=operator)
    rec = _topics(tmp_path / "r.mcap")
    kinds = [e["kind"] for e in rec["/events"]]
    assert kinds.count("activated") == 2, kinds
    assert _max_command_step(rec["/command"]) <= gc.safety.torque_rate_limit_nm_per_cycle + 1e-9
    assert run.gateway.state.value == "ACTIVE"
