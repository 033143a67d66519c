"""Depth camera for a World: exact ray casting (numba) of cylinders, boxes, ellipsoids and the ground,
with a switchable stereo error model, a batched level-camera fast path for training, and a naive
numpy renderer kept as the reference and the benchmark baseline.

Conventions: the camera OPTICAL frame is x right, y down, z forward; q_enu_cam (w, x, y, z) rotates
optical-frame vectors into world ENU (`camera_pose` builds it from the body attitude and the
mount). Pixel coordinates follow RealSense: integer (u, v) is a pixel centre, its ray is
((u - cx)/fx, (v - cy)/fy, 1). Depth is z along the optical axis (as RealSense z16), in
millimetres, 0 = no data: nothing hit, nearer than depth_min_m or farther than depth_max_m.

Noise modes (`DepthCamera(noise=...)`):
- "off": exact depth.
- "parametric" (what TRAINING uses, through render_training_batch): the D435i's stereo error as
  a model. Disparity d = f*b/z gets near-Gaussian sub-pixel error (sigma_d px), so sigma_z ~= z^2 *
  sigma_d / (f*b) grows with z^2; background pixels just left of a nearer edge, which the right
  imager cannot see, are invalid over the disparity step's width (the RealSense "shadow");
  a few pixels on depth edges fly to a depth between the two surfaces; beyond range is 0.
  It costs ~5 ns a pixel (0.35 ms a 256x256 frame on one core), so training can afford it on
  every frame.
- "sgm" (sim_bridge/stereo.py): renders a textured left/right IR pair and runs OpenCV's
  StereoSGBM, as AvoidBench does with its SGM; faithful but ~50x slower (0.4-1.5 s an 848x480
  frame here), so it is for dry-run checks, data sets and judging the parametric model
  (bench/camera.py prints both models' error against the exact depth), not for PPO's millions
  of frames. On the bench scenes SGM errs more (median 2.3 % vs 0.9 %, 84 % vs 99 % valid).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numba import njit, prange

from mavrl_deploy.depth import camera_pose
from mavrl_deploy.frames import quat_to_matrix
from mavrl_deploy.records import D435I_640X480, D435I_848X480, TRAINING_CAMERA, CameraIntrinsics
from sim_bridge.world.model import World

__all__ = [
    "D435I_640X480", "D435I_848X480", "TRAINING_CAMERA", "NOISE_MODES", "DepthCamera", "StereoNoiseParams",
    "camera_pose", "render_depth_m", "render_depth_mm", "render_depth_reference_numpy", "render_training_batch",
    "depth_m_to_mm", "apply_stereo_noise",
]

NOISE_MODES = ("off", "parametric", "sgm")
_NEAR_PLANE_M = 1e-3


@dataclass(frozen=True)
class StereoNoiseParams:
    """The parametric stereo error (see the module docstring). focal_px None = the rendering camera's fx."""

    baseline_m: float = 0.05            # D435i: 50 mm between the IR imagers
    focal_px: float | None = 424.0      # matcher focal length (D435i at 848x480); sets sigma_z, not the shadows
    subpixel_px: float = 0.08           # disparity RMS error (Intel's D435 subpixel figure, 0.08 px)
    flying_pixel_prob: float = 0.2      # chance that a pixel on a depth edge takes an in-between depth
    edge_rel_jump: float = 0.1          # a depth edge: neighbours differing by more than this fraction
    shadows: bool = True                # invalidate occlusion shadows

    def __post_init__(self) -> None:
        if not (self.baseline_m > 0.0 and self.subpixel_px >= 0.0 and 0.0 <= self.flying_pixel_prob <= 1.0
                and self.edge_rel_jump > 0.0 and (self.focal_px is None or self.focal_px > 0.0)):
            raise ValueError(f"StereoNoiseParams {self}: expected baseline_m > 0, subpixel_px >= 0, "
                             "flying_pixel_prob in [0, 1], edge_rel_jump > 0, focal_px > 0 or None")


# --- slab clipping (t = depth when the direction has unit optical z) ------------------------------


@njit(cache=True, error_model="numpy")
def _clip_slab(o, d, lo, hi, t0, t1):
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
        if pc[k, 2] >= _NEAR_PLANE_M:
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
            za, zb = pc[a, 2] - _NEAR_PLANE_M, pc[b, 2] - _NEAR_PLANE_M
            if (za < 0.0) != (zb < 0.0):
                t = za / (za - zb)
                x = pc[a, 0] + t * (pc[b, 0] - pc[a, 0])
                y = pc[a, 1] + t * (pc[b, 1] - pc[a, 1])
                u = cx + fx * x / _NEAR_PLANE_M
                v = cy + fy * y / _NEAR_PLANE_M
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


def _pose_arrays(cam_pos_enu_m, q_enu_cam) -> tuple[np.ndarray, np.ndarray]:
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
    o, rot = _pose_arrays(cam_pos_enu_m, q_enu_cam)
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
    _check_range("depth_m_to_mm", depth_min_m, depth_max_m)
    d = np.ascontiguousarray(depth_m, dtype=np.float64)
    out = np.empty(d.shape, dtype=np.uint16)
    _quantize(d, float(depth_min_m), float(depth_max_m), out)
    return out


def _check_range(where: str, depth_min_m: float, depth_max_m: float) -> None:
    if not (0.0 <= depth_min_m < depth_max_m <= 65.535):
        raise ValueError(f"{where}: depth range [{depth_min_m}, {depth_max_m}] m; expected 0 <= min < max <= 65.535 "
                         "(z16 millimetres)")


def render_depth_mm(world: World, intrinsics: CameraIntrinsics, cam_pos_enu_m, q_enu_cam,
                    depth_min_m: float = 0.2, depth_max_m: float = 10.0) -> np.ndarray:
    """Noise-free z16 depth (H, W) uint16 mm of the world seen from a full 6-DoF camera pose."""
    _check_range("render_depth_mm", depth_min_m, depth_max_m)
    depth = render_depth_m(world, intrinsics, cam_pos_enu_m, q_enu_cam, max_range_m=depth_max_m)
    return depth_m_to_mm(depth, depth_min_m, depth_max_m)


# --- counter-based random numbers (identical whatever the thread count) -------------------------

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_STREAM_FLY = np.uint64(1 << 40)   # counter offset of the flying-pixel draws (normal draws use 0..H*W-1)


@njit(cache=True, error_model="numpy")
def _mix64(x):
    # splitmix64's finaliser (Steele, Lea, Flood 2014): a bijective 64-bit hash.
    x = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    x = (x ^ (x >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return x ^ (x >> np.uint64(31))


@njit(cache=True, error_model="numpy")
def _frame_key(seed, step, index):
    k = _mix64(np.uint64(seed) * _GOLDEN + np.uint64(step))
    return _mix64(k ^ (np.uint64(index) * np.uint64(0xD1B54A32D192ED03) + _GOLDEN))


@njit(cache=True, error_model="numpy")
def _normal(key, counter):
    # Irwin-Hall of four 16-bit lanes of one hash: mean 0, variance 1, tails cut at +-3.46 sigma.
    hsh = _mix64(key + np.uint64(counter) * _GOLDEN)
    m = np.uint64(0xFFFF)
    s = float(hsh & m) + float((hsh >> np.uint64(16)) & m) + float((hsh >> np.uint64(32)) & m) + float(hsh >> np.uint64(48))
    return ((s + 2.0) / 65536.0 - 2.0) * 1.7320508075688772


# --- the parametric stereo error ---------------------------------------------------------------


@njit(cache=True, error_model="numpy")
def _noise_row(prow, orow, v, dmin, dmax, noise, fx_render, fb, baseline_m, subpixel_px, fly_prob, edge_rel, shadows,
               key):
    """One image row: prow (W + 2) is the clean depth row (m, inf = nothing) padded with its own end
    values, orow (W) receives z16. The hash is written out inline (a call would stop LLVM from
    vectorising the loop, measured 4x slower); x is _mix64 of the pixel's counter."""
    w = orow.shape[0]
    zc, zl, zr = prow[1:w + 1], prow[0:w], prow[2:w + 2]
    if not noise:
        for u in range(w):
            z = zc[u]
            z = z if (z >= dmin) & (z <= dmax) else 0.0
            orow[u] = np.uint16(z * 1000.0 + 0.5)
        return
    m8, m16 = np.uint64(0xFF), np.uint64(0xFFFF)
    c1, c2 = np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB)
    s8, s16, s24, s27, s30, s31, s32, s48 = (np.uint64(8), np.uint64(16), np.uint64(24), np.uint64(27), np.uint64(30),
                                             np.uint64(31), np.uint64(32), np.uint64(48))
    inv_fb = 1.0 / fb
    base = np.uint64(v * w)
    for u in range(w):
        z = zc[u]
        a, b = zl[u], zr[u]
        zn = a if a < b else b
        # one hash word per pixel: bits 0-31 the noise, 32-47 the flying-pixel draw, 48-63 its depth
        x = key + (base + np.uint64(u)) * _GOLDEN
        x = (x ^ (x >> s30)) * c1
        x = (x ^ (x >> s27)) * c2
        x = x ^ (x >> s31)
        # a flying pixel: the far side of a depth edge takes a depth between the two surfaces
        u1 = float(np.int64((x >> s32) & m16)) * (1.0 / 65536.0)
        u2 = float(np.int64(x >> s48)) * (1.0 / 65536.0)
        fly = (zn > 0.0) & (z < np.inf) & (z - zn > edge_rel * zn) & (u1 < fly_prob)
        z = zn + u2 * (z - zn) if fly else z
        # disparity-space error, fb/(fb/z + e) = z / (1 + z e / fb): sigma_z ~= z^2 * subpixel / (f * b);
        # e is subpixel x an Irwin-Hall normal of four 8-bit lanes (variance 1, tails cut at +-3.46)
        s = float(np.int64(x & m8) + np.int64((x >> s8) & m8) + np.int64((x >> s16) & m8) + np.int64((x >> s24) & m8))
        e = subpixel_px * (((s + 2.0) / 256.0 - 2.0) * 1.7320508075688772)
        denom = 1.0 + z * e * inv_fb
        z = z / denom if denom > 1e-3 * z * inv_fb else 0.0   # a disparity at or below 1e-3 px: no match
        z = z if (z >= dmin) & (z <= dmax) else 0.0
        orow[u] = np.uint16(z * 1000.0 + 0.5)
    if shadows:
        # Occlusion shadow: the right imager (at +x) cannot see background pixels just left of a
        # nearer edge; a background pixel k columns left is hidden while k < f*b*(1/z_fg - 1/z_bg).
        for u in range(1, w):
            z = zc[u]
            if (zc[u - 1] > z * (1.0 + edge_rel)) & (z > 0.0):
                for k in range(1, u + 1):
                    zb = zc[u - k]
                    if zb <= z:
                        break
                    if k >= fx_render * baseline_m * (1.0 / z - 1.0 / zb):
                        break
                    orow[u - k] = 0


@njit(cache=True, error_model="numpy")
def _noise_quantize(clean, out, dmin, dmax, noise, fx_render, fb, baseline_m, subpixel_px, fly_prob, edge_rel,
                    shadows, key):
    """clean depth (H, W) m (inf = nothing) -> out z16 (H, W) with the parametric stereo error (or none)."""
    h, w = clean.shape
    prow = np.empty(w + 2)
    for v in range(h):
        prow[1:w + 1] = clean[v]
        prow[0], prow[w + 1] = clean[v, 0], clean[v, w - 1]
        _noise_row(prow, out[v], v, dmin, dmax, noise, fx_render, fb, baseline_m, subpixel_px, fly_prob, edge_rel,
                   shadows, key)


def apply_stereo_noise(depth_m: np.ndarray, fx_render_px: float, params: StereoNoiseParams, key: int,
                       depth_min_m: float = 0.2, depth_max_m: float = 10.0) -> np.ndarray:
    """The parametric stereo error on an exact depth image (m, inf = nothing hit) -> z16 (H, W) uint16.

    key: a 64-bit frame key; the same key gives the same noise, whatever the thread count."""
    _check_range("apply_stereo_noise", depth_min_m, depth_max_m)
    d = np.ascontiguousarray(depth_m, dtype=np.float64)
    out = np.empty(d.shape, dtype=np.uint16)
    focal = float(params.focal_px if params.focal_px is not None else fx_render_px)
    _noise_quantize(d, out, float(depth_min_m), float(depth_max_m), True, float(fx_render_px), focal * params.baseline_m,
                    params.baseline_m, params.subpixel_px, params.flying_pixel_prob, params.edge_rel_jump, params.shadows,
                    np.uint64(key))
    return out


# --- the batched level (yaw-only) training renderer --------------------------------------------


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
                    t0, t1 = _clip_slab(lx, ldx, -box[i, 3], box[i, 3], -np.inf, np.inf)
                    t0, t1 = _clip_slab(ly, ldy, -box[i, 4], box[i, 4], t0, t1)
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
            key = _frame_key(seed, step, b)
            frame = out[b]
            for v in range(h):
                for u in range(w):
                    prow[u + 1] = buf[u, v]
                prow[0], prow[w + 1] = buf[0, v], buf[w - 1, v]
                _noise_row(prow, frame[v], v, dmin, dmax, noise, fx, fb, baseline_m, subpixel_px, fly_prob, edge_rel,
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
    _check_range("render_training_batch", depth_min_m, depth_max_m)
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


# --- the naive numpy renderer (reference and benchmark baseline) ------------------------------


def render_depth_reference_numpy(world: World, intrinsics: CameraIntrinsics, cam_pos_enu_m, q_enu_cam) -> np.ndarray:
    """The same exact depth (m, inf = nothing) as render_depth_m, the naive way: every obstacle is
    tested against every pixel, vectorised over pixels with numpy. Slow; for tests and the bench."""
    o, rot = _pose_arrays(cam_pos_enu_m, q_enu_cam)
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


# --- the camera object ---------------------------------------------------------------------------


class DepthCamera:
    """A simulated depth sensor in a World: .render(cam_pos_enu_m, q_enu_cam) -> z16 (H, W) uint16.

    noise: "off" | "parametric" | "sgm" (module docstring). Each render advances a frame counter
    that, with `seed`, fixes the noise: the same seed and call sequence give the same frames.
    """

    def __init__(self, world: World, intrinsics: CameraIntrinsics = D435I_848X480, noise: str = "parametric",
                 depth_min_m: float = 0.2, depth_max_m: float = 10.0, baseline_m: float = 0.05, seed: int = 0,
                 noise_params: StereoNoiseParams | None = None):
        if noise not in NOISE_MODES:
            raise ValueError(f"DepthCamera: noise = {noise!r}; expected one of {NOISE_MODES}")
        if not (0.0 <= depth_min_m < depth_max_m <= 65.535):
            raise ValueError(f"DepthCamera: depth range [{depth_min_m}, {depth_max_m}] m; expected 0 <= min < max <= 65.535")
        self.world = world
        self.intrinsics = intrinsics
        self.noise = noise
        self.depth_min_m = float(depth_min_m)
        self.depth_max_m = float(depth_max_m)
        base = noise_params if noise_params is not None else StereoNoiseParams(focal_px=None)
        self.noise_params = StereoNoiseParams(baseline_m=float(baseline_m), focal_px=base.focal_px,
                                              subpixel_px=base.subpixel_px, flying_pixel_prob=base.flying_pixel_prob,
                                              edge_rel_jump=base.edge_rel_jump, shadows=base.shadows)
        self.seed = int(seed)
        self.frame_index = 0
        self._sgm = None
        self._buf = np.empty((intrinsics.height_px, intrinsics.width_px))   # reused: fresh pages cost ms here

    @staticmethod
    def from_config(world: World, camera, noise: str = "parametric", seed: int = 0) -> DepthCamera:
        """From a mavrl_deploy.config.CameraConfig (intrinsics, range, baseline)."""
        return DepthCamera(world, CameraIntrinsics.from_config(camera), noise, camera.depth_min_m, camera.depth_max_m,
                           camera.baseline_m, seed)

    def render(self, cam_pos_enu_m, q_enu_cam) -> np.ndarray:
        key = int(_frame_key(np.uint64(self.seed), np.uint64(self.frame_index), np.uint64(0)))
        self.frame_index += 1
        if self.noise == "sgm":
            if self._sgm is None:
                from sim_bridge.stereo import SgmStereo

                self._sgm = SgmStereo(self.intrinsics, self.noise_params.baseline_m, self.depth_min_m)
            depth = self._sgm.depth_m(self.world, cam_pos_enu_m, q_enu_cam, key)
        else:
            depth = render_depth_m(self.world, self.intrinsics, cam_pos_enu_m, q_enu_cam,
                                   max_range_m=self.depth_max_m * 1.1 + 0.5, out=self._buf)
            if self.noise == "parametric":
                return apply_stereo_noise(depth, self.intrinsics.fx_px, self.noise_params, key, self.depth_min_m,
                                          self.depth_max_m)
        return depth_m_to_mm(depth, self.depth_min_m, self.depth_max_m)

    def render_body(self, pos_enu_m, q_enu_flu, position_body_m=(0.0, 0.0, 0.0), rpy_body_deg=(0.0, 0.0, 0.0)):
        """Render from the body pose and the camera mount (CameraConfig.position_body_m / rpy_body_deg)."""
        return self.render(*camera_pose(pos_enu_m, q_enu_flu, position_body_m, rpy_body_deg))
