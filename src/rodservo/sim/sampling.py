"""Random reachable poses and simulated shapes (targets, PCA fitting, benchmarks)."""
from __future__ import annotations

import numpy as np

from rodservo.config.schema import Config
from rodservo.controller.control.limits import CommandLimiter
from rodservo.errors import ConfigError, RodUnreachable
from rodservo.sim.world import SimWorld


def workspace_bounds(cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    lo = np.concatenate([a.workspace_min for a in cfg.robot.arms]).astype(float)
    hi = np.concatenate([a.workspace_max for a in cfg.robot.arms]).astype(float)
    return lo, hi


def random_reachable_pose(cfg: Config, rng: np.random.Generator, margin: float = 0.1,
                          max_tries: int = 10000) -> np.ndarray:
    """A uniformly random pose inside the (shrunk by `margin`) workspace that the limits allow;
    ConfigError (one line) when `max_tries` draws find none (boxes that cannot hold the rod)."""
    lo, hi = workspace_bounds(cfg)
    span = hi - lo
    lo, hi = lo + margin * span, hi - margin * span
    limiter = CommandLimiter(cfg)
    for _ in range(max_tries):
        r = rng.uniform(lo, hi)
        if not limiter.pose_violation(r):
            return r
    raise ConfigError(f"robot.arms[].workspace_min/max: none of {max_tries} random poses in the workspace boxes "
                      f"keeps the grippers within robot.gripper_distance {list(cfg.robot.gripper_distance)} m "
                      f"and the other limits; make the boxes fit the distance (or widen it below rod.length)")


def path_poses(start: np.ndarray, goal: np.ndarray, sat: np.ndarray, step_s: float = 0.05) -> np.ndarray:
    """Poses along the straight line start → goal, ~`step_s` saturation-seconds apart."""
    n = max(2, int(np.ceil(np.max(np.abs((goal - start) / sat)) / step_s)) + 1)
    return start + np.linspace(0.0, 1.0, n)[:, None] * (goal - start)


def rod_at_pose(cfg: Config, goal: np.ndarray, world: SimWorld | None = None,
                start: np.ndarray | None = None) -> np.ndarray:
    """The rod's shape (table frame) at `goal`, reached continuously from `start` (the branch the
    real rod would be on after moving there), as the paper's record-the-target procedure does."""
    world = world or SimWorld(cfg)
    start = np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float) if start is None else start
    sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
    for r in path_poses(start, np.asarray(goal, dtype=float), sat):  # (at least 2 poses: start and goal)
        points = world.rod_points(r)
    return points


def random_walk_shapes(cfg: Config, n: int, rng: np.random.Generator, step_s: float = 0.15):
    """`n` (pose, rod points) pairs along a random walk of waypoints in the workspace."""
    world = SimWorld(cfg)
    sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
    r = np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float)
    out: list = []
    while len(out) < n:
        goal = random_reachable_pose(cfg, rng, margin=0.0)
        for p in path_poses(r, goal, sat, step_s)[1:]:
            try:
                out.append((p.copy(), world.rod_points(p)))
            except RodUnreachable:
                break
            r = p
            if len(out) >= n:
                break
    return out
