"""Camera stamps checked where frames enter: finite, increasing, and never later than the frame's arrival.

A frame's stamp says when its image was exposed, and the supervisor ages depth by it (safety.py depth_stale).
A camera or driver that stamps in the future (or +inf) would keep the depth looking fresh after the camera
stalls, so the drone would fly on a frozen image; a NaN stamp poisons everything that interpolates with it.
So every source, and the depth worker again for any source, runs its stamps through a `StampCheck`:

- a stamp that is not a finite number: the frame is rejected;
- a stamp more than `future_tolerance_s` after the frame's arrival (on the same clock): rejected, and it does
  not become the reference for the next frame, so one bad stamp costs one frame;
- a stamp not after the previous accepted frame's: rejected (a clock that runs backwards or repeats);
- otherwise accepted, clamped to the arrival time (a frame cannot be exposed after it arrived; the sim's
  boot-clock mapping carries the telemetry's own latency and can land a millisecond late).
A rejected frame is never flown on: the frames stop getting newer, which the supervisor handles as stale depth.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

# A stamp this far after its arrival is a broken clock, not jitter of the boot-clock mapping (~1 ms).
FUTURE_TOLERANCE_S = 0.1


@dataclass(frozen=True)
class StampVerdict:
    """stamp_s: the stamp to fly on (clamped to the arrival), or None when the frame is rejected; problem: why."""

    stamp_s: float | None
    problem: str | None = None

    @property
    def accepted(self) -> bool:
        return self.stamp_s is not None


class StampCheck:
    """The checks of the module docstring for one stream of frames; `check` once per new frame."""

    def __init__(self, future_tolerance_s: float = FUTURE_TOLERANCE_S) -> None:
        self.future_tolerance_s = float(future_tolerance_s)
        self.rejected = 0            # frames refused
        self.clamped = 0             # frames whose stamp was moved back to their arrival
        self._last_raw_s = -math.inf

    def reset(self) -> None:
        """Forget the previous stamp (a source that reconnected to a restarted camera clock)."""
        self._last_raw_s = -math.inf

    def check(self, stamp_s, arrival_s: float | None) -> StampVerdict:
        """The verdict on one frame stamped stamp_s that arrived at arrival_s (None: no arrival clock known)."""
        if isinstance(stamp_s, bool) or not isinstance(stamp_s, numbers.Real):
            return self._reject(f"stamp {stamp_s!r} is not a number")
        stamp = float(stamp_s)
        if not math.isfinite(stamp):
            return self._reject(f"stamp {stamp} is not finite")
        if arrival_s is not None and not math.isfinite(arrival_s):
            return self._reject(f"arrival time {arrival_s} is not finite")
        if arrival_s is not None and stamp > arrival_s + self.future_tolerance_s:
            return self._reject(f"stamp {stamp:.3f} s is {stamp - arrival_s:.3f} s after the frame arrived "
                                f"({arrival_s:.3f} s; tolerance {self.future_tolerance_s} s)")
        if stamp <= self._last_raw_s:
            return self._reject(f"stamp {stamp:.3f} s is not after the previous frame's {self._last_raw_s:.3f} s")
        self._last_raw_s = stamp
        if arrival_s is not None and stamp > arrival_s:
            self.clamped += 1
            return StampVerdict(float(arrival_s))
        return StampVerdict(stamp)

    def _reject(self, why: str) -> StampVerdict:
        self.rejected += 1
        return StampVerdict(None, why)


__all__ = ["FUTURE_TOLERANCE_S", "StampCheck", "StampVerdict"]
