"""Review of the arms' second round (issue 19): what a lab hits between commands.

Hardware in the loop: the CLI with the REAL ur_rtde wheel against the project's fake UR
controllers (own processes, random loopback addresses; they keep the arms' poses between
commands as real arms do, and record every command with its CLOCK_MONOTONIC time)."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from ur_fixtures import needs_ur_rtde

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config" / "dual_ur5.yaml"
BOUND_S = 0.5  # robot.stop_timeout_s
WIDE = ["--set", "robot.ur5.watchdog_hz=4", "--set", "robot.ur5.call_timeout_s=0.25",
        "--set", "robot.ur5.stale_timeout_s=0.3",  # this shared VM stalls processes ~130 ms now and then
        "--set", "robot.max_state_age_s=0.3",
        "--set", "loop.rate_hz=15", "--set", "loop.max_consecutive_overruns=100", "--set", "loop.max_stall_s=1.0"]


def _env():
    return dict(os.environ, PYTHONPATH=str(ROOT / "src") + os.pathsep + os.environ.get("PYTHONPATH", ""))


def _hosts(pair):
    return ["--arm-host", f"left={pair.hosts['left']}", "--arm-host", f"right={pair.hosts['right']}"]


def _start_poses():
    cfg = yaml.safe_load(CONFIG.read_text())
    return {a["name"]: a["start_pose"] for a in cfg["robot"]["arms"]}


def _planar(pair, arm):
    """(x, y, yaw) of the fake arm's TCP now (its tool points down: yaw from the rotation vector)."""
    from rodservo.drivers.ur5 import rotvec_yaw

    pose = pair[arm].status()["pose"]
    return np.array([pose[0], pose[1], rotvec_yaw(pose[3:6])])


@needs_ur_rtde
def test_collect_on_the_arms_ends_at_start_pose_so_run_may_start(make_pair, tmp_path):
    """The README's first day: `collect` on the arms, then `run`. Collect's walk ends with the
    arms back at their start_pose, through the one loop and under its limits, so the next
    command's start-envelope check passes (before: the arms were left at the last random
    waypoint and `run` was refused, 'move the arms to their start_pose with the pendant')."""
    start = _start_poses()
    pair = make_pair(poses={k: tuple(v) for k, v in start.items()})
    p = subprocess.run([sys.executable, "-m", "rodservo.cli", "collect", "--config", str(CONFIG), "--camera", "sim",
                        "--set", "camera.sim.preset=ideal", "--samples", "60", "--chunk-size", "30",
                        "--record-every", "3", "--no-progress", "--out", str(tmp_path / "data"), *_hosts(pair), *WIDE],
                       capture_output=True, text=True, timeout=300, env=_env(), cwd=tmp_path)
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr[-3000:]
    far = max(math.hypot(r["xd"][0], r["xd"][1]) for r in pair.commands("left", "speedL"))
    assert far > 0, "collect did not move the arms"
    for arm in ("left", "right"):
        at = _planar(pair, arm)
        off = at - np.asarray(start[arm])
        assert math.hypot(off[0], off[1]) <= 0.005 and abs(off[2]) <= 0.025, (arm, at, start[arm])
        print(f"after collect, arm '{arm}': {math.hypot(off[0], off[1]) * 1000:.2f} mm, {off[2]:+.4f} rad from "
              f"start_pose")
        assert pair[arm].status()["velocity"] == [0.0] * 6, arm
        # the way home was limited like every motion: no command above the arm's saturation
        for r in pair.commands(arm, "speedL"):
            assert max(abs(r["xd"][0]), abs(r["xd"][1])) <= 0.01 * 1.001 and abs(r["xd"][5]) <= 0.1 * 1.001, r
    t_run = time.monotonic()
    c = subprocess.run([sys.executable, "-m", "rodservo.cli", "check", "--config", str(CONFIG), "--no-camera", "--json",
                        *_hosts(pair)], capture_output=True, text=True, timeout=120, env=_env(), cwd=tmp_path)
    fails = [(r["check"], r.get("detail")) for r in json.loads(c.stdout)["checks"] if r["status"] == "FAIL"]
    assert c.returncode == 0 and not fails, (fails, c.stderr[-2000:])
    r = subprocess.run([sys.executable, "-m", "rodservo.cli", "run", "--config", str(CONFIG), "--camera", "sim",
                        "--set", "camera.sim.preset=ideal", "--no-status", "--max-seconds", "2",
                        "--log-dir", str(tmp_path / "runs"), *_hosts(pair), *WIDE],
                       capture_output=True, text=True, timeout=180, env=_env(), cwd=tmp_path)
    assert "refusing to start" not in r.stderr and r.returncode in (0, 3), r.stderr[-3000:]
    assert any(any(x["xd"]) for x in pair.commands("left", "speedL", since=t_run)), "the run did not move the arms"


def test_the_stop_floor_counts_the_diagonal_speed_the_limits_allow():
    """The limits saturate vx and vy each on its own, so an arm moves at up to hypot(vx, vy):
    saturation (0.05, 0.05) m/s is 0.0707 m/s along the diagonal, which 0.15 m/s^2 stops in 0.47 s,
    more than robot.stop_timeout_s 0.5 s less 0.1 s (before: the floor used max(vx, vy) = 0.05 m/s,
    0.33 s, and accepted it)."""
    from rodservo.config import config_from_mapping
    from rodservo.controller.control.limits import CommandLimiter
    from rodservo.errors import ConfigError

    sat = [0.05, 0.05, 0.01]
    arms = [{"name": "left", "host": "10.0.0.1", "saturation": sat},
            {"name": "right", "host": "10.0.0.2", "base_pose": [0.55, 0, 3.14], "saturation": sat}]
    ok = config_from_mapping({"robot": {"driver": "ur5", "arms": arms, "ur5": {"stop_deceleration": 0.18}}})
    # what the limits let through on the diagonal: the speed the floor must stop
    out, _ = CommandLimiter(ok).limit(np.array([1.0, 1.0, 0.0, 0.0, 0.0, 0.0]), np.concatenate(
        [a.start_pose for a in ok.robot.arms]))
    assert math.hypot(out[0], out[1]) == pytest.approx(math.hypot(0.05, 0.05))
    with pytest.raises(ConfigError, match=r"robot\.ur5\.stop_deceleration: 0\.15 stops arm 'left' from its "
                                          r"saturation 0\.0707 m/s in 0\.471 s"):
        config_from_mapping({"robot": {"driver": "ur5", "arms": arms, "ur5": {"stop_deceleration": 0.15}}})
    fake = [dict(a, acceleration=[0.15, 1.0]) for a in arms]
    with pytest.raises(ConfigError, match=r"robot\.arms\[0\]\.acceleration\[0\]: 0\.15 stops arm 'left'"):
        config_from_mapping({"robot": {"driver": "fake", "arms": fake}})


@needs_ur_rtde
def test_collect_from_outside_the_start_envelope_is_refused_before_any_motion(make_pair, tmp_path):
    """`collect` goes through the same start-envelope check as `run` (its first chunk's loop):
    an arm 30 mm from start_pose is exit 2, one line, and no motion command reaches the fakes."""
    pair = make_pair(poses={"left": (0.38, 0.0, 0.0), "right": (0.35, 0.0, 0.0)})
    p = subprocess.run([sys.executable, "-m", "rodservo.cli", "collect", "--config", str(CONFIG), "--camera", "sim",
                        "--samples", "20", "--chunk-size", "10", "--no-progress", "--out", str(tmp_path / "data"),
                        *_hosts(pair), *WIDE], capture_output=True, text=True, timeout=180, env=_env(), cwd=tmp_path)
    assert "Traceback" not in p.stderr and "internal error" not in p.stderr, p.stderr[-3000:]
    assert p.returncode == 2, p.stderr[-3000:]
    last = [x for x in p.stderr.splitlines() if x.strip()][-1]
    assert "refusing to start: arm 'left' distance from start_pose" in last and "nothing moved" in last, last
    assert f"start_pose with: rodservo home --config {CONFIG} --camera sim --arm-host" in last, last  # the exact
    # command
    for arm in ("left", "right"):
        assert not [r for r in pair.commands(arm, "speedL") if any(r["xd"])], f"arm '{arm}' received a motion command"
        assert "stopScript" in [c["name"] for c in pair.commands(arm)], arm


def test_the_start_envelope_is_checked_for_a_driver_without_its_own_limits():
    """A driver of real arms that leaves `limits` unset (the loop then limits by the config's) is
    still checked before its first motion (before: the check was skipped and the arms moved)."""
    import dataclasses

    from rodservo.clock import RealClock
    from rodservo.config.schema import Config
    from rodservo.drivers.base import StartRefused
    from rodservo.drivers.registry import build_rig
    from rodservo.learning.collect import CollectWalk
    from rodservo.loop import Loop

    cfg = Config()
    cfg.robot.driver = "fake"
    cfg.perception.source = "truth"
    rig = build_rig(cfg, RealClock())  # the fake arms start at start_pose
    rig.robot.limits = None
    left = dataclasses.replace(cfg.robot.arms[0], start_pose=[cfg.robot.arms[0].start_pose[0] - 0.03,
                                                              *cfg.robot.arms[0].start_pose[1:]])
    moved = dataclasses.replace(cfg, robot=dataclasses.replace(cfg.robot, arms=[left, *cfg.robot.arms[1:]]))
    rig.robot.connect()
    rig.camera.connect()
    try:
        with pytest.raises(StartRefused, match="arm 'left' distance from start_pose: 30.0 mm"):
            Loop(moved, rig.robot, rig.camera, CollectWalk(moved, 5, np.random.default_rng(0)),
                 RealClock()).run(max_seconds=5)
        assert not any(np.any(c != 0) for _, c in rig.robot.received("left")), "a motion command was sent"
    finally:
        rig.robot.disconnect()
        rig.camera.disconnect()
