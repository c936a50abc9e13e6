"""The simulated camera (camera driver `sim`): renders the simulated rod between the grippers.

`SimCamera` draws a scene (`rodservo.drivers.scene.RodScene`: the rod's points and the grippers'
poses at a time) through the simulated pinhole camera (`rodservo.sim.camera`), and returns the
true centerline with each frame: the robot driver's own scene where it has one (MuJoCo's rod),
else the elastica between the grippers' poses from a pose source (the simulated arms' true
poses, or for hardware-in-the-loop runs the poses measured by another driver).

It runs on its own clock, as a USB webcam does. Frame k is exposed over
[t_k, t_k + exposure] with t_k = t_0 + k / f, f = ``camera.fps`` × (1 + clock_error_ppm·1e-6),
t_0 = the time of `connect` + ``phase_s``, and delivered at t_k + exposure + ``latency_s``.
`read_latest` returns the newest *delivered* frame (None before the first), the same object
again until a newer one is delivered (or, on a simulated clock, `occluders`, a test hook,
changes), so the loop's newest-frame and frame-age logic sees what it would see from a real
camera:

* ``Frame.timestamp`` = the capture time, **mid-exposure** t_k + exposure / 2 (the instant the
  image shows on average; the truth is taken there);
* ``Frame.index`` = k (frames that were delivered between two reads are skipped, as the
  OpenCV driver's newest-frame grabber skips them);
* ``Frame.truth`` = the true centerline at the capture time, through the same camera model
  (tilt and distortion included);
* ``Frame.meta``: ``pose`` (the stacked gripper poses at the capture time), ``exposure``
  (start, end), ``delivered`` (the delivery time).

The scene is recorded at each read and at `connect` (`scene.record(now)`: the elastica's keeps
the poses with their clock times for a short while; a simulator with a state of its own has
stepped to now), and a frame is rendered from the scene at its capture time (the poses
interpolated, the rod there); with motion blur at instants spread over its exposure (the rod at
the exposure's start, middle and end, its points interpolated between them). The scene is
recorded on the loop's thread only (in `read_latest` and `connect`), so a simulated robot is
never advanced from two threads.

Where frames are rendered depends on the clock:

* **a real clock** (`rodservo run`, `bench loop`): a process of the camera's own
  (``camera.sim.render_in`` ``process``, the default: `rodservo.drivers.camera_sim_process`) or a
  thread (``thread``, for comparison) renders each
  frame as it falls due — as soon as the poses the loop has seen reach the end of its exposure
  — and keeps the newest few; `read_latest` only picks the newest one whose delivery time has
  come, so the loop's camera stage is the cost of taking a frame, as with a real camera's
  grabber thread. A frame whose rendering ends after its delivery time is delivered when it
  ends (never early); when the renderer falls behind it skips to the newest frame the poses
  cover, as a camera drops frames. A frame that is due but not rendered yet (the renderer
  starved of CPU on a loaded machine) is replaced by the renderer's newest one while that is
  at most ``camera.max_frame_age_s`` less one frame period old (a late frame, as from a busy
  camera: the loop still accepts it); older
  than that, the read renders the due frame itself, with a rod solver of its own (the
  renderer's caches are read-only once built; `loop_rendered` counts them), so a starved
  renderer never makes the loop hold on stale frames: it costs the loop the rendering, as on a
  simulated clock. A rendering process that died is a lost camera (DriverError) at that read.
  `render_s` / `render_cpu_s` hold each frame's rendering wall and CPU time in the renderer. It
  runs at a lower priority than the loop's thread (`render_priority`: `render_nice` = 10
  nice levels lower, but not below nice 0 unless the loop is there: 0 beside a loop at
  ``loop.nice`` -10, 1 beside one at 0; Linux sets nice values per thread; elsewhere it keeps the
  loop's; `render_thread_nice` says what it got), so on a busy CPU the loop's cycle goes first and
  the frame is rendered in the cycle's idle rest (it is due 50 ms after its exposure ends), while
  other programs at the default priority do not starve it (a thread at nice 10 beside CPU hogs at
  0 fell behind and the loop rendered its frames: `bench/render_cost.py --loop-nice`). A
  rendering error (the rod unreachable) is raised by the next
  `read_latest`. `occluders` apply to the frames rendered after they change.
* **a simulated clock** (`SimClock`: `--sim-time`, the tests, the benches): lazily, in
  `read_latest` on the loop's thread, only the frames that are read; every run is
  deterministic (the same seed gives the same frames) and the camera stage is the render
  time. The ideal preset (no exposure, latency or phase) renders exactly today's frames at
  the loop's 30 Hz read instants.

A process, not a thread, by default: a thread shares the interpreter's lock with the loop, and
measured in the loop that doubled its centerline stage (camera_sim_process's docstring); the
process costs the loop the copy of each frame (0.9 MB, the camera stage's p50 0.25 ms).
"""
from __future__ import annotations

import array
import collections
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

import numpy as np

from rodservo.clock import Clock
from rodservo.config.fields import setting
from rodservo.drivers.base import Camera, Frame
from rodservo.drivers.camera_sim_frames import PoseHistory, SimFrames  # noqa: F401 (PoseHistory: re-exported)
from rodservo.drivers.scene import ElasticaScene, ForkableScene, RodScene, scene_row
from rodservo.errors import DriverError
from rodservo.sim.camera import SimCameraConfig

if TYPE_CHECKING:  # pragma: no cover
    from rodservo.config.schema import Config
    from rodservo.drivers.camera_sim_process import RenderProcess

def render_priority(loop_nice: int, by: int) -> int:
    """The rendering thread's nice value beside a loop thread at `loop_nice`: `by` levels lower,
    but not below the other programs' default (0) unless the loop is already there, and at most
    19 (a loop at nice -10, as ``loop.nice`` sets it: 0; a loop at 0: 1). The camera stands in for
    hardware that other programs do not starve; it only yields to the loop."""
    if by <= 0:
        return loop_nice
    return max(loop_nice, min(19, loop_nice + by, max(loop_nice + 1, 0)))


def _lower_priority(by: int) -> int | None:
    """Give the calling thread `render_priority` of its nice value (Linux sets it per thread, and
    lowering one's own priority needs no privilege); its nice value then, or None where the OS
    does not allow it."""
    try:
        tid = threading.get_native_id()
        now = os.getpriority(os.PRIO_PROCESS, tid)
        want = render_priority(now, by)
        if want != now:
            os.setpriority(os.PRIO_PROCESS, tid, want)
        return os.getpriority(os.PRIO_PROCESS, tid)
    except (AttributeError, OSError):
        return None


@dataclass
class SimCameraBlock(SimCameraConfig):
    """The simulated camera (driver `sim`): a pinhole camera above the table and how it renders the
    scene; the dry run's camera is the `webcam` preset unless the config says `ideal`."""

    render_in: Literal["process", "thread"] = setting(
        "process", doc="where a real clock's frames are rendered: 'process' (a rendering process of the camera's own: "
                       "it has its own interpreter, so it never holds the loop's; the default) or 'thread' (a thread "
                       "in the loop's process, as before; for comparison: `rodservo bench loop --camera-render`); "
                       "a simulated clock renders on the loop's thread, deterministically, either way")
    preset: Literal["ideal", "webcam"] = setting(
        "webcam", doc="camera effects: 'webcam' (a Logitech C270-class USB webcam in lab light, see "
                      "rodservo/sim/webcam.py; the dry run's default) or 'ideal' (none: the exact renderer the "
                      "packaged models were trained on); every effect key below left null takes the preset's "
                      "value, a value overrides it")


class SimCamera(SimFrames, Camera):
    """Renders the simulated rod between the grippers' poses on its own clock (module docstring)."""

    name = "sim"
    config_cls = SimCameraBlock
    needs_pose_source = True
    simulated = True
    ground_truth = True
    render_nice = 10  # the rendering thread runs this many nice levels below the loop (`render_priority`): the loop
    # first

    @classmethod
    def from_config(cls, cfg: Config, clock: Clock, *, scene: RodScene | None = None,
                    pose_source: Callable[[], np.ndarray] | None = None, render: bool = False,
                    **context) -> SimCamera:
        """The camera drawing `scene` (or the elastica between the poses of `pose_source`); the factory's
        other `context`, if any, is not used."""
        if scene is None:
            if pose_source is None:
                raise DriverError("sim camera: needs a scene or a pose source", "camera")
            scene = ElasticaScene(cfg, pose_source)
        return cls(cfg, scene, None, clock, render=render or cfg.perception.source == "image")

    def __init__(self, cfg: Config, world, pose_source: Callable[[], np.ndarray] | None, clock: Clock,
                 render: bool = True, rng: np.random.Generator | None = None, threaded: bool | None = None):
        """`world`: a `RodScene` to draw (`pose_source` None), or an elastica solver (`SimWorld`)
        drawn between the poses `pose_source` gives (an `ElasticaScene` of the two)."""
        if pose_source is not None:
            world = ElasticaScene(cfg, pose_source, world)
        elif not isinstance(world, RodScene):
            raise TypeError(f"sim camera: {type(world).__name__} is not a scene (rodservo.drivers.scene.RodScene)")
        SimFrames.__init__(self, cfg, world, render=render, rng=rng)
        self.pose_source = pose_source if pose_source is not None else getattr(world, "pose_source", None)
        self.clock = clock
        self._frame: Frame | None = None
        self._drawn: tuple = ()
        self.connected = False
        self.threaded = (not clock.simulated) if threaded is None else bool(threaded)  # module docstring
        self.render_in = getattr(self.style, "render_in", "process")  # (threaded) a process or a thread: module
        # docstring
        self._proc: RenderProcess | None = None  # the rendering process (threaded, render_in 'process')
        self._loop_scene: RodScene | None = None  # the loop's own rod solver for a frame it renders itself (threaded)
        self._loop_rng = np.random.default_rng(2)
        self.loop_rendered = 0  # frames the loop's read rendered itself (the thread was late: a starved CPU)
        # a due frame not rendered yet: the thread's newest one is taken while it is at most this old (the loop's
        # frame-age limit less one frame period: the next read still finds one it accepts), else the read renders
        # the due one itself (module docstring)
        self.take_late_within_s = max(0.5 * float(cfg.camera.max_frame_age_s),
                                      float(cfg.camera.max_frame_age_s) - 1.0 / float(cfg.camera.fps))
        # rendered frames kept: those still in flight (delivered `latency` after their exposure) and the newest one
        self._keep = int(math.ceil(self.latency / self.period)) + 3
        self._ready: collections.deque = collections.deque(maxlen=self._keep)
        self._error: Exception | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._wake = threading.Event()  # set by the loop's read once the poses reach `_want_t`
        self._want_t = math.inf
        self.render_s = array.array("d")  # per rendered frame (threaded): wall time [s]
        self.render_cpu_s = array.array("d")  # ... and the rendering thread's CPU time [s]
        self.render_thread_nice: int | None = None  # the rendering thread's nice value (None: not set here, module
        # docstring)
        self.render_pid: int | None = None  # the rendering process (render_in 'process')
        self.render_fallback: str | None = None  # why a rendering process could not be set up (then: a thread)

    @property
    def world(self):
        """The elastica solver of an `ElasticaScene` (None for another scene)."""
        return getattr(self.scene, "world", None)

    @property
    def render_on_cpu(self) -> int | None:
        """The CPU the rendering process is pinned to (`rodservo.cpus.pin_to_background`), or None (no
        process, or not pinned). The loop keeps its own thread off it while it runs (`Loop.run`)."""
        proc = self._proc
        return None if proc is None else proc.cpu

    # -- Camera ------------------------------------------------------------------------------
    def connect(self) -> None:
        self.disconnect()
        if self.threaded:
            if self.render and self.effects.image_effects:
                self._webcam().background(0)  # the renderer's caches built now (then read-only, shared by both threads)
        if self.threaded and self.render_in == "process":
            from rodservo.drivers.camera_sim_process import RenderProcessUnavailable

            try:
                self._start_process()
                return
            except RenderProcessUnavailable as exc:  # no shared memory here (a file-size limit, no memfd): a thread
                self.render_in, self.render_fallback = "thread", str(exc)
        if self.threaded and self._loop_scene is None:
            scene = self.scene
            if not isinstance(scene, ForkableScene):
                raise DriverError(f"sim camera: rendering in a thread needs a scene with fork() (a copy for the "
                                  f"loop's reads); {type(scene).__name__} has none", "camera")
            self._loop_scene = scene.fork()
        self._start_clock()
        if self.threaded:
            self._stop = threading.Event()
            self._want_t = math.inf
            self._thread = threading.Thread(target=self._render_loop, name=f"rodservo-sim-camera-{id(self):x}",
                                            daemon=True)
            self._thread.start()

    def _start_process(self) -> None:
        """Start the rendering process, wait until it is ready, then start the camera's clock (so no
        frame falls due while it starts)."""
        from rodservo.drivers.camera_sim_process import RenderProcess

        now = self.clock.now()
        self.scene.record(now)
        pose = np.asarray(self.scene.poses_at(now), dtype=float)
        try:
            mine = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
            nice = render_priority(mine, self.render_nice)
        except (AttributeError, OSError):
            nice = None
        sampled = None if self.scene.quasi_static else (pose.size, int(self.scene.rod_at(now).shape[0]))
        proc = RenderProcess(self.cfg, render=self.render, n_slots=self._keep + 1, pose_len=pose.size,
                             height=self.height, width=self.width, nice=nice, sampled=sampled)
        try:
            proc.wait_ready()
        except BaseException:
            proc.close()
            raise
        self._proc, self.render_pid, self.render_thread_nice = proc, proc.pid, proc.nice
        self._drawn = ()
        now = self._start_clock()
        proc.push_pose(now, self._row(now))
        proc.start_clock(self.t0)

    def _row(self, now: float) -> np.ndarray:
        """What the rendering process is handed at `now`: the poses (a quasi-static scene: it solves
        the rod itself), or the scene's whole state (`rodservo.drivers.scene.scene_row`)."""
        if self.scene.quasi_static:
            return np.asarray(self.scene.poses_at(now), dtype=float)
        return scene_row(self.scene, now)

    def _start_clock(self) -> float:
        """Connected from now: the camera's clock starts (frame 0's exposure begins `phase_s` from
        now), nothing rendered or ready yet, the scene recorded at now; returns now."""
        self.connected = True
        now = self.clock.now()
        self._t0 = now + self.effects.phase_s
        self._frame = None
        self.scene.record(now)
        with self._lock:
            self._ready.clear()
            self._error = None
        return now

    def _read_from_process(self, now: float, proc: RenderProcess) -> Frame | None:
        """`read_latest` with the rendering process (module docstring of camera_sim_process)."""
        drawn = tuple(id(o) for o in self.occluders)
        if drawn != self._drawn:
            proc.set_occluders(self.occluders)
            self._drawn = drawn
        proc.push_pose(now, self._row(now))
        for frame, wall, cpu in proc.take(self._keep):
            if self._ready and frame.index <= self._ready[-1].index:
                continue  # rendered by a read meanwhile (the renderer was late): that frame stays the one served
            self._ready.append(frame)
            self.render_s.append(wall)
            self.render_cpu_s.append(cpu)
        error = proc.error()
        if error is not None:
            raise DriverError(error, "camera")
        k, frame = self._served(now, tuple(self._ready))
        if frame is None and k >= 0:  # due, and the renderer's newest is too old: dead, or starved of CPU
            if not proc.alive():
                raise DriverError(f"sim camera: the rendering process died (exit code {proc.exitcode})",
                                  "camera")
            frame = self._make_frame(k)  # rendered here, with this process's own solver
            self.loop_rendered += 1
            proc.note_loop_rendered(k)
            self._ready.append(frame)
        return frame

    def _served(self, now: float, ready: tuple) -> tuple[int, Frame | None]:
        """(k, frame): the newest delivered frame index and the ready frame a read serves for it —
        frame k itself, or while frame k is not rendered yet the renderer's newest one if it is at
        most `take_late_within_s` old (a busy CPU). (k ≥ 0, None): the read must render frame k;
        (−1, None): none delivered yet."""
        k = self.newest_delivered(now)
        frame = next((f for f in reversed(ready) if f.index <= k), None)
        late = k >= 0 and (frame is None or frame.index < k)
        if late and (frame is None or now - frame.timestamp > self.take_late_within_s):
            return k, None
        return k, frame

    def read_latest(self) -> Frame | None:
        if not self.connected:
            raise DriverError("sim camera: read before connect", "camera")
        now = self.clock.now()
        self.scene.record(now)  # on the loop's thread: a simulator advances to now here
        proc = self._proc
        if proc is not None:
            return self._read_from_process(now, proc)
        if self._thread is not None:
            with self._lock:
                error = self._error
                ready = tuple(self._ready)
            if now >= self._want_t:  # the rendering thread waits for poses up to then: wake it (once)
                self._want_t = math.inf
                self._wake.set()
            if error is not None:
                raise error
            k, frame = self._served(now, ready)
            if frame is None and k >= 0:  # due, and the thread's newest is too old (it starved of CPU): rendered here,
            # with the loop's own solver
                frame = self._make_frame(k)
                self.loop_rendered += 1
                with self._lock:
                    self._ready.append(frame)
            return frame
        k = self.newest_delivered(now)
        if k < 0:
            return None
        drawn = tuple(id(o) for o in self.occluders)
        if self._frame is None or self._frame.index != k or drawn != self._drawn:
            self._frame, self._drawn = self._make_frame(k), drawn  # occluders changed: the frame again, with them
        return self._frame

    def cycle_done(self) -> None:
        """The loop's cycle is done: the rendering process is woken now (if a frame's poses came with this
        cycle's read), so that it renders while the loop sleeps rather than beside its compute. A caller
        that never calls this (a script reading frames) has the renderer woken at each read instead."""
        proc = self._proc
        if proc is not None:
            proc.defer_wake = True
            proc.wake_if_due()

    def disconnect(self) -> None:
        self.connected = False
        proc, self._proc = self._proc, None
        if proc is not None:
            proc.close()
        thread, self._thread = self._thread, None
        if thread is not None:
            self._stop.set()
            self._wake.set()
            thread.join(2.0)  # at most one frame's rendering; a daemon thread in any case

    # -- the rendering thread (a real clock) -----------------------------------------------
    def _render_loop(self) -> None:
        """Render each frame once the poses the loop has seen reach the end of its exposure (the
        loop's next read wakes this thread: one wake-up per frame, no polling)."""
        k, stop = 0, self._stop
        self.render_thread_nice = _lower_priority(self.render_nice)
        try:
            while not stop.is_set():
                t_end = self.capture_interval(k)[1]
                seen = self.scene.latest_t()
                if seen < t_end:
                    self._wake.clear()
                    self._want_t = t_end
                    seen = self.scene.latest_t()  # (a read between the check and the request: seen again)
                    if seen < t_end:
                        self._wake.wait(0.25)
                    continue
                # behind (a slow frame, a loaded CPU): the newest frame the poses cover, as a camera drops frames
                k = max(k, self.newest_covered(seen))
                with self._lock:
                    done = max((f.index for f in self._ready), default=-1)
                if done >= k:  # the loop's read rendered it (this thread was late)
                    k = done + 1
                    continue
                w0, c0 = time.perf_counter(), time.thread_time()
                frame = self._make_frame(k)
                self.render_s.append(time.perf_counter() - w0)
                self.render_cpu_s.append(time.thread_time() - c0)
                with self._lock:
                    self._ready.append(frame)
                k += 1
        except DriverError as exc:
            with self._lock:
                self._error = exc
        except Exception as exc:  # noqa: BLE001 - the loop sees it as a camera fault, one line
            with self._lock:
                self._error = DriverError(f"sim camera: rendering failed ({exc.__class__.__name__}: {exc})", "camera")

    # -- one frame, on the calling thread ------------------------------------------------
    def _own(self):
        """(scene, noise generator) of the calling thread: the loop's read has its own when the
        rendering thread runs (no solver state shared between threads)."""
        if self._thread is not None and threading.current_thread() is not self._thread and self._loop_scene is not None:
            return self._loop_scene, self._loop_rng
        return self.scene, self.rng
