"""How well a feature model lets the servo see every pose direction (why the default DAE is whitened).

For random reachable target poses of the default dual-arm simulation, the true Jacobians are
taken by central differences in the simulator (`rodservo.experiments.jacobian.centerline_pairs`;
each pose reached continuously from the start, as the rod would be; steps of ±`--h`
saturation-seconds per axis):

* J_c = ∂c̄/∂r̃ (2N × 6, pixels per saturation-second): how far each pose direction moves the
  centerline; its singular values are the same for every model.
* J = ∂s/∂r̃ (p × 6): what the controller sees through the model (eq. 8). Reported: cond(J), and
  cond(J R⁻¹) with J_c = Q R — the encoder's condition number on the tangent space of the shape
  manifold, i.e. how unevenly the features resolve equal-pixel shape changes (1 = evenly; PCA
  p = 6 ≈ 3). A large value means a pose direction whose shape change the features barely see:
  the feature error can be near zero while T3 is not.
* the relative change of J between the target and a pose 0.1 saturation-s away (smoothness).

    python bench/feature_conditioning.py [--poses 12] [MODEL ...]

MODEL is a model file or kind:p for a packaged one (default: dae:6 pca:6 dae:4); with p < 6 the
condition numbers are over the p directions the features can see.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "src"), str(ROOT)]

from rodservo.config.schema import Config  # noqa: E402
from rodservo.experiments.jacobian import centerline_pairs  # noqa: E402
from rodservo.models import load_feature_map, packaged_model_path  # noqa: E402
from rodservo.session import sim_camera_model  # noqa: E402
from rodservo.sim.sampling import path_poses, random_reachable_pose, rod_at_pose  # noqa: E402
from rodservo.sim.world import SimWorld  # noqa: E402


def load(spec: str):
    if ":" in spec and not Path(spec).exists():
        kind, p = spec.split(":")
        return load_feature_map(packaged_model_path(kind, int(p)))
    return load_feature_map(spec)


def cond(m: np.ndarray) -> float:
    s = np.linalg.svd(m, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="*", default=["dae:6", "pca:6", "dae:4"])
    ap.add_argument("--poses", type=int, default=12)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--h", type=float, default=0.02, help="difference step [saturation-seconds]")
    args = ap.parse_args()

    cfg = Config()
    cam = sim_camera_model(cfg)
    sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
    n = cfg.perception.n_points
    models = {m: load(m) for m in args.models}
    rng = np.random.default_rng(args.seed)
    rows = {m: [] for m in models}
    svc_all = []
    for _ in range(args.poses):
        goal = random_reachable_pose(cfg, rng)
        world = SimWorld(cfg)
        rod_at_pose(cfg, goal, world)
        p0 = centerline_pairs(world, cam, goal, sat, n, args.h)
        step = rng.normal(size=6)
        step = step / np.linalg.norm(step) * 0.1 * sat
        for r in path_poses(goal, goal + step, sat, step_s=0.025)[1:]:  # move there continuously
            world.rod_points(r)
        p1 = centerline_pairs(world, cam, goal + step, sat, n, args.h)
        Jc = np.stack([(a - b).ravel() / (2 * args.h) for a, b in p0], axis=1)
        svc_all.append(np.linalg.svd(Jc, compute_uv=False))
        _, R = np.linalg.qr(Jc)
        for m, fm in models.items():
            J0 = np.stack([(fm.encode(a) - fm.encode(b)) / (2 * args.h) for a, b in p0], axis=1)
            J1 = np.stack([(fm.encode(a) - fm.encode(b)) / (2 * args.h) for a, b in p1], axis=1)
            rows[m].append((cond(J0), cond(J0 @ np.linalg.inv(R)), np.linalg.norm(J1 - J0) / np.linalg.norm(J0)))
    sv = np.median(svc_all, axis=0)
    print(f"{args.poses} target poses (seed {args.seed}); centerline Jacobian J_c singular values, median "
          f"[px per saturation-s]: " + ", ".join(f"{x:.1f}" for x in sv))
    print(f"{'model':>28} {'p':>2} | {'cond(J) med':>11} {'max':>8} | {'tangent cond med':>16} {'max':>8} | "
          f"{'ΔJ/J over 0.1 sat-s med':>23} {'max':>6}")
    for m, fm in models.items():
        v = np.array(rows[m])
        print(f"{m:>28} {fm.p:>2} | {np.median(v[:, 0]):>11.1f} {v[:, 0].max():>8.1f} | {np.median(v[:, 1]):>16.1f} "
              f"{v[:, 1].max():>8.1f} | {np.median(v[:, 2]):>23.3f} {v[:, 2].max():>6.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
