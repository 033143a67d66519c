"""Benchmark of the sim depth camera: one 848x480 frame on one core, batched 256x256 training frames on
all cores, the preprocessing, and the naive per-pixel numpy renderer as the baseline (same run).

Prints one name=value line per figure and writes them to bench/results/camera.json.
Usage: python bench/camera.py [--long]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numba
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from mavrl_deploy.depth import camera_pose, preprocess_depth, preprocess_depth_batch  # noqa: E402
from mavrl_deploy.frames import quat_from_euler_zyx  # noqa: E402
from mavrl_deploy.records import D435I_848X480, TRAINING_CAMERA  # noqa: E402
from sim_bridge.camera.depth_camera import DepthCamera
from sim_bridge.camera.reference import render_depth_reference_numpy
from sim_bridge.camera.render import render_depth_m
from sim_bridge.camera.training import render_training_batch
from sim_bridge.world.generator import generate_world  # noqa: E402
from sim_bridge.world.sdf import distance_to_obstacles  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "camera.json"


def figure(results: dict, name: str, value: float) -> None:
    results[name] = round(float(value), 4)
    print(f"{name}={results[name]}", flush=True)


def clear_poses(world, n: int, rng: np.random.Generator, tilt_deg: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Camera poses of a D435i on a flying drone: clear of obstacles, 1-4 m up, tilted up to tilt_deg."""
    poses = []
    while len(poses) < n:
        p = np.array([rng.uniform(-14, 14), rng.uniform(0, 40), rng.uniform(1.0, 4.0)])
        if distance_to_obstacles(world, p[None])[0] < 0.5:
            continue
        roll, pitch = math.radians(rng.uniform(-tilt_deg, tilt_deg) / 2), math.radians(rng.uniform(-tilt_deg, tilt_deg))
        q = quat_from_euler_zyx(roll, pitch, rng.uniform(-math.pi, math.pi))
        poses.append(camera_pose(p, q, (0.1, 0.0, 0.0), (0.0, 0.0, 0.0)))
    return poses


def time_frames(fn, poses, repeats: int) -> np.ndarray:
    fn(*poses[0])   # compile / warm caches
    ts = []
    for i in range(repeats):
        t0 = time.perf_counter()
        fn(*poses[i % len(poses)])
        ts.append(time.perf_counter() - t0)
    return np.array(ts) * 1e3


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--long", action="store_true", help="more frames and three numpy baseline frames")
    args = ap.parse_args()
    n_frames, n_batches, n_numpy = (1000, 100, 3) if args.long else (200, 20, 1)
    results: dict = {}
    threads = numba.get_num_threads()
    print(f"# cpus={os.cpu_count()} numba_threads={threads} load_avg_1min={os.getloadavg()[0]:.2f}", flush=True)
    # a dense benchmark forest (r = 3.0 m, the dense end of MAVRL's training range; with the margin
    # around the flyable box the camera sees up to 10 m of forest everywhere)
    world = generate_world(3, 3.0)
    rng = np.random.default_rng(0)
    poses = clear_poses(world, 50, rng, tilt_deg=25.0)
    results["world_obstacles"] = world.n_obstacles

    # one 848x480 frame on ONE core, as the sim camera streams it (parametric noise) and noise-free
    numba.set_num_threads(1)
    try:
        cam = DepthCamera(world, D435I_848X480, noise="parametric", seed=1)
        ms = time_frames(cam.render, poses, n_frames)
        figure(results, "frame_848x480_ms_p50", np.median(ms))
        figure(results, "frame_848x480_ms_p99", np.percentile(ms, 99))
        # the shared 2-core VMs lose up to half their time to other tenants: the minimum is the
        # figure least disturbed by them
        figure(results, "frame_848x480_ms_min", np.min(ms))
        off = DepthCamera(world, D435I_848X480, noise="off")
        ms_off = time_frames(off.render, poses, n_frames)
        figure(results, "frame_848x480_noise_off_ms_p50", np.median(ms_off))
        figure(results, "frame_848x480_noise_off_ms_p99", np.percentile(ms_off, 99))
        # the naive baseline: every obstacle tested at every pixel, vectorised over pixels with numpy
        buf = np.empty((D435I_848X480.height_px, D435I_848X480.width_px))
        fast = time_frames(lambda p, q: render_depth_m(world, D435I_848X480, p, q, 11.0, out=buf), poses, n_frames)
        slow = []
        for i in range(n_numpy):
            t0 = time.perf_counter()
            ref = render_depth_reference_numpy(world, D435I_848X480, *poses[i])
            slow.append((time.perf_counter() - t0) * 1e3)
            mine = render_depth_m(world, D435I_848X480, *poses[i])
            both = np.isfinite(ref) & (ref < 10.0)
            if not np.allclose(mine[both], ref[both], atol=1e-6):
                print("error: numba and numpy renderers disagree", file=sys.stderr)
                return 1
        figure(results, "numpy_frame_848x480_ms", np.median(slow))
        figure(results, "frame_848x480_render_ms_p50", np.median(fast))
        figure(results, "speedup_vs_numpy", np.median(slow) / np.median(fast))
        frame = cam.render(*poses[0])
        ms_pre = time_frames(lambda *_: preprocess_depth(frame, D435I_848X480), poses, n_frames)
        figure(results, "preprocess_848x480_ms_p50", np.median(ms_pre))
        sgm = DepthCamera(world, D435I_848X480, noise="sgm", seed=1)
        ms_sgm = time_frames(sgm.render, poses, 3 if args.long else 2)
        figure(results, "frame_848x480_sgm_ms_p50", np.median(ms_sgm))
        # how the training noise model compares with the SGM matcher on the same frames
        for name, camera in (("parametric", cam), ("sgm", sgm)):
            rel, valid = [], []
            for p, q in poses[:4 if args.long else 2]:
                truth, meas = off.render(p, q).astype(float), camera.render(p, q).astype(float)
                both = (truth > 0) & (meas > 0)
                rel.append(np.abs(meas[both] - truth[both]) / truth[both])
                valid.append(np.mean(meas[truth > 0] > 0))
            figure(results, f"{name}_rel_err_p50", np.median(np.concatenate(rel)))
            figure(results, f"{name}_rel_err_p90", np.percentile(np.concatenate(rel), 90))
            figure(results, f"{name}_valid_fraction", np.mean(valid))
    finally:
        numba.set_num_threads(threads)

    # batched level training frames (paper Eq. 3 camera), parametric noise, all cores
    batch = 64
    pos = np.array([p for p, _ in clear_poses(world, batch * 4, rng, 0.0)])
    yaw = rng.uniform(-math.pi, math.pi, len(pos))
    render_training_batch(world, pos[:batch], yaw[:batch])
    t_render, t_pre, frames, best = 0.0, 0.0, 0, math.inf
    z16 = np.empty((batch, TRAINING_CAMERA.height_px, TRAINING_CAMERA.width_px), np.uint16)
    u8 = np.empty((batch, 256, 256), np.uint8)
    for i in range(n_batches):
        sl = slice((i % 4) * batch, (i % 4 + 1) * batch)
        t0 = time.perf_counter()
        render_training_batch(world, pos[sl], yaw[sl], seed=0, step=i, out=z16)
        t1 = time.perf_counter()
        preprocess_depth_batch(z16, TRAINING_CAMERA, out=u8)
        t2 = time.perf_counter()
        t_render += t1 - t0
        t_pre += t2 - t1
        best = min(best, t1 - t0)
        frames += batch
    figure(results, "train_frames_per_s", frames / t_render)
    figure(results, "train_frames_per_s_best_batch", batch / best)
    figure(results, "train_frames_per_s_with_preprocess", frames / (t_render + t_pre))
    render_training_batch(world, pos[:batch], yaw[:batch], noise="off", out=z16)
    t0 = time.perf_counter()
    for i in range(n_batches):
        sl = slice((i % 4) * batch, (i % 4 + 1) * batch)
        render_training_batch(world, pos[sl], yaw[sl], noise="off", out=z16)
    figure(results, "train_frames_per_s_noise_off", n_batches * batch / (time.perf_counter() - t0))
    results["numba_threads"] = threads
    results["load_avg_1min_end"] = round(os.getloadavg()[0], 2)
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=2) + "\n")
    print(f"# wrote {RESULTS}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
