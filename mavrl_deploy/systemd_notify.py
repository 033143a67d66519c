"""sd_notify(3) for the flight daemon: READY, WATCHDOG and STATUS datagrams to $NOTIFY_SOCKET.

Hand-written (twenty lines over the socket module) rather than a dependency: the protocol is one
datagram per message, and the flight loop must never block or raise on it.
"""

from __future__ import annotations

import os
import socket


class SystemdNotifier:
    """Sends notifications when NOTIFY_SOCKET is set; a silent no-op otherwise.

    `watchdog_interval_s` is half of $WATCHDOG_USEC (systemd's advice), or None when the unit
    has no WatchdogSec. Send failures are counted, never raised: a broken notify socket must
    not stop the flight loop (systemd will restart us if the watchdog really starves).
    """

    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        self.address = env.get("NOTIFY_SOCKET") or None
        usec = env.get("WATCHDOG_USEC")
        self.watchdog_interval_s = int(usec) / 2e6 if usec and usec.isdigit() and int(usec) > 0 else None
        self.send_errors = 0
        self._sock: socket.socket | None = None
        if self.address:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, message: str) -> bool:
        if self._sock is None or self.address is None:
            return False
        addr = "\0" + self.address[1:] if self.address.startswith("@") else self.address
        try:
            self._sock.sendto(message.encode("utf-8"), addr)
            return True
        except OSError:
            self.send_errors += 1
            return False

    def ready(self, status: str = "") -> bool:
        return self.notify("READY=1" + (f"\nSTATUS={status}" if status else ""))

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={text}")

    def stopping(self) -> bool:
        return self.notify("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
