"""The flight supervisor as pure logic: telemetry, depth, network/MPC/loop health and time in; a phase and what to command out.

Phases (nominal): preflight -> arm -> takeoff -> avoid -> goal_reached -> hover -> land -> done.
`FAILSAFE_TABLE` (failsafe_table.py) is the complete list of reasons the vehicle brakes, holds, lands or is released, one row per
`EventCode`; the airborne failsafes come first, in the order the step checks them (the first that fires wins):
telemetry, mode, arming, an abort (the operator's, or a loop starved for longer than starve_land_s), battery,
geofence, an EKF reset, the faults of the MPC, the camera and the network. The avoid phase's per-tick overrides (`telemetry_late`,
`loop_starved`) change what one tick flies without a phase change; the directive carries their code as
`reason`. docs/faults.md holds the same table (a test keeps them equal) with the fault-injection tests behind it.

Every phase change is a `SupervisorEvent` with a machine-readable code and a sentence of reason;
failing preflight checks are events too (from_phase == to_phase), and so are the loop's own notes
(`note()`: loop_starved, loop_recovered, log_stopped). `step()` never raises on any input and never
leaves ALLOWED_TRANSITIONS; RELEASED, DONE and ABORTED are final.

The supervisor decides *what* to command (`Directive`); the flight loop (flight/loop.py) decides *how* (MPC,
position target, or the autopilot's land mode) and feeds back the result (`command_error`) and the health it
measures (flight/guards.py: depth verdict, MPC failure streak, starvation).
"""

from __future__ import annotations

import math

import numpy as np

from mavrl_deploy.config import FlightConfig, SafetyConfig
from mavrl_deploy.failsafe_table import FAILSAFE_TABLE, Failsafe, failsafe_table_markdown  # noqa: F401 - re-exported
from mavrl_deploy.pilot_goals import PilotGoals
from mavrl_deploy.preflight import preflight_checks
from mavrl_deploy.records import EventCode, Phase, SupervisorEvent  # the supervisor's vocabulary, from here too
from mavrl_deploy.supervisor_io import (
    ALLOWED_TRANSITIONS,
    COMMANDING,
    FLOOR_MARGIN_M,
    MPC_FAIL_TICKS,
    TELEMETRY_LATE_S,
    TERMINAL,
    Action,
    Directive,
    PreflightCheck,
    SupervisorInputs,
    SupervisorOutput,
    frozen_array,
    loop_faults,
    name_of,
)


class Supervisor(PilotGoals):
    """The flight's state machine. Call `step()` once per control tick with that tick's inputs."""

    def __init__(self, safety: SafetyConfig, flight: FlightConfig, goal_enu_m, start_t_s: float = 0.0,
                 auto_start: bool = False) -> None:
        self.safety = safety
        self.flight = flight
        # start = "pilot": no goal yet is allowed (the ground station's mission gives them at engage).
        self.pilot = flight.start == "pilot"
        self._goals: tuple[np.ndarray, ...] = () if goal_enu_m is None else (frozen_array(goal_enu_m),)
        self._goal_index = 0
        self.goal_enu_m = self._goals[0] if self._goals else frozen_array([math.nan] * 3)
        self._handing_back = False
        self.phase = Phase.PREFLIGHT
        self.events: list[SupervisorEvent] = []
        self._step_events: list[SupervisorEvent] = []
        self._now = start_t_s
        self._phase_t0 = start_t_s
        self._start_requested = auto_start
        self._abort_reason: str | None = None
        self._preflight_failing: tuple[str, ...] | None = None
        self.last_checks: tuple[PreflightCheck, ...] = ()
        self._origin: np.ndarray | None = None
        self._yaw: float | None = None
        self._takeoff_target: np.ndarray | None = None
        self._hold_pos: np.ndarray | None = None
        self._hold_yaw: float | None = None
        self._avoid_t0: float | None = None
        self._battery_low_since: float | None = None
        self._brake_then_land = False
        self._brake_resume: Phase = Phase.AVOID
        self._brake_entry: np.ndarray | None = None
        self._brake_stopped_at: np.ndarray | None = None
        self._brake_clear_since: float | None = None
        self._frame_reset: str | None = None
        self._mpc_problem: str | None = None        # latched: a solver that failed MPC_FAIL_TICKS in a row

    # -- commands from outside ---------------------------------------------------------------------

    def request_start(self) -> None:
        """Arm and fly as soon as the preflight checks pass."""
        self._start_requested = True

    def request_abort(self, reason: str = "abort requested") -> None:
        """SIGTERM or the operator: land if flying, give up if still on the ground."""
        self._abort_reason = reason

    @property
    def origin_enu_m(self) -> np.ndarray | None:
        """Where the vehicle stood when the preflight passed: the geofence centre and altitude zero."""
        return self._origin

    def note(self, t_s: float, code: EventCode, reason: str) -> SupervisorEvent:
        """An event the flight loop raises outside a step (loop_starved, loop_recovered, log_stopped): in the
        journal of events as a note, the phase unchanged."""
        ev = SupervisorEvent(t_s, self.phase, self.phase, code, reason)
        self.events.append(ev)
        return ev

    # -- the step ----------------------------------------------------------------------------------

    def step(self, inp: SupervisorInputs) -> SupervisorOutput:
        self._step_events = []
        self._now = float(inp.now_s)
        try:
            self._shift_frame(inp.frame_shift_enu_m)
            self._take_loop_health(inp)
            if self.phase == Phase.PREFLIGHT:
                self._step_preflight(inp)
            elif self.phase == Phase.STANDBY:
                self._step_standby(inp)
            elif self.phase == Phase.ARM:
                self._step_arm(inp)
            elif self.phase not in TERMINAL:
                self._step_airborne(inp)
        except Exception as exc:  # a supervisor bug must not kill the loop: hand the vehicle to the autopilot
            to = Phase.ABORTED if self.phase in (Phase.PREFLIGHT, Phase.ARM) else Phase.RELEASED
            self._event(to, EventCode.SUPERVISOR_ERROR, f"internal error {type(exc).__name__}: {exc}; stopped commanding")
            self.phase = to
        return SupervisorOutput(self.phase, self._directive(inp), tuple(self._step_events))

    def _take_loop_health(self, inp: SupervisorInputs) -> None:
        """The loop's own failings become supervisor state: a solver that keeps failing is latched (the vehicle
        brakes, then lands: it never flies the MPC again), and a loop starved for longer than starve_land_s
        lands as an abort would (an operator's abort reason, when there is one, stays first)."""
        if self._mpc_problem is None and inp.mpc_fail_streak >= MPC_FAIL_TICKS:
            self._mpc_problem = (f"the MPC solver failed {inp.mpc_fail_streak} ticks in a row "
                                 f"(last: {inp.mpc_fail_reason})")
        since = inp.starved_since_s
        if since is not None and self._abort_reason is None and self.phase in COMMANDING \
                and self._now - since > self.flight.starve_land_s:
            self._abort_reason = f"loop starved for {self._now - since:.1f} s (limit {self.flight.starve_land_s:g} s)"

    def _mpc_failing(self, inp: SupervisorInputs) -> str | None:
        return inp.mpc_problem if inp.mpc_problem is not None else self._mpc_problem

    def _floor_enu_m(self) -> float | None:
        """No brake or hold altitude below FLOOR_MARGIN_M above the geofence floor: the supervisor brakes at the
        altitude where the fault found the vehicle, which after a floor breach is the floor."""
        if self._origin is None:
            return None
        return float(self._origin[2]) + self.safety.geofence_min_alt_m + FLOOR_MARGIN_M

    def _event(self, to_phase: Phase, code: EventCode, reason: str) -> None:
        ev = SupervisorEvent(self._now, self.phase, to_phase, code, reason)
        self.events.append(ev)
        self._step_events.append(ev)

    def _go(self, to_phase: Phase, code: EventCode, reason: str) -> None:
        if self.pilot and to_phase in (Phase.RELEASED, Phase.DONE):
            to_phase = Phase.STANDBY        # the pilot has it; we wait for the next engage instead of exiting
        if to_phase == Phase.STANDBY:
            self._handing_back = False
        if (self.phase, to_phase) not in ALLOWED_TRANSITIONS:
            raise AssertionError(f"supervisor bug: {self.phase.value} -> {to_phase.value} is not an allowed transition")
        self._event(to_phase, code, reason)
        self.phase = to_phase
        self._phase_t0 = self._now

    def _step_preflight(self, inp: SupervisorInputs) -> None:
        if self._abort_reason is not None:
            self._go(Phase.ABORTED, EventCode.ABORT_REQUESTED, f"{self._abort_reason} before take-off")
            return
        checks = preflight_checks(inp, self.safety, self.flight, self.goal_enu_m if self._goals else None)
        self.last_checks = checks
        failing = tuple(c.name for c in checks if not c.ok)
        if failing != self._preflight_failing:
            self._preflight_failing = failing
            if failing:
                self._event(Phase.PREFLIGHT, EventCode.PREFLIGHT_FAILED,
                            "; ".join(f"{c.name}: {c.detail}" for c in checks if not c.ok))
            else:
                self._event(Phase.PREFLIGHT, EventCode.PREFLIGHT_OK, "all preflight checks pass")
        tm = inp.telemetry
        if not failing and self._start_requested:
            self._origin = frozen_array(tm.pos_enu_m)
            self._yaw = float(tm.yaw_enu_rad)
            then = ("waiting for the pilot to engage (take off in a position mode, then switch to the companion mode)"
                    if self.pilot else "arming")
            self._go(Phase.STANDBY if self.pilot else Phase.ARM, EventCode.PREFLIGHT_OK,
                     f"preflight passed at ENU {np.round(self._origin, 2).tolist()}; {then}")
        elif self._now - self._phase_t0 > self.safety.preflight_timeout_s and not self.pilot:
            # start = "pilot" keeps waiting: it commands nothing, and the pilot may come much later
            detail = "; ".join(f"{c.name}: {c.detail}" for c in checks if not c.ok) or "start was never requested"
            self._go(Phase.ABORTED, EventCode.PREFLIGHT_TIMEOUT,
                     f"preflight did not pass within {self.safety.preflight_timeout_s} s ({detail})")

    def _step_arm(self, inp: SupervisorInputs) -> None:
        tm = inp.telemetry
        if self._abort_reason is not None:
            self._go(Phase.ABORTED, EventCode.ABORT_REQUESTED, f"{self._abort_reason} while arming")
        elif inp.command_error:
            self._go(Phase.ABORTED, EventCode.COMMAND_REJECTED, f"the autopilot refused: {inp.command_error}")
        elif tm is None or tm.age_s(self._now) > self.safety.telemetry_stale_s:
            age = math.inf if tm is None else tm.age_s(self._now)
            self._go(Phase.ABORTED, EventCode.TELEMETRY_STALE, f"no telemetry for {age:.2f} s while arming")
        elif tm.armed and tm.mode.is_companion:
            self._takeoff_target = frozen_array(self._origin + np.array([0.0, 0.0, self.flight.mission_altitude_m]))
            self._go(Phase.TAKEOFF, EventCode.ARMED, f"armed in {tm.mode.name}; climbing to "
                     f"{self.flight.mission_altitude_m} m")
        elif self._now - self._phase_t0 > self.safety.arm_timeout_s:
            self._go(Phase.ABORTED, EventCode.ARM_TIMEOUT,
                     f"not armed in the companion mode within {self.safety.arm_timeout_s} s "
                     f"(armed={tm.armed}, mode {tm.mode.name})")

    def _step_airborne(self, inp: SupervisorInputs) -> None:
        tm = inp.telemetry
        s = self.safety
        # 1. telemetry: without it we cannot fly; the autopilot's offboard-loss failsafe can.
        age = math.inf if tm is None else tm.age_s(self._now)
        if age > s.telemetry_stale_s:
            self._go(Phase.RELEASED, EventCode.TELEMETRY_STALE, f"no telemetry for {age:.2f} s (limit {s.telemetry_stale_s} s): "
                     "stopped commanding, the autopilot's own failsafe takes over")
            return
        # 2. the mode: a pilot switch (or an autopilot failsafe) ends our authority at once.
        allowed = tm.mode.is_companion or (self.phase == Phase.LAND and tm.mode.is_land)
        if not allowed and self._handing_back:
            self._go(Phase.STANDBY, EventCode.HANDED_BACK, f"the autopilot holds in {tm.mode.name}; waiting for the "
                     "pilot to engage again")
            return
        if not allowed:
            self._go(Phase.RELEASED, EventCode.MODE_CHANGED, f"the autopilot is in {tm.mode.name}, no longer in the companion "
                     "mode: the pilot or a failsafe took over; stopped commanding")
            return
        if not tm.armed:
            if self.phase == Phase.LAND:
                self._go(Phase.DONE, EventCode.LANDED, f"landed and disarmed ({name_of(tm.landed_state)})")
            else:
                self._go(Phase.RELEASED, EventCode.DISARMED,
                         f"the vehicle disarmed during {self.phase.value}; stopped commanding")
            return
        if self.phase == Phase.LAND:
            return
        if self._abort_reason is not None:
            self._go(Phase.LAND, EventCode.ABORT_REQUESTED, f"{self._abort_reason}: landing")
            return
        # 3. battery, debounced: voltage sags under load.
        low = self._battery_low(tm)
        if low is None:
            self._battery_low_since = None
        else:
            self._battery_low_since = self._now if self._battery_low_since is None else self._battery_low_since
            if self._now - self._battery_low_since >= s.battery_low_hold_s:
                self._go(Phase.LAND, EventCode.LOW_BATTERY, f"{low} for {self._now - self._battery_low_since:.1f} s: landing")
                return
        # 4. geofence: brake, then land.
        breach = self._geofence_breach(tm)
        if breach and not (self.phase == Phase.BRAKE and self._brake_then_land):
            self._enter_brake(tm, EventCode.GEOFENCE, f"geofence: {breach}; braking, then landing", then_land=True)
            return
        # 5. the autopilot's estimator reset its frame: the state we fly on just restarted; stop, then resume.
        reset, self._frame_reset = self._frame_reset, None
        if reset is not None:
            if self.phase in (Phase.AVOID, Phase.TAKEOFF):
                self._enter_brake(tm, EventCode.ESTIMATOR_RESET, f"{reset}; braking until the estimate settles", then_land=False)
                return
            self._event(self.phase, EventCode.ESTIMATOR_RESET, reset)
        # 6-7. faults of the networks and the camera.
        if self.phase in (Phase.AVOID, Phase.TAKEOFF):
            faults = self._faults(inp, self.phase)
            if faults:
                code, reason = faults[0]
                self._enter_brake(tm, code, reason, then_land=False)
                return
        getattr(self, f"_nominal_{self.phase.value}")(inp, tm)

    # -- nominal progress per phase ----------------------------------------------------------------

    def _nominal_takeoff(self, inp: SupervisorInputs, tm) -> None:
        err = abs(float(tm.pos_enu_m[2] - self._takeoff_target[2]))
        if err < self.safety.takeoff_tolerance_m:
            self._avoid_t0 = self._now
            self._go(Phase.AVOID, EventCode.TAKEOFF_DONE, f"at {tm.pos_enu_m[2] - self._origin[2]:.2f} m above the origin; "
                     "the policy flies")
        elif self._now - self._phase_t0 > self.safety.takeoff_timeout_s:
            self._go(Phase.LAND, EventCode.TAKEOFF_TIMEOUT,
                     f"mission altitude not reached within {self.safety.takeoff_timeout_s} s ({err:.2f} m short); landing")

    def _nominal_avoid(self, inp: SupervisorInputs, tm) -> None:
        d = float(np.linalg.norm(self.goal_enu_m[:2] - tm.pos_enu_m[:2]))
        if d < self.flight.goal_tolerance_m and self._next_waypoint(d):
            return
        if d < self.flight.goal_tolerance_m:
            self._set_hold(tm)
            self._go(Phase.GOAL_REACHED, EventCode.GOAL_REACHED, f"{d:.2f} m from the goal (tolerance "
                     f"{self.flight.goal_tolerance_m} m); braking")
        elif self._avoid_t0 is not None and self._now - self._avoid_t0 > self.flight.mission_timeout_s:
            self._set_hold(tm)
            self._go(Phase.HOVER, EventCode.MISSION_TIMEOUT, f"goal not reached within {self.flight.mission_timeout_s} s "
                     f"({d:.1f} m away); hovering, then landing")

    def _nominal_goal_reached(self, inp: SupervisorInputs, tm) -> None:
        speed = float(np.linalg.norm(tm.vel_enu_m_s[:2]))
        if speed < self.safety.brake_speed_m_s:
            self._set_hold(tm)
            self._go(Phase.HOVER, EventCode.STOPPED, f"stopped at the goal ({speed:.2f} m/s); hovering {self.safety.hover_s} s")

    def _nominal_hover(self, inp: SupervisorInputs, tm) -> None:
        if self.pilot:
            self._hover_then_hand_back()
            return
        if self._now - self._phase_t0 >= self.safety.hover_s:
            self._go(Phase.LAND, EventCode.HOVER_DONE, f"hovered {self.safety.hover_s} s; landing")

    def _nominal_brake(self, inp: SupervisorInputs, tm) -> None:
        s = self.safety
        speed = float(np.linalg.norm(tm.vel_enu_m_s[:2]))
        if self._brake_stopped_at is None and speed < s.brake_speed_m_s:
            self._brake_stopped_at = frozen_array([tm.pos_enu_m[0], tm.pos_enu_m[1], self._brake_entry[2]])
        if self._brake_then_land:
            if self._brake_stopped_at is not None:
                self._go(Phase.LAND, EventCode.STOPPED, f"stopped ({speed:.2f} m/s) after the geofence breach; landing")
            elif self._now - self._phase_t0 > s.brake_timeout_s:
                self._go(Phase.LAND, EventCode.BRAKE_TIMEOUT, f"still at {speed:.2f} m/s after {s.brake_timeout_s} s; landing")
            return
        faults = self._faults(inp, self._brake_resume)
        if faults:
            self._brake_clear_since = None
            if self._now - self._phase_t0 > s.brake_timeout_s:
                self._go(Phase.LAND, EventCode.BRAKE_TIMEOUT, f"{faults[0][1]} for more than {s.brake_timeout_s} s; landing")
            return
        self._brake_clear_since = self._now if self._brake_clear_since is None else self._brake_clear_since
        if self._now - self._brake_clear_since >= s.brake_recover_s:
            self._go(self._brake_resume, EventCode.RECOVERED, f"healthy again for {s.brake_recover_s} s; "
                     f"resuming {self._brake_resume.value}")

    # -- helpers -----------------------------------------------------------------------------------

    def _shift_frame(self, shift) -> None:
        """Move every point held in the autopilot's local frame by `shift` (ENU m): after an EKF reset the same
        place has new coordinates, and a goal or hold point left in the old ones would be flown to."""
        if shift is None:
            return
        d = np.asarray(shift, dtype=float).reshape(-1)
        if d.shape != (3,) or not np.all(np.isfinite(d)):
            return
        self.goal_enu_m = frozen_array(self.goal_enu_m + d)
        self._goals = tuple(frozen_array(g + d) for g in self._goals)
        for name in ("_origin", "_takeoff_target", "_hold_pos", "_brake_entry", "_brake_stopped_at"):
            p = getattr(self, name)
            if p is not None:
                setattr(self, name, frozen_array(p + d))
        self._frame_reset = (f"the autopilot's position estimate jumped by {np.round(d, 2).tolist()} m ({np.linalg.norm(d):.2f}"
                             " m, an EKF reset); goal, fence origin and hold points moved with it")
        small = float(np.linalg.norm(d)) < self.safety.estimator_reset_brake_m   # a heading-only reset: cm
        if small or self.phase in (Phase.PREFLIGHT, Phase.ARM, Phase.LAND, *TERMINAL):
            self._event(self.phase, EventCode.ESTIMATOR_RESET, self._frame_reset + ("; small, no brake" * small))
            self._frame_reset = None

    def _faults(self, inp: SupervisorInputs, phase: Phase) -> list[tuple[EventCode, str]]:
        """What stops `phase` (AVOID or TAKEOFF) from continuing, most severe first."""
        out = loop_faults(inp, phase)
        if not inp.mpc_ok:
            out.append((EventCode.NONFINITE_MPC, "the MPC output is not finite; braking with the autopilot's position control"))
        mpc_problem = self._mpc_failing(inp)
        if mpc_problem is not None:
            out.append((EventCode.MPC_FAILING, f"{mpc_problem}; braking with the autopilot's position control"))
        if phase == Phase.AVOID:
            if inp.depth_problem is not None:
                out.append((EventCode.DEPTH_INVALID, f"the depth frame is unusable ({inp.depth_problem}); braking"))
            if not inp.policy_ok:
                out.append((EventCode.NONFINITE_POLICY, "the policy output is not finite; braking"))
            depth_age = math.inf if inp.depth_t_s is None else self._now - inp.depth_t_s
            if depth_age > self.safety.depth_stale_s:
                out.append((EventCode.DEPTH_STALE, f"no depth frame for {depth_age:.2f} s (limit {self.safety.depth_stale_s} s); "
                            "braking to hover"))
        return out

    def _enter_brake(self, tm, code: EventCode, reason: str, then_land: bool) -> None:
        if self.phase != Phase.BRAKE:
            self._brake_resume = self.phase if self.phase in (Phase.AVOID, Phase.TAKEOFF) else Phase.AVOID
            self._brake_entry = frozen_array(tm.pos_enu_m)
            self._brake_stopped_at = None
            self._hold_yaw = float(tm.yaw_enu_rad)
        self._brake_then_land = then_land
        self._brake_clear_since = None
        if self.phase == Phase.BRAKE:      # escalation (a fence breach while braking): an event, same phase
            self._event(Phase.BRAKE, code, reason)
            self._phase_t0 = self._now
            return
        self._go(Phase.BRAKE, code, reason)

    def _set_hold(self, tm) -> None:
        self._hold_pos = frozen_array(tm.pos_enu_m)
        self._hold_yaw = float(tm.yaw_enu_rad)

    def _battery_low(self, tm) -> str | None:
        s = self.safety
        if not math.isnan(tm.battery_v) and tm.battery_v < s.battery_low_v:
            return f"battery {tm.battery_v:.2f} V below {s.battery_low_v} V"
        if not math.isnan(tm.battery_pct) and tm.battery_pct < s.battery_low_pct:
            return f"battery {tm.battery_pct:.0f} % below {s.battery_low_pct} %"
        return None

    def _geofence_breach(self, tm) -> str | None:
        s = self.safety
        rel = np.asarray(tm.pos_enu_m, dtype=float) - self._origin
        d = float(np.linalg.norm(rel[:2]))
        if d > s.geofence_radius_m:
            return f"{d:.1f} m from the origin (radius {s.geofence_radius_m} m)"
        if rel[2] > s.geofence_max_alt_m:
            return f"{rel[2]:.1f} m above the origin (ceiling {s.geofence_max_alt_m} m)"
        if self.phase == Phase.AVOID and rel[2] < s.geofence_min_alt_m:
            return f"{rel[2]:.2f} m above the origin (floor {s.geofence_min_alt_m} m while avoiding)"
        return None

    def _directive(self, inp: SupervisorInputs) -> Directive:
        pc = not inp.mpc_ok or self._mpc_failing(inp) is not None
        ph = self.phase
        if ph == Phase.ARM:
            return Directive(Action.ARM)
        if ph == Phase.TAKEOFF:
            return Directive(Action.TAKEOFF, self._takeoff_target, self._yaw, position_control=pc)
        if ph == Phase.AVOID:
            if inp.starved_since_s is not None:
                # MPC setpoints are only safe from a live loop (PX4 flies the last one until COM_OF_LOSS_T):
                # the autopilot's position controller stays sane at any setpoint rate.
                return Directive(Action.STARVED_HOLD, floor_enu_m=self._floor_enu_m(), reason=EventCode.LOOP_STARVED)
            tm = inp.telemetry
            if not inp.estimate_ok or tm is None or tm.age_s(self._now) > TELEMETRY_LATE_S:
                # Flying rates on an extrapolated state flips the vehicle within half a second, and PX4 keeps
                # executing the last setpoint for COM_OF_LOSS_T after we stop: brake on the autopilot's estimate.
                return Directive(Action.BRAKE_IN_PLACE, reason=EventCode.TELEMETRY_LATE)
            return Directive(Action.POLICY, goal_enu_m=self.goal_enu_m, position_control=pc)
        floor = self._floor_enu_m()
        if ph == Phase.BRAKE:
            # braking from a fault of the policy's inputs: keep stepping it, so that it can be seen healthy again
            probe = self._brake_resume == Phase.AVOID
            if self._brake_stopped_at is None:
                return Directive(Action.BRAKE, self._brake_entry, self._hold_yaw, position_control=pc,
                                 floor_enu_m=floor, probe_policy=probe)
            return Directive(Action.HOLD, self._brake_stopped_at, self._hold_yaw, position_control=pc,
                             floor_enu_m=floor, probe_policy=probe)
        if ph == Phase.HOVER and self._handing_back:
            return Directive(Action.HAND_BACK, self._hold_pos, self._hold_yaw, position_control=pc, floor_enu_m=floor)
        if ph in (Phase.GOAL_REACHED, Phase.HOVER):
            return Directive(Action.HOLD, self._hold_pos, self._hold_yaw, position_control=pc, floor_enu_m=floor)
        if ph == Phase.STANDBY:
            return Directive(Action.STANDBY)
        if ph == Phase.LAND:
            return Directive(Action.LAND)
        if ph in (Phase.RELEASED, Phase.ABORTED):
            return Directive(Action.RELEASE)
        return Directive(Action.NONE)
