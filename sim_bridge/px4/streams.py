"""Telemetry streams: each message id's rate (SET_MESSAGE_INTERVAL) and which are due on a tick (no socket)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass


@dataclass
class Stream:
    msg_id: int
    period_s: float
    default_period_s: float
    next_s: float
    build: Callable[[], object]


class StreamSchedule:
    """The streams on a telemetry grid as fine as the fastest of them (but no finer than one control tick):
    every message due on one grid point shares one state conversion (PX4 too sends in bursts per
    mavlink-thread cycle)."""

    def __init__(self, table: list[tuple[int, float, Callable[[], object]]], tick_s: float) -> None:
        """`table`: (message id, rate Hz, builder); rate 0 = off until SET_MESSAGE_INTERVAL asks for it
        (ArduPilot's default). All streams start together so the slower ones fall on the same ticks as the
        fastest (one state conversion serves them all)."""
        self.streams = [Stream(mid, 1.0 / hz if hz > 0 else math.inf, 1.0 / hz if hz > 0 else math.inf,
                               0.0 if hz > 0 else math.inf, build) for mid, hz, build in table]
        self._tick_s = tick_s
        self._grid_next_s = 0.0
        self._update_grid()

    def find(self, msg_id: int) -> Stream | None:
        for s in self.streams:
            if s.msg_id == msg_id:
                return s
        return None

    def set_interval(self, msg_id: int, interval_us: float, now_s: float) -> bool:
        """SET_MESSAGE_INTERVAL: 0 restores the default, < 0 stops the stream. False for an unknown id."""
        s = self.find(msg_id)
        if s is None:
            return False
        if interval_us == 0:
            s.period_s = s.default_period_s
            if not math.isfinite(s.period_s):   # a stream off by default stays off
                s.next_s = math.inf
                self._update_grid()
                return True
        elif interval_us < 0:
            s.period_s = math.inf
        else:
            s.period_s = max(interval_us * 1e-6, 1.0 / 500.0)
        s.next_s = now_s
        if s.period_s < self._grid_s:   # a finer grid from now on, not from the old grid's next point
            self._grid_next_s = min(self._grid_next_s, now_s)
        self._update_grid()
        return True

    def due(self, t: float) -> list[Stream]:
        """The streams to send at sim time t (each one's next time advanced); empty between grid points."""
        if t + 1e-9 < self._grid_next_s:
            return []
        self._grid_next_s = max(self._grid_next_s + self._grid_s, t + 0.5 * self._grid_s)
        out = []
        for s in self.streams:
            if s.next_s <= t + 1e-9:
                out.append(s)
                s.next_s += s.period_s
                if s.next_s <= t:  # fell behind (a long tick): skip rather than burst
                    s.next_s = t + s.period_s
        return out

    def _update_grid(self) -> None:
        self._grid_s = max(self._tick_s, min(s.period_s for s in self.streams))
