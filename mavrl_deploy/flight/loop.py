"""The real-time flight loop: `mavrl fly`, both dry runs and the benchmarks run this, only the ports differ.

One `tick()` is one control step (docs/architecture.md): poll the link -> feed the estimator -> take the newest depth
frame -> supervisor step on what the guards measured -> execute its directive (actuate.py) -> log. `run()`
ticks on the clock at flight.setpoint_rate_hz with deadline accounting (a tick that ends after the next
deadline is an overrun, counted with its size; the schedule then restarts from now instead of bursting to catch
up), feeds the starvation monitor, sends systemd READY / WATCHDOG / STATUS from inside the tick, turns
`request_abort()` (SIGTERM) into a supervisor abort (land when flying), and releases the link, the camera and the
log in `finally`. Build it with `stack.build_stack`.

With `[flight] start = "pilot"` (docs/hardware.md) the same tick also runs the pilot's engage model (engage.py): in
STANDBY it streams stand-by setpoints only while the monitor allows, the pilot's switch to the companion mode in the
air engages, and every end of a flight is STANDBY again. It reads the goals from the autopilot's mission (again
whenever MISSION_CURRENT says the mission changed, in stand-by), takes MAV_CMD_DO_REPOSITION addressed to us while
engaged (`_take_commands`), and tells the operator every event by STATUSTEXT (PX4 forwards it to the ground
station); the systemd status line shows the newest one.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from mavrl_deploy.config import DroneConfig
from mavrl_deploy.engage import EngageMonitor, EngageState
from mavrl_deploy.estimator import Estimator, EstimatorNotReady
from mavrl_deploy.flight.actuate import Actuator
from mavrl_deploy.flight.guards import DepthGuard, ProximityWatch, StarvationMonitor
from mavrl_deploy.flight.pilot import Pilot
from mavrl_deploy.flight.ports import Clock, FlightLog, Link, Policy
from mavrl_deploy.flight.realtime import IdleWait, RealtimeSection, TickGate, collect_garbage
from mavrl_deploy.flight.service import ServiceHeartbeat
from mavrl_deploy.flight.stats import FlightResult, LoopCounters, TrajectoryRecorder
from mavrl_deploy.mavlink.mission import MissionError, goal_from_reposition, waypoints_from_items
from mavrl_deploy.mavlink.wire import mavlink
from mavrl_deploy.records import EventCode, Phase, StateEstimate, Telemetry
from mavrl_deploy.safety import Supervisor
from mavrl_deploy.sensors.worker import AttitudeHistory, DepthWorker
from mavrl_deploy.supervisor_io import (
    COMMANDING,
    TERMINAL,
    TICK_FAIL_BRAKE,
    TICK_FAIL_LAND_S,
    SupervisorInputs,
    SupervisorOutput,
)

log = logging.getLogger(__name__)

# Behind the schedule by more than this many periods: restart it from now (a stall, not jitter).
RESYNC_PERIODS = 1.0
# Ticks that raise (a bug, or a part that keeps failing) in a spell (failures under TICK_FAIL_GAP_S apart: a policy
# that fails every step fails one tick in ten): from TICK_FAIL_BRAKE failures on the supervisor brakes
# (`tick_failed`) and the failed ticks brake on the autopilot's position control themselves; a spell of
# TICK_FAIL_LAND_S lands (the supervisor, or, every tick failing, the autopilot's land mode, retried this often);
# every tick failing, the loop stops once that is accepted, or after TICK_FAIL_EXIT_S.
TICK_FAIL_GAP_S = 0.5
TICK_FAIL_LAND_RETRY_S = 1.0
TICK_FAIL_EXIT_S = 10.0
LINK_STATS_PERIOD_S = 1.0
# Position and attitude stream rate asked of the autopilot: the estimator needs several samples per
# policy step, and PX4's onboard link default for LOCAL_POSITION_NED is 30 Hz.
TELEMETRY_STREAM_HZ = 50.0
_LOG_ERROR = 4      # the log writer's foxglove.Log level of a failed tick
# An event's severity -> the STATUSTEXT severity the operator sees it with.
_TEXT_SEVERITY = {0: mavlink.MAV_SEVERITY_INFO, 1: mavlink.MAV_SEVERITY_NOTICE, 2: mavlink.MAV_SEVERITY_WARNING,
                  3: mavlink.MAV_SEVERITY_ERROR}
# The phases in which the pilot has given us the vehicle (a DO_REPOSITION is taken only then).
_ENGAGED_PHASES = frozenset({Phase.AVOID, Phase.GOAL_REACHED, Phase.HOVER, Phase.BRAKE})


@dataclass(frozen=True)
class LoopParts:
    """Everything a FlightLoop runs on, wired by stack.build_stack."""

    cfg: DroneConfig
    link: Link
    depth: DepthWorker
    policy: Policy
    log: FlightLog
    clock: Clock
    real_time: bool
    goal_enu_m: np.ndarray
    supervisor: Supervisor
    estimator: Estimator
    counters: LoopCounters
    gate: TickGate
    depth_guard: DepthGuard
    pilot: Pilot
    actuator: Actuator
    starvation: StarvationMonitor
    heartbeat: ServiceHeartbeat
    attitudes: AttitudeHistory | None
    proximity: ProximityWatch


class FlightLoop:
    """The flight loop (see the module docstring). One thread calls tick()/run(); request_abort() from any."""

    def __init__(self, parts: LoopParts) -> None:
        p = parts
        self.cfg, self.link, self.log, self.clock = p.cfg, p.link, p.log, p.clock
        self.policy, self.supervisor, self.estimator = p.policy, p.supervisor, p.estimator
        self.goal_enu_m = p.goal_enu_m
        self.stats = p.counters
        self.gate = p.gate
        self.starvation = p.starvation
        self.period_s = 1.0 / p.cfg.flight.setpoint_rate_hz
        self._real_time = p.real_time
        self._depth, self._depth_guard, self._attitudes = p.depth, p.depth_guard, p.attitudes
        self._proximity = p.proximity
        self._pilot, self._actuator, self._heartbeat = p.pilot, p.actuator, p.heartbeat
        self._idle = IdleWait(p.clock, p.real_time, p.link.fileno() if p.real_time else None, self._take_in, self._prime)
        self._trajectory = TrajectoryRecorder()
        self._next_tick_s = math.inf        # when run() starts the next tick (monotonic s; inf: unknown)
        self._frame = None
        self._abort_reason: str | None = None
        self._streams_requested = False
        self._phase = self.supervisor.phase
        self._phases_visited = [self._phase.value]
        self._last_link_stats = -math.inf
        self._consecutive_errors = 0
        self._guard_s = 0.0                            # the proximity guard's time in this tick
        self._fail_spell: tuple[float, float, int, str] | None = None   # failed ticks: (first, last, count, why)
        self._fail_land_cmd = None                     # the land-mode command sent for failing ticks
        self._fail_land_t = -math.inf
        self._closed = False
        self._log_failure_reported = False
        self._pilot_start = p.cfg.flight.start == "pilot"
        self._engage = EngageMonitor("the companion mode")
        self._mission_seen: tuple[int, int] | None | bool = False     # MISSION_CURRENT at the last read (False: none)
        self._operator_line = ""

    def request_abort(self, reason: str = "abort requested") -> None:
        """Land if flying, give up if on the ground; safe to call from a signal handler."""
        self._abort_reason = reason

    @property
    def phase(self) -> Phase:
        return self.supervisor.phase

    # -- the tick ---------------------------------------------------------------------------------

    def tick(self) -> SupervisorOutput:
        """One control step; never raises for bad input (a failsafe instead)."""
        if self._depth.threaded:
            self._depth.start()
        else:
            self._depth.sync()
        self.gate.close()
        try:
            return self._timed_tick()
        finally:
            self.gate.open(self._next_tick_s)

    def _timed_tick(self) -> SupervisorOutput:
        t0, c0, now = time.perf_counter(), time.thread_time(), self.clock.now()
        self._ingest(self.link.poll())
        frame_shift = self._take_frame_shift()
        tm = self.link.telemetry
        if tm is not None and not self._streams_requested:
            self.link.request_telemetry_streams(TELEMETRY_STREAM_HZ)
            self._streams_requested = True
        self._guard_s = 0.0
        self._take_depth(tm)
        est = self._estimate(now)
        proximity = self._check_proximity(now, est)
        failing = self._failing(now)
        if self._abort_reason is not None:
            self.supervisor.request_abort(self._abort_reason)
        engaged = self._engage_step(now, tm) if self._pilot_start else False
        out = self.supervisor.step(SupervisorInputs(
            now_s=now, telemetry=tm, depth_t_s=self._depth_stamp(), policy_ok=self._pilot.policy_ok,
            mpc_ok=self._pilot.mpc_ok, command_error=self._actuator.pop_command_error(),
            depth_problem=self._depth_guard.problem, frame_shift_enu_m=frame_shift,
            mpc_fail_streak=self._pilot.mpc_streak.ticks, mpc_fail_reason=self._pilot.mpc_streak.last_reason,
            estimate_ok=est is not None, starved_since_s=self.starvation.starved_since_s, engaged=engaged,
            proximity=proximity, tick_failing=failing))
        self._report(out.events)
        if out.phase != self._phase:
            self._enter_phase(out.phase, now)
        if out.phase == Phase.AVOID and self._proximity.new_cap_spell(now):
            self._note(now, EventCode.PROXIMITY, self._proximity.cap_note())
        if self._pilot_start:
            if out.phase == Phase.STANDBY and self._engage.state is EngageState.ENGAGED:
                self._engage.silence("the flight ended without the pilot")   # e.g. telemetry lost: wait for a switch
            self._actuator.standby_ok = self._engage.state is EngageState.STANDBY
            self.goal_enu_m = self.supervisor.goal_enu_m
        self._actuator.execute(out.directive, now, tm, est, self.goal_enu_m)
        self._check_log(now)
        self._account(now, t0, c0, out.phase)
        return out

    # -- start = "pilot" ---------------------------------------------------------------------------

    def _engage_step(self, now: float, tm: Telemetry | None) -> bool:
        """The engage monitor, the ground station's commands and the mission; True when the pilot engaged us now."""
        if self.phase == Phase.PREFLIGHT:
            return False                # nothing streams before the preflight passed: no engage can happen
        step = self._engage.step(tm)
        self._take_commands(tm)
        if self.phase == Phase.STANDBY and tm is not None:
            self._read_mission_if_new(now)
        return step.event == "engaged" and self.phase == Phase.STANDBY

    def _read_mission_if_new(self, now: float) -> None:
        """In stand-by: (re)read the autopilot's mission when MISSION_CURRENT says it changed (or once, if the
        autopilot never sends MISSION_CURRENT); its waypoints become the goals."""
        current = self.link.mission_current
        home = self.link.home_global
        if home is None or self._mission_seen == current or (current is None and self._mission_seen is None):
            return
        self._mission_seen = current
        if current is not None and current[1] in (0, 0xFFFF):
            return                      # no mission on the autopilot: --goal (if given) stays the goal
        try:
            items = self.link.read_mission(on_wait=lambda: self._actuator.send_standby(self.clock.now(),
                                                                                       self.link.telemetry))
            plan = waypoints_from_items(items, home)
        except MissionError as exc:
            self._tell(now, mavlink.MAV_SEVERITY_WARNING, f"mission not flown: {exc}")
            return
        goals = [w.pos_enu_m for w in plan.waypoints]
        problems = [(w.seq, p) for w in plan.waypoints if (p := self.supervisor.goal_problem(w.pos_enu_m))]
        if problems:
            seq, why = problems[0]
            self._tell(now, mavlink.MAV_SEVERITY_WARNING, f"mission not flown: item {seq}: {why}")
            return
        if goals:
            self._report(self.supervisor.set_goals(goals, f"mission of {len(goals)} waypoint(s) read from the autopilot"))

    def _take_commands(self, tm: Telemetry | None) -> None:
        """Commands addressed to us (a ground station's DO_REPOSITION forwarded by the autopilot): answered each."""
        for msg in self.link.take_commands():
            if msg.command != mavlink.MAV_CMD_DO_REPOSITION:
                self.link.ack_command(msg, mavlink.MAV_RESULT_UNSUPPORTED)
                continue
            now = self.clock.now()
            if self.phase not in _ENGAGED_PHASES or tm is None:
                self.link.ack_command(msg, mavlink.MAV_RESULT_TEMPORARILY_REJECTED)
                self._tell(now, mavlink.MAV_SEVERITY_NOTICE, "go-to refused: not engaged (switch to the companion "
                           "mode first)")
                continue
            home = self.link.home_global
            try:
                if home is None:
                    raise MissionError("DO_REPOSITION: no HOME_POSITION from the autopilot yet")
                goal = goal_from_reposition(msg, home, tm.pos_enu_m)
                problem = self.supervisor.goal_problem(goal)
                if problem is not None:
                    raise MissionError(f"DO_REPOSITION: {problem}")
            except MissionError as exc:
                self.link.ack_command(msg, mavlink.MAV_RESULT_DENIED)
                self._tell(now, mavlink.MAV_SEVERITY_WARNING, f"go-to refused: {exc}")
                continue
            self.link.ack_command(msg, mavlink.MAV_RESULT_ACCEPTED)
            self._report(self.supervisor.set_goals([goal], f"go-to from system {msg.get_srcSystem()}"))

    def _report(self, events) -> None:
        """Events into the log and the journal; with start = "pilot" to the operator too (STATUSTEXT)."""
        for ev in events:
            self.log.log_event(ev)
            log.log(ev.code.severity.log_level, "%s", ev)
            if self._pilot_start:
                self._tell(ev.t_s, _TEXT_SEVERITY.get(int(ev.code.severity), mavlink.MAV_SEVERITY_INFO),
                           f"{ev.code}: {ev.reason}")

    def _tell(self, now: float, severity: int, text: str) -> None:
        self._operator_line = f"mavrl: {text}"
        self.link.send_statustext(severity, self._operator_line)
        self._heartbeat.phase_changed(now, self._status_text())

    def _ingest(self, snapshots: list[Telemetry]) -> None:
        """Telemetry snapshots into the estimator, the log, the attitude history and the trajectory."""
        for tm in snapshots:
            self.estimator.update(tm)
            self.log.log_telemetry(tm)
            if self._attitudes is not None:
                self._attitudes.add(tm.att_t_s, tm.q_enu_flu)
            self._trajectory.add(tm)

    def _take_frame_shift(self) -> np.ndarray | None:
        """An EKF reset moved the autopilot's local frame: the goal and the held points move with it (safety.py)."""
        shift = self.estimator.pop_reset_jump()
        if shift is not None:
            self.goal_enu_m = self.goal_enu_m + shift
            self._actuator.land.shift(shift)
        return shift

    def _take_depth(self, tm: Telemetry | None) -> None:
        frame = self._depth.latest()
        if frame is not None and frame is not self._frame:
            self._frame = frame
            self.stats.depth_frames += 1
            self.log.log_depth(frame)
            self._depth_guard.on_frame(frame, self.phase, tm)
            if self.phase in (Phase.AVOID, Phase.BRAKE) and self._depth_guard.problem is None:
                g0 = time.perf_counter()
                origin = self.supervisor.origin_enu_m
                self._proximity.on_frame(frame, self._estimate_at(frame.stamp_s),
                                         0.0 if origin is None else float(origin[2]))
                self._guard_s += time.perf_counter() - g0

    def _check_proximity(self, now: float, est: StateEstimate | None) -> str | None:
        """The proximity guard's verdict for this tick (avoid: along the commanded velocity; braking: along the
        velocity); its reason to brake, for the supervisor."""
        if self.phase not in (Phase.AVOID, Phase.BRAKE):
            return None
        g0 = time.perf_counter()
        verdict = self._proximity.check(now, est, self._pilot.action if self.phase == Phase.AVOID else None)
        self._guard_s += time.perf_counter() - g0
        return None if verdict is None else verdict.brake

    def _estimate_at(self, t_s: float) -> StateEstimate | None:
        try:
            return self.estimator.state_at(t_s, covariance=False)
        except EstimatorNotReady:
            return None

    def _depth_stamp(self) -> float | None:
        """Exposure time of the newest depth the policy can fly on (preprocessed by the worker): a camera that
        stops, or a worker that falls behind (starved of CPU, waiting for the attitude), is stale depth alike."""
        prepared = self._depth.prepared()
        if prepared is None:
            return None
        f = prepared.frame      # aged by its arrival as well: a stamp can claim a freshness the arrival refutes
        return min(f.stamp_s, f.arrival_s) if math.isfinite(f.arrival_s) else f.stamp_s

    def _estimate(self, now: float) -> StateEstimate | None:
        try:
            return self.estimator.state_at(now, covariance=False)
        except EstimatorNotReady:
            return None

    def _enter_phase(self, phase: Phase, now: float) -> None:
        prev, self._phase = self._phase, phase
        self._phases_visited.append(phase.value)
        self._actuator.enter_phase(phase, now)
        self._heartbeat.phase_changed(now, self._status_text())
        log.info("flight: %s -> %s", prev.value, phase.value)

    def _check_log(self, now: float) -> None:
        if not self._log_failure_reported and self.log.failure is not None:
            self._log_failure_reported = True
            self._note(now, EventCode.LOG_STOPPED, f"flight log stopped: {self.log.failure}; the flight goes on without it")

    def _account(self, now: float, t0: float, c0: float, phase: Phase) -> None:
        tick_ms = (time.perf_counter() - t0) * 1e3
        cpu_ms = (time.thread_time() - c0) * 1e3
        self.stats.ticks += 1
        self.stats.tick_ms.append(tick_ms)
        if phase == Phase.AVOID:
            self.stats.avoid_tick_ms.append(tick_ms)
            self.stats.avoid_tick_cpu_ms.append(cpu_ms)
            self.stats.avoid_guard_ms.append(self._guard_s * 1e3)
        self.log.log_loop_timing(now, tick_ms, overruns=self.stats.overruns, cpu_ms=cpu_ms)
        if now - self._last_link_stats >= LINK_STATS_PERIOD_S:
            self._last_link_stats = now
            self.log.log_link_stats(now, self.link.stats.as_dict())
        self.stats.watchdogs += self._heartbeat.tick(now, self._status_text)

    def _note(self, now: float, code: EventCode, reason: str) -> None:
        """A loop event in the supervisor's journal (a note: same phase before and after), the log and the journal."""
        ev = self.supervisor.note(now, code, reason)
        self.log.log_event(ev)
        log.log(code.severity.log_level, "%s", ev)

    def _status_text(self) -> str:
        tm = self.link.telemetry
        where = "" if tm is None else f", alt {tm.pos_enu_m[2]:.1f} m, mode {tm.mode.name}"
        d = "" if tm is None else f", goal {float(np.linalg.norm(self.goal_enu_m[:2] - tm.pos_enu_m[:2])):.1f} m"
        line = f"; {self._operator_line}" if self._operator_line else ""
        return (f"{self.phase.value}{where}{d}; ticks {self.stats.ticks}, overruns {self.stats.overruns}, "
                f"MPC fallbacks {self.stats.mpc_fallbacks}{line}")

    # -- between ticks ----------------------------------------------------------------------------

    def _take_in(self, max_messages: int) -> None:
        t0 = time.perf_counter()
        self._ingest(self.link.poll(max_messages=max_messages))
        self.stats.ingest_ms.append((time.perf_counter() - t0) * 1e3)

    def _prime(self) -> None:
        try:
            self.stats.primes += int(self.policy.prime())
        except Exception as exc:  # a cache warm-up must never cost a tick: the step itself reports errors
            log.debug("flight: policy prime failed: %s", exc)

    def _on_starvation(self, change: str, now: float) -> None:
        if change == "starved":
            self.stats.starvations += 1
            self._actuator.new_starvation()
            self._note(now, EventCode.LOOP_STARVED, f"{self.starvation.reason}; holding on the autopilot's position control")
        else:
            self._note(now, EventCode.LOOP_RECOVERED, f"{self.starvation.reason}; the policy flies again")
            if self.phase == Phase.AVOID:      # the memory and the warm start are stale: start over as a new episode
                self._pilot.restart(now)

    # -- run --------------------------------------------------------------------------------------

    def run(self, max_duration_s: float | None = None) -> FlightResult:
        """Tick at the setpoint rate until a terminal phase (DONE, RELEASED, ABORTED); always closes."""
        t_start = self.clock.now()
        deadline = t_start
        try:
            with RealtimeSection(self._real_time):
                while True:
                    if self._real_time:     # the gate tells the threads waiting on it how much slack is left
                        self._next_tick_s = deadline + self.period_s
                    out = self._guarded_tick()
                    if out is False or (out is not None and out.phase in TERMINAL):
                        break
                    now = self.clock.now()
                    if max_duration_s is not None and now - t_start > max_duration_s and self._abort_reason is None:
                        self.request_abort(f"flight exceeded {max_duration_s:.0f} s")
                    deadline += self.period_s
                    late = now - deadline
                    if late > 0.0:
                        self.stats.overrun(late)
                        if late > RESYNC_PERIODS * self.period_s:
                            deadline = now
                    if self._phase in COMMANDING or self.starvation.starved:   # on the ground a slow tick harms nothing
                        change = self.starvation.record(now, late)
                        if change is not None:
                            self._on_starvation(change, now)
                    collect_garbage()
                    self._idle.until(deadline, self._policy_due(deadline))
        finally:
            self.close()
        return self.result()

    def _guarded_tick(self) -> SupervisorOutput | None | bool:
        """tick(), surviving a bug in it: None after a failed tick, False once failing ticks have handed the
        vehicle to the autopilot's land mode (or gave up): see _tick_failed."""
        try:
            out = self.tick()
        except Exception as exc:  # a bug in the loop: keep the schedule, count it, escalate
            self.stats.tick_errors += 1
            self._consecutive_errors += 1
            log.exception("flight: tick failed")
            now = self.clock.now()
            self.log.log_text(now, f"tick failed: {type(exc).__name__}: {exc}", level=_LOG_ERROR)
            return self._tick_failed(now, exc)
        self._consecutive_errors = 0
        return out

    def _failing(self, now: float) -> str | None:
        """The supervisor's input: why the loop's ticks are failing (TICK_FAIL_BRAKE failures in the current spell,
        failures less than TICK_FAIL_GAP_S apart), else None; a spell long enough asks the supervisor to land."""
        spell = self._fail_spell
        if spell is None or now - spell[1] > TICK_FAIL_GAP_S:
            self._fail_spell = None
            return None
        start, _, count, last = spell
        if count < TICK_FAIL_BRAKE:
            return None
        if now - start >= TICK_FAIL_LAND_S:
            self.supervisor.request_abort(f"ticks failing for {now - start:.1f} s")
        return f"{count} ticks failed in {now - start:.2f} s (last: {last})"

    def _tick_failed(self, now: float, exc: Exception) -> bool | None:
        """One more failed tick in the spell: from TICK_FAIL_BRAKE on, brake on the autopilot's position control;
        after TICK_FAIL_LAND_S, its land mode (the supervisor cannot step: it may be what fails); stop (False) once
        that is accepted with every tick failing, or after TICK_FAIL_EXIT_S of failures in a row. Every call to
        the link is guarded: the link may be what fails."""
        what = f"{type(exc).__name__}: {exc}"
        spell = self._fail_spell
        if spell is None or now - spell[1] > TICK_FAIL_GAP_S:
            spell = (now, now, 0, what)
        start, count = spell[0], spell[2] + 1
        self._fail_spell = (start, now, count, what)
        if self._phase not in COMMANDING and self._phase != Phase.LAND:     # on the ground nothing flies
            return False if self._consecutive_errors * self.period_s >= TICK_FAIL_EXIT_S else None
        if count == TICK_FAIL_BRAKE:
            self._safe_note(now, EventCode.TICK_FAILED, f"{count} ticks failed in {now - start:.2f} s (last: "
                            f"{what}); braking on the autopilot's position control")
        if count >= TICK_FAIL_BRAKE and now - start < TICK_FAIL_LAND_S:
            self._guarded(lambda: self.link.send_position_target(vel_enu_m_s=np.zeros(3)))
            return None
        if now - start < TICK_FAIL_LAND_S or self._consecutive_errors < TICK_FAIL_BRAKE:
            return None          # (ticks in between still run: the supervisor lands, _failing asks it to)
        cmd = self._fail_land_cmd
        if cmd is None or (cmd.done and not cmd.accepted and now - self._fail_land_t >= TICK_FAIL_LAND_RETRY_S):
            if cmd is None:
                self._safe_note(now, EventCode.TICK_FAILED, f"ticks failing for {now - start:.1f} s ({count} "
                                "failed); switching the autopilot to its land mode")
            self._fail_land_t = now
            self._fail_land_cmd = self._guarded(self._send_land_mode) or cmd
        else:
            self._guarded(self.link.poll)        # keeps the heartbeat and the command's retries going
        stuck = self._consecutive_errors * self.period_s
        if (cmd is not None and cmd.accepted and stuck >= TICK_FAIL_LAND_S) or stuck >= TICK_FAIL_EXIT_S:
            log.error("flight: ticks failing for %.1f s; stopped (%s)", now - start,
                      "the autopilot lands" if cmd is not None and cmd.accepted else "the autopilot's failsafe acts")
            return False
        return None

    def _send_land_mode(self):
        from mavrl_deploy.mavlink.wire import mavlink

        dialect = self.link.dialect
        return self.link.send_command(mavlink.MAV_CMD_DO_SET_MODE, dialect.mode_params(dialect.land_mode),
                                      f"MAV_CMD_DO_SET_MODE({dialect.land_mode})")

    @staticmethod
    def _guarded(fn):
        try:
            return fn()
        except Exception as exc:  # the part that fails the tick may fail here too: the next call tries again
            log.warning("flight: failsafe call failed: %s", exc)
            return None

    def _safe_note(self, now: float, code: EventCode, reason: str) -> None:
        self._guarded(lambda: self._note(now, code, reason))

    def _policy_due(self, tick_s: float) -> bool:
        """The tick at tick_s will step the policy (the avoid phase flies it, at its period)."""
        return self._phase == Phase.AVOID and not self.starvation.starved and self._pilot.schedule.due_by(tick_s)

    def result(self) -> FlightResult:
        return FlightResult.of(self.supervisor.phase, self.supervisor.events, self.stats.snapshot(), self._trajectory,
                               self._phases_visited)

    def close(self) -> None:
        """Stop the log (closed, not abandoned), the camera and the link; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._heartbeat.stopping()
        for what, fn in (("depth source", self._depth.close), ("MAVLink link", self.link.close)):
            try:
                fn()
            except Exception as exc:  # release everything even if one part fails
                log.warning("flight: closing the %s failed: %s", what, exc)
        try:
            self.stats.log_dropped = int(self.log.stats().dropped)
            self.log.log_text(self.clock.now(), f"flight ended in {self.supervisor.phase.value}; "
                              + ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                                          for k, v in self.stats.snapshot().as_dict().items()))
            self.log.close()
        except Exception as exc:
            log.warning("flight: closing the log failed: %s", exc)
