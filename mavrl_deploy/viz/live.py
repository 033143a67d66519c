"""`--live`: every channel of the flight log, as the writer writes it, on a Foxglove WebSocket (foxglove-sdk).

The view is a sink of the FlightLogWriter (FlightLogWriter.add_sink): the writer thread hands it each message's
bytes (the same bytes the MCAP file gets, on the same channel with the same schema) and goes on; a publisher
thread of its own, at background priority, passes them to the SDK's server, which queues per client and drops
the oldest for a slow one. Nothing here runs on the flight loop's thread, and nothing waits: past
queue_limit_mb of unpublished messages, new ones are dropped and counted.

Bound to 127.0.0.1 by default: a Foxglove client on the companion computer, or through an SSH tunnel
(`ssh -L 8765:localhost:8765 drone`); `--live-host 0.0.0.0` serves the network, unauthenticated.
"""

from __future__ import annotations

import collections
import threading
from dataclasses import dataclass

from mavrl_deploy.thread_priority import background_this_thread

DEFAULT_PORT = 8765
DEFAULT_HOST = "127.0.0.1"
QUEUE_LIMIT_MB = 32.0
SERVER_NAME = "mavrl"
CLOSE_DRAIN_S = 5.0                   # close() publishes what is still queued for at most this long


class LiveViewError(RuntimeError):
    """The live view cannot start (the port is taken, the host cannot be bound)."""


@dataclass(frozen=True)
class LiveStats:
    published: int
    dropped: int
    channels: int


def check_port(port: int) -> int:
    if not isinstance(port, int) or not 0 <= port <= 65535:
        raise ValueError(f"--live port {port!r}: expected 1..65535 (0 = any free port)")
    return port


class LiveView:
    """A Foxglove WebSocket server fed by the flight log; `add_channel`/`offer` are its sink interface."""

    def __init__(self, port: int = DEFAULT_PORT, host: str = DEFAULT_HOST, queue_limit_mb: float = QUEUE_LIMIT_MB) -> None:
        import foxglove

        self._foxglove = foxglove
        self._ctx = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=SERVER_NAME, host=host, port=check_port(port), context=self._ctx)
        except Exception as exc:       # the SDK raises its own error types for a taken port or a bad host
            raise LiveViewError(f"live view on {host}:{port}: {exc}") from exc
        self.host, self.port = host, int(self._server.port)
        self._limit = int(queue_limit_mb * 1e6)
        self._cv = threading.Condition()
        self._queue: collections.deque = collections.deque()
        self._queued_bytes = 0
        self._specs: dict[str, object] = {}
        self._channels: dict[str, object] = {}
        self._published = self._dropped = 0
        self._stop = False
        self._thread = threading.Thread(target=self._run, name="live-view", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"ws://{'localhost' if self.host in ('127.0.0.1', '::1') else self.host}:{self.port}"

    # -- the sink interface (called on the log's writer thread; never blocks) ------------------------------

    def add_channel(self, spec) -> None:
        with self._cv:
            self._specs[spec.topic] = spec

    def offer(self, topic: str, log_time_ns: int, data: bytes) -> None:
        with self._cv:
            if self._stop or self._queued_bytes + len(data) > self._limit:
                self._dropped += 1
                return
            self._queue.append((topic, log_time_ns, data))
            self._queued_bytes += len(data)
            self._cv.notify()

    # -- the publisher thread ---------------------------------------------------------------------------

    def _channel(self, topic: str):
        ch = self._channels.get(topic)
        if ch is None:
            with self._cv:
                spec = self._specs.get(topic)
            if spec is None:
                return None
            schema = self._foxglove.Schema(name=spec.schema_name, encoding=spec.schema_encoding, data=spec.schema_data)
            ch = self._foxglove.Channel(topic, schema=schema, message_encoding=spec.message_encoding, context=self._ctx)
            self._channels[topic] = ch
        return ch

    def _run(self) -> None:
        background_this_thread()
        while True:
            with self._cv:
                while not self._queue and not self._stop:
                    self._cv.wait()
                if not self._queue:          # stopped and drained
                    return
                topic, t_ns, data = self._queue.popleft()
                self._queued_bytes -= len(data)
            try:
                ch = self._channel(topic)
                if ch is None:
                    self._dropped += 1
                    continue
                ch.log(data, log_time=t_ns)
                self._published += 1
            except Exception:          # a publishing error drops the message, never the view or the log
                self._dropped += 1

    def stats(self) -> LiveStats:
        return LiveStats(self._published, self._dropped, len(self._channels))

    def close(self) -> LiveStats:
        """Stop taking messages, publish what is queued (at most CLOSE_DRAIN_S; the rest counts as dropped), stop."""
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._thread.join(timeout=CLOSE_DRAIN_S)
        with self._cv:
            self._dropped += len(self._queue)
            self._queue.clear()
            self._queued_bytes = 0
            self._cv.notify()
        try:
            self._server.stop()
        except Exception:
            pass
        return self.stats()


def add_live_arguments(p) -> None:
    """--live [PORT] and --live-host on an argparse parser (fly, dry-run)."""
    p.add_argument("--live", nargs="?", const=DEFAULT_PORT, default=None, type=int, metavar="PORT",
                   help=f"serve the flight's channels on a Foxglove WebSocket while flying (default port {DEFAULT_PORT}); "
                        "open it in Foxglove: Open connection -> Foxglove WebSocket -> ws://localhost:PORT")
    p.add_argument("--live-host", default=DEFAULT_HOST, metavar="HOST",
                   help=f"address the live view binds (default {DEFAULT_HOST}: this machine only; 0.0.0.0 = every "
                        "interface, unauthenticated)")


def start_live(args, print_fn=print) -> LiveView | None:
    """The LiveView --live asks for (None without it); LiveViewError / ValueError name the flag and the value."""
    if args.live is None:
        return None
    view = LiveView(port=check_port(args.live), host=args.live_host)
    print_fn(f"live view on {view.url} (Foxglove: Open connection -> Foxglove WebSocket)")
    return view
