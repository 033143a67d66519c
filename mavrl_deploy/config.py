"""Typed, frozen configuration loaded from TOML, with range checks that name file, key and range.

A calibration file (one per drone, see calibration/README.md) has one table per component:
[airframe], [camera], [realsense], [mavlink], [flight], [safety], [estimator], [mpc], [policy], [logging], [sim]. Every
field below carries its unit in its name and its allowed range in `spec(...)`; unknown keys are
an error, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import math
import os
import stat
import sys
import types
import typing
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10 (Jetson images)
    import tomli as tomllib


class ConfigError(ValueError):
    """A config file is unreadable, has an unknown key, a wrong type or an out-of-range value."""


def spec(default: Any, lo: float | None = None, hi: float | None = None, doc: str = "",
         choices: tuple[str, ...] | None = None, length: int | None = None, path: bool = False) -> Any:
    """A dataclass field with its allowed range (inclusive), choices or list length; path=True for a file or
    folder (a relative one may not climb out of the folder it is read against with `..`)."""
    meta = {"lo": lo, "hi": hi, "doc": doc, "choices": choices, "length": length, "path": path}
    if isinstance(default, (list, tuple)):
        return field(default_factory=lambda d=tuple(default): d, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class AirframeConfig:
    """Physical airframe: mass, thrust model, limits (the MPC and the sim quadrotor both use it)."""

    mass_kg: float = spec(0.8, 0.05, 50.0, "take-off mass")
    hover_thrust: float = spec(0.5, 0.05, 0.95, "normalised thrust 0..1 that hovers (PX4 MPC_THR_HOVER)")
    thrust_to_weight: float = spec(3.0, 1.2, 10.0, "max collective thrust / weight")
    thrust_curve_quadratic: float = spec(0.0, 0.0, 1.0,
                                         "thrust = T_max*((1-k)*u + k*u^2), k as PX4 THR_MDL_FAC")
    motor_time_constant_s: float = spec(0.03, 0.0, 0.5, "first-order thrust lag")
    drag_coeff_per_s: tuple[float, float, float] = spec((0.3, 0.3, 0.5), 0.0, 5.0,
                                                        "linear drag per unit mass, body x,y,z", length=3)
    inertia_kg_m2: tuple[float, float, float] = spec((0.004, 0.004, 0.007), 1e-5, 10.0,
                                                     "principal inertia, body x,y,z", length=3)
    arm_length_m: float = spec(0.11, 0.02, 2.0, "centre-to-motor distance of the X layout (roll/pitch moment arm "
                               "is arm * sin 45 deg); with thrust and inertia it sets the torque authority")
    yaw_moment_per_thrust_m: float = spec(0.016, 0.001, 0.2, "propeller reaction torque per newton of thrust "
                                          "(k_torque / k_thrust; PX4 CA_ROTORn_KM)")
    max_angular_accel_rad_s2: float = spec(0.0, 0.0, 10000.0, "measured roll/pitch angular acceleration the motors "
                                           "give at hover; 0 = from thrust, arm_length_m and inertia")
    max_rate_rad_s: float = spec(4.0, 0.1, 20.0, "roll/pitch body-rate limit")
    max_yaw_rate_rad_s: float = spec(2.0, 0.1, 10.0, "yaw body-rate limit")
    max_tilt_deg: float = spec(40.0, 5.0, 80.0, "tilt limit from vertical")
    radius_m: float = spec(0.2, 0.05, 2.0, "collision radius of the airframe (props included)")


@dataclass(frozen=True)
class CameraConfig:
    """Depth camera intrinsics (pinhole, pixels) and its mounting on the body."""

    model: str = spec("d435i", doc="camera kind", choices=("d435i", "training", "sim"))
    serial: str = spec("", doc="RealSense serial number; empty = first device found")
    width_px: int = spec(848, 32, 4096, "image width")
    height_px: int = spec(480, 32, 4096, "image height")
    fx_px: float = spec(425.0, 10.0, 10000.0, "focal length x")
    fy_px: float = spec(425.0, 10.0, 10000.0, "focal length y")
    cx_px: float = spec(424.0, 0.0, 4096.0, "principal point x")
    cy_px: float = spec(240.0, 0.0, 4096.0, "principal point y")
    fps_hz: int = spec(30, 1, 300, "frame rate")
    depth_min_m: float = spec(0.2, 0.0, 5.0, "nearest valid depth")
    depth_max_m: float = spec(10.0, 1.0, 65.0, "farthest valid depth")
    baseline_m: float = spec(0.05, 0.001, 1.0, "stereo baseline (D435i: 50 mm)")
    position_body_m: tuple[float, float, float] = spec((0.1, 0.0, 0.0), -2.0, 2.0,
                                                       "camera origin in body FLU", length=3)
    rpy_body_deg: tuple[float, float, float] = spec((0.0, 0.0, 0.0), -180.0, 180.0,
                                                    "camera (x forward) roll, pitch, yaw in body FLU; "
                                                    "+pitch tilts the view down", length=3)


@dataclass(frozen=True)
class RealsenseConfig:
    """The RealSense driver (sensors/realsense.py): reconnects, clock mapping and the post-processing chain.

    The chain runs in librealsense's recommended order (decimation -> depth-to-disparity -> spatial ->
    temporal -> disparity-to-depth -> hole filling). Every filter is off by default: the network was
    trained on raw stereo depth with holes (sim_bridge/camera/ models the raw D435i, depth.py reads
    holes as far), and decimation, smoothing or hole filling would change that picture.
    """

    frame_timeout_s: float = spec(1.0, 0.1, 30.0, "no frame for this long = camera lost (USB drop): close and re-find it")
    reconnect_period_s: float = spec(0.5, 0.05, 30.0, "how often to look for the lost camera again")
    latency_s: float = spec(0.0, 0.0, 0.5, "exposure-to-arrival latency of the fastest frame; subtracted from stamps")
    clock_window_s: float = spec(5.0, 0.5, 120.0, "hardware->flight clock offset = min(arrival - hardware) over this window")
    emitter_enabled: bool = spec(True, doc="IR projector on (texture for stereo); skipped where the sensor lacks it")
    decimation: bool = spec(False, doc="decimation filter (shrinks the image: 848x480 / 2 is under the network's 256 rows)")
    decimation_magnitude: int = spec(2, 2, 8, "decimation factor")
    disparity_domain: bool = spec(True, doc="run spatial/temporal in disparity (librealsense recommends it); "
                                  "only used when one of them is on")
    spatial: bool = spec(False, doc="edge-preserving spatial smoothing")
    spatial_magnitude: int = spec(2, 1, 5, "spatial filter iterations")
    spatial_smooth_alpha: float = spec(0.5, 0.25, 1.0, "spatial filter alpha (1 = no smoothing)")
    spatial_smooth_delta: float = spec(20.0, 1.0, 50.0, "spatial filter step-size boundary (disparity units)")
    spatial_holes_fill: int = spec(0, 0, 5, "spatial filter hole filling: 0 off .. 5 unlimited")
    temporal: bool = spec(False, doc="temporal smoothing over frames (lags moving edges)")
    temporal_smooth_alpha: float = spec(0.4, 0.0, 1.0, "temporal filter alpha (1 = no smoothing)")
    temporal_smooth_delta: float = spec(20.0, 1.0, 100.0, "temporal filter step-size boundary")
    temporal_persistence: int = spec(3, 0, 8, "temporal filter persistency index (0 = off, 8 = always valid)")
    hole_filling: bool = spec(False, doc="fill no-data pixels from neighbours (depth.py reads holes as far otherwise)")
    hole_filling_mode: int = spec(1, 0, 2, "0 fill from left, 1 farthest from around, 2 nearest from around")


@dataclass(frozen=True)
class MavlinkConfig:
    """The link to the autopilot."""

    url: str = spec("udpin:127.0.0.1:14540", doc="pymavlink connection string (udpin:, udpout:, serial dev)")
    baud: int = spec(921600, 9600, 3000000, "serial baud rate")
    autopilot: str = spec("auto", doc="dialect; auto = from the heartbeat", choices=("auto", "px4", "ardupilot"))
    source_system: int = spec(1, 1, 255, "our MAVLink system id (same vehicle as the autopilot; not ArduPilot's "
                              "SYSID_MYGCS, 255 by default, or ArduCopter takes our heartbeat for the ground "
                              "station's: docs/ardupilot.md)")
    source_component: int = spec(191, 1, 255, "our component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER)")
    target_system: int = spec(1, 1, 255, "autopilot system id")
    target_component: int = spec(1, 0, 255, "autopilot component id")
    heartbeat_hz: float = spec(1.0, 0.5, 10.0, "our heartbeat rate")
    signing_key_file: str = spec("", doc="MAVLink 2 signing secret (32 bytes, mode 0600); empty = off", path=True)
    heartbeat_timeout_s: float = spec(10.0, 0.5, 300.0, "wait this long for the autopilot's first heartbeat")
    command_timeout_s: float = spec(1.0, 0.05, 10.0, "wait this long for COMMAND_ACK before resending")
    command_retries: int = spec(3, 0, 10, "resends of an unacknowledged COMMAND_LONG")
    setpoint: str = spec("attitude", doc="what the MPC's command goes out as: attitude (its body rates integrated "
                         "into an attitude target + thrust; a setpoint held after a link loss is a bounded tilt) or "
                         "rates (SET_ATTITUDE_TARGET type_mask 128; a held one keeps the vehicle rotating)",
                         choices=("attitude", "rates"))
    attitude_p_per_s: tuple[float, float, float] = spec((6.5, 6.5, 2.8), 0.5, 50.0,
                                                        "the autopilot's attitude P gains roll, pitch, yaw (PX4 "
                                                        "MC_ROLL_P, MC_PITCH_P, MC_YAW_P; ArduPilot ATC_ANG_*_P)",
                                                        length=3)
    silence_streams: bool = spec(False, doc="turn off, on this link only, the autopilot streams mavrl does not read "
                                 "(ATTITUDE once ATTITUDE_QUATERNION arrives, HIGHRES_IMU, ALTITUDE, ATTITUDE_TARGET): "
                                 "46% fewer messages to decode; their default rates come back when mavrl exits. Leave "
                                 "it off when another program reads this same link (a MAVLink router's shared "
                                 "endpoint). Off by default: in mavrl sim it also coarsens"
                                 " the telemetry grid (docs/architecture.md)")
    ardupilot_mode: str = spec("GUIDED", doc="ArduPilot companion mode", choices=("GUIDED", "GUIDED_NOGPS"))
    ardupilot_thrust: str = spec("climb_rate", doc="how ArduPilot reads SET_ATTITUDE_TARGET.thrust: climb_rate "
                                 "(0.5 = hold, the default) or thrust (GUID_OPTIONS bit 3 set)",
                                 choices=("climb_rate", "thrust"))
    ardupilot_speed_up_m_s: float = spec(2.5, 0.1, 20.0, "ArduPilot WPNAV_SPEED_UP: climb rate at thrust 1 (climb_rate)")
    ardupilot_speed_down_m_s: float = spec(1.5, 0.1, 20.0, "ArduPilot WPNAV_SPEED_DN: descent rate at thrust 0 (climb_rate)")


@dataclass(frozen=True)
class FlightConfig:
    """Mission and loop timing."""

    setpoint_rate_hz: float = spec(100.0, 50.0, 500.0, "MPC + setpoint rate")
    policy_period_s: float = spec(0.1, 0.02, 1.0, "policy step (training sim_dt; LSTM horizon depends on it)")
    mission_altitude_m: float = spec(2.5, 0.5, 50.0, "take-off altitude above home")
    goal_tolerance_m: float = spec(0.8, 0.1, 10.0, "horizontal distance that counts as arrived")
    takeoff_speed_m_s: float = spec(1.0, 0.2, 5.0, "climb speed during take-off")
    max_speed_m_s: float = spec(6.0, 0.5, 20.0, "hard horizontal speed limit")
    mission_timeout_s: float = spec(100.0, 5.0, 3600.0, "abort the avoidance phase after this")
    start: str = spec("pilot", doc="\"pilot\": never arm or switch modes; stream stand-by setpoints and fly only "
                      "once the pilot switches to OFFBOARD / GUIDED in the air, then hand back (docs/hardware.md); "
                      "\"auto\": arm, take off, fly, land (dry runs, the sim, benchmarks, tests)",
                      choices=("pilot", "auto"))
    # Loop starvation (flight/guards.py StarvationMonitor): rate setpoints need a live loop, position setpoints do not.
    starve_window_s: float = spec(1.0, 0.1, 10.0, "sliding window in which deadline misses are counted")
    starve_late_periods: float = spec(1.0, 0.0, 100.0, "a tick ending this many setpoint periods past its deadline is "
                                      "a miss (a setpoint lost; a few ms of jitter is not)")
    starve_overruns: int = spec(10, 1, 10000, "deadline misses within starve_window_s that mean the loop is starved")
    starve_stall_s: float = spec(0.25, 0.02, 10.0, "one tick ending this far past its deadline means starved")
    starve_recover_s: float = spec(2.0, 0.1, 60.0, "no deadline miss for this long -> the policy flies again")
    starve_land_s: float = spec(10.0, 0.5, 600.0, "starved for longer than this -> land")


@dataclass(frozen=True)
class SafetyConfig:
    """Failsafe thresholds (safety.py)."""

    depth_stale_s: float = spec(0.3, 0.05, 5.0, "no new depth for this long -> brake to hover")
    depth_min_valid_fraction: float = spec(0.001, 0.0, 1.0, "in the avoid phase, a depth frame with fewer pixels "
                                           "within the camera's depth_min_m..depth_max_m is unusable -> brake (0 = off)")
    telemetry_stale_s: float = spec(0.5, 0.05, 5.0, "no telemetry for this long -> hand over to autopilot")
    geofence_radius_m: float = spec(100.0, 1.0, 10000.0, "horizontal distance from home")
    geofence_max_alt_m: float = spec(20.0, 1.0, 500.0, "altitude above home")
    geofence_min_alt_m: float = spec(0.3, 0.0, 10.0, "lowest altitude while avoiding")
    battery_low_v: float = spec(13.6, 0.0, 60.0, "land below this pack voltage")
    battery_low_pct: float = spec(20.0, 0.0, 100.0, "land below this remaining charge")
    battery_low_hold_s: float = spec(2.0, 0.0, 30.0, "a low reading must last this long (voltage sags under load)")
    preflight_timeout_s: float = spec(30.0, 1.0, 600.0, "abort if the preflight checks do not pass within this")
    arm_timeout_s: float = spec(15.0, 1.0, 120.0, "abort if not armed in the companion mode within this")
    takeoff_timeout_s: float = spec(30.0, 2.0, 300.0, "land if the mission altitude is not reached within this")
    takeoff_tolerance_m: float = spec(0.3, 0.05, 5.0, "altitude error that ends the take-off")
    brake_speed_m_s: float = spec(0.3, 0.05, 5.0, "horizontal speed below which braking has stopped the drone")
    estimator_reset_brake_m: float = spec(0.5, 0.0, 100.0, "an EKF reset that moves the local position less than "
                                          "this (EKF2's in-flight heading reset: centimetres) moves the goal and is "
                                          "logged, but does not brake; 0 = brake on every reset")
    brake_recover_s: float = spec(1.0, 0.1, 30.0, "a cleared fault must stay cleared this long to resume avoiding")
    brake_timeout_s: float = spec(10.0, 1.0, 300.0, "land if a braking fault lasts longer than this")
    hover_s: float = spec(2.0, 0.0, 60.0, "hover at the goal this long before landing")
    # The proximity guard (proximity_guard.py), below the network: like PX4's collision prevention (CP_DIST).
    proximity_guard: bool = spec(True, doc="cap the speed toward anything in the braking envelope of the raw depth, "
                                 "brake when that cannot stop in time")
    proximity_margin_m: float = spec(0.5, 0.0, 10.0, "kept free beyond airframe.radius_m (PX4 CP_DIST)")
    proximity_latency_s: float = spec(0.25, 0.0, 2.0, "depth exposure to the vehicle's reaction (PX4 CP_DELAY)")
    proximity_decel_m_s2: float = spec(3.0, 0.5, 20.0, "braking deceleration the guard counts on")
    proximity_unknown_fraction: float = spec(0.6, 0.05, 1.0, "share of the ground expected in range ahead that "
                                             "is missing from which on the flight direction is unknown, not free")
    proximity_memory_s: float = spec(1.0, 0.0, 10.0, "points seen ahead count this long while it reads no data")
    proximity_guide_angle_deg: float = spec(30.0, 0.0, 90.0, "when the flight direction is capped, the guard may turn "
                                            "it up to this far either way toward a freer one (PX4 CP_GUIDE_ANG); 0 = "
                                            "never")


@dataclass(frozen=True)
class EstimatorConfig:
    """The Kalman filter over autopilot telemetry (estimator.py)."""

    model: str = spec("cv", doc="motion model: constant velocity or constant acceleration", choices=("cv", "ca"))
    accel_noise_m_s2: float = spec(3.0, 0.01, 100.0, "cv: white-acceleration process noise (std)")
    jerk_noise_m_s3: float = spec(10.0, 0.01, 1000.0, "ca: white-jerk process noise (std)")
    pos_noise_m: float = spec(0.05, 0.001, 10.0, "std of a telemetry position")
    vel_noise_m_s: float = spec(0.1, 0.001, 10.0, "std of a telemetry velocity")
    history_s: float = spec(2.0, 0.1, 30.0, "how far back state_at() can look (image latency)")
    max_predict_s: float = spec(0.5, 0.01, 5.0, "longest extrapolation; further requests are clamped and flagged")
    reset_jump_m: float = spec(1.0, 0.05, 100.0, "a position innovation this large that fails the gate resets the filter")


@dataclass(frozen=True)
class MpcConfig:
    """The acceleration -> rates/thrust MPC (mpc/)."""

    horizon_steps: int = spec(10, 5, 100, "shooting intervals")
    horizon_s: float = spec(1.0, 0.1, 5.0, "prediction horizon")
    solve_deadline_ms: float = spec(5.0, 0.5, 50.0, "a slower solve uses the geometric fallback")
    weight_accel: float = spec(10.0, 0.0, 1e4, "acceleration tracking")
    weight_vel: float = spec(1.0, 0.0, 1e4, "tracking of the velocity the acceleration implies")
    weight_yaw_rate: float = spec(5.0, 0.0, 1e4, "yaw-rate tracking")
    weight_rate: float = spec(0.1, 0.0, 1e4, "body-rate effort")
    weight_smooth: float = spec(0.1, 0.0, 1e4, "input slew: thrust rate and angular acceleration (command minus "
                                "the lagged state)")
    weight_authority: float = spec(0.0, 0.0, 1e4, "roll/pitch angular acceleration as a share of what the airframe's "
                                   "motors give at hover (airframe_limits.py): keeps the plan well inside a small torque "
                                   "authority (calibration/px4-sih.toml: 100); 0 = only the hard authority rows")
    weight_tilt_slack: float = spec(1e4, 1.0, 1e8, "penalty (L1 and L2) on exceeding the tilt limit (soft constraint)")
    min_thrust_norm: float = spec(0.1, 0.0, 0.5, "lowest thrust command, keeps attitude authority (PX4 MPC_THR_MIN 0.12)")
    tilt_margin_deg: float = spec(3.0, 0.0, 20.0, "plan this far inside airframe.max_tilt_deg (inner-loop overshoot)")
    reference_period_s: float = spec(0.1, 0.01, 1.0, "implied-velocity reference restarts from the measured "
                                     "velocity at least this often (the policy step)")
    codegen: bool = spec(True, doc="compile the real-time iteration to C once and cache it; else CasADi's interpreter")
    fallback_attitude_gain_per_s: float = spec(6.5, 1.0, 30.0, "geometric fallback: tilt error -> body rate (PX4 MC_ROLL_P)")
    rate_time_constant_s: float = spec(0.07, 0.0, 0.5, "first-order model of the autopilot's body-rate loop: the "
                                       "63 % rise time of a rate step (the sim's: 70 ms; 0 = instantaneous)")
    first_step_s: float = spec(0.02, 0.0, 1.0, "first shooting interval; later ones grow geometrically to fill "
                               "horizon_s (0 = uniform horizon_s / horizon_steps)")


@dataclass(frozen=True)
class PolicyConfig:
    """ONNX Runtime execution of the model."""

    model_dir: str = spec("models/default", doc="model folder with manifest.json (relative to the package root or absolute)",
                          path=True)
    providers: tuple[str, ...] = spec(("CPUExecutionProvider",),
                                      doc="ONNX Runtime providers in order of preference")
    intra_op_threads: int = spec(1, 1, 64, "ONNX Runtime intra-op threads")
    gravity_align: bool = spec(False, doc="re-project depth into a level virtual camera")


@dataclass(frozen=True)
class LoggingConfig:
    """MCAP flight logs."""

    directory: str = spec("logs", doc="where flight logs go", path=True)
    flush_period_s: float = spec(1.0, 0.05, 60.0, "a killed process loses at most this much")
    depth_rate_hz: float = spec(10.0, 0.0, 30.0, "depth images logged per second")
    recon_rate_hz: float = spec(1.0, 0.0, 10.0, "decoder reconstructions logged per second; 0 = off")
    chunk_size_kb: int = spec(1024, 16, 65536, "MCAP chunk size; a chunk is also closed every flush_period_s")
    compression: str = spec("zstd", doc="MCAP chunk compression", choices=("zstd", "lz4", "none"))
    queue_limit_mb: float = spec(64.0, 1.0, 4096.0, "messages waiting for the writer thread beyond this are dropped")


@dataclass(frozen=True)
class SimConfig:
    """The simulated autopilot and camera (sim_bridge)."""

    physics_rate_hz: float = spec(500.0, 500.0, 5000.0, "integration rate")
    telemetry_rate_hz: float = spec(50.0, 50.0, 250.0, "attitude / IMU stream rate")
    depth_noise: str = spec("parametric", doc="stereo error model", choices=("off", "parametric", "sgm"))
    battery_cells: int = spec(4, 1, 14, "LiPo cells in series")
    battery_capacity_mah: float = spec(1500.0, 100.0, 50000.0, "pack capacity")
    seed: int = spec(0, 0, 2**31 - 1, "noise seed")
    gust_std_m_s2: float = spec(0.05, 0.0, 5.0, "random gust on the sim quadrotor: std of a 1 s Gauss-Markov acceleration")


@dataclass(frozen=True)
class DroneConfig:
    """One drone: the whole calibration file."""

    name: str = spec("drone", doc="a name for logs")
    airframe: AirframeConfig = field(default_factory=AirframeConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    realsense: RealsenseConfig = field(default_factory=RealsenseConfig)
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    flight: FlightConfig = field(default_factory=FlightConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    mpc: MpcConfig = field(default_factory=MpcConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    sim: SimConfig = field(default_factory=SimConfig)


def _data_root() -> Path:
    """Where calibration/ and models/ live: beside the packages in a clone or an editable install;
    under <prefix>/share/mavrl after a plain `pip install .` (pyproject's data-files)."""
    source = Path(__file__).resolve().parent.parent
    if (source / "calibration").is_dir():
        return source
    installed = Path(sys.prefix) / "share" / "mavrl"
    return installed if installed.is_dir() else source


PACKAGE_ROOT = _data_root()
CALIBRATION_DIR = PACKAGE_ROOT / "calibration"
SIM_CONFIG_PATH = CALIBRATION_DIR / "sim.toml"


def _describe_range(meta: dict) -> str:
    if meta.get("choices"):
        return "one of " + ", ".join(repr(c) for c in meta["choices"])
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and hi is not None:
        return f"[{lo}, {hi}]"
    if lo is not None:
        return f">= {lo}"
    if hi is not None:
        return f"<= {hi}"
    return "any"


# Unicode control, format (bidi overrides, zero-width) and line/paragraph separator characters.
_UNPRINTABLE = frozenset({"Cc", "Cf", "Zl", "Zp"})
# A calibration file is a few kB; this bounds what a wrong path (/dev/zero, a disk image) can make us read.
MAX_CONFIG_BYTES = 1 << 20
# The tables a drone's calibration file must have: its airframe, its camera and its autopilot link have no
# default that is right for any particular drone (the rest do: calibration/README.md).
REQUIRED_TABLES = ("airframe", "camera", "mavlink")


def _check_scalar(where: str, key: str, value: Any, typ: type, meta: dict) -> Any:
    rng = _describe_range(meta)
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: {key} = {value!r} is not a boolean; expected true or false")
        return value
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: {key} = {value!r} is not a string; expected {rng}")
        if meta.get("choices") and value not in meta["choices"]:
            raise ConfigError(f"{where}: {key} = {value!r} is out of range; expected {rng}")
        bad = next((c for c in value if unicodedata.category(c) in _UNPRINTABLE), None)
        if bad is not None:     # printed in logs and on terminals: an escape sequence there rewrites what is shown
            raise ConfigError(f"{where}: {key} = {value!r} contains the control character {bad!r}; expected "
                              "printable text")
        if meta.get("path") and not os.path.isabs(value) and ".." in Path(value).parts:
            raise ConfigError(f"{where}: {key} = {value!r} climbs out of its base folder with '..'; expected a "
                              "path inside it, or an absolute path")
        return value
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: {key} = {value!r} is not an integer; expected {rng}")
    elif typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: {key} = {value!r} is not a number; expected {rng}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{where}: {key} = {value!r} is not finite; expected {rng}")
    lo, hi = meta.get("lo"), meta.get("hi")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ConfigError(f"{where}: {key} = {value!r} is out of range; expected {rng}")
    return value


def _build(cls: type, table: Any, where: str, prefix: str) -> Any:
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: [{prefix.rstrip('.')}] must be a table, got {table!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    odd = [k for k in table if not isinstance(k, str)]
    if odd:     # from_dict callers pass JSON-like dicts; TOML keys are always strings
        raise ConfigError(f"{where}: [{prefix.rstrip('.')}] key {odd[0]!r} is not a string; expected one of "
                          + ", ".join(prefix + k for k in fields))
    unknown = sorted(set(table) - set(fields))
    if unknown:
        key = prefix + unknown[0]
        raise ConfigError(f"{where}: unknown key {key} = {table[unknown[0]]!r}; expected one of "
                          + ", ".join(prefix + k for k in fields))
    kwargs = {}
    for name, value in table.items():
        f, typ, key = fields[name], hints[name], prefix + name
        if dataclasses.is_dataclass(typ):
            kwargs[name] = _build(typ, value, where, key + ".")
            continue
        origin = typing.get_origin(typ)
        if origin is tuple:
            args = typing.get_args(typ)
            elem = args[0]
            length = f.metadata.get("length")
            if not isinstance(value, list):
                raise ConfigError(f"{where}: {key} = {value!r} is not a list; expected "
                                  f"{length or 'any number of'} values in {_describe_range(f.metadata)}")
            if length is not None and len(value) != length:
                raise ConfigError(f"{where}: {key} = {value!r} has {len(value)} values; expected {length} "
                                  f"in {_describe_range(f.metadata)}")
            kwargs[name] = tuple(_check_scalar(where, f"{key}[{i}]", v, elem, f.metadata)
                                 for i, v in enumerate(value))
        elif origin in (typing.Union, types.UnionType):
            raise ConfigError(f"{where}: {key}: unsupported field type {typ}")
        else:
            kwargs[name] = _check_scalar(where, key, value, typ, f.metadata)
    return cls(**kwargs)


def from_dict(cls: type, table: dict, where: str = "<dict>") -> Any:
    """Build config dataclass `cls` from a plain dict, with the same checks as a file."""
    return _build(cls, table, where, "")


def _read_config_bytes(path: Path) -> bytes:
    """The file's bytes: a regular file of at most MAX_CONFIG_BYTES (a FIFO or a device is refused, not read)."""
    try:
        # O_NONBLOCK: opening a FIFO with no writer would otherwise wait forever.
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config: {exc.strerror}") from exc
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            kind = "a folder" if stat.S_ISDIR(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode) else \
                "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else "not a regular file"
            raise ConfigError(f"{path}: is {kind}; expected a TOML calibration file")
        data = b""
        while len(data) <= MAX_CONFIG_BYTES:
            chunk = os.read(fd, MAX_CONFIG_BYTES + 1 - len(data))
            if not chunk:
                break
            data += chunk
        if len(data) > MAX_CONFIG_BYTES:
            raise ConfigError(f"{path}: larger than {MAX_CONFIG_BYTES} bytes; expected a calibration file of a few kB")
        return data
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config: {exc.strerror}") from exc
    finally:
        os.close(fd)


def _parse_toml(path: Path) -> dict:
    data = _read_config_bytes(path)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:     # TOML is UTF-8 by definition (toml.io 1.0 "Spec")
        raise ConfigError(f"{path}: not UTF-8 text at byte {exc.start} ({exc.reason}); TOML files are UTF-8") from exc
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    except RecursionError as exc:       # tomllib recurses once per nested array or inline table
        raise ConfigError(f"{path}: not valid TOML: arrays or inline tables nested too deeply") from exc


def load_config(path: str | Path, cls: type = DroneConfig) -> Any:
    """Load a TOML calibration file into a frozen dataclass; raises ConfigError naming file and key."""
    path = Path(path)
    return _build(cls, _parse_toml(path), str(path), "")


def load_drone_config(path: str | Path) -> DroneConfig:
    """A drone's calibration file as every command reads it: load_config, and REQUIRED_TABLES present, so an
    empty or partial file is an error instead of a drone made of defaults."""
    path = Path(path)
    table = _parse_toml(path)
    cfg = _build(DroneConfig, table, str(path), "")
    missing = [t for t in REQUIRED_TABLES if t not in table]
    if missing:
        raise ConfigError(f"{path}: missing the " + ", ".join(f"[{t}]" for t in missing)
                          + (" table" if len(missing) == 1 else " tables") + "; a drone's calibration file needs "
                          + ", ".join(f"[{t}]" for t in REQUIRED_TABLES) + " (see calibration/README.md)")
    return cfg


def load_sim_config() -> DroneConfig:
    """The shipped simulated drone (calibration/sim.toml)."""
    return load_drone_config(SIM_CONFIG_PATH)


def describe(cls: type = DroneConfig, prefix: str = "") -> list[str]:
    """One line per field: key, default, range and doc (for `mavrl config schema` and docs)."""
    lines = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        typ = hints[f.name]
        if dataclasses.is_dataclass(typ):
            lines.extend(describe(typ, prefix + f.name + "."))
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        lines.append(f"{prefix}{f.name} = {default!r}  range {_describe_range(f.metadata)}  # {f.metadata.get('doc', '')}")
    return lines
