"""``elastic-hil gateway`` / ``python -m gateway``: run the gateway against a bus (virtual, vcan, real)."""

from __future__ import annotations

import argparse
import signal
import sys
from dataclasses import replace
from pathlib import Path
from typing import Sequence

from drivers.bus import checked_bus_load, open_bus
from drivers.config import ConfigError
from drivers.errors import BusConfigError
from drivers.frames import FrameDatabase
from gateway.config import load_gateway_config
from gateway.control import UnsafeGainError
from gateway.mcap_log import McapLog
from gateway.runtime import Gateway, gateway_metadata

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "gateway.yaml"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    p.add_argument("-i", "--interface", help="python-can interface (overrides the config)")
    p.add_argument("-c", "--channel", help="python-can channel (overrides the config)")
    p.add_argument("--log", type=Path, help="record the run to this MCAP file")
    p.add_argument("--lockstep", action="store_true",
                   help="the robot runs lock-step: wait longer for a cycle's frames, answer every cycle "
                        "(zero torque, enable off, while INACTIVE)")
    p.add_argument("--cycles", type=int, help="stop after this many robot cycles")
    p.add_argument("--idle-timeout", type=float, default=None, help="stop when no frame arrives for this many seconds")
    p.add_argument("--no-zenoh", action="store_true")


def run(args: argparse.Namespace) -> int:
    cfg = load_gateway_config(args.config)
    cfg = replace(cfg, bus=cfg.bus.with_overrides(interface=args.interface, channel=args.channel))
    if args.lockstep:
        # wait for a cycle's frames like a lock-step robot waits for its command (its lockstep_timeout_s / 2)
        cfg = replace(cfg, safety=replace(cfg.safety, sample_timeout_s=max(cfg.safety.sample_timeout_s, 0.5)))
    db = FrameDatabase()
    checked_bus_load(cfg.bus, db)
    bus = open_bus(cfg.bus, db.watched_by("GATEWAY", cfg.bus.bus_layout))
    log_path = args.log or cfg.mcap_path
    mcap = McapLog(log_path, cfg.flush_s, metadata=gateway_metadata(cfg)) if log_path else None
    zen = None
    stop = {"flag": False}
    signal.signal(signal.SIGINT, lambda *_: stop.__setitem__("flag", True))
    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__("flag", True))
    try:
        if cfg.zenoh.enabled and not args.no_zenoh:
            from gateway.zenoh_io import GatewayZenoh
            zen = GatewayZenoh(cfg.zenoh, cfg.nominal.name, cfg.nominal.n)
        gw = Gateway(cfg, bus, db, mcap, zen.publish if zen else None, lockstep=args.lockstep)
        if zen:
            zen.attach(gw, mcap)
        print(f"gateway: {cfg.controller} on {cfg.bus.interface}:{cfg.bus.channel} ({cfg.bus.layout}), "
              f"{cfg.nominal.n} joints, log {log_path or 'off'}", flush=True)
        gw.run(lambda: stop["flag"], args.cycles, args.idle_timeout)
        s = gw.stats.summary()
        print(f"gateway: {s['cycles']} cycles, state {gw.state.value} {gw.fault_reason}; latency p50 "
              f"{s['latency_us_p50']:.0f} us p99 {s['latency_us_p99']:.0f} us; overruns {s['overruns']}; "
              f"frame errors {gw.assembler.errors.total()}; bus errors {s['bus_errors']}", flush=True)
    finally:
        if zen is not None:
            zen.close()
        if mcap is not None:
            mcap.close()
        bus.shutdown()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="elastic-hil gateway", description=__doc__)
    add_arguments(p)
    args = p.parse_args(argv)
    try:
        return run(args)
    except (ConfigError, BusConfigError, UnsafeGainError, ValueError) as exc:
        print(f"elastic-hil gateway: error: {exc}", file=sys.stderr)
        return 2
