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

Topics are found by message type (each overridable; ``mjca.io.topics``); TF: every TFMessage /
FrameTransform(s) topic, those whose name ends in ``tf_static`` static. The intrinsics come
from the first CameraInfo message and the camera pose (T_base_camera) from the TF chain from
the robot's base frame (URDF root) to the depth image's header frame_id at the first depth frame
(``mjca.io.calibration``; a camera that moves during the recording is not followed); either,
given by the caller, wins.

Synchronisation: messages are taken in log-time order. Joint states are matched to the robot by
name and interpolated linearly to each image's header stamp between the states either side of
it, when both are within ``max_state_age`` of it (a state at exactly the stamp is used as is;
``mjca.io.sync``); otherwise the frame is skipped and counted, never guessed. Skip reasons, checked in this order:
``bad_image`` (a malformed image message), ``bad_encoding`` (a frame in an unsupported
encoding, on a topic whose first frame is supported), ``zero_stamp`` (header stamp 0),
``no_joint_state``, ``empty_depth`` (no valid pixel: all zero or NaN); the first frame of each
reason is kept with its stamp and a one-line detail (``stats.skipped_first``). Joint-state messages lacking some of the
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

import math
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Sequence

import numpy as np

from ..camera import CameraIntrinsics
from ..errors import RecordingError
from ..transforms import check_transform
from ._decode import (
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
from ._source import BadMessage, Channel, McapFile, ReadLog, find_mcap_files
from .calibration import CAMERA_POSE_HINT, INTRINSICS_HINT, TfTree, intrinsics_from_camera_info
from .records import RawMessage, RecordingInfo, RecordingStats, SyncedFrame, TopicInfo
from .schemas import (
    JOINT_STATE_MESSAGE_ENCODING,
    JOINT_STATE_SCHEMA,
    JOINT_STATE_SCHEMA_ENCODING,
    JOINT_STATE_SCHEMA_NAME,
    joint_state_json,
)
from .sync import JointStateBuffer
from .topics import ImagePeek, TopicRoles, base_topic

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

MAX_PENDING_IMAGES = 32
_STATE_WINDOW_NS = 2_000_000_000
_MAX_STATES = 200_000
_TF_HORIZON_NS = 1_000_000_000


@dataclass
class _Pending:
    index: int
    img: ImageMsg
    codec: str
    log_time_ns: int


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
        path, depth_topic=depth_topic, camera_info_topic=camera_info_topic, joints_topic=joints_topic, strict=False,
        check_chunks=True,
    )
    return rec.info()


class Recording(TopicRoles):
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
        check_chunks: bool = False,
    ):
        self.path = Path(path)
        self._files = [McapFile(p) for p in find_mcap_files(self.path)]
        if check_chunks:  # every chunk read and its CRC checked now (``info``): damage shows
            for file in self._files:
                file.check_chunks()
        if not any(f.topic_channels for f in self._files):
            raise RecordingError(_why_empty(self.path, self._files))
        self.damaged_chunks = sum(
            1 for f in self._files for p in f.problems if ": damaged chunk at offset " in p
        )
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
        self._peeks: dict[str, ImagePeek] = {}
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
            damaged_chunks=self.damaged_chunks,
        )

    def __repr__(self) -> str:
        return f"Recording({str(self.path)!r}, roles={self.roles}, duration={self.duration:.3f} s)"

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
                self.role_errors.get("camera_info", f"{self.path}: no CameraInfo topic; {INTRINSICS_HINT}")
            )
        first = self._first_messages(topic, 1)
        if not first:
            raise RecordingError(
                f"{self.path}: camera info topic {topic!r} has no readable messages; {INTRINSICS_HINT}"
            )
        channel, message = first[0]
        try:
            cal = camera_info_msg(self._types[topic], channel.decode(message.data))
        except BadMessage as exc:
            raise RecordingError(f"{self.path}: {exc}") from None
        where = f"{self.path}: camera info topic {topic!r}"

        def image_size() -> tuple[int, int]:
            peek = self._peek_image(depth)
            return peek.width, peek.height

        return intrinsics_from_camera_info(cal, rectified="rect" in base_topic(depth).lower(), where=where,
                                           image_size=image_size)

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
                f"{CAMERA_POSE_HINT}"
            )
        if camera == base:
            return np.eye(4)
        if not self.tf_topics:
            raise RecordingError(
                f"{self.path}: no TF topics (/tf, /tf_static) for a chain from base frame {base!r} "
                f"to camera frame {camera!r}; {CAMERA_POSE_HINT}"
            )
        tree = TfTree(peek.stamp_ns)
        horizon = peek.log_time_ns + _TF_HORIZON_NS
        log = ReadLog()
        for channel, message in self._messages(set(self.tf_topics), log):
            try:
                transforms = transform_msgs(self._types[channel.topic], channel.decode(message.data))
            except BadMessage:
                continue
            is_static = channel.topic.endswith("tf_static")
            for tr in transforms:
                tree.add(tr.parent, tr.child, tr.translation, tr.rotation_xyzw, tr.stamp_ns, static=is_static)
            if message.log_time > horizon:
                found = tree.chain(base, camera)
                if found is not None:
                    return found
        found = tree.chain(base, camera)
        if found is not None:
            return found
        rejected = (f"; {tree.rejected_count} transform(s) left out: {'; '.join(tree.rejected)}"
                    if tree.rejected_count else "")
        raise RecordingError(
            f"{self.path}: no TF chain from base frame {base!r} to camera frame {camera!r} in "
            f"{', '.join(self.tf_topics)} (frames: {', '.join(tree.frames()) or 'none'}{rejected}); {CAMERA_POSE_HINT}"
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
        states = JointStateBuffer(age_ns, max(_STATE_WINDOW_NS, 2 * age_ns), _MAX_STATES)
        index_of: dict[tuple[str, ...], np.ndarray | None] = {}
        pending: deque[_Pending] = deque()
        last_depth_stamp: int | None = None
        last_joint_stamp: int | None = None

        def resolve(p: _Pending) -> SyncedFrame | None:
            t = p.img.stamp_ns
            state = states.at(t)
            if state is None:
                stats.skip("no_joint_state", t, f"frame {p.index}: no joint states on {joints!r} within "
                           f"max_state_age {age_ns / 1e9:g} s either side of its stamp")
                return None
            q, qd = state
            image, converted = decode_depth(p.img, p.codec)
            if image is None:
                img = p.img
                shape = f"{img.width}x{img.height}, step {img.step}, " if img.kind == "raw" else ""
                stats.skip("bad_image", t, f"frame {p.index}: {img.encoding!r} image ({shape}{len(img.data)} bytes) "
                           "does not decode")
                return None
            if not has_valid_depth(image):
                stats.skip("empty_depth", t, f"frame {p.index}: no valid pixel (all 0 or NaN)")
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
                    states.add(stamp, q, v)
                    newest = states.newest_ns
                    if pending and any(p.img.stamp_ns <= newest for p in pending):
                        waiting: deque[_Pending] = deque()
                        for p in pending:
                            if p.img.stamp_ns <= newest:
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
                except BadMessage as exc:
                    stats.skip("bad_image", None, f"frame {index} (log time {message.log_time / 1e9:.3f} s): {exc}")
                    continue
                codec = depth_codec(img)
                if codec is None or codec == "rvl":
                    # one frame in another encoding: skipped (a topic all in it fails at open)
                    stats.skip("bad_encoding", img.stamp_ns or None,
                               f"frame {index}: unsupported depth image encoding {img.encoding!r} on {depth!r}")
                    continue
                if img.stamp_ns == 0:
                    stats.skip("zero_stamp", None, f"frame {index} (log time {message.log_time / 1e9:.3f} s): "
                               "header stamp 0")
                    continue
                if last_depth_stamp is not None and img.stamp_ns < last_depth_stamp:
                    stats.backwards(depth)
                last_depth_stamp = img.stamp_ns
                item = _Pending(index, img, codec, message.log_time)
                if len(states) and states.newest_ns >= img.stamp_ns:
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
            stats.damaged_chunks += log.damaged
            stats.messages_lost += log.messages_lost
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


def _why_empty(path: Path, files: list[McapFile]) -> str:
    """Why a recording holds no topic at all: one line naming the file."""
    file = files[0]
    size = file.path.stat().st_size
    if size <= 8:
        what = f"only the MCAP magic ({size} bytes), no record"
    elif file.truncated:
        what = f"truncated ({size} bytes) before its first channel or message"
        if file.problems:
            what += f": {file.problems[0].split(': ', 1)[-1]}"
    else:
        what = f"an intact MCAP ({size} bytes) without channels or messages"
    where = str(file.path) if len(files) == 1 else f"{path} ({len(files)} files, none with a topic; the first)"
    return f"{where}: no messages: {what}"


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
