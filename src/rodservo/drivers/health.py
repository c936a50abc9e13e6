"""Per-arm health verdicts that latch (shared by the drivers of real and fake controllers).

A driver judges each arm every `read()` (connected, program running, no protective or
emergency stop, state advancing, commands acknowledged, ...) and hands the verdict to a
`HealthLatch`: once an arm was unhealthy it stays unhealthy, with its first reason, until the
driver connects again (`reset()`). A fault that clears by itself (a protective stop released
on the pendant, a network blip) must not let a run carry on as if nothing happened: the loop
has already stopped both arms, and a new `connect()` is the deliberate way back.
"""
from __future__ import annotations


class HealthLatch:
    """First unhealthy reason per arm, kept until `reset()` (see module docstring)."""

    def __init__(self) -> None:
        self._first: dict[str, tuple[str, bool]] = {}

    def judge(self, arm: str, reason: str, connected: bool = True) -> tuple[bool, bool, str]:
        """(connected, healthy, reason) for `arm` given this read's verdict (`reason` '' = fine)."""
        if reason and arm not in self._first:
            self._first[arm] = (reason, connected)
        if arm in self._first:
            first, was_connected = self._first[arm]
            return connected and was_connected, False, first
        return connected, True, ""

    def latched(self, arm: str) -> str:
        """The arm's latched reason ('' while healthy)."""
        return self._first.get(arm, ("", True))[0]

    def reset(self) -> None:
        self._first.clear()
