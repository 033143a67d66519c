"""`FlightLogReader`: messages, depth frames, states, events and a summary from a flight log, damaged or not."""

from __future__ import annotations

import base64
import json
import math
import mmap
import os
import stat
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mavrl_deploy.flightlog.format import MCAP_MAGIC, FlightLogError, LogProblem
from mavrl_deploy.flightlog.recovery import scan_records
from mavrl_deploy.records import CameraIntrinsics, DepthFrame


@dataclass(frozen=True)
class LogMessage:
    topic: str
    log_time_s: float
    publish_time_s: float
    schema: str
    payload: dict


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
            # O_NONBLOCK: a FIFO given as the log must be refused below, not wait for a writer forever.
            fd = os.open(self.path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
        except OSError as exc:
            raise FlightLogError(f"{self.path}: cannot open the flight log: {exc.strerror or exc}") from exc
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            os.close(fd)
            raise FlightLogError(f"{self.path}: not a regular file (a folder, FIFO or device); expected an MCAP flight log")
        os.set_blocking(fd, True)
        self._fd = os.fdopen(fd, "rb")  # noqa: SIM115 - closed in close()
        self.size = st.st_size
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

    def _records(self) -> Iterator[tuple[int, object]]:
        """(offset, mcap record) for every readable record, chunks opened; problems recorded (recovery.py)."""
        self.problems = []
        self.complete = False
        self.complete = yield from scan_records(self._mm, self.size, self.problems)

    def _raw_messages(self, topics: Iterable[str] | None = None):
        from mcap.records import Channel, Message, Schema

        wanted = None if topics is None else set(topics)
        schemas: dict[int, str] = {}
        channels: dict[int, tuple[str, str, str]] = {}
        unknown_reported: set[int] = set()
        for pos, record in self._records():
            if isinstance(record, Schema):
                schemas[record.id] = record.name
            elif isinstance(record, Channel):
                channels[record.id] = (record.topic, schemas.get(record.schema_id, ""), record.message_encoding)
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
        for pos, (topic, schema, encoding), msg in self._raw_messages(topics):
            if encoding != "json":       # the protobuf /tf and /scene: encoded_messages()
                continue
            try:
                payload = json.loads(msg.data)
                if not isinstance(payload, dict):
                    raise ValueError(f"expected a JSON object, got {type(payload).__name__}")
            except ValueError as exc:
                self.problems.append(LogProblem(pos, "corrupt", f"a {topic} message is not a JSON object: {exc}"))
                continue
            yield LogMessage(topic, msg.log_time * 1e-9, msg.publish_time * 1e-9, schema, payload)

    def encoded_messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, str, str, float, bytes]]:
        """(topic, schema name, message encoding, log_time_s, data) of every message, undecoded."""
        for _pos, (topic, schema, encoding), msg in self._raw_messages(topics):
            yield topic, schema, encoding, msg.log_time * 1e-9, bytes(msg.data)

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
            img = decode_image(p)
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
            img = decode_image(m.payload)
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


def decode_image(p: dict) -> np.ndarray | None:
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
