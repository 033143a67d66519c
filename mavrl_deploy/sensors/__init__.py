"""Depth sensors behind one small interface: the RealSense (realsense.py), the sim camera client (sim.py).

`DepthSource` is what the flight loop reads once per tick:
- `latest()` returns the newest `DepthFrame` received so far, or None before the first; it never blocks
  and returns the same object until a newer frame arrives (the loop tells new frames by `seq`).
- `DepthFrame.stamp_s` is the exposure time on the FLIGHT clock (the clock the loop was given), so the
  supervisor's depth age and the estimator's `state_at(stamp_s)` are both right. Sources that stamp on
  another clock (the sim camera stamps on the autopilot's boot clock) map it before returning.
- On failure (camera unplugged, server gone) `latest()` keeps returning the last frame: the frames
  simply stop getting newer, which the supervisor handles as stale depth. `close()` releases it.
"""

from __future__ import annotations

from typing import Protocol

from mavrl_deploy.records import DepthFrame


class DepthSource(Protocol):
    """The newest depth frame, stamped on the flight clock; never blocks (see the module docstring)."""

    def latest(self) -> DepthFrame | None: ...

    def close(self) -> None: ...
