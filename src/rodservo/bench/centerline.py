"""`rodservo bench centerline`: the paper's Table III, side by side, on rendered frames with truth.

Every method gets the same masks (the image pipeline's ROI mask of each rendered 640×480
frame) and must return N = 50 ordered points. Rod shapes are smooth analytic curves of fixed
length (default 500 px) — straight, bent, S-shaped, strongly curved and random — rendered
clean, with noise, with blur + noise and with partial shadows. Figures per method: median and
p99 time of mask → ordered centerline, mean and max distance of the points to the true
centerline, end-point error (worst of the two ends), all in pixels. The whole frame →
centerline stage (markers, ROI, mask, opening, SOM, checks) is timed separately.
"""
from __future__ import annotations

import json
import time

import numpy as np

from rodservo.config.perception_schema import PerceptionConfig
from rodservo.controller.perception import centerline as cl
from rodservo.controller.perception.image_pipeline import ImagePipeline
from rodservo.geometry import resample_polyline
from rodservo.sim.camera import Shadow, SimCameraConfig, render_px

SHAPES = ("straight", "bent", "s_shape", "strong", "random")
CONDITIONS = ("clean", "noise", "blur_noise", "shadow")


def analytic_rod_px(kind: str, length: float = 500.0, rng: np.random.Generator | None = None,
                    size=(640, 480), n: int = 400, variant: float = 0.0) -> np.ndarray:
    """(n, 2) pixel points of a smooth rod of the given arc length, from the LEFT end to the
    RIGHT end, centred in the image. `variant` in [0, 1] scales the shape's bend slightly;
    `rng` adds a random rotation (±0.3 rad) and, for 'random', random Fourier coefficients."""
    rng = rng if rng is not None else np.random.default_rng(0)
    t = np.linspace(0.0, 1.0, n)
    amp = 1.0 + 0.25 * variant
    if kind == "straight":
        th = np.zeros_like(t)
    elif kind == "bent":
        th = amp * 0.5 * np.pi * (t - 0.5)
    elif kind == "s_shape":
        th = amp * 0.9 * np.sin(2 * np.pi * t)
    elif kind == "strong":
        th = amp * 1.3 * np.pi * (t - 0.5)
    elif kind == "random":
        a = rng.normal(0.0, [0.9, 0.6, 0.35])
        th = sum((a[k] * np.sin((k + 1) * np.pi * t) for k in range(3)), np.zeros_like(t))
    else:
        raise ValueError(f"unknown shape {kind!r}")
    th = th + (rng.uniform(-0.3, 0.3) if kind != "straight" else rng.uniform(-0.1, 0.1))
    ds = length / (n - 1)
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(np.stack([np.cos(th[:-1]), np.sin(th[:-1])], 1) * ds, axis=0)])
    xy -= 0.5 * (xy.max(axis=0) + xy.min(axis=0))
    xy += np.array([size[0] / 2.0, size[1] / 2.0]) + rng.uniform(-8, 8, 2)
    if xy[-1, 0] < xy[0, 0]:  # left to right
        xy = xy[::-1].copy()
    return xy


def markers_for(rod_px: np.ndarray, offset_px: float) -> np.ndarray:
    """Marker pixels behind each end (left, right), along the rod's end tangents."""
    k = min(3, len(rod_px) - 1)
    d0 = rod_px[0] - rod_px[k]
    d1 = rod_px[-1] - rod_px[-1 - k]
    return np.stack([rod_px[0] + offset_px * d0 / np.hypot(*d0), rod_px[-1] + offset_px * d1 / np.hypot(*d1)])


def _random_shadow(rod_px: np.ndarray, rng) -> list[Shadow]:
    out = []
    total = 1.0
    for _ in range(rng.integers(1, 3)):
        f = float(rng.uniform(0.65, 0.85))
        if total * f < 0.62:  # overlapping shadows no darker than ~0.6 of the table
            break
        total *= f
        c = rod_px[rng.integers(len(rod_px) // 5, 4 * len(rod_px) // 5)] + rng.normal(0, 20, 2)
        ang = rng.uniform(0, np.pi)
        w, h = rng.uniform(60, 160), rng.uniform(40, 120)
        R = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        poly = (np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) / 2) @ R.T + c
        out.append(Shadow(poly, factor=f, blur_px=float(rng.uniform(2, 8))))
    return out


def make_frame(kind: str, condition: str, rng, style: SimCameraConfig | None = None, size=(640, 480),
               length: float = 500.0, variant: float = 0.0, offset_px: float = 30.0, n_points: int = 50,
               rod_px: np.ndarray | None = None):
    """(image, rod_px dense left→right, truth (N, 2) right→left) for one rendered frame."""
    import dataclasses

    style = dataclasses.replace(style or SimCameraConfig())
    for _ in range(50):
        rod = rod_px if rod_px is not None else analytic_rod_px(kind, length, rng, size, variant=variant)
        mk = markers_for(rod, offset_px)
        allp = np.concatenate([rod, mk])
        if (allp.min(axis=0) > 15).all() and (allp[:, 0].max() < size[0] - 15) and (allp[:, 1].max() < size[1] - 15):
            break
        rod_px = None
    shadows = None
    if condition == "noise":
        style.noise_std = 6.0
    elif condition == "blur_noise":
        style.blur_px, style.noise_std = 0.8, 4.0
    elif condition == "shadow":
        shadows = _random_shadow(rod, rng)
        style.noise_std = 2.0
    img = render_px(size[0], size[1], style, rod, mk, rng=rng, shadows=shadows)
    truth = resample_polyline(rod[::-1], n_points)
    return img, rod, truth


def point_to_polyline(q: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance of each point in q (K, 2) to the polyline (M, 2)."""
    a, b = poly[:-1], poly[1:]
    d = b - a
    l2 = np.maximum((d ** 2).sum(1), 1e-12)
    t = np.clip(((q[:, None, :] - a[None]) * d[None]).sum(2) / l2, 0, 1)
    proj = a[None] + t[..., None] * d[None]
    return np.sqrt(((q[:, None, :] - proj) ** 2).sum(2)).min(1)


def errors(points: np.ndarray, rod_px: np.ndarray, truth: np.ndarray) -> tuple[float, float, float, bool]:
    """(mean, max distance to the true centerline, end-point error, orientation right?)."""
    p = np.asarray(points, float)
    oriented = np.hypot(*(p[0] - truth[0])) <= np.hypot(*(p[-1] - truth[0]))
    q = p if oriented else p[::-1]
    d = point_to_polyline(q, rod_px)
    end = max(np.hypot(*(q[0] - truth[0])), np.hypot(*(q[-1] - truth[-1])))
    return float(d.mean()), float(d.max()), float(end), bool(oriented)


def add_arguments(parser) -> None:
    from rodservo.commands.common import output_file

    parser.add_argument("--frames", type=int, default=8, help="frames per shape (each shape cycles the conditions)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--repeat", type=int, default=5, help="timing repeats of the fast methods per frame")
    parser.add_argument("--steps", type=int, default=20000, help="samples T of the per-sample SOM and of CL")
    parser.add_argument("--skip-slow", action="store_true", help="skip the per-sample SOM and CL")
    parser.add_argument("--sequence", type=int, default=300,
                        help="frames of a moving rod run through one warm pipeline (stage p50/p99); 0 = skip")
    parser.add_argument("--json", default=None, type=output_file(), help="also write the figures to this JSON file")


def _stats(times, errs, cpu) -> dict:
    t = np.asarray(times) * 1e3
    c = np.asarray(cpu) * 1e3
    e = np.asarray(errs)
    return {"median_ms": float(np.median(t)), "p99_ms": float(np.percentile(t, 99)),
            "cpu_median_ms": float(np.median(c)), "cpu_p99_ms": float(np.percentile(c, 99)),
            "mean_px": float(e[:, 0].mean()), "max_px": float(e[:, 1].max()),
            "end_mean_px": float(e[:, 2].mean()), "end_max_px": float(e[:, 2].max()),
            "oriented": float(e[:, 3].mean()), "n": int(len(e))}


def _sequence(cfg, style, n: int, rng) -> dict:
    """A rod morphing and drifting slowly (≈ 1 px per frame) through one warm pipeline."""
    frames = []
    for k in range(n):
        ph = 2 * np.pi * k / max(n, 1)
        t = np.linspace(0.0, 1.0, 400)
        th = 0.9 * np.sin(2 * np.pi * t + 0.5 * np.sin(ph)) * (0.6 + 0.4 * np.cos(ph)) + 0.2 * np.sin(2 * ph)
        ds = 500.0 / 399
        xy = np.concatenate([[[0.0, 0.0]], np.cumsum(np.stack([np.cos(th[:-1]), np.sin(th[:-1])], 1) * ds, axis=0)])
        xy += (np.array([320.0, 240.0]) - 0.5 * (xy.max(axis=0) + xy.min(axis=0))
               + 20 * np.array([np.sin(ph), np.cos(2 * ph)]))
        frames.append(make_frame("random", CONDITIONS[k % 2], rng, style, rod_px=xy))
    pipe = ImagePipeline(cfg, 640, 480)
    wall, cpu, errs, invalid = [], [], [], 0
    steps: dict[str, list[float]] = {}
    for img, rod, truth in frames:
        c0 = time.thread_time()
        res = pipe.extract(img)
        cpu.append(time.thread_time() - c0)
        wall.append(res.timings["total"])
        for k, v in res.timings.items():
            steps.setdefault(k, []).append(v)
        if res.valid and res.points is not None:
            errs.append(errors(res.points, rod, truth))
        else:
            invalid += 1
    w, c = np.asarray(wall[1:]) * 1e3, np.asarray(cpu[1:]) * 1e3  # the first frame is a cold start
    e = np.asarray(errs)
    return {"frames": n, "wall_p50": float(np.median(w)), "wall_p99": float(np.percentile(w, 99)),
            "wall_max": float(w.max()), "cpu_p50": float(np.median(c)), "cpu_p99": float(np.percentile(c, 99)),
            "mean_px": float(e[:, 0].mean()), "max_px": float(e[:, 1].max()), "end_max_px": float(e[:, 2].max()),
            "invalid": invalid,
            "steps": {k: (float(np.median(v) * 1e3), float(np.percentile(v, 99) * 1e3)) for k, v in steps.items()
                      if k != "total"}}


def run(args) -> int:
    rng = np.random.default_rng(args.seed)
    cfg = PerceptionConfig(source="image")
    style = SimCameraConfig()
    N = cfg.n_points
    s = cfg.som

    def som(mask: np.ndarray, off, init: np.ndarray | None) -> np.ndarray:
        """The pipeline's SOM (its settings) on the mask's points."""
        return cl.som_fit(cl.mask_points(mask, off), N, init, warm_iterations=s.warm_iterations,
                          cold_iterations=s.cold_iterations, max_samples=s.max_samples, sigma_start=s.sigma_start,
                          sigma_end=s.sigma_end, end_correction=s.end_correction, end_inset=s.end_inset).points

    methods = ["skeleton", "competitive", "som_per_sample", "som_cold", "som_warm"]
    if args.skip_slow:
        methods = ["skeleton", "som_cold", "som_warm"]
    Errors = tuple[float, float, float, bool]  # what `errors` returns
    times: dict[str, list[float]] = {m: [] for m in methods}
    cpu_times: dict[str, list[float]] = {m: [] for m in methods}
    errs: dict[str, list[Errors]] = {m: [] for m in methods}
    per_shape: dict[str, dict[str, list[Errors]]] = {}
    stage_cold, stage_warm, stage_errs, invalid = [], [], [], []
    stage_cold_cpu, stage_warm_cpu = [], []

    def timed(fn, reps):
        wall, cpu = [], []
        out = None
        for _ in range(reps):
            t0, c0 = time.perf_counter(), time.thread_time()
            out = fn()
            wall.append(time.perf_counter() - t0)
            cpu.append(time.thread_time() - c0)
        return out, (float(np.median(wall)), float(np.median(cpu)))

    fi = 0
    for kind in SHAPES:
        for k in range(args.frames):
            cond = CONDITIONS[(k + SHAPES.index(kind)) % len(CONDITIONS)]
            variant = k / max(1, args.frames - 1)
            frng = np.random.default_rng(args.seed * 1000 + fi)
            fi += 1
            # the previous frame: the same rod, moved ~1 px (a 30 Hz loop at saturation moves ≲ 0.5 px)
            img, rod, truth = make_frame(kind, cond, frng, style, variant=variant)
            prev_rod = rod + np.array([0.7, -0.5]) + 0.01 * (rod - rod.mean(axis=0))
            pimg, _, _ = make_frame(kind, cond, np.random.default_rng(frng.integers(1 << 30)), style, rod_px=prev_rod)
            pipe = ImagePipeline(cfg, 640, 480)
            pres = pipe.extract(pimg)  # learns the length, gives the warm start
            c0 = time.thread_time()
            res_warm = pipe.extract(img)
            stage_warm_cpu.append(time.thread_time() - c0)
            stage_warm.append(res_warm.timings["total"])
            if not res_warm.valid or res_warm.points is None:
                invalid.append(f"{kind}/{cond}: {res_warm.reason}")
            else:
                stage_errs.append(errors(res_warm.points, rod, truth))
            cold_pipe = ImagePipeline(cfg, 640, 480)
            cold_pipe.expected_length = pipe.expected_length
            c0 = time.thread_time()
            rc = cold_pipe.extract(img)
            stage_cold_cpu.append(time.thread_time() - c0)
            stage_cold.append(rc.timings["total"])
            if rc.mask is None or rc.roi is None or rc.markers is None:  # no mask to compare the methods on
                invalid.append(f"{kind}/{cond} (cold): {rc.reason}")
                continue
            mask, off = rc.mask, rc.roi[:2]
            right = rc.markers[0]
            init = pres.points if pres.valid else None
            for m in methods:  # each closure is called at once, by timed(); its defaults bind this frame's values
                if m == "skeleton":
                    out, dt = timed(lambda mask=mask, off=off: cl.skeleton_centerline(mask, N, offset=off), 1)
                elif m == "competitive":
                    out, dt = timed(lambda mask=mask, off=off, right=right, fi=fi: cl.competitive_learning(
                        mask, N, steps=args.steps, offset=off, start=right, rng=np.random.default_rng(fi)), 1)
                elif m == "som_per_sample":
                    out, dt = timed(lambda mask=mask, off=off, fi=fi: cl.som_per_sample(
                        mask, N, steps=args.steps, offset=off, rng=np.random.default_rng(fi)), 1)
                elif m == "som_cold":
                    out, dt = timed(lambda mask=mask, off=off: som(mask, off, None), args.repeat)
                else:
                    if init is None:
                        continue
                    out, dt = timed(lambda mask=mask, off=off, init=init: som(mask, off, init), args.repeat)
                times[m].append(dt[0])
                cpu_times[m].append(dt[1])
                e = errors(out, rod, truth)
                errs[m].append(e)
                per_shape.setdefault(m, {}).setdefault(kind, []).append(e)
    rows = {m: _stats(times[m], errs[m], cpu_times[m]) for m in methods if errs[m]}
    print(f"rodservo bench centerline: {fi} rendered 640x480 frames ({', '.join(SHAPES)}; "
          f"{', '.join(CONDITIONS)}), rod 500 px, N = {N}, mask → ordered centerline "
          f"(per-sample SOM and CL: T = {args.steps} samples)")
    print("times: wall clock (median, p99 over frames of the per-frame median) and thread CPU time")
    print(f"{'method':16s} {'median ms':>9s} {'p99 ms':>8s} {'cpu med':>8s} {'cpu p99':>8s} {'mean px':>8s} "
          f"{'max px':>7s} {'end mean':>8s} {'end max':>8s} {'oriented':>8s}")
    for m, r in rows.items():
        print(f"{m:16s} {r['median_ms']:9.3f} {r['p99_ms']:8.3f} {r['cpu_median_ms']:8.3f} {r['cpu_p99_ms']:8.3f} "
              f"{r['mean_px']:8.3f} {r['max_px']:7.2f} {r['end_mean_px']:8.2f} {r['end_max_px']:8.2f} "
              f"{r['oriented'] * 100:7.0f}%")
    print("per shape, max distance / end max [px]:")
    for m in rows:
        cells = []
        for kind in SHAPES:
            ea = np.asarray(per_shape[m].get(kind, [(np.nan,) * 4]))
            cells.append(f"{kind} {ea[:, 1].max():.2f}/{ea[:, 2].max():.2f}")
        print(f"  {m:16s} " + "  ".join(cells))
    sw, sc = np.asarray(stage_warm) * 1e3, np.asarray(stage_cold) * 1e3
    swc, scc = np.asarray(stage_warm_cpu) * 1e3, np.asarray(stage_cold_cpu) * 1e3
    se = np.asarray(stage_errs) if stage_errs else np.zeros((0, 4))
    print(f"frame → centerline stage (markers, ROI, mask, opening, SOM, checks): "
          f"warm p50 {np.median(sw):.2f} ms p99 {np.percentile(sw, 99):.2f} ms; "
          f"cold p50 {np.median(sc):.2f} ms p99 {np.percentile(sc, 99):.2f} ms")
    print(f"  thread CPU time: warm p50 {np.median(swc):.2f} ms p99 {np.percentile(swc, 99):.2f} ms; "
          f"cold p50 {np.median(scc):.2f} ms p99 {np.percentile(scc, 99):.2f} ms")
    if len(se):
        print(f"  pipeline output (warm): mean {se[:, 0].mean():.3f} px, max {se[:, 1].max():.2f} px, "
              f"end max {se[:, 2].max():.2f} px, first point at the right gripper {se[:, 3].mean() * 100:.0f}%, "
              f"invalid {len(invalid)}/{fi}")
    for line in invalid[:5]:
        print("  invalid:", line)
    if "som_per_sample" in rows:
        r = rows
        print(f"speed-up: this SOM cold {r['som_per_sample']['median_ms'] / r['som_cold']['median_ms']:.0f}x, "
              f"warm {r['som_per_sample']['median_ms'] / r['som_warm']['median_ms']:.0f}x vs the per-sample SOM; "
              f"cold {r['skeleton']['median_ms'] / r['som_cold']['median_ms']:.1f}x vs the skeleton method")
    seq = _sequence(cfg, style, args.sequence, rng) if args.sequence > 0 else None
    if seq:
        print(f"moving-rod sequence, {seq['frames']} frames through one pipeline (warm): wall p50 "
              f"{seq['wall_p50']:.2f} ms "
              f"p99 {seq['wall_p99']:.2f} ms max {seq['wall_max']:.2f} ms; thread CPU p50 {seq['cpu_p50']:.2f} ms "
              f"p99 {seq['cpu_p99']:.2f} ms; mean {seq['mean_px']:.3f} px, max {seq['max_px']:.2f} px, "
              f"end max {seq['end_max_px']:.2f} px, invalid {seq['invalid']}")
        print("  per step p50/p99 [ms]: " + "  ".join(f"{k} {v[0]:.2f}/{v[1]:.2f}" for k, v in seq["steps"].items()))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"methods": rows,
                       "stage_warm_ms": {"p50": float(np.median(sw)), "p99": float(np.percentile(sw, 99))},
                       "stage_cold_ms": {"p50": float(np.median(sc)), "p99": float(np.percentile(sc, 99))},
                       "invalid": invalid, "sequence": seq}, f, indent=1)
    return 0
