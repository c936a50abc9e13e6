"""Drivers by name: one line per driver, and the factories that build them from a config.

Each robot driver is a `RobotDriver` subclass and each camera a `Camera` subclass, in a file
of its own, with

* ``name`` — what ``robot.driver`` / ``camera.driver`` say to choose it;
* ``config_cls`` — the dataclass of its config block (``robot.<name>`` / ``camera.<name>``),
  defined beside it (None: no block);
* ``from_config(cfg, clock, **context)`` — the one constructor the factories call;
* ``real_time_only`` — True when it runs threads of its own in real time (no `SimClock`);
* ``simulated`` / ``ground_truth`` — what it is (`rodservo.drivers.base.RobotDriver`): every
  check asks these, never the driver's name.

A new driver is its file, its test and one line in the driver table,
`rodservo.config.driver_table` (or, from an installed package, an entry point in the groups
``rodservo.robot_drivers`` / ``rodservo.cameras``: a plug-in, found at start-up; a test may call
`register_robot_driver` / `register_camera_driver`); the config schema reads that table without
importing this module or any
driver. The modules are imported lazily, when a config section asks for its blocks or a driver
is built, so hardware SDKs (ur_rtde, a camera backend) are imported only by the driver that
needs them, only when it runs.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from rodservo.config.driver_table import (  # noqa: F401
    CAMERA_DRIVERS,
    ROBOT_DRIVERS,
    camera_config_blocks,
    camera_driver_class,
    camera_driver_names,
    register_camera_driver,
    register_robot_driver,
    robot_config_blocks,
    robot_driver_class,
    robot_driver_names,
)
from rodservo.errors import ConfigError

if TYPE_CHECKING:  # pragma: no cover
    from rodservo.clock import Clock
    from rodservo.config.schema import Config
    from rodservo.drivers.base import Camera, RobotDriver


def robot_simulated(cfg: Config) -> bool:
    """The configured robot driver's arms are simulated in step with the loop's clock (a simulated
    clock allowed: `RobotDriver.simulated`)."""
    return bool(getattr(robot_driver_class(cfg.robot.driver), "simulated", False))


def camera_simulated(cfg: Config) -> bool:
    """The configured camera renders a simulation like the packaged models' images (`Camera.simulated`)."""
    return bool(getattr(camera_driver_class(cfg.camera.driver), "simulated", False))


def camera_ground_truth(cfg: Config) -> bool:
    """The configured camera's frames carry the true centerline (`Camera.ground_truth`)."""
    return bool(getattr(camera_driver_class(cfg.camera.driver), "ground_truth", False))


def make_robot(cfg: Config, clock: Clock) -> RobotDriver:
    """The robot driver named by ``robot.driver``, built from the config."""
    cls = robot_driver_class(cfg.robot.driver)
    if clock.simulated and cls.real_time_only:
        raise ConfigError(f"robot.driver: {cfg.robot.driver!r} runs its own controller threads in real time; "
                          f"it cannot run on a simulated clock")
    return cls.from_config(cfg, clock)


def limits_for(cfg: Config):
    """The command limits of the configured robot driver (the central limiter's and the
    driver's own: the same `Limits`, the same look-ahead)."""
    return robot_driver_class(cfg.robot.driver).limits_from_config(cfg)


class PoseTap:
    """Remembers the newest measured poses: the sim camera's pose source when the robot driver
    cannot say where the arms truly are (real arms, the fake UR controllers)."""

    def __init__(self, initial: np.ndarray):
        self.pose = np.asarray(initial, dtype=float).copy()

    def update(self, pose: np.ndarray) -> None:
        self.pose = np.asarray(pose, dtype=float).copy()

    def __call__(self) -> np.ndarray:
        return self.pose


def make_camera(cfg: Config, clock: Clock, *, pose_source: Callable[[], np.ndarray] | None = None,
                render: bool = False, scene=None) -> Camera:
    """The camera named by ``camera.driver``. A camera that renders the simulated rod
    (``needs_pose_source``) draws `scene` (a `rodservo.sim.scene.RodScene`), or the elastica
    between the poses `pose_source` gives; it renders images when the perception uses them, or
    when `render` asks for them (a video of a truth run)."""
    cls = camera_driver_class(cfg.camera.driver)
    if cls.needs_pose_source:
        if scene is None and pose_source is None:
            raise ConfigError(f"camera.driver: {cfg.camera.driver!r} needs the grippers' poses "
                              f"(a simulated robot, or a pose source)")
        if scene is None:
            from rodservo.sim.scene import ElasticaScene

            scene = ElasticaScene(cfg, pose_source)
        return cls.from_config(cfg, clock, scene=scene, render=render)
    return cls.from_config(cfg, clock)


@dataclass
class Rig:
    """The devices of a run: the arms, the camera, and (HIL with the simulated camera) the
    `PoseTap` that the loop feeds with each measured state."""

    robot: RobotDriver
    camera: Camera
    pose_tap: PoseTap | None = None
    clock: Clock | None = None  # the clock both run on


def robot_scene(robot):
    """The scene a robot driver's simulator gives the simulated camera (`rodservo.sim.scene`): its
    ``scene`` attribute (a simulator with a rod of its own: MuJoCo, a lab's), else None."""
    from rodservo.sim.scene import RodScene

    scene = getattr(robot, "scene", None)
    return scene if isinstance(scene, RodScene) else None


def build_rig(cfg: Config, clock: Clock, *, render: bool = False) -> Rig:
    """Robot and camera from the config; nothing is connected yet. A camera that draws the
    simulated rod draws the driver's own scene where it has one (`robot_scene`: MuJoCo), else
    the elastica between the robot's true poses where the driver knows them (`TruePoseSource`:
    the `sim` driver), else between the measured ones (a `PoseTap`: real or fake arms)."""
    from rodservo.drivers.base import TruePoseSource

    robot = make_robot(cfg, clock)
    tap, pose_source, scene = None, None, None
    if camera_driver_class(cfg.camera.driver).needs_pose_source:
        scene = robot_scene(robot)
        if scene is None and isinstance(robot, TruePoseSource):
            pose_source = robot.true_pose_vector
        elif scene is None:
            tap = pose_source = PoseTap(np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float))
    camera = make_camera(cfg, clock, pose_source=pose_source, render=render, scene=scene)
    return Rig(robot, camera, tap, clock)
