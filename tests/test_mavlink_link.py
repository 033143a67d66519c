"""mavrl_deploy/mavlink/: the real PX4 bytes of the fixture tlog, mode decoding, and a live link over real UDP
sockets to a scripted pymavlink autopilot (modes, arming, ACK errors, setpoints, hostile input, signing)."""

from __future__ import annotations

import math
import os
import random
import socket
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import PX4_TLOG
from hypothesis import given, settings
from hypothesis import strategies as st

from mavrl_deploy import frames
from mavrl_deploy.clock import MonotonicClock
from mavrl_deploy.config import MavlinkConfig
from mavrl_deploy.dryrun import free_udp_port as _free_udp_port  # below the ephemeral range
from mavrl_deploy.mavlink.dialects import Px4Dialect, climb_rate_to_thrust_field
from mavrl_deploy.mavlink.errors import CommandRejected, CommandTimeout, HeartbeatTimeout, SigningKeyError
from mavrl_deploy.mavlink.link import MavlinkLink
from mavrl_deploy.mavlink.modes import FlightMode, LandedState, decode_mode
from mavrl_deploy.mavlink.parser import TelemetryParser
from mavrl_deploy.mavlink.signing import load_signing_key
from mavrl_deploy.mavlink.tlog import replay_tlog
from mavrl_deploy.mavlink.wire import mavlink, mavutil
from mavrl_deploy.records import RateThrustCommand

TLOG = PX4_TLOG


# --- the fixture tlog: real PX4 SITL bytes ----------------------------------------------------------


@pytest.fixture(scope="module")
def replay():
    snapshots, types = [], []
    parser = None
    for mtype, tm, p in replay_tlog(TLOG):
        types.append(mtype)
        parser = p
        if tm is not None:
            snapshots.append(tm)
    return snapshots, types, parser


def test_tlog_mode_timeline_matches_fixture_readme(replay):
    snapshots, _, _ = replay
    t0 = snapshots[0].recv_t_s
    timeline = []
    for tm in snapshots:
        key = (tm.mode.name, tm.armed)
        if not timeline or timeline[-1][1:] != key:
            timeline.append((tm.recv_t_s - t0, *key))
    # fixtures/README.md: seconds from the first message, mode as PX4 main/sub, armed.
    expected = [(0.1, "AUTO.LOITER", False), (5.6, "OFFBOARD", False), (10.0, "AUTO.LOITER", False),
                (12.3, "OFFBOARD", False), (13.4, "OFFBOARD", True), (48.4, "POSCTL", True),
                (51.9, "AUTO.LAND", True), (67.7, "OFFBOARD", False)]
    got = [entry for entry in timeline if entry[1] != "UNKNOWN"]
    assert [(m, a) for _, m, a in got] == [(m, a) for _, m, a in expected]
    for (t_got, _, _), (t_exp, _, _) in zip(got, expected, strict=True):
        assert abs(t_got - t_exp) < 0.3
    failsafe = [tm for tm in snapshots if tm.mode.name == "POSCTL"]
    assert failsafe[0].system_status == mavlink.MAV_STATE_CRITICAL  # PX4 reports the failsafe as critical
    assert decode_mode("px4", failsafe[0].mode.custom_mode) == failsafe[0].mode


def test_tlog_climb_is_upward_in_enu(replay):
    snapshots, _, _ = replay
    t0 = snapshots[0].recv_t_s
    pos = [(tm.recv_t_s - t0, tm.pos_enu_m[2], tm.vel_enu_m_s[2]) for tm in snapshots if tm.pos_valid]
    z_before = np.median([z for t, z, _ in pos if 11.0 < t < 13.0])
    z_hover = np.median([z for t, z, _ in pos if 30.0 < t < 35.0])
    assert z_hover - z_before > 5.0, "hover ~6 m above the ground: ENU z grows"
    assert max(vz for t, _, vz in pos if 13.0 < t < 17.0) > 1.0, "climb velocity is + up in ENU"
    assert min(vz for t, _, vz in pos if 52.0 < t < 56.0) < -0.4, "AUTO.LAND descends at 0.5-0.7 m/s"
    landed = {tm.landed_state for tm in snapshots if 55.0 < tm.recv_t_s - t0 < 62.0}
    assert LandedState.LANDING in landed


def test_tlog_roll_step_is_positive(replay):
    snapshots, _, _ = replay
    t0 = snapshots[0].recv_t_s
    window = [tm for tm in snapshots if tm.att_valid and 27.3 < tm.recv_t_s - t0 < 28.3]
    assert max(tm.rates_flu_rad_s[0] for tm in window) > 0.4, "+0.5 rad/s roll-rate step, + stays + in FLU"
    roll = max(frames.quat_to_euler_zyx(tm.q_enu_flu)[0] for tm in window)
    assert roll > 0.1, "right wing down is + roll in FLU/ENU as in FRD/NED"
    # and the yaw-rate step near 38-40 s: + yaw rate in FRD (clockwise) is - in FLU; heading grows
    yaw_window = [tm for tm in snapshots if tm.att_valid and 38.5 < tm.recv_t_s - t0 < 39.8]
    assert min(tm.rates_flu_rad_s[2] for tm in yaw_window) < -0.3
    assert yaw_window[-1].yaw_enu_rad < yaw_window[0].yaw_enu_rad


def test_tlog_state_fields_and_counters(replay):
    snapshots, types, parser = replay
    assert len(types) == 26385  # fixtures/README.md
    last = snapshots[-1]
    assert last.home_valid and np.all(np.isfinite(last.home_enu_m))
    assert last.autopilot == "px4"
    assert 15.0 < last.battery_v < 17.0 and 0 < last.battery_pct <= 100
    assert np.isclose(np.linalg.norm(last.q_enu_flu), 1.0)
    assert parser.stats.foreign_system == 0 and parser.stats.heartbeats == 66
    assert any("Arming denied: Resolve system health failures first" == text.strip() for _, _, text in parser.statustexts)
    # measurement times come from the boot stamps and never pass receipt; SITL's slow clock is followed
    lags = np.array([tm.recv_t_s - tm.pos_t_s for tm in snapshots if tm.pos_valid])
    assert lags.min() >= 0.0 and np.median(lags) < 0.05


# --- pure pieces ------------------------------------------------------------------------------------


@pytest.mark.parametrize("main,sub,name", [(4, 3, "AUTO.LOITER"), (4, 6, "AUTO.LAND"), (3, 0, "POSCTL"),
                                           (6, 0, "OFFBOARD"), (1, 0, "MANUAL"), (99, 0, "UNKNOWN(99,0)")])
def test_px4_mode_decoding(main, sub, name):
    mode = decode_mode("px4", (main << 16) | (sub << 24))
    assert mode.name == name and (mode.main, mode.sub) == (main, sub)
    assert mode.is_companion == (name == "OFFBOARD")


def test_ardupilot_mode_decoding():
    assert decode_mode("ardupilot", 4).name == "GUIDED" and decode_mode("ardupilot", 4).is_companion
    assert decode_mode("ardupilot", 20).name == "GUIDED_NOGPS" and decode_mode("ardupilot", 20).is_companion
    assert decode_mode("ardupilot", 9).is_land and not decode_mode("ardupilot", 5).is_companion
    assert isinstance(decode_mode("ardupilot", 5), FlightMode)


def test_px4_mode_params_match_px4_behaviour():
    d = Px4Dialect()
    assert d.mode_params("OFFBOARD") == (1.0, 6.0, 0.0)       # DO_SET_MODE(1, 6)
    assert d.mode_params("AUTO.LAND") == (1.0, 4.0, 6.0)      # DO_SET_MODE(1, 4, 6)
    with pytest.raises(ValueError, match="PX4 has no mode 'GUIDED'"):
        d.mode_params("GUIDED")


def test_ardupilot_climb_rate_thrust_field():
    assert climb_rate_to_thrust_field(None, 2.5, 1.5) == 0.5
    assert climb_rate_to_thrust_field(0.0, 2.5, 1.5) == 0.5
    assert climb_rate_to_thrust_field(1.25, 2.5, 1.5) == pytest.approx(0.75)
    assert climb_rate_to_thrust_field(-0.75, 2.5, 1.5) == pytest.approx(0.25)
    assert climb_rate_to_thrust_field(10.0, 2.5, 1.5) == 1.0 and climb_rate_to_thrust_field(-10.0, 2.5, 1.5) == 0.0
    assert climb_rate_to_thrust_field(math.nan, 2.5, 1.5) == 0.5


def test_signing_key_file_rules(tmp_path):
    key = bytes(range(32))
    p = tmp_path / "k.bin"
    p.write_bytes(key)
    os.chmod(p, 0o644)
    with pytest.raises(SigningKeyError, match="mode 0644; expected 0600"):
        load_signing_key(p)
    os.chmod(p, 0o600)
    assert load_signing_key(p) == key
    h = tmp_path / "k.hex"
    h.write_text(key.hex() + "\n")
    os.chmod(h, 0o400)
    assert load_signing_key(h) == key
    bad = tmp_path / "short"
    bad.write_bytes(b"secret-passphrase")
    os.chmod(bad, 0o600)
    with pytest.raises(SigningKeyError) as err:
        load_signing_key(bad)
    assert "secret" not in str(err.value) and "expected 32 raw bytes" in str(err.value)
    with pytest.raises(SigningKeyError, match="cannot read"):
        load_signing_key(tmp_path / "missing")


# --- a live link over UDP to a scripted autopilot --------------------------------------------------




class ScriptedAutopilot(threading.Thread):
    """A PX4-like (or ArduPilot-like) peer built from pymavlink: heartbeats, telemetry, and COMMAND_ACK
    answers from `results` (command id -> MAV_RESULT; missing = never answer)."""

    def __init__(self, port: int, autopilot: int = mavlink.MAV_AUTOPILOT_PX4, system: int = 1,
                 custom_mode: int = (4 << 16) | (3 << 24), results: dict | None = None, key: bytes | None = None,
                 statustext: str = "") -> None:
        super().__init__(daemon=True)
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=system, source_component=1)
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True)
        self.autopilot = autopilot
        self.custom_mode = custom_mode
        self.base_mode = 29
        self.results = results or {}
        self.statustext = statustext
        self.received: list = []
        self.raw_signed: list[bool] = []
        self.stop_event = threading.Event()
        self.lock = threading.Lock()

    def run(self) -> None:
        next_hb = 0.0
        next_tm = 0.0
        boot0 = time.monotonic()
        while not self.stop_event.is_set():
            now = time.monotonic()
            if now >= next_hb:
                self.conn.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, self.autopilot, self.base_mode,
                                             self.custom_mode, mavlink.MAV_STATE_STANDBY)
                next_hb = now + 0.2
            if now >= next_tm:
                boot_ms = int((now - boot0) * 1000)
                self.conn.mav.local_position_ned_send(boot_ms, 1.0, 2.0, -3.0, 0.5, -0.25, -1.0)
                q = frames.quat_from_euler_zyx(0.0, 0.0, math.pi / 2)   # NED heading east
                self.conn.mav.attitude_quaternion_send(boot_ms, *q, 0.1, 0.2, 0.3)
                self.conn.mav.sys_status_send(0, 0, 0, 0, 15800, -1, 76, 0, 0, 0, 0, 0, 0)
                self.conn.mav.extended_sys_state_send(0, mavlink.MAV_LANDED_STATE_ON_GROUND)
                next_tm = now + 0.02
            msg = self.conn.recv_msg()
            if msg is None:
                time.sleep(0.001)
                continue
            if msg.get_type() == "BAD_DATA":
                continue
            with self.lock:
                self.received.append(msg)
                self.raw_signed.append(bool(msg.get_header().incompat_flags & mavlink.MAVLINK_IFLAG_SIGNED))
            if msg.get_type() == "COMMAND_LONG" and msg.command in self.results:
                result = self.results[msg.command]
                if result != mavlink.MAV_RESULT_ACCEPTED and self.statustext:
                    self.conn.mav.statustext_send(mavlink.MAV_SEVERITY_CRITICAL, self.statustext.encode())
                self.conn.mav.command_ack_send(msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
                if msg.command == mavlink.MAV_CMD_DO_SET_MODE and result == mavlink.MAV_RESULT_ACCEPTED:
                    if self.autopilot == mavlink.MAV_AUTOPILOT_PX4:
                        self.custom_mode = (int(msg.param2) << 16) | (int(msg.param3) << 24)
                    else:
                        self.custom_mode = int(msg.param2)

    def messages(self, mtype: str) -> list:
        with self.lock:
            return [m for m in self.received if m.get_type() == mtype]

    def stop(self) -> None:
        self.stop_event.set()
        self.join(timeout=2.0)
        self.conn.close()


@pytest.fixture
def port():
    return _free_udp_port()


def _link(port: int, **overrides) -> MavlinkLink:
    settings = dict(url=f"udpin:127.0.0.1:{port}", heartbeat_timeout_s=3.0, command_timeout_s=0.2, command_retries=2,
                    heartbeat_hz=2.0)
    settings.update(overrides)
    cfg = replace(MavlinkConfig(), **settings)
    return MavlinkLink(cfg, MonotonicClock())


def _poll_for(link: MavlinkLink, seconds: float, until=None) -> list:
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        out.extend(link.poll())
        if until is not None and until():
            break
        time.sleep(0.005)
    return out


def test_link_heartbeat_telemetry_frames_and_mode(port):
    ap = ScriptedAutopilot(port, results={mavlink.MAV_CMD_DO_SET_MODE: mavlink.MAV_RESULT_ACCEPTED})
    link = _link(port)
    ap.start()
    try:
        info = link.wait_heartbeat()
        assert info.autopilot == "px4" and info.system == 1 and info.component == 1
        snaps = _poll_for(link, 1.2)
        tm = link.telemetry
        assert snaps and tm.pos_valid and tm.att_valid
        np.testing.assert_allclose(tm.pos_enu_m, [2.0, 1.0, 3.0])           # NED (1, 2, -3) -> ENU
        np.testing.assert_allclose(tm.vel_enu_m_s, [-0.25, 0.5, 1.0])
        assert tm.yaw_enu_rad == pytest.approx(0.0, abs=1e-6)              # heading east = ENU yaw 0
        np.testing.assert_allclose(tm.rates_flu_rad_s, [0.1, -0.2, -0.3], atol=1e-6)
        assert tm.battery_v == pytest.approx(15.8) and tm.battery_pct == 76.0
        assert tm.landed_state == LandedState.ON_GROUND and tm.mode.name == "AUTO.LOITER" and not tm.armed
        assert tm.age_s(time.monotonic()) < 0.2
        hbs = ap.messages("HEARTBEAT")
        assert hbs and all(h.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER for h in hbs)
        assert 2 <= len(hbs) <= 5, "our heartbeat at the configured 2 Hz"
        time.sleep(0.1)  # let telemetry queue unread, so the blocking call below must drain (and carry) it
        link.set_companion_mode()
        returned_at = time.monotonic()
        carried = link.poll()
        assert carried and carried[0].recv_t_s < returned_at, "what the blocking call polled is handed on"
        cmd = ap.messages("COMMAND_LONG")[-1]
        assert (cmd.command, cmd.param1, cmd.param2, cmd.param3) == (mavlink.MAV_CMD_DO_SET_MODE, 1.0, 6.0, 0.0)
        _poll_for(link, 1.0, until=lambda: link.mode.name == "OFFBOARD")
        assert link.mode.is_companion
    finally:
        ap.stop()
        link.close()


def test_link_rejected_and_unanswered_commands_raise_typed_errors(port):
    ap = ScriptedAutopilot(port, results={mavlink.MAV_CMD_COMPONENT_ARM_DISARM: mavlink.MAV_RESULT_TEMPORARILY_REJECTED},
                           statustext="Arming denied: health failures")
    link = _link(port)
    ap.start()
    try:
        link.wait_heartbeat()
        with pytest.raises(CommandRejected) as err:
            link.arm()
        msg = str(err.value)
        assert "MAV_CMD_COMPONENT_ARM_DISARM(arm)" in msg and "MAV_RESULT_TEMPORARILY_REJECTED" in msg
        assert "Arming denied" in msg and err.value.result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        calls = []
        with pytest.raises(CommandTimeout, match=r"MAV_CMD_DO_SET_MODE\(OFFBOARD\): no COMMAND_ACK after 3 attempt"):
            link.set_mode("OFFBOARD", on_wait=lambda: calls.append(1))
        assert calls, "on_wait runs while waiting, so setpoints keep streaming"
        tries = [m for m in ap.messages("COMMAND_LONG") if m.command == mavlink.MAV_CMD_DO_SET_MODE]
        assert [m.confirmation for m in tries] == [0, 1, 2]
        with pytest.raises(ValueError, match="PX4 has no mode"):
            link.set_mode("GUIDED")
    finally:
        ap.stop()
        link.close()


def test_link_streams_setpoints_in_frd_and_ned(port):
    ap = ScriptedAutopilot(port)
    link = _link(port)
    ap.start()
    try:
        link.wait_heartbeat()
        assert link.send_rate_thrust(RateThrustCommand(np.array([0.1, -0.2, 0.3]), 0.55))
        assert not link.send_rate_thrust(RateThrustCommand(np.array([np.nan, 0.0, 0.0]), 0.5))
        assert not link.send_rate_thrust(RateThrustCommand(np.array([0.0, 0.0, 0.0]), math.inf))
        assert link.stats.nonfinite_setpoints == 2
        assert link.send_position_target(pos_enu_m=[1.0, 2.0, 3.0], yaw_enu_rad=0.0)
        assert link.send_position_target(vel_enu_m_s=[0.0, 0.0, 0.0], yaw_rate_enu_rad_s=0.5)
        assert not link.send_position_target(pos_enu_m=[np.nan, 0.0, 0.0])
        _poll_for(link, 1.0, until=lambda: len(ap.messages("SET_POSITION_TARGET_LOCAL_NED")) >= 2)
        att = ap.messages("SET_ATTITUDE_TARGET")
        assert len(att) == 1
        a = att[0]
        assert a.type_mask == 128 and (a.body_roll_rate, a.body_pitch_rate) == pytest.approx((0.1, -0.2))
        assert a.body_yaw_rate == pytest.approx(0.3) and a.thrust == pytest.approx(0.55)
        pos, vel = ap.messages("SET_POSITION_TARGET_LOCAL_NED")
        assert (pos.x, pos.y, pos.z) == pytest.approx((2.0, 1.0, -3.0)) and pos.yaw == pytest.approx(math.pi / 2)
        assert pos.coordinate_frame == mavlink.MAV_FRAME_LOCAL_NED
        assert pos.type_mask & mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE and not pos.type_mask & 1
        assert vel.type_mask & mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE and vel.yaw_rate == pytest.approx(-0.5)
    finally:
        ap.stop()
        link.close()


def test_link_sends_attitude_targets_as_frd_to_ned_with_the_rates_ignored(port):
    from mavrl_deploy import frames

    ap = ScriptedAutopilot(port)
    link = _link(port)
    ap.start()
    try:
        link.wait_heartbeat()
        # ENU/FLU: facing north (yaw +90 deg from east), nose 0.2 rad down = NED/FRD: yaw 0 (north), pitch -0.2.
        q_enu_flu = frames.quat_from_euler_zyx(0.0, 0.2, math.pi / 2)
        assert link.send_attitude_thrust(q_enu_flu, 0.6)
        assert not link.send_attitude_thrust(np.array([np.nan, 0.0, 0.0, 0.0]), 0.5)
        assert not link.send_attitude_thrust(np.array([2.0, 0.0, 0.0, 0.0]), 0.5)     # not a unit quaternion
        assert not link.send_attitude_thrust(q_enu_flu, math.nan)
        assert link.stats.nonfinite_setpoints == 3
        _poll_for(link, 1.0, until=lambda: len(ap.messages("SET_ATTITUDE_TARGET")) >= 1)
        (a,) = ap.messages("SET_ATTITUDE_TARGET")
        assert a.type_mask == 7 and a.thrust == pytest.approx(0.6)
        roll, pitch, yaw = frames.quat_to_euler_zyx(np.array(a.q))
        assert (roll, pitch, yaw) == pytest.approx((0.0, -0.2, 0.0), abs=1e-6)
    finally:
        ap.stop()
        link.close()


def test_link_ignores_foreign_systems_and_survives_random_bytes(port):
    ap = ScriptedAutopilot(port)
    intruder = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=77, source_component=1)
    link = _link(port)
    ap.start()
    try:
        link.wait_heartbeat()
        _poll_for(link, 0.3)
        before = link.telemetry
        rng = random.Random(12)
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for i in range(200):
            intruder.mav.local_position_ned_send(0, 50.0, 50.0, -50.0, 0.0, 0.0, 0.0)
            intruder.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 129, 4, 4)
            raw.sendto(rng.randbytes(rng.randint(1, 280)), ("127.0.0.1", port))
            raw.sendto(b"\xfd" + rng.randbytes(40), ("127.0.0.1", port))     # a v2 marker, then garbage
            if i % 10 == 0:
                link.poll()
                time.sleep(0.002)
        raw.close()
        _poll_for(link, 0.5)
        after = link.telemetry
        np.testing.assert_allclose(after.pos_enu_m, before.pos_enu_m)
        assert after.mode.name == "AUTO.LOITER" and after.autopilot == "px4" and not after.armed
        st = link.stats
        assert st.foreign_system >= 300 and 77 in st.foreign_system_ids
        assert st.bad_data > 0 and st.bad_bytes > 0
        assert after.age_s(time.monotonic()) < 0.2, "the autopilot is still heard through the noise"
    finally:
        ap.stop()
        intruder.close()
        link.close()


def test_link_ardupilot_dialect(port):
    ap = ScriptedAutopilot(port, autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, custom_mode=5,
                           results={mavlink.MAV_CMD_DO_SET_MODE: mavlink.MAV_RESULT_ACCEPTED})
    link = _link(port, ardupilot_mode="GUIDED_NOGPS")
    ap.start()
    try:
        assert link.wait_heartbeat().autopilot == "ardupilot"
        assert link.mode.name == "LOITER"
        link.set_companion_mode()
        cmd = ap.messages("COMMAND_LONG")[-1]
        assert (cmd.param1, cmd.param2) == (1.0, 20.0)          # GUIDED_NOGPS = 20
        _poll_for(link, 1.0, until=lambda: link.mode.name == "GUIDED_NOGPS")
        assert link.mode.is_companion
        link.send_rate_thrust(RateThrustCommand(np.zeros(3), 0.9), climb_rate_m_s=-0.75)   # climb-rate semantics
        _poll_for(link, 1.0, until=lambda: ap.messages("SET_ATTITUDE_TARGET"))
        assert ap.messages("SET_ATTITUDE_TARGET")[0].thrust == pytest.approx(0.25)
    finally:
        ap.stop()
        link.close()


def test_heartbeat_timeout_names_the_url_and_what_was_heard(port):
    link = _link(port, heartbeat_timeout_s=0.5)
    try:
        with pytest.raises(HeartbeatTimeout, match=rf"udpin:127.0.0.1:{port}: no heartbeat from autopilot system 1"):
            link.wait_heartbeat()
    finally:
        link.close()


def _key_file(tmp_path: Path, name: str, key: bytes) -> Path:
    p = tmp_path / name
    p.write_bytes(key)
    os.chmod(p, 0o600)
    return p


def test_signing_accepts_signed_rejects_unsigned_and_wrong_key(tmp_path, port):
    key = bytes(range(1, 33))
    link = _link(port, signing_key_file=str(_key_file(tmp_path, "k", key)))
    assert key.hex() not in repr(link) and repr(key) not in repr(link) and "signing=True" in repr(link)
    unsigned = ScriptedAutopilot(port)
    unsigned.start()
    try:
        with pytest.raises(HeartbeatTimeout, match="rejected by signing"):
            link.wait_heartbeat(timeout_s=0.6)
        assert link.stats.signature_rejected > 0
    finally:
        unsigned.stop()
    wrong = ScriptedAutopilot(port, key=bytes(32))
    wrong.start()
    try:
        rejected = link.stats.signature_rejected
        with pytest.raises(HeartbeatTimeout):
            link.wait_heartbeat(timeout_s=0.5)
        assert link.stats.signature_rejected > rejected
    finally:
        wrong.stop()
    signed = ScriptedAutopilot(port, key=key, results={mavlink.MAV_CMD_DO_SET_MODE: mavlink.MAV_RESULT_ACCEPTED})
    signed.start()
    try:
        assert link.wait_heartbeat(timeout_s=2.0).autopilot == "px4"
        link.set_companion_mode()
        _poll_for(link, 0.3)
        assert signed.messages("COMMAND_LONG") and all(signed.raw_signed), "everything we send is signed"
    finally:
        signed.stop()
        link.close()


# --- against the simulated PX4 (sim_bridge/px4/) ------------------------------------------------


def _started_sim_autopilot(autopilot, cfg):
    """A running SimAutopilot on a free port, sending to another free port (returned: the link binds it)."""
    listen, ours = _free_udp_port(), _free_udp_port()
    with pytest.warns(UserWarning) if cfg.airframe.thrust_curve_quadratic == 0.0 else _nullcontext():
        sim = autopilot.SimAutopilot(cfg, listen=("127.0.0.1", listen), send_to=("127.0.0.1", ours))
    sim.start()
    return sim, ours


@pytest.mark.integration
def test_px4_arming_protocol_against_the_sim_autopilot():
    """docs/px4.md: OFFBOARD while disarmed is accepted with no setpoints, arming is then refused;
    after ~1.5 s of SET_ATTITUDE_TARGET it arms, and thrust above hover climbs (ENU z grows)."""
    autopilot = pytest.importorskip("sim_bridge.px4.autopilot")
    from mavrl_deploy.config import load_sim_config
    from mavrl_deploy.estimator import Estimator

    cfg = load_sim_config()
    sim, ours = _started_sim_autopilot(autopilot, cfg)
    clock = MonotonicClock()
    link = MavlinkLink(replace(cfg.mavlink, url=f"udpin:127.0.0.1:{ours}", command_timeout_s=0.3), clock)
    est = Estimator(cfg.estimator)
    try:
        assert link.wait_heartbeat(5.0).autopilot == "px4" and link.mode.name == "AUTO.LOITER"
        for pending in link.request_telemetry_streams():
            link.wait(pending)

        def stream(thrust: float = 0.0) -> None:
            for tm in link.poll():
                est.update(tm)
            link.send_rate_thrust(RateThrustCommand(np.zeros(3), thrust))

        link.set_companion_mode()
        _poll_for(link, 1.5, until=lambda: link.mode.name == "OFFBOARD")
        assert link.mode.name == "OFFBOARD" and not link.telemetry.armed
        with pytest.raises(CommandRejected, match="MAV_RESULT_TEMPORARILY_REJECTED"):
            link.arm()
        t_end = clock.now() + 1.5
        while clock.now() < t_end:
            stream()
            time.sleep(0.02)
        link.arm(on_wait=stream)
        z0 = link.telemetry.pos_enu_m[2]
        t_end = clock.now() + 2.0
        while clock.now() < t_end:
            stream(0.65)
            time.sleep(0.01)
        tm = link.telemetry
        assert tm.armed and tm.mode.is_companion and tm.home_valid
        assert tm.pos_enu_m[2] - z0 > 1.0 and tm.vel_enu_m_s[2] > 0.5, "thrust above hover climbs: + up in ENU"
        now = clock.now()
        assert 0.0 <= now - tm.pos_t_s < 0.3, "measurement times mapped from the autopilot's boot clock"
        at_sample = est.state_at(tm.pos_t_s)
        assert abs(at_sample.pos_enu_m[2] - tm.pos_enu_m[2]) < 0.1
        ahead = est.state_at(now)                   # latency compensation: carried forward by the velocity
        expected = tm.pos_enu_m[2] + tm.vel_enu_m_s[2] * (now - tm.pos_t_s)
        assert abs(ahead.pos_enu_m[2] - expected) < 0.3
        assert link.stats.foreign_system == 0 and link.stats.bad_data == 0
    finally:
        sim.close()
        link.close()


@pytest.mark.integration
def test_unread_streams_are_silenced_on_our_link_and_restored_when_it_closes():
    """silence_streams: HIGHRES_IMU, ALTITUDE, ATTITUDE_TARGET stop, ATTITUDE once the quaternion came, what a
    ground station sharing the link shows (GLOBAL_POSITION_INT, VFR_HUD) keeps coming; close() restores them."""
    autopilot = pytest.importorskip("sim_bridge.px4.autopilot")
    from mavrl_deploy.config import load_sim_config

    cfg = load_sim_config()
    sim, ours = _started_sim_autopilot(autopilot, cfg)
    link_cfg = replace(cfg.mavlink, url=f"udpin:127.0.0.1:{ours}", command_timeout_s=0.3, silence_streams=True)
    link = MavlinkLink(link_cfg, MonotonicClock())
    silenced = ("HIGHRES_IMU", "ALTITUDE", "ATTITUDE_TARGET", "ATTITUDE")
    kept = ("ATTITUDE_QUATERNION", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "VFR_HUD")

    def last_seen(conn) -> dict:
        return {name: getattr(conn.messages.get(name), "_timestamp", None) for name in silenced + kept}

    link2 = None
    try:
        link.wait_heartbeat(5.0)
        for pending in link.request_telemetry_streams():
            link.wait(pending)
        _poll_for(link, 0.5)                # the quaternion arrived: ATTITUDE is asked to stop too
        _poll_for(link, 0.3)                # its ACK, and the last ones sent before it
        before = last_seen(link._conn)
        _poll_for(link, 0.5)
        after = last_seen(link._conn)
        assert all(after[n] == before[n] for n in silenced), (before, after)
        assert all(after[n] is not None and after[n] > before[n] for n in kept), (before, after)
        link.close()                        # SET_MESSAGE_INTERVAL 0: the default rates again
        link2 = MavlinkLink(replace(link_cfg, silence_streams=False), MonotonicClock())
        link2.wait_heartbeat(5.0)
        _poll_for(link2, 0.5)
        assert all(link2._conn.messages.get(n) is not None for n in silenced + kept), sorted(link2._conn.messages)
    finally:
        sim.close()
        link.close()
        if link2 is not None:
            link2.close()


class _nullcontext:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_serial_link_over_a_pty_parses_a_fragmented_noisy_stream():
    """The serial path (pyserial) on a pseudo-terminal: bytes arrive in arbitrary fragments, with noise."""
    pytest.importorskip("serial")
    master, slave = os.openpty()
    path = os.ttyname(slave)
    os.set_blocking(master, False)
    link = MavlinkLink(replace(MavlinkConfig(), url=path, baud=921600, heartbeat_hz=2.0), MonotonicClock())
    peer = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    rng = random.Random(5)
    try:
        stream = bytearray()
        for i in range(20):
            stream += peer.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 129, 6 << 16, 4).pack(peer)
            stream += rng.randbytes(rng.randint(0, 30))                       # line noise between frames
            stream += peer.local_position_ned_encode(i * 20, 0.0, 1.0, -2.0, 0.0, 0.0, -0.5).pack(peer)
        pos = 0
        while pos < len(stream):
            n = rng.randint(1, 40)
            os.write(master, bytes(stream[pos:pos + n]))
            pos += n
            link.poll()
        _poll_for(link, 0.5, until=lambda: link.telemetry is not None and link.telemetry.pos_valid)
        tm = link.telemetry
        assert tm.mode.name == "OFFBOARD" and tm.armed and tm.autopilot == "px4"
        np.testing.assert_allclose(tm.pos_enu_m, [1.0, 0.0, 2.0])
        assert link.stats.heartbeats >= 15 and link.stats.bad_data > 0
        _poll_for(link, 0.6)
        ours = mavlink.MAVLink(None)
        ours.robust_parsing = True
        got = ours.parse_buffer(os.read(master, 4096)) or []
        assert any(m.get_type() == "HEARTBEAT" and m.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER for m in got)
    finally:
        link.close()
        os.close(master)
        os.close(slave)



_ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=32)


@settings(max_examples=200, deadline=None)
@given(st.lists(_ANY_FLOAT, min_size=13, max_size=13), st.integers(0, 2**32 - 1))
def test_hostile_field_values_from_the_autopilot_are_ignored(values, boot_ms):
    """Well-formed messages (valid CRC, right system id) with NaN/inf fields never reach Telemetry."""
    peer = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    dec = mavlink.MAVLink(None)
    parser = TelemetryParser()
    frames_out = [
        peer.heartbeat_encode(2, mavlink.MAV_AUTOPILOT_PX4, 29, boot_ms, 3),
        peer.local_position_ned_encode(boot_ms, *values[:6]),
        peer.attitude_quaternion_encode(boot_ms, *values[6:13]),
        peer.attitude_encode(boot_ms, *values[:6]),
        peer.sys_status_encode(0, 0, 0, 0, boot_ms & 0xFFFF, -1, int(boot_ms % 200) - 100, 0, 0, 0, 0, 0, 0),
        peer.home_position_encode(0, 0, 0, *values[:3], [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0),
        peer.extended_sys_state_encode(0, boot_ms % 256),
    ]
    for i, message in enumerate(frames_out):
        for msg in dec.parse_buffer(message.pack(peer)) or []:
            parser.handle(msg, 1000.0 + i * 0.01)
    tm = parser.snapshot()
    if tm.pos_valid:
        assert np.all(np.isfinite(tm.pos_enu_m)) and np.all(np.isfinite(tm.vel_enu_m_s))
    if tm.att_valid:
        assert np.all(np.isfinite(tm.q_enu_flu)) and np.isclose(np.linalg.norm(tm.q_enu_flu), 1.0)
        assert np.all(np.isfinite(tm.rates_flu_rad_s))
    assert not tm.home_valid or np.all(np.isfinite(tm.home_enu_m))
    assert isinstance(tm.landed_state, LandedState) and tm.mode.autopilot == "px4"
