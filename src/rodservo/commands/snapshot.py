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

from rodservo.commands.common import (
    add_config_arguments,
    integer,
    load_with_overrides,
    number,
    output_file,
    same_config_command,
)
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
                        "config, and save the frame annotated with what they select; the proposal is checked "
                        "against the current settings on the frames read (at least 5)")
    p.add_argument("--write", action="store_true",
                   help="with --tune: also set the proposed settings in the --config file's perception: section, "
                        "in place (its comments and other keys kept)")


def run(args, camera_factory=None) -> int:

    from rodservo.clock import RealClock
    from rodservo.controller.perception.image_pipeline import ImagePipeline

    cfg = load_with_overrides(args, connects=False)  # the camera only: the arms are never dialled here
    write_to = _write_target(args) if getattr(args, "write", False) else None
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
        shapes, seen = [], []
        want = max(1, args.frames, TUNE_FRAMES if args.tune else 1)
        while done < want and time.monotonic() < deadline:
            f = camera.read_latest()
            if f is None or f.image is None or f.index == last_index:
                time.sleep(0.005)
                continue
            frame, last_index = f, f.index
            seen.append(f.image)
            result = pipe.extract(f.image, timestamp=f.timestamp)
            if result.valid:
                shapes.append(result.points)
            done += 1
        if frame is None or frame.image is None or result is None:  # (a frame read is one extracted)
            raise DriverError(f"snapshot: no frame from camera '{cfg.camera.driver}' within {args.timeout:g} "
                              f"s", "camera")
    finally:
        camera.disconnect()
    out.parent.mkdir(parents=True, exist_ok=True)
    if args.raw and not _imwrite(args.raw, frame.image):
        raise ConfigError(f"--raw: cannot write {args.raw}")
    if args.tune:
        return _tune(args, cfg, frame, result, out, seen[:-1], write_to)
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
        run = same_config_command("run", args, "--set", "target.mode=file", "--set", f"target.file={target_path}",
                                  drop_keys=("target.mode", "target.file"))
        print(f"saved the shape in view ({len(shapes)} valid frames averaged) → {target_path}")
        print(f"next: {run}   (or list it in target.sequence)", file=sys.stderr)
    return 0


def _imwrite(path, image) -> bool:
    """cv2.imwrite for any path (`rodservo.cvio.write_image`) that says False (instead of raising)
    when the file cannot be written."""
    from rodservo.cvio import write_image

    try:
        return write_image(path, image)
    except OSError:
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


TUNE_FRAMES = 5  # --tune reads at least this many frames: the proposal is checked on them all


def _write_target(args) -> Path:
    """The config file `--write` edits: --config's file, never the packaged one (exit 2 otherwise)."""
    from rodservo.config import PACKAGED_CONFIGS, resolve_config_path
    from rodservo.errors import InputError

    if not args.tune:
        raise InputError("--write: only with --tune (it writes the proposed settings into the config)")
    if not args.config:
        raise InputError("--write: needs --config FILE (the config to update; 'rodservo init' writes one here)")
    p = resolve_config_path(args.config)
    try:
        packaged = p.resolve().parent == PACKAGED_CONFIGS.resolve()
    except OSError:
        packaged = False
    if packaged:
        raise InputError(f"--write: {args.config} is the packaged config, which is not edited; 'rodservo init' writes "
                         "an editable copy here, then --config that file")
    return p


def write_settings(path: Path, settings: dict) -> list:
    """Set the settings in `path`'s perception: section in place (`rodservo.config.edit`), the file
    checked by loading it before it replaces the old one; [(key, old, new)] changed."""
    import os
    import tempfile

    from rodservo.config import load_config
    from rodservo.config.edit import merge_section
    from rodservo.controller.perception.tuning import KEYS, yaml_value
    from rodservo.errors import InputError

    try:
        text = path.read_text()
    except OSError as exc:
        raise InputError(f"--write {path}: cannot read ({(exc.strerror or '').lower()})") from None
    values = {k: yaml_value(settings[k]) for k in KEYS if k in settings}
    new, changes = merge_section(text, "perception", values, where=str(path))
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".yaml", dir=str(path.parent))
        with os.fdopen(fd, "w") as fh:
            fh.write(new)
        load_config(tmp)  # (the merged file must load as the old one did)
        os.replace(tmp, path)
        tmp = None
    except OSError as exc:
        raise InputError(f"--write {path}: cannot write ({(exc.strerror or '').lower()}); the file is unchanged") \
            from None
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass
    return changes


def _tune(args, cfg, frame, current, out, more=(), write_to=None) -> int:

    from rodservo.controller.perception.image_pipeline import ImagePipeline
    from rodservo.controller.perception.tuning import TuneError, draw_tuning, seen_line, tune, yaml_text

    try:
        tr = tune(frame.image, cfg.perception, frames=list(more))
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
    if write_to is not None:
        changes = write_settings(write_to, tr.settings)
        changed = [c for c in changes if c[1] != c[2]]
        print(f"# wrote {len(changed)} setting(s) into {write_to}'s perception: section (comments and other keys "
              "kept): " + (", ".join(f"{k} {o if o is not None else '(new)'} -> {v}" for k, o, v in changed)
                           or "none changed"))
        from rodservo.models import RECOMMENDED_SAMPLES, SAMPLES_PER_SECOND

        print(f"next: the settings are in {write_to}; then {_collect_next(args)}   (random safe motions of the "
              f"arms, ~{RECOMMENDED_SAMPLES / SAMPLES_PER_SECOND / 60:.0f} min)", file=sys.stderr)
        return 0
    print("# these keys belong in the config's perception: section (replace the ones it has; "
          "--write sets them there for you):")
    print(yaml_text(tr.settings), end="")
    from rodservo.models import RECOMMENDED_SAMPLES, SAMPLES_PER_SECOND

    minutes = RECOMMENDED_SAMPLES / SAMPLES_PER_SECOND / 60
    print(f"next: the settings into the config (or --tune --write), then {_collect_next(args)}   (random safe "
          f"motions of the arms, ~{minutes:.0f} min)", file=sys.stderr)
    return 0


def _collect_next(args) -> str:
    """The README's step after the snapshot: the collection, with this command's --config and the options that
    chose its devices (--driver, --camera, --arm-host, --set)."""
    from rodservo.models import RECOMMENDED_SAMPLES

    return same_config_command("collect", args, "--samples", str(RECOMMENDED_SAMPLES), "--out", "data/rod1")
