"""The avoid phase's control: the policy on the newest depth frame every policy period, the MPC every tick.

A policy step takes the newest frame the depth worker prepared (preprocessed, re-levelled when
policy.gravity_align, and encoded as it arrived when the policy has a `frame_encoder`: the VAE at 30 frames a
second on the worker's thread, so the step runs only the LSTM and the actor, `step_encoded`; the same graphs,
so the same numbers as `step`) and x_t (paper Eq. 4) from the estimated state AT THE IMAGE'S EXPOSURE TIME.
Every tick the MPC turns the latest action (speed-limited, guards.speed_limited_action, and capped toward an
obstacle by the proximity guard, guards.ProximityWatch) into body rates +
thrust from the state predicted to the command time, sent as SET_ATTITUDE_TARGET: by default as an attitude
target (`attitude_target.py`: the rates integrated over the autopilot's attitude loop time constant,
tilt-limited), so that the setpoint the autopilot keeps flying for COM_OF_LOSS_T after the link dies is a
bounded tilt; `mavlink.setpoint = "rates"` sends the body rates themselves. The LSTM memory and the MPC warm
start are reset whenever the avoid phase (re)starts, as every training episode started with zero memory.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from mavrl_deploy import frames
from mavrl_deploy.attitude_target import attitude_lead_s, attitude_target_enu_flu
from mavrl_deploy.config import DroneConfig
from mavrl_deploy.estimator import Estimator, EstimatorNotReady
from mavrl_deploy.flight.guards import DepthGuard, MpcFailureStreak, ProximityWatch, speed_limited_action
from mavrl_deploy.flight.ports import FlightLog, Link, Mpc, Policy
from mavrl_deploy.flight.schedule import PolicySchedule
from mavrl_deploy.flight.stats import LoopCounters
from mavrl_deploy.mpc.records import MpcState
from mavrl_deploy.observation import compute_x_t_from_world_velocity
from mavrl_deploy.policy import NonFiniteOutputError, PolicyInputError
from mavrl_deploy.records import PolicyAction, RateThrustCommand, StateEstimate, Telemetry
from mavrl_deploy.sensors.worker import DepthWorker

log = logging.getLogger(__name__)
# (the log writer's foxglove.Log level of a policy failure: WARNING)
_LOG_WARNING = 3
# ArduPilot's climb-rate field: metres per second per metre of altitude error, and the largest rate sent.
ALT_HOLD_GAIN_PER_S = 1.0
CLIMB_RATE_LIMIT_M_S = 1.0


class Pilot:
    def __init__(self, cfg: DroneConfig, link: Link, policy: Policy, mpc: Mpc, flight_log: FlightLog,
                 estimator: Estimator, depth: DepthWorker, depth_guard: DepthGuard, counters: LoopCounters,
                 period_s: float, proximity: ProximityWatch | None = None) -> None:
        self.cfg = cfg
        self.link = link
        self.policy = policy
        self.mpc = mpc
        self.log = flight_log
        self.estimator = estimator
        self.depth = depth
        self.depth_guard = depth_guard
        self.proximity = proximity
        self.counters = counters
        self.schedule = PolicySchedule(cfg.flight.policy_period_s)
        self.mpc_streak = MpcFailureStreak()
        self.policy_ok = True
        self.mpc_ok = True
        self.action = PolicyAction(np.zeros(3), 0.0)
        self._attitude_lead_s = attitude_lead_s(cfg.mavlink.attitude_p_per_s, period_s)
        self._max_tilt_rad = math.radians(cfg.airframe.max_tilt_deg)
        self._goal_up_m = math.nan          # the altitude the climb-rate field holds (the goal's)

    def restart(self, now: float) -> None:
        """A new episode: zero memory, no warm start, no action, the next step at once."""
        self.policy.reset()
        self.mpc.reset()
        self.action = PolicyAction(np.zeros(3), 0.0)
        self.schedule.restart(now)

    def step_if_due(self, now: float, goal_enu_m: np.ndarray) -> None:
        self._goal_up_m = float(goal_enu_m[2])
        if self.schedule.due(now):
            self._step(now, goal_enu_m)

    def _step(self, now: float, goal_enu_m: np.ndarray) -> None:
        self.schedule.advance(now)
        prepared = self.depth.prepared()        # preprocessed (and re-levelled) by the depth worker on arrival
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
            self.depth_guard.unusable(frame.seq, error)
            return
        if self.depth_guard.problem is not None:    # the newest frame is garbage (safety.depth_verdict): no step
            return
        x_t = compute_x_t_from_world_velocity(est.pos_enu_m, est.vel_enu_m_s, est.yaw_enu_rad, goal_enu_m)
        if prepared.encode_error is not None:   # the depth worker's encoder call failed on this frame
            self._failed(now, f"encoder: {prepared.encode_error}")
            return
        try:
            if prepared.z_vae is not None:      # encoded by the depth worker as the frame arrived
                step = self.policy.step_encoded(prepared.z_vae, x_t)
            else:
                step = self.policy.step(image, x_t)
        except (NonFiniteOutputError, PolicyInputError) as exc:
            self._failed(now, str(exc))
            return
        self.policy_ok = True
        self.action = step.action
        self.counters.policy_steps += 1
        self.counters.policy_ms.append((time.perf_counter() - t0) * 1e3)
        if self.cfg.logging.depth_rate_hz > 0:
            self.log.log_network_input(frame.stamp_s, image)
        if self.cfg.logging.recon_rate_hz > 0 and self.policy.has_decoder:
            # log-only: decoded on the log writer's thread when one is due (a decoder error is counted there)
            self.log.log_reconstruction(frame.stamp_s, lambda z=np.array(step.z_t, dtype=np.float32): self._decode(z))
        self.log.log_state(est)
        self.log.log_observation(frame.stamp_s, x_t)
        self.log.log_action(frame.stamp_s, step.action, step.action_raw)

    def _failed(self, now: float, why: str) -> None:
        """No action from this step: the supervisor sees policy_ok False and brakes (safety.py)."""
        self.counters.policy_failures += 1
        if self.policy_ok:
            self.log.log_text(now, f"policy: {why}", level=_LOG_WARNING)
        self.policy_ok = False
        self.action = PolicyAction(np.zeros(3), 0.0)

    def _decode(self, z_t: np.ndarray) -> np.ndarray:
        r = self.policy.reconstruct(z_t)
        return np.stack([r.past_u8, r.current_u8, r.future_u8])

    def fly(self, now: float, est: StateEstimate, tm: Telemetry | None) -> None:
        """One MPC tick on the latest action, sent as an attitude (or rate) target."""
        state = MpcState(est.pos_enu_m, est.vel_enu_m_s, est.q_enu_flu,
                         rates_flu_rad_s=None if tm is None else tm.rates_flu_rad_s)
        t0 = time.perf_counter()
        action = speed_limited_action(self.action, est, self.cfg.flight.max_speed_m_s)
        if self.proximity is not None:      # the proximity guard's cap toward an obstacle (guards.ProximityWatch)
            action = self.proximity.limited(action, est)
        res = self.mpc.solve(state, action, now)
        cmd = RateThrustCommand(res.command.rates_frd_rad_s, res.command.thrust_norm, now)
        self.mpc_ok = bool(np.all(np.isfinite(cmd.rates_frd_rad_s)) and math.isfinite(cmd.thrust_norm))
        dialect = self.link.dialect
        climb = self._climb_rate(est) if dialect.climb_rate_field else None
        q_sp = None
        if self.cfg.mavlink.setpoint == "attitude" and self.mpc_ok:
            tilt_rad = min(self._max_tilt_rad, math.radians(dialect.lean_limit_deg(self.link.param("ANGLE_MAX"))))
            q_sp = attitude_target_enu_flu(est.q_enu_flu, frames.rates_frd_to_flu(cmd.rates_frd_rad_s),
                                           self._attitude_lead_s, tilt_rad)
            sent = self.link.send_attitude_thrust(q_sp, cmd.thrust_norm, climb_rate_m_s=climb)
        else:
            sent = self.link.send_rate_thrust(cmd, climb_rate_m_s=climb)
        self.counters.mpc_ms.append((time.perf_counter() - t0) * 1e3)
        self.counters.rate_setpoints += int(sent)
        self.counters.mpc_fallbacks += int(res.used_fallback)
        self.mpc_streak.record(res.used_fallback, res.reason)
        self.log.log_mpc_result(now, res)
        self.log.log_setpoint(cmd, sent=sent, q_enu_flu=q_sp, thrust_field=dialect.thrust_field(cmd.thrust_norm, climb))

    def _climb_rate(self, est: StateEstimate) -> float:
        """ArduPilot's climb-rate thrust field: the policy's vertical intent over one policy period plus altitude
        feedback towards the goal's altitude (an open-loop climb rate would carry any vertical speed on)."""
        ff = float(self.action.accel_heading_m_s2[2]) * self.cfg.flight.policy_period_s
        err_m = self._goal_up_m - float(est.pos_enu_m[2]) if math.isfinite(self._goal_up_m) else 0.0
        return float(np.clip(ALT_HOLD_GAIN_PER_S * err_m + ff, -CLIMB_RATE_LIMIT_M_S, CLIMB_RATE_LIMIT_M_S))
