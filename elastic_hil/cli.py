"""``elastic-hil``: one console script, one subcommand per job."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Sequence

from drivers.busload import bus_load, format_report
from drivers.config import ConfigError, load_yaml
from drivers.bus import bus_settings_from_mapping, checked_bus_load
from drivers.errors import BusConfigError, FrameError
from drivers.frames import CLASSICAL, FD, FrameDatabase

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
DEFAULT_CONFIG = CONFIGS / "default.yaml"


def _bus_block(config: Path) -> dict:
    data = load_yaml(config)
    return data.get("bus", {})


def cmd_bus_load(args: argparse.Namespace) -> int:
    db = FrameDatabase()
    settings = bus_settings_from_mapping(_bus_block(args.config), f"{args.config}: bus")
    settings = settings.with_overrides(cycle_hz=args.rate, bitrate=args.bitrate, data_bitrate=args.data_bitrate)
    # The configured layout is checked against its budget (refused when over); both are printed.
    checked_bus_load(settings, db)
    for layout in (CLASSICAL, FD):
        rep = bus_load(db, layout, settings.cycle_hz, settings.bitrate, settings.data_bitrate if layout.fd else None)
        active = " (configured)" if layout.name == settings.layout else ""
        print(format_report(rep).replace(f"layout {layout.name}:", f"layout {layout.name}{active}:", 1))
        print()
    return 0


def cmd_frames(args: argparse.Namespace) -> int:
    db = FrameDatabase()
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
    from drivers.robot_description import load_robot_description
    from virtual_robot.modes import elastic_frequencies, workspace_mode_range

    desc = load_robot_description(args.robot, args.joints)
    at_home = elastic_frequencies(desc, desc.q_initial_rad)
    lo, hi, pose = workspace_mode_range(desc, samples=args.samples)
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
    """One scenario: in-process on python-can's virtual bus, or two processes on -i/-c."""
    import json
    import signal

    from elastic_hil.runs import run_scenario
    from elastic_hil.scenario import load_scenario

    stop = {"flag": False}
    signal.signal(signal.SIGINT, lambda *_: stop.__setitem__("flag", True))
    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__("flag", True))
    sc = load_scenario(args.scenario)
    if args.seconds is not None:
        from dataclasses import replace
        sc = replace(sc, run_s=args.seconds)
    result = run_scenario(sc, args.out, args.interface, args.channel, stop=lambda: stop["flag"])
    print(json.dumps(result["metrics"], indent=2))
    print(f"wrote {args.out / 'run.mcap'}, {args.out / 'report.md'}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from elastic_hil.runs import run_demo

    run_demo(args.out)
    print(f"wrote {args.out / 'report.md'}")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from gateway.config import load_gateway_config
    from gateway.replay import replay

    res = replay(args.log, load_gateway_config(args.config), engine=args.engine)
    same = res.identical()
    print(f"replay {args.log} (engine {res.engine}): {len(res.replayed)} estimates replayed, "
          f"{len(res.recorded)} recorded, {same} identical bit for bit")
    return 0 if (not res.recorded or same == len(res.recorded)) else 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="elastic-hil", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    bl = sub.add_parser("bus-load", help="worst-case bus load of the classical and FD layouts")
    bl.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    bl.add_argument("--rate", type=float, help="cycle rate in Hz (default: the config's cycle_hz)")
    bl.add_argument("--bitrate", type=int, help="nominal bitrate in bit/s")
    bl.add_argument("--data-bitrate", type=int, help="CAN FD data-phase bitrate in bit/s")
    bl.set_defaults(func=cmd_bus_load)
    fr = sub.add_parser("frames", help="the frame catalogue of the CAN database")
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
    rn.set_defaults(func=cmd_run)
    dm = sub.add_parser("demo", help="the standard scenario set and one report with all figures")
    dm.add_argument("--out", type=Path, default=Path("out/demo"))
    dm.set_defaults(func=cmd_demo)
    rp = sub.add_parser("replay", help="re-run observer and controller on a recorded MCAP / candump / ASC log")
    rp.add_argument("log", type=Path)
    rp.add_argument("--config", type=Path, default=CONFIGS / "gateway.yaml")
    rp.add_argument("--engine", choices=("native", "python"), default=None,
                    help="the cycle's engine (default: the one that recorded the MCAP, else the config's)")
    rp.set_defaults(func=cmd_replay)
    rm = sub.add_parser("robot-modes", help="lowest elastic frequencies of a robot description over its workspace")
    rm.add_argument("--robot", type=Path, default=CONFIGS / "robots" / "kr15_2.yaml")
    rm.add_argument("--joints", type=int, default=None, help="joints simulated (default: the file's)")
    rm.add_argument("--samples", type=int, default=400)
    rm.set_defaults(func=cmd_robot_modes)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ConfigError, BusConfigError, FrameError, ValueError) as exc:
        print(f"elastic-hil {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
