"""Which simulated autopilot flies the quadrotor: the PX4-like one (sim_bridge.px4) or the ArduCopter-like one
(sim_bridge.ardupilot)."""

from __future__ import annotations

SIM_AUTOPILOTS = ("px4", "ardupilot")


def sim_autopilot_class(kind: str):
    """The SimAutopilot class for `kind` ("px4" or "ardupilot")."""
    if kind == "px4":
        from sim_bridge.px4.autopilot import SimAutopilot
        return SimAutopilot
    if kind == "ardupilot":
        from sim_bridge.ardupilot.autopilot import SimArduCopter
        return SimArduCopter
    raise ValueError(f"simulated autopilot {kind!r}: expected one of {', '.join(SIM_AUTOPILOTS)}")


def sim_kind_for(mavlink_autopilot: str) -> str:
    """The simulated autopilot a daemon configured with [mavlink] autopilot = X flies against (auto: PX4)."""
    return "ardupilot" if mavlink_autopilot == "ardupilot" else "px4"
