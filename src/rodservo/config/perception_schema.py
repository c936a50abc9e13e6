"""Config of the camera and of the image pipeline (camera frame → mask → SOM centerline)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from rodservo.config.fields import BlockSection, blocks_setting, setting
from rodservo.errors import ConfigError


def _camera_driver_names():
    from rodservo.config.driver_table import camera_driver_names

    return camera_driver_names()


@dataclass
class CameraConfig(BlockSection):
    """Where frames come from (one block per camera driver: ``camera.sim``, ``camera.opencv``,
    ``camera.replay``, ... beside each driver, see drivers/registry.py)."""

    driver: str = setting("sim", choices=_camera_driver_names, doc="camera driver")
    device: str = setting("0", index=True, doc="opencv: device index (0, 7) or path (/dev/video0)")
    width: int = setting(640, min=16, max=4096, doc="image width [px]")
    height: int = setting(480, min=16, max=4096, doc="image height [px]")
    fps: float = setting(30.0, gt=0.0, max=1000.0, doc="frame rate [Hz]")
    max_frame_age_s: float = setting(0.2, gt=0.0, doc="older frames are refused by the loop (no motion on stale "
                                                      "images) "
                                                      "[s]; a USB webcam's frames are 60-100 ms old when they arrive; "
                                                      "capped by caps.frame_age_s")
    blocks: dict = blocks_setting()

    @classmethod
    def block_classes(cls) -> dict[str, type]:
        from rodservo.config.driver_table import camera_config_blocks

        return camera_config_blocks()

    def validate(self) -> None:
        if self.driver == "replay" and not self.replay.path:
            raise ConfigError("replay.path: empty; a video file or image folder is needed for driver 'replay'")


@dataclass
class SOMConfig:
    """The batch SOM that turns the rod mask into an ordered chain (controller/perception/centerline.py)."""

    max_samples: int = setting(800, min=50, max=100000, doc="mask pixels used per extraction (evenly subsampled)")
    cold_iterations: int = setting(10, min=1, max=500,
                                   doc="cold start: iterations of the coarse 12-node chain (then 4 with all N nodes)")
    warm_iterations: int = setting(2, min=1, max=100, doc="batch iterations warm-started from the previous chain")
    sigma_start: float = setting(1.0, gt=0.0, max=4.0,
                                 doc="cold start: initial neighbourhood width (fraction of the coarse chain's length)")
    sigma_end: float = setting(0.6, min=0.0, max=10.0, doc="final neighbourhood width [nodes] (the last iteration uses "
                                                           "0)")
    end_correction: bool = setting(True, doc="extend the end nodes to the rod's tips (a plain SOM stops ~half a "
                                             "spacing short)")
    end_inset: Literal["half_width", "none"] = setting(
        "half_width", doc="tip = mask extent minus half the rod width (round ends), or the extent itself (square ends)")


@dataclass
class ValidityConfig:
    """When a centerline counts as valid (the loop never acts on an invalid one)."""

    min_area_px: int = setting(300, min=1, doc="fewer rod pixels than this: no rod in view")
    min_marker_area_px: int = setting(20, min=1, doc="red blobs smaller than this are not markers")
    length_tolerance: float = setting(0.15, gt=0.0, max=1.0,
                                      doc="chain length may differ from the expected rod length by this fraction")
    max_gap_px: float = setting(4.0, gt=0.0, doc="a chain node farther than half-width + this from every rod pixel = "
                                                 "gap (rod cut/occluded)")
    max_turn_deg: float = setting(100.0, gt=0.0, max=180.0, doc="turn between consecutive chain segments above this = "
                                                                "fold")
    max_jump_px: float = setting(25.0, gt=0.0, doc="mean point motion from the last valid frame above this = jump")
    jump_reset_frames: int = setting(15, min=1, doc="after this many invalid frames in a row the jump check restarts")
    max_components: int = setting(1, min=1, max=10, doc="more large mask pieces than this = rod cut in two / occluded")
    min_component_fraction: float = setting(0.05, gt=0.0, max=1.0,
                                            doc="mask pieces smaller than this fraction of the largest are dropped as "
                                                "noise")
    max_hidden_fraction: float = setting(
        0.25, min=0.0, max=0.9,
        doc="occlusion: up to this fraction of the chain may be hidden (by a hand, a tool) and bridged from the "
            "previous chain, when the gap is covered by something other than the table; 0 = any gap is invalid")
    occluder_min_contrast: float = setting(
        40.0, gt=0.0, max=255.0,
        doc="occlusion: a gap pixel within this grey-level distance (max over B, G, R) of the table colour shows "
            "the table (rod cut or moved), not an occluder")
    max_width_px: float = setting(
        30.0, gt=0.0, max=500.0,
        doc="a mask wider than this (area / length) is not a rod (a shadow or the table taken for it); holds "
            "before the rod's width is known (perception.expected_width_px or learned at the first valid frame)")
    width_tolerance: float = setting(
        0.6, gt=0.0, max=5.0,
        doc="the rod's width, overall and at each node (pixels won per node spacing), may exceed the expected "
            "width (or, before it is known, the chain's own median local width) by this fraction")
    max_outside_fraction: float = setting(
        0.03, min=0.0, max=1.0,
        doc="at most this fraction of the mask may lie farther than half-width + max_gap_px from the chain "
            "(more: the mask holds more than the rod, e.g. a shadow edge or another dark object, or the chain "
            "missed part of it)")
    min_marker_fill: float = setting(
        0.35, min=0.0, max=1.0,
        doc="a marker blob must fill at least this fraction of its enclosing circle (a disc ~0.8, a red "
            "stripe or cable far less)")
    max_end_distance_px: float = setting(
        60.0, gt=0.0, max=200.0,
        doc="the rod is what joins the markers: each end of the rod lies within this distance of its marker "
            "(before the end-to-marker distances are learned; then within those + max_end_shift_px). Mask "
            "pieces off the path between the markers are clutter, counted and ignored")
    min_crossing_deg: float = setting(
        35.0, min=10.0, max=90.0,
        doc="another object meeting the rod at a smaller angle than this (touching it alongside, or a cable "
            "joining it at a shallow Y) leaves the rod's course unclear: invalid, the line says where")
    max_colour_shift: float = setting(
        0.5, gt=0.0, max=3.0,
        doc="perception.rod_colour_ratio: the B, G, R of the pixels under the chain over the table's beside it may "
            "differ from the rod's by this much (natural log of the ratio in the worst channel: 0.5 = 1.65x)")
    max_two_band_fraction: float = setting(
        0.25, min=0.05, max=0.9,
        doc="the chain must not run between two things side by side: where, across more than this fraction of "
            "its nodes, the mask is two bands (of different darkness, or two dark bands with the table between "
            "them under the chain) whose middles both lie two_band_offset_px or more off the chain, it is "
            "refused (a rod and its shadow, as dark and as neutral as each other, segmented together: whichever "
            "is the rod, the chain runs beside it). 'normalised' segmentation only")
    two_band_offset_px: float = setting(
        3.5, min=2.0, max=10.0,
        doc="see max_two_band_fraction: how far off the chain both bands' middles must lie for a node to count "
            "(a rod of up to twice this width with a shaded side is one band)")
    max_end_asymmetry_px: float = setting(
        15.0, gt=0.0, max=100.0,
        doc="rodservo snapshot --tune: the rig holds both ends of the rod alike, so where their distances to the "
            "markers differ by more than this the farther end must point at its marker (within max_end_angle_deg), "
            "and by more than twice this the frame is refused (one end of the chain is not the rod's)")
    max_end_angle_deg: float = setting(
        20.0, gt=0.0, max=60.0,
        doc="rodservo snapshot --tune: see max_end_asymmetry_px (the angle between the chain's last 20 px and the "
            "line from its end to the marker); an end more than 3x this off that line is refused in any case (it "
            "turns away from its gripper)")
    max_end_shift_px: float | None = setting(
        15.0, gt=0.0,
        doc="each chain end's distance to its marker may differ from the one learned at the first unoccluded "
            "frame by this much (a hidden or slipped end); null = no check")


@dataclass
class PerceptionConfig:
    """Centerline extraction (paper Section III-B and V-A)."""

    source: Literal["image", "truth"] = setting(
        "image", doc="centerline from the image pipeline (markers, mask, SOM), or the simulator's truth (ablations)")
    n_points: int = setting(50, min=4, max=1000, doc="centerline points N")
    min_confidence: float = setting(
        0.85, min=0.0, max=1.0,
        doc="the loop holds (zero velocity) while the centerline's confidence is below this. confidence = "
            "fraction of the chain seen on rod pixels (1.0 unoccluded, ~0.8 with a fifth hidden) x the margin of "
            "the validity checks (1 well inside every bound, 0.5 at a bound); 0.85 holds while more than ~15% of "
            "the rod is hidden and resumes when it is seen again")
    marker_hsv_low: list[int] = setting([0, 120, 25], length=3, min=0, max=255,
                                        doc="red marker HSV lower bound (H in 0..180); hue wraps: see marker_hue_wrap")
    marker_hsv_high: list[int] = setting([10, 255, 255], length=3, min=0, max=255, doc="red marker HSV upper bound")
    marker_hue_wrap: int = setting(170, min=0, max=180,
                                   doc="also accept hue >= this (red wraps around 180); 180 = no wrap")
    marker_value_min_rel: float = setting(
        0.5, min=0.0, max=4.0,
        doc="a marker pixel's HSV value must be at least this fraction of the table's value around it (holds in "
            "shadows and dim light; noisy dark pixels, whose hue and saturation are noise, are refused); 0 = off")
    rod_segmentation: Literal["normalised", "dark", "hsv"] = setting(
        "normalised",
        doc="rod pixels: 'normalised' = rod_channel divided by the table's brightness there (a closing over "
            "background_kernel_px) beyond halfway to rod_contrast (holds under gradients, shadows, dimming); "
            "'dark' = darker than rod_value_max; 'hsv' = inside the HSV range")
    rod_channel: Literal["value", "gray", "min", "blue", "green", "red", "blue/red", "green/red",
                         "blue/green"] = setting(
        "value",
        doc="'normalised': the channel the rod differs from the table in: value = max(B, G, R) (a dark rod; red "
            "markers, skin and most coloured objects are bright in it), gray (luma), min = min(B, G, R) (a coloured "
            "rod on a grey table), blue / green / red, or a chroma ratio blue/red, green/red, blue/green (a rod told "
            "apart by its colour, not its brightness; a shadow does not show in them) (rodservo snapshot --tune "
            "picks it)")
    rod_contrast: float = setting(
        0.2, gt=0.0, max=50.0,
        doc="'normalised': the rod's brightness / the table's in rod_channel, under the same light (< 1 a rod "
            "darker than the table, > 1 lighter); pixels beyond halfway between 1 and this are rod")
    rod_threshold_ratio: float | None = setting(
        None, gt=0.0, max=50.0,
        doc="'normalised', rod_threshold 'contrast': pixels beyond this ratio to the table are rod, between "
            "rod_contrast and 1; null = halfway. rodservo snapshot --tune sets it below the darkest other things "
            "beside the rod (a shadow, a gripper's gap) where halfway would take them in")
    rod_chroma_box: list[float] | None = setting(
        None, length=4, gt=0.0, max=10.0,
        doc="'normalised': rod pixels must also have the rod's colour: B/R and G/R (each +8 grey levels) within "
            "[b/r low, b/r high, g/r low, g/r high] (rodservo snapshot --tune learns it from the rod; light does not "
            "move it; the table, shadows and objects of other hues fall outside); null = any colour")
    rod_threshold: Literal["contrast", "otsu"] = setting(
        "contrast",
        doc="'normalised': threshold halfway to rod_contrast, or chosen per frame by Otsu's method on the "
            "ratio image of the ROI (kept within the middle half of that interval)")
    background_kernel_px: int = setting(
        17, min=3, max=255,
        doc="'normalised' (and the markers' value bound): size of the closing that estimates the table's "
            "brightness [px]; must exceed the rod's width in the image (about 2x the width + 1: larger fills "
            "more of the corners of shadows and dark objects)")
    background_scale: int = setting(1, min=1, max=8, doc="the table's brightness is estimated on the ROI shrunk by "
                                                         "this factor")
    rod_value_max: int = setting(120, min=0, max=255, doc="'dark': HSV value (max of B, G, R) at or below which a "
                                                          "pixel is rod")
    rod_hsv_low: list[int] = setting([0, 0, 0], length=3, min=0, max=255, doc="'hsv': rod HSV lower bound")
    rod_hsv_high: list[int] = setting([180, 255, 120], length=3, min=0, max=255, doc="'hsv': rod HSV upper bound")
    opening_px: int = setting(3, min=0, max=31, doc="morphological opening kernel size [px] (0 = none)")
    roi_margin_px: int = setting(30, min=0, max=2000, doc="margin added around the region the rod can occupy [px]")
    marker_search_scale: int = setting(2, min=1, max=8, doc="markers are searched on an image shrunk by this factor")
    expected_length_px: float | None = setting(None, gt=0.0,
                                               doc="rod length in the image [px]; null = learned at the first valid "
                                                   "frame")
    expected_width_px: float | None = setting(
        None, gt=0.0, doc="rod width in the image [px]; null = learned at the first valid frame")
    expected_end_distance_px: list[float] | None = setting(
        None, length=2, gt=0.0, max=200.0,
        doc="distance of the rod's right and left end to its marker on this rig [px] (rodservo snapshot --tune "
            "measures it); each chain end must stay within validity.max_end_shift_px of it; null = learned at the "
            "first valid unoccluded frame")
    rod_colour_ratio: list[float] | None = setting(
        None, length=3, gt=0.0, max=50.0,
        doc="the rod's B, G, R over the table's beside it (rodservo snapshot --tune measures it); a centerline "
            "whose pixels differ from it by more than validity.max_colour_shift is refused (a shadow beside the rod, "
            "another cable); null = no check")
    opencv_threads: int = setting(
        1, min=0, max=64,
        doc="OpenCV's worker threads in the process that runs the pipeline (0 = OpenCV's default, one per core). "
            "1: the pipeline's small-ROI calls gain nothing from them in wall time, and they cost CPU the loop's "
            "other threads need (bench photos: warm p99 4.4 ms wall either way, CPU of the process 5.0-5.7 ms "
            "with them against 4.5 ms without)")
    orient: Literal["right_marker", "first_u"] = setting(
        "right_marker", doc="first point = the one nearest the right marker (paper), or the one with larger u")
    som: SOMConfig = setting(default_factory=SOMConfig)
    validity: ValidityConfig = setting(default_factory=ValidityConfig)

    def validate(self) -> None:
        b = self.rod_chroma_box
        if b is not None and not (b[0] < b[1] and b[2] < b[3]):
            raise ConfigError(f"rod_chroma_box: {b} is not [b/r low, b/r high, g/r low, g/r high] with each low "
                              "below its high")
        t = self.rod_threshold_ratio
        if t is not None and not (min(self.rod_contrast, 1.0) < t < max(self.rod_contrast, 1.0)):
            raise ConfigError(f"rod_threshold_ratio: {t:g} does not lie between rod_contrast {self.rod_contrast:g} "
                              "and 1 (the table); allowed: a ratio between them, or null (halfway)")
        if abs(self.rod_contrast - 1.0) < 0.05:
            raise ConfigError(f"rod_contrast: {self.rod_contrast:g} leaves no contrast between rod and table; "
                              "allowed: below 0.95 (a rod darker than the table) or above 1.05 (lighter)")
