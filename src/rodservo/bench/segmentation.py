"""`rodservo bench segmentation`: the centerline under uneven light, shadows, dimming and MJPG.

Frames are rendered by the simulator's renderer (`rodservo.sim.camera.render_px`, its `Shadow`
regions for the shadows; the rod a smooth analytic curve as in `bench centerline`, the truth
its resampled polyline) with the light applied here as a multiplicative gain on the rendered
image (a linear gradient across the image, a dimmed room), then camera noise and MJPG
compression through OpenCV's codec (`cv2.imencode`), as a webcam delivers them.

Per condition, `--sequences` sequences of `--frames` frames of a rod morphing and drifting
slowly (≈ 1 px per frame) run through one pipeline, warm-started frame to frame as in the loop,
and every frame of them also as a cold start (a fresh pipeline that has learned nothing).
Figures: validity (% of frames), mean and max distance of the chain to the true centerline
(valid frames only), the number of *confidently wrong* frames (valid with a mean error above
3 px), and the frame → centerline time (p50 / p99, warm and cold). `--methods` compares the
segmentations: the background-normalised threshold (the default), the same with a per-frame
Otsu threshold, the old fixed dark threshold, and a rod/table colour model learned from the
first frame (`ColourModelPipeline`).
"""
from __future__ import annotations

import dataclasses
import json
import time

import cv2
import numpy as np

from rodservo.bench.centerline import analytic_rod_px, errors, markers_for
from rodservo.config.perception_schema import PerceptionConfig
from rodservo.controller.perception.image_pipeline import ImagePipeline
from rodservo.errors import ConfigError
from rodservo.geometry import resample_polyline
from rodservo.sim.camera import Shadow, SimCameraConfig, render_px

SIZE = (640, 480)
CONDITIONS = ("clean", "gradient", "shadow_hard", "shadow_soft", "shadow_marker", "dim", "mjpg", "combined")
CONDITION_TEXT = {
    "clean": "even light",
    "gradient": "lighting gradient 50 % across the image (gain 1 → 0.5, random direction)",
    "shadow_hard": "shadow 0.3× with a hard edge over part of the rod",
    "shadow_soft": "shadow 0.3× with a soft edge (blur 6-12 px) over part of the rod",
    "shadow_marker": "shadow 0.3× over a marker and the rod's end",
    "dim": "room dimmed to 0.5×",
    "mjpg": "MJPG quality 40",
    "combined": "gradient 50 % × dimmed 0.7× × a soft shadow 0.4×, MJPG 60",
}


# --------------------------------------------------------------------------------------------
# light, applied to a rendered image


def gradient_gain(size=SIZE, strength: float = 0.5, angle: float = 0.0) -> np.ndarray:
    """float32 H×W gain falling linearly from 1 to 1 − `strength` across the image along `angle`."""
    w, h = size
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
    t = np.cos(angle) * uu + np.sin(angle) * vv
    t = (t - t.min()) / max(float(np.ptp(t)), 1e-9)
    return (1.0 - strength * t).astype(np.float32)


def apply_gain(img: np.ndarray, gain) -> np.ndarray:
    """The image under a light gain (scalar or H×W), clipped to uint8."""
    g = np.asarray(gain, np.float32)
    g = g[..., None] if g.ndim == 2 else g
    return np.clip(img.astype(np.float32) * g + 0.5, 0, 255).astype(np.uint8)


def add_noise(img: np.ndarray, std: float, rng) -> np.ndarray:
    if std <= 0:
        return img
    return np.clip(img.astype(np.float32) + rng.normal(0.0, std, img.shape).astype(np.float32) + 0.5,
                   0, 255).astype(np.uint8)


def mjpg(img: np.ndarray, quality: int) -> np.ndarray:
    """The image after an MJPG round trip through OpenCV's codec at `quality`."""
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    out = cv2.imdecode(buf, cv2.IMREAD_COLOR) if ok else None
    if out is None:
        raise ValueError(f"the MJPG round trip of a {img.shape} image at quality {quality} failed")
    return out


def _half_plane_quad(point, normal, reach: float = 2000.0) -> np.ndarray:
    """A big quadrilateral covering the half plane {x: (x − point)·normal ≥ 0} (pixels)."""
    n = np.asarray(normal, float) / np.hypot(*normal)
    t = np.array([-n[1], n[0]])
    p = np.asarray(point, float)
    return np.array([p - reach * t, p + reach * t, p + reach * t + reach * n, p - reach * t + reach * n])


def shadow_over_rod(rod_px: np.ndarray, factor: float, blur_px: float, rng, where: str = "part") -> Shadow:
    """A shadow at `factor` × the light: 'part' = a half plane whose edge crosses the rod at
    20-80 % of its length at a random angle; 'marker' = a band over one end of the rod and its
    marker (its edge crossing the rod near that end)."""
    p = np.asarray(rod_px, float)
    n = len(p)
    if where == "marker":
        end = int(rng.integers(0, 2))
        i = int(n * rng.uniform(0.12, 0.25))
        i = i if end == 0 else n - 1 - i
        tangent = p[min(i + 3, n - 1)] - p[max(i - 3, 0)]
        tangent = tangent if end == 1 else -tangent  # pointing at the shadowed end
        ang = rng.uniform(-0.6, 0.6)
        c, s = np.cos(ang), np.sin(ang)
        normal = np.array([c * tangent[0] - s * tangent[1], s * tangent[0] + c * tangent[1]])
        return Shadow(_half_plane_quad(p[i], normal), factor=factor, blur_px=blur_px)
    i = int(n * rng.uniform(0.2, 0.8))
    ang = rng.uniform(0, np.pi)
    return Shadow(_half_plane_quad(p[i], (np.cos(ang), np.sin(ang))), factor=factor, blur_px=blur_px)


def render_condition(cond: str, rod_px: np.ndarray, rng, style: SimCameraConfig | None = None,
                     light: dict | None = None, size=SIZE, noise_std: float = 2.0, quality: int | None = 80,
                     n_points: int = 50):
    """(image, truth (N, 2) right → left) of the rod `rod_px` (dense, left → right, pixels) under
    condition `cond`. `light`: the condition's drawn parameters (gradient angle, shadow), from
    `draw_light`, so that a sequence keeps the same light; None draws them."""
    style = style or SimCameraConfig()
    light = light if light is not None else draw_light(cond, rod_px, rng)
    mk = markers_for(rod_px, 30.0)
    img = render_px(size[0], size[1], style, rod_px, mk, shadows=light.get("shadows"))
    if light.get("gain") is not None:
        img = apply_gain(img, light["gain"])
    img = add_noise(img, noise_std, rng)
    q = light.get("quality", quality)
    if q:
        img = mjpg(img, q)
    return img, resample_polyline(np.asarray(rod_px, float)[::-1], n_points)


def draw_light(cond: str, rod_px: np.ndarray, rng, size=SIZE) -> dict:
    """The random parameters of a condition: {'gain': scalar or H×W, 'shadows': [...], 'quality'}."""
    if cond == "clean":
        return {}
    if cond == "gradient":
        return {"gain": gradient_gain(size, 0.5, rng.uniform(0, 2 * np.pi))}
    if cond == "shadow_hard":
        return {"shadows": [shadow_over_rod(rod_px, 0.3, 0.0, rng)]}
    if cond == "shadow_soft":
        return {"shadows": [shadow_over_rod(rod_px, 0.3, float(rng.uniform(6, 12)), rng)]}
    if cond == "shadow_marker":
        return {"shadows": [shadow_over_rod(rod_px, 0.3, float(rng.choice([0.0, 8.0])), rng, "marker")]}
    if cond == "dim":
        return {"gain": 0.5}
    if cond == "mjpg":
        return {"quality": 40}
    if cond == "combined":
        return {"gain": 0.7 * gradient_gain(size, 0.5, rng.uniform(0, 2 * np.pi)),
                "shadows": [shadow_over_rod(rod_px, 0.4, float(rng.uniform(4, 10)), rng)], "quality": 60}
    raise ValueError(f"unknown condition {cond!r}; one of {', '.join(CONDITIONS)}")


def moving_rod(k: int, rng_shape: np.ndarray, length: float = 500.0, size=SIZE, step: float = 0.03) -> np.ndarray:
    """Frame k of a rod morphing and drifting slowly (`step` rad of its phase per frame: the
    points move ≈ 1 px per frame on average, up to ≈ 3 px at the ends), dense left → right;
    `rng_shape`: 4 numbers drawn once per sequence (its shape and phase)."""
    a0, a1, a2, ph0 = rng_shape
    ph = ph0 + step * k
    t = np.linspace(0.0, 1.0, 400)
    th = (a0 * np.sin(np.pi * t + 0.3 * np.sin(ph)) + a1 * np.sin(2 * np.pi * t) * np.cos(ph)
          + a2 * np.sin(3 * np.pi * t) + 0.15 * np.sin(2 * ph))
    ds = length / 399
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(np.stack([np.cos(th[:-1]), np.sin(th[:-1])], 1) * ds, axis=0)])
    xy += np.array([size[0] / 2.0, size[1] / 2.0]) - 0.5 * (xy.max(axis=0) + xy.min(axis=0))
    xy += 8.0 * np.array([np.sin(ph), np.cos(ph)])
    if xy[-1, 0] < xy[0, 0]:
        xy = xy[::-1].copy()
    return xy


def right_last(rod_px: np.ndarray) -> np.ndarray:
    """The dense rod ordered so that its last point is the end whose marker has the larger u
    (the pipeline's right marker on a cold start), so that the truth's first point is there."""
    mk = markers_for(rod_px, 30.0)
    return rod_px[::-1].copy() if mk[0, 0] > mk[1, 0] else rod_px


def _fits(rod_px: np.ndarray, size=SIZE, margin: float = 15.0) -> bool:
    allp = np.concatenate([rod_px, markers_for(rod_px, 30.0)])
    return bool((allp.min(axis=0) > margin).all() and allp[:, 0].max() < size[0] - margin
                and allp[:, 1].max() < size[1] - margin)


def sequence_frames(cond: str, n: int, rng, style: SimCameraConfig | None = None, length: float = 500.0):
    """[(image, rod_px, truth)] × n: one moving rod under one drawn light (see module docstring)."""
    for _ in range(100):
        shape = np.concatenate([rng.normal(0.0, [0.5, 0.45, 0.25]), [rng.uniform(0, 2 * np.pi)]])
        rods = [moving_rod(k, shape, length) for k in range(n)]
        if right_last(rods[0]) is not rods[0]:
            rods = [r[::-1].copy() for r in rods]
        if all(_fits(r) for r in rods[:: max(1, n // 8)] + rods[-1:]):
            break
    light = draw_light(cond, rods[0], rng)
    out = []
    for rod in rods:
        img, truth = render_condition(cond, rod, rng, style, light)
        out.append((img, rod, truth))
    return out


# --------------------------------------------------------------------------------------------
# hard frames: many random rods × conditions, including ones that must be judged invalid


HARD_KINDS = ("light", "light", "light", "dim_shadow", "swallowed", "off_image", "wrong_colour", "dark_blob",
              "no_rod")


def _random_rod(rng, length: float, size=SIZE) -> np.ndarray:
    kind = str(rng.choice(["straight", "bent", "s_shape", "strong", "random", "random"]))
    for _ in range(100):
        rod = analytic_rod_px(kind, length, rng, size, variant=float(rng.uniform(0, 1)))
        if _fits(rod, size):
            return rod
    return analytic_rod_px("bent", length, rng, size)


def hard_frame(rng, kind: str | None = None, size=SIZE) -> dict:
    """One random hard frame: {'image', 'rod' (dense, left → right), 'truth' (50, 2) right → left,
    'kind', 'should_be_valid' (False where no correct centerline can be seen), 'clean' (the
    same rod under even light, to learn the sizes from), 'text'}.

    kinds: 'light' (a random combination of gradient, dimming, shadows 0.2-0.6× hard or soft,
    over the rod or a marker, noise, blur, MJPG 40-95), 'dim_shadow' (a shadow at 0.15-0.3× in
    a room dimmed to 0.5-0.7×), and the ones where the rod cannot be seen whole: 'swallowed' (a
    shadow at 0.03-0.1× over 30-60 % of it), 'off_image' (the middle of the rod out of the
    frame, both markers in it), 'wrong_colour' (the rod is not the colour the config expects:
    about as bright as the table, or lighter), 'dark_blob' (a dark object over part of the rod
    and beside it), 'no_rod' (markers only)."""
    kind = kind or str(rng.choice(HARD_KINDS))
    style = SimCameraConfig(rod_width_px=float(rng.uniform(5.0, 12.0)))
    length = float(rng.uniform(380.0, 520.0))
    rod = _random_rod(rng, length, size)
    noise = float(rng.uniform(1.0, 5.0))
    quality = int(rng.choice([40, 60, 75, 90, 95]))
    light: dict = {"quality": quality}
    occluders = None
    should: bool | None = True  # None: either verdict is acceptable
    text = kind
    if kind in ("light", "dim_shadow"):
        # 'light': the darkest place no darker than 0.15x (gradient x dimming x shadows); 'dim_shadow'
        # goes below that (markers at ≲ 0.05x of the light are refused: may be invalid)
        should = True if kind == "light" else None
        for _ in range(100):
            strength = float(rng.uniform(0.2, 0.6)) if kind == "dim_shadow" or rng.uniform() < 0.5 else 0.0
            dim = float(rng.uniform(0.5, 0.7)) if kind == "dim_shadow" else float(rng.uniform(0.5, 1.1))
            n_sh = int(rng.integers(1 if kind == "dim_shadow" else 0, 3))
            factors = [float(rng.uniform(0.15, 0.3) if kind == "dim_shadow" else rng.uniform(0.2, 0.6))
                       for _ in range(n_sh)]
            if kind == "dim_shadow" or min(dim, 1.0) * (1.0 - strength) * float(np.prod(factors)) >= 0.15:
                break
        gain = dim * (gradient_gain(size, strength, rng.uniform(0, 2 * np.pi)) if strength > 0 else 1.0)
        light["gain"] = gain
        light["shadows"] = [shadow_over_rod(rod, f, float(rng.choice([0.0, 0.0, 3.0, 8.0, 12.0])), rng,
                                            "marker" if rng.uniform() < 0.3 else "part") for f in factors]
        text = (f"{kind}: gradient {strength:.2f}, dim {dim:.2f}, shadows "
                f"{', '.join(f'{f:.2f}' for f in factors) or 'none'}")
        if rng.uniform() < 0.3:
            style.blur_px = float(rng.uniform(0.5, 1.2))
    elif kind == "swallowed":
        should = False
        i0 = int(len(rod) * rng.uniform(0.2, 0.4))
        i1 = int(len(rod) * rng.uniform(0.6, 0.8))
        d = rod[i1] - rod[i0]
        nrm = np.array([-d[1], d[0]]) / max(np.hypot(*d), 1e-9)
        mid = 0.5 * (rod[i0] + rod[i1])
        half = 0.5 * np.hypot(*d) + 10.0
        t = d / max(np.hypot(*d), 1e-9)
        poly = np.array([mid - half * t - 200 * nrm, mid + half * t - 200 * nrm, mid + half * t + 200 * nrm,
                         mid - half * t + 200 * nrm])
        light["shadows"] = [Shadow(poly, factor=float(rng.uniform(0.03, 0.1)), blur_px=float(rng.choice([0.0, 4.0])))]
    elif kind == "off_image":
        should = False
        for _ in range(200):
            cand = analytic_rod_px(str(rng.choice(["bent", "strong", "s_shape"])), length, rng, size)
            side = int(rng.integers(0, 4))
            lo, hi = cand.min(axis=0), cand.max(axis=0)
            shift = np.zeros(2)
            over = float(rng.uniform(6.0, 50.0))
            if side == 0:
                shift[1] = -lo[1] - over
            elif side == 1:
                shift[1] = size[1] - 1 - hi[1] + over
            elif side == 2:
                shift[0] = -lo[0] - over
            else:
                shift[0] = size[0] - 1 - hi[0] + over
            cand = cand + shift
            mk = markers_for(cand, 30.0)
            if (mk.min(axis=0) > 14).all() and mk[:, 0].max() < size[0] - 14 and mk[:, 1].max() < size[1] - 14:
                rod = cand
                break
        else:
            return hard_frame(rng, "no_rod", size)
    elif kind == "wrong_colour":
        should = None  # a rod that is still seen well may be judged valid
        base = np.asarray(style.background, float)
        pick = int(rng.integers(0, 3))
        if pick == 0:
            col = base * rng.uniform(0.72, 0.9)  # barely darker than the table
        elif pick == 1:
            col = np.minimum(base * rng.uniform(1.05, 1.25), 255)  # lighter
        else:
            col = rng.uniform(60, 220, 3)  # any colour
        style.rod_color = [int(c) for c in col]
        text = f"wrong_colour {style.rod_color}"
    elif kind == "dark_blob":
        should = False
        c = rod[int(len(rod) * rng.uniform(0.25, 0.75))] + rng.normal(0, 6, 2)
        r = float(rng.uniform(15, 45))
        ang = np.linspace(0, 2 * np.pi, 9)[:-1] + rng.uniform(0, 1)
        poly = c + np.stack([np.cos(ang), np.sin(ang)], 1) * r * rng.uniform(0.7, 1.3, (8, 1))
        occluders = [{"polygon": poly, "color": [int(v) for v in rng.uniform(20, 60, 3)]}]
    elif kind == "no_rod":
        should = False
    else:
        raise ValueError(f"unknown hard frame kind {kind!r}")
    rod = right_last(rod)
    mk = markers_for(rod, 30.0)
    draw_rod = rod if kind != "no_rod" else np.array([[-50.0, -50.0], [-40.0, -50.0]])
    img = render_px(size[0], size[1], style, draw_rod, mk, occluders=occluders, shadows=light.get("shadows"))
    if light.get("gain") is not None:
        img = apply_gain(img, light["gain"])
    img = mjpg(add_noise(img, noise, rng), quality)
    clean_style = dataclasses.replace(style, rod_color=SimCameraConfig().rod_color) if kind == "wrong_colour" else style
    clean = mjpg(add_noise(render_px(size[0], size[1], clean_style, rod if kind != "no_rod" else draw_rod, mk), noise,
                           rng), 90)
    return {"image": img, "rod": rod, "truth": resample_polyline(rod[::-1], 50), "kind": kind,
            "should_be_valid": should, "clean": clean, "text": f"{text}, noise {noise:.1f}, q{quality}"}


def pointwise_error(points: np.ndarray, truth: np.ndarray) -> float:
    """Mean distance between the chain and the truth point by point, in the chain's own order
    (first point at the right gripper): a truncated, shifted or reversed chain counts in full,
    as it would in the servo's features."""
    p, t = np.asarray(points, float), np.asarray(truth, float)
    if len(p) != len(t):
        p = resample_polyline(p, len(t))
    return float(np.mean(np.linalg.norm(p - t, axis=1)))


def judge(res, rod_px: np.ndarray, truth: np.ndarray) -> dict:
    """Figures of one pipeline result against the truth: {'valid', 'mean_px', 'max_px', 'end_px',
    'oriented', 'pointwise_px', 'wrong'}; wrong = valid and (mean distance to the true
    centerline > 3 px, or the first point not at the right gripper, or an end more than 10 px
    off: a chain cut short)."""
    out = {"valid": bool(res.valid), "confidence": float(res.confidence if res.valid else 0.0), "wrong": False}
    if res.valid:
        mean, worst, end, oriented = errors(res.points, rod_px, truth)
        out.update(mean_px=mean, max_px=worst, end_px=end, oriented=oriented,
                   pointwise_px=pointwise_error(res.points, truth) if oriented else float("inf"))
        out["wrong"] = bool(mean > 3.0 or not oriented or end > 10.0)
    return out


# --------------------------------------------------------------------------------------------
# the alternative: a rod / table colour model learned from the first frame


class ColourModelPipeline(ImagePipeline):
    """The image pipeline with the rod mask from a colour model learned from one frame: a
    Gaussian of the rod's B, G, R and one of the table's, from the mask the fixed dark threshold
    gives on a frame under even light (`learn`); a pixel is rod where the rod's likelihood is
    the larger. (The alternative to background normalisation that the bench measures.)"""

    def learn(self, image: np.ndarray) -> bool:
        """Learn the two colour models from `image` (even light); False when no valid rod was found."""
        cfg = dataclasses.replace(self.cfg, rod_segmentation="dark")
        res = ImagePipeline(cfg, self.width, self.height).extract(image)
        if not res.valid or res.roi is None or res.mask is None:
            return False
        u0, v0, u1, v1 = res.roi
        crop = image[v0:v1, u0:u1].reshape(-1, 3).astype(np.float64)
        k = np.ones((5, 5), np.uint8)
        rod = cv2.erode(res.mask, np.ones((3, 3), np.uint8)).reshape(-1) > 0
        table = cv2.dilate(res.mask, k, iterations=2).reshape(-1) == 0
        self._models = []
        for sel in (rod, table):
            x = crop[sel]
            mu = x.mean(axis=0)
            cov = np.cov(x.T) + np.eye(3) * 4.0
            self._models.append((mu, np.linalg.inv(cov), float(np.log(np.linalg.det(cov)))))
        return True

    def segment(self, image, roi, markers=None):
        u0, v0, u1, v1 = roi
        x = image[v0:v1, u0:u1].reshape(-1, 3).astype(np.float32)
        score = []
        for mu, icov, logdet in self._models:
            d = x - mu.astype(np.float32)
            score.append(np.einsum("ij,jk,ik->i", d, icov.astype(np.float32), d) + logdet)
        mask = ((score[0] < score[1]).reshape(v1 - v0, u1 - u0) * 255).astype(np.uint8)
        return self.erase_markers(mask, roi, markers)


METHODS = {
    "normalised": "background-normalised, threshold halfway to the rod's contrast (the default)",
    "otsu": "background-normalised, Otsu threshold per frame",
    "dark": "fixed dark threshold perception.rod_value_max (the earlier default)",
    "colour_model": "rod / table colour model (B, G, R Gaussians) learned from the first frame",
}


def make_pipeline(method: str, cfg: PerceptionConfig, first_clean: np.ndarray | None = None) -> ImagePipeline:
    if method == "normalised":
        return ImagePipeline(dataclasses.replace(cfg, rod_segmentation="normalised", rod_threshold="contrast"))
    if method == "otsu":
        return ImagePipeline(dataclasses.replace(cfg, rod_segmentation="normalised", rod_threshold="otsu"))
    if method == "dark":
        return ImagePipeline(dataclasses.replace(cfg, rod_segmentation="dark"))
    if method == "colour_model":
        pipe = ColourModelPipeline(cfg)
        if first_clean is None or not pipe.learn(first_clean):
            raise RuntimeError("colour model: no valid rod on the frame under even light to learn from")
        return pipe
    raise ValueError(f"unknown method {method!r}; one of {', '.join(METHODS)}")


# --------------------------------------------------------------------------------------------
# the benchmark


def add_arguments(parser) -> None:
    from rodservo.commands.common import output_file

    parser.add_argument("--sequences", type=int, default=4, help="sequences per condition (each its own rod and light)")
    parser.add_argument("--frames", type=int, default=25, help="frames per sequence")
    parser.add_argument("--conditions", default=",".join(CONDITIONS), help=f"comma list of: {', '.join(CONDITIONS)}")
    parser.add_argument("--methods", default="normalised",
                        help=f"comma list of: {', '.join(METHODS)} (or 'all')")
    parser.add_argument("--hard", type=int, default=200,
                        help="also this many random hard frames (bench.segmentation.hard_frame), cold and after a "
                             "clean frame; 0 = skip")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", default=None, type=output_file(), help="also write the figures to this JSON file")


def _pct(x, q) -> float:
    return float(np.percentile(x, q)) if len(x) else float("nan")


def _summary(rows: list[dict], times: list[float], cpu: list[float]) -> dict:
    n = len(rows)
    ok = [r for r in rows if r["valid"]]
    t = np.asarray(times) * 1e3
    c = np.asarray(cpu) * 1e3
    return {"n": n, "valid": len(ok) / n if n else float("nan"),
            "mean_px": float(np.mean([r["mean_px"] for r in ok])) if ok else float("nan"),
            "max_px": float(np.max([r["max_px"] for r in ok])) if ok else float("nan"),
            "end_max_px": float(np.max([r["end_px"] for r in ok])) if ok else float("nan"),
            "pointwise_px": float(np.mean([r["pointwise_px"] for r in ok])) if ok else float("nan"),
            "wrong": int(sum(r["wrong"] for r in rows)),
            "p50_ms": _pct(t, 50), "p99_ms": _pct(t, 99), "cpu_p50_ms": _pct(c, 50), "cpu_p99_ms": _pct(c, 99)}


def run_condition(method: str, cond: str, sequences: int, frames: int, seed: int, cfg=None) -> dict:
    """{'warm': summary, 'cold': summary, 'reasons': {reason: count}} of one method on one condition."""
    cfg = cfg or PerceptionConfig(source="image")
    warm_rows, warm_t, cold_rows, cold_t = [], [], [], []
    reasons: dict[str, int] = {}
    warm_c, cold_c = [], []
    for s in range(sequences):
        rng = np.random.default_rng([seed, CONDITIONS.index(cond), s])
        seq = sequence_frames(cond, frames, rng)
        clean, _ = render_condition("clean", seq[0][1], rng)
        pipe = make_pipeline(method, cfg, clean)
        cold = make_pipeline(method, cfg, clean)
        for k, (img, rod, truth) in enumerate(seq):
            c0 = time.thread_time()
            res = pipe.extract(img)
            c1 = time.thread_time()
            warm_rows.append(judge(res, rod, truth))
            if k > 0:
                warm_t.append(res.timings["total"])
                warm_c.append(c1 - c0)
            if not res.valid:
                key = res.reason.split(":")[0][:48]
                reasons[key] = reasons.get(key, 0) + 1
            cold.reset(forget=True)  # a cold start that has learned nothing (a colour model stays learned)
            c0 = time.thread_time()
            res_c = cold.extract(img)
            cold_c.append(time.thread_time() - c0)
            cold_rows.append(judge(res_c, rod, truth))
            cold_t.append(res_c.timings["total"])
            if not res_c.valid:
                key = "cold: " + res_c.reason.split(":")[0][:40]
                reasons[key] = reasons.get(key, 0) + 1
    return {"warm": _summary(warm_rows, warm_t, warm_c), "cold": _summary(cold_rows, cold_t, cold_c),
            "reasons": reasons}


def run_hard(n: int, seed: int, cfg=None) -> dict:
    """The hard frames (`hard_frame`), each as a cold start and after a clean frame of the same
    rod (sizes learned, warm start): per kind {'n', 'valid', 'wrong', 'held_wrong'}, and the
    wrong ones' descriptions. wrong = judged valid and wrong (`judge`)."""
    cfg = cfg or PerceptionConfig(source="image")
    rng = np.random.default_rng([seed, 99])
    out: dict = {"kinds": {}, "wrong": [], "frames": 0}
    for _ in range(n):
        h = hard_frame(rng)
        out["frames"] += 1
        modes = ("cold",) if h["kind"] in ("off_image", "no_rod") else ("cold", "after_clean")
        for mode in modes:
            pipe = ImagePipeline(cfg)
            if mode == "after_clean" and not pipe.extract(h["clean"]).valid:
                continue
            res = pipe.extract(h["image"])
            j = judge(res, h["rod"], h["truth"])
            row = out["kinds"].setdefault(h["kind"], {"n": 0, "valid": 0, "wrong": 0,
                                                      "should_be_valid": h["should_be_valid"]})
            row["n"] += 1
            row["valid"] += int(j["valid"])
            row["wrong"] += int(j["wrong"])
            if j["wrong"]:
                out["wrong"].append(f"{mode}: {h['text']}: mean {j['mean_px']:.1f} px, end {j['end_px']:.1f} px, "
                                    f"confidence {j['confidence']:.2f}")
    return out


def run(args) -> int:
    conds = [c.strip() for c in args.conditions.split(",") if c.strip()]
    methods = (list(METHODS) if args.methods.strip() == "all"
               else [m.strip() for m in args.methods.split(",") if m.strip()])
    for c in conds:
        if c not in CONDITIONS:
            raise ConfigError(f"--conditions: unknown condition {c!r}; allowed: {', '.join(CONDITIONS)}")
    for m in methods:
        if m not in METHODS:
            raise ConfigError(f"--methods: unknown method {m!r}; allowed: {', '.join(METHODS)}, all")
    if args.sequences < 1 or args.frames < 2:
        raise ConfigError("--sequences must be >= 1 and --frames >= 2")
    print(f"rodservo bench segmentation: 640x480 rendered frames, rod 500 px (8 px wide), camera noise 2, "
          f"MJPG 80 unless the condition says; {args.sequences} sequences x {args.frames} frames per condition "
          f"(a moving rod, ~1 px per frame), warm-started frame to frame as in the loop, and every frame as a cold "
          f"start that has learned nothing")
    print("errors over valid frames [px]: mean / max distance of the chain to the true centerline; wrong = "
          "valid but mean > 3 px, reversed, or an end > 10 px off; times: frame -> centerline (ImagePipeline.extract), "
          "wall clock p50 / p99, then the thread's CPU time p50 / p99 (less sensitive to other jobs on the machine)")
    for c in conds:
        print(f"  {c:14s} {CONDITION_TEXT[c]}")
    for m in methods:
        print(f"  method {m}: {METHODS[m]}")
    hdr = (f"{'condition':14s} {'method':12s} | warm {'valid':>6s} {'mean':>5s} {'max':>5s} {'wrong':>5s} {'ms':>11s} "
           f"{'cpu ms':>11s} | cold {'valid':>6s} {'mean':>5s} {'max':>5s} {'wrong':>5s} {'ms':>11s} {'cpu ms':>11s}")
    print(hdr)
    results: dict = {}
    for c in conds:
        for m in methods:
            r = run_condition(m, c, args.sequences, args.frames, args.seed)
            results[f"{c}/{m}"] = r
            w, k = r["warm"], r["cold"]
            print(f"{c:14s} {m:12s} |      {w['valid'] * 100:5.1f}% {w['mean_px']:5.2f} {w['max_px']:5.2f} "
                  f"{w['wrong']:5d} {w['p50_ms']:5.2f}/{w['p99_ms']:5.2f} "
                  f"{w['cpu_p50_ms']:5.2f}/{w['cpu_p99_ms']:5.2f} |"
                  f"      {k['valid'] * 100:5.1f}% {k['mean_px']:5.2f} {k['max_px']:5.2f} {k['wrong']:5d} "
                  f"{k['p50_ms']:5.2f}/{k['p99_ms']:5.2f} {k['cpu_p50_ms']:5.2f}/{k['cpu_p99_ms']:5.2f}")
            if r["reasons"] and (w["valid"] < 0.99 or k["valid"] < 0.99):
                top = sorted(r["reasons"].items(), key=lambda kv: -kv[1])[:3]
                print(f"{'':14s} {'':12s}   invalid: " + "; ".join(f"{key} x{v}" for key, v in top))
    warm = [results[f"{c}/{m}"]["warm"] for c in conds for m in methods if m in ("normalised", "otsu")]
    if warm:
        print(f"worst warm p99 over the conditions (normalised methods): wall {max(w['p99_ms'] for w in warm):.2f} ms, "
              f"CPU {max(w['cpu_p99_ms'] for w in warm):.2f} ms (target <= 5 ms)")
    hard = None
    if args.hard > 0:
        hard = run_hard(args.hard, args.seed)
        print(f"hard frames: {hard['frames']} random rods (length 380-520 px, width 5-12 px, 6 shape families) x "
              "conditions, each as a cold start and after a clean frame of the same rod (default config)")
        print(f"  {'kind':14s} {'tries':>6s} {'valid':>6s} {'wrong':>5s}  should be valid")
        for kind, row in sorted(hard["kinds"].items()):
            sb = {True: "yes", False: "no", None: "either"}[row["should_be_valid"]]
            print(f"  {kind:14s} {row['n']:6d} {row['valid'] / max(row['n'], 1) * 100:5.1f}% {row['wrong']:5d}  {sb}")
        print(f"  judged valid and wrong: {len(hard['wrong'])}")
        for line in hard["wrong"][:10]:
            print("    " + line)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"conditions": results, "hard": hard}, f, indent=1)
    return 0
