"""Requests over a real Zenoh session (loopback, multicast scouting off): hostile payloads on
every cmd/ key are refused with an event each, none reaches the torque, and a payload past what
the keys need is stopped by Zenoh's max_message_size before the gateway holds it."""

from __future__ import annotations

import socket
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from plumbing.zenoh_session import ZenohSettings, open_session
from elastic_hil.app import run_in_process
from gateway.config import load_gateway_config
from gateway.runtime.gateway import State
from virtual_robot.config import load_robot_config

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
HOSTILE = [
    ("torque", b'{"tau_m": [NaN, 0, 0]}'), ("torque", b'{"tau_m": [Infinity, 0, 0]}'),
    ("torque", b'{"tau_m": [1e309, 0, 0]}'), ("torque", b'{"tau_m": [true, 0, 0]}'),
    ("setpoint", b'{"joint": "1", "amplitude_deg": 5}'), ("setpoint", b'{"joint": 1.9, "amplitude_deg": 5}'),
    ("setpoint", b'{"joint": true, "amplitude_deg": 5}'), ("setpoint", b'{"joint": 1, "amplitude_deg": NaN}'),
    ("gains", b'{"k_rows": [[Infinity, 0, 0, 0]]}'), ("gains", b'{"kp": -Infinity}'),
    ("mode", b'{"mode": NaN}'), ("mode", b'{"mode": "arm", "x": 1e309}'),
    ("mode", b"[" * 5000 + b"]" * 5000), ("bogus", b"{}"), ("torque", b"not json"),
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_hostile_payloads_on_every_key_are_refused_over_zenoh(tmp_path) -> None:
    port = _free_port()
    rc = load_robot_config(CONFIGS / "robot.yaml")
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    gc = replace(gc, controller=replace(gc.controller, kind="external"),
                 zenoh=replace(gc.zenoh, enabled=True, listen=(f"tcp/127.0.0.1:{port}",), connect=()))
    seen: dict[str, object] = {}

    def client(k, robot, gateway, stop) -> None:
        if k == 20:
            s = open_session(ZenohSettings(connect=(f"tcp/127.0.0.1:{port}",)))
            seen["session"] = s
            time.sleep(0.5)  # the link up before the first put (lock-step: the robot waits for us)
            s.put("elastic-hil/kr15_2/gateway/cmd/torque", b"{" + b'"pad": "' + b"a" * 200_000 + b'"}')
            for key, payload in HOSTILE:
                s.put(f"elastic-hil/kr15_2/gateway/cmd/{key}", payload)
            deadline = time.monotonic() + 30.0  # until every refusal is in the queue (generous: a shared host)
            while time.monotonic() < deadline and len(gateway.requests) < len(HOSTILE):
                time.sleep(0.01)
        if k == 40:
            seen["refused"] = gateway.stats.requests_refused
            seen["tau"] = robot.plant.tau_m_applied.copy()
            seen["state"] = gateway.state
            seen["session"].close()

    run_in_process(rc, gc, 50, tmp_path / "z.mcap", channel="sz-0", zenoh=True, robot_hook=client)
    assert seen["refused"] == len(HOSTILE)  # the 200 kB one never arrived: Zenoh dropped it
    assert seen["state"] is State.ACTIVE and np.all(seen["tau"] == 0.0)
