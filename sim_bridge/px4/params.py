"""The PX4 parameters the simulated autopilot emulates, and PX4's wire encoding of their values."""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

from mavrl_deploy.config import DroneConfig
from sim_bridge.px4.ids import COMPONENT_ID, SYSTEM_ID


@dataclass(frozen=True)
class ParamSpec:
    """One emulated PX4 parameter."""

    default: float
    is_int: bool
    doc: str


def px4_params(cfg: DroneConfig) -> dict[str, ParamSpec]:
    af = cfg.airframe
    att_p = cfg.mavlink.attitude_p_per_s  # the gains the flight daemon's attitude targets are built for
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
        "MPC_VEL_MANUAL": ParamSpec(10.0, False, "position mode: horizontal speed at full stick (m/s)"),
        "MPC_MAN_Y_MAX": ParamSpec(150.0, False, "position mode: yaw rate at full stick (deg/s)"),
        "MPC_HOLD_DZ": ParamSpec(0.1, False, "position mode: stick dead zone (0..1)"),
        "COM_RC_LOSS_T": ParamSpec(0.5, False, "sticks (MANUAL_CONTROL) older than this (s) count as centred"),
        "MPC_TILTMAX_AIR": ParamSpec(af.max_tilt_deg, False, "tilt limit (deg)"),
        "MC_ROLL_P": ParamSpec(att_p[0], False, "roll attitude gain (1/s)"),
        "MC_PITCH_P": ParamSpec(att_p[1], False, "pitch attitude gain (1/s)"),
        "MC_YAW_P": ParamSpec(att_p[2], False, "yaw attitude gain (1/s)"),
        "MC_ROLLRATE_MAX": ParamSpec(math.degrees(af.max_rate_rad_s), False, "roll rate limit (deg/s)"),
        "MC_PITCHRATE_MAX": ParamSpec(math.degrees(af.max_rate_rad_s), False, "pitch rate limit (deg/s)"),
        "MC_YAWRATE_MAX": ParamSpec(math.degrees(af.max_yaw_rate_rad_s), False, "yaw rate limit (deg/s)"),
        "MAV_SYS_ID": ParamSpec(SYSTEM_ID, True, "system id (read-only here)"),
        "MAV_COMP_ID": ParamSpec(COMPONENT_ID, True, "component id (read-only here)"),
        "MAV_TYPE": ParamSpec(mavlink.MAV_TYPE_QUADROTOR, True, "vehicle type (read-only here)"),
    }


READ_ONLY_PARAMS = ("MAV_SYS_ID", "MAV_COMP_ID", "MAV_TYPE", "MPC_THR_HOVER")


# The largest MAVLink 2 message id (24 bits).
MAX_MSG_ID = (1 << 24) - 1


def whole_command_param(value: float, high: int) -> int | None:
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



def param_value_message(specs: dict[str, ParamSpec], params: dict[str, float], name: str):
    """PARAM_VALUE for one parameter (INT32 values carry the integer's bytes in the float field, as PX4 does)."""
    spec = specs[name]
    value = params[name]
    if spec.is_int:
        wire, ptype = int_param_to_float(int(value)), mavlink.MAV_PARAM_TYPE_INT32
    else:
        wire, ptype = float(value), mavlink.MAV_PARAM_TYPE_REAL32
    return mavlink.MAVLink_param_value_message(name.encode(), wire, ptype, len(specs), list(specs).index(name))


def param_set_value(spec: ParamSpec, name: str, current: float, wire_value: float,
                    wire_type: int) -> tuple[float, list[str]]:
    """The value a PARAM_SET leaves, and the warnings PX4 would print, in order.
    Read-only and non-finite values leave `current`."""
    if name in READ_ONLY_PARAMS:
        return current, []
    warnings = []
    if spec.is_int and wire_type != mavlink.MAV_PARAM_TYPE_INT32 and not math.isfinite(wire_value):
        value = math.nan     # a NaN/inf float for an integer parameter: kept as it was
    elif spec.is_int:
        value = float(float_to_int_param(wire_value) if wire_type == mavlink.MAV_PARAM_TYPE_INT32
                      else round(wire_value))
        if name == "COM_OBL_RC_ACT" and int(value) not in (0, 4, 5):
            value = current
            warnings.append("COM_OBL_RC_ACT: the sim supports 0, 4 and 5")
    else:
        value = float(wire_value)
    if math.isfinite(value):
        return value, warnings
    warnings.append(f"Parameter {name}: {value} rejected")
    return current, warnings
