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
- STANDBY (start = "pilot"): hold-where-you-are position setpoints while `standby_ok` (engage.py allows it), else
  nothing; HAND_BACK: the hold target and the request for the autopilot's hold mode (commander.HandBack).
- RELEASE / NONE: send nothing (the link's heartbeat goes on): the pilot or the autopilot's failsafe has it.
"""

from __future__ import annotations

import numpy as np

from mavrl_deploy.config import DroneConfig
from mavrl_deploy.flight.commander import (
    ArmSequence,
    CommandedTakeoff,
    HandBack,
    LandSequence,
    LevelClimb,
    StarvedHold,
    TakeoffRamp,
    standby_setpoint,
)
from mavrl_deploy.flight.pilot import Pilot
from mavrl_deploy.flight.ports import FlightLog, Link
from mavrl_deploy.flight.stats import LoopCounters
from mavrl_deploy.frames import quat_from_yaw_enu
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
        self.hand_back = HandBack()
        self.standby_ok = False                     # start = "pilot": engage.py allows the stand-by stream now
        self.starved_hold = StarvedHold(cfg.safety.brake_speed_m_s)
        self.command_error: str | None = None      # the autopilot's refusal, for the next supervisor step
        self._last_yaw_enu_rad = 0.0                # the yaw of the last level attitude (a hold with no telemetry)

    def _new_takeoff(self) -> TakeoffRamp | CommandedTakeoff:
        flight = self.cfg.flight
        dialect = self._dialect()
        if dialect is not None and dialect.takeoff != "position":
            return CommandedTakeoff(dialect.takeoff, flight.takeoff_speed_m_s, flight.goal_tolerance_m)
        return TakeoffRamp(flight.takeoff_speed_m_s, flight.goal_tolerance_m)

    def _dialect(self):
        """The link's dialect, None before the autopilot's heartbeat chose it."""
        try:
            return self.link.dialect
        except Exception:  # noqa: BLE001 - MavlinkError before the heartbeat: no dialect yet
            return None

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
        elif phase in (Phase.HOVER, Phase.STANDBY):
            self.hand_back = HandBack()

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
                self.send_position(now, PositionTarget(est.pos_enu_m, np.zeros(3), est.yaw_enu_rad), tm)
            else:
                self.pilot.fly(now, est, tm)
        elif a == Action.BRAKE_IN_PLACE:
            self.pilot.step_if_due(now, goal_enu_m)
            self.send_position(now, PositionTarget(None, np.zeros(3), None), tm)
        elif a == Action.STARVED_HOLD:
            self.counters.starved_ticks += 1
            self.send_position(now, self.starved_hold.step(est if est is not None else tm, d.floor_enu_m), tm)
        elif a == Action.TAKEOFF:
            if isinstance(self.takeoff, CommandedTakeoff):
                sp, error = self.takeoff.step(now, tm, self.link, d.target_pos_enu_m, d.target_yaw_enu_rad, goal_enu_m)
                if error is not None:
                    self.command_error = error
                if isinstance(sp, LevelClimb):
                    self.send_level_climb(now, sp)
                elif sp is not None:
                    self.send_position(now, sp, tm)
            else:
                self.send_position(now, self.takeoff.step(now, tm, d.target_pos_enu_m, d.target_yaw_enu_rad,
                                                          goal_enu_m), tm)
        elif a == Action.BRAKE:
            if d.probe_policy:
                self.pilot.step_if_due(now, goal_enu_m)
            z = float(d.target_pos_enu_m[2]) if d.target_pos_enu_m is not None else float(tm.pos_enu_m[2])
            vz = float(np.clip(1.0 * (_above(z, d.floor_enu_m) - float(tm.pos_enu_m[2])), -1.0, 1.0))
            self.send_position(now, PositionTarget(None, np.array([0.0, 0.0, vz]), d.target_yaw_enu_rad), tm)
        elif a == Action.HOLD:
            if d.probe_policy:
                self.pilot.step_if_due(now, goal_enu_m)
            target = np.array(d.target_pos_enu_m, dtype=float)
            target[2] = _above(target[2], d.floor_enu_m)
            self.send_position(now, PositionTarget(target, np.zeros(3), d.target_yaw_enu_rad), tm)
        elif a == Action.LAND:
            hold = self.land.step(now, tm, self.link)
            if hold is not None:
                self.send_position(now, hold, tm)
        elif a == Action.STANDBY:
            self.send_standby(now, tm)
        elif a == Action.HAND_BACK:
            target = np.array(d.target_pos_enu_m, dtype=float)
            target[2] = _above(target[2], d.floor_enu_m)
            self.send_position(now, PositionTarget(target, np.zeros(3), d.target_yaw_enu_rad), tm)
            self.hand_back.step(now, tm, self.link)
        # Action.RELEASE / NONE: nothing is sent; the heartbeat goes on in link.poll().

    def send_standby(self, now: float, tm: Telemetry | None) -> None:
        """The stand-by stream (hold where the vehicle is), only while engage.py allows it."""
        sp = standby_setpoint(tm) if self.standby_ok else None
        if sp is not None:
            self.send_position(now, sp, tm)

    def send_position(self, now: float, sp: PositionTarget, tm: Telemetry | None = None) -> None:
        """A brake or hold on the autopilot's position controller; where the companion mode follows no position
        target (ArduPilot GUIDED_NOGPS) a level attitude at its yaw (else the vehicle's) with zero climb rate."""
        if not self.link.dialect.follows_position_targets:
            yaw = sp.yaw_enu_rad if sp.yaw_enu_rad is not None else (
                float(tm.yaw_enu_rad) if tm is not None else self._last_yaw_enu_rad)
            self.send_level_climb(now, LevelClimb(float(yaw), 0.0))
            return
        sent = self.link.send_position_target(pos_enu_m=sp.pos_enu_m, vel_enu_m_s=sp.vel_enu_m_s, yaw_enu_rad=sp.yaw_enu_rad)
        self.counters.position_setpoints += int(sent)
        self.log.log_position_setpoint(now, sp.pos_enu_m, sp.vel_enu_m_s, sp.yaw_enu_rad, sent=sent)

    def send_level_climb(self, now: float, sp: LevelClimb) -> None:
        """SET_ATTITUDE_TARGET: level at sp's yaw, the climb rate in the thrust field (hover thrust where the
        autopilot reads thrust as thrust), logged with the thrust field sent."""
        self._last_yaw_enu_rad = sp.yaw_enu_rad
        q = quat_from_yaw_enu(sp.yaw_enu_rad)
        hover = self.cfg.airframe.hover_thrust
        sent = self.link.send_attitude_thrust(q, hover, climb_rate_m_s=sp.climb_rate_m_s)
        self.counters.rate_setpoints += int(sent)
        self.log.log_setpoint(RateThrustCommand(np.zeros(3), hover, now), sent=sent,
                              thrust_field=self.link.dialect.thrust_field(hover, sp.climb_rate_m_s), q_enu_flu=q)


def _above(z_enu_m: float, floor_enu_m: float | None) -> float:
    return float(z_enu_m) if floor_enu_m is None else max(float(z_enu_m), floor_enu_m)
