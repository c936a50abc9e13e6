"""`rodservo view RUNLOG`: replay a run log into the Rerun viewer, or into an .rrd file to send on.

``rodservo view runs/<time>/run.jsonl`` opens the viewer (native with a display, the web viewer
on 127.0.0.1 without one) with the whole run to scrub through; ``--save run.rrd`` writes the
same stream to a file instead (headless; ``rerun run.rrd`` opens it on any machine with the
viewer). The camera image comes from the run's ``--record`` video when the header names one
that is still there, or from ``--video``. Needs the viz extra (``pip install -e '.[viz]'``).
"""
from __future__ import annotations

from pathlib import Path


def add_arguments(p):
    from rodservo.commands.common import input_path, integer, number, output_file

    p.add_argument("runlog", metavar="RUNLOG", type=input_path, help="a run log (run.jsonl) or the run's folder")
    p.add_argument("--save", metavar="RRD", type=output_file(".rrd"), help="write an .rrd file instead of opening the "
                                                                           "viewer")
    p.add_argument("--open", dest="viewer", nargs="?", const="auto", choices=["auto", "native", "web"],
                   metavar="native|web", help="open the viewer (also with --save); default without --save")
    p.add_argument("--video", metavar="VIDEO", help="the run's --record video (default: the one its header names)")
    p.add_argument("--no-video", action="store_true", help="do not look for the recorded video")
    p.add_argument("--port", type=integer(1024, 65534), default=9876, help="the viewer's gRPC port on 127.0.0.1 "
                                                                           "(default 9876)")
    p.add_argument("--image-hz", type=number(0, 120), default=10.0,
                   help="video frames per second of loop time put in the stream (default 10)")


def run(args) -> int:
    from rodservo.errors import InputError
    from rodservo.runlog import load_run
    from rodservo.viz import require_rerun
    from rodservo.viz.stream import ViewTarget, open_stream

    require_rerun("view")
    data = load_run(args.runlog)
    video = None
    if args.video:
        video = Path(args.video)
        if not video.is_file():
            raise InputError(f"--video {video}: file not found")
    elif not args.no_video:
        from rodservo.viz.replay import recorded_video

        video = recorded_video(data)
    mode = args.viewer or (None if args.save else "auto")
    target = ViewTarget.checked(mode=mode, save=args.save, port=args.port, image_hz=args.image_hz)
    from rodservo.viz.replay import replay_run

    stream = open_stream(target, name=f"{data.path.parent.name}/{data.path.name}")
    for note in stream.notes:
        print(f"viewer: {note}")
    from rodservo.signals import check_stop, deferred

    try:  # Rerun's calls log and swallow an exception raised inside them: a stop signal is checked between them
        with deferred():
            rep = replay_run(data, stream.rec, video=video, image_hz=target.image_hz,
                             progress=lambda _n: check_stop())
    finally:
        closing = stream.close()
    check_stop()  # a signal during the last cycles or the close: non-zero, the .rrd cut short
    if closing:
        rep.notes.append(closing)
    where = []
    if target.save is not None:
        size = target.save.stat().st_size / 1e6 if target.save.exists() else 0.0
        where.append(f"{target.save} ({size:.1f} MB)")
    if stream.url:
        where.append(stream.page or f"the viewer at {stream.url}")
    print(f"{data.path}: {rep.cycles} cycles, {rep.events} events, "
          + (f"{rep.images} frames from {rep.video}" if rep.video else "no camera images (no recorded video)")
          + f", {data.outcome} → {' and '.join(where)}")
    for note in dict.fromkeys(rep.notes):
        print(f"note: {note}")
    return 0
