"""Every failsafe of the supervisor triggered in flight by the fault it handles (lockstep sim over real UDP).

Each test flies the goal-seeking test model (tests/test_flight.py) towards a goal 15 m east, injects one
fault shortly after the avoid phase starts, and checks three things: the supervisor's reason is the
fault's code (and is in the MCAP log), the vehicle ends hovering or landed (sim state a few seconds after
the loop ended, nobody commanding), and the sim never saw a crash.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_flight import build_models, load_parts, mission_goal, small_config

from mavrl_deploy.flightlog.reader import FlightLogReader
from mavrl_deploy.records import Phase

pytestmark = pytest.mark.integration
INJECT_AFTER_S = 1.0       # into the avoid phase


@pytest.fixture(scope="session")
def flight_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


@pytest.fixture(scope="module")
def empty_world():
    from sim_bridge.world.generator import generate_world

    return generate_world(1, obstacle_free=True)


class FreezableDepth:
    """The lockstep camera, but `frozen` stops new frames (a stalled camera driver)."""

    def __init__(self, sim) -> None:
        self.sim = sim
        self.frozen = False
        self._last = None

    def latest(self):
        if not self.frozen:
            self._last = self.sim.latest_frame
        return self._last

    def close(self) -> None:
        pass


def fly_with_fault(cfg, world, model_dir, tmp_path, inject, *, ahead_m=15.0, depth_factory=None, max_sim_s=60.0,
                   clock_factory=None):
    """Fly, calling inject(loop, sim, t) once per tick from INJECT_AFTER_S into the avoid phase."""
    from mavrl_deploy.dryrun import fly_lockstep

    policy, mpc = load_parts(cfg, model_dir)
    state = {"t_avoid": None}

    def hook(loop, sim, t):
        if state["t_avoid"] is None and loop.phase == Phase.AVOID:
            state["t_avoid"] = t
        if state["t_avoid"] is not None and t >= state["t_avoid"] + INJECT_AFTER_S:
            inject(loop, sim, t)

    return fly_lockstep(cfg, world, mission_goal(world, cfg, ahead_m), policy, mpc, tmp_path / "flight.mcap",
                        hooks=(hook,), max_sim_s=max_sim_s, depth_source_factory=depth_factory,
                        clock_factory=clock_factory)


def assert_safe_end(f, expect: str) -> None:
    """The vehicle is landed (disarmed on the ground) or hovering (armed, still, well above ground); never crashed."""
    sim = f.sim
    st = sim.state
    assert sim.crash is None, sim.crash
    if expect == "landed":
        assert not sim.autopilot.armed and st.pos_enu_m[2] < 0.05, (st.pos_enu_m, sim.autopilot.armed)
    else:
        assert sim.autopilot.armed and st.pos_enu_m[2] > 1.0, (st.pos_enu_m, sim.autopilot.armed)
        assert np.linalg.norm(st.vel_enu_m_s) < 0.5, st.vel_enu_m_s


def logged_codes(f) -> list[str]:
    with FlightLogReader(f.log_path) as reader:
        return [m.payload["code"] for m in reader.messages(["/supervisor/event"])]


def assert_nonfinite_brake_then_land(f) -> None:
    """A non-finite network output braked (nonfinite_policy, also in the log), then the flight landed safely."""
    codes = f.result.event_codes()
    assert "nonfinite_policy" in codes, codes
    assert f.result.phase == Phase.DONE and "abort_requested" not in codes
    assert f.loop.stats.policy_failures > 0
    assert "nonfinite_policy" in logged_codes(f)
    assert_safe_end(f, "landed")


def test_stale_depth_brakes_then_lands(flight_models, empty_world, tmp_path):
    cfg = small_config(brake_timeout_s=2.0)
    holder = {}

    def factory(sim):
        holder["d"] = FreezableDepth(sim)
        return holder["d"]

    def inject(loop, sim, t):
        holder["d"].frozen = True

    f = fly_with_fault(cfg, empty_world, flight_models["goal"], tmp_path, inject, depth_factory=factory)
    codes = f.result.event_codes()
    assert "depth_stale" in codes and "brake_timeout" in codes, codes
    assert f.result.phase == Phase.DONE and "goal_reached" not in codes
    assert "depth_stale" in logged_codes(f)
    assert_safe_end(f, "landed")


def test_stale_depth_recovers_and_resumes(flight_models, empty_world, tmp_path):
    cfg = small_config()
    holder = {}

    def factory(sim):
        holder["d"] = FreezableDepth(sim)
        return holder["d"]

    def inject(loop, sim, t):
        holder.setdefault("t0", t)
        holder["d"].frozen = t < holder["t0"] + 0.6

    f = fly_with_fault(cfg, empty_world, flight_models["goal"], tmp_path, inject, ahead_m=6.0, depth_factory=factory)
    codes = f.result.event_codes()
    assert codes.index("depth_stale") < codes.index("recovered") < codes.index("goal_reached"), codes
    assert f.result.phase == Phase.DONE
    assert_safe_end(f, "landed")


def test_stale_telemetry_hands_over_to_autopilot_failsafe(flight_models, empty_world, tmp_path):
    cfg = small_config()

    def inject(loop, sim, t):
        sim.autopilot._send_due = lambda: None     # the autopilot's telemetry (and heartbeat) stop reaching us

    f = fly_with_fault(cfg, empty_world, flight_models["goal"], tmp_path, inject)
    codes = f.result.event_codes()
    assert f.result.phase == Phase.RELEASED and codes[-1] == "telemetry_stale", codes
    # Our setpoints stopped, so the sim's COM_OF_LOSS_T failsafe took over and holds position.
    assert f.sim.autopilot.failsafe
    assert_safe_end(f, "hovering")


def test_nan_network_output_brakes(flight_models, empty_world, tmp_path):
    cfg = small_config(brake_timeout_s=2.0)
    f = fly_with_fault(cfg, empty_world, flight_models["nan"], tmp_path, lambda *a: None)
    assert_nonfinite_brake_then_land(f)


def test_nan_encoder_output_brakes(flight_models, empty_world, tmp_path):
    # The depth worker encodes each frame; a NaN code must stop the policy (the LSTM would turn it into a finite,
    # meaningless action: policy.py), brake, then land.
    cfg = small_config(brake_timeout_s=2.0)
    f = fly_with_fault(cfg, empty_world, flight_models["nan_encoder"], tmp_path, lambda *a: None)
    assert_nonfinite_brake_then_land(f)
    assert f.loop.stats.policy_steps == 0
    with FlightLogReader(f.log_path) as reader:
        texts = [m.payload["message"] for m in reader.messages(["/log"])]
    assert any("encoder.onnx output 'z_vae' is not finite" in t for t in texts), texts


def test_geofence_breach_brakes_then_lands(flight_models, empty_world, tmp_path):
    cfg = small_config(geofence_radius_m=16.0)
    holder = {}

    def inject(loop, sim, t):
        holder.setdefault("t0", t)
        if t < holder["t0"] + 2.5:
            sim.autopilot.quad._x[21] = 8.0      # a gust of 8 m/s^2 northwards (world frame) for 2.5 s

    f = fly_with_fault(cfg, empty_world, flight_models["goal"], tmp_path, inject)
    codes = f.result.event_codes()
    assert "geofence" in codes and f.result.phase == Phase.DONE, codes
    i = codes.index("geofence")
    assert f.result.events[i].to_phase == Phase.BRAKE and f.result.events[i + 1].to_phase == Phase.LAND
    assert_safe_end(f, "landed")


def test_mode_taken_away_stops_commanding(flight_models, empty_world, tmp_path):
    from sim_bridge.px4.modes import MODE_POSCTL

    cfg = small_config()
    holder = {}

    def inject(loop, sim, t):
        if "done" not in holder:
            holder["done"] = t
            sim.autopilot.set_mode(MODE_POSCTL)   # the pilot flips the mode switch to Position

    f = fly_with_fault(cfg, empty_world, flight_models["goal"], tmp_path, inject)
    codes = f.result.event_codes()
    assert f.result.phase == Phase.RELEASED and codes[-1] == "mode_changed", codes
    # We stopped at once: the mode shows in the 1 Hz HEARTBEAT, and no setpoint went out after we saw it.
    release_t = f.result.events[-1].t_s
    assert release_t - holder["done"] <= 1.05
    with FlightLogReader(f.log_path) as reader:
        last_sp = max(m.payload["t_s"] for m in reader.messages(["/setpoint"]))
    assert last_sp <= release_t
    assert_safe_end(f, "hovering")


def test_low_battery_lands(flight_models, empty_world, tmp_path):
    cfg = small_config()

    def inject(loop, sim, t):
        sim.autopilot._battery_used_mah = 0.85 * cfg.sim.battery_capacity_mah   # 15 % left (< 20 %)

    f = fly_with_fault(cfg, empty_world, flight_models["goal"], tmp_path, inject)
    codes = f.result.event_codes()
    assert "low_battery" in codes and f.result.phase == Phase.DONE, codes
    ev = f.result.events[codes.index("low_battery")]
    assert ev.to_phase == Phase.LAND
    assert_safe_end(f, "landed")


def test_geofence_floor_breach_brakes_upwards_then_lands(flight_models, empty_world, tmp_path):
    cfg = small_config(geofence_min_alt_m=2.0)
    holder = {}

    def inject(loop, sim, t):
        holder.setdefault("t0", t)
        if t < holder["t0"] + 1.5:
            sim.autopilot.quad._x[22] = -6.0     # a downdraft of 6 m/s^2 for 1.5 s

    f = fly_with_fault(cfg, empty_world, flight_models["goal"], tmp_path, inject)
    codes = f.result.event_codes()
    i = codes.index("geofence")
    ev, after = f.result.events[i], f.result.events[i + 1]
    assert "floor" in ev.reason and after.to_phase == Phase.LAND and f.result.phase == Phase.DONE, codes
    # Braking below the floor commands a climb back towards floor + FLOOR_MARGIN_M, not a hold at the breach height.
    with FlightLogReader(f.log_path) as reader:
        brake = [m.payload for m in reader.messages(["/setpoint"]) if m.payload["kind"] == "position"
                 and ev.t_s <= m.payload["t_s"] < after.t_s]
    assert brake and all(p["pos_enu_m"] is None and p["vel_enu_m_s"][2] > 0.0 for p in brake)
    assert_safe_end(f, "landed")


def test_nonfinite_mpc_output_brakes_on_position_control(flight_models, empty_world, tmp_path):
    """AccelMpc never returns NaN by contract; a broken solver that does must still end landed."""
    from mavrl_deploy.dryrun import fly_lockstep
    from mavrl_deploy.mpc.records import MpcResult
    from mavrl_deploy.records import RateThrustCommand

    cfg = small_config(brake_timeout_s=2.0)
    policy, real_mpc = load_parts(cfg, flight_models["goal"])

    class BrokenMpc:
        def __init__(self) -> None:
            self.calls = 0

        def reset(self) -> None:
            real_mpc.reset()

        def solve(self, state, action, now_s):
            self.calls += 1
            if self.calls > 100:            # 1 s into the avoid phase
                return MpcResult(RateThrustCommand(np.full(3, np.nan), float("nan"), now_s), 0.1, False, "ok")
            return real_mpc.solve(state, action, now_s)

    mpc = BrokenMpc()
    f = fly_lockstep(cfg, empty_world, mission_goal(empty_world, cfg, 15.0), policy, mpc, tmp_path / "flight.mcap",
                     max_sim_s=60.0)
    codes = f.result.event_codes()
    assert "nonfinite_mpc" in codes and f.result.phase == Phase.DONE and "abort_requested" not in codes, codes
    assert f.loop.link.stats.nonfinite_setpoints == 1      # the one NaN command was refused at the MAVLink edge
    assert_safe_end(f, "landed")
