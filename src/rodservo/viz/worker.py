"""The viewer's own process: Rerun's logging and encoding off the loop's interpreter and CPU.

`rodservo.viz.sink.RerunSink` starts ``python -m rodservo.viz.worker`` and feeds it through
its stdin; this process opens the recording stream (the .rrd file and/or the gRPC connection
to the viewer already started by the parent, `rodservo.viz.stream.start_viewer`), runs the
`CycleLogger` (JPEG and PNG encoding, Rerun's serialisation) at the lowest CPU priority (nice
19), and answers on its stdout, one line each:

* ``ready`` once the stream is open (or ``error <text>``: the parent turns it into one line, exit 2);
* ``note <text>`` when something the user should know happens (the disk holding the .rrd is
  full: the recording stops there, the run goes on);
* ``stats <json>`` at the end (cycles logged, images, errors, the stream's closing note).

Messages (`write_message` / `read_message`): a header (struct ``<II``: the pickle's length and
the number of out-of-band buffers, then one ``<Q`` length per buffer), the pickle (protocol 5)
and its buffers (the camera images, written straight from the arrays). Kinds: ``("open",
options)``, ``("cycle", view)``, ``("event", name, fields)``, ``("note", text, level)``,
``("close", {})``. End of input (the parent died) closes the stream as ``close`` does, so the
.rrd file keeps its footer. Only the parent's own pickles are read: the pipe is private to the
two processes (never a file or a socket).
"""
from __future__ import annotations

import json
import os
import pickle
import struct
import sys
from types import SimpleNamespace

_HEAD = struct.Struct("<II")
_LEN = struct.Struct("<Q")
DISK_FLOOR_BYTES = 4 << 20  # the .rrd's folder with less free space than this: the recording stops (a full disk)
_FLOOR_ENV = "RODSERVO_VIEWER_DISK_FLOOR_BYTES"  # the tests' way to make a disk "full" (no tmpfs needed)


def write_message(fd: int, obj) -> None:
    """One message to the pipe `fd` (blocking; the images go out of band, not copied into the pickle)."""
    bufs: list = []
    meta = pickle.dumps(obj, protocol=5, buffer_callback=bufs.append)
    raws = [b.raw() for b in bufs]
    head = _HEAD.pack(len(meta), len(raws)) + b"".join(_LEN.pack(r.nbytes) for r in raws)
    for part in [head + meta] + raws:
        view = memoryview(part).cast("B")
        while view:
            n = os.write(fd, view)
            view = view[n:]


def _read_exactly(stream, n: int) -> bytes | None:
    data = stream.read(n)
    return data if data is not None and len(data) == n else None


def read_message(stream):
    """The next message from the binary stream, or None at its end."""
    head = _read_exactly(stream, _HEAD.size)
    if head is None:
        return None
    n_meta, n_bufs = _HEAD.unpack(head)
    sizes = []
    for _ in range(n_bufs):
        raw = _read_exactly(stream, _LEN.size)
        if raw is None:
            return None
        sizes.append(_LEN.unpack(raw)[0])
    meta = _read_exactly(stream, n_meta)
    bufs = [_read_exactly(stream, n) for n in sizes]
    if meta is None or any(b is None for b in bufs):
        return None
    return pickle.loads(meta, buffers=[bytearray(b) for b in bufs])


def view_from_message(d: dict):
    """A `CycleView`-like object from the parent's payload (`RerunSink._payload`)."""
    frame = SimpleNamespace(image=d["image"]) if d.get("has_frame") else None
    res = None
    if d.get("has_centerline"):
        res = SimpleNamespace(roi=d.get("roi"), mask=d.get("mask"), markers=d.get("markers"),
                              clutter_boxes=d.get("clutter_boxes"), clutter_pieces=d.get("clutter_pieces"))
    return SimpleNamespace(record=d["record"], frame=frame, centerline=res, target_c=d.get("target_c"),
                           target_s=d.get("target_s"), saturation=d.get("saturation"),
                           axis_names=d.get("axis_names") or [], policy=d.get("policy", ""),
                           status=d.get("status") or {}, clutter_pieces=d.get("clutter_pieces"))


def _say(line: str) -> None:
    try:
        sys.stdout.write(line.replace("\n", " ") + "\n")
        sys.stdout.flush()
    except (OSError, ValueError):
        pass


def _disk_full(path) -> bool:
    try:
        st = os.statvfs(os.path.dirname(os.path.abspath(path)) or ".")
    except OSError:
        return False
    try:
        floor = float(os.environ.get(_FLOOR_ENV, DISK_FLOOR_BYTES))
    except ValueError:
        floor = DISK_FLOOR_BYTES
    return st.f_bavail * st.f_frsize < floor


def main() -> int:
    try:
        os.setpriority(os.PRIO_PROCESS, 0, 19)  # the lowest CPU priority (absolute: whatever the parent's): the loop
        # first
    except OSError:
        pass
    stdin = sys.stdin.buffer
    msg = read_message(stdin)
    if not msg or msg[0] != "open":
        _say("error the viewer process got no stream to open")
        return 2
    opts = msg[1]
    try:
        from rodservo.viz.entities import CycleLogger
        from rodservo.viz.stream import open_recording

        stream = open_recording(opts.get("save"), opts.get("url"), opts.get("name", "run"))
        logger = CycleLogger(stream.rec, **opts.get("logger", {}))
    except Exception as exc:  # noqa: BLE001 - one line for the parent, exit 2 there
        _say(f"error {exc.__class__.__name__}: {exc}")
        return 2
    _say("ready")
    save = opts.get("save")
    logging_on, logged, errors, first_error = True, 0, 0, ""
    while True:
        msg = read_message(stdin)
        if msg is None or msg[0] == "close":
            break
        if not logging_on:
            continue
        try:
            if msg[0] == "cycle":
                logger.cycle(view_from_message(msg[1]))
                logged += 1
                if save and logged % 15 == 0 and _disk_full(save):
                    _say(f"note the disk holding {save} is full: the recording stops at {logger.last_t:.1f} s "
                         f"(the run goes on; the run log has every cycle)")
                    save = None
                    if opts.get("url"):  # the viewer still gets the stream
                        import rerun as rr

                        stream.rec.set_sinks(rr.GrpcSink(opts["url"]))
                    else:
                        logging_on = False
            elif msg[0] == "event":
                logger.event(msg[1], msg[2])
            elif msg[0] == "note":
                logger.note(msg[1], msg[2])
        except Exception as exc:  # noqa: BLE001 - a cycle the viewer cannot show never ends the recording
            errors += 1
            first_error = first_error or f"{exc.__class__.__name__}: {exc}"
    close_note = None
    try:
        if errors:
            logger.note(f"viewer: {errors} cycle(s) could not be logged ({first_error})", "ERROR")
        logger.flush()
    except Exception as exc:  # noqa: BLE001
        errors += 1
        first_error = first_error or f"{exc.__class__.__name__}: {exc}"
    finally:
        close_note = stream.close(float(opts.get("flush_timeout_s", 3.0)))
    _say("stats " + json.dumps({"logged": logged, "images": logger.images, "errors": errors,
                                "first_error": first_error, "close_note": close_note}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
