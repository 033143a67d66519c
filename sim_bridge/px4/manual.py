"""The pilot's sticks (MANUAL_CONTROL from a ground station or joystick) and what PX4's position mode makes of them.

PX4 reads MANUAL_CONTROL as its RC input (COM_RC_IN_MODE): x = pitch stick (+ forward), y = roll stick (+ right),
z = throttle 0..1000 (500 = centre: hold altitude), r = yaw stick (+ clockwise), each per mille. In POSCTL the
sticks command velocities (FlightTaskManualPosition): horizontal MPC_VEL_MANUAL at full deflection in the
heading frame, vertical MPC_Z_VEL_MAX_UP / MPC_Z_VEL_MAX_DN, yaw rate MPC_MAN_Y_MAX, each past the MPC_HOLD_DZ
dead zone; centred sticks brake and hold. On the ground, armed, a throttle above centre is the take-off (PX4's
take-off detection wants an upward velocity setpoint). Sticks older than COM_RC_LOSS_T count as centred.
Pure functions, no socket.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

# PX4 wants an upward velocity setpoint above this before it spools up for a take-off in position mode (m/s).
TAKEOFF_VZ_M_S = 0.3


@dataclass(frozen=True)
class Sticks:
    """One MANUAL_CONTROL, normalised: pitch, roll, yaw in -1..1, throttle in -1..1 (0 = centre)."""

    t_s: float
    pitch: float
    roll: float
    throttle: float
    yaw: float


def sticks_from_manual_control(msg, t_s: float) -> Sticks:
    """PX4's mapping of MANUAL_CONTROL (mavlink_receiver): x, y, r per mille, z 0..1000 onto -1..1, each clamped."""
    def unit(v: float) -> float:
        return min(max(float(v) / 1000.0, -1.0), 1.0)

    throttle = min(max(float(msg.z) / 1000.0, 0.0), 1.0) * 2.0 - 1.0
    return Sticks(t_s, unit(msg.x), unit(msg.y), throttle, unit(msg.r))


def dead_zone(v: float, dz: float) -> float:
    """PX4's math::deadzone: 0 inside +-dz, rescaled to reach +-1 at full deflection."""
    if abs(v) <= dz:
        return 0.0
    return math.copysign((abs(v) - dz) / (1.0 - dz), v)


@dataclass(frozen=True)
class StickSetpoint:
    """What position mode flies: ENU velocity per axis (NaN = hold that axis where it is) and yaw rate."""

    vel_enu_m_s: tuple[float, float, float]
    yaw_rate_enu_rad_s: float

    @property
    def centred(self) -> bool:
        return all(math.isnan(v) for v in self.vel_enu_m_s) and self.yaw_rate_enu_rad_s == 0.0

    @property
    def wants_takeoff(self) -> bool:
        return self.vel_enu_m_s[2] == self.vel_enu_m_s[2] and self.vel_enu_m_s[2] > TAKEOFF_VZ_M_S


CENTRED = StickSetpoint((math.nan, math.nan, math.nan), 0.0)


def position_mode_setpoint(sticks: Sticks | None, now_s: float, yaw_enu_rad: float,
                           prm: Mapping[str, float]) -> StickSetpoint:
    """The velocity and yaw rate PX4's position mode makes of the sticks (CENTRED when none are fresh)."""
    if sticks is None or now_s - sticks.t_s > prm["COM_RC_LOSS_T"]:
        return CENTRED
    dz = prm["MPC_HOLD_DZ"]
    fwd, right = dead_zone(sticks.pitch, dz), dead_zone(sticks.roll, dz)
    up, yaw = dead_zone(sticks.throttle, dz), dead_zone(sticks.yaw, dz)
    vel = [math.nan, math.nan, math.nan]
    if fwd or right:
        v_fwd, v_right = fwd * prm["MPC_VEL_MANUAL"], right * prm["MPC_VEL_MANUAL"]
        c, s = math.cos(yaw_enu_rad), math.sin(yaw_enu_rad)
        vel[0] = c * v_fwd + s * v_right        # right of the heading is heading - 90 deg in ENU
        vel[1] = s * v_fwd - c * v_right
    if up:
        vel[2] = up * (prm["MPC_Z_VEL_MAX_UP"] if up > 0 else prm["MPC_Z_VEL_MAX_DN"])
    return StickSetpoint((vel[0], vel[1], vel[2]), -yaw * math.radians(prm["MPC_MAN_Y_MAX"]))
