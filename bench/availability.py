"""Availability under load: N hardware-in-the-loop convergence runs in a row beside a CPU-heavy
job, counting the runs that stopped spuriously, and what a real stall still takes to stop.

Each run is `rodservo run --config config/dual_ur5.yaml --driver ur5 --camera sim` against two
loopback fake UR controllers (own processes, the real ur_rtde wheel), to a near target, with the
config's bounds (the defaults unless `--set` changes them). Beside it, `--hogs` processes spin
at full speed (a busy lab PC: a compile, a training). Reported per run: outcome, cycle wake-up
lateness p99/max, compute p99, overruns. Then the stall: one run in which the left arm's worker
is frozen (SIGSTOP) for `--stall` seconds mid-run — the time from the freeze to the stop that
each fake controller receives, which must stay within 0.5 s.

    python bench/availability.py [--runs 20] [--hogs 2] [--stall 1.0] [--set KEY=VALUE ...]
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "src"), str(ROOT)]

from bench.ur5_soak import free_host  # noqa: E402
from rodservo.bench.loop import worker_pids  # noqa: E402
from rodservo.testing.fake_ur import FakeURProcess, tool_down_pose  # noqa: E402

NEAR = ["--set", "target.mode=pose", "--set", "target.pose=[0.36,0.012,0.08,0.34,-0.01,-0.06]"]


def _hog(stop):
    x = 0
    while not stop.is_set():
        for _ in range(100000):
            x += 1


def one_run(hosts, tmp: Path, extra, stall: float | None = None, stall_at: float = 6.0) -> dict:
    cmd = [sys.executable, "-m", "rodservo.cli", "run", "--config", str(ROOT / "config" / "dual_ur5.yaml"),
           "--driver", "ur5", "--camera", "sim", "--no-status", "--max-seconds", "90", "--log-dir", str(tmp / "runs"),
           "--summary-json", str(tmp / "s.json"), *NEAR, *extra]
    for name, host in hosts.items():
        cmd += ["--arm-host", f"{name}={host}"]
    (tmp / "s.json").unlink(missing_ok=True)
    t0 = time.monotonic()
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp)
    t_freeze = None
    if stall is not None:
        time.sleep(stall_at)  # mid-run: moving to record the target
        w = worker_pids(p.pid)
        if w and p.poll() is None:
            t_freeze = time.monotonic()
            os.kill(w[0], signal.SIGSTOP)
            time.sleep(stall)
            try:
                os.kill(w[0], signal.SIGCONT)
            except ProcessLookupError:
                pass  # the driver gave up on the stuck worker and ended it
    out, err = p.communicate(timeout=180)
    s = json.loads((tmp / "s.json").read_text()) if (tmp / "s.json").is_file() else {}
    reason = next((x for x in err.splitlines() if x.startswith("rodservo: stopped:")), "")
    return {"code": p.returncode, "outcome": s.get("outcome"), "reason": s.get("reason") or reason,
            "seconds": time.monotonic() - t0, "wake_p99_ms": 1e3 * ((s.get("wake_lateness_s") or {}).get("p99") or 0),
            "wake_max_ms": 1e3 * ((s.get("wake_lateness_s") or {}).get("max") or 0),
            "compute_p99_ms": 1e3 * ((s.get("cycle_compute_s") or {}).get("p99") or 0),
            "overruns": s.get("overruns"), "t_freeze": t_freeze}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--hogs", type=int, default=2, help="CPU-spinning processes beside the runs")
    ap.add_argument("--stall", type=float, default=1.0, help="seconds the left worker is frozen in the stall run")
    ap.add_argument("--stall-at", type=float, default=6.0, help="... this many seconds after the run's start")
    ap.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE")
    ap.add_argument("--json", metavar="PATH")
    ap.add_argument("--fake-nice", type=int, default=-10, help="the fake controllers' nice value (they stand for "
                                                                 "the arms' own controllers)")
    a = ap.parse_args()
    extra = [x for kv in a.overrides for x in ("--set", kv)]
    hosts = {"left": free_host(), "right": free_host()}
    tmp = Path(tempfile.mkdtemp(prefix="availability_"))
    record = tmp / "fake.jsonl"
    fakes = {n: FakeURProcess(h, tool_down_pose(0.35, 0.0, 0.0, z=0.2), record=record, max_lifetime=7200)
             for n, h in hosts.items()}
    for f in fakes.values():  # they stand for the arms' own controllers (other machines): not starved by the hogs
        try:
            os.setpriority(os.PRIO_PROCESS, f.proc.pid, a.fake_nice)
        except OSError as exc:
            print(f"fake controllers at normal priority ({exc.strerror})")
    stop = mp.Event()
    hogs = [mp.Process(target=_hog, args=(stop,), daemon=True) for _ in range(a.hogs)]
    for h in hogs:
        h.start()
    rows = []
    try:
        for i in range(a.runs):
            r = one_run(hosts, tmp, extra)
            rows.append(r)
            print(f"run {i + 1:2d}/{a.runs}: exit {r['code']} {r['outcome']} ({r['reason'][:70]}), "
                  f"{r['seconds']:.1f} s, wake-up late p99 {r['wake_p99_ms']:.1f} / max {r['wake_max_ms']:.1f} ms, "
                  f"compute p99 {r['compute_p99_ms']:.1f} ms, overruns {r['overruns']}", flush=True)
            for f in fakes.values():  # back home for the next run
                f.command("pose " + ",".join(map(str, tool_down_pose(0.35, 0.0, 0.0, z=0.2))))
        spurious = [r for r in rows if r["outcome"] != "converged"]
        print(f"\n{len(rows) - len(spurious)}/{len(rows)} converged beside {a.hogs} CPU hogs; "
              f"{len(spurious)} stopped spuriously" + (": " + "; ".join(r["reason"][:80] for r in spurious)
                                                       if spurious else ""))
        if rows:
            print(f"wake-up lateness max over the runs {max(r['wake_max_ms'] for r in rows):.1f} ms, p99 median "
                  f"{np.median([r['wake_p99_ms'] for r in rows]):.1f} ms; compute p99 median "
                  f"{np.median([r['compute_p99_ms'] for r in rows]):.1f} ms")
        # the real stall
        r = one_run(hosts, tmp, extra, stall=a.stall, stall_at=a.stall_at)
        stops = {}
        for name, f in fakes.items():
            t = [x["mono"] for x in f.records("command") if x["mono"] > (r["t_freeze"] or 0)
                 and (x["name"] == "speedStop" or (x["name"] == "speedL" and not any(x["xd"])))]
            t += [x["mono"] for x in f.records("dashboard") if x["mono"] > (r["t_freeze"] or 0) and x["line"] == "stop"]
            t += [x["mono"] for x in f.records("event")
                  if x["mono"] > (r["t_freeze"] or 0) and x.get("event") == "watchdog"]
            stops[name] = (min(t) - r["t_freeze"]) if t and r["t_freeze"] else None
        print(f"stall: the left worker frozen {a.stall:g} s: exit {r['code']} ({r['reason'][:90]}); first stop "
              + ", ".join(f"{n} {1e3 * v:.0f} ms" if v is not None else f"{n} none" for n, v in stops.items())
              + " after the freeze")
        if a.json:
            Path(a.json).write_text(json.dumps({"runs": rows, "stall": r, "stall_stop_s": stops}, indent=1))
    finally:
        stop.set()
        for h in hogs:
            h.join(2)
        for f in fakes.values():
            f.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
