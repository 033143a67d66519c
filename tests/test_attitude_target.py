"""attitude_target.py: body rates -> the attitude target a proportional attitude loop turns back into them."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mavrl_deploy import frames
from mavrl_deploy.attitude_target import attitude_lead_s, attitude_target_enu_flu, clamp_tilt_enu_flu

P = (6.5, 6.5, 2.8)          # PX4 MC_ROLL_P, MC_PITCH_P, MC_YAW_P defaults
PERIOD_S = 0.01


def p_loop_rates_flu(q_enu_flu, q_sp_enu_flu) -> np.ndarray:
    """PX4 mc_att_control's proportional law, rate = 2 sign(w) vec(q^-1 q_sp) * P (small-error form)."""
    e = frames.quat_multiply(frames.quat_conjugate(q_enu_flu), q_sp_enu_flu)
    return (2.0 if e[0] >= 0 else -2.0) * e[1:] * np.array(P)


def tilt_rad(q_enu_flu) -> float:
    return math.acos(float(frames.quat_rotate(q_enu_flu, np.array([0.0, 0.0, 1.0]))[2]))


def test_lead_is_the_loop_time_constant_plus_half_a_setpoint_period():
    lead = attitude_lead_s(P, PERIOD_S)
    assert lead == pytest.approx([1 / 6.5 + 0.005, 1 / 6.5 + 0.005, 1 / 2.8 + 0.005])


def test_zero_rates_give_the_current_attitude():
    q = frames.quat_from_euler_zyx(0.1, -0.2, 1.3)
    assert attitude_target_enu_flu(q, np.zeros(3), attitude_lead_s(P, PERIOD_S), math.radians(40)) == \
        pytest.approx(q)


def test_a_pitch_rate_from_level_by_hand():
    # 0.5 rad/s about body y (FLU: nose down) for lead = 1/6.5 + 0.005 = 0.15885 s: 0.079423 rad about y.
    q_sp = attitude_target_enu_flu(np.array([1.0, 0, 0, 0]), np.array([0.0, 0.5, 0.0]),
                                   attitude_lead_s(P, PERIOD_S), math.radians(40))
    half = 0.5 * 0.5 * (1 / 6.5 + 0.005)
    assert q_sp == pytest.approx([math.cos(half), 0.0, math.sin(half), 0.0], abs=1e-12)


@pytest.mark.parametrize("rates_flu", [(0.3, 0.0, 0.0), (0.0, -0.8, 0.0), (0.0, 0.0, 1.0), (0.4, 0.6, -0.5)])
def test_the_attitude_loop_flies_the_commanded_rates(rates_flu):
    """The P loop's rate at the target = rate * P * lead = rate * (1 + P T / 2): the commanded rate, plus the
    half period that makes up for the error shrinking before the next setpoint (small-angle, so to a few %)."""
    q = frames.quat_from_euler_zyx(0.05, 0.1, -2.0)
    w = np.array(rates_flu)
    q_sp = attitude_target_enu_flu(q, w, attitude_lead_s(P, PERIOD_S), math.radians(40))
    expected = w * (1.0 + np.array(P) * PERIOD_S / 2)
    assert p_loop_rates_flu(q, q_sp) == pytest.approx(expected, rel=0.03, abs=1e-3)


def test_a_large_rate_is_clamped_to_the_tilt_limit_with_the_heading_kept():
    # 10 rad/s of roll for 0.159 s would be 91 degrees; the target stops at 40.
    q = frames.quat_from_yaw_enu(1.0)
    q_sp = attitude_target_enu_flu(q, np.array([10.0, 0.0, 0.0]), attitude_lead_s(P, PERIOD_S), math.radians(40))
    assert np.linalg.norm(q_sp) == pytest.approx(1.0)
    assert tilt_rad(q_sp) == pytest.approx(math.radians(40), abs=1e-9)
    assert frames.yaw_from_quat_enu_flu(q_sp) == pytest.approx(1.0, abs=1e-9)
    roll, pitch, _ = frames.quat_to_euler_zyx(q_sp)
    assert roll == pytest.approx(math.radians(40), abs=1e-9) and pitch == pytest.approx(0.0, abs=1e-9)


def test_clamp_leaves_a_tilt_inside_the_limit_and_brings_back_one_beyond_it():
    inside = frames.quat_from_euler_zyx(0.2, 0.3, 0.7)
    assert clamp_tilt_enu_flu(inside, math.radians(40)) == pytest.approx(inside)
    beyond = frames.quat_from_euler_zyx(0.0, math.radians(70), -0.4)
    back = clamp_tilt_enu_flu(beyond, math.radians(40))
    assert tilt_rad(back) == pytest.approx(math.radians(40), abs=1e-9)
    assert frames.yaw_from_quat_enu_flu(back) == pytest.approx(-0.4, abs=1e-9)
    upside_down = np.array([0.0, 1.0, 0.0, 0.0])   # rolled 180 degrees
    assert tilt_rad(clamp_tilt_enu_flu(upside_down, math.radians(40))) == pytest.approx(math.radians(40), abs=1e-9)
