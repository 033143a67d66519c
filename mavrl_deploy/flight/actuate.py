"""Executing the supervisor's directive (safety.Action) for one tick: what goes to the autopilot, and how.

- ARM: neutral rate setpoints every tick, and the arm sequence (commander.ArmSequence).
- TAKEOFF / HOLD / BRAKE / STARVED_HOLD / BRAKE_IN_PLACE: SET_POSITION_TARGET_LOCAL_NED, the autopilot's own
  position controller (our choice: it is the controller the autopilot's failsafes use too, and it needs no
  model of ours). BRAKE commands zero horizontal velocity and climbs back to the directive's altitude (never
  below its floor); HOLD a position and yaw. With `probe_policy` the policy keeps being stepped at its rate
  while braking, so the supervisor can see it healthy again.
- POLICY: the pilot (pilot.py): the policy at its period, the MPC every tick; with `position_control` (the MPC is
  unhealthy) a hold at the estimated position instead.
- LAND: the land sequence (commander.LandSequence).
- RELEASE / NONE: send nothing (the link's heartbeat goes on): the pilot or the autopilot's failsafe has it.
"""

from __future__ import annotations

import numpy as np

from mavrl_deploy.config import DroneConfig
from mavrl_deploy.flight.commander import ArmSequence, LandSequence, StarvedHold, TakeoffRamp
from mavrl_deploy.flight.pilot import Pilot
from mavrl_deploy.flight.ports import FlightLog, Link
from mavrl_deploy.flight.stats import LoopCounters
from mavrl_deploy.records import Phase, PositionTarget, RateThrustCommand, StateEstimate, Telemetry
from mavrl_deploy.supervisor_io import Action, Directive


class Actuator:
    def __init__(self, cfg: DroneConfig, link: Link, flight_log: FlightLog, pilot: Pilot, counters: LoopCounters) -> None:
        self.cfg = cfg
        self.link = link
        self.log = flight_log
        self.pilot = pilot
        self.counters = counters
        self.arm: ArmSequence | None = None
        self.takeoff = self._new_takeoff()
        self.land = LandSequence()
        self.starved_hold = StarvedHold(cfg.safety.brake_speed_m_s)
        self.command_error: str | None = None      # the autopilot's refusal, for the next supervisor step

    def _new_takeoff(self) -> TakeoffRamp:
        return TakeoffRamp(self.cfg.flight.takeoff_speed_m_s, self.cfg.flight.goal_tolerance_m)

    def enter_phase(self, phase: Phase, now: float) -> None:
        """Each phase's sequence starts from its beginning."""
        if phase == Phase.AVOID:
            self.pilot.restart(now)
            self.pilot.policy_ok = True
        elif phase == Phase.ARM:
            self.arm = ArmSequence(now)
        elif phase == Phase.TAKEOFF:
            self.takeoff = self._new_takeoff()
        elif phase == Phase.LAND:
            self.land = LandSequence()

    def new_starvation(self) -> None:
        self.starved_hold = StarvedHold(self.cfg.safety.brake_speed_m_s)

    def pop_command_error(self) -> str | None:
        err, self.command_error = self.command_error, None
        return err

    def execute(self, d: Directive, now: float, tm: Telemetry | None, est: StateEstimate | None,
                goal_enu_m: np.ndarray) -> None:
        a = d.action
        if a == Action.ARM:
            neutral = RateThrustCommand(np.zeros(3), 0.0, now)
            sent = self.link.send_rate_thrust(neutral)
            self.counters.rate_setpoints += int(sent)
            self.log.log_setpoint(neutral, sent=sent)
            if self.arm is None:
                self.arm = ArmSequence(now)
            error = self.arm.step(now, tm, self.link)
            if error is not None:
                self.command_error = error
        elif a == Action.POLICY:
            self.pilot.step_if_due(now, goal_enu_m)
            if d.position_control:
                self.send_position(now, PositionTarget(est.pos_enu_m, np.zeros(3), est.yaw_enu_rad))
            else:
                self.pilot.fly(now, est, tm)
        elif a == Action.BRAKE_IN_PLACE:
            self.pilot.step_if_due(now, goal_enu_m)
            self.send_position(now, PositionTarget(None, np.zeros(3), None))
        elif a == Action.STARVED_HOLD:
            self.counters.starved_ticks += 1
            self.send_position(now, self.starved_hold.step(est if est is not None else tm, d.floor_enu_m))
        elif a == Action.TAKEOFF:
            self.send_position(now, self.takeoff.step(now, tm, d.target_pos_enu_m, d.target_yaw_enu_rad, goal_enu_m))
        elif a == Action.BRAKE:
            if d.probe_policy:
                self.pilot.step_if_due(now, goal_enu_m)
            z = float(d.target_pos_enu_m[2]) if d.target_pos_enu_m is not None else float(tm.pos_enu_m[2])
            vz = float(np.clip(1.0 * (_above(z, d.floor_enu_m) - float(tm.pos_enu_m[2])), -1.0, 1.0))
            self.send_position(now, PositionTarget(None, np.array([0.0, 0.0, vz]), d.target_yaw_enu_rad))
        elif a == Action.HOLD:
            if d.probe_policy:
                self.pilot.step_if_due(now, goal_enu_m)
            target = np.array(d.target_pos_enu_m, dtype=float)
            target[2] = _above(target[2], d.floor_enu_m)
            self.send_position(now, PositionTarget(target, np.zeros(3), d.target_yaw_enu_rad))
        elif a == Action.LAND:
            hold = self.land.step(now, tm, self.link)
            if hold is not None:
                self.send_position(now, hold)
        # Action.RELEASE / NONE: nothing is sent; the heartbeat goes on in link.poll().

    def send_position(self, now: float, sp: PositionTarget) -> None:
        sent = self.link.send_position_target(pos_enu_m=sp.pos_enu_m, vel_enu_m_s=sp.vel_enu_m_s, yaw_enu_rad=sp.yaw_enu_rad)
        self.counters.position_setpoints += int(sent)
        self.log.log_position_setpoint(now, sp.pos_enu_m, sp.vel_enu_m_s, sp.yaw_enu_rad, sent=sent)


def _above(z_enu_m: float, floor_enu_m: float | None) -> float:
    return float(z_enu_m) if floor_enu_m is None else max(float(z_enu_m), floor_enu_m)
