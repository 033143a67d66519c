"""The embedded MPC (mavrl_deploy/mpc/): hand-computed math, the NLP against IPOPT, bad input, the fallback,
the code-generation cache, and closed-loop acceptance at 100 Hz against the simulated quadrotor."""

import dataclasses
import logging
import math
import os
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bench.ipopt_reference import IpoptReference
from mavrl_deploy.config import CALIBRATION_DIR, ConfigError, MpcConfig, from_dict, load_config, load_sim_config
from mavrl_deploy.frames import (
    heading_to_world,
    quat_from_euler_zyx,
    quat_from_yaw_enu,
    quat_to_matrix,
    rates_flu_to_frd,
    yaw_from_quat_enu_flu,
)
from mavrl_deploy.mpc.codegen import problem_key
from mavrl_deploy.mpc.controller import AccelMpc
from mavrl_deploy.mpc.fallback import geometric_command
from mavrl_deploy.mpc.layout import GRAVITY_M_S2, REASONS
from mavrl_deploy.mpc.limits import mpc_limits, thrust_newton_to_norm, thrust_norm_to_newton
from mavrl_deploy.mpc.problem import MpcProblem, time_grid
from mavrl_deploy.mpc.records import MpcState
from mavrl_deploy.mpc.reference import body_z_rate_for_yaw_rate, shape_reference
from mavrl_deploy.records import PolicyAction, RateThrustCommand
from mavrl_deploy.thrust_curve import thrust_curve_coeffs
from sim_bridge import quadrotor as simquad

REPO_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
G = GRAVITY_M_S2


@pytest.fixture(scope="module")
def airframe():
    af = load_sim_config().airframe
    # The sim's thrust curve goes through hover_thrust and T/W; the matching THR_MDL_FAC keeps it quiet.
    return dataclasses.replace(af, thrust_curve_quadratic=simquad.implied_thrust_curve_quadratic(af))


@pytest.fixture(scope="module")
def mpc_cfg():
    return load_sim_config().mpc


@pytest.fixture(scope="module")
def codegen_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("mpc_codegen")


@pytest.fixture(scope="module")
def mpc_factory(airframe, mpc_cfg, codegen_dir):
    """New controllers sharing one compiled library (the first call compiles it).

    The solve deadline is a property of the flight computer, not of the controller's answers. These tests run
    on shared, loaded (virtual) machines where a process can be descheduled for tens of milliseconds, so the
    controllers here time their solves in thread CPU time against 50 ms (the config maximum): the tests
    measure answers, never timing. The deadline path has its own test with an injected timer."""

    def make(**overrides) -> AccelMpc:
        cfg = dataclasses.replace(mpc_cfg, **{"solve_deadline_ms": 50.0, **overrides})
        return AccelMpc(airframe, cfg, codegen_dir=codegen_dir, timer=time.thread_time)

    return make


def level_state(vel=(0.0, 0.0, 0.0), yaw=0.0, thrust_n=None, rates=(0.0, 0.0, 0.0)) -> MpcState:
    return MpcState(np.zeros(3), np.asarray(vel, float), quat_from_yaw_enu(yaw), thrust_n, np.asarray(rates, float))


def assert_bounded(cmd: RateThrustCommand, airframe) -> None:
    rates = np.asarray(cmd.rates_frd_rad_s)
    assert rates.shape == (3,) and np.all(np.isfinite(rates)) and math.isfinite(cmd.thrust_norm)
    assert 0.0 <= cmd.thrust_norm <= 1.0
    assert abs(rates[0]) <= airframe.max_rate_rad_s + 1e-9 and abs(rates[1]) <= airframe.max_rate_rad_s + 1e-9
    assert abs(rates[2]) <= airframe.max_yaw_rate_rad_s + 1e-9


# --- pure math -----------------------------------------------------------------------------------------


def test_thrust_curve_is_the_sims_and_hits_hover_and_full_thrust(airframe):
    weight = airframe.mass_kg * G
    # hover 0.5 -> weight, 1 -> 3 * weight on weight*(a u + b u^2): a/2 + b/4 = 1 and a + b = 3 -> a = 1, b = 2.
    assert thrust_curve_coeffs(airframe) == pytest.approx((1.0, 2.0))
    assert thrust_norm_to_newton(airframe, 0.5) == pytest.approx(weight)
    assert thrust_norm_to_newton(airframe, 1.0) == pytest.approx(3.0 * weight)
    assert thrust_newton_to_norm(airframe, weight) == pytest.approx(0.5)
    assert thrust_newton_to_norm(airframe, 1e6) == 1.0 and thrust_newton_to_norm(airframe, -3.0) == 0.0
    for u in np.linspace(0.0, 1.0, 41):
        assert thrust_norm_to_newton(airframe, u) == pytest.approx(simquad.thrust_norm_to_newton(airframe, u))
        f = thrust_norm_to_newton(airframe, u)
        assert thrust_newton_to_norm(airframe, f) == pytest.approx(simquad.newton_to_thrust_norm(airframe, f), abs=1e-9)
    with pytest.raises(ValueError, match="not monotonic"):
        thrust_curve_coeffs(dataclasses.replace(airframe, hover_thrust=0.9, thrust_to_weight=3.0))


def test_limits_in_controller_units(airframe, mpc_cfg):
    lim = mpc_limits(airframe, mpc_cfg)
    # min_thrust_norm 0.1 on the curve above: g * (0.1 + 2 * 0.01).
    assert lim.thrust_min_m_s2 == pytest.approx(G * 0.12)
    assert lim.thrust_max_m_s2 == pytest.approx(3.0 * G)
    assert math.degrees(lim.tilt_limit_rad) == pytest.approx(airframe.max_tilt_deg - mpc_cfg.tilt_margin_deg)
    with pytest.raises(ValueError, match="tilt_margin_deg"):
        mpc_limits(airframe, dataclasses.replace(mpc_cfg, tilt_margin_deg=38.0))


def test_config_ranges_are_checked():
    with pytest.raises(ConfigError, match="min_thrust_norm"):
        from_dict(MpcConfig, {"min_thrust_norm": 0.9}, "drone.toml")
    assert from_dict(MpcConfig, {"first_step_s": 0.05}).first_step_s == 0.05


def test_time_grid_uniform_and_geometric():
    np.testing.assert_allclose(time_grid(1.0, 20, 0.0), np.full(20, 0.05))
    np.testing.assert_allclose(time_grid(1.0, 10, 0.1), np.full(10, 0.1))
    dts = time_grid(1.0, 10, 0.02)
    assert dts.sum() == pytest.approx(1.0) and dts[0] == pytest.approx(0.02, rel=1e-6)
    ratios = dts[1:] / dts[:-1]
    np.testing.assert_allclose(ratios, ratios[0], rtol=1e-9)
    assert ratios[0] > 1.0
    with pytest.raises(ValueError, match="first_step_s"):
        time_grid(1.0, 10, 0.2)


def test_shape_reference_rotates_by_heading_and_clips(airframe, mpc_cfg):
    lim = mpc_limits(airframe, mpc_cfg)
    north = quat_from_yaw_enu(math.pi / 2)
    # Facing north, "forward" is +y ENU; nothing to clip.
    ref = shape_reference(np.array([1.0, 0.5, 0.2]), 0.3, north, np.zeros(3), lim)
    np.testing.assert_allclose(ref.accel_enu_m_s2, [-0.5, 1.0, 0.2], atol=1e-12)
    assert ref.yaw_rate_rad_s == 0.3 and not ref.clipped
    # Far beyond the tilt limit: the horizontal thrust is cut to g tan(tilt) at hover vertical thrust.
    ref = shape_reference(np.array([30.0, 0.0, 0.0]), 5.0, quat_from_yaw_enu(0.0), np.zeros(3), lim)
    assert ref.clipped and ref.yaw_rate_rad_s == airframe.max_yaw_rate_rad_s
    np.testing.assert_allclose(ref.accel_enu_m_s2, [G * math.tan(lim.tilt_limit_rad), 0.0, 0.0], atol=1e-9)
    # Free fall is not flyable: vertical thrust stops at the minimum.
    ref = shape_reference(np.array([0.0, 0.0, -20.0]), 0.0, quat_from_yaw_enu(0.0), np.zeros(3), lim)
    assert ref.clipped and ref.accel_enu_m_s2[2] == pytest.approx(lim.thrust_min_m_s2 - G)
    # At 5 m/s east, holding speed takes 0.3 * 5 = 1.5 m/s^2 of thrust against drag: feasible, unchanged.
    ref = shape_reference(np.zeros(3), 0.0, quat_from_yaw_enu(0.0), np.array([5.0, 0.0, 0.0]), lim)
    assert not ref.clipped
    np.testing.assert_allclose(ref.accel_enu_m_s2, 0.0, atol=1e-12)


def test_body_z_rate_for_yaw_rate_hand_values():
    assert body_z_rate_for_yaw_rate(np.eye(3), 0.7, 0.0) == pytest.approx(0.7)
    # Rolled 30 deg: psi_dot = cos(roll) * w_z, so w_z = psi_dot / cos(30 deg).
    roll = math.radians(30.0)
    rot = np.array([[1, 0, 0], [0, math.cos(roll), -math.sin(roll)], [0, math.sin(roll), math.cos(roll)]])
    assert body_z_rate_for_yaw_rate(rot, 0.5, 0.0) == pytest.approx(0.5 / math.cos(roll))


def test_geometric_command_hand_values(airframe, mpc_cfg):
    hover = geometric_command(level_state(), PolicyAction(np.zeros(3), 0.0), airframe, mpc_cfg)
    np.testing.assert_allclose(hover.rates_frd_rad_s, 0.0, atol=1e-12)
    assert hover.thrust_norm == pytest.approx(airframe.hover_thrust)
    # Forward acceleration g tan(10 deg) from level: tilt the body z axis 10 deg toward +x, a positive FLU
    # pitch rate (nose down) of gain * 10 deg, which is negative in FRD; thrust on the current body z = g.
    cmd = geometric_command(level_state(), PolicyAction(np.array([G * math.tan(math.radians(10.0)), 0, 0]), 0.4),
                            airframe, mpc_cfg)
    np.testing.assert_allclose(cmd.rates_frd_rad_s,
                               rates_flu_to_frd(np.array([0.0, mpc_cfg.fallback_attitude_gain_per_s * math.radians(10.0), 0.4])),
                               atol=1e-9)
    assert cmd.thrust_norm == pytest.approx(airframe.hover_thrust)


def test_geometric_command_never_fails_on_bad_input(airframe, mpc_cfg):
    nan3 = np.full(3, np.nan)
    for state, action in [
        (MpcState(np.zeros(3), nan3, np.array([1.0, 0, 0, 0])), PolicyAction(np.ones(3), 0.1)),
        (MpcState(np.zeros(3), np.zeros(3), np.full(4, np.nan)), PolicyAction(np.ones(3), 0.1)),
        (MpcState(np.zeros(3), np.zeros(3), np.zeros(4)), PolicyAction(nan3, np.inf)),
        (None, None),
    ]:
        assert_bounded(geometric_command(state, action, airframe, mpc_cfg), airframe)


def test_model_hover_free_fall_and_lags(airframe, mpc_cfg):
    prob = MpcProblem(airframe, mpc_cfg)
    hover = np.r_[0, 0, 0, 1, 0, 0, 0, G, 0, 0, 0]
    u_hover = np.r_[G, 0, 0, 0, 0]
    np.testing.assert_allclose(np.asarray(prob.dynamics(hover, u_hover, 0.05)).ravel(), hover, atol=1e-12)
    # Motors off from rest: falling against linear drag d, v_z(t) = -(g / d) (1 - exp(-d t)) (RK4: ~1e-9 off).
    off = hover.copy()
    off[7] = 0.0
    x1 = np.asarray(prob.dynamics(off, np.r_[0, 0, 0, 0, 0], 0.05)).ravel()
    d_z = airframe.drag_coeff_per_s[2]
    assert x1[2] == pytest.approx(-(G / d_z) * (1.0 - math.exp(-d_z * 0.05)), rel=1e-6)
    # Thrust and rate commands reach the state through exact first-order lags.
    x1 = np.asarray(prob.dynamics(hover, np.r_[2 * G, 1.0, 0, 0, 0], 0.05)).ravel()
    assert x1[7] == pytest.approx(2 * G - G * math.exp(-0.05 / airframe.motor_time_constant_s))
    assert x1[8] == pytest.approx(1.0 - math.exp(-0.05 / mpc_cfg.rate_time_constant_s))


def test_problem_key_tracks_what_the_code_depends_on(airframe, mpc_cfg):
    base = problem_key(airframe, mpc_cfg)
    assert problem_key(airframe, dataclasses.replace(mpc_cfg, solve_deadline_ms=20.0)) == base
    assert problem_key(airframe, dataclasses.replace(mpc_cfg, weight_accel=11.0)) != base
    assert problem_key(dataclasses.replace(airframe, mass_kg=1.0), mpc_cfg) != base
    assert problem_key(dataclasses.replace(airframe, thrust_curve_quadratic=0.0), mpc_cfg) == base  # not used


# --- the controller ------------------------------------------------------------------------------------


def test_hover_reference_gives_hover_command(mpc_factory, airframe):
    mpc = mpc_factory()
    assert mpc.backend == "compiled", mpc.backend_note
    weight = airframe.mass_kg * G
    for i in range(5):
        res = mpc.solve(level_state(yaw=1.0, thrust_n=weight), PolicyAction(np.zeros(3), 0.0), 0.01 * i)
    assert res.reason == "ok" and not res.used_fallback
    np.testing.assert_allclose(res.command.rates_frd_rad_s, 0.0, atol=1e-6)
    assert res.command.thrust_norm == pytest.approx(airframe.hover_thrust, abs=1e-6)
    assert res.command.stamp_s == pytest.approx(0.04)


@pytest.mark.parametrize("calibration", sorted(p.name for p in (CALIBRATION_DIR).glob("*.toml")))
def test_every_shipped_airframe_hovers_at_its_hover_thrust(calibration):
    # Interpreted: the same function as the compiled one (test_compiled_and_interpreted_agree) without a
    # compile per shipped file.
    cfg = load_config(CALIBRATION_DIR / calibration)
    mpc = AccelMpc(cfg.airframe, dataclasses.replace(cfg.mpc, solve_deadline_ms=50.0, codegen=False), timer=time.thread_time)
    weight = cfg.airframe.mass_kg * G
    for i in range(5):
        res = mpc.solve(level_state(thrust_n=weight), PolicyAction(np.zeros(3), 0.0), 0.01 * i)
    assert res.reason == "ok"
    assert res.command.thrust_norm == pytest.approx(cfg.airframe.hover_thrust, abs=1e-6)
    # And a forward push pitches the nose down: a negative FRD pitch rate.
    res = mpc.solve(level_state(thrust_n=weight), PolicyAction(np.array([3.0, 0.0, 0.0]), 0.0), 0.05)
    assert res.command.rates_frd_rad_s[1] < -0.5


def test_rti_converges_to_the_ipopt_optimum_of_the_same_nlp(mpc_factory):
    mpc = mpc_factory()
    q = quat_from_euler_zyx(0.1, -0.2, 0.4)
    state = MpcState(np.zeros(3), np.array([1.0, 0.5, -0.2]), q, 7.0, np.array([0.1, 0.2, 0.0]))
    action = PolicyAction(np.array([2.0, -1.0, 0.5]), 0.3)
    for _ in range(15):  # the same instant again and again: full-step Gauss-Newton SQP iterations
        res = mpc.solve(state, action, 1.0)
    assert res.reason == "ok"
    x_ip, u_ip, ok = IpoptReference(mpc.problem).solve(mpc.last_initial_state, mpc.last_parameters)
    assert ok
    prob, params = mpc.problem, mpc.last_parameters
    j_rti = prob.objective(mpc.predicted_states, mpc.predicted_inputs, params)
    j_ip = prob.objective(x_ip, u_ip, params)
    assert j_rti == pytest.approx(j_ip, rel=1e-3)
    np.testing.assert_allclose(mpc.predicted_inputs[0, :4], u_ip[0, :4], atol=1e-4)


def test_compiled_and_interpreted_agree(mpc_factory):
    comp, interp = mpc_factory(), mpc_factory(codegen=False)
    assert interp.backend == "interpreted" and comp.backend == "compiled"
    state = MpcState(np.zeros(3), np.array([2.0, 0.0, 0.0]), quat_from_euler_zyx(0.05, 0.1, 0.0), 8.0)
    for i in range(4):
        action = PolicyAction(np.array([1.0, 2.0 * i, 0.0]), 0.2)
        a, b = comp.solve(state, action, 0.01 * i), interp.solve(state, action, 0.01 * i)
        assert a.reason == b.reason
        np.testing.assert_allclose(a.command.rates_frd_rad_s, b.command.rates_frd_rad_s, atol=1e-7)
        assert a.command.thrust_norm == pytest.approx(b.command.thrust_norm, abs=1e-8)


def test_nan_reference_is_flown_as_zero_acceleration_and_counted(mpc_factory, airframe):
    mpc = mpc_factory()
    ok = mpc.solve(level_state(thrust_n=7.8), PolicyAction(np.zeros(3), 0.0), 0.0)
    res = mpc.solve(level_state(thrust_n=7.8), PolicyAction(np.array([np.nan, 1.0, 0.0]), 0.0), 0.01)
    assert res.reason == "bad_reference" and not res.used_fallback
    assert_bounded(res.command, airframe)
    np.testing.assert_allclose(res.command.rates_frd_rad_s, ok.command.rates_frd_rad_s, atol=0.05)
    assert mpc.counters["bad_reference"] == 1 and mpc.events[-1].reason == "bad_reference"
    for bad in [PolicyAction(np.ones(2), 0.0), PolicyAction(np.ones(3), float("nan")), None, "accelerate"]:
        res = mpc.solve(level_state(), bad, 0.02)
        assert res.reason == "bad_reference"
        assert_bounded(res.command, airframe)


def test_nan_state_uses_the_fallback(mpc_factory, airframe, caplog):
    mpc = mpc_factory()
    action = PolicyAction(np.array([1.0, 0.0, 0.0]), 0.2)
    with caplog.at_level(logging.WARNING, logger="mavrl_deploy.mpc"):
        res = mpc.solve(MpcState(np.zeros(3), np.array([np.nan, 0, 0]), np.array([1.0, 0, 0, 0])), action, 0.0)
    assert res.used_fallback and res.reason == "bad_state"
    assert_bounded(res.command, airframe)
    assert "bad_state" in caplog.text
    # No attitude at all: zero rates (the rate loop holds attitude) and hover thrust.
    res = mpc.solve(MpcState(np.zeros(3), np.zeros(3), np.full(4, np.nan)), action, 0.01)
    assert res.used_fallback and res.reason == "bad_state"
    np.testing.assert_allclose(res.command.rates_frd_rad_s, 0.0)
    assert res.command.thrust_norm == airframe.hover_thrust
    for state in [None, MpcState(np.zeros(3), np.zeros(3), np.zeros(4)), MpcState(None, np.zeros(5), [1, 0, 0, 0])]:
        res = mpc.solve(state, action, 0.02)
        assert res.used_fallback and res.reason == "bad_state"
        assert_bounded(res.command, airframe)
    assert mpc.counters["bad_state"] == 5 and mpc.fallback_count == 5
    # The next good tick is an MPC answer again.
    assert not mpc.solve(level_state(), action, 0.03).used_fallback


def test_infeasible_reference_is_clipped_and_counted(mpc_factory, airframe):
    mpc = mpc_factory()
    for i in range(20):
        res = mpc.solve(level_state(), PolicyAction(np.array([40.0, -40.0, 30.0]), 9.0), 0.01 * i)
        assert res.reason == "reference_clipped" and not res.used_fallback
        assert_bounded(res.command, airframe)
    assert mpc.counters["reference_clipped"] == 20
    # The plan stays inside the tilt limit the MPC keeps (soft constraint: a hair of slack at most).
    q = mpc.predicted_states[:, 3:7]
    tilt_deg = np.degrees(np.arccos(np.clip(1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2), -1, 1)))
    assert tilt_deg.max() <= airframe.max_tilt_deg - mpc.config.tilt_margin_deg + 0.5


def test_deadline_miss_flies_the_fallback_and_keeps_the_warm_start(airframe, mpc_cfg, codegen_dir):
    clock = {"t": 0.0}

    def slow_timer():  # every reading 20 ms later: each solve "takes" 20 ms > the 5 ms deadline
        clock["t"] += 0.02
        return clock["t"]

    mpc = AccelMpc(airframe, mpc_cfg, codegen_dir=codegen_dir, timer=slow_timer)
    state, action = level_state(thrust_n=7.8), PolicyAction(np.array([1.0, 0.0, 0.0]), 0.1)
    res = mpc.solve(state, action, 0.0)
    assert res.used_fallback and res.reason == "deadline" and res.solve_ms > mpc_cfg.solve_deadline_ms
    expected = geometric_command(state, action, airframe, mpc_cfg, 0.0)
    np.testing.assert_allclose(res.command.rates_frd_rad_s, expected.rates_frd_rad_s)
    assert res.command.thrust_norm == expected.thrust_norm
    assert mpc.predicted_inputs is not None and mpc.counters["deadline"] == 1


def test_qp_failure_on_a_tumbling_vehicle_falls_back(mpc_factory, airframe):
    # 20 rad/s on every axis right after a reset (a collision): HPIPM does not converge from a hover guess
    # this far away; the fallback answers and the next tick starts from a fresh guess.
    mpc = mpc_factory()
    res = mpc.solve(level_state(rates=(20.0, -20.0, 20.0), thrust_n=7.0), PolicyAction(np.ones(3), 0.3), 0.0)
    assert res.reason in REASONS
    assert res.used_fallback == (res.reason in {"qp_failed", "non_finite_solution"})
    assert_bounded(res.command, airframe)
    assert res.reason == "qp_failed", "expected this state to defeat one HPIPM solve; see the comment above"
    assert mpc.predicted_states is None and mpc.counters["qp_failed"] == 1


bad_float = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64), st.sampled_from([0.0, 1e308, -1e308]))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(vel=st.lists(bad_float, min_size=3, max_size=3), quat=st.lists(bad_float, min_size=4, max_size=4),
       accel=st.lists(bad_float, min_size=3, max_size=3), yaw_rate=bad_float, thrust=st.one_of(st.none(), bad_float),
       now=bad_float)
def test_any_input_gives_a_finite_bounded_command(mpc_factory, airframe, vel, quat, accel, yaw_rate, thrust, now):
    mpc = mpc_factory()
    res = mpc.solve(MpcState(np.zeros(3), np.array(vel), np.array(quat), thrust), PolicyAction(np.array(accel), yaw_rate), now)
    assert res.reason in REASONS
    assert_bounded(res.command, airframe)


def test_without_a_compiler_it_runs_interpreted(airframe, mpc_cfg, tmp_path, monkeypatch):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    mpc = AccelMpc(airframe, dataclasses.replace(mpc_cfg, weight_yaw_rate=4.0, solve_deadline_ms=50.0), codegen_dir=tmp_path,
                   timer=time.thread_time)
    assert mpc.backend == "interpreted" and "no-such-compiler" in mpc.backend_note
    res = mpc.solve(level_state(), PolicyAction(np.array([1.0, 0.0, 0.0]), 0.0), 0.0)
    assert res.reason == "ok" and not res.used_fallback


def test_compiled_library_is_cached_across_processes(mpc_factory, codegen_dir):
    mpc_factory()  # compiled into codegen_dir (or already there)
    code = ("import logging, sys; logging.basicConfig(level=logging.INFO, stream=sys.stdout)\n"
            "from mavrl_deploy.config import load_sim_config; from mavrl_deploy.mpc.controller import AccelMpc\n"
            "from sim_bridge.quadrotor import implied_thrust_curve_quadratic as k; import dataclasses\n"
            "cfg = load_sim_config(); af = dataclasses.replace(cfg.airframe, thrust_curve_quadratic=k(cfg.airframe))\n"
            f"m = AccelMpc(af, cfg.mpc, codegen_dir={str(codegen_dir)!r}); print('backend', m.backend)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO_ROOT)
    assert out.returncode == 0, out.stderr
    assert "backend compiled" in out.stdout and "compiled the RTI step" not in out.stdout


# --- closed loop with the simulated quadrotor at 100 Hz -------------------------------------------------

TICK_S = 0.01
POLICY_S = 0.1


def step_profile(t):
    return (np.array([3.0, 0.0, 0.0]) if t >= 0.5 else np.zeros(3)), 0.0


def sine_profile(t):
    return (np.array([2.5 * math.sin(math.pi * t), 2.0 * math.cos(0.6 * math.pi * t), 0.8 * math.sin(0.8 * math.pi * t)]),
            0.4 * math.sin(0.4 * math.pi * t))


def fly(airframe, profile, seconds, mpc=None, mpc_cfg=None):
    """Fly `profile` (held over each 0.1 s policy step) with the MPC or, if mpc is None, the fallback."""
    quad = simquad.Quadrotor(airframe, seed=3)
    s = quad.reset((0.0, 0.0, 10.0), yaw_enu_rad=0.3)
    log_ = {"t": [], "a_ref": [], "a": [], "yr_ref": [], "yr": [], "tilt_deg": [], "cmd": []}
    for i in range(int(round(seconds / TICK_S))):
        t = i * TICK_S
        accel_h, yaw_rate = profile(math.floor(t / POLICY_S + 1e-9) * POLICY_S)
        action = PolicyAction(accel_h, yaw_rate)
        state = MpcState(s.pos_enu_m, s.vel_enu_m_s, s.q_enu_flu, s.thrust_n, s.rates_flu_rad_s)
        if mpc is not None:
            res = mpc.solve(state, action, t)
            assert not res.used_fallback, res
            cmd = res.command
        else:
            cmd = geometric_command(state, action, airframe, mpc_cfg, t)
        a_ref = heading_to_world(accel_h, float(yaw_from_quat_enu_flu(s.q_enu_flu)))
        s = quad.step(cmd, TICK_S)
        assert quad.crash is None
        x, y = s.q_enu_flu[1], s.q_enu_flu[2]
        rot = quat_to_matrix(s.q_enu_flu)
        log_["t"].append(t)
        log_["a_ref"].append(a_ref)
        log_["a"].append(s.accel_enu_m_s2)
        log_["yr_ref"].append(yaw_rate)
        w_y, w_z = s.rates_flu_rad_s[1], s.rates_flu_rad_s[2]
        log_["yr"].append((rot[2, 1] * w_y + rot[2, 2] * w_z) / (rot[2, 1] ** 2 + rot[2, 2] ** 2))
        log_["tilt_deg"].append(math.degrees(math.acos(min(1.0, 1 - 2 * (x * x + y * y)))))
        log_["cmd"].append(cmd)
    return {k: (np.array(v) if k != "cmd" else v) for k, v in log_.items()}


def accel_rms(run, t_from=0.0):
    sel = run["t"] >= t_from
    return float(np.sqrt(np.mean(np.sum((run["a"][sel] - run["a_ref"][sel]) ** 2, axis=1))))


def settling_time(run, t_step, band):
    err = np.linalg.norm(run["a"] - run["a_ref"], axis=1)
    late = np.nonzero((err > band) & (run["t"] >= t_step))[0]
    return 0.0 if late.size == 0 else float(run["t"][late[-1]] + TICK_S - t_step)




def test_closed_loop_step_in_acceleration(airframe, mpc_cfg, mpc_factory):
    mpc_run = fly(airframe, step_profile, 3.0, mpc_factory())
    geo_run = fly(airframe, step_profile, 3.0, None, mpc_cfg)
    # A 3 m/s^2 step needs ~17 deg of tilt: at the 4 rad/s rate limit (75 ms) behind the sim's rate loop (63 %
    # of a rate step in 70 ms) that takes at least ~0.13 s; 10 % settling within 0.3 s allows twice that.
    settle, settle_geo = settling_time(mpc_run, 0.5, 0.3), settling_time(geo_run, 0.5, 0.3)
    assert settle <= 0.3, settle
    assert settle < settle_geo, (settle, settle_geo)
    # Settled, what is left is the sim's gust (0.05 m/s^2 std per axis) and model error; 0.15 m/s^2 RMS.
    assert accel_rms(mpc_run, 1.0) <= 0.15
    assert accel_rms(mpc_run, 1.0) < 0.8 * accel_rms(geo_run, 1.0)
    assert accel_rms(mpc_run) < 0.9 * accel_rms(geo_run)
    assert max(mpc_run["tilt_deg"]) <= airframe.max_tilt_deg
    for cmd in mpc_run["cmd"]:
        assert_bounded(cmd, airframe)


def test_closed_loop_sinusoid_and_yaw_rate(airframe, mpc_cfg, mpc_factory):
    mpc_run = fly(airframe, sine_profile, 4.0, mpc_factory())
    geo_run = fly(airframe, sine_profile, 4.0, None, mpc_cfg)
    # 0.5 Hz / 0.3 Hz / 0.4 Hz sinusoids of 2.5, 2 and 0.8 m/s^2 held over 0.1 s policy steps: every step is a
    # jump of up to 0.8 m/s^2 that takes ~0.1 s to follow, so ~0.3-0.4 m/s^2 RMS is what a good tracker
    # leaves; the bound is 0.55, and the MPC must beat the fallback by 30 %.
    rms_mpc, rms_geo = accel_rms(mpc_run), accel_rms(geo_run)
    assert rms_mpc <= 0.55, rms_mpc
    assert rms_mpc < 0.7 * rms_geo, (rms_mpc, rms_geo)
    # Yaw rate (ENU psi_dot from the body rates) within 0.05 rad/s RMS of a reference of up to 0.4 rad/s.
    sel = mpc_run["t"] >= 0.5
    yaw_rms = float(np.sqrt(np.mean((mpc_run["yr"][sel] - mpc_run["yr_ref"][sel]) ** 2)))
    assert yaw_rms <= 0.05, yaw_rms
    assert max(mpc_run["tilt_deg"]) <= airframe.max_tilt_deg
    for cmd in mpc_run["cmd"]:
        assert_bounded(cmd, airframe)


def test_closed_loop_infeasible_reference_stays_inside_the_limits(airframe, mpc_factory):
    mpc = mpc_factory()
    run = fly(airframe, lambda t: (np.array([12.0, -6.0, 0.0]) if t >= 0.2 else np.zeros(3), 3.0), 2.5, mpc)
    assert mpc.counters["reference_clipped"] > 200
    assert max(run["tilt_deg"]) <= airframe.max_tilt_deg, max(run["tilt_deg"])
    # Tilted to the limit and held there: the horizontal acceleration is g tan(37 deg) less drag.
    assert max(run["tilt_deg"][100:]) >= airframe.max_tilt_deg - mpc.config.tilt_margin_deg - 2.0
    for cmd in run["cmd"]:
        assert_bounded(cmd, airframe)

