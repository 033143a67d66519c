"""The simulated ArduCopter (`autopilot.SimArduCopter`): the same quadrotor as the simulated PX4, behind what
ArduCopter 4.5/4.6 shows a MAVLink companion (every point from ArduCopter's source; docs/ardupilot.md).

Link: as the simulated PX4 (UDP, system 1 component 1, MAVLink 2, answers every address it hears from);
STATUSTEXT goes to every active link. Heartbeat 1 Hz whatever the stream rates: type QUADROTOR, autopilot 3
(ARDUPILOTMEGA), custom_mode = the ArduCopter mode number, base_mode as 4.4/4.5 build it (GUIDED_ENABLED in
AUTO/RTL/LOITER/GUIDED/CIRCLE/POSHOLD/BRAKE/..., never GUIDED_NOGPS), system_status STANDBY while landed
(armed or not), ACTIVE flying.

Telemetry: every stream but HEARTBEAT is off at boot (SRx_ defaults 0). REQUEST_DATA_STREAM turns groups on
(EXT_STAT: SYS_STATUS; POSITION: GLOBAL_POSITION_INT, LOCAL_POSITION_NED; EXTRA1: ATTITUDE; EXTRA2: VFR_HUD;
EXTRA3: BATTERY_STATUS); ATTITUDE_QUATERNION, EXTENDED_SYS_STATE, ATTITUDE_TARGET, HOME_POSITION are in no
group and come only with MAV_CMD_SET_MESSAGE_INTERVAL / REQUEST_MESSAGE / GET_HOME_POSITION. ODOMETRY is
never sent. LOCAL_POSITION_NED is relative to the EKF origin, which here is the world origin.

Modes (simulated: STABILIZE 0 at boot, GUIDED 4, LOITER 5, LAND 9, BRAKE 17, GUIDED_NOGPS 20; another known
mode is refused "Mode change to X failed: init failed", an unknown number "No such mode N"). DO_SET_MODE needs
param1 bit 0 (else DENIED); the SET_MODE message takes the same path and gets no ACK (4.6). Disarmed, every
mode is accepted.
Arming: from STABILIZE, LOITER, GUIDED, GUIDED_NOGPS (and the other armable modes); elsewhere FAILED with
"Arm: <MODE> mode not armable"; force = param2 2989. "Arming motors" / "Disarming motors" (SITL).
GUIDED: position / velocity targets (LOCAL_NED) are ignored while landed (make_safe_ground_handling: ground
idle); MAV_CMD_NAV_TAKEOFF (param7 m above home; COMMAND_INT only in a GLOBAL_RELATIVE_ALT frame) spools up,
clears land_complete and climbs (EXTENDED_SYS_STATE TAKEOFF, then IN_AIR); a position/velocity target before
land_complete clears cancels the take-off (it stays on the ground). Velocity targets end after GUID_TIMEOUT
(brake and hover); position targets never do. SET_ATTITUDE_TARGET in GUIDED or GUIDED_NOGPS: attitude (type
mask 7) or body rates (128) plus thrust, read as a climb rate (0.5 hold, 1 = WPNAV_SPEED_UP, 0 =
WPNAV_SPEED_DN) or, with GUID_OPTIONS bit 3, as thrust; THROTTLE_IGNORE drops it, partial rate bits stop
(4.6); a quaternion not unit within 1e-3 is dropped. Landed, a positive climb demand takes off; thrust <= 0.5
waits at ground idle. After GUID_TIMEOUT: level at the current yaw, climb rate 0. GUIDED_NOGPS ignores
position targets, accepts NAV_TAKEOFF and does not climb on it.
LOITER / BRAKE: brake, then hold. LAND: descends at LAND_SPEED_HIGH (WPNAV_SPEED_DN when 0) above
LAND_ALT_LOW, LAND_SPEED below, and disarms as it lands (method LANDED). Landing is detected after 1 s of
ground contact below 1 m/s; armed and landed at ground idle for DISARM_DELAY it disarms (DISARMDELAY).
Disarming in the air from a GCS is refused unless forced (21196).
Counters for tests: `lean_over_limit` (attitude targets leaning past ANGLE_MAX), `targets_ignored_landed`,
`gcs_heartbeats` (heartbeats from SYSID_MYGCS), `disarm_reasons`, `command_log`.

Not simulated (on purpose): the EKF (no warm-up, no resets, no EKF failsafe), the GCS and RC failsafes
(FS_GCS_ENABLE defaults to 0), stream rates per link (one rate table for every link), the body and offset
frames of SET_POSITION_TARGET_LOCAL_NED, WP_YAW_BEHAVIOR (a target without yaw keeps the yaw), the lean limit
on attitude targets (they are followed and counted), pre-arm checks.
"""
