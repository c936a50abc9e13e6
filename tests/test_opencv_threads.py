"""`perception.opencv_threads`: the process that builds a run's image pipeline sets OpenCV's worker
threads (1 by default: on the loop's small ROIs they buy no wall time and cost CPU that the loop's
other threads need; 0 gives OpenCV's own default back)."""
from __future__ import annotations

import cv2

from rodservo.config import load_config
from rodservo.session import make_extractor


def test_the_pipeline_runs_with_the_configured_opencv_threads():
    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(-1)
        default = cv2.getNumThreads()  # OpenCV's own (one per core)
        cfg = load_config(None)
        assert cfg.perception.opencv_threads == 1
        assert make_extractor(cfg) is not None and cv2.getNumThreads() == 1
        cfg.perception.opencv_threads = 0
        make_extractor(cfg)
        assert cv2.getNumThreads() == default
        cfg.perception.opencv_threads = 3
        make_extractor(cfg)
        assert cv2.getNumThreads() == 3
    finally:
        cv2.setNumThreads(before)
