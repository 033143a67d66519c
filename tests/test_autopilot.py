"""The PX4-like sim autopilot over real UDP sockets, driven by a pymavlink client, in lockstep (and once in real time).

Every acceptance item for the autopilot is here: hover on rates + thrust, OFFBOARD/arming refusal,
offboard loss -> failsafe, disarm refused in flight, crash reported, the tlog comparison and the FRD roll sign.
"""

import math
import os
import socket
import time
from collections import Counter, defaultdict

import numpy as np
import pytest
from conftest import PX4_TLOG

os.environ.setdefault("MAVLINK20", "1")  # talk MAVLink 2 like a PX4 companion

from pymavlink import mavutil  # noqa: E402

from mavrl_deploy.clock import ManualClock  # noqa: E402
from mavrl_deploy.config import load_sim_config  # noqa: E402
from mavrl_deploy.frames import quat_to_euler_zyx  # noqa: E402
from sim_bridge.px4.autopilot import SimAutopilot
from sim_bridge.px4.modes import (
    MODE_LAND,
    MODE_LOITER,
    MODE_OFFBOARD,
    MODE_POSCTL,
    MODE_TAKEOFF,
    decode_px4_custom_mode,
    px4_base_mode,
    px4_custom_mode,
)
from sim_bridge.px4.params import float_to_int_param, int_param_to_float

TLOG = PX4_TLOG
ACCEPTED, TEMP_REJECTED, UNSUPPORTED = 0, 1, 3
ARM, SET_MODE = 400, 176


@pytest.fixture(scope="module")
def cfg():
    return load_sim_config()


class Link:
    """A pymavlink endpoint on an ephemeral UDP port that records what the autopilot sends it."""

    def __init__(self, sysid: int = 255, compid: int = 190, gcs: bool = True) -> None:
        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=sysid, source_component=compid,
                                               dialect="common")
        self.port = self.conn.port.getsockname()[1]
        self.gcs = gcs
        self.last: dict[str, object] = {}
        self.counts: Counter = Counter()
        self.acks: list[tuple[int, int, int, int]] = []
        self.texts: list[tuple[float, str]] = []
        self.heartbeats: list[tuple[float, int, int, int]] = []
        self.msgs: list[tuple[float, object]] = []
        self.keep_all = False
        self._chunks: dict[int, list[str]] = defaultdict(list)
        self.now = 0.0

    def drain(self, t_s: float) -> None:
        self.now = t_s
        while (m := self.conn.recv_match(blocking=False)) is not None:
            kind = m.get_type()
            if kind == "BAD_DATA":
                continue
            self.last[kind] = m
            self.counts[kind] += 1
            if self.keep_all:
                self.msgs.append((t_s, m))
            if kind == "COMMAND_ACK":
                self.acks.append((m.command, m.result, m.target_system, m.target_component))
            elif kind == "STATUSTEXT":
                text = m.text.rstrip("\x00")
                if len(text) == 50:  # a chunk of a longer text (PX4 splits at 50 characters)
                    self._chunks[m.id].append(text)
                else:
                    self.texts.append((t_s, "".join(self._chunks.pop(m.id, [])) + text))
            elif kind == "HEARTBEAT":
                self.heartbeats.append((t_s, m.base_mode, m.custom_mode, m.system_status))

    def connect(self, addr) -> None:
        """Talk to `addr` before hearing from it (pymavlink's udpin only answers the last sender)."""
        addr = tuple(addr)
        self.conn.clients.add(addr)
        self.conn.clients_last_alive[addr] = float("inf")

    def heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS if self.gcs else mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                                     mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def command(self, command: int, *params: float, target_system: int = 1) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(target_system, 1, command, 0, *p)

    def set_mode(self, mode) -> None:
        self.command(SET_MODE, 1, mode[0], mode[1])

    def rates(self, rates_frd, thrust: float, t_s: float = 0.0) -> None:
        self.conn.mav.set_attitude_target_send(int(t_s * 1000), 1, 1, 128, [1.0, 0.0, 0.0, 0.0],
                                               float(rates_frd[0]), float(rates_frd[1]), float(rates_frd[2]), thrust)

    def mode(self) -> tuple[int, int]:
        return decode_px4_custom_mode(self.last["HEARTBEAT"].custom_mode)

    def armed(self) -> bool:
        return bool(self.last["HEARTBEAT"].base_mode & 128)

    def text_seen(self, fragment: str) -> list[float]:
        return [t for t, text in self.texts if fragment in text]

    def close(self) -> None:
        self.conn.close()


class HoverController:
    """A small test controller (not the project MPC): altitude and velocity hold through FRD rates + thrust only."""

    def __init__(self, alt_m: float, hover_thrust: float) -> None:
        self.alt_m = alt_m
        self.hover = hover_thrust
        self.z_int = 0.0
        self.roll_cmd_rad = None  # a manual roll-rate override for the frames test

    def __call__(self, link: Link, dt: float):
        att, lp = link.last.get("ATTITUDE"), link.last.get("LOCAL_POSITION_NED")
        if att is None or lp is None:
            return (0.0, 0.0, 0.0), 0.0
        h, vz = -lp.z, -lp.vz
        err = self.alt_m - h
        if abs(err) < 0.3:
            self.z_int = min(max(self.z_int + err * dt, -2.0), 2.0)
        vz_sp = min(max(1.5 * err, -1.0), 1.0)
        acc_up = min(max(3.0 * (vz_sp - vz) + 1.0 * self.z_int, -3.0), 3.0)
        # Horizontal: damp the NED velocity by tilting (small angles, heading frame from the NED yaw).
        an, ae = -1.5 * lp.vx, -1.5 * lp.vy
        c, s = math.cos(att.yaw), math.sin(att.yaw)
        a_fwd, a_right = c * an + s * ae, -s * an + c * ae
        roll_sp, pitch_sp = a_right / 9.81, -a_fwd / 9.81
        rates = (4.0 * (roll_sp - att.roll), 4.0 * (pitch_sp - att.pitch), -1.0 * att.yawspeed)
        thrust = (self.hover + 0.05 * acc_up) / max(math.cos(att.roll) * math.cos(att.pitch), 0.5)
        return rates, min(max(thrust, 0.0), 1.0)


def make_ap(cfg, link: Link, world=None, **kw) -> SimAutopilot:
    ap = SimAutopilot(cfg, world, clock=ManualClock(), listen=("127.0.0.1", 0), send_to=("127.0.0.1", link.port), **kw)
    ap.step(0.05)
    link.drain(ap.time_s)
    link.heartbeat()
    return ap


def run(ap: SimAutopilot, link: Link, seconds: float, controller=None, dt: float = 0.02, until=None,
        others: tuple = ()) -> bool:
    """Lockstep for `seconds`: drain telemetry, send the controller's setpoint (if any), step. True if `until` hit.

    Every link is drained each step: a UDP socket buffer holds well under a second of telemetry.
    """
    for _ in range(int(round(seconds / dt))):
        link.drain(ap.time_s)
        for other in others:
            other.drain(ap.time_s)
        if until is not None and until():
            return True
        if controller is not None:
            rates, thrust = controller(link, dt)
            link.rates(rates, thrust, ap.time_s)
        ap.step(dt)
    link.drain(ap.time_s)
    for other in others:
        other.drain(ap.time_s)
    return until() if until is not None else False


def offboard_takeoff(ap: SimAutopilot, link: Link, alt_m: float = 1.5) -> HoverController:
    """Stream setpoints, switch to OFFBOARD, arm and climb to alt_m on rates + thrust; returns the controller."""
    ctrl = HoverController(alt_m, ap.config.airframe.hover_thrust)
    run(ap, link, 1.0, lambda lk, dt: ((0.0, 0.0, 0.0), 0.0))
    link.set_mode(MODE_OFFBOARD)
    run(ap, link, 0.1, lambda lk, dt: ((0.0, 0.0, 0.0), 0.0))
    link.command(ARM, 1)
    reached = run(ap, link, 10.0, ctrl, until=lambda: "LOCAL_POSITION_NED" in link.last
                  and abs(-link.last["LOCAL_POSITION_NED"].z - alt_m) < 0.05 and abs(link.last["LOCAL_POSITION_NED"].vz) < 0.1)
    assert reached, f"did not reach {alt_m} m: at {-link.last['LOCAL_POSITION_NED'].z:.2f} m"
    return ctrl


@pytest.fixture()
def link():
    lk = Link()
    yield lk
    lk.close()


def test_px4_mode_encoding_matches_the_observed_values():
    # docs/px4.md / the tlog: custom_mode main << 16 | sub << 24 and these base_mode values.
    assert px4_custom_mode(*MODE_LOITER) == 50593792
    assert px4_custom_mode(*MODE_OFFBOARD) == 393216
    assert px4_custom_mode(*MODE_POSCTL) == 196608
    assert px4_custom_mode(*MODE_LAND) == 100925440
    assert decode_px4_custom_mode(100925440) == MODE_LAND
    assert px4_base_mode(4, False) == 29 and px4_base_mode(6, False) == 1 and px4_base_mode(6, True) == 129
    assert px4_base_mode(3, True) == 209 and px4_base_mode(4, True) == 157
    assert float_to_int_param(int_param_to_float(4)) == 4
    assert int_param_to_float(1) == pytest.approx(1.4e-45, rel=0.01)  # the int's bytes, not a float cast


def test_telemetry_frames_agree_with_frames_py(cfg, link):
    from mavrl_deploy.frames import enu_to_ned, flu_to_frd, quat_flu_enu_to_frd_ned

    ap = make_ap(cfg, link, start_yaw_enu_rad=2.0)
    ap.quad.reset((1.0, -2.0, 5.0), yaw_enu_rad=2.0, vel_enu_m_s=(0.5, -0.3, 0.2))
    for i in range(40):  # tumble a little so every axis of the attitude is exercised
        ap.quad.step_flu((0.8 * math.sin(i), 0.6 * math.cos(i), 0.4), 0.55, 0.01)
    st = ap.quad.state
    t = ap._telemetry()
    assert t.q_ned_frd == pytest.approx(quat_flu_enu_to_frd_ned(st.q_enu_flu).tolist(), abs=1e-12)
    assert t.euler_ned_frd == pytest.approx(quat_to_euler_zyx(quat_flu_enu_to_frd_ned(st.q_enu_flu)), abs=1e-9)
    assert t.pos_ned == pytest.approx(enu_to_ned(st.pos_enu_m).tolist(), abs=1e-12)
    assert t.vel_ned == pytest.approx(enu_to_ned(st.vel_enu_m_s).tolist(), abs=1e-12)
    assert t.rates_frd == pytest.approx(flu_to_frd(st.rates_flu_rad_s).tolist(), abs=1e-12)
    assert t.accel_frd == pytest.approx(flu_to_frd(st.specific_force_flu_m_s2).tolist(), abs=1e-9)
    ap.close()


def test_hover_on_rates_and_thrust_holds_1p5_m_for_5_s(cfg, link):
    ap = make_ap(cfg, link)
    rest = link.last["SYS_STATUS"]
    ctrl = offboard_takeoff(ap, link, 1.5)
    assert link.mode() == MODE_OFFBOARD and link.armed()
    assert (ARM, ACCEPTED, 255, 190) in link.acks and (SET_MODE, ACCEPTED, 255, 190) in link.acks
    heights = []
    for _ in range(250):  # 5 s at 50 Hz
        run(ap, link, 0.02, ctrl)
        heights.append(-link.last["LOCAL_POSITION_NED"].z)
        assert abs(ap.state.pos_enu_m[2] - 1.5) < 0.2
    assert max(abs(h - 1.5) for h in heights) < 0.2
    assert link.last["EXTENDED_SYS_STATE"].landed_state == 2 and link.text_seen("Takeoff detected")
    # The battery drains and sags: ~10 A at hover on the 4S pack.
    flying = link.last["SYS_STATUS"]
    assert rest.battery_remaining == 100 and rest.voltage_battery == pytest.approx(16800, abs=50)
    assert 800 < flying.current_battery < 1300 and flying.voltage_battery < rest.voltage_battery - 200
    assert flying.battery_remaining < 100
    ap.close()


def test_offboard_arming_refused_until_setpoints_stream(cfg, link):
    companion = Link(sysid=1, compid=191, gcs=False)
    ap = make_ap(cfg, link)
    companion.connect(ap.listen_addr)
    companion.heartbeat()  # an onboard-controller heartbeat: not a ground station
    link.set_mode(MODE_OFFBOARD)
    run(ap, link, 1.2, others=(companion,))
    assert link.acks[-1] == (SET_MODE, ACCEPTED, 255, 190)  # accepted while disarmed, even without setpoints
    hb = link.last["HEARTBEAT"]
    assert link.mode() == MODE_OFFBOARD and hb.base_mode == 1 and hb.system_status == 0  # not ready to arm
    link.command(ARM, 1)
    run(ap, link, 0.1, others=(companion,))
    assert link.acks[-1] == (ARM, TEMP_REJECTED, 255, 190)
    assert link.text_seen("Arming denied: Resolve system health failures first")
    assert "HEARTBEAT" in companion.last and "ATTITUDE" in companion.last
    assert companion.counts["STATUSTEXT"] == 0  # PX4 sends STATUSTEXT only to links that sent a GCS heartbeat
    # ~1 s of setpoints at 50 Hz: ready (standby), and arming is accepted.
    run(ap, link, 1.0, lambda lk, dt: ((0.0, 0.0, 0.0), 0.0), others=(companion,))
    assert link.last["HEARTBEAT"].system_status == 3
    link.command(ARM, 1)
    run(ap, link, 1.1, lambda lk, dt: ((0.0, 0.0, 0.0), 0.0), others=(companion,))
    assert link.acks[-1] == (ARM, ACCEPTED, 255, 190) and link.armed()
    assert link.text_seen("Armed by external command")
    assert companion.counts["STATUSTEXT"] == 0 and companion.counts["COMMAND_ACK"] == 0
    ap.close()
    companion.close()


def test_offboard_refused_in_the_air_without_setpoints(cfg, link):
    ap = make_ap(cfg, link)
    offboard_takeoff(ap, link)
    link.set_mode(MODE_LOITER)
    run(ap, link, 2.0)
    assert link.mode() == MODE_LOITER and link.acks[-1] == (SET_MODE, ACCEPTED, 255, 190)
    link.set_mode(MODE_OFFBOARD)
    run(ap, link, 1.1)
    assert link.acks[-1] == (SET_MODE, TEMP_REJECTED, 255, 190) and link.mode() == MODE_LOITER
    assert link.text_seen("Switching to Offboard is currently not available")
    assert abs(ap.state.pos_enu_m[2] - 1.5) < 0.3  # hold keeps the altitude
    ap.close()


def test_offboard_loss_triggers_failsafe_within_the_timeout_and_holds(cfg, link):
    ap = make_ap(cfg, link)
    ctrl = offboard_takeoff(ap, link)
    run(ap, link, 1.0, ctrl)
    t_last = ap.time_s - 0.02
    pos_before = ap.state.pos_enu_m.copy()
    run(ap, link, 4.0)
    t_fs = link.text_seen("Failsafe activated")
    assert len(t_fs) == 1 and 1.0 <= t_fs[0] - t_last <= 1.2  # COM_OF_LOSS_T = 1 s (PX4: 1.0-1.2 s observed)
    hb = link.last["HEARTBEAT"]
    assert link.mode() == MODE_POSCTL and link.armed() and hb.system_status == 5 and hb.base_mode == 209
    assert np.linalg.norm(ap.state.pos_enu_m - pos_before) < 0.5
    # A user mode change ends the failsafe state.
    link.set_mode(MODE_LOITER)
    run(ap, link, 1.1)
    assert link.last["HEARTBEAT"].system_status == 4 and link.mode() == MODE_LOITER
    ap.close()


def test_offboard_loss_action_is_the_param(cfg, link):
    ap = make_ap(cfg, link)
    link.conn.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", int_param_to_float(4), mavutil.mavlink.MAV_PARAM_TYPE_INT32)
    run(ap, link, 0.1)
    pv = link.last["PARAM_VALUE"]
    assert pv.param_id == "COM_OBL_RC_ACT" and float_to_int_param(pv.param_value) == 4
    ctrl = offboard_takeoff(ap, link)
    run(ap, link, 0.5, ctrl)
    run(ap, link, 2.0)
    assert link.mode() == MODE_LAND and link.last["EXTENDED_SYS_STATE"].landed_state == 4
    ap.close()


def test_disarm_in_flight_refused_unless_forced_then_the_fall_is_a_crash(cfg, link):
    ap = make_ap(cfg, link)
    ctrl = offboard_takeoff(ap, link)
    link.command(ARM, 0)
    run(ap, link, 0.5, ctrl)
    assert link.acks[-1] == (ARM, TEMP_REJECTED, 255, 190) and link.armed()
    assert link.text_seen("Disarming denied: not landed")
    link.command(ARM, 0, 21196)
    run(ap, link, 2.5, ctrl)
    assert (ARM, ACCEPTED, 255, 190) in link.acks and not link.armed()
    assert ap.crash is not None and ap.crash.what == "ground" and ap.crash.speed_m_s > 2.0
    assert link.text_seen("Crash detected") and link.last["HEARTBEAT"].system_status == 6
    link.command(ARM, 1)
    run(ap, link, 0.1)
    assert link.acks[-1] == (ARM, TEMP_REJECTED, 255, 190)
    ap.close()


def test_crash_into_an_obstacle_is_reported(cfg, link):
    from sim_bridge.world.model import World

    world = World(cylinders_m=[[3.0, 0.0, 0.3, 6.0]], boxes_m=np.zeros((0, 7)), ellipsoids_m=np.zeros((0, 6)),
                  bounds_xy_m=(-10.0, 10.0, -10.0, 10.0), height_limit_m=10.0, start_enu_m=(0.0, 0.0, 0.0),
                  goal_enu_m=(6.0, 0.0, 2.0))
    crashes = []
    ap = make_ap(cfg, link, world=world, on_crash=crashes.append)
    ctrl = offboard_takeoff(ap, link)
    # Facing east (ENU yaw 0): pitch nose-down (negative FRD pitch rate) to fly east into the tree.
    pitch = {"n": 0}

    def forward(lk, dt):
        rates, thrust = ctrl(lk, dt)
        pitch["n"] += 1
        return ((rates[0], -0.6 if pitch["n"] <= 15 else -4.0 * lk.last["ATTITUDE"].pitch - 0.35, rates[2]),
                thrust * 1.05)

    run(ap, link, 5.0, forward, until=lambda: ap.crash is not None)
    run(ap, link, 1.1)
    assert ap.crash is not None and ap.crash.what == "obstacle" and crashes == [ap.crash]
    assert 2.4 < ap.crash.pos_enu_m[0] < 2.75  # trunk at x = 3, radius 0.3, airframe radius 0.2
    texts = [text for _, text in link.texts if "Crash detected" in text]
    assert texts and "obstacle" in texts[0]
    assert link.last["HEARTBEAT"].system_status == 6 and not link.armed()
    ap.close()


def test_positive_frd_roll_rate_rolls_right_in_ned_telemetry(cfg, link):
    # Facing north (ENU yaw pi/2 = NED heading 0): right is east, so rolling right drifts to +y NED.
    link.keep_all = True
    ap = make_ap(cfg, link, start_yaw_enu_rad=math.pi / 2)
    ctrl = offboard_takeoff(ap, link, 3.0)
    run(ap, link, 1.0, ctrl)
    assert abs(link.last["ATTITUDE"].yaw) < 0.1
    vy0 = link.last["LOCAL_POSITION_NED"].vy
    run(ap, link, 0.3, lambda lk, dt: ((0.6, 0.0, 0.0), 0.52))
    att, aq, imu = link.last["ATTITUDE"], link.last["ATTITUDE_QUATERNION"], link.last["HIGHRES_IMU"]
    assert att.roll > 0.1 and att.rollspeed > 0.3 and imu.xgyro > 0.3  # right wing down, in FRD / NED
    assert aq.q2 > 0.05 and abs(aq.q3) < 0.02  # body FRD -> NED quaternion: a positive rotation about x
    # ATTITUDE's Euler angles are those of the same tick's quaternion.
    quats = {m.time_boot_ms: m for _, m in link.msgs if m.get_type() == "ATTITUDE_QUATERNION"}
    pairs = [(quats[m.time_boot_ms], m) for _, m in link.msgs if m.get_type() == "ATTITUDE" and m.time_boot_ms in quats]
    assert len(pairs) > 10
    for q_msg, a_msg in pairs[-10:]:
        euler = quat_to_euler_zyx([q_msg.q1, q_msg.q2, q_msg.q3, q_msg.q4])
        assert euler == pytest.approx((a_msg.roll, a_msg.pitch, a_msg.yaw), abs=1e-5)
    odo = link.last["ODOMETRY"]
    assert odo.frame_id == 1 and odo.child_frame_id == 1 and odo.rollspeed > 0.3
    run(ap, link, 0.5, lambda lk, dt: ((-4.0 * (lk.last["ATTITUDE"].roll - 0.2), 0.0, 0.0), 0.53))
    assert link.last["LOCAL_POSITION_NED"].vy > vy0 + 0.3 and link.last["ODOMETRY"].vy > vy0 + 0.3
    assert ap.state.vel_enu_m_s[0] > 0.3  # east in ENU too
    ap.close()


def test_auto_land_lands_and_disarms_by_itself(cfg, link):
    ap = make_ap(cfg, link)
    offboard_takeoff(ap, link, 2.0)
    link.command(21)  # MAV_CMD_NAV_LAND: AUTO.LAND
    descent = []
    for _ in range(80):
        run(ap, link, 0.05)
        if link.last["EXTENDED_SYS_STATE"].landed_state == 4:
            descent.append(-link.last["LOCAL_POSITION_NED"].vz)
    assert descent and 0.5 <= -np.median(descent) <= 0.8  # MPC_LAND_SPEED 0.7 m/s
    run(ap, link, 6.0)
    landed, disarmed = link.text_seen("Landing detected"), link.text_seen("Disarmed by landing")
    assert len(landed) == 1 and len(disarmed) == 1 and 1.9 <= disarmed[0] - landed[0] <= 2.3  # COM_DISARM_LAND
    assert link.last["EXTENDED_SYS_STATE"].landed_state == 1 and not link.armed()
    assert link.acks[-1] == (21, ACCEPTED, 255, 190)
    assert link.mode() == MODE_OFFBOARD  # PX4 shows the last user mode again after the auto-disarm
    assert ap.crash is None and ap.state.on_ground
    ap.close()


def test_position_and_velocity_setpoints_take_off_hover_and_brake(cfg, link):
    ap = make_ap(cfg, link)
    mav = link.conn.mav
    pos_mask = 0b0000_1111_1111_1000  # use x, y, z only
    vel_mask = 0b0000_1111_1100_0111  # use vx, vy, vz only

    def position(lk, dt):
        mav.set_position_target_local_ned_send(0, 1, 1, 1, pos_mask, 0.0, 0.0, -2.0, 0, 0, 0, 0, 0, 0, 0, 0)
        return None

    def send(fn, seconds):
        for _ in range(int(seconds / 0.02)):
            link.drain(ap.time_s)
            fn(link, 0.02)
            ap.step(0.02)
        link.drain(ap.time_s)

    send(position, 1.0)
    link.set_mode(MODE_OFFBOARD)
    link.command(ARM, 1)
    send(position, 8.0)
    assert link.armed() and abs(ap.state.pos_enu_m[2] - 2.0) < 0.1 and np.linalg.norm(ap.state.pos_enu_m[:2]) < 0.1
    send(lambda lk, dt: mav.set_position_target_local_ned_send(0, 1, 1, 1, vel_mask, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0), 4.0)
    assert ap.state.vel_enu_m_s[1] == pytest.approx(1.0, abs=0.15)  # 1 m/s north = +y ENU
    send(lambda lk, dt: mav.set_position_target_local_ned_send(0, 1, 1, 1, vel_mask, 0, 0, 0, 0.0, 0, 0, 0, 0, 0, 0, 0), 3.0)
    assert np.linalg.norm(ap.state.vel_enu_m_s) < 0.15 and abs(ap.state.pos_enu_m[2] - 2.0) < 0.3
    ap.close()


def test_attitude_and_thrust_setpoint_honours_the_type_mask(cfg, link):
    from mavrl_deploy.frames import quat_from_euler_zyx

    ap = make_ap(cfg, link)
    ctrl = offboard_takeoff(ap, link, 3.0)
    run(ap, link, 0.5, ctrl)
    q = quat_from_euler_zyx(0.15, 0.0, link.last["ATTITUDE"].yaw)  # NED/FRD roll 0.15 rad at the current heading
    for _ in range(40):
        link.drain(ap.time_s)
        link.conn.mav.set_attitude_target_send(0, 1, 1, 0b0000_0111, list(q), 0, 0, 0, 0.55)  # ignore the rates
        ap.step(0.02)
    link.drain(ap.time_s)
    assert link.last["ATTITUDE"].roll == pytest.approx(0.15, abs=0.02)
    assert link.last["ATTITUDE_TARGET"].type_mask == 0
    ap.close()


def test_takeoff_command_climbs_then_holds(cfg, link):
    ap = make_ap(cfg, link)
    link.command(22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)  # NAV_TAKEOFF, default altitude
    run(ap, link, 0.1)
    assert link.acks[-1] == (22, ACCEPTED, 255, 190)
    link.command(ARM, 1)
    run(ap, link, 6.0)
    assert link.mode() == MODE_LOITER and abs(ap.state.pos_enu_m[2] - 2.5) < 0.2  # MIS_TAKEOFF_ALT
    run(ap, link, 3.0)
    assert abs(ap.state.pos_enu_m[2] - 2.5) < 0.2 and np.linalg.norm(ap.state.vel_enu_m_s) < 0.2
    assert MODE_TAKEOFF != link.mode()
    ap.close()


def test_armed_on_the_ground_without_take_off_disarms_itself(cfg, link):
    ap = make_ap(cfg, link)
    link.command(ARM, 1)
    run(ap, link, 9.0)
    assert link.armed()
    run(ap, link, 2.0)
    assert not link.armed() and link.text_seen("Disarmed by auto preflight disarming")  # COM_DISARM_PRFLT 10 s
    ap.close()


def test_other_systems_garbage_params_intervals_and_timesync(cfg, link):
    link.keep_all = True
    ap = make_ap(cfg, link)
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    junk.sendto(np.random.default_rng(0).integers(0, 256, 300, dtype=np.uint8).tobytes(), ap.listen_addr)
    other = Link(sysid=77, compid=191, gcs=False)
    other.connect(ap.listen_addr)
    other.command(512, 148)  # REQUEST_MESSAGE AUTOPILOT_VERSION
    ap.step(0.02)
    other.drain(ap.time_s)
    assert other.acks == [(512, ACCEPTED, 77, 191)] and other.counts["AUTOPILOT_VERSION"] == 1
    link.command(512, 242)  # HOME_POSITION
    link.command(4242)  # unknown command
    link.command(SET_MODE, 1, 1, 0)  # MANUAL: no RC here
    link.command(ARM, 1, target_system=9)  # not us: ignored
    link.conn.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
    link.conn.mav.command_long_send(1, 1, 511, 0, 105, 10000, 0, 0, 0, 0, 0)  # HIGHRES_IMU at 100 Hz
    link.conn.mav.timesync_send(0, 123456789)
    link.conn.mav.set_mode_send(1, 1, px4_custom_mode(*MODE_POSCTL))  # the SET_MODE message: acked as DO_SET_MODE
    link.conn.mav.command_int_send(1, 1, 0, SET_MODE, 0, 0, 1, MODE_LOITER[0], MODE_LOITER[1], 0, 0, 0, 0)
    run(ap, link, 0.1, others=(other,))
    assert link.acks == [(512, ACCEPTED, 255, 190), (4242, UNSUPPORTED, 255, 190), (SET_MODE, TEMP_REJECTED, 255, 190),
                         (511, ACCEPTED, 255, 190), (SET_MODE, ACCEPTED, 255, 190), (SET_MODE, ACCEPTED, 255, 190)]
    assert link.text_seen("Switching to Manual is currently not available")
    assert ap.mode == MODE_LOITER  # POSCTL from SET_MODE, then AUTO.LOITER from COMMAND_INT, in that order
    assert link.counts["HOME_POSITION"] >= 1 and link.last["PARAM_VALUE"].param_value == pytest.approx(1.0)
    answers = [m for _, m in link.msgs if m.get_type() == "TIMESYNC" and m.ts1 == 123456789]
    assert len(answers) == 1 and answers[0].tc1 == pytest.approx(0.07e9, abs=0.01e9)  # our clock (ns) at the answer
    n0 = link.counts["HIGHRES_IMU"]
    run(ap, link, 1.0, others=(other,))
    assert 95 <= link.counts["HIGHRES_IMU"] - n0 <= 105
    assert not link.armed()
    junk.close()
    other.close()
    ap.close()


def test_real_time_thread_serves_telemetry_and_commands(cfg, link):
    ap = SimAutopilot(cfg, listen=("127.0.0.1", 0), send_to=("127.0.0.1", link.port))
    ap.start()
    try:
        deadline = time.monotonic() + 10.0
        while not ("HEARTBEAT" in link.last and "ATTITUDE" in link.last) and time.monotonic() < deadline:
            time.sleep(0.01)
            link.drain(ap.time_s)
        link.set_mode(MODE_POSCTL)
        while not link.acks and time.monotonic() < deadline:
            time.sleep(0.01)
            link.drain(ap.time_s)
    finally:
        ap.stop()
    assert link.acks == [(SET_MODE, ACCEPTED, 255, 190)] and ap.mode == MODE_POSCTL and ap.time_s > 0.0
    ap.close()


# --- the tlog comparison ----------------------------------------------------------------------------------------


def read_tlog():
    conn = mavutil.mavlink_connection(str(TLOG), dialect="common")
    counts, heartbeats, acks, texts, sources, odometry = Counter(), set(), [], set(), set(), set()
    t0 = t1 = None
    chunks = defaultdict(list)
    while (m := conn.recv_match()) is not None:
        kind = m.get_type()
        if kind.startswith("UNKNOWN") or kind == "BAD_DATA":
            continue
        t1 = m._timestamp
        t0 = t1 if t0 is None else t0
        counts[kind] += 1
        sources.add((m.get_srcSystem(), m.get_srcComponent()))
        if kind == "HEARTBEAT":
            heartbeats.add((m.type, m.autopilot, m.base_mode, m.custom_mode, m.system_status, m.mavlink_version))
        elif kind == "COMMAND_ACK":
            acks.append((m.command, m.result, m.target_system))
        elif kind == "ODOMETRY":
            odometry.add((m.frame_id, m.child_frame_id))
        elif kind == "STATUSTEXT":
            text = m.text.rstrip("\x00")
            if len(text) == 50:
                chunks[m.id].append(text)
            else:
                texts.add(("".join(chunks.pop(m.id, [])) + text).strip())
    return {k: v / (t1 - t0) for k, v in counts.items()}, heartbeats, acks, texts, sources, odometry


def test_telemetry_matches_the_px4_tlog(cfg, link):
    """Replay the tlog's session against the sim (same commands, same order) and compare what comes back."""
    px4_rates, px4_heartbeats, px4_acks, px4_texts, px4_sources, px4_odometry = read_tlog()
    link.keep_all = True
    ap = make_ap(cfg, link)

    def zero(lk, dt):
        return (0.0, 0.0, 0.0), 0.0

    link.command(512, 148)                          # 5.1 s: REQUEST_MESSAGE AUTOPILOT_VERSION (twice)
    link.command(512, 148)
    link.set_mode(MODE_OFFBOARD)                    # 5.2 s: OFFBOARD without setpoints: accepted
    run(ap, link, 2.0)
    link.command(ARM, 1)                            # 7.7 s: arming refused
    run(ap, link, 1.5)
    link.set_mode(MODE_LOITER)                      # 9.3 s: back to hold
    run(ap, link, 1.5, zero)                        # 1.5 s of setpoints
    link.set_mode(MODE_OFFBOARD)                    # 11.5 s: OFFBOARD accepted (held long enough for a heartbeat)
    run(ap, link, 1.2, zero)
    link.command(ARM, 1)                            # 12.3 s: armed
    run(ap, link, 1.0, zero)
    ctrl = HoverController(3.0, cfg.airframe.hover_thrust)
    run(ap, link, 8.0, ctrl)                        # climb and hover
    link.command(ARM, 0)                            # 42.6 s: disarm refused in the air
    run(ap, link, 3.0, ctrl)
    run(ap, link, 2.0)                              # 47 s: setpoints stop -> failsafe -> POSCTL
    link.set_mode(MODE_OFFBOARD)                    # 50.4 s: refused without setpoints
    run(ap, link, 1.2)
    link.set_mode(MODE_LAND)                        # 51.6 s: AUTO.LAND, lands, disarms
    run(ap, link, 10.0)
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    junk.sendto(bytes(range(256)) * 2, ap.listen_addr)
    other = Link(sysid=77, compid=191, gcs=False)
    other.connect(ap.listen_addr)
    other.command(512, 148)
    link.command(512, 148)                          # 69.5 s: sysid 77 and the GCS ask again
    run(ap, link, 2.0, others=(other,))
    duration = ap.time_s - 0.05
    counts = Counter(m.get_type() for _, m in link.msgs)

    # Ids: everything from system 1, component 1, the same HEARTBEAT identity, ODOMETRY frame ids.
    assert {(m.get_srcSystem(), m.get_srcComponent()) for _, m in link.msgs} == px4_sources == {(1, 1)}
    hb = {(m.type, m.autopilot, m.base_mode, m.custom_mode, m.system_status, m.mavlink_version)
          for _, m in link.msgs if m.get_type() == "HEARTBEAT"}
    # Mode encoding: the same (type, autopilot, base_mode, custom_mode, system_status) for every state PX4 went through.
    assert hb == px4_heartbeats
    assert {(m.frame_id, m.child_frame_id) for _, m in link.msgs if m.get_type() == "ODOMETRY"} == px4_odometry
    # The same answers to the same commands (to each sender), and the same event texts.
    assert [(c, r) for c, r, to, _ in link.acks] == [(c, r) for c, r, to in px4_acks if to == 255]
    assert [(c, r) for c, r, to, _ in other.acks] == [(c, r) for c, r, to in px4_acks if to == 77]
    assert {text for _, text in link.texts} == px4_texts

    # Message set: what we stream is a subset of what PX4 sent, and covers what a companion needs.
    events = {"COMMAND_ACK", "STATUSTEXT", "AUTOPILOT_VERSION"}  # answers, not streams: no rate to compare
    streamed = set(counts) - events
    assert streamed <= set(px4_rates)
    needed = {"HEARTBEAT", "ATTITUDE", "ATTITUDE_QUATERNION", "HIGHRES_IMU", "LOCAL_POSITION_NED", "ODOMETRY",
              "GLOBAL_POSITION_INT", "TIMESYNC", "SYS_STATUS", "EXTENDED_SYS_STATE", "HOME_POSITION", "ALTITUDE",
              "VFR_HUD", "BATTERY_STATUS", "ATTITUDE_TARGET"}
    assert needed <= streamed
    assert {k for k in counts if k not in px4_rates} == set()
    # Rates within a factor of two of PX4's.
    for kind in sorted(streamed):
        ratio = (counts[kind] / duration) / px4_rates[kind]
        assert 0.5 <= ratio <= 2.0, f"{kind}: {counts[kind] / duration:.2f} Hz here, {px4_rates[kind]:.2f} Hz on PX4"
    assert other.acks == [(512, ACCEPTED, 77, 191)] and other.counts["STATUSTEXT"] == 0
    junk.close()
    other.close()
    ap.close()
