"""The gateway's per-frame costs, warm, on the real-time bus (not a test; prints a table):
`python tests/benchmarks/bench_recv_path.py [--cycles N]` (needs root: it starts itself again in a
private network namespace for udp_multicast, as bench_realtime does).

The virtual robot's frames of N cycles are sent beforehand on one udp_multicast bus and read back on a
second one opened as the gateway opens it (its watched IDs as python-can filters); then the same
datagrams are read again piece by piece. CPU time of this thread per frame (``time.thread_time_ns``):

- python-can's whole ``recv()`` (the floor's echo pays it for every frame too), and the fast path's
  (drivers.fast_io: the same datagrams on a third bus opened the same way with bus.fast_io auto; the two
  are read in turn, twice, in this one run);
- the send of one frame: python-can's ``send(Message)``, the fast path's ``send(Message)`` and its
  ``send_frame(id, data, fd)`` (what the gateway's and the robot's send paths use);
- its parts: the socket's select + recvmsg with the timestamp, msgpack's unpack, ``can.Message(check=True)``,
  the software filter match;
- the gateway's own per-frame work after recv: ``CycleAssembler.feed`` (decode with CRC, assembly),
  the own-ID check, a stage mark (``perf_counter_ns``, what ELASTIC_HIL_STAGES=1 adds per boundary).

Warm figures (a tight loop): in the real loop each costs a few times more (cold caches after each wait).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from elastic_hil import realtime_run as namespaces  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cycles", type=int, default=2000)
    a = p.parse_args()
    if not namespaces.in_private_namespace():
        problem = namespaces.namespace_problem()
        if problem:
            raise SystemExit(namespaces.refusal_without_namespace(problem))
        cmd = namespaces.namespace_command([sys.executable, str(Path(__file__).resolve()), *sys.argv[1:]])
        raise SystemExit(subprocess.run(cmd).returncode)
    import can
    import msgpack

    import tests.benchmarks.bench_realtime as br
    from drivers.bus import bus_settings_from_mapping, open_bus
    from drivers.codec import FrameDatabase
    from gateway.runtime.assembler import CycleAssembler

    db = FrameDatabase()
    tmp = Path(tempfile.mkdtemp())
    r3, g3 = br.configs(tmp, namespaces.bus_block(None, None), 3, None)
    settings = bus_settings_from_mapping(yaml.safe_load(g3.read_text())["bus"])
    flat = [m for cycle in br.robot_frames(r3, a.cycles) for m in cycle]
    off = settings.with_overrides(fast_io="off")
    rx = open_bus(off, db.watched_by("GATEWAY", settings.bus_layout))
    rx_fast = open_bus(settings.with_overrides(fast_io="auto"), db.watched_by("GATEWAY", settings.bus_layout))
    tx = open_bus(off, [])
    tx_fast = open_bus(settings.with_overrides(fast_io="auto"), [])
    from drivers.fast_io import FastIOBus
    assert type(rx_fast) is FastIOBus and type(rx) is not FastIOBus, "the fast path did not open"

    def send_all() -> None:
        for m in flat:
            tx.send(m)
        time.sleep(0.1)  # all of them in the receive buffer (4 MiB)

    def per_frame(fn, items) -> tuple[float, list]:
        out = []
        t0 = time.thread_time_ns()
        for it in items:
            out.append(fn(it))
        return (time.thread_time_ns() - t0) / max(len(items), 1), out

    def drain_all(bus) -> None:
        while bus.recv(0.05) is not None:
            pass

    def whole_recv(bus) -> tuple[float, list]:
        # recv(0.0) ends at the first frame the filters refuse (BusABC.recv): read until a short wait is empty
        msgs = []
        t0 = time.thread_time_ns()
        while (m := bus.recv(0.002)) is not None:
            msgs.append(m)
        return (time.thread_time_ns() - t0) / max(len(msgs), 1), msgs

    def send_cost(fn) -> float:
        t0 = time.thread_time_ns()
        for m in flat:
            fn(m)
        ns = (time.thread_time_ns() - t0) / max(len(flat), 1)
        time.sleep(0.1)
        for bus in (rx, rx_fast):
            drain_all(bus)
        return ns

    try:
        recv_rounds = []
        for _ in range(2):  # python-can's and the fast path's recv of the same datagrams, in turn
            send_all()
            full, msgs = whole_recv(rx)
            fast, fast_msgs = whole_recv(rx_fast)
            recv_rounds.append((full, fast, len(msgs), len(fast_msgs)))
        same = [(m.arbitration_id, bytes(m.data)) for m in msgs] == [(m.arbitration_id, bytes(m.data)) for m in fast_msgs]
        pairs = [(m.arbitration_id, bytes(m.data), m.is_fd) for m in flat]
        send_rounds = []
        for _ in range(2):
            send_rounds.append((send_cost(tx.send), send_cost(tx_fast.send),
                                send_cost(lambda m: tx_fast.send_frame(m.arbitration_id, bytes(m.data), m.is_fd))))
        t0 = time.thread_time_ns()
        for cid, data, fd in pairs:
            tx_fast.send_frame(cid, data, fd)
        direct_ns = (time.thread_time_ns() - t0) / max(len(pairs), 1)
        time.sleep(0.1)
        for bus in (rx, rx_fast):
            drain_all(bus)
        send_all()
        raws = []
        t0 = time.thread_time_ns()
        while r := rx._multicast.recv(0.0):
            raws.append(r)
        socket_ns = (time.thread_time_ns() - t0) / max(len(raws), 1)
        unpack_ns, dicts = per_frame(lambda r: msgpack.unpackb(r[0], raw=False), raws)
        message_ns, made = per_frame(lambda d: can.Message(check=True, **d), dicts)
        filter_ns, _ = per_frame(rx._matches_filters, made)
        asm = CycleAssembler(db, settings.bus_layout, 3)
        feed_ns, _ = per_frame(lambda m: asm.feed(m, m.timestamp), msgs)
        own = frozenset(db.codecs_by_name[name].frame_id for name in db.sent_by("GATEWAY"))
        own_ns, _ = per_frame(lambda m: m.arbitration_id in own and bytes(m.data), msgs)
        mark_ns, _ = per_frame(lambda m: time.perf_counter_ns(), msgs)
    finally:
        for bus in (rx, rx_fast, tx, tx_fast):
            bus.shutdown()
    print(f"per-frame CPU, warm, udp_multicast in a private namespace, {len(msgs)} frames of {a.cycles} cycles "
          f"(3 joints, classical layout)")
    print("| step | ns per frame |")
    print("|---|---|")
    for i, (full_i, fast_i, n_i, nf_i) in enumerate(recv_rounds):
        print(f"| round {i + 1}: python-can recv() whole ({n_i} frames) | {full_i:.0f} |")
        print(f"| round {i + 1}: fast I/O recv() whole ({nf_i} frames) | {fast_i:.0f} |")
    print(f"| fast / python-can recv, per round | {', '.join(f'{f / p:.2f}' for p, f, _, _ in recv_rounds)} |")
    for i, (pc, fm, ff) in enumerate(send_rounds):
        print(f"| round {i + 1}: send: python-can send(Message) / fast send(Message) / fast send_frame "
              f"| {pc:.0f} / {fm:.0f} / {ff:.0f} |")
    print(f"| fast send_frame from (id, data, fd) tuples, no Message read | {direct_ns:.0f} |")
    print(f"| the same frames on both paths (id, data) | {same} |")
    for name, ns in (("python-can recv() whole", full), ("  socket select + recvmsg (timestamp)", socket_ns),
                     ("  msgpack unpack", unpack_ns), ("  can.Message(check=True)", message_ns),
                     ("  filter match (8 IDs)", filter_ns), ("gateway: CycleAssembler.feed (decode, CRC, assembly)",
                                                             feed_ns),
                     ("gateway: own-ID check", own_ns), ("gateway: one stage mark (perf_counter_ns)", mark_ns)):
        print(f"| {name} | {ns:.0f} |")
    print(f"frames per cycle: {len(msgs) / a.cycles:.2f} (the gateway also receives its own command and "
          f"heartbeat echoes, ~1.1 a cycle)")


if __name__ == "__main__":
    main()
