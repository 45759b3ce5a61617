"""The fused estimator: encoder + torque sensor + accelerometer, disturbance, q''-bias
and torque-offset states.

Its error dynamics are the designed (Kalman) ones, the torque sensor's offset is observable through
the link row of (1) exactly where q'' is measured (ranks), its steady state is unbiased under a
constant motor friction torque that (12) does not know about and under a constant torque-sensor
offset, a flagged accelerometer leaves it on encoder and torque alone (bounded, recovering, the
offset held), and on the FD layout it estimates all six joints."""

from __future__ import annotations

from pathlib import Path

import cantools
import numpy as np
import pinocchio as pin
import pytest

from plumbing.validation import ConfigError
from drivers.frames import DEFAULT_DBC
from tests.conftest import folded_pose
from robot_model.description import load_robot_description
from gateway.config import gateway_config_from_mapping
from gateway.runtime.update import EstimationControl, EstimationSettings
from gateway.estimation.registry import ObserverSettings
from gateway.control.moves import MoveSpec
from robot_model.dynamics import mass_matrix
from gateway.estimation.fused import (
    STATES, WIRE_LSB, FusedEstimator, Prior, correct, designed_eigenvalues, error_map, fused_matrices, noise_figures,
    observability_rank, predict,
)
from gateway.estimation.observer import AccelerationObserver, initial_state_from_rest
from virtual_robot.plant import ElasticJointPlant, joint_torque
from virtual_robot.sensors import SensorModel

ROBOTS = Path(__file__).resolve().parents[2] / "configs" / "robots"


@pytest.fixture(scope="module")
def kr15():
    return load_robot_description(ROBOTS / "kr15_2.yaml")


def _match(a: np.ndarray, b: np.ndarray) -> float:
    """Largest distance between two eigenvalue sets, matched greedily (nearest first)."""
    b = list(b)
    worst = 0.0
    for x in a:
        i = int(np.argmin([abs(x - y) for y in b]))
        worst = max(worst, abs(x - b.pop(i)))
    return worst


def implemented_error_map(est, mode: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(the error map the update implements, column by column from its prediction and correction
    applied to an error alone (inputs and outputs zero), the Kalman design's closed-loop
    eigenvalues, the held states' eigenvalues 1) for one mode; checks the map equals
    error_map(Phi, H, L) on the way (test_stiffness uses it after a re-design too)."""
    n, design = est.n, est.design
    gs = design.gains(mode)
    m = STATES * n
    zero = np.zeros(n)
    cols = [correct(gs, predict(design, np.eye(m)[i], zero, zero, zero), np.zeros(gs.H.shape[0])) for i in range(m)]
    implemented = np.column_stack(cols)
    assert np.allclose(implemented, error_map(design.Phi, gs.H, gs.L), atol=1e-9)
    k = gs.keep
    designed = designed_eigenvalues(design.Phi[np.ix_(k, k)], gs.H[:, k], gs.P, gs.R)
    return implemented, designed, np.ones(m - len(k))


@pytest.mark.parametrize("seed, link", [(0, True), (1, True), (2, True), (3, False)])
def test_error_dynamics_equal_the_designed_ones_for_random_B_K_D(kr15, seed: int, link: bool) -> None:
    """The implemented linear step, applied to an error alone (true state, inputs and outputs zero),
    is the map e_k = (I - L H) Phi e_{k-1}; its eigenvalues equal the Kalman design's closed loop
    Phi - Phi P H^T (H P H^T + R)^-1 H (from the DARE solution P), to 1e-9. In the model mode (no
    link row y3; and in every mode of ``fused``, offset_state False) the offsets are held: the
    design's eigenvalues plus n eigenvalues exactly 1."""
    rng = np.random.default_rng(seed)
    n = kr15.n
    desc = kr15.with_changes(B=rng.uniform(0.5, 60.0, n), K=rng.uniform(2e3, 2e5, n), D=rng.uniform(1.0, 150.0, n))
    est = FusedEstimator(desc, 1e-3, offset_state=link)
    for mode in ("accel", "model"):
        implemented, designed, held = implemented_error_map(est, mode)
        assert len(held) == (0 if mode == "accel" and link else n)
        assert _match(np.linalg.eigvals(implemented), np.concatenate([designed, held])) < 1e-9
        assert np.max(np.abs(designed)) < 1.0
        assert _match(est.design.gains(mode).eigenvalues, np.concatenate([designed, held])) < 1e-9


def test_one_cycle_is_the_prediction_with_the_foh_and_the_correction_on_the_link_row(kr15) -> None:
    """update() for random states and inputs equals, to rounding, the equations written out once
    more: the prediction T v + G1 (a_k - a_(k-1)) with T = [Phi Gu G0 G1] over
    v = (z, u_(k-1), a_(k-1), a_(k-1)), y3 = link_row_residual at its q, q', d, b, o, and the
    correction (I - L H) z- + L y."""
    rng = np.random.default_rng(11)
    n = kr15.n
    est = FusedEstimator(kr15, 1e-3, offset_state=True)
    ref = FusedEstimator(kr15, 1e-3, offset_state=True)
    d, gs = ref.design, ref.design.accel
    T = np.hstack([d.Phi, d.Gu, d.G0, d.G1])
    for _ in range(5):
        z = np.concatenate([kr15.q_initial_rad + rng.normal(0, 0.1, n), kr15.q_initial_rad, rng.normal(0, 0.3, 2 * n),
                            rng.normal(0, 10, n), rng.normal(0, 0.05, n), rng.normal(0, 2, n)])
        z[n:2 * n] = z[:n] - rng.normal(0, 1e-3, n)
        u, a_prev, a = rng.normal(0, 300, n), rng.normal(0, 2, n), rng.normal(0, 2, n)
        theta, tau_j = z[:n] + rng.normal(0, 1e-4, n), rng.normal(0, 500, n)
        est.state, est._a_prev = z.copy(), a_prev.copy()
        est.update(theta, u, tau_j, ddq=a)
        v = np.concatenate([z, u, a_prev, a_prev])
        prior = T @ v
        r = ref.link_row_residual(Prior.of(prior, n), a, tau_j, u)
        y = np.concatenate([theta, tau_j, r])
        z_pred = prior + d.G1 @ (a - a_prev)
        want = (np.eye(STATES * n) - gs.L @ gs.H) @ z_pred + gs.L @ y
        assert np.max(np.abs(est.state - want) / (1.0 + np.abs(want))) < 1e-9


@pytest.mark.parametrize("mode", ["accel", "model"])
def test_a_nan_reading_is_flagged_in_its_cycle(kr15, mode: str) -> None:
    """At rest, a reading with a NaN encoder or torque value in a cycle past the first (the third)
    makes the new state non-finite and is flagged singular in that cycle; the same cycles without
    it are not."""
    n = kr15.n
    xi0 = initial_state_from_rest(kr15.q_initial_rad, kr15.K, kr15.model)
    tau_rest = np.asarray(pin.computeGeneralizedGravity(kr15.model, kr15.model.createData(), xi0[n:2 * n]))
    for bad in (None, "theta", "tau_j"):
        est = FusedEstimator(kr15, 1e-3, offset_state=True)
        est.reset(xi0)
        flags = []
        for k in range(4):
            theta, tau_j = xi0[:n].copy(), tau_rest.copy()
            if k == 2 and bad == "theta":
                theta[1] = np.nan
            if k == 2 and bad == "tau_j":
                tau_j[2] = np.nan
            # a given q'' runs the accel mode's gains (measured), no accelerometer the model mode's
            with np.errstate(invalid="ignore"):
                got = est.update(theta, np.zeros(n), tau_j, ddq=np.zeros(n) if mode == "accel" else None)
            flags.append(got.singular)
        assert flags[:3] == [False, False, bad is not None], (bad, flags)
        assert (bad is None) == bool(np.all(np.isfinite(est.state)))


def test_model_matrices_are_the_motor_row_with_d_and_the_sensors_with_the_offset(kr15) -> None:
    """A z' = theta'' of the motor row B theta'' = u + d - tau_J - S^T q'', q'' = a - b; H z = (theta,
    tau_J + o, o - M0 b) for the link rows."""
    rng = np.random.default_rng(3)
    n = kr15.n
    M0 = mass_matrix(kr15.model, kr15.model.createData(), kr15.q_initial_rad)
    A, Gu, Ga, H = fused_matrices(kr15.B, kr15.K, kr15.D, kr15.S, M0, (0, 2))
    z, u, a = rng.normal(size=STATES * n), rng.normal(size=n), rng.normal(size=n)
    th, q, dth, dq, d, b, o = z.reshape(STATES, n)
    tau_j = kr15.K * (th - q) + kr15.D * (dth - dq)
    zdot = A @ z + Gu @ u + Ga @ a
    assert np.allclose(kr15.B * zdot[2 * n:3 * n], u + d - tau_j - kr15.S.T @ (a - b))
    assert np.allclose(zdot[3 * n:4 * n], a - b) and np.allclose(zdot[4 * n:], 0.0)
    assert np.allclose(H @ z, np.concatenate([th, tau_j + o, (o - M0 @ b)[[0, 2]]]))


def test_the_link_row_residual_measures_the_offset_less_M_times_the_q_ddot_bias(kr15) -> None:
    """De Luca (1)/(2) link row M(q) q'' + S theta'' + c + g = tau_J: with tau_J,meas = tau_J + o and
    a = q'' + b and the bias known, y3 = tau_J,meas - (M(q) (a - b) + c + g + S theta'') - M0 b =
    o - M0 b exactly (theta'' from the motor row; the plant's own forward dynamics give the
    consistent q'', theta''); with b unknown (b_hat = 0) it is o - M(q) b."""
    rng = np.random.default_rng(5)
    n = kr15.n
    plant = ElasticJointPlant(kr15, substeps=1, engine="python")
    est = FusedEstimator(kr15, 1e-3)
    for _ in range(5):
        q, dq = kr15.q_initial_rad + rng.normal(0, 0.3, n), rng.normal(0, 0.5, n)
        theta, dtheta = q + rng.normal(0, 1e-3, n), dq + rng.normal(0, 1e-2, n)
        u, o, b = rng.normal(0, 200, n), rng.normal(0, 2, n), rng.normal(0, 0.05, n)
        ddq, _ = plant.accelerations(q, theta, dq, dtheta, u)
        tau_j = joint_torque(kr15.K, kr15.D, q, theta, dq, dtheta)
        r = est.link_row_residual(Prior(q, dq, np.zeros(n), b, o), ddq + b, tau_j + o, u)
        assert np.max(np.abs(r - (o - est.M0 @ b))) < 1e-8
        r0 = est.link_row_residual(Prior(q, dq, np.zeros(n), np.zeros(n), o), ddq + b, tau_j + o, u)
        M = mass_matrix(kr15.model, kr15.model.createData(), q)
        SBS = kr15.S @ np.diag(1.0 / kr15.B) @ kr15.S.T  # theta'' computed with a for q'' (3e-5 kg m^2)
        assert np.max(np.abs(r0 - (o - (M - SBS) @ b))) < 1e-8


def test_the_offset_is_observable_exactly_where_the_link_row_is_measured(kr15) -> None:
    """PBH ranks of (A, H): per joint 6 of 7 without y3 (o unobservable: theta and tau_J alone see
    only K delta + o and d + o), 7 of 7 with it; the coupled model 7n - n and 7n."""
    n = kr15.n
    M0 = mass_matrix(kr15.model, kr15.model.createData(), kr15.q_initial_rad)
    for j in range(n):
        s = slice(j, j + 1)
        for rows, rank in (((), 6), ((0,), 7)):
            A, _, _, H = fused_matrices(kr15.B[s], kr15.K[s], kr15.D[s], None, M0[s, s], rows)
            assert observability_rank(A, H) == rank, (j, rows)
    A, _, _, H0 = fused_matrices(kr15.B, kr15.K, kr15.D, kr15.S, M0, ())
    _, _, _, H3 = fused_matrices(kr15.B, kr15.K, kr15.D, kr15.S, M0, (0, 1, 2))
    assert observability_rank(A, H0) == STATES * n - n
    assert observability_rank(A, H3) == STATES * n
    # and the estimator's own gain sets: the model mode leaves the offsets out of its design
    est = FusedEstimator(kr15, 1e-3, offset_state=True)
    assert len(est.design.accel.keep) == STATES * n and len(est.design.model.keep) == STATES * n - n
    assert len(FusedEstimator(kr15, 1e-3).design.accel.keep) == STATES * n - n  # kind fused: o held at 0


def _at_rest(kr15, q0: np.ndarray, offset: np.ndarray, f: np.ndarray, cycles: int, **kw):
    """A pure-model simulation at rest in gravity: theta, tau_J of rest_state(q0) with the sensor's
    offset, the accelerometer's noise-free output (bias included), motor torque g(q) + f."""
    from virtual_robot.plant import rest_state

    n = kr15.n
    rest = rest_state(kr15, q0)
    delta = rest.theta - rest.q
    tau_j = kr15.K * delta
    sensors = SensorModel(kr15, noise=False)
    acc = sensors.specific_force(rest.q, np.zeros(n), np.zeros(n)) + kr15.accelerometer.bias_mps2
    est = FusedEstimator(kr15, 1e-3, **kw)
    est.reset(np.concatenate([rest.theta, rest.theta, np.zeros(2 * n)]))  # q off by the torsion at start
    for _ in range(cycles):
        out = est.update(rest.theta, tau_j + f, tau_j + offset, acc=acc)
    return est, out, delta


def test_a_constant_torque_sensor_offset_is_estimated_and_the_torsion_is_unbiased(kr15) -> None:
    """At rest in gravity with the accelerometer's bias, a friction torque f holding the motor and
    the torque sensor's offset o (configs/robots/kr15_2.yaml: 1, -2, 0.5 N m): the offset state
    converges to o (1e-9 N m) and d to -f (1e-9 relative), the torsion to the truth (1e-9 rad); without the offset
    state (the previous design) the torsion is off by o / K, as for the naive theta - tau_J / K."""
    n = kr15.n
    q0 = np.array([0.1, -1.4, 1.5])
    offset = np.array([1.0, -2.0, 0.5])
    f = np.array([15.0, -25.0, 12.0])
    est, out, delta = _at_rest(kr15, q0, offset, f, 30000, offset_state=True, rest_calibration=False)
    torsion = out.xi[:n] - out.xi[n:2 * n]
    print(f"\noffset error {est.torque_offset_nm - offset} N m, torsion error {torsion - delta} rad")
    assert np.max(np.abs(est.torque_offset_nm - offset)) < 1e-9
    assert np.max(np.abs(torsion - delta)) < 1e-9
    assert np.all(np.abs(est.disturbance_nm + f) < 1e-9 * np.abs(f))  # relative: d is 12-25 N m
    assert np.max(np.abs(out.xi[2 * n:])) < 1e-9  # at rest
    old, out_old, _ = _at_rest(kr15, q0, offset, f, 30000, offset_state=False, rest_calibration=False)
    torsion_old = out_old.xi[:n] - out_old.xi[n:2 * n]
    assert np.allclose(torsion_old - delta, offset / kr15.K, rtol=1e-6, atol=1e-12)


def test_the_rest_calibration_gives_the_offset_from_the_first_sample(kr15) -> None:
    """At rest tau_J = g(q) (link row of (1) with q' = q'' = 0): started as the gateway starts
    (initial_state_from_rest: q_hat = theta - K^-1 g(q_hat), exact at rest with the plant's K), the
    first update's offset is tau_J,meas - g(q_hat) = o, on every joint, before any y3 averaging;
    without the calibration it starts at zero and needs the filter's settling time."""
    from gateway.estimation.observer import initial_state_from_rest
    from virtual_robot.plant import rest_state

    n = kr15.n
    rest = rest_state(kr15, np.array([0.1, -1.4, 1.5]))
    offset = np.array([1.0, -2.0, 0.5])
    tau_j = kr15.K * (rest.theta - rest.q)
    acc = SensorModel(kr15, noise=False).specific_force(rest.q, np.zeros(n), np.zeros(n)) + kr15.accelerometer.bias_mps2
    for calibrate, bound in ((True, 1e-6), (False, None)):
        est = FusedEstimator(kr15, 1e-3, offset_state=True, rest_calibration=calibrate)
        est.reset(initial_state_from_rest(rest.theta, kr15.K, kr15.model))
        est.update(rest.theta, tau_j, tau_j + offset, acc=acc)
        err = np.max(np.abs(est.torque_offset_nm - offset))
        if calibrate:
            assert err < bound
        else:
            assert err > 0.3


@pytest.mark.parametrize("link", [False, True])
def test_steady_state_is_unbiased_under_a_constant_motor_friction_torque(kr15, link: bool) -> None:
    """At rest in gravity (the link row holds: tau_J = g(q)) with the torsion held by a constant
    friction f the estimator does not know of (applied u = g + f), the fused estimate converges to
    the true torsion and d to -f; observer (12), fed the same torque, keeps a torsion bias."""
    from virtual_robot.plant import rest_state

    n = kr15.n
    rest = rest_state(kr15, np.array([0.1, -1.4, 1.5]))
    theta = rest.theta
    delta = rest.theta - rest.q
    f = np.array([15.0, -25.0, 12.0])
    tau_j = kr15.K * delta
    u = tau_j + f
    est = FusedEstimator(kr15, 1e-3, offset_state=link)
    est.reset(np.concatenate([theta, theta, np.zeros(2 * n)]))
    obs = AccelerationObserver(kr15.B, kr15.K, kr15.D, 1e-3, S=kr15.S)
    obs.reset(np.concatenate([theta, theta, np.zeros(2 * n)]))
    for _ in range(8000):
        out = est.update(theta, u, tau_j, ddq=np.zeros(n))
        o12 = obs.update(theta, u, ddq=np.zeros(n))
    torsion = out.xi[:n] - out.xi[n:2 * n]
    assert np.max(np.abs(torsion - delta)) < 1e-9
    assert np.max(np.abs(est.disturbance_nm + f)) < 1e-4
    assert np.max(np.abs(out.xi[2 * n:])) < 1e-9  # at rest
    bias12 = o12.xi[:n] - o12.xi[n:2 * n] - delta
    assert np.min(np.abs(bias12)) > 1e-5  # (12) attributes the friction to the spring


def _closed_loop(desc, move: MoveSpec, cycles: int, kind: str = "fused", flag: range = range(0), seed: int = 1,
                 substeps: int = 2, wire_layout: str | None = "classical", noise: bool = True, offsets: list = None):
    plant = ElasticJointPlant(desc, substeps=substeps)
    sensors = SensorModel(desc, seed=seed, noise=noise)
    if offsets is not None:  # the torque sensor's offset (and the accelerometer's bias) without the noise
        sensors.tau_offset = np.ascontiguousarray(desc.torque_offset_nm, dtype=float)
        sensors.acc_bias = np.ascontiguousarray(desc.accelerometer.bias_mps2, dtype=float)
    ec = EstimationControl(desc, EstimationSettings(1e-3, observer=ObserverSettings(kind), move=move, wire_layout=wire_layout))
    err = []
    for k in range(cycles):
        s = plant.state
        tj = joint_torque(desc.K, desc.D, s.q, s.theta, s.dq, s.dtheta)
        _, r = sensors.sample(k, s.t_s, s.q, s.theta, s.dq, s.dtheta, plant.ddq, tj, plant.tau_m_applied)
        res = ec.step(k, r.theta, r.tau_j, r.acc, acc_faulted=k in flag)
        err.append(res.estimate.xi - np.concatenate([s.theta, s.q, s.dtheta, s.dq]))
        plant.step_cycle(res.tau_cmd)
        if offsets is not None:
            offsets.append(ec.observer.torque_offset_nm.copy())
    return np.asarray(err), ec


def test_noise_free_closed_loop_the_offset_is_estimated_and_the_torsion_nearly_unbiased(kr15) -> None:
    """Lock-step closed loop (plant with its friction, full-state control on the fused estimate),
    noise free but with the torque sensor's offsets (1, -2, 0.5 N m), the accelerometer's bias and
    the encoder's counts: the 30 deg move, then rest until 2.5 s. The offset estimate is within
    1e-3 N m of the sensor's offset, the torsion error below 2 % of the o / K that the previous
    design kept. Not 1e-9 as in the pure-model test: y3 holds g(q_hat) with q_hat off by up to half
    an encoder count (sum_j |dg/dq_j| lsb_j / 2 is 2e-4 N m on joint 2 here), and the closed loop
    is still settling (its slowest error mode, about 0.6 s)."""
    move = MoveSpec(1, np.deg2rad(30.0), 0.6, 0.2, 1.2)
    n = kr15.n
    offsets: list = []
    err, ec = _closed_loop(kr15, move, 2500, kind="fused_link", noise=False, offsets=offsets)
    o_err = np.abs(offsets[-1] - kr15.torque_offset_nm)
    torsion, _ = _torsion_dq(err, n)
    print(f"\nnoise-free closed loop at 2.5 s: offset error {o_err} N m, torsion error {torsion[-1]} rad "
          f"(o / K {np.abs(kr15.torque_offset_nm) / kr15.K})")
    assert np.all(o_err < 1e-3)
    assert np.all(torsion[-1] < 2e-2 * np.abs(kr15.torque_offset_nm) / kr15.K)


def _torsion_dq(err: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.abs(err[:, :n] - err[:, n:2 * n]), np.abs(err[:, 3 * n:])


@pytest.mark.parametrize("kind", ["fused", "fused_link"])
def test_accelerometer_flagged_for_200_cycles_the_estimate_stays_bounded_and_recovers(kr15, kind: str) -> None:
    """Flagged in the middle of the 30 deg move (cycles 400-599): encoder and torque alone, bounded;
    once the flag clears, the errors are back to those of an unflagged run."""
    move = MoveSpec(1, np.deg2rad(30.0), 0.6, 0.2, 1.2)
    n = kr15.n
    offsets: list = []
    flagged, ec = _closed_loop(kr15, move, 1200, kind=kind, flag=range(400, 600), offsets=offsets)
    clean, _ = _closed_loop(kr15, move, 1200, kind=kind)
    assert ec.acc_flagged_cycles == 200 and ec.observer.model_cycles == 200
    held = np.asarray(offsets[399:600])  # no link row while flagged: the offset estimate is held
    assert np.all(held == held[0]) and (kind == "fused") == np.all(offsets[700] == held[0])
    tf, dqf = _torsion_dq(flagged, n)
    tc, dqc = _torsion_dq(clean, n)
    assert np.all(np.isfinite(flagged))
    assert np.max(tf[400:600]) < 1e-3 and np.max(dqf[400:600]) < 0.1  # bounded: 1 mrad, 0.1 rad/s
    after = slice(700, 1200)
    rms = lambda e: np.sqrt(np.mean(e**2, axis=0))  # noqa: E731
    assert np.all(rms(dqf[after]) < 1.5 * rms(dqc[after]) + 2e-4)
    assert np.all(rms(tf[after]) < 1.5 * rms(tc[after]) + 2e-6)


def test_fused_beats_observer_12_in_the_closed_loop_30_deg_move(kr15) -> None:
    """The same seed, plant and controller: fused vs (12), RMS q' and torsion error per joint."""
    move = MoveSpec(1, np.deg2rad(30.0), 0.6, 0.2, 1.2)
    n = kr15.n
    fused, _ = _closed_loop(kr15, move, 1200)
    dl, _ = _closed_loop(kr15, move, 1200, kind="deluca")
    rms = lambda e: np.sqrt(np.mean(e**2, axis=0))  # noqa: E731
    tf, dqf = _torsion_dq(fused, n)
    td, dqd = _torsion_dq(dl, n)
    print(f"\nRMS q' err fused {rms(dqf)} vs (12) {rms(dqd)}; torsion {rms(tf)} vs {rms(td)}")
    assert np.all(rms(dqf) < 0.5 * rms(dqd)) and np.all(rms(tf) < 0.7 * rms(td))


def test_six_joint_fd_closed_loop_estimates_all_six_joints() -> None:
    """FD layout, 6 elastic joints: joints 4-6 have no accelerometer and are estimated from encoder
    and torque alone; the gateway's config accepts 6 observed joints with observer.kind fused."""
    desc = load_robot_description(ROBOTS / "kr15_2.yaml", 6)
    gc = gateway_config_from_mapping(
        {"robot": str(ROBOTS / "kr15_2.yaml"), "joints_observed": 6, "observer": {"kind": "fused"},
         "bus": {"fd": True, "layout": "fd"}}, ROBOTS, "test")
    assert gc.observer.kind == "fused" and gc.nominal.n == 6
    move = MoveSpec(amplitudes_rad=(0.1, 0.1, -0.1, 0.3, 0.3, 0.3), duration_s=0.5, start_s=0.1, total_s=0.8)
    offsets: list = []
    err, ec = _closed_loop(desc, move, 800, kind="fused_link", substeps=8, wire_layout="fd", offsets=offsets)
    n = 6
    o = np.asarray(offsets)  # joints 4-6: no accelerometer, no link row: held from the rest calibration
    assert np.all(o[:, 3:] == o[0, 3:]) and np.all(np.ptp(o[:, :3], axis=0) > 0)
    assert np.all(np.abs(o[0, 3:] - desc.torque_offset_nm[3:]) < 4 * desc.torque_noise_nm[3:])
    assert np.all(np.isfinite(err))
    torsion, dq = _torsion_dq(err, n)
    rms = lambda e: np.sqrt(np.mean(e**2, axis=0))  # noqa: E731
    print(f"\n6 joints FD: RMS q' err {rms(dq)} rad/s, torsion err {rms(torsion) * 1e3} mrad")
    assert np.all(rms(dq) < 0.02) and np.all(rms(torsion) < 2e-4)
    assert ec.observer.model_cycles == 0  # joints 1-3 used the accelerometer throughout


def test_wire_resolutions_match_the_dbc() -> None:
    db = cantools.database.load_file(str(DEFAULT_DBC))
    for layout, frames in (("classical", ("ROBOT_MOTOR_POS", "ROBOT_JOINT_TORQUE", "ROBOT_ACCEL")),
                           ("fd", ("ROBOT_FD_SENSORS",) * 3)):
        got = tuple(db.get_message_by_name(f).get_signal_by_name(s).scale
                    for f, s in zip(frames, ("Theta1", "TauJ1", "AccX")))
        assert got == WIRE_LSB[layout]


def test_noise_figures_take_the_coarser_of_encoder_and_wire(kr15) -> None:
    fine, coarse = noise_figures(kr15), noise_figures(kr15, *WIRE_LSB["classical"])
    assert np.allclose(coarse.theta_rad, WIRE_LSB["classical"][0] / np.sqrt(12))  # the wire is the coarser
    assert np.all(fine.theta_rad < coarse.theta_rad) and np.all(fine.ddq_accel_rad_s2 < fine.ddq_model_rad_s2)


def test_an_unknown_observer_kind_is_refused() -> None:
    with pytest.raises(ConfigError, match="observer.kind"):
        gateway_config_from_mapping({"robot": str(ROBOTS / "kr15_2.yaml"), "observer": {"kind": "kalman"}}, ROBOTS,
                                    "test")


def test_six_joint_fd_gateway_run_estimates_and_controls_all_six(tmp_path: Path) -> None:
    """The whole gateway (runtime, assembler, FD frames on a python-can bus, MCAP) with the virtual
    robot, scenario fused_fd6: six joints observed by the fused estimator, each moved and tracked."""
    from elastic_hil.report import load_run
    from elastic_hil.scenario import load_scenario
    from elastic_hil.app import run_in_process

    sc = load_scenario("fused_fd6")
    gc, rc = sc.gateway_config(), sc.robot_config()
    assert gc.nominal.n == 6 and gc.observer.kind == "fused" and gc.bus.layout == "fd"
    r = run_in_process(rc, gc, 800, tmp_path / "run.mcap", lockstep=True)
    assert r.gateway.fault_reason == ""
    run = load_run(tmp_path / "run.mcap")
    rms = lambda e: np.sqrt(np.mean(e**2, axis=0))  # noqa: E731
    dq = rms(run.est["dq"] - run.truth["dq"])
    torsion = rms((run.est["theta"] - run.est["q"]) - (run.truth["theta"] - run.truth["q"]))
    print(f"\nfused_fd6: RMS q' err {dq} rad/s, torsion err {torsion * 1e3} mrad")
    assert run.est["dq"].shape[1] == 6
    assert np.all(dq < 0.02) and np.all(torsion < 1e-4)
    moved = run.truth["q"][-1] - run.truth["q"][0]
    assert np.all(np.abs(moved - np.deg2rad([5, 5, -5, 15, 15, 15])) < np.deg2rad(1.0))  # every joint tracked


def test_at_a_singular_T_A_it_goes_on_with_encoder_and_torque_alone(kr15) -> None:
    """Folded so the sensor sits on axis 1 (sigma_min(T_A) -> 0, De Luca et al. Fig. 2), at rest in
    gravity: the cycle is flagged singular, q'' comes from the link row and the measured torque
    (no accelerometer), the model gains are used, and the estimate stays at the true rest state."""
    from virtual_robot.plant import rest_state

    rest = rest_state(kr15, folded_pose(kr15))
    n = kr15.n
    tau_j = kr15.K * (rest.theta - rest.q)
    acc = SensorModel(kr15, noise=False).specific_force(rest.q, np.zeros(n), np.zeros(n)) + np.array([0.05, -0.05, 0.02])
    est = FusedEstimator(kr15, 1e-3)
    x_true = np.concatenate([rest.theta, rest.q, np.zeros(2 * n)])
    est.reset(x_true)
    for _ in range(500):
        out = est.update(rest.theta, tau_j, tau_j, acc=acc)  # motor torque = spring torque: at rest
    assert out.singular and est.singular_cycles == 500 and est.model_cycles == 500
    assert np.max(np.abs(out.xi - x_true)) < 1e-8
