"""The servo loop in simulation (simulated clock): phases, convergence, holds, faults, schedule."""
import json
import os

import numpy as np
import pytest
from conftest import near_target_config

from rodservo.clock import RealClock, SimClock
from rodservo.controller.control.estimators import ESTIMATORS
from rodservo.loop import EXIT_CONVERGED, EXIT_FAULT, EXIT_TIME_LIMIT
from rodservo.runlog import RunLog, load_run
from rodservo.session import build_session


def make_loop(cfg, clock=None, log=None, **kw):
    clock = clock or SimClock()
    s = build_session(cfg, clock, **kw)
    s.robot.connect()
    s.camera.connect()
    loop = s.loop(sinks=[log] if log else [])
    return loop, s


@pytest.mark.parametrize("kind", ESTIMATORS)
def test_each_estimator_converges_to_the_recorded_target(kind):
    cfg = near_target_config()
    cfg.estimator.kind = kind
    loop, s = make_loop(cfg)
    res = loop.run(max_seconds=60)
    assert res.exit_code == EXIT_CONVERGED, res.reason
    assert res.summary["final_t3_px"] <= 2.0
    assert s.servo.target is not None and s.servo.target.pose is not None
    assert res.summary["stop_confirmed"] is True
    assert np.all(s.robot._active == 0)  # stopped at the end


def test_schedule_is_absolute_and_logged(tmp_path):
    cfg = near_target_config()
    log = RunLog(tmp_path / "run.jsonl")
    loop, _ = make_loop(cfg, log=log)
    res = loop.run(max_seconds=5)
    log.close()
    assert res.exit_code == EXIT_TIME_LIMIT
    run = load_run(tmp_path / "run.jsonl")
    ts = np.array([c.t for c in run.cycles])
    np.testing.assert_allclose(ts - ts[0], np.arange(len(ts)) / 30, atol=2e-6)  # k·dt, no drift (log keeps 6 decimals)
    last = json.loads((tmp_path / "run.jsonl").read_text().splitlines()[-1])
    assert last["type"] == "summary" and run.summary["outcome"] == "time_limit"
    assert any(e.get("name") == "stop" for e in run.events)


def test_every_command_sent_is_within_saturation():
    cfg = near_target_config()
    loop, s = make_loop(cfg)
    s.robot.keep_history = True
    loop.run(max_seconds=60)
    sent = np.array([c for _, c in s.robot.sent])
    assert len(sent) > 100
    assert np.all(np.abs(sent) <= loop.limiter.saturation * (1 + 1e-9))
    assert np.all(s.robot._active == 0)  # stop() zeroed the arms at the end


class _Boom:
    def __init__(self, inner, after, exc):
        self.inner, self.after, self.exc, self.n = inner, after, exc, 0
        self.p, self.n_points = inner.p, inner.n_points

    def encode(self, c):
        self.n += 1
        if self.n > self.after:
            if self.exc == "nan":
                return np.full(self.p, np.nan)
            raise RuntimeError("feature model exploded")
        return self.inner.encode(c)

    def decode(self, s):
        return self.inner.decode(s)


@pytest.mark.parametrize("exc,match", [("raise", "internal error: RuntimeError"), ("nan", "not finite")])
def test_exceptions_and_nan_features_stop_the_robots(exc, match):
    cfg = near_target_config()
    loop, s = make_loop(cfg)
    loop.features = _Boom(s.features, 100, exc)
    res = loop.run(max_seconds=60)
    assert res.exit_code == EXIT_FAULT
    assert match in res.reason
    assert res.summary["stop_confirmed"] is True
    assert np.all(s.robot._active == 0)


class _StaleCamera:
    """Frames stop being fresh after `after` reads (a frozen camera)."""

    def __init__(self, inner, after):
        self.inner, self.after, self.n, self.last = inner, after, 0, None

    def connect(self):
        pass

    def disconnect(self):
        pass

    def read_latest(self):
        self.n += 1
        if self.n <= self.after or self.last is None:
            self.last = self.inner.read_latest()
        return self.last


def test_stale_frames_hold_then_stop_after_the_hold_timeout():
    cfg = near_target_config()
    cfg.loop.hold_timeout_s = 1.0
    loop, s = make_loop(cfg)
    loop.camera = _StaleCamera(s.camera, 90)
    res = loop.run(max_seconds=60)
    assert res.exit_code == EXIT_FAULT
    assert "hold for more than 1 s: camera frame too old" in res.reason
    # during the hold nothing moved: all commands after the freeze (+ the age limit) were zero
    assert res.summary["fault_to_stop_s"] is not None and res.summary["fault_to_stop_s"] < 0.05


def test_time_limit_gives_exit_3():
    cfg = near_target_config()
    loop, _ = make_loop(cfg)
    res = loop.run(max_seconds=2.0)
    assert res.exit_code == EXIT_TIME_LIMIT and res.outcome == "time_limit"


class _SlowCamera(_StaleCamera):
    def __init__(self, inner, delay):
        super().__init__(inner, 10**9)
        self.delay = delay

    def read_latest(self):
        import time

        time.sleep(self.delay)
        return self.inner.read_latest()


def test_repeated_overruns_stop_the_run_and_the_schedule_skips_ahead():
    cfg = near_target_config()
    cfg.loop.max_consecutive_overruns = 5
    clock = RealClock()
    loop, s = make_loop(cfg, clock=clock)
    loop.camera = _SlowCamera(s.camera, 0.045)  # every cycle longer than 33 ms
    res = loop.run(max_seconds=10)
    assert res.exit_code == EXIT_FAULT and "overruns in a row" in res.reason
    assert loop.overruns == 5 and loop.cycles == 5  # skipped ahead: one cycle per overrun, no burst


def test_shape_outside_the_training_data_is_flagged_and_held():
    from rodservo.controller.features import PCAFeatures

    cfg = near_target_config()
    cfg.loop.hold_timeout_s = 0.5
    loop, s = make_loop(cfg)
    # a model fitted on straight-ish random lines knows nothing of the buckled rod
    rng = np.random.default_rng(0)
    lines = np.linspace(0, 1, 50)[None, :, None] * rng.uniform(100, 500, (40, 1, 2)) + rng.uniform(0, 50, (40, 1, 2))
    loop.features = PCAFeatures.fit(lines, 6)
    s.servo.encode = loop.features.encode
    res = loop.run(max_seconds=10)
    assert res.exit_code == EXIT_FAULT
    assert "outside the feature model's training data" in res.reason
    assert loop.reconstruction_px > cfg.features.max_reconstruction_px


def test_a_diverging_jacobian_estimate_stops_the_run():
    cfg = near_target_config()
    loop, s = make_loop(cfg)
    wrong = []

    def flip(lp, rec):  # from the start of servoing the estimate stays sign-flipped (a broken estimator)
        if lp.policy.phase == "servo":
            if not wrong:
                wrong.append(-lp.policy.estimator.J.copy())
            lp.policy.estimator.J = wrong[0].copy()

    loop.on_cycle = flip
    res = loop.run(max_seconds=60)
    assert res.exit_code == EXIT_FAULT and "feature error diverging" in res.reason


def test_noise_at_the_target_is_no_divergence_however_small_the_best_error_was():
    """At the target ‖e‖ is noise: a long hold whose noise rises to several times the smallest seen (here the
    best error set to nearly zero once the shape is within the threshold) converges; it stopped on 'feature
    error diverging' before (seen: a 20 s hold on the fake arms under load)."""
    cfg = near_target_config()
    cfg.convergence.hold_s = 4.0
    loop, s = make_loop(cfg)
    tiny = []

    def unlucky(lp, rec):
        servo = s.servo._servo  # the servo phase (rodservo.controller.control.servo.ServoPhase)
        if servo is not None and servo.t3 <= cfg.convergence.t3_px:
            servo.best_e = 1e-9  # as if one cycle's noise had been nearly zero
            tiny.append(servo.e_norm)

    loop.on_cycle = unlucky
    res = loop.run(max_seconds=60)
    assert res.exit_code == EXIT_CONVERGED, res.reason
    assert tiny and max(tiny) > cfg.estimator.divergence_factor * 1e-9  # the old rule would have counted it


def test_arms_that_do_not_follow_starve_the_estimator_and_stop_the_run():
    cfg = near_target_config()
    loop, s = make_loop(cfg)

    def jam(lp, rec):  # the arms stop following commands once servoing starts
        if lp.policy.phase == "servo":
            for arm in s.robot.arms:
                arm.halted = True

    loop.on_cycle = jam
    res = loop.run(max_seconds=60)
    assert res.exit_code == EXIT_FAULT and "arms not following commands" in res.reason


def test_a_hold_tells_the_servo_its_command_was_not_sent():
    """During exploration a hold freezes the motion: the cycles held do not count as motion, so
    every exploration motion is still the full step once the hold ends."""
    from rodservo.controller.control.policy import Observation
    from rodservo.controller.control.servo import ShapeServo, Target

    cfg = near_target_config()
    target = Target(np.zeros((50, 2)), np.zeros(6))
    servo = ShapeServo(cfg, lambda c: np.zeros(6), target=target)
    r, s = np.array(cfg.robot.arms[0].start_pose + cfg.robot.arms[1].start_pose, dtype=float), np.zeros(6)
    obs = Observation(0.0, r, c=np.zeros((50, 2)), s=s)
    v, info = servo.step(obs)
    assert info.phase == "explore" and np.any(v)
    n_move = int(round(cfg.estimator.exploration.step_s * cfg.loop.rate_hz))
    moving = 1
    for k in range(3 * n_move):
        if k % 2:
            servo.hold(obs, "camera frame too old")
            continue
        v, info = servo.step(obs)
        if np.any(v) and info.note == "motion 1":
            moving += 1
    assert moving == n_move  # exactly the planned motion was commanded, holds not counted


def test_the_loop_holds_without_calling_the_policy():
    cfg = near_target_config()
    cfg.loop.hold_timeout_s = 5.0
    loop, s = make_loop(cfg)
    calls = {"step": 0, "hold": 0}
    step, hold = s.servo.step, s.servo.hold

    def counting_step(obs):
        calls["step"] += 1
        return step(obs)

    def counting_hold(obs, reason):
        calls["hold"] += 1
        return hold(obs, reason)

    s.servo.step, s.servo.hold = counting_step, counting_hold
    loop.camera = _StaleCamera(s.camera, 60)
    loop.run(max_seconds=4)
    assert calls["hold"] == loop.holds > 0 and calls["step"] + calls["hold"] == loop.cycles


def test_the_centerline_goes_with_the_poses_at_the_frames_capture_time():
    """With a webcam's latency the frame is ~70 ms old: the observation pairs it with the poses
    measured around its capture time (what the Broyden updates and the collected samples use),
    not with the poses read now."""
    cfg = near_target_config()
    cfg.camera.sim.latency_s = 0.07
    cfg.camera.max_frame_age_s = 0.2
    loop, s = make_loop(cfg)
    seen = []
    loop.on_cycle = (lambda lp, view: seen.append(view)
                     if view.frame is not None and view.record.phase == "record_target" else None)
    loop.run(max_seconds=6)
    moving = [v for v in seen if np.abs(v.record.r - v.record.r_frame).max() > 2e-4]
    assert len(moving) > 20  # the arms move while frames are in flight
    for v in moving:
        np.testing.assert_allclose(v.record.r_frame, v.frame.meta["pose"], atol=2e-5)  # measured = true (no noise)
        assert v.record.frame_age > 0.07


@pytest.mark.parametrize("initial,min_support,source", [("prior", 1.0, "prior"), ("explore", 1.0, "explore"),
                                                       ("prior", 100.0, "explore")])
def test_j0_from_the_models_data_or_exploration_where_it_does_not_cover(initial, min_support, source):
    """With the packaged model's prior, servoing starts on the first cycle; with
    `estimator.initial: explore`, or where the prior's support is below `prior_min_support`, the
    servo explores first (the paper's 12 motions), and its summary says why. Both converge."""
    cfg = near_target_config()
    cfg.estimator.initial, cfg.estimator.prior_min_support = initial, min_support
    loop, s = make_loop(cfg, precomputed_target=True)
    res = loop.run(max_seconds=40)
    assert res.exit_code == EXIT_CONVERGED, res.reason
    assert res.summary["j0"] == source
    started = s.servo.servo_started_at - loop.t_start
    if source == "prior":
        assert started == 0.0 and "covered" in res.summary["prior_support"]
    else:
        ex = cfg.estimator.exploration
        assert res.summary["explore_motions"] == 12 and res.summary["j0_checks"] == []
        assert started > 12 * (ex.step_s + ex.settle_cycles / 30.0)
        # 12 exploration motions of step_s at saturation, each followed by its settle cycles
        assert (res.summary["prior_support"] is None) == (initial == "explore")
        why = res.summary["j0_why"]
        assert ("below estimator.prior_min_support 100" if initial == "prior" else "initial is 'explore'") in why


def test_every_valid_centerline_is_audited_against_the_simulators_truth():
    """Through rendered webcam frames, each centerline the pipeline judges valid and confident is
    compared with the frame's true centerline: none is confidently wrong; a chain moved 4 px, or
    reversed, counts as wrong."""
    from rodservo.observer import WRONG_PX

    cfg = near_target_config()
    cfg.perception.source = "image"
    cfg.camera.sim.preset = "webcam"
    cfg.camera.max_frame_age_s = 0.2
    loop, _ = make_loop(cfg)
    loop.run(max_seconds=4)
    obs = loop.observer
    assert obs.frames_audited >= 0.9 * obs.frames > 60
    assert obs.frames_valid_wrong == 0 and 0 < obs.valid_error_max_px < 1.5
    truth = np.asarray(loop.last_frame.truth, dtype=float)
    assert obs.audit(truth + [WRONG_PX * 0.9, 0], truth) < WRONG_PX and obs.frames_valid_wrong == 0
    assert obs.audit(truth + [0, 4.0], truth) > WRONG_PX and obs.frames_valid_wrong == 1
    assert obs.audit(truth[::-1], truth) > WRONG_PX and obs.frames_valid_wrong == 2


class _CyclicGarbage:
    """A policy wrapper that leaves one reference cycle behind every step (garbage only the cyclic
    collector frees) and notes whether the collector was switched on during the step."""

    alive = 0

    def __init__(self, inner):
        self.inner = inner
        self.enabled_in_steps = set()

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def step(self, obs):
        import gc

        class Node:
            def __init__(self):
                _CyclicGarbage.alive += 1
                self.me = self

            def __del__(self):
                _CyclicGarbage.alive -= 1
        Node()
        self.enabled_in_steps.add(gc.isenabled())
        return self.inner.step(obs)


@pytest.mark.parametrize("between", [True, False])
def test_garbage_is_collected_between_cycles_not_in_them(between):
    """`loop.gc_between_cycles` (the default): the cyclic collector is off during the cycles and runs
    between them, so garbage made every cycle is still freed (at most ~10 s of it alive, the full
    collection's period) and the collector is on again after the run; false: Python's own schedule."""
    import gc

    cfg = near_target_config()
    cfg.loop.gc_between_cycles = between
    loop, _ = make_loop(cfg)
    loop.policy = policy = _CyclicGarbage(loop.policy)
    _CyclicGarbage.alive = 0
    assert gc.isenabled()
    res = loop.run(max_seconds=40.0)
    assert res.outcome in ("time_limit", "converged") and loop.cycles >= 60
    assert policy.enabled_in_steps == {not between}
    assert gc.isenabled()
    made = loop.cycles
    assert _CyclicGarbage.alive <= min(made, int(loop.gc_full_every_s * cfg.loop.rate_hz) + 2) or not between
    gc.collect()
    assert _CyclicGarbage.alive == 0


def test_the_loop_wakes_the_rendering_process_after_its_cycle():
    """On a real clock the loop tells the camera when its cycle's work is done (`cycle_done`): the
    simulated camera's rendering process is then woken there, not at the read, and renders every
    frame itself (the loop's read renders none but, at most, the very first)."""
    cfg = near_target_config()
    cfg.camera.sim.preset = "webcam"
    cfg.perception.source = "image"
    loop, s = make_loop(cfg, clock=RealClock())
    cam = s.camera
    assert cam.render_in == "process" and cam._proc is not None
    try:
        res = loop.run(max_seconds=3.0)
        assert res.outcome in ("time_limit", "converged")
        assert cam._proc.defer_wake
        assert len(cam.render_s) >= 0.8 * loop.cycles and cam.loop_rendered <= 1
    finally:
        s.robot.disconnect()
        cam.disconnect()


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="CPU affinity needs Linux and two or more CPUs")
def test_the_loop_keeps_off_the_rendering_process_cpu_while_it_runs():
    """The rendering process is pinned to the background CPU (`rodservo.cpus`); while the loop runs,
    its thread may use every other CPU it had but not that one when two or more others remain (on
    two CPUs it keeps both: confined to one it would share it with everything else there), and it
    has all of them back after the run, also when the run ends on an exception."""
    from rodservo.cpus import background_cpu

    before = os.sched_getaffinity(0)
    bg = max(before)
    during = before - {bg} if len(before) >= 3 else before

    class Spy:
        def __init__(self, inner, seen, fail_at=None):
            self.inner, self.seen, self.fail_at = inner, seen, fail_at

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def step(self, obs):
            self.seen.append(os.sched_getaffinity(0))
            if self.fail_at is not None and len(self.seen) >= self.fail_at:
                raise RuntimeError("policy bug")
            return self.inner.step(obs)

    for fail_at in (None, 3):
        cfg = near_target_config()
        cfg.camera.sim.preset = "webcam"
        cfg.perception.source = "image"
        loop, s = make_loop(cfg, clock=RealClock())
        cam = s.camera
        seen: list = []
        try:
            assert cam.render_on_cpu == background_cpu() == bg
            assert os.sched_getaffinity(cam.render_pid) == {bg}
            assert loop.background_cpus() == {bg}
            loop.policy = Spy(loop.policy, seen, fail_at)
            res = loop.run(max_seconds=1.0)
            if fail_at is None:
                assert res.outcome in ("time_limit", "converged") and seen
            else:
                assert res.outcome == "fault" and "policy bug" in res.reason and len(seen) == fail_at
            assert all(m == during for m in seen), seen[:3]
            assert os.sched_getaffinity(0) == before
        finally:
            s.robot.disconnect()
            cam.disconnect()


def test_keep_off_leaves_the_loop_at_least_two_cpus(monkeypatch):
    """`cpus.keep_off` takes a CPU away from the calling thread only when two or more remain, and
    `restore` gives back what it had (the system calls recorded at the lowest layer, os)."""
    from rodservo import cpus

    calls = []
    mask = {"now": {0, 1, 2, 3}}
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(mask["now"]), raising=False)

    def setaff(pid, cpu_set):
        calls.append((pid, set(cpu_set)))
        mask["now"] = set(cpu_set)
    monkeypatch.setattr(os, "sched_setaffinity", setaff, raising=False)
    assert cpus.background_cpu() == 3
    before = cpus.keep_off({3, None})
    assert before == {0, 1, 2, 3} and calls == [(0, {0, 1, 2})]
    cpus.restore(before)
    assert mask["now"] == {0, 1, 2, 3}
    mask["now"] = {0, 1}
    calls.clear()
    assert cpus.keep_off({1}) is None and calls == []  # one CPU would be left: the loop keeps both
    assert cpus.keep_off({5}) is None and cpus.keep_off(()) is None and calls == []
    mask["now"] = {0, 1, 2}
    assert cpus.keep_off({1, 2}) is None  # (one left)
    assert cpus.keep_off({2}) == {0, 1, 2} and mask["now"] == {0, 1}
    cpus.restore(None)  # nothing to do
    assert mask["now"] == {0, 1}


def test_a_driver_that_stops_measuring_during_the_stop_check_leaves_the_stop_unverified():
    """A (plug-in) driver whose arm_speeds answers once, the arms moving, then None (it can measure no
    more): the stop is not verified, and the run still ends with its summary (no exception in the stop path)."""
    cfg = near_target_config()
    loop, s = make_loop(cfg)
    answers = [{name: (0.05, 0.0) for name in s.robot.arm_names}]
    s.robot.arm_speeds = lambda: answers.pop() if answers else None
    res = loop.run(max_seconds=1)
    assert res.exit_code == EXIT_TIME_LIMIT, res.reason
    stop = res.summary["stop"]
    assert stop["measured"] and stop["verified"] is False, stop
    assert res.summary["stop_confirmed"] is False
    assert set(stop["arms"]) == set(s.robot.arm_names)
    assert all(a["still_after_s"] is None and a["speed_m_s"] == 0.05 for a in stop["arms"].values()), stop
