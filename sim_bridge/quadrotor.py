"""Rigid-body quadrotor dynamics with a PX4-like body-rate PID, motor lag, drag, ground and obstacle contact.

Inputs are what an autopilot's inner loop receives (PX4 `vehicle_rates_setpoint`): body rates in FRD and a
normalised collective thrust 0..1, carried by `mavrl_deploy.records.RateThrustCommand`. The state is kept in
world ENU / body FLU (docs/architecture.md); FRD rates are converted once through `mavrl_deploy.frames`.

Model, integrated at `physics_rate_hz` (>= 500 Hz) with semi-implicit Euler and an exact quaternion
exponential for the attitude:
- thrust: normalised u -> newtons through the quadratic through (0, 0), (hover_thrust, weight) and
  (1, thrust_to_weight * weight): PX4's MPC_THR_HOVER maps to weight, full stick to T/W (see
  `thrust_curve_coeffs`); the equivalent PX4 THR_MDL_FAC is `implied_thrust_curve_quadratic`;
- rate loop: PID on the body-rate error in angular-acceleration units (like PX4's mc_rate_control with
  MC_*RATE_P/I/D, integrator frozen on the ground and while the allocation saturates, D on the measurement),
  times the inertia = the torque it asks for; rate setpoints clipped to max_rate_rad_s / max_yaw_rate_rad_s
  (PX4 MC_ROLLRATE_MAX, MC_YAWRATE_MAX);
- mixer: four motors of an X quad at `arm_length_m` (yaw from the propellers' reaction torque,
  `yaw_moment_per_thrust_m`), each 0..T_max/4, allocated the way PX4's control allocator does with airmode
  off (ControlAllocationSequentialDesaturation): when a motor would leave its range the collective thrust is
  only ever lowered, then roll and pitch are cut, and yaw goes last. A rate demand beyond the torque
  authority therefore costs thrust (the vehicle sinks) and tracking; `motor_stats` counts how often;
- motors: first-order lag (time constant `motor_time_constant_s`) on each motor's thrust;
- translation: gravity, thrust along body +z, linear drag per unit mass in body axes (`drag_coeff_per_s`),
  and a seeded Gauss-Markov gust (`gust_std_m_s2`) so runs are deterministic for a seed but not noise-free;
- ground (z = 0 ENU): sitting or landing gently is contact (no crash); touching it faster than
  `GROUND_CRASH_SPEED_M_S` or tilted more than `GROUND_CRASH_TILT_DEG` is a crash;
- obstacles: `sim_bridge.world.sdf.distance_to_obstacles(world, points)` below `radius_m` at any physics step is
  a crash. After a crash the vehicle stays where it hit until `reset`.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from numba import njit

from mavrl_deploy.airframe_limits import moment_arm_m
from mavrl_deploy.config import AirframeConfig
from mavrl_deploy.frames import quat_from_yaw_enu, quat_to_matrix, rates_frd_to_flu
from mavrl_deploy.records import RateThrustCommand
from mavrl_deploy.thrust_curve import thrust_curve_coeffs
from sim_bridge.motor_mix import PITCH_MIX, ROLL_MIX, YAW_MIX, allocate_motors

GRAVITY_M_S2 = 9.80665
# Rate PID gains in angular-acceleration units (rad/s^2 per rad/s, per rad, per rad/s^2). With the 30 ms
# motor lag, P = 20 gives a rate loop of ~26 rad/s natural frequency and ~0.65 damping, about what a tuned
# PX4 5-inch rate loop achieves; yaw is softer, as on PX4 (MC_YAWRATE_P is about half of MC_ROLLRATE_P).
RATE_P = (20.0, 20.0, 10.0)
RATE_I = (4.0, 4.0, 2.0)
RATE_D = (0.2, 0.2, 0.0)
# Limit of the integrator's contribution (PX4 MC_RR_INT_LIM 0.3 of full torque; ours in rad/s^2).
RATE_I_LIMIT_RAD_S2 = (30.0, 30.0, 10.0)
# Ground contact: a drop from ~0.2 m lands at 2 m/s; anything faster, or landing on its side, breaks props.
GROUND_CRASH_SPEED_M_S = 2.0
GROUND_CRASH_TILT_DEG = 60.0
# Gust model: first-order Gauss-Markov acceleration disturbance (light breeze around a small quad).
GUST_TIME_CONSTANT_S = 1.0

# Layout of the packed state vector used by the compiled integrator: _MOTORS holds the four motor thrusts (N);
# the counters behind `motor_stats` follow the time.
_POS, _VEL, _Q, _W, _MOTORS, _INT, _GUST, _ACC = 0, 3, 6, 10, 13, 17, 20, 23
_ON_GROUND, _T = 26, 27
_AIR_STEPS, _SAT_STEPS, _THRUST_CMD_SUM, _THRUST_ALLOC_SUM, _PREV_SAT = 28, 29, 30, 31, 32
_STATE_LEN = 33


@dataclass(frozen=True)
class QuadState:
    """The true vehicle state (world ENU, body FLU, SI units)."""

    t_s: float
    pos_enu_m: np.ndarray          # (3,) body origin in world ENU
    vel_enu_m_s: np.ndarray        # (3,)
    q_enu_flu: np.ndarray          # (4,) (w, x, y, z) body FLU -> world ENU
    rates_flu_rad_s: np.ndarray    # (3,) body angular rates, FLU
    thrust_n: float                # collective thrust actually produced (after motor lag)
    accel_enu_m_s2: np.ndarray     # (3,) true kinematic acceleration (specific force + gravity)
    on_ground: bool = False        # resting on the ground plane (contact, not a crash)

    @property
    def specific_force_flu_m_s2(self) -> np.ndarray:
        """What an accelerometer measures, in body FLU (about (0, 0, +9.81) at rest)."""
        rot = quat_to_matrix(self.q_enu_flu)
        return rot.T @ (self.accel_enu_m_s2 + np.array([0.0, 0.0, GRAVITY_M_S2]))


@dataclass(frozen=True)
class MotorStats:
    """How often the airborne vehicle asked its motors for more than they give (PX4's allocator saturation)."""

    airborne_s: float
    saturated_fraction: float      # share of airborne physics steps with a motor pinned at 0 or full thrust
    thrust_delivered_ratio: float  # collective thrust the allocation kept / collective thrust commanded

    def describe(self) -> str:
        return (f"motor saturation {100.0 * self.saturated_fraction:.1f} % of {self.airborne_s:.1f} s airborne, "
                f"thrust delivered {100.0 * self.thrust_delivered_ratio:.1f} % of commanded")


@dataclass(frozen=True)
class CrashReport:
    """Where and when the vehicle hit something."""

    t_s: float
    pos_enu_m: np.ndarray          # (3,) where it hit, world ENU
    what: str                      # "ground" or "obstacle"
    speed_m_s: float               # speed at contact

    def describe(self) -> str:
        p = self.pos_enu_m
        return (f"crash into {self.what} at t={self.t_s:.2f} s, ENU ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) m, "
                f"speed {self.speed_m_s:.2f} m/s")


def implied_thrust_curve_quadratic(airframe: AirframeConfig) -> float:
    """The PX4 THR_MDL_FAC (thrust = T_max((1-k)u + k u^2)) that hover_thrust and thrust_to_weight imply."""
    a, b = thrust_curve_coeffs(airframe)
    return b / (a + b)


def thrust_norm_to_newton(airframe: AirframeConfig, u: float | np.ndarray) -> float | np.ndarray:
    """Normalised collective thrust (clipped to 0..1) -> newtons."""
    a, b = thrust_curve_coeffs(airframe)
    uc = np.clip(u, 0.0, 1.0)
    out = airframe.mass_kg * GRAVITY_M_S2 * (a * uc + b * uc * uc)
    return float(out) if np.ndim(out) == 0 else out


def newton_to_thrust_norm(airframe: AirframeConfig, f_n: float | np.ndarray) -> float | np.ndarray:
    """Collective thrust in newtons -> normalised 0..1 (clipped to what the motors can give)."""
    a, b = thrust_curve_coeffs(airframe)
    if isinstance(f_n, (float, int)):  # the sim autopilot calls this every tick: skip numpy for scalars
        y = min(max(f_n / (airframe.mass_kg * GRAVITY_M_S2), 0.0), a + b)
        u = y / a if abs(b) < 1e-9 else (-a + math.sqrt(max(a * a + 4.0 * b * y, 0.0))) / (2.0 * b)
        return min(max(u, 0.0), 1.0)
    y = np.clip(np.asarray(f_n, dtype=float) / (airframe.mass_kg * GRAVITY_M_S2), 0.0, a + b)
    if abs(b) < 1e-9:
        u = y / a
    else:
        u = (-a + np.sqrt(np.maximum(a * a + 4.0 * b * y, 0.0))) / (2.0 * b)
    u = np.clip(u, 0.0, 1.0)
    return float(u) if np.ndim(u) == 0 else u


@njit(cache=True)
def _integrate(x, cmd_w, thrust_cmd_n, prm, n_steps, dt, gust_noise, out_pos, out_speed, sp):
    """Integrate n_steps physics steps in place on state x; returns the index of a ground crash or -1."""
    mass, t_max, tau_m = prm[0], prm[1], prm[2]
    jx, jy, jz = prm[3], prm[4], prm[5]
    dx, dy, dz = prm[6], prm[7], prm[8]
    arm, k_yaw = prm[9], prm[10]
    g = prm[11]
    gust_std, gust_tc = prm[12], prm[13]
    crash_speed, crash_cos_tilt = prm[14], prm[15]
    kp0, kp1, kp2 = prm[16], prm[17], prm[18]
    ki0, ki1, ki2 = prm[19], prm[20], prm[21]
    kd0, kd1, kd2 = prm[22], prm[23], prm[24]
    il0, il1, il2 = prm[25], prm[26], prm[27]
    f_max = 0.25 * t_max
    lag = 1.0 - math.exp(-dt / tau_m) if tau_m > 0.0 else 1.0
    gust_a = math.exp(-dt / gust_tc)
    gust_b = gust_std * math.sqrt(1.0 - gust_a * gust_a)
    t_cmd = min(max(thrust_cmd_n, 0.0), t_max)
    mr, mp, my = ROLL_MIX, PITCH_MIX, YAW_MIX
    for k in range(n_steps):
        wx, wy, wz = x[10], x[11], x[12]
        on_ground = x[26] > 0.5
        # Torques the four motors give now (FLU, N m).
        m0, m1, m2, m3 = x[13], x[14], x[15], x[16]
        qx_n = arm * (mr[0] * m0 + mr[1] * m1 + mr[2] * m2 + mr[3] * m3)
        qy_n = arm * (mp[0] * m0 + mp[1] * m1 + mp[2] * m2 + mp[3] * m3)
        qz_n = k_yaw * (my[0] * m0 + my[1] * m1 + my[2] * m2 + my[3] * m3)
        # Rate PID (PX4 mc_rate_control: integrator frozen while landed or while the allocation saturates,
        # D on the measured rate).
        ex, ey, ez = cmd_w[0] - wx, cmd_w[1] - wy, cmd_w[2] - wz
        if not on_ground and x[_PREV_SAT] < 0.5:
            x[17] = min(max(x[17] + ex * dt, -il0 / ki0), il0 / ki0) if ki0 > 0 else 0.0
            x[18] = min(max(x[18] + ey * dt, -il1 / ki1), il1 / ki1) if ki1 > 0 else 0.0
            x[19] = min(max(x[19] + ez * dt, -il2 / ki2), il2 / ki2) if ki2 > 0 else 0.0
        ax_c = kp0 * ex + ki0 * x[17]
        ay_c = kp1 * ey + ki1 * x[18]
        az_c = kp2 * ez + ki2 * x[19]
        # D term on the measured angular acceleration: alpha = J^-1 (tau - w x Jw).
        hx, hy, hz = jx * wx, jy * wy, jz * wz
        gx, gy, gz = wy * hz - wz * hy, wz * hx - wx * hz, wx * hy - wy * hx
        alx, aly, alz = (qx_n - gx) / jx, (qy_n - gy) / jy, (qz_n - gz) / jz
        ax_c -= kd0 * alx
        ay_c -= kd1 * aly
        az_c -= kd2 * alz
        # Mixer with PX4's desaturation: what the motors are asked for, not what the rate loop wanted.
        saturated = allocate_motors(sp, t_cmd, jx * ax_c + gx, jy * ay_c + gy, jz * az_c + gz, arm, k_yaw, f_max)
        if not on_ground:
            x[_AIR_STEPS] += 1.0
            x[_THRUST_CMD_SUM] += t_cmd
            x[_THRUST_ALLOC_SUM] += sp[0] + sp[1] + sp[2] + sp[3]
            if saturated:
                x[_SAT_STEPS] += 1.0
        x[_PREV_SAT] = 1.0 if saturated else 0.0
        # Motors: first-order lag each.
        x[13] += (sp[0] - x[13]) * lag
        x[14] += (sp[1] - x[14]) * lag
        x[15] += (sp[2] - x[15]) * lag
        x[16] += (sp[3] - x[16]) * lag
        m0, m1, m2, m3 = x[13], x[14], x[15], x[16]
        thrust_n = m0 + m1 + m2 + m3
        qx_n = arm * (mr[0] * m0 + mr[1] * m1 + mr[2] * m2 + mr[3] * m3)
        qy_n = arm * (mp[0] * m0 + mp[1] * m1 + mp[2] * m2 + mp[3] * m3)
        qz_n = k_yaw * (my[0] * m0 + my[1] * m1 + my[2] * m2 + my[3] * m3)
        # Rotation: Euler's equation, then the exact quaternion exponential for constant w over dt.
        wx += (qx_n - gx) / jx * dt
        wy += (qy_n - gy) / jy * dt
        wz += (qz_n - gz) / jz * dt
        qw, qx, qy, qz = x[6], x[7], x[8], x[9]
        wn = math.sqrt(wx * wx + wy * wy + wz * wz)
        half = 0.5 * wn * dt
        if wn > 1e-12:
            s = math.sin(half) / wn
            rw, rx, ry, rz = math.cos(half), wx * s, wy * s, wz * s
            qw, qx, qy, qz = (qw * rw - qx * rx - qy * ry - qz * rz,
                              qw * rx + qx * rw + qy * rz - qz * ry,
                              qw * ry - qx * rz + qy * rw + qz * rx,
                              qw * rz + qx * ry - qy * rx + qz * rw)
            qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            qw, qx, qy, qz = qw / qn, qx / qn, qy / qn, qz / qn
        # Rotation matrix body FLU -> world ENU.
        r00 = 1 - 2 * (qy * qy + qz * qz)
        r01 = 2 * (qx * qy - qw * qz)
        r02 = 2 * (qx * qz + qw * qy)
        r10 = 2 * (qx * qy + qw * qz)
        r11 = 1 - 2 * (qx * qx + qz * qz)
        r12 = 2 * (qy * qz - qw * qx)
        r20 = 2 * (qx * qz - qw * qy)
        r21 = 2 * (qy * qz + qw * qx)
        r22 = 1 - 2 * (qx * qx + qy * qy)
        # Translation: thrust along body z, drag in body axes, gust, gravity.
        vx, vy, vz = x[3], x[4], x[5]
        bvx = r00 * vx + r10 * vy + r20 * vz
        bvy = r01 * vx + r11 * vy + r21 * vz
        bvz = r02 * vx + r12 * vy + r22 * vz
        fbx, fby, fbz = -dx * bvx, -dy * bvy, thrust_n / mass - dz * bvz
        x[20] = gust_a * x[20] + gust_b * gust_noise[k, 0]
        x[21] = gust_a * x[21] + gust_b * gust_noise[k, 1]
        x[22] = gust_a * x[22] + gust_b * gust_noise[k, 2]
        acx = r00 * fbx + r01 * fby + r02 * fbz + x[20]
        acy = r10 * fbx + r11 * fby + r12 * fbz + x[21]
        acz = r20 * fbx + r21 * fby + r22 * fbz + x[22] - g
        vx += acx * dt
        vy += acy * dt
        vz += acz * dt
        px, py, pz = x[0] + vx * dt, x[1] + vy * dt, x[2] + vz * dt
        x[27] += dt
        if pz <= 0.0:
            speed = math.sqrt(vx * vx + vy * vy + vz * vz)
            if speed > crash_speed or r22 < crash_cos_tilt:
                x[0], x[1], x[2] = px, py, 0.0
                x[3], x[4], x[5] = 0.0, 0.0, 0.0
                x[6], x[7], x[8], x[9] = qw, qx, qy, qz
                x[10], x[11], x[12] = 0.0, 0.0, 0.0
                out_pos[k, 0], out_pos[k, 1], out_pos[k, 2] = px, py, 0.0
                out_speed[k] = speed
                return k
            # Resting contact: the legs stop the fall and hold the vehicle level; yaw is kept.
            yaw = math.atan2(r10, r00)
            qw, qx, qy, qz = math.cos(0.5 * yaw), 0.0, 0.0, math.sin(0.5 * yaw)
            px, py, pz, vx, vy, vz = x[0], x[1], 0.0, 0.0, 0.0, 0.0
            acx, acy, acz = 0.0, 0.0, 0.0
            wx, wy, wz = 0.0, 0.0, 0.0
            x[17], x[18], x[19] = 0.0, 0.0, 0.0
            # the legs take the torque: the motors share the collective thrust evenly
            x[13] = x[14] = x[15] = x[16] = 0.25 * thrust_n
            x[26] = 1.0
        else:
            x[26] = 0.0
        x[0], x[1], x[2] = px, py, pz
        x[3], x[4], x[5] = vx, vy, vz
        x[6], x[7], x[8], x[9] = qw, qx, qy, qz
        x[10], x[11], x[12] = wx, wy, wz
        x[23], x[24], x[25] = acx, acy, acz
        out_pos[k, 0], out_pos[k, 1], out_pos[k, 2] = px, py, pz
        out_speed[k] = math.sqrt(vx * vx + vy * vy + vz * vz)
    return -1


class Quadrotor:
    """A simulated quadrotor flown by body-rate + thrust commands; deterministic for a seed.

    `step(cmd, dt_s)` integrates round(dt_s * physics_rate_hz) physics steps (at least one) holding the
    command, like a zero-order hold between autopilot ticks, and returns the new state. `step_flu` is the
    same with FLU rates and no return value (the sim autopilot's per-tick path); `state` is built on
    demand. `crash` is set (and the vehicle frozen) on the first contact that is a crash.
    """

    def __init__(self, airframe: AirframeConfig, world=None, seed: int = 0, physics_rate_hz: float = 500.0,
                 gust_std_m_s2: float = 0.05) -> None:
        if physics_rate_hz < 500.0:
            raise ValueError(f"Quadrotor: physics_rate_hz = {physics_rate_hz}; expected >= 500 Hz")
        self.airframe = airframe
        self.world = world
        self.physics_rate_hz = float(physics_rate_hz)
        self.physics_dt_s = 1.0 / self.physics_rate_hz
        self.seed = int(seed)
        a, b = thrust_curve_coeffs(airframe)
        k_implied = b / (a + b)
        if abs(k_implied - airframe.thrust_curve_quadratic) > 0.05:
            warnings.warn(f"airframe.thrust_curve_quadratic = {airframe.thrust_curve_quadratic} disagrees with "
                          f"hover_thrust = {airframe.hover_thrust} and thrust_to_weight = {airframe.thrust_to_weight}, "
                          f"which imply {k_implied:.3f}; the sim uses the curve through hover_thrust and T/W",
                          stacklevel=2)
        weight_n = airframe.mass_kg * GRAVITY_M_S2
        self.max_thrust_n = weight_n * (a + b)
        self.hover_thrust_n = weight_n
        jx, jy, jz = airframe.inertia_kg_m2
        dxd, dyd, dzd = airframe.drag_coeff_per_s
        self._prm = np.array([
            airframe.mass_kg, self.max_thrust_n, airframe.motor_time_constant_s,
            jx, jy, jz, dxd, dyd, dzd, moment_arm_m(airframe), airframe.yaw_moment_per_thrust_m, GRAVITY_M_S2,
            gust_std_m_s2, GUST_TIME_CONSTANT_S,
            GROUND_CRASH_SPEED_M_S, math.cos(math.radians(GROUND_CRASH_TILT_DEG)),
            *RATE_P, *RATE_I, *RATE_D, *RATE_I_LIMIT_RAD_S2,
        ], dtype=np.float64)
        self._max_rates = (airframe.max_rate_rad_s, airframe.max_rate_rad_s, airframe.max_yaw_rate_rad_s)
        self._weight_n, self._curve_a, self._curve_b = weight_n, a, b
        self._cmd_w = np.zeros(3)
        self._motor_sp = np.zeros(4)
        self._buf_n = 0
        self._out_pos = np.empty((0, 3))
        self._out_speed = np.empty(0)
        self._x = np.zeros(_STATE_LEN)
        self._state: QuadState | None = None
        self.crash: CrashReport | None = None
        self.reset((0.0, 0.0, 0.0), on_ground=True)

    # --- thrust mapping -------------------------------------------------------------------------

    def thrust_norm_to_newton(self, u: float | np.ndarray) -> float | np.ndarray:
        return thrust_norm_to_newton(self.airframe, u)

    def newton_to_thrust_norm(self, f_n: float | np.ndarray) -> float | np.ndarray:
        return newton_to_thrust_norm(self.airframe, f_n)

    # --- simulation -----------------------------------------------------------------------------

    def reset(self, pos_enu_m, yaw_enu_rad: float = 0.0, vel_enu_m_s=(0.0, 0.0, 0.0), on_ground: bool = False,
              t_s: float = 0.0) -> QuadState:
        """Place the vehicle: on the ground (z forced to 0, motors idle) or in the air hovering (thrust = weight)."""
        pos = np.asarray(pos_enu_m, dtype=float).reshape(3)
        vel = np.asarray(vel_enu_m_s, dtype=float).reshape(3)
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel)) and math.isfinite(yaw_enu_rad)):
            raise ValueError(f"Quadrotor.reset: pos {pos.tolist()}, vel {vel.tolist()}, yaw {yaw_enu_rad} must be finite")
        if not on_ground and pos[2] <= 0.0:
            raise ValueError(f"Quadrotor.reset: pos z = {pos[2]} m is at or below the ground; pass on_ground=True "
                             "or a height > 0")
        x = np.zeros(_STATE_LEN)
        x[_POS:_POS + 3] = pos
        x[_Q:_Q + 4] = quat_from_yaw_enu(yaw_enu_rad)
        if on_ground:
            x[_POS + 2] = 0.0
            x[_ON_GROUND] = 1.0
        else:
            x[_VEL:_VEL + 3] = vel
            x[_MOTORS:_MOTORS + 4] = 0.25 * self.hover_thrust_n
        x[_T] = t_s
        self._x = x
        self._rng = np.random.default_rng(self.seed)
        self._noise = np.empty((0, 3))
        self._noise_i = 0
        self._clearance_m = 0.0  # forces an obstacle query on the next step
        self._travelled_m = 0.0
        self.crash = None
        self._state = None
        if self.world is not None:
            self._check_obstacles(x[None, _POS:_POS + 3].copy(), np.array([float(np.linalg.norm(x[_VEL:_VEL + 3]))]),
                                  t_s - self.physics_dt_s, self.physics_dt_s)
        return self.state

    def step(self, cmd: RateThrustCommand, dt_s: float) -> QuadState:
        """Hold `cmd` (FRD rates, thrust 0..1) for dt_s (whole physics steps, at least one); returns the new state."""
        rates_frd = np.asarray(cmd.rates_frd_rad_s, dtype=float)
        if rates_frd.shape != (3,) or not np.all(np.isfinite(rates_frd)):
            raise ValueError(f"Quadrotor.step: command rates {rates_frd.tolist()} must be 3 finite FRD rates (rad/s)")
        self.step_flu(rates_frd_to_flu(rates_frd), cmd.thrust_norm, dt_s)
        return self.state

    def step_flu(self, rates_flu_rad_s, thrust_norm: float, dt_s: float) -> None:
        """`step` with the rate setpoint already in body FLU (the sim autopilot's own controllers use this).

        Returns nothing, so that a caller that does not look at every step does not pay for the record;
        read `state` (built on demand) or the cheap `on_ground` / `thrust_n`.
        """
        if self.crash is not None:
            return
        if not (math.isfinite(thrust_norm) and dt_s > 0.0 and math.isfinite(dt_s)):
            raise ValueError(f"Quadrotor.step: thrust {thrust_norm} must be finite and dt_s = {dt_s} positive")
        n = max(1, int(round(dt_s * self.physics_rate_hz)))
        mr = self._max_rates
        w = self._cmd_w
        w[0] = min(max(float(rates_flu_rad_s[0]), -mr[0]), mr[0])
        w[1] = min(max(float(rates_flu_rad_s[1]), -mr[1]), mr[1])
        w[2] = min(max(float(rates_flu_rad_s[2]), -mr[2]), mr[2])
        u = min(max(float(thrust_norm), 0.0), 1.0)
        thrust_n = self._weight_n * (self._curve_a * u + self._curve_b * u * u)
        if n != self._buf_n:
            self._buf_n = n
            self._out_pos = np.empty((n, 3))
            self._out_speed = np.empty(n)
        if self._noise_i + n > len(self._noise):  # draw the gust noise in blocks: one RNG call per ~8 s
            self._noise = self._rng.standard_normal((max(4096, n), 3))
            self._noise_i = 0
        noise = self._noise[self._noise_i:self._noise_i + n]
        self._noise_i += n
        t0 = self._x[_T]
        hit = _integrate(self._x, w, thrust_n, self._prm, n, self.physics_dt_s, noise, self._out_pos, self._out_speed,
                         self._motor_sp)
        if hit >= 0:
            t_hit = t0 + (hit + 1) * self.physics_dt_s
            self.crash = CrashReport(t_hit, self._out_pos[hit].copy(), "ground", float(self._out_speed[hit]))
            self._x[_T] = t_hit
            self._freeze()
            return
        if self.world is not None:
            # The signed distance is 1-Lipschitz: until the path since the last check is longer than that
            # check's clearance, no point on it can be inside an obstacle, so the query can wait.
            self._travelled_m += float(self._out_speed.sum()) * self.physics_dt_s
            if self._travelled_m >= self._clearance_m:
                self._check_obstacles(self._out_pos, self._out_speed, t0, self.physics_dt_s)
                if self.crash is not None:
                    return
        self._state = None
        return

    @property
    def state(self) -> QuadState:
        """The current state (built on first access after a step, then shared)."""
        if self._state is None:
            self._state = self._snapshot()
        return self._state

    @property
    def on_ground(self) -> bool:
        """`state.on_ground` without building the state record (the autopilot asks every tick)."""
        return bool(self._x[_ON_GROUND] > 0.5)

    @property
    def thrust_n(self) -> float:
        """Collective thrust the motors give now (N)."""
        return float(self._x[_MOTORS:_MOTORS + 4].sum())

    @property
    def motor_thrusts_n(self) -> np.ndarray:
        """The four motor thrusts (N), PX4 quad-x order (front right, rear left, front left, rear right)."""
        return self._x[_MOTORS:_MOTORS + 4].copy()

    @property
    def motor_stats(self) -> MotorStats:
        """Allocator saturation since the last `reset` (airborne steps only: on the ground idle motors are at 0)."""
        x = self._x
        air = float(x[_AIR_STEPS])
        return MotorStats(airborne_s=air * self.physics_dt_s,
                          saturated_fraction=float(x[_SAT_STEPS]) / air if air > 0 else 0.0,
                          thrust_delivered_ratio=(float(x[_THRUST_ALLOC_SUM]) / float(x[_THRUST_CMD_SUM])
                                                  if x[_THRUST_CMD_SUM] > 0 else 1.0))

    # --- internals ------------------------------------------------------------------------------

    def _check_obstacles(self, pos: np.ndarray, speed: np.ndarray, t0: float, dt: float) -> None:
        from sim_bridge.world.sdf import distance_to_obstacles

        dist = np.asarray(distance_to_obstacles(self.world, pos), dtype=float)
        self._clearance_m = float(dist.min()) - self.airframe.radius_m
        self._travelled_m = 0.0
        inside = np.nonzero(dist < self.airframe.radius_m)[0]
        if inside.size:
            i = int(inside[0])
            self.crash = CrashReport(t0 + (i + 1) * dt, pos[i].copy(), "obstacle", float(speed[i]))
            self._x[_POS:_POS + 3] = pos[i]
            self._x[_T] = self.crash.t_s
            self._freeze()

    def _freeze(self) -> None:
        """A crashed vehicle stops where it hit, motors off."""
        x = self._x
        x[_VEL:_VEL + 3] = 0.0
        x[_W:_W + 3] = 0.0
        x[_ACC:_ACC + 3] = 0.0
        x[_MOTORS:_MOTORS + 4] = 0.0
        self._state = None

    def _snapshot(self) -> QuadState:
        x = self._x
        q = x[_Q:_Q + 4].copy()
        if q[0] < 0.0:  # the canonical sign of frames.quat_normalize (the integrator keeps |q| = 1)
            q = -q
        return QuadState(
            t_s=float(x[_T]),
            pos_enu_m=x[_POS:_POS + 3].copy(),
            vel_enu_m_s=x[_VEL:_VEL + 3].copy(),
            q_enu_flu=q,
            rates_flu_rad_s=x[_W:_W + 3].copy(),
            thrust_n=float(x[_MOTORS:_MOTORS + 4].sum()),
            accel_enu_m_s2=x[_ACC:_ACC + 3].copy(),
            on_ground=bool(x[_ON_GROUND] > 0.5),
        )
