"""Where the background work runs: one CPU for it, the loop's thread kept off that CPU (Linux).

On a small PC the loop shares the machine with work that must never delay it: the simulated
camera's rendering process (`drivers.camera_sim_process`) and the viewer (`viz.sink`: its
process and its sender thread). Linux places a woken task near its waker, so work that the loop
wakes would often run on the loop's own CPU: then every frame rendered or encoded there waits for
the loop's cycle, or pushes the loop's data out of that CPU's cache. Measured in
`rodservo bench loop` on 2 cores: stages of 0.2 ms at 4.3 ms p99 with the renderer unpinned.

So the background work is pinned to one CPU, `background_cpu` (the last of those this process may
use, when it may use two or more), and while the loop runs its thread keeps off that CPU when two
or more others remain for it (`keep_off`, `Loop.run`; the CPUs it had come back at the end). On two
CPUs the loop keeps both: confined to one, it shares that one with whatever else runs there
(beside one CPU hog on the 2-vCPU VM, 90 s `rodservo bench loop` runs, pinned / not: compute p99
10.0 / 6.8-8.3 ms, the 0.3 ms send stage 4.3-4.5 / 0.6-0.7 ms at p99, one cycle of 172 ms). With
one CPU nothing is pinned. A process started under `taskset` keeps to its set: only CPUs in it
are used.
"""
from __future__ import annotations

import os


def background_cpu() -> int | None:
    """The CPU for background work: the last of those the calling thread may use, or None when it may
    use only one (or the platform cannot say)."""
    try:
        cpus = sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None
    return cpus[-1] if len(cpus) >= 2 else None


def pin_to_background(pid: int) -> int | None:
    """Keep process or thread `pid` (a native thread id also works: Linux pins that thread only) on
    `background_cpu`; the CPU, or None (not pinned)."""
    cpu = background_cpu()
    if cpu is None:
        return None
    try:
        os.sched_setaffinity(int(pid), {cpu})
    except (AttributeError, OSError, ValueError):
        return None
    return cpu


def current() -> list[int]:
    """The CPUs the calling thread may use, ascending ([] where the platform cannot say)."""
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return []


def keep_off(cpus, min_left: int = 2) -> set[int] | None:
    """Keep the calling thread off `cpus` (an iterable of CPU numbers; None entries are ignored),
    within the CPUs it may use now, when at least `min_left` of those remain. Returns the CPUs it
    had, for `restore`, or None when nothing was changed (nothing given, none of them is the
    thread's, or fewer than `min_left` would remain). The threads it starts afterwards inherit the
    mask; processes started before keep theirs."""
    off = {int(c) for c in (cpus or ()) if c is not None}
    if not off:
        return None
    try:
        mine = os.sched_getaffinity(0)
        rest = mine - off
        if len(rest) < max(1, int(min_left)) or rest == mine:
            return None
        os.sched_setaffinity(0, rest)
        return mine
    except (AttributeError, OSError, ValueError):
        return None


def restore(cpus: set[int] | None) -> None:
    """The calling thread back on `cpus` (`keep_off`'s return; None: nothing to do)."""
    if not cpus:
        return
    try:
        os.sched_setaffinity(0, cpus)
    except (AttributeError, OSError, ValueError):
        pass
