"""What the simulator's J₀ costs the loop: the cycle that makes it (first frame) and the one that refits it.

J_sim (`rodservo.sim.shapes_from_sim.sim_jacobian`) is made inside one loop cycle while the arms are still:
at the first valid frame, and (only where the servo's first steps refused it) again after the 6 exploration
motions, with the camera refitted on their frames. This prints, per case, the median and p99 wall time of
that call over `--repeat` calls, and its ratio against the similarity map (the map before: no camera fit)
made in the same process:

* the similarity on the first frame (the baseline);
* the camera fitted to the first frame (tilt, k1: the default);
* the camera refitted on the first frame and 6 motions' frames;
* the camera fit alone (`rodservo.sim.view_fit.fit_view`), one frame and seven.

    python bench/sim_prior_cost.py [--config bench/rig_new_lab.yaml] [--model M.pt] [--repeat 20]

With no --model, the packaged DAE (the timing does not depend on the weights). Figures are timings: run it
on a quiet machine.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "src"), str(ROOT)]


def main() -> int:
    from rodservo.config import load_config
    from rodservo.session import home_pose, load_features, sim_camera_model
    from rodservo.sim.camera import true_centerline_px
    from rodservo.sim.shapes_from_sim import sim_jacobian
    from rodservo.sim.view_fit import fit_view
    from rodservo.sim.world import SimWorld

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "bench" / "rig_new_lab.yaml"))
    ap.add_argument("--model", default=None, help="feature model file (default: the packaged DAE p=6)")
    ap.add_argument("--repeat", type=int, default=20)
    args = ap.parse_args()
    from rodservo.learning.collect import limit_blas_threads

    limit_blas_threads(1)  # as the loop's process
    cfg = load_config(args.config)
    cfg.features.model = args.model
    if args.model is None:
        cfg.camera.driver = "sim"
    fm = load_features(cfg)
    sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
    home = home_pose(cfg)
    cam = sim_camera_model(cfg)
    world = SimWorld(cfg)
    world.reset()
    n = cfg.perception.n_points
    first = true_centerline_px(cam, world.rod_points(home), n)
    frames = []
    r = home.copy()
    for i in range(len(home)):
        r = r + 0.2 * sat * np.eye(len(home))[i]
        frames.append((r.copy(), true_centerline_px(cam, world.rod_points(r), n)))
    pts0 = SimWorld(cfg)
    pts0.reset()
    base = pts0.rod_points(home)
    seen = [(base, first)] + [(pts0.rod_points(p), c) for p, c in frames]
    cases = {
        "similarity, first frame (baseline)": lambda: sim_jacobian(cfg, home, first, fm.encode_batch, sat, terms=()),
        "camera fitted to the first frame": lambda: sim_jacobian(cfg, home, first, fm.encode_batch, sat),
        "camera refitted on 7 frames": lambda: sim_jacobian(cfg, home, first, fm.encode_batch, sat, frames=frames),
        "fit_view alone, 1 frame": lambda: fit_view(seen[:1], cfg.camera.width, cfg.camera.height),
        "fit_view alone, 7 frames": lambda: fit_view(seen, cfg.camera.width, cfg.camera.height),
    }
    out = {}
    for name, call in cases.items():
        call()  # warm
        t = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            call()
            t.append(time.perf_counter() - t0)
        out[name] = np.asarray(t) * 1000.0
    base_ms = float(np.median(out["similarity, first frame (baseline)"]))
    print(f"sim_prior_cost: {args.config}, {args.repeat} calls each (ms, wall)")
    print(f"{'case':40s} {'median':>8s} {'p99':>8s} {'÷ baseline':>11s}")
    for name, t in out.items():
        print(f"{name:40s} {np.median(t):8.1f} {np.percentile(t, 99):8.1f} {np.median(t) / base_ms:11.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
