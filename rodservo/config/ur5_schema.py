"""Config of the UR5 RTDE driver."""
from __future__ import annotations

from dataclasses import dataclass

from rodservo.config.fields import setting


@dataclass
class UR5Config:
    """Settings of the `ur5` driver (ur-rtde)."""

    rtde_frequency: float = setting(125.0, gt=0.0, max=500.0, doc="RTDE frequency [Hz] (125 CB3, 500 e-Series)")
    speedl_time: float = setting(0.1, gt=0.0, max=1.0, doc="speedL `time` argument [s]: the arm stops by itself after it")
    acceleration: float = setting(0.25, gt=0.0, max=2.0, doc="speedL acceleration [m/s^2]")
    call_timeout_s: float = setting(0.1, gt=0.0, max=5.0, doc="bound on every call into ur_rtde inside the loop [s]")
    connect_timeout_s: float = setting(10.0, gt=0.0, max=120.0, doc="bound on connecting each arm [s]")
    watchdog_hz: float = setting(10.0, min=0.0, max=125.0,
                                 doc="controller RTDE watchdog: the program stops when commands arrive slower "
                                     "than this [Hz] (0 = off)")
    keepalive_s: float = setting(0.04, gt=0.0, max=0.5,
                                 doc="the arm's worker re-sends (or kicks the watchdog) at least this often [s]")
    command_hold_s: float | None = setting(None, gt=0.0, max=1.0,
                                           doc="a command not renewed by the loop within this is replaced by zero "
                                               "velocity [s] (null = speedl_time)")
    stale_timeout_s: float = setting(0.2, gt=0.0, max=5.0,
                                     doc="a controller time stamp that has not advanced for this long makes the "
                                         "arm unhealthy [s]")
    stop_deceleration: float = setting(0.5, gt=0.0, max=5.0, doc="speedStop deceleration [m/s^2]")
    poll_s: float = setting(0.002, gt=0.0, max=0.05, doc="worker poll period for new commands and state [s]")
    saturation_tolerance: float = setting(1e-6, min=0.0, max=0.1,
                                          doc="relative tolerance on abs(axis) <= saturation before a command is refused")
    workspace_tolerance: list[float] = setting([0.001, 0.001, 0.01], length=3, min=0.0,
                                               doc="tolerance of the workspace box check: x, y [m], theta [rad]")
    distance_tolerance: float = setting(0.002, min=0.0, max=0.1, doc="tolerance of the gripper-distance check [m]")
    disconnect_timeout_s: float = setting(3.0, gt=0.0, max=30.0,
                                          doc="bound on disconnect (stop script, close, end workers) [s]")
    receive_variables: list[str] = setting(
        ["timestamp", "actual_TCP_pose", "robot_status_bits", "safety_status_bits", "runtime_state",
         "robot_mode", "safety_mode"],
        doc="RTDE output variables the receive interface subscribes to")
