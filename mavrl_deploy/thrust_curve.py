"""The normalised-thrust curve shared by the MPC (mavrl_deploy/mpc/) and the sim quadrotor (sim_bridge/quadrotor.py)."""

from __future__ import annotations

import math

from mavrl_deploy.config import AirframeConfig


def thrust_curve_coeffs(airframe: AirframeConfig) -> tuple[float, float]:
    """(a, b) with thrust = weight * (a*u + b*u^2): the quadratic through hover_thrust -> weight and 1 -> T/W.

    PX4 maps acceleration to normalised thrust through MPC_THR_HOVER and gives full thrust at u = 1, so both
    points must hold; a quadratic (PX4's THR_MDL_FAC shape) through them and the origin is the unique model.
    """
    h, ttw = airframe.hover_thrust, airframe.thrust_to_weight
    b = (ttw * h - 1.0) / (h - h * h)
    a = ttw - b
    if a < 0.0 or a + 2.0 * b < 0.0:
        raise ValueError(f"airframe: hover_thrust = {h} and thrust_to_weight = {ttw} give a thrust curve that is not "
                         f"monotonic on [0, 1]; expected hover_thrust <= 1/sqrt(thrust_to_weight) = {1 / math.sqrt(ttw):.3f} "
                         f"and hover_thrust * thrust_to_weight >= 1 - hover_thrust")
    return a, b
