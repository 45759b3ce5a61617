"""Benchmark that prints figures (not a test): `python tests/benchmarks/bench_observer_friction.py`.

What unmodelled motor friction does to observer (12) at rest, and what the fused estimator's
disturbance state buys. Observer (12)'s error dynamics are e' = A_obs e only when the motor row of its
model is right (De Luca et al. (6)-(7)); motor friction tau_F is not in it, so the estimate sees
e' = A_obs e + [0; 0; B^-1 tau_F; 0]. At rest after a move the motors stick: stiction takes whatever
value holds the rotor, a disturbance that follows the link's own vibration, and (12) reads the still
motor as a still link.

Runs: the 30 deg joint-1 move of configs/scenarios/fused_30deg.yaml (KR15/2, joints 1-3, lock-step,
in-process), the gateway's model matched to the plant, sensor noise OFF (so nothing here is noise),
under motor PD (rigid feedforward; the loop does not use the estimate) and under full-state (13)
(elastic feedforward; the loop feeds the estimate back), each with the plant's motor friction on
(the standard plant) and off. One thing differs between paired rows: the plant's friction.
Figures, per joint, over the rest after the move (cycles 1100-1899 of 2000; the move ends at 800):
RMS of q' error of (12), RMS of the true q' (its vibration), their correlation (1 = the estimate
follows the link), the error's dominant frequency, and the fused estimator's (`fused`, shadow-run on
the same recorded measurements; elastic_hil.report.fused_shadow_estimate) RMS q' error.

Second table, the estimator in the loop: full-state (13) on the same move with the plant's friction on
(the standard plant), the gateway's observer.kind deluca (12), fused or fused_link, sensor noise off and
on (seed 1). One thing differs between rows of one noise setting: the estimator the controller uses.
Figures per joint over the same rest window: the estimator's RMS q' error, the link's true q' RMS (the
vibration the loop leaves), and the RMS tracking error q - q_d over the whole run (mrad).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from elastic_hil.report import fused_shadow_estimate, load_run
from elastic_hil.runs import run_scenario
from elastic_hil.scenario import deep_merge, load_scenario

REST = slice(1100, 1900)  # cycles: after the move (0.2-0.8 s) and its settling, before the end


def dominant_hz(x: np.ndarray, period_s: float) -> float:
    y = (x - x.mean()) * np.hanning(len(x))
    p = np.abs(np.fft.rfft(y))
    f = np.fft.rfftfreq(len(x), period_s)
    return float(f[1 + int(np.argmax(p[1:]))])


def one_run(controller: str, friction: bool, tmp: Path) -> list[str]:
    from dataclasses import replace
    sc = load_scenario("fused_30deg")
    ff = "rigid" if controller == "motor_pd" else "elastic"
    gw = deep_merge(sc.gateway_mapping, {"controller": {"kind": controller, "feedforward": ff}})
    rb = deep_merge(sc.robot_mapping, {"node": {"friction": friction, "noise": False}})
    name = f"{controller}_friction_{'on' if friction else 'off'}"
    sc = replace(sc, name=name, gateway_mapping=gw, robot_mapping=rb)
    run_scenario(sc, tmp / name, figures=False)
    gc = sc.gateway_config()
    period = 1.0 / gc.bus.cycle_hz
    run = load_run(tmp / name / "run.mcap", gc.bus.cycle_hz)
    fused = fused_shadow_estimate(run, gc.nominal, period, gc.bus.layout, gc.controller.friction_compensation)
    rows = []
    for j in range(3):
        est, true, fu = run.est["dq"][REST, j], run.truth["dq"][REST, j], fused["dq"][REST, j]
        err = est - true
        corr = float(np.corrcoef(est, true)[0, 1])
        rows.append(f"| {controller} | {'on' if friction else 'off'} | {j + 1} | {np.sqrt(np.mean(err ** 2)):.2e} | "
                    f"{np.std(true):.2e} | {corr:+.2f} | {dominant_hz(err, period):.0f} | "
                    f"{np.sqrt(np.mean((fu - true) ** 2)):.2e} |")
    return rows


def loop_run(kind: str, noise: bool, tmp: Path) -> str:
    from dataclasses import replace
    sc = load_scenario("fused_30deg")
    name = f"loop_{kind}_noise_{'on' if noise else 'off'}"
    sc = replace(sc, name=name, gateway_mapping=deep_merge(sc.gateway_mapping, {"observer": {"kind": kind}}),
                 robot_mapping=deep_merge(sc.robot_mapping, {"node": {"noise": noise}}))
    res = run_scenario(sc, tmp / name, figures=False)
    run = load_run(tmp / name / "run.mcap", sc.gateway_config().bus.cycle_hz)
    err = run.est["dq"][REST] - run.truth["dq"][REST]
    fmt = lambda v, f: " / ".join(f"{x:{f}}" for x in v)  # noqa: E731
    return (f"| {kind} | {'on' if noise else 'off'} | {fmt(np.sqrt(np.mean(err ** 2, axis=0)), '.1e')} | "
            f"{fmt(np.std(run.truth['dq'][REST], axis=0), '.1e')} | "
            f"{fmt(1e3 * np.sqrt(np.mean((run.truth['q'] - run.q_d) ** 2, axis=0)), '.3f')} | {res['run']['state']} |")


def main() -> None:
    argparse.ArgumentParser(description=__doc__.split("\n\n")[0]).parse_args()
    print(__doc__.split("\n\n", 1)[1])
    print("| controller | plant friction | joint | (12) RMS q' error (rad/s) | true q' RMS | corr(est, true) | "
          "error's peak (Hz) | fused RMS q' error |")
    print("|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as d:
        for controller in ("motor_pd", "full_state"):
            for friction in (True, False):
                for r in one_run(controller, friction, Path(d)):
                    print(r, flush=True)
        print()
        print("| estimator in the loop (13) | noise | RMS q' error at rest, joints 1 / 2 / 3 (rad/s) | true q' RMS at "
              "rest | RMS tracking error q - q_d (mrad) | gateway state |")
        print("|---|---|---|---|---|---|")
        for noise in (False, True):
            for kind in ("deluca", "fused", "fused_link"):
                print(loop_run(kind, noise, Path(d)), flush=True)


if __name__ == "__main__":
    main()
