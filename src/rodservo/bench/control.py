"""`rodservo bench control`: the paper's Table II, done properly.

J_0 comes from the feature model's Jacobian prior (``estimator.initial: prior``, the default:
servoing starts on the first cycle) or from exploration (``--set estimator.initial=explore``);
the table gives both time ratios — from the start of servoing, and from the start of work on
the target — and ‖Ĵ₀ − J‖/‖J‖ against the simulator's true Jacobian at the start pose.

A fixed, seeded set of random reachable targets in the dual-arm simulator; every estimator
starts from the same home pose for each target. The target shape c̄* is what the paper's
procedure would record (the simulator moved continuously to the target pose). Runs on a
simulated clock (as fast as the CPU allows; the loop's compute time is measured on the wall
clock). Reported per estimator: success rate, median time from the start of servoing until
the shape is reached (T3 below `convergence.t3_px`, held), the ratio of that time to the
shortest time the saturation allows for the target's pose change (max_i |Δr_i| / v_max,i),
final T3, and the loop's compute time per cycle.
"""
from __future__ import annotations

import json
import time

import numpy as np

from rodservo.commands.common import add_config_arguments, load_with_overrides, parse_estimators
from rodservo.signals import check_stop


def add_arguments(p):
    add_config_arguments(p)
    p.add_argument("--targets", type=int, default=20, help="number of random targets")
    p.add_argument("--seed", type=int, default=1, help="seed of the target set")
    p.add_argument("--estimators", default="r1,sr1,dfp,bfgs", help="comma-separated estimators")
    p.add_argument("--max-seconds", type=float, default=60.0, help="time limit per target (simulated seconds)")
    p.add_argument("--ratio-limit", type=float, default=3.0, help="success needs time ≤ this × the saturation bound")
    p.add_argument("--success-from", choices=["servo", "work"], default="servo",
                   help="success counts the time from the start of servoing (the paper's, default) or from the start "
                        "of work on the target (exploration included)")
    p.add_argument("--sim-prior-map", choices=["none", "turned90", "mirrored"], default="none",
                   help="a model made in simulation: J_0 from the simulator through the map fitted to the first frame "
                        "(none), or through one turned 90° / mirrored against it (a wrong map: the check must refuse "
                        "it "
                        "and explore)")
    p.add_argument("--json", metavar="PATH", help="also write the per-run results as JSON")


def saturation_bound(cfg, home: np.ndarray, goal: np.ndarray) -> float:
    sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
    return float(np.max(np.abs(goal - home) / sat))


def run_one(cfg, features, target, estimator: str, max_seconds: float, true_target_c=None, prior=None,
            sim_prior=None) -> dict:
    """One servo run to `target` in the simulated rig (simulated clock). With `true_target_c`,
    also the true shape error at the end (the simulator's centerline against the true target)."""
    from rodservo.controller.control.servo import ShapeServo, shape_error_px
    from rodservo.loop import Loop
    from rodservo.session import sim_rig

    clock, rig, extractor = sim_rig(cfg)
    servo = ShapeServo(cfg, features.encode, target=target, estimator=estimator, prior=prior, sim_prior=sim_prior)
    rig.robot.connect()
    rig.camera.connect()
    loop = Loop(cfg, rig.robot, rig.camera, servo, clock, features=features, extractor=extractor, pose_tap=rig.pose_tap)
    res = loop.run(max_seconds=max_seconds)
    reach = work = None
    if servo.reached_at is not None and servo.servo_started_at is not None:
        reach = servo.reached_at - servo.servo_started_at
        work = servo.reached_at - loop.t_start  # from the start of work on the target (J_0 included)
    true_t3 = None
    frame = loop.last_frame
    if true_target_c is not None and frame is not None and frame.truth is not None:
        true_t3 = shape_error_px(frame.truth, true_target_c)
    obs = loop.observer
    return {"outcome": res.outcome, "reason": res.reason, "reach_s": reach, "work_s": work,
            "j0": servo.j0_source, "J0": servo.J0, "sim_prior_check": servo.summary()["sim_prior_check"],
            "explore_s": servo.servo_started_at - loop.t_start if servo.servo_started_at is not None else None,
            "final_t3_px": res.summary["final_t3_px"],
            "final_true_t3_px": true_t3, "cycle_compute": loop.cycle_times, "overruns": loop.overruns,
            "frames": obs.frames, "frames_invalid": obs.frames_invalid, "frames_audited": obs.frames_audited,
            "frames_valid_wrong": obs.frames_valid_wrong, "valid_error_max_px": obs.valid_error_max_px,
            "centerline_s": np.asarray(loop.stage_times.get("centerline", []), dtype=float)}


def run(args) -> int:
    from rich.console import Console
    from rich.table import Table

    from rodservo.experiments.jacobian import true_jacobian
    from rodservo.learning.sim_prior import sim_prior_for
    from rodservo.session import home_pose, load_features, load_prior, sim_camera_model, simulated_target
    from rodservo.sim.sampling import random_reachable_pose
    from rodservo.sim.world import SimWorld

    kinds = parse_estimators(args.estimators)
    cfg = load_with_overrides(args)
    console = Console(stderr=False, width=200)
    features = load_features(cfg)
    prior = load_prior(cfg, features)
    sim_prior = sim_prior_for(cfg, features, args.sim_prior_map) if prior is None else None
    home = home_pose(cfg)
    sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
    J_home = true_jacobian(SimWorld(cfg), sim_camera_model(cfg), features, home, sat, cfg.perception.n_points)
    rng = np.random.default_rng(args.seed)
    poses = [random_reachable_pose(cfg, rng) for _ in range(args.targets)]
    targets = [simulated_target(cfg, pose, features) for pose in poses]
    bounds = [saturation_bound(cfg, home, pose) for pose in poses]
    j0_how = ("from its prior" if prior is not None else
              "from the simulator where exploration confirms it" if sim_prior is not None else "by exploration")
    console.print(f"[bold]bench control[/]: {args.targets} targets (seed {args.seed}), features "
                  f"{cfg.features.kind} p={features.p}, perception {cfg.perception.source}, "
                  f"T3 threshold {cfg.convergence.t3_px} px held {cfg.convergence.hold_s} s, "
                  f"success = converged within {args.ratio_limit:g}× the saturation bound (counted from the start of "
                  f"{'work' if args.success_from == 'work' else 'servoing'}); model {cfg.features.model or 'packaged'}"
                  f"{' (from simulation)' if features.meta.get('source') == 'simulation' else ''}, J0 "
                  f"{j0_how}"
                  f"{f' (map {args.sim_prior_map})' if sim_prior is not None and args.sim_prior_map != 'none' else ''}")
    results = {}
    t_wall = time.perf_counter()
    for kind in kinds:
        rows = []
        for target, bound in zip(targets, bounds, strict=False):
            r = run_one(cfg, features, target, kind, args.max_seconds, prior=prior, sim_prior=sim_prior)
            check_stop()  # a stop signal ended that run: the bench ends too (not one run per signal)
            r["bound_s"] = bound
            r["ratio"] = None if r["reach_s"] is None else r["reach_s"] / bound
            r["work_ratio"] = None if r["work_s"] is None else r["work_s"] / bound
            J0 = r.pop("J0")
            r["j0_error"] = None if J0 is None else float(np.linalg.norm(J0 - J_home) / np.linalg.norm(J_home))
            counted = r["work_ratio"] if args.success_from == "work" else r["ratio"]
            r["success"] = r["outcome"] == "converged" and counted is not None and counted <= args.ratio_limit
            rows.append(r)
        results[kind] = rows
    table = Table(title="Table II (simulation, dual arm, 30 Hz)")
    for col in ("estimator", "success", "converged", "J0", "median reach [s]", "median ratio", "max ratio",
                "median work ratio", "max work ratio", "median |J0-J|/|J|", "median final T3 [px]",
                "max final T3 [px]", "cycle p50 [ms]", "cycle p99 [ms]", "overruns"):
        table.add_column(col, justify="right")
    summary = {}
    for kind, rows in results.items():
        conv = [r for r in rows if r["outcome"] == "converged"]
        ratios = [r["ratio"] for r in conv if r["ratio"] is not None]
        work = [r["work_ratio"] for r in conv if r["work_ratio"] is not None]
        jerr = [r["j0_error"] for r in rows if r["j0_error"] is not None]
        sources = sorted({r["j0"] for r in rows if r["j0"]})
        reach = [r["reach_s"] for r in conv if r["reach_s"] is not None]
        t3 = [r["final_t3_px"] for r in rows if r["final_t3_px"] is not None]
        cyc = np.concatenate([r["cycle_compute"] for r in rows]) * 1000
        s = {"success": sum(r["success"] for r in rows), "converged": len(conv), "n": len(rows),
             "median_reach_s": float(np.median(reach)) if reach else None,
             "median_ratio": float(np.median(ratios)) if ratios else None,
             "max_ratio": float(np.max(ratios)) if ratios else None,
             "median_work_ratio": float(np.median(work)) if work else None,
             "max_work_ratio": float(np.max(work)) if work else None,
             "median_j0_error": float(np.median(jerr)) if jerr else None, "j0": sources,
             "median_t3": float(np.median(t3)) if t3 else None, "max_t3": float(np.max(t3)) if t3 else None,
             "cycle_p50_ms": float(np.percentile(cyc, 50)), "cycle_p99_ms": float(np.percentile(cyc, 99)),
             "overruns": int(sum(r["overruns"] for r in rows))}
        summary[kind] = s

        def f(x, fmt="{:.2f}"):
            return "-" if x is None else fmt.format(x)

        table.add_row(kind, f"{s['success']}/{s['n']}", f"{s['converged']}/{s['n']}", "+".join(sources) or "-",
                      f(s["median_reach_s"]), f(s["median_ratio"]), f(s["max_ratio"]), f(s["median_work_ratio"]),
                      f(s["max_work_ratio"]), f(s["median_j0_error"], "{:.3f}"), f(s["median_t3"]), f(s["max_t3"]),
                      f(s["cycle_p50_ms"]), f(s["cycle_p99_ms"]), str(s["overruns"]))
    console.print(table)
    explore = [r["explore_s"] for rows in results.values() for r in rows if r["explore_s"] is not None]
    console.print(f"saturation bound per target [s]: median {np.median(bounds):.2f}, "
                  f"min {np.min(bounds):.2f}, max {np.max(bounds):.2f}; servoing started "
                  f"{np.median(explore) if explore else float('nan'):.2f} s after the start (median; J_0 from "
                  f"{' / '.join(sorted({r['j0'] for rows in results.values() for r in rows if r['j0']})) or '-'}; "
                  f"ratio = from the start of servoing, work ratio = from the start of work, ÷ the bound); "
                  f"wall time {time.perf_counter() - t_wall:.1f} s")
    for kind, rows in results.items():
        bad = [(i, r["outcome"], r["ratio"], r["final_t3_px"]) for i, r in enumerate(rows) if not r["success"]]
        if bad:
            console.print(f"  {kind} misses: " + "; ".join(
                f"#{i} {o} ratio {'-' if q is None else f'{q:.2f}'} T3 {'-' if t is None else f'{t:.1f}'}"
                for i, o, q, t in bad))
    checks = [r["sim_prior_check"] for rows in results.values() for r in rows if r["sim_prior_check"]]
    if checks:
        ok = sum(c.startswith("confirmed") for c in checks)
        console.print(f"J_sim (the simulator's J_0): confirmed by the exploration in {ok} of {len(checks)} runs; e.g. "
                      f"{checks[0]}")
    if args.json:
        out = {k: [{kk: vv for kk, vv in r.items() if kk not in ("cycle_compute", "centerline_s")} for r in rows]
               for k, rows in results.items()}
        with open(args.json, "w") as fh:
            json.dump({"summary": summary, "runs": out, "bounds": bounds}, fh, indent=1, default=float)
    return 0
