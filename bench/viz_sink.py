"""What the Rerun viewer sink costs the control thread, and what it costs the loop.

    python bench/viz_sink.py cost [--cycles 1800] [--block 30] [--save out.rrd]
    python bench/viz_sink.py loop [--seconds 30] [--rounds 2] [--save out.rrd]
    python bench/viz_sink.py picture --save converged.rrd [--seconds 40]
    python bench/viz_sink.py screenshot converged.rrd --out viewer.png [--at SECONDS] [--headless]

``cost``: real CycleViews (a simulated run through rendered images and the SOM centerline,
on the simulated clock, kept in memory) are handed to a `RerunSink` writing an .rrd file at
the loop's 30 Hz pace, in blocks of `--block` cycles alternating with blocks where the sink
is idle; each cycle the calling thread also runs the image pipeline on the view's frame (the
loop's heaviest stage). Prints the time of ``on_cycle`` on the calling thread (median, p99,
max), that pipeline's time while the sink logs and while it is idle (the GIL its sender thread
takes shows there, and the CPU the viewer process takes, with the machine's other load on both
alike), the sender thread's time per cycle (the logging and encoding run in the viewer's own
process, `rodservo.viz.worker`), the images logged, drops, and the file's size.

``loop``: the real servo loop in real time (simulated arms and camera, rendered images),
alternately without and with the sink, `--rounds` × `--seconds` each (going to a new random target each time the
shape is reached); prints cycle compute p50/p99/max, wake-up lateness p99 and overruns of both.
The issue's figure is one 5-minute run each through `rodservo run ... --view` (the lead's,
once the loop has its sinks); this is the preview on the hook the loop has now.
Runs in this process; the machine's other load shows in both.

``picture``: one simulated run to convergence (rendered images) with the sink saving to
``--save``, for a screenshot of the viewer.

``screenshot``: opens an .rrd in a Rerun viewer of its own (127.0.0.1, a free port), puts the
time cursor at ``--at`` (default: the end), saves a screenshot and quits. It needs a display
(here: ``xvfb-run -a -s "-screen 0 1920x1080x24" python bench/viz_sink.py screenshot ...``,
Debian's xvfb) or ``--headless`` with a Vulkan adapter (Debian's mesa-vulkan-drivers: lavapipe).

With the restructured loop (``session.loop(sinks=...)``) the sink is one of the loop's sinks;
with the loop before it, `view_from_loop` builds the CycleView from the ``on_cycle(loop, rec)``
hook (the fields the loop's run log writes, plus its last frame and image-pipeline result) —
then the "with" figures also carry that adapter's few microseconds.
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).resolve().parents[1] / "src"), str(Path(__file__).resolve().parents[1])]

from rodservo.runlog import CycleRecord  # noqa: E402
from rodservo.sinks import CycleView  # noqa: E402


def view_from_loop(loop, rec: dict, t_start: float) -> CycleView:
    obs, info, lim = rec["obs"], rec["info"], rec["limit"]
    r = CycleRecord(t=obs.t - t_start, phase=info.phase, note=info.note, r=obs.r, s=obs.s, c=obs.c, cmd=rec["v"],
                    sent=rec["sent"], e=info.e_norm, t3=info.t3, cond=info.cond, upd=info.updated, hold=rec["hold"],
                    compute=float("nan"), stages=dict(rec["stages"]), rec_px=loop.reconstruction_px,
                    sat_scale=lim.scale, ws=list(lim.workspace_axes), dist=lim.distance_limited,
                    frame_age=(obs.t - loop.last_frame.timestamp) if loop.last_frame is not None else float("nan"))
    tgt = loop.servo.target
    image_mode = loop.cfg.perception.source == "image"
    return CycleView(record=r, frame=loop.last_frame, centerline=loop.last_centerline if image_mode else None,
                     target_c=None if tgt is None else tgt.c, target_s=None if tgt is None else tgt.s,
                     saturation=loop.limiter.saturation, axis_names=loop.axis_names, policy="servo")


def _config(perception: str = "image"):
    from rodservo.config.schema import Config

    cfg = Config()
    cfg.robot.driver = "sim"
    cfg.camera.driver = "sim"
    cfg.perception.source = perception
    return cfg


def _sink(path: Path, cfg):
    from rodservo.viz import logger_options
    from rodservo.viz.sink import RerunSink
    from rodservo.viz.stream import ViewTarget, prepare_viewer

    target = ViewTarget.checked(save=str(path))
    prepare_viewer(target)
    return RerunSink(target.save, name=path.stem, **logger_options(cfg, target.image_hz))


def _loop(cfg, clock, *, sink=None, on_view=None, retarget: bool = False):
    """The servo loop over a simulated session (rendered images); `sink` gets every cycle's
    CycleView (and, with the restructured loop, its events), `on_view` too."""
    from rodservo.session import build_session
    from rodservo.sim.sampling import random_reachable_pose

    s = build_session(cfg, clock, render=True)
    rng = np.random.default_rng(cfg.target.seed)
    state = {"t0": None}

    def after(loop, view):
        if on_view is not None:
            on_view(view)
        policy = getattr(loop, "policy", None) or loop.servo
        if retarget and policy.phase == "converged":
            policy.retarget(target_pose=random_reachable_pose(cfg, rng))

    s.robot.connect()
    s.camera.connect()
    if hasattr(s, "loop"):  # the restructured loop hands its sinks CycleViews itself
        return s.loop(sinks=[sink] if sink is not None else [], on_cycle=after)
    from rodservo.loop import ServoLoop

    def hook(loop, rec):  # the loop before the restructuring: (loop, rec dict) → CycleView
        if state["t0"] is None:
            state["t0"] = rec["obs"].t
        view = view_from_loop(loop, rec, state["t0"])
        if sink is not None:
            sink.on_cycle(view)
        after(loop, view)

    return ServoLoop(cfg, s.robot, s.camera, s.features, s.servo, clock, extractor=s.extractor, on_cycle=hook)


def _pc(a, scale=1e3):
    a = np.asarray(a, dtype=float) * scale
    if a.size == 0:
        return float("nan"), float("nan"), float("nan")
    return float(np.median(a)), float(np.percentile(a, 99)), float(a.max())


def cost(args) -> None:
    from rodservo.clock import SimClock

    cfg = _config("image")
    views = []
    loop = _loop(cfg, SimClock(), on_view=views.append, retarget=True)
    t = time.perf_counter()
    loop.run(max_seconds=args.cycles / cfg.loop.rate_hz)
    print(f"made {len(views)} CycleViews from a simulated run (rendered images, SOM centerline) in "
          f"{time.perf_counter() - t:.1f} s; phases {sorted({v.record.phase for v in views})}", flush=True)
    from rodservo.session import build_session

    extractor = build_session(cfg, SimClock(), render=True).extractor
    path = Path(args.save) if args.save else Path(tempfile.mkdtemp()) / "cost.rrd"
    sink = _sink(path, cfg)
    dt = 1.0 / cfg.loop.rate_hz
    calls = []
    work = {True: [], False: []}  # the control thread's own work per cycle, while the sink is fed / idle
    block = args.block
    t_next = time.perf_counter()
    last_image = None
    for i, v in enumerate(views):
        t_next += dt
        while time.perf_counter() < t_next:
            time.sleep(max(0.0, t_next - time.perf_counter() - 0.0005))
        fed = (i // block) % 2 == 0
        image = v.frame.image if v.frame is not None and v.frame.image is not None else last_image
        last_image = image
        if image is not None:  # stands in for the loop's work: the image pipeline on this cycle's frame
            w0 = time.perf_counter()
            extractor.extract(image)
            if i % block >= 3:  # the first cycles of a block still see the other kind's tail
                work[fed].append(time.perf_counter() - w0)
        if fed:
            w0 = time.perf_counter()
            sink.on_cycle(v)
            calls.append(time.perf_counter() - w0)
    w0 = time.perf_counter()
    st = sink.close()
    drain = time.perf_counter() - w0
    a, b, c = _pc(calls, 1e6)
    wa, wb, wc = _pc(sink.worker_s)
    ca, cb, cc = _pc(sink.worker_cpu_s)
    print(f"on_cycle on the calling thread, {len(calls)} calls at {cfg.loop.rate_hz:g} Hz: median {a:.1f} µs, "
          f"p99 {b:.1f} µs, max {c:.1f} µs")
    print(f"sender thread per cycle (the view to the viewer process's pipe; the image at 10 Hz): wall median "
          f"{wa:.2f} ms, p99 {wb:.2f} ms, max {wc:.2f} ms; CPU median {ca:.2f} ms, p99 {cb:.2f} ms, mean "
          f"{np.mean(sink.worker_cpu_s) * 1000:.2f} ms")
    fa, fb, _ = _pc(work[True])
    ia, ib, _ = _pc(work[False])
    print(f"the control thread's image pipeline (frame → centerline) per cycle, blocks of {block} cycles "
          f"alternating: while the sink logs median {fa:.2f} ms, p99 {fb:.2f} ms ({len(work[True])} cycles); "
          f"while it is idle median {ia:.2f} ms, p99 {ib:.2f} ms ({len(work[False])}); difference median "
          f"{fa - ia:+.2f} ms, p99 {fb - ib:+.2f} ms")
    print(f"logged {st['logged']}, dropped {st['dropped']}, errors {st['errors']}, images {st['images']}; "
          f"close (drain + flush) {drain * 1000:.0f} ms; {path} {path.stat().st_size / 1e6:.1f} MB "
          f"({path.stat().st_size / 1e6 / (st['logged'] * dt):.2f} MB per second of logged run)")


def loop_compare(args) -> None:
    from rodservo.clock import RealClock

    cfg = _config("image")
    acc = {False: {"cycles": [], "lateness": [], "overruns": 0, "n": 0, "dropped": 0},
           True: {"cycles": [], "lateness": [], "overruns": 0, "n": 0, "dropped": 0}}
    order = [False, True] * args.rounds  # alternating, so the machine's other load falls on both alike
    for k, with_sink in enumerate(order):
        sink = _sink(Path(args.save) if args.save else Path(tempfile.mkdtemp()) / "loop.rrd", cfg) if with_sink \
            else None
        loop = _loop(cfg, RealClock(), sink=sink, retarget=True)
        loop.run(max_seconds=args.seconds)
        st = sink.close() if sink is not None else {}
        a = acc[with_sink]
        a["cycles"] += list(loop.cycle_times)
        a["lateness"] += list(loop.wake_lateness)
        a["overruns"] += loop.overruns
        a["n"] += loop.cycles
        a["dropped"] += st.get("dropped", 0)
        p50, p99, mx = _pc(loop.cycle_times)
        print(f"  round {k // 2 + 1} {'with' if with_sink else 'without'} the sink: {loop.cycles} cycles, compute p50 "
              f"{p50:.2f} ms, p99 {p99:.2f} ms, max {mx:.2f} ms, overruns {loop.overruns}"
              + (f", dropped {st['dropped']}" if st else ""), flush=True)
    res = {}
    for with_sink in (False, True):
        a = acc[with_sink]
        p50, p99, mx = _pc(a["cycles"])
        _, l99, _ = _pc(a["lateness"])
        res[with_sink] = (p50, p99)
        print(f"{'with' if with_sink else 'without'} the sink, {args.rounds} × {args.seconds:g} s: {a['n']} cycles, "
              f"compute p50 {p50:.2f} ms, p99 {p99:.2f} ms, max {mx:.2f} ms; wake-up lateness p99 {l99:.2f} ms; "
              f"overruns {a['overruns']}" + (f"; dropped {a['dropped']}" if with_sink else ""))
    print(f"difference (with − without): p50 {res[True][0] - res[False][0]:+.2f} ms, "
          f"p99 {res[True][1] - res[False][1]:+.2f} ms")


def picture(args) -> None:
    from rodservo.clock import SimClock

    cfg = _config("image")
    sink = _sink(Path(args.save), cfg)
    loop = _loop(cfg, SimClock(), sink=sink)
    res = loop.run(max_seconds=args.seconds)
    if not hasattr(loop, "sinks"):  # the loop before the restructuring sends its sinks no events
        sink.on_event("stop", {"t": loop.cycles / cfg.loop.rate_hz, "outcome": res.outcome, "reason": res.reason,
                               "confirmed": loop.stop_confirmed})
    st = sink.close()
    print(f"{res.outcome}: {res.reason}; {loop.cycles} cycles; sink {st}; {args.save}")


def screenshot(args) -> None:
    import socket

    import rerun as rr
    from rerun.chunk import RrdReader

    from rodservo.viz.stream import analytics_off

    analytics_off()
    end = 0
    for ch in RrdReader(args.rrd).stream().to_chunks():
        if "t" in ch.timeline_names:
            col = ch.to_record_batch().column("t")
            if len(col):
                end = max(end, max(int(x.value) for x in col if x.is_valid))
    with socket.socket() as so:
        so.bind(("127.0.0.1", 0))
        port = so.getsockname()[1]
    viewer = rr.Viewer.spawn(headless=args.headless, port=port, hide_welcome_screen=True, detach_process=False,
                             extra_args=["--bind", "127.0.0.1", "--window-size", args.size])
    try:
        viewer.open(str(Path(args.rrd).resolve()))
        time.sleep(args.settle)
        at = args.at if args.at is not None else end / 1e9
        viewer.set_time("t", duration=at, play_state="paused")
        time.sleep(args.settle)
        viewer.save_screenshot(str(Path(args.out).resolve()))
        print(f"{args.out}: the viewer at t = {at:.2f} s of {end / 1e9:.2f} s ({args.rrd})")
    finally:
        viewer.quit()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    c = sub.add_parser("cost")
    c.add_argument("--cycles", type=int, default=1800)
    c.add_argument("--save")
    c.add_argument("--block", type=int, default=30, help="cycles per block of sink fed / idle (default 30)")
    lp = sub.add_parser("loop")
    lp.add_argument("--seconds", type=float, default=30.0, help="seconds per round (default 30)")
    lp.add_argument("--rounds", type=int, default=2, help="rounds of without/with, alternating (default 2)")
    lp.add_argument("--save")
    pc = sub.add_parser("picture")
    pc.add_argument("--seconds", type=float, default=40.0)
    pc.add_argument("--save", required=True)
    sc = sub.add_parser("screenshot")
    sc.add_argument("rrd")
    sc.add_argument("--out", required=True)
    sc.add_argument("--at", type=float, help="time cursor [s of loop time] (default: the end)")
    sc.add_argument("--size", default="1800x1000", help="window size in points (default 1800x1000)")
    sc.add_argument("--settle", type=float, default=3.0, help="seconds to let the viewer load and draw")
    sc.add_argument("--headless", action="store_true", help="no window (needs a Vulkan adapter, e.g. lavapipe)")
    args = p.parse_args(argv)
    {"cost": cost, "loop": loop_compare, "picture": picture, "screenshot": screenshot}[args.what](args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
