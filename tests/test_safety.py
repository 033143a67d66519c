"""safety.py: every transition of the supervisor, each failsafe triggered by its fault, the preflight checks
one by one, and a randomised sweep that the machine never leaves its transition table or raises."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mavrl_deploy import frames
from mavrl_deploy.config import FlightConfig, SafetyConfig
from mavrl_deploy.mavlink.modes import LandedState, decode_mode
from mavrl_deploy.mavlink.telemetry import Telemetry
from mavrl_deploy.preflight import preflight_checks
from mavrl_deploy.records import Phase
from mavrl_deploy.safety import Supervisor
from mavrl_deploy.supervisor_io import ALLOWED_TRANSITIONS, TERMINAL, Action, SupervisorInputs

SAFETY = SafetyConfig()
FLIGHT = FlightConfig(start="auto")      # these tests fly the arm / take-off / land sequence
GOAL = np.array([20.0, 0.0, 2.5])
DT = 0.02
LOITER = decode_mode("px4", (4 << 16) | (3 << 24))
OFFBOARD = decode_mode("px4", 6 << 16)
POSCTL = decode_mode("px4", 3 << 16)
AUTO_LAND = decode_mode("px4", (4 << 16) | (6 << 24))


@dataclass
class World:
    """The vehicle as the supervisor sees it; each field is what a Telemetry snapshot would carry."""

    t: float = 100.0
    pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    yaw: float = 0.0
    armed: bool = False
    mode: object = LOITER
    landed: LandedState = LandedState.ON_GROUND
    battery_v: float = 16.0
    battery_pct: float = 90.0
    home_valid: bool = True
    system_status: int = 3
    telemetry_age: float = 0.0
    depth_age: float | None = 0.02
    policy_ok: bool = True
    mpc_ok: bool = True
    command_error: str | None = None
    no_telemetry: bool = False

    def telemetry(self) -> Telemetry | None:
        if self.no_telemetry:
            return None
        ts = self.t - self.telemetry_age
        return Telemetry(t_s=ts, recv_t_s=ts, stamp_boot_s=ts, pos_t_s=ts, att_t_s=ts, pos_enu_m=self.pos.copy(),
                         vel_enu_m_s=self.vel.copy(), q_enu_flu=frames.quat_from_yaw_enu(self.yaw),
                         rates_flu_rad_s=np.zeros(3), armed=self.armed, mode=self.mode, landed_state=self.landed,
                         system_status=self.system_status, battery_v=self.battery_v, battery_pct=self.battery_pct,
                         home_valid=self.home_valid, home_enu_m=np.zeros(3) if self.home_valid else np.full(3, np.nan),
                         autopilot="px4")

    def inputs(self) -> SupervisorInputs:
        depth_t = None if self.depth_age is None else self.t - self.depth_age
        return SupervisorInputs(self.t, self.telemetry(), depth_t, self.policy_ok, self.mpc_ok, self.command_error)


class Harness:
    def __init__(self, safety: SafetyConfig = SAFETY, flight: FlightConfig = FLIGHT, goal=GOAL) -> None:
        self.w = World()
        self.sup = Supervisor(safety, flight, goal, start_t_s=self.w.t)
        self.out = None

    def step(self, n: int = 1, dt: float = DT):
        for _ in range(n):
            self.w.t += dt
            self.out = self.sup.step(self.w.inputs())
        return self.out

    def run_until(self, phase: Phase, max_s: float = 60.0):
        t_end = self.w.t + max_s
        while self.sup.phase != phase and self.w.t < t_end:
            self.step()
        assert self.sup.phase == phase, f"stuck in {self.sup.phase}; events: {[str(e) for e in self.sup.events]}"
        return self.out

    def codes(self) -> list[str]:
        return [e.code for e in self.sup.events if e.is_transition]

    def to_avoid(self) -> None:
        self.sup.request_start()
        self.run_until(Phase.ARM, 1.0)
        self.w.armed, self.w.mode = True, OFFBOARD
        out = self.run_until(Phase.TAKEOFF, 1.0)
        self.w.landed = LandedState.IN_AIR
        self.w.pos = out.directive.target_pos_enu_m.copy()
        self.run_until(Phase.AVOID, 1.0)
        self.w.pos = np.array([5.0, 0.0, 2.5])
        self.w.vel = np.array([3.0, 0.0, 0.0])


# --- the nominal mission ------------------------------------------------------------------------------


def test_nominal_mission_every_phase_in_order():
    h = Harness()
    h.w.home_valid = False
    out = h.step()
    assert out.phase == Phase.PREFLIGHT and out.directive.action == Action.NONE
    assert out.events and out.events[0].code == "preflight_failed" and "home" in out.events[0].reason
    h.w.home_valid = True
    assert h.step().events[0].code == "preflight_ok" and h.sup.phase == Phase.PREFLIGHT, "waits for start"
    h.sup.request_start()
    out = h.step()
    assert out.phase == Phase.ARM and out.directive.action == Action.ARM
    h.w.armed = True                                            # armed but not yet in OFFBOARD: keep waiting
    assert h.step().phase == Phase.ARM
    h.w.mode = OFFBOARD
    out = h.step()
    assert out.phase == Phase.TAKEOFF and out.directive.action == Action.TAKEOFF
    np.testing.assert_allclose(out.directive.target_pos_enu_m, [0.0, 0.0, FLIGHT.mission_altitude_m])
    assert out.directive.target_yaw_enu_rad == pytest.approx(0.0)
    h.w.landed = LandedState.IN_AIR
    h.w.pos = np.array([0.0, 0.0, 2.4])
    out = h.step()
    assert out.phase == Phase.AVOID and out.directive.action == Action.POLICY
    np.testing.assert_allclose(out.directive.goal_enu_m, GOAL)
    h.w.pos, h.w.vel = np.array([19.5, 0.2, 2.5]), np.array([3.0, 0.0, 0.0])
    out = h.step()
    assert out.phase == Phase.GOAL_REACHED and out.directive.action == Action.HOLD
    h.w.vel = np.array([0.1, 0.0, 0.0])
    assert h.step().phase == Phase.HOVER
    h.step(int(SAFETY.hover_s / DT) - 2)
    assert h.sup.phase == Phase.HOVER
    out = h.step(3)
    assert out.phase == Phase.LAND and out.directive.action == Action.LAND
    h.w.mode, h.w.landed = AUTO_LAND, LandedState.LANDING      # the autopilot's land mode is ours
    assert h.step().phase == Phase.LAND
    h.w.landed, h.w.armed = LandedState.ON_GROUND, False
    out = h.step()
    assert out.phase == Phase.DONE and out.directive.action == Action.NONE
    assert h.codes() == ["preflight_ok", "armed", "takeoff_done", "goal_reached", "stopped", "hover_done", "landed"]
    assert all(e.reason for e in h.sup.events)


# --- failsafes ---------------------------------------------------------------------------------------


def test_stale_depth_brakes_then_recovers():
    h = Harness()
    h.to_avoid()
    h.w.depth_age = SAFETY.depth_stale_s + 0.05
    out = h.step()
    assert out.phase == Phase.BRAKE and out.directive.action == Action.BRAKE and out.events[0].code == "depth_stale"
    assert out.directive.target_pos_enu_m[2] == pytest.approx(2.5), "braking holds the altitude"
    h.w.vel = np.array([0.1, 0.0, 0.0])
    out = h.step()
    assert out.directive.action == Action.HOLD, "stopped: hover where it stopped"
    h.w.depth_age = 0.02
    h.step(int(SAFETY.brake_recover_s / DT) - 2)
    assert h.sup.phase == Phase.BRAKE
    out = h.step(5)
    assert out.phase == Phase.AVOID and h.codes()[-1] == "recovered"


def test_depth_flicker_does_not_resume_early():
    h = Harness()
    h.to_avoid()
    h.w.depth_age = None                                        # camera gone
    h.step()
    h.w.depth_age = 0.02
    h.step(int(0.5 * SAFETY.brake_recover_s / DT))
    h.w.depth_age = 1.0                                         # stalls again: the recovery clock restarts
    h.step()
    h.w.depth_age = 0.02
    h.step(int(0.9 * SAFETY.brake_recover_s / DT))
    assert h.sup.phase == Phase.BRAKE


def test_persistent_fault_lands_after_brake_timeout():
    h = Harness()
    h.to_avoid()
    h.w.depth_age = 5.0
    h.step()
    h.step(int(SAFETY.brake_timeout_s / DT) + 2)
    assert h.sup.phase == Phase.LAND and h.codes()[-1] == "brake_timeout"


def test_stale_telemetry_releases_and_stays_released():
    h = Harness()
    h.to_avoid()
    h.w.telemetry_age = SAFETY.telemetry_stale_s + 0.01
    out = h.step()
    assert out.phase == Phase.RELEASED and out.directive.action == Action.RELEASE
    assert "autopilot's own failsafe" in out.events[0].reason
    h.w.telemetry_age = 0.0
    assert h.step(10).phase == Phase.RELEASED, "released is final"
    h2 = Harness()
    h2.to_avoid()
    h2.w.no_telemetry = True
    assert h2.step().phase == Phase.RELEASED


@pytest.mark.parametrize("what,code,position_control", [("policy", "nonfinite_policy", False),
                                                        ("mpc", "nonfinite_mpc", True)])
def test_nonfinite_outputs_brake(what, code, position_control):
    h = Harness()
    h.to_avoid()
    setattr(h.w, f"{what}_ok", False)
    out = h.step()
    assert out.phase == Phase.BRAKE and out.events[0].code == code
    assert out.directive.position_control == position_control
    setattr(h.w, f"{what}_ok", True)
    h.step(int(SAFETY.brake_recover_s / DT) + 2)
    assert h.sup.phase == Phase.AVOID


def test_mpc_failure_during_takeoff_brakes_and_resumes_takeoff():
    h = Harness()
    h.sup.request_start()
    h.run_until(Phase.ARM, 1.0)
    h.w.armed, h.w.mode = True, OFFBOARD
    h.run_until(Phase.TAKEOFF, 1.0)
    h.w.mpc_ok = False
    out = h.step()
    assert out.phase == Phase.BRAKE and out.directive.position_control
    h.w.mpc_ok = True
    h.step(int(SAFETY.brake_recover_s / DT) + 2)
    assert h.sup.phase == Phase.TAKEOFF and h.codes()[-1] == "recovered"


@pytest.mark.parametrize("pos,needle", [((101.0, 0.0, 2.5), "radius"), ((5.0, 0.0, 20.5), "ceiling"),
                                        ((5.0, 0.0, 0.1), "floor")])
def test_geofence_breach_brakes_then_lands(pos, needle):
    h = Harness()
    h.to_avoid()
    h.w.pos = np.array(pos)
    out = h.step()
    assert out.phase == Phase.BRAKE and out.events[0].code == "geofence" and needle in out.events[0].reason
    assert h.step().phase == Phase.BRAKE, "still moving at 3 m/s"
    h.w.vel = np.zeros(3)
    h.w.pos = np.array([5.0, 0.0, 2.5])                         # back inside: it lands anyway
    assert h.step().phase == Phase.LAND and h.codes()[-1] == "stopped"


def test_geofence_breach_lands_even_if_it_never_stops():
    h = Harness()
    h.to_avoid()
    h.w.pos = np.array([101.0, 0.0, 2.5])
    h.step(int(SAFETY.brake_timeout_s / DT) + 3)
    assert h.sup.phase == Phase.LAND and h.codes()[-1] == "brake_timeout"


def test_geofence_during_depth_brake_escalates_to_land():
    h = Harness()
    h.to_avoid()
    h.w.depth_age = 1.0
    h.step()
    h.w.pos = np.array([101.0, 0.0, 2.5])
    out = h.step()
    assert out.phase == Phase.BRAKE and out.events and out.events[0].code == "geofence"
    h.w.vel = np.zeros(3)
    h.w.depth_age = 0.02
    assert h.step().phase == Phase.LAND


@pytest.mark.parametrize("phase", [Phase.TAKEOFF, Phase.AVOID, Phase.GOAL_REACHED, Phase.HOVER, Phase.BRAKE])
def test_pilot_mode_switch_releases_at_once(phase):
    h = Harness()
    h.to_avoid()
    if phase == Phase.TAKEOFF:
        h = Harness()
        h.sup.request_start()
        h.run_until(Phase.ARM, 1.0)
        h.w.armed, h.w.mode = True, OFFBOARD
        h.run_until(Phase.TAKEOFF, 1.0)
    elif phase == Phase.GOAL_REACHED:
        h.w.pos = GOAL.copy()
        h.run_until(Phase.GOAL_REACHED, 1.0)
    elif phase == Phase.HOVER:
        h.w.pos, h.w.vel = GOAL.copy(), np.zeros(3)
        h.run_until(Phase.HOVER, 1.0)
    elif phase == Phase.BRAKE:
        h.w.depth_age = 1.0
        h.run_until(Phase.BRAKE, 1.0)
    h.w.mode = POSCTL
    out = h.step()
    assert out.phase == Phase.RELEASED and out.directive.action == Action.RELEASE
    assert out.events[0].code == "mode_changed" and "POSCTL" in out.events[0].reason


def test_mode_switch_during_land_releases_but_land_mode_is_fine():
    h = Harness()
    h.to_avoid()
    h.sup.request_abort("SIGTERM")
    assert h.step().phase == Phase.LAND and h.codes()[-1] == "abort_requested"
    h.w.mode = AUTO_LAND
    assert h.step(5).phase == Phase.LAND
    h.w.mode = POSCTL
    assert h.step().phase == Phase.RELEASED


def test_low_battery_lands_after_hold_time_only():
    h = Harness()
    h.to_avoid()
    h.w.battery_v = SAFETY.battery_low_v - 0.3                   # a sag under load
    h.step(int(0.5 * SAFETY.battery_low_hold_s / DT))
    h.w.battery_v = 16.0
    h.step()
    assert h.sup.phase == Phase.AVOID
    h.w.battery_pct = SAFETY.battery_low_pct - 1
    h.step(int(SAFETY.battery_low_hold_s / DT) + 2)
    assert h.sup.phase == Phase.LAND and h.codes()[-1] == "low_battery" and "%" in h.sup.events[-1].reason
    h.w.depth_age = 9.0                                         # once landing, other faults do not interfere
    assert h.step(10).phase == Phase.LAND


def test_disarm_in_the_air_releases():
    h = Harness()
    h.to_avoid()
    h.w.armed = False
    assert h.step().phase == Phase.RELEASED and h.codes()[-1] == "disarmed"


def test_telemetry_beats_mode_beats_battery():
    h = Harness()
    h.to_avoid()
    h.w.telemetry_age, h.w.mode, h.w.battery_v, h.w.depth_age = 1.0, POSCTL, 10.0, 5.0
    assert h.step().events[0].code == "telemetry_stale"
    h = Harness()
    h.to_avoid()
    h.w.mode, h.w.depth_age = POSCTL, 5.0
    assert h.step().events[0].code == "mode_changed"


def test_mission_and_takeoff_timeouts():
    h = Harness()
    h.to_avoid()
    h.step(int(FLIGHT.mission_timeout_s / DT) + 5, dt=DT)
    assert h.sup.phase in (Phase.HOVER, Phase.LAND) and "mission_timeout" in h.codes()
    h = Harness()
    h.sup.request_start()
    h.run_until(Phase.ARM, 1.0)
    h.w.armed, h.w.mode = True, OFFBOARD
    h.run_until(Phase.TAKEOFF, 1.0)
    h.step(int(SAFETY.takeoff_timeout_s / 0.1) + 2, dt=0.1)
    assert h.sup.phase == Phase.LAND and h.codes()[-1] == "takeoff_timeout"


# --- arming and preflight --------------------------------------------------------------------------


def test_rejected_arming_aborts_with_the_autopilots_reason():
    h = Harness()
    h.sup.request_start()
    h.run_until(Phase.ARM, 1.0)
    h.w.command_error = "MAV_CMD_COMPONENT_ARM_DISARM(arm) rejected by the autopilot: MAV_RESULT_TEMPORARILY_REJECTED"
    out = h.step()
    assert out.phase == Phase.ABORTED and out.directive.action == Action.RELEASE
    assert "TEMPORARILY_REJECTED" in out.events[0].reason and h.codes()[-1] == "command_rejected"


def test_arm_timeout_and_preflight_timeout_abort():
    h = Harness()
    h.sup.request_start()
    h.run_until(Phase.ARM, 1.0)
    h.step(int(SAFETY.arm_timeout_s / 0.1) + 2, dt=0.1)
    assert h.sup.phase == Phase.ABORTED and h.codes()[-1] == "arm_timeout"
    h = Harness()
    h.sup.request_start()
    h.w.depth_age = None
    h.step(int(SAFETY.preflight_timeout_s / 0.5) + 2, dt=0.5)
    assert h.sup.phase == Phase.ABORTED and "depth" in h.sup.events[-1].reason


def test_abort_on_the_ground():
    h = Harness()
    h.sup.request_abort("operator")
    assert h.step().phase == Phase.ABORTED


def _check(world: World, goal=GOAL) -> dict:
    return {c.name: c for c in preflight_checks(world.inputs(), SAFETY, FLIGHT, goal)}


def test_preflight_all_pass_on_a_healthy_vehicle():
    checks = _check(World())
    assert all(c.ok for c in checks.values()), [c for c in checks.values() if not c.ok]


@pytest.mark.parametrize("change,name", [
    (dict(no_telemetry=True), "telemetry"),
    (dict(telemetry_age=1.0), "telemetry"),
    (dict(home_valid=False), "home"),
    (dict(landed=LandedState.IN_AIR), "on_ground"),
    (dict(armed=True), "disarmed"),
    (dict(battery_v=13.0), "battery"),
    (dict(battery_v=math.nan, battery_pct=10.0), "battery"),
    (dict(battery_v=math.nan, battery_pct=math.nan), "battery"),
    (dict(depth_age=None), "depth"),
    (dict(depth_age=0.5), "depth"),
    (dict(policy_ok=False), "policy"),
    (dict(mpc_ok=False), "mpc"),
    (dict(system_status=5), "autopilot_health"),
    (dict(mode=decode_mode("unknown", 0)), "mode"),
])
def test_each_preflight_check_fails_alone(change, name):
    checks = _check(replace(World(), **change))
    assert not checks[name].ok and checks[name].detail
    assert all(c.ok for n, c in checks.items() if n != name), [c for c in checks.values() if not c.ok]


@pytest.mark.parametrize("goal", [np.array([150.0, 0.0, 2.5]), np.array([10.0, 0.0, 30.0]), np.array([np.nan, 0, 0])])
def test_goal_outside_the_fence_fails_preflight(goal):
    assert not _check(World(), goal)["goal_in_fence"].ok


def test_mission_altitude_outside_the_fence_fails_preflight():
    checks = {c.name: c for c in preflight_checks(World().inputs(), SAFETY, replace(FLIGHT, mission_altitude_m=25.0), GOAL)}
    assert not checks["mission_altitude"].ok


# --- a randomised sweep: the machine stays in its table and never raises -----------------------------

_MODES = [OFFBOARD, OFFBOARD, OFFBOARD, POSCTL, AUTO_LAND, LOITER]


_KINDS = ["ok", "ok", "ok", "telemetry", "mode", "armed", "disarmed", "battery", "fence", "depth", "policy", "mpc",
          "goal", "stop", "climb", "error", "abort", "start", "landed"]
# Most scripts start with a take-off so that the airborne phases are explored too.
_TAKEOFF = [("start", 0.02), ("ok", 0.02), ("armed", 0.02), ("climb", 0.02), ("ok", 0.02)]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.booleans(), st.lists(st.tuples(st.sampled_from(_KINDS), st.floats(0.01, 3.0)), min_size=5, max_size=80))
def test_random_inputs_stay_in_the_transition_table(take_off, script):
    h = Harness()
    for kind, dt in (_TAKEOFF if take_off else []) + script:
        w = replace(h.w, telemetry_age=0.0, depth_age=0.02, policy_ok=True, mpc_ok=True, command_error=None)
        if kind == "telemetry":
            w.telemetry_age = 1.0
        elif kind == "mode":
            w.mode = _MODES[int(dt * 100) % len(_MODES)]
        elif kind == "armed":
            w.armed, w.mode = True, OFFBOARD
        elif kind == "disarmed":
            w.armed = False
        elif kind == "battery":
            w.battery_v = 12.0
        elif kind == "fence":
            w.pos = np.array([500.0, 0.0, 2.5])
        elif kind == "depth":
            w.depth_age = None
        elif kind in ("policy", "mpc"):
            setattr(w, f"{kind}_ok", False)
        elif kind == "goal":
            w.pos = GOAL.copy()
        elif kind == "stop":
            w.vel = np.zeros(3)
        elif kind == "climb":
            w.pos = np.array([w.pos[0], w.pos[1], FLIGHT.mission_altitude_m])
        elif kind == "error":
            w.command_error = "rejected"
        elif kind == "abort":
            h.sup.request_abort()
        elif kind == "start":
            h.sup.request_start()
        elif kind == "landed":
            w.landed, w.armed = LandedState.ON_GROUND, False
        h.w = w
        before = h.sup.phase
        out = h.step(1, dt)
        assert out.phase == h.sup.phase
        if before in TERMINAL:
            assert out.phase == before
        elif out.phase != before:
            assert (before, out.phase) in ALLOWED_TRANSITIONS
            assert out.events and out.events[-1].to_phase == out.phase and out.events[-1].reason
    assert not [e for e in h.sup.events if e.code == "supervisor_error"]


# --- every edge of the transition table, each by the fault that takes it --------------------------------


def _reach(h: Harness, phase: Phase) -> None:
    if phase == Phase.PREFLIGHT:
        return
    if phase == Phase.ARM:
        h.sup.request_start()
        h.run_until(Phase.ARM, 1.0)
        return
    if phase == Phase.TAKEOFF:
        _reach(h, Phase.ARM)
        h.w.armed, h.w.mode = True, OFFBOARD
        h.run_until(Phase.TAKEOFF, 1.0)
        h.w.landed = LandedState.IN_AIR
        return
    h.to_avoid()
    if phase == Phase.GOAL_REACHED:
        h.w.pos = GOAL.copy()
        h.run_until(Phase.GOAL_REACHED, 1.0)
    elif phase == Phase.HOVER:
        h.w.pos, h.w.vel = GOAL.copy(), np.zeros(3)
        h.run_until(Phase.HOVER, 1.0)
    elif phase == Phase.BRAKE:
        h.w.depth_age = 1.0
        h.run_until(Phase.BRAKE, 1.0)
    elif phase == Phase.LAND:
        h.sup.request_abort()
        h.run_until(Phase.LAND, 1.0)


def _fault(kind: str):
    def apply(h: Harness) -> None:
        w = h.w
        if kind == "start":
            h.sup.request_start()
        elif kind == "armed":
            w.armed, w.mode = True, OFFBOARD
        elif kind == "climb":
            w.pos = np.array([0.0, 0.0, FLIGHT.mission_altitude_m])
        elif kind == "abort":
            h.sup.request_abort("test")
        elif kind == "reject":
            w.command_error = "refused"
        elif kind == "mode":
            w.mode = POSCTL
        elif kind == "battery":
            w.battery_v = 10.0
        elif kind == "fence":
            w.pos = np.array([500.0, 0.0, 2.5])
        elif kind == "mpc":
            w.mpc_ok = False
        elif kind == "timeout":
            pass                                             # only time passes
        elif kind == "goal":
            w.pos = GOAL.copy()
        elif kind == "stop":
            w.vel = np.zeros(3)
        elif kind == "heal":
            w.depth_age, w.mpc_ok, w.vel = 0.02, True, np.zeros(3)
        elif kind == "disarm":
            w.armed, w.landed = False, LandedState.ON_GROUND
    return apply


EDGES = [
    (Phase.PREFLIGHT, "start", Phase.ARM), (Phase.PREFLIGHT, "abort", Phase.ABORTED),
    (Phase.ARM, "armed", Phase.TAKEOFF), (Phase.ARM, "reject", Phase.ABORTED),
    (Phase.TAKEOFF, "climb", Phase.AVOID), (Phase.TAKEOFF, "mpc", Phase.BRAKE),
    (Phase.TAKEOFF, "timeout", Phase.LAND), (Phase.TAKEOFF, "mode", Phase.RELEASED),
    (Phase.AVOID, "goal", Phase.GOAL_REACHED), (Phase.AVOID, "timeout", Phase.HOVER), (Phase.AVOID, "mpc", Phase.BRAKE),
    (Phase.AVOID, "battery", Phase.LAND), (Phase.AVOID, "mode", Phase.RELEASED),
    (Phase.GOAL_REACHED, "stop", Phase.HOVER), (Phase.GOAL_REACHED, "fence", Phase.BRAKE),
    (Phase.GOAL_REACHED, "battery", Phase.LAND), (Phase.GOAL_REACHED, "mode", Phase.RELEASED),
    (Phase.HOVER, "timeout", Phase.LAND), (Phase.HOVER, "fence", Phase.BRAKE), (Phase.HOVER, "mode", Phase.RELEASED),
    (Phase.BRAKE, "heal", Phase.AVOID), (Phase.BRAKE, "timeout", Phase.LAND), (Phase.BRAKE, "mode", Phase.RELEASED),
    (Phase.LAND, "disarm", Phase.DONE), (Phase.LAND, "mode", Phase.RELEASED),
]


@pytest.mark.parametrize("start,fault,end", EDGES, ids=[f"{a.value}-{f}-{b.value}" for a, f, b in EDGES])
def test_edge(start, fault, end):
    h = Harness()
    _reach(h, start)
    assert h.sup.phase == start
    _fault(fault)(h)
    h.run_until(end, max_s=FLIGHT.mission_timeout_s + 5.0)
    ev = h.sup.events[-1]
    assert (ev.from_phase, ev.to_phase) == (start, end) and ev.reason


def test_edge_table_covers_every_allowed_transition():
    covered = {(a, b) for a, _, b in EDGES} | {(Phase.BRAKE, Phase.TAKEOFF)}   # test_mpc_failure_during_takeoff_...
    covered |= {(a, b) for a, _, b in PILOT_EDGES}
    assert covered == set(ALLOWED_TRANSITIONS)


# --- start = "pilot": stand-by, the pilot's engage, waypoints, hand-back -------------------------------------

PILOT = replace(FLIGHT, start="pilot")
WAYPOINTS = [np.array([5.0, 0.0, 2.5]), np.array([5.0, 5.0, 3.0]), np.array([0.0, 5.0, 2.5])]


class PilotHarness(Harness):
    def __init__(self, goal=GOAL) -> None:
        super().__init__(flight=PILOT, goal=goal)
        self.sup.request_start()            # build_stack's auto_start: the preflight leads to STANDBY, never to ARM
        self.engage_now = False

    def step(self, n: int = 1, dt: float = DT):
        for _ in range(n):
            self.w.t += dt
            self.out = self.sup.step(replace(self.w.inputs(), engaged=self.engage_now))
            self.engage_now = False
        return self.out

    def take_off_and_engage(self) -> None:
        self.run_until(Phase.STANDBY, 1.0)
        self.w.armed, self.w.mode, self.w.landed = True, POSCTL, LandedState.IN_AIR     # the pilot's take-off
        self.w.pos = np.array([0.0, 0.0, 2.5])
        assert self.step(5).phase == Phase.STANDBY and self.out.directive.action == Action.STANDBY
        self.w.mode = OFFBOARD
        self.engage_now = True
        self.step()


def test_pilot_start_never_arms_flies_the_waypoints_in_order_holds_and_hands_back():
    h = PilotHarness()
    h.sup.set_goals(WAYPOINTS, "mission")
    h.run_until(Phase.STANDBY, 1.0)
    assert all(h.step().directive.action == Action.STANDBY for _ in range(200))     # 4 s: never ARM
    h.step(int((SAFETY.preflight_timeout_s + 1.0) / DT))
    assert h.sup.phase == Phase.STANDBY
    h.take_off_and_engage()
    assert h.sup.phase == Phase.AVOID and h.codes()[-1] == "engaged" and h.out.directive.action == Action.POLICY
    np.testing.assert_allclose(h.out.directive.goal_enu_m, WAYPOINTS[0])
    for i in (1, 2):
        h.w.pos = WAYPOINTS[i - 1].copy()
        out = h.step()
        assert out.phase == Phase.AVOID and out.events[-1].code == "waypoint_reached"
        np.testing.assert_allclose(out.directive.goal_enu_m, WAYPOINTS[i])
    h.w.pos, h.w.vel = WAYPOINTS[2].copy(), np.zeros(3)
    h.run_until(Phase.HOVER, 1.0)
    assert h.out.directive.action == Action.HOLD
    h.step(int(SAFETY.hover_s / DT) + 2)
    assert h.sup.phase == Phase.HOVER and h.out.directive.action == Action.HAND_BACK
    h.w.mode = LOITER                                        # the autopilot took the hold mode we asked for
    out = h.step()
    assert out.phase == Phase.STANDBY and out.events[-1].code == "handed_back"
    assert "arm" not in [e.to_phase.value for e in h.sup.events]
    # The next engage flies the mission again from its first waypoint.
    h.w.mode = POSCTL
    h.step()
    h.w.mode, h.engage_now = OFFBOARD, True
    np.testing.assert_allclose(h.step().directive.goal_enu_m, WAYPOINTS[0])
    h.w.mode = POSCTL                                        # and a switch now is the pilot's, not a hand-back
    assert h.step().events[-1].code == "mode_changed"


def test_pilot_switch_releases_to_standby_not_to_an_end_and_a_reposition_replaces_the_goal():
    h = PilotHarness()
    h.take_off_and_engage()
    h.w.mode = POSCTL
    out = h.step()
    assert out.phase == Phase.STANDBY and out.events[-1].code == "mode_changed" and out.directive.action == Action.STANDBY
    h.w.mode, h.engage_now = OFFBOARD, True
    assert h.step().phase == Phase.AVOID
    events = h.sup.set_goals([np.array([-3.0, 4.0, 3.0])], "go-to from system 255")
    assert [e.code for e in events] == ["new_goal"] and h.sup.phase == Phase.AVOID
    np.testing.assert_allclose(h.step().directive.goal_enu_m, [-3.0, 4.0, 3.0])
    assert h.sup.goal_problem(np.array([500.0, 0.0, 2.0])) is not None and h.sup.goal_problem([1.0, 1.0, 2.0]) is None


def test_pilot_engage_without_any_goal_hands_back_at_once():
    h = PilotHarness(goal=None)
    h.take_off_and_engage()
    assert h.sup.phase == Phase.HOVER and h.out.directive.action == Action.HAND_BACK
    assert "no goal" in h.sup.events[-1].reason


def _pilot_reach(h: PilotHarness, phase: Phase) -> None:
    if phase == Phase.PREFLIGHT:
        return
    if phase == Phase.STANDBY:
        h.run_until(Phase.STANDBY, 1.0)
        return
    h.take_off_and_engage()
    h.w.pos, h.w.vel = np.array([5.0, 0.0, 2.5]), np.array([3.0, 0.0, 0.0])
    if phase == Phase.GOAL_REACHED:
        h.w.pos = GOAL.copy()
        h.run_until(Phase.GOAL_REACHED, 1.0)
    elif phase == Phase.HOVER:
        h.w.pos, h.w.vel = GOAL.copy(), np.zeros(3)
        h.run_until(Phase.HOVER, 1.0)
    elif phase == Phase.BRAKE:
        h.w.depth_age = 1.0
        h.run_until(Phase.BRAKE, 1.0)
    elif phase == Phase.LAND:
        h.w.battery_v = 10.0
        h.run_until(Phase.LAND, 5.0)


def _pilot_fault(kind: str):
    def apply(h: PilotHarness) -> None:
        if kind == "engage":
            h.w.armed, h.w.mode, h.w.landed = True, POSCTL, LandedState.IN_AIR
            h.step()
            h.w.mode, h.engage_now = OFFBOARD, True
        elif kind == "engage_no_goal":
            h.sup._goals = ()
            _pilot_fault("engage")(h)
        elif kind == "new_goal":
            h.sup.set_goals([np.array([2.0, 2.0, 2.5])], "go-to")
        else:
            _fault(kind)(h)
    return apply


PILOT_EDGES = [
    (Phase.PREFLIGHT, "timeout", Phase.STANDBY), (Phase.STANDBY, "engage", Phase.AVOID),
    (Phase.STANDBY, "engage_no_goal", Phase.HOVER), (Phase.STANDBY, "abort", Phase.ABORTED),
    (Phase.AVOID, "mode", Phase.STANDBY), (Phase.GOAL_REACHED, "mode", Phase.STANDBY),
    (Phase.HOVER, "mode", Phase.STANDBY), (Phase.BRAKE, "mode", Phase.STANDBY), (Phase.LAND, "disarm", Phase.STANDBY),
    (Phase.HOVER, "new_goal", Phase.AVOID), (Phase.GOAL_REACHED, "new_goal", Phase.AVOID),
]


@pytest.mark.parametrize("start,fault,end", PILOT_EDGES, ids=[f"pilot-{a.value}-{f}-{b.value}" for a, f, b in PILOT_EDGES])
def test_pilot_edge(start, fault, end):
    h = PilotHarness()
    _pilot_reach(h, start)
    assert h.sup.phase == start
    _pilot_fault(fault)(h)
    h.run_until(end, max_s=10.0)
    ev = h.sup.events[-1]
    assert (ev.from_phase, ev.to_phase) == (start, end) and ev.reason


@pytest.mark.parametrize("altitude_m, word", [(40.0, "OUTSIDE"), (0.1, "OUTSIDE"), (2.5, "within")])
def test_mission_altitude_detail_says_what_is_true(altitude_m, word):
    checks = {c.name: c for c in preflight_checks(World().inputs(), SAFETY, replace(FLIGHT, mission_altitude_m=altitude_m),
                                                  GOAL)}
    c = checks["mission_altitude"]
    assert c.ok == (word == "within")
    assert f"mission altitude {altitude_m} m {word} the fence" in c.detail, c.detail


@pytest.mark.parametrize("goal, word", [(np.array([150.0, 0.0, 2.5]), "OUTSIDE"), (np.array([10.0, 0.0, 2.5]), "inside")])
def test_goal_fence_detail_says_what_is_true(goal, word):
    c = _check(World(), goal)["goal_in_fence"]
    assert c.ok == (word == "inside") and c.detail.endswith(f"{word} the fence"), c.detail


# --- the loop's own health: the supervisor decides on it too ----------------------------------------------


def _step_with(h: Harness, n: int = 1, **loop_inputs):
    """Steps with the flight loop's measurements added to the World's inputs."""
    for _ in range(n):
        h.w.t += DT
        h.out = h.sup.step(replace(h.w.inputs(), **loop_inputs))
    return h.out


def test_late_telemetry_or_no_estimate_brakes_in_place_for_that_tick_only():
    from mavrl_deploy.safety import TELEMETRY_LATE_S

    h = Harness()
    h.to_avoid()
    h.w.telemetry_age = TELEMETRY_LATE_S + 0.01
    out = h.step()
    assert out.phase == Phase.AVOID and out.directive.action == Action.BRAKE_IN_PLACE
    assert out.directive.reason == "telemetry_late" and not out.events
    h.w.telemetry_age = 0.0
    assert h.step().directive.action == Action.POLICY
    assert _step_with(h, estimate_ok=False).directive.action == Action.BRAKE_IN_PLACE


def test_a_starved_loop_holds_then_lands_after_starve_land_s_as_an_abort():
    flight = replace(FLIGHT, starve_land_s=1.0)
    h = Harness(flight=flight)
    h.to_avoid()
    since = h.w.t
    out = _step_with(h, starved_since_s=since)
    assert out.phase == Phase.AVOID and out.directive.action == Action.STARVED_HOLD
    assert out.directive.reason == "loop_starved" and out.directive.floor_enu_m is not None
    for _ in range(int(0.9 / DT)):
        assert _step_with(h, starved_since_s=since).phase == Phase.AVOID
    out = _step_with(h, n=int(0.2 / DT), starved_since_s=since)
    land = next(e for e in h.sup.events if e.to_phase == Phase.LAND)
    assert out.phase == Phase.LAND and land.code == "abort_requested" and "loop starved for" in land.reason
    assert land.t_s - since == pytest.approx(flight.starve_land_s, abs=2 * DT)


def test_an_operators_abort_reason_stays_first_over_starvation():
    h = Harness(flight=replace(FLIGHT, starve_land_s=0.1))
    h.to_avoid()
    h.sup.request_abort("SIGTERM")
    _step_with(h, starved_since_s=h.w.t - 1.0)
    land = next(e for e in h.sup.events if e.to_phase == Phase.LAND)
    assert "SIGTERM" in land.reason


def test_the_mpc_failure_streak_latches_mpc_failing_and_position_control():
    from mavrl_deploy.safety import MPC_FAIL_TICKS

    h = Harness()
    h.to_avoid()
    out = _step_with(h, mpc_fail_streak=MPC_FAIL_TICKS - 1, mpc_fail_reason="qp_failed")
    assert out.phase == Phase.AVOID and not out.directive.position_control
    out = _step_with(h, mpc_fail_streak=MPC_FAIL_TICKS, mpc_fail_reason="qp_failed")
    assert out.phase == Phase.BRAKE and out.events[0].code == "mpc_failing"
    assert f"failed {MPC_FAIL_TICKS} ticks in a row (last: qp_failed)" in out.events[0].reason
    out = _step_with(h, n=5, mpc_fail_streak=0)         # latched: a streak that ends does not clear it
    assert out.phase == Phase.BRAKE and out.directive.position_control


def test_brake_and_hold_directives_carry_the_floor_and_the_policy_probe():
    from mavrl_deploy.safety import FLOOR_MARGIN_M

    h = Harness()
    h.to_avoid()
    h.w.depth_age = SAFETY.depth_stale_s + 0.1
    out = h.step()
    assert out.phase == Phase.BRAKE and out.directive.action == Action.BRAKE
    origin = h.sup.origin_enu_m
    assert out.directive.floor_enu_m == pytest.approx(origin[2] + SAFETY.geofence_min_alt_m + FLOOR_MARGIN_M)
    assert out.directive.probe_policy, "braking from a depth fault in avoid: the policy is stepped on"


def test_heading_only_estimator_reset_moves_the_goal_without_braking():
    # EKF2's in-flight heading reset: reset counter +1, the position moved by centimetres.
    h = Harness()
    h.to_avoid()
    h.step()
    inp = replace(h.w.inputs(), frame_shift_enu_m=np.array([0.12, -0.05, 0.02]))
    out = h.sup.step(inp)
    assert out.phase == Phase.AVOID and out.directive.action == Action.POLICY
    np.testing.assert_allclose(h.sup.goal_enu_m, np.asarray(GOAL) + [0.12, -0.05, 0.02])
    notes = [e for e in h.sup.events if e.code == "estimator_reset"]
    assert notes and not notes[-1].is_transition and "no brake" in notes[-1].reason
    # A real frame jump still brakes.
    inp = replace(h.w.inputs(), frame_shift_enu_m=np.array([3.0, 0.0, 0.0]))
    assert h.sup.step(inp).phase == Phase.BRAKE
    assert h.codes()[-1] == "estimator_reset"
