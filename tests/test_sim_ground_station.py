"""The sim autopilot's ground-station side over real UDP: the second link (PX4 SITL's 18570 -> 14550), the mission
protocol, MAV_CMD_DO_REPOSITION, the pilot's sticks (MANUAL_CONTROL) and PX4's forwarding between the links."""

import math
import socket

import pytest
from test_autopilot import ACCEPTED, ARM, UNSUPPORTED, Link, run

from mavrl_deploy.clock import ManualClock
from mavrl_deploy.config import load_sim_config
from sim_bridge.px4.autopilot import SimAutopilot
from sim_bridge.px4.messages import HOME_LAT_DEG, HOME_LON_DEG, lat_lon
from sim_bridge.px4.mission import UPLOAD_RETRY_S, UPLOAD_TIMEOUT_S, MissionServer
from sim_bridge.px4.modes import MODE_LOITER, MODE_OFFBOARD, MODE_POSCTL, px4_custom_mode

mav = Link.__init__.__globals__["mavutil"].mavlink
REPOSITION = mav.MAV_CMD_DO_REPOSITION
GLOBAL_REL = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


@pytest.fixture(scope="module")
def cfg():
    return load_sim_config()


@pytest.fixture()
def gcs():
    lk = Link(sysid=255, compid=190, gcs=True)
    lk.keep_all = True
    yield lk
    lk.close()


def make_gcs_ap(cfg, gcs: Link, onboard: Link | None = None) -> SimAutopilot:
    ap = SimAutopilot(cfg, clock=ManualClock(), listen=("127.0.0.1", 0),
                      send_to=("127.0.0.1", onboard.port) if onboard is not None else None,
                      gcs_listen=("127.0.0.1", 0), gcs_send_to=("127.0.0.1", gcs.port))
    ap.step(0.05)
    gcs.drain(ap.time_s)
    gcs.heartbeat()
    if onboard is not None:
        onboard.drain(ap.time_s)
        onboard.heartbeat()
    ap.step(0.05)
    return ap


def fly(ap: SimAutopilot, link: Link, seconds: float, throttle: int | None = None, dt: float = 0.02) -> None:
    """Lockstep for `seconds`, the pilot's sticks centred but for `throttle` (per mille, 500 = centre) if given."""
    for _ in range(int(round(seconds / dt))):
        link.drain(ap.time_s)
        if throttle is not None:
            link.conn.mav.manual_control_send(1, 0, 0, throttle, 0, 0)
        ap.step(dt)
    link.drain(ap.time_s)


def waypoint(seq: int, east_m: float, north_m: float, up_m: float, mission_type: int = 0, frame: int = GLOBAL_REL):
    lat, lon = lat_lon((east_m, north_m, 0.0))
    return mav.MAVLink_mission_item_int_message(1, 1, seq, frame, mav.MAV_CMD_NAV_WAYPOINT, int(seq == 0), 1,
                                                0.0, 1.0, 0.0, math.nan, lat, lon, up_m, mission_type)


class Sender:
    """Stand-in for the message's sender fields, for MissionServer alone."""

    def __init__(self, msg, sysid: int = 255, compid: int = 190):
        self._msg, self._ids = msg, (sysid, compid)

    def __getattr__(self, name):
        return getattr(self._msg, name)

    def get_srcSystem(self):  # noqa: N802 - pymavlink's name
        return self._ids[0]

    def get_srcComponent(self):  # noqa: N802
        return self._ids[1]

    def get_type(self):
        return self._msg.get_type()


def test_mission_server_upload_download_clear_current_and_refusals():
    ms, peer = MissionServer(), object()
    out = ms.on_count(Sender(mav.MAVLink_mission_count_message(1, 1, 3, 0)), peer, 0.0)
    assert [(m.get_type(), m.seq) for m in out] == [("MISSION_REQUEST_INT", 0)]
    for seq in range(3):
        out = ms.on_item(Sender(waypoint(seq, 10.0 * seq, 5.0, 3.0)), peer, 0.1 * seq)
    assert out[0].get_type() == "MISSION_ACK" and out[0].type == mav.MAV_MISSION_ACCEPTED
    assert len(ms.items) == 3 and ms.items[2].z == 3.0 and ms.current == 0
    count = ms.on_request_list(Sender(mav.MAVLink_mission_request_list_message(1, 1, 0)))[0]
    assert count.count == 3 and count.target_system == 255 and count.target_component == 190
    item = ms.on_request(Sender(mav.MAVLink_mission_request_int_message(1, 1, 1, 0)))[0]
    assert (item.get_type(), item.seq, item.x, item.y) == ("MISSION_ITEM_INT", 1, *lat_lon((10.0, 5.0, 0.0)))
    past = ms.on_request(Sender(mav.MAVLink_mission_request_int_message(1, 1, 3, 0)))[0]
    assert past.get_type() == "MISSION_ACK" and past.type == mav.MAV_MISSION_INVALID_SEQUENCE
    assert ms.set_current(2) and ms.mission_current().seq == 2 and not ms.set_current(3) and ms.current == 2
    # A local frame, a latitude off the globe, a fence plan: refused, the stored mission stays.
    for bad, result in ((waypoint(0, 0, 0, 3.0, frame=mav.MAV_FRAME_LOCAL_NED), mav.MAV_MISSION_UNSUPPORTED_FRAME),
                        (mav.MAVLink_mission_item_int_message(1, 1, 0, GLOBAL_REL, 16, 0, 1, 0, 0, 0, 0, 95 * 10**7, 0,
                                                              3.0, 0), mav.MAV_MISSION_INVALID_PARAM5_X),
                        (waypoint(0, 0, 0, math.inf), mav.MAV_MISSION_INVALID_PARAM7)):
        ms.on_count(Sender(mav.MAVLink_mission_count_message(1, 1, 1, 0)), peer, 1.0)
        assert ms.on_item(Sender(bad), peer, 1.0)[0].type == result
    fence = ms.on_count(Sender(mav.MAVLink_mission_count_message(1, 1, 2, mav.MAV_MISSION_TYPE_FENCE)), peer, 1.0)
    assert fence[0].type == mav.MAV_MISSION_UNSUPPORTED
    assert len(ms.items) == 3 and ms.rejected == 4
    # An item from someone else during an upload is an error for them and leaves the upload alone.
    ms.on_count(Sender(mav.MAVLink_mission_count_message(1, 1, 1, 0)), peer, 2.0)
    assert ms.on_item(Sender(waypoint(0, 1, 1, 2.0), sysid=7), object(), 2.0)[0].type == mav.MAV_MISSION_ERROR
    # A stalled upload is asked again, then abandoned.
    assert ms.tick(2.0 + UPLOAD_RETRY_S / 2) == []
    again = ms.tick(2.0 + UPLOAD_RETRY_S)
    assert again[0][0] is peer and again[0][1].get_type() == "MISSION_REQUEST_INT" and again[0][1].seq == 0
    gave_up = ms.tick(2.0 + UPLOAD_TIMEOUT_S + 1.0)
    assert gave_up[0][1].type == mav.MAV_MISSION_OPERATION_CANCELLED and ms.tick(10.0) == [] and len(ms.items) == 3
    clear = ms.on_clear_all(Sender(mav.MAVLink_mission_clear_all_message(1, 1, 0)))[0]
    assert clear.type == mav.MAV_MISSION_ACCEPTED and ms.items == () and ms.mission_current().total == 0xFFFF


def test_ground_station_link_speaks_the_mission_protocol_over_udp(cfg, gcs):
    ap = make_gcs_ap(cfg, gcs)
    try:
        assert ap.gcs_listen_addr is not None
        gcs.connect(ap.gcs_listen_addr)
        run(ap, gcs, 0.2)
        assert gcs.counts["HEARTBEAT"] >= 1 and "MISSION_CURRENT" in gcs.last
        items = [waypoint(0, 0.0, 10.0, 3.0), waypoint(1, 10.0, 10.0, 4.0), waypoint(2, 10.0, 0.0, 5.0)]
        gcs.conn.mav.mission_count_send(1, 1, 3, 0)
        for _ in range(40):
            run(ap, gcs, 0.02)
            req = gcs.last.pop("MISSION_REQUEST_INT", None)
            if req is not None:
                gcs.conn.mav.send(items[req.seq])
            if "MISSION_ACK" in gcs.last:
                break
        assert gcs.last["MISSION_ACK"].type == mav.MAV_MISSION_ACCEPTED
        assert [(it.x, it.y, it.z) for it in ap.mission.items] == [(m.x, m.y, m.z) for m in items]
        gcs.conn.mav.mission_request_list_send(1, 1, 0)
        run(ap, gcs, 0.1)
        assert gcs.last["MISSION_COUNT"].count == 3
        gcs.conn.mav.mission_request_int_send(1, 1, 2, 0)
        run(ap, gcs, 0.1)
        assert gcs.last["MISSION_ITEM_INT"].seq == 2 and gcs.last["MISSION_ITEM_INT"].z == 5.0
        gcs.conn.mav.command_long_send(1, 1, mav.MAV_CMD_DO_SET_MISSION_CURRENT, 0, 1, 0, 0, 0, 0, 0, 0)
        run(ap, gcs, 0.1)
        assert (mav.MAV_CMD_DO_SET_MISSION_CURRENT, ACCEPTED, 255, 190) in gcs.acks
        assert gcs.last["MISSION_CURRENT"].seq == 1 and gcs.last["MISSION_CURRENT"].total == 3
        gcs.conn.mav.mission_clear_all_send(1, 1, 0)
        run(ap, gcs, 0.1)
        assert gcs.last["MISSION_ACK"].type == mav.MAV_MISSION_ACCEPTED and ap.mission.items == ()
    finally:
        ap.close()


def test_pilot_takes_off_in_position_mode_and_repositions_from_the_ground_station(cfg, gcs):
    ap = make_gcs_ap(cfg, gcs)
    try:
        gcs.connect(ap.gcs_listen_addr)

        gcs.set_mode(MODE_POSCTL)
        run(ap, gcs, 0.2)
        gcs.command(ARM, 1)
        fly(ap, gcs, 0.5, throttle=500)
        assert ap.armed and ap.state.pos_enu_m[2] < 0.05          # centred throttle on the ground: no take-off
        fly(ap, gcs, 2.5, throttle=850)                      # throttle up: climb
        climbed = float(ap.state.pos_enu_m[2])
        assert climbed > 1.5 and ap.mode == MODE_POSCTL
        fly(ap, gcs, 3.0, throttle=500)                      # centred: brake and hold
        assert abs(ap.state.pos_enu_m[2] - climbed) < 1.0 and abs(ap.state.vel_enu_m_s[2]) < 0.2
        lat, lon = lat_lon((6.0, -4.0, 0.0))
        gcs.conn.mav.command_int_send(1, 1, GLOBAL_REL, REPOSITION, 0, 0, -1, 0, 0, math.nan, lat, lon, 3.0)
        fly(ap, gcs, 0.1, throttle=500)
        assert (REPOSITION, UNSUPPORTED, 255, 190) in gcs.acks and ap.mode == MODE_POSCTL   # no change-mode flag
        gcs.conn.mav.command_int_send(1, 1, GLOBAL_REL, REPOSITION, 0, 0, -1, 1, 0, math.nan, lat, lon, 3.0)
        reached = run(ap, gcs, 15.0, until=lambda: math.dist(ap.state.pos_enu_m, (6.0, -4.0, 3.0)) < 0.3)
        assert (REPOSITION, ACCEPTED, 255, 190) in gcs.acks and ap.mode == MODE_LOITER and reached
        assert [(link, cmd) for _, link, _, _, cmd, _ in ap.command_log] == [
            ("gcs", mav.MAV_CMD_DO_SET_MODE), ("gcs", ARM), ("gcs", REPOSITION), ("gcs", REPOSITION)]
    finally:
        ap.close()


def test_messages_for_the_companion_are_forwarded_between_the_links(cfg, gcs):
    companion = Link(sysid=1, compid=191, gcs=False)
    companion.keep_all = True
    ap = make_gcs_ap(cfg, gcs, onboard=companion)
    try:
        gcs.connect(ap.gcs_listen_addr)
        companion.connect(ap.listen_addr)
        run(ap, gcs, 0.2, others=(companion,))
        lat, lon = lat_lon((3.0, 4.0, 0.0))
        gcs.conn.mav.command_int_send(1, 191, GLOBAL_REL, REPOSITION, 0, 0, -1, 0, 0, math.nan, lat, lon, 2.0)
        companion.conn.mav.statustext_send(mav.MAV_SEVERITY_INFO, b"mavrl: engaged")
        run(ap, gcs, 0.2, others=(companion,))
        got = [m for _, m in companion.msgs if m.get_type() == "COMMAND_INT"]
        assert len(got) == 1 and got[0].get_srcSystem() == 255 and (got[0].x, got[0].y, got[0].z) == (lat, lon, 2.0)
        assert ap.mode == MODE_LOITER and not ap.command_log     # not the autopilot's: it neither acts nor answers
        assert not any(a[0] == REPOSITION for a in gcs.acks)
        texts = [m for _, m in gcs.msgs if m.get_type() == "STATUSTEXT" and m.get_srcComponent() == 191]
        assert len(texts) == 1 and texts[0].text.rstrip("\x00") == "mavrl: engaged"
        # The companion's answer goes back; heartbeats and the companion's setpoints stay on their link.
        companion.conn.mav.command_ack_send(REPOSITION, ACCEPTED, 0, 0, 255, 190)
        companion.rates((0, 0, 0), 0.0)
        run(ap, gcs, 0.2, others=(companion,))
        assert (REPOSITION, ACCEPTED, 255, 190) in gcs.acks
        assert not [m for _, m in gcs.msgs if m.get_srcComponent() == 191 and m.get_type() in
                    ("HEARTBEAT", "SET_ATTITUDE_TARGET")]
        assert ap.offboard_signal_ok() and ap.mode != MODE_OFFBOARD and px4_custom_mode(*MODE_LOITER) > 0
    finally:
        ap.close()
        companion.close()


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_mavsdk_uploads_downloads_sets_current_and_clears_a_mission_over_the_ground_station_link(cfg):
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.mission.mission import Mission, MissionItem, MissionPlan, MissionResult

    port = free_udp_port()
    ap = SimAutopilot(cfg, listen=("127.0.0.1", 0), send_to=None, gcs_listen=("127.0.0.1", 0),
                      gcs_send_to=("127.0.0.1", port))
    ap.start()
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    try:
        sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = sdk.first_autopilot(10.0)
        assert system is not None, "MAVSDK found no autopilot on the ground-station link"
        mission = Mission(system)
        wps = [(HOME_LAT_DEG + 1e-4 * i, HOME_LON_DEG + 5e-5 * i, 3.0 + i) for i in range(3)]
        plan = MissionPlan([MissionItem(latitude_deg=lat, longitude_deg=lon, relative_altitude_m=alt, speed_m_s=2.0,
                                        is_fly_through=True) for lat, lon, alt in wps])
        assert mission.upload_mission(plan) == MissionResult.SUCCESS
        nav = [it for it in ap.mission.items if it.command == mav.MAV_CMD_NAV_WAYPOINT]
        assert [(it.x, it.y, it.z) for it in nav] == [(round(lat * 1e7), round(lon * 1e7), alt) for lat, lon, alt in wps]
        back = mission.download_mission()
        assert [(round(i.latitude_deg, 7), round(i.longitude_deg, 7), i.relative_altitude_m) for i in back.mission_items] \
            == [(round(lat, 7), round(lon, 7), alt) for lat, lon, alt in wps]
        assert mission.set_current_mission_item(2) == MissionResult.SUCCESS
        assert ap.mission.items[ap.mission.current] == nav[2]
        assert mission.clear_mission() == MissionResult.SUCCESS and ap.mission.items == ()
        assert ap.handler_errors == 0
    finally:
        sdk.destroy()
        ap.close()
