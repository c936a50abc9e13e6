"""The simulated camera's world interface (`rodservo.drivers.scene`): the rod's points and the grippers'
poses at a time. The elastica's scene draws what the camera always drew; a scene with a state of its
own (a rod that moves by itself) is drawn where the rod was at each frame's capture instant — on a
simulated clock, and through the rendering process on a real one — so the webcam preset's exposure
and latency come out right for a rod that moves."""
from __future__ import annotations

import time

import numpy as np
import pytest

from rodservo.clock import RealClock, SimClock
from rodservo.config.schema import Config
from rodservo.drivers.camera_sim import SimCamera
from rodservo.drivers.scene import ElasticaScene, RodScene, SampledScene, scene_row
from rodservo.sim.camera import true_centerline_px
from rodservo.sim.world import SimWorld

SPEED = 0.02  # m/s: the synthetic rod slides along +y at this speed, by itself


class SlidingRod(SampledScene):
    """A straight rod sliding along y at `SPEED` whatever the grippers do (a simulator with a state of
    its own): `record(now)` steps it to now every 2 ms, as a physics engine would."""

    def __init__(self, cfg):
        super().__init__(6, 21)
        self.world = SimWorld(cfg)
        self.r = np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float)
        self.t = self.t0 = None

    def at(self, t):
        x = np.linspace(-0.2, 0.2, 21)
        return np.stack([x, np.full_like(x, 0.01 + SPEED * (t - self.t0))], axis=1)

    def record(self, now):
        if self.t0 is None:
            self.t0 = now
        t = now if self.t is None else self.t
        while t <= now + 1e-12:
            self.add(t, self.r, np.asarray(self.world.marker_grippers(self.r)), self.at(t))
            self.t = t = t + 0.002


def webcam_cfg() -> Config:
    cfg = Config()
    cfg.camera.sim.preset = "webcam"
    cfg.camera.sim.motion_blur = False  # the truth is the rod at mid-exposure either way
    return cfg


def test_both_simulators_implement_the_interface():
    cfg = Config()
    assert isinstance(ElasticaScene(cfg, lambda: np.zeros(6)), RodScene)
    assert isinstance(SampledScene(6, 5), RodScene)


def test_the_elastica_scene_is_the_elastica_between_the_poses_at_that_time():
    cfg = Config()
    r0 = np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float)
    r1 = r0 + np.array([0.01, 0.0, 0.05, 0.0, 0.01, 0.0])
    poses = iter([r0, r1])
    scene = ElasticaScene(cfg, lambda: next(poses))
    scene.record(0.0)
    scene.record(1.0)
    mid = 0.5 * (r0 + r1)
    assert np.allclose(scene.poses_at(0.5), mid)
    assert np.allclose(scene.rod_at(0.5), SimWorld(cfg).rod_points(mid), atol=1e-9)
    assert np.allclose(scene.grippers_at(1.0), SimWorld(cfg).marker_grippers(r1))


def test_a_sampled_scene_interpolates_its_states_by_time():
    s = SampledScene(6, 2)
    s.add(0.0, np.zeros(6), np.zeros((2, 3)), [[0.0, 0.0], [1.0, 0.0]])
    s.add(1.0, np.ones(6), np.ones((2, 3)), [[0.0, 1.0], [1.0, 1.0]])
    assert np.allclose(s.rod_at(0.25), [[0.0, 0.25], [1.0, 0.25]])
    assert np.allclose(s.poses_at(0.75), 0.75)
    assert s.latest_t() == 1.0
    assert scene_row(s, 0.5).shape == (s.row_len,)
    with pytest.raises(ValueError):
        s.add_row(2.0, np.zeros(3))


def _expected_truth(cam, t):
    return true_centerline_px(cam.camera, cam.scene.at(t), cam.cfg.perception.n_points)


def test_a_rod_that_moves_by_itself_is_drawn_at_each_frames_capture_time_on_a_simulated_clock():
    cfg = webcam_cfg()
    clock = SimClock()
    scene = SlidingRod(cfg)
    cam = SimCamera(cfg, scene, None, clock, render=True)
    cam.connect()
    frames = []
    for _ in range(40):
        clock.advance(1.0 / 30.0)
        f = cam.read_latest()
        if f is not None and (not frames or f.index != frames[-1].index):
            frames.append(f)
    assert len(frames) >= 30
    fx = cam.effects
    assert fx.exposure_s > 0 and fx.latency_s > 0  # the webcam preset: a frame shows a past instant
    for f in frames[-5:]:
        assert np.max(np.abs(f.truth - _expected_truth(cam, f.timestamp))) < 1e-6  # mid-exposure, not the read time
        read_at = f.meta["delivered"]
        assert read_at - f.timestamp >= fx.latency_s  # the rod had moved on by the delivery
        drift = np.mean(np.linalg.norm(_expected_truth(cam, read_at) - f.truth, axis=1))
        assert drift > 0.5 * SPEED * fx.latency_s * 1000 * 0.9  # px: what latency costs on a moving rod


def test_a_rod_that_moves_by_itself_is_drawn_right_by_the_rendering_process_on_a_real_clock():
    cfg = webcam_cfg()
    clock = RealClock()
    scene = SlidingRod(cfg)
    cam = SimCamera(cfg, scene, None, clock, render=True)
    assert cam.threaded and cam.render_in == "process"
    cam.connect()
    try:
        assert cam._proc is not None, cam.render_fallback
        seen, deadline = {}, time.monotonic() + 60.0
        while len(seen) < 6 and time.monotonic() < deadline:
            f = cam.read_latest()
            cam.cycle_done()
            if f is not None:
                seen[f.index] = f
            time.sleep(1.0 / 30.0)
        assert len(seen) >= 6
        for f in list(seen.values())[-4:]:
            # the renderer has the scene's states sampled at the loop's reads (30 Hz), interpolated: exact for a
            # rod moving at a constant speed
            assert np.max(np.abs(f.truth - _expected_truth(cam, f.timestamp))) < 0.05
            assert f.image is not None and f.image.shape == (cfg.camera.height, cfg.camera.width, 3)
    finally:
        cam.disconnect()


class NoForkScene:
    """A lab's scene with the five calls of the interface and no `fork`."""

    quasi_static = True

    def __init__(self, cfg):
        r = np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float)
        self._inner = ElasticaScene(cfg, lambda: r)
        self.record, self.latest_t, self.poses_at = self._inner.record, self._inner.latest_t, self._inner.poses_at
        self.grippers_at, self.rod_at = self._inner.grippers_at, self._inner.rod_at


def test_a_scene_without_fork_is_refused_in_one_line_where_the_camera_renders_in_a_thread():
    from rodservo.drivers.scene import ForkableScene
    from rodservo.errors import DriverError

    cfg = Config()
    cfg.camera.sim.render_in = "thread"
    scene = NoForkScene(cfg)
    assert isinstance(scene, RodScene) and not isinstance(scene, ForkableScene)
    assert isinstance(ElasticaScene(cfg, lambda: np.zeros(6)), ForkableScene)
    assert isinstance(SampledScene(6, 5), ForkableScene)
    cam = SimCamera(cfg, scene, None, RealClock(), render=True, threaded=True)
    try:
        with pytest.raises(DriverError, match=r"rendering in a thread needs a scene with fork\(\).*NoForkScene"):
            cam.connect()
    finally:
        cam.disconnect()
    cam = SimCamera(cfg, scene, None, SimClock(), render=True)  # on a simulated clock: no thread, no fork needed
    cam.connect()
    try:
        assert cam.read_latest() is None or cam.read_latest().image is not None
    finally:
        cam.disconnect()
