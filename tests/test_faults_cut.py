"""A cut MAVLink link (every datagram dropped both ways, then restored) between the flight daemon and the sim autopilot.

- cut for 0.3 s (under safety.telemetry_stale_s) mid-avoid: late telemetry brakes on the autopilot's position
  controller through the gap, then the policy resumes and the mission arrives;
- cut for 3 s while hovering at the goal: telemetry goes stale -> RELEASED; the autopilot's offboard-loss
  failsafe (COM_OF_LOSS_T, PX4_BEHAVIOUR.md) holds position; the link coming back does not make the daemon grab
  the vehicle again (RELEASED is final: the pilot or the autopilot has it).
Not tested here because it is not deterministic (it depends on the command in flight at the cut): a long cut in the
middle of the avoid phase freezes our last SET_ATTITUDE_TARGET body rates, which PX4 keeps flying until
COM_OF_LOSS_T (1 s); when that command is a large one (the MPC's fallback under load commands up to ~2.5 rad/s) the
vehicle rotates too far before the failsafe acts and hits the ground (seen in the sim; see the issue 12 report).
"""

from __future__ import annotations

import pytest
from test_faults_harness import assert_safe_end, build_models, fly_faulted, report, small_config

from mavrl_deploy.safety import Phase

pytestmark = pytest.mark.integration


@pytest.fixture(scope="session")
def flight_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


@pytest.fixture(scope="module")
def empty_world():
    from sim_bridge.world import generate_world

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
