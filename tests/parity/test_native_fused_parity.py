"""The fused estimators on the two engines agree: the native
cycle (gateway/native/fused.hpp in GatewayCycle: the fused update, fused_k's stiffness estimate, the
controller and friction (4) in one call per cycle) against the Python reference
(gateway/estimation/fused.py FusedEstimator.update, gateway/estimation/stiffness.py), in closed loops of 10 s on
the virtual robot.

The loop is closed as in tests/parity/test_native_parity.py (its module doc says why): the plant is driven by
the native engine's command, both engines get the same measurements and the torque that was applied.
The figure per quantity (theta, q, theta', q', the disturbance d, the q'' bias b, the torque offset o,
q'' and the command): the largest difference over the run relative to the largest magnitude of that
quantity in the run (a quantity that is zero throughout, o of kind fused, must be zero on both).
fused_k's re-designs (Python, two DAREs, handed to the native cycle with the shifted state) must
happen in the same cycles on both engines: the stiffness gate (excitation, fit, steady ring, dead
band) compares sums that Eigen and numpy add in different orders, so a decision sensitive at 1e-10
could flip; none does in these cases (asserted, not assumed).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from robot_model.description import load_robot_description
from gateway.runtime.update import EstimationControl, EstimationSettings
from gateway.control.design import ControllerSettings
from gateway.estimation.registry import ObserverSettings
from gateway.control.moves import MoveSpec
from virtual_robot.plant import ElasticJointPlant, joint_torque
from virtual_robot.sensors import SensorModel

ROBOTS = Path(__file__).resolve().parents[2] / "configs" / "robots"
SECONDS = 10.0
REL_TOL = 1e-9
GROUPS = ("theta", "q", "theta'", "q'", "d", "b", "o", "q''", "tau_cmd")


def fused_shadow_loop(kind: str, joints: int = 3, layout: str = "classical", k_scale: float = 1.0,
                      seconds: float = SECONDS, flag: range = range(0), nan_at: int | None = None,
                      nan_signal: str = "tau_j") -> dict:
    """Both engines on one plant (the native engine's command drives it); per cycle the full fused
    state, q'', the command, sigma_min, the singular flag and the re-design count of each engine.
    ``k_scale``: the plant's K over the gateway's nominal K (fused_k must find it: re-designs);
    ``flag``: cycles with the accelerometer flagged (the robot's saturation report);
    ``nan_at``: a cycle whose ``nan_signal`` reading (tau_j or acc) is NaN (a NaN torque reading makes
    the state and the command non-finite: the loop stops there, as the gateway faults on it)."""
    nominal = load_robot_description(ROBOTS / "kr15_2.yaml", joints)
    truth = nominal.with_changes(K=nominal.K * k_scale) if k_scale != 1.0 else nominal
    n, cycles = joints, int(round(seconds * 1000))
    amplitude = np.deg2rad(30.0 if joints <= 3 else 10.0)
    move = MoveSpec(1, amplitude, 0.6, 0.2, seconds)
    engines = [EstimationControl(nominal, EstimationSettings(1e-3, ControllerSettings("full_state"), ObserverSettings(kind), move, layout, e)) for e in ("native", "python")]
    assert [ec.engine for ec in engines] == ["native", "python"]
    plant = ElasticJointPlant(truth, substeps=2 if joints <= 3 else 8)
    sensors = SensorModel(truth, seed=3, noise=True)
    rec = np.zeros((2, cycles, 9 * n))
    sigma = np.zeros((2, cycles))
    singular = np.zeros((2, cycles), dtype=bool)
    redesigns = np.zeros((2, cycles), dtype=int)
    applied = np.zeros(n)
    last = cycles
    for k in range(cycles):
        if k == cycles // 2 and cycles >= 4000:  # a second move planned at run time (back, on every observed joint)
            for ec in engines:
                ec.plan_move(k, 1, 0.0, 0.8, amplitudes_rad=np.full(n, -0.5 * amplitude))
        s = plant.state
        tj = joint_torque(truth.K, truth.D, s.q, s.theta, s.dq, s.dtheta)
        _, r = sensors.sample(k, s.t_s, s.q, s.theta, s.dq, s.dtheta, plant.ddq, tj, plant.tau_m_applied)
        acc, tau_meas = r.acc, r.tau_j
        if k == nan_at:
            acc, tau_meas = (np.full(3, np.nan), tau_meas) if nan_signal == "acc" else (acc, np.full(n, np.nan))
        for i, ec in enumerate(engines):
            res = ec.step(k, r.theta, tau_meas, acc, tau_applied_prev=applied, acc_faulted=k in flag)
            ob = ec.observer
            rec[i, k, :7 * n] = ob._native.fused_state() if i == 0 else ob.state
            rec[i, k, 7 * n:8 * n] = res.estimate.ddq
            rec[i, k, 8 * n:] = res.tau_cmd
            assert np.array_equal(res.estimate.xi, rec[i, k, :4 * n], equal_nan=True)  # xi is the state's head
            sigma[i, k], singular[i, k] = res.estimate.sigma_min, res.estimate.singular
            redesigns[i, k] = getattr(ob, "redesigns", 0)
        if k == nan_at and nan_signal == "tau_j":
            last = k + 1
            break
        applied = rec[0, k, 8 * n:].copy()
        plant.step_cycle(applied)
    rec, sigma, singular, redesigns = rec[:, :last], sigma[:, :last], singular[:, :last], redesigns[:, :last]
    ok = slice(0, last - 1) if nan_at is not None and nan_signal == "tau_j" else slice(0, last)
    native, python = rec[0, ok], rec[1, ok]
    figures = {}
    for j, g in enumerate(GROUPS):
        a, b = native[:, j * n:(j + 1) * n], python[:, j * n:(j + 1) * n]
        scale = float(np.max(np.abs(b)))
        diff = float(np.max(np.abs(a - b)))
        figures[g] = diff / scale if scale > 0 else (0.0 if diff == 0 else np.inf)
    # sigma_min is inf in cycles that did not use (11), 0 in flagged ones: those exactly equal
    fin = np.isfinite(sigma[1]) & (sigma[1] != 0.0)
    assert np.array_equal(sigma[0][~fin], sigma[1][~fin])
    figures["sigma_min"] = float(np.max(np.abs(sigma[0][fin] - sigma[1][fin]) / np.abs(sigma[1][fin]),
                                        initial=0.0))
    return {"figures": figures, "rec": rec, "singular": singular, "redesigns": redesigns, "engines": engines,
            "n": n, "sigma": sigma}


def _check_agree(out: dict, label: str) -> dict:
    fig = out["figures"]
    worst = max(fig[g] for g in GROUPS)
    print(f"\n{label}: worst relative difference {worst:.2e} (" + ", ".join(f"{g} {fig[g]:.1e}" for g in GROUPS)
          + f", sigma_min {fig['sigma_min']:.1e}); re-designs {out['redesigns'][1, -1]} at cycles "
          f"{np.flatnonzero(np.diff(out['redesigns'][1], prepend=0)).tolist()}")
    assert worst <= REL_TOL, fig
    assert fig["sigma_min"] <= REL_TOL
    assert np.array_equal(out["singular"][0], out["singular"][1])
    assert np.array_equal(out["redesigns"][0], out["redesigns"][1])  # the same re-designs in the same cycles
    nat, py = (ec.observer for ec in out["engines"])
    assert nat.model_cycles == py.model_cycles and nat.singular_cycles == py.singular_cycles
    assert out["engines"][0].singular_cycles == out["engines"][1].singular_cycles
    return fig


CASES = [("fused", 3, "classical", 1.0), ("fused_link", 3, "classical", 1.0), ("fused_k", 3, "classical", 1.0),
         ("fused_k", 3, "classical", 1.1), ("fused", 6, "fd", 1.0),
         # six joints with the link row: the native model q'' by the tree pass's M and n(q, q') + Cholesky and
         # the link row's torque M (a - b) + n from them (fused.hpp), against pin.aba and pin.rnea here
         ("fused_link", 6, "fd", 1.0), ("fused_k", 6, "fd", 1.0)]


@pytest.mark.slow
@pytest.mark.parametrize("kind, joints, layout, k_scale", CASES,
                         ids=[f"{c[0]}-{c[1]}j-{c[2]}-K{c[3]}" for c in CASES])
def test_native_and_python_fused_engines_agree_over_a_10_s_closed_loop(kind, joints, layout, k_scale) -> None:
    out = fused_shadow_loop(kind, joints, layout, k_scale)
    _check_agree(out, f"{kind} {joints} joints {layout} K x {k_scale}")
    rec, n = out["rec"][1], out["n"]
    assert abs(rec[1999, n] - rec[0, n] - np.deg2rad(30.0 if joints <= 3 else 10.0)) < 0.01  # the move was made
    nat, py = (ec.observer for ec in out["engines"])
    if kind == "fused_k":
        st_n, st_p = nat.stiffness, py.stiffness
        for name in ("E", "r", "Y", "N", "K_hat"):
            a, b = getattr(st_n, name), getattr(st_p, name)
            assert np.max(np.abs(a - b)) <= REL_TOL * np.max(np.abs(b)), name
        for name in ("ever_excited", "rejected", "excited"):
            assert np.array_equal(getattr(st_n, name), getattr(st_p, name)), name
        assert np.allclose(nat.stiffness.excitation, py.stiffness.excitation, rtol=REL_TOL, atol=0)
        assert np.allclose(nat.stiffness.fit, py.stiffness.fit, rtol=REL_TOL, atol=0)
        assert np.allclose(nat.K, py.K, rtol=REL_TOL, atol=0)  # the design in use
        if k_scale != 1.0:  # the mismatched K was found and the gains re-derived for it, on both engines
            assert py.redesigns >= 1 and np.all(np.abs(py.K_hat[:1] / (1.1 * py.stiffness.K_nom[:1]) - 1.0) < 0.02)
        else:
            assert py.redesigns == 0
    if joints > 3:
        assert py.model_cycles == 0  # joints 1-3 on the accelerometer; joints 4-6 on encoder and torque alone


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["fused", "fused_link", "fused_k"])
def test_a_flagged_accelerometer_behaves_the_same_on_both_engines(kind: str) -> None:
    """200 cycles flagged in the move (encoder and torque alone): the same estimate on both engines,
    bounded while flagged, and after the flag the errors of the reference engine's unflagged run."""
    out = fused_shadow_loop(kind, seconds=2.0, flag=range(400, 600))
    _check_agree(out, f"{kind} flagged 400-599")
    nat, py = (ec.observer for ec in out["engines"])
    assert nat.model_cycles == py.model_cycles == 200
    assert np.all(out["singular"][:, 400:600]) and not np.any(out["singular"][:, 700:])
    assert np.all(np.isfinite(out["rec"]))


@pytest.mark.parametrize("kind", ["fused", "fused_k"])
def test_a_nan_torque_reading_flags_singular_and_a_non_finite_command_on_both_engines(kind: str) -> None:
    """A NaN joint-torque reading: the state goes non-finite, the cycle is flagged singular and the
    command is non-finite on both engines (the gateway faults on a non-finite torque: gateway/runtime/gateway.py,
    before anything is sent); the cycles before agree to 1e-9."""
    out = fused_shadow_loop(kind, seconds=0.6, nan_at=500)
    fig, n = out["figures"], out["n"]
    assert max(fig[g] for g in GROUPS) <= REL_TOL, fig
    assert np.array_equal(out["singular"][0], out["singular"][1])
    assert not np.any(out["singular"][:, :500]) and np.all(out["singular"][:, 500])
    assert np.all(out["sigma"][:, 500] == 0.0)
    for i in range(2):
        assert not np.all(np.isfinite(out["rec"][i, 500, :4 * n]))
        assert not np.all(np.isfinite(out["rec"][i, 500, 8 * n:]))


@pytest.mark.parametrize("kind", ["fused", "fused_link"])
def test_a_nan_accelerometer_reading_is_one_singular_cycle_on_both_engines(kind: str) -> None:
    """A NaN accelerometer reading: (11) is not finite, the cycle is flagged singular (sigma_min 0) and
    runs on encoder and torque alone (one model cycle), then the estimate goes on: both engines alike."""
    out = fused_shadow_loop(kind, seconds=1.0, nan_at=500, nan_signal="acc")
    _check_agree(out, f"{kind} NaN accelerometer at 500")
    nat, py = (ec.observer for ec in out["engines"])
    assert nat.model_cycles == py.model_cycles == 1 and nat.singular_cycles == py.singular_cycles == 1
    assert np.flatnonzero(out["singular"][0]).tolist() == [500] and out["sigma"][0, 500] == 0.0
    assert np.all(np.isfinite(out["rec"]))


def test_the_mcap_records_the_engine_of_a_fused_kind_and_replays_bit_for_bit(tmp_path) -> None:
    """observer.kind fused_k on each engine through the gateway runtime (in process, lock-step, 600
    cycles of the fused_3joint_k10 scenario: K off by 10 %, so K_hat moves and the gains are re-derived
    off the cycle, applied REDESIGN_LAG_CYCLES later): the MCAP metadata says the engine that ran, and
    a replay on it reproduces every recorded cycle bit for bit, the re-designs included."""
    import copy
    from dataclasses import replace

    from elastic_hil.app import run_in_process
    from elastic_hil.scenario import load_scenario
    from gateway.config import load_gateway_config
    from gateway.replay import mcap_metadata, replay

    sc = load_scenario("fused_3joint_k10")
    gm = copy.deepcopy(sc.gateway_mapping)
    gm.setdefault("observer", {})["kind"] = "fused_k"
    sc = replace(sc, gateway_mapping=gm, run_s=0.6)
    gc, rc = sc.gateway_config(), sc.robot_config()
    assert gc.observer.kind == "fused_k" and gc.engine == "native"  # the fused kinds run native by default now
    assert load_gateway_config(Path(__file__).resolve().parents[2] / "configs" / "gateway.yaml").engine == "native"
    for engine in ("python", "native"):
        path = tmp_path / f"{engine}.mcap"
        run = run_in_process(rc, replace(gc, engine=engine), 600, path, channel=f"fused-parity-{engine}")
        assert run.gateway.core.engine == engine and run.gateway.core.observer.redesigns >= 1
        assert mcap_metadata(path, "gateway")["engine"] == engine
        res = replay(path, replace(gc, engine="native" if engine == "python" else "python"))
        assert res.engine == engine and len(res.recorded) == 600 and res.identical() == 600
