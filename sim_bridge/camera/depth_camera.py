"""`DepthCamera`: a simulated depth sensor in a World with a switchable noise model."""

from __future__ import annotations

import numpy as np

from mavrl_deploy.depth import camera_pose
from mavrl_deploy.records import D435I_848X480, CameraIntrinsics
from sim_bridge.camera.noise import NOISE_MODES, StereoNoiseParams, apply_stereo_noise
from sim_bridge.camera.render import depth_m_to_mm, render_depth_m
from sim_bridge.camera.rng import frame_key
from sim_bridge.world.model import World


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
        key = int(frame_key(np.uint64(self.seed), np.uint64(self.frame_index), np.uint64(0)))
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
