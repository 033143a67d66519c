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
from sim_bridge.camera.render import render_depth_mm
from sim_bridge.camera.training import render_training_batch
from sim_bridge.world.generator import generate_world
from sim_bridge.world.sdf import distance_to_obstacles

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


def _area_reference(depth_mm, intrinsics, spec, depth_scale_m=0.001):
    """The numpy + cv2.integral path that area_kernel.py replaced: a table lookup, the integral image, bilinear
    reads of it at the network pixels' fractional edges, the band's scale and fill offset, rounded."""
    from mavrl_deploy.depth import _lut, _plan

    plan = _plan(intrinsics, spec)
    v = np.take(_lut(depth_scale_m, spec), depth_mm, mode="clip")
    integral = cv2.integral(v, sdepth=cv2.CV_64F)
    r0 = integral[plan.iy]
    r0 = r0 + (integral[plan.iy + 1] - r0) * plan.fy
    c0 = r0[:, plan.ix]
    c0 = c0 + (r0[:, plan.ix + 1] - c0) * plan.fx
    box = c0[1:, 1:] - c0[:-1, 1:] - c0[1:, :-1] + c0[:-1, :-1]
    return np.clip(np.rint(box * plan.scale + plan.offset), 0.0, 255.0).astype(np.uint8)


@pytest.mark.parametrize("spec", [DEFAULT_SPEC, DepthPreprocessSpec(invalid="near"), FULL], ids=["far", "near", "no-band"])
def test_the_compiled_area_kernel_equals_the_numpy_reference_bit_for_bit(spec):
    rng = np.random.default_rng(3)
    for k in (D435I_848X480, D435I_640X480, CameraIntrinsics(300, 200, 150.0, 151.0, 149.2, 101.7)):
        shape = (k.height_px, k.width_px)
        frames = [rng.integers(0, 65535, shape).astype(np.uint16),                  # every raw value, far past the clip
                  np.where(rng.random(shape) < 0.2, 0, rng.integers(100, 13000, shape)).astype(np.uint16),  # holes
                  np.full(shape, 4321, np.uint16), np.zeros(shape, np.uint16)]
        for d in frames:
            np.testing.assert_array_equal(preprocess_depth(d, k, spec=spec), _area_reference(d, k, spec))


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


# --- the depth worker (sensors/worker.py) -------------------------------------------------------


class ListSource:
    """A DepthSource over a list of frames: `advance()` makes the next one the newest (a camera delivering it)."""

    def __init__(self, frames) -> None:
        self.frames = frames
        self.i = -1
        self.closed = False
        self.fail = False

    def advance(self) -> None:
        self.i += 1

    def latest(self):
        if self.fail:
            raise OSError("USB device disconnected")
        return self.frames[self.i] if self.i >= 0 else None

    def close(self) -> None:
        self.closed = True


def _frames(n: int, k=D435I_848X480):
    from mavrl_deploy.records import DepthFrame

    rng = np.random.default_rng(3)
    return [DepthFrame(rng.integers(0, 12000, (k.height_px, k.width_px), dtype=np.uint16), 0.1 * i, i, k)
            for i in range(n)]


def test_depth_worker_prepares_each_new_frame_with_its_own_stamp():
    import time

    from mavrl_deploy.records import DepthFrame
    from mavrl_deploy.sensors.worker import DepthWorker

    frames = _frames(3)
    src = ListSource(frames + [DepthFrame(np.zeros((10, 10), np.uint16), 0.3, 3, D435I_848X480)])
    w = DepthWorker(src, DEFAULT_SPEC, threaded=True, poll_s=0.001).start()
    try:
        assert w.latest() is None and w.prepared() is None
        for i in range(3):
            src.advance()
            deadline = time.monotonic() + 5.0
            while (w.prepared() is None or w.prepared().frame is not frames[i]) and time.monotonic() < deadline:
                time.sleep(0.002)
            p = w.prepared()
            assert p.frame is frames[i] and w.latest() is frames[i] and p.error is None and p.prep_ms > 0
            assert np.array_equal(p.image_u8, preprocess_depth(frames[i].depth_mm, frames[i].intrinsics))
        src.advance()                        # a frame of the wrong size: an error on the frame, the thread goes on
        deadline = time.monotonic() + 5.0
        while w.prepared().frame.seq != 3 and time.monotonic() < deadline:
            time.sleep(0.002)
        assert w.prepared().image_u8 is None and "shape (10, 10)" in w.prepared().error and w.errors == 1
        src.fail = True                      # the driver raises: frames stop getting newer (stale depth)
        time.sleep(0.02)
        assert w.latest().seq == 3 and w._thread.is_alive()
        assert w.frames == 4
    finally:
        w.close()
    assert src.closed and not w._thread.is_alive()


def test_depth_worker_sync_mode_and_relay_only():
    from mavrl_deploy.sensors.worker import DepthWorker

    frames = _frames(2)
    src = ListSource(frames)
    w = DepthWorker(src, DEFAULT_SPEC, threaded=False)
    w.sync()
    assert w.latest() is None
    src.advance()
    w.sync()
    assert w.prepared().frame is frames[0] and w._thread is None
    w.sync()                                 # nothing new: nothing redone
    assert w.frames == 1 and len(w.prep_ms) == 1
    relay = DepthWorker(ListSource(frames), DEFAULT_SPEC, threaded=False, preprocess=False)
    relay.source.advance()
    relay.sync()
    assert relay.latest() is frames[0] and relay.prepared() is None


def test_depth_worker_encodes_each_prepared_frame_and_keeps_an_encoder_error_on_the_frame():
    """With `encode` (the flight loop passes OnnxPolicy.encode) each prepared image carries its code; an encoder that
    raises (NaN output) marks that frame, which the loop's policy step turns into a brake."""
    from mavrl_deploy.sensors.worker import DepthWorker

    frames = _frames(2)
    calls = []

    def encode(image):
        calls.append(image)
        if len(calls) == 2:
            raise RuntimeError("encoder.onnx output 'z_vae' is not finite")
        return np.full(64, float(image.mean()), np.float32)

    w = DepthWorker(ListSource(frames), DEFAULT_SPEC, threaded=False, encode=encode)
    w.source.advance()
    w.sync()
    p = w.prepared()
    assert p.encode_error is None and p.z_vae.shape == (64,) and calls[0] is p.image_u8
    w.source.advance()
    w.sync()
    p = w.prepared()
    assert p.frame is frames[1] and p.z_vae is None and "not finite" in str(p.encode_error)
    assert p.image_u8 is not None and p.error is None        # the frame itself was fine


def _relevel_by_rays(d, k, q):
    """relevel_depth's definition pixel by pixel: each level ray -> the source pixel on it -> that point's level depth."""
    r_cam = quat_to_matrix(q)
    m_cam_lvl = r_cam.T @ level_rotation(q)
    h, w = d.shape
    out = np.zeros_like(d)
    for v in range(h):
        for u in range(w):
            ray = m_cam_lvl @ np.array([(u - k.cx_px) / k.fx_px, (v - k.cy_px) / k.fy_px, 1.0])
            us, vs = k.cx_px + k.fx_px * ray[0] / ray[2], k.cy_px + k.fy_px * ray[1] / ray[2]
            ui, vi = int(math.floor(us + 0.5)), int(math.floor(vs + 0.5))
            if ray[2] > 0 and 0 <= ui < w and 0 <= vi < h and d[vi, ui] > 0:
                src = np.array([(ui - k.cx_px) / k.fx_px, (vi - k.cy_px) / k.fy_px, 1.0])
                out[v, u] = max(0, round(d[vi, ui] * float((m_cam_lvl.T @ src)[2])))
    return out


def test_relevel_homography_matches_the_per_pixel_definition():
    k = CameraIntrinsics(106, 60, 53.0, 53.0, 53.0, 30.0)    # small: the reference is a Python loop
    rng = np.random.default_rng(5)
    d = rng.integers(300, 9000, (60, 106)).astype(np.uint16)
    d[rng.random((60, 106)) < 0.1] = 0
    for body in (quat_from_euler_zyx(0.1, math.radians(25.0), 0.4), quat_from_euler_zyx(-0.2, math.radians(-15.0), 2.0)):
        _, q = camera_pose(np.zeros(3), body, (0, 0, 0), (0, 0, 0))
        fast, _ = relevel_depth(d, k, q)
        ref = _relevel_by_rays(d, k, q)
        same = np.abs(fast.astype(int) - ref.astype(int)) <= 1           # +-1 mm: float32 rounding
        assert same.mean() > 0.98, same.mean()                          # the rest: nearest-pixel ties at .5
        assert (fast > 0).mean() == pytest.approx((ref > 0).mean(), abs=0.02)


def test_attitude_history_interpolates_and_waits_for_the_exposure_time():
    from mavrl_deploy.frames import quat_to_euler_zyx
    from mavrl_deploy.sensors.worker import AttitudeHistory

    h = AttitudeHistory()
    assert h.at(0.0) is None
    q0, q1 = quat_from_euler_zyx(0.0, 0.0, 0.0), quat_from_euler_zyx(0.0, 0.2, 0.0)
    h.add(1.0, q0)
    h.add(1.0, q1)                          # a repeated stamp (a telemetry snapshot) is ignored
    h.add(1.1, -q1)                         # the other hemisphere: the same attitude
    assert quat_to_euler_zyx(h.at(1.05))[1] == pytest.approx(0.1, abs=1e-3)
    np.testing.assert_allclose(h.at(0.5), q0)                   # before the history: the oldest
    assert h.at(1.2) is None                                    # not measured yet: wait
    np.testing.assert_allclose(np.abs(h.at(1.2, wait=False)), np.abs(q1))


def test_depth_worker_relevels_with_the_attitude_at_exposure():
    from mavrl_deploy.sensors.worker import ATTITUDE_WAIT_POLLS, DepthWorker

    w = generate_world(8, 3.0)
    k = D435I_848X480
    _, q_cam = camera_pose(w.start_enu_m, quat_from_euler_zyx(0.0, math.radians(15.0), 0.3), (0, 0, 0), (0, 0, 0))
    tilted = render_depth_mm(w, k, w.start_enu_m, q_cam, 0.2, 10.0)
    from mavrl_deploy.records import DepthFrame

    frame = DepthFrame(tilted, 2.0, 7, k)
    asked = []

    def rotation(t_s, wait):
        asked.append((t_s, wait))
        return None if len(asked) < 3 else q_cam           # the telemetry reaches the exposure time at the 3rd poll

    src = ListSource([frame])
    src.advance()
    worker = DepthWorker(src, DEFAULT_SPEC, threaded=False, camera_rotation=rotation)
    worker.sync()
    worker.sync()
    assert worker.prepared() is None and worker.latest() is frame       # waiting for the attitude
    worker.sync()
    expected = preprocess_depth(relevel_depth(tilted, k, q_cam)[0], k)
    assert np.array_equal(worker.prepared().image_u8, expected) and asked == [(2.0, True)] * 3
    assert not np.array_equal(expected, preprocess_depth(tilted, k))
    # Telemetry that never reaches the stamp: after ATTITUDE_WAIT_POLLS polls the newest attitude is used.
    never = DepthWorker(ListSource([frame]), DEFAULT_SPEC, threaded=False,
                        camera_rotation=lambda t, wait: None if wait else q_cam)
    never.source.advance()
    for _ in range(ATTITUDE_WAIT_POLLS):
        never.sync()
    assert never.prepared() is None
    never.sync()
    assert np.array_equal(never.prepared().image_u8, expected)


def test_ground_in_range_follows_the_camera_geometry():
    # D435i 848x480, fy = 425, cy = 240: the bottom row looks atan(239.5 / 425) = 29.4 deg below the axis.
    from mavrl_deploy.config import CameraConfig
    from mavrl_deploy.depth import ground_in_range
    from mavrl_deploy.frames import quat_from_euler_zyx

    cam = CameraConfig(position_body_m=(0.0, 0.0, 0.0))
    pos = np.array([3.0, -1.0, 2.5])
    # Level at 2.5 m: the bottom-centre pixel meets the ground at depth 2.5 / (239.5 / 425) = 4.44 m, in range.
    assert ground_in_range(pos, quat_from_euler_zyx(0.0, 0.0, 1.0), cam)
    # Nose up 20 deg (FLU pitch -20): the lowest rays dip 9.4 deg, the ground is met beyond 10 m: open view.
    assert not ground_in_range(pos, quat_from_euler_zyx(0.0, np.radians(-20.0), 1.0), cam)
    # Nose up 15 deg: the bottom corners still reach it within 10 m.
    assert ground_in_range(pos, quat_from_euler_zyx(0.0, np.radians(-15.0), 1.0), cam)
    # 30 m up, level: even the bottom row meets the ground at 30 / (239.5 / 425) = 53 m: open view.
    assert not ground_in_range(np.array([0.0, 0.0, 30.0]), quat_from_euler_zyx(0.0, 0.0, 0.0), cam)
    # Nose down 45 deg at 30 m: the axis meets it at 30 / sin(45 deg) = 42 m, the bottom row at 30 / sin(74.4 deg)
    # * cos(29.4 deg) = 27 m: still beyond 10 m.
    assert not ground_in_range(np.array([0.0, 0.0, 30.0]), quat_from_euler_zyx(0.0, np.radians(45.0), 0.0), cam)
    # At or below the EKF origin's height the check cannot tell: it assumes the ground is in view.
    assert ground_in_range(np.array([0.0, 0.0, -0.1]), quat_from_euler_zyx(0.0, np.radians(-60.0), 0.0), cam)


def test_the_area_kernel_compiles_without_a_writable_cache(monkeypatch):
    """A read-only install under a unit with no cache directory: numba refuses cache=True; the kernel still runs."""
    import numba

    from mavrl_deploy import area_kernel

    real_njit = numba.njit

    def njit(**kw):
        if kw.get("cache"):
            raise RuntimeError("cannot cache function '_area_resample': no locator available for file 'x.py'")
        return real_njit(**kw)

    monkeypatch.setattr(numba, "njit", njit)
    kernel = area_kernel.compile_kernel(area_kernel._area_resample)
    assert type(kernel._cache).__name__ == "NullCache"              # numba keeps nothing on disk for it
    from mavrl_deploy.depth import _lut, _plan

    k, spec = D435I_640X480, DEFAULT_SPEC
    d = np.random.default_rng(4).integers(0, 12000, (k.height_px, k.width_px)).astype(np.uint16)
    plan, n = _plan(k, spec), spec.size_px
    out = np.empty((n, n), np.uint8)
    kernel(d, _lut(0.001, spec), plan.iy, plan.fy, plan.ix, plan.fx, plan.scale, plan.offset,
           np.empty((k.height_px + 1, k.width_px + 1)), np.empty((n + 1, n + 1)), out)
    np.testing.assert_array_equal(out, preprocess_depth(d, k, spec=spec))
