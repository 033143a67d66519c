"""The simulated PX4 (`autopilot.SimAutopilot`): a PX4-like MAVLink 2 autopilot over UDP that flies the
simulated quadrotor, in real time or in lockstep.

Towards a companion computer it behaves like PX4 SITL as observed (docs/px4.md) and
recorded in tests/fixtures/px4_sih_companion.tlog:

Link and identity
- listens on UDP 14580 and sends to 127.0.0.1:14540 (PX4's onboard link), both overridable; it also
  answers every address it hears from. System 1, component 1, MAVLink 2 (common dialect).
- HEARTBEAT 1 Hz: type 2 (quadrotor), autopilot 12 (PX4), base_mode as PX4 builds it (bit 0 custom mode,
  bit 7 armed, plus 64|16 for POSCTL and 16|8|4 for AUTO modes), custom_mode = main << 16 | sub << 24,
  system_status 3 standby / 0 not ready to arm / 4 active / 5 critical (failsafe) / 6 emergency (crashed).
- telemetry (PX4 "onboard" stream rates): ATTITUDE 2x and ATTITUDE_QUATERNION, HIGHRES_IMU,
  GLOBAL_POSITION_INT 1x `[sim] telemetry_rate_hz` (50-250 Hz); LOCAL_POSITION_NED and ODOMETRY
  (frame_id = child_frame_id = 1, MAV_FRAME_LOCAL_NED: velocity in NED) 30 Hz; TIMESYNC, ALTITUDE,
  VFR_HUD, ATTITUDE_TARGET, SERVO_OUTPUT_RAW (the four motors, PWM 1000-2000 us, 900 disarmed) 10 Hz;
  SYS_STATUS (draining battery) and EXTENDED_SYS_STATE (landed state) 5 Hz; HOME_POSITION and BATTERY_STATUS
  0.5 Hz. SET_MESSAGE_INTERVAL changes a rate; REQUEST_MESSAGE answers at once (AUTOPILOT_VERSION,
  HOME_POSITION, any streamed message).
- TIMESYNC: it sends requests (tc1 = 0, ts1 = its clock in ns) and answers a peer's request with
  tc1 = its clock, ts1 = the peer's ts1.
- STATUSTEXT goes only to links that have sent a ground-station heartbeat (MAV_TYPE_GCS), split in
  50-character chunks with PX4's id / chunk_seq numbering.
- every COMMAND_LONG / COMMAND_INT / SET_MODE addressed to system 1 (or 0) is answered by COMMAND_ACK to
  the sender's system and component, whatever its system id; unparseable bytes are skipped and counted
  (`bad_data`).
- a field no PX4 would act on is refused as PX4 refuses it, and never reaches the vehicle: a command whose
  mode, message id or interval is NaN, infinite or out of range is DENIED; a PARAM_SET of NaN or inf keeps
  the value and answers PARAM_VALUE with it; an offboard setpoint with an infinite or huge position,
  velocity, acceleration or yaw (beyond SETPOINT_LIMITS; NaN stays PX4's "not set") is ignored like one
  never sent (`setpoints_rejected`). A message whose handling still raises is dropped and counted
  (`handler_errors`), and a step that raises is counted (`step_errors`): the real-time thread never dies.
- MAVLink 2 signing (optional, `signing_key` = the 32-byte secret): everything sent is signed; an incoming
  message that is unsigned, wrongly signed or replayed (timestamp not newer than its stream's last) is
  dropped and counted (`signature_rejected`), and a sender gets telemetry only after one message of it
  passed. The signature is checked before the stream's timestamp advances, so a forged packet cannot
  push a genuine stream's timestamp ahead and lock it out (pymavlink's own check updates it first).

Modes and arming (PX4 main/sub): POSCTL (3,0) and AUTO.LOITER (4,3) hold position (after braking);
AUTO.TAKEOFF (4,2) climbs to MIS_TAKEOFF_ALT (or param7 AMSL) at MPC_TKO_SPEED and then holds;
AUTO.LAND (4,6) descends at MPC_LAND_SPEED, reports "Landing detected" and disarms COM_DISARM_LAND
after touchdown ("Disarmed by landing"), then shows the last mode the user chose before (PX4's
mode-after-disarm); OFFBOARD (6,0) follows SET_ATTITUDE_TARGET (type_mask 128: FRD body rates + thrust
0..1; otherwise attitude quaternion + thrust, honouring the ignore bits) or SET_POSITION_TARGET_LOCAL_NED
(position / velocity / acceleration per axis, yaw or yaw rate; MAV_FRAME_LOCAL_NED or BODY_NED).
- OFFBOARD while disarmed is accepted without setpoints, but arming then is TEMPORARILY_REJECTED ("Arming
  denied: Resolve system health failures first") until setpoints arrive; in the air OFFBOARD without a
  fresh setpoint stream is rejected ("Switching to Offboard is currently not available").
- a setpoint is fresh for COM_OF_LOSS_T; when it goes stale in OFFBOARD while armed: "Failsafe
  activated", mode COM_OBL_RC_ACT (0 POSCTL, 4 AUTO.LAND, 5 AUTO.LOITER) holding position, still armed,
  system_status 5 until the user picks a mode.
- disarm in the air is TEMPORARILY_REJECTED ("Disarming denied: not landed") unless forced
  (param2 = 21196); armed on the ground without a take-off it disarms after COM_DISARM_PRFLT.
- a crash (quadrotor contact with the ground at speed or with an obstacle) cuts the motors, disarms, sends
  "Crash detected: ..." (severity EMERGENCY), and shows system_status 6 until `reset`.
- PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET on the parameters below (INT32 values carry the
  integer's bytes in the float field, as PX4 does).

Ground-station side (PX4 SITL's second link, `gcs_listen` / `gcs_send_to`: listens on 18570, sends to 14550 where
QGroundControl and MAVSDK listen; off unless given, `mavrl sim` turns it on)
- it takes everything the companion link takes; a mode change or arming from it is the pilot's switch (the same
  checks); `command_log` records every mode, arm, take-off, land and reposition request with the link it came on.
- mission protocol (`mission.MissionServer`): upload (MISSION_COUNT -> MISSION_REQUEST_INT ... -> MISSION_ACK, items
  checked where they enter, a stalled upload re-asked and abandoned), download, MISSION_CLEAR_ALL, current item
  (MISSION_SET_CURRENT, MAV_CMD_DO_SET_MISSION_CURRENT), MISSION_CURRENT at 1 Hz. The mission is stored, not flown.
- MAV_CMD_DO_REPOSITION as stock PX4: only with MAV_DO_REPOSITION_FLAGS_CHANGE_MODE (else UNSUPPORTED); it switches
  to Hold and flies to the position (global frames; NaN fields keep the vehicle's own).
- MANUAL_CONTROL is the pilot's RC (`manual`): in Position mode the sticks command velocities, centred sticks hold,
  and on the ground, armed, a throttle above centre takes off.
- forwarding (PX4's Mavlink::forward_message): a message not addressed to the autopilot alone passes to the other
  link's peers that have been heard with the target's ids (all of them for a broadcast), as it came; heartbeats
  stay; STATUSTEXT reaches ground stations only. A companion's STATUSTEXT thus reaches QGroundControl, and a
  command addressed to the companion's component reaches the companion.

PX4 parameters emulated (defaults as PX4; see `PX4_PARAMS`): COM_OF_LOSS_T, COM_OBL_RC_ACT,
COM_DISARM_LAND, COM_DISARM_PRFLT, MIS_TAKEOFF_ALT, MPC_TKO_SPEED, MPC_LAND_SPEED, MPC_THR_HOVER,
MPC_VEL_MANUAL, MPC_MAN_Y_MAX, MPC_HOLD_DZ, COM_RC_LOSS_T,
MPC_XY_P, MPC_Z_P, MPC_XY_VEL_P_ACC, MPC_XY_VEL_I_ACC, MPC_Z_VEL_P_ACC, MPC_Z_VEL_I_ACC, MPC_XY_VEL_MAX,
MPC_Z_VEL_MAX_UP, MPC_Z_VEL_MAX_DN, MPC_TILTMAX_AIR, MC_ROLL_P, MC_PITCH_P, MC_YAW_P, MC_ROLLRATE_MAX,
MC_PITCHRATE_MAX, MC_YAWRATE_MAX, MAV_SYS_ID, MAV_COMP_ID, MAV_TYPE.

Deviations from a real PX4, on purpose: the state estimate is the true state (no EKF warm-up, LOCAL_POSITION_NED
reads 0 on the ground); no AUTO.MISSION (a mission is stored for the companion to read, not
flown); the local NED origin is the world ENU origin (so world maps and telemetry share
coordinates; HOME_POSITION is the start point); POSCTL without RC holds position instead of sinking.

Time: the sim clock starts at 0 at boot (time_boot_ms). `step(dt_s)` advances it in lockstep (and a
ManualClock passed in with it); `run(stop_event, speed)` / `start()` pace it against a real clock in its
own thread. Each CONTROL_RATE_HZ tick reads UDP input, runs the mode's controller, integrates the
quadrotor and sends the telemetry that is due; messages due on one tick share one state conversion.
Files: `ids`, `modes`, `params`, `setpoints`, `controllers`, `land_detector`, `commander`, `messages`,
`streams`, `transport`, `fastframes`, `mission`, `manual`; the pure, socket-free ones can be used and tested alone.
In-process (no MAVLink) callers can use `arm()`, `disarm()`, `set_mode((main, sub))` (the same checks as
the commands) and read `state`, `mode`, `armed`, `crash`, `statustexts`; `on_message(t_s, link, msg)`, when
set, sees every message that arrived, as it arrived, before it is handled (a test's record of the wire).
"""
