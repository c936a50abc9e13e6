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
