"""Clocks: one object passed into every component, so tests and the in-process simulator can run
faster than real time and deterministically. Logic never calls time.time()."""

from __future__ import annotations

import time
from typing import Protocol


class Clock(Protocol):
    """Monotonic seconds. `sleep_until` returns at or after `t_s` on this clock."""

    def now(self) -> float: ...

    def sleep_until(self, t_s: float) -> None: ...


class MonotonicClock:
    """The real clock (time.monotonic)."""

    def now(self) -> float:
        return time.monotonic()

    def sleep_until(self, t_s: float) -> None:
        delay = t_s - time.monotonic()
        if delay > 0:
            time.sleep(delay)


class ManualClock:
    """A virtual clock that only moves when told; sleep_until jumps to the deadline."""

    def __init__(self, start_s: float = 0.0) -> None:
        self._t = float(start_s)

    def now(self) -> float:
        return self._t

    def advance(self, dt_s: float) -> None:
        if dt_s < 0:
            raise ValueError(f"ManualClock.advance: dt_s = {dt_s} must be >= 0")
        self._t += dt_s

    def sleep_until(self, t_s: float) -> None:
        self._t = max(self._t, t_s)
