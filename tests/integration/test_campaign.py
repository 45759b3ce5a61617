"""Campaigns on a real Dask LocalCluster (127.0.0.1, worker processes), real lock-step runs, real MCAPs
read back; tuning with Optuna whose unsafe trials are pruned before any run."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
import yaml

from plumbing.validation import ConfigError
from elastic_hil.campaign import (bus_faults, execute_run, load_campaign, local_cluster, plant_description,
                                  run_campaign)

EXACT_NOMINAL = {"gateway": {"nominal_scale": {"link_mass": 1.0, "stiffness": 1.0, "motor_inertia": 1.0,
                                               "damping": 1.0, "friction": 1.0}}}


def _write(tmp: Path, name: str, data: dict) -> Path:
    p = tmp / f"{name}.yaml"
    p.write_text(yaml.safe_dump(data, sort_keys=False))
    return p


# ---- schema ---------------------------------------------------------------------------------

@pytest.mark.parametrize("bad, message", [
    ({"bogus": 1}, "bogus"),
    ({"grid": {"stiffnes": [1.0]}}, "unknown axis 'stiffnes'"),
    ({"grid": {"scenario.gateway.observer.omega": [100]}}, "omega"),
    ({"grid": {"stiffness": [[1.0, 1.1]]}}, "list of 3 numbers"),
    ({"grid": {"stiffness": ["stiff"]}}, "grid.stiffness"),
    ({"grid": {"drop_rate": [1.5]}}, "drop_rate"),
    ({"grid": {"controller": [{"kind": "full_state", "gain": 1}]}}, "gain"),
    ({"keep": "worst"}, "keep"),
    ({"samples": {"n": 3, "axes": {"payload_kg": {"normal": [0, 1]}}}}, "normal"),
    ({"scenario": {"noise": "yes"}}, "noise"),
])
def test_a_campaign_file_names_what_is_wrong(tmp_path: Path, bad: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace("[", r"\[")):
        load_campaign(_write(tmp_path, "c", {"base": "observer_short", **bad}))


def test_seeded_samples_are_the_same_every_time_and_combine_with_the_grid(tmp_path: Path) -> None:
    data = {"base": "observer_short", "grid": {"seed": [1, 2]},
            "samples": {"n": 4, "seed": 7, "axes": {"stiffness": {"uniform": [0.8, 1.2], "per_joint": True},
                                                    "controller": {"choice": ["full_state", "motor_pd"]}}}}
    a, b = load_campaign(_write(tmp_path, "a", data)), load_campaign(_write(tmp_path, "b", data))
    assert a.runs == b.runs and len(a.runs) == 8
    assert all(len(r["stiffness"]) == 3 and all(0.8 <= s <= 1.2 for s in r["stiffness"]) for r in a.runs)
    assert [r["seed"] for r in a.runs] == [1] * 4 + [2] * 4
    assert len({s["key"] for s in a.specs()}) == 8  # each run its own hash


# ---- the plant a run simulates ------------------------------------------------------------------

def test_plant_scales_per_joint_and_a_payload_adds_m_r_squared_to_m11() -> None:
    from elastic_hil.scenario import load_scenario
    desc = load_scenario("observer_short").robot_config().description
    p = plant_description(desc, {"stiffness": [0.8, 1.0, 1.2], "damping": 2.0, "payload_kg": 10.0})
    assert np.allclose(p.K, desc.K * [0.8, 1.0, 1.2]) and np.allclose(p.D, 2 * desc.D)
    assert np.array_equal(p.B, desc.B)
    # a point mass m at the flange adds m r^2 to m_11, r its distance from the vertical axis 1
    q = desc.q_initial_rad
    d0, d1 = desc.model.createData(), p.model.createData()
    pin.framesForwardKinematics(desc.model, d0, q)
    r = np.linalg.norm(d0.oMf[desc.model.getFrameId("flange")].translation[:2])
    m0 = pin.crba(desc.model, d0, q)[0, 0]
    m1 = pin.crba(p.model, d1, q)[0, 0]
    assert m1 - m0 == pytest.approx(10.0 * r * r, rel=1e-9)
    assert desc.model.inertias[3].mass + 10.0 == pytest.approx(p.model.inertias[3].mass)


def test_an_accelerometer_mount_error_rotates_the_sensor_frame_only() -> None:
    from elastic_hil.scenario import load_scenario
    desc = load_scenario("observer_short").robot_config().description
    p = plant_description(desc, {"accel_mount_deg": 2.0, "accel_noise_scale": 3.0})
    R0 = desc.model.frames[desc.accel_frame_id].placement.rotation
    R1 = p.model.frames[p.accel_frame_id].placement.rotation
    angle = np.degrees(np.arccos((np.trace(R0.T @ R1) - 1) / 2))
    assert angle == pytest.approx(2.0, abs=1e-9)
    assert desc.model.frames[desc.accel_frame_id].placement.rotation is not R1
    assert p.accelerometer.noise_density_ug_per_sqrt_hz == pytest.approx(3 * desc.accelerometer.noise_density_ug_per_sqrt_hz)


def test_bus_faults_follow_the_seed_and_the_rate() -> None:
    a = bus_faults({"drop_rate": 0.05}, "classical", 4000, seed=3)
    assert a == bus_faults({"drop_rate": 0.05}, "classical", 4000, seed=3)
    assert a != bus_faults({"drop_rate": 0.05}, "classical", 4000, seed=4)
    per_frame = len(a) / 3 / 3999
    assert 0.04 < per_frame < 0.06
    assert {f["frame"] for f in a} == {"ROBOT_MOTOR_POS", "ROBOT_JOINT_TORQUE", "ROBOT_ACCEL"}
    assert bus_faults({}, "classical", 4000, seed=3) == []


# ---- campaigns on the cluster -------------------------------------------------------------------

def _six_run_grid(tmp: Path) -> Path:
    """K scale x link-mass scale of the plant, the nominal model exact: Remark 1 in six short runs."""
    # a long lock-step timeout: a stalled host never makes a cycle time out, so the runs stay exact
    return _write(tmp, "six", {"name": "six", "base": "observer_short", "run_s": 0.6, "scenario": EXACT_NOMINAL,
                               "lockstep_timeout_s": 30,
                               "grid": {"stiffness": [1.0, 1.3], "link_mass": [0.8, 1.0, 1.25]},
                               "keep": "worst 2", "worst_by": "rms_err_torsion_j1",
                               "report": {"maps": [{"x": "stiffness", "y": "rms_err_torsion_j1", "by": "link_mass"}]}})


def test_a_six_run_grid_gives_the_same_table_with_one_and_two_workers(tmp_path: Path) -> None:
    c = load_campaign(_six_run_grid(tmp_path))
    tables = {}
    for workers in (1, 2):
        with local_cluster(workers) as cluster:
            from distributed import Client
            with Client(cluster) as client:
                assert len(client.scheduler_info()["workers"]) == workers
                assert all(a.startswith("tcp://127.0.0.1:") for a in client.scheduler_info()["workers"])
                res = run_campaign(c, tmp_path / f"w{workers}", client=client, progress=False)
        assert res.ran == 6 and res.skipped == 0
        tables[workers] = res.table.read_bytes()
    assert tables[1] == tables[2]  # bit for bit
    rows = list(csv.DictReader(open(tmp_path / "w2" / "results.csv")))
    assert [r["status"] for r in rows] == ["ok"] * 6
    # Remark 1: the observer knows no link dynamics: its torsion error barely moves with the link
    # masses and grows with the stiffness mismatch
    err = {(float(r["stiffness"]), float(r["link_mass"])): float(r["rms_err_torsion_j1"]) for r in rows}
    exact_k = [err[1.0, m] for m in (0.8, 1.0, 1.25)]
    off_k = [err[1.3, m] for m in (0.8, 1.0, 1.25)]
    assert min(off_k) > 1.5 * max(exact_k)
    # MCAPs: only the 2 worst kept, and they are the runs with the largest error
    kept = sorted(p.parent.name for p in (tmp_path / "w2" / "runs").glob("*/run.mcap"))
    worst = sorted(sorted(rows, key=lambda r: -float(r["rms_err_torsion_j1"]))[:2], key=lambda r: r["key"])
    assert kept == [r["key"] for r in worst]
    report = (tmp_path / "w2" / "report.md").read_text()
    assert "map_1.png" in report and (tmp_path / "w2" / "map_1.png").stat().st_size > 1000


def test_failed_and_timed_out_runs_are_recorded_and_a_resumed_campaign_runs_only_what_is_missing(
        tmp_path: Path, capsys) -> None:
    from elastic_hil.cli import main

    # a robot whose bus goes silent after cycle 0 never finishes its 300 lock-step cycles (each waits
    # out the lock-step timeout); the other runs need well under a second of CPU
    silent = [{"kind": "bus_silence", "start": 1}]
    base = {"name": "resume", "base": "observer_short", "run_s": 0.3, "timeout_s": 20,
            "grid": {"controller": ["full_state", "no_such_controller"], "scenario.faults": [[], silent]}}
    f = _write(tmp_path, "c", base)
    out = tmp_path / "out"
    assert main(["campaign", str(f), "--out", str(out), "--workers", "2", "--no-progress"]) == 0
    rows = list(csv.DictReader(open(out / "results.csv")))
    by = {(r["controller"], r["scenario.faults"] != "[]"): r for r in rows}
    assert by["full_state", False]["status"] == "ok"
    assert by["full_state", True]["status"] == "timeout"
    assert "timed out after 20 s at cycle" in by["full_state", True]["reason"]
    for silence in (False, True):
        assert by["no_such_controller", silence]["status"] == "failed"
        assert "no_such_controller" in by["no_such_controller", silence]["reason"]
    assert "4 run now, 0 already done" in capsys.readouterr().out
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("runs/*/result.json")}
    # the same campaign with one more controller, fewer drop rates: only the one new run runs, the
    # failed one is not retried
    base["grid"] = {"controller": ["full_state", "no_such_controller", "motor_pd"], "scenario.faults": [[]]}
    c2 = load_campaign(_write(tmp_path, "c", base))
    with local_cluster(1) as cluster:  # an existing cluster, reached by its scheduler's address
        res = run_campaign(c2, out, scheduler=cluster.scheduler_address, progress=False)
    assert res.ran == 1 and res.skipped == 2
    assert [r["status"] for r in res.rows] == ["ok", "failed", "ok"]
    assert {p: p.stat().st_mtime_ns for p in stamps} == stamps  # nothing recorded was run again
    assert run_campaign(c2, out, progress=False, report=False).ran == 0  # nothing missing: no cluster started


def test_execute_run_never_raises_and_names_the_reason() -> None:
    from elastic_hil.campaign import run_key
    spec = {"key": run_key({}, {}, 1.0, None), "base": {"name": "x", "robot_config": "/nonexistent/robot.yaml",
                                                       "gateway_config": "configs:gateway.yaml"}, "params": {},
            "run_s": 1.0, "timeout_s": 10, "lockstep_timeout_s": None, "keep_mcap": False}
    res = execute_run(spec)
    assert res["status"] == "failed" and "robot.yaml" in res["reason"]


# ---- tuning ---------------------------------------------------------------------------------------

LWR_GAINS = {"kP": 7157.90721024, "kD": 910.29817799, "kT": 26851.01105807, "kS": 0.20617741}


def test_a_trial_whose_gains_violate_36_is_pruned_before_any_simulation(tmp_path: Path) -> None:
    from elastic_hil.tune import load_tuning, tune

    # k_S k >> k_T d with a small k_D: (36) needs k_D > (k_S k - k_T d)^2 / (4 k d (k + k_T)), ~1e6 here
    f = _write(tmp_path, "t", {"base": "lwr_axis2_statefeedback", "run_s": 0.3, "trials": 5,
                               "controller": {"kind": "albu_schaeffer", "bandwidth_rad_s": 20},
                               "search": {"kP": 7000.0, "kD": {"low": 10, "high": 1000, "log": True},
                                          "kT": {"low": 0, "high": 100}, "kS": {"low": 500, "high": 1000}}})
    with pytest.raises(ValueError, match="5 pruned before any run"):
        tune(load_tuning(f), tmp_path / "out", progress=False)
    trials = [json.loads(line) for line in (tmp_path / "out" / "trials.jsonl").read_text().splitlines()]
    assert [t["state"] for t in trials] == ["pruned"] * 5
    assert all("(36)" in t["reason"] for t in trials)
    assert not list((tmp_path / "out" / "runs").iterdir())  # nothing simulated


def test_tuning_writes_gains_the_gateway_loads(tmp_path: Path) -> None:
    from gateway.config import load_gateway_config
    from elastic_hil.tune import load_tuning, tune

    search = dict(LWR_GAINS, kD={"low": 800.0, "high": 1000.0})
    f = _write(tmp_path, "t", {"base": "lwr_axis2_statefeedback", "run_s": 0.5, "trials": 2, "parallel": 1,
                               "controller": {"kind": "albu_schaeffer", "bandwidth_rad_s": 20},
                               "search": search, "cost": {"figure": "rms_tracking", "reduce": "max"}})
    res = tune(load_tuning(f), tmp_path / "out", workers=1, progress=False)
    assert res.trials == 2 and res.pruned == 0 and res.runs == 2
    gc = load_gateway_config(res.gateway_file)
    assert gc.controller.kind == "albu_schaeffer"
    assert gc.controller.gains["kD"] == [res.best_controller["gains"]["kD"][0]]
    assert 800.0 <= gc.controller.gains["kD"][0] <= 1000.0 and gc.controller.gains["kP"] == [LWR_GAINS["kP"]]
    block = yaml.safe_load(res.gains_file.read_text())["controller"]
    assert block["gains"] == {k: [float(v[0])] for k, v in gc.controller.gains.items()}


def test_any_scenario_key_is_an_axis_through_the_scenario_loader(tmp_path: Path) -> None:
    from elastic_hil.campaign import build_scenario
    c = load_campaign(_write(tmp_path, "c", {"base": "observer_short",
                                             "grid": {"scenario.gateway.observer.omega_rad_s": [200, 300]}}))
    got = [build_scenario(c.base, r, c.joints).gateway_config().observer.omega_rad_s for r in c.runs]
    assert got == [200.0, 300.0]
    with pytest.raises(ConfigError, match="omega_rad_s"):
        load_campaign(_write(tmp_path, "d", {"base": "observer_short",
                                             "grid": {"scenario.gateway.observer.omega_rad_s": [-5]}}))


def test_the_command_line_names_a_bad_campaign_file_in_one_line(tmp_path: Path, capsys) -> None:
    from elastic_hil.cli import main
    f = _write(tmp_path, "bad", {"base": "observer_short", "grid": {"payload_kg": [-1]}})
    assert main(["campaign", str(f), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "payload_kg" in err[0] and "bad.yaml" in err[0]
    assert not (tmp_path / "out").exists()  # refused before anything ran
