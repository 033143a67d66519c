"""AvoidBench trial metrics: A* reference length on an inflated occupancy grid, success, AGV, path excess, energy.

Definitions (AvoidBench, Yu et al. 2023; all horizontal, world ENU):
- success: the drone came within `goal_tolerance_m` (0.8 m) of the goal horizontally with no collision before.
- reference length: the shortest 8-connected path on a `cell_m` (0.1-0.15 m) grid at the flight altitude
  from start to goal, cells whose centre is closer than the drone's half-width to an obstacle being blocked
  (A*, octile heuristic), then shortened by line-of-sight string pulling (a grid path's 45-degree steps are up
  to 8 % longer than the any-angle path).
- AGV (average goal velocity) = reference length / mission time, successful trials only.
- path-excess factor = flown path length / reference length.
- energy = sum over 0.1 s steps of |a_k+1 - a_k| (acceleration from the flown velocity) / reference length.
- relative end distance = horizontal distance to the goal at the end / straight start-goal distance.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

SQRT2 = math.sqrt(2.0)
ENERGY_DT_S = 0.1  # the policy period: both modes' trajectories are resampled to it before differencing


def occupancy_grid(world, z_m: float, half_width_m: float, cell_m: float) -> tuple[np.ndarray, float, float]:
    """(blocked (ny, nx) bool, x0, y0): cell (j, i) has centre (x0 + i cell, y0 + j cell) at height z_m and is
    blocked when its centre is closer than half_width_m to an obstacle (the drone's disc inflated into the map)."""
    from sim_bridge.world.sdf import distance_to_obstacles

    if not (0.05 <= cell_m <= 1.0) or half_width_m < 0.0:
        raise ValueError(f"occupancy_grid: cell_m = {cell_m} (expected 0.05-1.0), half_width_m = {half_width_m} (>= 0)")
    bx0, bx1, by0, by1 = (float(v) for v in np.asarray(world.bounds_xy_m, dtype=float).reshape(-1))
    xs = np.arange(bx0 + 0.5 * cell_m, bx1, cell_m)
    ys = np.arange(by0 + 0.5 * cell_m, by1, cell_m)
    gx, gy = np.meshgrid(xs, ys)
    pts = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, float(z_m))])
    if world.n_obstacles == 0:
        return np.zeros(gx.shape, dtype=bool), float(xs[0]), float(ys[0])
    d = np.asarray(distance_to_obstacles(world, pts)).reshape(gx.shape)
    return d < half_width_m, float(xs[0]), float(ys[0])


@njit(cache=True)
def _astar_kernel(blocked: np.ndarray, si: int, sj: int, gi: int, gj: int) -> np.ndarray:
    """Octile A* over the grid (cells as unit squares); returns the path as flat cell indices start..goal (empty if
    the goal is unreachable)."""
    ny, nx = blocked.shape
    g = np.full(ny * nx, np.inf)
    parent = np.full(ny * nx, -1, dtype=np.int64)
    closed = np.zeros(ny * nx, dtype=np.bool_)
    start, goal = sj * nx + si, gj * nx + gi
    g[start] = 0.0
    heap = [(0.0, start)]
    di = (1, -1, 0, 0, 1, 1, -1, -1)
    dj = (0, 0, 1, -1, 1, -1, 1, -1)
    sq2 = math.sqrt(2.0)
    found = False
    while len(heap) > 0:
        _, cur = heapq.heappop(heap)
        if closed[cur]:
            continue
        if cur == goal:
            found = True
            break
        closed[cur] = True
        cj, ci = cur // nx, cur % nx
        for k in range(8):
            ni, nj = ci + di[k], cj + dj[k]
            if ni < 0 or nj < 0 or ni >= nx or nj >= ny or blocked[nj, ni]:
                continue
            if k >= 4 and (blocked[cj, ni] or blocked[nj, ci]):
                continue  # no corner cutting between two blocked cells
            nb = nj * nx + ni
            cost = g[cur] + (sq2 if k >= 4 else 1.0)
            if cost < g[nb]:
                g[nb] = cost
                parent[nb] = cur
                ddx, ddy = abs(ni - gi), abs(nj - gj)
                h = (sq2 - 1.0) * min(ddx, ddy) + max(ddx, ddy)
                heapq.heappush(heap, (cost + h, nb))
    if not found:
        return np.zeros(0, dtype=np.int64)
    n = 1
    c = goal
    while c != start:
        c = parent[c]
        n += 1
    out = np.empty(n, dtype=np.int64)
    c = goal
    for k in range(n - 1, -1, -1):
        out[k] = c
        c = parent[c] if k > 0 else c
    return out


@njit(cache=True)
def _line_free(blocked: np.ndarray, x0: float, y0: float, x1: float, y1: float) -> bool:
    """The segment between two cell centres (grid units) crosses no blocked cell (sampled at 1/4 cell)."""
    n = int(math.ceil(4.0 * math.hypot(x1 - x0, y1 - y0))) + 1
    for k in range(n + 1):
        t = k / n
        i, j = int(round(x0 + t * (x1 - x0))), int(round(y0 + t * (y1 - y0)))
        if blocked[j, i]:
            return False
    return True


@njit(cache=True)
def _shortcut_length(blocked: np.ndarray, path: np.ndarray) -> float:
    """Length (cells) of the grid path after greedy line-of-sight shortcutting (string pulling): the any-angle path
    the grid's 45-degree steps only approximate."""
    nx = blocked.shape[1]
    n = len(path)
    if n < 2:
        return 0.0
    total = 0.0
    anchor = 0
    k = 1
    while k < n:
        ax, ay = path[anchor] % nx, path[anchor] // nx
        if k + 1 < n and _line_free(blocked, ax, ay, path[k + 1] % nx, path[k + 1] // nx):
            k += 1
            continue
        bx, by = path[k] % nx, path[k] // nx
        total += math.hypot(bx - ax, by - ay)
        anchor = k
        k += 1
    return total


def astar_length_m(blocked: np.ndarray, x0: float, y0: float, cell_m: float, start_xy_m, goal_xy_m) -> float:
    """Shortest grid path length (m) from start to goal (A*, then string pulling); the start and goal cells count as free
    (both are drawn >= 1.3 m from obstacles); the straight pieces from the points to their cell centres are added.
    inf when the goal is unreachable."""
    ny, nx = blocked.shape
    s, g = np.asarray(start_xy_m, dtype=float)[:2], np.asarray(goal_xy_m, dtype=float)[:2]

    def cell(p: np.ndarray) -> tuple[int, int]:
        i = int(np.clip(round((p[0] - x0) / cell_m), 0, nx - 1))
        j = int(np.clip(round((p[1] - y0) / cell_m), 0, ny - 1))
        return i, j

    (si, sj), (gi, gj) = cell(s), cell(g)
    grid = np.array(blocked, dtype=np.bool_, copy=True)
    grid[sj, si] = grid[gj, gi] = False
    path = _astar_kernel(grid, si, sj, gi, gj)
    if len(path) == 0:
        return math.inf
    cells = _shortcut_length(grid, path)
    cs, cg = np.array([x0 + si * cell_m, y0 + sj * cell_m]), np.array([x0 + gi * cell_m, y0 + gj * cell_m])
    return float(cells * cell_m + np.linalg.norm(s - cs) + np.linalg.norm(g - cg))


def reference_length_m(world, start_enu_m, goal_enu_m, half_width_m: float, cell_m: float = 0.15) -> float:
    """A* reference length at the mean of the start and goal altitudes (the flight level)."""
    z = 0.5 * (float(start_enu_m[2]) + float(goal_enu_m[2]))
    blocked, x0, y0 = occupancy_grid(world, z, half_width_m, cell_m)
    return astar_length_m(blocked, x0, y0, cell_m, start_enu_m, goal_enu_m)


def path_length_m(pos_enu_m: np.ndarray) -> float:
    """Horizontal length of a polyline (n, >=2)."""
    p = np.asarray(pos_enu_m, dtype=float)
    if len(p) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1)))


def resample(t_s: np.ndarray, values: np.ndarray, dt_s: float) -> np.ndarray:
    """values (n, d) linearly interpolated at t0, t0 + dt, ... <= t_end."""
    t = np.asarray(t_s, dtype=float)
    v = np.asarray(values, dtype=float).reshape(len(t), -1)
    if len(t) < 2:
        return v.copy()
    grid = np.arange(t[0], t[-1] + 1e-9, dt_s)
    return np.column_stack([np.interp(grid, t, v[:, k]) for k in range(v.shape[1])])


def energy_per_m(t_s: np.ndarray, vel_enu_m_s: np.ndarray, ref_length_m: float, dt_s: float = ENERGY_DT_S) -> float:
    """sum_k |a_k+1 - a_k| (m/s^2) over dt_s steps of the horizontal velocity, divided by the reference length (m)."""
    if not (math.isfinite(ref_length_m) and ref_length_m > 0.0):
        return math.nan
    v = resample(t_s, np.asarray(vel_enu_m_s, dtype=float)[:, :2], dt_s)
    if len(v) < 3:
        return 0.0
    a = np.diff(v, axis=0) / dt_s
    return float(np.sum(np.linalg.norm(np.diff(a, axis=0), axis=1)) / ref_length_m)


def first_goal_index(pos_enu_m: np.ndarray, goal_enu_m, tolerance_m: float) -> int | None:
    """The first sample whose segment from the previous one passes within tolerance_m of the goal horizontally."""
    p = np.asarray(pos_enu_m, dtype=float)[:, :2]
    g = np.asarray(goal_enu_m, dtype=float)[:2]
    if len(p) == 0:
        return None
    if np.linalg.norm(p[0] - g) <= tolerance_m:
        return 0
    a, b = p[:-1], p[1:]
    d = b - a
    dd = np.einsum("ij,ij->i", d, d)
    u = np.where(dd > 1e-12, np.einsum("ij,ij->i", g - a, d) / np.maximum(dd, 1e-12), 0.0)
    closest = a + np.clip(u, 0.0, 1.0)[:, None] * d
    hit = np.flatnonzero(np.linalg.norm(closest - g, axis=1) <= tolerance_m)
    return int(hit[0]) + 1 if len(hit) else None


@dataclass(frozen=True)
class TrialMetrics:
    """One trial's figures (nan where a figure does not apply, e.g. AGV of a failed trial)."""

    outcome: str              # success, collision, timeout, exceed, or another failure named by the runner
    success: bool
    collision: bool
    timeout: bool
    mission_time_s: float     # avoid-phase start -> goal (success) or -> end of the trial
    path_length_m: float      # horizontal, avoid phase up to the goal or the end
    reference_length_m: float
    straight_length_m: float
    agv_m_s: float
    mean_speed_m_s: float     # path length / mission time
    path_excess: float
    energy_per_m: float
    rel_end_distance: float


def score_trajectory(t_s: np.ndarray, pos_enu_m: np.ndarray, vel_enu_m_s: np.ndarray, goal_enu_m, start_enu_m,
                     ref_length_m: float, collision_index: int | None, end_reason: str,
                     goal_tolerance_m: float = 0.8) -> TrialMetrics:
    """The trial's metrics from its avoid-phase trajectory (samples from the avoid start on).

    collision_index: the first sample in collision (None if none); end_reason: what ended a trial that neither
    reached the goal nor collided ("timeout", "exceed", "failsafe:...").
    """
    t = np.asarray(t_s, dtype=float)
    p = np.asarray(pos_enu_m, dtype=float).reshape(len(t), 3)
    v = np.asarray(vel_enu_m_s, dtype=float).reshape(len(t), 3)
    goal, start = np.asarray(goal_enu_m, dtype=float), np.asarray(start_enu_m, dtype=float)
    straight = float(np.linalg.norm(goal[:2] - start[:2]))
    k_goal = first_goal_index(p, goal, goal_tolerance_m)
    success = k_goal is not None and (collision_index is None or k_goal < collision_index)
    collision = collision_index is not None and not success
    if success:
        end, outcome = k_goal, "success"
    elif collision:
        end, outcome = collision_index, "collision"
    else:
        end, outcome = len(t) - 1, end_reason
    end = max(int(end), 0)
    sl = slice(0, end + 1)
    duration = float(t[end] - t[0]) if len(t) else math.nan
    path = path_length_m(p[sl])
    return TrialMetrics(
        outcome=outcome, success=bool(success), collision=bool(collision), timeout=outcome == "timeout",
        mission_time_s=duration, path_length_m=path, reference_length_m=float(ref_length_m), straight_length_m=straight,
        agv_m_s=float(ref_length_m / duration) if success and duration > 0 and math.isfinite(ref_length_m) else math.nan,
        mean_speed_m_s=path / duration if duration > 0 else math.nan,
        path_excess=path / ref_length_m if success and math.isfinite(ref_length_m) and ref_length_m > 0 else math.nan,
        energy_per_m=energy_per_m(t[sl], v[sl], ref_length_m) if len(t) > 2 else math.nan,
        rel_end_distance=float(np.linalg.norm(goal[:2] - p[end, :2]) / straight) if straight > 0 and len(p) else math.nan)
