"""Simulated pinhole camera above the table, and the scene renderer.

Pure functions, no I/O. Conventions (shared with the perception code):

* Table frame: metres, x right, y away from the camera's bottom edge, z up. The rod lies in
  the plane z = 0 (the "rod plane"); the table is `rod_height` below it.
* Image: u grows with x, v grows with −y (v points down in the image); pixel centres sit at
  integer coordinates. The camera sits `height` above the rod plane with a lens of
  `focal_length_px`; ``focal_px`` = focal_length_px / height is pixels per metre on the rod
  plane at the optical axis, ``center`` the rod-plane point on the optical axis (it maps to
  the image centre ((W−1)/2, (H−1)/2)), ``yaw`` the camera's rotation about the vertical,
  ``tilt`` its rotation off the vertical, ``distortion`` its radial lens distortion (k1, k2).
  Straight down and without distortion (the ideal preset) this is the scaled, rotated copy
  of the rod plane that the packaged feature models were trained on, bit for bit.
* A gripper pose is (x, y, phi), phi the direction in which the rod leaves that gripper; its
  red marker is drawn ``marker_offset`` metres *behind* it: position − offset·(cos phi, sin phi).
* The rod is given as ordered table points from gripper 0 ("left") to gripper 1 ("right");
  `true_centerline_px` returns it FROM THE RIGHT GRIPPER to the left one (paper V-A).

`SimCameraConfig.preset` switches between the ideal renderer and a USB webcam's flaws
(`rodservo.sim.webcam`: lens, light, shadows, grippers and arms in view, motion blur, noise,
MJPG, auto-exposure drift, table texture, the rod's sheen; the camera's own clock, exposure
and latency are the camera driver's, `rodservo.drivers.camera_sim`).
"""
from __future__ import annotations

import numpy as np

from rodservo.geometry import resample_polyline
from rodservo.sim.camera_model import (  # noqa: F401 - the camera's model, kept importable from here
    DEFAULT_FOCAL_LENGTH_PX,
    PinholeCamera,
    SimCameraConfig,
    distortion_is_monotone,
)
from rodservo.sim.draw import Shadow, draw_disc_px, draw_overlays, draw_rod_px, marker_points_xy  # noqa: F401
from rodservo.sim.webcam import renderer_for


def render_px(width: int, height: int, style: SimCameraConfig, rod_px: np.ndarray, markers_px: np.ndarray | list,
              rng: np.random.Generator | None = None, occluders=None, shadows=None) -> np.ndarray:
    """Render a scene given in pixels: background, rod, marker discs, occluders, shadows, noise, blur."""
    row = np.tile(np.asarray(style.background, np.uint8), width).reshape(1, width, 3)
    img = np.repeat(row, height, axis=0)  # (a broadcast fill is ~50x slower)
    draw_rod_px(img, np.asarray(rod_px, float), style.rod_width_px, style.rod_color)
    for m in np.asarray(markers_px, float).reshape(-1, 2):
        draw_disc_px(img, m, style.marker_radius_px, style.marker_color)
    img = draw_overlays(img, style, occluders, shadows)
    if style.noise_std > 0:
        rng = rng if rng is not None else np.random.default_rng(style.seed)
        noise = rng.normal(0.0, style.noise_std, img.shape).astype(np.float32)
        img = np.clip(img.astype(np.float32) + noise, 0, 255).astype(np.uint8)
    return img


def render_scene(camera: PinholeCamera, style: SimCameraConfig, rod_points_xy, grippers,
                 rng: np.random.Generator | None = None, occluders=None, shadows=None) -> np.ndarray:
    """H×W×3 BGR uint8 image of the rod (table points, left → right) and the grippers' markers.

    `grippers`: the two gripper poses (x, y, phi) in the table frame, left then right.
    `occluders`: pixel polygons or discs drawn on top in `style.occluder_color` (occlusion tests).
    `shadows`: `Shadow` regions that darken the image (benchmark).
    With image effects on (``style.preset: webcam`` or an effect key set) the frame is drawn by
    the camera's `rodservo.sim.webcam.WebcamRenderer` (one instant: no motion blur, frame 0).
    """
    if style.effects().image_effects:
        return renderer_for(camera, style).render([np.asarray(rod_points_xy, float)],
                                                  None if grippers is None else [grippers], rng=rng,
                                                  occluders=occluders, shadows=shadows)
    rod_px = camera.project(rod_points_xy)
    markers_px: np.ndarray | list = (camera.project(marker_points_xy(grippers, style.marker_offset))
                                     if grippers is not None else [])
    return render_px(camera.width, camera.height, style, rod_px, markers_px, rng, occluders, shadows)


def true_centerline_px(camera: PinholeCamera, rod_points_xy, n_points: int) -> np.ndarray:
    """(N, 2) pixels at equal arc length, first point at the RIGHT gripper (the last rod point)."""
    px = camera.project(rod_points_xy)[::-1]
    return resample_polyline(px, n_points)
