"""Depth sources backed by the simulator: the `mavrl sim` camera stream client and the in-process lockstep camera.

The sim camera stamps each frame with the sim autopilot's boot clock (the clock of MAVLink time_boot_ms,
sim_bridge/camera_stream.py). The flight loop needs the flight clock, so `SimCameraSource` maps a stamp
with the offset the telemetry already measured: Telemetry.t_s (flight clock) - Telemetry.stamp_boot_s
(autopilot boot clock) of the newest kinematic sample, from the link's BootClockMap. Until the first
telemetry sample the offset is unknown and `latest()` returns None (no frame can be aged yet).
In lockstep (`sim_bridge.lockstep.LockstepSim`) the sim clock is the flight clock, so frames pass as they are.
A mapped stamp that is not finite, not increasing, or (with a `clock`) after the frame's arrival is refused
(sensors/stamps.py): `latest()` keeps returning the previous frame, which then ages into stale depth.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

from mavrl_deploy.records import DepthFrame
from mavrl_deploy.sensors.stamps import StampCheck


def telemetry_boot_offset(link) -> float | None:
    """Flight clock minus autopilot boot clock from a MavlinkLink's newest telemetry, or None before it."""
    tm = link.telemetry
    if tm is None or not (math.isfinite(tm.t_s) and math.isfinite(tm.stamp_boot_s)):
        return None
    return float(tm.t_s - tm.stamp_boot_s)


class SimCameraSource:
    """`DepthSource` over the `mavrl sim` camera socket (unix:PATH or tcp:HOST:PORT), stamps mapped to the flight clock.

    `boot_offset()` returns flight clock - sim boot clock (e.g. `lambda: telemetry_boot_offset(link)`);
    the offset is frozen per frame, so a frame keeps one stamp however often it is asked for. `clock` (the
    flight clock) gives each frame its arrival time, which its stamp may not exceed.
    """

    def __init__(self, address: str, boot_offset: Callable[[], float | None], clock=None) -> None:
        from sim_bridge.camera_stream import SimCameraClient

        self.address = address
        self._client = SimCameraClient(address)
        self._boot_offset = boot_offset
        self._clock = clock
        self.stamps = StampCheck()
        self.stamp_problem: str | None = None     # why the newest refused frame was refused
        self._raw: DepthFrame | None = None
        self._mapped: DepthFrame | None = None

    @property
    def stats(self):
        return self._client.stats

    @property
    def connected(self) -> bool:
        return self._client.connected

    def latest(self) -> DepthFrame | None:
        raw = self._client.latest()
        if raw is None:
            return None
        if raw is not self._raw:
            offset = self._boot_offset()
            if offset is None:
                return self._mapped
            self._raw = raw
            arrival = self._clock.now() if self._clock is not None else None
            verdict = self.stamps.check(raw.stamp_s + offset, arrival)
            if not verdict.accepted:
                self.stamp_problem = f"frame {raw.seq}: {verdict.problem}"
                return self._mapped
            self.stamp_problem = None
            self._mapped = replace(raw, stamp_s=verdict.stamp_s, arrival_s=math.nan if arrival is None else arrival)
        return self._mapped

    def close(self) -> None:
        self._client.close()


class LockstepDepthSource:
    """`DepthSource` over a LockstepSim's newest rendered frame (the sim clock is the flight clock)."""

    def __init__(self, sim) -> None:
        self._sim = sim

    def latest(self) -> DepthFrame | None:
        return self._sim.latest_frame

    def close(self) -> None:
        pass
