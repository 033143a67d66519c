"""The loop's own health measurements, the supervisor's inputs: depth verdict, MPC failure streak, starvation,
the proximity guard.

The laws (what counts as late telemetry, an unusable frame, a failing solver, a floor, a starved loop long enough
to land) are the supervisor's (safety.py: its failsafe table); these classes keep the running state they are
measured from (a bad spell's first frame, a streak, a window of deadline misses) and hand the supervisor one
value per tick. `speed_limited_action` is the hard speed limit applied to the policy's action before the MPC.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math

import numpy as np

from mavrl_deploy.config import DroneConfig, FlightConfig
from mavrl_deploy.depth_checks import depth_verdict
from mavrl_deploy.records import CameraIntrinsics, DepthFrame, Phase, PolicyAction, StateEstimate, Telemetry

log = logging.getLogger(__name__)

# Braking deceleration used to push back when the hard speed limit is exceeded (m/s^2).
SPEED_LIMIT_DECEL_M_S2 = 2.0


class DepthGuard:
    """The newest frame's verdict (safety.depth_verdict), kept until the next frame; warned once per bad spell.

    A frame the depth worker could not preprocess (wrong size or type: the camera is broken, not the loop) is a
    problem too, reported by the policy step that met it (`unusable`)."""

    def __init__(self, cfg: DroneConfig) -> None:
        self.camera = cfg.camera
        self.safety = cfg.safety
        # every frame's size and intrinsics must be the configured camera's (RealSense decimation divides them)
        decimated = cfg.camera.model == "d435i" and cfg.realsense.decimation
        self.expected = CameraIntrinsics.from_config(cfg.camera)
        self.scales = (cfg.realsense.decimation_magnitude,) if decimated else (1,)
        self.problem: str | None = None

    def on_frame(self, frame: DepthFrame, phase: Phase, telemetry: Telemetry | None) -> None:
        problem = depth_verdict(frame, phase, telemetry, self.camera, self.safety, self.expected, self.scales)
        if problem is not None and self.problem is None:     # once per bad spell, not per frame
            log.warning("flight: depth unusable: %s", problem)
        self.problem = problem

    def unusable(self, seq: int, error: str) -> None:
        log.warning("flight: depth frame %d unusable: %s", seq, error)
        self.problem = error


class ProximityWatch:
    """The proximity guard in the loop (proximity_guard.py, `safety.proximity_guard`): every new frame with the
    camera's pose at its exposure, then per tick the stricter verdict of the commanded velocity (the estimate's
    plus the action's acceleration over one policy period) and the velocity itself. `capping` is true while a
    spell of capping lasts (it ends after CAP_SPELL_END_S uncapped), so the loop notes each spell once."""

    CAP_SPELL_END_S = 0.5

    def __init__(self, cfg: DroneConfig) -> None:
        from mavrl_deploy.proximity_guard import GuardParams, ProximityGuard

        self.enabled = bool(cfg.safety.proximity_guard)
        self.camera = cfg.camera
        self.params = GuardParams.from_config(cfg)
        self.guard = ProximityGuard(self.params)
        self.period_s = cfg.flight.policy_period_s
        self.verdict = None
        self.caps = 0              # ticks whose action was capped
        self.brakes = 0            # ticks that asked the supervisor to brake
        self._last_cap_s = -math.inf
        self.capping = False

    def on_frame(self, frame: DepthFrame, est: StateEstimate | None, ground_z_m: float) -> None:
        if not self.enabled or est is None:
            return
        from mavrl_deploy.depth import camera_pose

        cam_pos, q_cam = camera_pose(est.pos_enu_m, est.q_enu_flu, self.camera.position_body_m, self.camera.rpy_body_deg)
        self.guard.on_frame(frame.depth_mm, frame.intrinsics, cam_pos, q_cam, frame.stamp_s, ground_z_m)

    def check(self, now: float, est: StateEstimate | None, action: PolicyAction | None):
        """The verdict for this tick (None: off, or no estimate); the capping spell's state follows it."""
        if not self.enabled or est is None:
            self.verdict = None
            return None
        v_est = np.array(est.vel_enu_m_s, dtype=float)
        v = v_est.copy()
        verdict = None
        if action is not None:
            c, s = math.cos(est.yaw_enu_rad), math.sin(est.yaw_enu_rad)
            a = action.accel_heading_m_s2
            v[:2] += np.array([c * a[0] - s * a[1], s * a[0] + c * a[1]]) * self.period_s
            verdict = self.guard.check(est.pos_enu_m, v)
        # the motion itself too (the commanded one leads it; a brake or a drift does not follow it): the stricter
        moving = self.guard.check(est.pos_enu_m, v_est)
        if verdict is None or (moving.brake is not None and verdict.brake is None) or \
                (verdict.brake is None and moving.speed_m_s - moving.limit_m_s > verdict.speed_m_s - verdict.limit_m_s):
            verdict = moving
        self.verdict = verdict
        if self.verdict.capped:
            self.caps += 1
            self._last_cap_s = now
        self.brakes += int(self.verdict.brake is not None)
        return self.verdict

    def new_cap_spell(self, now: float) -> bool:
        """True on the first capped tick of a spell (the loop notes it)."""
        capped = self.verdict is not None and self.verdict.capped
        if capped and not self.capping:
            self.capping = True
            return True
        if self.capping and not capped and now - self._last_cap_s > self.CAP_SPELL_END_S:
            self.capping = False
        return False

    def cap_note(self) -> str:
        """The loop's note for a capping spell's first tick: what is capped, to what, and any turn."""
        v = self.verdict
        what = {"depth": "an obstacle", "unknown": "a no-data region where the ground should show",
                "memory": "an obstacle seen a moment ago"}[v.kind]
        turn = ("" if v.guide_enu is None else
                f"; turning {abs(v.guide_angle_deg):.0f} deg {'left' if v.guide_angle_deg > 0 else 'right'} "
                f"toward a freer direction ({v.guide_limit_m_s:.2f} m/s)")
        return (f"proximity guard: capping the speed toward {what} {v.distance_m:.2f} m ahead to {v.limit_m_s:.2f} m/s "
                f"(commanded {v.speed_m_s:.2f} m/s){turn}")

    def limited(self, action: PolicyAction, est: StateEstimate) -> PolicyAction:
        """The action with the guard's cap toward the obstacle (unchanged when nothing is capped)."""
        from mavrl_deploy.proximity_guard import guided_action, proximity_limited_action

        v = self.verdict
        if v is None or not v.capped:
            return action
        acc, decel = action.accel_heading_m_s2, self.params.decel_m_s2
        if v.guide_enu is not None:     # turned toward the freer direction, then capped along that one
            acc = guided_action(acc, est.yaw_enu_rad, est.vel_enu_m_s, v, self.period_s, decel)
            v = dataclasses.replace(v, limit_m_s=v.guide_limit_m_s, direction_enu=v.guide_enu)
        acc = proximity_limited_action(acc, est.yaw_enu_rad, est.vel_enu_m_s, v, decel)
        return PolicyAction(acc, action.yaw_rate_rad_s)


class MpcFailureStreak:
    """MPC solver failures in a row (its fallback flew them). A deadline miss is the loop's load, not the solver:
    it resets the streak, as a good solve does."""

    def __init__(self) -> None:
        self.ticks = 0
        self.last_reason = ""

    def record(self, used_fallback: bool, reason: str) -> None:
        if used_fallback and reason != "deadline":
            self.ticks += 1
            self.last_reason = reason
        else:
            self.ticks = 0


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

    @property
    def starved_since_s(self) -> float | None:
        """The supervisor's input: since when the loop is starved, None while it is not."""
        return self.since_s if self.starved else None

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


def speed_limited_action(action: PolicyAction, est: StateEstimate, max_speed_m_s: float) -> PolicyAction:
    """The policy's action with the hard horizontal speed limit enforced: above max_speed_m_s the acceleration
    along the velocity becomes a SPEED_LIMIT_DECEL_M_S2 brake (the other components are kept)."""
    v = est.vel_enu_m_s[:2]
    speed = float(np.hypot(v[0], v[1]))
    if speed <= max_speed_m_s:
        return action
    yaw = est.yaw_enu_rad
    c, s = math.cos(yaw), math.sin(yaw)
    v_h = np.array([c * v[0] + s * v[1], -s * v[0] + c * v[1]]) / speed   # unit velocity, heading frame
    acc = np.array(action.accel_heading_m_s2, dtype=float)
    along = float(acc[:2] @ v_h)
    acc[:2] += (-SPEED_LIMIT_DECEL_M_S2 - along) * v_h
    return PolicyAction(acc, action.yaw_rate_rad_s)
