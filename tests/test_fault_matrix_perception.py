"""Camera / perception fault matrix, at loop level: `Loop` on the simulated rig with
`perception.source: image` (real renderer + image pipeline), on a `SimClock`.

Faults are injected at the lowest layer available: the sim camera's `occluders` (drawn by the
renderer) or a camera wrapper that returns manipulated frames from a given (simulated) time.
Each row asserts the behaviour: *stop* (exit 1, robots stopped, nothing sent after the fault
but zero) or *hold* (zero commands while the fault lasts; resume when it clears; stop after
`loop.hold_timeout_s` when it does not). Stop rows print the time from the injected fault to
the robots' stop call (`pytest -s` shows it).
"""
from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from conftest import near_target_config

from rodservo.bench.occlusion import make_occluder
from rodservo.clock import SimClock
from rodservo.drivers.base import Camera
from rodservo.errors import DriverError
from rodservo.loop import EXIT_CONVERGED, EXIT_FAULT, EXIT_TIME_LIMIT
from rodservo.session import build_session
from rodservo.sim.camera import marker_points_xy

T_FAULT = 1.0  # [s] after the start, in simulated time
HOLD_TIMEOUT = 0.5  # short, to keep the stop rows fast


class FaultCamera(Camera):
    """Wraps the sim camera; from `t_fault` to `t_clear` (None = for ever) applies `fault` to
    each frame: fault(wrapper, frame) → the frame to return (or None), or raises."""

    def __init__(self, inner, clock, fault, t_fault=T_FAULT, t_clear=None):
        self.inner, self.clock, self.fault = inner, clock, fault
        self.t_fault, self.t_clear = t_fault, t_clear
        self.last = None
        self.active_cycles = 0

    def connect(self):
        self.inner.connect()

    def disconnect(self):
        self.inner.disconnect()

    def active(self) -> bool:
        t = self.clock.now()
        return t >= self.t_fault and (self.t_clear is None or t < self.t_clear)

    def read_latest(self):
        if self.active():
            self.active_cycles += 1
            return self.fault(self, self.last)
        frame = self.inner.read_latest()
        self.last = frame
        return frame


def make_loop(cfg, camera_fault=None, **fault_kw):
    clock = SimClock()
    s = build_session(cfg, clock)
    s.robot.connect()
    s.camera.connect()
    cam = FaultCamera(s.camera, clock, camera_fault, **fault_kw) if camera_fault is not None else s.camera
    rec = {"sent": [], "hold": [], "t": [], "conf": [], "valid": [], "stop_t": None}
    orig_stop = s.robot.stop

    def stop(timeout=0.5):
        if rec["stop_t"] is None:
            rec["stop_t"] = clock.now()
        return orig_stop(timeout)

    s.robot.stop = stop

    def on_cycle(loop, view):
        rec["t"].append(loop.t_start + view.record.t)
        rec["sent"].append(np.asarray(view.record.sent, float).copy())
        rec["hold"].append(view.record.hold)
        res = loop.last_centerline
        rec["valid"].append(bool(res is not None and res.valid))
        rec["conf"].append(float(res.confidence) if res is not None and res.valid else 0.0)

    loop = s.loop(on_cycle=on_cycle)
    loop.camera = cam
    return loop, s, rec


def image_config(**loop_changes):
    cfg = near_target_config()
    cfg.perception.source = "image"
    cfg.loop.hold_timeout_s = HOLD_TIMEOUT
    for k, v in loop_changes.items():
        setattr(cfg.loop, k, v)
    return cfg


def report(name, res, rec, t_fault=T_FAULT):
    if rec["stop_t"] is not None:
        print(f"\n[fault row] {name}: {res.outcome} ({res.reason}); fault at {t_fault:.3f} s, robots stopped at "
              f"{rec['stop_t']:.3f} s: fault → stop {rec['stop_t'] - t_fault:.3f} s "
              f"(loop fault_to_stop_s from detection: {res.summary.get('fault_to_stop_s')})")


def assert_stopped_after(res, s, rec, t_fault=T_FAULT, reason=None, max_delay=None):
    assert res.exit_code == EXIT_FAULT, res.reason
    if reason is not None:
        assert reason in res.reason, res.reason
    assert res.summary["stop_confirmed"] is True
    assert np.all(s.robot._active == 0)
    assert rec["stop_t"] is not None and rec["stop_t"] >= t_fault
    if max_delay is not None:
        assert rec["stop_t"] - t_fault <= max_delay, rec["stop_t"] - t_fault


def assert_held_during(rec, t0, t1, settle=0.0):
    """Every cycle in [t0 + settle, t1) held and sent zero."""
    n = 0
    for t, sent, hold in zip(rec["t"], rec["sent"], rec["hold"], strict=False):
        if t0 + settle <= t < t1:
            n += 1
            assert hold, f"cycle at {t:.3f} s acted during the fault"
            assert np.all(sent == 0), f"cycle at {t:.3f} s sent {sent}"
    assert n > 0


def assert_acting_after(rec, t):
    later = [(h, sent) for tt, sent, h in zip(rec["t"], rec["sent"], rec["hold"], strict=False) if tt >= t]
    assert later and any(not h for h, _ in later), "never resumed"
    assert any(np.any(sent != 0) for h, sent in later if not h), "resumed but never moved"


# ------------------------------------------------------------------ camera faults (frames)


def _raise(cam, last):
    raise DriverError("camera disappeared (USB unplugged)", "camera")


def test_camera_disappears_stops_at_once():
    cfg = image_config()
    loop, s, rec = make_loop(cfg, _raise)
    res = loop.run(max_seconds=10)
    report("camera disappears (DriverError)", res, rec)
    assert_stopped_after(res, s, rec, reason="camera disappeared", max_delay=1.0 / 30 + 1e-6)
    assert all(t < T_FAULT for t in rec["t"])  # no cycle completed after the fault


def _frozen(cam, last):
    return last  # the same old frame again: its timestamp ages


def _dropped(cam, last):
    return None


def _old(cam, last):
    f = cam.inner.read_latest()
    return dataclasses.replace(f, timestamp=f.timestamp - 0.5)  # frames 500 ms old


@pytest.mark.parametrize("name,fault", [("camera freezes", _frozen), ("frames dropped (None)", _dropped),
                                        ("frames older than the age limit", _old)])
def test_stale_or_missing_frames_hold_then_stop(name, fault):
    cfg = image_config()
    loop, s, rec = make_loop(cfg, fault)
    res = loop.run(max_seconds=10)
    report(name, res, rec)
    age = cfg.camera.max_frame_age_s
    assert_stopped_after(res, s, rec, reason=f"hold for more than {HOLD_TIMEOUT:g} s",
                         max_delay=age + HOLD_TIMEOUT + 2.0 / 30)
    assert_held_during(rec, T_FAULT, rec["stop_t"], settle=age + 1.0 / 30)


def _black(cam, last):
    f = cam.inner.read_latest()
    return dataclasses.replace(f, image=np.zeros_like(f.image))


def _overexposed(cam, last):
    f = cam.inner.read_latest()
    return dataclasses.replace(f, image=np.full_like(f.image, 255))


def _no_rod(cam, last):
    """The rod removed from the scene: the frame rendered again without it (markers kept)."""
    from rodservo.sim.camera import render_scene

    f = cam.inner.read_latest()
    inner = cam.inner
    r = inner.pose_source()
    far = np.array([[50.0, 50.0], [50.01, 50.0]])  # a rod far outside the view
    img = render_scene(inner.camera, inner.cfg.camera.sim, far, inner.world.marker_grippers(r))
    return dataclasses.replace(f, image=img)


def _marker_lost(cam, last):
    """The right marker drawn over in the table colour (a marker lost)."""
    inner = cam.inner
    r = inner.pose_source()
    mk = inner.camera.project(marker_points_xy(inner.world.marker_grippers(r), inner.cfg.camera.sim.marker_offset))
    inner.occluders = [{"center": mk[1], "radius": 2.0 * inner.cfg.camera.sim.marker_radius_px,
                        "color": tuple(inner.cfg.camera.sim.background)}]
    return inner.read_latest()


def _cut(cam, last):
    """The rod cut in two: table colour over a stretch of it (table visible in the gap)."""
    f = cam.inner.read_latest()
    img = f.image.copy()
    c = f.truth[25]
    cv2.circle(img, (int(round(c[0])), int(round(c[1]))), 20,
               tuple(int(x) for x in cam.inner.cfg.camera.sim.background), -1)
    return dataclasses.replace(f, image=img)


def _folded(cam, last):
    """A stretch of the rod folded back over itself: a second dark strand beside its right third."""
    f = cam.inner.read_latest()
    img = f.image.copy()
    c = f.truth
    d = c[2] - c[0]
    nrm = np.array([-d[1], d[0]]) / np.hypot(*d)
    strand = c[:20] + 9.0 * nrm
    cv2.polylines(img, [np.round(strand).astype(np.int32).reshape(-1, 1, 2)], False,
                  tuple(int(x) for x in cam.inner.cfg.camera.sim.rod_color), 8)
    return dataclasses.replace(f, image=img)


def _jumped(cam, last):
    """The view jumps (camera knocked): the frame shifted by 40 px."""
    f = cam.inner.read_latest()
    img = np.roll(f.image, (40, 30), axis=(0, 1))
    return dataclasses.replace(f, image=img)


@pytest.mark.parametrize("name,fault,reason", [
    ("black frames", _black, "markers"),
    ("overexposed frames", _overexposed, "markers"),
    ("rod not found (removed)", _no_rod, "no rod"),
    ("a marker lost (drawn over)", _marker_lost, "markers"),
    ("centerline invalid: cut", _cut, "centerline not valid"),
    ("centerline invalid: folded", _folded, "centerline not valid"),
])
def test_invalid_centerline_holds_then_stops(name, fault, reason):
    cfg = image_config()
    loop, s, rec = make_loop(cfg, fault)
    res = loop.run(max_seconds=10)
    report(name, res, rec)
    assert_stopped_after(res, s, rec, reason=f"hold for more than {HOLD_TIMEOUT:g} "
                                             f"s", max_delay=HOLD_TIMEOUT + 2.0 / 30)
    assert reason in res.reason, res.reason
    assert_held_during(rec, T_FAULT, rec["stop_t"])
    # no valid centerline was acted on after the fault
    assert not any(v for t, v in zip(rec["t"], rec["valid"], strict=False) if t >= T_FAULT)


@pytest.mark.parametrize("name,fault,lasts,stale", [
    ("camera freezes", _frozen, 0.5, True),
    ("frames dropped (None)", _dropped, 0.5, True),
    ("centerline jump", _jumped, 0.3, False),
    ("rod not found", _no_rod, 0.5, False),
])
def test_faults_that_clear_hold_then_resume(name, fault, lasts, stale):
    """A fault shorter than the hold limit: hold while it lasts, act again once it clears (a stale
    frame is noticed only once it is older than camera.max_frame_age_s)."""
    cfg = image_config(hold_timeout_s=2.0)
    loop, s, rec = make_loop(cfg, fault, t_clear=T_FAULT + lasts)
    res = loop.run(max_seconds=T_FAULT + 1.5)
    assert res.exit_code in (EXIT_TIME_LIMIT, EXIT_CONVERGED), res.reason
    settle = cfg.camera.max_frame_age_s + 1.0 / 30 if stale else 0.0
    assert_held_during(rec, T_FAULT, T_FAULT + lasts, settle=settle)
    assert_acting_after(rec, T_FAULT + lasts)


# ------------------------------------------------------------------ occlusion by a hand


def test_hand_over_the_rod_for_one_second_holds_then_resumes_and_converges():
    cfg = near_target_config()
    cfg.perception.source = "image"  # hold_timeout_s stays at its default (2 s) > the 1 s occlusion
    t_on, t_off = 1.0, 2.0
    state = {}

    def hand(cam, last):
        inner = cam.inner
        if "occ" not in state:  # placed once, over a fifth of the rod where it is when the hand comes
            f = inner.read_latest()
            state["occ"] = make_occluder(f.truth[::-1], 0.2, "middle", "hand", np.random.default_rng(0))
        inner.occluders = [state["occ"]]
        return inner.read_latest()

    loop, s, rec = make_loop(cfg, hand, t_fault=t_on, t_clear=t_off)
    orig = loop.camera.read_latest

    def read_latest():  # the hand leaves: the occluder goes
        if loop.camera.clock.now() >= t_off:
            s.camera.occluders = []
        return orig()

    loop.camera.read_latest = read_latest
    res = loop.run(max_seconds=40)
    assert res.exit_code == EXIT_CONVERGED, res.reason
    assert res.summary["final_t3_px"] <= 2.0
    during = [(v, c, h) for t, v, c, h in zip(rec["t"], rec["valid"], rec["conf"], rec["hold"], strict=False)
              if t_on <= t < t_off]
    assert during and all(h for _, _, h in during), "acted while a fifth of the rod was hidden"
    # the centerline stayed valid and continuous (bridged), only its confidence was low
    assert np.mean([v for v, _, _ in during]) >= 0.9
    confs = [c for v, c, _ in during if v]
    assert max(confs) < cfg.perception.min_confidence and min(confs) > 0.6
    assert_held_during(rec, t_on, t_off)
    assert_acting_after(rec, t_off)
    after = [c for t, v, c in zip(rec["t"], rec["valid"], rec["conf"], strict=False) if t >= t_off + 0.1 and v]
    assert np.median(after) >= 0.95
    held_s = sum(1 for t, h in zip(rec["t"], rec["hold"], strict=False) if h and t >= t_on) / cfg.loop.rate_hz
    print(f"\n[fault row] hand over a fifth of the rod {t_on:g}-{t_off:g} s: held {held_s:.2f} s, "
          f"confidence while hidden {min(confs):.2f}-{max(confs):.2f}, resumed, converged at "
          f"{rec['t'][-1]:.2f} s, T3 {res.summary['final_t3_px']:.2f} px")
