"""Body-rate commands as attitude setpoints, so that a setpoint the autopilot holds is a tilt, not a spin.

PX4 keeps executing the last OFFBOARD setpoint for COM_OF_LOSS_T (1 s) after the stream stops, and ArduPilot
for GUID_TIMEOUT (3 s). A held body-rate setpoint keeps the vehicle rotating for that long (2.5 rad/s for 1 s
is 143 degrees: on its back); a held attitude setpoint is one bounded tilt.

The autopilot's attitude loop is proportional: rate = P * angle error, per body axis (PX4 mc_att_control,
MC_ROLL_P / MC_PITCH_P / MC_YAW_P). Setting the target to the current attitude rotated by rate * (1 / P)
makes that loop command the MPC's rate now; half a setpoint period more makes up for the error shrinking while
the vehicle turns towards the target before the next setpoint arrives.
"""

from __future__ import annotations

import math

import numpy as np

from mavrl_deploy import frames


def attitude_lead_s(attitude_p_per_s: tuple[float, float, float], setpoint_period_s: float) -> np.ndarray:
    """Per-axis time (roll, pitch, yaw) by which the rate is integrated into the attitude target."""
    return 1.0 / np.asarray(attitude_p_per_s, dtype=float) + 0.5 * setpoint_period_s


def clamp_tilt_enu_flu(q_enu_flu: np.ndarray, max_tilt_rad: float) -> np.ndarray:
    """The attitude tilted no further than max_tilt_rad from level, the heading kept: a too-steep target is
    rotated back about the horizontal axis perpendicular to its tilt."""
    q = frames.quat_normalize(np.asarray(q_enu_flu, dtype=float))
    w, x, y, z = q.tolist()
    # the body z axis in ENU: the third column of the rotation matrix
    zx, zy, zz = 2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)
    tilt = math.acos(min(max(zz, -1.0), 1.0))
    if tilt <= max_tilt_rad:
        return q
    ax, ay = zy, -zx             # z_body x up: horizontal, perpendicular to the tilt
    norm = math.hypot(ax, ay)
    if norm < 1e-9:  # upside down exactly: any horizontal axis brings it back
        ax, ay, norm = 1.0, 0.0, 1.0
    half = 0.5 * (tilt - max_tilt_rad)
    s = math.sin(half) / norm
    q_back_enu = np.array([math.cos(half), s * ax, s * ay, 0.0])
    return frames.quat_normalize(frames.quat_multiply(q_back_enu, q))


def attitude_target_enu_flu(q_enu_flu: np.ndarray, rates_flu_rad_s: np.ndarray, lead_s: np.ndarray,
                            max_tilt_rad: float) -> np.ndarray:
    """The attitude target (body FLU -> world ENU, w x y z) that makes a proportional attitude loop fly
    `rates_flu_rad_s` from attitude `q_enu_flu`, with its tilt clamped to max_tilt_rad."""
    rx, ry, rz = (np.asarray(rates_flu_rad_s, dtype=float) * np.asarray(lead_s, dtype=float)).tolist()  # rotation vector
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    q = np.asarray(q_enu_flu, dtype=float)
    if angle > 1e-12:
        s = math.sin(0.5 * angle) / angle
        q = frames.quat_multiply(q, np.array([math.cos(0.5 * angle), s * rx, s * ry, s * rz]))
    return clamp_tilt_enu_flu(q, max_tilt_rad)
