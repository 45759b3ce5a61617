"""The gateway's per-frame costs, warm, on the real-time bus (not a test; prints a table):
`python tests/benchmarks/bench_recv_path.py [--cycles N]` (needs root: it starts itself again in a
private network namespace for udp_multicast, as bench_realtime does).

The virtual robot's frames of N cycles are sent beforehand on one udp_multicast bus and read back on a
second one opened as the gateway opens it (its watched IDs as python-can filters); then the same
datagrams are read again piece by piece. CPU time of this thread per frame (``time.thread_time_ns``):

- python-can's whole ``recv()`` (the floor's echo pays it for every frame too);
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

from elastic_hil import realtime as namespaces  # noqa: E402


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
    from drivers.frames import FrameDatabase
    from gateway.assembler import CycleAssembler

    db = FrameDatabase()
    tmp = Path(tempfile.mkdtemp())
    r3, g3 = br.configs(tmp, namespaces.bus_block(None, None), 3, None)
    settings = bus_settings_from_mapping(yaml.safe_load(g3.read_text())["bus"])
    flat = [m for cycle in br.robot_frames(r3, a.cycles) for m in cycle]
    rx = open_bus(settings, db.watched_by("GATEWAY", settings.bus_layout))
    tx = open_bus(settings, [])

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

    try:
        send_all()
        t0 = time.thread_time_ns()
        msgs = []
        while (m := rx.recv(0.0)) is not None:
            msgs.append(m)
        full = (time.thread_time_ns() - t0) / max(len(msgs), 1)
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
        rx.shutdown()
        tx.shutdown()
    print(f"per-frame CPU, warm, udp_multicast in a private namespace, {len(msgs)} frames of {a.cycles} cycles "
          f"(3 joints, classical layout)")
    print("| step | ns per frame |")
    print("|---|---|")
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
