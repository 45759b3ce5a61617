"""``elastic-hil robot`` / ``python -m virtual_robot``: run the virtual robot's bus node."""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path
from typing import Any, Sequence

from plumbing import rt_hygiene as realtime
from plumbing.cli_args import add_bus_arguments, add_can_log_arguments, bus_overrides

DEFAULT_CONFIG = Path(__file__).resolve().parents[1] / "configs" / "robot.yaml"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    add_bus_arguments(p)
    p.add_argument("--lockstep", action="store_true", help="advance a cycle when its command arrives")
    p.add_argument("--cycles", type=int, default=None, help="stop after this many cycles (default: until SIGINT)")
    p.add_argument("--no-zenoh", action="store_true", help="do not publish ground truth")
    add_can_log_arguments(p)
    p.add_argument("--wait-for-gateway", type=float, default=None, metavar="S",
                   help="real time: start cycle 0 only on the gateway's first heartbeat (wait up to S seconds)")
    realtime.add_arguments(p)


def faults_key(prefix: str, robot: str) -> str:
    """Run-time fault injection: JSON like the config's faults, with start/end relative to now;
    ``{"kind": "clear"}`` removes all faults."""
    return f"{prefix}/{robot}/faults"


def _inject_into(sample, targets: dict[str, Any]) -> None:
    """The fault subscriber's callback: ``_inject`` into the node of ``targets``, or nothing once it is emptied
    (the run is over)."""
    node, injector = targets.get("node"), targets.get("injector")
    if node is not None and injector is not None:
        _inject(sample, injector, node)


def _inject(sample, injector, node) -> None:
    import json

    from virtual_robot.faults import fault_from_mapping

    try:
        m = json.loads(sample.payload.to_bytes())
        if not isinstance(m, dict):
            raise ValueError(f"expected a JSON object, got {type(m).__name__}")
        if m.get("kind") == "clear":
            injector.clear()
            return
        start = node.cycle + int(m.get("start", 0))
        end = None if m.get("end") is None else node.cycle + int(m["end"])
        injector.inject(fault_from_mapping({**m, "start": start, "end": end}, "zenoh fault", node.desc.n))
    except (ValueError, KeyError) as exc:
        print(f"robot: ignored fault request: {exc}", file=sys.stderr, flush=True)


def _say_summary(node: Any, seconds: float) -> None:
    """The run's closing lines: the robot's counters, and its stage table where timed."""
    st = node.stats
    print(f"robot: {st.cycles} cycles in {seconds:.1f} s; commands fresh {st.commands_fresh}, "
          f"missed {st.commands_missed} ({st.commands_missed_before_first} before the first), "
          f"bad CRC {st.commands_bad_crc}, stale {st.commands_stale}; watchdog trips {st.watchdog_trips}; "
          f"overruns {st.overruns} ({st.overruns_before_first_command} before the first command); "
          f"bus errors rx {st.rx_errors} tx {st.tx_errors}", flush=True)
    if node.stage_times is not None:
        for line in node.stage_summary():
            print(line, flush=True)


def _close_zenoh(publisher: Any, faults_sub: Any, session: Any, targets: dict[str, Any]) -> None:
    """The truth publisher, the fault subscriber and the session, in that order; a fault request from
    then on finds no node (``targets`` emptied: _inject_into)."""
    if publisher is not None:
        publisher.close()
    targets.clear()
    if faults_sub is not None:
        try:
            faults_sub.undeclare()
        except Exception:  # a session already closed underneath: nothing left to undeclare
            pass
    if session is not None:
        session.close()


def run(args: argparse.Namespace) -> int:
    # imported here, not at the top: `--help` must not wait for numpy, Pinocchio and python-can
    from drivers.bus import checked_bus_load, close_bus, cross_process_refusal, open_bus
    from drivers.can_log import TappedBus, open_can_log
    from drivers.errors import BusConfigError
    from drivers.codec import FrameDatabase
    from plumbing.zenoh_session import NonBlockingPublisher, open_session
    from virtual_robot.config import load_robot_config
    from virtual_robot.faults import FaultInjector
    from virtual_robot.node import RobotNode, stages_from_environment
    from virtual_robot.truth import TruthPublisher

    cfg = load_robot_config(args.config)
    bus_settings = cfg.bus.with_overrides(**bus_overrides(args, cfg.bus.options))
    node_cfg = cfg.node
    if args.lockstep:
        from dataclasses import replace
        node_cfg = replace(node_cfg, lockstep=True)
    refusal = cross_process_refusal(bus_settings)
    if refusal:
        raise BusConfigError(refusal)
    db = FrameDatabase()
    checked_bus_load(bus_settings, db)
    can_log = open_can_log(args)
    bus = open_bus(bus_settings, db.received_by("ROBOT", bus_settings.bus_layout))
    if can_log is not None:
        bus = TappedBus(bus, can_log)
    session = publisher = faults_sub = hygiene = None
    targets: dict[str, Any] = {}  # what the Zenoh fault callback reaches: the node and its injector, while it runs
    stop = {"flag": False}
    signal.signal(signal.SIGINT, lambda *_: stop.__setitem__("flag", True))
    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__("flag", True))
    try:
        sink = None
        if cfg.zenoh.enabled and not args.no_zenoh:
            session = open_session(cfg.zenoh)
            publisher = NonBlockingPublisher(session, cfg.zenoh.queue_size)
            sink = TruthPublisher(publisher, cfg.zenoh.prefix, cfg.description.name)
        injector = FaultInjector(list(cfg.faults))
        node = RobotNode(cfg.description, bus, db, bus_settings.bus_layout, node_cfg, injector, sink,
                         stage_times=None if node_cfg.lockstep else stages_from_environment())
        if session is not None:  # kept, and undeclared at the end
            # the callback reaches the node through ``targets``, emptied at the end: Zenoh may drop its last
            # reference to the callback late, from its own thread, and a callback holding the node then kept
            # the node's native objects alive past the interpreter's end ("nanobind: leaked", seen once in CI;
            # the gateway's Zenoh callbacks were mended the same way, GatewayZenoh.close)
            targets["node"], targets["injector"] = node, injector
            faults_sub = session.declare_subscriber(faults_key(cfg.zenoh.prefix, cfg.description.name),
                                                    lambda sample: _inject_into(sample, targets))
        print(f"robot {cfg.description.name}: {cfg.description.n} elastic joints on {bus_settings.interface}:"
              f"{bus_settings.channel} ({bus_settings.layout}), {'lock-step' if node_cfg.lockstep else 'real time'} "
              f"at {node_cfg.cycle_hz:g} Hz", flush=True)
        hygiene = None if node_cfg.lockstep else realtime.from_arguments("robot", args)
        if hygiene is not None:
            hygiene.apply()
        if args.wait_for_gateway is not None and not node_cfg.lockstep and not node.wait_for_gateway(args.wait_for_gateway):
            raise BusConfigError(f"no gateway heartbeat on {bus_settings.interface}:{bus_settings.channel} "
                                 f"within {args.wait_for_gateway:g} s")
        t0 = time.monotonic()
        limit = args.cycles if args.cycles is not None else 1 << 62
        node.run(limit, lambda: stop["flag"])
        if hygiene is not None:
            hygiene.exit_line()
        _say_summary(node, time.monotonic() - t0)
    finally:
        if hygiene is not None:  # a failed run's way out too (exit_line did it on the good one)
            hygiene.restore_gc()
        _close_zenoh(publisher, faults_sub, session, targets)
        error = close_bus(bus)
        if error:
            print(f"robot: closing the bus on {bus_settings.interface}:{bus_settings.channel}: {error}", file=sys.stderr)
        if can_log is not None:
            can_log.close()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="elastic-hil robot", description=__doc__)
    add_arguments(p)
    args = p.parse_args(argv)
    from plumbing.validation import ConfigError
    from drivers.errors import BusConfigError

    try:
        return run(args)
    except (ConfigError, BusConfigError, ValueError, OSError) as exc:
        print(f"elastic-hil robot: error: {exc}", file=sys.stderr)
        return 2
