"""`rodservo bench loop`: the real-time loop's compute time per cycle and stage, and overruns.

Runs the servo loop at its configured rate on the real clock with the simulated arms and
camera, for `--seconds` (default 300 s = 5 minutes), going to a new random target each time
the shape is reached, so the arms keep moving the whole time. Every `--interval` seconds it
prints the cycle compute p50/p99/max, overruns and the process's resident memory; at the end
the whole run's figures per stage. `rodservo bench soak` is the same with 30 minutes.
"""
from __future__ import annotations

import array
import json
import math
import sys
import time

import numpy as np

from rodservo.commands.common import (
    add_config_arguments,
    load_with_overrides,
    output_file,
    positive_seconds,
    refuse_devices,
)
from rodservo.signals import check_stop


def add_arguments(p, seconds: float = 300.0, interval: float = 30.0):
    add_config_arguments(p)
    p.add_argument("--seconds", type=positive_seconds, default=seconds, help="length of the run (wall clock)")
    p.add_argument("--interval", type=positive_seconds, default=interval, help="report every this many seconds")
    p.add_argument("--perception", choices=["image", "truth"], default="image",
                   help="centerline from rendered images (the full pipeline) or the simulator's truth")
    p.add_argument("--json", metavar="PATH", type=output_file(), help="also write the figures as JSON")
    p.add_argument("--camera-render", choices=["process", "thread", "loop"], default=None,
                   help="where the simulated camera renders its frames: in a process of its own as they fall due "
                        "(process, camera.sim.render_in's default), in a thread of the loop's process (thread: what "
                        "sharing the interpreter costs) or on the loop's thread when read (loop: what rendering "
                        "off the loop saves); default: camera.sim.render_in")
    from rodservo.viz import add_view_arguments

    add_view_arguments(p)


def rss_mb() -> float:
    """Resident memory of this process [MB] (Linux /proc)."""
    import os

    return rss_of(os.getpid())


def _pc(a):
    a = np.asarray(a, dtype=float) * 1000
    if a.size == 0:
        return (float("nan"),) * 3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max())


def rss_of(pid: int) -> float:
    """Resident memory of process `pid` [MB] (Linux /proc); NaN when it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def child_pids(pid: int | None = None) -> list[int]:
    """This process's (or `pid`'s) children, oldest first (Linux /proc), multiprocessing's
    resource tracker left out."""
    import os
    from pathlib import Path

    pid = pid or os.getpid()
    kids = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            kids += [int(x) for x in (task / "children").read_text().split()]
        except OSError:
            pass

    def tracker(k: int) -> bool:
        try:
            return b"resource_tracker" in Path(f"/proc/{k}/cmdline").read_bytes()
        except OSError:
            return True
    return sorted(k for k in kids if not tracker(k))


def worker_pids(pid: int | None = None) -> list[int]:
    """The multiprocessing worker processes (the ur5 driver's) among `pid`'s children, oldest first."""
    from pathlib import Path

    out = []
    for k in child_pids(pid):
        try:
            if b"spawn_main" in Path(f"/proc/{k}/cmdline").read_bytes():
                out.append(k)
        except OSError:
            pass
    return out


def run(args) -> int:
    from rodservo.clock import RealClock
    from rodservo.drivers.camera_sim import SimCamera
    from rodservo.session import build_session
    from rodservo.viz import sink_from_args

    refuse_devices(args, f"bench {getattr(args, 'bench', None) or 'loop'}")
    cfg = load_with_overrides(args, resolve_hosts=False)  # the config's own hosts are never used here
    cfg.perception.source = args.perception
    cfg.robot.driver = "sim"
    cfg.camera.driver = "sim"
    from rodservo.loop import raise_priority

    priority = raise_priority(cfg.loop.nice)  # as `rodservo run` does, before the session's processes start
    viewer = sink_from_args(args, cfg, name="bench loop")
    try:
        s = build_session(cfg, RealClock())
        if isinstance(s.camera, SimCamera) and args.camera_render is not None:
            s.camera.threaded = args.camera_render != "loop"
            s.camera.render_in = args.camera_render if args.camera_render != "loop" else s.camera.render_in

        def processes() -> dict:
            pid = getattr(s.camera, "render_pid", None) if getattr(s.camera, "_proc", None) is not None else None
            return {"renderer": pid} if pid else {}
        res = soak(s, args.seconds, args.interval, args.json, sinks=[viewer] if viewer else [], processes=processes,
                   priority=priority)
    finally:
        if viewer is not None:
            viewer.close()
    check_stop()  # a stop signal ended the run: its figures are printed, then the reason line, exit 1
    if res.outcome not in ("time_limit", "converged"):
        print(f"rodservo: bench {getattr(args, 'bench', None) or 'loop'} stopped: {res.outcome}: {res.reason}",
              file=sys.stderr)
        return 1
    return 0


def _rendering(camera) -> str:
    """Where the simulated camera renders (a real clock), for the bench's first line."""
    if not getattr(camera, "threaded", False):
        return ", frames rendered on the loop's thread" if hasattr(camera, "threaded") else ""
    proc = getattr(camera, "_proc", None)
    if proc is not None:
        cpu = f" on CPU {proc.cpu}" if proc.cpu is not None else ""
        return f", frames rendered in a process of their own (pid {proc.pid}{cpu}, nice {camera.render_thread_nice})"
    why = f" ({camera.render_fallback})" if getattr(camera, "render_fallback", None) else ""
    return f", frames rendered in a thread{why}"


def soak(s, seconds: float, interval: float, json_path=None, sinks=(), processes=None, priority: str = ""):
    """Run session `s`'s servo for `seconds` of real time, retargeting at every convergence; print
    figures every `interval` s (compute p50/p99/max, overruns, memory of this process and of
    `processes()` — {name: pid} — per window) and at the end; `priority`: why `loop.nice` was not
    applied ('' when it was), for the first line. Returns the loop's RunResult."""
    from rodservo.sim.sampling import random_reachable_pose

    cfg = s.cfg
    rng = np.random.default_rng(cfg.target.seed)
    reports = []
    state = {"next_report": None, "last_index": 0, "targets": 0, "t0": None, "overruns": 0}
    frame_ages = array.array("d")  # cycle start − the used frame's capture time, per cycle with a frame
    centerline_by_start = {True: array.array("d"), False: array.array("d")}  # the stage's time, warm / cold starts

    def memory() -> dict:
        mem = {"main": rss_mb()}
        for name, pid in (processes() if processes else {}).items():
            mem[name] = rss_of(pid)
        return mem

    def on_cycle(loop, rec):
        now = time.monotonic()
        age = rec.record.frame_age
        if not math.isnan(age):  # (NaN: no frame yet)
            frame_ages.append(age)
        stage = rec.record.stages.get("centerline")
        if rec.centerline is not None and stage is not None:
            centerline_by_start[bool(getattr(rec.centerline, "warm", False))].append(stage)
        if state["t0"] is None:
            state["t0"] = now
            state["next_report"] = now + interval
        if loop.policy.phase == "converged":
            state["targets"] += 1
            loop.policy.retarget(target_pose=random_reachable_pose(cfg, rng))
        if now >= state["next_report"]:
            i0 = state["last_index"]
            window = loop.cycle_times[i0:]
            state["last_index"] = len(loop.cycle_times)
            p50, p99, mx = _pc(window)
            mem = memory()
            rep = {"t": now - state["t0"], "cycles": len(loop.cycle_times), "p50_ms": p50, "p99_ms": p99,
                   "max_ms": mx, "overruns": loop.overruns, "window_overruns": loop.overruns - state["overruns"],
                   "rss_mb": mem["main"], "memory_mb": mem, "targets_reached": state["targets"]}
            state["overruns"] = loop.overruns
            reports.append(rep)
            others = "  ".join(f"{k} {v:.1f}" for k, v in mem.items() if k != "main")
            print(f"[{rep['t']:7.1f} s] cycles {rep['cycles']:6d}  compute p50 {p50:5.2f} p99 {p99:5.2f} "
                  f"max {mx:6.2f} ms  overruns {rep['overruns']}  rss {rep['rss_mb']:.1f} MB"
                  + (f" ({others} MB)" if others else "") + f"  targets reached {rep['targets_reached']}", flush=True)
            state["next_report"] += interval

    s.robot.connect()
    try:
        s.camera.connect()
        loop = s.loop(on_cycle=on_cycle, sinks=list(sinks))
        from rodservo.viz.sink import RerunSink  # (no Rerun import: that happens in the viewer's process)

        viewer = any(isinstance(x, RerunSink) for x in sinks)
        print(f"bench loop: {seconds:g} s at {cfg.loop.rate_hz:g} Hz, {cfg.robot.driver} arms + {cfg.camera.driver} "
              f"camera (preset {cfg.camera.sim.preset}), perception {cfg.perception.source}, features "
              f"{cfg.features.kind} p={s.features.p}" + (", viewer on" if viewer else "")
              + (f", {len(sinks) - viewer} other sink(s)" if len(sinks) > viewer else "") + _rendering(s.camera)
              + (f"; {priority}" if priority else ""), flush=True)
        rss0 = rss_mb()
        res = loop.run(max_seconds=seconds)
    finally:
        s.robot.stop(cfg.robot.stop_timeout_s)
        s.robot.disconnect()
        s.camera.disconnect()
    p50, p99, mx = _pc(loop.cycle_times)
    print(f"\nwhole run: {loop.cycles} cycles, {loop.overruns} overruns, outcome {res.outcome}: {res.reason}")
    bg = loop.run_background_cpus
    if bg:
        print(f"CPUs: background work (renderer, viewer) on CPU {', '.join(map(str, bg))}; the loop's thread on "
              f"{', '.join(map(str, loop.run_cpus or ['?']))} (rodservo.cpus)")
    print(f"cycle compute  p50 {p50:.2f} ms  p99 {p99:.2f} ms  max {mx:.2f} ms  (budget {1000 / cfg.loop.rate_hz:.1f} "
          f"ms)")
    a, b, c = _pc(loop.wake_lateness)
    print(f"wake-up lateness (sleep → cycle start, the OS's share) p50 {a:.3f} ms  p99 {b:.3f} ms  max {c:.2f} ms; "
          f"cycles started > 10 ms late: {int(np.sum(np.asarray(loop.wake_lateness) > 0.010))}")
    for name, vals in loop.stage_times.items():
        a, b, c = _pc(vals)
        print(f"  {name:<14} p50 {a:6.3f} ms  p99 {b:6.3f} ms  max {c:7.3f} ms")
    warm, cold = centerline_by_start[True], centerline_by_start[False]
    if warm or cold:
        line = "  centerline stage by start:"
        for name, vals in (("warm", warm), ("cold", cold)):
            if vals:
                a, b, c = _pc(vals)
                line += f" {name} {len(vals)} frames p50 {a:.2f} ms  p99 {b:.2f} ms  max {c:.2f} ms;"
            else:
                line += f" {name} 0 frames;"
        print(line.rstrip(";"))
    if frame_ages:
        a, b, c = _pc(frame_ages)
        print(f"  frame age (cycle start − capture, the camera's latency included) p50 {a:.1f} ms  p99 {b:.1f} ms  "
              f"max {c:.1f} ms")
    render_s = getattr(s.camera, "render_s", None)
    if render_s:  # the simulated camera's own process or thread (a real clock): not in the loop's compute
        a, b, c = _pc(render_s)
        ca, cb, cc = _pc(s.camera.render_cpu_s)
        where = "process" if getattr(s.camera, "render_in", "thread") == "process" else "thread"
        print(f"  rendering {where}: {len(render_s)} frames, wall p50 {a:.2f} ms  p99 {b:.2f} ms  max {c:.2f} ms; "
              f"CPU p50 {ca:.2f} ms  p99 {cb:.2f} ms (off the loop's thread); "
              f"{getattr(s.camera, 'loop_rendered', 0)} frames rendered by the loop's read (the {where} late)")
    stages = {k: np.asarray(v) for k, v in loop.stage_times.items()}
    if "camera" in stages and len(stages["camera"]) == len(loop.cycle_times):
        rest = np.asarray(loop.cycle_times) - stages["camera"]
        a, b, c = _pc(rest)
        print(f"  compute without the camera stage (the simulated webcam's rendering): p50 {a:.2f} ms  p99 {b:.2f} ms"
              f"  max {c:.2f} ms")
    if reports:
        first, last = reports[0], reports[-1]
        for name in first["memory_mb"]:
            m0, m1 = first["memory_mb"][name], last["memory_mb"][name]
            print(f"memory {name}: first report {m0:.1f} MB, last {m1:.1f} MB ({(m1 - m0) / m0 * 100:+.1f} %)")
        print(f"memory: start {rss0:.1f} MB; cycle p50 drift {last['p50_ms'] - first['p50_ms']:+.3f} ms "
              f"(first → last window); cycle p99 per window {min(r['p99_ms'] for r in reports):.2f}-"
              f"{max(r['p99_ms'] for r in reports):.2f} ms")
    if json_path:
        with open(json_path, "w") as fh:
            json.dump({"reports": reports, "cycles": loop.cycles, "overruns": loop.overruns,
                       "outcome": res.outcome, "reason": res.reason,
                       "wake_lateness_ms": _pc(loop.wake_lateness), "p50_ms": p50, "p99_ms": p99, "max_ms": mx,
                       "stages": {k: _pc(v) for k, v in loop.stage_times.items()},
                       "frame_age_ms": _pc(frame_ages) if frame_ages else None,
                       "centerline_warm_ms": _pc(warm) if warm else None, "centerline_cold_frames": len(cold),
                       "render_in": getattr(s.camera, "render_in", None) if render_s else None,
                       "render_thread_ms": _pc(render_s) if render_s else None,
                       "render_thread_cpu_ms": _pc(s.camera.render_cpu_s) if render_s else None}, fh, indent=1)
    return res
