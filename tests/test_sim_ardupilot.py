"""The simulated ArduCopter over real UDP, driven by a pymavlink client in lockstep: each ArduCopter behaviour the
daemon relies on, pinned at the wire (docs/ardupilot.md)."""

import math
import os
import socket

import pytest

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from mavrl_deploy.clock import ManualClock  # noqa: E402
from mavrl_deploy.config import load_sim_config  # noqa: E402
from sim_bridge.ardupilot import modes  # noqa: E402
from sim_bridge.ardupilot.autopilot import SimArduCopter  # noqa: E402

ACCEPTED, DENIED, FAILED = 0, 2, 4
ATT_MASK = 7      # attitude + thrust (body rates ignored)


class Client:
    """A companion on an ephemeral UDP port (system 1, component 191), stepping the sim it talks to."""

    def __init__(self, gcs_sysid: int = 1) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(None, srcSystem=gcs_sysid, srcComponent=191)
        self.ap = SimArduCopter(load_sim_config(), None, clock=ManualClock(0.0), listen=("127.0.0.1", 0),
                                send_to=self.sock.getsockname())
        self.msgs: list = []

    def close(self) -> None:
        self.ap.close()
        self.sock.close()

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.ap.listen_addr)

    def step(self, dt_s: float) -> list:
        self.ap.step(dt_s)
        got = []
        while True:
            try:
                data, _ = self.sock.recvfrom(65535)
            except BlockingIOError:
                break
            got += self.mav.parse_buffer(data) or []
        self.msgs += got
        return got

    def command(self, cmd: int, *p: float) -> int:
        p = tuple(p) + (0.0,) * (7 - len(p))
        self.send(mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *p))
        acks = [m for m in self.step(0.05) if m.get_type() == "COMMAND_ACK" and m.command == cmd]
        assert acks, f"no COMMAND_ACK for {cmd}"
        return acks[-1].result

    def guided_armed(self, mode: int = modes.GUIDED) -> None:
        assert self.command(mavlink.MAV_CMD_DO_SET_MODE, 1, mode) == ACCEPTED
        assert self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED

    def attitude(self, thrust: float, q=(1.0, 0.0, 0.0, 0.0), mask: int = ATT_MASK) -> None:
        self.send(mavlink.MAVLink_set_attitude_target_message(0, 1, 1, mask, list(q), 0, 0, 0, thrust))

    def position_up(self, up_m: float) -> None:
        self.send(mavlink.MAVLink_set_position_target_local_ned_message(
            0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0x0DF8, 0, 0, -up_m, 0, 0, 0, 0, 0, 0, 0, 0))

    @property
    def up_m(self) -> float:
        return float(self.ap.state.pos_enu_m[2])


@pytest.fixture
def client():
    c = Client()
    yield c
    c.close()


def test_heartbeat_only_until_streams_are_requested(client):
    got = client.step(3.0)
    assert {m.get_type() for m in got} == {"HEARTBEAT"}
    hb = got[-1]
    assert (hb.type, hb.autopilot, hb.custom_mode) == (mavlink.MAV_TYPE_QUADROTOR, 3, modes.STABILIZE)
    assert hb.system_status == modes.STATE_STANDBY
    # REQUEST_DATA_STREAM POSITION: GLOBAL_POSITION_INT + LOCAL_POSITION_NED; SET_MESSAGE_INTERVAL for the rest.
    client.send(mavlink.MAVLink_request_data_stream_message(1, 1, mavlink.MAV_DATA_STREAM_POSITION, 10, 1))
    assert client.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                          2e5) == ACCEPTED
    types = [m.get_type() for m in client.step(1.0)]
    assert types.count("LOCAL_POSITION_NED") >= 9 and types.count("EXTENDED_SYS_STATE") >= 4
    assert "ATTITUDE" not in types and "ODOMETRY" not in types and "ATTITUDE_QUATERNION" not in types


def test_position_targets_ignored_while_landed_then_disarm_delay(client):
    client.guided_armed()
    for _ in range(50):
        client.position_up(2.5)
        client.step(0.2)
        if not client.ap.armed:
            break
    assert client.up_m < 0.01 and client.ap.targets_ignored_landed > 0
    assert not client.ap.armed and client.ap.disarm_reasons == ["DISARMDELAY"]
    assert 9.5 <= client.ap.time_s <= 11.0


def test_nav_takeoff_lifts_off_and_reports_takeoff(client):
    client.send(mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                     mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 1e5, 0, 0, 0, 0, 0))
    client.guided_armed()
    assert client.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.5) == ACCEPTED
    states = []
    for _ in range(80):
        states += [m.landed_state for m in client.step(0.1) if m.get_type() == "EXTENDED_SYS_STATE"]
    assert abs(client.up_m - 2.5) < 0.2 and client.ap.armed
    assert mavlink.MAV_LANDED_STATE_TAKEOFF in states and states[-1] == mavlink.MAV_LANDED_STATE_IN_AIR


def test_nav_takeoff_refused_disarmed_and_cancelled_by_an_early_target(client):
    assert client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, modes.GUIDED) == ACCEPTED
    assert client.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.5) == FAILED
    assert client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == ACCEPTED
    assert client.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.5) == ACCEPTED
    client.step(0.3)
    for _ in range(40):      # a position target 0.35 s after the take-off: the take-off is cancelled
        client.position_up(2.5)
        client.step(0.1)
    assert client.up_m < 0.01


def test_guided_nogps_takes_off_on_a_climb_rate_and_ignores_position(client):
    client.guided_armed(modes.GUIDED_NOGPS)
    assert client.command(mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 2.5) == ACCEPTED
    for _ in range(20):
        client.position_up(2.5)
        client.attitude(0.5)        # 0.5 = hold: stays on the ground
        client.step(0.1)
    assert client.up_m < 0.01
    for _ in range(20):
        client.attitude(0.7)        # climb at 0.2 * 2 * 2.5 = 1.0 m/s
        client.step(0.1)
    assert client.up_m > 0.5 and client.ap.state.vel_enu_m_s[2] == pytest.approx(1.0, abs=0.2)


def test_climb_rate_half_holds_altitude_and_guid_timeout_levels(client):
    client.guided_armed(modes.GUIDED_NOGPS)
    while client.up_m < 2.0:
        client.attitude(0.8)
        client.step(0.1)
    for _ in range(30):
        client.attitude(0.5)
        client.step(0.1)
    z_hold = client.up_m
    for _ in range(20):
        client.attitude(0.5)
        client.step(0.1)
    assert abs(client.up_m - z_hold) < 0.1
    # A 20 deg roll target, then silence: after GUID_TIMEOUT (3 s) level, climb rate zero, still GUIDED_NOGPS.
    half = math.radians(20.0) / 2.0
    for _ in range(10):
        client.attitude(0.5, q=(math.cos(half), math.sin(half), 0.0, 0.0))
        client.step(0.1)
    client.step(5.0)
    st = client.ap.state
    w, x, y, _ = st.q_enu_flu
    assert math.degrees(math.acos(1 - 2 * (x * x + y * y))) < 2.0
    assert abs(st.vel_enu_m_s[2]) < 0.1 and client.ap.mode == modes.GUIDED_NOGPS and client.ap.armed


def test_lean_past_angle_max_is_counted(client):
    client.guided_armed(modes.GUIDED_NOGPS)
    half = math.radians(35.0) / 2.0
    client.attitude(0.5, q=(math.cos(half), 0.0, math.sin(half), 0.0))
    client.step(0.1)
    assert client.ap.lean_over_limit == 1


def test_land_disarms_at_touchdown_and_arming_refused_in_land(client):
    client.guided_armed(modes.GUIDED_NOGPS)
    while client.up_m < 1.5:
        client.attitude(0.9)
        client.step(0.1)
    assert client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0) == FAILED     # flying
    assert client.command(mavlink.MAV_CMD_DO_SET_MODE, 1, modes.LAND) == ACCEPTED
    client.step(8.0)
    assert not client.ap.armed and client.ap.disarm_reasons == ["LANDED"] and client.up_m < 0.05
    assert client.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == FAILED
    texts = [m.text for m in client.msgs if m.get_type() == "STATUSTEXT"]
    assert "Arm: LAND mode not armable" in texts and "Arming motors" in texts and "Disarming motors" in texts
    assert client.command(mavlink.MAV_CMD_DO_SET_MODE, 0, modes.GUIDED) == DENIED   # no custom-mode bit


def test_thrust_as_thrust_with_guid_options(client):
    client.send(mavlink.MAVLink_param_set_message(1, 1, b"GUID_OPTIONS", 8, mavlink.MAV_PARAM_TYPE_INT16))
    got = client.step(0.05)
    assert [m.param_value for m in got if m.get_type() == "PARAM_VALUE"] == [8.0]
    client.guided_armed(modes.GUIDED_NOGPS)
    for _ in range(20):
        client.attitude(0.9)        # as thrust: far above hover, climbs hard
        client.step(0.1)
    assert client.ap.state.vel_enu_m_s[2] > 2.0
