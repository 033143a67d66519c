"""pymavlink's dialect module, with MAVLink 2 on the wire from the first byte we send.

Every module of this package takes `mavlink` / `mavutil` from here, so the wire version is fixed
before any of them builds a message.
"""

from __future__ import annotations

import os

# Signing needs MAVLink 2 and PX4 speaks it. pymavlink picks the wire version from this variable
# when its dialect module is loaded.
os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

if mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":  # mavutil was imported before us without MAVLINK20
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect(mavutil.current_dialect)

mavlink = mavutil.mavlink


def mav_result_name(result: int) -> str:
    entry = mavlink.enums["MAV_RESULT"].get(result)
    return entry.name if entry is not None else f"MAV_RESULT({result})"


def mav_cmd_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"MAV_CMD({command})"

