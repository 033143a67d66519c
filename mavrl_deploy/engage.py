"""The pilot's engage model: when the daemon may stream setpoints, when it has the vehicle, when it gave it back.

With `[flight] start = "pilot"` the daemon never arms and never switches modes by itself. It streams stand-by
setpoints (hold where the vehicle is) so that the autopilot can accept OFFBOARD (PX4) or GUIDED (ArduPilot), and
waits. `EngageMonitor.step()` reads each telemetry snapshot and answers with what the daemon may do:

- STANDBY: the vehicle is in a pilot's mode (or the autopilot's failsafe mode): stream stand-by setpoints, nothing
  else. Only from here can an engage happen.
- ENGAGED: the pilot switched the vehicle into the companion mode while we were streaming, armed and in the air:
  the daemon flies. It stays ENGAGED while the vehicle stays armed, airborne and in that mode.
- RELEASED (an event, then STANDBY again): the pilot switched away, the vehicle disarmed or landed. The daemon stops
  commanding on this very snapshot (within one setpoint period) and waits for the next engage; it does not exit.
- SILENT: the vehicle is in the companion mode but nobody engaged us here: on the ground (a pilot must not arm into
  our control there) or already in it when the daemon started (a restart mid-air). Nothing is sent: the autopilot's
  own offboard-loss failsafe takes the vehicle (COM_OF_LOSS_T, then a position mode on PX4), the pilot has it, and the
  next engage is the pilot's switch again.
The monitor is pure (no link): the loop sends what it allows.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from mavrl_deploy.mavlink.modes import LandedState


class EngageState(str, enum.Enum):
    STANDBY = "standby"        # stream stand-by setpoints; wait for the pilot's switch
    ENGAGED = "engaged"        # the pilot gave us the vehicle: fly
    SILENT = "silent"          # in the companion mode without an engage of ours: send nothing


@dataclass(frozen=True)
class EngageStep:
    """One snapshot's answer: the state, and the edge it crossed (None, "engaged" or "released" with why)."""

    state: EngageState
    event: str | None = None
    reason: str = ""

    @property
    def may_stream(self) -> bool:
        return self.state is not EngageState.SILENT


class EngageMonitor:
    """See the module docstring. `companion_mode` names the mode the pilot engages us with (for the operator's
    messages); any companion mode of the dialect (FlightMode.is_companion) engages. A vehicle whose landed state is
    unknown never counts as airborne: no engage without EXTENDED_SYS_STATE."""

    def __init__(self, companion_mode: str) -> None:
        self.companion_mode = companion_mode
        self.state = EngageState.SILENT        # nothing until the first snapshot says where the vehicle is
        self.engages = 0
        self.releases = 0
        self._streamed_outside = False          # we streamed stand-by setpoints while it was in another mode

    def step(self, telemetry) -> EngageStep:
        """The telemetry snapshot (None: none yet) -> what the daemon may do now."""
        if telemetry is None:
            return self._to(EngageState.SILENT, "released" if self.state is EngageState.ENGAGED else None,
                            "no telemetry")
        in_companion = telemetry.mode.is_companion
        airborne = telemetry.armed and telemetry.landed_state not in (LandedState.ON_GROUND, LandedState.UNDEFINED) \
            and math.isfinite(telemetry.pos_t_s)
        if self.state is EngageState.ENGAGED:
            if not in_companion:
                return self._release(EngageState.STANDBY, f"the pilot switched to {telemetry.mode.name}")
            if not telemetry.armed:
                return self._release(EngageState.SILENT, "the vehicle disarmed")
            if not airborne:
                return self._release(EngageState.SILENT, "the vehicle is on the ground")
            return EngageStep(EngageState.ENGAGED)
        if not in_companion:
            self._streamed_outside = True
            return self._to(EngageState.STANDBY)
        if self._streamed_outside and airborne:
            self.engages += 1
            self._streamed_outside = False
            return self._to(EngageState.ENGAGED, "engaged", f"the pilot switched to {self.companion_mode}")
        # In the companion mode without our engage: on the ground, or the vehicle was there before we were.
        self._streamed_outside = False
        return self._to(EngageState.SILENT)

    def silence(self, reason: str) -> EngageStep:
        """The flight ended on our side (the supervisor released: telemetry lost, landed): send nothing until the
        vehicle is seen outside the companion mode, as after a restart."""
        if self.state is EngageState.ENGAGED:
            return self._release(EngageState.SILENT, reason)
        return self._to(EngageState.SILENT)

    def _release(self, to: EngageState, reason: str) -> EngageStep:
        self.releases += 1
        self._streamed_outside = False
        return self._to(to, "released", reason)

    def _to(self, state: EngageState, event: str | None = None, reason: str = "") -> EngageStep:
        self.state = state
        return EngageStep(state, event, reason)
