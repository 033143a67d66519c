"""Torque authority of an X quadrotor: the angular acceleration its motors can give at a collective thrust.

Four motors, each 0..T_max/4 (`thrust_to_weight` * weight / 4), at `arm_length_m` from the centre. Around a
collective thrust T every motor sits at T/4 and can swing by the headroom h = min(T/4, T_max/4 - T/4) without the
allocator having to change the thrust (PX4's airmode-off allocator cuts thrust, or the torque, when a motor
would leave its range). A roll or pitch torque uses all four motors: tau = 4 h arm sin(45 deg), so the angular
acceleration is 4 h arm sin(45 deg) / J. `[airframe] max_angular_accel_rad_s2`, when measured, replaces the
hover figure and is scaled by the headroom at other thrusts.

The body rates an MPC may command follow from it: the rate loop (first order, time constant tau_w) asks
for (w_cmd - w) / tau_w of angular acceleration, so a rate swing from +max_rate to -max_rate needs
2 max_rate / tau_w, which the airframe must give at hover (`deliverable_rate_rad_s`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mavrl_deploy.config import AirframeConfig
from mavrl_deploy.thrust_curve import thrust_curve_coeffs

GRAVITY_M_S2 = 9.80665
# The share of the motors' headroom an MPC may plan roll and pitch with: the rest is for yaw and for what the
# autopilot's rate loop adds on top of the first-order model (its integrator, its D term, a gain above 1/tau_w).
PLANNED_AUTHORITY_SHARE = 0.7


@dataclass(frozen=True)
class TorqueAuthority:
    """Angular acceleration (rad/s^2) the motors give, per unit of motor headroom, and the motor range."""

    per_headroom_roll_pitch_rad_s2_per_n: float   # alpha = this * headroom_n (the smaller of roll and pitch)
    per_headroom_yaw_rad_s2_per_n: float
    motor_max_n: float                            # one motor's full thrust
    mass_kg: float

    def headroom_n(self, thrust_m_s2: float) -> float:
        """Per-motor swing (N) around a mass-normalised collective thrust that keeps every motor in range."""
        f = 0.25 * self.mass_kg * max(float(thrust_m_s2), 0.0)
        return max(min(f, self.motor_max_n - f), 0.0)

    def roll_pitch_accel_rad_s2(self, thrust_m_s2: float) -> float:
        return self.per_headroom_roll_pitch_rad_s2_per_n * self.headroom_n(thrust_m_s2)

    def yaw_accel_rad_s2(self, thrust_m_s2: float) -> float:
        return self.per_headroom_yaw_rad_s2_per_n * self.headroom_n(thrust_m_s2)


def moment_arm_m(airframe: AirframeConfig) -> float:
    """Roll/pitch moment arm of each motor of an X quad: arm_length_m * sin(45 deg)."""
    return airframe.arm_length_m * math.sqrt(0.5)


def max_thrust_n(airframe: AirframeConfig) -> float:
    a, b = thrust_curve_coeffs(airframe)
    return airframe.mass_kg * GRAVITY_M_S2 * (a + b)


def torque_authority(airframe: AirframeConfig) -> TorqueAuthority:
    """The airframe's torque authority (from its geometry, or its measured hover angular acceleration)."""
    motor_max = 0.25 * max_thrust_n(airframe)
    jx, jy, jz = airframe.inertia_kg_m2
    per_rp = 4.0 * moment_arm_m(airframe) / max(jx, jy)
    hover_headroom = min(0.25 * airframe.mass_kg * GRAVITY_M_S2, motor_max - 0.25 * airframe.mass_kg * GRAVITY_M_S2)
    if airframe.max_angular_accel_rad_s2 > 0.0 and hover_headroom > 0.0:
        per_rp = airframe.max_angular_accel_rad_s2 / hover_headroom
    per_yaw = 4.0 * airframe.yaw_moment_per_thrust_m / jz
    return TorqueAuthority(per_rp, per_yaw, motor_max, airframe.mass_kg)


def hover_angular_accel_rad_s2(airframe: AirframeConfig) -> float:
    """Roll/pitch angular acceleration the motors give around hover."""
    return torque_authority(airframe).roll_pitch_accel_rad_s2(GRAVITY_M_S2)


def deliverable_rate_rad_s(airframe: AirframeConfig, rate_time_constant_s: float) -> float:
    """The largest roll/pitch rate limit whose full swing (+limit to -limit) a first-order rate loop of
    `rate_time_constant_s` flies without asking the motors for more than they give at hover."""
    if rate_time_constant_s <= 0.0:
        return math.inf
    return 0.5 * hover_angular_accel_rad_s2(airframe) * rate_time_constant_s


def rate_step_per_thrust(airframe: AirframeConfig, rate_time_constant_s: float) -> float:
    """k such that a first-order rate loop of `rate_time_constant_s` may be asked for a roll plus pitch rate
    step |d_roll| + |d_pitch| <= k min(T, T_max - T) (T mass-normalised, m/s^2) within the planned share of
    the torque authority (rad/s per m/s^2)."""
    auth = torque_authority(airframe)
    return (PLANNED_AUTHORITY_SHARE * auth.per_headroom_roll_pitch_rad_s2_per_n * 0.25 * airframe.mass_kg
            * rate_time_constant_s)
