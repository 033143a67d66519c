"""frames.py's maps on Python floats, for the autopilot's per-tick path.

numpy's per-call overhead on 3-vectors (~1-5 us per operation) would dominate the lockstep
simulator's speed; these are evaluated from frames.py itself so that it stays the one definition
of the frames (tests/test_autopilot.py checks them against it).
"""

from __future__ import annotations

import math

import numpy as np

from mavrl_deploy.frames import enu_to_ned, flu_to_frd, rates_frd_to_flu


def quat_from_axes(x_b, y_b, z_b) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the rotation whose columns are the body axes (Shepperd), on floats for the per-tick path."""
    m00, m10, m20 = x_b
    m01, m11, m21 = y_b
    m02, m12, m22 = z_b
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)
    return q if q[0] >= 0.0 else (-q[0], -q[1], -q[2], -q[3])



# World and body maps as matrices (v_ned = M v_enu, v_frd = M v_flu).
M_ENU_NED = tuple(tuple(row) for row in enu_to_ned(np.eye(3)).T.tolist())
M_FLU_FRD = tuple(tuple(row) for row in flu_to_frd(np.eye(3)).T.tolist())
M_FRD_FLU = tuple(tuple(row) for row in rates_frd_to_flu(np.eye(3)).T.tolist())


def apply(m, v) -> list[float]:
    return [m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2], m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
            m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2]]
