"""A starved control loop: injected delays -> deadline misses -> the loop degrades to the autopilot's position
control, says so, and resumes the policy when healthy again, or lands if it stays starved (lockstep sim over real UDP).

The delay is injected at the lowest level the loop has, its clock: `DelayingClock.delay_s` holds every tick on the clock
before it runs (in lockstep the sim flies on meanwhile, exactly as a real vehicle would while the loop's thread is stuck),
so the deadline accounting in `run()` sees real overruns. The goal-seeking test model of tests/test_flight.py flies.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_failsafes import assert_safe_end, fly_with_fault, logged_codes
from test_flight import build_models, small_config

from mavrl_deploy.config import FlightConfig
from mavrl_deploy.dryrun import LockstepClock
from mavrl_deploy.flight.guards import StarvationMonitor
from mavrl_deploy.flightlog.format import MPC_SETPOINT_KINDS
from mavrl_deploy.flightlog.reader import FlightLogReader
from mavrl_deploy.records import Phase

DELAY_S = 0.03           # every tick held 30 ms: 3 periods at 100 Hz, the loop manages ~33 Hz


class DelayingClock(LockstepClock):
    """The lockstep clock, holding every tick delay_s before it runs: the loop sleeps on the clock exactly once
    between ticks, so after that sleep the sim flies on for delay_s more (the loop's thread busy elsewhere)."""

    delay_s = 0.0

    def sleep_until(self, t_s: float) -> None:
        super().sleep_until(t_s)
        if self.delay_s > 0.0:
            super().sleep_until(self.now() + self.delay_s)


@pytest.fixture(scope="session")
def flight_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


@pytest.fixture(scope="module")
def empty_world():
    from sim_bridge.world.generator import generate_world

    return generate_world(1, obstacle_free=True)


def test_monitor_by_hand():
    jitter = StarvationMonitor(FlightConfig())         # default: a miss is a tick a whole period (10 ms) late
    assert all(jitter.record(0.01 * i, 0.009) is None for i in range(100)) and not jitter.starved
    assert [jitter.record(1.0 + 0.01 * i, 0.011) for i in range(10)][-1] == "starved"
    cfg = dataclasses.replace(FlightConfig(), starve_window_s=1.0, starve_overruns=4, starve_stall_s=0.2,
                              starve_recover_s=0.5, starve_late_periods=0.0)
    m = StarvationMonitor(cfg)
    assert [m.record(t, late) for t, late in ((0.00, -0.001), (0.01, 0.004), (0.02, 0.006), (0.03, 0.001))] == [None] * 4
    assert not m.starved
    assert m.record(1.50, 0.002) is None                 # the first three misses left the 1 s window
    assert m.record(1.60, 0.003) is None and m.record(1.65, 0.001) is None
    assert m.record(1.70, 0.009) == "starved" and m.starved and m.since_s == 1.70
    assert "4 overruns in 1 s, max 9 ms" in m.reason
    # Recovery needs fewer than 4 / 2 misses in the window for 0.5 s: the misses up to 1.70 leave it at 2.70.
    assert m.record(2.60, -0.001) is None and m.starved
    assert m.record(2.71, 0.002) is None                 # one miss: under the half, the healthy time starts here
    assert m.record(3.10, -0.001) is None and m.starved
    assert m.record(3.21, -0.001) == "recovered" and not m.starved and "after 1.5 s starved" in m.reason
    assert m.record(3.30, 0.25) == "starved" and "max 250 ms" in m.reason    # one stall past starve_stall_s
    assert m.record(3.90, 0.21) is None                  # another stall: still starved
    assert m.record(4.31, -0.001) is None                # the one at 3.30 left the window: healthy from here
    assert m.record(4.80, -0.001) is None and m.record(4.82, -0.001) == "recovered"
    assert m.episodes == 2


def _flight(flight_models, world, tmp_path, cfg, stop_after_s: float | None):
    """Fly 8 m east, starving the loop from 1 s into the avoid phase for stop_after_s (None: for ever)."""
    state = {}

    def inject(loop, sim, t):
        state.setdefault("t0", t)
        loop.clock.delay_s = DELAY_S if stop_after_s is None or t < state["t0"] + stop_after_s else 0.0

    f = fly_with_fault(cfg, world, flight_models["goal"], tmp_path, inject, ahead_m=8.0, max_sim_s=60.0,
                       clock_factory=DelayingClock)
    return f, state


def _mpc_setpoints_between(log_path, t0: float, t1: float) -> int:
    with FlightLogReader(log_path) as reader:
        return sum(1 for m in reader.messages(["/setpoint"])
                   if m.payload["kind"] in MPC_SETPOINT_KINDS and t0 < m.payload["t_s"] < t1)


def test_starved_loop_holds_position_then_resumes_and_arrives(flight_models, empty_world, tmp_path):
    cfg = small_config()
    f, _ = _flight(flight_models, empty_world, tmp_path, cfg, stop_after_s=2.0)
    r = f.result
    codes = r.event_codes()
    assert codes.index("loop_starved") < codes.index("loop_recovered") < codes.index("goal_reached"), codes
    assert r.phase == Phase.DONE
    ev = {e.code: e for e in r.events}
    starved, recovered = ev["loop_starved"], ev["loop_recovered"]
    assert "overruns in" in starved.reason and "max" in starved.reason and "position control" in starved.reason
    assert recovered.t_s - starved.t_s >= cfg.flight.starve_recover_s
    # While starved the loop flew on position setpoints only (no MPC setpoints from a stale loop) ...
    assert _mpc_setpoints_between(f.log_path, starved.t_s + 0.05, recovered.t_s - 0.05) == 0
    # ... and the policy flew again after it (MPC setpoints until the goal).
    assert _mpc_setpoints_between(f.log_path, recovered.t_s, ev["goal_reached"].t_s) > 50
    assert r.stats.starvations == 1 and r.stats.starved_ticks > 0
    assert {"loop_starved", "loop_recovered"} <= set(logged_codes(f))
    assert_safe_end(f, "landed")


def test_loop_that_stays_starved_lands(flight_models, empty_world, tmp_path):
    cfg = small_config()
    cfg = dataclasses.replace(cfg, flight=dataclasses.replace(cfg.flight, starve_land_s=2.0))
    f, state = _flight(flight_models, empty_world, tmp_path, cfg, stop_after_s=None)
    r = f.result
    codes = r.event_codes()
    assert "loop_starved" in codes and "goal_reached" not in codes and "loop_recovered" not in codes, codes
    land = next(e for e in r.events if e.to_phase == Phase.LAND)
    assert land.code == "abort_requested" and "loop starved for" in land.reason
    starved = next(e for e in r.events if e.code == "loop_starved")
    assert land.t_s - starved.t_s == pytest.approx(cfg.flight.starve_land_s, abs=0.2)
    assert r.phase == Phase.DONE
    # The vehicle was held, not flown on: it stopped within a few metres of where the loop starved.
    with FlightLogReader(f.log_path) as reader:
        states = [s for s in reader.states("/telemetry") if np.isfinite(s.t_s)]
    at = {name: min(states, key=lambda s, t=t: abs(s.t_s - t)) for name, t in (("starved", starved.t_s), ("land", land.t_s))}
    assert np.linalg.norm(at["land"].pos_enu_m[:2] - at["starved"].pos_enu_m[:2]) < 3.0
    assert np.linalg.norm(at["land"].vel_enu_m_s[:2]) < cfg.safety.brake_speed_m_s + 0.2
    assert_safe_end(f, "landed")
