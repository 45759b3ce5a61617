"""Nothing a request carries gets past the safety layer. Validation at the edge
(gateway.runtime.requests), the E-stop latch, a queue that keeps the safety requests, FAULT that an arm
cannot overwrite, and gain changes checked on the sampled closed loop (gateway.control.sampled_loop)."""

from __future__ import annotations

import itertools
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from elastic_hil.app import run_in_process
from gateway.config import load_gateway_config
from gateway.control.controllers import joint_state_space
from gateway.runtime.requests import MAX_DEPTH, MAX_PAYLOAD_BYTES, from_key, parse_payload, validate
from gateway.runtime.gateway import State
from gateway.control.sampled_loop import sampled_spectral_radius, zero_order_hold
from virtual_robot.config import load_robot_config
from virtual_robot.faults import Fault

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
_ch = itertools.count()
KEYS = {"mode": {"mode": "arm"}, "torque": {"tau_m": [0.0, 0.0, 0.0]}, "gains": {"kp": [1.0, 2.0, 3.0]},
        "setpoint": {"joint": 1, "amplitude_deg": 5.0, "duration_s": 1.0}}


def _events(path: Path) -> list[dict]:
    with open(path, "rb") as f:
        return [json.loads(m.data) for _, c, m in make_reader(f).iter_messages() if c.topic == "/events"]


@pytest.mark.parametrize("key", sorted(KEYS))
@pytest.mark.parametrize("bad", ["NaN", "Infinity", "-Infinity", "1e309"])
def test_non_finite_numbers_are_refused_on_every_key(key: str, bad: str) -> None:
    good = KEYS[key]
    assert from_key(key, parse_payload(json.dumps(good).encode())[0], 3)[0] is not None
    for field in good:
        value = good[field]
        text = json.dumps({**good, field: [bad, 0, 0] if isinstance(value, list) else bad}).replace(f'"{bad}"', bad)
        obj, why = parse_payload(text.encode())
        if not why:
            _, why = from_key(key, obj, 3)
        assert why, text


@pytest.mark.parametrize("joint", ["1", 1.9, True, 0, 4, None])
def test_a_joint_is_an_integer_in_range_never_coerced(joint) -> None:
    req, why = validate("setpoint", {"joint": joint, "amplitude_deg": 5.0}, 3)
    assert req is None and "joint" in why


def test_nesting_and_size_are_bounded_before_parsing() -> None:
    deep = b"[" * 2000 + b"]" * 2000  # 100,000 deep gave a RecursionError traceback (now: too big first)
    assert "deep" in parse_payload(deep)[1]
    assert parse_payload(b"[" * MAX_DEPTH + b"]" * MAX_DEPTH)[1] == ""
    big = json.dumps({"tau_m": [0.0] * 3, "x": "a" * MAX_PAYLOAD_BYTES}).encode()
    assert "bytes" in parse_payload(big)[1]
    req, why = validate("torque", {"tau_m": [0.0, 0.0, 0.0], "pad": "a" * 100_000}, 3)
    assert req is None and len(why) < 400  # a refusal quotes a bounded part of the payload


def test_zoh_of_the_open_loop_has_the_continuous_poles_mapped_by_exp() -> None:
    """z = e^{s T}: with k = 0 the sampled loop's eigenvalues are those of e^{A T}."""
    B, K, D, m, T = 0.4, 8000.0, 5.0, 2.0, 1e-3
    A, b = joint_state_space(B, K, D, m)
    Ad, _ = zero_order_hold(A, b, T)
    z = np.sort_complex(np.linalg.eigvals(Ad))
    assert np.allclose(z, np.sort_complex(np.exp(np.linalg.eigvals(A) * T)), atol=1e-9)
    assert sampled_spectral_radius(B, K, D, m, np.zeros(4), T) == pytest.approx(float(np.max(np.abs(z))))


def _configs(**safety):
    rc = load_robot_config(CONFIGS / "robot.yaml")
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    return rc, (replace(gc, safety=replace(gc.safety, **safety)) if safety else gc)


def test_estop_latches_is_never_dropped_and_only_a_reset_clears_it(tmp_path) -> None:
    rc, gc = _configs()
    seen = {}

    def operator(k, robot, gateway, stop) -> None:
        if k == 100:  # the reviewer's flood: 5000 arms, then an E-stop (it was dropped: ACTIVE)
            for _ in range(5000):
                gateway.request("arm")
            gateway.request("estop")
        if k == 150:
            seen["flood"] = gateway.state
            gateway.request("arm")
        if k == 200:
            seen["arm"] = gateway.state
            gateway.request("reset")
            gateway.request("arm")
        if k == 250:
            seen["reset_arm"] = gateway.state

    run_in_process(rc, gc, 260, tmp_path / "e.mcap", channel=f"sr-{next(_ch)}", robot_hook=operator)
    assert seen == {"flood": State.FAULT, "arm": State.FAULT, "reset_arm": State.ACTIVE}
    kinds = [e["kind"] for e in _events(tmp_path / "e.mcap")]
    assert "estop" in kinds and "arm_refused" in kinds and "reset" in kinds
    assert any("queue full" in e["payload"].get("reason", "") for e in _events(tmp_path / "e.mcap"))


def test_a_fault_while_an_arm_is_pending_is_not_overwritten(tmp_path) -> None:
    # 20 cycles without motor positions (each waits out half the lock-step timeout): stale -> FAULT
    # after 5; arms while still stale are refused, the arm after the sensors are back is taken
    rc, gc = _configs()
    rc = replace(rc, faults=(Fault("drop_frame", 200, 220, {"frame": "ROBOT_MOTOR_POS"}),))
    seen = {}

    def operator(k, robot, gateway, stop) -> None:
        if k in (208, 212):  # arms while the sensors are still stale
            gateway.request("arm")
        if k == 216:
            seen["stale"] = gateway.state
            gateway.request("setpoint", {"joint": 1, "amplitude_deg": 5.0, "duration_s": 1.0})
        if k == 240:
            gateway.request("arm")
        if k == 260:
            seen["recovered"] = gateway.state

    run_in_process(rc, gc, 270, tmp_path / "f.mcap", channel=f"sr-{next(_ch)}", robot_hook=operator)
    assert seen == {"stale": State.FAULT, "recovered": State.ACTIVE}
    ev = _events(tmp_path / "f.mcap")
    assert [e["cycle"] for e in ev if e["kind"] == "activated"][1] >= 240
    assert any(e["kind"] == "request_refused" and "in FAULT" in e["payload"]["reason"] for e in ev)


@pytest.mark.parametrize("ratio, phrase", [(1e6, "sampled closed loop"), (10.0, "configured bound")])
def test_gains_x1000_are_refused_by_the_sampled_loop_and_the_bound(tmp_path, ratio: float, phrase: str) -> None:
    rc, gc = _configs(max_gain_ratio=ratio)
    seen = {}

    def tuner(k, robot, gateway, stop) -> None:
        if k == 50:
            seen["design"] = gateway.core.controller.k_rows
            gateway.request("gains", {"k_rows": (seen["design"] * 1000).tolist()})
        if k == 100:
            seen["after"] = gateway.core.controller.k_rows

    run_in_process(rc, gc, 110, tmp_path / "g.mcap", channel=f"sr-{next(_ch)}", robot_hook=tuner)
    assert gc.controller.kind == "full_state" and np.array_equal(seen["after"], seen["design"])
    refused = [e for e in _events(tmp_path / "g.mcap") if e["kind"] == "gains_refused"]
    assert len(refused) == 1 and phrase in refused[0]["payload"]["reason"]


def test_the_latency_histogram_has_fixed_memory_and_percentiles_within_one_percent() -> None:
    from gateway.runtime.stats import LogHistogram
    rng = np.random.default_rng(3)
    v = rng.lognormal(np.log(80.0), 0.6, 200_000)
    h = LogHistogram()
    before = h.counts.nbytes
    for x in v.tolist():
        h.add(x)
    assert h.counts.nbytes == before and h.n == len(v) and h.max == v.max()
    for p in (50, 99, 99.9):
        assert h.percentile(p) == pytest.approx(float(np.percentile(v, p)), rel=0.011)


def test_a_long_move_is_never_awaited_in_a_real_time_cycle() -> None:
    """The longest move (MAX_MOVE_S: tens of thousands of INVDYN rows, far more than a cycle) is not
    planned by its start cycle: the reference holds, and the move starts whole once planned (its k0
    shifted by the cycles it was late)."""
    from drivers.bus import open_bus
    from gateway.control.moves import MAX_MOVE_S
    from gateway.runtime.gateway import Gateway

    _, gc = _configs()
    gc = replace(gc, move=replace(gc.move, duration_s=0.01, total_s=0.26))  # the configured move: short, done first
    with open_bus(replace(gc.bus, channel=f"sr-{next(_ch)}")) as bus:
        gw = Gateway(gc, bus)  # real time: plan_wait_s 0
        core = gw.core
        core.start(0, gc.nominal.q_initial_rad.copy())
        core.wait_planned()
        core.reference_at(399)  # past the configured move: one move at a time, so the next may come
        deferred_before = core.plans_deferred
        k_start = core.plan_move(400, 1, np.deg2rad(10.0), MAX_MOVE_S)
        future = core.planner._pending[-1].future
        x, _ = core.reference_at(k_start)
        assert not future.done() and core.plans_deferred == deferred_before + 1
        assert np.array_equal(x, core.reference.at(k_start - core.k0)[0])
        core.wait_planned()
        x_late, _ = core.reference_at(k_start + 5)
        assert core.k0 == k_start + 1 and np.allclose(x_late, future.result()[0].at(4)[0])
