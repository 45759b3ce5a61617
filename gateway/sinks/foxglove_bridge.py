"""Foxglove views of a run, live (WebSocket server of ``foxglove-sdk``) and recorded (in the MCAP),
in Foxglove's own schemas so its 3D panel shows the arm without any configuration:

  /tf                 foxglove.FrameTransforms  the true arm (``true/...``) and the estimated arm
                                                (``est/...``, its base EST_BASE_OFFSET_M to the side):
                                                world -> <tree>/base_link -> every URDF link, by
                                                Pinocchio's forward kinematics of q (joints beyond the
                                                observed ones at their initial position), plus the
                                                accelerometer's frame on its link
  /accelerometer      foxglove.SceneUpdate      the measured specific force as an arrow in the
                                                estimated arm's accelerometer frame (1 g = ARROW_M_PER_G)
  /log                foxglove.Log              every gateway event (faults ERROR, refusals WARNING)
  /robot_description  std_msgs/msg/String       the URDF (with simple visual geometry), for the 3D
                                                panel's URDF layer (topic source); also an MCAP attachment

Transforms and the arrow are made at ``rate_hz`` (default 50 Hz: what a 3D view needs); live, the
gateway's own JSON topics (/estimate, /measurement, /command, /diagnostics, /truth) are forwarded at
the same rate, while the MCAP keeps every cycle of them. All of it runs in the bridge's own thread:
the cycle only hands records over (a bounded deque, see plumbing.sink_worker).

FrameTransforms carry one extra field, ``cycle``: the robot cycle of the state they show (Foxglove
reads the fields it knows and ignores it), so a recording can be checked against the states.
"""

from __future__ import annotations

import json
import math
import sys
import time
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pinocchio as pin

from robot_model.description import ACCEL_FRAME, RobotDescription
from plumbing.sink_worker import SinkWorker
from gateway.sinks.foxglove_schemas import FOXGLOVE_SCHEMAS, schema_for, stamp
from gateway.sinks.records import cycle_records

TREES = {"truth": "true/", "estimate": "est/"}
EST_BASE_OFFSET_M = (0.0, 1.5, 0.0)  # the two arms side by side, not one inside the other
ARROW_M_PER_G = 0.3
WORLD = "world"
FORWARDED = ("measurement", "estimate", "command", "diagnostics", "truth")
LOG_LEVEL = {"fault": 4, "can_controller": 3}  # foxglove.Log: 2 INFO, 3 WARNING, 4 ERROR
DESCRIPTION_REPEAT_S = 2.0  # live clients that connect later get the URDF within this time


@dataclass(frozen=True)
class FoxgloveSettings:
    live: bool = False  # serve a WebSocket server (``--foxglove``); the MCAP gets the topics regardless
    host: str = "127.0.0.1"
    port: int = 8765
    rate_hz: float = 50.0


def se3_transform(M: pin.SE3, parent: str, child: str, t_ns: int) -> dict[str, Any]:
    """One foxglove.FrameTransform: the pose of ``child`` in ``parent``."""
    p = M.translation
    q = pin.Quaternion(M.rotation)
    return {"timestamp": stamp(t_ns), "parent_frame_id": parent, "child_frame_id": child,
            "translation": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
            "rotation": {"x": float(q.x), "y": float(q.y), "z": float(q.z), "w": float(q.w)}}


def urdf_edges(urdf_text: str) -> list[tuple[str, str]]:
    """(parent link, child link) of every URDF joint, in file order."""
    root = ET.fromstring(urdf_text)
    return [(j.find("parent").get("link"), j.find("child").get("link")) for j in root.iter("joint")]


def arrow_pose(vec: np.ndarray) -> dict[str, Any]:
    """A pose whose x axis points along ``vec`` (Foxglove's arrows point along their pose's x axis):
    the shortest rotation from x to the unit vector u, quaternion (1 + u_x, 0, -u_z, u_y) normalized."""
    n = float(np.linalg.norm(vec))
    if n < 1e-12:
        return {"position": {"x": 0, "y": 0, "z": 0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}
    u = np.asarray(vec, dtype=float) / n
    w, x, y, z = 1.0 + u[0], 0.0, -u[2], u[1]
    if w < 1e-9:  # u = -x: half a turn about z
        w, x, y, z = 0.0, 0.0, 0.0, 1.0
    s = math.sqrt(w * w + x * x + y * y + z * z)
    return {"position": {"x": 0, "y": 0, "z": 0}, "orientation": {"x": x / s, "y": y / s, "z": z / s, "w": w / s}}


class ArmKinematics:
    """Forward kinematics of one robot description for the frame trees: every URDF link frame, the
    accelerometer's frame, expressed along the URDF's own parent -> child edges (so Foxglove's URDF
    layer, which names frames after links, finds each link where the arm puts it)."""

    def __init__(self, desc: RobotDescription, urdf_text: str) -> None:
        self.model = desc.model
        self.data = self.model.createData()
        self.q_rest = desc.q_initial_rad.copy()
        self.n = desc.n
        names = {f.name for f in self.model.frames}
        self.edges = [(p, c) for p, c in urdf_edges(urdf_text) if p in names and c in names]
        self.edges.append((desc.accelerometer.link, ACCEL_FRAME))
        self.ids = {f.name: i for i, f in enumerate(self.model.frames)}  # the last frame of a name wins
        self.root = self.edges[0][0] if self.edges else "base_link"

    def full_q(self, q_observed: np.ndarray) -> np.ndarray:
        q = self.q_rest.copy()
        m = min(len(q_observed), self.model.nq)
        q[:m] = np.asarray(q_observed[:m], dtype=float)
        return q

    def placements(self, q: np.ndarray) -> dict[str, pin.SE3]:
        """World placement of every frame on an edge, at joint positions ``q`` (the model's nq)."""
        pin.framesForwardKinematics(self.model, self.data, q)
        names = {self.root} | {c for _, c in self.edges}
        return {name: self.data.oMf[self.ids[name]] for name in names}

    def transforms(self, q_observed: np.ndarray, prefix: str, t_ns: int,
                   base_offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> list[dict[str, Any]]:
        oM = self.placements(self.full_q(q_observed))
        base = pin.SE3(np.eye(3), np.asarray(base_offset_m, dtype=float)) * oM[self.root]
        out = [se3_transform(base, WORLD, prefix + self.root, t_ns)]
        for parent, child in self.edges:
            out.append(se3_transform(oM[parent].actInv(oM[child]), prefix + parent, prefix + child, t_ns))
        return out


def log_record(event: dict[str, Any], t_ns: int) -> dict[str, Any]:
    """A gateway event as foxglove.Log."""
    kind = str(event.get("kind", ""))
    level = LOG_LEVEL.get(kind, 3 if "refused" in kind else 2)
    payload = json.dumps(event.get("payload", {}), default=str)[:2000]
    return {"timestamp": stamp(t_ns), "level": level, "message": f"cycle {event.get('cycle')}: {kind} {payload}",
            "name": "gateway", "file": "", "line": 0}


def accelerometer_scene(acc_mps2: np.ndarray, frame: str, t_ns: int) -> dict[str, Any]:
    g = float(np.linalg.norm(acc_mps2)) / 9.80665
    return {"deletions": [], "entities": [{
        "timestamp": stamp(t_ns), "frame_id": frame, "id": "specific_force", "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": True, "metadata": [], "arrows": [{
            "pose": arrow_pose(np.asarray(acc_mps2, dtype=float)), "shaft_length": max(g * ARROW_M_PER_G - 0.05, 0.0),
            "shaft_diameter": 0.02, "head_length": 0.05, "head_diameter": 0.05,
            "color": {"r": 0.1, "g": 0.6, "b": 1.0, "a": 1.0}}],
        "cubes": [], "spheres": [], "cylinders": [], "lines": [], "triangles": [], "texts": [], "models": []}]}


class FoxgloveBridge:
    """Takes the gateway's records (``publish``, ``truth``: called on the cycle thread, never block)
    and makes the Foxglove topics in its own thread, into the MCAP (``mcap.log``) and, when live,
    onto a Foxglove WebSocket server bound to ``settings.host`` (loopback by default)."""

    def __init__(self, desc: RobotDescription, cycle_hz: float, settings: FoxgloveSettings,
                 mcap: Any = None, gateway_schemas: Callable[[str], bytes] | None = None) -> None:
        if desc.urdf_path is None:
            raise ValueError(f"robot {desc.name!r}: no URDF path to show")
        self.settings = settings
        self.mcap = mcap
        self.urdf_text = Path(desc.urdf_path).read_text()
        self.kin = ArmKinematics(desc, self.urdf_text)
        self.every = max(1, int(round(cycle_hz / settings.rate_hz)))
        self.server = None
        self._channels: dict[str, Any] = {}
        self._last_description_s = -math.inf
        if settings.live:
            self._start_server(gateway_schemas)
        self._worker = SinkWorker(self._handle, "foxglove", 20_000, 0.005, drop_oldest=True)
        self._put(("/robot_description", None, {"data": self.urdf_text}))

    # ---- the cycle thread's side: a check and an append -----------------------------------------
    def publish(self, name: str, rec: dict[str, Any]) -> None:
        if name == "events":
            self._put(("events", time.time_ns(), rec))
        elif rec.get("cycle", 0) % self.every == 0 and (name in ("estimate", "measurement") or self.settings.live):
            self._put((name, time.time_ns(), rec))

    def publish_cycle(self, cycle: tuple) -> None:
        """One cycle's records (gateway.sinks.records) as one hand-off, made into dicts in the bridge's thread."""
        if cycle[0] % self.every == 0:
            self._put(("<cycle>", time.time_ns(), cycle))

    def truth(self, rec: dict[str, Any]) -> None:
        if rec.get("cycle", 0) % self.every == 0:
            self._put(("truth", time.time_ns(), rec))

    def _put(self, item: tuple[str, int | None, dict[str, Any]]) -> None:
        self._worker.put(item)

    # ---- the bridge's thread --------------------------------------------------------------------
    def _handle(self, item: tuple[str, int | None, dict[str, Any]]) -> None:
        name, t_ns, rec = item
        if name == "<cycle>":
            wanted = ((n, r) for n, r in cycle_records(rec) if n in ("estimate", "measurement") or self.settings.live)
            for name, r in self._worker.paced(wanted):
                self._handle((name, t_ns, r))
            return
        t_ns = t_ns if t_ns is not None else time.time_ns()
        if name == "/robot_description":
            self._out("/robot_description", t_ns, rec)
            self._last_description_s = time.monotonic()
            return
        if self.server is not None and name in FORWARDED:
            self._live(f"/{name}", rec)
        if name in TREES:
            offset = EST_BASE_OFFSET_M if name == "estimate" else (0.0, 0.0, 0.0)
            tfs = self.kin.transforms(np.asarray(rec["q"], dtype=float), TREES[name], t_ns, offset)
            self._out("/tf", t_ns, {"transforms": tfs, "cycle": int(rec["cycle"])})
        elif name == "measurement":
            self._out("/accelerometer", t_ns,
                      accelerometer_scene(np.asarray(rec["acc"], dtype=float), TREES["estimate"] + ACCEL_FRAME, t_ns))
        elif name == "events":
            self._out("/log", t_ns, log_record(rec, t_ns))
        if self.server is not None and time.monotonic() - self._last_description_s > DESCRIPTION_REPEAT_S:
            self._live("/robot_description", {"data": self.urdf_text})
            self._last_description_s = time.monotonic()

    def _out(self, topic: str, t_ns: int, rec: dict[str, Any]) -> None:
        if self.mcap is not None:
            self.mcap.log(topic, t_ns, rec)
        if self.server is not None:
            self._live(topic, rec)

    def _live(self, topic: str, rec: dict[str, Any]) -> None:
        ch = self._channels.get(topic)
        if ch is not None:
            ch.log(_jsonable(rec))

    def _start_server(self, gateway_schemas: Callable[[str], bytes] | None) -> None:
        import foxglove  # imported only when serving: the SDK is not needed to record

        s = self.settings
        if s.host not in ("127.0.0.1", "localhost", "::1"):
            print(f"foxglove: serving on {s.host}:{s.port}, reachable from other machines", file=sys.stderr, flush=True)
        self.server = foxglove.start_server(name="elastic-hil", host=s.host, port=s.port)
        for topic in FOXGLOVE_SCHEMAS:
            name, data = schema_for(topic)
            self._channels[topic] = foxglove.Channel(topic, schema=foxglove.Schema(name=name, encoding="jsonschema",
                                                                                   data=data), message_encoding="json")
        for name in FORWARDED:
            topic = f"/{name}"
            data = gateway_schemas(topic) if gateway_schemas else b"{}"
            self._channels[topic] = foxglove.Channel(
                topic, schema=foxglove.Schema(name=topic.strip("/"), encoding="jsonschema", data=data),
                message_encoding="json")

    @property
    def port(self) -> int | None:
        return None if self.server is None else self.server.port

    def close(self) -> None:
        self._worker.close(5.0)
        if self.server is not None:
            self.server.stop()
            self.server = None
        for ch in self._channels.values():
            ch.close()
        self._channels.clear()


def _jsonable(rec: dict[str, Any]) -> dict[str, Any]:
    """numpy arrays and non-finite floats as JSON takes them (the SDK serializes with json.dumps)."""
    out = {}
    for k, v in rec.items():
        if isinstance(v, np.ndarray):
            v = v.tolist()
        if isinstance(v, float) and not math.isfinite(v):
            v = None
        out[k] = v
    return out
