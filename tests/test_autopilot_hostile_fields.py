"""One well-formed MAVLink message with a NaN, infinite or huge field, sent over real UDP to `mavrl sim`'s autopilot:
it answers as PX4 does (DENIED for a command, PARAM_VALUE with the unchanged value for a PARAM_SET, an ignored
offboard setpoint) and keeps serving. Before, each of these killed the autopilot's thread (int(nan) in
DO_SET_MODE, SET_MESSAGE_INTERVAL, REQUEST_MESSAGE; round(nan) in PARAM_SET; "Quadrotor.step: thrust nan" from an
infinite offboard setpoint), and a NaN heartbeat interval silenced the heartbeat for good."""

from __future__ import annotations

import math
import os
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from mavrl_deploy.clock import ManualClock  # noqa: E402
from mavrl_deploy.config import load_sim_config  # noqa: E402
from mavrl_deploy.mavlink.wire import mavlink  # noqa: E402
from sim_bridge.px4.autopilot import SimAutopilot  # noqa: E402
from sim_bridge.px4.modes import MODE_LOITER, MODE_OFFBOARD  # noqa: E402

pytestmark = pytest.mark.integration
HB = mavlink.MAVLINK_MSG_ID_HEARTBEAT
NAN, INF = math.nan, math.inf

COMMANDS = [  # (command, params 1..7)
    (mavlink.MAV_CMD_DO_SET_MODE, (NAN, 6, 0, 0, 0, 0, 0)),
    (mavlink.MAV_CMD_DO_SET_MODE, (1, INF, 0, 0, 0, 0, 0)),
    (mavlink.MAV_CMD_DO_SET_MODE, (1, 6, -INF, 0, 0, 0, 0)),
    (mavlink.MAV_CMD_DO_SET_MODE, (1, 3e38, 0, 0, 0, 0, 0)),
    (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (HB, NAN, 0, 0, 0, 0, 0)),
    (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (NAN, 1000, 0, 0, 0, 0, 0)),
    (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (HB, INF, 0, 0, 0, 0, 0)),
    (mavlink.MAV_CMD_REQUEST_MESSAGE, (NAN, 0, 0, 0, 0, 0, 0)),
    (mavlink.MAV_CMD_REQUEST_MESSAGE, (-INF, 0, 0, 0, 0, 0, 0)),
    (mavlink.MAV_CMD_REQUEST_MESSAGE, (1e30, 0, 0, 0, 0, 0, 0)),
    (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (NAN, 0, 0, 0, 0, 0, 0)),
]


@pytest.fixture(scope="module")
def cfg():
    return load_sim_config()


def _recv(conn, kind: str, timeout_s: float, pred=lambda m: True):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        m = conn.recv_match(type=kind, blocking=True, timeout=max(deadline - time.monotonic(), 0.01))
        if m is not None and pred(m):
            return m
    return None


def test_each_hostile_command_and_param_is_refused_over_udp_and_the_thread_lives(cfg):
    ap = SimAutopilot(cfg, listen=("127.0.0.1", 0), send_to=None)
    ap.start()
    gcs = mavutil.mavlink_connection(f"udpout:{ap.listen_addr[0]}:{ap.listen_addr[1]}", source_system=255,
                                     source_component=190, dialect="common")
    try:
        gcs.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        assert _recv(gcs, "HEARTBEAT", 20.0) is not None     # the thread's first step imports lazily
        for command, p in COMMANDS:
            gcs.mav.command_long_send(1, 1, command, 0, *p)
            ack = _recv(gcs, "COMMAND_ACK", 2.0, lambda m, c=command: m.command == c)
            assert ack is not None and ack.result == mavlink.MAV_RESULT_DENIED, (command, p, ack)
            assert ap._thread.is_alive(), (command, p, ap.last_error)
        assert ap.mode == MODE_LOITER and not ap.armed
        for name, ptype, value in (("COM_OBL_RC_ACT", mavlink.MAV_PARAM_TYPE_REAL32, NAN),
                                   ("COM_OBL_RC_ACT", mavlink.MAV_PARAM_TYPE_REAL32, INF),
                                   ("COM_OF_LOSS_T", mavlink.MAV_PARAM_TYPE_REAL32, -INF)):
            before = ap.params[name]
            gcs.mav.param_set_send(1, 1, name.encode(), value, ptype)
            pv = _recv(gcs, "PARAM_VALUE", 2.0, lambda m, n=name: m.param_id == n)
            assert pv is not None and ap.params[name] == before, (name, value, pv)
            assert ap._thread.is_alive(), (name, value, ap.last_error)
        # The heartbeat is still sent at its rate after the NaN interval was refused.
        t0 = time.monotonic()
        beats = 0
        while time.monotonic() - t0 < 2.5:
            beats += _recv(gcs, "HEARTBEAT", 0.5) is not None
        assert beats >= 2 and ap.handler_errors == 0 and ap.step_errors == 0
    finally:
        gcs.close()
        ap.stop()
        ap.close()


@pytest.mark.parametrize("field", ["x", "vx", "afz", "yaw", "x_huge", "vy_huge"])
def test_an_infinite_or_huge_offboard_setpoint_is_ignored_and_the_vehicle_flies_on(cfg, field):
    ap = SimAutopilot(cfg, clock=ManualClock(), listen=("127.0.0.1", 0), send_to=None)
    sender = mavutil.mavlink_connection(f"udpout:{ap.listen_addr[0]}:{ap.listen_addr[1]}", source_system=200,
                                        source_component=191, dialect="common")
    try:
        def hold(**kw):   # SET_POSITION_TARGET_LOCAL_NED: hold 2 m up at the start (positions only)
            v = {"x": 0.0, "y": 0.0, "z": -2.0, "vx": NAN, "vy": NAN, "vz": NAN, "afx": NAN, "afy": NAN, "afz": NAN,
                 "yaw": 0.0, **kw}
            mask = 2048 if any(k in kw for k in ("vx", "vy", "afz")) else 8 | 16 | 32 | 64 | 128 | 256 | 2048
            sender.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, v["x"], v["y"],
                                                          v["z"], v["vx"], v["vy"], v["vz"], v["afx"], v["afy"],
                                                          v["afz"], v["yaw"], 0.0)

        for _ in range(200):
            hold()
            ap.step(0.01)
        assert ap.set_mode(MODE_OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED and ap.arm() == mavlink.MAV_RESULT_ACCEPTED
        for _ in range(500):
            hold()
            ap.step(0.01)
        assert ap.state.pos_enu_m[2] > 1.5
        bad = {"x": INF, "vx": -INF, "afz": INF, "yaw": INF, "x_huge": 3e38, "vy_huge": -1e30}[field]
        key = field.removesuffix("_huge")
        for _ in range(50):
            hold(**{key: bad})
            ap.step(0.01)
        assert ap.setpoints_rejected == 50 and ap.handler_errors == 0
        for _ in range(50):
            hold()
            ap.step(0.01)
        st = ap.state
        assert np.all(np.isfinite(st.pos_enu_m)) and np.all(np.isfinite(st.vel_enu_m_s)) and ap.crash is None
        assert abs(st.pos_enu_m[2] - 2.0) < 0.5 and ap.armed and ap.mode == MODE_OFFBOARD
    finally:
        sender.close()
        ap.close()
