"""The `replay` robot driver: plays back the measured poses of a recorded run.

``read()`` returns the poses a run log recorded, at the run's own time offsets (the time
since `connect()`, times `robot.replay.speed`), linearly interpolated between its cycles.
``send()`` moves nothing: it records each command and returns it (the central limits have
already made it safe, and the verdict is checked again here as in every driver). The replayed
poses are the arms' true poses (`TruePoseSource`), so the simulated camera renders the rod
between them: a recorded run can be replayed through the whole perception, feature and
controller chain, offline, with the commands the controller would send recorded.

After the last recorded cycle: ``at_end`` 'hold' keeps the last pose (a still rig), 'error'
makes the arms unhealthy ("replay ended"), which stops a run like a lost robot would.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from rodservo.clock import Clock
from rodservo.config.fields import setting
from rodservo.drivers.base import ArmState, RobotDriver, RobotState
from rodservo.errors import DriverError, InputError

if TYPE_CHECKING:  # pragma: no cover
    from rodservo.config.schema import Config


@dataclass
class ReplayRobotConfig:
    """Replay of a recorded run's measured poses (driver `replay`)."""

    path: str = setting("", path=True, doc="run log (run.jsonl, or its folder) whose measured poses are played back")
    speed: float = setting(1.0, gt=0.0, max=10.0, doc="playback speed (1 = the recorded timing)")
    at_end: Literal["hold", "error"] = setting(
        "hold", doc="after the last recorded cycle: keep the last pose, or report the arms unhealthy")


class ReplayRobotDriver(RobotDriver):
    """Recorded poses as a robot (see module docstring)."""

    name = "replay"
    config_cls = ReplayRobotConfig

    @classmethod
    def from_config(cls, cfg: Config, clock: Clock) -> ReplayRobotDriver:
        return cls(cfg, clock)

    def __init__(self, cfg: Config, clock: Clock):
        self.cfg = cfg
        self.rc = cfg.robot.replay
        self.clock = clock
        self.arm_names = tuple(a.name for a in cfg.robot.arms)
        self.limits = self.limits_from_config(cfg)
        self.t: np.ndarray | None = None
        self.poses: np.ndarray | None = None
        self._t0 = 0.0  # the clock at connect: the recording's time 0
        self.commands: list[tuple[float, np.ndarray]] = []

    def connect(self) -> None:
        from rodservo.records import load_run

        if not self.rc.path:
            raise InputError("robot.replay.path: empty; a run log to replay is needed for driver 'replay'")
        run = load_run(self.rc.path)
        rows = [(c.t, c.r) for c in run.cycles if c.r is not None and c.r.shape == (self.n_axes,)
                and np.all(np.isfinite(c.r))]
        if len(rows) < 1:
            raise InputError(f"{run.path}: no cycle with {self.n_axes} measured poses to replay "
                             f"(the config has {len(self.arm_names)} arms)")
        self.t = np.array([t for t, _ in rows]) - rows[0][0]
        self.poses = np.array([r for _, r in rows])
        self._t0 = self.clock.now()

    def _elapsed(self) -> float:
        return (self.clock.now() - self._t0) * self.rc.speed

    def true_pose_vector(self) -> np.ndarray:
        t, poses = self.t, self.poses
        if t is None or poses is None:
            return np.concatenate([a.start_pose for a in self.cfg.robot.arms]).astype(float)
        te = self._elapsed()
        return np.array([np.interp(te, t, poses[:, i]) for i in range(poses.shape[1])])

    def read(self) -> RobotState:
        t = self.t
        if t is None or self.poses is None:
            raise DriverError("replay driver: read before connect", "robot")
        now = self.clock.now()
        pose = self.true_pose_vector()
        ended = self._elapsed() > t[-1] and self.rc.at_end == "error"
        arms = tuple(ArmState(name, pose[3 * i:3 * i + 3].copy(), float(now - self._t0),
                              healthy=not ended, reason="replay ended" if ended else "")
                     for i, name in enumerate(self.arm_names))
        return RobotState(arms, now)

    def send(self, command: np.ndarray) -> np.ndarray:
        cmd = self.gate(command, self.true_pose_vector())
        self.commands.append((self.clock.now(), cmd.copy()))
        return cmd

    def stop(self, timeout: float = 0.5) -> bool:
        self.commands.append((self.clock.now(), np.zeros(self.n_axes)))
        return True

    def disconnect(self) -> None:
        self.poses = None
