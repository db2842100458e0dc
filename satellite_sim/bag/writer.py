"""The bag writer: rosbag2 MCAP (profile ``ros2``, compressed chunks with CRC-32, a full summary), crash safe.

:class:`BagWriter` builds the Message, Chunk and MessageIndex records itself: about 2 us per message instead of
10-40 us through ``mcap.writer.Writer`` (``bench/bag_writer.py``), which matters at the recorder's 10 kHz; the
other records are serialised with the ``mcap`` library's record classes, and ``_McapLibraryBagWriter`` (the
library's writer) is kept as the reference the tests compare it with.

Crash safety: a chunk is closed (written and flushed to the OS) when it reaches ``chunk_size`` bytes or when its
oldest message is ``flush_period`` wall seconds old (:meth:`BagWriter.flush_if_due` is checked on every write and
should also be called from a timer when traffic may stop). After a SIGKILL everything but the last
``flush_period`` (default 0.5 s) of messages is in complete chunks, which the readers and
:func:`satellite_sim.bag.reindex.reindex` recover. ``metadata.yaml`` is written only by :meth:`BagWriter.close`
(atomically, via a temporary file), like rosbag2.

Message time (MCAP ``log_time``) is chosen by the caller of :meth:`BagWriter.write`; ``publish_time`` is the DDS
source timestamp when known, else the log time.
"""

from __future__ import annotations

import os
import struct
import time
import zlib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter

from satellite_sim.bag.compression import DEFAULT_COMPRESSION, DEFAULT_LEVEL, check_compression, chunk_compressor
from satellite_sim.bag.metadata import (
    MCAP_MAGIC,
    ROS_DISTRO,
    _metadata_dict,
    _write_metadata_file,
    check_custom_data,
)
from satellite_sim.bag.records import (
    CHUNK_HEAD,
    CHUNK_MIN,
    INDEX_HEAD,
    MESSAGE_FIXED,
    MESSAGE_HEAD,
    OP_CHUNK,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    U64,
)
from satellite_sim.bag.schemas import (
    _qos_yaml_string,
    message_definition,
    normalize_qos,
    normalize_type,
    type_description_hash,
)

DEFAULT_CHUNK_SIZE = 256 * 1024
"""Bytes per chunk: about 0.1 s of the experiment's full topic set (about 2 MB/s), far less at low rates."""
DEFAULT_FLUSH_PERIOD = 0.5
"""Wall seconds after which a chunk holding messages is closed even if not full (SIGKILL loses at most this)."""


# ---------------------------------------------------------------------------------------------------------------
# Writer
# ---------------------------------------------------------------------------------------------------------------


@dataclass(slots=True)
class _Topic:
    name: str
    msg_type: str
    channel_id: int
    qos: list[dict[str, Any]]
    serialization_format: str = "cdr"
    count: int = 0
    """Messages in closed chunks (plus, for the reference writer, every message); see :meth:`BagWriter._count`."""
    index: list[int] = field(default_factory=list)
    """Message index of the open chunk, flat: ``[log_time, offset in the chunk's records, log_time, ...]``."""
_LIBRARY = "satellite_sim.bag (rosbag2 Jazzy compatible)"
# The Message, Chunk and MessageIndex records are written directly, in the layouts of satellite_sim.bag.records.


def _record_bytes(record: Any) -> bytes:
    """One MCAP record (an ``mcap.records`` instance) serialised by the ``mcap`` library's own writer code."""
    rb = RecordBuilder()
    record.write(rb)
    return rb.end()


class BagWriter:
    """Write a rosbag2 (Jazzy, MCAP) bag folder: ``BagWriter(path).add_topic(...); .write(...); .close()``.

    ``path`` is the bag folder; it is created and must not exist or be empty. ``name`` is the stem of the MCAP
    file (default: the folder's name), which is ``<name>_0.mcap``. ``chunk_size`` (bytes) and ``flush_period``
    (wall s) bound what a SIGKILL can lose (see the module docstring). ``compression`` (``zstd``, ``lz4`` or
    ``none``) and ``compression_level`` (MCAP's ``fastest`` ... ``slowest``) choose how chunks are compressed
    (:mod:`satellite_sim.bag.compression`). Use it as a context manager; ``close()``
    is idempotent and writes the MCAP summary and indexes, then ``metadata.yaml``.

    The MCAP data section is written here, not by ``mcap.writer.Writer`` (whose pure-Python per-message path
    costs about 40 us): each :meth:`write` appends one Message record (opcode 0x05, one ``struct`` pack) to the
    open chunk's buffer and one (log_time, offset) pair to its channel's message index; a full or due chunk is
    written as one Chunk record (opcode 0x06, CRC-32 of its records, which are compressed unless compression
    would not shrink them) followed by one MessageIndex
    record (0x07) per channel in it, and flushed to the OS. Header, Schema, Channel, Metadata, DataEnd, the
    summary (schemas, channels, Statistics, ChunkIndex, Metadata index, summary offsets) and the Footer are
    serialised by the ``mcap`` library's record classes, in the layout ``mcap.writer.Writer`` uses. Schema and
    Channel records are written in the data section outside chunks, before the first chunk that needs them (as
    the C++ MCAP writer used by rosbag2 does).

    Not thread safe: call it from one thread (the recorder's single-threaded executor).
    """

    def __init__(self, path: str | os.PathLike[str], name: str | None = None, *,
                 chunk_size: int = DEFAULT_CHUNK_SIZE, flush_period: float = DEFAULT_FLUSH_PERIOD,
                 custom_data: Mapping[str, str] | None = None, compression: str = DEFAULT_COMPRESSION,
                 compression_level: str = DEFAULT_LEVEL) -> None:
        self.path = Path(path)
        self.compression, self.compression_level = check_compression(compression, compression_level)
        self.custom_data = check_custom_data(custom_data or {})
        if self.path.exists() and (not self.path.is_dir() or any(self.path.iterdir())):
            raise ValueError(f"bag folder {self.path} already exists and is not empty (refusing to overwrite)")
        if int(chunk_size) < 1024:
            raise ValueError(f"chunk_size must be >= 1024 bytes, got {chunk_size}")
        if not (0.0 < float(flush_period) <= 60.0):
            raise ValueError(f"flush_period must be in (0, 60] s, got {flush_period}")
        stem = name if name is not None else self.path.name
        if not stem or "/" in stem or stem in (".", ".."):
            raise ValueError(f"bad bag file name {stem!r}")
        self.name = stem
        self.path.mkdir(parents=True, exist_ok=True)
        self.mcap_path = self.path / f"{stem}_0.mcap"
        self._chunk_size = int(chunk_size)
        self._flush_period = float(flush_period)
        self._schemas: dict[str, int] = {}
        self._topics: dict[str, _Topic] = {}
        self._min_t: int | None = None  # log time range of the messages in closed chunks
        self._max_t: int | None = None
        self.closed = False
        # MCAP state (the reference writer subclass keeps an mcap.writer.Writer instead)
        self._buf = bytearray()  # records of the open chunk
        self._chunk_since = 0.0  # time.monotonic() of the open chunk's first message
        self._schema_records: list[Schema] = []
        self._channel_records: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._compression_name, self._compress = chunk_compressor(self.compression, self.compression_level)
        self._file = open(self.mcap_path, "wb")  # closed in close()
        self._start()

    # -- MCAP primitives (overridden by the mcap-library reference writer) -----------------------------------------

    def _start(self) -> None:
        self._file.write(MCAP_MAGIC + _record_bytes(Header(profile="ros2", library=_LIBRARY)))

    def _register_schema(self, name: str, encoding: str, data: bytes) -> int:
        rec = Schema(id=len(self._schema_records) + 1, name=name, encoding=encoding, data=data)
        self._schema_records.append(rec)
        self._file.write(_record_bytes(rec))  # precedes (in the file) every chunk written after it
        return rec.id

    def _register_channel(self, topic: str, schema_id: int, metadata: dict[str, str]) -> int:
        rec = Channel(id=len(self._channel_records) + 1, topic=topic, message_encoding="cdr", schema_id=schema_id,
                      metadata=metadata)
        self._channel_records.append(rec)
        self._file.write(_record_bytes(rec))
        return rec.id

    def _close_chunk(self) -> None:
        """Write the open chunk (Chunk record + its MessageIndex records) and flush the file to the OS."""
        records = self._buf
        size = len(records)
        if not size:
            return
        f = self._file
        compression, data = "", records
        if self._compress is not None:
            packed = self._compress(records)
            if len(packed) < size:  # (else stored as it is, as the C++ MCAP writer does)
                compression, data = self._compression_name, packed
        name = compression.encode()
        stored = len(data)
        chunk_start = f.tell()
        chunk_length = CHUNK_MIN + len(name) + stored
        index_start = chunk_start + chunk_length
        index_parts: list[bytes] = []
        index_offsets: dict[int, int] = {}
        index_length = 0
        lo = hi = -1
        for t in self._topics.values():
            idx = t.index
            if not idx:
                continue
            n = len(idx) // 2
            times = idx[0::2]
            t_lo, t_hi = min(times), max(times)
            if lo < 0 or t_lo < lo:
                lo = t_lo
            if t_hi > hi:
                hi = t_hi
            index_offsets[t.channel_id] = index_start + index_length
            part = INDEX_HEAD.pack(OP_MESSAGE_INDEX, 6 + 16 * n, t.channel_id, 16 * n) + \
                struct.pack(f"<{2 * n}Q", *idx)
            index_parts.append(part)
            index_length += len(part)
            t.count += n
            t.index = []
        f.write(CHUNK_HEAD.pack(OP_CHUNK, chunk_length - 9, lo, hi, size, zlib.crc32(records), len(name)))
        f.write(name)
        f.write(U64.pack(stored))
        f.write(data)
        f.write(b"".join(index_parts))
        f.flush()
        self._buf = bytearray()
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=lo, message_end_time=hi, chunk_start_offset=chunk_start, chunk_length=chunk_length,
            message_index_offsets=index_offsets, message_index_length=index_length, compression=compression,
            compressed_size=stored, uncompressed_size=size))
        if self._min_t is None or lo < self._min_t:
            self._min_t = lo
        if self._max_t is None or hi > self._max_t:
            self._max_t = hi

    def _finish(self, rosbag2_metadata: dict[str, str]) -> None:
        """Close the open chunk; write the rosbag2 Metadata record, DataEnd, the summary, Footer and magic."""
        self._close_chunk()
        f = self._file
        offset = f.tell()
        meta = _record_bytes(Metadata(name="rosbag2", metadata=rosbag2_metadata))
        f.write(meta)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(meta), name="rosbag2"))
        f.write(_record_bytes(DataEnd(data_section_crc=0)))  # 0: not computed (as mcap.writer.Writer)
        summary_start = f.tell()
        counts = {t.channel_id: self._count(t) for t in self._topics.values() if t.channel_id >= 0}
        total = sum(counts.values())
        stats = Statistics(
            message_count=total, schema_count=len(self._schema_records), channel_count=len(self._channel_records),
            attachment_count=0, metadata_count=len(self._metadata_indexes), chunk_count=len(self._chunk_indexes),
            message_start_time=self._min_t or 0, message_end_time=self._max_t or 0,
            channel_message_counts={cid: n for cid, n in sorted(counts.items()) if n})
        groups: list[tuple[int, Sequence[Any]]] = [
            (Opcode.SCHEMA, self._schema_records), (Opcode.CHANNEL, self._channel_records),
            (Opcode.STATISTICS, [stats]), (Opcode.CHUNK_INDEX, self._chunk_indexes), (Opcode.ATTACHMENT_INDEX, []),
            (Opcode.METADATA_INDEX, self._metadata_indexes)]
        summary = bytearray()
        offsets = []
        for opcode, records in groups:
            group_start = len(summary)
            for rec in records:
                summary += _record_bytes(rec)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + group_start,
                                         group_length=len(summary) - group_start))
        summary_offset_start = summary_start + len(summary)
        for rec in offsets:
            summary += _record_bytes(rec)
        # the footer CRC covers the summary and the footer up to (not including) its crc field
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start),
                         zlib.crc32(summary))
        f.write(summary)
        f.write(_record_bytes(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
                                     summary_crc=crc)))
        f.write(MCAP_MAGIC)

    # -- setup ---------------------------------------------------------------------------------------------------

    def add_topic(self, name: str, msg_type: str, qos: Iterable[Any] | None = None,
                  serialization_format: str = "cdr") -> None:
        """Declare a topic (before its first message). ``qos``: the offered QoS profiles (see normalize_qos).

        The MCAP channel is registered with the topic's first message (or at close), so the QoS stored in the
        channel and in metadata.yaml are those known at that moment: rosbags matches a topic's connection in
        metadata.yaml to its MCAP channel by them. Declaring a topic again with the same type is allowed (it
        updates the QoS if the channel is not registered yet); with another type it is a ValueError.
        """
        self._check_open()
        if not isinstance(name, str) or not name.startswith("/") or len(name) < 2:
            raise ValueError(f"topic name must be an absolute ROS name like '/arm/joint_states', got {name!r}")
        mtype = normalize_type(msg_type)
        if serialization_format != "cdr":
            raise ValueError(f"serialization_format must be 'cdr', got {serialization_format!r}")
        profiles = normalize_qos(qos)
        if name in self._topics:
            t = self._topics[name]
            if t.msg_type != mtype:
                raise ValueError(f"topic {name} already declared with type {t.msg_type}, not {mtype}")
            if profiles and t.channel_id < 0:
                t.qos = profiles
            return
        if mtype not in self._schemas:
            text = message_definition(mtype)
            self._schemas[mtype] = self._register_schema(mtype, "ros2msg", text.encode("utf-8"))
        self._topics[name] = _Topic(name, mtype, -1, profiles, serialization_format)

    def _register(self, t: _Topic) -> int:
        t.channel_id = self._register_channel(
            t.name, self._schemas[t.msg_type],
            {"offered_qos_profiles": _qos_yaml_string(t.qos), "topic_type_hash": type_description_hash(t.msg_type)})
        return t.channel_id

    def set_offered_qos(self, name: str, qos: Iterable[Any]) -> bool:
        """Set the offered QoS profiles of ``name``; False (and no change) once its channel is registered."""
        if name not in self._topics:
            raise ValueError(f"unknown topic {name!r}: add_topic() it first")
        profiles = normalize_qos(qos)
        t = self._topics[name]
        if t.channel_id >= 0:
            return False
        t.qos = profiles
        return True

    def is_registered(self, name: str) -> bool:
        """True once the topic's MCAP channel exists (after its first message): its QoS is then fixed."""
        t = self._topics.get(name)
        return t is not None and t.channel_id >= 0

    # -- writing -------------------------------------------------------------------------------------------------

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None,
              sequence: int = 0) -> None:
        """Append one serialised (CDR) message of ``topic`` with message time ``log_time_ns`` (ns, >= 0).

        ``publish_time_ns`` defaults to ``log_time_ns``; ``sequence`` is stored modulo 2**32. The message goes
        into the open chunk, which is written out when it holds ``chunk_size`` bytes or its first message is
        ``flush_period`` wall seconds old. ValueError (and nothing written) for an unknown topic, a closed bag,
        a time outside [0, 2**64) or data that is not bytes-like.
        """
        t = self._topics.get(topic)
        if t is None or self.closed:
            self._check_open()
            raise ValueError(f"unknown topic {topic!r}: add_topic() it first")
        if type(data) is not bytes:
            data = _as_bytes(data)
        cid = t.channel_id
        if cid < 0:
            cid = self._register(t)
        buf = self._buf
        offset = len(buf)
        try:
            buf += MESSAGE_HEAD.pack(OP_MESSAGE, MESSAGE_FIXED + len(data), cid, sequence & 0xFFFFFFFF, log_time_ns,
                                     log_time_ns if publish_time_ns is None else publish_time_ns)
            buf += data
        except (struct.error, TypeError) as exc:
            del buf[offset:]
            raise _write_error(log_time_ns, publish_time_ns, sequence, exc) from exc
        t.index += (log_time_ns, offset)
        if not offset:
            self._chunk_since = time.monotonic()
        elif len(buf) >= self._chunk_size or time.monotonic() - self._chunk_since >= self._flush_period:
            self._close_chunk()

    def write_batch(self, batches: Sequence[tuple[str, Any, Any]]) -> None:
        """Append many messages at once: ``batches`` of ``(topic, payloads, log_times_ns)``.

        ``payloads``: an (m x size) uint8 table, row i the serialised (CDR) bytes of message i; ``log_times_ns``:
        the m message times (integer ns, >= 0). The messages go in the order of their time, those of equal time in
        the order of the batches, then of the rows; the bag is the one :meth:`write` of each in that order makes
        (publish time = log time, sequence 0), chunk for chunk, except that a chunk whose oldest message is
        ``flush_period`` old is closed only after the batch. ValueError (and nothing written) for an unknown
        topic, a topic in two batches, a closed bag, or a table or times that do not fit.
        """
        checked, order = self._batch_order(batches)
        if not order.size:
            return
        tops = [t for t, _, _ in checked]
        which, rows = order[0], order[1]
        m = which.size
        rec_len = np.array([MESSAGE_HEAD.size + p.shape[1] for _, p, _ in checked], dtype=np.int64)
        sizes = rec_len[which]
        pos = 0
        while pos < m:
            base = len(self._buf)
            ends = base + np.cumsum(sizes[pos:])
            starts = ends - sizes[pos:]
            # write() closes the chunk after a message that fills it, unless it is the chunk's first
            full = np.flatnonzero((ends >= self._chunk_size) & (starts > 0))
            stop = int(full[0]) + 1 if full.size else m - pos
            for b in dict.fromkeys(which[pos : pos + stop].tolist()):  # a channel is registered (its record
                if tops[b].channel_id < 0:  # written) at its first message, before the chunk that holds it, as in
                    self._register(tops[b])  # write()
            self._append_records(checked, which[pos : pos + stop], rows[pos : pos + stop], starts[:stop], base)
            if base == 0:
                self._chunk_since = time.monotonic()
            if full.size:
                self._close_chunk()
            pos += stop
        if self._buf and time.monotonic() - self._chunk_since >= self._flush_period:
            self._close_chunk()

    def _batch_order(self, batches: Sequence[tuple[str, Any, Any]]) -> tuple[list[tuple[_Topic, Any, Any]], Any]:
        """:meth:`write_batch`'s checked batches, and the order of their messages: ``[batch index; row]`` (2 x m)."""
        self._check_open()
        checked = []
        for topic, payloads, log_times in batches:
            t = self._topics.get(topic)
            if t is None:
                raise ValueError(f"unknown topic {topic!r}: add_topic() it first")
            if any(t is other for other, _, _ in checked):
                raise ValueError(f"{topic}: one batch per topic in a write_batch")
            p = np.ascontiguousarray(payloads)
            lt = np.asarray(log_times)
            if p.dtype != np.uint8 or p.ndim != 2:
                raise ValueError(f"{topic}: payloads must be an (m x size) uint8 table, got {p.dtype} {p.shape}")
            if lt.dtype.kind not in "iu" or lt.shape != (p.shape[0],):
                raise ValueError(f"{topic}: log_times_ns must be {p.shape[0]} integers, got {lt.dtype} {lt.shape}")
            if lt.size and lt.min() < 0:
                raise ValueError(f"{topic}: log_times_ns must be >= 0")
            checked.append((t, p, lt.astype(np.uint64)))
        if not checked:
            return checked, np.zeros((2, 0), dtype=np.int64)
        times = np.concatenate([lt for _, _, lt in checked])
        which = np.concatenate([np.full(lt.size, i, dtype=np.int64) for i, (_, _, lt) in enumerate(checked)])
        rows = np.concatenate([np.arange(lt.size, dtype=np.int64) for _, _, lt in checked])
        order = np.lexsort((rows, which, times))
        return checked, np.stack((which[order], rows[order]))

    def _append_records(self, checked: list[tuple[_Topic, Any, Any]], which: Any, rows: Any, starts: Any,
                        base: int) -> None:
        """Append the Message records of the messages ``(which, rows)`` at ``starts`` (offsets in the chunk)."""
        seg = np.zeros(int(starts[-1] - base + MESSAGE_HEAD.size + checked[which[-1]][1].shape[1]), dtype=np.uint8)
        for b in np.unique(which).tolist():
            t, payloads, log_times = checked[b]
            mine = which == b
            r, at = rows[mine], starts[mine]
            size = payloads.shape[1]
            rec = np.zeros(r.size, dtype=np.dtype([("op", "u1"), ("length", "<u8"), ("channel", "<u2"),
                                                   ("sequence", "<u4"), ("log", "<u8"), ("publish", "<u8"),
                                                   ("data", "u1", (size,))]))
            rec["op"] = OP_MESSAGE
            rec["length"] = MESSAGE_FIXED + size
            rec["channel"] = t.channel_id
            rec["log"] = rec["publish"] = log_times[r]
            rec["data"] = payloads[r]
            width = MESSAGE_HEAD.size + size
            seg[(at - base)[:, None] + np.arange(width)] = rec.view(np.uint8).reshape(r.size, width)
            pairs = np.empty((r.size, 2), dtype=np.uint64)
            pairs[:, 0] = log_times[r]
            pairs[:, 1] = at
            t.index += pairs.ravel().tolist()
        self._buf += seg.tobytes()

    def flush_if_due(self) -> bool:
        """Close the current chunk if its oldest message is ``flush_period`` old; return True if it did."""
        if self._buf and not self.closed and time.monotonic() - self._chunk_since >= self._flush_period:
            self.flush()
            return True
        return False

    def flush(self) -> None:
        """Close the current chunk (if it holds messages) and hand everything written so far to the OS."""
        self._check_open()
        self._close_chunk()
        self._file.flush()

    # -- finalisation --------------------------------------------------------------------------------------------

    @staticmethod
    def _count(t: _Topic) -> int:
        return t.count + len(t.index) // 2

    def _time_range(self) -> tuple[int | None, int | None]:
        """(min, max) log time of every message written so far (closed chunks and the open one)."""
        lo, hi = self._min_t, self._max_t
        for t in self._topics.values():
            if t.index:
                times = t.index[0::2]
                a, b = min(times), max(times)
                lo = a if lo is None or a < lo else lo
                hi = b if hi is None or b > hi else hi
        return lo, hi

    @property
    def message_count(self) -> int:
        """Messages written so far (all topics)."""
        return sum(self._count(t) for t in self._topics.values())

    @property
    def topic_counts(self) -> dict[str, int]:
        """Messages written per topic so far."""
        return {n: self._count(t) for n, t in self._topics.items()}

    @property
    def topics(self) -> dict[str, str]:
        """Declared topics and their types."""
        return {n: t.msg_type for n, t in self._topics.items()}

    def metadata(self) -> dict[str, Any]:
        """The ``metadata.yaml`` content (as a dict) for what has been written so far."""
        lo, hi = self._time_range()
        start = lo or 0
        duration = (hi - lo) if lo is not None and hi is not None else 0
        fname = self.mcap_path.name
        return {"rosbag2_bagfile_information": _metadata_dict(
            start, duration, self.message_count,
            [(t.name, t.msg_type, t.serialization_format, t.qos, type_description_hash(t.msg_type), self._count(t))
             for t in self._topics.values()], fname, self.custom_data)}

    def close(self) -> None:
        """Finish the MCAP file (summary, indexes) and write ``metadata.yaml``; idempotent."""
        if self.closed:
            return
        self.closed = True
        try:
            for t in self._topics.values():
                if t.channel_id < 0:
                    self._register(t)
            info = self.metadata()
            self._finish({"serialized_metadata": yaml.safe_dump(info["rosbag2_bagfile_information"], sort_keys=False),
                          "ROS_DISTRO": ROS_DISTRO})
            self._file.flush()
            os.fsync(self._file.fileno())
        finally:
            self._file.close()
        _write_metadata_file(self.path, info)

    def _check_open(self) -> None:
        if self.closed:
            raise ValueError(f"bag {self.path} is closed")

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _as_bytes(data: Any) -> bytes:
    """``data`` (a bytes-like object: bytearray, memoryview, array) as ``bytes``; ValueError for anything else."""
    try:
        return memoryview(data).tobytes()
    except TypeError:
        raise ValueError(f"data must be the serialised message as bytes, got {type(data).__name__}") from None


def _write_error(log_time_ns: Any, publish_time_ns: Any, sequence: Any, exc: Exception) -> ValueError:
    """The ValueError for a :meth:`BagWriter.write` whose arguments could not be packed (names the argument)."""
    for name, value in (("log_time_ns", log_time_ns), ("publish_time_ns", publish_time_ns)):
        if value is None and name == "publish_time_ns":
            continue
        if not isinstance(value, int):
            return ValueError(f"{name} must be an integer number of ns, got {value!r}")
        if value < 0:
            return ValueError(f"{name} must be >= 0, got {value}")
        if value >= 1 << 64:
            return ValueError(f"{name} must be < 2**64, got {value}")
    if not isinstance(sequence, int):
        return ValueError(f"sequence must be an integer, got {sequence!r}")
    return ValueError(f"cannot write message: {exc}")


class _McapLibraryBagWriter(BagWriter):
    """The reference writer: the same bag written through ``mcap.writer.Writer`` (the pre-optimisation path).

    Kept for bench/bag_writer.py (speed comparison) and the tests (the fast writer's output must read back the
    same). Schemas and channels go inside chunks here (that library's choice); otherwise the files are alike.
    """

    def _start(self) -> None:
        kind = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}.get(self.compression, CompressionType.NONE)
        self._mcap = McapWriter(self._file, chunk_size=self._chunk_size, compression=kind,
                                index_types=IndexType.ALL, use_chunking=True)
        self._mcap.start(profile="ros2", library=_LIBRARY)
        self._pending = False

    def _register_schema(self, name: str, encoding: str, data: bytes) -> int:
        return int(self._mcap.register_schema(name=name, encoding=encoding, data=data))

    def _register_channel(self, topic: str, schema_id: int, metadata: dict[str, str]) -> int:
        return int(self._mcap.register_channel(topic=topic, message_encoding="cdr", schema_id=schema_id,
                                               metadata=metadata))

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None,
              sequence: int = 0) -> None:
        """As :meth:`BagWriter.write`, through ``mcap.writer.Writer.add_message``."""
        t = self._topics.get(topic)
        if t is None or self.closed:
            self._check_open()
            raise ValueError(f"unknown topic {topic!r}: add_topic() it first")
        if log_time_ns < 0:
            raise ValueError(f"log_time_ns must be >= 0, got {log_time_ns}")
        cid = t.channel_id if t.channel_id >= 0 else self._register(t)
        self._mcap.add_message(channel_id=cid, log_time=log_time_ns, data=data,
                               publish_time=log_time_ns if publish_time_ns is None else publish_time_ns,
                               sequence=sequence & 0xFFFFFFFF)
        t.count += 1
        if self._min_t is None or log_time_ns < self._min_t:
            self._min_t = log_time_ns
        if self._max_t is None or log_time_ns > self._max_t:
            self._max_t = log_time_ns
        now = time.monotonic()
        if not self._pending:
            self._pending = True
            self._chunk_since = now
        elif now - self._chunk_since >= self._flush_period:
            self.flush()

    def write_batch(self, batches: Sequence[tuple[str, Any, Any]]) -> None:
        """As :meth:`BagWriter.write_batch`, one :meth:`write` per message."""
        checked, order = self._batch_order(batches)
        for b, r in order.T.tolist():
            t, payloads, log_times = checked[b]
            self.write(t.name, payloads[r].tobytes(), int(log_times[r]))

    def flush_if_due(self) -> bool:
        """As :meth:`BagWriter.flush_if_due`."""
        if self._pending and not self.closed and time.monotonic() - self._chunk_since >= self._flush_period:
            self.flush()
            return True
        return False

    def flush(self) -> None:
        """As :meth:`BagWriter.flush`."""
        self._check_open()
        self._mcap.flush()
        self._pending = False

    def _finish(self, rosbag2_metadata: dict[str, str]) -> None:
        self._mcap.add_metadata("rosbag2", rosbag2_metadata)
        self._mcap.finish()
