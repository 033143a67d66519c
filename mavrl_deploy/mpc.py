"""Embedded MPC: the policy's heading-frame acceleration and yaw rate -> FRD body rates and normalised thrust.

The policy (docs/architecture.md) commands every 0.1 s a kinematic acceleration in the heading frame (yaw-only FLU)
and an ENU yaw rate, as its training kinematics (paper Eq. 3) integrate them. The autopilot wants body rates
and a collective thrust at 50-100 Hz (SET_ATTITUDE_TARGET; the flight loop sends them as an attitude target,
`attitude_target.py`, or as rates with type_mask 128). In the paper the Agilicious
MPC bridges the two; here `AccelMpc` does, on the companion computer's CPU:

- Model: quadrotor with velocity v (world ENU), attitude q (w, x, y, z; body FLU -> world ENU), the
  mass-normalised collective thrust T that follows its command c through the motor lag, and the body rates w
  that follow their command through the autopilot's rate loop (`rate_time_constant_s`, first order); inputs
  c, w_cmd and one slack per stage for the soft tilt limit. Acceleration is R e_z T - g e_z - R D R^T v
  (linear body-frame drag, as `sim_bridge.quadrotor` and most small quads). Position is left out: no cost or
  constraint depends on it (the reference is an acceleration), so it would only add integrator states.
- Cost (Gauss-Newton least squares): acceleration error against the reference rotated to world by the
  current heading; velocity error against the velocity that acceleration implies since the policy step it
  arrived with; yaw rate (psi_dot = (R21 w_y + R22 w_z) / cos^2(pitch)); roll/pitch rate effort; input slew
  (c - T and w_cmd - w: thrust rate and angular acceleration through the lags); L1 + L2 on the tilt slack.
- Constraints: thrust and rate bounds (hard), tilt (soft, `tilt_margin_deg` inside the airframe limit); the
  reference itself is first clipped to what thrust and tilt allow (`shape_reference`).
- Solver: multiple shooting on a grid whose first interval is short (`first_step_s`, the next 10 ms ticks)
  and whose later ones grow to fill `horizon_s` (RK4 with the lags solved exactly); one real-time-iteration
  SQP step per tick (Diehl's RTI: linearise at the previous solution shifted in time, solve one QP, apply the
  first input) with HPIPM, a structured Riccati interior point QP solver that ships with CasADi. The whole
  tick (stage linearisation, QP assembly, HPIPM, update) is one CasADi function, generated as C and compiled
  once into a cache keyed by a hash of the problem; without a compiler it runs in CasADi's interpreter.
- Fallback: if the state is unusable, the QP fails, the solution is not finite or the solve misses its
  deadline, `geometric_command` (thrust direction from desired acceleration plus gravity and drag, body
  rates from the tilt error, yaw rate fed forward) gives the command; each event is counted and logged.

Output: `RateThrustCommand` with FRD body rates and thrust 0..1 through the airframe's thrust curve
(`thrust_newton_to_norm`: the quadratic through (0, 0), hover_thrust -> weight and 1 -> thrust_to_weight,
PX4's MPC_THR_HOVER convention, the same curve `sim_bridge.quadrotor` flies).
"""

from __future__ import annotations

import collections
import ctypes
import dataclasses
import hashlib
import logging
import math
import os
import platform
import shutil
import stat
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mavrl_deploy.config import AirframeConfig, MpcConfig
from mavrl_deploy.frames import rates_flu_to_frd, rates_frd_to_flu
from mavrl_deploy.records import PolicyAction, RateThrustCommand
from mavrl_deploy.thrust_curve import thrust_curve_coeffs

log = logging.getLogger(__name__)

# Standard gravity, as PX4 (CONSTANTS_ONE_G) and sim_bridge.quadrotor use it.
GRAVITY_M_S2 = 9.80665

# Problem layout. States: v (3, world ENU), q (4), T (mass-normalised thrust, m/s^2), w (3, body FLU rates
# the vehicle turns at). Inputs: c (thrust command, m/s^2), w_cmd (3, body FLU rate command), s (tilt
# slack). Per-stage parameters: see _P_* below.
NX, NU = 11, 5
_V, _Q, _T, _W = slice(0, 3), slice(3, 7), 7, slice(8, 11)
_P_AREF, _P_YR, _P_VREF, _P_DT = slice(0, 3), 3, slice(4, 7), 7
NP = 8
# Bumped whenever the generated code would change for the same configuration (cache key).
_MODEL_VERSION = "rti-hpipm-4"

REASONS = ("ok", "reference_clipped", "bad_reference", "bad_state", "qp_failed", "non_finite_solution",
           "deadline", "error")
_FALLBACK_REASONS = frozenset({"bad_state", "qp_failed", "non_finite_solution", "deadline", "error"})


# --- records -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MpcState:
    """What the MPC needs from the estimator each tick (world ENU, body FLU, SI)."""

    pos_enu_m: np.ndarray            # (3,) carried for logs; no cost term depends on position
    vel_enu_m_s: np.ndarray          # (3,)
    q_enu_flu: np.ndarray            # (4,) (w, x, y, z) body FLU -> world ENU
    thrust_n: float | None = None    # collective thrust produced now, if known; else the MPC's own lag estimate
    rates_flu_rad_s: np.ndarray | None = None  # (3,) body rates now, if known; else the MPC's own lag estimate


@dataclass(frozen=True)
class MpcResult:
    """One tick's answer: the command, how long the solve took, and whether the fallback gave it."""

    command: RateThrustCommand
    solve_ms: float
    used_fallback: bool
    reason: str                      # one of REASONS; "ok" when nothing happened


@dataclass(frozen=True)
class MpcEvent:
    """A tick where something was not nominal (kept in `AccelMpc.events`, counted in `AccelMpc.counters`)."""

    t_s: float
    reason: str
    detail: str


@dataclass(frozen=True)
class MpcLimits:
    """The airframe and MPC limits in the units the controllers use (built once per configuration)."""

    mass_kg: float
    thrust_min_m_s2: float           # mass-normalised thrust at min_thrust_norm
    thrust_max_m_s2: float           # mass-normalised thrust at u = 1
    max_rate_rad_s: float
    max_yaw_rate_rad_s: float
    tilt_limit_rad: float            # what the MPC and the reference shaping keep to
    drag_per_s: np.ndarray           # (3,) body x, y, z
    motor_time_constant_s: float


@dataclass(frozen=True)
class ShapedReference:
    """The policy's action as a feasible world-frame reference."""

    accel_enu_m_s2: np.ndarray       # (3,) kinematic acceleration, world ENU
    yaw_rate_rad_s: float
    clipped: bool                    # the action asked for more than thrust, tilt or yaw-rate limits allow


# --- thrust curve --------------------------------------------------------------------------------------


def thrust_norm_to_newton(airframe: AirframeConfig, u: float) -> float:
    """Normalised collective thrust (clipped to 0..1) -> newtons."""
    a, b = thrust_curve_coeffs(airframe)
    uc = min(max(float(u), 0.0), 1.0)
    return airframe.mass_kg * GRAVITY_M_S2 * (a * uc + b * uc * uc)


def thrust_newton_to_norm(airframe: AirframeConfig, thrust_n: float) -> float:
    """Collective thrust in newtons -> normalised 0..1 (clipped to what the motors can give)."""
    a, b = thrust_curve_coeffs(airframe)
    y = min(max(float(thrust_n) / (airframe.mass_kg * GRAVITY_M_S2), 0.0), a + b)
    u = y / a if abs(b) < 1e-9 else (-a + math.sqrt(max(a * a + 4.0 * b * y, 0.0))) / (2.0 * b)
    return min(max(u, 0.0), 1.0)


def mpc_limits(airframe: AirframeConfig, mpc: MpcConfig) -> MpcLimits:
    """Limits in controller units; raises ValueError on an airframe whose thrust curve is not monotonic."""
    a, b = thrust_curve_coeffs(airframe)
    u_min = mpc.min_thrust_norm
    tilt_deg = airframe.max_tilt_deg - mpc.tilt_margin_deg
    if tilt_deg < 5.0:
        raise ValueError(f"mpc.tilt_margin_deg = {mpc.tilt_margin_deg} leaves {tilt_deg:.1f} deg of airframe.max_tilt_deg "
                         f"= {airframe.max_tilt_deg}; expected at least 5 deg")
    t_min = GRAVITY_M_S2 * (a * u_min + b * u_min * u_min)
    if t_min >= 0.9 * GRAVITY_M_S2:
        raise ValueError(f"mpc.min_thrust_norm = {u_min} gives {t_min:.2f} m/s^2, near hover; expected well below "
                         f"airframe.hover_thrust = {airframe.hover_thrust}")
    return MpcLimits(
        mass_kg=airframe.mass_kg,
        thrust_min_m_s2=t_min,
        thrust_max_m_s2=GRAVITY_M_S2 * (a + b),
        max_rate_rad_s=airframe.max_rate_rad_s,
        max_yaw_rate_rad_s=airframe.max_yaw_rate_rad_s,
        tilt_limit_rad=math.radians(tilt_deg),
        drag_per_s=np.asarray(airframe.drag_coeff_per_s, dtype=float),
        motor_time_constant_s=airframe.motor_time_constant_s,
    )


# --- pure math shared by the MPC and the fallback ------------------------------------------------------


def _rot(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z): scalar code, ~10x cheaper than frames.quat_to_matrix
    for one attitude (the MPC calls it every tick)."""
    w, x, y, z = float(q[0]), float(q[1]), float(q[2]), float(q[3])
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _drag_enu(rot: np.ndarray, vel_enu: np.ndarray, drag_per_s: np.ndarray) -> np.ndarray:
    """Drag deceleration R D R^T v in world ENU (linear drag in body axes; subtract it from the acceleration)."""
    return rot @ (drag_per_s * (rot.T @ vel_enu))


def shape_reference(accel_heading_m_s2: np.ndarray, yaw_rate_rad_s: float, q_enu_flu: np.ndarray,
                    vel_enu_m_s: np.ndarray, limits: MpcLimits) -> ShapedReference:
    """Rotate the action to world by the current heading and clip it to what the airframe can fly.

    The thrust vector it needs (acceleration + gravity + drag) is clipped like PX4's position controller
    does: vertical component first into [thrust_min, thrust_max], then the horizontal component to the tilt
    limit and to the thrust left over; the yaw rate to the airframe's yaw-rate limit.
    """
    rot = _rot(q_enu_flu)
    # Heading = yaw of the body x axis (frames.yaw_from_quat_enu_flu): atan2(R10, R00).
    yaw = math.atan2(rot[1, 0], rot[0, 0])
    ah = np.asarray(accel_heading_m_s2, dtype=float)
    c, s = math.cos(yaw), math.sin(yaw)
    a_world = np.array([c * ah[0] - s * ah[1], s * ah[0] + c * ah[1], ah[2]])
    drag = _drag_enu(rot, np.asarray(vel_enu_m_s, dtype=float), limits.drag_per_s)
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


def _hover_command(airframe: AirframeConfig, stamp_s: float) -> RateThrustCommand:
    """Zero body rates (the rate loop holds the attitude) and hover thrust: the answer without a usable state."""
    return RateThrustCommand(np.zeros(3), float(airframe.hover_thrust), stamp_s)


def _valid_quat(q: object) -> np.ndarray | None:
    try:
        arr = np.asarray(q, dtype=float).reshape(4)
    except (TypeError, ValueError):
        return None
    n = math.hypot(*arr.tolist())  # no overflow for huge components; NaN/inf anywhere make n non-finite or inf
    if not (math.isfinite(n) and 0.5 < n < 1.5):
        return None
    return arr / n


def _valid_vec3(v: object) -> np.ndarray | None:
    try:
        arr = np.asarray(v, dtype=float).reshape(3)
    except (TypeError, ValueError):
        return None
    return arr if all(map(math.isfinite, arr.tolist())) else None


def _valid_action(action: object) -> tuple[np.ndarray, float] | None:
    accel = _valid_vec3(getattr(action, "accel_heading_m_s2", None))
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
    q = _valid_quat(getattr(state, "q_enu_flu", None))
    if q is None:
        return _hover_command(airframe, stamp_s)
    vel = _valid_vec3(getattr(state, "vel_enu_m_s", None))
    vel = np.zeros(3) if vel is None else vel
    act = _valid_action(action)
    accel_h, yaw_rate = (np.zeros(3), 0.0) if act is None else act
    ref = shape_reference(accel_h, yaw_rate, q, vel, limits)
    rot = _rot(q)
    thrust_vec = ref.accel_enu_m_s2 + np.array([0.0, 0.0, GRAVITY_M_S2]) + _drag_enu(rot, vel, limits.drag_per_s)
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


# --- the optimal control problem (CasADi) --------------------------------------------------------------


def _casadi():
    import casadi  # heavy import kept out of module import (the CLI and tests import this module cheaply)

    return casadi


def _rot_sym(ca, q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def time_grid(horizon_s: float, steps: int, first_step_s: float) -> np.ndarray:
    """Shooting interval lengths (steps,): uniform, or growing geometrically from first_step_s to fill horizon_s.

    A short first interval resolves what the next few 10 ms ticks do (the command is re-planned every tick)
    while a few long ones still see past the next policy step; the same idea as acados' non-uniform grids.
    """
    uniform = horizon_s / steps
    if first_step_s <= 0.0 or abs(first_step_s - uniform) < 1e-12:
        return np.full(steps, uniform)
    if first_step_s > uniform:
        raise ValueError(f"mpc.first_step_s = {first_step_s} is longer than horizon_s / horizon_steps = {uniform:.4f}; "
                         "expected a first interval no longer than the mean (or 0 for a uniform grid)")
    lo, hi = 1.0, 1000.0  # ratio r with first * (r^steps - 1) / (r - 1) = horizon (bisection; monotonic in r)
    for _ in range(200):
        r = 0.5 * (lo + hi)
        total = first_step_s * (r ** steps - 1.0) / (r - 1.0)
        lo, hi = (r, hi) if total < horizon_s else (lo, r)
    dts = first_step_s * r ** np.arange(steps)
    return dts * (horizon_s / dts.sum())


class MpcProblem:
    """The NLP's pieces as CasADi functions, shared by the real-time iteration and the IPOPT baseline.

    Stage k (0 <= k < N) has states x_k (NX), inputs u_k (NU) and parameters p_k (NP: reference
    acceleration, yaw rate, implied velocity at t_k, interval length);
    the terminal node x_N has parameters p_N. Cost = sum_k 0.5 |r_k|^2 + slack_l1 * s_k, plus 0.5 |r_N|^2.
    """

    def __init__(self, airframe: AirframeConfig, mpc: MpcConfig) -> None:
        ca = _casadi()
        self.airframe, self.mpc = airframe, mpc
        self.limits = mpc_limits(airframe, mpc)
        self.N = mpc.horizon_steps
        self.dt_grid = time_grid(mpc.horizon_s, mpc.horizon_steps, mpc.first_step_s)
        self.t_grid = np.r_[0.0, np.cumsum(self.dt_grid)]
        lim = self.limits
        self.u_lb = np.array([lim.thrust_min_m_s2, -lim.max_rate_rad_s, -lim.max_rate_rad_s, -lim.max_yaw_rate_rad_s, 0.0])
        self.u_ub = np.array([lim.thrust_max_m_s2, lim.max_rate_rad_s, lim.max_rate_rad_s, lim.max_yaw_rate_rad_s, np.inf])
        # qx^2 + qy^2 = sin^2(tilt / 2) = (1 - cos(tilt)) / 2 for an attitude q.
        self.tilt_bound = (1.0 - math.cos(lim.tilt_limit_rad)) / 2.0
        self.slack_l1 = mpc.weight_tilt_slack
        drag = ca.DM(lim.drag_per_s)
        g_vec = ca.DM([0.0, 0.0, GRAVITY_M_S2])

        x = ca.SX.sym("x", NX)
        u = ca.SX.sym("u", NU)
        xn = ca.SX.sym("xn", NX)
        p = ca.SX.sym("p", NP)

        def accel(v, q, thrust):
            rot = _rot_sym(ca, q)
            return rot[:, 2] * thrust - g_vec - rot @ (drag * (rot.T @ v))

        def qdot(q, w):
            return 0.5 * ca.vertcat(-q[1] * w[0] - q[2] * w[1] - q[3] * w[2],
                                    q[0] * w[0] + q[2] * w[2] - q[3] * w[1],
                                    q[0] * w[1] - q[1] * w[2] + q[3] * w[0],
                                    q[0] * w[2] + q[1] * w[1] - q[2] * w[0])

        def lag(x0, target, dt, tau):
            """Exact first-order lag x(dt) = target + (x0 - target) exp(-dt / tau); tau = 0 is no lag."""
            return target + (x0 - target) * ca.exp(-dt / tau) if tau > 0.0 else target + 0.0 * x0

        # RK4 on (v, q) with the thrust and body rates following their commands through exact first-order
        # lags (motor time constant; the autopilot's closed rate loop) sampled at the RK4 times. Exact and
        # stable for any lag, where an explicit step on a 30 ms lag would not be at 50 ms intervals.
        dt = p[_P_DT]
        tau_t, tau_w = lim.motor_time_constant_s, mpc.rate_time_constant_s
        v0, q0, t0, w0, c, wc = x[_V], x[_Q], x[_T], x[_W], u[0], u[1:4]
        t_half, t_end = lag(t0, c, 0.5 * dt, tau_t), lag(t0, c, dt, tau_t)
        w_half, w_end = lag(w0, wc, 0.5 * dt, tau_w), lag(w0, wc, dt, tau_w)
        k1v, k1q = accel(v0, q0, t0), qdot(q0, w0)
        k2v, k2q = accel(v0 + 0.5 * dt * k1v, q0 + 0.5 * dt * k1q, t_half), qdot(q0 + 0.5 * dt * k1q, w_half)
        k3v, k3q = accel(v0 + 0.5 * dt * k2v, q0 + 0.5 * dt * k2q, t_half), qdot(q0 + 0.5 * dt * k2q, w_half)
        k4v, k4q = accel(v0 + dt * k3v, q0 + dt * k3q, t_end), qdot(q0 + dt * k3q, w_end)
        x_next = ca.vertcat(v0 + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v),
                            q0 + dt / 6.0 * (k1q + 2 * k2q + 2 * k3q + k4q), t_end, w_end)
        dt_sym = ca.SX.sym("dt")
        x_next_dt = ca.substitute(x_next, p, ca.vertcat(ca.DM.zeros(_P_DT), dt_sym))
        self.dynamics = ca.Function("mpc_dynamics", [x, u, dt_sym], [x_next_dt], ["x", "u", "dt"], ["x_next"])

        rot0 = _rot_sym(ca, q0)
        yaw_rate = (rot0[2, 1] * w0[1] + rot0[2, 2] * w0[2]) / (rot0[2, 1] ** 2 + rot0[2, 2] ** 2)
        a0 = accel(v0, q0, t0)
        sw = math.sqrt
        track = ca.vertcat(sw(mpc.weight_accel) * (a0 - p[_P_AREF]), sw(mpc.weight_vel) * (v0 - p[_P_VREF]),
                           sw(mpc.weight_yaw_rate) * (yaw_rate - p[_P_YR]))
        r_stage = ca.vertcat(
            track,
            sw(mpc.weight_rate) * wc[0:2],
            # Input smoothness through the lags: (c - T) / tau_t is the thrust slew and (w_cmd - w) / tau_w the
            # angular acceleration; stage-local, so the QP keeps HPIPM's block structure.
            sw(mpc.weight_smooth) * (c - t0) / GRAVITY_M_S2,
            sw(mpc.weight_smooth) * (wc - w0),
            sw(mpc.weight_tilt_slack) * u[4],
        )
        tilt = q0[1] ** 2 + q0[2] ** 2 - u[4]
        self.stage_residual = ca.Function("mpc_stage_residual", [x, u, p], [r_stage])
        self.terminal_residual = ca.Function("mpc_terminal_residual", [x, p], [track])
        self.tilt = ca.Function("mpc_tilt", [x, u], [tilt])
        self.accel = ca.Function("mpc_accel", [x], [a0])
        self.yaw_rate = ca.Function("mpc_yaw_rate", [x], [yaw_rate])

        # Gauss-Newton stage data: H = J^T J (+ a tiny regularisation), g = J^T r (+ the slack's L1 weight).
        xu = ca.vertcat(x, u)
        jac = ca.jacobian(r_stage, xu)
        reg = 1e-8 * ca.DM.eye(NX + NU)
        lin = ca.DM.zeros(NX + NU)
        lin[NX + 4] = self.slack_l1
        self.stage_data = ca.Function(
            "mpc_stage_data", [x, u, xn, p],
            [jac.T @ jac + reg, jac.T @ r_stage + lin, x_next - xn, ca.jacobian(x_next, xu), tilt, ca.jacobian(tilt, xu)])
        jac_n = ca.jacobian(track, x)
        self.terminal_data = ca.Function("mpc_terminal_data", [x, p], [jac_n.T @ jac_n + 1e-8 * ca.DM.eye(NX), jac_n.T @ track])

    def objective(self, x: np.ndarray, u: np.ndarray, params: np.ndarray) -> float:
        """The NLP cost of a trajectory (x: (N+1, NX), u: (N, NU), params: (N+1, NP)); for tests and the bench."""
        total = 0.0
        for k in range(self.N):
            r = np.asarray(self.stage_residual(x[k], u[k], params[k])).ravel()
            total += 0.5 * float(r @ r) + self.slack_l1 * float(u[k, 4])
        r = np.asarray(self.terminal_residual(x[self.N], params[self.N])).ravel()
        return total + 0.5 * float(r @ r)

    def build_rti(self):
        """One RTI step as an MX function (X, U, P) -> (X_new, U_new, ...), with the QP solver inside.

        Variables are ordered [x0 u0 x1 u1 ... xN] and constraints [gap0 tilt0 gap1 tilt1 ...], the layout
        HPIPM's CasADi interface requires (its documentation). x0 is fixed through its bounds; the caller puts
        the measured state in X[:, 0].
        """
        ca = _casadi()
        N, nxu = self.N, NX + NU
        X = ca.MX.sym("X", NX, N + 1)
        U = ca.MX.sym("U", NU, N)
        P = ca.MX.sym("P", NP, N + 1)
        stage = self.stage_data.map(N, "serial")
        h_all, g_all, gap_all, ab_all, tilt_all, dtilt_all = stage(X[:, :N], U, X[:, 1:], P[:, :N])
        h_n, g_n = self.terminal_data(X[:, N], P[:, N])
        h_blocks = ca.horzsplit(h_all, nxu)
        ab_blocks = ca.horzsplit(ab_all, nxu)
        dtilt_blocks = ca.horzsplit(dtilt_all, nxu)
        hess = ca.diagcat(*h_blocks, h_n)
        grad = ca.vertcat(ca.vec(g_all), g_n)
        a_stages = ca.diagcat(*[ca.vertcat(ab_blocks[k], dtilt_blocks[k]) for k in range(N)])
        minus_eye = ca.DM(N * (NX + 1), N * nxu + NX)
        for k in range(N):
            for i in range(NX):
                minus_eye[k * (NX + 1) + i, (k + 1) * nxu + i] = -1.0
        a_mat = ca.horzcat(a_stages, ca.MX(N * (NX + 1), NX)) + minus_eye
        w = ca.vertcat(ca.vec(ca.vertcat(X[:, :N], U)), X[:, N])
        lb_rest = np.concatenate([np.r_[self.u_lb, np.full(NX, -np.inf)]] * N)[:-NX]
        ub_rest = np.concatenate([np.r_[self.u_ub, np.full(NX, np.inf)]] * N)[:-NX]
        lb_rest = np.r_[lb_rest, np.full(NX, -np.inf)]
        ub_rest = np.r_[ub_rest, np.full(NX, np.inf)]
        lbx = ca.vertcat(ca.DM.zeros(NX), ca.DM(lb_rest) - w[NX:])
        ubx = ca.vertcat(ca.DM.zeros(NX), ca.DM(ub_rest) - w[NX:])
        tilt_ub = ca.DM(np.r_[np.inf, np.full(N - 1, self.tilt_bound)].reshape(1, N))
        lba = ca.vec(ca.vertcat(-gap_all, -np.inf * ca.DM.ones(1, N)))
        uba = ca.vec(ca.vertcat(-gap_all, tilt_ub - tilt_all))
        qp = self._qp_solver(hess.sparsity(), a_mat.sparsity())
        sol = qp(h=hess, g=grad, a=a_mat, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
        w_new = w + sol["x"]
        stages = ca.reshape(w_new[:N * nxu], nxu, N)
        x_new = ca.horzcat(stages[:NX, :], w_new[N * nxu:])
        u_new = stages[NX:, :]
        # Every output of the QP is wired to an output here: CasADi 3.7's HPIPM runtime writes its
        # multipliers without checking for a null output pointer.
        return ca.Function("mavrl_mpc_rti", [X, U, P], [x_new, u_new, sol["cost"], sol["lam_a"], sol["lam_x"]],
                           ["X", "U", "P"], ["X_new", "U_new", "qp_cost", "lam_a", "lam_x"])

    def _qp_solver(self, h_sp, a_sp):
        ca = _casadi()
        N = self.N
        # speed_abs: HPIPM's fastest IPM variant (absolute formulation, no residuals on exit); an RTI step
        # needs the QP's solution, not its certificate. mu0 = 100 (default 10) starts the barrier at the
        # scale of this cost (weights up to 1e4 on the slack) and saves about a third of the iterations
        # (measured: 0.55 vs 0.85 ms per compiled step on this problem). iter_max 30 (default 15): the rare
        # hard tick (after fallback ticks, far from the warm start) converges instead of failing; easy
        # ticks stop after ~5 iterations either way.
        opts = {"N": N, "nx": [NX] * (N + 1), "nu": [NU] * N + [0], "ng": [1] * N + [0],
                "hpipm": {"mode": "speed_abs", "mu0": 100.0, "iter_max": 30}, "error_on_fail": True}
        return ca.conic("mavrl_mpc_qp", "hpipm", {"h": h_sp, "a": a_sp}, opts)


class IpoptReference:
    """The same NLP written with CasADi Opti and solved to convergence by IPOPT: the benchmark's baseline and
    the tests' check that the real-time iteration converges to the optimum of the problem it claims to solve."""

    def __init__(self, problem: MpcProblem) -> None:
        ca = _casadi()
        self.problem = problem
        N = problem.N
        opti = ca.Opti()
        self._X = opti.variable(NX, N + 1)
        self._U = opti.variable(NU, N)
        self._P = opti.parameter(NP, N + 1)
        self._x0 = opti.parameter(NX)
        cost = 0
        for k in range(N):
            xk, uk, pk = self._X[:, k], self._U[:, k], self._P[:, k]
            cost += 0.5 * ca.sumsqr(problem.stage_residual(xk, uk, pk)) + problem.slack_l1 * uk[4]
            opti.subject_to(self._X[:, k + 1] == problem.dynamics(xk, uk, pk[_P_DT]))
            opti.subject_to(opti.bounded(problem.u_lb[:4], uk[:4], problem.u_ub[:4]))
            opti.subject_to(uk[4] >= 0)
            if k > 0:
                opti.subject_to(problem.tilt(xk, uk) <= problem.tilt_bound)
        cost += 0.5 * ca.sumsqr(problem.terminal_residual(self._X[:, N], self._P[:, N]))
        opti.subject_to(self._X[:, 0] == self._x0)
        opti.minimize(cost)
        opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
        self._opti = opti

    def solve(self, x0: np.ndarray, params: np.ndarray, x_init: np.ndarray | None = None,
              u_init: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, bool]:
        """(X (N+1, NX), U (N, NU), converged) from initial state x0 and stage parameters (N+1, NP)."""
        opti = self._opti
        opti.set_value(self._x0, x0)
        opti.set_value(self._P, params.T)
        opti.set_initial(self._X, (np.tile(x0, (self.problem.N + 1, 1)) if x_init is None else x_init).T)
        if u_init is not None:
            opti.set_initial(self._U, u_init.T)
        else:
            u0 = np.zeros((self.problem.N, NU))
            u0[:, 0] = x0[_T]
            opti.set_initial(self._U, u0.T)
        try:
            sol = opti.solve()
            ok = True
        except RuntimeError:  # not converged: report the last iterate
            sol, ok = opti.debug, False
        x = np.asarray(sol.value(self._X)).reshape(NX, -1).T
        u = np.asarray(sol.value(self._U)).reshape(NU, -1).T
        return x, u, ok


# --- compiled RTI: C code generation, a cache on disk, ctypes -----------------------------------------


def _cache_root() -> Path:
    env = os.environ.get("MAVRL_CACHE_DIR")
    if env:
        return Path(env) / "mpc"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "mavrl" / "mpc"


def cache_problem(path: Path, what: str) -> str | None:
    """Why `path` may not hold code we load with ctypes (None if it may): it must belong to this user or root
    and be writable by nobody else, or another user could swap the library the flight loop calls."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    except OSError as exc:
        return f"cannot inspect {what} {path}: {exc.strerror}"
    if hasattr(os, "getuid") and st.st_uid not in (0, os.getuid()):
        return f"{what} {path} is owned by uid {st.st_uid}, not by this user (uid {os.getuid()}) or root"
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        return (f"{what} {path} is writable by other users (mode {stat.S_IMODE(st.st_mode):04o}); "
                f"run `chmod go-w {path}`")
    return None


# MpcConfig fields that only the Python side of a tick reads, and airframe fields the MPC does not use (the
# thrust curve comes from hover_thrust and thrust_to_weight): changing them needs no new code.
_RUNTIME_ONLY_FIELDS = frozenset({"solve_deadline_ms", "reference_period_s", "codegen", "fallback_attitude_gain_per_s"})
_UNUSED_AIRFRAME_FIELDS = frozenset({"thrust_curve_quadratic", "inertia_kg_m2", "radius_m"})


def problem_key(airframe: AirframeConfig, mpc: MpcConfig) -> str:
    """Hash of everything the generated code depends on: configuration, this module, CasADi, the platform."""
    ca = _casadi()
    h = hashlib.sha256()
    h.update(repr(sorted((k, v) for k, v in dataclasses.asdict(airframe).items() if k not in _UNUSED_AIRFRAME_FIELDS)).encode())
    h.update(repr(sorted((k, v) for k, v in dataclasses.asdict(mpc).items() if k not in _RUNTIME_ONLY_FIELDS)).encode())
    h.update(_MODEL_VERSION.encode())
    h.update(Path(__file__).read_bytes())
    h.update(ca.__version__.encode())
    h.update(f"{platform.machine()} {sys.platform}".encode())
    return h.hexdigest()[:20]


def _patch_hpipm_source(src: str) -> str | None:
    """CasADi 3.7's HPIPM code generator leaves some d_ocp_qp_ipm_arg fields (dual_gap_max, lam0_min, t0_min,
    t0_init, update_fact_exit) uninitialised: give them HPIPM's own defaults before CasADi's values are set."""
    marker = "  p.hpipm_options.mu0 = "
    if "hpipm_options" not in src:
        return src
    if src.count(marker) < 1:
        return None
    return src.replace(marker, "  d_ocp_qp_ipm_arg_set_default(SPEED_ABS, &p.hpipm_options);\n" + marker)


def _compile(func, so_path: Path) -> str | None:
    """Generate C for `func` and build a shared object at so_path; returns an error text or None."""
    ca = _casadi()
    cc = os.environ.get("CC") or shutil.which("gcc") or shutil.which("cc")
    if cc is None:
        return "no C compiler (gcc/cc) on PATH"
    casadi_dir = Path(ca.__file__).resolve().parent
    so_path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=so_path.parent) as tmp:
        gen = ca.CodeGenerator(f"{func.name()}.c")
        gen.add(func)
        src_path = Path(gen.generate(f"{tmp}{os.sep}"))  # a prefix: no chdir, which other threads would feel
        src = _patch_hpipm_source(src_path.read_text())
        if src is None:
            return "unrecognised HPIPM code from this CasADi version"
        src_path.write_text(src)
        # HPIPM and BLASFEO ship inside the casadi wheel; rpath finds them there at load time.
        libs = ["-lhpipm", "-lblasfeo"] if "hpipm" in src else []
        out = Path(tmp) / "rti.so"
        cmd = [cc, "-O2", "-fPIC", "-shared", str(src_path), "-o", str(out), f"-I{casadi_dir / 'include'}",
               f"-L{casadi_dir}", *libs, f"-Wl,-rpath,{casadi_dir}", "-lm"]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        except (OSError, subprocess.TimeoutExpired) as exc:
            return f"{cc} failed: {exc}"
        if proc.returncode != 0:
            return f"{cc} exit {proc.returncode}: {proc.stderr.strip()[-500:]}"
        os.replace(out, so_path)  # atomic: a concurrent process sees either no file or a whole one
    return None


_c_real_p = ctypes.POINTER(ctypes.c_double)


class _CompiledRti:
    """ctypes binding of the generated function; inputs and outputs are numpy arrays bound once."""

    def __init__(self, so_path: Path, name: str, in_shapes: list[tuple[int, ...]], out_sizes: list[int]) -> None:
        self._lib = ctypes.CDLL(str(so_path))
        lib = self._lib
        if getattr(lib, f"{name}_casadi_int_size")() != 8 or getattr(lib, f"{name}_casadi_real_size")() != 8:
            raise RuntimeError(f"{so_path}: unexpected casadi_int/casadi_real sizes")
        self._f = getattr(lib, name)
        self._f.restype = ctypes.c_int
        self._f.argtypes = [ctypes.POINTER(_c_real_p), ctypes.POINTER(_c_real_p), ctypes.POINTER(ctypes.c_longlong),
                            _c_real_p, ctypes.c_int]
        sz = [ctypes.c_longlong() for _ in range(4)]
        getattr(lib, f"{name}_work")(*[ctypes.byref(s) for s in sz])
        n_arg, n_res, n_iw, n_w = (int(s.value) for s in sz)
        getattr(lib, f"{name}_incref")()
        self._decref = getattr(lib, f"{name}_decref")
        checkout = getattr(lib, f"{name}_checkout")
        checkout.restype = ctypes.c_int
        self._release = getattr(lib, f"{name}_release")
        self._mem = checkout()
        self.inputs = [np.zeros(s) for s in in_shapes]
        self.outputs = [np.zeros(n) for n in out_sizes]
        self._arg = (_c_real_p * max(n_arg, len(self.inputs)))()
        self._res = (_c_real_p * max(n_res, len(self.outputs)))()
        for i, a in enumerate(self.inputs):
            self._arg[i] = a.ctypes.data_as(_c_real_p)
        for i, a in enumerate(self.outputs):
            self._res[i] = a.ctypes.data_as(_c_real_p)
        self._iw = (ctypes.c_longlong * max(n_iw, 1))()
        self._w = np.zeros(max(n_w, 1))
        self._w_p = self._w.ctypes.data_as(_c_real_p)

    def __call__(self) -> int:
        return int(self._f(self._arg, self._res, self._iw, self._w_p, self._mem))

    def __del__(self) -> None:
        try:
            self._release(self._mem)
            self._decref()
        except Exception:  # interpreter shutdown: the library may already be gone
            pass


# Built problems and loaded libraries, shared by every AccelMpc with the same configuration in a process.
_BUILT: dict[str, tuple[MpcProblem, object, Path | None, str]] = {}


def _build(airframe: AirframeConfig, mpc: MpcConfig,
           codegen_dir: str | Path | None) -> tuple[MpcProblem, object, Path | None, str]:
    key = f"{problem_key(airframe, mpc)} codegen={mpc.codegen} dir={codegen_dir and Path(codegen_dir).resolve()}"
    if key in _BUILT:
        return _BUILT[key]
    problem = MpcProblem(airframe, mpc)
    rti = problem.build_rti()
    so_path: Path | None = None
    note = "interpreted: codegen disabled in config"
    if mpc.codegen:
        root = Path(codegen_dir) if codegen_dir is not None else _cache_root()
        candidate = root / f"mavrl_mpc_{problem_key(airframe, mpc)}.so"
        err = cache_problem(root, "the MPC cache folder") or cache_problem(candidate, "the compiled MPC")
        if err is None and not candidate.exists():
            t0 = time.perf_counter()
            try:
                err = _compile(rti, candidate)
            except OSError as exc:
                err = f"cannot write {candidate.parent}: {exc}"
            if err is None:
                log.info("mpc: compiled the RTI step to %s in %.1f s", candidate, time.perf_counter() - t0)
        if err is None:
            so_path, note = candidate, f"compiled: {candidate}"
        else:
            note = f"interpreted: {err}"
            log.warning("mpc: C code generation unavailable (%s); using CasADi's interpreter (slower)", err)
    _BUILT[key] = (problem, rti, so_path, note)
    return _BUILT[key]


# --- the controller ------------------------------------------------------------------------------------


class AccelMpc:
    """Acceleration + yaw-rate reference -> FRD body rates + thrust 0..1, one RTI step per `solve` call.

    Contract: `solve` is called at the setpoint rate (50-100 Hz) with the latest state estimate and the
    latest policy action; it always returns a finite command within the airframe's thrust and rate limits
    and never raises. Non-nominal ticks are counted by reason in `counters`, kept in `events` (the last
    256) and logged (the 1st of each reason, every 10th up to 100, then the 1000th, 10000th, ...).
    Not thread-safe: one caller.
    Build cost: the first instance for a configuration compiles C (tens of seconds, once per machine;
    cached under $MAVRL_CACHE_DIR or ~/.cache/mavrl/mpc, or `codegen_dir`); later ones load it.
    """

    def __init__(self, airframe: AirframeConfig, mpc: MpcConfig, codegen_dir: str | Path | None = None,
                 timer: Callable[[], float] = time.perf_counter) -> None:
        self.airframe, self.config = airframe, mpc
        self.problem, self._rti_fn, so_path, self.backend_note = _build(airframe, mpc, codegen_dir)
        self.limits = self.problem.limits
        self.N = self.problem.N
        self._t_grid = self.problem.t_grid
        self._timer = timer
        self._compiled: _CompiledRti | None = None
        if so_path is not None:
            try:
                self._compiled = _CompiledRti(so_path, self._rti_fn.name(),
                                              [(self.N + 1, NX), (self.N, NU), (self.N + 1, NP)],
                                              [self._rti_fn.sparsity_out(i).nnz() for i in range(self._rti_fn.n_out())])
            except (OSError, AttributeError, RuntimeError) as exc:
                self.backend_note = f"interpreted: cannot load {so_path}: {exc}"
                log.warning("mpc: %s", self.backend_note)
        self.backend = "compiled" if self._compiled is not None else "interpreted"
        if self._compiled is not None:
            self._x_in, self._u_in, self._p_in = self._compiled.inputs
        else:
            self._x_in, self._u_in, self._p_in = np.zeros((self.N + 1, NX)), np.zeros((self.N, NU)), np.zeros((self.N + 1, NP))
        self._dt_col = np.r_[self.problem.dt_grid, 0.0]
        self._shift_cache: tuple[float, np.ndarray, np.ndarray, np.ndarray] | None = None
        self.counters: collections.Counter[str] = collections.Counter()
        self.events: collections.deque[MpcEvent] = collections.deque(maxlen=256)
        self.reset()

    # --- state ------------------------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget the warm start, the thrust and rate estimates, the velocity anchor and the last command."""
        self._x_guess: np.ndarray | None = None
        self._u_guess: np.ndarray | None = None
        self._last_now: float | None = None
        self._thrust_est = GRAVITY_M_S2
        self._rates_est = np.zeros(3)
        self._last_cmd_u = np.array([GRAVITY_M_S2, 0.0, 0.0, 0.0])
        self._anchor_vel: np.ndarray | None = None
        self._anchor_t = 0.0
        self._anchor_action: tuple[float, ...] | None = None

    @property
    def fallback_count(self) -> int:
        return sum(n for r, n in self.counters.items() if r in _FALLBACK_REASONS)

    def _record(self, t_s: float, reason: str, detail: str) -> None:
        self.counters[reason] += 1
        self.events.append(MpcEvent(float(t_s) if math.isfinite(t_s) else math.nan, reason, detail))
        n = self.counters[reason]
        if n == 1 or math.log10(n).is_integer() or (n < 100 and n % 10 == 0):
            log.warning("mpc: %s (%d so far) at t=%.3f s: %s", reason, n, t_s, detail)

    # --- the tick ---------------------------------------------------------------------------------------

    def solve(self, state: MpcState, action: PolicyAction, now_s: float) -> MpcResult:
        """One control tick; never raises (see the class contract)."""
        t_start = self._timer()
        try:
            return self._solve(state, action, float(now_s), t_start)
        except Exception as exc:  # the drone must get a command whatever happened
            self._x_guess = None
            self._record(now_s if isinstance(now_s, (int, float)) else math.nan, "error", repr(exc))
            try:
                cmd = geometric_command(state, action, self.airframe, self.config)
            except Exception:
                cmd = _hover_command(self.airframe, 0.0)
            return MpcResult(self._finite_command(cmd), (self._timer() - t_start) * 1e3, True, "error")

    def _finite_command(self, cmd: RateThrustCommand) -> RateThrustCommand:
        rates = np.asarray(cmd.rates_frd_rad_s, dtype=float)
        lim = self.limits
        bound = np.array([lim.max_rate_rad_s, lim.max_rate_rad_s, lim.max_yaw_rate_rad_s])
        if rates.shape != (3,) or not np.all(np.isfinite(rates)) or not math.isfinite(cmd.thrust_norm):
            return _hover_command(self.airframe, cmd.stamp_s if math.isfinite(cmd.stamp_s) else 0.0)
        return RateThrustCommand(np.clip(rates, -bound, bound), min(max(float(cmd.thrust_norm), 0.0), 1.0), cmd.stamp_s)

    def _fallback(self, state, action, now_s: float, t_start: float, reason: str, detail: str) -> MpcResult:
        self._record(now_s, reason, detail)
        cmd = self._finite_command(geometric_command(state, action, self.airframe, self.config, now_s))
        self._remember_command(cmd, now_s)
        return MpcResult(cmd, (self._timer() - t_start) * 1e3, True, reason)

    def _remember_command(self, cmd: RateThrustCommand, now_s: float) -> None:
        thrust_n = thrust_norm_to_newton(self.airframe, cmd.thrust_norm)
        rates_flu = rates_frd_to_flu(np.asarray(cmd.rates_frd_rad_s, dtype=float))
        self._last_cmd_u = np.array([thrust_n / self.limits.mass_kg, *rates_flu])
        self._last_now = now_s

    def _advance_time(self, now_s: float) -> float:
        """Seconds since the last tick (0 for the first tick or a clock that did not move forward)."""
        if self._last_now is None or not math.isfinite(now_s):
            return 0.0
        return min(max(now_s - self._last_now, 0.0), 1.0)

    def _solve(self, state: MpcState, action: PolicyAction, now_s: float, t_start: float) -> MpcResult:
        lim = self.limits
        if not math.isfinite(now_s):
            now_s = self._last_now if self._last_now is not None else 0.0
        elapsed = self._advance_time(now_s)
        # Our estimates of the thrust and body rates now: the last command through the model's lags (used
        # when the state does not carry a measurement).
        tau_t, tau_w = lim.motor_time_constant_s, self.config.rate_time_constant_s
        decay = math.exp(-elapsed / tau_t) if tau_t > 0.0 else 0.0
        self._thrust_est = self._last_cmd_u[0] + (self._thrust_est - self._last_cmd_u[0]) * decay
        decay = math.exp(-elapsed / tau_w) if tau_w > 0.0 else 0.0
        self._rates_est = self._last_cmd_u[1:4] + (self._rates_est - self._last_cmd_u[1:4]) * decay

        q = _valid_quat(getattr(state, "q_enu_flu", None))
        vel = _valid_vec3(getattr(state, "vel_enu_m_s", None))
        if q is None or vel is None:
            self._x_guess = None
            self._anchor_vel = None
            detail = f"q_enu_flu={getattr(state, 'q_enu_flu', None)!r} vel_enu_m_s={getattr(state, 'vel_enu_m_s', None)!r}"
            return self._fallback(state, action, now_s, t_start, "bad_state", detail)
        thrust_meas = getattr(state, "thrust_n", None)
        if thrust_meas is not None and isinstance(thrust_meas, (int, float)) and math.isfinite(thrust_meas):
            self._thrust_est = min(max(float(thrust_meas) / lim.mass_kg, 0.0), lim.thrust_max_m_s2)
        rates_meas = getattr(state, "rates_flu_rad_s", None)
        rates_meas = None if rates_meas is None else _valid_vec3(rates_meas)
        if rates_meas is not None:
            self._rates_est = np.clip(rates_meas, -20.0, 20.0)

        reasons: list[tuple[str, str]] = []
        act = _valid_action(action)
        if act is None:
            reasons.append(("bad_reference", f"action {action!r}; flying zero acceleration and yaw rate"))
            act = (np.zeros(3), 0.0)
        ref = shape_reference(act[0], act[1], q, vel, lim)
        if ref.clipped:
            reasons.append(("reference_clipped", f"accel_heading {act[0].tolist()} yaw_rate {act[1]:.3f} -> world "
                                                 f"{np.round(ref.accel_enu_m_s2, 3).tolist()} yaw_rate {ref.yaw_rate_rad_s:.3f}"))

        # Implied-velocity reference: integrate the reference from the velocity measured when it arrived.
        key = (*act[0].tolist(), act[1])
        if (self._anchor_vel is None or key != self._anchor_action
                or now_s - self._anchor_t >= self.config.reference_period_s or now_s < self._anchor_t):
            self._anchor_vel, self._anchor_t, self._anchor_action = vel.copy(), now_s, key
        t_since = now_s - self._anchor_t

        x_meas = np.empty(NX)
        x_meas[_V], x_meas[_Q], x_meas[_T], x_meas[_W] = vel, q, self._thrust_est, self._rates_est
        self._warm_start(x_meas, elapsed)
        p = self._p_in
        p[:, _P_AREF] = ref.accel_enu_m_s2
        p[:, _P_YR] = ref.yaw_rate_rad_s
        p[:, _P_VREF] = self._anchor_vel + np.outer(t_since + self._t_grid, ref.accel_enu_m_s2)
        p[:, _P_DT] = self._dt_col

        ok, detail = self._run_rti()
        if not ok:
            self._x_guess = None
            return self._fallback(state, action, now_s, t_start, "qp_failed", detail)
        x_new, u_new = self._solution()
        if not (np.all(np.isfinite(x_new)) and np.all(np.isfinite(u_new))):
            self._x_guess = None
            return self._fallback(state, action, now_s, t_start, "non_finite_solution", "RTI step returned NaN/inf")
        self._x_guess, self._u_guess = x_new.copy(), u_new.copy()
        solve_ms = (self._timer() - t_start) * 1e3
        if solve_ms > self.config.solve_deadline_ms:
            # The solution stays as next tick's warm start; this tick is flown by the fallback.
            return self._fallback(state, action, now_s, t_start, "deadline",
                                  f"solve took {solve_ms:.2f} ms > {self.config.solve_deadline_ms} ms")
        u0 = u_new[0]
        thrust = min(max(float(u0[0]), lim.thrust_min_m_s2), lim.thrust_max_m_s2)
        rates_flu = np.clip(u0[1:4], [-lim.max_rate_rad_s, -lim.max_rate_rad_s, -lim.max_yaw_rate_rad_s],
                            [lim.max_rate_rad_s, lim.max_rate_rad_s, lim.max_yaw_rate_rad_s])
        cmd = RateThrustCommand(rates_flu_to_frd(rates_flu), thrust_newton_to_norm(self.airframe, lim.mass_kg * thrust), now_s)
        self._last_cmd_u = np.array([thrust, *rates_flu])
        self._last_now = now_s
        reason = "ok"
        for r, d in reasons:
            self._record(now_s, r, d)
            reason = r if reason == "ok" or r == "bad_reference" else reason
        if reason == "ok":
            self.counters["ok"] += 1
        return MpcResult(cmd, (self._timer() - t_start) * 1e3, False, reason)

    def _shift_weights(self, elapsed: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For the grid shifted by `elapsed`: node interpolation (index, fraction) and interval lookup index."""
        elapsed = round(elapsed, 6)  # ticks come at a fixed rate: one cache entry, whatever the float noise
        if self._shift_cache is None or self._shift_cache[0] != elapsed:
            t_new = np.minimum(self._t_grid + elapsed, self._t_grid[-1])
            idx = np.clip(np.searchsorted(self._t_grid, t_new, side="right") - 1, 0, self.N - 1)
            frac = (t_new - self._t_grid[idx]) / (self._t_grid[idx + 1] - self._t_grid[idx])
            self._shift_cache = (elapsed, idx, frac[:, None], idx[:-1])
        return self._shift_cache[1], self._shift_cache[2], self._shift_cache[3]

    def _warm_start(self, x_meas: np.ndarray, elapsed: float) -> None:
        """Previous solution shifted by the time since the last tick: states interpolated between nodes,
        inputs held over their intervals (the new grid starts `elapsed` later on the old one)."""
        xg, ug = self._x_in, self._u_in
        if self._x_guess is None:
            xg[:] = x_meas
            ug[:] = 0.0
            ug[:, 0] = x_meas[_T]
            ug[:, 1:4] = x_meas[_W]
        else:
            idx, frac, uidx = self._shift_weights(elapsed)
            xs, us = self._x_guess, self._u_guess
            xg[:] = xs[idx] + frac * (xs[idx + 1] - xs[idx])
            ug[:] = us[uidx]
            # q and -q are the same attitude: keep the measured one on the side the trajectory linearised at.
            if float(x_meas[_Q] @ xg[0, _Q]) < 0.0:
                x_meas = x_meas.copy()
                x_meas[_Q] = -x_meas[_Q]
            xg[0] = x_meas
            np.maximum(ug[:, 4], 0.0, out=ug[:, 4])

    def _run_rti(self) -> tuple[bool, str]:
        if self._compiled is not None:
            rc = self._compiled()
            return (rc == 0, "" if rc == 0 else f"HPIPM/QP returned failure (code {rc})")
        try:
            out = self._rti_fn(self._x_in.T, self._u_in.T, self._p_in.T)
        except RuntimeError as exc:
            return False, f"QP failed: {str(exc).strip().splitlines()[-1][:200]}"
        self._interp_out = (np.asarray(out[0]).T, np.asarray(out[1]).T)
        return True, ""

    def _solution(self) -> tuple[np.ndarray, np.ndarray]:
        if self._compiled is not None:
            out = self._compiled.outputs
            return out[0].reshape(self.N + 1, NX), out[1].reshape(self.N, NU)
        return self._interp_out

    # --- introspection for tests, logs and the bench ----------------------------------------------------

    @property
    def predicted_states(self) -> np.ndarray | None:
        """(N+1, NX) predicted [v(3), q(4), thrust] trajectory of the last successful solve."""
        return None if self._x_guess is None else self._x_guess.copy()

    @property
    def predicted_inputs(self) -> np.ndarray | None:
        """(N, NU) planned [thrust m/s^2, rates FLU (3), tilt slack] of the last successful solve."""
        return None if self._u_guess is None else self._u_guess.copy()

    @property
    def last_parameters(self) -> np.ndarray:
        """(N+1, NP) stage parameters of the last solve (the bench hands them to the IPOPT baseline)."""
        return self._p_in.copy()

    @property
    def last_initial_state(self) -> np.ndarray:
        """(NX,) the state the last solve started from (measured v, q and the thrust estimate)."""
        return self._x_in[0].copy()
