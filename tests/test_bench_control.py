"""`rodservo bench control --runs I-J`: a long bench (minutes per run on MuJoCo) split over several
sittings gives, run for run, the figures of the whole bench; a range outside the targets is one
line and exit 2, before any work. Through the command line, on the `sim` driver (seconds)."""
from __future__ import annotations

import json
import os
import subprocess
import sys

FAST = ["--estimators", "r1", "--seed", "5", "--set", "perception.source=truth", "--set", "camera.sim.preset=ideal"]


def _cli(args, cwd):
    code = "import sys; from rodservo.cli import main; sys.exit(main(sys.argv[1:]))"
    return subprocess.run([sys.executable, "-c", code, "bench", "control", *args], capture_output=True, text=True,
                          cwd=cwd, env=dict(os.environ), timeout=600)


def test_a_range_of_runs_gives_the_whole_benchs_figures_for_those_targets(tmp_path):
    whole = _cli(["--targets", "3", *FAST, "--json", "whole.json"], tmp_path)
    assert whole.returncode == 0, whole.stderr[-2000:]
    part = _cli(["--targets", "3", "--runs", "1-2", *FAST, "--progress", "--json", "part.json"], tmp_path)
    assert part.returncode == 0, part.stderr[-2000:]
    assert "runs #1-#2 only" in part.stdout and "r1 #1:" in part.stdout and "r1 #2:" in part.stdout
    assert "r1 #0:" not in part.stdout
    w = json.loads((tmp_path / "whole.json").read_text())
    p = json.loads((tmp_path / "part.json").read_text())
    assert w["targets"] == [0, 1, 2] and p["targets"] == [1, 2]
    assert p["summary"]["r1"]["n"] == 2
    assert [r["target"] for r in p["runs"]["r1"]] == [1, 2]
    for a, b in zip(w["runs"]["r1"][1:], p["runs"]["r1"], strict=True):
        assert b["target"] == a["target"]
        assert b["bound_s"] == a["bound_s"]  # the same targets of the seeded set
        assert b["outcome"] == a["outcome"]
        for k in ("work_s", "reach_s", "final_t3_px"):  # a simulated clock: the same run, the same figures
            assert (a[k] is None) == (b[k] is None) and (a[k] is None or abs(a[k] - b[k]) < 1e-9), k


def test_a_range_outside_the_targets_is_one_line_before_any_work(tmp_path):
    for runs, why in (("3-5", "outside the 4 targets"), ("2-1", "expected I-J"), ("x", "expected I-J"),
                      ("-1", "expected I-J")):
        proc = _cli(["--targets", "4", f"--runs={runs}", *FAST], tmp_path)
        assert proc.returncode == 2, (runs, proc.stderr)
        assert proc.stderr.count("\n") == 1 and "--runs" in proc.stderr and why in proc.stderr, (runs, proc.stderr)
        assert "bench control: 4 targets" not in proc.stdout  # refused before the bench began
