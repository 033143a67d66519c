"""The simulated PX4's mission store and its side of the MAVLink mission protocol (mavlink.io/en/services/mission.html).

`MissionServer` is socket-free: each `on_...` method takes the message that arrived (and the sim time) and
returns the replies, and `tick(now_s)` returns the re-requests of an upload that stalled. The autopilot sends
the replies to the peer that asked. What it does, as PX4's MavlinkMissionManager does:

- upload: MISSION_COUNT starts it (count 0 clears the mission), the autopilot asks for every item in turn with
  MISSION_REQUEST_INT, re-asks after UPLOAD_RETRY_S and gives up after UPLOAD_TIMEOUT_S of silence, and answers
  the last item with MISSION_ACK. An item is checked where it enters: an unsupported frame or command, a latitude
  or longitude outside the globe, a non-finite altitude or a mission type other than the mission ends the upload
  with the MAV_MISSION_RESULT naming it and the stored mission stays as it was. The new mission replaces the old
  one only once it is complete; its current item is 0.
- download: MISSION_REQUEST_LIST -> MISSION_COUNT; MISSION_REQUEST_INT -> MISSION_ITEM_INT (MISSION_REQUEST ->
  MISSION_ITEM, degrees as floats); a sequence number past the end -> MISSION_ACK INVALID_SEQUENCE.
- clear: MISSION_CLEAR_ALL -> MISSION_ACK ACCEPTED.
- current item: MISSION_SET_CURRENT or MAV_CMD_DO_SET_MISSION_CURRENT -> MISSION_CURRENT (streamed at 1 Hz too).
Fence and rally plans are not kept: their uploads are answered MAV_MISSION_UNSUPPORTED, their downloads count 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

# PX4: a stalled upload's item is asked for again every 250 ms; the transfer is abandoned after 5 s without an item.
UPLOAD_RETRY_S = 0.25
UPLOAD_TIMEOUT_S = 5.0
# PX4's dataman holds 500 mission items on SITL (MISSION_MAX_ITEMS); more is MAV_MISSION_NO_SPACE.
MAX_ITEMS = 500
# Frames a PX4 mission item may use: positions in the global frames, DO_ commands in MAV_FRAME_MISSION.
GLOBAL_FRAMES = (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_INT,
                 mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
POSITION_COMMANDS = (mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_TAKEOFF, mavlink.MAV_CMD_NAV_LAND,
                     mavlink.MAV_CMD_NAV_LOITER_UNLIM, mavlink.MAV_CMD_NAV_LOITER_TIME,
                     mavlink.MAV_CMD_NAV_LOITER_TURNS, mavlink.MAV_CMD_NAV_LOITER_TO_ALT)
# Commands that carry no position (x, y, z are parameters or unused): any frame PX4 stores them with.
OTHER_COMMANDS = (mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, mavlink.MAV_CMD_DO_CHANGE_SPEED, mavlink.MAV_CMD_DO_JUMP,
                  mavlink.MAV_CMD_NAV_DELAY, mavlink.MAV_CMD_DO_SET_ROI_NONE, mavlink.MAV_CMD_DO_MOUNT_CONTROL,
                  mavlink.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, mavlink.MAV_CMD_IMAGE_START_CAPTURE,
                  mavlink.MAV_CMD_IMAGE_STOP_CAPTURE, mavlink.MAV_CMD_VIDEO_START_CAPTURE,
                  mavlink.MAV_CMD_VIDEO_STOP_CAPTURE, mavlink.MAV_CMD_DO_SET_CAM_TRIGG_DIST,
                  mavlink.MAV_CMD_DO_VTOL_TRANSITION, mavlink.MAV_CMD_DO_SET_SERVO)
NO_MISSION_TOTAL = 0xFFFF       # MISSION_CURRENT.total when there is no mission (common.xml)


@dataclass(frozen=True)
class MissionItem:
    """One stored item, as MISSION_ITEM_INT carries it (x, y: degrees * 1e7 in the global frames)."""

    seq: int
    frame: int
    command: int
    autocontinue: int
    params: tuple[float, float, float, float]
    x: int
    y: int
    z: float


def item_from_message(msg) -> tuple[MissionItem | None, int]:
    """A MISSION_ITEM_INT or MISSION_ITEM as a MissionItem, or (None, the MAV_MISSION_RESULT that refuses it)."""
    if msg.get_type() == "MISSION_ITEM":     # float form: degrees as floats
        if not (math.isfinite(msg.x) and math.isfinite(msg.y)):
            return None, mavlink.MAV_MISSION_INVALID_PARAM5_X if not math.isfinite(msg.x) else \
                mavlink.MAV_MISSION_INVALID_PARAM6_Y
        x, y = int(round(msg.x * 1e7)), int(round(msg.y * 1e7))
    else:
        x, y = int(msg.x), int(msg.y)
    if msg.command in POSITION_COMMANDS:
        if msg.frame not in GLOBAL_FRAMES:
            return None, mavlink.MAV_MISSION_UNSUPPORTED_FRAME
        if abs(x) > 90 * 10**7:
            return None, mavlink.MAV_MISSION_INVALID_PARAM5_X
        if abs(y) > 180 * 10**7:
            return None, mavlink.MAV_MISSION_INVALID_PARAM6_Y
        if not math.isfinite(msg.z):
            return None, mavlink.MAV_MISSION_INVALID_PARAM7
    elif msg.command not in OTHER_COMMANDS:
        return None, mavlink.MAV_MISSION_UNSUPPORTED
    params = (float(msg.param1), float(msg.param2), float(msg.param3), float(msg.param4))
    if any(math.isinf(p) for p in params):  # NaN is "unset" in the mission protocol; infinity is no value
        return None, mavlink.MAV_MISSION_INVALID_PARAM1 + next(i for i, p in enumerate(params) if math.isinf(p))
    z = float(msg.z) if math.isfinite(msg.z) else 0.0
    return MissionItem(int(msg.seq), int(msg.frame), int(msg.command), int(msg.autocontinue), params, x, y, z), \
        mavlink.MAV_MISSION_ACCEPTED


@dataclass
class _Upload:
    peer: object
    sysid: int
    compid: int
    count: int
    items: list
    last_request_s: float
    last_progress_s: float


class MissionServer:
    """The autopilot's mission and the transfers in progress (see the module docstring)."""

    def __init__(self) -> None:
        self.items: tuple[MissionItem, ...] = ()
        self.current = 0
        self.uploads = 0                 # completed uploads (a clear counts)
        self.rejected = 0                # uploads refused or abandoned
        self._upload: _Upload | None = None

    # --- what the autopilot streams ---------------------------------------------------------------

    def mission_current(self):
        if not self.items:
            return mavlink.MAVLink_mission_current_message(0, NO_MISSION_TOTAL, mavlink.MISSION_STATE_NO_MISSION, 0)
        return mavlink.MAVLink_mission_current_message(self.current, len(self.items),
                                                       mavlink.MISSION_STATE_NOT_STARTED, 0)

    # --- upload -------------------------------------------------------------------------------------

    def on_count(self, msg, peer, now_s: float) -> list:
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        mission_type = int(getattr(msg, "mission_type", 0))
        if mission_type != mavlink.MAV_MISSION_TYPE_MISSION:
            self.rejected += 1
            return [self._ack(sysid, compid, mavlink.MAV_MISSION_UNSUPPORTED, mission_type)]
        if msg.count > MAX_ITEMS:
            self.rejected += 1
            return [self._ack(sysid, compid, mavlink.MAV_MISSION_NO_SPACE)]
        if msg.count == 0:
            self._upload = None
            self._replace(())
            return [self._ack(sysid, compid, mavlink.MAV_MISSION_ACCEPTED)]
        self._upload = _Upload(peer, sysid, compid, int(msg.count), [], now_s, now_s)
        return [self._request(self._upload)]

    def on_item(self, msg, peer, now_s: float) -> list:
        up = self._upload
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if up is None or peer is not up.peer or (sysid, compid) != (up.sysid, up.compid):
            # No upload from this sender: PX4 answers a stray item with an error, the stored mission stays.
            return [self._ack(sysid, compid, mavlink.MAV_MISSION_ERROR)]
        if int(getattr(msg, "mission_type", 0)) != mavlink.MAV_MISSION_TYPE_MISSION:
            return self._abort(mavlink.MAV_MISSION_UNSUPPORTED)
        if msg.seq != len(up.items):
            return []                    # a repeat or an item ahead: the request that is due asks for the right one
        item, result = item_from_message(msg)
        if item is None:
            return self._abort(result)
        up.items.append(item)
        up.last_progress_s = now_s
        if len(up.items) < up.count:
            up.last_request_s = now_s
            return [self._request(up)]
        self._upload = None
        self._replace(tuple(up.items))
        return [self._ack(sysid, compid, mavlink.MAV_MISSION_ACCEPTED)]

    def tick(self, now_s: float) -> list[tuple[object, object]]:
        """(peer, message) to send: the item a stalled upload still waits for, or nothing once it gave up."""
        up = self._upload
        if up is None or now_s - up.last_request_s < UPLOAD_RETRY_S:
            return []
        if now_s - up.last_progress_s > UPLOAD_TIMEOUT_S:
            self._upload = None
            self.rejected += 1
            return [(up.peer, self._ack(up.sysid, up.compid, mavlink.MAV_MISSION_OPERATION_CANCELLED))]
        up.last_request_s = now_s
        return [(up.peer, self._request(up))]

    def on_ack(self, msg) -> None:
        """A ground station that cancels its upload (MISSION_ACK with an error) ends it."""
        up = self._upload
        if up is not None and (msg.get_srcSystem(), msg.get_srcComponent()) == (up.sysid, up.compid) \
                and msg.type != mavlink.MAV_MISSION_ACCEPTED:
            self._upload = None
            self.rejected += 1

    # --- download, clear, current ------------------------------------------------------------------

    def on_request_list(self, msg) -> list:
        mission_type = int(getattr(msg, "mission_type", 0))
        count = len(self.items) if mission_type == mavlink.MAV_MISSION_TYPE_MISSION else 0
        return [mavlink.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), count,
                                                      mission_type)]

    def on_request(self, msg) -> list:
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        mission_type = int(getattr(msg, "mission_type", 0))
        if mission_type != mavlink.MAV_MISSION_TYPE_MISSION or not 0 <= msg.seq < len(self.items):
            return [self._ack(sysid, compid, mavlink.MAV_MISSION_INVALID_SEQUENCE, mission_type)]
        it = self.items[msg.seq]
        current = int(it.seq == self.current)
        if msg.get_type() == "MISSION_REQUEST":
            return [mavlink.MAVLink_mission_item_message(sysid, compid, it.seq, it.frame, it.command, current,
                                                         it.autocontinue, *it.params, it.x * 1e-7, it.y * 1e-7,
                                                         it.z, mission_type)]
        return [mavlink.MAVLink_mission_item_int_message(sysid, compid, it.seq, it.frame, it.command, current,
                                                         it.autocontinue, *it.params, it.x, it.y, it.z,
                                                         mission_type)]

    def on_clear_all(self, msg) -> list:
        mission_type = int(getattr(msg, "mission_type", 0))
        if mission_type in (mavlink.MAV_MISSION_TYPE_MISSION, mavlink.MAV_MISSION_TYPE_ALL):
            self._upload = None
            self._replace(())
        return [self._ack(msg.get_srcSystem(), msg.get_srcComponent(), mavlink.MAV_MISSION_ACCEPTED, mission_type)]

    def set_current(self, seq: int) -> bool:
        """Make item `seq` current; False (nothing changes) if there is no such item."""
        if not 0 <= seq < len(self.items):
            return False
        self.current = seq
        return True

    # --- internals ----------------------------------------------------------------------------------

    def _replace(self, items: tuple[MissionItem, ...]) -> None:
        self.items = items
        self.current = 0
        self.uploads += 1

    def _abort(self, result: int) -> list:
        up = self._upload
        self._upload = None
        self.rejected += 1
        return [self._ack(up.sysid, up.compid, result)]

    @staticmethod
    def _request(up: _Upload):
        return mavlink.MAVLink_mission_request_int_message(up.sysid, up.compid, len(up.items),
                                                           mavlink.MAV_MISSION_TYPE_MISSION)

    @staticmethod
    def _ack(sysid: int, compid: int, result: int, mission_type: int = mavlink.MAV_MISSION_TYPE_MISSION):
        return mavlink.MAVLink_mission_ack_message(sysid, compid, result, mission_type)
