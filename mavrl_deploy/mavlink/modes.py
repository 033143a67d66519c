"""Autopilot flight modes and landed state, decoded from HEARTBEAT and EXTENDED_SYS_STATE numbers."""

from __future__ import annotations

from mavrl_deploy.mavlink.wire import mavutil
from mavrl_deploy.records import FlightMode, LandedState  # records that cross stages: records.py holds them

# PX4 custom_mode packs main mode in bits 16-23 and sub mode in bits 24-31 (px4_custom_mode.h;
# docs/px4.md). Names as PX4 and QGroundControl print them.
PX4_MAIN_MODES = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED",
                  8: "RATTITUDE", 9: "SIMPLE", 10: "TERMINATION"}
PX4_AUTO_SUB_MODES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND", 8: "FOLLOW_TARGET",
                      9: "PRECLAND", 10: "VTOL_TAKEOFF"}
PX4_POSCTL_SUB_MODES = {1: "ORBIT", 2: "SLOW"}
PX4_MODE_BY_NAME: dict[str, tuple[int, int]] = {name: (main, 0) for main, name in PX4_MAIN_MODES.items() if main != 4}
PX4_MODE_BY_NAME.update({f"AUTO.{name}": (4, sub) for sub, name in PX4_AUTO_SUB_MODES.items()})
PX4_MODE_BY_NAME.update({f"POSCTL.{name}": (3, sub) for sub, name in PX4_POSCTL_SUB_MODES.items()})
# ArduCopter custom_mode numbers (pymavlink's table, from ArduCopter's Mode::Number).
ARDUCOPTER_MODES: dict[int, str] = dict(mavutil.mode_mapping_acm)
ARDUCOPTER_MODE_BY_NAME = {name: number for number, name in ARDUCOPTER_MODES.items()}

UNKNOWN_MODE = FlightMode("unknown", "UNKNOWN", 0)


def decode_mode(autopilot: str, custom_mode: int) -> FlightMode:
    """HEARTBEAT.custom_mode -> FlightMode for a dialect ("px4" or "ardupilot")."""
    custom_mode = int(custom_mode)
    if autopilot == "px4":
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        base = PX4_MAIN_MODES.get(main)
        if base is None:
            name = f"UNKNOWN({main},{sub})"
        elif main == 4:
            name = f"AUTO.{PX4_AUTO_SUB_MODES.get(sub, f'UNKNOWN{sub}')}"
        elif main == 3 and sub in PX4_POSCTL_SUB_MODES:
            name = f"POSCTL.{PX4_POSCTL_SUB_MODES[sub]}"
        else:
            name = base
        return FlightMode("px4", name, custom_mode, main, sub)
    if autopilot == "ardupilot":
        return FlightMode("ardupilot", ARDUCOPTER_MODES.get(custom_mode, f"UNKNOWN({custom_mode})"), custom_mode,
                          custom_mode, 0)
    return FlightMode("unknown", f"UNKNOWN({custom_mode})", custom_mode)


def decode_landed_state(value: int) -> LandedState:
    """EXTENDED_SYS_STATE.landed_state -> LandedState (UNDEFINED for a number MAVLink does not define)."""
    try:
        return LandedState(int(value))
    except ValueError:
        return LandedState.UNDEFINED
