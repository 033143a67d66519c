"""The supervisor's part for `[flight] start = "pilot"` (safety.Supervisor inherits it): the STANDBY step (the
pilot's engage: AVOID towards the current goal, or with no goal at all a hand-back at once) and the goals the ground
station gives (`set_goals`: a mission read from the autopilot, a DO_REPOSITION; `goal_problem`: the geofence check
each one passes before it is flown). It works on the supervisor's own state and speaks through its `_go` / `_event`.
"""

from __future__ import annotations

import numpy as np

from mavrl_deploy.records import EventCode, Phase, SupervisorEvent
from mavrl_deploy.supervisor_io import SupervisorInputs, frozen_array


class PilotGoals:
    """Stand-by, the engage and the goal list of safety.Supervisor (see the module docstring)."""

    def _step_standby(self, inp: SupervisorInputs) -> None:
        if self._abort_reason is not None:
            self._go(Phase.ABORTED, EventCode.ABORT_REQUESTED, f"{self._abort_reason} while waiting for the pilot")
            return
        if not inp.engaged:
            return
        tm = inp.telemetry
        if self._goal_index >= len(self._goals):    # the last goal was flown: the next engage flies them again
            self._goal_index = 0
        if not self._goals:
            self._set_hold(tm)
            self._handing_back = True
            self._go(Phase.HOVER, EventCode.ENGAGED, f"engaged in {tm.mode.name}, but there is no goal (no mission "
                     "uploaded, no --goal): handing back at once")
            return
        self.goal_enu_m = self._goals[self._goal_index]
        self._avoid_t0 = self._now
        self._go(Phase.AVOID, EventCode.ENGAGED, f"engaged in {tm.mode.name} at ENU "
                 f"{np.round(tm.pos_enu_m, 1).tolist()}; flying to {self._goal_name()} "
                 f"ENU {np.round(self.goal_enu_m, 1).tolist()}")

    def set_goals(self, goals, why: str) -> list[SupervisorEvent]:
        """Replace the goals (a mission read from the autopilot, a DO_REPOSITION): flown in order from the first.
        Engaged and holding at the last goal, the vehicle flies on to the new one. Returns the events it raised."""
        new = tuple(frozen_array(g) for g in goals)
        if not new:
            return []
        first = len(self.events)
        self._goals, self._goal_index = new, 0
        self.goal_enu_m = new[0]
        if self.phase in (Phase.GOAL_REACHED, Phase.HOVER) and self.pilot:
            self._handing_back = False
            self._avoid_t0 = self._now
            self._go(Phase.AVOID, EventCode.NEW_GOAL, f"{why}: flying to ENU {np.round(self.goal_enu_m, 1).tolist()}")
        else:
            self._event(self.phase, EventCode.NEW_GOAL, f"{why}: goal ENU {np.round(self.goal_enu_m, 1).tolist()}"
                        + (f" and {len(new) - 1} more" if len(new) > 1 else ""))
        return self.events[first:]

    @property
    def goals(self) -> tuple[np.ndarray, ...]:
        return self._goals

    def goal_problem(self, goal_enu_m) -> str | None:
        """Why a goal from the ground station may not be flown (outside the geofence around the origin), or None."""
        g = np.asarray(goal_enu_m, dtype=float)
        if g.shape != (3,) or not np.all(np.isfinite(g)):
            return f"goal {g.tolist()} is not a finite (E, N, U) point"
        if self._origin is None:
            return "no origin yet (the preflight has not passed)"
        s = self.safety
        d = float(np.linalg.norm(g[:2] - self._origin[:2]))
        up = float(g[2] - self._origin[2])
        if d > s.geofence_radius_m or not s.geofence_min_alt_m <= up <= s.geofence_max_alt_m:
            return (f"goal {d:.1f} m from the origin, {up:.1f} m up: outside the fence ({s.geofence_radius_m} m, "
                    f"[{s.geofence_min_alt_m}, {s.geofence_max_alt_m}] m)")
        return None

    def _goal_name(self) -> str:
        return f"waypoint {self._goal_index + 1} of {len(self._goals)}" if len(self._goals) > 1 else "the goal"

    def _next_waypoint(self, d: float) -> bool:
        """Arrived (d m) at a goal that is not the last: fly on to the next one (True); at the last, False."""
        if self._goal_index + 1 >= len(self._goals):
            self._goal_index = len(self._goals)
            return False
        reached = self._goal_name()
        self._goal_index += 1
        self.goal_enu_m = self._goals[self._goal_index]
        self._event(self.phase, EventCode.WAYPOINT_REACHED, f"{reached} reached ({d:.2f} m); flying to "
                    f"{self._goal_name()} ENU {np.round(self.goal_enu_m, 1).tolist()}")
        return True

    def _hover_then_hand_back(self) -> None:
        """HOVER for safety.hover_s at the last goal, then ask for the autopilot's hold mode (Action.HAND_BACK)."""
        if self._now - self._phase_t0 >= self.safety.hover_s and not self._handing_back:
            self._handing_back = True
            self._event(self.phase, EventCode.HOVER_DONE, f"hovered {self.safety.hover_s} s; handing back to the "
                        "autopilot's hold mode")
