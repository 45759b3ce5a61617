"""Two processes in real time: the udp_multicast guard, the real-time hygiene, and a short real-time run
of robot and gateway as two processes in a private network namespace (checked for completeness, not
for timing: this host is shared and stalls)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from drivers.bus import (
    UDP_MULTICAST, UDP_MULTICAST_GROUP, BusSettings, namespace_interfaces, open_bus, udp_multicast_refusal,
)
from drivers.errors import BusConfigError
from plumbing.rt_hygiene import pick_cpu
from elastic_hil import realtime_run as namespaces

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable


def _namespace_or_skip() -> None:
    problem = namespaces.namespace_problem()
    if problem:
        pytest.skip(f"no private network namespace here: {problem}")


def _in_namespace(setup: str, code: str, timeout: float = 120) -> subprocess.CompletedProcess:
    """``code`` (Python) in a fresh network namespace after the shell ``setup``."""
    return subprocess.run(["unshare", "--net", "--", "sh", "-c", f'{setup} && exec "$@"', "sh", PY, "-c", code],
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT)


# ---- the guard ------------------------------------------------------------------------------------
def test_udp_multicast_is_refused_on_a_namespace_with_eth0_and_allowed_on_lo_alone():
    why = udp_multicast_refusal(["lo", "eth0"])
    assert why is not None and "eth0" in why and "leave the machine" in why
    assert "docker0" in udp_multicast_refusal(["eth0", "docker0", "lo"])
    assert udp_multicast_refusal([]) is not None  # a namespace without even lo: nothing known is safe
    assert udp_multicast_refusal(["lo"]) is None


def test_open_bus_refuses_udp_multicast_here_before_opening_a_socket(monkeypatch):
    if udp_multicast_refusal(namespace_interfaces()) is None:
        pytest.skip("this test runs in a namespace with only lo: nothing to refuse")
    with pytest.raises(BusConfigError, match="refusing python-can's udp_multicast"):
        open_bus(BusSettings(interface=UDP_MULTICAST, channel=UDP_MULTICAST_GROUP))
    # chosen by python-can's environment variable, not the config: refused all the same
    monkeypatch.setenv("CAN_INTERFACE", UDP_MULTICAST)
    with pytest.raises(BusConfigError, match="udp_multicast"):
        open_bus(BusSettings(interface=None, channel=UDP_MULTICAST_GROUP))


OPEN_UDP = ("from drivers.bus import *\n"
            "try:\n"
            "    b = open_bus(BusSettings(interface='udp_multicast', channel=UDP_MULTICAST_GROUP)); print('opened')\n"
            "    b.shutdown()\n"
            "except BusConfigError as e:\n"
            "    print('refused:', e)\n")


def test_the_guard_for_real_refuses_in_a_namespace_with_an_eth0_and_opens_with_lo_only():
    _namespace_or_skip()
    base = namespaces.NAMESPACE_SETUP
    veth = _in_namespace(f"{base} && ip link add eth0 type veth peer name eth1", OPEN_UDP)
    if "veth" in veth.stderr or "Unknown device type" in veth.stderr:
        pytest.skip(f"no veth in this kernel: {veth.stderr.strip()}")
    assert "refused:" in veth.stdout and "eth0" in veth.stdout, veth.stdout + veth.stderr
    lo_only = _in_namespace(base, OPEN_UDP)
    assert lo_only.stdout.strip() == "opened", lo_only.stdout + lo_only.stderr


def test_a_frame_crosses_two_processes_on_udp_multicast_in_the_namespace():
    _namespace_or_skip()
    code = ("import subprocess, sys, can\n"
            "from drivers.bus import *\n"
            "rx = open_bus(BusSettings(interface='udp_multicast', channel=UDP_MULTICAST_GROUP), [0x90])\n"
            "send = ('import can; from drivers.bus import *; b = open_bus(BusSettings(interface=\"udp_multicast\", '\n"
            "        'channel=UDP_MULTICAST_GROUP)); b.send(can.Message(arbitration_id=0x91, data=b\"no\", '\n"
            "        'is_extended_id=False)); b.send(can.Message(arbitration_id=0x90, data=b\"hi\", is_extended_id=False)); '\n"
            "        'b.shutdown()')\n"
            "subprocess.run([sys.executable, '-c', send], check=True)\n"
            "m = rx.recv(10)\n"
            "print(hex(m.arbitration_id), bytes(m.data), rx.recv(0.2))\n"
            "rx.shutdown()\n")
    r = _in_namespace(namespaces.NAMESPACE_SETUP, code)
    assert r.stdout.strip() == "0x90 b'hi' None", r.stdout + r.stderr  # the filter kept 0x91 out


# ---- hygiene --------------------------------------------------------------------------------------
def test_robot_and_gateway_pick_different_cores_where_there_are_two():
    for allowed in ({0, 1}, {0, 1, 2, 3}, {2, 5, 7}):
        assert pick_cpu("robot", allowed) != pick_cpu("gateway", allowed)
        assert {pick_cpu("robot", allowed), pick_cpu("gateway", allowed)} <= allowed
    assert pick_cpu("robot", {3}) == pick_cpu("gateway", {3}) == 3
    with pytest.raises(ValueError, match="role"):
        pick_cpu("planner", {0, 1})


HYGIENE_PROBE = """
import gc, json, os, threading
from plumbing.rt_hygiene import Hygiene
h = Hygiene("gateway", fifo_priority=10)
lines = h.apply()
later = {}
def probe():
    later["policy"] = os.sched_getscheduler(0)
    later["cpus"] = sorted(os.sched_getaffinity(0))
t = threading.Thread(target=probe); t.start(); t.join()
locked = [int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmLck")]
print(json.dumps({"lines": lines, "policy": os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0),
                  "fifo": os.SCHED_FIFO, "cpus": sorted(os.sched_getaffinity(0)), "later": later,
                  "gc_enabled": gc.isenabled(), "frozen": gc.get_freeze_count(), "locked_kb": locked[0] if locked else 0}))
"""


def _probe(prefix: list[str]) -> dict:
    r = subprocess.run(prefix + [PY, "-c", HYGIENE_PROBE], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    # one line each, printed on stderr too
    assert len(out["lines"]) == 4 and all(f"gateway realtime: {ln}" in r.stderr for ln in out["lines"])
    return out


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="affinity, SCHED_FIFO and mlockall are Linux's")
def test_hygiene_applied_where_permitted_and_later_threads_stay_ordinary():
    out = _probe([])
    assert len(out["cpus"]) == 1 and out["later"]["cpus"] == out["cpus"]  # threads started later inherit the core
    assert not out["gc_enabled"] and out["frozen"] > 1000  # everything of start-up frozen, no collection in a cycle
    if out["lines"][1].startswith("SCHED_FIFO priority 10 ("):
        assert out["policy"] == out["fifo"]
        assert out["later"]["policy"] == 0  # SCHED_RESET_ON_FORK: a helper thread cannot hold the core
    else:
        assert "not applied" in out["lines"][1] and out["policy"] != out["fifo"]
    if out["lines"][2].startswith("memory locked"):
        assert out["locked_kb"] > 0
    else:
        assert "not applied" in out["lines"][2] and out["locked_kb"] == 0


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="affinity, SCHED_FIFO and mlockall are Linux's")
def test_hygiene_that_is_not_permitted_is_reported_not_applied():
    prefix: list[str] = []
    if os.geteuid() == 0:  # root: take the two capabilities away, as for an ordinary user
        if shutil.which("setpriv") is None:
            pytest.skip("root without setpriv: cannot make a process that lacks CAP_SYS_NICE")
        prefix = ["setpriv", "--bounding-set", "-sys_nice,-ipc_lock"]
    import resource
    soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
    if os.geteuid() != 0 and soft != 0:
        pytest.skip("this user may use SCHED_FIFO (rtprio limit)")
    out = _probe(prefix)
    assert "SCHED_FIFO priority 10 not applied" in out["lines"][1] and out["policy"] != out["fifo"]
    if resource.getrlimit(resource.RLIMIT_MEMLOCK)[0] < 64 << 20:  # a Python process with numpy is larger
        assert "memory lock not applied" in out["lines"][2] and out["locked_kb"] == 0
    assert "garbage collector" in out["lines"][3] and not out["gc_enabled"]  # needs no permission


# ---- run --realtime ---------------------------------------------------------------------------------
def _cycles(mcap: Path) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    with open(mcap, "rb") as f:
        for _, ch, msg in make_reader(f).iter_messages(topics=["/measurement", "/estimate", "/command", "/truth"]):
            out.setdefault(ch.topic, []).append(json.loads(msg.data)["cycle"])
    return out


def test_run_realtime_two_processes_in_their_own_namespace_record_every_cycle(tmp_path):
    _namespace_or_skip()
    seconds = 2.0
    r = subprocess.run([PY, "-m", "elastic_hil", "run", "--realtime", "--scenario", "observer_short", "--seconds",
                        str(seconds), "--out", str(tmp_path)], capture_output=True, text=True, timeout=600, cwd=ROOT)
    log = (tmp_path / "processes.log").read_text() if (tmp_path / "processes.log").exists() else ""
    assert r.returncode == 0, r.stdout + r.stderr + log
    n = int(seconds * 1000)
    cyc = _cycles(tmp_path / "run.mcap")
    # every cycle of the robot, once each, from the first one the gateway could estimate: in real time
    # the very first cycle's motor position can miss its 0.5 ms deadline on a loaded host (seen once in
    # CI), and a cycle without any position yet has nothing to estimate or record
    first = min(cyc["/measurement"])
    assert first <= 5, first
    for topic in ("/measurement", "/estimate", "/command"):
        assert sorted(cyc[topic]) == list(range(first, n)), f"{topic}: {len(cyc[topic])} records from {first}"
    assert cyc.get("/truth"), "no ground truth over Zenoh"
    # the same outputs as a lock-step run, the real-time processes' own account in the log
    result = json.loads((tmp_path / "metrics.json").read_text())
    assert result["run"]["clock"] == "realtime" and result["run"]["bus"]["interface"] == UDP_MULTICAST
    assert (tmp_path / "report.md").exists() and (tmp_path / "observer_short.png").exists()
    for role in ("robot", "gateway"):
        assert f"{role} realtime: cpu affinity" in log and f"{role} realtime: garbage collector" in log
    assert f"robot: {n} cycles" in log and f"gateway: {n} cycles" in log
    # both processes leave nothing alive at exit: the frozen collector is unfrozen after the cycles
    # (plumbing/rt_hygiene.py exit_line) and the robot's fault subscriber undeclared (it held the node)
    assert "nanobind: leaked" not in log + r.stderr, log


def test_run_realtime_says_what_to_do_where_it_cannot_make_a_namespace(tmp_path):
    if namespaces.in_private_namespace():
        pytest.skip("already in a namespace with only lo: no namespace needed")
    env = dict(os.environ, PATH=str(tmp_path))  # neither unshare nor ip
    r = subprocess.run([PY, "-m", "elastic_hil", "run", "--realtime", "--out", str(tmp_path / "out")],
                       capture_output=True, text=True, timeout=120, cwd=ROOT, env=env)
    assert r.returncode == 2
    assert "unshare and ip not found" in r.stderr and "-i socketcan -c vcan0" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out" / "run.mcap").exists()


def test_run_realtime_on_udp_multicast_named_outside_a_private_namespace_is_refused(tmp_path):
    if namespaces.in_private_namespace():
        pytest.skip("already in a namespace with only lo: nothing to refuse")
    r = subprocess.run([PY, "-m", "elastic_hil", "run", "--realtime", "-i", UDP_MULTICAST, "-c", UDP_MULTICAST_GROUP,
                        "--out", str(tmp_path)], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert r.returncode == 2
    assert "refusing python-can's udp_multicast" in r.stderr and "besides lo" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "run.mcap").exists() and not (tmp_path / "robot.yaml").exists()


# ---- where the cycle spends its time; what goes out first -----------------------------------------
def _lockstep_run(tmp_path, cycles: int, monkeypatch, stages: bool):
    from dataclasses import replace

    from elastic_hil.app import run_in_process
    from gateway.config import load_gateway_config
    from virtual_robot.config import load_robot_config

    if stages:
        monkeypatch.setenv("ELASTIC_HIL_STAGES", "1")
    else:
        monkeypatch.delenv("ELASTIC_HIL_STAGES", raising=False)
    rc = load_robot_config(ROOT / "configs" / "robot.yaml")
    rc = replace(rc, node=replace(rc.node, lockstep_timeout_s=1.0))
    gc = load_gateway_config(ROOT / "configs" / "gateway.yaml")
    path = tmp_path / "run.mcap"
    return run_in_process(rc, gc, cycles, path, channel=f"stages-{os.getpid()}-{stages}"), path


def test_stage_times_cover_every_cycle_and_add_up_to_no_more_than_the_cycle(tmp_path, monkeypatch):
    from gateway.runtime import stages as stg

    run, _ = _lockstep_run(tmp_path, 300, monkeypatch, stages=True)
    st = run.gateway.stages
    assert st is not None and st.cycles == run.gateway.stats.cycles == 300
    t = st.table()
    assert t.shape == (300, len(stg.STAGES)) and (t >= 0).all()
    if run.gateway.core.engine == "native":  # the native call is timed apart from the Python glue around it
        assert (t[1:, stg.NATIVE] > 0).all()
    assert (t[1:, stg.SEND] > 0).all() and (t[1:, stg.SINKS] > 0).all()
    # the stages of processing (from the requests to the sink hand-off) lie inside the cycle's compute time
    inside = t[:, stg.REQUESTS:stg.SINKS].sum(axis=1)
    compute = np.asarray(run.gateway.stats.compute_us)[-300:]
    assert (inside[1:] <= compute[1:] + 1.0).all()
    # the periodic heartbeat is timed in its cycles only (k % 10 == 5, no event heartbeat in them)
    periodic = np.nonzero(t[:, stg.PERIODIC_HB])[0]
    assert len(periodic) and all(k % 10 == 5 for k in periodic)
    from plumbing.stage_table import parse_summary

    figures = parse_summary(st.summary_line())
    assert set(figures) == set(stg.STAGES) | {"own work"}
    s = run.gateway.stats.summary()
    assert s["cpu_us_per_cycle"] > 0 and 0 < s["cycle_thread_cpu_us_per_cycle"] <= s["cpu_us_per_cycle"] + 1e-9


def test_stage_times_are_off_unless_asked_for(tmp_path, monkeypatch):
    run, _ = _lockstep_run(tmp_path, 20, monkeypatch, stages=False)
    assert run.gateway.stages is None and run.gateway.core.stage_times is None


def test_the_command_goes_out_before_the_periodic_heartbeat_and_after_an_event_one(tmp_path, monkeypatch):
    """Only an event heartbeat (re-arm, E-stop) must reach the robot before the cycle's command; the
    periodic one (state only) waits until the command is out."""
    from drivers.codec import FrameDatabase
    from drivers.frames import Heartbeat

    run, path = _lockstep_run(tmp_path, 60, monkeypatch, stages=False)
    db = FrameDatabase()
    hb_id = db.frame_id(Heartbeat)
    tx = []
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(topics=["/can/tx"]):
            rec = json.loads(message.data)
            frame = db.decode(rec["id"], bytes.fromhex(rec["data"]))
            tx.append((rec["id"] == hb_id, frame))
    periodic_after, event_before = 0, 0
    for i, (is_hb, frame) in enumerate(tx):
        if not is_hb or i == 0:
            continue
        before = tx[i - 1]
        if frame.rearm or frame.estop:  # the event: the command of its cycle comes right after it
            assert i + 1 < len(tx) and not tx[i + 1][0] and tx[i + 1][1].alive == frame.alive
            event_before += 1
        elif not before[0] and before[1].alive == frame.alive:  # the command of the same cycle before it
            periodic_after += 1
    assert event_before >= 1  # auto-arm re-arms the robot once
    assert periodic_after >= 4  # cycles 5, 15, ..., 55 (one may carry the event instead)


def test_own_frames_are_remembered_long_enough_to_tell_a_lagging_echo_from_a_second_master():
    """udp_multicast loops our frames back; a gateway whose receive queue lags behind a host stall
    sees its own frame again much later: remembered ~1 s (RECENT_TX_FRAMES), not 16 frames."""
    from gateway.runtime.stats import RECENT_TX_FRAMES, RecentFrames

    r = RecentFrames(RECENT_TX_FRAMES)
    r.add(0x0B0, b"first")
    for i in range(RECENT_TX_FRAMES - 1):
        r.add(0x0B0, i.to_bytes(4, "little"))
    assert r.seen(0x0B0, b"first") and (0x0B0, b"first") in r
    r.add(0x0B0, b"x")  # one more: the first one falls out
    assert not r.seen(0x0B0, b"first") and r.seen(0x0B0, b"x")
    r.add(0x0B0, b"x")  # a repeat counts twice: it stays while either copy is in the window
    assert len(r._count) == RECENT_TX_FRAMES - 1 and RECENT_TX_FRAMES >= 1000


def test_the_cycle_gate_holds_sinks_off_only_for_a_bounded_while():
    """A cycle that never closes stops no sink: the worker goes on after HOLD_OFF_MAX_S at the latest."""
    import time as _time

    from plumbing import cycle_gate as cg
    from plumbing import sink_worker as sw

    got = []
    cg.CYCLE_GATE.busy = True
    try:
        w = sw.SinkWorker(got.append, "gate-test", 1000, 0.001)
        for i in range(500):
            w.put(i)
        deadline = _time.monotonic() + 30.0  # generous: a loaded host
        while len(got) < 500 and _time.monotonic() < deadline:
            _time.sleep(0.01)
        assert got == list(range(500))  # all of them, in order, with the gate never reopened
    finally:
        cg.CYCLE_GATE.busy = False
    w.close(5.0)
