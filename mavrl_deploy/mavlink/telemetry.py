"""The typed autopilot state the link hands the flight loop (`Telemetry`, records.py), and the link's counters."""

from __future__ import annotations

from dataclasses import dataclass, field

from mavrl_deploy.records import Telemetry as Telemetry  # the link's record lives in records.py, named here too


@dataclass
class LinkStats:
    """Counters of everything the link received, rejected or failed to send (never reset)."""

    messages: int = 0                   # decoded messages of any origin
    autopilot_messages: int = 0         # from the autopilot (target system/component)
    foreign_system: int = 0             # from an unexpected system id: ignored
    foreign_system_ids: set[int] = field(default_factory=set)
    other_component: int = 0            # our system, another component (camera, GCS bridge): ignored
    bad_data: int = 0                   # pymavlink BAD_DATA records (bad prefix, CRC, length)
    bad_bytes: int = 0
    signature_rejected: int = 0         # unsigned or wrongly signed while signing is on
    unknown_message: int = 0            # a message id this dialect does not know
    invalid_values: int = 0             # autopilot telemetry with NaN/inf fields: ignored
    read_errors: int = 0                # exceptions from the transport (serial unplugged, ...)
    heartbeats: int = 0                 # autopilot heartbeats
    acks_for_others: int = 0            # COMMAND_ACKs addressed to another system/component
    sent: int = 0
    send_errors: int = 0
    nonfinite_setpoints: int = 0        # setpoints refused because a field was NaN/inf
    foreign_address: int = 0            # udpin: datagrams / messages not from the autopilot's address: dropped
    peer_locks: int = 0                 # udpin: times the link locked to an autopilot address (peer_lock.py)
    commands_for_us: int = 0            # COMMAND_LONG / COMMAND_INT addressed to our component (a GCS's DO_REPOSITION)

    def as_dict(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k != "foreign_system_ids"}
        d["foreign_system_ids"] = sorted(self.foreign_system_ids)
        return d
