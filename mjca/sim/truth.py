"""Ground truth of a simulation: exact clearances between obstacles and the robot.

- Envelope clearance: the distance between an obstacle's surface and the robot's envelope
  surfaces (the skeleton capsules of radius R_k), the quantity the pipeline estimates.
- Collision: whether an obstacle touches the robot's collision meshes (the envelope links'
  closed collision parts, posed by forward kinematics).
"""

from __future__ import annotations

import numpy as np
import open3d as o3d

from ..robot import Robot
from ..selffilter import _envelope_parts
from .scenario import ObstacleSpec

__all__ = [
    "segment_segment_distance",
    "point_box_distance",
    "segment_box_distance",
    "envelope_clearance",
    "mesh_clearance",
]


def segment_segment_distance(p0: np.ndarray, p1: np.ndarray, q0: np.ndarray, q1: np.ndarray) -> float:
    """Minimum distance between segments p0-p1 and q0-q1 (m), degenerate ones included.

    Ericson, Real-Time Collision Detection, 5.1.9 (ClosestPtSegmentSegment).
    """
    d1, d2, r = p1 - p0, q1 - q0, p0 - q0
    a, e, f = d1 @ d1, d2 @ d2, d2 @ r
    eps = 1e-15
    if a <= eps and e <= eps:
        return float(np.linalg.norm(r))
    if a <= eps:
        s, t = 0.0, np.clip(f / e, 0.0, 1.0)
    else:
        c = d1 @ r
        if e <= eps:
            s, t = np.clip(-c / a, 0.0, 1.0), 0.0
        else:
            b = d1 @ d2
            denom = a * e - b * b
            s = np.clip((b * f - c * e) / denom, 0.0, 1.0) if denom > eps else 0.0
            t = (b * s + f) / e
            if t < 0.0:
                s, t = np.clip(-c / a, 0.0, 1.0), 0.0
            elif t > 1.0:
                s, t = np.clip((b - c) / a, 0.0, 1.0), 1.0
    return float(np.linalg.norm((p0 + s * d1) - (q0 + t * d2)))


def point_box_distance(points: np.ndarray, center: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(N,) signed distance from (N, 3) points to an axis-aligned box (negative inside), m."""
    q = np.abs(np.atleast_2d(points) - center) - 0.5 * np.asarray(size)
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return outside + inside


def segment_box_distance(a: np.ndarray, b: np.ndarray, center: np.ndarray, size: np.ndarray) -> float:
    """Minimum distance from segment a-b to an axis-aligned box (m; negative depth inside).

    The distance to a convex set is convex along the segment: golden-section search.
    """
    lo, hi = 0.0, 1.0
    ratio = (np.sqrt(5.0) - 1.0) / 2.0
    f = lambda s: float(point_box_distance(a + s * (b - a), center, size)[0])  # noqa: E731
    x1, x2 = hi - ratio * (hi - lo), lo + ratio * (hi - lo)
    f1, f2 = f(x1), f(x2)
    for _ in range(60):
        if f1 < f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - ratio * (hi - lo)
            f1 = f(x1)
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + ratio * (hi - lo)
            f2 = f(x2)
    return min(f(0.0), f(1.0), f1, f2)


def envelope_clearance(obstacle: ObstacleSpec, t: float, skeleton: np.ndarray, radii: np.ndarray) -> tuple[float, int]:
    """(clearance m, segment k): the obstacle's surface to the nearest envelope capsule at time t.

    Args:
        obstacle: the obstacle. t: s. skeleton: (n+1, 3) base frame, m. radii: (n,) m.
    """
    best, best_k = np.inf, -1
    for k in range(len(radii)):
        a, b = skeleton[k], skeleton[k + 1]
        if obstacle.shape == "box":
            d = segment_box_distance(a, b, obstacle.center(t), obstacle.size)
        else:
            p0, p1 = obstacle.segment(t)
            d = segment_segment_distance(a, b, p0, p1) - obstacle.radius
        d -= radii[k]
        if d < best:
            best, best_k = d, k
    return float(best), best_k


def mesh_clearance(obstacle: ObstacleSpec, t: float, robot: Robot, q: np.ndarray, samples: int = 41) -> float:
    """Clearance (m) between the obstacle and the robot's collision meshes at (t, q); <= 0: contact.

    Sphere: exact (the mesh's signed distance at the centre minus the radius). Capsule: the
    axis sampled at ``samples`` points (error below (length / samples)^2 / 8r). Box: the
    box's surface sampled on a 1 cm grid and the meshes' vertices tested inside the box.
    Parts whose bounding sphere is farther than the best clearance so far are not queried.
    """
    parts = _envelope_parts(robot)
    poses = robot.link_poses(q, sorted({p.link for p in parts}))
    if obstacle.shape == "box":
        half = 0.5 * obstacle.size
        grids = [np.linspace(-h, h, max(2, int(np.ceil(2 * h / 0.01)) + 1)) for h in half]
        faces = []
        for axis in range(3):
            others = [grids[j] for j in range(3) if j != axis]
            u, v = np.meshgrid(*others, indexing="ij")
            for sign in (-1.0, 1.0):
                pts = np.empty((u.size, 3))
                pts[:, axis] = sign * half[axis]
                pts[:, [j for j in range(3) if j != axis]] = np.column_stack([u.ravel(), v.ravel()])
                faces.append(pts)
        probes = np.vstack(faces) + obstacle.center(t)
        radius = 0.0
    elif obstacle.shape == "sphere":
        probes = obstacle.center(t)[None]
        radius = obstacle.radius
    else:
        p0, p1 = obstacle.segment(t)
        probes = p0 + np.linspace(0.0, 1.0, samples)[:, None] * (p1 - p0)
        radius = obstacle.radius
    best = np.inf
    for part in parts:
        T = poses[part.link]
        center = T[:3, :3] @ part.center_link + T[:3, 3]
        if np.linalg.norm(probes - center, axis=1).min() - part.radius - radius > best:
            continue
        p_link = (probes - T[:3, 3]) @ T[:3, :3]
        signed = part.scene.compute_signed_distance(o3d.core.Tensor(p_link.astype(np.float32))).numpy()
        best = min(best, float(signed.min()) - radius)
    if obstacle.shape == "box" and best > 0:
        for link, meshes in robot.collision_meshes.items():
            T = poses[link]
            for mesh in meshes:
                v = np.asarray(mesh.vertices) @ T[:3, :3].T + T[:3, 3]
                if (point_box_distance(v, obstacle.center(t), obstacle.size) <= 0).any():
                    return 0.0
    return best
