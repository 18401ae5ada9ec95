"""Recordings in and results out: MCAP (ROS 2 and Foxglove) readers and writers.

Reading: ``recording`` (a ROS 2 / Foxglove MCAP recording as depth frames synchronised with
joint states, with the camera's intrinsics and pose), ``topics`` (which topic plays which
role), ``sync`` (joint states interpolated to image stamps), ``calibration`` (CameraInfo, TF,
and the TOML files that give them by hand), ``records`` (what reading gives). Writing:
``writer`` (``SessionWriter``: a session's results in Foxglove's schemas, atomically),
``foxglove`` (its protobuf messages), ``robot_models`` (the robot's glTF models and their
cache), ``ros2_write`` (ROS 2 messages in a real capture's conventions). ``schemas``: every
topic name and JSON schema. Errors: ``mjca.errors``.
"""

from ..errors import OutputPathError, RecordingError
from ._source import McapFile, ReadLog
from .calibration import load_camera_pose, load_intrinsics
from .records import RawMessage, RecordingInfo, RecordingStats, SyncedFrame, TopicInfo
from .recording import Recording, info, open_recording
from .schemas import (
    CLEARANCE_SCHEMA,
    DISTANCE_SCHEMA,
    JOINT_COMMAND_SCHEMA,
    JOINT_FORCES_SCHEMA,
    JOINT_STATE_MESSAGE_ENCODING,
    JOINT_STATE_SCHEMA,
    JOINT_STATE_SCHEMA_ENCODING,
    JOINT_STATE_SCHEMA_NAME,
    METADATA_NAME,
    PASSTHROUGH_PREFIX,
    SIM_TOPICS,
    TOPICS,
    joint_state_json,
)
from .sync import JointStateBuffer
from .writer import SessionWriter, check_output_path

__all__ = [
    "CLEARANCE_SCHEMA",
    "DISTANCE_SCHEMA",
    "JOINT_COMMAND_SCHEMA",
    "JOINT_FORCES_SCHEMA",
    "JOINT_STATE_MESSAGE_ENCODING",
    "JOINT_STATE_SCHEMA",
    "JOINT_STATE_SCHEMA_ENCODING",
    "JOINT_STATE_SCHEMA_NAME",
    "JointStateBuffer",
    "METADATA_NAME",
    "McapFile",
    "OutputPathError",
    "PASSTHROUGH_PREFIX",
    "RawMessage",
    "ReadLog",
    "Recording",
    "RecordingError",
    "RecordingInfo",
    "RecordingStats",
    "SIM_TOPICS",
    "SessionWriter",
    "SyncedFrame",
    "TOPICS",
    "TopicInfo",
    "check_output_path",
    "info",
    "joint_state_json",
    "load_camera_pose",
    "load_intrinsics",
    "open_recording",
]
