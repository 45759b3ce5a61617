"""The online stiffness estimate (gateway/estimation/stiffness.py, observer.kind fused_k).

On a noise-free plant whose K is 1.1 K_nom the estimate converges to the plant's K during a move;
at rest (no excitation, with the sensors' noise) K_hat stays at K_nom exactly; a constant
accelerometer bias does not bias it with the band-pass regressors of (K3), and does with the
low-pass ones; after a re-design for K_hat the error dynamics are the designed ones."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

from robot_model.description import load_robot_description
from gateway.runtime.update import EstimationControl, EstimationSettings
from gateway.estimation.registry import ObserverSettings
from gateway.control.moves import MoveSpec
from gateway.estimation.observer import initial_state_from_rest
from gateway.estimation.native_forms import stiffness_native_parameters
from gateway.estimation.stiffness import (
    StiffnessAdaptiveEstimator, StiffnessEstimator, StiffnessSettings, regressor_filter,
)
from tests.unit.test_fused import implemented_error_map
from virtual_robot.plant import ElasticJointPlant, joint_torque
from virtual_robot.sensors import SensorModel

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_fused  # noqa: E402  (its recorded closed-loop stream)

ROBOTS = Path(__file__).resolve().parents[2] / "configs" / "robots"
K_SCALE = np.array([1.1, 1.1, 1.1])  # the plant's K over the gateway's


@pytest.fixture(scope="module")
def kr15():
    return load_robot_description(ROBOTS / "kr15_2.yaml")


def _closed_loop(nominal, plant_desc, move: MoveSpec, cycles: int, noise: bool, acc_bias=None, seed: int = 1):
    """Lock-step loop on observer.kind fused_k (full-state control on its estimate); returns the
    EstimationControl and the stream (theta, q'' the estimator used, tau_J, the plant's true q'')."""
    plant = ElasticJointPlant(plant_desc, substeps=2)
    sensors = SensorModel(plant_desc, seed=seed, noise=noise)
    if acc_bias is not None:
        sensors.acc_bias = np.ascontiguousarray(acc_bias, dtype=float)
    ec = EstimationControl(nominal, EstimationSettings(1e-3, observer=ObserverSettings("fused_k"), move=move,
                                                      wire_layout="classical"))
    stream = []
    for k in range(cycles):
        s = plant.state
        tj = joint_torque(plant_desc.K, plant_desc.D, s.q, s.theta, s.dq, s.dtheta)
        _, r = sensors.sample(k, s.t_s, s.q, s.theta, s.dq, s.dtheta, plant.ddq, tj, plant.tau_m_applied)
        res = ec.step(k, r.theta, r.tau_j, r.acc)
        stream.append((r.theta.copy(), res.estimate.ddq.copy(), r.tau_j.copy(), np.array(plant.ddq, dtype=float)))
        plant.step_cycle(res.tau_cmd)
    return ec, stream


THREE_JOINT = MoveSpec(3, float(np.deg2rad(25.0)), 0.8, 0.2, 1.5, tuple(np.deg2rad([20.0, -15.0, 25.0])))


def _sin4(t: np.ndarray, w: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """sin(w t)^4 and its first two derivatives: a signal that starts at rest (up to its third derivative)."""
    s, c = np.sin(w * t), np.cos(w * t)
    return s**4, 4.0 * w * s**3 * c, w**2 * (12.0 * s**2 * c**2 - 4.0 * s**4)


def test_regressors_satisfy_the_filtered_transmission_row_exactly() -> None:
    """(K3) on a synthetic torsion delta(t) (9 and 23 rad/s, starting at rest as the filters assume,
    ZOH-sampled at 1 kHz): with tau_J = K delta + D delta' plus a constant offset and q'' = theta'' -
    delta'' plus a constant bias, the least squares of (K4) give K to 1e-3 (the ZOH of theta and of
    theta'' differ by O((omega T)^2), the bias's transient b t^4 e^(-a t) / 24 is not quite gone)."""
    T = 1e-3
    t = np.arange(3000) * T
    d1, d2 = _sin4(t, 9.0), _sin4(t, 23.0)
    delta, ddelta, dd_delta = (1e-3 * (x + 0.5 * y) for x, y in zip(d1, d2))
    theta, _, dd_theta = (0.3 * x for x in _sin4(t, 2.0))
    K, D = 1.1e5, 120.0
    tau = K * delta + D * ddelta + 3.0
    ddq = dd_theta - dd_delta + 0.05
    est = StiffnessEstimator(np.array([1e5]), np.array([D]), T, np.array([1e-9]), np.array([1e-9]))
    for k in range(len(t)):
        est.update(theta[k:k + 1], ddq[k:k + 1], tau[k:k + 1])
    print(f"\nsynthetic: K_hat / K - 1 = {est.K_hat[0] / K - 1.0:.2e}, E / N = {est.excitation[0]:.3g}")
    assert est.excited[0]
    assert abs(est.K_hat[0] / K - 1.0) < 1e-3


def test_noise_free_plant_with_K_times_1_1_the_estimate_converges_during_the_move(kr15) -> None:
    """The plant's K is 1.1 K_nom on every joint, the gateway runs fused_k; three-joint move, noise
    free (the encoder's counts remain). During the move every joint is excited (E / N >= 1000,
    R^2 >= 0.98, K_ls steady) and K_hat moves from 9.1 % below the plant's K to within 1 % on every
    joint (the tolerance: the ZOH of theta and of theta'' differ by O((a T)^2), 0.4 % at a = 60
    rad/s, plus the error of (11)'s q'' at the estimated q, q'). Fed the plant's true q'' instead
    (same theta, tau_J) (K4) gives K within 1 % as well."""
    true = kr15.with_changes(K=kr15.K * K_SCALE)
    ec, stream = _closed_loop(kr15, true, THREE_JOINT, 1200, noise=False)
    est = ec.observer
    err = est.K_hat / true.K - 1.0
    nf = est.noise
    exact = StiffnessEstimator(kr15.K, kr15.D, 1e-3, nf.theta_rad, nf.ddq_accel_rad_s2)
    for theta, _, tau, ddq_true in stream:
        exact.update(theta, ddq_true, tau)
    err_exact = exact.K_hat / true.K - 1.0
    print(f"\nK_hat / K_true - 1 = {err} (with the true q'' {err_exact}), E / N = {est.stiffness.excitation}, "
          f"R^2 {est.stiffness.fit}, re-designs {est.redesigns}")
    assert np.all(est.stiffness.ever_excited)
    assert np.all(np.abs(err) < 0.01)
    assert np.all(np.abs(err_exact) < 0.01)
    assert est.redesigns >= 1
    assert np.allclose(est.K, est.K_hat, rtol=0.011)  # the spring model in use is K_hat


def test_at_rest_the_estimate_stays_at_the_nominal_K_exactly(kr15) -> None:
    """No move, the sensors' noise on, 2 s at rest: the regressor is noise alone (E / N about 1,
    far below the threshold of 1000), so K_hat is K_nom bit for bit and the design was never re-derived."""
    true = kr15.with_changes(K=kr15.K * K_SCALE)
    ec, _ = _closed_loop(kr15, true, MoveSpec(amplitude_rad=0.0), 2000, noise=True)
    est = ec.observer
    print(f"\nat rest: E / N = {est.stiffness.excitation}")
    assert np.array_equal(est.K_hat, kr15.K)
    assert np.array_equal(est.K, kr15.K)
    assert est.redesigns == 0
    assert np.all(est.stiffness.excitation < 10.0)


ONE_JOINT = MoveSpec(1, float(np.deg2rad(30.0)), 0.6, 0.2, 1.5)


def test_a_constant_accelerometer_bias_does_not_bias_the_estimate(kr15) -> None:
    """Noise free, K = 1.1 K_nom, the 30 deg joint-1 move (T_A in the sensor's frame does not change
    with q1, so a constant sensor bias is a constant q'' bias), with and without a large constant
    accelerometer bias (0.2, -0.15, 0.3 m/s^2, ten times the config's): joint 1's K_hat is the same
    to 1e-3 and within 1 % of the plant's K. The low-pass regressors (p = 0: the bias stays as
    b / a^5 in phi_K) on the same streams move by more than 3 % with the bias (30 times the
    band-pass's tolerance): the test fails with an unfiltered regressor. (Joints 2 and 3, barely
    excited by this move, are not asserted.)"""
    true = kr15.with_changes(K=kr15.K * K_SCALE)
    result = {}
    for label, bias in (("none", None), ("bias", 10.0 * np.asarray(kr15.accelerometer.bias_mps2))):
        ec, stream = _closed_loop(kr15, true, ONE_JOINT, 1200, noise=False, acc_bias=bias)
        nf = ec.observer.noise
        low = StiffnessEstimator(kr15.K, kr15.D, 1e-3, nf.theta_rad, nf.ddq_accel_rad_s2,
                                 settings=StiffnessSettings(band_pass=False))
        for theta, ddq, tau, _ in stream:
            low.update(theta, ddq, tau)
        k_ls_low = low.r / low.E  # ungated: what the low-pass least squares say
        result[label] = (ec.observer.K_hat.copy(), k_ls_low, ec.observer.stiffness.fit.copy())
    (k0, low0, fit0), (k1, low1, fit1) = result["none"], result["bias"]
    print(f"\nband-pass K_hat / K - 1: {k0 / true.K - 1} without, {k1 / true.K - 1} with the bias; low-pass "
          f"{low0 / true.K - 1} / {low1 / true.K - 1}; R^2 {fit0} / {fit1}")
    assert abs(k1[0] / k0[0] - 1.0) < 1e-3
    assert abs(k1[0] / true.K[0] - 1.0) < 0.01
    assert abs(low1[0] / low0[0] - 1.0) > 0.03


@pytest.mark.parametrize("seed", [0, 1])
def test_after_a_redesign_the_error_dynamics_are_the_designed_ones(kr15, seed: int) -> None:
    """redesign(K_new) for K_new in the clamp band: the implemented linear step is (I - L H) Phi of
    the new model, and its eigenvalues equal the Kalman design's closed loop (to 1e-9), stable."""
    rng = np.random.default_rng(seed)
    n = kr15.n
    est = StiffnessAdaptiveEstimator(kr15, 1e-3)
    K_new = kr15.K * rng.uniform(0.5, 2.0, n)
    est.redesign(K_new)
    assert np.array_equal(est.K, K_new) and est.redesigns == 1
    for mode in ("accel", "model"):
        implemented, designed, held = implemented_error_map(est, mode)  # checks it against error_map too
        assert np.allclose(est.design.gains(mode).H[n:2 * n, :n], np.diag(K_new))  # y2 = K_new delta + ...
        got = np.sort_complex(np.linalg.eigvals(implemented))
        want = np.sort_complex(np.concatenate([designed, held]))
        assert np.max(np.abs(got - want)) < 1e-9
        assert np.max(np.abs(designed)) < 1.0


def test_an_off_cycle_redesign_is_applied_at_its_fixed_offset_and_equals_the_in_cycle_one(kr15) -> None:
    """The re-design off the cycle (a thread; REDESIGN_LAG_CYCLES): nothing changes for 9 cycles after
    the request (the design in use is the same object), in the 10th the thread's design is swapped in,
    bit for bit the design and the torsion's rescaling that redesign() makes in the cycle, and the
    same matrices for the native cycle. A design is immutable: a re-design makes a new one."""
    from dataclasses import FrozenInstanceError

    from gateway.estimation.stiffness import REDESIGN_LAG_CYCLES

    n = kr15.n
    now = StiffnessAdaptiveEstimator(kr15, 1e-3, redesign_lag_cycles=None)
    late = StiffnessAdaptiveEstimator(kr15, 1e-3)
    assert late.redesign_lag_cycles == REDESIGN_LAG_CYCLES == 10
    z = np.concatenate([kr15.q_initial_rad + 1e-3, kr15.q_initial_rad, np.zeros(5 * n)])
    now.state, late.state = z.copy(), z.copy()
    K_new = kr15.K * 1.08
    now.stiffness._K_hat, late.stiffness._K_hat = K_new.copy(), K_new.copy()  # as a block's gate would set it
    design0 = late.design
    assert now._maybe_redesign(K_new) and late._maybe_redesign(K_new)
    assert now.redesigns == 1 and late.redesigns == 0
    for _ in range(REDESIGN_LAG_CYCLES - 1):
        late._tick()
    assert late.redesigns == 0 and late.design is design0 and np.array_equal(late.state, z)
    late._tick()
    assert late.redesigns == 1 and late._pending is None and late.design is not design0
    assert np.array_equal(design0.K, kr15.K)  # the old design is untouched
    assert np.array_equal(late.K, now.K) and np.array_equal(late.state, now.state)
    for name in ("K", "A", "Phi", "Gu", "G0", "G1"):
        assert np.array_equal(getattr(late.design, name), getattr(now.design, name)), name
    for mode in ("accel", "model"):
        for name in ("L", "H", "R", "P", "eigenvalues"):
            assert np.array_equal(getattr(late.design.gains(mode), name), getattr(now.design.gains(mode), name))
    for a, b in zip(late.native_design(), now.native_design()):
        assert np.array_equal(a, b)
    with pytest.raises(FrozenInstanceError):
        late.design.K = kr15.K
    with pytest.raises(ValueError, match="redesign_lag_cycles"):
        StiffnessAdaptiveEstimator(kr15, 1e-3, redesign_lag_cycles=0)


def test_the_regressor_filter_is_the_discretized_fifth_order_pole() -> None:
    """F(s) = 1 / (s + a)^5: DC gain 1 / a^5 of the discrete form, its poles at exp(-a T)."""
    f = regressor_filter(20.0, 1e-3)
    assert np.allclose(np.linalg.eigvals(f.Ad), np.exp(-20.0 * 1e-3), atol=2e-3)  # a quintuple pole
    x_inf = np.linalg.solve(np.eye(5) - f.Ad, f.Bd)
    assert abs(x_inf[0] * 20.0 ** 5 - 1.0) < 1e-9 and np.allclose(x_inf[1:], 0.0, atol=1e-12)


def _filtered(f, x0: np.ndarray, U: np.ndarray, m: int, p: int, D: np.ndarray):
    """x_(i+1) = Ad x_i + Bd u_i sample by sample (x[s] = s^s F u per signal column: q'', theta,
    tau_J of each joint), and (K3)'s phi_K and y - D phi_D read from x_i: (states, phi, e)."""
    x, xs, phi, e = x0.copy(), [], np.zeros((len(U), m)), np.zeros((len(U), m))
    dd, th, tq = slice(0, m), slice(m, 2 * m), slice(2 * m, 3 * m)
    for i in range(len(U)):
        phi[i] = x[p + 2, th] - x[p, dd]
        e[i] = x[p + 2, tq] - D * (x[p + 3, th] - x[p + 1, dd])
        x = f.Ad @ x + np.outer(f.Bd, U[i])
        xs.append(x.copy())
    return xs, phi, e


def test_the_recursive_sums_of_K4_are_the_batch_weighted_least_squares_with_forgetting() -> None:
    """Three blocks of random samples from a random filter state (3 joints, no settling): (K4)'s
    recursion gives the batch sums over all samples with the forgetting weights lambda^(N-1-i),
    E = sum w phi^2, r = sum w phi y, Y = sum w y^2 (phi_K and y - D phi_D of (K3), from the filter
    run sample by sample here), so K_ls = r / E is the weighted least-squares solution of
    y - D phi_D = K phi_K; and N = sigma_phi^2 (1 - lambda^N) / (1 - lambda): the forgetting
    factor's effective window, 1 / (1 - lambda) samples in the limit. Each to 1e-12 relative."""
    rng = np.random.default_rng(5)
    m, p = 3, 1
    D = np.array([120.0, 80.0, 60.0])
    est = StiffnessEstimator(np.full(m, 1e5), D, 1e-3, np.full(m, 1e-7), np.full(m, 1e-3),
                             settings=StiffnessSettings(settle_time_constants=0.0))
    B, f, lam = est.settings.block_cycles, est.filter, est.settings.forgetting
    x0, U = rng.normal(size=(5, 3 * m)), rng.normal(size=(3 * B, 3 * m))
    est.x = x0.copy()
    for u in U:
        est.update(u[m:2 * m], u[:m], u[2 * m:])
    xs, phi, y = _filtered(f, x0, U, m, p, D)
    w = lam ** np.arange(len(U) - 1, -1, -1.0)
    want = np.r_[w @ phi**2, w @ (phi * y), w @ y**2]

    def close(got, ref):
        return np.max(np.abs(got - ref)) <= 1e-12 * np.max(np.abs(ref))

    assert close(est.x, xs[-1])
    assert close(np.r_[est.E, est.r, est.Y], want)
    k_wls = np.array([np.linalg.lstsq(np.sqrt(w)[:, None] * phi[:, [j]], np.sqrt(w) * y[:, j], rcond=None)[0][0]
                      for j in range(m)])
    assert np.max(np.abs(est.r / est.E - k_wls) / np.abs(k_wls)) < 1e-9
    assert close(est.N, est.noise_var[:m] * (1.0 - lam ** len(U)) / (1.0 - lam))
    assert abs(1.0 / (1.0 - lam) - 2000.0) < 1e-6  # the default memory: 2 s at 1 kHz


def test_the_native_block_map_is_the_per_sample_filter_and_its_readouts() -> None:
    """The native cycle's form of the regressor filter over one block (native_forms.block_maps, one
    matrix from (x_0, u_0 .. u_(B-1))) gives the filter's state at the block's end and (K3)'s
    readouts of every sample that running x_(i+1) = Ad x_i + Bd u_i sample by sample gives, to 1e-12."""
    rng = np.random.default_rng(6)
    m, p = 3, 1
    D = np.array([120.0, 80.0, 60.0])
    est = StiffnessEstimator(np.full(m, 1e5), D, 1e-3, np.full(m, 1e-7), np.full(m, 1e-3))
    B = est.settings.block_cycles
    x0, U = rng.normal(size=(5, 3 * m)), rng.normal(size=(B, 3 * m))
    xs, phi, y = _filtered(est.filter, x0, U, m, p, D)
    out = stiffness_native_parameters(est)["block_map"] @ np.concatenate([x0.ravel(), U.ravel()])
    reads = out[5 * 3 * m:].reshape(B, 2 * m)

    def close(got, ref):
        return np.max(np.abs(got - ref)) <= 1e-12 * np.max(np.abs(ref))

    assert close(out[:5 * 3 * m], xs[-1].ravel())
    assert close(reads[:, :m], phi) and close(reads[:, m:], y)


def test_a_nan_sample_never_reaches_K_hat() -> None:
    """Safety: a NaN reading (theta, q'' or tau_J) makes the sums NaN; every gate comparison is then
    false, so K_hat keeps its last value (finite, inside the clamp band) and is never set from it."""
    T = 1e-3
    t = np.arange(1500) * T
    d1, d2 = _sin4(t, 9.0), _sin4(t, 23.0)
    delta, ddelta, dd_delta = (1e-3 * (x + 0.5 * y) for x, y in zip(d1, d2))
    K, D = 1.2e5, 120.0
    tau = K * delta + D * ddelta
    est = StiffnessEstimator(np.array([1e5]), np.array([D]), T, np.array([1e-9]), np.array([1e-9]))
    for k in range(len(t)):
        est.update(np.zeros(1), -dd_delta[k:k + 1], tau[k:k + 1])
    before = est.K_hat.copy()
    assert abs(before[0] / K - 1.0) < 1e-3
    for k in range(200):
        est.update(np.zeros(1), np.array([np.nan if k == 3 else 0.0]), tau[-1:])
    assert np.array_equal(est.K_hat, before) and np.all(np.isfinite(est.K_hat))


def test_six_joint_fd_fused_k_identifies_joints_1_to_3_and_keeps_K_nom_on_4_to_6() -> None:
    """FD layout, 6 elastic joints, K 10 % above K_nom on joints 1-3: fused_k estimates all six
    joints (bounded, as fused_link does); only the accelerometer's joints 1-3 have a q'' from (11),
    so only they are identified (within 2 % here, noise free); joints 4-6 (q'' from the model,
    circular for (K3)) keep K_nom bit for bit."""
    desc = load_robot_description(ROBOTS / "kr15_2.yaml", 6)
    true = desc.with_changes(K=desc.K * np.array([1.1, 1.1, 1.1, 1.0, 1.0, 1.0]))
    move = MoveSpec(amplitudes_rad=(0.2, -0.15, 0.25, 0.3, 0.3, 0.3), duration_s=0.6, start_s=0.2, total_s=1.0)
    plant = ElasticJointPlant(true, substeps=8)
    sensors = SensorModel(true, seed=3, noise=False)
    ec = EstimationControl(desc, EstimationSettings(1e-3, observer=ObserverSettings("fused_k"), move=move, wire_layout="fd"))
    err = []
    for k in range(1000):
        s = plant.state
        tj = joint_torque(true.K, true.D, s.q, s.theta, s.dq, s.dtheta)
        _, r = sensors.sample(k, s.t_s, s.q, s.theta, s.dq, s.dtheta, plant.ddq, tj, plant.tau_m_applied)
        res = ec.step(k, r.theta, r.tau_j, r.acc)
        err.append(res.estimate.xi - np.concatenate([s.theta, s.q, s.dtheta, s.dq]))
        plant.step_cycle(res.tau_cmd)
    est = ec.observer
    print(f"\n6 joints FD fused_k: K_hat / K_true {est.K_hat / true.K}, E / N {est.stiffness.excitation}")
    assert np.all(np.isfinite(err)) and np.max(np.abs(np.asarray(err)[:, 18:])) < 0.1  # q' errors bounded
    assert np.array_equal(est.K_hat[3:], desc.K[3:])
    assert np.all(est.stiffness.ever_excited[:3])
    assert np.all(np.abs(est.K_hat[:3] / true.K[:3] - 1.0) < 0.02)  # from 9.1 % off


@pytest.fixture(scope="module")
def stream30():
    """A closed-loop 30 deg joint-1 move, noise on: (theta, tau_J, acc, u_prev) per cycle."""
    return bench_fused.record(3, 520)


def _fused_k(desc, stream) -> StiffnessAdaptiveEstimator:
    est = StiffnessAdaptiveEstimator(desc, 1e-3)
    est.reset(initial_state_from_rest(stream[0][0], desc.K, desc.model))
    return est


@pytest.mark.parametrize("flagged_at", [300, 304, 309])  # slots 0, 4 and 9 of the block that ends in cycle 309
def test_a_cycle_on_the_models_q_dd_keeps_its_block_and_the_settling_blocks_out_of_K4(stream30, flagged_at) -> None:
    """(K3) is circular on the model's q'' (computed from tau_J): a block with one such cycle (the
    accelerometer flagged in its first, fifth or last cycle) adds nothing to (K4)'s sums, nor do the
    ``settle_blocks`` after it
    (10 / a for the filters to forget it); from the next block on they accumulate again. The same
    stream unflagged changes the sums at every block end (forgetting and new terms): the test can
    tell the two apart."""
    desc, stream = stream30
    runs = {}
    for flag in (None, flagged_at):
        est = _fused_k(desc, stream)
        E = {}
        for k, (theta, tau_j, acc, u_prev) in enumerate(stream):
            est.update(theta, u_prev, tau_j, acc=acc, acc_usable=k != flag)
            block = est.stiffness.settings.block_cycles
            if k % block == block - 1:
                E[k] = est.stiffness.E.copy()
        runs[flag] = (E, est.stiffness.settle_blocks)
    E, settle = runs[flagged_at]
    ends = [299 + 10 * i for i in range(settle + 3)]  # the block before, the flagged one, the settling ones, the next
    assert settle >= 1 and np.all(E[299] > 0.0)
    for k in ends[1:-1]:
        assert np.array_equal(E[k], E[299]), k  # not accumulated (not even forgotten)
    assert np.all(E[ends[-1]] != E[299])  # accumulated again
    E_plain, _ = runs[None]
    assert all(np.all(E_plain[a] != E_plain[b]) for a, b in zip(ends, ends[1:]))


def test_every_cycles_sample_reaches_K4_through_a_reset_a_redesign_and_a_pending_one(stream30) -> None:
    """The stiffness estimate takes each cycle's (q'' the update used, theta, tau_J) and whether that
    q'' was measured: a separate StiffnessEstimator fed those per cycle has the same filter states and
    sums after every cycle, bit for bit, also through a reset in mid-block, a re-design between two
    cycles and an off-cycle re-design submitted between cycles, which is applied exactly
    ``redesign_lag_cycles`` cycles later; K_hat (K_nom here) is then 2 % off the design, so the next
    re-design, back to it, follows as many cycles after."""
    desc, stream = stream30
    est = _fused_k(desc, stream)
    st = est.stiffness
    twin = StiffnessEstimator(desc.K, desc.D, 1e-3, est.noise.theta_rad, est.noise.ddq_accel_rad_s2, st.joints)
    applied = []  # the cycles whose update applied a design
    for k, (theta, tau_j, acc, u_prev) in enumerate(stream[:480]):
        if k == 203:
            est.reset(initial_state_from_rest(theta, desc.K, desc.model))
        if k == 306:
            est.redesign(est.K * 1.01)
        if k == 414:
            est._submit(est.K * 1.02)
        before, model_before = est.redesigns, est.model_cycles
        out = est.update(theta, u_prev, tau_j, acc=acc, acc_usable=k != 250)
        twin.update(theta, out.ddq, tau_j, est.model_cycles == model_before)
        assert np.array_equal(twin.x, st.x) and twin.slot == st.slot, k
        assert all(np.array_equal(getattr(twin, s), getattr(st, s)) for s in ("E", "r", "Y", "N")), k
        if est.redesigns > before:
            applied.append(k)
    lag = est.redesign_lag_cycles
    assert applied == [414 + lag - 1, 414 + 2 * lag - 1] and est.redesigns == 3  # 306's in its call
    assert est.model_cycles == 1 and np.all(st.E > 0)
