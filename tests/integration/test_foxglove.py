"""Foxglove: the recorded and the live topics, read back with tools that are not ours (the mcap
reader, a plain WebSocket client speaking Foxglove's protocol), checked against Pinocchio."""

from __future__ import annotations

import json
import socket
import struct
import threading
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from mcap.reader import make_reader

from elastic_hil.app import run_in_process
from elastic_hil.scenario import load_scenario
from gateway.sinks.foxglove_bridge import EST_BASE_OFFSET_M, FoxgloveSettings, arrow_pose

CYCLES = 400


def _read(path: Path) -> tuple[dict[str, list[dict]], dict[str, str], list[str], dict[str, str]]:
    """Messages per topic (decoded JSON), schema name per topic, attachment names and their text."""
    by_topic: dict[str, list[dict]] = {}
    schemas: dict[str, str] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            by_topic.setdefault(channel.topic, []).append(json.loads(message.data))
            schemas[channel.topic] = schema.name
    with open(path, "rb") as f:
        attachments = {a.name: a.data.decode() for a in make_reader(f).iter_attachments()}
    return by_topic, schemas, sorted(attachments), attachments


def _world_placements(transforms: list[dict]) -> dict[str, pin.SE3]:
    """Compose a FrameTransforms message into each frame's pose in 'world' (as a viewer does)."""
    edges = {t["child_frame_id"]: t for t in transforms}
    out: dict[str, pin.SE3] = {"world": pin.SE3.Identity()}

    def pose(frame: str) -> pin.SE3:
        if frame not in out:
            t = edges[frame]
            r, p = t["rotation"], t["translation"]
            quat = pin.Quaternion(r["w"], r["x"], r["y"], r["z"])
            local = pin.SE3(quat.toRotationMatrix(), np.array([p["x"], p["y"], p["z"]]))
            out[frame] = pose(t["parent_frame_id"]) * local
        return out[frame]

    for child in edges:
        pose(child)
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory) -> tuple[dict, dict, list, dict, object]:
    sc = load_scenario("observer_short")
    path = tmp_path_factory.mktemp("fox") / "run.mcap"
    gw_cfg = sc.gateway_config()
    run_in_process(sc.robot_config(), gw_cfg, CYCLES, path, lockstep=True)
    return (*_read(path), gw_cfg.nominal)


def test_recorded_frame_transforms_equal_pinocchio_fk_of_the_recorded_states(recorded) -> None:
    by_topic, schemas, _, _, desc = recorded
    assert schemas["/tf"] == "foxglove.FrameTransforms"
    states = {"true/": {r["cycle"]: r["q"] for r in by_topic["/truth"]},
              "est/": {r["cycle"]: r["q"] for r in by_topic["/estimate"]}}
    model = desc.model
    data = model.createData()
    link_names = [f.name for f in model.frames if f.type == pin.FrameType.BODY] + ["accelerometer"]
    checked, worst = 0, 0.0
    moving = set()
    for msg in by_topic["/tf"]:
        prefix = msg["transforms"][0]["child_frame_id"].split("/")[0] + "/"
        q = desc.q_initial_rad.copy()
        q[:desc.n] = states[prefix][msg["cycle"]]
        pin.framesForwardKinematics(model, data, q)
        poses = _world_placements(msg["transforms"])
        offset = pin.SE3(np.eye(3), np.array(EST_BASE_OFFSET_M if prefix == "est/" else (0.0, 0.0, 0.0)))
        for name in link_names:
            expected = offset * data.oMf[model.getFrameId(name)]
            got = poses[prefix + name]
            worst = max(worst, float(np.abs(got.homogeneous - expected.homogeneous).max()))
            checked += 1
        moving.add(round(float(q[0]), 6))
    assert checked > 200 and worst <= 1e-9, (checked, worst)
    assert len(moving) > 3  # the arm moved while it was recorded: the check is not of one pose


def test_both_arms_are_complete_frame_trees_of_every_urdf_link(recorded) -> None:
    by_topic, _, _, attachments, desc = recorded
    urdf_links = {link.get("name") for link in ET.fromstring(attachments[desc.urdf_path.name]).iter("link")}
    for prefix in ("true/", "est/"):
        msg = next(m for m in by_topic["/tf"] if m["transforms"][0]["child_frame_id"].startswith(prefix))
        children = {t["child_frame_id"] for t in msg["transforms"]}
        assert {prefix + link for link in urdf_links} <= children
        parents = {t["parent_frame_id"] for t in msg["transforms"]}
        assert parents - children == {"world"}  # one tree, rooted in world


def test_the_recording_carries_the_description_events_and_the_run_files(recorded) -> None:
    by_topic, schemas, names, attachments, desc = recorded
    assert schemas["/robot_description"] == "std_msgs/msg/String"
    urdf = by_topic["/robot_description"][0]["data"]
    assert "<visual>" in urdf and "<cylinder" in urdf and urdf == attachments[desc.urdf_path.name]
    assert schemas["/log"] == "foxglove.Log" and len(by_topic["/log"]) == len(by_topic["/events"])
    assert schemas["/accelerometer"] == "foxglove.SceneUpdate"
    assert {"observer_short.yaml", "kr15_2.yaml", "kr15_2.urdf", "elastic_hil.dbc"} <= set(names)


def test_the_accelerometer_arrow_points_along_the_measured_specific_force(recorded) -> None:
    by_topic, *_ = recorded
    every = 1000 // 50  # the bridge's default 50 Hz at the 1 kHz cycle
    sampled = [m for m in by_topic["/measurement"] if m["cycle"] % every == 0]
    assert len(by_topic["/accelerometer"]) == len(sampled) == CYCLES // every
    for msg, meas in zip(by_topic["/accelerometer"], sampled):
        arrow = msg["entities"][0]["arrows"][0]
        o = arrow["pose"]["orientation"]
        R = pin.Quaternion(o["w"], o["x"], o["y"], o["z"]).toRotationMatrix()
        acc = np.asarray(meas["acc"])
        assert np.allclose(R[:, 0], acc / np.linalg.norm(acc), atol=1e-12)  # the shaft is the force's direction
        assert msg["entities"][0]["frame_id"] == "est/accelerometer"
    for v in (np.array([1.0, 0, 0]), np.array([-1.0, 0, 0]), np.array([0.2, -0.5, 3.0])):
        o = arrow_pose(v)["orientation"]
        R = pin.Quaternion(o["w"], o["x"], o["y"], o["z"]).toRotationMatrix()
        assert np.allclose(R[:, 0], v / np.linalg.norm(v), atol=1e-12)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_a_websocket_client_lists_subscribes_and_decodes_a_transform_and_an_estimate() -> None:
    from websockets.sync.client import connect

    port = _free_port()
    sc = load_scenario("observer_short")
    got: dict[str, dict] = {}
    advertised: list[str] = []
    subscribed, done = threading.Event(), threading.Event()
    errors: list[BaseException] = []

    def client() -> None:
        try:
            deadline = time.monotonic() + 60
            while True:  # the server starts with the run
                try:
                    ws = connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"])
                    break
                except OSError:
                    if time.monotonic() > deadline:
                        raise
                    time.sleep(0.1)
            with ws:
                topics: dict[int, str] = {}
                while not done.is_set() and time.monotonic() < deadline:
                    m = ws.recv(timeout=30)
                    if isinstance(m, str):
                        j = json.loads(m)
                        if j["op"] == "advertise":
                            subs = []
                            for c in j["channels"]:
                                advertised.append(c["topic"])
                                topics[len(subs)] = c["topic"]
                                subs.append({"id": len(subs), "channelId": c["id"]})
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                            time.sleep(0.2)  # the server applies the subscription before data flows
                            subscribed.set()
                    else:  # MessageData: opcode 1, subscription id u32, log time u64, payload
                        op, sub, _t = struct.unpack_from("<BIQ", m, 0)
                        if op == 1:
                            got.setdefault(topics[sub], json.loads(m[13:]))
                        if "/tf" in got and "/estimate" in got:
                            done.set()
        except BaseException as exc:  # reported by the test thread
            errors.append(exc)
            subscribed.set()

    th = threading.Thread(target=client, daemon=True)
    th.start()

    def hold_until_subscribed(k, robot, gateway, stop) -> None:
        if k == 2:
            subscribed.wait(60)

    run_in_process(sc.robot_config(), sc.gateway_config(), 1500, None, lockstep=True,
                   robot_hook=hold_until_subscribed, should_stop=done.is_set,
                   foxglove=FoxgloveSettings(live=True, port=port))
    th.join(10)
    assert not errors, errors
    assert {"/tf", "/estimate", "/measurement", "/robot_description", "/log", "/accelerometer"} <= set(advertised)
    tf = got["/tf"]["transforms"]
    assert tf[0]["parent_frame_id"] == "world" and {"x", "y", "z", "w"} == set(tf[0]["rotation"])
    est = got["/estimate"]
    assert len(est["q"]) == 3 and all(np.isfinite(est["dq"]))


def test_the_shipped_layout_names_only_topics_and_fields_that_exist(recorded) -> None:
    """configs/foxglove-layout.json: every plotted path is a recorded topic's field, the 3D panel
    draws both URDF trees from the recorded description topic."""
    by_topic, *_ = recorded
    layout = json.loads((Path(__file__).resolve().parents[2] / "configs" / "foxglove-layout.json").read_text())
    panels = layout["configById"]
    urdf = [l for l in panels["3D!arm"]["layers"].values() if l["layerId"] == "foxglove.Urdf"]
    assert {l["framePrefix"] for l in urdf} == {"true/", "est/"} and all(l["topic"] in by_topic for l in urdf)
    for panel in panels.values():
        for p in panel.get("paths", []):
            topic, field = p["value"].split(".", 1)
            name, index = field.rstrip("]").split("[")
            assert topic in by_topic and int(index) < len(by_topic[topic][0][name]), p["value"]
