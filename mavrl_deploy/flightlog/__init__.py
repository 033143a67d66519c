"""MCAP flight logs that Foxglove opens (JSON-schema channels), written off the flight loop; a reader that recovers damaged logs.

Writer (`FlightLogWriter`): the flight loop calls `log_*()`; each call stamps the record with the
flight clock and queues it (a few microseconds, never blocks, never raises). A writer thread turns
records into JSON and MCAP messages, closes a chunk and flushes the file every `flush_period_s`
(and whenever a chunk passes `chunk_size_kb`), so a SIGKILLed process loses at most the last
flush period: the MCAP non-seeking reader still reads every chunk before that.
An I/O error (disk full) stops logging with `failure` set; the flight goes on. Queue overflow
drops records and counts them (`stats().dropped`).

Topics (Foxglove schemas where one exists, ours otherwise):

| topic                | schema                   | what                                                   |
|----------------------|--------------------------|--------------------------------------------------------|
| /depth               | foxglove.RawImage 16UC1  | sensor depth, z16 mm (+ seq, stamp_s), depth_rate_hz   |
| /depth/calibration   | foxglove.CameraCalibration | intrinsics, logged when they change                  |
| /depth/input         | foxglove.RawImage mono8  | the network input (256x256 u8)                         |
| /reconstruction      | foxglove.RawImage mono8  | decoder reconstructions tiled side by side, recon_rate_hz |
| /pose                | foxglove.PoseInFrame     | estimator pose, frame "world" (ENU)                    |
| /pose/telemetry      | foxglove.PoseInFrame     | autopilot pose, frame "world" (ENU)                    |
| /telemetry           | mavrl.Telemetry          | every field of mavlink.telemetry.Telemetry             |
| /state               | mavrl.State              | estimator.StateEstimate                                |
| /x_t                 | mavrl.Observation        | the policy's 7-number state (paper Eq. 4)              |
| /action              | mavrl.PolicyAction       | heading-frame acceleration + yaw rate (+ raw tanh)     |
| /mpc                 | mavrl.MpcOutput          | rates, thrust, solve time, fallback                    |
| /setpoint            | mavrl.Setpoint           | what was sent: kind rates / attitude (MPC), position   |
| /supervisor/event    | mavrl.SupervisorEvent    | every transition with its reason                       |
| /log                 | foxglove.Log             | the same events as text, for Foxglove's log panel      |
| /loop_timing         | mavrl.LoopTiming         | tick time, overruns                                    |
| /mavlink/stats       | mavrl.LinkStats          | link counters (bad bytes, foreign ids, ...)            |

Files: `format` (file constants, errors), `schemas` (topics and their JSON schemas), `encoding`
(records -> JSON payloads), `writer` (the writer thread), `recovery` (record scanning that resumes after
damage), `reader`.

Other modules add channels of their own (`register_encoded_topic`, e.g. protobuf), records derived from a
logged one (`add_tap`: mavrl_deploy/viz/ adds /tf and /scene that way) and sinks that see every message as
written (`add_sink`: the live view). The reader's `messages()` decodes the JSON channels and leaves the others
to `encoded_messages()`.

Timestamps: MCAP log_time = the flight clock when the record was logged (nanoseconds); publish_time
= the record's own stamp (exposure, measurement). File order is log-time order.
"""
