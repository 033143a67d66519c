"""Top-view drawings of a world (matplotlib)."""

from __future__ import annotations

import math
from pathlib import Path

from sim_bridge.world.model import World
from sim_bridge.world.trav import TravResult, traversability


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
