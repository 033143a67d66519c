"""The flight supervisor as pure logic: telemetry, depth age, network/MPC health and time in; a phase and what to command out.

Phases (nominal): preflight -> arm -> takeoff -> avoid -> goal_reached -> hover -> land -> done.
Failsafes, checked every step in this order (the first that fires wins):

| fault                                         | reaction                                             |
|-----------------------------------------------|------------------------------------------------------|
| telemetry older than telemetry_stale_s        | RELEASED: stop commanding; the autopilot's own       |
|                                               | offboard-loss failsafe takes over (PX4 COM_OF_LOSS_T)|
| mode switched away from OFFBOARD / GUIDED     | RELEASED at once: the pilot (or a failsafe) has it   |
| disarmed while we command                     | RELEASED                                             |
| battery below battery_low_v / _pct for        | LAND                                                 |
| battery_low_hold_s                            |                                                      |
| geofence breach (radius, max alt; min alt     | BRAKE, then LAND once stopped                        |
| while avoiding)                               |                                                      |
| non-finite MPC output, or the MPC solver      | BRAKE with the autopilot's position control, LAND    |
| failing tick after tick (`mpc_problem`)       | after brake_timeout_s                                |
| depth frame unusable (avoid): not uint16 z16  | BRAKE; resume after brake_recover_s of good frames,  |
| of its intrinsics' size, empty, intrinsics    | LAND after brake_timeout_s (and no take-off: a       |
| not finite or not the configured [camera]'s,  | preflight check)                                     |
| or fewer than depth_min_valid_fraction pixels |                                                      |
| in range                                      |                                                      |
| non-finite policy output (avoid)              | BRAKE                                                |
| the autopilot's local frame jumped (an EKF    | everything held in that frame (goal, fence origin,   |
| reset: `frame_shift_enu_m`)                   | hold points) moves with it; BRAKE in avoid/take-off, |
|                                               | resume after brake_recover_s                         |
| depth older than depth_stale_s (avoid)        | BRAKE; resume after brake_recover_s of health,       |
|                                               | LAND after brake_timeout_s                           |

Every phase change is a `SupervisorEvent` with a machine-readable code and a sentence of reason;
failing preflight checks are events too (from_phase == to_phase). `step()` never raises on any
input and never leaves ALLOWED_TRANSITIONS; RELEASED, DONE and ABORTED are final.

The supervisor decides *what* to command (`Directive`); flight.py decides *how* (MPC, position
target, or the autopilot's land mode) and feeds back the result (`command_error`).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np

from mavrl_deploy.config import FlightConfig, SafetyConfig

# MAV_STATE values that mean the autopilot itself is in trouble (MAVLink common.xml).
_MAV_STATE_CRITICAL_OR_WORSE = (5, 6, 7, 8)
# EXTENDED_SYS_STATE.landed_state values (MAV_LANDED_STATE).
_ON_GROUND, _UNDEFINED = 1, 0


class Phase(str, enum.Enum):
    PREFLIGHT = "preflight"
    ARM = "arm"
    TAKEOFF = "takeoff"
    AVOID = "avoid"
    GOAL_REACHED = "goal_reached"
    HOVER = "hover"
    BRAKE = "brake"
    LAND = "land"
    DONE = "done"            # landed and disarmed
    RELEASED = "released"    # we stopped commanding; the pilot or the autopilot's failsafe has the vehicle
    ABORTED = "aborted"      # never took off (preflight or arming failed, or abort requested on the ground)


TERMINAL = frozenset({Phase.DONE, Phase.RELEASED, Phase.ABORTED})
# Phases in which we stream setpoints in the companion mode.
COMMANDING = frozenset({Phase.TAKEOFF, Phase.AVOID, Phase.GOAL_REACHED, Phase.HOVER, Phase.BRAKE})

ALLOWED_TRANSITIONS = frozenset({
    (Phase.PREFLIGHT, Phase.ARM), (Phase.PREFLIGHT, Phase.ABORTED),
    (Phase.ARM, Phase.TAKEOFF), (Phase.ARM, Phase.ABORTED),
    (Phase.TAKEOFF, Phase.AVOID), (Phase.TAKEOFF, Phase.BRAKE), (Phase.TAKEOFF, Phase.LAND),
    (Phase.TAKEOFF, Phase.RELEASED),
    (Phase.AVOID, Phase.GOAL_REACHED), (Phase.AVOID, Phase.HOVER), (Phase.AVOID, Phase.BRAKE),
    (Phase.AVOID, Phase.LAND), (Phase.AVOID, Phase.RELEASED),
    (Phase.GOAL_REACHED, Phase.HOVER), (Phase.GOAL_REACHED, Phase.BRAKE), (Phase.GOAL_REACHED, Phase.LAND),
    (Phase.GOAL_REACHED, Phase.RELEASED),
    (Phase.HOVER, Phase.LAND), (Phase.HOVER, Phase.BRAKE), (Phase.HOVER, Phase.RELEASED),
    (Phase.BRAKE, Phase.AVOID), (Phase.BRAKE, Phase.TAKEOFF), (Phase.BRAKE, Phase.LAND), (Phase.BRAKE, Phase.RELEASED),
    (Phase.LAND, Phase.DONE), (Phase.LAND, Phase.RELEASED),
})


class Action(str, enum.Enum):
    """What the flight loop should command this tick."""

    NONE = "none"          # send no setpoints (heartbeat only)
    ARM = "arm"            # stream neutral setpoints, switch to the companion mode, then arm
    TAKEOFF = "takeoff"    # climb to target_pos_enu_m, yaw held at target_yaw_enu_rad
    POLICY = "policy"      # the policy flies towards goal_enu_m through the MPC
    BRAKE = "brake"        # kill the horizontal velocity, hold the altitude of target_pos_enu_m
    HOLD = "hold"          # hover at target_pos_enu_m
    LAND = "land"          # switch the autopilot to its land mode; stop streaming once it is accepted
    RELEASE = "release"    # stop sending setpoints now


@dataclass(frozen=True)
class Directive:
    action: Action
    target_pos_enu_m: np.ndarray | None = None
    target_yaw_enu_rad: float | None = None
    goal_enu_m: np.ndarray | None = None
    position_control: bool = False      # the MPC is unhealthy: fly TAKEOFF/BRAKE/HOLD with the autopilot's
    #                                     position controller (SET_POSITION_TARGET_LOCAL_NED) instead


@dataclass(frozen=True)
class SupervisorInputs:
    """One tick's view. `telemetry` is a mavlink.telemetry.Telemetry (or None before the first heartbeat);
    `depth_t_s` the exposure stamp of the newest depth frame (flight clock); `command_error` says
    why the autopilot refused a mode or arming command the flight loop sent for Action.ARM."""

    now_s: float
    telemetry: object | None
    depth_t_s: float | None = None
    policy_ok: bool = True
    mpc_ok: bool = True
    command_error: str | None = None
    depth_problem: str | None = None     # why the newest depth frame cannot be flown on (depth_frame_problem)
    frame_shift_enu_m: np.ndarray | None = None   # the autopilot's local frame moved by this since the last step
    mpc_problem: str | None = None        # the MPC solver keeps failing (the flight loop flew its fallback so far)
    #                                               (an EKF reset: estimator.Estimator.pop_reset_jump)


@dataclass(frozen=True)
class SupervisorEvent:
    t_s: float
    from_phase: Phase
    to_phase: Phase
    code: str               # machine-readable: "depth_stale", "geofence", "mode_changed", ...
    reason: str             # one sentence with the numbers

    @property
    def is_transition(self) -> bool:
        return self.from_phase != self.to_phase

    def __str__(self) -> str:
        arrow = f"{self.from_phase.value} -> {self.to_phase.value}" if self.is_transition else self.from_phase.value
        return f"[{self.t_s:.3f}] {arrow}: {self.code}: {self.reason}"


@dataclass(frozen=True)
class SupervisorOutput:
    phase: Phase
    directive: Directive
    events: tuple[SupervisorEvent, ...]     # what happened in this step


@dataclass(frozen=True)
class PreflightCheck:
    name: str
    ok: bool
    detail: str


def _name(value) -> str:
    return str(getattr(value, "name", value))


def _frozen(values) -> np.ndarray:
    """A read-only copy: directives hand these arrays to the flight loop."""
    a = np.array(values, dtype=float)
    a.flags.writeable = False
    return a


# --- depth frames -----------------------------------------------------------------------------------

# The valid-pixel count looks at every DEPTH_SAMPLE_STRIDE-th row and column (848x480 -> 25k pixels, ~30 us).
DEPTH_SAMPLE_STRIDE = 4


# A frame's intrinsics may differ this much from the configured camera's (relative focal length; principal point
# as a fraction of the image size): a unit's own calibration against a template, not another mode or camera.
INTRINSICS_TOLERANCE = 0.05


def _intrinsics_problem(intr, expected, scales: tuple[int, ...]) -> str | None:
    """Why a frame's intrinsics are not the configured camera's (at one of the decimation `scales`), or None."""
    k = (intr.width_px, intr.height_px, intr.fx_px, intr.fy_px, intr.cx_px, intr.cy_px)
    if not all(isinstance(v, (int, float, np.integer, np.floating)) and math.isfinite(v) for v in k):
        return f"intrinsics {k} are not all finite numbers"
    if min(intr.width_px, intr.height_px, intr.fx_px, intr.fy_px) <= 0:
        return f"intrinsics {k} have a non-positive size or focal length"
    if expected is None:
        return None
    tol = INTRINSICS_TOLERANCE
    for m in scales:
        if (abs(intr.width_px * m - expected.width_px) <= 4 * m and abs(intr.height_px * m - expected.height_px) <= 4 * m
                and abs(intr.fx_px * m - expected.fx_px) <= tol * expected.fx_px
                and abs(intr.fy_px * m - expected.fy_px) <= tol * expected.fy_px
                and abs(intr.cx_px * m - expected.cx_px) <= tol * expected.width_px
                and abs(intr.cy_px * m - expected.cy_px) <= tol * expected.height_px):
            return None
    at = "" if scales == (1,) else f" (or decimated by {', '.join(str(m) for m in scales if m != 1)})"
    return (f"{intr.width_px}x{intr.height_px} fx {intr.fx_px:.6g} fy {intr.fy_px:.6g} cx {intr.cx_px:.6g} "
            f"cy {intr.cy_px:.6g} is not the configured [camera] {expected.width_px}x{expected.height_px} fx "
            f"{expected.fx_px:.6g} fy {expected.fy_px:.6g} cx {expected.cx_px:.6g} cy {expected.cy_px:.6g}{at}")


def depth_frame_problem(frame, depth_min_m: float, depth_max_m: float, min_valid_fraction: float,
                        expected=None, scales: tuple[int, ...] = (1,)) -> str | None:
    """Why a DepthFrame cannot be flown on, or None if it can.

    Unusable: depth_mm not a 2-D uint16 z16 image (a float stream, NaN or not), intrinsics that are not finite
    and positive, an image not of its intrinsics' size or empty, intrinsics that are not the configured
    camera's (`expected`, a CameraIntrinsics, at one of the decimation factors `scales`; within
    INTRINSICS_TOLERANCE), or fewer than min_valid_fraction of its (sampled) pixels holding a depth within
    [depth_min_m, depth_max_m].
    Why the last: the network reads "no data" as far (depth.py's invalid = "far"), so a camera that returns
    all zeros (unplugged emitter, blinded, firmware fault) or only out-of-range values (a covered lens) would
    look like open space; a working D435i near the ground always sees some ground within range.
    """
    d = getattr(frame, "depth_mm", None)
    seq = getattr(frame, "seq", "?")
    if not isinstance(d, np.ndarray):
        return f"frame {seq}: depth_mm is a {type(d).__name__}, not an image"
    if d.dtype != np.uint16:
        bad = ""
        if d.dtype.kind in "fc":
            n = int(np.count_nonzero(~np.isfinite(d)))
            bad = f" with {n} non-finite pixels" if n else ""
        return f"frame {seq}: depth is {d.dtype}{bad}; expected uint16 z16 millimetres (0 = no data)"
    if d.ndim != 2:
        return f"frame {seq}: depth image {d.shape} is not 2-D"
    intr = getattr(frame, "intrinsics", None)
    if intr is None or not all(hasattr(intr, a) for a in ("width_px", "height_px", "fx_px", "fy_px", "cx_px", "cy_px")):
        return f"frame {seq}: no camera intrinsics"
    problem = _intrinsics_problem(intr, None, scales)
    if problem is not None:
        return f"frame {seq}: {problem}"
    want = (intr.height_px, intr.width_px)
    if d.shape != want:
        return f"frame {seq}: depth image {d.shape}; expected {want} from its intrinsics"
    if d.size == 0:
        return f"frame {seq}: depth image {d.shape} is empty"
    problem = _intrinsics_problem(intr, expected, scales)
    if problem is not None:
        return f"frame {seq}: {problem}"
    if min_valid_fraction <= 0.0:
        return None
    sample = d[::DEPTH_SAMPLE_STRIDE, ::DEPTH_SAMPLE_STRIDE]
    lo = max(1, int(math.ceil(depth_min_m * 1000.0)))
    hi = int(math.floor(depth_max_m * 1000.0))
    valid = np.count_nonzero((sample >= lo) & (sample <= hi)) / sample.size
    if valid < min_valid_fraction:
        zeros = np.count_nonzero(sample == 0) / sample.size
        return (f"frame {seq}: {valid:.1%} of pixels hold a depth in [{depth_min_m}, {depth_max_m}] m "
                f"(limit {min_valid_fraction:.1%}; {zeros:.0%} no data): the camera sees nothing usable")
    return None


# --- preflight --------------------------------------------------------------------------------------


def preflight_checks(inp: SupervisorInputs, safety: SafetyConfig, flight: FlightConfig,
                     goal_enu_m: np.ndarray) -> tuple[PreflightCheck, ...]:
    """Every check that must pass before arming, in one place."""
    tm = inp.telemetry
    now = inp.now_s
    checks: list[PreflightCheck] = []

    def add(name: str, ok: bool, detail: str) -> None:
        checks.append(PreflightCheck(name, bool(ok), detail))

    if tm is None:
        add("telemetry", False, "no autopilot heartbeat yet")
        return tuple(checks)
    age = tm.age_s(now)
    add("telemetry", age <= safety.telemetry_stale_s,
        f"position/attitude {age:.2f} s old (limit {safety.telemetry_stale_s} s)")
    pos_ok = tm.pos_valid and bool(np.all(np.isfinite(tm.pos_enu_m)))
    add("position", pos_ok, "local position valid" if pos_ok else "no finite LOCAL_POSITION_NED yet")
    add("home", tm.home_valid, "home position known" if tm.home_valid
        else "no HOME_POSITION yet (PX4 sends local position before its estimate is valid)")
    add("mode", tm.mode.autopilot in ("px4", "ardupilot"), f"autopilot {tm.autopilot}, mode {tm.mode.name}")
    add("autopilot_health", tm.system_status not in _MAV_STATE_CRITICAL_OR_WORSE,
        f"system_status {tm.system_status}")
    add("on_ground", int(tm.landed_state) in (_ON_GROUND, _UNDEFINED), f"landed_state {_name(tm.landed_state)}")
    add("disarmed", not tm.armed, "disarmed" if not tm.armed else "already armed: someone else is flying it")
    v, pct = tm.battery_v, tm.battery_pct
    if math.isnan(v) and math.isnan(pct):
        add("battery", False, "battery unknown (no SYS_STATUS voltage or charge)")
    else:
        low = (not math.isnan(v) and v < safety.battery_low_v) or (not math.isnan(pct) and pct < safety.battery_low_pct)
        add("battery", not low, f"{v:.2f} V, {pct:.0f} % (land below {safety.battery_low_v} V or {safety.battery_low_pct} %)")
    depth_age = math.inf if inp.depth_t_s is None else now - inp.depth_t_s
    add("depth", depth_age <= safety.depth_stale_s, f"newest depth frame {depth_age:.2f} s old "
        f"(limit {safety.depth_stale_s} s)")
    add("depth_valid", inp.depth_problem is None, "depth frame usable" if inp.depth_problem is None
        else inp.depth_problem)
    add("policy", inp.policy_ok, "policy output finite" if inp.policy_ok else "policy output not finite")
    add("mpc", inp.mpc_ok, "MPC output finite" if inp.mpc_ok else "MPC output not finite")
    alt_ok = safety.geofence_min_alt_m <= flight.mission_altitude_m <= safety.geofence_max_alt_m
    add("mission_altitude", alt_ok, f"mission altitude {flight.mission_altitude_m} m {'within' if alt_ok else 'OUTSIDE'} "
        f"the fence [{safety.geofence_min_alt_m}, {safety.geofence_max_alt_m}] m")
    goal = np.asarray(goal_enu_m, dtype=float)
    if pos_ok and goal.shape == (3,) and np.all(np.isfinite(goal)):
        d = float(np.linalg.norm(goal[:2] - tm.pos_enu_m[:2]))
        up = float(goal[2] - tm.pos_enu_m[2])
        in_fence = d <= safety.geofence_radius_m and safety.geofence_min_alt_m <= up <= safety.geofence_max_alt_m
        add("goal_in_fence", in_fence, f"goal {d:.1f} m away (fence {safety.geofence_radius_m} m), {up:.1f} m up "
            f"(fence [{safety.geofence_min_alt_m}, {safety.geofence_max_alt_m}] m): "
            f"{'inside' if in_fence else 'OUTSIDE'} the fence")
    else:
        add("goal_in_fence", False, f"goal {goal.tolist()} is not a finite (E, N, U) point or no position yet")
    return tuple(checks)


# --- the state machine ------------------------------------------------------------------------------


class Supervisor:
    """The flight's state machine. Call `step()` once per control tick with that tick's inputs."""

    def __init__(self, safety: SafetyConfig, flight: FlightConfig, goal_enu_m, start_t_s: float = 0.0,
                 auto_start: bool = False) -> None:
        self.safety = safety
        self.flight = flight
        self.goal_enu_m = _frozen(goal_enu_m)
        self.phase = Phase.PREFLIGHT
        self.events: list[SupervisorEvent] = []
        self._step_events: list[SupervisorEvent] = []
        self._now = start_t_s
        self._phase_t0 = start_t_s
        self._start_requested = auto_start
        self._abort_reason: str | None = None
        self._preflight_failing: tuple[str, ...] | None = None
        self.last_checks: tuple[PreflightCheck, ...] = ()
        self._origin: np.ndarray | None = None
        self._yaw: float | None = None
        self._takeoff_target: np.ndarray | None = None
        self._hold_pos: np.ndarray | None = None
        self._hold_yaw: float | None = None
        self._avoid_t0: float | None = None
        self._battery_low_since: float | None = None
        self._brake_then_land = False
        self._brake_resume: Phase = Phase.AVOID
        self._brake_entry: np.ndarray | None = None
        self._brake_stopped_at: np.ndarray | None = None
        self._brake_clear_since: float | None = None
        self._frame_reset: str | None = None

    # -- commands from outside ---------------------------------------------------------------------

    def request_start(self) -> None:
        """Arm and fly as soon as the preflight checks pass."""
        self._start_requested = True

    def request_abort(self, reason: str = "abort requested") -> None:
        """SIGTERM or the operator: land if flying, give up if still on the ground."""
        self._abort_reason = reason

    @property
    def origin_enu_m(self) -> np.ndarray | None:
        """Where the vehicle stood when the preflight passed: the geofence centre and altitude zero."""
        return self._origin

    # -- the step ----------------------------------------------------------------------------------

    def step(self, inp: SupervisorInputs) -> SupervisorOutput:
        self._step_events = []
        self._now = float(inp.now_s)
        try:
            self._shift_frame(inp.frame_shift_enu_m)
            if self.phase == Phase.PREFLIGHT:
                self._step_preflight(inp)
            elif self.phase == Phase.ARM:
                self._step_arm(inp)
            elif self.phase not in TERMINAL:
                self._step_airborne(inp)
        except Exception as exc:  # a supervisor bug must not kill the loop: hand the vehicle to the autopilot
            to = Phase.ABORTED if self.phase in (Phase.PREFLIGHT, Phase.ARM) else Phase.RELEASED
            self._event(to, "supervisor_error", f"internal error {type(exc).__name__}: {exc}; stopped commanding")
            self.phase = to
        return SupervisorOutput(self.phase, self._directive(inp), tuple(self._step_events))

    def _event(self, to_phase: Phase, code: str, reason: str) -> None:
        ev = SupervisorEvent(self._now, self.phase, to_phase, code, reason)
        self.events.append(ev)
        self._step_events.append(ev)

    def _go(self, to_phase: Phase, code: str, reason: str) -> None:
        if (self.phase, to_phase) not in ALLOWED_TRANSITIONS:
            raise AssertionError(f"supervisor bug: {self.phase.value} -> {to_phase.value} is not an allowed transition")
        self._event(to_phase, code, reason)
        self.phase = to_phase
        self._phase_t0 = self._now

    def _step_preflight(self, inp: SupervisorInputs) -> None:
        if self._abort_reason is not None:
            self._go(Phase.ABORTED, "abort_requested", f"{self._abort_reason} before take-off")
            return
        checks = preflight_checks(inp, self.safety, self.flight, self.goal_enu_m)
        self.last_checks = checks
        failing = tuple(c.name for c in checks if not c.ok)
        if failing != self._preflight_failing:
            self._preflight_failing = failing
            if failing:
                self._event(Phase.PREFLIGHT, "preflight_failed",
                            "; ".join(f"{c.name}: {c.detail}" for c in checks if not c.ok))
            else:
                self._event(Phase.PREFLIGHT, "preflight_ok", "all preflight checks pass")
        tm = inp.telemetry
        if not failing and self._start_requested:
            self._origin = _frozen(tm.pos_enu_m)
            self._yaw = float(tm.yaw_enu_rad)
            self._go(Phase.ARM, "preflight_ok", f"preflight passed at ENU {np.round(self._origin, 2).tolist()}; arming")
        elif self._now - self._phase_t0 > self.safety.preflight_timeout_s:
            detail = "; ".join(f"{c.name}: {c.detail}" for c in checks if not c.ok) or "start was never requested"
            self._go(Phase.ABORTED, "preflight_timeout",
                     f"preflight did not pass within {self.safety.preflight_timeout_s} s ({detail})")

    def _step_arm(self, inp: SupervisorInputs) -> None:
        tm = inp.telemetry
        if self._abort_reason is not None:
            self._go(Phase.ABORTED, "abort_requested", f"{self._abort_reason} while arming")
        elif inp.command_error:
            self._go(Phase.ABORTED, "command_rejected", f"the autopilot refused: {inp.command_error}")
        elif tm is None or tm.age_s(self._now) > self.safety.telemetry_stale_s:
            age = math.inf if tm is None else tm.age_s(self._now)
            self._go(Phase.ABORTED, "telemetry_stale", f"no telemetry for {age:.2f} s while arming")
        elif tm.armed and tm.mode.is_companion:
            self._takeoff_target = _frozen(self._origin + np.array([0.0, 0.0, self.flight.mission_altitude_m]))
            self._go(Phase.TAKEOFF, "armed", f"armed in {tm.mode.name}; climbing to "
                     f"{self.flight.mission_altitude_m} m")
        elif self._now - self._phase_t0 > self.safety.arm_timeout_s:
            self._go(Phase.ABORTED, "arm_timeout", f"not armed in the companion mode within {self.safety.arm_timeout_s} s "
                     f"(armed={tm.armed}, mode {tm.mode.name})")

    def _step_airborne(self, inp: SupervisorInputs) -> None:
        tm = inp.telemetry
        s = self.safety
        # 1. telemetry: without it we cannot fly; the autopilot's offboard-loss failsafe can.
        age = math.inf if tm is None else tm.age_s(self._now)
        if age > s.telemetry_stale_s:
            self._go(Phase.RELEASED, "telemetry_stale", f"no telemetry for {age:.2f} s (limit {s.telemetry_stale_s} s): "
                     "stopped commanding, the autopilot's own failsafe takes over")
            return
        # 2. the mode: a pilot switch (or an autopilot failsafe) ends our authority at once.
        allowed = tm.mode.is_companion or (self.phase == Phase.LAND and tm.mode.is_land)
        if not allowed:
            self._go(Phase.RELEASED, "mode_changed", f"the autopilot is in {tm.mode.name}, no longer in the companion "
                     "mode: the pilot or a failsafe took over; stopped commanding")
            return
        if not tm.armed:
            if self.phase == Phase.LAND:
                self._go(Phase.DONE, "landed", f"landed and disarmed ({_name(tm.landed_state)})")
            else:
                self._go(Phase.RELEASED, "disarmed", f"the vehicle disarmed during {self.phase.value}; stopped commanding")
            return
        if self.phase == Phase.LAND:
            return
        if self._abort_reason is not None:
            self._go(Phase.LAND, "abort_requested", f"{self._abort_reason}: landing")
            return
        # 3. battery, debounced: voltage sags under load.
        low = self._battery_low(tm)
        if low is None:
            self._battery_low_since = None
        else:
            self._battery_low_since = self._now if self._battery_low_since is None else self._battery_low_since
            if self._now - self._battery_low_since >= s.battery_low_hold_s:
                self._go(Phase.LAND, "low_battery", f"{low} for {self._now - self._battery_low_since:.1f} s: landing")
                return
        # 4. geofence: brake, then land.
        breach = self._geofence_breach(tm)
        if breach and not (self.phase == Phase.BRAKE and self._brake_then_land):
            self._enter_brake(tm, "geofence", f"geofence: {breach}; braking, then landing", then_land=True)
            return
        # 5. the autopilot's estimator reset its frame: the state we fly on just restarted; stop, then resume.
        reset, self._frame_reset = self._frame_reset, None
        if reset is not None:
            if self.phase in (Phase.AVOID, Phase.TAKEOFF):
                self._enter_brake(tm, "estimator_reset", f"{reset}; braking until the estimate settles", then_land=False)
                return
            self._event(self.phase, "estimator_reset", reset)
        # 6-7. faults of the networks and the camera.
        if self.phase in (Phase.AVOID, Phase.TAKEOFF):
            faults = self._faults(inp, self.phase)
            if faults:
                code, reason = faults[0]
                self._enter_brake(tm, code, reason, then_land=False)
                return
        getattr(self, f"_nominal_{self.phase.value}")(inp, tm)

    # -- nominal progress per phase ----------------------------------------------------------------

    def _nominal_takeoff(self, inp: SupervisorInputs, tm) -> None:
        err = abs(float(tm.pos_enu_m[2] - self._takeoff_target[2]))
        if err < self.safety.takeoff_tolerance_m:
            self._avoid_t0 = self._now
            self._go(Phase.AVOID, "takeoff_done", f"at {tm.pos_enu_m[2] - self._origin[2]:.2f} m above the origin; "
                     "the policy flies")
        elif self._now - self._phase_t0 > self.safety.takeoff_timeout_s:
            self._go(Phase.LAND, "takeoff_timeout", f"mission altitude not reached within {self.safety.takeoff_timeout_s} s "
                     f"({err:.2f} m short); landing")

    def _nominal_avoid(self, inp: SupervisorInputs, tm) -> None:
        d = float(np.linalg.norm(self.goal_enu_m[:2] - tm.pos_enu_m[:2]))
        if d < self.flight.goal_tolerance_m:
            self._set_hold(tm)
            self._go(Phase.GOAL_REACHED, "goal_reached", f"{d:.2f} m from the goal (tolerance "
                     f"{self.flight.goal_tolerance_m} m); braking")
        elif self._avoid_t0 is not None and self._now - self._avoid_t0 > self.flight.mission_timeout_s:
            self._set_hold(tm)
            self._go(Phase.HOVER, "mission_timeout", f"goal not reached within {self.flight.mission_timeout_s} s "
                     f"({d:.1f} m away); hovering, then landing")

    def _nominal_goal_reached(self, inp: SupervisorInputs, tm) -> None:
        speed = float(np.linalg.norm(tm.vel_enu_m_s[:2]))
        if speed < self.safety.brake_speed_m_s:
            self._set_hold(tm)
            self._go(Phase.HOVER, "stopped", f"stopped at the goal ({speed:.2f} m/s); hovering {self.safety.hover_s} s")

    def _nominal_hover(self, inp: SupervisorInputs, tm) -> None:
        if self._now - self._phase_t0 >= self.safety.hover_s:
            self._go(Phase.LAND, "hover_done", f"hovered {self.safety.hover_s} s; landing")

    def _nominal_brake(self, inp: SupervisorInputs, tm) -> None:
        s = self.safety
        speed = float(np.linalg.norm(tm.vel_enu_m_s[:2]))
        if self._brake_stopped_at is None and speed < s.brake_speed_m_s:
            self._brake_stopped_at = _frozen([tm.pos_enu_m[0], tm.pos_enu_m[1], self._brake_entry[2]])
        if self._brake_then_land:
            if self._brake_stopped_at is not None:
                self._go(Phase.LAND, "stopped", f"stopped ({speed:.2f} m/s) after the geofence breach; landing")
            elif self._now - self._phase_t0 > s.brake_timeout_s:
                self._go(Phase.LAND, "brake_timeout", f"still at {speed:.2f} m/s after {s.brake_timeout_s} s; landing")
            return
        faults = self._faults(inp, self._brake_resume)
        if faults:
            self._brake_clear_since = None
            if self._now - self._phase_t0 > s.brake_timeout_s:
                self._go(Phase.LAND, "brake_timeout", f"{faults[0][1]} for more than {s.brake_timeout_s} s; landing")
            return
        self._brake_clear_since = self._now if self._brake_clear_since is None else self._brake_clear_since
        if self._now - self._brake_clear_since >= s.brake_recover_s:
            self._go(self._brake_resume, "recovered", f"healthy again for {s.brake_recover_s} s; "
                     f"resuming {self._brake_resume.value}")

    # -- helpers -----------------------------------------------------------------------------------

    def _shift_frame(self, shift) -> None:
        """Move every point held in the autopilot's local frame by `shift` (ENU m): after an EKF reset the same
        place has new coordinates, and a goal or hold point left in the old ones would be flown to."""
        if shift is None:
            return
        d = np.asarray(shift, dtype=float).reshape(-1)
        if d.shape != (3,) or not np.all(np.isfinite(d)):
            return
        self.goal_enu_m = _frozen(self.goal_enu_m + d)
        for name in ("_origin", "_takeoff_target", "_hold_pos", "_brake_entry", "_brake_stopped_at"):
            p = getattr(self, name)
            if p is not None:
                setattr(self, name, _frozen(p + d))
        self._frame_reset = (f"the autopilot's position estimate jumped by {np.round(d, 2).tolist()} m "
                             f"({float(np.linalg.norm(d)):.2f} m, an EKF reset); goal, fence origin and hold points "
                             "moved with it")
        if self.phase in (Phase.PREFLIGHT, Phase.ARM, Phase.LAND) or self.phase in TERMINAL:
            self._event(self.phase, "estimator_reset", self._frame_reset)
            self._frame_reset = None

    def _faults(self, inp: SupervisorInputs, phase: Phase) -> list[tuple[str, str]]:
        """What stops `phase` (AVOID or TAKEOFF) from continuing, most severe first."""
        out = []
        if not inp.mpc_ok:
            out.append(("nonfinite_mpc", "the MPC output is not finite; braking with the autopilot's position control"))
        if inp.mpc_problem is not None:
            out.append(("mpc_failing", f"{inp.mpc_problem}; braking with the autopilot's position control"))
        if phase == Phase.AVOID:
            if inp.depth_problem is not None:
                out.append(("depth_invalid", f"the depth frame is unusable ({inp.depth_problem}); braking"))
            if not inp.policy_ok:
                out.append(("nonfinite_policy", "the policy output is not finite; braking"))
            depth_age = math.inf if inp.depth_t_s is None else self._now - inp.depth_t_s
            if depth_age > self.safety.depth_stale_s:
                out.append(("depth_stale", f"no depth frame for {depth_age:.2f} s (limit {self.safety.depth_stale_s} s); "
                            "braking to hover"))
        return out

    def _enter_brake(self, tm, code: str, reason: str, then_land: bool) -> None:
        if self.phase != Phase.BRAKE:
            self._brake_resume = self.phase if self.phase in (Phase.AVOID, Phase.TAKEOFF) else Phase.AVOID
            self._brake_entry = _frozen(tm.pos_enu_m)
            self._brake_stopped_at = None
            self._hold_yaw = float(tm.yaw_enu_rad)
        self._brake_then_land = then_land
        self._brake_clear_since = None
        if self.phase == Phase.BRAKE:      # escalation (a fence breach while braking): an event, same phase
            self._event(Phase.BRAKE, code, reason)
            self._phase_t0 = self._now
            return
        self._go(Phase.BRAKE, code, reason)

    def _set_hold(self, tm) -> None:
        self._hold_pos = _frozen(tm.pos_enu_m)
        self._hold_yaw = float(tm.yaw_enu_rad)

    def _battery_low(self, tm) -> str | None:
        s = self.safety
        if not math.isnan(tm.battery_v) and tm.battery_v < s.battery_low_v:
            return f"battery {tm.battery_v:.2f} V below {s.battery_low_v} V"
        if not math.isnan(tm.battery_pct) and tm.battery_pct < s.battery_low_pct:
            return f"battery {tm.battery_pct:.0f} % below {s.battery_low_pct} %"
        return None

    def _geofence_breach(self, tm) -> str | None:
        s = self.safety
        rel = np.asarray(tm.pos_enu_m, dtype=float) - self._origin
        d = float(np.linalg.norm(rel[:2]))
        if d > s.geofence_radius_m:
            return f"{d:.1f} m from the origin (radius {s.geofence_radius_m} m)"
        if rel[2] > s.geofence_max_alt_m:
            return f"{rel[2]:.1f} m above the origin (ceiling {s.geofence_max_alt_m} m)"
        if self.phase == Phase.AVOID and rel[2] < s.geofence_min_alt_m:
            return f"{rel[2]:.2f} m above the origin (floor {s.geofence_min_alt_m} m while avoiding)"
        return None

    def _directive(self, inp: SupervisorInputs) -> Directive:
        pc = not inp.mpc_ok or inp.mpc_problem is not None
        ph = self.phase
        if ph == Phase.ARM:
            return Directive(Action.ARM)
        if ph == Phase.TAKEOFF:
            return Directive(Action.TAKEOFF, self._takeoff_target, self._yaw, position_control=pc)
        if ph == Phase.AVOID:
            return Directive(Action.POLICY, goal_enu_m=self.goal_enu_m, position_control=pc)
        if ph == Phase.BRAKE:
            if self._brake_stopped_at is None:
                return Directive(Action.BRAKE, self._brake_entry, self._hold_yaw, position_control=pc)
            return Directive(Action.HOLD, self._brake_stopped_at, self._hold_yaw, position_control=pc)
        if ph in (Phase.GOAL_REACHED, Phase.HOVER):
            return Directive(Action.HOLD, self._hold_pos, self._hold_yaw, position_control=pc)
        if ph == Phase.LAND:
            return Directive(Action.LAND)
        if ph in (Phase.RELEASED, Phase.ABORTED):
            return Directive(Action.RELEASE)
        return Directive(Action.NONE)
