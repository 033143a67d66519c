"""A PX4-like MAVLink 2 autopilot over UDP that flies the simulated quadrotor, in real time or in lockstep.

Towards a companion computer it behaves like PX4 SITL as observed (docs/px4.md) and
recorded in tests/fixtures/px4_sih_companion.tlog:

Link and identity
- listens on UDP 14580 and sends to 127.0.0.1:14540 (PX4's onboard link), both overridable; it also
  answers every address it hears from. System 1, component 1, MAVLink 2 (common dialect).
- HEARTBEAT 1 Hz: type 2 (quadrotor), autopilot 12 (PX4), base_mode as PX4 builds it (bit 0 custom mode,
  bit 7 armed, plus 64|16 for POSCTL and 16|8|4 for AUTO modes), custom_mode = main << 16 | sub << 24,
  system_status 3 standby / 0 not ready to arm / 4 active / 5 critical (failsafe) / 6 emergency (crashed).
- telemetry (PX4 "onboard" stream rates): ATTITUDE 2x and ATTITUDE_QUATERNION, HIGHRES_IMU,
  GLOBAL_POSITION_INT 1x `[sim] telemetry_rate_hz` (50-250 Hz); LOCAL_POSITION_NED and ODOMETRY
  (frame_id = child_frame_id = 1, MAV_FRAME_LOCAL_NED: velocity in NED) 30 Hz; TIMESYNC, ALTITUDE,
  VFR_HUD, ATTITUDE_TARGET 10 Hz; SYS_STATUS (draining battery) and EXTENDED_SYS_STATE (landed state)
  5 Hz; HOME_POSITION and BATTERY_STATUS 0.5 Hz. SET_MESSAGE_INTERVAL changes a rate; REQUEST_MESSAGE
  answers at once (AUTOPILOT_VERSION, HOME_POSITION, any streamed message).
- TIMESYNC: it sends requests (tc1 = 0, ts1 = its clock in ns) and answers a peer's request with
  tc1 = its clock, ts1 = the peer's ts1.
- STATUSTEXT goes only to links that have sent a ground-station heartbeat (MAV_TYPE_GCS), split in
  50-character chunks with PX4's id / chunk_seq numbering.
- every COMMAND_LONG / COMMAND_INT / SET_MODE addressed to system 1 (or 0) is answered by COMMAND_ACK to
  the sender's system and component, whatever its system id; unparseable bytes are skipped and counted
  (`bad_data`).
- a field no PX4 would act on is refused as PX4 refuses it, and never reaches the vehicle: a command whose
  mode, message id or interval is NaN, infinite or out of range is DENIED; a PARAM_SET of NaN or inf keeps
  the value and answers PARAM_VALUE with it; an offboard setpoint with an infinite or huge position,
  velocity, acceleration or yaw (beyond SETPOINT_LIMITS; NaN stays PX4's "not set") is ignored like one
  never sent (`setpoints_rejected`). A message whose handling still raises is dropped and counted
  (`handler_errors`), and a step that raises is counted (`step_errors`): the real-time thread never dies.
- MAVLink 2 signing (optional, `signing_key` = the 32-byte secret): everything sent is signed; an incoming
  message that is unsigned, wrongly signed or replayed (timestamp not newer than its stream's last) is
  dropped and counted (`signature_rejected`), and a sender gets telemetry only after one message of it
  passed. The signature is checked before the stream's timestamp advances, so a forged packet cannot
  push a genuine stream's timestamp ahead and lock it out (pymavlink's own check updates it first).

Modes and arming (PX4 main/sub): POSCTL (3,0) and AUTO.LOITER (4,3) hold position (after braking);
AUTO.TAKEOFF (4,2) climbs to MIS_TAKEOFF_ALT (or param7 AMSL) at MPC_TKO_SPEED and then holds;
AUTO.LAND (4,6) descends at MPC_LAND_SPEED, reports "Landing detected" and disarms COM_DISARM_LAND
after touchdown ("Disarmed by landing"), then shows the last mode the user chose before (PX4's
mode-after-disarm); OFFBOARD (6,0) follows SET_ATTITUDE_TARGET (type_mask 128: FRD body rates + thrust
0..1; otherwise attitude quaternion + thrust, honouring the ignore bits) or SET_POSITION_TARGET_LOCAL_NED
(position / velocity / acceleration per axis, yaw or yaw rate; MAV_FRAME_LOCAL_NED or BODY_NED).
- OFFBOARD while disarmed is accepted without setpoints, but arming then is TEMPORARILY_REJECTED ("Arming
  denied: Resolve system health failures first") until setpoints arrive; in the air OFFBOARD without a
  fresh setpoint stream is rejected ("Switching to Offboard is currently not available").
- a setpoint is fresh for COM_OF_LOSS_T; when it goes stale in OFFBOARD while armed: "Failsafe
  activated", mode COM_OBL_RC_ACT (0 POSCTL, 4 AUTO.LAND, 5 AUTO.LOITER) holding position, still armed,
  system_status 5 until the user picks a mode.
- disarm in the air is TEMPORARILY_REJECTED ("Disarming denied: not landed") unless forced
  (param2 = 21196); armed on the ground without a take-off it disarms after COM_DISARM_PRFLT.
- a crash (quadrotor contact with the ground at speed or with an obstacle) cuts the motors, disarms, sends
  "Crash detected: ..." (severity EMERGENCY), and shows system_status 6 until `reset`.
- PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET on the parameters below (INT32 values carry the
  integer's bytes in the float field, as PX4 does).

PX4 parameters emulated (defaults as PX4; see `PX4_PARAMS`): COM_OF_LOSS_T, COM_OBL_RC_ACT,
COM_DISARM_LAND, COM_DISARM_PRFLT, MIS_TAKEOFF_ALT, MPC_TKO_SPEED, MPC_LAND_SPEED, MPC_THR_HOVER,
MPC_XY_P, MPC_Z_P, MPC_XY_VEL_P_ACC, MPC_XY_VEL_I_ACC, MPC_Z_VEL_P_ACC, MPC_Z_VEL_I_ACC, MPC_XY_VEL_MAX,
MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN, MPC_TILTMAX_AIR, MC_ROLL_P, MC_PITCH_P, MC_YAW_P, MC_ROLLRATE_MAX,
MC_PITCHRATE_MAX, MC_YAWRATE_MAX, MAV_SYS_ID, MAV_COMP_ID, MAV_TYPE.

Deviations from a real PX4, on purpose: the state estimate is the true state (no EKF warm-up, LOCAL_POSITION_NED
reads 0 on the ground); the local NED origin is the world ENU origin (so world maps and telemetry share
coordinates; HOME_POSITION is the start point); POSCTL without RC holds position instead of sinking.

Time: the sim clock starts at 0 at boot (time_boot_ms). `step(dt_s)` advances it in lockstep (and a
ManualClock passed in with it); `run(stop_event, speed)` / `start()` pace it against a real clock in its
own thread. Each CONTROL_RATE_HZ tick reads UDP input, runs the mode's controller, integrates the
quadrotor and sends the telemetry that is due; messages due on one tick share one state conversion.
In-process (no MAVLink) callers can use `arm()`, `disarm()`, `set_mode((main, sub))` (the same checks as
the commands) and read `state`, `mode`, `armed`, `crash`, `statustexts`.
"""

from __future__ import annotations

import math
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from mavrl_deploy.clock import Clock, ManualClock, MonotonicClock
from mavrl_deploy.config import DroneConfig
from mavrl_deploy.frames import (
    enu_to_ned,
    flu_to_frd,
    ned_to_enu,
    quat_flu_enu_to_frd_ned,
    quat_frd_ned_to_flu_enu,
    quat_from_yaw_enu,
    rates_flu_to_frd,
    rates_frd_to_flu,
    yaw_from_quat_enu_flu,
    yaw_ned_to_enu,
)
from mavrl_deploy.mavlink.signing import check_signature_strict
from sim_bridge.quadrotor import GRAVITY_M_S2, CrashReport, Quadrotor, newton_to_thrust_norm

DEFAULT_LISTEN = ("127.0.0.1", 14580)
DEFAULT_SEND_TO = ("127.0.0.1", 14540)
SYSTEM_ID = 1
COMPONENT_ID = 1
CONTROL_RATE_HZ = 250.0          # PX4 runs attitude/rate control at 250 Hz+ on the gyro; we tick the autopilot at 250
FORCE_MAGIC = 21196              # MAV_CMD_COMPONENT_ARM_DISARM param2 that forces (PX4, ArduPilot)

# PX4 main modes / AUTO sub modes (px4_custom_mode.h).
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND = 2, 3, 4, 5, 6
MODE_POSCTL = (MAIN_POSCTL, 0)
MODE_OFFBOARD = (MAIN_OFFBOARD, 0)
MODE_LOITER = (MAIN_AUTO, SUB_LOITER)
MODE_TAKEOFF = (MAIN_AUTO, SUB_TAKEOFF)
MODE_LAND = (MAIN_AUTO, SUB_LAND)
SUPPORTED_MODES = (MODE_POSCTL, MODE_OFFBOARD, MODE_LOITER, MODE_TAKEOFF, MODE_LAND)
MODE_NAMES = {(MAIN_MANUAL, 0): "Manual", (MAIN_ALTCTL, 0): "Altitude", MODE_POSCTL: "Position",
              (MAIN_ACRO, 0): "Acro", MODE_OFFBOARD: "Offboard", (MAIN_STABILIZED, 0): "Stabilized",
              MODE_TAKEOFF: "Takeoff", MODE_LOITER: "Hold", (MAIN_AUTO, SUB_MISSION): "Mission",
              (MAIN_AUTO, SUB_RTL): "Return", MODE_LAND: "Land"}
# Modes PX4 does not return to after an auto-disarm (UserModeIntention: "not restorable after disarm").
_NOT_RESTORED_AFTER_DISARM = (MODE_TAKEOFF, MODE_LAND, (MAIN_AUTO, SUB_RTL))

# MAV_LANDED_STATE
LANDED_UNDEFINED, LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 0, 1, 2, 3, 4
# MAV_STATE
STATE_UNINIT, STATE_STANDBY, STATE_ACTIVE, STATE_CRITICAL, STATE_EMERGENCY = 0, 3, 4, 5, 6

# PX4 SITL's default home (Zurich), used for GLOBAL_POSITION_INT / HOME_POSITION.
HOME_LAT_DEG, HOME_LON_DEG, HOME_ALT_AMSL_M = 47.397742, 8.545594, 488.0
EARTH_RADIUS_M = 6_378_137.0
# Earth magnetic field at the home point, NED, gauss (what SIH reports at rest).
MAG_NED_GAUSS = (0.21, 0.017, 0.42)
# From the tlog's SYS_STATUS / AUTOPILOT_VERSION, so tools see the same capabilities and sensor flags.
PX4_SENSORS_PRESENT, PX4_SENSORS_ENABLED, PX4_SENSORS_HEALTH = 16793645, 16859181, 857786431
PX4_CAPABILITIES, PX4_FLIGHT_SW_VERSION, PX4_OS_SW_VERSION = 59647, 17694848, 101854463

# Land detector (PX4 land_detector, simplified): on the ground this long -> landed; airborne this long -> flying.
LAND_DETECT_TIME_S = 0.5
TAKEOFF_DETECT_TIME_S = 0.3
# Hold modes brake to below this speed before latching the hold point (PX4's braking in position mode).
HOLD_LATCH_SPEED_M_S = 0.3
# Battery: 5-inch quad on a 4S LiPo draws ~10 A at hover (~1.3 A/N plus electronics).
BATTERY_AMPS_PER_NEWTON = 1.2
BATTERY_IDLE_AMPS = 0.4
CELL_FULL_V, CELL_EMPTY_V, CELL_RESISTANCE_OHM = 4.2, 3.5, 0.006
# MAVLink 2 signing: 32-byte secret; timestamps count 10 us since 2015-01-01 (mavlink.io message signing).
SIGNING_KEY_BYTES = 32
SIGNING_EPOCH_UNIX_S = 1420070400


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 custom_mode: main mode in bits 16-23, sub mode in bits 24-31."""
    return ((main & 0xFF) << 16) | ((sub & 0xFF) << 24)


def decode_px4_custom_mode(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 custom_mode."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def px4_base_mode(main: int, armed: bool) -> int:
    """HEARTBEAT base_mode as PX4 builds it (observed: 29 hold disarmed, 129 offboard armed, 209 position armed)."""
    base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    if main in (MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_ACRO, MAIN_STABILIZED):
        base |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
    elif main == MAIN_AUTO:
        base |= (mavlink.MAV_MODE_FLAG_AUTO_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
                 | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED)
    return base


def px4_mode_name(mode: tuple[int, int]) -> str:
    return MODE_NAMES.get(tuple(mode), f"mode {mode[0]}/{mode[1]}")


@dataclass(frozen=True)
class ParamSpec:
    """One emulated PX4 parameter."""

    default: float
    is_int: bool
    doc: str


def _px4_params(cfg: DroneConfig) -> dict[str, ParamSpec]:
    af = cfg.airframe
    return {
        "COM_OF_LOSS_T": ParamSpec(1.0, False, "offboard setpoints older than this (s) are lost"),
        "COM_OBL_RC_ACT": ParamSpec(0, True, "offboard-loss action: 0 position, 4 land, 5 hold"),
        "COM_DISARM_LAND": ParamSpec(2.0, False, "auto-disarm this long (s) after landing"),
        "COM_DISARM_PRFLT": ParamSpec(10.0, False, "auto-disarm this long (s) after arming without take-off"),
        "MIS_TAKEOFF_ALT": ParamSpec(2.5, False, "take-off altitude above home (m)"),
        "MPC_TKO_SPEED": ParamSpec(1.5, False, "take-off climb speed (m/s)"),
        "MPC_LAND_SPEED": ParamSpec(0.7, False, "landing descent speed (m/s)"),
        "MPC_THR_HOVER": ParamSpec(af.hover_thrust, False, "normalised hover thrust"),
        "MPC_XY_P": ParamSpec(0.95, False, "horizontal position gain (1/s)"),
        "MPC_Z_P": ParamSpec(1.0, False, "vertical position gain (1/s)"),
        "MPC_XY_VEL_P_ACC": ParamSpec(1.8, False, "horizontal velocity P (1/s)"),
        "MPC_XY_VEL_I_ACC": ParamSpec(0.4, False, "horizontal velocity I (1/s^2)"),
        "MPC_Z_VEL_P_ACC": ParamSpec(4.0, False, "vertical velocity P (1/s)"),
        "MPC_Z_VEL_I_ACC": ParamSpec(2.0, False, "vertical velocity I (1/s^2)"),
        "MPC_XY_VEL_MAX": ParamSpec(12.0, False, "horizontal speed limit (m/s)"),
        "MPC_Z_VEL_MAX_UP": ParamSpec(3.0, False, "climb speed limit (m/s)"),
        "MPC_Z_VEL_MAX_DN": ParamSpec(1.5, False, "descent speed limit (m/s)"),
        "MPC_TILTMAX_AIR": ParamSpec(af.max_tilt_deg, False, "tilt limit (deg)"),
        "MC_ROLL_P": ParamSpec(6.5, False, "roll attitude gain (1/s)"),
        "MC_PITCH_P": ParamSpec(6.5, False, "pitch attitude gain (1/s)"),
        "MC_YAW_P": ParamSpec(2.8, False, "yaw attitude gain (1/s)"),
        "MC_ROLLRATE_MAX": ParamSpec(math.degrees(af.max_rate_rad_s), False, "roll rate limit (deg/s)"),
        "MC_PITCHRATE_MAX": ParamSpec(math.degrees(af.max_rate_rad_s), False, "pitch rate limit (deg/s)"),
        "MC_YAWRATE_MAX": ParamSpec(math.degrees(af.max_yaw_rate_rad_s), False, "yaw rate limit (deg/s)"),
        "MAV_SYS_ID": ParamSpec(SYSTEM_ID, True, "system id (read-only here)"),
        "MAV_COMP_ID": ParamSpec(COMPONENT_ID, True, "component id (read-only here)"),
        "MAV_TYPE": ParamSpec(mavlink.MAV_TYPE_QUADROTOR, True, "vehicle type (read-only here)"),
    }


_READ_ONLY_PARAMS = ("MAV_SYS_ID", "MAV_COMP_ID", "MAV_TYPE", "MPC_THR_HOVER")


# The largest MAVLink 2 message id (24 bits).
MAX_MSG_ID = (1 << 24) - 1
# An offboard position/velocity setpoint field beyond these is not a setpoint (a local frame spans kilometres; no
# multirotor flies 1 km/s): the message is ignored, as one whose fields PX4 finds invalid.
SETPOINT_LIMITS = {"pos_m": 1.0e5, "vel_m_s": 1.0e3, "acc_m_s2": 1.0e3, "yaw_rad": 1.0e3}


def _whole(value: float, high: int) -> int | None:
    """A command parameter as the integer it carries (enum, id), or None when it is NaN, infinite or outside
    [0, high] (PX4 DENIES such a command)."""
    if not math.isfinite(value) or not 0.0 <= value <= high:
        return None
    return int(value)


def int_param_to_float(value: int) -> float:
    """PX4's byte-wise INT32 encoding in PARAM_VALUE / PARAM_SET: the int's 4 bytes read as a float."""
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def float_to_int_param(value: float) -> int:
    return struct.unpack("<i", struct.pack("<f", float(value)))[0]


def _quat_from_axes(x_b, y_b, z_b) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the rotation whose columns are the body axes (Shepperd), on floats for the per-tick path."""
    m00, m10, m20 = x_b
    m01, m11, m21 = y_b
    m02, m12, m22 = z_b
    tr = m00 + m11 + m22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(1.0 + m00 - m11 - m22)
        q = ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
    elif m11 > m22:
        s = 2.0 * math.sqrt(1.0 + m11 - m00 - m22)
        q = ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
    else:
        s = 2.0 * math.sqrt(1.0 + m22 - m00 - m11)
        q = ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)
    return q if q[0] >= 0.0 else (-q[0], -q[1], -q[2], -q[3])


# frames.py's world and body maps as matrices (v_ned = M v_enu, v_frd = M v_flu), evaluated from frames.py
# itself so that it stays the one definition of the frames.
_M_ENU_NED = tuple(tuple(row) for row in enu_to_ned(np.eye(3)).T.tolist())
_M_FLU_FRD = tuple(tuple(row) for row in flu_to_frd(np.eye(3)).T.tolist())
_M_FRD_FLU = tuple(tuple(row) for row in rates_frd_to_flu(np.eye(3)).T.tolist())


def _apply(m, v) -> list[float]:
    return [m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2], m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
            m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2]]


@dataclass(frozen=True)
class _Telemetry:
    """One tick's state in MAVLink frames (NED / FRD), shared by every message sent in that tick."""

    boot_ms: int
    boot_us: int
    q_ned_frd: list
    euler_ned_frd: tuple
    rates_frd: list
    accel_frd: list
    pos_ned: list
    vel_ned: list
    heading_deg: float
    height_m: float
    pos_enu: np.ndarray
    speed_xy_m_s: float
    climb_m_s: float


# ODOMETRY covariances: upper-right triangle of the 6x6, NaN off the diagonal (as PX4 sends them).
_ODOMETRY_POSE_COV = [math.nan] * 21
_ODOMETRY_VEL_COV = [math.nan] * 21
for _i, _var in zip((0, 6, 11, 15, 18, 20), (0.01, 0.01, 0.01, 1e-4, 1e-4, 1e-3), strict=True):
    _ODOMETRY_POSE_COV[_i] = _var
    _ODOMETRY_VEL_COV[_i] = _var


class _SigningMAVLink(mavlink.MAVLink):
    """pymavlink's parser with the signature checked before the replay timestamp is recorded."""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:  # noqa: N803
        return check_signature_strict(self.signing, msgbuf, srcSystem, srcComponent)


def _make_signing(key: bytes):
    """One signing state for our sender and every peer's parser (MAVLink: the timestamp we send is the
    newest we have seen or made)."""
    if not isinstance(key, (bytes, bytearray)) or len(key) != SIGNING_KEY_BYTES:
        size = len(key) if isinstance(key, (bytes, bytearray)) else type(key).__name__
        raise ValueError(f"sim autopilot: the MAVLink signing key must be {SIGNING_KEY_BYTES} bytes (got {size})")
    signing = mavlink.MAVLinkSigning()
    signing.secret_key = bytes(key)
    signing.sign_outgoing = True
    signing.allow_unsigned_callback = None
    signing.timestamp = int((max(time.time(), SIGNING_EPOCH_UNIX_S) - SIGNING_EPOCH_UNIX_S) * 100_000)
    return signing


@dataclass
class _Peer:
    addr: tuple[str, int]
    parser: mavlink.MAVLink
    is_gcs: bool = False
    last_heard_s: float = -1.0
    authenticated: bool = False     # signing on: at least one message from it passed the signature check


@dataclass
class _Stream:
    msg_id: int
    period_s: float
    default_period_s: float
    next_s: float
    build: Callable[[], object]


@dataclass
class _Setpoint:
    """The last offboard setpoint, already in ENU/FLU."""

    kind: str                                  # "rates", "attitude", "posvel"
    t_s: float
    rates_flu_rad_s: tuple | None = None       # rates mode; attitude mode: feed-forward (NaN = none)
    thrust_norm: float = 0.0
    q_enu_flu: tuple | None = None
    pos_enu_m: tuple | None = None             # NaN per axis = not controlled
    vel_enu_m_s: tuple | None = None
    acc_enu_m_s2: tuple | None = None
    yaw_enu_rad: float = math.nan
    yaw_rate_enu_rad_s: float = math.nan
    type_mask: int = 0


class SimAutopilot:
    """PX4-like autopilot: MAVLink over UDP in front, the simulated quadrotor behind.

    Lockstep: call `step(dt_s)`; everything (UDP input, control, physics, telemetry) happens inside it.
    Real time: `run(stop_event, speed)` (or `start()` / `stop()` for a thread) calls `step` at
    CONTROL_RATE_HZ against `clock`.
    """

    def __init__(self, config: DroneConfig, world=None, clock: Clock | None = None,
                 listen: tuple[str, int] = DEFAULT_LISTEN, send_to: tuple[str, int] | None = DEFAULT_SEND_TO,
                 start_enu_m=None, start_yaw_enu_rad: float = 0.0, seed: int | None = None,
                 on_crash: Callable[[CrashReport], None] | None = None,
                 on_statustext: Callable[[int, str], None] | None = None,
                 signing_key: bytes | None = None) -> None:
        self.config = config
        self.world = world
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self.on_crash = on_crash
        self.on_statustext = on_statustext
        sim = config.sim
        self.quad = Quadrotor(config.airframe, world, seed=sim.seed if seed is None else seed,
                              physics_rate_hz=sim.physics_rate_hz, gust_std_m_s2=sim.gust_std_m_s2)
        self._pdt = self.quad.physics_dt_s
        self._steps_per_tick = max(1, int(round(sim.physics_rate_hz / CONTROL_RATE_HZ)))
        self._specs = _px4_params(config)
        self.params: dict[str, float] = {k: float(v.default) for k, v in self._specs.items()}
        self._rng = np.random.default_rng(sim.seed if seed is None else seed)
        self._mav = mavlink.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
        self._signing = _make_signing(signing_key) if signing_key is not None else None
        if self._signing is not None:
            self._mav.signing = self._signing
        self.bad_data = 0               # datagrams or frames that did not parse (garbage, CRC, length)
        self.signature_rejected = 0     # unsigned, wrongly signed or replayed messages while signing is on
        self.setpoints_rejected = 0     # offboard setpoints with an infinite or out-of-range field (ignored)
        self.handler_errors = 0         # messages whose handling raised (dropped; the autopilot serves on)
        self.step_errors = 0            # real-time steps that raised (counted; the thread goes on)
        self.last_error = ""
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind(listen)
        except OSError as exc:
            self._sock.close()
            raise OSError(f"sim autopilot: cannot listen on UDP {listen[0]}:{listen[1]}: {exc.strerror} "
                          "(is PX4 SITL or another `mavrl sim` running? pick another port)") from exc
        self._sock.setblocking(False)
        self.listen_addr: tuple[str, int] = self._sock.getsockname()
        self.send_to = tuple(send_to) if send_to is not None else None
        self._peers: dict[tuple[str, int], _Peer] = {}
        if self.send_to is not None:
            self._peer(self.send_to)
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop_event: threading.Event | None = None
        self.overruns = 0
        self.max_overrun_s = 0.0
        if start_enu_m is None:
            start_enu_m = getattr(world, "start_enu_m", (0.0, 0.0, 0.0)) if world is not None else (0.0, 0.0, 0.0)
        self.reset(start_enu_m, start_yaw_enu_rad)

    @property
    def signing(self) -> bool:
        """MAVLink 2 signing is on (the key itself is never exposed)."""
        return self._signing is not None

    def __repr__(self) -> str:
        return f"SimAutopilot(listen={self.listen_addr}, send_to={self.send_to}, signing={self.signing})"

    # --- lifecycle ------------------------------------------------------------------------------

    def reset(self, start_enu_m, yaw_enu_rad: float = 0.0) -> None:
        """Reboot: disarmed on the ground at start_enu_m (its z is ignored), AUTO.LOITER, full battery."""
        start = np.asarray(start_enu_m, dtype=float).reshape(3)
        self.quad.reset((start[0], start[1], 0.0), yaw_enu_rad=yaw_enu_rad, on_ground=True)
        self._n_phys = 0
        self._t_goal_s = 0.0
        self.home_enu_m = np.array([start[0], start[1], 0.0])
        self.home_yaw_enu_rad = float(yaw_enu_rad)
        self.mode: tuple[int, int] = MODE_LOITER
        self._mode_after_disarm: tuple[int, int] = MODE_LOITER
        self.armed = False
        self.failsafe = False
        self.crash: CrashReport | None = None
        self.landed_state = LANDED_ON_GROUND
        self._ground_since_s: float | None = 0.0
        self._air_since_s: float | None = None
        self._landed_since_s = 0.0
        self._armed_at_s = 0.0
        self._took_off_since_arm = False
        self._setpoint: _Setpoint | None = None
        self._hold_pos: np.ndarray | None = None
        self._hold_yaw = float(yaw_enu_rad)
        self._takeoff_xy = tuple(self.home_enu_m[:2].tolist())
        self._vel_int = [0.0, 0.0, 0.0]
        self._takeoff_alt_m = self.params["MIS_TAKEOFF_ALT"]
        self._rates_sp_flu = (0.0, 0.0, 0.0)
        self._thrust_sp = 0.0
        self._q_sp = tuple(quat_from_yaw_enu(yaw_enu_rad).tolist())
        self._att_target_mask = 0
        self._battery_used_mah = 0.0
        self._statustext_id = 0
        self._imu_last_vel = np.zeros(3)
        self.statustexts: list[tuple[float, int, str]] = []
        self._telem: _Telemetry | None = None
        self._telem_state = None
        self._streams = self._make_streams()
        self._grid_next_s = 0.0
        self._update_grid()

    def close(self) -> None:
        self.stop()
        self._sock.close()

    def __enter__(self) -> SimAutopilot:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def time_s(self) -> float:
        """Sim time since boot."""
        return self._n_phys * self._pdt

    @property
    def state(self):
        """The vehicle's true state (QuadState); safe to read from another thread while `run` steps."""
        with self._lock:
            return self.quad.state

    # --- lockstep --------------------------------------------------------------------------------

    def step(self, dt_s: float) -> None:
        """Advance the simulation by dt_s: read UDP input, control, integrate, send due telemetry."""
        if not (dt_s >= 0.0 and math.isfinite(dt_s)):
            raise ValueError(f"SimAutopilot.step: dt_s = {dt_s}; expected a finite duration >= 0")
        with self._lock:
            self._t_goal_s += dt_s
            n_goal = int(round(self._t_goal_s / self._pdt))
            while self._n_phys < n_goal:
                k = min(self._steps_per_tick, n_goal - self._n_phys)
                self._receive()
                rates, thrust = self._control(k * self._pdt)
                self.quad.step_flu(rates, thrust, k * self._pdt)
                self._n_phys += k
                self._after_physics(k * self._pdt)
                self._send_due()
            if isinstance(self.clock, ManualClock):
                self.clock.sleep_until(self.time_s)

    def advance_to(self, t_s: float) -> None:
        """Lockstep until sim time t_s (to the nearest physics step); no-op if already there."""
        self.step(max(t_s - self._t_goal_s, 0.0))

    def poll(self) -> None:
        """Read and answer pending UDP input without advancing time."""
        with self._lock:
            self._receive()

    # --- real time -------------------------------------------------------------------------------

    def run(self, stop_event: threading.Event, speed: float = 1.0) -> None:
        """Run against `clock` at `speed` x real time until stop_event is set (overruns counted, not fatal)."""
        if not (speed > 0.0 and math.isfinite(speed)):
            raise ValueError(f"SimAutopilot.run: speed = {speed}; expected > 0")
        tick_s = self._steps_per_tick * self._pdt
        next_wall = self.clock.now()
        while not stop_event.is_set():
            try:
                self.step(tick_s)
            except Exception as exc:  # noqa: BLE001 - a bug must not silence the autopilot for good
                self.step_errors += 1
                self.last_error = f"step: {type(exc).__name__}: {exc}"
            next_wall += tick_s / speed
            late = self.clock.now() - next_wall
            if late > tick_s / speed:  # more than a whole tick behind (sleep jitter below that is normal)
                self.overruns += 1
                self.max_overrun_s = max(self.max_overrun_s, late)
                if late > 0.25:  # far behind (a stall): resynchronise instead of racing to catch up
                    next_wall = self.clock.now()
            self.clock.sleep_until(next_wall)

    def start(self, speed: float = 1.0) -> None:
        """Run in a daemon thread (real time)."""
        if self._thread is not None:
            raise RuntimeError("SimAutopilot.start: already running")
        self._stop_event = threading.Event()
        self._thread = threading.Thread(target=self.run, args=(self._stop_event, speed), name="sim-autopilot",
                                        daemon=True)
        self._thread.start()

    def stop(self) -> None:
        if self._thread is not None and self._stop_event is not None:
            self._stop_event.set()
            self._thread.join(timeout=5.0)
        self._thread = None
        self._stop_event = None

    # --- UDP -------------------------------------------------------------------------------------

    def _peer(self, addr: tuple[str, int]) -> _Peer:
        peer = self._peers.get(addr)
        if peer is None:
            if len(self._peers) >= 32:  # forget the stalest talker rather than grow without bound
                stale = min((p for p in self._peers.values() if p.addr != self.send_to), key=lambda p: p.last_heard_s)
                del self._peers[stale.addr]
            if self._signing is not None:
                parser = _SigningMAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
                parser.signing = self._signing
            else:
                parser = mavlink.MAVLink(None, srcSystem=SYSTEM_ID, srcComponent=COMPONENT_ID)
            parser.robust_parsing = True
            peer = _Peer(addr, parser, authenticated=self._signing is None or addr == self.send_to)
            self._peers[addr] = peer
        return peer

    def _receive(self) -> None:
        while True:
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ICMP port unreachable from an earlier send, reported here on some systems
                continue
            peer = self._peer(addr)
            peer.last_heard_s = self.time_s
            try:
                msgs = peer.parser.parse_buffer(data) or []
            except Exception:  # noqa: BLE001 - pymavlink raises plain Exception on garbage; PX4 ignores it
                self.bad_data += 1
                continue
            for msg in msgs:
                if isinstance(msg, mavlink.MAVLink_bad_data):
                    if "signature" in str(getattr(msg, "reason", "")).lower():
                        self.signature_rejected += 1
                    else:
                        self.bad_data += 1
                    continue
                if isinstance(msg, mavlink.MAVLink_unknown):
                    # An id this dialect lacks: pymavlink returns it before any CRC or signature check.
                    self.bad_data += 1
                    continue
                if self._signing is not None:
                    peer.authenticated = True
                try:
                    self._handle(msg, peer)
                except Exception as exc:  # noqa: BLE001 - one message must not take the autopilot down
                    self.handler_errors += 1
                    self.last_error = f"{msg.get_type()}: {type(exc).__name__}: {exc}"

    def _send(self, msg, gcs_only: bool = False, peer: _Peer | None = None) -> None:
        buf = msg.pack(self._mav)
        self._mav.seq = (self._mav.seq + 1) % 256
        targets = [peer] if peer is not None else list(self._peers.values())
        for p in targets:
            if (gcs_only and not p.is_gcs) or not p.authenticated:
                continue
            try:
                self._sock.sendto(buf, p.addr)
            except OSError:  # nobody listening there (yet): UDP, like PX4, just drops it
                pass

    def statustext(self, severity: int, text: str) -> None:
        """STATUSTEXT to ground-station links only (PX4), in 50-character chunks."""
        self.statustexts.append((self.time_s, severity, text))
        if self.on_statustext is not None:
            self.on_statustext(severity, text)
        raw = text.encode("utf-8")
        chunks = [raw[i:i + 50] for i in range(0, max(len(raw), 1), 50)]
        for seq, chunk in enumerate(chunks):
            self._send(mavlink.MAVLink_statustext_message(severity, chunk, self._statustext_id, seq), gcs_only=True)
        self._statustext_id = (self._statustext_id + 1) % 65536

    # --- message handling --------------------------------------------------------------------------

    def _handle(self, msg, peer: _Peer) -> None:
        mid = msg.get_msgId()
        if mid == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            if msg.type == mavlink.MAV_TYPE_GCS:
                peer.is_gcs = True
            return
        target = getattr(msg, "target_system", 0)
        if target not in (0, SYSTEM_ID):
            return
        if mid == mavlink.MAVLINK_MSG_ID_COMMAND_LONG:
            params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
            self._command(msg.command, params, msg, peer)
        elif mid == mavlink.MAVLINK_MSG_ID_COMMAND_INT:
            params = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
            self._command(msg.command, params, msg, peer)
        elif mid == mavlink.MAVLINK_MSG_ID_SET_MODE:
            result = self._set_mode_request(msg.base_mode, *decode_px4_custom_mode(msg.custom_mode))
            self._ack(mavlink.MAV_CMD_DO_SET_MODE, result, msg, peer)
        elif mid == mavlink.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET:
            self._on_attitude_target(msg)
        elif mid == mavlink.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED:
            self._on_position_target(msg)
        elif mid == mavlink.MAVLINK_MSG_ID_TIMESYNC:
            if msg.tc1 == 0:  # a request: answer with our clock, echoing theirs
                self._send(mavlink.MAVLink_timesync_message(int(self.time_s * 1e9), msg.ts1), peer=peer)
        elif mid == mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_LIST:
            for i, name in enumerate(self._specs):
                self._send(self._param_value(name, i), peer=peer)
        elif mid == mavlink.MAVLINK_MSG_ID_PARAM_REQUEST_READ:
            names = list(self._specs)
            name = msg.param_id.rstrip("\x00") if msg.param_index < 0 else (
                names[msg.param_index] if msg.param_index < len(names) else "")
            if name in self._specs:
                self._send(self._param_value(name, names.index(name)), peer=peer)
        elif mid == mavlink.MAVLINK_MSG_ID_PARAM_SET:
            self._param_set(msg, peer)

    def _ack(self, command: int, result: int, msg, peer: _Peer) -> None:
        self._send(mavlink.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(),
                                                        msg.get_srcComponent()), peer=peer)

    def _command(self, command: int, p: tuple, msg, peer: _Peer) -> None:
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            force = abs(p[1] - FORCE_MAGIC) < 0.5
            if not math.isfinite(p[0]):
                result = mavlink.MAV_RESULT_DENIED
            else:
                result = self._arm_request(force) if p[0] > 0.5 else self._disarm_request(force)
        elif command == mavlink.MAV_CMD_DO_SET_MODE:
            mode = [_whole(v, 255) for v in p[:3]]
            result = (mavlink.MAV_RESULT_DENIED if None in mode  # PX4: an invalid mode is DENIED
                      else self._set_mode_request(*mode))
        elif command == mavlink.MAV_CMD_NAV_TAKEOFF:
            alt_amsl = p[6]
            self._takeoff_alt_m = (self.params["MIS_TAKEOFF_ALT"] if not math.isfinite(alt_amsl)
                                   else max(alt_amsl - HOME_ALT_AMSL_M, 0.5))
            result = self._set_mode_request(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *MODE_TAKEOFF)
        elif command == mavlink.MAV_CMD_NAV_LAND:
            result = self._set_mode_request(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *MODE_LAND)
        elif command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id = _whole(p[0], MAX_MSG_ID)
            result = (mavlink.MAV_RESULT_DENIED if msg_id is None or not math.isfinite(p[1])
                      else self._set_interval(msg_id, p[1]))
        elif command in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            msg_id = (_whole(p[0], MAX_MSG_ID) if command == mavlink.MAV_CMD_REQUEST_MESSAGE
                      else mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            if msg_id is None:
                self._ack(command, mavlink.MAV_RESULT_DENIED, msg, peer)
                return
            reply = self._build_message(msg_id)
            self._ack(command, mavlink.MAV_RESULT_ACCEPTED if reply is not None else mavlink.MAV_RESULT_UNSUPPORTED,
                      msg, peer)
            if reply is not None:  # PX4 acks, then answers at once
                self._send(reply, peer=peer)
            return
        else:
            result = mavlink.MAV_RESULT_UNSUPPORTED
        self._ack(command, result, msg, peer)

    def _build_message(self, msg_id: int):
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self._autopilot_version()
        for s in self._streams:
            if s.msg_id == msg_id:
                return s.build()
        return None

    def _set_interval(self, msg_id: int, interval_us: float) -> int:
        for s in self._streams:
            if s.msg_id == msg_id:
                if interval_us == 0:
                    s.period_s = s.default_period_s
                elif interval_us < 0:
                    s.period_s = math.inf
                else:
                    s.period_s = max(interval_us * 1e-6, 1.0 / 500.0)
                s.next_s = self.time_s
                self._update_grid()
                return mavlink.MAV_RESULT_ACCEPTED
        return mavlink.MAV_RESULT_UNSUPPORTED

    # --- params ------------------------------------------------------------------------------------

    def _param_value(self, name: str, index: int):
        spec = self._specs[name]
        value = self.params[name]
        if spec.is_int:
            wire, ptype = int_param_to_float(int(value)), mavlink.MAV_PARAM_TYPE_INT32
        else:
            wire, ptype = float(value), mavlink.MAV_PARAM_TYPE_REAL32
        return mavlink.MAVLink_param_value_message(name.encode(), wire, ptype, len(self._specs), index)

    def _param_set(self, msg, peer: _Peer) -> None:
        name = msg.param_id.rstrip("\x00")
        if name not in self._specs:
            self.statustext(mavlink.MAV_SEVERITY_WARNING, f"Parameter {name} not found")
            return
        spec = self._specs[name]
        if name not in _READ_ONLY_PARAMS:
            if spec.is_int and msg.param_type != mavlink.MAV_PARAM_TYPE_INT32 and not math.isfinite(msg.param_value):
                value = math.nan     # a NaN/inf float for an integer parameter: kept as it was, answered below
            elif spec.is_int:
                value = float(float_to_int_param(msg.param_value) if msg.param_type == mavlink.MAV_PARAM_TYPE_INT32
                              else round(msg.param_value))
                if name == "COM_OBL_RC_ACT" and int(value) not in (0, 4, 5):
                    value = self.params[name]
                    self.statustext(mavlink.MAV_SEVERITY_WARNING, "COM_OBL_RC_ACT: the sim supports 0, 4 and 5")
            else:
                value = float(msg.param_value)
            if math.isfinite(value):
                self.params[name] = value
            else:
                self.statustext(mavlink.MAV_SEVERITY_WARNING, f"Parameter {name}: {value} rejected")
        self._send(self._param_value(name, list(self._specs).index(name)), peer=peer)

    # --- arming and modes --------------------------------------------------------------------------

    def arm(self, force: bool = False) -> int:
        """In-process ARM (as MAV_CMD_COMPONENT_ARM_DISARM, same checks); returns the MAV_RESULT."""
        with self._lock:
            return self._arm_request(force)

    def disarm(self, force: bool = False) -> int:
        with self._lock:
            return self._disarm_request(force)

    def set_mode(self, mode: tuple[int, int]) -> int:
        """In-process mode change to PX4 (main, sub) (as DO_SET_MODE, same checks); returns the MAV_RESULT."""
        with self._lock:
            return self._set_mode_request(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, int(mode[0]), int(mode[1]))

    def offboard_signal_ok(self) -> bool:
        """A valid offboard setpoint is no older than COM_OF_LOSS_T (PX4 OffboardChecks)."""
        sp = self._setpoint
        return sp is not None and self.time_s - sp.t_s <= self.params["COM_OF_LOSS_T"]

    def _arm_checks_ok(self) -> bool:
        if self.crash is not None:
            return False
        return self.mode != MODE_OFFBOARD or self.offboard_signal_ok()

    def _arm_request(self, force: bool) -> int:
        if self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if self.crash is not None:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Arming denied: crash detected, reset the simulation")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if not force and not self._arm_checks_ok():
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Arming denied: Resolve system health failures first")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        self.armed = True
        self._armed_at_s = self.time_s
        self._took_off_since_arm = False
        self._vel_int = [0.0, 0.0, 0.0]
        self._hold_pos = None
        self.statustext(mavlink.MAV_SEVERITY_INFO, "Armed by external command")
        return mavlink.MAV_RESULT_ACCEPTED

    def _disarm_request(self, force: bool) -> int:
        if not self.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if not force and self.landed_state != LANDED_ON_GROUND:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Disarming denied: not landed")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        self._disarm("Disarmed by external command")
        return mavlink.MAV_RESULT_ACCEPTED

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.failsafe = False
        self.statustext(mavlink.MAV_SEVERITY_INFO, why)
        self._enter_mode(self._mode_after_disarm)

    def _set_mode_request(self, base_mode: int, main: int, sub: int) -> int:
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_UNSUPPORTED
        mode = (main, sub if main == MAIN_AUTO else 0)
        if mode == (MAIN_AUTO, 0):
            mode = MODE_LOITER
        if mode not in SUPPORTED_MODES:
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, f"Switching to {px4_mode_name(mode)} is currently not available")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if mode == MODE_OFFBOARD and self.armed and not self.offboard_signal_ok():
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available")
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        if mode == MODE_TAKEOFF and self.mode != MODE_TAKEOFF and not math.isfinite(self._takeoff_alt_m):
            self._takeoff_alt_m = self.params["MIS_TAKEOFF_ALT"]
        self.failsafe = False  # a user mode choice ends the failsafe (PX4: user takes over)
        if not self.armed or mode not in _NOT_RESTORED_AFTER_DISARM:
            self._mode_after_disarm = mode
        self._enter_mode(mode)
        return mavlink.MAV_RESULT_ACCEPTED

    def _enter_mode(self, mode: tuple[int, int]) -> None:
        if mode != self.mode:
            self._hold_pos = None
            self._vel_int = [0.0, 0.0, 0.0]
            self._hold_yaw = float(yaw_from_quat_enu_flu(self.quad.state.q_enu_flu))
        if mode == MODE_TAKEOFF and self.mode != MODE_TAKEOFF:
            self._takeoff_xy = tuple(self.quad.state.pos_enu_m[:2].tolist())
        self.mode = mode

    # --- setpoints ---------------------------------------------------------------------------------

    def _on_attitude_target(self, msg) -> None:
        """SET_ATTITUDE_TARGET: type_mask bits 1/2/4 ignore a body rate, 64 the thrust, 128 the attitude."""
        mask = msg.type_mask
        ignore = (bool(mask & 1), bool(mask & 2), bool(mask & 4))
        thrust = msg.thrust
        if mask & 64:
            thrust = self._setpoint.thrust_norm if self._setpoint is not None else self.config.airframe.hover_thrust
        if not math.isfinite(thrust):
            return
        thrust = min(max(thrust, 0.0), 1.0)
        prm = self.params
        lim = (math.radians(prm["MC_ROLLRATE_MAX"]), math.radians(prm["MC_PITCHRATE_MAX"]),
               math.radians(prm["MC_YAWRATE_MAX"]))
        raw = (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate)
        if mask & 128:  # body rates + thrust, the OFFBOARD mode the flight daemon uses: floats, no numpy
            if all(ignore) or not all(ignore[i] or math.isfinite(raw[i]) for i in range(3)):
                return  # PX4 needs at least one (finite) rate when the attitude is ignored
            rates_frd = [0.0 if ignore[i] else min(max(raw[i], -lim[i]), lim[i]) for i in range(3)]
            self._setpoint = _Setpoint("rates", self.time_s, rates_flu_rad_s=tuple(_apply(_M_FRD_FLU, rates_frd)),
                                       thrust_norm=thrust, type_mask=mask)
            return
        q = np.asarray(msg.q, dtype=float)
        if not np.all(np.isfinite(q)) or abs(np.linalg.norm(q) - 1.0) > 0.1:
            return
        ff_frd = np.array([math.nan if ignore[i] or not math.isfinite(raw[i]) else min(max(raw[i], -lim[i]), lim[i])
                           for i in range(3)])
        self._setpoint = _Setpoint("attitude", self.time_s, rates_flu_rad_s=tuple(rates_frd_to_flu(ff_frd).tolist()),
                                   thrust_norm=thrust, q_enu_flu=tuple(quat_frd_ned_to_flu_enu(q).tolist()),
                                   type_mask=mask)

    def _on_position_target(self, msg) -> None:
        mask = msg.type_mask
        if msg.coordinate_frame not in (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED):
            return

        def vec(values, bits):
            v = np.array(values, dtype=float)
            v[[bool(mask & b) for b in bits]] = math.nan
            return v

        pos_ned = vec((msg.x, msg.y, msg.z), (1, 2, 4))
        vel_ned = vec((msg.vx, msg.vy, msg.vz), (8, 16, 32))
        acc_ned = vec((msg.afx, msg.afy, msg.afz), (64, 128, 256))
        if np.all(np.isnan(pos_ned)) and np.all(np.isnan(vel_ned)) and np.all(np.isnan(acc_ned)):
            return
        yaw_fields = (msg.yaw if not mask & 1024 else math.nan, msg.yaw_rate if not mask & 2048 else math.nan)
        for values, limit in ((pos_ned, SETPOINT_LIMITS["pos_m"]), (vel_ned, SETPOINT_LIMITS["vel_m_s"]),
                              (acc_ned, SETPOINT_LIMITS["acc_m_s2"]), (yaw_fields, SETPOINT_LIMITS["yaw_rad"])):
            if any(not math.isnan(v) and not abs(v) <= limit for v in values):
                self.setpoints_rejected += 1       # NaN is "not set" (PX4); inf or huge is no setpoint at all
                return
        pos, vel, acc = ned_to_enu(pos_ned), ned_to_enu(vel_ned), ned_to_enu(acc_ned)
        if msg.coordinate_frame == mavlink.MAV_FRAME_BODY_NED:
            # PX4: BODY_NED velocities/accelerations are in the yaw-rotated frame (x forward, y right, z down).
            yaw = float(yaw_from_quat_enu_flu(self.quad.state.q_enu_flu))
            c, s = math.cos(yaw), math.sin(yaw)

            def rot(v_ned_body):
                fwd, right, down = v_ned_body
                return np.array([c * fwd + s * right, s * fwd - c * right, -down])

            vel, acc = rot(vel_ned), rot(acc_ned)
            pos = np.full(3, math.nan)
        yaw = yaw_ned_to_enu(msg.yaw) if not mask & 1024 and math.isfinite(msg.yaw) else math.nan
        yaw_rate = -msg.yaw_rate if not mask & 2048 and math.isfinite(msg.yaw_rate) else math.nan
        self._setpoint = _Setpoint("posvel", self.time_s, pos_enu_m=tuple(pos.tolist()), vel_enu_m_s=tuple(vel.tolist()),
                                   acc_enu_m_s2=tuple(acc.tolist()), yaw_enu_rad=yaw, yaw_rate_enu_rad_s=yaw_rate,
                                   type_mask=mask)

    # --- control ------------------------------------------------------------------------------------

    def _control(self, dt: float) -> tuple[tuple[float, float, float], float]:
        """Rate setpoint (FLU) and normalised thrust for the next tick."""
        zero = (0.0, 0.0, 0.0)
        if not self.armed or self.crash is not None:
            self._rates_sp_flu, self._thrust_sp = zero, 0.0
            return zero, 0.0
        landed = self.landed_state == LANDED_ON_GROUND
        nan3 = (math.nan, math.nan, math.nan)
        if self.mode == MODE_OFFBOARD:
            sp = self._setpoint
            if sp is None or not self.offboard_signal_ok():
                rates, thrust = zero, (0.0 if landed else self.config.airframe.hover_thrust)
            elif sp.kind == "rates":
                self._att_target_mask = 128
                rates, thrust = sp.rates_flu_rad_s, sp.thrust_norm
            elif sp.kind == "attitude":
                self._att_target_mask = 0
                self._q_sp = sp.q_enu_flu
                rates = self._attitude_control(self.quad.state.q_enu_flu.tolist(), sp.q_enu_flu, sp.rates_flu_rad_s)
                thrust = sp.thrust_norm
            else:
                rates, thrust = self._posvel_control(self.quad.state, dt, sp.pos_enu_m, sp.vel_enu_m_s, sp.acc_enu_m_s2,
                                                     sp.yaw_enu_rad, sp.yaw_rate_enu_rad_s)
        elif landed and self.mode != MODE_TAKEOFF:
            rates, thrust = zero, 0.0  # armed on the ground: motors at idle, no take-off
        elif self.mode == MODE_TAKEOFF:
            st = self.quad.state
            target = (self._takeoff_xy[0], self._takeoff_xy[1], self.home_enu_m[2] + self._takeoff_alt_m)
            vz_max = self.params["MPC_TKO_SPEED"]
            rates, thrust = self._posvel_control(st, dt, target, nan3, nan3, self._hold_yaw, math.nan,
                                                 vz_limits=(-vz_max, vz_max))
            if abs(st.pos_enu_m[2] - target[2]) < 0.15 and abs(st.vel_enu_m_s[2]) < 0.3:
                self._enter_mode(MODE_LOITER)
        elif self.mode == MODE_LAND:
            st = self.quad.state
            hold = self._hold_point(st)
            vz = -self.params["MPC_LAND_SPEED"]
            if hold is not None:
                pos, vel = (hold[0], hold[1], math.nan), (math.nan, math.nan, vz)
            else:
                pos, vel = nan3, (0.0, 0.0, vz)
            rates, thrust = self._posvel_control(st, dt, pos, vel, nan3, self._hold_yaw, math.nan)
        else:  # POSCTL and AUTO.LOITER: brake, then hold the point where it stopped
            st = self.quad.state
            hold = self._hold_point(st)
            if hold is None:
                rates, thrust = self._posvel_control(st, dt, nan3, zero, nan3, self._hold_yaw, math.nan)
            else:
                rates, thrust = self._posvel_control(st, dt, hold, nan3, nan3, self._hold_yaw, math.nan)
        self._rates_sp_flu, self._thrust_sp = rates, thrust
        return rates, thrust

    def _hold_point(self, st) -> tuple[float, float, float] | None:
        if self._hold_pos is None and float(np.linalg.norm(st.vel_enu_m_s)) < HOLD_LATCH_SPEED_M_S:
            self._hold_pos = tuple(st.pos_enu_m.tolist())
        return self._hold_pos

    # The controllers below run every tick; they are written on Python floats because numpy's per-call
    # overhead on 3-vectors (~1-5 us per operation) would dominate the lockstep simulator's speed.

    def _posvel_control(self, st, dt: float, pos_sp, vel_ff, acc_ff, yaw_sp: float, yaw_rate_sp: float,
                        vz_limits: tuple[float, float] | None = None) -> tuple[tuple[float, float, float], float]:
        """PX4 mc_pos_control in brief: P on position -> velocity, PI on velocity -> acceleration -> tilt + thrust.

        Per axis (ENU), NaN = not given: position and velocity feed-forward add up; an axis with only an
        acceleration follows it; an axis with nothing brakes.
        """
        prm = self.params
        pos = st.pos_enu_m.tolist()
        vel = st.vel_enu_m_s.tolist()
        kp = (prm["MPC_XY_P"], prm["MPC_XY_P"], prm["MPC_Z_P"])
        kv = (prm["MPC_XY_VEL_P_ACC"], prm["MPC_XY_VEL_P_ACC"], prm["MPC_Z_VEL_P_ACC"])
        ki = (prm["MPC_XY_VEL_I_ACC"], prm["MPC_XY_VEL_I_ACC"], prm["MPC_Z_VEL_I_ACC"])
        vel_sp = [0.0, 0.0, 0.0]
        controlled = [False, False, False]
        for i in range(3):
            if pos_sp[i] == pos_sp[i]:
                vel_sp[i] += kp[i] * (pos_sp[i] - pos[i])
                controlled[i] = True
            if vel_ff[i] == vel_ff[i]:
                vel_sp[i] += vel_ff[i]
                controlled[i] = True
        vxy = math.hypot(vel_sp[0], vel_sp[1])
        if vxy > prm["MPC_XY_VEL_MAX"]:
            vel_sp[0] *= prm["MPC_XY_VEL_MAX"] / vxy
            vel_sp[1] *= prm["MPC_XY_VEL_MAX"] / vxy
        lo, hi = vz_limits if vz_limits is not None else (-prm["MPC_Z_VEL_MAX_DN"], prm["MPC_Z_VEL_MAX_UP"])
        vel_sp[2] = min(max(vel_sp[2], lo), hi)
        acc_sp = [0.0, 0.0, 0.0]
        vi = self._vel_int
        for i in range(3):
            has_acc = acc_ff[i] == acc_ff[i]
            if controlled[i]:
                err = vel_sp[i] - vel[i]
                vi[i] = min(max(vi[i] + err * dt, -2.0), 2.0)
                acc_sp[i] = kv[i] * err + ki[i] * vi[i] + (acc_ff[i] if has_acc else 0.0)
            elif has_acc:
                acc_sp[i] = acc_ff[i]
            else:
                acc_sp[i] = -kv[i] * vel[i]
        if yaw_sp == yaw_sp:
            self._hold_yaw = yaw_sp
        elif yaw_rate_sp == yaw_rate_sp:
            self._hold_yaw = (self._hold_yaw + yaw_rate_sp * dt + math.pi) % (2.0 * math.pi) - math.pi
        return self._accel_to_rates_thrust(st, acc_sp, self._hold_yaw,
                                           yaw_rate_sp if yaw_rate_sp == yaw_rate_sp else 0.0)

    def _accel_to_rates_thrust(self, st, acc_sp_enu, yaw_sp: float,
                               yaw_rate_ff: float) -> tuple[tuple[float, float, float], float]:
        """Acceleration setpoint -> attitude (tilt-limited) + collective thrust -> body rates (PX4 thrustToAttitude)."""
        fx, fy, fz = acc_sp_enu[0], acc_sp_enu[1], max(acc_sp_enu[2] + GRAVITY_M_S2, 0.1 * GRAVITY_M_S2)
        tan_max = math.tan(math.radians(self.params["MPC_TILTMAX_AIR"]))
        fxy = math.hypot(fx, fy)
        if fxy > fz * tan_max:
            fx, fy = fx * fz * tan_max / fxy, fy * fz * tan_max / fxy
        fn = math.sqrt(fx * fx + fy * fy + fz * fz)
        zx, zy, zz = fx / fn, fy / fn, fz / fn
        # Body y = z_b x (heading direction), body x = y_b x z_b: the attitude with that thrust axis and yaw.
        cx, cy = math.cos(yaw_sp), math.sin(yaw_sp)
        yx, yy, yz = -zz * cy, zz * cx, zx * cy - zy * cx
        yn = math.sqrt(yx * yx + yy * yy + yz * yz)
        yx, yy, yz = yx / yn, yy / yn, yz / yn
        xx, xy, xz = yy * zz - yz * zy, yz * zx - yx * zz, yx * zy - yy * zx
        q_sp = _quat_from_axes((xx, xy, xz), (yx, yy, yz), (zx, zy, zz))
        self._q_sp = q_sp
        self._att_target_mask = 0
        w, x, y, z = st.q_enu_flu.tolist()
        bz = (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))
        thrust_n = self.config.airframe.mass_kg * max(fx * bz[0] + fy * bz[1] + fz * bz[2], 0.0)
        thrust = float(newton_to_thrust_norm(self.config.airframe, thrust_n))
        return self._attitude_control((w, x, y, z), q_sp, (math.nan, math.nan, yaw_rate_ff)), thrust

    def _attitude_control(self, q, q_sp, rates_ff_flu) -> tuple[float, float, float]:
        """PX4 mc_att_control: body rates proportional to the quaternion error (MC_*_P), plus feed-forward."""
        w1, x1, y1, z1 = q[0], -q[1], -q[2], -q[3]
        w2, x2, y2, z2 = q_sp[0], q_sp[1], q_sp[2], q_sp[3]
        ew = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
        ex = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
        ey = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
        ez = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
        k = 2.0 if ew >= 0.0 else -2.0
        prm = self.params
        out = [k * ex * prm["MC_ROLL_P"], k * ey * prm["MC_PITCH_P"], k * ez * prm["MC_YAW_P"]]
        lims = (math.radians(prm["MC_ROLLRATE_MAX"]), math.radians(prm["MC_PITCHRATE_MAX"]),
                math.radians(prm["MC_YAWRATE_MAX"]))
        for i in range(3):
            if rates_ff_flu is not None and rates_ff_flu[i] == rates_ff_flu[i]:
                out[i] += rates_ff_flu[i]
            out[i] = min(max(out[i], -lims[i]), lims[i])
        return out[0], out[1], out[2]

    # --- events after each tick -----------------------------------------------------------------------

    def _after_physics(self, dt: float) -> None:
        quad = self.quad
        t = self.time_s
        current = BATTERY_IDLE_AMPS + BATTERY_AMPS_PER_NEWTON * quad.thrust_n
        self._battery_used_mah += current * dt / 3.6
        if quad.crash is not None and self.crash is None:
            self.crash = quad.crash
            self.armed = False
            self.failsafe = False
            self.landed_state = LANDED_ON_GROUND if self.crash.what == "ground" else LANDED_UNDEFINED
            self.statustext(mavlink.MAV_SEVERITY_EMERGENCY, "Crash detected: " + self.crash.describe())
            if self.on_crash is not None:
                self.on_crash(self.crash)
            return
        if self.crash is not None:
            return
        # Land detector.
        if quad.on_ground:
            self._air_since_s = None
            if self._ground_since_s is None:
                self._ground_since_s = t
            if self.landed_state != LANDED_ON_GROUND and t - self._ground_since_s >= LAND_DETECT_TIME_S:
                self.landed_state = LANDED_ON_GROUND
                self._landed_since_s = t
                self.statustext(mavlink.MAV_SEVERITY_INFO, "Landing detected")
        else:
            self._ground_since_s = None
            if self._air_since_s is None:
                self._air_since_s = t
            if self.landed_state == LANDED_ON_GROUND and t - self._air_since_s >= TAKEOFF_DETECT_TIME_S:
                self.landed_state = LANDED_IN_AIR
                if self.armed:
                    self._took_off_since_arm = True
                self.statustext(mavlink.MAV_SEVERITY_INFO, "Takeoff detected")
        if self.landed_state != LANDED_ON_GROUND:
            if self.mode == MODE_LAND:
                self.landed_state = LANDED_LANDING
            elif self.mode == MODE_TAKEOFF:
                self.landed_state = LANDED_TAKEOFF
            else:
                self.landed_state = LANDED_IN_AIR
        if not self.armed:
            return
        # Auto-disarm on the ground (PX4 COM_DISARM_LAND after a flight, COM_DISARM_PRFLT before one).
        if self.landed_state == LANDED_ON_GROUND:
            if self._took_off_since_arm:
                if t - self._landed_since_s >= self.params["COM_DISARM_LAND"]:
                    self._disarm("Disarmed by landing")
                    return
            elif t - self._armed_at_s >= self.params["COM_DISARM_PRFLT"] and self.mode != MODE_TAKEOFF:
                self._disarm("Disarmed by auto preflight disarming")
                return
        # Offboard loss failsafe (COM_OF_LOSS_T, then COM_OBL_RC_ACT).
        if self.mode == MODE_OFFBOARD and not self.offboard_signal_ok():
            action = int(self.params["COM_OBL_RC_ACT"])
            self.statustext(mavlink.MAV_SEVERITY_CRITICAL, "Failsafe activated")
            self.failsafe = True
            self._enter_mode({4: MODE_LAND, 5: MODE_LOITER}.get(action, MODE_POSCTL))

    # --- telemetry ---------------------------------------------------------------------------------------

    def _make_streams(self) -> list[_Stream]:
        r = self.config.sim.telemetry_rate_hz
        table = [
            (mavlink.MAVLINK_MSG_ID_HEARTBEAT, 1.0, self._heartbeat),
            (mavlink.MAVLINK_MSG_ID_ATTITUDE, 2.0 * r, self._attitude),
            (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, r, self._attitude_quaternion),
            (mavlink.MAVLINK_MSG_ID_HIGHRES_IMU, r, self._highres_imu),
            (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, r, self._global_position_int),
            (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 30.0, self._local_position_ned),
            (mavlink.MAVLINK_MSG_ID_ODOMETRY, 30.0, self._odometry),
            (mavlink.MAVLINK_MSG_ID_TIMESYNC, 10.0, self._timesync),
            (mavlink.MAVLINK_MSG_ID_ALTITUDE, 10.0, self._altitude),
            (mavlink.MAVLINK_MSG_ID_VFR_HUD, 10.0, self._vfr_hud),
            (mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET, 10.0, self._attitude_target),
            (mavlink.MAVLINK_MSG_ID_SYS_STATUS, 5.0, self._sys_status),
            (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0, self._extended_sys_state),
            (mavlink.MAVLINK_MSG_ID_HOME_POSITION, 0.5, self._home_position),
            (mavlink.MAVLINK_MSG_ID_BATTERY_STATUS, 0.5, self._battery_status),
        ]
        # All streams start together so the slower ones fall on the same ticks as ATTITUDE (one state
        # conversion serves them all).
        return [_Stream(mid, 1.0 / hz, 1.0 / hz, 0.0, build) for mid, hz, build in table]

    def _send_due(self) -> None:
        """Send the streams that are due, on a telemetry grid as fine as the fastest stream: every message of
        one grid point shares one state conversion (PX4 too sends in bursts per mavlink-thread cycle)."""
        t = self.time_s
        if t + 1e-9 < self._grid_next_s:
            return
        self._grid_next_s = max(self._grid_next_s + self._grid_s, t + 0.5 * self._grid_s)
        for s in self._streams:
            if s.next_s <= t + 1e-9:
                self._send(s.build())
                s.next_s += s.period_s
                if s.next_s <= t:  # fell behind (a long tick): skip rather than burst
                    s.next_s = t + s.period_s

    def _update_grid(self) -> None:
        tick = self._steps_per_tick * self._pdt
        self._grid_s = max(tick, min(s.period_s for s in self._streams))

    @property
    def system_status(self) -> int:
        if self.crash is not None:
            return STATE_EMERGENCY
        if self.armed:
            return STATE_CRITICAL if self.failsafe else STATE_ACTIVE
        return STATE_STANDBY if self._arm_checks_ok() else STATE_UNINIT

    def _heartbeat(self):
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, px4_base_mode(self.mode[0], self.armed),
            px4_custom_mode(*self.mode), self.system_status, 3)

    def _telemetry(self) -> _Telemetry:
        """The MAVLink view (NED / FRD) of the current state, once per telemetry tick.

        The frame maps are frames.py's own (`_M_ENU_NED`, `_M_FLU_FRD`, evaluated from it at import); they are
        applied here on floats because this runs ~100 times per sim second and numpy's per-call overhead on
        3-vectors would dominate the simulator's speed. tests/test_autopilot.py checks it against frames.py.
        """
        st = self.quad.state
        if self._telem is not None and self._telem_state is st:  # same physics state as last time
            return self._telem
        w, x, y, z = st.q_enu_flu.tolist()
        r = ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
             (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
             (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))
        ax, ay, az = st.accel_enu_m_s2.tolist()
        az += GRAVITY_M_S2
        # Specific force in body FLU = R^T (a + g z): what the accelerometer measures.
        sf_flu = [r[0][i] * ax + r[1][i] * ay + r[2][i] * az for i in range(3)]
        m_en, m_fb = _M_ENU_NED, _M_FLU_FRD
        # R_ned_frd = M_enu->ned R_enu_flu M_flu->frd^T, column by column (column j = M_en R M_fb[j]);
        # its quaternion has w >= 0, like frames.quat_normalize.
        cols = []
        for j in range(3):
            b = m_fb[j]
            c = (r[0][0] * b[0] + r[0][1] * b[1] + r[0][2] * b[2], r[1][0] * b[0] + r[1][1] * b[1] + r[1][2] * b[2],
                 r[2][0] * b[0] + r[2][1] * b[1] + r[2][2] * b[2])
            cols.append(_apply(m_en, c))
        q_ned_frd = _quat_from_axes(cols[0], cols[1], cols[2])
        pos_ned = _apply(m_en, st.pos_enu_m.tolist())
        vel_ned = _apply(m_en, st.vel_enu_m_s.tolist())
        rates_frd = _apply(m_fb, st.rates_flu_rad_s.tolist())
        accel_frd = _apply(m_fb, sf_flu)
        # Euler angles (z-y'-x'') of the NED/FRD quaternion, as frames.quat_to_euler_zyx computes them.
        qw, qx, qy, qz = q_ned_frd
        roll = math.atan2(2 * (qw * qx + qy * qz), 1 - 2 * (qx * qx + qy * qy))
        pitch = math.asin(min(max(2 * (qw * qy - qz * qx), -1.0), 1.0))
        yaw_ned = math.atan2(2 * (qw * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
        pos = st.pos_enu_m
        self._telem = _Telemetry(
            boot_ms=int(self.time_s * 1000.0) & 0xFFFFFFFF, boot_us=int(self.time_s * 1e6),
            q_ned_frd=list(q_ned_frd), euler_ned_frd=(roll, pitch, yaw_ned), rates_frd=rates_frd,
            accel_frd=accel_frd, pos_ned=pos_ned, vel_ned=vel_ned,
            heading_deg=math.degrees(yaw_ned) % 360.0, height_m=float(pos[2]),
            pos_enu=pos, speed_xy_m_s=math.hypot(st.vel_enu_m_s[0], st.vel_enu_m_s[1]),
            climb_m_s=float(st.vel_enu_m_s[2]))
        self._telem_state = st
        return self._telem

    def _attitude(self):
        t = self._telemetry()
        w = t.rates_frd
        return mavlink.MAVLink_attitude_message(t.boot_ms, *t.euler_ned_frd, w[0], w[1], w[2])

    def _attitude_quaternion(self):
        t = self._telemetry()
        q, w = t.q_ned_frd, t.rates_frd
        return mavlink.MAVLink_attitude_quaternion_message(t.boot_ms, q[0], q[1], q[2], q[3], w[0], w[1], w[2],
                                                           [0.0, 0.0, 0.0, 0.0])

    def _highres_imu(self):
        t = self._telemetry()
        n = self._rng.normal(0.0, 1.0, 6).tolist()
        acc = [t.accel_frd[i] + 0.05 * n[i] for i in range(3)]
        gyro = [t.rates_frd[i] + 0.003 * n[3 + i] for i in range(3)]
        # The earth field (NED) seen in the body: R_ned_frd^T m, with R from the attitude quaternion.
        w, x, y, z = t.q_ned_frd
        mx, my, mz = MAG_NED_GAUSS
        mag = (
            (1 - 2 * (y * y + z * z)) * mx + 2 * (x * y + w * z) * my + 2 * (x * z - w * y) * mz,
            2 * (x * y - w * z) * mx + (1 - 2 * (x * x + z * z)) * my + 2 * (y * z + w * x) * mz,
            2 * (x * z + w * y) * mx + 2 * (y * z - w * x) * my + (1 - 2 * (x * x + y * y)) * mz,
        )
        alt_amsl = HOME_ALT_AMSL_M + t.height_m
        pressure_hpa = 1013.25 * (1.0 - 2.25577e-5 * alt_amsl) ** 5.25588
        return mavlink.MAVLink_highres_imu_message(
            t.boot_us, acc[0], acc[1], acc[2], gyro[0], gyro[1], gyro[2], mag[0], mag[1], mag[2],
            pressure_hpa, 0.0, alt_amsl, 25.0, 0x1BFF, 0)

    def _lat_lon(self, pos_enu) -> tuple[int, int]:
        lat = HOME_LAT_DEG + math.degrees(pos_enu[1] / EARTH_RADIUS_M)
        lon = HOME_LON_DEG + math.degrees(pos_enu[0] / (EARTH_RADIUS_M * math.cos(math.radians(HOME_LAT_DEG))))
        return int(round(lat * 1e7)), int(round(lon * 1e7))

    def _global_position_int(self):
        t = self._telemetry()
        lat, lon = self._lat_lon(t.pos_enu)
        v = t.vel_ned
        return mavlink.MAVLink_global_position_int_message(
            t.boot_ms, lat, lon, int((HOME_ALT_AMSL_M + t.height_m) * 1000),
            int((t.height_m - self.home_enu_m[2]) * 1000), int(round(v[0] * 100)), int(round(v[1] * 100)),
            int(round(v[2] * 100)), int(round(t.heading_deg * 100)) % 36000)

    def _local_position_ned(self):
        t = self._telemetry()
        p, v = t.pos_ned, t.vel_ned
        return mavlink.MAVLink_local_position_ned_message(t.boot_ms, p[0], p[1], p[2], v[0], v[1], v[2])

    def _odometry(self):
        t = self._telemetry()
        p, v, w = t.pos_ned, t.vel_ned, t.rates_frd
        return mavlink.MAVLink_odometry_message(
            t.boot_us, mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_NED, p[0], p[1], p[2],
            t.q_ned_frd, v[0], v[1], v[2], w[0], w[1], w[2], _ODOMETRY_POSE_COV, _ODOMETRY_VEL_COV, 0,
            mavlink.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)

    def _timesync(self):
        return mavlink.MAVLink_timesync_message(0, int(self.time_s * 1e9))

    def _altitude(self):
        t = self._telemetry()
        z = t.height_m
        amsl = HOME_ALT_AMSL_M + z
        return mavlink.MAVLink_altitude_message(t.boot_us, amsl, amsl, z, z - self.home_enu_m[2], math.nan, z)

    def _vfr_hud(self):
        t = self._telemetry()
        return mavlink.MAVLink_vfr_hud_message(t.speed_xy_m_s, t.speed_xy_m_s, int(t.heading_deg) % 360,
                                               int(round(self._thrust_sp * 100)), HOME_ALT_AMSL_M + t.height_m,
                                               t.climb_m_s)

    def _attitude_target(self):
        q = quat_flu_enu_to_frd_ned(np.array(self._q_sp))
        w = rates_flu_to_frd(np.array(self._rates_sp_flu))
        return mavlink.MAVLink_attitude_target_message(self._telemetry().boot_ms, self._att_target_mask, q.tolist(),
                                                       w[0], w[1], w[2], self._thrust_sp)

    def _battery(self) -> tuple[float, float, float]:
        """(pack volts, amps, remaining 0..1) of the LiPo (linear open-circuit voltage, internal resistance)."""
        cells = self.config.sim.battery_cells
        soc = max(0.0, 1.0 - self._battery_used_mah / self.config.sim.battery_capacity_mah)
        amps = BATTERY_IDLE_AMPS + BATTERY_AMPS_PER_NEWTON * self.quad.thrust_n
        volts = cells * (CELL_EMPTY_V + (CELL_FULL_V - CELL_EMPTY_V) * soc - CELL_RESISTANCE_OHM * amps)
        return volts, amps, soc

    def _sys_status(self):
        volts, amps, soc = self._battery()
        return mavlink.MAVLink_sys_status_message(
            PX4_SENSORS_PRESENT, PX4_SENSORS_ENABLED, PX4_SENSORS_HEALTH, 200, int(volts * 1000), int(amps * 100),
            int(round(soc * 100)), 0, 0, 0, 0, 0, 0, 0, 0, 1)

    def _battery_status(self):
        volts, amps, soc = self._battery()
        cells = [int(volts * 1000)] + [65535] * 9
        return mavlink.MAVLink_battery_status_message(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767, cells, int(amps * 100),
            int(self._battery_used_mah), -1, int(round(soc * 100)), 0, mavlink.MAV_BATTERY_CHARGE_STATE_OK,
            [0, 0, 0, 0], 0, 0)

    def _extended_sys_state(self):
        return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED, self.landed_state)

    def _home_position(self):
        lat, lon = self._lat_lon(self.home_enu_m)
        h = enu_to_ned(self.home_enu_m)
        q = quat_flu_enu_to_frd_ned(quat_from_yaw_enu(self.home_yaw_enu_rad))
        return mavlink.MAVLink_home_position_message(lat, lon, int((HOME_ALT_AMSL_M + self.home_enu_m[2]) * 1000),
                                                     h[0], h[1], h[2], list(q), 0.0, 0.0, 0.0, 0)

    def _autopilot_version(self):
        return mavlink.MAVLink_autopilot_version_message(
            PX4_CAPABILITIES, PX4_FLIGHT_SW_VERSION, PX4_FLIGHT_SW_VERSION, PX4_OS_SW_VERSION, 1,
            [0] * 8, [0] * 8, [0] * 8, 0, 0, 0x4D41_5652_4C53_494D, [0] * 18)
