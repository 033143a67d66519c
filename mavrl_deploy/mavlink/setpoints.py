"""Setpoints in ENU/FLU -> the fields of SET_ATTITUDE_TARGET and SET_POSITION_TARGET_LOCAL_NED (NED/FRD).

Pure functions, no link: each returns the message's fields, or None when a given value is not finite
(or a quaternion not unit), so that nothing non-finite is ever transmitted.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from mavrl_deploy import frames
from mavrl_deploy.mavlink.wire import mavlink
from mavrl_deploy.records import RateThrustCommand


class AttitudeTargetFields(NamedTuple):
    type_mask: int
    q_ned_frd: list[float]
    rates_frd_rad_s: tuple[float, float, float]


class PositionTargetFields(NamedTuple):
    type_mask: int
    values_ned: list[float]              # x, y, z, vx, vy, vz, afx, afy, afz (0 where ignored)
    yaw_ned_rad: float
    yaw_rate_ned_rad_s: float


def rate_target(cmd: RateThrustCommand) -> AttitudeTargetFields | None:
    """Type_mask 128 (ignore attitude): FRD body rates (the thrust is the dialect's)."""
    rates = np.asarray(cmd.rates_frd_rad_s, dtype=float)
    if rates.shape != (3,) or not np.all(np.isfinite(rates)) or not math.isfinite(cmd.thrust_norm):
        return None
    return AttitudeTargetFields(mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE, [1.0, 0.0, 0.0, 0.0],
                                (float(rates[0]), float(rates[1]), float(rates[2])))


def attitude_target(q_enu_flu: np.ndarray, thrust_norm: float) -> AttitudeTargetFields | None:
    """Type_mask 7 (ignore the body rates): the attitude body FLU -> world ENU, sent as FRD -> NED."""
    q = np.asarray(q_enu_flu, dtype=float)
    if (q.shape != (4,) or not np.all(np.isfinite(q)) or abs(float(np.linalg.norm(q)) - 1.0) > 1e-3
            or not math.isfinite(thrust_norm)):
        return None
    m = mavlink
    mask = (m.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE | m.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
            | m.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE)
    return AttitudeTargetFields(mask, [float(x) for x in frames.quat_flu_enu_to_frd_ned(q)], (0.0, 0.0, 0.0))


def position_target(pos_enu_m=None, vel_enu_m_s=None, accel_enu_m_s2=None, yaw_enu_rad: float | None = None,
                    yaw_rate_enu_rad_s: float | None = None) -> PositionTargetFields | None:
    """MAV_FRAME_LOCAL_NED fields from ENU values; what is None is ignored via type_mask."""
    m = mavlink
    mask = 0
    fields: list[float] = []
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
            return None
        fields.extend(float(x) for x in frames.enu_to_ned(v))
    if yaw_enu_rad is None:
        mask |= m.POSITION_TARGET_TYPEMASK_YAW_IGNORE
        yaw = 0.0
    elif math.isfinite(yaw_enu_rad):
        yaw = frames.yaw_enu_to_ned(yaw_enu_rad)
    else:
        return None
    if yaw_rate_enu_rad_s is None:
        mask |= m.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
        yaw_rate = 0.0
    elif math.isfinite(yaw_rate_enu_rad_s):
        yaw_rate = float(frames.enu_to_ned(np.array([0.0, 0.0, yaw_rate_enu_rad_s]))[2])  # CCW up -> CW down
    else:
        return None
    return PositionTargetFields(mask, fields, yaw, yaw_rate)
