"""TickGate: the flight loop's background threads do their Python work between ticks, not inside them.

CPython runs one thread's bytecode at a time. A tick hands the GIL away at every socket call, ctypes MPC
solve and ONNX Runtime run. A background thread that picks it up then keeps it until the switch interval
forces it off (flight/realtime.py GIL_SWITCH_S), or longer inside a C call that does not release it (json.dumps of a
record, a numpy op on a whole depth frame). Measured in a lockstep flight (world 7000): with the
flight log's writer thread working during ticks, the avoid-phase tick p99 was 10.1 ms and the MPC solve's
p99 5.4 ms; with the same records written in the loop's own thread, 8.1 and 1.7 ms.

So the loop closes the gate while it ticks and opens it between ticks, saying when it will close it next
(most of each period is slack). The log writer waits for an open gate before each record; the depth
worker, whose frame takes a few milliseconds, also waits before each stage of a frame (re-level,
preprocess, encode) for enough slack left before the next tick (else for the next opening). A waiter
gives up after max_wait_s and works anyway: a loop that overruns back to back slows logging and depth
preparation, it never stops them. A gate nobody closes (the writer outside a flight loop, tests) never waits.
"""

from __future__ import annotations

import math
import threading
import time

# A waiter works anyway after this long: one 50 Hz period, a tick that long has overrun already.
MAX_WAIT_S = 0.02


class TickGate:
    """Closed while the loop ticks, open between (`close()` / `open(next_close_s)`); `wait()` from other threads.

    Times are time.monotonic() seconds (next_close_s = inf: the loop does not know, e.g. on a virtual clock)."""

    def __init__(self, max_wait_s: float = MAX_WAIT_S) -> None:
        self.max_wait_s = float(max_wait_s)
        self._cond = threading.Condition()
        self._open = True
        self._openings = 0
        self._next_close_s = math.inf
        self.waits_given_up = 0

    def close(self) -> None:
        with self._cond:
            self._open = False

    def open(self, next_close_s: float = math.inf) -> None:
        with self._cond:
            self._open = True
            self._openings += 1
            self._next_close_s = float(next_close_s)
            self._cond.notify_all()

    @property
    def is_open(self) -> bool:
        return self._open

    def wait(self, need_s: float = 0.0) -> bool:
        """Block until the gate is open with at least need_s left before the loop's next tick (if this opening
        has less, until the next one), at most max_wait_s. True when it got that slack, False when it gave up."""
        with self._cond:
            deadline = time.monotonic() + self.max_wait_s
            too_short = -1           # an opening already found too short: wait for a later one
            while True:
                now = time.monotonic()
                if self._open and self._openings != too_short:
                    if need_s <= 0.0 or self._next_close_s - now >= need_s:
                        return True
                    too_short = self._openings
                left = deadline - now
                if left <= 0.0:
                    self.waits_given_up += 1
                    return False
                self._cond.wait(left)
