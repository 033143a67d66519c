"""Autopilot boot stamps onto our flight clock."""

from __future__ import annotations

# fixture tlog advanced its boot clock 0.89 s per wall second. See BootClockMap.
BOOT_CLOCK_MAX_DRIFT = 0.25
# A boot-time offset that jumps up by more than this is an autopilot reboot, not latency.
BOOT_CLOCK_RESET_S = 1.0


class BootClockMap:
    """Maps autopilot boot stamps onto our clock: t_local = stamp + offset.

    Every sample gives offset + latency = recv - stamp, and latency >= 0, so the lowest recent
    sample is the best offset. The estimate follows a falling sample at once and rises by at most
    `max_drift` s per s (an autopilot clock slower than ours, as PX4 SITL in the fixture is); a jump
    up by more than `reset_s` is a reboot and restarts it. The mapped time never exceeds receipt.
    """

    def __init__(self, max_drift: float = BOOT_CLOCK_MAX_DRIFT, reset_s: float = BOOT_CLOCK_RESET_S) -> None:
        self._max_drift = max_drift
        self._reset_s = reset_s
        self._offset: float | None = None
        self._last_recv = 0.0

    def to_local(self, stamp_s: float, recv_t_s: float) -> float:
        sample = recv_t_s - stamp_s
        if self._offset is None or sample - self._offset > self._reset_s + self._max_drift * (recv_t_s - self._last_recv):
            self._offset = sample
        else:
            self._offset = min(self._offset + self._max_drift * max(0.0, recv_t_s - self._last_recv), sample)
        self._last_recv = recv_t_s
        return stamp_s + self._offset

