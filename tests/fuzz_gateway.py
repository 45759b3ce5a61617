"""A seeded fuzzer of the gateway's inputs (CAN frames and Zenoh request payloads), shared by
tests/safety/test_fuzz_safety.py (1e5 frames) and tests/benchmarks/bench_fuzz.py (1e6 frames, 1e5 requests).

The gateway runs its real cycle (assembler -> observer -> controller -> limits -> python-can virtual
bus) as replay drives it; a second real bus on the channel reads every command back. Invariants:
no exception escapes, every bad frame and request is counted or refused, no command exceeds the
torque limit or (into an ACTIVE cycle) the rate limit, and no command is enabled unless ACTIVE."""

from __future__ import annotations

import json
import random
from dataclasses import dataclass, field, replace
from pathlib import Path

import can
import numpy as np

from drivers.bus import open_bus
from drivers.errors import FrameError
from drivers.frames import ALIVE_MODULO, Accel, JointTorque, MotorPosition, Sync
from drivers.codec import FrameDatabase
from gateway.config import load_gateway_config
from gateway.runtime.requests import from_key, parse_payload
from gateway.runtime.gateway import Gateway, State

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
KEYS = ("mode", "setpoint", "gains", "torque", "bogus")
ATOMS = ["NaN", "Infinity", "-Infinity", "1e309", "1", "1.9", "true", "null", '"1"', "-5", "0", "1e5", "[]", "{}"]


UNCOUNTED: list[can.Message] = []  # bad frames no counter saw (for a failing run's report)


@dataclass
class FuzzResult:
    frames: int = 0
    bad_frames: int = 0
    bad_uncounted: int = 0
    requests: int = 0
    requests_refused: int = 0
    commands: int = 0
    limit_violations: int = 0
    rate_violations: int = 0
    enabled_not_active: int = 0
    exceptions: list[str] = field(default_factory=list)


def _payload(rng: random.Random) -> bytes:
    r = rng.random()
    if r < 0.1:
        return bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 40)))
    if r < 0.15:
        return b"[" * rng.randint(5, 3000)
    key = rng.choice(["mode", "tau_m", "joint", "amplitude_deg", "duration_s", "kp", "kd", "k_rows", "client"])
    vals = [rng.choice(ATOMS) for _ in range(rng.randint(0, 4))]
    value = rng.choice([vals[0] if vals else "0", "[" + ",".join(vals) + "]",
                        '"' + rng.choice(["arm", "disarm", "estop", "reset", "fly"]) + '"'])
    return ("{" + f'"{key}": {value}' + "}").encode()


def fuzz(n_frames: int, n_requests: int, seed: int = 0, channel: str = "fuzz") -> tuple[FuzzResult, Gateway]:
    rng = random.Random(seed)
    db = FrameDatabase()
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    # closed by completion or the next SYNC; a lost SYNC (+2, +3) is accepted and flagged
    gc = replace(gc, safety=replace(gc.safety, sample_timeout_s=10.0, max_sync_gap=3))
    bus = open_bus(replace(gc.bus, channel=channel))
    reader = open_bus(replace(gc.bus, channel=channel))
    gw = Gateway(gc, bus, db, lockstep=True, clock=lambda: 0.0)
    res = FuzzResult()
    limit = np.asarray(gw.supervisor.torque_limit_nm)
    rate = gc.safety.torque_rate_limit_nm_per_cycle
    theta = tuple(float(x) for x in gc.nominal.q_initial_rad[:3])
    last_tau = np.zeros(3)
    state_of: dict[int, str] = {}
    requests_per_cycle = n_requests * 4.0 / max(n_frames, 1)
    owed = 0.0
    ids = sorted(db.codecs_by_id)
    k = 0
    t = 0.0

    def feed(msg: can.Message, bad: bool) -> None:
        nonlocal t
        t += 1e-4
        before = gw.assembler.errors.total()
        try:
            if msg.arbitration_id in gw.port.own_ids and (msg.arbitration_id, bytes(msg.data)) not in gw.port.recent_tx:
                gw.assembler.errors.foreign += 1
                gw.port.second_master("fuzzed frame with the gateway's ID")
            for s in gw.assembler.poll(t) + gw.assembler.feed(msg, t):
                gw.process(s)
                state_of[s.cycle % ALIVE_MODULO] = gw.state.value
        except Exception as exc:  # an escape is a failure: recorded, the run goes on
            res.exceptions.append(repr(exc))
        res.frames += 1
        if bad:
            res.bad_frames += 1
            if gw.assembler.errors.total() == before:
                res.bad_uncounted += 1
                UNCOUNTED.append(msg)

    def drain() -> None:
        nonlocal last_tau
        while (m := reader.recv(0)) is not None:
            if m.arbitration_id != gw.db.frame_id(gw.port.cmd_type):
                continue
            cmd = db.decode(m.arbitration_id, bytes(m.data))
            tau = np.asarray(cmd.tau_m_nm[:3])
            res.commands += 1
            res.limit_violations += int(np.any(np.abs(tau) > limit + 0.25))
            active = state_of.get(cmd.alive) == State.ACTIVE.value
            res.enabled_not_active += int(cmd.enable and not active)
            if cmd.enable and np.any(np.abs(tau - last_tau) > rate + 0.5):  # 0.25 N m quantization each side
                res.rate_violations += 1
            last_tau = tau if cmd.enable else np.zeros(3)

    while res.frames < n_frames:
        a = k % ALIVE_MODULO
        tau_j = tuple(rng.uniform(-400, 400) for _ in range(3))
        fresh = gw.port.sent_cycle == k - 1 if rng.random() > 0.001 else rng.random() < 0.5  # the truth, seldom forged
        frames = [Sync(a, k % 65536, rng.random() < 0.9, fresh), MotorPosition(a, theta),
                  JointTorque(a, tau_j), Accel(a, (0.0, 0.0, 9.81))]
        for f in frames:
            cid, data = db.encode(f)
            msg = can.Message(arbitration_id=cid, data=data, is_extended_id=False)
            bad = False
            r = rng.random()
            if r < 0.04:  # garbage bytes on a known or unknown ID
                msg = can.Message(arbitration_id=rng.choice(ids + [rng.randrange(0x800)]), is_extended_id=False,
                                  data=bytes(rng.getrandbits(8) for _ in range(rng.randint(0, 8))))
                try:
                    db.decode(msg.arbitration_id, bytes(msg.data))
                    bad = msg.arbitration_id in gw.port.own_ids
                except FrameError:
                    bad = True
            elif r < 0.06:  # a bit flip: the CRC catches it
                b = bytearray(data)
                i = rng.randrange(len(b) * 8)
                b[i // 8] ^= 1 << (i % 8)
                msg.data = b
                bad = True
            elif r < 0.07:
                msg.is_remote_frame = rng.random() < 0.5
                msg.is_extended_id = not msg.is_remote_frame
                bad = True
            elif r < 0.08 and isinstance(f, Sync):  # after the true SYNC, a duplicate or a forged counter
                feed(msg, False)
                cid, data = db.encode(Sync(a, (k + rng.choice([0, -1, 100, 32768])) % 65536))
                msg = can.Message(arbitration_id=cid, data=data, is_extended_id=False)
                bad = True
            elif r < 0.085:
                continue  # dropped
            feed(msg, bad)
        if rng.random() < 0.003:  # a second master's command
            cid, data = db.encode(gw.port.cmd_type(a, (1400.0, 1400.0, 1400.0), True))
            feed(can.Message(arbitration_id=cid, data=data, is_extended_id=False), True)
        if k % 500 == 250:  # an operator re-arms now and then, so ACTIVE cycles are fuzzed too
            gw.request("reset")
            gw.request("arm")
        owed += requests_per_cycle
        while owed >= 1.0 and res.requests < n_requests:
            owed -= 1.0
            if True:
                key = rng.choice(KEYS)
                payload, why = parse_payload(_payload(rng))
                if not why:
                    req, why = from_key(key, payload, gw.n)
                res.requests += 1
                if why:
                    res.requests_refused += 1
                    gw.request("refused", {"key": key, "reason": why})
                else:
                    gw.request(req.kind, req.payload)
        drain()
        k += 1
    drain()
    bus.shutdown()
    reader.shutdown()
    return res, gw
