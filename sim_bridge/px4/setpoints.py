"""Offboard setpoints: SET_ATTITUDE_TARGET and SET_POSITION_TARGET_LOCAL_NED read into ENU/FLU records.

Pure functions: each returns the new `Setpoint`, or None for a message PX4 would ignore
(`position_target` raises SetpointOutOfLimits for an infinite or huge field, which the caller counts).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from mavrl_deploy.frames import ned_to_enu, quat_frd_ned_to_flu_enu, rates_frd_to_flu, yaw_ned_to_enu
from sim_bridge.px4.fastframes import M_FRD_FLU, apply

# An offboard position/velocity setpoint field beyond these is not a setpoint (a local frame spans kilometres; no
# multirotor flies 1 km/s): the message is ignored, as one whose fields PX4 finds invalid.
SETPOINT_LIMITS = {"pos_m": 1.0e5, "vel_m_s": 1.0e3, "acc_m_s2": 1.0e3, "yaw_rad": 1.0e3}


class SetpointOutOfLimits(ValueError):
    """A setpoint field is infinite or beyond SETPOINT_LIMITS: the whole message is no setpoint."""


@dataclass(frozen=True)
class Setpoint:
    """The last offboard setpoint, already in ENU/FLU."""

    kind: str                                  # "rates", "attitude", "posvel"
    t_s: float
    rates_flu_rad_s: tuple | None = None       # rates mode; attitude mode: feed-forward (NaN = none)
    thrust_norm: float = 0.0
    q_enu_flu: tuple | None = None
    pos_enu_m: tuple | None = None             # NaN per axis = not controlled
    vel_enu_m_s: tuple | None = None
    acc_enu_m_s2: tuple | None = None
    yaw_enu_rad: float = math.nan
    yaw_rate_enu_rad_s: float = math.nan
    type_mask: int = 0


def attitude_target(msg, t_s: float, prm: Mapping[str, float], previous_thrust_norm: float) -> Setpoint | None:
    """SET_ATTITUDE_TARGET: type_mask bits 1/2/4 ignore a body rate, 64 the thrust, 128 the attitude.
    `previous_thrust_norm` is what an ignored thrust keeps (the last setpoint's, or hover)."""
    mask = msg.type_mask
    ignore = (bool(mask & 1), bool(mask & 2), bool(mask & 4))
    thrust = msg.thrust
    if mask & 64:
        thrust = previous_thrust_norm
    if not math.isfinite(thrust):
        return None
    thrust = min(max(thrust, 0.0), 1.0)
    lim = (math.radians(prm["MC_ROLLRATE_MAX"]), math.radians(prm["MC_PITCHRATE_MAX"]),
           math.radians(prm["MC_YAWRATE_MAX"]))
    raw = (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate)
    if mask & 128:  # body rates + thrust, the OFFBOARD mode the flight daemon uses: floats, no numpy
        if all(ignore) or not all(ignore[i] or math.isfinite(raw[i]) for i in range(3)):
            return None  # PX4 needs at least one (finite) rate when the attitude is ignored
        rates_frd = [0.0 if ignore[i] else min(max(raw[i], -lim[i]), lim[i]) for i in range(3)]
        return Setpoint("rates", t_s, rates_flu_rad_s=tuple(apply(M_FRD_FLU, rates_frd)), thrust_norm=thrust,
                        type_mask=mask)
    q = np.asarray(msg.q, dtype=float)
    if not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1.0) > 0.1:
        return None
    ff_frd = np.array([math.nan if ignore[i] or not math.isfinite(raw[i]) else min(max(raw[i], -lim[i]), lim[i])
                       for i in range(3)])
    return Setpoint("attitude", t_s, rates_flu_rad_s=tuple(rates_frd_to_flu(ff_frd).tolist()),
                    thrust_norm=thrust, q_enu_flu=tuple(quat_frd_ned_to_flu_enu(q).tolist()), type_mask=mask)


def position_target(msg, t_s: float, vehicle_yaw_enu_rad: float) -> Setpoint | None:
    """SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED or BODY_NED (rotated by the vehicle's yaw)."""
    mask = msg.type_mask
    if msg.coordinate_frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED):
        return None

    def vec(values, bits):
        v = np.array(values, dtype=float)
        v[[bool(mask & b) for b in bits]] = math.nan
        return v

    pos_ned = vec((msg.x, msg.y, msg.z), (1, 2, 4))
    vel_ned = vec((msg.vx, msg.vy, msg.vz), (8, 16, 32))
    acc_ned = vec((msg.afx, msg.afy, msg.afz), (64, 128, 256))
    if np.all(np.isnan(pos_ned)) and np.all(np.isnan(vel_ned)) and np.all(np.isnan(acc_ned)):
        return None
    yaw_fields = (msg.yaw if not mask & 1024 else math.nan, msg.yaw_rate if not mask & 2048 else math.nan)
    for values, limit in ((pos_ned, SETPOINT_LIMITS["pos_m"]), (vel_ned, SETPOINT_LIMITS["vel_m_s"]),
                          (acc_ned, SETPOINT_LIMITS["acc_m_s2"]), (yaw_fields, SETPOINT_LIMITS["yaw_rad"])):
        bad = [v for v in values if not math.isnan(v) and not abs(v) <= limit]
        if bad:  # NaN is "not set" (PX4); inf or huge is no setpoint at all
            raise SetpointOutOfLimits(f"SET_POSITION_TARGET_LOCAL_NED: {bad[0]} is beyond {limit:g}")
    pos, vel, acc = ned_to_enu(pos_ned), ned_to_enu(vel_ned), ned_to_enu(acc_ned)
    if msg.coordinate_frame == mavlink.MAV_FRAME_BODY_NED:
        # PX4: BODY_NED velocities/accelerations are in the yaw-rotated frame (x forward, y right, z down).
        yaw = vehicle_yaw_enu_rad
        c, s = math.cos(yaw), math.sin(yaw)

        def rot(v_ned_body):
            fwd, right, down = v_ned_body
            return np.array([c * fwd + s * right, s * fwd - c * right, -down])

        vel, acc = rot(vel_ned), rot(acc_ned)
        pos = np.full(3, math.nan)
    yaw = yaw_ned_to_enu(msg.yaw) if not mask & 1024 and math.isfinite(msg.yaw) else math.nan
    yaw_rate = -msg.yaw_rate if not mask & 2048 and math.isfinite(msg.yaw_rate) else math.nan
    return Setpoint("posvel", t_s, pos_enu_m=tuple(pos.tolist()), vel_enu_m_s=tuple(vel.tolist()),
                    acc_enu_m_s2=tuple(acc.tolist()), yaw_enu_rad=yaw, yaw_rate_enu_rad_s=yaw_rate, type_mask=mask)
