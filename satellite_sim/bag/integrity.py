"""Whether a bag's files are whole: the MCAP structure, every chunk's CRC, the indexes and the message counts.

:func:`verify_bag` walks each MCAP file record by record (opcode and length, by hand: a few thousand records
outside the chunks), parses the small records with the ``mcap`` library's record classes, decompresses every
chunk and checks its CRC-32, and checks each chunk's messages against its message indexes at once with numpy
(the indexed records must tile the chunk exactly; a chunk that also holds other records is walked record by
record). It then holds the summary (footer, summary CRC, chunk indexes, statistics) against what the data
section holds, and the per-topic counts of ``metadata.yaml`` against the messages found. Each problem is a
:class:`Damage`: what is wrong, where (file, byte offset, chunk), which messages are lost (time range, topics,
count) and what to do. Readers call :func:`require_whole`, which raises :class:`DamagedBagError` unless told to
read what is whole.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, ChunkIndex, Footer, Schema, Statistics, SummaryOffset

from satellite_sim.bag.metadata import MCAP_MAGIC, METADATA_FILE, NS, _load_metadata, _mcap_files
from satellite_sim.bag.records import (
    CHUNK_FIXED,
    CHUNK_MIN,
    DATA_AT,
    INDEX_HEAD,
    MESSAGE_CHANNEL,
    MESSAGE_FIXED,
    RECORD_HEAD,
    U64,
    ChunkHeader,
    chunk_header,
    chunk_records,
    message_heads,
    message_records,
)

REINDEX = "space-robot reindex --force BAG"
"""What rebuilds a damaged bag's summary and metadata.yaml from its whole chunks."""

_KNOWN_OPCODES = {int(op) for op in Opcode}


@dataclass(frozen=True)
class Damage:
    """One problem of a bag's files, from :func:`verify_bag`.

    ``kind``: ``not_mcap`` (no magic at the start), ``truncated`` (the file lost its end: no footer, or a cut
    record), ``incomplete`` (the same, in a bag without ``metadata.yaml``: a writer that did not finish),
    ``corrupt_chunk`` (a chunk whose CRC, compression or records are wrong), ``corrupt_record`` (the records stop
    making sense at an offset), ``summary`` (footer, summary CRC, chunk indexes or statistics do not match the
    data) and ``count_mismatch`` (``metadata.yaml`` counts other messages than the data holds). ``offset``: the
    byte offset in ``file`` (-1: none); ``chunk``: the chunk's ordinal in the file (-1: none); ``start_ns`` /
    ``end_ns``: the log times of the messages lost (0, 0: none or not known); ``topics``: the topics they are of;
    ``lost``: how many (-1: not known).
    """

    kind: str
    file: str
    offset: int
    chunk: int
    start_ns: int
    end_ns: int
    topics: tuple[str, ...]
    lost: int
    detail: str
    remedy: str

    def __str__(self) -> str:
        """One line: what, where, what is lost, what to do."""
        where = Path(self.file).name + (f" at byte {self.offset}" if self.offset >= 0 else "") + \
            (f", chunk {self.chunk}" if self.chunk >= 0 else "")
        lost = ""
        if self.lost > 0 or self.topics:
            count = f"{self.lost} message(s)" if self.lost > 0 else "messages"
            span = f" {self.start_ns / NS:.3f}..{self.end_ns / NS:.3f} s" if self.end_ns else ""
            lost = f"; lost: {count}{span} of {', '.join(self.topics) or 'unknown topics'}"
        elif self.lost == 0:
            lost = "; no message lost"
        return f"{where}: {self.detail}{lost}; {self.remedy}"


@dataclass
class ChunkRecord:
    """A chunk of the data section: where it is, its header, and (once checked) its messages per channel."""

    ordinal: int
    offset: int
    length: int
    header: ChunkHeader  # (its records_at: an offset in the file)
    counts: dict[int, int] = field(default_factory=dict)
    indexes: dict[int, int] = field(default_factory=dict)  # channel -> offset of its message index record
    index_counts: dict[int, int] = field(default_factory=dict)  # channel -> messages its index lists
    log_times: dict[int, Any] | None = None  # channel -> its messages' log times, where the indexes checked
    error: str = ""

    @property
    def start_ns(self) -> int:
        """The log time of its first message, as its header says."""
        return self.header.start_ns

    @property
    def end_ns(self) -> int:
        """The log time of its last message, as its header says."""
        return self.header.end_ns

    @property
    def compression(self) -> str:
        """``""`` (none), ``zstd`` or ``lz4``."""
        return self.header.compression

    @property
    def uncompressed_size(self) -> int:
        """The bytes of its records, uncompressed, as its header says."""
        return self.header.uncompressed_size


@dataclass
class FileReport:
    """What :func:`verify_file` found in one MCAP file."""

    path: Path
    size: int
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    chunks: list[ChunkRecord] = field(default_factory=list)
    loose_counts: dict[int, int] = field(default_factory=dict)  # messages outside chunks, per channel
    data_end: int = -1  # offset of the DataEnd record (-1: not reached)
    footer: Footer | None = None
    damage: list[Damage] = field(default_factory=list)

    def log_times(self) -> dict[str, Any] | None:
        """Each topic's log times (ns, int64, any order) in the whole chunks, from their checked message indexes.

        None where a whole chunk's messages were counted without its indexes, or messages lie outside chunks.
        """
        if self.loose_counts or any(c.log_times is None for c in self.good_chunks):
            return None
        parts: dict[str, list[Any]] = {}
        for c in self.good_chunks:
            for cid, times in (c.log_times or {}).items():
                topic = self.channels[cid].topic if cid in self.channels else f"(channel {cid})"
                parts.setdefault(topic, []).append(times)
        return {topic: np.concatenate(ts) for topic, ts in parts.items()}

    @property
    def good_chunks(self) -> list[ChunkRecord]:
        """The chunks whose CRC and records check."""
        return [c for c in self.chunks if not c.error]

    def counts(self) -> dict[str, int]:
        """Messages per topic in the whole chunks (and outside chunks)."""
        out: dict[str, int] = {ch.topic: 0 for ch in self.channels.values()}
        for c in self.good_chunks:
            for cid, n in c.counts.items():
                topic = self.channels[cid].topic if cid in self.channels else f"(channel {cid})"
                out[topic] = out.get(topic, 0) + n
        for cid, n in self.loose_counts.items():
            topic = self.channels[cid].topic if cid in self.channels else f"(channel {cid})"
            out[topic] = out.get(topic, 0) + n
        return out


def _parse(cls: Any, body: Any) -> Any:
    return cls.read(ReadDataStream(io.BytesIO(bytes(body))))


def _chunk_message_counts(records: Any, indexes: Mapping[int, Any]) -> dict[int, int]:
    """Messages per channel of a chunk's records (``bytes``), checked against its message indexes.

    ``indexes``: channel -> ``(log_time, offset)`` pairs (an n x 2 uint64 array). The indexed records must be
    messages of their channel at their log time that tile the records exactly (numpy, at once); otherwise the
    records are walked one by one (a chunk holding schemas or channels too) and their count is returned if they
    parse. ValueError if they do not, or if an indexed message is not there.
    """
    size = len(records)
    parts = [(cid, pairs) for cid, pairs in indexes.items() if len(pairs)]
    if parts and size and _tiled(np.frombuffer(records, dtype=np.uint8),
                                 np.concatenate([p[:, 1] for _, p in parts]).astype(np.int64),
                                 np.concatenate([p[:, 0] for _, p in parts]),
                                 np.concatenate([np.full(len(p), cid, np.uint16) for cid, p in parts]),
                                 np.zeros(1, dtype=np.int64)):
        return {cid: len(p) for cid, p in parts}
    counts: dict[int, int] = {}
    positions: dict[int, set[int]] = {}
    for pos, cid, *_ in message_records(records, 0, size, _KNOWN_OPCODES):
        counts[cid] = counts.get(cid, 0) + 1
        positions.setdefault(cid, set()).add(pos)
    for cid, pairs in indexes.items():
        if not positions.get(cid, set()).issuperset(pairs[:, 1].tolist()):
            raise ValueError(f"the message index of channel {cid} names records that are not its messages")
    return counts


_BATCH_BYTES = 16 << 20
"""Decompressed chunk records checked against their message indexes at once (:class:`_Batch`)."""


class _Batch:
    """Chunks whose CRC checked, their records to be held against their message indexes together.

    One numpy pass over many chunks: their records concatenated, every indexed message's offset shifted by its
    chunk's place. The indexed records tile each chunk exactly if they tile the concatenation and each chunk
    starts with one; if the batch does not check, each chunk is checked alone (:func:`_chunk_message_counts`).
    """

    def __init__(self) -> None:
        self.items: list[tuple[ChunkRecord, bytes, dict[int, Any]]] = []
        self.size = 0

    def add(self, c: ChunkRecord, records: bytes, indexes: dict[int, Any]) -> None:
        self.items.append((c, records, indexes))
        self.size += len(records)
        if self.size >= _BATCH_BYTES:
            self.check()

    def check(self) -> None:
        items, self.items, self.size = self.items, [], 0
        if not items:
            return
        if all(indexes and len(records) for _, records, indexes in items):
            buf = np.frombuffer(b"".join(records for _, records, _ in items), dtype=np.uint8)
            bases = np.cumsum([0] + [len(records) for _, records, _ in items])
            pairs = [p for _, _, indexes in items for p in indexes.values()]
            lens = [len(p) for p in pairs]
            part_base = [base for (_, _, indexes), base in zip(items, bases[:-1].tolist(), strict=True)
                         for _ in indexes]
            part_cid = [cid for _, _, indexes in items for cid in indexes]
            both = np.concatenate(pairs)
            at = both[:, 1].astype(np.int64) + np.repeat(np.array(part_base, dtype=np.int64), lens)
            if _tiled(buf, at, both[:, 0], np.repeat(np.array(part_cid, dtype=np.uint16), lens), bases[:-1]):
                for c, _, indexes in items:
                    c.counts = {cid: len(pairs) for cid, pairs in indexes.items() if len(pairs)}
                    c.log_times = {cid: pairs[:, 0].astype(np.int64) for cid, pairs in indexes.items()}
                return
        for c, records, indexes in items:
            try:
                c.counts = _chunk_message_counts(records, indexes)
                if c.counts == {cid: len(pairs) for cid, pairs in indexes.items() if len(pairs)}:
                    c.log_times = {cid: pairs[:, 0].astype(np.int64) for cid, pairs in indexes.items()}
            except ValueError as exc:
                c.error = str(exc)


def _tiled(buf: Any, at: Any, times: Any, cids: Any, starts: Any) -> bool:
    """Whether the records at offsets ``at`` of ``buf`` are messages that tile it exactly.

    Each of channel ``cids`` at log time ``times`` (their message index's), and each offset of ``starts`` (where
    the chunks begin) beginning one.
    """
    size = buf.size
    order = np.argsort(at, kind="stable")
    at, times, cids = at[order], times[order], cids[order]
    if not at.size or at[0] != 0 or at[-1] + DATA_AT > size:
        return False
    ops, lengths, channels, log_t = message_heads(buf, at)
    lengths = lengths.astype(np.int64)
    ends = at + RECORD_HEAD.size + lengths
    first = np.minimum(np.searchsorted(at, starts), at.size - 1)  # (at is sorted)
    return bool((at[first] == starts).all() and (ops == Opcode.MESSAGE).all() and (channels == cids).all()
                and (log_t == times).all() and (lengths >= MESSAGE_FIXED).all() and (ends[:-1] == at[1:]).all()
                and ends[-1] == size)


def _check_chunk(mm: Any, c: ChunkRecord, indexes: dict[int, Any], batch: _Batch) -> None:
    """Decompress chunk ``c`` and check its CRC (``c.error`` if not), then its records in ``batch``."""
    if c.error:
        return
    try:
        records, _, _ = chunk_records(mm, c.header, check=True)
    except ValueError as exc:
        c.error = str(exc)
        return
    batch.add(c, records, indexes)


def _records(mm: Any, pos: int, end: int) -> Iterator[tuple[int, int, int]]:
    """``(offset, opcode, length)`` of the records from ``pos`` to ``end``.

    Where a record does not fit (cut, or bytes that are no record), an item with opcode -1 at its offset, then,
    if a plausible chunk record follows, ``(offset, -2, skipped bytes)`` and the records from that chunk on.
    """
    while pos < end:
        op, length = RECORD_HEAD.unpack_from(mm, pos) if pos + RECORD_HEAD.size <= end else (-1, 0)
        if op < 0 or pos + 9 + length > end or op not in _KNOWN_OPCODES:
            yield pos, -1, length
            nxt = _next_chunk(mm, pos + 1, end)
            if nxt < 0:
                return
            yield nxt, -2, nxt - pos
            pos = nxt
            continue
        yield pos, op, length
        pos += 9 + length


def _next_chunk(mm: Any, pos: int, end: int) -> int:
    """The offset of the next byte from ``pos`` that starts a plausible chunk record (-1: none)."""
    while True:
        pos = mm.find(b"\x06", pos, end)
        if pos < 0 or pos + CHUNK_MIN > end:
            return -1
        _, length = RECORD_HEAD.unpack_from(mm, pos)
        start, stop, usize, _, clen = CHUNK_FIXED.unpack_from(mm, pos + RECORD_HEAD.size)
        name_at = pos + RECORD_HEAD.size + CHUNK_FIXED.size
        if (pos + 9 + length <= end and clen <= 4 and start <= stop
                and bytes(mm[name_at:name_at + clen]) in (b"", b"zstd", b"lz4")
                and name_at + clen + 8 <= pos + 9 + length
                and U64.unpack_from(mm, name_at + clen)[0] == pos + 9 + length - name_at - clen - 8
                and usize < 1 << 34):
            return pos
        pos += 1


def verify_file(path: Path, finished: bool = True) -> FileReport:
    """The records, chunks and summary of one MCAP file, and what is wrong with them.

    ``finished``: the bag claims to be whole (it has a ``metadata.yaml``): a missing end is ``truncated``, else
    ``incomplete`` (a writer that did not finish: ``space-robot reindex BAG``).
    """
    import mmap

    size = path.stat().st_size
    report = FileReport(path, size)
    name = str(path)
    cut_kind, cut_remedy = ("truncated", REINDEX) if finished else \
        ("incomplete", "the writer did not finish (killed?): `space-robot reindex BAG` rewrites it from its whole "
                       "chunks")
    with open(path, "rb") as fh:
        if size < len(MCAP_MAGIC) or fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            report.damage.append(Damage("not_mcap", name, 0, -1, 0, 0, (), -1,
                                        "does not start with the MCAP magic: not an MCAP file", "nothing to recover"))
            return report
        mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
    try:
        _walk(mm, report, cut_kind, cut_remedy)
    finally:
        mm.close()
    return report


def _walk(mm: Any, report: FileReport, cut_kind: str, cut_remedy: str) -> None:
    name, size = str(report.path), report.size
    summary_cis: list[ChunkIndex] = []
    statistics: Statistics | None = None
    pending: ChunkRecord | None = None
    pending_idx: dict[int, Any] = {}

    batch = _Batch()

    def settle() -> None:
        nonlocal pending, pending_idx
        if pending is not None:
            _check_chunk(mm, pending, pending_idx, batch)
        pending, pending_idx = None, {}

    footer_at = -1
    data_crc = 0
    offsets: list[SummaryOffset] = []
    skipped: list[tuple[int, int, int]] = []  # (from, to, the chunk ordinal after): bytes no record parsed in
    for pos, op, length in _records(mm, len(MCAP_MAGIC), size):
        body = memoryview(mm)[pos + 9:pos + 9 + length] if op >= 0 else None
        try:
            if op != Opcode.MESSAGE_INDEX:
                settle()
            if op == -1:
                cut = pos + 9 + length > size and mm[pos] in _KNOWN_OPCODES
                record = Opcode(mm[pos]).name.lower() if cut else ""
                what = f"the file ends inside a {record} record of {9 + length} bytes ({size - pos} there)" if cut \
                    else f"no record at this offset (opcode {mm[pos]:#x})"
                ordinal = len(report.chunks) if cut and mm[pos] == Opcode.CHUNK else -1
                report.damage.append(Damage(cut_kind, name, pos, ordinal, 0, 0, (), -1, what, cut_remedy) if cut else
                                     Damage("corrupt_record", name, pos, -1, 0, 0, (), -1, what, REINDEX))
                continue
            if op == -2:  # the walk goes on at a chunk past bytes that are no record
                skipped.append((pos - length, pos, len(report.chunks)))
                continue
            if op == Opcode.CHUNK:
                header = chunk_header(mm, pos, pos + 9 + length)
                pending = ChunkRecord(len(report.chunks), pos, 9 + length, header)
                if header.records_len != header.room:
                    pending.error = f"its records' length {header.records_len} does not fit the chunk record"
                report.chunks.append(pending)
            elif op == Opcode.MESSAGE_INDEX:
                _, _, cid, nbytes = INDEX_HEAD.unpack_from(mm, pos)
                if pending is not None and nbytes % 16 == 0 and 6 + nbytes == length:
                    pending_idx[cid] = np.frombuffer(mm, dtype="<u8", count=nbytes // 8,
                                                     offset=pos + INDEX_HEAD.size).reshape(-1, 2)
                    pending.indexes[cid] = pos
                    pending.index_counts[cid] = nbytes // 16
            elif op == Opcode.SCHEMA:
                sch = _parse(Schema, body)
                report.schemas.setdefault(sch.id, sch)
            elif op == Opcode.CHANNEL:
                ch = _parse(Channel, body)
                report.channels.setdefault(ch.id, ch)
            elif op == Opcode.MESSAGE and report.data_end < 0:
                _, _, cid = MESSAGE_CHANNEL.unpack_from(mm, pos)
                report.loose_counts[cid] = report.loose_counts.get(cid, 0) + 1
            elif op == Opcode.DATA_END:
                report.data_end = pos
                if length >= 4:
                    (data_crc,) = struct.unpack_from("<I", mm, pos + 9)
            elif op == Opcode.CHUNK_INDEX:
                summary_cis.append(_parse(ChunkIndex, body))
            elif op == Opcode.STATISTICS:
                statistics = _parse(Statistics, body)
            elif op == Opcode.SUMMARY_OFFSET:
                offsets.append(_parse(SummaryOffset, body))
            elif op == Opcode.FOOTER:
                report.footer = _parse(Footer, body)
                footer_at = pos
                break
        except (McapError, ValueError, struct.error, EOFError, IndexError) as exc:
            report.damage.append(Damage("corrupt_record", name, pos, -1, 0, 0, (), -1,
                                        f"a record (opcode {op:#x}) does not parse: {exc}", REINDEX))
            break
        finally:
            if body is not None:
                body.release()
    settle()
    batch.check()
    if data_crc and report.data_end >= 0:
        view = memoryview(mm)[:report.data_end]
        crc = zlib.crc32(view)
        view.release()
        if crc != data_crc:
            report.damage.append(Damage("corrupt_record", name, 0, -1, 0, 0, (), -1,
                                        f"the data section's CRC-32 is {crc:#010x}, its DataEnd record says "
                                        f"{data_crc:#010x}", REINDEX))
    for c in report.chunks:
        if c.error:
            topics = tuple(sorted({report.channels[cid].topic for cid in c.indexes if cid in report.channels}))
            lost = sum(c.index_counts.values()) if c.index_counts else -1
            report.damage.append(Damage("corrupt_chunk", name, c.offset, c.ordinal, c.start_ns, c.end_ns, topics,
                                        lost, f"{c.compression or 'uncompressed'} chunk of {c.length} bytes is "
                                        f"corrupt: {c.error}", REINDEX))
    for k, d in enumerate(report.damage):
        if d.kind == "corrupt_record":  # what lies between the chunks on either side is lost
            before = [c for c in report.chunks if c.offset < d.offset]
            after = [c for c in report.chunks if c.offset > d.offset]
            lo = before[-1].end_ns if before else 0
            hi = after[0].start_ns if after else max((c.end_ns for c in report.chunks), default=0)
            resumed = next((f"; the records resume at byte {b}" for a, b, _ in skipped if a == d.offset), "")
            report.damage[k] = Damage(d.kind, d.file, d.offset, d.chunk, lo, max(lo, hi), d.topics, d.lost,
                                      d.detail + resumed, d.remedy)
    if report.footer is None:
        if not any(d.kind in (cut_kind, "corrupt_record") for d in report.damage):
            report.damage.append(Damage(cut_kind, name, size, -1, 0, 0, (), -1,
                                        "the file ends without a footer", cut_remedy))
        return
    _check_summary(mm, report, footer_at, summary_cis, statistics, offsets)


def _check_summary(mm: Any, report: FileReport, footer_at: int, summary_cis: list[ChunkIndex],
                   statistics: Statistics | None, offsets: list[SummaryOffset]) -> None:
    """Footer, end magic, summary CRC, summary offsets, chunk indexes and statistics against the data section."""
    name, size = str(report.path), report.size
    footer = report.footer
    assert footer is not None

    def bad(detail: str, offset: int) -> None:
        report.damage.append(Damage("summary", name, offset, -1, 0, 0, (), 0, detail, REINDEX))

    if footer_at + 9 + 20 + len(MCAP_MAGIC) != size or bytes(mm[size - len(MCAP_MAGIC):]) != MCAP_MAGIC:
        bad("the footer is not followed by the closing MCAP magic at the end of the file", footer_at)
    if footer.summary_start == 0:
        bad("the footer names no summary section (readers cannot index the file)", footer_at)
        return
    if not report.data_end < footer.summary_start <= footer_at:
        bad(f"the footer's summary start {footer.summary_start} is not after the data section's end", footer_at)
        return
    if footer.summary_crc:
        crc = zlib.crc32(mm[footer.summary_start:footer_at + 9 + 16])
        if crc != footer.summary_crc:
            bad(f"the summary's CRC-32 is {crc:#010x}, the footer says {footer.summary_crc:#010x}",
                footer.summary_start)
    for so in offsets:
        if not (footer.summary_start <= so.group_start and so.group_start + so.group_length
                <= (footer.summary_offset_start or footer_at)) or \
                (so.group_length and mm[so.group_start] != so.group_opcode):  # (an empty group: nothing there)
            bad(f"a summary offset names a group of opcode {so.group_opcode:#x} at byte {so.group_start} that is "
                "not there", footer.summary_offset_start)
    by_offset = {c.offset: c for c in report.chunks}
    indexed = set()
    for ci in summary_cis:
        c = by_offset.get(ci.chunk_start_offset)
        if c is None:
            bad(f"a chunk index names a chunk at byte {ci.chunk_start_offset}, where there is none",
                ci.chunk_start_offset)
            continue
        indexed.add(c.offset)
        if (ci.chunk_length, ci.message_start_time, ci.message_end_time, ci.compression, ci.uncompressed_size) != \
                (c.length, c.start_ns, c.end_ns, c.compression, c.uncompressed_size) or \
                ci.message_index_offsets != c.indexes:
            bad(f"the chunk index of chunk {c.ordinal} (byte {c.offset}) does not match the chunk or its message "
                "indexes", ci.chunk_start_offset)
    for c in report.chunks:
        if c.offset not in indexed:
            bad(f"chunk {c.ordinal} (byte {c.offset}) is in no chunk index: indexed readers skip its messages",
                c.offset)
    if statistics is None:
        bad("the summary has no statistics record", footer.summary_start)
        return
    counts: dict[int, int] = dict(report.loose_counts)
    for c in report.good_chunks:
        for cid, n in c.counts.items():
            counts[cid] = counts.get(cid, 0) + n
    if not any(c.error for c in report.chunks):
        if statistics.message_count != sum(counts.values()) or \
                {k: v for k, v in statistics.channel_message_counts.items() if v} != \
                {k: v for k, v in counts.items() if v}:
            bad(f"the summary's statistics count {statistics.message_count} messages, the data holds "
                f"{sum(counts.values())}", footer.summary_start)
        if statistics.chunk_count != len(report.chunks):
            bad(f"the summary's statistics count {statistics.chunk_count} chunks, the data holds "
                f"{len(report.chunks)}", footer.summary_start)


@dataclass
class BagReport:
    """What :func:`verify_bag` found: each file's :class:`FileReport` and every :class:`Damage`."""

    path: Path
    files: list[FileReport]
    damage: list[Damage]
    counts: dict[str, int]
    """Messages per topic in the whole chunks of all files."""

    def log_times(self) -> dict[str, Any] | None:
        """Each topic's log times in the whole chunks of all files (:meth:`FileReport.log_times`), or None."""
        out: dict[str, list[Any]] = {}
        for r in self.files:
            times = r.log_times()
            if times is None:
                return None
            for topic, ts in times.items():
                out.setdefault(topic, []).append(ts)
        return {topic: np.concatenate(ts) for topic, ts in out.items()}

    @property
    def whole(self) -> bool:
        """Nothing is wrong (a writer that did not finish is not whole either)."""
        return not self.damage

    def message(self) -> str:
        """The damage, one line each, for an error or a warning."""
        return f"{self.path}: the bag is damaged:\n" + "\n".join(f"  {d}" for d in self.damage)

    def as_dict(self) -> dict[str, Any]:
        """For ``summary.json``: each damage as text and as fields."""
        return {"damaged": bool(self.damage), "damage": [
            {"kind": d.kind, "file": d.file, "offset": d.offset, "chunk": d.chunk, "start_ns": d.start_ns,
             "end_ns": d.end_ns, "topics": list(d.topics), "lost": d.lost, "text": str(d)} for d in self.damage]}


def verify_bag(path: str | os.PathLike[str]) -> BagReport:
    """Every MCAP file of a bag checked (:func:`verify_file`), and ``metadata.yaml``'s counts against the data.

    Where a file lost its end, the messages ``metadata.yaml`` counts but the file no longer holds are the lost
    ones: their topics, number, and time range (from the last whole chunk's end to the bag's end) are named.
    ValueError for a path that is no bag (:func:`satellite_sim.bag.metadata._mcap_files`).
    """
    p = Path(path)
    meta_path = p / METADATA_FILE if p.is_dir() else None
    finished = meta_path is not None and meta_path.is_file()
    reports = [verify_file(f, finished) for f in _mcap_files(p)]
    counts: dict[str, int] = {}
    for r in reports:
        for topic, n in r.counts().items():
            counts[topic] = counts.get(topic, 0) + n
    damage = [d for r in reports for d in r.damage]
    if finished and not any(d.kind == "not_mcap" for d in damage):
        assert meta_path is not None
        meta = _load_metadata(meta_path)
        expected = {t["topic_metadata"]["name"]: int(t["message_count"])
                    for t in meta.get("topics_with_message_count", [])}
        end_ns = int(meta["starting_time"]["nanoseconds_since_epoch"]) + int(meta["duration"]["nanoseconds"])
        short = {t: n - counts.get(t, 0) for t, n in expected.items() if n > counts.get(t, 0)}
        extra = {t: counts.get(t, 0) - expected.get(t, 0) for t in counts if counts[t] > expected.get(t, 0)}
        explained = 0
        for k, d in enumerate(damage):
            if d.kind == "truncated" and short:
                whole_end = max((c.end_ns for r in reports if str(r.path) == d.file for c in r.good_chunks
                                 if c.offset < d.offset), default=0)
                lost = sum(short.values()) - explained
                damage[k] = Damage(d.kind, d.file, d.offset, d.chunk, whole_end, max(whole_end, end_ns),
                                   tuple(sorted(short)), lost, d.detail, d.remedy)
                explained += lost
            elif d.kind == "truncated":
                damage[k] = Damage(d.kind, d.file, d.offset, d.chunk, 0, 0, (), 0, d.detail, d.remedy)
            elif d.kind == "corrupt_chunk" and d.lost > 0:
                explained += d.lost
        unexplained = sum(short.values()) - explained
        if unexplained or extra:
            parts = [f"{t} {expected.get(t, 0)} in metadata.yaml, {counts.get(t, 0)} in the data"
                     for t in sorted({*short, *extra})]
            damage.append(Damage("count_mismatch", str(meta_path), -1, -1, 0, 0, tuple(sorted(short)),
                                 max(unexplained, -1) if short else -1,
                                 "the message counts differ: " + "; ".join(parts),
                                 REINDEX if short else "the data holds messages metadata.yaml does not count: "
                                 f"{REINDEX} rewrites metadata.yaml from the data"))
    return BagReport(p, reports, damage, counts)


class DamagedBagError(ValueError):
    """A bag :func:`require_whole` refuses: its message names every damage and what to do."""

    def __init__(self, report: BagReport) -> None:
        super().__init__(report.message() + "\n(read what is whole with --allow-damaged)")
        self.report = report


def refused(report: BagReport) -> bool:
    """Whether readers refuse the bag: any damage but ``incomplete``.

    A bag whose writer did not finish (no ``metadata.yaml``, the file ends early) claims to be no more than what
    it holds, and is read with a warning; every other damage is refused.
    """
    return any(d.kind != "incomplete" for d in report.damage)


_VERIFIED: dict[tuple[Any, ...], BagReport] = {}
_VERIFIED_MAX = 8


def require_whole(path: str | os.PathLike[str], allow_damaged: bool = False) -> BagReport:
    """:func:`verify_bag`; :class:`DamagedBagError` if it is :func:`refused`, unless ``allow_damaged``.

    The report is remembered while the bag's files keep their size and modification time, so the readers of one
    bag (a run's summary, then its figures) verify it once.
    """
    p = Path(path)
    files = [*_mcap_files(p), *([p / METADATA_FILE] if p.is_dir() and (p / METADATA_FILE).is_file() else [])]
    key = (str(p.resolve()), *((str(f), st.st_size, st.st_mtime_ns) for f in files for st in [f.stat()]))
    report = _VERIFIED.get(key)
    if report is None:
        report = verify_bag(p)
        if len(_VERIFIED) >= _VERIFIED_MAX:
            _VERIFIED.pop(next(iter(_VERIFIED)))
        _VERIFIED[key] = report
    if not allow_damaged and refused(report):
        raise DamagedBagError(report)
    return report
