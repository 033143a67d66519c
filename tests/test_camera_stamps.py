"""Camera stamps and frame geometry checked where they enter (sensors/stamps.py, the depth worker, the sim camera
client over a real socket, the RealSense source over the real pyrealsense2 software device, and
safety.depth_frame_problem against the configured [camera])."""

from __future__ import annotations

import math
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from mavrl_deploy.config import CameraConfig
from mavrl_deploy.depth import DEFAULT_SPEC
from mavrl_deploy.depth_checks import depth_frame_problem
from mavrl_deploy.records import CameraIntrinsics, DepthFrame
from mavrl_deploy.sensors.stamps import FUTURE_TOLERANCE_S, StampCheck
from mavrl_deploy.sensors.worker import DepthWorker

K = CameraIntrinsics(64, 48, 32.0, 32.0, 32.0, 24.0)


class ManualClock:
    def __init__(self, t: float = 10.0) -> None:
        self.t = t

    def now(self) -> float:
        return self.t

    def sleep_until(self, t_s: float) -> None:
        self.t = max(self.t, t_s)


class OneAtATime:
    """A DepthSource whose newest frame is whatever the test put there last."""

    def __init__(self) -> None:
        self.frame = None

    def latest(self):
        return self.frame

    def close(self) -> None:
        self.frame = None


def frame(stamp_s, seq: int = 0, k: CameraIntrinsics = K, depth=None) -> DepthFrame:
    d = np.full((k.height_px, k.width_px), 3000, np.uint16) if depth is None else depth
    return DepthFrame(d, stamp_s, seq, k)


# --- the pure check ----------------------------------------------------------------------------------


def test_stamp_check_refuses_non_finite_future_and_backwards_stamps_and_clamps_to_arrival():
    c = StampCheck()
    assert c.check(1.0, 1.01).stamp_s == 1.0
    for bad in (math.nan, math.inf, -math.inf, "1.2", None):
        v = c.check(bad, 1.2)
        assert not v.accepted and ("finite" in v.problem or "not a number" in v.problem), (bad, v)
    v = c.check(6.3, 1.3)                       # +5 s: a clock that runs ahead
    assert not v.accepted and "after the frame arrived" in v.problem
    assert c.check(1.3, 1.33).stamp_s == 1.3    # the bad one did not become the reference
    v = c.check(1.3, 1.36)
    assert not v.accepted and "not after the previous" in v.problem
    assert not c.check(1.2, 1.4).accepted
    v = c.check(1.4 + FUTURE_TOLERANCE_S / 2, 1.4)   # a little late: clamped to the arrival
    assert v.accepted and v.stamp_s == 1.4 and c.clamped == 1
    assert c.rejected == 8
    assert c.check(2.0, None).stamp_s == 2.0    # no arrival clock: finite and increasing only
    assert not c.check(math.nan, None).accepted


def test_depth_worker_clamps_to_arrival_and_never_publishes_a_refused_frame():
    """Failed on the unchecked worker: a +5 s stamp was published as it came, a NaN stamp too."""
    clock = ManualClock(10.0)
    src = OneAtATime()
    w = DepthWorker(src, DEFAULT_SPEC, threaded=False, clock=clock)
    src.frame = frame(9.98, 0)
    w.sync()
    assert w.latest().stamp_s == 9.98 and w.latest().arrival_s == 10.0 and w.prepared().frame.stamp_s == 9.98
    clock.t = 10.033
    src.frame = frame(15.0, 1)                  # stamped 5 s in the future
    w.sync()
    assert w.latest().seq == 0 and w.prepared().frame.seq == 0 and w.stamp_rejects == 1
    assert "after the frame arrived" in w.stamp_problem
    for seq, bad in ((2, math.nan), (3, math.inf), (4, 9.5)):
        clock.t += 0.033
        src.frame = frame(bad, seq)
        w.sync()
        assert w.latest().seq == 0, bad
    assert w.stamp_rejects == 4
    clock.t += 0.033
    src.frame = frame(clock.t + 0.01, 5)        # within the tolerance: clamped to its arrival
    w.sync()
    assert w.latest().seq == 5 and w.latest().stamp_s == clock.t and w.prepared().frame.stamp_s == clock.t
    assert w.stamp_problem is None
    src.frame = "not a frame"
    w.sync()
    assert w.latest().seq == 5 and "str, not a DepthFrame" in w.stamp_problem


# --- the sim camera client over a real socket ------------------------------------------------------------


def test_sim_camera_source_refuses_non_finite_and_future_stamps_from_the_socket():
    """Failed before: SimCameraSource mapped every stamp as sent (inf + offset = inf, a +5 s stamp stayed +5 s)."""
    from mavrl_deploy.sensors.sim import SimCameraSource
    from sim_bridge.camera_stream import CameraServer

    clock = ManualClock(100.0)
    with tempfile.TemporaryDirectory(prefix="mavrl-st-") as d:
        address = f"unix:{Path(d) / 'c.sock'}"
        server = CameraServer(address)
        src = SimCameraSource(address, lambda: 90.0, clock)     # flight clock = sim boot clock + 90 s
        try:
            deadline = time.monotonic() + 5.0
            while server.n_clients == 0 and time.monotonic() < deadline:
                time.sleep(0.01)

            def publish(stamp_boot_s, seq):
                server.publish(frame(stamp_boot_s, seq))
                deadline = time.monotonic() + 5.0
                while (src._client.latest() is None or src._client.latest().seq != seq) and time.monotonic() < deadline:
                    time.sleep(0.002)
                return src.latest()

            f = publish(9.99, 1)
            assert f.seq == 1 and f.stamp_s == pytest.approx(99.99) and f.arrival_s == 100.0
            clock.t = 100.04
            for seq, bad in ((2, math.inf), (3, math.nan), (4, 15.0)):      # 15.0 + 90 = 5 s after arrival
                assert publish(bad, seq).seq == 1, bad
                assert src.stamp_problem.startswith(f"frame {seq}: ")
            assert src.stamps.rejected == 3
            clock.t = 100.07
            assert publish(10.06, 5).stamp_s == pytest.approx(100.06)
        finally:
            src.close()
            server.close()


# --- the RealSense source over pyrealsense2's software device -----------------------------------------


def test_realsense_source_refuses_a_nan_hardware_stamp_without_poisoning_the_clock_map():
    """Failed before: the NaN-stamped frame was published with a NaN stamp, and the NaN entered the clock map's
    window, where it could never leave: once the good samples before it aged out, every later frame was stamped NaN
    (and the flight loop's ticks raised)."""
    rs = pytest.importorskip("pyrealsense2", reason="pyrealsense2 (and its libusb-1.0) is not installed",
                             exc_type=ImportError)
    from test_realsense import CAMERA, FAST, SoftwareCamera, wait_frame

    from mavrl_deploy.clock import MonotonicClock
    from mavrl_deploy.sensors.realsense import RealsenseSource

    assert rs.software_device is not None
    cam = SoftwareCamera()
    clock = MonotonicClock()
    src = RealsenseSource(CAMERA, clock, replace(FAST, clock_window_s=0.5), find_devices=lambda: [cam.dev])
    depth = np.full((CAMERA.height_px, CAMERA.width_px), 2500, np.uint16)
    try:
        assert src.wait_connected(3.0)
        cam.push(depth, 1000.0)
        assert wait_frame(src, lambda f: f.seq == 0).seq == 0
        cam.push(depth, math.nan)
        time.sleep(0.2)
        assert src.latest().seq == 0            # the NaN-stamped frame is not published
        for i, hw_ms in enumerate((1033.3, 1600.0, 1700.0), start=2):   # past the 0.5 s window of the first
            cam.push(depth, hw_ms)
            f = wait_frame(src, lambda f, i=i: f.seq == i)
            assert f.seq == i and math.isfinite(f.stamp_s) and f.stamp_s <= clock.now(), (i, f.stamp_s)
            assert f.arrival_s >= f.stamp_s
        assert src.stats.stamp_rejects == 1 and "not finite" in src.stats.last_error
        assert src.latest().seq == 4
    finally:
        src.close()


# --- degenerate frames -----------------------------------------------------------------------------------


CAM = CameraConfig(width_px=64, height_px=48, fx_px=32.0, fy_px=32.0, cx_px=32.0, cy_px=24.0)
EXPECTED = CameraIntrinsics.from_config(CAM)


@pytest.mark.parametrize("case,k,shape,needle", [
    ("0x0", CameraIntrinsics(0, 0, 32.0, 32.0, 0.0, 0.0), (0, 0), "non-positive size"),
    ("2x2", CameraIntrinsics(2, 2, 1.0, 1.0, 1.0, 1.0), (2, 2), "is not the configured [camera] 64x48"),
    ("nan_fx", CameraIntrinsics(64, 48, math.nan, 32.0, 32.0, 24.0), (48, 64), "not all finite"),
    ("inf_cy", CameraIntrinsics(64, 48, 32.0, 32.0, 32.0, math.inf), (48, 64), "not all finite"),
    ("other_lens", CameraIntrinsics(64, 48, 40.0, 40.0, 32.0, 24.0), (48, 64), "fx 40"),
    ("other_mode", CameraIntrinsics(128, 96, 64.0, 64.0, 64.0, 48.0), (96, 128), "128x96"),
    ("3d", K, (48, 64, 1), "not 2-D"),
])
def test_degenerate_frames_are_unusable_and_say_why(case, k, shape, needle):
    """Failed before: a 0x0 frame gave a 0/0 valid fraction, NaN intrinsics and a 2x2 frame passed."""
    f = DepthFrame(np.full(shape, 3000, np.uint16), 1.0, 7, k)
    for frac in (0.0, 0.001):
        problem = depth_frame_problem(f, 0.2, 10.0, frac, EXPECTED)
        assert problem is not None and needle in problem and problem.startswith("frame 7: "), (case, problem)


def test_the_configured_camera_passes_within_tolerance_and_decimated_by_its_factor():
    ok = DepthFrame(np.full((48, 64), 3000, np.uint16), 1.0, 1, CameraIntrinsics(64, 48, 31.2, 32.5, 31.0, 24.5))
    assert depth_frame_problem(ok, 0.2, 10.0, 0.001, EXPECTED) is None
    half = DepthFrame(np.full((24, 32), 3000, np.uint16), 1.0, 1, CameraIntrinsics(32, 24, 16.0, 16.0, 16.0, 12.0))
    assert depth_frame_problem(half, 0.2, 10.0, 0.001, EXPECTED, (1, 2)) is None
    assert depth_frame_problem(half, 0.2, 10.0, 0.001, EXPECTED, (2,)) is None
    assert "decimated by 2" in depth_frame_problem(ok, 0.2, 10.0, 0.001, EXPECTED, (2,))
    assert depth_frame_problem(half, 0.2, 10.0, 0.001, EXPECTED) is not None
