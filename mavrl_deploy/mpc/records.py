"""What the MPC takes and gives: state, result, events, limits, the shaped reference."""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from mavrl_deploy.records import RateThrustCommand

log = logging.getLogger(__name__)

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
