"""sensors/realsense.py through the real pyrealsense2 SDK without a camera: an rs.software_device with a z16
depth stream fed rendered sim scenes, the real librealsense filters in the configured order, depth.py on the
result, hardware-clock mapping, the newest-frame queue, reconnect after a (simulated) USB drop, and playback
of a recording made from the software device (librealsense 2.59 records rosbag2 .db3, not ROS1 .bag)."""

import math
import time
from dataclasses import replace

import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2", reason="pyrealsense2 (and its libusb-1.0) is not installed",
                         exc_type=ImportError)

from mavrl_deploy.clock import MonotonicClock  # noqa: E402
from mavrl_deploy.config import CameraConfig, RealsenseConfig  # noqa: E402
from mavrl_deploy.depth import camera_pose, preprocess_depth  # noqa: E402
from mavrl_deploy.frames import quat_from_yaw_enu  # noqa: E402
from mavrl_deploy.records import CameraIntrinsics  # noqa: E402
from mavrl_deploy.sensors.realsense import (  # noqa: E402
    FILTER_ORDER,
    HardwareClockMap,
    RealsenseError,
    RealsenseSource,
    apply_filter_chain,
    build_filter_chain,
    read_device_calibration,
)
from sim_bridge.camera.depth_camera import DepthCamera  # noqa: E402
from sim_bridge.world.generator import generate_world  # noqa: E402

W, H, FPS = 848, 480, 30
INTR = CameraIntrinsics(W, H, 421.75, 421.25, 425.25, 238.875)   # a unit's own numbers (exact in float32)
CAMERA = CameraConfig(serial="838212070001", width_px=W, height_px=H, fps_hz=FPS)
FAST = RealsenseConfig(frame_timeout_s=0.3, reconnect_period_s=0.05)
ALL_ON = replace(FAST, decimation=True, spatial=True, temporal=True, hole_filling=True, spatial_holes_fill=2)


class SoftwareCamera:
    """A software RealSense: one depth sensor with a z16 848x480@30 stream; push() injects a frame."""

    def __init__(self, serial: str = CAMERA.serial, intr: CameraIntrinsics = INTR, depth_units: float = 0.001):
        self.dev = rs.software_device()
        self.sensor = self.dev.add_sensor("Stereo Module")
        k = rs.intrinsics()
        k.width, k.height, k.fx, k.fy, k.ppx, k.ppy = intr.width_px, intr.height_px, intr.fx_px, intr.fy_px, \
            intr.cx_px, intr.cy_px
        k.model, k.coeffs = rs.distortion.brown_conrady, [0.0] * 5
        vs = rs.video_stream()
        vs.type, vs.index, vs.uid, vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = (
            rs.stream.depth, 0, 0, intr.width_px, intr.height_px, FPS, 2, rs.format.z16)
        vs.intrinsics = k
        self.profile = self.sensor.add_video_stream(vs).as_video_stream_profile()
        self.sensor.add_read_only_option(rs.option.depth_units, depth_units)
        for what, value in ((rs.camera_info.serial_number, serial), (rs.camera_info.name, "Intel RealSense D435I"),
                            (rs.camera_info.firmware_version, "5.16.0.1"), (rs.camera_info.product_line, "D400"),
                            (rs.camera_info.product_id, "0B3A")):
            self.dev.register_info(what, value)
        self.number = 0

    def push(self, depth: np.ndarray, hw_ms: float) -> None:
        f = rs.software_video_frame()
        f.pixels = np.ascontiguousarray(depth, dtype=np.uint16)
        f.stride, f.bpp = depth.shape[1] * 2, 2
        f.timestamp, f.domain, f.frame_number = hw_ms, rs.timestamp_domain.hardware_clock, self.number
        f.profile = self.profile
        self.sensor.on_video_frame(f)
        self.number += 1


@pytest.fixture(scope="module")
def scenes():
    """Four rendered forest views (parametric stereo noise: holes, flying pixels) at the unit's intrinsics."""
    world = generate_world(3, poisson_radius_m=3.0)
    cam = DepthCamera(world, INTR, noise="parametric", seed=1)
    out = []
    for i in range(4):
        pos, q = camera_pose(np.array([0.5 * i, 0.0, 1.5]), quat_from_yaw_enu(math.pi / 2), (0.0, 0.0, 0.0),
                             (0.0, 0.0, 0.0))
        out.append(cam.render(pos, q))
    assert all((s == 0).any() and (s > 0).mean() > 0.3 for s in out)   # holes and returns, like a D435i
    return out


def wait_frame(src, pred, timeout_s=3.0):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        f = src.latest()
        if f is not None and pred(f):
            return f
        time.sleep(0.005)
    return src.latest()


def test_filter_chain_order_and_options():
    assert build_filter_chain(RealsenseConfig()) == []   # off by default: the network saw raw stereo depth
    chain = build_filter_chain(ALL_ON)
    assert [n for n, _ in chain] == list(FILTER_ORDER)
    dec, spatial, temporal, holes = chain[0][1], chain[2][1], chain[3][1], chain[5][1]
    assert dec.get_option(rs.option.filter_magnitude) == ALL_ON.decimation_magnitude
    assert spatial.get_option(rs.option.holes_fill) == 2
    assert temporal.get_option(rs.option.filter_smooth_alpha) == pytest.approx(ALL_ON.temporal_smooth_alpha)
    assert holes.get_option(rs.option.holes_fill) == ALL_ON.hole_filling_mode
    only_temporal = [n for n, _ in build_filter_chain(replace(FAST, temporal=True))]
    assert only_temporal == ["depth_to_disparity", "temporal", "disparity_to_depth"]
    no_disp = [n for n, _ in build_filter_chain(replace(FAST, spatial=True, disparity_domain=False))]
    assert no_disp == ["spatial"]


def test_software_device_raw_frames_match_and_preprocess(scenes):
    cam = SoftwareCamera()
    calib = read_device_calibration(cam.dev, CAMERA)
    assert calib.intrinsics == INTR and calib.serial == CAMERA.serial and calib.depth_scale_m == pytest.approx(0.001)
    src = RealsenseSource(CAMERA, MonotonicClock(), FAST, find_devices=lambda: [cam.dev])
    try:
        assert src.wait_connected(3.0)
        cam.push(scenes[0], 1000.0)
        f = wait_frame(src, lambda f: True)
        assert f is not None and f.depth_mm.dtype == np.uint16 and f.depth_mm.shape == (H, W)
        np.testing.assert_array_equal(f.depth_mm, scenes[0])   # no filter on: the raw frame, bit for bit
        assert f.intrinsics == INTR and f.seq == 0
        net = preprocess_depth(f.depth_mm, f.intrinsics, 0.001)   # DepthFrame is always mm
        np.testing.assert_array_equal(net, preprocess_depth(scenes[0], INTR, 0.001))
        assert net.shape == (256, 256) and net.dtype == np.uint8
    finally:
        src.close()


def test_filters_run_in_configured_order_on_sim_scenes(scenes):
    """The source's output equals the same real filters applied by hand in FILTER_ORDER, and differs
    from another order (so the order is observable)."""
    cfg = replace(FAST, decimation=True, spatial=True, hole_filling=True)
    cam = SoftwareCamera()
    src = RealsenseSource(CAMERA, MonotonicClock(), cfg, find_devices=lambda: [cam.dev])
    try:
        assert src.wait_connected(3.0)
        cam.push(scenes[1], 1000.0)
        f = wait_frame(src, lambda f: True)
        assert f is not None
    finally:
        src.close()
    # Reference: a second software device whose frame goes through fresh filter objects in the same order.
    ref = SoftwareCamera(serial="ref")
    sensor = ref.dev.query_sensors()[0]
    q = rs.frame_queue(1, keep_frames=True)
    sensor.open(sensor.get_stream_profiles()[0])
    sensor.start(q)
    try:
        ref.push(scenes[1], 1000.0)
        frame = q.wait_for_frame(2000)
        chain = build_filter_chain(cfg)
        assert [n for n, _ in chain] == ["decimation", "depth_to_disparity", "spatial", "disparity_to_depth", "hole_filling"]
        expected = np.asanyarray(apply_filter_chain(frame, chain).get_data()).copy()
        swapped = [chain[-1]] + chain[:-1]   # hole filling first
        other = np.asanyarray(apply_filter_chain(frame, swapped).get_data()).copy()
        before_holes = np.asanyarray(apply_filter_chain(frame, build_filter_chain(replace(cfg, hole_filling=False)))
                                     .get_data()).copy()
    finally:
        sensor.stop()
        sensor.close()
    assert f.depth_mm.shape == (H // 2, W // 2) == expected.shape
    np.testing.assert_array_equal(f.depth_mm, expected)
    assert not np.array_equal(expected, other)
    assert (f.depth_mm == 0).mean() < 0.5 * (before_holes == 0).mean()   # hole filling ran last
    assert f.intrinsics.width_px == W // 2 and f.intrinsics.fx_px == pytest.approx(INTR.fx_px / 2, rel=0.01)
    net = preprocess_depth(f.depth_mm, f.intrinsics, 0.001)
    assert net.shape == (256, 256)


def test_newest_frame_queue_seq_and_depth_units(scenes):
    cam = SoftwareCamera(depth_units=0.0001)   # 0.1 mm units (a D405-like scale): converted to mm
    src = RealsenseSource(CAMERA, MonotonicClock(), FAST, find_devices=lambda: [cam.dev])
    try:
        assert src.wait_connected(3.0)
        assert src.depth_scale_m == pytest.approx(1e-4)
        raw = (scenes[2].astype(np.uint32) * 10).clip(0, 65535).astype(np.uint16)
        for i in range(5):   # a burst: the one-frame queue keeps the newest
            cam.push(raw, 1000.0 + 33.3 * i)
        f = wait_frame(src, lambda f: f.seq == 4)
        assert f is not None and f.seq == 4
        ok = raw < 65535
        np.testing.assert_array_equal(f.depth_mm[ok], np.rint(raw[ok] / 10.0).astype(np.uint16))
        assert src.stats.frames <= 5
    finally:
        src.close()


def test_hardware_clock_map():
    m = HardwareClockMap(window_s=1.0, latency_s=0.002)
    # Arrival = hardware + 10.0 s offset + a jittered transport delay (>= 3 ms).
    delays = [0.008, 0.003, 0.012, 0.005]
    out = [m.map(100.0 + 0.0333 * i, 110.0 + 0.0333 * i + d) for i, d in enumerate(delays)]
    assert out[0] == pytest.approx(100.0 + 10.008 - 0.002)
    assert out[3] == pytest.approx(100.0 + 0.0999 + 10.003 - 0.002)   # the least-delayed frame sets the offset
    # Past the window the old minimum is forgotten (follows drift).
    assert m.map(102.0, 112.02) == pytest.approx(102.0 + 10.02 - 0.002)
    # A hardware clock that restarts (device reset) resets the map.
    assert m.map(5.0, 112.1) == pytest.approx(112.1 - 0.002)


def test_stamps_on_flight_clock(scenes):
    cam = SoftwareCamera()
    clock = MonotonicClock()
    src = RealsenseSource(CAMERA, clock, FAST, find_devices=lambda: [cam.dev])
    try:
        assert src.wait_connected(3.0)
        stamps = []
        for i in range(4):
            t_push = clock.now()
            cam.push(scenes[0], 5000.0 + 33.333 * i)   # hardware clock: 5 s since the camera booted
            f = wait_frame(src, lambda f, i=i: f.seq == i)
            assert f.seq == i
            assert t_push - 0.5 < f.stamp_s <= clock.now()   # on the flight clock, never in the future
            stamps.append(f.stamp_s)
            time.sleep(1.0 / FPS)
        # The offset is the least delay seen so far: it can only shrink, so stamps never advance faster than the
        # hardware clock (arrival jitter does not enter; HardwareClockMap's test pins the exact values).
        assert np.all(np.diff(stamps) <= 0.033333 + 1e-6)
    finally:
        src.close()


def test_reconnect_after_usb_drop(scenes):
    """The camera vanishes (no frames, not enumerated), then re-enumerates as a new device object with the
    same serial: the source re-finds it without a restart; meanwhile latest() keeps the last (aging) frame."""
    first = SoftwareCamera()
    present = {"devs": [first.dev, SoftwareCamera(serial="other").dev]}
    src = RealsenseSource(CAMERA, MonotonicClock(), FAST, find_devices=lambda: present["devs"])
    try:
        assert src.wait_connected(3.0) and src.serial == CAMERA.serial
        first.push(scenes[0], 1000.0)
        first.push(scenes[0], 1033.3)
        last = wait_frame(src, lambda f: f.seq == 1)
        assert last.seq == 1
        present["devs"] = []                       # unplugged
        t_end = time.monotonic() + 3.0
        while src.connected and time.monotonic() < t_end:
            time.sleep(0.01)
        assert not src.connected and src.stats.drops == 1
        assert src.latest() is last                # stale: the supervisor ages it out
        time.sleep(0.2)
        assert src.stats.connects == 1             # nothing to find yet
        second = SoftwareCamera()                  # plugged back in: a new device, counter restarts at 0
        present["devs"] = [second.dev]
        assert src.wait_connected(3.0) and src.stats.connects == 2
        second.push(scenes[3], 10.0)
        f = wait_frame(src, lambda f: f.seq > 1)
        assert f.seq == 2                          # seq keeps counting across the reconnect
        np.testing.assert_array_equal(f.depth_mm, scenes[3])
    finally:
        src.close()


def test_unsupported_mode_is_a_clear_error():
    cam = SoftwareCamera()
    with pytest.raises(RealsenseError, match=r"640x480@30 z16 is not supported.*848x480@30"):
        read_device_calibration(cam.dev, replace(CAMERA, width_px=640))


def test_playback_of_a_recording(tmp_path, scenes):
    """rs.recorder wraps the software device and writes a rosbag2 file (.db3: librealsense 2.59 refuses .bag);
    the source then reads it back as a playback device, frames bit for bit, intrinsics from the file."""
    path = str(tmp_path / "depth.db3")
    cam = SoftwareCamera()
    rec = rs.recorder(path, cam.dev)
    sensor = rec.query_sensors()[0]
    sensor.open(sensor.get_stream_profiles()[0])
    sensor.start(rs.frame_queue(1))
    for i in range(3):
        cam.push(scenes[i], 2000.0 + 33.3 * i)
        time.sleep(0.04)
    time.sleep(0.2)
    sensor.stop()
    sensor.close()
    del sensor, rec   # the recorder finishes the file when released
    ctx = rs.context()
    dev = ctx.load_device(path)
    dev.as_playback().set_real_time(False)
    calib = read_device_calibration(dev, CAMERA)
    assert calib.intrinsics == INTR and calib.serial == CAMERA.serial
    src = RealsenseSource(CAMERA, MonotonicClock(), replace(FAST, frame_timeout_s=5.0), find_devices=lambda: [dev])
    try:
        seen = {}
        t_end = time.monotonic() + 5.0
        while len(seen) < 3 and time.monotonic() < t_end:
            f = src.latest()
            if f is not None:
                seen[f.seq] = f
            time.sleep(0.001)
    finally:
        src.close()
    assert seen, "no frame came back from the recording"
    for f in seen.values():   # the newest-frame queue may skip some in non-real-time playback
        assert f.intrinsics == INTR
        assert any(np.array_equal(f.depth_mm, s) for s in scenes[:3])


def test_no_camera_and_wrong_mode_keep_the_source_alive():
    """No device (the default enumeration finds none here, or a list without our serial): latest() is None and
    close() returns promptly; a device without the configured mode is retried with the reason in stats."""
    src = RealsenseSource(CAMERA, MonotonicClock(), FAST)   # real rs.context(): no camera on a CI machine
    try:
        time.sleep(0.2)
        if not src.connected:
            assert src.latest() is None
    finally:
        t0 = time.monotonic()
        src.close()
        assert time.monotonic() - t0 < 2.0
    cam = SoftwareCamera()
    src = RealsenseSource(replace(CAMERA, fps_hz=60), MonotonicClock(), FAST, find_devices=lambda: [cam.dev])
    try:
        t_end = time.monotonic() + 3.0
        while src.stats.errors < 2 and time.monotonic() < t_end:
            time.sleep(0.01)
        assert src.stats.errors >= 2 and not src.connected and src.latest() is None
        assert "848x480@60 z16 is not supported" in src.stats.last_error
    finally:
        src.close()
