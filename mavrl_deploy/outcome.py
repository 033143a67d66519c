"""How `mavrl fly` ended, as one line and an exit code a script can act on.

Classes (exit code): arrived (0: goal reached, hovered, landed), error (1: could not start or stopped
commanding after a second interrupt; printed by the command itself), aborted (2: a failsafe landed the vehicle
or the mission never took off, with the code and the supervisor's sentence), signal (3: SIGTERM or SIGINT
landed it, or ended it on the ground), released (4: the daemon stopped commanding; the pilot or the
autopilot's own failsafe has the vehicle). docs/faults.md lists the codes.
"""

from __future__ import annotations

from dataclasses import dataclass

from mavrl_deploy.records import EventCode

EXIT_ARRIVED, EXIT_ERROR, EXIT_ABORTED, EXIT_SIGNAL, EXIT_RELEASED = 0, 1, 2, 3, 4
SIGNAL_NAMES = ("SIGTERM", "SIGINT")

EXIT_CODES_HELP = (f"exit status: {EXIT_ARRIVED} arrived, {EXIT_ERROR} error (did not fly, or interrupted twice), "
                   f"{EXIT_ABORTED} aborted by a failsafe (landed, or never took off), {EXIT_SIGNAL} landed by "
                   f"SIGTERM/SIGINT, {EXIT_RELEASED} released to the pilot or the autopilot's failsafe; the last "
                   "line printed names the outcome")


@dataclass(frozen=True)
class FlightOutcome:
    """The class of a finished flight, why, and its exit code."""

    kind: str          # "arrived", "aborted", "signal", "released"
    code: str          # the supervisor event that decided it ("goal_reached", "geofence", "abort_requested", ...)
    reason: str
    exit_code: int

    def line(self) -> str:
        if self.kind == "arrived":
            return f"mavrl fly: outcome arrived: {self.reason}"
        if self.kind == "signal":
            return f"mavrl fly: outcome landed by signal: {self.reason}"
        if self.kind == "released":
            return f"mavrl fly: outcome released to the pilot ({self.code}): {self.reason}"
        return f"mavrl fly: outcome aborted ({self.code}): {self.reason}"


def _code(event) -> str:
    return str(getattr(event.code, "value", event.code))


def _phase(value) -> str:
    return str(getattr(value, "value", value))


def classify(final_phase, events) -> FlightOutcome:
    """The outcome of a flight from its final phase and supervisor events (FlightResult.phase / .events)."""
    events = list(events)
    final = _phase(final_phase)
    transitions = [e for e in events if _phase(e.from_phase) != _phase(e.to_phase)]
    signal_event = next((e for e in transitions if _code(e) == EventCode.ABORT_REQUESTED
                         and any(e.reason.startswith(name) for name in SIGNAL_NAMES)), None)
    if final == "released":
        last = next((e for e in reversed(transitions) if _phase(e.to_phase) == "released"), None)
        return FlightOutcome("released", _code(last) if last else "released",
                             last.reason if last else "stopped commanding", EXIT_RELEASED)
    if signal_event is not None:
        return FlightOutcome("signal", "abort_requested", signal_event.reason, EXIT_SIGNAL)
    reached = next((e for e in events if _code(e) == EventCode.GOAL_REACHED), None)
    if final == "done" and reached is not None:
        return FlightOutcome("arrived", "goal_reached", reached.reason, EXIT_ARRIVED)
    # The last unplanned transition into a landing or an abort decided it (a brake it recovered from did not);
    # failing that, the last unplanned one of any kind.
    planned = (EventCode.TAKEOFF_DONE, EventCode.GOAL_REACHED, EventCode.STOPPED, EventCode.HOVER_DONE,
               EventCode.LANDED, EventCode.PREFLIGHT_OK, EventCode.ARMED, EventCode.RECOVERED, EventCode.LOOP_RECOVERED,
               EventCode.ENGAGED, EventCode.WAYPOINT_REACHED, EventCode.NEW_GOAL, EventCode.HANDED_BACK)
    unplanned = [e for e in transitions if _code(e) not in planned]
    cause = next((e for e in reversed(unplanned) if _phase(e.to_phase) in ("land", "aborted")), None)
    if cause is None:
        cause = unplanned[-1] if unplanned else (transitions[-1] if transitions else None)
    return FlightOutcome("aborted", _code(cause) if cause else final, cause.reason if cause else f"ended in {final}",
                         EXIT_ABORTED)
