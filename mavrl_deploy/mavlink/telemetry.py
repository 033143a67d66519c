"""The typed autopilot state the link hands the flight loop, and the link's counters."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mavrl_deploy import frames
from mavrl_deploy.mavlink.modes import FlightMode, LandedState


@dataclass(frozen=True)
class Telemetry:
    """The autopilot's latest state, world ENU / body FLU, times on our flight clock.

    `pos_t_s` / `att_t_s` are measurement times (autopilot boot stamps mapped onto our clock by
    `BootClockMap`, never later than receipt); NaN until the first sample. Staleness is
    `now - min(pos_t_s, att_t_s)`. Unknown battery values are NaN.
    """

    t_s: float                          # measurement time of the newest kinematic sample
    recv_t_s: float                     # when the message that produced this snapshot arrived
    stamp_boot_s: float                 # autopilot boot time of the newest kinematic sample
    pos_t_s: float                      # measurement time of pos/vel (LOCAL_POSITION_NED)
    att_t_s: float                      # measurement time of attitude/rates (ATTITUDE[_QUATERNION])
    pos_enu_m: np.ndarray               # (3,) local position, origin = the autopilot's EKF origin
    vel_enu_m_s: np.ndarray             # (3,)
    q_enu_flu: np.ndarray               # (4,) w, x, y, z body FLU -> world ENU
    rates_flu_rad_s: np.ndarray         # (3,) body FLU roll, pitch, yaw rate
    armed: bool
    mode: FlightMode
    landed_state: LandedState
    system_status: int                  # MAV_STATE: 3 standby, 4 active, 5 critical (failsafe)
    battery_v: float
    battery_pct: float
    home_valid: bool
    home_enu_m: np.ndarray              # (3,) NaN until HOME_POSITION
    autopilot: str                      # "px4" / "ardupilot" / "unknown"
    reset_counter: int = -1             # ODOMETRY.reset_counter (an EKF reset bumps it); -1 unknown
    pos_boot_s: float = math.nan        # the autopilot's own stamp of the position sample (boot clock)
    att_boot_s: float = math.nan        # ... and of the attitude sample

    @property
    def pos_valid(self) -> bool:
        return math.isfinite(self.pos_t_s)

    @property
    def att_valid(self) -> bool:
        return math.isfinite(self.att_t_s)

    @property
    def yaw_enu_rad(self) -> float:
        return float(frames.yaw_from_quat_enu_flu(self.q_enu_flu))

    def age_s(self, now_s: float) -> float:
        """Seconds since the older of the position and attitude samples (inf before both exist)."""
        oldest = min(self.pos_t_s, self.att_t_s)
        return now_s - oldest if math.isfinite(oldest) else math.inf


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
