"""Physics facts of the elastic-joint plant (De Luca et al. (1), (2), (9); Albu-Schaeffer (4), (17)).

Each fact is checked on both engines (``engine``: the Python reference and the native kernel)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from scipy.linalg import expm

from robot_model.description import load_robot_description
from robot_model.dynamics import mass_matrix
from virtual_robot.modes import elastic_frequencies, linearized_matrices, workspace_mode_range
from plumbing.engines import ENGINES
from virtual_robot.friction import first_zero_crossing, friction_torque
from virtual_robot.plant import ElasticJointPlant, PlantState, joint_torque, rest_state, static_link_position
from virtual_robot.sensors import SensorModel

ROBOTS = Path(__file__).resolve().parents[2] / "configs" / "robots"
KR15 = ROBOTS / "kr15_2.yaml"
LWR = ROBOTS / "lwr_axis2.yaml"


@pytest.fixture(params=ENGINES)
def engine(request) -> str:
    return request.param


@pytest.fixture(scope="module")
def kr15():
    return load_robot_description(KR15)


@pytest.fixture(scope="module")
def lwr():
    return load_robot_description(LWR)


def test_energy_is_conserved_without_damping_friction_and_input(kr15, engine) -> None:
    """D = 0, no friction, tau = 0, gravity on: the arm falls and swings; energy drift < 1e-6."""
    desc = kr15.with_changes(D=np.zeros(3))
    plant = ElasticJointPlant(desc, friction_enabled=False, engine=engine)  # default step: 1 kHz, 2 substeps
    plant.state.theta += np.array([0.05, -0.03, 0.04])  # wind the springs up as well
    e0 = plant.energy()
    energies, kinetic_peak = [], 0.0
    for _ in range(10_000):  # 10 s
        plant.step_cycle(np.zeros(3))
        energies.append(plant.energy())
        s = plant.state
        M = mass_matrix(plant.model, plant._data, s.q)
        kinetic_peak = max(kinetic_peak, 0.5 * s.dq @ M @ s.dq + 0.5 * s.dtheta @ (desc.B * s.dtheta))
    drift = np.max(np.abs(np.asarray(energies) - e0))
    assert kinetic_peak > 100.0  # it really moved
    assert drift / kinetic_peak < 1e-6


def _zero_crossing_frequency(x: np.ndarray, dt: float) -> float:
    s = np.signbit(x)
    idx = np.nonzero(s[1:] != s[:-1])[0]
    # linear interpolation of the crossing instants
    t = (idx + x[idx] / (x[idx] - x[idx + 1])) * dt
    half_periods = np.diff(t)
    return float(np.pi / np.mean(half_periods))


def test_single_joint_oscillates_at_sqrt_k_over_b_plus_k_over_m(lwr, engine) -> None:
    """No gravity, no friction, no damping: omega = sqrt(K (1/B + 1/m)) (LWR axis 2, Table 1)."""
    desc = lwr.with_changes(D=np.zeros(1))
    plant = ElasticJointPlant(desc, gravity=False, friction_enabled=False, engine=engine)
    m = mass_matrix(plant.model, plant._data, np.zeros(1))[0, 0]
    assert m == pytest.approx(10.277, rel=1e-4)
    plant.state = PlantState(np.zeros(1), np.array([1e-3]), np.zeros(1), np.zeros(1))
    torsion = []
    for _ in range(3000):
        plant.step_cycle(np.zeros(1))
        torsion.append(plant.state.theta[0] - plant.state.q[0])
    omega = _zero_crossing_frequency(np.asarray(torsion), 1e-3)
    expected = np.sqrt(desc.K[0] * (1 / desc.B[0] + 1 / m))
    assert expected == pytest.approx(67.2, abs=0.1)
    assert omega == pytest.approx(expected, rel=0.005)


def test_damped_single_joint_matches_the_linear_model_exactly(lwr, engine) -> None:
    """With damping the free response equals the exact solution of the linear model (decay and phase)."""
    desc = lwr.with_changes(D=np.array([40.0]))
    plant = ElasticJointPlant(desc, gravity=False, friction_enabled=False, engine=engine)
    m = mass_matrix(plant.model, plant._data, np.zeros(1))[0, 0]
    B, K, D = desc.B[0], desc.K[0], desc.D[0]
    A = np.array([[0, 0, 1, 0], [0, 0, 0, 1], [-K / m, K / m, -D / m, D / m], [K / B, -K / B, D / B, -D / B]])  # (q, th)
    x0 = np.array([0.0, 2e-3, 0.0, 0.0])
    plant.state = PlantState(x0[:1].copy(), x0[1:2].copy(), np.zeros(1), np.zeros(1))
    errs, amps = [], []
    for k in range(1, 601):
        plant.step_cycle(np.zeros(1))
        x = expm(A * k * 1e-3) @ x0
        errs.append(abs(plant.state.theta[0] - plant.state.q[0] - (x[1] - x[0])))
        amps.append(abs(x[1] - x[0]))
    sigma = -np.max(np.linalg.eigvals(A).real[np.abs(np.linalg.eigvals(A).imag) > 1])
    assert sigma == pytest.approx(D * (1 / B + 1 / m) / 2, rel=0.02)  # decay rate of the linear model
    assert max(errs) < 1e-8 * 2e-3 * 1e3  # < 1e-5 relative to the initial torsion


def test_statics_theta_equals_q_plus_k_inverse_g(kr15, engine) -> None:
    """At rest under gravity theta = q + K^-1 g(q) (Albu-Schaeffer (17)) to 1e-9."""
    for q in (kr15.q_initial_rad, np.array([0.4, -1.0, 0.6]), np.array([-1.2, -0.3, 1.9])):
        rest = rest_state(kr15, q)
        plant = ElasticJointPlant(kr15, friction_enabled=False, engine=engine)
        plant.state = rest
        data = plant.model.createData()
        hold = pin.computeGeneralizedGravity(plant.model, data, q).copy()  # tau_m = g(q) holds the motor
        for _ in range(500):
            plant.step_cycle(hold)
        s = plant.state
        g = pin.computeGeneralizedGravity(plant.model, data, s.q)
        assert np.max(np.abs(s.theta - (s.q + g / kr15.K))) < 1e-9
        assert np.max(np.abs(s.q - q)) < 1e-9
        # and the iterative inverse (link from motor position) recovers q
        assert np.max(np.abs(static_link_position(kr15, rest.theta) - q)) < 1e-9


def test_coupled_model_small_motion_follows_linearized_model(kr15, engine) -> None:
    """S != 0: small motions about an equilibrium follow the linearization of (2); frequencies agree."""
    S = np.zeros((3, 3))
    S[1, 2] = 3.0  # exaggerated so the coupling moves the frequencies
    desc = kr15.with_changes(S=S, D=np.zeros(3))
    q0 = np.array([0.3, -1.2, 1.0])
    plant = ElasticJointPlant(desc, friction_enabled=False, engine=engine)
    rest = rest_state(desc, q0)
    data = plant.model.createData()
    hold = pin.computeGeneralizedGravity(plant.model, data, q0).copy()
    dx0 = np.array([0, 0, 0, 1e-5, -1e-5, 2e-5])  # motor offsets
    plant.state = PlantState(rest.q + dx0[:3], rest.theta + dx0[3:], np.zeros(3), np.zeros(3))
    Mf, Kf = linearized_matrices(desc, q0)
    Mf0, _ = linearized_matrices(kr15, q0)
    w_coupled = np.sqrt(np.sort(np.linalg.eigvals(np.linalg.solve(Mf, Kf)).real)[3:])
    w_plain = np.sqrt(np.sort(np.linalg.eigvals(np.linalg.solve(Mf0, Kf)).real)[3:])
    assert np.max(np.abs(w_coupled / w_plain - 1)) > 0.01  # S matters here
    A = np.block([[np.zeros((6, 6)), np.eye(6)], [-np.linalg.solve(Mf, Kf), np.zeros((6, 6))]])
    x0 = np.concatenate([dx0, np.zeros(6)])
    worst = 0.0
    for k in range(1, 301):
        plant.step_cycle(hold)
        lin = expm(A * k * 1e-3) @ x0
        sim = np.concatenate([plant.state.q - rest.q, plant.state.theta - rest.theta])
        worst = max(worst, np.max(np.abs(sim - lin[:6])))
    assert worst < 1e-3 * np.max(np.abs(dx0))  # nonlinear terms are second order in 2e-5 rad
    # modal frequencies of the simulated motion equal the linearized eigenvalues
    lam, V = np.linalg.eig(np.linalg.solve(Mf, Kf))
    order = np.argsort(lam.real)
    hi = order[-1]  # the stiffest elastic mode
    mode_coord = []
    plant.state = PlantState(rest.q + V[:3, hi].real * 1e-5, rest.theta + V[3:, hi].real * 1e-5, np.zeros(3), np.zeros(3))
    for _ in range(400):
        plant.step_cycle(hold)
        dx = np.concatenate([plant.state.q - rest.q, plant.state.theta - rest.theta])
        mode_coord.append(np.linalg.solve(V.real, dx)[hi])
    assert _zero_crossing_frequency(np.asarray(mode_coord), 1e-3) == pytest.approx(np.sqrt(lam[hi].real), rel=0.005)


def test_accelerometer_reads_gravity_at_rest(kr15, engine) -> None:
    sensors = SensorModel(kr15, noise=False, engine=engine)
    z = np.zeros(3)
    for q in (kr15.q_initial_rad, np.array([0.7, -0.9, 0.3])):
        truth, r = sensors.sample(0, 0.0, q, q, z, z, z, z, z)
        f = truth.acc_true
        assert np.allclose(r.acc, f, atol=kr15.accelerometer.lsb_mps2)  # ideal sensor: f to the LSB
        data = kr15.model.createData()
        pin.framesForwardKinematics(kr15.model, data, q)
        R = data.oMf[kr15.accel_frame_id].rotation
        assert np.allclose(f, R.T @ np.array([0.0, 0.0, 9.81]), atol=1e-12)
        assert np.linalg.norm(f) == pytest.approx(9.81)


def test_accelerometer_matches_second_difference_of_forward_kinematics(kr15, engine) -> None:
    """In motion: R^T (p'' - g) with p'' from the second difference of FK positions, De Luca (9)."""
    plant = ElasticJointPlant(kr15, substeps=8, engine=engine)
    sensors = SensorModel(kr15, noise=False, engine=engine)
    data = kr15.model.createData()
    fid = kr15.accel_frame_id
    pos, rot, meas = [], [], []
    data_g = plant.model.createData()
    for k in range(400):
        s = plant.state
        pin.framesForwardKinematics(kr15.model, data, s.q)
        pos.append(data.oMf[fid].translation.copy())
        rot.append(data.oMf[fid].rotation.copy())
        tj = joint_torque(kr15.K, kr15.D, s.q, s.theta, s.dq, s.dtheta)
        truth, _ = sensors.sample(k, s.t_s, s.q, s.theta, s.dq, s.dtheta, plant.ddq, tj, plant.tau_m_applied)
        meas.append(truth.acc_true)
        g = pin.computeGeneralizedGravity(plant.model, data_g, s.q)
        plant.step_cycle(g + np.array([300.0, -400.0, 250.0]) * np.sin(2 * np.pi * 2.0 * k * 1e-3))
    pos = np.asarray(pos)
    h = 1e-3
    worst, scale = 0.0, 0.0
    for k in range(50, 399):
        p_dd = (pos[k + 1] - 2 * pos[k] + pos[k - 1]) / h**2
        f_fd = rot[k].T @ (p_dd - np.array([0, 0, -9.81]))
        worst = max(worst, np.max(np.abs(f_fd - meas[k])))
        scale = max(scale, np.max(np.abs(meas[k] - rot[k].T @ np.array([0, 0, 9.81]))))
    assert scale > 0.5  # there is real motion acceleration
    assert worst < 0.02 * scale


def test_stiff_limit_approaches_the_rigid_robot_with_b_added(lwr, engine) -> None:
    """As K grows the link follows (M + B) q'' + g = tau (rigid joint, rotor inertia added)."""
    rigid = lwr.model.copy()
    rigid.armature = lwr.B.copy()
    rd = rigid.createData()
    tau = lambda k: np.array([30.0 * np.sin(2 * np.pi * 1.0 * k * 1e-3)])  # noqa: E731
    # rigid reference with fine RK4
    q, v = np.zeros(1), np.zeros(1)
    g0 = pin.computeGeneralizedGravity(rigid, rd, np.zeros(1)).copy()
    ref = []
    for k in range(500):
        for _ in range(10):
            f = lambda q_, v_: pin.aba(rigid, rd, q_, v_, tau(k) + g0)  # noqa: E731
            h = 1e-4
            k1v = f(q, v); k1q = v
            k2v = f(q + h / 2 * k1q, v + h / 2 * k1v); k2q = v + h / 2 * k1v
            k3v = f(q + h / 2 * k2q, v + h / 2 * k2v); k3q = v + h / 2 * k2v
            k4v = f(q + h * k3q, v + h * k3v); k4q = v + h * k3v
            q = q + h / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
            v = v + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        ref.append(q[0])
    errors = []
    for K in (1.4e4, 1.4e5, 1.4e6):
        desc = lwr.with_changes(K=np.array([K]), D=np.array([2 * 0.3 * np.sqrt(K * 3.0)]))
        plant = ElasticJointPlant(desc, friction_enabled=False, substeps=16, engine=engine)
        plant.state = rest_state(desc, np.zeros(1))
        err = 0.0
        for k in range(500):
            plant.step_cycle(tau(k) + g0)
            err = max(err, abs(plant.state.q[0] - ref[k]))
        errors.append(err)
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 0.05 * errors[0]


def test_stiction_holds_without_chattering_and_breaks_away(kr15, engine) -> None:
    fr = kr15.friction
    B = kr15.B
    h = 1e-3 / 2
    # below the breakaway torque at rest: friction cancels the drive exactly, velocity stays 0
    tau_drive = 0.8 * fr.stiction_nm
    f = friction_torque(fr, np.zeros(3), np.zeros(3), tau_drive, B, h)
    assert np.allclose(f, tau_drive)
    # above it: friction saturates at the stiction limit and the motor breaks away
    f = friction_torque(fr, np.zeros(3), np.zeros(3), 1.5 * fr.stiction_nm, B, h)
    assert np.allclose(f, fr.stiction_nm)
    # a plant pushed just below breakaway keeps its motors exactly still (no chatter)
    plant = ElasticJointPlant(kr15, engine=engine)
    data = plant.model.createData()
    g = pin.computeGeneralizedGravity(plant.model, data, plant.state.q).copy()
    for _ in range(300):
        plant.step_cycle(g + 0.7 * fr.stiction_nm)
    assert np.all(plant.state.dtheta == 0.0)  # stuck: theta' = 0 held exactly (static equilibrium)
    assert np.allclose(plant.tau_f, 0.7 * fr.stiction_nm, rtol=1e-9)  # friction is the holding torque
    # sliding: Coulomb + torque-dependent + viscous per Albu-Schaeffer (4)
    v = np.array([0.5, -0.5, 0.5])
    tau_j = np.array([100.0, -200.0, 50.0])
    f = friction_torque(fr, v, tau_j, np.zeros(3), B, h)
    assert np.allclose(f, (fr.coulomb_nm + fr.torque_coeff * np.abs(tau_j)) * np.sign(v) + fr.viscous_nms_per_rad * v,
                       rtol=1e-6)


def test_a_stuck_motor_breaks_away_when_the_drive_passes_the_stiction_limit(kr15, engine) -> None:
    """Albu-Schaeffer (4) at rest: a motor held by stiction starts to move in the cycle in which its
    drive torque (tau_m - tau_J, ramped) first exceeds tau_S + mu |tau_J|, not a cycle earlier or later;
    the other motors, driven below their limits, stay exactly still until then."""
    fr = kr15.friction
    plant = ElasticJointPlant(kr15, engine=engine)
    data = plant.model.createData()
    g = pin.computeGeneralizedGravity(plant.model, data, plant.state.q).copy()
    tau_j0 = joint_torque(kr15.K, kr15.D, plant.state.q, plant.state.theta, plant.state.dq, plant.state.dtheta)
    limit = fr.stiction_nm[0] + fr.torque_coeff[0] * abs(tau_j0[0])
    ramp = 97.0  # N m/s on motor 1: the limit falls inside a cycle, never on its edge
    first_moving = None
    for k in range(600):
        tau = g.copy()
        tau[0] += ramp * k * 1e-3
        plant.step_cycle(tau)
        if first_moving is None and plant.state.dtheta[0] != 0.0:
            first_moving = k
            assert np.all(plant.state.dtheta[1:] == 0.0)
    expected = int(np.floor(limit / (ramp * 1e-3))) + 1  # first k with tau_m - g > limit
    assert first_moving == expected, (first_moving, expected)
    assert plant.state.dtheta[0] > 0.0  # in the drive's direction


def test_a_reversal_is_located_exactly_where_theta_dot_is_quadratic() -> None:
    """The event scheme's reversal time: for theta'(t) = v0 + a0 t + c t^2 (the quadratic the locator
    assumes) it is the first root in the step, also when the motor first speeds up; a secant on the
    end values alone would be off by O(h^2)."""
    for v0, a0, c, span in ((0.02, -30.0, 5e3, 1e-3), (-0.01, 40.0, -2e4, 5e-4), (0.0, 5.0, -2e4, 1e-3)):
        v1 = v0 + a0 * span + c * span**2
        t = first_zero_crossing(v0, a0, v1, span)
        roots = [r.real for r in np.roots([c, a0, v0]) if abs(r.imag) < 1e-12 and 1e-15 < r.real <= span]
        assert t == pytest.approx(min(roots), rel=1e-12, abs=1e-15), (v0, a0, c)
        assert abs(v0 + a0 * t + c * t**2) < 1e-12
    assert first_zero_crossing(0.02, -30.0, -0.01, 1e-3) < 1e-3


def test_a_stuck_coupled_motor_obeys_the_motor_equation_with_its_holding_torque(kr15, engine) -> None:
    """S != 0 (motor 3 on link 2, exaggerated): the motor equation of (2), S^T q'' + B theta'' + tau_J =
    tau_m - tau_F, holds at the end of every cycle for moving and stuck motors alike (a stuck motor's
    tau_F is its holding torque, with the S^T q'' of the link it rides on), and motor 3 does get stuck."""
    S = np.zeros((3, 3))
    S[1, 2] = 3.0
    desc = kr15.with_changes(S=S)
    plant = ElasticJointPlant(desc, engine=engine)
    data = plant.model.createData()
    stuck_cycles = 0
    for k in range(1500):
        s = plant.state
        g = pin.computeGeneralizedGravity(desc.model, data, s.q)
        plant.step_cycle(g + np.array([0.0, 400.0, 10.0]) * np.sin(2 * np.pi * 1.5 * k * 1e-3))
        s = plant.state
        tau_j = joint_torque(desc.K, desc.D, s.q, s.theta, s.dq, s.dtheta)
        residual = S.T @ plant.ddq + desc.B * plant.ddtheta + tau_j - (plant.tau_m_applied - plant.tau_f)
        assert np.max(np.abs(residual)) < 1e-9 * np.max(np.abs(tau_j)), (k, residual)
        if s.dtheta[2] == 0.0 and abs(plant.ddq[1]) > 1e-3:
            stuck_cycles += 1
            assert plant.ddtheta[2] == 0.0
    assert stuck_cycles > 20  # motor 3 stuck while link 2 accelerates: S^T q'' was in its holding torque


def test_friction_only_takes_energy_and_the_balance_closes(kr15, engine) -> None:
    """Energy balance of (2) with (4), D = 0: E(t) - E(0) = W_m - L, with W_m = sum_k tau_m,k .
    (theta_k+1 - theta_k) the drive's work (tau_m held over a cycle) and L the friction loss. With
    friction L >= 0 in every cycle and clearly > 0 over the move; without it L = 0 to RK4's error."""
    desc = kr15.with_changes(D=np.zeros(3))
    losses = {}
    for friction in (True, False):
        plant = ElasticJointPlant(desc, friction_enabled=friction, engine=engine)
        data = plant.model.createData()
        w = 30.0
        kp, kd = desc.B * w**2, 2.0 * 0.7 * desc.B * w
        e_prev, per_cycle, work = plant.energy(), [], 0.0
        for k in range(2000):
            s = plant.state
            q_d = desc.q_initial_rad + np.array([0.3, 0.2, 0.15]) * np.sin(2 * np.pi * np.array([0.5, 0.7, 0.9]) * k * 1e-3)
            gq = pin.computeGeneralizedGravity(desc.model, data, q_d)
            theta0 = s.theta.copy()
            plant.step_cycle(gq + kp * (q_d + gq / desc.K - s.theta) - kd * s.dtheta)
            w_k = float(plant.tau_m_applied @ (plant.state.theta - theta0))
            e = plant.energy()
            per_cycle.append(w_k - (e - e_prev))
            work += abs(w_k)
            e_prev = e
        losses[friction] = (np.asarray(per_cycle), work)
    loss, work = losses[True]
    rk4_scale = np.max(np.abs(losses[False][0]))  # what RK4 alone leaves in the balance per cycle
    assert rk4_scale < 1e-6 * losses[False][1]
    assert np.all(loss >= -10 * rk4_scale), loss.min()
    assert loss.sum() > 0.05 * work  # friction took a real share of the drive's work


def test_lowest_elastic_modes_lie_in_25_to_70_rad_per_s(kr15) -> None:
    lo, hi, _ = workspace_mode_range(kr15, samples=200)
    assert 25.0 <= lo <= hi <= 70.0
    assert 25.0 <= elastic_frequencies(kr15, kr15.q_initial_rad)[0] <= 70.0


def test_fast_coupled_path_equals_the_dense_solve(kr15) -> None:
    """The ABA-with-armature shortcut for a diagonal S B^-1 S^T equals the dense Schur solve of (2)."""
    S = np.zeros((3, 3))
    S[1, 2] = 3.0
    desc = kr15.with_changes(S=S)
    fast = ElasticJointPlant(desc, engine="python")  # the switch below is the Python engine's own
    dense = ElasticJointPlant(desc, engine="python")
    dense._aba_model = None  # force the generic path
    for p in (fast, dense):
        p.state.theta += np.array([0.01, -0.02, 0.03])
    for k in range(200):
        tau = np.array([50.0, -80.0, 30.0]) * np.sin(0.02 * k)
        fast.step_cycle(tau)
        dense.step_cycle(tau)
    assert np.max(np.abs(fast.state.vector() - dense.state.vector())) < 1e-10


def test_noise_drawn_in_blocks_is_the_per_cycle_sequence_bit_for_bit(kr15, engine) -> None:
    """The seed still reproduces main's run: blocks of NOISE_BLOCK_CYCLES give, cycle by cycle, the very
    numbers of rng.normal(0, sigma_a, 3) then rng.normal(0, 1, n) * sigma_tau (across two block edges)."""
    from virtual_robot.sensors import NOISE_BLOCK_CYCLES, accelerometer_output

    sensors = SensorModel(kr15, seed=11, engine=engine)
    ref = np.random.default_rng(11)
    s = rest_state(kr15, kr15.q_initial_rad)
    z = np.zeros(3)
    tau_j = kr15.K * (s.theta - s.q)
    for k in range(2 * NOISE_BLOCK_CYCLES + 5):
        acc_ref = ref.normal(0.0, kr15.accelerometer.noise_rms_mps2, 3)
        tau_ref = ref.normal(0.0, 1.0, 3) * kr15.torque_noise_nm
        truth, r = sensors.sample(k, 0.0, s.q, s.theta, z, z, z, tau_j, z)
        assert np.array_equal(r.tau_j, tau_j + sensors.tau_offset + tau_ref), k
        acc, _ = accelerometer_output(truth.acc_true, kr15.accelerometer, sensors.acc_bias, acc_ref)
        assert np.array_equal(r.acc, acc), k


def test_native_truth_holds_its_own_copies(kr15) -> None:
    """Truth's arrays do not move when the caller changes its arrays in place afterwards (both engines
    copy; the native one in its single output buffer)."""
    sensors = SensorModel(kr15, seed=1, engine="native")
    s = rest_state(kr15, kr15.q_initial_rad)
    q, th, v = s.q.copy(), s.theta.copy(), np.full(3, 0.1)
    tau_m = np.ones(3)
    truth, r = sensors.sample(0, 0.0, q, th, v, v, v, v, tau_m)
    before = (truth.q.copy(), truth.theta.copy(), truth.tau_m.copy())
    q += 1.0
    th += 1.0
    tau_m += 1.0
    assert all(np.array_equal(a, b) for a, b in zip(before, (truth.q, truth.theta, truth.tau_m)))
    # a list and ints are taken as the Python engine takes them
    truth2, r2 = sensors.sample(1, 0.0, list(s.q), list(s.theta), [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0], [0, 0, 0])
    assert np.array_equal(truth2.q, s.q) and truth2.tau_m.dtype == float


def test_six_joints_stiffest_modes_leave_rk4_far_inside_its_stability_limit() -> None:
    """The substeps are an accuracy choice, not a stability one: the largest |lambda| of the 6-joint
    linearization of De Luca (2) (with D) over the workspace is ~650 rad/s, and RK4 is stable for
    |lambda| h < 2.78 (real axis; 2.83 imaginary): at 1 kHz even one substep has |lambda| h ~ 0.65."""
    from virtual_robot.plant import stiffest_mode_rad_s

    desc = load_robot_description(KR15, 6)
    lam = stiffest_mode_rad_s(desc, samples=100)
    assert 600.0 < lam < 700.0  # the wrist modes of configs/robot.yaml's comment
    assert lam * 1e-3 < 2.78


def test_rk4_error_is_far_below_the_sensor_resolution_the_held_friction_is_not() -> None:
    """Why main's scheme needed 8 substeps for 6 joints (plant.py, "Substeps"): over 1 s of a motor-PD
    move with a torque step that rings the wrist modes, RK4 itself at 2 substeps stays within 1e-3 of
    an encoder count of a 16-substep reference (friction off); with friction (4) held over each substep
    (``friction_scheme="held"``), its stick band and hold scale with h, and 2 substeps differ from 16 by
    more than a count."""
    desc = load_robot_description(KR15, 6)
    rk4 = _integration_error(desc, 2, 16, friction=False)
    assert rk4[0] < 1e-3 and rk4[2] < 0.01, rk4
    with_friction = _integration_error(desc, 2, 16, friction=True, scheme="held")
    assert with_friction[0] > 1.0, with_friction


def test_event_scheme_takes_one_to_three_substeps_within_a_fraction_of_a_count() -> None:
    """The event scheme (friction (4) in every RK4 stage, substeps split at located reversals and
    break-aways): over the same move 1, 2 and 3 substeps stay within 0.05 encoder counts, 0.02 of the
    torque noise and 0.05 of the accelerometer noise of 32 substeps (measured 0.020 / 0.008 / 0.032 at
    1 substep; plant.py, "Substeps": the error no longer scales with h the way the held scheme's does,
    which is 19 counts off at 2 substeps on the same move)."""
    desc = load_robot_description(KR15, 6)
    for substeps in (1, 2, 3):
        err = _integration_error(desc, substeps, 32, friction=True, scheme="events")
        assert err[0] < 0.05 and err[1] < 0.02 and err[2] < 0.05, (substeps, err)
    held = _integration_error(desc, 2, 32, friction=True, scheme="held")
    assert held[0] > 5.0, held  # the same move, the same substeps, main's scheme


@pytest.mark.slow
def test_both_friction_schemes_converge_to_one_trajectory() -> None:
    """The reference is not just self-consistent: the held scheme, first order in h, approaches the
    event scheme's 32-substep trajectory as its substeps grow (1.2 counts off at 32, 0.13 at 128, under
    0.1 at 512: tests/benchmarks/bench_plant_accuracy.py), so both discretize the same motion of (2)
    with (4); and the event scheme itself does not move from 32 to 64 substeps."""
    desc = load_robot_description(KR15, 6)
    ref = _pd_move(desc, 32, 1.0, True, "events")
    errs = [_trajectory_error(desc, _pd_move(desc, s, 1.0, True, "held"), ref)[0] for s in (32, 128, 512)]
    assert errs[0] > errs[1] > errs[2], errs
    assert errs[2] < 0.1 * errs[0] and errs[2] < 0.15, errs
    assert _trajectory_error(desc, _pd_move(desc, 64, 1.0, True, "events"), ref)[0] < 1e-3


def _integration_error(desc, substeps: int, ref_substeps: int, friction: bool, seconds: float = 1.0,
                       scheme: str = "events") -> tuple[float, float, float]:
    """Worst (theta error / encoder count, tau_J error / tau noise, f error / accelerometer noise)."""
    return _trajectory_error(desc, *(_pd_move(desc, s, seconds, friction, scheme) for s in (substeps, ref_substeps)))


def _trajectory_error(desc, run, ref) -> tuple[float, float, float]:
    (th, tj, f), (th_r, tj_r, f_r) = run, ref
    count = 2 * np.pi / (desc.gear_ratio * desc.encoder_counts_per_rev)
    return (float(np.max(np.abs(th - th_r) / count)), float(np.max(np.abs(tj - tj_r) / desc.torque_noise_nm)),
            float(np.max(np.abs(f - f_r)) / desc.accelerometer.noise_rms_mps2))


def _pd_move(desc, substeps: int, seconds: float, friction: bool,
             scheme: str = "events") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    plant = ElasticJointPlant(desc, substeps=substeps, friction_enabled=friction, engine="native",
                              friction_scheme=scheme)
    sensors = SensorModel(desc, noise=False, engine="native")
    data = desc.model.createData()
    n, w = desc.n, 30.0
    kp, kd = desc.B * w**2, 2.0 * 0.7 * desc.B * w
    amp, freq = np.linspace(0.3, 0.15, n), np.linspace(0.4, 0.9, n)
    th, tj, f = [], [], []
    for k in range(int(seconds * 1000)):
        s = plant.state
        tau_j = joint_torque(desc.K, desc.D, s.q, s.theta, s.dq, s.dtheta)
        truth, _ = sensors.sample(k, s.t_s, s.q, s.theta, s.dq, s.dtheta, plant.ddq, tau_j, plant.tau_m_applied)
        th.append(s.theta.copy()), tj.append(tau_j), f.append(truth.acc_true.copy())
        q_d = desc.q_initial_rad + amp * np.sin(2 * np.pi * freq * k * 1e-3)
        g = pin.computeGeneralizedGravity(desc.model, data, q_d)
        step = 5.0 if 200 <= k < 260 else 0.0  # N m on every motor: rings the wrist modes
        plant.step_cycle(g + kp * (q_d + g / desc.K - s.theta) - kd * s.dtheta + step)
    return np.asarray(th), np.asarray(tj), np.asarray(f)
