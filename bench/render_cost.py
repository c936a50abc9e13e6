"""Cost of one simulated 640×480 camera frame, ideal vs webcam preset (issue #13, item 1).

For each preset, the sim camera driver is read at the loop's 30 Hz on a simulated clock while
the grippers move (a slow sweep of every axis, about a third of the saturation limits), and two
times are taken per frame on the wall clock:

* ``read_latest``: what the loop's camera stage pays (the rod solved at the capture time, and
  with motion blur at the exposure's start and end; the truth; the image);
* ``render``: the image alone (`rodservo.sim.webcam.WebcamRenderer.render`, or the ideal
  `render_scene`), for the same frames.

    python bench/render_cost.py [--frames 600] [--presets ideal,webcam] [--set KEY=VALUE ...]
                                [--reference /path/to/an/older/checkout]
    python bench/render_cost.py --loop-nice SECONDS [--nices 10,0] [--rounds N] [--loop-priority NICE]

`render_cost(preset, frames)` returns the figures as a dict (for other benchmarks). Each time is
given as wall clock (what a loaded machine makes of it) and as CPU time: of the calling thread
(`time.thread_time_ns`) and, for ``render``, of the whole process (OpenCV's worker threads
included). With ``--reference`` the sweep also runs in the reference checkout (a subprocess),
printed as ``webcam (reference)``.

**The loop beside the rendering thread** (``--loop-nice SECONDS``): `rodservo bench loop`'s run
with the sim camera's rendering thread at each ``--nices`` value of `SimCamera.render_nice` in
turn: compute p50/p99, overruns, the frame age (cycle start − capture time) and the thread's
wall/CPU per frame, and the frames the loop's read had to render itself.

**Same look** (``--reference``, default the checkout the bench lives in): the webcam renderer
draws the same 24 scenes (the packaged config's start poses and a sweep about them, frame
indices 0-23) here and in the reference checkout (a subprocess with that checkout first on
``sys.path``: e.g. a clone of an older commit), and the bench prints for both: the mean grey
level of the frame, the background's level and noise (std of the high-passed pixels in the
image's top band, where nothing is drawn) and its frame-to-frame noise (std over the frames),
and the mean edge profile across the rod (grey levels sampled along the true centerline's
normals, −8..8 px, middle 60 % of the rod): its dark width and the largest difference between
the two profiles. With no other checkout, the comparison is this renderer's own full-frame
mode (`render(..., full_frame=True)`: fresh noise and the codec over the whole frame).

**Thread or process** (``--beside SECONDS``): the image pipeline's centerline on a webcam
frame at 30 Hz, alone, beside a rendering thread in the same interpreter (what the sim
camera's thread costs through the GIL) and beside a rendering process (what it costs through
the CPU alone).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "src"), str(ROOT)]

from rodservo.clock import SimClock  # noqa: E402
from rodservo.config import load_config  # noqa: E402
from rodservo.drivers.camera_sim import SimCamera  # noqa: E402
from rodservo.sim.world import SimWorld  # noqa: E402


class _Sweep:
    """Stacked poses moving smoothly about the home pose (each axis its own period)."""

    def __init__(self, cfg, clock):
        self.r0 = np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float)
        sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
        self.periods = np.linspace(7.0, 13.0, len(self.r0))
        self.amp = sat / 3.0 * self.periods / (2 * np.pi)  # peak speed = a third of the saturation
        self.clock = clock

    def __call__(self):
        t = self.clock.now()
        return self.r0 + self.amp * np.sin(2 * np.pi * t / self.periods)


def _stats(ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {"median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


def _sweep_times(preset: str, frames: int, overrides: dict) -> dict:
    """Per frame of the sweep [ms]: 'read_wall', 'read_cpu' (the driver's read_latest: the rod
    solved, the truth, the image) and 'render_wall', 'render_cpu' (the calling thread's CPU),
    'render_process_cpu' (the whole process's: OpenCV's worker threads included). Self-contained
    (imports inside): `render_cost` runs its source in another checkout for ``--reference``."""
    import time

    import rodservo.sim.camera as sc
    from rodservo.config import load_config
    from rodservo.sim.world import SimWorld

    cfg = load_config(None)
    cfg.camera.sim.preset = preset
    cfg.perception.source = "image"
    for key, value in overrides.items():
        setattr(cfg.camera.sim, key, value)
    clock = SimClock()
    cam = SimCamera(cfg, SimWorld(cfg), _Sweep(cfg, clock), clock, render=True)
    cam.connect()
    out = {k: [] for k in ("read_wall", "read_cpu", "render_wall", "render_cpu", "render_process_cpu")}

    def timed(fn):  # the renderer's own time, by wrapping the call the driver makes
        def call(*a, **kw):
            w, c, p = time.perf_counter_ns(), time.thread_time_ns(), time.process_time_ns()
            res = fn(*a, **kw)
            out["render_process_cpu"].append((time.process_time_ns() - p) / 1e6)
            out["render_cpu"].append((time.thread_time_ns() - c) / 1e6)
            out["render_wall"].append((time.perf_counter_ns() - w) / 1e6)
            return res
        return call

    inner_scene = sc.render_scene
    if cam.effects.image_effects:
        r = cam._webcam()
        r.render = timed(r.render)
    else:
        sc.render_scene = timed(inner_scene)
    last = None
    try:
        k = 0
        while len(out["read_wall"]) < frames:
            clock.sleep_until(k / cfg.loop.rate_hz)
            k += 1
            w, c = time.perf_counter_ns(), time.thread_time_ns()
            f = cam.read_latest()
            dw, dc = (time.perf_counter_ns() - w) / 1e6, (time.thread_time_ns() - c) / 1e6
            if f is not None and (last is None or f.index != last):
                out["read_wall"].append(dw)
                out["read_cpu"].append(dc)
                last = f.index
    finally:
        sc.render_scene = inner_scene
    return out


def render_cost(preset: str = "webcam", frames: int = 600, overrides: dict | None = None,
                checkout: Path | None = None) -> dict:
    """Cost per frame of the sim camera on `preset` (the checkout `checkout`'s, in a subprocess;
    default this one): {'frames': n, 'read_latest', 'read_latest_cpu', 'render', 'render_cpu',
    'render_process_cpu': stats}, stats = median / p99 / max in ms (the first 5 frames left out:
    the caches being built)."""
    if checkout is None:
        t = _sweep_times(preset, frames, dict(overrides or {}))
    else:
        import inspect
        import json
        import subprocess
        import tempfile

        code = "\n".join([_PATH_LINE, "import numpy as np", inspect.getsource(_Sweep), inspect.getsource(_sweep_times),
                          "import json; json.dump(_sweep_times(sys.argv[2], int(sys.argv[3]), "
                          "json.loads(sys.argv[4])), "
                          "open(sys.argv[5], 'w'))"])
        with tempfile.TemporaryDirectory() as tmp:
            subprocess.run([sys.executable, "-c", code, str(checkout), preset, str(frames), json.dumps(overrides or {}),
                            f"{tmp}/t.json"], check=True)
            with open(f"{tmp}/t.json") as fh:
                t = json.load(fh)
    names = {"read_wall": "read_latest", "read_cpu": "read_latest_cpu", "render_wall": "render",
             "render_cpu": "render_cpu", "render_process_cpu": "render_process_cpu"}
    return {"frames": len(t["read_wall"]), **{names[k]: _stats(v[5:]) for k, v in t.items()}}


_PATH_LINE = ('import os, sys; sys.path.insert(0, sys.argv[1] + "/src" if os.path.isdir(sys.argv[1] + "/src/rodservo") '
              'else sys.argv[1])')

_LOOK_SCRIPT = r"""
import os, sys, time, json
sys.path.insert(0, sys.argv[1] + "/src" if os.path.isdir(sys.argv[1] + "/src/rodservo") else sys.argv[1])
import numpy as np
from rodservo.config import load_config
from rodservo.sim.camera import PinholeCamera, true_centerline_px
from rodservo.sim.world import SimWorld
from rodservo.sim.webcam import WebcamRenderer
full = sys.argv[3] == "full"
cfg = load_config(None); cfg.camera.sim.preset = "webcam"
world = SimWorld(cfg); cam = PinholeCamera(cfg.camera.sim, cfg.camera.width, cfg.camera.height)
r = WebcamRenderer(cam, cfg.camera.sim)
r0 = np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float)
sat = np.concatenate([a.saturation for a in cfg.robot.arms]).astype(float)
imgs, truths = [], []
kw = {"full_frame": True} if full else {}
for k in range(24):
    pose = r0 + 0.8 * sat * np.sin(0.7 * k + np.arange(len(r0)))
    pts = world.rod_points(pose); g = world.marker_grippers(pose)
    imgs.append(r.render([pts], [g], frame_index=k, t=k / 30.0, **kw))
    truths.append(true_centerline_px(cam, pts, cfg.perception.n_points))
wall, cpu, pcpu = [], [], []
for k in range(int(sys.argv[4])):
    w, c, p = time.perf_counter(), time.thread_time(), time.process_time()
    r.render([pts], [g], frame_index=k, t=k / 30.0, **kw)
    pcpu.append(time.process_time() - p); cpu.append(time.thread_time() - c); wall.append(time.perf_counter() - w)
np.savez(sys.argv[2], images=np.stack(imgs), truths=np.stack(truths), wall=np.array(wall), cpu=np.array(cpu),
         pcpu=np.array(pcpu))
"""


def _look_frames(root: Path, out: Path, full: bool = False, timed: int = 200) -> dict:
    """The 24 look scenes (and `timed` renders of the last one) from the checkout at `root`."""
    import subprocess

    subprocess.run([sys.executable, "-c", _LOOK_SCRIPT, str(root), str(out), "full" if full else "region",
                    str(timed)], check=True)
    with np.load(out) as z:
        return {k: z[k] for k in z.files}


def look_stats(images: np.ndarray, truths: np.ndarray) -> dict:
    """Mean grey, background level / noise / frame-to-frame noise, and the mean edge profile
    across the rod (module docstring) of frames `images` with true centerlines `truths`."""
    import cv2

    grey = images.astype(np.float32).mean(axis=3)  # (F, H, W)
    band = grey[:, 8:72, 16:-16]  # the top band: table only in every scene
    hp = band - np.stack([cv2.blur(b, (5, 5)) for b in band])
    offs = np.arange(-8.0, 8.5, 1.0)
    prof = []
    for g, c in zip(grey, truths, strict=False):
        n = len(c)
        c = c[int(0.2 * n):int(0.8 * n)]
        d = np.gradient(c, axis=0)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        nrm = np.stack([-d[:, 1], d[:, 0]], axis=1)
        pts = c[:, None, :] + offs[None, :, None] * nrm[:, None, :]
        m = cv2.remap(g, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32), cv2.INTER_LINEAR)
        prof.append(m.mean(axis=0))
    prof = np.mean(prof, axis=0)
    bg = float(band.mean())
    width = float(np.sum(np.clip((bg - prof) / max(bg - prof.min(), 1e-6), 0, 1)))
    return {"mean": float(grey.mean()), "bg_mean": bg, "noise_std": float(hp.std() * np.sqrt(25 / 24)),
            "temporal_std": float(band.std(axis=0).mean()), "profile": prof, "dark_width_px": width}


def compare_look(reference: Path | None, timed: int = 200) -> None:
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        now = _look_frames(ROOT, Path(tmp) / "now.npz", timed=timed)
        if reference is None:
            ref, what = _look_frames(ROOT, Path(tmp) / "ref.npz", full=True, timed=timed), "full-frame mode"
        else:
            ref, what = _look_frames(reference, Path(tmp) / "ref.npz", timed=timed), str(reference)
    a, b = look_stats(now["images"], now["truths"]), look_stats(ref["images"], ref["truths"])
    print(f"\nsame look: this renderer vs {what} (24 webcam scenes; grey levels)")
    print(f"{'':12} {'mean':>7} {'bg mean':>8} {'noise std':>9} {'frame-to-frame':>14} {'rod dark width':>14}")
    for name, st in (("this", a), ("reference", b)):
        print(f"{name:12} {st['mean']:7.2f} {st['bg_mean']:8.2f} {st['noise_std']:9.3f} {st['temporal_std']:14.3f} "
              f"{st['dark_width_px']:12.2f}px")
    print(f"edge profile across the rod (-8..8 px), this:      {np.array2string(a['profile'], precision=0)}")
    print(f"                                        reference: {np.array2string(b['profile'], precision=0)}")
    print(f"largest profile difference {np.abs(a['profile'] - b['profile']).max():.2f} grey levels; "
          f"whole frames: mean |difference| {np.abs(now['images'].astype(float) - ref['images']).mean():.2f}")
    for name, r in (("this", now), ("reference", ref)):
        w, c = r["wall"] * 1e3, r["cpu"] * 1e3
        pc = r["pcpu"] * 1e3 if "pcpu" in r else c
        print(f"render, {name:9}: wall p50 {np.median(w):.2f} p99 {np.percentile(w, 99):.2f} ms, "
              f"CPU p50 {np.median(c):.2f} p99 {np.percentile(c, 99):.2f} ms, process CPU p50 {np.median(pc):.2f} "
              f"p99 {np.percentile(pc, 99):.2f} ms ({len(w)} frames of one scene, no motion blur)")


_BESIDE_SCRIPT = r"""
import os, sys, time
sys.path.insert(0, sys.argv[1] + "/src" if os.path.isdir(sys.argv[1] + "/src/rodservo") else sys.argv[1])
import numpy as np
from rodservo.config import load_config
from rodservo.sim.camera import PinholeCamera
from rodservo.sim.world import SimWorld
from rodservo.sim.webcam import WebcamRenderer
cfg = load_config(None); cfg.camera.sim.preset = "webcam"
world = SimWorld(cfg); cam = PinholeCamera(cfg.camera.sim, 640, 480)
r = WebcamRenderer(cam, cfg.camera.sim)
r0 = np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float)
pts, g = world.rod_points(r0), world.marker_grippers(r0)
end = time.monotonic() + float(sys.argv[2])
k = 0
while time.monotonic() < end:
    r.render([pts], [g], frame_index=k, t=k / 30.0); k += 1
    time.sleep(max(0.0, 1 / 30.0 - 0.0))
"""


def renderer_beside_the_loop(seconds: float = 20.0) -> None:
    """What a rendering thread costs a loop-like workload in the same interpreter (the GIL)
    against a rendering process beside it (CPU only): the image pipeline's centerline on a
    webcam frame, repeated at 30 Hz, alone / with a renderer thread / with a renderer process
    (each rendering a frame every 1/30 s)."""
    import subprocess
    import threading

    from rodservo.controller.perception.image_pipeline import ImagePipeline
    from rodservo.sim.camera import PinholeCamera
    from rodservo.sim.webcam import WebcamRenderer

    cfg = load_config(None)
    cfg.camera.sim.preset = "webcam"
    world = SimWorld(cfg)
    cam = PinholeCamera(cfg.camera.sim, cfg.camera.width, cfg.camera.height)
    rend = WebcamRenderer(cam, cfg.camera.sim)
    r0 = np.concatenate([a.start_pose for a in cfg.robot.arms]).astype(float)
    pts, grip = world.rod_points(r0), world.marker_grippers(r0)
    frame = rend.render([pts], [grip])
    pipe = ImagePipeline(cfg.perception, cfg.camera.width, cfg.camera.height)

    def measure(n: int) -> np.ndarray:
        out = []
        for _ in range(n):
            t = time.perf_counter()
            pipe.extract(frame)
            out.append((time.perf_counter() - t) * 1e3)
            time.sleep(max(0.0, 1 / 30.0 - out[-1] / 1e3))
        return np.asarray(out)

    n = int(seconds * 30)
    print(f"\nthe image pipeline's centerline on a webcam frame at 30 Hz, {n} times each [ms]:")
    stop = threading.Event()

    def thread_renderer():
        k = 0
        while not stop.is_set():
            rend.render([pts], [grip], frame_index=k, t=k / 30.0)
            k += 1
            stop.wait(1 / 30.0)

    for what in ("alone", "a rendering thread beside it", "a rendering process beside it"):
        proc = th = None
        if what.endswith("thread beside it"):
            stop.clear()
            th = threading.Thread(target=thread_renderer, daemon=True)
            th.start()
        elif what.endswith("process beside it"):
            proc = subprocess.Popen([sys.executable, "-c", _BESIDE_SCRIPT, str(ROOT), str(seconds + 30)])
            time.sleep(2.0)
        try:
            a = measure(n)
        finally:
            stop.set()
            if th is not None:
                th.join()
            if proc is not None:
                proc.kill()
                proc.wait()
        print(f"  {what:32} p50 {np.median(a):6.2f}  p99 {np.percentile(a, 99):6.2f}  max {a.max():6.2f}")


def loop_beside_the_renderer(seconds: float, nices: list[int], repeats: int = 1, loop_nice: int | None = None) -> None:
    """`rodservo bench loop`'s run (the packaged config, the sim arms and webcam on the real
    clock, the camera's rendering thread) for `seconds` with the rendering thread's nice value
    `SimCamera.render_nice` set to each of `nices` in turn, `repeats` times round: the loop's
    compute p50/p99, overruns, the age of the frame each cycle used (cycle start − capture time)
    and the rendering thread's wall and CPU time per frame, one line per run. `loop_nice`: first
    give the loop's thread this nice value (as `rodservo run` does with ``loop.nice``; a negative
    one needs root or CAP_SYS_NICE)."""
    import os

    if loop_nice is not None:
        os.setpriority(os.PRIO_PROCESS, 0, loop_nice)
        print(f"the loop's thread at nice {os.getpriority(os.PRIO_PROCESS, 0)}", flush=True)
    from rodservo.bench.loop import _pc, soak
    from rodservo.clock import RealClock
    from rodservo.session import build_session
    from rodservo.sinks import Sink

    class Ages(Sink):
        def __init__(self):
            self.ages, self.compute, self.overruns = [], [], 0

        def on_cycle(self, view):
            self.ages.append(view.record.frame_age)
            self.compute.append(view.record.compute)
            self.overruns = view.status.get("overruns", 0)

    rows = []
    for rep in range(repeats):
        for nice in nices:
            cfg = load_config(None)
            cfg.perception.source = "image"
            cfg.robot.driver = cfg.camera.driver = "sim"
            s = build_session(cfg, RealClock())
            s.camera.render_nice = nice
            ages = Ages()
            c0 = time.process_time()
            soak(s, seconds, seconds, sinks=[ages])
            cpu = time.process_time() - c0
            a = np.asarray([x for x in ages.ages if np.isfinite(x)])
            rows.append((rep, nice, s.camera.render_thread_nice, ages, a, cpu, s.camera))
            print(f"\n== render_nice {nice} (thread at nice {s.camera.render_thread_nice}), round {rep + 1}: frame age "
                  f"p50 {np.median(a) * 1e3:.1f} p99 {np.percentile(a, 99) * 1e3:.1f} max {a.max() * 1e3:.1f} ms; "
                  f"process CPU {cpu:.1f} s\n", flush=True)
    print(f"\n{'round':>5} {'nice':>4} {'cycles':>6} {'overruns':>8} {'compute p50':>11} {'p99':>6} "
          f"{'age p50':>7} {'p99':>6} {'max':>6} {'render wall p50':>15} {'p99':>6} {'CPU p50':>7} {'p99':>6} "
          f"{'loop-rendered':>13}  [ms]")
    for rep, _nice, got, res, a, _cpu, cam in rows:
        c50, c99, _ = _pc(res.compute)
        w50, w99, _ = _pc(cam.render_s)
        u50, u99, _ = _pc(cam.render_cpu_s)
        print(f"{rep + 1:5d} {str(got):>4} {len(res.compute):6d} {res.overruns:8d} {c50:11.2f} {c99:6.2f} "
              f"{np.median(a) * 1e3:7.1f} {np.percentile(a, 99) * 1e3:6.1f} {a.max() * 1e3:6.1f} {w50:15.2f} "
              f"{w99:6.2f} "
              f"{u50:7.2f} {u99:6.2f} {cam.loop_rendered:13d}")


def _parse_set(items) -> dict:
    import yaml

    out = {}
    for item in items or ():
        key, _, value = item.partition("=")
        out[key.removeprefix("camera.sim.")] = yaml.safe_load(value)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=600)
    p.add_argument("--presets", default="ideal,webcam")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="a camera.sim key for every preset")
    p.add_argument("--reference", type=Path, metavar="CHECKOUT",
                   help="a rodservo checkout whose webcam renderer to compare the look and cost with (default: this "
                        "renderer's full-frame mode)")
    p.add_argument("--no-look", action="store_true", help="skip the look comparison")
    p.add_argument("--beside", type=float, default=0.0, metavar="SECONDS",
                   help="also measure the image pipeline beside a rendering thread and beside a rendering process "
                        "(the GIL's share), SECONDS each")
    p.add_argument("--loop-nice", type=float, default=0.0, metavar="SECONDS",
                   help="only run the loop (as `rodservo bench loop`) for SECONDS with the rendering thread at each "
                        "--nices value in turn, --rounds times round, and compare them")
    p.add_argument("--nices", default="10,0", help="render_nice values for --loop-nice (default 10,0)")
    p.add_argument("--rounds", type=int, default=1, help="rounds of --loop-nice (default 1)")
    p.add_argument("--loop-priority", type=int, default=None, metavar="NICE",
                   help="for --loop-nice: the loop's own nice value first (rodservo run sets loop.nice, -10; a "
                        "negative value needs root or CAP_SYS_NICE)")
    args = p.parse_args(argv)
    if args.loop_nice > 0:
        loop_beside_the_renderer(args.loop_nice, [int(v) for v in args.nices.split(",")], args.rounds,
                                 args.loop_priority)
        return 0
    over = _parse_set(args.set)
    print("per 640x480 frame of the sweep [ms]: read_latest (the rod solved, the truth, the image) wall / CPU; "
          "render (the image) wall / CPU of its thread / CPU of the process (OpenCV's workers included)")
    print(f"{'preset':20} {'frames':>6}  {'read wall p50':>13} {'p99':>6}  {'CPU p50':>7} {'p99':>6}   "
          f"{'render wall p50':>15} {'p99':>6}  {'CPU p50':>7} {'p99':>6}  {'process p50':>11} {'p99':>6}")
    runs = [(preset, None) for preset in args.presets.split(",")]
    if args.reference is not None and "webcam" in args.presets.split(","):
        runs.append(("webcam", args.reference))
    for preset, checkout in runs:
        r = render_cost(preset, args.frames, over, checkout=checkout)
        a, ac, b, bc, bp = (r[k] for k in ("read_latest", "read_latest_cpu", "render", "render_cpu",
                                           "render_process_cpu"))
        name = preset if checkout is None else f"{preset} (reference)"
        print(f"{name:20} {r['frames']:6d}  {a['median_ms']:13.2f} {a['p99_ms']:6.2f}  {ac['median_ms']:7.2f} "
              f"{ac['p99_ms']:6.2f}   {b['median_ms']:15.2f} {b['p99_ms']:6.2f}  {bc['median_ms']:7.2f} "
              f"{bc['p99_ms']:6.2f}"
              f"  {bp['median_ms']:11.2f} {bp['p99_ms']:6.2f}")
    if not args.no_look:
        compare_look(args.reference, timed=args.frames)
    if args.beside > 0:
        renderer_beside_the_loop(args.beside)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
