"""rosbag2 (ROS 2 Jazzy) bags in MCAP storage: a writer, an inspector and a reader, without rosbag2 itself.

rosbag2 is not on PyPI, so the recorder node and the experiment runner write the bag format themselves. A bag is
a folder ``<path>/`` holding

- ``<name>_0.mcap``: MCAP with profile ``ros2``; one schema per message type, encoding ``ros2msg``, whose data is
  the *complete* message definition in rosbag2's format (the type's ``.msg`` text, then for every dependency,
  depth first in sorted order as rosbag2's ``LocalMessageDefinitionSource`` does, a line of 80 ``=``, a line
  ``MSG: pkg/Type`` and that type's ``.msg`` text); one channel per topic, message encoding ``cdr``, channel
  metadata ``offered_qos_profiles`` (a YAML string, as rosbag2_storage_mcap writes it) and ``topic_type_hash``;
  messages in uncompressed chunks (with their CRC-32) followed by their message indexes, schema and channel records
  in the data section before the chunks that use them, a summary (schemas, channels, statistics, chunk indexes,
  metadata index, summary offsets) and a ``rosbag2`` metadata record carrying the serialized bag metadata, as
  rosbag2_storage_mcap writes. :class:`BagWriter` builds Message/Chunk/MessageIndex records itself (about 2 us
  per message instead of about 10-40 us through ``mcap.writer.Writer``; bench/bag_writer.py) and serialises the
  other records with the ``mcap`` library's record classes.
- ``metadata.yaml``: root key ``rosbag2_bagfile_information``, ``version: 9`` (Jazzy), ``storage_identifier:
  mcap``, duration and starting time in ns, message counts in total and per topic, per topic its name, type
  ``pkg/msg/Type``, ``serialization_format: cdr``, ``offered_qos_profiles`` (in version 9 rosbag2 writes them as
  a YAML *sequence* of mappings with lower-case policy names, e.g. ``reliability: reliable``; version <= 8 wrote
  one YAML string with integer policies) and ``type_description_hash`` (RIHS01, from the installed
  ``share/<pkg>/msg/<Type>.json``), ``relative_file_paths`` and ``files``.

Crash safety: a chunk is closed (written and flushed to the OS) when it reaches ``chunk_size`` bytes or when its
oldest message is ``flush_period`` wall seconds old (:meth:`BagWriter.flush_if_due` is checked on every write and
should also be called from a timer when traffic may stop). So after a SIGKILL everything but the last
``flush_period`` (default 0.5 s) of messages is in complete chunks; :func:`bag_info`, :func:`read_messages` and
:func:`reindex` recover them by scanning the file
(``reindex`` also rewrites it as a finished MCAP). ``metadata.yaml`` is written only by :meth:`BagWriter.close`
(atomically, via a temporary file), like rosbag2.

Message time (MCAP ``log_time``, and the time rosbag2 readers report) is chosen by the caller of
:meth:`BagWriter.write`. The recorder node uses the message's header stamp (``header.stamp``, the publisher's
ROS time: simulated time in lockstep) for every type whose first field is a ``std_msgs/Header`` or a
``builtin_interfaces/Time`` (``rosgraph_msgs/Clock``: its ``clock`` field); :func:`cdr_leading_stamp_ns` reads it
from the raw CDR bytes without deserialising. Types without one (``std_msgs/Float64`` manipulability) get the
recorder's ROS time at reception (simulated time under ``use_sim_time``). ``publish_time`` is the DDS source
timestamp (system clock) when known, else the log time.

Reading: :func:`bag_info` (what ``ros2 bag info`` shows, plus per-topic rates), :func:`check_bag` (gaps and rate
drops), :func:`read_messages` (raw or deserialised; raw reads of a finished bag walk the chunk records
themselves, about 1 us per message instead of about 10-20 us through ``mcap.reader``, bench/bag_reader.py),
:func:`reindex` (finish a killed writer's bag: the MCAP rewritten from its complete chunks, and
``metadata.yaml``). The bags open with ``rosbags.rosbag2.Reader`` and
with ``mcap``'s readers (tested in test/test_bag.py).
"""

from __future__ import annotations

import bisect
import collections
import importlib
import importlib.util
import io
import json
import operator
import os
import re
import struct
import sys
import time
import zlib
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter

__all__ = [
    "METADATA_FILE",
    "ROSBAG2_VERSION",
    "BagWriter",
    "Finding",
    "bag_info",
    "cdr_leading_stamp_ns",
    "check_bag",
    "format_info",
    "has_leading_stamp",
    "message_definition",
    "normalize_qos",
    "normalize_type",
    "read_messages",
    "reindex",
    "type_description_hash",
]

ROSBAG2_VERSION = 9
"""rosbag2 metadata version written (ROS 2 Jazzy)."""
METADATA_FILE = "metadata.yaml"
ROS_DISTRO = "jazzy"
DELIMITER = "=" * 80
NS = 1_000_000_000
WALL_CLOCK_NS = 10 * 365 * 86400 * NS
"""Log times from this on (1980) are wall-clock times (since 1970); before it, simulated time (a run of 10 years)."""
DEFAULT_CHUNK_SIZE = 256 * 1024
"""Bytes per chunk: about 0.1 s of the experiment's full topic set (about 2 MB/s), far less at low rates."""
DEFAULT_FLUSH_PERIOD = 0.5
"""Wall seconds after which a chunk holding messages is closed even if not full (SIGKILL loses at most this)."""

_PRIMITIVES = frozenset({"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
                         "int32", "uint32", "int64", "uint64", "string", "wstring"})
# rosbag2's LocalMessageDefinitionSource regex for field types in .msg text ("foo_msgs/Bar" in "foo_msgs/Bar[] b")
_MSG_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_NAME = r"[a-zA-Z][a-zA-Z0-9_]*"
_TYPE_RE = re.compile(rf"^({_NAME})/(?:({_NAME})/)?({_NAME})$")


# ---------------------------------------------------------------------------------------------------------------
# Message definitions (from the installed ROS packages)
# ---------------------------------------------------------------------------------------------------------------


def normalize_type(msg_type: str) -> str:
    """``pkg/msg/Type`` for ``pkg/msg/Type`` or ``pkg/Type`` (ValueError for anything else)."""
    if not isinstance(msg_type, str):
        raise ValueError(f"message type must be a string like 'std_msgs/msg/Float64', got {msg_type!r}")
    m = _TYPE_RE.match(msg_type.strip())
    if m is None:
        raise ValueError(f"message type {msg_type!r} is not of the form 'pkg/msg/Type'")
    pkg, ns, name = m.group(1), m.group(2) or "msg", m.group(3)
    if ns != "msg":
        raise ValueError(f"message type {msg_type!r}: only messages ('pkg/msg/Type') can be recorded")
    return f"{pkg}/msg/{name}"


def _share_dirs() -> list[Path]:
    """Candidate ``share`` directories: AMENT_PREFIX_PATH prefixes, this interpreter's prefix, /opt/ros/jazzy."""
    prefixes: list[Path] = [Path(p) for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    prefixes += [Path(sys.prefix), Path(sys.base_prefix), Path("/opt/ros/jazzy")]
    out: list[Path] = []
    for p in prefixes:
        share = p / "share"
        if share.is_dir() and share not in out:
            out.append(share)
    return out


def _interface_file(msg_type: str, ext: str) -> Path:
    pkg, _, name = normalize_type(msg_type).split("/")
    dirs = _share_dirs()
    for share in dirs:
        f = share / pkg / "msg" / f"{name}{ext}"
        if f.is_file():
            return f
    # last resort: next to the package's Python module (PyPI ROS wheels install share/ under the prefix)
    try:
        spec = importlib.util.find_spec(pkg)
    except (ImportError, ValueError):
        spec = None
    if spec is not None and spec.origin:
        for parent in Path(spec.origin).resolve().parents:
            f = parent / "share" / pkg / "msg" / f"{name}{ext}"
            if f.is_file():
                return f
    looked = ", ".join(str(d / pkg / "msg" / f"{name}{ext}") for d in dirs) or "(no share directory found)"
    raise ValueError(f"no message definition for {msg_type}: {pkg}/msg/{name}{ext} not found (looked in {looked}); "
                     f"install the package that provides it or set AMENT_PREFIX_PATH")


@cache
def _msg_text(msg_type: str) -> str:
    return _interface_file(msg_type, ".msg").read_text(encoding="utf-8")


def _msg_dependencies(text: str, package: str) -> list[str]:
    """Non-primitive field types of a .msg text, as rosbag2 parses them (sorted, ``pkg/Type``)."""
    deps: set[str] = set()
    for m in _MSG_FIELD_TYPE.finditer(text):
        t = m.group(1)
        if t in _PRIMITIVES:
            continue
        deps.add(t if "/" in t else f"{package}/{t}")
    return sorted(deps)


@cache
def message_definition(msg_type: str) -> str:
    r"""The complete ``ros2msg`` definition of ``msg_type`` as rosbag2 (Jazzy) stores it in a bag.

    The type's .msg text, then each dependency once (depth first, dependencies of a type in sorted order):
    ``\\n`` + 80 ``=`` + ``\\nMSG: pkg/Type\\n`` + its .msg text. Raises ValueError naming the type if a
    definition file is missing.
    """
    root = normalize_type(msg_type)
    seen: set[str] = set()

    def append(type_name: str, depth: int) -> str:
        if depth <= 0:
            raise ValueError(f"message definition of {root}: dependency recursion too deep at {type_name}")
        text = _msg_text(normalize_type(type_name))
        out = text
        for dep in _msg_dependencies(text, type_name.split("/")[0]):
            key = normalize_type(dep)
            if key not in seen:
                seen.add(key)
                out += f"\n{DELIMITER}\nMSG: {dep}\n" + append(dep, depth - 1)
        return out

    return append(root, 50)


@cache
def type_description_hash(msg_type: str) -> str:
    """The RIHS01 type hash of ``msg_type`` (from ``share/<pkg>/msg/<Type>.json``), or ``""`` if not installed."""
    name = normalize_type(msg_type)
    try:
        data = json.loads(_interface_file(name, ".json").read_text(encoding="utf-8"))
    except (ValueError, OSError):
        return ""
    for item in data.get("type_hashes", []):
        if item.get("type_name") == name:
            return str(item.get("hash_string", ""))
    return ""


def _first_field_type(text: str) -> str | None:
    for line in text.splitlines():
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split(None, 1)
        if len(parts) < 2:
            continue
        if "=" in parts[1].split(None, 1)[0] or re.match(r"^[A-Z0-9_]+\s*=", parts[1]):
            continue  # a constant
        return re.sub(r"\[[^\]]*\]$", "", parts[0])
    return None


@cache
def has_leading_stamp(msg_type: str) -> bool:
    """True if the first field of ``msg_type`` is a ``std_msgs/Header`` or a ``builtin_interfaces/Time``.

    For those types the stamp is the first 8 bytes of the CDR payload (see :func:`cdr_leading_stamp_ns`).
    """
    first = _first_field_type(_msg_text(normalize_type(msg_type)))
    return first in ("std_msgs/Header", "Header", "builtin_interfaces/Time")


_LE_STAMP = struct.Struct("<iI")
_BE_STAMP = struct.Struct(">iI")


def cdr_leading_stamp_ns(data: bytes | memoryview) -> int:
    """Nanoseconds of the ``builtin_interfaces/Time`` at the start of a CDR message (header.stamp, Clock.clock).

    ``data`` is the serialised message including its 4-byte encapsulation header (byte 1 is 1 for little
    endian). Only meaningful when :func:`has_leading_stamp` is true for the type. Raises ValueError on a short
    buffer or a negative stamp.
    """
    if len(data) < 12:
        raise ValueError(f"CDR message too short for a stamp: {len(data)} bytes")
    sec, nsec = (_LE_STAMP if data[1] & 1 else _BE_STAMP).unpack_from(data, 4)
    if sec < 0:
        raise ValueError(f"negative stamp in CDR message: sec={sec}")
    return sec * NS + nsec


# ---------------------------------------------------------------------------------------------------------------
# QoS (as rosbag2 writes it)
# ---------------------------------------------------------------------------------------------------------------

_INFINITE = {"sec": 9223372036, "nsec": 854775807}


def _duration_dict(value: Any) -> dict[str, int]:
    if isinstance(value, Mapping):
        return {"sec": int(value["sec"]), "nsec": int(value["nsec"])}
    ns = getattr(value, "nanoseconds", value)
    ns = int(ns)
    if ns >= 9223372036854775807 or ns < 0:
        return dict(_INFINITE)
    return {"sec": ns // NS, "nsec": ns % NS}


def _policy_name(value: Any) -> str:
    if isinstance(value, str):
        return value.lower()
    name = getattr(value, "name", None)
    if name is None:
        raise ValueError(f"QoS policy {value!r} has no name")
    name = name.lower()
    return "system_default" if name == "system_default" else name


def normalize_qos(profiles: Iterable[Any] | None) -> list[dict[str, Any]]:
    """QoS profiles in rosbag2 metadata version 9 form (a list of mappings, lower-case policy names).

    Each item is a mapping with the rosbag2 keys, or an object with the attributes of an ``rclpy.qos.QoSProfile``
    (history, depth, reliability, durability, deadline, lifespan, liveliness, liveliness_lease_duration,
    avoid_ros_namespace_conventions); policies may be enums or strings, durations ``rclpy.duration.Duration``,
    integer ns or ``{sec, nsec}``.
    """
    out: list[dict[str, Any]] = []
    for p in profiles or ():
        get = p.get if isinstance(p, Mapping) else lambda k, d=None, _p=p: getattr(_p, k, d)
        try:
            out.append({
                "history": _policy_name(get("history", "unknown")),
                "depth": int(get("depth", 0)),
                "reliability": _policy_name(get("reliability", "unknown")),
                "durability": _policy_name(get("durability", "unknown")),
                "deadline": _duration_dict(get("deadline", 0)),
                "lifespan": _duration_dict(get("lifespan", 0)),
                "liveliness": _policy_name(get("liveliness", "unknown")),
                "liveliness_lease_duration": _duration_dict(get("liveliness_lease_duration", 0)),
                "avoid_ros_namespace_conventions": bool(get("avoid_ros_namespace_conventions", False)),
            })
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"bad QoS profile {p!r}: {exc}") from exc
    return out


def _qos_yaml_string(profiles: list[dict[str, Any]]) -> str:
    """The QoS list as one YAML string (MCAP channel metadata, rosbag2_storage_mcap style); ``""`` if empty."""
    return yaml.safe_dump(profiles, sort_keys=False, default_flow_style=False).strip() if profiles else ""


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


MCAP_MAGIC = b"\x89MCAP0\r\n"
_LIBRARY = "satellite_sim.bag (rosbag2 Jazzy compatible)"
# MCAP records written directly (little endian; "record length" excludes the 9-byte opcode + length prefix):
# Message (0x05): channel_id u16, sequence u32, log_time u64, publish_time u64, data (the rest of the record)
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_FIXED = 2 + 4 + 8 + 8
# Chunk (0x06): message_start_time u64, message_end_time u64, uncompressed_size u64, uncompressed_crc u32,
# compression (u32-prefixed string, "" = none), records (u64-prefixed bytes)
_CHUNK_HEAD = struct.Struct("<BQQQQIIQ")
_CHUNK_FIXED = 8 + 8 + 8 + 4 + 4 + 8
# MessageIndex (0x07): channel_id u16, records (u32 byte length, then (log_time u64, offset u64) pairs)
_INDEX_HEAD = struct.Struct("<BQHI")
_OP_MESSAGE, _OP_CHUNK, _OP_MESSAGE_INDEX = 0x05, 0x06, 0x07


def _record_bytes(record: Any) -> bytes:
    """One MCAP record (an ``mcap.records`` instance) serialised by the ``mcap`` library's own writer code."""
    rb = RecordBuilder()
    record.write(rb)
    return rb.end()


class BagWriter:
    """Write a rosbag2 (Jazzy, MCAP) bag folder: ``BagWriter(path).add_topic(...); .write(...); .close()``.

    ``path`` is the bag folder; it is created and must not exist or be empty. ``name`` is the stem of the MCAP
    file (default: the folder's name), which is ``<name>_0.mcap``. ``chunk_size`` (bytes) and ``flush_period``
    (wall s) bound what a SIGKILL can lose (see the module docstring). Use it as a context manager; ``close()``
    is idempotent and writes the MCAP summary and indexes, then ``metadata.yaml``.

    The MCAP data section is written here, not by ``mcap.writer.Writer`` (whose pure-Python per-message path
    costs about 40 us): each :meth:`write` appends one Message record (opcode 0x05, one ``struct`` pack) to the
    open chunk's buffer and one (log_time, offset) pair to its channel's message index; a full or due chunk is
    written as one uncompressed Chunk record (opcode 0x06, CRC-32 of its records) followed by one MessageIndex
    record (0x07) per channel in it, and flushed to the OS. Header, Schema, Channel, Metadata, DataEnd, the
    summary (schemas, channels, Statistics, ChunkIndex, Metadata index, summary offsets) and the Footer are
    serialised by the ``mcap`` library's record classes, in the layout ``mcap.writer.Writer`` uses. Schema and
    Channel records are written in the data section outside chunks, before the first chunk that needs them (as
    the C++ MCAP writer used by rosbag2 does).

    Not thread safe: call it from one thread (the recorder's single-threaded executor).
    """

    def __init__(self, path: str | os.PathLike[str], name: str | None = None, *,
                 chunk_size: int = DEFAULT_CHUNK_SIZE, flush_period: float = DEFAULT_FLUSH_PERIOD,
                 custom_data: Mapping[str, str] | None = None) -> None:
        self.path = Path(path)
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
        chunk_start = f.tell()
        chunk_length = 9 + _CHUNK_FIXED + size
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
            part = _INDEX_HEAD.pack(_OP_MESSAGE_INDEX, 6 + 16 * n, t.channel_id, 16 * n) + \
                struct.pack(f"<{2 * n}Q", *idx)
            index_parts.append(part)
            index_length += len(part)
            t.count += n
            t.index = []
        f.write(_CHUNK_HEAD.pack(_OP_CHUNK, _CHUNK_FIXED + size, lo, hi, size, zlib.crc32(records), 0, size))
        f.write(records)
        f.write(b"".join(index_parts))
        f.flush()
        self._buf = bytearray()
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=lo, message_end_time=hi, chunk_start_offset=chunk_start, chunk_length=chunk_length,
            message_index_offsets=index_offsets, message_index_length=index_length, compression="",
            compressed_size=size, uncompressed_size=size))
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
            buf += _MESSAGE_HEAD.pack(_OP_MESSAGE, _MESSAGE_FIXED + len(data), cid, sequence & 0xFFFFFFFF, log_time_ns,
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
        rec_len = np.array([_MESSAGE_HEAD.size + p.shape[1] for _, p, _ in checked], dtype=np.int64)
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
        seg = np.zeros(int(starts[-1] - base + _MESSAGE_HEAD.size + checked[which[-1]][1].shape[1]), dtype=np.uint8)
        for b in np.unique(which).tolist():
            t, payloads, log_times = checked[b]
            mine = which == b
            r, at = rows[mine], starts[mine]
            size = payloads.shape[1]
            rec = np.zeros(r.size, dtype=np.dtype([("op", "u1"), ("length", "<u8"), ("channel", "<u2"),
                                                   ("sequence", "<u4"), ("log", "<u8"), ("publish", "<u8"),
                                                   ("data", "u1", (size,))]))
            rec["op"] = _OP_MESSAGE
            rec["length"] = _MESSAGE_FIXED + size
            rec["channel"] = t.channel_id
            rec["log"] = rec["publish"] = log_times[r]
            rec["data"] = payloads[r]
            width = _MESSAGE_HEAD.size + size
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
        self._mcap = McapWriter(self._file, chunk_size=self._chunk_size, compression=CompressionType.NONE,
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


def check_custom_data(custom_data: Mapping[str, str]) -> dict[str, str]:
    """A checked copy of a bag's ``custom_data``: rosbag2's string map (``ros2 bag record --custom-data``).

    ``ValueError`` names the first entry that is not a non-empty string key (without ``=``) with a string value.
    """
    if not isinstance(custom_data, Mapping):
        raise ValueError(f"custom_data must be a mapping of strings, got {type(custom_data).__name__}")
    out: dict[str, str] = {}
    for key, value in custom_data.items():
        if not isinstance(key, str) or not key.strip() or "=" in key:
            raise ValueError(f"custom_data key {key!r} must be a non-empty string without '='")
        if not isinstance(value, str):
            raise ValueError(f"custom_data[{key!r}] must be a string, got {type(value).__name__} {value!r}")
        out[key] = value
    return out


def custom_data_from_entries(entries: Sequence[str]) -> dict[str, str]:
    """rosbag2 custom data from ``key=value`` entries, as ``ros2 bag record --custom-data`` takes them.

    ``ValueError`` names the first entry without ``=`` or with an empty key, and a key given twice; the map is
    then checked by :func:`check_custom_data`.
    """
    out: dict[str, str] = {}
    for e in entries:
        key, sep, value = str(e).partition("=")
        if not sep or not key.strip():
            raise ValueError(f"bad custom_data entry {e!r}: expected 'key=value'")
        if key in out:
            raise ValueError(f"custom_data key {key!r} given twice")
        out[key] = value
    return check_custom_data(out)


def _metadata_dict(start: int, duration: int, count: int,
                   topics: Sequence[tuple[str, str, str, list[dict[str, Any]], str, int]],
                   fname: str, custom_data: Mapping[str, str] | None = None) -> dict[str, Any]:
    """rosbag2 v9 ``rosbag2_bagfile_information`` (keys in the order rosbag2 writes them).

    ``custom_data``: the user's string map (``None``, YAML ``null``, when empty, as rosbag2 writes it).
    """
    return {
        "version": ROSBAG2_VERSION,
        "storage_identifier": "mcap",
        "duration": {"nanoseconds": int(duration)},
        "starting_time": {"nanoseconds_since_epoch": int(start)},
        "message_count": int(count),
        "topics_with_message_count": [
            {"topic_metadata": {"name": name, "type": mtype, "serialization_format": fmt,
                                "offered_qos_profiles": qos, "type_description_hash": h},
             "message_count": int(n)}
            for name, mtype, fmt, qos, h, n in topics],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [fname],
        "files": [{"path": fname, "starting_time": {"nanoseconds_since_epoch": int(start)},
                   "duration": {"nanoseconds": int(duration)}, "message_count": int(count)}],
        "custom_data": dict(custom_data) if custom_data else None,
        "ros_distro": ROS_DISTRO,
    }


def _write_metadata_file(folder: Path, info: dict[str, Any]) -> None:
    tmp = folder / (METADATA_FILE + ".tmp")
    tmp.write_text(yaml.safe_dump(info, sort_keys=False, default_flow_style=False), encoding="utf-8")
    os.replace(tmp, folder / METADATA_FILE)


# ---------------------------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------------------------


def _mcap_files(path: Path) -> list[Path]:
    """The MCAP files of a bag folder (from metadata.yaml if present, else ``*.mcap``), or ``[path]``."""
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise ValueError(f"no bag at {path}: not a folder or an .mcap file")
    meta = path / METADATA_FILE
    if meta.is_file():
        info = _load_metadata(meta)
        files = [path / Path(p).name for p in info.get("relative_file_paths", [])]
        if files and all(f.is_file() for f in files):
            return files
    files = sorted(path.glob("*.mcap"))
    if not files:
        raise ValueError(f"no .mcap file in bag folder {path}")
    return files


def _check_magic(files: list[Path]) -> None:
    """``ValueError`` naming the first file that does not start with the MCAP magic.

    Such a file is not an MCAP file at all: a bag cut short still has the magic, and an empty file is one whose
    writer has not flushed anything yet.
    """
    for f in files:
        with open(f, "rb") as fh:
            head = fh.read(len(MCAP_MAGIC))
        if not MCAP_MAGIC.startswith(head):  # (empty or a part of the magic: a writer that has not flushed yet)
            raise ValueError(f"{f}: not an MCAP file (starts with {head!r}, not the MCAP magic {MCAP_MAGIC!r})")


def _load_metadata(meta: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(meta.read_text(encoding="utf-8"))
        return data["rosbag2_bagfile_information"]
    except (yaml.YAMLError, KeyError, TypeError) as exc:
        raise ValueError(f"{meta}: not a rosbag2 metadata file ({exc})") from exc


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


def bag_info(path: str | os.PathLike[str]) -> dict[str, Any]:
    """What ``ros2 bag info`` shows, as a dict.

    Keys: ``path``, ``source`` (``metadata.yaml``, ``mcap summary`` or ``mcap scan``), ``complete`` (False for a
    bag whose writer did not finish), ``files``, ``storage_identifier``, ``start_ns``, ``end_ns``,
    ``duration_ns``, ``duration_s``, ``message_count`` and ``topics``: ``{name: {type, count, rate_hz,
    serialization_format, offered_qos_profiles}}``. ``rate_hz`` is (count - 1) / (last - first message time)
    of that topic when the messages are scanned, else count / bag duration (metadata and summary do not hold
    per-topic time ranges). ``custom_data``: the bag's rosbag2 custom data (a string map; this project's runs
    record the controller's parameters there), ``{}`` if none or if the bag was not finished (rosbag2 and this
    writer store it at the close, in ``metadata.yaml`` and in the MCAP's ``rosbag2`` metadata record).
    """
    p = Path(path)
    meta = p / METADATA_FILE if p.is_dir() else None
    if meta is not None and meta.is_file():
        m = _load_metadata(meta)
        start = int(m["starting_time"]["nanoseconds_since_epoch"])
        dur = int(m["duration"]["nanoseconds"])
        topics = {}
        for t in m.get("topics_with_message_count", []):
            tm = t["topic_metadata"]
            n = int(t["message_count"])
            qos = tm.get("offered_qos_profiles", [])
            if isinstance(qos, str):
                qos = yaml.safe_load(qos) or []
            topics[tm["name"]] = {"type": tm["type"], "count": n, "rate_hz": _rate(n, dur),
                                  "serialization_format": tm.get("serialization_format", "cdr"),
                                  "offered_qos_profiles": qos}
        return _info(p, "metadata.yaml", True, [str(p / f) for f in m.get("relative_file_paths", [])],
                     m.get("storage_identifier", "mcap"), start, dur, int(m["message_count"]), topics,
                     _custom_data_of(m))
    files = _mcap_files(p)
    _check_magic(files)
    summaries = [_summary(f) for f in files]
    if all(s is not None for s in summaries):
        counts: dict[str, list[Any]] = {}
        start, end, total = None, None, 0
        for s, _ in summaries:  # type: ignore[misc]
            st = s.statistics
            total += st.message_count
            if st.message_count:
                start = st.message_start_time if start is None else min(start, st.message_start_time)
                end = st.message_end_time if end is None else max(end, st.message_end_time)
            for cid, ch in s.channels.items():
                sch = s.schemas.get(ch.schema_id)
                entry = counts.setdefault(ch.topic, [sch.name if sch else "", 0, ch.metadata])
                entry[1] += st.channel_message_counts.get(cid, 0)
        start = start or 0
        dur = (end - start) if end is not None else 0
        topics = {name: {"type": t, "count": n, "rate_hz": _rate(n, dur), "serialization_format": "cdr",
                         "offered_qos_profiles": yaml.safe_load(md.get("offered_qos_profiles", "") or "[]") or []}
                  for name, (t, n, md) in counts.items()}
        custom: dict[str, str] = {}
        for _, metas in summaries:  # type: ignore[misc]
            serialized = metas.get("rosbag2", {}).get("serialized_metadata")
            if serialized:
                try:
                    custom.update(_custom_data_of(yaml.safe_load(serialized) or {}))
                except yaml.YAMLError:  # another writer's malformed record: no custom data, the rest holds
                    pass
        return _info(p, "mcap summary", True, [str(f) for f in files], "mcap", start, dur, total, topics, custom)
    # no summary: scan the chunks that made it to disk
    per_topic: dict[str, dict[str, Any]] = {}
    complete = True
    errors = []
    for f in files:
        scan = _Scan()
        for msg in _scan_messages(f, scan):
            scan.times.setdefault(msg.channel_id, []).append(msg.log_time)
        complete &= scan.complete
        if scan.error:
            errors.append(f"{f.name}: {scan.error}")
        for cid, ch in scan.channels.items():
            sch = scan.schemas.get(ch.schema_id)
            entry = per_topic.setdefault(ch.topic, {"type": sch.name if sch else "", "times": [],
                                                    "qos": ch.metadata.get("offered_qos_profiles", "")})
            entry["times"] += scan.times.get(cid, [])
    all_t = [t for e in per_topic.values() for t in e["times"]]
    start = min(all_t) if all_t else 0
    dur = (max(all_t) - start) if all_t else 0
    topics = {}
    for name, e in per_topic.items():
        ts = e["times"]
        span = (max(ts) - min(ts)) if len(ts) > 1 else 0
        topics[name] = {"type": e["type"], "count": len(ts),
                        "rate_hz": ((len(ts) - 1) * NS / span) if span > 0 else 0.0,
                        "serialization_format": "cdr",
                        "offered_qos_profiles": yaml.safe_load(e["qos"] or "[]") or []}
    info = _info(p, "mcap scan", complete, [str(f) for f in files], "mcap", start, dur, len(all_t), topics)
    if errors:
        info["warnings"] = errors
    return info


def _rate(n: int, duration_ns: int) -> float:
    return n * NS / duration_ns if duration_ns > 0 else 0.0


def _custom_data_of(info: Mapping[str, Any]) -> dict[str, str]:
    """The ``custom_data`` map of a ``rosbag2_bagfile_information`` dict (``{}`` for none or a malformed one)."""
    custom = info.get("custom_data") if isinstance(info, Mapping) else None
    if not isinstance(custom, Mapping):
        return {}
    return {str(k): str(v) for k, v in custom.items()}


def _info(p: Path, source: str, complete: bool, files: list[str], storage: str, start: int, dur: int,
          count: int, topics: dict[str, dict[str, Any]], custom_data: dict[str, str] | None = None) -> dict[str, Any]:
    return {"path": str(p), "source": source, "complete": complete, "files": files, "storage_identifier": storage,
            "start_ns": start, "end_ns": start + dur, "duration_ns": dur, "duration_s": dur / NS,
            "message_count": count, "topics": dict(sorted(topics.items())), "custom_data": custom_data or {}}


def format_info(info: Mapping[str, Any]) -> str:
    """A ``ros2 bag info``-like text for a :func:`bag_info` dict."""
    import datetime as _dt

    start = info["start_ns"]
    when = _dt.datetime.fromtimestamp(start / NS, tz=_dt.UTC).isoformat() if start >= WALL_CLOCK_NS \
        else "(simulated time)"
    lines = [
        f"Files:             {', '.join(Path(f).name for f in info['files'])}",
        f"Bag size:          {sum(Path(f).stat().st_size for f in info['files'] if Path(f).exists())} B",
        f"Storage id:        {info['storage_identifier']}",
        f"Read from:         {info['source']}" + ("" if info["complete"] else " (INCOMPLETE: writer did not finish)"),
        f"Duration:          {info['duration_s']:.9f}s",
        f"Start:             {start / NS:.9f} s {when}",
        f"End:               {info['end_ns'] / NS:.9f} s",
        f"Messages:          {info['message_count']}",
        "Topic information:",
    ]
    width = max((len(n) for n in info["topics"]), default=0)
    for name, t in info["topics"].items():
        lines.append(f"  Topic: {name:<{width}} | Type: {t['type']} | Count: {t['count']} | "
                     f"Rate: {t['rate_hz']:.2f} Hz | Serialization Format: {t['serialization_format']}")
    custom = info.get("custom_data") or {}
    if custom:
        lines.append("Custom data:")
        lines += [f"  {key}: {value}" for key, value in custom.items()]
    warnings = list(info.get("warnings", []))
    if start < WALL_CLOCK_NS <= info["end_ns"]:
        warnings.append("the log times mix simulated time and wall-clock time, so the duration and the rates mean "
                        "nothing: a recorder or a node ran without use_sim_time in lockstep (--check names the topics)")
    for w in warnings:
        lines.append(f"Warning: {w}")
    return "\n".join(lines)


def _python_type(msg_type: str) -> Any | None:
    pkg, _, name = normalize_type(msg_type).split("/")
    try:
        return getattr(importlib.import_module(f"{pkg}.msg"), name)
    except (ImportError, AttributeError):
        return None


def read_messages(path: str | os.PathLike[str], topics: Iterable[str] | None = None, raw: bool = False,
                  log_time_order: bool = True) -> Iterator[tuple[str, str, int, Any]]:
    """Yield ``(topic, msg_type, log_time_ns, message)`` for the messages of a bag (folder or .mcap file).

    ``message`` is the raw CDR ``bytes`` if ``raw``, else the deserialised message: an instance of the ROS
    Python class (``rclpy.serialization.deserialize_message``) when the package is importable, else a dynamic
    object decoded from the bag's own ``ros2msg`` schema by ``mcap_ros2``. Finished bags are read through the
    MCAP indexes (in log time order if ``log_time_order``, ties in file order; else in file order); bags of a
    killed writer are scanned, in file order, up to the last complete chunk.

    Reads of a finished bag take the fast path (:func:`_iter_raw_indexed`, about 1 us per message instead of
    about 20 us through ``mcap.reader``): the summary's chunk indexes locate the chunks, each uncompressed chunk's
    records are walked with ``struct`` (records of unwanted channels skipped by their length), compressed chunks
    are decompressed and split by the ``mcap`` library. It yields exactly what ``mcap.reader.make_reader(f)
    .iter_messages(topics, log_time_order)`` yields, in the same order (test/test_bag.py), raw or decoded. A few
    messages of one topic spread over a whole bag (``/diagnostics`` of a 250 s run: 2 800 in its 1 500 chunks)
    cost 1.5 s to read that way at a slow hour against 20 s through ``mcap.reader``, which parses every record
    of every chunk they are in.
    """
    return _read_messages(path, topics, raw, log_time_order, fast=True)


def _read_messages(path: str | os.PathLike[str], topics: Iterable[str] | None, raw: bool, log_time_order: bool,
                   fast: bool) -> Iterator[tuple[str, str, int, Any]]:
    """:func:`read_messages`; ``fast=False`` reads finished bags through ``mcap.reader`` only (the reference)."""
    wanted = set(topics) if topics is not None else None
    decoders: dict[str, Any] = {}

    def decode(mtype: str, schema: Schema | None, data: bytes) -> Any:
        if raw:
            return data
        fn = decoders.get(mtype)
        if fn is None:
            cls = _python_type(mtype)
            if cls is not None:
                from rclpy.serialization import deserialize_message

                def fn(b: bytes, _c: Any = cls) -> Any:
                    return deserialize_message(b, _c)
            else:
                if schema is None:
                    raise ValueError(f"no schema for {mtype} in the bag and no Python type installed")
                from mcap_ros2._dynamic import generate_dynamic

                fn = generate_dynamic(schema.name, schema.data.decode("utf-8"))[schema.name]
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


# Fast raw reading of finished bags. A record inside a chunk: opcode u8, length u64 (of what follows), then for a
# Message (0x05) channel_id u16, sequence u32, log_time u64, publish_time u64, data (the rest): so the opcode,
# length and (for a message) channel id are the first 11 bytes, the log time is at +15 and the data at +31.
_RECORD_HEAD = struct.Struct("<BQH")
_U64 = struct.Struct("<Q")
# Chunk record after its opcode and length: message_start_time u64, message_end_time u64, uncompressed_size u64,
# uncompressed_crc u32, then the compression string (u32 length + UTF-8) and the records (u64 length + bytes)
_CHUNK_START = struct.Struct("<QQQII")


_log_time = operator.itemgetter(2)  # of a (topic, msg_type, log_time, data) item


def _chunk_items(fh: io.BufferedReader, ci: ChunkIndex, channels: Mapping[int, tuple[str, str] | None],
                 path: Path) -> list[tuple[str, str, int, bytes]]:
    """``(topic, msg_type, log_time, data)`` of the wanted messages of one chunk, in record (file) order.

    ``channels`` maps every channel id of the summary to ``(topic, msg_type)``, or to None if not wanted.
    Uncompressed chunks are walked here; compressed ones (and any chunk whose records do not parse cleanly) are
    split by ``mcap.stream_reader.breakup_chunk`` (which raises on a corrupt chunk, as ``mcap.reader`` does).
    """
    fh.seek(ci.chunk_start_offset)
    blob = fh.read(ci.chunk_length)
    if len(blob) < 9 + _CHUNK_START.size + 8 or blob[0] != _OP_CHUNK:
        raise ValueError(f"{path}: no chunk record at offset {ci.chunk_start_offset} (chunk index is wrong)")
    _, _, _, _, clen = _CHUNK_START.unpack_from(blob, 9)
    pos = 9 + _CHUNK_START.size + clen  # the records' u64 length
    out: list[tuple[str, str, int, bytes]] = []
    if clen == 0 and pos + 8 <= len(blob):
        (rlen,) = _U64.unpack_from(blob, pos)
        pos += 8
        end = pos + rlen
        if end <= len(blob):
            append = out.append
            head = _RECORD_HEAD.unpack_from
            u64 = _U64.unpack_from
            get = channels.get
            try:
                while pos < end:
                    op, length, cid = head(blob, pos)
                    nxt = pos + 9 + length
                    if op == _OP_MESSAGE:
                        ch = get(cid)
                        if ch is not None:
                            if length < _MESSAGE_FIXED:
                                raise struct.error("message record shorter than its fixed fields")
                            append((ch[0], ch[1], u64(blob, pos + 15)[0], blob[pos + 31:nxt]))
                    pos = nxt
            except struct.error:
                pos = -1
            if pos == end:
                return out
            out = []  # a record overruns the chunk (or a short record at its end): let the library judge it
    chunk = Chunk.read(ReadDataStream(io.BytesIO(blob[9:])))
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
    their offsets from the memory-mapped file, all at once. So it takes a finished bag with uncompressed, indexed
    chunks, and a topic whose messages all have one size (a fixed-layout message, as every topic of this
    project's bags): the others map to ``None`` (read them with :func:`read_messages`), as does every topic of a
    bag without a summary (a killed writer's) or whose records do not match their index. A topic with no message
    is an empty table. The result is that of :func:`read_messages` with ``raw=True``, topic by topic
    (``test/test_bag.py``). ``keep``: of a topic's log times (ns, in order), the indices of the messages to read
    (a decimation); the others are not copied. ``data=False``: the log times only (the rows have no column).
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
                mm.close()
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


def _file_tables(data: Any, chunk_indexes: Sequence[ChunkIndex], cids: Mapping[int, str],
                 keep: Callable[[Any], Any] | None, rows: bool) -> dict[str, tuple[Any, Any] | None]:
    """(log times, data rows) of the channels ``cids`` (id -> topic) of one MCAP file (``data``: its bytes).

    In log time order (ties: file order), the rows ``keep`` chooses of them (no column unless ``rows``); None
    for a channel the file's chunks do not give as one table.
    """
    offsets: dict[int, list[Any]] = {cid: [] for cid in cids}
    times: dict[int, list[Any]] = {cid: [] for cid in cids}
    bad: set[int] = set()
    n = data.size
    for ci in sorted(chunk_indexes, key=lambda c: c.chunk_start_offset):
        if not ci.message_index_offsets or ci.compression:
            bad.update(cids)  # (a chunk whose content is not indexed, or compressed)
            continue
        start = ci.chunk_start_offset
        if start + 9 + _CHUNK_START.size > n or data[start] != _OP_CHUNK:
            bad.update(cids)
            continue
        _, _, _, _, clen = _CHUNK_START.unpack_from(data, start + 9)
        base = start + 9 + _CHUNK_START.size + clen + 8  # the chunk's first record
        if base > n:
            bad.update(cids)
            continue
        (rlen,) = _U64.unpack_from(data, base - 8)
        for cid, at in ci.message_index_offsets.items():
            if cid not in cids or cid in bad:
                continue
            if at + 15 > n or data[at] != _OP_MESSAGE_INDEX:
                bad.add(cid)
                continue
            _, _, index_cid, nbytes = _INDEX_HEAD.unpack_from(data, at)
            if index_cid != cid or nbytes % 16 or at + 15 + nbytes > n:
                bad.add(cid)
                continue
            pairs = np.frombuffer(data, dtype="<u8", count=nbytes // 8, offset=at + 15).reshape(-1, 2)
            rel = pairs[:, 1].astype(np.int64)
            if rel.size and (rel.min() < 0 or rel.max() + 31 > rlen):
                bad.add(cid)
                continue
            offsets[cid].append(base + rel)
            times[cid].append(pairs[:, 0])
    window = np.lib.stride_tricks.sliding_window_view  # rows of a window at each offset: one copy per message
    out: dict[str, tuple[Any, Any] | None] = {}
    for cid, topic in cids.items():
        if cid in bad:
            out[topic] = None
            continue
        if not offsets[cid]:
            out[topic] = (np.zeros(0, dtype=np.int64), np.zeros((0, 0), dtype=np.uint8))
            continue
        at = np.concatenate(offsets[cid])
        index_t = np.concatenate(times[cid])
        order = np.argsort(at, kind="stable")  # record (file) order
        at, index_t = at[order], index_t[order]
        heads = window(data, 31)[at]  # opcode, length, channel, sequence, log time, publish time
        lengths = np.ascontiguousarray(heads[:, 1:9]).view("<u8")[:, 0]
        channel = np.ascontiguousarray(heads[:, 9:11]).view("<u2")[:, 0]
        log_t = np.ascontiguousarray(heads[:, 15:23]).view("<u8")[:, 0]
        size = int(lengths[0]) - _MESSAGE_FIXED
        if ((heads[:, 0] != _OP_MESSAGE).any() or (lengths != lengths[0]).any() or size < 0
                or (channel != cid).any() or (log_t != index_t).any() or at[-1] + 31 + size > n):
            out[topic] = None
            continue
        by_time = np.argsort(log_t, kind="stable")  # log time order, ties in file order (as read_messages)
        at, log_t = at[by_time], log_t[by_time].astype(np.int64)
        if keep is not None:
            chosen = keep(log_t)
            at, log_t = at[chosen], log_t[chosen]
        out[topic] = (log_t, window(data, size)[at + 31] if size and rows else np.zeros((at.size, 0), np.uint8))
    return out


def reindex(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Make a killed writer's bag a finished one: rewrite its MCAP from the readable chunks, write metadata.yaml.

    The original file is kept as ``<name>_0.mcap.truncated``; the new ``<name>_0.mcap`` holds every message of
    the complete chunks (schemas and channels copied as they were), with summary and indexes, so every reader
    (``rosbags`` needs the MCAP footer) opens it. Returns the metadata written. ValueError if the folder already
    has a metadata.yaml or holds more than one .mcap file.
    """
    p = Path(path)
    if not p.is_dir():
        raise ValueError(f"{p} is not a bag folder")
    if (p / METADATA_FILE).exists():
        raise ValueError(f"{p / METADATA_FILE} exists already: the bag is finished")
    files = _mcap_files(p)
    if len(files) != 1:
        raise ValueError(f"reindex handles one .mcap file per bag, found {len(files)}")
    src = files[0]
    kept = src.with_name(src.name + ".truncated")
    os.replace(src, kept)
    scan = _Scan()
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    counts: dict[int, int] = {}
    t_min: int | None = None
    t_max: int | None = None
    with open(src, "wb") as out:
        w = McapWriter(out, chunk_size=DEFAULT_CHUNK_SIZE, compression=CompressionType.NONE)
        w.start(profile="ros2", library="satellite_sim.bag reindex")
        for msg in _scan_messages(kept, scan):
            ch = scan.channels.get(msg.channel_id)
            if ch is None:
                continue
            if ch.id not in channel_ids:
                sch = scan.schemas.get(ch.schema_id)
                if sch is not None and sch.id not in schema_ids:
                    schema_ids[sch.id] = w.register_schema(sch.name, sch.encoding, sch.data)
                channel_ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding,
                                                        schema_ids.get(ch.schema_id, 0), dict(ch.metadata))
            w.add_message(channel_ids[ch.id], msg.log_time, msg.data, msg.publish_time, msg.sequence)
            counts[ch.id] = counts.get(ch.id, 0) + 1
            t_min = msg.log_time if t_min is None else min(t_min, msg.log_time)
            t_max = msg.log_time if t_max is None else max(t_max, msg.log_time)
        # topics declared but without a readable message are kept too
        for ch in scan.channels.values():
            if ch.id not in channel_ids:
                sch = scan.schemas.get(ch.schema_id)
                if sch is not None and sch.id not in schema_ids:
                    schema_ids[sch.id] = w.register_schema(sch.name, sch.encoding, sch.data)
                channel_ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding,
                                                        schema_ids.get(ch.schema_id, 0), dict(ch.metadata))
        topics = []
        for cid, ch in scan.channels.items():
            sch = scan.schemas.get(ch.schema_id)
            mtype = sch.name if sch else ""
            qos = yaml.safe_load(ch.metadata.get("offered_qos_profiles", "") or "[]") or []
            topics.append((ch.topic, mtype, "cdr", normalize_qos(qos), ch.metadata.get("topic_type_hash", ""),
                           counts.get(cid, 0)))
        start = t_min or 0
        dur = (t_max - t_min) if t_min is not None and t_max is not None else 0
        total = sum(counts.values())
        info = {"rosbag2_bagfile_information": _metadata_dict(start, dur, total, topics, src.name)}
        w.add_metadata("rosbag2", {"serialized_metadata": yaml.safe_dump(info["rosbag2_bagfile_information"],
                                                                         sort_keys=False), "ROS_DISTRO": ROS_DISTRO})
        w.finish()
    _write_metadata_file(p, info)
    return info


# ---------------------------------------------------------------------------------------------------------------
# Checks
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Finding:
    """One problem found by :func:`check_bag`.

    ``kind`` is ``incomplete``, ``unreadable``, ``empty``, ``missing``, ``gap``, ``rate_drop`` or ``time_base``.
    Also ``fault``: a node's fault counters (:func:`satellite_sim.experiment.fault_findings`). ``start_ns`` and
    ``end_ns`` delimit it in message time; ``detail`` says what was expected and seen.
    """

    topic: str
    kind: str
    start_ns: int
    end_ns: int
    detail: str

    def __str__(self) -> str:
        """One line: topic, kind, times in s, detail."""
        return f"{self.topic}: {self.kind} {self.start_ns / NS:.3f}..{self.end_ns / NS:.3f} s: {self.detail}"


def _log_times(path: str | os.PathLike[str], topics: list[str]) -> dict[str, Any]:
    """The log times (ns, int64 arrays) of each topic of ``topics`` that has messages in the bag, any order.

    As tables (:func:`read_tables`) where the bag allows, else message by message (and every topic so found).
    """
    tables = read_tables(path, topics, data=False) if topics else {}
    times = {name: t.log_times for name, t in tables.items() if t is not None and t.log_times.size}
    if not tables or any(t is None for t in tables.values()):
        found: dict[str, list[int]] = {}
        wanted = None if not tables else [name for name, t in tables.items() if t is None]
        for topic, _, t_ns, _ in read_messages(path, topics=wanted, raw=True, log_time_order=False):
            found.setdefault(topic, []).append(t_ns)
        times.update({name: np.array(ts, dtype=np.int64) for name, ts in found.items()})
    return times


def _time_base_findings(times: Mapping[str, Any]) -> list[Finding]:
    """``time_base`` findings: the topics whose log times are on the other clock than most of the bag's messages.

    ``times``: topic -> its log times (ns, an int64 array, not empty).
    """
    wall = {name: int((ts >= WALL_CLOCK_NS).sum()) for name, ts in times.items()}
    n_wall = sum(wall.values())
    n_sim = sum(len(ts) for ts in times.values()) - n_wall
    if not n_wall or not n_sim:
        return []
    sim_majority = n_sim >= n_wall
    found = []
    for name, ts in sorted(times.items()):
        odd = wall[name] if sim_majority else len(ts) - wall[name]
        if odd:
            odd_ts = ts[(ts >= WALL_CLOCK_NS) == sim_majority]
            clock, other = ("wall-clock", "simulated") if sim_majority else ("simulated", "wall-clock")
            found.append(Finding(name, "time_base", int(odd_ts.min()), int(odd_ts.max()),
                                 f"{odd} of {len(ts)} log times are {clock} times in a bag of {other} time: a "
                                 "recorder or a node ran without use_sim_time in lockstep"))
    return found


def check_bag(path: str | os.PathLike[str], expected_rates: Mapping[str, float | None] | None = None,
              gap_factor: float = 3.0, rate_tolerance: float = 0.8, window_s: float = 1.0) -> list[Finding]:
    """Gaps and rate drops per topic, in message time (header stamps: simulated time in lockstep).

    First the bag itself: ``incomplete`` (its writer did not finish), ``unreadable`` (a corrupt chunk or a cut
    file: what comes after it is not read), ``empty`` (no message at all).

    ``expected_rates`` maps topic -> nominal rate in Hz (``None``: skip that topic); topics not in it are
    checked against their own median message interval. A ``gap`` is an interval between consecutive messages
    longer than ``gap_factor`` nominal periods; a ``rate_drop`` is a run of ``window_s`` windows (from the
    topic's first message to its last) holding fewer than ``rate_tolerance`` x nominal rate x window messages;
    a topic named in ``expected_rates`` with a rate but absent or empty is ``missing``. Findings are sorted by
    topic and time.

    A ``time_base`` finding names a topic logged in wall-clock time (:data:`WALL_CLOCK_NS` or later) in a bag
    whose other topics are in simulated time, or the reverse for the fewer messages: a lockstep run recorded by
    a recorder, or stamped by a node, without ``use_sim_time``. A topic whose own log times are on both clocks
    is not checked for gaps and rates (they would measure the distance between the clocks).
    """
    if gap_factor <= 1.0:
        raise ValueError(f"gap_factor must be > 1, got {gap_factor}")
    if not (0.0 < rate_tolerance <= 1.0):
        raise ValueError(f"rate_tolerance must be in (0, 1], got {rate_tolerance}")
    if window_s <= 0.0:
        raise ValueError(f"window_s must be > 0, got {window_s}")
    expected = dict(expected_rates or {})
    for name, rate in expected.items():
        if rate is not None and not rate > 0.0:
            raise ValueError(f"expected rate of {name} must be > 0 Hz or None, got {rate}")
    findings: list[Finding] = []
    info = bag_info(path)
    if not info["complete"]:
        findings.append(Finding("(bag)", "incomplete", info["start_ns"], info["end_ns"],
                                "the writer did not finish (killed?): no summary or index, the last chunk may be "
                                "lost; `space-robot reindex BAG` rewrites it from what is readable"))
    for warning in info.get("warnings", []):
        if ": corrupt chunk (" in warning:  # (a file that just ends early is the incomplete finding's)
            findings.append(Finding("(bag)", "unreadable", info["end_ns"], info["end_ns"], warning))
    if info["message_count"] == 0:
        findings.append(Finding("(bag)", "empty", 0, 0, "no messages"))
    times = _log_times(path, list(info["topics"]))
    for name, rate in expected.items():
        if rate is not None and name not in times:
            findings.append(Finding(name, "missing", 0, 0, f"no messages (expected {rate:g} Hz)"))
    findings += _time_base_findings(times)
    for name, ts in sorted(times.items()):
        if name in expected and expected[name] is None:
            continue
        ts = np.sort(ts)
        if ts[0] < WALL_CLOCK_NS <= ts[-1]:  # this topic's own times on both clocks: no period to check
            continue
        if len(ts) < 2:
            continue
        dts = np.diff(ts)
        positive = np.sort(dts[dts > 0])
        if name in expected:
            period = NS / float(expected[name])  # type: ignore[arg-type]
        elif positive.size:
            period = float(positive[positive.size // 2])
        else:
            continue
        rate = NS / period
        for i in np.flatnonzero(dts > gap_factor * period).tolist():
            a, d = int(ts[i]), int(dts[i])
            findings.append(Finding(name, "gap", a, a + d,
                                    f"{d / NS:.4f} s without a message (nominal period {period / NS:.4f} s)"))
        win = int(window_s * NS)
        need = rate_tolerance * rate * window_s
        start, end = int(ts[0]), int(ts[-1])
        nwin = max(1, int((end - start) // win))
        # sparse window counts: a topic may span a huge range (e.g. one wall-clock stamp among simulated ones);
        # windows without any message lie inside a gap, which is reported above
        windows, sizes = np.unique(np.minimum((ts - start) // win, nwin - 1), return_counts=True)
        counts: dict[int, int] = dict(zip(windows.tolist(), sizes.tolist(), strict=True))
        keys = sorted(counts)
        i = 0
        while i < len(keys):
            k = keys[i]
            if counts[k] < need and (end - start) >= win:
                j = i
                while j + 1 < len(keys) and keys[j + 1] == keys[j] + 1 and counts[keys[j + 1]] < need:
                    j += 1
                seen = sum(counts[keys[m]] for m in range(i, j + 1)) / ((j - i + 1) * window_s)
                findings.append(Finding(name, "rate_drop", start + k * win, start + (keys[j] + 1) * win,
                                        f"{seen:.1f} Hz < {rate_tolerance:.0%} of {rate:.1f} Hz"))
                i = j + 1
            else:
                i += 1
    findings.sort(key=lambda f: (f.topic, f.start_ns, f.kind))
    return findings

