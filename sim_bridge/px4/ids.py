"""Who the simulated autopilot is on the network: ids, default ports, tick rate."""

from __future__ import annotations

DEFAULT_LISTEN = ("127.0.0.1", 14580)
DEFAULT_SEND_TO = ("127.0.0.1", 14540)
# PX4 SITL's ground-station link: listens on 18570 and sends to 14550, where QGroundControl and MAVSDK listen.
DEFAULT_GCS_LISTEN = ("127.0.0.1", 18570)
DEFAULT_GCS_SEND_TO = ("127.0.0.1", 14550)
SYSTEM_ID = 1
COMPONENT_ID = 1
CONTROL_RATE_HZ = 250.0          # PX4 runs attitude/rate control at 250 Hz+ on the gyro; we tick the autopilot at 250
FORCE_MAGIC = 21196              # MAV_CMD_COMPONENT_ARM_DISARM param2 that forces (PX4, ArduPilot)
