"""Build drivers from a config. Hardware SDKs (ur_rtde, cv2 capture) are imported lazily."""
from __future__ import annotations

from typing import Callable

import numpy as np

from rodservo.clock import Clock
from rodservo.config.schema import Config
from rodservo.drivers.base import Camera, RobotDriver
from rodservo.errors import ConfigError


def make_robot(cfg: Config, clock: Clock, world=None) -> RobotDriver:
    """The robot driver named by `cfg.robot.driver`."""
    kind = cfg.robot.driver
    if kind == "sim":
        from rodservo.drivers.sim import SimRobotDriver

        return SimRobotDriver(cfg, clock)
    if kind == "fake":
        from rodservo.drivers.fake import FakeRobotDriver

        if clock.simulated:
            raise ConfigError("robot.driver: 'fake' runs its own controller threads in real time; "
                              "it cannot run on a simulated clock")
        return FakeRobotDriver(cfg, clock)
    if kind == "ur5":
        from rodservo.drivers.ur5 import UR5Driver

        return UR5Driver(cfg.robot, clock)
    raise ConfigError(f"robot.driver: {kind!r} is not allowed; expected one of 'sim', 'fake', 'ur5'")


class PoseTap:
    """Remembers the newest measured poses (the sim camera's pose source in HIL runs)."""

    def __init__(self, initial: np.ndarray):
        self.pose = np.asarray(initial, dtype=float).copy()

    def update(self, pose: np.ndarray) -> None:
        self.pose = np.asarray(pose, dtype=float).copy()

    def __call__(self) -> np.ndarray:
        return self.pose


def make_camera(cfg: Config, clock: Clock, world=None, pose_source: Callable[[], np.ndarray] | None = None,
                robot: RobotDriver | None = None, render: bool = False) -> Camera:
    """The camera named by `cfg.camera.driver`.

    For `sim`, the rod is rendered between the poses given by `pose_source`; when none is
    given it uses the robot driver's true poses (`sim`, `fake`) — for a real driver the
    caller passes a `PoseTap` fed with each measured state. The sim camera renders images
    when the perception uses them, or when `render` asks for them (a video of a truth run).
    """
    kind = cfg.camera.driver
    if kind == "sim":
        from rodservo.drivers.sim import SimCamera
        from rodservo.sim.world import SimWorld

        world = world or SimWorld(cfg)
        if pose_source is None:
            if robot is not None and hasattr(robot, "true_pose_vector"):
                pose_source = robot.true_pose_vector
            else:
                raise ConfigError("camera.driver: 'sim' needs the grippers' poses: a sim/fake robot or a pose source")
        return SimCamera(cfg, world, pose_source, clock, render=render or cfg.perception.source == "image")
    if kind == "opencv":
        from rodservo.drivers.camera_opencv import OpenCVCamera

        return OpenCVCamera(cfg.camera, clock)
    if kind == "replay":
        from rodservo.drivers.camera_replay import ReplayCamera

        return ReplayCamera(cfg.camera, clock)
    raise ConfigError(f"camera.driver: {kind!r} is not allowed; expected one of 'sim', 'opencv', 'replay'")
