"""Physical caps on the safety values, and the override keys (`caps.*`) that raise them.

The safety values of a config (how fast and how hard the grippers may move, how long the loop
may hold or act on an old frame, how long a run may last) are refused above a cap that a lab
can defend for the paper's set-up: an elastic rod of ~0.5 m held by two UR5 arms, a person
beside the table, the experiment's saturation 0.01 m/s, 0.01 m/s, 0.1 rad/s (paper V-D).

Each cap is a key of the ``caps`` section with a default (the cap in force) and a ceiling (the
largest value the key itself accepts), so a lab that truly needs more raises one cap, in the
config file, where the run log's header and the status display show it (`overrides_in_force`);
and no setting can switch a limit off: the override key is capped too.

=====================  ==========  ===========  =====================================================
cap                    default     ceiling      applies to
=====================  ==========  ===========  =====================================================
linear_speed           0.05 m/s    0.25 m/s     robot.arms[].saturation[0:2] (vx, vy)
angular_speed          0.5 rad/s   1.0 rad/s    robot.arms[].saturation[2] (wz)
linear_acceleration    0.5 m/s²    2.0 m/s²     robot.arms[].acceleration[0], robot.ur5.acceleration
angular_acceleration   2.0 rad/s²  5.0 rad/s²   robot.arms[].acceleration[1]
hold_timeout_s         5 s         30 s         loop.hold_timeout_s
frame_age_s            0.3 s       1.0 s        camera.max_frame_age_s
run_time_s             1800 s      28800 s      loop.max_seconds (and ``run --max-seconds``)
=====================  ==========  ===========  =====================================================

Floors (`check_stop_bound`): every value that sets how fast an arm stops (robot.ur5.stop_deceleration,
robot.ur5.acceleration for the ur5 driver; robot.arms[].acceleration for the fake driver) must bring an arm at its
saturation speed (linear: hypot(vx, vy), the limits saturate each axis) to rest within robot.stop_timeout_s less 0.1 s (the stop command's own time to
reach the arm): a deceleration of 1e-6 would "stop" an arm in days.

Fixed bounds (no override): the gripper distance lies inside (0, rod.length); each workspace
box lies within a UR5's reach (`UR5_REACH_M` of its base) and turns the gripper at most
`MAX_TURN_RAD` either way; the ur5 driver's controller watchdog runs at 2 Hz or more, and its
period fits in robot.stop_timeout_s less 0.1 s (`check_stop_bound`: an arm whose link drops, so that
no stop command reaches it, is stopped by its controller within the bound) and is kicked at least twice
per period; a feature model may widen the out-of-training-data limit to at most
`MAX_RECONSTRUCTION_PX`.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterator
from dataclasses import dataclass

from rodservo.config.fields import setting
from rodservo.errors import ConfigError

# `Config` (rodservo.config.schema) is named in annotations only, as a string: the schema imports
# this module, so importing it back, even under TYPE_CHECKING, would close an import cycle.

UR5_REACH_M = 0.85  # UR5 reach: 850 mm from the base axis
MAX_TURN_RAD = math.pi  # a gripper turned further than half a turn either way twists the rod
MAX_RECONSTRUCTION_PX = 30.0  # mean per-point error [px] beyond which no shape can count as "seen in training"


@dataclass
class CapsConfig:
    """Caps on the safety values (refused above; see rodservo/config/caps.py). Raise one only where
    the lab needs more: a raised cap is listed in the run log header and the status display."""

    linear_speed: float = setting(0.05, gt=0.0, max=0.25,
                                  doc="cap on saturation vx, vy [m/s]: 5x the paper's 0.01 m/s; ceiling 0.25 m/s, "
                                      "ISO 10218-1's reduced speed beside a person")
    angular_speed: float = setting(0.5, gt=0.0, max=1.0,
                                   doc="cap on saturation wz [rad/s]: 5x the paper's 0.1 rad/s; ceiling 1 rad/s "
                                       "(the middle of a 0.5 m rod then moves at 0.25 m/s)")
    linear_acceleration: float = setting(0.5, gt=0.0, max=2.0,
                                         doc="cap on the linear acceleration limits and robot.ur5.acceleration "
                                             "[m/s^2]; ceiling 2 m/s^2")
    angular_acceleration: float = setting(2.0, gt=0.0, max=5.0,
                                          doc="cap on the angular acceleration limits [rad/s^2]; ceiling 5 rad/s^2")
    hold_timeout_s: float = setting(5.0, gt=0.0, max=30.0,
                                    doc="cap on loop.hold_timeout_s [s]: a hold (no usable frame) longer than "
                                        "this always stops the run; ceiling 30 s")
    frame_age_s: float = setting(0.3, gt=0.0, max=1.0,
                                 doc="cap on camera.max_frame_age_s [s]: a webcam delivers frames 0.1-0.15 s old; "
                                     "at 0.05 m/s a 0.3 s old frame lags the grippers by 15 mm; ceiling 1 s")
    run_time_s: float = setting(1800.0, gt=0.0, max=28800.0,
                                doc="cap on loop.max_seconds and run --max-seconds [s] (every run has a finite "
                                    "time limit); ceiling 8 h")


@dataclass(frozen=True)
class _Capped:
    key: str  # the dotted key of the checked value
    value: float
    cap: str  # field of CapsConfig
    unit: str


def _capped_values(cfg: Config) -> Iterator[_Capped]:
    for i, arm in enumerate(cfg.robot.arms):
        for j, ax in enumerate(("vx", "vy")):
            yield _Capped(f"robot.arms[{i}].saturation[{j}] ({arm.name} {ax})", arm.saturation[j], "linear_speed",
                          "m/s")
        yield _Capped(f"robot.arms[{i}].saturation[2] ({arm.name} wz)", arm.saturation[2], "angular_speed", "rad/s")
        yield _Capped(f"robot.arms[{i}].acceleration[0] ({arm.name} linear)", arm.acceleration[0],
                      "linear_acceleration", "m/s^2")
        yield _Capped(f"robot.arms[{i}].acceleration[1] ({arm.name} angular)", arm.acceleration[1],
                      "angular_acceleration", "rad/s^2")
    ur5 = cfg.robot.blocks.get("ur5")
    if ur5 is not None:
        yield _Capped("robot.ur5.acceleration", ur5.acceleration, "linear_acceleration", "m/s^2")
    yield _Capped("loop.hold_timeout_s", cfg.loop.hold_timeout_s, "hold_timeout_s", "s")
    yield _Capped("camera.max_frame_age_s", cfg.camera.max_frame_age_s, "frame_age_s", "s")
    yield _Capped("loop.max_seconds", cfg.loop.max_seconds, "run_time_s", "s")


def _ceiling(name: str) -> float:
    return next(f for f in dataclasses.fields(CapsConfig) if f.name == name).metadata["max"]


def cap_message(key: str, value: float, cap_name: str, cap: float, unit: str) -> str:
    """One line: what is above which cap, and how a lab raises it (and up to where)."""
    return (f"{key}: {value:g} {unit} is above the cap caps.{cap_name} = {cap:g} {unit}; "
            f"a lab that needs more raises caps.{cap_name} (at most {_ceiling(cap_name):g} {unit})")


def check_caps(cfg: Config) -> None:
    """Refuse (ConfigError, one line naming the cap) every safety value above its cap, and every
    deceleration too weak to stop the arms within ``robot.stop_timeout_s`` (`check_stop_bound`)."""
    for c in _capped_values(cfg):
        cap = getattr(cfg.caps, c.cap)
        if c.value is not None and c.value > cap:
            raise ConfigError(cap_message(c.key, c.value, c.cap, cap, c.unit))
    check_stop_bound(cfg)


STOP_COMMAND_RESERVE_S = 0.1  # of robot.stop_timeout_s, for the stop command to reach the arm (measured: 4-56 ms)


def _decelerations(cfg: Config) -> Iterator[tuple[str, str, float, float, str]]:
    """(key, arm, deceleration, the arm's top speed it must stop from, unit) for every value that
    sets how fast an arm stops: robot.ur5.stop_deceleration (the stop) and robot.ur5.acceleration
    (every zero speedL: a hold, a command not renewed; speedL decelerates the rotation at the same
    value, rad/s^2) for the ur5 driver's arms; robot.arms[].acceleration for the fake driver's (each
driver's values where that driver runs: a dry run's sim arms stop as the config's real ones would
not, so `rodservo run` on the arms refuses what `--driver sim` accepts)."""
    ur5 = cfg.robot.blocks.get("ur5") if cfg.robot.driver == "ur5" else None
    for i, arm in enumerate(cfg.robot.arms):
        sat = arm.saturation
        # the limits saturate each axis on its own: the TCP moves at up to hypot(vx, vy), not max(vx, vy)
        linear = math.hypot(sat[0], sat[1])
        if ur5 is not None:
            top, unit = (linear, "m/s") if linear >= sat[2] else (sat[2], "rad/s")
            for key in ("stop_deceleration", "acceleration"):
                yield f"robot.ur5.{key}", arm.name, getattr(ur5, key), top, unit
        if cfg.robot.driver == "fake":
            yield f"robot.arms[{i}].acceleration[0]", arm.name, arm.acceleration[0], linear, "m/s"
            yield f"robot.arms[{i}].acceleration[1]", arm.name, arm.acceleration[1], sat[2], "rad/s"


def check_stop_bound(cfg: Config) -> None:
    """Floors on every value that lengthens a stop: an arm at its saturation speed must come to
    rest within ``robot.stop_timeout_s`` less `STOP_COMMAND_RESERVE_S` (ConfigError, one line
    naming the key, the arm, the time it would take and the least value allowed)."""
    bound = cfg.robot.stop_timeout_s
    budget = bound - STOP_COMMAND_RESERVE_S
    for key, arm, decel, top, unit in _decelerations(cfg):
        if decel is None or top <= 0:
            continue
        t = top / decel
        if budget <= 0 or t > budget * (1 + 1e-9):
            if budget <= 0:
                raise ConfigError(f"robot.stop_timeout_s: {bound:g} s leaves no time to decelerate (the stop command "
                                  f"itself takes up to {STOP_COMMAND_RESERVE_S:g} s to reach the arm); allowed: more "
                                  f"than {STOP_COMMAND_RESERVE_S:g} s")
            acc_unit = unit + "^2" if unit == "m/s" else "rad/s^2"
            raise ConfigError(f"{key}: {decel:g} stops arm '{arm}' from its saturation {top:.3g} {unit} in {t:.3g} s, "
                              f"more than robot.stop_timeout_s = {bound:g} s less {STOP_COMMAND_RESERVE_S:g} s for "
                              f"the stop command; allowed: at least {top / budget:.3g} {acc_unit} (or lower the "
                              f"saturation, or raise robot.stop_timeout_s)")
    ur5 = cfg.robot.blocks.get("ur5") if cfg.robot.driver == "ur5" else None
    if ur5 is not None and budget > 0 and 1.0 / ur5.watchdog_hz > budget * (1 + 1e-9):
        # an arm that no stop can reach (its link dropped) is stopped by its controller's watchdog alone
        raise ConfigError(f"robot.ur5.watchdog_hz: {ur5.watchdog_hz:g} Hz lets an arm that no stop command can reach "
                          f"(its link dropped) move for {1.0 / ur5.watchdog_hz:.3g} s before its controller stops it, "
                          f"more than robot.stop_timeout_s = {bound:g} s less {STOP_COMMAND_RESERVE_S:g} s; allowed: "
                          f"at least {1.0 / budget:.3g} Hz (or raise robot.stop_timeout_s)")


def check_run_time(seconds: float, cfg: Config, key: str = "--max-seconds") -> float:
    """A run's time limit: finite, > 0 and within caps.run_time_s (ConfigError otherwise)."""
    if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
        raise ConfigError(f"{key}: {seconds!r} is not allowed; expected a finite number of seconds > 0")
    if seconds > cfg.caps.run_time_s:
        raise ConfigError(cap_message(key, seconds, "run_time_s", cfg.caps.run_time_s, "s"))
    return float(seconds)


_UNITS = {"linear_speed": "m/s", "angular_speed": "rad/s", "linear_acceleration": "m/s^2",
          "angular_acceleration": "rad/s^2", "hold_timeout_s": "s", "frame_age_s": "s", "run_time_s": "s"}


def overrides_in_force(cfg: Config) -> list[str]:
    """The caps this config raises above their defaults, one line each, e.g.
    ``caps.linear_speed = 0.1 m/s (default 0.05 m/s, ceiling 0.25 m/s)``: for the status display
    and the run log's header. Empty when every cap is at its default (or lower)."""
    out = []
    for f in dataclasses.fields(CapsConfig):
        value, default = getattr(cfg.caps, f.name), f.default
        if value > default:
            unit = _UNITS[f.name]
            out.append(f"caps.{f.name} = {value:g} {unit} (default {default:g} {unit}, "
                       f"ceiling {f.metadata['max']:g} {unit})")
    return out


def check_model_validation_figures(meta: dict, source: str) -> None:
    """A feature model's own validation errors (``val_mean_px``, ``val_p99_px`` in its metadata)
    widen the loop's out-of-training-data limit to max(features.max_reconstruction_px,
    2 x val_p99, 3 x val_mean). Refuse (InputError) figures that are not finite non-negative
    numbers, or that widen it beyond `MAX_RECONSTRUCTION_PX` (no shape would ever be flagged)."""
    from rodservo.errors import InputError

    figures = {}
    for name in ("val_mean_px", "val_p99_px"):
        if name not in meta:
            continue
        v = meta[name]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise InputError(f"{source}: model metadata {name} = {v!r} is not allowed; expected a finite "
                             f"number of pixels >= 0")
        figures[name] = float(v)
    limit = max(3.0 * figures.get("val_mean_px", 0.0), 2.0 * figures.get("val_p99_px", 0.0))
    if limit > MAX_RECONSTRUCTION_PX:
        raise InputError(f"{source}: model metadata (val_mean_px {figures.get('val_mean_px', 0):g}, val_p99_px "
                         f"{figures.get('val_p99_px', 0):g}) widens the out-of-training-data limit to {limit:g} px; "
                         f"at most {MAX_RECONSTRUCTION_PX:g} px allowed (a model this coarse cannot tell trained "
                         f"shapes from unseen ones)")
