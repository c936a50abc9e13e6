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
import sys

from rodservo.errors import RodservoError
from rodservo.signals import early_signals

COMMANDS = {
    "run": "servo the rod to a target shape (the 30 Hz loop)",
    "bench": "benchmarks that print figures (sim, loop, control, centerline, features, soak, occlusion, robustness, segmentation)",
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
}


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2
        self.exit(2, f"rodservo: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="rodservo", description="Visual shape servoing of elastic rods.")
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
    with early_signals() as early:
        return _main(argv, early)


def _main(argv: list[str] | None, early) -> int:
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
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
    except BrokenPipeError:  # output piped into `head` and the like
        sys.stderr.close()
        return 0
    except Exception as exc:  # noqa: BLE001 - a bug: one line here, the traceback in a file
        print(f"rodservo: internal error: {exc.__class__.__name__}: {exc} (traceback: {_crash_report()})",
              file=sys.stderr)
        return 1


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
