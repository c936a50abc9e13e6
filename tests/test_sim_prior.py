"""The simulator's Jacobian prior for a model made in simulation, confirmed by exploration.

* the check (`rodservo.controller.control.sim_prior.check_sim_jacobian`): a J that predicts the measured
  motions within the band is confirmed; one whose columns point elsewhere (a camera turned 90° or mirrored)
  or with the wrong gain is refused, each with its reason in one line;
* `sim_jacobian` through the map fitted to the first frame matches the simulator's true Jacobian through the
  rig's real camera (one the map was not told: moved and turned), and the same J through a turned or mirrored
  map is refused by the check against the true J's motions.
"""
from __future__ import annotations

import numpy as np
import pytest

from rodservo.config.schema import Config
from rodservo.controller.control.sim_prior import check_sim_jacobian
from rodservo.experiments.jacobian import true_jacobian
from rodservo.session import home_pose, load_features
from rodservo.sim.camera import PinholeCamera, true_centerline_px
from rodservo.sim.shapes_from_sim import sim_jacobian, start_shape
from rodservo.sim.world import SimWorld


def _moves(J, step=0.2, rng=None, noise=0.0):
    q = J.shape[1]
    U = np.eye(q) * step
    Y = U @ J.T
    if rng is not None:
        Y = Y + rng.normal(0.0, noise, size=Y.shape)
    return U, Y


def test_the_check_confirms_a_right_jacobian_and_refuses_a_wrong_one(rng):
    J = rng.normal(size=(6, 6))
    U, Y = _moves(J, rng=rng, noise=0.01)
    ok = check_sim_jacobian(J * 1.2, U, Y)  # 20 % off in gain: within the band
    assert ok.accepted and ok.line().startswith("confirmed: 6 motions")
    turned = J[:, [1, 0, 3, 2, 5, 4]]  # columns swapped: each motion predicted along another axis
    bad = check_sim_jacobian(turned, U, Y)
    assert not bad.accepted and "point elsewhere" in bad.reason and bad.line().startswith("refused (")
    gain = check_sim_jacobian(J * 2.0, U, Y)  # the right directions, twice the gain (the scale off by 2)
    assert not gain.accepted and "gain outside" in gain.reason and "point elsewhere" not in gain.reason
    assert not check_sim_jacobian(J * np.nan, U, Y).accepted
    with pytest.raises(ValueError):
        check_sim_jacobian(J[:, :5], U, Y)


def test_sim_jacobian_through_the_fitted_map_matches_the_true_one_and_a_wrong_map_is_refused():
    rig = Config()
    rig.perception.source = "truth"
    rig.camera.sim.preset = "ideal"
    rig.camera.sim.center, rig.camera.sim.yaw = [0.012, 0.04], 0.035  # the real camera: moved and turned
    fm = load_features(rig)
    home = home_pose(rig)
    sat = np.concatenate([a.saturation for a in rig.robot.arms]).astype(float)
    cam = PinholeCamera(rig.camera.sim, rig.camera.width, rig.camera.height)
    first = true_centerline_px(cam, start_shape(rig), rig.perception.n_points)
    J_true = true_jacobian(SimWorld(rig), cam, fm, home, sat, rig.perception.n_points)
    J_sim, view = sim_jacobian(rig, home, first, fm.encode_batch, sat)
    assert abs(view["yaw"] - 0.035) < 1e-3 and view["fit_px"] < 0.05  # the map recovered from the first frame
    assert np.linalg.norm(J_sim - J_true) / np.linalg.norm(J_true) < 0.02
    U, Y = _moves(J_true)
    assert check_sim_jacobian(J_sim, U, Y).accepted
    for wrong in ("turned90", "mirrored"):
        J_wrong, _ = sim_jacobian(rig, home, first, fm.encode_batch, sat, map_error=wrong)
        verdict = check_sim_jacobian(J_wrong, U, Y)
        assert not verdict.accepted, (wrong, verdict.line())


@pytest.mark.parametrize("name", ["sim.yaml", "dual_ur5.yaml", "bench/rig_differs.yaml"])
@pytest.mark.parametrize("plus_first", [False, True])
def test_the_default_exploration_motions_stay_inside_the_limits(name, plus_first):
    """Every pose the default exploration passes through, from the start pose, in either order (± per axis, or
    the +e_i first as the simulator's check makes them), is inside the workspace boxes and the gripper distance."""
    from pathlib import Path

    from rodservo.config import load_config
    from rodservo.controller.control.limits import CommandLimiter
    from rodservo.controller.control.servo import Explore

    root = Path(__file__).resolve().parents[1]
    cfg = load_config(str(root / name) if "/" in name else name)
    sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
    ex = Explore(sat, 1.0 / cfg.loop.rate_hz, cfg.estimator.exploration.step_s, cfg.estimator.exploration.settle_cycles,
                 plus_first=plus_first)
    assert cfg.estimator.exploration.step_s == 0.2 and len(ex.plan) == 2 * sat.size
    limiter = CommandLimiter(cfg)
    r = home_pose(cfg)
    for d in ex.plan:
        for f in np.linspace(0.0, 1.0, 11)[1:]:
            assert limiter.pose_violation(r + f * d * sat) == "", (name, d)
        r = r + d * sat
    assert np.allclose(r, home_pose(cfg))  # back at the start pose
