"""Command limits: one verdict for whether a command is allowed, and the central limiter.

`command_verdict(limits, command, pose)` is the one rule that decides whether a velocity
command (3 per arm: vx, vy [m/s], wz [rad/s], base frames) may be sent at the measured
`pose`. Every driver re-checks each command with it just before sending (and refuses: sends
zero, reports the reason), and `CommandLimiter.limit` — applied to every command, in one place,
just before the driver — makes any command pass it:

1. non-finite commands are a fault (the run stops: `Fault`);
2. saturation: the whole command is scaled so each axis is within its arm's limit, keeping
   its direction (paper V-D: 0.01 m/s, 0.01 m/s, 0.1 rad/s per arm);
3. workspace: an axis that would carry a gripper out of its box within the look-ahead is
   zeroed (motion back inside stays allowed);
4. gripper distance: the part of the grippers' relative velocity that would take their
   distance out of `robot.gripper_distance` within the look-ahead (first order: the distance's
   rate of change times the look-ahead) is removed, so the rod is never over-stretched or crushed.

The look-ahead is how long one command can stay in force on the arms: at least two loop
cycles, and at least the driver's own command horizon (the UR5 driver's `command_hold_s` /
`speedl_time`). The registry computes it (`rodservo.drivers.registry.limits_for`); every driver
holds the `Limits` it re-checks with, and the loop's limiter is built from the driver's own, so
the two can never disagree: whatever the limiter emits, every driver accepts
(tests/test_limits.py, a property test).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from rodservo.controller.control.mpc import saturate
from rodservo.errors import Fault
from rodservo.geometry import base_to_world, rotate_velocity

if TYPE_CHECKING:  # pragma: no cover
    from rodservo.config.schema import Config

_AXES = ("vx", "vy", "wz")
_POSE_AXES = ("x", "y", "theta")


@dataclass(frozen=True)
class Tolerance:
    """How far past a limit a command may reach before a verdict refuses it (floating point,
    the few milliseconds between the limiter's pose and a driver's newer one)."""

    saturation: float = 1e-9  # relative
    workspace: tuple[float, float, float] = (1e-9, 1e-9, 1e-9)  # x, y [m], theta [rad]
    distance: float = 1e-9  # [m]


EXACT = Tolerance()
DRIVER_TOLERANCE = Tolerance(saturation=1e-6, workspace=(0.001, 0.001, 0.01), distance=0.002)


@dataclass(frozen=True)
class Limits:
    """Saturation, workspace boxes, gripper distance and the look-ahead, for stacked per-arm commands."""

    arm_names: tuple[str, ...]
    saturation: np.ndarray  # (q,)
    lo: np.ndarray  # (q,) workspace box, base frames
    hi: np.ndarray
    base_poses: tuple  # per arm (x, y, yaw) in the table frame
    dmin: float
    dmax: float
    lookahead_s: float
    acceleration: np.ndarray = field(default_factory=lambda: np.zeros(0))  # per arm (linear, angular)

    @classmethod
    def from_config(cls, cfg: Config, lookahead_s: float | None = None) -> Limits:
        arms = cfg.robot.arms
        return cls(arm_names=tuple(a.name for a in arms),
                   saturation=np.concatenate([a.saturation for a in arms]).astype(float),
                   lo=np.concatenate([a.workspace_min for a in arms]).astype(float),
                   hi=np.concatenate([a.workspace_max for a in arms]).astype(float),
                   base_poses=tuple(np.asarray(a.base_pose, dtype=float) for a in arms),
                   dmin=float(cfg.robot.gripper_distance[0]), dmax=float(cfg.robot.gripper_distance[1]),
                   lookahead_s=float(lookahead_s if lookahead_s is not None else 2.0 / cfg.loop.rate_hz),
                   acceleration=np.array([a.acceleration for a in arms], dtype=float))

    @property
    def n_arms(self) -> int:
        return len(self.arm_names)

    def gripper_distance(self, pose: np.ndarray) -> float | None:
        """Distance between the two grippers in the table frame [m] (None for one arm)."""
        if self.n_arms != 2:
            return None
        r = np.asarray(pose, dtype=float).reshape(-1, 3)
        a, b = (base_to_world(bp, p)[:2] for bp, p in zip(self.base_poses, r, strict=False))
        return float(np.linalg.norm(b - a))

    def distance_rate(self, command: np.ndarray, pose: np.ndarray) -> tuple[float, float, np.ndarray] | None:
        """(distance, its rate of change under `command`, unit vector arm 0 → arm 1), or None."""
        if self.n_arms != 2:
            return None
        r = np.asarray(pose, dtype=float).reshape(2, 3)
        pw = [base_to_world(bp, p)[:2] for bp, p in zip(self.base_poses, r, strict=False)]
        vw = [rotate_velocity(bp[2], v)[:2]
              for bp, v in zip(self.base_poses, np.reshape(command, (2, 3)), strict=False)]
        delta = pw[1] - pw[0]
        d = float(np.linalg.norm(delta))
        if d <= 1e-9:
            return None
        n = delta / d
        return d, float(n @ (vw[1] - vw[0])), n

    def pose_violation(self, pose: np.ndarray, tol: float = 1e-9) -> str:
        """'' when the pose is inside every limit; else a one-line reason."""
        pose = np.asarray(pose, dtype=float)
        for i, v in enumerate(pose):
            if v < self.lo[i] - tol or v > self.hi[i] + tol:
                return (f"arm '{self.arm_names[i // 3]}' {_POSE_AXES[i % 3]} = {v:.4f} outside workspace "
                        f"[{self.lo[i]:.4f}, {self.hi[i]:.4f}]")
        d = self.gripper_distance(pose)
        if d is not None and not (self.dmin - tol <= d <= self.dmax + tol):
            return f"gripper distance {d:.4f} m outside [{self.dmin:.4f}, {self.dmax:.4f}]"
        return ""


def command_verdict(limits: Limits, command: np.ndarray, pose: np.ndarray, tol: Tolerance = EXACT) -> str:
    """'' when `command` may be sent at measured `pose`; else the one-line reason (see module
    docstring). A zero command is always allowed; motion back toward the allowed region is
    allowed."""
    cmd = np.asarray(command, dtype=float).reshape(-1)
    q = limits.saturation.size
    if cmd.shape != (q,):
        return f"command has shape {cmd.shape}; ({q},) expected"
    if not np.all(np.isfinite(cmd)):
        i = int(np.flatnonzero(~np.isfinite(cmd))[0])
        return f"non-finite command value {cmd[i]} at index {i}"
    pose = np.asarray(pose, dtype=float).reshape(-1)
    for i in range(q):
        arm = limits.arm_names[i // 3]
        if abs(cmd[i]) > limits.saturation[i] * (1.0 + tol.saturation) + 1e-15:
            return f"arm '{arm}' {_AXES[i % 3]} = {cmd[i]:.6g} exceeds saturation {limits.saturation[i]:g}"
    h = limits.lookahead_s
    for a in range(limits.n_arms):
        sl = slice(3 * a, 3 * a + 3)
        if not np.any(cmd[sl]):
            continue
        if pose.shape != (q,) or not np.all(np.isfinite(pose[sl])):
            return f"arm '{limits.arm_names[a]}': no pose known yet"
        for k in range(3):
            i = 3 * a + k
            nxt = pose[i] + cmd[i] * h
            if (nxt > limits.hi[i] + tol.workspace[k] and cmd[i] > 0) or \
                    (nxt < limits.lo[i] - tol.workspace[k] and cmd[i] < 0):
                return (f"arm '{limits.arm_names[a]}' would leave its workspace within {h:.3g} s: "
                        f"{_POSE_AXES[k]} -> {nxt:.4f} outside [{limits.lo[i]:g}, {limits.hi[i]:g}]")
    dr = limits.distance_rate(cmd, pose) if np.all(np.isfinite(pose)) and pose.shape == (q,) else None
    if dr is not None:
        d, rate, _ = dr
        d_next = d + rate * h
        if (d_next > limits.dmax + tol.distance and rate > 0) or (d_next < limits.dmin - tol.distance and rate < 0):
            return (f"gripper distance would become {d_next:.4f} m within {h:.3g} s, outside "
                    f"[{limits.dmin:g}, {limits.dmax:g}]")
    return ""


@dataclass
class LimitInfo:
    scale: float = 1.0  # saturation scale factor (1 = untouched)
    workspace_axes: list[int] = field(default_factory=list)  # axes zeroed at the workspace boundary
    distance_limited: bool = False

    @property
    def modified(self) -> bool:
        return self.scale < 1.0 or bool(self.workspace_axes) or self.distance_limited


class CommandLimiter:
    """Makes every command pass `command_verdict` (see module docstring)."""

    def __init__(self, cfg: Config | None = None, lookahead_s: float | None = None, *, limits: Limits | None = None):
        if limits is None:
            assert cfg is not None, "CommandLimiter: a config or limits"
            limits = Limits.from_config(cfg, lookahead_s)
        self.limits = limits
        L = self.limits
        self.n_arms = L.n_arms
        self.saturation = L.saturation
        self.lookahead_s = L.lookahead_s

    def gripper_distance(self, pose: np.ndarray) -> float | None:
        return self.limits.gripper_distance(pose)

    def pose_violation(self, pose: np.ndarray, tol: float = 1e-9) -> str:
        return self.limits.pose_violation(pose, tol)

    def limit(self, command: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, LimitInfo]:
        """The safe version of `command` (velocities, 3 per arm) at measured `pose`."""
        cmd = np.asarray(command, dtype=float).reshape(-1)
        if cmd.shape != self.saturation.shape:
            raise Fault(f"command has {cmd.size} axes, {self.saturation.size} expected", "limiter")
        if not np.all(np.isfinite(cmd)):
            raise Fault(f"command is not finite: {np.array2string(cmd, precision=4)}", "limiter")
        pose = np.asarray(pose, dtype=float).reshape(-1)
        info = LimitInfo()
        cmd, info.scale = saturate(cmd, self.saturation)

        # Workspace and distance steps only remove velocity components, never add any; they are
        # repeated until neither changes the command (a command still refused then is zeroed).
        for _ in range(3):
            changed = self._limit_workspace(cmd, pose, info)
            changed |= self._limit_distance(cmd, pose, info)
            if not changed:
                break
        # removing a radial part can turn a saturated vector past an axis limit: scale again
        # (scaling down keeps the workspace and distance verdicts)
        cmd, scale2 = saturate(cmd, self.saturation)
        info.scale *= scale2
        if command_verdict(self.limits, cmd, pose):
            cmd[:] = 0.0
        return cmd, info

    def _limit_workspace(self, cmd: np.ndarray, pose: np.ndarray, info: LimitInfo) -> bool:
        """Zero each axis that would move a gripper further out of (or out of) its box."""
        L = self.limits
        nxt = pose + cmd * L.lookahead_s
        bad = np.flatnonzero(((nxt > L.hi) & (cmd > 0)) | ((nxt < L.lo) & (cmd < 0)))
        if not bad.size:
            return False
        cmd[bad] = 0.0
        info.workspace_axes = sorted(set(info.workspace_axes) | set(bad.tolist()))
        return True

    def _limit_distance(self, cmd: np.ndarray, pose: np.ndarray, info: LimitInfo) -> bool:
        """Remove each gripper's velocity part that takes the distance out of its limits."""
        L = self.limits
        dr = L.distance_rate(cmd, pose)
        if dr is None:
            return False
        d, radial, n = dr
        d_next = d + radial * L.lookahead_s
        if d_next > L.dmax and radial > 0:
            sign = 1.0  # remove what lengthens: arm 1 moving along +n, arm 0 along -n
        elif d_next < L.dmin and radial < 0:
            sign = -1.0
        else:
            return False
        vw = [rotate_velocity(bp[2], v)[:2] for bp, v in zip(L.base_poses, cmd.reshape(2, 3), strict=False)]
        parts = [min(0.0, sign * float(n @ vw[0])), max(0.0, sign * float(n @ vw[1]))]
        for i, bp in enumerate(L.base_poses):
            v = vw[i] - sign * parts[i] * n
            c, s = np.cos(bp[2]), np.sin(bp[2])
            cmd[3 * i] = c * v[0] + s * v[1]
            cmd[3 * i + 1] = -s * v[0] + c * v[1]
        info.distance_limited = True
        return True
