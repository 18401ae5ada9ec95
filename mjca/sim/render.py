"""Depth rendering with Open3D's RaycastingScene (CPU, headless).

Rays leave the camera through the pixel centres at integer (u, v) (SPEC 1), along each pixel's
undistorted ray, so that ``mjca.depth_to_points`` of a rendered image lands exactly on the
surfaces that were rendered. The image holds z-depth (along the optical axis), not ray range.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import trimesh

from ..camera import CameraIntrinsics
from ..robot import Robot
from ..transforms import check_transform

__all__ = ["DepthRenderer", "robot_meshes_base"]


def robot_meshes_base(robot: Robot, q: np.ndarray) -> list[trimesh.Trimesh]:
    """The robot's envelope-link collision parts posed at configuration q ((n_q,) rad), as
    trimesh meshes in the base frame, m."""
    poses = robot.link_poses(q, list(robot.collision_meshes))
    out = []
    for link, parts in robot.collision_meshes.items():
        for part in parts:
            out.append(part.copy().apply_transform(poses[link]))
    return out


class DepthRenderer:
    """Renders (H, W) depth images of triangle meshes from a camera pose.

    Args:
        intrinsics: the camera; its rays (undistorted where it has distortion) are cast.
    """

    def __init__(self, intrinsics: CameraIntrinsics):
        self.intrinsics = intrinsics
        rays = intrinsics.rays.reshape(-1, 2)
        directions = np.column_stack([rays, np.ones(rays.shape[0])])
        self._z_per_range = 1.0 / np.linalg.norm(directions, axis=1)
        self._directions_camera = directions * self._z_per_range[:, None]

    def render(
        self, meshes_base: list[trimesh.Trimesh], T_base_camera: np.ndarray, *, with_incidence: bool = False
    ):
        """Render the z-depth of the meshes seen from T_base_camera.

        Args:
            meshes_base: triangle meshes in the base frame, m.
            T_base_camera: (4, 4) pose of the optical camera frame in the base frame.
            with_incidence: also return each pixel's |cos| of the angle between its ray and
                the surface normal it hit (1 head-on, 0 grazing; 0 where nothing is hit).

        Returns:
            (H, W) float32 depth, m, 0 where nothing is hit; and with ``with_incidence`` the
            (H, W) float32 cosines too.
        """
        T = check_transform(T_base_camera, "T_base_camera")
        scene = o3d.t.geometry.RaycastingScene()
        for mesh in meshes_base:
            scene.add_triangles(
                o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)),
            )
        origins = np.broadcast_to(T[:3, 3], self._directions_camera.shape)
        directions = self._directions_camera @ T[:3, :3].T
        rays = o3d.core.Tensor(np.hstack([origins, directions]).astype(np.float32))
        hits = scene.cast_rays(rays)
        t_hit = hits["t_hit"].numpy().astype(np.float64)
        hit = np.isfinite(t_hit)
        shape = (self.intrinsics.height, self.intrinsics.width)
        depth = np.where(hit, t_hit * self._z_per_range, 0.0).reshape(shape).astype(np.float32)
        if not with_incidence:
            return depth
        normals = hits["primitive_normals"].numpy()
        cosine = np.abs(np.einsum("ij,ij->i", normals, directions))
        return depth, np.where(hit, cosine, 0.0).reshape(shape).astype(np.float32)
