"""The way back to ``start_pose``: a policy of the one loop, shared by `rodservo home` and the end
of `rodservo collect` on the arms.

`ReturnToStart` drives every arm to its ``start_pose`` (`MoveTo`: P control at
`speed`·saturation, then settle) through the one loop (`rodservo.loop.Loop`), so every command
it asks for is limited centrally (saturation, workspace box, gripper distance over the
look-ahead, acceleration) like any other motion. It is the one policy the loop may start away
from ``start_pose`` (`needs_start_pose` is False): the start check then asks only that each arm
is inside its box and the gripper distance is allowed. Pure: no I/O.
"""
from __future__ import annotations

import numpy as np

from rodservo.controller.control.policy import HOLD_CAMERA, Policy, StepInfo
from rodservo.controller.control.servo import MoveTo

# arrived: within 1 mm (x, y together) and 0.005 rad of start_pose, a tenth of the start envelope's
# "near start_pose" (rodservo.drivers.base.START_TOLERANCE: 10 mm, 0.05 rad), so that a real arm's pose
# noise never puts the next `run` outside it
ARRIVE_TOLERANCE = (0.001, 0.005)


class ReturnToStart(Policy):
    """Every arm back to its ``start_pose`` (see module docstring)."""

    name = "return"
    holds_on = frozenset({HOLD_CAMERA})
    needs_features = False
    needs_start_pose = False  # the way home starts anywhere inside the boxes

    def __init__(self, cfg, speed: float = 1.0, arrive: tuple[float, float] = ARRIVE_TOLERANCE):
        arms = cfg.robot.arms
        self.home = np.concatenate([a.start_pose for a in arms]).astype(float)
        self.sat = np.concatenate([a.saturation for a in arms]).astype(float)
        self.lo = np.concatenate([a.workspace_min for a in arms]).astype(float)
        self.hi = np.concatenate([a.workspace_max for a in arms]).astype(float)
        self.speed = float(speed)
        # per axis half of `arrive` (x and y together then within 0.71 of it): a margin for the arm's
        # last motion after the zero command, and for its pose noise
        tol = np.tile([arrive[0] / 2, arrive[0] / 2, arrive[1] / 2], len(arms)).astype(float)
        self.mover = MoveTo(self.home, self.sat, self.speed, tol=tol)
        self._done = False

    @property
    def phase(self) -> str:
        return "return to start_pose"

    @property
    def done(self) -> bool:
        return self._done

    def outcome(self) -> tuple[str, str]:
        return "completed", "the arms are back at their start_pose"

    def time_limit_reason(self, seconds: float) -> str:
        return f"the arms did not get back to their start_pose within {seconds:.0f} s"

    def step(self, obs) -> tuple[np.ndarray, StepInfo]:
        v, self._done = self.mover.command(obs.r)
        return v, StepInfo("return", note="back to start_pose")

    def seconds_from(self, cfg=None, speed: float | None = None) -> float:
        """A bound on the way back from anywhere in the boxes: twice the longest axis's travel at
        `speed`·saturation, plus 10 s to settle."""
        speed = self.speed if speed is None else float(speed)
        return float(2.0 * np.max((self.hi - self.lo) / (self.sat * speed)) + 10.0)
