"""The geometric command the MPC falls back to, and the input checks it shares with the controller."""

from __future__ import annotations

import logging
import math

import numpy as np

from mavrl_deploy.config import AirframeConfig, MpcConfig
from mavrl_deploy.frames import rates_flu_to_frd
from mavrl_deploy.mpc.layout import GRAVITY_M_S2
from mavrl_deploy.mpc.limits import mpc_limits, thrust_newton_to_norm
from mavrl_deploy.mpc.records import MpcState
from mavrl_deploy.mpc.reference import body_z_rate_for_yaw_rate, drag_enu, rot_matrix, shape_reference
from mavrl_deploy.records import PolicyAction, RateThrustCommand

log = logging.getLogger(__name__)

def hover_command(airframe: AirframeConfig, stamp_s: float) -> RateThrustCommand:
    """Zero body rates (the rate loop holds the attitude) and hover thrust: the answer without a usable state."""
    return RateThrustCommand(np.zeros(3), float(airframe.hover_thrust), stamp_s)


def valid_quat(q: object) -> np.ndarray | None:
    try:
        arr = np.asarray(q, dtype=float).reshape(4)
    except (TypeError, ValueError):
        return None
    n = math.hypot(*arr.tolist())  # no overflow for huge components; NaN/inf anywhere make n non-finite or inf
    if not (math.isfinite(n) and 0.5 < n < 1.5):
        return None
    return arr / n


def valid_vec3(v: object) -> np.ndarray | None:
    try:
        arr = np.asarray(v, dtype=float).reshape(3)
    except (TypeError, ValueError):
        return None
    return arr if all(map(math.isfinite, arr.tolist())) else None


def valid_action(action: object) -> tuple[np.ndarray, float] | None:
    accel = valid_vec3(getattr(action, "accel_heading_m_s2", None))
    try:
        yaw_rate = float(getattr(action, "yaw_rate_rad_s", math.nan))
    except (TypeError, ValueError):
        return None
    if accel is None or not math.isfinite(yaw_rate):
        return None
    return accel, yaw_rate


def geometric_command(state: MpcState, action: PolicyAction, airframe: AirframeConfig,
                      mpc: MpcConfig | None = None, stamp_s: float = 0.0) -> RateThrustCommand:
    """Closed-form fallback: thrust direction from acceleration + gravity + drag, rates from the tilt error.

    Reduced-attitude control: the body z axis is turned toward the desired thrust direction at
    `fallback_attitude_gain_per_s` rad/s per rad of tilt error (PX4's MC_ROLL_P default), the collective
    thrust is the desired thrust vector projected on the current body z axis (so it does not push sideways
    while tilting), and the yaw rate is fed forward through the body z rate that gives it at this attitude.
    Pure; never raises: a non-finite action is treated as zero acceleration and yaw rate, a non-finite
    velocity as zero, and a non-finite attitude gives zero rates at hover thrust.
    """
    mpc = mpc or MpcConfig()
    limits = mpc_limits(airframe, mpc)
    q = valid_quat(getattr(state, "q_enu_flu", None))
    if q is None:
        return hover_command(airframe, stamp_s)
    vel = valid_vec3(getattr(state, "vel_enu_m_s", None))
    vel = np.zeros(3) if vel is None else vel
    act = valid_action(action)
    accel_h, yaw_rate = (np.zeros(3), 0.0) if act is None else act
    ref = shape_reference(accel_h, yaw_rate, q, vel, limits)
    rot = rot_matrix(q)
    thrust_vec = ref.accel_enu_m_s2 + np.array([0.0, 0.0, GRAVITY_M_S2]) + drag_enu(rot, vel, limits.drag_per_s)
    thrust = min(max(float(thrust_vec @ rot[:, 2]), limits.thrust_min_m_s2), limits.thrust_max_m_s2)
    z_des_body = rot.T @ (thrust_vec / max(float(np.linalg.norm(thrust_vec)), 1e-6))
    tilt_err = math.acos(min(max(float(z_des_body[2]), -1.0), 1.0))
    axis = np.array([-z_des_body[1], z_des_body[0]])
    axis_norm = float(np.linalg.norm(axis))
    rates_xy = np.zeros(2) if axis_norm < 1e-9 else mpc.fallback_attitude_gain_per_s * tilt_err * axis / axis_norm
    rates_xy = np.clip(rates_xy, -limits.max_rate_rad_s, limits.max_rate_rad_s)
    rate_z = body_z_rate_for_yaw_rate(rot, ref.yaw_rate_rad_s, float(rates_xy[1]))
    rate_z = min(max(rate_z, -limits.max_yaw_rate_rad_s), limits.max_yaw_rate_rad_s)
    rates_flu = np.array([rates_xy[0], rates_xy[1], rate_z])
    return RateThrustCommand(rates_flu_to_frd(rates_flu), thrust_newton_to_norm(airframe, limits.mass_kg * thrust), stamp_s)
