"""The policy's state-and-goal vector x_t (paper Eq. 4) in our frames; one pure function for training, sim and flight.

x_t = [ln(d_hor + 1), v_hor, beta', d_z, v_z, chi', psi] with
- d = goal - position in world ENU; d_hor = |d_xy|; d_z = d[2] (positive when the goal is above);
- beta' = atan2(d_y, d_x): the drone-to-goal direction in the world, measured like psi (from +x east, CCW);
- v = velocity in the heading frame (yaw-only FLU: x along the heading, y left, z up); v_hor = |v_xy|,
  v_z = v[2]; chi' = atan2(v_y, v_x): the velocity direction in the heading frame (0 = flying forward,
  +pi/2 = flying left);
- psi = ENU yaw wrapped to [-pi, pi).
So chi' + psi - beta' (wrapped) is the angle between the world velocity and the goal direction (Eq. 5).
The reference code used an "RFU" world with yaw 0 facing +y; we train our own model, so XT_VERSION names
this definition and is stored in every checkpoint.
"""

from __future__ import annotations

import numpy as np

from mavrl_deploy.frames import world_to_heading, wrap_angle

XT_VERSION = "mavrl-xt-enu-heading-v1"
XT_FIELDS = ("log_d_hor", "v_hor_m_s", "beta_prime_rad", "d_z_m", "v_z_m_s", "chi_prime_rad", "psi_rad")
STATE_DIM = len(XT_FIELDS)


def compute_x_t(pos_enu_m: np.ndarray, vel_heading_m_s: np.ndarray, yaw_enu_rad: np.ndarray | float,
                goal_enu_m: np.ndarray) -> np.ndarray:
    """x_t (..., 7) float64 from position (..., 3) ENU, velocity (..., 3) in the heading frame, yaw (...) and goal (..., 3)."""
    pos = np.asarray(pos_enu_m, dtype=np.float64)
    vel = np.asarray(vel_heading_m_s, dtype=np.float64)
    goal = np.asarray(goal_enu_m, dtype=np.float64)
    if pos.shape[-1] != 3 or vel.shape[-1] != 3 or goal.shape[-1] != 3:
        raise ValueError(f"compute_x_t: position, velocity and goal must end in 3 (x, y, z); got {pos.shape}, "
                         f"{vel.shape}, {goal.shape}")
    d = goal - pos
    yaw = np.broadcast_to(np.asarray(yaw_enu_rad, dtype=np.float64), d.shape[:-1])
    d_hor = np.hypot(d[..., 0], d[..., 1])
    v_hor = np.hypot(vel[..., 0], vel[..., 1])
    out = np.stack(
        [
            np.log(d_hor + 1.0),
            v_hor,
            np.arctan2(d[..., 1], d[..., 0]),
            d[..., 2],
            vel[..., 2] * np.ones_like(d_hor),
            np.arctan2(vel[..., 1], vel[..., 0]),
            wrap_angle(yaw),
        ],
        axis=-1,
    )
    return out


def compute_x_t_from_world_velocity(pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray, yaw_enu_rad: np.ndarray | float,
                                    goal_enu_m: np.ndarray) -> np.ndarray:
    """x_t from a world ENU velocity (what the flight estimator has): rotated into the heading frame first."""
    return compute_x_t(pos_enu_m, world_to_heading(vel_enu_m_s, yaw_enu_rad), yaw_enu_rad, goal_enu_m)


def heading_error_rad(x_t: np.ndarray) -> np.ndarray:
    """|chi' + psi - beta'| wrapped to [0, pi]: world velocity direction vs goal direction (paper Eq. 5, lambda_b term)."""
    x = np.asarray(x_t, dtype=np.float64)
    return np.abs(wrap_angle(x[..., 5] + x[..., 6] - x[..., 2]))
