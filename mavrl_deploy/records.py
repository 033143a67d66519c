"""Typed records passed between stages of the data path (docs/architecture.md), and camera intrinsics.

Every message that crosses a stage is here: the camera's `DepthFrame` and the depth worker's `PreparedDepth`,
the link's `Telemetry` (with `FlightMode`, `LandedState`), the estimator's `StateEstimate`, the policy's
`PolicyAction`, the setpoints (`RateThrustCommand`, `PositionTarget`), and the supervisor's `SupervisorEvent`
with its vocabulary (`Phase`, `EventCode` and its `Severity`). Every field names its frame and unit. Records
are immutable; arrays inside them are not copied, so producers must not mutate an array after handing it over.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from mavrl_deploy import frames


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of a depth image (optical frame: x right, y down, z forward)."""

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.width_px / (2.0 * self.fx_px)))

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.height_px / (2.0 * self.fy_px)))

    @staticmethod
    def from_fov(width_px: int, height_px: int, hfov_deg: float) -> CameraIntrinsics:
        """Square pixels, centred principal point."""
        f = width_px / (2.0 * math.tan(math.radians(hfov_deg) / 2.0))
        return CameraIntrinsics(width_px, height_px, f, f, width_px / 2.0, height_px / 2.0)

    @staticmethod
    def from_config(cam) -> CameraIntrinsics:  # cam: mavrl_deploy.config.CameraConfig
        return CameraIntrinsics(cam.width_px, cam.height_px, cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px)


# The camera the network was trained with (paper's reference code: 256x256, 70 deg FOV).
TRAINING_CAMERA = CameraIntrinsics.from_fov(256, 256, 70.0)
# Typical Intel RealSense D435i depth intrinsics (each unit differs: read yours from the device).
D435I_848X480 = CameraIntrinsics(848, 480, 424.0, 424.0, 424.0, 240.0)
D435I_640X480 = CameraIntrinsics(640, 480, 383.0, 383.0, 320.0, 240.0)


@dataclass(frozen=True)
class DepthFrame:
    """One depth image as the sensor gives it: z16 millimetres, 0 = no data."""

    depth_mm: np.ndarray          # (height, width) uint16
    stamp_s: float                # exposure time on the flight clock
    seq: int                      # frame sequence number; gaps reveal drops
    intrinsics: CameraIntrinsics
    arrival_s: float = math.nan   # when it reached us on the flight clock (sensors/stamps.py); nan: not yet known


@dataclass(frozen=True)
class PolicyAction:
    """The policy's command (docs/architecture.md): heading-frame acceleration and yaw rate, physical units."""

    accel_heading_m_s2: np.ndarray  # (3,) heading frame (yaw-only FLU): forward, left, up
    yaw_rate_rad_s: float           # + counter-clockwise seen from above (ENU)


@dataclass(frozen=True)
class RateThrustCommand:
    """The MPC's command: FRD body rates and thrust 0..1 (SET_ATTITUDE_TARGET type_mask 128 carries it as is;
    the flight loop's default attitude setpoint integrates the rates first, `attitude_target.py`)."""

    rates_frd_rad_s: np.ndarray     # (3,) roll, pitch, yaw rate in body FRD
    thrust_norm: float              # collective thrust normalised 0..1 (hover = airframe.hover_thrust)
    stamp_s: float = 0.0


@dataclass(frozen=True)
class PositionTarget:
    """A setpoint for the autopilot's own position controller (SET_POSITION_TARGET_LOCAL_NED), world ENU.

    None fields are left to the autopilot: no position with a zero velocity brakes on its own estimate."""

    pos_enu_m: np.ndarray | None    # (3,) or None
    vel_enu_m_s: np.ndarray         # (3,) feed-forward velocity
    yaw_enu_rad: float | None


@dataclass(frozen=True)
class PreparedDepth:
    """A depth frame and its network input (size x size uint8), or the reason it could not be preprocessed."""

    frame: DepthFrame
    image_u8: np.ndarray | None
    error: str | None
    prep_ms: float
    z_vae: np.ndarray | None = None              # the encoder's code of image_u8 (with `encode`), else None
    encode_error: Exception | None = None        # what `encode` raised (a non-finite encoder output)


# --- the autopilot's telemetry (mavlink.parser.TelemetryParser builds it) ------------------------------

COMPANION_MODES = ("OFFBOARD", "GUIDED", "GUIDED_NOGPS")
LAND_MODES = ("AUTO.LAND", "AUTO.PRECLAND", "LAND")


@dataclass(frozen=True)
class FlightMode:
    """An autopilot flight mode decoded from HEARTBEAT.custom_mode, the same record for every dialect."""

    autopilot: str      # "px4", "ardupilot" or "unknown"
    name: str           # "OFFBOARD", "AUTO.LOITER", "POSCTL", "GUIDED", ... or "UNKNOWN(...)"
    custom_mode: int    # the raw HEARTBEAT.custom_mode
    main: int = 0       # PX4 main mode; ArduPilot: the mode number
    sub: int = 0        # PX4 sub mode; ArduPilot: 0

    @property
    def is_companion(self) -> bool:
        """The mode in which the autopilot follows our setpoints (PX4 OFFBOARD, ArduPilot GUIDED*)."""
        return self.name in COMPANION_MODES

    @property
    def is_land(self) -> bool:
        return self.name in LAND_MODES

    def __str__(self) -> str:
        return self.name



class LandedState(enum.IntEnum):
    """EXTENDED_SYS_STATE.landed_state (MAV_LANDED_STATE)."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4



@dataclass(frozen=True)
class Telemetry:
    """The autopilot's latest state, world ENU / body FLU, times on our flight clock.

    `pos_t_s` / `att_t_s` are measurement times (autopilot boot stamps mapped onto our clock by
    `BootClockMap`, never later than receipt); NaN until the first sample. Staleness is
    `now - min(pos_t_s, att_t_s)`. Unknown battery values are NaN.
    """

    t_s: float                          # measurement time of the newest kinematic sample
    recv_t_s: float                     # when the message that produced this snapshot arrived
    stamp_boot_s: float                 # autopilot boot time of the newest kinematic sample
    pos_t_s: float                      # measurement time of pos/vel (LOCAL_POSITION_NED)
    att_t_s: float                      # measurement time of attitude/rates (ATTITUDE[_QUATERNION])
    pos_enu_m: np.ndarray               # (3,) local position, origin = the autopilot's EKF origin
    vel_enu_m_s: np.ndarray             # (3,)
    q_enu_flu: np.ndarray               # (4,) w, x, y, z body FLU -> world ENU
    rates_flu_rad_s: np.ndarray         # (3,) body FLU roll, pitch, yaw rate
    armed: bool
    mode: FlightMode
    landed_state: LandedState
    system_status: int                  # MAV_STATE: 3 standby, 4 active, 5 critical (failsafe)
    battery_v: float
    battery_pct: float
    home_valid: bool
    home_enu_m: np.ndarray              # (3,) NaN until HOME_POSITION
    autopilot: str                      # "px4" / "ardupilot" / "unknown"
    reset_counter: int = -1             # ODOMETRY.reset_counter (an EKF reset bumps it); -1 unknown
    pos_boot_s: float = math.nan        # the autopilot's own stamp of the position sample (boot clock)
    att_boot_s: float = math.nan        # ... and of the attitude sample
    servo_pwm_us: tuple[int, ...] = ()  # main outputs 1..8 as SERVO_OUTPUT_RAW / ACTUATOR_OUTPUT_STATUS last gave them
    servo_t_s: float = math.nan         # when those arrived (flight clock); NaN = the autopilot reports none

    @property
    def pos_valid(self) -> bool:
        return math.isfinite(self.pos_t_s)

    @property
    def att_valid(self) -> bool:
        return math.isfinite(self.att_t_s)

    @property
    def yaw_enu_rad(self) -> float:
        return float(frames.yaw_from_quat_enu_flu(self.q_enu_flu))

    def age_s(self, now_s: float) -> float:
        """Seconds since the older of the position and attitude samples (inf before both exist)."""
        oldest = min(self.pos_t_s, self.att_t_s)
        return now_s - oldest if math.isfinite(oldest) else math.inf


@dataclass(frozen=True)
class StateEstimate:
    """The estimated state at `t_s` (flight clock), world ENU / body FLU (estimator.Estimator.state_at)."""

    t_s: float
    pos_enu_m: np.ndarray           # (3,)
    vel_enu_m_s: np.ndarray         # (3,)
    accel_enu_m_s2: np.ndarray      # (3,) zero in the cv model
    q_enu_flu: np.ndarray           # (4,) w, x, y, z
    rates_flu_rad_s: np.ndarray     # (3,)
    pos_std_m: np.ndarray           # (3,) 1-sigma from the filter covariance (NaN: not asked for)
    vel_std_m_s: np.ndarray         # (3,)
    pos_age_s: float                # t_s minus the newest position measurement used (< 0: looked back)
    att_age_s: float                # t_s minus the attitude sample used
    clamped: bool                   # the request was further than max_predict_s from any data

    @property
    def yaw_enu_rad(self) -> float:
        return float(frames.yaw_from_quat_enu_flu(self.q_enu_flu))


# --- the supervisor's events -----------------------------------------------------------------------


class Phase(str, enum.Enum):
    PREFLIGHT = "preflight"
    STANDBY = "standby"      # start = "pilot": stand-by setpoints streamed, waiting for the pilot's engage
    ARM = "arm"
    TAKEOFF = "takeoff"
    AVOID = "avoid"
    GOAL_REACHED = "goal_reached"
    HOVER = "hover"
    BRAKE = "brake"
    LAND = "land"
    DONE = "done"            # landed and disarmed
    RELEASED = "released"    # we stopped commanding; the pilot or the autopilot's failsafe has the vehicle
    ABORTED = "aborted"      # never took off (preflight or arming failed, or abort requested on the ground)


class Severity(enum.IntEnum):
    """How much an event matters; the journal's and the log's level follow it."""

    NOMINAL = 0     # a normal mission's progress
    NOTICE = 1      # not flown as planned, but no failsafe acted (a preflight check failing, an operator abort)
    FAILSAFE = 2    # a failsafe acted: the vehicle brakes, holds, lands or is released
    ERROR = 3       # a part of the daemon failed (the supervisor itself, the flight log)

    @property
    def log_level(self) -> int:
        """The Python logging level of an event of this severity."""
        return (20, 30, 30, 40)[self]


class EventCode(enum.StrEnum):
    """Every machine-readable reason the supervisor (or the loop, as a note) gives; a str, so it compares and
    serialises as its value. safety.FAILSAFE_TABLE says what each one does to the vehicle."""

    def __new__(cls, value: str, severity: Severity) -> EventCode:
        member = str.__new__(cls, value)
        member._value_ = value
        member.severity = severity
        return member

    # nominal progress
    PREFLIGHT_OK = "preflight_ok", Severity.NOMINAL
    ARMED = "armed", Severity.NOMINAL
    TAKEOFF_DONE = "takeoff_done", Severity.NOMINAL
    GOAL_REACHED = "goal_reached", Severity.NOMINAL
    STOPPED = "stopped", Severity.NOMINAL
    HOVER_DONE = "hover_done", Severity.NOMINAL
    LANDED = "landed", Severity.NOMINAL
    RECOVERED = "recovered", Severity.NOMINAL
    LOOP_RECOVERED = "loop_recovered", Severity.NOMINAL
    ENGAGED = "engaged", Severity.NOMINAL                  # the pilot switched to the companion mode in the air
    WAYPOINT_REACHED = "waypoint_reached", Severity.NOMINAL
    NEW_GOAL = "new_goal", Severity.NOMINAL                # DO_REPOSITION or a new mission replaced the goals
    HANDED_BACK = "handed_back", Severity.NOMINAL          # at the last goal: the autopilot's hold mode took over
    # on the ground, or asked for
    PREFLIGHT_FAILED = "preflight_failed", Severity.NOTICE
    PREFLIGHT_TIMEOUT = "preflight_timeout", Severity.NOTICE
    COMMAND_REJECTED = "command_rejected", Severity.NOTICE
    ARM_TIMEOUT = "arm_timeout", Severity.NOTICE
    ABORT_REQUESTED = "abort_requested", Severity.NOTICE
    # failsafes
    TELEMETRY_STALE = "telemetry_stale", Severity.FAILSAFE
    TELEMETRY_LATE = "telemetry_late", Severity.FAILSAFE
    MODE_CHANGED = "mode_changed", Severity.FAILSAFE
    DISARMED = "disarmed", Severity.FAILSAFE
    LOW_BATTERY = "low_battery", Severity.FAILSAFE
    GEOFENCE = "geofence", Severity.FAILSAFE
    ESTIMATOR_RESET = "estimator_reset", Severity.FAILSAFE
    NONFINITE_MPC = "nonfinite_mpc", Severity.FAILSAFE
    MPC_FAILING = "mpc_failing", Severity.FAILSAFE
    DEPTH_INVALID = "depth_invalid", Severity.FAILSAFE
    NONFINITE_POLICY = "nonfinite_policy", Severity.FAILSAFE
    DEPTH_STALE = "depth_stale", Severity.FAILSAFE
    BRAKE_TIMEOUT = "brake_timeout", Severity.FAILSAFE
    TAKEOFF_TIMEOUT = "takeoff_timeout", Severity.FAILSAFE
    MISSION_TIMEOUT = "mission_timeout", Severity.FAILSAFE
    LOOP_STARVED = "loop_starved", Severity.FAILSAFE
    PROXIMITY = "proximity", Severity.FAILSAFE
    TICK_FAILED = "tick_failed", Severity.FAILSAFE
    # the daemon's own parts
    SUPERVISOR_ERROR = "supervisor_error", Severity.ERROR
    LOG_STOPPED = "log_stopped", Severity.ERROR


@dataclass(frozen=True)
class SupervisorEvent:
    """A phase change (or, from_phase == to_phase, a note) with its code and a sentence of reason."""

    t_s: float
    from_phase: Phase
    to_phase: Phase
    code: EventCode         # a plain string naming a member is accepted and converted
    reason: str             # one sentence with the numbers

    def __post_init__(self) -> None:
        if not isinstance(self.code, EventCode):
            object.__setattr__(self, "code", EventCode(self.code))

    @property
    def is_transition(self) -> bool:
        return self.from_phase != self.to_phase

    def __str__(self) -> str:
        arrow = f"{self.from_phase.value} -> {self.to_phase.value}" if self.is_transition else self.from_phase.value
        return f"[{self.t_s:.3f}] {arrow}: {self.code}: {self.reason}"
