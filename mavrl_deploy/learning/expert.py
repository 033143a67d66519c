"""A privileged expert for imitation: it knows the map and flies down the goal's cost-to-go field.

DAgger labels the states the student visits, which leave any one reference path, so the expert is a field
rather than a path: Dijkstra from the goal over the map's clearance grid gives every cell its path length to
the goal (cells closer than `inflate_m` to an obstacle are walls; cells near one cost more, so paths keep a
margin). From any state the expert follows the field `lookahead_m` ahead, flies towards that carrot at a
speed set by the clearance along the way (fast in the open, slow in clutter: the behaviour the paper asks
of its policy), yaws to face where it flies (the student only sees ahead), and holds the goal's altitude.
Its command is the MAVRL action itself (heading-frame acceleration and yaw rate within ACT_MAX), so the
student can copy it exactly.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from mavrl_deploy.frames import wrap_angle

ACT_MAX = np.array([4.0, 4.0, 1.0, 0.6])  # = learning.actor_critic.ACT_MAX (no torch import here)


@dataclass(frozen=True)
class ExpertConfig:
    """The expert's constants (our choice; tuned on training seeds, none of the benchmark's or evaluation's)."""

    cell_m: float = 0.25  # clearance / cost-to-go grid
    z_levels_m: tuple[float, ...] = (1.8, 2.5, 3.2)  # the clearance of a cell is the least over the flight band
    inflate_m: float = 0.45  # cells closer than this to an obstacle are walls (drone radius 0.2 m + margin)
    soft_clearance_m: float = 1.5  # cells closer than this cost up to 1 + near_cost per cell length
    near_cost: float = 3.0
    lookahead_m: float = 2.5  # the carrot, along the field's path
    v_min_m_s: float = 1.5
    v_max_m_s: float = 5.0  # the paper's drone reaches 5.5 m/s
    clear_slow_m: float = 0.4  # clearance along the look-ahead at which the speed is v_min ...
    clear_fast_m: float = 2.0  # ... and v_max
    k_v: float = 2.5  # 1/s: velocity error -> acceleration
    k_z: float = 1.2  # 1/s: altitude error -> vertical speed demand
    k_psi: float = 2.0  # 1/s: bearing of the carrot -> yaw rate
    slow_bearing_rad: float = 0.5  # beyond this angle between heading and carrot the speed drops

    def __post_init__(self) -> None:
        if not (0.05 <= self.cell_m <= 1.0 and 0.0 <= self.inflate_m < self.soft_clearance_m):
            raise ValueError(f"ExpertConfig: cell_m {self.cell_m} (0.05-1.0) and 0 <= inflate_m {self.inflate_m} "
                             f"< soft_clearance_m {self.soft_clearance_m}")
        if not (0.0 < self.v_min_m_s <= self.v_max_m_s and self.clear_slow_m < self.clear_fast_m):
            raise ValueError("ExpertConfig: expected 0 < v_min <= v_max and clear_slow < clear_fast")


@dataclass(frozen=True)
class ClearanceGrid:
    """Distance to the nearest obstacle (m) at each cell centre, the least over the flight band's heights."""

    clearance_m: np.ndarray  # (ny, nx) float64
    x0_m: float  # centre of cell (0, 0)
    y0_m: float
    cell_m: float

    def cell_of(self, pos_xy_m: np.ndarray) -> tuple[int, int]:
        ny, nx = self.clearance_m.shape
        i = int(np.clip(round((float(pos_xy_m[0]) - self.x0_m) / self.cell_m), 0, nx - 1))
        j = int(np.clip(round((float(pos_xy_m[1]) - self.y0_m) / self.cell_m), 0, ny - 1))
        return i, j


def clearance_grid(world, cfg: ExpertConfig) -> ClearanceGrid:  # noqa: ANN001 - sim_bridge.world.model.World
    from sim_bridge.world.sdf import distance_to_obstacles

    bx0, bx1, by0, by1 = (float(v) for v in np.asarray(world.bounds_xy_m, dtype=float).reshape(-1))
    xs = np.arange(bx0 + 0.5 * cfg.cell_m, bx1, cfg.cell_m)
    ys = np.arange(by0 + 0.5 * cfg.cell_m, by1, cfg.cell_m)
    gx, gy = np.meshgrid(xs, ys)
    if world.n_obstacles == 0:
        return ClearanceGrid(np.full(gx.shape, 1e3), float(xs[0]), float(ys[0]), cfg.cell_m)
    clear = np.full(gx.size, np.inf)
    for z in cfg.z_levels_m:
        pts = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, float(z))])
        clear = np.minimum(clear, np.asarray(distance_to_obstacles(world, pts)))
    return ClearanceGrid(clear.reshape(gx.shape), float(xs[0]), float(ys[0]), cfg.cell_m)


@njit(cache=True)
def _dijkstra_kernel(cost: np.ndarray, gi: int, gj: int) -> tuple[np.ndarray, np.ndarray]:
    """Path length to the goal cell from every cell (8-connected, edge = mean of the two cells' costs x length),
    and each cell's next cell towards the goal (-1: none). cost inf = wall."""
    ny, nx = cost.shape
    dist = np.full(ny * nx, np.inf)
    nxt = np.full(ny * nx, -1, dtype=np.int64)
    done = np.zeros(ny * nx, dtype=np.bool_)
    goal = gj * nx + gi
    dist[goal] = 0.0
    heap = [(0.0, goal)]
    di = (1, -1, 0, 0, 1, 1, -1, -1)
    dj = (0, 0, 1, -1, 1, -1, 1, -1)
    sq2 = math.sqrt(2.0)
    while len(heap) > 0:
        d, c = heapq.heappop(heap)
        if done[c]:
            continue
        done[c] = True
        ci, cj = c % nx, c // nx
        for k in range(8):
            ni, nj = ci + di[k], cj + dj[k]
            if ni < 0 or nj < 0 or ni >= nx or nj >= ny:
                continue
            n = nj * nx + ni
            if done[n] or not np.isfinite(cost[nj, ni]):
                continue
            if k >= 4 and not (np.isfinite(cost[cj, ni]) and np.isfinite(cost[nj, ci])):
                continue  # no diagonal squeeze between two walls
            step = (sq2 if k >= 4 else 1.0) * 0.5 * (cost[nj, ni] + cost[cj, ci])
            nd = d + step
            if nd < dist[n]:
                dist[n] = nd
                nxt[n] = c
                heapq.heappush(heap, (nd, n))
    return dist, nxt


@dataclass(frozen=True)
class GoalField:
    """The cost-to-go field of one goal over one clearance grid."""

    grid: ClearanceGrid
    dist: np.ndarray  # (ny * nx,) path cost to the goal (inf: unreachable or wall)
    nxt: np.ndarray  # (ny * nx,) next cell towards the goal, -1 at the goal and where unreachable
    goal_enu_m: np.ndarray


def cell_costs(grid: ClearanceGrid, cfg: ExpertConfig) -> np.ndarray:
    """Per-cell traversal cost: inf inside the inflated obstacles, 1 + near_cost x closeness near them, 1 in the open."""
    c = grid.clearance_m
    closeness = np.clip((cfg.soft_clearance_m - c) / (cfg.soft_clearance_m - cfg.inflate_m), 0.0, 1.0)
    return np.where(c < cfg.inflate_m, np.inf, 1.0 + cfg.near_cost * closeness)


def goal_field(grid: ClearanceGrid, costs: np.ndarray, goal_enu_m: np.ndarray) -> GoalField:
    gi, gj = grid.cell_of(goal_enu_m[:2])
    c = costs.copy()
    if not np.isfinite(c[gj, gi]):
        c[gj, gi] = 1.0  # a goal inside the inflation is still the goal
    dist, nxt = _dijkstra_kernel(c, gi, gj)
    return GoalField(grid, dist, nxt, np.asarray(goal_enu_m, dtype=np.float64).copy())


@njit(cache=True)
def _entry_cell(dist: np.ndarray, nx: int, ny: int, i: int, j: int) -> int:
    """The cell the expert flies from: its own, or where it sits in a wall or an unreachable pocket, the
    reachable cell nearby with the least (cost-to-go + 3 x distance to it); -1 when none is within 8 cells."""
    c = j * nx + i
    if np.isfinite(dist[c]):
        return c
    for r in (2, 4, 8):
        best, best_cost = -1, np.inf
        for dj in range(-r, r + 1):
            for di in range(-r, r + 1):
                ii, jj = i + di, j + dj
                if 0 <= ii < nx and 0 <= jj < ny:
                    k = jj * nx + ii
                    cost = dist[k] + math.sqrt(di * di + dj * dj) * 3.0
                    if cost < best_cost:
                        best, best_cost = k, cost
        if best >= 0:
            return best
    return -1


@njit(cache=True)
def _visible(clear: np.ndarray, x0: float, y0: float, cell: float, ax: float, ay: float, bx: float, by: float,
             min_clear_m: float) -> bool:
    """True when the straight segment a -> b keeps min_clear_m from every obstacle (sampled every half cell)."""
    ny, nx = clear.shape
    n = max(2, int(math.hypot(bx - ax, by - ay) / (0.5 * cell)) + 1)
    for k in range(n):
        t = k / (n - 1)
        i = min(max(int(round((ax + t * (bx - ax) - x0) / cell)), 0), nx - 1)
        j = min(max(int(round((ay + t * (by - ay) - y0) / cell)), 0), ny - 1)
        if clear[j, i] < min_clear_m:
            return False
    return True


@njit(cache=True)
def _carrot_kernel(clear: np.ndarray, dist: np.ndarray, nxt: np.ndarray, x0: float, y0: float, cell: float,
                   px: float, py: float, gx: float, gy: float, lookahead_m: float, min_clear_m: float
                   ) -> tuple[float, float, float, float]:
    ny, nx = clear.shape
    i = min(max(int(round((px - x0) / cell)), 0), nx - 1)
    j = min(max(int(round((py - y0) / cell)), 0), ny - 1)
    c = _entry_cell(dist, nx, ny, i, j)
    if c < 0:
        return gx, gy, clear[j, i], 1.0
    least = clear[j, i]
    walked = 0.0
    prev_x, prev_y = x0 + (c % nx) * cell, y0 + (c // nx) * cell
    best_x, best_y, best_walked = prev_x, prev_y, 0.0
    for _ in range(int(lookahead_m / cell) + 1):
        n = nxt[c]
        if n < 0:
            break
        c = n
        hx, hy = x0 + (c % nx) * cell, y0 + (c // nx) * cell
        walked += math.hypot(hx - prev_x, hy - prev_y)
        prev_x, prev_y = hx, hy
        least = min(least, clear[c // nx, c % nx])
        if _visible(clear, x0, y0, cell, px, py, hx, hy, min_clear_m):
            best_x, best_y, best_walked = hx, hy, walked
        if walked >= lookahead_m:
            break
    if nxt[c] < 0 and best_walked >= walked - 1e-9 and _visible(clear, x0, y0, cell, px, py, gx, gy, min_clear_m):
        best_x, best_y = gx, gy  # the goal itself is in reach: fly at it, not at its cell centre
    straight = math.hypot(best_x - px, best_y - py)
    winding = max(best_walked, straight) / straight if straight > 1e-6 else 1.0
    return best_x, best_y, least, winding


def carrot(field: GoalField, pos_enu_m: np.ndarray, lookahead_m: float, min_clear_m: float
           ) -> tuple[np.ndarray, float, float]:
    """(carrot xy (2,), least clearance along the path ahead (m), path length / straight distance >= 1).

    The carrot is the farthest point of the field's path, up to lookahead_m along it, that the drone reaches in
    a straight line keeping min_clear_m: flying at a point further round a bend would cut the corner."""
    g = field.grid
    tx, ty, least, winding = _carrot_kernel(g.clearance_m, field.dist, field.nxt, g.x0_m, g.y0_m, g.cell_m,
                                            float(pos_enu_m[0]), float(pos_enu_m[1]), float(field.goal_enu_m[0]),
                                            float(field.goal_enu_m[1]), float(lookahead_m), float(min_clear_m))
    return np.array([tx, ty]), float(least), float(winding)


def expert_action(field: GoalField, pos_enu_m: np.ndarray, vel_heading_m_s: np.ndarray, yaw_enu_rad: float,
                  cfg: ExpertConfig) -> np.ndarray:
    """The expert's unit action (4,) in [-1, 1] for one drone: heading-frame acceleration and yaw rate / ACT_MAX."""
    target_xy, least_clear_m, winding = carrot(field, pos_enu_m, cfg.lookahead_m, cfg.inflate_m)
    d_xy = target_xy - pos_enu_m[:2]
    dist = float(np.hypot(*d_xy))
    bearing_enu = math.atan2(d_xy[1], d_xy[0]) if dist > 1e-6 else float(yaw_enu_rad)
    heading_err = float(wrap_angle(bearing_enu - yaw_enu_rad))
    u = np.clip((least_clear_m - cfg.clear_slow_m) / (cfg.clear_fast_m - cfg.clear_slow_m), 0.0, 1.0)
    speed = cfg.v_min_m_s + (cfg.v_max_m_s - cfg.v_min_m_s) * u
    speed /= winding ** 2  # a winding path ahead: slow for the turn
    excess = abs(heading_err) - cfg.slow_bearing_rad
    if excess > 0.0:  # the camera must see where the drone goes: turn first, then speed up
        speed *= max(0.25, math.cos(min(excess * 1.5, math.pi / 2)))
    speed = max(speed, 0.5 * cfg.v_min_m_s)
    c, s = math.cos(heading_err), math.sin(heading_err)
    v_des_heading = np.array([speed * c, speed * s])
    a_xy = cfg.k_v * (v_des_heading - np.asarray(vel_heading_m_s[:2], dtype=np.float64))
    over = float(np.max(np.abs(a_xy) / ACT_MAX[:2]))
    if over > 1.0:
        a_xy = a_xy / over  # keep the direction of the correction
    vz_des = cfg.k_z * (float(field.goal_enu_m[2]) - float(pos_enu_m[2]))
    a_z = cfg.k_v * (np.clip(vz_des, -1.0, 1.0) - float(vel_heading_m_s[2]))
    yaw_rate = cfg.k_psi * heading_err
    return np.clip(np.array([a_xy[0], a_xy[1], a_z, yaw_rate]) / ACT_MAX, -1.0, 1.0)


class Expert:
    """The expert over a batch of drones: one clearance grid per world, one goal field per episode."""

    def __init__(self, cfg: ExpertConfig | None = None):
        self.cfg = cfg or ExpertConfig()
        # Keyed by id() with the world itself kept alongside: a freed world's id can be reused by a new one.
        self._grids: dict[int, tuple[object, ClearanceGrid, np.ndarray]] = {}
        self._fields: dict[int, tuple[object, bytes, GoalField]] = {}

    def _grid(self, world) -> tuple[ClearanceGrid, np.ndarray]:  # noqa: ANN001 - sim_bridge.world.model.World
        hit = self._grids.get(id(world))
        if hit is None or hit[0] is not world:
            if len(self._grids) > 8:
                self._grids.clear()
            g = clearance_grid(world, self.cfg)
            hit = (world, g, cell_costs(g, self.cfg))
            self._grids[id(world)] = hit
        return hit[1], hit[2]

    def field_for(self, env: int, world, goal_enu_m: np.ndarray) -> GoalField:  # noqa: ANN001
        goal = np.asarray(goal_enu_m, dtype=np.float64)
        hit = self._fields.get(env)
        if hit is None or hit[0] is not world or hit[1] != goal.tobytes():
            grid, costs = self._grid(world)
            hit = (world, goal.tobytes(), goal_field(grid, costs, goal))
            self._fields[env] = hit
        return hit[2]

    def act(self, batch) -> np.ndarray:  # noqa: ANN001 - sim_bridge.env.KinematicBatch
        """Unit actions (B, 4) for every drone of a KinematicBatch in its current state."""
        out = np.empty((batch.n, 4))
        for i in range(batch.n):
            f = self.field_for(i, batch.env_map[i].world, batch.goal[i])
            out[i] = expert_action(f, batch.pos[i], batch.vel[i], float(batch.yaw[i]), self.cfg)
        return out
