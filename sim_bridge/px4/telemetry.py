"""The simulated PX4's telemetry streams on its state: `Px4Telemetry` (a part of `SimAutopilot`) ties the
pure message builders (messages.py) to the stream schedule (streams.py)."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from sim_bridge.px4 import messages
from sim_bridge.px4.messages import TelemetryView, telemetry_view
from sim_bridge.px4.streams import StreamSchedule


class Px4Telemetry:
    """Which message each stream sends, and sending what is due."""

    def _make_streams(self) -> StreamSchedule:
        r = self.config.sim.telemetry_rate_hz
        m = mavlink
        table = [
            (m.MAVLINK_MSG_ID_HEARTBEAT, 1.0, lambda: messages.heartbeat(self.mode, self.armed, self.system_status)),
            (m.MAVLINK_MSG_ID_ATTITUDE, 2.0 * r, lambda: messages.attitude(self._telemetry())),
            (m.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, r, lambda: messages.attitude_quaternion(self._telemetry())),
            (m.MAVLINK_MSG_ID_HIGHRES_IMU, r, self._highres_imu),
            (m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, r,
             lambda: messages.global_position_int(self._telemetry(), self.home_enu_m[2])),
            (m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 30.0, lambda: messages.local_position_ned(self._telemetry())),
            (m.MAVLINK_MSG_ID_ODOMETRY, 30.0, lambda: messages.odometry(self._telemetry())),
            (m.MAVLINK_MSG_ID_TIMESYNC, 10.0, lambda: messages.timesync(self.time_s)),
            (m.MAVLINK_MSG_ID_ALTITUDE, 10.0, lambda: messages.altitude(self._telemetry(), self.home_enu_m[2])),
            (m.MAVLINK_MSG_ID_VFR_HUD, 10.0, lambda: messages.vfr_hud(self._telemetry(), self._thrust_sp)),
            (m.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 10.0, self._servo_output_raw),
            (m.MAVLINK_MSG_ID_ATTITUDE_TARGET, 10.0, lambda: messages.attitude_target(
                self._telemetry().boot_ms, self._att_target_mask, self._q_sp, self._rates_sp_flu, self._thrust_sp)),
            (m.MAVLINK_MSG_ID_SYS_STATUS, 5.0, lambda: messages.sys_status(*self._battery())),
            (m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0, lambda: messages.extended_sys_state(self.landed_state)),
            (m.MAVLINK_MSG_ID_HOME_POSITION, 0.5,
             lambda: messages.home_position(self.home_enu_m, self.home_yaw_enu_rad)),
            (m.MAVLINK_MSG_ID_BATTERY_STATUS, 0.5,
             lambda: messages.battery_status(*self._battery(), self._battery_used_mah)),
            (m.MAVLINK_MSG_ID_MISSION_CURRENT, 1.0, self.mission.mission_current),
        ]
        return StreamSchedule(table, self._steps_per_tick * self._pdt)

    def _send_due(self) -> None:
        """Send the streams that are due on this tick (StreamSchedule's grid)."""
        for s in self._streams.due(self.time_s):
            self._send(s.build())

    def _telemetry(self) -> TelemetryView:
        """messages.telemetry_view of the current state, once per physics state (every message of a tick shares it)."""
        st = self.quad.state
        if self._telem is None or self._telem_state is not st:
            self._telem = telemetry_view(st, self.time_s)
            self._telem_state = st
        return self._telem

    def _servo_output_raw(self):
        """The four motors' outputs (quad-x order, as the quadrotor's allocator left them) in PX4's PWM mapping."""
        u = self.quad.newton_to_thrust_norm(4.0 * self.quad.motor_thrusts_n)   # each motor on the collective curve
        return messages.servo_output_raw(self._telemetry().boot_us, messages.motor_pwm_us(self.armed, u))

    def _highres_imu(self):
        t = self._telemetry()
        return messages.highres_imu(t, self._rng.normal(0.0, 1.0, 6).tolist())

    def _battery(self) -> tuple[float, float, float]:
        sim = self.config.sim
        return messages.battery(sim.battery_cells, sim.battery_capacity_mah, self._battery_used_mah, self.quad.thrust_n)

