"""The Foxglove (protobuf) messages of a session's frames: ``/tf``, ``/mjca/robot``,
``/mjca/obstacles``, ``/mjca/skeleton`` and ``/mjca/forces`` (see ``mjca.io.schemas``).

``FoxgloveScenes`` serialises one frame's messages. Each is filled into a protobuf message kept
from frame to frame (every field that varies is set on every frame; serialising a reused
message gives the bytes of a fresh one), made again when what it was made for (the frames, the
radii) changes.

- **/tf** follows the URDF tree (parent link -> child link, as robot_state_publisher does), so it
  agrees with a recording's own robot transforms. A ``base_frame`` other than the URDF root gets
  an identity transform base_frame -> root (the pipeline's base frame is the root link's).
- **/mjca/skeleton**: entity "envelopes": per segment a cylinder and two end spheres (the
  capsule, translucent) and the skeleton axis as a line strip; entity "nearest": a line
  O_min -> P_e coloured by safety: red below ``danger_distance`` (0.15 m, the paper's limit),
  amber below ``warning_distance`` (0.30 m, rho), green beyond; no line without obstacles.
- **/mjca/forces**: entity "forces", an arrow at each skeleton joint with a non-zero force, tail
  at the joint, length ``force_scale * |F|`` (default 0.005 m/N: 60 N is 0.30 m), a quarter of
  it head.
- **/mjca/robot**: one entity per link with geometry, framed in that link (frame_locked,
  lifetime 0), its glTF model (``mjca.io.robot_models``); sent once, with the first frame.
"""

from __future__ import annotations

import math
from typing import Mapping

import numpy as np

from ..transforms import quaternion_between, quaternion_from_matrix
from .robot_models import COLLISION_COLOR, LinkModel

__all__ = ["DANGER_DISTANCE", "DEFAULT_FORCE_SCALE", "FoxgloveScenes", "WARNING_DISTANCE"]

#: Arrow length per newton of force, m/N.
DEFAULT_FORCE_SCALE = 0.005
#: Nearest-distance line colours: red below DANGER_DISTANCE, amber below WARNING_DISTANCE, m.
DANGER_DISTANCE = 0.15
WARNING_DISTANCE = 0.30

_ENVELOPE_COLOR = (0.25, 0.6, 1.0, 0.25)
_AXIS_COLOR = (0.9, 0.9, 0.9, 0.8)
_ARROW_COLOR = (1.0, 0.3, 0.1, 0.9)
_RED, _AMBER, _GREEN = (1.0, 0.1, 0.1, 1.0), (1.0, 0.65, 0.0, 1.0), (0.1, 0.85, 0.2, 1.0)
_X, _Z = (1.0, 0.0, 0.0), (0.0, 0.0, 1.0)  # a cylinder's axis, an arrow's direction


class FoxgloveScenes:
    """One session's Foxglove messages, frame by frame, as serialised protobuf bytes.

    Args:
        robot: the ``Robot``.
        base_frame: the frame of every geometry (the URDF root unless named otherwise).
        camera_frame: the camera's optical frame, for ``/tf``.
        T_base_camera: (4, 4) the camera pose (a checked transform), or None (no camera on /tf).
        models: {link: LinkModel} for ``/mjca/robot``.
        force_scale: arrow length per newton, m/N. danger_distance, warning_distance: m.
    """

    def __init__(self, robot, *, base_frame: str, camera_frame: str, T_base_camera: np.ndarray | None,
                 models: Mapping[str, LinkModel], force_scale: float, danger_distance: float,
                 warning_distance: float):
        from foxglove_schemas_protobuf import FrameTransforms_pb2, PointCloud_pb2, SceneUpdate_pb2

        #: the protobuf classes of the messages (a writer registers their schemas)
        self.tf_class = FrameTransforms_pb2.FrameTransforms
        self.cloud_class = PointCloud_pb2.PointCloud
        self.scene_class = SceneUpdate_pb2.SceneUpdate
        self.robot = robot
        self.base_frame = base_frame
        self.camera_frame = camera_frame
        self.T_base_camera = T_base_camera
        self.models = models
        self.force_scale = force_scale
        self.danger_distance = danger_distance
        self.warning_distance = warning_distance
        self._root = robot.urdf.base_link
        known = set(robot.link_poses(robot.home))  # the links Pinocchio poses
        self._links = [lk.name for lk in robot.urdf.robot.links if lk.name in known]
        self._tree = [
            (j.parent, j.child)
            for j in robot.urdf.robot.joints
            if j.parent in self._links and j.child in self._links
        ]
        self._tf_template: _Template | None = None
        self._cloud_template: _Template | None = None
        self._skeleton_template: _Template | None = None
        self._arrows_template: _Template | None = None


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

    def robot_scene(self, ns: int) -> bytes:
        """``/mjca/robot`` at ``ns`` (ns): every link's model."""
        update = self.scene_class()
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
                self._set_color(primitive.color, COLLISION_COLOR)
            primitive.media_type = model.media_type
            primitive.data = model.data
        return update.SerializeToString()

    def transforms(self, q, ns: int) -> bytes:
        """``/tf`` at joint positions ``q`` (rad) and ``ns``."""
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
                rotation.x, rotation.y, rotation.z, rotation.w = quaternion_from_matrix(matrix).tolist()
        return tpl.message.SerializeToString()

    def _make_tf_template(self, key) -> "_Template":
        message = self.tf_class()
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

    def cloud(self, obstacles, ns: int) -> bytes:
        """``/mjca/obstacles``: (N, 3) points, base frame, m."""
        points = np.ascontiguousarray(np.asarray(obstacles, dtype="<f4").reshape(-1, 3))
        tpl = self._cloud_template
        if tpl is None or tpl.key != self.base_frame:
            from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField

            cloud = self.cloud_class()
            cloud.frame_id = self.base_frame
            self._set_pose(cloud.pose)
            cloud.point_stride = 12
            for k, name in enumerate("xyz"):
                cloud.fields.add(name=name, offset=4 * k, type=PackedElementField.FLOAT32)
            tpl = self._cloud_template = _Template(key=self.base_frame, message=cloud, stamp=cloud.timestamp)
        tpl.stamp.seconds, tpl.stamp.nanos = divmod(ns, 1_000_000_000)
        tpl.message.data = points.tobytes()
        return tpl.message.SerializeToString()

    def safety_color(self, distance: float):
        """The RGBA of the nearest-distance line at ``distance`` m."""
        if distance < self.danger_distance:
            return _RED
        if distance < self.warning_distance:
            return _AMBER
        return _GREEN

    def skeleton(self, result, ns: int) -> bytes:
        """``/mjca/skeleton`` of a ``FrameResult``."""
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
            for k, (position, orientation, size) in enumerate(tpl.cylinders):
                d = axes[k]
                length = math.sqrt(d.dot(d))  # np.linalg.norm
                quaternion = quaternion_between(_Z, d).tolist()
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
            self._set_color(color, self.safety_color(float(d.distance)))
            meta.value = f"{float(d.distance):.4f}"
        elif tpl.line is not None:  # no line this frame
            tpl.nearest.ClearField("lines")
            tpl.nearest.ClearField("metadata")
            tpl.line = None
        return tpl.message.SerializeToString()

    def _make_skeleton_template(self, key, radii: np.ndarray, points: int) -> "_Template":
        from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive

        update = self.scene_class()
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

    def arrows(self, result, ns: int) -> bytes:
        """``/mjca/forces`` of a ``FrameResult``."""
        skeleton = np.asarray(result.skeleton, dtype=np.float64)
        forces = np.ascontiguousarray(np.asarray(result.forces.forces, dtype=np.float64))
        if skeleton.ndim != 2 or skeleton.shape[1] != 3 or forces.ndim != 2 or forces.shape[1] != 3:
            raise ValueError(
                f"result.skeleton and result.forces.forces must be (n+1, 3), got shapes {skeleton.shape}, {forces.shape}"
            )
        tpl = self._arrows_template
        if tpl is None or tpl.key != self.base_frame:
            update = self.scene_class()
            entity = update.entities.add()
            entity.frame_id, entity.id = self.base_frame, "forces"
            tpl = self._arrows_template = _Template(
                key=self.base_frame, message=update, entity=entity, stamp=entity.timestamp, arrows=[]
            )
        tpl.stamp.seconds, tpl.stamp.nanos = divmod(ns, 1_000_000_000)
        drawn = []
        force_scale = self.force_scale
        joints = skeleton.tolist()
        for k in range(min(len(joints), len(forces))):
            f = forces[k]
            length = force_scale * math.sqrt(f.dot(f))  # np.linalg.norm
            if not (math.isfinite(length) and length > 1e-9):
                continue
            drawn.append((joints[k], quaternion_between(_X, f).tolist(), length))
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


class _Template:
    """A protobuf message kept between frames, with handles on the parts that change."""

    def __init__(self, **parts):
        self.__dict__.update(parts)
