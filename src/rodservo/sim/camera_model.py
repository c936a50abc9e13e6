"""The simulated camera's model: its config (`SimCameraConfig`, the ``camera.sim.*`` keys), the
effects each key resolves to against its preset (`Effects`, `PRESETS`), and the pinhole camera with
tilt and radial distortion (`PinholeCamera`). Pure, no I/O.

Below both `rodservo.sim.webcam` (the webcam's flaws, drawn) and `rodservo.sim.camera` (the scene
renderer), which import it: the types they name live here, so neither names the other's.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from rodservo.config.fields import setting
from rodservo.errors import ConfigError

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
        assert self.focal_px is not None  # set in __post_init__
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
        assert self.focal_px is not None  # set in __post_init__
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

    _webcam_renderer: tuple[str, Any] | None = None  # (style's repr, renderer), cached by rodservo.sim.webcam

    def __init__(self, cfg: SimCameraConfig | None = None, width: int = 640, height: int = 480):
        cfg = cfg or SimCameraConfig()
        self.cfg = cfg
        self.width = int(width)
        self.height = int(height)
        assert cfg.focal_px is not None  # set in SimCameraConfig.__post_init__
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


@dataclass(frozen=True)
class Effects:
    """Every effect key of `SimCameraConfig`, resolved against its preset."""

    exposure_s: float
    latency_s: float
    phase_s: float
    clock_error_ppm: float
    tilt: tuple[float, float]
    distortion: tuple[float, float]
    vignetting: float
    light_gradient: float
    light_gradient_angle: float
    light_direction: tuple[float, float]
    shadow_strength: float
    shadow_softness_px: float
    exposure_drift: float
    exposure_drift_period_s: float
    grippers: bool
    texture: float
    texture_scale_px: float
    rod_sheen: float
    motion_blur: bool
    read_noise: float
    shot_noise: float
    jpeg_quality: int

    @property
    def image_effects(self) -> bool:
        """Any effect on the image itself (else the ideal renderer draws the frame)."""
        return bool(self.vignetting or self.light_gradient or self.shadow_strength or self.exposure_drift
                    or self.grippers or self.texture or self.rod_sheen or self.read_noise or self.shot_noise
                    or self.jpeg_quality or self.blurs_motion)

    @property
    def blurs_motion(self) -> bool:
        return bool(self.motion_blur and self.exposure_s > 0)


IDEAL = Effects(exposure_s=0.0, latency_s=0.0, phase_s=0.0, clock_error_ppm=0.0, tilt=(0.0, 0.0),
                distortion=(0.0, 0.0), vignetting=0.0, light_gradient=0.0, light_gradient_angle=0.0,
                light_direction=(2.3, 1.05), shadow_strength=0.0, shadow_softness_px=5.0, exposure_drift=0.0,
                exposure_drift_period_s=15.0, grippers=False, texture=0.0, texture_scale_px=1.5, rod_sheen=0.0,
                motion_blur=False, read_noise=0.0, shot_noise=0.0, jpeg_quality=0)

WEBCAM = dataclasses.replace(
    IDEAL, exposure_s=0.02, latency_s=0.05, phase_s=0.011, clock_error_ppm=50.0, tilt=(0.026, -0.017),
    distortion=(-0.05, 0.02), vignetting=0.2, light_gradient=0.25, light_gradient_angle=0.6,
    shadow_strength=0.35, shadow_softness_px=5.0, exposure_drift=0.04, exposure_drift_period_s=15.0,
    grippers=True, texture=0.03, texture_scale_px=1.5, rod_sheen=0.3, motion_blur=True, read_noise=1.5,
    shot_noise=0.05, jpeg_quality=80)

PRESETS = {"ideal": IDEAL, "webcam": WEBCAM}


def resolve_effects(style: SimCameraConfig) -> Effects:
    """The preset's effects with every non-null effect key of `style` put in."""
    base = PRESETS[style.preset]
    given: dict[str, Any] = {}
    for f in dataclasses.fields(Effects):
        v = getattr(style, f.name)
        if v is not None:
            given[f.name] = tuple(float(x) for x in v) if isinstance(v, list) else v
    return dataclasses.replace(base, **given) if given else base
