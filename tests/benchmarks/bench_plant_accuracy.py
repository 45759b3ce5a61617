"""Benchmark that prints figures (not a test): how far the plant's friction schemes are from a fine
reference, per substeps (virtual_robot/plant.py, "Substeps").

    python tests/benchmarks/bench_plant_accuracy.py [--joints 6] [--ref 32]

The move (tests/unit/test_plant.py ``_pd_move``): KR15/2, 1 s at 1 kHz, motor PD (30 rad/s, zeta 0.7) with
gravity compensation about sinusoids of 0.3-0.15 rad at 0.4-0.9 Hz, plus a 5 N m torque step on every
motor for 60 ms that rings the wrist modes; friction (4) on, the native engine. Per run the worst
over the second and the joints of |theta - theta_ref| in encoder counts, |tau_J - tau_J,ref| in units
of the torque sensor's noise, |f - f_ref| (specific force (9)) in units of the accelerometer's noise.
Reference: the event scheme at ``--ref`` substeps; the last rows put the held scheme at 32-256
substeps against that same reference (both converge to it).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from robot_model.description import RobotDescription, load_robot_description  # noqa: E402
from tests.unit.test_plant import _pd_move, _trajectory_error  # noqa: E402  (the tests' move and error measure)

ROBOT = Path(__file__).resolve().parents[2] / "configs" / "robots" / "kr15_2.yaml"


def pd_move(desc: RobotDescription, substeps: int, scheme: str,
            seconds: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(theta, tau_J, specific force) per cycle of the move above (the tests' own move, friction on)."""
    return _pd_move(desc, substeps, seconds, True, scheme)


def errors(desc: RobotDescription, run, ref) -> tuple[float, float, float]:
    """Worst (counts, tau_J / its noise, f / its noise) of ``run`` against ``ref``."""
    return _trajectory_error(desc, run, ref)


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
