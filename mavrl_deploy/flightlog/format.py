"""What a mavrl flight log is made of: the MCAP magic and opcodes, limits, event and setpoint kinds, its error."""

from __future__ import annotations

import struct
from dataclasses import dataclass

MCAP_MAGIC = b"\x89MCAP0\r\n"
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


OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_METADATA, OP_DATA_END = 0x0C, 0x0F
KNOWN_OPCODES = frozenset(range(0x01, 0x10))
RECORD_HEADER = struct.Struct("<BQ")


@dataclass(frozen=True)
class LogProblem:
    """Where and why the reader could not read on; it resumed after corruption where it could."""

    offset: int
    kind: str             # "truncated" or "corrupt"
    detail: str

    def __str__(self) -> str:
        return f"{self.kind} at byte {self.offset}: {self.detail}"
