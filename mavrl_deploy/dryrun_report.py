"""What a dry run reports: the summary (arrival, crash, clearance, speed, the loop's health) and the
trajectory plot over the map."""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mavrl_deploy.flight.stats import FlightResult
from mavrl_deploy.records import EventCode


@dataclass(frozen=True)
class DryRunSummary:
    """What `mavrl dry-run` prints (and bench/dry_run_success.py aggregates)."""

    outcome: str                 # "arrived", "collision", "crashed", "timeout", "failsafe:<code>", "aborted:<code>"
    final_phase: str
    goal_enu_m: tuple[float, float, float]
    mission_time_s: float        # avoid phase start -> goal reached (nan if never)
    path_length_m: float         # horizontal path flown in the avoid phase
    mean_speed_m_s: float        # path length / mission time (over the avoid phase if the goal was not reached)
    max_speed_m_s: float
    min_clearance_m: float       # closest approach to an obstacle surface (inf on an empty map)
    final_goal_distance_m: float
    tick_ms_p50: float
    tick_ms_p99: float
    avoid_tick_ms_p99: float
    avoid_tick_cpu_ms_p99: float   # the same ticks' own CPU time: wall minus this is what others took
    overruns: int
    overrun_ms_max: float
    mpc_fallbacks: int
    policy_failures: int
    events: tuple[str, ...]
    motor_saturation_pct: float = math.nan    # airborne physics steps with a motor pinned at 0 or full (the sim's)

    def lines(self) -> list[str]:
        g = self.goal_enu_m
        return [
            f"outcome: {self.outcome} (final phase {self.final_phase}); goal ENU ({g[0]:.1f}, {g[1]:.1f}, {g[2]:.1f}) m, "
            f"{self.final_goal_distance_m:.2f} m from it at the end",
            f"mission time {self.mission_time_s:.1f} s, path {self.path_length_m:.1f} m, mean speed "
            f"{self.mean_speed_m_s:.2f} m/s, max speed {self.max_speed_m_s:.2f} m/s, closest obstacle "
            f"{self.min_clearance_m:.2f} m",
            f"loop: tick p50 {self.tick_ms_p50:.2f} ms, p99 {self.tick_ms_p99:.2f} ms (avoid phase p99 "
            f"{self.avoid_tick_ms_p99:.2f} ms, CPU p99 {self.avoid_tick_cpu_ms_p99:.2f} ms), overruns {self.overruns} "
            f"(worst {self.overrun_ms_max:.1f} ms), "
            f"MPC fallbacks {self.mpc_fallbacks}, policy failures {self.policy_failures}, motor saturation "
            f"{self.motor_saturation_pct:.1f} % of airborne time",
        ]

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def sim_log_motor_saturation_pct(text: str) -> float:
    """The motor-saturation share `mavrl sim` prints when it stops (nan if it never said)."""
    m = re.search(r"motor saturation ([0-9.]+) %", text)
    return float(m.group(1)) if m else math.nan


def summarize(result: FlightResult, world, goal_enu_m, radius_m: float, crashed: bool = False,
              motor_saturation_pct: float = math.nan) -> DryRunSummary:
    """Outcome and figures of one flight (AvoidBench success: within the goal tolerance with no collision)."""
    from sim_bridge.world.sdf import distance_to_obstacles

    ev = {e.code: e for e in result.events}
    t, p, v = result.trajectory_t_s, result.trajectory_pos_enu_m, result.trajectory_vel_enu_m_s
    t_avoid = next((e.t_s for e in result.events if e.code == EventCode.TAKEOFF_DONE), math.nan)
    t_goal = ev[EventCode.GOAL_REACHED].t_s if EventCode.GOAL_REACHED in ev else math.nan
    left_avoid = (e.t_s for e in result.events if e.is_transition and e.from_phase.value == "avoid")
    t_end_avoid = t_goal if math.isfinite(t_goal) else next(left_avoid, t[-1] if len(t) else math.nan)
    sel = (t >= t_avoid) & (t <= t_end_avoid) if math.isfinite(t_avoid) else np.zeros(len(t), bool)
    path = float(np.sum(np.linalg.norm(np.diff(p[sel][:, :2], axis=0), axis=1))) if sel.sum() > 1 else 0.0
    duration = (t_end_avoid - t_avoid) if math.isfinite(t_avoid) and math.isfinite(t_end_avoid) else math.nan
    speeds = np.linalg.norm(v[:, :2], axis=1) if len(v) else np.zeros(0)
    airborne = p[:, 2] > 0.3 if len(p) else np.zeros(0, bool)
    clearance = math.inf
    if world is not None and airborne.any():
        clearance = float(np.min(distance_to_obstacles(world, p[airborne])))
    goal = np.asarray(goal_enu_m, dtype=float)
    final_d = float(np.linalg.norm(goal[:2] - p[-1, :2])) if len(p) else math.nan
    collided = crashed or clearance < radius_m
    codes = [e.code for e in result.events]
    failsafe = next((e.code for e in result.events if e.is_transition and e.to_phase.value in ("brake", "released")
                     or (e.is_transition and e.to_phase.value == "land"
                         and e.code not in (EventCode.HOVER_DONE, EventCode.STOPPED))), None)
    if collided:
        outcome = "crashed" if crashed else "collision"
    elif EventCode.GOAL_REACHED in ev:
        outcome = "arrived"
    elif result.phase.value == "aborted":
        outcome = f"aborted:{codes[-1] if codes else 'unknown'}"
    elif EventCode.MISSION_TIMEOUT in ev:
        outcome = "timeout"
    else:
        outcome = f"failsafe:{failsafe}" if failsafe else f"ended:{result.phase.value}"
    st = result.stats
    return DryRunSummary(
        outcome=outcome, final_phase=result.phase.value, goal_enu_m=tuple(float(x) for x in goal),
        mission_time_s=float(t_goal - t_avoid) if math.isfinite(t_goal) and math.isfinite(t_avoid) else math.nan,
        path_length_m=path, mean_speed_m_s=path / duration if duration and duration > 0 else math.nan,
        max_speed_m_s=float(speeds[sel].max()) if sel.any() else (float(speeds.max()) if len(speeds) else math.nan),
        min_clearance_m=clearance, final_goal_distance_m=final_d,
        tick_ms_p50=st.tick_ms_p50, tick_ms_p99=st.tick_ms_p99, avoid_tick_ms_p99=st.avoid_tick_ms_p99,
        avoid_tick_cpu_ms_p99=st.avoid_tick_cpu_ms_p99,
        overruns=st.overruns, overrun_ms_max=st.overrun_ms_max, mpc_fallbacks=st.mpc_fallbacks,
        policy_failures=st.policy_failures, events=tuple(str(e) for e in result.events),
        motor_saturation_pct=float(motor_saturation_pct))


def plot_trajectory(world, result: FlightResult, goal_enu_m, path: str | Path, title: str = "") -> None:
    """Top view: obstacles, start, goal and the flown path coloured by horizontal speed (paper Fig. 4b)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    from sim_bridge.world.plot import draw_world

    p, v = result.trajectory_pos_enu_m, result.trajectory_vel_enu_m_s
    fig, ax = plt.subplots(figsize=(7, 7.5))
    if world is not None:
        draw_world(ax, world)
    goal = np.asarray(goal_enu_m, dtype=float)
    pts = [goal[:2]]
    if len(p) > 1:
        speed = np.linalg.norm(v[:, :2], axis=1)
        segs = np.stack([p[:-1, :2], p[1:, :2]], axis=1)
        lc = LineCollection(segs, cmap="viridis", linewidths=2.5)
        lc.set_array(0.5 * (speed[:-1] + speed[1:]))
        ax.add_collection(lc)
        fig.colorbar(lc, ax=ax, label="horizontal speed (m/s)", shrink=0.8)
        ax.plot(*p[0, :2], "b^", ms=10, label="take-off")
        pts.append(p[:, :2].min(axis=0))
        pts.append(p[:, :2].max(axis=0))
    ax.plot(*goal[:2], "r*", ms=14, label="goal")
    if world is not None:
        x0, x1, y0, y1 = world.bounds_xy_m
        pts += [np.array([x0, y0]), np.array([x1, y1])]
    lo, hi = np.min(pts, axis=0) - 2.0, np.max(pts, axis=0) + 2.0
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title or "dry run")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
