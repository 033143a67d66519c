"""Seeded obstacle worlds (AvoidBench-like forest of trees, bushes and large blocks), exact signed
distances and swept-segment clearance, and AvoidBench's traversability metric TRAV.

Geometry (world ENU, metres; the ground is the plane z = 0 and is NOT an obstacle here, callers
test z themselves):
- cylinders_m   (N, 4) [x, y, radius, height]: vertical trees, base on the ground, top at `height`.
- boxes_m       (M, 7) [cx, cy, cz, hx, hy, hz, yaw_rad]: boxes yawed about +z (CCW from +x),
  half extents hx, hy, hz along the box's own axes.
- ellipsoids_m  (K, 6) [cx, cy, cz, rx, ry, rz]: axis-aligned bushes.

The layout follows AvoidBench's outdoor forest task (task_outdoor.yaml): obstacles placed by
Poisson-disc sampling with radius r (the benchmark draws r = 2.1 + 3.2u per map), start in a strip
y in [0, 6], goal in a strip ~28-34 m further along +y, both >= 1.3 m from any obstacle. TRAV is
computed as AvoidBench's Environment::getTraversability (after Nous et al. 2016), analytically on
these primitives instead of on a point cloud.

`python -m sim_bridge.world --seed 3 --plot map.png` draws a map with its TRAV.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numba import njit

from mavrl_deploy.config import spec

WORLD_FORMAT = "mavrl-world"
WORLD_FORMAT_VERSION = 1


class WorldFormatError(ValueError):
    """A world JSON file (or dict) is unreadable or has a missing / malformed field."""


@dataclass(frozen=True)
class WorldConfig:
    """How `generate_world` lays out a forest (AvoidBench outdoor task). Obstacle sizes are our choice,
    tuned so that TRAV spans the paper's 3-13 over AvoidBench's r = 2.1-5.3 m: mean TRAV over seeds
    0-3 is 3.2 m at r = 2.1, 6.5 m at r = 3.0, 13.2 m at r = 5.3. Loadable with config.from_dict."""

    bounds_xy_m: tuple[float, float, float, float] = spec(
        (-20.0, 20.0, -2.0, 42.0), -1000.0, 1000.0,
        "flyable region and TRAV region (xmin, xmax, ymin, ymax); AvoidBench's TRAV box is 40 x 40 m", length=4)
    height_limit_m: float = spec(6.0, 1.0, 100.0, "ceiling of the flyable volume (AvoidBench TRAV box is 6 m high)")
    obstacle_margin_m: float = spec(10.0, 0.0, 100.0,
                                    "obstacles are also placed this far outside the bounds, so the camera sees forest there")
    poisson_radius_base_m: float = spec(2.1, 0.3, 100.0, "r = base + span * u when no radius is given (AvoidBench)")
    poisson_radius_span_m: float = spec(3.2, 0.0, 100.0, "r = base + span * u when no radius is given (AvoidBench)")
    poisson_candidates: int = spec(30, 5, 200, "Bridson's k: candidates tried around each active sample")
    tree_fraction: float = spec(0.65, 0.0, 1.0, "share of samples that become trees (cylinders)")
    bush_fraction: float = spec(0.25, 0.0, 1.0, "share that become bushes (ellipsoids); the rest are large boxes")
    tree_radius_m: tuple[float, float] = spec((0.3, 0.7), 0.01, 10.0,
                                              "trunk radius range (wide: it stands for trunk and branches)", length=2)
    tree_height_m: tuple[float, float] = spec((6.0, 12.0), 0.1, 100.0, "tree height range", length=2)
    bush_radius_xy_m: tuple[float, float] = spec((0.7, 1.6), 0.05, 20.0, "bush horizontal semi-axes range", length=2)
    bush_radius_z_m: tuple[float, float] = spec((0.6, 1.6), 0.05, 20.0, "bush vertical semi-axis range", length=2)
    bush_sink_fraction: float = spec(0.25, 0.0, 0.9, "share of a bush's vertical semi-axis below the ground")
    box_half_xy_m: tuple[float, float] = spec((0.4, 2.2), 0.05, 20.0, "large-block horizontal half extents range", length=2)
    box_half_z_m: tuple[float, float] = spec((0.6, 2.5), 0.05, 50.0, "large-block vertical half extent range", length=2)
    start_x_m: tuple[float, float] = spec((-14.0, 14.0), -1000.0, 1000.0, "start strip, x range", length=2)
    start_y_m: tuple[float, float] = spec((0.0, 6.0), -1000.0, 1000.0, "start strip, y range", length=2)
    goal_x_m: tuple[float, float] = spec((-14.0, 14.0), -1000.0, 1000.0, "goal strip, x range", length=2)
    goal_gap_y_m: tuple[float, float] = spec((28.0, 34.0), 0.0, 1000.0, "goal y minus start y", length=2)
    altitude_m: tuple[float, float] = spec((2.0, 3.0), 0.1, 100.0, "start and goal altitude range", length=2)
    clearance_m: float = spec(1.3, 0.0, 10.0, "start and goal are re-drawn when closer than this to an obstacle")
    max_tries: int = spec(2000, 10, 1_000_000, "draws of start or goal before giving up")

    def __post_init__(self) -> None:
        for name in ("tree_radius_m", "tree_height_m", "bush_radius_xy_m", "bush_radius_z_m", "box_half_xy_m",
                     "box_half_z_m", "start_x_m", "start_y_m", "goal_x_m", "goal_gap_y_m", "altitude_m"):
            lo, hi = getattr(self, name)
            if lo > hi:
                raise ValueError(f"WorldConfig.{name} = {(lo, hi)}: expected (low, high) with low <= high")
        x0, x1, y0, y1 = self.bounds_xy_m
        if not (x0 < x1 and y0 < y1):
            raise ValueError(f"WorldConfig.bounds_xy_m = {self.bounds_xy_m}: expected xmin < xmax and ymin < ymax")
        if self.tree_fraction + self.bush_fraction > 1.0 + 1e-12:
            raise ValueError(f"WorldConfig: tree_fraction + bush_fraction = {self.tree_fraction + self.bush_fraction}; "
                             "expected <= 1 (the rest are boxes)")


def _as_obstacle_array(value: Any, cols: int, name: str, where: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise WorldFormatError(f"{where}: field '{name}' is not a numeric array: {exc}") from exc
    if arr.size == 0:
        arr = arr.reshape(0, cols)
    if arr.ndim != 2 or arr.shape[1] != cols:
        raise WorldFormatError(f"{where}: field '{name}' has shape {arr.shape}; expected (n, {cols})")
    if not np.all(np.isfinite(arr)):
        raise WorldFormatError(f"{where}: field '{name}' holds non-finite values")
    arr = np.ascontiguousarray(arr)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class World:
    """An obstacle map (see the module docstring for the array layouts). Arrays are read-only."""

    cylinders_m: np.ndarray
    boxes_m: np.ndarray
    ellipsoids_m: np.ndarray
    bounds_xy_m: tuple[float, float, float, float]
    height_limit_m: float
    start_enu_m: np.ndarray
    goal_enu_m: np.ndarray
    seed: int = 0
    poisson_radius_m: float = math.inf          # inf = obstacle-free map

    def __post_init__(self) -> None:
        where = "World"
        object.__setattr__(self, "cylinders_m", _as_obstacle_array(self.cylinders_m, 4, "cylinders_m", where))
        object.__setattr__(self, "boxes_m", _as_obstacle_array(self.boxes_m, 7, "boxes_m", where))
        object.__setattr__(self, "ellipsoids_m", _as_obstacle_array(self.ellipsoids_m, 6, "ellipsoids_m", where))
        for name in ("start_enu_m", "goal_enu_m"):
            v = np.array(getattr(self, name), dtype=np.float64).reshape(-1)
            if v.shape != (3,) or not np.all(np.isfinite(v)):
                raise WorldFormatError(f"{where}: field '{name}' = {getattr(self, name)!r}; expected 3 finite numbers")
            v.setflags(write=False)
            object.__setattr__(self, name, v)
        b = tuple(float(x) for x in self.bounds_xy_m)
        if len(b) != 4 or not (b[0] < b[1] and b[2] < b[3]):
            raise WorldFormatError(f"{where}: field 'bounds_xy_m' = {self.bounds_xy_m!r}; "
                                   "expected (xmin, xmax, ymin, ymax) with xmin < xmax, ymin < ymax")
        object.__setattr__(self, "bounds_xy_m", b)
        object.__setattr__(self, "height_limit_m", float(self.height_limit_m))
        object.__setattr__(self, "seed", int(self.seed))
        object.__setattr__(self, "poisson_radius_m", float(self.poisson_radius_m))
        c, bx, e = self.cylinders_m, self.boxes_m, self.ellipsoids_m
        if np.any(c[:, 2:4] <= 0.0) or np.any(bx[:, 3:6] <= 0.0) or np.any(e[:, 3:6] <= 0.0):
            raise WorldFormatError(f"{where}: radii, heights and half extents must be > 0")

    # --- equality (arrays compare by value) -------------------------------------------------

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, World):
            return NotImplemented
        return (np.array_equal(self.cylinders_m, other.cylinders_m) and np.array_equal(self.boxes_m, other.boxes_m)
                and np.array_equal(self.ellipsoids_m, other.ellipsoids_m) and self.bounds_xy_m == other.bounds_xy_m
                and self.height_limit_m == other.height_limit_m and np.array_equal(self.start_enu_m, other.start_enu_m)
                and np.array_equal(self.goal_enu_m, other.goal_enu_m) and self.seed == other.seed
                and self.poisson_radius_m == other.poisson_radius_m)

    __hash__ = None  # type: ignore[assignment]

    @property
    def n_obstacles(self) -> int:
        return len(self.cylinders_m) + len(self.boxes_m) + len(self.ellipsoids_m)

    # --- JSON -------------------------------------------------------------------------------

    def to_dict(self) -> dict:
        return {
            "format": WORLD_FORMAT,
            "version": WORLD_FORMAT_VERSION,
            "seed": self.seed,
            "poisson_radius_m": None if math.isinf(self.poisson_radius_m) else self.poisson_radius_m,
            "bounds_xy_m": list(self.bounds_xy_m),
            "height_limit_m": self.height_limit_m,
            "start_enu_m": self.start_enu_m.tolist(),
            "goal_enu_m": self.goal_enu_m.tolist(),
            "cylinders_m": self.cylinders_m.tolist(),
            "boxes_m": self.boxes_m.tolist(),
            "ellipsoids_m": self.ellipsoids_m.tolist(),
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict())

    @staticmethod
    def from_dict(d: Any, where: str = "<dict>") -> World:
        """Build from `to_dict()` output; raises WorldFormatError naming `where` and the field."""
        if not isinstance(d, dict):
            raise WorldFormatError(f"{where}: expected a JSON object, got {type(d).__name__}")
        if d.get("format") != WORLD_FORMAT:
            raise WorldFormatError(f"{where}: field 'format' = {d.get('format')!r}; expected {WORLD_FORMAT!r}")
        if d.get("version") != WORLD_FORMAT_VERSION:
            raise WorldFormatError(f"{where}: field 'version' = {d.get('version')!r}; expected {WORLD_FORMAT_VERSION}")
        required = ("seed", "poisson_radius_m", "bounds_xy_m", "height_limit_m", "start_enu_m", "goal_enu_m",
                    "cylinders_m", "boxes_m", "ellipsoids_m")
        for key in required:
            if key not in d:
                raise WorldFormatError(f"{where}: missing field '{key}'")
        unknown = sorted(set(d) - set(required) - {"format", "version"})
        if unknown:
            raise WorldFormatError(f"{where}: unknown field '{unknown[0]}'; expected only " + ", ".join(required))
        if isinstance(d["seed"], bool) or not isinstance(d["seed"], int):
            raise WorldFormatError(f"{where}: field 'seed' = {d['seed']!r}; expected an integer")
        r = d["poisson_radius_m"]
        if r is not None and (isinstance(r, bool) or not isinstance(r, (int, float)) or not r > 0):
            raise WorldFormatError(f"{where}: field 'poisson_radius_m' = {r!r}; expected a number > 0 or null")
        h = d["height_limit_m"]
        if isinstance(h, bool) or not isinstance(h, (int, float)) or not h > 0:
            raise WorldFormatError(f"{where}: field 'height_limit_m' = {h!r}; expected a number > 0")
        b = d["bounds_xy_m"]
        if not isinstance(b, list) or len(b) != 4 or not all(isinstance(x, (int, float)) for x in b):
            raise WorldFormatError(f"{where}: field 'bounds_xy_m' = {b!r}; expected [xmin, xmax, ymin, ymax]")
        try:
            return World(
                cylinders_m=_as_obstacle_array(d["cylinders_m"], 4, "cylinders_m", where),
                boxes_m=_as_obstacle_array(d["boxes_m"], 7, "boxes_m", where),
                ellipsoids_m=_as_obstacle_array(d["ellipsoids_m"], 6, "ellipsoids_m", where),
                bounds_xy_m=tuple(b), height_limit_m=h, start_enu_m=d["start_enu_m"], goal_enu_m=d["goal_enu_m"],
                seed=d["seed"], poisson_radius_m=math.inf if r is None else r)
        except WorldFormatError as exc:
            raise WorldFormatError(str(exc).replace("World:", f"{where}:", 1)) from None
        except (TypeError, ValueError) as exc:
            raise WorldFormatError(f"{where}: {exc}") from exc

    @staticmethod
    def from_json(text: str, where: str = "<json>") -> World:
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise WorldFormatError(f"{where}: not valid JSON: {exc}") from exc
        return World.from_dict(d, where)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_json(), encoding="utf-8")

    @staticmethod
    def load(path: str | Path) -> World:
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise WorldFormatError(f"{path}: cannot read world file: {exc.strerror}") from exc
        return World.from_json(text, str(path))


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


# --- signed distance (numba) -----------------------------------------------------------------


@njit(cache=True)
def _sd_cylinder(px, py, pz, cx, cy, r, h):
    """Exact signed distance to a vertical capped cylinder occupying z in [0, h]."""
    dr = math.sqrt((px - cx) ** 2 + (py - cy) ** 2) - r
    dz = abs(pz - 0.5 * h) - 0.5 * h
    outside = math.sqrt(max(dr, 0.0) ** 2 + max(dz, 0.0) ** 2)
    return outside + min(max(dr, dz), 0.0)


@njit(cache=True)
def _sd_box(px, py, pz, cx, cy, cz, hx, hy, hz, yaw):
    """Exact signed distance to a box yawed about +z."""
    c, s = math.cos(yaw), math.sin(yaw)
    dx, dy = px - cx, py - cy
    qx = abs(c * dx + s * dy) - hx
    qy = abs(-s * dx + c * dy) - hy
    qz = abs(pz - cz) - hz
    outside = math.sqrt(max(qx, 0.0) ** 2 + max(qy, 0.0) ** 2 + max(qz, 0.0) ** 2)
    return outside + min(max(qx, max(qy, qz)), 0.0)


@njit(cache=True)
def _ellipse_root(r0, z0, z1, g):
    # Eberly, "Distance from a Point to an Ellipse, an Ellipsoid, or a Hyperellipsoid" (2013): bisection
    # on the monotone secular function; terminates when the midpoint no longer moves (double precision).
    n0 = r0 * z0
    s0 = z1 - 1.0
    s1 = 0.0 if g < 0.0 else math.sqrt(n0 * n0 + z1 * z1) - 1.0
    s = 0.0
    for _ in range(2000):
        s = 0.5 * (s0 + s1)
        if s == s0 or s == s1:
            break
        a = n0 / (s + r0)
        b = z1 / (s + 1.0)
        gg = a * a + b * b - 1.0
        if gg > 0.0:
            s0 = s
        elif gg < 0.0:
            s1 = s
        else:
            break
    return s


@njit(cache=True)
def _dist_ellipse(e0, e1, y0, y1):
    """Unsigned distance from (y0, y1) >= 0 to the ellipse with semi-axes e0 >= e1 > 0 (Eberly 2013)."""
    if y1 > 0.0:
        if y0 > 0.0:
            z0, z1 = y0 / e0, y1 / e1
            g = z0 * z0 + z1 * z1 - 1.0
            if g != 0.0:
                r0 = (e0 / e1) ** 2
                sb = _ellipse_root(r0, z0, z1, g)
                x0 = r0 * y0 / (sb + r0)
                x1 = y1 / (sb + 1.0)
                return math.sqrt((x0 - y0) ** 2 + (x1 - y1) ** 2)
            return 0.0
        return abs(y1 - e1)
    numer0, denom0 = e0 * y0, e0 * e0 - e1 * e1
    if numer0 < denom0:
        xde0 = numer0 / denom0
        x0 = e0 * xde0
        x1 = e1 * math.sqrt(max(1.0 - xde0 * xde0, 0.0))
        return math.sqrt((x0 - y0) ** 2 + x1 * x1)
    return abs(y0 - e0)


@njit(cache=True)
def _ellipsoid_root(r0, r1, z0, z1, z2, g):
    n0, n1 = r0 * z0, r1 * z1
    s0 = z2 - 1.0
    s1 = 0.0 if g < 0.0 else math.sqrt(n0 * n0 + n1 * n1 + z2 * z2) - 1.0
    s = 0.0
    for _ in range(2000):
        s = 0.5 * (s0 + s1)
        if s == s0 or s == s1:
            break
        a = n0 / (s + r0)
        b = n1 / (s + r1)
        c = z2 / (s + 1.0)
        gg = a * a + b * b + c * c - 1.0
        if gg > 0.0:
            s0 = s
        elif gg < 0.0:
            s1 = s
        else:
            break
    return s


@njit(cache=True)
def _dist_ellipsoid_sorted(e0, e1, e2, y0, y1, y2):
    """Unsigned distance from y >= 0 to the ellipsoid with semi-axes e0 >= e1 >= e2 > 0 (Eberly 2013)."""
    if y2 > 0.0:
        if y1 > 0.0:
            if y0 > 0.0:
                z0, z1, z2 = y0 / e0, y1 / e1, y2 / e2
                g = z0 * z0 + z1 * z1 + z2 * z2 - 1.0
                if g != 0.0:
                    r0, r1 = (e0 / e2) ** 2, (e1 / e2) ** 2
                    sb = _ellipsoid_root(r0, r1, z0, z1, z2, g)
                    x0 = r0 * y0 / (sb + r0)
                    x1 = r1 * y1 / (sb + r1)
                    x2 = y2 / (sb + 1.0)
                    return math.sqrt((x0 - y0) ** 2 + (x1 - y1) ** 2 + (x2 - y2) ** 2)
                return 0.0
            return _dist_ellipse(e1, e2, y1, y2)
        if y0 > 0.0:
            return _dist_ellipse(e0, e2, y0, y2)
        return abs(y2 - e2)
    denom0, denom1 = e0 * e0 - e2 * e2, e1 * e1 - e2 * e2
    numer0, numer1 = e0 * y0, e1 * y1
    if numer0 < denom0 and numer1 < denom1:
        xde0, xde1 = numer0 / denom0, numer1 / denom1
        discr = 1.0 - xde0 * xde0 - xde1 * xde1
        if discr > 0.0:
            x0, x1, x2 = e0 * xde0, e1 * xde1, e2 * math.sqrt(discr)
            return math.sqrt((x0 - y0) ** 2 + (x1 - y1) ** 2 + x2 * x2)
    return _dist_ellipse(e0, e1, y0, y1)


@njit(cache=True)
def _sd_ellipsoid(px, py, pz, cx, cy, cz, rx, ry, rz):
    """Exact signed distance to an axis-aligned ellipsoid (negative inside); sorts the axes for Eberly."""
    y0, y1, y2 = abs(px - cx), abs(py - cy), abs(pz - cz)
    e0, e1, e2 = rx, ry, rz
    if e0 < e1:
        e0, e1, y0, y1 = e1, e0, y1, y0
    if e1 < e2:
        e1, e2, y1, y2 = e2, e1, y2, y1
    if e0 < e1:
        e0, e1, y0, y1 = e1, e0, y1, y0
    d = _dist_ellipsoid_sorted(e0, e1, e2, y0, y1, y2)
    inside = (y0 / e0) ** 2 + (y1 / e1) ** 2 + (y2 / e2) ** 2 < 1.0
    return -d if inside else d


@njit(cache=True)
def _lower_bound(px, py, pz, cx, cy, rh, zlo, zhi):
    # A lower bound on the distance to anything inside the vertical prism (disc radius rh, z in [zlo, zhi]).
    lh = math.sqrt((px - cx) ** 2 + (py - cy) ** 2) - rh
    lz = max(zlo - pz, pz - zhi)
    return max(lh, lz)


@njit(cache=True)
def _sd_one(kind, i, px, py, pz, cyl, box, ell):
    if kind == 0:
        return _sd_cylinder(px, py, pz, cyl[i, 0], cyl[i, 1], cyl[i, 2], cyl[i, 3])
    if kind == 1:
        return _sd_box(px, py, pz, box[i, 0], box[i, 1], box[i, 2], box[i, 3], box[i, 4], box[i, 5], box[i, 6])
    return _sd_ellipsoid(px, py, pz, ell[i, 0], ell[i, 1], ell[i, 2], ell[i, 3], ell[i, 4], ell[i, 5])


@njit(cache=True)
def _bounds_of(kind, i, cyl, box, ell):
    """(cx, cy, horizontal bounding radius, zlo, zhi) of obstacle i of `kind`."""
    if kind == 0:
        return cyl[i, 0], cyl[i, 1], cyl[i, 2], 0.0, cyl[i, 3]
    if kind == 1:
        return box[i, 0], box[i, 1], math.sqrt(box[i, 3] ** 2 + box[i, 4] ** 2), box[i, 2] - box[i, 5], box[i, 2] + box[i, 5]
    return ell[i, 0], ell[i, 1], max(ell[i, 3], ell[i, 4]), ell[i, 2] - ell[i, 5], ell[i, 2] + ell[i, 5]


@njit(cache=True)
def _point_sd(px, py, pz, cyl, box, ell):
    """Signed distance from one point to the union of all obstacles (+inf when there are none)."""
    counts = (cyl.shape[0], box.shape[0], ell.shape[0])
    best = np.inf
    for kind in range(3):
        for i in range(counts[kind]):
            cx, cy, rh, zlo, zhi = _bounds_of(kind, i, cyl, box, ell)
            if _lower_bound(px, py, pz, cx, cy, rh, zlo, zhi) >= best:
                continue
            d = _sd_one(kind, i, px, py, pz, cyl, box, ell)
            if d < best:
                best = d
    return best


@njit(cache=True)
def _within(px, py, pz, margin, cyl, box, ell):
    """True if the point is inside, or within `margin` of, any obstacle."""
    counts = (cyl.shape[0], box.shape[0], ell.shape[0])
    for kind in range(3):
        for i in range(counts[kind]):
            cx, cy, rh, zlo, zhi = _bounds_of(kind, i, cyl, box, ell)
            if _lower_bound(px, py, pz, cx, cy, rh, zlo, zhi) >= margin:
                continue
            if _sd_one(kind, i, px, py, pz, cyl, box, ell) < margin:
                return True
    return False


@njit(cache=True)
def _distance_kernel(pts, cyl, box, ell, out):
    for j in range(pts.shape[0]):
        out[j] = _point_sd(pts[j, 0], pts[j, 1], pts[j, 2], cyl, box, ell)


def _points(points_enu_m: Any, name: str) -> np.ndarray:
    p = np.ascontiguousarray(np.asarray(points_enu_m, dtype=np.float64))
    if p.ndim == 1 and p.shape == (3,):
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name}: shape {p.shape}; expected (N, 3) ENU points in metres")
    return p


def distance_to_obstacles(world: World, points_enu_m: np.ndarray) -> np.ndarray:
    """Signed distance (m, negative inside) from each point (N, 3) to the nearest obstacle surface.

    Exact for all three primitives (Eberly's method for ellipsoids). The ground is not included;
    an obstacle-free world gives +inf.
    """
    p = _points(points_enu_m, "distance_to_obstacles: points_enu_m")
    out = np.empty(len(p))
    _distance_kernel(p, world.cylinders_m, world.boxes_m, world.ellipsoids_m, out)
    return out


_INV_PHI = (math.sqrt(5.0) - 1.0) / 2.0


@njit(cache=True)
def _segment_kernel(p0, p1, cyl, box, ell, tol_m, out):
    counts = (cyl.shape[0], box.shape[0], ell.shape[0])
    for j in range(p0.shape[0]):
        ax, ay, az = p0[j, 0], p0[j, 1], p0[j, 2]
        dx, dy, dz = p1[j, 0] - ax, p1[j, 1] - ay, p1[j, 2] - az
        length = math.sqrt(dx * dx + dy * dy + dz * dz)
        mx, my, mz = ax + 0.5 * dx, ay + 0.5 * dy, az + 0.5 * dz
        # The midpoint's distance bounds the minimum from above, so the culling below bites at once.
        best = _point_sd(mx, my, mz, cyl, box, ell)
        for kind in range(3):
            for i in range(counts[kind]):
                cx, cy, rh, zlo, zhi = _bounds_of(kind, i, cyl, box, ell)
                # The signed distance is 1-Lipschitz: nothing on the segment is nearer than this.
                if _lower_bound(mx, my, mz, cx, cy, rh, zlo, zhi) - 0.5 * length >= best:
                    continue
                # The signed distance to a convex set is convex along a line, so golden-section search
                # finds its minimum over the segment (to tol_m along it).
                fa = _sd_one(kind, i, ax, ay, az, cyl, box, ell)
                fb = _sd_one(kind, i, ax + dx, ay + dy, az + dz, cyl, box, ell)
                m = min(fa, fb)
                if length > tol_m:
                    lo, hi = 0.0, 1.0
                    t1 = hi - _INV_PHI * (hi - lo)
                    t2 = lo + _INV_PHI * (hi - lo)
                    f1 = _sd_one(kind, i, ax + t1 * dx, ay + t1 * dy, az + t1 * dz, cyl, box, ell)
                    f2 = _sd_one(kind, i, ax + t2 * dx, ay + t2 * dy, az + t2 * dz, cyl, box, ell)
                    while (hi - lo) * length > tol_m:
                        if f1 < f2:
                            hi, t2, f2 = t2, t1, f1
                            t1 = hi - _INV_PHI * (hi - lo)
                            f1 = _sd_one(kind, i, ax + t1 * dx, ay + t1 * dy, az + t1 * dz, cyl, box, ell)
                        else:
                            lo, t1, f1 = t1, t2, f2
                            t2 = lo + _INV_PHI * (hi - lo)
                            f2 = _sd_one(kind, i, ax + t2 * dx, ay + t2 * dy, az + t2 * dz, cyl, box, ell)
                    m = min(m, min(f1, f2))
                if m < best:
                    best = m
        out[j] = best


def segment_min_distance(world: World, p0_enu_m: np.ndarray, p1_enu_m: np.ndarray, tol_m: float = 1e-4) -> np.ndarray:
    """Minimum signed distance (m) to any obstacle over each straight segment p0[i] -> p1[i] (N, 3).

    Exact up to tol_m along the segment (golden-section search per obstacle, valid because each
    primitive is convex); so the result exceeds the true minimum by at most tol_m. Ground excluded.
    Use it for swept collision: a 0.2 m airframe collides if the result is < 0.2.
    """
    a = _points(p0_enu_m, "segment_min_distance: p0_enu_m")
    b = _points(p1_enu_m, "segment_min_distance: p1_enu_m")
    if a.shape != b.shape:
        raise ValueError(f"segment_min_distance: p0 shape {a.shape} != p1 shape {b.shape}")
    out = np.empty(len(a))
    _segment_kernel(a, b, world.cylinders_m, world.boxes_m, world.ellipsoids_m, float(tol_m), out)
    return out


# --- traversability (AvoidBench / Nous et al. 2016) ------------------------------------------


class TravResult(NamedTuple):
    """TRAV in metres, TRAV / d_drone (AvoidBench's benchmark figure), and the grid it used."""

    trav_m: float
    trav_per_drone: float
    n_points: int
    occupied_fraction: float


def _avoidbench_axis(lo: float, length: float, step: float) -> np.ndarray:
    # AvoidBench Environment::getInitialCheckPointBias: n = floor(L/step) - 1 points from
    # lo + (L - floor(L/step)*step + step)/2 (one point at the centre when the box is < 2 steps).
    k = math.floor(length / step + 1e-9)
    if k > 1:
        bias = (length - k * step + step) / 2.0
        return lo + bias + step * np.arange(k - 1)
    return np.array([lo + length / 2.0])


@njit(cache=True)
def _ray_circle(ox, oy, dx, dy, cx, cy, r):
    """First t >= 0 where the ray (unit direction) enters the disc; 0 if it starts inside; inf if never."""
    fx, fy = ox - cx, oy - cy
    c = fx * fx + fy * fy - r * r
    if c <= 0.0:
        return 0.0
    b = fx * dx + fy * dy
    if b >= 0.0:
        return np.inf
    disc = b * b - c
    if disc < 0.0:
        return np.inf
    return -b - math.sqrt(disc)


@njit(cache=True)
def _ray_rect(ox, oy, dx, dy, cx, cy, hx, hy, c, s):
    """First t >= 0 where the ray enters the rectangle (half extents hx, hy, yaw cos c / sin s)."""
    lx, ly = c * (ox - cx) + s * (oy - cy), -s * (ox - cx) + c * (oy - cy)
    ldx, ldy = c * dx + s * dy, -s * dx + c * dy
    t0, t1 = 0.0, np.inf
    for o, d, h in ((lx, ldx, hx), (ly, ldy, hy)):
        if abs(d) < 1e-15:
            if abs(o) > h:
                return np.inf
        else:
            ta, tb = (-h - o) / d, (h - o) / d
            if ta > tb:
                ta, tb = tb, ta
            t0, t1 = max(t0, ta), min(t1, tb)
            if t0 > t1:
                return np.inf
    return t0


@njit(cache=True)
def _ray_rounded_rect(ox, oy, dx, dy, cx, cy, hx, hy, yaw, rho):
    # Minkowski sum of a rectangle and a disc of radius rho: two inflated rectangles and four corner discs.
    c, s = math.cos(yaw), math.sin(yaw)
    t = min(_ray_rect(ox, oy, dx, dy, cx, cy, hx + rho, hy, c, s), _ray_rect(ox, oy, dx, dy, cx, cy, hx, hy + rho, c, s))
    if rho > 0.0:
        for sx in (-1.0, 1.0):
            for sy in (-1.0, 1.0):
                kx = cx + c * sx * hx - s * sy * hy
                ky = cy + s * sx * hx + c * sy * hy
                t = min(t, _ray_circle(ox, oy, dx, dy, kx, ky, rho))
    return t


@njit(cache=True)
def _ray_ellipse(ox, oy, dx, dy, cx, cy, a, b):
    fx, fy = (ox - cx) / a, (oy - cy) / b
    gx, gy = dx / a, dy / b
    qa = gx * gx + gy * gy
    qb = fx * gx + fy * gy
    qc = fx * fx + fy * fy - 1.0
    if qc <= 0.0:
        return 0.0
    if qb >= 0.0:
        return np.inf
    disc = qb * qb - qa * qc
    if disc < 0.0:
        return np.inf
    return (-qb - math.sqrt(disc)) / qa


@njit(cache=True)
def _inflation(z, zlo, zhi, res):
    """In-plane inflation at height z of a solid spanning [zlo, zhi] dilated by a ball of radius res; -1 = none."""
    if zlo <= z <= zhi:
        return res
    dz = zlo - z if z < zlo else z - zhi
    if dz >= res:
        return -1.0
    return math.sqrt(res * res - dz * dz)


@njit(cache=True)
def _ray_hit(kind, i, ox, oy, z, dx, dy, t, res, cyl, box, ell):
    """min(t, first distance along the horizontal ray at height z within res of obstacle i of `kind`)."""
    if kind == 0:
        rho = _inflation(z, 0.0, cyl[i, 3], res)
        if rho < 0.0:
            return t
        rr = cyl[i, 2] + rho
        fx, fy = cyl[i, 0] - ox, cyl[i, 1] - oy
        along = fx * dx + fy * dy
        # cheap reject: behind, beyond the current hit, or the disc's centre too far from the line
        if along < -rr or along - rr > t or abs(fx * dy - fy * dx) > rr:
            return t
        return min(t, _ray_circle(ox, oy, dx, dy, cyl[i, 0], cyl[i, 1], rr))
    if kind == 1:
        rho = _inflation(z, box[i, 2] - box[i, 5], box[i, 2] + box[i, 5], res)
        if rho < 0.0:
            return t
        rr = math.sqrt(box[i, 3] ** 2 + box[i, 4] ** 2) + rho
        fx, fy = box[i, 0] - ox, box[i, 1] - oy
        along = fx * dx + fy * dy
        if along < -rr or along - rr > t or abs(fx * dy - fy * dx) > rr:
            return t
        return min(t, _ray_rounded_rect(ox, oy, dx, dy, box[i, 0], box[i, 1], box[i, 3], box[i, 4], box[i, 6], rho))
    u = (z - ell[i, 2]) / ell[i, 5]
    if abs(u) >= 1.0:
        return t
    w = math.sqrt(1.0 - u * u)
    # the cross-section ellipse with its semi-axes grown by res (exact on the axes, a slight
    # over-estimate of the dilated section between them)
    a, b = ell[i, 3] * w + res, ell[i, 4] * w + res
    rr = max(a, b)
    fx, fy = ell[i, 0] - ox, ell[i, 1] - oy
    along = fx * dx + fy * dy
    if along < -rr or along - rr > t or abs(fx * dy - fy * dx) > rr:
        return t
    return min(t, _ray_ellipse(ox, oy, dx, dy, ell[i, 0], ell[i, 1], a, b))


@njit(cache=True)
def _build_grid(cyl, box, ell, x0, y0, cell, nx, ny, margin):
    """Uniform 2-D grid over the region: CSR lists of the obstacles whose footprint grown by margin
    overlaps each cell (kind in 0..2, index)."""
    counts = (cyl.shape[0], box.shape[0], ell.shape[0])
    n_cells = nx * ny
    start = np.zeros(n_cells + 1, dtype=np.int64)
    for rep in range(2):
        if rep == 1:
            for c in range(n_cells):
                start[c + 1] += start[c]
            fill = start[:-1].copy()
            kinds = np.empty(start[n_cells], dtype=np.int64)
            idx = np.empty(start[n_cells], dtype=np.int64)
        for kind in range(3):
            for i in range(counts[kind]):
                cx, cy, rh, _zlo, _zhi = _bounds_of(kind, i, cyl, box, ell)
                r = rh + margin
                i0, i1 = int(math.floor((cx - r - x0) / cell)), int(math.floor((cx + r - x0) / cell))
                j0, j1 = int(math.floor((cy - r - y0) / cell)), int(math.floor((cy + r - y0) / cell))
                if i1 < 0 or j1 < 0 or i0 >= nx or j0 >= ny:
                    continue
                for gi in range(max(i0, 0), min(i1, nx - 1) + 1):
                    for gj in range(max(j0, 0), min(j1, ny - 1) + 1):
                        c = gi * ny + gj
                        if rep == 0:
                            start[c + 1] += 1
                        else:
                            kinds[fill[c]] = kind
                            idx[fill[c]] = i
                            fill[c] += 1
    return start, kinds, idx


@njit(cache=True)
def _trav_kernel(xs, ys, zs, bounds, cyl, box, ell, res, cell):
    x0, x1, y0, y1 = bounds[0], bounds[1], bounds[2], bounds[3]
    nx = max(1, int(math.ceil((x1 - x0) / cell)))
    ny = max(1, int(math.ceil((y1 - y0) / cell)))
    start, kinds, idx = _build_grid(cyl, box, ell, x0, y0, cell, nx, ny, res)
    n_dir = 8
    total = 0.0
    occupied = 0
    for iz in range(zs.shape[0]):
        z = zs[iz]
        for ix in range(xs.shape[0]):
            for iy in range(ys.shape[0]):
                ox, oy = xs[ix], ys[iy]
                gi = min(max(int((ox - x0) / cell), 0), nx - 1)
                gj = min(max(int((oy - y0) / cell), 0), ny - 1)
                occ = False
                c = gi * ny + gj
                for k in range(start[c], start[c + 1]):
                    if _sd_one(kinds[k], idx[k], ox, oy, z, cyl, box, ell) < res:
                        occ = True
                        break
                if occ:
                    occupied += 1
                    continue
                acc = 0.0
                for k in range(n_dir):
                    # AvoidBench steps along (sin, cos) of k * 45 degrees; the set of 8 directions is the same.
                    ang = 2.0 * math.pi * k / n_dir
                    dx, dy = math.sin(ang), math.cos(ang)
                    if abs(dx) < 1e-12:
                        dx = 0.0
                    if abs(dy) < 1e-12:
                        dy = 0.0
                    t = np.inf
                    if dx > 0.0:
                        t = min(t, (x1 - ox) / dx)
                    elif dx < 0.0:
                        t = min(t, (x0 - ox) / dx)
                    if dy > 0.0:
                        t = min(t, (y1 - oy) / dy)
                    elif dy < 0.0:
                        t = min(t, (y0 - oy) / dy)
                    # walk the grid cells the ray crosses (Amanatides & Woo 1987) until the nearest hit
                    # so far lies before the next cell
                    ci, cj = gi, gj
                    step_i = 1 if dx > 0.0 else (-1 if dx < 0.0 else 0)
                    step_j = 1 if dy > 0.0 else (-1 if dy < 0.0 else 0)
                    t_next_i = ((x0 + (ci + (1 if dx > 0.0 else 0)) * cell) - ox) / dx if dx != 0.0 else np.inf
                    t_next_j = ((y0 + (cj + (1 if dy > 0.0 else 0)) * cell) - oy) / dy if dy != 0.0 else np.inf
                    dt_i = cell / abs(dx) if dx != 0.0 else np.inf
                    dt_j = cell / abs(dy) if dy != 0.0 else np.inf
                    while True:
                        c = ci * ny + cj
                        for q in range(start[c], start[c + 1]):
                            t = _ray_hit(kinds[q], idx[q], ox, oy, z, dx, dy, t, res, cyl, box, ell)
                        t_exit = min(t_next_i, t_next_j)
                        if t <= t_exit:
                            break
                        if t_next_i < t_next_j:
                            ci += step_i
                            t_next_i += dt_i
                        else:
                            cj += step_j
                            t_next_j += dt_j
                        if ci < 0 or ci >= nx or cj < 0 or cj >= ny:
                            break
                    acc += max(t, 0.0)
                total += acc / n_dir
    n = zs.shape[0] * xs.shape[0] * ys.shape[0]
    return total / n, occupied / n


def traversability(world: World, res_m: float = 0.15, d_drone_m: float = 0.707, grid_step_m: float = 1.0,
                   cell_m: float = 2.0) -> TravResult:
    """TRAV as AvoidBench's Environment::getTraversability (Nous et al. 2016), on our primitives.

    Query points: a grid_step_m grid over the region bounds_xy_m x [0, height_limit_m], placed as
    AvoidBench does (n = floor(L/step) - 1 points per axis from lo + step/2 for integer L). A point
    within res_m of an obstacle (or inside) scores 0. Otherwise 8 horizontal rays at k * 45 deg
    each run to the first point within res_m of an obstacle (AvoidBench marches its point cloud
    in res steps and stops within res of a point) or to the region boundary; the point scores the
    mean ray length. TRAV is the mean over all points (occupied ones included, as 0), in metres.
    Exact for cylinders and boxes; ellipsoid sections are grown by res along their axes.
    res_m = AvoidBench's point-cloud resolution (0.15 m in task_outdoor.yaml); d_drone_m = 0.707 m.
    cell_m: the acceleration grid's cell (any size gives the same TRAV; a huge one is brute force).
    """
    if res_m < 0.0 or d_drone_m <= 0.0 or grid_step_m <= 0.0 or cell_m <= 0.0:
        raise ValueError(f"traversability: res_m={res_m}, d_drone_m={d_drone_m}, grid_step_m={grid_step_m}, "
                         f"cell_m={cell_m}; expected res_m >= 0 and positive d_drone_m, grid_step_m, cell_m")
    x0, x1, y0, y1 = world.bounds_xy_m
    xs = _avoidbench_axis(x0, x1 - x0, grid_step_m)
    ys = _avoidbench_axis(y0, y1 - y0, grid_step_m)
    zs = _avoidbench_axis(0.0, world.height_limit_m, grid_step_m)
    trav, occ = _trav_kernel(xs, ys, zs, np.array(world.bounds_xy_m), world.cylinders_m, world.boxes_m,
                             world.ellipsoids_m, float(res_m), float(min(cell_m, 1e6)))
    return TravResult(float(trav), float(trav) / d_drone_m, int(len(xs) * len(ys) * len(zs)), float(occ))


# --- plotting and the command line -----------------------------------------------------------


def draw_world(ax, world: World) -> None:
    """The obstacle map from above on a matplotlib axis: trees brown, bushes green, blocks grey."""
    from matplotlib.patches import Circle, Ellipse, Polygon

    for x, y, r, _h in world.cylinders_m:
        ax.add_patch(Circle((x, y), r, color="saddlebrown"))
    for cx, cy, _cz, rx, ry, _rz in world.ellipsoids_m:
        ax.add_patch(Ellipse((cx, cy), 2 * rx, 2 * ry, color="forestgreen", alpha=0.8))
    for cx, cy, _cz, hx, hy, _hz, yaw in world.boxes_m:
        c, s = math.cos(yaw), math.sin(yaw)
        ax.add_patch(Polygon([(cx + c * sx * hx - s * sy * hy, cy + s * sx * hx + c * sy * hy)
                              for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))], color="slategray"))


def plot_world(world: World, path: str | Path, trav: TravResult | None = None) -> None:
    """Top view of the map: obstacles, bounds, start and goal; TRAV in the title."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    trav = trav if trav is not None else traversability(world)
    fig, ax = plt.subplots(figsize=(7, 7.5))
    x0, x1, y0, y1 = world.bounds_xy_m
    draw_world(ax, world)
    ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ls="--", color="k"))
    ax.plot(*world.start_enu_m[:2], "b^", ms=10, label=f"start z={world.start_enu_m[2]:.1f} m")
    ax.plot(*world.goal_enu_m[:2], "r*", ms=14, label=f"goal z={world.goal_enu_m[2]:.1f} m")
    m = 5.0
    ax.set_xlim(x0 - m, x1 + m)
    ax.set_ylim(y0 - m, y1 + m)
    ax.set_aspect("equal")
    ax.set_xlabel("x east (m)")
    ax.set_ylabel("y north (m)")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"seed {world.seed}, Poisson r = {world.poisson_radius_m:.2f} m, {world.n_obstacles} obstacles\n"
                 f"TRAV = {trav.trav_m:.2f} m, TRAV/d_drone = {trav.trav_per_drone:.2f}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_bridge.world",
                                description="Generate a seeded obstacle map, print its TRAV, optionally plot / save it.")
    p.add_argument("--seed", type=int, default=0, help="map seed")
    p.add_argument("--radius", type=float, default=None, help="Poisson-disc radius in m (default: 2.1 + 3.2u)")
    p.add_argument("--empty", action="store_true", help="obstacle-free map (training stage 1)")
    p.add_argument("--plot", type=Path, default=None, help="write a top-view PNG here")
    p.add_argument("--save", type=Path, default=None, help="write the map as JSON here")
    p.add_argument("--load", type=Path, default=None, help="read a map JSON instead of generating one")
    p.add_argument("--hall", type=float, default=None, metavar="HALF_WIDTH_M",
                   help="wall the start-goal corridor in, HALF_WIDTH_M either side, 2 m behind the goal (enclose_in_hall)")
    args = p.parse_args(argv)
    try:
        world = World.load(args.load) if args.load else generate_world(args.seed, args.radius, obstacle_free=args.empty)
        if args.hall is not None:
            world = enclose_in_hall(world, half_width_m=args.hall)
    except (WorldFormatError, RuntimeError, ValueError) as exc:
        print(f"sim_bridge.world: {exc}", file=sys.stderr)
        return 1
    trav = traversability(world)
    print(f"seed={world.seed} poisson_radius_m={world.poisson_radius_m:.3f} obstacles={world.n_obstacles} "
          f"trav_m={trav.trav_m:.3f} trav_per_drone={trav.trav_per_drone:.3f} "
          f"start={np.round(world.start_enu_m, 2).tolist()} goal={np.round(world.goal_enu_m, 2).tolist()}")
    if args.save:
        world.save(args.save)
        print(f"wrote {args.save}")
    if args.plot:
        plot_world(world, args.plot, trav)
        print(f"wrote {args.plot}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
