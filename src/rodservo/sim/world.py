"""The simulated scene: arm bases, grippers and the rod between them.

`SimWorld` maps the stacked gripper poses r (3 per arm, each arm's base frame — what a
robot driver reports) to the rod's equilibrium shape in the table frame, warm-starting the
elastica solver from the previous shape. Pure: no clock, no I/O.

Gripper convention: a gripper's table-frame heading phi = base_yaw + theta is the direction
in which the rod leaves that gripper. In mode 'dual' the rod runs from arm 0 ("left") to arm
1 ("right"); in mode 'single' it runs from the fixed clamp (`rod.fixed_end`) to the one arm.
"""
from __future__ import annotations

import numpy as np

from rodservo.config.schema import Config
from rodservo.geometry import base_to_world
from rodservo.sim.rod import ElasticRod


class SimWorld:
    """Gripper poses → rod shape (table frame), on a continuous branch."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.mode = cfg.rod.mode
        self.base_poses = [np.asarray(a.base_pose, dtype=float) for a in cfg.robot.arms]
        self.rod = ElasticRod(length=cfg.rod.length, n_segments=cfg.rod.segments, buckle=cfg.rod.buckle)
        self.fixed_end = np.asarray(cfg.rod.fixed_end, dtype=float)

    def gripper_world_poses(self, r: np.ndarray) -> list[np.ndarray]:
        """Table-frame (x, y, phi) of each gripper for stacked base-frame poses r."""
        r = np.asarray(r, dtype=float).reshape(-1, 3)
        return [base_to_world(b, pose) for b, pose in zip(self.base_poses, r, strict=False)]

    def rod_ends(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(start, end) poses for the solver: position and tangent along the rod."""
        g = self.gripper_world_poses(r)
        if self.mode == "single":
            start = self.fixed_end
            last = g[0]
        else:
            start, last = g[0], g[1]
        end = np.array([last[0], last[1], last[2] + np.pi])  # the rod enters the far gripper
        return start, end

    def marker_grippers(self, r: np.ndarray) -> list[np.ndarray]:
        """The two rod-holding poses (x, y, phi) in the table frame, left then right (for rendering)."""
        g = self.gripper_world_poses(r)
        if self.mode == "single":
            return [self.fixed_end.copy(), g[0]]
        return g

    def rod_points(self, r: np.ndarray) -> np.ndarray:
        """The rod's nodes (K, 2) in the table frame, left → right. Raises RodUnreachable."""
        start, end = self.rod_ends(r)
        return self.rod.solve(start=tuple(start), end=tuple(end)).points

    def reset(self) -> None:
        self.rod.reset(buckle=self.cfg.rod.buckle)
