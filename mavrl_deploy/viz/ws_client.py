"""A Foxglove WebSocket client that subscribes to every channel a server advertises and records what it gets
(the `websockets` package, protocol foxglove.sdk.v1): what the live-view test and bench/live_view.py connect with,
as Foxglove would."""

from __future__ import annotations

import json
import struct
import threading
from collections import defaultdict

SUBPROTOCOL = "foxglove.sdk.v1"
OP_MESSAGE_DATA = 0x01


class SubscribeAllClient:
    """Connects to `url` on a thread of its own; `messages[topic]` = [(log_time_ns, payload bytes)] in arrival order."""

    def __init__(self, url: str, timeout_s: float = 10.0) -> None:
        self.url = url
        self.channels: dict[int, dict] = {}
        self.messages: dict[str, list[tuple[int, bytes]]] = defaultdict(list)
        self._subs: dict[int, str] = {}
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._error: Exception | None = None
        self._thread = threading.Thread(target=self._run, args=(timeout_s,), name="foxglove-client", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s + 1.0) or self._error is not None:
            self._stop.set()
            raise ConnectionError(f"{url}: cannot connect: {self._error or 'timed out'}")

    def _run(self, timeout_s: float) -> None:
        from websockets.exceptions import ConnectionClosed
        from websockets.sync.client import connect

        try:
            ws_cm = connect(self.url, subprotocols=[SUBPROTOCOL], open_timeout=timeout_s, max_size=None)
        except Exception as exc:
            self._error = exc
            self._ready.set()
            return
        with ws_cm as ws:
            self._ready.set()
            self._serve(ws, ConnectionClosed)

    def _serve(self, ws, closed_error) -> None:
        next_sub = 1
        while not self._stop.is_set():
            try:
                msg = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except closed_error:
                return
            if isinstance(msg, str):
                op = json.loads(msg)
                if op.get("op") == "advertise":
                    subs = []
                    for ch in op["channels"]:
                        self.channels[ch["id"]] = ch
                        self._subs[next_sub] = ch["topic"]
                        subs.append({"id": next_sub, "channelId": ch["id"]})
                        next_sub += 1
                    ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
            elif msg and msg[0] == OP_MESSAGE_DATA:
                sub, t_ns = struct.unpack_from("<IQ", msg, 1)
                topic = self._subs.get(sub)
                if topic is not None:
                    self.messages[topic].append((t_ns, bytes(msg[13:])))

    @property
    def topics(self) -> set[str]:
        return {ch["topic"] for ch in self.channels.values()}

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
