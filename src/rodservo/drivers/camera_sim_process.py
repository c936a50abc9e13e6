"""The simulated camera's rendering process (`camera.sim.render_in: process`, a real clock).

Why a process. Beside the loop, a rendering *thread* takes the interpreter's lock for its Python
parts (the rod solver, the renderer's bookkeeping): in `rodservo bench loop` (2 cores) the loop's
centerline stage went from p50 2.7 / p99 4.6 ms (frames rendered on the loop's thread) to p50 7.1 /
p99 12.5 ms beside the thread. A process has an interpreter of its own. Two more things were
needed for the loop to run as if the renderer were not there (`rodservo.cpus`, `cycle_done`):

* the renderer is kept on one CPU (`rodservo.cpus.background_cpu`: the last the loop's process
  may use), and the loop's thread keeps off that CPU while it runs: woken by the loop, Linux
  otherwise often runs it on the loop's own CPU, and stages of 0.2 ms reached 4.3 ms at p99 (the
  loop waiting one scheduler slice);
* the loop wakes it when its cycle's work is done (`SimCamera.cycle_done`), so that it renders while
  the loop sleeps, not beside its compute (a frame is due `latency_s`, 50 ms, after its exposure
  ends: there is time). A script that reads frames without the loop has it woken at each read.

How the two share the work, without locks or pipes the loop could block on (the pattern of the
ur5 driver's workers), in one anonymous shared memory file (`Blocks`):

* the **pose ring** (loop → renderer): every `read_latest` appends (clock time, state) to a ring
  of `POSE_RING` rows and then advances a count: the poses for the elastica (the renderer solves
  the rod itself, `rodservo.drivers.scene.ElasticaScene`), the whole state (poses, grippers, rod
  points: `rodservo.drivers.scene.scene_row`) for a scene with dynamics of its own (MuJoCo); the
  renderer keeps its own copy of the scene from it and renders frame k once the states reach
  the end of its exposure, as the thread does;
* the **frame slots** (renderer → loop): `n_slots` images and their metadata (index, times,
  poses, true centerline, rendering wall and CPU time). The renderer fills publication j's slot
  (j mod n_slots) only once the loop has *taken* publication j − n_slots, then advances the
  published count; the loop copies the new publications out at its next read and advances the
  taken count. A slot is never written while the loop reads it, and the loop never waits;
* the **header**: phase (starting, ready, failed), the camera clock's t₀ (set by the loop once the
  renderer is ready, so no frame falls due while the process starts), the stop flag, the
  newest frame the loop rendered itself (the renderer skips it), the time the renderer waits for
  (`want_t`), the occluders' version, and the error flag with its one-line text;
* a **wake-up pipe**: one byte per wait, written without blocking (a full pipe only means the
  renderer has wake-ups to read already), so the renderer sleeps between frames, not polling.

The renderer ends when the stop flag is set, and by itself when its parent process is gone (it
checks its parent pid at least every 0.25 s); `close` kills it after `stop_timeout_s`. It ignores
Ctrl-C and SIGTERM (sent to the whole process group: the loop decides what happens and then stops
it). A renderer that died is a lost camera at the loop's next read of a due frame (`DriverError`,
source ``camera``); one that failed (the rod unreachable) says why in one line.
"""
from __future__ import annotations

import math
import os
import pickle
import select
import time
from collections.abc import Callable
from typing import TypedDict

import numpy as np

from rodservo.cpus import pin_to_background

POSE_RING = 512  # pose rows (17 s of the loop's 30 Hz reads; the renderer needs the last second at most)
ERR_LEN = 400
OCC_LEN = 65536  # the pickled occluders (a test hook: a few polygons)

# header fields (doubles)
H_PHASE, H_NICE, H_T0, H_T0_SET, H_STOP, H_POSES, H_TAKEN, H_LOOP_DONE, H_WANT_T, H_PUBLISHED, \
    H_OCC_VERSION, H_OCC_LEN, H_ERROR, H_PID = range(14)
H_LEN = 14
STARTING, READY, FAILED = 0.0, 1.0, 2.0

# slot metadata fields (doubles), then the poses, then the true centerline (x, y per point)
M_INDEX, M_TIMESTAMP, M_T_START, M_T_END, M_DELIVERED, M_WALL, M_CPU = range(7)
M_FIXED = 7


def meta_len(pose_len: int, n_points: int) -> int:
    return M_FIXED + pose_len + 2 * n_points


class _Dims(TypedDict):
    """The sizes the shared memory is laid out by (`Blocks`), as handed to the rendering process."""

    n_slots: int
    pose_len: int
    n_points: int
    height: int
    width: int
    render: bool
    row_len: int


class Blocks:
    """The shared memory of one camera and its renderer: one anonymous memory file (Linux memfd),
    mapped by both processes, cut into numpy views (module docstring)."""

    def __init__(self, mm, *, n_slots: int, pose_len: int, n_points: int, height: int, width: int, render: bool,
                 row_len: int | None = None):
        self.mm = mm
        off = 0

        def take(n, dtype, shape):
            nonlocal off
            a = np.frombuffer(mm, dtype=dtype, count=n, offset=off).reshape(shape)
            off += (n * np.dtype(dtype).itemsize + 7) // 8 * 8
            return a

        mlen = meta_len(pose_len, n_points)
        row_len = pose_len if row_len is None else row_len
        self.header = take(H_LEN, np.float64, (H_LEN,))
        self.rows = take(POSE_RING * (1 + row_len), np.float64, (POSE_RING, 1 + row_len))
        self.metas = take(n_slots * mlen, np.float64, (n_slots, mlen))
        self.occ = take(OCC_LEN, np.uint8, (OCC_LEN,))
        self.err = take(ERR_LEN, np.uint8, (ERR_LEN,))
        self.slots = take(n_slots * height * width * 3, np.uint8, (n_slots, height, width, 3)) if render else None

    @staticmethod
    def size(*, n_slots: int, pose_len: int, n_points: int, height: int, width: int, render: bool,
             row_len: int | None = None) -> int:
        def r8(n):
            return (n + 7) // 8 * 8
        row_len = pose_len if row_len is None else row_len
        return (8 * (H_LEN + POSE_RING * (1 + row_len) + n_slots * meta_len(pose_len, n_points)) + r8(OCC_LEN)
                + r8(ERR_LEN) + (r8(n_slots * height * width * 3) if render else 0))


def main() -> None:
    """The rendering process (`python -m rodservo.drivers.camera_sim_process`, started by
    `RenderProcess`): its settings come pickled on standard input."""
    import mmap
    import signal
    import sys

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C and SIGTERM go to the loop (the whole process
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # group gets them), which stops us: the stop flag, or SIGKILL
    args = pickle.load(sys.stdin.buffer)
    sys.stdin.close()
    dims = {k: args[k] for k in ("n_slots", "pose_len", "n_points", "height", "width", "render", "row_len")}
    mm = mmap.mmap(args["mem_fd"], Blocks.size(**dims))
    os.close(args["mem_fd"])
    b = Blocks(mm, **dims)
    b.header[H_PID] = os.getpid()
    try:
        _serve(args["cfg"], b, args["wake_fd"], args["parent_pid"], args["nice"], args["sampled"], **dims)
    except BaseException as exc:  # noqa: BLE001 - one line for the loop, then leave
        from rodservo.errors import DriverError

        msg = str(exc) if isinstance(exc, DriverError) else \
            f"sim camera: rendering failed ({exc.__class__.__name__}: {exc})"
        write_error(b, msg)
        b.header[H_PHASE] = FAILED


def write_error(b: Blocks, msg: str) -> None:
    raw = msg.encode("utf-8", "replace")[:ERR_LEN - 1]
    b.err[:len(raw)] = np.frombuffer(raw, dtype=np.uint8)
    b.err[len(raw)] = 0
    b.header[H_ERROR] = 1.0


def read_error(b: Blocks) -> str | None:
    """The renderer's one-line error, or None."""
    if not b.header[H_ERROR]:
        return None
    return b.err.tobytes().split(b"\0", 1)[0].decode("utf-8", "replace") or "sim camera: rendering failed"


def _serve(cfg, b: Blocks, wake_fd: int, parent_pid: int, nice: int | None, sampled, *, n_slots: int,
           pose_len: int, n_points: int, height: int, width: int, render: bool, row_len: int) -> None:
    import cv2

    from rodservo.drivers.camera_sim_frames import SimFrames
    from rodservo.drivers.scene import ElasticaScene, SampledScene

    header, rows, metas, slots, occ = b.header, b.rows, b.metas, b.slots, b.occ
    if nice is not None:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, max(nice, os.getpriority(os.PRIO_PROCESS, 0)))
        except OSError:
            pass
    try:
        header[H_NICE] = os.getpriority(os.PRIO_PROCESS, 0)
    except OSError:
        header[H_NICE] = math.nan
    cv2.setNumThreads(1)  # the second core, not both
    scene: ElasticaScene | SampledScene
    add: Callable[[float, np.ndarray], None]
    if sampled is None:  # rows are poses: the elastica is solved here
        scene = elastica = ElasticaScene(cfg)
        add = elastica.add
    else:  # rows are whole states (`rodservo.drivers.scene.scene_row`)
        scene = samples = SampledScene(*sampled)
        add = samples.add_row
    cam = SimFrames(cfg, scene, render=render)
    if render and cam.effects.image_effects:
        cam._webcam().background(0)  # the caches built before the first frame
    header[H_PHASE] = READY

    def gone() -> bool:
        return bool(header[H_STOP]) or os.getppid() != parent_pid

    def sleep(timeout: float) -> None:
        ready, _, _ = select.select([wake_fd], [], [], timeout)
        if ready:
            try:
                os.read(wake_fd, 4096)
            except OSError:
                pass

    while not header[H_T0_SET]:
        if gone():
            return
        time.sleep(0.005)
    cam._t0 = header[H_T0]
    seen_rows = 0
    occ_version = 0.0

    def ingest() -> float:
        """New pose rows into the renderer's history; the newest pose time seen."""
        nonlocal seen_rows
        n = int(header[H_POSES])
        first = max(seen_rows, n - POSE_RING + 8)  # rows the loop may be overwriting are left out
        for i in range(first, n):
            row = rows[i % POSE_RING]
            add(float(row[0]), row[1:].copy())
        seen_rows = n
        return scene.latest_t()

    k, published = 0, 0
    while not gone():
        if header[H_OCC_VERSION] != occ_version:  # new occluders (a test hook): taken once read whole
            version, size = header[H_OCC_VERSION], int(header[H_OCC_LEN])
            try:
                occluders = pickle.loads(occ[:size].tobytes()) if size else []
            except Exception:  # noqa: BLE001 - written meanwhile: read again
                occluders = None
            if occluders is not None and header[H_OCC_VERSION] == version:
                cam.occluders, occ_version = occluders, version
        seen = ingest()
        t_end = cam.capture_interval(k)[1]
        if seen < t_end:
            header[H_WANT_T] = t_end
            if ingest() < t_end:  # (a read between the check and the request: seen again)
                sleep(0.25)
            continue
        # behind (a slow frame, a loaded CPU): the newest frame the poses cover, as a camera drops frames
        k = max(k, cam.newest_covered(seen))
        done = int(header[H_LOOP_DONE])
        if done >= k:  # the loop's read rendered it (this process was late)
            k = done + 1
            continue
        if published - n_slots >= int(header[H_TAKEN]):  # the loop has not taken the slot's last frame yet
            header[H_WANT_T] = seen + 1e-9  # woken by its next read
            sleep(0.25)
            continue
        w0, c0 = time.perf_counter(), time.process_time()
        frame = cam._make_frame(k)
        s = published % n_slots
        if slots is not None and frame.image is not None:
            slots[s] = frame.image
        m = metas[s]
        m[M_INDEX], m[M_TIMESTAMP] = frame.index, frame.timestamp
        m[M_T_START], m[M_T_END] = frame.meta["exposure"]
        m[M_DELIVERED] = frame.meta["delivered"]
        m[M_FIXED:M_FIXED + pose_len] = np.asarray(frame.meta["pose"], dtype=np.float64).ravel()
        m[M_FIXED + pose_len:] = np.asarray(frame.truth, dtype=np.float64).ravel()
        m[M_WALL], m[M_CPU] = time.perf_counter() - w0, time.process_time() - c0
        published += 1
        header[H_PUBLISHED] = published  # after the slot: the loop reads it only then
        k += 1


class RenderProcessUnavailable(Exception):
    """A rendering process cannot be set up here (SimCamera then renders in a thread)."""


class RenderProcess:
    """The loop's side of the rendering process: starts it, feeds it the poses the loop reads, takes
    the frames it renders (module docstring). Every call returns at once; none waits on the renderer
    except `wait_ready` (at connect) and `close`.

    The process is ``python -m rodservo.drivers.camera_sim_process`` (not multiprocessing: a spawned
    child would import the user's main script again), given the shared memory file and the wake-up
    pipe's read end as inherited file descriptors and its settings pickled on standard input."""

    start_timeout_s = 60.0  # an interpreter, numpy, OpenCV and the renderer's caches (a slow CI machine)
    stop_timeout_s = 2.0  # at most one frame's rendering; then it is killed

    def __init__(self, cfg, *, render: bool, n_slots: int, pose_len: int, height: int, width: int,
                 nice: int | None, sampled: tuple[int, int] | None = None):
        """`sampled`: (poses, rod points) of a scene that is not quasi-static (its rows are whole
        states, `rodservo.drivers.scene.scene_row`); None: the elastica (rows are poses)."""
        import mmap
        import subprocess
        import sys

        import rodservo

        row_len = int(pose_len) if sampled is None else int(sampled[0]) + 6 + 2 * int(sampled[1])
        dims = _Dims(n_slots=int(n_slots), pose_len=int(pose_len), n_points=int(cfg.perception.n_points),
                     height=int(height), width=int(width), render=bool(render), row_len=row_len)
        self.row_len = row_len
        self.n_slots, self.pose_len, self.n_points = dims["n_slots"], dims["pose_len"], dims["n_points"]
        size = Blocks.size(**dims)
        try:
            mem_fd = os.memfd_create("rodservo-sim-camera", os.MFD_CLOEXEC)
        except (AttributeError, OSError) as exc:  # not Linux
            raise RenderProcessUnavailable(f"no anonymous shared memory here ({exc})") from None
        wake_r, self._wake_w = os.pipe()
        try:
            try:
                os.ftruncate(mem_fd, size)
                self._mm = mmap.mmap(mem_fd, size)
            except OSError as exc:  # e.g. a file-size limit (RLIMIT_FSIZE) below its 5 MB
                os.close(self._wake_w)
                raise RenderProcessUnavailable(f"cannot size its {size / 1e6:.1f} MB of shared memory "
                                               f"({exc})") from None
            self.b = Blocks(self._mm, **dims)
            self.b.header[H_LOOP_DONE] = -1.0  # no frame rendered by the loop yet (the memory starts zeroed: frame 0)
            self.b.header[H_WANT_T] = math.inf
            env = dict(os.environ)
            src = os.path.dirname(os.path.dirname(os.path.abspath(rodservo.__file__)))  # where this rodservo is
            env["PYTHONPATH"] = os.pathsep.join([src] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
            try:
                self.proc = subprocess.Popen([sys.executable, "-m", "rodservo.drivers.camera_sim_process"],
                                             stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, env=env,
                                             pass_fds=(mem_fd, wake_r), close_fds=True)
            except OSError as exc:
                os.close(self._wake_w)
                raise RenderProcessUnavailable(f"cannot start it ({exc})") from None
            stdin = self.proc.stdin
            assert stdin is not None  # a pipe (PIPE above)
            try:
                pickle.dump(dict(dims, cfg=cfg, mem_fd=mem_fd, wake_fd=wake_r, parent_pid=os.getpid(), nice=nice,
                                 sampled=None if sampled is None else tuple(int(v) for v in sampled)), stdin)
                stdin.close()
            except OSError:  # it died at once: wait_ready says so
                pass
        finally:
            os.close(mem_fd)
            os.close(wake_r)
        os.set_blocking(self._wake_w, False)
        self.cpu = pin_to_background(self.proc.pid)  # (`rodservo.cpus`: the loop keeps off that CPU)
        self._poses = 0
        self._taken = 0
        self._woken_for = math.nan
        self._newest_t = -math.inf
        self.defer_wake = False  # True once the loop calls `cycle_done`: the renderer is woken there, not at the read
        self.wakes_dropped = 0

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def nice(self) -> int | None:
        v = self.b.header[H_NICE]
        return None if not self.b.header[H_PHASE] or math.isnan(v) else int(v)

    def wait_ready(self) -> None:
        """Until the renderer has built its caches; DriverError if it fails, dies or takes too long."""
        from rodservo.errors import DriverError

        deadline = time.monotonic() + self.start_timeout_s
        while self.b.header[H_PHASE] == STARTING:
            if self.proc.poll() is not None:
                raise DriverError(f"sim camera: the rendering process died while starting (exit code "
                                  f"{self.proc.returncode})", "camera")
            if time.monotonic() > deadline:
                raise DriverError(f"sim camera: the rendering process did not start within "
                                  f"{self.start_timeout_s:g} s", "camera")
            time.sleep(0.01)
        if self.b.header[H_PHASE] == FAILED:
            raise DriverError(self.error() or "sim camera: the rendering process failed", "camera")

    def start_clock(self, t0: float) -> None:
        """The camera clock's t₀: the renderer starts on its frames."""
        self.b.header[H_T0] = t0
        self.b.header[H_T0_SET] = 1.0

    def push_pose(self, t: float, pose) -> None:
        """The poses the loop read at clock time t; wakes the renderer once the time it waits for has come."""
        header = self.b.header
        row = self.b.rows[self._poses % POSE_RING]
        row[0] = t
        row[1:] = np.asarray(pose, dtype=np.float64).ravel()
        self._poses += 1
        header[H_POSES] = self._poses  # after the row
        self._newest_t = t
        if not self.defer_wake:
            self.wake_if_due()

    def wake_if_due(self) -> None:
        """Wake the renderer once the poses reach the time it waits for (once per wait)."""
        want = self.b.header[H_WANT_T]
        if self._newest_t >= want and want != self._woken_for:
            self._woken_for = want
            self._wake()

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"w")
        except OSError:  # full: the renderer has wake-ups to read already; closed: it is gone
            self.wakes_dropped += 1

    def take(self, keep: int) -> list[tuple]:
        """The frames published since the last call (the newest `keep` of them copied out), oldest
        first: (Frame, rendering wall time [s], rendering CPU time [s]) each, the Frame as the
        camera's own `_make_frame` makes it."""
        from rodservo.drivers.base import Frame

        b = self.b
        published = int(b.header[H_PUBLISHED])
        out = []
        pl = self.pose_len
        for j in range(max(self._taken, published - keep), published):
            m = b.metas[j % self.n_slots]
            meta = {"pose": m[M_FIXED:M_FIXED + pl].copy(), "exposure": (float(m[M_T_START]), float(m[M_T_END])),
                    "delivered": float(m[M_DELIVERED])}
            frame = Frame(image=b.slots[j % self.n_slots].copy() if b.slots is not None else None,
                          timestamp=float(m[M_TIMESTAMP]), index=int(m[M_INDEX]),
                          truth=m[M_FIXED + pl:].reshape(self.n_points, 2).copy(), meta=meta)
            out.append((frame, float(m[M_WALL]), float(m[M_CPU])))
        if published != self._taken:
            self._taken = published
            b.header[H_TAKEN] = published  # after the copies: the renderer may fill those slots again
        return out

    def note_loop_rendered(self, k: int) -> None:
        self.b.header[H_LOOP_DONE] = max(self.b.header[H_LOOP_DONE], float(k))

    def set_occluders(self, occluders) -> None:
        from rodservo.errors import DriverError

        blob = pickle.dumps(list(occluders or []))
        if len(blob) > OCC_LEN:
            raise DriverError(f"sim camera: occluders too large for the rendering process ({len(blob)} bytes, "
                              f"at most {OCC_LEN})", "camera")
        self.b.occ[:len(blob)] = np.frombuffer(blob, dtype=np.uint8)
        self.b.header[H_OCC_LEN] = len(blob)
        self.b.header[H_OCC_VERSION] += 1.0

    def error(self) -> str | None:
        return read_error(self.b)

    def alive(self) -> bool:
        return self.proc.poll() is None

    @property
    def exitcode(self) -> int | None:
        return self.proc.poll()

    def close(self) -> None:
        """Stop the renderer: the stop flag and a wake-up, then (after `stop_timeout_s`) SIGKILL."""
        import subprocess

        self.b.header[H_STOP] = 1.0
        self._wake()
        try:
            self.proc.wait(self.stop_timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(2.0)
        try:
            os.close(self._wake_w)
        except OSError:
            pass


if __name__ == "__main__":
    main()
