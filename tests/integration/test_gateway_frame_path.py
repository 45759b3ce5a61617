"""The gateway's send path on real python-can buses: the fast packer's bytes are the reference codec's,
and a Message object is reused only where the bus's send keeps nothing of it."""

from __future__ import annotations

import itertools
from pathlib import Path

import can
import numpy as np

from drivers.bus import send_keeps_nothing
from drivers.can_log import TappedBus
from drivers.codec import FrameDatabase
from drivers.frames import TorqueCommand
from gateway.config import load_gateway_config
from gateway.runtime.gateway import Gateway
from tests.keeping_bus import KeepingBus

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
DB = FrameDatabase()
_ch = itertools.count()


def _commands() -> list[tuple[int, tuple[float, float, float], bool]]:
    rng = np.random.default_rng(3)
    out = [(k, tuple(float(x) for x in rng.uniform(-300, 300, 3)), bool(k % 2)) for k in range(40)]
    out += [(40, (-0.0, 0.0, 0.125), True), (41, (2047.75, -2048.0, 0.1), False), (65535, (0.3, -0.3, 1e-9), True)]
    return out


def test_commands_go_out_as_the_reference_s_bytes_through_one_reused_message_on_a_virtual_bus() -> None:
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    ch = f"frame-path-{next(_ch)}"
    tx = can.Bus(interface="virtual", channel=ch)
    rx = can.Bus(interface="virtual", channel=ch)
    try:
        assert send_keeps_nothing(tx)  # python-can's VirtualBus deep-copies in send()
        gw = Gateway(gc, tx)
        n = gw.n
        for k, tau, enable in _commands():
            gw.port.send_command(k, np.array(tau[:n]), enable)
            msg = rx.recv(5.0)
            assert msg is not None
            cid, data = DB.encode(TorqueCommand(k % 16, tau[:n] + (0.0,) * (3 - n), enable))
            assert (msg.arbitration_id, bytes(msg.data), msg.dlc, msg.is_fd) == (cid, data, len(data), False)
            assert (cid, data) in gw.port.recent_tx  # its echo is known as ours
        assert list(gw.port.tx.reused) == [cid]  # one Message for the command ID, its data replaced per send
    finally:
        tx.shutdown()
        rx.shutdown()


def test_a_bus_that_keeps_what_it_is_sent_gets_a_fresh_message_each_time() -> None:
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    bus = KeepingBus()
    assert not send_keeps_nothing(bus)
    inner = can.Bus(interface="virtual", channel=f"frame-path-{next(_ch)}")
    try:
        assert not send_keeps_nothing(TappedBus(inner, None))  # type: ignore[arg-type]  (its log queue keeps it)
    finally:
        inner.shutdown()
    gw = Gateway(gc, bus)
    n = gw.n
    cmds = _commands()
    for k, tau, enable in cmds:
        gw.port.send_command(k, np.array(tau[:n]), enable)
    assert len({id(m) for m in bus.sent}) == len(cmds) and not gw.port.tx.reused
    for msg, (k, tau, enable) in zip(bus.sent, cmds):  # every kept Message still holds its own frame
        assert bytes(msg.data) == DB.encode(TorqueCommand(k % 16, tau[:n] + (0.0,) * (3 - n), enable))[1]
