"""Moves checked before they are accepted: position and velocity limits of the blend,
the INVDYN torque demand, one move at a time; config moves refused at load, run-time setpoints by a
`setpoint_refused` event naming joint, figure and limit."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from plumbing.validation import ConfigError
from robot_model.description import load_robot_description
from elastic_hil.app import run_in_process
from gateway.config import gateway_config_from_mapping, load_gateway_config
from gateway.control.moves import PLAN_LEAD_S, move_of, move_violations, reference_for_move
from gateway.control.trajectory import BLEND_PEAK_SLOPE, blend
from virtual_robot.config import load_robot_config

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
ROBOTS = CONFIGS / "robots"


def test_the_blend_peak_slope_is_the_sampled_maximum() -> None:
    tau = np.linspace(0.0, 1.0, 200001)
    assert blend(tau, 1).max() == pytest.approx(BLEND_PEAK_SLOPE, rel=1e-9)


def test_a_config_move_past_the_position_limit_is_refused_at_load_naming_joint_figure_and_limit() -> None:
    # the reviewer's case: joint 2 from -90 deg to +60 deg, past its +35 deg limit
    with pytest.raises(ConfigError) as e:
        gateway_config_from_mapping({"robot": "kr15_2.yaml", "move": {"joint": 2, "amplitude_deg": 150,
                                                                      "duration_s": 0.6}}, ROBOTS, "g.yaml")
    msg = str(e.value)
    assert msg.startswith("g.yaml: move.amplitude_deg: the move is refused")
    assert "joint 2: the move ends at +60.0 deg, past its upper position limit +35.0 deg" in msg
    assert "peak link velocity is 10.7 rad/s, over its limit 2.72 rad/s" in msg


def test_a_fast_three_joint_config_move_is_refused_on_velocity() -> None:
    with pytest.raises(ConfigError, match=r"joint 1: the move's peak link velocity is 4.3 rad/s, over its limit "
                                          r"2.72 rad/s"):
        gateway_config_from_mapping({"robot": "kr15_2.yaml", "move": {"amplitude_deg": [20, -15, 10],
                                                                      "duration_s": 0.2}}, ROBOTS, "g.yaml")
    with pytest.raises(ConfigError, match="drop 'joint'"):
        gateway_config_from_mapping({"robot": "kr15_2.yaml", "move": {"joint": 1, "amplitude_deg": [20, -15, 10]}},
                                    ROBOTS, "g.yaml")


def test_the_torque_check_reports_the_invdyn_demand_against_the_limit() -> None:
    desc = load_robot_description(ROBOTS / "kr15_2.yaml", 3)
    move = move_of(np.deg2rad([10.0, 0.0, 0.0]), 0.3)
    table = reference_for_move(desc, desc.q_initial_rad, move, 1e-3, "elastic")
    demand = float(np.abs(table.tau_d[:, 0]).max())
    assert move_violations(desc, desc.q_initial_rad, move, 1e-3) == []  # within the 1500 N m of joint 1
    weak = desc.with_changes(torque_limit_nm=np.array([0.5 * demand, 2000.0, 1200.0]))
    got = move_violations(weak, desc.q_initial_rad, move, 1e-3)
    assert got == [f"joint 1: the motor torque demand reaches {demand:.4g} N m, over its limit {0.5 * demand:.4g} N m"]


def _events(path: Path) -> list[dict]:
    with open(path, "rb") as f:
        return [json.loads(m.data) for _s, _c, m in make_reader(f).iter_messages(topics=["/events"])]


def test_a_feasible_three_joint_move_runs_and_bad_setpoints_are_refused_with_the_reason(tmp_path: Path) -> None:
    rc = load_robot_config(CONFIGS / "robot.yaml")
    rc = replace(rc, node=replace(rc.node, lockstep_timeout_s=1.0))
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    amps = np.deg2rad([6.0, -4.0, 5.0])
    gc = replace(gc, move=replace(move_of(amps, 0.4, 0.1), total_s=0.55))
    # the torque check needs a limit this small move breaks: joint 1's drive at 50 N m in the nominal model
    gc = replace(gc, nominal=gc.nominal.with_changes(torque_limit_nm=np.array([50.0, 2000.0, 1200.0])))
    gc = replace(gc, move=replace(gc.move, amplitudes_rad=(0.0, float(amps[1]), float(amps[2]))))

    def client(k, robot, gateway, stop) -> None:
        if k == 150:  # while the configured move runs: refused, never queued or replacing it
            gateway.request("setpoint", {"joint": 3, "amplitude_deg": 2.0, "duration_s": 0.3})
        if k == 700:  # past joint 2's +35 deg limit
            gateway.request("setpoint", {"joint": 2, "amplitude_deg": 150.0, "duration_s": 3.0})
        if k == 710:  # within position and velocity limits, over joint 1's 50 N m: refused once planned
            gateway.request("setpoint", {"amplitude_deg": [10.0, 0.0, 0.0], "duration_s": 0.3})
        if k == 900:  # a good one: runs
            gateway.request("setpoint", {"amplitude_deg": [0.0, 3.0, -3.0], "duration_s": 0.3})

    run = run_in_process(rc, gc, 1500, tmp_path / "m.mcap", channel="limits-1", robot_hook=client)
    ev = [e for e in _events(tmp_path / "m.mcap") if "setpoint" in e["kind"]]
    kinds = [(e["kind"], e["cycle"]) for e in ev]
    assert [k for k, _ in kinds] == ["setpoint_refused", "setpoint_refused", "setpoint_refused", "setpoint"], kinds
    assert ev[3]["payload"]["start_cycle"] == 900 + round(PLAN_LEAD_S * 1000)
    busy, limit, torque = (e["payload"]["reason"] for e in ev[:3])
    assert busy.startswith("busy: the move in progress runs until cycle")
    assert "joint 2: the move ends at +56.0 deg, past its upper position limit +35.0 deg" in limit  # from -94 deg
    assert "joint 1: the motor torque demand reaches" in torque and "over its limit 50 N m" in torque
    assert ev[2]["cycle"] <= 710 + round(PLAN_LEAD_S * 1000)  # refused before it would have started
    assert ev[3]["payload"]["request_cycle"] == 900 and ev[2]["payload"]["request_cycle"] == 710
    q = run.robot.plant.state.q - rc.description.q_initial_rad
    assert np.rad2deg(q) == pytest.approx([0.0, -1.0, 2.0], abs=0.15)  # both accepted moves, nothing else
    # replay applies each request in the cycle it was made, not when its check was logged: bit for bit
    from gateway.replay import replay
    res = replay(tmp_path / "m.mcap", gc)
    recorded = {r["cycle"]: r for r in res.recorded}
    assert len(res.replayed) >= 1400
    assert all(json.dumps(r, sort_keys=True) == json.dumps(recorded[r["cycle"]], sort_keys=True) for r in res.replayed)


def test_a_refused_setpoint_over_zenoh_comes_back_as_a_setpoint_refused_event(tmp_path: Path) -> None:
    """A real Zenoh session on loopback (multicast scouting off) puts an infeasible setpoint on
    cmd/setpoint and receives the gateway's `setpoint_refused` event, reason included."""
    import socket
    import threading
    import time

    from plumbing.zenoh_session import ZenohSettings, open_session

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    rc = load_robot_config(CONFIGS / "robot.yaml")
    rc = replace(rc, node=replace(rc.node, lockstep_timeout_s=1.0))
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    gc = replace(gc, zenoh=ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",)), move=replace(gc.move, amplitude_rad=0.0))
    client = open_session(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",)))
    got: list[dict] = []
    seen = threading.Event()

    def on_event(sample) -> None:
        e = json.loads(sample.payload.to_bytes())
        if e["kind"].startswith("setpoint"):
            got.append(e)
            seen.set()

    sub = client.declare_subscriber("elastic-hil/kr15_2/gateway/events", on_event)
    bad = {"joint": 2, "amplitude_deg": 150.0, "duration_s": 3.0}

    def send_before_the_first_cycle(k, robot, gateway, stop) -> None:
        if k == 0:  # a put before the sessions are connected is lost: repeat until the gateway holds it
            deadline = time.monotonic() + 30.0
            while not gateway.requests and time.monotonic() < deadline:
                client.put("elastic-hil/kr15_2/gateway/cmd/setpoint", json.dumps(bad))
                time.sleep(0.2)

    try:
        run_in_process(rc, gc, 300, tmp_path / "z.mcap", channel="limits-zenoh", zenoh=True,
                       robot_hook=send_before_the_first_cycle)
        assert seen.wait(10.0)
    finally:
        sub.undeclare()
        client.close()
    refused = [e for e in got if e["kind"] == "setpoint_refused"]
    assert refused and all(e["kind"] == "setpoint_refused" for e in got)
    assert "joint 2: the move ends at +60.0 deg, past its upper position limit +35.0 deg" in refused[0]["payload"]["reason"]
    from gateway.runtime.requests import quote
    assert refused[0]["payload"]["requested"] == quote(bad)  # quoted (bounded) as every refusal quotes


@pytest.mark.parametrize("robot, joints", [("kr15_2.yaml", 3), ("kr15_2.yaml", 6), ("lwr_axis2.yaml", 1)])
def test_the_hold_is_the_static_equilibrium_each_feedforward_reaches_at_rest(robot: str, joints: int) -> None:
    """rest_reference in closed form against each feedforward's table of a constant q_d (the hold's old
    way: a 2 ms move of amplitude 0), and both against the statics of model (2): K (theta - q) = g(q) = tau_d."""
    import pinocchio as pin

    from gateway.control.moves import MoveSpec, rest_reference

    desc = load_robot_description(ROBOTS / robot, joints)
    rng = np.random.default_rng(7)
    q = rng.uniform(desc.q_lower_rad, desc.q_upper_rad)
    g = pin.computeGeneralizedGravity(desc.model, desc.model.createData(), q)
    hold = rest_reference(desc, q, 1e-3)
    x, tau_d = hold.at(0)
    n = desc.n
    assert np.abs(g).max() > 1.0  # a pose where gravity loads the joints: the check below has something to check
    assert np.allclose(desc.K * (x[:n] - x[n:2 * n]), g, rtol=1e-12, atol=1e-9) and np.array_equal(x[n:2 * n], q)
    assert np.array_equal(tau_d, g) and not np.any(x[2 * n:])
    still = MoveSpec(1, 0.0, 1.0, 1.0, 2e-3)
    for feedforward in ("elastic", "rigid", "gravity"):
        table = reference_for_move(desc, q, still, 1e-3, feedforward)
        for k in range(len(table.tau_d)):
            xk, tk = table.at(k)
            assert np.allclose(xk, x, rtol=1e-12, atol=1e-12 * np.abs(x).max()), (feedforward, k)
            assert np.allclose(tk, tau_d, rtol=1e-12, atol=1e-12 * np.abs(g).max()), (feedforward, k)


def test_a_paced_plan_calls_its_pace_every_few_samples_and_is_the_same_table() -> None:
    """The planner thread's yield to the cycle (HoldOff at the gate) changes when the table is built, not what."""
    from gateway.control.trajectory import PACE_SAMPLES

    desc = load_robot_description(ROBOTS / "kr15_2.yaml", 3)
    move = move_of(np.deg2rad([10.0, -5.0, 5.0]), 0.3)
    for feedforward in ("elastic", "rigid", "gravity"):
        calls = []
        paced = reference_for_move(desc, desc.q_initial_rad, move, 1e-3, feedforward, lambda: calls.append(1))
        plain = reference_for_move(desc, desc.q_initial_rad, move, 1e-3, feedforward)
        n_samples = len(plain.tau_d)
        # once before the blend, then every PACE_SAMPLES samples of the per-sample loop, and before each of
        # INVDYN's three fixed-point passes
        passes = 3 if feedforward == "elastic" else 0
        assert len(calls) == 1 + -(-n_samples // PACE_SAMPLES) + passes and n_samples > 10 * PACE_SAMPLES
        assert np.array_equal(paced.x_d, plain.x_d) and np.array_equal(paced.tau_d, plain.tau_d)
