"""`python -m sim_bridge.world`: generate (or load) a map, print its TRAV, plot or save it."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from sim_bridge.world.generator import enclose_in_hall, generate_world
from sim_bridge.world.model import World, WorldFormatError
from sim_bridge.world.plot import plot_world
from sim_bridge.world.trav import traversability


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
