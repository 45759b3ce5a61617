"""Benchmark that prints figures (not a test): how far the plant's friction schemes are from a fine
reference, per substeps (virtual_robot/plant.py, "Substeps").

    python tests/benchmarks/bench_plant_accuracy.py [--joints 6] [--ref 32]

The move (tests/test_plant.py ``_pd_move``): KR15/2, 1 s at 1 kHz, motor PD (30 rad/s, zeta 0.7) with
gravity compensation about sinusoids of 0.3-0.15 rad at 0.4-0.9 Hz, plus a 5 N m torque step on every
motor for 60 ms that rings the wrist modes; friction (4) on, the native engine. Per run the worst
over the second and the joints of |theta - theta_ref| in encoder counts, |tau_J - tau_J,ref| in units
of the torque sensor's noise, |f - f_ref| (specific force (9)) in units of the accelerometer's noise.
Reference: the event scheme at ``--ref`` substeps; the last rows put the held scheme at 32-256
substeps against that same reference (both converge to it).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pinocchio as pin

from drivers.robot_description import RobotDescription, load_robot_description
from virtual_robot.plant import ElasticJointPlant, joint_torque
from virtual_robot.sensors import SensorModel

ROBOT = Path(__file__).resolve().parents[2] / "configs" / "robots" / "kr15_2.yaml"


def pd_move(desc: RobotDescription, substeps: int, scheme: str,
            seconds: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(theta, tau_J, specific force) per cycle of the move above."""
    plant = ElasticJointPlant(desc, substeps=substeps, engine="native", friction_scheme=scheme)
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
        step = 5.0 if 200 <= k < 260 else 0.0
        plant.step_cycle(g + kp * (q_d + g / desc.K - s.theta) - kd * s.dtheta + step)
    return np.asarray(th), np.asarray(tj), np.asarray(f)


def errors(desc: RobotDescription, run, ref) -> tuple[float, float, float]:
    """Worst (counts, tau_J / its noise, f / its noise) of ``run`` against ``ref``."""
    count = 2 * np.pi / (desc.gear_ratio * desc.encoder_counts_per_rev)
    return (float(np.max(np.abs(run[0] - ref[0]) / count)), float(np.max(np.abs(run[1] - ref[1]) / desc.torque_noise_nm)),
            float(np.max(np.abs(run[2] - ref[2])) / desc.accelerometer.noise_rms_mps2))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--joints", type=int, default=6)
    ap.add_argument("--ref", type=int, default=32, help="substeps of the event-scheme reference")
    a = ap.parse_args()
    desc = load_robot_description(ROBOT, a.joints)
    ref = pd_move(desc, a.ref, "events")
    print(f"KR15/2, {a.joints} joints, 1 s motor-PD move with a torque step, friction on; worst error against "
          f"the event scheme at {a.ref} substeps")
    print(f"{'scheme':>7} {'substeps':>8} {'counts':>9} {'tau_J/noise':>12} {'f/noise':>9}")
    rows = [(s, k) for s in ("events", "held") for k in (1, 2, 3, 4, 8)]
    rows += [("events", 2 * a.ref)] + [("held", k) for k in (32, 64, 128, 256)]
    for scheme, k in rows:
        e = errors(desc, pd_move(desc, k, scheme), ref)
        print(f"{scheme:>7} {k:>8} {e[0]:>9.3f} {e[1]:>12.4f} {e[2]:>9.4f}", flush=True)


if __name__ == "__main__":
    main()
