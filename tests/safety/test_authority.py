"""Command authority: Zenoh's own access control and authentication decide who may talk to the
gateway; gateway.runtime.authority decides which one of those commands (one controlling client at a time)."""

from __future__ import annotations

import copy
import itertools
import json
import socket
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml

from plumbing.validation import ConfigError
from plumbing.zenoh_session import open_session, zenoh_settings_from_mapping
from elastic_hil.app import run_in_process
from gateway.runtime.authority import ControlAuthority
from gateway.config import AuthoritySettings, load_gateway_config
from gateway.runtime.gateway import State
from tests.integration.test_gateway_runtime import _read
from virtual_robot.config import load_robot_config

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
_ch = itertools.count()


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---- the holder logic, pure ----------------------------------------------------------------------

def test_a_client_takes_control_by_arming_and_others_are_refused_naming_both() -> None:
    a = ControlAuthority(lease_cycles=100)
    v = a.decide("arm", {"client": "alice"}, 10)
    assert v.payload == {} and v.events == [("control_taken", {"client": "alice", "lease_cycles": 100})]
    for kind, payload in (("arm", {"client": "bob"}), ("torque", {"tau_m": [1, 2, 3], "client": "bob"}),
                          ("setpoint", {"joint": 1}), ("gains", {"kp": [1, 2, 3], "client": "bob"})):
        v = a.decide(kind, payload, 20)
        assert v.payload is None
        [(kind_, ev)] = v.events
        assert kind_ == "control_refused" and ev["holder"] == "alice" and ev["request"] == kind
        assert "alice" in ev["reason"] and ("bob" in ev["reason"] or "without an id" in ev["reason"])
    # the holder's own requests go on, without the id the cycle has no use for
    assert a.decide("torque", {"tau_m": [1, 2, 3], "client": "alice"}, 30).payload == {"tau_m": [1, 2, 3]}
    # stopping is never a privilege
    assert a.decide("estop", {}, 31).payload == {} and a.decide("disarm", {}, 31).payload == {}


def test_control_ends_on_release_or_when_the_lease_lapses() -> None:
    a = ControlAuthority(lease_cycles=50)
    a.decide("arm", {"client": "alice"}, 0)
    assert a.decide("release", {"client": "bob"}, 5).payload is None and a.holder == "alice"  # not bob's to release
    assert a.decide("release", {"client": "alice"}, 5).events == [("control_released", {"client": "alice"})]
    assert a.holder is None
    a.decide("arm", {"client": "bob"}, 10)
    a.decide("heartbeat", {"client": "bob"}, 60)  # renews: 50 cycles from 60
    assert a.expire(110) == [] and a.holder == "bob"
    [(kind, ev)] = a.expire(111)
    assert kind == "control_lapsed" and ev["client"] == "bob" and a.holder is None
    assert a.decide("arm", {"client": "alice"}, 112).events[0][0] == "control_taken"


def test_required_authority_refuses_requests_of_a_client_without_control() -> None:
    a = ControlAuthority(lease_cycles=50, required=True)
    assert a.decide("arm", {}, 0).payload is None
    assert a.decide("torque", {"tau_m": [0, 0, 0], "client": "x"}, 0).payload is None
    for bad in (5, "", "x" * 65, ["a"]):
        [(kind, ev)] = a.decide("arm", {"client": bad}, 0).events
        assert kind == "control_refused" and "client id" in ev["reason"]
    assert a.decide("arm", {"client": "x"}, 1).payload == {}
    assert a.status(11) == {"holder": "x", "lease_cycles": 50, "lease_left_cycles": 40, "required": True}


# ---- in the cycle -------------------------------------------------------------------------------

def test_torque_from_a_client_without_control_never_reaches_the_robot(tmp_path) -> None:
    rc = load_robot_config(CONFIGS / "robot.yaml")
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    gc = replace(gc, controller=replace(gc.controller, kind="external"), safety=replace(gc.safety, auto_arm=False),
                 authority=AuthoritySettings(lease_s=0.05))
    applied: dict[int, np.ndarray] = {}
    status: dict[int, dict] = {}

    def clients(k, robot, gateway, stop) -> None:
        applied[k] = robot.plant.tau_m_applied.copy()
        if k == 10:
            gateway.request("arm", {"client": "alice"})
        if 20 <= k < 100 and k % 2 == 0:
            gateway.request("torque", {"tau_m": [30.0, 0.0, 0.0], "client": "alice"})
            gateway.request("torque", {"tau_m": [-900.0, -900.0, -900.0], "client": "mallory"})
        if k == 60:
            status[k] = gateway.status()
        if k == 100:
            gateway.request("torque", {"tau_m": [-900.0, 0.0, 0.0], "client": "mallory"})  # still alice's lease
        # alice falls silent at 98: her 50-cycle lease lapses; mallory may then take control
        if k == 200:
            gateway.request("arm", {"client": "mallory"})

    run = run_in_process(rc, gc, 230, tmp_path / "a.mcap", channel=f"auth-{next(_ch)}", robot_hook=clients)
    events = _read(tmp_path / "a.mcap")["/events"]
    refused = [e for e in events if e["kind"] == "control_refused"]
    assert len(refused) == 41 and all(e["payload"]["holder"] == "alice" and e["payload"]["client"] == "mallory"
                                      for e in refused)
    # the robot applied alice's torque and never one of mallory's
    assert all(np.all(t >= -1e-9) for t in applied.values())
    assert max(t[0] for t in applied.values()) == pytest.approx(30.0)
    assert status[60]["control"]["holder"] == "alice"
    lapsed = [e for e in events if e["kind"] == "control_lapsed"]
    taken = [e["payload"]["client"] for e in events if e["kind"] == "control_taken"]
    assert len(lapsed) == 1 and lapsed[0]["payload"]["client"] == "alice" and taken == ["alice", "mallory"]
    assert run.gateway.authority.holder == "mallory"


# ---- Zenoh access control and user/password, from the shipped example -----------------------------

def _secure_block(tmp_path: Path, port: int) -> dict:
    block = copy.deepcopy(yaml.safe_load((CONFIGS / "zenoh-secure.yaml").read_text())["zenoh"])
    users = tmp_path / "users.txt"
    users.write_text("operator:op-secret\nviewer:viewer-secret\n")  # made here, never shipped
    block["auth"]["usrpwd"].update(password="gw-secret", dictionary_file=str(users))
    block["listen"] = [f"tcp/127.0.0.1:{port}"]
    return block


def test_shipped_secure_zenoh_block_is_valid_and_zenoh_checks_its_sections(tmp_path) -> None:
    s = zenoh_settings_from_mapping(_secure_block(tmp_path, 7448))
    assert s.access_control["default_permission"] == "deny" and "password" not in repr(s)
    bad = _secure_block(tmp_path, 7448)
    bad["access_control"]["rules"][0]["messages"] = ["putt"]
    with pytest.raises(ConfigError, match=r"zenoh\.access_control: unknown variant `putt`"):
        zenoh_settings_from_mapping(bad)
    with pytest.raises(ConfigError, match=r"zenoh\.tls: unknown field `nope`"):
        zenoh_settings_from_mapping({"tls": {"nope": 1}})
    with pytest.raises(ConfigError, match=r"zenoh\.auth: expected a mapping"):
        zenoh_settings_from_mapping({"auth": "operator:secret"})


def test_router_config_listens_on_loopback_only() -> None:
    import zenoh

    c = zenoh.Config.from_file(str(CONFIGS / "zenoh-router.json5"))  # as zenohd reads it
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False


def test_only_an_authenticated_operator_can_arm_or_command_torque(tmp_path) -> None:
    """A client without credentials is not let in; one with credentials that the ACL does not name
    (viewer) gets through to the streams but its arm and torque never reach the gateway; the
    operator's do. The gateway's state and the robot's applied torque are the proof."""
    port = _free_port()
    rc = load_robot_config(CONFIGS / "robot.yaml")
    rc = replace(rc, node=replace(rc.node, lockstep_timeout_s=1.0))
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    gc = replace(gc, controller=replace(gc.controller, kind="external"), safety=replace(gc.safety, auto_arm=False, external_timeout_cycles=1000),
                 zenoh=zenoh_settings_from_mapping(_secure_block(tmp_path, port)))
    connect = [f"tcp/127.0.0.1:{port}"]
    creds = {"anonymous": None, "viewer": ("viewer", "viewer-secret"), "operator": ("operator", "op-secret")}
    sessions: dict[str, object] = {}
    applied: dict[int, np.ndarray] = {}
    states: dict[int, str] = {}
    seen: dict[str, int] = {}
    key = "elastic-hil/kr15_2/gateway/cmd"

    def send(who: str, tau0: float) -> None:
        s = sessions[who]
        s.put(f"{key}/mode", json.dumps({"mode": "arm", "client": who}))
        for _ in range(3):
            s.put(f"{key}/torque", json.dumps({"tau_m": [tau0, 0.0, 0.0], "client": who}))

    def clients(k, robot, gateway, stop) -> None:
        applied[k] = robot.plant.tau_m_applied.copy()
        states[k] = gateway.state.value
        if k == 0:  # INACTIVE: the robot may wait here while the sessions connect
            for who, c in creds.items():
                block = {"connect": connect}
                if c is not None:
                    block["auth"] = {"usrpwd": {"user": c[0], "password": c[1]}}
                sessions[who] = open_session(zenoh_settings_from_mapping(block))
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and not all(
                    list(sessions[w].info.peers_zid()) for w in ("viewer", "operator")):
                time.sleep(0.05)
            seen.update({w: len(list(s.info.peers_zid())) for w, s in sessions.items()})
        if k in (30, 60):  # the two that must not command; any of theirs that got in would show by 200
            send("anonymous" if k == 30 else "viewer", -500.0)
            time.sleep(0.3)
        if k == 200:
            send("operator", 40.0)
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and len(gateway.requests) < 4:
                time.sleep(0.01)  # the robot waits for the operator's requests, not a guess at Zenoh's speed

    try:
        run = run_in_process(rc, gc, 300, tmp_path / "z.mcap", channel=f"auth-{next(_ch)}", zenoh=True,
                             robot_hook=clients)
    finally:
        for s in sessions.values():
            s.close()
    assert seen == {"anonymous": 0, "viewer": 1, "operator": 1}  # no credentials: no session with the gateway
    assert all(states[k] == "INACTIVE" for k in range(200)) and all(np.all(applied[k] == 0) for k in range(201))
    events = _read(tmp_path / "z.mcap")["/events"]
    assert not any(w in json.dumps(e) for e in events for w in ("anonymous", "viewer", "-500"))
    assert [e["payload"]["client"] for e in events if e["kind"] == "control_taken"] == ["operator"]
    assert run.gateway.state is State.ACTIVE and states[299] == "ACTIVE"
    assert applied[299][0] == pytest.approx(40.0) and min(t[0] for t in applied.values()) >= 0.0


def _openssl_certificates(d: Path) -> None:
    """A CA and three certificates signed by it (CN gateway, operator, viewer), made here with the
    openssl command line; valid for localhost and 127.0.0.1."""
    import subprocess

    def run(*args: str) -> None:
        subprocess.run(["openssl", *args], cwd=d, check=True, capture_output=True)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=elastic-hil test CA")
    for name in ("gateway", "operator", "viewer"):
        (d / f"{name}.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
                                       "extendedKeyUsage=serverAuth,clientAuth\n")
        run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr",
            "-subj", f"/CN={name}")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "2", "-extfile", f"{name}.ext")


@pytest.mark.skipif(__import__("shutil").which("openssl") is None, reason="needs the openssl command line")
def test_over_mutual_tls_only_the_operator_certificate_reaches_the_gateway(tmp_path) -> None:
    """The shipped ACL with its subject named by certificate (cert_common_names) on a tls/ link with
    enable_mtls: a client without a certificate is not let in, the viewer's requests never reach the
    gateway's request queue, the operator's do."""
    from drivers.bus import open_bus
    from drivers.codec import FrameDatabase
    from gateway.runtime.gateway import Gateway
    from gateway.sinks.zenoh_sink import GatewayZenoh

    _openssl_certificates(tmp_path)
    port = _free_port()
    block = _secure_block(tmp_path, port)
    block.pop("auth")
    block["tls"] = {"root_ca_certificate": str(tmp_path / "ca.pem"), "enable_mtls": True,
                    "listen_certificate": str(tmp_path / "gateway.pem"),
                    "listen_private_key": str(tmp_path / "gateway.key")}
    block["access_control"]["subjects"][0] = {"id": "operators", "cert_common_names": ["operator"]}
    block["listen"] = [f"tls/127.0.0.1:{port}"]
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    gc = replace(gc, zenoh=zenoh_settings_from_mapping(block), bus=replace(gc.bus, channel=f"auth-{next(_ch)}"))
    bus = open_bus(gc.bus, FrameDatabase().received_by("GATEWAY", gc.bus.bus_layout))
    zen = GatewayZenoh(gc.zenoh, gc.nominal.name, gc.nominal.n)
    gw = Gateway(gc, bus)
    zen.attach(gw)
    sessions, peers = [], {}
    try:
        for who in ("nocert", "viewer", "operator"):
            tls = {"root_ca_certificate": str(tmp_path / "ca.pem")}
            if who != "nocert":
                tls.update(connect_certificate=str(tmp_path / f"{who}.pem"),
                           connect_private_key=str(tmp_path / f"{who}.key"), enable_mtls=True)
            s = open_session(zenoh_settings_from_mapping({"connect": [f"tls/127.0.0.1:{port}"], "tls": tls}))
            sessions.append(s)
            deadline = time.monotonic() + 5
            while who != "nocert" and time.monotonic() < deadline and not list(s.info.peers_zid()):
                time.sleep(0.05)
            peers[who] = len(list(s.info.peers_zid()))
            s.put(f"{zen.prefix}/cmd/mode", json.dumps({"mode": "arm", "client": who}))
            s.put(f"{zen.prefix}/cmd/torque", json.dumps({"tau_m": [1.0, 0.0, 0.0], "client": who}))
            if who != "operator":
                time.sleep(0.3)  # time for a request that got through to show up before the operator's
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and len(gw.requests) < 2:
            time.sleep(0.01)
        got = [(r.kind, r.payload.get("client")) for r in gw.requests]
    finally:
        for s in sessions:
            s.close()
        zen.close()
        bus.shutdown()
    assert peers == {"nocert": 0, "viewer": 1, "operator": 1}
    assert got == [("arm", "operator"), ("torque", "operator")]


def test_the_routers_secure_block_lets_only_the_operator_command_through_it(tmp_path) -> None:
    """configs/zenoh-router.json5 with its secure block uncommented, run as a router in this process:
    the gateway and the clients connect to it with user/password; the viewer reads the streams and
    queries the status, only the operator's request reaches the gateway, a stranger is not let in."""
    import re

    import zenoh

    port = _free_port()
    lines, inside = [], False
    for line in (CONFIGS / "zenoh-router.json5").read_text().splitlines():
        if "--- secure:" in line:
            inside = "from here" in line
            continue
        lines.append(re.sub(r"^(\s*)// ", r"\1", line) if inside else line)
    users = tmp_path / "users.txt"
    users.write_text("gateway:gw-secret\noperator:op-secret\nviewer:viewer-secret\n")
    text = "\n".join(lines).replace("/etc/elastic-hil/zenoh-users.txt", str(users)) \
        .replace("tcp/127.0.0.1:7447", f"tcp/127.0.0.1:{port}")
    (tmp_path / "router.json5").write_text(text)
    router = zenoh.open(zenoh.Config.from_file(str(tmp_path / "router.json5")))
    opened = [router]

    def client(user: str, password: str, mode: str = "client"):
        s = open_session(zenoh_settings_from_mapping({"mode": mode, "connect": [f"tcp/127.0.0.1:{port}"],
                                                      "auth": {"usrpwd": {"user": user, "password": password}}}))
        opened.append(s)
        return s

    try:
        key = "elastic-hil/kr15_2/gateway"
        gw = client("gateway", "gw-secret", "peer")
        got: list[str] = []
        gw.declare_subscriber(f"{key}/cmd/**", lambda s: got.append(s.payload.to_bytes().decode()))
        gw.declare_queryable(f"{key}/status", lambda q: q.reply(f"{key}/status", "up"))
        with pytest.raises(ConfigError, match="cannot open a session"):
            client("stranger", "guess")
        seen = {}
        for who, password in (("viewer", "viewer-secret"), ("operator", "op-secret")):
            s = client(who, password)
            streamed: list[bytes] = []
            s.declare_subscriber(f"{key}/estimate", lambda x: streamed.append(x.payload.to_bytes()))
            status = []
            for _ in range(50):  # until the router has the queryable's declaration
                status = [r.ok.payload.to_bytes() for r in s.get(f"{key}/status", timeout=2.0) if r.ok]
                if status:
                    break
                time.sleep(0.1)
            s.put(f"{key}/cmd/mode", json.dumps({"mode": "arm", "client": who}))
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline and not streamed:
                gw.put(f"{key}/estimate", b"{}")
                time.sleep(0.1)
            seen[who] = (status, bool(streamed))
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not got:
            time.sleep(0.05)
        time.sleep(0.3)
    finally:
        for s in reversed(opened):
            s.close()
    assert seen == {"viewer": ([b"up"], True), "operator": ([b"up"], True)}
    assert [json.loads(g)["client"] for g in got] == ["operator"]
