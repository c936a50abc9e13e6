"""Simulated centerlines of a measured rod as an uncalibrated camera would see them (pure, no I/O).

What `rodservo train --from-sim` trains the DAE on, instead of a collection on the arms.

The physics. With both ends clamped and no load in the rod's plane, the elastica's equilibrium
(`rodservo.sim.rod.ElasticRod`) depends on the rod's length and the grippers' poses only, not
on its bending stiffness: the simulator makes the shapes the arms can give a rod of the config's
``rod.length`` inside the workspace boxes and ``robot.gripper_distance`` (a random walk through
safe poses, as `rodservo collect` walks the arms: the rod keeps to the branch it is on and may
snap through, as a real one).

The camera. What calibration would fix is randomised per sample instead (`Randomisation`):

* the image scale, px per metre = the measured rod length in pixels / ``rod.length``, times a
  factor uniform in ±`scale_band` (the length measurement's error, the rod's height);
* the in-plane rotation (±`rotation_deg`) and offset (±`offset_px` per axis) of the rig in the
  image, about the nominal placement (`NominalView`: the config's optical-axis point at the
  image centre);
* a tilt of the camera off the vertical (a homography, up to `tilt_deg` in a random direction),
  radial lens distortion (k1 in [`k1_min`, 0], k2 in [0, `k2_max`], at a focal length drawn in
  [`focal_min_px`, `focal_max_px`]: these set how strongly distortion and tilt act);
* the image pipeline's centerline error: the tips moved along the rod by N(0, `tip_px`) each
  (the rod's width, 5-12 px, moves where the SOM puts a tip by about this much), a smooth
  sideways wobble of amplitude ≤ `wobble_px`, and white noise N(0, σ) per coordinate with σ
  uniform in [0, `noise_px`] (the pipeline's mean error on rendered frames is 0.12-0.16 px, its
  largest 0.5-1.3 px: docs/results/perception.md, *Segmentation*).

The sample is the N-point centerline at equal arc length from the right gripper to the left,
the layout of every centerline in the project (`rodservo.sim.camera.true_centerline_px`).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from rodservo.config.schema import Config
from rodservo.errors import InputError, RodUnreachable
from rodservo.geometry import resample_polyline
from rodservo.sim.rod import RodSolveError
from rodservo.sim.sampling import path_poses, random_reachable_pose
from rodservo.sim.world import SimWorld


@dataclass(frozen=True)
class Randomisation:
    """The bands the sampler draws each sample's camera and pipeline error from (module docstring)."""

    scale_band: float = 0.015  # ± fraction of the measured px per metre (the length measurement: < 0.5 %)
    rotation_deg: float = 4.0
    offset_px: float = 25.0
    tilt_deg: float = 2.5
    k1_min: float = -0.10
    k2_max: float = 0.03
    focal_min_px: float = 550.0
    focal_max_px: float = 950.0
    tip_px: float = 0.6
    wobble_px: float = 0.3
    noise_px: float = 0.25

    def as_dict(self) -> dict:
        return {k: float(v) for k, v in asdict(self).items()}

    def check(self) -> None:
        bad = [k for k, v in asdict(self).items() if not (np.isfinite(v) and v >= 0.0) and k != "k1_min"]
        if bad or not -0.5 <= self.k1_min <= 0.0 or self.scale_band >= 0.5 or self.focal_min_px <= 0 \
                or self.focal_max_px < self.focal_min_px:
            raise InputError(f"from-sim randomisation: {self.as_dict()} is not allowed; expected bands >= 0, "
                             f"scale_band < 0.5, -0.5 <= k1_min <= 0, 0 < focal_min_px <= focal_max_px")


@dataclass(frozen=True)
class NominalView:
    """Where the rig is assumed to lie in the image before randomisation: the table point `center` [m]
    at the image centre, the table's x axis along u rotated by `yaw` [rad], `px_per_m` pixels per metre
    on the rod's plane; v grows with −y (the project's image convention)."""

    px_per_m: float
    center: tuple[float, float]
    yaw: float
    width: int
    height: int


DEFAULT_CENTER = (0.0, 0.05)  # the packaged camera's optical-axis point (SimCameraConfig.center)


def nominal_view(cfg: Config, rod_length_px: float, placement: tuple[tuple[float, float], float] | None = None
                 ) -> NominalView:
    """The nominal view of the rig for a rod measured `rod_length_px` long in the image: px per metre
    = rod_length_px / rod.length; placed as `placement` (center, yaw) says (`fit_placement` on the first
    frame), else as the packaged camera is (the table point (0, 0.05) m at the image centre, yaw 0; not
    the config's camera.sim block, which describes a simulated camera, not the rig's)."""
    if not (np.isfinite(rod_length_px) and rod_length_px > 0):
        raise InputError(f"rod length: {rod_length_px!r} px is not allowed; expected a positive length in pixels")
    px_per_m = float(rod_length_px) / float(cfg.rod.length)
    center, yaw = placement if placement is not None else (DEFAULT_CENTER, 0.0)
    return NominalView(px_per_m, (float(center[0]), float(center[1])), float(yaw), int(cfg.camera.width),
                       int(cfg.camera.height))


def start_shape(cfg: Config) -> np.ndarray:
    """The rod's points (K, 2) [m, table frame] at the arms' start poses (where the first frame sees it)."""
    world = SimWorld(cfg)
    world.reset()
    return world.rod_points(np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float))


def fit_placement(rod_points_xy: np.ndarray, centerline_px: np.ndarray, width: int, height: int
                  ) -> tuple[tuple[float, float], float, float]:
    """(center [m], yaw [rad], px per metre) of the similarity that maps the simulated rod `rod_points_xy`
    (table frame, left → right) best onto the observed `centerline_px` (right → left, the pipeline's
    order): least squares in complex form, w = a z + b with w = (u − u0) − i (v − v0), z = x + i y,
    a = scale·e^{−i yaw} (the projection of `rodservo.sim.camera.PinholeCamera` straight down)."""
    n = len(centerline_px)
    z = resample_polyline(np.asarray(rod_points_xy, float)[::-1], n)
    c = np.asarray(centerline_px, float)
    w = (c[:, 0] - (width - 1) / 2.0) - 1j * (c[:, 1] - (height - 1) / 2.0)
    zc = z[:, 0] + 1j * z[:, 1]
    A = np.stack([zc, np.ones(n)], axis=1)
    (a, b), *_ = np.linalg.lstsq(A, w, rcond=None)
    center = -b / a
    return (float(center.real), float(center.imag)), float(-np.angle(a)), float(abs(a))


def walk_shapes(cfg: Config, n: int, rng: np.random.Generator, step_s: float = 0.3, progress=None):
    """(poses (M, q), rod points (M, K, 2) table frame [m]): `n` equilibria along a random walk of
    safe waypoints, `step_s` saturation-seconds between samples (what `rodservo collect` records
    at its default step). Poses the solver cannot hold reset the rod to its start buckle."""
    from rodservo.controller.control.limits import CommandLimiter

    world = SimWorld(cfg)
    world.reset()
    limiter = CommandLimiter(cfg)
    sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
    r = np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float)
    poses: list[np.ndarray] = []
    shapes: list[np.ndarray] = []
    failures = 0
    while len(shapes) < n:
        goal = random_reachable_pose(cfg, rng, margin=0.0)
        for pose in path_poses(r, goal, sat, step_s)[1:]:
            if limiter.pose_violation(pose):
                break  # the gripper distance is not convex: this leg leaves the limits
            r = pose
            try:
                pts = world.rod_points(pose)
            except (RodUnreachable, RodSolveError):
                failures += 1
                if failures > max(100, n):
                    raise InputError("from-sim: the rod solver fails at most poses of this config's workspace "
                                     "(check rod.length against robot.gripper_distance)") from None
                world.reset()
                continue
            poses.append(pose.copy())
            shapes.append(pts)
            if progress is not None and len(shapes) % 250 == 0:
                progress(250)
            if len(shapes) >= n:
                break
    return np.asarray(poses), np.asarray(shapes)


def view_centerlines(shapes: np.ndarray, view: NominalView, n_points: int, rng: np.random.Generator | None,
                     rand: Randomisation | None) -> np.ndarray:
    """Rod points (M, K, 2) [m, table frame] → (M, N, 2) centerlines [px] through the nominal view
    with each sample's own random camera and pipeline error (`rand`; None: the nominal view exactly)."""
    shapes = np.asarray(shapes, dtype=float)
    m = len(shapes)
    out = np.empty((m, n_points, 2))
    c0 = np.array([(view.width - 1) / 2.0, (view.height - 1) / 2.0])
    for i in range(m):
        p = shapes[i][::-1] - np.asarray(view.center)  # from the right gripper, about the optical-axis point
        if rand is None:
            scale, yaw, off = view.px_per_m, view.yaw, np.zeros(2)
        else:
            assert rng is not None  # (a random camera needs its generator)
            scale = view.px_per_m * (1.0 + rng.uniform(-rand.scale_band, rand.scale_band))
            yaw = view.yaw + np.deg2rad(rng.uniform(-rand.rotation_deg, rand.rotation_deg))
            off = rng.uniform(-rand.offset_px, rand.offset_px, size=2)
        c, s = np.cos(yaw), np.sin(yaw)
        uv = np.stack([c * p[:, 0] + s * p[:, 1], -(-s * p[:, 0] + c * p[:, 1])], axis=1) * scale + off
        if rand is not None:
            assert rng is not None
            uv = _lens(uv, rng, rand)
            out[i] = _pipeline_error(resample_polyline(uv, 4 * n_points), n_points, rng, rand)
        else:
            out[i] = resample_polyline(uv, n_points)
    return out + c0


def _lens(uv: np.ndarray, rng: np.random.Generator, rand: Randomisation) -> np.ndarray:
    """Tilt (a homography) and radial distortion of image coordinates about the image centre [px]."""
    f = rng.uniform(rand.focal_min_px, rand.focal_max_px)
    xy = uv / f
    tilt = np.deg2rad(rng.uniform(0.0, rand.tilt_deg))
    az = rng.uniform(-np.pi, np.pi)
    ax, ay = tilt * np.cos(az), tilt * np.sin(az)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(ax), -np.sin(ax)], [0.0, np.sin(ax), np.cos(ax)]])
    ry = np.array([[np.cos(ay), 0.0, np.sin(ay)], [0.0, 1.0, 0.0], [-np.sin(ay), 0.0, np.cos(ay)]])
    q = np.concatenate([xy, np.ones((len(xy), 1))], axis=1) @ (rx @ ry)
    xy = q[:, :2] / q[:, 2:3]
    k1 = rng.uniform(rand.k1_min, 0.0)
    k2 = rng.uniform(0.0, rand.k2_max)
    r2 = np.sum(xy * xy, axis=1, keepdims=True)
    return xy * (1.0 + k1 * r2 + k2 * r2 * r2) * f


def _pipeline_error(dense: np.ndarray, n_points: int, rng: np.random.Generator, rand: Randomisation) -> np.ndarray:
    """The N-point centerline of a dense polyline as the image pipeline gives it: tips moved along the rod,
    a smooth sideways wobble, white noise."""
    seg = np.linalg.norm(np.diff(dense, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    length = s[-1]
    a, b = rng.normal(0.0, rand.tip_px, size=2)  # > 0 moves a tip outward
    t = np.linspace(-a, length + b, n_points)
    pts = np.stack([np.interp(t, s, dense[:, 0]), np.interp(t, s, dense[:, 1])], axis=1)
    for end, d in ((0, a), (-1, b)):  # beyond the polyline's ends: extend along the end tangent
        tangent = dense[1] - dense[0] if end == 0 else dense[-1] - dense[-2]
        tangent = tangent / max(np.linalg.norm(tangent), 1e-12)
        if d > 0:
            k = np.flatnonzero(t < 0) if end == 0 else np.flatnonzero(t > length)
            base = dense[0] if end == 0 else dense[-1]
            over = -t[k] if end == 0 else t[k] - length
            pts[k] = base + (-1.0 if end == 0 else 1.0) * over[:, None] * tangent
    tang = np.gradient(pts, axis=0)
    normal = np.stack([-tang[:, 1], tang[:, 0]], axis=1)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    x = np.linspace(0.0, 1.0, n_points)
    wobble = np.asarray(sum(rng.uniform(-rand.wobble_px, rand.wobble_px) * np.sin(np.pi * k * x + rng.uniform(0, np.pi))
                            for k in (2, 3)) / 2.0)
    pts = pts + wobble[:, None] * normal
    return pts + rng.normal(0.0, rng.uniform(0.0, rand.noise_px), size=pts.shape)


def arc_length_px(centerline: np.ndarray) -> float:
    """Length of an ordered (N, 2) centerline [px] (what the first frame measures of the rod)."""
    c = np.asarray(centerline, dtype=float)
    return float(np.sum(np.linalg.norm(np.diff(c, axis=0), axis=1)))


MAP_ERRORS = ("none", "turned90", "mirrored")


def _wrong_map(c: np.ndarray, width: int, height: int, map_error: str) -> np.ndarray:
    """The centerlines (..., N, 2) [px] as a camera turned 90° about the image centre, or mirrored
    (u → width − 1 − u), would show them: a pose → pixel map that is wrong (what the check must refuse)."""
    c0 = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    d = np.asarray(c, float) - c0
    if map_error == "turned90":
        d = np.stack([-d[..., 1], d[..., 0]], axis=-1)
    elif map_error == "mirrored":
        d = np.stack([-d[..., 0], d[..., 1]], axis=-1)
    return d + c0


def sim_jacobian(cfg: Config, r: np.ndarray, observed_c: np.ndarray, encode_batch, saturation: np.ndarray, *,
                 rod_length_m: float | None = None, h: float = 0.01, map_error: str = "none"
                 ) -> tuple[np.ndarray, dict]:
    """The simulator's Jacobian in the features, J_sim = ∂f(c̄(r̃))/∂r̃ (p × q, features per
    saturation-scaled pose unit as the servo's J of eq. 8), at the pose `r` where the camera shows
    `observed_c` (N, 2) [px], and the pose → pixel map it assumed.

    The map is calibration, so it is only estimated: the similarity (scale, rotation, offset) that puts
    the simulated rod at `r` (``rod.length`` or `rod_length_m`, the length the model was made for) best
    onto `observed_c` (`fit_placement`: from the first frame and the known start poses). Tilt and
    distortion are not in it. J_sim is central differences (step `h` scaled units, as
    `rodservo.experiments.jacobian.true_jacobian`) of the simulated shapes at r̃ ± h e_j through that map
    and the feature model's `encode_batch`. `map_error` 'turned90' / 'mirrored' gives the J of a map that
    is wrong (the camera turned or mirrored against the fitted one): what the check of
    `rodservo.controller.control.sim_prior` must refuse. The simulator's rod starts from its start
    buckle: `r` should be the start pose's branch (the first frame's)."""
    if map_error not in MAP_ERRORS:
        raise InputError(f"sim prior map: {map_error!r} is not allowed; expected one of {', '.join(MAP_ERRORS)}")
    if rod_length_m is not None and rod_length_m != cfg.rod.length:
        from dataclasses import replace

        cfg = replace(cfg, rod=replace(cfg.rod, length=float(rod_length_m)))
    r = np.asarray(r, dtype=float)
    sat = np.asarray(saturation, dtype=float)
    c_obs = np.asarray(observed_c, dtype=float)
    n = len(c_obs)
    w, hgt = int(cfg.camera.width), int(cfg.camera.height)
    world = SimWorld(cfg)
    world.reset()
    base = world.rod_points(r)
    center, yaw, scale = fit_placement(base, c_obs, w, hgt)
    view = NominalView(scale, center, yaw, w, hgt)
    shapes = []
    for j in range(r.size):
        for sign in (1.0, -1.0):
            world.rod_points(r)  # back on the start branch before each step
            d = np.zeros_like(r)
            d[j] = sign * h * sat[j]
            shapes.append(world.rod_points(r + d))
    c = view_centerlines(np.asarray([base] + shapes), view, n, None, None)
    fit_px = float(np.sqrt(np.mean(np.sum((c[0] - c_obs) ** 2, axis=1))))
    if map_error != "none":
        c = _wrong_map(c, w, hgt, map_error)
    s = np.asarray(encode_batch(c[1:]), dtype=float)
    J = ((s[0::2] - s[1::2]) / (2.0 * h)).T
    return J, {"px_per_m": float(scale), "center": [float(center[0]), float(center[1])], "yaw": float(yaw),
               "fit_px": fit_px, "map_error": map_error}
