"""`--record`: the camera view with the current and the target centerline, as a video file."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from rodservo.config.schema import Config
from rodservo.errors import InputError
from rodservo.sinks import CycleView, Sink


class VideoRecorder(Sink):
    """Writes one frame per loop cycle (cv2.VideoWriter); current centerline red, target green."""

    def __init__(self, path: str, cfg: Config):
        import cv2

        self.cv2 = cv2
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fourcc = cv2.VideoWriter.fourcc(*("mp4v" if self.path.suffix.lower() in (".mp4", ".m4v") else "MJPG"))
        self.size = (cfg.camera.width, cfg.camera.height)
        from rodservo.cvio import open_video_writer

        try:  # any path: OpenCV gets a name it can take (rodservo.cvio)
            self.writer = open_video_writer(self.path, fourcc, float(cfg.loop.rate_hz), self.size)
        except OSError as exc:
            raise InputError(f"--record: cannot write a video to {self.path} ({(exc.strerror or '').lower()})") \
                from None
        if not self.writer.isOpened():
            raise InputError(f"--record: cannot write a video to {self.path} (try .mp4 or .avi)")
        self.frames = 0

    def on_cycle(self, view: CycleView) -> None:
        cv2 = self.cv2
        frame, rec = view.frame, view.record
        if frame is not None and frame.image is not None:
            img = frame.image.copy()
        else:
            img = np.full((self.size[1], self.size[0], 3), 255, np.uint8)
        if view.target_c is not None:
            cv2.polylines(img, [np.round(view.target_c).astype(np.int32)], False, (0, 170, 0), 2, cv2.LINE_AA)
        if rec.c is not None:
            cv2.polylines(img, [np.round(rec.c).astype(np.int32)], False, (0, 0, 230), 1, cv2.LINE_AA)
        text = f"{rec.phase}  T3 {rec.t3:.2f} px" if np.isfinite(rec.t3) else rec.phase
        cv2.putText(img, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
        self.writer.write(img)
        self.frames += 1

    def close(self) -> None:
        try:
            self.writer.release()
        except OSError as exc:
            raise InputError(f"--record: the video could not be given its name {self.path} "
                             f"({(exc.strerror or '').lower()})") from None
