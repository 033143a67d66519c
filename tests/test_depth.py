"""mavrl_deploy.depth: the one z16 -> network-input function. Hand-computed pixels, the area filter
against cv2.INTER_AREA, the same scene through the training camera and both D435i modes, the spec's
serialisation, and the gravity-aligned re-projection."""

import math

import cv2
import numpy as np
import pytest

from mavrl_deploy.depth import (
    DEFAULT_SPEC,
    DEPTH_CLIP_M,
    NET_SIZE_PX,
    TRAIN_HFOV_DEG,
    DepthPreprocessSpec,
    camera_pose,
    level_rotation,
    preprocess_depth,
    preprocess_depth_batch,
    relevel_depth,
)
from mavrl_deploy.frames import quat_from_euler_zyx, quat_from_yaw_enu, quat_to_matrix
from mavrl_deploy.records import D435I_640X480, D435I_848X480, TRAINING_CAMERA, CameraIntrinsics
from sim_bridge.camera import render_depth_mm, render_training_batch
from sim_bridge.world import distance_to_obstacles, generate_world

FULL = DepthPreprocessSpec(valid_vfov_deg=TRAIN_HFOV_DEG)    # no vertical band


def test_constants_and_the_network_view():
    assert (NET_SIZE_PX, TRAIN_HFOV_DEG, DEPTH_CLIP_M) == (256, 70.0, 12.0)
    assert DEFAULT_SPEC.target_intrinsics == TRAINING_CAMERA
    # the default band fits inside both D435i modes' vertical fields
    assert DEFAULT_SPEC.valid_vfov_deg < min(D435I_848X480.vfov_deg, D435I_640X480.vfov_deg)


def test_training_camera_pixels_by_hand():
    d = np.zeros((256, 256), np.uint16)
    d[:, 0] = 1000          # 1 m -> 255/12 = 21.25 -> 21
    d[:, 1] = 6000          # 6 m -> 127.5 -> 128 (round half to even gives 128)
    d[:, 2] = 12000         # the clip distance -> 255
    d[:, 3] = 30000         # beyond the clip -> 255
    d[:, 4] = 0             # no data
    d[:, 5] = 3           # 3 mm -> 0.06 -> 0
    far = preprocess_depth(d, TRAINING_CAMERA, spec=FULL)
    near = preprocess_depth(d, TRAINING_CAMERA, spec=DepthPreprocessSpec(valid_vfov_deg=70.0, invalid="near"))
    assert far.dtype == np.uint8 and far.shape == (256, 256)
    np.testing.assert_array_equal(far[100, :6], [21, 128, 255, 255, 255, 0])
    np.testing.assert_array_equal(near[100, :6], [21, 128, 255, 255, 0, 0])
    # a depth scale of 0.1 mm (some RealSense units) reads the same raw values as a tenth
    np.testing.assert_array_equal(preprocess_depth(d, TRAINING_CAMERA, 1e-4, FULL)[100, :3], [2, 13, 26])


def test_rows_outside_the_valid_band_read_as_invalid():
    d = np.full((256, 256), 3000, np.uint16)     # 3 m everywhere -> 63.75 -> 64
    out = preprocess_depth(d, TRAINING_CAMERA)
    half = math.tan(math.radians(29.0)) / math.tan(math.radians(35.0)) * 128
    inside = np.abs(np.arange(256) - 128) < half - 1
    outside = np.abs(np.arange(256) - 128) > half + 1
    assert np.all(out[inside] == 64) and np.all(out[outside] == 255)
    assert 40 < outside.sum() < 70                # ~21 % of the rows
    near = preprocess_depth(d, TRAINING_CAMERA, spec=DepthPreprocessSpec(invalid="near"))
    assert np.all(near[outside] == 0)


def test_area_filter_equals_cv2_inter_area_on_an_aligned_crop():
    # a 512 x 512 camera with twice the training focal length and its principal point on the
    # pixel grid maps each network pixel onto exactly 2 x 2 source pixels
    t = TRAINING_CAMERA
    src = CameraIntrinsics(512, 512, 2 * t.fx_px, 2 * t.fy_px, 256.5, 256.5)
    rng = np.random.default_rng(0)
    d = rng.integers(200, 14000, (512, 512)).astype(np.uint16)
    ours = preprocess_depth(d, src, spec=FULL)
    v = np.minimum(d * 0.001, 12.0) / 12.0 * 255.0
    theirs = cv2.resize(v.astype(np.float32), (256, 256), interpolation=cv2.INTER_AREA)
    assert np.abs(ours.astype(int) - np.rint(theirs).astype(int)).max() <= 1
    assert np.mean(ours == np.rint(theirs)) > 0.99


def test_same_scene_through_the_training_camera_and_both_d435i_modes():
    """The acceptance test: one scene, three cameras, one picture (and a fixed centre square fails)."""
    w = generate_world(21, 3.0)
    rng = np.random.default_rng(1)
    for _ in range(3):
        while True:
            p = np.array([rng.uniform(-12, 12), rng.uniform(5, 35), rng.uniform(1.5, 3.0)])
            if distance_to_obstacles(w, p[None])[0] > 1.0:
                break
        yaw = rng.uniform(-math.pi, math.pi)
        train = preprocess_depth(render_training_batch(w, p[None], np.array([yaw]), noise="off")[0], TRAINING_CAMERA)
        assert train.std() > 30                                # a real scene, not a blank
        cam_pos, q = camera_pose(p, quat_from_yaw_enu(yaw), (0, 0, 0), (0, 0, 0))
        for k in (D435I_848X480, D435I_640X480):
            frame = render_depth_mm(w, k, cam_pos, q, 0.2, 10.0)
            diff = np.abs(preprocess_depth(frame, k).astype(int) - train.astype(int))
            # the training camera samples one ray per pixel, the D435i path averages ~2.3 x 2.3 rays:
            # only pixels on object edges differ
            assert diff.mean() < 1.5
            assert np.mean(diff <= 2) > 0.95
        frame = render_depth_mm(w, D435I_640X480, cam_pos, q, 0.2, 10.0)
        scaled = np.where(frame == 0, 255, np.rint(np.minimum(frame / 1000.0, 12.0) / 12.0 * 255.0)).astype(np.uint8)
        centre_square = cv2.resize(scaled[:, 80:560], (256, 256), interpolation=cv2.INTER_AREA)
        assert np.abs(centre_square.astype(int) - train.astype(int)).mean() > 10


def test_batch_equals_single_frames_and_inputs_are_checked():
    rng = np.random.default_rng(2)
    frames = rng.integers(0, 15000, (3, 480, 640)).astype(np.uint16)
    batch = preprocess_depth_batch(frames, D435I_640X480)
    assert batch.shape == (3, 256, 256) and batch.dtype == np.uint8
    for i in range(3):
        np.testing.assert_array_equal(batch[i], preprocess_depth(frames[i], D435I_640X480))
    with pytest.raises(ValueError, match="uint16"):
        preprocess_depth(frames[0].astype(np.float32), D435I_640X480)
    with pytest.raises(ValueError, match=r"shape \(480, 848\)"):
        preprocess_depth(np.zeros((480, 848), np.uint16), D435I_640X480)
    with pytest.raises(ValueError, match="depth_scale_m"):
        preprocess_depth(frames[0], D435I_640X480, depth_scale_m=0.0)


def test_spec_serialises_for_the_manifest_and_rejects_bad_fields():
    spec = DepthPreprocessSpec(clip_m=10.0, invalid="near", valid_vfov_deg=55.0)
    assert DepthPreprocessSpec.from_dict(spec.to_dict()) == spec
    assert DepthPreprocessSpec.from_dict({}) == DEFAULT_SPEC
    with pytest.raises(ValueError, match=r"manifest.json preprocessing: field 'invalid'"):
        DepthPreprocessSpec.from_dict({"invalid": "zero"}, "manifest.json preprocessing")
    with pytest.raises(ValueError, match="unknown field 'clip'"):
        DepthPreprocessSpec.from_dict({"clip": 12.0})
    with pytest.raises(ValueError, match="field 'size_px'"):
        DepthPreprocessSpec.from_dict({"size_px": 256.0})
    with pytest.raises(ValueError, match="clip_m"):
        DepthPreprocessSpec(clip_m=0.0)


def test_level_rotation_keeps_the_heading_and_drops_the_tilt():
    cam_pos, q = camera_pose(np.zeros(3), quat_from_euler_zyx(0.2, 0.35, 1.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    r = level_rotation(q)
    np.testing.assert_allclose(r[:, 1], [0, 0, -1], atol=1e-12)            # image down = world down
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    fwd = quat_to_matrix(q)[:, 2]
    assert math.atan2(r[1, 2], r[0, 2]) == pytest.approx(math.atan2(fwd[1], fwd[0]), abs=1e-12)
    with pytest.raises(ValueError, match="straight up or down"):
        level_rotation(camera_pose(np.zeros(3), quat_from_euler_zyx(0, math.pi / 2, 0), (0, 0, 0), (0, 0, 0))[1])


def test_relevel_turns_a_pitched_frame_into_the_level_one():
    w = generate_world(8, 3.0)
    p = w.start_enu_m
    k = D435I_848X480
    body = quat_from_euler_zyx(0.05, math.radians(20.0), 1.2)        # nose down 20 deg, a little roll
    cam_pos, q = camera_pose(p, body, (0, 0, 0), (0, 0, 0))
    tilted = render_depth_mm(w, k, cam_pos, q, 0.2, 10.0)
    levelled, q_level = relevel_depth(tilted, k, q)
    truth = render_depth_mm(w, k, cam_pos, q_level, 0.2, 10.0)
    both = (levelled > 0) & (truth > 0)
    assert both.mean() > 0.4
    rel = np.abs(levelled[both].astype(float) - truth[both]) / truth[both]
    assert np.mean(rel < 0.01) > 0.97                      # agrees except on resampled edges
    # rows the tilted camera never saw (the top of the level view) are no data
    assert np.all(levelled[:60] == 0) and np.any(truth[:60] > 0)
    # a level frame is returned unchanged
    level_pos, q0 = camera_pose(p, quat_from_yaw_enu(0.7), (0, 0, 0), (0, 0, 0))
    frame = render_depth_mm(w, k, level_pos, q0, 0.2, 10.0)
    np.testing.assert_array_equal(relevel_depth(frame, k, q0)[0], frame)
