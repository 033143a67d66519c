"""Exact depth by ray casting (numba) of cylinders, boxes, ellipsoids and the ground; z16 quantisation."""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mavrl_deploy.frames import quat_to_matrix
from mavrl_deploy.records import CameraIntrinsics
from sim_bridge.world.model import World

NEAR_PLANE_M = 1e-3


# --- slab clipping (t = depth when the direction has unit optical z) ------------------------------


@njit(cache=True, error_model="numpy")
def clip_slab(o, d, lo, hi, t0, t1):
    if abs(d) < 1e-15:
        if o < lo or o > hi:
            return 1.0, 0.0
        return t0, t1
    ta, tb = (lo - o) / d, (hi - o) / d
    if ta > tb:
        ta, tb = tb, ta
    return max(t0, ta), min(t1, tb)


# --- the 6-DoF renderer ------------------------------------------------------------------------


@njit(cache=True, error_model="numpy")
def _corners(kind, i, cyl, box, ell, out):
    """The 8 corners (world) of a box bounding obstacle i; bit 0/1/2 of the index picks the x/y/z side."""
    for k in range(8):
        sx = 1.0 if k & 1 else -1.0
        sy = 1.0 if k & 2 else -1.0
        top = (k & 4) != 0
        if kind == 0:
            out[k, 0] = cyl[i, 0] + sx * cyl[i, 2]
            out[k, 1] = cyl[i, 1] + sy * cyl[i, 2]
            out[k, 2] = cyl[i, 3] if top else 0.0
        elif kind == 1:
            c, s = math.cos(box[i, 6]), math.sin(box[i, 6])
            out[k, 0] = box[i, 0] + c * sx * box[i, 3] - s * sy * box[i, 4]
            out[k, 1] = box[i, 1] + s * sx * box[i, 3] + c * sy * box[i, 4]
            out[k, 2] = box[i, 2] + (box[i, 5] if top else -box[i, 5])
        else:
            out[k, 0] = ell[i, 0] + sx * ell[i, 3]
            out[k, 1] = ell[i, 1] + sy * ell[i, 4]
            out[k, 2] = ell[i, 2] + (ell[i, 5] if top else -ell[i, 5])


@njit(cache=True, error_model="numpy")
def _screen_rect(corners_w, rot, o, fx, fy, cx, cy, w, h, far):
    """Pixel rectangle (u0, u1, v0, v1) covering the box's part in front of the near plane; u0 > u1 = none.

    Exact bound of the clipped box: corners in front plus the near-plane crossings of its 12 edges.
    """
    pc = np.empty((8, 3))
    zmin = np.inf
    for k in range(8):
        px, py, pz = corners_w[k, 0] - o[0], corners_w[k, 1] - o[1], corners_w[k, 2] - o[2]
        for j in range(3):
            pc[k, j] = rot[0, j] * px + rot[1, j] * py + rot[2, j] * pz
        zmin = min(zmin, pc[k, 2])
    if zmin > far:
        return 1, 0, 1, 0
    umin, umax, vmin, vmax = np.inf, -np.inf, np.inf, -np.inf
    any_front = False
    for k in range(8):
        if pc[k, 2] >= NEAR_PLANE_M:
            any_front = True
            u = cx + fx * pc[k, 0] / pc[k, 2]
            v = cy + fy * pc[k, 1] / pc[k, 2]
            umin, umax, vmin, vmax = min(umin, u), max(umax, u), min(vmin, v), max(vmax, v)
    if not any_front:
        return 1, 0, 1, 0
    for a in range(8):
        for bit in (1, 2, 4):
            b = a | bit
            if b == a:
                continue
            za, zb = pc[a, 2] - NEAR_PLANE_M, pc[b, 2] - NEAR_PLANE_M
            if (za < 0.0) != (zb < 0.0):
                t = za / (za - zb)
                x = pc[a, 0] + t * (pc[b, 0] - pc[a, 0])
                y = pc[a, 1] + t * (pc[b, 1] - pc[a, 1])
                u = cx + fx * x / NEAR_PLANE_M
                v = cy + fy * y / NEAR_PLANE_M
                umin, umax, vmin, vmax = min(umin, u), max(umax, u), min(vmin, v), max(vmax, v)
    u0 = max(0, int(math.floor(max(umin, -1.0))))
    u1 = min(w - 1, int(math.ceil(min(umax, w + 1.0))))
    v0 = max(0, int(math.floor(max(vmin, -1.0))))
    v1 = min(h - 1, int(math.ceil(min(vmax, h + 1.0))))
    return u0, u1, v0, v1


@njit(cache=True, error_model="numpy")
def _render_kernel(cyl, box, ell, rot, o, fx, fy, cx, cy, far, out):
    h, w = out.shape
    if o[2] <= 0.0:
        out[:, :] = 0.0   # at or under the ground: the sensor sees nothing valid
        return
    # Each obstacle's screen rectangle (a z-buffer over rectangles); then rows, so that the
    # per-pixel ray arrays are shared by all obstacles and the inner loops are branch-free
    # (selects, not min/max builtins) and vectorise.
    counts = (cyl.shape[0], box.shape[0], ell.shape[0])
    n = counts[0] + counts[1] + counts[2]
    rect = np.empty((n, 4), dtype=np.int64)
    kind_of = np.empty(n, dtype=np.int64)
    index_of = np.empty(n, dtype=np.int64)
    corners = np.empty((8, 3))
    m = 0
    for kind in range(3):
        for i in range(counts[kind]):
            _corners(kind, i, cyl, box, ell, corners)
            u0, u1, v0, v1 = _screen_rect(corners, rot, o, fx, fy, cx, cy, w, h, far)
            if u0 > u1 or v0 > v1:
                continue
            rect[m, 0], rect[m, 1], rect[m, 2], rect[m, 3] = u0, u1, v0, v1
            kind_of[m], index_of[m] = kind, i
            m += 1
    xs = np.empty(w)
    for u in range(w):
        xs[u] = (u - cx) / fx
    dxs, dys, dzs, a_xy, inv_a, inv_dz = np.empty(w), np.empty(w), np.empty(w), np.empty(w), np.empty(w), np.empty(w)
    ox, oy, oz = o[0], o[1], o[2]
    r00, r10, r20 = rot[0, 0], rot[1, 0], rot[2, 0]
    # Hot-loop rules on this slow CPU (measured): selects instead of min/max, '|' instead of 'or',
    # loops over slices from 0 (no negative-index wraparound), numpy error model (no zero checks):
    # then LLVM vectorises them, ~20x faster than the plain scalar loop.
    for v in range(h):
        yn = (v - cy) / fy
        bx = rot[0, 1] * yn + rot[0, 2]
        by = rot[1, 1] * yn + rot[1, 2]
        bz = rot[2, 1] * yn + rot[2, 2]
        row = out[v]
        for u in range(w):
            x = xs[u]
            dx = r00 * x + bx
            dy = r10 * x + by
            dz = r20 * x + bz
            dxs[u] = dx
            dys[u] = dy
            dzs[u] = dz
            a = dx * dx + dy * dy
            a = a if a > 1e-30 else 1e-30          # a vertical ray: huge, finite slab parameters, no NaN
            a_xy[u] = a
            inv_a[u] = 1.0 / a
            idz = 1.0 / (dz if (dz > 1e-30) | (dz < -1e-30) else 1e-30)
            inv_dz[u] = idz
            row[u] = -oz * idz if dz < -1e-12 else np.inf   # the ground plane z = 0
        for j in range(m):
            if v < rect[j, 2] or v > rect[j, 3]:
                continue
            u0, u1, kind, i = rect[j, 0], rect[j, 1], kind_of[j], index_of[j]
            r_, dx_, dy_, dz_ = row[u0:u1 + 1], dxs[u0:u1 + 1], dys[u0:u1 + 1], dzs[u0:u1 + 1]
            a_, ia_, iz_ = a_xy[u0:u1 + 1], inv_a[u0:u1 + 1], inv_dz[u0:u1 + 1]
            nu = u1 - u0 + 1
            if kind == 0:
                ex, ey = ox - cyl[i, 0], oy - cyl[i, 1]
                c = ex * ex + ey * ey - cyl[i, 2] * cyl[i, 2]
                zb, zt = -oz, cyl[i, 3] - oz
                for u in range(nu):
                    b = ex * dx_[u] + ey * dy_[u]
                    disc = b * b - a_[u] * c
                    sq = np.sqrt(disc if disc > 0.0 else 0.0)
                    t_in, t_out = (-b - sq) * ia_[u], (-b + sq) * ia_[u]
                    ta, tb = zb * iz_[u], zt * iz_[u]
                    lo = ta if ta < tb else tb
                    hi = tb if ta < tb else ta
                    t0 = t_in if t_in > lo else lo
                    t1 = t_out if t_out < hi else hi
                    t = t0 if t0 > 0.0 else 0.0
                    t = t if (disc >= 0.0) & (t0 <= t1) & (t1 >= 0.0) else np.inf
                    r_[u] = t if t < r_[u] else r_[u]
            elif kind == 1:
                cb, sb = math.cos(box[i, 6]), math.sin(box[i, 6])
                lx = cb * (ox - box[i, 0]) + sb * (oy - box[i, 1])
                ly = -sb * (ox - box[i, 0]) + cb * (oy - box[i, 1])
                hx, hy = box[i, 3], box[i, 4]
                zb, zt = box[i, 2] - box[i, 5] - oz, box[i, 2] + box[i, 5] - oz
                for u in range(nu):
                    ldx = cb * dx_[u] + sb * dy_[u]
                    ldy = -sb * dx_[u] + cb * dy_[u]
                    ldx = ldx if (ldx > 1e-30) | (ldx < -1e-30) else 1e-30
                    ldy = ldy if (ldy > 1e-30) | (ldy < -1e-30) else 1e-30
                    ix, iy = 1.0 / ldx, 1.0 / ldy
                    ta, tb = (-hx - lx) * ix, (hx - lx) * ix
                    lo = ta if ta < tb else tb
                    hi = tb if ta < tb else ta
                    ta, tb = (-hy - ly) * iy, (hy - ly) * iy
                    lo2 = ta if ta < tb else tb
                    hi2 = tb if ta < tb else ta
                    lo = lo2 if lo2 > lo else lo
                    hi = hi2 if hi2 < hi else hi
                    ta, tb = zb * iz_[u], zt * iz_[u]
                    lo2 = ta if ta < tb else tb
                    hi2 = tb if ta < tb else ta
                    lo = lo2 if lo2 > lo else lo
                    hi = hi2 if hi2 < hi else hi
                    t = lo if lo > 0.0 else 0.0
                    t = t if (lo <= hi) & (hi >= 0.0) else np.inf
                    r_[u] = t if t < r_[u] else r_[u]
            else:
                rx, ry, rz = ell[i, 3], ell[i, 4], ell[i, 5]
                fx0, fy0, fz0 = (ox - ell[i, 0]) / rx, (oy - ell[i, 1]) / ry, (oz - ell[i, 2]) / rz
                c = fx0 * fx0 + fy0 * fy0 + fz0 * fz0 - 1.0
                if c <= 0.0:   # the camera is inside: it sees nothing valid there
                    for u in range(nu):
                        r_[u] = 0.0
                    continue
                irx, iry, irz = 1.0 / rx, 1.0 / ry, 1.0 / rz
                for u in range(nu):
                    gx, gy, gz = dx_[u] * irx, dy_[u] * iry, dz_[u] * irz
                    a = gx * gx + gy * gy + gz * gz
                    b = fx0 * gx + fy0 * gy + fz0 * gz
                    disc = b * b - a * c
                    t = (-b - np.sqrt(disc if disc > 0.0 else 0.0)) / a
                    t = t if (disc >= 0.0) & (b < 0.0) else np.inf
                    r_[u] = t if t < r_[u] else r_[u]


def pose_arrays(cam_pos_enu_m, q_enu_cam) -> tuple[np.ndarray, np.ndarray]:
    o = np.ascontiguousarray(np.asarray(cam_pos_enu_m, dtype=np.float64).reshape(-1))
    q = np.asarray(q_enu_cam, dtype=np.float64).reshape(-1)
    if o.shape != (3,) or not np.all(np.isfinite(o)):
        raise ValueError(f"camera: cam_pos_enu_m = {cam_pos_enu_m!r}; expected 3 finite numbers (m, ENU)")
    if q.shape != (4,):
        raise ValueError(f"camera: q_enu_cam = {q_enu_cam!r}; expected a quaternion (w, x, y, z)")
    return o, np.ascontiguousarray(quat_to_matrix(q))


def render_depth_m(world: World, intrinsics: CameraIntrinsics, cam_pos_enu_m, q_enu_cam,
                   max_range_m: float = 65.0, out: np.ndarray | None = None) -> np.ndarray:
    """Exact optical-axis depth (H, W) float64 in metres, inf where nothing is hit (0 under the ground).

    Obstacles wholly beyond max_range_m are skipped (their pixels may read inf or the ground).
    out: an optional (H, W) float64 C-contiguous buffer to render into (and return)."""
    o, rot = pose_arrays(cam_pos_enu_m, q_enu_cam)
    shape = (intrinsics.height_px, intrinsics.width_px)
    if out is None:
        out = np.empty(shape)
    elif out.shape != shape or out.dtype != np.float64 or not out.flags.c_contiguous:
        raise ValueError(f"render_depth_m: out {out.dtype} {out.shape}; expected C-contiguous float64 {shape}")
    _render_kernel(world.cylinders_m, world.boxes_m, world.ellipsoids_m, rot, o, float(intrinsics.fx_px),
                   float(intrinsics.fy_px), float(intrinsics.cx_px), float(intrinsics.cy_px), float(max_range_m), out)
    return out


@njit(cache=True, error_model="numpy")
def _quantize(depth_m, dmin, dmax, out):
    h, w = depth_m.shape
    for v in range(h):
        zr, orow = depth_m[v], out[v]
        for u in range(w):
            z = zr[u]
            z = z if (z >= dmin) & (z <= dmax) else 0.0
            orow[u] = np.uint16(z * 1000.0 + 0.5)


def depth_m_to_mm(depth_m: np.ndarray, depth_min_m: float, depth_max_m: float) -> np.ndarray:
    """Metres (inf / NaN / 0 = none) -> z16 millimetres with the sensor's range limits (0 outside)."""
    check_range("depth_m_to_mm", depth_min_m, depth_max_m)
    d = np.ascontiguousarray(depth_m, dtype=np.float64)
    out = np.empty(d.shape, dtype=np.uint16)
    _quantize(d, float(depth_min_m), float(depth_max_m), out)
    return out


def check_range(where: str, depth_min_m: float, depth_max_m: float) -> None:
    if not (0.0 <= depth_min_m < depth_max_m <= 65.535):
        raise ValueError(f"{where}: depth range [{depth_min_m}, {depth_max_m}] m; expected 0 <= min < max <= 65.535 "
                         "(z16 millimetres)")


def render_depth_mm(world: World, intrinsics: CameraIntrinsics, cam_pos_enu_m, q_enu_cam,
                    depth_min_m: float = 0.2, depth_max_m: float = 10.0) -> np.ndarray:
    """Noise-free z16 depth (H, W) uint16 mm of the world seen from a full 6-DoF camera pose."""
    check_range("render_depth_mm", depth_min_m, depth_max_m)
    depth = render_depth_m(world, intrinsics, cam_pos_enu_m, q_enu_cam, max_range_m=depth_max_m)
    return depth_m_to_mm(depth, depth_min_m, depth_max_m)
