"""Keeping the tick on time: the interpreter's GIL switch interval, the loop thread's priority, the garbage
collector, the tick gate, and the wait between ticks.

What is not control stays out of the tick (tick p99 <= 5 ms): the depth worker and the log writer do their
work between ticks, waiting on the loop's `tick_gate.TickGate` (closed while a tick runs) so their Python does
not take the GIL from a tick. `RealtimeSection` shortens the GIL switch interval (GIL_SWITCH_S) so that a thread
caught mid-record hands it back within a fraction of a millisecond, raises the loop thread's priority (real time
only), freezes what start-up built out of the collector's reach and lets `collect_garbage` run the collector
between ticks instead of inside them. `IdleWait` sleeps to the next tick while taking telemetry in as it arrives.
"""

from __future__ import annotations

import gc
import logging
import math
import select
import sys
from collections.abc import Callable

from mavrl_deploy.thread_priority import prioritize_this_thread, restore_this_thread_slice, this_thread_slice_ns
from mavrl_deploy.tick_gate import TickGate

log = logging.getLogger(__name__)

# GIL switch interval while the loop runs (CPython's default is 5 ms): a background thread (depth worker, log
# writer) running Python code then yields the GIL to the loop's thread within this long, not within 5 ms.
GIL_SWITCH_S = 0.0005
# Between ticks: telemetry is taken in until this long before the next tick, this many messages at a time
# (a burst of PX4's is ~5; a flood is cut into slices with the clock checked between).
IDLE_MARGIN_S = 0.0005
IDLE_POLL_MESSAGES = 16
# The policy's graphs are warmed this long before a tick that steps them (Policy.prime): late enough that
# the depth worker's next stage cannot evict them again, early enough to end before the tick.
PRIME_LEAD_S = 0.0015


def collect_garbage() -> None:
    """CPython's automatic collection, run here (after a tick, before the loop sleeps) instead of at whatever
    allocation crosses a threshold, which could be inside a tick: a young-generation pass measured 0.1-4 ms
    (p50, gen 0 / gen 1) in a lockstep flight on this machine. Same thresholds and generations as automatic."""
    t0, t1, t2 = gc.get_threshold()
    c0, c1, c2 = gc.get_count()
    if t0 and c0 >= t0:
        gc.collect(2 if t2 and c2 >= t2 else (1 if t1 and c1 >= t1 else 0))


class RealtimeSection:
    """`with RealtimeSection(real_time):` around the loop; everything is restored on the way out."""

    def __init__(self, real_time: bool) -> None:
        self.real_time = real_time

    def __enter__(self) -> RealtimeSection:
        self._switch = sys.getswitchinterval()
        sys.setswitchinterval(min(self._switch, GIL_SWITCH_S))
        self._slice_ns = this_thread_slice_ns()
        if self.real_time:          # wake on time behind the depth worker, the log writer, a dry run's sim
            log.info("flight: loop thread scheduling: %s", prioritize_this_thread())
        self._gc_was_enabled = gc.isenabled()
        gc.freeze()          # what start-up built (models, MPC, imports) is never garbage: keep collections off it
        gc.disable()         # and collect in the slack between ticks instead of inside one (collect_garbage)
        return self

    def __exit__(self, *exc) -> None:
        sys.setswitchinterval(self._switch)
        if self._slice_ns is not None:
            restore_this_thread_slice(self._slice_ns)
        if self._gc_was_enabled:
            gc.enable()
        gc.unfreeze()


class IdleWait:
    """Sleep to the next tick, taking telemetry in as it arrives (real time, a link with a descriptor).

    The autopilot's messages come in bursts between ticks; decoding one and updating the estimator costs
    ~0.3-0.7 ms, which a tick that polls for them pays before it can compute its command. Here they are
    decoded while the loop would sleep, so the tick starts from a current estimate and its own poll (kept:
    it takes what arrived in the last IDLE_MARGIN_S) is nearly empty. Never past the deadline: a burst is
    taken IDLE_POLL_MESSAGES at a time with the time checked between. Before a tick that steps the policy its
    graphs run once, PRIME_LEAD_S ahead, to warm the caches. A virtual clock just jumps to the deadline."""

    def __init__(self, clock, real_time: bool, link_fd: int | None, take_in: Callable[[int], None],
                 prime: Callable[[], None]) -> None:
        """take_in(max_messages): poll the link and ingest what came; prime(): warm the policy's graphs."""
        self.clock = clock
        self.real_time = real_time
        self.fd = link_fd
        self.take_in = take_in
        self.prime = prime

    def until(self, deadline: float, policy_due: bool) -> None:
        if not self.real_time:
            self.clock.sleep_until(deadline)
            return
        fd = self.fd
        prime_at = deadline - PRIME_LEAD_S if policy_due else math.inf
        while True:
            now = self.clock.now()
            if now >= prime_at:
                prime_at = math.inf
                self.prime()
                continue
            left = min(deadline - IDLE_MARGIN_S, prime_at) - now
            if left <= 0.0:
                break
            if fd is None:
                self.clock.sleep_until(now + left)
                continue
            try:
                ready, _, _ = select.select([fd], [], [], left)
            except (OSError, ValueError):   # the link closed under us: sleep, the tick's poll reports it
                fd = None
                continue
            if ready:
                self.take_in(IDLE_POLL_MESSAGES)
        self.clock.sleep_until(deadline)


__all__ = ["GIL_SWITCH_S", "IdleWait", "RealtimeSection", "TickGate", "collect_garbage"]
