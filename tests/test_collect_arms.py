"""Collection on the arms runs through the one loop: a frozen camera holds then stops, a
protective stop stops both arms within the bound, finished chunks are kept intact.

The `fake` driver (threaded arm controllers in real time, fault injection in their own thread)
and the simulated camera rendering the rod between its true poses."""
from __future__ import annotations

import time

import numpy as np
import pytest

from rodservo.clock import RealClock
from rodservo.config.schema import Config
from rodservo.drivers.base import Camera
from rodservo.drivers.registry import build_rig
from rodservo.errors import Fault
from rodservo.learning import dataset as dsio
from rodservo.learning.collect import collect_to_folder

STOP_BOUND_S = 0.5


def _cfg() -> Config:
    cfg = Config()
    cfg.robot.driver = "fake"
    cfg.loop.hold_timeout_s = 0.5
    return cfg


class FreezingCamera(Camera):
    """The rig's camera, frozen (the same frame again and again) once `freeze_at` clock time passes."""

    def __init__(self, inner: Camera, clock, freeze_at: float):
        self.inner, self.clock, self.freeze_at = inner, clock, freeze_at
        self.width, self.height = inner.width, inner.height
        self.last = None
        self.frozen_since: float | None = None

    def connect(self):
        self.inner.connect()
        self.freeze_at += self.clock.now()

    def disconnect(self):
        self.inner.disconnect()

    def read_latest(self):
        if self.clock.now() < self.freeze_at or self.last is None:
            self.last = self.inner.read_latest()
        elif self.frozen_since is None:
            self.frozen_since = self.clock.now()
        return self.last


def _intact(out, n_chunk):
    """Every chunk file on disk reads back whole, with `n_chunk` samples and finite data — but the
    last, the one the stop interrupted, which keeps the samples taken before the stop (fewer, and
    its header says why it stopped)."""
    chunks = dsio.scan_chunks(out)
    last = max(chunks) if chunks else None
    for idx, path in chunks.items():
        arrays, header = dsio.read_chunk(path)
        assert header["samples"] == len(arrays["centerlines"]) == len(arrays["poses"]) == len(arrays["t"])
        if header.get("stopped"):
            assert idx == last and 0 < header["samples"] < n_chunk
        else:
            assert header["samples"] == n_chunk
        assert np.all(np.isfinite(arrays["centerlines"])) and np.all(np.isfinite(arrays["poses"]))
    return chunks


def _last_commands_zero(robot):
    for name in robot.arm_names:
        rec = robot.received(name)
        assert rec, f"arm {name} received nothing"
        assert np.all(rec[-1][1] == 0), f"arm {name}: last command {rec[-1][1]} is not a stop"


def test_a_frozen_camera_during_a_collection_holds_then_stops_and_keeps_finished_chunks(tmp_path):
    cfg = _cfg()
    clock = RealClock()
    rig = build_rig(cfg, clock)
    rig.camera = FreezingCamera(rig.camera, clock, freeze_at=1.4)
    out = tmp_path / "d"
    with pytest.raises(Fault) as err:
        collect_to_folder(cfg, out, 80, chunk_size=15, via_drivers=True, record_every=1, show_progress=False, rig=rig)
    assert "hold for more than 0.5 s: camera frame too old" in str(err.value)
    assert "stopped after" in str(err.value)
    chunks = _intact(out, 15)
    assert 1 <= len(chunks) < 7
    manifest = dsio.read_manifest(out)
    assert manifest["complete"] is False and len(manifest["chunks"]) == len(chunks)
    _last_commands_zero(rig.robot)
    # while holding nothing moved: every command received after the frame went stale (+ the
    # age limit, + the fake's latency) is zero
    stale = rig.camera.frozen_since + cfg.camera.max_frame_age_s + 0.05
    after = [c for name in rig.robot.arm_names for t, c in rig.robot.received(name) if t > stale]
    assert after and all(np.all(c == 0) for c in after)


def test_a_protective_stop_during_a_collection_stops_both_arms_within_the_bound(tmp_path):
    cfg = _cfg()
    clock = RealClock()
    rig = build_rig(cfg, clock)
    t_fault = 1.3
    rig.robot.inject("left", "protective_stop", at=t_fault, after_motion=True)  # (a loaded PC starts late)
    out = tmp_path / "d"
    t0 = time.monotonic()
    with pytest.raises(Fault) as err:
        collect_to_folder(cfg, out, 80, chunk_size=15, via_drivers=True, record_every=1, show_progress=False, rig=rig)
    assert "arm 'left': protective stop" in str(err.value)
    chunks = _intact(out, 15)
    assert 1 <= len(chunks) < 7
    # the fault came t_fault after the first motion; the loop's stop call (both arms at once) within the bound
    fault_at = rig.robot.motion_started_at + t_fault
    stops = [t for t in rig.robot.stop_calls if t >= fault_at]
    assert stops, "no stop after the fault"
    latency = stops[0] - fault_at
    assert latency < STOP_BOUND_S, f"stop {latency * 1000:.0f} ms after the fault"
    _last_commands_zero(rig.robot)
    assert time.monotonic() - t0 < 30
    print(f"protective stop during collect: both arms commanded to stop {latency * 1000:.0f} ms after the fault, "
          f"{len(chunks)} finished chunks kept")


def test_a_stopped_chunk_keeps_its_samples_and_resume_continues_from_the_last_kept_one(tmp_path):
    """A protective stop in the middle of a chunk: the samples measured before it are kept (and the
    message says so); --resume collects only the rest of that chunk and then the next ones."""
    cfg = _cfg()
    out = tmp_path / "d"
    rig = build_rig(cfg, RealClock())
    rig.robot.inject("left", "protective_stop", at=1.6, after_motion=True)  # ~48 samples at 30 Hz: inside chunk 0
    with pytest.raises(Fault) as err:
        collect_to_folder(cfg, out, 80, chunk_size=60, via_drivers=True, record_every=1, show_progress=False, rig=rig)
    msg = str(err.value)
    chunks = _intact(out, 60)
    assert list(chunks) == [0], msg
    before, header = dsio.read_chunk(chunks[0])
    k = header["samples"]
    assert "protective stop" in header["stopped"]
    assert f"stopped after {k} of 60 samples" in msg
    assert f"the {k} samples taken before the stop are kept in chunk_00000.npz" in msg
    assert f"--resume continues from sample {k + 1}" in msg
    manifest = dsio.read_manifest(out)
    assert manifest["complete"] is False and manifest["samples"] == k

    rep = collect_to_folder(cfg, out, 80, chunk_size=60, via_drivers=True, record_every=1, show_progress=False,
                            resume=True)
    assert rep.complete and rep.samples == 80
    chunks = dsio.scan_chunks(out)
    after, header = dsio.read_chunk(chunks[0])
    assert header["samples"] == 60 and "stopped" not in header
    for key in ("centerlines", "poses", "t"):  # the kept samples are the chunk's first ones, unchanged
        np.testing.assert_array_equal(after[key][:k], before[key])
    assert np.all(np.diff(after["t"]) > 0)  # and the continuation comes after them
    assert dsio.read_chunk(chunks[1])[1]["samples"] == 20
    assert dsio.read_manifest(out)["complete"] is True
