"""Replay of a recorded tlog through `TelemetryParser`, with the tlog's receive stamps as our clock."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

from mavrl_deploy.mavlink.parser import TelemetryParser
from mavrl_deploy.mavlink.telemetry import Telemetry
from mavrl_deploy.mavlink.wire import mavutil


def replay_tlog(path: str | Path, target_system: int = 1, target_component: int = 1,
                autopilot: str = "auto") -> Iterator[tuple[str, Telemetry | None, TelemetryParser]]:
    """Feed a tlog (pymavlink's own reader) through `TelemetryParser`, with the tlog's receive
    stamps as our clock. Yields (message type, snapshot if the message changed it, parser)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such tlog")
    conn = mavutil.mavlink_connection(str(path), robust_parsing=True)
    parser = TelemetryParser(target_system, target_component, autopilot)
    try:
        while True:
            msg = conn.recv_msg()
            if msg is None:
                break
            changed = parser.handle(msg, float(getattr(msg, "_timestamp", 0.0)))
            yield msg.get_type(), (parser.snapshot() if changed else None), parser
    finally:
        conn.close()
