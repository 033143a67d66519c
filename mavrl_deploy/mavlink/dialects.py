"""PX4 and ArduPilot behind one interface: mode encoding and the meaning of the thrust field."""

from __future__ import annotations

import math

from mavrl_deploy.config import MavlinkConfig
from mavrl_deploy.mavlink.errors import UnsupportedAutopilot
from mavrl_deploy.mavlink.modes import ARDUCOPTER_MODE_BY_NAME, PX4_MODE_BY_NAME
from mavrl_deploy.mavlink.wire import mavlink

# ArduCopter's ANGLE_MAX default (centidegrees): the lean limit assumed before the parameter is read.
ARDUCOPTER_DEFAULT_ANGLE_MAX_CD = 3000.0


class Px4Dialect:
    """PX4: OFFBOARD, DO_SET_MODE(1, main, sub), thrust is normalised thrust 0..1 (docs/px4.md)."""

    name = "px4"
    companion_mode = "OFFBOARD"
    hold_mode = "AUTO.LOITER"
    land_mode = "AUTO.LAND"
    follows_position_targets = True     # OFFBOARD follows SET_POSITION_TARGET_LOCAL_NED, on the ground too
    takeoff = "position"                # the take-off climbs on position targets
    climb_rate_field = False            # SET_ATTITUDE_TARGET.thrust is thrust

    def lean_limit_deg(self, angle_max_cd: float | None) -> float:
        """PX4 takes the airframe's own tilt limit: no bound beyond it."""
        return math.inf

    def mode_params(self, mode_name: str) -> tuple[float, float, float]:
        if mode_name not in PX4_MODE_BY_NAME:
            raise ValueError(f"PX4 has no mode {mode_name!r}; expected one of {', '.join(sorted(PX4_MODE_BY_NAME))}")
        main, sub = PX4_MODE_BY_NAME[mode_name]
        return float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub)

    def thrust_field(self, thrust_norm: float, climb_rate_m_s: float | None) -> float:
        return float(min(max(thrust_norm, 0.0), 1.0))


class ArduPilotDialect:
    """ArduCopter: GUIDED or GUIDED_NOGPS, DO_SET_MODE(1, number). SET_ATTITUDE_TARGET.thrust is a
    climb rate (0.5 = hold, 1 = WPNAV_SPEED_UP up, 0 = WPNAV_SPEED_DN down) unless GUID_OPTIONS bit 3
    makes it thrust (ArduCopter mode_guided; docs/px4.md)."""

    name = "ardupilot"
    hold_mode = "BRAKE"
    land_mode = "LAND"

    def __init__(self, cfg: MavlinkConfig) -> None:
        self.companion_mode = cfg.ardupilot_mode
        self.thrust_is_thrust = cfg.ardupilot_thrust == "thrust"
        self.speed_up_m_s = cfg.ardupilot_speed_up_m_s
        self.speed_down_m_s = cfg.ardupilot_speed_down_m_s
        # GUIDED_NOGPS only follows SET_ATTITUDE_TARGET; GUIDED ignores position targets while landed, so its
        # take-off is MAV_CMD_NAV_TAKEOFF, and GUIDED_NOGPS's a positive climb rate (docs/ardupilot.md).
        self.follows_position_targets = self.companion_mode == "GUIDED"
        self.takeoff = "nav_takeoff" if self.companion_mode == "GUIDED" else "climb_rate"
        self.climb_rate_field = not self.thrust_is_thrust

    def lean_limit_deg(self, angle_max_cd: float | None) -> float:
        """ANGLE_MAX (centidegrees) as read from the autopilot; ArduCopter's default 30 deg until it arrives."""
        if angle_max_cd is None or not math.isfinite(angle_max_cd) or angle_max_cd <= 0.0:
            angle_max_cd = ARDUCOPTER_DEFAULT_ANGLE_MAX_CD
        return float(angle_max_cd) / 100.0

    def mode_params(self, mode_name: str) -> tuple[float, float, float]:
        if mode_name not in ARDUCOPTER_MODE_BY_NAME:
            raise ValueError(f"ArduCopter has no mode {mode_name!r}; expected one of "
                             f"{', '.join(sorted(ARDUCOPTER_MODE_BY_NAME))}")
        return float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(ARDUCOPTER_MODE_BY_NAME[mode_name]), 0.0

    def thrust_field(self, thrust_norm: float, climb_rate_m_s: float | None) -> float:
        if self.thrust_is_thrust:
            return float(min(max(thrust_norm, 0.0), 1.0))
        return climb_rate_to_thrust_field(climb_rate_m_s, self.speed_up_m_s, self.speed_down_m_s)


def climb_rate_to_thrust_field(climb_rate_m_s: float | None, speed_up_m_s: float, speed_down_m_s: float) -> float:
    """ArduCopter's climb-rate reading of SET_ATTITUDE_TARGET.thrust, inverted: 0.5 holds altitude,
    0.5..1 climbs at up to speed_up, 0..0.5 descends at up to speed_down. None holds altitude."""
    if climb_rate_m_s is None or not math.isfinite(climb_rate_m_s):
        return 0.5
    if climb_rate_m_s >= 0.0:
        return float(min(0.5 + 0.5 * climb_rate_m_s / speed_up_m_s, 1.0))
    return float(max(0.5 + 0.5 * climb_rate_m_s / speed_down_m_s, 0.0))


def make_dialect(autopilot: str, cfg: MavlinkConfig) -> Px4Dialect | ArduPilotDialect:
    if autopilot == "px4":
        return Px4Dialect()
    if autopilot == "ardupilot":
        return ArduPilotDialect(cfg)
    raise UnsupportedAutopilot(f"{cfg.url}: the heartbeat names autopilot {autopilot!r}; mavrl speaks PX4 and "
                               f"ArduPilot (set [mavlink] autopilot = \"px4\" or \"ardupilot\" to force one)")
