"""A bag folder's ``metadata.yaml`` (rosbag2 Jazzy, version 9), its custom data, and its MCAP files (magic)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import yaml

ROSBAG2_VERSION = 9
"""rosbag2 metadata version written (ROS 2 Jazzy)."""
METADATA_FILE = "metadata.yaml"
ROS_DISTRO = "jazzy"
NS = 1_000_000_000
WALL_CLOCK_NS = 10 * 365 * 86400 * NS
"""Log times from this on (1980) are wall-clock times (since 1970); before it, simulated time (a run of 10 years)."""


MCAP_MAGIC = b"\x89MCAP0\r\n"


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


def custom_data_entries_error(entries: Sequence[str]) -> str | None:
    """Why ``entries`` are not ``key=value`` custom data (:func:`custom_data_from_entries`), or None if they are."""
    try:
        custom_data_from_entries(entries)
    except ValueError as exc:
        return str(exc)
    return None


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
