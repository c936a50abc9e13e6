"""A USB webcam's flaws for the simulated camera: lens, light, shadows, the grippers and arms in
view, motion blur, sensor noise, MJPG compression, auto-exposure drift, table texture and the
rod's sheen. Pure functions and one renderer class; no I/O (OpenCV's JPEG codec runs in memory).

Every effect is a key of `SimCameraConfig` (``camera.sim.*``) that defaults to null, "the
preset's value"; ``camera.sim.preset`` picks the preset: ``ideal`` (every effect off: the
exact renderer the packaged feature models were trained on) or ``webcam``. The camera's clock
(``exposure_s``, ``latency_s``, ``phase_s``, ``clock_error_ppm``) is applied by the camera driver
(`rodservo.drivers.camera_sim.SimCamera`); the lens (``tilt``, ``distortion``) by
`rodservo.sim.camera.PinholeCamera`; the rest here.

The ``webcam`` preset: a Logitech C270 (the paper's camera, Section V) at 640×480 MJPG, 30 fps,
about 0.7 m above the rod, in typical lab light.

| key | webcam | where the number comes from |
|---|---|---|
| `camera.fps` | 30 Hz (unchanged key) | the C270's UVC descriptors offer 640×480 MJPG at 30 fps (the mbed LogitechC270
driver's frame table); the paper runs it at 30 fps |
| `focal_length_px` | 715 px (the default in both presets) | the Horus/Ciclop 3D-scanner docs calibrate a C270 at
1280×960 to fx = fy = 1430 px → 715 px at 640×480; consistent with Logitech's 55° diagonal field of view at 720p
(2·atan(734/1430) = 54°) |
| `height` | 0.715 m (default in both presets) | chosen so that focal_px = 715 / 0.715 = 1000 px/m, the scale the
packaged models were trained on (the image covers 0.64 × 0.48 m of the rod's plane) |
| `tilt` | [0.026, −0.017] rad (1.5°, −1°) | a camera levelled by hand on a clamp or tripod: typical lab value |
| `distortion` | [−0.05, 0.02] | mild barrel, ≈ 5 px at the corners. The Horus docs run their C270 with distortion
correction off, i.e. it is small; the value is a typical webcam-lens magnitude, not a C270 calibration |
| `exposure_s` | 0.02 s | indoor auto-exposure under 50 Hz mains light (multiples of 10 ms do not flicker); typical lab
value |
| `latency_s` | 0.05 s | issue #13: MJPG frames arrive 50-100 ms late (readout ≈ one frame, encoding, USB, decoding).
Mid-exposure to delivery = exposure/2 + latency = 60 ms; the loop reads each frame 60-93 ms after its timestamp |
| `phase_s` | 0.011 s | the camera's clock is not synchronised with the loop's: any value in [0, 1/fps) |
| `clock_error_ppm` | 50 | a typical crystal's tolerance (±50 ppm): the frame phase walks one period in ≈ 11 min |
| `motion_blur` | on | follows from the exposure |
| `read_noise` | 1.5 grey levels | typical small-pixel CMOS (a few e⁻ at ≈ 0.05 grey levels per e⁻, plus quantisation) |
| `shot_noise` | 0.05 (variance per grey level) | 255 / full well, ≈ 5000 e⁻ for the C270's ≈ 2.8 µm pixels: std 2.5
grey levels at mid grey |
| `jpeg_quality` | 80 | typical webcam MJPG quality (≈ 1-2 bits per pixel); not measured on a C270 |
| `vignetting` | 0.2 at the corners | what is left after a webcam ISP's lens-shading correction (cos⁴ of the 29° corner
angle alone is 43 %) |
| `light_gradient` | 0.25 across the image | ceiling lights or a window off to one side: typical lab |
| `light_direction` | azimuth 2.3, elevation 1.05 rad (60°) | one dominant ceiling fixture |
| `shadow_strength`, `shadow_softness_px` | 0.35, 5 px | diffuse lab light: soft partial shadows from an extended
fixture |
| `exposure_drift`, `..._period_s` | 4 %, 15 s | auto-exposure hunting and mains/daylight change: typical |
| `texture`, `texture_scale_px` | 3 %, 1.5 px | a plain laminate table: typical |
| `rod_sheen` | 0.3 | a glossy plastic-sheathed rod under a ceiling light |
| `grippers` | on | UR5 arms (light grey) with Robotiq 2F-85 grippers (dark housing, aluminium fingers) |

Rendering order (one frame): table (texture) → its shadows → arm stubs → rod (coverage averaged
over the exposure: motion blur) and its sheen → gripper housings and fingers → markers (also
averaged) → occluders → extra `Shadow` regions → defocus blur → light gradient × vignetting ×
auto-exposure gain → shot + read noise → 8 bits → MJPG round trip. Geometry goes through the
full camera model (tilt, distortion, perspective of raised parts: the housing's top is 3 cm and
the arm 12 cm above the rod's plane), so the true centerline and every drawn edge agree.
"""
from __future__ import annotations

import functools
import math
from typing import Any

import cv2
import numpy as np

from rodservo.sim.camera_model import (  # noqa: F401 - the effects and presets, kept importable from here
    IDEAL,
    PRESETS,
    WEBCAM,
    Effects,
    PinholeCamera,
    SimCameraConfig,
    resolve_effects,
)
from rodservo.sim.draw import (
    _SHIFT,
    FILL_LEVEL,
    _blend,
    _fix,
    disc_coverage_px,
    draw_overlays,
    marker_points_xy,
    rod_fill_levels_px,
)

# ---------------------------------------------------------------------------------------
# static layers


def gradient_gain(width: int, height: int, amount: float, angle: float) -> np.ndarray:
    """(H, W) float32 light gain growing linearly along image direction `angle`: from
    1 − amount/2 at the image's darkest corner to 1 + amount/2 at its brightest."""
    d = np.array([np.cos(angle), np.sin(angle)])
    c0 = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    corners = np.array([[0, 0], [width - 1, 0], [0, height - 1], [width - 1, height - 1]], float) - c0
    span = float(np.ptp(corners @ d)) or 1.0
    u = (np.arange(width, dtype=np.float32) - c0[0]) * np.float32(d[0] / span)
    v = (np.arange(height, dtype=np.float32) - c0[1]) * np.float32(d[1] / span)
    return (1.0 + np.float32(amount) * (v[:, None] + u[None, :])).astype(np.float32)


def vignetting_gain(width: int, height: int, amount: float) -> np.ndarray:
    """(H, W) float32 gain 1 − amount · (r / r_corner)², r from the image centre."""
    c0 = np.array([(width - 1) / 2.0, (height - 1) / 2.0])
    u = (np.arange(width, dtype=np.float32) - np.float32(c0[0])) ** 2
    v = (np.arange(height, dtype=np.float32) - np.float32(c0[1])) ** 2
    return (1.0 - np.float32(amount / (c0 ** 2).sum()) * (v[:, None] + u[None, :])).astype(np.float32)


def table_image(width: int, height: int, color, texture: float, scale_px: float, seed: int) -> np.ndarray:
    """(H, W, 3) uint8 table: `color` with a grey texture of relative std `texture` and grain
    `scale_px` (low-passed Gaussian noise, renormalised to unit std)."""
    row = np.tile(np.asarray(color, np.uint8), width).reshape(1, width, 3)
    img = np.repeat(row, height, axis=0)
    if texture <= 0:
        return img
    n: np.ndarray = np.random.default_rng([int(seed), 7]).standard_normal((height, width)).astype(np.float32)
    if scale_px > 0:
        n = cv2.GaussianBlur(n, (0, 0), scale_px)
    n /= max(float(n.std()), 1e-6)
    gain = 1.0 + np.float32(texture) * n
    return np.clip(np.rint(img.astype(np.float32) * gain[..., None]), 0, 255).astype(np.uint8)


def exposure_gain(t: float, amount: float, period_s: float, seed: int) -> float:
    """Slow auto-exposure wander at time `t` [s] since the camera started: 1 + amount ×
    (0.7 sin(2πt/T + φ₁) + 0.3 sin(2πt/(0.37 T) + φ₂)), phases from `seed` (bounded by ±amount)."""
    if amount <= 0:
        return 1.0
    ph = _drift_phases(int(seed))
    w = 2 * math.pi * float(t) / period_s
    return float(1.0 + amount * (0.7 * math.sin(w + ph[0]) + 0.3 * math.sin(w / 0.37 + ph[1])))


@functools.lru_cache(maxsize=64)
def _drift_phases(seed: int) -> tuple[float, float]:
    a, b = np.random.default_rng([seed, 11]).uniform(0, 2 * np.pi, 2)
    return float(a), float(b)


# ---------------------------------------------------------------------------------------
# sensor


class NoiseBank:
    """Standard normal float32 noise for whole frames at a fraction of the cost of drawing it
    (≈ 12 ms per 640×480×3 frame): one bank drawn once from `seed`, and per frame a window at
    an offset drawn from (seed, frame index). Spatially white; the same pixel in two frames
    gets independent values unless the offsets coincide (1 in `spare`)."""

    def __init__(self, size: int, seed: int, spare: int = 1 << 17):
        self.size, self.spare = int(size), int(spare)
        self.bank = np.random.default_rng([int(seed), 3]).standard_normal(self.size + self.spare, dtype=np.float32)

    def window(self, rng: np.random.Generator, size: int | None = None) -> np.ndarray:
        """`size` (default: a whole frame's) values from an offset drawn from `rng`."""
        o = int(rng.integers(0, self.spare))
        return self.bank[o:o + (self.size if size is None else int(size))]


def add_sensor_noise(img: np.ndarray, read_noise: float, shot_noise: float, extra_std: float,
                     unit_noise: np.ndarray, work: np.ndarray | None = None) -> np.ndarray:
    """float32 image (grey levels, ≥ 0) plus noise of variance read² + shot · signal + extra², in
    place; `unit_noise`: standard normal values, one per element; `work`: a float32 buffer of
    the image's shape (allocated when None)."""
    z = unit_noise.reshape(img.shape)
    var0 = float(read_noise ** 2 + extra_std ** 2)
    if shot_noise > 0:
        sigma = np.empty_like(img) if work is None else work
        cv2.addWeighted(img, float(shot_noise), img, 0.0, var0, dst=sigma)
        cv2.sqrt(sigma, dst=sigma)
        cv2.multiply(sigma, z, dst=sigma)
        cv2.add(img, sigma, dst=img)
    else:
        cv2.scaleAdd(z, float(np.sqrt(var0)), img, dst=img)
    return img


def mjpg_roundtrip(img: np.ndarray, quality: int) -> np.ndarray:
    """Encode with OpenCV's JPEG codec at `quality` (4:2:2 chroma, as UVC MJPG) and decode."""
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    if hasattr(cv2, "IMWRITE_JPEG_SAMPLING_FACTOR"):
        params += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422]
    ok, buf = cv2.imencode(".jpg", img, params)
    if not ok:  # pragma: no cover - OpenCV always encodes a uint8 BGR image
        raise RuntimeError("cv2.imencode failed")
    out = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if out is None:  # pragma: no cover - it decodes what it encoded
        raise RuntimeError("cv2.imdecode failed")
    return out


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """Peak signal-to-noise ratio [dB] of two uint8 images."""
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0 ** 2 / mse)


# ---------------------------------------------------------------------------------------
# the grippers and arms (gripper frame: x along phi, the direction the rod leaves; y to its left)

HOUSING = ((-0.070, -0.012), (-0.035, 0.035), 0.03)  # x range, y range, height of its top above the rod plane
HOUSING_BOTTOM = -0.01
FINGERS = [((-0.016, 0.008), (0.0065, 0.0145), 0.01), ((-0.016, 0.008), (-0.0145, -0.0065), 0.01)]
ARM = ((-0.200, -0.065), (-0.040, 0.040), 0.12)  # the stub of the arm behind the housing


def _outline(xr, yr, step: float) -> np.ndarray:
    """A rectangle's closed outline, edges split every `step` metres (so lens distortion bends them)."""
    c = np.array([[xr[0], yr[0]], [xr[1], yr[0]], [xr[1], yr[1]], [xr[0], yr[1]], [xr[0], yr[0]]], float)
    pts = []
    for a, b in zip(c[:-1], c[1:], strict=True):
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        pts.append(a + (b - a) * (np.arange(n)[:, None] / n))
    return np.concatenate(pts)


_PARTS: dict[str, Any] = {"arm": (_outline(*ARM[:2], 0.01), ARM[2]),
          "housing": (_outline(*HOUSING[:2], 0.01), HOUSING[2]),
          "fingers": [(_outline(xr, yr, 0.005), z) for xr, yr, z in FINGERS]}


_ALL: np.ndarray = np.concatenate([_PARTS["arm"][0], _PARTS["housing"][0]] + [o for o, _ in _PARTS["fingers"]])
_CUTS: np.ndarray = np.cumsum([len(_PARTS["arm"][0]), len(_PARTS["housing"][0])]
                              + [len(o) for o, _ in _PARTS["fingers"]])[:-1]
_PER_GRIPPER = 2 + len(FINGERS)  # outlines drawn per gripper: arm, housing, fingers


def _to_table(pose, pts: np.ndarray) -> np.ndarray:
    x, y, phi = (float(v) for v in pose)
    c, s = math.cos(phi), math.sin(phi)
    return np.stack([x + c * pts[:, 0] - s * pts[:, 1], y + s * pts[:, 0] + c * pts[:, 1]], axis=1)


def gripper_parts(pose) -> dict:
    """Table-frame outlines (K, 2) and top heights [m] of one gripper's parts: 'arm', 'housing'
    (each (outline, z)) and 'fingers' (a list of two)."""
    arm, housing, *fingers = np.split(_to_table(pose, _ALL), _CUTS)
    return {"arm": (arm, ARM[2]), "housing": (housing, HOUSING[2]),
            "fingers": [(f, z) for f, (_, z) in zip(fingers, _PARTS["fingers"], strict=False)]}


# ---------------------------------------------------------------------------------------
# the renderer


class WebcamRenderer:
    """Renders frames with the effects of `style` (resolved against its preset) through
    `camera`. Build once per camera; it caches everything that does not move: the table and
    its texture, the light (gradient × vignetting), the sensor noise bank, and a bank of
    finished background frames (the lit table with its own noise, through the MJPG round
    trip). Each frame then draws, lights, noises and compresses only the region where
    something is (`dynamic_box`: the rod over its exposure, the grippers, arms, markers and
    their shadows, padded and aligned to the JPEG blocks), and of that region only the JPEG
    blocks that differ from the bare table are lit, noised and coded (`_expose_changed`), into
    one of those background frames; `render(..., full_frame=True)` (and any frame with
    occluders, `Shadow` regions or a defocus blur, or a frame size that the blocks do not
    divide) processes the whole drawn region the same way, with fresh noise everywhere.
    ≈ 4.3 ms of CPU per 640×480 frame, p99 ≈ 5-6 ms on a shared 2-vCPU VM, against 5.4 / 6-11 ms
    before (`bench/render_cost.py --reference`, which also compares the look)."""

    background_frames = 16  # the finished background frames kept (~15 MB); frame k shows number k mod 16
    block = (16, 8)  # the dynamic region is aligned to JPEG's 4:2:2 MCU (16×8 px), so its blocks stay the frame's
    full_frame_above = 0.85  # (frames the blocks do not divide) a region larger than this fraction: the whole frame

    def __init__(self, camera: PinholeCamera, style: SimCameraConfig, rod_height: float | None = None):
        self.camera, self.style = camera, style
        self.fx = style.effects()
        self.rod_height = float(style.rod_height if rod_height is None else rod_height)
        w, h = camera.width, camera.height
        self.table = table_image(w, h, style.background, self.fx.texture, self.fx.texture_scale_px, style.seed)
        gain = None
        if self.fx.light_gradient > 0:
            gain = gradient_gain(w, h, self.fx.light_gradient, self.fx.light_gradient_angle)
        if self.fx.vignetting > 0:
            v = vignetting_gain(w, h, self.fx.vignetting)
            gain = v if gain is None else gain * v
        self.gain = None if gain is None else np.ascontiguousarray(np.repeat(gain[..., None], 3, axis=2))
        self.noisy = self.fx.read_noise > 0 or self.fx.shot_noise > 0 or style.noise_std > 0
        self.noise = NoiseBank(h * w * 3, style.seed) if self.noisy else None
        az, el = self.fx.light_direction
        self.shadow_shift = -np.array([np.cos(az), np.sin(az)]) / np.tan(max(el, 0.05))  # per metre of height
        self._light_img: float | None = None
        self._backgrounds: list[np.ndarray] | None = None
        self._gain_tiles: np.ndarray | None = None  # `gain` as (rows, columns) of MCUs, each (8, 16, 3)

    # -- geometry ------------------------------------------------------------------------
    def _px(self, pts_xy: np.ndarray, z: float) -> np.ndarray:
        p = np.asarray(pts_xy, float)
        if z == 0.0:
            return self.camera.project(p)
        return self.camera.project(np.concatenate([p, np.full((len(p), 1), z)], axis=1))

    def _px_many(self, items: list[tuple[np.ndarray, float]]) -> list[np.ndarray]:
        """Several (outline, height) pairs projected in one call."""
        if not items:
            return []
        pts = np.concatenate([np.concatenate([np.asarray(o, float), np.full((len(o), 1), z)], axis=1)
                              for o, z in items])
        uv = self.camera.project(pts)
        return np.split(uv, np.cumsum([len(o) for o, _ in items])[:-1])

    def _scene(self, rods_xy, grippers_seq) -> dict:
        """Everything a frame draws, projected to pixels (the image's frame): the rod's samples in
        one projection, the grippers' parts, markers and shadows in another."""
        fx, style = self.fx, self.style
        mid = len(rods_xy) // 2
        grippers = grippers_seq[mid] if grippers_seq is not None else None
        parts = [gripper_parts(g) for g in grippers] if grippers is not None and fx.grippers else []
        items, colors = [], []  # the parts (arm; housing and fingers), then the markers, then the shadows
        for pt in parts:
            items += [pt["arm"], pt["housing"], *pt["fingers"]]
            colors += [style.arm_color, style.gripper_color] + [style.finger_color] * len(pt["fingers"])
        n_parts = len(items)
        marker_z = HOUSING[2] if parts else 0.0  # the marker is a sticker on the housing's top
        if grippers_seq is not None:
            g = np.asarray(grippers_seq, float).reshape(len(grippers_seq), -1, 3)
            m = marker_points_xy(g.reshape(-1, 3), style.marker_offset).reshape(len(g), -1, 2)
            items += [(mk, marker_z) for mk in m]
        n_drawn = len(items)
        if fx.shadow_strength > 0:
            items += self._shadow_items(rods_xy[mid], parts)
        uv = self._px_many(items)
        rods = np.split(self.camera.project(np.concatenate(rods_xy)), np.cumsum([len(r) for r in rods_xy])[:-1])
        arms = [(uv[i], colors[i]) for i in range(0, n_parts, _PER_GRIPPER)]
        housings = [(uv[i], colors[i]) for i in range(n_parts) if i % _PER_GRIPPER]
        scene = {"rods": rods, "arms": arms, "housings": housings,
                 "shadows": self._shadow_outlines(uv[n_drawn:], len(parts)) if fx.shadow_strength > 0 else None,
                 "markers": None, "marker_r": 0.0}
        if grippers_seq is not None:
            scene["markers"] = uv[n_parts:n_drawn]
            scene["marker_r"] = style.marker_radius_px * self.camera.scale_at(marker_z) / self.camera.focal_px
        return scene

    def dynamic_box(self, scene: dict) -> tuple[int, int, int, int] | None:
        """(u0, v0, u1, v1) around everything the frame draws (shadows' penumbra, the rod's
        width and a JPEG block of margin included), aligned to `block`; None: nothing in view."""
        w, h = self.camera.width, self.camera.height
        boxes = []

        def add(pts, margin):
            p = np.asarray(pts, float).reshape(-1, 2)
            if len(p):
                boxes.append(np.concatenate([p.min(0) - margin, p.max(0) + margin]))

        half = 0.5 * float(self.style.rod_width_px) + 2.0
        for r in scene["rods"]:
            add(r, half)
        for u, _ in scene["arms"] + scene["housings"]:
            add(u, 2.0)
        for m in scene["markers"] or ():
            add(m, scene["marker_r"] + 2.0)
        if scene["shadows"] is not None:
            rod_uv, thick, hulls = scene["shadows"]
            pen = 3.0 * float(self.fx.shadow_softness_px) + 4.0
            add(rod_uv, thick + pen)
            for u in hulls:
                add(u, pen)
        if not boxes:
            return None
        b = np.stack(boxes)
        gu, gv = self.block
        lo, hi = b[:, :2].min(0) - (gu, gv), b[:, 2:].max(0) + (gu, gv)  # one MCU of margin (the codec's upsampling)
        u0, v0 = max(0, int(np.floor(lo[0] / gu)) * gu), max(0, int(np.floor(lo[1] / gv)) * gv)
        u1, v1 = min(w, int(np.ceil(hi[0] / gu)) * gu), min(h, int(np.ceil(hi[1] / gv)) * gv)
        if u0 >= u1 or v0 >= v1:
            return None
        return u0, v0, u1, v1

    # -- layers (drawn into `img`, whose top-left pixel is `o` = (u, v) of the frame) -----------
    def _shadow_items(self, rod_xy: np.ndarray, parts: list[dict]) -> list[tuple[np.ndarray, float]]:
        """Where the rod, housings and arms block the light on the table: (table points, the
        table's height) of the rod's shadow, then of each gripper's housing top and bottom and arm."""
        table_z = -self.rod_height
        items = [(np.asarray(rod_xy, float) + (0.0 - table_z) * self.shadow_shift, table_z)]
        for pt in parts:  # where the housing's top and bottom and the arm fall on the table
            outline = pt["housing"][0]
            items += [(outline + (z - table_z) * self.shadow_shift, table_z) for z in (HOUSING[2], HOUSING_BOTTOM)]
            items.append((pt["arm"][0] + (ARM[2] - table_z) * self.shadow_shift, table_z))
        return items

    def _shadow_outlines(self, uv: list[np.ndarray], n_grippers: int):
        """The shadows in pixels (`_shadow_items` projected): (the rod's shadow polyline, its
        thickness [px], the housings' and arms' shadow outlines)."""
        scale = self.camera.scale_at(-self.rod_height) / self.camera.focal_px
        hulls = []
        for k in range(n_grippers):
            top, bottom, arm = uv[1 + 3 * k:4 + 3 * k]
            hulls += [cv2.convexHull(np.concatenate([top, bottom]).astype(np.float32))[:, 0].astype(float), arm]
        return uv[0], float(self.style.rod_width_px) * scale, hulls

    def _shadows(self, img: np.ndarray, shadows, o: np.ndarray) -> None:
        """Darken the table where the rod, housings and arms block the light (soft edges)."""
        rod_uv, thick_px, hulls = shadows
        h, w = img.shape[:2]
        s = 2  # drawn at half resolution: shadows are soft (`o` is even: the region is block-aligned)
        layer = np.zeros((h // s + 1, w // s + 1), np.uint8)
        thick = max(1, int(round(thick_px / s)))
        cv2.polylines(layer, [_fix((rod_uv - o) / s)], False, 255, thick, cv2.LINE_AA, _SHIFT)
        for hull, arm in zip(hulls[0::2], hulls[1::2], strict=False):
            cv2.fillPoly(layer, [_fix((hull - o) / s), _fix((arm - o) / s)], 255, cv2.LINE_AA, _SHIFT)
        bx, by, bw, bh = cv2.boundingRect(layer)
        if bw == 0 or bh == 0:
            return
        sig = self.fx.shadow_softness_px / s
        m = int(np.ceil(3 * sig)) + 1
        y0, y1 = max(0, by - m), min(layer.shape[0], by + bh + m)
        x0, x1 = max(0, bx - m), min(layer.shape[1], bx + bw + m)
        sub = layer[y0:y1, x0:x1]
        if sig > 0:
            sub = cv2.GaussianBlur(sub, (0, 0), sig)
        Y0, X0 = y0 * s, x0 * s
        Y1, X1 = min(h, y1 * s), min(w, x1 * s)
        light = cv2.addWeighted(sub, -float(self.fx.shadow_strength), sub, 0.0, 255.0)  # 255 where lit, 255 (1 -
        # strength) in a shadow's core
        up = cv2.resize(light, ((x1 - x0) * s, (y1 - y0) * s), interpolation=cv2.INTER_LINEAR)[:Y1 - Y0, :X1 - X0]
        region = img[Y0:Y1, X0:X1]
        region[:] = cv2.multiply(region, cv2.cvtColor(up, cv2.COLOR_GRAY2BGR), scale=1.0 / 255.0)

    def _fill(self, img: np.ndarray, outlines, o: np.ndarray) -> None:
        """Filled outlines (the arm stubs; the housings and fingers), each in its colour."""
        for uv, color in outlines:
            cv2.fillPoly(img, [_fix(uv - o)], _color(color), cv2.LINE_AA, _SHIFT)

    def _rod(self, img: np.ndarray, rods_px: list[np.ndarray]) -> None:
        """The rod, its coverage averaged over the exposure's samples (motion blur), and its
        sheen: a specular line along the rod, offset toward the light by a quarter of its width
        (both blended at the rod's pixels only, rounded once). `img` is C-contiguous."""
        style = self.style
        drawn = rod_fill_levels_px(img.shape[1], img.shape[0], rods_px, style.rod_width_px)
        if drawn is None:
            return
        levels, box = drawn
        above = cv2.compare(levels, 0.0, cv2.CMP_GT) if levels.dtype != np.uint8 else None  # type: ignore[call-overload]
        nz = cv2.findNonZero(levels if above is None else above)
        if nz is None:
            return
        bw = box[2] - box[0]
        xy = nz.reshape(-1, 2)
        local = xy[:, 1] * bw + xy[:, 0]  # the rod's pixels in its box, and in the image
        at = (xy[:, 1] + box[1]) * img.shape[1] + (xy[:, 0] + box[0])
        flat = img.reshape(-1, 3)  # a view: `img` is contiguous
        a = np.take(levels.reshape(-1), local).astype(np.float32)
        a *= np.float32(1.0 / FILL_LEVEL)
        a = a[:, None]
        px = np.take(flat, at, axis=0).astype(np.float32)
        px += a * (np.asarray(style.rod_color, np.float32) - px)
        if self.fx.rod_sheen > 0:
            if self._light_img is None:
                self._light_img = self.camera.project_angle(self.fx.light_direction[0])
            width = float(style.rod_width_px)
            off = 0.25 * width * np.array([np.cos(self._light_img), np.sin(self._light_img)])
            layer = np.zeros(levels.shape, np.uint8)
            thick = max(1, int(round(0.3 * width)))
            mid = rods_px[len(rods_px) // 2]
            cv2.polylines(layer, [_fix(mid + off - np.array(box[:2], float))], False, 255, thick, cv2.LINE_AA, _SHIFT)
            m = np.take(cv2.GaussianBlur(layer, (0, 0), max(0.5, 0.12 * width)).reshape(-1), local).astype(np.float32)
            m *= np.float32(self.fx.rod_sheen / 255.0)
            px += (m[:, None] * a) * (255.0 - px)
        flat[at] = np.rint(px).astype(np.uint8)

    def _markers(self, img: np.ndarray, markers_px: list[np.ndarray], radius: float) -> None:
        """Marker discs, coverage averaged over the exposure's samples."""
        for j in range(markers_px[0].shape[0]):
            drawn = disc_coverage_px(img.shape[1], img.shape[0], [m[j] for m in markers_px], radius)
            if drawn is not None:
                cov, (u0, v0, u1, v1) = drawn
                _blend(img[v0:v1, u0:u1], cov, self.style.marker_color)

    # -- light, sensor, MJPG ---------------------------------------------------------------
    def _expose(self, img: np.ndarray, box, ae: float, rng: np.random.Generator) -> np.ndarray:
        """A drawn uint8 region (`box` of the frame) through the light (gradient × vignetting ×
        auto-exposure gain `ae`), the sensor noise, 8 bits and the MJPG round trip."""
        u0, v0, u1, v1 = box
        img = self._sensor(img, None if self.gain is None else self.gain[v0:v1, u0:u1], ae, rng)
        if self.fx.jpeg_quality > 0:
            img = mjpg_roundtrip(img, self.fx.jpeg_quality)
        return img

    def _sensor(self, img: np.ndarray, gain: np.ndarray | None, ae: float, rng: np.random.Generator) -> np.ndarray:
        """uint8 pixels × the light `gain` (float32, the same shape; None: 1) × `ae`, plus the
        sensor noise, back to 8 bits (rounded, saturated); `img` itself when nothing applies."""
        fx, style = self.fx, self.style
        if gain is None and ae == 1.0 and not self.noisy:
            return img
        if gain is not None:
            f = cv2.multiply(img, gain, scale=ae, dtype=cv2.CV_32F)
        else:
            f = img.astype(np.float32)
            if ae != 1.0:
                cv2.addWeighted(f, ae, f, 0.0, 0.0, dst=f)
        if self.noisy:
            assert self.noise is not None  # made with `noisy`
            add_sensor_noise(f, fx.read_noise, fx.shot_noise, style.noise_std, self.noise.window(rng, f.size))
        cv2.max(f, 0.0, dst=f)
        return cv2.convertScaleAbs(f)  # rounds, saturates at 255

    def _tiled(self) -> bool:
        """The frame divides into JPEG MCUs (`block`): a frame's changed blocks can be coded alone."""
        gu, gv = self.block
        return self.camera.width % gu == 0 and self.camera.height % gv == 0

    def _expose_changed(self, img: np.ndarray, box, ae: float, rng: np.random.Generator, out: np.ndarray) -> None:
        """Only the MCUs (`block`) of the drawn region `img` (`box` of the frame) that differ from
        the bare table, through the light, the sensor noise and the codec, written into `out` (a
        background frame at gain `ae`). They are coded with their left and right neighbours (4:2:2
        chroma is upsampled across an MCU's side; the neighbours as `out` has them), as one strip
        one MCU row high: the codec's blocks are independent (its DCT, quantisation and
        horizontal-only chroma filters), so each changed MCU decodes as it would in the whole
        frame, but for its noise."""
        gu, gv = self.block
        u0, v0, u1, v1 = box
        th, tw = (v1 - v0) // gv, (u1 - u0) // gu
        d = cv2.absdiff(img, self.table[v0:v1, u0:u1]).reshape(th, gv, -1).max(axis=1)
        changed = d.reshape(th, tw, -1).max(axis=2) > 0
        if not changed.any():
            return
        coded = changed.copy()
        coded[:, 1:] |= changed[:, :-1]
        coded[:, :-1] |= changed[:, 1:]
        jj, ii = np.nonzero(changed)
        n = len(jj)
        rows = img.reshape(th, gv, tw, gu, 3).transpose(0, 2, 1, 3, 4)[jj, ii].reshape(n * gv, gu * 3)
        ty, tx = v0 // gv, u0 // gu
        gain = None
        if self.gain is not None:
            if self._gain_tiles is None:
                fh, fw = self.camera.height // gv, self.camera.width // gu
                self._gain_tiles = np.ascontiguousarray(self.gain.reshape(fh, gv, fw, gu, 3).transpose(0, 2, 1, 3, 4))
            gain = self._gain_tiles[jj + ty, ii + tx].reshape(n * gv, gu * 3)
        tiles = self._sensor(rows, gain, ae, rng).reshape(n, gv, gu, 3)
        fh, fw = out.shape[0] // gv, out.shape[1] // gu
        out_t = out.reshape(fh, gv, fw, gu, 3).transpose(0, 2, 1, 3, 4)  # a view: the frame's MCUs
        if self.fx.jpeg_quality > 0:  # the changed MCUs in raster order, beside them their neighbours from `out`
            cj, ci = np.nonzero(coded)
            keep = changed[cj, ci]
            strip = np.empty((gv, len(cj), gu, 3), np.uint8)
            strip[:, keep] = tiles.transpose(1, 0, 2, 3)
            strip[:, ~keep] = out_t[cj[~keep] + ty, ci[~keep] + tx].transpose(1, 0, 2, 3)
            coded_tiles = mjpg_roundtrip(strip.reshape(gv, len(cj) * gu, 3), self.fx.jpeg_quality)
            tiles = coded_tiles.reshape(gv, len(cj), gu, 3).transpose(1, 0, 2, 3)[keep]
        out_t[jj + ty, ii + tx] = tiles

    def background(self, index: int) -> np.ndarray:
        """Finished background frame `index` (mod `background_frames`): the lit table with its
        own noise (from (seed, 5, index)), through the MJPG round trip, at exposure gain 1."""
        if self._backgrounds is None:
            w, h = self.camera.width, self.camera.height
            n = self.background_frames if self.noisy else 1  # without noise every one is the same
            self._backgrounds = [self._expose(self.table.copy(), (0, 0, w, h), 1.0,
                                              np.random.default_rng([int(self.style.seed), 5, i])) for i in range(n)]
        return self._backgrounds[index % len(self._backgrounds)]

    def _lit_background(self, index: int, ae: float) -> np.ndarray:
        """A copy of background frame `index` at exposure gain `ae` (rounded, saturated)."""
        bg = self.background(index)
        return bg.copy() if ae == 1.0 else cv2.convertScaleAbs(bg, alpha=float(ae))

    # -- one frame ------------------------------------------------------------------------
    def render(self, rods_xy: list[np.ndarray], grippers_seq: list | None = None, *, frame_index: int = 0,
               t: float = 0.0, occluders=None, shadows=None, rng: np.random.Generator | None = None,
               full_frame: bool = False) -> np.ndarray:
        """H×W×3 BGR uint8 frame. `rods_xy`: the rod's table points (left → right) at equally
        spaced instants over the exposure (one = no motion blur; the middle one is mid-exposure);
        `grippers_seq`: the two gripper poses at the same instants (or None: no markers, no
        grippers); `frame_index` and `t` [s since the camera started] seed the noise and set the
        auto-exposure drift; `rng` (optional) picks the noise instead of (seed, frame_index);
        `full_frame`: fresh noise over the whole frame instead of a cached background outside
        the region where something is (class docstring)."""
        style = self.style
        w, h = self.camera.width, self.camera.height
        scene = self._scene(rods_xy, grippers_seq)
        rng = rng if rng is not None else np.random.default_rng([int(style.seed), int(frame_index)])
        ae = exposure_gain(t, self.fx.exposure_drift, self.fx.exposure_drift_period_s, style.seed)
        full = full_frame or bool(occluders) or bool(shadows) or style.blur_px > 0
        box = (0, 0, w, h) if full else self.dynamic_box(scene)
        tiled = not full and self._tiled()
        if not tiled and box is not None and (box[2] - box[0]) * (box[3] - box[1]) > self.full_frame_above * w * h:
            box = (0, 0, w, h)
        if box is None:
            return self._lit_background(frame_index, ae)
        u0, v0, u1, v1 = box
        o = np.array([u0, v0], float)
        img = self.table[v0:v1, u0:u1].copy()
        if scene["shadows"] is not None:
            self._shadows(img, scene["shadows"], o)
        self._fill(img, scene["arms"], o)
        self._rod(img, [r - o for r in scene["rods"]])
        self._fill(img, scene["housings"], o)
        if scene["markers"] is not None:
            self._markers(img, [m - o for m in scene["markers"]], scene["marker_r"])
        if tiled:
            out = self._lit_background(frame_index, ae)
            self._expose_changed(img, box, ae, rng, out)
            return out
        if box == (0, 0, w, h):
            img = draw_overlays(img, style, occluders, shadows)
            return self._expose(img, box, ae, rng)
        out = self._lit_background(frame_index, ae)
        out[v0:v1, u0:u1] = self._expose(img, box, ae, rng)
        return out


def _color(c) -> tuple:
    return tuple(int(v) for v in c)


def renderer_for(camera: PinholeCamera, style: SimCameraConfig) -> WebcamRenderer:
    """The camera's cached renderer for `style` (rebuilt when the style changes)."""
    key = repr(style)
    cached = getattr(camera, "_webcam_renderer", None)
    if cached is None or cached[0] != key:
        cached = (key, WebcamRenderer(camera, style))
        camera._webcam_renderer = cached
    return cached[1]

