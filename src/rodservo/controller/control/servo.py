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

from typing import TYPE_CHECKING

import numpy as np

from rodservo.controller.control.estimators import JacobianEstimator, initial_jacobian
from rodservo.controller.control.mpc import MPCController
from rodservo.controller.control.policy import Observation, Policy, StepInfo, Target
from rodservo.errors import Fault, RodservoError

if TYPE_CHECKING:  # pragma: no cover
    from rodservo.config.schema import Config
    from rodservo.controller.control.sim_prior import StepsCheck, StepsVerdict

PHASES = ("connect", "record_target", "explore", "servo", "converged", "stopped")


def shape_error_px(c: np.ndarray, c_star: np.ndarray) -> float:
    """T3 (eq. 25) reported as the mean per-point distance ‖c_i − c*_i‖ in pixels."""
    return float(np.mean(np.linalg.norm(np.asarray(c) - np.asarray(c_star), axis=1)))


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

    def __init__(self, target_pose, home, sat, speed, encode) -> None:
        self.home, self.sat, self.speed, self.encode = home, sat, speed, encode
        self.stage = "to_target"
        self.mover: MoveTo | None = MoveTo(target_pose, sat, speed)  # None while recording
        self._record: list[np.ndarray] = []
        self.target: Target | None = None

    def step(self, obs: Observation) -> tuple[np.ndarray, str, bool]:
        if self.stage in ("to_target", "home"):
            assert self.mover is not None  # the stages that move have one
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
    turn): the first q pairs then measure every column of J once, enough for a J₀ that the servo's
    first steps confirm or refuse (`rodservo.controller.control.sim_prior`); where it is refused the
    −e_i motions follow and bring the arms back, and J₀ is the least-squares fit over every pair.
    ``signs`` (±1 per axis, default +1): each axis's pair the other way round (its −e_i motion first:
    toward where the arms came from, after a refused trial). ``seen`` keeps (pose at the frame's
    capture time, centerline) at the end of each motion."""

    def __init__(self, sat: np.ndarray, dt: float, step_s: float, settle_cycles: int, plus_first: bool = False,
                 signs=None):
        self.sat, self.dt, self.settle_cycles = sat, dt, settle_cycles
        self.q = sat.size
        signs = np.ones(self.q) if signs is None else np.where(np.asarray(signs, dtype=float) < 0, -1.0, 1.0)
        self.plan: list[np.ndarray] = []
        for i in range(self.q):
            d = np.zeros(self.q)
            d[i] = step_s * signs[i]
            self.plan += [d, -d]
        if plus_first:
            self.plan = self.plan[0::2] + self.plan[1::2]
        self.pairs: list[tuple[np.ndarray, np.ndarray]] = []
        self.seen: list[tuple[np.ndarray, np.ndarray]] = []
        self._sub: dict | None = None

    @property
    def between_motions(self) -> bool:
        return self._sub is None

    def step(self, obs: Observation) -> tuple[np.ndarray, str, np.ndarray | None]:
        assert obs.s is not None  # the servo explores on usable observations only (it holds on the others)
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
        if obs.c is not None:
            self.seen.append((np.asarray(obs.r_seen, dtype=float).copy(), np.asarray(obs.c, dtype=float).copy()))
        self._sub = None
        return zero, "measured", None


class ServoPhase:
    """Broyden updates (eq. 9-13) on the motion accumulated since the last update, the MPC
    command (eq. 15-19) on e = s* − s, convergence on T3 and a guard against a diverging estimate."""

    def __init__(self, cfg: Config, estimator: JacobianEstimator, target: Target, mpc: MPCController,
                 sat: np.ndarray, dt: float, obs: Observation):
        assert obs.s is not None  # the servo starts on a usable observation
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
        assert obs.c is not None and obs.s is not None  # the servo steps on usable observations only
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
        self.t3 = info.t3 = shape_error_px(obs.c, self.target.c)
        cc = self.cfg.convergence  # converged: T3 below threshold for hold_s
        # a diverging estimate drives the error up: stop instead of chasing it. Counted only while the shape is
        # outside the convergence threshold: at the target ‖e‖ is noise, and noise of a few times the smallest
        # noise seen (a long hold, a sequence's shared shape) is no divergence
        self.best_e = min(self.best_e, self.e_norm)
        if self.e_norm > ec.divergence_factor * self.best_e and self.t3 > cc.t3_px:
            if self.above_since is None:
                self.above_since = obs.t
            elif obs.t - self.above_since > ec.divergence_s:
                raise Fault(f"feature error diverging: ‖e‖ {self.e_norm:.3g} > {ec.divergence_factor:g} × its best "
                            f"{self.best_e:.3g} for {ec.divergence_s:g} s", "estimator")
        else:
            self.above_since = None
        info.cond = est.condition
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

    J_0 (``estimator.initial: prior``), in this order:

    1. the feature model's data prior (`prior`, a `JacobianPrior`), asked at the first valid
       observation for the Jacobian at the current pose and shape; where the data covers it,
       servoing starts at once with it (``j0`` 'prior');
    2. else, with a `sim_prior` (a model made in simulation: callable (r, c̄, frames=()) → J_sim, the
       simulator's Jacobian through a camera fitted to the frames, `rodservo.learning.sim_prior.sim_prior_for`):
       J_sim at the first valid observation, and servoing starts at once with it, on trial: the MPC's
       first steps are checked (`rodservo.controller.control.sim_prior.StepsCheck`: the features' measured
       change against J_sim's prediction) and J_sim kept where they confirm it (``j0`` 'sim'); where they
       refuse it the servo stops and explores;
    3. the exploration (from where the refused steps ended) makes its q motions ±e_i first; after them the
       simulator's J_0 is tried on the servo's first steps again, through the camera refitted on those
       motions' frames too, where it predicts every motion made (``j0`` 'sim_motions': J_0 from 6 motions
       and the simulator's structure, where the first frame could not pin the camera down);
    4. else, and without a simulator prior, J_0 is the least-squares fit over every motion made (the
       paper's 2q motions, and a refused trial's: ``j0`` 'explore'), used without a trial. (A J_0 fitted on
       the q motions +e_i alone was tried too: confirmed by its first steps, it still let BFGS diverge in 4
       of 20 runs, a forward difference's error in the directions the steps did not take: not used.)

    ``estimator.initial: explore``, and a model whose data prior does not cover the start pose, explore
    as the paper does (2q motions, ± per axis). A trial keeps the arms within ± ``exploration.step_s`` of
    where it began on every axis (what an exploration motion makes); after a refused first trial the
    exploration starts where it ended, each axis's first motion back toward where it began, so until J_0
    is settled no axis leaves the start pose by more than 2 step_s (the first trial, a motion back, a
    second trial); every command passes the central limits. ``j0_why`` says in one line what J_0 was and
    why (why no prior was used, and where the reason is the data, what to collect); ``j0_checks`` has each
    trial's verdict. `prior_note` (from the session) says why there is no data prior, where there is none."""

    name = "servo"

    def __init__(self, cfg: Config, features_encode, target: Target | None = None,
                 target_pose: np.ndarray | None = None, estimator: str | None = None, *, sequence=None,
                 target_check=None, prior=None, sim_prior=None, prior_note: str = ""):
        self.cfg = cfg
        self.encode = features_encode
        self.dt = 1.0 / cfg.loop.rate_hz
        self.sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
        self.q = self.sat.size
        self.home = np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float)
        self.kind = estimator or cfg.estimator.kind
        self.target_check = target_check
        self.initial = cfg.estimator.initial
        self.prior = prior if self.initial == "prior" else None
        self.j0_source: str | None = None  # 'prior', 'sim', 'sim_motions' or 'explore', once J_0 is there
        self.J0: np.ndarray | None = None
        self.j0_why = ""  # what J_0 is and why, one line
        self.prior_support = ""  # the prior's verdict at the start pose (one line)
        self._support = None  # ... and the PriorSupport itself
        self.prior_note = prior_note  # why there is no data prior ('' = there is one, or none was asked for)
        self.sim_prior = sim_prior if self.initial == "prior" and prior is None else None
        self.J_sim: np.ndarray | None = None
        self.sim_view = ""  # the camera fitted for J_sim (one line)
        self.sim_prior_note = ""  # why there is no J_sim, when it failed
        self.j0_checks: list = []  # the trials' verdicts (StepsVerdict)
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
        self._trial: StepsCheck | None = None  # while the servo's first steps try a J_0
        self._trial_pairs: list[tuple[np.ndarray, np.ndarray]] = []  # (ũ, y) the refused trials measured
        self._trial_frames: list[tuple[np.ndarray, np.ndarray]] = []  # (r, c̄) at their ends
        self._tried_after_motions = False
        self._settle = 0
        self._first_frame: tuple[np.ndarray, np.ndarray] | None = None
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
        self._explore = Explore(self.sat, self.dt, ex.step_s, ex.settle_cycles, plus_first=self.sim_prior is not None)
        self._phase = "explore"

    @property
    def _exploration(self) -> Explore:
        """The exploration: there from the end of the recording on (every phase but record_target)."""
        assert self._explore is not None
        return self._explore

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
        first_check = next((c.line() for c in self.j0_checks if c.source == "sim"), None)
        out = {"estimator": self.kind, "servo_time_s": servo_time, "j0": self.j0_source,
               "j0_why": self.j0_why or self._why_not_yet() or None,
               "j0_checks": [c.as_dict() | {"line": c.line()} for c in self.j0_checks],
               "prior_support": self.prior_support or None,
               "sim_prior_check": self.sim_prior_note or first_check,
               "sim_view": self.sim_view or None,
               "explore_motions": len(self._explore.pairs) if self._explore is not None else 0,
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
            record = self._record
            assert record is not None  # the phase has one
            v, note, done = record.step(obs)
            if record.target is not None:
                self.targets[self._recording] = record.target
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
            if self._settle > 0:  # after a refused trial: the arms come to rest before the next motion
                self._settle -= 1
                return zero, StepInfo("explore", note="settle")
            J0, source = self._prior_j0(obs), "prior"
            if J0 is None:
                J0, source = self._candidate_j0(obs)
            if J0 is None:
                v, note, J0 = self._exploration.step(obs)
                if J0 is None:
                    return v, StepInfo("explore", note=note)
                source = "explore"
                J0 = self._explored_j0()
            self.estimator = JacobianEstimator.from_config(self.kind, J0, self.cfg.estimator)
            self.j0_source, self.J0 = source, np.array(J0, dtype=float)
            self._start_servo(obs)
            if source in ("sim", "sim_motions"):
                from rodservo.controller.control.sim_prior import StepsCheck

                target = self.target
                assert target is not None  # every shape recorded (the servo started on it just above)
                self._trial = StepsCheck(self.J0, obs.r_seen / self.sat, obs.s, target.s,
                                         self.cfg.estimator.exploration.step_s, source, dt=self.dt)
            else:
                self.j0_why = self._why(source)
        if self._phase == "servo":
            if self._trial is not None and not self._trial_step(obs):
                return zero, StepInfo("explore", note=f"J0 ({self.j0_source}) refused by the servo's first steps")
            assert self._servo is not None  # the phase has one
            v, info, converged = self._servo.step(obs)
            if self._trial is not None:
                if converged:  # reached before the steps could tell: the J_0 that got it there stays
                    self._trial_verdict(self._trial.verdict(), converged=True)
                else:
                    v = self._trial.limit_command(v / self.sat * self.dt, obs.r / self.sat) * self.sat / self.dt
            if len(self.targets) > 1:
                info.note = f"shape {self.segment + 1}/{len(self.targets)}"
            if converged:
                self._segment_converged(obs)
                if self._phase == "servo":  # the next shape: servo on from here
                    return self.step(obs)
            return v, info
        return zero, StepInfo(self._phase)

    # -- J_0 ----------------------------------------------------------------------------
    def _prior_j0(self, obs: Observation) -> np.ndarray | None:
        """J_0 from the data at this pose and shape, once, before any exploration motion; None
        where the data does not cover it (the servo then explores)."""
        ex = self._exploration
        if self.prior is None or self.prior_support or ex.pairs or not ex.between_motions:
            return None
        J0, support = self.prior.jacobian(obs.r_seen, obs.s, obs.c, saturation=self.sat)
        self.prior_support = support.line()
        self._support = support
        if J0 is None or support.score < self.cfg.estimator.prior_min_support:
            return None
        return J0

    def _candidate_j0(self, obs: Observation) -> tuple[np.ndarray | None, str]:
        """A J_0 to try on the servo's first steps, where there is one to try now (class docstring, 2-3)."""
        ex = self._exploration
        if self.initial != "prior" or not ex.between_motions:
            return None, ""
        if self.sim_prior is not None and self.J_sim is None and not self.sim_prior_note and not ex.pairs:
            self._first_frame = (np.asarray(obs.r_seen, dtype=float).copy(), np.asarray(obs.c, dtype=float).copy())
            J, note = self._ask_sim(obs.r_seen, obs.c)
            if J is None:
                self.sim_prior_note = note
                return None, ""
            self.J_sim = J
            return J, "sim"
        if self._tried_after_motions or len(ex.pairs) != self.q or self.J_sim is None or self._first_frame is None:
            return None, ""
        self._tried_after_motions = True  # after the q motions +e_i: the simulator's J_0 refitted, on trial
        U, Y = self._pairs()
        J, _ = self._ask_sim(*self._first_frame, frames=self._trial_frames + ex.seen)
        if J is not None:
            from rodservo.controller.control.sim_prior import prediction_error

            if np.all(prediction_error(U @ J.T, Y) < 1.0):  # it predicts every motion made: try it on the servo
                return J, "sim_motions"
        return None, ""

    def _ask_sim(self, r, c, frames=()) -> tuple[np.ndarray | None, str]:
        """(J_sim, '') or (None, why not) from the simulator prior (first frame, and `frames` to refit on)."""
        sim_prior = self.sim_prior
        assert sim_prior is not None  # asked only where there is one
        try:
            out = sim_prior(r, c, frames=frames) if frames else sim_prior(r, c)
        except (RodservoError, ValueError, ArithmeticError, np.linalg.LinAlgError) as e:
            # the simulator cannot hold the rod there, or the map does not fit: explore, and say why
            return None, f"no J_sim ({type(e).__name__}: {e}): explored"
        J, view = out if isinstance(out, tuple) else (out, "")
        J = np.asarray(J, dtype=float)
        if J.ndim != 2 or J.shape[1] != self.q or not np.all(np.isfinite(J)):
            return None, f"no J_sim (a {J.shape} Jacobian, not finite or not p × {self.q}): explored"
        if view:
            self.sim_view = view
        return J, ""

    def _pairs(self) -> tuple[np.ndarray, np.ndarray]:
        pairs = self._exploration.pairs + self._trial_pairs
        return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])

    def _explored_j0(self) -> np.ndarray:
        """The least-squares J_0 over every motion made: the exploration's and the refused trials' (data too)."""
        U, Y = self._pairs()
        return initial_jacobian(U, Y)

    def _trial_step(self, obs: Observation) -> bool:
        """Feed the trial; False where it refused J_0 (the servo stops and explores)."""
        assert self._trial is not None and obs.s is not None  # a trial on, a usable observation
        verdict = self._trial.observe(obs.r_seen / self.sat, obs.s)
        if verdict is None:
            return True
        if not verdict.accepted:  # its last frame: a view of the rod elsewhere, for the camera's refit
            self._trial_frames.append((np.asarray(obs.r_seen, dtype=float).copy(),
                                       np.asarray(obs.c, dtype=float).copy()))
        self._trial_verdict(verdict)
        return verdict.accepted

    def _trial_verdict(self, verdict: StepsVerdict, converged: bool = False) -> None:
        trial, self._trial = self._trial, None
        assert trial is not None and self.j0_source is not None  # a trial of a J_0 was on
        self.j0_checks.append(verdict)
        if verdict.accepted or converged:
            self.j0_why = self._why(self.j0_source, verdict if verdict.accepted else None)
            if not verdict.accepted:
                self.j0_why += " (the target was reached before its first steps could tell)"
            return
        # refused: its motion is data too (the exploration's least squares takes it)
        r_end, s_end = trial.track[-1]
        self._trial_pairs.append((r_end - trial.r0, s_end - trial.s0))
        self._servo, self.estimator, self.j0_source, self.J0 = None, None, None, None
        self.servo_started_at = None
        self._phase = "explore"
        self._settle = self.cfg.estimator.exploration.settle_cycles + 1
        if not self._exploration.pairs:  # the first trial: explore from where it ended, each axis's first motion back
            ex = self.cfg.estimator.exploration  # toward where it began (no axis beyond ± step_s of the start then)
            self._explore = Explore(self.sat, self.dt, ex.step_s, ex.settle_cycles, plus_first=True,
                                    signs=-(r_end - trial.r0))

    # -- why J_0 is what it is (issue: say why a prior was not used, and what to collect) --------------
    def _why(self, source: str, verdict=None) -> str:
        checks = "; ".join(f"{c.source} refused (prediction error {c.error:.2f})" for c in self.j0_checks
                           if not c.accepted)
        conf = f", confirmed by the servo's first steps (prediction error {verdict.error:.2f} < 1)" if verdict else ""
        if source == "prior":
            return f"the model's data prior ({self.prior_support})"
        if source == "sim":
            return f"the simulator's, through the {self.sim_view or 'camera fitted to the first frame'}{conf}"
        if source == "sim_motions":
            return (f"the simulator's, through the camera refitted on the first frame and {self.q} exploration "
                    f"motions{conf}; before: {checks}")
        motions = len(self._exploration.pairs) + len(self._trial_pairs)
        what = f"the exploration's least-squares fit over {motions} motions (the paper's procedure)"
        return f"{what}; no prior used: {self._why_no_prior()}" + (f"; {checks}" if checks else "")

    def _why_not_yet(self) -> str:
        return f"no J0 yet; {self._why_no_prior()}" if self.j0_source is None and self._phase != "record_target" else ""

    def _why_no_prior(self) -> str:
        """Why no prior gave J_0, and (where the data is the reason) what to collect."""
        if self.initial == "explore":
            return "estimator.initial is 'explore' (the paper's procedure; 'prior' uses the model's data prior)"
        if self.prior is not None:
            sup, line = self._support, self.prior_support or "not asked"
            need = self.cfg.estimator.prior_min_support
            if sup is not None and need > 1.0 and sup.score >= 1.0:  # the user asked for more than the data's limits
                return (f"the data prior's support at the start pose, {sup.score:.2f}, is below "
                        f"estimator.prior_min_support {need:g} ({line})")
            return f"the data prior does not cover the start pose ({line}); {prior_advice(sup)}"
        if self.sim_prior_note:
            return f"the simulator's J0 could not be made ({self.sim_prior_note})"
        if self.sim_prior is not None:
            refused = [c for c in self.j0_checks if not c.accepted and c.source.startswith("sim")]
            if refused and all(c.inconclusive for c in refused):  # no evidence against it: say so, not 'the rig'
                return (f"the simulator's J0 was not confirmed by the servo's first steps ({refused[-1].reason}: they "
                        f"end at ± exploration.step_s, too short a motion here to judge J0 against the features' "
                        f"noise; no evidence against it); explored instead, as without a prior")
            if refused:
                view = f" ({self.sim_view})" if self.sim_view else ""
                return (f"the simulator's J0 was refused by the servo's first steps ({refused[-1].reason}): the rig "
                        f"differs from the simulation more than the fitted camera{view} covers (check rod.length, the "
                        f"start poses and the perception settings); {COLLECT_FOR_PRIOR}")
            return "the simulator's J0 was not tried"
        return self.prior_note or "the model has no data prior"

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
        target = self.target
        assert self.estimator is not None and target is not None  # J_0 made, every shape recorded
        self._servo = ServoPhase(self.cfg, self.estimator, target, self.mpc, self.sat, self.dt, obs)

    def _segment_converged(self, obs: Observation) -> None:
        assert self._servo is not None  # a shape converged under it
        self.converged_at = obs.t
        self.reached_at = self._servo.below_since
        self.segments.append({"shape": self.segment, "started_s": self.servo_started_at, "reached_s": self.reached_at,
                              "converged_s": obs.t, "final_t3_px": self._servo.t3})
        if self.segment + 1 < len(self.targets):
            self.segment += 1
            self._start_servo(obs)
        else:
            self._phase = "converged"


COLLECT_FOR_PRIOR = ("a short collection gives the model a data prior: 'rodservo collect --samples 3000 --out DATA' "
                     "(5 minutes of arm motion from the start pose), then 'rodservo train --data DATA --init MODEL'")


def prior_advice(support) -> str:
    """What to collect so the data prior covers the start pose, from its `PriorSupport` verdict there."""
    reason = getattr(support, "reason", "") or ""
    if reason.startswith("outside the data"):
        return ("the data has no samples around the start pose and shape: collect there ('rodservo collect --samples "
                "3000 --out DATA' walks from the start pose; 'rodservo train --data DIR' on the old and the new "
                "folders together, or --resume into the model's data folder)")
    if reason.startswith("fit residual"):
        return ("the data around the start pose holds more than one smooth shape (a snap-through between branches "
                "near it): collect more there ('rodservo collect --samples 3000 --out DATA' from the start pose), "
                "with the rod buckled as it lies now")
    if "another branch" in reason:
        return ("the rod in view is not the data's shape at this pose: buckled the other way than during the "
                "collection (buckle it as it lay then, or collect with it this way: 'rodservo collect --samples 3000 "
                "--out DATA' from the start pose), or seen otherwise (perception settings changed since the "
                "collection: run with the ones it was collected with, or collect again with the new ones)")
    if reason:
        return f"collect around the start pose ('rodservo collect --samples 3000 --out DATA'): {reason}"
    return "collect around the start pose ('rodservo collect --samples 3000 --out DATA')"
