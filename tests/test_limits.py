"""One limit verdict: whatever the central limiter emits, every driver accepts; a refusal stops
the run at once with the driver's reason; the limiter and the drivers look ahead alike."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import near_target_config
from hypothesis import given, settings
from hypothesis import strategies as st

from rodservo.clock import SimClock
from rodservo.config.schema import Config
from rodservo.controller.control.limits import CommandLimiter, Limits, command_verdict
from rodservo.drivers.registry import ROBOT_DRIVERS, limits_for, robot_driver_class
from rodservo.loop import EXIT_FAULT
from rodservo.runlog import RunLog, load_run
from rodservo.session import build_session
from rodservo.status import StatusBoard

DRIVERS = tuple(ROBOT_DRIVERS)  # every registered driver: a new one is held to the same contract


def _driver(name: str, cfg: Config):
    """The driver `name` built from the config, not connected (nothing is started)."""
    cfg.robot.driver = name
    return robot_driver_class(name).from_config(cfg, SimClock())


def _cfg(speedl_time=0.1) -> Config:
    cfg = Config()
    cfg.robot.ur5.speedl_time = speedl_time
    return cfg


CFGS = {0.1: _cfg(0.1), 0.3: _cfg(0.3)}
DRIVER_OBJS = {(name, t): _driver(name, CFGS[t]) for name in DRIVERS for t in CFGS}

unit = st.floats(-1.0, 1.0, allow_nan=False)


@settings(max_examples=400, deadline=None)
@given(st.sampled_from(sorted(CFGS)), st.lists(unit, min_size=6, max_size=6), st.lists(unit, min_size=6, max_size=6),
       st.floats(0.0, 3.0), st.sampled_from(["inside", "edge", "outside"]))
def test_whatever_the_limiter_emits_every_driver_accepts(t_speedl, pose_u, cmd_u, gain, where):
    cfg = CFGS[t_speedl]
    lim0 = Limits.from_config(cfg)
    lo, hi = lim0.lo, lim0.hi
    u = (np.asarray(pose_u) + 1) / 2
    if where == "edge":  # within a few mm of the boxes' walls
        u = np.where(u > 0.5, 1.0 - 0.03 * (1 - u), 0.03 * u)
    elif where == "outside":
        u = u * 1.2 - 0.1
    pose = lo + u * (hi - lo)
    cmd = np.asarray(cmd_u) * lim0.saturation * gain
    for name in DRIVERS:
        d = DRIVER_OBJS[(name, t_speedl)]
        limiter = CommandLimiter(limits=d.limits)  # as the loop builds it: from the driver's own limits
        out, _ = limiter.limit(cmd, pose)
        assert d.check_command(out, pose) == "", (name, t_speedl, pose, cmd, out)
        assert command_verdict(d.limits, out, pose) == ""  # even without the driver's tolerance


def test_the_limiter_and_the_driver_share_the_look_ahead():
    for t in CFGS:
        cfg = CFGS[t]
        for name in DRIVERS:
            d = DRIVER_OBJS[(name, t)]
            assert d.limits.lookahead_s == limits_for(_cfg_with_driver(cfg, name)).lookahead_s
        assert DRIVER_OBJS[("ur5", t)].limits.lookahead_s == pytest.approx(max(t, 2 / 30))
        assert DRIVER_OBJS[("sim", t)].limits.lookahead_s == pytest.approx(2 / 30)


def _cfg_with_driver(cfg, name):
    cfg.robot.driver = name
    return cfg


def test_speedl_time_0_3_a_command_near_the_wall_is_refused_by_both_at_once():
    """The issue's case: left arm 0.7 mm inside workspace_max.x, +x at saturation, speedl_time 0.3.
    The limiter looks ahead 0.3 s like the driver (3 mm) and zeroes the axis; the driver accepts
    what the limiter sends. Motion back inside stays allowed by both."""
    cfg = _cfg(0.3)
    d = DRIVER_OBJS[("ur5", 0.3)]
    limiter = CommandLimiter(limits=d.limits)
    pose = np.array([0.41 - 0.0007, 0.0, 0.0, 0.35, 0.0, 0.0])
    out, info = limiter.limit(np.array([0.01, 0, 0, 0, 0, 0]), pose)
    assert out[0] == 0.0 and 0 in info.workspace_axes
    assert d.check_command(out, pose) == ""
    # the old split: a 2-cycle look-ahead (0.067 s) let it through, the driver (0.3 s) refused it
    old = CommandLimiter(cfg, lookahead_s=2 / 30)
    old_out, _ = old.limit(np.array([0.01, 0, 0, 0, 0, 0]), pose)
    assert old_out[0] == 0.01 and "would leave its workspace" in d.check_command(old_out, pose)
    back, _ = limiter.limit(np.array([-0.01, 0, 0, 0, 0, 0]), pose)
    assert back[0] == -0.01 and d.check_command(back, pose) == ""


def test_a_refused_command_stops_the_run_at_once_with_the_drivers_reason(tmp_path):
    """A driver whose own limits refuse what the loop's limiter allowed (here: a box narrowed after
    the loop was built): the first refusal ends the run, the reason is in the run log's cycle and
    stop records and in the status flags; the arms are stopped."""
    cfg = near_target_config()
    clock = SimClock()
    s = build_session(cfg, clock)
    s.robot.connect()
    s.camera.connect()
    log = RunLog(tmp_path / "run.jsonl")
    board = StatusBoard()
    loop = s.loop(sinks=[log, board])
    hi = s.robot.limits.hi.copy()
    hi[0] = cfg.robot.arms[0].start_pose[0] + 0.0001  # the left arm may not move +x any more
    import dataclasses

    s.robot.limits = dataclasses.replace(s.robot.limits, hi=hi)
    res = loop.run(max_seconds=30)
    log.close()
    assert res.exit_code == EXIT_FAULT
    assert res.reason.startswith("the sim driver refused the command: arm 'left' would leave its workspace")
    run = load_run(tmp_path / "run.jsonl")
    assert run.cycles[-1].refused and "would leave its workspace" in run.cycles[-1].refused
    assert all(not c.refused for c in run.cycles[:-1])  # stopped at the first refusal
    assert [e for e in run.events if e["name"] == "stop"][0]["reason"] == res.reason
    assert any("REFUSED" in f for f in board.snapshot()["flags"])
    assert res.summary["driver_refusals"] == 1 and res.summary["stop_confirmed"] is True
    assert np.all(s.robot._active == 0)
