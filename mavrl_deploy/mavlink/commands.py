"""COMMAND_LONG in flight: resent by `poll()` and resolved from COMMAND_ACK."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from mavrl_deploy.mavlink.errors import CommandRejected, CommandTimeout, MavlinkError
from mavrl_deploy.mavlink.wire import mavlink

# How long a blocking command waits after a rejection for the STATUSTEXT that explains it.
LATE_TEXT_S = 0.1
# A command reported IN_PROGRESS is abandoned after this many command timeouts without news.
IN_PROGRESS_TIMEOUTS = 10
# MAV_CMD_COMPONENT_ARM_DISARM param2 magic that forces arming/disarming (MAVLink common.xml).
FORCE_ARM_MAGIC = 21196.0


@dataclass
class PendingCommand:
    """A COMMAND_LONG in flight; `poll()` resends it and resolves it from COMMAND_ACK."""

    command: int
    label: str                          # e.g. "MAV_CMD_DO_SET_MODE(OFFBOARD)"
    params: tuple[float, ...]
    first_sent_t_s: float
    last_sent_t_s: float
    attempts: int = 1
    result: int | None = None           # MAV_RESULT once answered
    text: str = ""                      # the autopilot's STATUSTEXT explaining a rejection, if any
    timed_out: bool = False

    @property
    def done(self) -> bool:
        return self.timed_out or (self.result is not None and self.result != mavlink.MAV_RESULT_IN_PROGRESS)

    @property
    def accepted(self) -> bool:
        return self.result == mavlink.MAV_RESULT_ACCEPTED

    def error(self) -> MavlinkError | None:
        if self.timed_out:
            return CommandTimeout(self.label, self.attempts, self.last_sent_t_s - self.first_sent_t_s)
        if self.result is not None and self.result not in (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_IN_PROGRESS):
            return CommandRejected(self.label, self.result, self.text)
        return None


def resolve_commands(pending: list[PendingCommand], acks: deque, now: float, timeout_s: float, retries: int,
                     resend: Callable[[PendingCommand, int], None],
                     recent_text: Callable[[float], str]) -> list[PendingCommand]:
    """Match the COMMAND_ACKs received (`acks`, drained) to the commands in flight, resend the unanswered ones
    whose timeout passed (`resend(pending, confirmation)`), time out the hopeless; returns those still open.
    `recent_text(since_t_s)` is the autopilot's STATUSTEXT that explains a rejection."""
    while acks:
        _, ack = acks.popleft()
        # COMMAND_ACK carries no sequence number: several in flight with one command id (a batch of
        # SET_MESSAGE_INTERVAL) are answered in order, so the oldest one takes the ACK.
        for p in pending:
            if p.command == ack.command and not p.done:
                p.result = int(ack.result)
                if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
                    p.last_sent_t_s = now   # the autopilot is working on it: restart the wait
                elif ack.result != mavlink.MAV_RESULT_ACCEPTED:
                    p.text = recent_text(p.first_sent_t_s)
                break
    for p in pending:
        if p.done or now - p.last_sent_t_s < timeout_s:
            continue
        if p.result == mavlink.MAV_RESULT_IN_PROGRESS:
            # Long-running commands report progress; give up only after a long silence.
            if now - p.last_sent_t_s > IN_PROGRESS_TIMEOUTS * timeout_s:
                p.timed_out = True
            continue
        if p.attempts > retries:
            p.timed_out = True
            continue
        # MAVLink command protocol: a resend increments `confirmation`.
        resend(p, p.attempts)
        p.attempts += 1
        p.last_sent_t_s = now
    return [c for c in pending if not c.done]

