"""The `replay` robot driver — the registry's newest driver: its file (rodservo/drivers/replay.py),
this test, and one line in rodservo/drivers/registry.py (its config block `robot.replay` comes
with it; docs/config_reference.md is regenerated)."""
from __future__ import annotations

import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import near_target_config

from rodservo.clock import SimClock
from rodservo.config import config_from_mapping, to_mapping
from rodservo.drivers.registry import ROBOT_DRIVERS, build_rig, robot_driver_names
from rodservo.drivers.replay import ReplayRobotDriver
from rodservo.errors import InputError
from rodservo.loop import EXIT_CONVERGED
from rodservo.runlog import RunLog, load_run
from rodservo.session import build_session

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A converged simulated run's log."""
    path = tmp_path_factory.mktemp("rec") / "run.jsonl"
    cfg = near_target_config()
    s = build_session(cfg, SimClock())
    s.robot.connect()
    s.camera.connect()
    log = RunLog(path)
    res = s.loop(sinks=[log]).run(max_seconds=40)
    log.close()
    assert res.exit_code == EXIT_CONVERGED
    return path


def _replay_cfg(path, **kw):
    cfg = near_target_config()
    data = to_mapping(cfg)
    data["robot"]["driver"] = "replay"
    data["robot"]["replay"] = {"path": str(path), **kw}
    return config_from_mapping(data, "test")


def test_it_is_registered_with_its_config_block():
    assert "replay" in robot_driver_names() and ROBOT_DRIVERS["replay"].endswith(":ReplayRobotDriver")
    cfg = _replay_cfg("x.jsonl", speed=2.0)
    assert cfg.robot.replay.path == "x.jsonl" and cfg.robot.replay.speed == 2.0
    with pytest.raises(Exception, match=r"robot\.replay\.speed"):
        _replay_cfg("x.jsonl", speed=0)


def test_replays_the_recorded_poses_at_their_times(recorded):
    run = load_run(recorded)
    clock = SimClock()
    rig = build_rig(_replay_cfg(recorded), clock)
    assert isinstance(rig.robot, ReplayRobotDriver) and rig.pose_tap is None  # the camera sees its true poses
    rig.robot.connect()
    t0 = run.cycles[0].t
    for c in run.cycles[::37]:
        clock.sleep_until(c.t - t0)
        np.testing.assert_allclose(rig.robot.read().pose_vector, c.r, atol=1e-9)
    # between two cycles: interpolated
    a, b = run.cycles[100], run.cycles[101]
    clock._t = 0.5 * (a.t + b.t) - t0
    np.testing.assert_allclose(rig.robot.read().pose_vector, 0.5 * (a.r + b.r), atol=1e-9)


def test_send_checks_the_verdict_and_records_at_end_error_stops(recorded):
    clock = SimClock()
    d = build_rig(_replay_cfg(recorded, at_end="error"), clock).robot
    d.connect()
    ok = np.array([0.005, 0, 0, 0, 0, 0])
    assert np.array_equal(d.send(ok), ok) and d.refusals == 0
    assert np.array_equal(d.send(np.array([0.05, 0, 0, 0, 0, 0])), np.zeros(6))  # above saturation
    assert d.refusals == 1 and "saturation" in d.last_refusal
    assert len(d.commands) == 2
    clock.sleep_until(d.t[-1] + 1.0)
    st = d.read()
    assert not st.healthy and "replay ended" in st.fault_reason


def test_a_recorded_run_replays_through_the_whole_chain(recorded, tmp_path):
    """The replayed poses drive the simulated camera, the image pipeline, the features and the
    servo, which sends (and the driver records) what it would command — nothing moves."""
    cfg = _replay_cfg(recorded)
    cfg.perception.source = "image"
    s = build_session(cfg, SimClock())
    s.robot.connect()
    s.camera.connect()
    res = s.loop().run(max_seconds=3)
    assert res.outcome == "time_limit" and res.summary["hold_cycles"] == 0
    assert len(s.robot.commands) >= 80


def test_missing_log_is_one_line_exit_2(tmp_path):
    d = build_rig(_replay_cfg(tmp_path / "none.jsonl"), SimClock()).robot
    with pytest.raises(InputError, match="run log not found"):
        d.connect()
    p = subprocess.run(["python", "-m", "rodservo.cli", "run", "--driver", "replay", "--camera", "sim", "--no-status",
                        "--set", f"robot.replay.path={tmp_path / 'none.jsonl'}", "--log-dir", str(tmp_path)],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert p.returncode == 2, p.stderr
    assert "Traceback" not in p.stderr and "run log not found" in p.stderr


def test_a_new_driver_touches_its_file_its_test_and_one_registry_line():
    """What adding `replay` touched: the driver file, this test, the registry line, and the
    generated config reference — no schema, factory or command-line file names it."""
    names = [p for p in (ROOT / "src" / "rodservo").rglob("*.py")
             if "replay" in p.read_text() and p.name != "replay.py"]
    mentions = {str(p.relative_to(ROOT)) for p in names
                if any('"replay"' in line and "robot" in line.lower() or "ReplayRobot" in line
                       for line in p.read_text().splitlines())}
    assert mentions == {"src/rodservo/config/driver_table.py"}, mentions  # the driver table (the registry reads it)
