"""Dry runs of the first day's config with and without the settings `snapshot --tune` proposes: confidence holds
and final T3 for each (issue 30's closing note).

In a fresh folder: `rodservo init` (the lab's dual_ur5.yaml), a copy of it (tuned.yaml) and `rodservo snapshot
--config tuned.yaml --driver sim --tune --write --out tune.png` (the settings written into the copy, as the README's
step 3 does); then for each config and each
target seed `rodservo run --config C --driver sim --sim-time --set target.mode=random --set target.seed=S` (the
simulated webcam and the whole image pipeline, on a simulated clock: the figures are not timings). Reported per run:
outcome, final T3, the 'centerline confidence below ...' holds (episodes, cycles) and every other hold.

    python bench/first_day_dry_runs.py [--seeds 1,2,3,4] [--set KEY=VALUE ...]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import yaml


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "rodservo.cli", *args], capture_output=True, text=True, cwd=cwd)


def _holds(log: Path) -> tuple[int, int, int]:
    """(confidence hold episodes, cycles held on confidence, other hold episodes) of one run log."""
    episodes = cycles = other = 0
    for line in log.read_text().splitlines():
        row = json.loads(line)
        if row.get("type") == "event" and row.get("name") == "hold":
            if str(row.get("reason", "")).startswith("centerline confidence"):
                episodes += 1
            elif row.get("reason") != "no camera frame yet":
                other += 1
        elif row.get("type") == "cycle" and str(row.get("hold") or "").startswith("centerline confidence"):
            cycles += 1
    return episodes, cycles, other


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="1,2,3,4")
    ap.add_argument("--set", action="append", default=[], dest="overrides")
    a = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="first_day_dry_"))
    assert _cli("init", cwd=work).returncode == 0
    (work / "tuned.yaml").write_text((work / "dual_ur5.yaml").read_text())
    p = _cli("snapshot", "--config", "tuned.yaml", "--driver", "sim", "--tune", "--write", "--out", "tune.png",
             cwd=work)
    if p.returncode != 0:
        print(p.stderr)
        return 1
    block = yaml.safe_load((work / "tuned.yaml").read_text())["perception"]
    untuned = yaml.safe_load((work / "dual_ur5.yaml").read_text()).get("perception") or {}
    block = {k: v for k, v in block.items() if untuned.get(k, object()) != v}  # what --write changed
    print(f"folder {work}; snapshot --tune proposed: {json.dumps(block)}", flush=True)
    extra = [w for kv in a.overrides for w in ("--set", kv)]
    rows = []
    for name in ("dual_ur5.yaml", "tuned.yaml"):
        for seed in [int(x) for x in a.seeds.split(",")]:
            summary = work / f"s_{name}_{seed}.json"
            p = _cli("run", "--config", name, "--driver", "sim", "--sim-time", "--no-status", "--set",
                     "target.mode=random", "--set", f"target.seed={seed}", *extra, "--summary-json", str(summary),
                     cwd=work)
            s = json.loads(summary.read_text()) if summary.is_file() else {}
            log = work / s["run_log"] if s.get("run_log") else None
            ep, cyc, other = _holds(log) if log is not None and log.is_file() else (0, 0, 0)
            rows.append((name, seed, s.get("outcome", f"exit {p.returncode}"), s.get("final_t3_px"), ep, cyc, other,
                         s.get("reason", "")))
            print(f"{name} seed {seed}: {rows[-1][2]}, T3 {rows[-1][3]}, confidence holds {ep} ({cyc} cycles), "
                  f"other holds {other}; {str(rows[-1][7])[:120]}", flush=True)
    print("\n| config | seed | outcome | final T3 [px] | confidence holds (cycles) | other holds |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        t3 = f"{r[3]:.2f}" if isinstance(r[3], (int, float)) else "-"
        print(f"| {'with the tuned settings' if r[0] == 'tuned.yaml' else 'init'} | {r[1]} | {r[2]} | {t3} | "
              f"{r[4]} ({r[5]}) | {r[6]} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
