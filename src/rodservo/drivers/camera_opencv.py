"""A UVC / V4L2 camera through `cv2.VideoCapture`, grabbed in a background thread.

Only the newest frame is kept; `read_latest` hands it out with its capture time (the clock's
`now()` right after the grab returned). The thread watches for the three ways a camera fails
while a run goes on, and `read_latest` then raises `DriverError` with a one-line reason:

* lost: reads fail (or the device reports closed) for `lost_timeout_s`, or no frame at all
  arrives for that long (a read that hangs);
* frozen: the same image (bit-identical, sampled) repeats for `freeze_timeout_s`;
* black: the mean grey level stays under `black_level` for `black_timeout_s`.

Exposure and white balance are locked when the config says so and the backend allows it;
what the device reports back is in `describe()`. Tests inject `capture_factory` (anything
with `isOpened/read/set/get/release`) instead of `cv2.VideoCapture`.
"""
from __future__ import annotations

import threading
import time
import zlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import cv2
import numpy as np

from rodservo.clock import Clock, RealClock
from rodservo.config.fields import setting
from rodservo.drivers.base import Camera, Frame
from rodservo.errors import ConfigError, DriverError

if TYPE_CHECKING:  # pragma: no cover
    from rodservo.config.perception_schema import CameraConfig

_BACKENDS = {"any": cv2.CAP_ANY, "v4l2": getattr(cv2, "CAP_V4L2", 200), "dshow": getattr(cv2, "CAP_DSHOW", 700),
             "msmf": getattr(cv2, "CAP_MSMF", 1400), "avfoundation": getattr(cv2, "CAP_AVFOUNDATION", 1200),
             "gstreamer": getattr(cv2, "CAP_GSTREAMER", 1800), "ffmpeg": getattr(cv2, "CAP_FFMPEG", 1900)}


@dataclass
class OpenCVCameraConfig:
    """A V4L2 / UVC camera through cv2.VideoCapture (driver `opencv`)."""

    backend: Literal["any", "v4l2", "dshow", "msmf", "avfoundation", "gstreamer", "ffmpeg"] = setting(
        "any", doc="cv2 capture backend")
    fourcc: str = setting("MJPG", doc="pixel format requested (4 characters, e.g. MJPG, YUYV); empty = leave as is")
    buffer_size: int = setting(1, min=0, max=64, doc="driver buffer in frames (1 = lowest latency; 0 = leave as is)")
    auto_exposure: bool = setting(False, doc="let the camera control exposure (false: locked at `exposure`)")
    exposure: float | None = setting(None, doc="exposure value in the backend's units (V4L2: 100 µs steps); null = "
                                               "leave as is")
    auto_white_balance: bool = setting(False, doc="let the camera control white balance (false: locked)")
    white_balance_k: float | None = setting(None, gt=1000.0, max=12000.0,
                                            doc="white balance temperature [K] when locked; null = leave as is")
    gain: float | None = setting(None, min=0.0, doc="sensor gain (backend units); null = leave as is")
    resize: bool = setting(False, doc="resize frames to width×height when the camera delivers another size (else: "
                                      "error)")
    open_timeout_s: float = setting(3.0, gt=0.0, max=60.0, doc="time allowed for the first frame after opening [s]")
    lost_timeout_s: float = setting(0.5, gt=0.0, max=60.0,
                                    doc="no good frame (read fails / device closed) for this long = camera lost [s]")
    freeze_timeout_s: float = setting(1.0, gt=0.0, max=60.0,
                                      doc="identical frames for this long = frozen camera [s]")
    black_level: float = setting(8.0, min=0.0, max=255.0, doc="mean grey level under which a frame counts as black")
    black_timeout_s: float = setting(0.5, gt=0.0, max=60.0, doc="black frames for this long = camera fault [s]")

    def validate(self) -> None:
        if self.fourcc and len(self.fourcc) != 4:
            raise ConfigError(f"fourcc: {self.fourcc!r} must have 4 characters (or be empty)")


def _signature(img: np.ndarray) -> int:
    """A cheap fingerprint of an image (a sparse sample) for freeze detection."""
    return zlib.crc32(np.ascontiguousarray(img[::7, ::5]).tobytes())


def quiet_opencv() -> None:
    """Silence OpenCV's own log lines (its backends print WARN/ERROR lines to stderr while probing a
    device that is not there); the driver reports what went wrong in one line of its own. A log
    level the user set in OPENCV_LOG_LEVEL is left as it is."""
    import os

    if "OPENCV_LOG_LEVEL" in os.environ:
        return
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")  # FFmpeg's own lines (AV_LOG_QUIET), read at its first use
    try:
        from cv2.utils import logging as cv_logging

        cv_logging.setLogLevel(cv_logging.LOG_LEVEL_SILENT)
    except Exception:  # noqa: BLE001 - an OpenCV build without the logging API: its lines stay
        pass


class OpenCVCamera(Camera):
    """cv2.VideoCapture camera (see module docstring)."""

    name = "opencv"
    config_cls = OpenCVCameraConfig

    @classmethod
    def from_config(cls, cfg, clock: Clock, **context) -> OpenCVCamera:
        """(`context`: what the factory hands a camera that draws the simulated rod; none is used here.)"""
        return cls(cfg.camera, clock)

    def __init__(self, cfg: CameraConfig, clock: Clock | None = None, capture_factory=None):
        self.cfg = cfg
        self.ocfg = cfg.opencv
        self.clock = clock or RealClock()
        self.capture_factory = capture_factory or cv2.VideoCapture
        self.width, self.height = int(cfg.width), int(cfg.height)
        self._cap: cv2.VideoCapture | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._frame: Frame | None = None
        self._error: str | None = None
        self._count = 0
        self._reported: dict = {}
        self._last_good = 0.0
        self._last_return = 0.0  # when read() last returned (good or not)
        self._why = ""  # why the last read failed

    # ------------------------------------------------------------------ lifecycle
    def _device(self):
        d = self.cfg.device.strip()
        return int(d) if d.lstrip("-").isdigit() else d

    def connect(self) -> None:
        if self._thread is not None:
            return
        dev = self._device()
        api = _BACKENDS[self.ocfg.backend]
        quiet_opencv()  # a missing device is our one line, not OpenCV's dozen WARN/ERROR lines
        try:
            cap = self.capture_factory(dev, api) if api != cv2.CAP_ANY else self.capture_factory(dev)
        except Exception as exc:  # noqa: BLE001 - any backend failure is a driver error
            raise DriverError(f"camera {self.cfg.device!r}: cannot open ({exc})", "camera") from None
        if cap is None or not cap.isOpened():
            raise DriverError(f"camera {self.cfg.device!r}: cannot open device (not present or busy)", "camera")
        self._cap = cap
        self._configure(cap)
        self._error = None
        self._stop.clear()
        self._last_good = self._last_return = self.clock.now()
        self._why = ""
        self._thread = threading.Thread(target=self._grab_loop, args=(cap,), name="camera-grab", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + self.ocfg.open_timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                if self._frame is not None or self._error:
                    break
            time.sleep(0.002)
        with self._lock:
            err, frame = self._error, self._frame
        if err or frame is None:
            self.disconnect()
            raise DriverError(err or f"camera {self.cfg.device!r}: no frame within {self.ocfg.open_timeout_s:g} s "
                              "of opening", "camera")

    def _configure(self, cap) -> None:
        o = self.ocfg

        def put(prop, value):
            try:
                return bool(cap.set(prop, float(value)))
            except Exception:  # noqa: BLE001
                return False

        if o.fourcc:
            put(cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*o.fourcc))
        put(cv2.CAP_PROP_FRAME_WIDTH, self.cfg.width)
        put(cv2.CAP_PROP_FRAME_HEIGHT, self.cfg.height)
        put(cv2.CAP_PROP_FPS, self.cfg.fps)
        if o.buffer_size:
            put(cv2.CAP_PROP_BUFFERSIZE, o.buffer_size)
        # V4L2: 1 = manual, 3 = aperture priority (auto); other backends: 0.25 / 0.75
        if o.auto_exposure:
            put(cv2.CAP_PROP_AUTO_EXPOSURE, 3) or put(cv2.CAP_PROP_AUTO_EXPOSURE, 0.75)
        else:
            put(cv2.CAP_PROP_AUTO_EXPOSURE, 1) or put(cv2.CAP_PROP_AUTO_EXPOSURE, 0.25)
            if o.exposure is not None:
                put(cv2.CAP_PROP_EXPOSURE, o.exposure)
        put(cv2.CAP_PROP_AUTO_WB, 1 if o.auto_white_balance else 0)
        if not o.auto_white_balance and o.white_balance_k is not None:
            put(cv2.CAP_PROP_WB_TEMPERATURE, o.white_balance_k)
        if o.gain is not None:
            put(cv2.CAP_PROP_GAIN, o.gain)

        def get(prop):
            try:
                return float(cap.get(prop))
            except Exception:  # noqa: BLE001
                return float("nan")

        self._reported = {"width": get(cv2.CAP_PROP_FRAME_WIDTH), "height": get(cv2.CAP_PROP_FRAME_HEIGHT),
                          "fps": get(cv2.CAP_PROP_FPS), "auto_exposure": get(cv2.CAP_PROP_AUTO_EXPOSURE),
                          "exposure": get(cv2.CAP_PROP_EXPOSURE), "auto_wb": get(cv2.CAP_PROP_AUTO_WB),
                          "wb_temperature": get(cv2.CAP_PROP_WB_TEMPERATURE)}

    def disconnect(self) -> None:
        self._stop.set()
        t, self._thread = self._thread, None
        if t is not None and t is not threading.current_thread():
            t.join(timeout=1.0)
        cap, self._cap = self._cap, None
        if cap is not None:
            try:
                cap.release()
            except Exception:  # noqa: BLE001
                pass

    # ------------------------------------------------------------------ grabbing
    def _fail(self, reason: str) -> str:
        """Record why the camera is lost (the first reason stands); returns the reason recorded."""
        with self._lock:
            if self._error is None:
                self._error = f"camera {self.cfg.device!r}: {reason}"
            return self._error

    def _grab_loop(self, cap: cv2.VideoCapture) -> None:
        o = self.ocfg
        fail_since = None
        same_since, last_sig = None, None
        black_since = None
        while not self._stop.is_set():
            try:
                opened = cap.isOpened()
                ok, img = cap.read() if opened else (False, None)
            except Exception as exc:  # noqa: BLE001
                opened, ok, img = True, False, None
                why = f"read raised {type(exc).__name__}"
            else:
                why = "device closed" if not opened else "read failed"
            now = self.clock.now()
            self._last_return = now
            if not ok or img is None or getattr(img, "size", 0) == 0:
                self._why = why
                fail_since = now if fail_since is None else fail_since
                if now - fail_since >= o.lost_timeout_s:
                    self._fail(f"lost: {why} for {now - fail_since:.2f} s")
                    return
                time.sleep(0.002)
                continue
            fail_since = None
            if img.ndim == 2:
                img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
            h, w = img.shape[:2]
            if (w, h) != (self.width, self.height):
                if o.resize:
                    img = cv2.resize(img, (self.width, self.height), interpolation=cv2.INTER_AREA)
                else:
                    self._fail(f"delivers {w}x{h}, config asks {self.width}x{self.height} "
                               "(set camera.opencv.resize: true or change width/height)")
                    return
            sig = _signature(img)
            if sig == last_sig:
                same_since = now if same_since is None else same_since
                if now - same_since >= o.freeze_timeout_s:
                    self._fail(f"frozen: identical frames for {now - same_since:.2f} s")
                    return
            else:
                same_since, last_sig = None, sig
            level = float(img[::8, ::8].mean())
            if level < o.black_level:
                black_since = now if black_since is None else black_since
                if now - black_since >= o.black_timeout_s:
                    self._fail(f"black frames (mean level {level:.1f} < {o.black_level:g}) for {now - black_since:.2f} "
                               f"s")
                    return
            else:
                black_since = None
            with self._lock:
                self._count += 1
                self._frame = Frame(image=img, timestamp=now, index=self._count)
                self._last_good = now

    # ------------------------------------------------------------------ reading
    def read_latest(self) -> Frame | None:
        with self._lock:
            err, frame, last = self._error, self._frame, self._last_good
        if err:
            raise DriverError(err, "camera")
        if self._thread is None:
            raise DriverError(f"camera {self.cfg.device!r}: not connected", "camera")
        now = self.clock.now()
        age = now - last
        if age > self.ocfg.lost_timeout_s:
            if now - self._last_return <= self.ocfg.lost_timeout_s and self._why:
                error = self._fail(f"lost: {self._why} for {age:.2f} s")
            else:
                error = self._fail(f"lost: no frame for {age:.2f} s (read hangs)")
            raise DriverError(error, "camera")
        return frame

    def describe(self) -> dict:
        return {"driver": "opencv", "device": self.cfg.device, "requested": [self.width, self.height, self.cfg.fps],
                "reported": self._reported, "frames": self._count}
