"""The fused estimator in the report: replayed beside the loop on the recorded run, it
reproduces what it computes when it runs in the loop itself; the report states it per joint."""

from __future__ import annotations

import copy
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from elastic_hil.app import run_in_process
from elastic_hil.report import fused_shadow_estimate, load_run
from elastic_hil.scenario import FUSED_SET, STANDARD_SET, load_scenario


@pytest.mark.parametrize("kind, scenario", [("fused", "fused_3joint"), ("fused_k", "fused_3joint_k10")])
def test_the_replayed_fused_estimate_equals_the_one_the_gateway_ran(tmp_path: Path, kind: str, scenario: str) -> None:
    """A real in-process run (virtual robot, python-can bus, MCAP) with observer.kind fused (or
    fused_k, with the online stiffness, K off by 10 %) in the loop; fused_shadow_estimate on its
    MCAP gives the recorded /estimate again (JSON round trip)."""
    sc = load_scenario(scenario)
    gm = copy.deepcopy(sc.gateway_mapping)
    gm.setdefault("observer", {})["kind"] = kind
    sc = replace(sc, gateway_mapping=gm, run_s=0.5)
    gc, rc = sc.gateway_config(), sc.robot_config()
    assert gc.observer.kind == kind
    run_in_process(rc, gc, 500, tmp_path / "run.mcap", lockstep=True)
    run = load_run(tmp_path / "run.mcap")
    assert len(run.cycle) > 400
    shadow = fused_shadow_estimate(run, gc.nominal, 1e-3, gc.bus.layout, gc.controller.friction_compensation,
                                   stiffness=kind == "fused_k")
    if kind == "fused_k":  # it did re-design on the way (K_hat moved), and the replay followed it
        assert shadow["redesigns"][0] >= 1
    for k in ("theta", "q", "dtheta", "dq"):
        assert np.max(np.abs(shadow[k] - run.est[k])) < 1e-9, k
    err = np.abs(run.est["dq"] - run.truth["dq"])
    assert np.all(np.sqrt(np.mean(err**2, axis=0)) < 5e-3)  # and it estimates well in the loop


def test_the_comparison_scenarios_are_in_the_demo() -> None:
    assert set(FUSED_SET) <= set(STANDARD_SET)
    k10 = load_scenario("fused_3joint_k10").gateway_config()
    matched = load_scenario("fused_3joint").gateway_config()
    assert np.allclose(k10.nominal.K / matched.nominal.K, [1.1, 0.9, 1.1])


def test_a_run_report_has_the_fused_section(tmp_path: Path) -> None:
    from elastic_hil.runs import run_scenario

    sc = replace(load_scenario("fused_30deg"), run_s=0.4)
    result = run_scenario(sc, tmp_path)
    e = result["metrics"]["estimation"]
    assert len(e["fused"]["rms_err_dq"]) == 3 and len(e["fused_link"]["rms_err_torsion"]) == 3
    assert len(e["fused_k"]["rms_err_torsion"]) == 3 and len(result["metrics"]["stiffness"]["K_hat"]) == 3
    text = (tmp_path / "report.md").read_text()
    assert "## Fused estimator" in text and "| fused_30deg |" in text
    assert "| fused_k |" in text and "- fused_30deg: K_hat / K [" in text
