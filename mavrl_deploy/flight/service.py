"""systemd READY / WATCHDOG / STATUS from inside the loop's tick, so a stalled loop stops feeding the watchdog and
systemd restarts it."""

from __future__ import annotations

import math
from collections.abc import Callable

from mavrl_deploy.flight.ports import Notifier

# Period of the systemd watchdog when the unit sets none (WATCHDOG_USEC absent) and of STATUS lines.
DEFAULT_WATCHDOG_S = 1.0
STATUS_PERIOD_S = 2.0


class ServiceHeartbeat:
    def __init__(self, notifier: Notifier | None) -> None:
        self.notifier = notifier
        self._ready_sent = False
        self._last_watchdog = -math.inf
        self._last_status = -math.inf

    def tick(self, now: float, status: Callable[[], str]) -> int:
        """READY once, then WATCHDOG and STATUS when due; the number of watchdog pings sent (0 or 1)."""
        n = self.notifier
        if n is None or not n.enabled:
            return 0
        if not self._ready_sent:
            n.ready(status())
            self._ready_sent = True
        pings = 0
        if now - self._last_watchdog >= (n.watchdog_interval_s or DEFAULT_WATCHDOG_S):
            self._last_watchdog = now
            pings = int(n.watchdog())
        if now - self._last_status >= STATUS_PERIOD_S:
            self._last_status = now
            n.status(status())
        return pings

    def phase_changed(self, now: float, text: str) -> None:
        if self.notifier is not None:
            self.notifier.status(text)
            self._last_status = now

    def stopping(self) -> None:
        if self.notifier is not None and self.notifier.enabled:
            self.notifier.stopping()
