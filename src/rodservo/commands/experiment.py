"""`rodservo experiment NAME`: the paper's evaluations in the simulator.

``rodservo experiment jacobian``: the Jacobian validation of Sec. IV-B / V-C (Fig. 7-8,
15-16). The grippers follow circles around their start poses (see
`rodservo.experiments.jacobian` for the exact motion); R1, SR1, DFP and BFGS are updated
side by side from the same measurements, starting from the same J_0 (exploration, least
squares). Written to ``--out``: ``jacobian_steps.csv`` (T1, T1w, T2 per step and estimator),
``jacobian_summary.json``, ``jacobian_t1_t2.png`` (Fig. 8) and ``jacobian_circle.png``
(Fig. 7). Prints the table of mean / p95 of T1 and T2 per estimator and names the one that
tracks best (lowest mean T2, the one-step prediction error).
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from rodservo.commands.common import (
    add_config_arguments,
    integer,
    load_with_overrides,
    number,
    output_folder,
    parse_estimators,
    refuse_devices,
)
from rodservo.errors import InputError


def add_arguments(p):
    from rodservo.experiments import EXPERIMENTS

    sub = p.add_subparsers(dest="experiment", metavar="EXPERIMENT", parser_class=type(p))
    j = sub.add_parser("jacobian", help=EXPERIMENTS["jacobian"], description=EXPERIMENTS["jacobian"])
    add_config_arguments(j)
    j.add_argument("--seconds", type=number(0, 3600, low_open=True), default=30.0,
                   help="simulated seconds of circle motion after the J_0 exploration (default 30)")
    j.add_argument("--out", metavar="DIR", type=output_folder, help="output folder (default: runs/jacobian-<time>)")
    j.add_argument("--radius", type=float, default=0.02, help="circle radius [m] (default 0.02)")
    j.add_argument("--period", type=float, default=20.0, help="circle period of the first arm [s] (default 20)")
    j.add_argument("--rot-amplitude", type=float, default=0.15,
                   help="amplitude of the heading oscillation [rad] (default 0.15)")
    j.add_argument("--rot-period", type=float, default=13.0,
                   help="period of the heading oscillation of the first arm [s] (default 13)")
    j.add_argument("--detune", type=float, default=0.25,
                   help="arm i's periods are × (1 + detune·i), so that all q axes are excited (default 0.25)")
    j.add_argument("--phase-offset", type=float, default=90.0,
                   help="arm i starts i × this many degrees further round its circle (default 90)")
    j.add_argument("--ramp", type=float, help="radius ramp-up time [s] (default: a quarter period, at most "
                                              "a sixth of --seconds)")
    j.add_argument("--window", type=float, default=1.0,
                   help="re-anchoring window of the windowed T1 [s] (default 1)")
    j.add_argument("--perception", choices=["truth", "image"], default="truth",
                   help="centerline from the simulator's truth (default) or from rendered images")
    j.add_argument("--estimators", default="r1,sr1,dfp,bfgs", help="comma-separated estimators (default all four)")
    j.add_argument("--truth-every", type=integer(1, 1_000_000), default=1,
                   help="compute the simulator's Jacobian every N steps (default 1)")
    from rodservo.viz import add_view_arguments

    add_view_arguments(j)
    j.set_defaults(_experiment="jacobian")


def _positive(name, value):
    if not (value > 0):
        raise InputError(f"--{name}: {value:g} is not allowed; expected a positive number")


def run_jacobian(args) -> int:
    from rodservo.experiments.jacobian import (
        CircleSpec,
        check_trajectory,
        format_table,
        run_jacobian_experiment,
        summarize,
        write_outputs,
    )
    from rodservo.session import home_pose, load_features

    for name in ("seconds", "radius", "period", "rot_period", "window"):
        _positive(name.replace("_", "-"), getattr(args, name))
    if args.rot_amplitude < 0 or args.detune < 0:
        raise InputError("--rot-amplitude and --detune must not be negative")
    if args.truth_every < 1:
        raise InputError(f"--truth-every: {args.truth_every} is not allowed; expected 1 or more")
    kinds = parse_estimators(args.estimators)
    refuse_devices(args, "experiment jacobian")  # it runs in the simulator only, whatever the config says
    args.driver = "sim"  # with load_with_overrides this also makes the camera the simulated one
    args.overrides = list(args.overrides or []) + [f"perception.source={args.perception}"]
    cfg = load_with_overrides(args)
    ramp = args.ramp if args.ramp is not None else min(args.period / 4, args.seconds / 6)
    if ramp < 0:
        raise InputError("--ramp must not be negative")
    spec = CircleSpec(radius=args.radius, period=args.period, rot_amplitude=args.rot_amplitude,
                      rot_period=args.rot_period, detune=args.detune, phase_offset_deg=args.phase_offset,
                      ramp=ramp)
    out = Path(args.out) if args.out else Path("runs") / time.strftime("jacobian-%Y%m%d-%H%M%S")
    check_trajectory(cfg, spec, home_pose(cfg), args.seconds)  # before the slow parts
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")
    wall = time.perf_counter()
    features = load_features(cfg)
    print(f"experiment jacobian: {args.seconds:g} s of circle (radius {spec.radius * 1000:g} mm, period "
          f"{spec.period:g} s, heading ±{spec.rot_amplitude:g} rad / {spec.rot_period:g} s, detune {spec.detune:g}, "
          f"ramp {ramp:g} s), features {cfg.features.kind} p={features.p}, perception {cfg.perception.source}, "
          f"min_step {cfg.estimator.min_step:g} sat-s, estimators {', '.join(kinds)}", flush=True)
    from rodservo.viz import jacobian_logger_from_args

    viewer = jacobian_logger_from_args(args, kinds + ["j0", "true"])  # T1/T2 as they are computed (--view)
    try:
        res = run_jacobian_experiment(cfg, features, spec, args.seconds, window_s=args.window, kinds=kinds,
                                      truth_every=args.truth_every,
                                      progress=lambda m: print(m, file=sys.stderr, flush=True),
                                      on_step=viewer.step_from_tracks if viewer else None)
    finally:
        if viewer is not None:
            viewer.close()
    if res.steps == 0:
        raise InputError(f"experiment jacobian: no step reached estimator.min_step "
                         f"({cfg.estimator.min_step:g}) in {args.seconds:g} s; run longer or move faster")
    summary = summarize(res)
    meta = {"seconds": args.seconds, "radius_m": spec.radius, "period_s": spec.period,
            "rot_amplitude_rad": spec.rot_amplitude, "rot_period_s": spec.rot_period, "detune": spec.detune,
            "phase_offset_deg": spec.phase_offset_deg, "ramp_s": ramp, "window_s": args.window,
            "features": f"{cfg.features.kind} p={features.p}", "perception": cfg.perception.source,
            "min_step": cfg.estimator.min_step, "eps": cfg.estimator.eps,
            "max_condition": cfg.estimator.max_condition, "estimators": kinds, "config": args.config}
    try:
        files = write_outputs(res, summary, out, meta)
    except OSError as exc:
        raise InputError(f"--out {out}: cannot write the results ({exc.strerror or exc.__class__.__name__})") \
            from None
    print(f"{res.steps} steps ({res.cycles} cycles incl. {res.explore_pairs} J_0 motions, {res.holds} without a "
          f"valid centerline); cond(J_0) {res.info['J0_condition']:.3g}, cond(J_true) at the end "
          f"{res.info['true_condition_final']:.3g}; T1/T2 in feature units, Δr in saturation-seconds")
    print(format_table(summary, res))
    growth = summary["T1_growth_last_vs_first_fifth"]
    print("T1 (no reset) growth, mean of the last fifth / first fifth: "
          + ", ".join(f"{k} {v:.3g}×" for k, v in growth.items() if v is not None)
          + (" — T1 drifts for all; compare the re-anchored T1w" if summary["T1_drifts_for_all"] else ""))
    print(f"tracks best (lowest mean T2, one-step prediction): {summary['best']}; lowest mean T1w: "
          f"{summary['best_T1w']}; lowest mean T1: {summary['best_T1']}; closest to the true J: {summary['best_J']}")
    for f in files:
        print(f"wrote {f}")
    print(f"wall time {time.perf_counter() - wall:.1f} s")
    return 0


def run(args) -> int:
    if getattr(args, "_experiment", None) == "jacobian":
        return run_jacobian(args)
    raise InputError("experiment: name one: jacobian (see 'rodservo experiment --help')")
