"""The faithful stereo mode of the sim camera: render a textured left/right infrared pair of the World
and run OpenCV's semi-global matcher (StereoSGBM) on it, as AvoidBench computes depth with SGM
(paper §III-A), so that holes, edge fattening and far-range error come from a real matcher.

The depth camera is the LEFT imager (as on a RealSense: depth is in the left IR frame); the right
imager sits baseline_m along the optical +x axis. Surfaces carry a world-anchored solid texture
(3-octave value noise), so both views see the same pattern; each view adds its own sensor noise.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from numba import njit

from mavrl_deploy.frames import quat_to_matrix
from mavrl_deploy.records import CameraIntrinsics
from sim_bridge.camera.render import render_depth_m
from sim_bridge.camera.rng import mix64, normal_draw
from sim_bridge.world.model import World

_OFFSET = 1 << 31   # keeps lattice indices positive for the hash


@njit(cache=True)
def _lattice(ix, iy, iz, octave):
    k = np.uint64(ix + _OFFSET) * np.uint64(0x9E3779B97F4A7C15)
    k = mix64(k ^ (np.uint64(iy + _OFFSET) * np.uint64(0xC2B2AE3D27D4EB4F)))
    k = mix64(k ^ (np.uint64(iz + _OFFSET) * np.uint64(0x165667B19E3779F9) + np.uint64(octave)))
    return float(k >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@njit(cache=True)
def _value_noise(x, y, z, octave):
    ix, iy, iz = math.floor(x), math.floor(y), math.floor(z)
    fx, fy, fz = x - ix, y - iy, z - iz
    # smoothstep weights: continuous texture without lattice-aligned creases
    wx, wy, wz = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy), fz * fz * (3 - 2 * fz)
    acc = 0.0
    for k in range(8):
        dx, dy, dz = k & 1, (k >> 1) & 1, (k >> 2) & 1
        w = (wx if dx else 1.0 - wx) * (wy if dy else 1.0 - wy) * (wz if dz else 1.0 - wz)
        acc += w * _lattice(int(ix) + dx, int(iy) + dy, int(iz) + dz, octave)
    return acc


@njit(cache=True)
def _ir_kernel(depth, rot, o, fx, fy, cx, cy, key, sensor_noise, out):
    h, w = depth.shape
    for v in range(h):
        yn = (v - cy) / fy
        for u in range(w):
            z = depth[v, u]
            n = sensor_noise * normal_draw(key, v * w + u)
            if z > 0.0 and z < np.inf:
                xn = (u - cx) / fx
                px = o[0] + z * (rot[0, 0] * xn + rot[0, 1] * yn + rot[0, 2])
                py = o[1] + z * (rot[1, 0] * xn + rot[1, 1] * yn + rot[1, 2])
                pz = o[2] + z * (rot[2, 0] * xn + rot[2, 1] * yn + rot[2, 2])
                t = (0.5 * _value_noise(px / 0.03, py / 0.03, pz / 0.03, 0)
                     + 0.3 * _value_noise(px / 0.11, py / 0.11, pz / 0.11, 1)
                     + 0.2 * _value_noise(px / 0.4, py / 0.4, pz / 0.4, 2))
                val = 30.0 + 200.0 * t + n
            else:
                val = 235.0 + n   # open sky: bright and textureless, as for an IR imager outdoors
            out[v, u] = np.uint8(min(255.0, max(0.0, val + 0.5)))


class SgmStereo:
    """Textured stereo pair + cv2.StereoSGBM -> depth (m) in the left imager's frame."""

    def __init__(self, intrinsics: CameraIntrinsics, baseline_m: float = 0.05, depth_min_m: float = 0.2,
                 block_size: int = 5, sensor_noise: float = 2.0):
        if baseline_m <= 0.0 or depth_min_m <= 0.0:
            raise ValueError(f"SgmStereo: baseline_m = {baseline_m}, depth_min_m = {depth_min_m}; expected > 0")
        self.intrinsics = intrinsics
        self.baseline_m = float(baseline_m)
        self.sensor_noise = float(sensor_noise)
        # disparity search up to the nearest valid depth (a multiple of 16, as OpenCV requires)
        max_disp = intrinsics.fx_px * baseline_m / depth_min_m
        self.num_disparities = int(min(256, max(16, 16 * math.ceil(max_disp / 16.0))))
        self.matcher = cv2.StereoSGBM_create(
            minDisparity=0, numDisparities=self.num_disparities, blockSize=block_size,
            P1=8 * block_size * block_size, P2=32 * block_size * block_size, disp12MaxDiff=1,
            uniquenessRatio=10, speckleWindowSize=100, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)

    def ir_pair(self, world: World, cam_pos_enu_m, q_enu_cam, key: int) -> tuple[np.ndarray, np.ndarray]:
        """(left, right) uint8 infrared images; the left imager is at cam_pos_enu_m."""
        k = self.intrinsics
        rot = np.ascontiguousarray(quat_to_matrix(np.asarray(q_enu_cam, dtype=float)))
        left_pos = np.asarray(cam_pos_enu_m, dtype=float)
        right_pos = left_pos + rot[:, 0] * self.baseline_m
        images = []
        for i, pos in enumerate((left_pos, right_pos)):
            depth = render_depth_m(world, k, pos, q_enu_cam)
            img = np.empty(depth.shape, dtype=np.uint8)
            _ir_kernel(depth, rot, np.ascontiguousarray(pos), float(k.fx_px), float(k.fy_px), float(k.cx_px),
                       float(k.cy_px), np.uint64(mix64(np.uint64(key) + np.uint64(i + 1))), self.sensor_noise, img)
            images.append(img)
        return images[0], images[1]

    def depth_m(self, world: World, cam_pos_enu_m, q_enu_cam, key: int = 0) -> np.ndarray:
        """SGM depth (H, W) float64 metres, 0 where the matcher found no valid disparity."""
        left, right = self.ir_pair(world, cam_pos_enu_m, q_enu_cam, key)
        disp = self.matcher.compute(left, right).astype(np.float64) / 16.0   # OpenCV: fixed point, 4 fraction bits
        with np.errstate(divide="ignore"):
            return np.where(disp > 0.0, self.intrinsics.fx_px * self.baseline_m / disp, 0.0)
