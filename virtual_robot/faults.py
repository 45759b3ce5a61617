"""Fault injection for the virtual robot, per scenario (a schedule) and at run time (``inject``).

Kinds, each active for cycles [start, end) (end None = for ever):
- ``drop_frame``: frame (name) not sent; ``every`` N-th cycle only, if given.
- ``delay_frame``: frame sent ``cycles`` cycles late, right after that cycle's SYNC (its content and
  alive counter are the old ones: stale data inside an open cycle).
- ``stuck_sensor``: ``sensor`` (encoder | torque | accel) keeps its value from the start cycle.
- ``bias_sensor``: adds ``value`` (per joint / axis list, or scalar) to ``sensor``.
- ``accel_saturation``: the accelerometer's range shrinks to ``range_mps2``.
- ``encoder_glitch``: adds ``counts`` encoder counts to joint ``joint`` (1-based) for the window.
- ``bus_silence``: the robot sends nothing (it still steps, as a robot whose bus died).
- ``corrupt_crc``: frame sent with its CRC byte inverted (a bit error the CRC catches).
- ``bad_counter``: frame sent with its alive counter shifted by ``offset`` (default 1) and a valid
  CRC: only the counter betrays it (CANoe's interaction layer disturbs counters the same way).
``frame`` names a frame the robot sends in the DBC; anything else is refused by name.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Mapping

from plumbing.validation import ConfigError, check_keys, get_int, get_number, get_vector
from drivers.frames import ALIVE_MODULO
from drivers.codec import FrameDatabase

FAULT_KINDS = {
    "drop_frame": {"frame", "every"},
    "delay_frame": {"frame", "cycles"},
    "stuck_sensor": {"sensor"},
    "bias_sensor": {"sensor", "value"},
    "accel_saturation": {"range_mps2"},
    "encoder_glitch": {"joint", "counts"},
    "bus_silence": set(),
    "corrupt_crc": {"frame"},
    "bad_counter": {"frame", "offset"},
}
FRAME_FAULTS = {"drop_frame", "delay_frame", "corrupt_crc", "bad_counter"}
# the parameters a kind cannot do without (the cycle reads them: a fault missing one is refused at load or
# at injection, not found missing in the middle of a run)
REQUIRED = {"accel_saturation": {"range_mps2"}, "encoder_glitch": {"joint", "counts"}, "bias_sensor": {"value"}}
SENSORS = {"encoder", "torque", "accel"}


@dataclass(frozen=True)
class Fault:
    kind: str
    start: int = 0
    end: int | None = None
    params: dict[str, Any] = field(default_factory=dict)

    def active(self, cycle: int) -> bool:
        return cycle >= self.start and (self.end is None or cycle < self.end)


def fault_from_mapping(m: Mapping[str, Any], where: str = "fault", joints: int | None = None) -> Fault:
    """A checked Fault; ``joints`` (the robot's simulated joints, where known) bounds ``joint`` and the
    length of a per-joint ``value``."""
    if not isinstance(m, Mapping) or "kind" not in m:
        raise ConfigError(f"{where}: a fault needs a 'kind', one of {sorted(FAULT_KINDS)}")
    kind = m["kind"]
    if not isinstance(kind, str) or kind not in FAULT_KINDS:
        raise ConfigError(f"{where}.kind: unknown fault {kind!r}; expected one of {sorted(FAULT_KINDS)}")
    check_keys(m, {"kind", "start", "end"} | FAULT_KINDS[kind], where)
    params = {k: v for k, v in m.items() if k not in ("kind", "start", "end")}
    missing = sorted(REQUIRED.get(kind, set()) - set(params))
    if missing:
        raise ConfigError(f"{where}: {kind} needs {', '.join(missing)}")
    if kind in ("stuck_sensor", "bias_sensor") and (not isinstance(params.get("sensor"), str)
                                                    or params["sensor"] not in SENSORS):
        raise ConfigError(f"{where}.sensor: expected one of {sorted(SENSORS)}, got {params.get('sensor')!r}")
    if kind in FRAME_FAULTS and (not isinstance(params.get("frame"), str) or params["frame"] not in robot_frames()):
        raise ConfigError(f"{where}.frame: expected a frame the robot sends, one of {sorted(robot_frames())}, "
                          f"got {params.get('frame')!r}")
    if kind == "bad_counter":
        offset = get_number(params, "offset", where, 1)
        if not float(offset).is_integer() or offset % ALIVE_MODULO == 0:
            raise ConfigError(f"{where}.offset: expected a whole number of cycles that is not a multiple of "
                              f"{ALIVE_MODULO} (that would leave the alive counter unchanged), got {offset:g}")
        params["offset"] = int(offset)
    for key in ("every", "cycles", "joint"):  # whole counts (NaN would disable the fault's arithmetic)
        if key in params:
            params[key] = get_int(params, key, where, minimum=1)
    if "counts" in params:
        params["counts"] = get_int(params, "counts", where)
    if "range_mps2" in params:
        params["range_mps2"] = get_number(params, "range_mps2", where, positive=True)
    if joints is not None and params.get("joint", 1) > joints:
        raise ConfigError(f"{where}.joint: {params['joint']}, but the robot simulates {joints} joints")
    if isinstance(params.get("value"), list):
        size = 3 if params.get("sensor") == "accel" else joints  # per axis, or per joint
        params["value"] = get_vector(params, "value", where, size if size is not None else len(params["value"]))
    elif "value" in params:
        params["value"] = get_number(params, "value", where)
    start = get_int(m, "start", where, 0, minimum=0)
    end = None if m.get("end") is None else get_int(m, "end", where, minimum=0)
    return Fault(kind, start, end, params)


class FaultInjector:
    """Holds the active faults; the node asks it what to do each cycle."""

    def __init__(self, faults: list[Fault] | None = None) -> None:
        self.faults: list[Fault] = list(faults or [])

    def inject(self, fault: Fault) -> None:
        self.faults.append(fault)

    def clear(self) -> None:
        self.faults.clear()

    def active(self, cycle: int, kind: str) -> list[Fault]:
        return [f for f in self.faults if f.kind == kind and f.active(cycle)]

    def drops(self, cycle: int, frame: str) -> bool:
        for f in self.active(cycle, "drop_frame"):
            if f.params.get("frame") == frame and (cycle - f.start) % int(f.params.get("every", 1)) == 0:
                return True
        return False

    def delay_cycles(self, cycle: int, frame: str) -> int:
        return max((int(f.params.get("cycles", 1)) for f in self.active(cycle, "delay_frame")
                    if f.params.get("frame") == frame), default=0)

    def silent(self, cycle: int) -> bool:
        return bool(self.active(cycle, "bus_silence"))

    def corrupts_crc(self, cycle: int, frame: str) -> bool:
        return any(f.params.get("frame") == frame for f in self.active(cycle, "corrupt_crc"))

    def counter_offset(self, cycle: int, frame: str) -> int:
        return sum(int(f.params.get("offset", 1)) for f in self.active(cycle, "bad_counter")
                   if f.params.get("frame") == frame)


@lru_cache(maxsize=1)
def robot_frames() -> frozenset[str]:
    """The names of the frames the ROBOT node sends in the contract's DBC."""
    return FrameDatabase().sent_by("ROBOT")
