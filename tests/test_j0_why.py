"""The run's summary says what J₀ was and why no prior gave it; where the data is why, what to collect.

* `prior_advice`: each of the data prior's reasons (outside the data, a fit across branches, another branch)
  gives what to collect (or how to lay the rod);
* at the command line, in the process a user runs: the packaged model asked at a start pose its data does not
  cover explores, and the summary (JSON and the printed block) says so and names the collection; with
  ``estimator.initial: explore`` it says that instead; the data prior that covers the start pose is used with
  no exploration (the packaged model's rows unchanged).
"""
from __future__ import annotations

import json
import subprocess
import sys

from rodservo.controller.control.jacobian_prior import PriorSupport
from rodservo.controller.control.servo import prior_advice

FAST = ["--driver", "sim", "--sim-time", "--no-status", "--set", "perception.source=truth",
        "--set", "camera.sim.preset=ideal"]
EDGE = ["--set", "robot.arms[0].start_pose=[0.405,0.055,0.3]", "--set", "robot.arms[1].start_pose=[0.405,0.055,0.3]",
        "--set", "target.mode=pose", "--set", "target.pose=[0.395,0.05,0.26,0.40,0.04,0.25]"]


def _support(reason: str) -> PriorSupport:
    return PriorSupport(False, 0.5, 0.3, 0.4, 6.0, 8.0, 60, reason)


def test_each_reason_of_the_data_prior_names_what_to_collect():
    assert "collect there" in prior_advice(_support("outside the data: no samples around this pose and shape"))
    assert "snap-through" in prior_advice(_support("fit residual 2.1 px > 1.5 px: the neighbours do not follow"))
    branch = prior_advice(_support("observed shape 3 px from the data's shape at this pose > 2 px: another branch"))
    assert "buckle it as it lay then" in branch and "perception settings changed since the collection" in branch
    for advice in (prior_advice(None), prior_advice(_support("something else"))):
        assert "rodservo collect --samples 3000" in advice


def _run(tmp_path, name, *extra):
    summary = tmp_path / f"{name}.json"
    proc = subprocess.run([sys.executable, "-m", "rodservo.cli", "run", *FAST, "--log-dir", str(tmp_path / name),
                           "--summary-json", str(summary), *extra], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(summary.read_text()), proc.stderr


def test_the_run_summary_says_why_the_data_prior_was_not_used_and_what_to_collect(tmp_path):
    s, err = _run(tmp_path, "edge", *EDGE)
    assert s["converged"] and s["j0"] == "explore" and s["explore_motions"] == 12 and s["j0_checks"] == []
    why = s["j0_why"]
    assert "no prior used: the data prior does not cover the start pose (not covered (outside the data" in why
    assert "collect there ('rodservo collect --samples 3000" in why
    line = next(x for x in err.splitlines() if x.startswith("J0 "))
    assert s["j0"] in line and "collect there" in line
    s, err = _run(tmp_path, "explore", *EDGE, "--set", "estimator.initial=explore")
    assert s["j0"] == "explore" and s["explore_motions"] == 12 and s["j0_checks"] == []
    assert "estimator.initial is 'explore'" in s["j0_why"]


def test_a_data_prior_that_covers_the_start_pose_is_used_at_once(tmp_path):
    s, err = _run(tmp_path, "home", "--set", "target.mode=pose",
                  "--set", "target.pose=[0.36,0.012,0.08,0.34,-0.01,-0.06]")
    assert s["j0"] == "prior" and s["explore_motions"] == 0 and s["j0_checks"] == []
    assert s["j0_why"].startswith("the model's data prior (covered: ")
