"""Autopilot messages -> `Telemetry`; the same code serves the live link and tlog replay."""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable

import numpy as np

from mavrl_deploy import frames
from mavrl_deploy.mavlink.clock_map import BootClockMap
from mavrl_deploy.mavlink.mission import HomeGlobal
from mavrl_deploy.mavlink.modes import UNKNOWN_MODE, FlightMode, LandedState, decode_landed_state, decode_mode
from mavrl_deploy.mavlink.telemetry import LinkStats, Telemetry
from mavrl_deploy.mavlink.wire import mavlink

# Main outputs kept from SERVO_OUTPUT_RAW / ACTUATOR_OUTPUT_STATUS (a quad's motors are among the first eight).
SERVO_CHANNELS = 8
# ACTUATOR_OUTPUT_STATUS values in this range are PWM microseconds (PX4's PWM outputs); others are not motor PWM.
PWM_RANGE_US = (500.0, 2500.0)

# Keep the last STATUSTEXTs to explain a rejected command (ArduPilot sends them to every link;
# PX4 only to links that heard a GCS heartbeat, docs/px4.md).
STATUSTEXT_KEEP = 16

NAN3 = np.full(3, np.nan)
NAN3.flags.writeable = False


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
        self.mission_msgs: deque = deque(maxlen=64)     # the autopilot's mission-protocol answers addressed to us
        self.commands_for_us: deque = deque(maxlen=16)  # COMMAND_LONG / COMMAND_INT addressed to our component
        self.mission_current: tuple[int, int] | None = None   # MISSION_CURRENT (seq, total)
        self.home_global: HomeGlobal | None = None      # HOME_POSITION on the globe
        self.params: dict[str, float] = {}              # PARAM_VALUEs heard (finite values of names we asked for)
        self.params_wanted: set[str] = set()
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
        self._pos = NAN3
        self._vel = NAN3
        self._q = _frozen(np.array([1.0, 0.0, 0.0, 0.0]))
        self._rates = NAN3
        self._armed = False
        self._mode = UNKNOWN_MODE
        self._base_mode = 0
        self._landed = LandedState.UNDEFINED
        self._system_status = 0
        self._battery_v = math.nan
        self._battery_pct = math.nan
        self._home = NAN3
        self._reset_counter = -1
        self._servo: tuple[int, ...] = ()
        self._servo_t = math.nan
        self._our_ids: tuple[int, int] | None = None

    def set_our_ids(self, system: int, component: int) -> None:
        """Our own ids: only COMMAND_ACKs addressed to them (or broadcast) are kept."""
        self._our_ids = (system, component)

    @property
    def have_heartbeat(self) -> bool:
        return math.isfinite(self.heartbeat_t_s)

    @property
    def have_quaternion(self) -> bool:
        """ATTITUDE_QUATERNION has been seen (ATTITUDE is then ignored)."""
        return self._have_quaternion

    @property
    def mode(self) -> FlightMode:
        return self._mode

    def snapshot(self) -> Telemetry:
        return Telemetry(
            t_s=self._t, recv_t_s=self._recv, stamp_boot_s=self._stamp, pos_t_s=self._pos_t, att_t_s=self._att_t,
            pos_enu_m=self._pos, vel_enu_m_s=self._vel, q_enu_flu=self._q, rates_flu_rad_s=self._rates,
            armed=self._armed, mode=self._mode, landed_state=self._landed, system_status=self._system_status,
            battery_v=self._battery_v, battery_pct=self._battery_pct, home_valid=bool(np.all(np.isfinite(self._home))),
            home_enu_m=self._home, autopilot=self.autopilot, reset_counter=self._reset_counter,
            pos_boot_s=self._pos_boot, att_boot_s=self._att_boot, servo_pwm_us=self._servo, servo_t_s=self._servo_t)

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
        if mtype in ("COMMAND_LONG", "COMMAND_INT") and self._for_us(msg, broadcast_ok=False):
            # A ground station's command for this component (DO_REPOSITION), whoever sent it: the caller answers.
            st.commands_for_us += 1
            self.commands_for_us.append((recv_t_s, msg))
            return False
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
        # send it), and PX4's ODOMETRY velocity frame depends on frame_id (docs/px4.md).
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
        landed = decode_landed_state(msg.landed_state)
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
        if abs(msg.latitude) <= 90 * 10**7 and abs(msg.longitude) <= 180 * 10**7:
            self.home_global = HomeGlobal(int(msg.latitude), int(msg.longitude), msg.altitude * 1e-3,
                                          (float(home[0]), float(home[1]), float(home[2])))
        return changed

    def _on_param_value(self, msg, recv_t_s: float) -> bool:
        """A parameter we asked for (PARAM_REQUEST_READ), kept by name when its value is finite; others ignored."""
        name = str(msg.param_id).rstrip("\x00")
        value = float(msg.param_value)
        if name in self.params_wanted and math.isfinite(value):
            self.params[name] = value
        return False

    def _for_us(self, msg, broadcast_ok: bool = True) -> bool:
        if self._our_ids is None:
            return broadcast_ok
        tsys, tcomp = getattr(msg, "target_system", 0), getattr(msg, "target_component", 0)
        if not broadcast_ok:
            return (tsys, tcomp) == self._our_ids
        return tsys in (0, self._our_ids[0]) and tcomp in (0, self._our_ids[1])

    def _on_mission(self, msg, recv_t_s: float) -> bool:
        if self._for_us(msg):
            self.mission_msgs.append((recv_t_s, msg))
        return False

    def _on_mission_current(self, msg, recv_t_s: float) -> bool:
        self.mission_current = (int(msg.seq), int(msg.total))
        return False

    def _on_servo_output_raw(self, msg, recv_t_s: float) -> bool:
        if int(getattr(msg, "port", 0) or 0) != 0:       # port 1 = outputs 9-16 in the 8-channel message
            return False
        self._servo = tuple(int(getattr(msg, f"servo{i}_raw", 0) or 0) for i in range(1, SERVO_CHANNELS + 1))
        self._servo_t = recv_t_s
        return False        # not kinematics: it rides along in the next snapshot

    def _on_actuator_output_status(self, msg, recv_t_s: float) -> bool:
        n = min(int(msg.active), SERVO_CHANNELS, len(msg.actuator))
        vals = [float(v) for v in msg.actuator[:n]]
        if n == 0 or not all(math.isfinite(v) and PWM_RANGE_US[0] <= v <= PWM_RANGE_US[1] for v in vals):
            self.stats.invalid_values += int(n > 0)
            return False
        self._servo = tuple(int(round(v)) for v in vals)
        self._servo_t = recv_t_s
        return False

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
    "PARAM_VALUE": TelemetryParser._on_param_value,
    "SERVO_OUTPUT_RAW": TelemetryParser._on_servo_output_raw,
    "ACTUATOR_OUTPUT_STATUS": TelemetryParser._on_actuator_output_status,
    "COMMAND_ACK": TelemetryParser._on_command_ack,
    "STATUSTEXT": TelemetryParser._on_statustext,
    "MISSION_COUNT": TelemetryParser._on_mission,
    "MISSION_ITEM_INT": TelemetryParser._on_mission,
    "MISSION_ACK": TelemetryParser._on_mission,
    "MISSION_CURRENT": TelemetryParser._on_mission_current,
}
