"""The driver table: each driver's name and where its class lives ("module:Class"), and the
config blocks (``robot.<name>`` / ``camera.<name>``) those classes carry as ``config_cls``.

This is the part of `rodservo.drivers.registry` that the config schema needs, kept apart so
that the schema names no driver module: it imports nothing of rodservo but the errors. A
driver's module (and with it its SDK) is imported by `importlib` when a config section asks
for its block or the driver is built, never at import time; a test adds a driver
with `register_robot_driver` / `register_camera_driver` (a class or "module:Class").

Plug-ins: an installed package adds drivers through Python entry points, found at start-up
(the first time a table is read) without importing the package:

    [project.entry-points."rodservo.robot_drivers"]
    franka = "rodservo_franka:FrankaDriver"
    [project.entry-points."rodservo.cameras"]
    realsense = "rodservo_realsense:RealSenseCamera"

The entry point's name is the driver's name (``robot.driver: franka``, ``--driver franka``);
its value says where the class lives, imported only when a config asks for that driver. A
plug-in cannot replace a built-in driver (`plugin_problems` says which were left out, and
why); a plug-in that cannot be imported is one line naming the package, when it is chosen.
`examples/rodservo-plugin-example` is a worked example.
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
    "mujoco": "rodservo.drivers.mujoco:MujocoRobotDriver",  # the `mujoco` extra: pip install -e '.[mujoco]'
}

CAMERA_DRIVERS: dict[str, object] = {
    "sim": "rodservo.drivers.camera_sim:SimCamera",
    "opencv": "rodservo.drivers.camera_opencv:OpenCVCamera",
    "replay": "rodservo.drivers.camera_replay:ReplayCamera",
}
_BUILTIN_ROBOT, _BUILTIN_CAMERA = tuple(ROBOT_DRIVERS), tuple(CAMERA_DRIVERS)

ENTRY_POINT_GROUPS = {"robot": "rodservo.robot_drivers", "camera": "rodservo.cameras"}

_loaded: dict[str, type] = {}
PLUGINS: dict[tuple[str, str], str] = {}  # (kind, name) → the distribution that adds it ("package version")
plugin_problems: list[str] = []  # entry points left out (a name taken by a built-in, a malformed value)
_plugins_found = False


def find_plugins(force: bool = False) -> None:
    """Add the drivers of the installed plug-ins (module docstring) to the tables, once (`force`:
    look again, e.g. after a test installed one). Reads package metadata only; imports nothing."""
    global _plugins_found
    if _plugins_found and not force:
        return
    _plugins_found = True
    from importlib.metadata import entry_points

    builtin = {"robot": set(_BUILTIN_ROBOT), "camera": set(_BUILTIN_CAMERA)}
    for kind, group in ENTRY_POINT_GROUPS.items():
        table = ROBOT_DRIVERS if kind == "robot" else CAMERA_DRIVERS
        try:
            found = entry_points(group=group)
        except Exception as exc:  # noqa: BLE001 - broken metadata of some package: say so, carry on
            plugin_problems.append(f"{group}: cannot read the installed packages' entry points ({exc})")
            continue
        for ep in found:
            dist = getattr(ep, "dist", None)
            origin = f"{dist.metadata['Name']} {dist.version}" if dist is not None else "a plug-in"
            if ep.name in builtin[kind]:
                plugin_problems.append(f"{group}: {ep.name!r} from {origin} left out: a built-in driver has that name")
                continue
            if ":" not in ep.value:
                plugin_problems.append(f"{group}: {ep.name!r} from {origin} left out: {ep.value!r} is not "
                                       f"'module:Class'")
                continue
            table[ep.name] = ep.value
            PLUGINS[(kind, ep.name)] = origin


def _load(spec, kind: str = "", name: str = "") -> Any:  # a driver class (its class attributes are read)
    if not isinstance(spec, str):
        return spec
    if spec not in _loaded:
        module, _, attr = spec.partition(":")
        try:
            _loaded[spec] = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as exc:
            origin = PLUGINS.get((kind, name))
            if origin is None:
                raise
            raise ConfigError(f"{kind}.driver: {name!r} (the plug-in {origin}) cannot be loaded from {spec!r}: "
                              f"{exc.__class__.__name__}: {exc}") from None
    return _loaded[spec]


def register_robot_driver(name: str, spec) -> None:
    """Add a robot driver: `spec` is a class or "module:Class"."""
    ROBOT_DRIVERS[name] = spec


def register_camera_driver(name: str, spec) -> None:
    """Add a camera driver: `spec` is a class or "module:Class"."""
    CAMERA_DRIVERS[name] = spec


def robot_driver_names() -> tuple[str, ...]:
    find_plugins()
    return tuple(ROBOT_DRIVERS)


def camera_driver_names() -> tuple[str, ...]:
    find_plugins()
    return tuple(CAMERA_DRIVERS)


def robot_driver_class(name: str) -> Any:  # a RobotDriver subclass, loaded by name (rodservo.drivers.base)
    find_plugins()
    if name not in ROBOT_DRIVERS:
        raise ConfigError(f"robot.driver: {name!r} is not allowed; expected one of "
                          + ", ".join(repr(n) for n in ROBOT_DRIVERS))
    return _load(ROBOT_DRIVERS[name], "robot", name)


def camera_driver_class(name: str) -> Any:  # a Camera subclass, loaded by name (rodservo.drivers.base)
    find_plugins()
    if name not in CAMERA_DRIVERS:
        raise ConfigError(f"camera.driver: {name!r} is not allowed; expected one of "
                          + ", ".join(repr(n) for n in CAMERA_DRIVERS))
    return _load(CAMERA_DRIVERS[name], "camera", name)


def _config_blocks(table: dict, kind: str) -> dict[str, type]:
    """The config blocks of the drivers whose module imports here: a plug-in that cannot be loaded
    has no block (choosing it is the one-line error of `robot_driver_class`), an extra whose package
    is not installed (mujoco) neither: its block lives beside its module, which imports no SDK."""
    blocks = {}
    for name, spec in table.items():
        try:
            cls = _load(spec, kind, name).config_cls
        except ConfigError:
            continue
        if cls is not None:
            blocks[name] = cls
    return blocks


def robot_config_blocks() -> dict[str, type]:
    """{driver name: its config dataclass} for the `robot` section."""
    find_plugins()
    return _config_blocks(ROBOT_DRIVERS, "robot")


def camera_config_blocks() -> dict[str, type]:
    """{driver name: its config dataclass} for the `camera` section."""
    find_plugins()
    return _config_blocks(CAMERA_DRIVERS, "camera")


def drivers_help() -> str:
    """The drivers, one line per kind, plug-ins named with their package (`rodservo --help`)."""
    find_plugins()

    def names(kind: str, table: dict) -> str:
        return ", ".join(f"{n} (plug-in: {PLUGINS[(kind, n)]})" if (kind, n) in PLUGINS else n for n in table)

    lines = [f"robot drivers: {names('robot', ROBOT_DRIVERS)}", f"cameras: {names('camera', CAMERA_DRIVERS)}"]
    lines += [f"plug-in left out: {p}" for p in plugin_problems]
    return "\n".join(lines)
