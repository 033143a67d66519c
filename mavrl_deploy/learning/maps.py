"""Map sampling for training and evaluation: seeded sim_bridge worlds per stage, iteration and Poisson radius."""

from __future__ import annotations

import numpy as np

from sim_bridge.env import EnvConfig, MapInfo, make_map_info

# Disjoint seed ranges so no evaluation map is ever a training map.
STAGE1_SEED_BASE = 100_000
COLLECT_SEED_BASE = 200_000
STAGE5_SEED_BASE = 300_000
EVAL_SEED_BASE = 1_000_000


def make_map(seed: int, radius_m: float | None, cfg: EnvConfig, map_id: int | None = None) -> MapInfo:
    """A world with Poisson-disc radius radius_m (None: obstacle-free, stage 1) and its TRAV."""
    from sim_bridge.world.generator import generate_world

    if radius_m is None:
        world = generate_world(int(seed), obstacle_free=True)
        return make_map_info(world, cfg, map_id if map_id is not None else seed, trav_m=float("inf"))
    world = generate_world(int(seed), poisson_radius_m=float(radius_m))
    return make_map_info(world, cfg, map_id if map_id is not None else seed)


def curriculum_radius(iteration: int, warmup_iters: int, warmup_radius_m: tuple[float, float],
                      radius_m: tuple[float, float], seed: int) -> float:
    """Stage 5's radius for one iteration: U(warm-up range) first, then r = lo + (hi - lo) u (paper: 3.0 + 2.4 u)."""
    u = np.random.default_rng([seed, iteration]).uniform()
    lo, hi = warmup_radius_m if iteration < warmup_iters else radius_m
    return float(lo + (hi - lo) * u)
