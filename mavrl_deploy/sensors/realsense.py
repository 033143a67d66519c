"""`DepthSource` for an Intel RealSense (D435i) on pyrealsense2: newest z16 frame, filtered, stamped on the flight clock.

Mode: 848x480 z16 at 30 fps by default (CameraConfig). 848x480 is the D43x depth resolution with the best
depth accuracy (Intel's D400 tuning guide recommends it), its ~87 deg horizontal field covers the network's
70 deg crop, and 30 fps gives three frames per 0.1 s policy step, the rate the sim camera renders at. Any
width/height/fps the sensor lists can be configured; an unsupported one is an error listing what it has.

Pipeline per frame (a worker thread, so `latest()` never blocks):
  sensor -> rs.frame_queue(1) (newest frame only: a slow consumer drops old frames, never lags) ->
  the post-processing chain in librealsense's recommended order (`build_filter_chain`) ->
  z16 millimetres (depth_scale read from the device) -> DepthFrame(depth_mm, stamp_s, seq, intrinsics).
Intrinsics come from the stream profile of the processed frame (decimation changes them).

Time: the camera stamps frames on its own hardware clock (ms); `HardwareClockMap` maps them to the flight
clock by the minimum of (arrival on the flight clock - hardware stamp) over a window, i.e. the offset of the
least-delayed frame, minus the configured fixed latency. The map is reset when the camera reconnects. A
hardware stamp that is not finite never enters the map (one NaN would hold its minimum for good), and the
mapped stamp goes through sensors/stamps.py (finite, increasing, clamped to the arrival): a refused frame is
counted (`stats.stamp_rejects`) and not published.

USB drop: when no frame arrives for `frame_timeout_s`, or the SDK raises, the sensor is closed and the device
is re-found by serial every `reconnect_period_s` (a fresh rs.context each time, as librealsense needs to see
a re-enumerated device) without restarting the daemon. Meanwhile `latest()` keeps returning the last frame,
whose stamp stops advancing, so the supervisor sees stale depth (the DepthSource contract, sensors/__init__.py).
`seq` keeps increasing across reconnects (the device's frame counter restarts).
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from mavrl_deploy.clock import Clock
from mavrl_deploy.config import CameraConfig, RealsenseConfig
from mavrl_deploy.records import CameraIntrinsics, DepthFrame
from mavrl_deploy.sensors.stamps import StampCheck

# librealsense's recommended post-processing order (rs-post-processing example, "Depth Post-Processing for
# Intel RealSense D400 Depth Cameras" white paper).
FILTER_ORDER = ("decimation", "depth_to_disparity", "spatial", "temporal", "disparity_to_depth", "hole_filling")


class RealsenseError(RuntimeError):
    """The camera could not be found, lacks the configured mode, or an SDK call failed (names the call)."""


def _rs():
    try:
        import pyrealsense2 as rs
    except ImportError as exc:  # missing wheel, or its libusb-1.0 dependency
        raise RealsenseError(f"pyrealsense2 cannot be imported ({exc}); install the [realsense] extra "
                             "(and libusb-1.0-0), or build librealsense with its Python bindings") from exc
    return rs


def build_filter_chain(cfg: RealsenseConfig) -> list[tuple[str, object]]:
    """The enabled librealsense filters as (name, filter), in FILTER_ORDER, with their options from config.

    Disparity transforms wrap spatial/temporal only when one of them is on and `disparity_domain` is set.
    """
    rs = _rs()
    chain: list[tuple[str, object]] = []
    if cfg.decimation:
        f = rs.decimation_filter()
        f.set_option(rs.option.filter_magnitude, float(cfg.decimation_magnitude))
        chain.append(("decimation", f))
    in_disparity = cfg.disparity_domain and (cfg.spatial or cfg.temporal)
    if in_disparity:
        chain.append(("depth_to_disparity", rs.disparity_transform(True)))
    if cfg.spatial:
        f = rs.spatial_filter()
        f.set_option(rs.option.filter_magnitude, float(cfg.spatial_magnitude))
        f.set_option(rs.option.filter_smooth_alpha, float(cfg.spatial_smooth_alpha))
        f.set_option(rs.option.filter_smooth_delta, float(cfg.spatial_smooth_delta))
        f.set_option(rs.option.holes_fill, float(cfg.spatial_holes_fill))
        chain.append(("spatial", f))
    if cfg.temporal:
        f = rs.temporal_filter()
        f.set_option(rs.option.filter_smooth_alpha, float(cfg.temporal_smooth_alpha))
        f.set_option(rs.option.filter_smooth_delta, float(cfg.temporal_smooth_delta))
        f.set_option(rs.option.holes_fill, float(cfg.temporal_persistence))
        chain.append(("temporal", f))
    if in_disparity:
        chain.append(("disparity_to_depth", rs.disparity_transform(False)))
    if cfg.hole_filling:
        f = rs.hole_filling_filter()
        f.set_option(rs.option.holes_fill, float(cfg.hole_filling_mode))
        chain.append(("hole_filling", f))
    return chain


def apply_filter_chain(frame, chain: Sequence[tuple[str, object]]):
    """Run an rs.frame through the chain in list order; returns the processed rs.depth_frame."""
    for _, f in chain:
        frame = f.process(frame)
    return frame.as_depth_frame()


class HardwareClockMap:
    """Hardware stamp (s) -> flight clock (s): offset = min(arrival - hardware) over `window_s`, minus `latency_s`.

    The least-delayed frame in the window bounds the offset best (transport delay is never negative); a window
    keeps the estimate following clock drift. A hardware stamp that goes backwards (device reset) resets it.
    """

    def __init__(self, window_s: float = 5.0, latency_s: float = 0.0) -> None:
        self.window_s = float(window_s)
        self.latency_s = float(latency_s)
        self._samples: collections.deque[tuple[float, float]] = collections.deque()  # (hardware_s, offset_s)
        self._last_hw = -math.inf

    def reset(self) -> None:
        self._samples.clear()
        self._last_hw = -math.inf

    def map(self, hardware_s: float, arrival_s: float) -> float:
        """The flight-clock stamp of a frame; ValueError for a stamp or arrival that is not finite."""
        if not (math.isfinite(hardware_s) and math.isfinite(arrival_s)):
            raise ValueError(f"hardware stamp {hardware_s} s / arrival {arrival_s} s is not finite")
        if hardware_s < self._last_hw:
            self.reset()
        self._last_hw = hardware_s
        self._samples.append((hardware_s, arrival_s - hardware_s))
        while self._samples and self._samples[0][0] < hardware_s - self.window_s:
            self._samples.popleft()
        offset = min(o for _, o in self._samples)
        return hardware_s + offset - self.latency_s


@dataclass(frozen=True)
class DeviceCalibration:
    """What the device says about its depth stream (for `mavrl calibrate camera`)."""

    serial: str
    name: str
    firmware: str
    intrinsics: CameraIntrinsics
    depth_scale_m: float
    fps_hz: int


def list_devices() -> list:
    """Every RealSense device on a fresh rs.context (a fresh one sees re-enumerated devices)."""
    rs = _rs()
    return list(rs.context().query_devices())


def _info(dev, what) -> str:
    return dev.get_info(what) if dev.supports(what) else ""


def find_device(serial: str, devices: Sequence) -> object | None:
    """The device with this serial (empty serial: the first one), or None."""
    rs = _rs()
    for dev in devices:
        if not serial or _info(dev, rs.camera_info.serial_number) == serial:
            return dev
    return None


def _depth_sensor(dev):
    for s in dev.query_sensors():
        if s.is_depth_sensor():
            return s
    raise RealsenseError(f"RealSense {_info(dev, _rs().camera_info.serial_number)!r}: no depth sensor")


def select_profile(sensor, width_px: int, height_px: int, fps_hz: int):
    """The z16 depth profile with this mode, or RealsenseError listing the modes the sensor has."""
    rs = _rs()
    modes = []
    for p in sensor.get_stream_profiles():
        if p.stream_type() != rs.stream.depth or p.format() != rs.format.z16:
            continue
        v = p.as_video_stream_profile()
        modes.append(f"{v.width()}x{v.height()}@{v.fps()}")
        if (v.width(), v.height(), v.fps()) == (width_px, height_px, fps_hz):
            return v
    raise RealsenseError(f"camera: depth mode {width_px}x{height_px}@{fps_hz} z16 is not supported by this sensor; "
                         f"it has {', '.join(sorted(set(modes))) or 'no z16 depth modes'} "
                         "(set camera.width_px / height_px / fps_hz)")


def _intrinsics(profile) -> CameraIntrinsics:
    k = profile.as_video_stream_profile().get_intrinsics()
    return CameraIntrinsics(int(k.width), int(k.height), float(k.fx), float(k.fy), float(k.ppx), float(k.ppy))


def read_device_calibration(dev, camera: CameraConfig) -> DeviceCalibration:
    """Intrinsics and depth scale of the configured depth mode, read from the device."""
    rs = _rs()
    sensor = _depth_sensor(dev)
    profile = select_profile(sensor, camera.width_px, camera.height_px, camera.fps_hz)
    return DeviceCalibration(_info(dev, rs.camera_info.serial_number), _info(dev, rs.camera_info.name),
                             _info(dev, rs.camera_info.firmware_version), _intrinsics(profile),
                             float(sensor.as_depth_sensor().get_depth_scale()), int(profile.fps()))


@dataclass
class RealsenseStats:
    frames: int = 0            # frames turned into DepthFrames
    connects: int = 0          # successful opens (1 + reconnects)
    drops: int = 0             # times the camera was lost
    errors: int = 0            # SDK errors caught in the worker
    stamp_rejects: int = 0     # frames refused for their stamp (sensors/stamps.py)
    last_error: str = ""


class RealsenseSource:
    """`DepthSource` over a RealSense depth sensor (see the module docstring for modes, filters, time, reconnect).

    `realsense` is the [realsense] table (filters, reconnect, clock map; default: all filters off).
    `find_devices()` returns the devices to pick from by `camera.serial` (default: `list_devices`, a fresh
    context each call); tests pass rs.software_device or playback devices. The worker thread starts at once.
    """

    def __init__(self, camera: CameraConfig, clock: Clock, realsense: RealsenseConfig | None = None,
                 find_devices: Callable[[], Sequence] | None = None) -> None:
        self._rs = _rs()
        self.camera = camera
        cfg = self.cfg = realsense if realsense is not None else RealsenseConfig()
        self.clock = clock
        self._find_devices = find_devices or list_devices
        self.chain = build_filter_chain(cfg)
        self.stats = RealsenseStats()
        self._clock_map = HardwareClockMap(cfg.clock_window_s, cfg.latency_s)
        self._stamps = StampCheck()
        self._latest: DepthFrame | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._sensor = None
        self._queue = None
        self.depth_scale_m = math.nan
        self.intrinsics: CameraIntrinsics | None = None
        self.serial = ""
        self._seq_base = 0
        self._next_seq = 0
        self._thread = threading.Thread(target=self._run, name="realsense", daemon=True)
        self._thread.start()

    # --- DepthSource -----------------------------------------------------------------------------

    def latest(self) -> DepthFrame | None:
        with self._lock:
            return self._latest

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._teardown()

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def wait_connected(self, timeout_s: float) -> bool:
        return self._connected.wait(timeout_s)

    # --- worker ----------------------------------------------------------------------------------

    def _open(self) -> bool:
        rs = self._rs
        dev = find_device(self.camera.serial, self._find_devices())
        if dev is None:
            return False
        sensor = _depth_sensor(dev)
        profile = select_profile(sensor, self.camera.width_px, self.camera.height_px, self.camera.fps_hz)
        # We map hardware stamps ourselves; the SDK's global time would hide the hardware clock.
        if sensor.supports(rs.option.global_time_enabled):
            sensor.set_option(rs.option.global_time_enabled, 0.0)
        if sensor.supports(rs.option.emitter_enabled):
            sensor.set_option(rs.option.emitter_enabled, 1.0 if self.cfg.emitter_enabled else 0.0)
        self.depth_scale_m = float(sensor.as_depth_sensor().get_depth_scale())
        self.serial = _info(dev, rs.camera_info.serial_number)
        queue = rs.frame_queue(1, keep_frames=True)
        sensor.open(profile)
        try:
            sensor.start(queue)
        except Exception:
            sensor.close()
            raise
        self._sensor, self._queue = sensor, queue
        self.intrinsics = _intrinsics(profile)
        self._clock_map.reset()
        self._seq_base = self._next_seq
        self.stats.connects += 1
        self._connected.set()
        return True

    def _teardown(self) -> None:
        sensor, self._sensor, self._queue = self._sensor, None, None
        self._connected.clear()
        if sensor is None:
            return
        for call in (sensor.stop, sensor.close):
            try:
                call()
            except Exception as exc:  # an unplugged device fails these; it is gone either way
                self.stats.last_error = f"{call.__name__}(): {exc}"

    def _run(self) -> None:
        last_frame_t = 0.0
        while not self._stop.is_set():
            if self._sensor is None:
                try:
                    opened = self._open()
                except Exception as exc:
                    self._note_error("open", exc)
                    self._teardown()
                    opened = False
                if not opened:
                    self._stop.wait(self.cfg.reconnect_period_s)
                    continue
                last_frame_t = time.monotonic()
            ok, frame = self._queue.try_wait_for_frame(50)
            # The USB-drop timeout is wall time (the camera is real even when the flight clock is not);
            # stamps use the flight clock.
            if not ok:
                if time.monotonic() - last_frame_t > self.cfg.frame_timeout_s:
                    self.stats.drops += 1
                    self._teardown()
                continue
            last_frame_t = time.monotonic()
            try:
                self._publish(frame, self.clock.now())
            except Exception as exc:
                self._note_error("process", exc)

    def _note_error(self, where: str, exc: Exception) -> None:
        self.stats.errors += 1
        self.stats.last_error = f"{where}: {exc}"

    def _refuse(self, seq: int, why: str) -> None:
        self.stats.stamp_rejects += 1
        self.stats.last_error = f"frame {seq} refused: {why}"

    def _publish(self, frame, arrival_s: float) -> None:
        depth = apply_filter_chain(frame, self.chain)
        raw = np.asanyarray(depth.get_data())
        scale = float(depth.get_units()) or self.depth_scale_m
        if abs(scale - 0.001) < 1e-9:
            depth_mm = raw.astype(np.uint16, copy=True)
        else:  # a non-default depth_units: convert so DepthFrame stays millimetres
            depth_mm = np.clip(np.rint(raw.astype(np.float64) * (scale * 1000.0)), 0, 65535).astype(np.uint16)
        # The device counter restarts with the device: offset it past the last seq of the previous connection.
        seq = max(self._seq_base + int(frame.get_frame_number()), self._next_seq)
        self._next_seq = seq + 1
        try:
            stamp = self._clock_map.map(float(frame.get_timestamp()) * 1e-3, arrival_s)
        except ValueError as exc:
            self._refuse(seq, str(exc))
            return
        verdict = self._stamps.check(stamp, arrival_s)
        if not verdict.accepted:
            self._refuse(seq, verdict.problem)
            return
        intr = _intrinsics(depth.get_profile()) if self.chain else self.intrinsics
        out = DepthFrame(depth_mm, verdict.stamp_s, seq, intr, arrival_s)
        with self._lock:
            self._latest = out
        self.stats.frames += 1


# The name mavrl_deploy/commands/fly_cmd.py imports.
RealSenseDepthSource = RealsenseSource
