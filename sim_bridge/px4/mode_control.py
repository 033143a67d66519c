"""What each PX4 mode flies: the setpoint (offboard) or the hold, take-off and landing targets, through the
pure controllers (controllers.py). `Px4ModeControl` is a part of `SimAutopilot`, on its state."""

from __future__ import annotations

import math

import numpy as np

from sim_bridge.px4 import manual
from sim_bridge.px4.controllers import attitude_control, posvel_control
from sim_bridge.px4.modes import (
    LANDED_ON_GROUND,
    MODE_LAND,
    MODE_LOITER,
    MODE_OFFBOARD,
    MODE_POSCTL,
    MODE_TAKEOFF,
)

# Hold modes brake to below this speed before latching the hold point (PX4's braking in position mode).
HOLD_LATCH_SPEED_M_S = 0.3


class Px4ModeControl:
    """The mode's rate and thrust command for the next tick (`_control`)."""

    def _control(self, dt: float) -> tuple[tuple[float, float, float], float]:
        """Rate setpoint (FLU) and normalised thrust for the next tick."""
        zero = (0.0, 0.0, 0.0)
        if not self.armed or self.crash is not None:
            self._rates_sp_flu, self._thrust_sp = zero, 0.0
            return zero, 0.0
        landed = self.landed_state == LANDED_ON_GROUND
        nan3 = (math.nan, math.nan, math.nan)
        if self.mode == MODE_OFFBOARD:
            sp = self._setpoint
            if sp is None or not self.offboard_signal_ok():
                rates, thrust = zero, (0.0 if landed else self.config.airframe.hover_thrust)
            elif sp.kind == "rates":
                self._att_target_mask = 128
                rates, thrust = sp.rates_flu_rad_s, sp.thrust_norm
            elif sp.kind == "attitude":
                self._att_target_mask = 0
                self._q_sp = sp.q_enu_flu
                rates = attitude_control(self.params, self.quad.state.q_enu_flu.tolist(), sp.q_enu_flu,
                                         sp.rates_flu_rad_s)
                thrust = sp.thrust_norm
            else:
                rates, thrust = self._posvel_control(self.quad.state, dt, sp.pos_enu_m, sp.vel_enu_m_s, sp.acc_enu_m_s2,
                                                     sp.yaw_enu_rad, sp.yaw_rate_enu_rad_s)
        elif self.mode == MODE_POSCTL and not (sticks := manual.position_mode_setpoint(
                self._sticks, self.time_s, self._hold_yaw, self.params)).centred and (not landed or sticks.wants_takeoff):
            # The pilot's sticks: velocity per deflected axis, the others held where they are.
            st = self.quad.state
            if self._hold_pos is None:
                self._hold_pos = tuple(st.pos_enu_m.tolist())
            vel = sticks.vel_enu_m_s
            pos = tuple(math.nan if vel[i] == vel[i] else self._hold_pos[i] for i in range(3))
            self._hold_pos = tuple(float(st.pos_enu_m[i]) if vel[i] == vel[i] else self._hold_pos[i] for i in range(3))
            self._hold_yaw += sticks.yaw_rate_enu_rad_s * dt
            rates, thrust = self._posvel_control(st, dt, pos, vel, nan3, self._hold_yaw, math.nan)
            self._stick_hold_stale = True
        elif landed and self.mode != MODE_TAKEOFF:
            rates, thrust = zero, 0.0  # armed on the ground: motors at idle, no take-off
        elif self.mode == MODE_TAKEOFF:
            st = self.quad.state
            target = (self._takeoff_xy[0], self._takeoff_xy[1], self.home_enu_m[2] + self._takeoff_alt_m)
            vz_max = self.params["MPC_TKO_SPEED"]
            rates, thrust = self._posvel_control(st, dt, target, nan3, nan3, self._hold_yaw, math.nan,
                                                 vz_limits=(-vz_max, vz_max))
            if abs(st.pos_enu_m[2] - target[2]) < 0.15 and abs(st.vel_enu_m_s[2]) < 0.3:
                self._enter_mode(MODE_LOITER)
        elif self.mode == MODE_LAND:
            st = self.quad.state
            hold = self._hold_point(st)
            vz = -self.params["MPC_LAND_SPEED"]
            if hold is not None:
                pos, vel = (hold[0], hold[1], math.nan), (math.nan, math.nan, vz)
            else:
                pos, vel = nan3, (0.0, 0.0, vz)
            rates, thrust = self._posvel_control(st, dt, pos, vel, nan3, self._hold_yaw, math.nan)
        else:  # POSCTL and AUTO.LOITER: brake, then hold the point where it stopped
            st = self.quad.state
            if self._stick_hold_stale:   # sticks just centred: brake first, then latch the new hold point (PX4)
                self._hold_pos = None
                self._stick_hold_stale = False
            hold = self._hold_point(st)
            if hold is None:
                rates, thrust = self._posvel_control(st, dt, nan3, zero, nan3, self._hold_yaw, math.nan)
            else:
                rates, thrust = self._posvel_control(st, dt, hold, nan3, nan3, self._hold_yaw, math.nan)
        self._rates_sp_flu, self._thrust_sp = rates, thrust
        return rates, thrust

    def _hold_point(self, st) -> tuple[float, float, float] | None:
        if self._hold_pos is None and float(np.linalg.norm(st.vel_enu_m_s)) < HOLD_LATCH_SPEED_M_S:
            self._hold_pos = tuple(st.pos_enu_m.tolist())
        return self._hold_pos

    def _posvel_control(self, st, dt: float, pos_sp, vel_ff, acc_ff, yaw_sp: float, yaw_rate_sp: float,
                        vz_limits: tuple[float, float] | None = None) -> tuple[tuple[float, float, float], float]:
        """controllers.posvel_control on this autopilot's parameters, integrator and held yaw."""
        out = posvel_control(self.params, self.config.airframe, st, dt, pos_sp, vel_ff, acc_ff, yaw_sp, yaw_rate_sp,
                             self._vel_int, self._hold_yaw, vz_limits)
        self._vel_int, self._hold_yaw = list(out.vel_int), out.hold_yaw_enu_rad
        self._q_sp, self._att_target_mask = out.q_sp_enu_flu, 0
        return out.rates_flu_rad_s, out.thrust_norm

