"""The `rodservo` command line.

Each sub-command lives in `rodservo.commands.<name>` (and each benchmark in
`rodservo.bench.<name>`), imported only when used, with two functions:
``add_arguments(parser)`` and ``run(args) -> int`` (and ``HANDLES_SIGNALS = True`` where the
command installs its own stop-signal handling, see rodservo/signals.py). Errors a user can fix (bad config,
bad input) print one line and exit 2; faults print one line and exit 1; never a traceback (an
unexpected exception, a bug, is one line too, exit 1, its traceback written to a file).
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from rodservo.errors import RodservoError
from rodservo.signals import early_signals

COMMANDS = {
    "run": "servo the rod to a target shape (the 30 Hz loop)",
    "bench": "benchmarks that print figures (sim, loop, control, centerline, features, soak, occlusion, robustness, "
             "segmentation, photos, mujoco)",
    "check": "pre-flight: connect to arms and camera, move nothing",
    "home": "drive the arms back to their start_pose (where run and collect start)",
    "snapshot": "save one annotated camera frame (markers, ROI, mask, centerline)",
    "collect": "collect training centerlines from random motions",
    "train": "train the DAE (or PCA) feature model",
    "plot": "figures of a run log",
    "view": "replay a run log into the Rerun viewer or an .rrd file (needs the viz extra)",
    "experiment": "the paper's evaluations (jacobian)",
    "config": "print the full config (defaults or a file) or the key reference",
    "init": "write an editable dual_ur5.yaml (or another packaged config) into this folder",
}

BENCHES = {
    "sim": "rod simulator: elastica accuracy and step time",
    "loop": "servo loop compute time per stage (p50/p99) and overruns",
    "control": "Table II: success and time to converge per estimator",
    "centerline": "Table III: centerline extraction methods, time and accuracy",
    "features": "Table I: DAE vs PCA reconstruction for p = 2..9",
    "soak": "long simulated run: memory and cycle-time drift",
    "occlusion": "centerline error with part of the rod hidden",
    "robustness": "control success per camera effect and rig/model mismatch (simulated webcam)",
    "segmentation": "centerline under lighting gradients, shadows, dimming, MJPG; hard frames",
    "photos": "the first-day path (tune, cold, warm) on a folder of labelled real photographs",
    "mujoco": "the MuJoCo rod against the elastica (px per preset), and the engine's cost and real-time factor",
}


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2
        self.exit(2, f"rodservo: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    from rodservo.config.driver_table import drivers_help

    parser = _Parser(prog="rodservo", description="Visual shape servoing of elastic rods.",
                     epilog=drivers_help() + "\n(plug-ins: packages with entry points in the groups "
                            "rodservo.robot_drivers and rodservo.cameras)",
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    from rodservo import __version__

    parser.add_argument("--version", action="version", version=f"rodservo {__version__}")
    sub = parser.add_subparsers(dest="command", parser_class=_Parser, metavar="COMMAND")
    for name, help_text in COMMANDS.items():
        modname = f"rodservo.commands.{name}"
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == "bench":
            bsub = p.add_subparsers(dest="bench", parser_class=_Parser, metavar="BENCH")
            for bname, bhelp in BENCHES.items():
                bmod = f"rodservo.bench.{bname}"
                bp = bsub.add_parser(bname, help=bhelp, description=bhelp)
                importlib.import_module(bmod).add_arguments(bp)
                bp.set_defaults(_module=bmod)
        else:
            importlib.import_module(modname).add_arguments(p)
            p.set_defaults(_module=modname)
    return parser


def main(argv: list[str] | None = None) -> int:
    """The one guarded entry of every command and bench: guarded output streams (rodservo.streams),
    the stop signals handled from the first instruction (rodservo.signals), every argument checked
    before any work (`guard_args`), and one line + an exit code for whatever happens."""
    from rodservo.streams import guarded_streams

    with guarded_streams() as streams, early_signals() as early:
        return streams.finish(_main(argv, early))


def _main(argv: list[str] | None, early) -> int:
    try:
        parser = build_parser()
        try:
            args = parser.parse_args(argv)
            if getattr(args, "_module", None):
                guard_args(parser, args)
        except SystemExit as exc:  # the parser's one line (or --help): its exit code, returned
            return exc.code if isinstance(exc.code, int) else 0 if exc.code is None else 2
        if not getattr(args, "_module", None):
            parser.print_help(sys.stderr)
            return 2
        module = importlib.import_module(args._module)
        if not getattr(module, "HANDLES_SIGNALS", False):  # `run` takes the signals over itself
            early.start()  # from here a stop signal interrupts the command
        return int(module.run(args) or 0)
    except RodservoError as exc:
        print(f"rodservo: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("rodservo: interrupted", file=sys.stderr)
        return 1
    except RecursionError as exc:  # a pathological input nested too deep for whatever read it
        print(f"rodservo: input nested too deeply to read ({exc})", file=sys.stderr)
        return 2
    except MemoryError:
        print("rodservo: out of memory (an input or a size option too large?)", file=sys.stderr)
        return 1
    except Exception as exc:  # noqa: BLE001 - a bug: one line here, the traceback in a file
        print(f"rodservo: internal error: {exc.__class__.__name__}: {exc} (traceback: {_crash_report()})",
              file=sys.stderr)
        return 1


INT_MAX = 2 ** 31 - 1  # every count, size and index option: what a C int holds
OUTPUT_FILE_DESTS = ("json", "summary_json", "record", "raw", "save", "save_target", "view_save")
INPUT_PATH_DESTS = ("config", "data", "runlog", "video", "prior_only")  # read: a file or folder, never a FIFO


def _not_readable_kind(text: str) -> str:
    """'a pipe (FIFO)' / 'a device' / 'a socket' for an existing path that is not a regular file or
    folder (opening one blocks until a writer comes, where no signal reaches); '' otherwise."""
    import stat

    try:
        mode = os.stat(text).st_mode
    except (OSError, ValueError):
        return ""  # missing: the command says so, naming what it wanted
    if stat.S_ISREG(mode) or stat.S_ISDIR(mode):
        return ""
    return "a pipe (FIFO)" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) else "a device"


def _chosen_parsers(parser: argparse.ArgumentParser, args) -> list[argparse.ArgumentParser]:
    """The parser and the sub-command parsers the command line went through (rodservo, bench, loop)."""
    chain = [parser]
    while True:
        subs = [a for a in chain[-1]._actions if isinstance(a, argparse._SubParsersAction)]
        name = getattr(args, subs[0].dest, None) if subs else None
        if not subs or name not in subs[0].choices:
            return chain
        chain.append(subs[0].choices[name])


def guard_args(parser: argparse.ArgumentParser, args) -> None:
    """The checks every command and bench gets before any work, whatever its own `add_arguments`
    says: every number option finite (a plain ``type=float`` takes nan and inf), every plain
    ``type=int`` option a count from 0 to INT_MAX, every seed >= 0, and every output file
    (--json, --summary-json, --record, --raw, --save, --save-target, --view-save) writable, not
    a folder, a device or a pipe; every input path (--config, --data, RUNLOG, --video,
    --prior-only) not a FIFO, device or socket. A bad one is the parser's one line, exit 2."""
    import math

    from rodservo.commands.common import check_output_file

    for p in _chosen_parsers(parser, args):
        for action in p._actions:
            value = getattr(args, action.dest, None)
            if value is None or not action.option_strings:
                continue
            flag = action.option_strings[-1] if action.option_strings[-1].startswith("--") else action.option_strings[0]
            values = value if isinstance(value, list) else [value]
            for v in values:
                if action.type is float and isinstance(v, float) and not math.isfinite(v):
                    p.error(f"argument {flag}: {v!r} is not allowed; expected a finite number")
                if action.type is int and isinstance(v, int) and not 0 <= v <= INT_MAX:
                    p.error(f"argument {flag}: {v} is not allowed; expected a whole number from 0 to {INT_MAX}")
                if action.dest in INPUT_PATH_DESTS and isinstance(v, str) and _not_readable_kind(v):
                    p.error(f"argument {flag}: {v!r} is {_not_readable_kind(v)}, not a file or folder")
                if action.dest in OUTPUT_FILE_DESTS and isinstance(v, str):
                    try:
                        check_output_file(v)
                    except ValueError as exc:
                        p.error(f"argument {flag}: {exc}")


def _crash_report() -> str:
    """Write the current exception's traceback to a file in the temp folder; its path."""
    import tempfile
    import traceback

    try:
        fd, path = tempfile.mkstemp(prefix="rodservo-crash-", suffix=".txt")
        with open(fd, "w", encoding="utf-8") as fh:
            fh.write(traceback.format_exc())
        return path
    except OSError:
        return "not written"


if __name__ == "__main__":
    sys.exit(main())
