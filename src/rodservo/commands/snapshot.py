"""`rodservo snapshot`: save one annotated camera frame (markers, ROI, mask, centerline).

Opens the configured camera (`camera.driver`; the simulated one renders the rod at the arms'
start poses), waits for a frame, runs the image pipeline on it and writes the frame with the
overlay to `--out` (and the raw frame to `--raw` if asked). Prints one line: the verdict, the
chain length and the stage time. Moves nothing. Exit 0 when a frame was saved (whatever the
verdict), 1 when the camera gave no frame, 2 on bad usage.

`--tune`: from the (last) frame, propose the marker and rod settings
(`controller.perception.tuning.tune`: the markers' colour bounds, the channel and contrast
the rod differs from the table in, measured on the rod's own path between the markers, its
width and length), checked by running the pipeline with them; print what it saw (the rod's and
the table's colour, the contrast, the clutter it ignored) and the settings as a `perception:`
YAML block to paste into the config, and write the frame annotated with what they select
(marker pixels magenta, rod mask green, ignored clutter orange, the centerline) to `--out`. Exit 2 with one line when
the frame does not allow it (markers or rod not found);
the frame with the current settings' overlay is still written.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

from rodservo.commands.common import add_config_arguments, integer, load_with_overrides, number, output_file
from rodservo.drivers.camera import open_camera
from rodservo.errors import ConfigError, DriverError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")


def add_arguments(p) -> None:
    add_config_arguments(p)
    p.add_argument("--out", required=True, metavar="PNG", type=output_file(*IMAGE_SUFFIXES), help="annotated image to "
                                                                                                  "write")
    p.add_argument("--raw", metavar="PNG", type=output_file(*IMAGE_SUFFIXES), help="also write the unannotated frame "
                                                                                   "here")
    p.add_argument("--timeout", type=number(0, 600, low_open=True), default=5.0,
                   help="seconds to wait for a frame (at most 600)")
    p.add_argument("--frames", type=integer(1, 10_000), default=1,
                   help="run the pipeline on this many frames (warm start) and save the last")
    p.add_argument("--save-target", metavar="FILE", type=output_file(".json", ".npy"),
                   help="save the shape in view (the mean of the valid centerlines of the --frames frames) as a "
                        "target file (.json or .npy) for target.mode file or a target.sequence waypoint")
    p.add_argument("--tune", action="store_true",
                   help="propose marker and rod settings from the frame: print them as YAML to paste into the "
                        "config, and save the frame annotated with what they select")


def run(args, camera_factory=None) -> int:

    from rodservo.clock import RealClock
    from rodservo.controller.perception.image_pipeline import ImagePipeline

    cfg = load_with_overrides(args)
    out = Path(args.out)
    if out.suffix.lower() not in (".png", ".jpg", ".jpeg", ".bmp"):
        raise ConfigError(f"--out: {args.out!r} must end in .png, .jpg or .bmp")
    target_path = Path(args.save_target) if args.save_target else None
    if target_path is not None and target_path.suffix.lower() not in (".json", ".npy"):
        raise ConfigError(f"--save-target: {args.save_target!r} must end in .json or .npy")
    clock = RealClock()
    camera = (camera_factory or open_camera)(cfg, clock)
    pipe = ImagePipeline(cfg.perception, cfg.camera.width, cfg.camera.height)
    camera.connect()
    try:
        frame, result, last_index = None, None, None
        deadline = time.monotonic() + args.timeout
        done = 0
        shapes = []
        while done < max(1, args.frames) and time.monotonic() < deadline:
            f = camera.read_latest()
            if f is None or f.image is None or f.index == last_index:
                time.sleep(0.005)
                continue
            frame, last_index = f, f.index
            result = pipe.extract(f.image, timestamp=f.timestamp)
            if result.valid:
                shapes.append(result.points)
            done += 1
        if frame is None:
            raise DriverError(f"snapshot: no frame from camera '{cfg.camera.driver}' within {args.timeout:g} "
                              f"s", "camera")
    finally:
        camera.disconnect()
    out.parent.mkdir(parents=True, exist_ok=True)
    if args.raw and not _imwrite(args.raw, frame.image):
        raise ConfigError(f"--raw: cannot write {args.raw}")
    if args.tune:
        return _tune(args, cfg, frame, result, out)
    if not _imwrite(out, ImagePipeline.draw(frame.image, result)):
        raise ConfigError(f"--out: cannot write {out}")
    verdict = "valid" if result.valid else f"INVALID ({result.reason})"
    extra = (f", length {result.length_px:.0f} px, confidence {result.confidence:.2f}" if result.points is not None
             else "")
    print(f"snapshot: {out} — centerline {verdict}{extra}, {result.timings.get('total', 0) * 1e3:.1f} ms")
    if target_path is None:
        print(f"next: {_collect_next(args)}   (or --tune first: the marker and rod settings)", file=sys.stderr)
    if target_path is not None:
        save_target(target_path, shapes, cfg)
        conf = f" --config {args.config}" if args.config else ""
        print(f"saved the shape in view ({len(shapes)} valid frames averaged) → {target_path}")
        print(f"next: rodservo run{conf} --set target.mode=file --set target.file={target_path}   (or list it in "
              f"target.sequence)", file=sys.stderr)
    return 0


def _imwrite(path, image) -> bool:
    """cv2.imwrite that says False (instead of raising) when the file cannot be written."""
    import cv2

    try:
        return bool(cv2.imwrite(str(path), image))
    except cv2.error:
        return False


def save_target(path: Path, shapes: list, cfg) -> None:
    """The mean of the valid centerlines as a target file (what `load_target_file` reads)."""
    import json

    import numpy as np

    from rodservo.errors import InputError

    if not shapes:
        raise InputError("--save-target: no frame gave a valid centerline; nothing saved (see the annotated image)")
    c = np.mean(np.asarray(shapes, dtype=float), axis=0)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix.lower() == ".npy":
            np.save(path, c)
        else:
            path.write_text(json.dumps({"centerline": c.round(3).tolist(), "frames": len(shapes),
                                        "image_size": [cfg.camera.width, cfg.camera.height]}))
    except OSError as exc:
        raise InputError(f"--save-target {path}: cannot write ({(exc.strerror or '').lower()})") from None


def _tune(args, cfg, frame, current, out) -> int:

    from rodservo.controller.perception.image_pipeline import ImagePipeline
    from rodservo.controller.perception.tuning import TuneError, draw_tuning, seen_line, tune, yaml_text

    try:
        tr = tune(frame.image, cfg.perception)
    except TuneError as exc:
        _imwrite(out, ImagePipeline.draw(frame.image, current))
        raise TuneError(f"snapshot --tune: {exc} (the frame with the current settings: {out})") from None
    if not _imwrite(out, draw_tuning(frame.image, tr)):
        raise ConfigError(f"--out: cannot write {out}")
    r = tr.result
    print(f"# rodservo snapshot --tune: {out} shows what these settings select; centerline valid, length "
          f"{r.length_px:.0f} px, width {2 * r.half_width_px:.1f} px, {r.timings.get('total', 0) * 1e3:.1f} ms")
    print(f"# saw: {seen_line(tr.seen)}")
    for note in tr.notes:
        print(f"# note: {note}")
    print("# paste into the config:")
    print(yaml_text(tr.settings), end="")
    print(f"next: paste the settings, then {_collect_next(args)}   (random safe motions of the arms, ~70 min)",
          file=sys.stderr)
    return 0


def _collect_next(args) -> str:
    """The README's step after the snapshot: the collection (with this command's --config and --driver)."""
    conf = f" --config {args.config}" if args.config else ""
    driver = f" --driver {args.driver}" if getattr(args, "driver", None) else ""
    return f"rodservo collect{conf}{driver} --samples 40000 --out data/rod1"
