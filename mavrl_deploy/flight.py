"""The real-time flight loop: one class that `mavrl fly`, `mavrl dry-run` and the benchmarks run, only the backends differ.

One `FlightLoop.tick()` is one control step (docs/architecture.md):
  poll the MAVLink link -> feed the estimator -> take the newest depth frame -> supervisor step ->
  execute its directive -> log.
Executing a directive (safety.Action):
- ARM: stream neutral rate setpoints (zero rates, zero thrust) for ARM_STREAM_S first, because PX4 refuses
  to arm in OFFBOARD until a setpoint stream exists (docs/px4.md: "after ~1.5 s of SET_ATTITUDE_TARGET
  setpoints, OFFBOARD is accepted"), then DO_SET_MODE(companion mode) and ARM as non-blocking commands,
  streaming on every tick while their COMMAND_ACKs are outstanding. A rejection reaches the supervisor as
  `command_error` (-> ABORTED on the ground); a TEMPORARILY_REJECTED arm is retried a few times.
- TAKEOFF / HOLD / BRAKE: SET_POSITION_TARGET_LOCAL_NED, i.e. the autopilot's own position controller
  (our choice: it is the controller the autopilot's failsafes use too, and it needs no model of ours).
  Take-off ramps the altitude target at flight.takeoff_speed_m_s; BRAKE commands zero horizontal velocity
  and holds the altitude; HOLD a position and yaw.
- POLICY: every policy_period_s (0.1 s, the training sim_dt) a policy step on the newest depth frame and x_t
  (paper Eq. 4) from the estimated state AT THE IMAGE'S EXPOSURE TIME; every tick the MPC turns the latest
  action into body rates + thrust from the state predicted to the command time, sent as SET_ATTITUDE_TARGET:
  by default as an attitude target (`attitude_target.py`: the rates integrated over the autopilot's attitude
  loop time constant, tilt-limited), so that the setpoint the autopilot keeps flying for COM_OF_LOSS_T after
  the link dies is a bounded tilt; `mavlink.setpoint = "rates"` sends the body rates themselves.
  The LSTM memory and the MPC warm start are reset whenever the avoid phase (re)starts, as every training
  episode started with zero memory. While braking from a policy fault the policy keeps being stepped at its
  rate so the supervisor can see it healthy again (or land after brake_timeout_s).
- LAND: DO_SET_MODE(land mode), streaming a hold setpoint until the autopilot reports the land mode, then
  silence (the autopilot lands and disarms; the supervisor sees DONE).
- RELEASE / NONE: send nothing (heartbeat only): the pilot or the autopilot's offboard-loss failsafe has it.

`run()` schedules ticks on the clock at flight.setpoint_rate_hz with deadline accounting (a tick that ends
after the next deadline is an overrun, counted with its size; the schedule then restarts from now instead
of bursting to catch up), sends systemd READY / WATCHDOG / STATUS from inside the loop (so a stalled loop
stops feeding the watchdog and systemd restarts it), turns `request_abort()` (SIGTERM) into a supervisor
abort (land when flying), and releases the link, the camera and the log in `finally`. Tick time (policy +
MPC + send, the whole tick) is measured with perf_counter and logged on /loop_timing.

What is not control stays out of the tick (target: tick p99 <= 5 ms): depth frames are preprocessed by a
`sensors.worker.DepthWorker` thread as they arrive, re-levelled first when policy.gravity_align (with the
telemetry attitude at exposure, `AttitudeHistory`), and encoded there too (`OnnxPolicy.encode`, the VAE: 30
frames a second, ~1-1.5 ms each, ONNX Runtime releasing the GIL); the policy step takes the newest prepared
frame with its own exposure stamp and code and runs the LSTM and the actor on it (`step_encoded`; the same
graphs, so the same numbers as `step`), and the supervisor's depth age is that frame's (a worker that falls
behind is stale depth, like a camera that stops). Log records are encoded and written by the flight log's
writer thread, the decoder's reconstructions run on that thread too. Those threads wait on the loop's
`tick_gate.TickGate`, closed while a tick runs, so their Python does not take the GIL from a tick (the depth
worker also waits for enough slack before the next tick); `run()` shortens the interpreter's GIL switch
interval (GIL_SWITCH_S) so that a thread caught mid-record hands it back within a fraction of a millisecond,
freezes what start-up built out of the garbage collector's reach and runs the collector between ticks
instead of inside them.

Starvation: MPC setpoints are only safe from a live loop (PX4 keeps flying the last one until
COM_OF_LOSS_T, and it was computed for one period), so `StarvationMonitor` watches the deadline misses
(flight.starve_*). Starved while the policy flies: the loop stops running the policy and the MPC and holds
the vehicle on the autopilot's own position controller (brake, then hold where it stopped), which stays sane
at any setpoint rate; a `loop_starved` event says why ("N overruns in X s, max Y ms"). Healthy again for starve_recover_s: a
`loop_recovered` event, the LSTM memory and MPC warm start are reset, and the policy flies again. Starved
for longer than starve_land_s: the loop asks the supervisor to land. If the log stops (disk full, I/O
error) a `log_stopped` event goes to the journal and the supervisor's events; the flight goes on.
"""

from __future__ import annotations

import collections
import gc
import logging
import math
import select
import sys
import time
from dataclasses import dataclass, field

import numpy as np

from mavrl_deploy import frames
from mavrl_deploy.attitude_target import attitude_lead_s, attitude_target_enu_flu
from mavrl_deploy.clock import MonotonicClock
from mavrl_deploy.config import DroneConfig, FlightConfig
from mavrl_deploy.depth import ground_in_range
from mavrl_deploy.estimator import Estimator, EstimatorNotReady
from mavrl_deploy.model_fit import check_model_fits_config
from mavrl_deploy.observation import compute_x_t_from_world_velocity
from mavrl_deploy.records import CameraIntrinsics, PolicyAction, RateThrustCommand
from mavrl_deploy.safety import (
    COMMANDING,
    TERMINAL,
    Action,
    Directive,
    Phase,
    Supervisor,
    SupervisorEvent,
    SupervisorInputs,
    SupervisorOutput,
    depth_frame_problem,
)
from mavrl_deploy.sensors.worker import AttitudeHistory, DepthWorker
from mavrl_deploy.thread_priority import prioritize_this_thread, restore_this_thread_slice, this_thread_slice_ns
from mavrl_deploy.tick_gate import TickGate

log = logging.getLogger(__name__)

# PX4 needs a setpoint stream before it accepts OFFBOARD + arm (docs/px4.md: ~1.5 s).
ARM_STREAM_S = 1.5
# A TEMPORARILY_REJECTED arm (PX4: setpoints not fresh yet) is retried this often, this far apart.
ARM_RETRIES = 3
ARM_RETRY_S = 0.5
# A rejected land-mode request is resent after this long.
LAND_RETRY_S = 1.0
# Behind the schedule by more than this many periods: restart it from now (a stall, not jitter).
RESYNC_PERIODS = 1.0
# Consecutive tick exceptions (bugs) after which the loop stops commanding and exits.
MAX_TICK_ERRORS = 20
# Period of the systemd watchdog when the unit sets none (WATCHDOG_USEC absent) and of STATUS lines.
DEFAULT_WATCHDOG_S = 1.0
STATUS_PERIOD_S = 2.0
LINK_STATS_PERIOD_S = 1.0
# Telemetry older than this (several LOCAL_POSITION_NED periods) makes the avoid phase brake on the
# autopilot's position controller until the supervisor decides (telemetry_stale_s releases).
TELEMETRY_LATE_S = 0.15
# The MPC solver failing this many ticks in a row (its fallback flew them; deadline misses are the loop's load,
# not the solver, and do not count) is reported to the supervisor, which brakes on position control.
MPC_FAIL_TICKS = 50
# Brake and hold altitudes stay this far above the geofence floor (safety.geofence_min_alt_m).
FLOOR_MARGIN_M = 0.5
# Position and attitude stream rate asked of the autopilot: the estimator needs several samples per
# policy step, and PX4's onboard link default for LOCAL_POSITION_NED is 30 Hz.
TELEMETRY_STREAM_HZ = 50.0
# Trajectory samples kept for the summary and the plot.
TRAJECTORY_PERIOD_S = 0.05
# Braking deceleration used to push back when the hard speed limit is exceeded (m/s^2).
SPEED_LIMIT_DECEL_M_S2 = 2.0
# MAV_RESULT_TEMPORARILY_REJECTED
_TEMPORARILY_REJECTED = 1
# GIL switch interval while the loop runs (CPython's default is 5 ms): a background thread (depth worker, log
# writer) running Python code then yields the GIL to the loop's thread within this long, not within 5 ms.
GIL_SWITCH_S = 0.0005
# Between ticks (_idle_until): telemetry is taken in until this long before the next tick, this many messages
# at a time (a burst of PX4's is ~5; a flood is cut into slices with the clock checked between).
IDLE_MARGIN_S = 0.0005
IDLE_POLL_MESSAGES = 16
# The policy's graphs are warmed this long before a tick that steps them (OnnxPolicy.prime): late enough that
# the depth worker's next stage cannot evict them again, early enough to end before the tick.
PRIME_LEAD_S = 0.0015
# A tick that starts this little before the policy's next step time counts as the one that steps it.
POLICY_DUE_SLACK_S = 0.001
# Per-tick samples kept for the percentiles (a bounded memory over long flights and soak runs).
MAX_SAMPLES = 200_000


def _collect_garbage() -> None:
    """CPython's automatic collection, run here (after a tick, before the loop sleeps) instead of at whatever
    allocation crosses a threshold, which could be inside a tick: a young-generation pass measured 0.1-4 ms
    (p50, gen 0 / gen 1) in a lockstep flight on this machine. Same thresholds and generations as automatic."""
    t0, t1, t2 = gc.get_threshold()
    c0, c1, c2 = gc.get_count()
    if t0 and c0 >= t0:
        gc.collect(2 if t2 and c2 >= t2 else (1 if t1 and c1 >= t1 else 0))


class StarvationMonitor:
    """Deadline misses -> starved / recovered, from (time, lateness) after every tick; pure (FlightConfig.starve_*).

    A miss: a tick ending starve_late_periods setpoint periods or more past its deadline (a setpoint lost, not
    jitter). Starved: starve_overruns misses within the last starve_window_s, or one tick ending starve_stall_s
    or more past its deadline. Recovered: for starve_recover_s, fewer than half that many misses in every window and no
    stall (hysteresis: a loaded machine's occasional late tick neither starts nor prolongs a starvation).
    """

    def __init__(self, cfg: FlightConfig) -> None:
        self.cfg = cfg
        self.miss_s = cfg.starve_late_periods / cfg.setpoint_rate_hz
        self.starved = False
        self.since_s = math.nan          # when the current starvation began
        self.reason = ""
        self.episodes = 0
        self._misses: collections.deque[tuple[float, float]] = collections.deque()
        self._healthy_since = math.nan

    def record(self, now_s: float, late_s: float) -> str | None:
        """Account one tick that ended late_s past its deadline (<= 0: on time); 'starved', 'recovered' or None."""
        c = self.cfg
        if late_s > 0.0 and late_s >= self.miss_s:
            self._misses.append((now_s, late_s))
        while self._misses and self._misses[0][0] < now_s - c.starve_window_s:
            self._misses.popleft()
        if not self.starved:
            worst = max((late for _, late in self._misses), default=0.0)
            if len(self._misses) >= c.starve_overruns or late_s >= c.starve_stall_s:
                self.starved = True
                self.since_s = now_s
                self._healthy_since = math.nan
                self.episodes += 1
                self.reason = (f"loop starved: {len(self._misses)} overruns in {c.starve_window_s:g} s, "
                               f"max {worst * 1e3:.0f} ms (limits {c.starve_overruns} overruns of "
                               f"{self.miss_s * 1e3:.0f} ms or more, or one of {c.starve_stall_s * 1e3:.0f} ms)")
                return "starved"
            return None
        if len(self._misses) * 2 >= c.starve_overruns or late_s >= c.starve_stall_s:
            self._healthy_since = math.nan
            return None
        if math.isnan(self._healthy_since):
            self._healthy_since = now_s
        if now_s - self._healthy_since >= c.starve_recover_s:
            self.starved = False
            self.reason = (f"loop healthy again: under {c.starve_overruns / 2:g} overruns per {c.starve_window_s:g} s "
                           f"for {c.starve_recover_s:g} s, after {now_s - self.since_s:.1f} s starved")
            return "recovered"
        return None


@dataclass
class LoopStats:
    """What the loop did; tick times in ms (whole tick: poll + policy + MPC + send + log calls)."""

    ticks: int = 0
    overruns: int = 0
    overrun_ms_max: float = 0.0
    overrun_ms_total: float = 0.0
    tick_errors: int = 0
    tick_ms: collections.deque = field(default_factory=lambda: collections.deque(maxlen=MAX_SAMPLES))
    avoid_tick_ms: collections.deque = field(default_factory=lambda: collections.deque(maxlen=MAX_SAMPLES))  # avoid phase
    policy_ms: collections.deque = field(default_factory=lambda: collections.deque(maxlen=MAX_SAMPLES))
    mpc_ms: collections.deque = field(default_factory=lambda: collections.deque(maxlen=MAX_SAMPLES))
    # the tick's own CPU time (thread_time): wall minus this is time the OS gave to other threads and processes
    avoid_tick_cpu_ms: collections.deque = field(default_factory=lambda: collections.deque(maxlen=MAX_SAMPLES))
    # telemetry taken in between ticks (FlightLoop._idle_until), per burst
    ingest_ms: collections.deque = field(default_factory=lambda: collections.deque(maxlen=MAX_SAMPLES))
    primes: int = 0               # policy cache warm-ups before a policy tick (FlightLoop._idle_until)
    policy_steps: int = 0
    policy_failures: int = 0
    mpc_fallbacks: int = 0
    rate_setpoints: int = 0
    position_setpoints: int = 0
    depth_frames: int = 0
    watchdogs: int = 0
    starvations: int = 0          # times the loop degraded to position control for starvation
    starved_ticks: int = 0        # avoid-phase ticks flown on position setpoints because of it
    log_dropped: int = 0          # log records the writer refused (queue full, closed, or stopped)

    @staticmethod
    def percentile(values, q: float) -> float:
        return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else math.nan

    def as_dict(self) -> dict:
        p = self.percentile
        return {"ticks": self.ticks, "overruns": self.overruns, "overrun_ms_max": self.overrun_ms_max,
                "overrun_ms_total": self.overrun_ms_total, "tick_errors": self.tick_errors,
                "tick_ms_p50": p(self.tick_ms, 50), "tick_ms_p99": p(self.tick_ms, 99),
                "avoid_tick_ms_p50": p(self.avoid_tick_ms, 50), "avoid_tick_ms_p99": p(self.avoid_tick_ms, 99),
                "avoid_tick_cpu_ms_p50": p(self.avoid_tick_cpu_ms, 50),
                "avoid_tick_cpu_ms_p99": p(self.avoid_tick_cpu_ms, 99),
                "policy_ms_p50": p(self.policy_ms, 50), "policy_ms_p99": p(self.policy_ms, 99),
                "mpc_ms_p50": p(self.mpc_ms, 50), "mpc_ms_p99": p(self.mpc_ms, 99),
                "ingests": len(self.ingest_ms), "ingest_ms_p50": p(self.ingest_ms, 50),
                "ingest_ms_p99": p(self.ingest_ms, 99), "primes": self.primes,
                "policy_steps": self.policy_steps, "policy_failures": self.policy_failures,
                "mpc_fallbacks": self.mpc_fallbacks, "rate_setpoints": self.rate_setpoints,
                "position_setpoints": self.position_setpoints, "depth_frames": self.depth_frames,
                "watchdogs": self.watchdogs, "starvations": self.starvations, "starved_ticks": self.starved_ticks,
                "log_dropped": self.log_dropped}


@dataclass(frozen=True)
class FlightResult:
    """How a flight ended: the final phase, every supervisor event, the loop's figures and the trajectory."""

    phase: Phase
    events: tuple
    stats: dict
    trajectory_t_s: np.ndarray        # (n,)
    trajectory_pos_enu_m: np.ndarray  # (n, 3)
    trajectory_vel_enu_m_s: np.ndarray  # (n, 3)
    phases_visited: tuple[str, ...]

    def event_codes(self) -> list[str]:
        return [e.code for e in self.events]


class FlightLoop:
    """The flight loop (see the module docstring). One thread calls tick()/run(); request_abort() from any."""

    def __init__(self, cfg: DroneConfig, link, depth_source, policy, mpc, log_writer, clock, goal_enu_m,
                 notifier=None, auto_start: bool = True, depth_thread: bool | None = None) -> None:
        """depth_thread: preprocess depth in a worker thread (default: when the clock is real time) or, False, in
        this thread just before each tick (deterministic lockstep flights; still outside the tick's timing)."""
        goal = np.asarray(goal_enu_m, dtype=float).reshape(-1)
        if goal.shape != (3,) or not np.all(np.isfinite(goal)):
            raise ValueError(f"FlightLoop: goal_enu_m = {goal_enu_m!r}; expected three finite numbers (E, N, U) in metres")
        manifest = getattr(policy, "manifest", None)
        if manifest is not None:     # the model flown must be the one trained for this config (model_fit.py)
            check_model_fits_config(manifest, cfg, str(getattr(policy, "model_dir", "model")))
        self.cfg = cfg
        self.link = link
        self.depth = depth_source
        self.policy = policy
        self.mpc = mpc
        self.log = log_writer
        self.clock = clock
        self.goal_enu_m = goal
        self.notifier = notifier
        self.period_s = 1.0 / cfg.flight.setpoint_rate_hz
        self._attitude_lead_s = attitude_lead_s(cfg.mavlink.attitude_p_per_s, self.period_s)
        self._max_tilt_rad = math.radians(cfg.airframe.max_tilt_deg)
        self.supervisor = Supervisor(cfg.safety, cfg.flight, goal, start_t_s=clock.now(), auto_start=auto_start)
        self.estimator = Estimator(cfg.estimator)
        self.stats = LoopStats()
        self._depth_spec = policy.depth_spec
        # every frame's size and intrinsics must be the configured camera's (RealSense decimation divides them)
        decimated = cfg.camera.model == "d435i" and cfg.realsense.decimation
        self._camera_expected = (CameraIntrinsics.from_config(cfg.camera),
                                 (cfg.realsense.decimation_magnitude,) if decimated else (1,))
        self._real_time = isinstance(clock, MonotonicClock)
        # between ticks the loop waits on the link's descriptor (_idle_until); a virtual clock just jumps
        self._link_fd = link.fileno() if self._real_time and hasattr(link, "fileno") else None
        threaded = self._real_time if depth_thread is None else bool(depth_thread)
        # gravity_align: the worker re-levels each frame with the attitude at its exposure, from the telemetry
        self._attitudes = AttitudeHistory() if cfg.policy.gravity_align else None
        # the log writer and the depth worker do their work between ticks (tick_gate.py)
        self.gate = TickGate()
        self._next_tick_s = math.inf        # when run() starts the next tick (monotonic s; inf: unknown)
        if hasattr(log_writer, "yield_to"):
            log_writer.yield_to(self.gate)
        self._depth = DepthWorker(depth_source, self._depth_spec, threaded=threaded, gate=self.gate, clock=clock,
                                  camera_rotation=self._camera_rotation if cfg.policy.gravity_align else None,
                                  encode=getattr(policy, "encode", None) if hasattr(policy, "step_encoded") else None)
        self._frame = None
        self._policy_ok = True
        self._mpc_ok = True
        self._depth_problem: str | None = None
        self._mpc_fail_streak = 0
        self._mpc_problem: str | None = None
        self._action = PolicyAction(np.zeros(3), 0.0)
        self._next_policy_t = -math.inf
        self._command_error: str | None = None
        self._abort_reason: str | None = None
        self._streams_requested = False
        self._phase = self.supervisor.phase
        self._phases_visited = [self._phase.value]
        self._phase_t0 = clock.now()
        # arming
        self._arm_stream_t0: float | None = None
        self._mode_cmd = None
        self._arm_cmd = None
        self._arm_attempts = 0
        self._arm_retry_t = math.inf
        # landing
        self._land_cmd = None
        self._land_retry_t = -math.inf
        self._land_hold: np.ndarray | None = None
        self._land_yaw: float | None = None
        # take-off ramp
        self._takeoff_t0: float | None = None
        self._takeoff_z0 = 0.0
        self._takeoff_yaw: float | None = None
        # housekeeping
        self._last_watchdog = -math.inf
        self._last_status = -math.inf
        self._last_link_stats = -math.inf
        self._last_pos_t = math.nan
        self._last_traj_t = -math.inf
        self._traj_t: list[float] = []
        self._traj_p: list[np.ndarray] = []
        self._traj_v: list[np.ndarray] = []
        self._consecutive_errors = 0
        self._closed = False
        self._ready_sent = False
        self.stall_s = 0.0     # fault injection (tests): the next tick sleeps this long first, once
        self.delay_s = 0.0     # fault injection (tests): EVERY tick is held this long on the clock first (starvation)
        self.starvation = StarvationMonitor(cfg.flight)
        self._starve_hold: np.ndarray | None = None
        self._starve_z: float | None = None
        self._starve_yaw: float | None = None
        self._starve_land_requested = False
        self._log_failure_reported = False

    # -- control from outside ---------------------------------------------------------------------

    def request_abort(self, reason: str = "abort requested") -> None:
        """Land if flying, give up if on the ground; safe to call from a signal handler."""
        self._abort_reason = reason

    @property
    def phase(self) -> Phase:
        return self.supervisor.phase

    # -- the tick ---------------------------------------------------------------------------------

    def tick(self) -> SupervisorOutput:
        """One control step; never raises for bad input (a failsafe instead)."""
        if self.stall_s > 0.0:
            stall, self.stall_s = self.stall_s, 0.0
            time.sleep(stall)
        if self.delay_s > 0.0:      # the loop's thread is busy elsewhere (lockstep: the sim runs on meanwhile)
            self.clock.sleep_until(self.clock.now() + self.delay_s)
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
        t0 = time.perf_counter()
        c0 = time.thread_time()
        now = self.clock.now()
        self._ingest(self.link.poll())
        # An EKF reset moved the autopilot's local frame: the goal and the held points move with it (safety.py).
        frame_shift = self.estimator.pop_reset_jump()
        if frame_shift is not None:
            self.goal_enu_m = self.goal_enu_m + frame_shift
            if self._land_hold is not None:
                self._land_hold = self._land_hold + frame_shift
        tm = self.link.telemetry
        if tm is not None and not self._streams_requested:
            self.link.request_telemetry_streams(TELEMETRY_STREAM_HZ)
            self._streams_requested = True
        frame = self._depth.latest()
        if frame is not None and frame is not self._frame:
            self._frame = frame
            self.stats.depth_frames += 1
            self.log.log_depth(frame)
            # On the ground, climbing and landing an empty view is normal (a camera a few cm above flat ground sees
            # nothing in range): only the frame's format is checked there, its content while the policy flies (and
            # brakes, to see it healthy again).
            cam = self.cfg.camera
            frac = self.cfg.safety.depth_min_valid_fraction if self.phase in (Phase.AVOID, Phase.BRAKE) else 0.0
            problem = depth_frame_problem(frame, cam.depth_min_m, cam.depth_max_m, frac, *self._camera_expected)
            # Nose up in open space the ground leaves the range and "no data" is the truth, not a fault (the
            # geometry is asked only about a frame short of valid pixels: most frames are not).
            if problem is not None and frac > 0.0 and tm is not None \
                    and depth_frame_problem(frame, cam.depth_min_m, cam.depth_max_m, 0.0, *self._camera_expected) is None \
                    and not ground_in_range(tm.pos_enu_m, tm.q_enu_flu, cam):
                problem = None
            if problem is not None and self._depth_problem is None:     # once per bad spell, not per frame
                log.warning("flight: depth unusable: %s", problem)
            self._depth_problem = problem
        if self.starvation.starved and not self._starve_land_requested and self._phase in COMMANDING \
                and now - self.starvation.since_s > self.cfg.flight.starve_land_s:
            self._starve_land_requested = True
            self.supervisor.request_abort(f"loop starved for {now - self.starvation.since_s:.1f} s "
                                          f"(limit {self.cfg.flight.starve_land_s:g} s)")
        if self._abort_reason is not None:
            self.supervisor.request_abort(self._abort_reason)
        command_error, self._command_error = self._command_error, None
        out = self.supervisor.step(SupervisorInputs(
            now_s=now, telemetry=tm, depth_t_s=self._depth_stamp(),
            policy_ok=self._policy_ok, mpc_ok=self._mpc_ok, command_error=command_error,
            depth_problem=self._depth_problem, frame_shift_enu_m=frame_shift, mpc_problem=self._mpc_problem))
        for ev in out.events:
            self.log.log_event(ev)
            (log.info if ev.code in ("preflight_ok", "armed", "takeoff_done", "goal_reached", "stopped", "hover_done",
                                     "landed", "recovered") else log.warning)("%s", ev)
        if out.phase != self._phase:
            self._enter_phase(out.phase, now)
        self._execute(out.directive, now, tm)
        if not self._log_failure_reported and getattr(self.log, "failure", None) is not None:
            self._log_failure_reported = True
            self._note(now, "log_stopped", f"flight log stopped: {self.log.failure}; the flight goes on without it",
                       logging.ERROR)
        tick_ms = (time.perf_counter() - t0) * 1e3
        cpu_ms = (time.thread_time() - c0) * 1e3
        self.stats.ticks += 1
        self.stats.tick_ms.append(tick_ms)
        if out.directive.action == Action.POLICY:
            self.stats.avoid_tick_ms.append(tick_ms)
            self.stats.avoid_tick_cpu_ms.append(cpu_ms)
        self.log.log_loop_timing(now, tick_ms, overruns=self.stats.overruns, cpu_ms=cpu_ms)
        if now - self._last_link_stats >= LINK_STATS_PERIOD_S:
            self._last_link_stats = now
            self.log.log_link_stats(now, self.link.stats.as_dict())
        self._notify(now)
        return out

    def _ingest(self, snapshots) -> None:
        """Telemetry snapshots into the estimator, the log, the attitude history and the trajectory."""
        for tm in snapshots:
            self.estimator.update(tm)
            self.log.log_telemetry(tm)
            if self._attitudes is not None:
                self._attitudes.add(tm.att_t_s, tm.q_enu_flu)
            if tm.pos_valid and tm.pos_t_s != self._last_pos_t:
                self._last_pos_t = tm.pos_t_s
                if tm.pos_t_s - self._last_traj_t >= TRAJECTORY_PERIOD_S:
                    self._last_traj_t = tm.pos_t_s
                    self._traj_t.append(tm.pos_t_s)
                    self._traj_p.append(np.array(tm.pos_enu_m, dtype=float))
                    self._traj_v.append(np.array(tm.vel_enu_m_s, dtype=float))

    def _idle_until(self, deadline: float) -> None:
        """Sleep to the next tick, taking telemetry in as it arrives (real time, a link with a descriptor).

        The autopilot's messages come in bursts between ticks; decoding one and updating the estimator costs
        ~0.3-0.7 ms, which a tick that polls for them pays before it can compute its command. Here they are
        decoded while the loop would sleep, so the tick starts from a current estimate and its own poll (kept:
        it takes what arrived in the last IDLE_MARGIN_S) is nearly empty. Never past the deadline: a burst is
        taken IDLE_POLL_MESSAGES at a time with the time checked between."""
        if not self._real_time:
            self.clock.sleep_until(deadline)
            return
        fd = self._link_fd
        # Before a tick that steps the policy: its graphs run once, PRIME_LEAD_S ahead, to warm the caches.
        prime_at = deadline - PRIME_LEAD_S if self._policy_due(deadline) else math.inf
        while True:
            now = self.clock.now()
            if now >= prime_at:
                prime_at = math.inf
                try:
                    self.stats.primes += int(self.policy.prime())
                except Exception as exc:  # a cache warm-up must never cost a tick: the step itself reports errors
                    log.debug("flight: policy prime failed: %s", exc)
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
                t0 = time.perf_counter()
                self._ingest(self.link.poll(max_messages=IDLE_POLL_MESSAGES))
                self.stats.ingest_ms.append((time.perf_counter() - t0) * 1e3)
        self.clock.sleep_until(deadline)

    def _policy_due(self, tick_s: float) -> bool:
        """The tick at tick_s will step the policy (the avoid phase flies it, at its period)."""
        return (self._phase == Phase.AVOID and not self.starvation.starved
                and tick_s + POLICY_DUE_SLACK_S >= self._next_policy_t and hasattr(self.policy, "prime"))

    def _depth_stamp(self) -> float | None:
        """Exposure time of the newest depth the policy can fly on (preprocessed by the worker): a camera that
        stops, or a worker that falls behind (starved of CPU, waiting for the attitude), is stale depth alike."""
        prepared = self._depth.prepared()
        if prepared is None:
            return None
        f = prepared.frame      # aged by its arrival as well: a stamp can claim a freshness the arrival refutes
        return min(f.stamp_s, f.arrival_s) if math.isfinite(f.arrival_s) else f.stamp_s

    def _camera_rotation(self, t_s: float, wait: bool):
        """q_enu_cam of the camera's optical frame at t_s from the telemetry attitudes (the depth worker's thread)."""
        from mavrl_deploy.depth import camera_pose

        q_body = self._attitudes.at(t_s, wait)
        if q_body is None:
            return None
        cam = self.cfg.camera
        return camera_pose(np.zeros(3), q_body, cam.position_body_m, cam.rpy_body_deg)[1]

    def _enter_phase(self, phase: Phase, now: float) -> None:
        prev, self._phase = self._phase, phase
        self._phase_t0 = now
        self._phases_visited.append(phase.value)
        if phase == Phase.AVOID:
            self.policy.reset()
            self.mpc.reset()
            self._policy_ok = True
            self._next_policy_t = now
            self._action = PolicyAction(np.zeros(3), 0.0)
        if phase == Phase.ARM:
            self._arm_stream_t0 = now
        if phase == Phase.TAKEOFF:
            self._takeoff_t0 = None
        if phase == Phase.LAND:
            self._land_cmd = None
            self._land_retry_t = -math.inf
            self._land_hold = None
        if self.notifier is not None:
            self.notifier.status(self._status_text(now))
            self._last_status = now
        log.info("flight: %s -> %s", prev.value, phase.value)

    def _note(self, now: float, code: str, reason: str, level: int = logging.WARNING) -> None:
        """A loop event in the supervisor's journal (a note: same phase before and after), the log and the journal."""
        ev = SupervisorEvent(now, self.supervisor.phase, self.supervisor.phase, code, reason)
        self.supervisor.events.append(ev)
        self.log.log_event(ev)
        log.log(level, "%s", ev)

    def _on_starvation(self, change: str, now: float) -> None:
        if change == "starved":
            self.stats.starvations += 1
            self._starve_hold = self._starve_z = None
            self._note(now, "loop_starved", f"{self.starvation.reason}; holding on the autopilot's position control")
        else:
            self._note(now, "loop_recovered", f"{self.starvation.reason}; the policy flies again", logging.INFO)
            if self.phase == Phase.AVOID:      # the memory and the warm start are stale: start over as a new episode
                self.policy.reset()
                self.mpc.reset()
                self._action = PolicyAction(np.zeros(3), 0.0)
                self._next_policy_t = now

    def _starved_hold(self, now: float, est, tm) -> None:
        """Starved in the avoid phase: brake on the autopilot's position controller, then hold where it stopped."""
        self.stats.starved_ticks += 1
        src = est if est is not None else tm
        if src is None:
            self._send_position(now, None, np.zeros(3), None)
            return
        if self._starve_hold is None:
            if self._starve_z is None:
                self._starve_z = self._above_floor(float(src.pos_enu_m[2]))
                self._starve_yaw = float(src.yaw_enu_rad)
            if float(np.hypot(src.vel_enu_m_s[0], src.vel_enu_m_s[1])) >= self.cfg.safety.brake_speed_m_s:
                vz = float(np.clip(1.0 * (self._starve_z - float(src.pos_enu_m[2])), -1.0, 1.0))
                self._send_position(now, None, np.array([0.0, 0.0, vz]), self._starve_yaw)
                return
            self._starve_hold = np.array([src.pos_enu_m[0], src.pos_enu_m[1], self._starve_z], dtype=float)
        self._send_position(now, self._starve_hold, np.zeros(3), self._starve_yaw)

    # -- directives -------------------------------------------------------------------------------

    def _execute(self, d: Directive, now: float, tm) -> None:
        a = d.action
        if a == Action.ARM:
            self._do_arm(now)
        elif a == Action.POLICY:
            self._do_policy(d, now, tm)
        elif a == Action.TAKEOFF:
            self._do_takeoff(d, now, tm)
        elif a == Action.BRAKE:
            self._probe_policy(now)
            z = float(d.target_pos_enu_m[2]) if d.target_pos_enu_m is not None else float(tm.pos_enu_m[2])
            vz = float(np.clip(1.0 * (self._above_floor(z) - float(tm.pos_enu_m[2])), -1.0, 1.0))
            self._send_position(now, None, np.array([0.0, 0.0, vz]), d.target_yaw_enu_rad)
        elif a == Action.HOLD:
            self._probe_policy(now)
            target = np.array(d.target_pos_enu_m, dtype=float)
            target[2] = self._above_floor(target[2])
            self._send_position(now, target, np.zeros(3), d.target_yaw_enu_rad)
        elif a == Action.LAND:
            self._do_land(now, tm)
        # Action.RELEASE / NONE: nothing is sent; the heartbeat goes on in link.poll().

    def _above_floor(self, z_enu_m: float) -> float:
        """A brake or hold altitude no lower than FLOOR_MARGIN_M above the geofence floor: the supervisor
        brakes at the altitude where the fault found the vehicle, which after a floor breach is the floor."""
        origin = self.supervisor.origin_enu_m
        if origin is None:
            return z_enu_m
        return max(float(z_enu_m), float(origin[2]) + self.cfg.safety.geofence_min_alt_m + FLOOR_MARGIN_M)

    def _do_arm(self, now: float) -> None:
        from mavrl_deploy.mavlink.wire import mavlink

        neutral = RateThrustCommand(np.zeros(3), 0.0, now)
        sent = self.link.send_rate_thrust(neutral)
        self.stats.rate_setpoints += int(sent)
        self.log.log_setpoint(neutral, sent=sent)
        if self._arm_stream_t0 is None:
            self._arm_stream_t0 = now
        if now - self._arm_stream_t0 < ARM_STREAM_S:
            return
        dialect = self.link.dialect
        if self._mode_cmd is None:
            self._mode_cmd = self.link.send_command(mavlink.MAV_CMD_DO_SET_MODE, dialect.mode_params(dialect.companion_mode),
                                                    f"MAV_CMD_DO_SET_MODE({dialect.companion_mode})")
            return
        if not self._mode_cmd.done:
            return
        err = self._mode_cmd.error()
        if err is not None:
            self._command_error = str(err)
            return
        if self._arm_cmd is None or (self._arm_cmd.done and not self._arm_cmd.accepted and now >= self._arm_retry_t):
            self._arm_attempts += 1
            self._arm_retry_t = math.inf
            self._arm_cmd = self.link.send_command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0.0),
                                                   "MAV_CMD_COMPONENT_ARM_DISARM(arm)")
            return
        if self._arm_cmd.done and not self._arm_cmd.accepted and self._arm_retry_t == math.inf:
            err = self._arm_cmd.error()
            if self._arm_cmd.result == _TEMPORARILY_REJECTED and self._arm_attempts < ARM_RETRIES:
                self._arm_retry_t = now + ARM_RETRY_S
            elif err is not None:
                self._command_error = str(err)

    def _do_takeoff(self, d: Directive, now: float, tm) -> None:
        target = np.asarray(d.target_pos_enu_m, dtype=float)
        if self._takeoff_t0 is None:
            self._takeoff_t0 = now
            self._takeoff_z0 = float(tm.pos_enu_m[2])
            self._takeoff_yaw = self._goal_bearing(target, d.target_yaw_enu_rad)
        speed = self.cfg.flight.takeoff_speed_m_s
        z = min(float(target[2]), self._takeoff_z0 + speed * (now - self._takeoff_t0))
        vz = speed if z < target[2] else 0.0
        self._send_position(now, np.array([target[0], target[1], z]), np.array([0.0, 0.0, vz]), self._takeoff_yaw)

    def _goal_bearing(self, from_enu_m: np.ndarray, default_yaw: float | None) -> float | None:
        """Yaw facing the goal from a point: the policy was trained starting within +-45 deg of the goal's bearing
        (sim_bridge/env.py start_yaw_jitter_rad), so the take-off turns the vehicle towards it (PX4 yaws at its own
        rate while climbing); the supervisor's yaw when the goal is (nearly) overhead."""
        dx, dy = float(self.goal_enu_m[0] - from_enu_m[0]), float(self.goal_enu_m[1] - from_enu_m[1])
        if math.hypot(dx, dy) < 2.0 * self.cfg.flight.goal_tolerance_m:
            return default_yaw
        return math.atan2(dy, dx)

    def _do_land(self, now: float, tm) -> None:
        from mavrl_deploy.mavlink.wire import mavlink

        if tm is not None and tm.mode.is_land:
            return          # the autopilot lands; our setpoints would only be ignored
        if self._land_hold is None and tm is not None:
            self._land_hold = np.array(tm.pos_enu_m, dtype=float)
            self._land_yaw = float(tm.yaw_enu_rad)
        if self._land_hold is not None:
            self._send_position(now, self._land_hold, np.zeros(3), self._land_yaw)
        cmd = self._land_cmd
        if cmd is None or (cmd.done and not cmd.accepted and now >= self._land_retry_t):
            dialect = self.link.dialect
            self._land_cmd = self.link.send_command(mavlink.MAV_CMD_DO_SET_MODE, dialect.mode_params(dialect.land_mode),
                                                    f"MAV_CMD_DO_SET_MODE({dialect.land_mode})")
            self._land_retry_t = now + LAND_RETRY_S
        elif cmd.done and not cmd.accepted:
            err = cmd.error()
            if err is not None and self._land_retry_t - now >= LAND_RETRY_S - 1e-9:
                log.warning("flight: land request failed (%s); retrying", err)

    def _send_position(self, now: float, pos, vel, yaw) -> None:
        sent = self.link.send_position_target(pos_enu_m=pos, vel_enu_m_s=vel, yaw_enu_rad=yaw)
        self.stats.position_setpoints += int(sent)
        self.log.log_position_setpoint(now, pos, vel, yaw, sent=sent)

    # -- policy + MPC -----------------------------------------------------------------------------

    def _probe_policy(self, now: float) -> None:
        """While braking from a policy/depth fault in the avoid phase, keep stepping the policy at its rate."""
        if self.phase == Phase.BRAKE and self.supervisor._brake_resume == Phase.AVOID and now >= self._next_policy_t:
            self._policy_step(now)

    def _policy_step(self, now: float) -> None:
        from mavrl_deploy.policy import NonFiniteOutputError, PolicyInputError

        period = self.cfg.flight.policy_period_s
        self._next_policy_t = now + period if now - self._next_policy_t > period else self._next_policy_t + period
        prepared = self._depth.prepared()        # preprocessed (and re-levelled) by the depth worker on arrival
        if prepared is None:
            return
        frame = prepared.frame
        t0 = time.perf_counter()
        try:
            est = self.estimator.state_at(frame.stamp_s)
        except EstimatorNotReady:
            return
        image, error = prepared.image_u8, prepared.error
        if error is not None:           # a frame of the wrong size or type: the camera is broken, not the loop
            log.warning("flight: depth frame %d unusable: %s", frame.seq, error)
            self._depth_problem = error
            return
        if self._depth_problem is not None:     # the newest frame is garbage (safety.depth_frame_problem): no step
            return
        x_t = compute_x_t_from_world_velocity(est.pos_enu_m, est.vel_enu_m_s, est.yaw_enu_rad, self.goal_enu_m)
        if prepared.encode_error is not None:   # the depth worker's encoder call failed on this frame
            self._policy_failed(now, f"encoder: {prepared.encode_error}")
            return
        try:
            if prepared.z_vae is not None:      # encoded by the depth worker as the frame arrived
                step = self.policy.step_encoded(prepared.z_vae, x_t)
            else:
                step = self.policy.step(image, x_t)
        except (NonFiniteOutputError, PolicyInputError) as exc:
            self._policy_failed(now, str(exc))
            return
        self._policy_ok = True
        self._action = step.action
        self.stats.policy_steps += 1
        self.stats.policy_ms.append((time.perf_counter() - t0) * 1e3)
        if self.cfg.logging.depth_rate_hz > 0:
            self.log.log_network_input(frame.stamp_s, image)
        if self.cfg.logging.recon_rate_hz > 0 and self.policy.has_decoder:
            # log-only: decoded on the log writer's thread when one is due (a decoder error is counted there)
            self.log.log_reconstruction(frame.stamp_s, lambda z=np.array(step.z_t, dtype=np.float32): self._decode(z))
        self.log.log_state(est)
        self.log.log_observation(frame.stamp_s, x_t)
        self.log.log_action(frame.stamp_s, step.action, step.action_raw)

    def _policy_failed(self, now: float, why: str) -> None:
        """No action from this step: the supervisor sees policy_ok False and brakes (safety.py)."""
        self.stats.policy_failures += 1
        if self._policy_ok:
            self.log.log_text(now, f"policy: {why}", level=3)
        self._policy_ok = False
        self._action = PolicyAction(np.zeros(3), 0.0)

    def _decode(self, z_t: np.ndarray) -> np.ndarray:
        r = self.policy.reconstruct(z_t)
        return np.stack([r.past_u8, r.current_u8, r.future_u8])

    def _limited_action(self, est) -> PolicyAction:
        """The policy's action with the hard horizontal speed limit (flight.max_speed_m_s) enforced."""
        a = self._action
        v = est.vel_enu_m_s[:2]
        speed = float(np.hypot(v[0], v[1]))
        if speed <= self.cfg.flight.max_speed_m_s:
            return a
        yaw = est.yaw_enu_rad
        c, s = math.cos(yaw), math.sin(yaw)
        v_h = np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1]]) / speed   # unit velocity, heading frame
        acc = np.array(a.accel_heading_m_s2, dtype=float)
        along = float(acc[:2] @ v_h)
        acc[:2] += (-SPEED_LIMIT_DECEL_M_S2 - along) * v_h
        return PolicyAction(acc, a.yaw_rate_rad_s)

    def _do_policy(self, d: Directive, now: float, tm) -> None:
        from mavrl_deploy.mpc.records import MpcState

        if self.starvation.starved:
            try:
                est = self.estimator.state_at(now)
            except EstimatorNotReady:
                est = None
            self._starved_hold(now, est, tm)
            return
        if now >= self._next_policy_t:
            self._policy_step(now)
        try:
            est = self.estimator.state_at(now, covariance=False)
        except EstimatorNotReady:
            est = None
        if est is None or tm is None or tm.age_s(now) > TELEMETRY_LATE_S:
            # Flying rates on an extrapolated state flips the vehicle within half a second, and PX4 keeps
            # executing the last setpoint for COM_OF_LOSS_T after we stop: brake on the autopilot's own estimate.
            self._send_position(now, None, np.zeros(3), None)
            return
        if d.position_control:
            self._send_position(now, est.pos_enu_m, np.zeros(3), est.yaw_enu_rad)
            return
        state = MpcState(est.pos_enu_m, est.vel_enu_m_s, est.q_enu_flu,
                         rates_flu_rad_s=None if tm is None else tm.rates_flu_rad_s)
        t0 = time.perf_counter()
        res = self.mpc.solve(state, self._limited_action(est), now)
        cmd = RateThrustCommand(res.command.rates_frd_rad_s, res.command.thrust_norm, now)
        self._mpc_ok = bool(np.all(np.isfinite(cmd.rates_frd_rad_s)) and math.isfinite(cmd.thrust_norm))
        # ArduPilot in climb-rate mode reads thrust as a climb rate: the one the action asks for.
        climb = float(est.vel_enu_m_s[2] + self._action.accel_heading_m_s2[2] * self.cfg.flight.policy_period_s)
        q_sp = None
        if self.cfg.mavlink.setpoint == "attitude" and self._mpc_ok:
            q_sp = attitude_target_enu_flu(est.q_enu_flu, frames.rates_frd_to_flu(cmd.rates_frd_rad_s),
                                           self._attitude_lead_s, self._max_tilt_rad)
            sent = self.link.send_attitude_thrust(q_sp, cmd.thrust_norm, climb_rate_m_s=climb)
        else:
            sent = self.link.send_rate_thrust(cmd, climb_rate_m_s=climb)
        self.stats.mpc_ms.append((time.perf_counter() - t0) * 1e3)
        self.stats.rate_setpoints += int(sent)
        self.stats.mpc_fallbacks += int(res.used_fallback)
        self._mpc_fail_streak = self._mpc_fail_streak + 1 if res.used_fallback and res.reason != "deadline" else 0
        if self._mpc_fail_streak >= MPC_FAIL_TICKS and self._mpc_problem is None:
            self._mpc_problem = f"the MPC solver failed {self._mpc_fail_streak} ticks in a row (last: {res.reason})"
        self.log.log_mpc_result(now, res)
        self.log.log_setpoint(cmd, sent=sent, q_enu_flu=q_sp)

    # -- systemd ----------------------------------------------------------------------------------

    def _status_text(self, now: float) -> str:
        tm = self.link.telemetry
        where = "" if tm is None else f", alt {tm.pos_enu_m[2]:.1f} m, mode {tm.mode.name}"
        d = "" if tm is None else f", goal {float(np.linalg.norm(self.goal_enu_m[:2] - tm.pos_enu_m[:2])):.1f} m"
        return (f"{self.phase.value}{where}{d}; ticks {self.stats.ticks}, overruns {self.stats.overruns}, "
                f"MPC fallbacks {self.stats.mpc_fallbacks}")

    def _notify(self, now: float) -> None:
        n = self.notifier
        if n is None or not n.enabled:
            return
        if not self._ready_sent:
            n.ready(self._status_text(now))
            self._ready_sent = True
        interval = n.watchdog_interval_s or DEFAULT_WATCHDOG_S
        if now - self._last_watchdog >= interval:
            self._last_watchdog = now
            if n.watchdog():
                self.stats.watchdogs += 1
        if now - self._last_status >= STATUS_PERIOD_S:
            self._last_status = now
            n.status(self._status_text(now))

    # -- run --------------------------------------------------------------------------------------

    def run(self, max_duration_s: float | None = None) -> FlightResult:
        """Tick at the setpoint rate until a terminal phase (DONE, RELEASED, ABORTED); always closes."""
        t_start = self.clock.now()
        deadline = t_start
        switch = sys.getswitchinterval()
        sys.setswitchinterval(min(switch, GIL_SWITCH_S))
        slice_ns = this_thread_slice_ns()
        if self._real_time:             # wake on time behind the depth worker, the log writer, a dry run's sim
            log.info("flight: loop thread scheduling: %s", prioritize_this_thread())
        gc_was_enabled = gc.isenabled()
        gc.freeze()          # what start-up built (models, MPC, imports) is never garbage: keep collections off it
        gc.disable()         # and collect in the slack between ticks instead of inside one (_collect_garbage)
        try:
            while True:
                if self._real_time:     # the gate tells the threads waiting on it how much slack is left
                    self._next_tick_s = deadline + self.period_s
                try:
                    out = self.tick()
                    self._consecutive_errors = 0
                except Exception as exc:  # a bug in the loop: keep the schedule, count it, give up after many
                    self.stats.tick_errors += 1
                    self._consecutive_errors += 1
                    log.exception("flight: tick failed")
                    self.log.log_text(self.clock.now(), f"tick failed: {type(exc).__name__}: {exc}", level=4)
                    if self._consecutive_errors >= MAX_TICK_ERRORS:
                        log.error("flight: %d consecutive tick failures; stopping (the autopilot's failsafe takes over)",
                                  self._consecutive_errors)
                        break
                    out = None
                if out is not None and out.phase in TERMINAL:
                    break
                now = self.clock.now()
                if max_duration_s is not None and now - t_start > max_duration_s and self._abort_reason is None:
                    self.request_abort(f"flight exceeded {max_duration_s:.0f} s")
                deadline += self.period_s
                late = now - deadline
                if late > 0.0:
                    self.stats.overruns += 1
                    self.stats.overrun_ms_max = max(self.stats.overrun_ms_max, late * 1e3)
                    self.stats.overrun_ms_total += late * 1e3
                    if late > RESYNC_PERIODS * self.period_s:
                        deadline = now
                if self._phase in COMMANDING or self.starvation.starved:   # on the ground a slow tick harms nothing
                    change = self.starvation.record(now, late)
                    if change is not None:
                        self._on_starvation(change, now)
                _collect_garbage()
                self._idle_until(deadline)
        finally:
            sys.setswitchinterval(switch)
            if slice_ns is not None:
                restore_this_thread_slice(slice_ns)
            if gc_was_enabled:
                gc.enable()
            gc.unfreeze()
            self.close()
        return self.result()

    def result(self) -> FlightResult:
        n = len(self._traj_t)
        return FlightResult(
            phase=self.supervisor.phase, events=tuple(self.supervisor.events), stats=self.stats.as_dict(),
            trajectory_t_s=np.array(self._traj_t, dtype=float),
            trajectory_pos_enu_m=np.array(self._traj_p, dtype=float).reshape(n, 3),
            trajectory_vel_enu_m_s=np.array(self._traj_v, dtype=float).reshape(n, 3),
            phases_visited=tuple(self._phases_visited))

    def close(self) -> None:
        """Stop the log (closed, not abandoned), the camera and the link; idempotent."""
        if self._closed:
            return
        self._closed = True
        if self.notifier is not None and self.notifier.enabled:
            self.notifier.stopping()
        for what, fn in (("depth source", self._depth.close), ("MAVLink link", self.link.close)):
            try:
                fn()
            except Exception as exc:  # release everything even if one part fails
                log.warning("flight: closing the %s failed: %s", what, exc)
        try:
            self.stats.log_dropped = int(self.log.stats().dropped) if hasattr(self.log, "stats") else 0
            self.log.log_text(self.clock.now(), f"flight ended in {self.supervisor.phase.value}; "
                              + ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                                          for k, v in self.stats.as_dict().items()))
            self.log.close()
        except Exception as exc:
            log.warning("flight: closing the log failed: %s", exc)


__all__ = ["COMMANDING", "FlightLoop", "FlightResult", "LoopStats"]
