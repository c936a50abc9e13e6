"""`LagArmDriver`: simulated arms whose velocity follows the command through a first-order lag.

A robot driver is a `rodservo.drivers.base.RobotDriver` subclass (that module's docstring is the
contract). This one simulates its arms, so it declares ``simulated = True`` (it advances in step
with the loop's clock, which may then be a simulated one: `rodservo run --sim-time`) and
``ground_truth = True`` (`true_pose_vector`: the simulated camera draws the rod there).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rodservo.config.fields import setting
from rodservo.drivers.base import ArmState, RobotDriver, RobotState
from rodservo.errors import DriverError


@dataclass
class LagArmConfig:
    """Arms with a first-order velocity lag (driver `lagarm`, from rodservo-plugin-example)."""

    time_constant_s: float = setting(0.05, gt=0.0, max=1.0, doc="the arms' velocity lag [s]")


class LagArmDriver(RobotDriver):
    """Simulated arms: v' = (v_command - v) / tau, integrated on the loop's clock."""

    name = "lagarm"
    config_cls = LagArmConfig  # the block `robot.lagarm` of a config
    simulated = True
    ground_truth = True
    max_substep = 0.005

    @classmethod
    def from_config(cls, cfg, clock) -> LagArmDriver:
        return cls(cfg, clock)

    @classmethod
    def command_horizon_s(cls, cfg) -> float:
        return 3.0 * float(cfg.robot.lagarm.time_constant_s)  # a command keeps acting this long after it stops

    def __init__(self, cfg, clock):
        self.cfg, self.clock = cfg, clock
        self.arm_names = tuple(a.name for a in cfg.robot.arms)
        self.limits = self.limits_from_config(cfg)  # what `gate` re-checks every command with
        self.tau = float(cfg.robot.lagarm.time_constant_s)
        self.pose = np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float)
        self.velocity = np.zeros_like(self.pose)
        self.command = np.zeros_like(self.pose)
        self._t: float | None = None
        self._read_pose: np.ndarray | None = None
        self.connected = False

    def _advance(self, t: float) -> None:
        if self._t is None:
            self._t = t
        while self._t < t:
            dt = min(self.max_substep, t - self._t)
            a = np.exp(-dt / self.tau)
            v_new = self.command + (self.velocity - self.command) * a
            self.pose = self.pose + 0.5 * (self.velocity + v_new) * dt
            self.velocity = v_new
            self._t += dt

    def true_pose_vector(self) -> np.ndarray:
        self._advance(self.clock.now())
        return self.pose.copy()

    def connect(self) -> None:
        self.connected = True
        self._t = self.clock.now()

    def read(self) -> RobotState:
        if not self.connected:
            raise DriverError("lagarm: read before connect", "robot")
        t = self.clock.now()
        self._advance(t)
        self._read_pose = self.pose.copy()
        arms = tuple(ArmState(n, self.pose[3 * i:3 * i + 3].copy(), t) for i, n in enumerate(self.arm_names))
        return RobotState(arms, t)

    def send(self, command) -> np.ndarray:
        self._advance(self.clock.now())
        cmd = self.gate(command, self._read_pose if self._read_pose is not None else self.pose)  # refused: zero
        self.command = cmd
        return cmd

    def arm_speeds(self) -> dict[str, tuple[float, float]]:
        self._advance(self.clock.now())
        v = self.velocity.reshape(-1, 3)
        return {n: (float(np.hypot(x[0], x[1])), float(abs(x[2]))) for n, x in zip(self.arm_names, v, strict=True)}

    def stop(self, timeout: float = 0.5) -> bool:
        self.command = np.zeros_like(self.pose)
        return True

    def disconnect(self) -> None:
        self.stop()
        self.connected = False
