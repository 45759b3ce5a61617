"""Wiring: the virtual robot and the gateway in one process on python-can's virtual bus (lock-step
or real time), the way ``elastic-hil run`` and the tests use them. The bus is the only link."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path

from drivers.bus import open_bus
from drivers.can_log import CanLogSink, TappedBus
from drivers.codec import FrameDatabase
from gateway.app import SinkSettings, build_gateway
from gateway.config import GatewayConfig
from gateway.runtime.gateway import Gateway
from gateway.sinks.foxglove_bridge import FoxgloveSettings
from gateway.sinks.mcap_client import McapLog
from virtual_robot.config import RobotConfig
from virtual_robot.faults import FaultInjector
from virtual_robot.node import RobotNode
from virtual_robot.plant import resolve_engine as robot_engine


@dataclass
class InProcessRun:
    robot: RobotNode
    gateway: Gateway
    mcap: McapLog | None


def run_in_process(robot_cfg: RobotConfig, gw_cfg: GatewayConfig, cycles: int, mcap_path: Path | None = None, *,
                   lockstep: bool = True, channel: str | None = None, truth_to_mcap: bool = True,
                   progress=None, zenoh: bool = False, should_stop=None, robot_hook=None,
                   foxglove: FoxgloveSettings | None = None, can_log: Path | None = None) -> InProcessRun:
    """Run ``cycles`` robot cycles; returns both nodes (their stats) after closing the log.
    With an MCAP the Foxglove topics are recorded too; ``foxglove.live`` also serves them.
    ``can_log``: every frame on the bus (as the gateway sees it) to a candump/ASC/BLF file too."""
    db = FrameDatabase()
    bus_r = robot_cfg.bus if channel is None else replace(robot_cfg.bus, channel=channel)
    bus_g = gw_cfg.bus if channel is None else replace(gw_cfg.bus, channel=channel)
    rb = open_bus(bus_r, db.received_by("ROBOT", bus_r.bus_layout))
    gb = open_bus(bus_g, db.watched_by("GATEWAY", bus_g.bus_layout))
    can_sink = CanLogSink(can_log) if can_log is not None else None
    if can_sink is not None:
        gb = TappedBus(gb, can_sink)
    node_cfg = replace(robot_cfg.node, lockstep=lockstep)
    if lockstep:  # the robot waits for each command: the gateway may wait as long for a cycle's frames
        gw_cfg = replace(gw_cfg, safety=replace(gw_cfg.safety, sample_timeout_s=node_cfg.lockstep_timeout_s / 2))
    # the in-process run records the robot's side too (its /truth is in this file): which plant engine
    # produced that truth, and how it integrates
    robot_meta = {"robot": {"description": robot_cfg.description.name, "engine": robot_engine(node_cfg.engine),
                            "substeps": str(node_cfg.substeps), "seed": str(node_cfg.seed),
                            "noise": str(node_cfg.noise), "friction": str(node_cfg.friction)}}
    sinks = SinkSettings(mcap_path, extra_metadata=robot_meta, zenoh=zenoh, foxglove=foxglove)
    app = build_gateway(gw_cfg, gb, db, sinks, lockstep=lockstep)
    gateway, mcap = app.gateway, app.mcap
    truth_sink = None
    if (mcap is not None or app.foxglove is not None) and truth_to_mcap:
        n = gw_cfg.nominal.n

        def truth_sink(t) -> None:  # the in-process stand-in for the robot's Zenoh truth stream
            rec = {"cycle": t.cycle, "theta": t.theta[:n], "q": t.q[:n], "dtheta": t.dtheta[:n], "dq": t.dq[:n],
                   "ddq": t.ddq[:n], "tau_j": t.tau_j[:n]}
            app.truth(rec, time.time_ns())
    try:
        robot = RobotNode(robot_cfg.description, rb, db, bus_r.bus_layout, node_cfg,
                          FaultInjector(list(robot_cfg.faults)), truth_sink)
    except BaseException:
        app.close()
        raise
    stop = threading.Event()
    t = threading.Thread(target=gateway.run, args=(stop.is_set,), name="gateway", daemon=True)
    t.start()
    try:
        for k in range(cycles):
            if should_stop is not None and should_stop():
                break
            if robot_hook is not None:
                robot_hook(k, robot, gateway, stop)
            robot.step()
            if progress is not None:
                progress(k + 1, cycles)
    finally:
        stop.set()
        t.join(5)
        app.close()
        rb.shutdown()
        gb.shutdown()
        if can_sink is not None:
            can_sink.close()
    return InProcessRun(robot, gateway, mcap)
