"""The image pipeline a run builds from its config, and the process-wide OpenCV setting it needs.

Below the session (which assembles a run) and the commands, so that a collection, `home` and the
benches build the same pipeline the loop does without reaching up to the session.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # pragma: no cover
    from rodservo.config.schema import Config


def make_extractor(cfg: Config):
    """The image pipeline when `perception.source` is 'image', else None."""
    if cfg.perception.source != "image":
        return None
    from rodservo.controller.perception.image_pipeline import CenterlineExtractor

    set_opencv_threads(cfg.perception.opencv_threads)
    return CenterlineExtractor(cfg.perception, cfg.camera.width, cfg.camera.height)


def set_opencv_threads(n: int) -> None:
    """OpenCV's worker threads for this process (`perception.opencv_threads`; 0 = OpenCV's default).
    Process-wide, so it is set here, where a run builds its pipeline, not in the pure pipeline."""
    import cv2

    cv2.setNumThreads(int(n) if n > 0 else -1)
