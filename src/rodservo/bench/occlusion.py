"""`rodservo bench occlusion`: the centerline with part of the rod hidden by a hand or a tool.

Rendered 640×480 frames (rod 500 px; straight, bent and S-shaped; light noise) with an
occluder — a disc (a tool tip, tool colour) or a polygon (a hand, skin colour) — hiding 0, 10
or 20 % of the rod's length, at the middle or at an end (the tip itself hidden). As in the
loop, each occluded frame is warm-started from the previous, unoccluded frame (the same rod
moved by ~1 px), then the occluder stays for `--hold-frames` frames (the rod still: the loop
holds) and the last of these is measured too (does the bridged part drift?). A cold start
(a fresh pipeline, the sizes already learned) on the occluded frame is measured as well: it
must be invalid or below `perception.min_confidence` — never a confident guess.

Per occlusion level: mean / max distance of the chain to the true centerline [px], end-point
error [px], the fraction still valid, the confidence distribution (min / median / max), the
fraction below `min_confidence` (the loop would hold), and the frame → centerline time.
"""
from __future__ import annotations

import json
import time

import numpy as np

from rodservo.bench.centerline import analytic_rod_px, errors, markers_for
from rodservo.config.perception_schema import PerceptionConfig
from rodservo.controller.perception.image_pipeline import ImagePipeline
from rodservo.geometry import resample_polyline
from rodservo.sim.camera import SimCameraConfig, render_px

SHAPES = ("straight", "bent", "s_shape")
LEVELS = (0.0, 0.10, 0.20)
PLACES = ("middle", "end")
KINDS = ("disc", "hand")
SKIN = (120, 160, 215)  # B, G, R
TOOL = (170, 110, 60)  # a blue tool handle


def arc_point(rod_px: np.ndarray, s: float) -> tuple[np.ndarray, np.ndarray]:
    """(point, unit tangent) at arc length s [px] along a dense polyline."""
    p = np.asarray(rod_px, float)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = float(np.clip(s, 0.0, cum[-1]))
    i = int(np.clip(np.searchsorted(cum, s) - 1, 0, len(seg) - 1))
    f = (s - cum[i]) / max(seg[i], 1e-12)
    t = (p[i + 1] - p[i]) / max(seg[i], 1e-12)
    return p[i] + f * (p[i + 1] - p[i]), t


def make_occluder(rod_px: np.ndarray, fraction: float, place: str = "middle", kind: str = "disc",
                  rng: np.random.Generator | None = None):
    """An occluder hiding about `fraction` of the rod's length, or None for 0.

    place 'middle': centred at mid-length (± a little); 'end': hiding the rod from its right
    tip (the first point of the truth) inwards. kind 'disc': a disc of that diameter (tool
    colour); 'hand': a skin-coloured quadrilateral across the rod, `fraction` of the length
    wide along it and ~90 px across, slightly skewed."""
    if fraction <= 0:
        return None
    rng = rng if rng is not None else np.random.default_rng(0)
    p = np.asarray(rod_px, float)
    L = float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
    h = fraction * L
    if place == "middle":
        s = 0.5 * L + rng.uniform(-0.05, 0.05) * L
    elif place == "end":  # the right end is the last dense point
        s = L - 0.5 * h
    else:
        raise ValueError(f"unknown place {place!r}")
    c, t = arc_point(p, s)
    if kind == "disc":
        return {"center": c, "radius": 0.5 * h, "color": TOOL}
    n = np.array([-t[1], t[0]])
    a, b = 0.5 * h, 45.0
    sk = rng.uniform(-0.15, 0.15) * h
    poly = np.array([c - a * t - b * n, c + a * t - b * n + sk * t, c + a * t + b * n, c - a * t + b * n - sk * t])
    return {"polygon": poly, "color": SKIN}


def occluded_case(shape: str, fraction: float, place: str, kind: str, rng: np.random.Generator,
                  style: SimCameraConfig | None = None, length: float = 500.0, size=(640, 480)):
    """(previous unoccluded image, occluded image, occluded image with other noise, rod_px dense
    left→right, truth (50, 2) right→left) — the rod moved ~1 px between the two frames."""
    style = style or SimCameraConfig(noise_std=3.0)
    for _ in range(50):
        rod = analytic_rod_px(shape, length, rng, size)
        mk = markers_for(rod, 30.0)
        allp = np.concatenate([rod, mk])
        if (allp.min(axis=0) > 15).all() and allp[:, 0].max() < size[0] - 15 and allp[:, 1].max() < size[1] - 15:
            break
    prev_rod = rod + np.array([0.7, -0.5]) + 0.005 * (rod - rod.mean(axis=0))
    prev = render_px(size[0], size[1], style, prev_rod, markers_for(prev_rod, 30.0), rng=rng)
    occ = make_occluder(rod, fraction, place, kind, rng)
    occs = [occ] if occ is not None else None
    img = render_px(size[0], size[1], style, rod, mk, rng=rng, occluders=occs)
    img2 = render_px(size[0], size[1], style, rod, mk, rng=rng, occluders=occs)
    truth = resample_polyline(rod[::-1], 50)
    return prev, img, img2, rod, truth


def add_arguments(parser) -> None:
    parser.add_argument("--frames", type=int, default=3, help="random rods per shape × place × kind × level")
    parser.add_argument("--hold-frames", type=int, default=30,
                        help="occluded frames in a row after the first (the rod still), the last one measured too")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")


def _row(errs, confs, valid, times, min_conf) -> dict:
    e = np.asarray(errs, float).reshape(-1, 4)
    c = np.asarray(confs, float)
    n = len(valid)
    return {"n": n, "valid": float(np.mean(valid)) if n else float("nan"),
            "mean_px": float(e[:, 0].mean()) if len(e) else float("nan"),
            "max_px": float(e[:, 1].max()) if len(e) else float("nan"),
            "end_mean_px": float(e[:, 2].mean()) if len(e) else float("nan"),
            "end_max_px": float(e[:, 2].max()) if len(e) else float("nan"),
            "conf_min": float(c.min()) if len(c) else float("nan"),
            "conf_med": float(np.median(c)) if len(c) else float("nan"),
            "conf_max": float(c.max()) if len(c) else float("nan"),
            "hold": (float(np.mean([(not v) or cc < min_conf for v, cc in zip(valid, confs, strict=False)])) if n
                     else float("nan")),
            "ms_p50": float(np.median(times) * 1e3) if len(times) else float("nan"),
            "ms_max": float(np.max(times) * 1e3) if len(times) else float("nan")}


def run(args) -> int:
    cfg = PerceptionConfig(source="image")
    min_conf = cfg.min_confidence
    groups: dict = {}  # (phase, level) → lists
    examples = []
    cold_reasons: dict[str, int] = {}
    fi = 0
    for level in LEVELS:
        for shape in SHAPES:
            for place in PLACES:
                for kind in KINDS:
                    for _ in range(args.frames):
                        rng = np.random.default_rng(args.seed * 10007 + fi)
                        fi += 1
                        prev, img, img2, rod, truth = occluded_case(shape, level, place, kind, rng)
                        pipe = ImagePipeline(cfg, 640, 480)
                        p0 = pipe.extract(prev)
                        if not p0.valid:
                            examples.append(f"unoccluded previous frame invalid ({shape}): {p0.reason}")
                            continue
                        phases = [("first", img)] + ([("held", None)] if args.hold_frames > 0 else [])
                        for phase, im in phases:
                            if phase == "held":
                                for j in range(args.hold_frames):
                                    res = pipe.extract(img2 if j % 2 == 0 else img)
                            else:
                                res = pipe.extract(im)
                            g = groups.setdefault((phase, level), {"errs": [], "confs": [], "valid": [], "times": []})
                            g["valid"].append(bool(res.valid))
                            g["times"].append(res.timings.get("total", np.nan))
                            g["confs"].append(res.confidence if res.valid else 0.0)
                            if res.valid:
                                assert res.points is not None  # a valid result has its points
                                g["errs"].append(errors(res.points, rod, truth))
                            elif len(examples) < 8:
                                examples.append(f"{phase} {level:.0%} {shape}/{place}/{kind}: {res.reason}")
                        pipe.reset()  # a cold start that keeps the learned sizes
                        t0 = time.perf_counter()
                        rc = pipe.extract(img)
                        g = groups.setdefault(("cold", level), {"errs": [], "confs": [], "valid": [], "times": []})
                        g["valid"].append(bool(rc.valid))
                        g["times"].append(time.perf_counter() - t0)
                        g["confs"].append(rc.confidence if rc.valid else 0.0)
                        if rc.valid:
                            assert rc.points is not None  # a valid result has its points
                            g["errs"].append(errors(rc.points, rod, truth))
                        elif level > 0:
                            key = ("end off its marker distance" if "marker (max" in rc.reason else
                                   "length off" if rc.reason.startswith("length") else rc.reason.split(":")[0])
                            cold_reasons[key] = cold_reasons.get(key, 0) + 1
    rows = {f"{ph}@{lv:.2f}": _row(g["errs"], g["confs"], g["valid"], g["times"], min_conf)
            for (ph, lv), g in groups.items()}
    n_cases = fi
    print(f"rodservo bench occlusion: {n_cases} cases ({', '.join(SHAPES)}; occluder at the {' / '.join(PLACES)}; "
          f"disc (tool) / polygon (hand)), rod 500 px, 640x480, noise 3; min_confidence {min_conf:.2f}")
    print("first = the first occluded frame, warm from the unoccluded one; held = after "
          f"{args.hold_frames} more occluded frames; cold = a fresh pipeline on the occluded frame")
    print("errors over valid frames only [px]; conf = confidence (invalid counted as 0); "
          "hold = invalid or below min_confidence")
    hdr = (f"{'hidden':>6s} {'frame':>5s} {'n':>4s} {'valid':>6s} {'mean px':>8s} {'max px':>7s} {'end mean':>8s} "
           f"{'end max':>8s} {'conf min':>8s} {'med':>5s} {'max':>5s} {'hold':>6s} {'ms p50':>7s} {'ms max':>7s}")
    print(hdr)
    for lv in LEVELS:
        for ph in ("first", "held", "cold"):
            r = rows.get(f"{ph}@{lv:.2f}")
            if r is None:
                continue
            print(f"{lv * 100:5.0f}% {ph:>5s} {r['n']:4d} {r['valid'] * 100:5.0f}% {r['mean_px']:8.2f} "
                  f"{r['max_px']:7.2f} "
                  f"{r['end_mean_px']:8.2f} {r['end_max_px']:8.2f} {r['conf_min']:8.2f} {r['conf_med']:5.2f} "
                  f"{r['conf_max']:5.2f} {r['hold'] * 100:5.0f}% {r['ms_p50']:7.2f} {r['ms_max']:7.2f}")
    if cold_reasons:
        print("cold start on an occluded frame, why invalid: " +
              ", ".join(f"{k} ×{v}" for k, v in sorted(cold_reasons.items(), key=lambda kv: -kv[1])))
    for line in examples[:8]:
        print("  invalid:", line)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "min_confidence": min_conf, "examples": examples, "cold_reasons": cold_reasons},
                      f, indent=1)
    return 0
