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

`MavlinkLink`'s contract for the flight loop:
- `poll()` never blocks: it sends our heartbeat when due (1-2 Hz, MAV_TYPE_ONBOARD_CONTROLLER),
  drains what the socket holds (at most `MAX_MESSAGES_PER_POLL`, so a flood cannot starve the loop),
  resends unacknowledged commands and returns one `Telemetry` snapshot per message that changed it.
  Call it every tick (>= 50 Hz). It raises nothing: malformed bytes, wrongly signed or unsigned
  messages (when signing is on), messages from other system ids and read errors are counted in
  `stats`. A `udpin` link locks to the autopilot's address (peer_lock.py: the sender of the first
  valid heartbeat from the target system), sends only there, and drops and counts everyone else.
- `send_attitude_thrust()` / `send_rate_thrust()` / `send_position_target()` stream setpoints; PX4 needs them at >= 2 Hz
  (COM_OF_LOSS_T = 1 s, docs/px4.md), ArduPilot within GUID_TIMEOUT (3 s). They never raise and
  never transmit a non-finite number.
- `set_mode()` / `arm()` / `disarm()` block until COMMAND_ACK (calling `on_wait` meanwhile, so the
  caller keeps streaming setpoints) and raise `CommandRejected` / `CommandTimeout` naming the
  command and the result; `send_command()` is the non-blocking form (a `PendingCommand`).

PX4 (OFFBOARD) and ArduPilot (GUIDED / GUIDED_NOGPS) sit behind one interface; the dialect comes
from the autopilot field of the first autopilot heartbeat unless `MavlinkConfig.autopilot` forces it.
"""
