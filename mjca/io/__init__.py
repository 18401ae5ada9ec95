"""Recordings in and results out: MCAP (ROS 2 and Foxglove) readers and writers.

``recording``: read a ROS 2 / Foxglove MCAP recording into depth frames synchronised with joint
states, with the camera's intrinsics and pose. ``calibration``: the TOML files that give them
by hand. ``output``: write a session's results in Foxglove's schemas, atomically.
``ros2_write``: encode ROS 2 messages for recordings in a real capture's conventions.
"""

from .calibration import load_camera_pose, load_intrinsics
from .errors import RecordingError
from .output import (
    DISTANCE_SCHEMA,
    JOINT_COMMAND_SCHEMA,
    JOINT_FORCES_SCHEMA,
    TOPICS,
    OutputPathError,
    SessionWriter,
    check_output_path,
)
from .recording import (
    JOINT_STATE_MESSAGE_ENCODING,
    JOINT_STATE_SCHEMA,
    JOINT_STATE_SCHEMA_ENCODING,
    JOINT_STATE_SCHEMA_NAME,
    RawMessage,
    Recording,
    RecordingInfo,
    RecordingStats,
    SyncedFrame,
    TopicInfo,
    info,
    joint_state_json,
    open_recording,
)

__all__ = [
    "DISTANCE_SCHEMA",
    "JOINT_COMMAND_SCHEMA",
    "JOINT_FORCES_SCHEMA",
    "TOPICS",
    "OutputPathError",
    "SessionWriter",
    "check_output_path",
    "JOINT_STATE_MESSAGE_ENCODING",
    "JOINT_STATE_SCHEMA",
    "JOINT_STATE_SCHEMA_ENCODING",
    "JOINT_STATE_SCHEMA_NAME",
    "RawMessage",
    "Recording",
    "RecordingError",
    "RecordingInfo",
    "RecordingStats",
    "SyncedFrame",
    "TopicInfo",
    "info",
    "joint_state_json",
    "load_camera_pose",
    "load_intrinsics",
    "open_recording",
]
