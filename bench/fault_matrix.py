"""Measure, for each robot/process fault injected mid-run, the time from the fault to the stop command.

    python bench/fault_matrix.py [--repeats 3]

Uses the `fake` driver (threaded arm controllers in real time) and the real loop. Prints one
row per fault: outcome, the reason line, and fault→stop time (median and max over repeats).
"""
from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from conftest import near_target_config  # noqa: E402

from rodservo.clock import RealClock  # noqa: E402
from rodservo.drivers.fake import FAULTS  # noqa: E402
from rodservo.loop import StopRequest, install_signal_handlers  # noqa: E402
from rodservo.session import build_session  # noqa: E402


def one(fault: str, t_fault: float = 1.517):  # off the 30 Hz grid: the fault lands mid-cycle
    cfg = near_target_config()
    cfg.robot.driver = "fake"
    clock = RealClock()
    s = build_session(cfg, clock)
    s.robot.connect()
    s.camera.connect()
    stop = StopRequest()
    loop = s.loop(stop=stop)
    if fault in FAULTS:
        s.robot.inject("right", fault, at=t_fault)
    elif fault == "exception":
        enc = s.features.encode
        t_start = clock.now()

        def boom(c):
            if clock.now() - t_start >= t_fault:
                raise RuntimeError("boom")
            return enc(c)
        loop.features = type("F", (), {"encode": staticmethod(boom), "decode": staticmethod(s.features.decode),
                                       "p": s.features.p, "meta": s.features.meta})()
    elif fault in ("SIGINT", "SIGTERM"):
        sig = getattr(signal, fault)
        threading.Timer(t_fault, lambda: os.kill(os.getpid(), sig)).start()
    with install_signal_handlers(stop):
        res = loop.run(max_seconds=20)
    t_stop = s.robot.stop_calls[0] - s.robot._t0
    s.robot.disconnect()
    return res, t_stop - t_fault


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print(f"{'fault':<17} {'exit':>4}  {'fault->stop median':>18} {'max':>8}  reason")
    for fault in list(FAULTS) + ["exception", "SIGINT", "SIGTERM"]:
        lat, res = [], None
        for _ in range(args.repeats):
            res, dt = one(fault)
            lat.append(dt)
        print(f"{fault:<17} {res.exit_code:>4}  {np.median(lat) * 1000:15.0f} ms {np.max(lat) * 1000:5.0f} ms  "
              f"{res.reason}")


if __name__ == "__main__":
    main()
