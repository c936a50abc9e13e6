"""The configured camera, opened outside a run: `rodservo snapshot` and `rodservo train --from-sim`
(the first frames) use it; a run's camera comes from the session with the arms."""
from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from rodservo.clock import Clock
    from rodservo.config.schema import Config
    from rodservo.drivers.base import Camera


def open_camera(cfg: Config, clock: Clock) -> Camera:
    """The configured camera, rendering images (a function so that tests and tools can point it elsewhere);
    a camera that draws the arms (the simulated one) sees them at their start poses: a simulator's own rod
    where the robot driver has one (`rodservo.drivers.registry.robot_scene`: MuJoCo), else the elastica."""
    from rodservo.config.schema import home_pose
    from rodservo.drivers.registry import PoseTap, camera_driver_class, make_camera

    cfg = dataclasses.replace(cfg, perception=dataclasses.replace(cfg.perception, source="image"))  # render images
    if not camera_driver_class(cfg.camera.driver).needs_pose_source:
        return make_camera(cfg, clock)
    from rodservo.drivers.registry import make_robot, robot_scene, robot_simulated

    scene = robot_scene(make_robot(cfg, clock)) if robot_simulated(cfg) else None  # a simulator's own rod (MuJoCo)
    if scene is not None:
        return make_camera(cfg, clock, scene=scene)
    return make_camera(cfg, clock, pose_source=PoseTap(home_pose(cfg)))
