"""A long run through the `ur5` driver and the real ur_rtde wheel, against two loopback fake UR
controllers, through rendered images: memory of every process, cycle p99 per window, stops.

The lab's config (`config/dual_ur5.yaml`) with its arms at two fake controllers (own processes,
the real RTDE protocol), the simulated camera rendering the rod between the arms' *measured*
poses, the image pipeline, the packaged DAE; the servo retargets each time it converges, so the
arms keep moving (`rodservo bench loop`'s `soak`). Every `--interval` seconds: cycle compute
p50/p99/max, overruns, and the resident memory of this process, each ur5 worker and each fake
controller. A stop before `--seconds` (a spurious fault) is reported with its reason, exit 1.

    python bench/ur5_soak.py [--seconds 1800] [--interval 60] [--set KEY=VALUE ...]
"""
from __future__ import annotations

import argparse
import random
import socket
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "src"), str(ROOT)]

from rodservo.bench.loop import soak, worker_pids  # noqa: E402
from rodservo.clock import RealClock  # noqa: E402
from rodservo.commands.common import load_with_overrides  # noqa: E402
from rodservo.loop import raise_priority  # noqa: E402
from rodservo.session import build_session  # noqa: E402
from rodservo.testing.fake_ur import FakeURProcess, tool_down_pose  # noqa: E402


def free_host() -> str:
    while True:
        host = f"127.{random.randint(64, 127)}.{random.randint(0, 255)}.{random.randint(2, 250)}"
        ok = True
        for port in (30004, 30003, 29999):
            with socket.socket() as s:
                try:
                    s.bind((host, port))
                except OSError:
                    ok = False
        if ok:
            return host


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=1800.0)
    ap.add_argument("--interval", type=float, default=60.0)
    ap.add_argument("--json", metavar="PATH")
    ap.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE")
    a = ap.parse_args()
    hosts = {"left": free_host(), "right": free_host()}
    tmp = Path(tempfile.mkdtemp(prefix="ur5_soak_"))
    args = argparse.Namespace(config=str(ROOT / "config" / "dual_ur5.yaml"), driver="ur5", camera="sim",
                              arm_host=[f"{k}={v}" for k, v in hosts.items()], overrides=a.overrides)
    cfg = load_with_overrides(args)
    fakes = {}
    try:
        for arm in cfg.robot.arms:
            x, y, th = arm.start_pose
            fakes[arm.name] = FakeURProcess(hosts[arm.name], tool_down_pose(x, y, th, z=0.2),
                                            record=tmp / f"fake_{arm.name}.jsonl", max_lifetime=a.seconds + 600)
        priority = raise_priority(cfg.loop.nice)  # as `rodservo run` does, before the driver's workers start
        s = build_session(cfg, RealClock())

        def processes():
            workers = worker_pids()
            out = {f"worker {n}": pid for n, pid in zip(("left", "right"), workers, strict=False)}
            out.update({f"fake {n}": f.proc.pid for n, f in fakes.items()})
            if getattr(s.camera, "_proc", None) is not None:  # the simulated camera's rendering process
                out["renderer"] = s.camera.render_pid
            return out

        res = soak(s, a.seconds, a.interval, a.json, processes=processes, priority=priority)
    finally:
        for f in fakes.values():
            f.stop()
    spurious = res.outcome not in ("time_limit", "converged")
    print(f"outcome {res.outcome}: {res.reason}" + (" (a stop before the end)" if spurious else "; no stop"))
    print(f"the fake controllers' records (every command and event): {tmp}")
    return 1 if spurious else 0


if __name__ == "__main__":
    sys.exit(main())
