"""The checks that must pass before arming, in one place."""

from __future__ import annotations

import math

import numpy as np

from mavrl_deploy.config import FlightConfig, SafetyConfig
from mavrl_deploy.supervisor_io import PreflightCheck, SupervisorInputs, name_of

# MAV_STATE values that mean the autopilot itself is in trouble (MAVLink common.xml).
_MAV_STATE_CRITICAL_OR_WORSE = (5, 6, 7, 8)
# EXTENDED_SYS_STATE.landed_state values (MAV_LANDED_STATE).
_ON_GROUND, _UNDEFINED = 1, 0


def preflight_checks(inp: SupervisorInputs, safety: SafetyConfig, flight: FlightConfig,
                     goal_enu_m: np.ndarray | None) -> tuple[PreflightCheck, ...]:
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
    add("on_ground", int(tm.landed_state) in (_ON_GROUND, _UNDEFINED), f"landed_state {name_of(tm.landed_state)}")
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
    if goal_enu_m is None:   # start = "pilot" without --goal: each waypoint is checked as it comes from the mission
        add("goal_in_fence", True, "no goal yet: the ground station's mission gives them")
        return tuple(checks)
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
