"""What the flight supervisor (safety.py) takes and gives each tick: its inputs, its directive, the phases it
commands in, and its preflight checks."""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from mavrl_deploy.records import EventCode, Phase, SupervisorEvent, Telemetry

TERMINAL = frozenset({Phase.DONE, Phase.RELEASED, Phase.ABORTED})
# Phases in which we stream setpoints in the companion mode.
COMMANDING = frozenset({Phase.TAKEOFF, Phase.AVOID, Phase.GOAL_REACHED, Phase.HOVER, Phase.BRAKE})

ALLOWED_TRANSITIONS = frozenset({
    (Phase.PREFLIGHT, Phase.ARM), (Phase.PREFLIGHT, Phase.ABORTED),
    (Phase.ARM, Phase.TAKEOFF), (Phase.ARM, Phase.ABORTED),
    (Phase.TAKEOFF, Phase.AVOID), (Phase.TAKEOFF, Phase.BRAKE), (Phase.TAKEOFF, Phase.LAND),
    (Phase.TAKEOFF, Phase.RELEASED),
    (Phase.AVOID, Phase.GOAL_REACHED), (Phase.AVOID, Phase.HOVER), (Phase.AVOID, Phase.BRAKE),
    (Phase.AVOID, Phase.LAND), (Phase.AVOID, Phase.RELEASED),
    (Phase.GOAL_REACHED, Phase.HOVER), (Phase.GOAL_REACHED, Phase.BRAKE), (Phase.GOAL_REACHED, Phase.LAND),
    (Phase.GOAL_REACHED, Phase.RELEASED),
    (Phase.HOVER, Phase.LAND), (Phase.HOVER, Phase.BRAKE), (Phase.HOVER, Phase.RELEASED),
    (Phase.BRAKE, Phase.AVOID), (Phase.BRAKE, Phase.TAKEOFF), (Phase.BRAKE, Phase.LAND), (Phase.BRAKE, Phase.RELEASED),
    (Phase.LAND, Phase.DONE), (Phase.LAND, Phase.RELEASED),
    # start = "pilot": the pilot engages from STANDBY, and every end of a flight is STANDBY again, not final.
    (Phase.PREFLIGHT, Phase.STANDBY), (Phase.STANDBY, Phase.AVOID), (Phase.STANDBY, Phase.HOVER),
    (Phase.STANDBY, Phase.ABORTED), (Phase.AVOID, Phase.STANDBY), (Phase.GOAL_REACHED, Phase.STANDBY),
    (Phase.HOVER, Phase.STANDBY), (Phase.HOVER, Phase.AVOID), (Phase.GOAL_REACHED, Phase.AVOID),
    (Phase.BRAKE, Phase.STANDBY), (Phase.LAND, Phase.STANDBY),
})


class Action(str, enum.Enum):
    """What the flight loop should command this tick."""

    NONE = "none"          # send no setpoints (heartbeat only)
    ARM = "arm"            # stream neutral setpoints, switch to the companion mode, then arm
    TAKEOFF = "takeoff"    # climb to target_pos_enu_m, yaw held at target_yaw_enu_rad
    POLICY = "policy"      # the policy flies towards goal_enu_m through the MPC
    BRAKE = "brake"        # kill the horizontal velocity, hold the altitude of target_pos_enu_m
    HOLD = "hold"          # hover at target_pos_enu_m
    LAND = "land"          # switch the autopilot to its land mode; stop streaming once it is accepted
    RELEASE = "release"    # stop sending setpoints now
    BRAKE_IN_PLACE = "brake_in_place"  # avoid phase, no fresh state: zero velocity on the autopilot's own estimate
    #                                    (no position, no yaw); the policy keeps its schedule
    STARVED_HOLD = "starved_hold"      # avoid phase, the loop starved: brake on position control, then hold where
    #                                    stopped; neither the policy nor the MPC runs
    STANDBY = "standby"    # start = "pilot", not engaged: hold-where-you-are setpoints, when the engage monitor allows
    HAND_BACK = "hand_back"  # hold at target_pos_enu_m and switch the autopilot to its hold mode (the goal is done)


# Telemetry older than this (several LOCAL_POSITION_NED periods) makes the avoid phase brake on the
# autopilot's position controller until telemetry_stale_s releases (or the telemetry is fresh again).
TELEMETRY_LATE_S = 0.15
# The MPC solver failing this many ticks in a row (its fallback flew them; deadline misses are the loop's load,
# not the solver, and do not count): `mpc_failing`, braking on position control.
MPC_FAIL_TICKS = 50
# Brake and hold altitudes stay this far above the geofence floor (safety.geofence_min_alt_m).
FLOOR_MARGIN_M = 0.5
# The loop's ticks raising this many times in a spell: the supervisor brakes, failed ticks brake themselves
# (flight/loop.py) ...
TICK_FAIL_BRAKE = 3
# ... and a spell this long lands (every tick failing: the loop switches the autopilot to its land mode).
TICK_FAIL_LAND_S = 1.0


@dataclass(frozen=True)
class Directive:
    action: Action
    target_pos_enu_m: np.ndarray | None = None
    target_yaw_enu_rad: float | None = None
    goal_enu_m: np.ndarray | None = None
    position_control: bool = False      # the MPC is unhealthy: fly TAKEOFF/BRAKE/HOLD with the autopilot's
    #                                     position controller (SET_POSITION_TARGET_LOCAL_NED) instead
    floor_enu_m: float | None = None    # BRAKE / HOLD / STARVED_HOLD: no altitude target below this (ENU z)
    probe_policy: bool = False          # BRAKE / HOLD: keep stepping the policy at its rate (to see it healthy)
    reason: EventCode | None = None     # why an avoid-phase tick does not fly the policy (BRAKE_IN_PLACE, STARVED_HOLD)


@dataclass(frozen=True)
class SupervisorInputs:
    """One tick's view. `telemetry` is None before the first heartbeat; `depth_t_s` the exposure stamp of
    the newest depth frame (flight clock); `command_error` says why the autopilot refused a mode or arming
    command the flight loop sent for Action.ARM. The flight loop's guards (flight/guards.py) measure the rest."""

    now_s: float
    telemetry: Telemetry | None
    depth_t_s: float | None = None
    policy_ok: bool = True
    mpc_ok: bool = True
    command_error: str | None = None
    depth_problem: str | None = None     # why the newest depth frame cannot be flown on (depth_frame_problem)
    frame_shift_enu_m: np.ndarray | None = None   # the autopilot's local frame moved by this since the last step
    #                                               (an EKF reset: estimator.Estimator.pop_reset_jump)
    mpc_problem: str | None = None        # the MPC solver keeps failing (the flight loop flew its fallback so far)
    mpc_fail_streak: int = 0              # MPC solver failures in a row (its fallback flew them), deadlines apart
    mpc_fail_reason: str = ""             # the last one's reason
    estimate_ok: bool = True              # the estimator has a state at now_s
    starved_since_s: float | None = None  # the loop has been starved of CPU since then (None: it is not)
    engaged: bool = False                 # start = "pilot": the pilot engaged us on this tick (engage.py)
    proximity: str | None = None          # the proximity guard's reason to brake (flight/guards.ProximityWatch)
    tick_failing: str | None = None       # the loop's ticks keep raising (flight/loop.py), why


@dataclass(frozen=True)
class SupervisorOutput:
    phase: Phase
    directive: Directive
    events: tuple[SupervisorEvent, ...]     # what happened in this step


@dataclass(frozen=True)
class PreflightCheck:
    name: str
    ok: bool
    detail: str


def frozen_array(values) -> np.ndarray:
    """A read-only copy: directives hand these arrays to the flight loop."""
    a = np.array(values, dtype=float)
    a.flags.writeable = False
    return a


def name_of(value) -> str:
    """An enum member's name (or the value itself as text), for event reasons."""
    return str(getattr(value, "name", value))


def loop_faults(inp: SupervisorInputs, phase: Phase) -> list[tuple[EventCode, str]]:
    """The loop's own reasons to brake (the first of Supervisor._faults): ticks that keep failing; in the avoid
    phase, the proximity guard's."""
    out = []
    if inp.tick_failing is not None:
        out.append((EventCode.TICK_FAILED, f"the loop's ticks are failing ({inp.tick_failing}); braking"))
    if phase == Phase.AVOID and inp.proximity is not None:
        out.append((EventCode.PROXIMITY, f"proximity guard: {inp.proximity}; braking"))
    return out
