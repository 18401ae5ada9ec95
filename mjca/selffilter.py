"""Self-filter, SPEC section 3: remove the robot's own points from the cloud.

A point is the robot's own when it lies within the padding of (or inside) a posed collision
mesh of one of the configuration's envelope links, and, with ``capsules=True`` (the paper's
SPEC 3, ``PipelineParams.self_filter = "capsules"``), also when it lies inside a skeleton
capsule inflated by the padding (|O - P| <= R_k + padding). Without the capsules (the default,
SPEC 10.2) nothing farther than the padding from the robot's collision geometry is removed:
the capsules are the distance envelope, fatter than the links, and removing what they cover
hides an obstacle beside a thin link. What is left is the obstacle space S_all.

The collision geometry is kept per URDF ``<collision>`` part, each in its link's frame, in an
Open3D ``RaycastingScene`` built once per robot; each frame, the points near a part (inside
its bounding sphere plus the padding) are moved into the link frame and queried for their
signed distance, so no mesh is re-posed or rebuilt per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from .distance import check_points
from .robot import Robot

__all__ = ["EnvelopePart", "SelfFilter", "envelope_parts", "query_parts", "remove_robot", "signed_distance"]


#: Rays that vote again on the sign of a distance found deep inside a mesh (odd). Open3D
#: counts one ray's crossings by default, and a ray through a triangle edge or vertex flips the
#: sign: seeded scenario family0_01 (benchmarks/scenario_family.py) read a probe 0.201 m
#: outside panda_link5's mesh as 0.201 m inside. Five rays vote it back outside.
SIGN_VOTES = 5


def signed_distance(scene: o3d.t.geometry.RaycastingScene, p_link: np.ndarray, nthreads: int = 0,
                    recheck_below: float = 0.0) -> np.ndarray:
    """(P,) signed distances (m, negative inside) of (P, 3) points (the scene's frame, m) to a
    closed mesh.

    One ray decides the sign, as Open3D's default; the points it puts deeper inside than
    ``-recheck_below`` (m, >= 0) are asked again with ``SIGN_VOTES`` rays, so an edge hit can
    neither make a contact (ground truth, ``recheck_below`` 0) nor take an obstacle point
    for the robot's own (the self-filter, ``recheck_below`` = its padding: nearer than that
    the point goes whatever its sign). The others keep the one-ray value; the magnitude does
    not depend on the rays.
    """
    query = o3d.core.Tensor(np.ascontiguousarray(p_link, dtype=np.float32))
    signed = scene.compute_signed_distance(query, nthreads=nthreads).numpy()
    again = np.flatnonzero(signed < -recheck_below)
    if again.size:
        points = o3d.core.Tensor(np.ascontiguousarray(np.asarray(p_link)[again], dtype=np.float32))
        signed[again] = scene.compute_signed_distance(points, nthreads=nthreads, nsamples=SIGN_VOTES).numpy()
    return signed


@dataclass(frozen=True)
class EnvelopePart:
    """One closed collision part of a link, ready for signed-distance queries.

    Attributes:
        link: the URDF link whose frame the part is in.
        scene: Open3D ``RaycastingScene`` holding the part's triangles (link frame, m).
        center_link: (3,) bounding-sphere centre, link frame, m. radius: its radius, m.
    """

    link: str
    scene: o3d.t.geometry.RaycastingScene
    center_link: np.ndarray
    radius: float


def envelope_parts(robot: Robot) -> list[EnvelopePart]:
    """The robot's self-filter parts (each link's collision parts), made once per robot
    (``robot.cache``)."""
    parts = robot.cache.get("selffilter.parts")
    if parts is None:
        parts = []
        for link, meshes in robot.collision_meshes.items():
            for mesh in meshes:
                scene = o3d.t.geometry.RaycastingScene()
                scene.add_triangles(
                    o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                    o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)),
                )
                vertices = np.asarray(mesh.vertices)
                center = 0.5 * (vertices.min(axis=0) + vertices.max(axis=0))
                radius = float(np.linalg.norm(vertices - center, axis=1).max())
                parts.append(EnvelopePart(link, scene, center, radius))
        robot.cache["selffilter.parts"] = parts
    return parts


class SelfFilter:
    """Removes a robot's own points; build once, call per frame.

    Args:
        robot: the ``Robot``; its envelope links' collision parts are loaded on first use
            and cached in ``robot.cache``.
        padding: inflation, m (None: the robot configuration's padding).
        capsules: also remove the points within R_k + padding of the skeleton (SPEC 3's
            capsules; default False: the collision meshes alone, SPEC 10.2).
    """

    def __init__(self, robot: Robot, padding: float | None = None, capsules: bool = False):
        self.robot = robot
        self.capsules = bool(capsules)
        self.padding = robot.padding if padding is None else float(padding)
        if not np.isfinite(self.padding) or self.padding < 0:
            raise ValueError(f"padding must be >= 0 (m), got {padding!r}")
        self.parts = envelope_parts(robot)
        self._links = sorted({p.link for p in self.parts})
        self._centers_link = np.array([p.center_link for p in self.parts]).reshape(-1, 3)
        self._radii = np.array([p.radius for p in self.parts])

    def robot_mask(self, points_base: np.ndarray, q: np.ndarray) -> np.ndarray:
        """(N,) True for the points that belong to the robot at configuration q.

        Args:
            points_base: (N, 3) points, base frame, m.
            q: (n_q,) arm configuration, rad.
        """
        points = check_points(points_base, "points_base")
        q = self.robot.check_q(q)
        inside = np.zeros(points.shape[0], dtype=bool)
        if points.shape[0] == 0:
            return inside
        if self.capsules:
            from ._kernels.skeleton import capsule_mask  # numba: loaded on first use

            capsule_mask(np.ascontiguousarray(points), self.robot.skeleton_points(q),
                         np.ascontiguousarray(self.robot.radii, dtype=np.float64), self.padding, inside)
        if not self.parts:
            return inside
        poses = self.robot.link_poses(q, self._links)
        query_parts(points, inside, [p.scene for p in self.parts], [poses[p.link] for p in self.parts],
                    self._centers_link, self._radii + self.padding, self.padding)
        return inside

    def link_poses(self, q: np.ndarray) -> dict[str, np.ndarray]:
        """The envelope links' (4, 4) poses at q, base frame (``Robot.link_poses``)."""
        return self.robot.link_poses(self.robot.check_q(q), self._links)

    def _near_parts(self, points: np.ndarray, q: np.ndarray, limit: float, poses: dict | None = None):
        """(part, indices of the points within its bounding sphere + limit, rotation,
        translation) for every part that has such points: one forward-kinematics call (none
        with ``poses``, ``link_poses(q)``), one compiled pass over the points per part
        (``mjca._kernels.selffilter.near_parts``: no (N, parts, 3) temporaries)."""
        if poses is None:
            poses = self.robot.link_poses(q, self._links)
        rotations = np.stack([poses[p.link][:3, :3] for p in self.parts])
        translations = np.stack([poses[p.link][:3, 3] for p in self.parts])
        centers = np.einsum("pij,pj->pi", rotations, self._centers_link) + translations
        reach = self._radii + limit
        from ._kernels.selffilter import near_parts  # numba: loaded on first use

        near = np.empty((len(self.parts), points.shape[0]), dtype=np.bool_)  # (parts, N), not (N, parts, 3)
        if not near_parts(np.ascontiguousarray(points), np.ascontiguousarray(centers), reach, near):
            return
        for k in np.flatnonzero(near.any(axis=1)):
            yield self.parts[k], np.flatnonzero(near[k]), rotations[k], translations[k]

    def within(self, points_base: np.ndarray, q: np.ndarray, distance: float, poses: dict | None = None) -> np.ndarray:
        """(N,) True for the points within ``distance`` (m) of a posed collision mesh, or
        inside one (the meshes' test of ``robot_mask`` with another padding; Open3D's signed
        distance, single-threaded: a handful of points do not pay for a thread pool).

        Args:
            points_base: (N, 3) points, base frame, m. q: (n_q,) configuration, rad.
            poses: ``link_poses(q)`` where known already.
        """
        points = check_points(points_base, "points_base")
        q = self.robot.check_q(q)
        inside = np.zeros(points.shape[0], dtype=bool)
        if points.shape[0] == 0 or not self.parts:
            return inside
        for part, near, rotation, translation in self._near_parts(points, q, distance, poses):
            near = near[~inside[near]]
            if near.size == 0:
                continue
            p_link = (points[near] - translation) @ rotation
            signed = signed_distance(part.scene, p_link, nthreads=1, recheck_below=max(distance, 0.0))
            inside[near[signed <= distance]] = True
        return inside

    def nearest_surface(self, points_base: np.ndarray, q: np.ndarray, limit: float,
                        poses: dict | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Each point's nearest point on the posed collision meshes, where it is nearer than
        ``limit`` (m): ((N,) distance, m, inf beyond the limit; (N, 3) that point, base frame,
        m, NaN beyond). Open3D's closest points (float32, single-threaded) on the parts whose
        bounding sphere is within the limit.

        Args:
            points_base: (N, 3) points, base frame, m. q: (n_q,) configuration, rad.
            poses: ``link_poses(q)`` where known already.
        """
        points = check_points(points_base, "points_base")
        q = self.robot.check_q(q)
        distance = np.full(points.shape[0], np.inf)
        nearest = np.full((points.shape[0], 3), np.nan)
        if points.shape[0] == 0 or not self.parts:
            return distance, nearest
        for part, near, rotation, translation in self._near_parts(points, q, limit, poses):
            p_link = ((points[near] - translation) @ rotation).astype(np.float32)
            closest_link = part.scene.compute_closest_points(o3d.core.Tensor(p_link), nthreads=1)["points"].numpy()
            closest = closest_link.astype(np.float64) @ rotation.T + translation
            d = np.linalg.norm(points[near] - closest, axis=1)
            better = (d < distance[near]) & (d < limit)
            distance[near[better]] = d[better]
            nearest[near[better]] = closest[better]
        return distance, nearest

    def __call__(self, points_base: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(kept_points (M, 3), keep_mask (N,)): the obstacle space S_all and which points it kept."""
        points = check_points(points_base, "points_base")
        keep = ~self.robot_mask(points, q)
        return points[keep], keep


def query_parts(points: np.ndarray, inside: np.ndarray, scenes, poses, centers_link: np.ndarray, reaches: np.ndarray,
                padding: float, nthreads: int = 0) -> None:
    """The collision parts' test of the self-filter (SPEC 3), part after part, in place: a point
    not yet ``inside`` that lies within a part's bounding sphere (``reaches``: radius +
    padding, m) is moved into the part's link frame and set inside where Open3D's signed
    distance to the part is <= ``padding``. ``SelfFilter.robot_mask`` runs it, and the fast
    path where it cannot decide without it (``mjca.fastpath.FastFrame.robot_mask``).

    Args:
        points: (N, 3) base frame, m. inside: (N,) bool, updated.
        scenes: per part, its Open3D ``RaycastingScene`` (link frame). poses: per part, its
            link's (4, 4) T_base_link. centers_link: (P, 3) bounding-sphere centres, link
            frame, m. nthreads: Open3D's threads (0: all).
    """
    for k, scene in enumerate(scenes):
        T = poses[k]
        rotation, translation = T[:3, :3], T[:3, 3]
        offset = points - (rotation @ centers_link[k] + translation)
        near = np.flatnonzero(~inside & (np.einsum("ij,ij->i", offset, offset) <= reaches[k] * reaches[k]))
        if near.size == 0:
            continue
        p_link = (points[near] - translation) @ rotation
        signed = signed_distance(scene, p_link, nthreads=nthreads, recheck_below=max(padding, 0.0))
        inside[near[signed <= padding]] = True


def remove_robot(
    points_base: np.ndarray, robot: Robot, q: np.ndarray, padding: float | None = None, capsules: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """Remove the robot's own points (SPEC 3).

    Args:
        points_base: (N, 3) points, base frame, m.
        robot: the ``Robot``. q: (n_q,) its configuration at the points' timestamp, rad.
        padding: inflation of every envelope, m (None: the configuration's padding).
        capsules: also remove what the skeleton's inflated capsules cover (SPEC 3's).

    Returns:
        (kept_points, keep_mask): the (M, 3) obstacle points and the (N,) bool mask of the
        points kept (``~keep_mask`` were removed as the robot's own).
    """
    return SelfFilter(robot, padding, capsules)(points_base, q)

