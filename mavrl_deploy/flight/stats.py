"""What the loop did: running counters (`LoopCounters`), their frozen snapshot (`LoopStats`), the trajectory it
flew (`TrajectoryRecorder`), and how a flight ended (`FlightResult`). Tick times in ms (the whole tick: poll +
policy + MPC + send + log calls)."""

from __future__ import annotations

import collections
import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from mavrl_deploy.records import EventCode, Phase, SupervisorEvent, Telemetry

# Per-tick samples kept for the percentiles (a bounded memory over long flights and soak runs).
MAX_SAMPLES = 200_000
# Trajectory samples kept for the summary and the plot.
TRAJECTORY_PERIOD_S = 0.05


def _samples() -> collections.deque:
    return collections.deque(maxlen=MAX_SAMPLES)


def percentile(values, q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else math.nan


@dataclass(frozen=True)
class LoopStats:
    """A snapshot of the loop's figures (LoopCounters.snapshot())."""

    ticks: int
    overruns: int
    overrun_ms_max: float
    overrun_ms_total: float
    tick_errors: int
    tick_ms_p50: float
    tick_ms_p99: float
    avoid_tick_ms_p50: float          # avoid phase
    avoid_tick_ms_p99: float
    avoid_tick_cpu_ms_p50: float      # the tick's own CPU time (thread_time)
    avoid_tick_cpu_ms_p99: float
    policy_ms_p50: float
    policy_ms_p99: float
    mpc_ms_p50: float
    mpc_ms_p99: float
    ingests: int                      # telemetry bursts taken in between ticks
    ingest_ms_p50: float
    ingest_ms_p99: float
    primes: int                       # policy cache warm-ups before a policy tick
    policy_steps: int
    policy_failures: int
    mpc_fallbacks: int
    rate_setpoints: int
    position_setpoints: int
    depth_frames: int
    watchdogs: int
    starvations: int                  # times the loop degraded to position control for starvation
    starved_ticks: int                # avoid-phase ticks flown on position setpoints because of it
    log_dropped: int                  # log records the writer refused (queue full, closed, or stopped)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclass
class LoopCounters:
    """The loop's running figures (one thread writes them: the loop's)."""

    ticks: int = 0
    overruns: int = 0
    overrun_ms_max: float = 0.0
    overrun_ms_total: float = 0.0
    tick_errors: int = 0
    tick_ms: collections.deque = field(default_factory=_samples)
    avoid_tick_ms: collections.deque = field(default_factory=_samples)       # avoid phase
    policy_ms: collections.deque = field(default_factory=_samples)
    mpc_ms: collections.deque = field(default_factory=_samples)
    # the tick's own CPU time (thread_time): wall minus this is time the OS gave to other threads and processes
    avoid_tick_cpu_ms: collections.deque = field(default_factory=_samples)
    # the proximity guard's share of each avoid tick (its frame and its check), paired with avoid_tick_ms
    avoid_guard_ms: collections.deque = field(default_factory=_samples)
    # telemetry taken in between ticks (realtime.IdleWait), per burst
    ingest_ms: collections.deque = field(default_factory=_samples)
    primes: int = 0
    policy_steps: int = 0
    policy_failures: int = 0
    mpc_fallbacks: int = 0
    rate_setpoints: int = 0
    position_setpoints: int = 0
    depth_frames: int = 0
    watchdogs: int = 0
    starvations: int = 0
    starved_ticks: int = 0
    log_dropped: int = 0

    def overrun(self, late_s: float) -> None:
        self.overruns += 1
        self.overrun_ms_max = max(self.overrun_ms_max, late_s * 1e3)
        self.overrun_ms_total += late_s * 1e3

    def snapshot(self) -> LoopStats:
        p = percentile
        return LoopStats(
            ticks=self.ticks, overruns=self.overruns, overrun_ms_max=self.overrun_ms_max,
            overrun_ms_total=self.overrun_ms_total, tick_errors=self.tick_errors,
            tick_ms_p50=p(self.tick_ms, 50), tick_ms_p99=p(self.tick_ms, 99),
            avoid_tick_ms_p50=p(self.avoid_tick_ms, 50), avoid_tick_ms_p99=p(self.avoid_tick_ms, 99),
            avoid_tick_cpu_ms_p50=p(self.avoid_tick_cpu_ms, 50), avoid_tick_cpu_ms_p99=p(self.avoid_tick_cpu_ms, 99),
            policy_ms_p50=p(self.policy_ms, 50), policy_ms_p99=p(self.policy_ms, 99),
            mpc_ms_p50=p(self.mpc_ms, 50), mpc_ms_p99=p(self.mpc_ms, 99),
            ingests=len(self.ingest_ms), ingest_ms_p50=p(self.ingest_ms, 50), ingest_ms_p99=p(self.ingest_ms, 99),
            primes=self.primes, policy_steps=self.policy_steps, policy_failures=self.policy_failures,
            mpc_fallbacks=self.mpc_fallbacks, rate_setpoints=self.rate_setpoints,
            position_setpoints=self.position_setpoints, depth_frames=self.depth_frames, watchdogs=self.watchdogs,
            starvations=self.starvations, starved_ticks=self.starved_ticks, log_dropped=self.log_dropped)


class TrajectoryRecorder:
    """The autopilot's position and velocity every TRAJECTORY_PERIOD_S, from the telemetry snapshots."""

    def __init__(self) -> None:
        self._last_pos_t = math.nan
        self._last_t = -math.inf
        self.t_s: list[float] = []
        self.pos_enu_m: list[np.ndarray] = []
        self.vel_enu_m_s: list[np.ndarray] = []

    def add(self, tm: Telemetry) -> None:
        if tm.pos_valid and tm.pos_t_s != self._last_pos_t:
            self._last_pos_t = tm.pos_t_s
            if tm.pos_t_s - self._last_t >= TRAJECTORY_PERIOD_S:
                self._last_t = tm.pos_t_s
                self.t_s.append(tm.pos_t_s)
                self.pos_enu_m.append(np.array(tm.pos_enu_m, dtype=float))
                self.vel_enu_m_s.append(np.array(tm.vel_enu_m_s, dtype=float))


@dataclass(frozen=True)
class FlightResult:
    """How a flight ended: the final phase, every supervisor event, the loop's figures and the trajectory."""

    phase: Phase
    events: tuple[SupervisorEvent, ...]
    stats: LoopStats
    trajectory_t_s: np.ndarray        # (n,)
    trajectory_pos_enu_m: np.ndarray  # (n, 3)
    trajectory_vel_enu_m_s: np.ndarray  # (n, 3)
    phases_visited: tuple[str, ...]

    @staticmethod
    def of(phase: Phase, events, stats: LoopStats, trajectory: TrajectoryRecorder, phases_visited) -> FlightResult:
        n = len(trajectory.t_s)
        return FlightResult(phase, tuple(events), stats, np.array(trajectory.t_s, dtype=float),
                            np.array(trajectory.pos_enu_m, dtype=float).reshape(n, 3),
                            np.array(trajectory.vel_enu_m_s, dtype=float).reshape(n, 3), tuple(phases_visited))

    def event_codes(self) -> list[EventCode]:
        return [e.code for e in self.events]
