"""A run log (and the video `--record` made of it) into a Rerun stream: what `rodservo view` does.

Each `CycleRecord` becomes a `CycleView` and goes through the same `CycleLogger` as a live run,
so a replayed .rrd has the live stream's entities and layout. What a run log does not hold is
not shown: the image pipeline's mask, ROI and markers (only the live stream has them) and the
camera image, unless the run was recorded with ``--record VIDEO`` — that video has one frame per
cycle (the camera view with the centerlines drawn in), found through the run log's header
(``argv``) or given with ``--video``. Events are placed on the loop's timeline: phases and the
stop by their ``t``; holds and resumes at the cycles where the hold began and ended (their
``t`` in the log is a clock reading, not the loop time); the target where the phase first
leaves ``record_target``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rodservo.errors import InputError
from rodservo.runlog import RunData
from rodservo.sinks import CycleView


@dataclass
class ReplayReport:
    cycles: int = 0
    images: int = 0
    events: int = 0
    video: Path | None = None
    notes: list[str] = field(default_factory=list)


def recorded_video(run: RunData) -> Path | None:
    """The ``--record`` video named in the run log's header, if it is still where it was written."""
    argv = (run.header or {}).get("argv") or []
    name = None
    for i, a in enumerate(argv):
        if a == "--record" and i + 1 < len(argv):
            name = argv[i + 1]
        elif isinstance(a, str) and a.startswith("--record="):
            name = a.split("=", 1)[1]
    if not name:
        return None
    p = Path(name)
    for cand in (p, run.path.parent / p, run.path.parent / p.name):
        if cand.is_file():
            return cand
    return None


class _Frames:
    """The video's frames in order; `get(i)` decodes frame i, skipping (grab only) those before it."""

    def __init__(self, path: Path):
        import cv2

        self.cap = cv2.VideoCapture(str(path))
        if not self.cap.isOpened():
            raise InputError(f"--video {path}: cannot open the video")
        self.count = int(self.cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.pos = 0

    def get(self, i: int):
        while self.pos < i:
            if not self.cap.grab():
                return None
            self.pos += 1
        ok, img = self.cap.read()
        self.pos += 1
        return img if ok else None

    def close(self) -> None:
        self.cap.release()


def _event_times(run: RunData, target_t: float | None) -> list[tuple[float | None, str, dict]]:
    spans = run.hold_spans()
    holds = [e for e in run.events if e.get("name") == "hold"]
    resumes = [e for e in run.events if e.get("name") == "resume"]
    out = []
    k_hold = k_resume = 0
    for ev in run.events:
        name = str(ev.get("name", "event"))
        fields = {k: v for k, v in ev.items() if k not in ("type", "name")}
        t = fields.get("t") if isinstance(fields.get("t"), (int, float)) else None
        if name == "hold":
            t = spans[k_hold][0] if len(holds) == len(spans) else t
            k_hold += 1
        elif name == "resume":
            t = spans[k_resume][1] if len(resumes) <= len(spans) else t
            k_resume += 1
        elif name == "target":
            t = target_t
        fields["t"] = t
        out.append((t, name, fields))
    return out


def replay_run(run: RunData, rec, *, video: Path | None = None, image_hz: float = 10.0,
               progress=None) -> ReplayReport:
    """Log `run` into the recording stream `rec` (see module docstring)."""
    from rodservo.drivers.base import Frame
    from rodservo.viz.entities import CycleLogger

    rep = ReplayReport(video=video)
    cfg = run.config
    threshold = (cfg.get("convergence") or {}).get("t3_px")
    import yaml

    logger = CycleLogger(rec, image_hz=image_hz if video is not None else 0.0,
                         t3_threshold=float(threshold) if isinstance(threshold, (int, float)) else None,
                         config_text=yaml.safe_dump(cfg, sort_keys=False) if cfg else None)
    q = next((len(c.sent) for c in run.cycles if c.sent is not None), 6)
    sat = run.saturation(q)
    axes = run.axis_names(q)
    target_c = run.target
    target_ev = next((e for e in run.events if e.get("name") == "target"), {})
    target_s = np.asarray(target_ev["s"], dtype=float) if target_ev.get("s") is not None else None
    target_t = next((c.t for c in run.cycles if c.phase not in ("connect", "record_target")), None)
    frames = _Frames(video) if video is not None else None
    if frames is not None and frames.count and frames.count != len(run.cycles):
        rep.notes.append(f"{video}: {frames.count} frames for {len(run.cycles)} cycles; frame i shown at cycle i")
    try:
        for i, rec_ in enumerate(run.cycles):
            has_target = target_t is not None and rec_.t >= target_t
            frame = None
            if frames is not None and logger.wants_image(rec_.t):
                img = frames.get(i)
                if img is not None:
                    frame = Frame(image=img, timestamp=rec_.t, index=i)
            view = CycleView(record=rec_, frame=frame, target_c=target_c if has_target else None,
                             target_s=target_s if has_target else None, saturation=sat, axis_names=axes)
            logger.cycle(view)
            rep.cycles += 1
            if progress is not None and i % 1000 == 999:
                progress(i + 1)
    finally:
        if frames is not None:
            frames.close()
    for _t, name, fields in _event_times(run, target_t):
        logger.event(name, fields)
        rep.events += 1
    if run.summary:
        logger.event("summary", {k: v for k, v in run.summary.items() if k != "type"})
    for note in dict.fromkeys(run.notes):
        logger.note(f"replay: {note}", "INFO")
    logger.flush()
    rep.images = logger.images
    rep.notes += run.notes
    return rep
