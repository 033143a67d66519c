"""The MPC's state, input and per-stage parameter layout, and the reasons a tick can report."""

from __future__ import annotations

import logging

log = logging.getLogger(__name__)

# Standard gravity, as PX4 (CONSTANTS_ONE_G) and sim_bridge.quadrotor use it.
GRAVITY_M_S2 = 9.80665

# Problem layout. States: v (3, world ENU), q (4), T (mass-normalised thrust, m/s^2), w (3, body FLU rates
# the vehicle turns at). Inputs: c (thrust command, m/s^2), w_cmd (3, body FLU rate command), s (tilt
# slack). Per-stage parameters: see _P_* below.
NX, NU = 11, 5
IX_V, IX_Q, IX_T, IX_W = slice(0, 3), slice(3, 7), 7, slice(8, 11)
IP_AREF, IP_YR, IP_VREF, IP_DT = slice(0, 3), 3, slice(4, 7), 7
NP = 8
# Path constraint rows per stage: the tilt, then four torque-authority rows (problem.py).
NG = 5
# Bumped whenever the generated code would change for the same configuration (cache key).
MODEL_VERSION = "rti-hpipm-5"

REASONS = ("ok", "reference_clipped", "bad_reference", "bad_state", "qp_failed", "non_finite_solution",
           "deadline", "error")
FALLBACK_REASONS = frozenset({"bad_state", "qp_failed", "non_finite_solution", "deadline", "error"})
