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

Files: `render` (the 6-DoF renderer, z16 quantisation), `rng` (counter-based random numbers), `noise` (the
parametric stereo error), `training` (the batched level-camera renderer), `reference` (the numpy renderer),
`depth_camera` (`DepthCamera`).
"""
