"""The driver table: each driver's name and where its class lives ("module:Class"), and the
config blocks (``robot.<name>`` / ``camera.<name>``) those classes carry as ``config_cls``.

This is the part of `rodservo.drivers.registry` that the config schema needs, kept apart so
that the schema names no driver module: it imports nothing of rodservo but the errors. A
driver's module (and with it its SDK) is imported by `importlib` when a config section asks
for its block or the driver is built, never at import time; a test or a plug-in adds a driver
with `register_robot_driver` / `register_camera_driver` (a class or "module:Class").
"""
from __future__ import annotations

import importlib
from typing import Any

from rodservo.errors import ConfigError

ROBOT_DRIVERS: dict[str, object] = {
    "sim": "rodservo.drivers.sim:SimRobotDriver",
    "fake": "rodservo.drivers.fake:FakeRobotDriver",
    "ur5": "rodservo.drivers.ur5:UR5Driver",
    "replay": "rodservo.drivers.replay:ReplayRobotDriver",
}

CAMERA_DRIVERS: dict[str, object] = {
    "sim": "rodservo.drivers.camera_sim:SimCamera",
    "opencv": "rodservo.drivers.camera_opencv:OpenCVCamera",
    "replay": "rodservo.drivers.camera_replay:ReplayCamera",
}

_loaded: dict[str, type] = {}


def _load(spec) -> Any:  # a driver class (its class attributes are read)
    if not isinstance(spec, str):
        return spec
    if spec not in _loaded:
        module, _, name = spec.partition(":")
        _loaded[spec] = getattr(importlib.import_module(module), name)
    return _loaded[spec]


def register_robot_driver(name: str, spec) -> None:
    """Add a robot driver: `spec` is a class or "module:Class"."""
    ROBOT_DRIVERS[name] = spec


def register_camera_driver(name: str, spec) -> None:
    """Add a camera driver: `spec` is a class or "module:Class"."""
    CAMERA_DRIVERS[name] = spec


def robot_driver_names() -> tuple[str, ...]:
    return tuple(ROBOT_DRIVERS)


def camera_driver_names() -> tuple[str, ...]:
    return tuple(CAMERA_DRIVERS)


def robot_driver_class(name: str) -> Any:  # a RobotDriver subclass, loaded by name (rodservo.drivers.base)
    if name not in ROBOT_DRIVERS:
        raise ConfigError(f"robot.driver: {name!r} is not allowed; expected one of "
                          + ", ".join(repr(n) for n in ROBOT_DRIVERS))
    return _load(ROBOT_DRIVERS[name])


def camera_driver_class(name: str) -> Any:  # a Camera subclass, loaded by name (rodservo.drivers.base)
    if name not in CAMERA_DRIVERS:
        raise ConfigError(f"camera.driver: {name!r} is not allowed; expected one of "
                          + ", ".join(repr(n) for n in CAMERA_DRIVERS))
    return _load(CAMERA_DRIVERS[name])


def _config_blocks(table: dict) -> dict[str, type]:
    blocks = {}
    for name, spec in table.items():
        cls = _load(spec).config_cls
        if cls is not None:
            blocks[name] = cls
    return blocks


def robot_config_blocks() -> dict[str, type]:
    """{driver name: its config dataclass} for the `robot` section."""
    return _config_blocks(ROBOT_DRIVERS)


def camera_config_blocks() -> dict[str, type]:
    """{driver name: its config dataclass} for the `camera` section."""
    return _config_blocks(CAMERA_DRIVERS)
