"""Real time, two processes (not a test; prints a table): `python tests/benchmarks/bench_realtime.py [--seconds S]`.

Every run is two processes on one bus, each with its real-time hygiene (plumbing/rt_hygiene.py: its own
core, SCHED_FIFO, memory locked, GC frozen). The bus is python-can's udp_multicast in a private network
namespace this script makes (it starts itself again under `unshare --net`; needs root), or the CAN
bus named by -i/-c (vcan0 on a Linux box with vcan).

- floor: a stand-in robot sends each cycle's frames (SYNC, the sensor frames, STATUS every 10th) at
  1 kHz; a bare python-can loop in the second process receives them and, on the cycle's last sensor
  frame, answers with one pre-encoded command frame (no decoding, no processing). The issue's floor
  (its bounds are computed from it): the echo on python-can's own recv/send.
- floor, fast I/O: the same echo on the native bus I/O (drivers.fast_io): what the fast path alone buys.
  The stand-in robot stays on python-can's I/O in every row (the instrument does not change).
- gateway: the same stand-in robot, the real gateway process (`python -m gateway`) in the second one;
  without sinks, then with the MCAP log and Zenoh on; each row names the I/O of its config's bus.fast_io
  (auto: fast I/O, the default; --fast-io off: python-can's, for the before/after in one session).
- with --without-hygiene: the floor and the gateway (MCAP + Zenoh on) again, neither process with
  its hygiene (what a plain `python -m gateway` gets without it).
- gateway, MCAP + Zenoh on, stages timed: the same with ELASTIC_HIL_STAGES=1 (gateway.runtime.stages): the
  per-stage p50/p99 table of where the cycle spends its wall time (a few us of timer cost; its latency row
  is not the goal's). Each gateway's own line adds its CPU time per cycle (whole process and cycle thread).
- --switch-interval S (repeatable): the gateway with MCAP + Zenoh again at that GIL switch interval.
- --rounds R: each 3-joint run R times, interleaved round by round (floor, fast floor, gateway, ..., then
  again), so that the floor and the gateway sample the same stretch of the host's noise (the floor's p99
  moves by a factor of 1.5 between runs minutes apart); a row pools its rounds' cycles, and each gateway
  row is also judged round by round against that round's floor.
- 6 joints, FD layout (left out with --no-fd): the real robot process (`python -m virtual_robot`, joints_simulated 6) and the
  gateway; its overruns against the FD floor's misses (stand-in robot and echo on the FD layout).
  --fd-only runs just these two; --robot-stages adds the robot's per-stage table and its wake-up lateness
  (ELASTIC_HIL_ROBOT_STAGES=1); --robot-spin-us US runs the robot + gateway pair once more with the robot's
  sleep-then-spin for the last US microseconds of each cycle (node.spin_us).

The stand-in robot times each cycle the same way for the echo and the gateway: from the SYNC's send to
the command's kernel receive timestamp. A deadline miss is a command that arrives after the next SYNC
was sent (or never). Miss episodes: runs of consecutive missed cycles (a host stall of several ms is one
long episode; single-cycle ones are a cycle that was merely slow), and how many misses fell in the first
second (start-up). CPU steal: the hypervisor's share of all CPUs during the run (/proc/stat).
--save-cycles DIR keeps each run's per-cycle times (t_sync: SYNC sent, t_cmd: the command's receive
timestamp, NaN where never answered, as Python's json writes it: not strict JSON; s) as DIR/<run>.json,
-2, -3 ... per further round; --episodes FILE... prints each miss episode of such files with the answers
around it (a stall shows as one late answer after the other, the start-up as the first cycles' answers).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import can
import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from plumbing import rt_hygiene as realtime  # noqa: E402
from drivers.bus import bus_settings_from_mapping, open_bus  # noqa: E402
from drivers.fast_io import io_name  # noqa: E402
from drivers.frames import ALIVE_MODULO, FdTorqueCommand, Heartbeat, GatewayState, TorqueCommand
from drivers.codec import FrameDatabase  # noqa: E402
from elastic_hil import realtime_run as namespaces  # noqa: E402

CONFIGS = ROOT / "configs"
HELLO_TIMEOUT_S = 300.0  # the gateway imports Pinocchio and Zenoh and designs its gains first


def cpu_times() -> tuple[int, int] | None:
    """(steal, total) jiffies of all CPUs from /proc/stat."""
    try:
        fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    return (fields[7] if len(fields) > 7 else 0), sum(fields)


def steal_since(before: tuple[int, int] | None) -> float:
    after = cpu_times()
    if before is None or after is None or after[1] == before[1]:
        return float("nan")
    return 100.0 * (after[0] - before[0]) / (after[1] - before[1])


FAST_IO = {"fast_io": "auto"}  # both sides' bus.fast_io (main: --fast-io)
SAVE: dict[str, Path | None] = {"dir": None}  # --save-cycles: where each run's per-cycle times are kept
SAVED: dict[str, int] = {}  # runs saved so far, by name


def io_label() -> str:
    return "fast I/O" if FAST_IO["fast_io"] == "auto" else "python-can I/O"


def configs(tmp: Path, bus: dict[str, Any], joints: int, zenoh_port: int | None) -> tuple[Path, Path]:
    """Robot and gateway configs for one run: the shipped ones on ``bus``, ``joints`` joints (6: FD)."""
    robot = yaml.safe_load((CONFIGS / "robot.yaml").read_text())
    gateway = yaml.safe_load((CONFIGS / "gateway.yaml").read_text())
    fd = {"fd": True, "layout": "fd"} if joints > 3 else {}
    for cfg in (robot, gateway):
        cfg["robot"] = str((CONFIGS / cfg["robot"]).resolve())
        cfg["bus"] = {**cfg["bus"], **bus, **fd, **FAST_IO}
    robot["joints_simulated"] = joints
    gateway["joints_observed"] = joints
    robot["zenoh"] = {"enabled": False}
    gateway["zenoh"] = ({"enabled": False} if zenoh_port is None else
                        {"enabled": True, "prefix": "elastic-hil", "listen": [f"tcp/127.0.0.1:{zenoh_port}"],
                         "connect": []})
    paths = tmp / f"robot{joints}.yaml", tmp / f"gateway{joints}-{zenoh_port}.yaml"
    paths[0].write_text(yaml.safe_dump(robot))
    paths[1].write_text(yaml.safe_dump(gateway))
    return paths


# ---- the two roles of this script's own processes ---------------------------------------------------
def robot_frames(robot_cfg: Path, cycles: int) -> list[list[can.Message]]:
    """The virtual robot's own frames for ``cycles`` cycles of its plant at rest (fresh noise each
    cycle), made before the clock starts: the stand-in robot only sends."""
    from virtual_robot.config import load_robot_config
    from virtual_robot.faults import FaultInjector
    from virtual_robot.node import RobotNode

    rc = load_robot_config(robot_cfg)
    bus = can.Bus(interface="virtual", channel="bench-frames")
    node = RobotNode(rc.description, bus, FrameDatabase(), rc.bus.bus_layout, rc.node, FaultInjector([]), None)
    out = [node.cycle_messages(k, node.sample(k)[1]) for k in range(cycles)]
    bus.shutdown()
    return out


def role_sender(a: argparse.Namespace) -> None:
    """Stand-in robot: each cycle's frames at 1 kHz; times the command of each cycle."""
    db = FrameDatabase()
    settings = bus_settings_from_mapping(yaml.safe_load(Path(a.robot_config).read_text())["bus"])
    cycles = int(a.seconds * 1000)
    frames = robot_frames(Path(a.robot_config), cycles)
    cmd_id = db.frame_id(FdTorqueCommand if settings.bus_layout.fd else TorqueCommand)
    hb_id = db.frame_id(Heartbeat)
    # the instrument keeps python-can's I/O in every row: only the responder's changes
    bus = open_bus(settings.with_overrides(fast_io="off"), [cmd_id, hb_id])
    if not a.no_rt_hygiene:
        realtime.Hygiene("robot").apply()
    deadline = time.monotonic() + HELLO_TIMEOUT_S
    while time.monotonic() < deadline:  # the responder's "here I am"
        m = bus.recv(0.1)
        if m is not None and m.arbitration_id == hb_id:
            break
    else:
        raise SystemExit("sender: no heartbeat from the responder")
    t_sync = np.full(cycles, np.nan)
    t_cmd = np.full(cycles, np.nan)
    late_sender = 0
    last = -1  # the last cycle answered
    next_t = time.perf_counter()
    for k, msgs in enumerate(frames):
        t_sync[k] = time.time()
        for m in msgs:
            bus.send(m)
        next_t += 1e-3
        while True:
            left = next_t - time.perf_counter()
            m = bus.recv(max(left, 0.0))
            if m is not None and m.arbitration_id == cmd_id:
                # the responder answers cycles in order: this answer is for the first cycle after the last
                # one answered whose counter matches (right however late, unless 16 answers in a row are lost)
                c = last + 1 + ((m.data[1] & 0x0F) - (last + 1)) % ALIVE_MODULO
                if c <= k:
                    t_cmd[c] = m.timestamp
                    last = c
            if m is None or left <= 0:
                if time.perf_counter() >= next_t:
                    break
        if time.perf_counter() - next_t > 1e-3:
            late_sender += 1  # the stand-in itself fell a cycle behind: start again from now
            next_t = time.perf_counter()
    t_end = time.monotonic() + 0.05
    while time.monotonic() < t_end:  # the last cycle's answer
        m = bus.recv(0.01)
        if m is not None and m.arbitration_id == cmd_id and last == cycles - 2 and (m.data[1] & 0x0F) == (cycles - 1) % ALIVE_MODULO:
            t_cmd[-1] = m.timestamp
            last = cycles - 1
    bus.shutdown()
    Path(a.result).write_text(json.dumps({"t_sync": t_sync.tolist(), "t_cmd": t_cmd.tolist(),
                                          "late_sender": late_sender}))


def role_echo(a: argparse.Namespace) -> None:
    """The floor: answer each cycle's last sensor frame with one pre-encoded command frame."""
    db = FrameDatabase()
    settings = bus_settings_from_mapping(yaml.safe_load(Path(a.gateway_config).read_text())["bus"])
    layout = settings.bus_layout
    bus = open_bus(settings.with_overrides(fast_io=a.echo_io), db.received_by("GATEWAY", layout))
    cmd_type = FdTorqueCommand if layout.fd else TorqueCommand
    answers = []
    for alive in range(ALIVE_MODULO):
        cid, data = db.encode(cmd_type(alive, (0.0,) * layout.joints, False))
        answers.append(can.Message(arbitration_id=cid, data=data, is_extended_id=False, is_fd=layout.fd,
                                   bitrate_switch=layout.fd))
    sync_id = db.codecs_by_name["ROBOT_SYNC"].frame_id
    last_sensor = db.codecs_by_name["ROBOT_FD_SENSORS" if layout.fd else "ROBOT_ACCEL"].frame_id
    hid, hdata = db.encode(Heartbeat(0, GatewayState.INACTIVE, False, False))
    hello = can.Message(arbitration_id=hid, data=hdata, is_extended_id=False)
    stop = {"flag": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__("flag", True))
    if not a.no_rt_hygiene:
        realtime.Hygiene("gateway").apply()
    alive = None
    t_hello = 0.0
    seen = False
    answered = 0
    # CPU time per cycle as the gateway measures its own (Gateway.run): process and loop thread, the
    # whole loop (its waits for the first cycle too) over the cycles answered
    cpu0, thread0 = time.process_time_ns(), time.thread_time_ns()
    while not stop["flag"]:
        m = bus.recv(0.1)
        if m is None:
            if not seen and time.monotonic() - t_hello > 0.5:
                bus.send(hello)
                t_hello = time.monotonic()
            continue
        seen = True
        if m.arbitration_id == sync_id:
            alive = m.data[1] & 0x0F
        elif m.arbitration_id == last_sensor and alive is not None:
            bus.send(answers[alive])
            answered += 1
            alive = None
    cpu_ns, thread_ns = time.process_time_ns() - cpu0, time.thread_time_ns() - thread0
    print(f"echo: {answered} cycles answered ({io_name(bus)}); CPU per cycle {cpu_ns / 1e3 / max(answered, 1):.0f} us "
          f"(loop thread {thread_ns / 1e3 / max(answered, 1):.0f} us)", flush=True)
    bus.shutdown()


# ---- the runs ----------------------------------------------------------------------------------------
def figures(result: Path) -> dict[str, Any]:
    r = json.loads(result.read_text())
    t_sync, t_cmd = np.asarray(r["t_sync"]), np.asarray(r["t_cmd"])
    lat = (t_cmd - t_sync) * 1e6
    nxt = np.append(t_sync[1:], t_sync[-1] + 1e-3)
    miss = np.isnan(t_cmd) | (t_cmd > nxt)
    return {**summary(lat, miss), **miss_episodes(miss), "late_sender": int(r["late_sender"]), "lat_us": lat,
            "miss": miss}


def summary(lat_us: np.ndarray, miss: np.ndarray) -> dict[str, Any]:
    """p50 / p99 / max of the answered cycles' latencies (NaN: never answered) and the deadline misses."""
    got = lat_us[~np.isnan(lat_us)]
    p = np.percentile(got, [50, 99]) if len(got) else [np.nan, np.nan]
    return {"cycles": len(lat_us), "p50": float(p[0]), "p99": float(p[1]), "max": float(got.max()) if len(got) else np.nan,
            "misses": int(miss.sum()), "miss_pct": 100.0 * float(miss.mean()), "lost": int(np.isnan(lat_us).sum())}


def _episode_bounds(miss: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(first cycle, one past the last) of each run of consecutive missed cycles."""
    m = np.concatenate(([False], np.asarray(miss, dtype=bool), [False]))
    edges = np.flatnonzero(m[1:] != m[:-1])  # starts and ends alternate
    return edges[::2], edges[1::2]


def miss_episodes(miss: np.ndarray) -> dict[str, int]:
    """The misses as episodes, runs of consecutive missed cycles: a host stall of several ms is one long
    episode, a cycle that is merely slow now and then many of one cycle each; and the misses of the first
    second (start-up: the gateway answers only once it has a position, and its sinks open). Where the
    misses come from. (Pooled rounds: counted per round and added up, the first second of the first round.)"""
    starts, ends = _episode_bounds(miss)
    lengths = ends - starts
    return {"episodes": int(len(lengths)), "longest_episode": int(lengths.max()) if len(lengths) else 0,
            "single_misses": int(np.sum(lengths == 1)), "first_second_misses": int(np.sum(miss[:1000]))}


def print_episodes(paths: list[Path]) -> None:
    """Each miss episode of saved runs (--save-cycles): its cycles and the SYNC-to-command times around it, ms
    (nan: never answered). A stall reads as one late answer after the other, each about a period less late."""
    for path in paths:
        f = figures(path)
        lat, miss = f["lat_us"], f["miss"]
        print(f"{path.name}: {f['misses']} misses of {f['cycles']} cycles in {f['episodes']} episodes; p99 {f['p99']:.0f} us")
        for start, end in zip(*_episode_bounds(miss)):
            around = lat[max(start - 2, 0):min(end + 2, len(lat))] / 1e3
            print(f"  cycles {start}-{end - 1} ({end - start}): answers around it, ms: "
                  + " ".join(f"{x:.2f}" for x in around[:16]))


def pooled(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """One row from the rounds of one run name (--rounds): the cycles of all rounds together; the CPU steal
    averaged; the logs of the last round (its own summary and stage lines)."""
    if len(runs) == 1:
        return runs[0]
    lat, miss = np.concatenate([r["lat_us"] for r in runs]), np.concatenate([r["miss"] for r in runs])
    # episodes counted per round (a miss ending one round and one starting the next are two), then added up;
    # the other figures over the joined cycles
    episodes = {"episodes": sum(r["episodes"] for r in runs), "longest_episode": max(r["longest_episode"] for r in runs),
                "single_misses": sum(r["single_misses"] for r in runs),
                "first_second_misses": runs[0]["first_second_misses"]}
    return {**runs[-1], **summary(lat, miss), **episodes, "late_sender": sum(r["late_sender"] for r in runs),
            "steal": float(np.mean([r["steal"] for r in runs])), "lat_us": lat, "miss": miss,
            "rounds": [(r["p99"], r["miss_pct"]) for r in runs]}


def _stop(p: subprocess.Popen, timeout: float = 30.0) -> str:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
    try:
        out, _ = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        out, _ = p.communicate()
    return out or ""


def run_pair(tmp: Path, name: str, responder: list[str], robot_cfg: Path, seconds: float,
             hygiene: bool = True, env: dict[str, str] | None = None) -> dict[str, Any]:
    """The stand-in robot against ``responder`` (a command line) for ``seconds``."""
    me = [sys.executable, str(Path(__file__).resolve())] + ([] if hygiene else ["--no-rt-hygiene"])
    responder = responder + ([] if hygiene else ["--no-rt-hygiene"])
    result = tmp / (re.sub(r"[^\w.-]+", "_", name) + ".json")  # a run's name may hold a "/" (I/O)
    resp = subprocess.Popen(responder, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, **(env or {})))
    steal0 = None
    try:
        sender = subprocess.Popen(me + ["--role", "sender", "--robot-config", str(robot_cfg), "--seconds", str(seconds),
                                        "--result", str(result)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True)
        steal0 = cpu_times()  # from here: start-up of the sender (frames made) is inside, a few % of the run
        s_out, _ = sender.communicate(timeout=HELLO_TIMEOUT_S + 3 * seconds + 120)
    finally:
        r_out = _stop(resp)
    steal = steal_since(steal0)
    if sender.returncode != 0:
        raise RuntimeError(f"{name}: sender failed:\n{s_out}\n{r_out}")
    if SAVE["dir"] is not None:  # the run's own cycle times, for a look at its misses one by one
        k = SAVED.setdefault(result.stem, 0) + 1  # one file per round
        SAVED[result.stem] = k
        shutil.copy(result, SAVE["dir"] / f"{result.stem}{'' if k == 1 else f'-{k}'}.json")
    return {"name": name, **figures(result), "steal": steal, "responder_log": r_out, "sender_log": s_out}


def run_robot_gateway(tmp: Path, robot_cfg: Path, gateway_cfg: Path, seconds: float,
                      robot_env: dict[str, str] | None = None) -> dict[str, Any]:
    """The real robot process against the real gateway process."""
    gw = subprocess.Popen([sys.executable, "-m", "gateway", "--config", str(gateway_cfg), "--cycles",
                           str(int(seconds * 1000)), "--idle-timeout", str(HELLO_TIMEOUT_S)], stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True, cwd=ROOT)
    try:
        steal0 = cpu_times()
        rb = subprocess.run([sys.executable, "-m", "virtual_robot", "--config", str(robot_cfg), "--cycles",
                             str(int(seconds * 1000)), "--wait-for-gateway", str(HELLO_TIMEOUT_S)],
                            capture_output=True, text=True, cwd=ROOT, timeout=HELLO_TIMEOUT_S + 10 * seconds + 120,
                            env=dict(os.environ, **(robot_env or {})))
        steal = steal_since(steal0)
    finally:
        g_out = _stop(gw)
    m = re.search(r"robot: (\d+) cycles in ([\d.]+) s; commands fresh (\d+), missed (\d+) \((\d+) before the first\)"
                  r".*overruns (\d+) \((\d+) before the first command\)", rb.stdout)
    if rb.returncode != 0 or m is None:
        raise RuntimeError(f"robot failed:\n{rb.stdout}{rb.stderr}\n{g_out}")
    cycles, wall, fresh, missed, missed0, overruns, overruns0 = (int(m[1]), float(m[2]), int(m[3]), int(m[4]),
                                                                 int(m[5]), int(m[6]), int(m[7]))
    # the gateway's start-up (before its first command: arming, the first plans) is not the running loop
    # that the goal is about; the figures count from the robot's first fresh command
    return {"cycles": cycles, "wall_s": wall, "fresh": fresh, "missed": missed, "missed_before_first": missed0,
            "overruns": overruns, "overruns_before_first": overruns0, "running_cycles": cycles - missed0,
            "running_overruns": overruns - overruns0, "steal": steal,
            "loadavg": " ".join(Path("/proc/loadavg").read_text().split()[:3]), "robot_log": rb.stdout + rb.stderr,
            "gateway_log": g_out}


def gateway_line(log: str) -> str:
    lines = [ln for ln in log.splitlines() if re.match(r"(gateway: \d+ cycles|echo: \d+ cycles answered)", ln)]
    return lines[-1] if lines else "(no summary line)"


def stage_table(log: str) -> list[str]:
    """The gateway's per-stage p50/p99 (gateway.runtime.stages) as table rows."""
    from plumbing.stage_table import parse_summary

    lines = [ln for ln in log.splitlines() if ln.startswith("gateway: stages")]
    if not lines:
        return ["(no stage line)"]
    return [f"| {name} | {p50:.1f} | {p99:.1f} |" for name, (p50, p99) in parse_summary(lines[-1]).items()]


def row(r: dict[str, Any]) -> str:
    return (f"| {r['name']} | {r['p50']:.0f} | {r['p99']:.0f} | {r['max']:.0f} | {r['misses']} of {r['cycles']} "
            f"({r['miss_pct']:.2f} %) | {r['episodes']}, longest {r['longest_episode']}, {r['single_misses']} of one cycle, "
            f"{r['first_second_misses']} misses in the first second "
            f"| {r['lost']} | {r['late_sender']} | {r['steal']:.1f} % |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=60.0, help="length of each run (default 60)")
    p.add_argument("--rounds", type=int, default=1, metavar="R",
                   help="make each 3-joint run R times, interleaved round by round; a row pools its rounds (default 1)")
    p.add_argument("-i", "--interface", help="a CAN bus instead of udp_multicast in a private namespace")
    p.add_argument("-c", "--channel")
    p.add_argument("--role", choices=("sender", "echo"), help=argparse.SUPPRESS)
    p.add_argument("--robot-config", help=argparse.SUPPRESS)
    p.add_argument("--gateway-config", help=argparse.SUPPRESS)
    p.add_argument("--result", help=argparse.SUPPRESS)
    p.add_argument("--echo-io", choices=("off", "auto"), default="off", help=argparse.SUPPRESS)
    p.add_argument("--fast-io", choices=("auto", "off"), default="auto",
                   help="bus.fast_io of the gateway and the robot (default auto); the floors are run either way")
    p.add_argument("--no-rt-hygiene", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--without-hygiene", action="store_true",
                   help="also the floor and the gateway (MCAP + Zenoh on) with no real-time hygiene in either process")
    p.add_argument("--no-fd", action="store_true", help="leave out the 6-joint FD runs (a quicker look)")
    p.add_argument("--fd-only", action="store_true", help="only the FD floor and the FD robot + gateway pair")
    p.add_argument("--robot-stages", action="store_true",
                   help="time the FD robot's cycle per stage (ELASTIC_HIL_ROBOT_STAGES=1) and print its table")
    p.add_argument("--robot-spin-us", type=float, default=None, metavar="US",
                   help="also the FD robot + gateway pair with the robot's sleep-then-spin (node.spin_us)")
    p.add_argument("--robot-node", action="append", default=[], metavar="KEY=VALUE[,KEY=VALUE]",
                   help="also the FD robot + gateway pair with these robot node settings (repeatable: one pair "
                        "each), e.g. command_window_us=850")
    p.add_argument("--switch-interval", type=float, action="append", default=[],
                   help="also the gateway with MCAP + Zenoh at this GIL switch interval (s; repeatable)")
    p.add_argument("--save-cycles", type=Path, metavar="DIR",
                   help="keep each run's per-cycle SYNC and command times (t_sync, t_cmd: s) as DIR/<run>.json")
    p.add_argument("--episodes", type=Path, nargs="+", metavar="FILE",
                   help="print the miss episodes of runs saved with --save-cycles (no run)")
    a = p.parse_args()
    if a.episodes:
        return print_episodes(a.episodes)
    FAST_IO["fast_io"] = a.fast_io
    if a.save_cycles is not None:
        a.save_cycles.mkdir(parents=True, exist_ok=True)
        SAVE["dir"] = a.save_cycles.resolve()
    if a.role == "sender":
        return role_sender(a)
    if a.role == "echo":
        return role_echo(a)
    if a.interface is None and not namespaces.in_private_namespace():
        problem = namespaces.namespace_problem()
        if problem:
            raise SystemExit(namespaces.refusal_without_namespace(problem))
        cmd = namespaces.namespace_command([sys.executable, str(Path(__file__).resolve()), *sys.argv[1:]])
        raise SystemExit(subprocess.run(cmd).returncode)
    bus = namespaces.bus_block(a.interface, a.channel)
    me = [sys.executable, str(Path(__file__).resolve())]
    print(f"real time, two processes, {a.seconds:g} s per run, bus {bus['interface']}:{bus['channel']}, "
          f"{os.cpu_count()} CPUs; engine: the one each side's config selects (Python where no native core is built); "
          f"gateway and robot bus.fast_io: {a.fast_io}; load average {' '.join(Path('/proc/loadavg').read_text().split()[:3])}")
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        rows = []
        gw = stages = None
        if not a.fd_only:
            gw, stages = three_joint_rows(a, tmp, bus, me, rows)
        fd_floor = rg6 = rg6_spin = None
        node_pairs: list[tuple[str, dict[str, Any]]] = []
        if not a.no_fd:
            r6, g6 = configs(tmp, bus, 6, None)
            fd_floor = run_pair(tmp, "floor, FD layout (6 joints)", me + ["--role", "echo", "--gateway-config",
                                str(g6)], r6, a.seconds)
            rows.append(fd_floor)
            rows.append(run_pair(tmp, "floor, FD layout (6 joints), fast I/O", me + ["--role", "echo", "--echo-io",
                                 "auto", "--gateway-config", str(g6)], r6, a.seconds))
            robot_env = {"ELASTIC_HIL_ROBOT_STAGES": "1"} if a.robot_stages else None
            rg6 = run_robot_gateway(tmp, r6, g6, a.seconds, robot_env)
            if a.robot_spin_us is not None:
                spin_cfg = yaml.safe_load(r6.read_text())
                spin_cfg["node"] = {**(spin_cfg.get("node") or {}), "spin_us": a.robot_spin_us}
                r6s = tmp / "robot6-spin.yaml"
                r6s.write_text(yaml.safe_dump(spin_cfg))
                rg6_spin = run_robot_gateway(tmp, r6s, g6, a.seconds, robot_env)
            for i, spec in enumerate(a.robot_node):
                node_cfg = yaml.safe_load(r6.read_text())
                node_cfg["node"] = {**(node_cfg.get("node") or {}), **node_settings(spec)}
                r6n = tmp / f"robot6-node{i}.yaml"
                r6n.write_text(yaml.safe_dump(node_cfg))
                node_pairs.append((spec, run_robot_gateway(tmp, r6n, g6, a.seconds, robot_env)))
    print()
    print_table(a, rows, gw, stages, fd_floor, rg6, rg6_spin)
    for spec, pair in node_pairs:
        fd_robot_line(f", robot node {spec}", pair, fd_floor)


def node_settings(spec: str) -> dict[str, Any]:
    """``key=value,key=value`` of --robot-node, the values read as YAML (numbers, true/false)."""
    out = {}
    for item in spec.split(","):
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--robot-node {spec!r}: expected KEY=VALUE[,KEY=VALUE]")
        out[key.strip()] = yaml.safe_load(value)
    return out


def three_joint_rows(a: argparse.Namespace, tmp: Path, bus: dict[str, Any], me: list[str],
                     rows: list[dict[str, Any]]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The 3-joint floor and gateway runs (appended to ``rows``); the plain gateway's and the staged one's.
    With --rounds R every run is made R times, the runs interleaved round by round (floor, gateway, ...,
    floor, gateway, ...), so that each row samples the same stretch of the host's noise; a row pools its
    rounds' cycles."""
    r3, g3 = configs(tmp, bus, 3, None)
    _, gz = configs(tmp, bus, 3, _free_port())
    n = ["--cycles", str(int(a.seconds * 1000)), "--idle-timeout", str(HELLO_TIMEOUT_S)]  # ends on its own
    io = io_label()
    gateway = [sys.executable, "-m", "gateway", "--config"]
    # (name, responder's command line, its extra environment, hygiene); a log path per round (below)
    specs: list[tuple[str, list[str], dict[str, str] | None, bool]] = [
        ("floor: bare python-can echo", me + ["--role", "echo", "--gateway-config", str(g3)], None, True),
        ("floor, fast I/O", me + ["--role", "echo", "--echo-io", "auto", "--gateway-config", str(g3)], None, True),
        (f"gateway ({io}), no sinks", gateway + [str(g3), "--no-zenoh", *n], None, True),
        (f"gateway ({io}), MCAP + Zenoh on", gateway + [str(gz), "--log", "{log}", *n], None, True),
        (f"gateway ({io}), MCAP + Zenoh on, stages timed", gateway + [str(gz), "--log", "{log}", *n],
         {"ELASTIC_HIL_STAGES": "1"}, True),
    ]
    for si in a.switch_interval:
        specs.append((f"gateway ({io}), MCAP + Zenoh on, switch interval {si * 1e6:g} us",
                      gateway + [str(gz), "--log", "{log}", *n], {"ELASTIC_HIL_SWITCH_INTERVAL_S": repr(si)}, True))
    if a.without_hygiene:
        specs.append(("floor, no hygiene", me + ["--role", "echo", "--gateway-config", str(g3)], None, False))
        specs.append((f"gateway ({io}), MCAP + Zenoh on, no hygiene", gateway + [str(gz), "--log", "{log}", *n],
                      None, False))
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name, *_ in specs}
    for k in range(a.rounds):
        for i, (name, cmd, env, hygiene) in enumerate(specs):
            cmd = [c.replace("{log}", str(tmp / f"bench-{i}-{k}.mcap")) for c in cmd]
            runs[name].append(run_pair(tmp, name, cmd, r3, a.seconds, hygiene=hygiene, env=env))
    for name, *_ in specs:
        rows.append(pooled(runs[name]))
    return rows[-len(specs) + 2], rows[-len(specs) + 4]


def fd_robot_line(label: str, rg6: dict[str, Any], fd_floor: dict[str, Any]) -> None:
    run_pct = 100 * rg6['running_overruns'] / max(rg6['running_cycles'], 1)
    print(f"6 joints, FD layout, robot process + gateway process ({io_label()}){label}, {rg6['cycles']} cycles in {rg6['wall_s']:.1f} "
          f"s, {rg6['missed_before_first']} of them before the gateway's first command (start-up, "
          f"{rg6['overruns_before_first']} overruns there); from the first command on, {rg6['running_cycles']} "
          f"cycles: robot overruns {rg6['running_overruns']} ({run_pct:.2f} %), commands missed "
          f"{rg6['missed'] - rg6['missed_before_first']}; FD floor misses {fd_floor['misses']} "
          f"({fd_floor['miss_pct']:.2f} %); goal overruns <= floor misses (as shares): "
          f"{'met' if run_pct <= fd_floor['miss_pct'] else 'not met'}; CPU steal {rg6['steal']:.1f} %; "
          f"load average {rg6['loadavg']}")
    print(f"  gateway: {gateway_line(rg6['gateway_log'])}")
    st = [ln for ln in rg6["robot_log"].splitlines() if ln.startswith("robot: stages")]
    if st:
        from plumbing.stage_table import parse_summary

        print("  the robot's cycle per stage (ELASTIC_HIL_ROBOT_STAGES=1), from the first command on:")
        print("  | stage | p50 us | p99 us |")
        print("  |---|---|---|")
        for name, (p50, p99) in parse_summary(st[-1]).items():
            print(f"  | {name} | {p50:.1f} | {p99:.1f} |")
    for ln in rg6["robot_log"].splitlines():
        if ln.startswith("robot: wake-up lateness") or " realtime: " in ln:
            print(f"  {ln}")


def print_table(a: argparse.Namespace, rows: list[dict[str, Any]], gw: dict[str, Any] | None,
                stages: dict[str, Any] | None, fd_floor: dict[str, Any] | None, rg6: dict[str, Any] | None,
                rg6_spin: dict[str, Any] | None) -> None:
    print("SYNC-to-command at the stand-in robot (SYNC sent -> command's receive timestamp), us; a miss: the "
          "command after the next SYNC or never (answers are matched to cycles in order by their 4-bit counter)")
    print("| run | p50 | p99 | max | deadline misses | miss episodes (runs of consecutive missed cycles) | never answered "
          "| stand-in late | CPU steal |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(row(r))
    floor = rows[0]  # the floor: the echo on python-can's I/O; the bounds are computed from it
    fast_floor = next((r for r in rows if r["name"] == "floor, fast I/O"), None)
    for f in [r for r in rows if r["name"].startswith("floor")]:
        print(f"{f['name']}: its own figures: {gateway_line(f['responder_log'])}")
    for g in [r for r in rows if r["name"].startswith("gateway")]:
        for label, fl in (("floor", floor), ("fast-I/O floor", fast_floor)):
            if fl is None:
                continue
            bound_p99 = 1.2 * fl["p99"] + 50
            print(f"{g['name']}: p99 {g['p99']:.0f} us vs goal 1.2 x {label} p99 + 50 us = {bound_p99:.0f} us "
                  f"({'met' if g['p99'] <= bound_p99 else 'not met'}); misses {g['miss_pct']:.2f} % vs goal {label} "
                  f"+ 0.1 pp = {fl['miss_pct'] + 0.1:.2f} % ({'met' if g['miss_pct'] <= fl['miss_pct'] + 0.1 else 'not met'})")
        if "rounds" in g and "rounds" in floor:  # each round against the floor of the same round
            verdicts = []
            for k, ((p99, miss), (f99, fmiss)) in enumerate(zip(g["rounds"], floor["rounds"])):
                ok = p99 <= 1.2 * f99 + 50 and miss <= fmiss + 0.1
                verdicts.append(f"round {k + 1}: p99 {p99:.0f} vs {1.2 * f99 + 50:.0f}, misses {miss:.2f} vs "
                                f"{fmiss + 0.1:.2f} % ({'met' if ok else 'not met'})")
            print("  by round, against that round's floor: " + "; ".join(verdicts))
        print(f"  its own figures: {gateway_line(g['responder_log'])}")
    if rg6 is not None and fd_floor is not None:
        fd_robot_line("", rg6, fd_floor)
    if rg6_spin is not None and fd_floor is not None:
        fd_robot_line(f", robot sleep-then-spin {a.robot_spin_us:g} us", rg6_spin, fd_floor)
    if stages is None or gw is None:
        return
    print("where the gateway's cycle spends its time (run 'stages timed', ELASTIC_HIL_STAGES=1: wall time per cycle, "
          "summed over the cycle's frames; receive: kernel timestamp -> recv() returned)")
    print("| stage | p50 us | p99 us |")
    print("|---|---|---|")
    for ln in stage_table(stages["responder_log"]):
        print(ln)
    # each log's lines on their own (a log need not end in a newline: joined, its last line ran into the next's first)
    hyg = [ln for log in (gw["responder_log"], gw["sender_log"]) for ln in log.splitlines() if " realtime: " in ln]
    print("hygiene, as each process reported it:")
    for ln in hyg:
        print(f"  {ln}")


def _free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


if __name__ == "__main__":
    main()
