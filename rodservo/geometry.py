"""Small planar-geometry helpers shared by the simulator, perception and safety code."""
from __future__ import annotations

import numpy as np


def wrap_angle(a):
    """Wrap angle(s) to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def polyline_length(points: np.ndarray) -> float:
    """Total length of an ordered (K, 2) polyline."""
    p = np.asarray(points, dtype=float)
    if len(p) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))


def resample_polyline(points: np.ndarray, n: int) -> np.ndarray:
    """`n` points at equal arc-length spacing along an ordered (K, 2) polyline, ends included."""
    p = np.asarray(points, dtype=float)
    if len(p) == 0:
        raise ValueError("resample_polyline: empty polyline")
    if len(p) == 1:
        return np.repeat(p, n, axis=0)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(p[:1], n, axis=0)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])], axis=1)


def base_to_world(base_pose, pose) -> np.ndarray:
    """A gripper pose (x, y, theta) in an arm's base frame → the table frame."""
    bx, by, byaw = base_pose
    x, y, th = pose
    c, s = np.cos(byaw), np.sin(byaw)
    return np.array([bx + c * x - s * y, by + s * x + c * y, byaw + th])


def world_to_base(base_pose, pose_w) -> np.ndarray:
    """Inverse of `base_to_world`."""
    bx, by, byaw = base_pose
    xw, yw, thw = pose_w
    c, s = np.cos(byaw), np.sin(byaw)
    dx, dy = xw - bx, yw - by
    return np.array([c * dx + s * dy, -s * dx + c * dy, thw - byaw])


def rotate_velocity(base_yaw: float, v) -> np.ndarray:
    """A velocity [vx, vy, wz] in a base frame → the table frame."""
    c, s = np.cos(base_yaw), np.sin(base_yaw)
    vx, vy, wz = v
    return np.array([c * vx - s * vy, s * vx + c * vy, wz])
