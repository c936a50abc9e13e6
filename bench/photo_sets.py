"""Write labelled photograph sets for `rodservo bench photos` from public datasets' layouts.

    python bench/photo_sets.py FORMAT SRC DST [--no-cut] [--no-whole] [--starts-with PREFIX]
    python bench/photo_sets.py render SRC DST [--textures N] [--per-texture K] [--seed S]

FORMAT: cables (the cables dataset: only its cut cases are written), mbest (mBEST dataset/S1..S3),
ewd (CVF-DLO's DATASETS/EWD). See `rodservo.bench.photo_sets` for what is written (the traced
polylines, one cut case per cable whose ends leave the frame). `render`: frames of the simulated
webcam (the dry run's preset: grippers, their markers, shadows, MJPG) with rods of random colours
and shapes, on the tables of the labelled folder SRC (its cables painted out). Keep DST outside
any repository: the photographs stay under their datasets' licences.

The sets of issue #31 (the data in /work/data):
    python bench/photo_sets.py cables /work/data/sets/cables_paper /work/data/sets/cables_paper_cut
    python bench/photo_sets.py cables /work/data/sets/cables_wood /work/data/sets/cables_wood_cut
    python bench/photo_sets.py mbest /work/data/mbest/S1 /work/data/sets/mbest_s1     (S2, S3 alike)
    python bench/photo_sets.py ewd /work/data/ewd /work/data/sets/ewd_plain --starts-with c1_
    python bench/photo_sets.py ewd /work/data/ewd /work/data/sets/ewd_busy --starts-with c2_
    python bench/photo_sets.py ewd /work/data/ewd /work/data/sets/ewd_industrial --starts-with c3_
    python bench/photo_sets.py render /work/data/sets/cables_paper /work/data/sets/rendered_plain --textures 3 --seed 1
    (cables_wood 3 / seed 2, mbest_s1 3 / seed 3, ewd_plain 6 / seed 4 into rendered_plain;
     ewd_busy 6 / seed 5, ewd_industrial 6 / seed 6 into rendered_busy)
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rodservo.bench.photo_sets import convert, render_set


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("format", choices=("cables", "mbest", "ewd", "render"))
    ap.add_argument("src", type=Path)
    ap.add_argument("dst", type=Path)
    ap.add_argument("--no-cut", action="store_true", help="no cut cases")
    ap.add_argument("--no-whole", action="store_true", help="no whole photographs (only cut cases)")
    ap.add_argument("--starts-with", default="", help="only the photographs whose name starts with this")
    ap.add_argument("--textures", type=int, default=3, help="render: this many tables of SRC (0 = all)")
    ap.add_argument("--per-texture", type=int, default=3, help="render: frames per table")
    ap.add_argument("--seed", type=int, default=0, help="render: the rods' colours, widths and shapes")
    a = ap.parse_args()
    if not a.src.is_dir():
        print(f"photo_sets: {a.src} is not a folder", file=sys.stderr)
        return 2
    if a.format == "render":
        print(f"{a.dst}: {render_set(a.src, a.dst, a.per_texture, a.textures, a.seed, log=lambda s: None)}")
        return 0
    names = None
    if a.starts_with:
        stems = [p.stem for p in a.src.rglob("*") if p.stem.startswith(a.starts_with)]
        names = sorted(set(stems))
    counts = convert(a.format, a.src, a.dst, cut=not a.no_cut, whole=not a.no_whole, names=names,
                     log=lambda s: None)
    print(f"{a.dst}: {counts}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
