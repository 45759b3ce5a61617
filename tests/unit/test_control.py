"""Controllers: Albu-Schaeffer and Hirzinger's conditions and Lyapunov function, De Luca's (13) vs motor PD."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from robot_model.description import load_robot_description, scaled_description
from gateway.control.controllers import (
    AlbuSchaefferController, ControlInput, UnsafeGainError, albu_gains_for_bandwidth, albu_state_gain,
    bandwidth, check_albu_schaeffer_gains, closed_loop_poles, full_state_gains, gravity_stiffness_bound,
    lyapunov_18, min_damping, motor_pd_for_bandwidth,
)
from gateway.runtime.update import EstimationControl, EstimationSettings
from gateway.control.design import ControllerSettings
from gateway.control.moves import MoveSpec
from virtual_robot.plant import ElasticJointPlant, PlantState, joint_torque, rest_state
from virtual_robot.sensors import SensorModel

ROBOTS = Path(__file__).resolve().parents[2] / "configs" / "robots"


@pytest.fixture(scope="module")
def kr15():
    return load_robot_description(ROBOTS / "kr15_2.yaml")


@pytest.fixture(scope="module")
def lwr():
    return load_robot_description(ROBOTS / "lwr_axis2.yaml")


def test_gravity_stiffness_bound_of_the_lwr_is_g_max(lwr) -> None:
    # g(q) = g_max cos(q) about a horizontal axis: ||dg/dq|| <= g_max = 105.1 N m (Table 1)
    alpha = gravity_stiffness_bound(lwr.model, lwr.q_lower_rad, lwr.q_upper_rad)
    assert alpha == pytest.approx(105.1 * 1.05, rel=0.01)


def test_unsafe_gains_are_refused_naming_the_condition() -> None:
    K, D = np.array([1.4e4]), np.array([0.1075])
    ok = dict(kP=np.array([5000.0]), kD=np.array([800.0]), kT=np.array([2e4]), kS=np.array([2e4 * 0.1075 / 1.4e4]))
    check_albu_schaeffer_gains(K, D, alpha=110.0, **ok)
    with pytest.raises(UnsafeGainError, match=r"\(36\) needs k_D > .* k_D = 800"):
        check_albu_schaeffer_gains(K, D, alpha=110.0, **{**ok, "kS": np.array([50.0])})
    with pytest.raises(UnsafeGainError, match=r"\(27\) needs alpha < k k_P"):
        check_albu_schaeffer_gains(K, D, alpha=110.0, **{**ok, "kP": np.array([150.0])})
    with pytest.raises(UnsafeGainError, match=r"\(24\) needs k \+ k_T > 0"):
        check_albu_schaeffer_gains(K, D, alpha=110.0, **{**ok, "kT": np.array([-2e4])})


def test_designed_gains_meet_the_bandwidth_and_all_conditions(lwr) -> None:
    B, K, D = lwr.B[0], lwr.K[0], lwr.D[0]
    m = 10.277
    alpha = 105.1 * 1.05
    kP, kD, kT, kS = albu_gains_for_bandwidth(B, K, D, m, 15.0, alpha)
    check_albu_schaeffer_gains(np.array([K]), np.array([D]), np.array([kP]), np.array([kD]), np.array([kT]),
                               np.array([kS]), alpha)
    p_sf = closed_loop_poles(B, K, D, m, albu_state_gain(K, kP, kD, kT, kS))
    kp, kd = motor_pd_for_bandwidth(B, K, D, m, 15.0)
    p_pd = closed_loop_poles(B, K, D, m, np.array([kp, 0, kd, 0]))
    assert bandwidth(p_sf) == pytest.approx(15.0, rel=1e-3) and bandwidth(p_pd) == pytest.approx(15.0, rel=1e-3)
    assert min_damping(p_sf) > min_damping(p_pd) + 0.3  # state feedback damps the elastic mode


def test_full_state_pole_placement_puts_the_slowest_poles_at_30_rad_s(kr15) -> None:
    k = full_state_gains(kr15.B[0], kr15.K[0], kr15.D[0], 58.9, 30.0)
    p = closed_loop_poles(kr15.B[0], kr15.K[0], kr15.D[0], 58.9, k)
    assert bandwidth(p) == pytest.approx(30.0, rel=1e-6)
    assert min_damping(p) >= 0.7 - 1e-9


@pytest.mark.parametrize("start", [(0.3, 0.0, 0.0, 0.0), (-0.4, 0.2, 0.5, -0.3), (0.0, -0.5, -2.0, 1.0)])
def test_albu_schaeffer_lyapunov_function_never_increases_and_q_converges(lwr, start) -> None:
    """V of (18) along the closed loop (13)+(14) with gravity; q2 -> q2d (regulation)."""
    q0, dq0, th_off, dth0 = start
    # some spring damping so V strictly decreases; no torque limit: (14) has none in the proof
    desc = lwr.with_changes(D=np.array([5.0]), torque_limit_nm=np.array([1e9]))
    alpha = gravity_stiffness_bound(desc.model, desc.q_lower_rad, desc.q_upper_rad)
    kP, kD, kT, kS = albu_gains_for_bandwidth(desc.B[0], desc.K[0], desc.D[0], 10.277, 15.0, alpha)
    ctrl = AlbuSchaefferController(desc.model, desc.K, np.array([kP]), np.array([kD]), np.array([kT]), np.array([kS]))
    plant = ElasticJointPlant(desc, cycle_hz=10_000.0, substeps=1, friction_enabled=False)
    rest = rest_state(desc, np.array([q0]))
    plant.state = PlantState(rest.q.copy(), rest.theta + th_off * 1e-2, np.array([dq0]), np.array([dth0]))
    q2d = np.array([0.2])
    q1d, _ = ctrl.reference(q2d)
    data = desc.model.createData()
    V = []
    for _ in range(40_000):  # 4 s
        s = plant.state
        xi = np.concatenate([s.theta, s.q, s.dtheta, s.dq])
        V.append(lyapunov_18(desc.model, data, desc.B, desc.K, ctrl.kP, ctrl.kT, s.theta, s.q, s.dtheta, s.dq, q1d, q2d))
        tau = ctrl(ControlInput(xi, s.theta, np.zeros(1), np.zeros(4), np.zeros(1), q2d))
        plant.step_cycle(tau)
    V = np.asarray(V)
    rises = np.diff(V)
    assert V[0] > 0.1
    assert np.max(rises) <= 1e-6 * V[0]  # sampling at 10 kHz: increases only at integration-error level
    assert V[-1] < 1e-3 * V[0]
    assert abs(plant.state.q[0] - q2d[0]) < 1e-3


def _closed_loop(kind: str, desc, nominal, move: MoveSpec, seed: int = 1):
    plant = ElasticJointPlant(desc)
    sensors = SensorModel(desc, seed=seed, noise=True)
    ec = EstimationControl(nominal, EstimationSettings(1e-3, ControllerSettings(kind), move=move))
    rec = {k: [] for k in ("q", "q_d", "x", "xi", "torsion")}
    for k in range(int(move.total_s * 1000)):
        s = plant.state
        tj = joint_torque(desc.K, desc.D, s.q, s.theta, s.dq, s.dtheta)
        _, r = sensors.sample(k, s.t_s, s.q, s.theta, s.dq, s.dtheta, plant.ddq, tj, plant.tau_m_applied)
        res = ec.step(k, r.theta, r.tau_j, r.acc)
        rec["q"].append(s.q.copy())
        rec["q_d"].append(res.q_d.copy())
        rec["x"].append(np.concatenate([s.theta, s.q, s.dtheta, s.dq]))
        rec["xi"].append(res.estimate.xi)
        plant.step_cycle(res.tau_cmd)
    return {k: np.asarray(v) for k, v in rec.items()}


def _metrics(rec, move: MoveSpec) -> dict[str, float]:
    j = move.joint - 1
    end = int(round((move.start_s + move.duration_s) * 1000))
    q = rec["q"][:, j]
    target = rec["q_d"][-1, j]
    return {"residual_p2p": float(np.ptp(q[end:end + 1000])),
            "overshoot": float(max(0.0, (q.max() - target) / move.amplitude_rad))}


MOVE_30 = MoveSpec(1, np.deg2rad(30.0), 0.6, 0.2, 2.0)


def test_full_state_control_beats_motor_pd_at_equal_bandwidth(kr15) -> None:
    """De Luca (13) vs the motor PD, both with slowest closed-loop poles at 30 rad/s, on the 30 deg move.
    The gateway's nominal model is off on purpose: link masses +5 %, stiffness -5 %, friction -20 %."""
    nominal = scaled_description(kr15, link_mass=1.05, stiffness=0.95, friction=0.8)
    fs = _metrics(_closed_loop("full_state", kr15, nominal, MOVE_30), MOVE_30)
    pd = _metrics(_closed_loop("motor_pd", kr15, nominal, MOVE_30), MOVE_30)
    ratio = pd["residual_p2p"] / fs["residual_p2p"]
    print(f"\nresidual vibration p2p: full-state {fs['residual_p2p']:.2e} rad, motor PD {pd['residual_p2p']:.2e} rad, "
          f"ratio {ratio:.1f}; overshoot {fs['overshoot']:.2%} vs {pd['overshoot']:.2%}")
    assert ratio >= 5.0
    assert fs["overshoot"] <= pd["overshoot"]


@pytest.mark.parametrize("amplitude_deg, duration_s", [(5.0, 0.3), (30.0, 0.6)])
def test_implementable_observer_errors_on_the_joint1_moves(kr15, amplitude_deg: float, duration_s: float) -> None:
    move = MoveSpec(1, np.deg2rad(amplitude_deg), duration_s, 0.2, 1.5)
    rec = _closed_loop("full_state", kr15, kr15, move)
    e = (rec["xi"] - rec["x"])[100:]
    x = rec["x"]
    rms = lambda v: float(np.sqrt(np.mean(v**2)))  # noqa: E731
    torsion_err = e[:, 0] - e[:, 3]
    torsion = x[:, 0] - x[:, 3]
    peak_dq = float(np.max(np.abs(x[:, 9])))
    peak_torsion_change = float(np.ptp(torsion))
    print(f"\n{amplitude_deg:g} deg move: RMS errors theta {rms(e[:, 0]):.2e} rad, q {rms(e[:, 3]):.2e} rad, "
          f"dtheta {rms(e[:, 6]):.2e} rad/s, dq {rms(e[:, 9]):.2e} rad/s ({rms(e[:, 9]) / peak_dq:.2%} of peak), "
          f"torsion {rms(torsion_err):.2e} rad ({rms(torsion_err) / peak_torsion_change:.2%} of its swing)")
    assert rms(e[:, 9]) <= 0.02 * peak_dq
    assert rms(torsion_err) <= 0.05 * peak_torsion_change


def test_gain_schedule_keeps_bandwidth_and_passivity_over_the_inertia_range(lwr) -> None:
    """Fig. 7: as m_ii varies 10.277 .. 0.1 kg m^2, the scheduled gains keep the bandwidth and (36)."""
    from gateway.control.controllers import design_gain_schedule
    B, K, D = lwr.B, lwr.K, lwr.D
    alpha = 105.1 * 1.05
    sched = design_gain_schedule(B, K, D, np.array([0.1]), np.array([10.277]), 15.0, alpha, points=4)
    for m in (0.1, 10.277):  # the grid ends: exact designs
        kP, kD, kT, kS = sched.at(np.array([m]))
        check_albu_schaeffer_gains(K, D, kP, kD, kT, kS, alpha)
        p = closed_loop_poles(B[0], K[0], D[0], m, albu_state_gain(K[0], kP[0], kD[0], kT[0], kS[0]))
        assert bandwidth(p) == pytest.approx(15.0, rel=1e-3) and np.max(p.real) < 0
    # fixed gains designed for the heavy link, used on the light one: still stable (their finding),
    # but the scheduled gains at the light inertia are different (that is the point of scheduling)
    fixed = sched.at(np.array([10.277]))
    light = sched.at(np.array([0.1]))
    assert not np.allclose(np.concatenate(fixed), np.concatenate(light))
    p_fixed_light = closed_loop_poles(B[0], K[0], D[0], 0.1, albu_state_gain(K[0], *(g[0] for g in fixed)))
    assert np.max(p_fixed_light.real) < 0


def test_stiffness_parameterization_gives_the_requested_link_stiffness() -> None:
    """(14) as a stiffness controller: a static link torque f deflects the link by f / k_s."""
    from gateway.control.controllers import stiffness_controller_kp, joint_state_space
    B, K, D, m = 4.44, 1.4e4, 0.1075, 10.277
    kT, kD = 2e4, 800.0
    kS = kT * D / K
    for ks in (500.0, 3000.0):
        kP = stiffness_controller_kp(K, kT, ks)
        A, b = joint_state_space(B, K, D, m)
        Acl = A - b @ albu_state_gain(K, kP, kD, kT, kS).reshape(1, 4)
        f = np.array([0.0, 0.0, 0.0, 1.0 / m])  # unit external torque on the link
        x_ss = np.linalg.solve(Acl, -f)
        assert x_ss[1] == pytest.approx(1.0 / ks, rel=1e-9)
    with pytest.raises(UnsafeGainError):
        stiffness_controller_kp(K, kT, 2 * K)


def test_run_time_gain_changes_are_checked_like_start_up_gains(lwr, kr15) -> None:
    """A gain change is refused with the condition and its numbers ((36) here), or when it leaves
    the linearized joint unstable; the controller keeps its old gains. Safe changes take effect."""
    from gateway.control.design import build_controller

    albu = build_controller("albu_schaeffer", lwr, lwr.q_initial_rad, 15.0)
    before = albu.gains
    bad_kS = before["kS"] + 10 * lwr.K  # breaks (36): k_D > (k_S k - k_T d)^2 / (4 k d (k + k_T))
    with pytest.raises(UnsafeGainError, match=r"\(36\)"):
        albu.set_gains({"kS": bad_kS.tolist()})
    with pytest.raises(UnsafeGainError, match="has no gains"):
        albu.set_gains({"kp": [1.0]})
    assert all(np.array_equal(albu.gains[k], before[k]) for k in before)
    albu.set_gains({"kP": (before["kP"] * 1.5).tolist()})
    assert np.array_equal(albu.kP, before["kP"] * 1.5)

    pd = build_controller("motor_pd", kr15, kr15.q_initial_rad, 30.0)
    with pytest.raises(UnsafeGainError, match="k_p > 0"):
        pd.set_gains({"kp": [-1.0, 1.0, 1.0]})
    fs = build_controller("full_state", kr15, kr15.q_initial_rad, 30.0)
    rows = fs.k_rows
    flipped = rows.copy()
    flipped[1, 1] = -10 * abs(rows[1, 1]) - 10 * kr15.K[1]  # positive feedback on the link angle of joint 2
    with pytest.raises(UnsafeGainError, match="joint 2: .*unstable"):
        fs.set_gains({"k_rows": flipped.tolist()})
    assert np.array_equal(fs.k_rows, rows)
    xi = np.arange(12.0) * 0.01
    c = ControlInput(xi, xi[:3], np.zeros(3), np.zeros(12), np.ones(3), np.zeros(3))
    fs.set_gains({"k_rows": (rows * 0.9).tolist()})
    assert np.allclose(fs(c), np.sum(0.9 * rows * (-xi).reshape(4, 3).T, axis=1) + 1.0, rtol=1e-12)


def test_moves_are_planned_off_the_cycle_and_start_on_their_cycle(kr15) -> None:
    """The first cycle only holds the rest reference while INVDYN is planned in a thread; from the
    move's start cycle on, the reference is the full plan (the same values as planning in the cycle);
    a run-time move starts PLAN_LEAD_S after its request, from where the reference is then."""
    from gateway.control.moves import PLAN_LEAD_S, reference_for_move

    move = MoveSpec(1, np.deg2rad(30.0), 0.6, 0.2, 1.0)
    ec = EstimationControl(kr15, EstimationSettings(1e-3, move=move))
    ec.design(kr15.q_initial_rad)
    plant = ElasticJointPlant(kr15)
    ec.start(0, plant.state.theta)
    assert len(ec.reference.tau_d) == 1  # the hold (rest_reference): nothing heavy ran in the cycle
    q0 = ec.reference.q_d[0]
    full = reference_for_move(kr15, q0, move, 1e-3, "elastic")
    for k in (0, 150, 199):
        x_d, _ = ec.reference_at(k)
        assert np.allclose(x_d, full.at(k)[0], atol=1e-12)
    for k in (200, 201, 500, 999):
        x_d, tau_d = ec.reference_at(k)
        assert np.array_equal(x_d, full.at(k)[0]) and np.array_equal(tau_d, full.at(k)[1])

    with pytest.raises(ValueError, match="joint 7"):
        ec.plan_move(1000, 7, 0.1, 1.0)
    with pytest.raises(ValueError, match="duration"):
        ec.plan_move(1000, 2, 0.1, 0.0)
    before = ec.reference_at(1099)[0].copy()
    k_start = ec.plan_move(1000, 2, 0.1, 0.5)
    assert k_start == 1000 + round(PLAN_LEAD_S / 1e-3)
    assert np.array_equal(ec.reference_at(1099)[0], before)  # unchanged until the move starts
    assert np.allclose(ec.reference_at(k_start)[0][3:6], before[3:6], atol=1e-12)
    assert ec.reference_at(k_start + 600)[0][4] == pytest.approx(before[4] + 0.1, abs=1e-12)
