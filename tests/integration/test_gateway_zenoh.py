"""The gateway on Zenoh (loopback only, multicast scouting off): another process sees estimates and
sends a setpoint that changes the motion; a slow subscriber does not change the cycle."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
import textwrap
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from plumbing.zenoh_session import ZenohSettings
from elastic_hil.app import run_in_process
from gateway.config import load_gateway_config
from virtual_robot.config import load_robot_config

CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


SUBSCRIBER = textwrap.dedent("""
    import json, sys, time, zenoh
    from plumbing.zenoh_session import ZenohSettings, open_session
    port, seconds, slow = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
    s = open_session(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",)))
    got = []
    def on(sample):
        got.append(json.loads(sample.payload.to_bytes())["cycle"])
        if slow: time.sleep(slow)  # a slow client
    sub = s.declare_subscriber("elastic-hil/kr15_2/gateway/estimate", on)
    time.sleep(1.0)
    s.put("elastic-hil/kr15_2/gateway/cmd/setpoint", json.dumps({"joint": 1, "amplitude_deg": -10.0, "duration_s": 0.5}))
    print("sent", flush=True)
    t0 = time.time()
    while time.time() - t0 < seconds: time.sleep(0.05)
    print(json.dumps({"received": len(got), "first": got[:1], "last": got[-1:]}), flush=True)
    s.close()
""")


def _wait_for_line(proc: subprocess.Popen, line: str) -> None:
    """Hold the (lock-step) robot until the client process says ``line``: the test's timing is the
    client's progress, not a guess at how fast this host starts a Python process."""
    while True:
        got = proc.stdout.readline()
        if got == "" or got.strip() == line:  # "" is EOF: the client died, its stderr says why
            return


def _run_with_subscriber(tmp_path, slow_s: float):
    port = _free_port()
    rc = load_robot_config(CONFIGS / "robot.yaml")
    rc = replace(rc, node=replace(rc.node, lockstep_timeout_s=0.1))
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    gc = replace(gc, zenoh=ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",)),
                 move=replace(gc.move, amplitude_rad=0.0))
    proc = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, str(port), "6", str(slow_s)], cwd=CONFIGS.parent,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def wait_for_client(k, robot, gateway, stop) -> None:
        if k == 0:
            _wait_for_line(proc, "sent")  # the subscriber is connected and its setpoint is on the way
    try:
        run = run_in_process(rc, gc, 3000, tmp_path / "z.mcap", channel=f"zenoh-{port}", zenoh=True,
                             robot_hook=wait_for_client)
    finally:
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-2000:]
    return run, json.loads(out.strip().splitlines()[-1])


def test_subscriber_in_another_process_receives_estimates_and_a_setpoint_moves_the_arm(tmp_path) -> None:
    run, result = _run_with_subscriber(tmp_path, 0.0)
    assert result["received"] > 1000
    q1 = run.robot.plant.state.q[0]
    assert abs(np.rad2deg(q1) + 10.0) < 0.5  # the setpoint published by the other process moved joint 1 by -10 deg
    assert run.gateway.stats.cycles == 3000


def test_slow_subscriber_leaves_cycle_timing_unchanged(tmp_path) -> None:
    fast, _ = _run_with_subscriber(tmp_path, 0.0)
    slow, res = _run_with_subscriber(tmp_path, 0.01)  # 10 ms per message: 10x slower than the cycle
    f, s = fast.gateway.stats.summary(), slow.gateway.stats.summary()
    print(f"\ncompute p50 {f['compute_us_p50']:.0f} vs {s['compute_us_p50']:.0f} us; "
          f"p99 {f['compute_us_p99']:.0f} vs {s['compute_us_p99']:.0f} us; slow client got {res['received']}")
    # a hand-off that waited for this client would put its 10 000 us into every cycle; the margin is
    # for this shared host's load changing between the two runs, not for the client
    assert s["compute_us_p50"] < 2 * f["compute_us_p50"] + 500
    assert slow.gateway.stats.cycles == 3000


OPERATOR = textwrap.dedent("""
    import json, sys, time, zenoh
    from plumbing.zenoh_session import ZenohSettings, open_session
    port = int(sys.argv[1])
    s = open_session(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",)))
    time.sleep(1.5)
    status = None
    for _ in range(20):  # the queryable may need a moment to be known
        replies = list(s.get("elastic-hil/kr15_2/gateway/status", timeout=2.0))
        ok = [r.ok for r in replies if r.ok is not None]
        if ok:
            status = json.loads(ok[0].payload.to_bytes())
            break
        time.sleep(0.1)
    for key, bad in (("mode", "not json"), ("mode", json.dumps({"mode": "stop"})), ("fly", "{}")):
        s.put(f"elastic-hil/kr15_2/gateway/cmd/{key}", bad)  # each refused, by one event
    s.put("elastic-hil/kr15_2/gateway/cmd/mode", json.dumps({"mode": "estop"}))
    print("sent", flush=True)
    time.sleep(1.0)
    print(json.dumps({"status": status}), flush=True)
    s.close()
""")


def test_status_queryable_and_estop_over_zenoh(tmp_path) -> None:
    from gateway.runtime.gateway import State
    port = _free_port()
    rc = load_robot_config(CONFIGS / "robot.yaml")
    rc = replace(rc, node=replace(rc.node, lockstep_timeout_s=0.1))
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    gc = replace(gc, zenoh=ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",)))
    proc = subprocess.Popen([sys.executable, "-c", OPERATOR, str(port)], cwd=CONFIGS.parent,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)

    def pace(k, robot, gateway, stop) -> None:
        if k == 0:  # before the first cycle: a robot held later would be a silent robot (a fault of its own)
            _wait_for_line(proc, "sent")  # the status was queried and the E-stop is on the way

    try:
        run = run_in_process(rc, gc, 2500, tmp_path / "op.mcap", channel=f"zenoh-{port}", zenoh=True, robot_hook=pace)
    finally:
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-2000:]
    status = json.loads(out.strip().splitlines()[-1])["status"]
    assert status is not None and status["robot"] == "kr15_2" and status["controller"] == "full_state"
    assert run.gateway.state is State.FAULT and "E-stop" in run.gateway.fault_reason
    from drivers.frames import RobotMode
    assert run.robot.mode is RobotMode.ESTOP
    from tests.integration.test_gateway_runtime import _read
    refused = [e["payload"] for e in _read(tmp_path / "op.mcap")["/events"] if e["kind"] == "request_refused"]
    reasons = {r["key"].rsplit("/", 1)[-1] + ": " + r["reason"] for r in refused}
    assert len(refused) == 3 and {r.split(":")[0] for r in reasons} == {"mode", "fly"}
    assert any("not JSON" in r for r in reasons) and any("'stop'" in r for r in reasons) and \
        any(r.startswith("fly: no such request") for r in reasons)
