"""The pilot's engage model (engage.py) on telemetry records: stand-by, engage, release, silence after a restart."""

import math

import numpy as np
import pytest

from mavrl_deploy.engage import EngageMonitor, EngageState
from mavrl_deploy.mavlink.modes import LandedState, decode_mode
from mavrl_deploy.mavlink.telemetry import Telemetry

POSCTL, OFFBOARD, HOLD = (3 << 16), (6 << 16), (4 << 16) | (3 << 24)


def tm(custom_mode: int, armed: bool = True, landed: LandedState = LandedState.IN_AIR, pos_t_s: float = 1.0):
    z = np.zeros(3)
    return Telemetry(t_s=1.0, recv_t_s=1.0, stamp_boot_s=1.0, pos_t_s=pos_t_s, att_t_s=1.0, pos_enu_m=z,
                     vel_enu_m_s=z, q_enu_flu=np.array([1.0, 0, 0, 0]), rates_flu_rad_s=z, armed=armed,
                     mode=decode_mode("px4", custom_mode), landed_state=landed, system_status=4, battery_v=16.0,
                     battery_pct=90.0, home_valid=True, home_enu_m=z, autopilot="px4")


def test_engage_needs_the_pilots_switch_in_the_air_after_our_stand_by_stream_and_release_is_at_once():
    m = EngageMonitor("OFFBOARD")
    assert m.step(None).state is EngageState.SILENT and not m.step(None).may_stream
    ground = m.step(tm(POSCTL, armed=False, landed=LandedState.ON_GROUND))
    assert ground.state is EngageState.STANDBY and ground.may_stream and ground.event is None
    # OFFBOARD on the ground (even armed) is no engage: nothing is sent, so PX4 cannot arm into our control.
    assert m.step(tm(OFFBOARD, armed=True, landed=LandedState.ON_GROUND)).state is EngageState.SILENT
    assert m.step(tm(POSCTL)).state is EngageState.STANDBY        # the pilot took off in Position
    step = m.step(tm(OFFBOARD))
    assert (step.state, step.event, m.engages) == (EngageState.ENGAGED, "engaged", 1)
    assert m.step(tm(OFFBOARD)).state is EngageState.ENGAGED and m.step(tm(OFFBOARD)).event is None
    out = m.step(tm(POSCTL))                                      # the pilot's switch: released on this snapshot
    assert (out.state, out.event, m.releases) == (EngageState.STANDBY, "released", 1) and "POSCTL" in out.reason
    assert m.step(tm(POSCTL)).state is EngageState.STANDBY
    assert m.step(tm(OFFBOARD)).event == "engaged" and m.engages == 2    # and engages again


def test_a_restart_into_a_companion_mode_flight_sends_nothing_until_the_pilot_engages_again():
    m = EngageMonitor("OFFBOARD")
    for _ in range(3):
        step = m.step(tm(OFFBOARD))          # the daemon restarted while the vehicle was still in OFFBOARD
        assert step.state is EngageState.SILENT and not step.may_stream and step.event is None
    assert m.step(tm(POSCTL)).state is EngageState.STANDBY     # the autopilot's failsafe (or the pilot) took it
    assert m.step(tm(OFFBOARD)).event == "engaged"


@pytest.mark.parametrize("snapshot, why", [
    (tm(OFFBOARD, armed=False), "disarmed"),
    (tm(OFFBOARD, landed=LandedState.ON_GROUND), "on the ground"),
    (None, "no telemetry"),
])
def test_an_engaged_daemon_releases_on_disarm_landing_or_lost_telemetry(snapshot, why):
    m = EngageMonitor("OFFBOARD")
    m.step(tm(HOLD))
    assert m.step(tm(OFFBOARD)).state is EngageState.ENGAGED
    out = m.step(snapshot)
    assert out.event == "released" and why in out.reason and not out.may_stream


def test_no_engage_without_a_position_or_a_landed_state():
    m = EngageMonitor("OFFBOARD")
    m.step(tm(POSCTL))
    assert m.step(tm(OFFBOARD, pos_t_s=math.nan)).state is EngageState.SILENT
    m.step(tm(POSCTL))
    assert m.step(tm(OFFBOARD, landed=LandedState.UNDEFINED)).state is EngageState.SILENT
