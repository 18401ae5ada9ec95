"""What reading a recording gives: its topics, statistics, synchronised frames, raw messages."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

__all__ = ["RawMessage", "RecordingInfo", "RecordingStats", "SyncedFrame", "TopicInfo", "note_skip"]


def note_skip(counts: dict[str, int], first: dict[str, dict[str, Any]], reason: str, stamp_ns: int | None,
              detail: str) -> None:
    """Count one frame skipped for ``reason`` in ``counts``; keep the first one of each reason
    in ``first`` as ``{"stamp": s (None: unknown), "detail": detail}``."""
    counts[reason] = counts.get(reason, 0) + 1
    if reason not in first:
        first[reason] = {"stamp": None if stamp_ns is None else stamp_ns / 1e9, "detail": detail}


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
            ``bad_encoding``, ``empty_depth``).
        skipped_first: reason -> the first frame skipped for it: ``{"stamp": s or None,
            "detail": one line}``.
        stamps_backwards: topic -> header stamps earlier than the topic's previous one.
        joint_states_read: joint-state messages used. joint_states_ignored: joint-state
            messages without all the robot's joints, malformed or stamped 0.
        depth_mm_converted: 32FC1 frames found in mm and converted to m.
        log_time_disorder: messages an unindexed file held too far out of log-time order.
        truncated: the recording did not read to its end (a warning: what was readable is used).
        messages_recovered: messages readable in the recording (all of them, unless truncated).
        damaged_chunks: damaged chunks (or records) skipped; reading went on after each.
        messages_lost: messages known to be lost in them (from the chunk indexes).
        warnings: one line each, e.g. where a file was cut, each damaged chunk's offset.
    """

    frames_read: int = 0
    frames_yielded: int = 0
    skipped: dict[str, int] = field(default_factory=dict)
    skipped_first: dict[str, dict[str, Any]] = field(default_factory=dict)
    stamps_backwards: dict[str, int] = field(default_factory=dict)
    joint_states_read: int = 0
    joint_states_ignored: int = 0
    depth_mm_converted: int = 0
    log_time_disorder: int = 0
    truncated: bool = False
    messages_recovered: int = 0
    damaged_chunks: int = 0
    messages_lost: int = 0
    warnings: list[str] = field(default_factory=list)

    def skip(self, reason: str, stamp_ns: int | None = None, detail: str = "") -> None:
        """Count a frame skipped for ``reason``; the first one's stamp and ``detail`` are kept."""
        note_skip(self.skipped, self.skipped_first, reason, stamp_ns, detail)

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
    damaged_chunks: int = 0

    def as_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["files"] = list(self.files)
        out["topics"] = [asdict(t) for t in self.topics]
        out["tf_topics"] = list(self.tf_topics)
        out["warnings"] = list(self.warnings)
        return out
