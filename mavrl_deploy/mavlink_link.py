"""The MAVLink edge (pymavlink): heartbeat, autopilot dialects, modes, arming, setpoints, and telemetry in ENU/FLU.

Everything NED/FRD stops here: telemetry is converted through `frames.py` into the typed, frozen
`Telemetry` record (world ENU, body FLU), and setpoints are converted back on the way out.

Contract for the flight loop (one thread owns the link):
- `poll()` never blocks: it sends our heartbeat when due (1-2 Hz, MAV_TYPE_ONBOARD_CONTROLLER),
  drains what the socket holds (at most `MAX_MESSAGES_PER_POLL`, so a flood cannot starve the loop),
  resends unacknowledged commands and returns one `Telemetry` snapshot per message that changed it.
  Call it every tick (>= 50 Hz). It raises nothing: malformed bytes, wrongly signed or unsigned
  messages (when signing is on), messages from other system ids and read errors are counted in
  `stats`.
- `send_attitude_thrust()` / `send_rate_thrust()` / `send_position_target()` stream setpoints; PX4 needs them at >= 2 Hz
  (COM_OF_LOSS_T = 1 s, PX4_BEHAVIOUR.md), ArduPilot within GUID_TIMEOUT (3 s). They never raise and
  never transmit a non-finite number.
- `set_mode()` / `arm()` / `disarm()` block until COMMAND_ACK (calling `on_wait` meanwhile, so the
  caller keeps streaming setpoints) and raise `CommandRejected` / `CommandTimeout` naming the
  command and the result; `send_command()` is the non-blocking form (a `PendingCommand`).

PX4 (OFFBOARD) and ArduPilot (GUIDED / GUIDED_NOGPS) sit behind one interface; the dialect comes
from the autopilot field of the first autopilot heartbeat unless `MavlinkConfig.autopilot` forces it.
"""

from __future__ import annotations

import enum
import math
import os
import stat
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

# MAVLink 2 from the first byte we send: signing needs it and PX4 speaks it. pymavlink picks the
# wire version from this variable when its dialect module is loaded.
os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from mavrl_deploy import frames  # noqa: E402
from mavrl_deploy.clock import Clock  # noqa: E402
from mavrl_deploy.config import MavlinkConfig  # noqa: E402
from mavrl_deploy.mavlink_signing import install_strict_check  # noqa: E402
from mavrl_deploy.records import RateThrustCommand  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # mavutil was imported before us without MAVLINK20
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect(mavutil.current_dialect)

mavlink = mavutil.mavlink

# A flood of messages (or random bytes) must not hold the flight loop inside poll().
MAX_MESSAGES_PER_POLL = 2000
# Streams PX4's companion link sends that Telemetry does not read (HIGHRES_IMU ~45 Hz, PX4_BEHAVIOUR.md; ALTITUDE and
# ATTITUDE_TARGET, 10 Hz from mavrl sim): each costs the loop a full pymavlink decode. Not GLOBAL_POSITION_INT or VFR_HUD, which a
# ground station sharing a router's endpoint would miss on its map and HUD.
UNREAD_STREAMS = (mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, mavlink.MAVLINK_MSG_ID_ALTITUDE,
                  mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET)
# Snapshots held for the caller while a blocking call polls (about 2 s of PX4's streams).
MAX_CARRIED_SNAPSHOTS = 500
# The autopilot's clock may run slower than ours by at most this much (s per s): PX4 SITL in the
# fixture tlog advanced its boot clock 0.89 s per wall second. See BootClockMap.
BOOT_CLOCK_MAX_DRIFT = 0.25
# A boot-time offset that jumps up by more than this is an autopilot reboot, not latency.
BOOT_CLOCK_RESET_S = 1.0
# Keep the last STATUSTEXTs to explain a rejected command (ArduPilot sends them to every link;
# PX4 only to links that heard a GCS heartbeat, PX4_BEHAVIOUR.md).
STATUSTEXT_KEEP = 16
# How long a blocking command waits after a rejection for the STATUSTEXT that explains it.
LATE_TEXT_S = 0.1
# A command reported IN_PROGRESS is abandoned after this many command timeouts without news.
IN_PROGRESS_TIMEOUTS = 10
# MAV_CMD_COMPONENT_ARM_DISARM param2 magic that forces arming/disarming (MAVLink common.xml).
FORCE_ARM_MAGIC = 21196.0


# --- errors ---------------------------------------------------------------------------------------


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


def mav_result_name(result: int) -> str:
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT({result})"


def mav_cmd_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"MAV_CMD({command})"


# --- flight modes ---------------------------------------------------------------------------------

# PX4 custom_mode packs main mode in bits 16-23 and sub mode in bits 24-31 (px4_custom_mode.h;
# PX4_BEHAVIOUR.md). Names as PX4 and QGroundControl print them.
PX4_MAIN_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED",
                  8: "RATTITUDE", 9: "SIMPLE", 10: "TERMINATION"}
PX4_AUTO_SUB_MODES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND", 8: "FOLLOW_TARGET",
                      9: "PRECLAND", 10: "VTOL_TAKEOFF"}
PX4_POSCTL_SUB_MODES = {1: "ORBIT", 2: "SLOW"}
PX4_MODE_BY_NAME: dict[str, tuple[int, int]] = {name: (main, 0) for main, name in PX4_MAIN_MODES.items() if main != 4}
PX4_MODE_BY_NAME.update({f"AUTO.{name}": (4, sub) for sub, name in PX4_AUTO_SUB_MODES.items()})
PX4_MODE_BY_NAME.update({f"POSCTL.{name}": (3, sub) for sub, name in PX4_POSCTL_SUB_MODES.items()})
# ArduCopter custom_mode numbers (pymavlink's table, from ArduCopter's Mode::Number).
ARDUCOPTER_MODES: dict[int, str] = dict(mavutil.mode_mapping_acm)
ARDUCOPTER_MODE_BY_NAME = {name: number for number, name in ARDUCOPTER_MODES.items()}

COMPANION_MODES = ("OFFBOARD", "GUIDED", "GUIDED_NOGPS")
LAND_MODES = ("AUTO.LAND", "AUTO.PRECLAND", "LAND")


@dataclass(frozen=True)
class FlightMode:
    """An autopilot flight mode decoded from HEARTBEAT.custom_mode, the same record for every dialect."""

    autopilot: str      # "px4", "ardupilot" or "unknown"
    name: str           # "OFFBOARD", "AUTO.LOITER", "POSCTL", "GUIDED", ... or "UNKNOWN(...)"
    custom_mode: int    # the raw HEARTBEAT.custom_mode
    main: int = 0       # PX4 main mode; ArduPilot: the mode number
    sub: int = 0        # PX4 sub mode; ArduPilot: 0

    @property
    def is_companion(self) -> bool:
        """The mode in which the autopilot follows our setpoints (PX4 OFFBOARD, ArduPilot GUIDED*)."""
        return self.name in COMPANION_MODES

    @property
    def is_land(self) -> bool:
        return self.name in LAND_MODES

    def __str__(self) -> str:
        return self.name


UNKNOWN_MODE = FlightMode("unknown", "UNKNOWN", 0)


def decode_mode(autopilot: str, custom_mode: int) -> FlightMode:
    """HEARTBEAT.custom_mode -> FlightMode for a dialect ("px4" or "ardupilot")."""
    custom_mode = int(custom_mode)
    if autopilot == "px4":
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        base = PX4_MAIN_MODES.get(main)
        if base is None:
            name = f"UNKNOWN({main},{sub})"
        elif main == 4:
            name = f"AUTO.{PX4_AUTO_SUB_MODES.get(sub, f'UNKNOWN{sub}')}"
        elif main == 3 and sub in PX4_POSCTL_SUB_MODES:
            name = f"POSCTL.{PX4_POSCTL_SUB_MODES[sub]}"
        else:
            name = base
        return FlightMode("px4", name, custom_mode, main, sub)
    if autopilot == "ardupilot":
        return FlightMode("ardupilot", ARDUCOPTER_MODES.get(custom_mode, f"UNKNOWN({custom_mode})"), custom_mode,
                          custom_mode, 0)
    return FlightMode("unknown", f"UNKNOWN({custom_mode})", custom_mode)


class LandedState(enum.IntEnum):
    """EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE)."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


def _landed(value: int) -> LandedState:
    try:
        return LandedState(int(value))
    except ValueError:
        return LandedState.UNDEFINED


# --- telemetry ------------------------------------------------------------------------------------

_NAN3 = np.full(3, np.nan)
_NAN3.flags.writeable = False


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

    def as_dict(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k != "foreign_system_ids"}
        d["foreign_system_ids"] = sorted(self.foreign_system_ids)
        return d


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


def _finite_or_nan(value: float) -> float:
    value = float(value)
    return value if math.isfinite(value) else math.nan


class TelemetryParser:
    """Turns autopilot messages into `Telemetry`; the same code serves the live link and tlog replay.

    `handle(msg, recv_t_s)` returns True when the message changed the telemetry. Messages from other
    systems, other components, BAD_DATA and unknown ids are counted in `stats` and ignored.
    """

    def __init__(self, target_system: int = 1, target_component: int = 1, autopilot: str = "auto",
                 stats: LinkStats | None = None) -> None:
        self.target_system = target_system
        self.target_component = target_component          # 0 = accept the first autopilot component
        self.forced_autopilot = None if autopilot == "auto" else autopilot
        self.stats = stats if stats is not None else LinkStats()
        self.autopilot = self.forced_autopilot or "unknown"
        self.autopilot_component: int | None = target_component or None
        self.vehicle_type: int | None = None
        self.heartbeat_t_s = math.nan
        self.statustexts: deque[tuple[float, int, str]] = deque(maxlen=STATUSTEXT_KEEP)
        self.acks: deque = deque(maxlen=64)             # COMMAND_ACKs addressed to us, for the link
        self._boot = BootClockMap()
        self._last_text_id = -1
        self._have_quaternion = False
        self._t = math.nan
        self._recv = math.nan
        self._stamp = math.nan
        self._pos_t = math.nan
        self._att_t = math.nan
        self._pos_boot = math.nan
        self._att_boot = math.nan
        self._pos = _NAN3
        self._vel = _NAN3
        self._q = _frozen(np.array([1.0, 0.0, 0.0, 0.0]))
        self._rates = _NAN3
        self._armed = False
        self._mode = UNKNOWN_MODE
        self._base_mode = 0
        self._landed = LandedState.UNDEFINED
        self._system_status = 0
        self._battery_v = math.nan
        self._battery_pct = math.nan
        self._home = _NAN3
        self._reset_counter = -1
        self._our_ids: tuple[int, int] | None = None

    def set_our_ids(self, system: int, component: int) -> None:
        """Our own ids: only COMMAND_ACKs addressed to them (or broadcast) are kept."""
        self._our_ids = (system, component)

    @property
    def have_heartbeat(self) -> bool:
        return math.isfinite(self.heartbeat_t_s)

    def snapshot(self) -> Telemetry:
        return Telemetry(
            t_s=self._t, recv_t_s=self._recv, stamp_boot_s=self._stamp, pos_t_s=self._pos_t, att_t_s=self._att_t,
            pos_enu_m=self._pos, vel_enu_m_s=self._vel, q_enu_flu=self._q, rates_flu_rad_s=self._rates,
            armed=self._armed, mode=self._mode, landed_state=self._landed, system_status=self._system_status,
            battery_v=self._battery_v, battery_pct=self._battery_pct, home_valid=bool(np.all(np.isfinite(self._home))),
            home_enu_m=self._home, autopilot=self.autopilot, reset_counter=self._reset_counter,
            pos_boot_s=self._pos_boot, att_boot_s=self._att_boot)

    def handle(self, msg, recv_t_s: float) -> bool:
        st = self.stats
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            st.bad_data += 1
            st.bad_bytes += len(getattr(msg, "data", b"") or b"")
            if "signature" in str(getattr(msg, "reason", "")).lower():
                st.signature_rejected += 1
            return False
        if mtype.startswith("UNKNOWN"):
            st.unknown_message += 1
            return False
        st.messages += 1
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        if src_sys != self.target_system:
            st.foreign_system += 1
            if len(st.foreign_system_ids) < 256:
                st.foreign_system_ids.add(src_sys)
            return False
        if mtype == "HEARTBEAT" and self.autopilot_component is None:
            if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:   # a camera, gimbal or companion on our system
                st.other_component += 1
                return False
            self.autopilot_component = src_comp
        if src_comp != self.autopilot_component:
            st.other_component += 1
            return False
        st.autopilot_messages += 1
        handler = _HANDLERS.get(mtype)
        return handler(self, msg, recv_t_s) if handler is not None else False

    # -- one method per message type ---------------------------------------------------------------

    def _kinematic_time(self, stamp_s: float, recv_t_s: float) -> float:
        t = self._boot.to_local(stamp_s, recv_t_s)
        self._t, self._recv, self._stamp = t, recv_t_s, stamp_s
        return t

    def _on_heartbeat(self, msg, recv_t_s: float) -> bool:
        if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
            return False
        self.stats.heartbeats += 1
        self.heartbeat_t_s = recv_t_s
        self.vehicle_type = msg.type
        if self.forced_autopilot is None:
            self.autopilot = {mavlink.MAV_AUTOPILOT_PX4: "px4",
                              mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot"}.get(msg.autopilot, "unknown")
        self._base_mode = msg.base_mode
        self._armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        self._mode = decode_mode(self.autopilot, msg.custom_mode)
        self._system_status = int(msg.system_status)
        self._recv = recv_t_s
        return True

    def _on_local_position(self, msg, recv_t_s: float) -> bool:
        pos_ned = np.array([msg.x, msg.y, msg.z], dtype=float)
        vel_ned = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
        if not (np.all(np.isfinite(pos_ned)) and np.all(np.isfinite(vel_ned))):
            self.stats.invalid_values += 1
            return False
        self._pos_boot = msg.time_boot_ms * 1e-3
        self._pos_t = self._kinematic_time(self._pos_boot, recv_t_s)
        self._pos = _frozen(frames.ned_to_enu(pos_ned))
        self._vel = _frozen(frames.ned_to_enu(vel_ned))
        return True

    def _set_attitude(self, q_ned_frd: np.ndarray, rates_frd: np.ndarray, time_boot_ms: int, recv_t_s: float) -> bool:
        if not (np.all(np.isfinite(q_ned_frd)) and np.all(np.isfinite(rates_frd))) or np.linalg.norm(q_ned_frd) < 1e-6:
            self.stats.invalid_values += 1
            return False
        self._att_boot = time_boot_ms * 1e-3
        self._att_t = self._kinematic_time(self._att_boot, recv_t_s)
        self._q = _frozen(frames.quat_frd_ned_to_flu_enu(q_ned_frd))
        self._rates = _frozen(frames.rates_frd_to_flu(rates_frd))
        return True

    def _on_attitude_quaternion(self, msg, recv_t_s: float) -> bool:
        changed = self._set_attitude(np.array([msg.q1, msg.q2, msg.q3, msg.q4], dtype=float),
                                     np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=float),
                                     msg.time_boot_ms, recv_t_s)
        self._have_quaternion = self._have_quaternion or changed
        return changed

    def _on_attitude(self, msg, recv_t_s: float) -> bool:
        if self._have_quaternion:       # PX4 sends both; ATTITUDE_QUATERNION is the exact one
            return False
        angles = np.array([msg.roll, msg.pitch, msg.yaw], dtype=float)
        q_ned_frd = frames.quat_from_euler_zyx(*angles) if np.all(np.isfinite(angles)) else np.full(4, np.nan)
        return self._set_attitude(q_ned_frd, np.array([msg.rollspeed, msg.pitchspeed, msg.yawspeed], dtype=float),
                                  msg.time_boot_ms, recv_t_s)

    def _on_odometry(self, msg, recv_t_s: float) -> bool:
        # Only the reset counter: position and velocity come from LOCAL_POSITION_NED (both dialects
        # send it), and PX4's ODOMETRY velocity frame depends on frame_id (PX4_BEHAVIOUR.md).
        counter = int(getattr(msg, "reset_counter", -1))
        if counter == self._reset_counter:
            return False
        self._reset_counter = counter
        return True

    def _on_sys_status(self, msg, recv_t_s: float) -> bool:
        volts = math.nan if msg.voltage_battery in (0xFFFF, 0) else msg.voltage_battery * 1e-3
        pct = math.nan if msg.battery_remaining < 0 else float(msg.battery_remaining)
        changed = not (_same(volts, self._battery_v) and _same(pct, self._battery_pct))
        self._battery_v, self._battery_pct = volts, pct
        return changed

    def _on_extended_sys_state(self, msg, recv_t_s: float) -> bool:
        landed = _landed(msg.landed_state)
        changed = landed != self._landed
        self._landed = landed
        return changed

    def _on_home_position(self, msg, recv_t_s: float) -> bool:
        home = np.array([msg.x, msg.y, msg.z], dtype=float)
        if not np.all(np.isfinite(home)):
            return False
        home = frames.ned_to_enu(home)
        changed = not np.array_equal(home, self._home)
        self._home = _frozen(home)
        return changed

    def _on_command_ack(self, msg, recv_t_s: float) -> bool:
        if self._our_ids is not None:
            tsys, tcomp = getattr(msg, "target_system", 0), getattr(msg, "target_component", 0)
            if tsys not in (0, self._our_ids[0]) or tcomp not in (0, self._our_ids[1]):
                self.stats.acks_for_others += 1
                return False
        self.acks.append((recv_t_s, msg))
        return False

    def _on_statustext(self, msg, recv_t_s: float) -> bool:
        raw = msg.text if isinstance(msg.text, str) else bytes(msg.text).decode("utf-8", "replace")
        raw = raw.rstrip("\x00")
        # MAVLink 2 chunked STATUSTEXT: a text longer than 50 chars comes in chunks that share an id
        # (PX4 uses id 0 too, see the fixture) numbered by chunk_seq; a continuation joins the entry.
        msg_id = int(getattr(msg, "id", 0) or 0)
        chunk_seq = int(getattr(msg, "chunk_seq", 0) or 0)
        if chunk_seq > 0 and self._last_text_id == msg_id and self.statustexts:
            t, severity, prev = self.statustexts.pop()
            self.statustexts.append((t, severity, prev + raw))
        else:
            self.statustexts.append((recv_t_s, int(msg.severity), raw))
        self._last_text_id = msg_id
        return False


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or a == b


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=float)
    a.flags.writeable = False
    return a


_HANDLERS: dict[str, Callable] = {
    "HEARTBEAT": TelemetryParser._on_heartbeat,
    "LOCAL_POSITION_NED": TelemetryParser._on_local_position,
    "ATTITUDE_QUATERNION": TelemetryParser._on_attitude_quaternion,
    "ATTITUDE": TelemetryParser._on_attitude,
    "ODOMETRY": TelemetryParser._on_odometry,
    "SYS_STATUS": TelemetryParser._on_sys_status,
    "EXTENDED_SYS_STATE": TelemetryParser._on_extended_sys_state,
    "HOME_POSITION": TelemetryParser._on_home_position,
    "COMMAND_ACK": TelemetryParser._on_command_ack,
    "STATUSTEXT": TelemetryParser._on_statustext,
}


def replay_tlog(path: str | Path, target_system: int = 1, target_component: int = 1,
                autopilot: str = "auto") -> Iterator[tuple[str, Telemetry | None, TelemetryParser]]:
    """Feed a tlog (pymavlink's own reader) through `TelemetryParser`, with the tlog's receive
    stamps as our clock. Yields (message type, snapshot if the message changed it, parser)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such tlog")
    conn = mavutil.mavlink_connection(str(path), robust_parsing=True)
    parser = TelemetryParser(target_system, target_component, autopilot)
    try:
        while True:
            msg = conn.recv_msg()
            if msg is None:
                break
            changed = parser.handle(msg, float(getattr(msg, "_timestamp", 0.0)))
            yield msg.get_type(), (parser.snapshot() if changed else None), parser
    finally:
        conn.close()


# --- dialects -------------------------------------------------------------------------------------


class Px4Dialect:
    """PX4: OFFBOARD, DO_SET_MODE(1, main, sub), thrust is normalised thrust 0..1 (PX4_BEHAVIOUR.md)."""

    name = "px4"
    companion_mode = "OFFBOARD"
    hold_mode = "AUTO.LOITER"
    land_mode = "AUTO.LAND"

    def mode_params(self, mode_name: str) -> tuple[float, float, float]:
        if mode_name not in PX4_MODE_BY_NAME:
            raise ValueError(f"PX4 has no mode {mode_name!r}; expected one of {', '.join(sorted(PX4_MODE_BY_NAME))}")
        main, sub = PX4_MODE_BY_NAME[mode_name]
        return float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub)

    def thrust_field(self, thrust_norm: float, climb_rate_m_s: float | None) -> float:
        return float(min(max(thrust_norm, 0.0), 1.0))


class ArduPilotDialect:
    """ArduCopter: GUIDED or GUIDED_NOGPS, DO_SET_MODE(1, number). SET_ATTITUDE_TARGET.thrust is a
    climb rate (0.5 = hold, 1 = WPNAV_SPEED_UP up, 0 = WPNAV_SPEED_DN down) unless GUID_OPTIONS bit 3
    makes it thrust (DESIGN.md §5; ArduCopter mode_guided)."""

    name = "ardupilot"
    hold_mode = "BRAKE"
    land_mode = "LAND"

    def __init__(self, cfg: MavlinkConfig) -> None:
        self.companion_mode = cfg.ardupilot_mode
        self.thrust_is_thrust = cfg.ardupilot_thrust == "thrust"
        self.speed_up_m_s = cfg.ardupilot_speed_up_m_s
        self.speed_down_m_s = cfg.ardupilot_speed_down_m_s

    def mode_params(self, mode_name: str) -> tuple[float, float, float]:
        if mode_name not in ARDUCOPTER_MODE_BY_NAME:
            raise ValueError(f"ArduCopter has no mode {mode_name!r}; expected one of "
                             f"{', '.join(sorted(ARDUCOPTER_MODE_BY_NAME))}")
        return float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(ARDUCOPTER_MODE_BY_NAME[mode_name]), 0.0

    def thrust_field(self, thrust_norm: float, climb_rate_m_s: float | None) -> float:
        if self.thrust_is_thrust:
            return float(min(max(thrust_norm, 0.0), 1.0))
        return climb_rate_to_thrust_field(climb_rate_m_s, self.speed_up_m_s, self.speed_down_m_s)


def climb_rate_to_thrust_field(climb_rate_m_s: float | None, speed_up_m_s: float, speed_down_m_s: float) -> float:
    """ArduCopter's climb-rate reading of SET_ATTITUDE_TARGET.thrust, inverted: 0.5 holds altitude,
    0.5..1 climbs at up to speed_up, 0..0.5 descends at up to speed_down. None holds altitude."""
    if climb_rate_m_s is None or not math.isfinite(climb_rate_m_s):
        return 0.5
    if climb_rate_m_s >= 0.0:
        return float(min(0.5 + 0.5 * climb_rate_m_s / speed_up_m_s, 1.0))
    return float(max(0.5 + 0.5 * climb_rate_m_s / speed_down_m_s, 0.0))


def make_dialect(autopilot: str, cfg: MavlinkConfig) -> Px4Dialect | ArduPilotDialect:
    if autopilot == "px4":
        return Px4Dialect()
    if autopilot == "ardupilot":
        return ArduPilotDialect(cfg)
    raise UnsupportedAutopilot(f"{cfg.url}: the heartbeat names autopilot {autopilot!r}; mavrl speaks PX4 and "
                               f"ArduPilot (set [mavlink] autopilot = \"px4\" or \"ardupilot\" to force one)")


# --- signing --------------------------------------------------------------------------------------


def load_signing_key(path: str | Path) -> bytes:
    """Read a MAVLink 2 signing secret: 32 raw bytes, or 64 hex digits. The file must be a regular
    file readable by its owner only (like an ssh key): group/other permissions are refused. The key
    itself never appears in an error message or a log."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError as exc:
        raise SigningKeyError(f"{path}: cannot read the MAVLink signing key: {exc.strerror}") from exc
    if not stat.S_ISREG(st.st_mode):
        raise SigningKeyError(f"{path}: the MAVLink signing key must be a regular file")
    if st.st_mode & 0o077:
        raise SigningKeyError(f"{path}: the MAVLink signing key has mode {stat.S_IMODE(st.st_mode):04o}; "
                              f"expected 0600 or stricter (run: chmod 600 {path})")
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"{path}: cannot read the MAVLink signing key: {exc.strerror}") from exc
    if len(raw) == 32:
        return raw
    text = raw.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise SigningKeyError(f"{path}: the MAVLink signing key is {len(raw)} bytes; expected 32 raw bytes or 64 hex digits")


# --- the link -------------------------------------------------------------------------------------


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


@dataclass(frozen=True)
class AutopilotInfo:
    """Who answered: from the autopilot's heartbeat."""

    system: int
    component: int
    autopilot: str                      # "px4" / "ardupilot"
    vehicle_type: int                   # MAV_TYPE (2 = quadrotor)


class MavlinkLink:
    """One MAVLink connection to one autopilot (see the module docstring for the contract)."""

    def __init__(self, cfg: MavlinkConfig, clock: Clock, connection=None) -> None:
        """Open `cfg.url` (udpin:/udpout:/tcp:/serial device) unless an open pymavlink `connection`
        is given. Signing is set up at once when `cfg.signing_key_file` is set."""
        self.cfg = cfg
        self._clock = clock
        if connection is None:
            try:
                connection = mavutil.mavlink_connection(
                    cfg.url, baud=cfg.baud, source_system=cfg.source_system, source_component=cfg.source_component,
                    autoreconnect=True, robust_parsing=True)
            except Exception as exc:   # pymavlink raises OSError, SerialException, ValueError
                raise MavlinkError(f"{cfg.url}: cannot open the MAVLink connection: {exc}") from exc
        self._conn = connection
        self._conn.mav.robust_parsing = True
        # UDP: every datagram holds whole messages, so a partial message never continues in the next
        # one. pymavlink parses UDP as a byte stream; a garbage datagram whose length byte promises
        # more would then swallow the autopilot's next datagrams. We parse datagram by datagram.
        self._udp = isinstance(connection, mavutil.mavudp) and all(
            hasattr(connection.mav, a) for a in ("buf", "buf_index", "expected_length", "have_prefix_error"))
        self.stats = LinkStats()
        self._parser = TelemetryParser(cfg.target_system, cfg.target_component, cfg.autopilot, self.stats)
        self._parser.set_our_ids(cfg.source_system, cfg.source_component)
        self._t0 = clock.now()
        self._next_heartbeat = -math.inf
        self._pending: list[PendingCommand] = []
        self._carry: list[Telemetry] = []
        self._silence_wanted = False            # request_telemetry_streams ran with cfg.silence_streams
        self._silenced: set[int] = set()        # message ids we turned off (restore_streams turns them back on)
        self._dialect: Px4Dialect | ArduPilotDialect | None = None
        self.signing = False
        if cfg.signing_key_file:
            self.setup_signing(cfg.signing_key_file)

    def __repr__(self) -> str:          # never shows the signing key
        return f"MavlinkLink({self.cfg.url!r}, autopilot={self._parser.autopilot!r}, signing={self.signing})"

    # -- lifecycle ---------------------------------------------------------------------------------

    def setup_signing(self, key_file: str | Path) -> None:
        """Sign everything we send and reject unsigned or wrongly signed incoming messages."""
        key = load_signing_key(key_file)
        self._conn.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=None)
        # pymavlink's own check trusts the timestamp before the HMAC: one forged packet would lock us out.
        install_strict_check(self._conn.mav)
        self.signing = True

    def close(self) -> None:
        try:
            self.restore_streams()
        except Exception:  # a dead link cannot be told anything; the autopilot's reboot restores them
            pass
        try:
            self._conn.close()
        except Exception:  # closing a dead serial port may raise; nothing to do about it
            pass

    def __enter__(self) -> MavlinkLink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- state -------------------------------------------------------------------------------------

    @property
    def telemetry(self) -> Telemetry | None:
        """The latest snapshot, or None before the autopilot's first heartbeat."""
        return self._parser.snapshot() if self._parser.have_heartbeat else None

    @property
    def mode(self) -> FlightMode:
        return self._parser._mode

    @property
    def dialect(self) -> Px4Dialect | ArduPilotDialect:
        """The autopilot's dialect; raises MavlinkError before its heartbeat (or UnsupportedAutopilot)."""
        if self._dialect is None:
            if not self._parser.have_heartbeat and self._parser.forced_autopilot is None:
                raise MavlinkError(f"{self.cfg.url}: no autopilot heartbeat yet; call wait_heartbeat() first")
            self._dialect = make_dialect(self._parser.autopilot, self.cfg)
        return self._dialect

    @property
    def statustexts(self) -> list[tuple[float, int, str]]:
        """Recent STATUSTEXTs from the autopilot: (receipt time, severity, text)."""
        return [(t, severity, text.strip()) for t, severity, text in self._parser.statustexts]

    # -- receive -----------------------------------------------------------------------------------

    def fileno(self) -> int | None:
        """The descriptor the autopilot's bytes arrive on (UDP socket, serial port, TCP), to wait on; None for a
        transport without one (a tlog file)."""
        port = getattr(self._conn, "port", None)
        try:
            return int(port.fileno()) if port is not None and hasattr(port, "fileno") else None
        except (OSError, ValueError, AttributeError):
            return None

    def poll(self, max_messages: int = MAX_MESSAGES_PER_POLL) -> list[Telemetry]:
        """Heartbeat if due, drain the socket (up to max_messages), resend/resolve commands; never blocks, never
        raises."""
        now = self._clock.now()
        if now >= self._next_heartbeat:
            self._send_heartbeat()
            self._next_heartbeat = now + 1.0 / self.cfg.heartbeat_hz
        out, self._carry = self._carry, []      # snapshots a blocking wait() polled on the caller's behalf
        for _ in range(min(max_messages, MAX_MESSAGES_PER_POLL)):
            try:
                msg = self._recv_datagram_bounded() if self._udp else self._conn.recv_msg()
            except Exception:  # transport errors (serial unplugged, socket closed): count, retry next poll
                self.stats.read_errors += 1
                break
            if msg is None:
                break
            try:
                changed = self._parser.handle(msg, self._clock.now())
            except Exception:  # a message whose fields break our decoding is malformed input, not a crash
                self.stats.bad_data += 1
                continue
            if changed:
                out.append(self._parser.snapshot())
        self._resolve_commands(self._clock.now())
        self._silence_attitude()
        return out

    def wait_heartbeat(self, timeout_s: float | None = None) -> AutopilotInfo:
        """Poll until the autopilot's heartbeat arrives (sending ours meanwhile); choose the dialect."""
        timeout_s = self.cfg.heartbeat_timeout_s if timeout_s is None else timeout_s
        deadline = self._clock.now() + timeout_s
        while not self._parser.have_heartbeat:
            self._keep(self.poll())
            if self._parser.have_heartbeat:
                break
            now = self._clock.now()
            if now >= deadline:
                st = self.stats
                heard = (f"heard {st.messages} message(s), {st.foreign_system} from other system ids "
                         f"{sorted(st.foreign_system_ids)}, {st.bad_data} malformed, {st.signature_rejected} "
                         f"rejected by signing")
                raise HeartbeatTimeout(f"{self.cfg.url}: no heartbeat from autopilot system {self.cfg.target_system} "
                                       f"within {timeout_s:.1f} s ({heard})")
            self._clock.sleep_until(now + 0.005)
        dialect = self.dialect
        return AutopilotInfo(self.cfg.target_system, self._parser.autopilot_component or 0, dialect.name,
                             int(self._parser.vehicle_type or 0))

    # -- commands ----------------------------------------------------------------------------------

    def send_command(self, command: int, params: tuple[float, ...] = (), label: str = "") -> PendingCommand:
        """Send COMMAND_LONG (up to 7 params) and return its PendingCommand; poll() resolves it."""
        p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        now = self._clock.now()
        pending = PendingCommand(command, label or mav_cmd_name(command), p, now, now)
        self._send_command_long(pending, confirmation=0)
        self._pending.append(pending)
        return pending

    def wait(self, pending: PendingCommand, on_wait: Callable[[], None] | None = None) -> PendingCommand:
        """Block (polling) until `pending` is answered; raise CommandRejected / CommandTimeout."""
        # A hard bound even if the autopilot keeps answering IN_PROGRESS.
        deadline = self._clock.now() + (self.cfg.command_retries + 1 + IN_PROGRESS_TIMEOUTS) * self.cfg.command_timeout_s
        while not pending.done:
            self._keep(self.poll())
            if pending.done:
                break
            if self._clock.now() > deadline:
                pending.timed_out = True
                break
            if on_wait is not None:
                on_wait()
            self._clock.sleep_until(self._clock.now() + 0.005)
        if pending.result is not None and not pending.accepted and not pending.text:
            # PX4 sends the STATUSTEXT that explains a rejection just after the COMMAND_ACK (fixture).
            until = self._clock.now() + LATE_TEXT_S
            while not pending.text and self._clock.now() < until:
                self._keep(self.poll())
                pending.text = self._recent_text(pending.first_sent_t_s)
                self._clock.sleep_until(self._clock.now() + 0.005)
        err = pending.error()
        if err is not None:
            raise err
        return pending

    def set_mode(self, mode_name: str, on_wait: Callable[[], None] | None = None) -> PendingCommand:
        """DO_SET_MODE in this autopilot's encoding; blocks until accepted (raises otherwise).
        PX4 refuses OFFBOARD in the air unless setpoints are streaming: pass on_wait to stream them."""
        params = self.dialect.mode_params(mode_name)
        return self.wait(self.send_command(mavlink.MAV_CMD_DO_SET_MODE, params,
                                           f"MAV_CMD_DO_SET_MODE({mode_name})"), on_wait)

    def set_companion_mode(self, on_wait: Callable[[], None] | None = None) -> PendingCommand:
        """OFFBOARD (PX4) or GUIDED / GUIDED_NOGPS (ArduPilot)."""
        return self.set_mode(self.dialect.companion_mode, on_wait)

    def land(self, on_wait: Callable[[], None] | None = None) -> PendingCommand:
        """Hand the vehicle to the autopilot's own landing mode (AUTO.LAND / LAND)."""
        return self.set_mode(self.dialect.land_mode, on_wait)

    def arm(self, force: bool = False, on_wait: Callable[[], None] | None = None) -> PendingCommand:
        params = (1.0, FORCE_ARM_MAGIC if force else 0.0)
        return self.wait(self.send_command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, params,
                                           "MAV_CMD_COMPONENT_ARM_DISARM(arm)"), on_wait)

    def disarm(self, force: bool = False, on_wait: Callable[[], None] | None = None) -> PendingCommand:
        params = (0.0, FORCE_ARM_MAGIC if force else 0.0)
        return self.wait(self.send_command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, params,
                                           "MAV_CMD_COMPONENT_ARM_DISARM(disarm)"), on_wait)

    def request_message_interval(self, message_id: int, rate_hz: float) -> PendingCommand:
        """MAV_CMD_SET_MESSAGE_INTERVAL (non-blocking); rate_hz <= 0 stops the stream."""
        interval_us = 1e6 / rate_hz if rate_hz > 0 else -1.0
        return self.send_command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (float(message_id), interval_us),
                                 f"MAV_CMD_SET_MESSAGE_INTERVAL({message_id} at {rate_hz:g} Hz)")

    def request_message(self, message_id: int) -> PendingCommand:
        """MAV_CMD_REQUEST_MESSAGE (non-blocking), e.g. HOME_POSITION (242) once at start."""
        return self.send_command(mavlink.MAV_CMD_REQUEST_MESSAGE, (float(message_id),),
                                 f"MAV_CMD_REQUEST_MESSAGE({message_id})")

    def request_telemetry_streams(self, kinematic_hz: float = 50.0) -> list[PendingCommand]:
        """Ask for what Telemetry needs at useful rates (non-blocking; PX4 and ArduPilot ACK these), and with
        cfg.silence_streams turn off what it does not read (ATTITUDE later: see _silence_attitude)."""
        pending = [self.request_message_interval(mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, kinematic_hz),
                   self.request_message_interval(mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, kinematic_hz),
                   self.request_message_interval(mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0),
                   self.request_message_interval(mavlink.MAVLINK_MSG_ID_SYS_STATUS, 2.0),
                   self.request_message(mavlink.MAVLINK_MSG_ID_HOME_POSITION)]
        if self.cfg.silence_streams:
            self._silence_wanted = True
            pending += [self._silence(msg_id) for msg_id in UNREAD_STREAMS]
        return pending

    def _silence(self, msg_id: int) -> PendingCommand:
        self._silenced.add(msg_id)
        return self.request_message_interval(msg_id, 0.0)

    def _silence_attitude(self) -> None:
        """ATTITUDE (~90 Hz on PX4's companion link, one message a tick) once ATTITUDE_QUATERNION, which carries the
        same attitude exactly and the same rates, is seen: an autopilot that never sends the quaternion keeps it."""
        if (self._silence_wanted and self._parser._have_quaternion
                and mavlink.MAVLINK_MSG_ID_ATTITUDE not in self._silenced):
            self._silence(mavlink.MAVLINK_MSG_ID_ATTITUDE)

    def restore_streams(self) -> None:
        """Give the streams request_telemetry_streams turned off their default rates back (SET_MESSAGE_INTERVAL 0,
        sent once, unacknowledged: the link is closing); close() calls it."""
        for msg_id in sorted(self._silenced):
            self._send(lambda m=msg_id: self._conn.mav.command_long_send(
                self.cfg.target_system, self.cfg.target_component, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                float(m), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        self._silenced.clear()

    # -- setpoints ---------------------------------------------------------------------------------

    def send_rate_thrust(self, cmd: RateThrustCommand, climb_rate_m_s: float | None = None) -> bool:
        """SET_ATTITUDE_TARGET, type_mask 128 (ignore attitude): FRD body rates + thrust.

        On ArduPilot in climb-rate mode the thrust field carries `climb_rate_m_s` (the vertical
        velocity the caller wants, ENU up +); None holds altitude. Returns False (and sends nothing)
        for a non-finite command."""
        rates = np.asarray(cmd.rates_frd_rad_s, dtype=float)
        if rates.shape != (3,) or not np.all(np.isfinite(rates)) or not math.isfinite(cmd.thrust_norm):
            self.stats.nonfinite_setpoints += 1
            return False
        thrust = self.dialect.thrust_field(cmd.thrust_norm, climb_rate_m_s)
        return self._send(lambda: self._conn.mav.set_attitude_target_send(
            self._time_boot_ms(), self.cfg.target_system, self.cfg.target_component,
            mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE, [1.0, 0.0, 0.0, 0.0],
            float(rates[0]), float(rates[1]), float(rates[2]), thrust))

    def send_attitude_thrust(self, q_enu_flu: np.ndarray, thrust_norm: float,
                             climb_rate_m_s: float | None = None) -> bool:
        """SET_ATTITUDE_TARGET, type_mask 7 (ignore the body rates): an attitude target (body FLU -> world
        ENU, sent as FRD -> NED) + thrust, with `climb_rate_m_s` as in send_rate_thrust(). Returns False (and
        sends nothing) for a non-finite or non-unit quaternion or a non-finite thrust."""
        q = np.asarray(q_enu_flu, dtype=float)
        if (q.shape != (4,) or not np.all(np.isfinite(q)) or abs(float(np.linalg.norm(q)) - 1.0) > 1e-3
                or not math.isfinite(thrust_norm)):
            self.stats.nonfinite_setpoints += 1
            return False
        q_ned_frd = frames.quat_flu_enu_to_frd_ned(q)
        thrust = self.dialect.thrust_field(thrust_norm, climb_rate_m_s)
        m = mavlink
        mask = (m.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE | m.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
                | m.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)
        return self._send(lambda: self._conn.mav.set_attitude_target_send(
            self._time_boot_ms(), self.cfg.target_system, self.cfg.target_component, mask,
            [float(x) for x in q_ned_frd], 0.0, 0.0, 0.0, thrust))

    def send_position_target(self, pos_enu_m=None, vel_enu_m_s=None, accel_enu_m_s2=None,
                             yaw_enu_rad: float | None = None, yaw_rate_enu_rad_s: float | None = None) -> bool:
        """SET_POSITION_TARGET_LOCAL_NED (MAV_FRAME_LOCAL_NED) from ENU values; what is None is
        ignored via type_mask. Returns False (nothing sent) if a given value is not finite."""
        m = mavlink
        mask = 0
        fields = []
        for value, ignore in ((pos_enu_m, m.POSITION_TARGET_TYPEMASK_X_IGNORE | m.POSITION_TARGET_TYPEMASK_Y_IGNORE
                               | m.POSITION_TARGET_TYPEMASK_Z_IGNORE),
                              (vel_enu_m_s, m.POSITION_TARGET_TYPEMASK_VX_IGNORE | m.POSITION_TARGET_TYPEMASK_VY_IGNORE
                               | m.POSITION_TARGET_TYPEMASK_VZ_IGNORE),
                              (accel_enu_m_s2, m.POSITION_TARGET_TYPEMASK_AX_IGNORE | m.POSITION_TARGET_TYPEMASK_AY_IGNORE
                               | m.POSITION_TARGET_TYPEMASK_AZ_IGNORE)):
            if value is None:
                mask |= ignore
                fields.extend([0.0, 0.0, 0.0])
                continue
            v = np.asarray(value, dtype=float)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                self.stats.nonfinite_setpoints += 1
                return False
            fields.extend(float(x) for x in frames.enu_to_ned(v))
        if yaw_enu_rad is None:
            mask |= m.POSITION_TARGET_TYPEMASK_YAW_IGNORE
            yaw = 0.0
        elif math.isfinite(yaw_enu_rad):
            yaw = frames.yaw_enu_to_ned(yaw_enu_rad)
        else:
            self.stats.nonfinite_setpoints += 1
            return False
        if yaw_rate_enu_rad_s is None:
            mask |= m.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
            yaw_rate = 0.0
        elif math.isfinite(yaw_rate_enu_rad_s):
            yaw_rate = float(frames.enu_to_ned(np.array([0.0, 0.0, yaw_rate_enu_rad_s]))[2])  # CCW up -> CW down
        else:
            self.stats.nonfinite_setpoints += 1
            return False
        return self._send(lambda: self._conn.mav.set_position_target_local_ned_send(
            self._time_boot_ms(), self.cfg.target_system, self.cfg.target_component, m.MAV_FRAME_LOCAL_NED, mask,
            *fields, yaw, yaw_rate))

    # -- internals ---------------------------------------------------------------------------------

    def _recv_datagram_bounded(self):
        """recv_msg() for UDP with the parser reset at each datagram boundary (see __init__).
        Returns the next message, or None once the socket is empty."""
        mav = self._conn.mav
        while True:
            if mav.buf_len() > 0:
                msg = mav.parse_char(b"")       # the next whole message left in the current datagram
                if msg is not None:
                    self._conn.post_message(msg)
                    return msg
                self.stats.bad_data += 1        # a truncated message: count it and drop it
                self.stats.bad_bytes += mav.buf_len()
                mav.buf = bytearray()
                mav.buf_index = 0
                mav.expected_length = mavlink.HEADER_LEN_V1 + 2
                mav.have_prefix_error = False
            data = self._conn.recv()
            if not data:
                return None
            msg = mav.parse_char(data)
            if msg is not None:
                self._conn.post_message(msg)
                return msg

    def _keep(self, snapshots: list[Telemetry]) -> None:
        """Hold what a blocking call polled, so the caller's next poll() still gets it (bounded)."""
        self._carry.extend(snapshots)
        if len(self._carry) > MAX_CARRIED_SNAPSHOTS:
            del self._carry[:len(self._carry) - MAX_CARRIED_SNAPSHOTS]

    def _time_boot_ms(self) -> int:
        return int((self._clock.now() - self._t0) * 1000.0) & 0xFFFFFFFF

    def _send(self, fn: Callable[[], None]) -> bool:
        try:
            fn()
        except Exception:  # serial write errors: count; the supervisor sees the consequence
            self.stats.send_errors += 1
            return False
        self.stats.sent += 1
        return True

    def _send_heartbeat(self) -> None:
        self._send(lambda: self._conn.mav.heartbeat_send(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE))

    def _send_command_long(self, pending: PendingCommand, confirmation: int) -> None:
        self._send(lambda: self._conn.mav.command_long_send(
            self.cfg.target_system, self.cfg.target_component, pending.command, confirmation, *pending.params))

    def _resolve_commands(self, now: float) -> None:
        acks = self._parser.acks
        while acks:
            _, ack = acks.popleft()
            # COMMAND_ACK carries no sequence number: several in flight with one command id (a batch of
            # SET_MESSAGE_INTERVAL) are answered in order, so the oldest one takes the ACK.
            for pending in self._pending:
                if pending.command == ack.command and not pending.done:
                    pending.result = int(ack.result)
                    if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
                        pending.last_sent_t_s = now   # the autopilot is working on it: restart the wait
                    elif ack.result != mavlink.MAV_RESULT_ACCEPTED:
                        pending.text = self._recent_text(pending.first_sent_t_s)
                    break
        for pending in self._pending:
            if pending.done or now - pending.last_sent_t_s < self.cfg.command_timeout_s:
                continue
            if pending.result == mavlink.MAV_RESULT_IN_PROGRESS:
                # Long-running commands report progress; give up only after a long silence.
                if now - pending.last_sent_t_s > IN_PROGRESS_TIMEOUTS * self.cfg.command_timeout_s:
                    pending.timed_out = True
                continue
            if pending.attempts > self.cfg.command_retries:
                pending.timed_out = True
                continue
            # MAVLink command protocol: a resend increments `confirmation`.
            self._send_command_long(pending, confirmation=pending.attempts)
            pending.attempts += 1
            pending.last_sent_t_s = now
        self._pending = [c for c in self._pending if not c.done]

    def _recent_text(self, since_t_s: float) -> str:
        texts = [text for t, severity, text in self._parser.statustexts if t >= since_t_s - 0.5 and severity <= 4]
        return texts[-1].strip() if texts else ""
