"""The bus contract's codec, compiled once from the CAN database (``configs/elastic_hil.dbc``): each
DBC message becomes a small integer codec (raw bit packing, CRC-8, alive counter), and
``FrameDatabase`` turns the typed frames of drivers.frames into (CAN ID, data bytes) and back, with
strictness as explicit arguments. cantools parses the DBC; its own ``encode``/``decode`` are
cross-checked against these codecs in the tests."""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import cantools

from drivers.crc import frame_crc
from drivers.errors import CrcError, FrameError, FrameLengthError, SignalRangeError, UnknownFrameError
from drivers.frames import (
    _CONVERTERS, _FIELD_SIGNALS, ALIVE_MODULO, DEFAULT_DBC, FRAME_TYPES, WRAP_LIMIT, WRAPPING_FRAMES, TypedFrame,
)
from drivers.schedule import Layout


@dataclass(frozen=True, slots=True)
class SignalLayout:
    """One signal's place on the wire, from the DBC (little endian only)."""

    name: str
    start_bit: int
    length_bits: int
    signed: bool
    scale: float
    offset: float
    minimum: float
    maximum: float
    is_integer: bool

    @property
    def raw_min(self) -> int:
        return -(1 << (self.length_bits - 1)) if self.signed else 0

    @property
    def raw_max(self) -> int:
        return (1 << (self.length_bits - 1)) - 1 if self.signed else (1 << self.length_bits) - 1

    def to_raw(self, value: float, saturate: bool = True) -> tuple[int, bool]:
        """Physical value -> raw integer, and whether it was saturated to the signal's range."""
        if isinstance(value, float) and math.isnan(value):
            raise SignalRangeError(f"signal {self.name}: NaN cannot be encoded")
        clipped = min(max(value, self.minimum), self.maximum)
        if clipped != value and not saturate:
            raise SignalRangeError(
                f"signal {self.name}: {value} outside [{self.minimum}, {self.maximum}]"
            )
        raw = int(round((clipped - self.offset) / self.scale))
        return min(max(raw, self.raw_min), self.raw_max), clipped != value

    def from_raw(self, raw: int) -> float | int:
        if self.is_integer:
            return raw * int(self.scale) + int(self.offset)
        return raw * self.scale + self.offset


class MessageCodec:
    """Compiled codec of one DBC message: raw bit packing, CRC and alive counter."""

    def __init__(self, message: cantools.database.can.Message) -> None:
        self.frame_id: int = message.frame_id
        self.name: str = message.name
        self.length: int = message.length
        self.is_fd: bool = bool(message.is_fd)
        self.is_extended: bool = bool(message.is_extended_frame)
        self.cycle_time_ms: int | None = message.cycle_time
        self.senders: tuple[str, ...] = tuple(message.senders)  # the DBC's BU_ nodes: ROBOT, GATEWAY
        layouts = []
        for s in message.signals:
            if s.byte_order != "little_endian":
                raise FrameError(f"{message.name}.{s.name}: only little-endian signals are supported")
            is_int = float(s.scale).is_integer() and float(s.offset).is_integer()
            lo = s.minimum if s.minimum is not None else None
            hi = s.maximum if s.maximum is not None else None
            sl = SignalLayout(s.name, s.start, s.length, bool(s.is_signed), float(s.scale), float(s.offset),
                              0.0, 0.0, is_int)
            lo = sl.raw_min * sl.scale + sl.offset if lo is None else float(lo)
            hi = sl.raw_max * sl.scale + sl.offset if hi is None else float(hi)
            layouts.append(SignalLayout(s.name, s.start, s.length, bool(s.is_signed), float(s.scale),
                                        float(s.offset), lo, hi, is_int))
        self.signals: tuple[SignalLayout, ...] = tuple(layouts)
        self._by_name = {s.name: s for s in layouts}
        # values within the physical range take the fast path only where that range maps inside
        # the raw range (checked here); elsewhere an empty range sends every value to to_raw
        self._pack_plan = tuple(
            (s.name, s.start_bit, (1 << s.length_bits) - 1,
             *((-WRAP_LIMIT, WRAP_LIMIT) if self.name in WRAPPING_FRAMES and s.name.startswith("Theta")
               else (s.minimum, s.maximum) if self._range_fits_raw(s) else (math.inf, -math.inf)),
             s.scale, s.offset, s)
            for s in layouts if s.name != "CRC"
        )
        self._unpack_plan = tuple(
            (s.name, s.start_bit, (1 << s.length_bits) - 1, (1 << (s.length_bits - 1)) if s.signed else 0,
             s.scale, s.offset, s.is_integer) for s in layouts if s.name not in ("CRC",)
        )

    @staticmethod
    def _range_fits_raw(s: SignalLayout) -> bool:
        raws = [int(round((v - s.offset) / s.scale)) for v in (s.minimum, s.maximum)]
        return all(s.raw_min <= r <= s.raw_max for r in raws)

    def signal(self, name: str) -> SignalLayout:
        return self._by_name[name]

    def pack(self, values: Mapping[str, float], saturate: bool = True) -> tuple[bytes, tuple[str, ...]]:
        """Signal values -> data bytes with the CRC in byte 0; also the names of saturated signals.

        The common case (every value within its range) runs on a precompiled plan, the same
        arithmetic as ``SignalLayout.to_raw``; any out-of-range or NaN value takes that slow path."""
        word = 0
        saturated: list[str] = []
        for name, start, mask, lo, hi, scale, offset, s in self._pack_plan:
            value = values.get(name, 0)
            if lo <= value <= hi:  # False for NaN as well
                raw = int(round((value - offset) / scale))
            else:
                raw, sat = s.to_raw(value, saturate)
                if sat:
                    saturated.append(name)
            word |= (raw & mask) << start
        data = bytearray(word.to_bytes(self.length, "little"))
        data[0] = frame_crc(self.frame_id, data)
        return bytes(data), tuple(saturated)

    def unpack(self, data: bytes | bytearray) -> dict[str, float | int]:
        """Data bytes -> signal values (CRC and length are not checked here)."""
        word = int.from_bytes(data, "little")
        out: dict[str, float | int] = {}
        for name, start, mask, sign_bit, scale, offset, is_int in self._unpack_plan:
            raw = (word >> start) & mask
            if sign_bit and raw & sign_bit:
                raw -= sign_bit << 1
            out[name] = raw * int(scale) + int(offset) if is_int else raw * scale + offset
        return out


class FrameDatabase:
    """The bus contract: typed frames <-> (CAN ID, data bytes), with strictness as arguments."""

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC) -> None:
        self.dbc_path = Path(dbc_path)
        self.db = cantools.database.load_file(str(self.dbc_path), strict=True)
        self.codecs_by_id: dict[int, MessageCodec] = {}
        self.codecs_by_name: dict[str, MessageCodec] = {}
        for m in self.db.messages:
            codec = MessageCodec(m)
            self.codecs_by_id[codec.frame_id] = codec
            self.codecs_by_name[codec.name] = codec
        missing = set(FRAME_TYPES) - set(self.codecs_by_name)
        if missing:
            raise FrameError(f"{self.dbc_path}: the database lacks frames {sorted(missing)}")
        self._type_by_id = {self.codecs_by_name[name].frame_id: cls for name, cls in FRAME_TYPES.items()}

    def codec(self, name: str) -> MessageCodec:
        return self.codecs_by_name[name]

    def torque_command_range_nm(self, layout: Layout) -> float:
        """The largest |tau_m| the layout's command frame carries on every joint (N m): what a
        torque limit above it could never send."""
        (frame,) = layout.gateway_cycle_frames
        return min(min(-s.minimum, s.maximum) for s in self.codec(frame).signals if s.name.startswith("TauCmd"))

    def frame_id(self, frame_type: type) -> int:
        return self.codecs_by_name[frame_type.NAME].frame_id  # type: ignore[attr-defined]

    def sent_by(self, node: str) -> frozenset[str]:
        """The names of the frames that ``node`` (a DBC node: ROBOT or GATEWAY) sends."""
        names = frozenset(c.name for c in self.codecs_by_name.values() if node in c.senders)
        if not names:
            raise FrameError(f"unknown bus node {node!r}; the DBC's senders are "
                             f"{sorted({n for c in self.codecs_by_name.values() for n in c.senders})}")
        return names

    def received_by(self, node: str, layout: Layout) -> tuple[int, ...]:
        """The IDs that ``node`` reads in ``layout``: the layout's frames that the other node sends."""
        own = self.sent_by(node)
        return tuple(sorted(self.codecs_by_name[n].frame_id for n in layout.all_frames() if n not in own))

    def watched_by(self, node: str, layout: Layout) -> tuple[int, ...]:
        """``received_by`` plus the node's own IDs: a frame with one of those that the node did not
        send is a second master on the bus, and only a node that hears them can tell."""
        return tuple(sorted(self.codecs_by_name[n].frame_id for n in layout.all_frames()))

    def encode(self, frame: TypedFrame, saturate: bool = True) -> tuple[int, bytes]:
        """Typed frame -> (CAN ID, data). Values beyond a signal's range saturate (or raise)."""
        data, _ = self.encode_checked(frame, saturate)
        return self.codecs_by_name[frame.NAME].frame_id, data

    def encode_checked(self, frame: TypedFrame, saturate: bool = True) -> tuple[bytes, tuple[str, ...]]:
        """Like ``encode`` but returns (data, names of saturated signals)."""
        codec = self.codecs_by_name[frame.NAME]
        values: dict[str, float] = {"AliveCounter": frame.alive % ALIVE_MODULO}
        for fname, sig in _FIELD_SIGNALS[type(frame)].items():
            value = getattr(frame, fname)
            if isinstance(sig, tuple):
                if len(value) != len(sig):
                    raise SignalRangeError(f"{frame.NAME}.{fname}: expected {len(sig)} values, got {len(value)}")
                for s, v in zip(sig, value):
                    values[s] = float(v)
            else:
                values[sig] = int(value) if isinstance(value, (bool, enum.Enum)) else value
        return codec.pack(values, saturate)

    def decode(self, can_id: int, data: bytes | bytearray, *, check_crc: bool = True,
               strict_length: bool = True) -> TypedFrame:
        """(CAN ID, data) -> typed frame. Raises only ``FrameError`` subclasses on bad input."""
        codec = self.codecs_by_id.get(can_id)
        if codec is None:
            raise UnknownFrameError(f"unknown CAN ID 0x{can_id:03X}", can_id)
        n = len(data)
        if n != codec.length and (strict_length or n < codec.length):
            raise FrameLengthError(f"{codec.name} (0x{can_id:03X}): length {n}, expected {codec.length}", can_id)
        if check_crc:
            crc = frame_crc(can_id, data[: codec.length])
            if crc != data[0]:
                raise CrcError(f"{codec.name} (0x{can_id:03X}): CRC 0x{data[0]:02X}, expected 0x{crc:02X}", can_id)
        values = codec.unpack(bytes(data[: codec.length]))
        cls = self._type_by_id[can_id]
        kwargs: dict[str, Any] = {"alive": int(values["AliveCounter"])}
        try:
            for fname, sig in _FIELD_SIGNALS[cls].items():
                if isinstance(sig, tuple):
                    kwargs[fname] = tuple(float(values[s]) for s in sig)
                else:
                    conv = _CONVERTERS.get(fname, float)
                    kwargs[fname] = conv(values[sig])
        except ValueError as exc:
            raise FrameError(f"{codec.name} (0x{can_id:03X}): invalid field value: {exc}", can_id) from None
        return cls(**kwargs)
