"""Command round trip of the `ur5` driver: driver.send() → the (fake) controller receives the speedL.

Starts two fake UR controllers (own processes, loopback), connects the real driver (real
ur_rtde wheel in its worker processes), sends N commands at the loop rate, each tagged by a
unique vx, and matches each against the fake controller's record (CLOCK_MONOTONIC stamps,
comparable between processes). Also times the driver calls themselves.

    python bench/ur5_roundtrip.py [--n 600] [--rate 30] [--hosts 127.0.0.2,127.0.0.3]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "src"), str(ROOT)]

from rodservo.config.schema import ArmConfig, Config, RobotConfig  # noqa: E402
from rodservo.drivers.ur5 import UR5Driver  # noqa: E402
from rodservo.testing.fake_ur import FakeURProcess, tool_down_pose  # noqa: E402


def pct(a, q):
    return float(np.percentile(np.asarray(a), q)) if len(a) else math.nan


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=600, help="commands per arm")
    ap.add_argument("--rate", type=float, default=30.0, help="send rate [Hz]")
    ap.add_argument("--hosts", default="127.0.0.2,127.0.0.3")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    hosts = a.hosts.split(",")
    tmp = Path(tempfile.mkdtemp(prefix="ur5_roundtrip_"))
    rec = tmp / "fake.jsonl"
    names = ("left", "right")
    fakes = [FakeURProcess(h, tool_down_pose(0.35, 0.0, 0.0), record=rec) for h in hosts]
    cfg = RobotConfig(driver="ur5", arms=[
        ArmConfig(name="left", host=hosts[0], base_pose=[-0.55, 0.0, 0.0]),
        ArmConfig(name="right", host=hosts[1], base_pose=[0.55, 0.0, math.pi])])
    d = UR5Driver(Config(robot=cfg))
    t_send, dur_send, dur_read = [], [], []
    try:
        t0 = time.perf_counter()
        d.connect()
        t_connect = time.perf_counter() - t0
        period = 1.0 / a.rate
        nxt = time.monotonic()
        for k in range(a.n):
            vx = (1 if k % 2 else -1) * 1e-6 * (k + 1)  # unique tag, tiny alternating motion
            cmd = np.array([vx, 0.0, 0.0, vx, 0.0, 0.0])
            t0 = time.perf_counter()
            d.read()
            dur_read.append(time.perf_counter() - t0)
            ts = time.monotonic()
            t0 = time.perf_counter()
            sent = d.send(cmd)
            dur_send.append(time.perf_counter() - t0)
            assert sent[0] == vx, d.last_refusal
            t_send.append((ts, vx))
            nxt += period
            time.sleep(max(0.0, nxt - time.monotonic()))
        time.sleep(0.2)
        t0 = time.perf_counter()
        stopped = d.stop(0.5)
        t_stop = time.perf_counter() - t0
    finally:
        d.disconnect()
        for f in fakes:
            f.stop()
    out = {"n_per_arm": a.n, "rate_hz": a.rate, "connect_s": t_connect, "stop_s": t_stop, "stop_confirmed": stopped,
           "cpu_count": os.cpu_count(), "load_avg_1min": os.getloadavg()[0]}
    for name, fake in zip(names, fakes, strict=False):
        first = {}
        for r in fake.records("command"):
            if r["name"] == "speedL":
                first.setdefault(r["xd"][0], r["mono"])
        lat = [first[vx] - ts for ts, vx in t_send if vx in first]
        out[name] = {"matched": len(lat), "median_ms": pct(lat, 50) * 1e3, "p99_ms": pct(lat, 99) * 1e3,
                     "max_ms": max(lat) * 1e3 if lat else math.nan}
    out["send_call_ms"] = {"median": pct(dur_send, 50) * 1e3, "p99": pct(dur_send, 99) * 1e3,
                           "max": max(dur_send) * 1e3}
    out["read_call_ms"] = {"median": pct(dur_read, 50) * 1e3, "p99": pct(dur_read, 99) * 1e3,
                           "max": max(dur_read) * 1e3}
    if a.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"ur5 command round trip (driver.send -> fake controller receives speedL), {a.n} commands per arm "
              f"at {a.rate:g} Hz, {out['cpu_count']} CPUs, load {out['load_avg_1min']:.1f}")
        for name in names:
            o = out[name]
            print(f"  {name:<6} median {o['median_ms']:.2f} ms   p99 {o['p99_ms']:.2f} ms   max {o['max_ms']:.2f} ms"
                  f"   ({o['matched']}/{a.n} matched)")
        for k in ("send_call_ms", "read_call_ms"):
            o = out[k]
            print(f"  driver.{k.split('_')[0]}() call  median {o['median'] * 1e3:.0f} us   p99 {o['p99'] * 1e3:.0f} us"
                  f"   max {o['max'] * 1e3:.0f} us")
        print(f"  connect {t_connect:.2f} s   stop() {t_stop * 1e3:.1f} ms (confirmed {stopped})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
