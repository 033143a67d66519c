"""The daemon's ArduPilot dialect: what it sends ArduCopter to take off, hold and lean, pinned against the simulated
ArduCopter over real UDP (and, for the take-off sequence's decisions, against the link's own commands)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from mavrl_deploy.clock import ManualClock
from mavrl_deploy.config import load_sim_config
from mavrl_deploy.flight.commander import CommandedTakeoff, CommandedTakeoffState, LevelClimb
from mavrl_deploy.mavlink.dialects import ARDUCOPTER_DEFAULT_ANGLE_MAX_CD, ArduPilotDialect, Px4Dialect
from mavrl_deploy.mavlink.link import MavlinkLink
from mavrl_deploy.mavlink.wire import mavlink
from mavrl_deploy.records import LandedState
from sim_bridge.ardupilot.autopilot import SimArduCopter


class Sim:
    """The simulated ArduCopter and the daemon's link to it, on one ManualClock (the sim steps while the link waits)."""

    def __init__(self, mode: str = "GUIDED", source_system: int = 1) -> None:
        base = load_sim_config()
        self.cfg = dataclasses.replace(base.mavlink, autopilot="auto", ardupilot_mode=mode, source_system=source_system)
        self.clock = ManualClock(0.0)
        import socket

        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        self.ap = SimArduCopter(base, None, clock=self.clock, listen=("127.0.0.1", 0), send_to=("127.0.0.1", port))
        self.link = MavlinkLink(dataclasses.replace(self.cfg, url=f"udpin:127.0.0.1:{port}"), self.clock)

    def run(self, seconds: float, each=None) -> None:
        for _ in range(int(round(seconds / 0.02))):
            self.ap.step(0.02)
            self.link.poll()
            if each is not None:
                each()

    def close(self) -> None:
        self.link.close()
        self.ap.close()


@pytest.fixture
def sim():
    s = Sim()
    yield s
    s.close()


def test_streams_and_lean_limit_requested_on_connect(sim):
    sim.run(1.5)                            # the autopilot's heartbeat: the link knows it speaks ArduPilot
    assert sim.link.dialect.name == "ardupilot" and sim.link.telemetry.pos_enu_m is not None
    assert not np.all(np.isfinite(sim.link.telemetry.pos_enu_m))      # ArduCopter streams nothing unasked
    sim.link.request_telemetry_streams(50.0)
    sim.run(1.0)
    tm = sim.link.telemetry
    assert np.all(np.isfinite(tm.pos_enu_m)) and tm.home_valid and math.isfinite(tm.battery_v)
    assert tm.landed_state == LandedState.ON_GROUND
    assert sim.link.param("ANGLE_MAX") == 3000.0 and sim.link.param("SYSID_MYGCS") == 255.0
    assert sim.ap.gcs_heartbeats == 0 and not sim.link.taken_for_gcs   # system id 1 is not SYSID_MYGCS


def test_lean_limit_from_angle_max():
    d = ArduPilotDialect(load_sim_config().mavlink)
    assert d.lean_limit_deg(2500.0) == 25.0
    assert d.lean_limit_deg(None) == ARDUCOPTER_DEFAULT_ANGLE_MAX_CD / 100.0 == 30.0
    assert d.lean_limit_deg(math.nan) == 30.0 and math.isinf(Px4Dialect().lean_limit_deg(2500.0))


def test_guided_takeoff_sends_nav_takeoff_then_nothing_until_off_the_ground(sim):
    sim.run(1.0)
    sim.link.request_telemetry_streams(50.0)
    sim.run(1.0)
    sim.link.set_companion_mode(on_wait=lambda: sim.ap.step(0.02))
    sim.link.arm(on_wait=lambda: sim.ap.step(0.02))
    takeoff = CommandedTakeoff(sim.link.dialect.takeoff, 1.0, 0.8)
    target = np.array([0.0, 0.0, 2.5])
    out, errors = [], []

    def tick():
        sp, err = takeoff.step(sim.clock.now(), sim.link.telemetry, sim.link, target, 0.0, np.array([0.0, 10.0, 2.5]))
        out.append(sp)
        errors.append(err)

    def tick_and_send():
        tick()
        if out[-1] is not None:
            sim.link.send_position_target(pos_enu_m=out[-1].pos_enu_m, vel_enu_m_s=out[-1].vel_enu_m_s,
                                          yaw_enu_rad=out[-1].yaw_enu_rad)
            lifted.append(float(sim.ap.state.pos_enu_m[2]))

    lifted: list[float] = []
    sim.run(8.0, tick_and_send)
    assert [c[4] for c in sim.ap.command_log if c[4] == mavlink.MAV_CMD_NAV_TAKEOFF] == [mavlink.MAV_CMD_NAV_TAKEOFF]
    assert not any(errors) and out[0] is None and lifted and min(lifted) >= 0.3   # no target before lift-off
    assert takeoff.state is CommandedTakeoffState.STREAMING and sim.ap.targets_ignored_landed == 0
    st = sim.ap.state
    assert abs(float(st.pos_enu_m[2]) - 2.5) < 0.2 and sim.ap.armed
    w, x, y, z = st.q_enu_flu
    assert abs(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)) - math.pi / 2) < 0.1   # facing the goal (north)


def test_guided_takeoff_refused_is_the_supervisors_command_error(sim):
    sim.run(1.0)
    sim.link.request_telemetry_streams(50.0)
    sim.run(1.0)
    sim.link.set_companion_mode(on_wait=lambda: sim.ap.step(0.02))      # GUIDED, but not armed: NAV_TAKEOFF FAILED
    takeoff = CommandedTakeoff("nav_takeoff", 1.0, 0.8)
    errors = []
    sim.run(1.0, lambda: errors.append(takeoff.step(sim.clock.now(), sim.link.telemetry, sim.link, np.array([0, 0, 2.5]),
                                                    0.0, np.array([10.0, 0.0, 2.5]))[1]))
    assert takeoff.state is CommandedTakeoffState.FAILED
    assert any(e is not None and "MAV_CMD_NAV_TAKEOFF" in e for e in errors)


def test_nogps_takeoff_is_a_level_climb_that_slows_into_the_altitude():
    takeoff = CommandedTakeoff("climb_rate", 1.0, 0.8)

    class Tm:
        pos_enu_m = np.array([0.0, 0.0, 0.0])
        yaw_enu_rad = 0.3
        landed_state = LandedState.ON_GROUND

    sp, err = takeoff.step(0.0, Tm, None, np.array([0.0, 0.0, 2.5]), None, np.array([0.0, 0.0, 2.5]))
    assert err is None and sp == LevelClimb(0.3, 1.0)       # goal overhead: the vehicle's own yaw; capped climb
    Tm.pos_enu_m = np.array([0.0, 0.0, 2.3])
    sp, _ = takeoff.step(0.1, Tm, None, np.array([0.0, 0.0, 2.5]), None, np.array([0.0, 0.0, 2.5]))
    assert sp.climb_rate_m_s == pytest.approx(0.2)


def test_level_climb_zero_is_half_thrust_and_holds_on_arducopter():
    """A brake or hold in GUIDED_NOGPS goes out as level attitude with thrust field 0.5: ArduCopter holds altitude."""
    s = Sim("GUIDED_NOGPS")
    try:
        s.run(1.0)
        s.link.request_telemetry_streams(50.0)
        s.run(0.5)
        s.link.set_companion_mode(on_wait=lambda: s.ap.step(0.02))
        s.link.arm(on_wait=lambda: s.ap.step(0.02))
        d = s.link.dialect
        assert not d.follows_position_targets and d.thrust_field(0.5, 0.0) == 0.5
        q_level = np.array([1.0, 0.0, 0.0, 0.0])
        s.run(3.0, lambda: s.link.send_attitude_thrust(q_level, 0.5, climb_rate_m_s=1.0))
        up = float(s.ap.state.pos_enu_m[2])
        assert up > 1.0
        s.run(1.0, lambda: s.link.send_attitude_thrust(q_level, 0.5, climb_rate_m_s=0.0))
        up = float(s.ap.state.pos_enu_m[2])
        s.run(2.0, lambda: s.link.send_attitude_thrust(q_level, 0.5, climb_rate_m_s=0.0))
        assert abs(float(s.ap.state.pos_enu_m[2]) - up) < 0.1
    finally:
        s.close()


def test_system_id_255_is_taken_for_the_gcs(caplog):
    s = Sim(source_system=255)          # pymavlink's default: ArduCopter's SYSID_MYGCS
    try:
        s.run(1.0)
        s.link.request_telemetry_streams(50.0)
        s.run(1.0)
        assert s.link.taken_for_gcs and s.ap.gcs_heartbeats > 0
        assert any("SYSID_MYGCS" in r.getMessage() for r in caplog.records)
    finally:
        s.close()
