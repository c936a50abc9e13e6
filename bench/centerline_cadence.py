"""Frame → centerline at the loop's cadence, alone: what sleeping between frames costs the pipeline.

The packaged default config's image pipeline on ~300 webcam frames of the simulated rod moving
(rendered first, on a simulated clock), timed three passes each: back to back, then with a wait
between frames as a 30 Hz loop has (`--sleep` seconds asleep, then `--spin` seconds busy-waiting).
Nothing else runs: no renderer, no loop. Prints wall p50 / p99 / max per way of waiting, in the
same process, so the ratios compare like with like.

    python bench/centerline_cadence.py                     # back to back, sleep 28 ms, spin 28 ms, 25 + 3
    python bench/centerline_cadence.py --waits 0:0,0.028:0
    python bench/centerline_cadence.py --tuned             # with the settings `snapshot --tune` proposes
                                                           # from the first frames (the lab's first day)
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from rodservo.config import load_config  # noqa: E402
from rodservo.session import sim_rig  # noqa: E402


def frames(n: int):
    cfg = load_config(None)
    cfg.perception.source = "image"
    clock, rig, ex = sim_rig(cfg)
    rig.robot.connect()
    rig.camera.connect()
    out = []
    for k in range(n):
        clock.advance(1 / 30)
        rig.robot.read()
        f = rig.camera.read_latest()
        if f is not None:
            out.append(f.image)
        rig.robot.send(np.array([0.01, -0.01, 0.02, -0.005, 0.01, -0.05]) * np.sin(k / 20))
    return ex, out


def timed(ex, images, sleep_s: float, spin_s: float, passes: int) -> np.ndarray:
    ts = []
    for _ in range(passes):
        for img in images:
            if sleep_s > 0:
                time.sleep(sleep_s)
            end = time.perf_counter() + spin_s
            while time.perf_counter() < end:
                pass
            t = time.perf_counter()
            ex.extract(img)
            ts.append(time.perf_counter() - t)
    return np.asarray(ts) * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--passes", type=int, default=3)
    ap.add_argument("--tuned", action="store_true",
                    help="the pipeline with the settings tuning proposes from the first 5 frames (as snapshot --tune)")
    ap.add_argument("--waits", default="0:0,0.028:0,0:0.028,0.025:0.003",
                    help="comma-separated SLEEP:SPIN pairs [s] between frames")
    a = ap.parse_args()
    waits = []
    for item in a.waits.split(","):
        try:
            sl, sp = (float(x) for x in item.split(":"))
        except ValueError:
            print(f"centerline_cadence: --waits: {item!r} is not SLEEP:SPIN (seconds, e.g. 0.028:0)", file=sys.stderr)
            return 2
        if not (0 <= sl <= 1 and 0 <= sp <= 1):
            print(f"centerline_cadence: --waits: {item!r}: each of SLEEP and SPIN between 0 and 1 s", file=sys.stderr)
            return 2
        waits.append((sl, sp))
    ex, images = frames(a.frames)
    if a.tuned:
        from rodservo.controller.perception.image_pipeline import ImagePipeline
        from rodservo.controller.perception.tuning import tune

        tr = tune(images[0], ex.cfg, frames=images[1:5])
        print("tuned: " + ", ".join(f"{k} {v}" for k, v in tr.settings.items() if not k.startswith("marker")))
        ex = ImagePipeline(tr.config, ex.width, ex.height)
    for img in images[:20]:  # warm the pipeline's own state (warm starts)
        ex.extract(img)
    print(f"frame -> centerline on {len(images)} webcam frames, {a.passes} passes each [ms wall]:")
    for sl, sp in waits:
        t = timed(ex, images, sl, sp, a.passes)
        print(f"  sleep {sl * 1000:5.1f} ms, spin {sp * 1000:5.1f} ms between frames: p50 {np.percentile(t, 50):5.2f}"
              f"  p99 {np.percentile(t, 99):5.2f}  max {t.max():6.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
