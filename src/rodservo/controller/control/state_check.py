"""Measured states that cannot be true stop the arms.

The loop's read step (`rodservo.observer.Observer`) hands every `RobotState` to one
`StateCheck` before anything is computed from it. Each arm's state must be one that its
controller, moved only by the commands rodservo sent, could report:

* **its clock**: the controller's time stamp never goes back; between two states it advances
  about as the host's clock does (no jump ahead by more than `max_state_age_s`), and over
  `RATE_WINDOW_S` it runs at the host's rate within `RATE_BOUNDS` — a clock that steps or runs
  at another rate is a restarted or replaced controller, or a broken link;
* **its age**: the time stamp lags the host's clock by at most `max_state_age_s` more than the
  freshest state of this run (`robot.max_state_age_s`): a state that old no longer says where
  the arm is (a congested network, a stalled controller or worker);
* **its motion**: between two states the pose moves at most what the saturation allows in the
  time between them (`SPEED_FACTOR` × saturation, plus `robot.pose_jump_m` / `robot.pose_jump_rad`): no command
  rodservo sends moves an arm faster, so a jump is a bad encoder, a re-homed controller or another
  controller answering at this address;
* **its place**: the pose lies inside the arm's workspace box, within the overshoot that stopping
  from the saturation allows (`box_margin`): an arm found outside its box mid-run is stopped,
  never servoed back.

The first state after the check is made has nothing to compare with but the box. Every verdict
is a one-line reason naming the arm, what was measured and the bound ('' when the state is
plausible); the loop stops every arm on it (exit 1).

Pure and I/O-free: it sees only the states and the host times of their reads.
"""
from __future__ import annotations

import collections
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from rodservo.config.schema import Config
    from rodservo.controller.control.limits import Limits, Tolerance


class ArmReading(Protocol):
    """What the check reads of one arm's state (`rodservo.drivers.base.ArmState` is one); read only."""

    @property
    def name(self) -> str: ...

    @property
    def pose(self) -> np.ndarray: ...  # x [m], y [m], theta [rad]

    @property
    def timestamp(self) -> float: ...  # the controller's own time stamp [s]


class StateReading(Protocol):
    """What the check reads of a read of every arm (`rodservo.drivers.base.RobotState` is one); read only."""

    @property
    def arms(self) -> Sequence[ArmReading]: ...

    @property
    def t_read(self) -> float: ...  # the host's clock at the read [s]


SPEED_FACTOR = 1.5  # a measured speed above this multiple of the saturation is no command's doing
RATE_WINDOW_S = 3.0  # the controller's clock rate is judged over at least this much host time ...
RATE_BOUNDS = (0.9, 1.1)  # ... and must lie within these multiples of the host's rate
STEP_BACK_TOLERANCE_S = 1e-6  # time stamps are doubles: equal ones are the same state


@dataclass(frozen=True)
class StateBounds:
    """The bounds of `StateCheck`, per arm (rows: arms)."""

    arm_names: tuple[str, ...]
    speed: np.ndarray  # (n, 2): the largest plausible linear [m/s] and angular [rad/s] speed
    jump_tolerance: tuple[float, float]  # [m], [rad]: added to speed × time between states
    box_lo: np.ndarray  # (n, 3) workspace box, base frames
    box_hi: np.ndarray
    box_margin: np.ndarray  # (n, 3): how far outside the box an arm may be measured
    max_age_s: float

    @classmethod
    def from_config(cls, cfg: Config, limits: Limits | None = None, tolerance: Tolerance | None = None) -> StateBounds:
        """The bounds for `cfg`'s arms. The box margin is the driver's workspace tolerance plus what
        stopping from the saturation can overshoot: the look-ahead's travel (`limits.lookahead_s`,
        the longest a command stays in force) and the braking distance v²/2a."""
        arms = cfg.robot.arms
        sat = np.array([a.saturation for a in arms], dtype=float)
        acc = np.array([a.acceleration for a in arms], dtype=float)
        speed = np.column_stack([np.hypot(sat[:, 0], sat[:, 1]), sat[:, 2]]) * SPEED_FACTOR
        lookahead = float(limits.lookahead_s) if limits is not None else 2.0 / cfg.loop.rate_hz
        tol = np.asarray(tolerance.workspace if tolerance is not None else (0.001, 0.001, 0.01), dtype=float)
        v = sat  # per axis: x, y [m/s], theta [rad/s]
        a = np.column_stack([acc[:, 0], acc[:, 0], acc[:, 1]])
        margin = tol[None, :] + v * lookahead + v * v / (2.0 * a)
        return cls(arm_names=tuple(a.name for a in arms), speed=speed,
                   jump_tolerance=(float(cfg.robot.pose_jump_m), float(cfg.robot.pose_jump_rad)),
                   box_lo=np.array([a.workspace_min for a in arms], dtype=float),
                   box_hi=np.array([a.workspace_max for a in arms], dtype=float), box_margin=margin,
                   max_age_s=float(cfg.robot.max_state_age_s))


def _duration(seconds: float) -> str:
    return f"{seconds:.3f} s" if seconds >= 1.0 else f"{seconds * 1000:.1f} ms"


class _ArmTrack:
    __slots__ = ("pose", "ts", "t", "base_offset", "rate", "age_max")

    def __init__(self) -> None:
        self.pose: np.ndarray | None = None
        self.ts = math.nan  # the controller time stamp of the last state
        self.t = math.nan  # the host time of its read
        self.base_offset = math.inf  # min over the run of (host read time - time stamp)
        self.rate: collections.deque = collections.deque()  # (host time, time stamp) for the clock's rate
        self.age_max = 0.0  # the largest age seen [s]


class StateCheck:
    """Judges each `RobotState` against the previous one (see module docstring)."""

    def __init__(self, bounds: StateBounds):
        self.bounds = bounds
        self._arms = [_ArmTrack() for _ in bounds.arm_names]
        self.ages: list[list[float]] = [[] for _ in bounds.arm_names]  # per arm, each state's age [s]

    def check(self, state: StateReading) -> str:
        """'' when every arm's state is plausible; else the first reason (one line)."""
        t = float(state.t_read)
        for i, arm in enumerate(state.arms[:len(self._arms)]):
            reason = self._check_arm(i, arm, t)
            if reason:
                return f"arm '{arm.name}': {reason}"
        return ""

    def age_summary(self) -> dict:
        """Per arm: the state's age beyond the freshest of the run [s], p50 / p99 / max (the summary's)."""
        out = {}
        for name, ages in zip(self.bounds.arm_names, self.ages, strict=True):
            a = np.asarray(ages, dtype=float)
            out[name] = None if a.size == 0 else {"p50": float(np.percentile(a, 50)),
                                                  "p99": float(np.percentile(a, 99)), "max": float(a.max())}
        return {"bound_s": self.bounds.max_age_s, "arms": out}

    def _check_arm(self, i: int, arm: ArmReading, t: float) -> str:
        b, k = self.bounds, self._arms[i]
        pose = np.asarray(arm.pose, dtype=float)
        ts = float(arm.timestamp)
        if not math.isfinite(ts):
            return f"controller time stamp not a number ({ts!r}); its state cannot be placed in time"
        if not np.all(np.isfinite(pose)) or pose.shape != (3,):
            return f"measured pose not finite ({list(pose)})"
        if k.pose is not None:
            dts, dt = ts - k.ts, t - k.t
            if dts < -STEP_BACK_TOLERANCE_S:
                return (f"controller clock stepped back {_duration(-dts)} (time stamp {k.ts:.3f} s, then {ts:.3f} s): "
                        f"a controller's time stamp never goes back: was the controller restarted, or does another "
                        f"controller answer at this address?")
            if dts - dt > b.max_age_s + 0.02:
                return (f"controller clock jumped {dts - dt:.3f} s ahead of the host's (its time stamp advanced "
                        f"{dts:.3f} s in {dt:.3f} s; at most robot.max_state_age_s = {b.max_age_s:g} s more allowed): "
                        f"was the controller restarted, or does another controller answer at this address?")
        offset = t - ts
        k.base_offset = min(k.base_offset, offset)
        age = offset - k.base_offset
        self.ages[i].append(age)
        k.age_max = max(k.age_max, age)
        if age > b.max_age_s:
            return (f"state stale: {age * 1000:.0f} ms late (its time stamp lags the host's clock {age * 1000:.0f} ms "
                    f"more than the freshest state of this run; at most robot.max_state_age_s = {b.max_age_s:g} s): "
                    f"it no longer says where the arm is (a congested network, a stalled controller?)")
        if not k.rate or ts != k.rate[-1][1]:  # a new state
            k.rate.append((t, ts))
        while len(k.rate) > 2 and t - k.rate[1][0] >= RATE_WINDOW_S:
            k.rate.popleft()
        if t - k.rate[0][0] >= RATE_WINDOW_S:
            ratio = (ts - k.rate[0][1]) / (t - k.rate[0][0])
            if not RATE_BOUNDS[0] <= ratio <= RATE_BOUNDS[1]:
                return (f"controller clock runs at {ratio:.2f} x the host's over the last {t - k.rate[0][0]:.1f} s "
                        f"(allowed {RATE_BOUNDS[0]:g}-{RATE_BOUNDS[1]:g}): a simulated controller that cannot keep up, "
                        f"or a broken link?")
        if k.pose is not None:
            span = max(ts - k.ts, t - k.t, 0.0)
            d_lin = float(np.hypot(pose[0] - k.pose[0], pose[1] - k.pose[1]))
            d_ang = abs(float(pose[2] - k.pose[2]))
            lin_max = b.speed[i, 0] * span + b.jump_tolerance[0]
            ang_max = b.speed[i, 1] * span + b.jump_tolerance[1]
            if d_lin > lin_max or d_ang > ang_max:
                sat_lin, sat_ang = b.speed[i] / SPEED_FACTOR
                if d_lin > lin_max:
                    what = f"{d_lin * 1000:.1f} mm"
                    bound = (f"{lin_max * 1000:.1f} mm: {SPEED_FACTOR:g} x the saturation ({sat_lin:.3g} m/s) for "
                             f"{span * 1000:.0f} ms + robot.pose_jump_m {b.jump_tolerance[0] * 1000:g} mm")
                else:
                    what = f"{d_ang:.3f} rad"
                    bound = (f"{ang_max:.3f} rad: {SPEED_FACTOR:g} x the saturation ({sat_ang:.3g} rad/s) for "
                             f"{span * 1000:.0f} ms + robot.pose_jump_rad {b.jump_tolerance[1]:g} rad")
                return (f"measured pose jumped {what} in {span * 1000:.0f} ms, more than any command sent can move it "
                        f"(at most {bound}); a bad encoder, a re-homed controller, or another controller at this "
                        f"address?")
        k.pose, k.ts, k.t = pose.copy(), ts, t
        lo, hi, m = b.box_lo[i], b.box_hi[i], b.box_margin[i]
        for ax, name in enumerate(("x", "y", "theta")):
            unit = "rad" if ax == 2 else "m"
            if pose[ax] < lo[ax] - m[ax] or pose[ax] > hi[ax] + m[ax]:
                side, edge = ("below workspace_min", lo[ax]) if pose[ax] < lo[ax] else ("above workspace_max", hi[ax])
                return (f"measured outside its workspace box mid-run: {name} {pose[ax]:.4f} {unit} {side} "
                        f"{edge:g} {unit} by more than the {m[ax]:.4g} {unit} that stopping can overshoot; it is not "
                        f"servoed back: move it inside with the pendant, then run rodservo home")
        return ""
