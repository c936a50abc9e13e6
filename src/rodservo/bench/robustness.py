"""`rodservo bench robustness`: where control breaks, effect by effect, on a simulated webcam.

Every cell is the dual-arm simulator with the whole image chain (rendered frames → markers →
mask → SOM centerline → the packaged DAE) and one change from the ideal camera: the `webcam`
preset as a whole, each of its effects alone over a range, or a mismatch between the rig and
the feature model (which stays the one trained on the ideal rig: rod length and width, the camera
moved or turned after training, arm latency, command noise). For each cell and each of
`--targets` seeded random reachable target poses, each estimator servos from the home pose;
the target shape is recorded through the cell's robot driver, camera and pipeline (the paper's
V-D procedure, `rodservo.bench.control.run_one`: the arms move to the target pose, frames at rest
averaged, back home), so a constant perception bias cancels as it would on the real rig. The
cells of the group "physics" hold a MuJoCo rod (`robot.driver: mujoco`, the `mujoco` extra):
friction μ 0.1-0.8 on the soft cable, the stiffness from the stiff rod to the rubber hose, and
plasticity (a yield strain: MuJoCo 4), with the packaged model (made of the elastica's shapes).
Reported per cell (the `bench control` criterion: T3 ≤ 1.5 px held 0.5 s within 3× the
saturation bound): success per estimator, the median time ÷ bound, the median
final T3 (the loop's, and the true one: the simulator's centerline against the true target),
the perception validity rate (new frames with a valid, confident centerline), how many of those
valid centerlines lie more than 3 px (mean) from the simulator's true one (confidently wrong:
the goal is none) and the largest such error, and the frame → centerline p99. Prints a table
and the sweep's total of confidently wrong frames, writes a heat-map figure and JSON.
"""
from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np

from rodservo.commands.common import add_config_arguments, load_with_overrides, output_folder, parse_estimators

WEBCAM_AGE = 0.2  # frames of the webcam preset are 60-95 ms old when read; the ideal base allows 0.1 s (run())

# (group, label, {dotted key: value}); every cell starts from the ideal image rig
CELLS: list[tuple[str, str, dict]] = [
    ("preset", "ideal", {}),
    ("preset", "webcam", {"camera.sim.preset": "webcam", "camera.max_frame_age_s": WEBCAM_AGE}),
    ("effect", "latency 50 ms", {"camera.sim.latency_s": 0.05, "camera.max_frame_age_s": WEBCAM_AGE}),
    ("effect", "latency 100 ms", {"camera.sim.latency_s": 0.10, "camera.max_frame_age_s": 0.25}),
    ("effect", "exposure 20 ms + blur", {"camera.sim.exposure_s": 0.02, "camera.sim.motion_blur": True}),
    ("effect", "exposure 60 ms + blur", {"camera.sim.exposure_s": 0.06, "camera.sim.motion_blur": True,
                                         "camera.max_frame_age_s": 0.15}),
    ("effect", "tilt 1.5°", {"camera.sim.tilt": [0.026, -0.017]}),
    ("effect", "tilt 4°", {"camera.sim.tilt": [0.07, -0.045]}),
    ("effect", "distortion k1 -0.05", {"camera.sim.distortion": [-0.05, 0.02]}),
    ("effect", "distortion k1 -0.15", {"camera.sim.distortion": [-0.15, 0.06]}),
    ("effect", "vignetting 0.2", {"camera.sim.vignetting": 0.2}),
    ("effect", "vignetting 0.5", {"camera.sim.vignetting": 0.5}),
    ("effect", "gradient 25 %", {"camera.sim.light_gradient": 0.25}),
    ("effect", "gradient 50 %", {"camera.sim.light_gradient": 0.5}),
    ("effect", "gradient 80 %", {"camera.sim.light_gradient": 0.8}),
    ("effect", "shadows 0.35", {"camera.sim.shadow_strength": 0.35}),
    ("effect", "shadows 0.7", {"camera.sim.shadow_strength": 0.7}),
    ("effect", "grippers + arms", {"camera.sim.grippers": True}),
    ("effect", "noise (read 1.5, shot 0.05)", {"camera.sim.read_noise": 1.5, "camera.sim.shot_noise": 0.05}),
    ("effect", "noise (read 6, shot 0.3)", {"camera.sim.read_noise": 6.0, "camera.sim.shot_noise": 0.3}),
    ("effect", "MJPG q80", {"camera.sim.jpeg_quality": 80}),
    ("effect", "MJPG q30", {"camera.sim.jpeg_quality": 30}),
    ("effect", "exposure drift 4 %", {"camera.sim.exposure_drift": 0.04}),
    ("effect", "exposure drift 20 %", {"camera.sim.exposure_drift": 0.2}),
    ("effect", "table texture 3 %", {"camera.sim.texture": 0.03}),
    ("effect", "table texture 10 %", {"camera.sim.texture": 0.10}),
    ("effect", "rod sheen 0.3", {"camera.sim.rod_sheen": 0.3}),
    ("effect", "rod sheen 0.8", {"camera.sim.rod_sheen": 0.8}),
    ("mismatch", "rod length -20 %", {"rod.length": 0.40, "robot.gripper_distance": [0.22, 0.38],
                                      "robot.arms[0].start_pose": [0.38, 0.0, 0.0],
                                      "robot.arms[1].start_pose": [0.38, 0.0, 0.0]}),
    ("mismatch", "rod length -10 %", {"rod.length": 0.45, "robot.gripper_distance": [0.24, 0.43],
                                      "robot.arms[0].start_pose": [0.365, 0.0, 0.0],
                                      "robot.arms[1].start_pose": [0.365, 0.0, 0.0]}),
    ("mismatch", "rod length -5 %", {"rod.length": 0.475, "robot.gripper_distance": [0.245, 0.45],
                                     "robot.arms[0].start_pose": [0.36, 0.0, 0.0],
                                     "robot.arms[1].start_pose": [0.36, 0.0, 0.0]}),
    ("mismatch", "rod length +5 %", {"rod.length": 0.525, "robot.gripper_distance": [0.26, 0.47]}),
    ("mismatch", "rod length +10 %", {"rod.length": 0.55, "robot.gripper_distance": [0.27, 0.47]}),
    ("mismatch", "rod length +20 %", {"rod.length": 0.60, "robot.gripper_distance": [0.30, 0.47]}),
    ("mismatch", "rod width 5 px", {"camera.sim.rod_width_px": 5.0}),
    ("mismatch", "rod width 12 px", {"camera.sim.rod_width_px": 12.0}),
    ("mismatch", "camera moved 1 cm", {"camera.sim.center": [0.01, 0.05]}),
    ("mismatch", "camera moved 3 cm", {"camera.sim.center": [0.03, 0.05]}),
    ("mismatch", "camera turned 2°", {"camera.sim.yaw": 0.035}),
    ("mismatch", "camera turned 5°", {"camera.sim.yaw": 0.087}),
    ("mismatch", "arm latency 50 ms", {"robot.sim.latency_s": 0.05}),
    ("mismatch", "arm latency 100 ms", {"robot.sim.latency_s": 0.10}),
    ("mismatch", "command noise 5 %", {"robot.sim.command_noise": 0.05}),
    ("mismatch", "command noise 15 %", {"robot.sim.command_noise": 0.15}),
]

_MJ = {"robot.driver": "mujoco"}
PHYSICS: list[tuple[str, str, dict]] = [  # the MuJoCo rod (the `mujoco` extra); cells whose label starts "mujoco"
    ("physics", "mujoco stiff rod μ 0.3", {**_MJ, "robot.mujoco.preset": "stiff_rod", "robot.mujoco.friction": 0.3}),
    ("physics", "mujoco stiff rod μ 0.6", {**_MJ, "robot.mujoco.preset": "stiff_rod", "robot.mujoco.friction": 0.6}),
    *[("physics", f"mujoco soft cable μ {mu:g}", {**_MJ, "robot.mujoco.preset": "soft_cable",
                                                   "robot.mujoco.friction": mu}) for mu in (0.1, 0.3, 0.5, 0.8)],
    *[("physics", f"mujoco cable E {label} μ 0.5", {**_MJ, "robot.mujoco.preset": "soft_cable",
                                                     "robot.mujoco.youngs_modulus": e, "robot.mujoco.friction": 0.5})
      for label, e in (("1 GPa", 1.0e9), ("200 MPa", 2.0e8))],
    ("physics", "mujoco rubber hose μ 0.5", {**_MJ, "robot.mujoco.preset": "rubber_hose",
                                             "robot.mujoco.friction": 0.5}),
    *[("physics", f"mujoco soft cable plastic {ys * 100:g} % μ 0.5", {**_MJ, "robot.mujoco.preset": "soft_cable",
                                                                      "robot.mujoco.friction": 0.5,
                                                                      "robot.mujoco.yield_strain": ys})
      for ys in (0.01, 0.003)],
]
CELLS += PHYSICS


def add_arguments(p):
    add_config_arguments(p)
    p.add_argument("--targets", type=int, default=6, help="seeded random targets per cell (default 6)")
    p.add_argument("--seed", type=int, default=1, help="seed of the target set")
    p.add_argument("--estimators", default="r1,bfgs", help="comma-separated estimators (default r1,bfgs)")
    p.add_argument("--cells", default="", help="only the cells whose label contains one of these (comma-separated); "
                                               "the MuJoCo cells (labels 'mujoco ...': friction, stiffness, "
                                               "plasticity) need the mujoco extra")
    p.add_argument("--workers", type=int, default=None, help="parallel processes (default: the CPU count)")
    p.add_argument("--ratio-limit", type=float, default=3.0, help="success needs time ≤ this × the saturation bound")
    p.add_argument("--out", metavar="DIR", default="bench_out/robustness", type=output_folder, help="heat map and JSON "
                                                                                                    "go here")
    p.add_argument("--from-sim", action="store_true",
                   help="every cell with a DAE made in simulation for the rod measured in that cell's first frame "
                        "(rodservo train --from-sim: its length and placement from the frame, rod.length from the "
                        "cell's config), J0 from the simulator where the servo's first steps confirm it, else by "
                        "exploration; the models are kept in DIR/from_sim/ and reused")
    p.add_argument("--from-sim-samples", type=int, default=16000, help="--from-sim: simulated shapes per model")
    p.add_argument("--from-sim-epochs", type=int, default=30, help="--from-sim: most epochs per model")
    p.add_argument("--from-sim-minutes", type=float, default=2.4, help="--from-sim: training time limit per model")


def cell_config(base, changes: dict):
    """The base config with the cell's changes, validated like a config file."""
    from rodservo.commands.common import _set_key
    from rodservo.config import config_from_mapping, to_mapping

    data = to_mapping(base)
    for key, value in changes.items():
        _set_key(data, key, value, "bench robustness")
    return config_from_mapping(data, source="bench robustness cell")


def first_frame(cfg, frames: int = 5) -> np.ndarray | None:
    """The mean valid centerline of the rig's first frames at the arms' start poses (what
    `rodservo train --from-sim` measures the rod in), through the cell's robot driver and camera,
    or None."""
    from rodservo.clock import SimClock
    from rodservo.drivers.registry import build_rig
    from rodservo.session import make_extractor

    clock = SimClock()
    rig = build_rig(cfg, clock, render=True)
    pipe = make_extractor(cfg)
    rig.robot.connect()
    rig.camera.connect()
    cs, last = [], None
    try:
        for _ in range(int(3 * cfg.camera.fps)):
            clock.advance(1.0 / cfg.camera.fps)
            rig.robot.read()
            f = rig.camera.read_latest()
            if f is None or f.index == last:
                continue
            last = f.index
            res = pipe.extract(f.image)
            if res.valid:
                cs.append(np.asarray(res.points, float))
            if len(cs) >= frames:
                break
    finally:
        rig.camera.disconnect()
        rig.robot.disconnect()
    return np.mean(cs, axis=0) if cs else None


def from_sim_model(cfg, label: str, out: Path, args):
    """The from-sim DAE for the cell's rig (made once, kept in out/from_sim/)."""
    import hashlib

    from rodservo.errors import InputError
    from rodservo.learning import from_sim
    from rodservo.learning.train import TrainSettings
    from rodservo.models import load_for_config, save_feature_map
    from rodservo.sim.shapes_from_sim import arc_length_px

    first = first_frame(dataclasses.replace(cfg, perception=dataclasses.replace(cfg.perception, source="image")))
    if first is None:
        raise InputError(f"bench robustness --from-sim: cell {label!r}: no valid centerline in the first frames")
    length = arc_length_px(first)
    key = hashlib.sha256(f"{label}|{length:.3f}|{args.from_sim_samples}|{args.from_sim_epochs}|"
                         f"{args.from_sim_minutes}|{cfg.rod.length}".encode()).hexdigest()[:10]
    path = out / "from_sim" / f"{key}.pt"
    if not path.is_file():
        t0 = time.perf_counter()
        c, _, meta = from_sim.training_set(cfg, length, samples=args.from_sim_samples, length_from="first frame",
                                           placement=from_sim.placement_from_frame(cfg, first))
        init = from_sim.warm_start_model(cfg.features.p)  # as rodservo train --from-sim does
        res = from_sim.train_on(c, TrainSettings(p=cfg.features.p, epochs=args.from_sim_epochs, threads=1,
                                                 lr=from_sim.DEFAULT_LR if init is not None else 1e-3,
                                                 max_seconds=args.from_sim_minutes * 60), meta, init)
        save_feature_map(res.model, path)
        print(f"from-sim model for {label!r}: rod {length:.1f} px in the first frame, rod.length {cfg.rod.length:g} m; "
              f"{res.model.meta['epochs_run']} epochs, validation mean {res.model.meta['val_mean_px']:.2f} px, "
              f"{time.perf_counter() - t0:.0f} s → {path}", flush=True)
    return load_for_config(path, cfg)


def run_cell(job) -> dict:
    """One (cell, target): every estimator from home; the figures of each run."""
    from rodservo.bench.control import run_one, saturation_bound
    from rodservo.errors import RodservoError
    from rodservo.learning.collect import limit_blas_threads
    from rodservo.learning.sim_prior import sim_prior_for
    from rodservo.session import home_pose

    limit_blas_threads(1)
    base, features, label, changes, pose, kinds, ratio_limit = job
    cfg = cell_config(base, changes)
    bound = saturation_bound(cfg, home_pose(cfg), pose)
    t0 = time.perf_counter()
    out = {"cell": label, "bound_s": bound, "runs": {}}
    for kind in kinds:
        try:  # the target recorded through the cell's rig, then servoed to (the paper's procedure)
            r = run_one(cfg, features, pose, kind, max_seconds=cfg.estimator.exploration.step_s * 12 * 2
                        + ratio_limit * bound + 4.0,
                        sim_prior=sim_prior_for(cfg, features))  # a from-sim model: J_0 from the simulator, confirmed
        except RodservoError as exc:  # the rig cannot hold the rod there (a shorter rod): no target
            out["runs"][kind] = {"outcome": "no target", "reason": str(exc), "success": False, "ratio": None,
                                 "final_t3_px": None, "final_true_t3_px": None, "frames": 0, "frames_invalid": 0,
                                 "frames_audited": 0, "frames_valid_wrong": 0, "valid_error_max_px": 0.0,
                                 "centerline_p99_ms": None, "holds": 0, "refusals": 0}
            continue
        if r["outcome"] != "converged" and r.get("record_s") is None:
            r["outcome"] = "no target"  # never recorded (no valid centerline at the target pose)
        ratio = None if r["reach_s"] is None else r["reach_s"] / bound
        cl = r.pop("centerline_s")
        r.pop("cycle_compute")
        r.pop("J0")
        r.pop("segments", None)
        r.update(ratio=ratio, success=r["outcome"] == "converged" and ratio is not None and ratio <= ratio_limit,
                 centerline_p99_ms=float(np.percentile(cl, 99) * 1e3) if cl.size else None)
        out["runs"][kind] = r
    out["seconds"] = time.perf_counter() - t0
    return out


def summarize(results: list[dict], kinds: list[str]) -> dict:
    by_cell: dict[str, list[dict]] = {}
    for r in results:
        by_cell.setdefault(r["cell"], []).append(r)
    table: dict[str, dict[str, object]] = {}
    for label, rows in by_cell.items():
        s: dict[str, object] = {"n": len(rows)}
        runs_all = [run for r in rows for run in r["runs"].values()]
        frames = sum(run["frames"] for run in runs_all)
        invalid = sum(run["frames_invalid"] for run in runs_all)
        s["validity"] = None if not frames else 1.0 - invalid / frames
        s["frames_audited"] = sum(run["frames_audited"] for run in runs_all)
        s["frames_valid_wrong"] = sum(run["frames_valid_wrong"] for run in runs_all)
        s["valid_error_max_px"] = max((run["valid_error_max_px"] for run in runs_all), default=0.0)
        p99 = [run["centerline_p99_ms"] for run in runs_all if run["centerline_p99_ms"]]
        s["centerline_p99_ms"] = float(np.max(p99)) if p99 else None
        for kind in kinds:
            runs = [r["runs"][kind] for r in rows]
            ok = [x for x in runs if x["success"]]
            ratios = [x["ratio"] for x in runs if x["ratio"] is not None]
            t3 = [x["final_t3_px"] for x in runs if x["final_t3_px"] is not None]
            tt3 = [x["final_true_t3_px"] for x in runs if x["final_true_t3_px"] is not None]
            s[kind] = {"success": len(ok), "median_ratio": float(np.median(ratios)) if ratios else None,
                       "median_t3": float(np.median(t3)) if t3 else None,
                       "median_true_t3": float(np.median(tt3)) if tt3 else None,
                       "misses": sorted({x["reason"] if x.get("reason") else x["outcome"] for x in runs
                                         if not x["success"]})[:3]}
        table[label] = s
    return table


def heat_map(path: Path, table: dict, groups: dict, kinds: list[str]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = list(table)
    cols = [f"{k} success" for k in kinds] + ["validity"]
    data = np.array([[table[lb][k]["success"] / table[lb]["n"] for k in kinds]
                     + [table[lb]["validity"] if table[lb]["validity"] is not None else np.nan] for lb in labels])
    fig, ax = plt.subplots(figsize=(2.2 + 1.6 * len(cols), 0.9 + 0.32 * len(labels)))
    im = ax.imshow(data, cmap="RdYlGn", vmin=0.0, vmax=1.0, aspect="auto")
    ax.set_xticks(range(len(cols)), cols)
    ax.set_yticks(range(len(labels)), [f"{groups[lb]}: {lb}" for lb in labels], fontsize=8)
    for i in range(len(labels)):
        for j in range(len(cols)):
            v = data[i, j]
            if np.isfinite(v):
                txt = (f"{table[labels[i]][kinds[j]]['success']}/{table[labels[i]]['n']}" if j < len(kinds)
                       else f"{100 * v:.0f}%")
                ax.text(j, i, txt, ha="center", va="center", fontsize=7)
    fig.colorbar(im, ax=ax, fraction=0.03)
    ax.set_title("control success and perception validity per cell\n(simulated webcam, packaged DAE p = 6)",
                 fontsize=9)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run(args) -> int:
    import multiprocessing as mp

    from rich.console import Console
    from rich.table import Table

    from rodservo.errors import InputError
    from rodservo.session import load_features
    from rodservo.sim.sampling import random_reachable_pose

    kinds = parse_estimators(args.estimators)
    if args.targets < 1:
        raise InputError(f"--targets: {args.targets} is not allowed; expected >= 1")
    base = load_with_overrides(args)
    base = dataclasses.replace(base, perception=dataclasses.replace(base.perception, source="image"))
    from rodservo.drivers.registry import robot_simulated

    if not robot_simulated(base):
        raise InputError(f"robot.driver: {base.robot.driver!r} does not simulate its arms; bench robustness runs "
                         f"on a simulated clock (sim, mujoco, a plug-in's simulator)")
    base.camera.driver = "sim"  # the cells are the simulated camera's effects
    base.camera.sim.preset = "ideal"  # every cell starts from the ideal camera (the webcam is a cell)
    base.camera.max_frame_age_s = 0.1
    wanted = [w.strip() for w in args.cells.split(",") if w.strip()]
    cells = [c for c in CELLS if not wanted or any(w in c[1] for w in wanted)]
    try:
        import mujoco  # noqa: F401
    except ImportError:
        if wanted and any(c in PHYSICS for c in cells):
            raise InputError("--cells: the MuJoCo cells need the mujoco extra (pip install -e '.[mujoco]')") from None
        cells = [c for c in cells if c not in PHYSICS]  # all cells: those this install can run
    if not cells:
        raise InputError(f"--cells: {args.cells!r} matches no cell; cells: " + ", ".join(c[1] for c in CELLS))
    features = load_features(base)  # the model of the ideal rig, for every cell
    jobs = []
    for _, label, changes in cells:  # the same seeded targets in every cell (drawn within the cell's limits)
        rng = np.random.default_rng(args.seed)
        cfg = cell_config(base, changes)
        fm = from_sim_model(cfg, label, Path(args.out), args) if args.from_sim else features
        jobs += [(base, fm, label, changes, random_reachable_pose(cfg, rng), kinds, args.ratio_limit)
                 for _ in range(args.targets)]
    workers = max(1, args.workers or os.cpu_count() or 1)
    console = Console(width=200)
    console.print(f"[bold]bench robustness[/]: {len(cells)} cells × {args.targets} targets (seed {args.seed}) × "
                  f"{', '.join(kinds)}, rendered images + SOM + features {base.features.kind} p={features.p} "
                  f"({'made in simulation for the rod in each cell' if args.from_sim else 'trained on the ideal rig'})"
                  ", "
                  f"{workers} processes")
    t0 = time.perf_counter()
    if workers == 1:
        results = [run_cell(j) for j in jobs]
    else:
        ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
        from rodservo.signals import worker_defaults

        with ctx.Pool(workers, initializer=worker_defaults) as pool:
            results = list(pool.imap(run_cell, jobs))
    table = summarize(results, kinds)
    groups = {label: group for group, label, _ in cells}
    t = Table(title="robustness (success = T3 ≤ 1.5 px held 0.5 s within 3× the saturation bound)")
    for col in ("cell", *[f"{k} success" for k in kinds], *[f"{k} med ratio" for k in kinds],
                *[f"{k} med T3 / true [px]" for k in kinds], "validity", "valid > 3 px", "valid max err [px]",
                "centerline p99 [ms]", "misses"):
        t.add_column(col, justify="right" if col != "misses" else "left")

    def f(x, fmt="{:.2f}"):
        return "-" if x is None else fmt.format(x)

    for label, s in table.items():
        t.add_row(f"{groups[label]}: {label}", *[f"{s[k]['success']}/{s['n']}" for k in kinds],
                  *[f(s[k]["median_ratio"]) for k in kinds],
                  *[f"{f(s[k]['median_t3'])} / {f(s[k]['median_true_t3'])}" for k in kinds],
                  f(s["validity"], "{:.1%}"), str(s["frames_valid_wrong"]), f(s["valid_error_max_px"]),
                  f(s["centerline_p99_ms"]),
                  "; ".join(m[:60] for k in kinds for m in s[k]["misses"])[:120])
    console.print(t)
    audited = sum(s["frames_audited"] for s in table.values())
    wrong = sum(s["frames_valid_wrong"] for s in table.values())
    worst = max((s["valid_error_max_px"] for s in table.values()), default=0.0)
    console.print(f"every frame of the sweep: {audited} centerlines judged valid and confident, {wrong} of them "
                  f"with a mean error above 3 px against the simulator's truth (largest mean error {worst:.2f} px)")
    out = Path(args.out)
    fig = heat_map(out / "robustness.png", table, groups, kinds)
    from rodservo.runlog import to_plain

    (out / "robustness.json").write_text(json.dumps(to_plain({"cells": {label: dict(changes) for _, label, changes
                                                                        in cells},
                                                              "summary": table, "runs": results}, digits=None),
                                                    indent=1))
    console.print(f"wall time {time.perf_counter() - t0:.0f} s; wrote {fig} and {out / 'robustness.json'}")
    return 0
