"""`rodservo init`: write an editable copy of a packaged config into the current folder.

``rodservo init`` writes ``dual_ur5.yaml`` (the lab's two-UR5 config, with its comments) into
the current folder; ``--config sim.yaml`` another packaged one; ``--out PATH`` another name. An
existing file is kept unless ``--force``. Then edit the arms' addresses, boxes and camera, and
follow the printed next step (`rodservo check`).
"""
from __future__ import annotations

import sys
from pathlib import Path


def add_arguments(p) -> None:
    p.add_argument("--config", default="dual_ur5.yaml", metavar="NAME",
                   help="the packaged config to copy (default dual_ur5.yaml; also: sim.yaml)")
    p.add_argument("--out", metavar="PATH", help="where to write it (default: its name, in the current folder)")
    p.add_argument("--force", action="store_true", help="overwrite an existing file")


def run(args) -> int:
    from rodservo.config import PACKAGED_CONFIGS, load_config, packaged_config_names
    from rodservo.errors import InputError

    name = Path(args.config).name
    src = PACKAGED_CONFIGS / (name if name.endswith(".yaml") else f"{name}.yaml")
    if not src.is_file():
        raise InputError(f"--config: {args.config!r} is not a packaged config; packaged: "
                         f"{', '.join(packaged_config_names())}")
    out = Path(args.out) if args.out else Path.cwd() / src.name
    if out.is_dir():
        out = out / src.name
    if out.exists() and not args.force:
        raise InputError(f"{out}: already exists; edit it, or give --force to overwrite it, or --out another name")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(src.read_text(encoding="utf-8"), encoding="utf-8")
    except OSError as exc:
        raise InputError(f"{out}: cannot write ({(exc.strerror or exc.__class__.__name__).lower()})") from None
    shown = out.name if out.parent.resolve() == Path.cwd().resolve() else str(out)
    cfg = load_config(out)  # what was written loads
    from rodservo.drivers.registry import robot_simulated

    if robot_simulated(cfg):  # simulated arms and camera: no hosts to set, nothing to connect to
        print(f"wrote {out} (from the packaged {src.name}); edit the rod, the simulated camera and the target",
              file=sys.stderr)
        print(f"next: rodservo run --config {shown}   (a dry run: simulated arms, camera and rod)", file=sys.stderr)
    else:
        print(f"wrote {out} (from the packaged {src.name}); edit the arms' host, base_pose and workspace, and the "
              f"camera", file=sys.stderr)
        print(f"next: rodservo check --config {shown}   (connects, moves nothing)", file=sys.stderr)
    return 0
