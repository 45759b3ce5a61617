"""The frame path's fast codec: one decoder and one encoder per frame ID, generated once at start from
the same compiled DBC codecs (``drivers.codec.MessageCodec``) that the reference ``FrameDatabase``
uses, for the gateway's cycle (decode + assembly was the largest stage of its own work).

What makes the reference slow per frame is generic work: a dict of signal values, a dict of keyword
arguments, a converter look-up per field, the CRC as a loop over the ID and data bytes. Here each
frame ID gets a straight-line function (Python source generated from its signal plan, compiled with
``compile``/``exec`` the way ``dataclasses`` builds ``__init__``): fixed shifts, masks and scales as
literals, enum members from tuples indexed by the raw value, and the CRC-8 (drivers/crc.py) as one
table look-up per data byte. The CRC register is linear over GF(2) in what is fed into it
(T[a ^ b] = T[a] ^ T[b] for the byte table T), so the CRC of a frame of m data bytes b_1..b_m is

    crc = (T^m[s_id] ^ 0xFF) ^ T^m[b_1] ^ T^(m-1)[b_2] ^ ... ^ T^1[b_m]

with s_id the register after the 2 ID bytes (a constant per frame ID) and T^e the table applied e
times: no loop, no carried register, one 256-byte table per position.

The reference stays the judge: anything the fast path does not take as valid (an unknown ID, a wrong
length, a CRC that does not match, an enum value outside its members, a value to encode beyond its
range or NaN, a tuple of the wrong length) goes to ``FrameDatabase.decode``/``encode``, which raises
(or saturates) exactly as it always did. So every error is classified, worded and counted by the
reference, and tests/unit/test_fast_frames.py checks that the fast path returns the same frames and bytes
as the reference for every frame type of both layouts over random payloads and the golden frames.
Only the gateway's strict mode is generated (CRC checked, exact length); other modes use the reference.

The packers that the per-cycle senders call (``packers``: the robot's SYNC and sensor frames, the gateway's
torque command) are drivers._native's FramePacker where the extension is built (drivers/native/frame_pack.cpp):
the generated packer's fast path in C (the same range checks, double arithmetic, round half to even, bits
and CRC), the generated packer itself for any argument it does not take (an enum, NaN, a value beyond its
range, a numpy scalar); tests/unit/test_fast_frames.py checks the two give the same bytes or the same error. The
speed-up is measured by tests/benchmarks/bench_robot_frames.py.
"""

from __future__ import annotations

import dataclasses
import enum
import sys
from typing import Any, Callable

from drivers.crc import CRC8_INIT, CRC8_XOROUT, _TABLE

try:  # the per-cycle frames' packer in C (drivers/native/frame_pack.cpp); absent in a checkout without .ci/setup
    from drivers import _native
except ImportError:
    _native = None
if _native is not None and not hasattr(_native, "FramePacker"):  # built before the packer existed
    print("drivers: the native extension predates FramePacker (rebuild: bash .ci/setup); frames pack in Python",
          file=sys.stderr)
    _native = None
from drivers.frames import (
    ALIVE_MODULO, FRAME_TYPES, _CONVERTERS, _FIELD_SIGNALS, GatewayState, RobotFault, RobotMode, TypedFrame,
    WatchdogState,
)
from drivers.codec import FrameDatabase, MessageCodec, SignalLayout

# enum fields: their members by raw value (None where the value is not a member: the reference raises)
_ENUM_FIELDS: dict[str, type] = {"mode": RobotMode, "faults": RobotFault, "watchdog": WatchdogState,
                                 "state": GatewayState}
_BOOL_FIELDS = frozenset(f for f, c in _CONVERTERS.items() if c is bool)


def _table_powers(max_e: int) -> list[bytes]:
    """T^0 .. T^max_e as 256-byte tables (T^0 the identity)."""
    powers = [bytes(range(256))]
    for _ in range(max_e):
        prev = powers[-1]
        powers.append(bytes(_TABLE[x] for x in prev))
    return powers


def _id_state(can_id: int) -> int:
    """The CRC register after the 2 ID bytes (drivers.crc.frame_crc's 'data ID')."""
    crc = CRC8_INIT
    for byte in (can_id & 0xFF, (can_id >> 8) & 0xFF):
        crc = _TABLE[crc ^ byte]
    return crc


def _members(cls: type, bits: int) -> tuple[Any, ...]:
    out = []
    for v in range(1 << bits):
        try:
            out.append(cls(v))
        except ValueError:
            out.append(None)
    return tuple(out)


class _Gen:
    """Builds the source of one function; constants go into its namespace under generated names."""

    def __init__(self) -> None:
        self.ns: dict[str, Any] = {}

    def const(self, value: Any) -> str:
        name = f"_c{len(self.ns)}"
        self.ns[name] = value
        return name


def _crc_expr(g: _Gen, can_id: int, length: int, byte: Callable[[int], str], powers: list[bytes]) -> str:
    """The frame's CRC as one expression over its data bytes 1..length-1 (``byte(i)``: the i-th byte)."""
    m = length - 1
    terms = [str(powers[m][_id_state(can_id)] ^ CRC8_XOROUT)]
    for i in range(1, length):
        terms.append(f"{g.const(powers[m - i + 1])}[{byte(i)}]")
    return " ^ ".join(terms)


def _raw_expr(s: SignalLayout, word: str = "w") -> str:
    mask = (1 << s.length_bits) - 1
    if s.signed:  # two's complement: shift the sign bit's half-range up, mask, shift back
        half = 1 << (s.length_bits - 1)
        return f"((({word} >> {s.start_bit}) + {half}) & {mask}) - {half}"
    return f"({word} >> {s.start_bit}) & {mask}"


def _value_expr(s: SignalLayout, raw: str) -> str:
    """MessageCodec.unpack's arithmetic on the raw value, literally (repr of a float round-trips)."""
    if s.is_integer:
        scale, offset = int(s.scale), int(s.offset)
        return raw if (scale, offset) == (1, 0) else f"({raw}) * {scale} + {offset}"
    if s.offset == 0.0 and s.scale > 0.0:  # x + 0.0 == x unless x is -0.0, which raw * scale > 0 is never
        return f"({raw}) * {s.scale!r}"
    return f"({raw}) * {s.scale!r} + {s.offset!r}"


def _pack_slots(codec: MessageCodec) -> dict[str, tuple[int, int, float, float, float, float]]:
    """MessageCodec.pack's plan by signal: (start bit, mask, lo, hi, scale, offset); within [lo, hi] a value
    is packed as round((v - offset) / scale), outside it the reference saturates or raises."""
    return {name: (start, mask, lo, hi, scale, offset) for name, start, mask, lo, hi, scale, offset, _s in codec._pack_plan}


def _covered(cls: type) -> set[str]:
    """The signals that the frame type's alive and fields set."""
    out = {"AliveCounter"}
    for sig in _FIELD_SIGNALS[cls].values():
        out.update(sig if isinstance(sig, tuple) else (sig,))
    return out


def _const_word(codec: MessageCodec, cls: type) -> int:
    """The bits of the signals that no field sets: 0 as MessageCodec.pack takes it."""
    word, covered = 0, _covered(cls)
    for name, (start, mask, lo, hi, scale, offset) in _pack_slots(codec).items():
        if name not in covered:
            raw = int(round((0 - offset) / scale)) if lo <= 0 <= hi else codec.signal(name).to_raw(0)[0]
            word |= (raw & mask) << start
    return word


def _native_packer(codec: MessageCodec, cls: type, fallback: Callable[..., tuple[int, bytes]]) -> Any:
    """drivers._native's FramePacker of this frame type (drivers/native/frame_pack.cpp): the generated
    packer's fast path in C, the generated packer itself for everything else; None where not built."""
    if _native is None:
        return None
    plan = _pack_slots(codec)
    arity, slots = [], []
    for sig in _FIELD_SIGNALS[cls].values():
        names = sig if isinstance(sig, tuple) else (sig,)
        arity.append(len(sig) if isinstance(sig, tuple) else 0)
        slots += [plan[s] for s in names]
    return _native.FramePacker(codec.frame_id, _const_word(codec, cls).to_bytes(codec.length, "little"),
                               plan["AliveCounter"], arity, slots, bytes(_TABLE), _id_state(codec.frame_id),
                               CRC8_XOROUT, ALIVE_MODULO, fallback)


class FastFrames:
    """``decode(can_id, data)`` and ``encode(frame)`` with the results of ``FrameDatabase.decode`` (strict:
    CRC checked, exact length) and ``FrameDatabase.encode`` (saturating), generated per frame ID."""

    def __init__(self, db: FrameDatabase, native: bool = True) -> None:
        self.db = db
        self._powers = _table_powers(max(c.length for c in db.codecs_by_id.values()))
        self.decoders: dict[int, Callable[[bytes | bytearray], TypedFrame]] = {}
        self.encoders: dict[type, Callable[[TypedFrame], tuple[int, bytes]]] = {}
        # pack_<NAME>(alive, *fields in the dataclass's order) -> (CAN ID, data): encode without a frame object;
        # drivers._native's FramePacker where built and native (the generated one's fast path in C, the same
        # bytes), else the generated pack_<NAME> itself (kept in python_packers either way). The per-cycle
        # senders (the robot's frames, the gateway's command) take these; encode(frame) stays generated Python
        self.packers: dict[type, Callable[..., tuple[int, bytes]]] = {}
        self.python_packers: dict[type, Callable[..., tuple[int, bytes]]] = {}
        self.sources: dict[str, str] = {}  # name -> generated source, for reading and the tests
        for name, cls in FRAME_TYPES.items():
            codec = db.codecs_by_name[name]
            self.decoders[codec.frame_id] = self._compile(f"decode_{name}", *self._decoder_source(codec, cls))
            self.encoders[cls] = self._compile(f"encode_{name}", *self._encoder_source(codec, cls))
            ns = self.encoders[cls].__globals__
            self.python_packers[cls] = ns[f"pack_{name}"]
            # encode_<NAME>(frame) keeps the generated packer: the FramePacker holds that function (its
            # fallback); it is not put into the function's own namespace (a reference cycle for the
            # collector to break, where nothing needs it)
            fast = _native_packer(codec, cls, ns[f"pack_{name}"]) if native else None
            self.packers[cls] = fast if fast is not None else self.python_packers[cls]
        self.native = native and _native is not None

    def decode(self, can_id: int, data: bytes | bytearray) -> TypedFrame:
        """= ``FrameDatabase.decode(can_id, bytes(data))``: the same frame, or the same ``FrameError``."""
        dec = self.decoders.get(can_id)
        if dec is None:
            return self.db.decode(can_id, bytes(data))
        return dec(data)

    @classmethod
    def of(cls, db: FrameDatabase) -> "FastFrames":
        """The one FastFrames of ``db`` (generated on first use; the assembler and the gateway share it)."""
        # kept on the database itself: a cycle (db -> codec -> db) the collector frees with the database,
        # where a cache keyed by it would keep every database ever made (its values refer to their keys)
        fast = db.__dict__.get("_fast_frames")
        if fast is None:
            fast = db.__dict__["_fast_frames"] = cls(db)
        return fast

    def encode(self, frame: TypedFrame) -> tuple[int, bytes]:
        """= ``FrameDatabase.encode(frame)``: the same (CAN ID, data)."""
        return self.encoders[type(frame)](frame)

    def _compile(self, fname: str, source: str, ns: dict[str, Any]) -> Callable[..., Any]:
        self.sources[fname] = source
        exec(compile(source, f"<drivers.fast_frames {fname}>", "exec"), ns)  # noqa: S102 (our own generated code)
        return ns[fname]

    # ---- decode ------------------------------------------------------------------------------
    def _decoder_source(self, codec: MessageCodec, cls: type) -> tuple[str, dict[str, Any]]:
        g = _Gen()
        cid, n = codec.frame_id, codec.length
        ref = g.const(lambda data, _cid=cid, _db=self.db: _db.decode(_cid, bytes(data)))
        lines = [f"def decode_{codec.name}(data):",
                 f"    if len(data) != {n} or data[0] != ({_crc_expr(g, cid, n, lambda i: f'data[{i}]', self._powers)}):",
                 f"        return {ref}(data)  # the reference raises the error, worded as always",
                 "    w = _from_bytes(data, 'little')"]
        args = [_value_expr(codec.signal("AliveCounter"), _raw_expr(codec.signal("AliveCounter")))]
        for fname, sig in _FIELD_SIGNALS[cls].items():
            if isinstance(sig, tuple):
                parts = []
                for sname in sig:
                    s = codec.signal(sname)
                    v = _value_expr(s, _raw_expr(s))
                    parts.append(v if not s.is_integer else f"float({v})")
                args.append("(" + ", ".join(parts) + ",)")
                continue
            s = codec.signal(sig)
            v = _value_expr(s, _raw_expr(s))
            if fname in _ENUM_FIELDS or fname == "joint":
                if not s.is_integer or s.signed or (int(s.scale), int(s.offset)) != (1, 0):
                    raise ValueError(f"{codec.name}.{sig}: an enum field needs a plain unsigned integer signal")
                members = _members(_ENUM_FIELDS[fname], s.length_bits) if fname in _ENUM_FIELDS else tuple(
                    j if 1 <= j <= 3 else None for j in range(1 << s.length_bits))  # frames._joint_number
                var = f"_{fname}"
                lines.append(f"    {var} = {g.const(members)}[{v}]")
                lines.append(f"    if {var} is None:")
                lines.append(f"        return {ref}(data)")
                args.append(var)
            elif fname in _BOOL_FIELDS:
                args.append(f"({v}) != 0")
            elif _CONVERTERS.get(fname) is int:
                args.append(v if s.is_integer else f"int({v})")
            elif fname in _CONVERTERS:
                raise ValueError(f"{codec.name}.{fname}: no fast conversion for this field")
            else:  # float
                args.append(v if not s.is_integer else f"float({v})")
        lines.append(f"    return {g.const(cls)}({', '.join(args)})")
        g.ns["_from_bytes"] = int.from_bytes
        return "\n".join(lines) + "\n", g.ns

    # ---- encode ------------------------------------------------------------------------------
    def _encoder_source(self, codec: MessageCodec, cls: type) -> tuple[str, dict[str, Any]]:
        """MessageCodec.pack's fast path (every value within its plan's range) on the frame's fields;
        anything else (NaN, beyond the range, a tuple of the wrong length, a value that is not a
        plain number, bool or enum) is the reference's ``FrameDatabase.encode`` of the same frame.
        Two functions: ``pack_<NAME>(alive, *fields)`` (no frame object built) and ``encode_<NAME>(frame)``."""
        g = _Gen()
        cid, n = codec.frame_id, codec.length
        fields = list(_FIELD_SIGNALS[cls])
        names = [f.name for f in dataclasses.fields(cls)]
        if names != ["alive", *fields]:  # the packer builds cls(*args) for the reference
            raise ValueError(f"{cls.__name__}: fields {names}, expected alive, {fields}")
        ref = g.const(lambda *args, _cls=cls, _encode=self.db.encode: _encode(_cls(*args)))
        plan = _pack_slots(codec)
        params = ", ".join(["alive"] + [f"f_{f}" for f in fields])
        lines = [f"def pack_{codec.name}({params}):"]
        terms: list[str] = []

        def packed(sname: str, value: str) -> None:
            start, mask, lo, hi, scale, offset = plan[sname]
            var = f"r_{sname}"
            lines.append(f"    if not ({lo!r} <= {value} <= {hi!r}):  # also NaN")
            lines.append(f"        return {ref}({params})")
            # (v - 0.0) / 1.0 is v exactly (also for -0.0 and ints, which Python divides as floats)
            shifted = value if offset == 0.0 else f"({value} - {offset!r})"
            lines.append(f"    {var} = _int(_round({shifted if scale == 1.0 else f'{shifted} / {scale!r}'}))")
            terms.append(f"(({var} & {mask}) << {start})")

        lines.append(f"    a = alive % {ALIVE_MODULO}")
        packed("AliveCounter", "a")
        for fname, sig in _FIELD_SIGNALS[cls].items():
            if isinstance(sig, tuple):
                lines.append(f"    if len(f_{fname}) != {len(sig)}:")
                lines.append(f"        return {ref}({params})  # the reference raises, naming the field")
                for i, sname in enumerate(sig):
                    lines.append(f"    v_{sname} = _float(f_{fname}[{i}])")
                    packed(sname, f"v_{sname}")
            else:
                # FrameDatabase.encode_checked: bool and enum values go in as int; plain numbers as they are
                lines.append(f"    v_{fname} = f_{fname}")
                lines.append(f"    if v_{fname}.__class__ is bool or isinstance(v_{fname}, _Enum):")
                lines.append(f"        v_{fname} = _int(v_{fname})")
                lines.append(f"    elif v_{fname}.__class__ not in (int, float):")
                lines.append(f"        return {ref}({params})")
                packed(sig, f"v_{fname}")
        const_word = _const_word(codec, cls)
        lines.append(f"    w = {' | '.join(terms + [str(const_word)])}")
        crc = _crc_expr(g, cid, n, lambda i: f"((w >> {8 * i}) & 255)", self._powers)
        lines.append(f"    return {cid}, (w | ({crc})).to_bytes({n}, 'little')")
        lines.append("")
        lines.append(f"def encode_{codec.name}(frame):")
        lines.append(f"    return pack_{codec.name}({', '.join(['frame.alive'] + [f'frame.{f}' for f in fields])})")
        g.ns.update(_int=int, _round=round, _float=float, _Enum=enum.Enum)
        return "\n".join(lines) + "\n", g.ns
