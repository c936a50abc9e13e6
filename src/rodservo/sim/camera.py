"""Simulated pinhole camera above the table, and the scene renderer.

Pure functions, no I/O. Conventions (shared with the perception code):

* Table frame: metres, x right, y away from the camera's bottom edge, z up. The rod lies in
  the plane z = 0 (the "rod plane"); the table is `rod_height` below it.
* Image: u grows with x, v grows with −y (v points down in the image); pixel centres sit at
  integer coordinates. The camera sits `height` above the rod plane with a lens of
  `focal_length_px`; ``focal_px`` = focal_length_px / height is pixels per metre on the rod
  plane at the optical axis, ``center`` the rod-plane point on the optical axis (it maps to
  the image centre ((W−1)/2, (H−1)/2)), ``yaw`` the camera's rotation about the vertical,
  ``tilt`` its rotation off the vertical, ``distortion`` its radial lens distortion (k1, k2).
  Straight down and without distortion (the ideal preset) this is the scaled, rotated copy
  of the rod plane that the packaged feature models were trained on, bit for bit.
* A gripper pose is (x, y, phi), phi the direction in which the rod leaves that gripper; its
  red marker is drawn ``marker_offset`` metres *behind* it: position − offset·(cos phi, sin phi).
* The rod is given as ordered table points from gripper 0 ("left") to gripper 1 ("right");
  `true_centerline_px` returns it FROM THE RIGHT GRIPPER to the left one (paper V-A).

`SimCameraConfig.preset` switches between the ideal renderer and a USB webcam's flaws
(`rodservo.sim.webcam`: lens, light, shadows, grippers and arms in view, motion blur, noise,
MJPG, auto-exposure drift, table texture, the rod's sheen; the camera's own clock, exposure
and latency are the camera driver's, `rodservo.drivers.camera_sim`).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from rodservo.config.fields import setting
from rodservo.errors import ConfigError
from rodservo.geometry import resample_polyline
from rodservo.sim.draw import Shadow, draw_disc_px, draw_overlays, draw_rod_px, marker_points_xy  # noqa: F401
from rodservo.sim.webcam import renderer_for, resolve_effects

DEFAULT_FOCAL_LENGTH_PX = 715.0  # a Logitech C270 at 640×480 (see rodservo/sim/webcam.py)


def _fx(default_doc: str):
    """An effect key: null = the preset's value (see `rodservo.sim.webcam.PRESETS`)."""
    return default_doc + "; null = the preset's value"


@dataclass
class SimCameraConfig:
    """The simulated pinhole camera above the table, and how it renders the scene."""

    preset: Literal["ideal", "webcam"] = setting(
        "ideal", doc="camera effects: 'ideal' (none: the exact renderer the packaged models were trained on) or "
                     "'webcam' (a Logitech C270-class USB webcam in lab light, see rodservo/sim/webcam.py); every "
                     "effect key below left null takes the preset's value, a value overrides it")
    height: float = setting(0.715, gt=0.0, max=10.0,
                            doc="camera height above the rod's plane [m] (with focal_length_px: the image scale)")
    focal_length_px: float | None = setting(
        None, gt=0.0, max=100000.0,
        doc="lens focal length [px]; null = focal_px x height, or 715 (a C270 at 640x480) when focal_px is null too")
    focal_px: float | None = setting(
        None, gt=0.0, doc="pixels per metre on the rod's plane at the optical axis (focal_length_px / height); "
                          "null = focal_length_px / height (1000 with the defaults); give this or focal_length_px")
    center: list[float] = setting([0.0, 0.05], length=2, doc="table point [m] on the optical axis")
    yaw: float = setting(0.0, min=-3.2, max=3.2, doc="camera rotation about the vertical [rad]")
    rod_width_px: float = setting(8.0, gt=0.0, max=100.0, doc="rod width in the image [px]")
    rod_color: list[int] = setting([40, 40, 40], length=3, min=0, max=255, doc="rod colour (B, G, R)")
    background: list[int] = setting([200, 200, 200], length=3, min=0, max=255, doc="table colour (B, G, R)")
    marker_color: list[int] = setting([30, 30, 220], length=3, min=0, max=255, doc="marker colour (B, G, R)")
    marker_radius_px: float = setting(9.0, gt=0.0, max=100.0, doc="radius of the red marker next to each gripper [px]")
    marker_offset: float = setting(0.03, min=0.0, max=0.5, doc="marker distance behind the gripper along its axis [m]")
    noise_std: float = setting(0.0, min=0.0, max=100.0, doc="std of additive pixel noise")
    blur_px: float = setting(0.0, min=0.0, max=20.0, doc="Gaussian blur sigma [px]")
    occluder_color: list[int] = setting([120, 160, 215], length=3, min=0, max=255,
                                        doc="colour of occluders drawn for occlusion tests (skin, B, G, R)")
    seed: int = setting(0, min=0, doc="seed of the rendering noise")
    # -- the camera's clock (used by the sim camera driver) --------------------------------
    exposure_s: float | None = setting(None, min=0.0, max=1.0, doc=_fx(
        "exposure time [s]: frame k integrates the scene over [t_k, t_k + exposure_s], t_k = t_0 + k / fps; its "
        "timestamp is mid-exposure"))
    latency_s: float | None = setting(None, min=0.0, max=2.0, doc=_fx(
        "delay from the end of a frame's exposure to its delivery by read_latest [s] (readout, MJPG encoding, USB, "
        "decoding)"))
    phase_s: float | None = setting(None, min=0.0, max=10.0, doc=_fx(
        "t_0 - the time of connect() [s]: the start of frame 0's exposure (the camera's clock is not the loop's)"))
    clock_error_ppm: float | None = setting(None, min=-10000.0, max=10000.0, doc=_fx(
        "the camera's frame clock runs at fps x (1 + this x 1e-6) of the loop's clock (its crystal's error)"))
    # -- lens -------------------------------------------------------------------------------
    tilt: list[float] | None = setting(None, length=2, min=-0.5, max=0.5, doc=_fx(
        "camera tilt off the vertical [rad]: about the image's u axis (> 0 leans the optical axis toward the "
        "image's top edge) and about its v axis (> 0 toward its right edge); the axis still meets the rod's plane "
        "at center"))
    distortion: list[float] | None = setting(None, length=2, min=-1.0, max=1.0, doc=_fx(
        "radial lens distortion [k1, k2] (OpenCV's model on normalised image coordinates: x_d = x (1 + k1 r^2 + "
        "k2 r^4)); k1 < 0 = barrel"))
    vignetting: float | None = setting(None, min=0.0, max=0.9, doc=_fx(
        "fraction of the brightness lost at the image corners, growing as (r / r_corner)^2"))
    # -- light --------------------------------------------------------------------------------
    light_gradient: float | None = setting(None, min=0.0, max=1.5, doc=_fx(
        "brightness change across the image along light_gradient_angle, as a fraction of the centre's (0.2: from "
        "0.9x at one edge to 1.1x at the other)"))
    light_gradient_angle: float | None = setting(None, min=-3.2, max=3.2, doc=_fx(
        "image direction atan2(dv, du) [rad] in which the light grows"))
    light_direction: list[float] | None = setting(None, length=2, min=-3.2, max=3.2, doc=_fx(
        "azimuth, elevation of the main light [rad], table frame (where the shadows fall, the rod's sheen)"))
    shadow_strength: float | None = setting(None, min=0.0, max=1.0, doc=_fx(
        "fraction of the light that the rod, grippers and arms block in their shadows' cores on the table "
        "(0 = no shadows)"))
    shadow_softness_px: float | None = setting(None, min=0.0, max=50.0, doc=_fx(
        "shadow penumbra: Gaussian sigma [px]"))
    rod_height: float = setting(0.05, min=0.0, max=1.0, doc="height of the rod's plane above the table [m] (shadows)")
    exposure_drift: float | None = setting(None, min=0.0, max=0.5, doc=_fx(
        "slow auto-exposure drift: amplitude of the frame brightness's wander (fraction)"))
    exposure_drift_period_s: float | None = setting(None, gt=0.0, max=1000.0, doc=_fx(
        "main period of the auto-exposure drift [s]"))
    # -- scene ---------------------------------------------------------------------------------
    grippers: bool | None = setting(None, doc=_fx(
        "draw each gripper (housing and fingers, the marker on its housing) and a stub of its arm at the rod's ends"))
    gripper_color: list[int] = setting([70, 70, 75], length=3, min=0, max=255,
                                       doc="gripper housing colour (B, G, R) (a Robotiq 2F-85 is dark grey)")
    finger_color: list[int] = setting([165, 165, 170], length=3, min=0, max=255, doc="gripper finger colour (B, G, R)")
    arm_color: list[int] = setting([190, 190, 185], length=3, min=0, max=255,
                                   doc="arm colour (B, G, R) (a UR5 is light grey)")
    texture: float | None = setting(None, min=0.0, max=0.5, doc=_fx(
        "table texture: std of the table's brightness (fraction)"))
    texture_scale_px: float | None = setting(None, min=0.0, max=50.0, doc=_fx(
        "grain size of the table texture (Gaussian sigma [px])"))
    rod_sheen: float | None = setting(None, min=0.0, max=1.0, doc=_fx(
        "specular highlight along the rod on the light's side: its peak, as a fraction of the way from the rod's "
        "colour to white"))
    # -- sensor ----------------------------------------------------------------------------------
    motion_blur: bool | None = setting(None, doc=_fx(
        "integrate the rod's and markers' motion over the exposure (needs exposure_s > 0)"))
    read_noise: float | None = setting(None, min=0.0, max=50.0, doc=_fx("std of the sensor's read noise [grey levels]"))
    shot_noise: float | None = setting(None, min=0.0, max=10.0, doc=_fx(
        "shot noise: its variance is this x the signal [grey levels] (std grows as sqrt(signal)); 255 / the "
        "full-well electrons"))
    jpeg_quality: int | None = setting(None, min=0, max=100, doc=_fx(
        "MJPG: each frame round-trips through OpenCV's JPEG codec (cv2.imencode/imdecode, 4:2:2 chroma) at this "
        "quality; 0 = uncompressed"))

    def __post_init__(self):
        if self.focal_px is None:
            f = self.focal_length_px if self.focal_length_px is not None else DEFAULT_FOCAL_LENGTH_PX
            self.focal_px = round(f / self.height, 9)

    def validate(self) -> None:
        if self.focal_length_px is not None and not _consistent(self.focal_px, self.focal_length_px, self.height):
            raise ConfigError(f"focal_px: {self.focal_px:g} disagrees with focal_length_px / height = "
                              f"{self.focal_length_px:g} / {self.height:g}; give one of them")
        k = self.effects().distortion
        if not distortion_is_monotone(k):
            raise ConfigError(f"distortion: {list(k)} folds the image within 45 deg of the optical axis; allowed: "
                              f"r (1 + k1 r^2 + k2 r^4) increasing for r <= 1")

    @property
    def focal_length(self) -> float:
        """The lens's focal length [px] (focal_px x height)."""
        return float(self.focal_px) * float(self.height)

    def effects(self):
        """Every effect key resolved against the preset (`rodservo.sim.webcam.Effects`)."""
        return resolve_effects(self)


def _consistent(focal_px: float, focal_length_px: float, height: float) -> bool:
    return abs(float(focal_px) - focal_length_px / height) <= 1e-6 * float(focal_px)


def distortion_is_monotone(k, r_max: float = 1.0) -> bool:
    """r (1 + k1 r² + k2 r⁴) strictly increasing on [0, r_max] (no fold inside the field of view)."""
    k1, k2 = (float(v) for v in k)
    r = np.linspace(0.0, r_max, 201)
    return bool(np.all(1.0 + 3.0 * k1 * r ** 2 + 5.0 * k2 * r ** 4 > 0.0))


class PinholeCamera:
    """Table points [m] ↔ image (u, v) [px]: a pinhole camera `height` above the rod's plane,
    with yaw, tilt and radial distortion (module docstring).

    A point X (table frame, z up; z = 0 the rod's plane) maps to camera coordinates
    X_c = Rᵀ (X − C) (x_c along u, y_c along v, z_c the optical axis), then to normalised
    coordinates (x, y) = (x_c / z_c, y_c / z_c), distorted radially by 1 + k1 r² + k2 r⁴
    (r² = x² + y², OpenCV's model without tangential terms) and scaled by the focal length
    about the image centre. Straight down without distortion this reduces exactly to today's
    similarity u = u0 + focal_px (R_yaw p)_x, v = v0 − focal_px (R_yaw p)_y, computed in that
    form so the ideal images stay bit for bit the same."""

    def __init__(self, cfg: SimCameraConfig | None = None, width: int = 640, height: int = 480):
        cfg = cfg or SimCameraConfig()
        self.cfg = cfg
        self.width = int(width)
        self.height = int(height)
        self.focal_px = float(cfg.focal_px)
        self.center = np.asarray(cfg.center, dtype=float)
        self.yaw = float(cfg.yaw)
        self._c0 = np.array([(self.width - 1) / 2.0, (self.height - 1) / 2.0])
        if cfg.focal_length_px is not None and not _consistent(cfg.focal_px, cfg.focal_length_px, cfg.height):
            raise ValueError(f"camera.sim.focal_px {cfg.focal_px:g} disagrees with focal_length_px / height")
        fx = cfg.effects()
        self.camera_height = float(cfg.height)
        self.focal_length_px = self.focal_px * self.camera_height
        self.tilt = np.asarray(fx.tilt, dtype=float)
        self.k1, self.k2 = (float(v) for v in fx.distortion)
        self.straight_down = bool(np.all(self.tilt == 0.0))
        self.distorted = self.k1 != 0.0 or self.k2 != 0.0
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        r0 = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]]).T  # columns: x_c, y_c, z_c straight down
        ax, ay = self.tilt
        rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(ax), -np.sin(ax)], [0.0, np.sin(ax), np.cos(ax)]])
        ry = np.array([[np.cos(ay), 0.0, np.sin(ay)], [0.0, 1.0, 0.0], [-np.sin(ay), 0.0, np.cos(ay)]])
        self.R = r0 @ rx @ ry  # camera → table; columns are the camera's axes in the table frame
        z_axis = self.R[:, 2]
        self.position = np.array([self.center[0], self.center[1], 0.0]) - (self.camera_height / -z_axis[2]) * z_axis

    # -- projection -------------------------------------------------------------------
    def project(self, points) -> np.ndarray:
        """(K, 2) rod-plane points or (K, 3) table points [m] → (K, 2) float pixels (u, v)."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        if p.shape[1] == 2 and self.straight_down and not self.distorted:
            p = p - self.center
            c, s = np.cos(self.yaw), np.sin(self.yaw)
            xc = c * p[:, 0] + s * p[:, 1]
            yc = -s * p[:, 0] + c * p[:, 1]
            return np.stack([self._c0[0] + self.focal_px * xc, self._c0[1] - self.focal_px * yc], axis=1)
        return self._pixels(self.normalised(p))

    def normalised(self, points) -> np.ndarray:
        """(K, 2|3) table points → (K, 2) undistorted normalised image coordinates x_c / z_c, y_c / z_c."""
        p = np.atleast_2d(np.asarray(points, dtype=float))
        if p.shape[1] == 2:
            p = np.concatenate([p, np.zeros((len(p), 1))], axis=1)
        q = (p - self.position) @ self.R
        if np.any(q[:, 2] <= 0.0):
            raise ValueError("PinholeCamera.project: a point lies behind the camera")
        return q[:, :2] / q[:, 2:3]

    def _pixels(self, xy: np.ndarray) -> np.ndarray:
        return self._c0 + self.focal_length_px * self.distort(xy)

    def distort(self, xy) -> np.ndarray:
        """Normalised coordinates → distorted normalised coordinates (radial, k1 and k2)."""
        xy = np.asarray(xy, dtype=float)
        if not self.distorted:
            return xy
        r2 = np.sum(xy * xy, axis=-1, keepdims=True)
        return xy * (1.0 + self.k1 * r2 + self.k2 * r2 * r2)

    def undistort(self, xy_d, iterations: int = 30) -> np.ndarray:
        """Inverse of `distort` (Newton on the radius; exact to ~1e-12 inside the field of view)."""
        xy_d = np.asarray(xy_d, dtype=float)
        if not self.distorted:
            return xy_d
        rd = np.linalg.norm(xy_d, axis=-1, keepdims=True)
        r = rd.copy()
        for _ in range(iterations):
            f = r * (1.0 + self.k1 * r ** 2 + self.k2 * r ** 4) - rd
            r = r - f / (1.0 + 3.0 * self.k1 * r ** 2 + 5.0 * self.k2 * r ** 4)
        scale = np.divide(r, rd, out=np.ones_like(rd), where=rd > 0)
        return xy_d * scale

    def unproject(self, uv, z: float = 0.0) -> np.ndarray:
        """(K, 2) pixels → (K, 2) table points [m] at height `z` (default the rod's plane; the
        inverse of `project`)."""
        q = np.atleast_2d(np.asarray(uv, dtype=float))
        if self.straight_down and not self.distorted and z == 0.0:
            xc = (q[:, 0] - self._c0[0]) / self.focal_px
            yc = -(q[:, 1] - self._c0[1]) / self.focal_px
            c, s = np.cos(self.yaw), np.sin(self.yaw)
            return np.stack([c * xc - s * yc, s * xc + c * yc], axis=1) + self.center
        xy = self.undistort((q - self._c0) / self.focal_length_px)
        rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ self.R.T
        t = (z - self.position[2]) / rays[:, 2]
        return (self.position + t[:, None] * rays)[:, :2]

    def scale_at(self, z: float = 0.0) -> float:
        """Pixels per metre at height z on the optical axis (focal_px at the rod's plane)."""
        return self.focal_length_px / (self.camera_height - z)

    def project_angle(self, phi: float, at=None) -> float:
        """Direction phi in the table frame → image direction atan2(dv, du) (at the table point
        `at`, default the optical axis; the same everywhere when straight down, undistorted)."""
        if self.straight_down and not self.distorted:
            return float(-(phi - self.yaw))
        p = self.center if at is None else np.asarray(at, dtype=float)[:2]
        d = 1e-4 * np.array([np.cos(phi), np.sin(phi)])
        uv = self.project(np.stack([p - d, p + d]))
        return float(np.arctan2(uv[1, 1] - uv[0, 1], uv[1, 0] - uv[0, 0]))

    def describe(self) -> dict:
        """The geometry a feature model depends on (what `camera_meta` should record)."""
        return {"focal_px": self.focal_px, "center": [float(v) for v in self.center], "yaw": self.yaw,
                "height": self.camera_height, "focal_length_px": self.focal_length_px,
                "tilt": [float(v) for v in self.tilt], "distortion": [self.k1, self.k2]}


def render_px(width: int, height: int, style: SimCameraConfig, rod_px: np.ndarray, markers_px: np.ndarray,
              rng: np.random.Generator | None = None, occluders=None, shadows=None) -> np.ndarray:
    """Render a scene given in pixels: background, rod, marker discs, occluders, shadows, noise, blur."""
    row = np.tile(np.asarray(style.background, np.uint8), width).reshape(1, width, 3)
    img = np.repeat(row, height, axis=0)  # (a broadcast fill is ~50x slower)
    draw_rod_px(img, np.asarray(rod_px, float), style.rod_width_px, style.rod_color)
    for m in np.asarray(markers_px, float).reshape(-1, 2):
        draw_disc_px(img, m, style.marker_radius_px, style.marker_color)
    img = draw_overlays(img, style, occluders, shadows)
    if style.noise_std > 0:
        rng = rng if rng is not None else np.random.default_rng(style.seed)
        noise = rng.normal(0.0, style.noise_std, img.shape).astype(np.float32)
        img = np.clip(img.astype(np.float32) + noise, 0, 255).astype(np.uint8)
    return img


def render_scene(camera: PinholeCamera, style: SimCameraConfig, rod_points_xy, grippers,
                 rng: np.random.Generator | None = None, occluders=None, shadows=None) -> np.ndarray:
    """H×W×3 BGR uint8 image of the rod (table points, left → right) and the grippers' markers.

    `grippers`: the two gripper poses (x, y, phi) in the table frame, left then right.
    `occluders`: pixel polygons or discs drawn on top in `style.occluder_color` (occlusion tests).
    `shadows`: `Shadow` regions that darken the image (benchmark).
    With image effects on (``style.preset: webcam`` or an effect key set) the frame is drawn by
    the camera's `rodservo.sim.webcam.WebcamRenderer` (one instant: no motion blur, frame 0).
    """
    if style.effects().image_effects:
        return renderer_for(camera, style).render([np.asarray(rod_points_xy, float)],
                                                  None if grippers is None else [grippers], rng=rng,
                                                  occluders=occluders, shadows=shadows)
    rod_px = camera.project(rod_points_xy)
    markers_px = camera.project(marker_points_xy(grippers, style.marker_offset)) if grippers is not None else []
    return render_px(camera.width, camera.height, style, rod_px, markers_px, rng, occluders, shadows)


def true_centerline_px(camera: PinholeCamera, rod_points_xy, n_points: int) -> np.ndarray:
    """(N, 2) pixels at equal arc length, first point at the RIGHT gripper (the last rod point)."""
    px = camera.project(rod_points_xy)[::-1]
    return resample_polyline(px, n_points)
