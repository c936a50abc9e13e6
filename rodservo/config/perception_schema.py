"""Config of the camera and of the image pipeline (camera frame → mask → SOM centerline)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from rodservo.config.fields import setting


@dataclass
class SimCameraConfig:
    """The simulated pinhole camera above the table, and how it renders the scene."""

    focal_px: float = setting(1000.0, gt=0.0, doc="pixels per metre on the table plane (focal length / height)")
    center: list[float] = setting([0.0, 0.05], length=2, doc="table point [m] on the optical axis")
    yaw: float = setting(0.0, min=-3.2, max=3.2, doc="camera rotation about the vertical [rad]")
    rod_width_px: float = setting(8.0, gt=0.0, max=100.0, doc="rod width in the image [px]")
    rod_color: list[int] = setting([40, 40, 40], length=3, min=0, max=255, doc="rod colour (B, G, R)")
    background: list[int] = setting([200, 200, 200], length=3, min=0, max=255, doc="table colour (B, G, R)")
    marker_color: list[int] = setting([30, 30, 220], length=3, min=0, max=255, doc="marker colour (B, G, R)")
    marker_radius_px: float = setting(9.0, gt=0.0, max=100.0, doc="radius of the red marker next to each gripper [px]")
    marker_offset: float = setting(0.03, min=0.0, max=0.5, doc="marker distance behind the gripper along its axis [m]")
    noise_std: float = setting(0.0, min=0.0, max=100.0, doc="std of additive pixel noise")
    blur_px: float = setting(0.0, min=0.0, max=20.0, doc="Gaussian blur sigma [px]")


@dataclass
class CameraConfig:
    """Where frames come from."""

    driver: Literal["sim", "opencv", "replay"] = setting("sim", doc="camera driver")
    device: str = setting("0", doc="opencv: device index or path (/dev/video0)")
    width: int = setting(640, min=16, max=8192, doc="image width [px]")
    height: int = setting(480, min=16, max=8192, doc="image height [px]")
    fps: float = setting(30.0, gt=0.0, max=1000.0, doc="frame rate [Hz]")
    max_frame_age_s: float = setting(0.1, gt=0.0, doc="older frames are refused by the loop (no motion on stale images)")
    sim: SimCameraConfig = setting(default_factory=SimCameraConfig)


@dataclass
class PerceptionConfig:
    """Centerline extraction (paper Section III-B and V-A)."""

    source: Literal["image", "truth"] = setting("truth", doc="centerline from the image pipeline, or the simulator's truth")
    n_points: int = setting(50, min=4, max=1000, doc="centerline points N")
