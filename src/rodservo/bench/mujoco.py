"""`rodservo bench mujoco`: the MuJoCo rod against the elastica, and what the engine costs.

For each rod (``--presets``, each at its friction, or the config's own ``robot.mujoco`` with
``--presets config``), on a simulated clock through the driver's own API (read, send, as the
loop does; no camera):

* **the shape difference between the two simulators** [px at 1000 px/m: the mean distance of
  the two rods' 50 arc-length points], at the start pose after the rod has settled, at each of
  ``--targets`` seeded random reachable target poses (the arms driven there in a straight line
  at the saturation speed, then 0.5 s still; the elastica followed the same path), and back at
  the start pose (there and back: what friction and plasticity keep, the hysteresis);
* **the engine's cost**: µs per MuJoCo step (median and p99 of the per-cycle means), ms per
  30 Hz cycle of engine steps, and the real-time factor (simulated ÷ wall seconds: above 1 the
  engine keeps up with a real clock). A timing: measure it on a quiet machine.
"""
from __future__ import annotations

import json
import time

import numpy as np

from rodservo.commands.common import add_config_arguments, load_with_overrides

PRESETS = {"stiff_rod": 0.3, "soft_cable": 0.5, "rubber_hose": 0.5}  # each at this friction unless --friction


def add_arguments(p):
    add_config_arguments(p)
    p.add_argument("--presets", default="stiff_rod,soft_cable,rubber_hose",
                   help="comma-separated robot.mujoco presets, or 'config' (the config's own rod)")
    p.add_argument("--friction", type=float, default=None, help="μ for every preset (default: 0.3 stiff rod, 0.5 else)")
    p.add_argument("--targets", type=int, default=5, help="seeded random reachable targets per rod")
    p.add_argument("--seed", type=int, default=1, help="seed of the targets")
    p.add_argument("--json", metavar="PATH", help="also write the figures as JSON")


def shape_px(a, b) -> float:
    """The mean distance of the rods' 50 arc-length points [px at 1000 px/m]."""
    from rodservo.sim.mujoco_rod import resample_polyline

    return 1000.0 * float(np.mean(np.linalg.norm(resample_polyline(a, 50) - resample_polyline(b, 50), axis=1)))


def _drive(driver, clock, goal, sat, dt, timings, settle_s=0.5):
    """The arms to `goal` (a straight line at saturation, as `MoveTo`), then `settle_s` still."""
    from rodservo.controller.control.servo import MoveTo

    mover = MoveTo(goal, sat, 1.0)
    for _ in range(int(60.0 / dt)):
        state = driver.read()
        if not state.healthy:
            return state.fault_reason
        v, done = mover.command(state.pose_vector)
        driver.send(v)
        clock.advance(dt)
        if done:
            break
    for _ in range(int(settle_s / dt)):
        s0, w0 = driver.steps, driver.step_wall_s
        driver.read()
        clock.advance(dt)
        if driver.steps > s0:
            timings.append((driver.step_wall_s - w0) / (driver.steps - s0))
    state = driver.read()
    return "" if state.healthy else state.fault_reason


def measure(cfg, n_targets: int, seed: int) -> dict:
    from rodservo.clock import SimClock
    from rodservo.drivers.mujoco import MujocoRobotDriver
    from rodservo.sim.sampling import random_reachable_pose, rod_at_pose
    from rodservo.sim.world import SimWorld

    clock = SimClock()
    d = MujocoRobotDriver(cfg, clock)
    d.connect()
    dt = 1.0 / cfg.loop.rate_hz
    sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
    home = np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float)
    timings: list[float] = []
    fault = _drive(d, clock, home, sat, dt, timings)
    start = shape_px(d.rod.points(), SimWorld(cfg).rod_points(home))
    rest0 = d.rod.points()
    rng = np.random.default_rng(seed)
    at_targets, back = [], []
    w0, steps0 = d.step_wall_s, d.steps
    for _ in range(n_targets):
        if fault:
            break
        goal = random_reachable_pose(cfg, rng)
        fault = _drive(d, clock, goal, sat, dt, timings)
        if fault:
            break
        at_targets.append(shape_px(d.rod.points(), rod_at_pose(cfg, goal)))
        fault = _drive(d, clock, home, sat, dt, timings)
        if not fault:
            back.append(shape_px(d.rod.points(), rest0))
    wall, steps = d.step_wall_s - w0, d.steps - steps0
    per_step = np.asarray(timings) if timings else np.array([np.nan])
    m = d.material
    return {"preset": cfg.robot.mujoco.preset, "friction": m.friction, "friction_ratio": m.friction_ratio,
            "yield_strain": m.yield_strain, "segments": m.segments, "timestep": m.timestep,
            "mujoco": d.rod.version, "start_px": start, "targets_px": at_targets, "back_home_px": back, "fault": fault,
            "step_us_p50": 1e6 * float(np.median(per_step)), "step_us_p99": 1e6 * float(np.percentile(per_step, 99)),
            "cycle_ms": 1e3 * (wall / steps) * dt / d.material.timestep if steps else None,
            "real_time_factor": (steps * d.material.timestep / wall) if wall > 0 else None}


def run(args) -> int:
    import copy

    from rich.console import Console
    from rich.table import Table

    from rodservo.errors import InputError

    base = load_with_overrides(args)
    names = [n.strip() for n in args.presets.split(",") if n.strip()]
    bad = [n for n in names if n != "config" and n not in PRESETS]
    if bad or not names:
        raise InputError(f"--presets: {', '.join(bad) or 'none'} not allowed; expected some of "
                         f"{', '.join(PRESETS)}, or config")
    if args.targets < 0:
        raise InputError(f"--targets: {args.targets} is not allowed; expected >= 0")
    rows = []
    t_wall = time.perf_counter()
    for name in names:
        cfg = copy.deepcopy(base)
        cfg.robot.driver = "mujoco"
        if name != "config":
            cfg.robot.mujoco.preset = name
            cfg.robot.mujoco.friction = args.friction if args.friction is not None else PRESETS[name]
        rows.append(measure(cfg, args.targets, args.seed))
    console = Console(width=200)
    table = Table(title=f"MuJoCo rod against the elastica (px at 1000 px/m; {args.targets} targets, seed {args.seed})")
    for col in ("rod", "μ", "friction/bending", "start pose [px]", "targets median [px]", "targets max [px]",
                "back home median [px]", "µs/step p50", "µs/step p99", "ms per cycle", "real-time factor", "fault"):
        table.add_column(col, justify="right" if col not in ("rod", "fault") else "left")

    def f(x, fmt="{:.2f}"):
        return "-" if x is None or (isinstance(x, float) and not np.isfinite(x)) else fmt.format(x)

    for r in rows:
        tg, bk = r["targets_px"], r["back_home_px"]
        table.add_row(r["preset"] + (f" (yield {r['yield_strain']:g})" if r["yield_strain"] else ""), f(r["friction"]),
                      f(r["friction_ratio"], "{:.3g}"), f(r["start_px"]), f(float(np.median(tg)) if tg else None),
                      f(float(np.max(tg)) if tg else None), f(float(np.median(bk)) if bk else None),
                      f(r["step_us_p50"], "{:.0f}"), f(r["step_us_p99"], "{:.0f}"), f(r["cycle_ms"], "{:.1f}"),
                      f(r["real_time_factor"]), r["fault"] or "")
    console.print(table)
    r0 = rows[0]
    console.print(f"MuJoCo {r0['mujoco']}, {r0['segments']} segments, time step {1e3 * r0['timestep']:.3g} ms; "
                  f"wall time {time.perf_counter() - t_wall:.0f} s (the timings: on a quiet machine)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1, default=float)
    return 0
