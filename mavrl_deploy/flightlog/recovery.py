"""Record by record through an MCAP file (no index needed), resuming at the next intact chunk after damage.

`scan_records` yields every readable record (chunks opened) and appends what it could not read to
`problems`; it returns True iff it reached the writer's footer with nothing wrong.
"""

from __future__ import annotations

from collections.abc import Generator
from io import BytesIO

from mavrl_deploy.flightlog.format import (
    KNOWN_OPCODES,
    MAX_CHUNK_BYTES,
    MCAP_MAGIC,
    OP_CHANNEL,
    OP_CHUNK,
    OP_FOOTER,
    OP_MESSAGE,
    OP_METADATA,
    OP_SCHEMA,
    RECORD_HEADER,
    LogProblem,
)


def chunk_records(body: bytes):
    """The records of one Chunk record's body, CRC checked (raises on anything wrong)."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk
    from mcap.stream_reader import breakup_chunk

    chunk = Chunk.read(ReadDataStream(BytesIO(body)))
    if chunk.compression not in ("", "zstd", "lz4"):
        raise ValueError(f"unknown chunk compression {chunk.compression!r}")
    if chunk.uncompressed_size > MAX_CHUNK_BYTES:    # a damaged size field must not allocate gigabytes
        raise ValueError(f"chunk claims {chunk.uncompressed_size} uncompressed bytes")
    return breakup_chunk(chunk, validate_crc=True)


def plausible_chunk(mm, size: int, pos: int) -> bool:
    """A whole, readable Chunk record starts at byte `pos`."""
    if pos + 9 > size:
        return False
    opcode, length = RECORD_HEADER.unpack_from(mm, pos)
    if opcode != OP_CHUNK or length < 36 or pos + 9 + length > size:
        return False
    try:
        chunk_records(mm[pos + 9:pos + 9 + length])
    except Exception:
        return False
    return True


def resync(mm, size: int, start: int) -> int | None:
    """The offset of the next intact chunk at or after `start`, or None."""
    pos = start
    while True:
        pos = mm.find(bytes([OP_CHUNK]), pos)
        if pos < 0:
            return None
        if plausible_chunk(mm, size, pos):
            return pos
        pos += 1


def scan_records(mm, size: int, problems: list[LogProblem]) -> Generator[tuple[int, object], None, bool]:
    """(offset, mcap record) for every readable record of the file in `mm` (`size` bytes), chunks opened;
    what could not be read is appended to `problems`. Returns True iff the footer was reached with
    `problems` empty (the writer finished the file and nothing was wrong)."""
    from mcap.data_stream import ReadDataStream
    from mcap.records import Channel, Message, Metadata, Schema

    pos = len(MCAP_MAGIC)
    while pos < size:
        if pos + 9 > size:
            problems.append(LogProblem(pos, "truncated", f"{size - pos} byte(s) of an unfinished record at the "
                                       "end (the writer stopped mid-write)"))
            return False
        opcode, length = RECORD_HEADER.unpack_from(mm, pos)
        end = pos + 9 + length
        if opcode not in KNOWN_OPCODES:
            nxt = resync(mm, size, pos + 1)
            problems.append(LogProblem(pos, "corrupt", f"unknown record opcode 0x{opcode:02x}; " + (
                f"resumed at the next intact chunk, byte {nxt}" if nxt is not None else "nothing readable after it")))
            if nxt is None:
                return False
            pos = nxt
            continue
        if end > size:
            problems.append(LogProblem(pos, "truncated", f"record 0x{opcode:02x} of {length} bytes ends past "
                                       f"the end of the file ({size} bytes): the writer stopped mid-write"))
            return False
        body = mm[pos + 9:end]
        if opcode == OP_CHUNK:
            try:
                records = chunk_records(body)
            except (Exception, MemoryError) as exc:
                nxt = resync(mm, size, pos + 1)
                problems.append(LogProblem(pos, "corrupt", f"chunk unreadable ({type(exc).__name__}: {exc}); " + (
                    f"resumed at byte {nxt}" if nxt is not None else "nothing readable after it")))
                if nxt is None:
                    return False
                pos = nxt
                continue
            for record in records:
                yield pos, record
        elif opcode in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_METADATA):
            try:
                stream = ReadDataStream(BytesIO(body))
                record = {OP_SCHEMA: Schema.read, OP_CHANNEL: Channel.read, OP_METADATA: Metadata.read}[opcode](
                    stream) if opcode != OP_MESSAGE else Message.read(stream, length)
            except Exception as exc:
                problems.append(LogProblem(pos, "corrupt", f"record 0x{opcode:02x} unreadable: {exc}"))
            else:
                yield pos, record
        elif opcode == OP_FOOTER:
            # The footer is followed by the closing magic and nothing else (MCAP spec, "File Structure").
            tail = bytes(mm[end:size])
            if tail != MCAP_MAGIC:
                what = ("the closing MCAP magic is missing" if not tail.startswith(MCAP_MAGIC) else
                        f"{len(tail) - len(MCAP_MAGIC)} byte(s) of trailing data follow the closing magic")
                problems.append(LogProblem(end, "corrupt", f"after the footer {what}: not the file the "
                                           "writer finished (appended to or damaged)"))
            return not problems
        pos = end
    problems.append(LogProblem(size, "truncated", "the file ends without the MCAP footer: the writer did not "
                               "finish (killed, or still writing); every record before it was read"))
    return False
