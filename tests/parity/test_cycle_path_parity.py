"""The gateway's real-time loop (``Gateway.run``: its per-frame path with the sample timeout tested
inline and sensor frames stored by ID) against the reference frame loop that replay and the fuzzer
use (own-ID check, ``CycleAssembler.poll`` then ``feed`` for every frame, ``process`` for each sample):
one seeded stream of frames with faults in it (frames lost, repeated, late, bit-flipped, garbage,
SYNCs lost at the end) gives both the same commands on the bus, the same stats, frame error counts and
FAULT causes, and the same records; and the latency histogram counts as its numpy form did."""

from __future__ import annotations

import itertools
import math
import random
from pathlib import Path
from typing import Any

import can
import numpy as np

from drivers.codec import FrameDatabase
from drivers.frames import Sync
from gateway.config import load_gateway_config
from gateway.runtime.gateway import Gateway, State
from gateway.runtime.stats import LogHistogram

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
DB = FrameDatabase()
_ch = itertools.count()


def _stream(cycles: int, seed: int) -> list[can.Message]:
    """The virtual robot's own frames of ``cycles`` cycles (its plant at rest) at 1 ms, 10 us apart
    within a cycle, with faults put in."""
    from virtual_robot.config import load_robot_config
    from virtual_robot.faults import FaultInjector
    from virtual_robot.node import RobotNode

    rng = random.Random(seed)
    rc = load_robot_config(CONFIGS / "robot.yaml")
    robot_bus = can.Bus(interface="virtual", channel=f"cycle-parity-robot-{next(_ch)}")
    try:
        node = RobotNode(rc.description, robot_bus, DB, rc.bus.bus_layout, rc.node, FaultInjector([]), None)
        made = [node.cycle_messages(k, node.sample(k)[1]) for k in range(cycles)]
    finally:
        robot_bus.shutdown()
    sync_id = DB.frame_id(Sync)
    out: list[can.Message] = []
    for c, msgs in enumerate(made):
        if c == cycles - 100:  # near the end, SYNCs lost past max_sync_gap: rejected, persisting: FAULT
            continue
        t0 = 1000.0 + c * 1e-3
        for j, m in enumerate(msgs):
            cid, data = m.arbitration_id, bytes(m.data)
            sync = cid == sync_id
            r = rng.random()
            if not sync and r < 0.03:
                continue  # lost: the cycle closes by its timeout (or incomplete at the next SYNC)
            if not sync and r < 0.05:
                b = bytearray(data)  # a bit flip: the CRC catches it
                i = rng.randrange(len(b) * 8)
                b[i // 8] ^= 1 << (i % 8)
                data = bytes(b)
            elif not sync and r < 0.06:
                cid, data = rng.randrange(0x700, 0x800), bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 8)))
            out.append(can.Message(arbitration_id=cid, data=data, is_extended_id=False, timestamp=t0 + j * 1e-5))
            if not sync and rng.random() < 0.02:  # the same frame again: the second is rejected
                out.append(can.Message(arbitration_id=cid, data=data, is_extended_id=False,
                                       timestamp=t0 + j * 1e-5 + 5e-6))
        if rng.random() < 0.01:  # a frame of this cycle late, in the next one's slot
            late = out[-1]
            out.append(can.Message(arbitration_id=late.arbitration_id, data=late.data, is_extended_id=False,
                                   timestamp=t0 + 9e-4))
    return out


def _plain(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items() if "latency" not in k and "compute" not in k}
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    return v


def _run(frames: list[can.Message], reference: bool) -> dict[str, Any]:
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    ch = f"cycle-parity-{next(_ch)}"
    robot = can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)
    bus = can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)
    reader = can.Bus(interface="virtual", channel=ch)
    records: list[tuple[str, Any]] = []
    try:
        gw = Gateway(gc, bus, DB, publish=lambda name, rec: records.append((name, _plain(rec))), clock=lambda: 0.0)
        # every plan waited for (as replay does): a real-time gateway starts a move whose planner thread is not
        # done later, which would make the commands depend on the host's load, not on the frame path
        gw.core.plan_wait_s = None
        if reference:
            gw.hello()  # as run() starts
            for msg in frames:  # Gateway._run's per-frame path as main 0e1abab had it, in its order
                t = msg.timestamp
                samples = gw.assembler.poll(t)
                if msg.arbitration_id in gw.port.own_ids and not gw.port.recent_tx.seen(msg.arbitration_id, bytes(msg.data)):
                    gw.assembler.errors.foreign += 1
                    gw.port.second_master("frames with the gateway's own IDs that it did not send")
                samples += gw.assembler.feed(msg, t)
                if gw.assembler.sync_rejects_in_row == gw.cfg.safety.stale_cycles:
                    gw.supervisor.fault(f"{gw.assembler.sync_rejects_in_row} SYNCs in a row rejected, the last: "
                              f"{gw.assembler.last_sync_rejection}")
                alive = gw.assembler.last_rejected_alive
                if alive is not None:
                    gw.assembler.last_rejected_alive = None
                    if gw.state is State.FAULT:
                        gw.port.send(gw.port.cmd_type(alive, (0.0,) * gw.layout.joints, False))
                        gw.port.safe_alives.add(alive)
                for s in samples:
                    gw.process(s)
        else:
            for msg in frames:
                robot.send(msg)
            gw.run(lambda: bus.queue.qsize() == 0)
        sent = []
        while (m := reader.recv(0)) is not None:
            if m.arbitration_id in gw.port.own_ids:
                sent.append((m.arbitration_id, bytes(m.data)))
        summary = {k: v for k, v in gw.stats.summary().items() if "latency" not in k and "compute" not in k
                   and "cpu" not in k}
        return {"sent": sent, "stats": summary, "errors": dict(vars(gw.assembler.errors)), "state": gw.state.value,
                "causes": list(gw.supervisor.fault_causes), "records": records}
    finally:
        for b in (robot, bus, reader):
            b.shutdown()


def test_the_real_time_loop_and_the_reference_frame_loop_give_the_same_commands_stats_and_records() -> None:
    frames = _stream(1500, seed=11)
    new, ref = _run(frames, reference=False), _run(frames, reference=True)
    e = ref["errors"]
    # the stream exercised what the paths differ in: timeouts, repeats, CRC, unknown IDs, late frames
    assert e["bad_crc"] > 10 and e["repeated"] > 5 and e["unknown_id"] > 3 and e["missing"] > 10 and e["late"] > 0
    assert ref["stats"]["cycles"] > 1400 and ref["stats"]["commands_sent"] > 0
    assert new["errors"] == ref["errors"]
    assert new["stats"] == ref["stats"]
    assert (new["state"], new["causes"]) == (ref["state"], ref["causes"])
    assert new["sent"] == ref["sent"]
    assert len(new["records"]) == len(ref["records"]) and new["records"] == ref["records"]


def test_the_latency_histogram_counts_as_its_numpy_form_did() -> None:
    """LogHistogram counts in Python ints now: the same bins, n, max and percentiles as the numpy form."""
    rng = np.random.default_rng(5)
    values = np.concatenate([rng.lognormal(5.0, 1.0, 20_000), [0.0, 0.05, 0.1, 0.1000001, 1e9, 250.0]])
    h = LogHistogram()
    counts = np.zeros(LogHistogram.BINS + 1, dtype=np.int64)  # the numpy form's add, inline
    log_ratio = math.log(LogHistogram.RATIO)
    for v in values.tolist():
        h.add(v)
        i = min(int(math.log(v / LogHistogram.LO) / log_ratio), LogHistogram.BINS - 1) if v > LogHistogram.LO \
            else LogHistogram.BINS
        counts[i] += 1
    assert np.array_equal(h.counts, counts) and h.counts.dtype == np.int64
    assert h.n == len(values) and h.max == values.max()
    order = np.concatenate(([LogHistogram.BINS], np.arange(LogHistogram.BINS)))
    cum = np.cumsum(counts[order])
    for p in (1, 50, 90, 99, 99.9, 100):
        b = order[min(int(np.searchsorted(cum, p / 100.0 * len(values), side="left")), LogHistogram.BINS)]
        want = 0.0 if b == LogHistogram.BINS else min(LogHistogram.LO * LogHistogram.RATIO ** (b + 1), values.max())
        assert h.percentile(p) == want
