"""A dedicated decoder and encoder for ROS 2 ``sensor_msgs/msg/JointState`` in CDR (XCDR1).

Robot drivers publish joint states at 500 Hz or more, so a recording holds many more of them
than of depth images, and mcap_ros2's generic, schema-driven decoder (one Python call per
field and per float) is a visible part of reading one. This module decodes the standard
JointState layout directly: ``struct.unpack_from`` for the scalars, one ``np.frombuffer`` per
float64 sequence, one small step per joint name.

The bytes of a message (the CDR encapsulation of rmw_fastrtps, rmw_cyclonedds, rosbag2):

- bytes 0-1: the representation identifier, ``00 01`` CDR_LE or ``00 00`` CDR_BE; bytes 2-3:
  options, ignored. Any other identifier (PL_CDR, XCDR2, ...) raises
  ``UnsupportedEncapsulation``.
- then the body; every alignment is relative to its first byte (offset 4 of the message):

  ======================  ===========================================================
  header.stamp.sec        int32 (uint32 where the schema says so)
  header.stamp.nanosec    uint32
  header.frame_id         string: uint32 length counting the terminating NUL, the bytes
  name                    uint32 count, then ``count`` strings, each aligned to 4
  position                align 4, uint32 count, align 8 (only when count > 0), float64s
  velocity, effort        as position
  ======================  ===========================================================

The schema check ``is_standard_joint_state`` says when a channel's ``ros2msg`` schema has this
layout; any other JointState definition goes to the generic decoder.

``JointStateEncoder`` writes the same layout (CDR_LE), for the simulator's 500 Hz joint states:
the part after the stamp that depends only on the names is formed once.
"""

from __future__ import annotations

import re
import struct
from typing import NamedTuple

import numpy as np

__all__ = [
    "JointState",
    "JointStateEncoder",
    "NamesMemo",
    "UnsupportedEncapsulation",
    "decode_joint_state",
    "is_standard_joint_state",
    "joint_state_sec_unsigned",
]

JOINT_STATE_NAMES = frozenset({"sensor_msgs/msg/JointState", "sensor_msgs/JointState"})

# The start of the body (after the encapsulation header), offset 0 for alignment.
_BODY = 4
# stamp.sec, stamp.nanosec and the frame_id length: the body's first 12 bytes, always aligned.
_STAMP_LE = struct.Struct("<iII")
_STAMP_BE = struct.Struct(">iII")
_STAMP_UNSIGNED_LE = struct.Struct("<III")
_STAMP_UNSIGNED_BE = struct.Struct(">III")
_U32_LE = struct.Struct("<I").unpack_from
_U32_BE = struct.Struct(">I").unpack_from
_F64_LE = np.dtype("<f8")
_F64_BE = np.dtype(">f8")
_NATIVE_F64 = np.dtype(np.float64)


class UnsupportedEncapsulation(ValueError):
    """The message is not plain CDR_LE / CDR_BE (the caller may fall back to a generic decoder)."""


class Time(NamedTuple):
    sec: int
    nanosec: int


class Header(NamedTuple):
    stamp: Time
    frame_id: str


class JointState(NamedTuple):
    """A decoded ``sensor_msgs/msg/JointState``: the message's fields, flattened.

    ``position``, ``velocity`` and ``effort`` are native float64 arrays of their own (copies,
    empty when the message's sequence is). ``header`` gives the generic decoder's
    ``msg.header.stamp.sec`` / ``.nanosec`` / ``msg.header.frame_id`` access.
    """

    sec: int
    nanosec: int
    frame_id: str
    name: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray

    @property
    def header(self) -> Header:
        return Header(Time(self.sec, self.nanosec), self.frame_id)

    @property
    def stamp_ns(self) -> int:
        return self.sec * 1_000_000_000 + self.nanosec


class NamesMemo:
    """The joint names of the previous message of a stream, with their bytes.

    A driver sends the same names in every message, and reading them is most of the work of
    decoding a JointState; when the bytes of a message's name sequence (its count, the strings
    and the padding between them) equal the previous message's, its names are the same, so
    ``decode_joint_state`` takes them from here. The sequence starts 4-aligned in every message,
    so its padding, and so its reading, does not depend on where it starts.
    """

    __slots__ = ("last",)

    def __init__(self) -> None:
        # (little-endian, the sequence's bytes, its names), replaced as one object so that a
        # reader never sees the bytes of one message with the names of another
        self.last: tuple[bool, bytes, tuple[str, ...]] | None = None


def decode_joint_state(data: bytes, unsigned_sec: bool = False, memo: NamesMemo | None = None) -> JointState:
    """The JointState in ``data`` (CDR bytes of a message, with their encapsulation header).

    ``unsigned_sec`` reads ``header.stamp.sec`` as uint32 (a schema whose
    ``builtin_interfaces/Time`` says so) instead of ROS 2's int32. ``memo``, kept from one
    message of a stream to the next, saves reading names that repeat (the result is the same).

    Raises ``UnsupportedEncapsulation`` (a ``ValueError``) for an encapsulation other than
    CDR_LE / CDR_BE, and ``struct.error``, ``ValueError`` (``UnicodeDecodeError`` included) for
    data that is truncated or malformed. Bytes after the last field are ignored, as the
    generic decoder does.
    """
    if type(data) is not bytes:  # memoryview, bytearray: bytes has startswith and decode
        data = bytes(data)
    end = len(data)
    if end < _BODY:
        raise ValueError(f"{end} bytes: a CDR message has at least a 4-byte encapsulation header")
    if data[0] != 0 or data[1] > 1:
        raise UnsupportedEncapsulation(
            f"CDR encapsulation {data[:2].hex()} is not CDR_LE (0001) or CDR_BE (0000)"
        )
    little = data[1] == 1
    if little:
        stamp, u32, f64 = (_STAMP_UNSIGNED_LE if unsigned_sec else _STAMP_LE), _U32_LE, _F64_LE
    else:
        stamp, u32, f64 = (_STAMP_UNSIGNED_BE if unsigned_sec else _STAMP_BE), _U32_BE, _F64_BE
    sec, nanosec, length = stamp.unpack_from(data, _BODY)
    off = _BODY + 12 + length
    if off > end:
        raise ValueError(f"frame_id of {length} bytes runs past the end ({end} bytes)")
    # a length of 0 or 1 is the empty string (serialisers differ on whether it carries its NUL);
    # the NUL itself is not checked, as in the generic decoder
    frame_id = data[_BODY + 12 : off - 1].decode() if length > 1 else ""

    off += -off & 3  # _BODY is a multiple of 4: absolute and body alignment to 4 agree
    last = memo.last if memo is not None else None
    if last is not None and last[0] is little and data.startswith(last[1], off):
        names = last[2]
        off += len(last[1])
    else:
        start = off
        (count,) = u32(data, off)
        off += 4
        if count * 4 > end - off:  # every string takes at least its 4-byte length
            raise ValueError(f"{count} joint names cannot fit in {end - off} bytes")
        found = []
        for _ in range(count):
            off += -off & 3
            (length,) = u32(data, off)
            first = off + 4
            off = first + length
            if off > end:
                raise ValueError(f"a name of {length} bytes runs past the end ({end} bytes)")
            found.append(data[first : off - 1].decode() if length > 1 else "")
        names = tuple(found)
        if memo is not None:
            memo.last = (little, data[start:off], names)

    arrays = []
    for _ in range(3):  # position, velocity, effort
        off += -off & 3
        (count,) = u32(data, off)
        off += 4
        if count:
            off += (_BODY - off) & 7  # 8-byte alignment relative to the body, not the message
            # frombuffer raises ValueError when the buffer is short; astype copies into an
            # aligned, writable, native-order array that does not keep the message alive
            arrays.append(np.frombuffer(data, f64, count, off).astype(_NATIVE_F64))
            off += 8 * count
        else:
            # no alignment for an empty sequence: Fast-CDR, rosbags and mcap_ros2 agree
            arrays.append(np.empty(0, _NATIVE_F64))
    return JointState(sec, nanosec, frame_id, names, arrays[0], arrays[1], arrays[2])


# ----------------------------------------------------------------------------- the schema

# The standard definitions, as (type, name) per field, comments and constants left out.
_JOINT_STATE_FIELDS = (
    ("std_msgs/Header", "header"),
    ("string[]", "name"),
    ("float64[]", "position"),
    ("float64[]", "velocity"),
    ("float64[]", "effort"),
)
_HEADER_FIELDS = (("builtin_interfaces/Time", "stamp"), ("string", "frame_id"))
_TIME_FIELDS = {
    (("int32", "sec"), ("uint32", "nanosec")): False,
    (("uint32", "sec"), ("uint32", "nanosec")): True,
}
# Where a schema leaves builtin_interfaces/Time out, mcap_ros2 uses its own, with uint32 sec.
_BUILTIN_TIME_UNSIGNED = True
# mcap_ros2 splits a ros2msg schema at lines of 3 or more '=' and names each further
# definition with a "MSG: pkg/Type" line.
_SEPARATOR = re.compile(r"={3,}")
_MSG_LINE = re.compile(r"MSG:\s+(\S+)")


def _sections(text: str) -> tuple[tuple, dict[str, tuple]]:
    """(top-level fields, {"pkg/Type": fields}) of a ros2msg schema text; fields as tuples of
    whitespace-separated tokens per line, with comments and blank lines left out."""
    top: list[tuple[str, ...]] = []
    deps: dict[str, tuple] = {}
    current, name = top, None
    for line in text.splitlines():
        if _SEPARATOR.fullmatch(line):
            if name is not None:
                deps[name] = tuple(current)
            current, name = [], ""
            continue
        stripped = line.split("#", 1)[0].strip()
        if not stripped:
            continue
        match = _MSG_LINE.fullmatch(stripped)
        if match and name == "" and not current:
            parts = match.group(1).split("/")
            name = f"{parts[0]}/{parts[-1]}"  # "pkg/msg/Type" and "pkg/Type" name one type
            continue
        current.append(tuple(stripped.split()))
    if name is not None:
        deps[name] = tuple(current)
    return tuple(top), deps


def joint_state_sec_unsigned(schema_name: str, schema_text: str) -> bool | None:
    """For a standard JointState schema, whether its ``header.stamp.sec`` is uint32 (True) or
    int32 (False); None when the schema is not the standard JointState (another name, other
    fields, or a Header / Time that differs), which ``decode_joint_state`` must not read."""
    if schema_name not in JOINT_STATE_NAMES:
        return None
    top, deps = _sections(schema_text)
    if top != _JOINT_STATE_FIELDS or deps.get("std_msgs/Header") != _HEADER_FIELDS:
        return None
    time = deps.get("builtin_interfaces/Time")
    if time is None:
        return _BUILTIN_TIME_UNSIGNED
    return _TIME_FIELDS.get(time)


def is_standard_joint_state(schema_name: str, schema_text: str) -> bool:
    """True when a ``ros2msg`` schema is the standard ``sensor_msgs/msg/JointState`` (header,
    string[] name, float64[] position, velocity, effort; comments and spacing aside)."""
    return joint_state_sec_unsigned(schema_name, schema_text) is not None


def _cdr_string(text: str, offset: int) -> tuple[bytes, int]:
    """A CDR string at body offset ``offset`` (aligned to 4 there): its bytes and the new offset."""
    pad = -offset % 4
    raw = text.encode() + b"\0"
    out = b"\0" * pad + struct.pack("<I", len(raw)) + raw
    return out, offset + len(out)


class JointStateEncoder:
    """Standard ``sensor_msgs/msg/JointState`` messages to CDR_LE bytes, the layout of the module's
    docstring, byte for byte what mcap_ros2's generic serialiser writes (tests hold it to that).

    ``names`` (the joints) and ``frame_id`` are fixed per encoder; ``encode`` takes the stamp and
    the values (rad, rad/s, N m), each a sequence of floats (``velocity`` and ``effort`` may be
    empty).
    """

    def __init__(self, names, frame_id: str = ""):
        self.names = tuple(str(n) for n in names)
        frame, offset = _cdr_string(frame_id, 8)  # after stamp.sec and stamp.nanosec
        body = [frame, b"\0" * (-offset % 4)]
        offset += -offset % 4
        body.append(struct.pack("<I", len(self.names)))
        offset += 4
        for name in self.names:
            raw, offset = _cdr_string(name, offset)
            body.append(raw)
        self._after_stamp = b"".join(body)
        self._offset = offset  # the body offset where position begins

    @staticmethod
    def _float64s(values, offset: int) -> tuple[bytes, int]:
        arr = np.ascontiguousarray(values, dtype="<f8").reshape(-1)
        head = b"\0" * (-offset % 4) + struct.pack("<I", arr.size)
        offset += len(head)
        if arr.size:
            head += b"\0" * (-offset % 8)
            offset += -offset % 8
        data = arr.tobytes()
        return head + data, offset + len(data)

    def encode(self, sec: int, nanosec: int, position, velocity=(), effort=()) -> bytes:
        """The message's bytes (encapsulation header included) for a stamp of ``sec`` s and
        ``nanosec`` ns; ``position``, ``velocity``, ``effort``: (n,) floats each (n may differ)."""
        parts = [b"\x00\x01\x00\x00", struct.pack("<iI", sec, nanosec), self._after_stamp]
        offset = self._offset
        for values in (position, velocity, effort):
            raw, offset = self._float64s(values, offset)
            parts.append(raw)
        return b"".join(parts)
