"""Finishing a killed writer's bag, as ``ros2 bag reindex`` does, and recovering a damaged one (``--force``).

The MCAP file is rewritten from its whole chunks (:mod:`satellite_sim.bag.integrity` finds them: every chunk
whose CRC and records check, also past a corrupt one), and ``metadata.yaml`` written.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import yaml
from mcap.records import Channel
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter

from satellite_sim.bag.info import _custom_data_of
from satellite_sim.bag.integrity import ChunkRecord, FileReport, verify_file
from satellite_sim.bag.metadata import (
    METADATA_FILE,
    NS,
    ROS_DISTRO,
    _load_metadata,
    _mcap_files,
    _metadata_dict,
    _write_metadata_file,
)
from satellite_sim.bag.records import DATA_AT, chunk_header, chunk_records, message_records
from satellite_sim.bag.schemas import normalize_qos
from satellite_sim.bag.writer import DEFAULT_CHUNK_SIZE


def _chunk_messages(path: Path, chunk: ChunkRecord) -> Iterator[tuple[int, int, int, int, bytes]]:
    """``(channel, sequence, log_time, publish_time, data)`` of the messages of a whole chunk, in file order."""
    with open(path, "rb") as f:
        f.seek(chunk.offset)
        blob = f.read(chunk.length)
    records, start, stop = chunk_records(blob, chunk_header(blob, 0, len(blob)))
    for at, cid, seq, log_t, pub_t, end in message_records(records, start, stop):
        yield cid, seq, log_t, pub_t, records[at + DATA_AT:end]


def _compression_of(report: FileReport) -> CompressionType:
    """The compression of the file's first whole compressed chunk (none if it has none)."""
    for c in report.good_chunks:
        if c.compression:
            return {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4}.get(c.compression,
                                                                                  CompressionType.NONE)
    return CompressionType.NONE


def reindex(path: str | os.PathLike[str], force: bool = False) -> dict[str, Any]:
    """Make a bag whole from its whole chunks: rewrite its MCAP with summary and indexes, write metadata.yaml.

    Without ``force`` the bag must have no ``metadata.yaml`` (a killed writer's bag): the original file is kept as
    ``<name>_0.mcap.truncated``. With ``force`` a finished bag that is damaged (it lost its end, a chunk is
    corrupt, its summary is wrong: :func:`satellite_sim.bag.integrity.verify_bag`) is recovered too: the originals
    are kept as ``<name>_0.mcap.damaged`` and ``metadata.yaml.damaged``, and the old metadata's custom data is
    kept. The new ``<name>_0.mcap`` holds every message of every whole chunk (schemas and channels copied as they
    were), so every reader (``rosbags`` needs the MCAP footer) opens it; its chunks are compressed as the
    original's were (by the ``mcap`` library's writer, at its level).

    Returns the metadata written, and under ``recovery``: ``recovered`` (messages kept), ``expected`` (what the
    old metadata.yaml counted, or None), ``lost_from_ns`` (the log time from which messages were lost, or None),
    ``lost_topics`` and ``damage`` (the damage found, as text). ValueError if the folder already has a
    metadata.yaml (without ``force``) or holds more than one .mcap file.
    """
    p = Path(path)
    if not p.is_dir():
        raise ValueError(f"{p} is not a bag folder")
    meta_path = p / METADATA_FILE
    old_meta = None
    if meta_path.exists():
        if not force:
            raise ValueError(f"{meta_path} exists already: the bag is finished (if `space-robot info --check` "
                             "reports it damaged, `space-robot reindex --force` recovers it)")
        old_meta = _load_metadata(meta_path)
    files = _mcap_files(p)
    if len(files) != 1:
        raise ValueError(f"reindex handles one .mcap file per bag, found {len(files)}")
    src = files[0]
    report = verify_file(src, finished=old_meta is not None)
    if any(d.kind == "not_mcap" for d in report.damage):
        raise ValueError(f"{src}: not an MCAP file: nothing to recover")
    kept = src.with_name(src.name + (".damaged" if old_meta is not None else ".truncated"))
    os.replace(src, kept)
    if old_meta is not None:
        os.replace(meta_path, p / (METADATA_FILE + ".damaged"))
    channel_ids: dict[int, int] = {}
    schema_ids: dict[int, int] = {}
    counts: dict[int, int] = {}
    t_min: int | None = None
    t_max: int | None = None
    with open(src, "wb") as out:
        w = McapWriter(out, chunk_size=DEFAULT_CHUNK_SIZE, compression=_compression_of(report))
        w.start(profile="ros2", library="satellite_sim.bag reindex")

        def register(ch: Channel) -> None:
            """Write ``ch`` (and its schema, once) to the new file, under the ids it gets there."""
            sch = report.schemas.get(ch.schema_id)
            if sch is not None and sch.id not in schema_ids:
                schema_ids[sch.id] = w.register_schema(sch.name, sch.encoding, sch.data)
            channel_ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding,
                                                    schema_ids.get(ch.schema_id, 0), dict(ch.metadata))

        for chunk in report.good_chunks:
            for cid, seq, log_t, pub_t, data in _chunk_messages(kept, chunk):
                ch = report.channels.get(cid)
                if ch is None:
                    continue
                if cid not in channel_ids:
                    register(ch)
                w.add_message(channel_ids[cid], log_t, data, pub_t, seq)
                counts[cid] = counts.get(cid, 0) + 1
                t_min = log_t if t_min is None else min(t_min, log_t)
                t_max = log_t if t_max is None else max(t_max, log_t)
        # topics declared but without a readable message are kept too
        for ch in report.channels.values():
            if ch.id not in channel_ids:
                register(ch)
        topics = []
        for cid, ch in report.channels.items():
            sch = report.schemas.get(ch.schema_id)
            mtype = sch.name if sch else ""
            qos = yaml.safe_load(ch.metadata.get("offered_qos_profiles", "") or "[]") or []
            topics.append((ch.topic, mtype, "cdr", normalize_qos(qos), ch.metadata.get("topic_type_hash", ""),
                           counts.get(cid, 0)))
        start = t_min or 0
        dur = (t_max - t_min) if t_min is not None and t_max is not None else 0
        total = sum(counts.values())
        custom = _custom_data_of(old_meta) if old_meta is not None else None
        info = {"rosbag2_bagfile_information": _metadata_dict(start, dur, total, topics, src.name, custom)}
        w.add_metadata("rosbag2", {"serialized_metadata": yaml.safe_dump(info["rosbag2_bagfile_information"],
                                                                         sort_keys=False), "ROS_DISTRO": ROS_DISTRO})
        w.finish()
    _write_metadata_file(p, info)
    result: dict[str, Any] = dict(info)
    result["recovery"] = _recovery(report, old_meta, total, {report.channels[c].topic: n for c, n in counts.items()})
    return result


def _recovery(report: FileReport, old_meta: dict[str, Any] | None, total: int,
              counts: dict[str, int]) -> dict[str, Any]:
    """What :func:`reindex` kept and lost, against the old metadata.yaml's counts where there was one."""
    expected = int(old_meta["message_count"]) if old_meta is not None else None
    lost_topics: list[str] = []
    if old_meta is not None:
        lost_topics = sorted(t["topic_metadata"]["name"] for t in old_meta.get("topics_with_message_count", [])
                             if int(t["message_count"]) > counts.get(t["topic_metadata"]["name"], 0))
    bad = [c.start_ns for c in report.chunks if c.error]
    cut = [d for d in report.damage if d.kind in ("truncated", "incomplete", "corrupt_record") and d.lost != 0]
    if cut and report.data_end < 0:
        before = [c.end_ns for c in report.good_chunks if c.offset < cut[0].offset]
        bad.append(max(before) if before else 0)
    lost_from = min(bad) if bad and (expected is None or total < expected or lost_topics) else None
    return {"recovered": total, "expected": expected, "lost_from_ns": lost_from, "lost_topics": lost_topics,
            "damage": [str(d) for d in report.damage]}


def format_recovery(recovery: dict[str, Any]) -> str:
    """The lines ``space-robot reindex`` prints of a :func:`reindex` result's ``recovery``."""
    got, expected = recovery["recovered"], recovery["expected"]
    line = f"recovered {got} messages" + (f" of the {expected} metadata.yaml counted" if expected is not None else "")
    if recovery["lost_from_ns"] is not None:
        line += f"; lost from {recovery['lost_from_ns'] / NS:.3f} s on"
        if recovery["lost_topics"]:
            line += f" ({', '.join(recovery['lost_topics'])})"
    return "\n".join([line, *(f"  found: {d}" for d in recovery["damage"])])


@contextlib.contextmanager
def whole_copy(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Within: a recovered copy of a damaged bag folder (:func:`reindex` with ``force``), in a temporary folder.

    How readers read what is whole of a damaged bag (``--allow-damaged``), the bag itself left as it is.
    """
    p = Path(path)
    if not p.is_dir():
        raise ValueError(f"{p}: a damaged bag is read from its folder, not an .mcap file alone")
    with tempfile.TemporaryDirectory(prefix="whole_") as tmp:
        copy = Path(tmp) / p.name
        copy.mkdir()
        for f in [*_mcap_files(p), p / METADATA_FILE]:
            if f.is_file():
                shutil.copy2(f, copy / f.name)
        reindex(copy, force=True)
        yield copy
