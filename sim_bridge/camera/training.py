"""The batched level (yaw-only) camera renderer that training uses, with the parametric error fused in."""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import njit, prange

from mavrl_deploy.records import TRAINING_CAMERA, CameraIntrinsics
from sim_bridge.camera.noise import StereoNoiseParams, noise_row
from sim_bridge.camera.render import check_range, clip_slab
from sim_bridge.camera.rng import frame_key
from sim_bridge.world.model import World


@njit(cache=True, error_model="numpy")
def _prism_column(col, z_in, z_out, pz, zlo, zhi, fy, cy):
    """Draw one image column's hits of a vertical prism whose footprint the column's ray crosses on [z_in, z_out]."""
    h = col.shape[0]
    if z_in > 0.0:
        v0 = max(0, int(math.ceil(cy + fy * (pz - zhi) / z_in)))
        v1 = min(h - 1, int(math.floor(cy + fy * (pz - zlo) / z_in)))
        if v0 <= v1:
            seg = col[v0:v1 + 1]
            for k in range(seg.shape[0]):
                seg[k] = z_in if z_in < seg[k] else seg[k]
        z_start = z_in
    else:
        if zlo <= pz <= zhi:
            col[:] = 0.0   # inside the obstacle
            return
        z_start = 0.0
    if pz > zhi:   # the top face, seen from above: depth (pz - zhi) / s_v on [z_start, z_out]
        v0 = max(0, int(math.ceil(cy + fy * (pz - zhi) / z_out)))
        v1 = h - 1 if z_start <= 0.0 else min(h - 1, int(math.floor(cy + fy * (pz - zhi) / z_start)))
        for v in range(v0, v1 + 1):
            sv = (v - cy) / fy
            if sv > 0.0:
                zt = (pz - zhi) / sv
                col[v] = zt if zt < col[v] else col[v]
    elif pz < zlo:   # the bottom face, seen from below
        v0 = 0 if z_start <= 0.0 else max(0, int(math.ceil(cy + fy * (pz - zlo) / z_start)))
        v1 = min(h - 1, int(math.floor(cy + fy * (pz - zlo) / z_out)))
        for v in range(v0, v1 + 1):
            sv = (v - cy) / fy
            if sv < 0.0:
                zb = (pz - zlo) / sv
                col[v] = zb if zb < col[v] else col[v]


@njit(cache=True, error_model="numpy")
def _column_range(fwd, lat, radius, fx, cx, w):
    """Columns whose rays can meet a disc at (forward, right-lateral) offset with the given radius."""
    dist = math.sqrt(fwd * fwd + lat * lat)
    if dist <= radius:
        return 0, w - 1
    centre = math.atan2(lat, fwd)
    half = math.asin(radius / dist)
    lo, hi = centre - half, centre + half
    lim = 0.5 * math.pi - 1e-9
    if hi <= -lim or lo >= lim:
        return 1, 0
    lo, hi = max(lo, -lim), min(hi, lim)
    u0 = max(0, int(math.floor(cx + fx * math.tan(lo))))
    u1 = min(w - 1, int(math.ceil(cx + fx * math.tan(hi))))
    return u0, u1


@njit(cache=True, error_model="numpy")
def _render_level_one(cyl, box, ell, px, py, pz, yaw, fx, fy, cx, cy, far, buf, ground):
    """One level camera into buf (W, H), COLUMN-major: a level camera's work runs down columns."""
    w, h = buf.shape
    if pz <= 0.0:
        buf[:, :] = 0.0
        return
    for v in range(h):
        sv = (v - cy) / fy
        ground[v] = pz / sv if sv > 1e-12 else np.inf   # the ground is constant along a level camera's rows
    for u in range(w):
        buf[u, :] = ground
    c, s = math.cos(yaw), math.sin(yaw)
    # the optical axis is (c, s, 0), image right is (s, -c, 0); a column's ray is h_u - s_v * z_hat
    counts = (cyl.shape[0], box.shape[0], ell.shape[0])
    cb, sb, lx, ly = 1.0, 0.0, 0.0, 0.0
    for kind in range(3):
        for i in range(counts[kind]):
            if kind == 0:
                ox, oy, rh, zlo, zhi = cyl[i, 0], cyl[i, 1], cyl[i, 2], 0.0, cyl[i, 3]
            elif kind == 1:
                ox, oy = box[i, 0], box[i, 1]
                rh = math.sqrt(box[i, 3] ** 2 + box[i, 4] ** 2)
                zlo, zhi = box[i, 2] - box[i, 5], box[i, 2] + box[i, 5]
            else:
                ox, oy, rh = ell[i, 0], ell[i, 1], max(ell[i, 3], ell[i, 4])
                zlo, zhi = ell[i, 2] - ell[i, 5], ell[i, 2] + ell[i, 5]
            ex, ey = ox - px, oy - py
            fwd = c * ex + s * ey
            if fwd + rh <= 0.0 or fwd - rh > far:
                continue
            lat = s * ex - c * ey
            u0, u1 = _column_range(fwd, lat, rh, fx, cx, w)
            if kind == 1:
                cb, sb = math.cos(box[i, 6]), math.sin(box[i, 6])
                lx, ly = cb * (px - ox) + sb * (py - oy), -sb * (px - ox) + cb * (py - oy)
            for u in range(u0, u1 + 1):
                au = (u - cx) / fx
                hx, hy = c + au * s, s - au * c
                col = buf[u]
                if kind == 0:
                    a = hx * hx + hy * hy
                    b = -(ex * hx + ey * hy)
                    cc = ex * ex + ey * ey - rh * rh
                    disc = b * b - a * cc
                    if disc < 0.0:
                        continue
                    sq = math.sqrt(disc)
                    z_in, z_out = (-b - sq) / a, (-b + sq) / a
                    if z_out <= 0.0:
                        continue
                    _prism_column(col, z_in, z_out, pz, zlo, zhi, fy, cy)
                elif kind == 1:
                    ldx, ldy = cb * hx + sb * hy, -sb * hx + cb * hy
                    t0, t1 = clip_slab(lx, ldx, -box[i, 3], box[i, 3], -np.inf, np.inf)
                    t0, t1 = clip_slab(ly, ldy, -box[i, 4], box[i, 4], t0, t1)
                    if t0 > t1 or t1 <= 0.0:
                        continue
                    _prism_column(col, t0, t1, pz, zlo, zhi, fy, cy)
                else:
                    rx, ry, rz = ell[i, 3], ell[i, 4], ell[i, 5]
                    fx0, fy0, fz0 = -ex / rx, -ey / ry, (pz - ell[i, 2]) / rz
                    gx, gy = hx / rx, hy / ry
                    a2 = gx * gx + gy * gy
                    b2 = fx0 * gx + fy0 * gy
                    c2 = fx0 * fx0 + fy0 * fy0 - 1.0
                    disc = b2 * b2 - a2 * c2
                    if disc < 0.0:
                        continue
                    sq = math.sqrt(disc)
                    z1, z2 = (-b2 - sq) / a2, (-b2 + sq) / a2
                    if z2 <= 0.0:
                        continue
                    c3 = c2 + fz0 * fz0
                    if c3 <= 0.0:
                        col[:] = 0.0   # inside the ellipsoid
                        continue
                    z1 = max(z1, 1e-9)
                    s_lo = min((pz - zhi) / z1, (pz - zhi) / z2)
                    s_hi = max((pz - zlo) / z1, (pz - zlo) / z2)
                    v0 = max(0, int(math.ceil(cy + fy * max(s_lo, -1e6))))
                    v1 = min(h - 1, int(math.floor(cy + fy * min(s_hi, 1e6))))
                    if v0 > v1:
                        continue
                    seg = col[v0:v1 + 1]
                    irz, ify = 1.0 / rz, 1.0 / fy
                    for k in range(seg.shape[0]):
                        gz = -((v0 + k - cy) * ify) * irz
                        a3 = a2 + gz * gz
                        b3 = b2 + fz0 * gz
                        d3 = b3 * b3 - a3 * c3
                        t = (-b3 - np.sqrt(d3 if d3 > 0.0 else 0.0)) / a3
                        t = t if (d3 >= 0.0) & (b3 < 0.0) else np.inf
                        seg[k] = t if t < seg[k] else seg[k]


@njit(cache=True, parallel=True, nogil=True, error_model="numpy")
def _render_level_batch(cyl, box, ell, pos, yaw, fx, fy, cx, cy, dmin, dmax, noise, fb, baseline_m, subpixel_px,
                        fly_prob, edge_rel, shadows, seed, step, n_chunks, out):
    n, h, w = out.shape
    # one scratch per chunk, reused frame after frame: fresh 0.5 MB buffers cost page faults per frame
    col_major = np.empty((n_chunks, w, h))
    padded_row = np.empty((n_chunks, w + 2))
    ground = np.empty((n_chunks, h))
    for t in prange(n_chunks):
        buf, prow = col_major[t], padded_row[t]
        for b in range(t, n, n_chunks):
            # obstacles a little beyond range still matter: the noise can pull them into range
            _render_level_one(cyl, box, ell, pos[b, 0], pos[b, 1], pos[b, 2], yaw[b], fx, fy, cx, cy,
                              1.1 * dmax + 0.5, buf, ground[t])
            key = frame_key(seed, step, b)
            frame = out[b]
            for v in range(h):
                for u in range(w):
                    prow[u + 1] = buf[u, v]
                prow[0], prow[w + 1] = buf[0, v], buf[w - 1, v]
                noise_row(prow, frame[v], v, dmin, dmax, noise, fx, fb, baseline_m, subpixel_px, fly_prob, edge_rel,
                           shadows, key)


def render_training_batch(world: World, pos_enu_m: np.ndarray, yaw_enu_rad: np.ndarray,
                          intrinsics: CameraIntrinsics = TRAINING_CAMERA, depth_min_m: float = 0.2,
                          depth_max_m: float = 10.0, noise: str = "parametric",
                          noise_params: StereoNoiseParams = StereoNoiseParams(), seed: int = 0,
                          step: int = 0, out: np.ndarray | None = None) -> np.ndarray:
    """(B, H, W) uint16 z16 frames from level (yaw-only, paper Eq. 3) cameras at pos_enu_m (B, 3).

    The training env's hot path: a level camera sees a vertical prism (tree, block) at the same
    depth down each image column and the ground at one depth per row, so each column costs one 2-D
    ray test per nearby obstacle; frames run in parallel over the batch (numba prange). noise is
    "parametric" (what training uses) or "off"; the noise of frame b depends only on (seed, step, b).
    pos_enu_m is the camera's optical centre; yaw_enu_rad its heading (from +x, CCW).
    out: an optional (B, H, W) uint16 C-contiguous array to write into (and return); reusing one
    saves the page faults of a fresh array every step.
    """
    if noise not in ("off", "parametric"):
        raise ValueError(f"render_training_batch: noise = {noise!r}; expected 'off' or 'parametric' "
                         "(use DepthCamera for 'sgm')")
    pos = np.ascontiguousarray(np.asarray(pos_enu_m, dtype=np.float64))
    yaw = np.ascontiguousarray(np.asarray(yaw_enu_rad, dtype=np.float64).reshape(-1))
    if pos.ndim != 2 or pos.shape[1] != 3 or yaw.shape != (pos.shape[0],):
        raise ValueError(f"render_training_batch: pos_enu_m {pos.shape}, yaw_enu_rad {yaw.shape}; expected (B, 3), (B,)")
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(yaw))):
        raise ValueError("render_training_batch: pos_enu_m / yaw_enu_rad hold non-finite values")
    check_range("render_training_batch", depth_min_m, depth_max_m)
    shape = (pos.shape[0], intrinsics.height_px, intrinsics.width_px)
    if out is None:
        out = np.empty(shape, dtype=np.uint16)
    elif out.shape != shape or out.dtype != np.uint16 or not out.flags.c_contiguous:
        raise ValueError(f"render_training_batch: out {out.dtype} {out.shape}; expected C-contiguous uint16 {shape}")
    if pos.shape[0] == 0:
        return out
    p = noise_params
    fx_noise = float(p.focal_px if p.focal_px is not None else intrinsics.fx_px)
    n_chunks = max(1, min(numba.get_num_threads(), pos.shape[0]))
    _render_level_batch(world.cylinders_m, world.boxes_m, world.ellipsoids_m, pos, yaw, float(intrinsics.fx_px),
                        float(intrinsics.fy_px), float(intrinsics.cx_px), float(intrinsics.cy_px), float(depth_min_m),
                        float(depth_max_m), noise == "parametric", fx_noise * p.baseline_m, p.baseline_m, p.subpixel_px,
                        p.flying_pixel_prob, p.edge_rel_jump, p.shadows, np.uint64(seed), np.uint64(step), n_chunks, out)
    return out
