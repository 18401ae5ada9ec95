"""A built-in example frame: the Panda, a hand-sized sphere near its wrist, a floor, a camera.

Used by ``mjca demo`` and the README: it needs no recording and no camera, and it knows the
true answer (the sphere's clearance to the skeleton capsules) to compare with.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from ..camera import CameraIntrinsics
from ..distance import project_onto_segments
from ..robot import Robot
from ..transforms import look_at
from .render import DepthRenderer, robot_meshes_base

__all__ = ["DemoFrame", "demo_frame"]


@dataclass(frozen=True)
class DemoFrame:
    """A rendered depth frame with its ground truth.

    Attributes:
        depth: (H, W) uint16 depth, mm (as a Kinect driver publishes it).
        intrinsics: the camera. T_base_camera: (4, 4) camera pose, base frame.
        q: (n_q,) the robot's configuration, rad.
        obstacle_center: (3,) the sphere's centre, base frame, m. obstacle_radius: m.
        true_distance: the sphere surface's true distance to the nearest envelope capsule, m.
    """

    depth: np.ndarray
    intrinsics: CameraIntrinsics
    T_base_camera: np.ndarray
    q: np.ndarray
    obstacle_center: np.ndarray
    obstacle_radius: float
    true_distance: float


def demo_frame(robot: Robot, gap: float = 0.12, obstacle_radius: float = 0.05) -> DemoFrame:
    """Render the example: a sphere ``gap`` m from the wrist capsule's surface, seen by a
    Kinect V2 from (1.8, 0, 0.9) looking at (0.4, 0, 0.4), with a floor at z = 0."""
    q = robot.home
    skeleton = robot.skeleton_points(q)
    k = len(skeleton) - 2  # the last segment: wrist to tool tip
    middle = 0.5 * (skeleton[k] + skeleton[k + 1])
    center = middle + np.array([0.0, 1.0, 0.0]) * (robot.radii[k] + gap + obstacle_radius)
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=obstacle_radius)
    sphere.apply_translation(center)
    floor = trimesh.creation.box(extents=(4.0, 4.0, 0.02))
    floor.apply_translation((0.0, 0.0, -0.01))
    intrinsics = CameraIntrinsics.kinect_v2()
    T_base_camera = look_at((1.8, 0.0, 0.9), (0.4, 0.0, 0.4))
    depth_m = DepthRenderer(intrinsics).render(robot_meshes_base(robot, q) + [sphere, floor], T_base_camera)
    depth_mm = np.round(depth_m * 1000.0).astype(np.uint16)
    proj = project_onto_segments(center[None, :], skeleton, robot.radii)
    true_distance = float(proj.envelope_distance.min() - obstacle_radius)
    return DemoFrame(depth_mm, intrinsics, T_base_camera, q, center, obstacle_radius, true_distance)
