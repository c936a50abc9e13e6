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
    a camera that draws the arms (the simulated one) sees them at their start poses."""
    from rodservo.config.schema import home_pose
    from rodservo.drivers.registry import PoseTap, camera_driver_class, make_camera

    cfg = dataclasses.replace(cfg, perception=dataclasses.replace(cfg.perception, source="image"))  # render images
    pose = PoseTap(home_pose(cfg)) if camera_driver_class(cfg.camera.driver).needs_pose_source else None
    return make_camera(cfg, clock, pose_source=pose)
