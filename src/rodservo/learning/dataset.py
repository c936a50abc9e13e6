"""Chunked centerline datasets on disk (written by `rodservo collect`, read by `rodservo train`).

Layout of a dataset folder::

    data/
      manifest.json        # format, collection settings (meta), finished chunks
      chunk_00000.npz      # one chunk: centerlines (B, N, 2) float32 [px], poses (B, q),
      chunk_00001.npz      # t (B,) [s], plus the chunk's own header (index, seed, N, ...)
      ...

Every chunk is written to a temporary name and renamed into place when complete, so a
crash or a kill (SIGINT, SIGTERM, even SIGKILL) loses at most the chunks being written.
The chunk files are the truth: `scan_chunks` finds every finished chunk whether or not the
manifest was updated after it, so `--resume` never loses a finished chunk.
"""
from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rodservo.errors import InputError

DATASET_FORMAT = "rodservo-dataset/1"
MANIFEST = "manifest.json"
_CHUNK_RE = re.compile(r"^chunk_(\d{5,})\.npz$")


def chunk_name(index: int) -> str:
    return f"chunk_{index:05d}.npz"


def _atomic_write_bytes(path: Path, write) -> None:
    """`rodservo.errors.atomic_write`: a temporary file beside `path`, fsynced, renamed; on a failure
    (a full disk) no temporary file is left and `WriteError` says why in one line."""
    from rodservo.errors import atomic_write

    atomic_write(path, write, what=f"dataset {path.parent}")


def write_chunk(folder: str | Path, index: int, centerlines: np.ndarray, poses: np.ndarray,
                t: np.ndarray, header: dict) -> dict:
    """Write one finished chunk atomically; returns its manifest entry."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    c = np.ascontiguousarray(np.asarray(centerlines, dtype=np.float32))
    header = dict(header, index=int(index), samples=int(len(c)))
    poses_a, t_a = np.asarray(poses, dtype=np.float64), np.asarray(t, dtype=np.float64)
    header_a = np.array(json.dumps(header, sort_keys=True))
    path = folder / chunk_name(index)
    _atomic_write_bytes(path, lambda fh: np.savez(fh, centerlines=c, poses=poses_a, t=t_a, header=header_a))
    return {"file": path.name, "index": int(index), "samples": int(len(c)),
            "skipped": int(header.get("skipped", 0)), "sha256": hashlib.sha256(c.tobytes()).hexdigest()[:16]}


def read_chunk(path: str | Path) -> tuple[dict, dict]:
    """(arrays, header) of one chunk file; a damaged file raises InputError."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in ("centerlines", "poses", "t")}
            header = json.loads(str(z["header"]))
    except Exception as exc:  # noqa: BLE001 - any unreadable chunk is bad input
        raise InputError(f"{path}: damaged dataset chunk ({exc.__class__.__name__})") from None
    return arrays, header


def read_chunk_header(path: str | Path) -> dict:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            return json.loads(str(z["header"]))
    except Exception as exc:  # noqa: BLE001
        raise InputError(f"{path}: damaged dataset chunk ({exc.__class__.__name__})") from None


def scan_chunks(folder: str | Path) -> dict[int, Path]:
    """Finished chunk files in `folder` by index (temporary files are ignored)."""
    folder = Path(folder)
    found = {}
    if folder.is_dir():
        for f in folder.iterdir():
            m = _CHUNK_RE.match(f.name)
            if m and f.is_file():
                found[int(m.group(1))] = f
    return dict(sorted(found.items()))


def remove_temporaries(folder: str | Path) -> int:
    """Delete leftovers of interrupted chunk writes; returns how many."""
    n = 0
    folder = Path(folder)
    if folder.is_dir():
        for pattern in (".chunk_*.tmp-*", f".{MANIFEST}.tmp-*"):
            for f in folder.glob(pattern):
                try:
                    f.unlink(missing_ok=True)
                    n += 1
                except OSError:
                    pass
    return n


def read_manifest(folder: str | Path) -> dict | None:
    path = Path(folder) / MANIFEST
    if not path.is_file():
        return None
    try:
        m = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: unreadable dataset manifest ({exc.__class__.__name__})") from None
    if not isinstance(m, dict) or m.get("format") != DATASET_FORMAT:
        raise InputError(f"{path}: not a rodservo dataset manifest (format {DATASET_FORMAT!r} expected)")
    return m


def write_manifest(folder: str | Path, meta: dict, chunks: list[dict], complete: bool,
                   stats: dict | None = None) -> None:
    folder = Path(folder)
    chunks = sorted(chunks, key=lambda c: c["index"])
    doc = {
        "format": DATASET_FORMAT,
        "meta": meta,
        "samples": int(sum(c["samples"] for c in chunks)),
        "skipped": int(sum(c.get("skipped", 0) for c in chunks)),
        "complete": bool(complete),
        "stats": stats or {},
        "chunks": chunks,
    }
    text = json.dumps(doc, indent=1, sort_keys=False)
    _atomic_write_bytes(folder / MANIFEST, lambda fh: fh.write(text.encode("utf-8")))


@dataclass
class Dataset:
    """A whole dataset in memory."""

    centerlines: np.ndarray  # (M, N, 2) float32 pixels, first point at the right gripper
    poses: np.ndarray  # (M, q) stacked gripper poses (base frames)
    t: np.ndarray  # (M,) seconds
    chunk: np.ndarray  # (M,) chunk index of each sample
    meta: dict  # collection settings (n_points, image_size, camera, source, ...)

    @property
    def n_points(self) -> int:
        return int(self.centerlines.shape[1])

    def __len__(self) -> int:
        return int(len(self.centerlines))


def load_dataset(folder: str | Path, limit: int | None = None) -> Dataset:
    """Read every finished chunk of a dataset folder (in chunk order)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder}: dataset folder not found")
    manifest = read_manifest(folder)
    chunks = scan_chunks(folder)
    if not chunks:
        raise InputError(f"{folder}: no dataset chunks (chunk_*.npz) found; run 'rodservo collect' first")
    cs, ps, ts, ids = [], [], [], []
    meta = dict((manifest or {}).get("meta") or {})
    total = 0
    for idx, path in chunks.items():
        arrays, header = read_chunk(path)
        if not meta:
            meta = {k: v for k, v in header.items() if k not in ("index", "samples", "skipped")}
        n = meta.get("n_points")
        if n is not None and arrays["centerlines"].shape[1:] != (n, 2):
            raise InputError(f"{path}: centerlines of shape {arrays['centerlines'].shape[1:]}, "
                             f"the dataset has N = {n}")
        cs.append(arrays["centerlines"])
        ps.append(arrays["poses"])
        ts.append(arrays["t"])
        ids.append(np.full(len(arrays["t"]), idx, dtype=np.int32))
        total += len(arrays["t"])
        if limit is not None and total >= limit:
            break
    ds = Dataset(np.concatenate(cs), np.concatenate(ps), np.concatenate(ts), np.concatenate(ids), meta)
    if limit is not None:
        ds = Dataset(ds.centerlines[:limit], ds.poses[:limit], ds.t[:limit], ds.chunk[:limit], meta)
    return ds
