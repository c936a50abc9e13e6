"""Shapes, not just one target: a sequence servoed in turn, each to its own convergence, logged
and plotted per shape; a target the feature model has never seen holds instead of a blind servo."""
from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import near_target_config

from rodservo.clock import SimClock
from rodservo.config import config_from_mapping, to_mapping
from rodservo.errors import ConfigError
from rodservo.loop import EXIT_CONVERGED, EXIT_FAULT
from rodservo.runlog import RunLog, load_run
from rodservo.session import build_session

POSES = [[0.36, 0.012, 0.08, 0.34, -0.01, -0.06],
         [0.35, -0.012, -0.06, 0.36, 0.01, 0.05],
         [0.37, 0.0, 0.04, 0.335, 0.012, -0.03]]


def sequence_config(items):
    data = to_mapping(near_target_config())
    data["target"] = {"mode": "sequence", "sequence": items}
    data["loop"]["max_seconds"] = 120.0
    return config_from_mapping(data, "test")


def _run(cfg, log_path=None):
    s = build_session(cfg, SimClock())
    s.robot.connect()
    s.camera.connect()
    sinks = [RunLog(log_path)] if log_path else []
    res = s.loop(sinks=sinks).run(max_seconds=cfg.loop.max_seconds)
    for sink in sinks:
        sink.close()
    return res, s


def test_a_three_shape_sequence_converges_on_each_and_is_plotted_per_shape(tmp_path):
    from rodservo.commands.plot import make_figures

    cfg = sequence_config([{"pose": p} for p in POSES])
    res, s = _run(cfg, tmp_path / "run.jsonl")
    assert res.exit_code == EXIT_CONVERGED, res.reason
    segs = res.summary["segments"]
    assert [g["shape"] for g in segs] == [0, 1, 2]
    assert all(g["final_t3_px"] <= cfg.convergence.t3_px for g in segs)
    assert segs[0]["converged_s"] < segs[1]["converged_s"] < segs[2]["converged_s"]
    targets = [t.c for t in s.servo.targets]
    assert min(np.mean(np.linalg.norm(a - b, axis=1)) for i, a in enumerate(targets) for b in targets[i + 1:]) > 5
    run = load_run(tmp_path / "run.jsonl")
    assert len(run.targets) == 3
    names = [n for _, n in run.phases()]
    assert {"servo 1", "servo 2", "servo 3"} <= set(names)
    assert names.count("explore") <= 1 and res.summary["j0"] == "prior"  # J_0 once, carried from shape to shape
    # every cycle's T3 is against its own shape
    for c in run.cycles:
        if c.phase == "servo" and c.c is not None:
            assert c.t3 == pytest.approx(np.mean(np.linalg.norm(c.c - run.targets[c.segment], axis=1)), abs=1e-3)
    files = make_figures(run, tmp_path / "plots")
    assert all(f.stat().st_size > 10_000 for f in files)


def test_a_sequence_of_a_saved_shape_file_and_a_pose(tmp_path):
    """A shape saved to a file (as `rodservo snapshot --save-target` writes it) then a pose."""
    first, s = _run(near_target_config())
    assert first.exit_code == EXIT_CONVERGED
    path = tmp_path / "shape.json"
    path.write_text(json.dumps({"centerline": s.servo.targets[0].c.tolist()}))
    cfg = sequence_config([{"file": str(path)}, {"pose": POSES[1]}])
    res, s2 = _run(cfg)
    assert res.exit_code == EXIT_CONVERGED and len(res.summary["segments"]) == 2


@pytest.mark.parametrize("item,match", [
    ({}, "exactly one of pose or file"),
    ({"pose": POSES[0], "file": "x.npy"}, "exactly one of pose or file"),
    ({"pose": [0.3, 0.0]}, r"sequence\[0\]\.pose.*6 numbers"),
])
def test_bad_waypoints_are_refused_naming_them(item, match):
    with pytest.raises(ConfigError, match=match):
        sequence_config([item])
    with pytest.raises(ConfigError, match="empty"):
        sequence_config([])


def test_a_target_never_seen_holds_then_stops_with_one_clear_reason(tmp_path):
    """A straight line across the image is nothing the model was trained on: no motion toward it."""
    n = 50
    line = np.stack([np.linspace(120, 520, n), np.full(n, 60.0)], axis=1)
    path = tmp_path / "line.npy"
    np.save(path, line)
    cfg = near_target_config()
    cfg.target.mode, cfg.target.file = "file", str(path)
    cfg.loop.hold_timeout_s = 0.5
    s = build_session(cfg, SimClock())
    s.robot.connect()
    s.camera.connect()
    s.robot.keep_history = True
    res = s.loop().run(max_seconds=10)
    assert res.exit_code == EXIT_FAULT
    assert "target shape never seen in the feature model's data" in res.reason and "reachable?" in res.reason
    assert all(np.all(c == 0) for _, c in s.robot.sent)  # nothing moved


def test_snapshot_save_target_writes_the_shape_in_view(tmp_path):
    """`rodservo snapshot --save-target F`: the mean of the valid centerlines in view, a file the
    target modes read (here: the simulated camera at the home pose, through the image pipeline)."""
    import subprocess
    import sys

    from rodservo.config.schema import Config
    from rodservo.session import home_pose, load_features, load_target_file, simulated_target

    out = tmp_path / "home.json"
    p = subprocess.run([sys.executable, "-m", "rodservo.cli", "snapshot", "--out", str(tmp_path / "s.png"),
                        "--frames", "5", "--save-target", str(out), "--set", "camera.sim.preset=ideal"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "next: rodservo run" in p.stderr and "target.file=" in p.stderr
    c = load_target_file(str(out), 50)
    cfg = Config()
    truth = simulated_target(cfg, home_pose(cfg), load_features(cfg)).c
    assert np.mean(np.linalg.norm(c - truth, axis=1)) < 1.0  # the shape in view, within a pixel
    bad = subprocess.run([sys.executable, "-m", "rodservo.cli", "snapshot", "--out", str(tmp_path / "s.png"),
                          "--save-target", str(tmp_path / "x.txt")], capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "--save-target" in bad.stderr and "Traceback" not in bad.stderr
