"""PX4's mode numbers, landed and system states, and how HEARTBEAT encodes them (px4_custom_mode.h)."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink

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
NOT_RESTORED_AFTER_DISARM = (MODE_TAKEOFF, MODE_LAND, (MAIN_AUTO, SUB_RTL))

# MAV_LANDED_STATE
LANDED_UNDEFINED, LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 0, 1, 2, 3, 4
# MAV_STATE
STATE_UNINIT, STATE_STANDBY, STATE_ACTIVE, STATE_CRITICAL, STATE_EMERGENCY = 0, 3, 4, 5, 6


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

