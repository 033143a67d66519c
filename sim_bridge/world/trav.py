"""AvoidBench's traversability metric TRAV (Environment::getTraversability, after Nous et al. 2016),
computed analytically on the primitives."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from sim_bridge.world.model import World
from sim_bridge.world.sdf import bounds_of, sd_one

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
                cx, cy, rh, _zlo, _zhi = bounds_of(kind, i, cyl, box, ell)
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
                    if sd_one(kinds[k], idx[k], ox, oy, z, cyl, box, ell) < res:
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
