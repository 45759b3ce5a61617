"""The observer of De Luca, Schroeder and Thuemmel: Theorem 1, Theorem 2, Remark 3, (12)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from scipy.signal import place_poles

from tests.conftest import folded_pose
from robot_model.description import load_robot_description
from gateway.estimation.observer import (
    AccelerationObserver, char_poly_coefficients, default_observer_eigenvalues, gain_matrix,
    initial_state_from_rest, observer_matrices, remark3_gains,
)
from virtual_robot.plant import ElasticJointPlant
from virtual_robot.sensors import SensorModel

KR15 = Path(__file__).resolve().parents[2] / "configs" / "robots" / "kr15_2.yaml"


def _random_joints(rng, n):
    return rng.uniform(1, 100, n), rng.uniform(1e3, 2e5, n), rng.uniform(0, 200, n)


def _random_eigs(rng):
    w1, w2 = rng.uniform(80, 400, 2)
    z1, z2 = rng.uniform(0.3, 0.95, 2)
    return np.array([complex(-z1 * w1, w1 * np.sqrt(1 - z1**2)), complex(-z1 * w1, -w1 * np.sqrt(1 - z1**2)),
                     complex(-z2 * w2, w2 * np.sqrt(1 - z2**2)), complex(-z2 * w2, -w2 * np.sqrt(1 - z2**2))])


@pytest.mark.parametrize("seed", range(5))
def test_theorem1_and_2_eigenvalues_equal_the_designed_ones(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 3
    B, K, D = _random_joints(rng, n)
    eig = _random_eigs(rng)
    L = gain_matrix(np.vstack([remark3_gains(B[i], K[i], D[i], eig) for i in range(n)]))
    S = np.triu(rng.uniform(0, 2, (n, n)), 1)
    for s_mat in (None, S):  # Theorem 1, Theorem 2
        A0, G, C, E = observer_matrices(B, K, D, s_mat)
        A_obs = A0 - L @ C
        got = list(np.linalg.eigvals(A_obs))
        for lam in np.tile(eig, n):  # match each designed eigenvalue with its nearest computed one
            j = int(np.argmin(np.abs(np.asarray(got) - lam)))
            assert abs(got.pop(j) - lam) / abs(lam) < 1e-9
        # per joint, the characteristic polynomial is exactly p*(lambda) of Remark 3
        for i in range(n):
            idx = [i, i + n, i + 2 * n, i + 3 * n]
            Aj = A_obs[np.ix_(idx, idx)]
            assert np.allclose(np.poly(Aj)[1:], char_poly_coefficients(eig), rtol=1e-9)
    # Theorem 2's error dynamics are Theorem 1's: S only enters the y2 injection (7)
    assert np.array_equal(observer_matrices(B, K, D, S)[0], observer_matrices(B, K, D)[0])
    assert not np.array_equal(observer_matrices(B, K, D, S)[3], observer_matrices(B, K, D)[3])


@pytest.mark.parametrize("seed", range(5))
def test_remark3_closed_form_equals_numerical_pole_placement(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    B, K, D = _random_joints(rng, 1)
    eig = _random_eigs(rng)
    A0, _, C, _ = observer_matrices(B, K, D)
    # observer design is pole placement on the dual pair (A^T, C^T)
    L_num = place_poles(A0.T, C.T, eig).gain_matrix.T.ravel()
    L_cf = remark3_gains(B[0], K[0], D[0], eig)
    assert np.allclose(L_cf, L_num, rtol=1e-6)


def test_discretization_keeps_the_designed_eigenvalues() -> None:
    B, K, D = np.array([40.0]), np.array([1e5]), np.array([120.0])
    obs = AccelerationObserver(B, K, D, 1e-3)
    got = np.sort_complex(np.linalg.eigvals(obs.disc.Phi))
    want = np.sort_complex(np.exp(default_observer_eigenvalues() * 1e-3))
    assert np.max(np.abs(got - want)) < 1e-12
    assert np.allclose(np.abs(default_observer_eigenvalues()), 250.0)


def _theorem1_error_run(desc, e0, cycles=60):
    """Run the ideal observer (exact q'') on the nonlinear plant; return errors and the discrete error model."""
    plant = ElasticJointPlant(desc, friction_enabled=False)
    obs = AccelerationObserver(desc.B, desc.K, desc.D, 1e-3, S=desc.S)
    data = plant.model.createData()
    s = plant.state
    obs.reset(np.concatenate([s.theta, s.q, s.dtheta, s.dq]) - e0)
    u_prev = np.zeros(desc.n)
    errors = []
    for k in range(cycles):
        s = plant.state
        obs.update(s.theta, u_prev, ddq=plant.ddq.copy())
        errors.append(np.concatenate([s.theta, s.q, s.dtheta, s.dq]) - obs.xi)
        g = pin.computeGeneralizedGravity(plant.model, data, s.q)
        u = g + np.array([400.0, -600.0, 300.0]) * np.sin(2 * np.pi * 3 * k * 1e-3)
        plant.step_cycle(u)
        u_prev = plant.tau_m_applied.copy()
    return np.asarray(errors), obs.disc.Phi


def test_theorem1_error_decays_at_the_designed_rate_independent_of_link_masses() -> None:
    desc = load_robot_description(KR15)
    e0 = np.concatenate([np.zeros(3), [1e-3, -1e-3, 5e-4], np.zeros(3), [0.02, -0.01, 0.01]])
    heavy_model = desc.model.copy()
    for i in range(1, len(heavy_model.inertias)):
        heavy_model.inertias[i] = pin.Inertia(2 * heavy_model.inertias[i].mass, heavy_model.inertias[i].lever,
                                              2 * heavy_model.inertias[i].inertia)
    heavy = desc.with_changes(model=heavy_model)
    results = []
    for d in (desc, heavy):
        errors, Phi = _theorem1_error_run(d, e0)
        predicted = [e0]
        for _ in range(len(errors) - 1):
            predicted.append(Phi @ predicted[-1])
        predicted = np.asarray(predicted)
        # the nonlinear plant's error follows the linear error model e_k = Phi^k e_0 (Theorem 1)
        mismatch = np.max(np.abs(errors[1:] - predicted[1:]), axis=0)
        assert np.all(mismatch[:3] < 1e-6) and np.all(mismatch[3:6] < 2e-5)
        # decay: after 40 ms the error is down by about exp(-175 * 0.04) (slowest real part -175)
        decay = np.linalg.norm(errors[40][3:6]) / np.linalg.norm(e0[3:6])
        results.append(decay)
        assert decay < 5e-2
    assert results[1] == pytest.approx(results[0], rel=0.05, abs=2e-3)  # Remark 1: same rate, heavier links


def test_start_from_rest_gives_zero_initial_error() -> None:
    desc = load_robot_description(KR15)
    plant = ElasticJointPlant(desc)
    xi0 = initial_state_from_rest(plant.state.theta, desc.K, desc.model)
    assert np.max(np.abs(xi0[3:6] - plant.state.q)) < 1e-10


def test_implementable_observer_flags_the_singular_pose_and_stays_bounded() -> None:
    desc = load_robot_description(KR15)
    obs = AccelerationObserver(desc.B, desc.K, desc.D, 1e-3, S=desc.S, model=desc.model,
                               accel_frame_id=desc.accel_frame_id)
    q_sing = folded_pose(desc)  # the sensor near axis 1 (De Luca et al. Fig. 2): sigma_min(T_A) -> 0
    sensors = SensorModel(desc, noise=False)
    f = sensors.specific_force(q_sing, np.zeros(3), np.zeros(3))
    ddq, smin, singular = obs.ddq_from_accelerometer(f + np.array([0.05, -0.05, 0.02]), q_sing, np.zeros(3))
    assert singular and smin < obs.sigma_min_threshold
    assert np.all(np.isfinite(ddq)) and np.max(np.abs(ddq)) < 0.1 / obs.sigma_min_threshold
    ddq_home, smin_home, sing_home = obs.ddq_from_accelerometer(
        sensors.specific_force(desc.q_initial_rad, np.zeros(3), np.zeros(3)), desc.q_initial_rad, np.zeros(3))
    assert not sing_home and np.max(np.abs(ddq_home)) < 1e-9


@pytest.mark.parametrize("cols", [1, 2, 3])
def test_float_least_squares_equals_the_damped_svd_pseudo_inverse(cols: int) -> None:
    """(11)'s solve in plain floats: sigma_min and the (damped) T^+ r match numpy's SVD, also
    within a hair of a singularity, where the damping bounds |x| by |r| / (2 lambda)."""
    from gateway.estimation.least_squares import damped_least_squares

    rng = np.random.default_rng(cols)
    thr = 0.05
    for trial in range(300):
        U, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        V, _ = np.linalg.qr(rng.normal(size=(cols, cols)))
        s = np.sort(rng.uniform(0.1, 2.0, cols))[::-1]
        if trial % 3 == 0:
            s[-1] = rng.choice([0.0, 1e-9, 1e-4, 0.049, 0.051])  # at, near and just around the threshold
        T = U[:, :cols] @ np.diag(s) @ V.T
        r = rng.normal(size=3)
        x, smin, singular = damped_least_squares(T.tolist(), r.tolist(), thr)
        Us, ss, Vts = np.linalg.svd(T, full_matrices=False)
        assert smin == pytest.approx(ss[-1], abs=1e-7, rel=1e-9)  # sqrt(eps) sigma_max at a singularity
        assert singular == (ss[-1] < thr)
        lam2 = thr**2 if singular else 0.0
        x_ref = Vts.T @ ((ss / (ss**2 + lam2)) * (Us.T @ r))
        assert np.allclose(x, x_ref, rtol=1e-8, atol=1e-10 * np.linalg.norm(r) / thr)
        if singular:
            assert np.linalg.norm(x) <= np.linalg.norm(r) / (2 * thr) * (1 + 1e-9)


@pytest.mark.parametrize("robot", ["kr15_2", "lwr_axis2"])
def test_accelerometer_kinematics_satisfy_10_at_random_states(robot: str) -> None:
    """(10): y2' = T_A(q) q'' + W_A(q, q') equals the specific force (9) of the sensor model at any
    (q, q', q''), evaluated in any order (the cached rotation follows every new placement)."""
    from robot_model.accelerometer import AccelerometerKinematics

    desc = load_robot_description(KR15.parent / f"{robot}.yaml")
    kin = AccelerometerKinematics(desc.model, desc.accel_frame_id)
    sensors = SensorModel(desc, noise=False)
    rng = np.random.default_rng(7)
    for _ in range(50):
        q = rng.uniform(desc.q_lower_rad, desc.q_upper_rad)
        dq, ddq = rng.normal(0, 1.5, desc.n), rng.normal(0, 20, desc.n)
        T, W = kin.jacobians(q, dq)
        assert T.shape == (3, desc.n)
        assert np.allclose(T @ ddq + W, sensors.specific_force(q, dq, ddq), atol=1e-10)
