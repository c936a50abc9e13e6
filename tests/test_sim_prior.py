"""A J₀ confirmed or refused by the servo's first steps, and the simulator's J₀ through a fitted camera.

* the check (`rodservo.controller.control.sim_prior.StepsCheck`), on the MPC's own steps against a linear
  plant: a J₀ near the plant's is confirmed; one that plans changes the arms do not make (a camera turned 90°
  or mirrored: its columns elsewhere), or one whose steps overshoot, is refused with its reason in one line;
  steps too small against the noise prove nothing (refused); the steps stay within ± step_s of their start;
* the camera model (`rodservo.sim.view_fit.CameraView`) is the simulator's camera exactly, and `fit_view`
  recovers a tilted, distorted camera from frames of the rod, so that `sim_jacobian` through it matches the
  true Jacobian far better than the similarity does; a wrong map's J is refused by the check;
* the exploration and the trials stay inside the packaged configs' limits.
"""
from __future__ import annotations

import numpy as np
import pytest

from rodservo.config.schema import Config
from rodservo.controller.control.mpc import MPCController, saturate
from rodservo.controller.control.sim_prior import StepsCheck, prediction_error
from rodservo.experiments.jacobian import true_jacobian
from rodservo.session import home_pose, load_features
from rodservo.sim.camera import PinholeCamera, true_centerline_px
from rodservo.sim.shapes_from_sim import sim_jacobian, start_shape
from rodservo.sim.view_fit import CameraView, fit_view
from rodservo.sim.world import SimWorld


def _servo_steps(J_true, J0, rng, noise=1e-4, step_s=0.2, dt=1.0 / 30.0, max_cycles=200):
    """The MPC's first steps with J0 on the plant s = J_true r̃ + noise (saturated at one scaled unit per second
    per axis, the box of the check applied): the verdict."""
    q = J_true.shape[1]
    mpc = MPCController(10, 0.9, 0.3, 0.05, q)
    r = np.zeros(q)
    s_star = J_true @ rng.uniform(-3.0, 3.0, size=q)  # a target a few seconds away
    s = J_true @ r + rng.normal(0.0, noise, J_true.shape[0])
    check = StepsCheck(J0, r, s, s_star, step_s, "sim", dt=dt)
    poses = [r.copy()]
    for _ in range(max_cycles):
        v, _ = saturate(mpc.command(J0, s_star - s) / dt, np.ones(q))
        r = r + check.limit_command(v * dt, r)
        poses.append(r.copy())
        s = J_true @ r + rng.normal(0.0, noise, J_true.shape[0])
        verdict = check.observe(r, s)
        if verdict is not None:
            return verdict, np.array(poses)
    raise AssertionError("no verdict")


def test_the_servos_first_steps_confirm_a_near_jacobian_and_refuse_a_wrong_one(rng):
    J = rng.normal(size=(6, 6)) * 0.1
    for gain in (0.75, 1.3):
        ok, poses = _servo_steps(J, J * gain, rng)
        assert ok.accepted and ok.line().startswith("confirmed by the servo's first steps"), ok.line()
        assert ok.error < 0.5 and abs(ok.motion_s - 0.2) < 0.04
        assert np.max(np.abs(poses)) <= 0.2 + 1e-9  # the box: no axis beyond one exploration motion
    turned = J[:, [1, 0, 3, 2, 5, 4]]  # each column where another axis acts: the plan points elsewhere
    bad, poses = _servo_steps(J, turned, rng)
    assert not bad.accepted and bad.error > 1.0 and bad.decisive and "beyond the noise" in bad.reason, bad.line()
    assert bad.line().startswith("refused (") and np.max(np.abs(poses)) <= 0.2 + 1e-9
    assert bad.motion_s < 0.2  # refused half way, beyond doubt: no need for the whole motion
    mirrored = J.copy()
    mirrored[:, [0, 3]] *= -1.0  # two axes the wrong way round
    assert not _servo_steps(J, mirrored, rng)[0].accepted
    over, _ = _servo_steps(J, J / 3.0, rng)  # the arms do 3× what J0 plans
    assert not over.accepted and "a step can raise the feature error" in over.reason, over.line()
    small, _ = _servo_steps(J, J * 3.0, rng)  # the arms do a third of what J0 plans
    assert not small.accepted and "worse than no change would" in small.reason, small.line()
    nan = J.copy()
    nan[0, 0] = np.nan
    check = StepsCheck(nan, np.zeros(6), np.zeros(6), np.ones(6), 0.2)
    assert not check.observe(np.full(6, 0.2), np.ones(6) * 0.01).accepted


def test_steps_too_small_against_the_noise_prove_nothing(rng):
    J = rng.normal(size=(6, 6)) * 0.1
    verdict, _ = _servo_steps(J, J, rng, noise=0.05)  # the noise as large as the steps' change
    assert not verdict.accepted and "too little to tell" in verdict.reason, verdict.line()


def test_the_prediction_error_is_symmetric_in_prediction_and_measurement():
    y = np.array([[1.0, 0.0]])
    assert prediction_error(y, y)[0] == 0.0
    assert prediction_error(0.4 * y, y)[0] == pytest.approx(1.5)  # planned 0.4 of what happened: overshoot side
    assert prediction_error(2.5 * y, y)[0] == pytest.approx(1.5)  # planned 2.5×: worse than no model
    assert prediction_error(np.array([[0.0, 1.0]]), y)[0] == pytest.approx(np.sqrt(2.0))


def _tilted_rig() -> Config:
    rig = Config()
    rig.perception.source = "truth"
    rig.camera.sim.preset = "ideal"
    rig.camera.sim.center, rig.camera.sim.yaw = [0.012, 0.04], 0.07  # moved, turned 4°
    rig.camera.sim.tilt, rig.camera.sim.distortion = [0.026, 0.03], [-0.09, 0.02]  # 1.5°/1.7°, barrel
    return rig


def test_the_camera_view_is_the_simulators_camera():
    rig = _tilted_rig()
    cam = PinholeCamera(rig.camera.sim, 640, 480)
    view = CameraView(tuple(rig.camera.sim.center), rig.camera.sim.yaw, cam.focal_px, 640, 480,
                      tilt=tuple(rig.camera.sim.tilt), k1=-0.09, k2=0.02, focal_length_px=cam.focal_length_px)
    pts = start_shape(rig)
    assert np.abs(view.project(pts) - cam.project(pts)).max() < 1e-9
    assert np.abs(view.centerline(pts, 50) - true_centerline_px(cam, pts, 50)).max() < 1e-9
    flat = CameraView((0.0, 0.05), 0.0, 1000.0, 640, 480)  # the similarity: the ideal preset's camera
    ideal = Config().camera.sim
    ideal.preset = "ideal"
    assert np.abs(flat.project(pts) - PinholeCamera(ideal, 640, 480).project(pts)).max() < 1e-9


def test_the_fitted_camera_recovers_tilt_and_distortion_and_so_the_jacobian():
    rig = _tilted_rig()
    fm = load_features(rig)
    cam = PinholeCamera(rig.camera.sim, 640, 480)
    home = home_pose(rig)
    sat = np.concatenate([a.saturation for a in rig.robot.arms]).astype(float)
    world = SimWorld(rig)
    world.reset()
    first = true_centerline_px(cam, world.rod_points(home), 50)
    # frames at the end of six exploration-sized motions: other shapes of the rod, elsewhere in the image
    poses = [home + 0.2 * sat * np.eye(6)[: i + 1].sum(axis=0) for i in range(6)]
    frames = [(r, true_centerline_px(cam, world.rod_points(r), 50)) for r in poses]
    fit = fit_view([(start_shape(rig), first)], 640, 480)
    assert fit.rms_px < 0.5 * fit.similarity_rms_px and "camera fitted to 1 frame" in fit.line()
    J_true = true_jacobian(SimWorld(rig), cam, fm, home, sat, 50)

    def rel(J):
        return float(np.linalg.norm(J - J_true) / np.linalg.norm(J_true))

    J_sim0, _ = sim_jacobian(rig, home, first, fm.encode_batch, sat, terms=())  # the similarity
    J_sim1, info1 = sim_jacobian(rig, home, first, fm.encode_batch, sat)
    J_sim7, info7 = sim_jacobian(rig, home, first, fm.encode_batch, sat, frames=frames)
    assert rel(J_sim0) > 0.15 and rel(J_sim1) < 0.6 * rel(J_sim0) and rel(J_sim7) < 0.05, \
        (rel(J_sim0), rel(J_sim1), rel(J_sim7))
    v = info7["view"]
    assert abs(np.degrees(v["tilt"][0]) - 1.5) < 0.4 and abs(np.degrees(v["tilt"][1]) - 1.7) < 0.4, v
    assert abs(v["k1"] + 0.09) < 0.02 and abs(v["yaw"] - 0.07) < 2e-3 and info7["frames"] == 7
    # the check on the true J's own motions: the fitted J_sim confirmed, a wrong map's refused
    U = np.eye(6) * 0.2
    Y = U @ J_true.T
    assert np.all(prediction_error(U @ J_sim7.T, Y) < 0.2)
    for wrong in ("turned90", "mirrored"):
        J_wrong, _ = sim_jacobian(rig, home, first, fm.encode_batch, sat, map_error=wrong)
        assert np.median(prediction_error(U @ J_wrong.T, Y)) > 1.0, wrong


@pytest.mark.parametrize("name", ["sim.yaml", "dual_ur5.yaml", "bench/rig_differs.yaml", "bench/rig_new_lab.yaml",
                                  "bench/rig_long_tilted.yaml", "bench/rig_short_tilted.yaml"])
@pytest.mark.parametrize("plus_first", [False, True])
def test_the_default_exploration_motions_stay_inside_the_limits(name, plus_first, rng):
    """Every pose the default exploration passes through, from the start pose, in either order (± per axis, or
    the +e_i first as the servo makes them), is inside the workspace boxes and the gripper distance; and so is
    every pose the servo's J_0 procedure can reach before its J_0 is settled: a trial of the first steps keeps
    within ± step_s of where it began on every axis, at the start pose, then the exploration's first motion of
    each axis goes back toward it, and a second trial: the box start pose ± 2 step_s per axis (its corners
    and 500 poses inside)."""
    from pathlib import Path

    from rodservo.config import load_config
    from rodservo.controller.control.limits import CommandLimiter
    from rodservo.controller.control.servo import Explore

    root = Path(__file__).resolve().parents[1]
    cfg = load_config(str(root / name) if "/" in name else name)
    sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
    step = cfg.estimator.exploration.step_s
    ex = Explore(sat, 1.0 / cfg.loop.rate_hz, step, cfg.estimator.exploration.settle_cycles, plus_first=plus_first)
    assert step == 0.2 and len(ex.plan) == 2 * sat.size
    limiter = CommandLimiter(cfg)
    home = home_pose(cfg)
    r = home.copy()
    for d in ex.plan:
        for f in np.linspace(0.0, 1.0, 11)[1:]:
            assert limiter.pose_violation(r + f * d * sat) == "", (name, d)
        r = r + d * sat
    assert np.allclose(r, home)  # back at the start pose
    corners = np.array(np.meshgrid(*[[-2.0, 2.0]] * sat.size)).reshape(sat.size, -1).T
    inside = rng.uniform(-2.0, 2.0, size=(500, sat.size))
    for k in np.concatenate([corners, inside]):
        assert limiter.pose_violation(home + k * step * sat) == "", (name, k)
