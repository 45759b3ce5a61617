"""The fused estimator (issue 12): encoder + torque sensor + accelerometer, a disturbance state.

Its error dynamics are the designed (Kalman) ones, its steady state is unbiased under a constant
motor friction torque that (12) does not know about, a flagged accelerometer leaves it on encoder
and torque alone (bounded, recovering), and on the FD layout it estimates all six joints."""

from __future__ import annotations

from pathlib import Path

import cantools
import numpy as np
import pytest

from drivers.config import ConfigError
from drivers.frames import DEFAULT_DBC
from drivers.robot_description import load_robot_description
from gateway.config import gateway_config_from_mapping
from gateway.estimation import EstimationControl, MoveSpec
from gateway.fused_observer import (
    WIRE_LSB, FusedEstimator, designed_eigenvalues, error_map, fused_matrices, noise_figures,
)
from gateway.observer import AccelerationObserver
from virtual_robot.plant import ElasticJointPlant, joint_torque
from virtual_robot.sensors import SensorModel

ROBOTS = Path(__file__).resolve().parents[1] / "configs" / "robots"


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


@pytest.mark.parametrize("seed", range(4))
def test_error_dynamics_equal_the_designed_ones_for_random_B_K_D(kr15, seed: int) -> None:
    """The implemented update, applied to an error alone (true state, inputs and outputs zero), is
    the map e_k = (I - L H) Phi e_{k-1}; its eigenvalues equal the Kalman design's closed loop
    Phi - Phi P H^T (H P H^T + R)^-1 H (from the DARE solution P), to 1e-9."""
    rng = np.random.default_rng(seed)
    n = kr15.n
    desc = kr15.with_changes(B=rng.uniform(0.5, 60.0, n), K=rng.uniform(2e3, 2e5, n), D=rng.uniform(1.0, 150.0, n))
    est = FusedEstimator(desc, 1e-3)
    m = 6 * n
    cols = []
    for i in range(m):
        est.state = np.eye(m)[i].copy()
        est._a_prev = np.zeros(n)
        est.update(np.zeros(n), np.zeros(n), np.zeros(n), ddq=np.zeros(n))
        cols.append(est.state.copy())
    implemented = np.column_stack(cols)
    L = est.gains["accel"]
    assert np.allclose(implemented, error_map(est.Phi, est.H, L), atol=1e-9)
    designed = designed_eigenvalues(est.Phi, est.H, est.P["accel"], est.R)
    assert _match(np.linalg.eigvals(implemented), designed) < 1e-9
    assert np.max(np.abs(designed)) < 1.0
    for mode in ("accel", "model"):
        assert _match(est.eigenvalues[mode], designed_eigenvalues(est.Phi, est.H, est.P[mode], est.R)) < 1e-9


def test_model_matrices_are_the_motor_row_with_d_and_the_transmission_torque(kr15) -> None:
    """A z' = theta'' of the motor row B theta'' = u + d - tau_J - S^T q'', q'' = a - b, H z = (theta, tau_J)."""
    rng = np.random.default_rng(3)
    n = kr15.n
    A, Gu, Ga, H = fused_matrices(kr15.B, kr15.K, kr15.D, kr15.S)
    z, u, a = rng.normal(size=6 * n), rng.normal(size=n), rng.normal(size=n)
    th, q, dth, dq, d, b = z.reshape(6, n)
    tau_j = kr15.K * (th - q) + kr15.D * (dth - dq)
    zdot = A @ z + Gu @ u + Ga @ a
    assert np.allclose(kr15.B * zdot[2 * n:3 * n], u + d - tau_j - kr15.S.T @ (a - b))
    assert np.allclose(zdot[3 * n:4 * n], a - b) and np.allclose(zdot[4 * n:], 0.0)
    assert np.allclose(H @ z, np.concatenate([th, tau_j]))


def test_steady_state_is_unbiased_under_a_constant_motor_friction_torque(kr15) -> None:
    """At rest with a torsion delta held by a constant friction f the estimator does not know of
    (applied u = K delta + f), the fused estimate converges to the true torsion and d to -f;
    observer (12), fed the same torque, keeps a torsion bias."""
    n = kr15.n
    q0 = np.array([0.1, -1.4, 1.5])
    delta = np.array([2e-4, -3e-4, 1e-4])
    f = np.array([15.0, -25.0, 12.0])
    theta = q0 + delta
    tau_j = kr15.K * delta
    u = tau_j + f
    est = FusedEstimator(kr15, 1e-3)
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
                 substeps: int = 2, wire_layout: str | None = "classical"):
    plant = ElasticJointPlant(desc, substeps=substeps)
    sensors = SensorModel(desc, seed=seed, noise=True)
    ec = EstimationControl(desc, 1e-3, "full_state", move=move, observer_kind=kind, wire_layout=wire_layout)
    err = []
    for k in range(cycles):
        s = plant.state
        tj = joint_torque(desc.K, desc.D, s.q, s.theta, s.dq, s.dtheta)
        _, r = sensors.sample(k, s.t_s, s.q, s.theta, s.dq, s.dtheta, plant.ddq, tj, plant.tau_m_applied)
        res = ec.step(k, r.theta, r.tau_j, r.acc, acc_faulted=k in flag)
        err.append(res.estimate.xi - np.concatenate([s.theta, s.q, s.dtheta, s.dq]))
        plant.step_cycle(res.tau_cmd)
    return np.asarray(err), ec


def _torsion_dq(err: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.abs(err[:, :n] - err[:, n:2 * n]), np.abs(err[:, 3 * n:])


def test_accelerometer_flagged_for_200_cycles_the_estimate_stays_bounded_and_recovers(kr15) -> None:
    """Flagged in the middle of the 30 deg move (cycles 400-599): encoder and torque alone, bounded;
    once the flag clears, the errors are back to those of an unflagged run."""
    move = MoveSpec(1, np.deg2rad(30.0), 0.6, 0.2, 1.2)
    n = kr15.n
    flagged, ec = _closed_loop(kr15, move, 1200, flag=range(400, 600))
    clean, _ = _closed_loop(kr15, move, 1200)
    assert ec.acc_flagged_cycles == 200 and ec.observer.model_cycles == 200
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
    assert gc.observer_kind == "fused" and gc.nominal.n == 6
    move = MoveSpec(amplitudes_rad=(0.1, 0.1, -0.1, 0.3, 0.3, 0.3), duration_s=0.5, start_s=0.1, total_s=0.8)
    err, ec = _closed_loop(desc, move, 800, substeps=8, wire_layout="fd")
    n = 6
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
    assert gc.nominal.n == 6 and gc.observer_kind == "fused" and gc.bus.layout == "fd"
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
    import pinocchio as pin

    from virtual_robot.plant import rest_state

    data = kr15.model.createData()
    best = None
    for q3 in np.linspace(0.0, 2.6, 261):
        q = np.array([0.0, -1.5708, q3])
        pin.framesForwardKinematics(kr15.model, data, q)
        r = np.linalg.norm(data.oMf[kr15.accel_frame_id].translation[:2])
        best = (r, q) if best is None or r < best[0] else best
    rest = rest_state(kr15, best[1])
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
