"""Benchmark (prints figures, not pass/fail): the cycle thread's sink hand-off, one cycle's records to a
real MCAP log (writer process) and a real Zenoh publisher (loopback), two ways in one process:

- dicts on the cycle (main 0297ae9's ``Gateway._emit``, copied here): four dicts from numpy slices,
  each handed to the MCAP log and to Zenoh (eight hand-offs);
- one tuple (``Gateway._emit`` now, gateway.sinks.records): the sinks' threads make the dicts.

Each timed call runs with the cycle gate closed (the sinks wait, as during a real cycle); between
batches the gate opens and the sinks drain. Figures: the cycle thread's wall time per call (min and
p50 over the calls), and the sinks' CPU per cycle (the process's CPU less the cycle thread's, over
the run, drains included).

    .venv/bin/python tests/benchmarks/bench_sink_handoff.py [--cycles N]

``--periodic``: instead, the cycle gate as a real cycle holds it, at 1 kHz for N cycles (the one-tuple
hand-off only): per period the gate closes (a SYNC), the cycle thread waits for four frames (a sleep of
GAP_S each, the GIL released, as in recv) with WORK_S of work after each (a spin, the GIL held), hands
the cycle's records off, opens the gate and sleeps to the next period. Figures: the hand-off's wall
time (p50, p99), the cycle's lateness (the open part's wall time past its nominal 4 x (GAP_S + WORK_S),
p50 and p99: what held-off workers that wake and ask for the GIL cost it), and the sinks' CPU per cycle.
Compare two trees (plumbing/sink_worker.py's gate) by running it in each, interleaved.
"""

from __future__ import annotations

import argparse
import socket
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import can
import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from plumbing.cycle_gate import CYCLE_GATE  # noqa: E402
from plumbing.zenoh_session import ZenohSettings  # noqa: E402
from gateway.config import load_gateway_config  # noqa: E402
from gateway.sinks.mcap_client import McapLog  # noqa: E402
from gateway.runtime.gateway import Gateway  # noqa: E402
from gateway.sinks.zenoh_sink import GatewayZenoh  # noqa: E402

BATCH = 50
GAP_S, WORK_S = 50e-6, 30e-6  # --periodic: the wait for each of a cycle's 4 frames, the work after it


def emit_dicts(gw: Gateway, k, s, theta, tau_j, acc, res, tau, latency, compute) -> None:
    """main 0297ae9's Gateway._emit: the four dicts built on the cycle thread."""
    n = gw.n
    xi = res.estimate.xi
    sig = res.estimate.sigma_min
    recs = {
        "measurement": {"cycle": k, "theta": theta, "tau_j": tau_j if tau_j is not None else np.zeros(n),
                        "acc": acc if acc is not None else np.zeros(3), "flags": int(s.flags)},
        "estimate": {"cycle": k, "theta": xi[:n], "q": xi[n:2 * n], "dtheta": xi[2 * n:3 * n], "dq": xi[3 * n:],
                     "ddq": res.estimate.ddq, "sigma_min": sig if np.isfinite(sig) else -1.0,
                     "acc_flagged": res.acc_flagged},
        "command": {"cycle": k, "tau_m": tau, "q_d": res.q_d, "mode": gw.state.value,
                    "controller": gw.cfg.controller.kind, "tau_applied": gw._applied_prev},
        "diagnostics": {"cycle": k, "latency_us": latency, "compute_us": compute, "overruns": gw.stats.overruns,
                        "frame_errors": gw.assembler.errors.total(), "state": gw.state.value},
    }
    t = gw._t_ns()
    for name, rec in recs.items():
        gw.mcap.log(f"/{name}", t, rec)
        gw.publish(name, rec)


def emit_tuple(gw: Gateway, k, s, theta, tau_j, acc, *rest) -> None:
    gw._emit(k, s, (theta, tau_j, acc), *rest)


def measure(gw: Gateway, emit, cycles: int, args_of) -> tuple[float, float, float]:
    times = np.empty(cycles)
    cpu0, th0 = time.process_time_ns(), time.thread_time_ns()
    for b in range(0, cycles, BATCH):
        CYCLE_GATE.busy = True
        for k in range(b, min(b + BATCH, cycles)):
            a = args_of(k)
            t0 = time.perf_counter_ns()
            emit(gw, *a)
            times[k] = time.perf_counter_ns() - t0
        getattr(CYCLE_GATE, "open", None) and CYCLE_GATE.open()  # wakes held-off workers where the gate can
        CYCLE_GATE.busy = False
        time.sleep(0.02)  # the sinks drain, as in the idle part of a period
    time.sleep(0.2)
    sinks_cpu = (time.process_time_ns() - cpu0) - (time.thread_time_ns() - th0)
    return float(times.min() / 1e3), float(np.median(times) / 1e3), sinks_cpu / 1e3 / cycles


def measure_periodic(gw: Gateway, cycles: int, args_of) -> tuple[float, float, float, float, float]:
    """(hand-off p50, p99, lateness p50, p99 in us, sinks' CPU us per cycle) over ``cycles`` 1 ms periods."""
    from gateway.runtime.gateway import GIL_SWITCH_INTERVAL_S

    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)  # as Gateway.run sets it
    # as the cycle opens it (a tree whose gate has no open(): the plain flag its workers poll)
    open_gate = getattr(CYCLE_GATE, "open", None) or (lambda: setattr(CYCLE_GATE, "busy", False))
    handoff, late = np.empty(cycles), np.empty(cycles)
    args = [args_of(k) for k in range(cycles)]  # made before: the period holds only the gate's pattern
    nominal_ns = 4 * (GAP_S + WORK_S) * 1e9
    time.sleep(0.2)
    cpu0, th0 = time.process_time_ns(), time.thread_time_ns()
    t_next = time.perf_counter()
    for k in range(cycles):
        CYCLE_GATE.busy = True
        t_open = time.perf_counter_ns()
        for _ in range(4):
            time.sleep(GAP_S)
            t_end = time.perf_counter_ns() + WORK_S * 1e9
            while time.perf_counter_ns() < t_end:
                pass
        late[k] = time.perf_counter_ns() - t_open - nominal_ns
        t0 = time.perf_counter_ns()
        emit_tuple(gw, *args[k])
        handoff[k] = time.perf_counter_ns() - t0
        open_gate()
        t_next += 1e-3
        left = t_next - time.perf_counter()
        if left > 0:
            time.sleep(left)
    time.sleep(0.2)
    sinks_cpu = (time.process_time_ns() - cpu0) - (time.thread_time_ns() - th0)
    h, lt = np.percentile(handoff, [50, 99]) / 1e3, np.percentile(late, [50, 99]) / 1e3
    return float(h[0]), float(h[1]), float(lt[0]), float(lt[1]), sinks_cpu / 1e3 / cycles


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=4000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--periodic", action="store_true", help="the gate as a real 1 kHz cycle holds it (see above)")
    a = ap.parse_args()
    gc = load_gateway_config(ROOT / "configs" / "gateway.yaml")
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    zen = GatewayZenoh(ZenohSettings(listen=(f"tcp/127.0.0.1:{port}",)), "bench", gc.nominal.n)
    with tempfile.TemporaryDirectory() as tmp:
        mcap = McapLog(Path(tmp) / "h.mcap")
        bus = can.Bus(interface="virtual", channel="sink-handoff-bench")
        gw = Gateway(gc, bus, mcap=mcap, publish=zen.publish)
        n = gw.n
        theta, tau_j, acc = np.zeros(n), np.zeros(n), np.zeros(3)
        s = SimpleNamespace(flags=0)

        def args_of(k: int):  # each cycle its own arrays, as the real cycle makes them
            res = gw.core.step(k, theta.copy(), tau_j.copy(), acc.copy(), tau_applied_prev=np.zeros(n))
            return (k, s, theta.copy(), tau_j.copy(), acc.copy(), res, np.zeros(n), 250.0, 200.0)
        rows = []
        if a.periodic:
            fig = [measure_periodic(gw, a.cycles, args_of) for _ in range(a.rounds)]
            gw.bus.shutdown()
            mcap.close()
            zen.close()
            print(f"sink hand-off, MCAP log + Zenoh (loopback), periodic gate: {a.cycles} cycles of 1 ms per round")
            print("| round | hand-off p50 us | p99 us | cycle lateness p50 us | p99 us | sinks' CPU us per cycle |")
            print("|---|---|---|---|---|---|")
            for r, (h50, h99, l50, l99, cpu) in enumerate(fig):
                print(f"| {r} | {h50:.2f} | {h99:.2f} | {l50:.1f} | {l99:.1f} | {cpu:.1f} |")
            return
        for r in range(a.rounds):  # interleaved: one way, then the other, each round
            for name, emit in (("dicts on the cycle (0297ae9)", emit_dicts), ("one tuple (now)", emit_tuple)):
                rows.append((r, name, *measure(gw, emit, a.cycles, args_of)))
        gw.bus.shutdown()
        mcap.close()
    zen.close()
    print(f"sink hand-off per cycle, MCAP log + Zenoh (loopback), {gc.nominal.n} joints, {a.cycles} cycles per "
          f"round, gate closed while timed; the cycle thread's wall time and the sink threads' CPU")
    print("| round | hand-off | min us | p50 us | sinks' CPU us per cycle |")
    print("|---|---|---|---|---|")
    for r, name, mn, p50, cpu in rows:
        print(f"| {r} | {name} | {mn:.2f} | {p50:.2f} | {cpu:.1f} |")


if __name__ == "__main__":
    main()
