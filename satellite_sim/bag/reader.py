"""Reading bags: messages raw or deserialised, and numeric tables, from finished bags and from killed writers' bags.

Raw reads of a finished bag walk the chunk records themselves (:mod:`satellite_sim.bag.records`) through the
summary's chunk indexes, about 1 us per message instead of 10-20 us through ``mcap.reader``
(``bench/bag_reader.py``); decoded reads take the same walk and decode what it yields; compressed chunks (zstd,
lz4) are decompressed first. A bag whose writer did not finish is read by scanning the file for complete chunks.
``test/test_bag_reader.py`` checks the fast walk against ``mcap.reader``, message for message.
"""

from __future__ import annotations

import bisect
import collections
import contextlib
import io
import operator
import os
import struct
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Message,
    Schema,
)
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap_ros2.decoder import DecoderFactory

from satellite_sim.bag.metadata import _mcap_files
from satellite_sim.bag.records import (
    CHUNK_FIXED,
    DATA_AT,
    INDEX_HEAD,
    MESSAGE_FIXED,
    OP_CHUNK,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    RECORD_HEAD,
    chunk_header,
    chunk_records,
    message_heads,
    wanted_messages,
)


@dataclass
class _Scan:
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    times: dict[int, list[int]] = field(default_factory=dict)
    complete: bool = False  # reached the footer
    error: str = ""


def _iter_records_robust(f: io.BufferedReader, scan: _Scan) -> Iterator[Any]:
    """Records of an MCAP stream in file order, stopping quietly at a truncated or corrupt tail."""
    reader = StreamReader(f, skip_magic=False, emit_chunks=True, validate_crcs=False)
    try:
        for rec in reader.records:
            if isinstance(rec, Chunk):
                try:
                    records = breakup_chunk(rec, validate_crc=True)
                except (McapError, EOFError, ValueError, struct.error) as exc:
                    scan.error = f"corrupt chunk ({type(exc).__name__}): {exc}"
                    return
                yield from records
                continue
            yield rec
            if isinstance(rec, Footer):
                scan.complete = True
    except (McapError, EOFError, ValueError, struct.error, IndexError) as exc:
        scan.error = f"file ends early ({type(exc).__name__}): the writer did not finish"


def _scan_messages(mcap_path: Path, scan: _Scan) -> Iterator[Message]:
    with open(mcap_path, "rb") as f:
        for rec in _iter_records_robust(f, scan):
            if isinstance(rec, Schema):
                scan.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                scan.channels[rec.id] = rec
            elif isinstance(rec, Message):
                yield rec
            elif isinstance(rec, DataEnd):
                return  # the summary section repeats schemas/channels only


def _summary(mcap_path: Path) -> tuple[Any, dict[str, dict[str, str]]] | None:
    """(summary, metadata records) from an MCAP file with a footer, or None if it has none."""
    from mcap.reader import make_reader

    try:
        with open(mcap_path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            if summary is None or summary.statistics is None:
                return None
            metas = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            return summary, metas
    except (McapError, EOFError, ValueError, struct.error, OSError):
        return None


def read_messages(path: str | os.PathLike[str], topics: Iterable[str] | None = None, raw: bool = False,
                  log_time_order: bool = True) -> Iterator[tuple[str, str, int, Any]]:
    """Yield ``(topic, msg_type, log_time_ns, message)`` for the messages of a bag (folder or .mcap file).

    ``message`` is the raw CDR ``bytes`` if ``raw``, else the message decoded from the bag's own ``ros2msg``
    schema by ``mcap_ros2`` (its ``DecoderFactory``: an object with the message's fields, no ROS install needed).
    Finished bags are read through the MCAP indexes (in log time order if ``log_time_order``, ties in file order;
    else in file order); bags of a killed writer are scanned, in file order, up to the last complete chunk.

    Reads of a finished bag take the fast path (:func:`_iter_raw_indexed`; the module docstring says why): the
    summary's chunk indexes locate the chunks, each chunk's records (decompressed if need be) are walked with
    ``struct`` (records of unwanted channels skipped by their length). It yields exactly what
    ``mcap.reader.make_reader(f).iter_messages(topics, log_time_order)`` yields, in the same order
    (test/test_bag_reader.py), raw or decoded. A few messages of one topic spread over a whole bag cost little that
    way, where ``mcap.reader`` parses every record of every chunk they are in.
    """
    return _read_messages(path, topics, raw, log_time_order, fast=True)


def _read_messages(path: str | os.PathLike[str], topics: Iterable[str] | None, raw: bool, log_time_order: bool,
                   fast: bool) -> Iterator[tuple[str, str, int, Any]]:
    """:func:`read_messages`; ``fast=False`` reads finished bags through ``mcap.reader`` only (the reference)."""
    wanted = set(topics) if topics is not None else None
    decoders: dict[str, Any] = {}

    factory = DecoderFactory()

    def decode(mtype: str, schema: Schema | None, data: bytes) -> Any:
        if raw:
            return data
        fn = decoders.get(mtype)
        if fn is None:
            if schema is None:
                raise ValueError(f"no schema for {mtype} in the bag: it cannot be decoded")
            fn = factory.decoder_for("cdr", schema)
            if fn is None:
                raise ValueError(f"the schema of {mtype} is not ros2msg: it cannot be decoded")
            decoders[mtype] = fn
        return fn(data)

    for f in _mcap_files(Path(path)):
        found = _summary(f)
        if found is not None:
            summary = found[0]
            if fast and summary.chunk_indexes:
                if raw:
                    yield from _iter_raw_indexed(f, summary, wanted, log_time_order)
                else:  # the same walk, each message decoded (mcap.reader's would parse every record in Python)
                    by_type = {sc.name: sc for sc in summary.schemas.values()}
                    for topic, mtype, t, data in _iter_raw_indexed(f, summary, wanted, log_time_order):
                        yield topic, mtype, t, decode(mtype, by_type.get(mtype), data)
                continue
            from mcap.reader import make_reader

            with open(f, "rb") as fh:
                reader = make_reader(fh)
                for schema, channel, message in reader.iter_messages(
                        topics=list(wanted) if wanted is not None else None, log_time_order=log_time_order):
                    mtype = schema.name if schema else ""
                    yield channel.topic, mtype, message.log_time, decode(mtype, schema, message.data)
        else:
            scan = _Scan()
            for message in _scan_messages(f, scan):
                ch = scan.channels.get(message.channel_id)
                if ch is None or (wanted is not None and ch.topic not in wanted):
                    continue
                schema = scan.schemas.get(ch.schema_id)
                mtype = schema.name if schema else ""
                yield ch.topic, mtype, message.log_time, decode(mtype, schema, message.data)


_log_time = operator.itemgetter(2)  # of a (topic, msg_type, log_time, data) item


def _chunk_items(fh: io.BufferedReader, ci: ChunkIndex, channels: Mapping[int, tuple[str, str] | None],
                 path: Path) -> list[tuple[str, str, int, bytes]]:
    """``(topic, msg_type, log_time, data)`` of the wanted messages of one chunk, in record (file) order.

    ``channels`` maps every channel id of the summary to ``(topic, msg_type)``, or to None if not wanted. The
    chunk's records (decompressed if need be) are walked by :func:`satellite_sim.bag.records.wanted_messages`; a
    chunk whose header or records do not parse cleanly is split by ``mcap.stream_reader.breakup_chunk`` (which
    raises on a corrupt chunk, as ``mcap.reader`` does).
    """
    fh.seek(ci.chunk_start_offset)
    blob = fh.read(ci.chunk_length)
    try:
        buf, start, stop = chunk_records(blob, chunk_header(blob, 0, len(blob)))
        return wanted_messages(buf, start, stop, channels)
    except ValueError:
        pass  # let the library judge it
    if len(blob) < 9 or blob[0] != OP_CHUNK:
        raise ValueError(f"{path}: no chunk record at offset {ci.chunk_start_offset} (chunk index is wrong)")
    chunk = Chunk.read(ReadDataStream(io.BytesIO(blob[9:])))
    out: list[tuple[str, str, int, bytes]] = []
    for record in breakup_chunk(chunk, validate_crc=False):
        if isinstance(record, Message):
            ch = channels.get(record.channel_id)
            if ch is not None:
                out.append((ch[0], ch[1], record.log_time, record.data))
    return out


def _iter_raw_indexed(path: Path, summary: Any, wanted: set[str] | None,
                      log_time_order: bool) -> Iterator[tuple[str, str, int, bytes]]:
    """``(topic, msg_type, log_time, data)`` of a finished MCAP file through its chunk indexes (the fast path).

    The same messages in the same order as ``mcap.reader.SeekingReader.iter_messages(topics, log_time_order)``:
    the chunks whose message indexes name a wanted channel (all chunks if there is no topic filter or a chunk
    lists no message index); in log time order the messages sorted by (log_time, chunk offset, position in the
    chunk), else chunk by chunk in summary order, records in file order. ``data`` is ``bytes``.

    Log time order: chunks are read in (message_start_time, offset) order. The messages of every chunk read so
    far that are older than the next chunk's start time can no longer be preceded by anything, so they are
    yielded; the rest wait, as per-chunk segments sorted by log time (stable sorts: ties keep file order). With
    chunks in time order (this writer) that is one chunk's worth of messages in memory; overlapping chunks are
    merged by one stable sort of the segments concatenated in file order.
    """
    channels: dict[int, tuple[str, str] | None] = {}
    for cid, ch in summary.channels.items():
        if wanted is None or ch.topic in wanted:
            schema = summary.schemas.get(ch.schema_id) if ch.schema_id else None
            channels[cid] = (ch.topic, schema.name if schema is not None else "")
        else:
            channels[cid] = None
    cis = [ci for ci in summary.chunk_indexes
           if wanted is None or not ci.message_index_offsets
           or any(channels.get(cid) is not None for cid in ci.message_index_offsets)]
    if wanted is not None and not any(v is not None for v in channels.values()):
        return
    with open(path, "rb") as fh:
        if not log_time_order:
            for ci in cis:
                yield from _chunk_items(fh, ci, channels, path)
            return
        cis.sort(key=lambda c: (c.message_start_time, c.chunk_start_offset))
        segments: list[tuple[int, list[tuple[str, str, int, bytes]]]] = []  # (chunk offset, sorted by log time)
        for k, ci in enumerate(cis):
            items = _chunk_items(fh, ci, channels, path)
            if items:
                items.sort(key=_log_time)  # stable: ties keep record order; about linear if already sorted
                segments.append((ci.chunk_start_offset, items))
            if not segments:
                continue
            if k + 1 == len(cis):
                heads, segments = segments, []
            else:
                # what sorts before the next chunk's first possible message, (start time, its offset), is final
                bound, bound_offset = cis[k + 1].message_start_time, cis[k + 1].chunk_start_offset
                heads, rest = [], []
                for off, seg in segments:
                    last = seg[-1][2]
                    if last < bound or (last == bound and off < bound_offset):
                        heads.append((off, seg))
                        continue
                    cut = (bisect.bisect_right if off < bound_offset else bisect.bisect_left)(seg, bound,
                                                                                               key=_log_time)
                    if cut:
                        heads.append((off, seg[:cut]))
                        rest.append((off, seg[cut:]))
                    else:
                        rest.append((off, seg))
                segments = rest
            if len(heads) == 1:
                yield from heads[0][1]
            elif heads:
                heads.sort(key=lambda s: s[0])  # file order, so that the stable sort breaks ties by offset
                merged = [item for _, seg in heads for item in seg]
                merged.sort(key=_log_time)
                yield from merged


@dataclass
class MessageTable:
    """The messages of one topic as arrays (:func:`read_tables`).

    ``log_times`` (ns, int64, m) and ``data`` (m x size uint8, row i the CDR bytes of message i), in the order
    :func:`read_messages` yields them (log time, ties in file order).
    """

    log_times: Any
    data: Any


def read_tables(path: str | os.PathLike[str], topics: Iterable[str], keep: Callable[[Any], Any] | None = None,
                data: bool = True) -> dict[str, MessageTable | None]:
    """The messages of each of ``topics`` as a :class:`MessageTable`, read without a Python step per message.

    Through the summary's chunk indexes and each chunk's message index: the records of a topic are gathered by
    their offsets from the memory-mapped file (from decompressed batches of its chunks where they are compressed),
    all at once. So it takes a finished bag with indexed chunks, and a topic whose messages all have one size (a
    fixed-layout message, as every topic of this project's bags): the others map to ``None`` (read them with
    :func:`read_messages`), as does every topic of a bag without a summary (a killed writer's) or whose records do
    not match their index. A topic with no message is an empty table. The result is that of :func:`read_messages`
    with ``raw=True``, topic by topic (``test/test_bag_reader.py``). ``keep``: of a topic's log times (ns, in
    order), the indices of the messages to read (a decimation); the others are not copied. ``data=False``: the log
    times only (the rows have no column), from the message indexes, without decompressing compressed chunks.
    """
    import mmap

    names = list(dict.fromkeys(topics))
    parts: dict[str, list[tuple[Any, Any]]] = {t: [] for t in names}
    failed: set[str] = set()
    files = _mcap_files(Path(path))
    for f in files:
        found = _summary(f)
        if found is None:
            return {t: None for t in names}
        summary = found[0]
        cids = {cid: ch.topic for cid, ch in summary.channels.items() if ch.topic in parts}
        shared = {t for t, k in collections.Counter(cids.values()).items() if k > 1}  # a topic of several channels:
        failed |= shared  # message by message (read_messages merges them)
        cids = {cid: t for cid, t in cids.items() if t not in shared}
        with open(f, "rb") as fh:
            if not cids or fh.seek(0, 2) == 0:
                continue
            mm = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
            try:
                view = np.frombuffer(mm, dtype=np.uint8)
                try:
                    file_keep = keep if len(files) == 1 else None  # (several files: kept of them all, below)
                    for topic, table in _file_tables(view, summary.chunk_indexes, cids, file_keep, data).items():
                        if table is None:
                            failed.add(topic)
                        else:
                            parts[topic].append(table)
                finally:
                    del view  # (the mmap cannot close while a view of it lives)
            finally:
                _close_mmap(mm)
    out: dict[str, MessageTable | None] = {}
    for t in names:
        tables = [tab for tab in parts[t] if tab[0].size]
        if t in failed or any(d.shape[1] != tables[0][1].shape[1] for _, d in tables):
            out[t] = None
        elif not tables:
            out[t] = MessageTable(np.zeros(0, dtype=np.int64), np.zeros((0, 0), dtype=np.uint8))
        else:
            times, rows = np.concatenate([tt for tt, _ in tables]), np.concatenate([d for _, d in tables])
            if keep is not None and len(files) > 1:
                chosen = keep(times)
                times, rows = times[chosen], rows[chosen]
            out[t] = MessageTable(times, rows)
    return out


def _close_mmap(mm: Any) -> None:
    """Unmap ``mm`` now; if an array of it still lives, after a garbage collection, else with its last view.

    (An array caught in a reference cycle lives until the collector frees it, and closing the map then raises
    ``BufferError``: seen in a long-lived campaign worker reading one bag after another.)
    """
    import gc

    try:
        mm.close()
    except BufferError:
        gc.collect()
        with contextlib.suppress(BufferError):
            mm.close()


@dataclass(slots=True)
class _TablePlan:
    """One channel's messages for :func:`_file_tables`, in file order: where each is and where its row goes."""

    at: Any
    """Offset of each record in its source (the file, or its batch of decompressed chunks)."""
    index_t: Any
    """Log time of each, from the message index (the records must agree)."""
    source: Any
    """Where each record is: 0 the file, ``k`` the ``k``-th batch of compressed chunks."""
    dest: Any
    """Each message's row in the table (-1: not kept)."""
    log_t: Any
    """The table's log times (ns, int64): the kept messages in log time order."""
    size: int | None = None
    """The messages' data size (bytes), from the first record read."""
    rows: Any = None
    """The table's rows (``log_t.size`` x ``size``), filled source by source."""


_BATCH_BYTES = 32 << 20
"""Decompressed chunk records that :func:`read_tables` holds at once (a batch of compressed chunks)."""


def _file_tables(data: Any, chunk_indexes: Sequence[ChunkIndex], cids: Mapping[int, str],
                 keep: Callable[[Any], Any] | None, rows: bool) -> dict[str, tuple[Any, Any] | None]:
    """(log times, data rows) of the channels ``cids`` (id -> topic) of one MCAP file (``data``: its bytes).

    In log time order (ties: file order), the rows ``keep`` chooses of them (no column unless ``rows``); None
    for a channel the file's chunks do not give as one table. The message indexes (outside the chunks) give
    every message's log time and offset; the records are then gathered from their source: the file itself for
    an uncompressed chunk, else a batch of compressed chunks decompressed together (at most ``_BATCH_BYTES``),
    each batch once for every channel.
    """
    n = data.size
    bad: set[int] = set()
    parts: dict[int, list[tuple[Any, Any, Any, Any]]] = {cid: [] for cid in cids}  # (at, log time, source, key)
    batches: list[list[tuple[ChunkIndex, int]]] = []  # compressed chunks, each with its records' start in a batch
    batch_bytes = _BATCH_BYTES
    for ordinal, ci in enumerate(sorted(chunk_indexes, key=lambda c: c.chunk_start_offset)):
        start = ci.chunk_start_offset
        if not ci.message_index_offsets or start + RECORD_HEAD.size + CHUNK_FIXED.size > n or data[start] != OP_CHUNK:
            bad.update(cids)  # (a chunk whose content is not indexed, or not where its index says)
            continue
        # a compressed chunk's header is read in full (chunk_header) when its rows are: its log times alone are
        # taken from its message indexes, as mcap's seeking reader takes them
        _, _, usize, _, clen = CHUNK_FIXED.unpack_from(data, start + RECORD_HEAD.size)
        if clen:  # compressed: its records will be at [base, base + usize) of a batch
            if batch_bytes + usize > _BATCH_BYTES:
                batches.append([])
                batch_bytes = 0
            source, base, rlen = len(batches), batch_bytes, usize
            batches[-1].append((ci, base))
            batch_bytes += usize
        else:  # the chunk's first record, in the file
            try:
                header = chunk_header(data, start, n)
            except ValueError:
                bad.update(cids)
                continue
            source, base, rlen = 0, header.records_at, header.records_len
        for cid, at in ci.message_index_offsets.items():
            if cid not in cids or cid in bad:
                continue
            if at + INDEX_HEAD.size > n or data[at] != OP_MESSAGE_INDEX:
                bad.add(cid)
                continue
            _, _, index_cid, nbytes = INDEX_HEAD.unpack_from(data, at)
            if index_cid != cid or nbytes % 16 or at + INDEX_HEAD.size + nbytes > n:
                bad.add(cid)
                continue
            pairs = np.frombuffer(data, dtype="<u8", count=nbytes // 8, offset=at + INDEX_HEAD.size).reshape(-1, 2)
            rel = pairs[:, 1].astype(np.int64)
            if rel.size and (rel.min() < 0 or rel.max() + DATA_AT > rlen):
                bad.add(cid)
                continue
            parts[cid].append((base + rel, pairs[:, 0], np.full(rel.size, source, np.int32), (ordinal << 40) + rel))
    plans: dict[int, _TablePlan] = {}
    out: dict[str, tuple[Any, Any] | None] = {}
    for cid, topic in cids.items():
        if cid in bad or not parts[cid]:
            out[topic] = None if cid in bad else (np.zeros(0, dtype=np.int64), np.zeros((0, 0), dtype=np.uint8))
            continue
        at, index_t, source, key = (np.concatenate(c) for c in zip(*parts[cid], strict=True))
        order = np.argsort(key, kind="stable")  # record (file) order
        at, index_t, source = at[order], index_t[order], source[order]
        by_time = np.argsort(index_t, kind="stable")  # log time order, ties in file order (as read_messages)
        log_t = index_t[by_time].astype(np.int64)
        chosen = by_time if keep is None else by_time[keep(log_t)]
        dest = np.full(at.size, -1, dtype=np.int64)  # each message's row in the table (-1: not kept)
        dest[chosen] = np.arange(chosen.size)
        plans[cid] = _TablePlan(at, index_t, source, dest, index_t[chosen].astype(np.int64))
    window = np.lib.stride_tricks.sliding_window_view  # rows of a window at each offset: one copy per message
    # the records are checked against the message index where they are at hand: always in the file itself; in
    # compressed chunks only when their rows are read (log times alone come from the index, as mcap's seeking
    # reader takes them, without decompressing every chunk)
    for s in range(len(batches) + 1 if rows else 1):
        live = [cid for cid in plans if cid not in bad]
        if not live:
            break
        buf = data
        if s:
            members = batches[s - 1]
            buf = np.empty(sum(ci.uncompressed_size for ci, _ in members), dtype=np.uint8)
            try:
                for ci, base in members:
                    blob = data[ci.chunk_start_offset:ci.chunk_start_offset + ci.chunk_length]
                    records, lo, hi = chunk_records(blob, chunk_header(blob, 0, len(blob)))
                    buf[base:base + hi - lo] = np.frombuffer(records, dtype=np.uint8)[lo:hi]
            except ValueError:
                bad.update(live)  # a chunk that does not decompress: message by message (which says why)
                break
        for cid in live:
            plan = plans[cid]
            m = np.flatnonzero(plan.source == s)
            if not m.size:
                continue
            at = plan.at[m]
            ops, lengths, channel, log_t = message_heads(buf, at)
            size = int(lengths[0]) - MESSAGE_FIXED
            if plan.size is None:
                plan.size = size
            if ((ops != OP_MESSAGE).any() or (lengths != lengths[0]).any() or size != plan.size or size < 0
                    or (channel != cid).any() or (log_t != plan.index_t[m]).any()
                    or at.max() + DATA_AT + size > buf.size):
                bad.add(cid)
                continue
            if plan.rows is None:
                plan.rows = np.zeros((plan.log_t.size, size if rows else 0), dtype=np.uint8)
            if rows and size:
                dest = plan.dest[m]
                kept = dest >= 0
                plan.rows[dest[kept]] = window(buf, size)[at[kept] + DATA_AT]
    for cid, plan in plans.items():
        out[cids[cid]] = None if cid in bad else (plan.log_t, plan.rows if plan.rows is not None else
                                                  np.zeros((plan.log_t.size, 0), dtype=np.uint8))
    return out
