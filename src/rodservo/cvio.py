"""OpenCV's files through any path: images read and written as bytes, videos through a name OpenCV can take.

OpenCV's Python bindings turn a path into UTF-8 before they open it. A path Python holds with
bytes that are not UTF-8 (a file name in Latin-1; any non-ASCII name when the locale is ``C``
and Python's file system encoding is ASCII: the bytes come back as lone surrogates) cannot
be turned into UTF-8, and the bindings crash the process (SIGSEGV, nothing printed); a name
whose UTF-8 differs from its bytes on disk would open another file. So nothing in rodservo
hands OpenCV a path it cannot take (`tests/test_layering.py` checks that these functions are
the only callers of ``cv2.imread``, ``cv2.imwrite``, ``cv2.VideoWriter`` and ``cv2.VideoCapture``
on a path):

* `read_image` reads the file with Python (any path) and decodes the bytes
  (``cv2.imdecode``); a FIFO, device or socket is refused without blocking, and an image
  above `max_pixels` is refused from its header, before any pixel is decoded;
* `write_image` encodes in memory (``cv2.imencode``) and writes the bytes with Python;
* `open_video_writer` / `open_video_capture` give OpenCV the path itself when it can take it,
  else a name under ``/proc/self/fd`` (Linux): the folder (writer) or the file (capture) is
  opened by Python and OpenCV opens it through the descriptor. A writer whose own file name
  OpenCV cannot take writes to a temporary ASCII name in the same folder, renamed to the
  asked name when it is released (a run killed with -9 leaves it as ``.rodservo-video-PID.ext``).
  Without ``/proc/self/fd`` such a path is refused (`PathError`, one line).
"""
from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np

from rodservo.errors import InputError


class PathError(InputError):
    """A path OpenCV cannot take, or a file that is not a regular file / too large (exit 2)."""


def opencv_can_take(path: str | os.PathLike) -> bool:
    """OpenCV opens exactly this file when given ``str(path)``: the path is valid UTF-8 and its
    UTF-8 bytes are the bytes Python gives the operating system."""
    text = os.fspath(path)
    if isinstance(text, bytes):
        return False
    try:
        return text.encode("utf-8") == os.fsencode(text)
    except UnicodeError:
        return False


def _kind(mode: int) -> str:
    return "a pipe (FIFO)" if stat.S_ISFIFO(mode) else "a socket" if stat.S_ISSOCK(mode) else \
        "a folder" if stat.S_ISDIR(mode) else "a device"


def path_text(path) -> str:
    """A path for a message: its characters where they are text, its other bytes as \\xNN."""
    b = os.fsencode(os.fspath(path))
    return b.decode("utf-8", "backslashreplace")


def read_bytes(path: str | os.PathLike, max_bytes: int | None = None) -> bytes:
    """The bytes of a regular file. A FIFO, device or socket is refused (PathError) without
    blocking (opened non-blocking, checked with fstat); OSError when it cannot be read."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise PathError(f"{path_text(path)}: {_kind(st.st_mode)}, not a file")
        if max_bytes is not None and st.st_size > max_bytes:
            raise PathError(f"{path_text(path)}: {st.st_size / 1e6:.0f} MB, above the {max_bytes / 1e6:.0f} MB an "
                            f"image file may have")
        chunks = []
        while True:
            block = os.read(fd, 1 << 20)
            if not block:
                break
            chunks.append(block)
        return b"".join(chunks)
    finally:
        os.close(fd)


def image_size_of(data: bytes) -> tuple[int, int] | None:
    """(width, height) from an encoded image's header (Pillow; no pixels decoded), None if unknown."""
    import io
    import warnings

    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - Pillow comes with matplotlib
        return None
    bomb = Image.MAX_IMAGE_PIXELS
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # DecompressionBombWarning: the size is all we want
        try:
            Image.MAX_IMAGE_PIXELS = None  # the header only: the size, however large, is what is asked
            with Image.open(io.BytesIO(data)) as im:
                return int(im.size[0]), int(im.size[1])
        except Exception:  # noqa: BLE001 - not an image Pillow knows: OpenCV's decoder says
            return None
        finally:
            Image.MAX_IMAGE_PIXELS = bomb


DEFAULT_MAX_PIXELS = 64_000_000  # 8000 x 8000: a photograph, not a bomb (decoding 20000 x 20000 takes GBs)


def read_image(path: str | os.PathLike, flags: int | None = None, *,
               max_pixels: int | None = DEFAULT_MAX_PIXELS) -> np.ndarray | None:
    """``cv2.imread(path, flags)`` for any path: None when the bytes are not an image OpenCV
    decodes; PathError for a FIFO, device or socket, or an image above `max_pixels` (from its
    header: nothing decoded); OSError when the file cannot be read."""
    import cv2

    data = read_bytes(path)
    if max_pixels is not None:
        size = image_size_of(data)
        if size is not None and size[0] * size[1] > max_pixels:
            raise PathError(f"{path_text(path)}: {size[0]}x{size[1]} px, above the {max_pixels / 1e6:g} Mpx an image "
                            f"may have here")
    if not data:
        return None
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR if flags is None else flags)


def write_image(path: str | os.PathLike, image: np.ndarray, params=()) -> bool:
    """``cv2.imwrite(path, image, params)`` for any path: False when OpenCV cannot encode the
    image for the path's suffix; OSError when the file cannot be written."""
    import cv2

    suffix = Path(os.fspath(path)).suffix or ".png"
    try:
        ok, buf = cv2.imencode(suffix, image, list(params))
    except cv2.error:
        return False
    if not ok:
        return False
    data = buf.tobytes()
    with open(path, "wb") as fh:
        fh.write(data)
    return True


def _proc_fd(fd: int) -> str:
    return f"/proc/self/fd/{fd}"


def _have_proc_fd() -> bool:
    return os.path.isdir("/proc/self/fd")


class VideoWriter:
    """``cv2.VideoWriter`` for any path (see the module docstring); `isOpened`, `write`, `release`."""

    def __init__(self, path: str | os.PathLike, fourcc: int, fps: float, size: tuple[int, int]):
        import cv2

        self.path = Path(os.fspath(path))
        self._dirfd: int | None = None
        self._tmp: str | None = None
        if opencv_can_take(self.path):
            name = str(self.path)
        else:
            if not _have_proc_fd():
                raise PathError(f"{path_text(self.path)}: a name OpenCV cannot take (bytes that are not UTF-8, or a "
                                f"non-ASCII name in the C locale); give an ASCII path")
            self._dirfd = os.open(self.path.parent if str(self.path.parent) else ".",
                                  os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | getattr(os, "O_CLOEXEC", 0))
            base = self.path.name
            if not opencv_can_take(base):
                suffix = self.path.suffix if opencv_can_take(self.path.suffix) else ""
                self._tmp = base = f".rodservo-video-{os.getpid()}{suffix}"
            name = f"{_proc_fd(self._dirfd)}/{base}"
        self._writer = cv2.VideoWriter(name, fourcc, float(fps), size)

    def isOpened(self) -> bool:  # noqa: N802 - OpenCV's name
        return bool(self._writer.isOpened())

    def write(self, image: np.ndarray) -> None:
        self._writer.write(image)

    def release(self) -> None:
        """The file closed (and, written under a temporary name, given its name); OSError when
        the rename fails."""
        self._writer.release()
        dirfd, self._dirfd = self._dirfd, None
        if dirfd is None:
            return
        try:
            if self._tmp is not None:
                tmp, self._tmp = self._tmp, None
                try:
                    os.rename(tmp, self.path.name, src_dir_fd=dirfd, dst_dir_fd=dirfd)
                except FileNotFoundError:  # nothing was written (the writer never opened)
                    pass
        finally:
            os.close(dirfd)


class VideoCapture:
    """``cv2.VideoCapture`` of a video file for any path: the file is opened by Python (a FIFO,
    device or socket refused without blocking) and OpenCV reads it through ``/proc/self/fd``
    when it cannot take the path itself. The capture's methods are OpenCV's."""

    def __init__(self, path: str | os.PathLike):
        import cv2

        self.path = Path(os.fspath(path))
        self._fd: int | None = None
        if opencv_can_take(self.path):
            name = str(self.path)
        else:
            if not _have_proc_fd():
                raise PathError(f"{path_text(self.path)}: a name OpenCV cannot take (bytes that are not UTF-8, or a "
                                f"non-ASCII name in the C locale); give an ASCII path")
            fd = os.open(self.path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
            st = os.fstat(fd)
            if not stat.S_ISREG(st.st_mode):
                os.close(fd)
                raise PathError(f"{path_text(self.path)}: {_kind(st.st_mode)}, not a video file")
            self._fd = fd
            name = _proc_fd(fd)
        self._cap = cv2.VideoCapture(name)

    def release(self) -> None:
        self._cap.release()
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)

    def __getattr__(self, name):  # isOpened, read, grab, get, set: OpenCV's
        return getattr(self._cap, name)


def open_video_writer(path, fourcc: int, fps: float, size: tuple[int, int]) -> VideoWriter:
    return VideoWriter(path, fourcc, fps, size)


def open_video_capture(path) -> VideoCapture:
    return VideoCapture(path)
