"""``elastic-hil gateway`` / ``python -m gateway``: run the gateway against a bus (virtual, vcan, real)."""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from plumbing import rt_hygiene as realtime
from plumbing.cli_args import add_bus_arguments, add_can_log_arguments, bus_overrides

if TYPE_CHECKING:
    from gateway.sinks.foxglove_bridge import FoxgloveSettings

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "gateway.yaml"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    add_bus_arguments(p)
    p.add_argument("--log", type=Path, help="record the run to this MCAP file")
    p.add_argument("--lockstep", action="store_true",
                   help="the robot runs lock-step: wait longer for a cycle's frames, answer every cycle "
                        "(zero torque, enable off, while INACTIVE)")
    p.add_argument("--cycles", type=int, help="stop after this many robot cycles")
    p.add_argument("--idle-timeout", type=float, default=None, help="stop when no frame arrives for this many seconds")
    p.add_argument("--no-zenoh", action="store_true")
    p.add_argument("--listen-only", action="store_true",
                   help="never transmit (a bus another master drives, a log played back with can.player): "
                        "estimates, logs and publishes only; arm and torque requests are refused")
    add_foxglove_arguments(p)
    add_can_log_arguments(p)
    realtime.add_arguments(p)


def add_foxglove_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--foxglove", action="store_true",
                   help="serve the live topics to Foxglove (WebSocket, ws://127.0.0.1:8765 by default)")
    p.add_argument("--foxglove-host", default="127.0.0.1", help="address to serve Foxglove on (default loopback)")
    p.add_argument("--foxglove-port", type=int, default=8765)


def foxglove_settings(args: argparse.Namespace) -> "FoxgloveSettings":
    from gateway.sinks.foxglove_bridge import FoxgloveSettings

    return FoxgloveSettings(live=bool(getattr(args, "foxglove", False)),
                            host=getattr(args, "foxglove_host", "127.0.0.1"),
                            port=getattr(args, "foxglove_port", 8765))


def run(args: argparse.Namespace) -> int:
    # imported here, not at the top: `--help` must not wait for numpy, Pinocchio and python-can
    from dataclasses import replace

    from drivers.bus import checked_bus_load, close_bus, cross_process_refusal, open_bus
    from drivers.can_log import TappedBus, open_can_log
    from drivers.errors import BusConfigError
    from drivers.codec import FrameDatabase
    from gateway.app import SinkSettings, build_gateway
    from gateway.config import load_gateway_config
    from gateway.sinks.mcap_client import check_log_path

    cfg = load_gateway_config(args.config)
    cfg = replace(cfg, bus=cfg.bus.with_overrides(**bus_overrides(args, cfg.bus.options)))
    if args.lockstep and args.listen_only:
        raise ValueError("--lockstep and --listen-only exclude each other: a lock-step robot waits for our commands")
    if args.lockstep:
        # wait for a cycle's frames like a lock-step robot waits for its command (its lockstep_timeout_s / 2)
        cfg = replace(cfg, safety=replace(cfg.safety, sample_timeout_s=max(cfg.safety.sample_timeout_s, 0.5)))
    refusal = cross_process_refusal(cfg.bus)
    if refusal:
        raise BusConfigError(refusal)
    log_path = args.log or cfg.mcap_path
    if log_path:  # a log that cannot be written is refused now, before the bus is opened
        check_log_path(log_path, "--log" if args.log else f"{args.config}: log.mcap")
    db = FrameDatabase()
    checked_bus_load(cfg.bus, db)
    can_log = open_can_log(args)

    def open_gateway_bus():  # also how a bus object that died is replaced (the gateway reopens it)
        b = open_bus(cfg.bus, db.watched_by("GATEWAY", cfg.bus.bus_layout))
        return TappedBus(b, can_log) if can_log is not None else b

    bus = open_gateway_bus()
    app = gw = hygiene = None
    stop = {"flag": False}
    signal.signal(signal.SIGINT, lambda *_: stop.__setitem__("flag", True))
    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__("flag", True))
    try:
        sinks = SinkSettings(log_path, cfg.flush_s, zenoh=not args.no_zenoh, foxglove=foxglove_settings(args))
        app = build_gateway(cfg, bus, db, sinks, lockstep=args.lockstep, listen_only=args.listen_only,
                            reopen_bus=open_gateway_bus)
        gw = app.gateway
        if app.foxglove is not None and app.foxglove.port is not None:
            print(f"gateway: Foxglove on ws://{sinks.foxglove.host}:{app.foxglove.port}", flush=True)
        print(f"gateway: {cfg.controller.kind} on {cfg.bus.interface}:{cfg.bus.channel} ({cfg.bus.layout}), "
              f"{cfg.nominal.n} joints, log {log_path or 'off'}", flush=True)
        hygiene = None if args.lockstep else realtime.from_arguments("gateway", args)
        if hygiene is not None:
            hygiene.apply()  # after start-up (imports, gain design), right before the first cycle
        gw.run(lambda: stop["flag"], args.cycles, args.idle_timeout)
        if hygiene is not None:
            hygiene.exit_line()
        s = gw.stats.summary()
        kinds = gw.assembler.errors.breakdown()
        kinds = f" ({kinds})" if kinds else ""
        print(f"gateway: {s['cycles']} cycles, state {gw.state.value} {gw.fault_reason}; latency p50 "
              f"{s['latency_us_p50']:.0f} us p99 {s['latency_us_p99']:.0f} us; overruns {s['overruns']}; "
              f"frame errors {gw.assembler.errors.total()}{kinds}; bus errors {s['bus_errors']}; CPU per cycle "
              f"{s['cpu_us_per_cycle']:.0f} us (cycle thread {s['cycle_thread_cpu_us_per_cycle']:.0f} us)", flush=True)
        if gw.stages is not None:
            print(gw.stages.summary_line(), flush=True)
    finally:
        if hygiene is not None:  # a failed run's way out too (exit_line did it on the good one)
            hygiene.restore_gc()
        if app is not None:
            app.close()
        error = close_bus(gw.bus if gw is not None else bus)  # the gateway may have reopened it
        if error:
            print(f"gateway: closing the bus on {cfg.bus.interface}:{cfg.bus.channel}: {error}", file=sys.stderr)
        if can_log is not None:
            can_log.close()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="elastic-hil gateway", description=__doc__)
    add_arguments(p)
    args = p.parse_args(argv)
    from plumbing.validation import ConfigError
    from drivers.errors import BusConfigError
    from gateway.control.controllers import UnsafeGainError

    try:
        return run(args)
    except (ConfigError, BusConfigError, UnsafeGainError, ValueError, OSError) as exc:
        print(f"elastic-hil gateway: error: {exc}", file=sys.stderr)
        return 2
