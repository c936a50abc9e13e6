"""State latency on one arm: what the loop does about it, measured.

    python bench/state_latency.py [--latencies 0,0.05,0.1,0.2] [--repeats 2]

`rodservo run --driver ur5` against two loopback fake UR controllers (the real ur_rtde wheel), the left
controller's RTDE state stream delayed by L (every output package leaves L after it was sampled):

* **from the start** (`fake_ur --latency L`): the run's outcome, its time, its final T3, and the state
  age the loop measured (the summary's ``state_age_s``: beyond the freshest state of the run);
* **from mid-run** (the fake's `latency L` once the arms move): the outcome and the stop line.

A latency present from the connect cannot be told from the controllers' clock offset (the loop measures
ages against the freshest state it has seen); one that appears mid-run is measured, and above
``robot.max_state_age_s`` it stops the run.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from ur_fixtures import free_loopback_hosts, wait_until  # noqa: E402

from rodservo.config import load_config  # noqa: E402
from rodservo.testing.fake_ur import FakeURProcess, tool_down_pose  # noqa: E402

CONFIG = ROOT / "config" / "dual_ur5.yaml"


def one(latency: float, onset: str, tmp: Path, sets: tuple) -> dict:
    cfg = load_config(CONFIG)
    hosts = dict(zip(("left", "right"), free_loopback_hosts(2), strict=True))
    fakes = {}
    try:
        for arm in cfg.robot.arms:
            x, y, th = arm.start_pose
            extra = ["--latency", str(latency)] if (arm.name == "left" and onset == "start") else []
            fakes[arm.name] = FakeURProcess(hosts[arm.name], tool_down_pose(x, y, th, z=0.2), record=tmp / "f.jsonl",
                                            extra_args=extra, start_timeout=60.0)
        cmd = [sys.executable, "-m", "rodservo.cli", "run", "--config", str(CONFIG), "--driver", "ur5", "--camera",
               "sim", "--set", "camera.sim.preset=ideal", "--no-status", "--max-seconds", "60",
               "--summary-json", str(tmp / "s.json"), "--log-dir", str(tmp / "runs")]
        for item in sets:
            cmd += ["--set", item]
        for name, host in hosts.items():
            cmd += ["--arm-host", f"{name}={host}"]
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             env=dict(os.environ, PYTHONPATH=str(ROOT / "src")), cwd=tmp)
        t_fault = None
        if onset == "mid":
            wait_until(lambda: p.poll() is not None or sum(1 for r in fakes["left"].records("command")
                                                           if r["name"] == "speedL" and any(r["xd"])) >= 20, 60, 0.05)
            t_fault = time.monotonic()
            fakes["left"].command(f"latency {latency}")
        out, err = p.communicate(timeout=120)
        t_end = time.monotonic()
        summary = json.loads((tmp / "s.json").read_text()) if (tmp / "s.json").exists() else {}
        line = next((ln for ln in reversed(err.splitlines()) if ln.startswith("rodservo:")), "")
        ages = (summary.get("state_age_s") or {}).get("arms", {})
        return {"latency": latency, "onset": onset, "exit": p.returncode, "outcome": summary.get("outcome"),
                "duration_s": summary.get("duration_s"), "t3": summary.get("final_t3_px"), "line": line,
                "age_left": ages.get("left"), "age_right": ages.get("right"),
                "stop_after_s": None if t_fault is None else t_end - t_fault}
    finally:
        for f in fakes.values():
            f.stop()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--latencies", default="0,0.05,0.1,0.2")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--set", action="append", default=[], help="a config override for the runs (KEY=VALUE)")
    args = ap.parse_args()
    lats = [float(x) for x in args.latencies.split(",") if x]
    print(f"{'latency':>8} {'onset':<6} {'exit':>4} {'outcome':<10} {'time':>7} {'T3 px':>6} "
          f"{'age left p50/p99/max ms':>26}  line")
    for onset in ("start", "mid"):
        for lat in lats:
            if onset == "mid" and lat == 0:
                continue
            for _ in range(args.repeats):
                with tempfile.TemporaryDirectory(prefix="latency-") as tmp:
                    r = one(lat, onset, Path(tmp), tuple(args.set))
                a = r["age_left"] or {}
                ages = "/".join(f"{a[k] * 1000:.0f}" for k in ("p50", "p99", "max")) if a else "-"
                dur = f"{r['duration_s']:.1f} s" if r["duration_s"] is not None else "-"
                t3 = f"{r['t3']:.2f}" if r["t3"] is not None else "-"
                print(f"{lat * 1000:6.0f}ms {onset:<6} {r['exit']:>4} {str(r['outcome']):<10} {dur:>7} {t3:>6} "
                      f"{ages:>26}  {r['line'][:140]}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
