"""The path options' argparse types and checks, below every layer that declares options.

Every option that names a file or folder has one of the path types here (`output_file`,
`output_folder`, `input_path`, `output_path`); each carries its `path_role` ("read", "write
file", "write folder", "write"), which `rodservo.cli.guard_args` and the tests
(tests/test_path_matrix.py) read from the parsers: a path keeps the bytes it was given (a name
that is not UTF-8 stays that name), every other text of the command line must be UTF-8. An output
path is checked before any work (`check_output_file`, `check_output_folder`): writable, not a
folder, a device or a pipe. (Re-exported by rodservo.commands.common.)
"""
from __future__ import annotations

import argparse
from pathlib import Path

from rodservo.config.fields import shown


def _why(exc: OSError) -> str:
    return (exc.strerror or exc.__class__.__name__).lower()


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p.parent != p:
        p = p.parent
    return p


def _probe_folder(folder: Path) -> None:
    """OSError unless something can be created in `folder` (or, when it is missing, the missing
    folders can be made under their nearest existing ancestor); leaves nothing behind."""
    import os
    import tempfile

    base = _nearest_existing(folder)
    if not base.is_dir():
        raise NotADirectoryError(20, f"{base} is not a folder")
    if base == folder.absolute():
        fd, name = tempfile.mkstemp(prefix=".rodservo-probe-", dir=base)
        os.close(fd)
        os.unlink(name)
    else:
        os.rmdir(tempfile.mkdtemp(prefix=".rodservo-probe-", dir=base))


def check_output_file(text: str, suffixes: tuple[str, ...] = ()) -> Path:
    """An output file path, checked before any work: not empty, not a folder, not a device or
    pipe (/dev/full, a FIFO), a suffix from `suffixes` when given, and its folder writable (or
    makeable). ValueError with the reason (one line) otherwise."""
    import stat

    if not text or not text.strip():
        raise ValueError("an empty path is not allowed; give a file name")
    path = Path(text)
    if suffixes and path.suffix.lower() not in suffixes:
        raise ValueError(f"{shown(text)} must end in {', '.join(suffixes)}")
    try:
        st = path.stat()
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise ValueError(f"{shown(text)}: cannot write there ({_why(exc)})") from None
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise ValueError(f"{shown(text)}: is a folder; give a file name")
        if not stat.S_ISREG(st.st_mode):
            raise ValueError(f"{shown(text)}: is a device or pipe, not a file; give a file name")
    try:
        _probe_folder(path.parent)
    except OSError as exc:
        raise ValueError(f"{shown(text)}: cannot write there ({_why(exc)})") from None
    return path


def check_output_folder(text: str) -> Path:
    """An output folder, checked before any work: not empty, a folder if it exists, and writable
    (or makeable). ValueError with the reason otherwise."""
    if not text or not text.strip():
        raise ValueError("an empty path is not allowed; give a folder")
    path = Path(text)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{shown(text)}: exists and is not a folder")
    try:
        _probe_folder(path)
    except OSError as exc:
        raise ValueError(f"{shown(text)}: cannot write there ({_why(exc)})") from None
    return path


# Every option that names a file or folder has one of the path types below; each carries its
# `path_role` ("read", "write file", "write folder", "write"), which rodservo.cli.guard_args and
# the tests read from the parsers: a path keeps the bytes it was given (a name that is not UTF-8
# stays that name), every other text of the command line must be UTF-8 (guard_args).

def _role(parse, role: str):
    parse.path_role = role
    return parse


def output_file(*suffixes: str):
    """argparse type: `check_output_file` (the value stays a str)."""
    def parse(text: str) -> str:
        try:
            check_output_file(text, tuple(s.lower() for s in suffixes))
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
        return text

    parse.__name__ = "output file"
    return _role(parse, "write file")


def output_folder(text: str) -> str:
    """argparse type: `check_output_folder` (the value stays a str)."""
    try:
        check_output_folder(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def input_path(text: str) -> str:
    """argparse type: a path to read, not empty (whether it exists is the command's check)."""
    if not text or not text.strip():
        raise argparse.ArgumentTypeError("an empty path is not allowed")
    return text


def output_path(text: str) -> str:
    """argparse type: a file or a folder to write into, not empty (the command decides which)."""
    if not text or not text.strip():
        raise argparse.ArgumentTypeError("an empty path is not allowed")
    return text


_role(output_folder, "write folder")
_role(input_path, "read")
_role(output_path, "write")


def path_role(action: argparse.Action) -> str | None:
    """The path role of an option's type ("read", "write file", "write folder", "write"), None
    for an option that does not name a file or folder."""
    return getattr(action.type, "path_role", None)
