"""The quad-x motor mixer with PX4's sequential desaturation (airmode off), compiled by numba.

Collective thrust and body torques -> four motor thrusts within [0, f_max]: thrust is only lowered, then
roll/pitch are cut, yaw last (PX4 ControlAllocationSequentialDesaturation)."""

from __future__ import annotations

import numpy as np
from numba import njit

# X layout, PX4's quad-x numbering (1 front right, 2 rear left, 3 front left, 4 rear right), body FLU: each motor's
# share of the roll torque (y position sign), the pitch torque (-x position sign) and the yaw reaction torque
# (propeller spin). The rows are orthogonal, so the mixer is their transpose / 4.
ROLL_MIX = np.array([-1.0, 1.0, 1.0, -1.0])
PITCH_MIX = np.array([-1.0, 1.0, -1.0, 1.0])
YAW_MIX = np.array([1.0, 1.0, -1.0, -1.0])
THRUST_DOWN = np.array([-1.0, -1.0, -1.0, -1.0])


@njit(cache=True)
def _desat_gain(sp, vec, f_min, f_max):
    """PX4 ControlAllocationSequentialDesaturation::computeDesaturationGain over the four motors."""
    k_min, k_max = 0.0, 0.0
    for i in range(4):
        v = vec[i]
        if abs(v) < 1e-9:
            continue
        if sp[i] < f_min:
            k = (f_min - sp[i]) / v
            k_min, k_max = min(k_min, k), max(k_max, k)
        if sp[i] > f_max:
            k = (f_max - sp[i]) / v
            k_min, k_max = min(k_min, k), max(k_max, k)
    return k_min + k_max


@njit(cache=True)
def _desaturate(sp, vec, f_min, f_max, increase_only):
    """PX4 desaturateActuators: shift the motor setpoints along vec to bring them inside [f_min, f_max], then half
    the remaining shift again (balancing a setpoint saturated on both sides)."""
    gain = _desat_gain(sp, vec, f_min, f_max)
    if increase_only and gain < 0.0:
        return
    for i in range(4):
        sp[i] += gain * vec[i]
    gain = 0.5 * _desat_gain(sp, vec, f_min, f_max)
    if increase_only and gain < 0.0:
        return
    for i in range(4):
        sp[i] += gain * vec[i]


@njit(cache=True)
def allocate_motors(sp, t_n, tx, ty, tz, arm, k_yaw, f_max):
    """Collective thrust and body torques (FLU, N m) -> four motor thrusts (N) in sp, the way PX4's allocator does
    with airmode off: roll/pitch first (thrust may only go down to unsaturate, then roll and pitch are cut),
    yaw last with 15 % headroom above full thrust, then thrust down again. Returns True if a motor ends pinned
    at 0 or f_max (a saturated allocation: the torque or thrust asked for is not what the motors give)."""
    vr = ROLL_MIX
    vp = PITCH_MIX
    vy = YAW_MIX
    for i in range(4):
        sp[i] = 0.25 * t_n + vr[i] * tx / (4.0 * arm) + vp[i] * ty / (4.0 * arm)
    _desaturate(sp, THRUST_DOWN, 0.0, f_max, True)
    _desaturate(sp, vr, 0.0, f_max, False)
    _desaturate(sp, vp, 0.0, f_max, False)
    for i in range(4):
        sp[i] += vy[i] * tz / (4.0 * k_yaw)
    _desaturate(sp, vy, 0.0, 1.15 * f_max, False)
    _desaturate(sp, THRUST_DOWN, 0.0, f_max, True)
    saturated = False
    for i in range(4):
        if sp[i] <= 1e-6 * f_max:
            sp[i] = 0.0
            saturated = True
        elif sp[i] >= (1.0 - 1e-6) * f_max:
            sp[i] = f_max
            saturated = True
    return saturated
