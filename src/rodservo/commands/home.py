"""`rodservo home`: drive both arms back to their ``start_pose``, where `run` and `collect` start.

A run that converged leaves the arms at the target shape, outside the start envelope of the
next `run` (`rodservo.drivers.base.start_envelope`: within 10 mm / 0.05 rad of ``start_pose``).
`home` connects like `run` (each arm's ownership lock, `rodservo.drivers.ownership`), requires
only that each arm is inside its workspace box and the gripper distance is allowed (else exit 2
before any motion: move them with the pendant), then runs the `ReturnToStart` policy
(`rodservo.controller.control.homing`) in the one loop (`rodservo.loop.Loop`): every command is
limited centrally (saturation, workspace, gripper distance over the look-ahead, acceleration),
under the loop's safety net, within a time bound (`ReturnToStart.seconds_from`: from anywhere in
the boxes), and ends with the loop's verified stop. One summary line, then the next command.

Exit codes: 0 the arms are at their start_pose, 3 not there within the time bound, 1 fault or
interrupted (one-line reason), 2 bad usage or config, or refused before any motion.
"""
from __future__ import annotations

import sys

import numpy as np

from rodservo.commands.common import add_config_arguments, load_with_overrides, run_command, same_config_command

MIN_SPEED = 0.05  # 0.5 mm/s at the default saturation: the default boxes' time bound is then 8 minutes
HANDLES_SIGNALS = True  # a stop signal at any moment ends through the one clean-up (rodservo/signals.py)


def add_arguments(p) -> None:
    add_config_arguments(p)  # --config, --driver, --camera, --arm-host, --set
    p.add_argument("--speed", type=float, default=0.5,  # its range: run() (from MIN_SPEED to 1)
                   help=f"fraction of the arms' saturation speed (default 0.5; from {MIN_SPEED:g} to 1: slower "
                        f"would stretch the time bound past any wait)")


def _offsets(cfg, r: np.ndarray) -> str:
    """Each arm's distance from its start_pose: 'left 0.4 mm, +0.0010 rad; right ...'."""
    parts = []
    for i, arm in enumerate(cfg.robot.arms):
        off = np.asarray(r[3 * i:3 * i + 3], float) - np.asarray(arm.start_pose, float)
        parts.append(f"{arm.name} {np.hypot(off[0], off[1]) * 1000:.1f} mm, {off[2]:+.4f} rad")
    return "; ".join(parts)


def run(args) -> int:
    from rodservo import signals
    from rodservo.clock import RealClock, SimClock
    from rodservo.errors import InputError
    from rodservo.loop import StopRequest, install_signal_handlers

    if not MIN_SPEED <= args.speed <= 1:  # (nan fails too)
        raise InputError(f"--speed: {args.speed} is not allowed; expected a fraction from {MIN_SPEED:g} to 1")
    cfg = load_with_overrides(args)
    from rodservo.controller.control.homing import ReturnToStart
    from rodservo.drivers.registry import robot_simulated

    bound = ReturnToStart(cfg, args.speed).seconds_from()
    if bound > cfg.caps.run_time_s:  # a bound no one waits for is no bound
        raise InputError(f"--speed {args.speed:g}: the way back may take up to {bound:.0f} s, above "
                         f"caps.run_time_s ({cfg.caps.run_time_s:g} s); give a higher --speed")
    clock = SimClock() if robot_simulated(cfg) else RealClock()  # a simulator homes as fast as the CPU allows
    stop = StopRequest()
    with install_signal_handlers(stop, signals.pending()):  # from here a signal ends through the clean-up
        return _home(args, cfg, clock, stop)


def _home(args, cfg, clock, stop) -> int:
    """Connect, return to start_pose, stop, disconnect: one guarded exit (every way out stops the
    arms once they were connected, then disconnects, each step guarded)."""
    from rodservo.commands.run import _Cleanup, connect_devices
    from rodservo.controller.control.homing import ReturnToStart
    from rodservo.drivers.base import StartRefused
    from rodservo.drivers.registry import build_rig
    from rodservo.errors import RodservoError
    from rodservo.loop import EXIT_FAULT, Loop, raise_priority, stop_text
    from rodservo.session import make_extractor
    from rodservo.signals import Interrupted

    policy = ReturnToStart(cfg, args.speed)
    bound = policy.seconds_from()
    cleanup = _Cleanup()
    connected, result = False, None
    home_cmd = same_config_command("home", args)
    try:
        stop.check()
        rig = build_rig(cfg, clock)
        why = raise_priority(cfg.loop.nice, clock)  # before the driver's workers start: they inherit it
        if why:
            print(f"home: {why}", file=sys.stderr)
        extractor = make_extractor(cfg)
        robot, camera = rig.robot, rig.camera
        cleanup.add("stop the arms", lambda: robot.stop(timeout=cfg.robot.stop_timeout_s) if connected else None)
        cleanup.add("disconnect the arms", robot.disconnect)
        cleanup.add("close the camera", camera.disconnect)
        connected = True  # from the first connect attempt on, the arms are stopped on the way out
        connect_devices(robot, camera, stop)
        loop = Loop(cfg, robot, camera, policy, clock, extractor=extractor, pose_tap=rig.pose_tap, stop=stop)
        result = loop.run(max_seconds=bound)  # StartRefused (exit 2) outside a box, before any motion
        r = _where(robot)
    except StartRefused as exc:
        cleanup.run()
        raise exc.with_home_command(home_cmd) from None
    except Interrupted as exc:
        cleanup.run()
        print(f"rodservo: home: stopped: {exc}{_cleanup_text(cleanup)}", file=sys.stderr)
        return EXIT_FAULT
    except RodservoError as exc:
        cleanup.run()
        if exc.exit_code == 2 and not stop.requested:
            raise
        reason = stop.reason if stop.requested else str(exc)
        print(f"rodservo: home: stopped: {reason}{_cleanup_text(cleanup)}", file=sys.stderr)
        return EXIT_FAULT
    except BaseException:
        cleanup.run()
        raise
    cleanup.run()
    s = result.summary
    where = f" ({_offsets(cfg, r)} from start_pose)" if r is not None and r.size == 3 * len(cfg.robot.arms) else ""
    print(f"home: {result.outcome}: {result.reason}{where} in {s.get('duration_s', 0):.1f} s, "
          f"{s.get('cycles', 0)} cycles (bound {bound:.0f} s); robots stopped {stop_text(s)}"
          f"{_cleanup_text(cleanup)}", file=sys.stderr)
    if result.exit_code != 0:
        return result.exit_code  # 3: not back within the bound; 1: a fault or a signal (the arms are stopped)
    if cleanup.failures or s.get("stop_confirmed") is False:
        print("rodservo: home: the arms are at their start_pose, but the stop was not verified (see above)",
              file=sys.stderr)
        return EXIT_FAULT
    if stop.requested:  # a signal in the last moments (the verified stop, the disconnect): a stop all the same
        print(f"rodservo: home: {stop.reason} as the arms were stopped at their start_pose and disconnected",
              file=sys.stderr)
        return EXIT_FAULT
    print(f"next: {run_command(args)}", file=sys.stderr)
    return 0


def _where(robot):
    """The stacked measured poses after the stop (None when they cannot be read)."""
    try:
        state = robot.read()
        return np.asarray(state.pose_vector, float) if state.healthy else None
    except Exception:  # noqa: BLE001 - only for the summary line
        return None


def _cleanup_text(cleanup) -> str:
    return f" (clean-up: {'; '.join(cleanup.failures)})" if cleanup.failures else ""
