"""Bus-load arithmetic and the budget the contract promises."""

from __future__ import annotations

import pytest

from drivers.busload import bus_load, check_bus_budget, classical_frame_bits_worst, fd_frame_bits_worst
from drivers.errors import BusBudgetError
from drivers.schedule import CLASSICAL, FD


def test_classical_worst_case_bits_match_the_published_figures() -> None:
    # Davis et al. 2007: 8-byte standard frame 135 bit times, 0-byte 55 (47 + 8n + stuffing)
    assert classical_frame_bits_worst(8) == 135
    assert classical_frame_bits_worst(0) == 55
    assert classical_frame_bits_worst(8, extended=True) == 160
    with pytest.raises(ValueError):
        classical_frame_bits_worst(9)


def test_fd_frame_is_longer_than_its_unstuffed_bits() -> None:
    nominal, data = fd_frame_bits_worst(64)
    assert nominal == 17 + 4 + 13
    assert data > 5 + 8 * 64 + 4 + 21  # stuffing counted
    with pytest.raises(ValueError):
        fd_frame_bits_worst(9)


def test_default_classical_layout_fits_70_percent_at_1khz(db) -> None:
    rep = bus_load(db, CLASSICAL, 1000, 1_000_000)
    assert rep.worst_cycle_bits == 95 + 135 + 125 + 125 + 125 + 85  # SYNC, POS, TORQUE, ACC, CMD, STATUS
    assert rep.worst_load <= 0.70
    assert rep.frames_per_cycle_worst == 6
    check_bus_budget(rep)


def test_fd_layout_carries_six_joints_within_budget(db) -> None:
    assert FD.joints == 6
    rep = bus_load(db, FD, 1000, 1_000_000, 2_000_000)
    assert rep.worst_load <= 0.70


def test_over_budget_is_refused_with_the_numbers(db) -> None:
    rep = bus_load(db, CLASSICAL, 2000, 1_000_000)
    with pytest.raises(BusBudgetError, match=r"138\.0 % worst-case load, above the 70 % limit"):
        check_bus_budget(rep)


def test_the_absolute_position_frame_does_not_make_the_busiest_cycle_busier(db) -> None:
    """ROBOT_MOTOR_ABS takes cycles an event heartbeat could have taken, and is no longer
    than one: the worst case stays 690 of 1000 bit times; without the frame it is the same."""
    from dataclasses import replace

    from drivers.busload import format_report

    rep = bus_load(db, CLASSICAL, 1000, 1_000_000)
    without = replace(CLASSICAL, periodic_frames=tuple(p for p in CLASSICAL.periodic_frames if p[0] != "ROBOT_MOTOR_ABS"))
    before = bus_load(db, without, 1000, 1_000_000)
    print("\n" + format_report(rep))
    assert rep.worst_cycle_bits == before.worst_cycle_bits == 690
    ab = next(r for r in rep.frames if r.name == "ROBOT_MOTOR_ABS")
    assert ab.worst_bits_nominal_equiv <= next(r.worst_bits_nominal_equiv for r in rep.frames if r.name == "GW_HEARTBEAT")
    assert rep.mean_cycle_bits == pytest.approx(before.mean_cycle_bits + 3 * ab.worst_bits_nominal_equiv / 10)
    assert not any(CLASSICAL.event_slot(k, "GW_HEARTBEAT") for k in range(10) if "ROBOT_MOTOR_ABS" in CLASSICAL.due(k))
