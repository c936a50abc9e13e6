"""Camera drivers at the cv2.VideoCapture level: a fake capture object yields scripted frames."""
import threading
import time

import cv2
import numpy as np
import pytest

from rodservo.clock import SimClock
from rodservo.config.perception_schema import CameraConfig
from rodservo.drivers.camera_opencv import OpenCVCamera
from rodservo.drivers.camera_replay import ReplayCamera
from rodservo.errors import DriverError


def _img(k, w=64, h=48):
    img = np.full((h, w, 3), 100, np.uint8)
    img[k % h, :, :] = 250  # every k gives a different image
    img[:, k % w, 1] = (37 * k) % 256
    return img


class FakeCapture:
    """Stands in for cv2.VideoCapture. `script(k)` gives the k-th read: an image, None (read
    fails), 'closed' (isOpened becomes False) or 'hang' (read blocks). Each read advances the
    SimClock by 1/fps and sleeps a little real time."""

    def __init__(self, script, clock, fps=30.0, opened=True):
        self.script, self.clock, self.dt = script, clock, 1.0 / fps
        self.opened = opened
        self.k = 0
        self.props = {}
        self.released = False
        self.hang = threading.Event()

    def isOpened(self):
        return self.opened

    def read(self):
        time.sleep(0.001)
        out = self.script(self.k)
        self.k += 1
        if isinstance(out, str) and out == "hang":
            self.hang.wait(5.0)
            return False, None
        self.clock.advance(self.dt)
        if isinstance(out, str) and out == "closed":
            self.opened = False
            return False, None
        if out is None:
            return False, None
        return True, out.copy()

    def set(self, prop, value):
        self.props[prop] = value
        return True

    def get(self, prop):
        return self.props.get(prop, 0.0)

    def release(self):
        self.released = True
        self.hang.set()


def _cfg(**opencv):
    cfg = CameraConfig(driver="opencv", device="0", width=64, height=48)
    cfg.opencv.lost_timeout_s = 0.2
    cfg.opencv.freeze_timeout_s = 0.3
    cfg.opencv.black_timeout_s = 0.2
    cfg.opencv.open_timeout_s = 2.0
    for k, v in opencv.items():
        setattr(cfg.opencv, k, v)
    return cfg


def _camera(script, cfg=None, opened=True):
    clock = SimClock(100.0)
    caps = []

    def factory(dev, *api):
        assert dev == 0
        cap = FakeCapture(script, clock, opened=opened)
        caps.append(cap)
        return cap

    cam = OpenCVCamera(cfg or _cfg(), clock=clock, capture_factory=factory)
    return cam, clock, caps


def _wait_error(cam, timeout=3.0, clock=None):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        try:
            cam.read_latest()
        except DriverError as exc:
            return str(exc)
        time.sleep(0.005)
        if clock is not None:  # the loop's clock goes on even when the camera delivers nothing
            clock.advance(0.01)
    raise AssertionError("no DriverError raised")


def test_frames_are_delivered_newest_only_with_capture_time():
    cam, clock, caps = _camera(lambda k: _img(k))
    cam.connect()
    try:
        time.sleep(0.05)
        f1 = cam.read_latest()
        time.sleep(0.05)
        f2 = cam.read_latest()
        assert f1 is not None and f2.index > f1.index + 1  # frames in between were dropped
        assert f2.image.shape == (48, 64, 3) and f2.image.dtype == np.uint8
        assert f2.timestamp <= clock.now() and f2.timestamp > 100.0
        assert abs((f2.timestamp - f1.timestamp) - (f2.index - f1.index) / 30.0) < 1e-6  # stamped at grab
    finally:
        cam.disconnect()
    assert caps[0].released


def test_settings_are_requested():
    cam, clock, caps = _camera(lambda k: _img(k), _cfg(exposure=150.0, white_balance_k=4500.0))
    cam.connect()
    cam.disconnect()
    p = caps[0].props
    assert p[cv2.CAP_PROP_FRAME_WIDTH] == 64 and p[cv2.CAP_PROP_FRAME_HEIGHT] == 48
    assert p[cv2.CAP_PROP_FPS] == 30.0 and p[cv2.CAP_PROP_BUFFERSIZE] == 1
    assert p[cv2.CAP_PROP_AUTO_EXPOSURE] == 1 and p[cv2.CAP_PROP_EXPOSURE] == 150.0  # locked exposure
    assert p[cv2.CAP_PROP_AUTO_WB] == 0 and p[cv2.CAP_PROP_WB_TEMPERATURE] == 4500.0
    assert p[cv2.CAP_PROP_FOURCC] == cv2.VideoWriter_fourcc(*"MJPG")


def test_cannot_open():
    cam, _, _ = _camera(lambda k: _img(k), opened=False)
    with pytest.raises(DriverError, match="cannot open"):
        cam.connect()


def test_no_first_frame():
    cfg = _cfg(open_timeout_s=0.1, lost_timeout_s=10.0)
    cam, _, _ = _camera(lambda k: None, cfg)
    with pytest.raises(DriverError):
        cam.connect()


def test_device_lost_read_fails():
    cam, _, _ = _camera(lambda k: _img(k) if k < 20 else None)
    cam.connect()
    try:
        msg = _wait_error(cam)
        assert "lost" in msg and "read failed" in msg and "\n" not in msg
    finally:
        cam.disconnect()


def test_device_closed():
    cam, clock, _ = _camera(lambda k: _img(k) if k < 10 else "closed")
    cam.connect()
    try:
        msg = _wait_error(cam, clock=clock)
        assert "device closed" in msg or "no frame" in msg
    finally:
        cam.disconnect()


def test_read_hangs():
    cam, clock, caps = _camera(lambda k: _img(k) if k < 5 else "hang")
    cam.connect()
    try:
        time.sleep(0.05)
        assert cam.read_latest() is not None
        clock.advance(0.5)  # the loop's clock goes on while the grab thread is stuck
        assert "no frame for" in _wait_error(cam)
    finally:
        cam.disconnect()


def test_frozen_frames():
    frozen = _img(3)
    cam, _, _ = _camera(lambda k: _img(k) if k < 10 else frozen)
    cam.connect()
    try:
        assert "frozen" in _wait_error(cam)
    finally:
        cam.disconnect()


def test_black_frames():
    cam, _, _ = _camera(lambda k: _img(k) if k < 10
                        else np.random.default_rng(k).integers(0, 4, (48, 64, 3), dtype=np.uint8))
    cam.connect()
    try:
        assert "black" in _wait_error(cam)
    finally:
        cam.disconnect()


def test_short_glitches_are_tolerated():
    # one failed read in ten, and two identical frames in a row, stay below every timeout
    cam, _, _ = _camera(lambda k: None if k % 10 == 5 else _img(k // 2))
    cam.connect()
    try:
        time.sleep(0.3)
        assert cam.read_latest() is not None
    finally:
        cam.disconnect()


def test_wrong_size_error_or_resize():
    cam, _, _ = _camera(lambda k: _img(k, 128, 96))
    with pytest.raises(DriverError, match="128x96"):
        cam.connect()
    cam, _, _ = _camera(lambda k: _img(k, 128, 96), _cfg(resize=True))
    cam.connect()
    try:
        assert cam.read_latest().image.shape == (48, 64, 3)
    finally:
        cam.disconnect()


# ---------------------------------------------------------------------------- replay


def _folder(tmp_path, n=5):
    for k in range(n):
        cv2.imwrite(str(tmp_path / f"frame_{k:04d}.png"), _img(k))
    return tmp_path


def _replay_cfg(path, rate=10.0, at_end="error"):
    cfg = CameraConfig(driver="replay", width=64, height=48)
    cfg.replay.path = str(path)
    cfg.replay.rate = rate
    cfg.replay.at_end = at_end
    return cfg


def test_replay_folder_in_order_at_rate(tmp_path):
    clock = SimClock(5.0)
    cam = ReplayCamera(_replay_cfg(_folder(tmp_path)), clock)
    cam.connect()
    f = cam.read_latest()
    assert f.index == 0 and f.timestamp == 5.0 and np.array_equal(f.image, _img(0))
    clock.advance(0.25)  # 10 Hz: frame 2 is due
    f = cam.read_latest()
    assert f.index == 2 and f.timestamp == pytest.approx(5.2) and np.array_equal(f.image, _img(2))
    clock.advance(0.3)
    with pytest.raises(DriverError, match="replay ended"):
        cam.read_latest()


def test_replay_loop_and_hold(tmp_path):
    _folder(tmp_path, 3)
    clock = SimClock()
    cam = ReplayCamera(_replay_cfg(tmp_path, at_end="loop"), clock)
    cam.connect()
    clock.advance(0.41)  # frame 4 = frame 1 of the second pass
    f = cam.read_latest()
    assert f.index == 4 and np.array_equal(f.image, _img(1))
    clock2 = SimClock()
    cam2 = ReplayCamera(_replay_cfg(tmp_path, at_end="hold"), clock2)
    cam2.connect()
    clock2.advance(1.0)
    f = cam2.read_latest()
    assert f.index == 2 and f.timestamp == pytest.approx(0.2)  # goes stale


def test_replay_missing_path(tmp_path):
    with pytest.raises(DriverError, match="not found"):
        ReplayCamera(_replay_cfg(tmp_path / "nope"), SimClock()).connect()


def test_replay_video_recorded_rate(tmp_path):
    path = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 20.0, (64, 48))
    if not w.isOpened():
        pytest.skip("no video writer in this cv2 build")
    for k in range(6):
        w.write(_img(k * 5))
    w.release()
    clock = SimClock()
    cam = ReplayCamera(_replay_cfg(path, rate=None), clock)
    cam.connect()
    assert cam.rate == pytest.approx(20.0)
    clock.advance(0.16)  # frame 3 due at 20 Hz
    f = cam.read_latest()
    assert f.index == 3 and f.image.shape == (48, 64, 3)
    assert np.abs(f.image.astype(int) - _img(15).astype(int)).mean() < 10  # lossy codec
    clock.advance(1.0)
    with pytest.raises(DriverError, match="replay ended"):
        cam.read_latest()
