"""J_0 from data against J_0 from exploration, both against the simulator's true Jacobian.

At the home pose and `--poses` seeded random reachable poses (each reached continuously from
home, on the branch the rod takes getting there), plus `--down` poses on the other branch
(the rod buckled the other way from the start), it compares with the true J (central
differences in the simulator, `rodservo.experiments.jacobian.true_jacobian`, saturation-scaled
units) the relative error ‖Ĵ₀ − J‖_F / ‖J‖_F of

* the model's Jacobian prior (`JacobianPrior.jacobian` at the observed pose, features and
  centerline): the centerline from the simulator's truth, and from a rendered frame through
  the image pipeline;
* the servo's exploration J_0: the same ± motions as `ShapeServo` (± `estimator.exploration.step_s`
  saturation-seconds per axis, one cycle per 1/rate_hz at full speed), least squares
  (`initial_jacobian`), measured through the true centerlines and through rendered frames +
  the image pipeline (one frame per cycle, as the loop sees them).

It prints the median, p90 and max of each, how many poses the prior covers, and the prior's
lookup time (median, p99 over `--repeat` lookups per pose). With `--data` (the model's
dataset folder) it also checks the coverage verdict where the data does not reach: a prior
refitted without the samples whose left gripper lies beyond `--withhold-x` m, asked at the
poses there; and a prior refitted on one branch only, asked on the other.

    python bench/jacobian_prior.py [--model dae:6] [--poses 50] [--seed 1] [--down 10] [--data data/sim40k]
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "src"), str(ROOT)]

from rodservo.config.schema import Config  # noqa: E402
from rodservo.controller.control.estimators import initial_jacobian  # noqa: E402
from rodservo.experiments.jacobian import true_jacobian  # noqa: E402
from rodservo.models import load_feature_map, load_jacobian_prior, packaged_model_path  # noqa: E402
from rodservo.session import home_pose, sim_camera_model  # noqa: E402
from rodservo.sim.camera import render_scene, true_centerline_px  # noqa: E402
from rodservo.sim.sampling import random_reachable_pose, rod_at_pose  # noqa: E402
from rodservo.sim.world import SimWorld  # noqa: E402


def model_path(spec: str) -> Path:
    if ":" in spec and not Path(spec).exists():
        kind, p = spec.split(":")
        return packaged_model_path(kind, int(p))
    return Path(spec)


class Eye:
    """The observation of the rod at a pose: the true centerline, or a rendered frame through the image
    pipeline (warm-started frame to frame, as in the loop)."""

    def __init__(self, cfg: Config, camera, images: bool, rng: np.random.Generator):
        from rodservo.controller.perception.image_pipeline import CenterlineExtractor

        self.cfg, self.camera, self.rng = cfg, camera, rng
        self.extractor = CenterlineExtractor(cfg.perception, cfg.camera.width, cfg.camera.height) if images else None

    def see(self, world: SimWorld, r: np.ndarray, points: np.ndarray) -> np.ndarray:
        if self.extractor is None:
            return true_centerline_px(self.camera, points, self.cfg.perception.n_points)
        image = render_scene(self.camera, self.cfg.camera.sim, points, world.marker_grippers(r), rng=self.rng)
        res = self.extractor.extract(image)
        if not res.valid:
            raise RuntimeError(f"image pipeline: {res.reason}")
        return np.asarray(res.points, dtype=float)


def exploration_j0(cfg: Config, world: SimWorld, eye: Eye, fm, r0: np.ndarray, sat: np.ndarray) -> np.ndarray:
    """The servo's exploration from r0: per axis +d then −d (d = step_s saturation-seconds), at full
    speed one cycle at a time, settle, measure; J_0 by least squares. The world ends back at r0."""
    ex = cfg.estimator.exploration
    dt = 1.0 / cfg.loop.rate_hz
    n_move = max(1, int(round(ex.step_s / dt)))
    r = np.asarray(r0, dtype=float).copy()
    points = world.rod_points(r)
    c = None
    for _ in range(ex.settle_cycles + 1):
        c = eye.see(world, r, points)
    s = fm.encode(c)
    U, Y = [], []
    for axis in range(len(r)):
        for sign in (1.0, -1.0):
            d = np.zeros(len(r))
            d[axis] = sign * ex.step_s * sat[axis]
            start, s_start = r.copy(), s
            for j in range(1, n_move + 1):
                r = start + d * (j / n_move)
                points = world.rod_points(r)
                eye.see(world, r, points) if eye.extractor is not None else None
            for _ in range(ex.settle_cycles + 1):
                c = eye.see(world, r, points)
            s = fm.encode(c)
            U.append((r - start) / sat)
            Y.append(s - s_start)
    return initial_jacobian(np.array(U), np.array(Y))


def s_on_pose_fit(prior, r: np.ndarray, s: np.ndarray, shape_weight: float, k: int = 60) -> np.ndarray:
    """Candidate: a linear least-squares fit of the features on the scaled poses over the k nearest samples
    (in pose, or in (pose, features) with `shape_weight`); J = its slope."""
    r_s = r / prior.saturation
    d2 = np.sum((prior.r - r_s) ** 2, axis=1) + shape_weight ** 2 * np.sum(((prior.s - s) / prior.s_scale) ** 2, axis=1)
    idx = np.argpartition(d2, k - 1)[:k]
    X = np.concatenate([np.ones((k, 1)), prior.r[idx] - r_s], axis=1)
    return np.linalg.lstsq(X, prior.s[idx], rcond=None)[0][1:].T


CANDIDATES = {
    "cand_s_pose": "linear fit of s on r̃, pose neighbours",
    "cand_s_joint": "linear fit of s on r̃, (pose, s) neighbours",
    "cand_chain_pose": "chain rule, pose neighbours only",
    "cand_chain_observed": "chain rule at the observed centerline",
    "prior": "chosen: chain rule at the fitted shape",
}


def rel(J, J_true) -> float:
    return float(np.linalg.norm(J - J_true) / np.linalg.norm(J_true))


def stats(v) -> str:
    v = np.asarray([x for x in v if np.isfinite(x)])
    if not len(v):
        return "        -        -        -"
    return f"{np.median(v):>9.4f} {np.percentile(v, 90):>8.4f} {v.max():>8.4f}"


def poses_and_worlds(cfg: Config, n: int, n_down: int, seed: int):
    """[(label, pose, branch config)]: home + n random poses on the start branch, n_down on the other."""
    rng = np.random.default_rng(seed)
    home = home_pose(cfg)
    up = [home] + [random_reachable_pose(cfg, rng) for _ in range(n)]
    other = "down" if cfg.rod.buckle == "up" else "up"
    cfg_o = dataclasses.replace(cfg, rod=dataclasses.replace(cfg.rod, buckle=other))
    down = [home] + [random_reachable_pose(cfg, rng) for _ in range(max(0, n_down - 1))] if n_down else []
    return [("start branch", r, cfg) for r in up] + [("other branch", r, cfg_o) for r in down]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default="dae:6", help="model file or kind:p of a packaged one (default dae:6)")
    ap.add_argument("--poses", type=int, default=50, help="random reachable poses besides home (default 50)")
    ap.add_argument("--down", type=int, default=10, help="poses on the other branch (default 10)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--repeat", type=int, default=20, help="lookups per pose for the timing (default 20)")
    ap.add_argument("--no-images", action="store_true", help="skip the rendered-image rows")
    ap.add_argument("--data", help="the model's dataset folder: also check the coverage verdict outside the data")
    ap.add_argument("--withhold-x", type=float, default=0.37,
                    help="with --data: refit without the samples whose left gripper x exceeds this [m]")
    args = ap.parse_args()

    from rodservo.learning.collect import limit_blas_threads

    limit_blas_threads(1)  # the loop's process does its numpy on one core as well (2-core lab PC)
    cfg = Config()
    cam = sim_camera_model(cfg)
    sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
    n = cfg.perception.n_points
    path = model_path(args.model)
    fm = load_feature_map(path)
    prior = load_jacobian_prior(path, fm)
    if prior is None:
        print(f"{path}: the model file holds no Jacobian prior (rodservo train --prior-only {path} --data D --out F)")
        return 2
    if not np.allclose(prior.saturation, sat):
        print(f"{path}: its prior was fitted with saturation {prior.saturation.tolist()}, "
              f"the bench uses {sat.tolist()}")
        return 2
    pose_only = type(prior).from_state(prior.state(), fm.encode_batch, shape_weight=0.0)  # candidate
    rng = np.random.default_rng([args.seed, 9])
    cases = poses_and_worlds(cfg, args.poses, args.down, args.seed)
    rows = []  # per pose: label, err prior truth, err prior image, err explore truth, err explore image, support
    lookups = []
    t_start = time.perf_counter()
    for label, r0, cfg_b in cases:
        world = SimWorld(cfg_b)
        world.reset()
        points = rod_at_pose(cfg_b, r0, world)
        J_true = true_jacobian(world, cam, fm, r0, sat, n)
        c_true = true_centerline_px(cam, points, n)
        s_true = fm.encode(c_true)
        J_p, sup = prior.jacobian(r0, s_true, c_true, saturation=sat)
        for _ in range(args.repeat):
            t = time.perf_counter()
            prior.jacobian(r0, s_true, c_true, saturation=sat)
            lookups.append(time.perf_counter() - t)
        row = {"label": label, "prior": rel(J_p, J_true) if J_p is not None else np.nan, "support": sup,
               "explore": rel(exploration_j0(cfg_b, world, Eye(cfg, cam, False, rng), fm, r0, sat), J_true),
               "cand_s_pose": rel(s_on_pose_fit(prior, r0, s_true, 0.0), J_true),
               "cand_s_joint": rel(s_on_pose_fit(prior, r0, s_true, prior.shape_weight), J_true)}
        J_c, _ = pose_only.jacobian(r0, s_true, c_true)
        row["cand_chain_pose"] = rel(J_c, J_true) if J_c is not None else np.nan
        if not args.no_images:
            eye = Eye(cfg, cam, True, rng)
            try:
                c_img = None
                for _ in range(3):
                    c_img = eye.see(world, r0, world.rod_points(r0))
                J_pi, sup_i = prior.jacobian(r0, fm.encode(c_img), c_img, saturation=sat)
                row["prior_image"] = rel(J_pi, J_true) if J_pi is not None else np.nan
                local = prior.local_shape(r0, fm.encode(c_img))
                row["cand_chain_observed"] = rel(prior.chain(c_img, local.jacobian), J_true)
                row["support_image"] = sup_i
                row["explore_image"] = rel(exploration_j0(cfg_b, world, eye, fm, r0, sat), J_true)
            except RuntimeError as exc:  # an invalid frame: no image figures at this pose
                row["prior_image"] = row["explore_image"] = np.nan
                row["image_note"] = str(exc)
        rows.append(row)
    seconds = time.perf_counter() - t_start

    print(f"model {path.name}: prior of {len(prior)} samples ({prior.meta.get('n_modes')} shape modes, data "
          f"{prior.meta.get('data_hash')}); {len(cases)} poses (seed {args.seed}): home + {args.poses} random "
          "reachable "
          f"on the start branch, {args.down} on the other; true J by central differences (h = 0.01 s)")
    print(f"‖Ĵ₀ − J‖_F / ‖J‖_F{'':22} {'median':>9} {'p90':>8} {'max':>8}   covered / poses")
    for label in ("start branch", "other branch", "all"):
        sel = [r for r in rows if label == "all" or r["label"] == label]
        if not sel:
            continue
        print(f"  [{label}]")
        cov = sum(r["support"].covered for r in sel)
        print(f"    {'prior, true centerline':<36} {stats([r['prior'] for r in sel])}   {cov}/{len(sel)}")
        if not args.no_images:
            cov_i = sum(r["support_image"].covered for r in sel if "support_image" in r)
            n_i = sum("support_image" in r for r in sel)
            print(f"    {'prior, image pipeline':<36} {stats([r['prior_image'] for r in sel])}   {cov_i}/{n_i}")
        print(f"    {'exploration, true centerlines':<36} {stats([r['explore'] for r in sel])}")
        if not args.no_images:
            print(f"    {'exploration, image pipeline':<36} {stats([r['explore_image'] for r in sel])}")
    print("candidates (all poses; uncovered ones left out; the chain rule at the observed centerline through "
          "rendered images):")
    for key, name in CANDIDATES.items():
        if rows and key in rows[0] or any(key in r for r in rows):
            v = [r.get(key, np.nan) for r in rows]
            print(f"    {name:<44} {stats(v)}   {int(np.sum(np.isfinite(v)))}/{len(v)} poses")
    lk = np.array(lookups) * 1e3
    print(f"prior lookup: median {np.median(lk):.2f} ms, p99 {np.percentile(lk, 99):.2f} ms, max {lk.max():.2f} ms "
          f"over {len(lk)} lookups (budget: one 33 ms cycle, once at servo start); bench {seconds:.0f} s")
    worst = sorted(range(len(rows)), key=lambda i: -np.nan_to_num(rows[i]["prior"], nan=-1))[:3]
    for i in worst:
        print(f"  worst prior (true centerline) at pose {i} ({rows[i]['label']}): error {rows[i]['prior']:.3f}, "
              f"exploration {rows[i]['explore']:.3f}; {rows[i]['support'].line()}")
    for i, r in enumerate(rows):
        if not r["support"].covered or ("support_image" in r and not r["support_image"].covered):
            which = r["support"] if not r["support"].covered else r["support_image"]
            print(f"  not covered at pose {i} ({r['label']}{'' if not r['support'].covered else ', image'}): "
                  f"{which.line()}")
        if "image_note" in r:
            print(f"  pose {i}: no image figures ({r['image_note']})")
    if args.data:
        coverage_checks(args, cfg, fm, cam, sat, cases)
    return 0


def coverage_checks(args, cfg, fm, cam, sat, cases) -> None:
    """The verdict where the data does not reach: a withheld region of poses, and a withheld branch."""
    from rodservo.learning.dataset import load_dataset
    from rodservo.learning.prior import fit_jacobian_prior

    ds = load_dataset(args.data)
    n = cfg.perception.n_points

    def observe(r0, cfg_b):
        world = SimWorld(cfg_b)
        world.reset()
        points = rod_at_pose(cfg_b, r0, world)
        c = true_centerline_px(cam, points, n)
        return world, c, fm.encode(c)

    keep = ds.poses[:, 0] <= args.withhold_x
    part = fit_jacobian_prior(ds.centerlines[keep], ds.poses[keep], fm, sat)
    beyond = [(r0, cfg_b) for label, r0, cfg_b in cases if label == "start branch" and r0[0] > args.withhold_x]
    print(f"coverage, withheld region: prior refitted on the {keep.sum()} samples with left x ≤ {args.withhold_x} m, "
          f"asked at the {len(beyond)} poses beyond it")
    print(f"  {'beyond [m]':>10} {'verdict':>12} {'outside':>8} {'fit px':>7} {'offset px':>9} {'error':>7}")
    for r0, cfg_b in sorted(beyond, key=lambda x: x[0][0]):
        world, c, s = observe(r0, cfg_b)
        J, sup = part.jacobian(r0, s, c, saturation=sat)
        err = rel(J, true_jacobian(world, cam, fm, r0, sat, n)) if J is not None else float("nan")
        verdict = "covered" if sup.covered else "NOT covered"
        print(f"  {r0[0] - args.withhold_x:>10.3f} {verdict:>12} {sup.outside:>8.2f} "
              f"{sup.fit_px:>7.2f} {sup.offset_px:>9.2f} {err:>7.3f}")
    # one branch only: the sign of the middle point's offset from the chord between the ends
    c = ds.centerlines.astype(float)
    a, b, m = c[:, 0], c[:, -1], c[:, n // 2]
    chord = b - a
    side = np.sign((m - a)[:, 0] * chord[:, 1] - (m - a)[:, 1] * chord[:, 0])
    others = [(r0, cfg_b) for label, r0, cfg_b in cases if label == "other branch"]
    if not others:
        return
    _, c0, _ = observe(*others[0])
    s0 = np.sign((c0[n // 2] - c0[0])[0] * (c0[-1] - c0[0])[1] - (c0[n // 2] - c0[0])[1] * (c0[-1] - c0[0])[0])
    keep = side != s0
    one = fit_jacobian_prior(ds.centerlines[keep], ds.poses[keep], fm, sat)
    verdicts = []
    for r0, cfg_b in others:
        _, c, s = observe(r0, cfg_b)
        verdicts.append(one.jacobian(r0, s, c, saturation=sat)[1])
    print(f"coverage, withheld branch: prior refitted on the {keep.sum()} samples buckled the other way, asked at the "
          f"{len(others)} other-branch poses: {sum(not v.covered for v in verdicts)}/{len(others)} not covered; "
          f"offset px median {np.median([v.offset_px for v in verdicts]):.1f}, "
          f"min {min(v.offset_px for v in verdicts):.1f}")
    for v in verdicts:
        if v.covered:
            print(f"  covered anyway: {v.line()}")


if __name__ == "__main__":
    raise SystemExit(main())
