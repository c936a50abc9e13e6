"""`rodservo run`: servo the rod to a target shape.

Exit codes: 0 converged, 3 time limit reached without converging, 1 fault (one-line reason),
2 bad usage or config.
"""
from __future__ import annotations

import json
import math
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

from rodservo.commands.common import (
    add_config_arguments,
    load_with_overrides,
    output_file,
    output_folder,
    overrun_advice,
    positive_seconds,
)
from rodservo.config.fields import shown
from rodservo.errors import ConfigError, RodservoError

HANDLES_SIGNALS = True  # a stop signal at any moment ends the run through its one clean-up (rodservo/signals.py)


def add_arguments(p):
    add_config_arguments(p)
    p.add_argument("--no-status", action="store_true", help="plain log lines instead of the live display")
    p.add_argument("--max-seconds", type=positive_seconds,
                   help="time limit of the run [s] (overrides loop.max_seconds; finite, within caps.run_time_s)")
    p.add_argument("--summary-json", metavar="PATH", type=output_file(),
                   help="write the run summary here (an existing file is refused unless --overwrite-summary)")
    p.add_argument("--overwrite-summary", action="store_true", help="let --summary-json replace an existing file")
    p.add_argument("--log-dir", metavar="DIR", default="runs", type=output_folder, help="run logs go to "
                                                                                        "DIR/<time>/run.jsonl")
    p.add_argument("--estimator", choices=["r1", "sr1", "dfp", "bfgs"], help="override estimator.kind")
    p.add_argument("--sim-time", action="store_true",
                   help="run on a simulated clock, as fast as the CPU allows (a simulated robot driver: sim, mujoco, "
                        "a plug-in's)")
    p.add_argument("--inject-fault", action="append", default=[], metavar="ARM:FAULT@SECONDS", type=_parse_fault,
                   help="fake driver: make ARM fail with FAULT SECONDS after the arms first move (faults: "
                        "disconnect, protective_stop, emergency_stop, program_stopped, frozen, slow, die)")
    p.add_argument("--record", metavar="VIDEO", type=output_file(),
                   help="record the camera view with centerlines to a video file")
    p.add_argument("--quiet", action="store_true", help="no status and no summary table (exit code only)")
    from rodservo.viz import add_view_arguments

    add_view_arguments(p)


class FaultSpec(NamedTuple):
    """One ``--inject-fault ARM:FAULT@SECONDS``."""

    arm: str
    fault: str
    at: float


def _parse_fault(item: str) -> FaultSpec:
    """``ARM:FAULT@SECONDS`` → FaultSpec; the fault must be one of `rodservo.drivers.fake.FAULTS` and
    SECONDS finite and >= 0 (argparse type: a bad one is refused in one line, exit 2). Whether
    ARM names an arm of the config is checked once the config is loaded (`_parse_faults`,
    `load_with_overrides`)."""
    import argparse

    from rodservo.drivers.fake import FAULTS

    arm, sep1, rest = item.partition(":")
    fault, sep2, at_text = rest.partition("@")
    if not (sep1 and sep2 and arm and fault):
        raise argparse.ArgumentTypeError(f"{shown(item)} is not allowed; expected ARM:FAULT@SECONDS")
    if fault not in FAULTS:
        raise argparse.ArgumentTypeError(f"{shown(item)}: unknown fault {shown(fault)}; allowed: {', '.join(FAULTS)}")
    try:
        at = float(at_text)
    except ValueError:
        at = math.nan
    if not math.isfinite(at) or at < 0:
        raise argparse.ArgumentTypeError(f"{shown(item)}: {shown(at_text)} is not allowed; expected a finite number "
                                         f"of seconds >= 0")
    return FaultSpec(arm, fault, at)


def _parse_faults(items, arm_names=None) -> list[FaultSpec]:
    """The --inject-fault items (strings or FaultSpecs) checked: known faults, finite times and,
    given `arm_names`, known arms; ConfigError (one line) otherwise."""
    import argparse

    out = []
    for item in items:
        try:
            spec = item if isinstance(item, FaultSpec) else _parse_fault(item)
        except argparse.ArgumentTypeError as exc:
            raise ConfigError(f"--inject-fault: {exc}") from None
        if arm_names is not None and spec.arm not in arm_names:
            raise ConfigError(f"--inject-fault: no arm named {shown(spec.arm)}; arms: {', '.join(arm_names)}")
        out.append(spec)
    return out


def print_summary(summary: dict, stream=None) -> None:
    from rodservo.loop import stop_text

    stream = stream or sys.stderr
    cc = summary.get("cycle_compute_s", {})

    def ms(x):
        return "-" if x is None else f"{1000 * x:.2f} ms"

    def _num(x):
        return "-" if x is None else f"{x:.3g}"

    t3 = summary.get("final_t3_px")
    lines = [
        f"outcome        {summary['outcome']}: {summary['reason']}",
        f"estimator      {summary.get('estimator')}   cycles {summary['cycles']}   duration "
        f"{summary['duration_s']:.2f} s"
        + (f"   servo {summary['servo_time_s']:.2f} s" if summary.get("servo_time_s") is not None else ""),
        f"final T3       {'-' if t3 is None else f'{t3:.2f} px'} (mean per point)   "
        f"final |e| {_num(summary.get('final_e_norm'))}",
        f"cycle compute  p50 {ms(cc.get('p50'))}  p99 {ms(cc.get('p99'))}  max {ms(cc.get('max'))}   "
        f"overruns {summary['overruns']}",
        f"jacobian       updates {summary['jacobian_updates']}  skipped {summary['jacobian_skipped']}  "
        f"cond {_num(summary['jacobian_condition'])}",
        f"robots stopped {stop_text(summary)}",
    ]
    if summary.get("j0_why"):  # what J_0 was, and why no prior gave it (what to collect where the data is why)
        lines.insert(5, f"J0             {summary.get('j0') or 'none'}: {summary['j0_why']}")
    print("\n".join(lines), file=stream, flush=True)


def check_output_paths(args) -> tuple[Path, Path | None, Path | None]:
    """(run log, summary JSON, video) paths, each checked writable before anything moves: a bad
    one is one line and exit 2. The run log's folder is made here."""
    from rodservo.errors import InputError

    def why(exc: OSError) -> str:
        return (exc.strerror or exc.__class__.__name__).lower()

    found: list[Path | None] = []
    for flag, value in (("--summary-json", args.summary_json), ("--record", args.record)):
        if not value:
            found.append(None)
            continue
        path = Path(value)
        if path.is_dir():
            raise InputError(f"{flag} {path}: is a folder; give a file name")
        if flag == "--summary-json" and path.exists() and not getattr(args, "overwrite_summary", False):
            raise InputError(f"{flag} {path}: already exists (another run's summary?); give another name, remove "
                             f"it, or add --overwrite-summary")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            probe = path.parent / f".rodservo-probe-{os.getpid()}"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as exc:
            raise InputError(f"{flag} {path}: cannot write there ({why(exc)})") from None
        found.append(path)
    base = Path(args.log_dir)  # the run folder last: a refused path leaves no empty run folder behind
    stamp = time.strftime("%Y%m%d-%H%M%S")
    run_dir, n = base / stamp, 1
    try:
        while run_dir.exists():
            run_dir, n = base / f"{stamp}-{n}", n + 1
        run_dir.mkdir(parents=True)
    except OSError as exc:
        raise InputError(f"--log-dir {base}: cannot make a run folder there ({why(exc)})") from None
    return run_dir / "run.jsonl", found[0], found[1]


class _Cleanup:
    """Clean-up steps run in order, each guarded: a failing step never skips the next."""

    def __init__(self) -> None:
        self.steps: list[tuple[str, Callable[[], object]]] = []
        self.failures: list[str] = []

    def add(self, name: str, fn: Callable[[], object]) -> None:
        self.steps.append((name, fn))

    def run(self) -> None:
        for name, fn in self.steps:
            try:
                fn()
            except Exception as exc:  # noqa: BLE001 - report, and go on to the next step
                self.failures.append(f"{name}: {exc.__class__.__name__}: {exc}")


def connect_devices(robot, camera, stop, *, starting=None, arms: str = "", camera_name: str = "") -> None:
    """The arms, then the camera, a stop request checked after each (`Interrupted`); a connect that
    waits for a controller gives up on a signal. `starting(text)`: told each step (the status display)."""
    say = starting or (lambda text: None)
    robot.abort = lambda: stop.requested
    say(f"connecting the arms ({arms})" if arms else "connecting the arms")
    robot.connect()
    stop.check()
    say(f"opening the camera ({camera_name})" if camera_name else "opening the camera")
    camera.connect()
    stop.check()


def run(args) -> int:
    from rodservo.clock import RealClock, SimClock
    from rodservo.loop import StopRequest, install_signal_handlers

    cfg = load_with_overrides(args)
    cfg.check_files()  # a model or target file that is not there: its key and the path tried
    if args.estimator:
        cfg.estimator.kind = args.estimator
    faults = _parse_faults(args.inject_fault, [a.name for a in cfg.robot.arms])
    if faults and cfg.robot.driver != "fake":
        raise ConfigError("--inject-fault: only the fake driver can be told to fail")
    from rodservo.drivers.registry import robot_simulated

    if args.sim_time and not robot_simulated(cfg):
        raise ConfigError(f"--sim-time: robot.driver {cfg.robot.driver!r} does not simulate its arms (real and fake "
                          f"arms run in real time); a simulated clock needs a simulator (sim, mujoco, a plug-in that "
                          f"declares simulated = True)")
    max_seconds = cfg.loop.max_seconds  # --max-seconds is put there (checked against caps.run_time_s)
    clock = SimClock() if args.sim_time else RealClock()
    stop = StopRequest()
    from rodservo import signals

    with install_signal_handlers(stop, signals.pending()):  # from here a signal ends the run through the clean-up
        log_path, summary_path, video_path = check_output_paths(args)
        return _run(args, cfg, clock, max_seconds, faults, stop, log_path, summary_path, video_path)


def _run(args, cfg, clock, max_seconds, faults, stop, log_path, summary_path, video_path) -> int:
    """One run with one guarded exit: every way out stops the arms (when they were connected),
    disconnects, stops the status display and closes the recorder and the run log, in that order,
    each step guarded; the run's end is one line on stderr and an exit code."""
    import traceback

    from rodservo.config import to_mapping
    from rodservo.config.schema import overrides_in_force
    from rodservo.errors import InputError
    from rodservo.loop import EXIT_FAULT, Interrupted, RunResult
    from rodservo.runlog import RunLog, RunLogError
    from rodservo.session import build_session
    from rodservo.status import LiveStatus, NullStatus, PlainStatus, StatusBoard

    overrides = overrides_in_force(cfg)  # safety caps raised above their defaults: in the header and the status
    log = RunLog(log_path)
    cleanup = _Cleanup()
    result, usage_error, session, connected = None, None, None, False
    board = StatusBoard(notes=[f"CAP RAISED: {o}" for o in overrides])
    status = NullStatus() if args.quiet else (PlainStatus(board) if args.no_status or not sys.stderr.isatty()
                                              else LiveStatus(board))
    try:
        try:
            log.write("header", config=to_mapping(cfg), argv=sys.argv[1:],
                      version=__import__("rodservo").__version__, max_seconds=max_seconds,
                      overrides=overrides)
        except RunLogError as exc:  # a full or read-only disk before anything moves: bad input
            raise InputError(f"--log-dir: {exc}") from None
        stop.check()
        board.starting(f"loading the feature model and the image pipeline ({cfg.features.kind} p = {cfg.features.p})")
        status.start()  # the start-up steps on screen from here, not a blank one
        session = build_session(cfg, clock, render=bool(video_path))
        if getattr(args, "features_note", ""):  # the model file's kind / p replaced the config's
            print(f"rodservo: {args.features_note}", file=sys.stderr)
            log.event("features", reason=args.features_note)
        stop.check()
        if faults:
            from rodservo.drivers.fake import FakeRobotDriver

            assert isinstance(session.robot, FakeRobotDriver)  # --inject-fault is refused up front on other drivers
            for arm, fault, at in faults:
                session.robot.inject(arm, fault, at=at, after_motion=True)  # (a loaded PC starts the loop late)
        recorder = None
        if video_path:
            from rodservo.recorder import VideoRecorder

            recorder = VideoRecorder(str(video_path), cfg)
        from rodservo.loop import raise_priority

        priority = raise_priority(cfg.loop.nice, clock)  # before the driver starts its workers: they inherit it
        if priority:
            log.event("priority", reason=priority)
        board.notes += [priority] if priority else []
        from rodservo.viz import sink_from_args

        viewer = sink_from_args(args, cfg, name=log_path.parent.name)  # --view / --view-save (off the control thread)
        loop = session.loop(sinks=[log, board] + [x for x in (recorder, viewer) if x is not None], stop=stop)
        robot, camera = session.robot, session.camera
        cleanup.add("stop the arms", lambda: robot.stop(timeout=cfg.robot.stop_timeout_s) if connected else None)
        cleanup.add("disconnect the arms", robot.disconnect)
        cleanup.add("close the camera", camera.disconnect)
        cleanup.add("status display", status.stop)
        if recorder:
            cleanup.add("video", recorder.close)
        if viewer is not None:
            cleanup.add("viewer", viewer.close)
        connected = True  # from the first connect attempt on, the arms are stopped on the way out
        connect_devices(robot, camera, stop, starting=board.starting,
                        arms=f"{cfg.robot.driver}: {', '.join(a.name for a in cfg.robot.arms)}",
                        camera_name=cfg.camera.driver)
        board.starting("first cycle")
        result = loop.run(max_seconds)
    except Interrupted as exc:
        result = RunResult("interrupted", str(exc), EXIT_FAULT)
    except ConfigError as exc:  # bad input found while building (a target file, a model): nothing moved
        usage_error = exc
        result = RunResult("usage", str(exc), exc.exit_code)
    except RodservoError as exc:
        result = RunResult("interrupted", stop.reason, EXIT_FAULT) if stop.requested else \
            RunResult("fault", str(exc), EXIT_FAULT)
    except Exception as exc:  # noqa: BLE001 - one line on stderr, the traceback in the run log
        result = RunResult("fault", f"internal error: {exc.__class__.__name__}: {exc}", EXIT_FAULT)
        try:
            log.event("exception", traceback=traceback.format_exc())
        except RodservoError:
            pass
    finally:
        cleanup.run()
        status.stop()  # (also when the run ended before its clean-up steps were listed; safe twice)
        if result is not None and not result.summary:  # the loop never ran: a summary of what happened
            result.summary = {"outcome": result.outcome, "reason": result.reason, "converged": False, "cycles": 0,
                              "stop_confirmed": None if not connected else not cleanup.failures}
            try:
                log.write("summary", **result.summary)
            except RodservoError:
                pass
        log.close()
    if usage_error is not None:
        if not connected:  # refused before the arms were even connected: no run folder left behind
            _remove_refused_run(log_path)
        from rodservo.drivers.base import StartRefused

        if isinstance(usage_error, StartRefused):  # the line ends with the exact command that brings the arms back
            from rodservo.commands.common import same_config_command

            raise usage_error.with_home_command(same_config_command("home", args)) from None
        raise usage_error
    summary = dict(result.summary, run_log=str(log_path))
    if cleanup.failures:
        summary["cleanup_failures"] = cleanup.failures
    if summary_path is not None:
        try:
            summary_path.write_text(json.dumps(summary, indent=2, default=float))
        except OSError as exc:
            print(f"rodservo: --summary-json {summary_path}: cannot write ({(exc.strerror or '').lower()})",
                  file=sys.stderr)
            return EXIT_FAULT
    if not args.quiet and "cycle_compute_s" in summary:
        print_summary(summary)
        print(f"run log        {log_path}", file=sys.stderr)
    if not args.quiet:  # the next command; a stop's reason stays the last line
        print(next_after_run(args, cfg, result, log_path), file=sys.stderr)
    if result.exit_code == 1:
        advice = overrun_advice(result.reason, cfg)
        if advice:
            print(f"rodservo: {advice}", file=sys.stderr)
        extra = f" (clean-up: {'; '.join(cleanup.failures)})" if cleanup.failures else ""
        print(f"rodservo: stopped: {result.reason}{extra}", file=sys.stderr)
    return result.exit_code


def _remove_refused_run(log_path: Path) -> None:
    """A run refused as bad input (exit 2) recorded nothing: its run log and folder go."""
    try:
        log_path.unlink(missing_ok=True)
        log_path.parent.rmdir()
    except OSError:
        pass


def next_after_run(args, cfg, result, log_path: Path) -> str:
    """The next command to run after this run (README: each command prints it), with the options that chose
    this run's config and devices (--config, --driver, --camera, --arm-host, --set)."""
    from rodservo.commands.common import same_config_command
    from rodservo.streams import shell_word

    plot = f"rodservo plot {shell_word(log_path)} --out {shell_word(log_path.parent / 'plots')}"
    if result.exit_code == 0:
        return f"next: {plot}   (figures of this run; 'rodservo view {shell_word(log_path)}' replays it in the viewer)"
    if result.exit_code == 3:
        return f"next: {plot}   (where it stalled), or run again with a longer --max-seconds"
    reason = result.reason or ""
    if "never seen" in reason or "training data" in reason:  # the model does not cover it
        collect = same_config_command("collect", args, "--samples", "N", "--out", "DATA", "--resume",
                                      drop_keys=("features.model",))
        return (f"next: {collect}   (more data around this shape, into the model's data folder), then "
                f"'rodservo train' again; or choose another target")
    if cfg.robot.driver in ("ur5", "fake"):
        return (f"next: {same_config_command('check', args)}   (the arms' health and poses, moves nothing), then run "
                f"again")
    return f"next: {plot}   (what happened before the stop), then run again"
