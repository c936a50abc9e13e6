"""The pose → pixel map of an uncalibrated camera, fitted to what it shows of the rod (pure numpy, no I/O).

The simulator's Jacobian J_sim = ∂f(c̄(r̃))/∂r̃ (`rodservo.sim.shapes_from_sim.sim_jacobian`) needs the map
from the rod's plane [m] to the image [px]. It is calibration, so the servo estimates it from the frames it
already has: the simulated rod at the measured poses against the centerlines the camera shows there.

The model (`CameraView`) is a pinhole camera above the rod's plane, as a real webcam on a mount is, and as
`rodservo.sim.camera.PinholeCamera` draws it: the rod-plane point `center` on the optical axis, turned by
`yaw` about the vertical, `px_per_m` pixels per metre there, tilted off the vertical by `tilt` (about the
image's u and v axes; a homography of the plane), with radial lens distortion k1 (and k2) about the image
centre. The focal length is not measured (a webcam's datasheet gives it, a first frame does not): it is
`focal_length_px` (the C270's 715 px at 640 px width, scaled with the width); only tilt / focal length and
k1 / focal length² act on the image, so a wrong focal length is absorbed by the fitted tilt and k1 (exactly
for k1, to first order in the tilt). A similarity (scale, rotation, offset: the map before) is this model
with no tilt and no distortion.

`fit_view` fits it by Gauss-Newton / Levenberg-Marquardt to one or more frames (simulated rod points at the
frame's pose, observed N-point centerline): each residual is the observed point minus the model's point,
both at equal arc length in the image (so the map's stretch along the rod moves no point sideways), over
`sigma_px` (the pipeline's centerline error, 0.1-0.5 px). Tilt and distortion are weakly pinned by one
frame of one rod shape, so each has a Gaussian prior around zero with the spread a webcam on a mount has
(`PRIOR_TILT_RAD` 2°, `PRIOR_K1` 0.08, `PRIOR_K2` 0.03): a maximum-a-posteriori fit that stays near the
similarity where the frames say nothing, and follows them where they do. More frames at other poses (the
rod moved: other shapes in other parts of the image) pin it further.

Measured (README, *J₀ from the simulator*): on the rig of `bench/rig_new_lab.yaml` (tilt 1.4°/1.7°, k1 −0.09)
the first frame's fit cuts ‖J_sim − J‖/‖J‖ from 0.29 (similarity) to 0.09; k2 adds nothing there.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from rodservo.geometry import resample_polyline

NOMINAL_FOCAL_PX_PER_WIDTH = 715.0 / 640.0  # a Logitech C270 (rodservo.sim.camera.DEFAULT_FOCAL_LENGTH_PX)
PRIOR_TILT_RAD = 0.035  # 2°: a webcam on a mount, levelled by eye
PRIOR_K1 = 0.08  # a webcam's barrel distortion: k1 -0.02..-0.12 at its focal length
PRIOR_K2 = 0.03
TERMS = ("tilt", "k1", "k2")


@dataclass(frozen=True)
class CameraView:
    """A pinhole camera above the rod's plane (module docstring); `project` maps table points [m] to pixels."""

    center: tuple[float, float]
    yaw: float
    px_per_m: float
    width: int
    height: int
    tilt: tuple[float, float] = (0.0, 0.0)
    k1: float = 0.0
    k2: float = 0.0
    focal_length_px: float | None = None

    @property
    def focal(self) -> float:
        return float(self.focal_length_px if self.focal_length_px is not None
                     else NOMINAL_FOCAL_PX_PER_WIDTH * self.width)

    def project(self, points_xy) -> np.ndarray:
        """(K, 2) rod-plane points [m] → (K, 2) pixels (u, v)."""
        p = np.atleast_2d(np.asarray(points_xy, dtype=float))
        c0 = np.array([(self.width - 1) / 2.0, (self.height - 1) / 2.0])
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        if self.tilt == (0.0, 0.0) and self.k1 == 0.0 and self.k2 == 0.0:  # the similarity, in closed form
            d = p - np.asarray(self.center)
            return c0 + self.px_per_m * np.stack([c * d[:, 0] + s * d[:, 1], s * d[:, 0] - c * d[:, 1]], axis=1)
        f = self.focal
        ax, ay = self.tilt
        r0 = np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]]).T
        rx = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(ax), -np.sin(ax)], [0.0, np.sin(ax), np.cos(ax)]])
        ry = np.array([[np.cos(ay), 0.0, np.sin(ay)], [0.0, 1.0, 0.0], [-np.sin(ay), 0.0, np.cos(ay)]])
        R = r0 @ rx @ ry  # as rodservo.sim.camera.PinholeCamera
        z = R[:, 2]
        position = np.array([self.center[0], self.center[1], 0.0]) - (f / self.px_per_m / -z[2]) * z
        q = (np.concatenate([p, np.zeros((len(p), 1))], axis=1) - position) @ R
        if np.any(q[:, 2] <= 0.0):
            raise ValueError("CameraView.project: a point lies behind the camera")
        xy = q[:, :2] / q[:, 2:3]
        r2 = np.sum(xy * xy, axis=1, keepdims=True)
        return c0 + f * xy * (1.0 + self.k1 * r2 + self.k2 * r2 * r2)

    def centerline(self, points_xy, n_points: int) -> np.ndarray:
        """The rod (points left → right) as the pipeline gives it: N points at equal arc length in the image,
        from the right gripper (`rodservo.sim.camera.true_centerline_px`)."""
        return resample_polyline(self.project(points_xy)[::-1], n_points)

    def as_dict(self) -> dict:
        return {"center": [float(v) for v in self.center], "yaw": float(self.yaw), "px_per_m": float(self.px_per_m),
                "tilt": [float(v) for v in self.tilt], "k1": float(self.k1), "k2": float(self.k2),
                "focal_length_px": self.focal}

    def _vector(self) -> np.ndarray:
        return np.array([self.center[0], self.center[1], self.yaw, np.log(self.px_per_m), self.tilt[0], self.tilt[1],
                         self.k1, self.k2])

    def _with(self, v: np.ndarray) -> CameraView:
        return replace(self, center=(float(v[0]), float(v[1])), yaw=float(v[2]), px_per_m=float(np.exp(v[3])),
                       tilt=(float(v[4]), float(v[5])), k1=float(v[6]), k2=float(v[7]))


@dataclass(frozen=True)
class ViewFit:
    """What `fit_view` found: the view, its RMS residual per point [px] and the similarity's (the fit's start)."""

    view: CameraView
    rms_px: float
    similarity_rms_px: float
    frames: int
    terms: tuple[str, ...]

    def line(self) -> str:
        v = self.view
        extra = []
        if "tilt" in self.terms:
            extra.append(f"tilt {np.degrees(v.tilt[0]):.1f}°/{np.degrees(v.tilt[1]):.1f}°")
        if "k1" in self.terms:
            extra.append(f"k1 {v.k1:.3f}")
        if "k2" in self.terms:
            extra.append(f"k2 {v.k2:.3f}")
        return (f"camera fitted to {self.frames} frame{'s' if self.frames != 1 else ''}: {v.px_per_m:.0f} px/m, yaw "
                f"{np.degrees(v.yaw):.1f}°{', ' + ', '.join(extra) if extra else ''}; {self.rms_px:.2f} px RMS "
                f"(similarity {self.similarity_rms_px:.2f} px)")


def fit_similarity(rod_points_xy, centerline_px, width: int, height: int
                   ) -> tuple[tuple[float, float], float, float]:
    """(center [m], yaw [rad], px per metre) of the similarity that maps the rod's points `rod_points_xy`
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


def similarity_start(rod_points_xy, centerline_px, width: int, height: int) -> CameraView:
    """The similarity that puts the rod's points best onto the centerline (`fit_similarity`): the fit's start."""
    center, yaw, scale = fit_similarity(rod_points_xy, centerline_px, width, height)
    return CameraView(center, yaw, scale, int(width), int(height))


def fit_view(frames, width: int, height: int, *, terms=("tilt", "k1"), start: CameraView | None = None,
             sigma_px: float = 0.5, iterations: int = 40) -> ViewFit:
    """Fit a `CameraView` to `frames`, [(rod points (K, 2) table frame [m], observed centerline (N, 2) px)],
    the first of which gives the similarity it starts from (module docstring). `terms`: which of 'tilt',
    'k1', 'k2' are fitted beyond the similarity (none: the similarity alone)."""
    frames = [(np.asarray(p, dtype=float), np.asarray(c, dtype=float)) for p, c in frames]
    if not frames:
        raise ValueError("fit_view: no frames")
    bad = [t for t in terms if t not in TERMS]
    if bad:
        raise ValueError(f"fit_view: terms {bad} not allowed; expected some of {', '.join(TERMS)}")
    n = len(frames[0][1])
    view0 = start or similarity_start(frames[0][0], frames[0][1], width, height)
    free = [0, 1, 2, 3] + ([4, 5] if "tilt" in terms else []) + ([6] if "k1" in terms else []) \
        + ([7] if "k2" in terms else [])
    prior_sd = {4: PRIOR_TILT_RAD, 5: PRIOR_TILT_RAD, 6: PRIOR_K1, 7: PRIOR_K2}
    steps = np.array([1e-5, 1e-5, 1e-5, 1e-5, 1e-5, 1e-5, 1e-4, 1e-4])
    sizes = [len(p) for p, _ in frames]
    points = np.concatenate([p for p, _ in frames])  # every frame in one projection (the fit's cost is per call)
    observed = np.stack([c for _, c in frames])
    if observed.shape[1:] != (n, 2):
        raise ValueError("fit_view: every frame's centerline needs the same (N, 2) shape")

    def model(v: np.ndarray) -> np.ndarray:
        px = view0._with(v).project(points)
        return _resample_batch(np.split(px, np.cumsum(sizes)[:-1]), n)

    def residuals(v: np.ndarray) -> np.ndarray:
        pri = np.array([v[i] / prior_sd[i] for i in free if i in prior_sd])
        return np.concatenate([((model(v) - observed) / sigma_px).ravel(), pri])

    def rms(v: np.ndarray) -> float:
        return float(np.sqrt(np.mean(np.sum((model(v) - observed) ** 2, axis=2))))

    v = view0._vector()
    rms0 = rms(v)
    r = residuals(v)
    cost, lam = float(r @ r), 1e-3
    for _ in range(iterations if len(free) > 0 else 0):
        J = np.empty((len(r), len(free)))
        for a, i in enumerate(free):
            t = v.copy()
            t[i] += steps[i]
            J[:, a] = (residuals(t) - r) / steps[i]
        A, g = J.T @ J, J.T @ r
        improved = False
        while lam < 1e10:
            try:
                d = np.linalg.solve(A + lam * np.diag(np.maximum(np.diag(A), 1e-12)), -g)
            except np.linalg.LinAlgError:
                lam *= 4.0
                continue
            t = v.copy()
            t[free] += d
            rt = residuals(t)
            ct = float(rt @ rt)
            if np.isfinite(ct) and ct < cost:
                v, r, improved = t, rt, cost - ct > 1e-6 * cost
                cost, lam = ct, max(lam / 3.0, 1e-9)
                break
            lam *= 4.0
        if not improved:
            break
    return ViewFit(view0._with(v), rms(v), rms0, len(frames), tuple(t for t in TERMS if t in terms))


def _resample_batch(polylines, n: int) -> np.ndarray:
    """(B, n, 2): each (K_b, 2) polyline, reversed (the rod's points run left → right, a centerline from the
    right gripper), at `n` points of equal arc length (`rodservo.geometry.resample_polyline`, all at once)."""
    if len({len(p) for p in polylines}) != 1:
        return np.stack([resample_polyline(p[::-1], n) for p in polylines])
    P = np.stack(polylines)[:, ::-1]
    seg = np.linalg.norm(np.diff(P, axis=1), axis=2)
    s = np.concatenate([np.zeros((len(P), 1)), np.cumsum(seg, axis=1)], axis=1)  # (B, K)
    t = s[:, -1:] * np.linspace(0.0, 1.0, n)[None, :]  # (B, n)
    k = np.clip(np.sum(s[:, None, :] <= t[:, :, None], axis=2) - 1, 0, P.shape[1] - 2)  # segment of each target
    s0 = np.take_along_axis(s, k, axis=1)
    ds = np.take_along_axis(s, k + 1, axis=1) - s0
    w = np.where(ds > 0, (t - s0) / np.where(ds > 0, ds, 1.0), 0.0)[:, :, None]
    a = np.take_along_axis(P, k[:, :, None], axis=1)
    b = np.take_along_axis(P, k[:, :, None] + 1, axis=1)
    return a + w * (b - a)
