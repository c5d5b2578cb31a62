"""Time behind an object, so that the agent and the worlds run the same code on wall time and on
a test's manual clock."""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    def monotonic(self) -> float:
        """Seconds on a clock that never goes back (deadlines, ages)."""
        ...

    def time(self) -> float:
        """Wall-clock seconds since the epoch (stamps, scheduled switches)."""
        ...


class SystemClock:
    """The machine's clocks."""

    def monotonic(self) -> float:
        return time.monotonic()

    def time(self) -> float:
        return time.time()


class ManualClock:
    """A clock that moves only when told (tests): ``advance(dt)``."""

    def __init__(self, start_s: float = 1000.0, epoch_s: float = 1.7e9):
        self._t, self._epoch = start_s, epoch_s - start_s

    def monotonic(self) -> float:
        return self._t

    def time(self) -> float:
        return self._epoch + self._t

    def advance(self, dt_s: float) -> None:
        if dt_s < 0:
            raise ValueError("a clock never goes back")
        self._t += dt_s
