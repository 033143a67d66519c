"""The real-time flight loop: one class that `mavrl fly`, `mavrl dry-run` and the benchmarks run, only the backends differ.

One `FlightLoop.tick()` is one control step (DESIGN.md §1):
  poll the MAVLink link -> feed the estimator -> take the newest depth frame -> supervisor step ->
  execute its directive -> log.
Executing a directive (safety.Action):
- ARM: stream neutral rate setpoints (zero rates, zero thrust) for ARM_STREAM_S first, because PX4 refuses
  to arm in OFFBOARD until a setpoint stream exists (PX4_BEHAVIOUR.md: "after ~1.5 s of SET_ATTITUDE_TARGET
  setpoints, OFFBOARD is accepted"), then DO_SET_MODE(companion mode) and ARM as non-blocking commands,
  streaming on every tick while their COMMAND_ACKs are outstanding. A rejection reaches the supervisor as
  `command_error` (-> ABORTED on the ground); a TEMPORARILY_REJECTED arm is retried a few times.
- TAKEOFF / HOLD / BRAKE: SET_POSITION_TARGET_LOCAL_NED, i.e. the autopilot's own position controller
  (our choice: it is the controller the autopilot's failsafes use too, and it needs no model of ours).
  Take-off ramps the altitude target at flight.takeoff_speed_m_s; BRAKE commands zero horizontal velocity
  and holds the altitude; HOLD a position and yaw.
- POLICY: every policy_period_s (0.1 s, the training sim_dt) a policy step on the newest depth frame and x_t
  (paper Eq. 4) from the estimated state AT THE IMAGE'S EXPOSURE TIME; every tick the MPC turns the latest
  action into body rates + thrust from the state predicted to the command time, sent as SET_ATTITUDE_TARGET.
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
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from mavrl_deploy.config import DroneConfig
from mavrl_deploy.estimator import Estimator, EstimatorNotReady
from mavrl_deploy.observation import compute_x_t_from_world_velocity
from mavrl_deploy.records import PolicyAction, RateThrustCommand
from mavrl_deploy.safety import COMMANDING, TERMINAL, Action, Directive, Phase, Supervisor, SupervisorInputs, SupervisorOutput

log = logging.getLogger(__name__)

# PX4 needs a setpoint stream before it accepts OFFBOARD + arm (PX4_BEHAVIOUR.md: ~1.5 s).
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


@dataclass
class LoopStats:
    """What the loop did; tick times in ms (whole tick: poll + policy + MPC + send + log calls)."""

    ticks: int = 0
    overruns: int = 0
    overrun_ms_max: float = 0.0
    overrun_ms_total: float = 0.0
    tick_errors: int = 0
    tick_ms: list[float] = field(default_factory=list)
    avoid_tick_ms: list[float] = field(default_factory=list)     # ticks of the avoid phase (policy + MPC path)
    policy_ms: list[float] = field(default_factory=list)
    mpc_ms: list[float] = field(default_factory=list)
    policy_steps: int = 0
    policy_failures: int = 0
    mpc_fallbacks: int = 0
    rate_setpoints: int = 0
    position_setpoints: int = 0
    depth_frames: int = 0
    watchdogs: int = 0

    @staticmethod
    def percentile(values: list[float], q: float) -> float:
        return float(np.percentile(values, q)) if values else math.nan

    def as_dict(self) -> dict:
        p = self.percentile
        return {"ticks": self.ticks, "overruns": self.overruns, "overrun_ms_max": self.overrun_ms_max,
                "overrun_ms_total": self.overrun_ms_total, "tick_errors": self.tick_errors,
                "tick_ms_p50": p(self.tick_ms, 50), "tick_ms_p99": p(self.tick_ms, 99),
                "avoid_tick_ms_p50": p(self.avoid_tick_ms, 50), "avoid_tick_ms_p99": p(self.avoid_tick_ms, 99),
                "policy_ms_p50": p(self.policy_ms, 50), "policy_ms_p99": p(self.policy_ms, 99),
                "mpc_ms_p50": p(self.mpc_ms, 50), "mpc_ms_p99": p(self.mpc_ms, 99),
                "policy_steps": self.policy_steps, "policy_failures": self.policy_failures,
                "mpc_fallbacks": self.mpc_fallbacks, "rate_setpoints": self.rate_setpoints,
                "position_setpoints": self.position_setpoints, "depth_frames": self.depth_frames,
                "watchdogs": self.watchdogs}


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
                 notifier=None, auto_start: bool = True) -> None:
        goal = np.asarray(goal_enu_m, dtype=float).reshape(-1)
        if goal.shape != (3,) or not np.all(np.isfinite(goal)):
            raise ValueError(f"FlightLoop: goal_enu_m = {goal_enu_m!r}; expected three finite numbers (E, N, U) in metres")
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
        self.supervisor = Supervisor(cfg.safety, cfg.flight, goal, start_t_s=clock.now(), auto_start=auto_start)
        self.estimator = Estimator(cfg.estimator)
        self.stats = LoopStats()
        self._depth_spec = policy.depth_spec
        self._frame = None
        self._warm_intrinsics = None
        self._policy_ok = True
        self._mpc_ok = True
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
        t0 = time.perf_counter()
        now = self.clock.now()
        for tm in self.link.poll():
            self.estimator.update(tm)
            self.log.log_telemetry(tm)
            if tm.pos_valid and tm.pos_t_s != self._last_pos_t:
                self._last_pos_t = tm.pos_t_s
                if tm.pos_t_s - self._last_traj_t >= TRAJECTORY_PERIOD_S:
                    self._last_traj_t = tm.pos_t_s
                    self._traj_t.append(tm.pos_t_s)
                    self._traj_p.append(np.array(tm.pos_enu_m, dtype=float))
                    self._traj_v.append(np.array(tm.vel_enu_m_s, dtype=float))
        tm = self.link.telemetry
        if tm is not None and not self._streams_requested:
            self.link.request_telemetry_streams(TELEMETRY_STREAM_HZ)
            self._streams_requested = True
        frame = self.depth.latest()
        if frame is not None and frame is not self._frame:
            self._frame = frame
            self.stats.depth_frames += 1
            self.log.log_depth(frame)
            if self.phase == Phase.PREFLIGHT and frame.intrinsics != self._warm_intrinsics:
                self._warm_up_preprocessing(frame)
        if self._abort_reason is not None:
            self.supervisor.request_abort(self._abort_reason)
        command_error, self._command_error = self._command_error, None
        out = self.supervisor.step(SupervisorInputs(
            now_s=now, telemetry=tm, depth_t_s=None if self._frame is None else self._frame.stamp_s,
            policy_ok=self._policy_ok, mpc_ok=self._mpc_ok, command_error=command_error))
        for ev in out.events:
            self.log.log_event(ev)
            (log.info if ev.code in ("preflight_ok", "armed", "takeoff_done", "goal_reached", "stopped", "hover_done",
                                     "landed", "recovered") else log.warning)("%s", ev)
        if out.phase != self._phase:
            self._enter_phase(out.phase, now)
        self._execute(out.directive, now, tm)
        tick_ms = (time.perf_counter() - t0) * 1e3
        self.stats.ticks += 1
        self.stats.tick_ms.append(tick_ms)
        if out.directive.action == Action.POLICY:
            self.stats.avoid_tick_ms.append(tick_ms)
        self.log.log_loop_timing(now, tick_ms, overruns=self.stats.overruns)
        if now - self._last_link_stats >= LINK_STATS_PERIOD_S:
            self._last_link_stats = now
            self.log.log_link_stats(now, self.link.stats.as_dict())
        self._notify(now)
        return out

    def _warm_up_preprocessing(self, frame) -> None:
        """Build depth.py's per-intrinsics resampling plan on the ground (the first call costs about twice a
        later one), so the first avoid tick does not pay for it."""
        from mavrl_deploy.depth import preprocess_depth

        self._warm_intrinsics = frame.intrinsics
        try:
            preprocess_depth(frame.depth_mm, frame.intrinsics, spec=self._depth_spec)
        except ValueError as exc:
            log.warning("flight: depth frame %d unusable: %s", frame.seq, exc)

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
        from mavrl_deploy.mavlink_link import mavlink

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
        speed = self.cfg.flight.takeoff_speed_m_s
        z = min(float(target[2]), self._takeoff_z0 + speed * (now - self._takeoff_t0))
        vz = speed if z < target[2] else 0.0
        self._send_position(now, np.array([target[0], target[1], z]), np.array([0.0, 0.0, vz]), d.target_yaw_enu_rad)

    def _do_land(self, now: float, tm) -> None:
        from mavrl_deploy.mavlink_link import mavlink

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
        from mavrl_deploy.depth import camera_pose, preprocess_depth, relevel_depth
        from mavrl_deploy.policy import NonFiniteOutputError, PolicyInputError

        period = self.cfg.flight.policy_period_s
        self._next_policy_t = now + period if now - self._next_policy_t > period else self._next_policy_t + period
        frame = self._frame
        if frame is None:
            return
        t0 = time.perf_counter()
        try:
            est = self.estimator.state_at(frame.stamp_s)
        except EstimatorNotReady:
            return
        depth_mm = frame.depth_mm
        try:
            if self.cfg.policy.gravity_align:
                cam = self.cfg.camera
                _, q_cam = camera_pose(est.pos_enu_m, est.q_enu_flu, cam.position_body_m, cam.rpy_body_deg)
                depth_mm, _ = relevel_depth(depth_mm, frame.intrinsics, q_cam)
            image = preprocess_depth(depth_mm, frame.intrinsics, spec=self._depth_spec)
        except ValueError as exc:     # a frame of the wrong size or type: the camera is broken, not the loop
            log.warning("flight: depth frame %d unusable: %s", frame.seq, exc)
            self._policy_ok = False
            return
        x_t = compute_x_t_from_world_velocity(est.pos_enu_m, est.vel_enu_m_s, est.yaw_enu_rad, self.goal_enu_m)
        try:
            step = self.policy.step(image, x_t)
        except (NonFiniteOutputError, PolicyInputError) as exc:
            self.stats.policy_failures += 1
            if self._policy_ok:
                self.log.log_text(now, f"policy: {exc}", level=3)
            self._policy_ok = False
            self._action = PolicyAction(np.zeros(3), 0.0)
            return
        self._policy_ok = True
        self._action = step.action
        self.stats.policy_steps += 1
        self.stats.policy_ms.append((time.perf_counter() - t0) * 1e3)
        if self.cfg.logging.depth_rate_hz > 0:
            self.log.log_network_input(frame.stamp_s, image)
        if self.cfg.logging.recon_rate_hz > 0 and self.policy.has_decoder:
            try:
                r = self.policy.reconstruct(step.z_t)
                self.log.log_reconstruction(frame.stamp_s, np.stack([r.past_u8, r.current_u8, r.future_u8]))
            except Exception as exc:  # a decoder problem must not touch control: it is a log-only output
                log.warning("flight: reconstruction failed: %s", exc)
        self.log.log_state(est)
        self.log.log_observation(frame.stamp_s, x_t)
        self.log.log_action(frame.stamp_s, step.action, step.action_raw)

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
        from mavrl_deploy.mpc import MpcState

        if now >= self._next_policy_t:
            self._policy_step(now)
        try:
            est = self.estimator.state_at(now)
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
        sent = self.link.send_rate_thrust(cmd, climb_rate_m_s=climb)
        self.stats.mpc_ms.append((time.perf_counter() - t0) * 1e3)
        self.stats.rate_setpoints += int(sent)
        self.stats.mpc_fallbacks += int(res.used_fallback)
        self.log.log_mpc_result(now, res)
        self.log.log_setpoint(cmd, sent=sent)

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
        try:
            while True:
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
                self.clock.sleep_until(deadline)
        finally:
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
        for what, fn in (("depth source", self.depth.close), ("MAVLink link", self.link.close)):
            try:
                fn()
            except Exception as exc:  # release everything even if one part fails
                log.warning("flight: closing the %s failed: %s", what, exc)
        try:
            self.log.log_text(self.clock.now(), f"flight ended in {self.supervisor.phase.value}; "
                              + ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                                          for k, v in self.stats.as_dict().items()))
            self.log.close()
        except Exception as exc:
            log.warning("flight: closing the log failed: %s", exc)


__all__ = ["COMMANDING", "FlightLoop", "FlightResult", "LoopStats"]
