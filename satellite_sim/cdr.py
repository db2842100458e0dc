"""Fast CDR encoders for the fixed-layout messages the offline runner records.

``rclpy.serialization.serialize_message`` costs 12-16 us per message here (building the Python message object
dominates); the offline experiment writes about ten messages per simulated millisecond, which would make the
serialisation alone slower than the physics. For messages whose layout is fixed once the frame ids, joint names
and array lengths are fixed, the CDR bytes are one ``struct.pack`` (~0.3 us). ``test/test_cdr.py`` checks every
encoder byte for byte against ``serialize_message``.

CDR as written by rmw_fastrtps (XCDR1, little endian): a 4-byte encapsulation header ``00 01 00 00``, then the
fields in order, each primitive aligned to its size relative to the end of the encapsulation header; a string is
a uint32 length (bytes including the terminating NUL), its bytes and the NUL; a sequence is a uint32 count then
its elements; fixed arrays have no count. The payload is padded to a multiple of 8 bytes.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import Any

_ENCAPSULATION = b"\x00\x01\x00\x00"


class _Layout:
    """Builds a ``struct`` format by appending fields with CDR alignment; constant parts are pre-packed."""

    def __init__(self) -> None:
        self.fmt = "<4s"
        self.offset = 0  # relative to the end of the encapsulation header
        self.constants: list[tuple[int, object]] = []  # (argument index, value) for pre-filled fields
        self.n_args = 1

    def _align(self, size: int) -> None:
        pad = (-self.offset) % size
        if pad:
            self.fmt += f"{pad}x"
            self.offset += pad

    def prim(self, code: str, size: int, value: object = None) -> None:
        self._align(size)
        self.fmt += code
        self.offset += size
        if value is not None:
            self.constants.append((self.n_args, value))
        self.n_args += 1

    def string(self, text: str) -> None:
        data = text.encode("utf-8") + b"\x00"
        self.prim("I", 4, len(data))
        self.fmt += f"{len(data)}s"
        self.offset += len(data)
        self.constants.append((self.n_args, data))
        self.n_args += 1

    def doubles(self, n: int) -> None:
        for _ in range(n):
            self.prim("d", 8)

    def header(self, frame_id: str) -> None:
        self.prim("i", 4)  # stamp.sec
        self.prim("I", 4)  # stamp.nanosec
        self.string(frame_id)


class Encoder:
    """``encode(sec, nanosec, *values) -> bytes`` for one message layout (see the ``*_encoder`` factories)."""

    def __init__(self, layout: _Layout) -> None:
        """Compile ``layout`` into a ``struct.Struct`` and the list of variable argument slots."""
        layout._align(8)  # rmw_fastrtps pads the payload to a multiple of 8 bytes
        self._struct = struct.Struct(layout.fmt)
        self._template: list[object] = [None] * layout.n_args
        self._template[0] = _ENCAPSULATION
        fixed = {0}
        for index, value in layout.constants:
            self._template[index] = value
            fixed.add(index)
        self._free = [i for i in range(layout.n_args) if i not in fixed]
        self.size = self._struct.size

    def encode(self, *values: float) -> bytes:
        """Pack the variable fields, in message order, into CDR bytes."""
        args = self._template.copy()
        if len(values) != len(self._free):
            raise ValueError(f"expected {len(self._free)} values, got {len(values)}")
        for slot, value in zip(self._free, values, strict=True):
            args[slot] = value
        return self._struct.pack(*args)


def stamped_doubles_encoder(frame_id: str, n: int) -> Encoder:
    """Header + ``n`` doubles: PointStamped / Vector3Stamped (3), WrenchStamped (6), PoseStamped (7)."""
    layout = _Layout()
    layout.header(frame_id)
    layout.doubles(n)
    return Encoder(layout)


def float64_encoder() -> Encoder:
    """``std_msgs/msg/Float64``: ``encode(value)``."""
    layout = _Layout()
    layout.doubles(1)
    return Encoder(layout)


def clock_encoder() -> Encoder:
    """``rosgraph_msgs/msg/Clock``: ``encode(sec, nanosec)``."""
    layout = _Layout()
    layout.prim("i", 4)
    layout.prim("I", 4)
    return Encoder(layout)


def odometry_encoder(frame_id: str, child_frame_id: str) -> Encoder:
    """``nav_msgs/msg/Odometry``: ``encode(sec, nsec, px, py, pz, qx, qy, qz, qw, *cov36, vx..wz, *cov36)``."""
    layout = _Layout()
    layout.header(frame_id)
    layout.string(child_frame_id)
    layout.doubles(7 + 36 + 6 + 36)
    return Encoder(layout)


def joint_state_encoder(frame_id: str, names: Sequence[str], n_position: int, n_velocity: int,
                        n_effort: int) -> Encoder:
    """``sensor_msgs/msg/JointState`` with fixed names and array lengths: ``encode(sec, nsec, *pos, *vel, *eff)``.

    Only layouts verified against rmw_fastrtps are accepted: an empty ``position`` followed by a non-empty
    array is padded differently by Fast CDR (not by the plain CDR rule), so it is refused; serialise such a
    message (e.g. ``/arm/effort_cmd``, name + effort only) with ``rclpy.serialization`` instead.
    """
    if n_position == 0 and (n_velocity or n_effort):
        raise ValueError("joint_state_encoder: empty position with non-empty velocity/effort is not supported")
    layout = _Layout()
    layout.header(frame_id)
    layout.prim("I", 4, len(names))
    for name in names:
        layout.string(name)
    for n in (n_position, n_velocity, n_effort):
        layout.prim("I", 4, n)
        layout._align(8)  # Fast CDR aligns to the element size after the count, even for an empty sequence
        layout.doubles(n)
    return Encoder(layout)


_HEAD = struct.Struct("<iII")


def stamped_doubles_decoder(n: int, skip_strings: int = 0) -> Any:
    """Decoder of CDR bytes ``header (+ skip_strings strings) + n doubles`` -> ``(stamp_ns, (d1, ..., dn))``.

    Reads PointStamped / Vector3Stamped (3), WrenchStamped (6), PoseStamped (7) and, with ``skip_strings=1``,
    the leading pose of an Odometry (7 of its doubles), without building a message object (~1 us instead of
    ~10 us for ``deserialize_message``). Raises ``ValueError`` on bytes too short for the layout.
    """
    body = struct.Struct(f"<{n}d")

    def decode(data: bytes) -> tuple[int, tuple[float, ...]]:
        try:
            sec, nsec, length = _HEAD.unpack_from(data, 4)
            offset = 12 + length  # relative to the end of the encapsulation header
            for _ in range(skip_strings):
                offset += (-offset) % 4
                (length,) = struct.unpack_from("<I", data, 4 + offset)
                offset += 4 + length
            offset += (-offset) % 8
            return sec * 1_000_000_000 + nsec, body.unpack_from(data, 4 + offset)
        except struct.error as exc:
            raise ValueError(f"CDR bytes too short for a header and {n} doubles: {exc}") from exc

    return decode


def float64_decoder(data: bytes) -> float:
    """``std_msgs/msg/Float64`` CDR bytes -> value."""
    try:
        return struct.unpack_from("<d", data, 4)[0]
    except struct.error as exc:
        raise ValueError(f"CDR bytes too short for a Float64: {exc}") from exc
