"""Training data from random robot motions (paper Section IV-A, V-B: 40 000 samples).

Each sample is the centerline c̄ (N pixel points, first at the right gripper), the stacked
gripper poses r (3 per arm, base frames) and a time stamp.

Motion: a random-waypoint walk. Waypoints are drawn uniformly inside every arm's workspace
box and accepted only if the safety limits accept them (`CommandLimiter.pose_violation`:
the box and `robot.gripper_distance` between the grippers in the table frame). The walk goes
to each waypoint in straight small steps (at most `step_s` seconds of saturation speed per
axis) and records a sample after every step; a step whose pose the limits refuse ends that
leg and a new waypoint is drawn. Small steps keep the rod on a continuous equilibrium branch
(the solver warm-starts from the previous shape); it may still snap through, as a real rod.

Chunks: the data is produced in chunks of `chunk_size` valid samples. Chunk i is a walk of
its own, seeded by (seed, i) and started from the configured start poses and buckle, so
chunks are independent: they can be made in parallel worker processes (numpy's BLAS is held
to one thread per process: faster for the solver's small products, and the same numbers
whatever the number of workers), and `--resume` regenerates exactly the missing ones — an interrupted and resumed
collection gives the same dataset as an uninterrupted one.

Two paths:

* ``driver sim`` (default): the fast path (`rodservo.sim.shapes`, beside the simulator: the
  start-up PCA fit uses it too) — SimWorld solves the rod at each pose directly,
  the centerline comes from the simulator's truth or from the rendered image through the
  image pipeline (`source`). Shapes that leave the image are skipped (a camera sees nothing
  there), as are poses the solver cannot hold; both are counted by reason.
* a real driver (``ur5``, ``fake``; or ``sim`` with ``via_drivers``): the `CollectWalk` policy
  runs in the one loop (`rodservo.loop.Loop`, with its whole safety net: health, frame age,
  holds, arms-following, overruns, one stop), the arms moving at the configured saturation
  speed (times `speed`) through the central limits; a new frame's centerline is recorded
  every `record_every` cycles with the poses measured at the frame's capture time. A fault
  stops the arms and ends the collection (exit 1); the chunks finished before are kept, and so
  are the samples of the stopped chunk taken before the stop (measured under the same safety
  net): written as that chunk, short, they are continued by ``--resume`` from the last kept
  sample (the walk goes on from where the arms are, its waypoints seeded by (seed, i, kept)).
"""
from __future__ import annotations

import dataclasses
import os
import signal
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from rodservo.config.schema import Config
from rodservo.controller.control.homing import ReturnToStart  # noqa: F401 - the way back, shared with `rodservo home`
from rodservo.controller.control.policy import HOLD_CAMERA, Policy, StepInfo
from rodservo.errors import InputError, WriteError
from rodservo.sim.shapes import ChunkResult, PoseSampler, collect_arrays, sim_chunk, step_sizes  # noqa: F401

# ---------------------------------------------------------------------------------------
# helpers shared by both paths


def collection_meta(cfg: Config, *, source: str, driver: str, seed: int, chunk_size: int, step_s: float) -> dict:
    """What a dataset records about how it was made (checked by --resume, copied into models)."""
    from rodservo.models import camera_meta

    return {
        "n_points": int(cfg.perception.n_points),
        "image_size": [int(cfg.camera.width), int(cfg.camera.height)],
        "camera": camera_meta(cfg),
        "source": source,
        "driver": driver,
        "seed": int(seed),
        "chunk_size": int(chunk_size),
        "step_s": float(step_s),
        "n_arms": len(cfg.robot.arms),
        "rod": {"mode": cfg.rod.mode, "length": float(cfg.rod.length), "segments": int(cfg.rod.segments)},
        "workspace_min": [list(map(float, a.workspace_min)) for a in cfg.robot.arms],
        "workspace_max": [list(map(float, a.workspace_max)) for a in cfg.robot.arms],
        "gripper_distance": [float(v) for v in cfg.robot.gripper_distance],
    }


# keys that must match for --resume to continue a dataset
RESUME_KEYS = ("n_points", "image_size", "camera", "source", "driver", "seed", "chunk_size", "step_s", "n_arms",
               "rod", "workspace_min", "workspace_max", "gripper_distance")


def limit_blas_threads(n: int = 1) -> int | None:
    """Limit numpy's OpenBLAS to `n` threads (the rod solver's small products run several times
    faster single-threaded, and parallel workers must not fight over the cores). Returns the
    previous thread count (None if OpenBLAS was not found)."""
    import ctypes
    import glob

    done = None
    libdir = os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs")
    for lib in glob.glob(os.path.join(libdir, "*openblas*")):
        try:
            handle = ctypes.CDLL(lib)
        except OSError:
            continue
        for name in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                     "openblas_set_num_threads64_", "openblas_set_num_threads"):
            fn = getattr(handle, name, None)
            if fn is not None:
                get = getattr(handle, name.replace("set_", "get_"), None)
                done = int(get()) if get is not None else None
                fn(int(n))
                break
    return done


# ---------------------------------------------------------------------------------------
# chunked collection to a folder (both paths)


class Stop(Exception):
    """SIGTERM received: finish nothing more, keep what is written."""


class CollectInterrupted(KeyboardInterrupt):
    """A stop signal ended a collection on the arms; `line` says what is kept (the samples taken before it
    are on disk, `--resume` continues from the next one) and where the arms were left."""

    def __init__(self, line: str, *, complete: bool = False, arms_home: bool = False):
        super().__init__(line)
        self.line = line
        self.complete = complete  # every sample is on disk (the signal came on the way back, or after)
        self.arms_home = arms_home  # the arms are at their start_pose


def _plan(samples: int, chunk_size: int) -> list[tuple[int, int]]:
    n_chunks = int(np.ceil(samples / chunk_size))
    return [(i, min(chunk_size, samples - i * chunk_size)) for i in range(n_chunks)]


_QUEUE = None


def _worker_init(queue):
    # The parent handles Ctrl-C / SIGTERM and terminates the workers (SIGTERM, default action).
    global _QUEUE
    from rodservo.signals import worker_defaults

    worker_defaults()
    limit_blas_threads(1)
    _QUEUE = queue


def _worker(job):
    cfg, index, n, seed, source, step_s, out, header = job
    from rodservo.learning.dataset import write_chunk

    def progress(k):
        if _QUEUE is not None:
            _QUEUE.put(k)

    res = sim_chunk(cfg, index, n, seed=seed, source=source, step_s=step_s, progress=progress)
    entry = write_chunk(out, index, res.centerlines, res.poses, res.t,
                        dict(header, skipped=res.skipped, reasons=res.reasons, seconds=round(res.seconds, 3)))
    return entry, res.reasons, res.seconds


@dataclass
class CollectReport:
    samples: int
    skipped: int
    chunks_done: int
    chunks_total: int
    seconds: float
    resumed_chunks: int
    complete: bool
    reasons: dict
    continued: int = 0  # samples of a stopped chunk kept from before and continued (the robot path)


def collect_to_folder(cfg: Config, out: str | Path, samples: int, *, seed: int = 0,
                      source: Literal["image", "truth"] | None = None,
                      driver: str | None = None, chunk_size: int = 2000, step_s: float = 0.3,
                      resume: bool = False, workers: int = 1, via_drivers: bool = False, speed: float = 1.0,
                      record_every: int = 3, show_progress: bool = True, sinks=(), rig=None,
                      on_chunk=None, collected_with: list[str] | None = None) -> CollectReport:
    """Collect `samples` samples into `out` in chunks (see module docstring and dataset.py).
    `on_chunk(first_index, centerlines, poses)` is told each chunk written (a viewer). `collected_with`: the
    command line's device options (--arm-host, --camera, --set ...), kept in the manifest so that `train`'s
    `next:` line carries them on to `run`."""
    from rodservo.learning import dataset as dsio

    out = Path(out)
    source = source or cfg.perception.source
    if source not in ("image", "truth"):  # (what a library call may pass; the command line has choices)
        raise InputError(f"source: {source!r} is not allowed; expected 'image' or 'truth'")
    driver = driver or cfg.robot.driver
    if samples < 1:
        raise InputError(f"--samples: {samples} is not allowed; expected >= 1")
    if chunk_size < 1:
        raise InputError(f"--chunk-size: {chunk_size} is not allowed; expected >= 1")
    path_kind = "sim" if (driver == "sim" and not via_drivers) else "robot"
    meta = collection_meta(cfg, source=source, driver=driver if path_kind == "robot" else "sim", seed=seed,
                           chunk_size=chunk_size, step_s=step_s)
    meta["path"] = path_kind
    if collected_with:
        meta["collected_with"] = [str(w) for w in collected_with]

    existing = dsio.scan_chunks(out)
    manifest = dsio.read_manifest(out) if out.is_dir() else None
    if (existing or manifest) and not resume:
        raise InputError(f"{out}: already holds a dataset ({len(existing)} chunks); "
                         f"use --resume to continue it, or another --out")
    if resume and manifest is not None:
        old = manifest.get("meta") or {}
        for key in RESUME_KEYS:
            if key in old and old[key] != meta[key]:
                raise InputError(f"{out}: cannot resume: the dataset was collected with {key} = {old[key]!r}, "
                                 f"this run has {meta[key]!r}")
    out.mkdir(parents=True, exist_ok=True)
    dsio.remove_temporaries(out)

    plan = _plan(samples, chunk_size)
    entries: dict[int, dict] = {}
    for idx, path in existing.items():
        h = dsio.read_chunk_header(path)
        for key in RESUME_KEYS:
            if key in h and h[key] != meta[key]:
                raise InputError(f"{path}: cannot resume: chunk collected with {key} = {h[key]!r}, "
                                 f"this run has {meta[key]!r}")
        entries[idx] = {"file": path.name, "index": idx, "samples": int(h["samples"]),
                        "skipped": int(h.get("skipped", 0))}
    todo = [(i, n) for i, n in plan if not (i in entries and entries[i]["samples"] == n)]
    resumed = len(plan) - len(todo)
    # the robot path continues a stopped chunk from its last kept sample (the sim path remakes it: same numbers)
    partial = {i: entries[i]["samples"] for i, n in todo if path_kind == "robot" and i in entries
               and entries[i]["samples"] < n}
    planned = {i for i, _ in plan}
    kept = [e for i, e in entries.items() if i in planned and i not in {j for j, _ in todo}]
    reasons: dict[str, int] = {}
    stats = {"seconds": 0.0}
    if manifest is not None:
        stats["seconds"] = float((manifest.get("stats") or {}).get("seconds", 0.0))
    done_samples = sum(e["samples"] for e in kept) + sum(partial.values())
    dsio.write_manifest(out, meta, kept, complete=not todo, stats=stats)

    header = dict(meta)
    t0 = time.perf_counter()
    interrupted: BaseException | None = None

    def chunk_done(entry: dict) -> None:
        """A chunk is on disk: into the manifest, and to the viewer."""
        kept.append(entry)
        dsio.write_manifest(out, meta, kept, complete=len(kept) == len(plan),
                            stats={"seconds": stats["seconds"] + time.perf_counter() - t0})
        if on_chunk is not None:
            arrays, _ = dsio.read_chunk(out / entry["file"])
            on_chunk(int(entry["index"]) * chunk_size, arrays["centerlines"], arrays["poses"])

    old_term = signal.getsignal(signal.SIGTERM)

    def on_term(signum, frame):
        raise Stop()

    signal.signal(signal.SIGTERM, on_term)
    blas_before = limit_blas_threads(1) if path_kind == "sim" else None
    progress = _Progress(samples, done_samples, show_progress,
                         f"collect {path_kind}/{source} → {out}")
    try:
        with progress:
            if path_kind == "robot":
                import dataclasses

                from rodservo.loop import StopRequest, install_signal_handlers

                cfg = dataclasses.replace(cfg, perception=dataclasses.replace(cfg.perception, source=source))
                stop = StopRequest()
                jobs = [(i, n - partial.get(i, 0), partial.get(i, 0)) for i, n in todo]
                with install_signal_handlers(stop):  # Ctrl-C / SIGTERM end the loop, which stops the arms
                    for res in collect_on_arms(cfg, jobs, seed=seed, speed=speed, record_every=record_every,
                                               progress=progress.advance, stop=stop, sinks=sinks, rig=rig):
                        res, skipped = _after_kept(out, res, partial.get(res.index, 0))
                        chunk_done(dsio.write_chunk(out, res.index, res.centerlines, res.poses, res.t,
                                                    dict(header, skipped=skipped, reasons=res.reasons,
                                                         **({"stopped": res.stopped} if res.stopped else {}))))
                        _merge(reasons, res.reasons)
                if stop.requested:  # a signal in the last moments (the arms' stop, the disconnect): still a stop
                    raise CollectInterrupted(f"collect: every sample is saved and the arms are back at their "
                                             f"start_pose; {stop.reason} while they were stopped and disconnected",
                                             complete=True, arms_home=True)
            elif workers <= 1 or len(todo) <= 1:
                for index, n in todo:
                    e, rs, _ = _run_inline(cfg, index, n, seed, source, step_s, out, header, progress)
                    chunk_done(e)
                    _merge(reasons, rs)
            else:
                _run_pool(cfg, todo, seed, source, step_s, out, header, workers, progress, reasons, chunk_done)
    except (KeyboardInterrupt, Stop) as exc:
        interrupted = exc
    finally:
        signal.signal(signal.SIGTERM, old_term)
        if blas_before:
            limit_blas_threads(blas_before)
        # record every chunk that made it to disk (workers may have finished one after the last update)
        final: dict[int, dict[str, Any]] = {}
        for idx, path in dsio.scan_chunks(out).items():
            if idx in planned:
                h = dsio.read_chunk_header(path)
                final[idx] = {"file": path.name, "index": idx, "samples": int(h["samples"]),
                              "skipped": int(h.get("skipped", 0))}
        complete = all(i in final and final[i]["samples"] == n for i, n in plan)
        seconds = stats["seconds"] + time.perf_counter() - t0
        manifest_error = None
        try:  # the chunk files are the truth (`scan_chunks`): a manifest that cannot be written loses nothing
            dsio.write_manifest(out, meta, list(final.values()), complete=complete,
                                stats={"seconds": round(seconds, 2)})
        except WriteError as exc:
            manifest_error = exc
        dsio.remove_temporaries(out)
    if isinstance(interrupted, CollectInterrupted):
        raise interrupted
    if interrupted:
        raise KeyboardInterrupt
    if manifest_error is not None:
        raise manifest_error
    return CollectReport(samples=sum(e["samples"] for e in final.values()),
                         skipped=sum(e["skipped"] for e in final.values()),
                         chunks_done=len(final), chunks_total=len(plan), seconds=time.perf_counter() - t0,
                         resumed_chunks=resumed, complete=complete, reasons=reasons, continued=sum(partial.values()))


def _after_kept(out: Path, res: ChunkResult, kept: int) -> tuple[ChunkResult, int]:
    """`res` continuing the `kept` samples of its chunk already on disk (a stopped chunk resumed):
    (the whole chunk, its skipped count). With nothing kept, `res` as it is."""
    if not kept:
        return res, res.skipped
    from rodservo.learning import dataset as dsio

    arrays, header = dsio.read_chunk(out / dsio.chunk_name(res.index))
    whole = ChunkResult(res.index, np.concatenate([arrays["centerlines"][:kept], res.centerlines]),
                        np.concatenate([arrays["poses"][:kept], res.poses]),
                        np.concatenate([arrays["t"][:kept], res.t]),
                        res.skipped, res.reasons, res.seconds, res.stopped)
    return whole, int(header.get("skipped", 0)) + res.skipped


def _merge(total: dict, part: dict) -> None:
    for k, v in part.items():
        total[k] = total.get(k, 0) + v


def _run_inline(cfg, index, n, seed, source, step_s, out, header, progress):
    from rodservo.learning.dataset import write_chunk

    res = sim_chunk(cfg, index, n, seed=seed, source=source, step_s=step_s, progress=progress.advance)
    progress.skipped(res.skipped)
    entry = write_chunk(out, index, res.centerlines, res.poses, res.t,
                        dict(header, skipped=res.skipped, reasons=res.reasons, seconds=round(res.seconds, 3)))
    return entry, res.reasons, res.seconds


def _run_pool(cfg, todo, seed, source, step_s, out, header, workers, progress, reasons, chunk_done):
    import multiprocessing as mp
    import queue as _queue

    ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context()
    manager_q = ctx.Queue()
    pool = ctx.Pool(processes=min(workers, len(todo)), initializer=_worker_init, initargs=(manager_q,))
    try:
        jobs = [(cfg, i, n, seed, source, step_s, str(out), header) for i, n in todo]
        pending = pool.imap_unordered(_worker, jobs)
        remaining = len(jobs)
        while remaining:
            try:
                entry, rs, _ = pending.next(timeout=0.2)
            except mp.TimeoutError:
                entry = None
            while True:
                try:
                    progress.advance(manager_q.get_nowait())
                except _queue.Empty:
                    break
            if entry is not None:
                remaining -= 1
                _merge(reasons, rs)
                progress.skipped(entry.get("skipped", 0))
                chunk_done(entry)
        pool.close()
        pool.join()
    except BaseException:
        pool.terminate()
        pool.join()
        raise


# ---------------------------------------------------------------------------------------
# the robot path (real arms, or the sim/fake drivers through the registry), through the one loop


def reason_kind(why: str) -> str:
    """A skipped frame's reason as a kind, without its figures ('centerline confidence 0.812 below 0.85 (rod
    partly hidden?)' → 'centerline confidence below 0.85'), so that a collection counts a few kinds, not one per
    value."""
    import re

    if why.startswith("centerline not valid"):
        return why.split(":")[0]
    m = re.match(r"centerline confidence [0-9.]+ below ([0-9.eE+-]+)", why)
    if m:
        return f"centerline confidence below {m.group(1)}"
    return re.sub(r"\s*\(.*$", "", re.sub(r"\d+(\.\d+)?", "N", why)).strip() or why


def reasons_text(reasons: dict, most: int = 4) -> str:
    """'centerline confidence below 0.85: 29, centerline not valid: 3' — the `most` commonest kinds of skipped
    frame, then how many more kinds (one short line however many there were)."""
    if not reasons:
        return "none"
    merged: dict[str, int] = {}
    for k, v in reasons.items():
        merged[reason_kind(str(k))] = merged.get(reason_kind(str(k)), 0) + int(v)
    kinds = sorted(merged.items(), key=lambda kv: (-kv[1], kv[0]))
    text = ", ".join(f"{k[:80]}: {v}" for k, v in kinds[:most])
    rest = kinds[most:]
    if rest:
        text += f", and {len(rest)} more kind{'s' if len(rest) > 1 else ''} ({sum(v for _, v in rest)} frames)"
    return text


class CollectWalk(Policy):
    """The data-collection walk as a policy of the one loop: random safe waypoints (inside every
    box, the gripper distance allowed), driven at `speed`·saturation; every `record_every` cycles
    a new frame's centerline is recorded with the poses measured at the frame's capture time.
    An invalid centerline is a skipped sample (counted by reason), not a hold; a stale camera
    holds the arms as in every run."""

    name = "collect"
    holds_on = frozenset({HOLD_CAMERA})
    needs_features = False

    def __init__(self, cfg: Config, n_samples: int, rng: np.random.Generator, *, speed: float = 1.0,
                 record_every: int = 3, progress=None):
        self.cfg, self.n, self.record_every, self.progress = cfg, int(n_samples), int(record_every), progress
        self.sampler = PoseSampler(cfg, rng, margin=0.05)  # stay off the box walls: the limiter would stall us
        self.sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float) * float(speed)
        self.dt = 1.0 / cfg.loop.rate_hz
        n_pts = cfg.perception.n_points
        self.cs = np.empty((self.n, n_pts, 2), np.float32)
        self.ps = np.empty((self.n, self.sat.size))
        self.ts = np.empty(self.n)
        self.k = self.skipped = self.cycle = 0
        self.reasons: dict[str, int] = {}
        self.goal: np.ndarray | None = None
        self._asked = np.zeros(self.sat.size)

    @property
    def phase(self) -> str:
        return "collect"

    @property
    def done(self) -> bool:
        return self.k >= self.n

    def outcome(self) -> tuple[str, str]:
        return "completed", f"{self.k} samples ({self.skipped} skipped)"

    def step(self, obs) -> tuple[np.ndarray, StepInfo]:
        self.cycle += 1
        if self.cycle % self.record_every == 0 and obs.new_frame:
            self._record(obs)
        pose = obs.r
        if self.goal is None or np.all(np.abs(self.goal - pose) <= self.sat * self.dt * 1.5):
            self.goal = self.sampler.waypoint()
        v = (self.goal - pose) / self.dt
        scale = np.max(np.abs(v) / self.sat)
        if scale > 1:
            v = v / scale
        self._asked = v
        return v, StepInfo("collect", note=f"{self.k}/{self.n} samples")

    def sent(self, command, limited) -> None:
        if limited.modified and not np.any(np.abs(command) > 1e-9) and np.any(self._asked):
            self.goal = None  # the limits block this leg: pick another waypoint

    def _record(self, obs) -> None:
        n_pts = self.cfg.perception.n_points
        c = obs.c
        if c is None or c.shape != (n_pts, 2) or not np.all(np.isfinite(c)):
            why = reason_kind(obs.hold or "no centerline")
            self.skipped += 1
            self.reasons[why] = self.reasons.get(why, 0) + 1
            return
        self.cs[self.k], self.ps[self.k], self.ts[self.k] = c, obs.r_seen, obs.frame_t
        self.k += 1
        if self.progress is not None:
            self.progress(1)

    def result(self, index: int, seconds: float) -> ChunkResult:
        k = self.k
        return ChunkResult(index, self.cs[:k], self.ps[:k], self.ts[:k], self.skipped, self.reasons, seconds)


def collect_on_arms(cfg: Config, todo: Sequence[tuple[int, ...]], *, seed: int, speed: float = 1.0,
                    record_every: int = 3, progress=None, stop=None, sinks=(), rig=None):
    """Yield a `ChunkResult` for each (index, n) or (index, n, kept) of `todo` (`kept`: samples of the
    chunk already on disk, which these n continue), collected on the arms through the one
    loop (`CollectWalk`; its safety net: health, frame age, holds, arms-following, overruns, the
    stop). The devices connect once; each chunk is a run of its own, the arms stopped in between;
    after the last chunk the arms go back to their start_pose (`ReturnToStart`, one more run of
    the loop), where the next command's start-envelope check expects them.
    A fault stops the arms, yields the samples taken before it (a `ChunkResult` with `stopped` set,
    when there are any) and raises `Fault`; an interruption raises `KeyboardInterrupt` (the chunks
    already yielded are kept). `rig`: devices built by the caller (default: from the config)."""
    from rodservo.clock import RealClock, SimClock
    from rodservo.drivers.registry import build_rig
    from rodservo.errors import Fault
    from rodservo.loop import Loop, raise_priority
    from rodservo.pipeline import make_extractor

    if rig is None:
        from rodservo.drivers.registry import robot_simulated

        rig = build_rig(cfg, SimClock() if robot_simulated(cfg) else RealClock())
    clock = rig.clock
    why = raise_priority(cfg.loop.nice, clock)  # before the driver's workers start: they inherit it
    if why:
        print(f"collect: {why}", file=sys.stderr)
    extractor = make_extractor(cfg)
    rig.robot.connect()
    try:
        rig.camera.connect()
        for index, n, *rest in todo:
            kept = int(rest[0]) if rest else 0
            t0 = time.perf_counter()
            policy = CollectWalk(cfg, n, np.random.default_rng([int(seed), int(index)] + ([kept] if kept else [])),
                                 speed=speed, record_every=record_every, progress=progress)
            loop = Loop(cfg, rig.robot, rig.camera, policy, clock, extractor=extractor, pose_tap=rig.pose_tap,
                        stop=stop, sinks=sinks)
            res = loop.run()
            if res.outcome != "completed":
                from rodservo.learning.dataset import chunk_name

                got, total = kept + policy.k, kept + n
                if policy.k:  # measured under the same safety net before the stop (a fault, Ctrl-C): kept
                    yield dataclasses.replace(policy.result(index, time.perf_counter() - t0), stopped=res.reason)
                what = (f"the {got} samples taken before the stop are kept in {chunk_name(index)}; --resume "
                        f"continues from sample {got + 1}") if got else "no sample of it to keep"
                if res.outcome == "interrupted":
                    raise CollectInterrupted(f"collect: chunk {index} {res.reason or 'interrupted'} after {got} of "
                                             f"{total} samples ({what})")
                raise Fault(f"collect: chunk {index} stopped after {got} of {total} samples: {res.reason} ({what})",
                            "collect")
            yield policy.result(index, time.perf_counter() - t0)
        if todo:  # every chunk is on disk: the arms back to start_pose, so that `run` may start there
            back = ReturnToStart(cfg, speed)
            res = Loop(cfg, rig.robot, rig.camera, back, clock, extractor=extractor, pose_tap=rig.pose_tap,
                       stop=stop, sinks=sinks).run(max_seconds=back.seconds_from(cfg, speed))
            if res.outcome == "interrupted":
                raise CollectInterrupted(f"collect: every sample is saved; {res.reason or 'interrupted'} on the way "
                                         f"back to start_pose, where the arms stopped", complete=True)
            if res.outcome != "completed":
                raise Fault(f"collect: every sample is saved, but the arms did not get back to their start_pose: "
                            f"{res.reason}; bring them back with `rodservo home` (the same --config) before "
                            f"`rodservo run`", "collect")
    finally:
        try:
            rig.robot.stop(cfg.robot.stop_timeout_s)
        finally:
            rig.robot.disconnect()
            rig.camera.disconnect()


# ---------------------------------------------------------------------------------------
# progress display


class _Progress:
    """A rich progress bar (samples, rate, ETA, skipped), or nothing."""

    def __init__(self, total: int, done: int, enabled: bool, title: str):
        self.total, self.done, self.enabled, self.title = total, done, enabled, title
        self._skipped = 0
        self._bar = None

    def __enter__(self):
        if self.enabled:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TaskProgressColumn,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self._bar = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TaskProgressColumn(), TextColumn("{task.fields[rate]}"),
                                 TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
                                 TextColumn("skipped {task.fields[skipped]}"), transient=False)
            self._bar.__enter__()
            self._task = self._bar.add_task(self.title, total=self.total, completed=self.done,
                                            rate="", skipped=0)
            self._t0 = time.perf_counter()
            self._n0 = self.done
        return self

    def advance(self, k: int) -> None:
        self.done += int(k)
        if self._bar is not None:
            el = time.perf_counter() - self._t0
            rate = (self.done - self._n0) / el if el > 0 else 0.0
            self._bar.update(self._task, completed=self.done, rate=f"{rate:,.0f}/s", skipped=self._skipped)

    def skipped(self, k: int) -> None:
        self._skipped += int(k)
        if self._bar is not None:
            self._bar.update(self._task, skipped=self._skipped)

    def __exit__(self, *exc):
        if self._bar is not None:
            self._bar.__exit__(*exc)
        return False


def default_workers() -> int:
    return max(1, min(os.cpu_count() or 1, 8))
