"""The robot's fault bits reach the estimate: a saturated accelerometer flags the sample,
and observer (12) takes q'' from the link row of model (1) instead of the clipped reading in (11)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from robot_model.description import load_robot_description
from elastic_hil.app import run_in_process
from elastic_hil.report import load_run
from elastic_hil.scenario import load_scenario
from gateway.runtime.update import accelerometer_at_full_scale, model_link_acceleration
from gateway.estimation.observer import initial_state_from_rest

KR15 = Path(__file__).resolve().parents[2] / "configs" / "robots" / "kr15_2.yaml"


def test_model_link_acceleration_is_zero_in_the_static_equilibrium_of_model_1() -> None:
    desc = load_robot_description(KR15)
    theta = desc.q_initial_rad + np.array([0.1, 0.2, -0.3])
    xi = initial_state_from_rest(theta, desc.K, desc.model)  # K (theta - q) = g(q), velocities 0
    ddq = model_link_acceleration(desc.model, desc.model.createData(), xi, desc.K, desc.D)
    assert np.max(np.abs(ddq)) < 1e-8
    # a torsion beyond the static one accelerates the link: M(q) q'' = K delta_extra
    xi2 = xi.copy()
    xi2[0] += 1e-4
    ddq2 = model_link_acceleration(desc.model, desc.model.createData(), xi2, desc.K, desc.D)
    assert ddq2[0] > 0.1


def test_a_reading_at_full_scale_is_flagged() -> None:
    assert accelerometer_at_full_scale(np.array([0.0, 39.2, 1.0]), 39.2, 1e-4)
    assert accelerometer_at_full_scale(np.array([0.0, 0.0, -39.2]), 39.2, 1e-4)
    assert not accelerometer_at_full_scale(np.array([0.0, 9.81, 39.0]), 39.2, 1e-4)


def test_a_saturated_accelerometer_flags_samples_and_the_observer_stays_bounded(tmp_path: Path) -> None:
    # +-1 m/s^2: the gravity axis clips, the robot reports ACCEL_SATURATED in its ROBOT_STATUS
    start, end = 250, 600
    sc = load_scenario("observer_short")
    robot = dict(sc.robot_mapping, faults=[{"kind": "accel_saturation", "start": start, "end": end,
                                            "range_mps2": 1.0}])
    sc = replace(sc, robot_mapping=robot, run_s=0.8)
    out = tmp_path / "run.mcap"
    r = run_in_process(sc.robot_config(), sc.gateway_config(), 800, out)
    assert r.gateway.state.value == "ACTIVE"
    flagged, flags = {}, {}
    with open(out, "rb") as f:
        for _s, ch, msg in make_reader(f).iter_messages(topics=["/estimate", "/measurement"]):
            o = json.loads(msg.data)
            if ch.topic == "/estimate":
                flagged[o["cycle"]] = o["acc_flagged"]
            else:
                flags[o["cycle"]] = o["flags"]
    # the bit arrives with the status of the first saturated cycle (every 10 cycles) and holds until
    # a status without it: every sample in the window is flagged, none well before or after
    assert all(flagged[k] for k in range(start + 11, end))
    assert not any(flagged[k] for k in range(0, start))
    assert not any(flagged[k] for k in range(end + 25, 800))
    assert all(flags[k] & 512 for k in range(start + 11, end))  # SampleFlag.ACCEL_SATURATED on /measurement
    run = load_run(out)
    window = (run.cycle >= start) & (run.cycle < end + 50)
    err = np.abs(run.est["dq"] - run.truth["dq"])[window]
    assert np.all(np.isfinite(err))
    # the clipped reading fed into (11) gives 0.17 rad/s on joint 3 in this window; the model's q'' 0.08
    assert err.max() < 0.12, err.max(axis=0)
