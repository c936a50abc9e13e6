"""What the simulated camera draws: the world interface every simulator implements.

A **scene** answers, for a time t on the loop's clock, where the rod and the grippers are::

    class RodScene(Protocol):
        quasi_static: bool                      # the rod's shape is a function of the poses alone
        def record(self, now: float) -> None    # called at each camera read, on the loop's thread
        def latest_t(self) -> float             # the newest time recorded (-inf: none yet)
        def poses_at(self, t) -> np.ndarray     # the stacked gripper poses r(t), 3 per arm, base frames
        def grippers_at(self, t) -> np.ndarray  # (2, 3) the rod-holding poses (x, y, φ), table frame,
                                                #   left then right (φ: where the rod leaves the gripper)
        def rod_at(self, t) -> np.ndarray       # (K, 2) the rod's points, table frame [m], left → right

and, for a camera that renders in a thread of its own (`ForkableScene`), ``fork()``: a copy on the
same record with a solver of its own, for the loop's reads.

`t` is any time from about a second before the newest `record` up to it (the camera asks for
its frames' exposure instants, which lie in the past: a frame is delivered its latency after
its exposure ends). The camera calls `record(now)` on the loop's thread only, so a simulator
is never advanced from two threads; a simulator that steps by itself (MuJoCo) advances to
`now` there. A scene may raise `rodservo.errors.RodUnreachable` from `rod_at`.

Two implementations, one per simulator:

* `ElasticaScene`: rodservo's quasi-static elastica (`rodservo.sim.world.SimWorld`) between
  the poses of a pose source (the simulated arms' true poses, or the measured poses of real
  arms in a hardware-in-the-loop run), kept with their times and interpolated; the rod is
  solved at the poses of time t (``quasi_static``: a rendering process solves it itself from
  the poses);
* `SampledScene`: a simulator with a state of its own records (t, poses, grippers, rod points)
  as it steps (`add`), and is read back interpolated linearly between the samples around t:
  the `mujoco` driver's scene, and the rendering process's copy of any scene that is not
  quasi-static (the camera samples it at each read and hands the rows over).

A lab's simulator plugs in the same way: its robot driver's ``scene`` attribute (a
`RodScene`) is what `rodservo.drivers.registry.build_rig` gives the simulated camera.
"""
from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np

from rodservo.geometry import PoseHistory

KEEP_S = 1.5  # how far back a scene answers [s]: a frame's exposure + latency + a few periods, with margin


@runtime_checkable
class RodScene(Protocol):
    """The world interface of the simulated camera (module docstring)."""

    quasi_static: bool

    def record(self, now: float) -> None: ...

    def latest_t(self) -> float: ...

    def poses_at(self, t: float) -> np.ndarray: ...

    def grippers_at(self, t: float) -> np.ndarray: ...

    def rod_at(self, t: float) -> np.ndarray: ...


@runtime_checkable
class ForkableScene(RodScene, Protocol):
    """A scene another thread can have a copy of (the simulated camera rendering in a thread: the
    loop's reads solve on the copy, so no solver state is shared between threads)."""

    def fork(self) -> RodScene: ...


class ElasticaScene:
    """The elastica between the poses of `pose_source` (module docstring). `world`: the solver
    (a `SimWorld`; a fresh one of `cfg` by default); `pose_source` None: poses come by `add`
    (a rendering process)."""

    quasi_static = True

    def __init__(self, cfg, pose_source: Callable[[], np.ndarray] | None = None, world=None,
                 keep_s: float = KEEP_S, history: PoseHistory | None = None, lock=None):
        from rodservo.sim.world import SimWorld

        self.cfg = cfg
        self.pose_source = pose_source
        self.world = world if world is not None else SimWorld(cfg)
        self.history = history if history is not None else PoseHistory(keep_s)
        self.lock = lock if lock is not None else threading.Lock()

    def record(self, now: float) -> None:
        if self.pose_source is not None:
            self.add(now, self.pose_source())

    def add(self, t: float, pose) -> None:
        with self.lock:
            self.history.add(t, np.asarray(pose, dtype=float))

    def latest_t(self) -> float:
        with self.lock:
            return self.history.t[-1] if self.history.t else -math.inf

    def poses_at(self, t: float) -> np.ndarray:
        with self.lock:
            pose = self.history.at(t)
        if pose is None:
            raise LookupError("the scene has no poses recorded yet")
        return pose

    def grippers_at(self, t: float) -> np.ndarray:
        return np.asarray(self.world.marker_grippers(self.poses_at(t)), dtype=float)

    def rod_at(self, t: float) -> np.ndarray:
        return self.world.rod_points(self.poses_at(t))

    def fork(self) -> ElasticaScene:
        """The same poses, a solver of its own (another thread's renders: no solver state shared)."""
        from rodservo.sim.world import SimWorld

        return ElasticaScene(self.cfg, None, SimWorld(self.cfg), history=self.history, lock=self.lock)


class SampledScene:
    """Recorded states (t, poses, grippers, rod points), interpolated linearly (module docstring).
    Rows are flat: the poses (3 per arm), the grippers (2 × 3), the rod's K points (K × 2)."""

    quasi_static = False

    def __init__(self, n_poses: int, n_rod_points: int, keep_s: float = KEEP_S):
        self.n_poses, self.n_rod_points = int(n_poses), int(n_rod_points)
        self.history = PoseHistory(keep_s)
        self.lock = threading.Lock()

    @property
    def row_len(self) -> int:
        return self.n_poses + 6 + 2 * self.n_rod_points

    def record(self, now: float) -> None:
        """Nothing: the simulator adds its samples as it steps."""

    def add(self, t: float, poses, grippers, rod_points) -> None:
        self.add_row(t, np.concatenate([np.asarray(poses, float).ravel(), np.asarray(grippers, float).ravel(),
                                        np.asarray(rod_points, float).ravel()]))

    def add_row(self, t: float, row) -> None:
        row = np.asarray(row, dtype=float)
        if row.shape != (self.row_len,):
            raise ValueError(f"scene row of {row.size} values; expected {self.row_len}")
        with self.lock:
            self.history.add(t, row)

    def latest_t(self) -> float:
        with self.lock:
            return self.history.t[-1] if self.history.t else -math.inf

    def row_at(self, t: float) -> np.ndarray:
        with self.lock:
            row = self.history.at(t)
        if row is None:
            raise LookupError("the scene has no state recorded yet")
        return row

    def poses_at(self, t: float) -> np.ndarray:
        return self.row_at(t)[:self.n_poses]

    def grippers_at(self, t: float) -> np.ndarray:
        return self.row_at(t)[self.n_poses:self.n_poses + 6].reshape(2, 3)

    def rod_at(self, t: float) -> np.ndarray:
        return self.row_at(t)[self.n_poses + 6:].reshape(self.n_rod_points, 2)

    def fork(self) -> SampledScene:
        return self


def scene_row(scene, t: float) -> np.ndarray:
    """`scene`'s state at t as one flat `SampledScene` row (what a rendering process is handed for
    a scene that is not quasi-static)."""
    return np.concatenate([np.asarray(scene.poses_at(t), float).ravel(),
                           np.asarray(scene.grippers_at(t), float).ravel(), np.asarray(scene.rod_at(t), float).ravel()])
