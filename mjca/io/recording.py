"""Read a recorded session (ROS 2 or Foxglove MCAP) into depth frames synchronised with joint states.

Input: one ``.mcap`` file, or a rosbag2 folder (``metadata.yaml`` and the ``.mcap`` file(s) it
lists; a split bag's files are merged in log-time order). Files are only ever opened read-only.

Formats understood:
- ROS 2 (rosbag2 MCAP, ``cdr`` messages, ``ros2msg`` schemas): ``sensor_msgs/msg/Image`` depth
  (``16UC1`` mm, 0 invalid; ``32FC1`` m), ``sensor_msgs/msg/CompressedImage`` with format
  ``16UC1; png compressed`` / ``16UC1; tiff compressed`` (kinect2_bridge) or image_transport's
  ``compressedDepth`` (a 12-byte ConfigHeader, int32 format + float32 depthQuantA, depthQuantB,
  then a PNG: 16UC1 mm as is, 32FC1 as quantised inverse depth, depth = A / (value - B), 0 invalid;
  the RVL variant is not supported), ``sensor_msgs/msg/CameraInfo``, ``sensor_msgs/msg/JointState``
  and ``tf2_msgs/msg/TFMessage``.
- Foxglove (``protobuf``): ``foxglove.RawImage`` (16UC1 / 32FC1, little-endian, ``step`` honoured),
  ``foxglove.CameraCalibration``, ``foxglove.FrameTransform(s)`` and ``foxglove.JointStates``;
  and mjca's own ``mjca.JointState`` (``json`` messages, ``jsonschema`` schema
  ``JOINT_STATE_SCHEMA``): ``{"timestamp": {"sec": int, "nsec": int}, "name": [str],
  "position": [rad], "velocity": [rad/s] (optional)}``. The timestamp is Foxglove's JSON time.

Depth comes out as ``uint16`` mm or ``float32`` m (NaN or 0 invalid). A 32FC1 frame whose median
valid value exceeds 20 is in millimetres (a raw libfreenect2 float image): it is converted to m
and counted (``stats.depth_mm_converted``).

Topics, found by message type (each overridable):
- depth: an image topic whose first message is a depth image (above). Where several are, those
  with "depth" in their name win (kinect2_bridge's ``image_ir`` is 16UC1 too), and one stream
  recorded both raw and compressed (``X`` and ``X/compressed``) counts once, as ``X``. More than
  one left is an error that lists them.
- camera_info: the CameraInfo / CameraCalibration topic in the depth topic's namespace (its
  parent, after dropping a ``/compressed`` or ``/compressedDepth`` suffix: ``/kinect2/sd`` for
  ``/kinect2/sd/image_depth_rect``); for a Foxglove RawImage also the only CameraCalibration.
- joints: the JointState topic; where there are several, the one whose messages hold all the
  robot's joints (decided in ``frames``).
- TF: every TFMessage / FrameTransform(s) topic; those whose name ends in ``tf_static`` are static.

Intrinsics (SPEC 1): the first CameraInfo message. A rectified depth topic (name containing
``rect``) uses P (fx = P[0], fy = P[5], cx = P[2], cy = P[6]) and ignores D, as ROS's
image_geometry does (K where P is all zero); a raw one uses K and D (plumb_bob, or
rational_polynomial whose k4-k6 are zero). Intrinsics given by the caller win.

Camera pose: T_base_camera, the TF chain from the robot's base frame (URDF root) to the depth
image's header frame_id, at the first depth frame: static transforms from the ``tf_static``
topics, and for each dynamic edge the sample whose stamp is nearest to the first depth frame's
stamp (no interpolation; a camera that moves during the recording is not followed). The two
frames may hang from a common ancestor (e.g. ``world``). A pose given by the caller wins.

Synchronisation: messages are taken in log-time order. Joint states are matched to the robot by
name and interpolated linearly to each image's header stamp between the states either side of
it, when both are within ``max_state_age`` of it (a state at exactly the stamp is used as is);
otherwise the frame is skipped and counted, never guessed. Skip reasons, checked in this order:
``zero_stamp`` (header stamp 0), ``no_joint_state``, ``bad_image`` (a malformed image message),
``empty_depth`` (no valid pixel: all zero or NaN). Joint-state messages lacking some of the
robot's joints (a gripper's own states on ``/joint_states``), malformed, or stamped 0 are
ignored and counted (``stats.joint_states_ignored``). Header stamps going backwards are counted
per topic, not fatal. An image waits for a joint state at or after its stamp for at most
``MAX_PENDING_IMAGES`` images; joint states are kept for ``max(2 s, 2 max_state_age)``: memory
stays bounded however long the recording.

Truncated recordings (no intact end): the readable part is salvaged with mcap's non-seeking
stream reader, up to the first unreadable record; ``stats.truncated`` is set and
``stats.messages_recovered`` says how many messages were readable. That is a warning, not an
error.

Every problem with the input is a ``RecordingError`` (a ``ValueError``) whose one-line message
names the file, topic or field.
"""

from __future__ import annotations

import bisect
import json
import math
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np

from ..camera import CameraIntrinsics
from ..transforms import check_transform, make_transform, quaternion_xyzw_to_matrix
from ._decode import (
    CAMERA_INFO_TYPES,
    FOX_CALIBRATION,
    FOX_RAW_IMAGE,
    IMAGE_TYPES,
    JOINT_TYPES,
    ROS_COMPRESSED,
    SUPPORTED_DEPTH,
    TF_TYPES,
    ImageMsg,
    camera_info_msg,
    decode_depth,
    depth_codec,
    has_valid_depth,
    image_msg,
    joint_state_msg,
    normalise_type,
    strip_frame,
    transform_msgs,
)
from ._source import BadMessage, Channel, McapFile, ReadLog, find_mcap_files, merged_messages
from .errors import RecordingError

__all__ = [
    "JOINT_STATE_MESSAGE_ENCODING",
    "JOINT_STATE_SCHEMA",
    "JOINT_STATE_SCHEMA_ENCODING",
    "JOINT_STATE_SCHEMA_NAME",
    "MAX_PENDING_IMAGES",
    "RawMessage",
    "Recording",
    "RecordingError",
    "RecordingInfo",
    "RecordingStats",
    "SyncedFrame",
    "TopicInfo",
    "info",
    "joint_state_json",
    "open_recording",
]

JOINT_STATE_SCHEMA_NAME = "mjca.JointState"
JOINT_STATE_SCHEMA_ENCODING = "jsonschema"
JOINT_STATE_MESSAGE_ENCODING = "json"
JOINT_STATE_SCHEMA: dict[str, Any] = {
    "$schema": "http://json-schema.org/draft-07/schema#",
    "title": "mjca.JointState",
    "description": "Positions (and optionally velocities) of named robot joints at one time",
    "type": "object",
    "properties": {
        "timestamp": {
            "type": "object",
            "title": "time",
            "description": "Time the state was measured: sec + nsec / 1e9 s since the epoch (Foxglove JSON time)",
            "properties": {
                "sec": {"type": "integer", "minimum": 0},
                "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
            },
            "required": ["sec", "nsec"],
        },
        "name": {"type": "array", "items": {"type": "string"}, "description": "Joint names, as in the URDF"},
        "position": {
            "type": "array",
            "items": {"type": "number"},
            "description": "Joint positions, rad (m for prismatic joints), one per name",
        },
        "velocity": {
            "type": "array",
            "items": {"type": "number"},
            "description": "Joint velocities, rad/s (m/s for prismatic joints), one per name; optional",
        },
    },
    "required": ["timestamp", "name", "position"],
}

MAX_PENDING_IMAGES = 32
_STATE_WINDOW_NS = 2_000_000_000
_MAX_STATES = 200_000
_TF_HORIZON_NS = 1_000_000_000
_JOINT_PEEK = 20
_HINT_POSE = "give the camera pose (--camera-pose FILE.toml)"
_HINT_INTRINSICS = "give the intrinsics (--intrinsics FILE.toml)"


def joint_state_json(
    stamp_ns: int, names: Sequence[str], position: Sequence[float], velocity: Sequence[float] | None = None
) -> bytes:
    """One ``mjca.JointState`` message (JSON bytes) for a writer: ``stamp_ns`` (ns, >= 0),
    joint ``names``, ``position`` (rad, or m for a prismatic joint) and optional ``velocity``
    (rad/s or m/s), one value per name."""
    stamp_ns = int(stamp_ns)
    if stamp_ns < 0:
        raise ValueError(f"stamp_ns must be >= 0, got {stamp_ns}")
    names = [str(n) for n in names]
    position = [float(v) for v in position]
    if len(position) != len(names):
        raise ValueError(f"{len(names)} names but {len(position)} positions")
    msg: dict[str, Any] = {
        "timestamp": {"sec": stamp_ns // 1_000_000_000, "nsec": stamp_ns % 1_000_000_000},
        "name": names,
        "position": position,
    }
    if velocity is not None:
        velocity = [float(v) for v in velocity]
        if len(velocity) != len(names):
            raise ValueError(f"{len(names)} names but {len(velocity)} velocities")
        msg["velocity"] = velocity
    return json.dumps(msg, allow_nan=False).encode()


@dataclass(frozen=True)
class TopicInfo:
    """One topic of a recording.

    Attributes:
        name: the topic. schema_name: the message type (e.g. ``sensor_msgs/msg/Image``).
        schema_encoding: ``ros2msg``, ``protobuf``, ``jsonschema``... message_encoding: ``cdr``,
        ``protobuf``, ``json``... count: messages (readable ones, for a truncated file).
        image_encoding: for image topics that were looked at, the first message's encoding
            (CompressedImage: its format); None otherwise.
    """

    name: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    count: int
    image_encoding: str | None = None


@dataclass
class RecordingStats:
    """What reading a recording met; ``frames`` fills it as it goes.

    Attributes:
        frames_read: depth messages read. frames_yielded: frames handed out.
        skipped: reason -> frames skipped (``zero_stamp``, ``no_joint_state``, ``bad_image``,
            ``empty_depth``).
        stamps_backwards: topic -> header stamps earlier than the topic's previous one.
        joint_states_read: joint-state messages used. joint_states_ignored: joint-state
            messages without all the robot's joints, malformed or stamped 0.
        depth_mm_converted: 32FC1 frames found in mm and converted to m.
        log_time_disorder: messages an unindexed file held too far out of log-time order.
        truncated: the recording did not read to its end (a warning: what was readable is used).
        messages_recovered: messages readable in the recording (all of them, unless truncated).
        warnings: one line each, e.g. where a file was cut.
    """

    frames_read: int = 0
    frames_yielded: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    stamps_backwards: dict[str, int] = field(default_factory=dict)
    joint_states_read: int = 0
    joint_states_ignored: int = 0
    depth_mm_converted: int = 0
    log_time_disorder: int = 0
    truncated: bool = False
    messages_recovered: int = 0
    warnings: list[str] = field(default_factory=list)

    def skip(self, reason: str) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1

    def backwards(self, topic: str) -> None:
        self.stamps_backwards[topic] = self.stamps_backwards.get(topic, 0) + 1

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class SyncedFrame:
    """One depth frame with the robot's joint state at its stamp.

    Attributes:
        index: 0-based position of the image on the depth topic (skipped frames leave gaps).
        stamp, stamp_ns: the image's header stamp, s and ns.
        log_time, log_time_ns: when it was recorded, s and ns.
        depth: (H, W) ``uint16`` mm (0 invalid) or ``float32`` m (0 / NaN invalid).
        q: (n,) joint positions at ``stamp``, rad, in the order of the ``joint_names`` asked for.
        qd: (n,) joint velocities at ``stamp``, rad/s, or None where the states hold none.
        frame_id: the image's header frame_id (the camera's optical frame).
    """

    index: int
    stamp: float
    stamp_ns: int
    log_time: float
    log_time_ns: int
    depth: np.ndarray
    q: np.ndarray
    qd: np.ndarray | None
    frame_id: str


@dataclass(frozen=True)
class RawMessage:
    """One message as recorded, for copying it through unchanged (log_time, publish_time: ns)."""

    topic: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes
    message_encoding: str
    data: bytes
    log_time: int
    publish_time: int
    channel_metadata: dict[str, str]


@dataclass(frozen=True)
class RecordingInfo:
    """What ``mjca info`` shows: topics, time range, the topics chosen for each role (or why
    none could be), and whether the recording was cut short."""

    path: str
    files: tuple[str, ...]
    topics: tuple[TopicInfo, ...]
    start_time: float | None
    end_time: float | None
    duration: float
    roles: dict[str, str | None]
    role_errors: dict[str, str]
    tf_topics: tuple[str, ...]
    truncated: bool
    messages_recovered: int
    warnings: tuple[str, ...]

    def as_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["files"] = list(self.files)
        out["topics"] = [asdict(t) for t in self.topics]
        out["tf_topics"] = list(self.tf_topics)
        out["warnings"] = list(self.warnings)
        return out


@dataclass(frozen=True)
class _Peek:
    """The first message of an image topic."""

    codec: str | None
    encoding: str
    stamp_ns: int
    frame_id: str
    log_time_ns: int
    width: int
    height: int


@dataclass
class _Pending:
    index: int
    img: ImageMsg
    codec: str
    log_time_ns: int


def _base_topic(topic: str) -> str:
    """An image topic without its image_transport suffix."""
    for suffix in ("/compressedDepth", "/compressed"):
        if topic.endswith(suffix) and len(topic) > len(suffix):
            return topic[: -len(suffix)]
    return topic


def _namespace(topic: str) -> str:
    base = _base_topic(topic).rstrip("/")
    parent = base.rsplit("/", 1)[0] if "/" in base else ""
    return parent or "/"


def open_recording(
    path: str | Path,
    *,
    depth_topic: str | None = None,
    camera_info_topic: str | None = None,
    joints_topic: str | None = None,
) -> "Recording":
    """Open a recording (an ``.mcap`` file or a rosbag2 folder) and choose its topics.

    Raises ``RecordingError`` for a file that is not an MCAP, a recording without a depth topic
    (or with several), an unsupported encoding on the depth topic, or an override topic that is
    missing or of the wrong type. A camera-info or joint-state topic that cannot be found is an
    error only where it is needed (``intrinsics``, ``frames``).
    """
    return Recording(
        path, depth_topic=depth_topic, camera_info_topic=camera_info_topic, joints_topic=joints_topic, strict=True
    )


def info(
    path: str | Path,
    *,
    depth_topic: str | None = None,
    camera_info_topic: str | None = None,
    joints_topic: str | None = None,
) -> RecordingInfo:
    """``RecordingInfo`` of a recording; roles that cannot be resolved carry their error instead
    of raising it. A file that is not a recording still raises ``RecordingError``."""
    rec = Recording(
        path, depth_topic=depth_topic, camera_info_topic=camera_info_topic, joints_topic=joints_topic, strict=False
    )
    return rec.info()


class Recording:
    """A recorded session: its topics, calibration and synchronised frames.

    Build it with ``open_recording``. Attributes:
        path: what was opened. files: the MCAP file(s).
        topics: list of ``TopicInfo``, by name.
        roles: ``{"depth", "camera_info", "joints"}`` -> the topic chosen, or None (see
            ``role_errors``). tf_topics: the TF topics.
        start_time, end_time (s, log time of the first and last message, None when empty),
        duration (s).
        truncated: a file did not read to its end. messages_recovered: readable messages.
        stats: ``RecordingStats`` of the latest ``frames`` pass.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        depth_topic: str | None = None,
        camera_info_topic: str | None = None,
        joints_topic: str | None = None,
        strict: bool = True,
    ):
        self.path = Path(path)
        self._files = [McapFile(p) for p in find_mcap_files(self.path)]
        self.files = tuple(f.path for f in self._files)
        self._problems: list[str] = [p for f in self._files for p in f.problems]
        self.truncated = any(f.truncated for f in self._files)
        if self.truncated and not self._problems:
            self._problems.append(f"{self.path}: truncated (no intact end)")
        self.messages_recovered = sum(f.message_count for f in self._files)
        self._channels: dict[str, Channel] = {}
        counts: dict[str, int] = {}
        for file in self._files:
            for topic, channel in file.topic_channels.items():
                self._channels.setdefault(topic, channel)
                counts[topic] = counts.get(topic, 0) + file.counts.get(topic, 0)
        self._counts = counts
        self._types = {t: normalise_type(c.schema_name) for t, c in self._channels.items()}
        starts = [f.start_ns for f in self._files if f.start_ns is not None]
        ends = [f.end_ns for f in self._files if f.end_ns is not None]
        self._start_ns = min(starts) if starts else None
        self._end_ns = max(ends) if ends else None
        self._peeks: dict[str, _Peek] = {}
        self.stats = RecordingStats(
            truncated=self.truncated, messages_recovered=self.messages_recovered, warnings=list(self._problems)
        )

        self.roles: dict[str, str | None] = {"depth": None, "camera_info": None, "joints": None}
        self.role_errors: dict[str, str] = {}
        self.tf_topics: tuple[str, ...] = tuple(
            t for t in sorted(self._channels) if self._types[t] in TF_TYPES and counts[t] > 0
        )
        choosers = (
            ("depth", lambda: self._choose_depth(depth_topic, peek_all=not strict or depth_topic is None)),
            ("camera_info", lambda: self._choose_camera_info(camera_info_topic)),
            ("joints", lambda: self._choose_joints(joints_topic)),
        )
        for role, choose in choosers:
            try:
                self.roles[role] = choose()
            except RecordingError as exc:
                overridden = {"depth": depth_topic, "camera_info": camera_info_topic, "joints": joints_topic}[role]
                if strict and (role == "depth" or overridden is not None):
                    raise
                self.role_errors[role] = str(exc)

    # ------------------------------------------------------------------ topics

    @property
    def topics(self) -> list[TopicInfo]:
        out = []
        for name in sorted(self._channels):
            channel = self._channels[name]
            peek = self._peeks.get(name)
            out.append(
                TopicInfo(
                    name, channel.schema_name, channel.schema_encoding, channel.message_encoding,
                    self._counts.get(name, 0), peek.encoding if peek is not None else None,
                )
            )
        return out

    @property
    def camera_frame(self) -> str:
        """The depth images' header frame_id (the camera's optical frame, without a leading
        '/'), from the first depth message; "" where it is empty."""
        return strip_frame(self._peek_image(self._require("depth")).frame_id)

    def topic(self, name: str) -> TopicInfo:
        for t in self.topics:
            if t.name == name:
                return t
        known = ", ".join(sorted(self._channels)) or "none"
        raise RecordingError(f"{self.path}: no topic {name!r} (topics: {known})")

    @property
    def start_time(self) -> float | None:
        return None if self._start_ns is None else self._start_ns / 1e9

    @property
    def end_time(self) -> float | None:
        return None if self._end_ns is None else self._end_ns / 1e9

    @property
    def duration(self) -> float:
        if self._start_ns is None or self._end_ns is None:
            return 0.0
        return (self._end_ns - self._start_ns) / 1e9

    def info(self) -> RecordingInfo:
        return RecordingInfo(
            path=str(self.path),
            files=tuple(str(p) for p in self.files),
            topics=tuple(self.topics),
            start_time=self.start_time,
            end_time=self.end_time,
            duration=self.duration,
            roles=dict(self.roles),
            role_errors=dict(self.role_errors),
            tf_topics=self.tf_topics,
            truncated=self.truncated,
            messages_recovered=self.messages_recovered,
            warnings=tuple(self._problems),
        )

    def __repr__(self) -> str:
        return f"Recording({str(self.path)!r}, roles={self.roles}, duration={self.duration:.3f} s)"

    def _messages(self, topics: set[str] | None, log: ReadLog) -> Iterator[tuple[Channel, Any]]:
        return merged_messages(self._files, topics, log)

    def _first_messages(self, topic: str, n: int) -> list[tuple[Channel, Any]]:
        out = []
        for item in self._messages({topic}, ReadLog()):
            out.append(item)
            if len(out) >= n:
                break
        return out

    def _need_topic(self, topic: str, types: Iterable[str], argument: str) -> None:
        if topic not in self._channels:
            raise RecordingError(
                f"{self.path}: {argument} {topic!r} is not in the recording "
                f"(topics: {', '.join(sorted(self._channels)) or 'none'})"
            )
        if self._types[topic] not in types:
            raise RecordingError(
                f"{self.path}: {argument} {topic!r} holds {self._channels[topic].schema_name or 'schemaless'} "
                f"messages, not {' or '.join(sorted(types))}"
            )
        if self._counts.get(topic, 0) == 0:
            raise RecordingError(f"{self.path}: {argument} {topic!r} has no messages")

    def _peek_image(self, topic: str) -> _Peek:
        peek = self._peeks.get(topic)
        if peek is not None:
            return peek
        first = self._first_messages(topic, 1)
        if not first:
            raise RecordingError(f"{self.path}: image topic {topic!r} has no readable messages")
        channel, message = first[0]
        try:
            img = image_msg(self._types[topic], channel.decode(message.data))
        except BadMessage as exc:
            raise RecordingError(f"{self.path}: {exc}") from None
        peek = _Peek(
            depth_codec(img), img.encoding, img.stamp_ns, img.frame_id, message.log_time, img.width, img.height
        )
        self._peeks[topic] = peek
        return peek

    def _unsupported(self, topic: str, encoding: str) -> RecordingError:
        return RecordingError(
            f"{self.path}: topic {topic!r}: unsupported depth image encoding {encoding!r} "
            f"(supported: {SUPPORTED_DEPTH})"
        )

    # ------------------------------------------------------------------ roles

    def _choose_depth(self, override: str | None, peek_all: bool) -> str:
        image_topics = [t for t in sorted(self._channels) if self._types[t] in IMAGE_TYPES and self._counts[t] > 0]
        if override is not None:
            if peek_all:
                for t in image_topics:
                    if t != override:
                        self._try_peek(t)
            self._need_topic(override, IMAGE_TYPES, "depth_topic")
            peek = self._peek_image(override)
            if peek.codec is None or peek.codec == "rvl":
                raise self._unsupported(override, peek.encoding)
            return override
        candidates = []
        for t in image_topics:
            peek = self._try_peek(t)
            if peek is not None and peek.codec is not None and peek.codec != "rvl":
                candidates.append(t)
        if not candidates:
            found = ", ".join(
                f"{t} ({self._peeks[t].encoding if t in self._peeks else self._channels[t].schema_name})"
                for t in image_topics
            )
            raise RecordingError(
                f"{self.path}: no depth image topic ({SUPPORTED_DEPTH}); image topics: {found or 'none'}"
            )
        named = [t for t in candidates if "depth" in t.lower()]
        if named:
            candidates = named
        groups: dict[str, list[str]] = {}
        for t in candidates:
            groups.setdefault(_base_topic(t), []).append(t)
        chosen = sorted(min(g, key=lambda t: (self._types[t] == ROS_COMPRESSED, t)) for g in groups.values())
        if len(chosen) > 1:
            raise RecordingError(
                f"{self.path}: several depth image topics: {', '.join(chosen)}; "
                "choose one with depth_topic (--depth-topic)"
            )
        return chosen[0]

    def _try_peek(self, topic: str) -> _Peek | None:
        try:
            return self._peek_image(topic)
        except RecordingError:
            return None

    def _choose_camera_info(self, override: str | None) -> str:
        if override is not None:
            self._need_topic(override, CAMERA_INFO_TYPES, "camera_info_topic")
            return override
        depth = self.roles["depth"]
        if depth is None:
            raise RecordingError(f"{self.path}: no depth topic, so no camera info beside it")
        infos = [t for t in sorted(self._channels) if self._types[t] in CAMERA_INFO_TYPES and self._counts[t] > 0]
        namespace = _namespace(depth)
        beside = [t for t in infos if _namespace(t) == namespace]
        if len(beside) > 1:
            raise RecordingError(
                f"{self.path}: several camera info topics beside depth topic {depth!r}: {', '.join(beside)}; "
                "choose one with camera_info_topic (--camera-info-topic)"
            )
        if beside:
            return beside[0]
        if self._types[depth] == FOX_RAW_IMAGE:
            calibrations = [t for t in infos if self._types[t] == FOX_CALIBRATION]
            if len(calibrations) == 1:
                return calibrations[0]
        raise RecordingError(
            f"{self.path}: no CameraInfo beside depth topic {depth!r} (none in namespace {namespace!r}); "
            f"{_HINT_INTRINSICS}"
        )

    def _joint_candidates(self) -> list[str]:
        return [t for t in sorted(self._channels) if self._types[t] in JOINT_TYPES and self._counts[t] > 0]

    def _choose_joints(self, override: str | None) -> str:
        if override is not None:
            self._need_topic(override, JOINT_TYPES, "joints_topic")
            return override
        candidates = self._joint_candidates()
        if not candidates:
            raise RecordingError(
                f"{self.path}: no joint-state topic ({', '.join(sorted(JOINT_TYPES))}); "
                "choose one with joints_topic (--joints-topic)"
            )
        if len(candidates) > 1:
            raise RecordingError(
                f"{self.path}: several joint-state topics: {', '.join(candidates)}; the one holding all the "
                "robot's joints is used, or choose one with joints_topic (--joints-topic)"
            )
        return candidates[0]

    def _missing_joints(self, topic: str, names: tuple[str, ...]) -> tuple[list[str], tuple[str, ...]]:
        """(robot joints missing from the best of the topic's first messages, names it has)."""
        best: tuple[list[str], tuple[str, ...]] | None = None
        for channel, message in self._first_messages(topic, _JOINT_PEEK):
            try:
                state = joint_state_msg(self._types[topic], channel.decode(message.data))
            except BadMessage:
                continue
            have = set(state.names)
            missing = [n for n in names if n not in have]
            if best is None or len(missing) < len(best[0]):
                best = (missing, state.names)
            if not missing:
                break
        if best is None:
            raise RecordingError(f"{self.path}: joint-state topic {topic!r} has no readable messages")
        return best

    def _joints_for(self, names: tuple[str, ...]) -> str:
        topic = self.roles["joints"]
        if topic is None:
            candidates = self._joint_candidates()
            if not candidates:
                raise RecordingError(self.role_errors.get("joints", f"{self.path}: no joint-state topic"))
            fitting = [t for t in candidates if not self._missing_joints(t, names)[0]]
            if len(fitting) == 1:
                return fitting[0]
            if not fitting:
                raise RecordingError(
                    f"{self.path}: no joint-state topic ({', '.join(candidates)}) holds the robot's joints "
                    f"{', '.join(names)}"
                )
            raise RecordingError(
                f"{self.path}: several joint-state topics hold the robot's joints: {', '.join(fitting)}; "
                "choose one with joints_topic (--joints-topic)"
            )
        missing, have = self._missing_joints(topic, names)
        if missing:
            raise RecordingError(
                f"{self.path}: joint-state topic {topic!r} lacks the robot's joints {', '.join(missing)} "
                f"(it has {', '.join(have) or 'none'})"
            )
        return topic

    def _require(self, role: str) -> str:
        topic = self.roles[role]
        if topic is None:
            raise RecordingError(self.role_errors.get(role, f"{self.path}: no {role} topic"))
        return topic

    # ------------------------------------------------------------------ calibration

    def intrinsics(self, override: CameraIntrinsics | None = None) -> CameraIntrinsics:
        """The depth camera's intrinsics: ``override`` where given, else from the first
        CameraInfo message (P for a rectified topic, K and D for a raw one; SPEC 1)."""
        if override is not None:
            if not isinstance(override, CameraIntrinsics):
                raise TypeError(f"override must be a CameraIntrinsics, got {type(override).__name__}")
            return override
        depth = self._require("depth")
        topic = self.roles["camera_info"]
        if topic is None:
            raise RecordingError(
                self.role_errors.get("camera_info", f"{self.path}: no CameraInfo topic; {_HINT_INTRINSICS}")
            )
        first = self._first_messages(topic, 1)
        if not first:
            raise RecordingError(
                f"{self.path}: camera info topic {topic!r} has no readable messages; {_HINT_INTRINSICS}"
            )
        channel, message = first[0]
        try:
            cal = camera_info_msg(self._types[topic], channel.decode(message.data))
        except BadMessage as exc:
            raise RecordingError(f"{self.path}: {exc}") from None
        where = f"{self.path}: camera info topic {topic!r}"
        k_ok = len(cal.K) == 9 and cal.K[0] > 0 and cal.K[4] > 0
        p_ok = len(cal.P) == 12 and cal.P[0] > 0 and cal.P[5] > 0
        rectified = "rect" in _base_topic(depth).lower()
        if rectified and p_ok:
            fx, fy, cx, cy = cal.P[0], cal.P[5], cal.P[2], cal.P[6]
        elif k_ok:
            fx, fy, cx, cy = cal.K[0], cal.K[4], cal.K[2], cal.K[5]
        else:
            zero = "P and K" if rectified else "K"
            raise RecordingError(f"{where}: no calibration ({zero} all zero); {_HINT_INTRINSICS}")
        distortion = (0.0,) * 5 if rectified else self._plumb_bob(cal.distortion_model, cal.D, where)
        width, height = cal.width, cal.height
        if width <= 0 or height <= 0:
            peek = self._peek_image(depth)
            width, height = peek.width, peek.height
        if width <= 0 or height <= 0:
            raise RecordingError(f"{where}: width and height are 0; {_HINT_INTRINSICS}")
        try:
            return CameraIntrinsics(width=width, height=height, fx=fx, fy=fy, cx=cx, cy=cy, distortion=distortion)
        except ValueError as exc:
            raise RecordingError(f"{where}: {exc}") from None

    @staticmethod
    def _plumb_bob(model: str, d: tuple[float, ...], where: str) -> tuple[float, ...]:
        if not any(d):
            return (0.0,) * 5
        name = model.strip().lower()
        if name in ("plumb_bob", "rational_polynomial", "") and len(d) >= 4 and not any(d[5:]):
            return tuple(d[:5]) + (0.0,) * (5 - len(d[:5]))
        raise RecordingError(
            f"{where}: distortion model {model!r} with D = {list(d)} is not supported "
            f"(plumb_bob k1, k2, p1, p2, k3 only); {_HINT_INTRINSICS}"
        )

    def camera_pose(self, base_frame: str, override: np.ndarray | None = None) -> np.ndarray:
        """(4, 4) T_base_camera: ``override`` where given, else the TF chain from ``base_frame``
        (the URDF root) to the depth image's frame_id at the first depth frame."""
        if override is not None:
            return check_transform(override, "T_base_camera").copy()
        depth = self._require("depth")
        peek = self._peek_image(depth)
        camera = strip_frame(peek.frame_id)
        base = strip_frame(str(base_frame))
        if not camera:
            raise RecordingError(
                f"{self.path}: depth topic {depth!r} has an empty header frame_id, so TF cannot place it; "
                f"{_HINT_POSE}"
            )
        if camera == base:
            return np.eye(4)
        if not self.tf_topics:
            raise RecordingError(
                f"{self.path}: no TF topics (/tf, /tf_static) for a chain from base frame {base!r} "
                f"to camera frame {camera!r}; {_HINT_POSE}"
            )
        static: dict[str, tuple[str, np.ndarray]] = {}
        dynamic: dict[str, tuple[str, np.ndarray, int]] = {}
        t0 = peek.stamp_ns
        horizon = peek.log_time_ns + _TF_HORIZON_NS
        log = ReadLog()
        for channel, message in self._messages(set(self.tf_topics), log):
            try:
                transforms = transform_msgs(self._types[channel.topic], channel.decode(message.data))
            except BadMessage:
                continue
            is_static = channel.topic.endswith("tf_static")
            for tr in transforms:
                if not tr.parent or not tr.child:
                    continue
                try:
                    rotation = quaternion_xyzw_to_matrix(np.array(tr.rotation_xyzw))
                    T = make_transform(rotation, np.array(tr.translation))
                except ValueError:
                    continue
                if not np.isfinite(T).all():
                    continue
                if is_static:
                    static[tr.child] = (tr.parent, T)
                else:
                    gap = abs(tr.stamp_ns - t0)
                    if tr.child not in dynamic or gap < dynamic[tr.child][2]:
                        dynamic[tr.child] = (tr.parent, T, gap)
            if message.log_time > horizon:
                found = _tf_chain(static, dynamic, base, camera)
                if found is not None:
                    return found
        found = _tf_chain(static, dynamic, base, camera)
        if found is not None:
            return found
        edges = [(c, p) for c, (p, _) in static.items()] + [(c, p) for c, (p, _, _) in dynamic.items()]
        frames = sorted({f for edge in edges for f in edge})
        raise RecordingError(
            f"{self.path}: no TF chain from base frame {base!r} to camera frame {camera!r} in "
            f"{', '.join(self.tf_topics)} (frames: {', '.join(frames) or 'none'}); {_HINT_POSE}"
        )

    # ------------------------------------------------------------------ frames

    def frames(
        self,
        joint_names: Sequence[str],
        max_state_age: float = 0.05,
        *,
        passthrough: Iterable[str] = (),
        on_passthrough: Callable[[RawMessage], None] | None = None,
    ) -> Iterator[SyncedFrame]:
        """Depth frames with the joint state interpolated to each one's header stamp.

        Args:
            joint_names: the robot's joints (``Robot.joint_names``); q comes in this order.
            max_state_age: s; both joint states either side of an image must be this close
                to its stamp, otherwise the frame is skipped (``no_joint_state``).
            passthrough: topics to hand over undecoded in the same pass, so that copying
                them costs no second read of the file.
            on_passthrough: called with each ``passthrough`` message (a ``RawMessage``, in
                log-time order) as soon as it is read: before the frames whose joint states
                come after it in the file, so a caller that writes frames in order buffers
                them (``FilterSession`` does).

        Raises ``RecordingError`` at once for a missing depth or joint-state topic, or joint
        names the topic lacks; and, while iterating, for a depth message in an unsupported
        encoding. Fills ``self.stats`` (reset by each call).
        """
        names = tuple(str(n) for n in joint_names)
        if not names or len(set(names)) != len(names):
            raise ValueError(f"joint_names must be distinct names, at least one, got {list(names)}")
        age = float(max_state_age)
        if not math.isfinite(age) or age < 0:
            raise ValueError(f"max_state_age must be a finite number >= 0, got {max_state_age!r}")
        depth = self._require("depth")
        joints = self._joints_for(names)
        copied = self._known_topics(passthrough)
        if copied and on_passthrough is None:
            raise ValueError("passthrough topics need an on_passthrough callback")
        self.stats = RecordingStats(
            truncated=self.truncated, messages_recovered=self.messages_recovered, warnings=list(self._problems)
        )
        return self._frames(depth, joints, names, round(age * 1e9), self.stats, copied, on_passthrough)

    def _frames(
        self,
        depth: str,
        joints: str,
        names: tuple[str, ...],
        age_ns: int,
        stats: RecordingStats,
        copied: set[str],
        on_passthrough: Callable[[RawMessage], None] | None,
    ) -> Iterator[SyncedFrame]:
        depth_type, joint_type = self._types[depth], self._types[joints]
        window_ns = max(_STATE_WINDOW_NS, 2 * age_ns)
        st_t: list[int] = []
        st_q: list[np.ndarray] = []
        st_v: list[np.ndarray | None] = []
        index_of: dict[tuple[str, ...], np.ndarray | None] = {}
        pending: deque[_Pending] = deque()
        last_depth_stamp: int | None = None
        last_joint_stamp: int | None = None

        def resolve(p: _Pending) -> SyncedFrame | None:
            t = p.img.stamp_ns
            j = bisect.bisect_left(st_t, t)
            if j < len(st_t) and st_t[j] == t:
                q, qd = st_q[j].copy(), None if st_v[j] is None else st_v[j].copy()
            else:
                if j == 0 or j == len(st_t) or t - st_t[j - 1] > age_ns or st_t[j] - t > age_ns:
                    stats.skip("no_joint_state")
                    return None
                t0, t1 = st_t[j - 1], st_t[j]
                w = (t - t0) / (t1 - t0)
                q = st_q[j - 1] + w * (st_q[j] - st_q[j - 1])
                v0, v1 = st_v[j - 1], st_v[j]
                qd = None if v0 is None or v1 is None else v0 + w * (v1 - v0)
            image, converted = decode_depth(p.img, p.codec)
            if image is None:
                stats.skip("bad_image")
                return None
            if not has_valid_depth(image):
                stats.skip("empty_depth")
                return None
            if converted:
                stats.depth_mm_converted += 1
            stats.frames_yielded += 1
            return SyncedFrame(
                index=p.index, stamp=t / 1e9, stamp_ns=t, log_time=p.log_time_ns / 1e9, log_time_ns=p.log_time_ns,
                depth=image, q=q, qd=qd, frame_id=p.img.frame_id,
            )

        log = ReadLog()
        try:
            for channel, message in self._messages({depth, joints} | copied, log):
                if copied and channel.topic in copied:
                    on_passthrough(_raw_message(channel, message))
                    if channel.topic != depth and channel.topic != joints:
                        continue
                if channel.topic == joints:
                    try:
                        state = joint_state_msg(joint_type, channel.decode(message.data))
                    except BadMessage:
                        stats.joint_states_ignored += 1
                        continue
                    if state.names not in index_of:
                        where = {n: i for i, n in enumerate(state.names)}
                        index_of[state.names] = (
                            np.array([where[n] for n in names]) if all(n in where for n in names) else None
                        )
                    idx = index_of[state.names]
                    if idx is None or state.stamp_ns == 0:
                        stats.joint_states_ignored += 1
                        continue
                    q = state.position[idx]
                    if not np.isfinite(q).all():
                        stats.joint_states_ignored += 1
                        continue
                    v = None
                    if state.velocity is not None:
                        v = state.velocity[idx]
                        if not np.isfinite(v).all():
                            v = None
                    stats.joint_states_read += 1
                    stamp = state.stamp_ns
                    if last_joint_stamp is not None and stamp < last_joint_stamp:
                        stats.backwards(joints)
                    last_joint_stamp = stamp
                    at = bisect.bisect_right(st_t, stamp)
                    st_t.insert(at, stamp)
                    st_q.insert(at, q)
                    st_v.insert(at, v)
                    cut = bisect.bisect_left(st_t, st_t[-1] - window_ns)
                    cut = max(cut, len(st_t) - _MAX_STATES)
                    if cut > 256 or (cut > 0 and len(st_t) > _MAX_STATES):
                        del st_t[:cut], st_q[:cut], st_v[:cut]
                    if pending and any(p.img.stamp_ns <= st_t[-1] for p in pending):
                        waiting: deque[_Pending] = deque()
                        for p in pending:
                            if p.img.stamp_ns <= st_t[-1]:
                                frame = resolve(p)
                                if frame is not None:
                                    yield frame
                            else:
                                waiting.append(p)
                        pending = waiting
                    continue
                stats.frames_read += 1
                index = stats.frames_read - 1
                try:
                    img = image_msg(depth_type, channel.decode(message.data))
                except BadMessage:
                    stats.skip("bad_image")
                    continue
                codec = depth_codec(img)
                if codec is None or codec == "rvl":
                    raise self._unsupported(depth, img.encoding)
                if img.stamp_ns == 0:
                    stats.skip("zero_stamp")
                    continue
                if last_depth_stamp is not None and img.stamp_ns < last_depth_stamp:
                    stats.backwards(depth)
                last_depth_stamp = img.stamp_ns
                item = _Pending(index, img, codec, message.log_time)
                if st_t and st_t[-1] >= img.stamp_ns:
                    frame = resolve(item)
                    if frame is not None:
                        yield frame
                    continue
                pending.append(item)
                if len(pending) > MAX_PENDING_IMAGES:
                    frame = resolve(pending.popleft())
                    if frame is not None:
                        yield frame
            while pending:
                frame = resolve(pending.popleft())
                if frame is not None:
                    yield frame
        finally:
            stats.truncated = stats.truncated or log.truncated
            stats.log_time_disorder += log.disorder
            stats.warnings.extend(p for p in log.problems if p not in stats.warnings)

    # ------------------------------------------------------------------ passthrough

    def iter_messages(self, topics: Iterable[str] | None = None) -> Iterator[RawMessage]:
        """Messages as recorded (undecoded), in log-time order: ``topics`` (None: all)."""
        return self._raw(None if topics is None else self._known_topics(topics))

    def _known_topics(self, topics: Iterable[str]) -> set[str]:
        wanted = {str(t) for t in topics}
        unknown = sorted(wanted - set(self._channels))
        if unknown:
            raise RecordingError(f"{self.path}: no topic {', '.join(unknown)} in the recording")
        return wanted

    def _raw(self, wanted: set[str] | None) -> Iterator[RawMessage]:
        log = ReadLog()
        try:
            for channel, message in self._messages(wanted, log):
                yield _raw_message(channel, message)
        finally:
            self.stats.truncated = self.stats.truncated or log.truncated
            self.stats.warnings.extend(p for p in log.problems if p not in self.stats.warnings)


def _raw_message(channel: Channel, message: Any) -> RawMessage:
    return RawMessage(
        topic=channel.topic,
        schema_name=channel.schema_name,
        schema_encoding=channel.schema_encoding,
        schema_data=channel.schema_data,
        message_encoding=channel.message_encoding,
        data=bytes(message.data),
        log_time=message.log_time,
        publish_time=message.publish_time,
        channel_metadata=dict(channel.metadata),
    )


def _tf_chain(
    static: dict[str, tuple[str, np.ndarray]],
    dynamic: dict[str, tuple[str, np.ndarray, int]],
    base: str,
    camera: str,
) -> np.ndarray | None:
    """T_base_camera through the TF tree (child -> parent edges), or None where not connected."""
    edges: dict[str, tuple[str, np.ndarray]] = {c: (p, T) for c, (p, T, _) in dynamic.items()}
    edges.update(static)

    def ancestors(frame: str) -> list[tuple[str, np.ndarray]]:
        out = [(frame, np.eye(4))]
        seen = {frame}
        T = np.eye(4)
        while frame in edges:
            parent, T_parent_frame = edges[frame]
            if parent in seen:
                break
            T = T_parent_frame @ T
            out.append((parent, T))
            seen.add(parent)
            frame = parent
        return out

    up_base = dict(ancestors(base))
    for frame, T_a_camera in ancestors(camera):
        if frame in up_base:
            T_a_base = up_base[frame]
            return np.linalg.inv(T_a_base) @ T_a_camera
    return None
