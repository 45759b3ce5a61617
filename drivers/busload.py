"""Worst-case CAN bus-load arithmetic (bit stuffing counted).

Classical CAN (Davis, Burns, Bril, Lukkien 2007, eq. 2): a frame with n data bytes takes at most
    C = g + 8 n + 13 + floor((g + 8 n - 1) / 4)  bit times,  g = 34 (11-bit ID) or 54 (29-bit ID),
including the 3-bit interframe space; the floor term is the worst-case dynamic stuffing.

CAN FD with bit-rate switch (ISO 11898-1:2015 frame layout), conservative worst case:
- nominal rate: SOF, ID, RRS, IDE, FDF, res, BRS (17 bits for an 11-bit ID, 36 for 29-bit)
  with floor((bits - 1) / 4) stuff bits; then CRC delimiter, ACK slot and delimiter, EOF, IFS
  (1 + 1 + 1 + 7 + 3 = 13 bits);
- data rate: ESI and DLC (5 bits), 8 n data bits with floor((5 + 8 n) / 4) stuff bits, the stuff
  count (4 bits) and the CRC (17 bits up to 16 data bytes, 21 above) with a fixed stuff bit
  every 4 bits plus one before the stuff count.

The classical layout at 1 kHz on 1 Mbit/s: the per-cycle frames take 605 bit times and every cycle
has room for one 3-byte frame more (85): STATUS (k mod 10 == 0), the heartbeat (5), the absolute
motor position ROBOT_MOTOR_ABS (2, 4, 6: drivers/motor_wire.py) or an event heartbeat in the
other five. The busiest cycle is 690 of 1000 bit times (69 %), with or without ROBOT_MOTOR_ABS.
"""

from __future__ import annotations

from dataclasses import dataclass

from drivers.errors import BusBudgetError
from drivers.codec import FrameDatabase
from drivers.schedule import Layout

FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def classical_frame_bits_worst(n_bytes: int, extended: bool = False) -> int:
    """Worst-case bit times of a classical CAN data frame (stuffing and 3-bit IFS included)."""
    if not 0 <= n_bytes <= 8:
        raise ValueError(f"classical CAN carries 0..8 data bytes, not {n_bytes}")
    g = 54 if extended else 34
    return g + 8 * n_bytes + 13 + (g + 8 * n_bytes - 1) // 4


def fd_frame_bits_worst(n_bytes: int, extended: bool = False) -> tuple[int, int]:
    """Worst-case (nominal-rate bits, data-rate bits) of a CAN FD frame with bit-rate switch."""
    if n_bytes not in FD_LENGTHS:
        raise ValueError(f"CAN FD carries one of {FD_LENGTHS} data bytes, not {n_bytes}")
    arbitration = 36 if extended else 17
    nominal = arbitration + (arbitration - 1) // 4 + 13
    crc_bits = 17 if n_bytes <= 16 else 21
    fixed_stuff = (4 + crc_bits + 3) // 4 + 1
    data = 5 + 8 * n_bytes + (5 + 8 * n_bytes) // 4 + 4 + crc_bits + fixed_stuff
    return nominal, data


def frame_time_worst_s(n_bytes: int, fd: bool, nominal_bitrate: float, data_bitrate: float | None = None,
                       extended: bool = False) -> float:
    """Worst-case duration on the bus of one frame, in seconds."""
    if not fd:
        return classical_frame_bits_worst(n_bytes, extended) / nominal_bitrate
    nominal, data = fd_frame_bits_worst(n_bytes, extended)
    return nominal / nominal_bitrate + data / (data_bitrate or nominal_bitrate)


@dataclass(frozen=True, slots=True)
class FrameLoad:
    name: str
    can_id: int
    length: int
    fd: bool
    period_cycles: int
    worst_time_us: float
    worst_bits_nominal_equiv: float  # duration expressed in nominal bit times


@dataclass(frozen=True, slots=True)
class BusLoadReport:
    layout: str
    cycle_hz: float
    nominal_bitrate: int
    data_bitrate: int | None
    frames: tuple[FrameLoad, ...]
    frames_per_cycle_worst: int
    frames_per_cycle_mean: float
    worst_cycle_bits: float  # nominal bit times in the busiest cycle
    mean_cycle_bits: float
    worst_load: float  # busiest cycle's share of the cycle, 0..1
    mean_load: float

    @property
    def headroom(self) -> float:
        return 1.0 - self.worst_load


def bus_load(db: FrameDatabase, layout: Layout, cycle_hz: float, nominal_bitrate: int,
             data_bitrate: int | None = None) -> BusLoadReport:
    """Load of one layout's frames in both directions at ``cycle_hz``.

    The busiest cycle holds every per-cycle frame, the periodic frames that share a phase, and an
    event frame (re-arm / E-stop heartbeat) wherever the schedule lets one go (Layout.event_slot):
    every frame either side can send in a cycle. The mean spreads each periodic frame over its
    period (events are rare and left out of it).
    """
    if cycle_hz <= 0 or nominal_bitrate <= 0:
        raise BusBudgetError(f"cycle rate {cycle_hz} Hz and bitrate {nominal_bitrate} bit/s must be positive")
    rows = []
    periods = [(n, 1, 0) for n in layout.robot_cycle_frames + layout.gateway_cycle_frames]
    periods += list(layout.periodic_frames)
    for name, period, _phase in periods:
        c = db.codec(name)
        fd = c.is_fd and layout.fd
        t = frame_time_worst_s(c.length, fd, nominal_bitrate, data_bitrate, c.is_extended)
        rows.append(FrameLoad(name, c.frame_id, c.length, fd, period, t * 1e6, t * nominal_bitrate))
    lcm = 1
    for _, period, _ in periods:
        lcm = lcm * period // _gcd(lcm, period)
    per_cycle, worst_cycles = [], []
    event_bits = {}
    for name in layout.event_frames:
        c = db.codec(name)
        fd = c.is_fd and layout.fd
        event_bits[name] = frame_time_worst_s(c.length, fd, nominal_bitrate, data_bitrate, c.is_extended) * nominal_bitrate
    for k in range(lcm):
        bits = sum(r.worst_bits_nominal_equiv for r, (_, p, ph) in zip(rows, periods) if k % p == ph % p)
        count = sum(1 for _, p, ph in periods if k % p == ph % p)
        per_cycle.append((bits, count))
        # an event frame that may go in k, unless its periodic instance is already there (it replaces it)
        extra = [event_bits[f] for f in layout.event_frames if layout.event_slot(k, f) and f not in layout.due(k)]
        worst_cycles.append((bits + max(extra, default=0.0), count + (1 if extra else 0)))
    cycle_bits = nominal_bitrate / cycle_hz
    worst_bits = max(b for b, _ in worst_cycles)
    mean_bits = sum(b for b, _ in per_cycle) / lcm
    return BusLoadReport(
        layout=layout.name, cycle_hz=cycle_hz, nominal_bitrate=nominal_bitrate,
        data_bitrate=data_bitrate if layout.fd else None, frames=tuple(rows),
        frames_per_cycle_worst=max(c for _, c in worst_cycles),
        frames_per_cycle_mean=sum(c for _, c in per_cycle) / lcm,
        worst_cycle_bits=worst_bits, mean_cycle_bits=mean_bits,
        worst_load=worst_bits / cycle_bits, mean_load=mean_bits / cycle_bits,
    )


def _gcd(a: int, b: int) -> int:
    while b:
        a, b = b, a % b
    return a


def check_bus_budget(report: BusLoadReport, max_load: float = 0.70) -> None:
    """Refuse a configuration whose busiest cycle exceeds ``max_load`` of the cycle."""
    if report.worst_load > max_load:
        raise BusBudgetError(
            f"bus budget exceeded: layout {report.layout} at {report.cycle_hz:g} Hz on "
            f"{report.nominal_bitrate} bit/s needs {report.worst_cycle_bits:.0f} bit times in its busiest "
            f"cycle of {report.nominal_bitrate / report.cycle_hz:.0f} = {100 * report.worst_load:.1f} % "
            f"worst-case load, above the {100 * max_load:.0f} % limit"
        )


def format_report(report: BusLoadReport) -> str:
    """Human-readable frame table and figures, as printed by ``elastic-hil bus-load``."""
    rate = f"{report.nominal_bitrate / 1e6:g} Mbit/s"
    if report.data_bitrate:
        rate += f" (data {report.data_bitrate / 1e6:g} Mbit/s)"
    lines = [f"layout {report.layout}: {report.cycle_hz:g} Hz cycle on {rate}",
             f"  {'frame':<20} {'id':>5} {'len':>3} {'fd':>3} {'every':>6} {'worst us':>9} {'bits':>6}"]
    for r in report.frames:
        lines.append(f"  {r.name:<20} 0x{r.can_id:03X} {r.length:>3} {'yes' if r.fd else 'no':>3} "
                     f"{r.period_cycles:>4} c {r.worst_time_us:>9.1f} {r.worst_bits_nominal_equiv:>6.1f}")
    lines.append(f"  frames per cycle: {report.frames_per_cycle_worst} in the busiest, "
                 f"{report.frames_per_cycle_mean:.1f} mean")
    lines.append(f"  worst-case bits per cycle: {report.worst_cycle_bits:.0f} busiest, {report.mean_cycle_bits:.1f} mean"
                 f" (of {report.nominal_bitrate / report.cycle_hz:.0f})")
    lines.append(f"  load: {100 * report.worst_load:.1f} % busiest cycle, {100 * report.mean_load:.1f} % mean;"
                 f" headroom {100 * report.headroom:.1f} %")
    return "\n".join(lines)
