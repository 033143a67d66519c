"""A lockstep flight with fuzzed MAVLink injected both ways (hypothesis draws every message): hostile telemetry from the
autopilot's own address and ids into the daemon, hostile commands, setpoints and parameters into the sim autopilot,
several a tenth of a second through the avoid phase. The loop never raises, the supervisor's state stays finite,
and the flight ends hovering or landed, never crashed (the strategies: tests/test_fuzz_hostile_fields.py)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_faults_harness import build_models, fly_faulted, small_config
from test_fuzz_hostile_fields import LINK_MESSAGES, SIM_MESSAGES, pack

pytestmark = [pytest.mark.integration, pytest.mark.slow]
INJECT_PERIOD_S = 0.1
INJECT_FOR_S = 6.0


@pytest.fixture(scope="session")
def flight_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


@pytest.fixture(scope="module")
def empty_world():
    from sim_bridge.world.generator import generate_world

    return generate_world(1, obstacle_free=True)


@settings(max_examples=1, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                 HealthCheck.large_base_example, HealthCheck.data_too_large])
@given(data=st.data())
def test_a_flight_under_fuzzed_mavlink_both_ways_ends_hovering_or_landed(flight_models, empty_world, tmp_path, data):
    cfg = small_config(brake_timeout_s=2.0)
    # A pool drawn up front (one per message kind, twice), injected round-robin through the flight.
    down = [pack(data.draw(LINK_MESSAGES[k]), 1, 1) for k in sorted(LINK_MESSAGES) * 2]
    up = [pack(data.draw(SIM_MESSAGES[k]), cfg.mavlink.source_system, cfg.mavlink.source_component)
          for k in sorted(SIM_MESSAGES) * 2]
    state = {"next": 0.0, "t0": None, "down": 0, "up": 0}

    def inject(loop, sim, relay, t):
        state["t0"] = t if state["t0"] is None else state["t0"]
        if t < state["next"] or t - state["t0"] > INJECT_FOR_S:
            return
        state["next"] = t + INJECT_PERIOD_S
        for _ in range(3):
            relay.daemon_side.sendto(down[state["down"] % len(down)], relay.daemon_addr)
            state["down"] += 1
        relay.autopilot_side.sendto(up[state["up"] % len(up)], relay.autopilot_addr)
        state["up"] += 1

    f = fly_faulted(cfg, empty_world, flight_models["goal"], tmp_path, inject, relay=True, max_sim_s=60.0)
    assert state["down"] >= 90 and state["up"] >= 30
    assert f.loop.stats.tick_errors == 0, f.codes()
    sim = f.sim
    st_ = sim.state
    assert sim.crash is None, (sim.crash, f.codes())
    assert np.all(np.isfinite(st_.pos_enu_m)) and np.all(np.isfinite(st_.vel_enu_m_s))
    landed = not sim.autopilot.armed and st_.pos_enu_m[2] < 0.05
    hovering = sim.autopilot.armed and st_.pos_enu_m[2] > 1.0 and np.linalg.norm(st_.vel_enu_m_s) < 0.5
    assert landed or hovering, (st_.pos_enu_m, st_.vel_enu_m_s, sim.autopilot.armed, f.codes())
    assert sim.autopilot.handler_errors == 0 and sim.autopilot.step_errors == 0, sim.autopilot.last_error
