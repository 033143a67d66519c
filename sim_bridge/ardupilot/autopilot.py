"""`SimArduCopter`: the simulated quadrotor behind an ArduCopter-like MAVLink face (see the package docstring).

It is the simulated PX4 (`sim_bridge.px4.autopilot.SimAutopilot`: UDP transport, lockstep and real-time
stepping, physics, message builders, stream scheduling) with ArduCopter's modes, arming, GUIDED targets,
take-off, land detection, parameters and telemetry defaults in place of PX4's.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import common as mavlink

from mavrl_deploy.config import DroneConfig
from mavrl_deploy.frames import quat_from_yaw_enu, yaw_from_quat_enu_flu
from sim_bridge.ardupilot import guided, modes
from sim_bridge.ardupilot.params import READ_ONLY_PARAMS, ardupilot_params, controller_tuning, param_value_message
from sim_bridge.px4 import messages, setpoints
from sim_bridge.px4.autopilot import SimAutopilot
from sim_bridge.px4.controllers import attitude_control, posvel_control
from sim_bridge.px4.ids import COMPONENT_ID, SYSTEM_ID
from sim_bridge.px4.params import MAX_MSG_ID, whole_command_param
from sim_bridge.px4.streams import StreamSchedule
from sim_bridge.px4.transport import Peer

# MAV_CMD_COMPONENT_ARM_DISARM param2 that forces arming (GCS.h magic_force_arm_value) / disarming.
FORCE_ARM_MAGIC = 2989
FORCE_DISARM_MAGIC = 21196
# The land detector's trigger time (LAND_DETECTOR_TRIGGER_SEC) and its vertical-speed bound.
LAND_DETECT_S = 1.0
LAND_DETECT_VZ_M_S = 1.0
# NAV_TAKEOFF spools the motors up before land_complete clears; how long ArduCopter's spool-up takes is not
# established, so the sim takes the slow side (a target sent meanwhile cancels the take-off, as inferred).
TAKEOFF_SPOOL_S = 2.0
# A target at the lean limit exactly reads a hair past it after the wire's float32 quaternion: not counted.
LEAN_COUNT_TOLERANCE_DEG = 0.01
# Take-off is complete within this of the target altitude.
TAKEOFF_DONE_M = 0.1
# REQUEST_DATA_STREAM groups (MAV_DATA_STREAM) -> the messages of each (GCS_Mavlink.cpp STREAM_* tables).
m = mavlink
STREAM_GROUPS = {
    m.MAV_DATA_STREAM_EXTENDED_STATUS: (m.MAVLINK_MSG_ID_SYS_STATUS,),
    m.MAV_DATA_STREAM_POSITION: (m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    m.MAV_DATA_STREAM_EXTRA1: (m.MAVLINK_MSG_ID_ATTITUDE,),
    m.MAV_DATA_STREAM_EXTRA2: (m.MAVLINK_MSG_ID_VFR_HUD,),
    m.MAV_DATA_STREAM_EXTRA3: (m.MAVLINK_MSG_ID_BATTERY_STATUS,),
}
del m


class SimArduCopter(SimAutopilot):
    """ArduCopter-like autopilot: MAVLink over UDP in front, the simulated quadrotor behind (lockstep `step()` or
    real-time `run()` / `start()`, as SimAutopilot)."""

    STATUSTEXT_GCS_ONLY = False     # ArduPilot: to every active link

    def __init__(self, config: DroneConfig, world=None, **kwargs) -> None:
        super().__init__(config, world, **kwargs)

    def __repr__(self) -> str:
        return f"SimArduCopter(listen={self.listen_addr}, send_to={self.send_to}, signing={self.signing})"

    def _param_specs(self, config: DroneConfig) -> dict:
        return ardupilot_params(config)

    def _default_takeoff_alt_m(self) -> float:
        return math.nan

    def reset(self, start_enu_m, yaw_enu_rad: float = 0.0) -> None:
        """Reboot: disarmed and landed at start_enu_m in STABILIZE, every stream but HEARTBEAT off."""
        super().reset(start_enu_m, yaw_enu_rad)
        self.mode = modes.STABILIZE
        self.land_complete = True
        self._ctrl = controller_tuning(self.config, self.params)
        self._submode = "pos"                   # GUIDED: "takeoff", "pos" (position/velocity), "angle"
        self._pos_sp: setpoints.Setpoint | None = None
        self._angle_sp: guided.AngleTarget | None = None
        self._takeoff_t0_s = 0.0
        self._takeoff_z_m = 0.0
        self._idle_landed_since_s: float | None = None
        self._ground_contact_since_s: float | None = 0.0
        self._vz_int = 0.0
        self._stream_rates: dict[int, float] = {}
        self.lean_over_limit = 0        # attitude targets received that lean past ANGLE_MAX
        self.attitude_targets = 0       # attitude targets taken
        self.targets_ignored_landed = 0  # position/velocity targets that met make_safe_ground_handling()
        self.disarm_reasons: list[str] = []   # ArduCopter's disarm methods: GCS, LANDED, DISARMDELAY
        self.gcs_heartbeats = 0         # heartbeats from system SYSID_MYGCS (the GCS as ArduCopter sees it)

    # --- in-process ------------------------------------------------------------------------------

    def set_mode(self, mode) -> int:
        """In-process mode change (a mode number or name), as DO_SET_MODE."""
        number = mode if isinstance(mode, int) else {v: k for k, v in modes.MODE_NAMES.items()}[mode]
        with self._lock:
            return self._set_mode_request(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, number)

    @property
    def mode_name(self) -> str:
        return modes.mode_name(self.mode)

    @property
    def system_status(self) -> int:
        return modes.system_status(self.land_complete, self.failsafe)

    # --- arming and modes ------------------------------------------------------------------------

    def _arm_request(self, force: bool) -> int:
        if self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if self.crash is not None:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "PreArm: crashed, reset the simulation")
            return mavlink.MAV_RESULT_FAILED
        if not force and self.mode not in modes.ARMABLE_MODES:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Arm: {self.mode_name} mode not armable")
            return mavlink.MAV_RESULT_FAILED
        self.armed = True
        self._armed_at_s = self.time_s
        self._idle_landed_since_s = self.time_s
        self._vel_int = [0.0, 0.0, 0.0]
        self._vz_int = 0.0
        self._hold_pos = None
        self.statustext(mavlink.MAV_SEVERITY_INFO, "Arming motors")     # SITL only
        return mavlink.MAV_RESULT_ACCEPTED

    def _disarm_request(self, force: bool) -> int:
        if not self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        # Whether ArduCopter refuses a GCS disarm in the air is not established: the sim takes the side that does
        # not drop the vehicle and refuses it unless forced.
        if not force and not self.land_complete:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Disarm: vehicle is flying (force to disarm)")
            return mavlink.MAV_RESULT_FAILED
        self._disarm("GCS")
        return mavlink.MAV_RESULT_ACCEPTED

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.failsafe = False
        self.disarm_reasons.append(why)
        self.statustext(mavlink.MAV_SEVERITY_INFO, "Disarming motors")  # SITL only

    def _set_mode_request(self, base_mode: int, number: int, *_ignored) -> int:
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_DENIED
        if number not in modes.MODE_NAMES:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"No such mode {number}")
            return mavlink.MAV_RESULT_FAILED
        if number not in modes.SIMULATED_MODES:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"Mode change to {modes.mode_name(number)} failed: init failed")
            return mavlink.MAV_RESULT_FAILED
        self._enter_mode(number)
        return mavlink.MAV_RESULT_ACCEPTED

    def _enter_mode(self, mode) -> None:
        if mode != self.mode:
            self._hold_pos = None
            self._vel_int = [0.0, 0.0, 0.0]
            self._vz_int = 0.0
            self._hold_yaw = float(yaw_from_quat_enu_flu(self.quad.state.q_enu_flu))
            # GUIDED enters holding where it is; GUIDED_NOGPS level at the current yaw with zero climb rate.
            self._submode = "angle" if mode == modes.GUIDED_NOGPS else "pos"
            self._pos_sp = None
            self._angle_sp = None
        self.mode = mode

    def _guided_stop(self) -> None:
        """mode_guided.init(true): stop and hold (zero velocity)."""
        self._submode = "pos" if self.mode == modes.GUIDED else "angle"
        self._pos_sp = None
        self._angle_sp = None
        self._hold_pos = None

    # --- messages --------------------------------------------------------------------------------

    def _handle(self, msg, peer: Peer) -> None:
        mid = msg.get_msgId()
        target = getattr(msg, "target_system", getattr(msg, "target", 0))
        for_us = target in (0, SYSTEM_ID) and getattr(msg, "target_component", 0) in (0, COMPONENT_ID)
        if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT and msg.get_srcSystem() == int(self.params["SYSID_MYGCS"]):
            self.gcs_heartbeats += 1    # what arms ArduCopter's GCS failsafe (SYSID_MYGCS)
        if mid == mavlink.MAVLINK_MSG_ID_SET_MODE and for_us:
            # 4.6: the SET_MODE message takes DO_SET_MODE's path but gets no COMMAND_ACK.
            self._log_command("SET_MODE", self._set_mode_request(msg.base_mode, int(msg.custom_mode)), msg, peer)
            return
        if mid == mavlink.MAVLINK_MSG_ID_REQUEST_DATA_STREAM and for_us:
            self._request_data_stream(int(msg.req_stream_id), float(msg.req_message_rate), bool(msg.start_stop))
            return
        super()._handle(msg, peer)

    def _request_data_stream(self, stream_id: int, rate_hz: float, start: bool) -> None:
        groups = STREAM_GROUPS if stream_id == mavlink.MAV_DATA_STREAM_ALL else (
            {stream_id: STREAM_GROUPS[stream_id]} if stream_id in STREAM_GROUPS else {})
        for ids in groups.values():
            for msg_id in ids:
                interval_us = 1e6 / rate_hz if start and rate_hz > 0 else -1.0
                self._streams.set_interval(msg_id, interval_us, self.time_s)

    def _command(self, command: int, p: tuple, msg, peer: Peer, frame: int) -> None:
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(p[0]):
                result = mavlink.MAV_RESULT_DENIED
            elif p[0] > 0.5:
                result = self._arm_request(abs(p[1] - FORCE_ARM_MAGIC) < 0.5)
            else:
                result = self._disarm_request(abs(p[1] - FORCE_DISARM_MAGIC) < 0.5)
        elif command == mavlink.MAV_CMD_DO_SET_MODE:
            base, number = whole_command_param(p[0], 255), whole_command_param(p[1], 255)
            result = (mavlink.MAV_RESULT_DENIED if base is None or number is None
                      else self._set_mode_request(base, number))
        elif command == mavlink.MAV_CMD_NAV_TAKEOFF:
            is_int = msg.get_msgId() == mavlink.MAVLINK_MSG_ID_COMMAND_INT
            rel_frames = (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
            result = mavlink.MAV_RESULT_DENIED if is_int and frame not in rel_frames else self._user_takeoff(p[6])
        elif command == mavlink.MAV_CMD_NAV_LAND:
            result = self._set_mode_request(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, modes.LAND)
        elif command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = whole_command_param(p[0], MAX_MSG_ID)
            result = (mavlink.MAV_RESULT_DENIED if msg_id is None or not math.isfinite(p[1])
                      else self._set_interval(msg_id, p[1]))
        elif command in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_GET_HOME_POSITION):
            msg_id = (whole_command_param(p[0], MAX_MSG_ID) if command == mavlink.MAV_CMD_REQUEST_MESSAGE
                      else mavlink.MAVLINK_MSG_ID_HOME_POSITION)
            reply = self._build_message(msg_id) if msg_id is not None else None
            self._ack(command, mavlink.MAV_RESULT_DENIED if msg_id is None else (
                mavlink.MAV_RESULT_ACCEPTED if reply is not None else mavlink.MAV_RESULT_UNSUPPORTED), msg, peer)
            if reply is not None:
                self._send(reply, peer=peer)
            return
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        if command in (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_NAV_TAKEOFF,
                       mavlink.MAV_CMD_NAV_LAND):
            self._log_command(command, result, msg, peer)
        self._ack(command, result, msg, peer)

    def _user_takeoff(self, alt_above_home_m: float) -> int:
        """Mode::do_user_takeoff(): FAILED disarmed, not landed, or at or below the current altitude. GUIDED climbs;
        GUIDED_NOGPS accepts and nothing climbs (its run() only runs the angle controller). Other modes: the sim does
        not fly their take-off and refuses it."""
        if self.mode not in modes.GUIDED_MODES or not self.armed or not self.land_complete:
            return mavlink.MAV_RESULT_FAILED
        here_m = float(self.quad.state.pos_enu_m[2]) - float(self.home_enu_m[2])
        if not math.isfinite(alt_above_home_m) or alt_above_home_m <= here_m:
            return mavlink.MAV_RESULT_FAILED
        if self.mode == modes.GUIDED:
            self._submode = "takeoff"
            self._takeoff_t0_s = self.time_s
            self._takeoff_z_m = float(self.home_enu_m[2]) + float(alt_above_home_m)
            self._takeoff_xy = tuple(self.quad.state.pos_enu_m[:2].tolist())
            self._pos_sp = None
        return mavlink.MAV_RESULT_ACCEPTED

    def _build_message(self, msg_id: int):
        s = self._streams.find(msg_id)
        return s.build() if s is not None else None

    # --- params --------------------------------------------------------------------------------------

    def _param_value(self, name: str, index: int):
        return param_value_message(self._specs, self.params, name)

    def _param_set(self, msg, peer: Peer) -> None:
        name = msg.param_id.rstrip("\x00")
        if name not in self._specs:
            return      # ArduPilot: an unknown name gets no answer
        value = float(msg.param_value)
        if name not in READ_ONLY_PARAMS and math.isfinite(value):
            self.params[name] = float(round(value)) if self._specs[name].is_int else value
            self._ctrl = controller_tuning(self.config, self.params)
        self._send(self._param_value(name, 0), peer=peer)

    # --- targets -------------------------------------------------------------------------------------

    def _on_attitude_target(self, msg) -> None:
        if self.mode not in modes.GUIDED_MODES:
            return
        try:
            sp = guided.attitude_target(msg, self.time_s, self.params)
        except guided.StopGuided:
            self._guided_stop()
            return
        if sp is None:
            return
        self.attitude_targets += 1
        limit_deg = self.params["ANGLE_MAX"] / 100.0 + LEAN_COUNT_TOLERANCE_DEG
        if sp.q_enu_flu is not None and guided.tilt_deg(sp.q_enu_flu) > limit_deg:
            self.lean_over_limit += 1
        if self._submode != "angle":
            self._vz_int = 0.0
        self._submode = "angle"
        self._angle_sp = sp

    def _on_position_target(self, msg) -> None:
        # GUIDED_NOGPS: the handler only updates the inactive GUIDED object; nothing follows it.
        if self.mode != modes.GUIDED:
            return
        if msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED:
            # LOCAL_OFFSET_NED / BODY_NED / BODY_OFFSET_NED are not simulated; any other frame stops (init(true)).
            if msg.coordinate_frame not in (7, 8, 9):
                self._guided_stop()
            return
        mask = int(msg.type_mask)
        pos_used, vel_used, acc_used = (not mask & 7 == 7), (not mask & 56 == 56), (not mask & 448 == 448)
        if not (pos_used or vel_used or acc_used):
            self._guided_stop()     # e.g. yaw alone
            return
        vel_acc = [msg.vx, msg.vy, msg.vz] * vel_used + [msg.afx, msg.afy, msg.afz] * acc_used
        if any(not math.isfinite(v) or abs(v) > 1000.0 for v in vel_acc):
            self._guided_stop()
            return
        try:
            sp = setpoints.position_target(msg, self.time_s, float(yaw_from_quat_enu_flu(self.quad.state.q_enu_flu)))
        except setpoints.SetpointOutOfLimits:
            self.setpoints_rejected += 1
            return
        if sp is None:
            return
        if self.land_complete:
            self.targets_ignored_landed += 1
        self._submode = "pos"   # (a take-off not yet off the ground is cancelled: it stays landed)
        self._pos_sp = sp
        self._hold_pos = None

    # --- control -------------------------------------------------------------------------------------

    def _control(self, dt: float):
        zero = (0.0, 0.0, 0.0)
        if not self.armed or self.crash is not None:
            self._rates_sp_flu, self._thrust_sp = zero, 0.0
            return zero, 0.0
        st = self.quad.state
        nan3 = (math.nan, math.nan, math.nan)
        rates, thrust = zero, 0.0       # motors at ground idle
        if self.mode == modes.GUIDED and self._submode == "takeoff":
            if self.time_s - self._takeoff_t0_s < TAKEOFF_SPOOL_S:
                thrust = 0.0
            else:
                self.land_complete = False
                target = (self._takeoff_xy[0], self._takeoff_xy[1], self._takeoff_z_m)
                rates, thrust = self._posvel_control(st, dt, target, nan3, nan3, self._hold_yaw, math.nan)
                if abs(float(st.pos_enu_m[2]) - self._takeoff_z_m) < TAKEOFF_DONE_M:
                    self._submode = "pos"
                    self._hold_pos = target
        elif self.mode in modes.GUIDED_MODES and self._submode == "angle":
            rates, thrust = self._angle_control(st, dt)
        elif self.land_complete:
            pass    # make_safe_ground_handling(): targets ignored, motors at ground idle (LAND: about to disarm)
        elif self.mode == modes.GUIDED and self._pos_sp is not None and not self._velocity_timed_out():
            sp = self._pos_sp
            rates, thrust = self._posvel_control(st, dt, sp.pos_enu_m, sp.vel_enu_m_s, sp.acc_enu_m_s2,
                                                 sp.yaw_enu_rad, sp.yaw_rate_enu_rad_s)
        elif self.mode == modes.LAND:
            hold = self._hold_point(st)
            vz = -self._land_speed_m_s(st)
            pos, vel = ((hold[0], hold[1], math.nan), (math.nan, math.nan, vz)) if hold is not None else (
                nan3, (0.0, 0.0, vz))
            rates, thrust = self._posvel_control(st, dt, pos, vel, nan3, self._hold_yaw, math.nan)
        elif self.mode in (modes.GUIDED, modes.LOITER, modes.BRAKE):
            # GUIDED with no (or a timed-out velocity) target, LOITER, BRAKE: brake, then hold where it stopped.
            hold = self._hold_point(st)
            if hold is None:
                rates, thrust = self._posvel_control(st, dt, nan3, zero, nan3, self._hold_yaw, math.nan)
            else:
                rates, thrust = self._posvel_control(st, dt, hold, nan3, nan3, self._hold_yaw, math.nan)
        # STABILIZE: the pilot's throttle (SITL's default RC: low) -> motors at idle
        self._rates_sp_flu, self._thrust_sp = rates, thrust
        return rates, thrust

    def _velocity_timed_out(self) -> bool:
        """Velocity/acceleration targets end after GUID_TIMEOUT (the copter brakes and hovers); position targets
        never time out."""
        sp = self._pos_sp
        has_pos = any(v == v for v in sp.pos_enu_m)
        timed_out = not has_pos and self.time_s - sp.t_s > guided.guid_timeout_s(self.params)
        if timed_out:
            self._pos_sp = None
        return timed_out

    def _angle_control(self, st, dt: float):
        """angle_control_run(): the attitude or rates target with a climb rate (or thrust); after GUID_TIMEOUT level
        at the current yaw with zero climb rate; on the ground a positive climb demand takes off, any other waits at
        ground idle."""
        sp = self._angle_sp
        if sp is not None and self.time_s - sp.t_s > guided.guid_timeout_s(self.params):
            sp = self._angle_sp = None
        if self.land_complete:
            if sp is None or not sp.wants_climb:
                return (0.0, 0.0, 0.0), 0.0
            self.land_complete = False
            self._vz_int = 0.0
        if sp is None:      # level at the current yaw target, hold altitude
            q_sp = tuple(quat_from_yaw_enu(self._hold_yaw).tolist())
            rates = attitude_control(self._ctrl, st.q_enu_flu.tolist(), q_sp, None)
            climb, thrust_cmd = 0.0, math.nan
            self._q_sp = q_sp
        else:
            if sp.q_enu_flu is not None:
                rates = attitude_control(self._ctrl, st.q_enu_flu.tolist(), sp.q_enu_flu, sp.rates_flu_rad_s)
                self._q_sp = sp.q_enu_flu
                self._hold_yaw = float(yaw_from_quat_enu_flu(sp.q_enu_flu))
            else:
                rates = sp.rates_flu_rad_s
                self._hold_yaw = float(yaw_from_quat_enu_flu(st.q_enu_flu))
            climb, thrust_cmd = sp.climb_rate_m_s, sp.thrust
        if math.isnan(thrust_cmd):
            thrust, self._vz_int = guided.climb_rate_thrust(self.config.airframe, st, climb, self._vz_int, dt)
        else:
            thrust = min(max(thrust_cmd, 0.0), 1.0)
        return rates, thrust

    def _land_speed_m_s(self, st) -> float:
        """LAND: LAND_SPEED_HIGH (or WPNAV_SPEED_DN when 0) above LAND_ALT_LOW, LAND_SPEED below."""
        height_cm = (float(st.pos_enu_m[2]) - float(self.home_enu_m[2])) * 100.0
        if height_cm > self.params["LAND_ALT_LOW"]:
            high = self.params["LAND_SPEED_HIGH"] or self.params["WPNAV_SPEED_DN"]
            return high / 100.0
        return self.params["LAND_SPEED"] / 100.0

    def _posvel_control(self, st, dt: float, pos_sp, vel_ff, acc_ff, yaw_sp: float, yaw_rate_sp: float,
                        vz_limits=None):
        out = posvel_control(self._ctrl, self.config.airframe, st, dt, pos_sp, vel_ff, acc_ff, yaw_sp, yaw_rate_sp,
                             self._vel_int, self._hold_yaw, vz_limits)
        self._vel_int, self._hold_yaw = list(out.vel_int), out.hold_yaw_enu_rad
        self._q_sp, self._att_target_mask = out.q_sp_enu_flu, 0
        return out.rates_flu_rad_s, out.thrust_norm

    # --- after each physics step ----------------------------------------------------------------------

    def _after_physics(self, dt: float) -> None:
        quad = self.quad
        t = self.time_s
        self._battery_used_mah += (messages.BATTERY_IDLE_AMPS + messages.BATTERY_AMPS_PER_NEWTON * quad.thrust_n) * dt / 3.6
        if quad.crash is not None and self.crash is None:
            self.crash = quad.crash
            self.armed = False
            self.land_complete = True
            self.statustext(mavlink.MAV_SEVERITY_EMERGENCY, "Crash: " + self.crash.describe())
            if self.on_crash is not None:
                self.on_crash(self.crash)
        if self.crash is not None:
            return
        # Land detector: ground contact with a small vertical speed held LAND_DETECT_S.
        if quad.on_ground and abs(float(quad.state.vel_enu_m_s[2])) < LAND_DETECT_VZ_M_S:
            if self._ground_contact_since_s is None:
                self._ground_contact_since_s = t
            taking_off = self._submode == "takeoff" or (self._submode == "angle" and self._angle_sp is not None
                                                        and self._angle_sp.wants_climb)
            if (not self.land_complete and not taking_off and t - self._ground_contact_since_s >= LAND_DETECT_S):
                self.land_complete = True
                self._idle_landed_since_s = t
        else:
            self._ground_contact_since_s = None
        self.landed_state = modes.landed_state(self.land_complete, self.mode, self._submode == "takeoff"
                                               and self.mode == modes.GUIDED)
        if not self.armed:
            return
        idle = self.land_complete and self._thrust_sp == 0.0 and self._submode != "takeoff"
        if not idle:
            self._idle_landed_since_s = None
            return
        if self._idle_landed_since_s is None:
            self._idle_landed_since_s = t
        if self.mode == modes.LAND:
            self._disarm("LANDED")      # LAND disarms as soon as it lands, without DISARM_DELAY
        elif self.params["DISARM_DELAY"] > 0 and t - self._idle_landed_since_s >= self.params["DISARM_DELAY"]:
            self._disarm("DISARMDELAY")

    # --- telemetry ----------------------------------------------------------------------------------

    def _make_streams(self) -> StreamSchedule:
        m = mavlink
        t = self._telemetry
        table = [
            (m.MAVLINK_MSG_ID_HEARTBEAT, 1.0, lambda: m.MAVLink_heartbeat_message(
                m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_ARDUPILOTMEGA, modes.base_mode(self.mode, self.armed),
                int(self.mode), self.system_status, 3)),
            # Every other stream is off until REQUEST_DATA_STREAM or SET_MESSAGE_INTERVAL asks for it.
            (m.MAVLINK_MSG_ID_ATTITUDE, 0.0, lambda: messages.attitude(t())),
            (m.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 0.0, lambda: messages.attitude_quaternion(t())),
            (m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 0.0, lambda: messages.global_position_int(t(), self.home_enu_m[2])),
            (m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0.0, lambda: messages.local_position_ned(t())),
            (m.MAVLINK_MSG_ID_VFR_HUD, 0.0, lambda: messages.vfr_hud(t(), self._thrust_sp)),
            (m.MAVLINK_MSG_ID_ATTITUDE_TARGET, 0.0, lambda: messages.attitude_target(
                t().boot_ms, self._att_target_mask, self._q_sp, self._rates_sp_flu, self._thrust_sp)),
            (m.MAVLINK_MSG_ID_SYS_STATUS, 0.0, lambda: messages.sys_status(*self._battery())),
            (m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 0.0, lambda: messages.extended_sys_state(self.landed_state)),
            (m.MAVLINK_MSG_ID_HOME_POSITION, 0.0, lambda: messages.home_position(self.home_enu_m, self.home_yaw_enu_rad)),
            (m.MAVLINK_MSG_ID_BATTERY_STATUS, 0.0,
             lambda: messages.battery_status(*self._battery(), self._battery_used_mah)),
        ]
        return StreamSchedule(table, self._steps_per_tick * self._pdt)
