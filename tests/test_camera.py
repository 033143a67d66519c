"""sim_bridge.camera: exact depth of hand-placed primitives (level and tilted cameras) against the
analytic value, the batched level renderer against the 6-DoF one, the naive numpy reference, the
parametric stereo error's statistics and shadows, and the SGM mode on a textured wall."""

import math

import numba
import numpy as np
import pytest

from mavrl_deploy.depth import camera_pose
from mavrl_deploy.frames import quat_from_euler_zyx, quat_from_yaw_enu, quat_to_matrix
from mavrl_deploy.records import D435I_640X480, D435I_848X480, TRAINING_CAMERA, CameraIntrinsics
from sim_bridge.camera.depth_camera import DepthCamera
from sim_bridge.camera.noise import StereoNoiseParams
from sim_bridge.camera.reference import render_depth_reference_numpy
from sim_bridge.camera.render import render_depth_m, render_depth_mm
from sim_bridge.camera.training import render_training_batch
from sim_bridge.world.generator import generate_world
from sim_bridge.world.model import World
from sim_bridge.world.sdf import distance_to_obstacles

Z4, Z7, Z6 = np.zeros((0, 4)), np.zeros((0, 7)), np.zeros((0, 6))
SMALL = CameraIntrinsics(160, 120, 90.0, 92.0, 79.3, 61.7)   # odd principal point on purpose


def world_of(cyl=Z4, box=Z7, ell=Z6):
    return World(np.array(cyl, float).reshape(-1, 4), np.array(box, float).reshape(-1, 7),
                 np.array(ell, float).reshape(-1, 6), (-50, 50, -50, 50), 20.0, np.zeros(3), np.zeros(3))


def pose(pos, roll_deg=0.0, pitch_deg=0.0, yaw_deg=0.0, mount_pitch_deg=0.0):
    """Camera pose of a body at pos with FLU roll/pitch/yaw (deg), camera looking along body x."""
    q = quat_from_euler_zyx(math.radians(roll_deg), math.radians(pitch_deg), math.radians(yaw_deg))
    return camera_pose(np.array(pos, float), q, (0.0, 0.0, 0.0), (0.0, mount_pitch_deg, 0.0))


def pixel_ray(k: CameraIntrinsics, q_enu_cam, u, v):
    """World direction of pixel (u, v) scaled to unit optical z (so t along it is the depth)."""
    return quat_to_matrix(q_enu_cam) @ np.array([(u - k.cx_px) / k.fx_px, (v - k.cy_px) / k.fy_px, 1.0])


def first_root(a, b, c):
    """Smallest positive root of a t^2 + 2 b t + c = 0."""
    disc = b * b - a * c
    assert disc >= 0
    return (-b - math.sqrt(disc)) / a


# --- pose -------------------------------------------------------------------------------------


def test_camera_pose_from_body_attitude_and_mount():
    pos, q = camera_pose(np.array([1.0, 2.0, 3.0]), quat_from_yaw_enu(math.pi / 2), (0.1, 0.0, 0.05), (0.0, 20.0, 0.0))
    r = quat_to_matrix(q)
    np.testing.assert_allclose(pos, [1.0, 2.1, 3.05], atol=1e-12)          # body x points north
    np.testing.assert_allclose(r[:, 2], [0.0, math.cos(math.radians(20)), -math.sin(math.radians(20))], atol=1e-12)
    np.testing.assert_allclose(r[:, 0], [1.0, 0.0, 0.0], atol=1e-12)       # image right = east when facing north
    assert r[2, 1] < 0                                                       # image down points down-ish


# --- analytic depth, noise off ---------------------------------------------------------------


@pytest.mark.parametrize("pitch_deg, roll_deg", [(0.0, 0.0), (12.0, 0.0), (8.0, -15.0)])
def test_cylinder_depth_matches_the_analytic_value(pitch_deg, roll_deg):
    cyl = (6.0, 0.4, 0.5, 4.0)
    w = world_of(cyl=[cyl])
    cam_pos, q = pose([0.0, 0.0, 2.0], roll_deg, pitch_deg)
    mm = render_depth_mm(w, SMALL, cam_pos, q, 0.1, 20.0)
    checked = 0
    for u in range(0, SMALL.width_px, 2):
        for v in range(0, SMALL.height_px, 3):
            d = pixel_ray(SMALL, q, u, v)
            f = cam_pos[:2] - np.array(cyl[:2])
            a, b, c = d[0] ** 2 + d[1] ** 2, f @ d[:2], f @ f - cyl[2] ** 2
            if b * b - a * c < 0:
                continue
            t = first_root(a, b, c)
            z = cam_pos[2] + t * d[2]
            if t > 0 and 0.0 <= z <= cyl[3] and abs(z - cyl[3]) > 0.02 and z > 0.02:
                assert abs(int(mm[v, u]) - 1000.0 * t) <= 1.0, (u, v, mm[v, u], t)
                checked += 1
    assert checked > 150


@pytest.mark.parametrize("pitch_deg", [0.0, 10.0])
def test_box_face_depth_matches_the_analytic_value(pitch_deg):
    # a box yawed 30 deg; the camera faces its -x face (local x = -hx = -1 m) from 5 m along its axis
    yaw = math.radians(30.0)
    centre = np.array([3.0, -2.0, 1.5])
    axis = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    side = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    w = world_of(box=[[*centre, 1.0, 2.0, 1.5, yaw]])
    cam_pos, q = pose(centre - 5.0 * axis, 0.0, pitch_deg, 30.0)
    mm = render_depth_mm(w, SMALL, cam_pos, q, 0.1, 20.0)
    checked = 0
    for u in range(0, SMALL.width_px, 5):
        for v in range(0, SMALL.height_px, 5):
            d = pixel_ray(SMALL, q, u, v)
            t = 4.0 / (d @ axis)                  # (cam + t d - centre) . axis = -1
            p = cam_pos + t * d - centre
            if abs(p @ side) < 1.9 and abs(p[2]) < 1.4:
                assert abs(int(mm[v, u]) - 1000.0 * t) <= 1.0
                if pitch_deg == 0.0:
                    assert mm[v, u] == 4000       # square to the optical axis: one depth over the face
                checked += 1
    assert checked > 100


def test_ellipsoid_depth_matches_the_analytic_value_with_a_tilted_camera():
    c, rad = np.array([7.0, 1.0, 1.8]), np.array([1.5, 1.0, 0.8])
    w = world_of(ell=[[*c, *rad]])
    cam_pos, q = pose([0.0, 0.5, 2.5], 5.0, 6.0, 4.0)
    mm = render_depth_mm(w, SMALL, cam_pos, q, 0.1, 20.0)
    checked = 0
    for u in range(0, SMALL.width_px, 2):
        for v in range(0, SMALL.height_px, 2):
            d = pixel_ray(SMALL, q, u, v)
            f, g = (cam_pos - c) / rad, d / rad
            a, b, cc = g @ g, f @ g, f @ f - 1.0
            if b * b - a * cc <= 1e-6:
                continue
            t = first_root(a, b, cc)
            if cam_pos[2] + t * d[2] > 0.0:     # not behind the ground
                assert abs(int(mm[v, u]) - 1000.0 * t) <= 1.0
                checked += 1
    assert checked > 100


def test_ground_depth_of_a_level_camera_is_constant_along_each_row():
    w = world_of()
    cam_pos, q = pose([0.0, 0.0, 1.7], 0.0, 0.0, 33.0)
    mm = render_depth_mm(w, D435I_640X480, cam_pos, q, 0.1, 30.0)
    for v in (270, 300, 400, 479):
        s = (v - D435I_640X480.cy_px) / D435I_640X480.fy_px
        assert np.all(np.abs(mm[v].astype(float) - 1000.0 * 1.7 / s) <= 0.5)
    assert np.all(mm[:240] == 0)                          # sky: no data
    assert np.all(mm[241:244] == 0)                       # ground beyond 30 m: no data


def test_range_limits_give_no_data():
    w = world_of(cyl=[[3.0, 0.0, 0.5, 5.0], [0.15, -0.05, 0.03, 5.0]])
    cam_pos, q = pose([0.0, 0.0, 1.0])
    assert abs(int(render_depth_mm(w, SMALL, cam_pos, q, 0.2, 10.0)[60, 80]) - 2500) <= 1
    assert render_depth_mm(w, SMALL, cam_pos, q, 0.2, 2.4)[60, 80] == 0      # beyond range
    near = render_depth_m(w, SMALL, cam_pos, q)
    assert near.min() < 0.2
    assert np.all(render_depth_mm(w, SMALL, cam_pos, q, 0.2, 10.0)[near < 0.2] == 0)  # closer than min-Z


def test_numba_renderer_equals_the_naive_numpy_reference_on_a_forest():
    w = generate_world(11, 2.4)
    rng = np.random.default_rng(2)
    n = 0
    while n < 3:
        p = np.array([rng.uniform(-15, 15), rng.uniform(0, 40), rng.uniform(0.5, 5.0)])
        if distance_to_obstacles(w, p[None])[0] < 0.3:
            continue
        cam_pos, q = pose(p, rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-180, 180))
        fast = render_depth_m(w, SMALL, cam_pos, q)
        ref = render_depth_reference_numpy(w, SMALL, cam_pos, q)
        np.testing.assert_array_equal(np.isinf(fast), np.isinf(ref))
        finite = np.isfinite(ref)
        np.testing.assert_allclose(fast[finite], ref[finite], rtol=1e-9, atol=1e-9)
        n += 1


def test_level_batch_renderer_equals_the_6dof_renderer():
    w = generate_world(5, 2.6)
    rng = np.random.default_rng(4)
    pos = np.column_stack([rng.uniform(-15, 15, 24), rng.uniform(0, 40, 24), rng.uniform(0.4, 5.5, 24)])
    pos = pos[distance_to_obstacles(w, pos) > 0.2]
    yaw = rng.uniform(-math.pi, math.pi, len(pos))
    batch = render_training_batch(w, pos, yaw, noise="off")
    assert batch.shape == (len(pos), 256, 256) and batch.dtype == np.uint16
    for b in range(len(pos)):
        cam_pos, q = camera_pose(pos[b], quat_from_yaw_enu(yaw[b]), (0, 0, 0), (0, 0, 0))
        ref = render_depth_mm(w, TRAINING_CAMERA, cam_pos, q, 0.2, 10.0)
        assert np.abs(batch[b].astype(int) - ref.astype(int)).max() <= 1
    assert (batch > 0).mean() > 0.3


def test_level_renderer_sees_tops_from_above_and_nothing_from_inside():
    w = world_of(cyl=[[4.0, 0.0, 1.0, 1.0]], box=[[4.0, 5.0, 0.5, 1.0, 1.0, 0.5, 0.3]])
    pos = np.array([[0.0, 0.0, 3.0], [0.0, 5.0, 3.0], [4.0, 0.0, 0.5], [0.0, 0.0, 0.0]])
    yaw = np.zeros(4)
    batch = render_training_batch(w, pos, yaw, noise="off", depth_max_m=20.0)
    for b in range(2):
        cam_pos, q = camera_pose(pos[b], quat_from_yaw_enu(0.0), (0, 0, 0), (0, 0, 0))
        ref = render_depth_mm(w, TRAINING_CAMERA, cam_pos, q, 0.2, 20.0)
        assert np.abs(batch[b].astype(int) - ref.astype(int)).max() <= 1
    assert np.all(batch[2] == 0) and np.all(batch[3] == 0)     # inside a tree; on the ground


# --- parametric stereo error ---------------------------------------------------------------


def wall_scene(z_wall=6.0):
    return world_of(box=[[z_wall + 0.5, 0.0, 5.0, 0.5, 30.0, 5.0, 0.0]])


def test_parametric_noise_grows_as_z_squared_over_focal_times_baseline():
    params = StereoNoiseParams(focal_px=424.0, subpixel_px=0.1, flying_pixel_prob=0.0)
    for z in (3.0, 6.0):
        pos = np.tile([0.0, 0.0, 5.0], (8, 1))
        frames = render_training_batch(wall_scene(z), pos, np.zeros(8), noise="parametric", noise_params=params)
        err = frames[:, 60:200].astype(float) / 1000.0 - z
        want = z * z * 0.1 / (424.0 * 0.05)
        assert np.std(err) == pytest.approx(want, rel=0.1)
        assert abs(np.mean(err)) < 0.1 * want


def test_noise_is_reproducible_per_seed_step_and_frame_whatever_the_thread_count():
    w = generate_world(3, 3.0)
    pos = np.tile(w.start_enu_m, (6, 1))
    yaw = np.linspace(0, 3, 6)
    a = render_training_batch(w, pos, yaw, seed=7, step=3)
    threads = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        b = render_training_batch(w, pos, yaw, seed=7, step=3)
    finally:
        numba.set_num_threads(threads)
    np.testing.assert_array_equal(a, b)
    c = render_training_batch(w, pos, yaw, seed=7, step=4)
    assert np.mean(a != c) > 0.3
    cam1, cam2 = DepthCamera(w, SMALL, seed=5), DepthCamera(w, SMALL, seed=5)
    cam_pos, q = pose(w.start_enu_m)
    f1, f2 = cam1.render(cam_pos, q), cam2.render(cam_pos, q)
    np.testing.assert_array_equal(f1, f2)
    assert np.mean(cam1.render(cam_pos, q) != f1) > 0.3          # the next frame has fresh noise


def test_occlusion_shadow_left_of_a_near_pole_is_as_wide_as_the_disparity_step():
    z_pole, z_wall = 2.0, 6.0
    w = world_of(cyl=[[z_pole, 0.0, 0.15, 10.0]], box=[[z_wall + 0.5, 0.0, 5.0, 0.5, 30.0, 5.0, 0.0]])
    params = StereoNoiseParams(focal_px=None, subpixel_px=0.0, flying_pixel_prob=0.0)
    cam = DepthCamera(w, D435I_848X480, noise="parametric", noise_params=params)
    cam_pos, q = pose([0.0, 0.0, 5.0])
    row = cam.render(cam_pos, q)[240].astype(float) / 1000.0
    pole = np.flatnonzero(np.abs(row - z_pole) < 0.3)
    left, right = pole.min(), pole.max()
    width = D435I_848X480.fx_px * 0.05 * (1 / z_pole - 1 / z_wall)   # 7.07 px
    hole = np.flatnonzero(row[:left] == 0)
    assert len(hole) == pytest.approx(width, abs=1.5)
    assert hole.max() == left - 1
    assert np.all(row[right + 1:right + 20] > 0)                     # no shadow on the right side
    off = DepthCamera(w, D435I_848X480, noise="off").render(cam_pos, q)[240]
    assert np.all(off[:left] > 0)


def test_flying_pixels_sit_between_the_two_surfaces_on_edges_only():
    w = world_of(cyl=[[2.0, 0.0, 0.3, 10.0]], box=[[6.5, 0.0, 5.0, 0.5, 30.0, 5.0, 0.0]])
    params = StereoNoiseParams(focal_px=None, subpixel_px=0.0, flying_pixel_prob=1.0, shadows=False)
    cam_pos, q = pose([0.0, 0.0, 5.0])
    noisy = DepthCamera(w, SMALL, noise="parametric", noise_params=params).render(cam_pos, q).astype(int)
    clean = DepthCamera(w, SMALL, noise="off").render(cam_pos, q).astype(int)
    changed = np.argwhere(np.abs(noisy - clean) > 2)
    assert len(changed) >= SMALL.height_px                             # both edges, most rows
    for v, u in changed:
        assert 1700 <= noisy[v, u] <= 6000
        assert abs(clean[v, u - 1] - clean[v, u + 1]) > 1000              # a depth edge


def test_sgm_mode_measures_a_textured_wall():
    k = CameraIntrinsics(320, 240, 160.0, 160.0, 160.0, 120.0)
    w = world_of(box=[[2.5, 0.0, 2.5, 0.5, 10.0, 2.5, 0.0]])    # face at 2 m: disparity 4 px
    cam = DepthCamera(w, k, noise="sgm", baseline_m=0.05)
    depth = cam.render(*pose([0.0, 0.0, 2.0])).astype(float) / 1000.0
    wall = depth[40:200, 60:300]      # skip the left band SGBM cannot match (its disparity range)
    valid = wall > 0
    assert valid.mean() > 0.8
    assert np.median(wall[valid]) == pytest.approx(2.0, rel=0.03)
    assert np.all(depth[:, :30] == 0)


def test_bad_arguments_are_refused_with_their_names():
    w = world_of()
    with pytest.raises(ValueError, match="noise"):
        DepthCamera(w, SMALL, noise="gaussian")
    with pytest.raises(ValueError, match="depth range"):
        DepthCamera(w, SMALL, depth_min_m=5.0, depth_max_m=1.0)
    with pytest.raises(ValueError, match="pos_enu_m"):
        render_training_batch(w, np.zeros((3, 2)), np.zeros(3))
    with pytest.raises(ValueError, match="cam_pos_enu_m"):
        render_depth_mm(w, SMALL, [0.0, np.nan, 1.0], [1.0, 0.0, 0.0, 0.0])
    assert D435I_640X480.hfov_deg == pytest.approx(79.75, abs=0.1)
