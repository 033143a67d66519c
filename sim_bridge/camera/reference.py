"""The naive numpy renderer: the reference for tests and the benchmark baseline."""

from __future__ import annotations

import math

import numpy as np

from mavrl_deploy.records import CameraIntrinsics
from sim_bridge.camera.render import pose_arrays
from sim_bridge.world.model import World


def render_depth_reference_numpy(world: World, intrinsics: CameraIntrinsics, cam_pos_enu_m, q_enu_cam) -> np.ndarray:
    """The same exact depth (m, inf = nothing) as render_depth_m, the naive way: every obstacle is
    tested against every pixel, vectorised over pixels with numpy. Slow; for tests and the bench."""
    o, rot = pose_arrays(cam_pos_enu_m, q_enu_cam)
    h, w = intrinsics.height_px, intrinsics.width_px
    if o[2] <= 0.0:
        return np.zeros((h, w))
    xn = (np.arange(w) - intrinsics.cx_px) / intrinsics.fx_px
    yn = (np.arange(h) - intrinsics.cy_px) / intrinsics.fy_px
    xg, yg = np.meshgrid(xn, yn)
    d = np.einsum("ij,hwj->hwi", rot, np.stack([xg, yg, np.ones_like(xg)], axis=-1))
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(dz < -1e-12, -o[2] / dz, np.inf)

        def slab(oc, dc, lo, hi, t0, t1):
            ta, tb = (lo - oc) / dc, (hi - oc) / dc
            par = np.abs(dc) < 1e-15
            inside = (oc >= lo) & (oc <= hi)
            t_lo = np.where(par, np.where(inside, -np.inf, np.inf), np.minimum(ta, tb))
            t_hi = np.where(par, np.where(inside, np.inf, -np.inf), np.maximum(ta, tb))
            return np.maximum(t0, t_lo), np.minimum(t1, t_hi)

        def finish(t0, t1):
            return np.where((t0 <= t1) & (t1 >= 0.0), np.maximum(t0, 0.0), np.inf)

        neg, pos = np.full((h, w), -np.inf), np.full((h, w), np.inf)
        a = dx * dx + dy * dy
        for cx, cy, r, ht in world.cylinders_m:
            t0, t1 = slab(o[2], dz, 0.0, ht, neg, pos)
            fx_, fy_ = o[0] - cx, o[1] - cy
            b = fx_ * dx + fy_ * dy
            c = fx_ * fx_ + fy_ * fy_ - r * r
            disc = b * b - a * c
            sq = np.sqrt(np.maximum(disc, 0.0))
            vertical = a < 1e-18
            t0 = np.where(vertical, np.where(c > 0, np.inf, t0), np.maximum(t0, (-b - sq) / a))
            t1 = np.where(vertical, t1, np.minimum(t1, (-b + sq) / a))
            t = np.where(~vertical & (disc < 0.0), np.inf, finish(t0, t1))
            depth = np.minimum(depth, t)
        for cx, cy, cz, hx, hy, hz, yaw in world.boxes_m:
            c, s = math.cos(yaw), math.sin(yaw)
            lx, ly = c * (o[0] - cx) + s * (o[1] - cy), -s * (o[0] - cx) + c * (o[1] - cy)
            t0, t1 = slab(lx, c * dx + s * dy, -hx, hx, neg, pos)
            t0, t1 = slab(ly, -s * dx + c * dy, -hy, hy, t0, t1)
            t0, t1 = slab(o[2] - cz, dz, -hz, hz, t0, t1)
            depth = np.minimum(depth, finish(t0, t1))
        for cx, cy, cz, rx, ry, rz in world.ellipsoids_m:
            f = np.array([(o[0] - cx) / rx, (o[1] - cy) / ry, (o[2] - cz) / rz])
            gx, gy, gz = dx / rx, dy / ry, dz / rz
            qa = gx * gx + gy * gy + gz * gz
            qb = f[0] * gx + f[1] * gy + f[2] * gz
            qc = float(f @ f) - 1.0
            disc = qb * qb - qa * qc
            t = np.where((disc >= 0.0) & (qb < 0.0), (-qb - np.sqrt(np.maximum(disc, 0.0))) / qa, np.inf)
            depth = np.minimum(depth, 0.0 if qc <= 0.0 else t)
    return depth
