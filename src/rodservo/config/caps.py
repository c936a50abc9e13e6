"""Physical caps on the safety values, and the override keys (`caps.*`) that raise them.

The safety values of a config (how fast and how hard the grippers may move, how long the loop
may hold or act on an old frame, how long a run may last) are refused above a cap that a lab
can defend for the paper's set-up: an elastic rod of ~0.5 m held by two UR5 arms, a person
beside the table, the experiment's saturation 0.01 m/s, 0.01 m/s, 0.1 rad/s (paper V-D).

Each cap is a key of the ``caps`` section with a default (the cap in force) and a ceiling (the
largest value the key itself accepts), so a lab that truly needs more raises one cap, in the
config file, where the run log's header and the status display show it
(`rodservo.config.schema.overrides_in_force`);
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
saturation speed (linear: hypot(vx, vy), the limits saturate each axis) to rest within robot.stop_timeout_s less 0.1 s
(the stop command's own time to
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
from dataclasses import dataclass

from rodservo.config.fields import setting

# The checks that read a whole `Config` (`check_caps`, `check_stop_bound`, `check_run_time`,
# `overrides_in_force`) live with it in rodservo.config.schema, which imports this module: the caps
# and their ceilings are below the schema, the checks of a config beside it.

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


def _ceiling(name: str) -> float:
    return next(f for f in dataclasses.fields(CapsConfig) if f.name == name).metadata["max"]


def cap_message(key: str, value: float, cap_name: str, cap: float, unit: str) -> str:
    """One line: what is above which cap, and how a lab raises it (and up to where)."""
    return (f"{key}: {value:g} {unit} is above the cap caps.{cap_name} = {cap:g} {unit}; "
            f"a lab that needs more raises caps.{cap_name} (at most {_ceiling(cap_name):g} {unit})")


STOP_COMMAND_RESERVE_S = 0.1  # of robot.stop_timeout_s, for the stop command to reach the arm (measured: 4-56 ms)


_UNITS = {"linear_speed": "m/s", "angular_speed": "rad/s", "linear_acceleration": "m/s^2",
          "angular_acceleration": "rad/s^2", "hold_timeout_s": "s", "frame_age_s": "s", "run_time_s": "s"}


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
