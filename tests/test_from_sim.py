"""A feature model made in simulation for the rod measured in the frame (`rodservo train --from-sim`).

* the nominal view is the project's camera exactly (no randomisation), and the placement fitted to
  a first frame recovers the camera's;
* a model made for a rod of another length (0.45 m, measured in its own first frame) servos a
  simulated rig of that rod to a target, J_0 by exploration;
* the out-of-training-data check still fires: a rod 25 % longer than the model's holds the loop
  ("outside the feature model's training data"), and so does a shape no elastica takes (a kink);
* the command line: the model records that it came from simulation and for which rod; bad input is
  one line, exit 2; `--init` fine-tunes a model on a collection;
* J_0 from the simulator (`sim_prior_for`): confirmed by the servo's first steps it is used from the first
  cycle (no exploration motion); through a mirrored map it is refused and the servo explores; the run's
  summary says which, and why;
* the verdict: a from-sim model `run` would not take (1 epoch from scratch on 100 shapes) is written but
  `train` exits 1 with one line saying why (in a subprocess, as the user runs it).
"""
from __future__ import annotations

import copy

import numpy as np
import pytest
from test_bad_input import _assert_one_clear_line, _cli

from rodservo.config.schema import Config
from rodservo.controller.control.servo import ShapeServo, shape_error_px
from rodservo.learning import from_sim
from rodservo.learning.sim_prior import sim_prior_for
from rodservo.learning.train import TrainSettings
from rodservo.loop import Loop
from rodservo.models import load_feature_map, load_for_config, packaged_model_path, save_feature_map
from rodservo.session import home_pose, load_prior, sim_rig, simulated_target
from rodservo.sim.camera import PinholeCamera, true_centerline_px
from rodservo.sim.shapes_from_sim import (
    Randomisation,
    arc_length_px,
    fit_placement,
    nominal_view,
    start_shape,
    view_centerlines,
    walk_shapes,
)


def rod_config(length: float) -> Config:
    """The simulated rig with a rod of `length` metres (limits scaled as bench robustness does), the
    simulator's true centerline, ideal camera."""
    cfg = Config()
    cfg.perception.source = "truth"
    cfg.camera.sim.preset = "ideal"
    cfg.rod.length = length
    if length < 0.5:
        cfg.robot.gripper_distance = [0.24, 0.43]
        for arm in cfg.robot.arms:
            arm.start_pose = [0.365, 0.0, 0.0]
    cfg.loop.max_seconds = 40.0
    cfg.loop.hold_timeout_s = 1.0
    return cfg


@pytest.fixture(scope="module")
def short_rod_model(tmp_path_factory):
    """A DAE made in simulation for a rod of 0.45 m, measured (length and placement) in its rig's first frame."""
    cfg = rod_config(0.45)
    first = true_centerline_px(PinholeCamera(cfg.camera.sim, 640, 480), start_shape(cfg), 50)
    res = from_sim.train_from_sim(cfg, arc_length_px(first), TrainSettings(p=6, epochs=12, lr=from_sim.DEFAULT_LR,
                                                                           threads=1), samples=5000, seed=1,
                                  placement=from_sim.placement_from_frame(cfg, first))  # from the packaged DAE
    path = tmp_path_factory.mktemp("from_sim") / "rod45.pt"
    save_feature_map(res.model, path)
    cfg.features.model = str(path)
    return cfg, load_for_config(path, cfg)


def test_the_nominal_view_is_the_project_camera_and_the_placement_is_recovered(rng):
    cfg = Config()
    cfg.camera.sim.preset = "ideal"
    _, shapes = walk_shapes(cfg, 30, rng)
    cam = PinholeCamera(cfg.camera.sim, 640, 480)
    ref = np.array([true_centerline_px(cam, s, 50) for s in shapes])
    view = nominal_view(cfg, 500.0)  # 500 px for the 0.5 m rod: 1000 px/m, the packaged camera's scale
    assert np.abs(view_centerlines(shapes, view, 50, None, None) - ref).max() < 1e-9
    cfg.camera.sim.center, cfg.camera.sim.yaw = [0.012, 0.04], 0.035  # a camera moved and turned
    cam = PinholeCamera(cfg.camera.sim, 640, 480)
    (cx, cy), yaw, scale = fit_placement(shapes[0], true_centerline_px(cam, shapes[0], 50), 640, 480)
    assert abs(cx - 0.012) < 1e-6 and abs(cy - 0.04) < 1e-6 and abs(yaw - 0.035) < 1e-6 and abs(scale - 1000) < 1e-3
    noisy = view_centerlines(shapes, view, 50, rng, Randomisation())
    dev = np.linalg.norm(noisy - ref, axis=2).mean(axis=1)
    assert 1.0 < np.median(dev) < 40.0  # randomised within the bands, not a copy


def test_a_model_for_a_rod_of_another_length_servos_in_simulation(short_rod_model):
    cfg, fm = short_rod_model
    assert fm.meta["source"] == "simulation" and abs(fm.meta["from_sim"]["rod_length_m"] - 0.45) < 1e-12
    assert 440 < fm.meta["from_sim"]["rod_length_px"] < 460
    assert load_prior(cfg, fm) is None  # no arm data: no prior, the servo explores
    home = home_pose(cfg)
    goal = home + np.array([0.015, 0.01, 0.08, -0.01, -0.008, -0.06])
    target = simulated_target(cfg, goal, fm)
    clock, rig, extractor = sim_rig(cfg)
    servo = ShapeServo(cfg, fm.encode, target=target)
    rig.robot.connect()
    rig.camera.connect()
    loop = Loop(cfg, rig.robot, rig.camera, servo, clock, features=fm, extractor=extractor, pose_tap=rig.pose_tap)
    res = loop.run(max_seconds=40.0)
    assert res.outcome == "converged", res.reason
    assert servo.j0_source == "explore"
    assert shape_error_px(loop.last_frame.truth, target.c) <= cfg.convergence.t3_px


def _servo_with_sim_prior(cfg, fm, map_error):
    home = home_pose(cfg)
    target = simulated_target(cfg, home + np.array([0.012, 0.008, 0.06, -0.008, -0.006, -0.05]), fm)
    clock, rig, extractor = sim_rig(cfg)
    prior = map_error if callable(map_error) else sim_prior_for(cfg, fm, map_error)
    servo = ShapeServo(cfg, fm.encode, target=target, sim_prior=prior)
    rig.robot.connect()
    rig.camera.connect()
    loop = Loop(cfg, rig.robot, rig.camera, servo, clock, features=fm, extractor=extractor, pose_tap=rig.pose_tap)
    res = loop.run(max_seconds=40.0)
    assert res.outcome == "converged", res.reason
    assert shape_error_px(loop.last_frame.truth, target.c) <= cfg.convergence.t3_px
    return servo


def test_the_simulators_jacobian_is_used_from_the_first_cycle_where_the_servos_first_steps_confirm_it(
        short_rod_model):
    cfg, fm = short_rod_model
    assert sim_prior_for(cfg, load_feature_map(packaged_model_path("dae", 6))) is None  # not from sim
    servo = _servo_with_sim_prior(cfg, fm, "none")
    assert servo.j0_source == "sim" and len(servo._explore.pairs) == 0  # no exploration motion at all
    summary = servo.summary()
    assert summary["j0"] == "sim" and summary["sim_prior_check"].startswith("confirmed by the servo's first steps")
    assert summary["j0_why"].startswith("the simulator's, through the camera fitted to 1 frame")
    assert summary["j0_checks"][0]["accepted"] and summary["j0_checks"][0]["error"] < 1.0
    mirrored = _servo_with_sim_prior(cfg, fm, "mirrored")
    assert mirrored.j0_source == "explore" and len(mirrored._explore.pairs) == 2 * mirrored.q
    check = mirrored.summary()["j0_checks"][0]
    assert check["source"] == "sim" and not check["accepted"] and check["error"] > 1.0
    assert mirrored.summary()["sim_prior_check"].startswith("refused (")
    assert "the simulator's J0 was refused by the servo's first steps" in mirrored.summary()["j0_why"]
    assert mirrored.servo_started_at > servo.servo_started_at


def test_a_wrong_jacobians_trial_stays_in_an_exploration_motions_reach_and_the_central_limits(short_rod_model):
    """A mirrored map's J_sim on trial, then the exploration and the next trial: every command the driver got is
    the central limiter's own verdict on the servo's (within saturation), every pose stays inside the limits, and
    until J_0 is settled no axis moves farther from the start pose than the trials and motions reach (the first
    trial ± step_s, a motion back toward where it began, a second trial: ± 2 step_s)."""
    from rodservo.controller.control.limits import CommandLimiter

    cfg, fm = short_rod_model
    home = home_pose(cfg)
    sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
    target = simulated_target(cfg, home + np.array([0.012, 0.008, 0.06, -0.008, -0.006, -0.05]), fm)
    clock, rig, extractor = sim_rig(cfg)
    servo = ShapeServo(cfg, fm.encode, target=target, sim_prior=sim_prior_for(cfg, fm, "mirrored"))
    limiter = CommandLimiter(cfg)
    seen = []

    def on_cycle(loop, view):
        rec = view.record
        seen.append((rec.phase, np.asarray(rec.r, float), np.asarray(rec.cmd, float), np.asarray(rec.sent, float),
                     servo._trial is not None))

    rig.robot.connect()
    rig.camera.connect()
    loop = Loop(cfg, rig.robot, rig.camera, servo, clock, features=fm, extractor=extractor, pose_tap=rig.pose_tap,
                on_cycle=on_cycle)
    assert loop.run(max_seconds=40.0).outcome == "converged"
    assert not servo.j0_checks[0].accepted and servo.j0_source == "explore"
    step = cfg.estimator.exploration.step_s
    settled = False
    for phase, r, cmd, sent, trial in seen:
        assert limiter.pose_violation(r) == ""
        assert np.all(np.abs(sent) <= sat * (1 + 1e-9))
        expected, _ = limiter.limit(cmd, r)
        assert np.allclose(sent, expected, atol=1e-12)  # the driver got what the central limits let through
        settled = settled or (phase == "servo" and not trial)  # J_0 settled: servoing with no trial on
        if not settled:
            k = (r - home) / sat
            assert np.all(np.abs(k) <= 2 * step + 0.02), k


def test_where_the_first_frame_misleads_the_simulators_j0_refitted_on_six_motions_is_used(short_rod_model):
    """The first frame's J_sim refused (here: a mirrored map for the first frame only), the arms back, the 6
    motions +e_i, then the simulator's J_0 through the camera refitted on their frames predicts them: tried on
    the servo's first steps, confirmed, used (``j0`` 'sim_motions'): 6 motions instead of 12."""
    cfg, fm = short_rod_model
    right, wrong = sim_prior_for(cfg, fm), sim_prior_for(cfg, fm, "mirrored")

    def first_frame_misleads(r, c, frames=()):
        return right(r, c, frames=frames) if frames else wrong(r, c)

    servo = _servo_with_sim_prior(cfg, fm, first_frame_misleads)
    assert servo.j0_source == "sim_motions" and len(servo._explore.pairs) == servo.q
    first, second = servo.j0_checks
    assert first.source == "sim" and not first.accepted and second.source == "sim_motions" and second.accepted
    assert servo.summary()["j0_why"].startswith("the simulator's, through the camera refitted on the first frame "
                                                "and 6 exploration motions, confirmed")
    assert "camera fitted to 8 frames" in servo.sim_view  # the first, the refused steps' end, the 6 motions'


def test_first_steps_that_move_the_features_too_little_to_tell_are_no_evidence_against_the_simulator(short_rod_model):
    """A J_sim whose predicted change stays below the noise (here: one that predicts none) cannot be confirmed; the
    servo explores, and the summary says the steps could not tell, not that the rig differs from the simulation."""
    cfg, fm = short_rod_model
    right = sim_prior_for(cfg, fm)

    def predicts_nothing(r, c, frames=()):
        J, view = right(r, c, frames=frames) if frames else right(r, c)
        return np.zeros_like(J), view

    servo = _servo_with_sim_prior(cfg, fm, predicts_nothing)
    assert servo.j0_source == "explore" and servo.j0_checks[0].inconclusive
    why = servo.summary()["j0_why"]
    assert "was not confirmed by the servo's first steps (the steps moved the features too little to tell" in why
    assert "no evidence against it" in why and "differs from the simulation" not in why


def test_a_simulator_that_cannot_give_its_jacobian_leaves_the_exploration(short_rod_model):
    from rodservo.errors import RodUnreachable

    cfg, fm = short_rod_model

    def unreachable(r, c):
        raise RodUnreachable("the gripper distance exceeds the rod's length")

    servo = _servo_with_sim_prior(cfg, fm, unreachable)
    assert servo.j0_source == "explore" and len(servo._explore.pairs) == 2 * servo.q
    assert servo.summary()["sim_prior_check"].startswith("no J_sim (RodUnreachable: the gripper distance")
    assert "the simulator's J0 could not be made" in servo.summary()["j0_why"]


def test_the_out_of_training_data_check_fires_for_a_rod_the_model_does_not_cover(short_rod_model):
    _, fm = short_rod_model
    cfg = rod_config(0.5625)  # 25 % longer than the model's rod
    cfg.target.mode = "pose"
    clock, rig, extractor = sim_rig(cfg)
    target = simulated_target(cfg, home_pose(cfg) + np.array([0.01, 0.0, 0.05, 0.0, 0.0, -0.05]), fm)
    servo = ShapeServo(cfg, fm.encode, target=target)
    rig.robot.connect()
    rig.camera.connect()
    loop = Loop(cfg, rig.robot, rig.camera, servo, clock, features=fm, extractor=extractor, pose_tap=rig.pose_tap)
    res = loop.run(max_seconds=20.0)
    assert res.outcome != "converged"
    assert "outside the feature model's training data" in res.reason, res.reason
    assert servo.phase == "explore" and servo.j0_source is None  # nothing moved toward it on features


def test_the_out_of_training_data_check_fires_for_a_shape_no_elastica_takes(short_rod_model):
    cfg, fm = short_rod_model
    limit = fm.reconstruction_limit(cfg.features.max_reconstruction_px)
    first = true_centerline_px(PinholeCamera(cfg.camera.sim, 640, 480), start_shape(cfg), 50)
    assert fm.reconstruction_error(first[None])[0] < limit / 2  # the rod in view is well inside
    # a chain of stiff links with loose joints (a zigzag of four corners: no clamped elastica takes it), end to
    # end as the rod lies
    a, b = first[0], first[-1]
    t = np.linspace(0.0, 1.0, 50)[:, None]
    side = np.array([-(b - a)[1], (b - a)[0]]) / np.linalg.norm(b - a)
    kink = a + t * (b - a) + 45.0 * (2 * np.abs((4 * t) % 2 - 1) - 1) * side
    assert fm.reconstruction_error(kink[None])[0] > limit


def test_train_from_sim_at_the_command_line(tmp_path):
    out = tmp_path / "sim.pt"
    code, err = _cli(["train", "--from-sim", "--rod-length-px", "452", "--samples", "1000", "--epochs", "30",
                      "--no-progress", "--out", str(out)])  # 600 shapes and 2 epochs: not usable (exit 1, below)
    assert code == 0, err
    assert "model usable by 'rodservo run'" in err
    fm = load_feature_map(out)
    assert fm.meta["source"] == "simulation"
    fs = fm.meta["from_sim"]
    assert fs["rod_length_px"] == 452.0 and fs["length_from"] == "--rod-length-px" and fs["samples"] == 1000
    assert fs["placement"].startswith("default") and fm.meta["warm_start"]["samples"] == 1000
    for argv in (["train", "--from-sim", "--rod-length-px", "-3", "--out", str(out)],
                 ["train", "--from-sim", "--rod-length-px", "5000", "--out", str(out)],
                 ["train", "--from-sim", "--data", str(tmp_path), "--out", str(out)],
                 ["train", "--out", str(out)],
                 ["train", "--from-sim", "--features", "pca", "--rod-length-px", "500", "--out", str(out)],
                 ["train", "--data", str(tmp_path), "--init", str(out), "--features", "pca", "--out", str(out)],
                 ["train", "--data", str(tmp_path), "--init", str(tmp_path / "none.pt"), "--out", str(out)]):
        _assert_one_clear_line(*_cli(argv))


def test_an_unusable_from_sim_model_exits_1_with_one_line(tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    out = tmp_path / "coarse.pt"
    p = subprocess.run([sys.executable, "-m", "rodservo.cli", "train", "--from-sim", "--rod-length-px", "452",
                        "--samples", "100", "--epochs", "1", "--hidden", "32,16", "--no-progress", "--out", str(out)],
                       capture_output=True, text=True, timeout=300, cwd=root,
                       env={**os.environ, "PYTHONPATH": str(root / "src")})
    assert p.returncode == 1, p.stderr[-2000:]
    assert "Traceback" not in p.stderr
    lines = [x for x in p.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("model NOT usable by 'rodservo run'"), p.stderr
    assert "--samples" in lines[0] and "collect" not in lines[0]  # the advice for a simulated set
    assert load_feature_map(out).meta["source"] == "simulation"  # written, as train writes a coarse model


def test_fine_tune_on_a_short_collection_keeps_the_best_weights_and_gives_the_prior(tmp_path, short_rod_model):
    """5 minutes of arm motion (3000 samples 0.1 saturation-seconds apart): the fine-tune keeps the weights that
    reconstruct its held-out blocks best (on so little data later epochs overfit the walk), and the data's
    Jacobian prior lets the servo start at once instead of exploring."""
    from rodservo.learning.collect import collect_to_folder
    from rodservo.models import load_jacobian_prior

    cfg, fm = short_rod_model
    rig = copy.deepcopy(cfg)
    rig.camera.sim.yaw, rig.camera.sim.center = 0.03, [0.008, 0.045]  # the rig differs from the model's view
    collect_to_folder(rig, tmp_path / "data", 3000, seed=3, step_s=0.1, show_progress=False)
    save_feature_map(fm, tmp_path / "sim.pt")
    out = tmp_path / "ft.pt"
    code, err = _cli(["train", "--data", str(tmp_path / "data"), "--init", str(tmp_path / "sim.pt"),
                      "--epochs", "4", "--no-progress", "--out", str(out)])
    assert code == 0, err
    ft = load_feature_map(out)
    info = ft.meta["fine_tuned"]
    assert ft.meta["val_rms_px"] <= info["val_rms_px_before"] and info["epochs_run"] >= 1
    assert ft.meta["from_sim"]["rod_length_m"] == 0.45  # it still says where it came from
    rig.features.model = str(out)
    prior = load_jacobian_prior(out, ft)
    assert prior is not None and prior.meta["samples"] == 3000
    target = simulated_target(rig, home_pose(rig) + np.array([0.01, 0.006, 0.05, -0.006, -0.005, -0.04]), ft)
    clock, devices, extractor = sim_rig(rig)
    servo = ShapeServo(rig, ft.encode, target=target, prior=prior)
    devices.robot.connect()
    devices.camera.connect()
    loop = Loop(rig, devices.robot, devices.camera, servo, clock, features=ft, extractor=extractor,
                pose_tap=devices.pose_tap)
    res = loop.run(max_seconds=30.0)
    assert res.outcome == "converged", res.reason
    assert servo.j0_source == "prior" and servo.servo_started_at - loop.t_start < 0.5  # no exploration
