"""Measured states that cannot be true (rodservo.controller.control.state_check), unit level: each
verdict on states built here; the loop's and the drivers' tests are tests/test_hil_fake.py (the
threaded fake arms) and tests/test_hil_ur5.py (the real ur_rtde wheel against fake controllers)."""
from __future__ import annotations

import re

import numpy as np
import pytest

from rodservo.clock import SimClock
from rodservo.config.schema import Config
from rodservo.controller.control.state_check import RATE_WINDOW_S, StateBounds, StateCheck
from rodservo.drivers.base import ArmState, RobotState
from rodservo.errors import ConfigError
from rodservo.loop import EXIT_FAULT
from rodservo.session import build_session

DT = 1.0 / 30


def _check(cfg=None):
    cfg = cfg or Config()
    return StateCheck(StateBounds.from_config(cfg)), cfg


def _state(t, poses, stamps=None):
    stamps = stamps if stamps is not None else [t, t]
    return RobotState(tuple(ArmState(n, np.asarray(p, float), float(ts)) for n, p, ts in
                            zip(("left", "right"), poses, stamps, strict=True)), t)


def _tri(t, period):
    """A triangle wave of slope +-1 (motion at a constant speed, back and forth)."""
    return period / 2 - abs(t % period - period / 2)


def _walk(check, cfg, seconds, speed_frac=1.0, start=0.0, stamp=lambda t: t, left_offset=(0, 0, 0)):
    """Both arms moving at `speed_frac` of their saturation on x; returns the first verdict."""
    sat = np.array(cfg.robot.arms[0].saturation)
    p0 = np.array(cfg.robot.arms[0].start_pose) - [0.01, 0, 0]
    t = start
    while t < start + seconds:
        p = p0 + [sat[0] * speed_frac * _tri(t, 2.0), 0, sat[2] * speed_frac * _tri(t, 1.0) - 0.05]
        why = check.check(_state(t, [p + np.asarray(left_offset), p], [stamp(t), t]))
        if why:
            return why
        t += DT
    return ""


def test_motion_at_the_saturation_is_plausible_for_minutes():
    check, cfg = _check()
    assert _walk(check, cfg, 120.0) == ""
    ages = check.age_summary()
    assert ages["arms"]["left"]["max"] == 0.0 and ages["bound_s"] == cfg.robot.max_state_age_s


def test_noise_at_the_simulators_cap_is_never_a_jump():
    cfg = Config()
    check, _ = _check(cfg)
    rng = np.random.default_rng(1)
    cap = 0.0005  # the sim driver's pose_noise ceiling (m, m, rad)
    p = np.array(cfg.robot.arms[0].start_pose, float)
    for k in range(20_000):
        noisy = [p + rng.normal(0, cap, 3), p + rng.normal(0, cap, 3)]
        assert check.check(_state(k * DT, noisy)) == ""


def test_a_pose_that_jumps_10_cm_stops_naming_the_arm_the_jump_and_the_bound():
    check, cfg = _check()
    assert _walk(check, cfg, 2.0) == ""
    why = _walk(check, cfg, 1.0, start=2.0, left_offset=(0.1, 0, 0))
    assert re.match(r"arm 'left': measured pose jumped (99\.\d|100\.\d) mm in 33 ms", why), why
    assert "at most 3.7 mm: 1.5 x the saturation (0.0141 m/s) for 33 ms + robot.pose_jump_m 3 mm" in why, why


@pytest.mark.parametrize("jump_mm,stops", [(2.0, False), (4.0, True), (30.0, True)])
def test_the_jump_bound_is_the_saturation_times_the_time_plus_the_tolerance(jump_mm, stops):
    check, cfg = _check()
    p = np.array(cfg.robot.arms[0].start_pose, float)
    assert check.check(_state(0.0, [p, p])) == ""
    why = check.check(_state(DT, [p + [jump_mm / 1000, 0, 0], p]))
    assert bool(why) is stops, why


def test_a_yaw_that_jumps_stops():
    check, cfg = _check()
    p = np.array(cfg.robot.arms[0].start_pose, float)
    check.check(_state(0.0, [p, p]))
    why = check.check(_state(DT, [p, p + [0, 0, 0.2]]))
    assert why.startswith("arm 'right': measured pose jumped 0.200 rad in 33 ms"), why


@pytest.mark.parametrize("step", [-5.0, -0.05])
def test_a_controller_clock_that_steps_back_stops(step):
    check, cfg = _check()
    assert _walk(check, cfg, 1.0) == ""
    why = _walk(check, cfg, 1.0, start=1.0, stamp=lambda t: t + step)
    shown = f"{-step:.3f} s" if step <= -1 else f"{-step * 1000:.1f} ms"
    assert why.startswith(f"arm 'left': controller clock stepped back {shown}"), why


def test_a_controller_clock_that_jumps_ahead_stops():
    check, cfg = _check()
    assert _walk(check, cfg, 1.0) == ""
    why = _walk(check, cfg, 1.0, start=1.0, stamp=lambda t: t + 2.0)
    assert why.startswith("arm 'left': controller clock jumped 2.000 s ahead of the host's"), why


@pytest.mark.parametrize("rate,stops", [(1.5, True), (0.5, True), (1.03, False), (0.97, True)])
def test_a_controller_clock_at_another_rate_stops(rate, stops):
    check, cfg = _check()
    why = _walk(check, cfg, 3 * RATE_WINDOW_S, stamp=lambda t: rate * t)
    assert bool(why) is stops, why
    if rate > 1:  # a fast clock: its rate (a slow one falls behind: stale, within 5 s at 0.97)
        assert not stops or f"runs at {rate:.2f} x the host's" in why, why
    else:
        assert "state stale" in why, why


def test_a_state_older_than_the_bound_stops_and_younger_ones_are_measured():
    cfg = Config()
    check, _ = _check(cfg)
    assert _walk(check, cfg, 1.0) == ""
    # the link gets slower: the time stamp pauses, then runs on 150 ms behind (within the 200 ms allowed)
    assert _walk(check, cfg, 1.0, start=1.0, stamp=lambda t: t - min(0.15, t - 1.0)) == ""
    assert check.age_summary()["arms"]["left"]["max"] == pytest.approx(0.15, abs=1e-9)
    why = _walk(check, cfg, 1.0, start=2.0, stamp=lambda t: t - 0.15 - min(0.15, t - 2.0))  # then 300 ms
    assert why.startswith("arm 'left': state stale: 217 ms late"), why
    assert "robot.max_state_age_s = 0.2 s" in why, why


def test_an_arm_measured_outside_its_box_stops():
    cfg = Config()
    check, _ = _check(cfg)
    arm = cfg.robot.arms[1]
    inside = np.array(arm.start_pose, float)
    check.check(_state(0.0, [inside, inside]))
    edge = np.array([arm.workspace_max[0] + 0.002, 0.0, 0.0])  # within the overshoot stopping allows
    t = DT
    p = inside.copy()
    while p[0] < edge[0]:  # walk there at the saturation
        p[0] = min(edge[0], p[0] + arm.saturation[0] * DT)
        assert check.check(_state(t, [inside, p])) == ""
        t += DT
    p = p + [0.003, 0, 0]  # 5 mm outside (a 3 mm step: within the jump bound)
    why = check.check(_state(t, [inside, p]))
    assert why.startswith("arm 'right': measured outside its workspace box mid-run: x 0.4150 m above "
                          "workspace_max 0.41 m"), why
    assert "not servoed back" in why and "rodservo home" in why


@pytest.mark.parametrize("key,value", [("pose_jump_m", "0.02"), ("pose_jump_m", "0"), ("pose_jump_rad", "0.2"),
                                       ("max_state_age_s", "0.5"), ("max_state_age_s", "0"),
                                       ("max_state_age_s", "1.0e+300")])
def test_the_bounds_have_caps_and_cannot_be_switched_off(key, value):
    import yaml

    from rodservo.config import config_from_mapping

    with pytest.raises(ConfigError, match=key):
        config_from_mapping({"robot": {key: yaml.safe_load(value)}})


def test_the_loop_stops_on_a_jump_of_the_simulated_arm():
    """The sim driver's arm teleported mid-run (its true pose: the camera sees it too): the loop's read
    step stops both arms on the first state after it."""
    from conftest import near_target_config

    cfg = near_target_config()
    s = build_session(cfg, SimClock())
    s.robot.connect()
    s.camera.connect()
    jumped = []

    def hook(loop, view):
        if view.record.t >= 2.0 and not jumped:
            s.robot.arms[0].pose = s.robot.arms[0].pose + [0.05, 0, 0]
            jumped.append(view.record.t)

    loop = s.loop()
    loop.on_cycle = hook
    res = loop.run(max_seconds=20)
    assert res.exit_code == EXIT_FAULT and res.reason.startswith("arm 'left': measured pose jumped 50.0 mm"), res.reason
    assert res.summary["duration_s"] < jumped[0] + 0.1
    assert np.array_equal(loop.last_sent[:3], np.zeros(3)) or res.summary["stop_confirmed"]
