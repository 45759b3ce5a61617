"""The native plant engine (virtual_robot/native) against the Python reference (virtual_robot/plant.py).

Both engines integrate De Luca (1)/(2) by the same RK4 with friction (4), saturation, and sample the
same sensors (encoder counts, torque sensor, specific force (9)) with the same seeded noise. They are
held to 1e-9 relative on every state, sensor output and command over >= 10 s: KR15/2 with 3 and
6 joints and the LWR axis 2 under a smooth motor-PD input computed from each engine's own state,
and KR15/2 closed through the gateway (observer (12) + full-state controller (13)) in lock-step.
Relative: per quantity, max |native - python| over the run divided by max |python| over the run.
"""

from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from robot_model.description import load_robot_description
from elastic_hil.app import run_in_process
from gateway.config import load_gateway_config
from virtual_robot.config import load_robot_config
from virtual_robot.plant import ElasticJointPlant, PlantState, joint_torque, native_module, rest_state
from virtual_robot.sensors import SensorModel

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
ROBOTS = CONFIGS / "robots"
PARITY_REL = 1e-9
_ch = itertools.count()


def test_the_native_engine_is_built() -> None:
    """`bash .ci/setup` builds virtual_robot._native; the README says so, so its absence is a failure."""
    assert native_module() is not None, "virtual_robot._native is missing: run `bash .ci/setup`"
    assert ElasticJointPlant(load_robot_description(ROBOTS / "lwr_axis2.yaml")).engine == "native"


def _relative(a: np.ndarray, b: np.ndarray) -> float:
    scale = float(np.max(np.abs(b)))
    return float(np.max(np.abs(a - b))) / scale if scale > 0 else float(np.max(np.abs(a - b)))


def _encoder_mismatches(a: np.ndarray, b: np.ndarray, theta_true: np.ndarray, rad_per_count: np.ndarray) -> int:
    """Encoder readings are whole counts: they must be equal, except where the true angle lies within
    the parity tolerance of a count boundary (there 1e-16 decides the count). Returns those exceptions."""
    frac = theta_true / rad_per_count
    near = np.abs(frac - np.round(frac)) * rad_per_count <= PARITY_REL * np.max(np.abs(theta_true))
    differ = a != b
    assert not np.any(differ & ~near), "encoder counts differ away from a count boundary"
    return int(np.sum(differ))


def _motor_pd_run(engine: str, desc, substeps: int, seconds: float, seed: int = 3,
                  scheme: str = "events") -> dict[str, np.ndarray]:
    """Motor PD with gravity compensation (Albu-Schaeffer (7)) about a smooth moving reference, on the
    engine's own true motor state, friction and noise on: a bounded, exercised, reproducible run."""
    plant = ElasticJointPlant(desc, substeps=substeps, engine=engine, friction_scheme=scheme)
    sensors = SensorModel(desc, seed=seed, noise=True, engine=engine)
    assert plant.engine == engine and sensors.engine == engine
    n = desc.n
    data = desc.model.createData()
    w = 30.0  # rad/s, motor PD bandwidth
    kp, kd = desc.B * w**2, 2.0 * 0.7 * desc.B * w
    q0 = desc.q_initial_rad
    amp = np.linspace(0.3, 0.15, n)
    freq = np.linspace(0.4, 0.9, n)
    rec: dict[str, list[np.ndarray]] = {k: [] for k in ("x", "ddq", "ddtheta", "tau_f", "tau_m", "theta_meas",
                                                        "tau_meas", "acc", "acc_true", "tau_j", "theta_true")}
    for k in range(int(seconds * 1000)):
        s = plant.state
        tj = joint_torque(desc.K, desc.D, s.q, s.theta, s.dq, s.dtheta)
        truth, r = sensors.sample(k, s.t_s, s.q, s.theta, s.dq, s.dtheta, plant.ddq, tj, plant.tau_m_applied)
        t = k * 1e-3
        q_d = q0 + amp * np.sin(2 * np.pi * freq * t)
        g = pin.computeGeneralizedGravity(desc.model, data, q_d)
        tau = g + kp * (q_d + g / desc.K - s.theta) - kd * s.dtheta
        plant.step_cycle(tau)
        rec["x"].append(plant.state.vector())
        for key, v in (("ddq", plant.ddq), ("ddtheta", plant.ddtheta), ("tau_f", plant.tau_f),
                       ("tau_m", plant.tau_m_applied), ("theta_meas", r.theta), ("tau_meas", r.tau_j),
                       ("acc", r.acc), ("acc_true", truth.acc_true), ("tau_j", truth.tau_j),
                       ("theta_true", truth.theta)):
            rec[key].append(np.array(v, dtype=float))
    return {k: np.asarray(v) for k, v in rec.items()}


CASES = {  # robot, joints, substeps, friction scheme
    "kr15_3": (ROBOTS / "kr15_2.yaml", 3, 2, "events"),
    "kr15_6": (ROBOTS / "kr15_2.yaml", 6, 2, "events"),  # the 6-joint default since the event scheme (plant.py)
    "lwr_axis2": (ROBOTS / "lwr_axis2.yaml", None, 2, "events"),
    "kr15_6_held": (ROBOTS / "kr15_2.yaml", 6, 8, "held"),  # main's scheme, kept for comparison
}


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_native_and_python_agree_for_ten_seconds(case: str) -> None:
    path, joints, substeps, scheme = CASES[case]
    desc = load_robot_description(path, joints)
    py = _motor_pd_run("python", desc, substeps, 10.0, scheme=scheme)
    nat = _motor_pd_run("native", desc, substeps, 10.0, scheme=scheme)
    n = desc.n
    assert np.ptp(py["x"][:, :n], axis=0).min() > 0.1  # every joint really moved
    assert np.any(py["tau_f"] != 0.0)  # friction was on
    errors = {k: _relative(nat[k], py[k]) for k in py if k != "theta_meas"}
    rad_per_count = 2.0 * np.pi / (desc.gear_ratio * desc.encoder_counts_per_rev)
    flips = _encoder_mismatches(nat["theta_meas"], py["theta_meas"], py["theta_true"], rad_per_count)
    worst = max(errors.values())
    print(f"\n{case}: worst relative difference {worst:.2e} ({max(errors, key=errors.get)}), "
          f"encoder count flips at a boundary: {flips}")
    assert worst <= PARITY_REL, errors


def test_generic_coupling_path_agrees(tmp_path) -> None:
    """S whose S B^-1 S^T is not diagonal (two rotors on one link): the dense solve of (2) in both engines."""
    kr15 = load_robot_description(ROBOTS / "kr15_2.yaml")
    S = np.zeros((3, 3))
    S[0, 2], S[1, 2] = 1.0, 3.0
    desc = kr15.with_changes(S=S)
    plants = [ElasticJointPlant(desc, engine=e) for e in ("python", "native")]
    assert plants[0]._aba_model is None and not plants[1]._kernel.diagonal_schur
    for p in plants:
        p.state.theta += np.array([0.01, -0.02, 0.03])
    xs: list[list[np.ndarray]] = [[], []]
    for k in range(2000):
        tau = np.array([50.0, -80.0, 30.0]) * np.sin(0.02 * k)
        for p, x in zip(plants, xs):
            p.step_cycle(tau)
            x.append(np.concatenate([p.state.vector(), p.ddq, p.ddtheta]))
    assert _relative(np.asarray(xs[1]), np.asarray(xs[0])) <= PARITY_REL


def test_state_set_from_outside_is_what_the_native_engine_integrates() -> None:
    """A state assigned or changed in place between cycles is taken as is, as in the Python engine."""
    desc = load_robot_description(ROBOTS / "kr15_2.yaml")
    py, nat = (ElasticJointPlant(desc, engine=e) for e in ("python", "native"))
    for p in (py, nat):
        p.state = rest_state(desc, np.array([0.4, -1.0, 0.6]))
        p.step_cycle(np.zeros(3))
        p.state.theta += 0.01
        held = p.state.q  # a reference someone kept
        p.step_cycle(np.full(3, 5e3))  # saturates: the limit holds on both
    assert held is not nat.state.q  # fresh arrays each cycle, as the Python engine has them
    assert np.array_equal(nat.tau_m_applied, desc.torque_limit_nm)
    assert _relative(nat.state.vector(), py.state.vector()) <= PARITY_REL


def _gateway_loop(engine: str, cycles: int) -> tuple[dict[str, np.ndarray], object]:
    rc = load_robot_config(CONFIGS / "robot.yaml")
    # a long lock-step timeout: a stall of this shared host must only wait, never skip a command
    # (a skipped command changes the run itself, and the comparison would compare two different runs)
    rc = replace(rc, node=replace(rc.node, engine=engine, lockstep_timeout_s=20.0))
    gc = load_gateway_config(CONFIGS / "gateway.yaml")
    keys = ("q", "theta", "dq", "dtheta", "ddq", "tau_j", "acc_true")
    rec: dict[str, list[np.ndarray]] = {k: [] for k in (*keys, "command")}

    def hook(k, robot, gateway, stop) -> None:
        if k > 0:  # what the previous cycle produced: the state it sampled, and the command it applied
            for key in keys:
                rec[key].append(np.array(getattr(robot.last_truth, key)))
            rec["command"].append(robot.plant.tau_m_applied.copy())

    run = run_in_process(rc, gc, cycles, None, channel=f"parity-{engine}-{next(_ch)}", robot_hook=hook)
    assert run.robot.plant.engine == engine
    st = run.robot.stats
    assert st.commands_fresh == cycles and st.lockstep_timeouts == 0 and st.commands_missed == 0, st
    return {k: np.asarray(v) for k, v in rec.items() if v}, run


@pytest.mark.slow
def test_closed_loop_through_the_gateway_agrees_for_ten_seconds() -> None:
    """KR15/2, 3 joints, observer (12) + full-state control (13), 30 deg move, noise on, lock-step."""
    cycles = 10_000
    py, run_py = _gateway_loop("python", cycles)
    nat, run_nat = _gateway_loop("native", cycles)
    assert np.rad2deg(np.ptp(py["q"][:, 0])) > 25.0  # the move happened
    errors = {k: _relative(nat[k], py[k]) for k in py}
    worst = max(errors.values())
    print(f"\nclosed loop (gateway): worst relative difference {worst:.2e} ({max(errors, key=errors.get)}), "
          f"commands equal bit for bit: {np.array_equal(nat['command'], py['command'])}")
    assert max(errors.values()) <= PARITY_REL, errors


def test_engine_key_is_checked_and_a_missing_extension_falls_back_with_one_line(monkeypatch, capsys) -> None:
    from plumbing.validation import ConfigError
    from virtual_robot import plant as plant_module
    from virtual_robot.config import robot_config_from_mapping

    base = {"robot": "robots/lwr_axis2.yaml", "bus": {"interface": "virtual", "channel": "x"}}
    assert robot_config_from_mapping(base, CONFIGS, "robot.yaml").node.engine == "native"  # the default
    with pytest.raises(ConfigError, match=r"node\.engine: expected native or python, got 'fast'"):
        robot_config_from_mapping({**base, "node": {"engine": "fast"}}, CONFIGS, "robot.yaml")
    # the extension missing is a fault this checkout cannot produce: the import is stood in for
    monkeypatch.setattr(plant_module, "native_module", lambda: None)
    monkeypatch.setattr(plant_module._ENGINE, "said", False)
    desc = load_robot_description(ROBOTS / "lwr_axis2.yaml")
    assert ElasticJointPlant(desc).engine == "python" and SensorModel(desc).engine == "python"
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not built" in err and "engine: python" in err


def test_sensors_take_the_states_joint_torque_bit_for_bit() -> None:
    """tau_j None (what the robot node passes): both engines sample tau_J = K (theta - q) + D (theta' - q')
    of the state, De Luca (1), the same bits as joint_torque, also for a state changed in place; the
    readings are those of an explicit tau_J."""
    desc = load_robot_description(ROBOTS / "kr15_2.yaml")
    for engine in ("python", "native"):
        plant = ElasticJointPlant(desc, engine=engine)
        own, given = SensorModel(desc, seed=5, engine=engine), SensorModel(desc, seed=5, engine=engine)
        for k in range(300):
            s = plant.state
            if k == 150:
                s.theta += 0.003  # in place: the torque follows the state, not the last step
            tj = joint_torque(desc.K, desc.D, s.q, s.theta, s.dq, s.dtheta)
            t1, r1 = own.sample(k, s.t_s, s.q, s.theta, s.dq, s.dtheta, plant.ddq, None, plant.tau_m_applied)
            t2, r2 = given.sample(k, s.t_s, s.q, s.theta, s.dq, s.dtheta, plant.ddq, tj, plant.tau_m_applied)
            assert np.array_equal(t1.tau_j, tj) and np.array_equal(r1.tau_j, r2.tau_j), (engine, k)
            assert np.array_equal(r1.theta, r2.theta) and np.array_equal(r1.acc, r2.acc)
            plant.step_cycle(desc.K * (s.theta - s.q) + 40.0 * np.sin(0.01 * k))
        assert np.ptp(desc.K * (plant.state.theta - plant.state.q)) > 0  # a real, moving torque


def test_sampling_the_plants_buffer_gives_the_same_bits_as_sampling_its_arrays() -> None:
    """sample_plant (the node's call: on the native engine the kernels read the plant's last cycle output
    as one array) against sample of the same state's arrays, seed for seed, over 1,300 cycles that cross
    a noise block's edge: the same truth and readings bit for bit on both engines, also where the state
    is written in place (the buffer's views), replaced from outside (the arrays' path), the range
    saturates, q'' and the applied torque are replaced (the arrays' path), and the bias and offset are
    reassigned (a write into them in place, or a wrong size, is refused). The plant's own step reads the buffer too (a twin
    plant stepped from copies of its state arrays ends with the same bits)."""
    desc = load_robot_description(ROBOTS / "kr15_2.yaml")
    for engine in ("python", "native"):
        plant, twin = ElasticJointPlant(desc, engine=engine), ElasticJointPlant(desc, engine=engine)
        fast, ref = SensorModel(desc, seed=9, engine=engine), SensorModel(desc, seed=9, engine=engine)
        buffered = 0
        for k in range(1300):
            s = plant.state
            if k == 400:
                s.theta += 0.002  # in place: the buffer sees it
            if k == 700:
                plant.state = s.copy()  # replaced: the arrays' path until the next step
            if k == 900:
                for m in (fast, ref):
                    m.acc_bias, m.tau_offset = np.array([0.3, -0.2, 0.1]), np.array([1.0, -2.0, 0.5])
                    with pytest.raises(ValueError, match="read-only"):  # in place would reach one path only
                        m.tau_offset[0] = 3.0
                    with pytest.raises(ValueError, match="acc_bias needs 3 values"):  # refused: both keep the old
                        m.acc_bias = np.zeros(4)
            if k == 1100:  # q'' and the applied torque replaced, the state's views kept: the arrays' path
                plant.ddq, plant.tau_m_applied = plant.ddq + 1.0, plant.tau_m_applied - 2.0
                if engine == "native":
                    assert plant.cycle_buffer() is None and plant.cycle_buffer(state_only=True) is not None
            rng = 0.4 if 1000 <= k < 1010 else None
            buffered += plant.cycle_buffer() is not None
            t1, r1 = fast.sample_plant(k, plant, rng)
            t2, r2 = ref.sample(k, s.t_s, s.q, s.theta, s.dq, s.dtheta, plant.ddq, None, plant.tau_m_applied, rng)
            assert len(t1.values) == len(t2.values) == 7 * desc.n + 3  # the truth's layout on both engines
            for a, b in ((t1.values, t2.values), (r1.theta, r2.theta), (r1.tau_j, r2.tau_j), (r1.acc, r2.acc)):
                assert np.array_equal(a, b), (engine, k)
            assert r1.acc_saturated == r2.acc_saturated == (rng is not None), (engine, k)
            tau = desc.K * (s.theta - s.q) + 40.0 * np.sin(0.01 * k)
            twin.state = PlantState(s.q.copy(), s.theta.copy(), s.dq.copy(), s.dtheta.copy(), s.t_s)
            plant.step_cycle(tau)
            twin.step_cycle(tau)
            assert np.array_equal(plant.state.vector(), twin.state.vector()), (engine, k)
        assert buffered == (1297 if engine == "native" else 0)  # all but the first cycle and the two replaced
        assert np.ptp(desc.K * (plant.state.theta - plant.state.q)) > 0  # a real, moving torque


def test_sampled_truth_is_the_cycles_own_copy() -> None:
    """Truth is one array with views on read: a state written in place after sampling, or the next
    cycle, never moves a truth already sampled (both engines, both of sample's paths)."""
    desc = load_robot_description(ROBOTS / "kr15_2.yaml")
    for engine in ("python", "native"):
        plant = ElasticJointPlant(desc, engine=engine)
        sensors = SensorModel(desc, seed=2, engine=engine)
        plant.step_cycle(np.zeros(3))
        truth, _ = sensors.sample_plant(0, plant)
        kept = {f: getattr(truth, f).copy() for f in ("theta", "q", "dtheta", "dq", "ddq", "tau_j", "tau_m",
                                                       "acc_true")}
        assert np.array_equal(truth.q, plant.state.q) and np.array_equal(truth.tau_m, plant.tau_m_applied)
        plant.state.q += 0.1
        plant.step_cycle(np.full(3, 50.0))
        assert all(np.array_equal(getattr(truth, f), v) for f, v in kept.items()), engine


@pytest.mark.parametrize("engine", ["python", "native"])
def test_a_non_finite_torque_command_is_refused_by_both_engines_and_leaves_the_state(engine: str) -> None:
    """NaN never passes the stiction comparison of (4): unchecked it would hold a stuck motor for ever, or
    turn a moving one's state NaN. Both engines refuse it by joint, before any substep, state unchanged;
    the next finite command steps as if the bad one had never come."""
    desc = load_robot_description(ROBOTS / "kr15_2.yaml")
    plant = ElasticJointPlant(desc, substeps=2, engine=engine)
    twin = ElasticJointPlant(desc, substeps=2, engine=engine)
    tau = np.array([40.0, -300.0, 120.0])
    for _ in range(20):  # moving, some motors stuck, some sliding
        plant.step_cycle(tau)
        twin.step_cycle(tau)
    before = [a.copy() for a in (plant.state.q, plant.state.theta, plant.state.dq, plant.state.dtheta)]
    for bad, joint in ((np.array([np.nan, 0.0, 0.0]), 1), (np.array([0.0, 0.0, np.inf]), 3),
                       (np.array([0.0, -np.inf, np.nan]), 2)):
        with pytest.raises(ValueError, match=rf"joint {joint} is not finite"):
            plant.step_cycle(bad)
    after = (plant.state.q, plant.state.theta, plant.state.dq, plant.state.dtheta)
    assert all(np.array_equal(a, b) for a, b in zip(before, after))
    plant.step_cycle(tau)
    twin.step_cycle(tau)
    assert np.array_equal(plant.state.q, twin.state.q) and np.array_equal(plant.state.dtheta, twin.state.dtheta)
