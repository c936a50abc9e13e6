"""Central command limits: saturation, workspace box, gripper distance, non-finite commands."""
import numpy as np
import pytest

from rodservo.config.schema import Config
from rodservo.controller.control.limits import CommandLimiter
from rodservo.errors import Fault
from rodservo.geometry import base_to_world


@pytest.fixture
def cfg():
    return Config()


def home(cfg):
    return np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float)


def test_nan_command_is_a_fault(cfg):
    lim = CommandLimiter(cfg)
    with pytest.raises(Fault, match="not finite"):
        lim.limit(np.array([np.nan, 0, 0, 0, 0, 0]), home(cfg))
    with pytest.raises(Fault, match="axes"):
        lim.limit(np.zeros(5), home(cfg))


def test_saturation_keeps_direction(cfg):
    lim = CommandLimiter(cfg)
    cmd = np.array([0.05, 0.01, 0.0, 0.0, -0.02, 0.3])
    out, info = lim.limit(cmd, home(cfg))
    assert np.all(np.abs(out) <= lim.saturation + 1e-15)
    assert info.scale == pytest.approx(0.2)
    np.testing.assert_allclose(out, cmd * 0.2)


def test_workspace_boundary_blocks_outward_motion_only(cfg):
    lim = CommandLimiter(cfg)
    r = home(cfg)
    r[0] = cfg.robot.arms[0].workspace_max[0]  # left x at its upper bound
    out, info = lim.limit(np.array([0.01, 0.005, 0, 0, 0, 0]), r)
    assert out[0] == 0.0 and out[1] == pytest.approx(0.005)
    assert info.workspace_axes == [0]
    out, _ = lim.limit(np.array([-0.01, 0, 0, 0, 0, 0]), r)  # back inside is allowed
    assert out[0] == pytest.approx(-0.01)


def _distance(cfg, r):
    a, b = (base_to_world(arm.base_pose, p)[:2] for arm, p in zip(cfg.robot.arms, r.reshape(2, 3), strict=False))
    return float(np.linalg.norm(b - a))


def test_gripper_distance_never_leaves_its_limits(cfg):
    """Random commands integrated through the limiter keep the distance within limits."""
    cfg.robot.arms[0].workspace_min = [0.2, -0.1, -0.5]
    cfg.robot.arms[0].workspace_max = [0.5, 0.1, 0.5]
    cfg.robot.arms[1].workspace_min = [0.2, -0.1, -0.5]
    cfg.robot.arms[1].workspace_max = [0.5, 0.1, 0.5]
    lim = CommandLimiter(cfg)
    rng = np.random.default_rng(0)
    r = home(cfg)
    dt = 1 / 30
    dmin, dmax = cfg.robot.gripper_distance
    hit_limit = False
    for k in range(3000):
        cmd = rng.normal(size=6) * lim.saturation * 2
        push = -1.0 if (k // 500) % 2 == 0 else 1.0  # both base x negative: apart; positive: together
        cmd[[0, 3]] = push * np.abs(cmd[[0, 3]]) + push * lim.saturation[0]
        out, info = lim.limit(cmd, r)
        hit_limit |= info.distance_limited
        assert np.all(np.abs(out) <= lim.saturation + 1e-12)
        r = r + out * dt
        d = _distance(cfg, r)
        assert dmin - 1e-4 <= d <= dmax + 1e-4
        assert np.all(r >= lim.limits.lo - 1e-4) and np.all(r <= lim.limits.hi + 1e-4)
    assert hit_limit


def test_pose_violation_messages(cfg):
    lim = CommandLimiter(cfg)
    r = home(cfg)
    assert lim.pose_violation(r) == ""
    r[4] = 1.0
    assert "outside workspace" in lim.pose_violation(r)


def _state(cfg, poses):
    from rodservo.drivers.base import ArmState, RobotState

    return RobotState(tuple(ArmState(a.name, np.asarray(p, float), 1.0)
                            for a, p in zip(cfg.robot.arms, poses, strict=False)), 0.0)


def test_start_envelope_is_the_box_the_start_pose_and_the_gripper_distance(cfg):
    """The one start-envelope function (`rodservo check` lists it, the loop refuses a start by it)."""
    from rodservo.drivers.base import StartRefused, refuse_outside_envelope, start_envelope
    from rodservo.drivers.registry import limits_for

    limits = limits_for(cfg)
    ok = start_envelope(cfg, _state(cfg, [a.start_pose for a in cfg.robot.arms]), limits)
    assert [c.what for c in ok] == ["arm 'left' pose inside its workspace", "arm 'left' distance from start_pose",
                                    "arm 'right' pose inside its workspace", "arm 'right' distance from start_pose",
                                    "gripper distance"] and all(c.ok for c in ok)
    cases = [([[0.80, 0, 0], [0.35, 0, 0]], "arm 'left' pose inside its workspace"),
             ([[0.35, 0.02, 0], [0.35, 0, 0]], "arm 'left' distance from start_pose"),
             ([[0.35, 0, 0], [0.35, 0, 0.2]], "arm 'right' distance from start_pose"),
             ([[np.nan, 0, 0], [0.35, 0, 0]], "arm 'left' pose")]
    for poses, what in cases:
        bad = [c for c in start_envelope(cfg, _state(cfg, poses), limits) if not c.ok]
        assert bad and bad[0].what == what, (poses, bad)
        with pytest.raises(StartRefused, match=rf"refusing to start: {what}") as info:
            refuse_outside_envelope(cfg, _state(cfg, poses), limits)
        assert info.value.exit_code == 2
    cfg.robot.gripper_distance = [0.41, 0.47]  # the start poses' 0.40 m is now too short
    bad = [c.what for c in start_envelope(cfg, _state(cfg, [a.start_pose for a in cfg.robot.arms]), limits_for(cfg))
           if not c.ok]
    assert bad == ["gripper distance"]


def test_stop_bound_floors_each_driver_s_decelerations():
    from rodservo.config import config_from_mapping
    from rodservo.errors import ConfigError

    base = {"robot": {"driver": "ur5", "arms": [{"name": "left", "host": "10.0.0.1"},
                                                {"name": "right", "host": "10.0.0.2", "base_pose": [0.55, 0, 3.14]}]}}
    config_from_mapping(base)  # the defaults stop 0.1 rad/s at 0.25 rad/s^2 in 0.4 s: inside 0.5 s less 0.1 s
    for ur5, word in (({"stop_deceleration": 1e-6}, "stop_deceleration"), ({"acceleration": 0.2}, "acceleration")):
        with pytest.raises(ConfigError, match=rf"robot\.ur5\.{word}: .* allowed: at least 0\.25"):
            config_from_mapping({"robot": {**base["robot"], "ur5": ur5}})
    config_from_mapping({"robot": {**base["robot"], "ur5": {"acceleration": 0.2}, "stop_timeout_s": 0.6}})
    fake = {"robot": {"driver": "fake", "arms": [{"name": "left", "acceleration": [0.1, 0.01]},
                                                 {"name": "right", "base_pose": [0.55, 0, 3.14]}]}}
    with pytest.raises(ConfigError, match=r"robot\.arms\[0\]\.acceleration\[1\]: 0\.01 stops arm 'left'"):
        config_from_mapping(fake)
    config_from_mapping({"robot": {**fake["robot"], "driver": "sim"}})  # the sim's arms: not a real stop
