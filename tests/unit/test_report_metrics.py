"""Report metrics: a synthetic step response with a known overshoot and a known superposed
vibration gives both back to 1 %; the naive estimate (11.7) is what its formula says."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from robot_model.description import load_robot_description, scaled_description
from elastic_hil.naive import filtered_difference, naive_with_torque_sensor, static_link_position
from elastic_hil.report import mismatch_text, model_mismatch, step_metrics

KR15 = Path(__file__).resolve().parents[2] / "configs" / "robots" / "kr15_2.yaml"


def _second_order_step(t: np.ndarray, t0: float, wn: float, zeta: float) -> np.ndarray:
    tt = np.clip(t - t0, 0.0, None)
    wd = wn * np.sqrt(1 - zeta**2)
    return 1 - np.exp(-zeta * wn * tt) * (np.cos(wd * tt) + zeta / np.sqrt(1 - zeta**2) * np.sin(wd * tt))


@pytest.mark.parametrize("zeta,f_vib_hz", [(0.5, 15.0), (0.3, 9.0), (0.7, 20.0)])  # the band is flat to 1 % over 7-21 Hz
def test_step_metrics_recover_a_known_overshoot_and_a_superposed_vibration_to_1_percent(zeta, f_vib_hz) -> None:
    t = np.arange(0.0, 5.0, 1e-3)
    y0, step, t0 = 0.5, 0.0873, 0.2
    amp = 0.008 * step  # within the 2 % settling band: the response settles, the vibration stays
    y = y0 + step * _second_order_step(t, t0, 2 * np.pi * 1.0, zeta) + amp * np.sin(2 * np.pi * f_vib_hz * t + 0.3)
    m = step_metrics(t, y, y0, y0 + step, t0, t0 + 0.02)
    overshoot = np.exp(-np.pi * zeta / np.sqrt(1 - zeta**2))  # of the second-order step response
    assert m["overshoot"] == pytest.approx(overshoot, rel=0.01)
    assert m["residual_vibration_p2p"] == pytest.approx(2 * amp, rel=0.01)
    assert m["vibration_window_s"] == pytest.approx(1.0, abs=0.01)
    # without the vibration: the same overshoot, and nothing left in the band
    clean = step_metrics(t, y0 + step * _second_order_step(t, t0, 2 * np.pi, zeta), y0, y0 + step, t0, t0 + 0.02)
    assert clean["overshoot"] == pytest.approx(overshoot, rel=0.01)
    assert clean["residual_vibration_p2p"] < 0.05 * 2 * amp


def test_the_step_itself_is_not_vibration() -> None:
    """The reviewer's case: a step whose 'residual vibration' was 111 % of the step."""
    t = np.arange(0.0, 2.0, 1e-3)
    y = 0.0873 * _second_order_step(t, 0.2, 20.0, 0.7)
    m = step_metrics(t, y, 0.0, 0.0873, 0.2, 0.22)
    assert m["residual_vibration_p2p"] < 0.01 * 0.0873
    assert 0.0 < m["settling_s"] < 0.5


def test_filtered_difference_of_a_ramp_is_its_slope_after_the_filter_settles() -> None:
    t = np.arange(0.0, 1.0, 1e-3)
    x = np.column_stack([2.0 * t, -0.5 * t])
    v = filtered_difference(x, 1e-3)
    assert v[0] == pytest.approx([0.0, 0.0])  # from rest
    assert v[-1] == pytest.approx([2.0, -0.5], rel=1e-6)


def test_naive_estimates_follow_their_formulas() -> None:
    desc = load_robot_description(KR15)
    theta = np.tile(desc.q_initial_rad, (5, 1))
    tau = np.tile([10.0, -500.0, 300.0], (5, 1))
    est = naive_with_torque_sensor(theta, tau, desc.K, 1e-3)
    assert np.allclose(est["q"], theta - tau / desc.K)  # q = theta - tau_J / K
    q = static_link_position(theta, desc.model, desc.K)
    import pinocchio as pin
    g = pin.computeGeneralizedGravity(desc.model, desc.model.createData(), q[0])
    assert np.allclose(q[0] + g / desc.K, theta[0], atol=1e-12)  # theta = q + K^-1 g(q)


def test_the_mismatch_is_stated_per_parameter_and_joint() -> None:
    truth = load_robot_description(KR15)
    nominal = scaled_description(truth, link_mass=1.05, stiffness=0.95, friction=np.array([0.8, 0.8, 1.0]))
    text = mismatch_text(model_mismatch(truth, nominal))
    assert text == "K -5 %, link mass +5 %, friction [-20, -20, +0] %"
