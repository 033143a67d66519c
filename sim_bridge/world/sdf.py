"""Exact signed distances to the obstacle primitives and swept-segment clearance (numba kernels)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit

from sim_bridge.world.model import World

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
def sd_one(kind, i, px, py, pz, cyl, box, ell):
    if kind == 0:
        return _sd_cylinder(px, py, pz, cyl[i, 0], cyl[i, 1], cyl[i, 2], cyl[i, 3])
    if kind == 1:
        return _sd_box(px, py, pz, box[i, 0], box[i, 1], box[i, 2], box[i, 3], box[i, 4], box[i, 5], box[i, 6])
    return _sd_ellipsoid(px, py, pz, ell[i, 0], ell[i, 1], ell[i, 2], ell[i, 3], ell[i, 4], ell[i, 5])


@njit(cache=True)
def bounds_of(kind, i, cyl, box, ell):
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
            cx, cy, rh, zlo, zhi = bounds_of(kind, i, cyl, box, ell)
            if _lower_bound(px, py, pz, cx, cy, rh, zlo, zhi) >= best:
                continue
            d = sd_one(kind, i, px, py, pz, cyl, box, ell)
            if d < best:
                best = d
    return best


@njit(cache=True)
def _within(px, py, pz, margin, cyl, box, ell):
    """True if the point is inside, or within `margin` of, any obstacle."""
    counts = (cyl.shape[0], box.shape[0], ell.shape[0])
    for kind in range(3):
        for i in range(counts[kind]):
            cx, cy, rh, zlo, zhi = bounds_of(kind, i, cyl, box, ell)
            if _lower_bound(px, py, pz, cx, cy, rh, zlo, zhi) >= margin:
                continue
            if sd_one(kind, i, px, py, pz, cyl, box, ell) < margin:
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
                cx, cy, rh, zlo, zhi = bounds_of(kind, i, cyl, box, ell)
                # The signed distance is 1-Lipschitz: nothing on the segment is nearer than this.
                if _lower_bound(mx, my, mz, cx, cy, rh, zlo, zhi) - 0.5 * length >= best:
                    continue
                # The signed distance to a convex set is convex along a line, so golden-section search
                # finds its minimum over the segment (to tol_m along it).
                fa = sd_one(kind, i, ax, ay, az, cyl, box, ell)
                fb = sd_one(kind, i, ax + dx, ay + dy, az + dz, cyl, box, ell)
                m = min(fa, fb)
                if length > tol_m:
                    lo, hi = 0.0, 1.0
                    t1 = hi - _INV_PHI * (hi - lo)
                    t2 = lo + _INV_PHI * (hi - lo)
                    f1 = sd_one(kind, i, ax + t1 * dx, ay + t1 * dy, az + t1 * dz, cyl, box, ell)
                    f2 = sd_one(kind, i, ax + t2 * dx, ay + t2 * dy, az + t2 * dz, cyl, box, ell)
                    while (hi - lo) * length > tol_m:
                        if f1 < f2:
                            hi, t2, f2 = t2, t1, f1
                            t1 = hi - _INV_PHI * (hi - lo)
                            f1 = sd_one(kind, i, ax + t1 * dx, ay + t1 * dy, az + t1 * dz, cyl, box, ell)
                        else:
                            lo, t1, f1 = t1, t2, f2
                            t2 = lo + _INV_PHI * (hi - lo)
                            f2 = sd_one(kind, i, ax + t2 * dx, ay + t2 * dy, az + t2 * dz, cyl, box, ell)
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
