"""``elastic-hil run --realtime``: robot and gateway as two processes against the wall clock (1 kHz),
each with its real-time hygiene (``plumbing.rt_hygiene``), writing what a lock-step run writes.

The bus: a CAN bus when one is named (``-i socketcan -c vcan0`` on a Linux box with vcan), else
python-can's ``udp_multicast`` in a private network namespace that has only ``lo``: this module starts
the run again inside one (``unshare -n``, loopback up, the multicast group routed to lo), so no datagram
can leave the machine. Creating a namespace needs root (or CAP_SYS_ADMIN); without it the run is refused
with one message that says what to do.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any, Sequence

import yaml

from drivers.errors import BusConfigError
from drivers.bus import UDP_MULTICAST, UDP_MULTICAST_GROUP, namespace_interfaces, udp_multicast_refusal

# what a fresh namespace from `unshare -n` lacks: lo is down, has no multicast flag and no route for 239/8
NAMESPACE_SETUP = ("ip link set lo up && ip link set lo multicast on && "
                   "ip route add 239.0.0.0/8 dev lo")
START_TIMEOUT_S = 300.0  # both sides import numpy, Pinocchio, Zenoh and design gains before cycle 0
FINISH_GRACE_S = 30.0
UDP_RX_BUFFER_BYTES = 32 << 20  # a datagram books about 1 KiB of buffer: about 4 s of this contract's frames  # after the robot's last cycle the gateway ends its own; then it is stopped


def in_private_namespace() -> bool:
    """True where ``udp_multicast`` may open: this namespace has only ``lo``."""
    return udp_multicast_refusal(namespace_interfaces()) is None


def namespace_command(argv: Sequence[str]) -> list[str]:
    """``argv`` run in a new network namespace made ready for ``udp_multicast`` on lo."""
    return ["unshare", "--net", "--", "sh", "-c", f'{NAMESPACE_SETUP} && exec "$@"', "sh", *argv]


def namespace_problem() -> str | None:
    """Why this process cannot make a private network namespace here, or None where it can."""
    missing = [tool for tool in ("unshare", "ip") if shutil.which(tool) is None]
    if missing:
        return f"{' and '.join(missing)} not found (Debian: util-linux, iproute2)"
    probe = subprocess.run(["unshare", "--net", "--", "true"], capture_output=True, text=True)
    if probe.returncode != 0:
        why = probe.stderr.strip().splitlines()[-1:] or [f"exit status {probe.returncode}"]
        return f"unshare --net failed ({why[0]}): it needs root or CAP_SYS_ADMIN"
    return None


def refusal_without_namespace(problem: str) -> str:
    return (f"run --realtime: the two processes need a bus; without a CAN bus it is udp_multicast in a private "
            f"network namespace, and this process cannot make one: {problem}. Run it as root (sudo), or run "
            f"both sides on a CAN bus: elastic-hil run --realtime -i socketcan -c vcan0 (sudo modprobe vcan; "
            f"sudo ip link add dev vcan0 type vcan; sudo ip link set up vcan0)")




def bus_block(interface: str | None, channel: str | None) -> dict[str, Any]:
    """The bus both sides open: the named one, else udp_multicast on its group (private namespace)."""
    if interface is None:  # a receive buffer for seconds of datagrams: a stalled side catches up, loses none
        return {"interface": UDP_MULTICAST, "channel": UDP_MULTICAST_GROUP, "rx_buffer_bytes": UDP_RX_BUFFER_BYTES}
    return {"interface": interface, "channel": channel}


def run_realtime_processes(sc, out: Path, cycles: int, interface: str | None = None,
                           channel: str | None = None, gateway_args: list[str] | None = None) -> dict[str, Any]:
    """Robot and gateway as two real-time processes for ``cycles`` cycles; the gateway writes
    ``out/run.mcap`` (truth over Zenoh on loopback). Returns both sides' summary lines."""
    if (interface or UDP_MULTICAST) == UDP_MULTICAST and not in_private_namespace():  # -i udp_multicast here
        raise BusConfigError(udp_multicast_refusal(namespace_interfaces()) or "")
    sc = sc.with_bus(**bus_block(interface, channel))
    from elastic_hil.runs import _absolute, _free_port  # as the lock-step two-process run writes them

    port = _free_port()
    robot = _absolute(sc.robot_mapping, sc.robot_base)
    gateway = _absolute(sc.gateway_mapping, sc.gateway_base)
    robot.setdefault("node", {})["lockstep"] = False
    robot["zenoh"] = {"enabled": True, "prefix": "elastic-hil", "listen": [f"tcp/127.0.0.1:{port}"], "connect": []}
    gateway["zenoh"] = {"enabled": True, "prefix": "elastic-hil", "listen": [], "connect": [f"tcp/127.0.0.1:{port}"]}
    (out / "robot.yaml").write_text(yaml.safe_dump(robot))
    (out / "gateway.yaml").write_text(yaml.safe_dump(gateway))
    py = sys.executable
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    gw_log = open(out / "gateway.log", "w")
    rb_log = open(out / "robot.log", "w")
    try:
        gw = subprocess.Popen([py, "-m", "gateway", "--config", str(out / "gateway.yaml"), "--log",
                               str(out / "run.mcap"), "--cycles", str(cycles), "--idle-timeout", str(START_TIMEOUT_S)]
                              + list(gateway_args or []),
                              stdout=gw_log, stderr=subprocess.STDOUT, env=env)
        try:
            rb = subprocess.run([py, "-m", "virtual_robot", "--config", str(out / "robot.yaml"), "--cycles",
                                 str(cycles), "--wait-for-gateway", str(START_TIMEOUT_S)],
                                stdout=rb_log, stderr=subprocess.STDOUT, env=env,
                                timeout=START_TIMEOUT_S + cycles / 100.0 + 60)
            try:
                gw.wait(FINISH_GRACE_S)
            except subprocess.TimeoutExpired:
                gw.terminate()  # it finalizes its MCAP on SIGTERM
                gw.wait(FINISH_GRACE_S)
        finally:
            if gw.poll() is None:
                gw.kill()
                gw.wait()
    finally:
        gw_log.close()
        rb_log.close()
    rb_text, gw_text = (out / "robot.log").read_text(), (out / "gateway.log").read_text()
    (out / "processes.log").write_text(rb_text + gw_text)
    if rb.returncode != 0 or gw.returncode != 0:
        raise RuntimeError(f"real-time run failed (robot exit {rb.returncode}, gateway exit {gw.returncode}); see "
                           f"{out / 'processes.log'}")
    robot_log = [ln for ln in rb_text.splitlines() if ln.startswith("robot")][-6:]
    gateway_log = [ln for ln in gw_text.splitlines() if ln.startswith("gateway")][-6:]
    for line in robot_log[-1:] + gateway_log[-1:]:  # each side's account of its deadlines
        print(line, file=sys.stderr, flush=True)
    return {"clock": "realtime", "bus": bus_block(interface, channel), "robot_log": robot_log,
            "gateway_log": gateway_log}
