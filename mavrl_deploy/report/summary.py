"""The report's summary block: outcome and reason, mission time, path, speeds, closest obstacle, who flew."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mavrl_deploy.report.data import Event, FlightData

# Above this height (m) the vehicle counts as airborne for the closest-obstacle figure (the ground is no obstacle).
AIRBORNE_M = 0.3
FAILSAFE_PHASES = ("brake", "land", "released", "aborted")


@dataclass(frozen=True)
class Summary:
    outcome: str              # "arrived", "collision", "failsafe", "aborted", "incomplete"
    reason: str               # the event that decided it, in words
    final_phase: str
    mission_time_s: float     # avoid phase start -> goal reached (NaN if never)
    flight_time_s: float      # first to last telemetry
    path_m: float             # horizontal path in the avoid phase
    mean_speed_m_s: float
    max_speed_m_s: float
    closest_obstacle_m: float  # NaN when the world is not in the log
    goal_distance_m: float    # horizontal, at the end
    failsafes: tuple[Event, ...]


def _first(events: list[Event], code: str) -> Event | None:
    return next((e for e in events if e.code == code), None)


def deciding_failsafe(events: list[Event]) -> Event | None:
    """The first failsafe transition (into brake, land, released or aborted for a failsafe's reason)."""
    return next((e for e in events if e.is_transition and e.fault and e.to_phase in FAILSAFE_PHASES), None)


def summarize(d: FlightData, radius_m: float = 0.0) -> Summary:
    ev = d.events
    takeoff, goal = _first(ev, "takeoff_done"), _first(ev, "goal_reached")
    final_phase = ev[-1].to_phase if ev else "unknown"
    t, p = d.pos_enu_m.t_s, d.pos_enu_m.values
    vt, v = d.vel_enu_m_s.t_s, d.vel_enu_m_s.values
    t0 = takeoff.t_s if takeoff else math.nan
    left_avoid = next((e.t_s for e in ev if e.is_transition and e.from_phase == "avoid"), t[-1] if len(t) else math.nan)
    t1 = goal.t_s if goal else left_avoid
    sel = (t >= t0) & (t <= t1) if math.isfinite(t0) else np.zeros(len(t), bool)
    ok = sel & np.all(np.isfinite(p), axis=1) if len(p) else sel
    path = float(np.sum(np.linalg.norm(np.diff(p[ok][:, :2], axis=0), axis=1))) if ok.sum() > 1 else 0.0
    dur = t1 - t0 if math.isfinite(t0) and math.isfinite(t1) else math.nan
    speed = np.linalg.norm(v[:, :2], axis=1) if len(v) else np.zeros(0)
    vsel = (vt >= t0) & (vt <= t1) if math.isfinite(t0) else np.ones(len(vt), bool)
    max_speed = float(np.nanmax(speed[vsel])) if vsel.any() and np.isfinite(speed[vsel]).any() else math.nan
    closest = math.nan
    finite = np.all(np.isfinite(p), axis=1) if len(p) else np.zeros(0, bool)
    airborne = finite & (p[:, 2] > AIRBORNE_M) if len(p) else finite
    if d.world is not None and airborne.any():
        from sim_bridge.world.sdf import distance_to_obstacles

        closest = float(np.min(distance_to_obstacles(d.world, p[airborne])))
    goal_enu = d.mission.goal_enu_m
    last = p[finite][-1] if finite.any() else None
    goal_d = float(np.linalg.norm(np.asarray(goal_enu[:2]) - last[:2])) if goal_enu and last is not None else math.nan
    failsafes = tuple(e for e in ev if e.fault)
    fs = deciding_failsafe(ev)
    if math.isfinite(closest) and closest < radius_m:
        outcome, reason = "collision", f"came within {closest:.2f} m of an obstacle (airframe radius {radius_m:.2f} m)"
    elif goal is not None:
        outcome, reason = "arrived", goal.reason
    elif final_phase == "aborted":
        last_ev = ev[-1]
        outcome, reason = "aborted", f"{last_ev.code}: {last_ev.reason}"
    elif fs is not None:
        outcome, reason = "failsafe", f"{fs.code}: {fs.reason}"
    elif final_phase not in ("done", "released", "aborted"):
        outcome, reason = "incomplete", f"the log ends in phase {final_phase} (the process stopped before the flight ended)"
    else:       # e.g. the operator's abort: the first transition that was not the mission's own says why
        why = next((e for e in ev if e.is_transition and not e.nominal), ev[-1] if ev else None)
        outcome, reason = "ended", f"{why.code}: {why.reason}" if why else "no supervisor events in the log"
    return Summary(outcome, reason, final_phase, goal.t_s - t0 if goal and takeoff else math.nan,
                   float(np.nanmax(t) - np.nanmin(t)) if np.isfinite(t).sum() > 1 else 0.0, path,
                   path / dur if dur and dur > 0 else math.nan, max_speed, closest, goal_d, failsafes)
