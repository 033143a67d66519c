"""The simulated depth camera's stream: render at the true pose at 30 Hz, serve frames over a local socket.

Transport: a stream socket, Unix domain by default (`unix:/tmp/mavrl-sim-camera.sock`), TCP on request
(`tcp:127.0.0.1:14600`, for a sim on another host). Why: an 848x480 z16 frame is 814 KB, far over one UDP
datagram; a stream socket carries it in order with one copy, tells both sides at once when the other
goes away (which shared memory does not), needs no extra package (ZeroMQ would), and a Unix socket
cannot collide with the MAVLink UDP ports. The server never blocks the simulation: each client has a
one-frame mailbox that a sender thread drains, so a slow client loses the older frame, and the sequence
numbers show the gap.

Wire format (little-endian), per frame: a 64-byte header, then the image.
    offset size type  field
    0      4    4s    magic b"MVD1"
    4      2    u16   header length in bytes (64)
    6      2    u16   flags (0)
    8      8    u64   seq: frame number = round(exposure sim time * fps); a gap means frames were dropped
    16     8    f64   stamp_s: exposure time on the sim clock (s since the sim autopilot booted; MAVLink
                      time_boot_ms uses the same clock)
    24     8    f64   sent_monotonic_s: the server's time.monotonic() when sent (CLOCK_MONOTONIC is one
                      clock per host, so a client on the same host can tell a frame's age)
    32     2    u16   width_px
    34     2    u16   height_px
    36     4    f32   fx_px
    40     4    f32   fy_px
    44     4    f32   cx_px
    48     4    f32   cy_px
    52     4    u32   payload length in bytes (= width * height * 2)
    56     8          reserved (zero)
    64     ...  u16[height][width] depth in millimetres, row-major; 0 = no data (the D435i's convention)
"""

from __future__ import annotations

import math
import os
import socket
import struct
import threading
import time
from dataclasses import dataclass

import numpy as np

from mavrl_deploy.records import CameraIntrinsics, DepthFrame

DEFAULT_CAMERA_ADDRESS = "unix:/tmp/mavrl-sim-camera.sock"
MAGIC = b"MVD1"
HEADER = struct.Struct("<4sHHQddHHffffI8x")
HEADER_LEN = HEADER.size
# The largest image side a header may announce (config.CameraConfig's limit): a client never allocates more.
MAX_SIDE_PX = 4096
assert HEADER_LEN == 64


class CameraStreamError(ValueError):
    """A bad camera address or a malformed frame on the wire."""


def parse_address(address: str) -> tuple[int, object]:
    """'unix:PATH' or 'tcp:HOST:PORT' -> (socket family, sockaddr)."""
    if address.startswith("unix:") and len(address) > 5:
        return socket.AF_UNIX, address[5:]
    if address.startswith("tcp:"):
        host, sep, port = address[4:].rpartition(":")
        if sep and host and port.isdigit() and 0 <= int(port) <= 65535:
            return socket.AF_INET, (host, int(port))
    raise CameraStreamError(f"camera address {address!r}: expected 'unix:/path/to.sock' or 'tcp:HOST:PORT'")


def encode_frame(frame: DepthFrame, sent_monotonic_s: float | None = None) -> tuple[bytes, memoryview]:
    """(header, payload) of one frame on the wire."""
    d = frame.depth_mm
    if d.dtype != np.uint16 or d.ndim != 2:
        raise CameraStreamError(f"encode_frame: depth_mm is {d.dtype} {d.shape}; expected a (H, W) uint16 image")
    k = frame.intrinsics
    h, w = d.shape
    if (w, h) != (k.width_px, k.height_px):
        raise CameraStreamError(f"encode_frame: image {w}x{h} does not match intrinsics {k.width_px}x{k.height_px}")
    payload = memoryview(np.ascontiguousarray(d, dtype="<u2")).cast("B")
    sent = time.monotonic() if sent_monotonic_s is None else sent_monotonic_s
    header = HEADER.pack(MAGIC, HEADER_LEN, 0, frame.seq, frame.stamp_s, sent, w, h, k.fx_px, k.fy_px, k.cx_px,
                         k.cy_px, len(payload))
    return header, payload


def decode_header(header: bytes) -> tuple[int, float, float, CameraIntrinsics, int]:
    """(seq, stamp_s, sent_monotonic_s, intrinsics, payload length) of a 64-byte header."""
    if len(header) != HEADER_LEN:
        raise CameraStreamError(f"camera frame header: {len(header)} bytes; expected {HEADER_LEN}")
    magic, hlen, _flags, seq, stamp, sent, w, h, fx, fy, cx, cy, n = HEADER.unpack(header)
    if magic != MAGIC or hlen != HEADER_LEN:
        raise CameraStreamError(f"camera frame header: magic {magic!r} / length {hlen}; expected {MAGIC!r} / {HEADER_LEN}")
    if not (1 <= w <= MAX_SIDE_PX and 1 <= h <= MAX_SIDE_PX):
        raise CameraStreamError(f"camera frame header: image {w}x{h}; expected 1..{MAX_SIDE_PX} px a side")
    if n != w * h * 2:
        raise CameraStreamError(f"camera frame header: payload {n} bytes for {w}x{h}; expected {w * h * 2}")
    return seq, stamp, sent, CameraIntrinsics(w, h, float(fx), float(fy), float(cx), float(cy)), n


def _recv_exact(sock: socket.socket, n: int, into: bytearray | None = None) -> bytearray:
    buf = into if into is not None and len(into) == n else bytearray(n)
    view = memoryview(buf)
    got = 0
    while got < n:
        k = sock.recv_into(view[got:], n - got)
        if k == 0:
            raise ConnectionError("camera stream closed by the server")
        got += k
    return buf


class _Client:
    """One connected client: a one-frame mailbox and the thread that sends it."""

    def __init__(self, conn: socket.socket) -> None:
        self.conn = conn
        self.cond = threading.Condition()
        self.pending: DepthFrame | None = None
        self.closed = False
        self.thread = threading.Thread(target=self._run, name="sim-camera-send", daemon=True)
        self.thread.start()

    def offer(self, frame: DepthFrame) -> None:
        with self.cond:
            self.pending = frame  # an unsent older frame is dropped: newest wins
            self.cond.notify()

    def _run(self) -> None:
        try:
            while True:
                with self.cond:
                    while self.pending is None and not self.closed:
                        self.cond.wait()
                    if self.closed:
                        return
                    frame, self.pending = self.pending, None
                header, payload = encode_frame(frame)
                self.conn.sendall(header)
                self.conn.sendall(payload)
        except OSError:
            pass
        finally:
            self.close()

    def close(self) -> None:
        with self.cond:
            self.closed = True
            self.cond.notify()
        try:
            self.conn.close()
        except OSError:
            pass


class CameraServer:
    """Accepts clients on `address` and sends each the newest published frame (never blocks `publish`)."""

    def __init__(self, address: str = DEFAULT_CAMERA_ADDRESS) -> None:
        family, sockaddr = parse_address(address)
        self._unix_path = sockaddr if family == socket.AF_UNIX else None
        if self._unix_path is not None and os.path.exists(self._unix_path):
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                probe.connect(self._unix_path)
            except OSError:
                os.unlink(self._unix_path)  # a stale socket file from a server that died
            else:
                raise OSError(f"camera stream: {self._unix_path} is in use by a running server")
            finally:
                probe.close()
        self._sock = socket.socket(family, socket.SOCK_STREAM)
        if family == socket.AF_INET:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            self._sock.bind(sockaddr)
        except OSError as exc:
            self._sock.close()
            raise OSError(f"camera stream: cannot listen on {address}: {exc.strerror}") from exc
        self._sock.listen(8)
        name = self._sock.getsockname()
        self.address = f"unix:{name}" if family == socket.AF_UNIX else f"tcp:{name[0]}:{name[1]}"
        self._clients: list[_Client] = []
        self._lock = threading.Lock()
        self._closed = False
        self.frames_published = 0
        self._accept_thread = threading.Thread(target=self._accept, name="sim-camera-accept", daemon=True)
        self._accept_thread.start()

    def _accept(self) -> None:
        while not self._closed:
            try:
                conn, _ = self._sock.accept()
            except OSError:
                return
            if conn.family == socket.AF_INET:
                conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._clients = [c for c in self._clients if not c.closed]
                self._clients.append(_Client(conn))

    @property
    def n_clients(self) -> int:
        with self._lock:
            return sum(not c.closed for c in self._clients)

    def publish(self, frame: DepthFrame) -> None:
        self.frames_published += 1
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            if not c.closed:
                c.offer(frame)

    def close(self) -> None:
        self._closed = True
        try:
            self._sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self._sock.close()
        with self._lock:
            for c in self._clients:
                c.close()
            self._clients.clear()
        self._accept_thread.join(timeout=2.0)
        if self._unix_path is not None and os.path.exists(self._unix_path):
            os.unlink(self._unix_path)

    def __enter__(self) -> CameraServer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class CameraClientStats:
    frames: int = 0
    dropped: int = 0          # sequence-number gaps seen
    connects: int = 0
    last_error: str = ""


class SimCameraClient:
    """Client of the sim camera stream: `latest()` returns the newest frame (or None), never blocks.

    A background thread connects, reads frames and keeps only the newest; it reconnects every
    `reconnect_s` when the server is absent or goes away. `wait_for(seq)` blocks until a frame with
    at least that sequence number arrives (for lockstep tests).
    """

    def __init__(self, address: str = DEFAULT_CAMERA_ADDRESS, reconnect_s: float = 0.2,
                 connect_timeout_s: float = 1.0) -> None:
        self._family, self._sockaddr = parse_address(address)
        self.address = address
        self.reconnect_s = reconnect_s
        self.connect_timeout_s = connect_timeout_s
        self.stats = CameraClientStats()
        self._latest: DepthFrame | None = None
        self._latest_sent_s = 0.0
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._thread = threading.Thread(target=self._run, name="sim-camera-client", daemon=True)
        self._thread.start()

    def latest(self) -> DepthFrame | None:
        """The newest frame received so far (the same object until a newer one arrives), or None."""
        return self._latest

    @property
    def latest_sent_monotonic_s(self) -> float:
        """When the server sent the newest frame (its time.monotonic())."""
        return self._latest_sent_s

    @property
    def connected(self) -> bool:
        return self._sock is not None

    def wait_for(self, seq: int, timeout_s: float = 5.0) -> DepthFrame | None:
        """Block until a frame with sequence number >= seq arrives; returns it, or None on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._latest is None or self._latest.seq < seq:
                left = deadline - time.monotonic()
                if left <= 0.0 or self._stop.is_set():
                    return None
                self._cond.wait(left)
            return self._latest

    def _run(self) -> None:
        prev_seq: int | None = None
        while not self._stop.is_set():
            sock = socket.socket(self._family, socket.SOCK_STREAM)
            try:
                sock.settimeout(self.connect_timeout_s)
                sock.connect(self._sockaddr)
                sock.settimeout(None)
                self._sock = sock
                self.stats.connects += 1
                header = bytearray(HEADER_LEN)
                while not self._stop.is_set():
                    _recv_exact(sock, HEADER_LEN, header)
                    seq, stamp, sent, intr, n = decode_header(bytes(header))
                    payload = _recv_exact(sock, n)
                    depth = np.frombuffer(payload, dtype="<u2").reshape(intr.height_px, intr.width_px)
                    frame = DepthFrame(depth_mm=depth, stamp_s=stamp, seq=seq, intrinsics=intr)
                    if prev_seq is not None and seq > prev_seq + 1:
                        self.stats.dropped += seq - prev_seq - 1
                    prev_seq = seq
                    with self._cond:
                        self._latest = frame
                        self._latest_sent_s = sent
                        self.stats.frames += 1
                        self._cond.notify_all()
            except Exception as exc:  # noqa: BLE001 - a bad stream (or a bug) drops the connection, never the thread
                self.stats.last_error = f"{type(exc).__name__}: {exc}"
            finally:
                self._sock = None
                sock.close()
            self._stop.wait(self.reconnect_s)

    def close(self) -> None:
        self._stop.set()
        sock = self._sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        with self._cond:
            self._cond.notify_all()
        self._thread.join(timeout=2.0)

    def __enter__(self) -> SimCameraClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class SimDepthCamera:
    """The depth camera on the simulated drone: the true body pose plus the mounting from [camera] config.

    Frames are due at k / fps_hz on the sim clock; `render(state, seq)` draws one at the state's pose.
    """

    def __init__(self, camera_cfg, world, noise: str = "parametric", seed: int = 0) -> None:
        from sim_bridge.camera.depth_camera import DepthCamera

        self.cfg = camera_cfg
        self.intrinsics = CameraIntrinsics.from_config(camera_cfg)
        self.fps_hz = float(camera_cfg.fps_hz)
        self._camera = DepthCamera.from_config(world, camera_cfg, noise, seed)

    def frame_time_s(self, seq: int) -> float:
        return seq / self.fps_hz

    def next_seq(self, t_s: float) -> int:
        """The first frame number whose exposure time is at or after t_s."""
        return max(int(math.ceil(t_s * self.fps_hz - 1e-9)), 0)

    def render(self, state, seq: int, stamp_s: float | None = None) -> DepthFrame:
        """One frame at the pose of `state` (a QuadState), stamped stamp_s (default: the state's time)."""
        depth = self._camera.render_body(state.pos_enu_m, state.q_enu_flu, self.cfg.position_body_m, self.cfg.rpy_body_deg)
        stamp = float(state.t_s) if stamp_s is None else float(stamp_s)
        return DepthFrame(depth_mm=depth, stamp_s=stamp, seq=int(seq), intrinsics=self.intrinsics)
