"""`FlightLogWriter`: the flight loop queues records (never blocks, never raises); a thread writes the MCAP file."""

from __future__ import annotations

import datetime
import json
import math
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mavrl_deploy import __version__
from mavrl_deploy.clock import Clock
from mavrl_deploy.config import LoggingConfig
from mavrl_deploy.flightlog.encoding import (
    calibration,
    jsonable,
    name_of,
    ns,
    num,
    nums,
    pose,
    raw_image,
    stamp,
    state_payload,
    telemetry_payload,
    tile_images,
)
from mavrl_deploy.flightlog.format import (
    CLOSE_TIMEOUT_S,
    FLUSH_SLACK_S,
    LOG_ERROR,
    LOG_INFO,
    LOG_WARNING,
    RECON_QUEUE_BYTES,
    FlightLogError,
)
from mavrl_deploy.flightlog.schemas import SCHEMAS, TOPICS
from mavrl_deploy.records import CameraIntrinsics, DepthFrame, Severity
from mavrl_deploy.thread_priority import background_this_thread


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


@dataclass(frozen=True)
class ChannelSpec:
    """A channel as the log registers it: what a sink (the live view) needs to advertise the same channel."""

    topic: str
    schema_name: str
    schema_encoding: str       # "jsonschema", "protobuf"
    schema_data: bytes
    message_encoding: str      # "json", "protobuf"


@dataclass
class _Tap:
    topic: str
    encode: Callable[[Any], Any]
    min_period_s: float
    nbytes: int
    last_stamp_s: float = -math.inf

    def due(self, stamp_s: float) -> bool:
        if self.min_period_s > 0.0:
            if math.isfinite(stamp_s) and stamp_s - self.last_stamp_s < self.min_period_s:
                return False
            self.last_stamp_s = stamp_s
        return True


def _call_sink(method, *args) -> None:
    try:
        method(*args)
    except Exception:  # a failing sink (the live view) never stops the log
        pass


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
        self._channel_specs: dict[str, ChannelSpec] = {}
        self._taps: dict[str, list[_Tap]] = {}
        self._sinks: list = []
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
                self._channel_specs[topic] = ChannelSpec(topic, schema, "jsonschema", json.dumps(SCHEMAS[schema]).encode(),
                                                         "json")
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
        data = json.dumps(schema or SCHEMAS.get(schema_name) or {"title": schema_name, "type": "object"}).encode()
        self.register_encoded_topic(topic, schema_name, "jsonschema", data, "json")

    @_never_raises
    def register_encoded_topic(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                               message_encoding: str) -> None:
        """Add a topic of any MCAP encoding (e.g. "protobuf" with its FileDescriptorSet); messages for it are bytes
        that `write_encoded`'s encode function makes."""
        spec = ChannelSpec(topic, schema_name, schema_encoding, bytes(schema_data), message_encoding)

        def do() -> None:
            if schema_name not in self._schema_ids:
                self._schema_ids[schema_name] = self._mcap.register_schema(schema_name, schema_encoding, spec.schema_data)
            self._channels[topic] = self._mcap.register_channel(topic, message_encoding, self._schema_ids[schema_name])
            self._channel_specs[topic] = spec
            for sink in self._sinks:
                _call_sink(sink.add_channel, spec)
        self._put(None, math.nan, lambda _: do(), None, 0)

    @_never_raises
    def write_encoded(self, topic: str, encode: Callable[[Any], bytes], obj: Any, stamp_s: float = math.nan,
                      nbytes: int = 512) -> bool:
        """Log `encode(obj)` (bytes, run on the writer thread) on a topic of register_encoded_topic."""
        return self._put(topic, stamp_s, encode, obj, nbytes)

    @_never_raises
    def add_tap(self, source_topic: str, topic: str, encode: Callable[[Any], bytes | dict | None],
                min_period_s: float = 0.0, nbytes: int = 512) -> None:
        """Whenever a record is queued on source_topic, queue the same record on `topic` too, encoded by `encode`
        on the writer thread (bytes, or a JSON dict; None = nothing this time), at most every min_period_s of
        the records' stamps. Call before the flight; the flight loop's cost is one more queue put."""
        with self._lock:
            self._taps.setdefault(source_topic, []).append(_Tap(topic, encode, float(min_period_s), int(nbytes)))

    @_never_raises
    def add_sink(self, sink) -> None:
        """`sink.add_channel(ChannelSpec)` for every topic, then `sink.offer(topic, log_time_ns, data)` for every
        message as it is written, on the writer thread (a sink must not block: the live view queues and drops)."""
        def do() -> None:
            self._sinks.append(sink)
            for spec in self._channel_specs.values():
                _call_sink(sink.add_channel, spec)
        self._put(None, math.nan, lambda _: do(), None, 0)

    @_never_raises
    def write(self, topic: str, payload: dict | Callable[[], dict], stamp_s: float = math.nan) -> bool:
        """Log a JSON object (or a callable that makes one, run on the writer thread) on `topic`."""
        if callable(payload):
            return self._put(topic, stamp_s, lambda p: jsonable(p()), payload, 256)
        return self._put(topic, stamp_s, jsonable, payload, 256)

    @_never_raises
    def log_depth(self, frame: DepthFrame) -> bool:
        """A sensor depth frame (z16 mm) at most depth_rate_hz; its intrinsics when they change."""
        rate = self.cfg.depth_rate_hz
        if rate <= 0 or frame.stamp_s - self._last_depth_stamp < 1.0 / rate - 1e-3:
            return False
        self._last_depth_stamp = frame.stamp_s
        if frame.intrinsics != self._last_intrinsics:
            self._last_intrinsics = frame.intrinsics
            self._put("/depth/calibration", frame.stamp_s, lambda f: calibration(f.stamp_s, f.intrinsics), frame, 512)
        return self._put("/depth", frame.stamp_s, lambda f: raw_image(f.stamp_s, f.depth_mm, "16UC1", f.seq), frame,
                         int(frame.depth_mm.nbytes * 1.4))

    @_never_raises
    def log_network_input(self, stamp_s: float, image_u8: np.ndarray) -> bool:
        """The preprocessed network input (mono8)."""
        return self._put("/depth/input", stamp_s, lambda a: raw_image(stamp_s, a, "mono8"), image_u8,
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
            return self._put("/reconstruction", stamp_s, lambda f: raw_image(stamp_s, tile_images(f()), "mono8"), images_u8,
                             RECON_QUEUE_BYTES)
        tiled = tile_images(images_u8)
        return self._put("/reconstruction", stamp_s, lambda a: raw_image(stamp_s, a, "mono8"), tiled,
                         int(tiled.nbytes * 1.4))

    @_never_raises
    def log_telemetry(self, tm) -> bool:
        """A Telemetry snapshot (and its pose on /pose/telemetry)."""
        self._put("/pose/telemetry", tm.t_s, lambda x: pose(x.t_s, x.pos_enu_m, x.q_enu_flu), tm, 200)
        return self._put("/telemetry", tm.t_s, telemetry_payload, tm, 600)

    @_never_raises
    def log_state(self, state) -> bool:
        """An estimator.StateEstimate (and its pose on /pose)."""
        self._put("/pose", state.t_s, lambda s: pose(s.t_s, s.pos_enu_m, s.q_enu_flu), state, 200)
        return self._put("/state", state.t_s, state_payload, state, 500)

    @_never_raises
    def log_observation(self, stamp_s: float, x_t: np.ndarray) -> bool:
        return self._put("/x_t", stamp_s, lambda x: {"t_s": num(stamp_s), "x_t": nums(x)}, np.array(x_t, dtype=float), 150)

    @_never_raises
    def log_action(self, stamp_s: float, action, raw: np.ndarray | None = None) -> bool:
        """A records.PolicyAction, and optionally the raw (pre-scaling) network output."""
        raw_copy = None if raw is None else np.array(raw, dtype=float)
        return self._put("/action", stamp_s, lambda a: {
            "t_s": num(stamp_s), "accel_heading_m_s2": nums(a.accel_heading_m_s2), "yaw_rate_rad_s": num(a.yaw_rate_rad_s),
            "raw": None if raw_copy is None else nums(raw_copy)}, action, 200)

    @_never_raises
    def log_mpc(self, stamp_s: float, rates_frd_rad_s, thrust_norm: float, solve_ms: float, ok: bool = True,
                fallback: bool = False, status: str = "", **extra: float) -> bool:
        payload = {"t_s": stamp_s, "rates_frd_rad_s": np.array(rates_frd_rad_s, dtype=float), "thrust_norm": thrust_norm,
                   "solve_ms": solve_ms, "ok": bool(ok), "fallback": bool(fallback), "status": str(status), **extra}
        return self._put("/mpc", stamp_s, jsonable, payload, 300)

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
            d = {"t_s": num(c.stamp_s), "kind": "rates" if q_enu_flu is None else "attitude", "sent": bool(sent),
                 "rates_frd_rad_s": nums(c.rates_frd_rad_s), "thrust_norm": num(c.thrust_norm),
                 "thrust_field": None if thrust_field is None else num(thrust_field)}
            if q_enu_flu is not None:
                d["q_enu_flu"] = nums(q_enu_flu)
            return d

        return self._put("/setpoint", cmd.stamp_s, encode, cmd, 250)

    @_never_raises
    def log_position_setpoint(self, stamp_s: float, pos_enu_m=None, vel_enu_m_s=None, yaw_enu_rad: float | None = None,
                              sent: bool = True) -> bool:
        payload = {"t_s": stamp_s, "kind": "position", "sent": bool(sent),
                   "pos_enu_m": None if pos_enu_m is None else np.array(pos_enu_m, dtype=float),
                   "vel_enu_m_s": None if vel_enu_m_s is None else np.array(vel_enu_m_s, dtype=float),
                   "yaw_enu_rad": yaw_enu_rad}
        return self._put("/setpoint", stamp_s, jsonable, payload, 250)

    @_never_raises
    def log_event(self, event) -> bool:
        """A safety.SupervisorEvent, on /supervisor/event and as text on /log."""
        severity = event.code.severity       # a normal mission's events are INFO, failsafes and faults WARNING
        level = LOG_INFO if severity is Severity.NOMINAL else LOG_ERROR if severity is Severity.ERROR else LOG_WARNING
        self._put("/log", event.t_s, lambda e: {"timestamp": stamp(e.t_s), "level": level, "message": str(e),
                                                 "name": "supervisor", "file": "", "line": 0}, event, 300)
        return self._put("/supervisor/event", event.t_s, lambda e: {
            "t_s": num(e.t_s), "from_phase": name_of(getattr(e.from_phase, "value", e.from_phase)),
            "to_phase": name_of(getattr(e.to_phase, "value", e.to_phase)), "code": e.code, "reason": e.reason}, event, 300)

    @_never_raises
    def log_text(self, stamp_s: float, message: str, level: int = LOG_INFO, name: str = "mavrl") -> bool:
        return self._put("/log", stamp_s, lambda m: {"timestamp": stamp(stamp_s), "level": int(level), "message": m,
                                                      "name": name, "file": "", "line": 0}, str(message), 200)

    @_never_raises
    def log_loop_timing(self, stamp_s: float, tick_ms: float, overrun_ms: float = 0.0, overruns: int = 0,
                        **extra_ms: float) -> bool:
        payload = {"t_s": stamp_s, "tick_ms": tick_ms, "overrun_ms": overrun_ms, "overruns": int(overruns), **extra_ms}
        return self._put("/loop_timing", stamp_s, jsonable, payload, 200)

    @_never_raises
    def log_link_stats(self, stamp_s: float, stats: dict) -> bool:
        return self._put("/mavlink/stats", stamp_s, jsonable, dict(stats), 400)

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
        if topic in self._taps:
            for tap in self._taps[topic]:
                if tap.due(stamp_s):
                    self._put(tap.topic, stamp_s, tap.encode, obj, tap.nbytes)
        try:
            with self._lock:
                if self._closed or (self._queued_bytes + nbytes > self._limit_bytes and topic is not None):
                    self._counts["dropped"] += 1
                    return False
                t_log = self._clock.now()
                self._queued_bytes += nbytes
                self._counts["queued"] += 1
                item = (topic, ns(t_log), ns(stamp_s) if math.isfinite(stamp_s) else ns(t_log), encode, obj, nbytes)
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
            out = encode(obj)      # a dict, or bytes already (images: see raw_image; protobuf topics)
            if out is None:        # a tap with nothing to say this time
                return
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
        for sink in self._sinks:
            _call_sink(sink.offer, topic, t_log, data)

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
