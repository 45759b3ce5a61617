"""The fault matrix: each injected fault or probe -> the gateway's state, the cycles from
the injection to the first safe command (zero torque, enable off) and what was logged.

    .venv/bin/python tests/benchmarks/bench_faults.py
"""

from __future__ import annotations

import itertools
import json
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import can
import numpy as np
from mcap.reader import make_reader

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from drivers.bus import open_bus  # noqa: E402
from drivers.codec import FrameDatabase
from drivers.frames import Sync, TorqueCommand  # noqa: E402
from elastic_hil.app import run_in_process  # noqa: E402
from gateway.config import load_gateway_config  # noqa: E402
from virtual_robot.config import load_robot_config  # noqa: E402
from virtual_robot.faults import Fault  # noqa: E402

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
AT = 200  # the cycle of the injection
DB = FrameDatabase()
_ch = itertools.count()


def _send(ch: str, frame, **flags) -> None:
    cid, data = DB.encode(frame)
    with open_bus(replace(load_gateway_config(CONFIGS / "gateway.yaml").bus, channel=ch)) as b:
        b.send(can.Message(arbitration_id=cid, data=data, is_extended_id=flags.pop("ext", False), **flags))


def probes():
    def req(*reqs):
        def hook(k, robot, gw, stop, ch):
            if k == AT:
                for r in reqs:
                    gw.request(*r)
        return hook

    def flood(k, robot, gw, stop, ch):
        if k == AT:
            for _ in range(5000):
                gw.request("arm")
            gw.request("estop")

    def sync_forged(k, robot, gw, stop, ch):
        if k == AT:
            _send(ch, Sync(AT % 16, (AT + 32768) % 65536))

    def sync_leap(k, robot, gw, stop, ch):
        if k == AT:
            robot.cycle += 1000

    def sync_ext(k, robot, gw, stop, ch):
        if k == AT:
            _send(ch, Sync(AT % 16, AT % 65536), ext=True)

    def rogue(k, robot, gw, stop, ch):
        if AT <= k < AT + 100:
            _send(ch, TorqueCommand(k % 16, (1400.0,) * 3, True))

    def arm_stale(k, robot, gw, stop, ch):
        if k in (AT + 8, AT + 20):
            gw.request("arm")

    gains = lambda k, robot, gw, stop, ch: gw.request("gains", {"k_rows": (gw.core.controller.k_rows * 1000).tolist()}) \
        if k == AT else None
    stale = (Fault("drop_frame", AT, AT + 40, {"frame": "ROBOT_MOTOR_POS"}),)
    return [
        ("E-stop request", req(("estop",)), (), {}),
        ("5000 arms, then E-stop", flood, (), {}),
        ("arm while E-stop latched", req(("estop",), ("arm",)), (), {}),
        ("torque {tau_m: [NaN, 0, 0]} (external)", req(("torque", {"tau_m": [float("nan"), 0.0, 0.0]})), (), {"controller_kind": "external"}),
        ('setpoint {"joint": "1"}', req(("setpoint", {"joint": "1", "amplitude_deg": 5.0})), (), {}),
        ("gains x1000 (full state)", gains, (), {}),
        ("SYNC(k+32768) forged, once", sync_forged, (), {}),
        ("SYNC counter leaps +1000 (persists)", sync_leap, (), {}),
        ("SYNC with an extended ID", sync_ext, (), {}),
        ("second master: 100 x 1400 N m", rogue, (), {}),
        ("motor positions lost 40 cycles", None, stale, {}),
        ("arm while sensors stale", arm_stale, stale, {}),
    ]


def run_one(name, hook, faults, gw_over) -> tuple[str, str, str, str]:
    rc = load_robot_config(CONFIGS / "robot.yaml")
    rc = replace(rc, faults=tuple(faults))
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    if gw_over:  # the controller's kind, or any other field of the gateway config
        kind = gw_over.get("controller_kind")
        gc = replace(gc, **{k: v for k, v in gw_over.items() if k != "controller_kind"})
        if kind is not None:
            gc = replace(gc, controller=replace(gc.controller, kind=kind))
    ch = f"faults-{next(_ch)}"
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "f.mcap"
        run = run_in_process(rc, gc, AT + 120, path, channel=ch,
                             robot_hook=(lambda k, r, g, s: hook(k, r, g, s, ch)) if hook else None)
        cmds, events = {}, []
        with open(path, "rb") as f:
            for _, c, m in make_reader(f).iter_messages():
                if c.topic == "/command":
                    rec = json.loads(m.data)
                    cmds[rec["cycle"]] = rec
                elif c.topic == "/events":
                    events.append(json.loads(m.data))
    safe = [k for k in sorted(cmds) if k >= AT and cmds[k]["mode"] != "ACTIVE"]
    to_safe = f"{safe[0] - AT}" if safe else "- (stays ACTIVE)"
    logged = sorted({e["kind"] for e in events if e["cycle"] >= AT - 1 or e["cycle"] == -1} - {"activated"})
    state = run.gateway.state.value
    reason = run.gateway.fault_reason
    return name, state + (f" ({reason[:60]})" if reason else ""), to_safe, ", ".join(logged) or "-"


def main() -> None:
    print("| injected fault / probe | state at the end | cycles to a safe command | logged (events) |")
    print("|---|---|---|---|")
    for p in probes():
        print("| " + " | ".join(run_one(*p)) + " |", flush=True)


if __name__ == "__main__":
    main()
