"""ArduCopter GUIDED / GUIDED_NOGPS targets as pure functions: SET_ATTITUDE_TARGET read as ArduCopter reads it
(GCS_Mavlink.cpp `handle_message_set_attitude_target()`, mode_guided.cpp `angle_control_run()`), the thrust
field's climb-rate mapping, GUID_TIMEOUT, and the vertical loop that holds a climb rate at any attitude."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from mavrl_deploy.config import AirframeConfig
from mavrl_deploy.frames import quat_frd_ned_to_flu_enu, rates_frd_to_flu
from sim_bridge.ardupilot.params import GUID_OPTIONS_THRUST_AS_THRUST
from sim_bridge.quadrotor import GRAVITY_M_S2, newton_to_thrust_norm

# The quaternion must be unit length within this, otherwise the message is dropped.
UNIT_QUAT_TOLERANCE = 1e-3
# GUID_TIMEOUT's floor (`get_timeout_ms()`).
GUID_TIMEOUT_FLOOR_S = 0.1
# Vertical velocity loop (P, I) of the climb-rate hold; ArduCopter's PSC_VELZ_* differ, the behaviour (a held
# climb rate) does not.
VZ_P, VZ_I, VZ_I_LIMIT = 4.0, 2.0, 2.0


class StopGuided(Exception):
    """The message makes ArduCopter call mode_guided.init(true): stop and hold (4.6: partial rate-ignore bits)."""


@dataclass(frozen=True)
class AngleTarget:
    """The GUIDED angle-submode target: an attitude (or body rates) plus a climb rate or a thrust."""

    t_s: float
    q_enu_flu: tuple | None                 # None: body rates only
    rates_flu_rad_s: tuple                  # rates mode: the rates; attitude mode: feed-forward
    climb_rate_m_s: float                   # climb-rate mode (ENU up +); NaN in thrust mode
    thrust: float                           # thrust mode (GUID_OPTIONS bit 3); NaN in climb-rate mode

    @property
    def wants_climb(self) -> bool:
        """A positive climb demand (thrust > 0.5 as climb rate, > 0 as thrust): what lifts a landed copter off."""
        return self.climb_rate_m_s > 0.0 if math.isnan(self.thrust) else self.thrust > 0.0


def guid_timeout_s(prm: Mapping[str, float]) -> float:
    return max(float(prm["GUID_TIMEOUT"]), GUID_TIMEOUT_FLOOR_S)


def thrust_as_thrust(prm: Mapping[str, float]) -> bool:
    return bool(int(prm["GUID_OPTIONS"]) & GUID_OPTIONS_THRUST_AS_THRUST)


def climb_rate_from_thrust(thrust: float, prm: Mapping[str, float]) -> float:
    """Climb-rate mode: thrust clamped to 0..1; 0.5 -> 0, above -> up to WPNAV_SPEED_UP, below -> down to
    WPNAV_SPEED_DN (m/s, up +)."""
    t = min(max(thrust, 0.0), 1.0)
    if t >= 0.5:
        return (t - 0.5) * 2.0 * prm["WPNAV_SPEED_UP"] / 100.0
    return -(0.5 - t) * 2.0 * prm["WPNAV_SPEED_DN"] / 100.0


def attitude_target(msg, t_s: float, prm: Mapping[str, float]) -> AngleTarget | None:
    """SET_ATTITUDE_TARGET -> AngleTarget, or None for a message ArduCopter drops; raises StopGuided where it
    stops instead."""
    mask = int(msg.type_mask)
    if mask & 64:  # THROTTLE_IGNORE: silently dropped (4.4-4.6)
        return None
    rate_bits = [bool(mask & b) for b in (1, 2, 4)]
    if any(rate_bits) and not all(rate_bits) and mask & 128:
        raise StopGuided("partial body-rate ignore bits")       # 4.6: rates are all or none
    thrust = float(msg.thrust)
    if not math.isfinite(thrust):
        return None
    raw = (float(msg.body_roll_rate), float(msg.body_pitch_rate), float(msg.body_yaw_rate))
    if not all(rate_bits) and not all(math.isfinite(v) for v in raw):
        return None
    rates_frd = np.array([0.0 if rate_bits[i] else raw[i] for i in range(3)])
    rates_flu = tuple(rates_frd_to_flu(rates_frd).tolist())
    q_enu_flu = None
    if not mask & 128:
        q = np.asarray(msg.q, dtype=float)
        if not np.all(np.isfinite(q)) or abs(float(np.linalg.norm(q)) - 1.0) > UNIT_QUAT_TOLERANCE:
            return None
        q_enu_flu = tuple(quat_frd_ned_to_flu_enu(q).tolist())
    if thrust_as_thrust(prm):
        return AngleTarget(t_s, q_enu_flu, rates_flu, math.nan, min(max(thrust, -1.0), 1.0))
    return AngleTarget(t_s, q_enu_flu, rates_flu, climb_rate_from_thrust(thrust, prm), math.nan)


def tilt_deg(q_enu_flu) -> float:
    """Angle of the body z axis from vertical (deg)."""
    w, x, y, _ = q_enu_flu
    cz = 1.0 - 2.0 * (x * x + y * y)
    return math.degrees(math.acos(min(max(cz, -1.0), 1.0)))


def climb_rate_thrust(airframe: AirframeConfig, st, vz_sp_m_s: float, vz_int: float, dt: float) -> tuple[float, float]:
    """Normalised thrust that holds the climb rate vz_sp (ENU up +) at the vehicle's present tilt, and the
    integrator after this tick."""
    err = vz_sp_m_s - float(st.vel_enu_m_s[2])
    vz_int = min(max(vz_int + err * dt, -VZ_I_LIMIT), VZ_I_LIMIT)
    az = VZ_P * err + VZ_I * vz_int
    w, x, y, _ = st.q_enu_flu.tolist()
    cos_tilt = max(1.0 - 2.0 * (x * x + y * y), 0.5)
    thrust_n = airframe.mass_kg * max(GRAVITY_M_S2 + az, 0.0) / cos_tilt
    return float(newton_to_thrust_norm(airframe, thrust_n)), vz_int
