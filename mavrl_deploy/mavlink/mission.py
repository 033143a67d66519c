"""Goals from the ground station: the mission the pilot uploaded to the autopilot, read back with the MAVLink mission
protocol (mavlink.io/en/services/mission.html), and "Go to location" (MAV_CMD_DO_REPOSITION), as ENU goals.

- `MissionDownload` is the client side of a download, socket-free: `start(now)` gives MISSION_REQUEST_LIST, each
  `on_message(msg, now)` the next request (MISSION_REQUEST_INT per item), `tick(now)` the resend of a request that
  went unanswered for RETRY_S (at most RETRIES times); once every item is in it sends MISSION_ACK and is `done`.
  It fails (`error`) on an autopilot MISSION_ACK error or when the retries run out.
- `waypoints_from_items` turns the items into ENU waypoints, checked where they enter: each position command
  (NAV_WAYPOINT, NAV_LOITER_*) in a global frame (MAV_FRAME_GLOBAL[_INT], .._RELATIVE_ALT[_INT]: latitude and
  longitude around HOME_POSITION, altitude AMSL or above home) or a local one (MAV_FRAME_LOCAL_NED / LOCAL_ENU:
  metres * 1e4 in x, y of MISSION_ITEM_INT) becomes a goal in order; commands without a position (speed, camera,
  the autopilot's own take-off, land and return) are left to the autopilot and the pilot, and named in `skipped`.
  A latitude outside the globe, a non-finite altitude, an unknown frame or a waypoint further than MAX_RANGE_M
  from home raises MissionError naming the item.
- `goal_from_reposition` does the same for DO_REPOSITION's position (COMMAND_INT: degrees * 1e7; COMMAND_LONG:
  degrees; altitude per frame, NaN = the vehicle's own).
Flat earth around home: the error over MAX_RANGE_M is centimetres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mavrl_deploy.mavlink.errors import MavlinkError
from mavrl_deploy.mavlink.wire import mavlink

EARTH_RADIUS_M = 6_378_137.0
# A mission goal further than this from home is a typo or another site's plan, not an avoidance flight.
MAX_RANGE_M = 5_000.0
RETRY_S = 0.5                # the mission protocol's default item timeout is 250 ms-1.5 s; PX4 answers in under 10 ms
RETRIES = 5
INT32_MAX = 2**31 - 1        # COMMAND_INT's "x, y unused"

POSITION_COMMANDS = (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_LOITER_UNLIM, mavlink.MAV_CMD_NAV_LOITER_TIME,
                     mavlink.MAV_CMD_NAV_LOITER_TURNS, mavlink.MAV_CMD_NAV_LOITER_TO_ALT)
GLOBAL_AMSL_FRAMES = (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT)
GLOBAL_REL_FRAMES = (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
LOCAL_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_LOCAL_ENU)


class MissionError(MavlinkError):
    """The mission cannot be read or flown as it is (the message names the item and the field)."""


@dataclass(frozen=True)
class HomeGlobal:
    """HOME_POSITION: where home is on the globe and in the autopilot's local frame (ENU)."""

    lat_e7: int
    lon_e7: int
    alt_amsl_m: float
    home_enu_m: tuple[float, float, float]


@dataclass(frozen=True)
class Waypoint:
    """One goal of the mission: the item's sequence number in the autopilot's plan and where to go (ENU)."""

    seq: int
    pos_enu_m: tuple[float, float, float]


@dataclass(frozen=True)
class MissionPlan:
    """The waypoints to fly in order and the items left to the autopilot ((seq, MAV_CMD) each)."""

    waypoints: tuple[Waypoint, ...]
    skipped: tuple[tuple[int, int], ...]


def enu_offset_m(lat_e7: float, lon_e7: float, home: HomeGlobal) -> tuple[float, float]:
    """East, north (m) of a latitude, longitude (degrees * 1e7) from home, flat earth."""
    north = math.radians((lat_e7 - home.lat_e7) * 1e-7) * EARTH_RADIUS_M
    east = math.radians((lon_e7 - home.lon_e7) * 1e-7) * EARTH_RADIUS_M * math.cos(math.radians(home.lat_e7 * 1e-7))
    return east, north


def _global_point(what: str, lat_e7: float, lon_e7: float, alt_m: float, frame: int,
                  home: HomeGlobal) -> tuple[float, float, float]:
    if not (math.isfinite(lat_e7) and abs(lat_e7) <= 90e7):
        raise MissionError(f"{what}: latitude {lat_e7 * 1e-7:g} deg is not on the globe")
    if not (math.isfinite(lon_e7) and abs(lon_e7) <= 180e7):
        raise MissionError(f"{what}: longitude {lon_e7 * 1e-7:g} deg is not on the globe")
    if not math.isfinite(alt_m):
        raise MissionError(f"{what}: altitude {alt_m} is not a number")
    east, north = enu_offset_m(lat_e7, lon_e7, home)
    up = alt_m if frame in GLOBAL_REL_FRAMES else alt_m - home.alt_amsl_m
    h = home.home_enu_m
    return h[0] + east, h[1] + north, h[2] + up


def _checked_range(what: str, pos: tuple[float, float, float], home: HomeGlobal) -> tuple[float, float, float]:
    dist = math.dist(pos, home.home_enu_m)
    if not dist <= MAX_RANGE_M:
        raise MissionError(f"{what}: {dist:.0f} m from home (more than {MAX_RANGE_M:.0f} m): not flown")
    return pos


def waypoints_from_items(items, home: HomeGlobal) -> MissionPlan:
    """The MISSION_ITEM_INT messages of a mission, in order, as a MissionPlan (see the module docstring)."""
    waypoints, skipped = [], []
    for item in items:
        what = f"mission item {item.seq} ({_cmd_name(item.command)})"
        if item.command not in POSITION_COMMANDS:
            skipped.append((int(item.seq), int(item.command)))
            continue
        if item.frame in GLOBAL_AMSL_FRAMES + GLOBAL_REL_FRAMES:
            pos = _global_point(what, float(item.x), float(item.y), float(item.z), item.frame, home)
        elif item.frame in LOCAL_FRAMES:
            x_m, y_m, z_m = item.x * 1e-4, item.y * 1e-4, float(item.z)
            if not math.isfinite(z_m):
                raise MissionError(f"{what}: z {z_m} is not a number")
            pos = (y_m, x_m, -z_m) if item.frame == mavlink.MAV_FRAME_LOCAL_NED else (x_m, y_m, z_m)
        else:
            raise MissionError(f"{what}: frame {item.frame} is not a global or local position frame")
        waypoints.append(Waypoint(int(item.seq), _checked_range(what, pos, home)))
    return MissionPlan(tuple(waypoints), tuple(skipped))


def goal_from_reposition(msg, home: HomeGlobal, pos_enu_m) -> tuple[float, float, float]:
    """MAV_CMD_DO_REPOSITION's target (COMMAND_INT or COMMAND_LONG) in ENU; `pos_enu_m` gives the altitude a NaN
    param7 keeps. Raises MissionError for a missing or invalid position."""
    is_int = msg.get_type() == "COMMAND_INT"
    lat, lon, alt = (float(msg.x), float(msg.y), float(msg.z)) if is_int else (msg.param5, msg.param6, msg.param7)
    frame = int(msg.frame) if is_int else mavlink.MAV_FRAME_GLOBAL
    if is_int and (lat == INT32_MAX or lon == INT32_MAX) or not (math.isfinite(lat) and math.isfinite(lon)):
        raise MissionError("DO_REPOSITION: no latitude, longitude given")
    if frame not in GLOBAL_AMSL_FRAMES + GLOBAL_REL_FRAMES:
        raise MissionError(f"DO_REPOSITION: frame {frame} is not a global frame")
    scale = 1.0 if is_int else 1e7
    here = np.asarray(pos_enu_m, dtype=float)
    if math.isnan(alt):   # keep the vehicle's altitude
        frame, alt = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, float(here[2] - home.home_enu_m[2])
    pos = _global_point("DO_REPOSITION", lat * scale, lon * scale, alt, frame, home)
    return _checked_range("DO_REPOSITION", pos, home)


def _cmd_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(int(command))
    return entry.name if entry is not None else f"MAV_CMD {command}"


class MissionDownload:
    """The client side of one mission download (see the module docstring); messages out are pymavlink messages."""

    def __init__(self, target_system: int, target_component: int) -> None:
        self._target = (target_system, target_component)
        self.items: list = []
        self.count: int | None = None
        self.done = False
        self.error = ""
        self._last_sent_s = math.nan
        self._tries = 0
        self._pending = None

    @property
    def active(self) -> bool:
        return not self.done and not self.error

    def start(self, now_s: float) -> list:
        return self._send(mavlink.MAVLink_mission_request_list_message(*self._target,
                                                                       mavlink.MAV_MISSION_TYPE_MISSION), now_s)

    def on_message(self, msg, now_s: float) -> list:
        """The autopilot's MISSION_COUNT / MISSION_ITEM_INT / MISSION_ACK; returns what to send next."""
        if not self.active or int(getattr(msg, "mission_type", 0)) != mavlink.MAV_MISSION_TYPE_MISSION:
            return []
        mtype = msg.get_type()
        if mtype == "MISSION_ACK":
            if msg.type != mavlink.MAV_MISSION_ACCEPTED:
                entry = mavlink.enums["MAV_MISSION_RESULT"].get(int(msg.type))
                self.error = f"the autopilot ended the mission download: {entry.name if entry else msg.type}"
            return []
        if mtype == "MISSION_COUNT" and self.count is None:
            if msg.count > 0xFFFE:
                self.error = f"MISSION_COUNT {msg.count}: not a mission"
                return []
            self.count = int(msg.count)
            return self._next(now_s)
        if mtype == "MISSION_ITEM_INT" and self.count is not None and msg.seq == len(self.items):
            self.items.append(msg)
            return self._next(now_s)
        return []

    def tick(self, now_s: float) -> list:
        """The unanswered request again after RETRY_S; the download fails after RETRIES resends."""
        if not self.active or self._pending is None or now_s - self._last_sent_s < RETRY_S:
            return []
        if self._tries > RETRIES:
            self.error = (f"the autopilot did not answer {self._pending.get_type()} "
                          f"({len(self.items)} of {self.count if self.count is not None else '?'} items read)")
            return []
        return self._send(self._pending, now_s, resend=True)

    def _next(self, now_s: float) -> list:
        if len(self.items) < self.count:
            return self._send(mavlink.MAVLink_mission_request_int_message(
                *self._target, len(self.items), mavlink.MAV_MISSION_TYPE_MISSION), now_s)
        self.done = True
        self._pending = None
        return [mavlink.MAVLink_mission_ack_message(*self._target, mavlink.MAV_MISSION_ACCEPTED,
                                                    mavlink.MAV_MISSION_TYPE_MISSION)]

    def _send(self, msg, now_s: float, resend: bool = False) -> list:
        self._tries = self._tries + 1 if resend else 0
        self._pending = msg
        self._last_sent_s = now_s
        return [msg]
