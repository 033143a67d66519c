"""The mission as a flight log's metadata holds it: written by dry-run and fly, read by the report.

Keys of the "mavrl" metadata record (old logs lack some; the report then leaves those lines out):
model_name (the manifest's; model and model_manifest_sha256 come from model_location.model_metadata), mission (JSON:
goal_enu_m, goal_tolerance_m, mission_altitude_m, geofence_radius_m, geofence_min_alt_m, geofence_max_alt_m, and
the airframe's hover_thrust, thrust_to_weight, radius_m),
world (JSON of the simulated world, sim_bridge.world format; dry runs only).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class MissionInfo:
    goal_enu_m: tuple[float, float, float] | None
    goal_tolerance_m: float
    mission_altitude_m: float
    geofence_radius_m: float
    geofence_min_alt_m: float
    geofence_max_alt_m: float
    hover_thrust: float
    thrust_to_weight: float
    radius_m: float


def flight_metadata(cfg, policy, goal_enu_m, world=None) -> dict[str, str]:
    """Metadata entries for FlightLogWriter(metadata=...): the model, the mission, the world (if simulated).
    goal_enu_m None: not known at take-off (the pilot gives it in flight)."""
    goal = None if goal_enu_m is None else [float(x) for x in np.asarray(goal_enu_m, dtype=float)]   # None: the pilot's
    meta = {"mission": json.dumps({"goal_enu_m": goal, "goal_tolerance_m": cfg.flight.goal_tolerance_m,
                                   "mission_altitude_m": cfg.flight.mission_altitude_m,
                                   "geofence_radius_m": cfg.safety.geofence_radius_m,
                                   "geofence_min_alt_m": cfg.safety.geofence_min_alt_m,
                                   "geofence_max_alt_m": cfg.safety.geofence_max_alt_m,
                                   "hover_thrust": cfg.airframe.hover_thrust,
                                   "thrust_to_weight": cfg.airframe.thrust_to_weight,
                                   "radius_m": cfg.airframe.radius_m})}
    name = getattr(getattr(policy, "manifest", None), "name", "")
    if name:
        meta["model_name"] = str(name)
    if world is not None:
        meta["world"] = world.to_json()
    return meta


def mission_info(meta: dict[str, str]) -> MissionInfo:
    """The mission from the metadata (NaN where absent); an old log's "goal_enu_m" key is read too."""
    try:
        m = json.loads(meta.get("mission", "{}"))
        if not isinstance(m, dict):
            m = {}
    except ValueError:
        m = {}
    goal = m.get("goal_enu_m")
    if goal is None and meta.get("goal_enu_m"):
        text = meta["goal_enu_m"]
        try:
            goal = json.loads(text) if text.strip().startswith("[") else [float(x) for x in text.split()]
        except ValueError:
            goal = None

    def num(key: str) -> float:
        try:
            return float(m[key])
        except (KeyError, TypeError, ValueError):
            return math.nan

    goal_t = tuple(float(x) for x in goal) if isinstance(goal, list) and len(goal) == 3 else None
    return MissionInfo(goal_t, num("goal_tolerance_m"), num("mission_altitude_m"), num("geofence_radius_m"),
                       num("geofence_min_alt_m"), num("geofence_max_alt_m"), num("hover_thrust"), num("thrust_to_weight"),
                       num("radius_m"))


def world_of(meta: dict[str, str]):
    """The simulated world the log holds, or None (a real flight, an old log, or a world that does not parse)."""
    text = meta.get("world")
    if not text:
        return None
    try:
        from sim_bridge.world.model import World
    except ImportError:
        return None
    try:
        return World.from_json(text, where="the log's world metadata")
    except ValueError:
        return None
