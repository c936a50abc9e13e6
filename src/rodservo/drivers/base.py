"""Device interfaces: robot drivers and cameras.

The loop talks to hardware only through these two small interfaces (connect / read / send /
stop / disconnect, and connect / read_latest / disconnect). Every implementation — `sim`
(in-process), `fake` (hardware stand-in for HIL tests), `ur5` (RTDE), `opencv`, `replay` —
follows the same contract:

* ``RobotDriver.send(command)`` takes the stacked per-arm velocity command
  ``[vx, vy, wz]`` for each arm (base frame, m/s and rad/s, shape ``(3 * n_arms,)``) and
  returns the command that was actually sent. Just before sending, every driver re-checks the
  command with the one limit verdict (`rodservo.controller.control.limits.command_verdict`, at
  its own `limits`, the same look-ahead as the central limiter's): a refused command is replaced
  by zero, ``refusals`` counts up and ``last_refusal`` says why (the loop stops at once with that
  reason). It never blocks longer than its configured bound.
* ``RobotDriver.stop(timeout)`` commands zero velocity to every arm and returns within
  ``timeout`` seconds whatever the hardware does; it returns True when every arm confirmed.
* ``RobotDriver.read()`` returns a `RobotState`: per arm its pose ``(x, y, theta)`` in the
  arm's base frame, the controller timestamp of that state and a health verdict.
* ``Camera.read_latest()`` returns the newest `Frame` (or None when there is none yet),
  stamped with its capture time on the loop's clock.

Lifecycle (as in ros2_control): unconfigured → ``connect()`` → inactive (connected, idle,
readable) → the loop sends commands (active) → ``stop()`` → ``disconnect()``.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from rodservo.config.fields import numbers
from rodservo.controller.control.limits import DRIVER_TOLERANCE, Limits, command_verdict
from rodservo.errors import ConfigError

AXES_PER_ARM = 3  # vx [m/s], vy [m/s], wz [rad/s]; pose is x [m], y [m], theta [rad]
START_TOLERANCE = (0.01, 0.05)  # "near start_pose": within 10 mm (x, y) and 0.05 rad (theta)
STILL_SPEED = (1e-4, 1e-3)  # an arm counts as stopped below 0.1 mm/s and 1 mrad/s (its measured TCP speed)


@dataclass(frozen=True)
class ArmState:
    """One arm's state as read back from its controller."""

    name: str
    pose: np.ndarray  # (3,) x [m], y [m], theta [rad] in the arm's base frame
    timestamp: float  # the controller's own time stamp of this state [s]
    connected: bool = True
    healthy: bool = True
    reason: str = ""  # why not healthy (protective stop, program stopped, stale state, ...)


@dataclass(frozen=True)
class RobotState:
    """All arms' states from one ``read()``; ``t_read`` is the host clock time of the read."""

    arms: tuple[ArmState, ...]
    t_read: float

    @property
    def pose_vector(self) -> np.ndarray:
        """The stacked poses r = [x1, y1, θ1, x2, y2, θ2, ...] (the paper's r_k)."""
        return np.concatenate([a.pose for a in self.arms]).astype(float)

    @property
    def healthy(self) -> bool:
        return all(a.connected and a.healthy for a in self.arms)

    @property
    def fault_reason(self) -> str:
        for a in self.arms:
            if not a.connected:
                return f"arm '{a.name}': {a.reason or 'connection lost'}"
            if not a.healthy:
                return f"arm '{a.name}': {a.reason or 'unhealthy'}"
        return ""


class RobotDriver(ABC):
    """A set of arms commanded by stacked velocity vectors (see module docstring).

    A driver class also declares, for the registry (drivers/registry.py): ``name``,
    ``config_cls`` (its config block's dataclass, or None), ``real_time_only`` and the
    constructor ``from_config(cfg, clock)``; and what it is, which every check asks (never
    its name):

    * ``simulated``: its arms are simulated in step with the loop's clock, which may then be a
      simulated one (`run --sim-time`, `home` and `collect` as fast as the CPU allows);
    * ``ground_truth``: it knows where its arms and the rod truly are: a ``scene``
      (`rodservo.drivers.scene.RodScene`) or `true_pose_vector` (`TruePoseSource`) that the
      simulated camera draws, whatever the driver reports."""

    name: str = ""
    config_cls: type | None = None
    real_time_only: bool = False
    simulated: bool = False
    ground_truth: bool = False
    arm_names: tuple[str, ...] = ()
    limits: Limits | None = None  # what `send` re-checks with (set by `limits_from_config`)
    tolerance = DRIVER_TOLERANCE
    refusals: int = 0
    last_refusal: str | None = None
    abort = None  # set by the caller: a callable; a connect that waits gives up when it returns True
    # Drivers of arms that may be anywhere when they connect (real ones, the HIL stand-in) set
    # `checks_start_envelope`; their connect() sets `start_envelope_pending`, and the loop checks the
    # start envelope (`start_envelope`) before its first motion command after each connect.
    checks_start_envelope: bool = False
    start_envelope_pending: bool = False
    # After a stop nothing but zero reaches the arms until a new run starts: the loop sets `halted` once it
    # has stopped the arms (a driver's own `stop` may set it too) and clears it when a run begins; `gate`
    # then passes only zero.
    halted: bool = False

    @classmethod
    def from_config(cls, cfg, clock) -> RobotDriver:
        """The driver for a whole `Config` on the loop's clock (nothing connected yet); a
        registered driver must define it."""
        raise NotImplementedError(f"{cls.__name__} cannot be built from a config")

    @classmethod
    def command_horizon_s(cls, cfg) -> float:
        """How long one command can stay in force on this driver's arms [s] (0: until the next cycle)."""
        return 0.0

    @classmethod
    def limits_from_config(cls, cfg) -> Limits:
        """The limits this driver re-checks with, and the loop's limiter applies: the config's
        saturation, boxes and gripper distance, looking ahead max(2 cycles, the command horizon)."""
        return Limits.from_config(cfg, max(2.0 / cfg.loop.rate_hz, float(cls.command_horizon_s(cfg))))

    def check_command(self, command: np.ndarray, pose: np.ndarray) -> str:
        """'' when `command` may be sent at `pose`; else why not (the one limit verdict)."""
        if self.limits is None:
            cmd = np.asarray(command, dtype=float).reshape(-1)
            return "" if cmd.shape == (self.n_axes,) and np.all(np.isfinite(cmd)) else "malformed command"
        return command_verdict(self.limits, command, pose, self.tolerance)

    def gate(self, command, pose: np.ndarray, refusal: str = "") -> np.ndarray:
        """The command to send: `command` when the verdict (and `refusal`, a driver's own
        reason, e.g. an unhealthy arm) allows it, else zero with the refusal recorded; zero
        whatever the command while the driver is `halted` (after a stop)."""
        try:
            cmd = np.asarray(command, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            cmd = np.full(self.n_axes + 1, np.nan)
        reason = refusal or self.check_command(cmd, pose)
        if reason:
            self.refusals += 1
            self.last_refusal = reason
            return np.zeros(self.n_axes)
        if self.halted:
            return np.zeros(self.n_axes)
        return cmd.copy()

    @property
    def n_axes(self) -> int:
        return AXES_PER_ARM * len(self.arm_names)

    @abstractmethod
    def connect(self) -> None:
        """Connect to every arm and leave them idle (no motion). Raises DriverError."""

    @abstractmethod
    def read(self) -> RobotState:
        """The newest state of every arm. Never blocks longer than the driver's bound."""

    @abstractmethod
    def send(self, command: np.ndarray) -> np.ndarray:
        """Send a velocity command (3 per arm); return what was actually sent."""

    @abstractmethod
    def stop(self, timeout: float = 0.5) -> bool:
        """Command zero velocity to every arm; return within `timeout`; True when confirmed."""

    @abstractmethod
    def disconnect(self) -> None:
        """Release the connections (after `stop`). Safe to call more than once."""

    def arm_speeds(self) -> dict[str, tuple[float, float]] | None:
        """Each arm's measured TCP speed now: {arm: (linear [m/s], angular [rad/s])}, NaN where
        unknown (no fresh state); None when this driver cannot measure it. The loop verifies
        every stop with it (`STILL_SPEED`)."""
        return None

    def describe(self) -> dict:
        """Short facts for the status display and `rodservo check`."""
        return {"driver": type(self).__name__, "arms": list(self.arm_names)}


class StartRefused(ConfigError):
    """An arm is not where a run may start (outside its box, away from start_pose, the grippers
    too close or too far): refused before the first motion command. Exit code 2.

    The line ends with what to do: `rodservo home` brings arms that are only away from
    ``start_pose`` back there; arms outside a box, or grippers too close or too far, need the
    pendant first (`needs_pendant`). A command names its own `rodservo home` line
    (`with_home_command`: the config and overrides it was given)."""

    def __init__(self, problem: str, needs_pendant: bool = False, home_command: str = "rodservo home"):
        self.problem, self.needs_pendant, self.home_command = problem, bool(needs_pendant), home_command
        if self.needs_pendant:
            fix = (f"move the arms inside their workspace boxes, the gripper distance allowed, with the pendant, "
                   f"then: {home_command}")
        else:
            fix = f"bring the arms back to their start_pose with: {home_command}"
        super().__init__(f"{problem} (nothing moved); {fix}")

    def with_home_command(self, home_command: str) -> StartRefused:
        """The same refusal, ending with `home_command` (the exact command line to run)."""
        return StartRefused(self.problem, self.needs_pendant, home_command)


@dataclass(frozen=True)
class EnvelopeCheck:
    """One check of the start envelope, as `rodservo check` lists it."""

    what: str
    ok: bool
    detail: str


def start_envelope(cfg, state: RobotState, limits: Limits, near_start: bool = True) -> list[EnvelopeCheck]:
    """The start envelope of `state`, one check per line (the one function `rodservo check` and the
    loop's start both use): each arm's TCP inside its workspace box, near its ``start_pose``
    (`START_TOLERANCE`; not with `near_start` False: the way back there, `rodservo home`), and the
    distance between the two grippers inside ``robot.gripper_distance``."""
    out = []
    poses = []
    for arm, a in zip(cfg.robot.arms, state.arms, strict=False):
        label = f"arm '{arm.name}'"
        pose = np.asarray(a.pose, dtype=float)
        poses.append(pose)
        if pose.shape != (3,) or not np.all(np.isfinite(pose)):
            out.append(EnvelopeCheck(f"{label} pose", False, f"unknown (the controller reports {numbers(pose)})"))
            continue
        lo, hi = np.asarray(arm.workspace_min, float), np.asarray(arm.workspace_max, float)
        shown = f"x {pose[0]:.4f} m, y {pose[1]:.4f} m, theta {pose[2]:.4f} rad"
        outside = [ax for k, ax in enumerate(("x", "y", "theta")) if not lo[k] <= pose[k] <= hi[k]]
        out.append(EnvelopeCheck(f"{label} pose inside its workspace", not outside,
                                 f"{shown}: {', '.join(outside)} outside [{numbers(arm.workspace_min)}, "
                                 f"{numbers(arm.workspace_max)}]" if outside else shown))
        if not near_start:
            continue
        off = pose - np.asarray(arm.start_pose, float)
        dist = float(np.hypot(off[0], off[1]))
        near = dist <= START_TOLERANCE[0] and abs(off[2]) <= START_TOLERANCE[1]
        out.append(EnvelopeCheck(f"{label} distance from start_pose", near,
                                 f"{dist * 1000:.1f} mm, {off[2]:+.3f} rad" + (
                                     "" if near else f" (allowed {START_TOLERANCE[0] * 1000:g} mm, "
                                                     f"{START_TOLERANCE[1]:g} rad; start_pose "
                                                     f"{numbers(arm.start_pose)})")))
    d = limits.gripper_distance(np.concatenate(poses)) if all(np.all(np.isfinite(p)) for p in poses) else None
    if d is not None:
        dmin, dmax = cfg.robot.gripper_distance
        out.append(EnvelopeCheck("gripper distance", dmin <= d <= dmax,
                                 f"{d:.4f} m (allowed [{dmin:g}, {dmax:g}]; from base_pose, roughly measured)"))
    return out


def refuse_outside_envelope(cfg, state: RobotState, limits: Limits, near_start: bool = True) -> None:
    """StartRefused (one line: the first check that failed, and what to do) unless every arm is
    inside the start envelope (`start_envelope`; `near_start` False: the box and the gripper
    distance only)."""
    bad = [c for c in start_envelope(cfg, state, limits, near_start) if not c.ok]
    if bad:
        more = f" (and {len(bad) - 1} more: rodservo check lists them)" if len(bad) > 1 else ""
        pendant = any("distance from start_pose" not in c.what for c in bad)
        raise StartRefused(f"refusing to start: {bad[0].what}: {bad[0].detail}{more}", needs_pendant=pendant)


@runtime_checkable
class TruePoseSource(Protocol):
    """A robot driver that knows where its arms truly are (the simulators): the simulated camera
    renders the rod between these poses, whatever the driver reports (a frozen state, noise)."""

    def true_pose_vector(self) -> np.ndarray:
        """The stacked true poses now (3 per arm, base frames)."""


@dataclass(frozen=True)
class Frame:
    """One camera image with its capture time on the loop's clock."""

    image: np.ndarray | None  # H×W×3 BGR uint8; None from a simulated camera that does not render (a truth run)
    timestamp: float  # capture time [s], same clock as the loop
    index: int  # frame counter from the device (repeats mean a frozen camera)
    truth: np.ndarray | None = None  # (N, 2) true centerline in pixels (simulated cameras only)
    meta: dict = field(default_factory=dict)


class Camera(ABC):
    """A source of frames; ``read_latest`` hands out only the newest frame. Registry
    declarations as for `RobotDriver`, plus ``needs_pose_source`` (a camera that renders the
    simulated rod, a `rodservo.drivers.scene.RodScene`: ``from_config(cfg, clock, scene=, render=)``),
    and what it is, which every check asks (never its name):

    * ``simulated``: its images are rendered from a simulation like the packaged feature models'
      (``features.model: null`` may take a packaged model; a real camera needs one made of its rod);
    * ``ground_truth``: its frames carry the true centerline (``Frame.truth``: ``perception.source:
      truth`` and the audit of perception against the truth)."""

    name: str = ""
    config_cls: type | None = None
    needs_pose_source: bool = False
    simulated: bool = False
    ground_truth: bool = False
    width: int = 640
    height: int = 480

    @classmethod
    def from_config(cls, cfg, clock, **context) -> Camera:
        """The camera for a whole `Config` on the loop's clock (not opened yet); a registered
        camera must define it."""
        raise NotImplementedError(f"{cls.__name__} cannot be built from a config")

    @abstractmethod
    def connect(self) -> None:
        """Open the device. Raises DriverError when it cannot."""

    @abstractmethod
    def read_latest(self) -> Frame | None:
        """The newest frame, or None if none has arrived yet. Raises DriverError if lost."""

    @abstractmethod
    def disconnect(self) -> None:
        """Close the device. Safe to call more than once."""

    def cycle_done(self) -> None:  # noqa: B027 - a hook with a default that does nothing, not abstract
        """The loop has done this cycle's work (read → update → write) and will sleep until the next
        one: a camera that does work of its own in the background (the simulated camera's renderer)
        may start it now, off the loop's compute. Real cameras do nothing here."""
