"""The process's resource limits where they stop a library from loading: one line that names the limit.

Under ``ulimit -v 1000000`` (RLIMIT_AS, ~1 GB of address space) Python and numpy start, but
torch does not: mapping ``libtorch_cpu.so`` fails ("failed to map segment from shared object").
`install` (rodservo.cli does it first thing) puts a finder in front of ``sys.meta_path`` that
wraps the loader of ``torch``: an import that fails while an address-space or data-size limit
is set becomes `ResourceLimitError` (exit 2, one line naming the limit and how to raise it),
wherever in a command torch is first imported, before anything connects (the commands load
their models before the arms). Without such a limit the import error is left as it is.
"""
from __future__ import annotations

import importlib.abc
import sys

from rodservo.errors import InputError

GUARDED = {"torch": 700}  # the big native libraries a command may import late: the address space they map [MB]


class ResourceLimitError(InputError):
    """A library cannot load under this process's resource limit (exit 2)."""


def limits_set() -> list[str]:
    """The memory limits set on this process, as the shell names them: ['ulimit -v 976 MB', ...]."""
    try:
        import resource
    except ImportError:  # pragma: no cover - not on Windows
        return []
    out = []
    for name, flag in (("RLIMIT_AS", "-v"), ("RLIMIT_DATA", "-d")):
        lim = getattr(resource, name, None)
        if lim is None:
            continue
        soft, _hard = resource.getrlimit(lim)
        if soft != resource.RLIM_INFINITY:
            out.append(f"ulimit {flag} {soft // (1 << 20)} MB ({name})")
    return out


def _headroom(need_mb: int) -> str:
    """'' when the address-space limit leaves `need_mb` MB beside what this process maps now; else
    the limit and the shortfall in words."""
    try:
        import resource
    except ImportError:  # pragma: no cover
        return ""
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    if soft == resource.RLIM_INFINITY:
        return ""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            size_kb = next(int(line.split()[1]) for line in fh if line.startswith("VmSize:"))
    except (OSError, StopIteration, ValueError, IndexError):
        return ""
    left_mb = (soft // 1024 - size_kb) // 1024
    if left_mb >= need_mb:
        return ""
    return (f"ulimit -v {soft // (1 << 20)} MB (RLIMIT_AS): {max(left_mb, 0)} MB of address space left, "
            f"about {need_mb} MB needed")


class _Loader(importlib.abc.Loader):
    """The real loader of a guarded module, its failure under a memory limit made one line."""

    def __init__(self, real, name: str):
        self._real, self._name = real, name

    def create_module(self, spec):
        return self._real.create_module(spec)

    def exec_module(self, module):
        short = _headroom(GUARDED[self._name])
        if short:  # refused before the loader tries: mapping it can abort the process (glibc's TLS) with no word
            raise ResourceLimitError(f"cannot load {self._name} under this process's memory limit ({short}); raise "
                                     f"the limit (e.g. 'ulimit -v unlimited') and run again")
        try:
            self._real.exec_module(module)
        except (ImportError, OSError, MemoryError) as exc:
            limits = limits_set()
            if not limits:
                raise
            first = str(exc).splitlines()[0][:160] if str(exc) else exc.__class__.__name__
            raise ResourceLimitError(f"cannot load {self._name} under this process's memory limit "
                                     f"({', '.join(limits)}): {first}; raise the limit (e.g. 'ulimit -v unlimited', "
                                     f"{self._name} maps about 1.5 GB) and run again") from None
        module.__loader__ = self._real  # loaded: the module sees its own loader from here on
        if getattr(module, "__spec__", None) is not None:
            module.__spec__.loader = self._real

    def __getattr__(self, name):
        return getattr(self._real, name)


class _Finder(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name not in GUARDED:
            return None
        for finder in sys.meta_path:
            if finder is self or not hasattr(finder, "find_spec"):
                continue
            spec = finder.find_spec(name, path, target)
            if spec is not None:
                if spec.loader is not None:
                    spec.loader = _Loader(spec.loader, name)
                return spec
        return None


def install() -> None:
    """Guard the imports of `GUARDED` in this process (idempotent)."""
    if not any(isinstance(f, _Finder) for f in sys.meta_path):
        sys.meta_path.insert(0, _Finder())
