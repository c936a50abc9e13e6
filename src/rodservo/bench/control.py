"""`rodservo bench control`: the paper's Table II, done properly.

J_0 comes from the feature model's Jacobian prior (``estimator.initial: prior``, the default:
servoing starts on the first cycle) or from exploration (``--set estimator.initial=explore``);
the table gives both time ratios — from the start of servoing, and from the start of work on
the target — and ‖Ĵ₀ − J‖/‖J‖ against the simulator's true Jacobian at the start pose.

A fixed, seeded set of random reachable targets; every estimator starts from the same home pose
for each target, on the configured robot driver and camera (the `sim` elastica, the `mujoco`
rod, a plug-in's simulator). The target shape c̄* is recorded through that rig, the paper's
procedure (``--record-targets rig``, the default: the arms move to the target pose, 5 frames at
rest through the camera and the perception, back home: `ShapeServo`'s recording) and the time
"from the start of work" starts once the arms are back; ``--record-targets sim`` takes the
elastica's exact shape instead (the tables measured before). Runs on a simulated clock (as fast
as the CPU allows; the loop's compute time is measured on the wall clock). Reported per
estimator: success rate, median time from the start of servoing until the shape is reached
(T3 below `convergence.t3_px`, held), the ratio of that time to the shortest time the
saturation allows for the target's pose change (max_i |Δr_i| / v_max,i),
final T3, the loop's compute time per cycle, what the servo needed (cycles held, the drivers'
refusals, J₀'s source and the simulator's J₀ confirmed or refused → explored) and, on MuJoCo,
the engine's cost per step and real-time factor.
"""
from __future__ import annotations

import json
import time

import numpy as np

from rodservo.commands.common import add_config_arguments, load_with_overrides, output_file, parse_estimators
from rodservo.errors import InputError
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
                   help="a model made in simulation: J_0 from the simulator through the camera fitted to the first "
                        "frame (none), or through one turned 90° / mirrored against it (a wrong map: the servo's check "
                        "must refuse it and explore)")
    p.add_argument("--record-targets", choices=["rig", "sim"], default="rig",
                   help="the target shapes recorded through the configured driver and camera (rig: the paper's "
                        "procedure, the default) or the elastica's exact shapes (sim: as measured before)")
    p.add_argument("--runs", metavar="I-J", type=run_range, default=None,
                   help="run only the targets #I to #J (from 0, as --progress numbers them) of the seeded set of "
                        "--targets: a long bench split over several sittings (each run starts from a fresh rig, so "
                        "its figures are those of the full bench's same run); the table then counts those runs")
    p.add_argument("--progress", action="store_true", help="one line per run as it ends")
    p.add_argument("--json", metavar="PATH", type=output_file(), help="also write the per-run results as JSON")


def run_range(text: str) -> tuple[int, int]:
    """argparse type of --runs: 'I-J' (or 'I'), 0 <= I <= J: the targets #I to #J of the seeded set."""
    import argparse
    import re

    m = re.fullmatch(r"\s*([0-9]{1,9})\s*(?:-\s*([0-9]{1,9})\s*)?", text)
    if m is None or int(m.group(2) or m.group(1)) < int(m.group(1)):
        raise argparse.ArgumentTypeError(f"{text!r} is not allowed; expected I-J (0 <= I <= J, from 0 as --progress "
                                         f"numbers the targets) or I")
    return int(m.group(1)), int(m.group(2) or m.group(1))


def saturation_bound(cfg, home: np.ndarray, goal: np.ndarray) -> float:
    sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
    return float(np.max(np.abs(goal - home) / sat))


def _recording_servo(cfg, features, target_pose, estimator, prior, sim_prior):
    """The servo, recording its target at `target_pose` through the rig (the paper's procedure); it
    also keeps the true centerlines of the frames it records (`true_target`: the simulator's shape
    of the recorded target, for the true final T3)."""
    from rodservo.controller.control.servo import RecordTarget, ShapeServo

    class RecordingServo(ShapeServo):
        loop = None

        def step(self, obs):
            rec = self._record if self.phase == "record_target" else None
            frame = self.loop.last_frame if self.loop is not None else None
            if (rec is not None and rec.stage == "record" and obs.c is not None and frame is not None
                    and frame.truth is not None and frame.index == obs.frame_index):
                self.truths.append(np.asarray(frame.truth, dtype=float))
            return super().step(obs)

        @property
        def true_target(self):
            return np.mean(self.truths[:RecordTarget.frames], axis=0) if self.truths else None

    servo = RecordingServo(cfg, features.encode, target_pose=np.asarray(target_pose, dtype=float),
                           estimator=estimator, prior=prior, sim_prior=sim_prior)
    servo.truths = []
    return servo


def run_one(cfg, features, target, estimator: str, max_seconds: float, true_target_c=None, prior=None,
            sim_prior=None) -> dict:
    """One servo run to `target` on the configured rig (a simulated clock). `target`: a `Target`, or
    the pose to record it at through the rig (the paper's procedure; the time from the start of work
    then starts once the arms are back home, and `max_seconds` is for the work, the recording
    added). With `true_target_c` (or a target recorded through the rig), also the true shape error at
    the end (the simulator's centerline against the true target)."""
    from rodservo.controller.control.servo import ShapeServo, Target, shape_error_px
    from rodservo.loop import Loop
    from rodservo.session import sim_rig

    clock, rig, extractor = sim_rig(cfg)
    recorded = not isinstance(target, Target)
    if recorded:
        servo = _recording_servo(cfg, features, target, estimator, prior, sim_prior)
        sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
        home = np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float)
        max_seconds += 2.0 * float(np.max(np.abs(np.asarray(target) - home) / sat)) / cfg.target.record_speed + 4.0
    else:
        servo = ShapeServo(cfg, features.encode, target=target, estimator=estimator, prior=prior, sim_prior=sim_prior)
    rig.robot.connect()
    rig.camera.connect()
    loop = Loop(cfg, rig.robot, rig.camera, servo, clock, features=features, extractor=extractor, pose_tap=rig.pose_tap)
    servo.loop = loop
    try:
        res = loop.run(max_seconds=max_seconds)
    finally:
        rig.camera.disconnect()
        rig.robot.disconnect()
    start = servo.work_started_at if servo.work_started_at is not None else loop.t_start
    reach = work = None
    if servo.reached_at is not None and servo.servo_started_at is not None:
        reach = servo.reached_at - servo.servo_started_at
        work = servo.reached_at - start  # from the start of work on the target (J_0 included, the recording not)
    if true_target_c is None:
        true_target_c = getattr(servo, "true_target", None)
    true_t3 = None
    frame = loop.last_frame
    if true_target_c is not None and frame is not None and frame.truth is not None:
        true_t3 = shape_error_px(frame.truth, true_target_c)
    obs = loop.observer
    check = servo.summary()["sim_prior_check"]
    engine = rig.robot.engine_stats() if hasattr(rig.robot, "engine_stats") else None
    return {"outcome": res.outcome, "reason": res.reason, "reach_s": reach, "work_s": work,
            "j0": servo.j0_source, "J0": servo.J0, "sim_prior_check": check,
            "j0_checks": [c.as_dict() for c in servo.j0_checks], "j0_why": servo.summary()["j0_why"],
            "explore_motions": servo.summary()["explore_motions"],
            "explore_s": servo.servo_started_at - start if servo.servo_started_at is not None else None,
            "final_t3_px": res.summary["final_t3_px"], "final_true_t3_px": true_t3,
            "cycle_compute": loop.cycle_times, "overruns": loop.overruns,
            "holds": loop.holds, "refusals": int(rig.robot.refusals),
            "sim_j0_refused": bool(check) and not str(check).startswith("confirmed"),
            "record_s": (servo.work_started_at - loop.t_start) if servo.work_started_at is not None else None,
            "engine": engine, "segments": servo.segments,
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
    first, last = args.runs if args.runs is not None else (0, args.targets - 1)
    if args.runs is not None and last >= args.targets:
        raise InputError(f"bench control: --runs {first}-{last} is outside the {args.targets} targets of --targets "
                         f"(numbered 0 to {args.targets - 1})")
    cfg = load_with_overrides(args)
    console = Console(stderr=False, width=200)
    features = load_features(cfg)
    prior = load_prior(cfg, features)
    sim_prior = sim_prior_for(cfg, features, args.sim_prior_map) if prior is None else None
    home = home_pose(cfg)
    sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
    J_home = true_jacobian(SimWorld(cfg), sim_camera_model(cfg), features, home, sat, cfg.perception.n_points)
    rng = np.random.default_rng(args.seed)
    poses = [random_reachable_pose(cfg, rng) for _ in range(args.targets)]  # the whole seeded set, then --runs
    index = list(range(first, last + 1))
    poses = poses[first:last + 1]
    targets = ([simulated_target(cfg, pose, features) for pose in poses] if args.record_targets == "sim"
               else poses)  # rig: each recorded through the configured driver and camera, in its run
    bounds = [saturation_bound(cfg, home, pose) for pose in poses]
    j0_how = ("from its prior" if prior is not None else
              "from the simulator where the servo's first steps confirm it" if sim_prior is not None else
              "by exploration")
    console.print(f"[bold]bench control[/]: {args.targets} targets (seed {args.seed})"
                  f"{f', runs #{first}-#{last} only' if args.runs is not None else ''}, features "
                  f"{cfg.features.kind} p={features.p}, perception {cfg.perception.source}, "
                  f"T3 threshold {cfg.convergence.t3_px} px held {cfg.convergence.hold_s} s, "
                  f"success = converged within {args.ratio_limit:g}× the saturation bound (counted from the start of "
                  f"{'work' if args.success_from == 'work' else 'servoing'}); model {cfg.features.model or 'packaged'}"
                  f"{' (from simulation)' if features.meta.get('source') == 'simulation' else ''}, J0 "
                  f"{j0_how}"
                  f"{f' (map {args.sim_prior_map})' if sim_prior is not None and args.sim_prior_map != 'none' else ''}"
                  f"; "
                  f"robot {cfg.robot.driver}, camera {cfg.camera.driver}"
                  f"{' ' + cfg.camera.sim.preset if cfg.camera.driver == 'sim' else ''}, targets recorded "
                  f"{'through the rig' if args.record_targets == 'rig' else 'from the elastica'}")
    results = {}
    t_wall = time.perf_counter()
    for kind in kinds:
        rows = []
        for i, target, bound in zip(index, targets, bounds, strict=True):
            r = run_one(cfg, features, target, kind, args.max_seconds, prior=prior, sim_prior=sim_prior)
            check_stop()  # a stop signal ended that run: the bench ends too (not one run per signal)
            r["target"] = i
            r["bound_s"] = bound
            r["ratio"] = None if r["reach_s"] is None else r["reach_s"] / bound
            r["work_ratio"] = None if r["work_s"] is None else r["work_s"] / bound
            J0 = r.pop("J0")
            r["j0_error"] = None if J0 is None else float(np.linalg.norm(J0 - J_home) / np.linalg.norm(J_home))
            counted = r["work_ratio"] if args.success_from == "work" else r["ratio"]
            r["success"] = r["outcome"] == "converged" and counted is not None and counted <= args.ratio_limit
            rows.append(r)
            if args.progress:  # one line per run as it ends (a long bench on MuJoCo: minutes per run on a busy CPU)
                def g(x):
                    return "-" if x is None else f"{x:.2f}"
                console.print(f"  {kind} #{i}: {r['outcome']}, work ratio {g(r['work_ratio'])}, ratio {g(r['ratio'])}, "
                              f"T3 {g(r['final_t3_px'])} px, J0 {r['j0'] or '-'}, held {r['holds']} cycles, "
                              f"refusals {r['refusals']}{'' if r['success'] else ' (miss: ' + str(r['reason']) + ')'}")
        results[kind] = rows
    table = Table(title="Table II (simulation, dual arm, 30 Hz)")
    for col in ("estimator", "success", "converged", "J0", "median reach [s]", "median ratio", "max ratio",
                "median work ratio", "max work ratio", "median |J0-J|/|J|", "median final T3 [px]",
                "max final T3 [px]", "cycle p50 [ms]", "cycle p99 [ms]", "overruns", "held cycles",
                "refusals", "J_sim refused"):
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
        true_t3 = [r["final_true_t3_px"] for r in rows if r["final_true_t3_px"] is not None]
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
             "overruns": int(sum(r["overruns"] for r in rows)),
             "holds": int(sum(r["holds"] for r in rows)), "runs_with_holds": sum(r["holds"] > 0 for r in rows),
             "refusals": int(sum(r["refusals"] for r in rows)),
             "sim_j0_refused": sum(r["sim_j0_refused"] for r in rows),
             "median_true_t3": (float(np.median(true_t3)) if true_t3 else None)}
        summary[kind] = s

        def f(x, fmt="{:.2f}"):
            return "-" if x is None else fmt.format(x)

        table.add_row(kind, f"{s['success']}/{s['n']}", f"{s['converged']}/{s['n']}", "+".join(sources) or "-",
                      f(s["median_reach_s"]), f(s["median_ratio"]), f(s["max_ratio"]), f(s["median_work_ratio"]),
                      f(s["max_work_ratio"]), f(s["median_j0_error"], "{:.3f}"), f(s["median_t3"]), f(s["max_t3"]),
                      f(s["cycle_p50_ms"]), f(s["cycle_p99_ms"]), str(s["overruns"]),
                      f"{s['holds']} ({s['runs_with_holds']} runs)", str(s["refusals"]), str(s["sim_j0_refused"]))
    console.print(table)
    explore = [r["explore_s"] for rows in results.values() for r in rows if r["explore_s"] is not None]
    console.print(f"saturation bound per target [s]: median {np.median(bounds):.2f}, "
                  f"min {np.min(bounds):.2f}, max {np.max(bounds):.2f}; servoing started "
                  f"{np.median(explore) if explore else float('nan'):.2f} s after the start (median; J_0 from "
                  f"{' / '.join(sorted({r['j0'] for rows in results.values() for r in rows if r['j0']})) or '-'}; "
                  f"ratio = from the start of servoing, work ratio = from the start of work, ÷ the bound); "
                  f"wall time {time.perf_counter() - t_wall:.1f} s")
    for kind, rows in results.items():
        bad = [(r["target"], r["outcome"], r["ratio"], r["final_t3_px"]) for r in rows if not r["success"]]
        if bad:
            console.print(f"  {kind} misses: " + "; ".join(
                f"#{i} {o} ratio {'-' if q is None else f'{q:.2f}'} T3 {'-' if t is None else f'{t:.1f}'}"
                for i, o, q, t in bad))
    for kind, rows in results.items():
        trials = [c for r in rows for c in r["j0_checks"]]
        if not trials:
            continue
        by: dict[str, int] = {}
        for r in rows:
            by[r["j0"] or "-"] = by.get(r["j0"] or "-", 0) + 1
        first = [r["j0_checks"][0] for r in rows if r["j0_checks"]]
        ok = [c for c in first if c["accepted"]]
        err = np.array([c["error"] for c in first])
        motions = [r["explore_motions"] for r in rows]
        console.print(f"  {kind} J0: " + ", ".join(f"{k} {v}" for k, v in sorted(by.items())) +
                      f"; the first J0 tried ({first[0]['source']}) confirmed by the servo's first steps in "
                      f"{len(ok)} of {len(first)} runs (prediction error median {np.median(err):.2f}, min "
                      f"{np.min(err):.2f}, max {np.max(err):.2f}); exploration motions median {np.median(motions):g} "
                      f"(max {max(motions)})")
        refused = [r["j0_checks"][0] for r in rows if r["j0_checks"] and not r["j0_checks"][0]["accepted"]]
        if refused:
            console.print(f"    e.g. refused: {refused[0]['reason']}")
    engines = [r["engine"] for rows in results.values() for r in rows if r.get("engine")]
    if engines:
        steps = sum(e["steps"] for e in engines)
        us = sum(e["step_us"] * e["steps"] for e in engines) / max(1, steps)
        e0 = engines[0]
        console.print(f"MuJoCo {e0['mujoco']} ({e0['segments']} segments, time step {e0['timestep'] * 1e3:.3g} ms, "
                      f"friction/bending {e0['friction_ratio']:.3g}): {steps} engine steps, {us:.0f} µs per step, "
                      f"{us * 1e-3 / e0['timestep'] / cfg.loop.rate_hz:.1f} ms per {cfg.loop.rate_hz:g} Hz cycle, "
                      f"real-time factor {e0['timestep'] * 1e6 / us:.2f} (a timing: on a quiet machine)")
    true = {k: s["median_true_t3"] for k, s in summary.items() if s["median_true_t3"] is not None}
    if true:
        console.print("median final true T3 (the simulator's centerline against the recorded target's): "
                      + ", ".join(f"{k} {x:.2f} px" for k, x in true.items()))
    if args.json:
        out = {k: [{kk: vv for kk, vv in r.items() if kk not in ("cycle_compute", "centerline_s")} for r in rows]
               for k, rows in results.items()}
        with open(args.json, "w") as fh:
            json.dump({"summary": summary, "runs": out, "bounds": bounds, "targets": index}, fh, indent=1,
                      default=float)
    return 0
