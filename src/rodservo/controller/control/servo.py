"""The shape servo: a `Policy` of three small phases (pure, no I/O).

One call of `ShapeServo.step(obs)` per loop cycle turns the newest observation (measured
poses r_k, centerline c̄_k, features s_k) into a desired velocity command (3 per arm, m/s and
rad/s, before the central limits). Its phases, each a small object that the experiments reuse:

* `RecordTarget` (optional: the paper's V-D procedure — move to the target pose, record the
  shape, move back);
* `Explore` (small non-collinear motions, J_0 by least squares, eq. 9 with ``initial_jacobian``);
* `ServoPhase` (eq. 9-13 Broyden updates and the MPC command, eq. 15-19) → ``converged``.

While the loop holds (`hold`), no phase advances: an exploration motion is not counted as
made, a recording takes no frame, and the convergence timer starts again.

Internally commands and poses are scaled by the saturation limits: r̃ = r / v_max, so one
unit is one second of motion at full speed on that axis. That makes the Broyden updates and
the MPC weights independent of the mix of metres and radians. The poses that go with a
centerline are those measured at the frame's capture time (`Observation.r_seen`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from rodservo.controller.control.estimators import JacobianEstimator, initial_jacobian
from rodservo.controller.control.mpc import MPCController
from rodservo.controller.control.policy import Observation, Policy, StepInfo
from rodservo.errors import Fault, RodservoError

if TYPE_CHECKING:  # pragma: no cover
    from rodservo.config.schema import Config

PHASES = ("connect", "record_target", "explore", "servo", "converged", "stopped")


def shape_error_px(c: np.ndarray, c_star: np.ndarray) -> float:
    """T3 (eq. 25) reported as the mean per-point distance ‖c_i − c*_i‖ in pixels."""
    return float(np.mean(np.linalg.norm(np.asarray(c) - np.asarray(c_star), axis=1)))


@dataclass
class Target:
    """The desired shape c̄* and its features s* = f(c̄*)."""

    c: np.ndarray
    s: np.ndarray
    pose: np.ndarray | None = None  # the pose it was recorded at, when known


class MoveTo:
    """Drive the poses to `goal` at a fraction of saturation (P control, then settle)."""

    def __init__(self, goal, sat, speed=1.0, gain=2.0, tol=None, settle=3):
        self.goal = np.asarray(goal, dtype=float)
        self.sat, self.speed, self.gain = sat, speed, gain
        self.tol = np.asarray(tol if tol is not None else sat * 0.02)
        self.settle, self.count = settle, 0

    def command(self, r) -> tuple[np.ndarray, bool]:
        err = self.goal - r
        if np.all(np.abs(err) <= self.tol):
            self.count += 1
            return np.zeros_like(err), self.count >= self.settle
        self.count = 0
        v = self.gain * err
        ratio = np.max(np.abs(v) / (self.sat * self.speed))
        if ratio > 1:
            v = v / ratio
        return v, False


class RecordTarget:
    """Paper V-D: move to the target pose, record c̄* (the mean of 5 frames at rest), move back
    home. `step` returns (v, note, done); `target` is set once recorded."""

    frames = 5

    def __init__(self, target_pose, home, sat, speed, encode):
        self.home, self.sat, self.speed, self.encode = home, sat, speed, encode
        self.stage, self.mover = "to_target", MoveTo(target_pose, sat, speed)
        self._record: list[np.ndarray] = []
        self.target: Target | None = None

    def step(self, obs: Observation) -> tuple[np.ndarray, str, bool]:
        if self.stage in ("to_target", "home"):
            v, arrived = self.mover.command(obs.r)
            stage = self.stage
            if arrived and stage == "to_target":
                self.stage, self.mover = "record", None
            elif arrived:
                return v, stage, True
            return v, stage, False
        if obs.c is not None:  # stage record: average a few valid frames at rest
            self._record.append(np.asarray(obs.c, dtype=float))
        if len(self._record) >= self.frames:
            c_star = np.mean(self._record, axis=0)
            self.target = Target(c_star, np.asarray(self.encode(c_star), dtype=float), obs.r.copy())
            self.stage, self.mover = "home", MoveTo(self.home, self.sat, self.speed)
        return np.zeros_like(obs.r), "recording", False


class Explore:
    """J_0 by least squares from 2q small non-collinear motions: ± one motion per axis of
    `step_s` saturation-seconds at full speed on that axis, `settle_cycles` still, then the pair
    (Δr̃, Δs) is measured. `step` returns (v, note, J_0 or None).

    ``plus_first``: the q motions +e_i first, then the q motions −e_i (instead of ± per axis in
    turn): the first q pairs then measure every column of J once, what the check of a simulator's
    J₀ needs (`rodservo.controller.control.sim_prior`); where it is refused the −e_i motions follow
    and bring the arms back, and J₀ is the same least-squares fit over all 2q."""

    def __init__(self, sat: np.ndarray, dt: float, step_s: float, settle_cycles: int, plus_first: bool = False):
        self.sat, self.dt, self.settle_cycles = sat, dt, settle_cycles
        self.q = sat.size
        self.plan: list[np.ndarray] = []
        for i in range(self.q):
            d = np.zeros(self.q)
            d[i] = step_s
            self.plan += [d, -d]
        if plus_first:
            self.plan = self.plan[0::2] + self.plan[1::2]
        self.pairs: list[tuple[np.ndarray, np.ndarray]] = []
        self._sub: dict | None = None

    def step(self, obs: Observation) -> tuple[np.ndarray, str, np.ndarray | None]:
        zero = np.zeros(self.q)
        if self._sub is None:  # start the next motion from here
            if not self.plan:
                U = np.array([p[0] for p in self.pairs])
                Y = np.array([p[1] for p in self.pairs])
                return zero, "J0", initial_jacobian(U, Y)
            d = self.plan.pop(0)
            n_move = max(1, int(round(np.max(np.abs(d)) / self.dt)))
            self._sub = {"d": d, "left": n_move, "settle": self.settle_cycles + 1,
                         "r0": obs.r_seen / self.sat, "s0": obs.s.copy()}
        sub = self._sub
        if sub["left"] > 0:
            sub["left"] -= 1
            direction = sub["d"] / np.max(np.abs(sub["d"]))
            return direction * self.sat, f"motion {2 * self.q - len(self.plan)}", None
        if sub["settle"] > 0:
            sub["settle"] -= 1
            return zero, "settle", None
        self.pairs.append((obs.r_seen / self.sat - sub["r0"], obs.s - sub["s0"]))
        self._sub = None
        return zero, "measured", None


class ServoPhase:
    """Broyden updates (eq. 9-13) on the motion accumulated since the last update, the MPC
    command (eq. 15-19) on e = s* − s, convergence on T3 and a guard against a diverging estimate."""

    def __init__(self, cfg: Config, estimator: JacobianEstimator, target: Target, mpc: MPCController,
                 sat: np.ndarray, dt: float, obs: Observation):
        self.cfg, self.estimator, self.target, self.mpc = cfg, estimator, target, mpc
        self.sat, self.dt = sat, dt
        self.anchor = (obs.r_seen / sat, obs.s.copy())
        self.e_norm = float("nan")
        self.t3 = float("nan")
        self.below_since: float | None = None
        self.best_e = float("inf")
        self.above_since: float | None = None

    def hold(self) -> None:
        self.below_since = None  # convergence must be seen without a break

    def step(self, obs: Observation) -> tuple[np.ndarray, StepInfo, bool]:
        est = self.estimator
        info = StepInfo("servo")
        r_s = obs.r_seen / self.sat
        u_acc = r_s - self.anchor[0]
        ec = self.cfg.estimator
        if np.linalg.norm(u_acc) >= est.min_step:
            res = est.update(u_acc, obs.s - self.anchor[1])
            info.updated, info.skip_reason = res.applied, res.reason
            self.anchor = (r_s, obs.s.copy())
        e = self.target.s - obs.s
        self.e_norm = info.e_norm = float(np.linalg.norm(e))
        # a diverging estimate drives the error up: stop instead of chasing it
        self.best_e = min(self.best_e, self.e_norm)
        if self.e_norm > ec.divergence_factor * self.best_e:
            if self.above_since is None:
                self.above_since = obs.t
            elif obs.t - self.above_since > ec.divergence_s:
                raise Fault(f"feature error diverging: ‖e‖ {self.e_norm:.3g} > {ec.divergence_factor:g} × its best "
                            f"{self.best_e:.3g} for {ec.divergence_s:g} s", "estimator")
        else:
            self.above_since = None
        self.t3 = info.t3 = shape_error_px(obs.c, self.target.c)
        info.cond = est.condition
        cc = self.cfg.convergence  # converged: T3 below threshold for hold_s
        if self.t3 <= cc.t3_px:
            if self.below_since is None:
                self.below_since = obs.t
            if obs.t - self.below_since >= cc.hold_s:
                info.phase = "converged"
                return np.zeros_like(self.sat), info, True
        else:
            self.below_since = None
        u = self.mpc.command(est.J, e)  # scaled increment per cycle
        return u * self.sat / self.dt, info, False


class ShapeServo(Policy):
    """Observation → desired velocity, through record_target → explore → servo → converged.

    A sequence of shapes (`sequence`: targets and poses to record them at, in order): every pose
    is recorded first (each from home and back), then J_0 once, then each shape is servoed to its
    own convergence in turn, the Jacobian estimate carried from one to the next; ``segment`` is
    the index of the shape being servoed. `target_check(target)` (optional) says why a target
    cannot be trusted ('' when it can): the servo then holds instead of servoing blind.

    J_0: with a `prior` (the feature model's `JacobianPrior`) and ``estimator.initial: prior``, the
    first valid observation asks it for the Jacobian at the current pose and shape; where the data
    covers it, servoing starts at once, else (and with ``initial: explore``) the servo explores.
    With a `sim_prior` (callable (r, c̄) → J_sim, the simulator's Jacobian through an estimated
    pose → pixel map: `rodservo.learning.sim_prior.sim_prior_for`) and no data prior, J_sim is taken
    at the first valid observation, the exploration makes its +e_i motions first, and after those q
    J_sim is used where they confirm it (`sim_prior.check_sim_jacobian`), else the exploration goes on
    (``j0``: 'sim' or 'explore'; ``sim_prior_check``: the verdict's line)."""

    name = "servo"

    def __init__(self, cfg: Config, features_encode, target: Target | None = None,
                 target_pose: np.ndarray | None = None, estimator: str | None = None, *, sequence=None,
                 target_check=None, prior=None, sim_prior=None):
        self.cfg = cfg
        self.encode = features_encode
        self.dt = 1.0 / cfg.loop.rate_hz
        self.sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
        self.q = self.sat.size
        self.home = np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float)
        self.kind = estimator or cfg.estimator.kind
        self.target_check = target_check
        self.prior = prior if cfg.estimator.initial == "prior" else None
        self.j0_source: str | None = None  # 'prior' or 'explore', once J_0 is there
        self.J0: np.ndarray | None = None
        self.prior_support = ""  # the prior's verdict at the start pose (one line)
        self.sim_prior = sim_prior if cfg.estimator.initial == "prior" else None
        self.J_sim: np.ndarray | None = None
        self.sim_check = None  # SimPriorCheck, once made
        self.sim_prior_note = ""  # why there is no J_sim, when it failed
        self.mpc = MPCController(cfg.mpc.horizon, cfg.mpc.alpha, cfg.mpc.rho, cfg.mpc.q, self.q,
                                 cfg.mpc.coefficients)
        self.estimator: JacobianEstimator | None = None
        if sequence is not None:
            self.retarget(sequence=sequence)
        else:
            self.retarget(target, target_pose)

    def retarget(self, target: Target | None = None, target_pose: np.ndarray | None = None, *,
                 sequence=None) -> None:
        """Start over with a new target (recorded at `target_pose` when `target` is None), or a
        sequence: a list whose items are `Target`s or poses to record them at."""
        items = list(sequence) if sequence is not None else [target if target is not None else target_pose]
        self.targets: list[Target | None] = [t if isinstance(t, Target) else None for t in items]
        self._poses = [None if isinstance(t, Target) else np.asarray(t, dtype=float) for t in items]
        self.target_pose = self._poses[0]
        self.segment = 0
        self.segments: list[dict] = []
        self.servo_started_at: float | None = None
        self.work_started_at: float | None = None  # when the recording ended (None: no shape to record)
        self.converged_at: float | None = None
        self.reached_at: float | None = None  # start of the final below-threshold stretch (of the last shape)
        self._servo: ServoPhase | None = None
        self._explore: Explore | None = None
        self._record: RecordTarget | None = None
        self._check_done = -1
        self._next_record()

    def _next_record(self) -> None:
        """Record the next shape whose pose is given, or (none left) explore."""
        pending = [i for i, t in enumerate(self.targets) if t is None]
        if pending:
            self._recording = pending[0]
            self._phase = "record_target"
            self._record = RecordTarget(self._poses[pending[0]], self.home, self.sat, self.cfg.target.record_speed,
                                        self.encode)
        else:
            self._start_explore()

    def _start_explore(self) -> None:
        ex = self.cfg.estimator.exploration
        self._explore = Explore(self.sat, self.dt, ex.step_s, ex.settle_cycles,
                                plus_first=self.sim_prior is not None and self.prior is None)
        self._phase = "explore"

    # -- what the loop and the status read ---------------------------------------------
    @property
    def target(self) -> Target | None:
        if self._phase == "record_target":
            return None
        return self.targets[min(self.segment, len(self.targets) - 1)]

    @property
    def phase(self) -> str:
        return self._phase

    @property
    def t3(self) -> float:
        return self._servo.t3 if self._servo is not None else float("nan")

    @property
    def e_norm(self) -> float:
        return self._servo.e_norm if self._servo is not None else float("nan")

    def scaled(self, r: np.ndarray) -> np.ndarray:
        return np.asarray(r, dtype=float) / self.sat

    @property
    def done(self) -> bool:
        return self._phase == "converged"

    def outcome(self) -> tuple[str, str]:
        if len(self.targets) > 1:
            return "converged", f"{len(self.targets)} shapes, the last at T3 {self.t3:.2f} px"
        return "converged", f"T3 {self.t3:.2f} px"

    def time_limit_reason(self, seconds: float) -> str:
        more = f" (shape {self.segment + 1} of {len(self.targets)})" if len(self.targets) > 1 else ""
        return f"not converged within {seconds:g} s{more}"

    def summary(self) -> dict:
        est = self.estimator
        servo_time = None
        if self.servo_started_at is not None and self.converged_at is not None:
            servo_time = self.converged_at - self.servo_started_at
        out = {"estimator": self.kind, "servo_time_s": servo_time, "j0": self.j0_source,
               "prior_support": self.prior_support or None,
               "sim_prior_check": self.sim_check.line() if self.sim_check is not None else self.sim_prior_note or None,
               "jacobian_updates": est.updates if est else 0, "jacobian_fallbacks": est.fallbacks if est else 0,
               "jacobian_skipped": dict(est.skipped) if est else {},
               "jacobian_condition": est.condition if est else None}
        if len(self.targets) > 1:
            out["segments"] = self.segments
        return out

    # -- the step ---------------------------------------------------------------------
    def hold(self, obs: Observation, reason: str) -> StepInfo:
        if self._servo is not None:
            self._servo.hold()
        return StepInfo(self._phase, note="hold")

    def step(self, obs: Observation) -> tuple[np.ndarray, StepInfo]:
        """Desired velocity (m/s, rad/s) for this cycle, and what happened."""
        zero = np.zeros(self.q)
        if self._phase == "record_target":
            v, note, done = self._record.step(obs)
            if self._record.target is not None:
                self.targets[self._recording] = self._record.target
            if done:
                self._next_record()
                if self._phase != "record_target":  # every shape recorded, the arms home: the work starts
                    self.work_started_at = obs.t
            if len(self.targets) > 1:
                note = f"shape {self._recording + 1}/{len(self.targets)}: {note}"
            return v, StepInfo("record_target", note=note)
        if obs.c is None or obs.s is None:
            return zero, StepInfo(self._phase, note="no valid observation: hold")
        why = self._untrusted_target()
        if why:
            return zero, StepInfo(self._phase, note="target check", hold=why)
        if self._phase == "explore":
            J0, source = self._prior_j0(obs), "prior"
            if J0 is None:
                J0, source = self._sim_j0(obs), "sim"
            if J0 is None:
                v, note, J0 = self._explore.step(obs)
                if J0 is None:
                    return v, StepInfo("explore", note=note)
                source = "explore"
            self.estimator = JacobianEstimator.from_config(self.kind, J0, self.cfg.estimator)
            self.j0_source, self.J0 = source, np.array(J0, dtype=float)
            self._start_servo(obs)
        if self._phase == "servo":
            v, info, converged = self._servo.step(obs)
            if len(self.targets) > 1:
                info.note = f"shape {self.segment + 1}/{len(self.targets)}"
            if converged:
                self._segment_converged(obs)
                if self._phase == "servo":  # the next shape: servo on from here
                    return self.step(obs)
            return v, info
        return zero, StepInfo(self._phase)

    def _prior_j0(self, obs: Observation) -> np.ndarray | None:
        """J_0 from the data at this pose and shape, once, before any exploration motion; None
        where the data does not cover it (the servo then explores)."""
        if self.prior is None or self.prior_support or self._explore.pairs or self._explore._sub is not None:
            return None
        J0, support = self.prior.jacobian(obs.r_seen, obs.s, obs.c, saturation=self.sat)
        self.prior_support = support.line()
        if J0 is None or support.score < self.cfg.estimator.prior_min_support:
            return None
        return J0

    def _sim_j0(self, obs: Observation) -> np.ndarray | None:
        """J_sim once the first q exploration motions confirm it; None until then, and for good when they
        refuse it (the exploration then goes on). J_sim itself is taken at the first observation."""
        if self.sim_prior is None or self.prior is not None or self.sim_check is not None or self.sim_prior_note:
            return None
        ex = self._explore
        if self.J_sim is None:
            if ex.pairs or ex._sub is not None:
                return None
            try:
                self.J_sim = np.asarray(self.sim_prior(obs.r_seen, obs.c), dtype=float)
            except (RodservoError, ValueError, ArithmeticError, np.linalg.LinAlgError) as e:
                # the simulator cannot hold the rod there, or the map does not fit: explore, and say why
                self.sim_prior_note = f"no J_sim ({type(e).__name__}: {e}): explored"
            return None
        if len(ex.pairs) < self.q or ex._sub is not None:
            return None
        from rodservo.controller.control.sim_prior import check_sim_jacobian

        U = np.array([p[0] for p in ex.pairs[:self.q]])
        Y = np.array([p[1] for p in ex.pairs[:self.q]])
        self.sim_check = check_sim_jacobian(self.J_sim, U, Y)
        return self.J_sim if self.sim_check.accepted else None

    def _untrusted_target(self) -> str:
        """Each shape's check, once, before it is servoed to ('' = fine)."""
        if self.target_check is None or self._check_done >= self.segment:
            return ""
        why = self.target_check(self.target)
        if not why:
            self._check_done = self.segment
        return why

    def _start_servo(self, obs: Observation) -> None:
        self._phase = "servo"
        self.servo_started_at = obs.t
        self._servo = ServoPhase(self.cfg, self.estimator, self.target, self.mpc, self.sat, self.dt, obs)

    def _segment_converged(self, obs: Observation) -> None:
        self.converged_at = obs.t
        self.reached_at = self._servo.below_since
        self.segments.append({"shape": self.segment, "started_s": self.servo_started_at, "reached_s": self.reached_at,
                              "converged_s": obs.t, "final_t3_px": self._servo.t3})
        if self.segment + 1 < len(self.targets):
            self.segment += 1
            self._start_servo(obs)
        else:
            self._phase = "converged"
