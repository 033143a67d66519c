"""The MAVLink edge (pymavlink), one job per module.

- `wire`: the pymavlink dialect module, MAVLink 2 from the first byte, enum names.
- `errors`: what a failed link, key or command raises.
- `modes`: flight modes and landed state decoded from the autopilot's own numbers.
- `telemetry`: the typed, frozen `Telemetry` record (world ENU, body FLU) and the link's counters.
- `clock_map`: autopilot boot stamps onto our flight clock.
- `parser`: autopilot messages -> `Telemetry` (shared by the live link and tlog replay).
- `tlog`: replay of a recorded tlog through the parser.
- `dialects`: PX4 and ArduPilot encodings of modes and thrust.
- `signing`: the signing key file and the strict signature check.
- `commands`: COMMAND_LONG in flight, resent and resolved from COMMAND_ACK.
- `mission`: goals from the ground station: the autopilot's mission read back (mission protocol) and
  MAV_CMD_DO_REPOSITION, as ENU waypoints checked where they enter.
- `link`: `MavlinkLink`, the transport the flight loop owns.

Everything NED/FRD stops here: telemetry is converted through `frames.py` on the way in, and
setpoints are converted back on the way out.
"""
