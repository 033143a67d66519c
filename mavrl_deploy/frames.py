"""The only place frames change: world ENU / body FLU (policy, sim) <-> NED / FRD (MAVLink).

Conventions (REP-103 for ours, MAVLink for theirs):
- world ENU: x east, y north, z up; body FLU: x forward, y left, z up.
- world NED: x north, y east, z down; body FRD: x forward, y right, z down.
- Quaternions are (w, x, y, z) and rotate body vectors into the world: v_world = q * v_body * q^-1.
  (scipy uses (x, y, z, w); MAVLink and PX4 use (w, x, y, z) like us.)
- yaw_enu_rad is measured from +x (east) counter-clockwise; yaw_ned_rad (heading) from north
  clockwise. A drone facing north has yaw_enu = pi/2 and yaw_ned = 0.
- The heading frame is the yaw-only body frame the policy uses (paper Eq. 3): x along the
  heading, z up, no roll or pitch.

All functions are pure and accept arrays of shape (..., 3) or (..., 4). A single vector or quaternion (the
flight loop's case, several hundred calls a second) takes a scalar path: numpy's per-call overhead on a
4-element array is ~10x the arithmetic (the quaternion helpers were 0.4 ms of a 3.4 ms tick before).
"""

from __future__ import annotations

import math

import numpy as np

# ENU <-> NED for world vectors: swap x/y, negate z. A proper rotation (180 deg about (1,1,0)).
_ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# FLU <-> FRD for body vectors: negate y and z. A proper rotation (180 deg about x).
_FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])
# The same two rotations as quaternions (w, x, y, z).
_Q_ENU_TO_NED = np.array([0.0, np.sqrt(0.5), np.sqrt(0.5), 0.0])
_Q_FLU_TO_FRD = np.array([0.0, 1.0, 0.0, 0.0])


def enu_to_ned(vec_enu: np.ndarray) -> np.ndarray:
    """World vector ENU -> NED (positions, velocities, accelerations)."""
    v = np.asarray(vec_enu, dtype=float)
    if v.shape == (3,):
        x, y, z = v.tolist()
        return np.array([y, x, -z])
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


def ned_to_enu(vec_ned: np.ndarray) -> np.ndarray:
    """World vector NED -> ENU (the map is its own inverse)."""
    return enu_to_ned(vec_ned)


def flu_to_frd(vec_flu: np.ndarray) -> np.ndarray:
    """Body vector FLU -> FRD; also body angular rates (roll, pitch, yaw rate)."""
    v = np.asarray(vec_flu, dtype=float)
    if v.shape == (3,):
        x, y, z = v.tolist()
        return np.array([x, -y, -z])
    return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], axis=-1)


def frd_to_flu(vec_frd: np.ndarray) -> np.ndarray:
    """Body vector FRD -> FLU (the map is its own inverse)."""
    return flu_to_frd(vec_frd)


def rates_flu_to_frd(rates_flu_rad_s: np.ndarray) -> np.ndarray:
    """Body angular rates FLU -> FRD: + roll stays, pitch and yaw flip sign."""
    return flu_to_frd(rates_flu_rad_s)


def rates_frd_to_flu(rates_frd_rad_s: np.ndarray) -> np.ndarray:
    """Body angular rates FRD -> FLU."""
    return frd_to_flu(rates_frd_rad_s)


# --- quaternion algebra (w, x, y, z) -------------------------------------------------------


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion with w >= 0 (a canonical sign); raises ValueError on a zero or non-finite q."""
    q = np.asarray(q, dtype=float)
    if q.shape == (4,):
        w, x, y, z = q.tolist()
        n = math.sqrt(w * w + x * x + y * y + z * z)
        if not (math.isfinite(n) and n >= 1e-12):      # inf or nan in any component makes n so
            raise ValueError(f"quaternion {q.tolist()} is zero or not finite; expected a non-zero (w, x, y, z)")
        n = -n if w / n < 0.0 else n
        return np.array([w / n, x / n, y / n, z / n])
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if not np.all(np.isfinite(q)) or np.any(n < 1e-12):
        raise ValueError(f"quaternion {q.tolist()} is zero or not finite; expected a non-zero (w, x, y, z)")
    q = q / n
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_multiply(q1: np.ndarray, q2: np.ndarray) -> np.ndarray:
    """Hamilton product q1 * q2 (apply q2 first, then q1)."""
    q1, q2 = np.asarray(q1, dtype=float), np.asarray(q2, dtype=float)
    if q1.shape == (4,) and q2.shape == (4,):
        w1, x1, y1, z1 = q1.tolist()
        w2, x2, y2, z2 = q2.tolist()
        return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                         w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])
    w1, x1, y1, z1 = np.moveaxis(q1, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(q2, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """Inverse of a unit quaternion."""
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (..., 3, 3) of a unit quaternion: v_world = R @ v_body."""
    q = quat_normalize(q)
    if q.shape == (4,):
        w, x, y, z = q.tolist()
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                         [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                         [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion (w >= 0) of a single 3x3 rotation matrix (Shepperd's method)."""
    m = np.asarray(rot, dtype=float)
    tr = np.trace(m)
    if tr > 0.0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
    return quat_normalize(np.array(q))


def quat_rotate(q: np.ndarray, vec: np.ndarray) -> np.ndarray:
    """Rotate a body vector into the world frame by unit quaternion q."""
    q = np.asarray(q, dtype=float)
    v = np.asarray(vec, dtype=float)
    if q.shape == (4,) and v.shape == (3,):
        w, ux, uy, uz = q.tolist()
        vx, vy, vz = v.tolist()
        tx, ty, tz = 2.0 * (uy * vz - uz * vy), 2.0 * (uz * vx - ux * vz), 2.0 * (ux * vy - uy * vx)
        return np.array([vx + w * tx + (uy * tz - uz * ty), vy + w * ty + (uz * tx - ux * tz),
                         vz + w * tz + (ux * ty - uy * tx)])
    u = q[..., 1:]
    w = q[..., :1]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def quat_from_euler_zyx(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """Quaternion of intrinsic z-y'-x'' (yaw, then pitch, then roll) Euler angles, in whatever
    body/world pair the angles are measured in (aerospace convention in NED/FRD)."""
    cr, sr = np.cos(roll_rad / 2), np.sin(roll_rad / 2)
    cp, sp = np.cos(pitch_rad / 2), np.sin(pitch_rad / 2)
    cy, sy = np.cos(yaw_rad / 2), np.sin(yaw_rad / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


def quat_to_euler_zyx(q: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad of a unit quaternion, z-y'-x'' convention."""
    w, x, y, z = quat_normalize(q)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return float(roll), float(pitch), float(yaw)


def quat_flu_enu_to_frd_ned(q_enu_flu: np.ndarray) -> np.ndarray:
    """Attitude body FLU -> world ENU  ==>  body FRD -> world NED (the MAVLink attitude)."""
    q = quat_multiply(quat_multiply(_Q_ENU_TO_NED, q_enu_flu), _Q_FLU_TO_FRD)
    return quat_normalize(q)


def quat_frd_ned_to_flu_enu(q_ned_frd: np.ndarray) -> np.ndarray:
    """Attitude body FRD -> world NED  ==>  body FLU -> world ENU."""
    q = quat_multiply(quat_multiply(quat_conjugate(_Q_ENU_TO_NED), q_ned_frd), quat_conjugate(_Q_FLU_TO_FRD))
    return quat_normalize(q)


# --- yaw and heading ------------------------------------------------------------------------


def wrap_angle(angle_rad: np.ndarray | float) -> np.ndarray | float:
    """Wrap to [-pi, pi)."""
    return (np.asarray(angle_rad) + np.pi) % (2.0 * np.pi) - np.pi


def yaw_enu_to_ned(yaw_enu_rad: float) -> float:
    """ENU yaw (from east, CCW) -> NED heading (from north, CW)."""
    return float(wrap_angle(np.pi / 2.0 - yaw_enu_rad))


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """NED heading (from north, CW) -> ENU yaw (from east, CCW)."""
    return float(wrap_angle(np.pi / 2.0 - yaw_ned_rad))


def yaw_from_quat_enu_flu(q_enu_flu: np.ndarray) -> np.ndarray:
    """ENU yaw of the body x axis projected on the horizontal plane."""
    q = np.asarray(q_enu_flu, dtype=float)
    if q.shape == (4,):
        w, x, y, z = q.tolist()
        return np.float64(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_from_yaw_enu(yaw_enu_rad: float) -> np.ndarray:
    """Level attitude with the given ENU yaw (body FLU -> world ENU)."""
    return np.array([np.cos(yaw_enu_rad / 2.0), 0.0, 0.0, np.sin(yaw_enu_rad / 2.0)])


def world_to_heading(vec_enu: np.ndarray, yaw_enu_rad: np.ndarray | float) -> np.ndarray:
    """World ENU vector -> heading frame (yaw-only FLU): rotate by -yaw about z."""
    v = np.asarray(vec_enu, dtype=float)
    if v.shape == (3,) and np.ndim(yaw_enu_rad) == 0:
        c, s = math.cos(yaw_enu_rad), math.sin(yaw_enu_rad)
        x, y, z = v.tolist()
        return np.array([c * x + s * y, -s * x + c * y, z])
    c, s = np.cos(yaw_enu_rad), np.sin(yaw_enu_rad)
    return np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1], v[..., 2]], axis=-1)


def heading_to_world(vec_heading: np.ndarray, yaw_enu_rad: np.ndarray | float) -> np.ndarray:
    """Heading frame (yaw-only FLU) -> world ENU: rotate by +yaw about z."""
    v = np.asarray(vec_heading, dtype=float)
    if v.shape == (3,) and np.ndim(yaw_enu_rad) == 0:
        c, s = math.cos(yaw_enu_rad), math.sin(yaw_enu_rad)
        x, y, z = v.tolist()
        return np.array([c * x - s * y, s * x + c * y, z])
    c, s = np.cos(yaw_enu_rad), np.sin(yaw_enu_rad)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1], v[..., 2]], axis=-1)
