"""The simulated PX4's controllers as pure functions (no socket, no state of their own).

PX4 mc_pos_control and mc_att_control in brief. They run every tick and are written on Python
floats: numpy's per-call overhead on 3-vectors would dominate the lockstep simulator's speed.
`prm` is the PX4 parameter table (name -> value).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import NamedTuple

from mavrl_deploy.config import AirframeConfig
from sim_bridge.px4.fastframes import quat_from_axes
from sim_bridge.quadrotor import GRAVITY_M_S2, newton_to_thrust_norm

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]


class PosVelOutput(NamedTuple):
    """One tick of the position/velocity controller."""

    rates_flu_rad_s: Vec3
    thrust_norm: float
    q_sp_enu_flu: Quat                  # the attitude setpoint it chose (reported in ATTITUDE_TARGET)
    vel_int: Vec3                       # the velocity integrator after this tick
    hold_yaw_enu_rad: float             # the yaw it holds after this tick


def posvel_control(prm: Mapping[str, float], airframe: AirframeConfig, st, dt: float, pos_sp, vel_ff, acc_ff,
                   yaw_sp: float, yaw_rate_sp: float, vel_int: Vec3, hold_yaw: float,
                   vz_limits: tuple[float, float] | None = None) -> PosVelOutput:
    """P on position -> velocity, PI on velocity -> acceleration -> tilt + thrust (PX4 mc_pos_control).

    Per axis (ENU), NaN = not given: position and velocity feed-forward add up; an axis with only an
    acceleration follows it; an axis with nothing brakes. `st` is the QuadState.
    """
    pos = st.pos_enu_m.tolist()
    vel = st.vel_enu_m_s.tolist()
    kp = (prm["MPC_XY_P"], prm["MPC_XY_P"], prm["MPC_Z_P"])
    kv = (prm["MPC_XY_VEL_P_ACC"], prm["MPC_XY_VEL_P_ACC"], prm["MPC_Z_VEL_P_ACC"])
    ki = (prm["MPC_XY_VEL_I_ACC"], prm["MPC_XY_VEL_I_ACC"], prm["MPC_Z_VEL_I_ACC"])
    vel_sp = [0.0, 0.0, 0.0]
    controlled = [False, False, False]
    for i in range(3):
        if pos_sp[i] == pos_sp[i]:
            vel_sp[i] += kp[i] * (pos_sp[i] - pos[i])
            controlled[i] = True
        if vel_ff[i] == vel_ff[i]:
            vel_sp[i] += vel_ff[i]
            controlled[i] = True
    vxy = math.hypot(vel_sp[0], vel_sp[1])
    if vxy > prm["MPC_XY_VEL_MAX"]:
        vel_sp[0] *= prm["MPC_XY_VEL_MAX"] / vxy
        vel_sp[1] *= prm["MPC_XY_VEL_MAX"] / vxy
    lo, hi = vz_limits if vz_limits is not None else (-prm["MPC_Z_VEL_MAX_DN"], prm["MPC_Z_VEL_MAX_UP"])
    vel_sp[2] = min(max(vel_sp[2], lo), hi)
    acc_sp = [0.0, 0.0, 0.0]
    vi = list(vel_int)
    for i in range(3):
        has_acc = acc_ff[i] == acc_ff[i]
        if controlled[i]:
            err = vel_sp[i] - vel[i]
            vi[i] = min(max(vi[i] + err * dt, -2.0), 2.0)
            acc_sp[i] = kv[i] * err + ki[i] * vi[i] + (acc_ff[i] if has_acc else 0.0)
        elif has_acc:
            acc_sp[i] = acc_ff[i]
        else:
            acc_sp[i] = -kv[i] * vel[i]
    if yaw_sp == yaw_sp:
        hold_yaw = yaw_sp
    elif yaw_rate_sp == yaw_rate_sp:
        hold_yaw = (hold_yaw + yaw_rate_sp * dt + math.pi) % (2.0 * math.pi) - math.pi
    rates, thrust, q_sp = accel_to_rates_thrust(prm, airframe, st.q_enu_flu.tolist(), acc_sp, hold_yaw,
                                                yaw_rate_sp if yaw_rate_sp == yaw_rate_sp else 0.0)
    return PosVelOutput(rates, thrust, q_sp, (vi[0], vi[1], vi[2]), hold_yaw)


def accel_to_rates_thrust(prm: Mapping[str, float], airframe: AirframeConfig, q_enu_flu, acc_sp_enu, yaw_sp: float,
                          yaw_rate_ff: float) -> tuple[Vec3, float, Quat]:
    """Acceleration setpoint -> attitude (tilt-limited) + collective thrust -> body rates (PX4 thrustToAttitude).
    Returns (rates FLU, normalised thrust, attitude setpoint)."""
    fx, fy, fz = acc_sp_enu[0], acc_sp_enu[1], max(acc_sp_enu[2] + GRAVITY_M_S2, 0.1 * GRAVITY_M_S2)
    tan_max = math.tan(math.radians(prm["MPC_TILTMAX_AIR"]))
    fxy = math.hypot(fx, fy)
    if fxy > fz * tan_max:
        fx, fy = fx * fz * tan_max / fxy, fy * fz * tan_max / fxy
    fn = math.sqrt(fx * fx + fy * fy + fz * fz)
    zx, zy, zz = fx / fn, fy / fn, fz / fn
    # Body y = z_b x (heading direction), body x = y_b x z_b: the attitude with that thrust axis and yaw.
    cx, cy = math.cos(yaw_sp), math.sin(yaw_sp)
    yx, yy, yz = -zz * cy, zz * cx, zx * cy - zy * cx
    yn = math.sqrt(yx * yx + yy * yy + yz * yz)
    yx, yy, yz = yx / yn, yy / yn, yz / yn
    xx, xy, xz = yy * zz - yz * zy, yz * zx - yx * zz, yx * zy - yy * zx
    q_sp = quat_from_axes((xx, xy, xz), (yx, yy, yz), (zx, zy, zz))
    w, x, y, z = q_enu_flu
    bz = (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))
    thrust_n = airframe.mass_kg * max(fx * bz[0] + fy * bz[1] + fz * bz[2], 0.0)
    thrust = float(newton_to_thrust_norm(airframe, thrust_n))
    return attitude_control(prm, (w, x, y, z), q_sp, (math.nan, math.nan, yaw_rate_ff)), thrust, q_sp


def attitude_control(prm: Mapping[str, float], q, q_sp, rates_ff_flu) -> Vec3:
    """PX4 mc_att_control: body rates proportional to the quaternion error (MC_*_P), plus feed-forward."""
    w1, x1, y1, z1 = q[0], -q[1], -q[2], -q[3]
    w2, x2, y2, z2 = q_sp[0], q_sp[1], q_sp[2], q_sp[3]
    ew = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    ex = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
    ey = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
    ez = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
    k = 2.0 if ew >= 0.0 else -2.0
    out = [k * ex * prm["MC_ROLL_P"], k * ey * prm["MC_PITCH_P"], k * ez * prm["MC_YAW_P"]]
    lims = (math.radians(prm["MC_ROLLRATE_MAX"]), math.radians(prm["MC_PITCHRATE_MAX"]),
            math.radians(prm["MC_YAWRATE_MAX"]))
    for i in range(3):
        if rates_ff_flu is not None and rates_ff_flu[i] == rates_ff_flu[i]:
            out[i] += rates_ff_flu[i]
        out[i] = min(max(out[i], -lims[i]), lims[i])
    return out[0], out[1], out[2]
