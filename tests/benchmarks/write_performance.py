"""Write docs/performance.md from the benchmarks' own output (run it; do not edit that file by hand).

    python tests/benchmarks/write_performance.py [--quick] [--only NAME ...] [--with-realtime]
                                                 [--args NAME "ARGS"] [--timeout S] [--out FILE]

Each chosen benchmark of this folder runs as its own process, with this interpreter
(``sys.executable``) from the repository root, one after the other; its printed figures are copied
verbatim into one section of the document, under a heading with what it measures (the first lines
of its docstring) and beside the date (UTC), the machine (platform, CPU model, cores, memory) and
the load average before and after that benchmark. The document is rewritten after every benchmark,
so an interrupted session keeps what ran.

- ``--quick`` passes short durations and cycle counts to the benchmarks that take them (a look at
  the figures in minutes, not a measurement to quote; the section says so);
- ``--only NAME ...`` runs only those (``bench_cycle``, ``cycle`` and ``bench_cycle.py`` all name
  the same one), in the order given;
- ``bench_realtime`` (two real-time processes; root and a private network namespace) runs only with
  ``--with-realtime``; it and ``bench_recv_path`` are skipped without root unless ``--args`` gives
  ``bench_realtime`` a CAN bus (``--args bench_realtime "-i socketcan -c vcan0"``);
- ``--args NAME "ARGS"`` appends arguments to one benchmark's command line (repeatable).

This script imports nothing of the project: the benchmarks do, in their own processes.
"""

from __future__ import annotations

import argparse
import ast
import datetime as dt
import os
import platform
import re
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
DEFAULT_OUT = ROOT / "docs" / "performance.md"
DEFAULT_TIMEOUT_S = 7200.0
STDERR_TAIL_LINES = 60  # of a benchmark's stderr, the last lines go in beside its figures


@dataclass(frozen=True)
class Bench:
    """One benchmark script of this folder and how to run it."""

    name: str  # the script's stem
    quick: tuple[str, ...] = ()  # arguments that shorten it (--quick)
    needs_root: bool = False  # starts itself in a private network namespace (udp_multicast)
    opt_in: bool = False  # runs only with --with-realtime

    @property
    def path(self) -> Path:
        return HERE / f"{self.name}.py"


BENCHES: tuple[Bench, ...] = (
    Bench("bench", ("--seconds", "5")),
    Bench("bench_cycle", ("--cycles", "300", "--repeats", "3")),
    Bench("bench_frames", ("--cycles", "1000", "--repeats", "3", "--number", "2000")),
    Bench("bench_fused", ("--cycles", "500", "--runs", "1")),
    Bench("bench_plant", ("--chunks", "4", "--cycles", "50")),
    Bench("bench_plant_accuracy"),
    Bench("bench_robot_frames", ("--cycles", "2000")),
    Bench("bench_sink_handoff", ("--cycles", "500", "--rounds", "1")),
    Bench("bench_files", ("--cycles", "500")),
    Bench("bench_wire", ("--cycles", "800")),
    Bench("bench_observer_friction"),
    Bench("bench_campaign", ("--runs", "3", "--seconds", "1")),
    Bench("bench_faults"),
    Bench("bench_fuzz", ("--frames", "20000", "--requests", "2000")),
    Bench("bench_soak", ("--minutes", "2")),
    Bench("bench_recv_path", ("--cycles", "500"), needs_root=True),
    Bench("bench_realtime", ("--seconds", "10"), needs_root=True, opt_in=True),
)


@dataclass(frozen=True)
class Machine:
    platform: str
    python: str
    cpu_model: str
    cpus: int
    cpus_usable: int
    memory: str

    def line(self) -> str:
        return (f"{self.platform}; Python {self.python}; CPU {self.cpu_model}; {self.cpus} CPUs "
                f"({self.cpus_usable} usable here); memory {self.memory}")


@dataclass
class Result:
    bench: Bench
    command: list[str]
    started_utc: str = ""
    load_before: tuple[float, float, float] = (0.0, 0.0, 0.0)
    load_after: tuple[float, float, float] = (0.0, 0.0, 0.0)
    wall_s: float = 0.0
    returncode: int | None = None  # None: not run, or stopped at the timeout
    stdout: str = ""
    stderr: str = ""
    skipped: bool = False
    timed_out: bool = False
    note: str = ""  # why it was skipped, or that it was stopped
    quick: bool = False
    extra: list[str] = field(default_factory=list)


# ---- what a benchmark says about itself -------------------------------------------------------

def docstring(path: Path) -> str:
    """The module docstring of a benchmark script, without importing it ('' if none)."""
    try:
        return ast.get_docstring(ast.parse(path.read_text())) or ""
    except (OSError, SyntaxError):
        return ""


def _is_usage(paragraph: str) -> bool:
    """A paragraph that says only how to run the script: without its backticked command lines, its
    parentheses and a "Benchmark(s) that print(s) figures" lead, fewer than three words are left."""
    bare = re.sub(r"`[^`]*`", " ", paragraph)
    bare = re.sub(r"\([^)]*\)", " ", bare)
    bare = re.sub(r"^\s*(\.venv/\S+|python)\b.*$", " ", bare, flags=re.MULTILINE)
    bare = re.sub(r"^\s*Benchmarks?( that prints? figures)?", " ", bare)
    return len(re.findall(r"[A-Za-z][A-Za-z'-]*", bare)) < 3


def _without_issue_numbers(text: str) -> str:
    """The docstrings cite the project's issues; the document speaks of the benchmarks."""
    text = re.sub(r"\s*\(issue \d+\)", "", text)
    text = re.sub(r"\(issue \d+,?\s+", "(", text)
    text = re.sub(r"\s+of issue \d+", "", text)
    text = re.sub(r"\bissue \d+'s\s+", "", text)
    return re.sub(r"\bissue \d+\b", "the project", text)


def summary(path: Path, min_chars: int = 160, max_paragraphs: int = 3) -> str:
    """What the benchmark measures: the first paragraphs of its docstring (usage lines skipped),
    until they make ``min_chars`` and do not end on a colon that introduces the next one."""
    paragraphs = [p.strip() for p in re.split(r"\n\s*\n", docstring(path)) if p.strip()]
    chosen: list[str] = []
    for p in paragraphs:
        if _is_usage(p):
            continue
        chosen.append(p)
        if len(chosen) >= max_paragraphs:
            break
        if sum(map(len, chosen)) >= min_chars and not p.endswith(":"):
            break
    return _without_issue_numbers("\n\n".join(chosen))


# ---- the machine and its load -------------------------------------------------------------------

def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith(("model name", "hardware")) and ":" in line:
                value = line.split(":", 1)[1].strip()
                if value:
                    return value
    except OSError:
        pass
    return platform.processor() or "unknown"


def memory_total() -> str:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                kib = int(line.split()[1])
                return f"{kib / 1024**2:.1f} GiB"
    except (OSError, ValueError, IndexError):
        pass
    return "unknown"


def machine() -> Machine:
    usable = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 0)
    return Machine(platform.platform(), platform.python_version(), cpu_model(), os.cpu_count() or 0, usable,
                   memory_total())


def load_average() -> tuple[float, float, float]:
    try:
        return os.getloadavg()
    except OSError:
        return (float("nan"),) * 3


def utc_now() -> str:
    return dt.datetime.now(dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC")


def is_root() -> bool:
    return hasattr(os, "geteuid") and os.geteuid() == 0


# ---- running one benchmark ----------------------------------------------------------------------

def _text(data: str | bytes | None) -> str:
    if data is None:
        return ""
    return data.decode(errors="replace") if isinstance(data, bytes) else data


def child_env() -> dict[str, str]:
    """The environment of a benchmark: this one, with the repository root first on PYTHONPATH."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    return env


def skip_reason(bench: Bench, extra: Sequence[str], with_realtime: bool) -> str:
    """Why ``bench`` does not run here ('' if it does)."""
    if bench.opt_in and not with_realtime:
        return "skipped: runs only with --with-realtime"
    if not bench.path.is_file():
        return f"{bench.path.relative_to(ROOT)} is not there"
    gives_bus = any(a in ("-i", "--interface") or a.startswith("--interface=") for a in extra)
    if bench.needs_root and not is_root() and not gives_bus:
        return ("skipped: needs root (it starts itself in a private network namespace for udp_multicast)"
                + ("; or give it a CAN bus: --args bench_realtime \"-i socketcan -c vcan0\""
                   if bench.name == "bench_realtime" else ""))
    return ""


def run_bench(bench: Bench, quick: bool, extra: Sequence[str], timeout_s: float,
              with_realtime: bool) -> Result:
    """Run one benchmark to its end (or the timeout) and keep what it printed."""
    cmd = [sys.executable, str(bench.path.relative_to(ROOT)), *(bench.quick if quick else ()), *extra]
    res = Result(bench, cmd, quick=quick and bool(bench.quick), extra=list(extra))
    res.note = skip_reason(bench, extra, with_realtime)
    res.started_utc = utc_now()
    if res.note:
        res.skipped = True
        return res
    print(f"write_performance: {shlex.join(cmd)}", file=sys.stderr, flush=True)
    res.load_before = load_average()
    t0 = time.monotonic()
    # its own process group: a benchmark that starts processes of its own (robot, gateway, workers)
    # is stopped whole at the timeout or on Ctrl-C
    proc = subprocess.Popen(cmd, cwd=ROOT, env=child_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout_s)
        res.returncode = proc.returncode
    except subprocess.TimeoutExpired:
        _stop_group(proc)
        out, err = proc.communicate()
        res.timed_out = True
        res.note = f"stopped at the timeout of {timeout_s:g} s; what it printed until then is below"
    except KeyboardInterrupt:
        _stop_group(proc)
        proc.communicate()
        raise
    res.wall_s = time.monotonic() - t0
    res.load_after = load_average()
    res.stdout, res.stderr = _text(out), _text(err)
    return res


def _stop_group(proc: subprocess.Popen) -> None:
    """SIGTERM to the benchmark's own process group, SIGKILL if it is still there after 10 s."""
    for sig, wait_s in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait_s)
            return
        except subprocess.TimeoutExpired:
            continue


# ---- the document -------------------------------------------------------------------------------

def fenced(text: str, info: str = "text") -> str:
    """``text`` verbatim in a code block whose fence is longer than any backtick run inside it."""
    longest = max((len(m) for m in re.findall(r"`+", text)), default=0)
    fence = "`" * max(3, longest + 1)
    return f"{fence}{info}\n{text.rstrip()}\n{fence}"


def _load(values: tuple[float, float, float]) -> str:
    return " / ".join(f"{v:.2f}" for v in values)


def section(res: Result, host: Machine) -> str:
    b = res.bench
    lines = [f"## {b.name}", "", summary(b.path) or "(no docstring)", ""]
    lines.append(f"- command: `{shlex.join(res.command)}`" + (" (`--quick`: shortened)" if res.quick else ""))
    lines.append(f"- started: {res.started_utc}")
    lines.append(f"- machine: {host.line()}")
    if res.skipped:
        lines += [f"- {res.note}", ""]
        return "\n".join(lines)
    lines.append(f"- load average (1 / 5 / 15 min): before {_load(res.load_before)}, after "
                 f"{_load(res.load_after)}")
    status = "stopped" if res.timed_out else f"exit status {res.returncode}"
    lines.append(f"- ran {res.wall_s:.0f} s, {status}")
    if res.note:
        lines.append(f"- {res.note}")
    lines += ["", fenced(res.stdout or "(nothing on stdout)")]
    err = res.stderr.strip().splitlines()
    if err:
        shown = err[-STDERR_TAIL_LINES:]
        head = "stderr" if len(shown) == len(err) else f"stderr, its last {len(shown)} of {len(err)} lines"
        lines += ["", f"{head}:", "", fenced("\n".join(shown))]
    lines.append("")
    return "\n".join(lines)


def document(results: Sequence[Result], host: Machine, argv: Sequence[str], finished: bool) -> str:
    ran = [r.bench.name for r in results if not r.skipped]
    skipped = [r.bench.name for r in results if r.skipped]
    head = [
        "# Performance",
        "",
        "Written by `python tests/benchmarks/write_performance.py`"
        + (f" ({shlex.join(argv)})" if argv else "") + "; do not edit by hand: run it again.",
        "The benchmarks print figures, not pass or fail; each section below is one benchmark's output,",
        "verbatim, with the date, the machine and the load it ran under. Figures from different",
        "machines, loads or `--quick` runs do not compare.",
        "",
        f"- machine: {host.line()}",
        f"- benchmarks run: {', '.join(ran) or 'none'}" + (f"; skipped: {', '.join(skipped)}" if skipped else ""),
    ]
    if not finished:
        head.append("- this session is still running (or was interrupted): the sections below are what ran so far")
    head.append("")
    return "\n".join(head + [section(r, host) for r in results])


def write_atomically(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


# ---- choosing what runs -------------------------------------------------------------------------

def by_name(name: str) -> Bench:
    stem = Path(name).stem
    for cand in (stem, f"bench_{stem}"):
        for b in BENCHES:
            if b.name == cand:
                return b
    raise SystemExit(f"write_performance: no benchmark {name!r}; the benchmarks: "
                     + ", ".join(b.name for b in BENCHES))


def chosen(only: Sequence[str] | None, with_realtime: bool) -> list[Bench]:
    """The benchmarks of this session: ``only`` (named ones, in their order, each once; an opt-in one
    named without ``--with-realtime`` is listed as skipped), else every one (opt-in ones with it)."""
    if only:
        picked = [by_name(n) for n in only]
        return [b for i, b in enumerate(picked) if b not in picked[:i]]
    return [b for b in BENCHES if not b.opt_in or with_realtime]


def extra_args(pairs: Sequence[Sequence[str]]) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for name, text in pairs:
        out.setdefault(by_name(name).name, []).extend(shlex.split(text))
    return out


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="short durations and cycle counts where a benchmark takes them")
    p.add_argument("--only", nargs="+", metavar="NAME", help="run only these benchmarks, in this order")
    p.add_argument("--with-realtime", action="store_true", help="also bench_realtime (root and a network namespace)")
    p.add_argument("--args", nargs=2, action="append", default=[], metavar=("NAME", "ARGS"),
                   help='extra arguments for one benchmark, e.g. --args bench_realtime "-i socketcan -c vcan0"')
    p.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT_S, metavar="S",
                   help=f"stop a benchmark after S seconds (default {DEFAULT_TIMEOUT_S:g})")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT, help="the document to write (default docs/performance.md)")
    p.add_argument("--list", action="store_true", help="list the benchmarks and their --quick arguments, run nothing")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.list:
        for b in BENCHES:
            flags = " ".join(b.quick) or "-"
            note = " (root)" if b.needs_root else ""
            note += " (only with --with-realtime)" if b.opt_in else ""
            print(f"{b.name:<24} quick: {flags}{note}")
        return 0
    benches = chosen(args.only, args.with_realtime)
    extras = extra_args(args.args)
    host = machine()
    shown_argv = list(sys.argv[1:] if argv is None else argv)
    results: list[Result] = []
    for bench in benches:
        results.append(run_bench(bench, args.quick, extras.get(bench.name, []), args.timeout, args.with_realtime))
        write_atomically(args.out, document(results, host, shown_argv, finished=False))
    write_atomically(args.out, document(results, host, shown_argv, finished=True))
    failed = [r.bench.name for r in results if r.timed_out or r.returncode not in (0, None)]
    print(f"write_performance: wrote {args.out}"
          + (f"; these failed or were stopped: {', '.join(failed)}" if failed else ""), file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
