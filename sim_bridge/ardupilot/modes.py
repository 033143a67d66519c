"""ArduCopter's mode numbers, which of them arm, and how HEARTBEAT encodes mode and state (ArduCopter mode.h,
GCS_Mavlink.cpp `base_mode()`, `vehicle_system_status()`)."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

# enum class Mode::Number (ArduCopter/mode.h).
STABILIZE, ALT_HOLD, AUTO, GUIDED, LOITER, RTL, LAND, POSHOLD, BRAKE, GUIDED_NOGPS = 0, 2, 3, 4, 5, 6, 9, 16, 17, 20
MODE_NAMES = {0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL", 7: "CIRCLE",
              9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE", 16: "POSHOLD", 17: "BRAKE", 18: "THROW",
              19: "AVOID_ADSB", 20: "GUIDED_NOGPS", 21: "SMART_RTL", 22: "FLOWHOLD", 23: "FOLLOW", 24: "ZIGZAG",
              25: "SYSTEMID", 26: "AUTOROTATE", 27: "AUTO_RTL", 28: "TURTLE"}
# The modes this simulator flies; another known mode is refused as a mode whose init failed.
SIMULATED_MODES = (STABILIZE, GUIDED, LOITER, LAND, BRAKE, GUIDED_NOGPS)
# `allows_arming()` true (mode.h; GUIDED / GUIDED_NOGPS from a GCS: ModeGuided::allows_arming()).
ARMABLE_MODES = (0, 1, 2, 5, 11, 13, 16, 22, GUIDED, GUIDED_NOGPS)
GUIDED_MODES = (GUIDED, GUIDED_NOGPS)
# 4.4/4.5's GUIDED_ENABLED rule for base_mode (4.6 sets it while the position controller runs xy).
GUIDED_ENABLED_MODES = (AUTO, RTL, LOITER, GUIDED, 7, POSHOLD, BRAKE, 21, 23, 19)
LAND_MODES = (LAND,)

# MAV_LANDED_STATE / MAV_STATE
LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 1, 2, 3, 4
STATE_STANDBY, STATE_ACTIVE, STATE_CRITICAL = 3, 4, 5


def mode_name(number: int) -> str:
    return MODE_NAMES.get(int(number), f"mode {number}")


def base_mode(mode: int, armed: bool) -> int:
    """CUSTOM_MODE_ENABLED | STABILIZE_ENABLED | MANUAL_INPUT_ENABLED, SAFETY_ARMED when armed, GUIDED_ENABLED in
    the 4.4/4.5 list of modes (so GUIDED_NOGPS never shows it)."""
    m = mavlink
    base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | m.MAV_MODE_FLAG_STABILIZE_ENABLED | m.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    if armed:
        base |= m.MAV_MODE_FLAG_SAFETY_ARMED
    if mode in GUIDED_ENABLED_MODES:
        base |= m.MAV_MODE_FLAG_GUIDED_ENABLED
    return base


def landed_state(land_complete: bool, mode: int, taking_off: bool) -> int:
    """EXTENDED_SYS_STATE.landed_state (GCS_Mavlink.cpp `landed_state()`)."""
    if land_complete:
        return LANDED_ON_GROUND
    if mode in LAND_MODES:
        return LANDED_LANDING
    if taking_off:
        return LANDED_TAKEOFF
    return LANDED_IN_AIR


def system_status(land_complete: bool, failsafe: bool) -> int:
    """CRITICAL with a failsafe active, STANDBY whenever landed (armed or not), otherwise ACTIVE."""
    if failsafe:
        return STATE_CRITICAL
    return STATE_STANDBY if land_complete else STATE_ACTIVE
