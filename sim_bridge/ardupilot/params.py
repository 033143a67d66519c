"""The ArduCopter parameters the simulated ArduCopter emulates (defaults as ArduCopter 4.5/4.6 and SITL's
copter.parm), how ArduPilot puts them on the wire, and the controller tuning they imply for the shared
quadrotor controllers (sim_bridge.px4.controllers, which read PX4-named gains)."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

from mavrl_deploy.config import DroneConfig
from sim_bridge.px4.params import ParamSpec, px4_params

# GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET.thrust is thrust, not a climb rate (Parameters.cpp).
GUID_OPTIONS_THRUST_AS_THRUST = 8


def ardupilot_params(cfg: DroneConfig) -> dict[str, ParamSpec]:
    return {
        "GUID_OPTIONS": ParamSpec(0, True, "bit 3 (8): SET_ATTITUDE_TARGET thrust is thrust, not climb rate"),
        "GUID_TIMEOUT": ParamSpec(3.0, False, "attitude/velocity targets older than this (s) are dropped (floor 0.1)"),
        "WPNAV_SPEED_UP": ParamSpec(250.0, False, "climb rate at thrust 1 in climb-rate mode, take-off climb (cm/s)"),
        "WPNAV_SPEED_DN": ParamSpec(150.0, False, "descent rate at thrust 0 in climb-rate mode (cm/s)"),
        "ANGLE_MAX": ParamSpec(3000, True, "lean angle limit (centidegrees)"),
        "DISARM_DELAY": ParamSpec(10, True, "disarm this long (s) after landing or arming without take-off (0 = off)"),
        "LAND_SPEED": ParamSpec(50.0, False, "final landing descent speed (cm/s)"),
        "LAND_SPEED_HIGH": ParamSpec(0.0, False, "landing descent above LAND_ALT_LOW (cm/s; 0 = WPNAV_SPEED_DN)"),
        "LAND_ALT_LOW": ParamSpec(1000.0, False, "altitude below which LAND slows to LAND_SPEED (cm)"),
        "MOT_THST_HOVER": ParamSpec(cfg.airframe.hover_thrust, False, "hover throttle"),
        "SYSID_THISMAV": ParamSpec(1, True, "system id (read-only here)"),
        "SYSID_MYGCS": ParamSpec(255, True, "the ground station's system id (its heartbeat arms the GCS failsafe)"),
        "FS_GCS_ENABLE": ParamSpec(0, True, "GCS heartbeat loss failsafe (0 off)"),
        "FS_GCS_TIMEOUT": ParamSpec(5.0, False, "GCS heartbeat loss timeout (s)"),
        "ATC_ANG_RLL_P": ParamSpec(cfg.mavlink.attitude_p_per_s[0], False, "roll angle gain (1/s)"),
        "ATC_ANG_PIT_P": ParamSpec(cfg.mavlink.attitude_p_per_s[1], False, "pitch angle gain (1/s)"),
        "ATC_ANG_YAW_P": ParamSpec(cfg.mavlink.attitude_p_per_s[2], False, "yaw angle gain (1/s)"),
    }


READ_ONLY_PARAMS = ("SYSID_THISMAV", "MOT_THST_HOVER")


def param_type(spec: ParamSpec) -> int:
    return mavlink.MAV_PARAM_TYPE_INT16 if spec.is_int else mavlink.MAV_PARAM_TYPE_REAL32


def param_value_message(specs: dict[str, ParamSpec], params: dict[str, float], name: str):
    """PARAM_VALUE as ArduPilot sends it: the value as a float whatever its type (no byte-wise encoding)."""
    return mavlink.MAVLink_param_value_message(name.encode(), float(params[name]), param_type(specs[name]),
                                               len(specs), list(specs).index(name))


def controller_tuning(cfg: DroneConfig, params: dict[str, float]) -> dict[str, float]:
    """The gains the shared controllers read: PX4's defaults for the loops ArduCopter tunes differently, with the
    limits that ArduCopter's own parameters set (lean angle, climb and descent speed, angle gains)."""
    tuning = {k: float(v.default) for k, v in px4_params(cfg).items()}
    tuning.update({"MPC_TILTMAX_AIR": params["ANGLE_MAX"] / 100.0,
                   "MPC_Z_VEL_MAX_UP": params["WPNAV_SPEED_UP"] / 100.0,
                   "MPC_Z_VEL_MAX_DN": params["WPNAV_SPEED_DN"] / 100.0,
                   "MC_ROLL_P": params["ATC_ANG_RLL_P"], "MC_PITCH_P": params["ATC_ANG_PIT_P"],
                   "MC_YAW_P": params["ATC_ANG_YAW_P"]})
    return tuning
