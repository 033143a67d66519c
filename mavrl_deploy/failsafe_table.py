"""The supervisor's failsafe table: one row per EventCode, what raises it and what the vehicle does.

safety.Supervisor raises these codes; docs/faults.md holds the table as `failsafe_table_markdown()` renders it
(tests/test_failsafe_table.py keeps the two, and the codes the loop can emit, in step).
"""

from __future__ import annotations

from dataclasses import dataclass

from mavrl_deploy.records import EventCode
from mavrl_deploy.supervisor_io import MPC_FAIL_TICKS, TELEMETRY_LATE_S, TICK_FAIL_BRAKE, TICK_FAIL_LAND_S


@dataclass(frozen=True)
class Failsafe:
    """One row of the failsafe table: an event code, what raises it, and what the vehicle does."""

    code: EventCode
    when: str
    reaction: str


FAILSAFE_TABLE: tuple[Failsafe, ...] = (
    Failsafe(EventCode.TELEMETRY_STALE, "telemetry older than `safety.telemetry_stale_s` (in flight; while arming)",
             "RELEASED: stop commanding, the autopilot's offboard-loss failsafe takes over (PX4 COM_OF_LOSS_T); "
             "ABORTED while arming"),
    Failsafe(EventCode.TELEMETRY_LATE, f"avoid: telemetry older than {TELEMETRY_LATE_S} s, or no state estimate",
             "this tick brakes on the autopilot's own estimate (zero velocity, no position); the policy keeps its "
             "schedule; no event (per tick)"),
    Failsafe(EventCode.MODE_CHANGED, "the mode switched away from OFFBOARD / GUIDED (in LAND: from the land mode)",
             "RELEASED at once: the pilot or an autopilot failsafe has it"),
    Failsafe(EventCode.DISARMED, "disarmed while we command (not in LAND)", "RELEASED"),
    Failsafe(EventCode.LANDED, "disarmed in LAND", "DONE"),
    Failsafe(EventCode.ABORT_REQUESTED, "SIGTERM / SIGINT / the operator, the mission's time limit, or the loop "
             "starved for longer than `flight.starve_land_s` (\"loop starved for ...\")",
             "in flight LAND; on the ground ABORTED"),
    Failsafe(EventCode.LOW_BATTERY, "battery below `safety.battery_low_v` / `_pct` for `battery_low_hold_s`", "LAND"),
    Failsafe(EventCode.GEOFENCE, "radius, ceiling, or (avoiding) floor breached", "BRAKE, then LAND once stopped"),
    Failsafe(EventCode.ESTIMATOR_RESET, "the autopilot's local frame jumped (an EKF reset)",
             "goal, fence origin and hold points move with it; BRAKE in avoid / take-off, resume after "
             "`brake_recover_s`; a note in other phases"),
    Failsafe(EventCode.NONFINITE_MPC, "a non-finite MPC command (avoid, take-off)",
             "BRAKE on the autopilot's position control; LAND after `brake_timeout_s`"),
    Failsafe(EventCode.MPC_FAILING, f"the MPC solver failed {MPC_FAIL_TICKS} ticks in a row (its fallback flew them; "
             "deadline misses do not count)", "latched: BRAKE on position control, LAND after `brake_timeout_s`"),
    Failsafe(EventCode.DEPTH_INVALID, "avoid: the newest frame is not a uint16 z16 image of its intrinsics' size, is "
             "empty, has intrinsics that are not finite or not the configured [camera]'s, or has fewer than "
             "`safety.depth_min_valid_fraction` pixels in range while the view holds ground in range (nose up in "
             "open space no data is the truth)", "BRAKE; resume after `brake_recover_s` of good frames, LAND after "
             "`brake_timeout_s`; on the ground the preflight check `depth_valid` fails"),
    Failsafe(EventCode.NONFINITE_POLICY, "avoid: a non-finite policy output (actor or encoder)",
             "BRAKE; the policy is stepped on while braking; resume or LAND as above"),
    Failsafe(EventCode.DEPTH_STALE, "avoid: the newest usable depth (stamps checked where frames enter) older than "
             "`safety.depth_stale_s`",
             "BRAKE; resume after `brake_recover_s` of health, LAND after `brake_timeout_s`"),
    Failsafe(EventCode.PROXIMITY, "avoid: the proximity guard finds depth or missing ground in the braking envelope "
             "(a note when it caps the speed)", "speed toward it capped; around returned points (not a no-data "
             "region) the flight turned up to `safety.proximity_guide_angle_deg` toward a freer direction (PX4 "
             "CP_GUIDE_ANG); BRAKE if neither can stop in time; resume or LAND"),
    Failsafe(EventCode.TICK_FAILED, f"{TICK_FAIL_BRAKE} failed ticks 0.5 s apart at most", f"BRAKE (failed ticks too, "
             f"a note); after {TICK_FAIL_LAND_S:g} s LAND (every tick failing: the land mode, a note)"),
    Failsafe(EventCode.BRAKE_TIMEOUT, "still faulty (or, after a fence breach, still moving) after `brake_timeout_s`",
             "LAND"),
    Failsafe(EventCode.RECOVERED, "healthy again for `brake_recover_s` while braking", "back to AVOID or TAKEOFF"),
    Failsafe(EventCode.STOPPED, "stopped (below `brake_speed_m_s`) at the goal, or after a fence breach",
             "HOVER; LAND after a fence breach"),
    Failsafe(EventCode.LOOP_STARVED, "`flight.starve_overruns` deadline misses in `starve_window_s`, or one tick "
             "`starve_stall_s` late (a note)", "avoid: no policy, no MPC; brake on position control, then hold "
             "where stopped (above the floor margin)"),
    Failsafe(EventCode.LOOP_RECOVERED, "fewer than half the misses in every window for `starve_recover_s` (a note)",
             "the LSTM memory and MPC warm start reset, the policy flies again"),
    Failsafe(EventCode.LOG_STOPPED, "the flight log stopped (disk full, I/O error) (a note)", "none: the flight goes on"),
    Failsafe(EventCode.TAKEOFF_TIMEOUT, "mission altitude not reached in `safety.takeoff_timeout_s`", "LAND"),
    Failsafe(EventCode.MISSION_TIMEOUT, "goal not reached in `flight.mission_timeout_s`", "HOVER, then LAND"),
    Failsafe(EventCode.SUPERVISOR_ERROR, "the supervisor itself raised", "RELEASED in flight, ABORTED on the ground"),
    Failsafe(EventCode.PREFLIGHT_FAILED, "a preflight check fails (a note, when the failing set changes)",
             "stays on the ground"),
    Failsafe(EventCode.PREFLIGHT_TIMEOUT, "preflight not passed in `safety.preflight_timeout_s`", "ABORTED"),
    Failsafe(EventCode.PREFLIGHT_OK, "every preflight check passes (and start requested)", "ARM"),
    Failsafe(EventCode.COMMAND_REJECTED, "the autopilot refused the companion mode or arming (after retries)",
             "ABORTED on the ground"),
    Failsafe(EventCode.ARM_TIMEOUT, "not armed in the companion mode in `safety.arm_timeout_s`", "ABORTED"),
    Failsafe(EventCode.ARMED, "armed in the companion mode", "TAKEOFF"),
    Failsafe(EventCode.TAKEOFF_DONE, "within `safety.takeoff_tolerance_m` of the mission altitude", "AVOID"),
    Failsafe(EventCode.GOAL_REACHED, "within `flight.goal_tolerance_m` of the goal", "GOAL_REACHED: brake and hold"),
    Failsafe(EventCode.HOVER_DONE, "hovered `safety.hover_s`", "LAND; start = \"pilot\": hand back (the autopilot's "
             "hold mode)"),
    Failsafe(EventCode.ENGAGED, "the pilot's switch to OFFBOARD / GUIDED in the air", "AVOID; no goal: hand back"),
    Failsafe(EventCode.WAYPOINT_REACHED, "at a waypoint that is not the last", "AVOID to the next one (a note)"),
    Failsafe(EventCode.NEW_GOAL, "a DO_REPOSITION to us, a new mission in stand-by", "the goals replaced; AVOID"),
    Failsafe(EventCode.HANDED_BACK, "the autopilot took its hold mode at our request", "STANDBY"),
)


def failsafe_table_markdown() -> str:
    """FAILSAFE_TABLE as the markdown table docs/faults.md holds."""
    rows = ["| code | severity | when | reaction |", "|---|---|---|---|"]
    rows += [f"| `{f.code}` | {f.code.severity.name.lower()} | {f.when} | {f.reaction} |" for f in FAILSAFE_TABLE]
    return "\n".join(rows) + "\n"
