"""Telemetry jumps: an EKF reset on the autopilot moves its local frame by metres mid-flight.

PX4 resets its local position (vehicle_local_position xy/z_reset_counter; MAVLink ODOMETRY.reset_counter) when
its estimator re-aligns, e.g. on GPS re-acquisition: from then on LOCAL_POSITION_NED reports the same place with
new coordinates, and position setpoints are read in the new frame. The `UdpRelay` (tests/test_faults_harness.py)
does exactly that to the sim autopilot's link: from the fault on it adds the offset to LOCAL_POSITION_NED,
ODOMETRY and HOME_POSITION and bumps ODOMETRY.reset_counter (autopilot -> daemon), and takes it off
SET_POSITION_TARGET_LOCAL_NED positions (daemon -> autopilot).

The daemon must: restart its filter (no smoothing across the jump), move the goal, the geofence origin and its
hold points with the frame (or it flies to the old coordinates: a wild command of several metres), brake until
the estimate settles, then resume and arrive at the same place in the world. Plus the estimator's jump report
without a flight (both reset paths).
"""

from __future__ import annotations

import numpy as np
import pytest
from test_faults_harness import assert_safe_end, build_models, fly_faulted, mission_goal, report, small_config

from mavrl_deploy.estimator import Estimator
from mavrl_deploy.flightlog.reader import FlightLogReader
from mavrl_deploy.records import Phase

JUMP_ENU_M = np.array([4.0, -3.0, 0.0])      # east 4 m, south 3 m: 5 m, far beyond reset_jump_m and the goal tolerance


@pytest.fixture(scope="session")
def flight_models(tmp_path_factory):
    return build_models(tmp_path_factory.getbasetemp() / "flight-models")


@pytest.fixture(scope="module")
def empty_world():
    from sim_bridge.world.generator import generate_world

    return generate_world(1, obstacle_free=True)


class EkfReset:
    """Relay rewrites that move the autopilot's local frame by `jump_enu_m` once `active`."""

    def __init__(self, jump_enu_m: np.ndarray) -> None:
        self.active = False
        e, n, u = (float(x) for x in jump_enu_m)
        self.d_ned = (n, e, -u)

    def down(self, msg) -> bool:
        if not self.active:
            return False
        kind = msg.get_type()
        if kind in ("LOCAL_POSITION_NED", "ODOMETRY", "HOME_POSITION"):
            msg.x += self.d_ned[0]
            msg.y += self.d_ned[1]
            msg.z += self.d_ned[2]
            if kind == "ODOMETRY":
                msg.reset_counter = (msg.reset_counter + 1) % 256
            return True
        return False

    def up(self, msg) -> bool:
        if not self.active or msg.get_type() != "SET_POSITION_TARGET_LOCAL_NED":
            return False
        msg.x -= self.d_ned[0]
        msg.y -= self.d_ned[1]
        msg.z -= self.d_ned[2]
        return True


@pytest.mark.integration
def test_ekf_reset_mid_avoid_brakes_moves_the_goal_and_arrives_at_the_same_place(flight_models, empty_world, tmp_path):
    cfg = small_config()
    reset = EkfReset(JUMP_ENU_M)
    true_goal = mission_goal(empty_world, cfg, 10.0)
    seen = {}

    def setup_relay(loop, sim, relay, t):
        if not reset.active:
            relay.rewrite_down, relay.rewrite_up = reset.down, reset.up
            reset.active = True
            seen["t0"] = t
            seen["speed0"] = float(np.hypot(*sim.state.vel_enu_m_s[:2]))

    f = fly_faulted(cfg, empty_world, flight_models["goal"], tmp_path, setup_relay, ahead_m=10.0, relay=True)
    r = f.result
    codes = r.event_codes()
    assert f.loop.estimator.resets >= 1
    i = codes.index("estimator_reset")
    ev = r.events[i]
    assert ev.to_phase == Phase.BRAKE and "jumped by" in ev.reason and ev.t_s - seen["t0"] < 0.1, str(ev)
    assert codes.index("recovered") > i and "goal_reached" in codes and r.phase == Phase.DONE, codes
    assert "geofence" not in codes, codes          # the fence origin moved with the frame
    np.testing.assert_allclose(f.loop.supervisor.goal_enu_m, true_goal + JUMP_ENU_M, atol=0.3)
    # Arrived (and landed) at the same place in the world, not at the old coordinates 5 m away.
    st = f.sim.state
    assert np.hypot(*(st.pos_enu_m[:2] - true_goal[:2])) < cfg.flight.goal_tolerance_m + 0.5, st.pos_enu_m
    # No wild command: no position setpoint more than a few metres from where the vehicle was, no speed-up.
    with FlightLogReader(f.log_path) as reader:
        held = [np.array(m.payload["pos_enu_m"]) for m in reader.messages(["/setpoint"])
                if m.payload["kind"] == "position" and m.payload["pos_enu_m"] is not None and m.log_time_s > seen["t0"]]
        est = [np.array(m.payload["pos_enu_m"]) for m in reader.messages(["/telemetry"])
               if m.log_time_s > seen["t0"] and m.payload["pos_enu_m"] is not None]
    assert held and est
    assert min(np.linalg.norm(h[:2] - est[-1][:2]) for h in held[-5:]) < 1.0    # the last holds are where it landed
    assert f.watch.max_speed_after_m_s < seen["speed0"] + 1.0, (f.watch.max_speed_after_m_s, seen)
    assert_safe_end(f, "landed")
    report("ekf_reset_5m_brake", f.watch.to_hover_s())


def _feed(est: Estimator, t0: float, t1: float, pos_fn, counter: int = 0, boot_offset_s: float | None = None) -> None:
    """Samples every 20 ms on [t0, t1); with boot_offset_s, autopilot boot stamps t - boot_offset_s."""
    from types import SimpleNamespace

    for t in np.arange(t0, t1, 0.02):
        p = pos_fn(t)
        boot = float("nan") if boot_offset_s is None else float(t - boot_offset_s)
        est.update(SimpleNamespace(reset_counter=counter, pos_boot_s=boot, att_boot_s=boot,
                                   pos_valid=True, att_valid=True, pos_t_s=float(t), att_t_s=float(t),
                                   pos_enu_m=p, vel_enu_m_s=np.array([1.0, 0.0, 0.0]), q_enu_flu=np.array([1.0, 0, 0, 0]),
                                   rates_flu_rad_s=np.zeros(3)))


@pytest.mark.parametrize("with_counter", [True, False])
def test_estimator_reports_the_jump_of_a_reset_once(with_counter):
    """With a reset counter (PX4 ODOMETRY) or without (a gated jump, e.g. ArduPilot): the jump is the new
    position minus the old filter's prediction, reported once."""
    est = Estimator()
    _feed(est, 0.0, 1.0, lambda t: np.array([t, 0.0, 2.0]))
    assert est.pop_reset_jump() is None
    _feed(est, 1.0, 1.5, lambda t: np.array([t, 0.0, 2.0]) + JUMP_ENU_M, counter=1 if with_counter else 0)
    assert est.resets >= 1
    np.testing.assert_allclose(est.pop_reset_jump(), JUMP_ENU_M, atol=0.1)
    assert est.pop_reset_jump() is None
    np.testing.assert_allclose(est.state_at(1.48).pos_enu_m, np.array([1.48, 0.0, 2.0]) + JUMP_ENU_M, atol=0.05)


def test_an_autopilot_reboot_restarts_the_filter_without_a_frame_jump():
    """A boot clock that starts again is a reboot, not an EKF reset: the filter restarts, no jump is reported."""
    est = Estimator()
    _feed(est, 0.0, 3.0, lambda t: np.array([t, 0.0, 2.0]), boot_offset_s=0.0)
    _feed(est, 3.0, 3.5, lambda t: np.array([t, 0.0, 2.0]) + JUMP_ENU_M, boot_offset_s=3.0)   # boot stamps from 0
    assert est.resets >= 1 and est.pop_reset_jump() is None
