"""Clocks: the wall clock, and a virtual clock that only moves when told to.

Everything that measures time in the drivers (staleness, round-trip time, the board watchdog)
asks a clock for ``now_ns()``, so the same code runs in wall-clock time and in lock-step
virtual time (where the simulator's time is the only time).
"""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    def now_ns(self) -> int: ...


class WallClock:
    """``time.monotonic_ns``, with a deadline sleep that can spin the last stretch."""

    __slots__ = ()

    @staticmethod
    def now_ns() -> int:
        return time.monotonic_ns()

    @staticmethod
    def sleep_until(deadline_ns: int, spin_ns: int = 0) -> int:
        """Sleep until ``spin_ns`` before the deadline, spin the rest; returns the lateness (ns)."""
        now = time.monotonic_ns()
        rest = deadline_ns - now - spin_ns
        if rest > 0:
            time.sleep(rest * 1e-9)
        now = time.monotonic_ns()
        while now < deadline_ns:
            now = time.monotonic_ns()
        return now - deadline_ns


class VirtualClock:
    """A clock that advances only when :meth:`advance` or :meth:`set_ns` is called."""

    __slots__ = ("t_ns",)

    def __init__(self, t_ns: int = 0) -> None:
        self.t_ns = int(t_ns)

    def now_ns(self) -> int:
        return self.t_ns

    def advance(self, seconds: float) -> None:
        self.t_ns += round(seconds * 1e9)

    def set_ns(self, t_ns: int) -> None:
        self.t_ns = int(t_ns)

    def sleep_until(self, deadline_ns: int, spin_ns: int = 0) -> int:
        if deadline_ns > self.t_ns:
            self.t_ns = deadline_ns
        return 0


WALL = WallClock()
