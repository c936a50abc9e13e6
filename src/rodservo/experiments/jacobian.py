"""Jacobian validation on a circle (paper Sec. IV-B / V-C, eq. 23-24, Fig. 7-8 and 15-16).

The grippers follow circles around their start poses in the simulator while all four
estimators (R1, SR1, DFP, BFGS) are updated side by side from the *same* measurements.

Motion. Arm i's gripper moves on a circle of radius R around its start pose (x, y in the
arm's base frame), counter-clockwise, with period T·(1 + detune·i) and phase offset i·φ;
its heading oscillates as θ0 + A·sin(2πt / (T_rot·(1 + detune·i))). The radius ramps up
smoothly (smoothstep) over the first `ramp` seconds, so the motion starts at the start
pose with zero velocity. The detuned periods and the separate rotation frequency make the
six command axes linearly independent over time (with equal periods every axis would be a
combination of one sine and one cosine and only a 2-D subspace of the q = 6 directions
would be excited). The arms are driven through the sim driver (velocity commands:
feed-forward of the reference velocity plus a P term on the pose error, through the central
`CommandLimiter`) on a `SimClock`; poses come from `driver.read()` and features from the
camera's centerline (the simulator's truth or the image pipeline) through the feature map,
as in the servo loop.

The run. `CirclePolicy` is a policy of the one loop (`rodservo.loop.Loop`), with its safety
net: health, frame age, centerline validity and confidence, holds, the arms-following check.

J_0. Before the circle, the servo's own exploration (`rodservo.controller.control.servo.Explore`):
± one motion per axis of `estimator.exploration.step_s` saturation-seconds, settle, measure;
J_0 is the least-squares fit. All estimators start from this J_0.

Steps. As in the servo, poses are scaled by the saturation (r̃ = r / v_max) and an update
is made when the motion accumulated since the last one reaches `estimator.min_step`; one
such interval is one step k with Δr_k (scaled) and Δs_k. For each estimator, before its
update with (Δr_k, Δs_k):

* T2_k = ‖Δs_k − Ĵ_{k−1} Δr_k‖  (the one-step prediction error);
* ŝ_k = ŝ_{k−1} + Ĵ_{k−1} Δr_k, ŝ_0 = s_0, and T1_k = ‖s_k − ŝ_k‖ (eq. 24, no reset, as in
  the paper). Eq. 24 is read with the estimate available when Δr_k is commanded: with the
  already-updated Ĵ_k every update's secant condition Ĵ_k Δr_k = Δs_k makes T1 ≡ T2 ≡ 0;
* T1w_k: the same sum re-anchored `window` seconds back (ŝ set to the measured s at
  t_k − window), which shows the tracking quality without the drift that T1 accumulates.

References (not estimators): ``j0`` keeps J_0 (no updates), and ``true`` uses the
simulator's Jacobian at the start of each step (central finite differences of the
feature map of the true centerline), giving the floor due to the nonlinearity over a step.
For each estimator the relative error ‖Ĵ − J_true‖_F / ‖J_true‖_F is also logged.
"""
from __future__ import annotations

import collections
import csv
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rodservo.config.schema import Config
from rodservo.controller.control.estimators import ESTIMATORS, JacobianEstimator
from rodservo.controller.control.policy import Policy, StepInfo
from rodservo.controller.control.servo import Explore
from rodservo.errors import ConfigError, Fault


@dataclass
class CircleSpec:
    radius: float = 0.02  # m
    period: float = 20.0  # s, arm 0
    rot_amplitude: float = 0.15  # rad
    rot_period: float = 13.0  # s, arm 0
    detune: float = 0.25  # arm i's periods × (1 + detune·i)
    phase_offset_deg: float = 90.0  # arm i starts i·φ further round
    ramp: float = 5.0  # s, radius and amplitude ramp up over this long
    gain: float = 2.0  # 1/s, P gain on the pose error


def _smooth(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def circle_reference(spec: CircleSpec, home: np.ndarray, t: float) -> np.ndarray:
    """The reference poses (3 per arm, base frames) at time t after the circle starts."""
    home = np.asarray(home, dtype=float)
    r = home.copy()
    g = _smooth(t / spec.ramp) if spec.ramp > 0 else 1.0
    for i in range(len(home) // 3):
        scale = 1.0 + spec.detune * i
        w = 2 * math.pi / (spec.period * scale)
        phi = math.radians(spec.phase_offset_deg) * i
        wr = 2 * math.pi / (spec.rot_period * scale)
        # around the start pose: (x0, y0) + ρ(t)·(cos(ωt+φ), sin(ωt+φ)), ρ ramping 0 → R
        r[3 * i] = home[3 * i] + g * spec.radius * math.cos(w * t + phi)
        r[3 * i + 1] = home[3 * i + 1] + g * spec.radius * math.sin(w * t + phi)
        r[3 * i + 2] = home[3 * i + 2] + g * spec.rot_amplitude * math.sin(wr * t)
    return r


def circle_velocity(spec: CircleSpec, home: np.ndarray, t: float, h: float = 1e-4) -> np.ndarray:
    return (circle_reference(spec, home, t + h) - circle_reference(spec, home, t - h)) / (2 * h)


@dataclass
class Track:
    """T1 / T2 bookkeeping of one estimator (or reference)."""

    name: str
    s_hat: np.ndarray
    window_s: float
    t: list = field(default_factory=list)
    t1: list = field(default_factory=list)
    t1w: list = field(default_factory=list)
    t2: list = field(default_factory=list)
    applied: list = field(default_factory=list)
    reason: list = field(default_factory=list)
    cond: list = field(default_factory=list)
    jt: list = field(default_factory=list)
    jerr: list = field(default_factory=list)
    _res: collections.deque = field(default_factory=collections.deque)

    def predict(self, t: float, J: np.ndarray, u: np.ndarray, y: np.ndarray, s: np.ndarray) -> None:
        pred = J @ u
        res = y - pred
        self.s_hat = self.s_hat + pred
        self._res.append((t, res))
        while self._res and self._res[0][0] < t - self.window_s - 1e-9:
            self._res.popleft()
        self.t.append(t)
        self.t2.append(float(np.linalg.norm(res)))
        self.t1.append(float(np.linalg.norm(s - self.s_hat)))
        self.t1w.append(float(np.linalg.norm(np.sum([r for _, r in self._res], axis=0))))


@dataclass
class JacobianResult:
    tracks: dict
    kinds: list
    J0: np.ndarray
    steps: int
    cycles: int
    holds: int
    t_circle: float
    t_end: float
    explore_pairs: int
    du_norm: list
    dy_norm: list
    poses: np.ndarray  # (cycles, q) measured
    pose_t: np.ndarray
    sample_c: list  # [(t, c measured, c reconstructed)]
    info: dict


def centerline_pairs(world, camera, r: np.ndarray, sat: np.ndarray, n_points: int,
                     h: float = 0.01) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per pose axis i, the true centerlines (c̄(r + h·v_max,i e_i), c̄(r − h·v_max,i e_i)), solved
    from the rod's current branch at r (the world is left at r)."""
    from rodservo.sim.camera import true_centerline_px

    world.rod_points(r)  # warm start on the current branch
    pairs = []
    for i in range(len(r)):
        d = np.zeros(len(r))
        d[i] = h * sat[i]
        pairs.append((true_centerline_px(camera, world.rod_points(r + d), n_points),
                      true_centerline_px(camera, world.rod_points(r - d), n_points)))
    world.rod_points(r)
    return pairs


def true_jacobian(world, camera, features, r: np.ndarray, sat: np.ndarray, n_points: int,
                  h: float = 0.01) -> np.ndarray:
    """Central finite differences of r̃ ↦ f(c̄_true(r)), in saturation-scaled units (p × q)."""
    cols = [(np.asarray(features.encode(cp), dtype=float) - np.asarray(features.encode(cm), dtype=float)) / (2 * h)
            for cp, cm in centerline_pairs(world, camera, r, sat, n_points, h)]
    return np.array(cols).T


def check_trajectory(cfg: Config, spec: CircleSpec, home: np.ndarray, seconds: float) -> None:
    """Refuse a circle that leaves the workspace or the gripper-distance limits, or is too fast."""
    from rodservo.controller.control.limits import CommandLimiter

    lim = CommandLimiter(cfg)
    sat = lim.saturation
    for t in np.arange(0.0, seconds + 1e-9, 0.05):
        r = circle_reference(spec, home, t)
        why = lim.pose_violation(r)
        if why:
            raise ConfigError(f"experiment jacobian: the circle leaves the limits at t = {t:.2f} s ({why}); "
                              f"use a smaller --radius or --rot-amplitude")
        v = circle_velocity(spec, home, t)
        ratio = float(np.max(np.abs(v) / sat))
        if ratio > 0.9:
            raise ConfigError(f"experiment jacobian: the circle needs {ratio:.2f}× the saturation speed at "
                              f"t = {t:.2f} s; use a longer --period / --rot-period / --ramp or a smaller radius")


class CirclePolicy(Policy):
    """The experiment as a policy of the one loop: the servo's `Explore` for J_0, then the circle
    (feed-forward of the reference velocity plus a P term on the pose error), with every
    estimator updated side by side from the same measurements (see the module docstring)."""

    name = "circle"

    def __init__(self, cfg: Config, features, spec: CircleSpec, seconds: float, home: np.ndarray,
                 true_jacobian_at, true_pose, window_s: float = 1.0, kinds=ESTIMATORS, truth_every: int = 1,
                 n_samples: int = 4, progress=None, on_step=None):
        self.cfg, self.features, self.spec, self.seconds, self.home = cfg, features, spec, seconds, home
        self.true_jacobian_at, self.true_pose = true_jacobian_at, true_pose
        self.window_s, self.kinds, self.truth_every, self.progress = window_s, list(kinds), truth_every, progress
        self.on_step = on_step  # called with the tracks after each step (a live view)
        self.sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
        self.dt = 1.0 / cfg.loop.rate_hz
        ex = cfg.estimator.exploration
        self.explore = Explore(self.sat, self.dt, ex.step_s, ex.settle_cycles)
        self._phase = "explore"
        self._done = False
        self.J0: np.ndarray | None = None  # from the exploration; the circle starts with it
        self.ests: dict = {}
        self.tracks: dict = {}
        self.steps = 0
        self.du_norm: list = []
        self.dy_norm: list = []
        self.poses: list = []
        self.pose_t: list = []
        self.sample_c: list = []
        self._next_sample = list(np.linspace(0.0, 0.999 * seconds, n_samples)) if n_samples else []
        self.t_circle: float | None = None
        self.t_end: float | None = None
        self._wall0 = time.perf_counter()

    @property
    def phase(self) -> str:
        return self._phase

    @property
    def done(self) -> bool:
        return self._done

    def outcome(self) -> tuple[str, str]:
        return "completed", f"circle of {self.seconds:g} s, {self.steps} steps"

    def hold(self, obs, reason: str) -> StepInfo:
        self.poses.append(obs.r)
        self.pose_t.append(obs.t)
        return StepInfo(self._phase, note="hold")

    def step(self, obs) -> tuple[np.ndarray, StepInfo]:
        self.poses.append(obs.r)
        self.pose_t.append(obs.t)
        if self._phase == "explore":
            v, note, J0 = self.explore.step(obs)
            if J0 is None:
                return v, StepInfo("explore", note=note)
            self._start_circle(obs, J0)
            return self._command(obs), StepInfo("circle", note="start")
        self._track(obs)
        if obs.t - self.t_circle >= self.seconds:
            self._done = True
            self.t_end = obs.t
            return np.zeros(self.sat.size), StepInfo("circle", note="end")
        return self._command(obs), StepInfo("circle", cond=self.ests[self.kinds[0]].condition if self.kinds else np.nan)

    def _start_circle(self, obs, J0: np.ndarray) -> None:
        self.J0 = J0
        self.ests = {kind: JacobianEstimator.from_config(kind, J0, self.cfg.estimator) for kind in self.kinds}
        self._phase = "circle"
        self.t_circle = obs.t
        self.tracks = {n: Track(n, obs.s.copy(), self.window_s) for n in self.kinds + ["j0", "true"]}
        self.anchor = (obs.r_seen / self.sat, obs.s.copy())
        self.J_true = self.true_jacobian_at(self.true_pose())
        self.J_true_at = 0

    def _command(self, obs) -> np.ndarray:
        """Velocity for the next interval: feed-forward + P on the pose error at the next tick."""
        tc = obs.t - self.t_circle
        ref = circle_reference(self.spec, self.home, tc + self.dt)
        return circle_velocity(self.spec, self.home, tc + 0.5 * self.dt) + self.spec.gain * (ref - obs.r)

    def _track(self, obs) -> None:
        """T1/T2 of every estimator on the step that ends at this measurement (eq. 23-24)."""
        tnow = obs.t - self.t_circle
        if self._next_sample and tnow >= self._next_sample[0] - 1e-9:
            self._next_sample.pop(0)
            self.sample_c.append((tnow, obs.c.copy(), np.asarray(self.features.decode(obs.s), dtype=float)))
        r, s = obs.r_seen / self.sat, obs.s
        u = r - self.anchor[0]
        if np.linalg.norm(u) < self.cfg.estimator.min_step:
            return
        y = s - self.anchor[1]
        self.steps += 1
        self.du_norm.append(float(np.linalg.norm(u)))
        self.dy_norm.append(float(np.linalg.norm(y)))
        for kind, est in self.ests.items():
            tr = self.tracks[kind]
            tr.predict(tnow, est.J, u, y, s)
            res = est.update(u, y)
            tr.applied.append(res.applied)
            tr.reason.append(res.reason)
            tr.cond.append(est.condition)
        self.tracks["j0"].predict(tnow, self.J0, u, y, s)
        self.tracks["true"].predict(tnow, self.J_true, u, y, s)
        if self.steps - self.J_true_at >= self.truth_every:
            self.J_true = self.true_jacobian_at(self.true_pose())
            self.J_true_at = self.steps
            nJ = float(np.linalg.norm(self.J_true))
            for kind, est in self.ests.items():
                self.tracks[kind].jt.append(tnow)
                self.tracks[kind].jerr.append(float(np.linalg.norm(est.J - self.J_true)) / nJ)
            self.tracks["j0"].jt.append(tnow)
            self.tracks["j0"].jerr.append(float(np.linalg.norm(self.J0 - self.J_true)) / nJ)
        self.anchor = (r, s.copy())
        if self.on_step is not None:
            self.on_step(self.tracks)
        if self.progress is not None and self.steps % 100 == 0:
            self.progress(f"  step {self.steps}, t {tnow:.1f} s of {self.seconds:g} s "
                          f"(wall {time.perf_counter() - self._wall0:.1f} s)")


def run_jacobian_experiment(cfg: Config, features, spec: CircleSpec, seconds: float, window_s: float = 1.0,
                            kinds=ESTIMATORS, truth_every: int = 1, n_samples: int = 4,
                            progress=None, sinks=(), on_step=None) -> JacobianResult:
    """Run the circle in the simulator through the one loop and track every estimator (see the
    module docstring). A fault in the run is raised as `Fault`."""
    from rodservo.loop import Loop
    from rodservo.session import home_pose, sim_camera_model, sim_rig
    from rodservo.sim.world import SimWorld

    if cfg.robot.driver != "sim" or cfg.camera.driver != "sim":
        raise ConfigError("experiment jacobian runs in the simulator: robot.driver and camera.driver must be 'sim'")
    home = home_pose(cfg)
    check_trajectory(cfg, spec, home, seconds)
    clock, rig, extractor = sim_rig(cfg)
    fd_world, fd_cam = SimWorld(cfg), sim_camera_model(cfg)
    sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
    policy = CirclePolicy(cfg, features, spec, seconds, home,
                          lambda r: true_jacobian(fd_world, fd_cam, features, r, sat, cfg.perception.n_points),
                          rig.robot.true_pose_vector, window_s, kinds, truth_every, n_samples, progress, on_step)
    rig.robot.connect()
    rig.camera.connect()
    try:
        loop = Loop(cfg, rig.robot, rig.camera, policy, clock, features=features, extractor=extractor,
                    pose_tap=rig.pose_tap, sinks=sinks)
        res = loop.run()
    finally:
        rig.robot.disconnect()
        rig.camera.disconnect()
    if res.outcome != "completed":
        raise Fault(f"experiment jacobian: {res.reason}", "experiment")
    J0, t0, t_end = policy.J0, policy.t_circle, policy.t_end
    if J0 is None or t0 is None or t_end is None:  # (the policy is done only at the circle's end)
        raise Fault("experiment jacobian: the run ended before the circle did", "experiment")
    ests = policy.ests
    info = {"skipped": {k: dict(e.skipped) for k, e in ests.items()},
            "updates": {k: e.updates for k, e in ests.items()},
            "final_condition": {k: e.condition for k, e in ests.items()},
            "J0_condition": float(np.linalg.cond(J0)),
            "true_condition_final": float(np.linalg.cond(policy.J_true))}
    return JacobianResult(policy.tracks, list(kinds), J0, policy.steps, loop.cycles, loop.holds, t0,
                          t_end, len(policy.explore.pairs), policy.du_norm, policy.dy_norm,
                          np.array(policy.poses), np.array(policy.pose_t) - t0, policy.sample_c, info)


def _stats(x) -> dict:
    a = np.asarray(x, dtype=float)
    a = a[np.isfinite(a)]
    if not a.size:
        return {"mean": None, "p95": None, "final": None, "max": None}
    return {"mean": float(a.mean()), "p95": float(np.percentile(a, 95)), "final": float(a[-1]),
            "max": float(a.max())}


def summarize(res: JacobianResult) -> dict:
    rows = {}
    dy = np.asarray(res.dy_norm, dtype=float)
    for name, tr in res.tracks.items():
        t2 = np.asarray(tr.t2, dtype=float)
        rel = t2 / np.where(dy > 0, dy, np.nan) if t2.size == dy.size and dy.size else np.array([])
        rows[name] = {"T1": _stats(tr.t1), "T1w": _stats(tr.t1w), "T2": _stats(tr.t2),
                      "T2_rel_median": float(np.nanmedian(rel)) if rel.size and np.isfinite(rel).any() else None,
                      "jerr": _stats(tr.jerr),
                      "updates": res.info["updates"].get(name), "skipped": res.info["skipped"].get(name)}
    est = [k for k in res.kinds if rows[k]["T2"]["mean"] is not None]
    best_t2 = min(est, key=lambda k: rows[k]["T2"]["mean"]) if est else None
    best_t1w = min(est, key=lambda k: rows[k]["T1w"]["mean"]) if est else None
    best_t1 = min(est, key=lambda k: rows[k]["T1"]["mean"]) if est else None
    best_j = None
    withj = [k for k in est if rows[k]["jerr"]["mean"] is not None]
    if withj:
        best_j = min(withj, key=lambda k: rows[k]["jerr"]["mean"])
    # does T1 drift for all? final T1 several times its early value, for every estimator
    drift = {}
    for k in est:
        t1 = np.asarray(res.tracks[k].t1, dtype=float)
        n = max(1, len(t1) // 5)
        drift[k] = float(np.mean(t1[-n:]) / max(np.mean(t1[:n]), 1e-12)) if t1.size else None
    return {"rows": rows, "best": best_t2, "best_T2": best_t2, "best_T1": best_t1, "best_T1w": best_t1w,
            "best_J": best_j, "T1_growth_last_vs_first_fifth": drift,
            "T1_drifts_for_all": bool(drift) and all(v is not None and v > 3 for v in drift.values())}


def format_table(summary: dict, res: JacobianResult) -> str:
    cols = ["estimator", "updates", "skipped", "T1 mean", "T1 p95", "T1 final", "T1w mean", "T1w p95",
            "T2 mean", "T2 p95", "T2/|ds| med", "|J-Jt|/|Jt| mean", "final"]

    def f(x):
        return "-" if x is None else (f"{x:.3g}" if abs(x) < 1e4 else f"{x:.2e}")

    lines = []
    table = []
    for name, row in summary["rows"].items():
        sk = row["skipped"]
        label = {"j0": "j0 (no upd.)", "true": "true J (FD)"}.get(name, name)
        table.append([label, "-" if row["updates"] is None else str(row["updates"]),
                      "-" if sk is None else str(sum(sk.values())),
                      f(row["T1"]["mean"]), f(row["T1"]["p95"]), f(row["T1"]["final"]), f(row["T1w"]["mean"]),
                      f(row["T1w"]["p95"]), f(row["T2"]["mean"]), f(row["T2"]["p95"]), f(row["T2_rel_median"]),
                      f(row["jerr"]["mean"]), f(row["jerr"]["final"])])
    widths = [max(len(c), *(len(r[i]) for r in table)) for i, c in enumerate(cols)]
    lines.append("  ".join(c.rjust(w) for c, w in zip(cols, widths, strict=False)))
    lines.append("  ".join("-" * w for w in widths))
    for r in table:
        lines.append("  ".join(x.rjust(w) for x, w in zip(r, widths, strict=False)))
    return "\n".join(lines)


def _plain(v):
    """JSON types at full precision (see `rodservo.runlog.to_plain`)."""
    from rodservo.runlog import to_plain

    return to_plain(v, digits=None)


def write_outputs(res: JacobianResult, summary: dict, out: Path, meta: dict) -> list[Path]:
    from rodservo import plots

    out.mkdir(parents=True, exist_ok=True)
    files = []
    csv_path = out / "jacobian_steps.csv"
    with open(csv_path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["step", "t", "estimator", "T1", "T1w", "T2", "du_norm", "ds_norm", "applied", "skip_reason",
                    "cond"])
        for name, tr in res.tracks.items():
            for i, t in enumerate(tr.t):
                w.writerow([i + 1, f"{t:.4f}", name, f"{tr.t1[i]:.6g}", f"{tr.t1w[i]:.6g}", f"{tr.t2[i]:.6g}",
                            f"{res.du_norm[i]:.6g}", f"{res.dy_norm[i]:.6g}",
                            "" if i >= len(tr.applied) else int(tr.applied[i]),
                            "" if i >= len(tr.reason) else tr.reason[i],
                            "" if i >= len(tr.cond) else f"{tr.cond[i]:.6g}"])
    files.append(csv_path)
    js = out / "jacobian_summary.json"
    doc = {"meta": meta, "summary": summary, "steps": res.steps, "cycles": res.cycles, "holds": res.holds,
           "explore_pairs": res.explore_pairs, "J0": res.J0.tolist(), "info": res.info,
           "series": {n: {"t": tr.t, "T1": tr.t1, "T1w": tr.t1w, "T2": tr.t2, "jerr_t": tr.jt, "jerr": tr.jerr}
                      for n, tr in res.tracks.items()}}
    with open(js, "w") as fh:
        json.dump(_plain(doc), fh, indent=1, allow_nan=False)
    files.append(js)
    series = {n: {"t": tr.t, "t1": tr.t1, "t1w": tr.t1w, "t2": tr.t2, "jt": tr.jt, "jerr": tr.jerr}
              for n, tr in res.tracks.items()}
    title = (f"Jacobian validation on the circle (Fig. 8/16): features {meta.get('features')}, "
             f"perception {meta.get('perception')}, window {meta.get('window_s'):g} s\n"
             f"best mean T2: {summary['best']}; j0 = J_0 never updated, true = simulator's FD Jacobian")
    files.append(plots.plot_jacobian_validation(out / "jacobian_t1_t2.png", series, title=title,
                                                circle_start=meta.get("ramp_s")))
    files.append(plots.plot_circle_setup(out / "jacobian_circle.png", res.pose_t, res.poses, res.sample_c,
                                         title="the circle (Fig. 7): gripper poses (base frames) and the "
                                               "centerline vs its feature reconstruction"))
    return files
