"""Depth rendering with Open3D's RaycastingScene (CPU, headless).

Rays leave the camera through the pixel centres at integer (u, v) (SPEC 1), along each pixel's
undistorted ray, so that ``mjca.depth_to_points`` of a rendered image lands exactly on the
surfaces that were rendered. The image holds z-depth (along the optical axis), not ray range.

Two renderers give the same image:

- ``DepthRenderer.render``: every mesh into one new scene, every ray cast (the reference);
- ``SceneRenderer``: a fixed camera over static meshes (floor, walls) and moving groups (the
  robot, each obstacle). The rays are formed once, and the static meshes' hits are cast once.
  Each frame builds the reference's scene (the same meshes, added in the same order) but casts
  only the rays that can reach a moving group: those through the bounding box of its
  vertices' projections, a few pixels wider (a mesh across the camera plane: stretched to the
  image's edge on the sides its crossing can run to; one behind the camera: none); every
  other ray can only hit the static meshes.
  Embree's answer for a ray does not depend on which other rays are cast with it, so each
  cast ray gets the reference's hit, ties between triangles included (the triangle a ray
  through a shared edge reports depends on the scene's BVH: hence the whole scene).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d
import trimesh
from trimesh import transformations as _tf
from trimesh import util as _tm_util

from ..camera import CameraIntrinsics
from ..robot import Robot
from ..transforms import check_transform
from ._sim_kernels import gather_rays, scatter_hits

__all__ = ["DepthRenderer", "SceneRenderer", "MeshGroup", "robot_meshes_base", "posed_vertices"]


_IDENTITY4 = np.eye(4)


def posed_vertices(vertices: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """(V, 3) float64 vertices moved by a (4, 4) transform, the very numbers
    ``trimesh.Trimesh.apply_transform`` gives (its near-identity shortcut included), m."""
    matrix = np.asarray(matrix, order="C", dtype=np.float64)
    if _tm_util.allclose(matrix, _IDENTITY4, 1e-8):
        return np.asarray(vertices, dtype=np.float64)
    return _tf.transform_points(vertices, matrix=matrix)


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


@dataclass
class MeshGroup:
    """Triangle meshes that move together (the robot, one obstacle), posed in the base frame.

    Attributes:
        vertices: per mesh, (V, 3) float64 vertices, base frame, m. A read-only array handed
            in again (the very object) is taken to hold the same numbers as before: its pixel
            box and float32 copy are kept (``SceneRenderer``).
        faces: per mesh, (F, 3) integer vertex indices.
    """

    vertices: list
    faces: list


class SceneRenderer:
    """A fixed camera's depth images of static meshes and moving ``MeshGroup`` s.

    ``render(groups)`` gives what ``DepthRenderer.render(meshes, T_base_camera,
    with_incidence=True)`` gives for ``meshes`` = the groups' meshes with the static ones
    inserted before group ``static_index`` (the reference's order), faster (see the module).

    Args:
        intrinsics: the camera. T_base_camera: (4, 4) its optical frame in the base frame.
        static_meshes: trimesh meshes that never move (floor, walls), base frame, m.
        static_index: where the static meshes come among the groups in the scene.
        margin_px: pixels added on each side of a group's projected bounding box.
        nthreads: threads casting a frame's rays (0: Open3D's choice, every core). Each ray's
            hit is the same whatever the count.
    """

    def __init__(self, intrinsics: CameraIntrinsics, T_base_camera: np.ndarray,
                 static_meshes: list[trimesh.Trimesh] = (), *, static_index: int = 0, margin_px: int = 3,
                 nthreads: int = 0):
        T = check_transform(T_base_camera, "T_base_camera")
        self.intrinsics = intrinsics
        self.T_base_camera = T
        self.static_index = int(static_index)
        self.margin_px = int(margin_px)
        self.nthreads = int(nthreads)
        reference = DepthRenderer(intrinsics)
        self._z_per_range = reference._z_per_range
        # the rays exactly as DepthRenderer.render forms them
        origins = np.broadcast_to(T[:3, 3], reference._directions_camera.shape)
        self._directions = reference._directions_camera @ T[:3, :3].T
        self._rays = np.ascontiguousarray(np.hstack([origins, self._directions]).astype(np.float32))
        self._ray_buffer = np.empty_like(self._rays)  # a frame's rays cast, handed to Open3D uncopied
        self._R_camera_base = T[:3, :3].T
        self._t_base_camera = T[:3, 3].copy()
        rays = intrinsics.rays
        # per column and row, the range of the rays' normalised coordinates (distortion bends them)
        self._col_x = (rays[..., 0].min(axis=0), rays[..., 0].max(axis=0))
        self._row_y = (rays[..., 1].min(axis=1), rays[..., 1].max(axis=1))
        self._static = [(o3d.core.Tensor(np.asarray(m.vertices, dtype=np.float32)),
                         o3d.core.Tensor(np.asarray(m.faces, dtype=np.uint32))) for m in static_meshes]
        n = self._rays.shape[0]
        if self._static:
            scene = o3d.t.geometry.RaycastingScene()
            for vertices, faces in self._static:
                scene.add_triangles(vertices, faces)
            hits = scene.cast_rays(o3d.core.Tensor(self._rays))
            t_static, n_static = hits["t_hit"].numpy(), hits["primitive_normals"].numpy()
        else:
            t_static = np.full(n, np.inf, dtype=np.float32)
            n_static = np.zeros((n, 3), dtype=np.float32)
        depth, cosine = self._finish(t_static, n_static, self._directions, self._z_per_range)
        shape = (intrinsics.height, intrinsics.width)
        self._depth_static, self._cos_static = depth.reshape(shape), cosine.reshape(shape)
        self._faces: dict[tuple[int, int], o3d.core.Tensor] = {}
        self._face_arrays: dict[tuple[int, int], np.ndarray] = {}
        # (group, mesh): a read-only vertex array seen again (the very object) keeps its pixel
        # box and float32 tensor: an obstacle that did not move since the last frame
        self._vertex_cache: dict[tuple[int, int], list] = {}
        self.rays_cast = 0
        #: the flat pixel indices (ascending) the last ``render`` cast: elsewhere its images
        #: are the static ones (``static_images``)
        self.cast = np.zeros(0, dtype=np.intp)

    @property
    def static_images(self) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) float32 z-depth and |cos| of the static meshes alone (read only)."""
        depth, cosine = self._depth_static.view(), self._cos_static.view()
        depth.flags.writeable = cosine.flags.writeable = False
        return depth, cosine

    @staticmethod
    def _finish(t_hit32: np.ndarray, normals: np.ndarray, directions: np.ndarray, z_per_range: np.ndarray):
        """(N,) float32 z-depth and |cos| of hits: ``DepthRenderer.render``'s formulas."""
        t_hit = t_hit32.astype(np.float64)
        hit = np.isfinite(t_hit)
        depth = np.where(hit, t_hit * z_per_range, 0.0).astype(np.float32)
        cosine = np.abs(np.einsum("ij,ij->i", normals, directions))
        return depth, np.where(hit, cosine, 0.0).astype(np.float32)

    def _pixel_box(self, vertices: np.ndarray) -> tuple[int, int, int, int] | None:
        """(v0, v1, u0, u1): the pixels whose rays can hit these vertices' triangles (None: all)."""
        return self._pixel_boxes([vertices])[0]

    def _pixel_boxes(self, meshes: list) -> list:
        """``_pixel_box`` of each (V_i, 3) vertex array (base frame, m), all projected in one
        pass: (v0, v1, u0, u1) pixel rows and columns (end exclusive), (0, 0, 0, 0) for none.

        A mesh's rays are those through the projection of its vertices' convex hull (which
        holds the mesh). Its part in front of the camera (z > 0) projects inside the box of its
        front vertices' projections, stretched to the image's edge on a side where the hull
        crosses the camera plane (z = 0): near a crossing point c, x/z runs to +inf if c_x > 0,
        -inf if c_x < 0 (either, c_x = 0). A crossing is a mix of a vertex in front and one
        behind with positive weights, so c_x > 0 only if some vertex has x > 0, c_x < 0 only if
        some has x < 0: the box is stretched toward +x where a vertex has x >= 0, toward -x
        where one has x <= 0 (and alike in y). A mesh wholly behind the camera (z < 0) casts no
        ray; None (every ray) only where one touches the camera plane from behind.
        """
        if not meshes:
            return []
        sizes = np.array([len(v) for v in meshes])
        out: list = [None] * len(meshes)
        full = np.flatnonzero(sizes > 0)
        for i in np.flatnonzero(sizes == 0):
            out[i] = (0, 0, 0, 0)
        if not full.size:
            return out
        vertices = np.concatenate([np.asarray(meshes[i], dtype=np.float64) for i in full])
        sizes = sizes[full]
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        p = (vertices - self._t_base_camera) @ self._R_camera_base.T
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        front = z > 0.0
        with np.errstate(divide="ignore", invalid="ignore"):
            px, py = np.where(front, x / z, np.nan), np.where(front, y / z, np.nan)
        any_front = np.logical_or.reduceat(front, starts)
        any_back = np.logical_or.reduceat(~front, starts)
        z_max = np.maximum.reduceat(z, starts)
        # the front vertices' box (NaN behind: fmin/fmax skip them)
        x_lo, x_hi = np.fmin.reduceat(px, starts), np.fmax.reduceat(px, starts)
        y_lo, y_hi = np.fmin.reduceat(py, starts), np.fmax.reduceat(py, starts)
        # across the camera plane: stretched toward each side a crossing may run to
        x_hi = np.where(any_back & np.logical_or.reduceat(x >= 0.0, starts), np.inf, x_hi)
        x_lo = np.where(any_back & np.logical_or.reduceat(x <= 0.0, starts), -np.inf, x_lo)
        y_hi = np.where(any_back & np.logical_or.reduceat(y >= 0.0, starts), np.inf, y_hi)
        y_lo = np.where(any_back & np.logical_or.reduceat(y <= 0.0, starts), -np.inf, y_lo)
        cols = (self._col_x[1] >= x_lo[:, None]) & (self._col_x[0] <= x_hi[:, None])  # (M, W)
        rows = (self._row_y[1] >= y_lo[:, None]) & (self._row_y[0] <= y_hi[:, None])  # (M, H)
        m, h, w = self.margin_px, self.intrinsics.height, self.intrinsics.width
        seen = any_front & cols.any(axis=1) & rows.any(axis=1)
        c0, c1 = cols.argmax(axis=1), w - cols[:, ::-1].argmax(axis=1)
        r0, r1 = rows.argmax(axis=1), h - rows[:, ::-1].argmax(axis=1)
        for j, i in enumerate(full):
            if not any_front[j] and z_max[j] >= 0.0:
                out[i] = None  # on the camera plane, nothing in front: every ray
            elif seen[j]:
                out[i] = (max(0, int(r0[j]) - m), min(h, int(r1[j]) + m), max(0, int(c0[j]) - m), min(w, int(c1[j]) + m))
            else:
                out[i] = (0, 0, 0, 0)
        return out

    def _known(self, i: int, k: int, vertices) -> list | None:
        """[vertices, pixel box, float32 tensor or None] of mesh k of group i where that very
        array was posed in the last frame (a read-only array: an obstacle that stayed)."""
        known = self._vertex_cache.get((i, k))
        if known is not None and known[0] is vertices:
            return known
        if isinstance(vertices, np.ndarray) and not vertices.flags.writeable:
            known = self._vertex_cache[(i, k)] = [vertices, self._pixel_box(np.asarray(vertices, dtype=np.float64)), None]
            return known
        self._vertex_cache.pop((i, k), None)
        return None

    def _vertex_tensor(self, i: int, k: int, vertices) -> o3d.core.Tensor:
        known = self._known(i, k, vertices)
        if known is None:
            return o3d.core.Tensor(np.asarray(vertices, dtype=np.float32))
        if known[2] is None:
            known[2] = o3d.core.Tensor(np.asarray(vertices, dtype=np.float32))
        return known[2]

    def reachable_rays(self, groups: list[MeshGroup]) -> np.ndarray:
        """Flat indices (ascending) of the pixels whose rays can hit a group's triangles."""
        boxes, fresh = [], []  # fresh: (index in boxes, vertices) of the meshes not known from the last frame
        for i, group in enumerate(groups):
            for k, vertices in enumerate(group.vertices):
                known = self._known(i, k, vertices)
                boxes.append(None if known is None else known[1])
                if known is None:
                    fresh.append((len(boxes) - 1, vertices))
        for (j, _), box in zip(fresh, self._pixel_boxes([v for _, v in fresh])):
            boxes[j] = box
        mask = np.zeros((self.intrinsics.height, self.intrinsics.width), dtype=bool)
        for box in boxes:
            if box is None:
                return np.arange(self._rays.shape[0])
            v0, v1, u0, u1 = box
            mask[v0:v1, u0:u1] = True
        return np.flatnonzero(mask)

    def _face_tensor(self, i: int, k: int, faces) -> o3d.core.Tensor:
        known = self._face_arrays.get((i, k))
        if known is None or known is not faces and not (known.shape == np.shape(faces) and np.array_equal(known, faces)):
            array = np.ascontiguousarray(faces, dtype=np.uint32)
            self._face_arrays[(i, k)] = faces if isinstance(faces, np.ndarray) else array
            self._faces[(i, k)] = o3d.core.Tensor(array)
        return self._faces[(i, k)]

    def render(self, groups: list[MeshGroup]) -> tuple[np.ndarray, np.ndarray]:
        """(H, W) float32 z-depth (m, 0 where nothing is hit) and (H, W) float32 |cos| of the
        incidence angle (0 where nothing is hit) of the static meshes and the groups."""
        depth, cosine = self._depth_static.copy(), self._cos_static.copy()
        rays = self.reachable_rays(groups)
        self.cast = rays
        if rays.size == 0:
            return depth, cosine
        scene = o3d.t.geometry.RaycastingScene()
        for i, group in enumerate(groups):
            if i == self.static_index:
                for vertices, faces in self._static:
                    scene.add_triangles(vertices, faces)
            for k, (vertices, faces) in enumerate(zip(group.vertices, group.faces)):
                scene.add_triangles(self._vertex_tensor(i, k, vertices), self._face_tensor(i, k, faces))
        if self.static_index >= len(groups):
            for vertices, faces in self._static:
                scene.add_triangles(vertices, faces)
        cast = self._ray_buffer[:rays.size]
        gather_rays(self._rays, rays, cast)
        hits = scene.cast_rays(o3d.core.Tensor.from_numpy(cast), nthreads=self.nthreads)
        self.rays_cast += int(rays.size)
        scatter_hits(hits["t_hit"].numpy(), hits["primitive_normals"].numpy(), rays, self._directions,
                     self._z_per_range, depth.reshape(-1), cosine.reshape(-1))
        return depth, cosine
