"""Calibration files given beside a recording: the camera's pose and its intrinsics (TOML).

Camera pose (``--camera-pose FILE.toml``), T_base_camera: the camera's optical frame in the
robot's base frame, flat or in a ``[camera_pose]`` table::

    translation = [1.8, 0.0, 0.9]              # m, the camera's origin in base
    quaternion_xyzw = [0.0, 0.0, 0.0, 1.0]     # rotation of the camera frame in base (ROS order)

Intrinsics (``--intrinsics FILE.toml``): the field names of ``mjca.CameraIntrinsics``, flat or
in an ``[intrinsics]`` table; ``distortion`` (plumb_bob k1, k2, p1, p2, k3), ``min_depth`` and
``max_depth`` are optional::

    width = 512
    height = 424
    fx = 365.5
    fy = 365.5
    cx = 254.9
    cy = 205.4

Any problem is a ``RecordingError`` naming the file and the key; unknown keys are an error.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ..camera import CameraIntrinsics
from ..transforms import check_transform, make_transform, quaternion_xyzw_to_matrix
from .errors import RecordingError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["load_camera_pose", "load_intrinsics"]


def _read_toml(path: str | Path, table: str) -> tuple[Path, dict[str, Any]]:
    path = Path(path)
    try:
        with open(path, "rb") as stream:
            raw = tomllib.load(stream)
    except OSError as exc:
        raise RecordingError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise RecordingError(f"{path}: not valid TOML ({exc})") from None
    if table in raw and isinstance(raw[table], dict):
        if len(raw) != 1:
            others = sorted(k for k in raw if k != table)
            raise RecordingError(f"{path}: unknown keys beside [{table}]: {', '.join(others)}")
        raw = raw[table]
    return path, raw


def _numbers(path: Path, raw: dict, key: str, count: int) -> np.ndarray:
    if key not in raw:
        raise RecordingError(f"{path}: missing {key} ({count} numbers)")
    value = raw[key]
    if (
        not isinstance(value, list)
        or len(value) != count
        or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
    ):
        raise RecordingError(f"{path}: {key} must be {count} finite numbers, got {value!r}")
    return np.asarray(value, dtype=np.float64)


def load_camera_pose(path: str | Path) -> np.ndarray:
    """(4, 4) T_base_camera from a TOML file with ``translation`` and ``quaternion_xyzw``."""
    path, raw = _read_toml(path, "camera_pose")
    unknown = sorted(set(raw) - {"translation", "quaternion_xyzw"})
    if unknown:
        raise RecordingError(f"{path}: unknown keys {', '.join(unknown)} (expected translation, quaternion_xyzw)")
    translation = _numbers(path, raw, "translation", 3)
    quaternion = _numbers(path, raw, "quaternion_xyzw", 4)
    try:
        rotation = quaternion_xyzw_to_matrix(quaternion)
        return check_transform(make_transform(rotation, translation), "T_base_camera")
    except ValueError as exc:
        raise RecordingError(f"{path}: quaternion_xyzw: {exc}") from None


def load_intrinsics(path: str | Path) -> CameraIntrinsics:
    """``CameraIntrinsics`` from a TOML file with its field names."""
    path, raw = _read_toml(path, "intrinsics")
    fields = [f.name for f in dataclasses.fields(CameraIntrinsics)]
    unknown = sorted(set(raw) - set(fields))
    if unknown:
        raise RecordingError(f"{path}: unknown keys {', '.join(unknown)} (expected {', '.join(fields)})")
    missing = [name for name in ("width", "height", "fx", "fy", "cx", "cy") if name not in raw]
    if missing:
        raise RecordingError(f"{path}: missing {', '.join(missing)}")
    values = dict(raw)
    if "distortion" in values:
        if not isinstance(values["distortion"], list):
            raise RecordingError(f"{path}: distortion must be a list of 5 numbers (k1, k2, p1, p2, k3)")
        values["distortion"] = tuple(values["distortion"])
    try:
        return CameraIntrinsics(**values)
    except (TypeError, ValueError) as exc:
        raise RecordingError(f"{path}: {exc}") from None
