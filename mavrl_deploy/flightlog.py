"""MCAP flight logs that Foxglove opens (JSON-schema channels), written off the flight loop; a reader that recovers damaged logs.

Writer (`FlightLogWriter`): the flight loop calls `log_*()`; each call stamps the record with the
flight clock and queues it (a few microseconds, never blocks, never raises). A writer thread turns
records into JSON and MCAP messages, closes a chunk and flushes the file every `flush_period_s`
(and whenever a chunk passes `chunk_size_kb`), so a SIGKILLed process loses at most the last
flush period: the MCAP non-seeking reader still reads every chunk before that.
An I/O error (disk full) stops logging with `failure` set; the flight goes on. Queue overflow
drops records and counts them (`stats().dropped`).

Topics (Foxglove schemas where one exists, ours otherwise):

| topic                | schema                   | what                                                   |
|----------------------|--------------------------|--------------------------------------------------------|
| /depth               | foxglove.RawImage 16UC1  | sensor depth, z16 mm (+ seq, stamp_s), depth_rate_hz   |
| /depth/calibration   | foxglove.CameraCalibration | intrinsics, logged when they change                  |
| /depth/input         | foxglove.RawImage mono8  | the network input (256x256 u8)                         |
| /reconstruction      | foxglove.RawImage mono8  | decoder reconstructions tiled side by side, recon_rate_hz |
| /pose                | foxglove.PoseInFrame     | estimator pose, frame "enu"                            |
| /pose/telemetry      | foxglove.PoseInFrame     | autopilot pose, frame "enu"                            |
| /telemetry           | mavrl.Telemetry          | every field of mavlink.telemetry.Telemetry             |
| /state               | mavrl.State              | estimator.StateEstimate                                |
| /x_t                 | mavrl.Observation        | the policy's 7-number state (paper Eq. 4)              |
| /action              | mavrl.PolicyAction       | heading-frame acceleration + yaw rate (+ raw tanh)     |
| /mpc                 | mavrl.MpcOutput          | rates, thrust, solve time, fallback                    |
| /setpoint            | mavrl.Setpoint           | what was sent: kind rates / attitude (MPC), position   |
| /supervisor/event    | mavrl.SupervisorEvent    | every transition with its reason                       |
| /log                 | foxglove.Log             | the same events as text, for Foxglove's log panel      |
| /loop_timing         | mavrl.LoopTiming         | tick time, overruns                                    |
| /mavlink/stats       | mavrl.LinkStats          | link counters (bad bytes, foreign ids, ...)            |

Timestamps: MCAP log_time = the flight clock when the record was logged (nanoseconds); publish_time
= the record's own stamp (exposure, measurement). File order is log-time order.
"""

from __future__ import annotations

import base64
import datetime
import json
import math
import mmap
import os
import queue
import struct
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np

from mavrl_deploy import __version__
from mavrl_deploy.clock import Clock
from mavrl_deploy.config import LoggingConfig
from mavrl_deploy.records import CameraIntrinsics, DepthFrame
from mavrl_deploy.thread_priority import background_this_thread

MCAP_MAGIC = b"\x89MCAP0\r\n"
# Supervisor event codes of a normal mission (everything else is a failsafe or a fault: WARNING).
NOMINAL_EVENT_CODES = frozenset({"preflight_ok", "armed", "takeoff_done", "goal_reached", "stopped", "hover_done",
                                 "landed", "recovered"})
# foxglove.Log levels.
LOG_INFO, LOG_WARNING, LOG_ERROR = 2, 3, 4
# /setpoint kinds that carry the MPC's command (rates + thrust; "attitude" also the attitude target it went out as)
MPC_SETPOINT_KINDS = ("rates", "attitude")
# The reader refuses chunks that claim more than this (our writer's chunks are <= 64 MiB).
MAX_CHUNK_BYTES = 1 << 30
# Give the writer thread this long to drain and finish the file on close().
CLOSE_TIMEOUT_S = 10.0
# Queue budget of a deferred reconstruction (three 256x256 mono8 images, base64).
RECON_QUEUE_BYTES = 3 * 256 * 256 * 2
# Slack a chunk flush (zstd of up to chunk_size_kb, a file write) waits for before the loop's next tick.
FLUSH_SLACK_S = 0.004
# Image bytes base64-encoded per call on the writer thread (a multiple of 3, so the slices concatenate).
B64_SLICE_BYTES = 3 * 16384


class FlightLogError(RuntimeError):
    """A flight log cannot be created, opened or read; the message names the file and the byte offset."""


# --- JSON schemas ---------------------------------------------------------------------------------

_NUM = {"type": ["number", "null"]}           # NaN and inf are written as null (JSON has no NaN)
_INT = {"type": "integer"}
_STR = {"type": "string"}
_BOOL = {"type": "boolean"}
_TIME = {"type": "object", "title": "time", "properties": {"sec": {"type": "integer", "minimum": 0},
                                                            "nsec": {"type": "integer", "minimum": 0,
                                                                     "maximum": 999999999}}}


def _vec(n: int) -> dict:
    return {"type": "array", "items": _NUM, "minItems": n, "maxItems": n}


def _obj(title: str, description: str, props: dict[str, dict], extra: bool = False) -> dict:
    schema = {"title": title, "description": description, "type": "object", "properties": props}
    if extra:
        schema["additionalProperties"] = _NUM
    return schema


_XYZ = {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM}}
SCHEMAS: dict[str, dict] = {
    "foxglove.RawImage": _obj("foxglove.RawImage", "A raw image", {
        "timestamp": _TIME, "frame_id": _STR, "width": _INT, "height": _INT, "encoding": _STR, "step": _INT,
        "data": {"type": "string", "contentEncoding": "base64"}, "seq": _INT, "stamp_s": _NUM}),
    "foxglove.CameraCalibration": _obj("foxglove.CameraCalibration", "Camera calibration parameters", {
        "timestamp": _TIME, "frame_id": _STR, "width": _INT, "height": _INT, "distortion_model": _STR,
        "D": {"type": "array", "items": _NUM}, "K": _vec(9), "R": _vec(9), "P": _vec(12)}),
    "foxglove.PoseInFrame": _obj("foxglove.PoseInFrame", "A timestamped pose in a reference frame", {
        "timestamp": _TIME, "frame_id": _STR,
        "pose": {"type": "object", "properties": {
            "position": _XYZ, "orientation": {"type": "object", "properties": {"x": _NUM, "y": _NUM, "z": _NUM,
                                                                             "w": _NUM}}}}}),
    "foxglove.Log": _obj("foxglove.Log", "A log message", {
        "timestamp": _TIME, "level": _INT, "message": _STR, "name": _STR, "file": _STR, "line": _INT}),
    "mavrl.Telemetry": _obj("mavrl.Telemetry", "Telemetry: autopilot state, ENU/FLU, flight clock", {
        "t_s": _NUM, "recv_t_s": _NUM, "stamp_boot_s": _NUM, "pos_t_s": _NUM, "att_t_s": _NUM,
        "pos_enu_m": _vec(3), "vel_enu_m_s": _vec(3), "q_enu_flu": _vec(4), "rates_flu_rad_s": _vec(3),
        "yaw_enu_rad": _NUM, "armed": _BOOL, "mode": _STR, "custom_mode": _INT, "landed_state": _STR,
        "system_status": _INT, "battery_v": _NUM, "battery_pct": _NUM, "home_valid": _BOOL,
        "home_enu_m": _vec(3), "autopilot": _STR, "reset_counter": _INT}),
    "mavrl.State": _obj("mavrl.State", "estimator.StateEstimate at t_s (flight clock), ENU/FLU", {
        "t_s": _NUM, "pos_enu_m": _vec(3), "vel_enu_m_s": _vec(3), "accel_enu_m_s2": _vec(3), "q_enu_flu": _vec(4),
        "rates_flu_rad_s": _vec(3), "yaw_enu_rad": _NUM, "pos_std_m": _vec(3), "vel_std_m_s": _vec(3),
        "pos_age_s": _NUM, "att_age_s": _NUM, "clamped": _BOOL}),
    "mavrl.Observation": _obj("mavrl.Observation", "x_t (paper Eq. 4): ln(d_hor+1), v_hor, beta', d_z, v_z, chi', psi", {
        "t_s": _NUM, "x_t": {"type": "array", "items": _NUM}}),
    "mavrl.PolicyAction": _obj("mavrl.PolicyAction", "heading-frame acceleration (forward, left, up) and yaw rate", {
        "t_s": _NUM, "accel_heading_m_s2": _vec(3), "yaw_rate_rad_s": _NUM,
        "raw": {"type": ["array", "null"], "items": _NUM}}),
    "mavrl.MpcOutput": _obj("mavrl.MpcOutput", "MPC solution: FRD body rates and normalised thrust", {
        "t_s": _NUM, "rates_frd_rad_s": _vec(3), "thrust_norm": _NUM, "solve_ms": _NUM, "ok": _BOOL,
        "fallback": _BOOL, "status": _STR}, extra=True),
    "mavrl.Setpoint": _obj("mavrl.Setpoint", "a setpoint sent to the autopilot", {
        "t_s": _NUM, "kind": _STR, "sent": _BOOL, "rates_frd_rad_s": _vec(3), "thrust_norm": _NUM,
        "thrust_field": _NUM, "pos_enu_m": _vec(3), "vel_enu_m_s": _vec(3), "yaw_enu_rad": _NUM,
        "q_enu_flu": _vec(4)}),
    "mavrl.SupervisorEvent": _obj("mavrl.SupervisorEvent", "a supervisor transition or note with its reason", {
        "t_s": _NUM, "from_phase": _STR, "to_phase": _STR, "code": _STR, "reason": _STR}),
    "mavrl.LoopTiming": _obj("mavrl.LoopTiming", "control-loop timing (ms)", {
        "t_s": _NUM, "tick_ms": _NUM, "overrun_ms": _NUM, "overruns": _INT}, extra=True),
    "mavrl.LinkStats": {"title": "mavrl.LinkStats", "description": "LinkStats counters of the MAVLink link",
                        "type": "object"},
}
TOPICS: dict[str, str] = {
    "/depth": "foxglove.RawImage", "/depth/calibration": "foxglove.CameraCalibration",
    "/depth/input": "foxglove.RawImage", "/reconstruction": "foxglove.RawImage",
    "/pose": "foxglove.PoseInFrame", "/pose/telemetry": "foxglove.PoseInFrame", "/telemetry": "mavrl.Telemetry",
    "/state": "mavrl.State", "/x_t": "mavrl.Observation", "/action": "mavrl.PolicyAction", "/mpc": "mavrl.MpcOutput",
    "/setpoint": "mavrl.Setpoint", "/supervisor/event": "mavrl.SupervisorEvent", "/log": "foxglove.Log",
    "/loop_timing": "mavrl.LoopTiming", "/mavlink/stats": "mavrl.LinkStats",
}
DEPTH_FRAME_ID = "camera_depth_optical"


# --- encoding helpers -----------------------------------------------------------------------------


def _f(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def _v(a) -> list:
    return [_f(x) for x in np.asarray(a, dtype=float).ravel()]


def _stamp(t_s: float) -> dict:
    t = max(float(t_s), 0.0) if math.isfinite(t_s) else 0.0
    sec = int(t)
    return {"sec": sec, "nsec": min(int(round((t - sec) * 1e9)), 999_999_999)}


def _ns(t_s: float) -> int:
    return int(round(max(t_s, 0.0) * 1e9)) if math.isfinite(t_s) else 0


def _name(value) -> str:
    return str(getattr(value, "name", value))


def _b64_sliced(data: bytes) -> bytes:
    """base64 of data, B64_SLICE_BYTES at a time: binascii holds the GIL for a whole call (~2 ms for a 848x480
    z16 frame on this machine), so slicing lets the flight loop's thread take it back between slices."""
    if len(data) <= B64_SLICE_BYTES:
        return base64.b64encode(data)
    view = memoryview(data)
    return b"".join([base64.b64encode(view[i:i + B64_SLICE_BYTES]) for i in range(0, len(data), B64_SLICE_BYTES)])


def _raw_image(stamp_s: float, img: np.ndarray, encoding: str, seq: int = 0) -> bytes:
    """A foxglove.RawImage message as JSON bytes, assembled by hand around the base64 data: json.dumps would scan
    the megabyte string for characters to escape while holding the GIL (~13 ms a D435i frame), and the base64
    alphabet has none."""
    img = np.ascontiguousarray(img)
    if img.dtype.kind == "f":   # a faulty float stream is logged as what it was, NaN/Inf as 0 = no data
        img = np.nan_to_num(img, nan=0.0, posinf=0.0, neginf=0.0)
    h, w = img.shape[:2]
    data = img.astype("<u2", copy=False).tobytes() if encoding == "16UC1" else img.astype(np.uint8, copy=False).tobytes()
    head = {"timestamp": _stamp(stamp_s), "frame_id": DEPTH_FRAME_ID, "width": int(w), "height": int(h),
            "encoding": encoding, "step": int(len(data) // h), "seq": int(seq), "stamp_s": _f(stamp_s)}
    text = json.dumps(head, separators=(",", ":"), allow_nan=False).encode()
    return b"".join([text[:-1], b',"data":"', _b64_sliced(data), b'"}'])


def _tiled(images_u8) -> np.ndarray:
    imgs = np.asarray(images_u8)
    return imgs if imgs.ndim == 2 else np.concatenate(list(imgs), axis=1)


def _pose(stamp_s: float, pos, q_wxyz) -> dict:
    p, q = np.asarray(pos, dtype=float), np.asarray(q_wxyz, dtype=float)
    return {"timestamp": _stamp(stamp_s), "frame_id": "enu",
            "pose": {"position": {"x": _f(p[0]), "y": _f(p[1]), "z": _f(p[2])},
                     "orientation": {"x": _f(q[1]), "y": _f(q[2]), "z": _f(q[3]), "w": _f(q[0])}}}


def _telemetry(tm) -> dict:
    return {"t_s": _f(tm.t_s), "recv_t_s": _f(tm.recv_t_s), "stamp_boot_s": _f(tm.stamp_boot_s),
            "pos_t_s": _f(tm.pos_t_s), "att_t_s": _f(tm.att_t_s), "pos_enu_m": _v(tm.pos_enu_m),
            "vel_enu_m_s": _v(tm.vel_enu_m_s), "q_enu_flu": _v(tm.q_enu_flu), "rates_flu_rad_s": _v(tm.rates_flu_rad_s),
            "yaw_enu_rad": _f(tm.yaw_enu_rad), "armed": bool(tm.armed), "mode": str(tm.mode.name),
            "custom_mode": int(tm.mode.custom_mode), "landed_state": _name(tm.landed_state),
            "system_status": int(tm.system_status), "battery_v": _f(tm.battery_v), "battery_pct": _f(tm.battery_pct),
            "home_valid": bool(tm.home_valid), "home_enu_m": _v(tm.home_enu_m), "autopilot": str(tm.autopilot),
            "reset_counter": int(tm.reset_counter)}


def _state(s) -> dict:
    return {"t_s": _f(s.t_s), "pos_enu_m": _v(s.pos_enu_m), "vel_enu_m_s": _v(s.vel_enu_m_s),
            "accel_enu_m_s2": _v(s.accel_enu_m_s2), "q_enu_flu": _v(s.q_enu_flu), "rates_flu_rad_s": _v(s.rates_flu_rad_s),
            "yaw_enu_rad": _f(s.yaw_enu_rad), "pos_std_m": _v(s.pos_std_m), "vel_std_m_s": _v(s.vel_std_m_s),
            "pos_age_s": _f(s.pos_age_s), "att_age_s": _f(s.att_age_s), "clamped": bool(s.clamped)}


def _calibration(stamp_s: float, k: CameraIntrinsics) -> dict:
    kk = [k.fx_px, 0.0, k.cx_px, 0.0, k.fy_px, k.cy_px, 0.0, 0.0, 1.0]
    return {"timestamp": _stamp(stamp_s), "frame_id": DEPTH_FRAME_ID, "width": int(k.width_px), "height": int(k.height_px),
            "distortion_model": "plumb_bob", "D": [0.0] * 5, "K": kk, "R": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
            "P": [k.fx_px, 0.0, k.cx_px, 0.0, 0.0, k.fy_px, k.cy_px, 0.0, 0.0, 0.0, 1.0, 0.0]}


def _jsonable(value: Any) -> Any:
    if isinstance(value, (bool, int, str)) or value is None:
        return value
    if isinstance(value, float):
        return _f(value)
    if isinstance(value, np.ndarray):
        return _v(value) if value.dtype.kind == "f" else value.tolist()
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [_jsonable(v) for v in value]
    return str(value)


# --- the writer -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class LogStats:
    """What the writer did with what it was given; lost = queued but never written (after a failure)."""

    queued: int
    written: int
    dropped: int          # refused: the queue was over queue_limit_mb, or the log is closed
    lost: int             # accepted, then not written because logging had stopped
    encode_errors: int
    bytes_written: int
    flushes: int
    failure: str | None


_STOP = object()


def _never_raises(method):
    """A logging call must never raise into the flight loop: a bad record is refused and counted."""
    def wrapper(self, *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except Exception:
            self._counts["dropped"] += 1
            return False
    wrapper.__name__, wrapper.__doc__ = method.__name__, method.__doc__
    return wrapper


class FlightLogWriter:
    """An MCAP flight log; see the module docstring. Thread-safe `log_*()`; `close()` in a finally."""

    def __init__(self, path: str | Path, clock: Clock, cfg: LoggingConfig | None = None,
                 metadata: dict[str, str] | None = None, threaded: bool = True) -> None:
        """Create the file and register every topic. Raises FlightLogError if the file cannot be
        created (before the flight); after that nothing raises."""
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.cfg = cfg or LoggingConfig()
        self._clock = clock
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "wb")  # noqa: SIM115 - closed by the writer thread
        except OSError as exc:
            raise FlightLogError(f"{self.path}: cannot create the flight log: {exc.strerror or exc}") from exc
        compression = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        self._failure: str | None = None
        self._lock = threading.Lock()
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._queued_bytes = 0
        self._limit_bytes = int(self.cfg.queue_limit_mb * 1e6)
        self._counts = {"queued": 0, "written": 0, "dropped": 0, "lost": 0, "encode_errors": 0, "flushes": 0}
        self._closed = False
        self._channels: dict[str, int] = {}
        self._last_depth_stamp = -math.inf
        self._last_recon_stamp = -math.inf
        self._last_intrinsics: CameraIntrinsics | None = None
        self._mcap = Writer(self._file, chunk_size=self.cfg.chunk_size_kb * 1024,
                            compression=compression[self.cfg.compression])
        try:
            self._mcap.start(profile="", library=f"mavrl {__version__}")
            meta = {"mavrl_version": __version__, "clock": "flight clock: monotonic seconds (log_time ns)",
                    "wall_time_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
            meta.update({str(k): str(v) for k, v in (metadata or {}).items()})
            self._mcap.add_metadata("mavrl", meta)
            schema_ids = {name: self._mcap.register_schema(name, "jsonschema", json.dumps(s).encode())
                          for name, s in SCHEMAS.items()}
            self._schema_ids = schema_ids
            for topic, schema in TOPICS.items():
                self._channels[topic] = self._mcap.register_channel(topic, "json", schema_ids[schema])
        except OSError as exc:      # the header is buffered; a full disk shows at the first flush instead
            self._fail(f"{self.path}: {exc.strerror or exc}; logging stopped")
        self._next_flush = time.monotonic() + self.cfg.flush_period_s
        self._gate = None
        self._thread: threading.Thread | None = None
        if threaded:
            self._thread = threading.Thread(target=self._run, name="flightlog", daemon=True)
            self._thread.start()

    def yield_to(self, gate) -> None:
        """Write only while `gate` (a tick_gate.TickGate: the flight loop's) is open, i.e. between ticks."""
        self._gate = gate

    # -- public: state -----------------------------------------------------------------------------

    @property
    def failure(self) -> str | None:
        """Why logging stopped (disk full, I/O error), or None while it works."""
        return self._failure

    def stats(self) -> LogStats:
        c = self._counts
        size = 0
        try:
            size = self.path.stat().st_size
        except OSError:
            pass
        return LogStats(c["queued"], c["written"], c["dropped"], c["lost"], c["encode_errors"], size, c["flushes"],
                        self._failure)

    # -- public: logging (cheap, never raise) ----------------------------------------------------------

    @_never_raises
    def register_topic(self, topic: str, schema_name: str, schema: dict | None = None) -> None:
        """Add a topic (with a new JSON schema, or an existing schema name) before logging to it."""
        def do() -> None:
            if schema_name not in self._schema_ids:
                self._schema_ids[schema_name] = self._mcap.register_schema(
                    schema_name, "jsonschema", json.dumps(schema or {"title": schema_name, "type": "object"}).encode())
            self._channels[topic] = self._mcap.register_channel(topic, "json", self._schema_ids[schema_name])
        self._put(None, math.nan, lambda _: do(), None, 0)

    @_never_raises
    def write(self, topic: str, payload: dict | Callable[[], dict], stamp_s: float = math.nan) -> bool:
        """Log a JSON object (or a callable that makes one, run on the writer thread) on `topic`."""
        if callable(payload):
            return self._put(topic, stamp_s, lambda p: _jsonable(p()), payload, 256)
        return self._put(topic, stamp_s, _jsonable, payload, 256)

    @_never_raises
    def log_depth(self, frame: DepthFrame) -> bool:
        """A sensor depth frame (z16 mm) at most depth_rate_hz; its intrinsics when they change."""
        rate = self.cfg.depth_rate_hz
        if rate <= 0 or frame.stamp_s - self._last_depth_stamp < 1.0 / rate - 1e-3:
            return False
        self._last_depth_stamp = frame.stamp_s
        if frame.intrinsics != self._last_intrinsics:
            self._last_intrinsics = frame.intrinsics
            self._put("/depth/calibration", frame.stamp_s, lambda f: _calibration(f.stamp_s, f.intrinsics), frame, 512)
        return self._put("/depth", frame.stamp_s, lambda f: _raw_image(f.stamp_s, f.depth_mm, "16UC1", f.seq), frame,
                         int(frame.depth_mm.nbytes * 1.4))

    @_never_raises
    def log_network_input(self, stamp_s: float, image_u8: np.ndarray) -> bool:
        """The preprocessed network input (mono8)."""
        return self._put("/depth/input", stamp_s, lambda a: _raw_image(stamp_s, a, "mono8"), image_u8,
                         int(image_u8.nbytes * 1.4))

    @_never_raises
    def log_reconstruction(self, stamp_s: float, images_u8: np.ndarray | Callable[[], np.ndarray]) -> bool:
        """Decoder outputs (k, H, W) or (H, W), tiled left to right, at most recon_rate_hz.

        images_u8 may be a callable that returns them: it runs on the writer thread, and only when a
        reconstruction is due, so the decoder (~10 ms on this machine) costs the flight loop nothing."""
        rate = self.cfg.recon_rate_hz
        if rate <= 0 or stamp_s - self._last_recon_stamp < 1.0 / rate - 1e-3:
            return False
        self._last_recon_stamp = stamp_s
        if callable(images_u8):
            return self._put("/reconstruction", stamp_s, lambda f: _raw_image(stamp_s, _tiled(f()), "mono8"), images_u8,
                             RECON_QUEUE_BYTES)
        tiled = _tiled(images_u8)
        return self._put("/reconstruction", stamp_s, lambda a: _raw_image(stamp_s, a, "mono8"), tiled,
                         int(tiled.nbytes * 1.4))

    @_never_raises
    def log_telemetry(self, tm) -> bool:
        """A Telemetry snapshot (and its pose on /pose/telemetry)."""
        self._put("/pose/telemetry", tm.t_s, lambda x: _pose(x.t_s, x.pos_enu_m, x.q_enu_flu), tm, 200)
        return self._put("/telemetry", tm.t_s, _telemetry, tm, 600)

    @_never_raises
    def log_state(self, state) -> bool:
        """An estimator.StateEstimate (and its pose on /pose)."""
        self._put("/pose", state.t_s, lambda s: _pose(s.t_s, s.pos_enu_m, s.q_enu_flu), state, 200)
        return self._put("/state", state.t_s, _state, state, 500)

    @_never_raises
    def log_observation(self, stamp_s: float, x_t: np.ndarray) -> bool:
        return self._put("/x_t", stamp_s, lambda x: {"t_s": _f(stamp_s), "x_t": _v(x)}, np.array(x_t, dtype=float), 150)

    @_never_raises
    def log_action(self, stamp_s: float, action, raw: np.ndarray | None = None) -> bool:
        """A records.PolicyAction, and optionally the raw (pre-scaling) network output."""
        raw_copy = None if raw is None else np.array(raw, dtype=float)
        return self._put("/action", stamp_s, lambda a: {
            "t_s": _f(stamp_s), "accel_heading_m_s2": _v(a.accel_heading_m_s2), "yaw_rate_rad_s": _f(a.yaw_rate_rad_s),
            "raw": None if raw_copy is None else _v(raw_copy)}, action, 200)

    @_never_raises
    def log_mpc(self, stamp_s: float, rates_frd_rad_s, thrust_norm: float, solve_ms: float, ok: bool = True,
                fallback: bool = False, status: str = "", **extra: float) -> bool:
        payload = {"t_s": stamp_s, "rates_frd_rad_s": np.array(rates_frd_rad_s, dtype=float), "thrust_norm": thrust_norm,
                   "solve_ms": solve_ms, "ok": bool(ok), "fallback": bool(fallback), "status": str(status), **extra}
        return self._put("/mpc", stamp_s, _jsonable, payload, 300)

    @_never_raises
    def log_mpc_result(self, stamp_s: float, result) -> bool:
        """An mpc.MpcResult (command, solve_ms, used_fallback, reason)."""
        cmd = result.command
        return self.log_mpc(stamp_s, cmd.rates_frd_rad_s, cmd.thrust_norm, result.solve_ms, ok=result.reason == "ok",
                            fallback=result.used_fallback, status=result.reason)

    @_never_raises
    def log_setpoint(self, cmd, sent: bool = True, thrust_field: float | None = None, q_enu_flu=None) -> bool:
        """A records.RateThrustCommand as sent: kind "rates", or "attitude" with the attitude target q_enu_flu it
        went out as (thrust_field: what the wire carried, e.g. ArduPilot climb rate)."""
        def encode(c) -> dict:
            d = {"t_s": _f(c.stamp_s), "kind": "rates" if q_enu_flu is None else "attitude", "sent": bool(sent),
                 "rates_frd_rad_s": _v(c.rates_frd_rad_s), "thrust_norm": _f(c.thrust_norm),
                 "thrust_field": None if thrust_field is None else _f(thrust_field)}
            if q_enu_flu is not None:
                d["q_enu_flu"] = _v(q_enu_flu)
            return d

        return self._put("/setpoint", cmd.stamp_s, encode, cmd, 250)

    @_never_raises
    def log_position_setpoint(self, stamp_s: float, pos_enu_m=None, vel_enu_m_s=None, yaw_enu_rad: float | None = None,
                              sent: bool = True) -> bool:
        payload = {"t_s": stamp_s, "kind": "position", "sent": bool(sent),
                   "pos_enu_m": None if pos_enu_m is None else np.array(pos_enu_m, dtype=float),
                   "vel_enu_m_s": None if vel_enu_m_s is None else np.array(vel_enu_m_s, dtype=float),
                   "yaw_enu_rad": yaw_enu_rad}
        return self._put("/setpoint", stamp_s, _jsonable, payload, 250)

    @_never_raises
    def log_event(self, event) -> bool:
        """A safety.SupervisorEvent, on /supervisor/event and as text on /log."""
        level = LOG_INFO if event.code in NOMINAL_EVENT_CODES else LOG_WARNING
        self._put("/log", event.t_s, lambda e: {"timestamp": _stamp(e.t_s), "level": level, "message": str(e),
                                                 "name": "supervisor", "file": "", "line": 0}, event, 300)
        return self._put("/supervisor/event", event.t_s, lambda e: {
            "t_s": _f(e.t_s), "from_phase": _name(getattr(e.from_phase, "value", e.from_phase)),
            "to_phase": _name(getattr(e.to_phase, "value", e.to_phase)), "code": e.code, "reason": e.reason}, event, 300)

    @_never_raises
    def log_text(self, stamp_s: float, message: str, level: int = LOG_INFO, name: str = "mavrl") -> bool:
        return self._put("/log", stamp_s, lambda m: {"timestamp": _stamp(stamp_s), "level": int(level), "message": m,
                                                      "name": name, "file": "", "line": 0}, str(message), 200)

    @_never_raises
    def log_loop_timing(self, stamp_s: float, tick_ms: float, overrun_ms: float = 0.0, overruns: int = 0,
                        **extra_ms: float) -> bool:
        payload = {"t_s": stamp_s, "tick_ms": tick_ms, "overrun_ms": overrun_ms, "overruns": int(overruns), **extra_ms}
        return self._put("/loop_timing", stamp_s, _jsonable, payload, 200)

    @_never_raises
    def log_link_stats(self, stamp_s: float, stats: dict) -> bool:
        return self._put("/mavlink/stats", stamp_s, _jsonable, dict(stats), 400)

    # -- lifecycle ---------------------------------------------------------------------------------

    def close(self) -> LogStats:
        """Drain, finish the MCAP summary and close the file; idempotent, never raises."""
        with self._lock:
            if self._closed:
                return self.stats()
            self._closed = True
        if self._thread is not None:
            self._queue.put(_STOP)
            self._thread.join(timeout=CLOSE_TIMEOUT_S)
            if self._thread.is_alive():
                self._fail(f"{self.path}: the writer thread did not finish within {CLOSE_TIMEOUT_S} s (disk stalled?)")
                return self.stats()
        else:
            self._finish()
        return self.stats()

    def __enter__(self) -> FlightLogWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals ---------------------------------------------------------------------------------

    def _put(self, topic: str | None, stamp_s: float, encode: Callable[[Any], Any], obj: Any, nbytes: int) -> bool:
        try:
            with self._lock:
                if self._closed or (self._queued_bytes + nbytes > self._limit_bytes and topic is not None):
                    self._counts["dropped"] += 1
                    return False
                t_log = self._clock.now()
                self._queued_bytes += nbytes
                self._counts["queued"] += 1
                item = (topic, _ns(t_log), _ns(stamp_s) if math.isfinite(stamp_s) else _ns(t_log), encode, obj, nbytes)
                if self._thread is not None:
                    self._queue.put(item)
                    return True
            self._handle(item)
            self._maybe_flush()
            return True
        except Exception:  # the flight loop must never see a logging error
            self._counts["dropped"] += 1
            return False

    def _run(self) -> None:
        background_this_thread()        # the flight loop's thread, not the log, gets the CPU when both want it
        while True:
            timeout = max(0.0, self._next_flush - time.monotonic())
            try:
                item = self._queue.get(timeout=timeout)
            except queue.Empty:
                item = None
            if item is _STOP:
                self._drain_then_finish()
                return
            gate = self._gate
            if item is not None:
                if gate is not None:
                    gate.wait()
                self._handle(item)
            if gate is not None and time.monotonic() >= self._next_flush:
                gate.wait(FLUSH_SLACK_S)
            self._maybe_flush()

    def _drain_then_finish(self) -> None:
        while True:
            try:
                item = self._queue.get_nowait()
            except queue.Empty:
                break
            if item is not _STOP:
                self._handle(item)
        self._finish()

    def _handle(self, item) -> None:
        topic, t_log, t_pub, encode, obj, nbytes = item
        with self._lock:
            self._queued_bytes -= nbytes
        if self._failure is not None:
            self._counts["lost"] += 1
            return
        if topic is None:                       # a registration
            try:
                encode(obj)
            except OSError as exc:
                self._fail(f"{self.path}: {exc.strerror or exc}; logging stopped")
            except Exception:
                self._counts["encode_errors"] += 1
            return
        try:
            out = encode(obj)      # a dict, or JSON bytes already (images: see _raw_image)
            data = out if isinstance(out, bytes) else json.dumps(out, separators=(",", ":"), allow_nan=False).encode()
        except Exception:  # a malformed record is dropped, logging goes on
            self._counts["encode_errors"] += 1
            return
        channel = self._channels.get(topic)
        if channel is None:
            self._counts["encode_errors"] += 1
            return
        try:
            self._mcap.add_message(channel, log_time=t_log, data=data, publish_time=t_pub)
            self._counts["written"] += 1
        except OSError as exc:
            self._counts["lost"] += 1
            self._fail(f"{self.path}: {exc.strerror or exc}; logging stopped")

    def _maybe_flush(self) -> None:
        if self._failure is not None or time.monotonic() < self._next_flush:
            return
        self._next_flush = time.monotonic() + self.cfg.flush_period_s
        try:
            self._mcap.flush()   # closes the chunk and flushes the file: a kill now loses nothing before here
            self._counts["flushes"] += 1
        except OSError as exc:
            self._fail(f"{self.path}: {exc.strerror or exc}; logging stopped")

    def _finish(self) -> None:
        if self._failure is None:
            try:
                self._mcap.finish()
            except OSError as exc:
                self._fail(f"{self.path}: {exc.strerror or exc}; logging stopped")
        try:
            self._file.close()
        except OSError as exc:
            if self._failure is None:
                self._failure = f"{self.path}: {exc.strerror or exc} on close"

    def _fail(self, reason: str) -> None:
        if self._failure is None:
            self._failure = reason
        try:
            self._file.close()
        except OSError:
            pass   # the disk is already failing us; the failure is recorded


def default_log_path(cfg: LoggingConfig, name: str = "flight") -> Path:
    """`<directory>/<name>-YYYYmmdd-HHMMSS.mcap` (wall-clock time, for naming only)."""
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path(cfg.directory) / f"{name}-{stamp}.mcap"


# --- the reader -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class LogMessage:
    topic: str
    log_time_s: float
    publish_time_s: float
    schema: str
    payload: dict


@dataclass(frozen=True)
class LogProblem:
    """Where and why the reader could not read on; it resumed after corruption where it could."""

    offset: int
    kind: str             # "truncated" or "corrupt"
    detail: str

    def __str__(self) -> str:
        return f"{self.kind} at byte {self.offset}: {self.detail}"


@dataclass(frozen=True)
class LoggedState:
    """A pose/velocity sample from /state (estimator) or /telemetry (autopilot)."""

    t_s: float
    pos_enu_m: np.ndarray
    vel_enu_m_s: np.ndarray
    q_enu_flu: np.ndarray
    rates_flu_rad_s: np.ndarray


@dataclass(frozen=True)
class LogSummary:
    path: Path
    size_bytes: int
    topics: dict[str, int]
    start_s: float
    end_s: float
    metadata: dict[str, dict[str, str]]
    complete: bool           # the writer finished the file (footer present) and nothing was wrong
    problems: tuple[LogProblem, ...]

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s if self.topics else 0.0


_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_METADATA, _OP_DATA_END = 0x0C, 0x0F
_KNOWN_OPCODES = frozenset(range(0x01, 0x10))
_RECORD_HEADER = struct.Struct("<BQ")


_MALFORMED = (KeyError, TypeError, ValueError, IndexError, AttributeError)


def _nan_array(values, n: int) -> np.ndarray:
    if values is None:
        return np.full(n, np.nan)
    out = np.array([np.nan if v is None else v for v in values], dtype=float)
    if out.shape != (n,):
        raise ValueError(f"expected {n} values, got {out.shape}")
    return out


class FlightLogReader:
    """Reads an MCAP flight log record by record (no index needed), so a file whose writer died or
    that was damaged still yields every intact chunk. Problems are collected in `problems` (and
    raised at the end of an iteration when strict=True); an empty or non-MCAP file raises at once."""

    def __init__(self, path: str | Path, strict: bool = False) -> None:
        self.path = Path(path)
        self.strict = strict
        try:
            self._fd = open(self.path, "rb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise FlightLogError(f"{self.path}: cannot open the flight log: {exc.strerror or exc}") from exc
        self.size = os.fstat(self._fd.fileno()).st_size
        if self.size == 0:
            self._fd.close()
            raise FlightLogError(f"{self.path}: empty file (0 bytes); expected an MCAP flight log")
        head = self._fd.read(len(MCAP_MAGIC))
        if head != MCAP_MAGIC[:len(head)] or len(head) < len(MCAP_MAGIC):
            self._fd.close()
            what = "too short" if head == MCAP_MAGIC[:len(head)] else f"starts with {head[:8]!r}"
            raise FlightLogError(f"{self.path}: not an MCAP file ({what}); expected the MCAP magic {MCAP_MAGIC!r}")
        self._mm = mmap.mmap(self._fd.fileno(), 0, access=mmap.ACCESS_READ)
        self.problems: list[LogProblem] = []
        self.complete = False

    def close(self) -> None:
        try:
            self._mm.close()
        finally:
            self._fd.close()

    def __enter__(self) -> FlightLogReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- raw records -------------------------------------------------------------------------------

    def _chunk_records(self, body: bytes):
        from mcap.data_stream import ReadDataStream
        from mcap.records import Chunk
        from mcap.stream_reader import breakup_chunk

        chunk = Chunk.read(ReadDataStream(BytesIO(body)))
        if chunk.compression not in ("", "zstd", "lz4"):
            raise ValueError(f"unknown chunk compression {chunk.compression!r}")
        if chunk.uncompressed_size > MAX_CHUNK_BYTES:    # a damaged size field must not allocate gigabytes
            raise ValueError(f"chunk claims {chunk.uncompressed_size} uncompressed bytes")
        return breakup_chunk(chunk, validate_crc=True)

    def _plausible_chunk(self, pos: int) -> bool:
        if pos + 9 > self.size:
            return False
        opcode, length = _RECORD_HEADER.unpack_from(self._mm, pos)
        if opcode != _OP_CHUNK or length < 36 or pos + 9 + length > self.size:
            return False
        try:
            self._chunk_records(self._mm[pos + 9:pos + 9 + length])
        except Exception:
            return False
        return True

    def _resync(self, start: int) -> int | None:
        pos = start
        while True:
            pos = self._mm.find(bytes([_OP_CHUNK]), pos)
            if pos < 0:
                return None
            if self._plausible_chunk(pos):
                return pos
            pos += 1

    def _records(self) -> Iterator[tuple[int, object]]:
        """(offset, mcap record) for every readable record, chunks opened; problems recorded."""
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Message, Metadata, Schema

        self.problems = []
        self.complete = False
        mm, size = self._mm, self.size
        pos = len(MCAP_MAGIC)
        while pos < size:
            if pos + 9 > size:
                self.problems.append(LogProblem(pos, "truncated", f"{size - pos} byte(s) of an unfinished record at the "
                                                "end (the writer stopped mid-write)"))
                return
            opcode, length = _RECORD_HEADER.unpack_from(mm, pos)
            end = pos + 9 + length
            if opcode not in _KNOWN_OPCODES:
                nxt = self._resync(pos + 1)
                self.problems.append(LogProblem(pos, "corrupt", f"unknown record opcode 0x{opcode:02x}; " + (
                    f"resumed at the next intact chunk, byte {nxt}" if nxt is not None else "nothing readable after it")))
                if nxt is None:
                    return
                pos = nxt
                continue
            if end > size:
                self.problems.append(LogProblem(pos, "truncated", f"record 0x{opcode:02x} of {length} bytes ends past "
                                                f"the end of the file ({size} bytes): the writer stopped mid-write"))
                return
            body = mm[pos + 9:end]
            if opcode == _OP_CHUNK:
                try:
                    records = self._chunk_records(body)
                except (Exception, MemoryError) as exc:
                    nxt = self._resync(pos + 1)
                    self.problems.append(LogProblem(pos, "corrupt", f"chunk unreadable ({type(exc).__name__}: {exc}); " + (
                        f"resumed at byte {nxt}" if nxt is not None else "nothing readable after it")))
                    if nxt is None:
                        return
                    pos = nxt
                    continue
                for record in records:
                    yield pos, record
            elif opcode in (_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_METADATA):
                try:
                    stream = ReadDataStream(BytesIO(body))
                    record = {_OP_SCHEMA: Schema.read, _OP_CHANNEL: Channel.read, _OP_METADATA: Metadata.read}[opcode](
                        stream) if opcode != _OP_MESSAGE else Message.read(stream, length)
                except Exception as exc:
                    self.problems.append(LogProblem(pos, "corrupt", f"record 0x{opcode:02x} unreadable: {exc}"))
                else:
                    yield pos, record
            elif opcode == _OP_FOOTER:
                # The footer is followed by the closing magic and nothing else (MCAP spec, "File Structure").
                tail = bytes(mm[end:size])
                if tail != MCAP_MAGIC:
                    what = ("the closing MCAP magic is missing" if not tail.startswith(MCAP_MAGIC) else
                            f"{len(tail) - len(MCAP_MAGIC)} byte(s) of trailing data follow the closing magic")
                    self.problems.append(LogProblem(end, "corrupt", f"after the footer {what}: not the file the "
                                                    "writer finished (appended to or damaged)"))
                self.complete = not self.problems
                return
            pos = end
        self.problems.append(LogProblem(size, "truncated", "the file ends without the MCAP footer: the writer did not "
                                        "finish (killed, or still writing); every record before it was read"))

    def _raw_messages(self, topics: Iterable[str] | None = None):
        from mcap.records import Channel, Message, Schema

        wanted = None if topics is None else set(topics)
        schemas: dict[int, str] = {}
        channels: dict[int, tuple[str, str]] = {}
        unknown_reported: set[int] = set()
        for pos, record in self._records():
            if isinstance(record, Schema):
                schemas[record.id] = record.name
            elif isinstance(record, Channel):
                channels[record.id] = (record.topic, schemas.get(record.schema_id, ""))
            elif isinstance(record, Message):
                ch = channels.get(record.channel_id)
                if ch is None:
                    if record.channel_id not in unknown_reported:
                        unknown_reported.add(record.channel_id)
                        self.problems.append(LogProblem(pos, "corrupt", f"messages of channel {record.channel_id}, "
                                                        "whose definition was lost, skipped"))
                    continue
                if wanted is None or ch[0] in wanted:
                    yield pos, ch, record
        if self.strict and self.problems:
            raise FlightLogError(f"{self.path}: " + "; ".join(str(p) for p in self.problems))

    # -- public ------------------------------------------------------------------------------------

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[LogMessage]:
        """Decoded messages in file (= log time) order, optionally only `topics`."""
        for pos, (topic, schema), msg in self._raw_messages(topics):
            try:
                payload = json.loads(msg.data)
                if not isinstance(payload, dict):
                    raise ValueError(f"expected a JSON object, got {type(payload).__name__}")
            except ValueError as exc:
                self.problems.append(LogProblem(pos, "corrupt", f"a {topic} message is not a JSON object: {exc}"))
                continue
            yield LogMessage(topic, msg.log_time * 1e-9, msg.publish_time * 1e-9, schema, payload)

    def depth_frames(self) -> Iterator[DepthFrame]:
        """Sensor depth frames (uint16 mm + exposure stamp + seq + intrinsics), in time order."""
        intrinsics: CameraIntrinsics | None = None
        for m in self.messages(["/depth/calibration", "/depth"]):
            p = m.payload
            if m.topic == "/depth/calibration":
                try:
                    k = p["K"]
                    intrinsics = CameraIntrinsics(int(p["width"]), int(p["height"]), float(k[0]), float(k[4]),
                                                  float(k[2]), float(k[5]))
                except _MALFORMED:
                    self.problems.append(LogProblem(0, "corrupt", f"a /depth/calibration at {m.log_time_s:.3f} s is malformed"))
                continue
            img = _decode_image(p)
            if img is None or img.dtype != np.uint16:
                self.problems.append(LogProblem(0, "corrupt", f"a /depth image at {m.log_time_s:.3f} s is malformed"))
                continue
            if intrinsics is None or (intrinsics.width_px, intrinsics.height_px) != (img.shape[1], img.shape[0]):
                self.problems.append(LogProblem(0, "corrupt", f"a /depth image at {m.log_time_s:.3f} s has no matching "
                                                "/depth/calibration; skipped"))
                continue
            stamp = p.get("stamp_s")
            yield DepthFrame(img, float(stamp) if stamp is not None else m.publish_time_s, int(p.get("seq", 0)), intrinsics)

    def network_inputs(self) -> Iterator[tuple[float, np.ndarray]]:
        """(stamp_s, 256x256 uint8) network inputs."""
        for m in self.messages(["/depth/input"]):
            img = _decode_image(m.payload)
            if img is not None:
                yield m.publish_time_s, img

    def states(self, topic: str = "/state") -> Iterator[LoggedState]:
        """Estimator states (or topic="/telemetry" for the autopilot's own), in time order."""
        for m in self.messages([topic]):
            p = m.payload
            try:
                state = LoggedState(float(p["t_s"]) if p.get("t_s") is not None else m.publish_time_s,
                                    _nan_array(p.get("pos_enu_m"), 3), _nan_array(p.get("vel_enu_m_s"), 3),
                                    _nan_array(p.get("q_enu_flu"), 4), _nan_array(p.get("rates_flu_rad_s"), 3))
            except _MALFORMED:
                self.problems.append(LogProblem(0, "corrupt", f"a {topic} message at {m.log_time_s:.3f} s is malformed"))
                continue
            yield state

    def observations(self) -> Iterator[tuple[float, np.ndarray]]:
        """(stamp_s, x_t) in time order."""
        for m in self.messages(["/x_t"]):
            try:
                x = m.payload["x_t"]
                item = (float(m.payload.get("t_s") or m.publish_time_s), _nan_array(x, len(x)))
            except _MALFORMED:
                self.problems.append(LogProblem(0, "corrupt", f"an /x_t message at {m.log_time_s:.3f} s is malformed"))
                continue
            yield item

    def events(self) -> Iterator[dict]:
        for m in self.messages(["/supervisor/event"]):
            yield m.payload

    def metadata(self) -> dict[str, dict[str, str]]:
        from mcap.records import Metadata

        out = {}
        for _, record in self._records():
            if isinstance(record, Metadata):
                out[record.name] = dict(record.metadata)
        return out

    def summary(self) -> LogSummary:
        """One pass: topics and counts, time range, metadata, problems (images are not decoded)."""
        from mcap.records import Channel, Message, Metadata

        topics: dict[str, int] = {}
        start, end = math.inf, -math.inf
        meta: dict[str, dict[str, str]] = {}
        channels: dict[int, str] = {}
        for _, record in self._records():
            if isinstance(record, Metadata):
                meta[record.name] = dict(record.metadata)
            elif isinstance(record, Channel):
                channels[record.id] = record.topic
            elif isinstance(record, Message) and record.channel_id in channels:
                topic = channels[record.channel_id]
                topics[topic] = topics.get(topic, 0) + 1
                start, end = min(start, record.log_time * 1e-9), max(end, record.log_time * 1e-9)
        if not topics:
            start = end = math.nan
        return LogSummary(self.path, self.size, topics, start, end, meta, self.complete, tuple(self.problems))


def _decode_image(p: dict) -> np.ndarray | None:
    try:
        raw = base64.b64decode(p["data"], validate=True)
        w, h, step, enc = int(p["width"]), int(p["height"]), int(p["step"]), p["encoding"]
        dtype = np.dtype("<u2") if enc in ("16UC1", "mono16") else np.dtype(np.uint8)
        if len(raw) != step * h or step < w * dtype.itemsize:
            return None
        rows = np.frombuffer(raw, dtype=np.uint8).reshape(h, step)[:, :w * dtype.itemsize]
        return np.ascontiguousarray(rows).view(dtype).reshape(h, w).astype(dtype.newbyteorder("="))
    except _MALFORMED:
        return None
