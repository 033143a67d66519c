"""The airframe's thrust curve and the MPC's bounds."""

from __future__ import annotations

import logging
import math

import numpy as np

from mavrl_deploy.config import AirframeConfig, MpcConfig
from mavrl_deploy.mpc.layout import GRAVITY_M_S2
from mavrl_deploy.mpc.records import MpcLimits
from mavrl_deploy.thrust_curve import thrust_curve_coeffs

log = logging.getLogger(__name__)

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
