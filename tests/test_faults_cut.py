"""A cut MAVLink link (every datagram dropped both ways, then restored) between the flight daemon and the sim autopilot.

- cut for 0.3 s (under safety.telemetry_stale_s) mid-avoid: late telemetry brakes on the autopilot's position
  controller through the gap, then the policy resumes and the mission arrives;
- cut for 3 s while hovering at the goal: telemetry goes stale -> RELEASED; the autopilot's offboard-loss
  failsafe (COM_OF_LOSS_T, docs/px4.md) holds position; the link coming back does not make the daemon grab
  the vehicle again (RELEASED is final: the pilot or the autopilot has it).
- cut for 3 s mid-avoid: the autopilot keeps flying our last setpoint for COM_OF_LOSS_T (1 s), then its failsafe
  holds position: the vehicle ends hovering. That is safe because the daemon sends attitude targets
  (`attitude_target.py`): a held attitude is a bounded tilt. A held body-rate setpoint keeps the vehicle rotating
  for that second; `test_a_held_setpoint_*` shows both on the sim autopilot with the same large command (the
  MPC's fallback under load commanded ~2.5 rad/s): rates go past 90 degrees, the attitude target stays at the
  tilt limit.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_autopilot import Link, make_ap, offboard_takeoff, run
from test_faults_harness import assert_safe_end, build_models, fly_faulted, report, small_config
from test_flight import AUTOPILOTS, with_autopilot

from mavrl_deploy import frames
from mavrl_deploy.attitude_target import attitude_lead_s, attitude_target_enu_flu
from mavrl_deploy.config import load_sim_config
from mavrl_deploy.records import Phase

pytestmark = pytest.mark.integration


@pytest.fixture(scope="session")
def flight_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


@pytest.fixture(scope="module")
def empty_world():
    from sim_bridge.world.generator import generate_world

    return generate_world(1, obstacle_free=True)


def test_short_cut_rides_through_and_resumes(flight_models, empty_world, tmp_path):
    cfg = small_config()
    window = {}

    def inject(loop, sim, relay, t):
        window.setdefault("t0", t)
        relay.cut = t < window["t0"] + 0.3

    f = fly_faulted(cfg, empty_world, flight_models["goal"], tmp_path, inject, ahead_m=6.0, relay=True)
    codes = f.codes()
    assert f.result.phase == Phase.DONE and "goal_reached" in codes and "telemetry_stale" not in codes, codes
    assert f.relay.stats.down_dropped > 0 and f.relay.stats.up_dropped > 0
    assert_safe_end(f, "landed")


def test_long_cut_while_hovering_hands_over_to_the_autopilot_failsafe_and_stays_out(flight_models, empty_world,
                                                                                      tmp_path):
    cfg = small_config(hover_s=5.0)
    window = {}

    def inject(loop, sim, relay, t):
        if loop.phase == Phase.HOVER or "t0" in window:
            window.setdefault("t0", t)
            relay.cut = t < window["t0"] + 3.0

    f = fly_faulted(cfg, empty_world, flight_models["goal"], tmp_path, inject, ahead_m=4.0, relay=True, settle_s=6.0)
    codes = f.codes()
    assert f.result.phase == Phase.RELEASED and codes[-1] == "telemetry_stale", codes
    assert f.result.events[-1].t_s - window["t0"] == pytest.approx(cfg.safety.telemetry_stale_s, abs=0.1)
    ap = f.sim.autopilot
    assert ap.failsafe and any("Failsafe activated" in text for _, _, text in ap.statustexts)
    # The link came back 3 s after the cut; the daemon had stopped (RELEASED is final), so the failsafe's
    # position hold stays in charge: armed, still, at altitude.
    assert_safe_end(f, "hovering")
    report("link_cut_3s_hover", f.watch.to_hover_s())


@pytest.mark.parametrize("autopilot", AUTOPILOTS, ids=lambda a: "-".join(x for x in a if x))
def test_long_cut_mid_avoid_ends_hovering_on_the_autopilot_failsafe(flight_models, empty_world, tmp_path, autopilot):
    """PX4: COM_OF_LOSS_T, then its failsafe holds position. ArduCopter has no setpoint-loss failsafe: it flies our last
    attitude target for GUID_TIMEOUT, then levels and holds the altitude, still in GUIDED / GUIDED_NOGPS, drifting
    horizontally with the speed it had (nothing holds the position in the angle submode)."""
    cfg = with_autopilot(small_config(), *autopilot)
    assert cfg.mavlink.setpoint == "attitude"
    window = {}

    def inject(loop, sim, relay, t):
        window.setdefault("t0", t)
        relay.cut = t < window["t0"] + 3.0

    f = fly_faulted(cfg, empty_world, flight_models["goal"], tmp_path, inject, ahead_m=15.0, relay=True,
                    settle_s=6.0)
    codes = f.codes()
    assert f.result.phase == Phase.RELEASED and codes[-1] == "telemetry_stale", codes
    ap = f.sim.autopilot
    if autopilot[0] == "ardupilot":
        st = f.sim.state
        assert f.sim.crash is None and ap.armed and ap.mode_name == autopilot[1] and not ap.failsafe
        assert abs(float(st.pos_enu_m[2]) - cfg.flight.mission_altitude_m) < 0.5 and abs(float(st.vel_enu_m_s[2])) < 0.2
        assert _tilt_deg(st.q_enu_flu) < 2.0
        return
    assert ap.failsafe and any("Failsafe activated" in text for _, _, text in ap.statustexts)
    assert_safe_end(f, "hovering")
    report("link_cut_3s_avoid", f.watch.to_hover_s())


def _tilt_deg(q_enu_flu) -> float:
    return math.degrees(math.acos(min(max(float(frames.quat_rotate(q_enu_flu, np.array([0.0, 0.0, 1.0]))[2]),
                                              -1.0), 1.0)))


@pytest.mark.parametrize("kind", ["attitude", "rates"])
def test_a_held_setpoint_after_the_link_dies_is_a_bounded_tilt_only_as_an_attitude(kind):
    """One large last command (2.5 rad/s nose down, the size the MPC fallback sent under load), then silence: PX4
    flies it for COM_OF_LOSS_T, then its failsafe takes over. As rates the vehicle goes past 90 degrees; as the
    attitude target the daemon sends it stays within the tilt limit and ends hovering on the failsafe."""
    cfg = load_sim_config()
    link = Link()
    try:
        ap = make_ap(cfg, link)
        ctrl = offboard_takeoff(ap, link, 3.0)
        run(ap, link, 1.0, ctrl)
        rates_frd = np.array([0.0, -2.5, 0.0])
        thrust = cfg.airframe.hover_thrust * 1.1
        if kind == "rates":
            link.rates(tuple(rates_frd), thrust, ap.time_s)
        else:
            lead = attitude_lead_s(cfg.mavlink.attitude_p_per_s, 1.0 / cfg.flight.setpoint_rate_hz)
            q_sp = attitude_target_enu_flu(ap.quad.state.q_enu_flu, frames.rates_frd_to_flu(rates_frd), lead,
                                           math.radians(cfg.airframe.max_tilt_deg))
            link.conn.mav.set_attitude_target_send(0, 1, 1, 0b0000_0111,
                                                   [float(x) for x in frames.quat_flu_enu_to_frd_ned(q_sp)],
                                                   0.0, 0.0, 0.0, thrust)
        max_tilt = 0.0
        for _ in range(int(6.0 / 0.02)):   # nobody commands from here on
            link.drain(ap.time_s)
            ap.step(0.02)
            max_tilt = max(max_tilt, _tilt_deg(ap.quad.state.q_enu_flu))
        print(f"held_{kind}_setpoint: max tilt {max_tilt:.0f} deg, crash {ap.crash}")
        if kind == "rates":
            assert max_tilt > 90.0, max_tilt
        else:
            assert max_tilt <= cfg.airframe.max_tilt_deg + 5.0, max_tilt
            assert ap.crash is None and ap.armed and ap.failsafe
            assert ap.quad.state.pos_enu_m[2] > 1.0 and np.linalg.norm(ap.quad.state.vel_enu_m_s) < 0.5
        ap.close()
    finally:
        link.close()
