"""The simulated camera's frames: its clock and the making of one frame (`SimFrames`).

Shared by the camera driver (`rodservo.drivers.camera_sim.SimCamera`, which adds reading, the
rendering thread or process and the newest-frame logic) and its rendering process
(`rodservo.drivers.camera_sim_process`), which makes the same frames from the states the loop
hands it. Frame k is exposed over [t_k, t_k + exposure], t_k = t_0 + k / f, and delivered
`latency` after its exposure ends (camera_sim's module docstring). What a frame shows comes
from a scene (`rodservo.drivers.scene.RodScene`): the rod's points and the grippers' poses at the
frame's instants, so a rod that moves by itself (a cable settling on MuJoCo) is drawn where
it was at each instant of the exposure."""
from __future__ import annotations

import math
import threading
from typing import TYPE_CHECKING

import numpy as np

from rodservo.drivers.base import Frame
from rodservo.errors import DriverError, RodUnreachable
from rodservo.geometry import PoseHistory  # noqa: F401 (re-exported)

if TYPE_CHECKING:  # pragma: no cover
    from rodservo.config.schema import Config
    from rodservo.drivers.scene import RodScene

_DUE_FRAMES = 1e-6  # frames due within this fraction of a period count as due (float rounding)


class SimFrames:
    """The simulated camera's clock and frames: frame k rendered from the scene at the instants of
    its exposure (motion blur over it, the true centerline through the same camera model)."""

    max_blur_samples = 8  # sub-exposure instants at most (the rod moving fast)
    blur_step_px = 0.5  # one instant per this much motion of the fastest rod point (none below half of it)
    min_motion_px = 0.05  # grippers moving less than this during the exposure: the rod is not solved again

    def __init__(self, cfg: Config, scene: RodScene, *, render: bool = True,
                 rng: np.random.Generator | None = None):
        from rodservo.sim.camera import PinholeCamera

        self.cfg = cfg
        self.scene = scene
        self.width, self.height = cfg.camera.width, cfg.camera.height
        self.style = cfg.camera.sim
        self.camera = PinholeCamera(self.style, self.width, self.height)
        self.effects = self.style.effects()
        self.render = render
        self.rng = rng or np.random.default_rng(1)  # the ideal renderer's noise (as before)
        self.occluders: list = []
        fx = self.effects
        self.period = 1.0 / (cfg.camera.fps * (1.0 + fx.clock_error_ppm * 1e-6))
        self.exposure, self.latency = fx.exposure_s, fx.latency_s
        self._renderer = None
        self._t0: float | None = None
        self._lock = threading.Lock()  # the history (and, in SimCamera, the rendered frames and the error)

    # -- the camera's clock ------------------------------------------------------------
    @property
    def t0(self) -> float:
        """When frame 0's exposure begins on the loop's clock (set when the camera connects)."""
        t0 = self._t0
        if t0 is None:
            raise DriverError("sim camera: its clock has not started (read before connect)", "camera")
        return t0

    def capture_interval(self, k: int) -> tuple[float, float]:
        """(start, end) of frame k's exposure on the loop's clock."""
        t = self.t0 + k * self.period
        return t, t + self.exposure

    def delivery_time(self, k: int) -> float:
        return self.capture_interval(k)[1] + self.latency

    def newest_delivered(self, now: float) -> int:
        """Index of the newest frame delivered by `now` (−1: none yet)."""
        return math.floor((now - self.t0 - self.exposure - self.latency) / self.period + _DUE_FRAMES)

    def newest_covered(self, seen: float) -> int:
        """Index of the newest frame whose exposure has ended by `seen` (the newest pose time a
        renderer has): where a renderer that fell behind skips to, as a camera drops frames."""
        return math.floor((seen - self.t0 - self.exposure) / self.period + _DUE_FRAMES)

    # -- one frame ------------------------------------------------------------------------
    def _own(self):
        """(scene, noise generator) of the calling thread (SimCamera: the loop's read has its own
        when its rendering thread runs)."""
        return self.scene, self.rng

    def _rod(self, t: float) -> np.ndarray:
        try:
            return self._own()[0].rod_at(t)
        except RodUnreachable as exc:
            raise DriverError(f"sim camera: {exc}", "camera") from None

    def _make_frame(self, k: int) -> Frame:
        from rodservo.sim.camera import render_scene, true_centerline_px

        scene = self._own()[0]
        t_start, t_end = self.capture_interval(k)
        t_mid = t_start + 0.5 * self.exposure
        r_mid = np.asarray(scene.poses_at(t_mid), dtype=float)
        g_mid = np.asarray(scene.grippers_at(t_mid), dtype=float)
        blur = self.render and self.effects.blurs_motion and self.exposure > 0
        g_start = np.asarray(scene.grippers_at(t_start), dtype=float) if blur else None
        g_end = np.asarray(scene.grippers_at(t_end), dtype=float) if blur else None
        # a quasi-static rod moves only with the grippers; a rod with dynamics may move by itself
        moving = blur and g_start is not None and g_end is not None and (
            not getattr(scene, "quasi_static", True) or self._gripper_motion_px(g_start, g_end) >= self.min_motion_px)
        points_start = self._rod(t_start) if moving else None  # solved in time order (warm starts)
        points = self._rod(t_mid)
        points_end = self._rod(t_end) if moving else None
        truth = true_centerline_px(self.camera, points, self.cfg.perception.n_points)
        image = None
        if self.render:
            if not self.effects.image_effects:
                image = render_scene(self.camera, self.style, points, list(g_mid), rng=self._own()[1],
                                     occluders=self.occluders or None)
            else:
                rods, grips = [points], [g_mid]
                if moving:
                    rods, grips = self._exposure_samples(points_start, points, points_end, g_start, g_mid, g_end)
                image = self._webcam().render(rods, [list(g) for g in grips], frame_index=k,
                                              t=t_mid - self.t0, occluders=self.occluders or None)
        meta = {"pose": r_mid, "exposure": (t_start, t_end), "delivered": self.delivery_time(k)}
        return Frame(image=image, timestamp=t_mid, index=k, truth=truth, meta=meta)

    def _exposure_samples(self, p0, p1, p2, r0, r1, r2):
        """Rod points and gripper poses at M instants spread evenly over the exposure (M odd, from
        the fastest rod point's image motion), interpolated start → middle → end."""
        uv0, uv2 = self.camera.project(p0), self.camera.project(p2)
        motion_px = float(np.max(np.linalg.norm(uv2 - uv0, axis=1))) if len(p0) == len(p2) else 0.0
        if motion_px < 0.5 * self.blur_step_px:
            return [p1], [r1]
        m = int(min(self.max_blur_samples, 1 + math.ceil(motion_px / self.blur_step_px)))
        m += 1 - m % 2  # odd: the middle sample is mid-exposure
        rods, poses = [], []
        for f in np.linspace(0.0, 1.0, m):
            if f <= 0.5:
                a = 2.0 * f
                rods.append((1 - a) * p0 + a * p1)
                poses.append((1 - a) * r0 + a * r1)
            else:
                a = 2.0 * f - 1.0
                rods.append((1 - a) * p1 + a * p2)
                poses.append((1 - a) * r1 + a * r2)
        return rods, poses

    def _gripper_motion_px(self, g0: np.ndarray, g1: np.ndarray) -> float:
        """Image motion of the grippers (table-frame poses, and points 0.1 m along their headings)
        from g0 to g1."""
        def pts(g):
            g = np.asarray(g, float)
            return np.concatenate([g[:, :2], g[:, :2] + 0.1 * np.stack([np.cos(g[:, 2]), np.sin(g[:, 2])], 1)])
        return float(np.max(np.linalg.norm(self.camera.project(pts(g1)) - self.camera.project(pts(g0)), axis=1)))

    def _webcam(self):
        if self._renderer is None:
            from rodservo.sim.webcam import WebcamRenderer

            self._renderer = WebcamRenderer(self.camera, self.style)
        return self._renderer
