"""Ticks that keep raising, in flight (lockstep sim over real UDP, real ONNX Runtime, real MCAP log).

From one second into the avoid phase every policy step raises what ONNX Runtime raises for a session that broke
(onnxruntime's Fail), which the policy step does not expect: the whole tick raises, tick after tick. Before, the
loop logged "tick failed" and carried on commanding nothing new (the autopilot flew the last attitude target),
then after 20 gave up, and the vehicle fell. Now the loop brakes on the autopilot's position control after
TICK_FAIL_BRAKE failures and, still failing after TICK_FAIL_LAND_S, switches the autopilot to its land mode: it
lands. A failure that clears before that resumes the avoid phase.
"""

from __future__ import annotations

import pytest
from test_faults_harness import assert_safe_end, build_models, fly_faulted, load_parts, small_config

from mavrl_deploy.dryrun import lockstep_config
from mavrl_deploy.records import EventCode
from mavrl_deploy.supervisor_io import TICK_FAIL_LAND_S

pytestmark = pytest.mark.integration


@pytest.fixture(scope="session")
def flight_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


@pytest.fixture(scope="module")
def empty_world():
    from sim_bridge.world.generator import generate_world

    return generate_world(1, obstacle_free=True)


class BreakingPolicy:
    """The real OnnxPolicy, whose steps raise onnxruntime's Fail while `broken` is set."""

    def __init__(self, policy) -> None:
        self._policy = policy
        self.broken = False

    def __getattr__(self, name):
        return getattr(self._policy, name)

    def _check(self) -> None:
        if self.broken:
            from onnxruntime.capi.onnxruntime_pybind11_state import Fail

            raise Fail("[ONNXRuntimeError] : 1 : FAIL : Non-zero status code returned while running LSTM node")

    def step(self, *args, **kwargs):
        self._check()
        return self._policy.step(*args, **kwargs)

    def step_encoded(self, *args, **kwargs):
        self._check()
        return self._policy.step_encoded(*args, **kwargs)


def _fly(cfg, models, world, tmp_path, fail_for_s: float | None):
    policy, mpc = load_parts(cfg, models["goal"])
    breaking = BreakingPolicy(policy)
    state = {}

    def inject(loop, sim, relay, t):
        state.setdefault("t0", t)
        breaking.broken = fail_for_s is None or t - state["t0"] < fail_for_s

    f = fly_faulted(cfg, world, models["goal"], tmp_path, inject, policy_mpc=(breaking, mpc), settle_s=12.0)
    return f, state["t0"]


def test_ticks_that_keep_failing_brake_then_land(flight_models, empty_world, tmp_path):
    """The policy steps every tenth tick, so one tick in ten raises: the supervisor brakes, then lands."""
    cfg = lockstep_config(small_config())     # no wall-clock MPC deadline: a loaded machine flies the same
    f, t0 = _fly(cfg, flight_models, empty_world, tmp_path, None)
    failed = [e for e in f.result.events if e.code == EventCode.TICK_FAILED]
    assert [e.is_transition for e in failed] == [False, True], [str(e) for e in failed]
    assert "Fail" in failed[0].reason and failed[1].t_s - t0 < 0.4, [str(e) for e in failed]
    codes = f.codes()
    land = next(e for e in f.result.events if e.code == EventCode.ABORT_REQUESTED)
    assert "ticks failing" in land.reason and TICK_FAIL_LAND_S <= land.t_s - t0 < TICK_FAIL_LAND_S + 0.3, str(land)
    assert "goal_reached" not in codes and f.result.phase.value == "done", codes
    assert [e["code"] for e in f.logged_events()].count(EventCode.TICK_FAILED) == 2
    assert_safe_end(f, "landed")


def test_ticks_that_fail_briefly_brake_and_the_mission_goes_on(flight_models, empty_world, tmp_path):
    cfg = lockstep_config(small_config())     # no wall-clock MPC deadline: a loaded machine flies the same
    f, t0 = _fly(cfg, flight_models, empty_world, tmp_path, 0.3)
    codes = f.codes()
    assert codes.count(EventCode.TICK_FAILED) == 2 and "recovered" in codes, codes
    resumed = next(e for e in f.result.events if e.code == EventCode.RECOVERED)
    assert resumed.to_phase.value == "avoid" and resumed.t_s - t0 < 2.5, str(resumed)
    assert not any("ticks failing" in e.reason for e in f.result.events), codes     # no landing for a brief spell
    assert f.loop.stats.tick_errors == 3 and f.loop.stats.policy_steps > 50
    assert_safe_end(f, "landed")


def test_every_tick_failing_switches_the_autopilot_to_its_land_mode(flight_models, empty_world, tmp_path):
    """Every tick raises (a log writer that breaks): the loop brakes on position control, then asks the
    autopilot's land mode itself and stops once it is accepted."""
    cfg = lockstep_config(small_config())     # no wall-clock MPC deadline: a loaded machine flies the same
    state = {}

    def inject(loop, sim, relay, t):
        if "t0" not in state:
            state["t0"] = t

            def broken(*a, **k):
                raise OSError(28, "No space left on device")

            loop.log.log_loop_timing = broken

    policy, mpc = load_parts(cfg, flight_models["goal"])
    f = fly_faulted(cfg, empty_world, flight_models["goal"], tmp_path, inject, policy_mpc=(policy, mpc), settle_s=12.0)
    notes = [e for e in f.result.events if e.code == EventCode.TICK_FAILED and not e.is_transition]
    assert len(notes) == 2 and "braking" in notes[0].reason and "land mode" in notes[1].reason, notes
    assert TICK_FAIL_LAND_S <= notes[1].t_s - state["t0"] < TICK_FAIL_LAND_S + 0.1
    assert f.loop.stats.tick_errors >= TICK_FAIL_LAND_S * cfg.flight.setpoint_rate_hz
    assert_safe_end(f, "landed")
