"""Torque authority (airframe_limits.py), the MPC keeping inside it, and the sink it prevents.

The slow test flies the shipped model on PX4 SIH's airframe (calibration/px4-sih.toml) in lockstep: with the
limits a PX4 user starts from (MC_ROLLRATE_MAX's 3.84 rad/s, no authority weight in the MPC) the motors are
pinned for a large share of the flight and the vehicle sinks into the geofence floor, the ground or an
obstacle; with the shipped file the same map is flown to the goal with the motors pinned under 20 % of the time.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

import numpy as np
import pytest

from mavrl_deploy.airframe_limits import (
    deliverable_rate_rad_s,
    hover_angular_accel_rad_s2,
    rate_step_per_thrust,
    torque_authority,
)
from mavrl_deploy.config import load_config, load_sim_config

CALIBRATION = Path(__file__).resolve().parent.parent / "calibration"
G = 9.80665


@pytest.fixture(scope="module")
def sih():
    return load_config(CALIBRATION / "px4-sih.toml")


def test_sih_authority_from_its_parameters(sih):
    af = sih.airframe
    # 4 motors x 2.45 N of headroom at hover on SIH_L_ROLL = 0.2 m, over I_xx = 0.025 kg m^2.
    assert hover_angular_accel_rad_s2(af) == pytest.approx(4 * (1.0 * G / 4) * 0.2 / 0.025, rel=2e-3)
    auth = torque_authority(af)
    assert auth.motor_max_n == pytest.approx(5.0, rel=0.01)
    assert auth.headroom_n(0.0) == 0.0
    assert auth.headroom_n(auth.motor_max_n * 4 / af.mass_kg) == pytest.approx(0.0, abs=1e-9)
    assert auth.headroom_n(G) == pytest.approx(G / 4)
    # A full +-limit swing within the MPC's 70 ms rate model: limit <= alpha * tau / 2.
    assert deliverable_rate_rad_s(af, 0.07) == pytest.approx(0.5 * hover_angular_accel_rad_s2(af) * 0.07)
    assert af.max_rate_rad_s <= deliverable_rate_rad_s(af, 0.07) < 3.84
    assert deliverable_rate_rad_s(af, 0.0) == math.inf


def test_measured_angular_acceleration_replaces_the_geometry(sih):
    af = dataclasses.replace(sih.airframe, max_angular_accel_rad_s2=150.0)
    assert hover_angular_accel_rad_s2(af) == pytest.approx(150.0)
    # scaled by the headroom elsewhere: half the thrust, half the headroom
    assert torque_authority(af).roll_pitch_accel_rad_s2(G / 2) == pytest.approx(75.0)


def test_small_quad_has_more_authority_than_sih(sih):
    five_inch = load_sim_config().airframe
    assert hover_angular_accel_rad_s2(five_inch) > 1.5 * hover_angular_accel_rad_s2(sih.airframe)
    assert rate_step_per_thrust(five_inch, 0.07) > rate_step_per_thrust(sih.airframe, 0.07)


def test_mpc_rate_steps_stay_inside_the_authority(sih, tmp_path):
    from mavrl_deploy.mpc.controller import AccelMpc
    from mavrl_deploy.mpc.records import MpcState
    from mavrl_deploy.records import PolicyAction

    af = sih.airframe
    mpc = AccelMpc(af, dataclasses.replace(sih.mpc, solve_deadline_ms=50.0), codegen_dir=tmp_path,
                   timer=time.thread_time)
    k = rate_step_per_thrust(af, sih.mpc.rate_time_constant_s)
    t_max = af.thrust_to_weight * G
    state = MpcState(np.zeros(3), np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), thrust_n=af.mass_kg * G,
                     rates_flu_rad_s=np.zeros(3))
    # A hard diagonal acceleration from hover: the unconstrained plan would snap both rates to their bound.
    res = mpc.solve(state, PolicyAction(np.array([4.0, 4.0, 0.0]), 0.0), 0.0)
    assert not res.used_fallback, res.reason
    from mavrl_deploy.frames import rates_frd_to_flu

    w = rates_frd_to_flu(np.asarray(res.command.rates_frd_rad_s))
    budget = k * min(G, t_max - G)
    assert abs(w[0]) + abs(w[1]) <= budget + 1e-3
    assert abs(w[0]) + abs(w[1]) > 0.2 * budget    # it does turn


def _fly_sih(cfg, seed: int, tmp_path: Path):
    from mavrl_deploy.benchmark.reactive import ReactiveConfig, ReactivePolicy
    from mavrl_deploy.dryrun import fly_lockstep, lockstep_config, summarize
    from mavrl_deploy.mpc.controller import AccelMpc
    from sim_bridge.world.generator import generate_world

    # What the airframe and the MPC deliver to an aggressive avoidance, so the pilot is fixed: the reactive planner
    # (same depth, same MPC) at 3 m/s with stiff gains, not the shipped model, whose aggression changes with each
    # training; and without the proximity guard, which would slow it down.
    cfg = lockstep_config(dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, proximity_guard=False)))
    policy = ReactivePolicy(ReactiveConfig(cruise_m_s=3.0, k_v=3.0, brake_m_s2=4.0, k_psi=3.0))
    # solve time as thread CPU time: on a loaded machine a descheduled solve would swap in the fallback
    mpc = AccelMpc(cfg.airframe, cfg.mpc, codegen_dir=tmp_path / "mpc", timer=time.thread_time)
    world = generate_world(seed, poisson_radius_m=4.0)
    f = fly_lockstep(cfg, world, world.goal_enu_m, policy, mpc, tmp_path / f"sih-{cfg.airframe.max_rate_rad_s}.mcap",
                     max_sim_s=80.0)
    s = summarize(f.result, world, world.goal_enu_m, cfg.airframe.radius_m, crashed=f.sim.crash is not None)
    return s, f.sim.autopilot.quad.motor_stats


@pytest.mark.slow
@pytest.mark.integration
def test_sih_airframe_sinks_with_px4_rate_limits_and_arrives_with_the_shipped_ones(sih, tmp_path):
    old = dataclasses.replace(sih, airframe=dataclasses.replace(sih.airframe, max_rate_rad_s=3.84),
                              mpc=dataclasses.replace(sih.mpc, weight_authority=0.0))
    s_old, m_old = _fly_sih(old, 7000, tmp_path)
    # the sink: into the geofence floor (the supervisor lands), the ground or an obstacle
    assert s_old.outcome in ("failsafe:geofence", "crashed", "collision"), s_old.outcome
    assert m_old.saturated_fraction > 0.3, m_old.describe()
    s_new, m_new = _fly_sih(sih, 7000, tmp_path)
    assert s_new.outcome == "arrived", (s_new.outcome, s_new.events)
    assert m_new.saturated_fraction < 0.2, (m_new.describe(), m_old.describe())
    assert m_old.saturated_fraction > 2.0 * m_new.saturated_fraction
