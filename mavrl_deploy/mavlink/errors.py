"""What the MAVLink link raises: each message says what failed and where."""

from __future__ import annotations

from mavrl_deploy.mavlink.wire import mav_result_name


class MavlinkError(RuntimeError):
    """Base class: something on the MAVLink link failed; the message says what and where."""


class HeartbeatTimeout(MavlinkError):
    """No autopilot heartbeat arrived in time."""


class UnsupportedAutopilot(MavlinkError):
    """The heartbeat names an autopilot we have no dialect for."""


class SigningKeyError(MavlinkError):
    """The MAVLink 2 signing key file is missing, too open, or not 32 bytes."""


class CommandTimeout(MavlinkError):
    """A COMMAND_LONG got no COMMAND_ACK after all retries."""

    def __init__(self, command: str, attempts: int, waited_s: float) -> None:
        super().__init__(f"{command}: no COMMAND_ACK after {attempts} attempt(s) over {waited_s:.1f} s")
        self.command = command
        self.attempts = attempts


class CommandRejected(MavlinkError):
    """The autopilot answered a command with a result other than ACCEPTED."""

    def __init__(self, command: str, result: int, text: str = "") -> None:
        self.command = command
        self.result = result
        self.result_name = mav_result_name(result)
        self.text = text
        why = f" ({text})" if text else ""
        super().__init__(f"{command} rejected by the autopilot: {self.result_name}{why}")

