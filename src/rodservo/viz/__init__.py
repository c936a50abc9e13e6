"""See what the loop sees: a live Rerun view and .rrd recordings (the optional ``viz`` extra).

``pip install -e '.[viz]'`` brings rerun-sdk; without it every entry point here fails with
one line naming that command (`require_rerun`, exit 2), and nothing else in rodservo imports
rerun. The pieces:

* `add_view_arguments(parser)` / `view_target_from_args(args)` / `sink_from_args(args, cfg)`:
  the command-line flags ``--view [native|web]``, ``--view-save RUN.rrd``, ``--view-port``,
  ``--view-image-hz`` and the `RerunSink` they make (or None when neither flag is given);
  `collect_logger_from_args` / `jacobian_logger_from_args` give the `CollectLogger` /
  `JacobianLogger` of `rodservo collect` / `experiment jacobian` (each with its own stream).
* `stream.open_stream`: a recording stream to a viewer bound to 127.0.0.1 (spawned, or an
  already running one on the port) and/or an .rrd file, with Rerun's usage analytics off.
* `entities`: what is logged where (`CycleLogger`, `CollectLogger`, `JacobianLogger`, the
  blueprint) — plain functions of CycleViews and arrays, no threads.
* `sink.RerunSink`: the loop's `Sink`; ``on_cycle`` only enqueues (bounded, drops when
  full); the logging and encoding run in a process of its own (`worker`), fed through a pipe.
* `replay.replay_run`: a run log (and its recorded video) into a stream (`rodservo view`).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from rodservo.errors import InputError

RERUN_VERSION = "0.46.1"  # pinned in pyproject.toml's `viz` extra; the entity layout is written against it


def install_hint() -> str:
    """How to add the viz extra to this install: from the source tree (an editable install: the
    repository's pyproject.toml beside the package), else (a wheel) the extra's one package."""
    package = Path(__file__).resolve().parents[1]
    for root in (package.parent, package.parent.parent):  # flat layout, or src/rodservo
        if (root / "pyproject.toml").is_file() and 'name = "rodservo"' in (root / "pyproject.toml").read_text():
            return f"pip install -e '{root}[viz]'" if root != Path.cwd().resolve() else "pip install -e '.[viz]'"
    return f"pip install rerun-sdk=={RERUN_VERSION}"  # what the extra adds, whatever index the wheel came from


INSTALL_HINT = install_hint()


def require_rerun(what: str = "--view"):
    """The `rerun` module, or an `InputError` (one line, exit 2) saying how to install it."""
    try:
        import rerun as rr
    except ImportError:
        raise InputError(f"{what}: the Rerun viewer is not installed; install the viz extra: {INSTALL_HINT} "
                         f"(rerun-sdk {RERUN_VERSION}, ~700 MB)") from None
    version = getattr(rr, "__version__", "?")
    if version.split(".")[:2] != RERUN_VERSION.split(".")[:2]:
        raise InputError(f"{what}: rerun-sdk {version} is installed but rodservo's viewer is written for "
                         f"{RERUN_VERSION}; reinstall the viz extra: {INSTALL_HINT}")
    return rr


def add_view_arguments(parser: argparse.ArgumentParser) -> None:
    """The viewer flags, in a group of their own (no rerun import: `--help` works without the extra)."""
    from rodservo.pathargs import output_file

    g = parser.add_argument_group(f"viewer (Rerun; needs the viz extra: {INSTALL_HINT})")
    g.add_argument("--view", nargs="?", const="auto", choices=["auto", "native", "web"], metavar="native|web",
                   help="stream every cycle to a Rerun viewer on 127.0.0.1: the native viewer (spawned, or the "
                        "one already listening on --view-port), or 'web' (a browser viewer served on "
                        "127.0.0.1); default: native with a display, web without one")
    g.add_argument("--view-save", metavar="RRD", type=output_file(),  # (.rrd: ViewTarget.checked says so)
                   help="also write the stream to this .rrd file (works headless); open it later with 'rerun FILE.rrd'")
    g.add_argument("--view-port", type=int, default=9876, metavar="PORT",
                   help="the viewer's gRPC port on 127.0.0.1 (default 9876; the web viewer's page is on PORT+1)")
    g.add_argument("--view-image-hz", type=float, default=10.0, metavar="HZ",
                   help="camera images (JPEG) with the image pipeline's mask layer, ROI and markers per second of "
                        "loop time in the stream (default 10, 0: none); the centerline, target, point-wise error "
                        "and the time series are logged every cycle")


def view_target_from_args(args):
    """`ViewTarget` from the flags (validated, one-line errors), or None when neither --view nor --view-save."""
    from rodservo.viz.stream import ViewTarget

    mode = getattr(args, "view", None)
    save = getattr(args, "view_save", None)
    if mode is None and not save:
        return None
    port = getattr(args, "view_port", 9876)
    hz = getattr(args, "view_image_hz", 10.0)
    return ViewTarget.checked(mode=mode, save=save, port=port, image_hz=hz)


def stream_from_args(args, name: str, what: str = "--view"):
    """A `ViewStream` for the flags (None without them), for `CollectLogger` / `JacobianLogger`."""
    target = view_target_from_args(args)
    if target is None:
        return None
    require_rerun(what)
    from rodservo.viz.stream import open_stream

    return open_stream(target, name=name)


def collect_logger_from_args(args, cfg, name: str = "collect", announce=print):
    """A `CollectLogger` (its own stream; `close()` closes it) for the flags, or None."""
    stream = stream_from_args(args, name)
    if stream is None:
        return None
    for line in stream.notes:
        announce(f"viewer: {line}")
    from rodservo.viz.entities import CollectLogger

    axes = [f"{a.name}.{ax}" for a in cfg.robot.arms for ax in ("vx", "vy", "wz")]
    return CollectLogger(stream.rec, axes, stream=stream)


def jacobian_logger_from_args(args, names: list[str], name: str = "experiment jacobian", announce=print):
    """A `JacobianLogger` for the estimators `names` (+ 'j0', 'true' as the experiment tracks them), or None."""
    stream = stream_from_args(args, name)
    if stream is None:
        return None
    for line in stream.notes:
        announce(f"viewer: {line}")
    from rodservo.viz.entities import JacobianLogger

    return JacobianLogger(stream.rec, names, stream=stream)


def sink_from_args(args, cfg=None, name: str = "run", announce=print):
    """The `RerunSink` the flags ask for, or None. `cfg` (the run's Config) adds the T3
    threshold, the image cadence limit and the config text to the stream; `announce` gets
    the one-line notes (where the viewer is, the file)."""
    target = view_target_from_args(args)
    if target is None:
        return None
    from rodservo.viz.sink import RerunSink
    from rodservo.viz.stream import prepare_viewer

    url, _, _, notes = prepare_viewer(target)
    for line in notes:
        announce(f"viewer: {line}")
    return RerunSink(target.save, url, name=name, lossless=bool(getattr(args, "sim_time", False)),
                     **logger_options(cfg, target.image_hz))


def logger_options(cfg, image_hz: float) -> dict:
    """`CycleLogger` keyword arguments from a run's Config (None: defaults)."""
    opts: dict = {"image_hz": image_hz}
    if cfg is not None:
        import yaml

        from rodservo.config import to_mapping

        opts["t3_threshold"] = cfg.convergence.t3_px
        opts["config_text"] = yaml.safe_dump(to_mapping(cfg), sort_keys=False)
    return opts


def default_rrd_path(runlog: Path) -> Path:
    """``runs/<time>/run.jsonl`` → ``runs/<time>/run.rrd``."""
    return runlog.with_suffix(".rrd")
