"""Bus-load arithmetic and the budget the contract promises."""

from __future__ import annotations

import pytest

from drivers.busload import bus_load, check_bus_budget, classical_frame_bits_worst, fd_frame_bits_worst
from drivers.errors import BusBudgetError
from drivers.frames import CLASSICAL, FD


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
