"""Seeded forests (AvoidBench outdoor task): Poisson-disc layout, obstacle draws, start and goal; an indoor hall."""

from __future__ import annotations

import math

import numpy as np

from sim_bridge.world.model import World, WorldConfig
from sim_bridge.world.sdf import distance_to_obstacles

# --- Poisson-disc sampling (Bridson 2007) ----------------------------------------------------


def poisson_disc_xy(rng: np.random.Generator, area_xy_m: tuple[float, float, float, float], radius_m: float,
                    candidates: int = 30) -> np.ndarray:
    """Bridson's algorithm: points (n, 2) in the rectangle, pairwise >= radius_m apart, maximal-ish."""
    x0, x1, y0, y1 = area_xy_m
    cell = radius_m / math.sqrt(2.0)
    nx, ny = max(1, math.ceil((x1 - x0) / cell)), max(1, math.ceil((y1 - y0) / cell))
    grid = -np.ones((nx, ny), dtype=np.int64)
    pts = np.empty((nx * ny, 2))
    first = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
    pts[0] = first
    grid[min(int((first[0] - x0) / cell), nx - 1), min(int((first[1] - y0) / cell), ny - 1)] = 0
    n, active, r2 = 1, [0], radius_m * radius_m
    while active:
        k = int(rng.integers(len(active)))
        p = pts[active[k]]
        ang = rng.uniform(0.0, 2.0 * math.pi, candidates)
        rad = radius_m * np.sqrt(rng.uniform(1.0, 4.0, candidates))  # uniform over the annulus [r, 2r]
        cand = p + np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
        ok = (cand[:, 0] >= x0) & (cand[:, 0] < x1) & (cand[:, 1] >= y0) & (cand[:, 1] < y1)
        gx, gy = int((p[0] - x0) / cell), int((p[1] - y0) / cell)
        win = grid[max(gx - 5, 0):gx + 6, max(gy - 5, 0):gy + 6]
        near = win[win >= 0]
        if near.size:
            d2 = ((cand[:, None, :] - pts[near][None, :, :]) ** 2).sum(axis=2)
            ok &= np.all(d2 >= r2, axis=1)
        hit = np.flatnonzero(ok)
        if hit.size == 0:
            active[k] = active[-1]
            active.pop()
            continue
        c = cand[hit[0]]
        pts[n] = c
        grid[min(int((c[0] - x0) / cell), nx - 1), min(int((c[1] - y0) / cell), ny - 1)] = n
        active.append(n)
        n += 1
    return pts[:n].copy()


def generate_world(seed: int, poisson_radius_m: float | None = None, cfg: WorldConfig = WorldConfig(),
                   obstacle_free: bool = False) -> World:
    """A reproducible forest map (AvoidBench outdoor layout, see the module docstring).

    poisson_radius_m=None draws r = base + span * u (AvoidBench: 2.1 + 3.2u); obstacle_free=True or
    r = inf gives an empty map (training stage 1) with start and goal drawn the same way.
    Raises RuntimeError if no start or goal with the required clearance is found.
    """
    rng = np.random.default_rng(seed)
    u = rng.uniform()   # drawn whether used or not, so a given radius does not shift the rest of the stream
    if poisson_radius_m is None:
        poisson_radius_m = cfg.poisson_radius_base_m + cfg.poisson_radius_span_m * u
    r = float(poisson_radius_m)
    if not r > 0.0:
        raise ValueError(f"generate_world: poisson_radius_m = {poisson_radius_m!r}; expected > 0")
    obstacle_free = obstacle_free or math.isinf(r)
    cyl, box, ell = np.zeros((0, 4)), np.zeros((0, 7)), np.zeros((0, 6))
    if not obstacle_free:
        x0, x1, y0, y1 = cfg.bounds_xy_m
        m = cfg.obstacle_margin_m
        pts = poisson_disc_xy(rng, (x0 - m, x1 + m, y0 - m, y1 + m), r, cfg.poisson_candidates)
        n = len(pts)
        kind = rng.uniform(size=n)
        it = kind < cfg.tree_fraction
        ib = (kind >= cfg.tree_fraction) & (kind < cfg.tree_fraction + cfg.bush_fraction)
        ix = ~(it | ib)
        nt, nb, nx = int(it.sum()), int(ib.sum()), int(ix.sum())
        cyl = np.column_stack([pts[it], rng.uniform(*cfg.tree_radius_m, nt), rng.uniform(*cfg.tree_height_m, nt)])
        rz = rng.uniform(*cfg.bush_radius_z_m, nb)
        ell = np.column_stack([pts[ib], rz * (1.0 - cfg.bush_sink_fraction), rng.uniform(*cfg.bush_radius_xy_m, nb),
                               rng.uniform(*cfg.bush_radius_xy_m, nb), rz])
        hz = rng.uniform(*cfg.box_half_z_m, nx)
        box = np.column_stack([pts[ix], hz, rng.uniform(*cfg.box_half_xy_m, nx), rng.uniform(*cfg.box_half_xy_m, nx), hz,
                               rng.uniform(-math.pi, math.pi, nx)])
    proto = World(cyl, box, ell, cfg.bounds_xy_m, cfg.height_limit_m, np.zeros(3), np.zeros(3), seed, r if not
                  obstacle_free else math.inf)
    start = _draw_clear_point(proto, rng, cfg, None)
    goal = _draw_clear_point(proto, rng, cfg, start)
    return World(cyl, box, ell, cfg.bounds_xy_m, cfg.height_limit_m, start, goal, seed, proto.poisson_radius_m)


def enclose_in_hall(world: World, half_width_m: float = 6.0, back_gap_m: float = 2.0, front_gap_m: float = 3.0,
                    height_m: float = 6.0, thickness_m: float = 0.3, side_walls: bool = True) -> World:
    """The map's start-to-goal corridor walled in, as an indoor flight arena: the paper's real-world test, whose
    background stood close behind the obstacles (section V).

    Side walls run parallel to the start-goal line half_width_m either side of it, a back wall stands back_gap_m
    behind the goal and a front wall front_gap_m behind the start; obstacles whose centre lies outside the hall
    are dropped (the walls hide them). side_walls=False leaves only the back and front walls (and keeps the
    obstacles beside the corridor): a background wall behind the goal, the rest of the forest as it was.
    The walls are boxes, so rendering, clearance and JSON need nothing new.
    """
    for name, v in (("half_width_m", half_width_m), ("back_gap_m", back_gap_m), ("front_gap_m", front_gap_m),
                    ("height_m", height_m), ("thickness_m", thickness_m)):
        if not (math.isfinite(v) and v > 0.0):
            raise ValueError(f"enclose_in_hall: {name} = {v!r}; expected a finite number > 0")
    start_xy, goal_xy = world.start_enu_m[:2], world.goal_enu_m[:2]
    length_m = float(np.linalg.norm(goal_xy - start_xy))
    if length_m < 1e-6:
        raise ValueError("enclose_in_hall: start and goal coincide in x, y; the hall has no direction")
    along = (goal_xy - start_xy) / length_m
    across = np.array([-along[1], along[0]])
    yaw = math.atan2(along[1], along[0])
    lo, hi = -front_gap_m, length_m + back_gap_m   # hall interior along the line, from the start

    def inside(xy: np.ndarray) -> np.ndarray:
        rel = xy - start_xy
        s, c = rel @ along, rel @ across
        return (s > lo) & (s < hi) & ((np.abs(c) < half_width_m) | (not side_walls))

    t, hz = thickness_m, height_m / 2.0
    mid = start_xy + along * (lo + hi) / 2.0
    half_len = (hi - lo) / 2.0 + t
    walls = [np.r_[mid + across * s * (half_width_m + t / 2.0), hz, half_len, t / 2.0, hz, yaw]
             for s in ((-1.0, 1.0) if side_walls else ())]
    walls += [np.r_[start_xy + along * (d + np.sign(d) * t / 2.0), hz, t / 2.0, half_width_m + t, hz, yaw] for d in (lo, hi)]
    return World(world.cylinders_m[inside(world.cylinders_m[:, :2])],
                 np.vstack([world.boxes_m[inside(world.boxes_m[:, :2])], np.array(walls)]),
                 world.ellipsoids_m[inside(world.ellipsoids_m[:, :2])], world.bounds_xy_m, world.height_limit_m,
                 world.start_enu_m, world.goal_enu_m, world.seed, world.poisson_radius_m)


def _draw_clear_point(world: World, rng: np.random.Generator, cfg: WorldConfig, start: np.ndarray | None) -> np.ndarray:
    what = "start" if start is None else "goal"
    for _ in range(cfg.max_tries):
        if start is None:
            p = np.array([rng.uniform(*cfg.start_x_m), rng.uniform(*cfg.start_y_m), rng.uniform(*cfg.altitude_m)])
        else:
            p = np.array([rng.uniform(*cfg.goal_x_m), start[1] + rng.uniform(*cfg.goal_gap_y_m),
                          rng.uniform(*cfg.altitude_m)])
        if distance_to_obstacles(world, p[None, :])[0] >= cfg.clearance_m:
            return p
    raise RuntimeError(f"generate_world(seed={world.seed}, poisson_radius_m={world.poisson_radius_m:.2f}): no {what} "
                       f"with {cfg.clearance_m} m clearance in {cfg.max_tries} tries; the map is too dense")
