"""PX4's land detector, simplified, as a pure function of the contact history and the mode."""

from __future__ import annotations

from typing import NamedTuple

from sim_bridge.px4.modes import (
    LANDED_IN_AIR,
    LANDED_LANDING,
    LANDED_ON_GROUND,
    LANDED_TAKEOFF,
    MODE_LAND,
    MODE_TAKEOFF,
)

# On the ground this long -> landed; airborne this long -> flying.
LAND_DETECT_TIME_S = 0.5
TAKEOFF_DETECT_TIME_S = 0.3


class LandDetection(NamedTuple):
    """The detector's state after one tick, and what it announces (None, "Landing detected", "Takeoff detected")."""

    landed_state: int                   # MAV_LANDED_STATE
    ground_since_s: float | None        # when the current ground contact began (None: airborne)
    air_since_s: float | None           # when the current airborne spell began (None: on the ground)
    event: str | None


def detect_landing(landed_state: int, ground_since_s: float | None, air_since_s: float | None, t_s: float,
                   on_ground: bool, mode: tuple[int, int]) -> LandDetection:
    """One tick: contact held LAND_DETECT_TIME_S -> on ground; airborne TAKEOFF_DETECT_TIME_S -> in air;
    while not on the ground the state follows the mode (LANDING in AUTO.LAND, TAKEOFF in AUTO.TAKEOFF)."""
    event = None
    if on_ground:
        air_since_s = None
        if ground_since_s is None:
            ground_since_s = t_s
        if landed_state != LANDED_ON_GROUND and t_s - ground_since_s >= LAND_DETECT_TIME_S:
            landed_state = LANDED_ON_GROUND
            event = "Landing detected"
    else:
        ground_since_s = None
        if air_since_s is None:
            air_since_s = t_s
        if landed_state == LANDED_ON_GROUND and t_s - air_since_s >= TAKEOFF_DETECT_TIME_S:
            landed_state = LANDED_IN_AIR
            event = "Takeoff detected"
    if landed_state != LANDED_ON_GROUND:
        if mode == MODE_LAND:
            landed_state = LANDED_LANDING
        elif mode == MODE_TAKEOFF:
            landed_state = LANDED_TAKEOFF
        else:
            landed_state = LANDED_IN_AIR
    return LandDetection(landed_state, ground_since_s, air_since_s, event)
