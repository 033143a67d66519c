"""Quadrotor dynamics against hand-computed values: thrust curve, lag, drag, rate loop, frames, contact, determinism."""

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from mavrl_deploy.config import AirframeConfig, load_sim_config
from mavrl_deploy.frames import quat_to_euler_zyx, yaw_from_quat_enu_flu
from mavrl_deploy.records import RateThrustCommand
from sim_bridge.quadrotor import (
    GRAVITY_M_S2,
    Quadrotor,
    implied_thrust_curve_quadratic,
    newton_to_thrust_norm,
    thrust_curve_coeffs,
    thrust_norm_to_newton,
)


@pytest.fixture(scope="module")
def airframe() -> AirframeConfig:
    af = load_sim_config().airframe
    # The sim's curve goes through hover_thrust and T/W; use the matching PX4 THR_MDL_FAC so nothing warns.
    return dataclasses.replace(af, thrust_curve_quadratic=implied_thrust_curve_quadratic(af))


def hold(quad: Quadrotor, rates_frd, thrust: float, seconds: float, dt: float = 0.01):
    cmd = RateThrustCommand(np.asarray(rates_frd, dtype=float), thrust)
    state = quad.state
    for _ in range(int(round(seconds / dt))):
        state = quad.step(cmd, dt)
    return state


def test_thrust_curve_hits_hover_and_full_thrust(airframe):
    weight = airframe.mass_kg * GRAVITY_M_S2
    assert thrust_norm_to_newton(airframe, 0.0) == 0.0
    assert thrust_norm_to_newton(airframe, airframe.hover_thrust) == pytest.approx(weight)
    assert thrust_norm_to_newton(airframe, 1.0) == pytest.approx(airframe.thrust_to_weight * weight)
    # hover 0.5, T/W 3: weight*(a u + b u^2) with a + b = 3 and a/2 + b/4 = 1 -> a = 1, b = 2; THR_MDL_FAC 2/3.
    assert thrust_curve_coeffs(airframe) == pytest.approx((1.0, 2.0))
    assert implied_thrust_curve_quadratic(airframe) == pytest.approx(2.0 / 3.0)
    u = np.linspace(0.0, 1.0, 101)
    f = thrust_norm_to_newton(airframe, u)
    assert np.all(np.diff(f) > 0)
    np.testing.assert_allclose(newton_to_thrust_norm(airframe, f), u, atol=1e-9)
    assert newton_to_thrust_norm(airframe, 1e6) == 1.0 and newton_to_thrust_norm(airframe, -5.0) == 0.0


def test_inconsistent_thrust_curve_warns_and_impossible_one_raises(airframe):
    with pytest.warns(UserWarning, match="thrust_curve_quadratic"):
        Quadrotor(dataclasses.replace(airframe, thrust_curve_quadratic=0.0))
    with pytest.raises(ValueError, match="not monotonic"):
        thrust_curve_coeffs(dataclasses.replace(airframe, hover_thrust=0.9, thrust_to_weight=3.0))


def test_hover_thrust_holds_altitude_without_gust(airframe):
    quad = Quadrotor(airframe, gust_std_m_s2=0.0)
    quad.reset((1.0, 2.0, 1.5), yaw_enu_rad=0.7)
    s = hold(quad, (0, 0, 0), airframe.hover_thrust, 2.0)
    np.testing.assert_allclose(s.pos_enu_m, [1.0, 2.0, 1.5], atol=1e-6)
    np.testing.assert_allclose(s.accel_enu_m_s2, 0.0, atol=1e-6)
    np.testing.assert_allclose(s.specific_force_flu_m_s2, [0, 0, GRAVITY_M_S2], atol=1e-6)
    assert s.t_s == pytest.approx(2.0)
    assert yaw_from_quat_enu_flu(s.q_enu_flu) == pytest.approx(0.7)


def test_free_fall_and_motor_lag(airframe):
    quad = Quadrotor(airframe, gust_std_m_s2=0.0)
    quad.reset((0.0, 0.0, 50.0))
    s = quad.step(RateThrustCommand(np.zeros(3), 0.0), 0.002)
    # One physics step after cutting the motors: thrust has decayed by exp(-dt/tau) from weight.
    decay = math.exp(-0.002 / airframe.motor_time_constant_s)
    weight = airframe.mass_kg * GRAVITY_M_S2
    assert s.thrust_n == pytest.approx(weight * decay)
    assert s.accel_enu_m_s2[2] == pytest.approx(-GRAVITY_M_S2 * (1 - decay))
    # After one time constant a thrust step has reached 1 - 1/e of its target.
    quad.reset((0.0, 0.0, 50.0))
    s = hold(quad, (0, 0, 0), 1.0, airframe.motor_time_constant_s, dt=0.002)
    t_max = airframe.thrust_to_weight * weight
    assert s.thrust_n == pytest.approx(t_max + (weight - t_max) * math.exp(-1.0), rel=1e-2)


def test_linear_drag_decays_horizontal_speed(airframe):
    quad = Quadrotor(airframe, gust_std_m_s2=0.0)
    quad.reset((0.0, 0.0, 10.0), vel_enu_m_s=(2.0, 0.0, 0.0))
    s = hold(quad, (0, 0, 0), airframe.hover_thrust, 1.0, dt=0.002)
    # Level, yaw 0: body x = east, so v_x(t) = v0 exp(-d_x t) (semi-implicit Euler: (1 - d dt)^n).
    d = airframe.drag_coeff_per_s[0]
    assert s.vel_enu_m_s[0] == pytest.approx(2.0 * (1 - d * 0.002) ** 500, rel=1e-6)
    assert s.vel_enu_m_s[0] == pytest.approx(2.0 * math.exp(-d), rel=1e-3)


def test_rate_loop_tracks_and_saturates(airframe):
    quad = Quadrotor(airframe, gust_std_m_s2=0.0)
    quad.reset((0.0, 0.0, 30.0))
    s = hold(quad, (1.0, -0.5, 0.8), airframe.hover_thrust, 0.4, dt=0.002)
    # FRD (1, -0.5, 0.8) is FLU (1, 0.5, -0.8).
    np.testing.assert_allclose(s.rates_flu_rad_s, [1.0, 0.5, -0.8], atol=0.05)
    quad.reset((0.0, 0.0, 30.0))
    s = hold(quad, (0.0, 0.0, 50.0), airframe.hover_thrust, 1.5, dt=0.002)
    assert s.rates_flu_rad_s[2] == pytest.approx(-airframe.max_yaw_rate_rad_s, abs=0.1)


@pytest.mark.parametrize("axis, check", [
    # + roll rate (FRD) rolls right wing down: FLU roll angle > 0, and facing east it drifts right = south (-y).
    (0, lambda s, eul: eul[0] > 0.1 and s.vel_enu_m_s[1] < -0.1),
    # + pitch rate (FRD) pitches nose up: FLU pitch < 0 (nose-up about +y left is negative), moves back = west.
    (1, lambda s, eul: eul[1] < -0.1 and s.vel_enu_m_s[0] < -0.1),
    # + yaw rate (FRD) turns clockwise seen from above: ENU yaw decreases.
    (2, lambda s, eul: eul[2] < -0.1),
])
def test_frd_rate_signs(airframe, axis, check):
    quad = Quadrotor(airframe, gust_std_m_s2=0.0)
    quad.reset((0.0, 0.0, 20.0), yaw_enu_rad=0.0)
    rates = np.zeros(3)
    rates[axis] = 0.5
    s = hold(quad, rates, airframe.hover_thrust, 0.6)
    assert check(s, quat_to_euler_zyx(s.q_enu_flu))


def test_ground_rest_gentle_landing_and_hard_impact(airframe):
    quad = Quadrotor(airframe, gust_std_m_s2=0.0)
    quad.reset((3.0, 4.0, 0.0), yaw_enu_rad=1.0, on_ground=True)
    s = hold(quad, (0.3, 0.3, 0.0), 0.1, 2.0)
    assert quad.crash is None and s.on_ground
    np.testing.assert_allclose(s.pos_enu_m, [3.0, 4.0, 0.0], atol=1e-9)
    assert yaw_from_quat_enu_flu(s.q_enu_flu) == pytest.approx(1.0)
    # Lift off at full thrust, then descend slowly: touching down at ~0.5 m/s is contact, not a crash.
    s = hold(quad, (0, 0, 0), 0.6, 1.0)
    assert not s.on_ground and s.pos_enu_m[2] > 0.3
    quad.reset((0.0, 0.0, 0.5), vel_enu_m_s=(0.0, 0.0, -0.5))
    s = hold(quad, (0, 0, 0), airframe.hover_thrust, 3.0)
    assert quad.crash is None and s.on_ground and s.pos_enu_m[2] == 0.0
    # A 3 m drop with motors off hits at ~7 m/s: a ground crash, reported with time and place.
    quad.reset((1.0, 1.0, 3.0))
    hold(quad, (0, 0, 0), 0.0, 2.0)
    crash = quad.crash
    assert crash is not None and crash.what == "ground"
    assert crash.speed_m_s > 5.0 and 0.6 < crash.t_s < 1.2
    np.testing.assert_allclose(crash.pos_enu_m, [1.0, 1.0, 0.0], atol=0.01)
    frozen = quad.state
    assert quad.step(RateThrustCommand(np.zeros(3), 1.0), 0.1) is frozen


def test_deterministic_for_a_seed(airframe):
    def run(seed):
        quad = Quadrotor(airframe, seed=seed)
        quad.reset((0.0, 0.0, 2.0))
        return hold(quad, (0.1, 0.0, 0.0), 0.52, 2.0).pos_enu_m

    np.testing.assert_array_equal(run(3), run(3))
    assert np.abs(run(3) - run(4)).max() > 1e-4


def test_bad_input_is_named(airframe):
    quad = Quadrotor(airframe)
    with pytest.raises(ValueError, match="FRD rates"):
        quad.step(RateThrustCommand(np.array([np.nan, 0, 0]), 0.5), 0.01)
    with pytest.raises(ValueError, match="dt_s"):
        quad.step(RateThrustCommand(np.zeros(3), 0.5), 0.0)
    with pytest.raises(ValueError, match="below the ground"):
        quad.reset((0, 0, -1.0))
    with pytest.raises(ValueError, match="500"):
        Quadrotor(airframe, physics_rate_hz=100.0)


def test_obstacle_contact_is_a_crash(airframe):
    from sim_bridge.world.model import World

    world = World(cylinders_m=[[5.0, 0.0, 0.5, 5.0]], boxes_m=np.zeros((0, 7)), ellipsoids_m=np.zeros((0, 6)),
                  bounds_xy_m=(-20.0, 20.0, -20.0, 20.0), height_limit_m=10.0, start_enu_m=(0.0, 0.0, 0.0),
                  goal_enu_m=(0.0, 10.0, 2.0))
    quad = Quadrotor(airframe, world=world, gust_std_m_s2=0.0)
    quad.reset((0.0, 0.0, 2.0), vel_enu_m_s=(3.0, 0.0, 0.0))
    hold(quad, (0, 0, 0), airframe.hover_thrust, 3.0)
    crash = quad.crash
    assert crash is not None and crash.what == "obstacle"
    # Contact when the body centre is radius_m from the trunk: x = 5 - 0.5 - 0.2 = 4.3 m. With drag,
    # x(t) = (3 / d)(1 - exp(-d t)) reaches 4.3 m at t = -ln(1 - 4.3 d / 3) / d.
    d = airframe.drag_coeff_per_s[0]
    np.testing.assert_allclose(crash.pos_enu_m, [4.3, 0.0, 2.0], atol=0.02)
    assert crash.t_s == pytest.approx(-math.log(1 - 4.3 * d / 3.0) / d, abs=0.01)
    assert crash.speed_m_s == pytest.approx(3.0 - d * 4.3, abs=0.02)
    np.testing.assert_allclose(quad.state.pos_enu_m, crash.pos_enu_m)
    assert "obstacle" in crash.describe()
    # Placed inside an obstacle: a crash at once.
    quad.reset((5.0, 0.0, 1.0))
    assert quad.crash is not None and quad.crash.what == "obstacle"


@pytest.fixture(scope="module")
def sih_airframe() -> AirframeConfig:
    from mavrl_deploy.config import load_config

    return load_config(str(Path(__file__).resolve().parent.parent / "calibration" / "px4-sih.toml")).airframe


def bang_bang(quad: Quadrotor, amplitude_rad_s: float, thrust: float, seconds: float = 2.0, half_period_s: float = 0.05):
    """Roll and pitch rate demands that reverse every half period (an MPC chattering at its rate bound)."""
    n_half = int(round(half_period_s / 0.01))
    for i in range(int(round(seconds / 0.01))):
        sign = 1.0 if (i // n_half) % 2 == 0 else -1.0
        quad.step(RateThrustCommand(np.array([sign * amplitude_rad_s, -sign * amplitude_rad_s, 0.0]), thrust), 0.01)
    return quad.state


def test_motors_share_thrust_and_torque_unsaturated(airframe):
    quad = Quadrotor(airframe, gust_std_m_s2=0.0)
    quad.reset((0.0, 0.0, 20.0))
    np.testing.assert_allclose(quad.motor_thrusts_n, airframe.mass_kg * GRAVITY_M_S2 / 4.0)
    s = hold(quad, (0.5, 0.0, 0.0), airframe.hover_thrust, 0.5, dt=0.002)
    f = quad.motor_thrusts_n
    assert f.sum() == pytest.approx(s.thrust_n)
    assert np.all(f > 0.0) and np.all(f < airframe.thrust_to_weight * airframe.mass_kg * GRAVITY_M_S2 / 4.0)
    assert quad.motor_stats.saturated_fraction == 0.0
    assert quad.motor_stats.thrust_delivered_ratio == pytest.approx(1.0)
    assert quad.motor_stats.airborne_s == pytest.approx(0.5)


def test_rate_demand_beyond_torque_authority_saturates_and_sinks(sih_airframe):
    # PX4 SIH's motors give ~78 rad/s^2 around hover: rate reversals of +-3.84 rad/s every 50 ms need several
    # times that, so the allocator pins motors, the attitude is not flown and the vehicle sinks.
    af = dataclasses.replace(sih_airframe, max_rate_rad_s=3.84)
    quad = Quadrotor(af, gust_std_m_s2=0.0)
    quad.reset((0.0, 0.0, 10.0))
    s = bang_bang(quad, 3.84, af.hover_thrust)
    assert quad.motor_stats.saturated_fraction > 0.5
    assert s.pos_enu_m[2] < 9.0
    # Within the authority the same pattern saturates nothing and holds altitude.
    quad.reset((0.0, 0.0, 10.0))
    s = bang_bang(quad, 0.3, af.hover_thrust)
    assert quad.motor_stats.saturated_fraction == 0.0
    assert s.pos_enu_m[2] == pytest.approx(10.0, abs=0.05)


def test_full_thrust_gives_up_thrust_for_torque(sih_airframe):
    # PX4's airmode-off allocation: with every motor at full thrust, a torque can only come from lowering some.
    quad = Quadrotor(sih_airframe, gust_std_m_s2=0.0)
    quad.reset((0.0, 0.0, 30.0))
    hold(quad, (0.0, 0.0, 0.0), 1.0, 0.2)
    assert quad.motor_stats.thrust_delivered_ratio == pytest.approx(1.0)
    s = hold(quad, (1.5, 0.0, 0.0), 1.0, 0.3)
    stats = quad.motor_stats
    assert stats.saturated_fraction > 0.5
    assert stats.thrust_delivered_ratio < 1.0
    assert s.rates_flu_rad_s[0] == pytest.approx(1.5, abs=0.2)   # the rate is still flown
