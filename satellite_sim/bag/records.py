"""The MCAP records the bag package reads and writes by hand: their byte layouts and the walks of a chunk's records.

One home for the layouts (opcodes, the 9-byte record head, a message record's fixed fields, a chunk record's
and a message index's) and for what reads a chunk: :func:`chunk_header` and :func:`chunk_records` (its header,
its records decompressed), :func:`wanted_messages` (the reader's hot loop: one ``unpack_from`` per record, the
records of unwanted channels skipped by their length), :func:`message_records` (every record checked, every
message's fields: the integrity check, reindex) and :func:`message_heads` (the fixed fields of many message
records at once, numpy). The ``mcap`` library parses the other records (schemas, channels, the summary).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Container, Iterator, Mapping
from typing import Any, NamedTuple

import numpy as np

from satellite_sim.bag.compression import decompress_chunk

OP_MESSAGE, OP_CHUNK, OP_MESSAGE_INDEX = 0x05, 0x06, 0x07

# Every record: opcode u8, then the length u64 of what follows (the "record length" excludes these 9 bytes).
RECORD_HEAD = struct.Struct("<BQ")
U64 = struct.Struct("<Q")

# Message (0x05): channel_id u16, sequence u32, log_time u64, publish_time u64, data (the rest of the record);
# so from the record's start: channel at 9, sequence at 11, log time at 15, publish time at 23, data at 31.
MESSAGE_HEAD = struct.Struct("<BQHIQQ")
MESSAGE_FIXED = MESSAGE_HEAD.size - RECORD_HEAD.size
"""A message record's length without its data (22)."""
MESSAGE_CHANNEL = struct.Struct("<BQH")
"""A message record's head and channel id: what :func:`wanted_messages` reads of every record."""
LOG_TIME_AT = 15
DATA_AT = MESSAGE_HEAD.size

# Chunk (0x06): message_start_time u64, message_end_time u64, uncompressed_size u64, uncompressed_crc u32, the
# compression (u32 length + UTF-8, "" = none), then the records (u64 length + bytes, compressed as named).
CHUNK_FIXED = struct.Struct("<QQQII")
CHUNK_HEAD = struct.Struct("<BQQQQII")
"""A chunk record up to its compression name: :data:`RECORD_HEAD` then :data:`CHUNK_FIXED` (how it is written)."""
CHUNK_MIN = RECORD_HEAD.size + CHUNK_FIXED.size + U64.size
"""The bytes of a chunk record but its compression name and its records (45)."""

# MessageIndex (0x07): channel_id u16, then the (log_time u64, offset u64) pairs (u32 byte length + the pairs).
INDEX_HEAD = struct.Struct("<BQHI")


class ChunkHeader(NamedTuple):
    """A chunk record's fields but its records (:func:`chunk_header`), and where its records are."""

    start_ns: int
    end_ns: int
    uncompressed_size: int
    crc: int
    """CRC-32 of the uncompressed records (0: none)."""
    compression: str
    """``""`` (none), ``zstd`` or ``lz4`` (any other is refused by :func:`chunk_records`)."""
    records_at: int
    """Offset of the (possibly compressed) records in the buffer the header was read from."""
    records_len: int
    """Their length, as the record says."""
    room: int
    """The bytes from ``records_at`` to the end of the chunk record: ``records_len`` if the record is sound."""


def chunk_header(buf: Any, pos: int, end: int) -> ChunkHeader:
    """The header of the chunk record at ``pos`` of ``buf`` (any buffer), the record ending at ``end`` at most.

    ``end`` (at most ``len(buf)``) bounds what is read. ValueError for a record too short for the header, that is
    no chunk record, or whose compression name overruns it; the records' length is not held against the room
    for them here (:attr:`ChunkHeader.room`; :func:`chunk_records` refuses records that overrun).
    """
    if end - pos < CHUNK_MIN:
        raise ValueError("a chunk record too short for its header")
    if buf[pos] != OP_CHUNK:
        raise ValueError(f"no chunk record there (opcode {int(buf[pos]):#x})")
    start_ns, end_ns, usize, crc, clen = CHUNK_FIXED.unpack_from(buf, pos + RECORD_HEAD.size)
    name_at = pos + RECORD_HEAD.size + CHUNK_FIXED.size
    at = name_at + clen  # the records' u64 length
    if at + U64.size > end:
        raise ValueError("a chunk whose compression name overruns it")
    (rlen,) = U64.unpack_from(buf, at)
    compression = bytes(buf[name_at:at]).decode("utf-8", "replace") if clen else ""
    return ChunkHeader(start_ns, end_ns, usize, crc, compression, at + U64.size, rlen, end - at - U64.size)


def chunk_records(buf: Any, header: ChunkHeader, check: bool = False) -> tuple[Any, int, int]:
    """``(records, start, stop)``: where the records of the chunk ``header`` (read from ``buf``) are, decompressed.

    An uncompressed chunk's records are a span of ``buf`` itself; a compressed one's are decompressed
    (:func:`satellite_sim.bag.compression.decompress_chunk`: ``bytes``, 0, their length). ``check``: the
    uncompressed size and the CRC-32 are checked too, and the records are always ``bytes`` of their own. ValueError
    for records that overrun the chunk record, that do not decompress, or (``check``) of the wrong size or CRC.
    """
    at, n = header.records_at, header.records_len
    if n > header.room:
        raise ValueError(f"its records overrun it ({n} bytes, {header.room} there)")
    if not header.compression and not check:
        return buf, at, at + n
    view = memoryview(buf)[at:at + n]
    try:
        records = decompress_chunk(header.compression, view, header.uncompressed_size)
    finally:
        view.release()
    if check and header.crc and zlib.crc32(records) != header.crc:
        raise ValueError(f"CRC-32 {zlib.crc32(records):#010x} of its records, the chunk says {header.crc:#010x}")
    return records, 0, len(records)


def wanted_messages(buf: Any, start: int, stop: int,
                    channels: Mapping[int, tuple[str, str] | None]) -> list[tuple[str, str, int, Any]]:
    """``(topic, msg_type, log_time, data)`` of the wanted messages of the records ``buf[start:stop]``, in order.

    ``channels`` maps a channel id to its ``(topic, msg_type)``, or to None (or not at all) if not wanted; ``data``
    is a slice of ``buf``. The hot loop of every bag read: one ``unpack_from`` per record (the opcode, length and
    channel id), the log time and data read of wanted messages only. ValueError (what :func:`message_records`
    finds wrong) where a record overruns ``stop`` or a wanted message is shorter than its fixed fields.
    """
    out: list[tuple[str, str, int, Any]] = []
    append = out.append
    head = MESSAGE_CHANNEL.unpack_from
    u64 = U64.unpack_from
    get = channels.get
    message, fixed, log_at, data_at = OP_MESSAGE, MESSAGE_FIXED, LOG_TIME_AT, DATA_AT
    pos = start
    try:
        while pos < stop:
            op, length, cid = head(buf, pos)
            nxt = pos + 9 + length
            if op == message:
                ch = get(cid)
                if ch is not None:
                    if length < fixed:
                        break
                    append((ch[0], ch[1], u64(buf, pos + log_at)[0], buf[pos + data_at:nxt]))
            pos = nxt
    except struct.error:
        pos = -1
    if pos != stop:
        raise _walk_error(buf, start, stop)
    return out


def _walk_error(buf: Any, start: int, stop: int) -> ValueError:
    """Why :func:`wanted_messages` stopped in the records ``buf[start:stop]``: what :func:`message_records` says."""
    try:
        for _ in message_records(buf, start, stop):
            pass
    except ValueError as exc:
        return exc
    # (the records fit, but the last is shorter than the channel id read of every record, at the buffer's end)
    return ValueError(f"the last record at the end of the chunk's records ({stop - start} bytes) is too short to read")


def message_records(buf: Any, start: int, stop: int,
                    opcodes: Container[int] | None = None) -> Iterator[tuple[int, int, int, int, int, int]]:
    """``(offset, channel, sequence, log_time, publish_time, end)`` of the message records of ``buf[start:stop]``.

    In record order; ``offset`` is the record's in ``buf``, its data ``buf[offset + DATA_AT:end]``. Every record
    is checked: ValueError (offsets in the text counted from ``start``) where a record's head or the record
    overruns ``stop``, a message is shorter than its fixed fields, or (``opcodes`` given) a record's opcode is
    not one of ``opcodes``.
    """
    head = RECORD_HEAD.unpack_from
    fields = MESSAGE_HEAD.unpack_from
    pos = start
    while pos < stop:
        if pos + RECORD_HEAD.size > stop:
            raise ValueError(f"a record header overruns the chunk's records at {pos - start}")
        op, length = head(buf, pos)
        end = pos + RECORD_HEAD.size + length
        if end > stop or (opcodes is not None and op not in opcodes):
            raise ValueError(f"a record (opcode {op:#x}, {length} bytes) at {pos - start} does not fit the chunk's "
                             "records")
        if op == OP_MESSAGE:
            if length < MESSAGE_FIXED:
                raise ValueError(f"a message record at {pos - start} is shorter than its fixed fields")
            _, _, cid, seq, log_t, pub_t = fields(buf, pos)
            yield pos, cid, seq, log_t, pub_t, end
        pos = end


def message_heads(buf: Any, at: Any) -> tuple[Any, Any, Any, Any]:
    """``(opcode, length, channel, log_time)`` arrays of the message records at offsets ``at`` of ``buf``, at once.

    ``buf``: a uint8 array; every offset must have :data:`DATA_AT` bytes from it (the caller checks). What the
    message indexes are held against (their records' channel and log time, the records' lengths).
    """
    heads = np.lib.stride_tricks.sliding_window_view(buf, DATA_AT)[at]
    return (heads[:, 0], np.ascontiguousarray(heads[:, 1:9]).view("<u8")[:, 0],
            np.ascontiguousarray(heads[:, 9:11]).view("<u2")[:, 0],
            np.ascontiguousarray(heads[:, LOG_TIME_AT:LOG_TIME_AT + 8]).view("<u8")[:, 0])
