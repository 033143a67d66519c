"""The parametric stereo error of a D435i on an exact depth image (module docstring of the package)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from sim_bridge.camera.render import check_range
from sim_bridge.camera.rng import GOLDEN

NOISE_MODES = ("off", "parametric", "sgm")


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


@njit(cache=True, error_model="numpy")
def noise_row(prow, orow, v, dmin, dmax, noise, fx_render, fb, baseline_m, subpixel_px, fly_prob, edge_rel, shadows,
               key):
    """One image row: prow (W + 2) is the clean depth row (m, inf = nothing) padded with its own end
    values, orow (W) receives z16. The hash is written out inline (a call would stop LLVM from
    vectorising the loop, measured 4x slower); x is mix64 of the pixel's counter."""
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
        x = key + (base + np.uint64(u)) * GOLDEN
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
        noise_row(prow, out[v], v, dmin, dmax, noise, fx_render, fb, baseline_m, subpixel_px, fly_prob, edge_rel,
                   shadows, key)


def apply_stereo_noise(depth_m: np.ndarray, fx_render_px: float, params: StereoNoiseParams, key: int,
                       depth_min_m: float = 0.2, depth_max_m: float = 10.0) -> np.ndarray:
    """The parametric stereo error on an exact depth image (m, inf = nothing hit) -> z16 (H, W) uint16.

    key: a 64-bit frame key; the same key gives the same noise, whatever the thread count."""
    check_range("apply_stereo_noise", depth_min_m, depth_max_m)
    d = np.ascontiguousarray(depth_m, dtype=np.float64)
    out = np.empty(d.shape, dtype=np.uint16)
    focal = float(params.focal_px if params.focal_px is not None else fx_render_px)
    _noise_quantize(d, out, float(depth_min_m), float(depth_max_m), True, float(fx_render_px), focal * params.baseline_m,
                    params.baseline_m, params.subpixel_px, params.flying_pixel_prob, params.edge_rel_jump, params.shadows,
                    np.uint64(key))
    return out
