"""A world: its obstacles, bounds, start and goal, the config that lays it out, and its JSON file."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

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
