"""The camera bridge's input check: an autopilot's reported pose -> the world pose to render a frame at, or why not.

The autopilot reports position (LOCAL_POSITION_NED) and attitude (ATTITUDE_QUATERNION / ATTITUDE) in separate
messages with their own boot stamps. A frame needs one pose at one instant: the newer sample's stamp, the older
sample carried forward to it (position by its velocity, attitude by its body rates), and only when the two lie
within `max_skew_s` of each other. A pose that is missing, not finite, beyond the limits below or older than
`max_age_s` gives no frame: a frame at a wrong pose would show the daemon obstacles where they are not.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mavrl_deploy import frames


@dataclass(frozen=True)
class BridgeLimits:
    """What a pose must satisfy before the bridge renders it."""

    max_age_s: float = 0.1          # flight clock now - the older sample's measurement time
    max_skew_s: float = 0.05        # position stamp vs attitude stamp (PX4: LOCAL_POSITION_NED 30-50 Hz)
    max_abs_pos_m: float = 10_000.0  # |local position| per axis (beyond it the estimate is garbage)
    max_speed_m_s: float = 100.0
    max_rate_rad_s: float = 35.0    # |body rate| per axis (2000 deg/s, a gyro's full scale)

    def __post_init__(self) -> None:
        for name in ("max_age_s", "max_skew_s", "max_abs_pos_m", "max_speed_m_s", "max_rate_rad_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0.0):
                raise ValueError(f"BridgeLimits.{name} = {v!r}; expected a finite number > 0")


@dataclass(frozen=True)
class BridgePose:
    """One renderable pose: world ENU position, body FLU -> world ENU attitude, at the autopilot's boot time."""

    stamp_boot_s: float             # exposure time on the autopilot's boot clock (MAVLink time_boot_ms)
    pos_enu_m: np.ndarray           # (3,) in the world: the autopilot's local position + the origin's place
    q_enu_flu: np.ndarray           # (4,) w, x, y, z


def _finite(*arrays) -> bool:
    return all(np.all(np.isfinite(np.asarray(a, dtype=float))) for a in arrays)


def pose_from_telemetry(tm, now_s: float, limits: BridgeLimits,
                        origin_enu_m: np.ndarray) -> BridgePose | str:
    """The pose to render for Telemetry `tm` at flight-clock time now_s, or a sentence saying why there is none.

    origin_enu_m: where the autopilot's local origin lies in the world (ENU m; axes aligned, as the world is ENU)."""
    if tm is None:
        return "no heartbeat from the autopilot yet"
    if not (math.isfinite(tm.pos_t_s) and math.isfinite(tm.pos_boot_s)):
        return "no LOCAL_POSITION_NED yet"
    if not (math.isfinite(tm.att_t_s) and math.isfinite(tm.att_boot_s)):
        return "no ATTITUDE_QUATERNION / ATTITUDE yet"
    pos, vel = np.asarray(tm.pos_enu_m, float), np.asarray(tm.vel_enu_m_s, float)
    q, rates = np.asarray(tm.q_enu_flu, float), np.asarray(tm.rates_flu_rad_s, float)
    if not _finite(pos, vel, q, rates):
        return "the pose has a NaN or infinite field"
    if np.max(np.abs(pos)) > limits.max_abs_pos_m:
        return f"position {pos.tolist()} m is beyond +-{limits.max_abs_pos_m:g} m"
    if np.max(np.abs(vel)) > limits.max_speed_m_s:
        return f"velocity {vel.tolist()} m/s is beyond +-{limits.max_speed_m_s:g} m/s"
    if np.max(np.abs(rates)) > limits.max_rate_rad_s:
        return f"body rates {rates.tolist()} rad/s are beyond +-{limits.max_rate_rad_s:g} rad/s"
    if abs(float(np.linalg.norm(q)) - 1.0) > 1e-3:
        return f"attitude quaternion {q.tolist()} is not a unit quaternion"
    age = now_s - min(tm.pos_t_s, tm.att_t_s)
    if not age <= limits.max_age_s:
        return f"the pose is {age * 1e3:.0f} ms old (limit {limits.max_age_s * 1e3:.0f} ms)"
    skew = float(tm.att_boot_s - tm.pos_boot_s)     # > 0: the attitude is the newer sample
    if abs(skew) > limits.max_skew_s:
        return (f"position and attitude stamps are {abs(skew) * 1e3:.0f} ms apart "
                f"(limit {limits.max_skew_s * 1e3:.0f} ms)")
    if skew >= 0.0:
        stamp, pos_now, q_now = float(tm.att_boot_s), pos + vel * skew, q
    else:
        stamp, pos_now, q_now = float(tm.pos_boot_s), pos, rotate_by_body_rates(q, rates, -skew)
    return BridgePose(stamp, pos_now + np.asarray(origin_enu_m, float), q_now)


def rotate_by_body_rates(q_enu_flu: np.ndarray, rates_flu_rad_s: np.ndarray, dt_s: float) -> np.ndarray:
    """The attitude dt_s later at constant body rates: q * exp(omega dt / 2)."""
    rot = np.asarray(rates_flu_rad_s, float) * dt_s
    angle = float(np.linalg.norm(rot))
    if angle < 1e-12:
        return np.asarray(q_enu_flu, float)
    axis = rot / angle
    dq = np.concatenate([[math.cos(angle / 2.0)], math.sin(angle / 2.0) * axis])
    return frames.quat_normalize(frames.quat_multiply(q_enu_flu, dq))
