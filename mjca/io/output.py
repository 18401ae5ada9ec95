"""Write frame results to an MCAP file in Foxglove's schemas, atomically.

A ``SessionWriter`` turns the pipeline's ``FrameResult`` objects (and the controller's joint
velocity commands) into an MCAP file that Foxglove opens with no set-up: the obstacle cloud, the
robot's meshes posed by ``/tf``, the skeleton's envelopes, the nearest-distance segment and the
joint forces as arrows, plus JSON channels to plot.

Topics (all geometry in the robot's base frame, named ``base_frame``; SI units)::

    /tf                  foxglove.FrameTransforms   base -> camera (T_base_camera) and every URDF
                                                    joint's parent link -> child link, each frame
    /mjca/robot          foxglove.SceneUpdate       one entity per link with geometry, framed in
                                                    that link (frame_locked, lifetime 0): a glTF
                                                    model; sent once, with the first frame
    /mjca/obstacles      foxglove.PointCloud        S_all: float32 x, y, z, point_stride 12
    /mjca/skeleton       foxglove.SceneUpdate       entity "envelopes": per segment a cylinder and
                                                    two end spheres (the capsule, translucent) and
                                                    the skeleton axis as a line strip; entity
                                                    "nearest": a line O_min -> P_e coloured by
                                                    safety (no line when there are no obstacles)
    /mjca/forces         foxglove.SceneUpdate       entity "forces": an arrow at each skeleton
                                                    joint with a non-zero force, tail at the
                                                    joint, length force_scale * |F| (m per N)
    /mjca/distance       JSON (DISTANCE_SCHEMA)     the frame's DistanceResult and controller state
    /mjca/joint_forces   JSON (JOINT_FORCES_SCHEMA) the (n+1) joint forces, N
    /mjca/joint_command  JSON (JOINT_COMMAND_SCHEMA) joint velocity commands, rad/s

Choices:
- **Robot meshes**: the URDF's visual meshes (``robot_meshes="visual"``, COLLADA loaded by
  trimesh, with their materials), falling back per link to its collision geometry where a
  visual cannot be loaded; or the collision geometry (``"collision"``, drawn in one grey), or
  none. Each link's parts are exported as one binary glTF (``model/gltf-binary``) once per robot
  and source, and cached in ``robot.cache``; robots of an identical URDF (same elements, same
  mesh files) in one process share the encoding, each with its own ``LinkModel`` copies, and
  processes share it through a file in ``models_cache_dir()`` (``~/.cache/mjca``, or
  ``$MJCA_CACHE_DIR``; empty: none), keyed by the URDF's elements, the mesh files' paths, sizes
  and times, this module's text and the versions of mjca, trimesh and pycollada. Encoding the
  Panda's COLLADA meshes takes about 0.4 s; reading the file about 0.02 s. glTF
  is Y-up, and Foxglove turns every glTF model by +90 degrees about x to its Z-up convention
  (for STL it depends on a viewer setting, so mjca uses glTF): the vertices are stored as
  ``GLTF_FROM_LINK @ p_link``, and Foxglove draws them back in the link frame.
- **/tf** follows the URDF tree (parent link -> child link, as robot_state_publisher does), so it
  agrees with a recording's own robot transforms. A ``base_frame`` other than the URDF root gets
  an identity transform base_frame -> root (the pipeline's base frame is the root link's).
- **Arrows**: length ``force_scale * |F|`` (default 0.005 m/N: 60 N is 0.30 m), a quarter of it
  head; zero forces get no arrow.
- **Safety colours** of the nearest-distance line: red below ``danger_distance`` (0.15 m, the
  paper's limit), amber below ``warning_distance`` (0.30 m, rho), green beyond.
- **JSON schemas** are kept to what Foxglove's JSON-schema reader accepts (one ``type`` per field,
  no arrays of arrays): a field that may be null says so in its description, and the joint
  forces are a list of ``{x, y, z}`` objects.
- **Metadata**: one record named ``"mjca"``, written at close: ``mjca_version``, ``robot``,
  ``input``, ``base_frame``, ``camera_frame``, ``force_scale``, ``robot_meshes``, the pipeline
  parameters (``pipeline`` as TOML text and ``pipeline.<name>`` one by one, values as JSON),
  the controller parameters likewise (``control``), any extra ``metadata`` given, and
  ``complete`` ("true"/"false"), ``frames`` and ``commands`` (counts).
- **Atomic writing**: the file is written as ``.NAME.partial-XXXXXXXX`` in the output folder and
  renamed to the output name by ``close()``. On an exception inside ``with SessionWriter(...)``
  (KeyboardInterrupt included) or ``close(complete=False)``, the frames written so far are
  closed into a valid, indexed MCAP under the output name with ``complete = "false"``, and the
  exception goes on; an exception before any frame or command was written leaves no output (a
  file already there keeps its content). A process killed outright leaves the ``.partial``
  file behind.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import secrets
import threading
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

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

#: The topics a ``SessionWriter`` writes, by role.
TOPICS = {
    "tf": "/tf",
    "robot": "/mjca/robot",
    "obstacles": "/mjca/obstacles",
    "skeleton": "/mjca/skeleton",
    "forces": "/mjca/forces",
    "distance": "/mjca/distance",
    "joint_forces": "/mjca/joint_forces",
    "joint_command": "/mjca/joint_command",
}
#: The name of the MCAP metadata record.
METADATA_NAME = "mjca"
#: Arrow length per newton of force, m/N.
DEFAULT_FORCE_SCALE = 0.005
#: Nearest-distance line colours: red below DANGER_DISTANCE, amber below WARNING_DISTANCE, m.
DANGER_DISTANCE = 0.15
WARNING_DISTANCE = 0.30
#: (4, 4) link frame (Z-up) -> glTF model coordinates (Y-up): a -90 degree turn about x.
GLTF_FROM_LINK = np.array(
    [[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
)

_GLB = "model/gltf-binary"
_ENVELOPE_COLOR = (0.25, 0.6, 1.0, 0.25)
_AXIS_COLOR = (0.9, 0.9, 0.9, 0.8)
_ARROW_COLOR = (1.0, 0.3, 0.1, 0.9)
_COLLISION_COLOR = (0.7, 0.7, 0.72, 1.0)
_RED, _AMBER, _GREEN = (1.0, 0.1, 0.1, 1.0), (1.0, 0.65, 0.0, 1.0), (0.1, 0.85, 0.2, 1.0)

# -- JSON schemas ----------------------------------------------------------------------------

_TIME = {
    "type": "object",
    "title": "time",
    "description": "The frame's time: sec + nsec / 1e9 = stamp, s",
    "properties": {"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}},
    "required": ["sec", "nsec"],
}


def _point(description: str) -> dict:
    return {
        "type": "array",
        "items": {"type": "number"},
        "minItems": 3,
        "maxItems": 3,
        "description": description + ", base frame, m; null when there are no obstacle points",
    }


#: ``/mjca/distance``: the frame's minimum robot-obstacle distance (SPEC 4).
DISTANCE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "mjca.Distance",
    "description": "Minimum distance between the obstacle points and the skeleton envelopes, one per frame",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string", "description": "The frame of the points (the robot's base frame)"},
        "min_distance_m": {
            "type": "number",
            "description": "d_e: distance from the nearest obstacle point to the envelope surface, m "
            "(negative inside); null when there are no obstacle points",
        },
        "obstacle_point": _point("O_min, the nearest obstacle point"),
        "surface_point": _point("P_e, the point of the envelope surface towards O_min"),
        "robot_point": _point("P, the nearest point of the skeleton axis"),
        "segment": {
            "type": "integer",
            "description": "Index k of the nearest segment J_k -> J_k+1; -1 with no points",
        },
        "segment_frames": {
            "type": "array",
            "items": {"type": "string"},
            "description": "The nearest segment's two skeleton frames; empty with no points",
        },
        "obstacle_count": {"type": "integer", "minimum": 0, "description": "Points in the obstacle space S_all"},
        "end_effector": _point("The end-effector (last skeleton point) at the frame's joint state"),
        "state": {
            "type": "string",
            "description": "The controller's state (task, avoid, return, stopped); null without a controller",
        },
    },
    "required": [
        "timestamp",
        "frame_id",
        "min_distance_m",
        "obstacle_point",
        "surface_point",
        "robot_point",
        "segment",
        "segment_frames",
        "obstacle_count",
        "end_effector",
        "state",
    ],
}

_VECTOR = {
    "type": "object",
    "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
    "required": ["x", "y", "z"],
}

#: ``/mjca/joint_forces``: the repulsive force at each skeleton joint (SPEC 6).
JOINT_FORCES_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "mjca.JointForces",
    "description": "Repulsive force at each skeleton joint J_0 ... J_n after the merge, base frame, N",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string", "description": "The frame of the forces (the robot's base frame)"},
        "joints": {
            "type": "array",
            "items": {"type": "string"},
            "description": "The skeleton frames J_0 ... J_n",
        },
        "forces": {
            "type": "array",
            "items": {**_VECTOR, "description": "Force at the joint of the same index, N"},
            "description": "One {x, y, z} per joint, N",
        },
        "magnitudes": {"type": "array", "items": {"type": "number"}, "description": "|F| per joint, N"},
    },
    "required": ["timestamp", "frame_id", "joints", "forces", "magnitudes"],
}

#: ``/mjca/joint_command``: a joint velocity command of the controller (SPEC 7).
JOINT_COMMAND_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "mjca.JointCommand",
    "description": "Joint velocity command, in the order of name",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "name": {"type": "array", "items": {"type": "string"}, "description": "Joint names"},
        "velocity": {"type": "array", "items": {"type": "number"}, "description": "Joint velocities, rad/s"},
        "state": {
            "type": "string",
            "description": "The controller's state (task, avoid, return, stopped); null when not given",
        },
    },
    "required": ["timestamp", "name", "velocity", "state"],
}


# -- errors and paths ------------------------------------------------------------------------


class OutputPathError(ValueError):
    """The output path cannot be written (its folder is missing or read-only, or it is a folder)."""


def check_output_path(path: str | os.PathLike) -> Path:
    """Check that ``path`` can become an output file; returns it as an absolute ``Path``.

    Raises ``OutputPathError`` (a ``ValueError``) naming the path when its folder does not
    exist, is not a folder, is not writable, or when the path is an existing folder.
    """
    path = Path(os.fspath(path)).expanduser().absolute()
    folder = path.parent
    if not folder.exists():
        raise OutputPathError(f"output {str(path)!r}: folder {str(folder)!r} does not exist")
    if not folder.is_dir():
        raise OutputPathError(f"output {str(path)!r}: {str(folder)!r} is not a folder")
    if path.is_dir():
        raise OutputPathError(f"output {str(path)!r} is a folder, not a file name")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputPathError(f"output {str(path)!r}: folder {str(folder)!r} is not writable")
    return path


# -- geometry helpers ------------------------------------------------------------------------


def quaternion_between(a, b) -> np.ndarray:
    """The unit quaternion (x, y, z, w) of the shortest rotation taking direction ``a`` onto ``b``.

    A zero (or non-finite) ``b`` gives the identity; ``b`` opposite to ``a`` gives a half turn
    about an axis perpendicular to ``a``. Never NaN.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    if not (np.isfinite(na) and na > 1e-300):
        raise ValueError(f"quaternion_between: a must be a non-zero finite vector, got {a.tolist()}")
    if not (np.isfinite(nb) and nb > 1e-12 * max(1.0, na)):
        return np.array([0.0, 0.0, 0.0, 1.0])
    a, b = a / na, b / nb
    q = np.append(np.cross(a, b), 1.0 + float(a @ b))
    norm = float(np.linalg.norm(q))
    if norm < 1e-9:  # opposite: a half turn about any axis perpendicular to a
        other = np.eye(3)[int(np.argmin(np.abs(a)))]
        axis = np.cross(a, other)
        return np.append(axis / np.linalg.norm(axis), 0.0)
    return q / norm


def quaternion_from_matrix(rotation) -> np.ndarray:
    """The unit quaternion (x, y, z, w), w >= 0, of a (3, 3) rotation (or the rotation part of (4, 4))."""
    m = np.asarray(rotation, dtype=np.float64)[:3, :3]
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0.0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 + m[0, 0] - m[1, 1] - m[2, 2], 0.0))
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(max(1.0 + m[1, 1] - m[0, 0] - m[2, 2], 0.0))
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * math.sqrt(max(1.0 + m[2, 2] - m[0, 0] - m[1, 1], 0.0))
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def _stamp_ns(stamp: float, what: str = "stamp") -> int:
    if isinstance(stamp, bool) or not isinstance(stamp, (int, float, np.floating, np.integer)):
        raise ValueError(f"{what} must be a number of seconds, got {stamp!r}")
    value = float(stamp)
    if not math.isfinite(value) or value < 0.0:
        raise ValueError(f"{what} must be finite and >= 0 s, got {stamp!r}")
    return int(round(value * 1e9))


def _time_json(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _list_or_none(point) -> list[float] | None:
    return None if point is None else [float(v) for v in np.asarray(point, dtype=np.float64)]


# -- fast, exact serialisation helpers ------------------------------------------------------
# The writer's hot paths build JSON text and protobuf fields directly instead of going through
# dicts, ``json.dumps`` and fresh messages. Each helper gives bit for bit what the plain form
# gives (tests/test_output_speed_equivalence.py holds them to it): json writes a float with
# ``float.__repr__`` and an int with ``int.__repr__``; the quaternions repeat numpy's operations
# one by one in Python floats (the same IEEE double arithmetic), and every sum of more than two
# terms that numpy leaves to BLAS (``np.linalg.norm`` is ``sqrt(x.dot(x))``) is still computed
# by the same ``ndarray.dot`` on a contiguous float64 vector.

_JSON_COMPACT = (",", ":")
_IDENTITY_QUATERNION = (0.0, 0.0, 0.0, 1.0)
_UNIT_AXES = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))


@functools.lru_cache(maxsize=512)
def _json_string(text: str) -> str:
    """``json.dumps(text)``, cached: frame names and controller states repeat."""
    return json.dumps(text)


def _floats_json(values: list[float]) -> str:
    """``json.dumps(values, separators=(",", ":"))`` of a list of Python floats, without the
    ``allow_nan=False`` check: the text contains an ``n`` exactly when a value is not finite
    (``inf``, ``-inf``, ``nan``; a finite float's repr has none), which the callers test."""
    return "[" + ",".join(map(float.__repr__, values)) + "]"


def _matrix_quaternion(m: list) -> tuple[float, float, float, float] | None:
    """``quaternion_from_matrix`` of a rotation given as nested lists of floats (rows of a (3+, 3+)
    matrix), with the same operations in the same order, so the same numbers; None where that
    function would divide by zero or meet NaN (the caller then asks it)."""
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = m[0][:3], m[1][:3], m[2][:3]
    trace = m00 + m11 + m22
    if trace > 0.0:
        s = 2.0 * math.sqrt(1.0 + trace)
        q = ((m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, 0.25 * s)
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(max(1.0 + m00 - m11 - m22, 0.0))
        if not s > 0.0:
            return None
        q = (0.25 * s, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s)
    elif m11 > m22:
        s = 2.0 * math.sqrt(max(1.0 + m11 - m00 - m22, 0.0))
        if not s > 0.0:
            return None
        q = ((m01 + m10) / s, 0.25 * s, (m12 + m21) / s, (m02 - m20) / s)
    else:
        s = 2.0 * math.sqrt(max(1.0 + m22 - m00 - m11, 0.0))
        if not s > 0.0:
            return None
        q = ((m02 + m20) / s, (m12 + m21) / s, 0.25 * s, (m10 - m01) / s)
    v = np.array(q)
    norm = math.sqrt(v.dot(v))  # np.linalg.norm(v)
    if not norm > 0.0:
        return None
    x, y, z, w = q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm
    return (-x, -y, -z, -w) if w < 0 else (x, y, z, w)


def _axis_quaternion(axis: int, b0: float, b1: float, b2: float, nb: float):
    """``quaternion_between(e_axis, b)`` for the unit vector ``e_axis`` (0: x, 1: y, 2: z) and
    ``b = (b0, b1, b2)`` with ``nb = np.linalg.norm(b)``, with the same operations (the cross
    product as ``np.cross`` forms it; ``e_axis @ b`` is exactly ``b[axis]``: the other terms are
    signed zeros), so the same numbers; None where that function turns half round (b opposite
    to the axis), which the caller then asks it for."""
    if not (math.isfinite(nb) and nb > 1e-12):
        return _IDENTITY_QUATERNION
    b0, b1, b2 = b0 / nb, b1 / nb, b2 / nb
    a0, a1, a2 = _UNIT_AXES[axis]
    c0, c1, c2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    w = 1.0 + (b0, b1, b2)[axis]
    v = np.array((c0, c1, c2, w))
    norm = math.sqrt(v.dot(v))  # np.linalg.norm(v)
    if norm < 1e-9:
        return None
    return (c0 / norm, c1 / norm, c2 / norm, w / norm)


# -- robot meshes ----------------------------------------------------------------------------


@dataclass(frozen=True)
class LinkModel:
    """One link's geometry, encoded for a Foxglove ``ModelPrimitive``.

    Attributes:
        link: the URDF link, whose frame the model is drawn in.
        data: the encoded model (binary glTF, vertices ``GLTF_FROM_LINK @ p_link``).
        media_type: ``"model/gltf-binary"``.
        source: ``"visual"`` or ``"collision"``, the URDF geometry it was made from.
        bounds: (2, 3) the geometry's axis-aligned bounds in the link frame, m.
        note: why a visual link fell back to its collision geometry, else ``""``.
    """

    link: str
    data: bytes
    media_type: str
    source: str
    bounds: np.ndarray
    note: str = ""


def _urdf_rgba(urdf_robot, material) -> tuple[float, ...] | None:
    if material is None:
        return None
    color = getattr(material, "color", None)
    if color is None and getattr(material, "name", None):
        for named in getattr(urdf_robot, "materials", None) or []:
            if named.name == material.name:
                color = named.color
                break
    if color is None or getattr(color, "rgba", None) is None:
        return None
    return tuple(float(v) for v in color.rgba)


def _geometry_meshes(geometry, urdf_path: Path) -> list:
    """The trimesh meshes of one URDF ``<geometry>`` (mesh scale applied, origin not)."""
    import trimesh

    from ..robot import resolve_package_uri

    if geometry.mesh is not None:
        filename = resolve_package_uri(geometry.mesh.filename, urdf_path)
        if not filename.is_file():
            raise ValueError(f"mesh {str(filename)!r} does not exist")
        loaded = trimesh.load(str(filename))
        if isinstance(loaded, trimesh.Scene):
            dumped = loaded.dump()
            meshes = list(dumped) if isinstance(dumped, (list, tuple)) else [dumped]
        else:
            meshes = [loaded]
        meshes = [m for m in meshes if isinstance(m, trimesh.Trimesh) and len(m.faces)]
        if not meshes:
            raise ValueError(f"mesh {str(filename)!r} has no triangles")
        if geometry.mesh.scale is not None:
            for m in meshes:
                m.apply_scale(geometry.mesh.scale)
        return meshes
    if geometry.box is not None:
        return [trimesh.creation.box(extents=geometry.box.size)]
    if geometry.cylinder is not None:
        return [trimesh.creation.cylinder(radius=geometry.cylinder.radius, height=geometry.cylinder.length)]
    if geometry.sphere is not None:
        return [trimesh.creation.icosphere(subdivisions=2, radius=geometry.sphere.radius)]
    return []


def _element_meshes(robot, elements, *, color=None) -> list:
    """The meshes of a link's visual or collision elements, in the link frame."""
    import trimesh

    out = []
    urdf_robot = robot.urdf.robot
    for element in elements:
        rgba = color or _urdf_rgba(urdf_robot, getattr(element, "material", None))
        for mesh in _geometry_meshes(element.geometry, robot.config.urdf_path):
            if element.origin is not None:
                mesh.apply_transform(element.origin)
            plain = isinstance(mesh.visual, trimesh.visual.ColorVisuals) and not mesh.visual.defined
            if rgba is not None and (color is not None or plain):
                rgba8 = np.round(np.array(rgba) * 255).astype(np.uint8)
                mesh.visual = trimesh.visual.ColorVisuals(mesh, face_colors=rgba8)
            out.append(mesh)
    return out


def _encode_glb(meshes) -> tuple[bytes, np.ndarray]:
    import trimesh

    scene = trimesh.Scene()
    lows, highs = [], []
    for k, mesh in enumerate(meshes):
        lows.append(mesh.bounds[0])
        highs.append(mesh.bounds[1])
        turned = mesh.copy()
        turned.apply_transform(GLTF_FROM_LINK)
        scene.add_geometry(turned, geom_name=f"part{k}")
    bounds = np.array([np.min(lows, axis=0), np.max(highs, axis=0)])
    return scene.export(file_type="glb"), bounds


def robot_models(robot, source: str = "visual") -> dict[str, LinkModel]:
    """Every link's geometry as binary glTF, for ``/mjca/robot``; cached in ``robot.cache``.

    Args:
        robot: the ``Robot``.
        source: ``"visual"`` (the URDF's visual geometry; a link whose visual cannot be loaded
            falls back to its collision geometry, with the reason in ``LinkModel.note``),
            ``"collision"`` or ``"none"`` (no models).

    Returns:
        {link: LinkModel} for the links that have geometry, in URDF order.
    """
    if source not in ("visual", "collision", "none"):
        raise ValueError(f"robot_meshes must be 'visual', 'collision' or 'none', got {source!r}")
    key = ("mjca.io.output.robot_models", source)
    cached = robot.cache.get(key)
    if cached is not None:
        return cached
    models: dict[str, LinkModel] = {}
    if source != "none":
        # Loading the COLLADA meshes and encoding them is most of a writer's start-up (~0.5 s for
        # the Panda): a robot loaded again in the same process (another session, the tests)
        # reuses the encoded models of an identical URDF, each robot with its own copies.
        try:
            fingerprint = _models_fingerprint(robot, source)
            hash(fingerprint)
        except Exception:  # a URDF object of another shape: no sharing, the models all the same
            fingerprint = None
        shared = None if fingerprint is None else _MODELS_CACHE.get(fingerprint)
        if shared is None:
            disk = None if fingerprint is None else _models_cache_file(fingerprint)
            shared = None if disk is None else _read_models(disk)
            if shared is None:
                shared = _encode_models(robot, source)
                if disk is not None:
                    _write_models(disk, shared)
            if fingerprint is not None:
                _MODELS_CACHE.put(fingerprint, shared)
        models = {link: dataclasses.replace(m, bounds=m.bounds.copy()) for link, m in shared.items()}
    robot.cache[key] = models
    return models


class _SmallCache:
    """A thread-safe least-recently-used dict of a few entries."""

    def __init__(self, size: int):
        self._size, self._items, self._lock = size, OrderedDict(), threading.Lock()

    def get(self, key):
        with self._lock:
            value = self._items.get(key)
            if value is not None:
                self._items.move_to_end(key)
            return value

    def put(self, key, value) -> None:
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self._size:
                self._items.popitem(last=False)

    def clear(self) -> None:
        with self._lock:
            self._items.clear()


#: Encoded link models by ``_models_fingerprint``, for this process only.
_MODELS_CACHE = _SmallCache(8)


def _models_fingerprint(robot, source: str) -> tuple:
    """Everything ``_encode_models`` reads: the links' visual and collision elements (geometry,
    origin, material), the URDF's named materials, each mesh file's resolved path, size and
    modification time, and the mesh loader (``trimesh.load``: a patched one is a new key)."""
    import trimesh

    from ..robot import resolve_package_uri

    urdf_path = robot.config.urdf_path

    def array(value):
        if value is None:
            return None
        a = np.asarray(value, dtype=np.float64)
        return (a.shape, a.tobytes())

    def color(material):
        c = getattr(material, "color", None)
        return None if c is None else array(getattr(c, "rgba", None))

    def geometry(g):
        if g is None:
            return None
        if g.mesh is not None:
            try:
                filename = resolve_package_uri(g.mesh.filename, urdf_path)
                try:
                    st = os.stat(filename)
                    stat = (st.st_size, st.st_mtime_ns, st.st_ino, st.st_dev)
                except OSError as exc:
                    stat = repr(exc)
                where = (str(filename), stat)
            except Exception as exc:  # an unresolvable URI: the loader says so again
                where = (repr(exc),)
            return ("mesh", g.mesh.filename, where, array(g.mesh.scale))
        if g.box is not None:
            return ("box", array(g.box.size))
        if g.cylinder is not None:
            return ("cylinder", array(g.cylinder.radius), array(g.cylinder.length))
        if g.sphere is not None:
            return ("sphere", array(g.sphere.radius))
        return ("empty",)

    def elements(items):
        out = []
        for e in items or ():
            material = getattr(e, "material", None)
            out.append(
                (
                    geometry(e.geometry),
                    array(e.origin),
                    None if material is None else (getattr(material, "name", None), color(material)),
                )
            )
        return tuple(out)

    urdf_robot = robot.urdf.robot
    links = tuple((lk.name, elements(lk.visuals), elements(lk.collisions)) for lk in urdf_robot.links)
    materials = tuple((m.name, color(m)) for m in getattr(urdf_robot, "materials", None) or [])
    return (source, str(urdf_path), links, materials, trimesh.load)


_MODELS_FILE_FORMAT = "mjca robot models 1"
_MODELS_FILES_KEPT = 8


def models_cache_dir() -> Path | None:
    """Where encoded robot models are kept between processes: ``$MJCA_CACHE_DIR`` (empty: no
    cache on disk), else ``$XDG_CACHE_HOME/mjca``, else ``~/.cache/mjca``."""
    env = os.environ.get("MJCA_CACHE_DIR")
    if env is not None:
        return Path(env) if env else None
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "mjca"


def _models_cache_file(fingerprint: tuple) -> Path | None:
    """The cache file of a fingerprint; None when there is no cache on disk, or when the
    mesh loader is not trimesh's own (a patched loader's output must not be kept)."""
    import hashlib

    import trimesh

    *rest, loader = fingerprint
    if getattr(loader, "__module__", None) != "trimesh.exchange.load":
        return None
    try:
        folder = models_cache_dir()
    except RuntimeError:  # no home folder to be found
        return None
    if folder is None:
        return None
    try:
        import collada

        collada_version = getattr(collada, "__version__", "")
    except ImportError:  # pragma: no cover - a declared dependency
        collada_version = ""
    from .. import __version__

    # This module's own text is part of the key: a change to the encoding is a new file.
    code = hashlib.sha256(Path(__file__).read_bytes()).hexdigest()
    text = repr((_MODELS_FILE_FORMAT, __version__, code, trimesh.__version__, collada_version, tuple(rest)))
    return folder / f"robot-models-{hashlib.sha256(text.encode()).hexdigest()[:32]}.bin"


def _read_models(path: Path) -> dict[str, LinkModel] | None:
    """The models kept in ``path``; None when it is missing or unreadable (then made again).

    The file: one JSON line (format, and per link its fields and its data's length), then the
    links' data, back to back."""
    try:
        with open(path, "rb") as f:
            header = json.loads(f.readline())
            if header.get("format") != _MODELS_FILE_FORMAT:
                return None
            models = {}
            for entry in header["links"]:
                data = f.read(entry["length"])
                if len(data) != entry["length"]:
                    return None
                bounds = np.array(entry["bounds"], dtype=np.float64).reshape(2, 3)
                models[entry["link"]] = LinkModel(
                    entry["link"], data, entry["media_type"], entry["source"], bounds, entry["note"]
                )
            if f.read(1):
                return None
            return models
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None


def _write_models(path: Path, models: Mapping[str, LinkModel]) -> None:
    """Keep ``models`` in ``path`` (a temporary name, then a rename); quietly nothing where
    the folder cannot be written."""
    header = {
        "format": _MODELS_FILE_FORMAT,
        "links": [
            {"link": m.link, "media_type": m.media_type, "source": m.source, "bounds": m.bounds.tolist(),
             "note": m.note, "length": len(m.data)}
            for m in models.values()
        ],
    }
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(tmp, "wb") as f:
            f.write(json.dumps(header).encode() + b"\n")
            for m in models.values():
                f.write(m.data)
        os.replace(tmp, path)
    except OSError:
        try:
            tmp.unlink()
        except OSError:
            pass
        return
    try:  # keep the newest few: each URDF, mesh change or version makes a file of its own
        kept = sorted(path.parent.glob("robot-models-*.bin"), key=lambda p: p.stat().st_mtime, reverse=True)
        for old in kept[_MODELS_FILES_KEPT:]:
            old.unlink()
    except OSError:
        pass


def _encode_models(robot, source: str) -> dict[str, LinkModel]:
    models: dict[str, LinkModel] = {}
    if source != "none":
        for link in robot.urdf.robot.links:
            meshes, used, note = [], source, ""
            if source == "visual" and link.visuals:
                try:
                    meshes = _element_meshes(robot, link.visuals)
                except Exception as exc:  # any loader failure: draw the collision geometry instead
                    note = f"visual not loaded ({type(exc).__name__}: {exc})"
            if not meshes and link.collisions:
                if source == "visual" and not note:
                    note = "no visual geometry"
                used = "collision"
                meshes = _element_meshes(robot, link.collisions, color=_COLLISION_COLOR)
            if not meshes:
                continue
            data, bounds = _encode_glb(meshes)
            models[link.name] = LinkModel(link.name, data, _GLB, used, bounds, note if used != source else "")
    return models


# -- the writer ------------------------------------------------------------------------------


def _flat_params(prefix: str, params) -> dict[str, str]:
    """A dataclass as ``{prefix: TOML text, prefix.name: JSON value}``."""
    from ..params import to_toml

    out: dict[str, str] = {}
    try:
        out[prefix] = params.to_toml() if hasattr(params, "to_toml") else to_toml(params)
    except (TypeError, ValueError):
        out[prefix] = repr(params)
    for f in dataclasses.fields(params):
        value = getattr(params, f.name)
        if isinstance(value, tuple):
            value = list(value)
        try:
            out[f"{prefix}.{f.name}"] = json.dumps(value)
        except (TypeError, ValueError):
            out[f"{prefix}.{f.name}"] = repr(value)
    return out


class SessionWriter:
    """Writes one session's results to ``path`` as an MCAP file in Foxglove's schemas, atomically.

    Use it as a context manager::

        with SessionWriter("out.mcap", robot, T_base_camera=T, params=pipeline.params) as out:
            for depth, q, stamp in frames:
                result = pipeline.process(depth, q, stamp)
                out.write_frame(result, state=command.state)
                out.write_command(stamp, robot.joint_names, command.qd, command.state)

    The output appears under ``path`` only at ``close()``; until then it is
    ``.NAME.partial-XXXXXXXX`` beside it. See the module's docstring for the topics.

    Args:
        path: the output file (an existing one is replaced at close). Its folder must exist
            and be writable: ``OutputPathError`` (a ``ValueError``) otherwise, before anything
            is written.
        robot: the ``Robot`` of the frames.
        base_frame: the name of the base frame (default: the URDF root link).
        camera_frame: the name of the camera's optical frame.
        T_base_camera: (4, 4) the camera pose in the base frame, published on ``/tf`` with each
            frame; None publishes no camera transform.
        params: the ``PipelineParams`` used, for the metadata.
        control_params: the controller's parameters (a dataclass), for the metadata.
        input_file: the recording or scenario the session read, for the metadata.
        metadata: extra metadata key/values (strings).
        force_scale: arrow length per newton, m/N (> 0).
        robot_meshes: ``"visual"``, ``"collision"`` or ``"none"`` (see ``robot_models``).
        danger_distance, warning_distance: the nearest-distance line's colour thresholds, m.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        robot,
        *,
        base_frame: str | None = None,
        camera_frame: str = "camera",
        T_base_camera: np.ndarray | None = None,
        params=None,
        control_params=None,
        input_file: str | os.PathLike | None = None,
        metadata: Mapping[str, str] | None = None,
        force_scale: float = DEFAULT_FORCE_SCALE,
        robot_meshes: str = "visual",
        danger_distance: float = DANGER_DISTANCE,
        warning_distance: float = WARNING_DISTANCE,
    ):
        self.path = check_output_path(path)
        for name, value in (("force_scale", force_scale), ("danger_distance", danger_distance),
                            ("warning_distance", warning_distance)):
            number = not isinstance(value, bool) and isinstance(value, (int, float))
            if not (number and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if danger_distance > warning_distance:
            raise ValueError(
                f"danger_distance ({danger_distance}) must be <= warning_distance ({warning_distance})"
            )
        if T_base_camera is not None:
            from ..transforms import check_transform

            T_base_camera = check_transform(T_base_camera, "T_base_camera")
        extra = dict(metadata or {})
        for key, value in extra.items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise ValueError(f"metadata must map strings to strings, got {key!r}: {value!r}")
        for name, obj in (("params", params), ("control_params", control_params)):
            if obj is not None and not dataclasses.is_dataclass(obj):
                raise ValueError(f"{name} must be a dataclass instance, got {type(obj).__name__}")

        from foxglove_schemas_protobuf import (
            FrameTransforms_pb2,
            PointCloud_pb2,
            SceneUpdate_pb2,
        )

        self._pb_tf = FrameTransforms_pb2.FrameTransforms
        self._pb_cloud = PointCloud_pb2.PointCloud
        self._pb_scene = SceneUpdate_pb2.SceneUpdate

        self.robot = robot
        self.base_frame = base_frame or robot.urdf.base_link
        self.camera_frame = str(camera_frame)
        self.T_base_camera = T_base_camera
        self.force_scale = float(force_scale)
        self.danger_distance = float(danger_distance)
        self.warning_distance = float(warning_distance)
        self.models = robot_models(robot, robot_meshes)
        self._root = robot.urdf.base_link
        known = set(robot.link_poses(robot.home))  # the links Pinocchio poses
        self._links = [lk.name for lk in robot.urdf.robot.links if lk.name in known]
        self._tree = [
            (j.parent, j.child)
            for j in robot.urdf.robot.joints
            if j.parent in self._links and j.child in self._links
        ]

        from .. import __version__

        self._metadata: dict[str, str] = {
            "mjca_version": __version__,
            "robot": robot.name,
            "urdf": str(robot.config.urdf_path),
            "input": "" if input_file is None else os.fspath(input_file),
            "base_frame": self.base_frame,
            "camera_frame": self.camera_frame,
            "force_scale": repr(self.force_scale),
            "robot_meshes": self._mesh_summary(robot_meshes),
        }
        if params is not None:
            self._metadata.update(_flat_params("pipeline", params))
        if control_params is not None:
            self._metadata.update(_flat_params("control", control_params))
        self._metadata.update(extra)

        self.frames_written = 0
        self.commands_written = 0
        self.complete: bool | None = None  # set by close()
        self._schemas: dict[tuple, int] = {}
        self._channels: dict[str, tuple[int, tuple]] = {}
        self._json_channels: dict[str, tuple[str, Mapping[str, Any], int]] = {}  # topic -> (name, schema, id)
        self._robot_sent = False
        self._closed = False
        # Per-frame messages are filled into protobuf messages kept from frame to frame (every
        # field that varies is set on every frame; serialising a reused message gives the bytes
        # of a fresh one), made again when what they were made for (frames, radii) changes.
        self._tf_template: _Template | None = None
        self._cloud_template: _Template | None = None
        self._skeleton_template: _Template | None = None
        self._arrows_template: _Template | None = None
        self._command_names: tuple[tuple | None, str] = (None, "")  # (names, their JSON)
        self._frames_json: dict[tuple, str] = {}  # (skeleton frames, segment or None) -> JSON
        self._raw_channels: dict[str, tuple] = {}  # topic -> (schema data, names, channel) of write_raw_message

        from mcap.writer import CompressionType, Writer

        self._temp, self._file = self._open_temp()
        try:
            self._writer = Writer(self._file, compression=CompressionType.ZSTD)
            self._writer.start(profile="", library=f"mjca {__version__}")
        except BaseException:
            self._discard()
            raise

    # -- context manager -------------------------------------------------------------------

    def __enter__(self) -> "SessionWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if self._closed:
            return False
        if exc_type is None:
            self.close(complete=True)
            return False
        if self.frames_written == 0 and self.commands_written == 0:
            # nothing worth keeping: an existing file of the output's name stays as it was
            self._closed = True
            self.complete = False
            self._discard()
            return False
        try:
            self.close(complete=False)
        except Exception as close_error:  # keep the original exception; say what else failed
            if hasattr(exc, "add_note"):
                exc.add_note(f"mjca: the partial output could not be saved: {close_error!r}")
        return False

    @property
    def closed(self) -> bool:
        return self._closed

    # -- frames ----------------------------------------------------------------------------

    def update_metadata(self, values: Mapping[str, str]) -> None:
        """Add or replace metadata key/values (strings) of the record written at ``close()``,
        e.g. counts known only at the end. ``complete``, ``frames`` and ``commands`` are the
        writer's own and cannot be set."""
        self._check_open()
        for key, value in dict(values).items():
            if not isinstance(key, str) or not isinstance(value, str):
                raise ValueError(f"metadata must map strings to strings, got {key!r}: {value!r}")
            if key in ("complete", "frames", "commands"):
                raise ValueError(f"metadata key {key!r} is set by the writer at close")
        self._metadata.update(values)

    def write_frame(self, result, state: str | None = None) -> None:
        """Write one ``FrameResult`` (and the controller's state at its stamp, if any).

        Writes ``/tf``, ``/mjca/obstacles``, ``/mjca/skeleton``, ``/mjca/forces``,
        ``/mjca/distance`` and ``/mjca/joint_forces`` at the result's stamp, plus
        ``/mjca/robot`` before the first frame.
        """
        self._check_open()
        if state is not None and not isinstance(state, str):
            raise ValueError(f"state must be a string or None, got {state!r}")
        ns = _stamp_ns(result.stamp, "result.stamp")
        # Serialise everything first, then write in one short loop: an interrupt rarely lands
        # in the middle of a frame.
        batch: list[tuple[int, bytes]] = []
        if not self._robot_sent and self.models:
            batch.append((self._proto_channel(TOPICS["robot"], self._pb_scene), self._robot_scene(ns)))
        batch.append((self._proto_channel(TOPICS["tf"], self._pb_tf), self._transforms(result.q, ns)))
        batch.append(
            (self._proto_channel(TOPICS["obstacles"], self._pb_cloud), self._cloud(result.obstacles, ns))
        )
        batch.append((self._proto_channel(TOPICS["skeleton"], self._pb_scene), self._skeleton(result, ns)))
        batch.append((self._proto_channel(TOPICS["forces"], self._pb_scene), self._arrows(result, ns)))
        batch.append(
            (
                self._json_channel(TOPICS["distance"], "mjca.Distance", DISTANCE_SCHEMA),
                self._distance_json(result, state, ns),
            )
        )
        batch.append(
            (
                self._json_channel(TOPICS["joint_forces"], "mjca.JointForces", JOINT_FORCES_SCHEMA),
                self._joint_forces_json(result, ns),
            )
        )
        add = self._writer.add_message
        for channel, data in batch:
            add(channel, ns, data, ns)
        self._robot_sent = True
        self.frames_written += 1

    def write_command(self, stamp: float, names: Sequence[str], qd, state: str | None = None) -> None:
        """Write a joint velocity command (``/mjca/joint_command``): ``qd`` (n,) rad/s for ``names``."""
        # Hot path (every control step): the JSON text of
        # {"timestamp": {"sec", "nsec"}, "name": names, "velocity": qd, "state": state} is formed
        # directly, the names' JSON kept from the last call; json.dumps gives the same text.
        self._check_open()
        ns = _stamp_ns(stamp)
        key = tuple(names)
        known, names_json = self._command_names
        if key != known:
            text = [str(n) for n in key]
            names_json = json.dumps(text, separators=_JSON_COMPACT)
            # a tuple of str only: a non-str name may equal a str and print otherwise
            self._command_names = (key if all(type(n) is str for n in key) else None, names_json)
        qd = np.asarray(qd, dtype=np.float64)
        if qd.shape != (len(key),):
            raise ValueError(f"qd must have one value per joint name ({len(key)}), got shape {qd.shape}")
        velocity = qd.tolist()
        velocity_json = _floats_json(velocity)
        if "n" in velocity_json:  # inf or nan
            raise ValueError(f"qd must be finite, got {velocity}")
        if state is None:
            state_json = "null"
        elif isinstance(state, str):
            state_json = _json_string(state)
        else:
            raise ValueError(f"state must be a string or None, got {state!r}")
        sec, nsec = divmod(ns, 1_000_000_000)
        data = (
            f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"name":{names_json},'
            f'"velocity":{velocity_json},"state":{state_json}}}'
        ).encode()
        channel = self._json_channel(TOPICS["joint_command"], "mjca.JointCommand", JOINT_COMMAND_SCHEMA)
        self._writer.add_message(channel, ns, data, ns)
        self.commands_written += 1

    def write_json(self, topic: str, schema_name: str, schema: Mapping[str, Any], message: Mapping[str, Any],
                   stamp: float) -> None:
        """Write ``message`` as JSON on ``topic`` (schema encoding jsonschema) at ``stamp`` s."""
        self._check_open()
        ns = _stamp_ns(stamp)
        channel = self._json_channel(topic, schema_name, schema)
        self._writer.add_message(channel_id=channel, log_time=ns, data=self._dumps(message), publish_time=ns)

    def write_proto(self, topic: str, message, stamp: float) -> None:
        """Write a protobuf message (e.g. a ``foxglove.SceneUpdate``) on ``topic`` at ``stamp`` s."""
        self._check_open()
        ns = _stamp_ns(stamp)
        channel = self._proto_channel(topic, type(message))
        self._writer.add_message(channel_id=channel, log_time=ns, data=message.SerializeToString(), publish_time=ns)

    def write_raw(
        self,
        topic: str,
        schema_name: str,
        schema_encoding: str,
        schema_data: bytes,
        message_encoding: str,
        data: bytes,
        log_time_ns: int,
        publish_time_ns: int | None = None,
        sequence: int = 0,
        channel_metadata: Mapping[str, str] | None = None,
    ) -> None:
        """Copy a message through unchanged (e.g. a recording's ground truth).

        The topic's schema and channel (with ``channel_metadata``) are registered on first use;
        a topic already written with another schema or encoding is a ``ValueError``.
        """
        self._check_open()
        for name, value in (("log_time_ns", log_time_ns), ("publish_time_ns", publish_time_ns)):
            if value is None or (type(value) is int and value >= 0):
                continue
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
                raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
        channel = self._channel(
            topic, schema_name, schema_encoding, bytes(schema_data), message_encoding, channel_metadata
        )
        self._writer.add_message(
            channel,
            int(log_time_ns),
            bytes(data),
            int(log_time_ns if publish_time_ns is None else publish_time_ns),
            int(sequence),
        )

    def write_raw_message(self, message) -> None:
        """``write_raw`` of a recorded message: any object with ``topic``, ``schema_name``,
        ``schema_encoding``, ``schema_data``, ``message_encoding``, ``data``, ``log_time`` and
        ``publish_time`` (ns), and optionally ``channel_metadata`` (as ``mjca.io.RawMessage``)."""
        # Hot path (a recording's messages copied through): a topic's later messages with the very
        # schema object and names of its first go straight to the channel write_raw registered.
        topic = message.topic
        known = self._raw_channels.get(topic)
        if known is not None and not self._closed:
            schema_data, schema_name, schema_encoding, message_encoding, channel = known
            log_time, publish_time = message.log_time, message.publish_time
            if (
                message.schema_data is schema_data
                and message.schema_name == schema_name
                and message.schema_encoding == schema_encoding
                and message.message_encoding == message_encoding
                and type(log_time) is int
                and log_time >= 0
                and type(publish_time) is int
                and publish_time >= 0
            ):
                data = message.data
                self._writer.add_message(channel, log_time, data if type(data) is bytes else bytes(data), publish_time, 0)
                return
        self.write_raw(
            topic,
            message.schema_name,
            message.schema_encoding,
            message.schema_data,
            message.message_encoding,
            message.data,
            message.log_time,
            message.publish_time,
            channel_metadata=getattr(message, "channel_metadata", None),
        )
        if known is None:
            self._raw_channels[topic] = (
                message.schema_data,
                message.schema_name,
                message.schema_encoding,
                message.message_encoding,
                self._channels[topic][0],
            )

    def close(self, complete: bool = True) -> Path:
        """Finish the file (index, summary, metadata) and rename it to the output path.

        ``complete=False`` marks a session cut short (metadata ``complete = "false"``); the file
        is kept all the same. Closing twice does nothing. Returns the output path.
        """
        if self._closed:
            return self.path
        self._closed = True
        self.complete = bool(complete)
        try:
            metadata = dict(self._metadata)
            metadata.update(
                complete="true" if complete else "false",
                frames=str(self.frames_written),
                commands=str(self.commands_written),
            )
            self._writer.add_metadata(METADATA_NAME, metadata)
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            os.replace(self._temp, self.path)
        except BaseException:
            self._discard()
            raise
        return self.path

    # -- messages (public so that a live viewer can reuse them) ----------------------------

    def distance_message(self, result, state: str | None = None) -> dict[str, Any]:
        """The ``/mjca/distance`` JSON message (DISTANCE_SCHEMA) of a ``FrameResult``."""
        d = result.distance
        k = int(d.segment)
        frames = self.robot.skeleton_frames
        distance = float(d.distance)
        return {
            "timestamp": _time_json(_stamp_ns(result.stamp, "result.stamp")),
            "frame_id": self.base_frame,
            "min_distance_m": distance if math.isfinite(distance) else None,
            "obstacle_point": _list_or_none(d.obstacle_point),
            "surface_point": _list_or_none(d.surface_point),
            "robot_point": _list_or_none(d.robot_point),
            "segment": k,
            "segment_frames": [frames[k], frames[k + 1]] if 0 <= k < len(frames) - 1 else [],
            "obstacle_count": int(len(result.obstacles)),
            "end_effector": _list_or_none(result.skeleton[-1]),
            "state": state,
        }

    def joint_forces_message(self, result) -> dict[str, Any]:
        """The ``/mjca/joint_forces`` JSON message (JOINT_FORCES_SCHEMA) of a ``FrameResult``."""
        forces = np.asarray(result.forces.forces, dtype=np.float64)
        return {
            "timestamp": _time_json(_stamp_ns(result.stamp, "result.stamp")),
            "frame_id": self.base_frame,
            "joints": list(self.robot.skeleton_frames),
            "forces": [{"x": f[0], "y": f[1], "z": f[2]} for f in forces.tolist()],
            "magnitudes": np.linalg.norm(forces, axis=1).tolist(),
        }

    # -- internals -------------------------------------------------------------------------

    def _mesh_summary(self, source: str) -> str:
        if source == "none" or not self.models:
            return "none"
        fallback = [f"{m.link} ({m.note})" for m in self.models.values() if m.source != source]
        text = f"{source}, binary glTF"
        return text + ("; collision geometry for " + ", ".join(fallback) if fallback else "")

    def _open_temp(self):
        for _ in range(100):
            temp = self.path.with_name(f".{self.path.name}.partial-{secrets.token_hex(4)}")
            try:
                return temp, open(temp, "xb")
            except FileExistsError:
                continue
            except OSError as exc:
                raise OutputPathError(f"output {str(self.path)!r}: cannot write in its folder: {exc}") from exc
        raise OutputPathError(f"output {str(self.path)!r}: no free temporary name beside it")

    def _discard(self) -> None:
        try:
            self._file.close()
        except Exception:
            pass
        try:
            os.unlink(self._temp)
        except OSError:
            pass

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"SessionWriter for {str(self.path)!r} is closed")

    @staticmethod
    def _dumps(message: Mapping[str, Any]) -> bytes:
        return json.dumps(message, allow_nan=False, separators=(",", ":")).encode()

    def _channel(self, topic: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                 message_encoding: str, channel_metadata: Mapping[str, str] | None = None) -> int:
        key = (schema_name, schema_encoding, schema_data, message_encoding)
        known = self._channels.get(topic)
        if known is not None:
            if known[1] != key:
                raise ValueError(
                    f"topic {topic!r} is already written as {known[1][0]!r} ({known[1][3]}), "
                    f"cannot also write {schema_name!r} ({message_encoding})"
                )
            return known[0]
        schema_key = (schema_name, schema_encoding, schema_data)
        schema_id = self._schemas.get(schema_key)
        if schema_id is None:
            schema_id = self._writer.register_schema(name=schema_name, encoding=schema_encoding, data=schema_data)
            self._schemas[schema_key] = schema_id
        channel = self._writer.register_channel(
            topic=topic,
            message_encoding=message_encoding,
            schema_id=schema_id,
            metadata={str(k): str(v) for k, v in (channel_metadata or {}).items()},
        )
        self._channels[topic] = (channel, key)
        return channel

    def _proto_channel(self, topic: str, cls) -> int:
        known = self._channels.get(topic)
        if known is not None and known[1][0] == cls.DESCRIPTOR.full_name:
            return known[0]
        from mcap_protobuf.schema import build_file_descriptor_set

        data = build_file_descriptor_set(cls).SerializeToString()
        return self._channel(topic, cls.DESCRIPTOR.full_name, "protobuf", data, "protobuf")

    def _json_channel(self, topic: str, name: str, schema: Mapping[str, Any]) -> int:
        # Hot path (a command every control step): serialise a schema once per topic and schema
        # object, not once per message; another name or schema object is checked as before.
        known = self._json_channels.get(topic)
        if known is not None and known[0] == name and known[1] is schema:
            return known[2]
        data = json.dumps(schema, sort_keys=True).encode()
        channel = self._channel(topic, name, "jsonschema", data, "json")
        self._json_channels[topic] = (name, schema, channel)
        return channel

    # protobuf builders

    @staticmethod
    def _set_time(field, ns: int) -> None:
        field.seconds, field.nanos = divmod(ns, 1_000_000_000)

    @staticmethod
    def _set_pose(pose, position=(0.0, 0.0, 0.0), orientation=(0.0, 0.0, 0.0, 1.0)) -> None:
        pose.position.x, pose.position.y, pose.position.z = (float(v) for v in position)
        o = pose.orientation
        o.x, o.y, o.z, o.w = (float(v) for v in orientation)

    @staticmethod
    def _set_color(color, rgba) -> None:
        color.r, color.g, color.b, color.a = rgba

    def _robot_scene(self, ns: int) -> bytes:
        update = self._pb_scene()
        for link, model in self.models.items():
            entity = update.entities.add()
            self._set_time(entity.timestamp, ns)
            entity.frame_id = link
            entity.id = f"robot/{link}"
            entity.frame_locked = True  # follow the link's /tf; lifetime 0: for ever
            meta = entity.metadata.add()
            meta.key, meta.value = "source", model.source
            primitive = entity.models.add()
            self._set_pose(primitive.pose)
            primitive.scale.x = primitive.scale.y = primitive.scale.z = 1.0
            if model.source == "collision":
                primitive.override_color = True
                self._set_color(primitive.color, _COLLISION_COLOR)
            primitive.media_type = model.media_type
            primitive.data = model.data
        return update.SerializeToString()

    def _transforms(self, q, ns: int) -> bytes:
        T_camera = self.T_base_camera
        key = (self.base_frame, self._root, self.camera_frame, None if T_camera is None else T_camera.tobytes())
        tpl = self._tf_template
        if tpl is None or tpl.key != key:
            tpl = self._tf_template = self._make_tf_template(key)
        seconds, nanos = divmod(ns, 1_000_000_000)
        for stamp in tpl.stamps:
            stamp.seconds = seconds
            stamp.nanos = nanos
        poses = self.robot.link_poses(q, self._links)
        if tpl.tree:
            # parent -> child for every joint at once: the same LAPACK solve, matrix by matrix
            relative = np.linalg.solve(
                np.array([poses[parent] for parent in tpl.parents]),
                np.array([poses[child] for child in tpl.children]),
            )
            for (translation, rotation), T, matrix in zip(tpl.tree, relative.tolist(), relative):
                translation.x, translation.y, translation.z = T[0][3], T[1][3], T[2][3]
                quaternion = _matrix_quaternion(T) or quaternion_from_matrix(matrix).tolist()
                rotation.x, rotation.y, rotation.z, rotation.w = quaternion
        return tpl.message.SerializeToString()

    def _make_tf_template(self, key) -> "_Template":
        message = self._pb_tf()
        stamps = []

        def add(parent: str, child: str, T: np.ndarray | None = None):
            tf = message.transforms.add()
            stamps.append(tf.timestamp)
            tf.parent_frame_id, tf.child_frame_id = parent, child
            if T is not None:  # a fixed transform: set once
                tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in T[:3, 3])
                r = tf.rotation
                r.x, r.y, r.z, r.w = (float(v) for v in quaternion_from_matrix(T))
            return tf

        if self.base_frame != self._root:
            add(self.base_frame, self._root, np.eye(4))
        if self.T_base_camera is not None:
            add(self.base_frame, self.camera_frame, self.T_base_camera)
        tree = []
        for parent, child in self._tree:
            tf = add(parent, child)
            tree.append((tf.translation, tf.rotation))
        return _Template(
            key=key,
            message=message,
            stamps=stamps,
            tree=tree,
            parents=[parent for parent, _ in self._tree],
            children=[child for _, child in self._tree],
        )

    def _cloud(self, obstacles, ns: int) -> bytes:
        points = np.ascontiguousarray(np.asarray(obstacles, dtype="<f4").reshape(-1, 3))
        tpl = self._cloud_template
        if tpl is None or tpl.key != self.base_frame:
            from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField

            cloud = self._pb_cloud()
            cloud.frame_id = self.base_frame
            self._set_pose(cloud.pose)
            cloud.point_stride = 12
            for k, name in enumerate("xyz"):
                cloud.fields.add(name=name, offset=4 * k, type=PackedElementField.FLOAT32)
            tpl = self._cloud_template = _Template(key=self.base_frame, message=cloud, stamp=cloud.timestamp)
        tpl.stamp.seconds, tpl.stamp.nanos = divmod(ns, 1_000_000_000)
        tpl.message.data = points.tobytes()
        return tpl.message.SerializeToString()

    def _safety_color(self, distance: float):
        if distance < self.danger_distance:
            return _RED
        if distance < self.warning_distance:
            return _AMBER
        return _GREEN

    def _skeleton(self, result, ns: int) -> bytes:
        skeleton = np.asarray(result.skeleton, dtype=np.float64)
        radii = np.asarray(self.robot.radii, dtype=np.float64)
        n = len(radii)
        if skeleton.ndim != 2 or skeleton.shape[1] != 3 or len(skeleton) < n + 1:
            raise ValueError(
                f"result.skeleton must be ({n + 1}, 3) points (the robot's {n} segments), got shape {skeleton.shape}"
            )
        key = (self.base_frame, radii.tobytes(), len(skeleton))
        tpl = self._skeleton_template
        if tpl is None or tpl.key != key:
            tpl = self._skeleton_template = self._make_skeleton_template(key, radii, len(skeleton))
        seconds, nanos = divmod(ns, 1_000_000_000)
        for stamp in tpl.stamps:
            stamp.seconds = seconds
            stamp.nanos = nanos

        points = skeleton.tolist()
        if n:
            a, b = skeleton[:n], skeleton[1 : n + 1]
            axes = b - a  # each row contiguous, as b - a of two points is
            middles = (0.5 * (a + b)).tolist()
            for k, ((position, orientation, size), (dx, dy, dz)) in enumerate(zip(tpl.cylinders, axes.tolist())):
                d = axes[k]
                length = math.sqrt(d.dot(d))  # np.linalg.norm(b - a)
                quaternion = _axis_quaternion(2, dx, dy, dz, length) or quaternion_between((0.0, 0.0, 1.0), d).tolist()
                position.x, position.y, position.z = middles[k]
                orientation.x, orientation.y, orientation.z, orientation.w = quaternion
                size.z = length
            spheres = tpl.spheres  # per segment k: at J_k, then at J_k+1
            for k in range(n):
                first, second = spheres[2 * k], spheres[2 * k + 1]
                first.x, first.y, first.z = points[k]
                second.x, second.y, second.z = points[k + 1]
        for point, p in zip(tpl.axis, points):
            point.x, point.y, point.z = p

        d = result.distance
        if d.obstacle_point is not None and d.surface_point is not None and math.isfinite(d.distance):
            nearest = tpl.nearest
            if tpl.line is None:
                from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive

                line = nearest.lines.add()
                line.type = LinePrimitive.LINE_LIST
                self._set_pose(line.pose)
                line.thickness = 0.008
                ends = (line.points.add(), line.points.add())
                meta = nearest.metadata.add()
                meta.key = "distance_m"
                tpl.line = (ends, line.color, meta)
            ends, color, meta = tpl.line
            for point, p in zip(ends, (d.obstacle_point, d.surface_point)):
                point.x, point.y, point.z = float(p[0]), float(p[1]), float(p[2])
            self._set_color(color, self._safety_color(float(d.distance)))
            meta.value = f"{float(d.distance):.4f}"
        elif tpl.line is not None:  # no line this frame
            tpl.nearest.ClearField("lines")
            tpl.nearest.ClearField("metadata")
            tpl.line = None
        return tpl.message.SerializeToString()

    def _make_skeleton_template(self, key, radii: np.ndarray, points: int) -> "_Template":
        from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive

        update = self._pb_scene()
        envelopes = update.entities.add()
        envelopes.frame_id, envelopes.id = self.base_frame, "envelopes"
        cylinders, spheres = [], []
        for radius in radii:
            cylinder = envelopes.cylinders.add()
            cylinder.size.x = cylinder.size.y = 2.0 * radius
            cylinder.bottom_scale = cylinder.top_scale = 1.0
            self._set_color(cylinder.color, _ENVELOPE_COLOR)
            cylinders.append((cylinder.pose.position, cylinder.pose.orientation, cylinder.size))
            for _ in range(2):
                sphere = envelopes.spheres.add()
                self._set_pose(sphere.pose)
                sphere.size.x = sphere.size.y = sphere.size.z = 2.0 * radius
                self._set_color(sphere.color, _ENVELOPE_COLOR)
                spheres.append(sphere.pose.position)
        axis = envelopes.lines.add()
        axis.type = LinePrimitive.LINE_STRIP
        self._set_pose(axis.pose)
        axis.thickness = 0.004
        axis_points = [axis.points.add() for _ in range(points)]
        self._set_color(axis.color, _AXIS_COLOR)
        nearest = update.entities.add()  # replaces the last frame's; empty when there is none
        nearest.frame_id, nearest.id = self.base_frame, "nearest"
        return _Template(
            key=key,
            message=update,
            stamps=(envelopes.timestamp, nearest.timestamp),
            cylinders=cylinders,
            spheres=spheres,
            axis=axis_points,
            nearest=nearest,
            line=None,
        )

    def _arrows(self, result, ns: int) -> bytes:
        skeleton = np.asarray(result.skeleton, dtype=np.float64)
        forces = np.ascontiguousarray(np.asarray(result.forces.forces, dtype=np.float64))
        if skeleton.ndim != 2 or skeleton.shape[1] != 3 or forces.ndim != 2 or forces.shape[1] != 3:
            raise ValueError(
                f"result.skeleton and result.forces.forces must be (n+1, 3), got shapes {skeleton.shape}, {forces.shape}"
            )
        tpl = self._arrows_template
        if tpl is None or tpl.key != self.base_frame:
            update = self._pb_scene()
            entity = update.entities.add()
            entity.frame_id, entity.id = self.base_frame, "forces"
            tpl = self._arrows_template = _Template(
                key=self.base_frame, message=update, entity=entity, stamp=entity.timestamp, arrows=[]
            )
        tpl.stamp.seconds, tpl.stamp.nanos = divmod(ns, 1_000_000_000)
        drawn = []
        force_scale = self.force_scale
        joints, values = skeleton.tolist(), forces.tolist()
        for k in range(min(len(joints), len(values))):
            f = forces[k]
            magnitude = math.sqrt(f.dot(f))  # np.linalg.norm(force)
            length = force_scale * magnitude
            if not (math.isfinite(length) and length > 1e-9):
                continue
            fx, fy, fz = values[k]
            quaternion = _axis_quaternion(0, fx, fy, fz, magnitude) or quaternion_between((1.0, 0.0, 0.0), f).tolist()
            drawn.append((joints[k], quaternion, length))
        arrows = tpl.arrows
        if len(arrows) != len(drawn):
            tpl.entity.ClearField("arrows")
            arrows.clear()
            for _ in drawn:
                arrow = tpl.entity.arrows.add()
                arrow.shaft_diameter = 0.01
                arrow.head_diameter = 0.025
                self._set_color(arrow.color, _ARROW_COLOR)
                arrows.append((arrow, arrow.pose.position, arrow.pose.orientation))
        for (arrow, position, orientation), (joint, quaternion, length) in zip(arrows, drawn):
            position.x, position.y, position.z = joint
            orientation.x, orientation.y, orientation.z, orientation.w = quaternion
            arrow.shaft_length = 0.75 * length
            arrow.head_length = 0.25 * length
        return tpl.message.SerializeToString()

    # JSON frame messages: the text of json.dumps(distance_message(...)) and
    # json.dumps(joint_forces_message(...)) formed directly; anything out of the ordinary (a value
    # that is not finite, a point that is not a flat vector, a subclass with its own messages)
    # goes the plain way, which writes it or raises as before.

    def _frames_text(self, frames: Sequence[str], k: int | None) -> str:
        """The JSON of the skeleton frames (k None) or of segment k's two frames."""
        key = (frames, k)
        try:
            return self._frames_json[key]
        except KeyError:
            pass
        except TypeError:  # frames not hashable (a list): no cache
            key = None
        if k is None:
            value = list(frames)
        else:
            value = [frames[k], frames[k + 1]] if 0 <= k < len(frames) - 1 else []
        text = json.dumps(value, separators=_JSON_COMPACT)
        if key is not None and len(self._frames_json) < 1024:
            self._frames_json[key] = text
        return text

    def _distance_json(self, result, state: str | None, ns: int) -> bytes:
        if type(self).distance_message is SessionWriter.distance_message:
            d = result.distance
            k = int(d.segment)
            frames = self.robot.skeleton_frames
            distance = float(d.distance)
            texts = []
            for point in (d.obstacle_point, d.surface_point, d.robot_point, result.skeleton[-1]):
                if point is None:
                    texts.append("null")
                    continue
                values = np.asarray(point, dtype=np.float64)
                if values.ndim != 1:
                    break
                text = _floats_json(values.tolist())
                if "n" in text:
                    break
                texts.append(text)
            else:
                obstacle, surface, robot_point, end_effector = texts
                sec, nsec = divmod(ns, 1_000_000_000)
                return (
                    f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"frame_id":{_json_string(self.base_frame)},'
                    f'"min_distance_m":{float.__repr__(distance) if math.isfinite(distance) else "null"},'
                    f'"obstacle_point":{obstacle},"surface_point":{surface},"robot_point":{robot_point},'
                    f'"segment":{k},"segment_frames":{self._frames_text(frames, k)},'
                    f'"obstacle_count":{int(len(result.obstacles))},"end_effector":{end_effector},'
                    f'"state":{"null" if state is None else _json_string(state)}}}'
                ).encode()
        return self._dumps(self.distance_message(result, state))

    def _joint_forces_json(self, result, ns: int) -> bytes:
        if type(self).joint_forces_message is SessionWriter.joint_forces_message:
            forces = np.asarray(result.forces.forces, dtype=np.float64)
            if forces.ndim == 2 and forces.shape[1] >= 3:
                r = float.__repr__
                vectors = ",".join([f'{{"x":{r(f[0])},"y":{r(f[1])},"z":{r(f[2])}}}' for f in forces.tolist()])
                magnitudes = _floats_json(np.linalg.norm(forces, axis=1).tolist())
                if "n" not in vectors and "n" not in magnitudes:
                    sec, nsec = divmod(ns, 1_000_000_000)
                    return (
                        f'{{"timestamp":{{"sec":{sec},"nsec":{nsec}}},"frame_id":{_json_string(self.base_frame)},'
                        f'"joints":{self._frames_text(self.robot.skeleton_frames, None)},'
                        f'"forces":[{vectors}],"magnitudes":{magnitudes}}}'
                    ).encode()
        return self._dumps(self.joint_forces_message(result))


class _Template:
    """A protobuf message kept between frames, with handles on the parts that change."""

    def __init__(self, **parts):
        self.__dict__.update(parts)
