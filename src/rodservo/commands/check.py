"""`rodservo check`: pre-flight. Connect to the arms and the camera, report, move nothing.

Checks, one line each (OK / FAIL / WARN), exit 0 when none failed, 1 otherwise (2: bad config):

* each arm connects within ``robot.ur5.connect_timeout_s`` (the control script starts);
* its state is healthy (connected, program running, no protective / emergency stop) and, over one
  second of states, plausible as the loop judges states (its controller time stamp advances at the
  host's rate and never steps back, the state is fresh, the pose does not jump);
* the start envelope, as a run checks it before its first motion (`rodservo.drivers.base.start_envelope`):
  each gripper inside its workspace box and near ``start_pose``, the distance between the two
  grippers inside ``robot.gripper_distance``;
* nobody else holds the arms: connecting takes each arm's ownership lock
  (`rodservo.drivers.ownership`), so a check while a run owns an arm is a FAIL naming that run's
  process, and nothing of the check reaches the controller;
* the camera opens and delivers a frame (unless ``--no-camera``).

No motion command is ever sent; the arms are left idle and the control scripts are stopped
on the way out.
"""
from __future__ import annotations

import json
import sys
import time

import numpy as np

from rodservo.commands.common import add_config_arguments, load_with_overrides, number, same_config_command
from rodservo.controller.control.state_check import RATE_BOUNDS
from rodservo.errors import RodservoError


def add_arguments(p):
    add_config_arguments(p)
    p.add_argument("--no-camera", action="store_true", help="check the arms only")
    p.add_argument("--camera-timeout", type=number(0, 600, low_open=True), default=3.0, metavar="S",
                   help="wait this long for the first camera frame [s]")
    p.add_argument("--json", action="store_true", help="print the results as one JSON object on stdout")


class _Report:
    def __init__(self, as_json: bool):
        self.rows: list[dict] = []
        self.as_json = as_json

    def add(self, status: str, what: str, detail: str = "") -> None:
        self.rows.append({"status": status, "check": what, "detail": detail})
        if not self.as_json:
            print(f"{status:<4} {what}" + (f": {detail}" if detail else ""), file=sys.stderr, flush=True)

    @property
    def failed(self) -> bool:
        return any(r["status"] == "FAIL" for r in self.rows)


def _check_robot(cfg, rep: _Report, clock) -> np.ndarray | None:
    from rodservo.drivers.registry import limits_for, make_robot

    rc = cfg.robot
    robot = make_robot(cfg, clock)
    if getattr(type(rc.blocks.get(rc.driver)), "connects_to_hosts", False):  # only the addresses it uses
        hosts = ", ".join(f"{a.name}={a.host}" for a in rc.arms)
    else:
        hosts = ", ".join(a.name for a in rc.arms)
    t0 = time.monotonic()
    try:
        robot.connect()
    except RodservoError as exc:
        rep.add("FAIL", f"connect {rc.driver} arms ({hosts})", str(exc))
        robot.disconnect()
        return None
    try:
        rep.add("OK", f"connect {rc.driver} arms ({hosts})", f"{time.monotonic() - t0:.2f} s")
        states, implausible = _sample_states(cfg, robot, clock)
        s1, s2 = states[0], states[-1]
        span = s2.t_read - s1.t_read
        poses = []
        for i, (arm, a1, a2) in enumerate(zip(rc.arms, s1.arms, s2.arms, strict=True)):
            label = f"arm '{arm.name}'"
            rate = (a2.timestamp - a1.timestamp) / span if span > 0 else float("nan")
            if not (a2.connected and a2.healthy):
                rep.add("FAIL", f"{label} state", a2.reason or "unhealthy")
            elif implausible[i]:
                rep.add("FAIL", f"{label} state", implausible[i])
            elif not a2.timestamp > a1.timestamp:
                rep.add("FAIL", f"{label} state", f"controller time stamp not advancing ({a2.timestamp})")
            elif not RATE_BOUNDS[0] <= rate <= RATE_BOUNDS[1]:
                rep.add("FAIL", f"{label} state", f"controller time stamp runs at {rate:.2f} x the host's clock "
                                                  f"({a2.timestamp - a1.timestamp:.3f} s in {span:.2f} s; allowed "
                                                  f"{RATE_BOUNDS[0]:g}-{RATE_BOUNDS[1]:g})")
            else:
                rep.add("OK", f"{label} state", f"healthy, time stamp advancing at {rate:.2f} x the host's clock "
                                                f"({a2.timestamp - a1.timestamp:.3f} s in {span:.2f} s), never back, "
                                                f"pose steady")
            poses.append(np.asarray(a2.pose, float))
        from rodservo.drivers.base import start_envelope

        # the start envelope, by the one function the loop refuses a start with (drivers/base.py)
        for c in start_envelope(cfg, s2, robot.limits if robot.limits is not None else limits_for(cfg)):
            rep.add("OK" if c.ok else "FAIL", c.what, c.detail)
        facts = robot.describe()
        rep.add("OK", "driver", ", ".join(f"{k}={v}" for k, v in facts.items() if k not in ("arms",)))
        return np.concatenate(poses) if poses else None
    finally:
        robot.disconnect()


SAMPLE_S = 1.0  # how long `check` watches the arms' states


def _sample_states(cfg, robot, clock) -> tuple[list, list[str]]:
    """The arms' states over `SAMPLE_S` at the loop's rate, and per arm the first verdict of the loop's
    check of measured states (`rodservo.controller.control.state_check`: a clock that steps or runs at
    another rate, a state too old, a pose that jumps; '' when plausible)."""
    from rodservo.controller.control.state_check import StateBounds, StateCheck

    check = StateCheck(StateBounds.from_config(cfg, robot.limits, getattr(robot, "tolerance", None)))
    verdicts = [""] * len(cfg.robot.arms)
    states = []
    t_end = clock.now() + SAMPLE_S
    while True:
        st = robot.read()
        states.append(st)
        if st.healthy:
            why = check.check(st)
            for i, arm in enumerate(cfg.robot.arms):
                if why.startswith(f"arm '{arm.name}': ") and not verdicts[i]:
                    verdicts[i] = why[len(f"arm '{arm.name}': "):]
                    check = StateCheck(check.bounds)  # judge the others from here on
        if clock.now() >= t_end:
            return states, verdicts
        time.sleep(1.0 / cfg.loop.rate_hz)


def _check_camera(cfg, rep: _Report, clock, poses, timeout: float) -> None:
    from rodservo.drivers.base import Frame
    from rodservo.drivers.registry import PoseTap, camera_driver_class, make_camera
    from rodservo.session import home_pose

    kind = cfg.camera.driver
    try:
        tap = None
        from rodservo.drivers.registry import robot_simulated

        if camera_driver_class(kind).needs_pose_source and robot_simulated(cfg):  # the simulator's own rod (MuJoCo)
            from rodservo.drivers.camera import open_camera

            cam = open_camera(cfg, clock)
        else:
            if camera_driver_class(kind).needs_pose_source:  # render the rod between the measured poses
                tap = PoseTap(poses if poses is not None and np.all(np.isfinite(poses)) else home_pose(cfg))
            cam = make_camera(cfg, clock, pose_source=tap)
    except RodservoError as exc:
        rep.add("FAIL", f"camera ({kind})", str(exc))
        return
    try:
        cam.connect()
        t0 = time.monotonic()
        frames: list[Frame] = []
        while time.monotonic() - t0 < timeout and len(frames) < 5:
            f = cam.read_latest()
            if f is not None and (not frames or f.index != frames[-1].index):
                frames.append(f)
            time.sleep(0.005)
        if not frames:
            rep.add("FAIL", f"camera ({kind})", f"no frame within {timeout:g} s")
            return
        if frames[0].image is None:  # a simulated camera with perception.source truth draws no image
            rep.add("OK", f"camera ({kind})", f"{len(frames)} frames without images (perception.source "
                                              f"{cfg.perception.source!r}: the simulated camera draws none)")
            return
        h, w = frames[0].image.shape[:2]
        detail = f"{w}x{h}, first frame after {frames[0].timestamp - t0:.2f} s" if frames[0].timestamp >= t0 \
            else f"{w}x{h}"
        if len(frames) > 1:
            dt = (frames[-1].timestamp - frames[0].timestamp) / (len(frames) - 1)
            if dt > 0:
                detail += f", ~{1 / dt:.0f} fps"
        ok = (w, h) == (cfg.camera.width, cfg.camera.height)
        rep.add("OK" if ok else "FAIL", f"camera ({kind})",
                detail + ("" if ok else f" (config says {cfg.camera.width}x{cfg.camera.height})"))
    except RodservoError as exc:
        rep.add("FAIL", f"camera ({kind})", str(exc))
    finally:
        cam.disconnect()


def run(args) -> int:
    from rodservo.clock import RealClock

    cfg = load_with_overrides(args)
    rep = _Report(args.json)
    clock = RealClock()
    poses = _check_robot(cfg, rep, clock)
    if args.no_camera:
        rep.add("SKIP", "camera", "--no-camera")
    else:
        _check_camera(cfg, rep, clock, poses, args.camera_timeout)
    if args.json:
        print(json.dumps({"ok": not rep.failed, "checks": rep.rows}, indent=2))
    else:
        print(("rodservo check: FAILED" if rep.failed else "rodservo check: all OK") + " (nothing was moved)",
              file=sys.stderr)
        if not rep.failed:
            snapshot = same_config_command("snapshot", args, "--tune", "--write", "--out", "tune.png")
            print(f"next: {snapshot}   (proposes the marker and rod settings from a few frames and writes them "
                  f"into the config; moves nothing)", file=sys.stderr)
    return 1 if rep.failed else 0
