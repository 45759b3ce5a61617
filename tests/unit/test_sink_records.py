"""The sinks' hand-off (gateway.sinks.records): the cycle hands one tuple, the sinks make the dicts later.
A real lock-step run with a real MCAP writer: what the file holds, made in the serializer's thread
after the cycle went on, is what a publish made from the same cycle at once; a sent frame handed as
(id, data, fd) is recorded as its Message was."""

from __future__ import annotations

import json

import can
import numpy as np

from plumbing.jsonenc import dumps
from elastic_hil.app import run_in_process
from gateway.config import load_gateway_config
from gateway.sinks.mcap_format import frame_record
from gateway.sinks.mcap_reader import read_mcap
from gateway.sinks.records import CYCLE_NAMES, CycleRecord, cycle_records
from gateway.sinks.base import cycle_publisher
from virtual_robot.config import load_robot_config

KEYS = {"measurement": {"cycle", "theta", "tau_j", "acc", "flags"},
        "estimate": {"cycle", "theta", "q", "dtheta", "dq", "ddq", "sigma_min", "acc_flagged"},
        "command": {"cycle", "tau_m", "q_d", "mode", "controller", "tau_applied"},
        "diagnostics": {"cycle", "latency_us", "compute_us", "overruns", "frame_errors", "state"}}


def test_the_records_made_later_are_the_ones_made_at_hand_off(tmp_path) -> None:
    path, cycles = tmp_path / "run.mcap", 300
    at_once: dict[str, dict[int, dict]] = {name: {} for name in CYCLE_NAMES}

    def collect(name: str, rec: dict) -> None:  # a plain publish: expanded on the cycle thread, serialized now
        if name in at_once:
            at_once[name][rec["cycle"]] = json.loads(dumps(rec))

    def hook(k, robot, gateway, stop) -> None:
        if k == 0:
            gateway.publish = collect

    run = run_in_process(load_robot_config("configs/robot.yaml"), load_gateway_config("configs/gateway.yaml"),
                         cycles, path, channel="sink-records", robot_hook=hook)
    assert run.gateway.state.value == "ACTIVE"
    logged: dict[str, dict[int, dict]] = {name: {} for name in CYCLE_NAMES}
    for topic, _, data in read_mcap(path).messages:
        if topic.strip("/") in logged:
            rec = json.loads(data)
            logged[topic.strip("/")][rec["cycle"]] = rec
    for name in CYCLE_NAMES:
        assert set(logged[name]) == set(range(cycles)), name  # lossless: every cycle, each once
        common = sorted(set(at_once[name]))
        assert len(common) > cycles - 5, name  # the hook replaced publish in cycle 0
        for k in common:
            assert logged[name][k] == at_once[name][k], (name, k)  # nothing written after the hand-off
            assert set(logged[name][k]) == KEYS[name]
    # the estimate's state is xi = (theta, q, theta', q') over the observed joints, and the mode a state name
    assert all(len(r["q"]) == len(r["theta"]) == len(r["dq"]) for r in logged["estimate"].values())
    assert {r["mode"] for r in logged["command"].values()} <= {"INACTIVE", "ACTIVE", "FAULT"}


def test_a_plain_publish_gets_the_four_records_in_order() -> None:
    n = 2
    xi = np.arange(4 * n, dtype=float)
    c = CycleRecord(7, xi[:n], None, None, 3, xi, np.zeros(n), float("nan"), False, np.ones(n), np.zeros(n), "ACTIVE",
                    "motor_pd", np.zeros(n), 120.0, 80.0, 1, 0, n)
    got: list[tuple[str, dict]] = []
    cycle_publisher(lambda name, rec: got.append((name, rec)))(c)
    assert [name for name, _ in got] == list(CYCLE_NAMES) == [name for name, _ in cycle_records(c)]
    m, e = got[0][1], got[1][1]
    assert m["tau_j"].tolist() == [0.0, 0.0] and m["acc"].tolist() == [0.0, 0.0, 0.0]  # not measured yet: zeros
    assert e["sigma_min"] == -1.0  # not finite (no (11) solve this cycle): -1, as JSON can carry it
    assert e["dtheta"].tolist() == [4.0, 5.0] and e["dq"].tolist() == [6.0, 7.0]


def test_a_sent_frame_as_a_tuple_is_recorded_as_its_message() -> None:
    for cid, data, fd in ((0x101, bytes(range(8)), False), (0x181, bytes(range(24)), True)):
        msg = can.Message(arbitration_id=cid, data=data, is_extended_id=False, is_fd=fd, bitrate_switch=fd)
        assert frame_record((cid, data, fd)) == frame_record(msg)
