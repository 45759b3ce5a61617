"""``elastic-hil``: one console script, one subcommand per job."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Sequence

from plumbing.cli_args import add_can_log_arguments, add_json_argument

# Every heavy import (numpy, Pinocchio, python-can, zenoh) happens inside the command that needs it:
# `elastic-hil --help` and `--version` answer without them.

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
DEFAULT_CONFIG = CONFIGS / "default.yaml"


def _bus_block(config: Path) -> dict:
    from plumbing.validation import load_yaml

    data = load_yaml(config)
    return data.get("bus", {})


def _say(args: argparse.Namespace, text: str) -> None:
    """Prose: stdout normally, stderr under --json (stdout then carries JSON only)."""
    print(text, file=sys.stderr if getattr(args, "json", False) else sys.stdout, flush=True)


def _emit_json(obj: Any) -> None:
    print(json.dumps(obj, indent=2, default=str), flush=True)


def cmd_bus_load(args: argparse.Namespace) -> int:
    from dataclasses import asdict

    from drivers.bus import bus_settings_from_mapping, checked_bus_load
    from drivers.busload import bus_load, format_report
    from drivers.schedule import CLASSICAL, FD
    from drivers.codec import FrameDatabase

    db = FrameDatabase()
    settings = bus_settings_from_mapping(_bus_block(args.config), f"{args.config}: bus")
    settings = settings.with_overrides(cycle_hz=args.rate, bitrate=args.bitrate, data_bitrate=args.data_bitrate)
    # The configured layout is checked against its budget (refused when over); both are printed.
    checked_bus_load(settings, db)
    reports = []
    for layout in (CLASSICAL, FD):
        rep = bus_load(db, layout, settings.cycle_hz, settings.bitrate, settings.data_bitrate if layout.fd else None)
        active = " (configured)" if layout.name == settings.layout else ""
        reports.append(dict(asdict(rep), configured=bool(active)))
        if not args.json:
            print(format_report(rep).replace(f"layout {layout.name}:", f"layout {layout.name}{active}:", 1))
            print()
    if args.json:
        _emit_json(reports)
    return 0


def cmd_bus_check(args: argparse.Namespace) -> int:
    """Open the configured bus, listen (never transmit) and say what works: python-can's interfaces
    and whether their drivers import, the bus itself, and which of the contract's frames arrive."""
    import importlib
    import io
    import contextlib
    import time

    import can
    import can.interfaces

    from drivers.bus import bus_settings_from_mapping, close_bus, open_bus
    from plumbing.cli_args import bus_overrides
    from drivers.codec import FrameDatabase

    settings = bus_settings_from_mapping(_bus_block(args.config), f"{args.config}: bus")
    settings = settings.with_overrides(**bus_overrides(args, settings.options))
    modules = {}
    for name, (module, _cls) in sorted(can.interfaces.BACKENDS.items()):
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            try:  # a driver library that is missing shows here, not as a traceback later
                importlib.import_module(module)
                modules[name] = "ok"
            except Exception as exc:
                modules[name] = f"{type(exc).__name__}: {exc}"
    report = {"python_can": can.__version__, "interface": settings.interface, "channel": settings.channel,
              "bitrate": settings.bitrate, "fd": settings.fd, "interfaces": modules}
    db = FrameDatabase()
    try:
        bus = open_bus(settings, None)
    except Exception as exc:
        report.update(opened=False, error=str(exc))
        _finish_bus_check(args, report)
        return 2
    names = {c.frame_id: c.name for c in db.codecs_by_id.values()}
    seen: dict[str, int] = {}
    errors = 0
    t_end = time.monotonic() + args.seconds
    try:
        while time.monotonic() < t_end:
            m = bus.recv(min(0.1, max(t_end - time.monotonic(), 0.0)))
            if m is None:
                continue
            if m.is_error_frame:
                errors += 1
                continue
            key = names.get(m.arbitration_id, f"0x{m.arbitration_id:X} (not in the contract)")
            seen[key] = seen.get(key, 0) + 1
    finally:
        closing = close_bus(bus)
    report.update(opened=True, listened_s=args.seconds, frames=seen, error_frames=errors,
                  close_error=closing or None)
    _finish_bus_check(args, report)
    return 0


def _finish_bus_check(args: argparse.Namespace, report: dict) -> None:
    if args.json:
        _emit_json(report)
        return
    print(f"python-can {report['python_can']}; interface modules that load here (a vendor library can still be "
          "missing: opening the bus tells): "
          + ", ".join(n for n, v in report["interfaces"].items() if v == "ok"))
    bus = f"{report['interface']}:{report['channel']} at {report['bitrate']} bit/s{' FD' if report['fd'] else ''}"
    if not report["opened"]:
        print(f"bus {bus}: cannot open: {report['error']}")
        return
    print(f"bus {bus}: opened; listened {report['listened_s']:g} s (nothing sent)")
    for name, count in sorted(report["frames"].items()):
        print(f"  {name}: {count} frames")
    if not report["frames"]:
        print("  no frames: is the other side running, the bitrate right, the bus terminated?")
    if report["error_frames"]:
        print(f"  {report['error_frames']} error frames from the controller")


def cmd_frames(args: argparse.Namespace) -> int:
    from drivers.codec import FrameDatabase

    db = FrameDatabase()
    if args.json:
        _emit_json([{"id": c.frame_id, "name": c.name, "fd": c.is_fd, "length": c.length,
                     "cycle_time_ms": c.cycle_time_ms, "senders": sorted(c.senders),
                     "signals": [{"name": s.name, "start_bit": s.start_bit, "length_bits": s.length_bits,
                                  "signed": s.signed, "scale": s.scale, "minimum": s.minimum, "maximum": s.maximum,
                                  "unit": db.db.get_message_by_name(c.name).get_signal_by_name(s.name).unit or ""}
                                 for s in c.signals]}
                    for c in sorted(db.codecs_by_id.values(), key=lambda c: c.frame_id)])
        return 0
    print(f"CAN database {db.dbc_path}")
    print("byte 0 of every frame: CRC-8 SAE J1850 over ID + data[1:]; bits 8-11: alive counter = cycle mod 16")
    for codec in sorted(db.codecs_by_id.values(), key=lambda c: c.frame_id):
        period = f"{codec.cycle_time_ms} ms" if codec.cycle_time_ms else "event"
        kind = "FD" if codec.is_fd else "classical"
        print(f"\n0x{codec.frame_id:03X} {codec.name}  {kind}, {codec.length} bytes, every {period}")
        print(f"  {'signal':<14} {'bits':>7} {'type':>4} {'resolution':>12} {'range':>28} unit")
        for s in codec.signals:
            typ = f"{'s' if s.signed else 'u'}{s.length_bits}"
            bits = f"{s.start_bit}..{s.start_bit + s.length_bits - 1}"
            rng = f"[{s.minimum:g}, {s.maximum:g}]"
            unit = db.db.get_message_by_name(codec.name).get_signal_by_name(s.name).unit or ""
            print(f"  {s.name:<14} {bits:>7} {typ:>4} {s.scale:>12g} {rng:>28} {unit}")
    return 0


def cmd_robot(args: argparse.Namespace) -> int:
    from virtual_robot.cli import run

    return run(args)


def cmd_robot_modes(args: argparse.Namespace) -> int:
    from robot_model.description import load_robot_description
    from virtual_robot.modes import elastic_frequencies, workspace_mode_range

    desc = load_robot_description(args.robot, args.joints)
    at_home = elastic_frequencies(desc, desc.q_initial_rad)
    lo, hi, pose = workspace_mode_range(desc, samples=args.samples)
    if args.json:
        _emit_json({"robot": desc.name, "joints": desc.n, "initial_q_rad": desc.q_initial_rad.tolist(),
                    "modes_at_initial_rad_s": [float(w) for w in at_home], "samples": args.samples,
                    "lowest_mode_min_rad_s": float(lo), "lowest_mode_max_rad_s": float(hi),
                    "q_at_minimum_rad": pose.tolist()})
        return 0
    print(f"robot {desc.name}, {desc.n} elastic joints (linearized De Luca (2), gravity stiffness included)")
    print(f"  elastic modes at the initial pose {desc.q_initial_rad.round(3).tolist()}: "
          + ", ".join(f"{w:.1f}" for w in at_home) + " rad/s")
    print(f"  lowest elastic mode over {args.samples} workspace poses: {lo:.1f} .. {hi:.1f} rad/s "
          f"({lo / (2 * 3.141592653589793):.2f} .. {hi / (2 * 3.141592653589793):.2f} Hz); minimum at q = "
          f"{pose.round(3).tolist()}")
    return 0


def cmd_gateway(args: argparse.Namespace) -> int:
    from gateway.cli import run

    return run(args)


def cmd_run(args: argparse.Namespace) -> int:
    """One scenario: in-process on python-can's virtual bus, or two processes on -i/-c (lock-step), or
    two real-time processes (--realtime: on -i/-c, else udp_multicast in a private network namespace)."""
    import signal
    import subprocess

    from elastic_hil.runs import run_scenario
    from elastic_hil.scenario import load_scenario

    stop = {"flag": False}
    signal.signal(signal.SIGINT, lambda *_: stop.__setitem__("flag", True))
    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__("flag", True))
    if args.realtime and args.interface is None:  # udp_multicast: only inside a private network namespace
        from plumbing.validation import ConfigError
        from elastic_hil import realtime_run as realtime
        if not realtime.in_private_namespace():
            problem = realtime.namespace_problem()
            if problem:
                raise ConfigError(realtime.refusal_without_namespace(problem))
            argv = ["run", "--realtime", "--scenario", str(args.scenario), "--out", str(args.out)]
            argv += ["--seconds", repr(args.seconds)] if args.seconds is not None else []
            argv += ["--can-log", str(args.can_log)] if args.can_log is not None else []
            argv += (["--foxglove", "--foxglove-host", args.foxglove_host, "--foxglove-port", str(args.foxglove_port)]
                     if args.foxglove else [])
            argv += ["--json"] if args.json else []
            return subprocess.run(realtime.namespace_command([sys.executable, "-m", "elastic_hil", *argv])).returncode
    sc = load_scenario(args.scenario)
    if args.seconds is not None:
        from dataclasses import replace
        sc = replace(sc, run_s=args.seconds)
    from drivers.can_log import check_can_log_path
    from gateway.cli import foxglove_settings
    if args.can_log is not None and check_can_log_path(args.can_log):
        raise ValueError(check_can_log_path(args.can_log))
    result = run_scenario(sc, args.out, args.interface, args.channel, stop=lambda: stop["flag"],
                          foxglove=foxglove_settings(args), can_log=args.can_log, realtime=args.realtime)
    if args.json:
        _emit_json(result["metrics"])
    else:
        for key, value in result["metrics"].items():
            print(f"  {key}: {value}")
    _say(args, f"wrote {args.out / 'run.mcap'}, {args.out / 'report.md'}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from elastic_hil.runs import run_demo

    run_demo(args.out)
    print(f"wrote {args.out / 'report.md'}")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    """Replay an MCAP or CAN log; exit 0 when every recorded estimate and command is reproduced (bit
    for bit, or within --tolerance), 1 when not."""
    from gateway.replay import replay

    config = None
    if args.scenario is not None:
        from elastic_hil.scenario import load_scenario
        config = load_scenario(args.scenario).gateway_config()
    elif args.config is not None:
        from gateway.config import load_gateway_config
        config = load_gateway_config(args.config)
    res = replay(args.log, config, args.sample_timeout, args.out, engine=args.engine)
    diff = res.largest_difference()
    ok = (not res.recorded) or res.within(args.tolerance)
    report = {"log": str(args.log), "configuration": res.config_source, "engine": res.engine,
              "sample_timeout_s": res.sample_timeout_s,
              "cycles_replayed": len(res.replayed), "estimates_recorded": len(res.recorded),
              "identical_bit_for_bit": res.identical(), "largest_difference": diff, "tolerance": args.tolerance,
              "reproduced": ok, "out": str(args.out) if args.out else None}
    if args.json:
        _emit_json(report)
    else:
        diffs = ", ".join(f"{t} {'-' if d is None else f'{d:.3g}'}" for t, d in diff.items())
        print(f"replay {args.log} ({res.config_source}, engine {res.engine}, sample timeout {res.sample_timeout_s:g} s): "
              f"{len(res.replayed)} cycles replayed, {len(res.recorded)} estimates recorded, {res.identical()} "
              f"identical bit for bit; largest difference per topic: {diffs}"
              + ("" if not res.recorded else ("; reproduced" if ok else "; NOT reproduced")
                 + (f" within {args.tolerance:g}" if args.tolerance else " bit for bit")))
    return 0 if ok else 1


def cmd_campaign(args: argparse.Namespace) -> int:
    from elastic_hil.campaign import load_campaign, run_campaign

    res = run_campaign(load_campaign(args.file), args.out, args.scheduler, args.workers, not args.no_progress,
                       args.retry_failed)
    bad = sum(r["status"] != "ok" for r in res.rows)
    print(f"{len(res.rows)} runs ({res.ran} run now, {res.skipped} already done), {bad} not ok; wrote {res.table}, "
          f"{res.report}")
    return 0


def cmd_tune(args: argparse.Namespace) -> int:
    from elastic_hil.tune import load_tuning, tune

    res = tune(load_tuning(args.file), args.out, args.scheduler, args.workers, not args.no_progress)
    print(f"best cost {res.best_cost:.6g} in trial {res.best_trial} of {res.trials} ({res.pruned} pruned before any "
          f"run); wrote {res.gains_file} and {res.gateway_file}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="elastic-hil", description=__doc__)
    p.add_argument("--version", action=_VersionAction, nargs=0, help="print the version and exit")
    sub = p.add_subparsers(dest="command", required=True)
    bl = sub.add_parser("bus-load", help="worst-case bus load of the classical and FD layouts")
    bl.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    bl.add_argument("--rate", type=float, help="cycle rate in Hz (default: the config's cycle_hz)")
    bl.add_argument("--bitrate", type=int, help="nominal bitrate in bit/s")
    bl.add_argument("--data-bitrate", type=int, help="CAN FD data-phase bitrate in bit/s")
    add_json_argument(bl)
    bl.set_defaults(func=cmd_bus_load)
    bc = sub.add_parser("bus-check", help="open the configured bus, listen (never transmit), say what works")
    bc.add_argument("--config", type=Path, default=CONFIGS / "gateway.yaml")
    from plumbing.cli_args import add_bus_arguments
    add_bus_arguments(bc)
    bc.add_argument("--seconds", type=float, default=1.0, help="how long to listen")
    add_json_argument(bc)
    bc.set_defaults(func=cmd_bus_check)
    fr = sub.add_parser("frames", help="the frame catalogue of the CAN database")
    add_json_argument(fr)
    fr.set_defaults(func=cmd_frames)
    from virtual_robot.cli import add_arguments as robot_args

    rb = sub.add_parser("robot", help="run the virtual robot's bus node")
    robot_args(rb)
    rb.set_defaults(func=cmd_robot)
    from gateway.cli import add_arguments as gateway_args

    gw = sub.add_parser("gateway", help="run the gateway on a bus")
    gateway_args(gw)
    gw.set_defaults(func=cmd_gateway)
    rn = sub.add_parser("run", help="one scenario end to end: MCAP, report.md, PNG in --out")
    rn.add_argument("--scenario", default="control_long_fullstate", help="a scenario file or a standard name")
    rn.add_argument("--out", type=Path, default=Path("out"))
    rn.add_argument("--seconds", type=float, default=None, help="override the scenario's run length")
    rn.add_argument("-i", "--interface", help="run robot and gateway as two processes on this python-can interface")
    rn.add_argument("-c", "--channel", help="python-can channel for -i")
    from gateway.cli import add_foxglove_arguments
    add_foxglove_arguments(rn)
    add_can_log_arguments(rn)
    add_json_argument(rn)
    rn.add_argument("--realtime", action="store_true",
                    help="robot and gateway as two processes in real time (1 kHz wall clock), each on its own core "
                         "with SCHED_FIFO, locked memory and the GC frozen; bus: -i/-c, else udp_multicast in a "
                         "private network namespace this run makes (needs root)")
    rn.set_defaults(func=cmd_run)
    dm = sub.add_parser("demo", help="the standard scenario set and one report with all figures")
    dm.add_argument("--out", type=Path, default=Path("out/demo"))
    dm.set_defaults(func=cmd_demo)
    for name, helptext, func in (("campaign", "a campaign of lock-step runs on a Dask cluster: results.csv, report.md",
                                  cmd_campaign),
                                 ("tune", "gain tuning with Optuna over campaign runs: a gains file", cmd_tune)):
        cp = sub.add_parser(name, help=helptext)
        cp.add_argument("file", help=f"a {name} file or a standard name in configs/campaigns/")
        cp.add_argument("--out", type=Path, default=Path(f"out/{name}"))
        cp.add_argument("--scheduler", help="an existing Dask scheduler, e.g. tcp://HOST:8786 (default: a LocalCluster)")
        cp.add_argument("--workers", type=int, help="LocalCluster worker processes (default: the usable cores)")
        cp.add_argument("--no-progress", action="store_true", help="no progress bar")
        if name == "campaign":
            cp.add_argument("--retry-failed", action="store_true", help="also re-run runs recorded as failed or timed out")
        cp.set_defaults(func=func)
    rp = sub.add_parser("replay", help="re-run observer and controller on a recorded MCAP / candump / ASC log")
    rp.add_argument("log", type=Path, help="an MCAP of a run, or a CAN log (.log candump -L, .asc, .blf, .csv)")
    how = rp.add_mutually_exclusive_group()
    how.add_argument("--config", type=Path, help="a gateway config (default: the one the MCAP embeds)")
    how.add_argument("--scenario", help="a scenario file or standard name whose gateway config to use")
    rp.add_argument("--sample-timeout", type=float, help="seconds a cycle's frames are awaited (default: the "
                    "recorded run's; a CAN log's cycle ends when complete or at the next SYNC)")
    rp.add_argument("--out", type=Path, help="write the replayed run to this MCAP")
    rp.add_argument("--tolerance", type=float, default=0.0,
                    help="largest difference accepted (default 0: bit for bit; for a log from another machine)")
    add_json_argument(rp)
    rp.add_argument("--engine", choices=("native", "python"), default=None,
                    help="the cycle's engine (default: the one that recorded the MCAP, else the config's)")
    rp.set_defaults(func=cmd_replay)
    rm = sub.add_parser("robot-modes", help="lowest elastic frequencies of a robot description over its workspace")
    rm.add_argument("--robot", type=Path, default=CONFIGS / "robots" / "kr15_2.yaml")
    rm.add_argument("--joints", type=int, default=None, help="joints simulated (default: the file's)")
    rm.add_argument("--samples", type=int, default=400)
    add_json_argument(rm)
    rm.set_defaults(func=cmd_robot_modes)
    return p


class _VersionAction(argparse.Action):
    """--version that looks the version up only when asked (importlib.metadata is not free)."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(f"elastic-hil {_version()}")
        parser.exit()


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("elastic-hil")
    except PackageNotFoundError:
        return "(not installed)"


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except Exception as exc:  # a user's mistake is one line and exit 2; anything else is our bug
        from plumbing.validation import ConfigError
        from drivers.errors import BusConfigError, FrameError

        if not isinstance(exc, (ConfigError, BusConfigError, FrameError, ValueError, OSError)):
            raise
        what = f"{exc.filename}: {exc.strerror}" if isinstance(exc, OSError) and exc.filename else str(exc)
        print(f"elastic-hil {args.command}: error: {what}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
