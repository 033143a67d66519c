"""The daemon's goals from the ground station: the autopilot's mission read back with the mission protocol and
MAV_CMD_DO_REPOSITION, pure and over real UDP against the sim autopilot, with a mission uploaded by MAVSDK."""

import math
import socket
import time
from dataclasses import replace

import pytest
from pymavlink.dialects.v20 import common as mav

from mavrl_deploy.clock import MonotonicClock
from mavrl_deploy.config import load_sim_config
from mavrl_deploy.mavlink.link import MavlinkLink
from mavrl_deploy.mavlink.mission import (
    RETRIES,
    RETRY_S,
    HomeGlobal,
    MissionDownload,
    MissionError,
    goal_from_reposition,
    waypoints_from_items,
)
from sim_bridge.px4.autopilot import SimAutopilot
from sim_bridge.px4.messages import HOME_ALT_AMSL_M, HOME_LAT_DEG, HOME_LON_DEG, lat_lon

HOME = HomeGlobal(int(round(HOME_LAT_DEG * 1e7)), int(round(HOME_LON_DEG * 1e7)), HOME_ALT_AMSL_M, (2.0, -1.0, 0.5))
REL, AMSL = mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_FRAME_GLOBAL_INT


def item(seq, x, y, z, frame=REL, command=mav.MAV_CMD_NAV_WAYPOINT):
    return mav.MAVLink_mission_item_int_message(1, 191, seq, frame, command, 0, 1, 0, 0, 0, math.nan, x, y, z, 0)


def near(a, b, tol=0.02):
    return all(abs(p - q) < tol for p, q in zip(a, b, strict=True))


def test_waypoints_in_global_and_local_frames_honour_altitude_and_skip_what_has_no_position():
    lat, lon = lat_lon((10.0, 20.0, 0.0))       # 10 m east, 20 m north of the sim's home
    items = [item(0, 0, 0, 0, frame=mav.MAV_FRAME_MISSION, command=mav.MAV_CMD_DO_CHANGE_SPEED),
             item(1, lat, lon, 3.0), item(2, lat, lon, HOME_ALT_AMSL_M + 4.0, frame=AMSL),
             item(3, 50_000, 30_000, -2.5, frame=mav.MAV_FRAME_LOCAL_NED),
             item(4, 0, 0, 0, frame=mav.MAV_FRAME_MISSION, command=mav.MAV_CMD_NAV_RETURN_TO_LAUNCH)]
    plan = waypoints_from_items(items, HOME)
    assert [w.seq for w in plan.waypoints] == [1, 2, 3]
    assert near(plan.waypoints[0].pos_enu_m, (12.0, 19.0, 3.5)) and near(plan.waypoints[1].pos_enu_m, (12.0, 19.0, 4.5))
    assert near(plan.waypoints[2].pos_enu_m, (3.0, 5.0, 2.5), 1e-9)       # LOCAL_NED: x north, y east * 1e4, z down
    assert plan.skipped == ((0, mav.MAV_CMD_DO_CHANGE_SPEED), (4, mav.MAV_CMD_NAV_RETURN_TO_LAUNCH))


@pytest.mark.parametrize("bad, needle", [
    (item(0, 91 * 10**7, 0, 3.0), "latitude"),
    (item(0, HOME.lat_e7, 181 * 10**7, 3.0), "longitude"),
    (item(0, HOME.lat_e7, HOME.lon_e7, math.nan), "altitude"),
    (item(0, HOME.lat_e7 + 10**6, HOME.lon_e7, 3.0), "from home"),           # 11 km north
    (item(0, HOME.lat_e7, HOME.lon_e7, 3.0, frame=mav.MAV_FRAME_BODY_FRD), "frame"),
])
def test_a_mission_item_that_cannot_be_flown_is_refused_by_name(bad, needle):
    with pytest.raises(MissionError, match=needle) as err:
        waypoints_from_items([bad], HOME)
    assert "mission item 0 (MAV_CMD_NAV_WAYPOINT)" in str(err.value)


def test_reposition_goal_from_command_int_and_long_keeps_altitude_when_none_given():
    lat, lon = lat_lon((-5.0, 8.0, 0.0))
    cmd = mav.MAVLink_command_int_message(1, 191, REL, mav.MAV_CMD_DO_REPOSITION, 0, 0, -1, 1, 0, math.nan,
                                          lat, lon, 6.0)
    assert near(goal_from_reposition(cmd, HOME, (0.0, 0.0, 9.0)), (-3.0, 7.0, 6.5))
    long = mav.MAVLink_command_long_message(1, 191, mav.MAV_CMD_DO_REPOSITION, 0, -1, 1, 0, math.nan,
                                            lat * 1e-7, lon * 1e-7, math.nan)
    assert near(goal_from_reposition(long, HOME, (0.0, 0.0, 9.0)), (-3.0, 7.0, 9.0))
    unset = mav.MAVLink_command_int_message(1, 191, REL, mav.MAV_CMD_DO_REPOSITION, 0, 0, -1, 1, 0, math.nan,
                                            2**31 - 1, 2**31 - 1, 6.0)
    with pytest.raises(MissionError, match="no latitude"):
        goal_from_reposition(unset, HOME, (0.0, 0.0, 9.0))


def test_download_state_machine_requests_each_item_resends_and_gives_up():
    dl = MissionDownload(1, 1)
    assert dl.start(0.0)[0].get_type() == "MISSION_REQUEST_LIST"
    assert dl.tick(RETRY_S / 2) == [] and dl.tick(RETRY_S)[0].get_type() == "MISSION_REQUEST_LIST"
    req = dl.on_message(mav.MAVLink_mission_count_message(191, 1, 2, 0), 1.0)[0]
    assert (req.get_type(), req.seq, req.target_system, req.target_component) == ("MISSION_REQUEST_INT", 0, 1, 1)
    assert dl.on_message(item(1, 0, 0, 1.0), 1.0) == []                   # out of order: ignored
    assert dl.on_message(item(0, 0, 0, 1.0), 1.0)[0].seq == 1
    ack = dl.on_message(item(1, 0, 0, 2.0), 1.0)[0]
    assert ack.get_type() == "MISSION_ACK" and ack.type == mav.MAV_MISSION_ACCEPTED and dl.done and len(dl.items) == 2
    silent = MissionDownload(1, 1)
    silent.start(0.0)
    t = 0.0
    for _ in range(RETRIES + 2):
        t += RETRY_S
        silent.tick(t)
    assert "did not answer MISSION_REQUEST_LIST" in silent.error and not silent.active
    refused = MissionDownload(1, 1)
    refused.start(0.0)
    refused.on_message(mav.MAVLink_mission_ack_message(191, 1, mav.MAV_MISSION_DENIED, 0), 0.1)
    assert "MAV_MISSION_DENIED" in refused.error


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_daemon_reads_a_mavsdk_mission_takes_a_forwarded_reposition_and_its_statustext_reaches_the_gcs():
    from mavsdk import ComponentType, Configuration, Mavsdk
    from mavsdk.plugins.mission.mission import Mission, MissionItem, MissionPlan, MissionResult
    from pymavlink import mavutil

    cfg = load_sim_config()
    gcs_port, daemon_port = free_udp_port(), free_udp_port()
    ap = SimAutopilot(cfg, listen=("127.0.0.1", 0), send_to=("127.0.0.1", daemon_port), gcs_listen=("127.0.0.1", 0),
                      gcs_send_to=("127.0.0.1", gcs_port))
    ap.start()
    sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    link = MavlinkLink(replace(cfg.mavlink, url=f"udpin:127.0.0.1:{daemon_port}"), MonotonicClock())
    try:
        sdk.add_any_connection(f"udpin://127.0.0.1:{gcs_port}")
        system = sdk.first_autopilot(10.0)
        assert system is not None
        enu = [(0.0, 15.0, 3.0), (12.0, 15.0, 4.0), (12.0, 0.0, 2.5)]
        plan = []
        for e, n, u in enu:
            lat, lon = lat_lon((e, n, 0.0))
            plan.append(MissionItem(latitude_deg=lat * 1e-7, longitude_deg=lon * 1e-7, relative_altitude_m=u,
                                    speed_m_s=3.0, is_fly_through=True))
        assert Mission(system).upload_mission(MissionPlan(plan)) == MissionResult.SUCCESS
        link.wait_heartbeat(5.0)
        link.request_telemetry_streams()
        deadline = time.monotonic() + 5.0
        while link.home_global is None and time.monotonic() < deadline:
            link.poll()
            time.sleep(0.01)
        assert link.home_global is not None
        mission = waypoints_from_items(link.read_mission(), link.home_global)
        home_enu = ap.home_enu_m
        assert [w.seq for w in mission.waypoints] == [0, 2, 4] and len(mission.skipped) == 3   # + DO_CHANGE_SPEED
        for w, (e, n, u) in zip(mission.waypoints, enu, strict=True):
            assert near(w.pos_enu_m, (e, n, u + home_enu[2]), 0.05)
        # A ground station's "go to" addressed to the companion reaches it through the autopilot's forwarding.
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{ap.gcs_listen_addr[1]}", source_system=255,
                                         source_component=190, dialect="common")
        gcs.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        lat, lon = lat_lon((-4.0, 6.0, 0.0))
        gcs.mav.command_int_send(1, 191, REL, mav.MAV_CMD_DO_REPOSITION, 0, 0, -1, 1, 0, math.nan, lat, lon, 5.0)
        got, deadline = [], time.monotonic() + 5.0
        while not got and time.monotonic() < deadline:
            link.poll()
            got = link.take_commands()
            time.sleep(0.01)
        assert len(got) == 1 and got[0].command == mav.MAV_CMD_DO_REPOSITION and got[0].get_srcSystem() == 255
        assert near(goal_from_reposition(got[0], link.home_global, (0, 0, 0)), (-4.0, 6.0, 5.0 + home_enu[2]), 0.05)
        link.ack_command(got[0], mav.MAV_RESULT_ACCEPTED)
        link.send_statustext(mav.MAV_SEVERITY_INFO, "mavrl: flying to the goal " + "x" * 60)
        heard = {"COMMAND_ACK": None, "STATUSTEXT": []}
        deadline = time.monotonic() + 5.0
        while (heard["COMMAND_ACK"] is None or len(heard["STATUSTEXT"]) < 2) and time.monotonic() < deadline:
            link.poll()
            m = gcs.recv_match(type=["COMMAND_ACK", "STATUSTEXT"], blocking=True, timeout=0.05)
            if m is not None and m.get_srcComponent() == 191:
                if m.get_type() == "COMMAND_ACK":
                    heard["COMMAND_ACK"] = m
                else:
                    heard["STATUSTEXT"].append(m)
        ack = heard["COMMAND_ACK"]
        assert ack is not None and ack.result == mav.MAV_RESULT_ACCEPTED and ack.target_system == 255
        texts = heard["STATUSTEXT"]
        assert len(texts) == 2 and texts[0].id == texts[1].id != 0 and [t.chunk_seq for t in texts] == [0, 1]
        assert (texts[0].text + texts[1].text.rstrip("\x00")).startswith("mavrl: flying to the goal xxx")
        gcs.close()
    finally:
        link.close()
        sdk.destroy()
        ap.close()
