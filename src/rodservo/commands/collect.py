"""`rodservo collect`: training centerlines from random robot motions (see rodservo.learning.collect)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Literal

from rodservo.commands.common import (
    add_config_arguments,
    device_words,
    integer,
    load_with_overrides,
    number,
    output_folder,
    same_config_command,
    seed,
    shell_words,
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_config_arguments(parser)  # --config, --driver, --camera, --arm-host, --set
    parser.add_argument("--samples", type=integer(1, 100_000_000), default=40000, help="valid samples to collect "
                                                                                       "(default 40000)")
    parser.add_argument("--out", required=True, type=output_folder, help="dataset folder (chunk_*.npz + manifest.json)")
    parser.add_argument("--resume", action="store_true", help="continue an interrupted collection in --out")
    parser.add_argument("--source", choices=["truth", "image"],
                        help="centerline from the simulator's truth or the rendered image (default: truth on the fast "
                             "simulated path, image on the arms)")
    parser.add_argument("--seed", type=seed, default=0, help="random seed (chunk i uses (seed, i))")
    parser.add_argument("--chunk-size", type=integer(1, 1_000_000), default=2000, help="samples per chunk file "
                                                                                       "(default 2000)")
    parser.add_argument("--step-s", type=number(0, 60, low_open=True), default=0.3,
                        help="sim: largest step between samples, in seconds of saturation speed (default 0.3)")
    parser.add_argument("--workers", type=integer(1, 256), default=None,
                        help="sim: parallel worker processes (default: the CPU count, at most 8)")
    parser.add_argument("--via-drivers", action="store_true",
                        help="with driver sim: move through the driver + CommandLimiter loop like real arms (slow)")
    parser.add_argument("--speed", type=number(0, 1, low_open=True), default=1.0, help="arms: fraction of the "
                                                                                       "saturation speed (default 1)")
    parser.add_argument("--record-every", type=integer(1, 10_000), default=3, help="arms: record a sample every this "
                                                                                   "many cycles")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    from rodservo.viz import add_view_arguments

    add_view_arguments(parser)


def run(args) -> int:
    import dataclasses

    from rodservo.errors import InputError
    from rodservo.learning.collect import collect_to_folder, default_workers

    cfg = load_with_overrides(args)
    # simulated arms: the simulator's true centerline by default (fast; --source image renders every sample);
    # real arms see through the camera
    from rodservo.drivers.registry import camera_ground_truth, robot_simulated

    simulator = cfg.robot.driver == "sim" and not args.via_drivers  # the elastica's shapes directly, no loop
    source: Literal["image", "truth"] = args.source or (
        "truth" if simulator or (robot_simulated(cfg) and camera_ground_truth(cfg)) else "image")
    cfg = dataclasses.replace(cfg, perception=dataclasses.replace(cfg.perception, source=source))
    if not 0 < args.speed <= 1:
        raise InputError(f"--speed: {args.speed} is not allowed; expected a fraction in (0, 1]")
    if args.step_s <= 0:
        raise InputError(f"--step-s: {args.step_s} is not allowed; expected > 0")
    if args.record_every < 1:
        raise InputError(f"--record-every: {args.record_every} is not allowed; expected >= 1")
    workers = args.workers if args.workers is not None else default_workers()
    if workers < 1:
        raise InputError(f"--workers: {workers} is not allowed; expected >= 1")
    from rodservo.commands.common import overrun_advice
    from rodservo.drivers.base import StartRefused
    from rodservo.errors import Fault, WriteError
    from rodservo.learning.collect import CollectInterrupted
    from rodservo.viz import collect_logger_from_args

    on_arms = cfg.robot.driver != "sim" or args.via_drivers
    home = f"{same_config_command('home', args)}   (the arms back to start_pose), then " if on_arms else ""
    viewer = collect_logger_from_args(args, cfg)  # every recorded sample with its pose (--view, --view-save)
    try:
        rep = collect_to_folder(cfg, args.out, args.samples, seed=args.seed, source=cfg.perception.source,
                                driver=cfg.robot.driver, chunk_size=args.chunk_size, step_s=args.step_s,
                                resume=args.resume, workers=workers, via_drivers=args.via_drivers, speed=args.speed,
                                record_every=args.record_every, show_progress=not args.no_progress,
                                on_chunk=viewer.samples if viewer else None, collected_with=device_words(args))
    except StartRefused as exc:  # the line ends with the exact command that brings the arms back
        raise exc.with_home_command(same_config_command("home", args)) from None
    except CollectInterrupted as exc:  # Ctrl-C / SIGTERM: the arms are stopped, the samples before it on disk
        then = (f"{_train_command(args, cfg)}   (the DAE, CPU, a few minutes)" if exc.complete else
                f"{_resume_command()}   (continues the collection)")
        print(f"next: {'' if exc.arms_home else home}{then}", file=sys.stderr)
        print(f"rodservo: {exc.line}", file=sys.stderr)
        return 1
    except WriteError as exc:  # a full disk: the chunks before are kept, the temporary files removed
        print(f"next: free some space, then {home}{_resume_command()}   (continues from the last chunk "
              f"on disk)", file=sys.stderr)
        print(f"rodservo: collect: {exc}; the chunks written before it are kept", file=sys.stderr)
        return 1
    except Fault as exc:  # the arms are stopped; what was measured before the stop is on disk
        print(f"next: {home}{_resume_command()}   (continues the collection)", file=sys.stderr)
        advice = overrun_advice(str(exc), cfg, sim_time_option=False)
        if advice:
            print(f"rodservo: {advice}", file=sys.stderr)
        print(f"rodservo: {exc}", file=sys.stderr)  # the reason: the last line
        return exc.exit_code
    finally:
        if viewer is not None:
            viewer.close()
    from rodservo.learning.collect import reasons_text

    reasons = reasons_text(rep.reasons)
    print(f"collected {rep.samples} samples in {rep.chunks_done}/{rep.chunks_total} chunks "
          f"({rep.resumed_chunks} kept from before" + (f", and {rep.continued} samples of a stopped one, continued"
                                                        if rep.continued else "") + f") in {rep.seconds:.1f} s; "
          f"skipped {rep.skipped} invalid frames (this run: {reasons}) → {args.out}")
    if not rep.complete:
        print("collection incomplete: run again with --resume", file=sys.stderr)
        print(f"next: {_resume_command()}", file=sys.stderr)
        return 1
    print(f"next: {_train_command(args, cfg)}   (the DAE, CPU, a few minutes)", file=sys.stderr)
    return 0


def _train_command(args, cfg) -> str:
    """The training of this collection (the model file records its kind and p)."""
    words = ["rodservo", "train", "--data", str(args.out)] + (["--config", str(args.config)] if args.config else [])
    words += ["--p", str(cfg.features.p)] if cfg.features.p != 6 else []
    return shell_words([*words, "--out", f"models/{Path(args.out).name}.pt"])


def _resume_command() -> str:
    """This very command line with --resume (what continues the collection)."""
    from rodservo.streams import shell_word

    argv = [a for a in sys.argv[1:] if a != "--resume"]
    return "rodservo " + " ".join(shell_word(a) for a in argv) + " --resume"
