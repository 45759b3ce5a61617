"""Opening buses from configuration with python-can's conventions; bad config gets one clear message."""

from __future__ import annotations

import subprocess
import sys

import can
import pytest

from drivers.bus import BusSettings, bus_settings_from_mapping, open_bus, python_can_kwargs
from plumbing.validation import ConfigError
from drivers.errors import BusConfigError
from drivers.codec import FrameDatabase
from drivers.frames import Sync


def test_virtual_bus_carries_a_typed_frame_between_two_nodes(db: FrameDatabase) -> None:
    s = bus_settings_from_mapping({"interface": "virtual", "channel": "test-cfg"})
    with open_bus(s) as a, open_bus(s) as b:
        cid, data = db.encode(Sync(3, 4099))
        a.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
        msg = b.recv(1.0)
        assert msg is not None and bytes(msg.data) == data
        assert db.decode(msg.arbitration_id, msg.data) == Sync(3, 4099)


def test_unknown_key_is_named() -> None:
    with pytest.raises(ConfigError, match=r"bus: unknown key\(s\) \['bitrte'\]"):
        bus_settings_from_mapping({"bitrte": 500000})


def test_fd_layout_without_fd_is_refused() -> None:
    with pytest.raises(ConfigError, match="set fd: true"):
        bus_settings_from_mapping({"layout": "fd"})
    assert bus_settings_from_mapping({"fd": True}).layout == "fd"


def test_missing_keys_are_left_to_python_can_env_resolution() -> None:
    s = bus_settings_from_mapping({"interface": None, "channel": None})
    assert "interface" not in python_can_kwargs(s) and "channel" not in python_can_kwargs(s)
    code = ("import can; from drivers.bus import *; "
            "b = open_bus(bus_settings_from_mapping({'interface': None, 'channel': None})); "
            "print(type(b).__name__, b.channel_info); b.shutdown()")
    env = {"CAN_INTERFACE": "virtual", "CAN_CHANNEL": "from-env", "PATH": "/usr/bin:/bin"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert "VirtualBus" in out.stdout and "from-env" in out.stdout


def test_real_adapter_kwargs_carry_bitrates() -> None:
    s = BusSettings(interface="pcan", channel="PCAN_USBBUS1", fd=True, layout="fd")
    kw = python_can_kwargs(s)
    assert kw == {"interface": "pcan", "channel": "PCAN_USBBUS1", "bitrate": 1_000_000,
                  "data_bitrate": 2_000_000, "fd": True}


def test_unopenable_bus_is_one_clear_error() -> None:
    with pytest.raises(BusConfigError, match="interface='no_such_iface'"):
        open_bus(BusSettings(interface="no_such_iface", channel="x"))


@pytest.mark.parametrize("receive_all", [False, True])
def test_a_node_receives_only_the_contract_frames_meant_for_it(db: FrameDatabase, receive_all: bool) -> None:
    from drivers.schedule import CLASSICAL
    from drivers.frames import TorqueCommand
    s = BusSettings(interface="virtual", channel=f"test-filter-{receive_all}", receive_all=receive_all)
    with open_bus(s) as other, open_bus(s, db.received_by("GATEWAY", CLASSICAL)) as gateway:
        sync, cmd = db.encode(Sync(1, 1)), db.encode(TorqueCommand(1, (0.0, 0.0, 0.0), False))
        for cid, data in (cmd, (0x555, bytes(8)), sync):  # another gateway's command, foreign traffic, SYNC
            other.send(can.Message(arbitration_id=cid, data=data, is_extended_id=False))
        got = []
        while (m := gateway.recv(0.2)) is not None:
            got.append(m.arbitration_id)
    assert got == ([cmd[0], 0x555, sync[0]] if receive_all else [sync[0]])


def test_receive_ids_follow_the_dbc_senders(db: FrameDatabase) -> None:
    from drivers.errors import FrameError
    from drivers.schedule import CLASSICAL, FD
    assert db.received_by("GATEWAY", CLASSICAL) == (0x080, 0x0A0, 0x0A1, 0x0A2, 0x0A3, 0x0B0)
    assert db.received_by("ROBOT", CLASSICAL) == (0x090, 0x0B1)
    assert db.received_by("GATEWAY", FD) == (0x080, 0x0A8, 0x0B0) and db.received_by("ROBOT", FD) == (0x098, 0x0B1)
    with pytest.raises(FrameError, match="unknown bus node 'PLC'"):
        db.received_by("PLC", CLASSICAL)


def test_receive_keys_are_checked() -> None:
    with pytest.raises(ConfigError, match="receive_all: expected true or false"):
        bus_settings_from_mapping({"receive_all": "yes"})
    with pytest.raises(ConfigError, match="rx_buffer_bytes"):
        bus_settings_from_mapping({"rx_buffer_bytes": -1})
    assert bus_settings_from_mapping({"rx_buffer_bytes": 1 << 20}).rx_buffer_bytes == 1 << 20


def test_socketcan_error_frames_decode_to_the_controller_state() -> None:
    """linux/can/error.h: the classes in the ID, the controller status in data[1]."""
    from drivers.can_errors import ControllerState, decode_error_frame
    off = decode_error_frame(0x040, bytes(8))
    assert off.state is ControllerState.BUS_OFF and off.classes == ("bus_off",)
    passive = decode_error_frame(0x004 | 0x020, bytes([0, 0x20, 0, 0, 0, 0, 0x80, 0x7F]))  # TX passive, no ACK
    assert passive.state is ControllerState.ERROR_PASSIVE and passive.classes == ("controller", "no_ack")
    warning = decode_error_frame(0x004, bytes([0, 0x04 | 0x01, 0, 0, 0, 0, 0, 0]))
    assert warning.state is ControllerState.ERROR_WARNING and warning.rx_overflow
    assert decode_error_frame(0x100, bytes(8)).state is ControllerState.ERROR_ACTIVE  # restarted
    assert decode_error_frame(0x008, bytes(8)).state is None  # a protocol error alone reports no state
