"""Which UDP address is the autopilot: a `udpin` link listens to anyone, so it locks to one sender.

pymavlink's udpin keeps every source address it ever heard from and sends each of our messages to all of them:
hundreds of junk senders made every setpoint write hundreds of times slower, and each of them received our
setpoints. `PeerLock` picks the autopilot's address instead: the sender of the first valid HEARTBEAT from the
target system that comes from an autopilot (autopilot field not MAV_AUTOPILOT_INVALID, not a ground station);
where signing is on only signed, verified messages parse at all, so only a key holder can take the lock.
After that, every message from any other address is dropped before it reaches the telemetry (the link counts
it; what pymavlink makes of it, garbage or another system id, is counted as before). If the locked address falls
silent for RELOCK_SILENCE_S (an autopilot that restarted on another port), the next valid heartbeat may move
the lock; that is counted too.
"""

from __future__ import annotations

from mavrl_deploy.mavlink.wire import mavlink

# The locked autopilot silent this long (s on the link's clock): a valid heartbeat from elsewhere may take over.
RELOCK_SILENCE_S = 3.0


class PeerLock:
    """The autopilot's address for a udpin link, from the messages and their senders (see the module docstring)."""

    def __init__(self, target_system: int) -> None:
        self.target_system = int(target_system)
        self.address: tuple[str, int] | None = None
        self.locks = 0                 # times the lock was taken (1, plus moves after a silence)
        self._last_heard_s = -float("inf")

    def accepts(self, msg, addr, now_s: float) -> bool:
        """Whether a parsed message from addr is the autopilot's; the autopilot's heartbeat takes the lock when it
        is free (or its address was silent for RELOCK_SILENCE_S). Anything else from another address is not."""
        if self.address is not None and addr == self.address:
            self._last_heard_s = now_s
            return True
        free = self.address is None or now_s - self._last_heard_s >= RELOCK_SILENCE_S
        if free and self._is_autopilot_heartbeat(msg):
            self.address = addr
            self.locks += 1
            self._last_heard_s = now_s
            return True
        return False

    def _is_autopilot_heartbeat(self, msg) -> bool:
        if msg.get_type() != "HEARTBEAT" or msg.get_srcSystem() != self.target_system:
            return False
        return msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID and msg.type != mavlink.MAV_TYPE_GCS


__all__ = ["PeerLock", "RELOCK_SILENCE_S"]
