"""`rodservo bench photos DIR`: the first-day path on labelled real photographs.

The folder holds photographs in the format of the public cables dataset (De Gregorio et al.,
`github:m4nh/cables_dataset`), which a lab can also write for frames of its own rig:

- ``NAME.jpg`` (or .png): the photograph, BGR, any size;
- ``NAME.txt``: one line per cable, ``n x0 y0 x1 y1 … x(n-1) y(n-1)``: the cable's centerline as a
  polyline of n points in pixels (u right, v down), from one end to the other;
- ``NAME_mask_K.png`` (optional): the pixels of cable K (row K of the .txt, from 0), non-zero on
  the cable. Without masks a cable's clutter class comes from the other polylines.

For each cable whose ends lie in the frame and are at least half its length apart (as the rig
holds a rod), two red marker discs (radius 9 px) are painted 30 px beyond its ends along the end
tangents, where the rig's markers sit beside the grippers; cables whose markers would leave
the frame are skipped. Then, as a new user would: `perception.tuning.tune` on the frame (what
`rodservo snapshot --tune` does), a cold extraction with the proposed settings (a fresh
pipeline) and a warm one (the same pipeline, the next frame). Each is scored against the label:
*right* (mean symmetric distance between the chain and the labelled polyline ≤ 3 px), *refused*
(tune failed or the centerline is invalid: safe) or *wrong* (valid and farther off: the outcome
that must never happen). A case is right when tune, the cold and the warm extraction all are;
wrong when either extraction is. Cables are *clean* when no other cable lies within 20 px of
the path, *cluttered* otherwise.

Printed: counts per class, tune's success on clean cables, the median error of the right ones,
the refusal reasons, and frame → centerline p50 / p99 (cold and warm: the pipeline's own
`timings['total']`, wall clock, over `--repeat` warm frames per case, and the CPU time of the extracting thread, which
a machine shared
with other work does not inflate, and the process's CPU time, which also counts the work OpenCV hands to
its own worker threads: the bench runs nothing else).
"""
from __future__ import annotations

import json
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from rodservo.errors import ConfigError

MARKER_RADIUS = 9
MARKER_OFFSET = 30.0
CLEAN_PX = 20
RIGHT_PX = 3.0
MAX_PIXELS = 4096 * 4096  # a photograph above this is skipped from its header (20000 x 20000 took 7.9 GB)
MAX_LABEL_BYTES = 16 << 20  # a label file: lines of numbers


def add_arguments(parser) -> None:
    from rodservo.commands.common import input_path, output_file, output_folder

    parser.add_argument("dirs", metavar="DIR", nargs="+", type=input_path,
                        help="folder(s) of labelled photographs (NAME.jpg + NAME.txt [+ NAME_mask_K.png]); each "
                             "folder is one set (a background or a dataset), a fold of --folds")
    parser.add_argument("--limit", type=int, default=0, help="use at most this many photographs per folder (0 = all)")
    parser.add_argument("--cases", type=int, default=0,
                        help="score at most this many cases per folder, spread evenly over it (0 = all)")
    parser.add_argument("--json", default=None, type=output_file(),
                        help="also write the figures and each case to this JSON file")
    parser.add_argument("--verbose", action="store_true", help="print one line per case")
    parser.add_argument("--repeat", type=int, default=10,
                        help="warm extractions per case for the timing (the first is scored; default 10)")
    parser.add_argument("--folds", action="store_true",
                        help="held-apart evaluation: for each folder, choose the method's variant "
                             "(`tuning.METHOD_VARIANTS`) on the other folders (fewest wrong, then most right) and "
                             "score the folder left out with it; runs every variant on every case")
    parser.add_argument("--variants", default="",
                        help="with --folds: comma list of the method's variants to choose from (default: all of "
                             "`tuning.METHOD_VARIANTS`; 'default' is always among them)")
    parser.add_argument("--busy", default="",
                        help="comma list of folder names that hold busy backgrounds (printed apart: the goals differ)")
    parser.add_argument("--frames-out", metavar="DIR", default=None, type=output_folder,
                        help="also write each case's frame with the markers painted to DIR/NAME_cK/frame.png (a "
                             "folder that `rodservo snapshot --tune --camera replay` can play); keep it outside "
                             "any repository if the photographs' licence says so")


def read_labels(path: Path) -> list[np.ndarray]:
    """The polylines of a label file: [(n, 2) float array] per line; raises ConfigError on a bad
    line, a file that is not text, or one that is not a regular file (a FIFO is never opened
    for a blocking read)."""
    from rodservo.cvio import path_text, read_bytes

    try:
        data = read_bytes(path, max_bytes=MAX_LABEL_BYTES)
    except OSError as exc:
        raise ConfigError(f"{path_text(path)}: cannot read ({(exc.strerror or '').lower()})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path_text(path)}: not a text file (byte 0x{data[exc.start]:02x} at offset {exc.start}); "
                          f"expected lines 'n x0 y0 ... x(n-1) y(n-1)'") from None
    out = []
    for i, line in enumerate(text.splitlines()):
        vals = line.split()
        if not vals or vals[0].startswith("#"):
            continue
        try:
            n = int(vals[0])
            xy = np.array([float(x) for x in vals[1:]], float)
        except ValueError:
            raise ConfigError(f"{path_text(path)}:{i + 1}: not numbers; expected 'n x0 y0 ... x(n-1) y(n-1)'") from None
        if n < 2 or len(xy) != 2 * n or not np.all(np.isfinite(xy)):
            raise ConfigError(f"{path_text(path)}:{i + 1}: {len(xy)} coordinates for n = {n}; expected 2n finite "
                              f"numbers, n >= 2")
        out.append(xy.reshape(n, 2))
    return out


def read_cases(path: Path) -> list[int] | None:
    """The cables of a label file that are cases (its line ``# cases: K ...``, written by
    `rodservo.bench.photo_sets` for a cut case: the others are there for the clean / cluttered
    split), or None: every cable."""
    for line in path.read_text().splitlines():
        if line.startswith("# cases:"):
            try:
                return [int(x) for x in line.split(":", 1)[1].split()]
            except ValueError:
                raise ConfigError(f"{path}: {line!r}: expected '# cases: K [K ...]'") from None
    return None


def markers_in_frame(path: Path) -> bool:
    """True when the label file says ``# markers: in frame``: the photograph shows the rig's own
    markers (frames of the simulated webcam, `rodservo.bench.photo_sets.render_set`); none are painted."""
    return any(line.strip() == "# markers: in frame" for line in path.read_text().splitlines())


def photographs(folder: Path) -> list[tuple[Path, Path]]:
    """[(image, labels)] of the folder, sorted by name."""
    from rodservo.cvio import path_text

    if not folder.is_dir():
        raise ConfigError(f"bench photos: {path_text(folder)} is not a folder")
    pairs = []
    for img in sorted(folder.iterdir()):
        if img.suffix.lower() in (".jpg", ".jpeg", ".png") and "_mask" not in img.stem:
            txt = img.with_suffix(".txt")
            if txt.is_file():
                pairs.append((img, txt))
    if not pairs:
        raise ConfigError(f"bench photos: no NAME.jpg / NAME.png with a NAME.txt label file in {path_text(folder)}")
    return pairs


def polyline_length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def end_tangent(p: np.ndarray, end: int, back_px: float = 15.0) -> np.ndarray:
    """Unit vector pointing out of the polyline at `end` (0 or -1), from the point ~`back_px` inside."""
    q = p if end == 0 else p[::-1]
    acc, k = 0.0, 1
    while k < len(q) - 1:
        acc += float(np.linalg.norm(q[k] - q[k - 1]))
        if acc >= back_px:
            break
        k += 1
    d = q[0] - q[k]
    n = float(np.hypot(*d))
    return d / n if n > 1e-9 else np.array([1.0, 0.0])


def marker_positions(p: np.ndarray) -> np.ndarray:
    """(2, 2): the marker centres `MARKER_OFFSET` px beyond each end along its tangent."""
    return np.array([p[0] + MARKER_OFFSET * end_tangent(p, 0), p[-1] + MARKER_OFFSET * end_tangent(p, -1)])


def paint_markers(image: np.ndarray, markers: np.ndarray) -> np.ndarray:
    """A copy of the image with red discs (radius `MARKER_RADIUS`, anti-aliased) at `markers`."""
    out = image.copy()
    for m in markers:
        cv2.circle(out, (int(round(m[0] * 16)), int(round(m[1] * 16))), MARKER_RADIUS * 16, (30, 30, 215), -1,
                   cv2.LINE_AA, 4)
    return out


def usable(p: np.ndarray, size) -> tuple[bool, str]:
    """Whether the rig could hold this cable: ends in the frame, at least half the length apart,
    both markers inside the frame."""
    w, h = size
    inside = lambda q, m=0.0: m <= q[0] < w - m and m <= q[1] < h - m  # noqa: E731
    if not (inside(p[0]) and inside(p[-1])):
        return False, "an end out of the frame"
    if np.hypot(*(p[0] - p[-1])) < 0.5 * polyline_length(p):
        return False, "ends closer than half the length"
    if not all(inside(m, MARKER_RADIUS + 1) for m in marker_positions(p)):
        return False, "a marker would leave the frame"
    return True, ""


def _dense(p: np.ndarray, step: float = 1.0) -> np.ndarray:
    from rodservo.geometry import resample_polyline

    n = max(2, int(np.ceil(polyline_length(p) / step)) + 1)
    return resample_polyline(p, n)


def _dist_to(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of each point of `a` to the polyline `b` (densely resampled)."""
    bd = _dense(b, 0.5)
    d2 = ((a[:, None, :] - bd[None, :, :]) ** 2).sum(-1)
    return np.sqrt(d2.min(axis=1))


def symmetric_error(chain: np.ndarray, label: np.ndarray) -> float:
    """Mean symmetric distance [px]: the mean of (chain points → label) and (label points → chain)."""
    c, lab = _dense(chain, 2.0), _dense(label, 2.0)
    return 0.5 * (float(_dist_to(c, label).mean()) + float(_dist_to(lab, chain).mean()))


def is_clean(k: int, labels: list[np.ndarray], masks: dict[int, np.ndarray], size) -> bool:
    """No other cable within `CLEAN_PX` of cable k's path (its mask pixels, or its polyline)."""
    w, h = size
    path = np.zeros((h, w), np.uint8)
    cv2.polylines(path, [np.round(labels[k]).astype(np.int32).reshape(-1, 1, 2)], False, 255, 1)
    near = cv2.dilate(path, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * CLEAN_PX + 1,) * 2)) > 0
    for j, other in enumerate(labels):
        if j == k:
            continue
        if j in masks:
            if np.any(near & (masks[j] > 0)):
                return False
        else:
            q = np.round(other).astype(int)
            ok = (q[:, 0] >= 0) & (q[:, 0] < w) & (q[:, 1] >= 0) & (q[:, 1] < h)
            if np.any(near[q[ok, 1], q[ok, 0]]):
                return False
    return True


def score(result, label: np.ndarray) -> tuple[str, float | None, str]:
    """(right / refused / wrong, error px or None, reason)."""
    if not result.valid or result.points is None:
        return "refused", None, result.reason
    e = symmetric_error(result.points, label)
    return ("right" if e <= RIGHT_PX else "wrong"), e, ""


def run_case(image: np.ndarray, label: np.ndarray, repeat: int = 1, variant: dict | None = None,
             paint: bool = True) -> dict:
    """tune → cold → warm on the frame with the markers painted (`paint`; else the frame's own);
    the case's verdict and figures. `variant`: the method's settings (`tuning.METHOD_VARIANTS`;
    None: the defaults)."""
    from rodservo.controller.perception.image_pipeline import ImagePipeline
    from rodservo.controller.perception.tuning import TuneError, tune, variant_config

    h, w = image.shape[:2]
    frame = paint_markers(image, marker_positions(label)) if paint else image
    case: dict[str, Any] = {"tune": "ok", "verdict": None, "reason": "", "errors": {}, "times_ms": {}}
    t0 = time.perf_counter()
    try:
        tr = tune(frame, variant_config(variant))
    except TuneError as exc:
        case.update(tune="failed", verdict="refused", reason=f"tune: {exc}")
        return case
    case["tune_s"] = time.perf_counter() - t0
    case["settings"] = {k: tr.settings[k] for k in ("rod_channel", "rod_contrast", "expected_width_px",
                                                   "expected_length_px")}
    case["clutter_pieces"] = int(getattr(tr.result, "clutter_pieces", 0))
    pipe = ImagePipeline(tr.config, w, h)
    verdicts = []
    for name in ("cold", "warm"):
        c0, p0 = time.thread_time(), time.process_time()
        res = pipe.extract(frame)
        case.setdefault("cpu_ms", {})[name] = 1e3 * (time.thread_time() - c0)
        case.setdefault("process_cpu_ms", {})[name] = 1e3 * (time.process_time() - p0)
        v, e, why = score(res, label)
        verdicts.append((v, why, name))
        case["errors"][name] = e
        case["times_ms"][name] = 1e3 * res.timings.get("total", 0.0)
    times, cpus, procs = [case["times_ms"]["warm"]], [case["cpu_ms"]["warm"]], [case["process_cpu_ms"]["warm"]]
    for _ in range(max(0, repeat - 1)):  # more warm frames, for the timing
        c0, p0 = time.thread_time(), time.process_time()
        res = pipe.extract(frame)
        cpus.append(1e3 * (time.thread_time() - c0))
        procs.append(1e3 * (time.process_time() - p0))
        times.append(1e3 * res.timings.get("total", 0.0))
    case["warm_times_ms"], case["warm_cpu_ms"], case["warm_process_cpu_ms"] = times, cpus, procs
    kinds = [v for v, _, _ in verdicts]
    if "wrong" in kinds:
        case["verdict"] = "wrong"
        case["reason"] = ", ".join(f"{n} {case['errors'][n]:.1f} px" for v, _, n in verdicts if v == "wrong")
    elif "refused" in kinds:
        case["verdict"] = "refused"
        case["reason"] = next(f"{n}: {why}" for v, why, n in verdicts if v == "refused")
    else:
        case["verdict"] = "right"
    return case


def _pct(x, q):
    return float(np.percentile(x, q)) if len(x) else float("nan")


def _reason_key(reason: str) -> str:
    """A refusal reason without its numbers (to count them)."""
    import re

    r = re.sub(r"\([^)]*\)", "", reason)
    r = re.sub(r"[-+]?\d+(\.\d+)?", "#", r)
    return " ".join(r.split())[:110]


def load_cases(folder: Path, limit: int = 0, frames_out: str | None = None, skipped: Counter | None = None):
    """[(case dict without figures, painted frame's source image, label)] of a folder: every
    usable cable of every photograph (`usable`; the label file's ``# cases:`` line, if any, says
    which cables are cases), the number of photographs, and how many were skipped (not regular
    files, or too large: each named in one line)."""
    from rodservo.cvio import PathError, path_text, read_image, write_image

    pairs = photographs(folder)
    if limit and limit > 0:
        pairs = pairs[:limit]
    out, skipped_photos = [], 0
    skipped = skipped if skipped is not None else Counter()
    for img_path, txt in pairs:
        try:  # any path, never a blocking open of a FIFO, the size from the header (rodservo.cvio)
            image = read_image(img_path, cv2.IMREAD_COLOR, max_pixels=MAX_PIXELS)
        except PathError as exc:  # not a regular file, or too large: skipped, one line
            print(f"bench photos: skipped {exc}", file=sys.stderr)
            skipped_photos += 1
            continue
        except OSError as exc:
            raise ConfigError(f"bench photos: cannot read {path_text(img_path)} ({(exc.strerror or '').lower()})") \
                from None
        if image is None:
            raise ConfigError(f"bench photos: cannot read {path_text(img_path)} as an image")
        h, w = image.shape[:2]
        labels = read_labels(txt)
        which = read_cases(txt)
        own = markers_in_frame(txt)
        masks = {}
        for k in range(len(labels)):
            mp = img_path.with_name(f"{img_path.stem}_mask_{k}.png")
            if mp.is_file():
                try:
                    m = read_image(mp, cv2.IMREAD_GRAYSCALE, max_pixels=MAX_PIXELS)
                except (PathError, OSError):
                    m = None
                if m is not None and m.shape == (h, w):
                    masks[k] = m
        for k, label in enumerate(labels):
            if which is not None and k not in which:
                continue
            ok, why = (True, "") if own else usable(label, (w, h))
            if not ok:
                skipped[why] += 1
                continue
            if frames_out:
                d = Path(frames_out) / f"{img_path.stem}_c{k}"
                try:
                    d.mkdir(parents=True, exist_ok=True)
                    ok_w = write_image(d / "frame.png", image if own else paint_markers(image, marker_positions(label)))
                except OSError:
                    ok_w = False
                if not ok_w:
                    raise ConfigError(f"--frames-out: cannot write {path_text(d / 'frame.png')}")
            out.append(({"image": img_path.name, "cable": k, "clean": is_clean(k, labels, masks, (w, h)),
                         "set": folder.name, "paint": not own}, image, label))
    return out, len(pairs), skipped_photos


def run(args) -> int:
    from rodservo.config.perception_schema import PerceptionConfig
    from rodservo.controller.perception.tuning import METHOD_VARIANTS
    from rodservo.session import set_opencv_threads

    set_opencv_threads(PerceptionConfig().opencv_threads)  # as a run's pipeline has it
    if args.repeat < 1:
        raise ConfigError(f"--repeat: {args.repeat} must be >= 1")
    if args.limit < 0:
        raise ConfigError(f"--limit: {args.limit} must be >= 0 (0 = all photographs)")
    folders = [Path(d) for d in args.dirs]
    names = [f.name for f in folders]
    if len(set(names)) != len(names):
        raise ConfigError(f"bench photos: two folders have the same name ({', '.join(names)}); each names a set")
    busy = {b for b in args.busy.split(",") if b}
    unknown = busy - set(names)
    if unknown:
        raise ConfigError(f"--busy: {', '.join(sorted(unknown))} is not one of the folders ({', '.join(names)})")
    groups = fold_groups(names)
    if args.folds and len(groups) < 2:
        raise ConfigError("--folds: needs at least two folds (folders; FOLD.PART folders are parts of one fold)")
    if args.cases < 0:
        raise ConfigError(f"--cases: {args.cases} must be >= 0 (0 = all cases)")
    if args.json and not Path(args.json).resolve().parent.is_dir():
        raise ConfigError(f"--json {args.json}: its folder does not exist")
    sets, n_images, skipped_photos = {}, {}, 0
    skipped: Counter[str] = Counter()
    for f in folders:
        items, n_images[f.name], n_skipped = load_cases(f, args.limit, args.frames_out, skipped)
        skipped_photos += n_skipped
        if args.cases and len(items) > args.cases:
            items = [items[int(i)] for i in np.linspace(0, len(items) - 1, args.cases).round().astype(int)]
        sets[f.name] = items
    chosen = [v for v in args.variants.split(",") if v] or list(METHOD_VARIANTS)
    bad = [v for v in chosen if v not in METHOD_VARIANTS]
    if bad:
        raise ConfigError(f"--variants: {', '.join(bad)} not known; one of {', '.join(METHOD_VARIANTS)}")
    chosen = ["default"] + [v for v in chosen if v != "default"]
    variants = [(v, METHOD_VARIANTS[v]) for v in chosen] if args.folds else [("default", METHOD_VARIANTS["default"])]
    results: dict[str, dict[str, list[dict]]] = {v: {} for v, _ in variants}
    for vname, variant in variants:
        for sname, items in sets.items():
            res = []
            for meta, image, label in items:
                case = run_case(image, label, args.repeat if vname == "default" else 1, variant, meta["paint"])
                case.update(meta, variant=vname)
                res.append(case)
                if args.verbose:
                    err = case["errors"].get("warm")
                    print(f"[{vname}] {sname}/{meta['image']} cable {meta['cable']} "
                          f"({'clean' if meta['clean'] else 'cluttered'}): {case['verdict']}"
                          f"{f' {err:.2f} px' if err is not None else ''} {case['reason'][:150]}", flush=True)
            results[vname][sname] = res
            if args.json:  # (as it goes: a long run stopped keeps what it measured)
                _write_json(args.json, {"partial": True, "cases": results})
    default = results["default"]
    all_cases = [c for cs in default.values() for c in cs]
    summary = summarise(all_cases)
    summary["skipped"] = dict(skipped)
    summary["skipped_photographs"] = skipped_photos
    summary["sets"] = {n: summarise(cs) for n, cs in default.items()}
    print_summary(summary, ", ".join(str(f) for f in folders), sum(n_images.values()))
    print_sets(summary["sets"], busy)
    if args.folds:
        summary["folds"] = held_apart(results, groups)
        print_folds(summary["folds"], busy, groups)
    if args.json:
        _write_json(args.json, {"summary": summary, "cases": results})
    return 0


def _write_json(path: str, data: dict) -> None:
    try:
        Path(path).write_text(json.dumps(data, indent=1, default=float))
    except OSError as exc:
        raise ConfigError(f"--json {path}: cannot write ({(exc.strerror or '').lower()})") from None


def fold_groups(names: list[str]) -> dict[str, list[str]]:
    """{fold: [set names]}: a folder named FOLD.PART is a part of fold FOLD (the cut cases of a
    background beside its photographs, the parts of a dataset); any other folder is a fold of its own."""
    out: dict[str, list[str]] = {}
    for n in names:
        out.setdefault(n.split(".", 1)[0], []).append(n)
    return out


def held_apart(results: dict[str, dict[str, list[dict]]], groups: dict[str, list[str]]) -> dict:
    """Per fold left out: the variant chosen on the other folds (fewest wrong, then the highest
    mean of their right fractions; ties → the earlier variant, `default` first) and the held-out
    fold's figures with it."""
    out = {}
    for held, parts in groups.items():
        best: str | None = None
        best_key: tuple[int, float] | None = None
        train = [f for f in groups if f != held]
        for vname, by_set in results.items():
            cases = {f: [c for s in groups[f] for c in by_set[s]] for f in train}
            wrong = sum(c["verdict"] == "wrong" for cs in cases.values() for c in cs)
            fr = [np.mean([c["verdict"] == "right" for c in cs]) for cs in cases.values() if cs]
            key = (-wrong, float(np.mean(fr)) if fr else 0.0)
            if best_key is None or key > best_key:
                best, best_key = vname, key
        assert best is not None and best_key is not None  # `results` holds the default variant at least
        s = summarise([c for p in parts for c in results[best][p]])
        s["variant"] = best
        s["train_wrong"] = -best_key[0]
        s["train_right_mean"] = best_key[1]
        s["parts"] = parts
        out[held] = s
    return out


def print_sets(sets: dict, busy: set) -> None:
    print("  per set (the default method):")
    print(f"    {'set':22s} {'kind':5s} | {'clean right':>15s} {'refused':>7s} {'wrong':>5s} | {'all right':>15s} "
          f"{'refused':>7s} {'wrong':>5s}")
    for name, s in sets.items():
        c, a = s["clean"], s["all"]
        print(f"    {name:22s} {'busy' if name in busy else 'plain':5s} | {_frac(c['right'], c['cases']):>15s} "
              f"{c['refused']:7d} {c['wrong']:5d} | {_frac(a['right'], a['cases']):>15s} {a['refused']:7d} "
              f"{a['wrong']:5d}")


def print_folds(folds: dict, busy: set, groups: dict[str, list[str]]) -> None:
    print("  held apart (each fold scored with the method's variant chosen on the other folds):")
    print(f"    {'left out':22s} {'kind':5s} {'variant':14s} | {'clean right':>15s} {'wrong':>5s} | "
          f"{'all right':>15s} {'refused':>7s} {'wrong':>5s}")
    def is_busy(fold):
        return any(p in busy for p in groups[fold])

    for name, s in folds.items():
        c, a = s["clean"], s["all"]
        print(f"    {name:22s} {'busy' if is_busy(name) else 'plain':5s} {s['variant']:14s} | "
              f"{_frac(c['right'], c['cases']):>15s} {c['wrong']:5d} | {_frac(a['right'], a['cases']):>15s} "
              f"{a['refused']:7d} {a['wrong']:5d}")
    for kind in ("plain", "busy"):
        sel = [s for n, s in folds.items() if is_busy(n) == (kind == "busy")]
        if not sel:
            continue
        cr = sum(s["clean"]["right"] for s in sel)
        cn = sum(s["clean"]["cases"] for s in sel)
        ar = sum(s["all"]["right"] for s in sel)
        an = sum(s["all"]["cases"] for s in sel)
        wr = sum(s["all"]["wrong"] for s in sel)
        print(f"    {'all ' + kind + ' folds':22s} {kind:5s} {'':14s} | {_frac(cr, cn):>15s} {'':5s} | "
              f"{_frac(ar, an):>15s} {'':7s} {wr:5d}")


def _frac(k: int, n: int) -> str:
    return f"{k}/{n} ({100.0 * k / n:.0f} %)" if n else "-"


def summarise(cases: list[dict]) -> dict:
    out: dict[str, Any] = {}
    for cls, sel in (("clean", [c for c in cases if c["clean"]]), ("cluttered", [c for c in cases if not c["clean"]]),
                     ("all", cases)):
        cnt = Counter(c["verdict"] for c in sel)
        out[cls] = {"cases": len(sel), "right": cnt["right"], "refused": cnt["refused"], "wrong": cnt["wrong"],
                    "tune_ok": sum(c["tune"] == "ok" for c in sel)}
    right_err = [c["errors"]["warm"] for c in cases if c["verdict"] == "right"]
    out["median_error_px"] = float(np.median(right_err)) if right_err else float("nan")
    out["reasons"] = Counter(_reason_key(c["reason"]) for c in cases if c["verdict"] == "refused").most_common()
    for name in ("cold", "warm"):
        if name == "warm":
            t = [x for c in cases for x in c.get("warm_times_ms", [])]
            cpu = [x for c in cases for x in c.get("warm_cpu_ms", [])]
            proc = [x for c in cases for x in c.get("warm_process_cpu_ms", [])]
        else:
            t = [c["times_ms"][name] for c in cases if name in c["times_ms"]]
            cpu = [c["cpu_ms"][name] for c in cases if name in c.get("cpu_ms", {})]
            proc = [c["process_cpu_ms"][name] for c in cases if name in c.get("process_cpu_ms", {})]
        out[f"{name}_ms"] = {"p50": _pct(t, 50), "p99": _pct(t, 99), "max": float(max(t)) if t else float("nan"),
                             "n": len(t), "cpu_p50": _pct(cpu, 50), "cpu_p99": _pct(cpu, 99),
                             "process_cpu_p50": _pct(proc, 50), "process_cpu_p99": _pct(proc, 99)}
    return out


def print_summary(s: dict, folder: str, n_images: int) -> None:
    print(f"bench photos: {folder} ({n_images} photographs); markers r {MARKER_RADIUS} px painted "
          f"{MARKER_OFFSET:g} px beyond each end; right = mean symmetric error <= {RIGHT_PX:g} px")
    if s.get("skipped_photographs"):
        print(f"  skipped photographs: {s['skipped_photographs']} (not regular files or too large; each named above)")
    if s.get("skipped"):
        print("  skipped cables: " + ", ".join(f"{v} {k}" for k, v in s["skipped"].items()))
    for cls in ("clean", "cluttered", "all"):
        c = s[cls]
        n = max(c["cases"], 1)
        print(f"  {cls:9s}: {c['cases']:3d} cables  right {c['right']:3d} ({100 * c['right'] / n:5.1f} %)  "
              f"refused {c['refused']:3d}  wrong {c['wrong']:3d}  tune ok {c['tune_ok']:3d} "
              f"({100 * c['tune_ok'] / n:5.1f} %)")
    print(f"  median error of the right ones: {s['median_error_px']:.2f} px")
    for name in ("cold", "warm"):
        t = s[f"{name}_ms"]
        print(f"  frame -> centerline, {name}: p50 {t['p50']:.2f} ms, p99 {t['p99']:.2f} ms, max {t['max']:.2f} ms "
              f"wall; CPU p50 {t['cpu_p50']:.2f} ms, p99 {t['cpu_p99']:.2f} ms (this thread; with OpenCV's own "
              f"threads p50 {t['process_cpu_p50']:.2f}, p99 {t['process_cpu_p99']:.2f} ms) (n {t['n']})")
    if s["reasons"]:
        print("  refusals:")
        for r, n in s["reasons"]:
            print(f"    {n:3d}  {r}")
