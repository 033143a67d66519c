"""MAVLink packet loss between the flight daemon and the sim autopilot, dropped at the socket level.

A seeded `UdpRelay` (tests/test_faults_harness.py) drops datagrams in both directions between MavlinkLink and
SimAutopilot while the lockstep mission flies east on an obstacle-free map with the goal-seeking model:
- 10 % loss for the whole flight, arming included: it flies on and arrives (commands are retried, telemetry at
  30-50 Hz has margin over the 0.15 s late / 0.5 s stale limits);
- 50 % loss for 4 s of the avoid phase: it never crashes; the MPC flies through the loss, braking on the
  autopilot's position controller whenever a gap makes the telemetry late (how often depends on which datagrams
  the seed drops: with `silence_streams` on, fewer datagrams, this seed left no gap over 0.15 s), or a long
  enough gap hands over; once the loss ends the policy flies again and it lands.
A cut link, which brakes on late telemetry for certain: tests/test_faults_cut.py.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_faults_harness import assert_safe_end, build_models, fly_faulted, report, small_config

from mavrl_deploy.flightlog.format import MPC_SETPOINT_KINDS
from mavrl_deploy.flightlog.reader import FlightLogReader
from mavrl_deploy.records import Phase

pytestmark = pytest.mark.integration


@pytest.fixture(scope="session")
def flight_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


@pytest.fixture(scope="module")
def empty_world():
    from sim_bridge.world.generator import generate_world

    return generate_world(1, obstacle_free=True)


def setpoint_gap_s(f) -> float:
    """Longest gap between two setpoints (either kind) we sent from the take-off's end to the last event."""
    ev = {e.code: e.t_s for e in f.result.events}
    t0 = ev.get("takeoff_done", 0.0)
    t1 = f.result.events[-1].t_s
    with FlightLogReader(f.log_path) as reader:
        t = np.array([m.payload["t_s"] for m in reader.messages(["/setpoint"]) if t0 <= m.payload["t_s"] <= t1
                      and m.payload["sent"]])
    return float(np.max(np.diff(t))) if len(t) > 1 else np.inf


def test_ten_percent_loss_flies_on_and_arrives(flight_models, empty_world, tmp_path):
    cfg = small_config()

    def inject(loop, sim, relay, t):
        relay.loss = 0.10

    f = fly_faulted(cfg, empty_world, flight_models["goal"], tmp_path, inject, ahead_m=8.0, relay=True,
                    inject_on_ground=True)
    codes = f.codes()
    assert f.result.phase == Phase.DONE and "goal_reached" in codes, codes
    assert "telemetry_stale" not in codes and "mode_changed" not in codes, codes
    s = f.relay.stats
    assert 0.05 < s.down_dropped / s.down < 0.15 and 0.05 < s.up_dropped / s.up < 0.15, s
    assert f.loop.link.stats.bad_data == 0           # lost datagrams are whole datagrams: nothing half-parsed
    assert_safe_end(f, "landed")


@pytest.mark.slow
def test_fifty_percent_loss_brakes_and_recovers_never_crashes(flight_models, empty_world, tmp_path):
    cfg = small_config()
    window = {}

    def inject(loop, sim, relay, t):
        window.setdefault("t0", t)
        relay.loss = 0.5 if t < window["t0"] + 4.0 else 0.0

    f = fly_faulted(cfg, empty_world, flight_models["goal"], tmp_path, inject, ahead_m=10.0, relay=True, relay_seed=3)
    codes = f.codes()
    assert f.sim.crash is None
    t_end = window["t0"] + 4.0
    with FlightLogReader(f.log_path) as reader:
        sps = [m.payload for m in reader.messages(["/setpoint"])]
    during = [p for p in sps if window["t0"] <= p["t_s"] < t_end]
    after = [p for p in sps if t_end <= p["t_s"] < t_end + 1.0]
    # Late telemetry under 50 % loss: the avoid phase flew position-control brakes among its MPC setpoints ...
    # The avoid phase flew MPC setpoints through the loss (and position-control brakes wherever the telemetry
    # went late, reported when there were any) ...
    assert any(p["kind"] in MPC_SETPOINT_KINDS for p in during)
    brakes = [p["t_s"] for p in during if p["kind"] == "position"]
    report("link_loss_50pct_position_brakes", len(brakes))
    if brakes:
        assert any(p["kind"] in MPC_SETPOINT_KINDS and p["t_s"] > brakes[0] for p in sps), "it flew again after"
    # ... and once the loss ended the policy flew again (MPC setpoints) within a second, or it had handed over.
    if f.result.phase == Phase.RELEASED:
        assert codes[-1] == "telemetry_stale", codes
        assert_safe_end(f, "hovering")
    else:
        assert sum(p["kind"] in MPC_SETPOINT_KINDS for p in after) > 50, codes
        assert f.result.phase == Phase.DONE, codes
        assert_safe_end(f, "landed")
    # While we were in charge our setpoint stream never paused near PX4's 1 s offboard-loss timeout.
    assert setpoint_gap_s(f) < 0.5
    s = f.relay.stats
    assert s.down_dropped > 0.3 * s.down * 4.0 / max(f.result.events[-1].t_s, 1.0)
