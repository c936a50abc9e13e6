"""What is logged where: the entity layout of a run, a collection and the Jacobian experiment.

Plain logging of `CycleView`s, events and arrays into a `rerun.RecordingStream` — no threads
(`RerunSink` runs a `CycleLogger` in its own thread; `rodservo view` runs one directly).
Timeline ``t``: the loop's time (seconds since the loop started, ``CycleRecord.t``).

A run (`CycleLogger`), image coordinates in pixels (u right, v down):

=============================== ======================================================================
``camera/image``                the camera frame, JPEG, at ``image_hz`` (the image the centerline came from)
``camera/mask``                 the image pipeline's rod mask in its ROI, a translucent layer (1-bit PNG)
``camera/roi``                  the ROI box (u0, v0, u1, v1)
``camera/markers``              the two marker points (right, left)
``camera/clutter``              the pieces of the mask off the rod's path that the pipeline ignored: orange boxes
                                (the `MAX_CLUTTER_BOXES` largest), at ``image_hz``; cleared when there are none
``camera/centerline``           c̄, the measured centerline (N points), every cycle; cleared while there is none
``camera/target``               c̄*, the target centerline (when it is known / changes)
``camera/error``                the point-wise error: a segment from each c̄_i to c̄*_i, every cycle
``metrics/t3``                  T3 (mean per-point px) and the convergence threshold
``metrics/e_norm``              ‖e‖ = ‖s* − s‖
``metrics/cond``                cond(Ĵ); ``metrics/jacobian_updates`` the number of Broyden updates so far
``metrics/reconstruction_px``   the feature model's reconstruction error (the out-of-training-data check)
``perception/clutter_pieces``   how many pieces of clutter the image pipeline ignored
(`CenterlineResult.clutter_pieces`)
``features/s{i}``               feature s_i and its target s*_i (one plot each)
``commands/{arm}.{axis}``       the policy's command, what was sent, ± the saturation band
``limits/sat_scale``            the saturation scale the limiter applied (1 = untouched)
``timing/{stage}``              the stage times, the cycle's compute time and the frame age [ms]
``status/phase``                the phase (a state timeline lane); ``status/hold`` the hold reason;
                                ``status/limit`` saturation / workspace / gripper-distance limits acting
``events``                      text log: phases, the target, holds, resumes, faults, the stop
``run/config``                  the run's config (YAML, static); ``run/summary`` its summary, at the end
=============================== ======================================================================

A collection (`CollectLogger`, timeline ``sample``): ``collect/centerline``, ``collect/pose``
(one series per axis), ``collect/image`` (when images are given). The Jacobian experiment
(`JacobianLogger`, timeline ``t`` = seconds of circle motion, and ``step``): ``jacobian/T1``,
``jacobian/T1w``, ``jacobian/T2`` (one series per estimator, j0 and the true J),
``jacobian/J_error`` (‖Ĵ − J‖/‖J‖), ``jacobian/pose`` and ``jacobian/centerline/{measured,reconstructed}``.
"""
from __future__ import annotations

import collections
import math
import struct
import zlib
from typing import TypeGuard

import numpy as np

CENTERLINE = (230, 40, 40)
TARGET = (0, 170, 0)
ERROR = (255, 190, 0)
MARKERS = (255, 0, 255)
ROI = (60, 120, 255)
CLUTTER = (255, 140, 0)  # orange, as in the annotated snapshot (`ImagePipeline.draw`)
MAX_CLUTTER_BOXES = 32  # the largest pieces shown (what the viewer process is sent stays small)
CLUTTER_MIN_AREA_PX = 12  # a piece smaller than this is no box (specks)
MASK_RGB, MASK_ALPHA = (0, 255, 255), 110  # cyan, translucent
SERIES = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
          (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
LEVELS = {"hold": "WARN", "resume": "INFO", "phase": "INFO", "target": "INFO", "exception": "ERROR",
          "fault": "ERROR"}


def _finite(x: object) -> TypeGuard[float | np.floating]:
    return x is not None and isinstance(x, (int, float, np.floating)) and math.isfinite(float(x))


def jpeg(image: np.ndarray, quality: int = 80) -> bytes | None:
    """BGR uint8 image → JPEG bytes (cv2 releases the GIL while it encodes)."""
    import cv2

    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    return buf.tobytes() if ok else None


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def mask_layer_png(mask: np.ndarray, roi, size: tuple[int, int]) -> bytes | None:
    """ROI-sized 0/255 mask → a frame-sized (W, H) PNG layer: translucent cyan on the rod, transparent
    elsewhere. Frame-sized because the viewer wants an image entity's size to stay the same; a 1-bit
    palette PNG with a transparency entry (written here: zlib + numpy) because an RGBA PNG of the
    frame takes ~10 ms to encode and this one ~0.2 ms."""
    u0, v0, u1, v1 = (int(x) for x in roi)
    w, h = int(size[0]), int(size[1])
    on = np.zeros((h, w), bool)
    part = on[v0:v1, u0:u1]
    if part.shape != mask.shape[:2]:
        return None
    part[...] = mask > 0
    rows = np.packbits(on, axis=1)
    raw = np.hstack([np.zeros((h, 1), np.uint8), rows]).tobytes()  # filter byte 0 (none) per row
    return (b"\x89PNG\r\n\x1a\n"
            + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 1, 3, 0, 0, 0))  # 1 bit, palette
            + _png_chunk(b"PLTE", bytes((0, 0, 0) + MASK_RGB))
            + _png_chunk(b"tRNS", bytes((0, MASK_ALPHA)))
            + _png_chunk(b"IDAT", zlib.compress(raw, 1))
            + _png_chunk(b"IEND", b""))


def clutter_boxes(clutter: np.ndarray | None, roi, max_boxes: int = MAX_CLUTTER_BOXES,
                  min_area: int = CLUTTER_MIN_AREA_PX) -> np.ndarray | None:
    """(K, 5) float32 rows (u0, v0, width, height, area) in image pixels of the pieces of an ROI-sized
    clutter mask (`CenterlineResult.clutter`), the `max_boxes` largest of at least `min_area` pixels,
    largest first; None without a mask or an ROI. A few hundred bytes, whatever the mask."""
    if clutter is None or roi is None:
        return None
    import cv2

    m = np.ascontiguousarray(clutter, dtype=np.uint8)
    if m.ndim != 2 or not m.size:
        return None
    n, _, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    st = stats[1:]
    st = st[st[:, cv2.CC_STAT_AREA] >= int(min_area)]
    st = st[np.argsort(-st[:, cv2.CC_STAT_AREA], kind="stable")][:int(max_boxes)]
    out = st[:, :5].astype(np.float32)
    out[:, 0] += float(roi[0])
    out[:, 1] += float(roi[1])
    return out


class ScalarColumns:
    """Scalar rows buffered per entity and sent as columns (`send_columns`): one call per entity
    per flush instead of one `log` per value per cycle. Rows of an entity keep their width."""

    def __init__(self, rec, timeline: str = "t", kind: str = "duration"):
        self.rec = rec
        self.timeline, self.kind = timeline, kind
        self._rows: dict[str, tuple[list, list]] = collections.defaultdict(lambda: ([], []))
        self.styled: set[str] = set()
        self.rows = 0

    def style(self, rr, entity: str, names: list[str], colors=None) -> None:
        """Series names (and colours) of an entity, static, once."""
        if entity in self.styled:
            return
        self.styled.add(entity)
        colors = colors or [SERIES[i % len(SERIES)] for i in range(len(names))]
        self.rec.log(entity, rr.SeriesLines(names=names, colors=colors), static=True)

    def add(self, entity: str, t, values) -> None:
        times, rows = self._rows[entity]
        times.append(t)
        rows.append(values)
        self.rows += 1

    def flush(self, rr) -> None:
        for entity, (times, rows) in self._rows.items():
            if not times:
                continue
            index = rr.TimeColumn(self.timeline, **{self.kind: np.asarray(times)})
            vals = np.asarray(rows, dtype=float)
            self.rec.send_columns(entity, indexes=[index], columns=rr.Scalars.columns(scalars=vals))
        self._rows.clear()
        self.rows = 0


def blueprint(rr, p: int, axis_names: list[str]):
    """The default layout: camera + state lanes + events on the left, the time series on the right."""
    import rerun.blueprint as rrb

    feats = [rrb.TimeSeriesView(origin=f"features/s{i}", name=f"s{i} vs s*{i}") for i in range(p)]
    cmds = [rrb.TimeSeriesView(origin=f"commands/{ax}", name=f"{ax}: command, sent, ±saturation")
            for ax in axis_names]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin="camera", name="camera: mask, ROI, markers, centerline (red), "
                                                       "target (green), error (yellow), clutter (orange)"),
                rrb.StateTimelineView(origin="status", name="phase / hold / limits"),
                rrb.TextLogView(origin="events", name="events"),
                row_shares=[6, 1.6, 2]),
            rrb.Vertical(
                rrb.Horizontal(rrb.TimeSeriesView(origin="metrics/t3", name="T3 [px] and threshold"),
                               rrb.TimeSeriesView(origin="metrics/e_norm", name="‖e‖"),
                               rrb.TimeSeriesView(origin="metrics/cond", name="cond(Ĵ)")),
                rrb.Grid(*feats, name="features", grid_columns=3),
                rrb.Grid(*cmds, name="commands", grid_columns=3),
                rrb.Tabs(rrb.TimeSeriesView(origin="timing", name="stage times [ms]"),
                         rrb.TimeSeriesView(origin="metrics/reconstruction_px", name="reconstruction [px]"),
                         rrb.TimeSeriesView(origin="limits", name="saturation scale"),
                         rrb.TimeSeriesView(origin="metrics/jacobian_updates", name="Jacobian updates"),
                         rrb.TimeSeriesView(origin="perception", name="clutter pieces ignored")),
                row_shares=[1.3, 2, 2, 1.2]),
            column_shares=[5, 6]),
        collapse_panels=True)


class CycleLogger:
    """Logs a run's `CycleView`s and events (entity layout: module docstring). Not thread-safe:
    one thread calls it (the `RerunSink` worker, or `rodservo view`)."""

    def __init__(self, rec, *, image_hz: float = 10.0, t3_threshold: float | None = None,
                 config_text: str | None = None, flush_every: int = 15, jpeg_quality: int = 80,
                 send_blueprint: bool = True, yield_gil=None):
        import rerun as rr

        self.rr = rr
        self.rec = rec
        self.image_period = 1.0 / image_hz if image_hz and image_hz > 0 else None
        self.t3_threshold = t3_threshold
        self.flush_every = max(1, int(flush_every))
        self.jpeg_quality = jpeg_quality
        self.send_blueprint = send_blueprint
        self._yield = yield_gil or (lambda: None)
        self.cols = ScalarColumns(rec)
        self.cycles = 0
        self.images = 0
        self.last_t = 0.0
        self._next_image_t = -math.inf
        self._target_c: np.ndarray | None = None
        self._target_s: np.ndarray | None = None
        self._states: dict[str, str] = {}
        self._shown: set[str] = set()  # 2D entities currently showing something
        self._updates = 0
        self._setup_done = False
        if config_text:
            rec.log("run/config", rr.TextDocument(_utf8(config_text), media_type="text/plain"), static=True)
        # styles once, static: the per-cycle logs carry only the geometry (a third of the cost)
        styles = {
            "camera/image": rr.EncodedImage.from_fields(draw_order=-20),
            "camera/mask": rr.EncodedImage.from_fields(draw_order=-10),
            "camera/roi": rr.Boxes2D.from_fields(colors=[ROI], labels=["ROI"], draw_order=10),
            "camera/error": rr.LineStrips2D.from_fields(colors=[ERROR], radii=[0.5], draw_order=25),
            "camera/target": rr.LineStrips2D.from_fields(colors=[TARGET], radii=[1.5], draw_order=20),
            "camera/centerline": rr.LineStrips2D.from_fields(colors=[CENTERLINE], radii=[1.0], draw_order=30),
            "camera/markers": rr.Points2D.from_fields(colors=[MARKERS], radii=[4.0], labels=["right", "left"],
                                                      draw_order=40),
            "camera/clutter": rr.Boxes2D.from_fields(colors=[CLUTTER], radii=[0.5], draw_order=15),
        }
        for entity, style in styles.items():
            rec.log(entity, style, static=True)

    # -- helpers ----------------------------------------------------------------------------
    def _set_time(self, t: float) -> None:
        self.rec.set_time("t", duration=float(t))

    def _state(self, entity: str, value: str) -> None:
        if self._states.get(entity, "") != value:
            self._states[entity] = value
            self.rec.log(entity, self.rr.StateChange(state=value))

    def _clear(self, entity: str) -> None:
        if entity in self._shown:
            self._shown.discard(entity)
            self.rec.log(entity, self.rr.Clear(recursive=False))

    def _setup(self, view) -> None:
        rr = self.rr
        r = view.record
        q = len(r.cmd) if r.cmd is not None else len(view.axis_names)
        axes = view.axis_names if len(view.axis_names) == q else [f"axis{i}" for i in range(q)]
        p = len(r.s) if r.s is not None else (len(view.target_s) if view.target_s is not None else 0)
        if p == 0:
            return  # wait for the first cycle that shows the feature dimension
        self._setup_done = True
        self.axes, self.p = axes, p
        self.cols.style(rr, "metrics/t3", ["T3", "threshold"] if self.t3_threshold is not None else ["T3"],
                        [CENTERLINE, (120, 120, 120)])
        self.cols.style(rr, "metrics/e_norm", ["‖e‖"])
        self.cols.style(rr, "metrics/cond", ["cond(Ĵ)"])
        self.cols.style(rr, "metrics/jacobian_updates", ["updates"])
        self.cols.style(rr, "metrics/reconstruction_px", ["reconstruction px"])
        self.cols.style(rr, "limits/sat_scale", ["saturation scale"])
        self.cols.style(rr, "perception/clutter_pieces", ["clutter pieces"], [CLUTTER])
        for i in range(p):
            self.cols.style(rr, f"features/s{i}", [f"s{i}", f"s*{i}"], [SERIES[0], TARGET])
        for ax in axes:
            self.cols.style(rr, f"commands/{ax}", ["command", "sent", "+saturation", "−saturation"],
                            [SERIES[0], SERIES[1], (150, 150, 150), (150, 150, 150)])
        if self.send_blueprint:
            self.rec.send_blueprint(blueprint(rr, p, axes), make_active=True, make_default=True)

    def wants_image(self, t: float) -> bool:
        """Whether a cycle at loop time `t` would log its camera image (the image cadence)."""
        return self.image_period is not None and t >= self._next_image_t - 1e-9

    # -- a cycle ------------------------------------------------------------------------------
    def cycle(self, view) -> None:
        rr = self.rr
        r = view.record
        t = float(r.t)
        self.last_t = t
        self._set_time(t)
        if not self._setup_done:
            self._setup(view)
        if view.target_s is not None:
            self._target_s = np.asarray(view.target_s, dtype=float)
        if view.target_c is not None:
            self._log_target(np.asarray(view.target_c, dtype=float))
        self._state("status/phase", r.phase)
        self._state("status/hold", f"hold: {r.hold}"[:100] if r.hold else "")
        limit = ("gripper distance" if r.dist else f"workspace: {', '.join(map(str, r.ws))}" if r.ws else
                 "saturated" if _finite(r.sat_scale) and r.sat_scale < 1.0 - 1e-9 else "")
        self._state("status/limit", limit)
        self._log_shapes(r)
        self._yield()
        period = self.image_period  # (not None when wants_image)
        if period is not None and self.wants_image(t) and (view.frame is not None or view.centerline is not None):
            self._log_camera(view)  # (a cycle without a new frame leaves the layers as they are: the next one)
            self._next_image_t = t + period
        self._add_scalars(view)
        self.cycles += 1
        if self.cycles % self.flush_every == 0:
            self.cols.flush(rr)
            self._yield()

    def _log_target(self, c: np.ndarray) -> None:
        if self._target_c is not None and self._target_c.shape == c.shape and np.array_equal(self._target_c, c):
            return
        self._target_c = c.copy()
        self.rec.log("camera/target", self.rr.LineStrips2D([c]))

    def _log_shapes(self, r) -> None:
        rr = self.rr
        if r.c is None:
            self._clear("camera/centerline")
            self._clear("camera/error")
            return
        c = np.asarray(r.c, dtype=float)
        self.rec.log("camera/centerline", rr.LineStrips2D([c]))
        self._shown.add("camera/centerline")
        tc = self._target_c
        if tc is not None and tc.shape == c.shape:
            self.rec.log("camera/error", rr.LineStrips2D(np.stack([c, tc], axis=1)))
            self._shown.add("camera/error")

    def _log_camera(self, view) -> None:
        """The image, and the image pipeline's mask, ROI and markers, at the image cadence."""
        rr = self.rr
        frame = view.frame
        image = getattr(frame, "image", None)
        if image is not None:
            data = jpeg(image, self.jpeg_quality)
            if data is not None:
                self.rec.log("camera/image", rr.EncodedImage(contents=data, media_type="image/jpeg"))
                self.images += 1
        res = view.centerline
        if res is None:
            for e in ("camera/mask", "camera/roi", "camera/markers", "camera/clutter"):
                self._clear(e)
            return
        boxes = getattr(res, "clutter_boxes", None)
        if boxes is None and getattr(res, "clutter", None) is not None:  # a `CenterlineResult` itself
            boxes = clutter_boxes(res.clutter, res.roi)
        if boxes is not None and len(boxes):
            b = np.asarray(boxes, dtype=float).reshape(-1, 5)
            n = int(getattr(res, "clutter_pieces", 0) or 0)
            label = f"clutter ignored ({n} piece{'s' if n != 1 else ''})"
            self.rec.log("camera/clutter", rr.Boxes2D(mins=b[:, :2], sizes=b[:, 2:4],
                                                      labels=[label] + [""] * (len(b) - 1)))
            self._shown.add("camera/clutter")
        else:
            self._clear("camera/clutter")
        if res.roi is None:
            self._clear("camera/roi")
            self._clear("camera/mask")
        else:
            u0, v0, u1, v1 = (float(x) for x in res.roi)
            self.rec.log("camera/roi", rr.Boxes2D(mins=[[u0, v0]], sizes=[[u1 - u0, v1 - v0]]))
            self._shown.add("camera/roi")
            mask = res.mask
            data = None
            if mask is not None and image is not None:
                data = mask_layer_png(mask, res.roi, (image.shape[1], image.shape[0]))
            if data is not None:
                self.rec.log("camera/mask", rr.EncodedImage(contents=data, media_type="image/png"))
                self._shown.add("camera/mask")
            else:
                self._clear("camera/mask")
        if res.markers is not None:
            self.rec.log("camera/markers", rr.Points2D(np.asarray(res.markers, dtype=float)))
            self._shown.add("camera/markers")
        else:
            self._clear("camera/markers")

    def _add_scalars(self, view) -> None:
        r, cols, t = view.record, self.cols, float(view.record.t)
        if _finite(r.t3):
            cols.add("metrics/t3", t, [r.t3, self.t3_threshold] if self.t3_threshold is not None else [r.t3])
        for entity, v in (("metrics/e_norm", r.e), ("metrics/cond", r.cond), ("metrics/reconstruction_px", r.rec_px),
                          ("limits/sat_scale", r.sat_scale)):
            if _finite(v):
                cols.add(entity, t, [v])
        pieces = getattr(view, "clutter_pieces", None)  # (the viewer process's views carry it every cycle)
        if pieces is None and view.centerline is not None:
            pieces = getattr(view.centerline, "clutter_pieces", None)
        if pieces is not None:
            cols.add("perception/clutter_pieces", t, [float(pieces)])
        self._updates += int(bool(r.upd))
        cols.add("metrics/jacobian_updates", t, [self._updates])
        if not self._setup_done:
            return
        ts = self._target_s
        if r.s is not None and len(r.s) == self.p:
            for i in range(self.p):
                cols.add(f"features/s{i}", t, [r.s[i], ts[i] if ts is not None and len(ts) == self.p else np.nan])
        q = len(self.axes)
        sat = view.saturation if view.saturation is not None and len(view.saturation) == q else np.full(q, np.nan)
        cmd = r.cmd if r.cmd is not None and len(r.cmd) == q else np.full(q, np.nan)
        sent = r.sent if r.sent is not None and len(r.sent) == q else np.full(q, np.nan)
        for i, ax in enumerate(self.axes):
            cols.add(f"commands/{ax}", t, [cmd[i], sent[i], sat[i], -sat[i]])
        if _finite(r.compute):
            cols.add("timing/compute", t, [1000.0 * r.compute])
        for name, v in r.stages.items():
            if _finite(v):
                cols.add(f"timing/{name}", t, [1000.0 * v])
        if _finite(r.frame_age):
            cols.add("timing/frame_age", t, [1000.0 * r.frame_age])

    # -- events -------------------------------------------------------------------------------
    def event(self, name: str, fields: dict) -> None:
        """A run event (`RunLog.event` names: phase, target, hold, resume, stop, exception, ...)."""
        rr = self.rr
        t = fields.get("t")
        # events carry the loop time; one that cannot be (e.g. an absolute clock reading) goes at the last cycle
        t = float(t) if _finite(t) and -1.0 <= float(t) <= self.last_t + 5.0 else self.last_t
        self._set_time(t)
        level = LEVELS.get(name, "INFO")
        if name == "target":
            if fields.get("c") is not None:
                c = np.asarray(fields["c"], dtype=float)
                if c.ndim == 2 and c.shape[1] == 2:
                    self._log_target(c)
            if fields.get("s") is not None:
                self._target_s = np.asarray(fields["s"], dtype=float)
            pose = fields.get("pose")
            text = "target set" + (f" (pose {np.round(np.asarray(pose, dtype=float), 4).tolist()})"
                                   if pose is not None else "")
        elif name == "phase":
            text = f"phase: {fields.get('phase')}"
        elif name == "hold":
            text = f"hold: {fields.get('reason', '')}"
        elif name == "resume":
            held = fields.get("held_s")
            text = "resume" + (f" after {float(held):.2f} s" if _finite(held) else "")
        elif name == "stop":
            outcome = fields.get("outcome", "")
            level = "INFO" if outcome == "converged" else "WARN" if outcome == "time_limit" else "ERROR"
            text = (f"stop: {outcome}: {fields.get('reason', '')} (robots stopped: {fields.get('confirmed')})")
        elif name == "exception":
            text = str(fields.get("traceback", "exception")).strip()
        elif name == "summary":  # the run's summary (as the run log's last line), a document beside the config
            import yaml

            from rodservo.runlog import to_plain

            self.rec.log("run/summary", rr.TextDocument(_utf8(yaml.safe_dump(to_plain(fields), sort_keys=False)),
                                                        media_type="text/plain"), static=True)
            return
        else:
            extra = ", ".join(f"{k}={v}" for k, v in fields.items() if k not in ("t", "wall", "type", "name"))
            text = f"{name}" + (f": {extra}" if extra else "")
        self.rec.log("events", rr.TextLog(_utf8(text[:4000]), level=level))

    def note(self, text: str, level: str = "WARN") -> None:
        self._set_time(self.last_t)
        self.rec.log("events", self.rr.TextLog(_utf8(text), level=level))

    def flush(self) -> None:
        self.cols.flush(self.rr)


class CollectLogger:
    """`rodservo collect`: every recorded sample with its pose, on the timeline ``sample``."""

    def __init__(self, rec, axis_names: list[str], *, image_every: int = 10, jpeg_quality: int = 80,
                 flush_every: int = 64, stream=None):
        import rerun as rr

        self.rr, self.rec = rr, rec
        self.stream = stream  # a `ViewStream` this logger closes in `close()` (None: the caller's)
        self.axis_names = list(axis_names)
        self.image_every = max(0, int(image_every))
        self.jpeg_quality = jpeg_quality
        self.flush_every = max(1, int(flush_every))
        self.cols = ScalarColumns(rec, timeline="sample", kind="sequence")
        self.cols.style(rr, "collect/pose", self.axis_names)
        self._strips: tuple[list, list] = ([], [])
        self.samples_logged = 0

    def sample(self, index: int, c: np.ndarray, r: np.ndarray, image: np.ndarray | None = None) -> None:
        """One sample: centerline (N, 2) px, pose (q,), optionally the camera image it came from."""
        self._strips[0].append(int(index))
        self._strips[1].append(np.asarray(c, dtype=float))
        self.cols.add("collect/pose", int(index), np.asarray(r, dtype=float))
        if image is not None and self.image_every and index % self.image_every == 0:
            data = jpeg(image, self.jpeg_quality)
            if data is not None:
                self.rec.set_time("sample", sequence=int(index))
                self.rec.log("collect/image", self.rr.EncodedImage(contents=data, media_type="image/jpeg"))
        self.samples_logged += 1
        if len(self._strips[0]) >= self.flush_every:
            self.flush()

    def cycle_view(self, index: int, view) -> None:
        """A sample recorded from a loop cycle (`CycleView`: its centerline, pose and frame)."""
        r = view.record
        if r.c is None or r.r is None:
            return
        self.sample(index, r.c, r.r, getattr(view.frame, "image", None))

    def samples(self, first_index: int, centerlines: np.ndarray, poses: np.ndarray) -> None:
        """A chunk of samples (n, N, 2) and (n, q), indices first_index .. first_index + n − 1, as columns."""
        rr = self.rr
        cs = np.asarray(centerlines, dtype=float)
        ps = np.asarray(poses, dtype=float)
        if len(cs) == 0:
            return
        idx = np.arange(first_index, first_index + len(cs))
        self.flush()
        self.rec.send_columns("collect/centerline", indexes=[rr.TimeColumn("sample", sequence=idx)],
                              columns=rr.LineStrips2D.columns(strips=list(cs)).partition([1] * len(cs)))
        self.rec.send_columns("collect/pose", indexes=[rr.TimeColumn("sample", sequence=idx)],
                              columns=rr.Scalars.columns(scalars=ps))
        self.samples_logged += len(cs)

    def flush(self) -> None:
        rr = self.rr
        idx, strips = self._strips
        if idx:
            self.rec.send_columns("collect/centerline", indexes=[rr.TimeColumn("sample", sequence=idx)],
                                  columns=rr.LineStrips2D.columns(strips=strips).partition([1] * len(idx)))
            self._strips = ([], [])
        self.cols.flush(rr)

    def close(self) -> None:
        self.flush()
        if self.stream is not None:
            self.stream.close()


class JacobianLogger:
    """`rodservo experiment jacobian`: T1, T1w, T2 per estimator as they are computed (`step`),
    or a whole `JacobianResult` afterwards (`result`). Timeline ``t``: seconds of circle motion."""

    def __init__(self, rec, names: list[str], flush_every: int = 32, stream=None):
        import rerun as rr

        self.rr, self.rec = rr, rec
        self.stream = stream  # a `ViewStream` this logger closes in `close()` (None: the caller's)
        self.names = list(names)
        self.cols = ScalarColumns(rec)
        self.flush_every = max(1, int(flush_every))
        for m in ("T1", "T1w", "T2"):
            self.cols.style(rr, f"jacobian/{m}", self.names)
        self._steps = 0

    def step(self, t: float, values: dict) -> None:
        """`values`: {estimator name: (T1, T1w, T2)} of one step (all names, in the constructor's order)."""
        rows = [values.get(n, (np.nan, np.nan, np.nan)) for n in self.names]
        for j, m in enumerate(("T1", "T1w", "T2")):
            self.cols.add(f"jacobian/{m}", float(t), [float(row[j]) for row in rows])
        self._steps += 1
        if self._steps % self.flush_every == 0:
            self.cols.flush(self.rr)

    def step_from_tracks(self, tracks: dict) -> None:
        """One step from the experiment's `Track`s (each already holding this step's values)."""
        first = tracks[self.names[0]]
        self.step(first.t[-1], {n: (tr.t1[-1], tr.t1w[-1], tr.t2[-1]) for n, tr in tracks.items() if tr.t})

    def result(self, res) -> None:
        """A whole `JacobianResult`: the T1/T1w/T2 series, ‖Ĵ − J‖/‖J‖, the poses and the sampled centerlines."""
        rr = self.rr
        tracks = res.tracks
        n = min(len(tracks[k].t) for k in self.names)
        if n:
            t = np.asarray(tracks[self.names[0]].t[:n])
            for m, attr in (("T1", "t1"), ("T1w", "t1w"), ("T2", "t2")):
                vals = np.array([getattr(tracks[k], attr)[:n] for k in self.names]).T
                self.rec.send_columns(f"jacobian/{m}", indexes=[rr.TimeColumn("t", duration=t)],
                                      columns=rr.Scalars.columns(scalars=vals))
        jnames = [k for k in self.names if tracks[k].jt]
        if jnames:
            steps = min(len(tracks[k].jt) for k in jnames)
            self.cols.style(rr, "jacobian/J_error", jnames)
            vals = np.array([tracks[k].jerr[:steps] for k in jnames]).T
            jt = tracks[jnames[0]].jt[:steps]
            self.rec.send_columns("jacobian/J_error", indexes=[rr.TimeColumn("t", duration=jt)],
                                  columns=rr.Scalars.columns(scalars=vals))
        if len(res.poses):
            self.rec.send_columns("jacobian/pose", indexes=[rr.TimeColumn("t", duration=np.asarray(res.pose_t))],
                                  columns=rr.Scalars.columns(scalars=np.asarray(res.poses, dtype=float)))
        for t, c, c_rec in res.sample_c:
            self.rec.set_time("t", duration=float(t))
            self.rec.log("jacobian/centerline/measured", rr.LineStrips2D([c], colors=[CENTERLINE]))
            if c_rec is not None:
                self.rec.log("jacobian/centerline/reconstructed", rr.LineStrips2D([c_rec], colors=[TARGET]))

    def flush(self) -> None:
        self.cols.flush(self.rr)

    def close(self) -> None:
        self.flush()
        if self.stream is not None:
            self.stream.close()


def _utf8(text: str) -> str:
    """Text Rerun can take: a file name's bytes that are not UTF-8 (lone surrogates) as \\xNN."""
    return text.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
