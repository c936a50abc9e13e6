"""`rodservo home`: the arms back to their start_pose after a run, so that the next run may start.

Hardware in the loop: the CLI with the REAL ur_rtde wheel against the project's fake UR
controllers (own processes, random loopback addresses; they keep the arms' poses between
commands as real arms do, and record every command with its CLOCK_MONOTONIC time)."""
from __future__ import annotations

import math
import os
import shlex
import subprocess
import sys
import time

import numpy as np
import pytest
from test_arms_review import CONFIG, WIDE, _env, _hosts, _planar, _start_poses
from ur_fixtures import needs_ur_rtde

SAT = (0.01, 0.1)  # dual_ur5.yaml: each arm's saturation, m/s (vx, vy) and rad/s (wz)
IDEAL = ["--camera", "sim", "--set", "camera.sim.preset=ideal"]


def _cli(*argv, cwd, timeout=240):
    return subprocess.run([sys.executable, "-m", "rodservo.cli", *argv], capture_output=True, text=True,
                          timeout=timeout, env=_env(), cwd=cwd)


def _last(p) -> str:
    assert "Traceback" not in p.stderr and "internal error" not in p.stderr, p.stderr[-3000:]
    return [x for x in p.stderr.splitlines() if x.strip()][-1]


def _expected(command, pair) -> str:
    """The command line a refusal or home's end must name: the same config and overrides."""
    words = ["rodservo", command, "--config", str(CONFIG), "--camera", "sim", *_hosts(pair),
             "--set", "camera.sim.preset=ideal", *WIDE]
    return " ".join(shlex.quote(w) for w in words)


def _off(pair, arm, start):
    off = _planar(pair, arm) - np.asarray(start[arm])
    return math.hypot(off[0], off[1]), abs(off[2])


def _motion(pair, arm, since=0.0):
    return [r for r in pair.commands(arm, "speedL", since=since) if any(r["xd"])]


@needs_ur_rtde
def test_after_a_converged_run_home_brings_the_arms_back_and_run_starts_again(make_pair, tmp_path):
    """The lab's day: a run converges and leaves the arms at the target shape; the next run is
    refused (exit 2, nothing moved) with a line that ends with the exact `rodservo home` command;
    `home` drives both arms back through the one loop and its limits (exit 0, every speedL within
    saturation, both arms within 1 mm / 0.005 rad of start_pose, still) and names the next command;
    then `run` starts (before: the arms had to be jogged back with the pendant)."""
    start = _start_poses()
    pair = make_pair(poses={k: tuple(v) for k, v in start.items()})
    runs = ["--no-status", "--log-dir", str(tmp_path / "runs")]
    p = _cli("run", "--config", str(CONFIG), *IDEAL, *runs, "--max-seconds", "120", *_hosts(pair), *WIDE, cwd=tmp_path)
    assert p.returncode == 0 and "outcome        converged" in p.stderr, p.stderr[-3000:]
    away = {arm: _off(pair, arm, start) for arm in ("left", "right")}
    assert all(d > 0.010 for d, _ in away.values()), away  # the target shape is outside the start envelope

    t = time.monotonic()
    p = _cli("run", "--config", str(CONFIG), *IDEAL, *runs, "--max-seconds", "5", *_hosts(pair), *WIDE, cwd=tmp_path)
    last = _last(p)
    assert p.returncode == 2, p.stderr[-3000:]
    assert last.startswith("rodservo: refusing to start: arm 'left' distance from start_pose") and \
        "nothing moved" in last, last
    assert last.endswith("bring the arms back to their start_pose with: " + _expected("home", pair)), last
    assert not _motion(pair, "left", t) and not _motion(pair, "right", t)

    t_home = time.monotonic()
    p = _cli("home", "--config", str(CONFIG), *IDEAL, *_hosts(pair), *WIDE, cwd=tmp_path)
    assert p.returncode == 0, p.stderr[-3000:]
    assert _last(p) == "next: " + _expected("run", pair), p.stderr[-2000:]
    assert "home: completed: the arms are back at their start_pose" in p.stderr, p.stderr[-2000:]
    assert "robots stopped True" in p.stderr, p.stderr[-2000:]
    print([x for x in p.stderr.splitlines() if x.startswith("home: ")][-1])
    for arm in ("left", "right"):
        sent = pair.commands(arm, "speedL", since=t_home)
        assert _motion(pair, arm, t_home), f"home did not move arm '{arm}'"
        for r in sent:  # limited centrally: never above the arm's saturation
            assert max(abs(r["xd"][0]), abs(r["xd"][1])) <= SAT[0] * 1.001 and abs(r["xd"][5]) <= SAT[1] * 1.001, r
        d, a = _off(pair, arm, start)
        print(f"after home, arm '{arm}': {d * 1000:.2f} mm, {a:.4f} rad from start_pose "
              f"({len(sent)} speedL, from {away[arm][0] * 1000:.1f} mm, {away[arm][1]:.3f} rad)")
        assert d <= 0.001 and a <= 0.005, (arm, d, a)
        assert pair[arm].status()["velocity"] == [0.0] * 6, arm

    t_run = time.monotonic()
    p = _cli("run", "--config", str(CONFIG), *IDEAL, *runs, "--max-seconds", "2", *_hosts(pair), *WIDE, cwd=tmp_path)
    assert "refusing to start" not in p.stderr and p.returncode in (0, 3), p.stderr[-3000:]
    assert _motion(pair, "left", t_run), "the run did not move the arms"


@needs_ur_rtde
def test_home_from_outside_the_workspace_box_is_refused_before_any_motion(make_pair, tmp_path):
    """`home` drives only arms that are inside their boxes (a straight way back that the limits
    allow): an arm 0.45 m out is exit 2, one line naming it and the pendant, before any motion
    command; the control scripts are stopped."""
    pair = make_pair(poses={"left": (0.45, 0.0, 0.0), "right": (0.36, 0.01, 0.1)})
    p = _cli("home", "--config", str(CONFIG), *IDEAL, *_hosts(pair), *WIDE, cwd=tmp_path, timeout=180)
    last = _last(p)
    assert p.returncode == 2, p.stderr[-3000:]
    assert "refusing to start: arm 'left' pose inside its workspace" in last and "nothing moved" in last, last
    assert last.endswith("with the pendant, then: " + _expected("home", pair)), last
    for arm in ("left", "right"):
        assert not _motion(pair, arm), f"arm '{arm}' received a motion command"
        assert "stopScript" in [c["name"] for c in pair.commands(arm)], arm
    assert pair["left"].status()["pose"][0] == pytest.approx(0.45, abs=1e-9)


def test_home_needs_only_the_box_and_the_gripper_distance():
    """The start check of the way home (`ReturnToStart.needs_start_pose` False) skips "near
    start_pose" and keeps the box and the gripper distance; every other policy keeps all three."""
    from rodservo.config.schema import Config
    from rodservo.controller.control.homing import ARRIVE_TOLERANCE, ReturnToStart
    from rodservo.controller.control.limits import CommandLimiter
    from rodservo.drivers.base import START_TOLERANCE, ArmState, RobotState, StartRefused, refuse_outside_envelope

    cfg = Config()
    limits = CommandLimiter(cfg).limits
    assert ReturnToStart.needs_start_pose is False
    assert ARRIVE_TOLERANCE == pytest.approx((START_TOLERANCE[0] / 10, START_TOLERANCE[1] / 10))

    def state(left):
        poses = [left, list(cfg.robot.arms[1].start_pose)]
        return RobotState(tuple(ArmState(name=a.name, pose=np.asarray(p, float), timestamp=0.0)
                                for a, p in zip(cfg.robot.arms, poses, strict=False)), t_read=0.0)

    off = list(cfg.robot.arms[0].start_pose)
    off[0] += 0.03  # 30 mm from start_pose, inside the box
    refuse_outside_envelope(cfg, state(off), limits, near_start=False)  # home may start here
    with pytest.raises(StartRefused, match="distance from start_pose") as info:
        refuse_outside_envelope(cfg, state(off), limits)
    assert not info.value.needs_pendant and str(info.value).endswith("start_pose with: rodservo home")
    out = list(cfg.robot.arms[0].workspace_max)
    out[0] += 0.05
    with pytest.raises(StartRefused, match="pose inside its workspace") as info:
        refuse_outside_envelope(cfg, state(out), limits, near_start=False)
    assert info.value.needs_pendant
    named = info.value.with_home_command("rodservo home --config lab.yaml")
    assert str(named).endswith("with the pendant, then: rodservo home --config lab.yaml") and named.exit_code == 2


@pytest.mark.parametrize("speed", ["0", "1.5", "nan", "-1"])
def test_a_bad_speed_is_one_line_and_exit_2(speed, tmp_path):
    p = _cli("home", "--driver", "sim", "--speed", speed, cwd=tmp_path, timeout=120)
    assert p.returncode == 2 and _last(p).startswith((f"rodservo: --speed: {speed}", f"rodservo: argument --speed: "
                                                                                     f"{speed}")) and \
        len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_home_on_the_simulator_and_the_fake_arms(tmp_path):
    """`--driver sim` and `--driver fake` home too (their arms start at start_pose: home arrives at once)."""
    for driver in ("sim", "fake"):
        p = _cli("home", "--driver", driver, cwd=tmp_path, timeout=120)
        assert p.returncode == 0, p.stderr[-2000:]
        assert "home: completed" in p.stderr and _last(p) == f"next: rodservo run --driver {driver}", p.stderr


@needs_ur_rtde
def test_a_signal_during_home_stops_the_arms_within_the_bound(make_pair, tmp_path):
    """Ctrl-C (SIGINT) while `home` drives the arms: the loop stops them (no motion command
    reaches a fake later than robot.stop_timeout_s after the signal), exit 1, one line; the arms
    stay where they stopped, still."""
    import signal

    from test_arms_review import BOUND_S

    start = _start_poses()
    pair = make_pair(poses={"left": (0.37, 0.03, 0.2), "right": (0.33, -0.02, -0.15)})
    p = subprocess.Popen([sys.executable, "-m", "rodservo.cli", "home", "--config", str(CONFIG), *IDEAL,
                          *_hosts(pair), *WIDE], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=_env(), cwd=tmp_path)
    try:
        deadline = time.monotonic() + 120
        while not _motion(pair, "left") and time.monotonic() < deadline and p.poll() is None:
            time.sleep(0.05)
        assert _motion(pair, "left"), "home never moved the arms"
        time.sleep(0.5)
        t_sig = time.monotonic()
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    lines = [x for x in err.splitlines() if x.strip()]
    assert p.returncode == 1 and "Traceback" not in err, err[-3000:]
    assert "home: interrupted: interrupted by SIGINT" in lines[-1], lines[-1]
    for arm in ("left", "right"):
        late = [r for r in _motion(pair, arm) if r["mono"] > t_sig + BOUND_S]
        assert not late, (arm, late[:2])
        assert pair[arm].status()["velocity"] == [0.0] * 6, arm
    assert _off(pair, "left", start)[0] > 0.005  # stopped on the way, not at start_pose


@needs_ur_rtde
def test_home_on_arms_another_process_holds_is_refused(make_pair, tmp_path):
    """`home` takes each arm's ownership lock like `run` (the driver's connect): held arms are
    exit 2, one line naming the holder; nothing reaches either controller."""
    from rodservo.drivers import ownership

    pair = make_pair(poses={"left": (0.37, 0.03, 0.2), "right": (0.33, -0.02, -0.15)})
    held = ownership.acquire({"left": (pair.hosts["left"], {pair.hosts["left"]})})
    try:
        p = _cli("home", "--config", str(CONFIG), *IDEAL, *_hosts(pair), *WIDE, cwd=tmp_path, timeout=120)
    finally:
        ownership.release(held)
    last = _last(p)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr[-3000:]
    assert f"arm 'left' (controller {pair.hosts['left']}): in use by process {os.getpid()}" in last, last
    for arm in ("left", "right"):
        assert not pair[arm].records("script") and not pair.commands(arm), arm
