"""Property-based fuzzing (hypothesis) of what enters from outside, over real sockets: every MAVLink message the sim
autopilot handles and every one the daemon's link reads, well formed but with NaN / inf / huge / negative fields,
and the camera wire format into the daemon's camera client, source and depth worker.

Properties: no exception escapes a thread (the sim autopilot's real-time thread and the camera client's thread are
alive after every case; the daemon side runs in the test's thread, where any exception fails the case), no state
becomes non-finite (the quadrotor's, the link's telemetry and the estimator's, a frame's stamp), and a frame that
is flown on has the configured camera's geometry and a stamp no later than its arrival. (A lockstep flight with
fuzzed messages injected both ways: tests/test_faults_fuzzed_flight.py.)
"""

from __future__ import annotations

import math
import os
import socket
import struct
import time
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from mavrl_deploy.clock import ManualClock, MonotonicClock  # noqa: E402
from mavrl_deploy.config import load_sim_config  # noqa: E402
from mavrl_deploy.dryrun import free_udp_port  # noqa: E402
from mavrl_deploy.estimator import Estimator, EstimatorNotReady  # noqa: E402
from mavrl_deploy.mavlink.link import MavlinkLink  # noqa: E402
from mavrl_deploy.mavlink.wire import mavlink  # noqa: E402
from mavrl_deploy.records import CameraIntrinsics  # noqa: E402
from sim_bridge.px4.autopilot import SimAutopilot  # noqa: E402
from sim_bridge.px4.modes import MODE_OFFBOARD  # noqa: E402

pytestmark = [pytest.mark.integration, pytest.mark.slow]      # ~20 s of fuzzing in all
FUZZ = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                        HealthCheck.too_slow])

HOSTILE_FLOATS = st.one_of(st.sampled_from([math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e30, -1e30, -1.0, -0.0,
                                            1e-45, 65535.0, -2.0 ** 31]),
                           st.floats(width=32, allow_nan=True, allow_infinity=True))
_INT_RANGES = {"uint8_t": (0, 255), "int8_t": (-128, 127), "uint16_t": (0, 65535), "int16_t": (-32768, 32767),
               "uint32_t": (0, 2 ** 32 - 1), "int32_t": (-2 ** 31, 2 ** 31 - 1), "uint64_t": (0, 2 ** 64 - 1),
               "int64_t": (-2 ** 63, 2 ** 63 - 1)}


def _field(ftype: str, length: int):
    if ftype == "char":
        return st.binary(max_size=length)
    if ftype in ("float", "double"):
        one = HOSTILE_FLOATS if ftype == "float" else st.one_of(HOSTILE_FLOATS, st.floats())
    else:
        lo, hi = _INT_RANGES[ftype]
        one = st.one_of(st.sampled_from([lo, hi, 0, 1]), st.integers(lo, hi))
    return st.lists(one, min_size=length, max_size=length) if length else one


def hostile(cls, **fixed):
    """A strategy of `cls` messages (a pymavlink message class) with every field hostile except `fixed` ones."""
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))   # pymavlink: in wire order
    parts = {name: (st.just(fixed[name]) if name in fixed else _field(ftype, lengths[name]))
             for name, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True)}
    return st.fixed_dictionaries(parts).map(lambda kw: cls(**kw))


def pack(msg, system: int, component: int) -> bytes:
    return msg.pack(mavlink.MAVLink(None, srcSystem=system, srcComponent=component))


# --- the sim autopilot: its real-time thread, flying OFFBOARD ----------------------------------------------------

SIM_COMMANDS = (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_CMD_NAV_TAKEOFF,
                mavlink.MAV_CMD_NAV_LAND, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_CMD_REQUEST_MESSAGE,
                mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES)
SIM_MESSAGES = {
    "COMMAND_LONG": st.sampled_from(SIM_COMMANDS).flatmap(
        lambda c: hostile(mavlink.MAVLink_command_long_message, target_system=1, target_component=1, command=c)),
    "COMMAND_INT": st.sampled_from(SIM_COMMANDS).flatmap(
        lambda c: hostile(mavlink.MAVLink_command_int_message, target_system=1, target_component=1, command=c)),
    "SET_MODE": hostile(mavlink.MAVLink_set_mode_message, target_system=1),
    "SET_ATTITUDE_TARGET": hostile(mavlink.MAVLink_set_attitude_target_message, target_system=1),
    "SET_POSITION_TARGET_LOCAL_NED": hostile(mavlink.MAVLink_set_position_target_local_ned_message, target_system=1),
    "TIMESYNC": hostile(mavlink.MAVLink_timesync_message),
    "PARAM_REQUEST_READ": hostile(mavlink.MAVLink_param_request_read_message, target_system=1),
    "PARAM_SET": st.sampled_from([b"COM_OF_LOSS_T", b"COM_OBL_RC_ACT", b"MPC_LAND_SPEED", b"MIS_TAKEOFF_ALT"]).flatmap(
        lambda name: hostile(mavlink.MAVLink_param_set_message, target_system=1, param_id=name)),
    "HEARTBEAT": hostile(mavlink.MAVLink_heartbeat_message),
}


@pytest.fixture(scope="module")
def cfg():
    return load_sim_config()


@pytest.fixture(scope="module")
def flying_sim(cfg):
    """A sim autopilot on its real-time thread, armed in OFFBOARD and holding 2 m on our position setpoints."""
    ap = SimAutopilot(cfg, listen=("127.0.0.1", 0), send_to=None)
    ap.start()
    sender = mavutil.mavlink_connection(f"udpout:{ap.listen_addr[0]}:{ap.listen_addr[1]}", source_system=200,
                                        source_component=191, dialect="common")

    def hold() -> None:
        sender.mav.set_position_target_local_ned_send(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 2552, 0.0, 0.0, -2.0,
                                                      0, 0, 0, 0, 0, 0, 0.0, 0.0)

    deadline = time.monotonic() + 30.0
    while not ap.offboard_signal_ok() and time.monotonic() < deadline:
        hold()
        time.sleep(0.02)
    assert ap.set_mode(MODE_OFFBOARD) == mavlink.MAV_RESULT_ACCEPTED and ap.arm() == mavlink.MAV_RESULT_ACCEPTED
    try:
        yield ap, sender, hold
    finally:
        sender.close()
        ap.stop()
        ap.close()


@pytest.mark.parametrize("kind", list(SIM_MESSAGES))
def test_fuzzed_messages_never_kill_the_sim_autopilot_thread_or_its_state(flying_sim, kind):
    ap, sender, hold = flying_sim

    @FUZZ
    @given(msg=SIM_MESSAGES[kind])
    def case(msg):
        hold()
        sender.write(pack(msg, 200, 191))
        hold()
        time.sleep(0.01)
        assert ap._thread is not None and ap._thread.is_alive(), ap.last_error
        s = ap.state
        assert np.all(np.isfinite(s.pos_enu_m)) and np.all(np.isfinite(s.vel_enu_m_s)), (msg, s)
        assert np.all(np.isfinite(s.q_enu_flu)), (msg, s)

    case()
    time.sleep(0.05)
    assert ap._thread.is_alive() and ap.handler_errors == 0 and ap.step_errors == 0, ap.last_error


# --- the daemon's link: telemetry from the autopilot's own address and ids ---------------------------------------

LINK_MESSAGES = {name: hostile(getattr(mavlink, f"MAVLink_{name.lower()}_message")) for name in (
    "HEARTBEAT", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "ATTITUDE", "ODOMETRY", "SYS_STATUS",
    "EXTENDED_SYS_STATE", "HOME_POSITION", "COMMAND_ACK", "STATUSTEXT")}


@pytest.fixture(scope="module")
def daemon_link(cfg):
    """A udpin MavlinkLink locked to `autopilot` (a socket speaking as system 1, component 1), with telemetry."""
    ours = free_udp_port()
    link = MavlinkLink(replace(cfg.mavlink, url=f"udpin:127.0.0.1:{ours}"), MonotonicClock())
    autopilot = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    autopilot.bind(("127.0.0.1", 0))
    good = [mavlink.MAVLink_heartbeat_message(2, 12, 29, 0, 3, 3),
            mavlink.MAVLink_local_position_ned_message(10, 1.0, 2.0, -2.5, 0.0, 0.0, 0.0),
            mavlink.MAVLink_attitude_quaternion_message(10, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [0.0] * 4)]
    for m in good:
        autopilot.sendto(pack(m, 1, 1), ("127.0.0.1", ours))
    time.sleep(0.05)
    link.poll()
    assert link.telemetry is not None and link.stats.peer_locks == 1
    try:
        yield link, autopilot, ("127.0.0.1", ours)
    finally:
        autopilot.close()
        link.close()


@pytest.mark.parametrize("kind", list(LINK_MESSAGES))
def test_fuzzed_telemetry_never_raises_and_never_makes_the_state_non_finite(cfg, daemon_link, kind):
    link, autopilot, addr = daemon_link
    est = Estimator(cfg.estimator)

    @FUZZ
    @given(msg=LINK_MESSAGES[kind])
    def case(msg):
        autopilot.sendto(pack(msg, 1, 1), addr)
        time.sleep(0.001)
        for tm in link.poll():
            est.update(tm)
        tm = link.telemetry
        assert tm is not None
        for name in ("pos_enu_m", "vel_enu_m_s", "q_enu_flu", "rates_flu_rad_s"):
            assert np.all(np.isfinite(getattr(tm, name))), (name, msg, getattr(tm, name))
        assert math.isfinite(tm.t_s) or math.isnan(tm.t_s)
        try:
            s = est.state_at(MonotonicClock().now())
        except EstimatorNotReady:
            return
        assert np.all(np.isfinite(s.pos_enu_m)) and np.all(np.isfinite(s.vel_enu_m_s)), (msg, s)

    case()


# --- the camera wire format into the daemon ------------------------------------------------------------------

WIRE = struct.Struct("<4sHHQddHHffffI8x")
CAM = CameraIntrinsics(64, 48, 32.0, 32.0, 32.0, 24.0)


@st.composite
def camera_frames(draw):
    """(header, payload) of one frame: a real-looking header with hostile stamp, size and intrinsics, a payload
    that matches its header's length (or not) and random depth."""
    w = draw(st.one_of(st.just(CAM.width_px), st.sampled_from([0, 1, 2, 65535]), st.integers(0, 128)))
    h = draw(st.one_of(st.just(CAM.height_px), st.sampled_from([0, 1, 2, 65535]), st.integers(0, 128)))
    stamp = draw(st.one_of(HOSTILE_FLOATS, st.floats(0.0, 20.0)))
    k = [draw(st.one_of(st.just(v), HOSTILE_FLOATS)) for v in (CAM.fx_px, CAM.fy_px, CAM.cx_px, CAM.cy_px)]
    n = w * h * 2
    if n > 200_000 or draw(st.booleans()) and draw(st.booleans()):
        n = draw(st.sampled_from([0, 1, 2 ** 32 - 1, min(n + 2, 2 ** 32 - 1)]))   # not what its size gives
    header = WIRE.pack(b"MVD1", 64, 0, draw(st.integers(0, 2 ** 64 - 1)), stamp, draw(HOSTILE_FLOATS), w, h, *k, n)
    payload = draw(st.binary(min_size=min(n, 4096), max_size=min(n, 4096))) if n <= 4096 else \
        np.random.default_rng(draw(st.integers(0, 99))).integers(0, 65535, n // 2, dtype=np.uint16).tobytes() \
        if n <= 200_000 else b""
    return header, payload


def test_fuzzed_camera_frames_never_kill_the_client_and_never_fly_a_bad_frame(tmp_path):
    from mavrl_deploy.depth import DEFAULT_SPEC
    from mavrl_deploy.depth_checks import depth_frame_problem
    from mavrl_deploy.sensors.sim import SimCameraSource
    from mavrl_deploy.sensors.worker import DepthWorker

    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    path = str(tmp_path / "c.sock") if len(str(tmp_path)) < 90 else f"/tmp/mavrl-fz-{os.getpid()}.sock"
    listener.bind(path)
    listener.listen(4)
    listener.settimeout(10.0)
    clock = ManualClock(100.0)
    src = SimCameraSource(f"unix:{path}", lambda: 90.0, clock)
    worker = DepthWorker(src, DEFAULT_SPEC, threaded=False, clock=clock)
    conn = {"c": None}

    def connection():
        if conn["c"] is None:
            conn["c"], _ = listener.accept()
        return conn["c"]

    try:
        @FUZZ
        @given(frame=camera_frames())
        def case(frame):
            header, payload = frame
            clock.advance(0.04)
            c = connection()
            try:
                c.sendall(header + payload)
            except OSError:                      # the client dropped a bad stream: it reconnects
                conn["c"] = None
                return
            time.sleep(0.005)
            worker.sync()
            assert src._client._thread.is_alive(), src._client.stats.last_error
            f = worker.latest()
            if f is not None:
                assert math.isfinite(f.stamp_s) and f.stamp_s <= f.arrival_s <= clock.now()
                problem = depth_frame_problem(f, 0.2, 10.0, 0.001, CAM)
                if problem is None:
                    assert (f.intrinsics.width_px, f.intrinsics.height_px) == (64, 48)
                    assert f.depth_mm.shape == (48, 64) and np.isfinite(f.intrinsics.fx_px)

        case()
        assert src._client._thread.is_alive()
    finally:
        if conn["c"] is not None:
            conn["c"].close()
        src.close()
        listener.close()
        if os.path.exists(path):
            os.unlink(path)
