"""bench_realtime's miss figures on a made-up run (its --save-cycles file): a stall, a single slow cycle,
a never-answered start-up and the episodes they make; what the real-time tables and the note read."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import bench_realtime as br  # noqa: E402


def _saved_run(tmp_path: Path) -> Path:
    cycles = 100
    t_sync = np.arange(cycles) * 1e-3
    t_cmd = t_sync + 200e-6
    t_cmd[:3] = np.nan  # start-up: never answered
    t_cmd[50] += 0.9e-3  # one slow cycle: answered 1.1 ms after its SYNC, after the next one
    # a 4 ms stall from cycle 70's SYNC: 70-73 answered together at 74.2 ms, the backlog worked off
    t_cmd[70:74] = 74.2e-3 + np.arange(4) * 0.15e-3
    path = tmp_path / "run.json"
    path.write_text(json.dumps({"t_sync": t_sync.tolist(), "t_cmd": t_cmd.tolist(), "late_sender": 0}))
    return path


def test_the_misses_and_their_episodes_of_a_made_up_run(tmp_path: Path, capsys) -> None:
    f = br.figures(_saved_run(tmp_path))
    assert np.flatnonzero(f["miss"]).tolist() == [0, 1, 2, 50, 70, 71, 72, 73]
    assert (f["misses"], f["lost"], f["episodes"], f["longest_episode"], f["single_misses"]) == (8, 3, 3, 4, 1)
    assert f["first_second_misses"] == 8 and abs(f["p50"] - 200.0) < 1e-6
    br.print_episodes([tmp_path / "run.json"])
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("run.json: 8 misses of 100 cycles in 3 episodes")
    assert out[1].startswith("  cycles 0-2 (3): answers around it, ms: nan nan nan 0.20")
    assert out[3].startswith("  cycles 70-73 (4): answers around it, ms: 0.20 0.20 4.20 3.35 2.50 1.65 0.20")
