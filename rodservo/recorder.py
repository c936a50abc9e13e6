"""`--record`: the camera view with the current and the target centerline, as a video file."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from rodservo.config.schema import Config
from rodservo.errors import InputError


class VideoRecorder:
    """Writes one frame per loop cycle (cv2.VideoWriter); current centerline red, target green."""

    def __init__(self, path: str, cfg: Config):
        import cv2

        self.cv2 = cv2
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fourcc = cv2.VideoWriter_fourcc(*("mp4v" if self.path.suffix.lower() in (".mp4", ".m4v") else "MJPG"))
        self.size = (cfg.camera.width, cfg.camera.height)
        self.writer = cv2.VideoWriter(str(self.path), fourcc, float(cfg.loop.rate_hz), self.size)
        if not self.writer.isOpened():
            raise InputError(f"--record: cannot write a video to {self.path} (try .mp4 or .avi)")
        self.frames = 0

    def on_cycle(self, loop, rec) -> None:
        cv2 = self.cv2
        frame = getattr(loop, "last_frame", None)
        if frame is not None and frame.image is not None:
            img = frame.image.copy()
        else:
            img = np.full((self.size[1], self.size[0], 3), 255, np.uint8)
        target = loop.servo.target
        if target is not None:
            cv2.polylines(img, [np.round(target.c).astype(np.int32)], False, (0, 170, 0), 2, cv2.LINE_AA)
        c = rec["obs"].c
        if c is not None:
            cv2.polylines(img, [np.round(c).astype(np.int32)], False, (0, 0, 230), 1, cv2.LINE_AA)
        info = rec["info"]
        text = f"{info.phase}  T3 {info.t3:.2f} px" if np.isfinite(info.t3) else info.phase
        cv2.putText(img, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        self.writer.write(img)
        self.frames += 1

    def close(self) -> None:
        self.writer.release()
