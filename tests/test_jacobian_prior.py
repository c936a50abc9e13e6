"""The Jacobian prior (J_0 from the feature model's data): accuracy, branches, coverage, storage."""
from __future__ import annotations

import numpy as np
import pytest

from rodservo.controller.control.jacobian_prior import JacobianPrior
from rodservo.controller.features import PCAFeatures
from rodservo.errors import InputError
from rodservo.learning.prior import fit_jacobian_prior
from rodservo.models import (
    add_jacobian_prior,
    load_feature_map,
    load_jacobian_prior,
    packaged_model_path,
    save_feature_map,
)

N = 10  # centerline points of the synthetic rod
SAT = np.array([0.01, 0.02, 0.1])  # robot units per second at full speed; J is per scaled unit


def shape(r: np.ndarray, branch: float = 1.0) -> np.ndarray:
    """A smooth synthetic 'rod' (N, 2) as a function of the poses r (3,): an arc whose sag, tilt and
    position follow r nonlinearly; `branch` −1 is the same arc bent the other way."""
    x = r / SAT  # the map is smooth in scaled units
    t = np.linspace(0.0, 1.0, N)
    sag = branch * (40.0 + 3.0 * x[0] + 0.4 * x[1] ** 2)
    u = 100.0 + 200.0 * t + 2.0 * x[1] + 0.5 * x[0] * x[2]
    v = 200.0 + sag * np.sin(np.pi * t) + 4.0 * x[2] * t + 0.3 * x[0] ** 2
    return np.stack([u, v], axis=1)


def shape_jacobian(r: np.ndarray, branch: float = 1.0, h: float = 1e-5) -> np.ndarray:
    """∂c̄/∂r̃ (2N × 3) by central differences in scaled units."""
    cols = []
    for j in range(3):
        d = np.zeros(3)
        d[j] = h * SAT[j]
        cols.append((shape(r + d, branch) - shape(r - d, branch)).ravel() / (2 * h))
    return np.array(cols).T


def dataset(n: int, rng, branches=(1.0,)):
    poses, cs = [], []
    for _ in range(n):
        r = rng.uniform(-4.0, 4.0, 3) * SAT
        b = branches[rng.integers(len(branches))]
        poses.append(r)
        cs.append(shape(r, b))
    return np.array(cs), np.array(poses)


@pytest.fixture(scope="module")
def two_branch():
    rng = np.random.default_rng(0)
    c, r = dataset(3000, rng, branches=(1.0, -1.0))
    fm = PCAFeatures.fit(c, 6)
    return c, r, fm, fit_jacobian_prior(c, r, fm, SAT, n_modes=12)


def test_prior_recovers_the_jacobian_of_a_known_map_on_each_branch(two_branch):
    _, _, fm, prior = two_branch
    for branch in (1.0, -1.0):
        for r in (np.zeros(3), np.array([1.5, -2.0, 0.5]) * SAT):
            c = shape(r, branch)
            J, sup = prior.jacobian(r, fm.encode(c), c)
            assert sup.covered, sup.line()
            J_true = fm.components @ shape_jacobian(r, branch)  # PCA is linear: J = V ∂c̄/∂r̃
            assert np.linalg.norm(J - J_true) / np.linalg.norm(J_true) < 2e-3
            # units: the servo's own saturation rescales J per axis
            J2, _ = prior.jacobian(r, fm.encode(c), c, saturation=2 * SAT)
            np.testing.assert_allclose(J2, 2 * J, rtol=1e-9)


def test_pose_space_neighbours_alone_would_mix_the_branches(two_branch):
    """Without the feature term the neighbours come from both branches and the fit says so."""
    _, _, fm, prior = two_branch
    mixed = JacobianPrior.from_state(prior.state(), fm.encode_batch, shape_weight=0.0)
    c = shape(np.zeros(3), -1.0)
    J, sup = mixed.jacobian(np.zeros(3), fm.encode(c), c)
    assert J is None and not sup.covered
    assert sup.fit_px > mixed.max_fit_px or sup.offset_px > mixed.max_offset_px


def test_a_branch_missing_from_the_data_is_not_covered():
    rng = np.random.default_rng(1)
    c, r = dataset(1500, rng, branches=(1.0,))
    fm = PCAFeatures.fit(np.concatenate([c, [shape(np.zeros(3), -1.0)]]), 6)
    prior = fit_jacobian_prior(c, r, fm, SAT, n_modes=12)
    c_other = shape(np.zeros(3), -1.0)
    J, sup = prior.jacobian(np.zeros(3), fm.encode(c_other), c_other)
    # its neighbours in (pose, shape) lie far from this pose, or the data's shape here is the other one
    assert J is None and sup.offset_px > 20
    assert ("another branch" in sup.reason or "outside the data" in sup.reason)
    assert sup.score < 1 and "not covered" in sup.line()
    # the same pose on the data's branch is covered
    c_same = shape(np.zeros(3), 1.0)
    assert prior.jacobian(np.zeros(3), fm.encode(c_same), c_same)[1].covered


def test_a_pose_outside_the_data_is_not_covered(two_branch):
    _, _, fm, prior = two_branch
    r = np.array([5.0, 0.0, 0.0]) * SAT  # the data spans ±4 scaled units: every neighbour lies to one side
    c = shape(r)
    J, sup = prior.jacobian(r, fm.encode(c), c)
    assert J is None and "outside the data" in sup.reason and sup.outside > prior.max_outside
    r = np.array([12.0, 0.0, 0.0]) * SAT  # far out the local fit no longer holds either
    c = shape(r)
    J, sup = prior.jacobian(r, fm.encode(c), c)
    assert J is None and sup.fit_px > prior.max_fit_px


def test_distance_says_how_far_a_shape_is_from_the_data(two_branch):
    c, r, fm, prior = two_branch
    # a data shape: zero up to the int16 storage (~1e-5 of each feature's range)
    assert prior.distance(fm.encode(c[0])) < 1e-2 and prior.seen(fm.encode(c[0]))
    assert prior.shape_distance_px(c[0]) < 0.05
    far = shape(np.array([30.0, 0.0, 0.0]) * SAT)
    assert prior.distance(fm.encode(far)) > prior.distance_limit and not prior.seen(fm.encode(far))
    assert prior.shape_distance_px(far) > 20.0
    with pytest.raises(ValueError, match="size 6"):
        prior.distance(np.zeros(3))


def test_state_is_plain_small_and_round_trips(two_branch):
    c, r, fm, prior = two_branch
    st = prior.state()
    assert st["poses"]["q"].dtype == np.int16 and st["modes"]["q"].dtype == np.int16
    back = JacobianPrior.from_state(st, fm.encode_batch)
    c0 = shape(np.zeros(3))
    J1, _ = prior.jacobian(np.zeros(3), fm.encode(c0), c0)
    J2, _ = back.jacobian(np.zeros(3), fm.encode(c0), c0)
    np.testing.assert_allclose(J2, J1, atol=1e-3 * np.abs(J1).max())
    assert back.distance_limit == prior.distance_limit and back.neighbours == prior.neighbours
    with pytest.raises(ValueError, match="not a Jacobian prior"):
        JacobianPrior.from_state({"format": "x"})


def test_model_file_carries_its_prior_and_refuses_another_model(tmp_path, two_branch):
    import torch

    c, r, fm, prior = two_branch
    path = tmp_path / "m.pt"
    save_feature_map(fm, path)
    assert load_jacobian_prior(path) is None  # a model without a prior: explore
    before = torch.load(str(path), weights_only=True)
    add_jacobian_prior(path, prior)
    after = torch.load(str(path), weights_only=True)
    assert set(after) == set(before) | {"jacobian_prior"}
    for key, value in before["state"].items():  # the weights stay bit-identical
        assert torch.equal(after["state"][key], value) and after["state"][key].dtype == value.dtype
    assert after["meta"] == before["meta"]
    loaded = load_jacobian_prior(path)
    c0 = shape(np.zeros(3))
    J = prior.jacobian(np.zeros(3), fm.encode(c0), c0)[0]
    np.testing.assert_allclose(loaded.jacobian(np.zeros(3), fm.encode(c0), c0)[0], J, atol=1e-3 * np.abs(J).max())
    other = PCAFeatures.fit(c[::-1][:500] + 5.0, 6)
    with pytest.raises(InputError, match="another feature model"):
        load_jacobian_prior(path, other)
    save_feature_map(fm, tmp_path / "n.pt", jacobian_prior=prior)
    assert load_jacobian_prior(tmp_path / "n.pt", min_support=2.0).min_support == 2.0
    with pytest.raises(InputError, match="not found"):
        load_jacobian_prior(tmp_path / "missing.pt")


def test_fit_refuses_bad_data(two_branch):
    c, r, fm, _ = two_branch
    with pytest.raises(InputError, match="same M"):
        fit_jacobian_prior(c, r[:-1], fm, SAT)
    with pytest.raises(InputError, match="at least"):
        fit_jacobian_prior(c[:10], r[:10], fm, SAT)
    with pytest.raises(InputError, match="saturation"):
        fit_jacobian_prior(c, r, fm, np.ones(4))


def test_packaged_dae_prior_matches_the_simulators_true_jacobian():
    """The shipped model's prior against the simulator (real rod solver, real DAE) at the home pose and at
    a random reachable pose: covered and within 5 % (exploration's J_0 there: ~8-15 %)."""
    from rodservo.config.schema import Config
    from rodservo.experiments.jacobian import true_jacobian
    from rodservo.session import home_pose, sim_camera_model
    from rodservo.sim.camera import true_centerline_px
    from rodservo.sim.sampling import random_reachable_pose, rod_at_pose
    from rodservo.sim.world import SimWorld

    cfg = Config()
    cfg.camera.sim.preset = "ideal"  # the camera the packaged model was trained with
    path = packaged_model_path("dae", 6)
    fm = load_feature_map(path)
    prior = load_jacobian_prior(path, fm)
    assert prior is not None and prior.meta["data_hash"] == fm.meta["data_hash"]
    cam = sim_camera_model(cfg)
    sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
    for r in (home_pose(cfg), random_reachable_pose(cfg, np.random.default_rng(5))):
        world = SimWorld(cfg)
        points = rod_at_pose(cfg, r, world)
        c = true_centerline_px(cam, points, cfg.perception.n_points)
        J, sup = prior.jacobian(r, fm.encode(c), c, saturation=sat)
        assert sup.covered, sup.line()
        J_true = true_jacobian(world, cam, fm, r, sat, cfg.perception.n_points)
        assert np.linalg.norm(J - J_true) / np.linalg.norm(J_true) < 0.05


def test_train_command_stores_a_prior_and_prior_only_keeps_the_weights(tmp_path):
    import torch

    from rodservo.cli import main
    from rodservo.config.schema import Config
    from rodservo.learning.collect import collect_to_folder

    data = tmp_path / "data"
    collect_to_folder(Config(), data, 400, chunk_size=200, show_progress=False)
    out = tmp_path / "p.pt"
    assert main(["train", "--data", str(data), "--features", "pca", "--k", "6", "--out", str(out)]) == 0
    prior = load_jacobian_prior(out)
    assert prior is not None and len(prior) == 400 and prior.meta["samples"] == 400
    bare = tmp_path / "bare.pt"
    assert main(["train", "--data", str(data), "--features", "pca", "--k", "6", "--no-prior", "--out", str(bare)]) == 0
    assert load_jacobian_prior(bare) is None
    with_prior = tmp_path / "with.pt"
    assert main(["train", "--data", str(data), "--prior-only", str(bare), "--out", str(with_prior)]) == 0
    a, b = torch.load(str(bare), weights_only=True), torch.load(str(with_prior), weights_only=True)
    assert all(torch.equal(a["state"][k], b["state"][k]) for k in a["state"]) and "jacobian_prior" in b
    assert main(["train", "--data", str(data), "--prior-only", str(tmp_path / "none.pt"), "--out", str(out)]) == 2


def test_never_seen_is_measured_between_stretches_of_the_walk_not_between_neighbouring_samples():
    """Issue 30, item 1: a collection on the arms records a sample every 0.1 s of motion, so each sample's
    nearest other sample is the next one along the walk; a limit from those distances measured the sampling,
    and every target off the walk's own path was 'never seen' (the PCA models of the first day). Measured
    against other stretches of the walk, a shape between two passes of it is seen, and a far one is not."""
    rng = np.random.default_rng(4)
    steps, x, goal = [], np.zeros(3), rng.uniform(-4, 4, 3)
    while len(steps) < 3000:  # a random-waypoint walk at full speed, 0.1 scaled units (0.1 s) a sample
        if np.max(np.abs(goal - x)) < 0.1:
            goal = rng.uniform(-4, 4, 3)
        d = goal - x
        x = x + d * min(1.0, 0.1 / np.max(np.abs(d)))
        steps.append(x.copy())
    r = np.array(steps) * SAT
    c = np.array([shape(p) for p in r])
    fm = PCAFeatures.fit(c, 6)
    prior = fit_jacobian_prior(c, r, fm, SAT, n_modes=12)
    assert prior.walk_window() == 30  # 3 s of full-speed motion at 0.1 s a sample
    dense = JacobianPrior(prior.r * SAT, SAT, prior.z, prior.basis, prior.mean, prior.s)
    sn = dense.s / dense.s_scale
    next_sample = np.median(np.linalg.norm(np.diff(sn, axis=0), axis=1))
    assert dense.distance_limit > 5 * next_sample  # not the sampling density
    # poses off the walk's path (uniform in its box): their shapes are seen as long as the walk covers them
    probes = rng.uniform(-3.5, 3.5, (200, 3)) * SAT
    seen = np.mean([prior.seen(fm.encode(shape(p))) for p in probes])
    assert seen > 0.9, seen
    far = shape(np.array([30.0, 0.0, 0.0]) * SAT)
    assert not prior.seen(fm.encode(far))
