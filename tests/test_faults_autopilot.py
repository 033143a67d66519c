"""The autopilot says no, and the MPC solver keeps failing: lockstep sim over real UDP, real ONNX Runtime, real MCAP.

- OFFBOARD refused (COMMAND_ACK DENIED, as PX4 does for a mode its checks refuse): the daemon aborts on the
  ground with the autopilot's answer in the reason, never arms, stops streaming;
- arming refused (TEMPORARILY_REJECTED, PX4's "Arming denied: Resolve system health failures first"): retried
  flight.ARM_RETRIES times ARM_RETRY_S apart (PX4 rejects an arm whose setpoints are not fresh yet), then
  aborted on the ground with the reason;
- the MPC's QP solve fails every tick from one second into the avoid phase (the real AccelMpc, its solver call
  failing): each tick flies the geometric fallback (logged on /mpc with its reason), and after
  flight.MPC_FAIL_TICKS in a row the supervisor brakes on the autopilot's position controller (`mpc_failing`)
  and lands after brake_timeout_s.
The rejections are the sim autopilot's own decision functions answering differently (the autopilot is what
fails); everything else is the real stack.
"""

from __future__ import annotations

import pytest
from test_faults_harness import assert_safe_end, build_models, fly_faulted, load_parts, report, small_config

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


def _ground_abort_checks(f) -> None:
    ap = f.sim.autopilot
    assert f.result.phase == Phase.ABORTED and f.codes()[-1] == "command_rejected", f.codes()
    assert not ap.armed and f.sim.state.pos_enu_m[2] < 0.05 and f.sim.crash is None
    with FlightLogReader(f.log_path) as reader:
        last_sp = max(m.payload["t_s"] for m in reader.messages(["/setpoint"]))
        logged = [m.payload["code"] for m in reader.messages(["/supervisor/event"])]
    assert last_sp <= f.result.events[-1].t_s + 1e-9        # no setpoint after the abort
    assert logged[-1] == "command_rejected"


def test_offboard_refused_aborts_on_the_ground_with_the_reason(flight_models, empty_world, tmp_path):
    from pymavlink.dialects.v20 import common as mavlink

    from sim_bridge.px4.modes import MAIN_OFFBOARD

    def setup(sim):
        ap = sim.autopilot
        real = ap._set_mode_request

        def refuse_offboard(base_mode, main, sub):
            if main == MAIN_OFFBOARD:
                ap.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
                return mavlink.MAV_RESULT_DENIED
            return real(base_mode, main, sub)

        ap._set_mode_request = refuse_offboard

    cfg = small_config()
    f = fly_faulted(cfg, empty_world, flight_models["goal"], tmp_path, sim_setup=setup, settle_s=0.5)
    _ground_abort_checks(f)
    ev = f.result.events[-1]
    assert "DO_SET_MODE(OFFBOARD)" in ev.reason and "DENIED" in ev.reason, ev.reason
    t_mode = next(e.t_s for e in f.result.events if e.code == "preflight_ok" and e.is_transition)
    report("offboard_refused_abort", ev.t_s - t_mode)


def test_arming_refused_is_retried_then_aborts_on_the_ground(flight_models, empty_world, tmp_path):
    from mavrl_deploy.flight.commander import ARM_RETRIES

    def setup(sim):
        sim.autopilot._arm_checks_ok = lambda: False      # a failing health check: PX4 answers TEMPORARILY_REJECTED

    cfg = small_config()
    f = fly_faulted(cfg, empty_world, flight_models["goal"], tmp_path, sim_setup=setup, settle_s=0.5)
    _ground_abort_checks(f)
    ev = f.result.events[-1]
    assert "ARM_DISARM(arm)" in ev.reason and "TEMPORARILY_REJECTED" in ev.reason, ev.reason
    denials = [text for _, _, text in f.sim.autopilot.statustexts if text.startswith("Arming denied")]
    assert len(denials) == ARM_RETRIES
    t_arm = next(e.t_s for e in f.result.events if e.code == "preflight_ok" and e.is_transition)
    report("arming_refused_abort", ev.t_s - t_arm)


def test_mpc_solver_failing_every_tick_flies_the_fallback_then_brakes_and_lands(flight_models, empty_world, tmp_path):
    from mavrl_deploy.safety import MPC_FAIL_TICKS

    cfg = small_config(brake_timeout_s=2.0)
    policy, mpc = load_parts(cfg, flight_models["goal"])
    real_rti = mpc._run_rti

    def inject(loop, sim, relay, t):
        mpc._run_rti = lambda: (False, "QP solver: maximum iterations reached")

    try:
        f = fly_faulted(cfg, empty_world, None, tmp_path, inject, policy_mpc=(policy, mpc))
    finally:
        mpc._run_rti = real_rti
    codes = f.codes()
    i = codes.index("mpc_failing")
    ev = f.result.events[i]
    assert ev.to_phase == Phase.BRAKE and "failed 50 ticks in a row (last: qp_failed)" in ev.reason, ev.reason
    # The failing ticks were flown by the fallback (rate setpoints still went out), each logged with its reason.
    dt = ev.t_s - f.watch.t_fault
    assert MPC_FAIL_TICKS / cfg.flight.setpoint_rate_hz - 0.05 <= dt <= MPC_FAIL_TICKS / cfg.flight.setpoint_rate_hz + 0.1
    with FlightLogReader(f.log_path) as reader:
        mpc_log = [m.payload for m in reader.messages(["/mpc"]) if f.watch.t_fault <= m.payload["t_s"] < ev.t_s]
        rates = [m.payload for m in reader.messages(["/setpoint"]) if m.payload["kind"] in MPC_SETPOINT_KINDS
                 and f.watch.t_fault <= m.payload["t_s"] < ev.t_s]
    assert len(mpc_log) >= MPC_FAIL_TICKS - 2 and all(p["status"] == "qp_failed" and p["fallback"] for p in mpc_log)
    assert len(rates) >= MPC_FAIL_TICKS - 2 and all(p["sent"] for p in rates)
    assert "brake_timeout" in codes and f.result.phase == Phase.DONE and "goal_reached" not in codes, codes
    assert_safe_end(f, "landed")
    report("mpc_failing_brake", f.watch.to_hover_s())
    report("mpc_failing_landed", f.watch.to_landed_s())
