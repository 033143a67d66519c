"""Arm, take off, land (and the starved hold) as small state machines: `step()` once per tick of its phase.

- ARM (`ArmSequence`): the loop streams neutral rate setpoints (zero rates, zero thrust) every tick, because PX4
  refuses to arm in OFFBOARD until a setpoint stream exists ("after ~1.5 s of
  SET_ATTITUDE_TARGET setpoints, OFFBOARD is accepted", docs/px4.md); after ARM_STREAM_S the sequence sends DO_SET_MODE(companion
  mode), then ARM, as non-blocking commands. A rejection is returned as the supervisor's `command_error` (->
  ABORTED on the ground); a TEMPORARILY_REJECTED arm is retried ARM_RETRIES times, ARM_RETRY_S apart.
- TAKEOFF (`TakeoffRamp`): the autopilot's own position controller, the altitude target ramped at
  flight.takeoff_speed_m_s, the vehicle turned to face the goal. ArduPilot (`CommandedTakeoff`): GUIDED ignores
  position targets while landed, so on the ground GUIDED takes off on MAV_CMD_NAV_TAKEOFF and we send no target
  until it is off the ground (one sent before lift-off cancels ArduCopter's take-off), then the ramp turns it to
  face the goal on the way up; GUIDED_NOGPS climbs on a level
  attitude target with the climb rate in the thrust field (`LevelClimb`), slowing into the target altitude.
- LAND (`LandSequence`): DO_SET_MODE(land mode), holding where the landing began until the autopilot reports the
  land mode, then silence (the autopilot lands and disarms; the supervisor sees DONE); a refused request is
  logged and resent every LAND_RETRY_S.
- the starved hold (`StarvedHold`): brake on the position controller, then hold where the vehicle stopped.
- start = "pilot": STANDBY (`standby_setpoint`) holds wherever the vehicle is, the stream the autopilot needs to accept
  the pilot's switch to OFFBOARD / GUIDED (engage.py decides when it may go out); HAND_BACK (`HandBack`) holds the
  point it was given and requests the autopilot's hold mode (AUTO.LOITER / BRAKE), resent every LAND_RETRY_S until
  the mode leaves the companion mode. These are the only commands the pilot path ever sends, and only engaged.
Each returns the setpoint the loop streams this tick (a PositionTarget, or None); arm and land send their
commands on the link themselves.
"""

from __future__ import annotations

import enum
import logging
import math
from typing import NamedTuple

import numpy as np

from mavrl_deploy.flight.ports import Link, PendingCommand
from mavrl_deploy.mavlink.wire import mavlink
from mavrl_deploy.records import LandedState, PositionTarget, StateEstimate, Telemetry

log = logging.getLogger(__name__)

# PX4 needs a setpoint stream before it accepts OFFBOARD + arm (docs/px4.md: ~1.5 s).
ARM_STREAM_S = 1.5
# A TEMPORARILY_REJECTED arm (PX4: setpoints not fresh yet) is retried this often, this far apart.
ARM_RETRIES = 3
ARM_RETRY_S = 0.5
# GUIDED take-off: this far above where it began and no longer ON_GROUND, ArduCopter is off the ground.
LIFTED_OFF_M = 0.3
# GUIDED_NOGPS take-off: climb rate per metre below the target altitude (capped at flight.takeoff_speed_m_s).
TAKEOFF_ALT_GAIN_PER_S = 1.0
# A rejected land-mode request is resent after this long.
LAND_RETRY_S = 1.0
_TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
_ZERO3 = np.zeros(3)
_ZERO3.flags.writeable = False


class ArmState(enum.Enum):
    STREAMING = "streaming"        # setpoints only, until ARM_STREAM_S
    MODE_SENT = "mode_sent"        # DO_SET_MODE(companion) awaiting its ACK
    ARM_SENT = "arm_sent"          # ARM awaiting its ACK (or accepted: the supervisor sees the vehicle armed)
    RETRY_WAIT = "retry_wait"      # ARM temporarily rejected: resent at retry_t_s
    FAILED = "failed"              # refused: `error` says why


class ArmSequence:
    def __init__(self, start_s: float) -> None:
        self.state = ArmState.STREAMING
        self.start_s = start_s
        self.attempts = 0
        self.retry_t_s = math.inf
        self.error: str | None = None
        self._mode: PendingCommand | None = None
        self._arm: PendingCommand | None = None

    def step(self, now: float, telemetry: Telemetry | None, link: Link) -> str | None:
        """Advance; the autopilot's refusal (the supervisor's command_error) or None."""
        if self.state is ArmState.STREAMING:
            if now - self.start_s < ARM_STREAM_S:
                return None
            dialect = link.dialect
            self._mode = link.send_command(mavlink.MAV_CMD_DO_SET_MODE, dialect.mode_params(dialect.companion_mode),
                                           f"MAV_CMD_DO_SET_MODE({dialect.companion_mode})")
            self.state = ArmState.MODE_SENT
            return None
        if self.state is ArmState.MODE_SENT:
            if not self._mode.done:
                return None
            err = self._mode.error()
            if err is not None:
                return self._fail(str(err))
            self._send_arm(link)
            return None
        if self.state is ArmState.ARM_SENT:
            cmd = self._arm
            if not cmd.done or cmd.accepted:
                return None
            err = cmd.error()
            if cmd.result == _TEMPORARILY_REJECTED and self.attempts < ARM_RETRIES:
                self.retry_t_s = now + ARM_RETRY_S
                self.state = ArmState.RETRY_WAIT
                log.warning("flight: arming temporarily rejected (%s); retry %d of %d in %.1f s", err, self.attempts,
                            ARM_RETRIES - 1, ARM_RETRY_S)
                return None
            return None if err is None else self._fail(str(err))
        if self.state is ArmState.RETRY_WAIT:
            if now >= self.retry_t_s:
                self._send_arm(link)
            return None
        return self.error

    def _send_arm(self, link: Link) -> None:
        self.attempts += 1
        self.retry_t_s = math.inf
        self._arm = link.send_command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0.0), "MAV_CMD_COMPONENT_ARM_DISARM(arm)")
        self.state = ArmState.ARM_SENT

    def _fail(self, why: str) -> str:
        self.state = ArmState.FAILED
        self.error = why
        return why


class LevelClimb(NamedTuple):
    """A level attitude at a yaw with a climb rate (ArduPilot's climb-rate thrust field): GUIDED_NOGPS's
    take-off, and its every brake and hold (climb rate 0: ArduCopter holds the altitude)."""

    yaw_enu_rad: float
    climb_rate_m_s: float


class CommandedTakeoffState(enum.Enum):
    REQUESTING = "requesting"      # GUIDED on the ground: NAV_TAKEOFF not sent yet
    SENT = "sent"                  # NAV_TAKEOFF awaiting its ACK
    CLIMBING = "climbing"          # ArduCopter climbs on its own; we send nothing
    STREAMING = "streaming"        # airborne already (resumed after a brake) or GUIDED_NOGPS: we stream targets
    FAILED = "failed"


class CommandedTakeoff:
    """ArduCopter's take-off (see the module docstring); `step()` returns (what to stream or None, the autopilot's
    refusal or None)."""

    def __init__(self, takeoff: str, speed_m_s: float, goal_tolerance_m: float) -> None:
        self.takeoff = takeoff                      # the dialect's "nav_takeoff" or "climb_rate"
        self.speed_m_s = speed_m_s
        self.goal_tolerance_m = goal_tolerance_m
        self.state = CommandedTakeoffState.REQUESTING
        self.ramp = TakeoffRamp(speed_m_s, goal_tolerance_m)
        self._yaw: float | None = None
        self._z0 = 0.0
        self._cmd: PendingCommand | None = None

    def step(self, now: float, telemetry: Telemetry, link: Link, target_enu_m: np.ndarray,
             default_yaw_enu_rad: float | None, goal_enu_m: np.ndarray) -> tuple[PositionTarget | LevelClimb | None,
                                                                                 str | None]:
        target = np.asarray(target_enu_m, dtype=float)
        if self._yaw is None:
            yaw = goal_bearing(target, goal_enu_m, default_yaw_enu_rad, self.goal_tolerance_m)
            self._yaw = float(telemetry.yaw_enu_rad) if yaw is None else float(yaw)
        up_m = float(target[2]) - float(telemetry.pos_enu_m[2])
        if self.takeoff == "climb_rate":
            climb = float(np.clip(TAKEOFF_ALT_GAIN_PER_S * up_m, -self.speed_m_s, self.speed_m_s))
            return LevelClimb(self._yaw, climb), None
        if self.state is CommandedTakeoffState.REQUESTING:
            self._z0 = float(telemetry.pos_enu_m[2])
            if telemetry.landed_state != LandedState.ON_GROUND:
                self.state = CommandedTakeoffState.STREAMING      # in the air: GUIDED follows position targets
            else:
                home_z = float(telemetry.home_enu_m[2]) if telemetry.home_valid else float(telemetry.pos_enu_m[2])
                self._cmd = link.send_command(mavlink.MAV_CMD_NAV_TAKEOFF,
                                              (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(target[2]) - home_z),
                                              "MAV_CMD_NAV_TAKEOFF")
                self.state = CommandedTakeoffState.SENT
        if self.state is CommandedTakeoffState.SENT and self._cmd.done:
            err = self._cmd.error()
            if err is not None:
                self.state = CommandedTakeoffState.FAILED
                return None, str(err)
            self.state = CommandedTakeoffState.CLIMBING
        if (self.state is CommandedTakeoffState.CLIMBING and telemetry.landed_state != LandedState.ON_GROUND
                and float(telemetry.pos_enu_m[2]) - self._z0 >= LIFTED_OFF_M):
            # Off the ground (land_complete cleared): GUIDED follows position targets now, and the ramp's turn to
            # face the goal is what the policy was trained from (NAV_TAKEOFF keeps the heading it had).
            self.state = CommandedTakeoffState.STREAMING
        if self.state is CommandedTakeoffState.STREAMING:
            return self.ramp.step(now, telemetry, target, default_yaw_enu_rad, goal_enu_m), None
        return None, None


class TakeoffState(enum.Enum):
    CLIMBING = "climbing"          # the altitude target ramps up
    AT_ALTITUDE = "at_altitude"    # the ramp reached the target: held there until the supervisor moves on


class TakeoffRamp:
    """The climb from where the take-off began (or resumed after a brake) to the supervisor's target."""

    def __init__(self, speed_m_s: float, goal_tolerance_m: float) -> None:
        self.speed_m_s = speed_m_s
        self.goal_tolerance_m = goal_tolerance_m
        self.state = TakeoffState.CLIMBING
        self._t0: float | None = None
        self._z0 = 0.0
        self._yaw: float | None = None

    def step(self, now: float, telemetry: Telemetry, target_enu_m: np.ndarray, default_yaw_enu_rad: float | None,
             goal_enu_m: np.ndarray) -> PositionTarget:
        target = np.asarray(target_enu_m, dtype=float)
        if self._t0 is None:
            self._t0 = now
            self._z0 = float(telemetry.pos_enu_m[2])
            self._yaw = goal_bearing(target, goal_enu_m, default_yaw_enu_rad, self.goal_tolerance_m)
        z = min(float(target[2]), self._z0 + self.speed_m_s * (now - self._t0))
        self.state = TakeoffState.CLIMBING if z < target[2] else TakeoffState.AT_ALTITUDE
        vz = self.speed_m_s if self.state is TakeoffState.CLIMBING else 0.0
        return PositionTarget(np.array([target[0], target[1], z]), np.array([0.0, 0.0, vz]), self._yaw)


def goal_bearing(from_enu_m: np.ndarray, goal_enu_m: np.ndarray, default_yaw: float | None,
                 goal_tolerance_m: float) -> float | None:
    """Yaw facing the goal from a point: the policy was trained starting within +-45 deg of the goal's bearing
    (sim_bridge/env.py start_yaw_jitter_rad), so the take-off turns the vehicle towards it (PX4 yaws at its own
    rate while climbing); the supervisor's yaw when the goal is (nearly) overhead."""
    dx, dy = float(goal_enu_m[0] - from_enu_m[0]), float(goal_enu_m[1] - from_enu_m[1])
    if math.hypot(dx, dy) < 2.0 * goal_tolerance_m:
        return default_yaw
    return math.atan2(dy, dx)


class LandState(enum.Enum):
    REQUESTING = "requesting"      # no land request sent yet
    SENT = "sent"                  # DO_SET_MODE(land) awaiting its ACK
    RETRY_WAIT = "retry_wait"      # refused: resent at retry_t_s
    ACCEPTED = "accepted"          # the autopilot took it; we hold until it reports the land mode


class LandSequence:
    def __init__(self) -> None:
        self.state = LandState.REQUESTING
        self.attempts = 0
        self.retry_t_s = -math.inf
        self.hold_enu_m: np.ndarray | None = None
        self.hold_yaw_enu_rad: float | None = None
        self._cmd: PendingCommand | None = None

    def shift(self, jump_enu_m: np.ndarray) -> None:
        """The autopilot's local frame moved (an EKF reset): the hold point moves with it."""
        if self.hold_enu_m is not None:
            self.hold_enu_m = self.hold_enu_m + jump_enu_m

    def step(self, now: float, telemetry: Telemetry | None, link: Link) -> PositionTarget | None:
        if telemetry is not None and telemetry.mode.is_land:
            return None          # the autopilot lands; our setpoints would only be ignored
        if self.hold_enu_m is None and telemetry is not None:
            self.hold_enu_m = np.array(telemetry.pos_enu_m, dtype=float)
            self.hold_yaw_enu_rad = float(telemetry.yaw_enu_rad)
        if self.state is LandState.SENT and self._cmd.done:
            if self._cmd.accepted:
                self.state = LandState.ACCEPTED
            else:
                self.state = LandState.RETRY_WAIT
                log.warning("flight: land request %d failed (%s); retrying %s", self.attempts, self._cmd.error(),
                            "now" if now >= self.retry_t_s else f"in {self.retry_t_s - now:.1f} s")
        if self.state is LandState.REQUESTING or (self.state is LandState.RETRY_WAIT and now >= self.retry_t_s):
            dialect = link.dialect
            self._cmd = link.send_command(mavlink.MAV_CMD_DO_SET_MODE, dialect.mode_params(dialect.land_mode),
                                          f"MAV_CMD_DO_SET_MODE({dialect.land_mode})")
            self.attempts += 1
            self.retry_t_s = now + LAND_RETRY_S
            self.state = LandState.SENT
        if self.hold_enu_m is None:
            return None
        return PositionTarget(self.hold_enu_m, _ZERO3, self.hold_yaw_enu_rad)


def standby_setpoint(telemetry: Telemetry | None) -> PositionTarget | None:
    """Hold where the vehicle is, facing where it faces (None without a position: nothing to send)."""
    if telemetry is None or not telemetry.pos_valid or not np.all(np.isfinite(telemetry.pos_enu_m)):
        return None
    return PositionTarget(np.array(telemetry.pos_enu_m, dtype=float), _ZERO3, float(telemetry.yaw_enu_rad))


class HandBack:
    """The goal is flown: hold the given point and switch the autopilot to its hold mode (non-blocking)."""

    def __init__(self) -> None:
        self.attempts = 0
        self.retry_t_s = -math.inf
        self._cmd: PendingCommand | None = None

    def step(self, now: float, telemetry: Telemetry | None, link: Link) -> None:
        if telemetry is not None and not telemetry.mode.is_companion:
            return               # it holds; the supervisor sees the mode and goes to STANDBY
        if self._cmd is not None and self._cmd.done and not self._cmd.accepted:
            log.warning("flight: hand-back request %d failed (%s); retrying", self.attempts, self._cmd.error())
            self._cmd = None
        if self._cmd is None and now >= self.retry_t_s:
            dialect = link.dialect
            self._cmd = link.send_command(mavlink.MAV_CMD_DO_SET_MODE, dialect.mode_params(dialect.hold_mode),
                                          f"MAV_CMD_DO_SET_MODE({dialect.hold_mode})")
            self.attempts += 1
            self.retry_t_s = now + LAND_RETRY_S


class HoldState(enum.Enum):
    BRAKING = "braking"            # killing the horizontal velocity, the altitude held above the floor
    HOLDING = "holding"            # stopped: holding that point


class StarvedHold:
    """The avoid phase while the loop is starved: brake on the autopilot's position controller, then hold where it
    stopped; a new one for each starvation."""

    def __init__(self, brake_speed_m_s: float) -> None:
        self.brake_speed_m_s = brake_speed_m_s
        self.state = HoldState.BRAKING
        self._z: float | None = None
        self._yaw: float | None = None
        self._hold: np.ndarray | None = None

    def step(self, src: StateEstimate | Telemetry | None, floor_enu_m: float | None) -> PositionTarget:
        """src: the estimate at now, else the raw telemetry (None: brake on the autopilot's own estimate)."""
        if src is None:
            return PositionTarget(None, np.zeros(3), None)
        if self.state is HoldState.BRAKING:
            if self._z is None:
                z = float(src.pos_enu_m[2])
                self._z = z if floor_enu_m is None else max(z, floor_enu_m)
                self._yaw = float(src.yaw_enu_rad)
            if float(np.hypot(src.vel_enu_m_s[0], src.vel_enu_m_s[1])) >= self.brake_speed_m_s:
                vz = float(np.clip(1.0 * (self._z - float(src.pos_enu_m[2])), -1.0, 1.0))
                return PositionTarget(None, np.array([0.0, 0.0, vz]), self._yaw)
            self._hold = np.array([src.pos_enu_m[0], src.pos_enu_m[1], self._z], dtype=float)
            self.state = HoldState.HOLDING
        return PositionTarget(self._hold, np.zeros(3), self._yaw)
