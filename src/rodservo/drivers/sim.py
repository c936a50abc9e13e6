"""In-process simulated arms (robot driver `sim`).

`SimRobotDriver` integrates each arm's commanded base-frame velocity with acceleration
limits on the loop's clock (real or simulated), with optional latency and noise. It knows
the arms' true poses (`TruePoseSource`), which the simulated camera renders the rod between.
"""
from __future__ import annotations

import collections
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from rodservo.clock import Clock
from rodservo.config.fields import setting
from rodservo.drivers.base import ArmState, RobotDriver, RobotState
from rodservo.errors import DriverError

if TYPE_CHECKING:  # pragma: no cover
    from rodservo.config.schema import Config


@dataclass
class SimRobotConfig:
    """The in-process simulated arms (driver `sim`)."""

    latency_s: float = setting(0.0, min=0.0, max=1.0, doc="command latency [s]")
    pose_noise: list[float] = setting([0.0, 0.0, 0.0], length=3, min=0.0, max=0.0005,
                                      doc="std of the noise on read-back poses (m, m, rad); at most 0.5 mm / 0.5 mrad "
                                          "(a UR's repeatability is 0.1 mm: more is a jump, robot.pose_jump_m)")
    command_noise: float = setting(0.0, min=0.0, max=0.5, doc="relative std of multiplicative velocity noise")


class SimArm:
    """A planar arm tip (x, y, theta) tracking a velocity command under acceleration limits."""

    def __init__(self, pose, acceleration=(0.1, 1.0)):
        self.pose = np.asarray(pose, dtype=float).copy()
        self.velocity = np.zeros(3)
        self.acc = np.array([acceleration[0], acceleration[0], acceleration[1]], dtype=float)
        self.halted = False

    def step(self, dt: float, target_velocity: np.ndarray) -> None:
        """Advance `dt` seconds toward `target_velocity` (per-axis acceleration limits)."""
        if dt <= 0:
            return
        tv = np.zeros(3) if self.halted else np.asarray(target_velocity, dtype=float)
        dv = np.clip(tv - self.velocity, -self.acc * dt, self.acc * dt)
        v_new = self.velocity + dv
        self.pose = self.pose + 0.5 * (self.velocity + v_new) * dt
        self.velocity = v_new


class SimRobotDriver(RobotDriver):
    """Simulated arms on the loop's clock (see module docstring)."""

    name = "sim"
    config_cls = SimRobotConfig
    simulated = True
    ground_truth = True
    max_substep = 0.005

    @classmethod
    def from_config(cls, cfg: Config, clock: Clock) -> SimRobotDriver:
        return cls(cfg, clock)

    @classmethod
    def command_horizon_s(cls, cfg: Config) -> float:
        return float(cfg.robot.sim.latency_s)

    def __init__(self, cfg: Config, clock: Clock, rng: np.random.Generator | None = None):
        self.cfg = cfg
        self.clock = clock
        self.arm_names = tuple(a.name for a in cfg.robot.arms)
        self.limits = self.limits_from_config(cfg)
        self.arms = [SimArm(a.start_pose, a.acceleration) for a in cfg.robot.arms]
        self._read_pose: np.ndarray | None = None  # the last pose read() reported (what the limiter saw)
        self.latency = cfg.robot.sim.latency_s
        self.pose_noise = np.tile(np.asarray(cfg.robot.sim.pose_noise, dtype=float), len(self.arms))
        self.command_noise = cfg.robot.sim.command_noise
        self.rng = rng or np.random.default_rng(0)
        self._pending: collections.deque = collections.deque()  # (t_apply, command)
        self._active = np.zeros(3 * len(self.arms))
        self._t: float | None = None
        self.connected = False
        self.sent: list[tuple[float, np.ndarray]] = []
        self.keep_history = False

    # -- simulation -------------------------------------------------------
    def _advance(self, t: float) -> None:
        if self._t is None:
            self._t = t
            return
        while self._t < t:
            t_next = min(t, self._t + self.max_substep)
            if self._pending and self._pending[0][0] <= t_next:
                t_next = max(self._t, self._pending[0][0])
            dt = t_next - self._t
            for i, arm in enumerate(self.arms):
                arm.step(dt, self._active[3 * i:3 * i + 3])
            self._t = t_next
            while self._pending and self._pending[0][0] <= self._t:
                self._active = self._pending.popleft()[1]

    def true_pose_vector(self) -> np.ndarray:
        """The arms' true poses now (for the sim camera)."""
        self._advance(self.clock.now())
        return np.concatenate([a.pose for a in self.arms])

    # -- RobotDriver ------------------------------------------------------
    def connect(self) -> None:
        self.connected = True
        self._t = self.clock.now()

    def read(self) -> RobotState:
        if not self.connected:
            raise DriverError("sim driver: read before connect", "robot")
        t = self.clock.now()
        self._advance(t)
        poses = np.concatenate([a.pose for a in self.arms])
        if np.any(self.pose_noise > 0):
            poses = poses + self.rng.normal(0.0, 1.0, poses.shape) * self.pose_noise
        self._read_pose = poses
        arms = tuple(ArmState(name, poses[3 * i:3 * i + 3].copy(), t) for i, name in enumerate(self.arm_names))
        return RobotState(arms, t)

    def send(self, command: np.ndarray) -> np.ndarray:
        t = self.clock.now()
        self._advance(t)
        pose = self._read_pose if self._read_pose is not None else np.concatenate([a.pose for a in self.arms])
        cmd = self.gate(command, pose)  # the last line of defence: the limit verdict, else zero
        applied = cmd
        if self.command_noise > 0:
            applied = cmd * (1.0 + self.rng.normal(0.0, self.command_noise, cmd.shape))
        if self.latency > 0:
            self._pending.append((t + self.latency, applied))
        else:
            self._active = applied
        if self.keep_history:
            self.sent.append((t, cmd.copy()))
        return cmd

    def arm_speeds(self) -> dict[str, tuple[float, float]]:
        """Each simulated arm's speed now (on the loop's clock)."""
        self._advance(self.clock.now())
        return {name: (float(np.hypot(a.velocity[0], a.velocity[1])), float(abs(a.velocity[2])))
                for name, a in zip(self.arm_names, self.arms, strict=False)}

    def stop(self, timeout: float = 0.5) -> bool:
        self._pending.clear()
        self._active = np.zeros(self.n_axes)
        return True

    def disconnect(self) -> None:
        self.stop()
        self.connected = False
