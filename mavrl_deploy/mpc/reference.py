"""Pure math shared by the MPC and the fallback: the reference clipped to what thrust and tilt allow."""

from __future__ import annotations

import logging
import math

import numpy as np

from mavrl_deploy.mpc.layout import GRAVITY_M_S2
from mavrl_deploy.mpc.records import MpcLimits, ShapedReference

log = logging.getLogger(__name__)

# --- pure math shared by the MPC and the fallback ------------------------------------------------------


def rot_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z): scalar code, ~10x cheaper than frames.quat_to_matrix
    for one attitude (the MPC calls it every tick)."""
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def drag_enu(rot: np.ndarray, vel_enu: np.ndarray, drag_per_s: np.ndarray) -> np.ndarray:
    """Drag deceleration R D R^T v in world ENU (linear drag in body axes; subtract it from the acceleration)."""
    return rot @ (drag_per_s * (rot.T @ vel_enu))


def shape_reference(accel_heading_m_s2: np.ndarray, yaw_rate_rad_s: float, q_enu_flu: np.ndarray,
                    vel_enu_m_s: np.ndarray, limits: MpcLimits) -> ShapedReference:
    """Rotate the action to world by the current heading and clip it to what the airframe can fly.

    The thrust vector it needs (acceleration + gravity + drag) is clipped like PX4's position controller
    does: vertical component first into [thrust_min, thrust_max], then the horizontal component to the tilt
    limit and to the thrust left over; the yaw rate to the airframe's yaw-rate limit.
    """
    rot = rot_matrix(q_enu_flu)
    # Heading = yaw of the body x axis (frames.yaw_from_quat_enu_flu): atan2(R10, R00).
    yaw = math.atan2(rot[1, 0], rot[0, 0])
    ah = np.asarray(accel_heading_m_s2, dtype=float)
    c, s = math.cos(yaw), math.sin(yaw)
    a_world = np.array([c * ah[0] - s * ah[1], s * ah[0] + c * ah[1], ah[2]])
    drag = drag_enu(rot, np.asarray(vel_enu_m_s, dtype=float), limits.drag_per_s)
    thrust = a_world + np.array([0.0, 0.0, GRAVITY_M_S2]) + drag
    tz = min(max(thrust[2], limits.thrust_min_m_s2), limits.thrust_max_m_s2)
    txy = thrust[:2]
    txy_norm = float(np.hypot(txy[0], txy[1]))
    txy_max = min(tz * math.tan(limits.tilt_limit_rad), math.sqrt(max(limits.thrust_max_m_s2 ** 2 - tz * tz, 0.0)))
    if txy_norm > txy_max:
        txy = txy * (txy_max / txy_norm)
    shaped = np.array([txy[0], txy[1], tz])
    yaw_rate = min(max(float(yaw_rate_rad_s), -limits.max_yaw_rate_rad_s), limits.max_yaw_rate_rad_s)
    clipped = bool(np.max(np.abs(shaped - thrust)) > 1e-9 or yaw_rate != float(yaw_rate_rad_s))
    accel = shaped - np.array([0.0, 0.0, GRAVITY_M_S2]) - drag
    return ShapedReference(accel, yaw_rate, clipped)


def body_z_rate_for_yaw_rate(rot: np.ndarray, yaw_rate_rad_s: float, rate_y_flu_rad_s: float) -> float:
    """Body z rate that gives the ENU yaw rate psi_dot = (R21 w_y + R22 w_z) / (R21^2 + R22^2)."""
    r21, r22 = rot[2, 1], rot[2, 2]
    if r22 < 0.1:  # near 90 deg tilt the yaw angle is ill-defined: feed the rate through unchanged
        return float(yaw_rate_rad_s)
    return float((yaw_rate_rad_s * (r21 * r21 + r22 * r22) - r21 * rate_y_flu_rad_s) / r22)
