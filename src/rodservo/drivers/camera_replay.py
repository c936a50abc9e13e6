"""Recorded frames as a camera: a video file, or a folder of images played in name order.

Frame i is due at t0 + i / rate, t0 the clock time of `connect()`; `read_latest` returns the
newest due frame stamped with that time (on the loop's clock, so a `SimClock` replays
deterministically). rate: `camera.replay.rate`, else the video's recorded rate, else
`camera.fps`. After the last frame: `at_end` = 'error' (DriverError 'replay ended'), 'loop',
or 'hold' (the last frame is kept and goes stale; the loop refuses it by age).

Frame size: a frame of another size than ``camera.width x camera.height`` is resized to it, up to
`MAX_SCALE` times the configured size in each direction; larger frames are refused at
`connect()` (InputError, one line: decoding and shrinking a 12000x12000 image would stall a
cycle for seconds). Image files are measured from their headers (nothing decoded), videos by
their stream size.

The path must be a regular video file or a folder of regular image files: a FIFO, a device or
a socket (or a folder holding one under an image name) is refused at once (InputError), since
opening one blocks until a writer comes, where no signal reaches; opening a video is bounded
by `OPEN_TIMEOUT_S` (DriverError), waited for in a way a stop signal interrupts.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import cv2
import numpy as np

from rodservo.clock import Clock, RealClock
from rodservo.config.fields import setting
from rodservo.drivers.base import Camera, Frame
from rodservo.errors import DriverError, InputError

if TYPE_CHECKING:  # pragma: no cover
    from rodservo.config.perception_schema import CameraConfig
    from rodservo.cvio import VideoCapture

IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm"}
MAX_SCALE = 2  # frames up to this many times camera.width / camera.height are resized; larger: refused
OPEN_TIMEOUT_S = 10.0  # opening a video (a slow network mount) takes at most this long


def check_replay_path(path: Path) -> None:
    """Refuse (InputError) a replay path that is not a regular file or folder, or a folder whose
    image names include a FIFO, device or socket: opening one would block without bound."""
    import stat

    def kind(p: Path) -> str:
        try:
            mode = p.stat().st_mode
        except OSError:
            return ""  # missing or unreadable: connect says so
        if stat.S_ISREG(mode) or stat.S_ISDIR(mode):
            return ""
        return "a pipe (FIFO)" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) else "a device"

    what = kind(path)
    if what:
        raise InputError(f"camera.replay.path: {path} is {what}, not a video file or a folder of images")
    if path.is_dir():
        for p in sorted(path.iterdir()):
            if p.suffix.lower() in IMAGE_SUFFIXES and kind(p):
                raise InputError(f"camera.replay.path: {path} holds {p.name}, {kind(p)}, not an image file")


def open_video(path: Path, timeout: float = OPEN_TIMEOUT_S) -> VideoCapture:
    """The video capture of `path` (`rodservo.cvio.open_video_capture`: any path), waited for at most
    `timeout` s in short steps, so that a stop
    signal (its handler runs between the steps) interrupts the wait; DriverError on time-out."""
    import threading

    box: list = []
    from rodservo.cvio import open_video_capture

    def opener():
        try:
            box.append(open_video_capture(path))  # any path (rodservo.cvio)
        except (OSError, InputError) as exc:
            box.append(exc)

    worker = threading.Thread(target=opener, daemon=True, name="replay-open")
    worker.start()
    deadline = time.monotonic() + timeout
    while worker.is_alive() and time.monotonic() < deadline:
        worker.join(0.05)
    if not box:
        raise DriverError(f"replay: opening {path} took over {timeout:g} s (a stalled disk or network mount?)",
                          "camera")
    if isinstance(box[0], InputError):
        raise box[0]
    if isinstance(box[0], OSError):
        raise DriverError(f"replay: cannot open video {path} ({(box[0].strerror or '').lower()})", "camera")
    return box[0]


def image_size(path: Path) -> tuple[int, int] | None:
    """(width, height) of an image file from its header (no pixels decoded); None if unknown."""
    import warnings

    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow comes with matplotlib
        return None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # DecompressionBombWarning: the size is all we want
        try:
            with Image.open(path) as im:
                return int(im.size[0]), int(im.size[1])
        except Image.DecompressionBombError:
            return (1 << 30, 1 << 30)  # beyond any bound
        except Exception:  # noqa: BLE001 - unreadable: `_load` reports it when the frame is due
            return None


@dataclass
class ReplayConfig:
    """Recorded frames played back as a camera (driver `replay`)."""

    path: str = setting("", path=True, doc="a video file or a folder of images (played in name order)")
    rate: float | None = setting(None, gt=0.0, max=1000.0,
                                 doc="playback rate [Hz]; null = the video's recorded rate (folders: camera.fps)")
    at_end: Literal["error", "loop", "hold"] = setting(
        "error", doc="after the last frame: fault 'replay ended', start again, or keep the last frame (it goes stale)")


class ReplayCamera(Camera):
    """Video file or image folder → frames at the recorded or a given rate."""

    name = "replay"
    config_cls = ReplayConfig

    @classmethod
    def from_config(cls, cfg, clock: Clock, **context) -> ReplayCamera:
        """(`context`: what the factory hands a camera that draws the simulated rod; none is used here.)"""
        return cls(cfg.camera, clock)

    def __init__(self, cfg: CameraConfig, clock: Clock | None = None):
        self.cfg = cfg
        self.clock = clock or RealClock()
        self.path = Path(cfg.replay.path)
        self.width, self.height = int(cfg.width), int(cfg.height)
        self._files: list[Path] | None = None
        self._cap: VideoCapture | None = None
        self._n = 0
        self._rate = float(cfg.fps)
        self._t0 = 0.0
        self._pos = -1  # index of the frame currently held
        self._img: np.ndarray | None = None
        self._connected = False
        self._base = 0  # frames played in earlier loops
        check_replay_path(self.path)
        if self.path.exists():  # a recording too large is refused before anything connects (again at connect)
            self.check_frame_sizes()

    def _image_files(self) -> list[Path]:
        check_replay_path(self.path)
        return sorted(p for p in self.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)

    def check_frame_sizes(self, files: list[Path] | None = None, cap=None) -> None:
        """Refuse (InputError, one line) a recording whose frames exceed `MAX_SCALE` x the configured
        size: image headers are read (no pixels decoded), a video's stream size is asked."""
        if self.path.is_dir():
            for f in self._image_files() if files is None else files:
                size = image_size(f)
                if size is not None:
                    self._check_size(size, str(f))
            return
        own = cap is None
        cap = open_video(self.path) if own else cap
        try:
            size = (int(cap.get(cv2.CAP_PROP_FRAME_WIDTH) or 0), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT) or 0))
        finally:
            if own:
                cap.release()
        if size[0] > 0 and size[1] > 0:
            self._check_size(size, str(self.path))

    def connect(self) -> None:
        if not self.path.exists():
            raise DriverError(f"replay: {self.path} not found", "camera")
        check_replay_path(self.path)
        if self.path.is_dir():
            self._files = self._image_files()
            self._n = len(self._files)
            if self._n == 0:
                raise DriverError(f"replay: no images in {self.path}", "camera")
            recorded = None
            self.check_frame_sizes(files=self._files)
        else:
            cap = self._open_video()
            self.check_frame_sizes(cap=cap)
            recorded = cap.get(cv2.CAP_PROP_FPS) or None
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
            self._n = n if n > 0 else 1 << 62
        self._rate = float(self.cfg.replay.rate or (recorded if recorded and recorded > 0 else self.cfg.fps))
        self._t0 = self.clock.now()
        self._pos, self._img, self._base = -1, None, 0
        self._connected = True

    def _check_size(self, size: tuple[int, int], what: str) -> None:
        w, h = size
        if w > MAX_SCALE * self.width or h > MAX_SCALE * self.height:
            raise InputError(f"camera.replay.path: {what}: frames of {w}x{h} px; "
                             f"frames may be at most {MAX_SCALE}x camera.width x camera.height "
                             f"({MAX_SCALE * self.width}x{MAX_SCALE * self.height}; resized to "
                             f"{self.width}x{self.height}): set camera.width/height or scale the recording")

    def _open_video(self) -> VideoCapture:
        if self._cap is not None:
            self._cap.release()
        cap = self._cap = open_video(self.path)
        if not cap.isOpened():
            raise DriverError(f"replay: cannot open video {self.path}", "camera")
        return cap

    @property
    def rate(self) -> float:
        return self._rate

    def _load(self, i: int) -> np.ndarray | None:
        if self._files is not None:
            from rodservo.cvio import read_image

            try:  # any path (rodservo.cvio); the frame size was checked at connect
                img = read_image(self._files[i], cv2.IMREAD_COLOR, max_pixels=None)
            except (OSError, InputError):
                img = None
            if img is None:
                raise DriverError(f"replay: cannot read {self._files[i]}", "camera")
            return img
        cap = self._cap
        if cap is None:
            raise DriverError("replay: not connected", "camera")
        img = None
        while self._pos < i:  # decode forward, dropping frames that were not picked in time
            ok, img = cap.read()
            if not ok:
                return None
            self._pos += 1
        return img

    def read_latest(self) -> Frame | None:
        if not self._connected:
            raise DriverError("replay: not connected", "camera")
        now = self.clock.now()
        due = int(np.floor((now - self._t0) * self._rate + 1e-9))
        if due < 0:
            return None
        i = due - self._base
        if i >= self._n:
            mode = self.cfg.replay.at_end
            if mode == "error":
                raise DriverError(f"replay ended: {self._n} frames of {self.path} played", "camera")
            if mode == "loop":
                loops = i // self._n
                self._base += loops * self._n
                i -= loops * self._n
                self._pos = -1
                if self._files is None:
                    self._open_video()
            else:
                i = self._n - 1
        if i != getattr(self, "_held", None) or self._img is None:
            if self._files is None and i < self._pos:
                self._open_video()
                self._pos = -1
            img = self._load(i) if self._files is not None or i > self._pos else self._img
            if img is None:  # the video ended earlier than its frame count said
                self._n = max(1, self._pos + 1)
                if self.cfg.replay.at_end == "error":
                    raise DriverError(f"replay ended: {self._n} frames of {self.path} played", "camera")
                img = self._img
                if img is None:
                    raise DriverError(f"replay: no frame could be decoded from {self.path}", "camera")
                i = self._pos
            if self._files is not None:
                self._pos = i
            if img.shape[1] != self.width or img.shape[0] != self.height:
                if img.shape[1] > MAX_SCALE * self.width or img.shape[0] > MAX_SCALE * self.height:
                    raise DriverError(f"replay: frame {i} of {self.path} is {img.shape[1]}x{img.shape[0]} px, above "
                                      f"{MAX_SCALE}x the configured {self.width}x{self.height}", "camera")
                img = cv2.resize(img, (self.width, self.height), interpolation=cv2.INTER_AREA)
            self._img, self._held = img, i
        index = self._base + self._held
        return Frame(image=self._img, timestamp=self._t0 + index / self._rate, index=index,
                     meta={"source": str(self.path)})

    def disconnect(self) -> None:
        self._connected = False
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def describe(self) -> dict:
        return {"driver": "replay", "path": str(self.path), "frames": self._n, "rate": self._rate}
