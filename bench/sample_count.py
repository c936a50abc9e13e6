"""Validation error against sample count: how many samples `rodservo train` needs (the README's table).

Trains, for each count N, the first N samples of one collection with the command a user runs,
``rodservo train --data DIR --samples N --out M --no-prior --no-progress`` (the DAE's default
training unless the options below change it), and prints the model's validation figures, the
out-of-training-data limit `run` would apply (max(features.max_reconstruction_px, 2 x p99,
3 x mean), at most 30 px), whether `run` takes it, the epochs and the wall time. Beside the
training `--hogs K` runs K ``yes > /dev/null`` processes (a busy PC). The epochs decide how long
training runs (early stopping, at most `--epochs`), so the figures are the same quiet or beside the
hogs: only the wall times differ (timings: measure them on a quiet machine).

    python bench/sample_count.py --data DIR [--counts 1000,2000,3000,5000,10000,20000] [--hogs 2]
        [--features dae] [--threads 1] [--seed 0] [--train-arg=--epochs=300 ...]

The collection the README's counts come from: the first day's, on the two fake UR controllers with the simulated
camera and the settings `snapshot --tune --write` gives (``bench/fake_arm_collection.sh DIR 10000``, real time,
~17 min; the data in DIR/data/rod1). A simulated stand-in, as dense (a sample every 0.1 s of the walk) but with
the simulator's motion: ``rodservo collect --config dual_ur5.yaml --driver sim --source image --step-s 0.1
--samples 20000 --workers 1 --out DIR``.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "src")]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a collection (rodservo collect --out)")
    ap.add_argument("--counts", default="1000,2000,3000,5000,10000,20000", help="sample counts, comma-separated")
    ap.add_argument("--features", default="dae", choices=["dae", "pca"])
    ap.add_argument("--hogs", type=int, default=0, help="'yes > /dev/null' processes beside the training")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (train's default: 1)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--train-arg", action="append", default=[], help="more options for rodservo train (--x=v)")
    a = ap.parse_args()
    from rodservo.learning.verdict import model_verdict
    from rodservo.models import load_feature_map

    counts = [int(x) for x in a.counts.split(",") if x.strip()]
    hogs = [subprocess.Popen(["yes"], stdout=subprocess.DEVNULL) for _ in range(a.hogs)]
    tmp = Path(tempfile.mkdtemp(prefix="sample_count_"))
    rows = []
    try:
        print(f"data {a.data}; {a.features}, --threads {a.threads}, --seed {a.seed} {' '.join(a.train_arg)}; "
              f"{a.hogs} x 'yes > /dev/null' beside; load average {os.getloadavg()[0]:.1f} at the start", flush=True)
        for n in counts:
            out = tmp / f"m{n}.pt"
            cmd = [sys.executable, "-m", "rodservo.cli", "train", "--data", a.data, "--samples", str(n), "--out",
                   str(out), "--features", a.features, "--threads", str(a.threads), "--seed", str(a.seed),
                   "--no-prior", "--no-progress", *[w for x in a.train_arg for w in x.split("=", 1)]]
            t0 = time.perf_counter()
            p = subprocess.run(cmd, capture_output=True, text=True)
            wall = time.perf_counter() - t0
            if not out.is_file():
                print(f"N = {n}: no model ({p.returncode}): {p.stderr.strip().splitlines()[-1:]}", flush=True)
                continue
            fm = load_feature_map(out)
            m = fm.meta
            v = model_verdict(m, int(m.get("samples", n)), kind=fm.kind)
            rows.append((n, m["val_mean_px"], m["val_p99_px"], v.limit_px, v.usable, m.get("epochs_run", "-"),
                         m.get("best_epoch", "-"), m.get("stopped", "-"), wall, p.returncode))
            print(f"N = {n}: mean {m['val_mean_px']:.2f} px, p99 {m['val_p99_px']:.2f} px, limit {v.limit_px:.1f} "
                  f"px, usable {v.usable}; epochs {rows[-1][5]} (best {rows[-1][6]}, {rows[-1][7]}); {wall:.0f} s "
                  f"wall (exit {p.returncode}); load average {os.getloadavg()[0]:.1f}", flush=True)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    print("\n| samples | " + " | ".join(f"{r[0]:,}".replace(",", " ") for r in rows) + " |")
    print("|---|" + "---|" * len(rows))
    print("| validation mean / p99 [px] | " + " | ".join(f"{r[1]:.1f} / {r[2]:.1f}" for r in rows) + " |")
    print("| out-of-data limit [px] | " + " | ".join(f"{r[3]:.1f}" for r in rows) + " |")
    print("| usable by `run` (≤ 30 px) | " + " | ".join("yes" if r[4] else "no" for r in rows) + " |")
    print("| epochs (best) | " + " | ".join(f"{r[5]} ({r[6]})" for r in rows) + " |")
    print("| training wall time [s] (a timing) | " + " | ".join(f"{r[8]:.0f}" for r in rows) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
