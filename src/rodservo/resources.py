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

GUARDED = ("torch",)  # the big native libraries a command may import late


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


class _Loader(importlib.abc.Loader):
    """The real loader of a guarded module, its failure under a memory limit made one line."""

    def __init__(self, real, name: str):
        self._real, self._name = real, name

    def create_module(self, spec):
        return self._real.create_module(spec)

    def exec_module(self, module):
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
