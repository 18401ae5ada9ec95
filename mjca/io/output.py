"""The names ``mjca.io.output`` held before ``mjca.io`` was split by job (kept so that imports of
them go on working): the writer is ``mjca.io.writer``, the Foxglove messages
``mjca.io.foxglove``, the robot models ``mjca.io.robot_models``, the topics and schemas
``mjca.io.schemas``, the quaternions ``mjca.transforms`` and the errors ``mjca.errors``.
"""

from __future__ import annotations

from ..errors import OutputPathError
from ..transforms import quaternion_between, quaternion_from_matrix
from .foxglove import DANGER_DISTANCE, DEFAULT_FORCE_SCALE, WARNING_DISTANCE
from .robot_models import GLTF_FROM_LINK, LinkModel, robot_models
from .schemas import DISTANCE_SCHEMA, JOINT_COMMAND_SCHEMA, JOINT_FORCES_SCHEMA, METADATA_NAME, TOPICS
from .writer import SessionWriter, check_output_path

__all__ = [
    "DANGER_DISTANCE",
    "DEFAULT_FORCE_SCALE",
    "DISTANCE_SCHEMA",
    "GLTF_FROM_LINK",
    "JOINT_COMMAND_SCHEMA",
    "JOINT_FORCES_SCHEMA",
    "LinkModel",
    "METADATA_NAME",
    "OutputPathError",
    "SessionWriter",
    "TOPICS",
    "WARNING_DISTANCE",
    "check_output_path",
    "quaternion_between",
    "quaternion_from_matrix",
    "robot_models",
]
