"""The bus schedule holds with events: a re-arm or E-stop heartbeat never lands in a cycle that
already carries ROBOT_STATUS (that cycle would need 775 of 1000 bit times, over the 70 % budget),
and the bus-load model counts every frame either side can send in a cycle."""

from __future__ import annotations

import pytest

from drivers.busload import bus_load, check_bus_budget
from drivers.schedule import CLASSICAL, FD
from drivers.codec import FrameDatabase
from elastic_hil.app import run_in_process
from tests.integration.test_gateway_runtime import _configs


def test_an_event_slot_is_a_cycle_without_another_periodic_frame() -> None:
    slots = [k for k in range(20) if FD.event_slot(k, "GW_HEARTBEAT")]
    assert slots == [k for k in range(20) if k % 10 != 0]
    # classical: ROBOT_MOTOR_ABS takes cycles 2, 4, 6 of ten; an event still waits one cycle at most
    slots = [k for k in range(20) if CLASSICAL.event_slot(k, "GW_HEARTBEAT")]
    assert slots == [k for k in range(20) if k % 10 not in (0, 2, 4, 6)]


def test_the_model_counts_the_event_heartbeat_where_the_schedule_lets_it_go() -> None:
    db = FrameDatabase()
    report = bus_load(db, CLASSICAL, 1000, 1_000_000)
    check_bus_budget(report)
    heartbeat = next(r.worst_bits_nominal_equiv for r in report.frames if r.name == "GW_HEARTBEAT")
    status = next(r.worst_bits_nominal_equiv for r in report.frames if r.name == "ROBOT_STATUS")
    per_cycle = sum(r.worst_bits_nominal_equiv for r in report.frames if r.period_cycles == 1)
    # with the event heartbeat in a plain cycle (a sixth frame) the model's busiest cycle is 690 bits
    assert report.worst_cycle_bits == pytest.approx(per_cycle + max(heartbeat, status)) == pytest.approx(690)
    assert report.frames_per_cycle_worst == 6
    # the cycle the old gateway made (re-arm heartbeat beside STATUS) is what the slot rule prevents
    assert per_cycle + status + heartbeat == pytest.approx(775) and (per_cycle + status + heartbeat) / 1000 > 0.70


def test_estop_and_rearm_requested_in_status_cycles_send_their_heartbeats_in_the_next_slot() -> None:
    rc, gc = _configs()
    sent: list[tuple[int | None, bool, bool]] = []

    def hook(k, robot, gateway, stop) -> None:
        if k == 0:
            original = gateway._send_heartbeat

            def recording(cycle, rearm=False, estop=False):  # the gateway's own sends, recorded
                sent.append((cycle, rearm, estop))
                original(cycle, rearm=rearm, estop=estop)
            gateway._send_heartbeat = recording
        if k == 200:
            gateway.request("estop")
        if k == 300:  # the E-stop latches: a reset first, then the arm
            gateway.request("reset")
            gateway.request("arm")

    r = run_in_process(rc, gc, 420, lockstep=True, robot_hook=hook)
    in_cycles = [s for s in sent if s[0] is not None]
    assert all(k % 10 != 0 for k, _, _ in in_cycles)  # never beside STATUS
    assert (201, False, True) in in_cycles  # E-stop requested in cycle 200: sent in 201
    assert (301, True, False) in in_cycles  # arm applied in cycle 300: the re-arm goes in 301
    assert r.gateway.state.value == "ACTIVE" and r.robot.stats.watchdog_trips >= 0
