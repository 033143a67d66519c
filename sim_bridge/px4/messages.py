"""The simulated PX4's telemetry as pure message builders (no socket): state in, MAVLink message out.

`telemetry_view` converts one physics state into MAVLink frames (NED / FRD) once per telemetry tick;
every message of that tick is built from the same view. The frame maps are frames.py's own, applied
on floats (see fastframes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from mavrl_deploy.frames import enu_to_ned, quat_flu_enu_to_frd_ned, quat_from_yaw_enu, rates_flu_to_frd
from sim_bridge.px4.fastframes import M_ENU_NED, M_FLU_FRD, apply, quat_from_axes
from sim_bridge.px4.modes import px4_base_mode, px4_custom_mode
from sim_bridge.quadrotor import GRAVITY_M_S2

# PX4 SITL's default home (Zurich), used for GLOBAL_POSITION_INT / HOME_POSITION.
HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_AMSL_M = 47.397742, 8.545594, 488.0
EARTH_RADIUS_M = 6_378_137.0
# Earth magnetic field at the home point, NED, gauss (what SIH reports at rest).
MAG_NED_GAUSS = (0.21, 0.017, 0.42)
# From the tlog's SYS_STATUS / AUTOPILOT_VERSION, so tools see the same capabilities and sensor flags.
PX4_SENSORS_PRESENT, PX4_SENSORS_ENABLED, PX4_SENSORS_HEALTH = 16793645, 16859181, 857786431
PX4_CAPABILITIES, PX4_FLIGHT_SW_VERSION, PX4_OS_SW_VERSION = 59647, 17694848, 101854463

# Motor outputs as PX4's defaults map them (PWM_MAIN_MIN / MAX / DISARM, us); SIH streams them at 10 Hz.
PWM_MIN_US, PWM_MAX_US, PWM_DISARMED_US = 1000.0, 2000.0, 900

# Battery: 5-inch quad on a 4S LiPo draws ~10 A at hover (~1.3 A/N plus electronics).
BATTERY_AMPS_PER_NEWTON = 1.2
BATTERY_IDLE_AMPS = 0.4
CELL_FULL_V, CELL_EMPTY_V, CELL_RESISTANCE_OHM = 4.2, 3.5, 0.006

# ODOMETRY covariances: upper-right triangle of the 6x6, NaN off the diagonal (as PX4 sends them).
ODOMETRY_POSE_COV = [math.nan] * 21
ODOMETRY_VEL_COV = [math.nan] * 21
for _i, _var in zip((0, 6, 11, 15, 18, 20), (0.01, 0.01, 0.01, 1e-4, 1e-4, 1e-3), strict=True):
    ODOMETRY_POSE_COV[_i] = _var
    ODOMETRY_VEL_COV[_i] = _var


@dataclass(frozen=True)
class TelemetryView:
    """One tick's state in MAVLink frames (NED / FRD), shared by every message sent in that tick."""

    boot_ms: int
    boot_us: int
    q_ned_frd: list
    euler_ned_frd: tuple
    rates_frd: list
    accel_frd: list
    pos_ned: list
    vel_ned: list
    heading_deg: float
    height_m: float
    pos_enu: np.ndarray
    speed_xy_m_s: float
    climb_m_s: float



def telemetry_view(st, time_s: float) -> TelemetryView:
    """The MAVLink view (NED / FRD) of one QuadState at sim time `time_s`."""
    w, x, y, z = st.q_enu_flu.tolist()
    r = ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
         (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
         (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))
    ax, ay, az = st.accel_enu_m_s2.tolist()
    az += GRAVITY_M_S2
    # Specific force in body FLU = R^T (a + g z): what the accelerometer measures.
    sf_flu = [r[0][i] * ax + r[1][i] * ay + r[2][i] * az for i in range(3)]
    m_en, m_fb = M_ENU_NED, M_FLU_FRD
    # R_ned_frd = M_enu->ned R_enu_flu M_flu->frd^T, column by column (column j = M_en R M_fb[j]);
    # its quaternion has w >= 0, like frames.quat_normalize.
    cols = []
    for j in range(3):
        b = m_fb[j]
        c = (r[0][0] * b[0] + r[0][1] * b[1] + r[0][2] * b[2], r[1][0] * b[0] + r[1][1] * b[1] + r[1][2] * b[2],
             r[2][0] * b[0] + r[2][1] * b[1] + r[2][2] * b[2])
        cols.append(apply(m_en, c))
    q_ned_frd = quat_from_axes(cols[0], cols[1], cols[2])
    pos_ned = apply(m_en, st.pos_enu_m.tolist())
    vel_ned = apply(m_en, st.vel_enu_m_s.tolist())
    rates_frd = apply(m_fb, st.rates_flu_rad_s.tolist())
    accel_frd = apply(m_fb, sf_flu)
    # Euler angles (z-y'-x'') of the NED/FRD quaternion, as frames.quat_to_euler_zyx computes them.
    qw, qx, qy, qz = q_ned_frd
    roll = math.atan2(2 * (qw * qx + qy * qz), 1 - 2 * (qx * qx + qy * qy))
    pitch = math.asin(min(max(2 * (qw * qy - qz * qx), -1.0), 1.0))
    yaw_ned = math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
    pos = st.pos_enu_m
    return TelemetryView(
        boot_ms=int(time_s * 1000.0) & 0xFFFFFFFF, boot_us=int(time_s * 1e6),
        q_ned_frd=list(q_ned_frd), euler_ned_frd=(roll, pitch, yaw_ned), rates_frd=rates_frd,
        accel_frd=accel_frd, pos_ned=pos_ned, vel_ned=vel_ned,
        heading_deg=math.degrees(yaw_ned) % 360.0, height_m=float(pos[2]),
        pos_enu=pos, speed_xy_m_s=math.hypot(st.vel_enu_m_s[0], st.vel_enu_m_s[1]),
        climb_m_s=float(st.vel_enu_m_s[2]))


def heartbeat(mode: tuple[int, int], armed: bool, system_status: int):
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, px4_base_mode(mode[0], armed),
        px4_custom_mode(*mode), system_status, 3)


def attitude(t: TelemetryView):
    w = t.rates_frd
    return mavlink.MAVLink_attitude_message(t.boot_ms, *t.euler_ned_frd, w[0], w[1], w[2])


def attitude_quaternion(t: TelemetryView):
    q, w = t.q_ned_frd, t.rates_frd
    return mavlink.MAVLink_attitude_quaternion_message(t.boot_ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2],
                                                       [0.0, 0.0, 0.0, 0.0])


def highres_imu(t: TelemetryView, noise: list[float]):
    """HIGHRES_IMU with `noise` (6 standard normal draws: accelerometer, gyro) added."""
    acc = [t.accel_frd[i] + 0.05 * noise[i] for i in range(3)]
    gyro = [t.rates_frd[i] + 0.003 * noise[3 + i] for i in range(3)]
    # The earth field (NED) seen in the body: R_ned_frd^T m, with R from the attitude quaternion.
    w, x, y, z = t.q_ned_frd
    mx, my, mz = MAG_NED_GAUSS
    mag = (
        (1 - 2 * (y * y + z * z)) * mx + 2 * (x * y + w * z) * my + 2 * (x * z - w * y) * mz,
        2 * (x * y - w * z) * mx + (1 - 2 * (x * x + z * z)) * my + 2 * (y * z + w * x) * mz,
        2 * (x * z + w * y) * mx + 2 * (y * z - w * x) * my + (1 - 2 * (x * x + y * y)) * mz,
    )
    alt_amsl = HOME_ALT_AMSL_M + t.height_m
    pressure_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt_amsl) ** 5.25588
    return mavlink.MAVLink_highres_imu_message(
        t.boot_us, acc[0], acc[1], acc[2], gyro[0], gyro[1], gyro[2], mag[0], mag[1], mag[2],
        pressure_hpa, 0.0, alt_amsl, 25.0, 0x1BFF, 0)


def lat_lon(pos_enu) -> tuple[int, int]:
    """Latitude, longitude (1e-7 deg) of a local ENU point, flat earth around the home point."""
    lat = HOME_LAT_DEG + math.degrees(pos_enu[1] / EARTH_RADIUS_M)
    lon = HOME_LON_DEG + math.degrees(pos_enu[0] / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
    return int(round(lat * 1e7)), int(round(lon * 1e7))


def enu_from_lat_lon(lat_e7: float, lon_e7: float) -> tuple[float, float]:
    """East, north (m) of a latitude, longitude (1e-7 deg): the inverse of lat_lon."""
    north = math.radians(lat_e7 * 1e-7 - HOME_LAT_DEG) * EARTH_RADIUS_M
    east = math.radians(lon_e7 * 1e-7 - HOME_LON_DEG) * EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))
    return east, north


def global_position_int(t: TelemetryView, home_up_m: float):
    lat, lon = lat_lon(t.pos_enu)
    v = t.vel_ned
    return mavlink.MAVLink_global_position_int_message(
        t.boot_ms, lat, lon, int((HOME_ALT_AMSL_M + t.height_m) * 1000),
        int((t.height_m - home_up_m) * 1000), int(round(v[0] * 100)), int(round(v[1] * 100)),
        int(round(v[2] * 100)), int(round(t.heading_deg * 100)) % 36000)


def local_position_ned(t: TelemetryView):
    p, v = t.pos_ned, t.vel_ned
    return mavlink.MAVLink_local_position_ned_message(t.boot_ms, p[0], p[1], p[2], v[0], v[1], v[2])


def odometry(t: TelemetryView):
    p, v, w = t.pos_ned, t.vel_ned, t.rates_frd
    return mavlink.MAVLink_odometry_message(
        t.boot_us, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED, p[0], p[1], p[2],
        t.q_ned_frd, v[0], v[1], v[2], w[0], w[1], w[2], ODOMETRY_POSE_COV, ODOMETRY_VEL_COV, 0,
        mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)


def timesync(time_s: float):
    return mavlink.MAVLink_timesync_message(0, int(time_s * 1e9))


def altitude(t: TelemetryView, home_up_m: float):
    z = t.height_m
    amsl = HOME_ALT_AMSL_M + z
    return mavlink.MAVLink_altitude_message(t.boot_us, amsl, amsl, z, z - home_up_m, math.nan, z)


def vfr_hud(t: TelemetryView, thrust_norm: float):
    return mavlink.MAVLink_vfr_hud_message(t.speed_xy_m_s, t.speed_xy_m_s, int(t.heading_deg) % 360,
                                           int(round(thrust_norm * 100)), HOME_ALT_AMSL_M + t.height_m,
                                           t.climb_m_s)


def servo_output_raw(boot_us: int, pwm_us: list[int]):
    """SERVO_OUTPUT_RAW port 0 (main outputs 1..8, PX4's disarmed 900 us on the unused ones), as PX4 SIH sends it."""
    pwm = (list(pwm_us) + [PWM_DISARMED_US] * 8)[:8]
    return mavlink.MAVLink_servo_output_raw_message(boot_us & 0xFFFFFFFF, 0, *pwm)


def motor_pwm_us(armed: bool, thrust_norm_per_motor) -> list[int]:
    """PX4's output mapping: 0..1 of a motor's thrust curve -> PWM_MAIN_MIN..MAX; disarmed = PWM_MAIN_DISARM."""
    if not armed:
        return [PWM_DISARMED_US] * len(thrust_norm_per_motor)
    return [int(round(PWM_MIN_US + (PWM_MAX_US - PWM_MIN_US) * min(max(float(u), 0.0), 1.0))) for u in thrust_norm_per_motor]


def attitude_target(boot_ms: int, type_mask: int, q_sp_enu_flu, rates_sp_flu, thrust_norm: float):
    q = quat_flu_enu_to_frd_ned(np.array(q_sp_enu_flu))
    w = rates_flu_to_frd(np.array(rates_sp_flu))
    return mavlink.MAVLink_attitude_target_message(boot_ms, type_mask, q.tolist(),
                                                   w[0], w[1], w[2], thrust_norm)


def battery(cells: int, capacity_mah: float, used_mah: float, thrust_n: float) -> tuple[float, float, float]:
    """(pack volts, amps, remaining 0..1) of the LiPo (linear open-circuit voltage, internal resistance)."""
    soc = max(0.0, 1.0 - used_mah / capacity_mah)
    amps = BATTERY_IDLE_AMPS + BATTERY_AMPS_PER_NEWTON * thrust_n
    volts = cells * (CELL_EMPTY_V + (CELL_FULL_V - CELL_EMPTY_V) * soc - CELL_RESISTANCE_OHM * amps)
    return volts, amps, soc


def sys_status(volts: float, amps: float, soc: float):
    return mavlink.MAVLink_sys_status_message(
        PX4_SENSORS_PRESENT, PX4_SENSORS_ENABLED, PX4_SENSORS_HEALTH, 200, int(volts * 1000), int(amps * 100),
        int(round(soc * 100)), 0, 0, 0, 0, 0, 0, 0, 0, 1)


def battery_status(volts: float, amps: float, soc: float, used_mah: float):
    cells = [int(volts * 1000)] + [65535] * 9
    return mavlink.MAVLink_battery_status_message(
        0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767, cells, int(amps * 100),
        int(used_mah), -1, int(round(soc * 100)), 0, mavlink.MAV_BATTERY_CHARGE_STATE_OK,
        [0, 0, 0, 0], 0, 0)


def extended_sys_state(landed_state: int):
    return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, landed_state)


def home_position(home_enu_m: np.ndarray, home_yaw_enu_rad: float):
    lat, lon = lat_lon(home_enu_m)
    h = enu_to_ned(home_enu_m)
    q = quat_flu_enu_to_frd_ned(quat_from_yaw_enu(home_yaw_enu_rad))
    return mavlink.MAVLink_home_position_message(lat, lon, int((HOME_ALT_AMSL_M + home_enu_m[2]) * 1000),
                                                 h[0], h[1], h[2], list(q), 0.0, 0.0, 0.0, 0)


def autopilot_version():
    return mavlink.MAVLink_autopilot_version_message(
        PX4_CAPABILITIES, PX4_FLIGHT_SW_VERSION, PX4_FLIGHT_SW_VERSION, PX4_OS_SW_VERSION, 1,
        [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x4D41_5652_4C53_494D, [0] * 18)
