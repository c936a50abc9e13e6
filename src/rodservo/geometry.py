"""Small planar-geometry helpers shared by the simulator, perception and safety code."""
from __future__ import annotations

import collections

import numpy as np

_SNAP_S = 1e-9  # an instant this close to a pose sample uses that sample exactly


def wrap_angle(a):
    """Wrap angle(s) to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _segment_lengths(p: np.ndarray) -> np.ndarray:
    """(K − 1,) lengths of the segments of a float (K, 2) polyline: the same numbers as
    np.linalg.norm(np.diff(p, axis=0), axis=1), bit for bit, at a fraction of its cost."""
    du = p[1:, 0] - p[:-1, 0]
    dv = p[1:, 1] - p[:-1, 1]
    du *= du
    dv *= dv
    du += dv
    return np.sqrt(du, out=du)


def polyline_length(points: np.ndarray) -> float:
    """Total length of an ordered (K, 2) polyline."""
    p = np.asarray(points, dtype=float)
    if len(p) < 2:
        return 0.0
    return float(_segment_lengths(p).sum())


_STEPS: dict[int, np.ndarray] = {}


def _steps(n: int) -> np.ndarray:
    """0, 1, …, n − 1 as floats (cached, read-only): `np.linspace(0, L, n)` is this × L / (n − 1), L last."""
    u = _STEPS.get(n)
    if u is None:
        u = np.arange(n, dtype=float)
        u.flags.writeable = False
        if len(_STEPS) < 64:
            _STEPS[n] = u
    return u


def resample_polyline(points: np.ndarray, n: int) -> np.ndarray:
    """`n` points at equal arc-length spacing along an ordered (K, 2) polyline, ends included."""
    p = np.asarray(points, dtype=float)
    if len(p) == 0:
        raise ValueError("resample_polyline: empty polyline")
    if len(p) == 1:
        return np.repeat(p, n, axis=0)
    s = np.empty(len(p))
    s[0] = 0.0
    np.cumsum(_segment_lengths(p), out=s[1:])
    if s[-1] <= 0:
        return np.repeat(p[:1], n, axis=0)
    t = _steps(n) * (s[-1] / (n - 1)) if n > 1 else np.zeros(n)  # (= np.linspace(0, s[-1], n), cheaper)
    if n > 1:
        t[-1] = s[-1]
    out = np.empty((n, 2))
    out[:, 0] = np.interp(t, s, p[:, 0])
    out[:, 1] = np.interp(t, s, p[:, 1])
    return out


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


class PoseHistory:
    """Stacked gripper poses with the clock times they were seen at; linear interpolation."""

    def __init__(self, keep_s: float):
        self.keep_s = float(keep_s)
        self.t: collections.deque = collections.deque()
        self.r: collections.deque = collections.deque()

    def add(self, t: float, pose) -> None:
        pose = np.asarray(pose, dtype=float).copy()
        if self.t and t <= self.t[-1]:  # the same instant again: the newest reading wins
            self.r[-1] = pose
            return
        self.t.append(float(t))
        self.r.append(pose)
        while len(self.t) > 2 and self.t[1] < t - self.keep_s:
            self.t.popleft()
            self.r.popleft()

    def at(self, t: float) -> np.ndarray | None:
        """The poses at time t: a sample's own value within 1 ns of it, else linear between the
        two samples around t (the first / last one outside them); None before the first."""
        if not self.t:
            return None
        ts = self.t
        if t >= ts[-1] - _SNAP_S:
            return self.r[-1].copy()
        if t <= ts[0] + _SNAP_S:
            return self.r[0].copy()
        i = len(ts) - 1
        while ts[i - 1] > t:
            i -= 1
        t0, t1 = ts[i - 1], ts[i]
        if t - t0 <= _SNAP_S:
            return self.r[i - 1].copy()
        if t1 - t <= _SNAP_S:
            return self.r[i].copy()
        a = (t - t0) / (t1 - t0)
        return (1.0 - a) * self.r[i - 1] + a * self.r[i]
